"""Scripted operators and the simulated master they hold (driver ``"sim"``).

``ScriptedOperator`` moves a hand through waypoints along straight lines with jerk-limited ruckig
profiles, holds at each waypoint, adds optional band-limited tremor and scripts the buttons.
Each segment is one 2-DOF ruckig problem, time-synchronized: DOF 0 is the distance travelled along
the segment (so ``max_velocity`` etc. bound the Euclidean speed, acceleration and jerk of the hand,
hence every axis too), DOF 1 the rotation angle towards the waypoint's orientation (slerp), with
angular limits. All segments are planned at construction; ``hand(t)`` is a pure function of t.

``SimMaster`` is the master handle, a mass ``handle_mass`` held by that hand through a spring
``hand_stiffness`` and a damper ``hand_damping``: m x'' = k (h - x) + c (h' - x') + R F, with F the
force the master currently applies; integrated in closed form between reads and writes.
Units: m, rad, s, N, kg.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Iterable, Literal, Sequence

import numpy as np
from controllers.quaternion import to_matrix
from ruckig import InputParameter, Result, Ruckig, Trajectory

from pydantic import Field

from drivers.base import all_finite, register
from drivers.mock import (
    DEFAULT_HISTORY_LEN,
    EMULATED_MAX_FORCE_N,
    EMULATED_PERIOD_RANGE_S,
    IDENTITY_QUATERNION,
    ButtonScript,
    ButtonState,
    ConsumingClock,
    EmulatedMaster,
)
from drivers.settings import DriverSettings

__all__ = ["Waypoint", "ScriptedOperator", "SimMaster", "slerp"]

TREMOR_COMPONENTS = 3          # sinusoids per axis


def _unit_quaternion(q: Sequence[float], label: str) -> np.ndarray:
    a = np.array(q, dtype=float).reshape(-1)
    n = float(np.linalg.norm(a)) if a.shape == (4,) else 0.0
    if a.shape != (4,) or not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"{label} must be a non-zero quaternion (w, x, y, z), got {q!r}")
    return a / n


def _vec3(p: Sequence[float], label: str) -> np.ndarray:
    a = np.array(p, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{label} must be 3 finite numbers (m), got {p!r}")
    return a


def slerp(q0: np.ndarray, q1: np.ndarray, f: float) -> np.ndarray:
    """Spherical interpolation from ``q0`` (f = 0) to ``q1`` (f = 1); assumes ``q0 . q1 >= 0``."""
    dot = min(1.0, float(np.dot(q0, q1)))
    half = math.acos(dot)
    if half < 1e-9:
        q = q0 + f * (q1 - q0)
    else:
        q = (math.sin((1.0 - f) * half) * q0 + math.sin(f * half) * q1) / math.sin(half)
    return q / np.linalg.norm(q)


@dataclass(frozen=True, eq=False)
class Waypoint:
    """A hand target: ``position`` (3,) m, held for ``hold_s`` s on arrival; ``quaternion`` (w, x, y, z)
    to reach with it (None: keep the current orientation)."""

    position: Sequence[float]
    hold_s: float = 0.0
    quaternion: Sequence[float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(self.position, "Waypoint.position"))
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0.0):
            raise ValueError(f"Waypoint.hold_s must be >= 0 s, got {self.hold_s!r}")
        if self.quaternion is not None:
            object.__setattr__(self, "quaternion", _unit_quaternion(self.quaternion, "Waypoint.quaternion"))


@dataclass(frozen=True, eq=False)
class _Segment:
    t0: float                 # s, motion starts
    t1: float                 # s, waypoint reached (hold until the next segment's t0)
    p0: np.ndarray
    p1: np.ndarray
    direction: np.ndarray     # unit vector p0 -> p1 (zeros if no translation)
    q0: np.ndarray
    q1: np.ndarray            # sign chosen so that q0 . q1 >= 0
    angle: float              # rad, rotation angle from q0 to q1
    trajectory: Trajectory | None


class ScriptedOperator:
    """A surgeon's hand following waypoints (jerk-limited), with tremor and button events.

    ``start_position`` (3,) m; ``waypoints``: ``Waypoint`` (or ``(position, hold_s[, quaternion])``);
    limits ``max_velocity`` m/s, ``max_acceleration`` m/s^2, ``max_jerk`` m/s^3 on the path, and
    ``max_angular_*`` (rad/s, rad/s^2, rad/s^3) on the rotation; ``orientation`` (w, x, y, z) at
    start; the hand waits ``start_delay_s`` s before the first segment.
    Tremor: ``tremor_rms_m`` m is the RMS of the 3-D tremor displacement (sqrt(mean |d|^2)), made of
    ``TREMOR_COMPONENTS`` sinusoids per axis with frequencies spread over ``tremor_hz`` (Hz) and
    phases and amplitudes drawn from ``seed``. The limits bound the voluntary motion; tremor adds to it.
    Quaternions are kept sign-continuous (a waypoint's may come out as its negative, the same rotation).
    """

    def __init__(self, start_position: Sequence[float], waypoints: Iterable[Waypoint | tuple],
                 max_velocity: float = 0.05, max_acceleration: float = 0.5, max_jerk: float = 5.0,
                 orientation: Sequence[float] = IDENTITY_QUATERNION, tremor_rms_m: float = 0.0,
                 tremor_hz: tuple[float, float] = (8.0, 12.0), seed: int = 0,
                 events: Iterable[tuple[float, str, Any]] = (), start_delay_s: float = 0.0, *,
                 max_angular_velocity: float = 1.0, max_angular_acceleration: float = 10.0,
                 max_angular_jerk: float = 100.0) -> None:
        limits = dict(max_velocity=max_velocity, max_acceleration=max_acceleration, max_jerk=max_jerk,
                      max_angular_velocity=max_angular_velocity,
                      max_angular_acceleration=max_angular_acceleration, max_angular_jerk=max_angular_jerk)
        for key, value in limits.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{key} must be > 0, got {value!r}")
        if not (math.isfinite(start_delay_s) and start_delay_s >= 0.0):
            raise ValueError(f"start_delay_s must be >= 0 s, got {start_delay_s!r}")
        lo, hi = (float(f) for f in tremor_hz)
        if not (0.0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"tremor_hz must be (low, high) with 0 < low < high, got {tremor_hz!r}")
        if not (math.isfinite(tremor_rms_m) and tremor_rms_m >= 0.0):
            raise ValueError(f"tremor_rms_m must be >= 0 m, got {tremor_rms_m!r}")

        self.start_position = _vec3(start_position, "start_position")
        self.orientation = _unit_quaternion(orientation, "orientation")
        self.waypoints = tuple(w if isinstance(w, Waypoint) else Waypoint(*w) for w in waypoints)
        self.max_velocity, self.max_acceleration, self.max_jerk = max_velocity, max_acceleration, max_jerk
        self.start_delay_s = float(start_delay_s)
        self.tremor_rms_m = float(tremor_rms_m)
        self.tremor_hz = (lo, hi)
        self.seed = seed
        self.buttons_script = ButtonScript(events)
        self.events = self.buttons_script.events

        self._segments = self._plan(limits)
        self._starts = [s.t0 for s in self._segments]
        last_hold = self.waypoints[-1].hold_s if self.waypoints else 0.0
        self.duration = (self._segments[-1].t1 + last_hold) if self._segments else self.start_delay_s
        self._tremor_f, self._tremor_phase, self._tremor_amp = self._tremor_components(seed)

    def _plan(self, limits: dict[str, float]) -> list[_Segment]:
        otg = Ruckig(2)
        segments: list[_Segment] = []
        t, p, q = self.start_delay_s, self.start_position, self.orientation
        for i, wp in enumerate(self.waypoints):
            p1 = wp.position
            q1 = q if wp.quaternion is None else wp.quaternion
            if float(np.dot(q, q1)) < 0.0:
                q1 = -q1
            delta = p1 - p
            length = float(np.linalg.norm(delta))
            angle = 2.0 * math.acos(min(1.0, float(np.dot(q, q1))))
            traj = None
            duration = 0.0
            if length > 0.0 or angle > 0.0:
                inp = InputParameter(2)   # whole lists: indexing a field would write into a copy
                inp.current_position = [0.0, 0.0]
                inp.target_position = [length, angle]
                inp.max_velocity = [limits["max_velocity"], limits["max_angular_velocity"]]
                inp.max_acceleration = [limits["max_acceleration"], limits["max_angular_acceleration"]]
                inp.max_jerk = [limits["max_jerk"], limits["max_angular_jerk"]]
                traj = Trajectory(2)
                result = otg.calculate(inp, traj)
                if result not in (Result.Working, Result.Finished):
                    raise ValueError(f"ruckig could not plan the segment to waypoint {i}: {result}")
                duration = traj.duration
            direction = delta / length if length > 0.0 else np.zeros(3)
            segments.append(_Segment(t, t + duration, p, p1, direction, q, q1, angle, traj))
            t, p, q = t + duration + wp.hold_s, p1, q1
        return segments

    def _tremor_components(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng(seed)
        lo, hi = self.tremor_hz
        k = TREMOR_COMPONENTS
        width = (hi - lo) / k
        # one frequency per sub-band, kept >= width/2 apart so the RMS settles within seconds
        freqs = lo + (np.arange(k) + 0.25 + 0.5 * rng.random((3, k))) * width
        phases = 2.0 * math.pi * rng.random((3, k))
        amps = 0.5 + 0.5 * rng.random((3, k))
        amps *= self.tremor_rms_m / math.sqrt(float(np.sum(amps ** 2)) / 2.0)
        return freqs, phases, amps

    @property
    def waypoint_times(self) -> tuple[tuple[float, float], ...]:
        """(arrival, departure) time in s at each waypoint."""
        return tuple((s.t1, s.t1 + w.hold_s) for s, w in zip(self._segments, self.waypoints))

    def voluntary(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Hand pose without tremor at ``t`` s: position (3,) m, quaternion (4,) (w, x, y, z)."""
        i = bisect.bisect_right(self._starts, t) - 1
        if i < 0:
            return self.start_position.copy(), self.orientation.copy()
        seg = self._segments[i]
        if t >= seg.t1 or seg.trajectory is None:
            return seg.p1.copy(), seg.q1.copy()
        (s, theta), _, _ = seg.trajectory.at_time(t - seg.t0)
        q = slerp(seg.q0, seg.q1, theta / seg.angle) if seg.angle > 0.0 else seg.q1.copy()
        return seg.p0 + s * seg.direction, q

    def tremor(self, t: float) -> np.ndarray:
        """Tremor displacement (3,) m at ``t`` s."""
        if self.tremor_rms_m == 0.0:
            return np.zeros(3)
        return np.sum(self._tremor_amp * np.sin(2.0 * math.pi * self._tremor_f * t + self._tremor_phase), axis=1)

    def hand(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Hand pose at ``t`` s (any t): position (3,) m with tremor, quaternion (4,) (w, x, y, z)."""
        p, q = self.voluntary(t)
        return p + self.tremor(t), q

    def hand_state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``hand(t)`` and the hand's linear velocity: position (3,) m, velocity (3,) m/s (voluntary
        motion from the ruckig profile plus the tremor's derivative), quaternion (4,)."""
        i = bisect.bisect_right(self._starts, t) - 1
        seg = self._segments[i] if i >= 0 else None
        if seg is None:
            p, v, q = self.start_position.copy(), np.zeros(3), self.orientation.copy()
        elif t >= seg.t1 or seg.trajectory is None:
            p, v, q = seg.p1.copy(), np.zeros(3), seg.q1.copy()
        else:
            (s, theta), (sd, _), _ = seg.trajectory.at_time(t - seg.t0)
            q = slerp(seg.q0, seg.q1, theta / seg.angle) if seg.angle > 0.0 else seg.q1.copy()
            p, v = seg.p0 + s * seg.direction, sd * seg.direction
        if self.tremor_rms_m != 0.0:
            w = 2.0 * math.pi * self._tremor_f
            arg = w * t + self._tremor_phase
            p = p + np.sum(self._tremor_amp * np.sin(arg), axis=1)
            v = v + np.sum(self._tremor_amp * w * np.cos(arg), axis=1)
        return p, v, q

    def buttons(self, t: float) -> ButtonState:
        """Clutch, operator presence and gripper (rad) at ``t`` s from the scripted events."""
        return self.buttons_script.state(t)


class SimMasterSettings(DriverSettings):
    """``driver = "sim"``: a handle (``[sim] handle_mass``) held by the master's scripted ``operator``
    through a spring and a damper (``[sim] hand_stiffness``, ``hand_damping``): the operator feels
    the forces and gives way to them."""

    period_range_s: ClassVar[tuple[float, float]] = EMULATED_PERIOD_RANGE_S
    simulated: ClassVar[bool] = True
    driver: Literal["sim"]
    max_force_n: Annotated[float, Field(gt=0.0, le=EMULATED_MAX_FORCE_N)] = EMULATED_MAX_FORCE_N


# The handle held by a surgeon's hand (defaults of ``[sim]``). A real master's handle has mass: the
# bridge's force accelerates it, it does not displace it within a cycle. With a massless handle
# (position = hand + R F / k at once) the force of Eq. (7), whose damping term is computed from the
# master's velocity estimate, moved the very position that estimate is made from in the same
# cycle: an algebraic loop of gain eta_V k_v / k (10 N s/m x 305 1/s / 300 N/m = 1.02 at 1 kHz for
# the infant pairs) that zig-zagged the master by 0.7 mm (1 ms) to 1.3 mm (2 ms) at the cycle rate
# and made the commanded joint velocities alternate.
# Chosen values (a plausible order of magnitude, not identified on a device or a surgeon):
# - HANDLE_MASS_KG = 0.3: the moving mass the force acts on, an MTM-like gimbal and handle (a few
#   hundred grams apparent at the grip) plus the fingers and part of the hand holding it.
# - HAND_DAMPING_NS_M = 13.0: with the 300 N/m grip, natural frequency sqrt(k / m) = 31.6 rad/s
#   (5.0 Hz) and damping ratio c / (2 sqrt(k m)) = 0.69: a relaxed but attentive grip that gives
#   way to a push without ringing (overshoot 5 % to a force step, settled within 1 % in 0.25 s).
#   Tremor (8-12 Hz, above the 5 Hz resonance) reaches the handle attenuated (0.72x at 10 Hz).
HANDLE_MASS_KG = 0.3
HAND_DAMPING_NS_M = 13.0
HANDLE_MAX_STEP_S = 0.002   # s, longest closed-form step: the hand's acceleration is taken constant over one
HANDLE_RESTART_GAP_S = 2.0  # s without a read or write after which the handle restarts settled (8x its 0.25 s)


def _msd_transition(omega: float, zeta: float, dt: float) -> tuple[float, float, float, float]:
    """State transition ``(p11, p12, p21, p22)`` over ``dt`` s of ``y'' + 2 zeta omega y' + omega^2 y = 0``:
    ``y(dt) = p11 y0 + p12 y0'``, ``y'(dt) = p21 y0 + p22 y0'`` (exact; under-, critically and
    over-damped alike: ``s = sin(w_d dt) / w_d``, ``dt`` or ``sinh(g dt) / g``)."""
    sigma = zeta * omega
    d = 1.0 - zeta * zeta
    if d > 0.0:
        wd = omega * math.sqrt(d)
        decay = math.exp(-sigma * dt)
        c, s = decay * math.cos(wd * dt), decay * math.sin(wd * dt) / wd
    elif d == 0.0:
        decay = math.exp(-sigma * dt)
        c, s = decay, decay * dt
    else:
        g = omega * math.sqrt(-d)
        if g * dt < 1.0:
            decay = math.exp(-sigma * dt)
            c, s = decay * math.cosh(g * dt), decay * math.sinh(g * dt) / g
        else:   # the exponentials apart: cosh and sinh alone would overflow on a long gap
            slow, fast = math.exp((g - sigma) * dt), math.exp(-(g + sigma) * dt)
            c, s = 0.5 * (slow + fast), 0.5 * (slow - fast) / g
    return c + sigma * s, s, -omega * omega * s, c - sigma * s


@register("master", "sim", settings=SimMasterSettings)
class SimMaster(EmulatedMaster):
    """Master handle of mass ``handle_mass`` (kg) held by a ``ScriptedOperator``'s hand through a
    spring ``hand_stiffness`` (N/m) and a damper ``hand_damping`` (N s/m):

        m x'' = k (h(t) - x) + c (h'(t) - x') + R F

    with h the hand's position, x the handle's (the reported position), F (N) the force the master
    applies (the last accepted command while ENABLED, see ``EmulatedMaster``), given in the body
    frame as the contract says and rotated into the base frame by the handle's orientation R: when
    the bridge pushes back, the handle is accelerated, gives way and settles at hand + R F / k
    while the hand keeps going. The handle starts at rest relative to the hand (x = h, x' = h') at
    the first read or write. Between reads and writes the force is held and the equation is
    integrated in closed form in the handle's offset from the hand, e = x - h:
    m e'' + c e' + k e = R F - m h'', with the hand's acceleration h'' taken constant over steps of
    at most ``HANDLE_MAX_STEP_S`` (from the hand's velocity at both ends); so the state does not
    depend on how reads are spaced and no spacing makes it unstable. A write first integrates up
    to its time with the force held until then. Disable, pause and FAULT zero the force (the hand
    then pulls the handle back); the handle's motion carries on through every state, clutch and
    injected fault (a "stop" or "freeze" fault hides it, it does not stop it).
    ``handle_mass = 0`` gives the massless handle of earlier versions (position = hand + R F / k at
    once, ``hand_damping`` unused), kept for comparison: the bridge's force then moves the reported
    position within the cycle. The simulated handle has no rotational compliance, so orientation is
    the hand's and torque is ignored. Buttons come from the operator's events. The hand's velocity
    is the operator's ``hand_state(t)``, or a central difference of ``hand(t)`` for an operator
    without one.
    """

    def __init__(self, name: str, operator: ScriptedOperator, hand_stiffness: float = 300.0,
                 clock: ConsumingClock | None = None, history_len: int = DEFAULT_HISTORY_LEN, *,
                 handle_mass: float = HANDLE_MASS_KG, hand_damping: float = HAND_DAMPING_NS_M) -> None:
        super().__init__(name, clock, history_len)
        if not (math.isfinite(hand_stiffness) and hand_stiffness > 0.0):
            raise ValueError(f"hand_stiffness must be > 0 N/m, got {hand_stiffness!r}")
        if not (math.isfinite(handle_mass) and handle_mass >= 0.0):
            raise ValueError(f"handle_mass must be >= 0 kg, got {handle_mass!r}")
        if not (math.isfinite(hand_damping) and hand_damping >= 0.0):
            raise ValueError(f"hand_damping must be >= 0 N s/m, got {hand_damping!r}")
        self.operator = operator
        self.hand_stiffness = float(hand_stiffness)
        self.handle_mass = float(handle_mass)
        self.hand_damping = float(hand_damping)
        k, m, c = self.hand_stiffness, self.handle_mass, self.hand_damping
        self.omega = math.sqrt(k / m) if m > 0.0 else math.inf            # rad/s
        self.damping_ratio = c / (2.0 * math.sqrt(k * m)) if m > 0.0 else math.inf
        self._hand_state = getattr(operator, "hand_state", None) or self._hand_by_difference
        self._t: float | None = None          # time the state refers to
        self._h = np.zeros(3)                 # hand position, velocity and orientation at _t
        self._hv = np.zeros(3)
        self._q = np.array(IDENTITY_QUATERNION, dtype=float)
        self._e = np.zeros(3)                 # handle minus hand, m, and its rate, m/s
        self._ev = np.zeros(3)
        self._phi: tuple[float, tuple[float, float, float, float]] | None = None   # (dt, transition)

    def _hand_by_difference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h = 1e-5
        p, q = self.operator.hand(t)
        v = (np.asarray(self.operator.hand(t + h)[0], dtype=float)
             - np.asarray(self.operator.hand(t - h)[0], dtype=float)) / (2.0 * h)
        return np.asarray(p, dtype=float), v, np.asarray(q, dtype=float)

    @property
    def handle_offset(self) -> np.ndarray:
        """Handle position minus hand position (3,) m at the last read or write (massive handle)."""
        return self._e.copy()

    @property
    def handle_velocity(self) -> np.ndarray:
        """Handle velocity (3,) m/s at the last read or write (massive handle)."""
        return self._hv + self._ev

    def _msd_phi(self, dt: float) -> tuple[float, float, float, float]:
        cached = self._phi
        if cached is not None and cached[0] == dt:
            return cached[1]
        phi = _msd_transition(self.omega, self.damping_ratio, dt)
        self._phi = (dt, phi)
        return phi

    def _advance(self, now: float) -> None:
        """Integrate the handle to ``now`` with the force acting until then (a massive handle)."""
        if self.handle_mass == 0.0:
            return
        t = self._t
        if t is None:       # at rest relative to the hand
            self._start(now, *self._hand_state(now))
            return
        if not now > t:     # a repeated (or earlier) time: the state stays
            return
        k, m = self.hand_stiffness, self.handle_mass
        force = self.applied_force
        if now - t > HANDLE_RESTART_GAP_S:
            # long settled (the default grip within 1 % in 0.25 s): start again at rest relative to
            # the hand, deflected by the force held, instead of stepping through the whole gap
            h, hv, q = self._hand_state(now)
            self._start(now, h, hv, q)
            if self._t is not None:
                self._e = to_matrix(q) @ force / k
            return
        steps = max(1, math.ceil((now - t) / HANDLE_MAX_STEP_S - 1e-9))
        dt = (now - t) / steps
        p11, p12, p21, p22 = self._msd_phi(dt)
        e, ev, h, hv, q = self._e, self._ev, self._h, self._hv, self._q
        for i in range(steps):
            h, hv1, q1 = self._hand_state(now if i == steps - 1 else t + (i + 1) * dt)
            if not all_finite(h, hv1, q1):
                self._start(now, h, hv1, q1)
                return
            # m e'' + c e' + k e = R F - m a, a = the hand's mean acceleration over the step, R the
            # mean of the step's two orientations (the force's direction turns with the handle)
            e_ss = (0.5 * (to_matrix(q) + to_matrix(q1)) @ force - m * (hv1 - hv) / dt) / k
            y = e - e_ss
            e, ev = e_ss + p11 * y + p12 * ev, p21 * y + p22 * ev
            hv, q = hv1, q1
        if not all_finite(e, ev):
            # a force that passed the command checks but overflowed once rotated (near 1.8e308):
            # the handle starts again rather than keep a NaN state for ever
            self._start(now, h, hv, q)
            return
        self._h, self._hv, self._q, self._e, self._ev = h, hv, q, e, ev
        self._t = now

    def _start(self, now: float, h: np.ndarray, hv: np.ndarray, q: np.ndarray) -> None:
        """The handle at rest relative to the hand at ``now``; a hand that is not finite there (a
        script not started: ``fake_dvrk`` puts its time 0 at +inf) is reported as it is and the
        handle starts again at the first finite one."""
        self._h, self._hv, self._q = h, hv, q
        self._e, self._ev = np.zeros(3), np.zeros(3)
        self._t = now if all_finite(h, hv, q) else None

    def on_read(self, now: float):
        self._advance(now)
        return super().on_read(now)

    def on_write(self, now: float, command) -> None:
        self._advance(now)   # the force held so far acts up to now; the new one from now on
        super().on_write(now, command)

    def _pose(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        if self.handle_mass == 0.0:   # massless: the spring's deflection under the current force
            p, q = self.operator.hand(now)
            # The command is a body-frame wrench (CRTK body/servo_cf): rotate it into the base frame.
            return p + to_matrix(q) @ self.applied_force / self.hand_stiffness, q
        self._advance(now)
        return self._h + self._e, self._q.copy()

    def _buttons(self, now: float) -> ButtonState:
        return self.operator.buttons(now)
