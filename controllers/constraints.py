"""Vector-field-inequality (VFI) constraint rows, paper Eqs. (2)-(5), and joint limits.

For a distance-like function h(q, t) (signed distance for planes, squared distance D = d**2
otherwise) with ``h_dot = J_h qdot + zeta``:

- restricted zone (stay out, h >= h_safe):  ``-J_h qdot <= eta_d (h - h_safe) + zeta_safe``
- safe zone       (stay in,  h <= h_safe):  `` J_h qdot <= eta_d (h_safe - h) - zeta_safe``

with ``zeta_safe = zeta - h_safe_dot``. Every row is divided by a positive scale (2*max(d, d_safe)
for squared distances) so that all rows are in distance-rate units (m/s), which makes the rows
comparable, conditions the QP and makes "violation" mean the same thing for every row. Dividing an
inequality by a positive number does not change it.

Features are either attached to a robot (their motion enters through that robot's joints, so a
primitive on another robot couples both robots in the centralized QP) or move on their own
(``velocity`` / ``omega``: their motion enters through the residual zeta).
Each constraint writes its rows into preallocated arrays; nothing is allocated per row beyond
small temporaries.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Sequence

import numpy as np

from . import geometry

RESTRICTED = "restricted"
SAFE = "safe"
# Row scales are 2 max(d, d_safe, ROW_SCALE_FLOOR) for squared distances: the floor keeps a row
# finite when a distance and its d_safe are both zero (m).
ROW_SCALE_FLOOR = 1e-4
# Right-hand side of a row that cannot bind this cycle (0 qdot <= this), in m/s.
INACTIVE_ROW_BOUND = 1e3


# --------------------------------------------------------------------------- features
@dataclass
class RobotPoint:
    """The origin of a robot frame: ``frame`` is 'tip' (tool tip) or 'shaft' (distal shaft end)."""

    robot: int
    frame: str = "tip"


@dataclass
class RobotShaft:
    """A robot's tool shaft: the segment shaft_p + s*shaft_u, s in [-shaft_length, 0]."""

    robot: int


@dataclass
class WorldPoint:
    """A point that moves on its own (a tracked organ point, an entry point)."""

    position: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.position = np.asarray(self.position, dtype=float).reshape(3)
        self.velocity = np.asarray(self.velocity, dtype=float).reshape(3)


@dataclass
class WorldLine:
    """A line (segment for s in [lo, hi]) through ``point`` along unit ``direction``; it may
    translate (``velocity`` of the point) and rotate (``omega``)."""

    point: np.ndarray
    direction: np.ndarray
    lo: float = -1.0
    hi: float = 1.0
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.point = np.asarray(self.point, dtype=float).reshape(3)
        d = np.asarray(self.direction, dtype=float).reshape(3)
        self.direction = d / np.linalg.norm(d)
        self.velocity = np.asarray(self.velocity, dtype=float).reshape(3)
        self.omega = np.asarray(self.omega, dtype=float).reshape(3)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs several microseconds on 3-vectors; this is the same thing, cheaper.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


# --------------------------------------------------------------------------- base class
class Constraint:
    """Base class: ``rows`` inequality rows ``W qdot <= w`` over the robots in ``robots``."""

    kind = "constraint"
    rows = 1

    def __init__(self, name: str, zone: str, d_safe: float, eta_d: float):
        if zone not in (RESTRICTED, SAFE):
            raise ValueError(f"{name}: zone must be 'restricted' or 'safe', not {zone!r}")
        if not (np.isfinite(d_safe) and d_safe >= 0.0 and np.isfinite(eta_d) and eta_d >= 0.0):
            raise ValueError(f"{name}: d_safe and eta_d must be finite and >= 0")
        self.name = name
        self.zone = zone
        self.d_safe = float(d_safe)
        self.d_safe_rate = 0.0
        self.eta_d = float(eta_d)
        self.names = [name]
        self.cols: list[slice] = []

    robots: tuple[int, ...] = ()
    # Per row: whether the row's function is smooth over a control step, so that the QP's drift
    # compensation applies to it (None: every row).
    smooth_rows: tuple[bool, ...] | None = None
    # Rows whose distance is reported on its own in summaries (None: every row); the others
    # repeat the distance of a reported row.
    reported_rows: tuple[int, ...] | None = None

    def bind(self, cols: Sequence[slice], slack: np.ndarray | None = None, scale: np.ndarray | None = None) -> None:
        """Called once by the QP with each robot's column slice, and views where ``evaluate``
        writes each row's slack g (>= 0 when the constraint holds; d - d_safe or d_safe - d for
        planes, D - D_safe or D_safe - D for squared distances) and its row scale sigma."""
        self.cols = list(cols)
        self._slack = np.zeros(self.rows) if slack is None else slack
        self._scale = np.ones(self.rows) if scale is None else scale

    @property
    def slack(self) -> np.ndarray:
        """Per row, the slack g of the last ``evaluate`` (>= 0 when the row's constraint holds)."""
        return self._slack

    def evaluate(self, kins, W: np.ndarray, w: np.ndarray, dist: np.ndarray) -> None:
        """Fill ``W`` (rows x n_total, zeroed outside this constraint's robots), ``w`` and the
        reported distance ``dist`` (m) at the kinematic state ``kins``."""
        raise NotImplementedError

    def _scalar_row(self, h: float, h_safe: float, zeta: float, scale: float,
                    W: np.ndarray, w: np.ndarray) -> None:
        """Finish one row whose J_h has been written into W[0] (unscaled)."""
        zeta_safe = zeta - self.d_safe_rate_h(h_safe)
        self._scale[0] = scale
        if self.zone == RESTRICTED:
            W[0] *= -1.0 / scale
            w[0] = (self.eta_d * (h - h_safe) + zeta_safe) / scale
            self._slack[0] = h - h_safe
        else:
            W[0] *= 1.0 / scale
            w[0] = (self.eta_d * (h_safe - h) - zeta_safe) / scale
            self._slack[0] = h_safe - h

    def d_safe_rate_h(self, h_safe: float) -> float:
        return 0.0 if self.d_safe_rate == 0.0 else 2.0 * self.d_safe * self.d_safe_rate


def _point(kins, feat):
    """Value, frame Jacobian of a robot point feature."""
    k = kins[feat.robot]
    if feat.frame == "tip":
        return k.t, k.J6
    return k.shaft_p, k.J6_shaft


# --------------------------------------------------------------------------- point-plane
class PointPlane(Constraint):
    """A robot point against one or more planes {x : n.x = c} (signed distance d = n.x - c).

    Restricted zone (the default): the point stays on the side the normal points to, at least
    d_safe away. A cuboid is six such planes with inward normals. Planes may translate with
    ``plane_velocity`` (residual zeta = -n . v).
    """

    kind = "point_plane"

    def __init__(self, name: str, point: RobotPoint, normals, offsets, plane_names=None,
                 zone: str = RESTRICTED, d_safe: float = 0.0, eta_d: float = 1.0):
        super().__init__(name, zone, d_safe, eta_d)
        N = np.atleast_2d(np.asarray(normals, dtype=float))
        if N.shape[1] != 3:
            raise ValueError(f"{name}: normals must be (k, 3)")
        norms = np.linalg.norm(N, axis=1)
        if np.any(norms < 1e-12) or not np.all(np.isfinite(N)):
            raise ValueError(f"{name}: plane normals must be finite and non-zero")
        self.N = N / norms[:, None]
        self.c = np.asarray(offsets, dtype=float).reshape(len(self.N))
        self.rows = len(self.N)
        self.point = point
        self.robots = (point.robot,)
        self._N = np.ascontiguousarray(self.N)
        self._negN = -self._N
        self.plane_velocity = np.zeros((self.rows, 3))
        if plane_names is None:
            plane_names = [f"{i}" for i in range(self.rows)]
        # a plane named None is the constraint's own name (one plane, as a workcell file names it)
        self.names = [name if p is None else f"{name}/{p}" for p in plane_names]

    @property
    def plane_velocity(self) -> np.ndarray:
        """(k, 3) m/s: translation velocity of each plane (moving on its own)."""
        return self._plane_velocity

    @plane_velocity.setter
    def plane_velocity(self, v) -> None:
        self._plane_velocity = np.broadcast_to(np.asarray(v, dtype=float), (self.rows, 3)).copy()
        self._plane_velocity.flags.writeable = False  # assign a new array: zeta is cached here
        self._zeta = -np.einsum("ij,ij->i", self.N, self._plane_velocity)
        self._moving = bool(self._zeta.any())

    def evaluate(self, kins, W, w, dist):
        x, J6 = _point(kins, self.point)
        d = self._N @ x
        d -= self.c
        dist[:] = d
        cols = self.cols[self.point.robot]
        d -= self.d_safe
        if self.zone == RESTRICTED:
            self._slack[:] = d
        else:
            np.negative(d, out=self._slack)
        d *= self.eta_d
        if self.zone == RESTRICTED:
            W[:, cols] = self._negN @ J6[:3]
            w[:] = d
            if self._moving:
                w += self._zeta
        else:
            W[:, cols] = self._N @ J6[:3]
            np.negative(d, out=w)
            if self._moving:
                w -= self._zeta
        if self.d_safe_rate:  # zeta_safe = zeta - d_safe_dot (a growing d_safe tightens a restricted zone)
            w += -self.d_safe_rate if self.zone == RESTRICTED else self.d_safe_rate


# --------------------------------------------------------------------------- squared distances
class PointPoint(Constraint):
    """Robot point a vs point b (robot-attached or moving on its own); squared distance."""

    kind = "point_point"

    def __init__(self, name, a: RobotPoint, b, zone=RESTRICTED, d_safe=0.0, eta_d=1.0):
        super().__init__(name, zone, d_safe, eta_d)
        self.a, self.b = a, b
        self.robots = tuple(f.robot for f in (a, b) if isinstance(f, RobotPoint))

    def evaluate(self, kins, W, w, dist):
        xa, Ja = _point(kins, self.a)
        if isinstance(self.b, RobotPoint):
            xb, Jb = _point(kins, self.b)
        else:
            xb, Jb = self.b.position, None
        D, g = geometry.point_point(xa, xb)
        d = geometry.sqrt_safe(D)
        dist[0] = d
        row = W[0]
        row[self.cols[self.a.robot]] += g @ Ja[:3]
        zeta = 0.0
        if Jb is not None:
            row[self.cols[self.b.robot]] -= g @ Jb[:3]
        else:
            zeta = -float(g @ self.b.velocity)
        self._scalar_row(D, self.d_safe ** 2, zeta, 2.0 * max(d, self.d_safe, ROW_SCALE_FLOOR), W, w)


class PointLine(Constraint):
    """Point vs infinite line, squared distance. With ``line`` a robot shaft and ``point`` a
    WorldPoint in the safe zone this is the entry sphere (the shaft stays within d_safe of the
    entry point); with a robot point vs a world line it keeps a tool tip away from a line."""

    kind = "point_line"

    def __init__(self, name, point, line, zone=RESTRICTED, d_safe=0.0, eta_d=1.0):
        super().__init__(name, zone, d_safe, eta_d)
        self.point, self.line = point, line
        self.robots = tuple(sorted({f.robot for f in (point, line) if isinstance(f, (RobotPoint, RobotShaft))}))
        self._entry_sphere = isinstance(point, WorldPoint) and isinstance(line, RobotShaft)
        self._g6 = np.zeros(6)

    def _evaluate_entry(self, kins, W, w, dist):
        """World point vs robot shaft (the entry sphere) in plain floats: one Jacobian product."""
        k = kins[self.line.robot]
        x0, x1, x2 = self.point.position.tolist()
        p0, p1, p2 = k.shaft_p.tolist()
        u0, u1, u2 = k.shaft_u.tolist()
        v0, v1, v2 = x0 - p0, x1 - p1, x2 - p2
        vu = v0 * u0 + v1 * u1 + v2 * u2
        w0, w1, w2 = v0 - vu * u0, v1 - vu * u1, v2 - vu * u2
        D = w0 * w0 + w1 * w1 + w2 * w2
        d = math.sqrt(D)
        dist[0] = d
        # dD/dp = -2w, dD/du = -2 vu w -> angular part u x dD/du = -2 vu (u x w)
        c = -2.0 * vu
        g6 = self._g6
        g6[0], g6[1], g6[2] = -2.0 * w0, -2.0 * w1, -2.0 * w2
        g6[3] = c * (u1 * w2 - u2 * w1)
        g6[4] = c * (u2 * w0 - u0 * w2)
        g6[5] = c * (u0 * w1 - u1 * w0)
        v0_, v1_, v2_ = self.point.velocity.tolist()
        zeta = 2.0 * (w0 * v0_ + w1 * v1_ + w2 * v2_)
        W[0, self.cols[self.line.robot]] = g6 @ k.J6_shaft
        self._scalar_row(D, self.d_safe * self.d_safe, zeta, 2.0 * max(d, self.d_safe, ROW_SCALE_FLOOR), W, w)

    def evaluate(self, kins, W, w, dist):
        if self._entry_sphere:
            return self._evaluate_entry(kins, W, w, dist)
        if isinstance(self.point, RobotPoint):
            x, Jx = _point(kins, self.point)
            vx = None
        else:
            x, Jx, vx = self.point.position, None, self.point.velocity
        if isinstance(self.line, RobotShaft):
            k = kins[self.line.robot]
            p, u, Jl = k.shaft_p, k.shaft_u, k.J6_shaft
        else:
            p, u, Jl = self.line.point, self.line.direction, None
        D, g_x, g_u = geometry.point_line(x, p, u)
        d = geometry.sqrt_safe(D)
        dist[0] = d
        row = W[0]
        zeta = 0.0
        if Jx is not None:
            row[self.cols[self.point.robot]] += g_x @ Jx[:3]
        else:
            zeta += float(g_x @ vx)
        if Jl is not None:
            row[self.cols[self.line.robot]] += -g_x @ Jl[:3] + _cross(u, g_u) @ Jl[3:]
        else:
            zeta += float(-g_x @ self.line.velocity + g_u @ _cross(self.line.omega, u))
        self._scalar_row(D, self.d_safe ** 2, zeta, 2.0 * max(d, self.d_safe, ROW_SCALE_FLOOR), W, w)


def entry_sphere(name: str, robot: int, center, radius: float, eta_d: float = 1.0) -> PointLine:
    """The paper's entry sphere: the robot's shaft line stays within ``radius`` of ``center``."""
    return PointLine(name, WorldPoint(center), RobotShaft(robot), zone=SAFE, d_safe=radius, eta_d=eta_d)


class LineLine(Constraint):
    """Shaft vs shaft (or vs a world segment), restricted zone: one row per smooth branch of the
    segment-segment squared distance (``geometry.segment_branches``), all kept at d_safe.

    Rows: ``name`` (the interior closest pair; a row that cannot bind, ``0 <= INACTIVE_ROW_BOUND``,
    when there is none), then ``name/a_lo``, ``name/a_hi``, ``name/b_lo``, ``name/b_hi`` (an end of
    one segment against the other segment; for a robot shaft ``lo`` is the proximal end and ``hi``
    the distal end). Why five rows: near parallel the segment distance is the minimum of the end
    branches, and the closest pair alternates between them from one step to the next; one row that
    linearises whichever branch is closest now lets the other branch lose ground every step (the
    shafts passed through each other that way). Keeping every branch at d_safe is the same
    feasible set (the distance is their minimum) with every branch's own linearisation. Every row
    reports the segment distance itself as its distance. With both lines on robots, the rows span
    both robots' joints (the paper's shaft-shaft constraint).
    """

    kind = "line_line"
    rows = 5
    BRANCHES = ("", "/a_lo", "/a_hi", "/b_lo", "/b_hi")

    def __init__(self, name, a, b, zone=RESTRICTED, d_safe=0.0, eta_d=1.0):
        super().__init__(name, zone, d_safe, eta_d)
        self.a, self.b = a, b
        self.robots = tuple(sorted({f.robot for f in (a, b) if isinstance(f, RobotShaft)}))
        self.names = [name + br for br in self.BRANCHES]
        # the interior branch appears and disappears (it is not one smooth function of q over a
        # step): no drift compensation on it; the end branches are smooth (C1, bounded curvature)
        self.smooth_rows = (False, True, True, True, True)
        self.reported_rows = (0,)
        self._ga = np.zeros((self.rows, 6))
        self._gb = np.zeros((self.rows, 6))

    @staticmethod
    def _line(kins, f):
        if isinstance(f, RobotShaft):
            k = kins[f.robot]
            return k.shaft_p, k.shaft_u, -k.shaft_length, 0.0, k.J6_shaft
        return f.point, f.direction, f.lo, f.hi, None

    def evaluate(self, kins, W, w, dist):
        p1, u1, lo1, hi1, J1 = self._line(kins, self.a)
        p2, u2, lo2, hi2, J2 = self._line(kins, self.b)
        branches = geometry.segment_branches(p1, u1, lo1, hi1, p2, u2, lo2, hi2)
        d = geometry.sqrt_safe(min(br[2] for br in branches))
        dist[:] = d
        ds = self.d_safe
        h_safe = ds * ds
        rate_h = self.d_safe_rate_h(h_safe)
        ga, gb = self._ga, self._gb
        ux, uy, uz = u1.tolist()
        vx, vy, vz = u2.tolist()
        rx, ry, rz = (p1 - p2).tolist()
        restricted = self.zone == RESTRICTED
        zetas = [0.0] * self.rows
        for r, (s, t, D) in enumerate(branches):
            if D == math.inf:  # no interior pair: a row that cannot bind
                ga[r] = 0.0
                gb[r] = 0.0
                w[r] = INACTIVE_ROW_BOUND
                self._scale[r] = 1.0
                self._slack[r] = INACTIVE_ROW_BOUND
                continue
            gx = 2.0 * (rx + s * ux - t * vx)
            gy = 2.0 * (ry + s * uy - t * vy)
            gz = 2.0 * (rz + s * uz - t * vz)
            scale = 2.0 * max(math.sqrt(D), ds, ROW_SCALE_FLOOR)
            sign = (-1.0 if restricted else 1.0) / scale
            # dD = g.(dp1 + s du1) - g.(dp2 + t du2), du = omega x u: the angular part is s (u x g)
            ga[r, 0], ga[r, 1], ga[r, 2] = sign * gx, sign * gy, sign * gz
            ga[r, 3] = sign * s * (uy * gz - uz * gy)
            ga[r, 4] = sign * s * (uz * gx - ux * gz)
            ga[r, 5] = sign * s * (ux * gy - uy * gx)
            gb[r, 0], gb[r, 1], gb[r, 2] = -sign * gx, -sign * gy, -sign * gz
            gb[r, 3] = -sign * t * (vy * gz - vz * gy)
            gb[r, 4] = -sign * t * (vz * gx - vx * gz)
            gb[r, 5] = -sign * t * (vx * gy - vy * gx)
            zeta = 0.0
            if J1 is None:  # a world segment moving on its own: its motion enters through zeta
                zeta += float(ga[r, :3] @ self.a.velocity + ga[r, 3:] @ self.a.omega)
            if J2 is None:
                zeta += float(gb[r, :3] @ self.b.velocity + gb[r, 3:] @ self.b.omega)
            zetas[r] = zeta
            self._scale[r] = scale
            if restricted:
                w[r] = (self.eta_d * (D - h_safe) - rate_h) / scale
                self._slack[r] = D - h_safe
            else:
                w[r] = (self.eta_d * (h_safe - D) + rate_h) / scale
                self._slack[r] = h_safe - D
        # rows were written already divided by the scale and signed for the zone: W = sign*g @ J,
        # and zeta (unscaled) moves to the right-hand side as -sign*scale*zeta/scale = -(signed zeta)
        if J1 is not None:
            W[:, self.cols[self.a.robot]] += ga @ J1
        if J2 is not None:
            W[:, self.cols[self.b.robot]] += gb @ J2
        for r, z in enumerate(zetas):
            if z:
                w[r] -= z


def shaft_shaft(name: str, robot_a: int, robot_b: int, d_safe: float, eta_d: float = 1.0) -> LineLine:
    return LineLine(name, RobotShaft(robot_a), RobotShaft(robot_b), zone=RESTRICTED, d_safe=d_safe, eta_d=eta_d)


# --------------------------------------------------------------------------- joint limits
class JointLimits:
    """Joint position limits as VFI rows on each joint, q_min + m <= q <= q_max - m:

    ``-qdot <= eta_d (q - q_min - m)`` and ``qdot <= eta_d (q_max - m - q)``. They are simple
    bounds, so the QP applies them as OSQP variable bounds together with the velocity limits
    (2 n rows of W, 0 extra rows in the solver).
    """

    kind = "joint_limits"

    def __init__(self, name: str, robot: int, eta_d: float = 1.0, margin: float = 0.0):
        self.name = name
        self.robot = robot
        self.eta_d = float(eta_d)
        self.margin = float(margin)
