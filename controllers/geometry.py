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

from .jit import jit as _jit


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


_clamp = _jit(_clamp, "float64(float64, float64, float64)")

# Below this |u1 x u2| (rad) two segments count as parallel and have no interior closest pair
# (their distance is then attained at an end, see ``segment_branches``). The interior pair's
# parameters are computed without cancellation (below), accurate to rounding at 1e-12 rad.
INTERIOR_MIN_SIN = 1e-15


def segment_branches(p1, u1, lo1: float, hi1: float, p2, u2, lo2: float, hi2: float
                     ) -> list[tuple[float, float, float]]:
    """The five smooth branches of the squared distance between segments p1 + s u1, s in
    [lo1, hi1], and p2 + t u2, t in [lo2, hi2] (u1, u2 unit), as ``(s, t, D)`` each:

    0. the interior pair (the infinite lines' closest points, when both lie strictly inside the
       segments and the lines are at least ``INTERIOR_MIN_SIN`` from parallel); ``D = inf`` and
       ``s = t = nan`` when there is none;
    1. s = lo1 (end of segment 1) against segment 2;   2. s = hi1 against segment 2;
    3. t = lo2 (end of segment 2) against segment 1;   4. t = hi2 against segment 1.

    The segment distance is the minimum of the five (the minimiser of a convex quadratic over a
    box is interior or on an edge, and each edge is one end of a segment against the other).
    Every branch is differentiable with the same envelope-theorem gradient: with
    ``delta = p1 + s u1 - p2 - t u2``, ``dD/dp1 = 2 delta``, ``dD/du1 = 2 s delta``,
    ``dD/dp2 = -2 delta``, ``dD/du2 = -2 t delta`` (an end's own parameter is a constant; the
    other is the unique minimiser of a strictly convex function). Near parallel the closest pair
    jumps between the branches from one instant to the next, so a constraint that keeps *all*
    branches at d_safe holds there, where one linearised minimum does not.
    (The arithmetic is ``branches``, compiled; the constraint rows call it directly.)
    """
    out = np.empty((5, 3))
    branches(tuple(float(v) for v in p1), tuple(float(v) for v in u1), float(lo1), float(hi1),
             tuple(float(v) for v in p2), tuple(float(v) for v in u2), float(lo2), float(hi2), out)
    return [tuple(r) for r in out.tolist()]


def _branches(p1, u1, lo1, hi1, p2, u2, lo2, hi2, out):
    """``segment_branches`` into ``out`` (5 x 3, rows (s, t, D)), for 3-tuples of floats."""
    ax, ay, az = p1
    ux, uy, uz = u1
    bx, by, bz = p2
    vx, vy, vz = u2
    rx, ry, rz = ax - bx, ay - by, az - bz
    b = ux * vx + uy * vy + uz * vz
    c = ux * rx + uy * ry + uz * rz
    f = vx * rx + vy * ry + vz * rz
    a = ux * ux + uy * uy + uz * uz  # 1 up to rounding; kept so that (s, t) are exact minimisers
    e = vx * vx + vy * vy + vz * vz
    # Interior: n = u1 x u2 = u1 x (u2 - sg u1), and u2 - sg u1 is exact (Sterbenz) when u2 is
    # near +-u1, so |n|^2 = a e - b^2 = sin^2 is accurate even at 1e-12 rad, unlike 1 - b^2; and
    # e u1 - b u2 = u2 x n, so s = (b f - c e) / |n|^2 = -(u2 x n) . r / |n|^2 loses no digits
    # beyond the cancellation in the last dot product.
    sg = 1.0 if b >= 0.0 else -1.0
    dx, dy, dz = vx - sg * ux, vy - sg * uy, vz - sg * uz
    nx, ny, nz = uy * dz - uz * dy, uz * dx - ux * dz, ux * dy - uy * dx
    n2 = nx * nx + ny * ny + nz * nz
    out[0, 0], out[0, 1], out[0, 2] = math.nan, math.nan, math.inf
    if n2 > INTERIOR_MIN_SIN * INTERIOR_MIN_SIN:
        wx, wy, wz = vy * nz - vz * ny, vz * nx - vx * nz, vx * ny - vy * nx
        s = -(wx * rx + wy * ry + wz * rz) / n2
        t = (f + b * s) / e
        if lo1 < s < hi1 and lo2 < t < hi2:
            out[0, 0], out[0, 1], out[0, 2] = s, t, _sq(rx + s * ux - t * vx, ry + s * uy - t * vy, rz + s * uz - t * vz)
    for j in range(2):
        s = lo1 if j == 0 else hi1
        t = _clamp((f + b * s) / e, lo2, hi2)
        out[1 + j, 0], out[1 + j, 1] = s, t
        out[1 + j, 2] = _sq(rx + s * ux - t * vx, ry + s * uy - t * vy, rz + s * uz - t * vz)
    for j in range(2):
        t = lo2 if j == 0 else hi2
        s = _clamp((b * t - c) / a, lo1, hi1)
        out[3 + j, 0], out[3 + j, 1] = s, t
        out[3 + j, 2] = _sq(rx + s * ux - t * vx, ry + s * uy - t * vy, rz + s * uz - t * vz)


def _sq(dx: float, dy: float, dz: float) -> float:
    return dx * dx + dy * dy + dz * dz


_sq = _jit(_sq, "float64(float64, float64, float64)")
V3 = "UniTuple(float64, 3)"
branches = _jit(_branches, f"void({V3}, {V3}, float64, float64, {V3}, {V3}, float64, float64, float64[:, ::1])")


def segment_params(p1: np.ndarray, u1: np.ndarray, lo1: float, hi1: float,
                   p2: np.ndarray, u2: np.ndarray, lo2: float, hi2: float) -> tuple[float, float]:
    """Closest-point parameters (s, t) between two segments: the branch of least distance
    (see ``segment_branches``; for parallel overlapping segments, an end of the overlap)."""
    s, t, _ = min(segment_branches(p1, u1, lo1, hi1, p2, u2, lo2, hi2), key=lambda x: x[2])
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
