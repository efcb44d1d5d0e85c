"""Test-suite settings: property tests are derandomized so that a run is reproducible (CI and a
developer see the same examples); run `pytest --hypothesis-seed=N` or set
HYPOTHESIS_PROFILE=explore to search with fresh examples."""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("explore", deadline=None, max_examples=2000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
