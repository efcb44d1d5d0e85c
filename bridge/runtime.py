"""Runs a ``Bridge`` on a clock: start devices, enable, loop at a fixed period, shut down.

The same code runs on the real clock (the service, ``--realtime``) and on the simulated clock
(tests and scenarios, deterministic and faster than real time).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

from .clock import RealClock, SimClock
from .realtime import RealtimeSettings, apply as apply_realtime
from .scheduler import Scheduler
from .teleop import Bridge

log = logging.getLogger("teleop_bridge")
# Simulated runs start their clock here, not at 0: a stamp of 0 means "no valid data" (CRTK).
SIM_START_S = 1.0


@dataclass
class LoopConfig:
    period_s: float = 0.001
    overrun_fault_count: int = 10
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    simulated: bool = True


class Runner:
    """Owns the loop of one bridge and times it (ros2_control's controller manager): the
    scheduler calls, each cycle, ``bridge.read``, ``update``, ``write`` and ``publish``, each
    timed as a named phase (``scheduler.PHASES``). ``actions`` are (time, callable(bridge)) pairs
    run at the first cycle at or after their time (operator commands in scripts and tests)."""

    def __init__(self, bridge: Bridge, loop: LoopConfig, clock=None):
        self.bridge = bridge
        self.loop = loop
        self.clock = clock or (SimClock(start=SIM_START_S) if loop.simulated else RealClock())
        self.scheduler = Scheduler(self.clock, loop.period_s, loop.overrun_fault_count,
                                   stats_capacity=200_000)
        self.scheduler.on_overrun_storm = bridge.on_overrun_storm
        self.applied = None
        self.applied_settings: dict = {}
        self.t_start = None

    def telemetry(self) -> dict:
        """The bridge's snapshot plus the loop's timing statistics (off the hot path)."""
        out = self.bridge.telemetry()
        s = self.scheduler.stats.summary()
        out["loop"] = {"cycles": s["cycles"], "overruns": s["overruns"], "lateness_us": s["lateness_us"],
                       "phases_us": s["phases_us"], "settings": self.applied_settings}
        return out

    def run(self, duration: float, actions=(), progress: Callable[[float, float], None] | None = None,
            progress_every_s: float = 0.5, enable: bool = True, should_stop=None):
        """Start the devices, enable (unless ``enable`` is False), loop for ``duration`` s (or
        until ``should_stop()``), then restore the real-time settings and shut down. Returns the
        loop's ``CycleStats``; ``progress(elapsed, duration)`` is called every ``progress_every_s``."""
        b = self.bridge
        b.startup()
        if enable:
            b.enable()
        pending = sorted(actions, key=lambda a: a[0])
        t0 = self.clock.now()
        self.t_start = t0
        next_progress = [progress_every_s]
        stats_ref = self.scheduler

        def step(k: int, now: float) -> bool:
            el = now - t0
            while pending and pending[0][0] <= el:
                _, fn = pending.pop(0)
                fn(b)
            # read(); update(); write(); publish(): the runner times each phase by name
            lap = stats_ref.stats.lap
            b.read(k, now)
            lap("read")
            b.update()
            lap("control")
            b.write()
            lap("write")
            b.publish()
            lap("publish")
            if progress is not None and el >= next_progress[0]:
                next_progress[0] += progress_every_s
                progress(el, duration)
            return True

        if not self.loop.simulated:
            self.applied = apply_realtime(self.loop.realtime, log)
        else:
            # Simulated time needs no privileges, but the loop runs the same way: gc frozen and
            # off (a generation-2 collection over the devices' histories takes tens of ms).
            self.applied = apply_realtime(RealtimeSettings(freeze_gc=self.loop.realtime.freeze_gc), log)
        self.applied_settings = self.applied.as_dict()  # what took effect (restore() undoes it)
        try:
            stats = self.scheduler.run(step, duration=duration, should_stop=should_stop)
        finally:
            if self.applied is not None:
                self.applied.restore()
            b.shutdown()
        if progress is not None:
            progress(duration, duration)
        return stats
