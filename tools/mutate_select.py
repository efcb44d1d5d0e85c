"""pytest plugin loaded only by `make mutate` (``pytest_add_cli_args`` in pyproject.toml).

mutmut runs, for each mutant, the tests that called the mutated function in its stats run. For a
controllers/ mutant that includes every closed-loop bridge test (tests/test_bridge.py, 25 tests,
about 100 s under mutmut), because the bridge calls the whole controller each cycle; a mutant that
survives the unit and property tests would cost that much again. Those tests are here to exercise
the bridge (its watchdogs are mutated too, and keep them), not the controller maths: a controllers/
mutant is judged by the unit and property tests only. Outside a mutant run (mutmut's stats, clean
and forced-fail runs) nothing is deselected.

In a mutant run the selected tests also run fastest first (by the durations of mutmut's stats
run): mutmut stops at the first failure (-x) and hands the tests over as a set, in no useful
order, so a mutant that a 10 ms unit test kills would otherwise often wait for minutes of
closed-loop bridge tests first. Survivors run every selected test either way.
"""
from __future__ import annotations

import json
import os
import pathlib

CONTROLLER_ONLY_SKIPS = ("tests/test_bridge.py::", "tests/test_safety.py::", "tests/test_cli.py::")


def _durations() -> dict[str, float]:
    """Per test node id, its duration in mutmut's stats run (s); empty if unknown."""
    try:
        from mutmut.state import state

        durations = dict(state().duration_by_test)
    except Exception:
        durations = {}
    if not durations:
        try:
            durations = json.loads(pathlib.Path("mutmut-stats.json").read_text())["duration_by_test"]
        except (OSError, ValueError, KeyError):
            durations = {}
    return durations


def pytest_collection_modifyitems(config, items):
    mutant = os.environ.get("MUTANT_UNDER_TEST", "")
    if mutant in ("", "stats", "fail", "list_all_tests"):
        return
    durations = _durations()
    if durations:
        items.sort(key=lambda item: durations.get(item.nodeid, durations.get(f"mutants/{item.nodeid}", 1e9)))
    if not mutant.startswith("controllers."):
        return
    keep, drop = [], []
    for item in items:
        (drop if item.nodeid.startswith(CONTROLLER_ONLY_SKIPS) else keep).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep
