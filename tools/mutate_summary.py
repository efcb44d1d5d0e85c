"""Per-module summary of the last `make mutate` run (reads mutmut's mutants/*.meta files).

Usage: python tools/mutate_summary.py [NAME_GLOB ...]   (the globs given to `mutmut run`)

Score = (killed + timeout + crash) / mutants checked, where crash is a test process that died
(segfault, e.g. a mutant passing bad arguments to a C extension); "no tests" (no test calls the
function) counts as checked and not killed. Times are the wall time of each mutant's test run as mutmut records it.
"""
from __future__ import annotations

import fnmatch
import json
import pathlib
import sys
from collections import Counter, defaultdict

STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped",
          36: "timeout", 24: "timeout", -24: "timeout", 152: "timeout", 255: "timeout",
          37: "type check", 2: "interrupted", -11: "crash", -9: "crash", None: "not checked"}


def main(patterns: list[str]) -> int:
    counts: dict[str, Counter] = defaultdict(Counter)
    seconds: dict[str, list[float]] = defaultdict(list)
    survivors: list[str] = []
    for meta in sorted(pathlib.Path("mutants").rglob("*.py.meta")):
        data = json.loads(meta.read_text())
        durations = data.get("durations_by_key", {})
        for name, code in data["exit_code_by_key"].items():
            if patterns and not any(fnmatch.fnmatch(name, p) for p in patterns):
                continue
            module = name.split(".x_")[0].split(".xǁ")[0]
            status = STATUS.get(code, "suspicious")
            counts[module][status] += 1
            if status != "not checked" and name in durations:
                seconds[module].append(durations[name])
            if status in ("survived", "no tests", "suspicious"):
                survivors.append(f"{name}: {status}")
    if not counts:
        print("no mutation results: run `make mutate` first")
        return 1
    head = (f"{'module':24} {'mutants':>7} {'killed':>6} {'surv':>5} {'t/out':>5} {'crash':>5} {'notest':>6} "
            f"{'unchk':>5} {'score':>7} {'s/mut':>6} {'total s':>8}")
    print(head)
    print("-" * len(head))
    for module, c in sorted(counts.items()):
        total = sum(c.values())
        checked = total - c["not checked"]
        caught = c["killed"] + c["timeout"] + c["crash"] + c["type check"]
        score = f"{100.0 * caught / checked:6.1f}%" if checked else "     -"
        t = seconds[module]
        print(f"{module:24} {total:7d} {c['killed']:6d} {c['survived']:5d} {c['timeout']:5d} {c['crash']:5d} {c['no tests']:6d} "
              f"{c['not checked']:5d} {score:>7} {(sum(t) / len(t) if t else 0.0):6.2f} {sum(t):8.0f}")
    if survivors:
        print("\nnot killed (`mutmut show NAME` for the diff):")
        for s in survivors:
            print("   ", s)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
