"""One master-slave pair: its teleoperation state machine, motion mapping, follow ramp, alignment
and master impedance (modelled on the dVRK's ``mtsTeleOperationPSM``, one component per pair).

States (``TeleopState``)::

    DISABLED --enable--> ENABLING (slaves and masters enabled and homed; the bridge decides)
             --> ALIGNING (hold; wait for operator present, clutch up and the master orientation
                 within ``alignment_tolerance`` of the slave's)
             --> FOLLOWING <--clutch--> CLUTCHED
    any --fault--> FAULT (left only by an explicit enable)

The running transitions are declared once, in ``TRANSITIONS``; entering FOLLOWING goes through
the alignment check (``_try_follow``), entering any other state holds the slave where it is and
zeroes the master's force. The bridge owns ENABLING, FAULT and DISABLED (they concern all pairs).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
from ruckig import InputParameter, OutputParameter, Ruckig

from controllers import quaternion as Q
from controllers.filters import VelocityKalman
from controllers.impedance import MasterImpedance
from controllers.mapping import MotionMapping
from drivers.base import MasterCommand, MasterDevice, MasterSnapshot

from .events import Code, Level


class TeleopState(enum.IntEnum):
    DISABLED = 0
    ENABLING = 1
    ALIGNING = 2
    FOLLOWING = 3
    CLUTCHED = 4
    FAULT = 5


@dataclass
class PairConfig:
    """One master (by device name) driving one slave robot (index into the scene's robots)."""

    name: str
    master: str
    robot: int
    scale: float = 0.5
    R_registration: np.ndarray | None = None   # master base -> slave world (camera) rotation
    q_tool_offset: np.ndarray | None = None
    eta_f: float = 350.0                        # N/m on master displacement
    eta_v: float = 10.0                         # N s/m
    force_max: float = 10.0                     # N
    force_rate_max: float = 500.0               # N/s


@dataclass(frozen=True)
class RampLimits:
    """Limits of the 0..1 follow blend (1/s, 1/s^2, 1/s^3)."""

    max_velocity: float = 2.0
    max_acceleration: float = 8.0
    max_jerk: float = 60.0


class Ramp:
    """Jerk-limited 0 -> 1 blend (ruckig) from the slave's pose to the mapped target."""

    def __init__(self, dt: float, lim: RampLimits):
        self.otg = Ruckig(1, dt)
        self.inp = InputParameter(1)
        self.out = OutputParameter(1)
        self.inp.max_velocity = [lim.max_velocity]
        self.inp.max_acceleration = [lim.max_acceleration]
        self.inp.max_jerk = [lim.max_jerk]
        self.s = 1.0
        self.dt_offset = np.zeros(3)
        self.rot_axis = np.array([1.0, 0.0, 0.0])
        self.rot_angle = 0.0

    def start(self, t_slave, r_slave, t_target, r_target) -> None:
        """Begin a blend whose start is the slave's pose and whose end tracks the target."""
        self.dt_offset = np.asarray(t_slave - t_target, dtype=float)
        dq = Q.mul(Q.conj(r_target), r_slave)
        if dq[0] < 0.0:
            dq = -dq
        s = math.sqrt(max(0.0, 1.0 - min(1.0, dq[0] * dq[0])))
        self.rot_angle = 2.0 * math.atan2(s, dq[0])
        self.rot_axis = dq[1:] / s if s > 1e-12 else np.array([1.0, 0.0, 0.0])
        self.inp.current_position = [0.0]
        self.inp.current_velocity = [0.0]
        self.inp.current_acceleration = [0.0]
        self.inp.target_position = [1.0]
        self.inp.target_velocity = [0.0]
        self.inp.target_acceleration = [0.0]
        self.s = 0.0

    def apply(self, t_target, r_target):
        """Advance one cycle and return the blended (t_d, r_d)."""
        if self.s < 1.0:
            self.otg.update(self.inp, self.out)
            self.out.pass_to_input(self.inp)
            self.s = min(1.0, float(self.out.new_position[0]))
        if self.s >= 1.0:
            return t_target, r_target
        rest = 1.0 - self.s
        half = 0.5 * rest * self.rot_angle
        dq = np.concatenate(([math.cos(half)], math.sin(half) * self.rot_axis))
        return t_target + rest * self.dt_offset, Q.mul(r_target, dq)


class Inputs(NamedTuple):
    """What the running transitions look at: the master's verdict and buttons this cycle."""

    fresh: bool
    clutch: bool
    present: bool


# The running transitions, declared once: per state, (condition, next state, why) in order of
# priority; the first condition that holds fires. FOLLOWING is entered through the alignment check.
TRANSITIONS: dict[TeleopState, tuple[tuple[Callable[[Inputs], bool], TeleopState, str], ...]] = {
    TeleopState.FOLLOWING: (
        (lambda i: not i.fresh, TeleopState.ALIGNING, "master data stale"),
        (lambda i: i.clutch, TeleopState.CLUTCHED, "clutch pressed"),
        (lambda i: not i.present, TeleopState.ALIGNING, "operator not present"),
    ),
    TeleopState.CLUTCHED: (
        (lambda i: not i.fresh or not i.present, TeleopState.ALIGNING, "master stale or operator left during clutch"),
        (lambda i: not i.clutch, TeleopState.FOLLOWING, "clutch released"),
    ),
    TeleopState.ALIGNING: (
        (lambda i: i.fresh and i.present and not i.clutch, TeleopState.FOLLOWING, "aligned"),
    ),
}

Emit = Callable[[Level, str, Code, str], object]
SlavePose = Callable[[int], tuple[np.ndarray, np.ndarray]]


class Pair:
    """Runtime state of one master-slave pair (see the module docstring)."""

    def __init__(self, cfg: PairConfig, master: MasterDevice, period_s: float, ramp: RampLimits,
                 alignment_tolerance: float, emit: Emit, slave_pose: SlavePose,
                 tool_speed_m_s: float = math.inf, tool_angular_speed_rad_s: float = math.inf):
        self.cfg = cfg
        self.name = cfg.name
        self.master = master
        self.robot = cfg.robot
        self.state = TeleopState.DISABLED
        self.mapping = MotionMapping(cfg.scale, cfg.R_registration, cfg.q_tool_offset)
        self.impedance = MasterImpedance(cfg.eta_f, cfg.eta_v, period_s, cfg.force_max, cfg.force_rate_max)
        self.filter = VelocityKalman(3, period_s)
        self.ramp = Ramp(period_s, ramp)
        self.alignment_tolerance = alignment_tolerance
        self._emit = emit
        self._slave_pose = slave_pose
        self.snap: MasterSnapshot | None = None
        self.fresh = False
        self.stale_reported = False
        self.hold_t = np.zeros(3)
        self.hold_r = np.array([1.0, 0.0, 0.0, 0.0])
        self.t_d = np.zeros(3)
        self.r_d = np.array([1.0, 0.0, 0.0, 0.0])
        self.force = np.zeros(3)
        self.command = MasterCommand()
        self.alignment_error = math.nan
        # plausibility of the master stream (the bridge's watchdogs set these)
        self.seq = -1                   # last seq seen, and the bridge time it arrived
        self.arrival = 0.0
        self.prev_position: list[float] | None = None   # m, the last fresh sample's position
        self.prev_stamp = 0.0
        self.settle = 0                 # plausible samples still needed after a jump
        self.write_failed = False       # the last force command did not reach the master
        self.why_unusable: str | None = "no data"
        self.pose_ok = False            # this cycle's snapshot has a finite position and a usable quaternion
        # the desired tool pose moves no faster than this (m and rad per cycle)
        self.max_step = tool_speed_m_s * period_s
        self.max_turn = tool_angular_speed_rad_s * period_s

    @property
    def usable(self) -> bool:
        """The master may drive the slave: fresh, settled after a jump, and its last force
        command got through."""
        return self.fresh and self.settle == 0 and not self.write_failed

    @property
    def running(self) -> bool:
        """ALIGNING, FOLLOWING or CLUTCHED: the pair's own transitions apply."""
        return self.state in TRANSITIONS

    def zero_force(self) -> None:
        """No force from this pair's master until it follows again."""
        self.impedance.zero()
        self.force = np.zeros(3)

    def hold(self) -> None:
        """Hold the slave at its current setpoint pose, with zero master force."""
        self.hold_t, self.hold_r = self._slave_pose(self.robot)
        self.t_d, self.r_d = self.hold_t, self.hold_r
        self.zero_force()

    def enter(self, state: TeleopState, why: str) -> None:
        """Enter a holding state (ALIGNING, CLUTCHED), with an event."""
        self.hold()
        self.state = state
        self._emit(Level.INFO, self.name, Code(state.name.lower()), f"{state.name}: {why}")

    def transition(self) -> None:
        """Apply the first running transition whose condition holds (see ``TRANSITIONS``)."""
        snap = self.snap
        ok = self.usable
        inp = Inputs(ok, ok and snap.clutch, ok and snap.operator_present)
        for condition, target, why in TRANSITIONS[self.state]:
            if condition(inp):
                if target is TeleopState.FOLLOWING:
                    self._try_follow(why)
                else:
                    self.enter(target, why)
                return

    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """This cycle's desired tool pose: the mapped (and blended) master pose when following,
        else the hold pose."""
        if self.state is TeleopState.FOLLOWING:
            snap = self.snap
            t_tgt, r_tgt = self.mapping.target(snap.position, snap.orientation)
            self.t_d, self.r_d = self._capped(*self.ramp.apply(t_tgt, r_tgt))
        else:
            self.t_d, self.r_d = self.hold_t, self.hold_r
        return self.t_d, self.r_d

    def _capped(self, t: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The Cartesian speed cap: move from last cycle's desired pose towards (t, r) by at most
        ``max_step`` (m) and ``max_turn`` (rad)."""
        (x, y, z), (xd, yd, zd) = t.tolist(), self.t_d.tolist()     # plain floats: a 3-vector
        dx, dy, dz = x - xd, y - yd, z - zd
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if n > self.max_step:
            a = self.max_step / n
            t = np.array([xd + dx * a, yd + dy * a, zd + dz * a])
        angle = Q.angle_between(self.r_d, r)
        if angle > self.max_turn:
            r = Q.slerp(self.r_d, r, self.max_turn / angle)
        return t, r

    def _try_follow(self, why: str) -> None:
        snap = self.snap
        t_s, r_s = self._slave_pose(self.robot)
        self.alignment_error = self.mapping.alignment_error(snap.orientation, r_s)
        if self.alignment_error > self.alignment_tolerance:
            if self.state is not TeleopState.ALIGNING:
                self.enter(TeleopState.ALIGNING, f"orientation {math.degrees(self.alignment_error):.1f} deg off")
            return
        self.mapping.capture(snap.position, snap.orientation, t_s, r_s)
        t_tgt, r_tgt = self.mapping.target(snap.position, snap.orientation)
        self.ramp.start(t_s, r_s, t_tgt, r_tgt)
        self.filter.reset(snap.position)
        self.impedance.zero()
        self.state = TeleopState.FOLLOWING
        self._emit(Level.INFO, self.name, Code.FOLLOWING, f"following ({why}; orientation "
                   f"{math.degrees(self.alignment_error):.1f} deg off, blended in)")
