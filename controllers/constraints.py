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
Each constraint writes its rows into preallocated arrays as 6-vector gradients per robot frame
(see ``Constraint``), in plain floats; nothing is allocated per row beyond small temporaries.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Sequence

import numpy as np

from . import geometry
from .jit import jit as _jit

RESTRICTED = "restricted"
SAFE = "safe"
# Row scales are 2 max(d, d_safe, ROW_SCALE_FLOOR) for squared distances: the floor keeps a row
# finite when a distance and its d_safe are both zero (m).
ROW_SCALE_FLOOR = 1e-4
# Right-hand side of a row that cannot bind this cycle (0 qdot <= this), in m/s.
INACTIVE_ROW_BOUND = 1e3
# The velocity (and angular velocity) of a feature on a robot, for the kernels: its motion is
# in the robot's Jacobian, not in the residual zeta.
_NO_VELOCITY, _NO_TWIST = (0.0,) * 3, (0.0,) * 6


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


def _cross3(a, b) -> tuple[float, float, float]:
    """a x b for 3-sequences of floats (np.cross costs several microseconds on 3-vectors)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _point(kins, feat) -> tuple[float, float, float]:
    """Position (floats, m) of a robot point feature."""
    k = kins[feat.robot]
    return k.tip_xyz if feat.frame == "tip" else k.shaft_xyz


def frame_jacobian(k, frame: str) -> np.ndarray:
    """The LOCAL_WORLD_ALIGNED frame Jacobian (6 x n) of a robot's 'tip' or 'shaft' frame."""
    return k.J6 if frame == "tip" else k.J6_shaft


# --------------------------------------------------------------------------- base class
class Constraint:
    """Base class: ``rows`` inequality rows ``W qdot <= w`` over the robots in ``robots``.

    Every row is a sum over the robot frames the constraint touches (``frames``: (robot, 'tip' or
    'shaft') pairs) of a 6-vector applied to that frame's Jacobian: ``W[r] = sum_f G_f[r] @ J6_f``
    (kinematics module docstring). ``gradients`` writes the G_f rows, already signed for the zone
    and divided by the row scale, together with w, the distances, slack and scale; the QP chains
    all constraints' gradients through each robot's Jacobians in one product per robot, and
    ``evaluate`` does the same for one constraint into dense rows (off the loop).
    """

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
        self._d_safe_rate = 0.0
        self.eta_d = float(eta_d)
        self.names = [name]
        self.cols: list[slice] = []

    robots: tuple[int, ...] = ()
    frames: tuple[tuple[int, str], ...] = ()
    # Per row: whether the row's function is smooth over a control step, so that the QP's drift
    # compensation applies to it (None: every row).
    smooth_rows: tuple[bool, ...] | None = None
    # Rows whose distance is reported on its own in summaries (None: every row); the others
    # repeat the distance of a reported row.
    reported_rows: tuple[int, ...] | None = None

    def bind(self, cols: Sequence[slice], slack: np.ndarray | None = None, scale: np.ndarray | None = None,
             grads: Sequence[np.ndarray] | None = None) -> None:
        """Called once by the QP with each robot's column slice, and views where ``gradients``
        writes each row's slack g (>= 0 when the constraint holds; d - d_safe or d_safe - d for
        planes, D - D_safe or D_safe - D for squared distances), its row scale sigma and, per entry
        of ``frames``, the (rows x 6) gradient block G_f."""
        self.cols = list(cols)
        self._slack = np.zeros(self.rows) if slack is None else slack
        self._scale = np.ones(self.rows) if scale is None else scale
        self._grads = [np.zeros((self.rows, 6)) for _ in self.frames] if grads is None else list(grads)

    @property
    def slack(self) -> np.ndarray:
        """Per row, the slack g of the last ``evaluate`` (>= 0 when the row's constraint holds)."""
        return self._slack

    def gradients(self, kins, w: np.ndarray, dist: np.ndarray) -> None:
        """Write the gradient blocks bound by ``bind``, ``w`` and the reported distance ``dist``
        (m) at the kinematic state ``kins`` (the control step's path)."""
        raise NotImplementedError

    def evaluate(self, kins, W: np.ndarray, w: np.ndarray, dist: np.ndarray) -> None:
        """Fill ``W`` (rows x n_total, zeroed outside this constraint's robots), ``w`` and the
        reported distance ``dist`` (m) at the kinematic state ``kins``."""
        self.gradients(kins, w, dist)
        for robot in self.robots:
            W[:, self.cols[robot]] = 0.0
        for (robot, frame), G in zip(self.frames, self._grads):
            W[:, self.cols[robot]] += G @ frame_jacobian(kins[robot], frame)

    def _scalar_row(self, h: float, h_safe: float, zeta: float, scale: float, w: np.ndarray) -> float:
        """w, slack and scale of a one-row constraint; returns the factor (-1/scale restricted,
        1/scale safe) that turns the row's unscaled gradient dh into its G rows."""
        zeta_safe = zeta - self.d_safe_rate_h()
        self._scale[0] = scale
        if self.zone == RESTRICTED:
            w[0] = (self.eta_d * (h - h_safe) + zeta_safe) / scale
            self._slack[0] = h - h_safe
            return -1.0 / scale
        w[0] = (self.eta_d * (h_safe - h) - zeta_safe) / scale
        self._slack[0] = h_safe - h
        return 1.0 / scale

    @property
    def d_safe_rate(self) -> float:
        """d(d_safe)/dt, m/s (a safe zone that grows or a restricted one that shrinks; 0 default)."""
        return self._d_safe_rate

    @d_safe_rate.setter
    def d_safe_rate(self, rate) -> None:
        r = np.asarray(rate, dtype=float)
        if r.size != 1:
            raise ValueError(f"{self.name}: d_safe_rate must be one number, got shape {r.shape}")
        self._d_safe_rate = float(r.reshape(()))   # (a NaN stays a NaN: the step refuses it)

    def d_safe_rate_h(self) -> float:
        """d(h_safe)/dt for a squared-distance row: 2 d_safe d(d_safe)/dt."""
        return 0.0 if self.d_safe_rate == 0.0 else 2.0 * self.d_safe * self.d_safe_rate


def _row_scale(d: float, d_safe: float) -> float:
    """Row scale of a squared-distance row: 2 max(d, d_safe, ROW_SCALE_FLOOR)."""
    return 2.0 * max(d, d_safe, ROW_SCALE_FLOOR)


# --------------------------------------------------------------------------- point-plane
class PointPlane(Constraint):
    """A robot point against one or more planes {x : n.x = c} (signed distance d = n.x - c).

    Restricted zone (the default): the point stays on the side the normal points to, at least
    d_safe away. A cuboid is six such planes with inward normals. Planes may translate with
    ``plane_velocity`` (residual zeta = -n . v). The normals are fixed at construction (their
    gradient rows, -n or n, are written once at ``bind``); offsets ``c`` may change between steps.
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
        self.rows = len(self.N)
        self.c = np.asarray(offsets, dtype=float).reshape(len(self.N))
        self.point = point
        self.robots = (point.robot,)
        self.frames = ((point.robot, point.frame),)
        self._N = np.ascontiguousarray(self.N)
        self.plane_velocity = np.zeros((self.rows, 3))
        if plane_names is None:
            plane_names = [f"{i}" for i in range(self.rows)]
        # a plane named None is the constraint's own name (one plane, as a workcell file names it)
        self.names = [name if p is None else f"{name}/{p}" for p in plane_names]

    def bind(self, cols, slack=None, scale=None, grads=None) -> None:
        super().bind(cols, slack, scale, grads)
        G = self._grads[0]
        G[:] = 0.0
        G[:, :3] = -self._N if self.zone == RESTRICTED else self._N   # d_dot = n . v_point
        self._scale[:] = 1.0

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

    @property
    def c(self) -> np.ndarray:
        """(k,) plane offsets, m (may be assigned between steps; kept as a float array)."""
        return self._c

    @c.setter
    def c(self, offsets) -> None:
        c = np.ascontiguousarray(offsets, dtype=float)
        if c.shape != (self.rows,):
            raise ValueError(f"{self.name}: {self.rows} plane offsets expected, got shape {c.shape}")
        self._c = c

    def gradients(self, kins, w, dist):
        _plane_rows(self._N, self._c, _point(kins, self.point), self.d_safe, self.eta_d, self._zeta, self._moving,
                    self._d_safe_rate, self.zone == RESTRICTED, dist, self._slack, w)


def _plane_rows(N, c, p, d_safe, eta_d, zeta, moving, rate, restricted, dist, g, w):
    """PointPlane's rows: the signed distances, the slack and w (the gradients are constant)."""
    for r in range(N.shape[0]):
        d = (N[r, 0] * p[0] + N[r, 1] * p[1] + N[r, 2] * p[2]) - c[r]
        dist[r] = d
        if restricted:
            # -n.J qdot <= eta_d (d - d_safe) + zeta - d_safe_dot
            g[r] = d - d_safe
            wr = g[r] * eta_d
            if moving:
                wr += zeta[r]
            if rate != 0.0:
                wr -= rate
        else:
            # n.J qdot <= eta_d (d_safe - d) - zeta + d_safe_dot
            g[r] = d_safe - d
            wr = g[r] * eta_d
            if moving:
                wr -= zeta[r]
            if rate != 0.0:
                wr += rate
        w[r] = wr


_plane_rows = _jit(_plane_rows, "void(float64[:, ::1], float64[::1], UniTuple(float64, 3), float64, float64, "
                                "float64[::1], boolean, float64, boolean, float64[:], float64[:], float64[:])")


# --------------------------------------------------------------------------- squared distances
class PointPoint(Constraint):
    """Robot point a vs point b (robot-attached or moving on its own); squared distance."""

    kind = "point_point"

    def __init__(self, name, a: RobotPoint, b, zone=RESTRICTED, d_safe=0.0, eta_d=1.0):
        super().__init__(name, zone, d_safe, eta_d)
        self.a, self.b = a, b
        self.robots = tuple(dict.fromkeys(f.robot for f in (a, b) if isinstance(f, RobotPoint)))
        self.frames = tuple((f.robot, f.frame) for f in (a, b) if isinstance(f, RobotPoint))

    def gradients(self, kins, w, dist):
        ax, ay, az = _point(kins, self.a)
        robot_b = isinstance(self.b, RobotPoint)
        bx, by, bz = _point(kins, self.b) if robot_b else self.b.position.tolist()
        dx, dy, dz = ax - bx, ay - by, az - bz
        D = dx * dx + dy * dy + dz * dz
        d = geometry.sqrt_safe(D)
        dist[0] = d
        # dD/dxa = 2 delta = -dD/dxb
        zeta = 0.0 if robot_b else -2.0 * (dx * self.b.velocity[0] + dy * self.b.velocity[1]
                                           + dz * self.b.velocity[2])
        c = 2.0 * self._scalar_row(D, self.d_safe ** 2, zeta, _row_scale(d, self.d_safe), w)
        self._grads[0][0] = (c * dx, c * dy, c * dz, 0.0, 0.0, 0.0)
        if robot_b:
            self._grads[1][0] = (-c * dx, -c * dy, -c * dz, 0.0, 0.0, 0.0)


class PointLine(Constraint):
    """Point vs infinite line, squared distance. With ``line`` a robot shaft and ``point`` a
    WorldPoint in the safe zone this is the entry sphere (the shaft stays within d_safe of the
    entry point); with a robot point vs a world line it keeps a tool tip away from a line."""

    kind = "point_line"

    def __init__(self, name, point, line, zone=RESTRICTED, d_safe=0.0, eta_d=1.0):
        super().__init__(name, zone, d_safe, eta_d)
        self.point, self.line = point, line
        self.robots = tuple(sorted({f.robot for f in (point, line) if isinstance(f, (RobotPoint, RobotShaft))}))
        frames = []
        if isinstance(point, RobotPoint):
            frames.append((point.robot, point.frame))
        if isinstance(line, RobotShaft):
            frames.append((line.robot, "shaft"))
        self.frames = tuple(frames)

    def bind(self, cols, slack=None, scale=None, grads=None) -> None:
        super().bind(cols, slack, scale, grads)
        self._spare = np.zeros((2, 1, 6))   # the gradient blocks of features on no robot

    def gradients(self, kins, w, dist):
        robot_point = isinstance(self.point, RobotPoint)
        robot_line = isinstance(self.line, RobotShaft)
        x = _point(kins, self.point) if robot_point else tuple(self.point.position.tolist())
        if robot_line:
            k = kins[self.line.robot]
            p, u, twist = k.shaft_xyz, k.shaft_dir, _NO_TWIST
        else:
            p, u = tuple(self.line.point.tolist()), tuple(self.line.direction.tolist())
            twist = (*self.line.velocity.tolist(), *self.line.omega.tolist())
        vx = _NO_VELOCITY if robot_point else tuple(self.point.velocity.tolist())
        gp = self._grads[0] if robot_point else self._spare[0]
        gl = self._grads[1 if robot_point else 0] if robot_line else self._spare[1]
        h_safe = self.d_safe * self.d_safe
        _point_line_row(x, p, u, vx, twist, robot_point, robot_line, self.d_safe, h_safe, self.d_safe_rate_h(),
                        self.eta_d, self.zone == RESTRICTED, w, self._slack, self._scale, dist, gp, gl)


def _point_line_row(x, p, u, vx, twist, robot_point, robot_line, ds, h_safe, rate_h, eta_d, restricted,
                    w, slack, scale, dist, gp, gl):
    """PointLine's row: the gradient blocks of the point (``gp``) and of the line (``gl``), w,
    slack, scale and the distance. ``vx``: the velocity of a point moving on its own; ``twist``:
    (v, omega) of a line moving on its own (unused for robot features)."""
    # D = |w|^2, w = v - (v.u) u, v = x - p: dD/dx = 2w = -dD/dp, dD/du = -2 (v.u) w, and
    # du/dt = omega x u, so the angular part of a robot line's gradient is u x dD/du
    v0, v1, v2 = x[0] - p[0], x[1] - p[1], x[2] - p[2]
    vu = v0 * u[0] + v1 * u[1] + v2 * u[2]
    w0, w1, w2 = v0 - vu * u[0], v1 - vu * u[1], v2 - vu * u[2]
    D = w0 * w0 + w1 * w1 + w2 * w2
    d = math.sqrt(D) if D > 0.0 else 0.0
    dist[0] = d
    gx0, gx1, gx2 = 2.0 * w0, 2.0 * w1, 2.0 * w2
    gu0, gu1, gu2 = -2.0 * vu * w0, -2.0 * vu * w1, -2.0 * vu * w2
    zeta = 0.0 if robot_point else gx0 * vx[0] + gx1 * vx[1] + gx2 * vx[2]
    if not robot_line:
        # du/dt = omega x u
        du0 = twist[4] * u[2] - twist[5] * u[1]
        du1 = twist[5] * u[0] - twist[3] * u[2]
        du2 = twist[3] * u[1] - twist[4] * u[0]
        zeta += -(gx0 * twist[0] + gx1 * twist[1] + gx2 * twist[2]) + gu0 * du0 + gu1 * du1 + gu2 * du2
    # Constraint._scalar_row
    sc = 2.0 * max(d, ds, ROW_SCALE_FLOOR)
    zeta_safe = zeta - rate_h
    scale[0] = sc
    if restricted:
        w[0] = (eta_d * (D - h_safe) + zeta_safe) / sc
        slack[0] = D - h_safe
        c = -1.0 / sc
    else:
        w[0] = (eta_d * (h_safe - D) - zeta_safe) / sc
        slack[0] = h_safe - D
        c = 1.0 / sc
    gp[0, 0], gp[0, 1], gp[0, 2] = c * gx0, c * gx1, c * gx2   # (its angular part stays 0 from bind)
    # u x gu
    a0, a1, a2 = u[1] * gu2 - u[2] * gu1, u[2] * gu0 - u[0] * gu2, u[0] * gu1 - u[1] * gu0
    gl[0, 0], gl[0, 1], gl[0, 2], gl[0, 3], gl[0, 4], gl[0, 5] = -c * gx0, -c * gx1, -c * gx2, c * a0, c * a1, c * a2


_point_line_row = _jit(_point_line_row, "void(UniTuple(float64, 3), UniTuple(float64, 3), UniTuple(float64, 3), "
                                        "UniTuple(float64, 3), UniTuple(float64, 6), boolean, boolean, float64, "
                                        "float64, float64, float64, boolean, float64[:], float64[:], float64[:], "
                                        "float64[:], float64[:, :], float64[:, :])")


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
        self.frames = tuple((f.robot, "shaft") for f in (a, b) if isinstance(f, RobotShaft))
        self.names = [name + br for br in self.BRANCHES]
        # the interior branch appears and disappears (it is not one smooth function of q over a
        # step): no drift compensation on it; the end branches are smooth (C1, bounded curvature)
        self.smooth_rows = (False, True, True, True, True)
        self.reported_rows = (0,)

    @staticmethod
    def _line(kins, f):
        if isinstance(f, RobotShaft):
            k = kins[f.robot]
            return k.shaft_xyz, k.shaft_dir, -k.shaft_length, 0.0
        return tuple(f.point.tolist()), tuple(f.direction.tolist()), float(f.lo), float(f.hi)

    def bind(self, cols, slack=None, scale=None, grads=None) -> None:
        super().bind(cols, slack, scale, grads)
        self._branches = np.zeros((5, 3))
        self._spare = np.zeros((2, 5, 6))   # the gradient blocks of segments on no robot

    def gradients(self, kins, w, dist):
        p1, u1, lo1, hi1 = self._line(kins, self.a)
        p2, u2, lo2, hi2 = self._line(kins, self.b)
        robot_a, robot_b = isinstance(self.a, RobotShaft), isinstance(self.b, RobotShaft)
        twist_a = _NO_TWIST if robot_a else (*self.a.velocity.tolist(), *self.a.omega.tolist())
        twist_b = _NO_TWIST if robot_b else (*self.b.velocity.tolist(), *self.b.omega.tolist())
        ga = self._grads[0] if robot_a else self._spare[0]
        gb = self._grads[1 if robot_a else 0] if robot_b else self._spare[1]
        # (two calls, not one: a compiled function calling geometry's would keep a stale copy of
        # it in numba's cache when only geometry.py changes, see jit.jit)
        geometry.branches(p1, u1, lo1, hi1, p2, u2, lo2, hi2, self._branches)
        _line_line_rows(p1, u1, p2, u2, twist_a, twist_b, self.d_safe, self.d_safe_rate_h(),
                        self.eta_d, self.zone == RESTRICTED, self._branches, w, self._slack, self._scale, dist, ga, gb)




def _line_line_rows(p1, u1, p2, u2, twist_a, twist_b, ds, rate_h, eta_d, restricted, br, w, slack, scale, dist,
                    ga, gb):
    """LineLine's five rows (see the class): each branch's gradient blocks for both segments
    (``ga``, ``gb``: signed for the zone and divided by the row scale), w, slack and scale, and
    the segment distance in ``dist``. ``twist_a``/``twist_b``: (v, omega) of a segment that
    moves on its own (zero for a robot's shaft: its motion is in the Jacobian); ``br``: the
    segment branches (``geometry.branches``) of p1 + s u1 and p2 + t u2."""
    D_min = br[0, 2]
    for j in range(1, 5):
        if br[j, 2] < D_min:
            D_min = br[j, 2]
    d = math.sqrt(D_min) if D_min > 0.0 else 0.0
    for j in range(5):
        dist[j] = d
    h_safe = ds * ds
    ux, uy, uz = u1
    vx, vy, vz = u2
    rx, ry, rz = p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]
    for j in range(5):
        s, t, D = br[j, 0], br[j, 1], br[j, 2]
        if D == math.inf:  # no interior pair: a row that cannot bind
            for k in range(6):
                ga[j, k] = 0.0
                gb[j, k] = 0.0
            w[j] = INACTIVE_ROW_BOUND
            slack[j] = INACTIVE_ROW_BOUND
            scale[j] = 1.0
            continue
        gx = 2.0 * (rx + s * ux - t * vx)
        gy = 2.0 * (ry + s * uy - t * vy)
        gz = 2.0 * (rz + s * uz - t * vz)
        sc = 2.0 * max(math.sqrt(D), ds, ROW_SCALE_FLOOR)   # _row_scale
        sign = (-1.0 if restricted else 1.0) / sc
        # dD = g.(dp1 + s du1) - g.(dp2 + t du2), du = omega x u: the angular part is s (u x g)
        ga[j, 0], ga[j, 1], ga[j, 2] = sign * gx, sign * gy, sign * gz
        ga[j, 3] = sign * s * (uy * gz - uz * gy)
        ga[j, 4] = sign * s * (uz * gx - ux * gz)
        ga[j, 5] = sign * s * (ux * gy - uy * gx)
        gb[j, 0], gb[j, 1], gb[j, 2] = -sign * gx, -sign * gy, -sign * gz
        gb[j, 3] = -sign * t * (vy * gz - vz * gy)
        gb[j, 4] = -sign * t * (vz * gx - vx * gz)
        gb[j, 5] = -sign * t * (vx * gy - vy * gx)
        # rows are signed for the zone and divided by the scale: W = sign*g @ J, and the residual
        # zeta of a segment moving on its own moves to the right-hand side as -(signed zeta)
        za = zb = 0.0
        for k in range(6):
            za += ga[j, k] * twist_a[k]
            zb += gb[j, k] * twist_b[k]
        z = za + zb
        scale[j] = sc
        if restricted:
            w[j] = (eta_d * (D - h_safe) - rate_h) / sc - z
            slack[j] = D - h_safe
        else:
            w[j] = (eta_d * (h_safe - D) + rate_h) / sc - z
            slack[j] = h_safe - D


_V3, _V6 = "UniTuple(float64, 3)", "UniTuple(float64, 6)"
_line_line_rows = _jit(_line_line_rows, f"void({_V3}, {_V3}, {_V3}, {_V3}, "
                                        f"{_V6}, {_V6}, float64, float64, float64, boolean, float64[:, ::1], "
                                        "float64[::1], float64[::1], float64[::1], float64[::1], float64[:, :], "
                                        "float64[:, :])")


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
