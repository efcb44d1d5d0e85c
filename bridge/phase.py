"""The loop's phase locked to a master's stream (``[loop] align_to``).

A master publishes at its own rate with its own phase; the loop reads at the start of each of its
periods. Unaligned, a sample waits for the next read half a period on average (0.5 ms at 1 kHz),
and a sample that arrives just around the read time is taken by one read or the next by chance
(two in one cycle: the first is never used). ``PhaseLock`` measures the age of each new sample at
the read that takes it (its stamp on the bridge clock, which is meaningful only with the clocks
synchronised: ``[zenoh] clocks_synchronized``), and moves the loop's deadlines so that the read
comes ``target_age_s`` after the sample's stamp: the transport plus a margin for its jitter.

The estimate is the circular mean of the ages of ``window`` new samples (the age is periodic in
the period: a read just before an arrival sees the previous sample one period older). When it is
more than ``deadband_s`` from the target, and the ages are concentrated (resultant length at
least ``MIN_CONCENTRATION``: a stream whose rate is not the loop's has no phase to lock to, and
is left alone), the correction (the shorter way round, at most half a period) is applied as a slew: at most ``max_slew_s`` per cycle (default 2 % of the period), so a
cycle is never shorter or longer than the period by more than that; ages seen during a slew are
not used. The scheduler asks ``shift()`` once per cycle. Pure arithmetic, no clock of its own.
"""
from __future__ import annotations

import math

MIN_CONCENTRATION = 0.7     # the circular mean is acted on only when the ages are this concentrated


class PhaseLock:
    def __init__(self, period_s: float, target_age_s: float, window: int = 200, deadband_s: float | None = None,
                 max_slew_s: float | None = None):
        if not period_s > 0.0:
            raise ValueError(f"period_s: expected > 0, got {period_s}")
        if not 0.0 < target_age_s < period_s:
            raise ValueError(f"target_age_s: expected in (0, {period_s:g}) s (one period), got {target_age_s}")
        if window < 8:
            raise ValueError(f"window: expected at least 8 samples, got {window}")
        self.period = float(period_s)
        self.target = float(target_age_s)
        self.window = int(window)
        self.deadband = 0.05 * period_s if deadband_s is None else float(deadband_s)
        self.max_slew = 0.02 * period_s if max_slew_s is None else float(max_slew_s)
        if not 0.0 < self.max_slew <= 0.1 * period_s:
            raise ValueError(f"max_slew_s: expected in (0, {0.1 * period_s:g}] s (10 % of the period)")
        self._w = 2.0 * math.pi / self.period
        self._c = self._s = 0.0
        self._n = 0
        self.remaining = 0.0           # s of shift still to apply (negative: earlier)
        self.shifted_s = 0.0           # total applied
        self.adjustments = 0           # corrections decided
        self.age_s = math.nan          # the last estimate (circular mean), s
        self.ignored = 0               # ages outside [0, 10 periods): a clock or stamp problem
        self.concentration = math.nan  # the last window's resultant length
        self.unlocked_windows = 0      # windows with no phase to lock to (concentration too low)

    def observe(self, age_s: float) -> None:
        """The age (s) of a new sample at the read that took it."""
        if self.remaining != 0.0:
            return                     # moving: these ages belong to the old phase
        if not 0.0 <= age_s < 10.0 * self.period:
            self.ignored += 1
            return
        a = self._w * age_s
        self._c += math.cos(a)
        self._s += math.sin(a)
        self._n += 1
        if self._n < self.window:
            return
        mean = math.atan2(self._s, self._c) % (2.0 * math.pi) / self._w    # in [0, period)
        self.concentration = math.hypot(self._s, self._c) / self._n      # 1: one phase; ~0: none
        self._c = self._s = 0.0
        self._n = 0
        self.age_s = mean
        if self.concentration < MIN_CONCENTRATION:
            # the ages are spread over the period: the stream's rate is not the loop's (or it is
            # too jittery), there is no phase to lock to; moving would only hunt (review F6)
            self.unlocked_windows += 1
            return
        half = 0.5 * self.period
        err = (mean - self.target + half) % self.period - half                # in [-T/2, T/2)
        if abs(err) > self.deadband:
            self.remaining = -err      # too old: read earlier; too fresh: later
            self.adjustments += 1

    def shift(self) -> float:
        """This cycle's move of the deadlines (s; negative: earlier), at most ``max_slew_s``."""
        r = self.remaining
        if r == 0.0:
            return 0.0
        step = max(-self.max_slew, min(self.max_slew, r))
        self.remaining = 0.0 if step == r else r - step
        self.shifted_s += step
        return step

    def summary(self) -> dict:
        return {"target_age_us": round(self.target * 1e6, 1),
                "age_us": None if math.isnan(self.age_s) else round(self.age_s * 1e6, 1),
                "adjustments": self.adjustments, "shifted_us": round(self.shifted_s * 1e6, 1),
                "ignored": self.ignored, "unlocked_windows": self.unlocked_windows,
                "concentration": None if math.isnan(self.concentration) else round(self.concentration, 3)}
