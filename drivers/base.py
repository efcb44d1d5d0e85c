"""The device contract shared by every driver (mock, sim, crtk_zenoh, can402).

Modelled on ros2_control hardware components: a lifecycle (configure, activate, deactivate,
shutdown) and a non-blocking read/write pair that the bridge's loop polls once per cycle.

Rules every driver keeps:
- A driver implements ``on_read``, ``on_write`` and ``on_request_state`` (and the lifecycle
  hooks); the public ``read``/``write``/``request_state`` of the base class call them and turn any
  exception into ``None`` / ``False`` / a failed status with ``io_error`` saying what was raised.
- ``read(now)`` never blocks: it returns the latest snapshot the driver holds (possibly the same
  one as last cycle). Freshness is judged by the bridge from ``snapshot.stamp``.
- ``write(now, command)`` never blocks: it hands the command to the device (or queues it).
- Errors never raise into the loop: they show up as ``status`` (``DeviceStatus``), as the
  snapshot's ``state`` (``OperatingState.FAULT``), or as a failed read or write.
- Units are SI: metres, radians, seconds, newtons. Times are seconds on the bridge clock.
- ``stamp == 0.0`` means "no valid data yet" (the CRTK convention for invalid data).
"""
from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np


def all_finite(*arrays: np.ndarray) -> bool:
    """All entries of every array finite (a NaN or inf anywhere makes the sum non-finite): the
    check every snapshot and command value passes before it is used. A 1-D array is summed in
    plain floats (a joint or 3-vector: cheaper than numpy's reduction, the same verdict but for
    sums beyond 1.8e308, which overflow in either order)."""
    for a in arrays:
        s = sum(a.tolist()) if type(a) is np.ndarray and a.ndim == 1 else np.asarray(a).sum()
        if not math.isfinite(float(s)):
            return False
    return True


class Lifecycle(enum.Enum):
    """ros2_control-style lifecycle of a driver."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"
    ERROR = "error"


class OperatingState(enum.Enum):
    """CRTK operating state of the device itself."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


@dataclass(slots=True)
class DeviceStatus:
    """Health of a driver: ``ok`` False means the bridge must treat the device as failed."""

    ok: bool = True
    message: str = ""


@dataclass(slots=True)
class SlaveSnapshot:
    """Latest joint state of a slave robot (CRTK ``measured_js`` + ``operating_state``)."""

    stamp: float                 # s, bridge clock, time of measurement; 0 = invalid
    position: np.ndarray         # (n,) rad or m
    velocity: np.ndarray         # (n,) rad/s or m/s
    state: OperatingState = OperatingState.DISABLED
    is_homed: bool = False
    seq: int = 0                 # increments with each new sample from the device


@dataclass(slots=True)
class MasterSnapshot:
    """Latest state of a master (haptic) device (CRTK ``measured_cp`` + buttons)."""

    stamp: float                 # s, bridge clock; 0 = invalid
    position: np.ndarray         # (3,) m, master base frame
    orientation: np.ndarray      # (4,) unit quaternion (w, x, y, z), master base frame
    clutch: bool = False         # clutch pedal pressed
    operator_present: bool = False
    gripper: float = 0.0         # rad
    state: OperatingState = OperatingState.DISABLED
    seq: int = 0
    source_stamp: float = 0.0    # s, the device's own stamp of the sample (0: none; for latency probes)


@dataclass(slots=True)
class SlaveCommand:
    """Joint position setpoint stream (CRTK ``servo_jp``) with velocity feed-forward."""

    position: np.ndarray         # (n,) rad or m
    velocity: np.ndarray         # (n,) rad/s or m/s
    heartbeat: int = 0           # bridge cycle counter; a device stops if it stops changing
    source_stamp: float = 0.0    # the paired master sample's source_stamp while following (else 0)
    jaw: float = math.nan        # rad: the tool jaw, from the paired master's gripper while following
                                 # (NaN: no jaw command; a driver without a jaw ignores it)


@dataclass(slots=True)
class MasterCommand:
    """Wrench for a master (CRTK ``body/servo_cf``): force (N) and torque (N m) in the body frame."""

    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque: np.ndarray = field(default_factory=lambda: np.zeros(3))
    heartbeat: int = 0


class Device(ABC):
    """Lifecycle and checked I/O shared by all devices (python-can's split: the public methods
    here do the checking, a driver implements only the ``on_*`` hooks)."""

    kind: str = "device"

    def __init__(self, name: str):
        self.name = name
        self.lifecycle = Lifecycle.UNCONFIGURED
        self.status = DeviceStatus()
        self.io_error = ""          # what the last failed read, write or state request raised

    # Lifecycle transitions: each returns a DeviceStatus and never raises.
    def configure(self) -> DeviceStatus:
        return self._transition(self.on_configure, Lifecycle.INACTIVE)

    def activate(self) -> DeviceStatus:
        return self._transition(self.on_activate, Lifecycle.ACTIVE)

    def deactivate(self) -> DeviceStatus:
        return self._transition(self.on_deactivate, Lifecycle.INACTIVE)

    def shutdown(self) -> DeviceStatus:
        return self._transition(self.on_shutdown, Lifecycle.FINALIZED)

    def _transition(self, hook, target: Lifecycle) -> DeviceStatus:
        try:
            hook()
        except Exception as exc:  # a driver error becomes a status, never an exception
            self.lifecycle = Lifecycle.ERROR
            self.status = DeviceStatus(False, f"{self.name}: {hook.__name__} failed: {exc}")
            return self.status
        self.lifecycle = target
        return self.status

    def on_configure(self) -> None:
        pass

    def on_activate(self) -> None:
        pass

    def on_deactivate(self) -> None:
        pass

    def on_shutdown(self) -> None:
        pass

    # Checked I/O: never raises into the loop.
    def read(self, now: float):
        """The latest snapshot (never blocks). ``None`` if the driver raised (``io_error`` says what)."""
        try:
            return self.on_read(now)
        except Exception as exc:
            self.io_error = f"read raised {type(exc).__name__}: {exc}"
            return None

    def write(self, now: float, command) -> bool:
        """Hand ``command`` to the device (never blocks). False if the driver raised (``io_error``)."""
        try:
            self.on_write(now, command)
            return True
        except Exception as exc:
            self.io_error = f"write raised {type(exc).__name__}: {exc}"
            return False

    def request_state(self, command: str) -> DeviceStatus:
        """Non-blocking CRTK ``state_command``: 'enable', 'disable', 'home', 'pause', 'resume'.
        A driver that raises gives a failed status (and ``io_error``)."""
        try:
            self.on_request_state(command)
        except Exception as exc:
            self.io_error = f"{command} request raised {type(exc).__name__}: {exc}"
            return DeviceStatus(False, self.io_error)
        return DeviceStatus()

    @abstractmethod
    def on_read(self, now: float): ...

    @abstractmethod
    def on_write(self, now: float, command) -> None: ...

    def on_request_state(self, command: str) -> None:
        """Driver hook for ``request_state`` (default: nothing to do)."""

    def not_ready(self, now: float, timeout_s: float) -> str | None:
        """While enabling: why the device cannot serve a watchdog of ``timeout_s`` yet (a stream
        arriving too slowly, say), or None. The bridge waits, and names it if enabling times out."""
        return None

    def take_notices(self) -> list[str]:
        """Messages for the operator since the last call (rejected samples and the like), which
        the bridge turns into events; drivers that have none keep the default (called every
        cycle: nothing is allocated when there is nothing to say)."""
        return ()


class SlaveDevice(Device):
    """A slave robot: ``read`` gives a ``SlaveSnapshot``, ``write`` takes a ``SlaveCommand``."""

    kind = "slave"
    n_joints: int

    def read(self, now: float) -> SlaveSnapshot | None:
        return super().read(now)

    def write(self, now: float, command: SlaveCommand) -> bool:
        return super().write(now, command)


class MasterDevice(Device):
    """A master (haptic) device: ``read`` gives a ``MasterSnapshot``, ``write`` takes a ``MasterCommand``."""

    kind = "master"

    def read(self, now: float) -> MasterSnapshot | None:
        return super().read(now)

    def write(self, now: float, command: MasterCommand) -> bool:
        return super().write(now, command)


# Driver registry: drivers are chosen by name in configuration (driver = "mock" | "sim" | ...),
# each with the schema of its settings (``drivers.settings.DriverSettings``).
_REGISTRY: dict[tuple[str, str], type] = {}
_SETTINGS: dict[tuple[str, str], type] = {}


def register(kind: str, driver: str, settings: type | None = None):
    """Class decorator: make ``cls`` constructible as ``create(kind, driver, ...)``; ``settings``
    is the pydantic model of its configuration table (``drivers.settings.DriverSettings``)."""

    def deco(cls):
        _REGISTRY[(kind, driver)] = cls
        if settings is not None:
            _SETTINGS[(kind, driver)] = settings
        return cls

    return deco


def register_settings(kind: str, driver: str, settings: type) -> None:
    """Register the settings schema of a driver whose class is imported only when it is used
    (a driver with heavy imports: the workcell file is validated without them)."""
    _SETTINGS[(kind, driver)] = settings


def driver_names(kind: str) -> list[str]:
    """The registered drivers of ``kind`` ('slave' or 'master') that have a settings schema."""
    return sorted(d for k, d in _SETTINGS if k == kind)


def settings_model(kind: str, driver: str) -> type:
    """The settings model of a registered driver (KeyError if there is none)."""
    return _SETTINGS[(kind, driver)]


def create(kind: str, driver: str, **kwargs) -> Device:
    """Build a device by kind ('slave' or 'master') and driver name; a clear error if unknown."""
    try:
        cls = _REGISTRY[(kind, driver)]
    except KeyError:
        known = sorted(d for k, d in _REGISTRY if k == kind)
        raise ValueError(f"unknown {kind} driver {driver!r}; known: {', '.join(known) or 'none'}") from None
    return cls(**kwargs)
