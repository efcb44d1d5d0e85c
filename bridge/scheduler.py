"""The fixed-period loop: absolute deadlines on a clock, overrun detection with slot skipping,
and per-cycle timing statistics in preallocated ring buffers.

Deadlines are ``t0 + k * period`` (slot ``k``), never accumulated, so the loop does not drift. A
cycle whose step finishes after the next deadline is an overrun; the loop then resumes at the
first slot whose deadline has not passed (the missed slots are counted as skipped) instead of
running a burst of late catch-up cycles. The same code runs on ``RealClock`` and ``SimClock``.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from bridge.clock import Clock

__all__ = ["PHASES", "CONTROL_PHASES", "CycleStats", "Scheduler", "Step"]

# The phases of one cycle, in order (DESIGN.md "One cycle"): ``read`` (every device's snapshot),
# the bridge's update in five laps (``check`` requests and watchdogs, ``map`` state machines and
# desired poses, ``solve`` Problem (6), ``command`` integration to setpoints, ``feedback`` Eq. (7)
# forces and the cycle record), ``write`` (every command) and ``publish`` (recording).
PHASES: tuple[str, ...] = ("read", "check", "map", "solve", "command", "feedback", "write", "publish")
# The laps of the bridge's update; the summary also reports their sum per cycle as ``control``.
CONTROL_PHASES: tuple[str, ...] = ("check", "map", "solve", "command", "feedback")

Step = Callable[[int, float], "bool | None"]
"""``step(k, now)``: slot index and clock time at wake; return False to stop the loop."""

# Slot-grid tolerance, in periods: a step ending within 1e-6 periods of a deadline counts as
# ending on it (absorbs float rounding of t0 + k*period, e.g. with SimClock.consume).
_GRID_TOL = 1e-6


def _filled(shape: int | tuple[int, ...], dtype, value) -> np.ndarray:
    """Array written once now, so its pages are resident before the loop (no first-touch faults)."""
    a = np.empty(shape, dtype=dtype)
    a.fill(value)
    return a


def _percentiles_us(samples_ns: np.ndarray) -> dict[str, float | None]:
    if samples_ns.size == 0:
        return {"median": None, "p99": None, "max": None}
    us = samples_ns / 1e3
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


class CycleStats:
    """Per-cycle timing over the last ``capacity`` cycles, counters over all cycles.

    Per cycle: slot, deadline, lateness (wake time minus deadline, on the loop's clock), the
    duration of each phase in ``PHASES`` (between ``lap`` calls) and the total step time
    (``begin`` to ``end``), both measured with ``timer`` (``time.perf_counter_ns``: real time even
    under ``SimClock``). A phase not lapped in a cycle is stored as -1 and left out of the summary
    (its time counts in the next lap). The summary adds ``control``: per cycle, the sum of the
    ``CONTROL_PHASES`` lapped in it (the bridge's whole update).
    The hot-path methods (``begin``, ``lap``, ``end``) only write into preallocated arrays.
    """

    def __init__(self, capacity: int, timer: Callable[[], int] = time.perf_counter_ns) -> None:
        if capacity < 1:
            raise ValueError(f"CycleStats capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._timer = timer
        self._slot = _filled(capacity, np.int64, -1)
        self._deadline = _filled(capacity, np.float64, 0.0)
        self._lateness = _filled(capacity, np.int64, 0)            # ns
        self._phase = _filled((len(PHASES), capacity), np.int64, -1)  # ns, phase-major
        self._phase_row = {name: i for i, name in enumerate(PHASES)}
        self._total = _filled(capacity, np.int64, 0)                # ns
        self._idx = 0
        self._t_begin = 0
        self._t_last = 0
        self.cycles = 0
        self.overruns = 0
        self.skipped_slots = 0
        self.consecutive_overruns = 0
        self.max_consecutive_overruns = 0
        self.storms = 0

    # -- hot path ---------------------------------------------------------------------------
    def begin(self, wake_time: float, deadline: float, slot: int = -1) -> None:
        """Start a cycle that woke at ``wake_time`` for ``deadline`` (seconds, loop clock)."""
        i = self._idx
        self._slot[i] = slot
        self._deadline[i] = deadline
        self._lateness[i] = round((wake_time - deadline) * 1e9)
        self._phase[:, i] = -1
        self._t_begin = self._t_last = self._timer()

    def lap(self, phase: str) -> None:
        """Record the time since the previous lap (or ``begin``) as phase ``phase`` (a name in
        ``PHASES``)."""
        t = self._timer()
        self._phase[self._phase_row[phase], self._idx] = t - self._t_last
        self._t_last = t

    def end(self) -> None:
        """Close the cycle: record the total step time and advance the ring."""
        self._total[self._idx] = self._timer() - self._t_begin
        self.cycles += 1
        i = self._idx + 1
        self._idx = 0 if i == self.capacity else i

    def note_overrun(self, skipped: int) -> int:
        """Count an overrun that skipped ``skipped`` slots; returns the current run of overruns."""
        self.overruns += 1
        self.skipped_slots += skipped
        n = self.consecutive_overruns = self.consecutive_overruns + 1
        if n > self.max_consecutive_overruns:
            self.max_consecutive_overruns = n
        return n

    def note_on_time(self) -> None:
        """A cycle finished before the next deadline: the run of overruns ends."""
        self.consecutive_overruns = 0

    # -- reporting --------------------------------------------------------------------------
    @property
    def held(self) -> int:
        """Number of cycles currently held in the ring."""
        return min(self.cycles, self.capacity)

    def _chrono(self, a: np.ndarray) -> np.ndarray:
        n = self.held
        if self.cycles <= self.capacity:
            return a[..., :n].copy()
        return np.concatenate((a[..., self._idx:], a[..., :self._idx]), axis=-1)

    def samples(self) -> dict[str, np.ndarray]:
        """Copies of the held samples, oldest first: slot, deadline (s), lateness_ns, each phase
        (ns, -1 = not lapped) and total_ns."""
        out = {
            "slot": self._chrono(self._slot),
            "deadline": self._chrono(self._deadline),
            "lateness_ns": self._chrono(self._lateness),
        }
        phases = self._chrono(self._phase)
        for p, name in enumerate(PHASES):
            out[name] = phases[p]
        out["total_ns"] = self._chrono(self._total)
        return out

    def window_summary(self, window: int = 1000) -> dict:
        """Counters over all cycles; lateness and total step time (median/p99/max, us) over the
        last ``window`` cycles (for a thread that reports while the loop runs: it copies
        ``window`` samples, not the whole ring)."""
        n = min(self.held, int(window))
        i = self._idx
        idx = (np.arange(i - n, i) % self.capacity) if n else np.zeros(0, dtype=int)
        return {"cycles": self.cycles, "overruns": self.overruns, "skipped_slots": self.skipped_slots,
                "window": int(n), "lateness_us": _percentiles_us(self._lateness[idx]),
                "total_us": _percentiles_us(self._total[idx])}

    def summary(self) -> dict:
        """Counters over all cycles; median/p99/max in microseconds over the held samples.

        A statistic with no samples (0 cycles, or a phase never lapped) is ``None``, never NaN.
        """
        n = self.held
        phases_us = {}
        for p, name in enumerate(PHASES):
            x = self._phase[p, :n]
            phases_us[name] = _percentiles_us(x[x >= 0])
        rows = [self._phase_row[name] for name in CONTROL_PHASES]
        sub = self._phase[rows, :n]
        lapped = (sub >= 0).any(axis=0)
        phases_us["control"] = _percentiles_us(np.where(sub >= 0, sub, 0).sum(axis=0)[lapped])
        phases_us["total"] = _percentiles_us(self._total[:n])
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "skipped_slots": self.skipped_slots,
            "max_consecutive_overruns": self.max_consecutive_overruns,
            "lateness_us": _percentiles_us(self._lateness[:n]),
            "phases_us": phases_us,
        }


def _no_storm_handler(count: int) -> None:
    pass


class Scheduler:
    """Runs ``step(k, now)`` once per period on ``clock`` with absolute deadlines.

    ``on_overrun_storm(count)`` is called once when ``overrun_fault_count`` overruns happen in a
    row (again only after an on-time cycle ends the storm); the bridge turns it into a FAULT.
    ``overrun_fault_count`` of 0 or None disables it. The step may time its phases with
    ``scheduler.stats.lap(name)``.
    """

    def __init__(self, clock: Clock, period_s: float = 0.001, overrun_fault_count: int | None = 10,
                 stats_capacity: int = 100_000) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.clock = clock
        self.period_s = float(period_s)
        self.overrun_fault_count = overrun_fault_count
        self.stats_capacity = int(stats_capacity)
        self.stats = CycleStats(self.stats_capacity)
        self.on_overrun_storm: Callable[[int], None] = _no_storm_handler
        self.t0: float | None = None   # clock time of slot 0 of the last run
        # after each cycle: a move of every later deadline (s, negative: earlier), e.g. a
        # PhaseLock's; bounded here to 10 % of the period per cycle whatever it returns
        self.phase_shift: Callable[[], float] | None = None

    def run(self, step: Step, *, cycles: int | None = None, duration: float | None = None,
            should_stop: Callable[[], bool] | None = None) -> CycleStats:
        """Run until ``cycles`` cycles ran, ``duration`` seconds of clock time passed (slots with
        deadline < t0 + duration), ``should_stop()`` is true (checked before each cycle) or the
        step returns False. Returns the run's ``CycleStats`` (also ``self.stats``; a fresh one is
        allocated here when the current one already holds cycles)."""
        if self.stats.cycles:
            self.stats = CycleStats(self.stats_capacity)
        stats = self.stats
        clock = self.clock
        period = self.period_s
        max_slots = math.inf if duration is None else max(0, math.ceil(duration / period - _GRID_TOL))
        max_cycles = math.inf if cycles is None else cycles
        storm_at = self.overrun_fault_count or 0
        phase_shift = self.phase_shift
        max_shift = 0.1 * period

        t0 = self.t0 = clock.now()
        k = 0
        while stats.cycles < max_cycles and k < max_slots:
            if should_stop is not None and should_stop():
                break
            deadline = t0 + k * period
            clock.sleep_until(deadline)
            now = clock.now()
            stats.begin(now, deadline, k)
            keep = step(k, now)
            stats.end()

            done_at = (clock.now() - t0) / period          # in slots
            if done_at > k + 1 + _GRID_TOL:                # finished after the next deadline
                k_next = math.ceil(done_at - _GRID_TOL)    # first slot not yet passed
                if stats.note_overrun(k_next - k - 1) == storm_at:
                    stats.storms += 1
                    self.on_overrun_storm(storm_at)
                k = k_next
            else:
                stats.note_on_time()
                k += 1
            if phase_shift is not None:
                d = phase_shift()
                if d == d and d != 0.0:                    # (not NaN)
                    t0 += max(-max_shift, min(max_shift, d))
                    self.t0 = t0
            if keep is False:
                break
        return stats
