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


def _floats(a) -> list:
    """A vector (or a matrix, as rows) as plain floats: arrays through ``tolist``, sequences as they are."""
    return a.tolist() if type(a) is np.ndarray else a


class MasterImpedance:
    """Force feedback for one master: stiffness on the slave's tracking error plus damping.

    The output is saturated to ``force_max`` in norm (direction kept) and then limited to change
    by at most ``rate_max * dt`` in norm per cycle. ``zero()`` and non-finite inputs set the output
    to exactly zero at once: dropping the force is never rate limited, on purpose (safety first:
    the operator must never be pushed by a stale or undefined force); rising again from zero is.

    ``compute`` works in plain floats (3-vectors: numpy's per-call cost is larger than the
    arithmetic); tests/test_impedance.py checks it against the vector form on random input.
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
        self._f = (0.0, 0.0, 0.0)           # the last output, N (master base frame)
        self.last_valid = True
        self.saturated = False
        self.rate_limited = False

    @property
    def force(self) -> np.ndarray:
        """Last output (N, master base frame; a new array)."""
        return np.array(self._f)

    def zero(self) -> None:
        """Output exactly zero now (not rate limited) and restart the rate limiter from zero."""
        self._f = (0.0, 0.0, 0.0)
        self.saturated = False
        self.rate_limited = False

    def _invalid(self) -> np.ndarray:
        self.zero()
        self.last_valid = False
        return np.zeros(3)

    def compute(self, t_err_slave, R_master_from_slave, scale: float, master_velocity) -> np.ndarray:
        """Force on the master (3,) N (a new array) from ``t_err_slave = t - t_d`` (3,) m, slave
        base frame, ``R_master_from_slave`` (3, 3) and ``master_velocity`` (3,) m/s: arrays or
        plain sequences (rows for R).

        Any non-finite input (or a scale that is not > 0) gives zero force and ``last_valid = False``.
        """
        if not (math.isfinite(scale) and scale > 0.0):
            return self._invalid()
        e0, e1, e2 = _floats(t_err_slave)
        v0, v1, v2 = _floats(master_velocity)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = _floats(R_master_from_slave)
        # sum of squares: not finite iff some entry is nan or inf (cheaper than a test per entry)
        if not math.isfinite(e0 * e0 + e1 * e1 + e2 * e2 + v0 * v0 + v1 * v1 + v2 * v2
                             + r00 * r00 + r01 * r01 + r02 * r02 + r10 * r10 + r11 * r11 + r12 * r12
                             + r20 * r20 + r21 * r21 + r22 * r22):
            return self._invalid()
        k, c = self.eta_f / scale, self.eta_v
        f0 = k * (r00 * e0 + r01 * e1 + r02 * e2) - c * v0
        f1 = k * (r10 * e0 + r11 * e1 + r12 * e2) - c * v1
        f2 = k * (r20 * e0 + r21 * e1 + r22 * e2) - c * v2
        self.last_valid = True
        n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        self.saturated = n > self.force_max
        if self.saturated:
            a = self.force_max / n
            f0, f1, f2 = f0 * a, f1 * a, f2 * a
        p0, p1, p2 = self._f
        d0, d1, d2 = f0 - p0, f1 - p1, f2 - p2
        nd = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        step = self.rate_max * self.dt
        self.rate_limited = nd > step
        if self.rate_limited:
            a = step / nd
            f0, f1, f2 = p0 + d0 * a, p1 + d1 * a, p2 + d2 * a
        self._f = (f0, f1, f2)
        return np.array(self._f)
