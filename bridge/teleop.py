"""The bridge's controller: what is coupled across robots, behind ``read``, ``update``, ``write``
and ``publish`` (ros2_control's split: the runner owns and times the loop, devices only read and
write, this class only updates).

One cycle:

- ``read(cycle, now)``: every device's latest snapshot (drivers never raise: a failed read is
  ``None`` and the driver's ``io_error`` says why);
- ``update()``: operator requests, the watchdogs (``bridge.watchdogs``, pure functions) on every
  device before any state-specific code, each pair's state machine (``bridge.pair``), Problem (6)
  for all slaves at once, the integration to joint setpoints, Eq. (7) forces; the cycle record
  (``bridge.cycle``) is filled;
- ``write()``: every slave's ``servo_jp`` and every master's wrench (body frame);
- ``publish()``: hands the cycle record to the recorder (off the critical path in spirit: a
  failing recorder is dropped with a warning).

Safe state (``safe_state``, the one place that does it): every slave holds (zero joint velocity,
the setpoint frozen: nothing is derived from bad data) and every master gets exactly zero force.
A master that goes stale only affects its own pair (that slave holds through the QP, that
master's force is zero, following resumes through ALIGNING); a stale, faulted or non-finite slave,
a non-finite master, repeated QP failures, a servo tracking error or an overrun storm put the
whole bridge in FAULT (the QP couples all slaves).

Kinematic control runs on the commanded joint setpoints (the slaves' servos follow them); the
measured encoder positions are watched against the setpoints (tracking-error fault, like the
dVRK PID) and are what every reported distance is computed from.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from drivers.base import (Lifecycle, MasterCommand, MasterDevice, OperatingState, SlaveCommand, SlaveDevice,
                          SlaveSnapshot)

from . import watchdogs as WD
from .cycle import CycleLog
from .events import Code, Event, EventLog, Level
from .pair import Pair, PairConfig, RampLimits, TeleopState

__all__ = ["Bridge", "PairConfig", "TeleopParams", "TeleopState", "Event"]


def _frozen_zeros(n: int) -> np.ndarray:
    """A read-only zero vector: shared by every command that holds (no allocation, and nobody
    can write into what a device may keep)."""
    z = np.zeros(n)
    z.flags.writeable = False
    return z


_ZERO3 = _frozen_zeros(3)


def _rotate_into_body(q, v) -> np.ndarray:
    """R(q)^T v for a quaternion q = (w, x, y, z) (normalised here): a base-frame vector in the
    body frame. Plain floats (arrays or sequences in, a new (3,) array out)."""
    w, x, y, z = q.tolist() if type(q) is np.ndarray else q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    a, b, c = v.tolist() if type(v) is np.ndarray else v
    # t = 2 (q_v x v) with q conjugated, then v + w t + q_v x t (q_v negated for the inverse)
    tx, ty, tz = 2.0 * (-y * c + z * b), 2.0 * (-z * a + x * c), 2.0 * (-x * b + y * a)
    return np.array([a + w * tx + (-y * tz + z * ty), b + w * ty + (-z * tx + x * tz),
                     c + w * tz + (-x * ty + y * tx)])


def _no_lap(phase: str) -> None:
    """``Bridge.update`` without phase timing."""


@dataclass
class TeleopParams:
    """Teleoperation and watchdog settings (SI units; timeouts in cycles of ``period_s``)."""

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
    # Plausibility of master samples: faster than this between two samples is a jump (the pair
    # holds, re-aligns, and may follow again after master_settle_cycles plausible samples).
    master_speed_limit_m_s: float = 2.0
    master_settle_cycles: int = 50
    # Cartesian speed cap on every desired tool pose (a last line behind the jump gate).
    tool_speed_limit_m_s: float = 1.0
    tool_angular_speed_limit_rad_s: float = 10.0
    # How far a device stamp may lie ahead of the bridge clock before the sample is rejected.
    future_stamp_tolerance_s: float = 0.002
    # Events: repeats of one (source, code) within this interval are counted, not kept.
    event_coalesce_s: float = 1.0
    event_buffer: int = 10_000


class Bridge:
    """The teleoperation controller over ``scene``'s robots (see the module docstring).

    ``slaves[i]`` is the device of ``scene.kins[i]``; ``masters`` the master devices, which
    ``pairs`` name; ``on_event`` is called with each event as it happens.
    """

    def __init__(self, scene, slaves: Sequence[SlaveDevice], masters: Sequence[MasterDevice],
                 pairs: Sequence[PairConfig], params: TeleopParams | None = None,
                 on_event: Callable[[Event], None] | None = None):
        self.params = p = params or TeleopParams()
        self.scene = scene
        self.kins = scene.kins
        if len(slaves) != len(self.kins):
            raise ValueError(f"{len(self.kins)} robots in the scene but {len(slaves)} slave devices")
        for dev, k in zip(slaves, self.kins):
            if getattr(dev, "n_joints", k.n) != k.n:
                raise ValueError(f"slave {dev.name}: {dev.n_joints} joints, robot {k.name} has {k.n}")
        robots_paired = [c.robot for c in pairs]
        if len(set(robots_paired)) != len(robots_paired):
            raise ValueError("each slave robot can be driven by one master only")
        by_name = {m.name: m for m in masters}
        missing = [c.master for c in pairs if c.master not in by_name]
        if missing:
            raise ValueError(f"pairs name unknown masters: {', '.join(missing)}; known: {', '.join(by_name) or 'none'}")
        self.slaves = list(slaves)
        self.dt = p.period_s
        self.qp = scene.make_qp(dt=p.period_s)
        self.log = EventLog(on_event, p.event_coalesce_s, p.event_buffer)
        ramp = RampLimits(p.ramp_max_velocity, p.ramp_max_acceleration, p.ramp_max_jerk)
        self.pairs = [Pair(c, by_name[c.master], p.period_s, ramp, p.alignment_tolerance, self.emit,
                           self._slave_pose, p.tool_speed_limit_m_s, p.tool_angular_speed_limit_rad_s)
                      for c in pairs]
        n = [k.n for k in self.kins]
        self.limits = WD.Limits(
            period_s=p.period_s, slave_timeout_s=p.slave_timeout_cycles * p.period_s,
            master_timeout_s=p.master_timeout_cycles * p.period_s,
            track=tuple(np.array([p.tracking_error_limit_m if t == "P" else p.tracking_error_limit_rad
                                  for t in k.joint_types]) for k in self.kins),
            future_s=p.future_stamp_tolerance_s, master_speed_m_s=p.master_speed_limit_m_s)
        self.cycle = 0
        self.now = 0.0
        self.heartbeat = 0
        self.fault_reason: str | None = None
        self._enable_requested = False
        self._disable_requested = False
        self._just_enabled = False
        self._enable_t0 = 0.0
        self._slow_reported: set[str] = set()
        self._source_stamps = [0.0] * len(slaves)
        self._jaws = [math.nan] * len(slaves)
        self.qp_failures = 0
        self.qp_failures_total = 0
        self.last_result = None
        self.state = TeleopState.DISABLED
        # The setpoints and joint velocities are handed to the slaves as they are (no copy): they
        # are never written in place, only rebound to new arrays (or to the read-only zeros).
        self.q_cmd = [np.zeros(m) for m in n]
        # A slave gets commands only once its setpoint was taken from a finite measurement.
        self.cmd_valid = [False] * len(n)
        self._zero_qdot = [_frozen_zeros(m) for m in n]
        self.qdot = list(self._zero_qdot)
        self.slave_snaps: list[SlaveSnapshot | None] = [None] * len(self.slaves)
        # per slave: the last seq seen and the bridge time it arrived (freshness by arrival)
        self._slave_seq = [-1] * len(self.slaves)
        self._slave_arrival = [0.0] * len(self.slaves)
        self.t_d = [np.zeros(3) for _ in self.kins]
        self.r_d = [np.array([1.0, 0.0, 0.0, 0.0]) for _ in self.kins]
        self.cycles = CycleLog(sum(n), len(n), len(self.pairs), n_rows=self.qp.m)
        self.recorder = None
        self.taps: list = []   # bridge.tap.CycleTap: records for telemetry/recording threads
        # events from other threads (post / post_event), emitted by the loop in its publish phase;
        # bounded: a thread that posts in a loop cannot grow the bridge's memory
        self._posted: deque = deque(maxlen=1024)

    # ------------------------------------------------------------------ operator interface
    @property
    def events(self) -> list[Event]:
        """Every event of the run so far, oldest first."""
        return self.log.events

    @property
    def record(self):
        """This cycle's record (``bridge.cycle.CycleRecord``)."""
        return self.cycles.current

    def enable(self) -> None:
        """Request enabling (also the only way out of FAULT). Takes effect next cycle."""
        self._enable_requested = True

    def disable(self) -> None:
        """Request disabling: every pair DISABLED, devices asked to disable. Next cycle."""
        self._disable_requested = True

    def disable_devices(self) -> None:
        """Ask every device to disable now (a run that starts DISABLED: the devices in the state
        an operator's disable leaves them in), with no state change of the bridge."""
        self._request_all("disable")

    def emit(self, level: Level, source: str, code: Code, message: str, records: list | None = None) -> Event:
        """Record an event (and hand it to the sink) at the current cycle."""
        return self.log.emit(self.now, self.cycle, level, source, code, message, records)

    def post_event(self, level: Level, source: str, code: Code, message: str) -> None:
        """An event from another thread (a telemetry or recording thread): queued, and emitted by
        the loop in its next publish phase (the event log has one writer, the loop)."""
        self._posted.append((level, source, code, message))

    def drain_posted(self) -> None:
        """Emit the events other threads posted (the loop does it each cycle; after the loop, the
        thread that ran it)."""
        while self._posted:
            self.emit(*self._posted.popleft())

    def safe_state(self, state: TeleopState | None = None) -> None:
        """Hold every slave (zero joint velocity: the setpoint stays where it is) and zero every
        master force; with ``state``, every pair enters it."""
        self.qdot[:] = self._zero_qdot
        for pr in self.pairs:
            if state is not None:
                pr.state = state
            pr.zero_force()
        if state is not None:
            self._update_state()

    def fault(self, source: str, code: Code, message: str) -> None:
        """Enter FAULT (one event per episode, carrying the last cycle records): safe state."""
        if self.fault_reason is None:
            self.fault_reason = f"{source}: {message}"
            self.emit(Level.FAULT, source, code, message, records=self.cycles.last())
        self.safe_state(TeleopState.FAULT)

    def on_overrun_storm(self, count: int) -> None:
        """Scheduler callback: ``count`` overruns in a row. FAULT at once (if running): the next
        write already holds."""
        if self.state not in (TeleopState.DISABLED, TeleopState.FAULT):
            self.fault("bridge", Code.OVERRUN_STORM, f"{count} cycle overruns in a row")

    def _update_state(self) -> None:
        """The bridge's overall state: FAULT if any pair is, else the least advanced pair's."""
        states = [pr.state for pr in self.pairs]
        if not states:
            self.state = TeleopState.DISABLED
        elif TeleopState.FAULT in states:
            self.state = TeleopState.FAULT
        else:
            self.state = min(states)

    # ------------------------------------------------------------------ lifecycle
    def _devices(self) -> list:
        return [*self.slaves, *(pr.master for pr in self.pairs)]

    def startup(self) -> bool:
        """Configure and activate every device; False (with events) if any failed."""
        failed = []
        for dev in self._devices():
            for step in (dev.configure, dev.activate):
                st = step()
                if not st.ok or dev.lifecycle is Lifecycle.ERROR:
                    failed.append(st.message or f"{dev.name}: {step.__name__} failed")
                    self.emit(Level.FAULT, dev.name, Code.DEVICE_START, failed[-1])
                    break
        if failed:
            more = f" (and {len(failed) - 1} more; see the events before this one)" if len(failed) > 1 else ""
            self.fault("bridge", Code.STARTUP, f"a device failed to start: {failed[0]}{more}")
        return not failed

    def shutdown(self) -> None:
        """Hold and zero forces one last time, then deactivate and shut the devices down."""
        for pr in self.pairs:
            pr.impedance.zero()
            pr.master.write(self.now, MasterCommand(heartbeat=self.heartbeat))
        # every device disabled and deactivated before any is shut down: a CAN robot's drives watch
        # the bridge's heartbeat, which ended with the loop, and its deactivate clears that watch;
        # one robot's shutdown (closing its buses) must not keep another's from it that long
        devices = self._devices()
        for dev in devices:
            dev.request_state("disable")
            dev.deactivate()
        for dev in devices:
            dev.shutdown()

    # ------------------------------------------------------------------ one cycle
    def step(self, cycle: int, now: float) -> None:
        """One whole cycle without phase timing (tests, simple loops): read, update, write, publish."""
        self.read(cycle, now)
        self.update()
        self.write()
        self.publish()

    def read(self, cycle: int, now: float) -> None:
        """Take every device's latest snapshot (never blocks, never raises)."""
        self.cycle, self.now = cycle, now
        self.heartbeat += 1
        for i, dev in enumerate(self.slaves):
            self.slave_snaps[i] = snap = dev.read(now)
            if snap is None:
                self._driver_error(dev)
            elif snap.seq != self._slave_seq[i]:
                self._slave_seq[i], self._slave_arrival[i] = snap.seq, now
            self._notices(dev)
        for pr in self.pairs:
            pr.snap = snap = pr.master.read(now)
            if snap is None:
                self._driver_error(pr.master)
            elif snap.seq != pr.seq:
                pr.seq, pr.arrival = snap.seq, now
            self._notices(pr.master)

    def _notices(self, dev) -> None:
        for message in dev.take_notices():
            self.emit(Level.WARNING, dev.name, Code.DEVICE_NOTICE, message)

    def update(self, lap: Callable[[str], None] = _no_lap) -> None:
        """Requests, watchdogs, state machines, Problem (6), integration, Eq. (7); then the
        cycle record. An exception becomes a FAULT, never leaves the loop.

        ``lap(name)`` (the runner's ``CycleStats.lap``) closes each phase of
        ``scheduler.CONTROL_PHASES`` as it ends: ``check`` (requests, watchdogs), ``map`` (state
        machines, desired poses), ``solve`` (the QP step) and ``command`` (integration), both only
        when the QP ran, and ``feedback`` (Eq. (7) forces and the cycle record)."""
        try:
            self._requests()
            self._check()
            lap("check")
            if not self._just_enabled:
                self._transitions()
            self._just_enabled = False
            lap("map")
            self._solve(lap)
        except Exception as exc:  # a bug or a driver surprise: safe state, never out of the loop
            self.fault("bridge", Code.EXCEPTION, f"{type(exc).__name__} in the control cycle: {exc}")
        try:
            self._fill_record()
        except Exception as exc:  # a snapshot the record cannot take (the loop must go on, in FAULT)
            self.fault("bridge", Code.EXCEPTION, f"{type(exc).__name__} while recording the cycle: {exc}")
        lap("feedback")

    def write(self) -> None:
        """Send every slave its setpoint and every master its wrench (body frame)."""
        try:
            self._write()
        except Exception as exc:
            self.fault("bridge", Code.EXCEPTION, f"{type(exc).__name__} while writing commands: {exc}")

    def add_tap(self, slots: int = 256, every: int = 1):
        """A ``bridge.tap.CycleTap`` of this bridge's records, filled in the publish phase (every
        ``every``-th cycle). Add taps before the loop starts."""
        from .tap import CycleTap

        tap = CycleTap(self.record, slots=slots, every=every)
        self.taps.append(tap)
        return tap

    post = post_event   # the recorder's name for it

    def publish(self) -> None:
        """Hand this cycle's record to the recorder (if any) and to the taps (copies for other
        threads: no encoding, no I/O here), then start the next record."""
        for tap in self.taps:
            tap.push(self.record)
        if self.recorder is not None:
            try:
                self.recorder.record(self.record)
            except Exception as exc:  # recording is off the critical path: say so, keep going
                self.emit(Level.WARNING, "recorder", Code.RECORDER_ERROR, f"recording stopped: {exc}")
                self.recorder = None
        if self._posted:
            self.drain_posted()
        self.cycles.advance()

    # ------------------------------------------------------------------ update, in order
    def _driver_error(self, dev) -> None:
        if self.fault_reason is None:
            self.emit(Level.WARNING, dev.name, Code.DRIVER_EXCEPTION, dev.io_error)

    def _requests(self) -> None:
        """Operator requests: disable, then enable (which also clears a FAULT)."""
        if self._disable_requested:
            self._disable_requested = False
            self._enable_requested = False
            # DISABLED is not FAULT: the reason is history (the events keep it), and a driver's
            # errors while disabled are reported again (they are not while a fault is latched)
            self.fault_reason = None
            self.safe_state(TeleopState.DISABLED)
            self._request_all("disable")
            self.emit(Level.INFO, "bridge", Code.DISABLED, "teleoperation disabled by request")
        if self._enable_requested:
            self._enable_requested = False
            self.fault_reason = None
            self.qp_failures = 0
            self._request_all("enable")
            self.safe_state(TeleopState.ENABLING)
            self._enable_t0 = self.now
            self._slow_reported = set()
            self.emit(Level.INFO, "bridge", Code.ENABLING, "enabling slaves and masters")

    def _check(self) -> None:
        """Every device is checked before any state-specific code runs."""
        now, lim = self.now, self.limits
        for pr in self.pairs:  # every state: nothing may act on an old verdict (once per cycle)
            pr.pose_ok = ok = WD.master_pose_ok(pr.snap)
            pr.why_unusable = WD.master_unusable(pr.snap, now, lim, pr.arrival, ok)
            pr.fresh = pr.why_unusable is None
        st = self.state
        if st in (TeleopState.DISABLED, TeleopState.FAULT):
            return
        if st is TeleopState.ENABLING:
            self._check_enabling()
            return
        # Running (ALIGNING / FOLLOWING / CLUTCHED): every watchdog.
        for i, (dev, snap) in enumerate(zip(self.slaves, self.slave_snaps)):
            f = WD.slave_fault(dev.name, snap, self.q_cmd[i], lim.track[i], now, lim, dev.status.message,
                               self._slave_arrival[i])
            if f is not None:
                return self.fault(f.source, f.code, f.message)
        for pr in self.pairs:
            f = WD.master_fault(pr.master.name, pr.snap, pr.master.status.message, pr.pose_ok)
            if f is not None:
                return self.fault(f.source, f.code, f.message)
            if pr.fresh:
                self._gate(pr)
                pr.filter.update(pr.snap.position)
                if pr.stale_reported:
                    pr.stale_reported = False
                    self.emit(Level.INFO, pr.master.name, Code.MASTER_FRESH, "master data fresh again")
            elif not pr.stale_reported:
                pr.stale_reported = True
                pr.prev_position = None  # no jump test across a gap: following re-aligns anyway
                snap = pr.snap
                if snap is not None and snap.stamp > 0 and WD.in_future(snap.stamp, now, lim):
                    self.emit(Level.WARNING, pr.master.name, Code.MASTER_STAMP_FUTURE,
                              f"master sample rejected: {pr.why_unusable}; {pr.name} holds, force zero")
                elif snap is not None and snap.stamp > 0 and snap.state is not OperatingState.ENABLED:
                    self.emit(Level.WARNING, pr.master.name, Code.MASTER_NOT_ENABLED,
                              f"master is {snap.state.value}: {pr.name} holds, force zero, re-align to follow")
                else:
                    age = (now - snap.stamp) * 1e3 if snap is not None and snap.stamp > 0 else math.inf
                    self.emit(Level.WARNING, pr.master.name, Code.MASTER_STALE,
                              f"master data {age:.1f} ms old: {pr.name} holds, force zero, re-align to follow")

    def _gate(self, pr: Pair) -> None:
        """The plausibility gate on a fresh master sample: a jump while following holds the pair
        (ALIGNING) and following may resume only after ``master_settle_cycles`` plausible samples."""
        snap = pr.snap
        # Only a following pair turns master motion into slave motion: in the other states the
        # references are captured again before following starts, so a jump there moves nothing.
        jump = WD.master_jump(pr.prev_position, pr.prev_stamp, snap, self.limits) \
            if pr.state is TeleopState.FOLLOWING else None
        pr.prev_position, pr.prev_stamp = snap.position.tolist(), snap.stamp
        if jump is not None:
            pr.settle = self.params.master_settle_cycles
            pr.filter.reset(snap.position)
            self.emit(Level.WARNING, pr.master.name, Code.MASTER_JUMP,
                      f"{jump}: {pr.name} holds and re-aligns")
            pr.enter(TeleopState.ALIGNING, "master sample implausible")
        elif pr.settle:
            pr.settle -= 1

    def _request_all(self, command: str) -> None:
        for dev in self._devices():
            st = dev.request_state(command)
            if st is not None and not st.ok:
                self.emit(Level.WARNING, dev.name, Code.STATE_COMMAND, f"{command} request failed: {st.message}")

    def _check_enabling(self) -> None:
        """ENABLING: hold each slave where it is; once all slaves are usable and homed and every
        master is usable, take the hold poses and go to ALIGNING. Timeout: FAULT naming why."""
        now, lim = self.now, self.limits
        waiting = []
        for i, (dev, snap) in enumerate(zip(self.slaves, self.slave_snaps)):
            why = WD.slave_unusable(snap, self.kins[i].n, now, lim, self._slave_arrival[i])
            if why is None:
                # hold exactly where the slave is while the others come up (keeps its watchdog fed)
                self.q_cmd[i] = np.array(snap.position, dtype=float)
                self.cmd_valid[i] = True
                if not snap.is_homed:
                    why = "not homed"
            if why is None:
                why = self._too_slow(dev, self.params.slave_timeout_cycles * self.dt)
            if why is not None:
                waiting.append(f"{dev.name} ({why})")
        for pr in self.pairs:
            why = (pr.why_unusable if not pr.fresh
                   else self._too_slow(pr.master, self.params.master_timeout_cycles * self.dt))
            if why is not None:
                waiting.append(f"{pr.master.name} ({why})")
        if waiting:
            if now - self._enable_t0 > self.params.enable_timeout_s:
                self.fault("bridge", Code.ENABLE_TIMEOUT, f"not enabled after {self.params.enable_timeout_s:.1f} s: "
                           f"{', '.join(waiting)}")
            return
        for i, snap in enumerate(self.slave_snaps):
            self.q_cmd[i] = np.array(snap.position, dtype=float)
            self.qdot[i] = self._zero_qdot[i]
        found = WD.fixture_violations(self.qp.constraints, self.kins, self.q_cmd)
        if found:
            self.fault("bridge", Code.START_IN_FIXTURE, "not enabling: " + WD.describe_violations(found)
                       + "; move the robot out by hand and enable again")
            return
        for i, k in enumerate(self.kins):
            k.update(self.q_cmd[i])
            self.t_d[i], self.r_d[i] = k.t.copy(), k.r.copy()
        for pr in self.pairs:
            pr.hold()
            pr.state = TeleopState.ALIGNING
        self._update_state()
        # the running watchdogs check everything again next cycle before anything may follow
        self._just_enabled = True
        self.emit(Level.INFO, "bridge", Code.ENABLED, "slaves enabled and homed; aligning")

    def _too_slow(self, dev, timeout_s: float) -> str | None:
        """The driver's own readiness verdict (a stream too slow for the watchdog), reported once
        per enabling as an event."""
        why = dev.not_ready(self.now, timeout_s)
        if why is not None and dev.name not in self._slow_reported:
            self._slow_reported.add(dev.name)
            self.emit(Level.WARNING, dev.name, Code.DEVICE_TOO_SLOW, f"not following yet: {why}")
        return why

    def _slave_pose(self, i: int):
        k = self.kins[i]
        k.update(self.q_cmd[i])
        return k.t.copy(), k.r.copy()

    def _transitions(self) -> None:
        """Each running pair's own transitions, then its desired tool pose for this cycle."""
        for pr in self.pairs:
            if not pr.running:
                continue
            pr.transition()
            self.t_d[pr.robot], self.r_d[pr.robot] = pr.target()
        self._update_state()

    def _solve(self, lap: Callable[[str], None] = _no_lap) -> None:
        """Problem (6) for every slave at once, integration to setpoints, Eq. (7) forces
        (``lap``: see ``update``)."""
        if self.state in (TeleopState.DISABLED, TeleopState.ENABLING, TeleopState.FAULT):
            self.qdot[:] = self._zero_qdot
            return
        res = self.qp.step(self.q_cmd, self.t_d, self.r_d)
        lap("solve")
        self.last_result = res
        if not res.ok:
            # A failed step commands zero velocity (hold) at once; only a run of them is a FAULT.
            self.qp_failures += 1
            self.qp_failures_total += 1
            if self.qp_failures >= self.params.qp_failures_to_fault:
                return self.fault("controller", Code.QP_FAILURES, f"{self.qp_failures} QP failures in a row "
                                  f"(last: {res.status})")
            # the slaves hold this cycle: no force from last cycle's error
            return self.safe_state()
        self.qp_failures = 0
        for i, s in enumerate(self.qp.cols):
            self.qdot[i] = res.qdot[s].copy()
            self.q_cmd[i] = self.q_cmd[i] + self.dt * self.qdot[i]
        lap("command")
        # Eq. (7): force from the slave's tracking error (kinematics at the setpoint the QP used).
        for pr in self.pairs:
            if pr.state is TeleopState.FOLLOWING:
                (x, y, z), (xd, yd, zd) = self.kins[pr.robot].t.tolist(), pr.t_d.tolist()
                pr.force = pr.impedance.compute((x - xd, y - yd, z - zd), pr.mapping.R_master_from_slave_rows,
                                                pr.mapping.scale, pr.filter.velocity_floats)
            else:
                pr.zero_force()

    def _fill_record(self) -> None:
        rec = self.record
        rec.t, rec.cycle = self.now, self.cycle
        for r, s in enumerate(self.qp.cols):
            rec.q_cmd[s] = self.q_cmd[r]
            rec.qdot[s] = self.qdot[r]
            snap = self.slave_snaps[r]
            if snap is not None and snap.position.shape == (s.stop - s.start,):
                rec.q_meas[s] = snap.position
            else:
                rec.q_meas[s] = np.nan
            rec.t_d[r] = self.t_d[r]
            rec.r_d[r] = self.r_d[r]
        for p, pr in enumerate(self.pairs):
            rec.state[p] = int(pr.state)
            rec.force[p] = pr.force
            if pr.snap is not None and pr.snap.position.shape == (3,):
                rec.master_pos[p] = pr.snap.position
            else:
                rec.master_pos[p] = np.nan
        res = self.last_result  # the last QP step's (carried over while none runs)
        if res is not None:
            np.copyto(rec.dist, self.qp.dist)
            rec.qp_ok, rec.qp_status, rec.qp_solver = res.ok, res.status, res.solver
            rec.qp_step_us, rec.qp_iterations = res.step_time_us, res.iterations

    def _write(self) -> None:
        now, hb = self.now, self.heartbeat
        src, jaw = self._source_stamps, self._jaws
        for pr in self.pairs:
            # which master sample each slave's setpoint follows (latency probes), and the jaw from
            # the master's gripper: only while following (a held pair's jaw is not commanded)
            following = pr.state is TeleopState.FOLLOWING and pr.snap is not None
            src[pr.robot] = pr.snap.source_stamp if following else 0.0
            g = pr.snap.gripper if following else math.nan
            jaw[pr.robot] = g if math.isfinite(g) else math.nan
        disabled = self.state is TeleopState.DISABLED
        for i, dev in enumerate(self.slaves):
            if not self.cmd_valid[i] or disabled:
                continue
            # no copies: q_cmd and qdot are never written in place (see __init__), a device may keep them
            if not dev.write(now, SlaveCommand(self.q_cmd[i], self.qdot[i], hb, src[i], jaw[i])):
                # the slave no longer gets setpoints: nothing else is safe
                self.fault(dev.name, Code.SLAVE_WRITE_FAILED, f"setpoint not sent: {dev.io_error}")
        for pr in self.pairs:
            f = _ZERO3
            # a force only while following on this cycle's verdict (fresh: a usable pose and quaternion)
            if pr.state is TeleopState.FOLLOWING and pr.fresh:
                f0, f1, f2 = pr.force.tolist()
                if (f0 or f1 or f2) and math.isfinite(f0) and math.isfinite(f1) and math.isfinite(f2):
                    # Eq. (7) gives the force in the master base frame; CRTK body/servo_cf wants the body frame.
                    f = _rotate_into_body(pr.snap.orientation, (f0, f1, f2))
            pr.command = MasterCommand(force=f, torque=_ZERO3, heartbeat=hb)
            ok = pr.master.write(now, pr.command)
            if not ok and not pr.write_failed:
                # the operator may be feeling a stale force: hold this pair, zero its force (sent
                # with the next write that gets through), and follow again only after that
                self.emit(Level.WARNING, pr.master.name, Code.MASTER_WRITE_FAILED,
                          f"force not sent: {pr.master.io_error}; {pr.name} holds, force zero")
                pr.zero_force()
                if pr.state in (TeleopState.FOLLOWING, TeleopState.CLUTCHED):
                    pr.enter(TeleopState.ALIGNING, "force command failed")
                    self._update_state()   # the only state change here (a fault updates it itself)
            pr.write_failed = not ok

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
