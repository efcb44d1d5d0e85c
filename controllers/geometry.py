"""Distances between geometric primitives, with gradients w.r.t. each primitive's parameters.

These are the distance functions of the VFI method (Marinho et al., paper Eqs. 2-5 and ref [17]).
Squared distances ``D = d**2`` are used between points and lines (smooth everywhere, as in [17]);
the point-plane distance is signed. Each function returns the value and the gradients needed to
chain into a robot's Jacobian (``dD/dp`` for a point, ``dD/du`` for a unit direction) or, for a
primitive that moves on its own, into the residual ``zeta``.

Shaft-shaft distance uses *segments*, not infinite lines. The distance between infinite lines is
discontinuous at parallelism (two coplanar lines at a small angle intersect, at zero angle they are
apart), so no formula for infinite lines can be both finite and jump-free there; two tool shafts of
finite length have a distance that is continuous everywhere, well defined for parallel shafts, and
whose gradient follows from the envelope theorem: with the closest-point parameters (s, t) held at
their optimum, ``dD = 2 delta . (dp1 + s du1 - dp2 - t du2)``.
"""
from __future__ import annotations

import math

import numpy as np


def point_plane(x: np.ndarray, n: np.ndarray, offset: float) -> float:
    """Signed distance of point x to the plane {y : n.y = offset} (n unit). Gradient wrt x is n."""
    return float(n @ x) - offset


def point_point(x1: np.ndarray, x2: np.ndarray) -> tuple[float, np.ndarray]:
    """Squared distance and its gradient w.r.t. x1 (the gradient w.r.t. x2 is the negative)."""
    delta = x1 - x2
    return float(delta @ delta), 2.0 * delta


def point_line(x: np.ndarray, p: np.ndarray, u: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Squared distance from point x to the infinite line through p along unit u.

    Returns ``(D, g_x, g_u)`` with ``dD/dx = g_x``, ``dD/dp = -g_x`` and ``dD/du = g_u``
    (valid for variations of u that keep it unit, i.e. du orthogonal to u).
    """
    v = x - p
    vu = float(v @ u)
    w = v - vu * u
    return float(w @ w), 2.0 * w, -2.0 * vu * w


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def segment_params(p1: np.ndarray, u1: np.ndarray, lo1: float, hi1: float,
                   p2: np.ndarray, u2: np.ndarray, lo2: float, hi2: float) -> tuple[float, float]:
    """Closest-point parameters (s, t) between segments p1 + s u1, s in [lo1, hi1] and
    p2 + t u2, t in [lo2, hi2] (u1, u2 unit). Exact minimiser of the convex quadratic over the box;
    handles parallel segments (then picks the minimiser closest to the middle of the overlap)."""
    r = p1 - p2
    b = float(u1 @ u2)
    c = float(u1 @ r)
    f = float(u2 @ r)
    denom = 1.0 - b * b  # a = e = 1 for unit directions
    if denom > 1e-12:
        s = _clamp((b * f - c) / denom, lo1, hi1)
    else:
        # Parallel: every s in the overlap is a minimiser; take the overlap's middle so the choice
        # is continuous with the near-parallel solutions on average and symmetric in the inputs.
        # Project segment 2's ends onto line 1: t = s*b + f  <=>  s = (t - f) * b (b = +-1).
        a0, a1 = sorted(((lo2 - f) * b, (hi2 - f) * b))
        s = _clamp(0.5 * (max(lo1, a0) + min(hi1, a1)), lo1, hi1)
    t = b * s + f
    if t < lo2:
        t = lo2
        s = _clamp(b * t - c, lo1, hi1)
    elif t > hi2:
        t = hi2
        s = _clamp(b * t - c, lo1, hi1)
    return s, t


def segment_segment(p1: np.ndarray, u1: np.ndarray, lo1: float, hi1: float,
                    p2: np.ndarray, u2: np.ndarray, lo2: float, hi2: float
                    ) -> tuple[float, np.ndarray, float, float]:
    """Squared distance between two segments and ``(g, s, t)`` for its gradient:

    ``dD/dp1 = g``, ``dD/du1 = s g``, ``dD/dp2 = -g``, ``dD/du2 = -t g`` (envelope theorem).
    """
    s, t = segment_params(p1, u1, lo1, hi1, p2, u2, lo2, hi2)
    delta = (p1 + s * u1) - (p2 + t * u2)
    return float(delta @ delta), 2.0 * delta, s, t


def sqrt_safe(D: float) -> float:
    return math.sqrt(D) if D > 0.0 else 0.0
