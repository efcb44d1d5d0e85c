"""The device contract shared by every driver (mock, sim, crtk_zenoh, can402).

Modelled on ros2_control hardware components: a lifecycle (configure, activate, deactivate,
shutdown) and a non-blocking read/write pair that the bridge's loop polls once per cycle.

Rules every driver keeps:
- ``read(now)`` never blocks: it returns the latest snapshot the driver holds (possibly the same
  one as last cycle). Freshness is judged by the bridge from ``snapshot.stamp``.
- ``write(now, command)`` never blocks: it hands the command to the device (or queues it).
- Errors never raise into the loop: they show up as ``status`` (``DeviceStatus``) and as the
  snapshot's ``state`` (``OperatingState.FAULT``).
- Units are SI: metres, radians, seconds, newtons. Times are seconds on the bridge clock.
- ``stamp == 0.0`` means "no valid data yet" (the CRTK convention for invalid data).
"""
from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np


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


@dataclass(slots=True)
class SlaveCommand:
    """Joint position setpoint stream (CRTK ``servo_jp``) with velocity feed-forward."""

    position: np.ndarray         # (n,) rad or m
    velocity: np.ndarray         # (n,) rad/s or m/s
    heartbeat: int = 0           # bridge cycle counter; a device stops if it stops changing


@dataclass(slots=True)
class MasterCommand:
    """Wrench for a master (CRTK ``body/servo_cf``): force (N) and torque (N m) in the body frame."""

    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque: np.ndarray = field(default_factory=lambda: np.zeros(3))
    heartbeat: int = 0


class Device(ABC):
    """Lifecycle shared by all devices. Subclasses implement the ``on_*`` hooks."""

    kind: str = "device"

    def __init__(self, name: str):
        self.name = name
        self.lifecycle = Lifecycle.UNCONFIGURED
        self.status = DeviceStatus()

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

    def request_state(self, command: str) -> None:
        """Non-blocking CRTK ``state_command``: 'enable', 'disable', 'home', 'pause', 'resume'."""


class SlaveDevice(Device):
    kind = "slave"
    n_joints: int

    @abstractmethod
    def read(self, now: float) -> SlaveSnapshot: ...

    @abstractmethod
    def write(self, now: float, command: SlaveCommand) -> None: ...


class MasterDevice(Device):
    kind = "master"

    @abstractmethod
    def read(self, now: float) -> MasterSnapshot: ...

    @abstractmethod
    def write(self, now: float, command: MasterCommand) -> None: ...


# Driver registry: drivers are chosen by name in configuration (driver = "mock" | "sim" | ...).
_REGISTRY: dict[tuple[str, str], type] = {}


def register(kind: str, driver: str):
    """Class decorator: make ``cls`` constructible as ``create(kind, driver, ...)``."""

    def deco(cls):
        _REGISTRY[(kind, driver)] = cls
        return cls

    return deco


def create(kind: str, driver: str, **kwargs) -> Device:
    """Build a device by kind ('slave' or 'master') and driver name; a clear error if unknown."""
    try:
        cls = _REGISTRY[(kind, driver)]
    except KeyError:
        known = sorted(d for k, d in _REGISTRY if k == kind)
        raise ValueError(f"unknown {kind} driver {driver!r}; known: {', '.join(known) or 'none'}") from None
    return cls(**kwargs)
