"""The tool jaw follows the master's gripper: clamped to the jaw's range and rate-limited, from
where the jaw is measured to be (no jump when following starts or resumes after a clutch).

``JawFollower.step(gripper, measured, now)`` returns the jaw setpoint to send, or None (send
nothing): None while the gripper is NaN (the pair is not following: the follower forgets its
setpoint, so the next start begins from the measured jaw again), and None until a finite jaw
reading is there to start from (the caller passes NaN for a reading that is not fresh). The start
is the reading clamped to the range (a reading outside it by more than a little is the caller's
to reject: a jump to the range's edge is at most that little). Each step moves at most ``rate * dt`` towards the clamped
gripper, with dt the time since the last setpoint, at most ``max_dt`` (a pause of the loop does
not turn into a large step). Pure: no I/O, no clock of its own.
"""
from __future__ import annotations

import math


class JawFollower:
    def __init__(self, lo: float, hi: float, rate: float, max_dt: float = 0.01):
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"jaw range: expected finite lo < hi, got [{lo}, {hi}]")
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f"jaw rate: expected a positive finite rad/s, got {rate}")
        if not max_dt > 0.0:
            raise ValueError(f"max_dt: expected > 0, got {max_dt}")
        self.lo, self.hi, self.rate, self.max_dt = float(lo), float(hi), float(rate), float(max_dt)
        self.setpoint = math.nan
        self._t = math.nan

    def step(self, gripper: float, measured: float, now: float) -> float | None:
        if not math.isfinite(gripper):
            self.setpoint = math.nan
            return None
        target = min(max(gripper, self.lo), self.hi)
        if not math.isfinite(self.setpoint):
            if not math.isfinite(measured):
                return None                # nothing to start from: a jump otherwise
            self.setpoint, self._t = min(max(float(measured), self.lo), self.hi), now
        dt = now - self._t
        dt = self.max_dt if not dt <= self.max_dt else max(dt, 0.0)
        limit = self.rate * dt
        delta = target - self.setpoint
        if delta > limit:
            self.setpoint += limit
        elif delta < -limit:
            self.setpoint -= limit
        else:
            self.setpoint = target         # within reach: exactly there (inside the range)
        self._t = now
        return self.setpoint
