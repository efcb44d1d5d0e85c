"""Mock devices with fault injection (driver ``"mock"``) and the machinery simulated devices share.

- ``FaultInjector``: faults scheduled on time windows and applied on ``read``:
  ``"stop"`` (no new samples: same snapshot, same stamp and seq), ``"freeze"`` (data and stamp frozen,
  seq still increments: a hung upstream), ``"nan"`` (NaN values, fresh stamps), ``"fault"`` (operating
  state FAULT, latched until an 'enable' after the window) and ``"slow"`` (each read spends
  ``delay_s`` on the clock).
- ``EmulatedSlave`` / ``EmulatedMaster``: CRTK operating-state handling, lifecycle gating, command
  validation and history, and (slaves) the dVRK-style heartbeat watchdog. ``MockSlave`` and
  ``ScriptedMaster`` here and ``sim_backends``' ``SimSlave`` and ``SimMaster`` only add a motion model.
- ``MockSlave``: ideal slave, position = last accepted setpoint. ``ScriptedMaster``: pose from a
  function of time, buttons from scripted events.

State commands (``request_state``) are queued and applied at the next ``read``/``write``, whose ``now``
gives them a time (CRTK state commands are asynchronous too). 'home' enables and homes at once
(homing is instantaneous here); 'enable' also sets ``is_homed`` (absolute encoders).
Reads return data in the INACTIVE and ACTIVE lifecycle states (an invalid snapshot, stamp 0, otherwise);
writes are taken only when ACTIVE. Units: SI (m, rad, s, N); times on the bridge clock.
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Annotated, Any, Callable, ClassVar, Iterable, Literal, Mapping, NamedTuple, Protocol, Sequence

import numpy as np
from pydantic import Field

from drivers.base import (
    DeviceStatus,
    Lifecycle,
    MasterCommand,
    MasterDevice,
    MasterSnapshot,
    OperatingState,
    SlaveCommand,
    SlaveDevice,
    SlaveSnapshot,
    all_finite,
    register,
)
from drivers.settings import DriverSettings

__all__ = [
    "FAULT_KINDS",
    "BUTTON_FIELDS",
    "ScheduledFault",
    "FaultInjector",
    "ButtonState",
    "ButtonScript",
    "EmulatedSlave",
    "EmulatedMaster",
    "MockSlave",
    "ScriptedMaster",
]

FAULT_KINDS = ("stop", "freeze", "nan", "fault", "slow")
DEFAULT_SLOW_DELAY_S = 0.005          # s, cost of one read under the "slow" fault
BUTTON_FIELDS = ("clutch", "operator_present", "gripper")
DEFAULT_HISTORY_LEN = 10_000          # commands kept for tests (10 s at 1 kHz)
IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)

_READABLE = (Lifecycle.INACTIVE, Lifecycle.ACTIVE)


class ConsumingClock(Protocol):
    """The part of ``bridge.clock.Clock`` a device uses: spend ``dt`` seconds."""

    def consume(self, dt: float) -> None: ...


@dataclass(frozen=True, slots=True)
class ScheduledFault:
    """One injected fault, active on ``[start, end)`` (s); ``end`` is inf for 'forever'."""

    kind: str
    start: float
    end: float
    params: Mapping[str, Any]

    def active(self, now: float) -> bool:
        return self.start <= now < self.end

    def overlaps(self, t0: float, t1: float) -> bool:
        """True if the window intersects ``(t0, t1]``."""
        return self.start <= t1 and self.end > t0


def _copy_snapshot(snap):
    """Copy of a snapshot dataclass with its arrays copied (callers may not alias our state)."""
    if type(snap) is SlaveSnapshot:  # the per-cycle path: direct, no reflection
        return SlaveSnapshot(snap.stamp, snap.position.copy(), snap.velocity.copy(), snap.state,
                             snap.is_homed, snap.seq)
    if type(snap) is MasterSnapshot:
        return MasterSnapshot(snap.stamp, snap.position.copy(), snap.orientation.copy(), snap.clutch,
                              snap.operator_present, snap.gripper, snap.state, snap.seq)
    arrays = {f.name: getattr(snap, f.name).copy() for f in fields(snap)
              if isinstance(getattr(snap, f.name), np.ndarray)}
    return replace(snap, **arrays)


class FaultInjector:
    """Mixin: time-windowed fault injection on a device's read path.

    The host class provides ``_fresh_snapshot(now)`` (a new sample, stamp ``now``),
    ``_invalid_snapshot()`` (stamp 0) and ``_NAN_FIELDS`` (snapshot fields the "nan" fault poisons),
    and calls ``_deliver(now)`` from ``read``. The "fault" kind is acted on by the host's state
    machine (see ``_EmulatedStateMachine``).
    """

    _NAN_FIELDS: tuple[str, ...] = ()

    def __init__(self, clock: ConsumingClock | None = None) -> None:
        self.clock = clock
        self._faults: list[ScheduledFault] = []
        self._seq = 0
        self._last_snapshot = None
        self._frozen: tuple[ScheduledFault, Any] | None = None

    def inject(self, fault: str, at: float, duration: float | None = None, **params: Any) -> ScheduledFault:
        """Schedule ``fault`` on ``[at, at + duration)`` (s; ``duration=None``: forever).

        ``"slow"`` takes ``delay_s`` (s, default 0.005) and needs the device to have a clock.
        """
        if fault not in FAULT_KINDS:
            raise ValueError(f"unknown fault {fault!r}; known: {', '.join(FAULT_KINDS)}")
        if duration is not None and not duration >= 0.0:
            raise ValueError(f"fault duration must be >= 0 s or None, got {duration!r}")
        if fault == "slow":
            params.setdefault("delay_s", DEFAULT_SLOW_DELAY_S)
            if self.clock is None:
                raise ValueError("the 'slow' fault needs a clock (construct the device with clock=...)")
            if not float(params["delay_s"]) >= 0.0:
                raise ValueError(f"delay_s must be >= 0 s, got {params['delay_s']!r}")
        end = math.inf if duration is None else float(at) + float(duration)
        scheduled = ScheduledFault(fault, float(at), end, dict(params))
        self._faults.append(scheduled)
        return scheduled

    def clear(self) -> None:
        """Remove every scheduled fault (a latched FAULT state still needs an 'enable')."""
        self._faults.clear()
        self._frozen = None

    @property
    def faults(self) -> tuple[ScheduledFault, ...]:
        return tuple(self._faults)

    def fault_active(self, kind: str, now: float) -> ScheduledFault | None:
        """The first scheduled fault of ``kind`` active at ``now``, or None."""
        for f in self._faults:
            if f.kind == kind and f.active(now):
                return f
        return None

    def _deliver(self, now: float):
        """One read: apply slow / stop / freeze / nan to a fresh sample and number it.

        The sample the host builds owns its arrays (``_fresh_snapshot`` copies the model's state)
        and is delivered as it is, without a second copy: the device keeps a reference to it only
        to re-deliver it (copied) under a later 'stop'. Callers do not write into snapshots (the
        bridge never does); one that did would change what such a 'stop' re-delivers."""
        if not self._faults:  # nothing injected: the fast path
            snap = self._fresh_snapshot(now)
            self._seq += 1
            snap.seq = self._seq
            self._last_snapshot = snap
            return snap
        slow = self.fault_active("slow", now)
        if slow is not None and self.clock is not None:
            self.clock.consume(float(slow.params["delay_s"]))
        if self.fault_active("stop", now) is not None:
            last = self._last_snapshot
            return self._invalid_snapshot() if last is None else _copy_snapshot(last)
        snap = self._fresh_snapshot(now)
        freeze = self.fault_active("freeze", now)
        if freeze is None:
            self._frozen = None
        else:
            if self._frozen is None or self._frozen[0] is not freeze:
                self._frozen = (freeze, snap)
            snap = _copy_snapshot(self._frozen[1])
        if self.fault_active("nan", now) is not None:
            snap = replace(snap, **{f: np.full_like(getattr(snap, f), np.nan, dtype=float)
                                    for f in self._NAN_FIELDS})
        self._seq += 1
        snap.seq = self._seq
        self._last_snapshot = snap
        return _copy_snapshot(snap)

    # Hooks of the host class.
    def _fresh_snapshot(self, now: float):  # pragma: no cover - abstract
        raise NotImplementedError

    def _invalid_snapshot(self):  # pragma: no cover - abstract
        raise NotImplementedError


class _EmulatedStateMachine(FaultInjector):
    """CRTK operating state shared by emulated slaves and masters (on top of fault injection).

    DISABLED --enable/home--> ENABLED --pause--> PAUSED --resume--> ENABLED; any --disable--> DISABLED;
    an injected "fault" (or a slave's watchdog) --> FAULT, left only by an 'enable' (or 'home') once
    no injected fault is active. Hosts override ``_on_enable(now)`` and ``_on_hold(now)``.
    """

    name: str
    status: DeviceStatus

    def _init_state(self) -> None:
        self.state = OperatingState.DISABLED
        self.is_homed = False
        self._requests: list[str] = []
        self._t_serviced: float | None = None

    def on_request_state(self, command: str) -> None:
        """Queue a CRTK state command; applied at the next read/write (non-blocking)."""
        self._requests.append(str(command))

    def _service(self, now: float) -> None:
        """Latch injected faults, apply queued state commands, run the watchdog."""
        prev = self._t_serviced
        for f in self._faults:
            if f.kind == "fault" and (f.active(now) if prev is None else f.overlaps(prev, now)):
                if self.state is not OperatingState.FAULT:
                    self._enter_fault(now, f"injected fault at t={f.start:.6f} s")
                break
        if self._requests:
            requests, self._requests = self._requests, []
            for command in requests:
                self._handle_request(now, command)
        self._check_watchdog(now)
        self._t_serviced = now if prev is None else max(prev, now)

    def _handle_request(self, now: float, command: str) -> None:
        S = OperatingState
        if command in ("enable", "home"):
            if self.fault_active("fault", now) is not None:
                self.status = DeviceStatus(False, f"{self.name}: {command} refused at t={now:.6f} s: fault active")
                return
            if self.state is not S.ENABLED:
                self._on_enable(now)
                self.state = S.ENABLED
            self.is_homed = True
            self.status = DeviceStatus()
        elif command == "disable":
            if self.state is not S.DISABLED:
                self._on_hold(now)
                self.state = S.DISABLED
        elif command == "pause":
            if self.state is S.ENABLED:
                self._on_hold(now)
                self.state = S.PAUSED
        elif command == "resume":
            if self.state is S.PAUSED:
                self._on_enable(now)
                self.state = S.ENABLED
        elif command == "unhome":
            self.is_homed = False
        else:
            self.status = DeviceStatus(self.status.ok, f"{self.name}: unknown state command {command!r} ignored")

    def _enter_fault(self, now: float, reason: str) -> None:
        self._on_hold(now)
        self.state = OperatingState.FAULT
        self.status = DeviceStatus(False, f"{self.name}: FAULT: {reason}")

    def _check_watchdog(self, now: float) -> None:
        pass

    def _on_enable(self, now: float) -> None:
        pass

    def _on_hold(self, now: float) -> None:
        pass



class EmulatedSlave(_EmulatedStateMachine, SlaveDevice):
    """Base of emulated slaves: states, heartbeat watchdog, command checks and history.

    Subclasses implement the motion model: ``_measured()`` -> (position, velocity) to report (new
    arrays: the snapshot owns them), ``_command(now, position, velocity)`` for an accepted setpoint
    (the device's own copy, also kept in ``commands``: the model may keep it but never writes into
    it), ``_hold(now)`` to hold position,
    and optionally ``_advance(now)`` (integrate to ``now``) and ``_begin_cycle()`` (once per read).

    Watchdog (like the dVRK FPGA's): while ENABLED, if the ``heartbeat`` of accepted commands has not
    changed for more than ``watchdog_s`` (s), the slave holds position and goes to FAULT. Commands with
    a wrong shape or non-finite values are rejected (recorded, never applied, and they do not feed
    the watchdog: a bridge sending only garbage ends in FAULT).
    """

    _NAN_FIELDS = ("position", "velocity")

    def __init__(self, name: str, n_joints: int, clock: ConsumingClock | None = None,
                 watchdog_s: float = 0.03, history_len: int = DEFAULT_HISTORY_LEN) -> None:
        SlaveDevice.__init__(self, name)
        FaultInjector.__init__(self, clock)
        if int(n_joints) < 1:
            raise ValueError(f"n_joints must be >= 1, got {n_joints!r}")
        if not watchdog_s > 0.0:
            raise ValueError(f"watchdog_s must be > 0 s, got {watchdog_s!r}")
        self.n_joints = int(n_joints)
        self.watchdog_s = float(watchdog_s)
        self.commands: deque[tuple[float, SlaveCommand]] = deque(maxlen=history_len)
        self.last_command: SlaveCommand | None = None
        self.n_rejected = 0
        self._last_heartbeat: int | None = None
        self._heartbeat_time = 0.0
        self._init_state()

    def on_read(self, now: float) -> SlaveSnapshot:
        """Latest joint state (stamp ``now``); never blocks, never raises."""
        if self.lifecycle not in _READABLE:
            return self._invalid_snapshot()
        self._advance(now)
        self._begin_cycle()
        self._service(now)
        return self._deliver(now)

    def on_write(self, now: float, command: SlaveCommand) -> None:
        """Take a ``servo_jp`` setpoint (applied only while ENABLED and if valid)."""
        if self.lifecycle is not Lifecycle.ACTIVE:
            return
        self._advance(now)
        self._service(now)
        try:  # the one copy of the command's arrays (the caller's stay the caller's)
            cmd = SlaveCommand(np.array(command.position, dtype=float), np.array(command.velocity, dtype=float),
                               int(command.heartbeat))
        except Exception as exc:  # garbage from the caller becomes a status, never an exception
            self._reject(now, f"unreadable command ({exc})")
            return
        self.commands.append((now, cmd))
        self.last_command = cmd
        shape = (self.n_joints,)
        if cmd.position.shape != shape or cmd.velocity.shape != shape:
            self._reject(now, f"shape {cmd.position.shape}/{cmd.velocity.shape}, expected {shape}")
            return
        if not all_finite(cmd.position, cmd.velocity):
            self._reject(now, "non-finite values")
            return
        if cmd.heartbeat != self._last_heartbeat:
            self._last_heartbeat = cmd.heartbeat
            self._heartbeat_time = now
        if self.state is OperatingState.ENABLED:
            self._command(now, cmd.position, cmd.velocity)   # the one copy, taken above

    def _reject(self, now: float, why: str) -> None:
        self.n_rejected += 1
        self.status = DeviceStatus(self.status.ok, f"{self.name}: command rejected at t={now:.6f} s: {why}; holding")

    def _check_watchdog(self, now: float) -> None:
        if self.state is OperatingState.ENABLED and now - self._heartbeat_time > self.watchdog_s:
            silent_ms = 1e3 * (now - self._heartbeat_time)
            self._enter_fault(now, f"watchdog: heartbeat unchanged for {silent_ms:.1f} ms "
                                   f"(limit {1e3 * self.watchdog_s:.1f} ms)")

    def _on_enable(self, now: float) -> None:
        self._hold(now)
        self._heartbeat_time = now

    def _on_hold(self, now: float) -> None:
        self._hold(now)

    def _fresh_snapshot(self, now: float) -> SlaveSnapshot:
        position, velocity = self._measured()
        return SlaveSnapshot(now, position, velocity, self.state, self.is_homed)

    def _invalid_snapshot(self) -> SlaveSnapshot:
        nan = np.full(self.n_joints, np.nan)
        return SlaveSnapshot(0.0, nan, nan.copy(), OperatingState.DISABLED, False, self._seq)

    # Motion-model hooks.
    def _advance(self, now: float) -> None:
        pass

    def _begin_cycle(self) -> None:
        pass

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _command(self, now: float, position: np.ndarray, velocity: np.ndarray) -> None:  # pragma: no cover
        raise NotImplementedError

    def _hold(self, now: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError



# --------------------------------------------------------------------------- configuration
# Heartbeat of the emulated slaves (the dVRK FPGA's 30 ms servo watchdog) and the periods the
# emulated devices serve: at most a sixth of the heartbeat, so that a few late cycles do not trip
# it, and at most 5 ms for the controller's discrete-time VFI: at 10 ms the infant workcell's entry
# sphere was crossed by 0.08 mm (eta_d 1/s) to 4.7 mm (50/s); at 5 ms by 0.015 mm at most
# (measured, tests/test_workcell.py).
EMULATED_HEARTBEAT_S = 0.03
EMULATED_PERIOD_RANGE_S = (1e-4, 0.005)
EMULATED_MAX_FORCE_N = 40.0   # N, the largest force an emulated master takes


class MockSlaveSettings(DriverSettings):
    """``driver = "mock"``: an ideal slave (position = the last setpoint). Simulated: the robot's
    ``placement`` gives its initial joints."""

    period_range_s: ClassVar[tuple[float, float]] = EMULATED_PERIOD_RANGE_S
    simulated: ClassVar[bool] = True
    driver: Literal["mock"]
    watchdog_s: Annotated[float, Field(gt=0.0, le=0.1)] = EMULATED_HEARTBEAT_S


class MockMasterSettings(DriverSettings):
    """``driver = "mock"``: a master whose pose is the scripted hand's, exactly (no spring)."""

    period_range_s: ClassVar[tuple[float, float]] = EMULATED_PERIOD_RANGE_S
    simulated: ClassVar[bool] = True
    driver: Literal["mock"]
    max_force_n: Annotated[float, Field(gt=0.0, le=EMULATED_MAX_FORCE_N)] = EMULATED_MAX_FORCE_N

@register("slave", "mock", settings=MockSlaveSettings)
class MockSlave(EmulatedSlave):
    """Ideal slave: position = last accepted setpoint (applied at once), velocity = its feed-forward.

    ``q0`` (n,) rad or m, default zeros; ``watchdog_s`` s. See ``EmulatedSlave`` for states and checks.
    """

    def __init__(self, name: str, n_joints: int, q0: Sequence[float] | None = None,
                 clock: ConsumingClock | None = None, watchdog_s: float = 0.03,
                 history_len: int = DEFAULT_HISTORY_LEN) -> None:
        super().__init__(name, n_joints, clock, watchdog_s, history_len)
        q = np.zeros(self.n_joints) if q0 is None else np.array(q0, dtype=float).reshape(-1)
        if q.shape != (self.n_joints,) or not all_finite(q):
            raise ValueError(f"q0 must be {self.n_joints} finite values, got {q0!r}")
        self._q = q
        self._qd = np.zeros(self.n_joints)

    @property
    def position(self) -> np.ndarray:
        """Current joint position (n,) rad or m."""
        return self._q.copy()

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        return self._q.copy(), self._qd.copy()

    def _command(self, now: float, position: np.ndarray, velocity: np.ndarray) -> None:
        self._q = position
        self._qd = velocity

    def _hold(self, now: float) -> None:
        self._qd = np.zeros(self.n_joints)


class ButtonState(NamedTuple):
    clutch: bool = False
    operator_present: bool = False
    gripper: float = 0.0          # rad


class ButtonScript:
    """Master buttons over time from ``(t, field, value)`` events (t in s).

    ``state(t)`` is pure: every event with ``t_event <= t`` is applied, in time order (ties in the
    given order). Fields: 'clutch', 'operator_present' (bool), 'gripper' (rad); all start False / 0.
    """

    def __init__(self, events: Iterable[tuple[float, str, Any]] = ()) -> None:
        self.events = tuple((float(t), str(f), v) for t, f, v in events)
        self._times: dict[str, list[float]] = {f: [] for f in BUTTON_FIELDS}
        self._values: dict[str, list[Any]] = {f: [] for f in BUTTON_FIELDS}
        for t, f, v in sorted(self.events, key=lambda e: e[0]):  # stable: ties keep their order
            if f not in BUTTON_FIELDS:
                raise ValueError(f"unknown button field {f!r} in event at t={t}; known: {', '.join(BUTTON_FIELDS)}")
            if not math.isfinite(t):
                raise ValueError(f"event time must be finite, got {t!r}")
            self._times[f].append(t)
            self._values[f].append(float(v) if f == "gripper" else bool(v))
        self._change_times = sorted({t for times in self._times.values() for t in times})
        self._cached = (math.inf, -math.inf, ButtonState())   # [t_lo, t_hi) on which it holds

    def state(self, t: float) -> ButtonState:
        """The buttons at ``t`` s (the same immutable value while no event falls in between)."""
        lo, hi, cached = self._cached
        if lo <= t < hi:
            return cached
        i = bisect.bisect_right(self._change_times, t)
        times = self._change_times
        value = self._state(t)
        self._cached = (times[i - 1] if i else -math.inf, times[i] if i < len(times) else math.inf, value)
        return value

    def _state(self, t: float) -> ButtonState:
        values = ButtonState()._asdict()
        for f in BUTTON_FIELDS:
            i = bisect.bisect_right(self._times[f], t)
            if i:
                values[f] = self._values[f][i - 1]
        return ButtonState(**values)


class EmulatedMaster(_EmulatedStateMachine, MasterDevice):
    """Base of emulated masters: states, command checks and history, buttons.

    Subclasses implement ``_pose(now)`` -> (position (3,) m, quaternion (4,) w,x,y,z) and
    ``_buttons(now)`` -> ``ButtonState``. The commanded wrench acts only while ENABLED
    (``applied_force``); it is reset to zero on disable, pause and FAULT. A non-finite command is
    recorded as rejected and treated as zero wrench. Masters have no heartbeat watchdog.
    """

    _NAN_FIELDS = ("position", "orientation")

    def __init__(self, name: str, clock: ConsumingClock | None = None,
                 history_len: int = DEFAULT_HISTORY_LEN) -> None:
        MasterDevice.__init__(self, name)
        FaultInjector.__init__(self, clock)
        self.commands: deque[tuple[float, MasterCommand]] = deque(maxlen=history_len)
        self.last_command: MasterCommand | None = None
        self.n_rejected = 0
        self._force = np.zeros(3)
        self._torque = np.zeros(3)
        self._init_state()

    @property
    def applied_force(self) -> np.ndarray:
        """Force (3,) N the device currently applies: the last accepted command while ENABLED, else 0."""
        return self._force.copy() if self.state is OperatingState.ENABLED else np.zeros(3)

    @property
    def applied_torque(self) -> np.ndarray:
        """Torque (3,) N m, same rules as ``applied_force``."""
        return self._torque.copy() if self.state is OperatingState.ENABLED else np.zeros(3)

    def on_read(self, now: float) -> MasterSnapshot:
        """Latest pose and buttons (stamp ``now``); never blocks, never raises."""
        if self.lifecycle not in _READABLE:
            return self._invalid_snapshot()
        self._service(now)
        return self._deliver(now)

    def on_write(self, now: float, command: MasterCommand) -> None:
        """Take a wrench command (force N, torque N m); applied while ENABLED."""
        if self.lifecycle is not Lifecycle.ACTIVE:
            return
        self._service(now)
        try:  # the one copy of the command's arrays (never written in place here)
            cmd = MasterCommand(np.array(command.force, dtype=float), np.array(command.torque, dtype=float),
                                int(command.heartbeat))
        except Exception as exc:
            self._reject(now, f"unreadable command ({exc})")
            return
        self.commands.append((now, cmd))
        self.last_command = cmd
        if cmd.force.shape != (3,) or cmd.torque.shape != (3,) or not all_finite(cmd.force, cmd.torque):
            self._reject(now, "non-finite or mis-shaped wrench")
            return
        if self.state is OperatingState.ENABLED:   # cmd's arrays are this device's own copy
            self._force, self._torque = cmd.force, cmd.torque

    def _reject(self, now: float, why: str) -> None:
        self.n_rejected += 1
        self._force, self._torque = np.zeros(3), np.zeros(3)
        self.status = DeviceStatus(self.status.ok, f"{self.name}: command rejected at t={now:.6f} s: {why}; zero wrench")

    def _on_hold(self, now: float) -> None:
        self._force, self._torque = np.zeros(3), np.zeros(3)

    def _fresh_snapshot(self, now: float) -> MasterSnapshot:
        position, orientation = self._pose(now)
        b = self._buttons(now)
        p, q = np.array(position, dtype=float), np.array(orientation, dtype=float)   # the snapshot's own
        return MasterSnapshot(now, p if p.shape == (3,) else p.reshape(3), q if q.shape == (4,) else q.reshape(4),
                              b.clutch, b.operator_present, b.gripper, self.state)

    def _invalid_snapshot(self) -> MasterSnapshot:
        return MasterSnapshot(0.0, np.full(3, np.nan), np.full(4, np.nan), seq=self._seq)

    def _pose(self, now: float) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _buttons(self, now: float) -> ButtonState:  # pragma: no cover - abstract
        raise NotImplementedError


def _fixed_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros(3), np.array(IDENTITY_QUATERNION)


@register("master", "mock", settings=MockMasterSettings)
class ScriptedMaster(EmulatedMaster):
    """Master whose pose follows ``trajectory(t) -> (position (3,) m, quaternion (4,) w,x,y,z)``.

    Default trajectory: origin, identity orientation. ``events``: ``(t, field, value)`` with field in
    'clutch', 'operator_present', 'gripper', applied when ``now >= t`` (see ``ButtonScript``).
    """

    def __init__(self, name: str,
                 trajectory: Callable[[float], tuple[Sequence[float], Sequence[float]]] | None = None,
                 events: Iterable[tuple[float, str, Any]] = (), clock: ConsumingClock | None = None,
                 history_len: int = DEFAULT_HISTORY_LEN) -> None:
        super().__init__(name, clock, history_len)
        self.trajectory = _fixed_pose if trajectory is None else trajectory
        self.buttons = ButtonScript(events)

    def _pose(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        return self.trajectory(now)

    def _buttons(self, now: float) -> ButtonState:
        return self.buttons.state(now)
