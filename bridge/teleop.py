"""The teleoperation component: one cycle of read, check, map, solve, command, feedback, write.

State machine (per master-slave pair, modelled on the dVRK teleoperation component):

    DISABLED --enable--> ENABLING (slaves and masters enabled and homed)
             --> ALIGNING (hold; wait for operator present, clutch up and the master orientation
                 within ``alignment_tolerance`` of the slave's)
             --> FOLLOWING <--clutch--> CLUTCHED
    any --fault--> FAULT (left only by an explicit enable)

Safe state: the slaves hold (the joint setpoint is frozen: nothing is derived from bad data) and
every master gets exactly zero force. A master that goes stale only affects its own pair (that
slave holds through the QP, that master's force is zero, following resumes through ALIGNING);
a stale, faulted or non-finite slave, a non-finite master, repeated QP failures, a servo tracking
error or an overrun storm put the whole bridge in FAULT (the QP couples all slaves).

Kinematic control runs on the commanded joint setpoints (the slaves' servos follow them); the
measured encoder positions are watched against the setpoints (tracking-error fault, like the
dVRK PID) and are what every reported distance is computed from.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from ruckig import InputParameter, OutputParameter, Ruckig

from controllers import quaternion as Q
from controllers.filters import VelocityKalman
from controllers.impedance import MasterImpedance
from controllers.mapping import MotionMapping
from drivers.base import (Lifecycle, MasterCommand, MasterDevice, MasterSnapshot, OperatingState, SlaveCommand,
                          SlaveDevice, SlaveSnapshot)


def _finite(*arrays: np.ndarray) -> bool:
    """All entries finite (a NaN or inf anywhere makes the sum non-finite)."""
    return all(math.isfinite(float(a.sum())) for a in arrays)


def _quat_ok(q: np.ndarray) -> bool:
    """A usable orientation: finite and of plausible norm (a zero or garbage quaternion is not)."""
    n2 = float(q @ q) if q.shape == (4,) else math.nan
    return math.isfinite(n2) and 0.25 < n2 < 4.0


def _rotate_into_body(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q)^T v for a unit quaternion q = (w, x, y, z): a base-frame vector in the body frame."""
    w, x, y, z = (q / math.sqrt(float(q @ q))).tolist()
    a, b, c = v.tolist()
    # t = 2 (q_v x v) with q conjugated, then v + w t + q_v x t (q_v negated for the inverse)
    tx, ty, tz = 2.0 * (-y * c + z * b), 2.0 * (-z * a + x * c), 2.0 * (-x * b + y * a)
    return np.array([a + w * tx + (-y * tz + z * ty), b + w * ty + (-z * tx + x * tz),
                     c + w * tz + (-x * ty + y * tx)])


class TeleopState(enum.IntEnum):
    DISABLED = 0
    ENABLING = 1
    ALIGNING = 2
    FOLLOWING = 3
    CLUTCHED = 4
    FAULT = 5


@dataclass
class Event:
    """Something the operator must know: a fault, a state change, a warning."""

    t: float
    cycle: int
    level: str          # "info" | "warning" | "fault"
    source: str         # device or pair name, or "bridge"
    code: str           # short machine-readable code, e.g. "slave_stale"
    message: str

    def as_dict(self) -> dict:
        return {"t": round(self.t, 6), "cycle": self.cycle, "level": self.level, "source": self.source,
                "code": self.code, "message": self.message}


@dataclass
class PairConfig:
    """One master driving one slave robot (index into the scene's robots)."""

    name: str
    master: MasterDevice
    robot: int
    scale: float = 0.5
    R_registration: np.ndarray | None = None   # master base -> slave world (camera) rotation
    q_tool_offset: np.ndarray | None = None
    eta_f: float = 350.0                        # N/m on master displacement
    eta_v: float = 10.0                         # N s/m
    force_max: float = 10.0                     # N
    force_rate_max: float = 500.0               # N/s


@dataclass
class TeleopParams:
    period_s: float = 0.001
    alignment_tolerance: float = math.radians(5.0)
    master_timeout_cycles: float = 3.0
    slave_timeout_cycles: float = 3.0
    qp_failures_to_fault: int = 5
    enable_timeout_s: float = 5.0
    tracking_error_limit_rad: float = 0.5       # dVRK PSM yaw/pitch PID limit
    tracking_error_limit_m: float = 0.05        # dVRK PSM insertion PID limit
    ramp_max_velocity: float = 2.0              # 1/s on the 0..1 blend from slave pose to target
    ramp_max_acceleration: float = 8.0
    ramp_max_jerk: float = 60.0


class _Ramp:
    """Jerk-limited 0 -> 1 blend (ruckig) from the slave's pose to the mapped target."""

    def __init__(self, dt: float, v: float, a: float, j: float):
        self.otg = Ruckig(1, dt)
        self.inp = InputParameter(1)
        self.out = OutputParameter(1)
        self.inp.max_velocity = [v]
        self.inp.max_acceleration = [a]
        self.inp.max_jerk = [j]
        self.s = 1.0
        self.dt_offset = np.zeros(3)
        self.rot_axis = np.array([1.0, 0.0, 0.0])
        self.rot_angle = 0.0

    def start(self, t_slave, r_slave, t_target, r_target) -> None:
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


class _Pair:
    """Runtime state of one master-slave pair."""

    def __init__(self, cfg: PairConfig, params: TeleopParams):
        self.cfg = cfg
        self.name = cfg.name
        self.master = cfg.master
        self.robot = cfg.robot
        self.state = TeleopState.DISABLED
        self.mapping = MotionMapping(cfg.scale, cfg.R_registration, cfg.q_tool_offset)
        self.impedance = MasterImpedance(cfg.eta_f, cfg.eta_v, params.period_s, cfg.force_max, cfg.force_rate_max)
        self.filter = VelocityKalman(3, params.period_s)
        self.ramp = _Ramp(params.period_s, params.ramp_max_velocity, params.ramp_max_acceleration,
                          params.ramp_max_jerk)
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


class Bridge:
    """The teleoperation loop body. ``step(cycle, now)`` is called by the scheduler each period.

    ``scene`` gives the slave robots' kinematics, constraints and Problem (6) parameters;
    ``slaves[i]`` is the device of ``scene.kins[i]``; ``pairs`` the master-slave pairs.
    """

    def __init__(self, scene, slaves: Sequence[SlaveDevice], pairs: Sequence[PairConfig],
                 params: TeleopParams | None = None, on_event: Callable[[Event], None] | None = None):
        self.params = params or TeleopParams()
        p = self.params
        self.scene = scene
        self.kins = scene.kins
        if len(slaves) != len(self.kins):
            raise ValueError(f"{len(self.kins)} robots in the scene but {len(slaves)} slave devices")
        for dev, k in zip(slaves, self.kins):
            if getattr(dev, "n_joints", k.n) != k.n:
                raise ValueError(f"slave {dev.name}: {dev.n_joints} joints, robot {k.name} has {k.n}")
        self.slaves = list(slaves)
        scene.config.dt = p.period_s
        self.qp = scene.make_qp()
        self.pairs = [_Pair(c, p) for c in pairs]
        robots_paired = [c.robot for c in pairs]
        if len(set(robots_paired)) != len(robots_paired):
            raise ValueError("each slave robot can be driven by one master only")
        self.on_event = on_event
        self.events: list[Event] = []
        self.dt = p.period_s
        self.cycle = 0
        self.now = 0.0
        self.heartbeat = 0
        self.fault_reason: str | None = None
        self._enable_requested = False
        self._disable_requested = False
        self._just_enabled = False
        self._enable_t0 = 0.0
        self.qp_failures = 0
        self.qp_failures_total = 0
        self.last_result = None
        n = [k.n for k in self.kins]
        self.q_cmd = [np.zeros(m) for m in n]
        # A slave gets commands only once its setpoint was taken from a finite measurement.
        self.cmd_valid = [False] * len(n)
        self.qdot = [np.zeros(m) for m in n]
        self.slave_snaps: list[SlaveSnapshot | None] = [None] * len(self.slaves)
        self.t_d = [np.zeros(3) for _ in self.kins]
        self.r_d = [np.array([1.0, 0.0, 0.0, 0.0]) for _ in self.kins]
        self.track_limit = [np.array([p.tracking_error_limit_m if t == "P" else p.tracking_error_limit_rad
                                      for t in k.joint_types]) for k in self.kins]
        self.lap: Callable[[int], None] = lambda i: None
        self.recorder = None

    # ------------------------------------------------------------------ operator interface
    @property
    def state(self) -> TeleopState:
        """The bridge's overall state: FAULT/DISABLED/ENABLING, else the least advanced pair's."""
        states = [pr.state for pr in self.pairs] or [TeleopState.DISABLED]
        if TeleopState.FAULT in states:
            return TeleopState.FAULT
        return min(states)

    def enable(self) -> None:
        """Request enabling (also the only way out of FAULT). Takes effect next cycle."""
        self._enable_requested = True

    def disable(self) -> None:
        self._disable_requested = True

    def emit(self, level: str, source: str, code: str, message: str) -> Event:
        ev = Event(self.now, self.cycle, level, source, code, message)
        self.events.append(ev)
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:  # a logging sink must never break the loop
                pass
        return ev

    def fault(self, source: str, code: str, message: str) -> None:
        """Enter FAULT (once per episode): hold every slave, zero every master force."""
        if self.fault_reason is None:
            self.fault_reason = f"{source}: {message}"
            self.emit("fault", source, code, message)
        for pr in self.pairs:
            pr.state = TeleopState.FAULT
            pr.impedance.zero()
            pr.force = np.zeros(3)
        for qd in self.qdot:
            qd[:] = 0.0

    def on_overrun_storm(self, count: int) -> None:
        """Scheduler callback: ``count`` overruns in a row. FAULT at once (if running): the next
        write already holds."""
        if self.state not in (TeleopState.DISABLED, TeleopState.FAULT):
            self.fault("bridge", "overrun_storm", f"{count} cycle overruns in a row")

    # ------------------------------------------------------------------ lifecycle
    def startup(self) -> bool:
        """Configure and activate every device; False (with events) if any failed."""
        ok = True
        for dev in [*self.slaves, *(pr.master for pr in self.pairs)]:
            for step in (dev.configure, dev.activate):
                st = step()
                if not st.ok or dev.lifecycle is Lifecycle.ERROR:
                    self.emit("fault", dev.name, "device_start", st.message or f"{step.__name__} failed")
                    ok = False
                    break
        if not ok:
            self.fault("bridge", "startup", "a device failed to start; see the events before this one")
        return ok

    def shutdown(self) -> None:
        """Hold and zero forces one last time, then deactivate and shut the devices down."""
        for pr in self.pairs:
            pr.impedance.zero()
            try:
                pr.master.write(self.now, MasterCommand(heartbeat=self.heartbeat))
            except Exception:
                pass
        for dev in [*self.slaves, *(pr.master for pr in self.pairs)]:
            try:
                dev.request_state("disable")
            except Exception:
                pass
            dev.deactivate()
            dev.shutdown()

    # ------------------------------------------------------------------ one cycle
    def step(self, cycle: int, now: float) -> bool:
        self.cycle, self.now = cycle, now
        self.heartbeat += 1
        try:
            self._read(now)
            self.lap(0)
            self._check(now)
            if not self._just_enabled:
                self._transitions(now)
            self._just_enabled = False
            self._solve()
        except Exception as exc:  # a bug or a driver surprise: safe state, never out of the loop
            self.fault("bridge", "exception", f"{type(exc).__name__} in the control cycle: {exc}")
        self.lap(1)
        try:
            self._write(now)
        except Exception as exc:
            self.fault("bridge", "exception", f"{type(exc).__name__} while writing commands: {exc}")
        self.lap(2)
        if self.recorder is not None:
            try:
                self.recorder.record(self)
            except Exception as exc:  # recording is off the critical path: say so, keep going
                if not getattr(self, "_recorder_failed", False):
                    self._recorder_failed = True
                    self.emit("warning", "recorder", "recorder_error", f"recording stopped: {exc}")
                self.recorder = None
        self.lap(3)
        return True

    def _read(self, now: float) -> None:
        for i, dev in enumerate(self.slaves):
            try:
                self.slave_snaps[i] = dev.read(now)
            except Exception as exc:  # a driver bug is a stale device, never a crash
                self.slave_snaps[i] = None
                self._driver_error(dev, exc)
        for pr in self.pairs:
            try:
                pr.snap = pr.master.read(now)
            except Exception as exc:
                pr.snap = None
                self._driver_error(pr.master, exc)

    def _driver_error(self, dev, exc: Exception) -> None:
        if self.fault_reason is None:
            self.emit("warning", dev.name, "driver_exception", f"read raised {type(exc).__name__}: {exc}")

    def _check(self, now: float) -> None:
        p = self.params
        if self._disable_requested:
            self._disable_requested = False
            self._enable_requested = False
            for pr in self.pairs:
                pr.state = TeleopState.DISABLED
                pr.impedance.zero()
            self._request_all("disable")
            self.emit("info", "bridge", "disabled", "teleoperation disabled by request")
        if self._enable_requested:
            self._enable_requested = False
            self.fault_reason = None
            self.qp_failures = 0
            self._request_all("enable")
            for pr in self.pairs:
                pr.state = TeleopState.ENABLING
                pr.impedance.zero()
            self._enable_t0 = now
            self.emit("info", "bridge", "enabling", "enabling slaves and masters")
        for pr in self.pairs:  # every state: nothing may act on an old freshness verdict
            pr.fresh = self._master_fresh(pr, now)
        st = self.state
        if st in (TeleopState.DISABLED, TeleopState.FAULT):
            return
        if st is TeleopState.ENABLING:
            self._check_enabling(now)
            return
        # Running (ALIGNING / FOLLOWING / CLUTCHED): every watchdog.
        slave_timeout = p.slave_timeout_cycles * self.dt
        for i, (dev, snap) in enumerate(zip(self.slaves, self.slave_snaps)):
            if snap is None or snap.stamp <= 0.0:
                return self.fault(dev.name, "slave_no_data", "no valid joint state")
            age = now - snap.stamp
            if age > slave_timeout - 0.5 * self.dt:
                return self.fault(dev.name, "slave_stale", f"joint state is {age * 1e3:.1f} ms old "
                                  f"(limit {slave_timeout * 1e3:.1f} ms)")
            if snap.state is OperatingState.FAULT:
                return self.fault(dev.name, "slave_fault", f"slave reports FAULT ({dev.status.message or 'no detail'})")
            if snap.state is not OperatingState.ENABLED:
                return self.fault(dev.name, "slave_not_enabled", f"slave is {snap.state.value}")
            if not _finite(snap.position, snap.velocity):
                return self.fault(dev.name, "slave_non_finite", "non-finite joint state")
            if snap.position.shape != self.q_cmd[i].shape:
                return self.fault(dev.name, "slave_shape", f"{snap.position.shape} joint values, expected {self.q_cmd[i].shape}")
            err = np.abs(snap.position - self.q_cmd[i])
            if (err > self.track_limit[i]).any():
                j = int(np.argmax(err - self.track_limit[i]))
                return self.fault(dev.name, "tracking_error", f"joint {j + 1} is {err[j]:.4f} from its setpoint "
                                  f"(limit {self.track_limit[i][j]:.4f})")
        for pr in self.pairs:
            snap = pr.snap
            if snap is not None and snap.stamp > 0.0 and not (_finite(snap.position) and _quat_ok(snap.orientation)):
                return self.fault(pr.master.name, "master_non_finite", "non-finite master pose or invalid quaternion")
            if snap is not None and snap.state is OperatingState.FAULT:
                return self.fault(pr.master.name, "master_fault", f"master reports FAULT ({pr.master.status.message})")
            if pr.fresh:
                pr.filter.update(snap.position)
                if pr.stale_reported:
                    pr.stale_reported = False
                    self.emit("info", pr.master.name, "master_fresh", "master data fresh again")
            elif not pr.stale_reported:
                pr.stale_reported = True
                if snap is not None and snap.stamp > 0 and snap.state is not OperatingState.ENABLED:
                    self.emit("warning", pr.master.name, "master_not_enabled",
                              f"master is {snap.state.value}: {pr.name} holds, force zero, re-align to follow")
                else:
                    age = (now - snap.stamp) * 1e3 if snap is not None and snap.stamp > 0 else math.inf
                    self.emit("warning", pr.master.name, "master_stale",
                              f"master data {age:.1f} ms old: {pr.name} holds, force zero, re-align to follow")

    def _request_all(self, command: str) -> None:
        for dev in [*self.slaves, *(pr.master for pr in self.pairs)]:
            try:
                dev.request_state(command)
            except Exception as exc:
                self.emit("warning", dev.name, "state_command", f"{command} request failed: {exc}")

    def _master_fresh(self, pr: _Pair, now: float) -> bool:
        snap = pr.snap
        if snap is None or snap.stamp <= 0.0:
            return False
        limit = self.params.master_timeout_cycles * self.dt - 0.5 * self.dt
        return ((now - snap.stamp) <= limit and snap.state is OperatingState.ENABLED
                and _finite(snap.position) and _quat_ok(snap.orientation))

    def _check_enabling(self, now: float) -> None:
        ready = True
        slave_timeout = self.params.slave_timeout_cycles * self.dt - 0.5 * self.dt
        for i, (dev, snap) in enumerate(zip(self.slaves, self.slave_snaps)):
            good = (snap is not None and snap.stamp > 0.0 and now - snap.stamp <= slave_timeout
                    and snap.state is OperatingState.ENABLED and snap.position.shape == self.q_cmd[i].shape
                    and snap.velocity.shape == self.q_cmd[i].shape and _finite(snap.position, snap.velocity))
            if good:
                # hold exactly where the slave is while the others come up (keeps its watchdog fed)
                self.q_cmd[i] = np.array(snap.position, dtype=float)
                self.cmd_valid[i] = True
            if not good or not snap.is_homed:
                ready = False
        for pr in self.pairs:
            if not pr.fresh:  # enabled, recent, finite pose and a valid quaternion
                ready = False
        if not ready:
            if now - self._enable_t0 > self.params.enable_timeout_s:
                bad = [d.name for d, s in zip(self.slaves, self.slave_snaps)
                       if s is None or s.state is not OperatingState.ENABLED or not np.isfinite(s.position).all()]
                bad += [pr.master.name for pr in self.pairs if pr.snap is None or pr.snap.state is not OperatingState.ENABLED]
                self.fault("bridge", "enable_timeout", f"not enabled after {self.params.enable_timeout_s:.1f} s: "
                           f"{', '.join(bad) or 'unknown'}")
            return
        for i, snap in enumerate(self.slave_snaps):
            self.q_cmd[i] = np.array(snap.position, dtype=float)
            self.qdot[i][:] = 0.0
        for i, k in enumerate(self.kins):
            k.update(self.q_cmd[i])
            self.t_d[i], self.r_d[i] = k.t.copy(), k.r.copy()
        for pr in self.pairs:
            self._hold(pr)
            pr.state = TeleopState.ALIGNING
        # the running watchdogs check everything again next cycle before anything may follow
        self._just_enabled = True
        self.emit("info", "bridge", "enabled", "slaves enabled and homed; aligning")

    # ------------------------------------------------------------------ transitions and mapping
    def _slave_pose(self, i: int):
        k = self.kins[i]
        k.update(self.q_cmd[i])
        return k.t.copy(), k.r.copy()

    def _hold(self, pr: _Pair) -> None:
        pr.hold_t, pr.hold_r = self._slave_pose(pr.robot)
        pr.t_d, pr.r_d = pr.hold_t, pr.hold_r
        pr.impedance.zero()
        pr.force = np.zeros(3)

    def _transitions(self, now: float) -> None:
        p = self.params
        for pr in self.pairs:
            if pr.state in (TeleopState.DISABLED, TeleopState.ENABLING, TeleopState.FAULT):
                continue
            snap = pr.snap
            ready = pr.fresh and snap.operator_present and not snap.clutch
            if pr.state is TeleopState.FOLLOWING:
                if not pr.fresh:
                    self._enter(pr, TeleopState.ALIGNING, "master data stale")
                elif snap.clutch:
                    self._enter(pr, TeleopState.CLUTCHED, "clutch pressed")
                elif not snap.operator_present:
                    self._enter(pr, TeleopState.ALIGNING, "operator not present")
            elif pr.state is TeleopState.CLUTCHED:
                if not pr.fresh or not snap.operator_present:
                    self._enter(pr, TeleopState.ALIGNING, "master stale or operator left during clutch")
                elif not snap.clutch:
                    self._try_follow(pr, "clutch released")
            elif pr.state is TeleopState.ALIGNING and ready:
                self._try_follow(pr, "aligned")
            # targets for this cycle
            if pr.state is TeleopState.FOLLOWING:
                t_tgt, r_tgt = pr.mapping.target(snap.position, snap.orientation)
                pr.t_d, pr.r_d = pr.ramp.apply(t_tgt, r_tgt)
            else:
                pr.t_d, pr.r_d = pr.hold_t, pr.hold_r
            self.t_d[pr.robot], self.r_d[pr.robot] = pr.t_d, pr.r_d

    def _try_follow(self, pr: _Pair, why: str) -> None:
        snap = pr.snap
        t_s, r_s = self._slave_pose(pr.robot)
        pr.alignment_error = pr.mapping.alignment_error(snap.orientation, r_s)
        if pr.alignment_error > self.params.alignment_tolerance:
            if pr.state is not TeleopState.ALIGNING:
                self._enter(pr, TeleopState.ALIGNING, f"orientation {math.degrees(pr.alignment_error):.1f} deg off")
            return
        pr.mapping.capture(snap.position, snap.orientation, t_s, r_s)
        t_tgt, r_tgt = pr.mapping.target(snap.position, snap.orientation)
        pr.ramp.start(t_s, r_s, t_tgt, r_tgt)
        pr.filter.reset(snap.position)
        pr.impedance.zero()
        pr.state = TeleopState.FOLLOWING
        self.emit("info", pr.name, "following", f"following ({why}; orientation "
                  f"{math.degrees(pr.alignment_error):.1f} deg off, blended in)")

    def _enter(self, pr: _Pair, state: TeleopState, why: str) -> None:
        self._hold(pr)
        pr.state = state
        self.emit("info", pr.name, state.name.lower(), f"{state.name}: {why}")

    # ------------------------------------------------------------------ solve and command
    def _solve(self) -> None:
        st = self.state
        if st in (TeleopState.DISABLED, TeleopState.ENABLING, TeleopState.FAULT):
            for qd in self.qdot:
                qd[:] = 0.0
            return
        res = self.qp.step(self.q_cmd, self.t_d, self.r_d)
        self.last_result = res
        if not res.ok:
            # A failed step commands zero velocity (hold) at once; only a run of them is a FAULT.
            self.qp_failures += 1
            self.qp_failures_total += 1
            if self.qp_failures >= self.params.qp_failures_to_fault:
                return self.fault("controller", "qp_failures", f"{self.qp_failures} QP failures in a row "
                                  f"(last: {res.status})")
            for qd in self.qdot:
                qd[:] = 0.0
            for pr in self.pairs:  # the slaves hold this cycle: no force from last cycle's error
                pr.impedance.zero()
                pr.force = np.zeros(3)
            return
        self.qp_failures = 0
        for i, s in enumerate(self.qp.cols):
            self.qdot[i] = res.qdot[s].copy()
            self.q_cmd[i] = self.q_cmd[i] + self.dt * self.qdot[i]
        # Eq. (7): force from the slave's tracking error (kinematics at the setpoint the QP used).
        for pr in self.pairs:
            if pr.state is TeleopState.FOLLOWING:
                k = self.kins[pr.robot]
                t_err = k.t - pr.t_d
                pr.force = pr.impedance.compute(t_err, pr.mapping.R_master_from_slave, pr.mapping.scale,
                                                pr.filter.velocity)
            else:
                pr.impedance.zero()
                pr.force = np.zeros(3)

    def _write(self, now: float) -> None:
        hb = self.heartbeat
        for i, dev in enumerate(self.slaves):
            if not self.cmd_valid[i] or self.state is TeleopState.DISABLED:
                continue
            try:
                dev.write(now, SlaveCommand(self.q_cmd[i].copy(), self.qdot[i].copy(), hb))
            except Exception as exc:
                self._driver_error(dev, exc)
        for pr in self.pairs:
            f = pr.force
            if pr.state is not TeleopState.FOLLOWING or not np.isfinite(f).all():
                f = np.zeros(3)
            # Eq. (7) gives the force in the master base frame; CRTK body/servo_cf wants the body frame.
            if pr.snap is not None and f.any() and _finite(pr.snap.orientation):
                f = _rotate_into_body(pr.snap.orientation, f)
            pr.command = MasterCommand(force=f, torque=np.zeros(3), heartbeat=hb)
            try:
                pr.master.write(now, pr.command)
            except Exception as exc:
                self._driver_error(pr.master, exc)

    # ------------------------------------------------------------------ telemetry
    def telemetry(self) -> dict:
        """A small snapshot for remote monitoring (built off the hot path, on demand)."""
        res = self.last_result
        return {
            "t": self.now, "cycle": self.cycle, "heartbeat": self.heartbeat, "state": self.state.name,
            "fault": self.fault_reason,
            "pairs": {pr.name: {"state": pr.state.name, "force_N": pr.force.tolist()} for pr in self.pairs},
            "qp": None if res is None else {"status": res.status, "iterations": res.iterations,
                                            "step_us": res.step_time_us, "solver": res.solver},
        }
