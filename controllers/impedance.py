"""Master-side Cartesian impedance, Eq. (7) of Marinho et al. (ICRA 2019), saturated and rate limited.

Sign convention (read this before touching the formula). The paper defines the slave's
translation error as ``t~ = t - t_d`` (actual minus desired, the same error the slave-side QP
drives to zero) and writes ``Gamma = -eta_f t~^master - eta_V t_dot_master``. Read literally with
that ``t~`` the stiffness term *assists* the operator: if the slave is stopped by a virtual
fixture while the operator pushes the master in +x, ``t_d`` is beyond the fixture, ``t~`` points
in -x and ``-eta_f t~`` points in +x, pushing the operator further into the fixture (positive
feedback). The force that lets the operator feel the fixture pulls the master back toward the
pose that maps onto the slave's actual pose, i.e. along ``t - t_d``::

    force = +eta_f * (R_master_from_slave @ (t - t_d)) / scale - eta_V * master_velocity

which is Eq. (7) with ``t~^master`` read as the master's own error, ``(t_d - t)`` seen from the
master. ``t_err_slave = t - t_d`` is in the slave base frame; ``R_master_from_slave`` rotates it
into the master base frame and dividing by the motion scaling turns a slave displacement into
the master displacement that commanded it. The damping term opposes the master's motion.
"""
from __future__ import annotations

import math

import numpy as np


class MasterImpedance:
    """Force feedback for one master: stiffness on the slave's tracking error plus damping.

    The output is saturated to ``force_max`` in norm (direction kept) and then limited to change
    by at most ``rate_max * dt`` in norm per cycle. ``zero()`` and non-finite inputs set the output
    to exactly zero at once: dropping the force is never rate limited, on purpose (safety first:
    the operator must never be pushed by a stale or undefined force); rising again from zero is.
    """

    def __init__(self, eta_f: float, eta_v: float, dt: float,
                 force_max: float = 10.0, rate_max: float = 500.0):
        for name, val in (("eta_f", eta_f), ("eta_v", eta_v)):
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {val}")
        for name, val in (("dt", dt), ("force_max", force_max), ("rate_max", rate_max)):
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {val}")
        self.eta_f = float(eta_f)       # N/m, on master displacement
        self.eta_v = float(eta_v)       # N s/m
        self.dt = float(dt)             # s
        self.force_max = float(force_max)   # N
        self.rate_max = float(rate_max)     # N/s
        self._force = np.zeros(3)
        self.last_valid = True
        self.saturated = False
        self.rate_limited = False

    @property
    def force(self) -> np.ndarray:
        """Last output (N, master base frame)."""
        return self._force.copy()

    def zero(self) -> None:
        """Output exactly zero now (not rate limited) and restart the rate limiter from zero."""
        self._force[:] = 0.0
        self.saturated = False
        self.rate_limited = False

    def _invalid(self) -> np.ndarray:
        self.zero()
        self.last_valid = False
        return self._force.copy()

    def compute(self, t_err_slave: np.ndarray, R_master_from_slave: np.ndarray, scale: float,
                master_velocity: np.ndarray) -> np.ndarray:
        """Force on the master (3,) N from ``t_err_slave = t - t_d`` (3,) m, slave base frame.

        Any non-finite input (or a scale that is not > 0) gives zero force and ``last_valid = False``.
        """
        if not (math.isfinite(scale) and scale > 0.0):
            return self._invalid()
        R = np.asarray(R_master_from_slave, dtype=float)
        e = np.asarray(t_err_slave, dtype=float)
        v = np.asarray(master_velocity, dtype=float)
        r = R.ravel()
        # sum of squares: not finite iff some entry is nan or inf (cheaper than np.isfinite, no warnings)
        if not math.isfinite(float(e @ e) + float(v @ v) + float(r @ r)):
            return self._invalid()
        f = (self.eta_f / scale) * (R @ e) - self.eta_v * v
        n2 = float(f @ f)
        self.last_valid = True
        n = math.sqrt(n2)
        self.saturated = n > self.force_max
        if self.saturated:
            f *= self.force_max / n
        d = f - self._force
        nd = math.sqrt(float(d @ d))
        step = self.rate_max * self.dt
        self.rate_limited = nd > step
        if self.rate_limited:
            f = self._force + d * (step / nd)
        self._force[:] = f
        return f
