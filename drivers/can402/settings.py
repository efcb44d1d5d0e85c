"""Configuration of the ``can402`` driver: the workcell's CAN buses (``[can]``, declared once), each
robot's axes (``[robots.device] driver = "can402"`` with one ``[[robots.device.axes]]`` table per
joint), and the bus-load arithmetic that ``check-config`` applies to every bus.

Bus load (``bus_load``): every cycle each axis gets one RPDO (controlword 0x6040 + target 0x607A,
6 bytes) and answers the SYNC (0 bytes) with TPDO1 (statusword 0x6041 + position actual 0x6064, 6
bytes) and, with ``velocity_pdo``, TPDO2 (velocity actual 0x606C, 4 bytes); every drive sends a
1-byte heartbeat each ``heartbeat_timeout_s / HEARTBEAT_PRODUCER_DIVISOR``, and the bridge one on
each bus each ``bridge_heartbeat_timeout_s / BRIDGE_HEARTBEAT_DIVISOR``. A standard (11-bit)
data frame of N bytes is 47 + 8 N bits before stuffing, and worst-case bit stuffing adds
floor((34 + 8 N - 1) / 4) (the 34 + 8 N bits from start of frame to the CRC may be stuffed, one bit
per 4 after the first): 115 bits for 6 bytes, 95 for 4, 65 for 1, 55 for a SYNC. A bus whose load
exceeds ``BUS_LOAD_LIMIT`` is an error naming the bus, its load and what to change.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

from pydantic import Field

from drivers.base import register_settings
from drivers.settings import DriverSettings, Strict

BUS_LOAD_LIMIT = 0.80               # of the bitrate; above it a burst of EMCY/SDO frames delays PDOs
HEARTBEAT_PRODUCER_DIVISOR = 3      # the drive's heartbeat period: the consumer timeout / 3 (whole ms)
# The bridge's heartbeat period: the drives' consumer time / 4 (whole ms). A quarter, not a third:
# the bridge's producer is a loop on a general-purpose OS (jitter, pauses), not drive firmware.
BRIDGE_HEARTBEAT_DIVISOR = 4
# the shortest watch: 20 ms, and at least this many loop periods (a late cycle or two must not trip it)
BRIDGE_WATCH_MIN_S, BRIDGE_WATCH_MIN_PERIODS = 0.02, 10
CAN402_PERIOD_RANGE_S = (2.5e-4, 0.005)   # the bridge periods the driver serves (the VFI bound of the sims)
BITRATES = (125_000, 250_000, 500_000, 800_000, 1_000_000)
RPDO_BYTES = 6                      # controlword (2) + target position (4)
# the simulated transports (sim-can takes a frame when it is written): no wire time before a SYNC
SIMULATED_INTERFACES = ("virtual", "loopback", "remote")
TPDO1_BYTES = 6                     # statusword (2) + position actual (4)
TPDO2_BYTES = 4                     # velocity actual (4)
HEARTBEAT_BYTES = 1

BusName = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_.-]{0,31}$",
                               description="a letter, then letters, digits, _ . - (at most 32)")]


REMOTE_HOST = "127.0.0.1"           # interfaces "remote" and "loopback": this machine only
_REMOTE_URL = re.compile(r"ws://127\.0\.0\.1:([0-9]{1,5})/?")
_LOOPBACK_URL = re.compile(r"tcp://127\.0\.0\.1:([0-9]{1,5})")


def _port(url: re.Pattern, channel: str, expected: str) -> int:
    m = url.fullmatch(channel)
    port = int(m.group(1)) if m else 0
    if not 1 <= port <= 65535:
        raise ValueError(f"expected {expected}")
    return port


def remote_port(channel: str) -> int:
    """The TCP port of a ``remote`` bus's channel, ``ws://127.0.0.1:PORT/``; otherwise ValueError
    saying what is expected (not what was found) (the transport of ``teleop-bridge sim-can`` stays on this machine:
    no other host, no TLS, no path)."""
    return _port(_REMOTE_URL, channel, f"ws://{REMOTE_HOST}:PORT/ with PORT in 1-65535 (python-can-remote on this "
                 "machine, e.g. teleop-bridge sim-can)")


def loopback_port(channel: str) -> int:
    """The TCP port of a ``loopback`` bus's channel, ``tcp://127.0.0.1:PORT``; otherwise
    ValueError saying what is expected (the transport stays on this machine)."""
    return _port(_LOOPBACK_URL, channel, f"tcp://{REMOTE_HOST}:PORT with PORT in 1-65535 (teleop-bridge sim-can's "
                 "loopback transport on this machine)")


class CanBus(Strict):
    """One CAN bus (a SocketCAN interface, or a simulated bus): python-can's ``interface``,
    ``channel`` and ``bitrate``. The robot whose axes are on it is its only SYNC producer.
    ``loopback`` is ``teleop-bridge sim-can``'s own transport on this machine (one TCP connection,
    a cycle's frames in one write; ``drivers.can402.loopback``): the channel is
    ``tcp://127.0.0.1:PORT``. ``remote`` is python-can-remote (a websocket, one message per frame)
    to sim-can: the channel is ``ws://127.0.0.1:PORT/``."""

    name: BusName
    interface: Literal["socketcan", "virtual", "loopback", "remote", "pcan", "kvaser", "slcan", "ixxat",
                       "vector"] = "socketcan"
    channel: Annotated[str, Field(min_length=1, max_length=200,
                                  description="can0; a virtual channel name; tcp://127.0.0.1:PORT for loopback; "
                                              "ws://127.0.0.1:PORT/ for remote")]
    bitrate: Literal[BITRATES] = Field(1_000_000, description="bit/s")  # type: ignore[valid-type]


class CanSection(Strict):
    """The CAN buses of the workcell (``[[can.buses]]``), the timeouts of the blocking set-up
    steps (SDO, NMT, the CiA 402 state walk), which run before the loop starts, and how many SYNCs
    an axis's TPDO may be missing before that is a FAULT."""

    buses: Annotated[list[CanBus], Field(min_length=1, max_length=16)]
    sdo_timeout_s: Annotated[float, Field(gt=0.0, le=10.0, description="s per SDO request")] = 0.5
    state_timeout_s: Annotated[float, Field(gt=0.0, le=30.0, description="s for NMT and the 402 state walk")] = 2.0
    tpdo_missing_syncs: Annotated[int, Field(ge=1, le=25, description="SYNCs in a row without an axis's TPDO that "
                                             "are a FAULT; 3 for drives on a CAN bus, more only to try things over "
                                             "sim-can on a loaded machine")] = 3
    max_sync_skew_s: Annotated[float, Field(ge=0.0, le=0.01, description="s between the first and the last of "
                                            "one cycle's SYNCs on a robot's buses beyond which the readings "
                                            "answering them are not published (the robot's axes were sampled at "
                                            "different times: a pose it never held); the last sample stays and "
                                            "the staleness watchdog counts on. 0: no check")] = 0.0005
    bridge_node: Annotated[int, Field(ge=1, le=127, description="the CANopen node id of the bridge's heartbeat "
                                      "(no drive on a bus of the workcell may have it)")] = 127
    bridge_heartbeat_timeout_s: Annotated[float, Field(ge=0.0, le=2.0, description="s without the bridge's heartbeat "
                                                       "after which every drive faults (its heartbeat consumer, "
                                                       "0x1016:1, set in configure): a bridge that dies or hangs "
                                                       "leaves no drive energized; the bridge sends one on each bus "
                                                       "every quarter of it while its loop runs. 0: the drives do "
                                                       "not watch the bridge (only for drives without 0x1016)")] = 0.2

    @property
    def bridge_heartbeat_ms(self) -> int:
        """The bridge's heartbeat period on each bus (ms); 0 when the drives do not watch it."""
        if self.bridge_heartbeat_timeout_s <= 0.0:
            return 0
        return max(1, int(self.bridge_heartbeat_timeout_s * 1000.0 / BRIDGE_HEARTBEAT_DIVISOR))

    @property
    def bridge_consumer_ms(self) -> int:
        """The drives' consumer time for the bridge's heartbeat (0x1016:1, ms); 0: not watched."""
        return int(self.bridge_heartbeat_timeout_s * 1000.0 + 0.5)


class Can402Axis(Strict):
    """One joint's drive: its bus and node id, and the conversion from motor encoder counts to
    the joint's SI value: ``q = offset + sign * counts / (counts_per_rev * gear_ratio) * U``,
    with U = 2 pi rad for a revolute joint and U = ``lead_m`` (m per screw revolution) for a
    prismatic one. Velocity actual (0x606C) is read in counts per second."""

    bus: BusName
    node: Annotated[int, Field(ge=1, le=127, description="CANopen node id")]
    gear_ratio: Annotated[float, Field(gt=0.0, le=1e5, description="motor revolutions per joint (screw) revolution")]
    counts_per_rev: Annotated[int, Field(ge=1, le=1 << 24, description="encoder counts per motor revolution")]
    sign: Literal[1, -1] = 1
    offset: Annotated[float, Field(ge=-100.0, le=100.0, description="rad or m: the joint value at count 0 "
                                                                     "(the homing offset)")] = 0.0
    lead_m: Annotated[float, Field(gt=0.0, le=1.0, description="m per screw revolution; prismatic joints only")] \
        | None = None
    heartbeat_timeout_s: Annotated[float, Field(ge=0.003, le=1.0, description="s without a heartbeat that is a "
                                                "FAULT; the drive produces one every third of it")] = 0.03

    @property
    def heartbeat_ms(self) -> int:
        """The drive's heartbeat producer time (0x1017, ms)."""
        return max(1, int(self.heartbeat_timeout_s * 1000.0 / HEARTBEAT_PRODUCER_DIVISOR))

    def counts_per_unit(self) -> float:
        """Encoder counts per rad (revolute) or per m (prismatic), with the sign."""
        unit = self.lead_m if self.lead_m is not None else 2.0 * math.pi
        return self.sign * self.counts_per_rev * self.gear_ratio / unit


class Can402Settings(DriverSettings):
    """``driver = "can402"``: a robot whose joints are CiA 402 drives in cyclic synchronous
    position mode on the workcell's CAN buses (``[can]``), one ``axes`` table per joint in joint
    order. ``velocity_pdo``: read velocity actual in a second TPDO (else it is the difference of
    positions). Readings implying more than ``plausible_speed_*`` are rejected as garbage.
    ``placement`` in the workcell is used only by ``teleop-bridge sim-can`` (the simulated drives'
    initial joints)."""

    period_range_s: ClassVar[tuple[float, float]] = CAN402_PERIOD_RANGE_S
    simulated: ClassVar[bool] = False
    fakeable: ClassVar[bool] = True
    driver: Literal["can402"]
    axes: Annotated[list[Can402Axis], Field(min_length=1, max_length=32)]
    velocity_pdo: bool = True
    plausible_speed_rad_s: Annotated[float, Field(gt=0.0, le=100.0)] = 20.0
    plausible_speed_m_s: Annotated[float, Field(gt=0.0, le=10.0)] = 2.0


# ----------------------------------------------------------------------------- bus load
def frame_bits(n_bytes: int) -> int:
    """Bits on the wire of a standard data frame with ``n_bytes`` of data, worst-case stuffing
    (including the 3-bit interframe space)."""
    return 47 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4


def sync_wire_s(bus: "CanBus", rpdos: int) -> float:
    """How long after its write a cycle's SYNC reaches the drives on ``bus``: the ``rpdos`` RPDOs
    queued ahead of it (worst-case stuffing, an idle bus; about 115 us each at 1 Mbit/s), 0 on the
    simulated transports (sim-can takes a frame when it is written)."""
    if bus.interface in SIMULATED_INTERFACES:
        return 0.0
    return rpdos * frame_bits(RPDO_BYTES) / bus.bitrate


def axis_bits_per_cycle(velocity_pdo: bool) -> int:
    """Bits per cycle per axis: its RPDO and its TPDO(s)."""
    return frame_bits(RPDO_BYTES) + frame_bits(TPDO1_BYTES) + (frame_bits(TPDO2_BYTES) if velocity_pdo else 0)


@dataclass(frozen=True)
class BusLoad:
    """One bus's cyclic load at a loop period."""

    bus: str
    axes: int
    bits_per_s: float
    bitrate: int
    per_axis_bits: int        # per cycle; the largest of the robots' (velocity_pdo)

    @property
    def load(self) -> float:
        return self.bits_per_s / self.bitrate

    def advice(self, period_s: float, limit: float = BUS_LOAD_LIMIT) -> str:
        """What to change to bring this bus under ``limit``."""
        budget = limit * self.bitrate * period_s              # bits per cycle
        fit = max(0, int((budget - frame_bits(0)) // self.per_axis_bits))
        cyclic = self.axes * self.per_axis_bits + frame_bits(0)
        hb = self.bits_per_s - cyclic / period_s
        rate = (limit * self.bitrate - hb) / cyclic if cyclic else math.inf
        parts = []
        if fit < self.axes:
            parts.append(f"put at most {fit} axes on it (move {self.axes - fit} to another bus)")
        if rate > 0:
            parts.append(f"lower the rate to at most {rate:.0f} Hz (loop.period_s >= {1.0 / rate:.4g})")
        if self.per_axis_bits > axis_bits_per_cycle(False):
            parts.append("or set velocity_pdo = false")
        return ", ".join(parts)


def bus_load(bus: str, bitrate: int, period_s: float, axes: list[tuple[Can402Axis, bool]],
             bridge_heartbeat_ms: int = 0) -> BusLoad:
    """The load of ``bus`` at ``period_s`` with ``axes`` = (axis, velocity_pdo) on it, and the
    bridge's heartbeat every ``bridge_heartbeat_ms`` (0: none) on a bus with axes."""
    cyc = frame_bits(0) + sum(axis_bits_per_cycle(v) for _, v in axes) if axes else 0
    hb = sum(frame_bits(HEARTBEAT_BYTES) / (a.heartbeat_ms * 1e-3) for a, _ in axes)
    if axes and bridge_heartbeat_ms > 0:
        hb += frame_bits(HEARTBEAT_BYTES) / (bridge_heartbeat_ms * 1e-3)
    per_axis = max((axis_bits_per_cycle(v) for _, v in axes), default=axis_bits_per_cycle(True))
    return BusLoad(bus, len(axes), cyc / period_s + hb, bitrate, per_axis)


register_settings("slave", "can402", Can402Settings)
