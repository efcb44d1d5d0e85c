"""Loop timing on the real clock: lateness and phase times of the Scheduler, with or without
real-time settings. Prints figures; not a timed test.

    python benchmarks/loop_timing.py --seconds 5
    python benchmarks/loop_timing.py --seconds 5 --rt     # FIFO 80, CPU 1, mlockall, gc, dma latency
"""
from __future__ import annotations

import argparse
import json
import logging
from typing import Callable

from bridge.clock import RealClock
from bridge.realtime import RealtimeSettings, apply
from bridge.scheduler import PHASES, Scheduler, Step


def trivial_step(scheduler: Scheduler) -> Step:
    """A step that does nothing but lap each phase (the cost of the instrumentation itself)."""
    def step(k: int, now: float) -> None:
        lap = scheduler.stats.lap
        for name in PHASES:
            lap(name)
    return step


def measure(step_factory: Callable[[Scheduler], Step] | None = None, seconds: float = 10.0,
            period_s: float = 0.001, realtime: RealtimeSettings | None = None) -> dict:
    """Run the Scheduler on RealClock for ``seconds``; returns its summary plus ``"settings"``.

    ``step_factory(scheduler)`` builds the step (default: ``trivial_step``). ``realtime=None``
    applies nothing at all (gc stays enabled): the plain-sleep baseline.
    """
    settings = realtime if realtime is not None else RealtimeSettings(freeze_gc=False)
    capacity = max(1, int(seconds / period_s) + 1)
    sched = Scheduler(RealClock(), period_s=period_s, overrun_fault_count=None, stats_capacity=capacity)
    step = (step_factory or trivial_step)(sched)
    with apply(settings) as applied:
        settings_taken = applied.as_dict()
        failures = dict(applied.failures)
        stats = sched.run(step, duration=seconds)
    out = stats.summary()
    out["settings"] = settings_taken
    if failures:
        out["settings_failed"] = failures
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--period", type=float, default=0.001, help="seconds")
    ap.add_argument("--rt", action="store_true",
                    help="SCHED_FIFO 80, CPU 1, mlockall, frozen gc, /dev/cpu_dma_latency = 0")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    rt = (RealtimeSettings(fifo_priority=80, cpu=1, mlockall=True, freeze_gc=True, cpu_dma_latency=True)
          if args.rt else None)
    print(json.dumps(measure(seconds=args.seconds, period_s=args.period, realtime=rt), indent=2))


if __name__ == "__main__":
    main()
