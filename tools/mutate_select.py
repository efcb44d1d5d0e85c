"""pytest plugin loaded only by `make mutate` (``pytest_add_cli_args`` in pyproject.toml).

mutmut runs, for each mutant, the tests that called the mutated function in its stats run. For a
controllers/ mutant that includes every closed-loop bridge test (tests/test_bridge.py, 25 tests,
about 100 s under mutmut), because the bridge calls the whole controller each cycle; a mutant that
survives the unit and property tests would cost that much again. Those tests are here to exercise
the bridge (its watchdogs are mutated too, and keep them), not the controller maths: a controllers/
mutant is judged by the unit and property tests only. Outside a mutant run (mutmut's stats, clean
and forced-fail runs) nothing is deselected.
"""
from __future__ import annotations

import os

CONTROLLER_ONLY_SKIPS = ("tests/test_bridge.py::", "tests/test_safety.py::", "tests/test_cli.py::")


def pytest_collection_modifyitems(config, items):
    mutant = os.environ.get("MUTANT_UNDER_TEST", "")
    if not mutant.startswith("controllers."):
        return
    keep, drop = [], []
    for item in items:
        (drop if item.nodeid.startswith(CONTROLLER_ONLY_SKIPS) else keep).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep
