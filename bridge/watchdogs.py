"""Watchdogs: pure functions of a device snapshot, the command, the limits and the time.

Each returns a ``Fault`` (or a reason string) or ``None``; none has side effects, so every rule is
testable on its own and the bridge applies them in one place (``Bridge.update``). A new
watchdog goes here, with a code in ``events.Code`` and a test.

Freshness has one rule (``fresh``): a valid stamp (> 0) no older than the timeout less half a
period (a sample stamped just after the previous cycle counts as one cycle old, not two).

The checks on 3- and 4-vectors and joint vectors run in plain floats (numpy's per-call cost is
larger than the arithmetic); a master's pose verdict (``master_pose_ok``) can be computed once per
cycle and handed to both ``master_unusable`` and ``master_fault``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.base import MasterSnapshot, OperatingState, SlaveSnapshot
from drivers.base import all_finite as finite

from .events import Code

# A master quaternion whose squared norm is outside this window is garbage, not a rounding error
# (drivers normalise; a zero or wildly scaled quaternion is a broken device or decoder).
QUAT_NORM2_MIN, QUAT_NORM2_MAX = 0.25, 4.0
# A master position (m, each axis) beyond this is garbage, not a pose: haptic devices and the dVRK's
# MTMs report well under 1 m, and a huge finite value (1e300) would otherwise overflow the mapping
MASTER_POSITION_MAX_M = 10.0


@dataclass(frozen=True)
class Fault:
    """A watchdog verdict: which device, which code, and a message for the operator."""

    source: str
    code: Code
    message: str


@dataclass(frozen=True)
class Limits:
    """Watchdog limits in SI units (s, rad, m); ``track`` is the per-joint tracking-error limit of
    each robot (rad for revolute joints, m for prismatic ones); ``future_s``: how far a stamp may
    lie ahead of the bridge clock (clock offsets) before the sample is rejected;
    ``master_speed_m_s``: the fastest plausible master motion between two samples."""

    period_s: float
    slave_timeout_s: float
    master_timeout_s: float
    track: tuple[np.ndarray, ...]
    future_s: float = 0.002
    master_speed_m_s: float = 2.0


def quat_ok(q: np.ndarray) -> bool:
    """A usable orientation: a finite 4-vector of plausible norm."""
    if q.shape != (4,):
        return False
    w, x, y, z = q.tolist()
    n2 = w * w + x * x + y * y + z * z       # NaN or inf if any entry is
    return QUAT_NORM2_MIN < n2 < QUAT_NORM2_MAX


_POSE_PROBLEM = f"non-finite master pose (or a position beyond {MASTER_POSITION_MAX_M:g} m) or invalid quaternion"


def _position_shape(snap: MasterSnapshot) -> str:
    return f"master position of shape {snap.position.shape}, expected (3,)"


def master_pose_ok(snap: MasterSnapshot | None) -> bool:
    """A master sample with a finite position (3,), each axis within ``MASTER_POSITION_MAX_M``,
    and a usable quaternion (``quat_ok``)."""
    if snap is None or snap.position.shape != (3,):
        return False
    x, y, z = snap.position.tolist()
    m = MASTER_POSITION_MAX_M
    # (a NaN fails every comparison, an inf the bound)
    return -m <= x <= m and -m <= y <= m and -m <= z <= m and quat_ok(snap.orientation)


def fresh(stamp: float, now: float, timeout_s: float, period_s: float, arrival: float | None = None) -> bool:
    """The freshness rule shared by every device: a valid stamp within the timeout and, when
    ``arrival`` is given (the bridge-clock time the device's ``seq`` last advanced), a sample that
    arrived within the timeout too: a driver that re-stamps a hung sample is stale."""
    limit = timeout_s - 0.5 * period_s
    return stamp > 0.0 and now - stamp <= limit and (arrival is None or now - arrival <= limit)


def in_future(stamp: float, now: float, lim: Limits) -> bool:
    """A stamp ahead of the bridge clock by more than ``lim.future_s``: never fresh, rejected."""
    return stamp - now > lim.future_s


def _age_problem(snap, now: float, timeout_s: float, lim: Limits, arrival: float | None) -> str | None:
    """No data, a stamp in the future, stale, or not ENABLED: the first reason a device's snapshot
    cannot be used."""
    if snap is None or snap.stamp <= 0.0:
        return "no data"
    if in_future(snap.stamp, now, lim):
        return f"stamp {(snap.stamp - now) * 1e3:.1f} ms in the future"
    if not fresh(snap.stamp, now, timeout_s, lim.period_s, arrival):
        age = now - min(snap.stamp, arrival if arrival is not None else snap.stamp)
        return f"stale ({age * 1e3:.1f} ms old)"
    if snap.state is not OperatingState.ENABLED:
        return snap.state.value
    return None


def slave_fault(name: str, snap: SlaveSnapshot | None, q_cmd: np.ndarray, track: np.ndarray,
                now: float, lim: Limits, detail: str = "", arrival: float | None = None) -> Fault | None:
    """The running watchdogs of one slave, in order: data, stamp, age (by stamp and by arrival of
    a new ``seq``), device state, finite values, shapes, and the servo tracking error against the
    setpoint (like the dVRK PID limits). ``detail``: the driver's status message, quoted in a
    FAULT report."""
    if snap is None or snap.stamp <= 0.0:
        return Fault(name, Code.SLAVE_NO_DATA, "no valid joint state")
    if in_future(snap.stamp, now, lim):
        return Fault(name, Code.SLAVE_STAMP_FUTURE, f"joint state stamped {(snap.stamp - now) * 1e3:.1f} ms "
                     f"in the future (tolerance {lim.future_s * 1e3:.1f} ms)")
    if not fresh(snap.stamp, now, lim.slave_timeout_s, lim.period_s, arrival):
        limit_ms = lim.slave_timeout_s * 1e3
        if not fresh(snap.stamp, now, lim.slave_timeout_s, lim.period_s):
            return Fault(name, Code.SLAVE_STALE, f"joint state is {(now - snap.stamp) * 1e3:.1f} ms old "
                         f"(limit {limit_ms:.1f} ms)")
        return Fault(name, Code.SLAVE_STALE, f"no new sample for {(now - arrival) * 1e3:.1f} ms (seq {snap.seq} "
                     f"re-stamped; limit {limit_ms:.1f} ms)")
    if snap.state is OperatingState.FAULT:
        return Fault(name, Code.SLAVE_FAULT, f"slave reports FAULT ({detail or 'no detail'})")
    if snap.state is not OperatingState.ENABLED:
        return Fault(name, Code.SLAVE_NOT_ENABLED, f"slave is {snap.state.value}")
    if not finite(snap.position, snap.velocity):
        return Fault(name, Code.SLAVE_NON_FINITE, "non-finite joint state")
    if snap.position.shape != q_cmd.shape or snap.velocity.shape != q_cmd.shape:
        return Fault(name, Code.SLAVE_SHAPE, f"{snap.position.shape} joint positions and {snap.velocity.shape} "
                     f"velocities, expected {q_cmd.shape}")
    # the joint furthest beyond its own limit (the first of equals), if any is beyond it
    j, worst, err_j, lim_worst = -1, 0.0, 0.0, 0.0
    for i, (p, c, lim_j) in enumerate(zip(snap.position.tolist(), q_cmd.tolist(), track.tolist())):
        err = abs(p - c)
        if err > lim_j and (j < 0 or err - lim_j > worst):
            j, worst, err_j, lim_worst = i, err - lim_j, err, lim_j
    if j >= 0:
        return Fault(name, Code.TRACKING_ERROR, f"joint {j + 1} is {err_j:.4f} from its setpoint "
                     f"(limit {lim_worst:.4f})")
    return None


def slave_unusable(snap: SlaveSnapshot | None, n: int, now: float, lim: Limits,
                   arrival: float | None = None) -> str | None:
    """Why a slave's snapshot cannot be taken as its hold position while enabling (None: it can)."""
    why = _age_problem(snap, now, lim.slave_timeout_s, lim, arrival)
    if why is not None:
        return why
    if snap.position.shape != (n,) or snap.velocity.shape != (n,):
        return f"{snap.position.shape} joint values, expected ({n},)"
    if not finite(snap.position, snap.velocity):
        return "non-finite joint state"
    return None


def master_fault(name: str, snap: MasterSnapshot | None, detail: str = "",
                 pose_ok: bool | None = None) -> Fault | None:
    """A master that sends garbage or reports FAULT (a stale master only holds its pair).
    ``pose_ok``: ``master_pose_ok(snap)`` if already known this cycle."""
    if snap is None:
        return None
    if pose_ok is None:
        pose_ok = master_pose_ok(snap)
    if snap.stamp > 0.0 and not pose_ok:
        return Fault(name, Code.MASTER_NON_FINITE, _POSE_PROBLEM
                     if snap.position.shape == (3,) else _position_shape(snap))
    if snap.state is OperatingState.FAULT:
        return Fault(name, Code.MASTER_FAULT, f"master reports FAULT ({detail})")
    return None


def master_unusable(snap: MasterSnapshot | None, now: float, lim: Limits,
                    arrival: float | None = None, pose_ok: bool | None = None) -> str | None:
    """Why a master cannot drive its pair now (None: fresh, enabled, finite, valid quaternion).
    ``pose_ok``: ``master_pose_ok(snap)`` if already known this cycle."""
    why = _age_problem(snap, now, lim.master_timeout_s, lim, arrival)
    if why is not None:
        return why
    if not (master_pose_ok(snap) if pose_ok is None else pose_ok):
        return _POSE_PROBLEM if snap.position.shape == (3,) else _position_shape(snap)
    return None


def master_jump(prev_position, prev_stamp: float, snap: MasterSnapshot, lim: Limits) -> str | None:
    """A master sample implausibly far from the previous one: the speed between the two samples
    (over at least one period) beyond ``lim.master_speed_m_s``. Returns the reason, or None.
    ``prev_position``: the previous sample's position (3,), array or floats, or None."""
    if prev_position is None:
        return None
    x, y, z = snap.position.tolist()
    a, b, c = prev_position.tolist() if isinstance(prev_position, np.ndarray) else prev_position
    step = math.sqrt((x - a) ** 2 + (y - b) ** 2 + (z - c) ** 2)
    dt = max(snap.stamp - prev_stamp, lim.period_s)
    if step > lim.master_speed_m_s * dt:
        return (f"master moved {step * 1e3:.1f} mm in {dt * 1e3:.1f} ms ({step / dt:.2f} m/s, "
                f"limit {lim.master_speed_m_s:g} m/s)")
    return None


def fixture_violations(constraints, kins, q) -> list[tuple[str, float, float, str]]:
    """The fixture rows that joints ``q`` (one array per robot) already violate: (row name,
    distance m, d_safe m, zone), for the check before enabling (a robot inside a restricted zone
    or outside a safe zone is reported by name and distance, and the bridge does not enable).
    Works on copies: the QP's constraints and kinematics are left as they are."""
    import copy

    from controllers.constraints import RESTRICTED, JointLimits

    kins = [k.clone() for k in kins]
    cols, start = [], 0
    for k, qi in zip(kins, q):
        k.update(np.asarray(qi, dtype=float))
        cols.append(slice(start, start + k.n))
        start += k.n
    out = []
    for c in constraints:
        if isinstance(c, JointLimits):
            continue
        probe = copy.deepcopy(c)
        probe.bind(cols)
        W, w, dist = np.zeros((c.rows, start)), np.zeros(c.rows), np.full(c.rows, np.nan)
        probe.evaluate(kins, W, w, dist)
        for r in range(c.rows):
            if (c.reported_rows is not None and r not in c.reported_rows) or not math.isfinite(dist[r]):
                continue
            if (dist[r] < c.d_safe) if c.zone == RESTRICTED else (dist[r] > c.d_safe):
                out.append((c.names[r], float(dist[r]), c.d_safe, c.zone))
    return out


def describe_violations(found) -> str:
    """One line naming each violated fixture row and its distance against d_safe (mm)."""
    parts = []
    for name, d, d_safe, zone in found:
        rel = "inside the restricted zone" if zone == "restricted" else "outside the safe zone"
        parts.append(f"{name} {rel} (distance {d * 1e3:.3f} mm, d_safe {d_safe * 1e3:.3f} mm)")
    return "; ".join(parts)
