"""Scripted operators and the simulated master they hold (driver ``"sim"``).

``ScriptedOperator`` moves a hand through waypoints along straight lines with jerk-limited ruckig
profiles, holds at each waypoint, adds optional band-limited tremor and scripts the buttons.
Each segment is one 2-DOF ruckig problem, time-synchronized: DOF 0 is the distance travelled along
the segment (so ``max_velocity`` etc. bound the Euclidean speed, acceleration and jerk of the hand,
hence every axis too), DOF 1 the rotation angle towards the waypoint's orientation (slerp), with
angular limits. All segments are planned at construction; ``hand(t)`` is a pure function of t.

``SimMaster`` is the master handle held by that hand through a spring of stiffness ``hand_stiffness``:
reported position = hand(t) + F / k, with F the force the master currently applies.
Units: m, rad, s, N.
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

from drivers.base import register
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

    def buttons(self, t: float) -> ButtonState:
        """Clutch, operator presence and gripper (rad) at ``t`` s from the scripted events."""
        return self.buttons_script.state(t)


class SimMasterSettings(DriverSettings):
    """``driver = "sim"``: a handle held by the master's scripted ``operator`` through a spring
    (``[sim] hand_stiffness``): the operator feels the forces and gives way to them."""

    period_range_s: ClassVar[tuple[float, float]] = EMULATED_PERIOD_RANGE_S
    simulated: ClassVar[bool] = True
    driver: Literal["sim"]
    max_force_n: Annotated[float, Field(gt=0.0, le=EMULATED_MAX_FORCE_N)] = EMULATED_MAX_FORCE_N


@register("master", "sim", settings=SimMasterSettings)
class SimMaster(EmulatedMaster):
    """Master handle held by a ``ScriptedOperator``'s hand through a spring (``hand_stiffness`` N/m).

    Reported position = hand(t) + R F / k, F (N) the force the master applies now (the last accepted
    command while ENABLED, see ``EmulatedMaster``), given in the body frame as the contract says and
    rotated into the base frame by the handle's orientation R: when the bridge pushes back, the
    handle gives way and the force grows while the hand keeps going. The simulated handle has no
    rotational compliance, so orientation is the hand's and torque is ignored. Buttons come from the
    operator's events.
    """

    def __init__(self, name: str, operator: ScriptedOperator, hand_stiffness: float = 300.0,
                 clock: ConsumingClock | None = None, history_len: int = DEFAULT_HISTORY_LEN) -> None:
        super().__init__(name, clock, history_len)
        if not (math.isfinite(hand_stiffness) and hand_stiffness > 0.0):
            raise ValueError(f"hand_stiffness must be > 0 N/m, got {hand_stiffness!r}")
        self.operator = operator
        self.hand_stiffness = float(hand_stiffness)

    def _pose(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        p, q = self.operator.hand(now)
        # The command is a body-frame wrench (CRTK body/servo_cf): rotate it into the base frame.
        return p + to_matrix(q) @ self.applied_force / self.hand_stiffness, q

    def _buttons(self, now: float) -> ButtonState:
        return self.operator.buttons(now)
