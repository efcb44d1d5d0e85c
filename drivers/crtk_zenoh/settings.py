"""Configuration and key names of the ``crtk_zenoh`` driver: the ``[zenoh]`` session of a workcell,
each device's settings, and the zenoh keys (shared with ``sim_backends.fake_dvrk``).

Keys are the ROS 2 topic names without the leading slash (``PSM1/measured_js``), as
zenoh-bridge-ros2dds maps them, behind an optional ``prefix`` (zenoh-bridge-ros2dds' namespace
option): a real dVRK on ROS 2 behind that bridge is reached with no change on the dVRK side.

Liveliness: the fake dVRK (``teleop-bridge sim-dvrk``) declares one token per device,
``{prefix}teleop-bridge/device/{namespace}``, and the bridge one for itself,
``{prefix}teleop-bridge/bridge/{name}``. A real dVRK behind zenoh-bridge-ros2dds declares other
tokens (its own ROS graph tokens): set ``liveliness = false`` for it; data freshness is then the
only presence check.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

from pydantic import Field, field_validator

from drivers.base import register_settings
from drivers.settings import DriverSettings, Strict

Namespace = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$",
                                 description="the CRTK namespace, e.g. PSM1, MTMR")]
Prefix = Annotated[str, Field(pattern=r"^([A-Za-z0-9_-]+/)*$", description="key prefix, '' or ending in /")]
Endpoint = Annotated[str, Field(pattern=r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")]
JoyKey = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")]

# The periods the bridge may run at with zenoh devices: the same discrete-time VFI bound as the
# simulated devices; a stream slower than the watchdog needs is refused while enabling.
CRTK_PERIOD_RANGE_S = (1e-4, 0.005)
MTM_MAX_FORCE_N = 40.0


class ZenohSection(Strict):
    """The bridge process's one zenoh session (``[zenoh]``). Multicast scouting is off unless
    asked for: give ``connect`` (a router, or the dVRK PC's zenoh-bridge-ros2dds) and/or
    ``listen`` endpoints, e.g. ``tcp/192.168.1.10:7447``. ``config_file``: a zenoh JSON5 file
    (TLS, user/password, access control) applied first; the keys given here override it (``mode``
    only when given: without it the file's mode holds, e.g. a client of the lab router)."""

    mode: Literal["peer", "client"] | None = Field(None, description=(
        "default: the config_file's mode, else peer"))
    connect: Annotated[list[Endpoint], Field(max_length=16)] = []
    listen: Annotated[list[Endpoint], Field(max_length=16)] = []
    config_file: str | None = None
    multicast_scouting: bool = False
    lease_s: Annotated[float, Field(ge=0.5, le=60.0, description="link lease: a hung peer is seen gone after it")] = 2.0
    express: bool = Field(False, description=(
        "servo streams sent express (unbatched): the loop's own thread then writes the socket, about 20-25 us "
        "a put on the test VM against 4-5 us batched, at the same measured latency"))
    clocks_synchronized: bool = Field(False, description=(
        "the devices' clocks are synchronised with this PC's (PTP, chrony): a sample's age is taken from "
        "its ROS stamp; otherwise a sample is as old as its arrival"))


class CrtkSlaveSettings(DriverSettings):
    """``driver = "crtk_zenoh"``: a CRTK arm (a dVRK PSM) over zenoh. Reads ``measured_js``,
    ``setpoint_js``, ``operating_state``; sends ``servo_jp`` (position, and velocity as
    feed-forward), ``state_command``, ``hold``, and with ``jaw = true`` reads ``jaw/measured_js``
    and sends ``jaw/servo_jp``: the paired master's gripper angle (rad) clamped to
    ``jaw_range_rad`` and rate-limited to ``jaw_rate_rad_s``, starting from the measured jaw (no
    jump; no jaw setpoint before a jaw reading), while following. ``placement`` in the workcell is used only by
    ``teleop-bridge sim-dvrk`` (the fake dVRK's initial joints)."""

    period_range_s: ClassVar[tuple[float, float]] = CRTK_PERIOD_RANGE_S
    simulated: ClassVar[bool] = False
    fakeable: ClassVar[bool] = True
    driver: Literal["crtk_zenoh"]
    namespace: Namespace
    prefix: Prefix = ""
    liveliness: bool = True
    jaw: bool = False
    jaw_range_rad: tuple[Annotated[float, Field(ge=-3.2, le=3.2)], Annotated[float, Field(ge=-3.2, le=3.2)]] = \
        Field((-0.698, 1.396), description="rad, [lo, hi]: the jaw setpoint is the gripper clamped to it (default: the "
              "PSM jaw's joint limits)")
    jaw_rate_rad_s: Annotated[float, Field(gt=0.0, le=20.0, description="rad/s: the jaw setpoint moves at most this "
                                           "fast towards the gripper, from the measured jaw")] = 2.0 * math.pi
    velocity_feedforward: bool = True
    home_timeout_s: Annotated[float, Field(gt=0.0, le=120.0)] = 20.0
    latency_probe: bool = Field(False, description="bench only: servo_jp's frame_id carries the stamp of the "
                                "master sample it follows (`src SEC.NSEC`)")

    @field_validator("jaw_range_rad")
    @classmethod
    def _jaw_range_ordered(cls, v):
        if not v[0] < v[1]:
            raise ValueError(f"expected [lo, hi] with lo < hi, found [{v[0]}, {v[1]}]")
        return v


class CrtkMasterSettings(DriverSettings):
    """``driver = "crtk_zenoh"``: a CRTK haptic device over zenoh (a dVRK MTM, a Phantom Omni /
    Touch through sawSensablePhantom, a Force Dimension device). Reads ``measured_cp``,
    ``gripper/measured_js`` (``gripper = true``), ``operating_state``; sends ``body/servo_cf`` or
    ``spatial/servo_cf`` (``wrench``), ``use_gravity_compensation``, ``state_command``. Clutch and
    operator presence come from ``sensor_msgs/Joy`` keys (button ``joy_button``), debounced for
    ``debounce_s``; ``presence = "always"`` for a device without a presence sensor (a Phantom).
    ``operator`` in the workcell is used only by ``teleop-bridge sim-dvrk``."""

    period_range_s: ClassVar[tuple[float, float]] = CRTK_PERIOD_RANGE_S
    simulated: ClassVar[bool] = False
    fakeable: ClassVar[bool] = True
    driver: Literal["crtk_zenoh"]
    namespace: Namespace
    prefix: Prefix = ""
    liveliness: bool = True
    wrench: Literal["body", "spatial"] = "body"
    gripper: bool = True
    gravity_compensation: bool = True
    clutch_key: JoyKey = "console/clutch"
    operator_present_key: JoyKey = "console/operator_present"
    presence: Literal["joy", "always"] = Field("joy", description='"always": a device without a presence sensor')
    joy_button: Annotated[int, Field(ge=0, le=63)] = 0
    debounce_s: Annotated[float, Field(ge=0.0, le=0.5)] = 0.02
    max_force_n: Annotated[float, Field(gt=0.0, le=MTM_MAX_FORCE_N)] = 10.0


@dataclass(frozen=True)
class ArmKeys:
    measured_js: str
    setpoint_js: str
    operating_state: str
    servo_jp: str
    state_command: str
    hold: str
    jaw_measured_js: str
    jaw_servo_jp: str
    liveliness: str


@dataclass(frozen=True)
class MasterKeys:
    measured_cp: str
    gripper_measured_js: str
    operating_state: str
    servo_cf: str
    use_gravity_compensation: str
    state_command: str
    clutch: str
    operator_present: str | None
    liveliness: str


def device_token(prefix: str, namespace: str) -> str:
    return f"{prefix}teleop-bridge/device/{namespace}"


def bridge_token(prefix: str, name: str) -> str:
    return f"{prefix}teleop-bridge/bridge/{name}"


def arm_keys(s: CrtkSlaveSettings) -> ArmKeys:
    b = f"{s.prefix}{s.namespace}/"
    return ArmKeys(b + "measured_js", b + "setpoint_js", b + "operating_state", b + "servo_jp",
                   b + "state_command", b + "hold", b + "jaw/measured_js", b + "jaw/servo_jp",
                   device_token(s.prefix, s.namespace))


def master_keys(s: CrtkMasterSettings) -> MasterKeys:
    b = f"{s.prefix}{s.namespace}/"
    return MasterKeys(b + "measured_cp", b + "gripper/measured_js", b + "operating_state",
                      b + f"{s.wrench}/servo_cf", b + "use_gravity_compensation", b + "state_command",
                      s.prefix + s.clutch_key,
                      None if s.presence == "always" else s.prefix + s.operator_present_key,
                      device_token(s.prefix, s.namespace))


register_settings("slave", "crtk_zenoh", CrtkSlaveSettings)
register_settings("master", "crtk_zenoh", CrtkMasterSettings)
