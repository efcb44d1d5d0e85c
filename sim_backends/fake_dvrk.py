"""A fake dVRK over zenoh (``teleop-bridge sim-dvrk``): the workcell's ``crtk_zenoh`` robots and
masters served from simulated arms and scripted operators, with the keys, CDR payloads,
liveliness tokens and CRTK state machine a dVRK behind zenoh-bridge-ros2dds has
(``drivers.crtk_zenoh.settings``). A bridge run on the same workcell file finds it where it
connects (``[zenoh] connect[0]``). The liveliness tokens (``settings.device_token``, for devices
with ``liveliness = true``; none for the others, as behind a real dVRK) are the fake's own.

Devices are built as ``bridge.assemble.build`` builds simulated ones, from the same workcell:

- a robot is a ``SimSlave`` (the ``[sim]`` servo model, ``assemble.hard_stops``) at the joints of
  its placement (``assemble.build_scene(wc).q0``). It publishes ``measured_js`` (the quantized
  encoder positions and the joint velocities) and ``setpoint_js`` (the setpoint the servo tracks)
  every ROS period, ``operating_state`` on every change and at 10 Hz; it takes ``servo_jp``
  (positions; velocities, if given, as the feed-forward the ``[sim]`` model may use),
  ``state_command`` and ``hold``;
- a master is a ``SimMaster`` held by the master's scripted operator (``[masters.operator]``, built
  with its pair's scale and registration and its robot's tool pose at the placement, as
  ``assemble.build`` does) through the ``[sim] hand_stiffness`` spring and ``hand_damping``
  damper, a handle of mass ``handle_mass`` that the force accelerates (settling at hand + R F / k).
  It publishes ``measured_cp`` (ROS order x, y, z, w) and ``gripper/measured_js``
  (one joint, the script's gripper, 0 rad unless scripted) every ROS period, ``operating_state``
  as a robot does, and the console's Joy keys (``clutch_key``,
  ``operator_present_key``, button ``joy_button`` = 1 while pressed / present) on change and at
  10 Hz; masters sharing a Joy key share it as one pedal (the OR of their buttons). It takes
  ``body/servo_cf`` or ``spatial/servo_cf`` (``wrench``), ``use_gravity_compensation`` and
  ``state_command``. The scripts' time 0 is when serving starts.

CRTK state machine (``CrtkState``), per device: DISABLED and not homed at start; ``enable`` ->
ENABLED; ``home`` -> is_busy for ``HOMING_S`` then is_homed (from DISABLED it enables first, as a
dVRK does); ``disable`` -> DISABLED; ``pause`` / ``resume`` between ENABLED and PAUSED; ``unhome``
clears is_homed. A robot's heartbeat watchdog (the dVRK FPGA's): once ENABLED and a first
``servo_jp`` was taken, ``WATCHDOG_S`` without one -> FAULT (holding position). FAULT is left by
``disable`` then ``enable``; ``enable`` or ``home`` in FAULT is ignored. ``hold`` holds the current
position and waits for the next ``servo_jp`` before the watchdog runs again. Commands that cannot be
used are ignored and counted by reason (they never feed the watchdog): undecodable, wrong number
of joints, non-finite, not ENABLED, homing; a non-finite wrench also sets the force to zero.

Fault injection (``Injection``, ``parse_injection``): ``NS:drop:STREAM`` (stop publishing that
stream of device NS, ``all`` for every stream), ``NS:freeze`` (its data streams repeat their
last sample, same stamp), ``NS:nan`` (NaN positions, fresh stamps: a robot's measured_js position
and velocity, a master's measured_cp position and orientation), ``NS:fault`` (FAULT, as the
watchdog), ``NS:resume`` (ends drop, freeze and nan of NS), ``kill`` (``os._exit(9)`` at once: the
session dies with the process, the liveliness tokens vanish). ``@T``: T s after serving started.
Given at start, or at run time as the UTF-8 payload of ``{prefix}sim-dvrk/inject``.

The loop: one thread on ``bridge.scheduler.Scheduler`` over ``bridge.clock.RealClock`` (absolute
deadlines, overruns counted, missed slots skipped); every subscriber is a ring channel polled with
``try_recv()`` from the loop, no work is done in zenoh callbacks. Publishers are not ``express``:
a put then only queues the sample for zenoh's own thread (on a loaded 2-core VM, 8 express puts
took 220 us of the loop's time, 8 queued ones 37 us, for the same one-way latency, 197 against
207 us median to another process). Header stamps are the process's
``time.time()`` (never 0). Latency probe (``Probe``): per master the header stamp of each
``measured_cp`` published and the time its ``put`` returned; per robot the arrival time of each
``servo_jp`` (``time.time()`` when the loop polled it: up to one loop period late), its header
stamp and, from a bridge with ``latency_probe = true``, the stamp of the master sample it follows
(frame_id ``src SEC.NSEC``). ``stats()`` has the counters and probe summaries (and, with ``raw=True``, the last
``PROBE_CAPACITY`` probe samples).
"""
from __future__ import annotations

import collections
import json
import math
import os
import pathlib
import struct
import sys
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from bridge import assemble as A
from bridge import workcell as W
from bridge.clock import RealClock
from bridge.scheduler import Scheduler
from controllers.quaternion import to_matrix
from drivers.base import MasterCommand, SlaveCommand
from drivers.crtk_zenoh import cdr
from drivers.crtk_zenoh.settings import ZenohSection, arm_keys, master_keys
from drivers.mock import EMULATED_HEARTBEAT_S, IDENTITY_QUATERNION
from sim_backends import scripts as SC
from sim_backends.inject import split_at
from sim_backends.operator import HAND_DAMPING_NS_M, HANDLE_MASS_KG, ScriptedOperator, SimMaster
from sim_backends.servo import SimSlave

__all__ = ["HOMING_S", "WATCHDOG_S", "INJECT_KEY", "Injection", "parse_injection", "CrtkState", "Probe",
           "FakeArm", "FakeMaster", "FakeDvrk", "zenoh_config", "serving_endpoints"]

HOMING_S = 0.1                 # s, is_busy after 'home'
# The force acting on the fake handle follows the commanded wrench through a first-order lag of this
# time constant. It was added when SimMaster's handle was massless (position = hand + R F / k at
# once): fed over a network whose wrenches arrive bunched (two in one fake cycle after a scheduling
# delay), that handle jumped by two force steps at once, 16.7 mm in 5 ms at a 200 Hz bridge, and
# tripped the bridge's master jump gate (2 m/s) every second. SimMaster's handle now has mass
# ([sim] handle_mass), which alone keeps a force step from moving it within a cycle; the lag stays.
HANDLE_TAU_S = 0.02
WATCHDOG_S = EMULATED_HEARTBEAT_S   # 30 ms, the dVRK FPGA watchdog
STATE_PERIOD_S = 0.1           # operating_state and Joy: on change and at 10 Hz
STATUS_PERIOD_S = 5.0          # a status line on stderr
PROBE_CAPACITY = 20_000        # latest probe samples kept per device
INJECT_KEY = "sim-dvrk/inject"
STATE_COMMANDS = ("enable", "disable", "home", "unhome", "pause", "resume")   # CrtkState.command
INJECT_KINDS = ("drop", "freeze", "nan", "fault", "resume", "kill")
SERVO_QUEUE = 64               # ring depth of servo_jp / servo_cf (all drained each cycle)
COMMAND_QUEUE = 64             # ring depth of state_command, hold, use_gravity_compensation, inject
_GRID_TOL = 1e-6
_NAN3 = np.full(3, np.nan)
_NAN4 = np.full(4, np.nan)


# ------------------------------------------------------------------------------------ injections
@dataclass(frozen=True)
class Injection:
    """One fault injection: ``kind`` in ``INJECT_KINDS``; ``namespace`` (None for kill); ``stream``
    (drop only); ``at_s`` s after serving started (None: at once)."""

    kind: str
    namespace: str | None = None
    stream: str | None = None
    at_s: float | None = None
    text: str = ""


_SPEC_HELP = "expected NS:drop:STREAM, NS:freeze, NS:nan, NS:fault, NS:resume or kill, each with an optional @SECONDS"


def parse_injection(text: str) -> Injection:
    """An injection SPEC (see the module docstring); ValueError saying what is wrong."""
    if not isinstance(text, str):
        raise ValueError(f"{_SPEC_HELP}, found {text!r}")
    raw, at = split_at(text)
    parts = raw.split(":")
    if parts == ["kill"]:
        return Injection("kill", at_s=at, text=text.strip())
    if len(parts) >= 2 and parts[0]:
        ns, kind = parts[0], parts[1]
        if kind == "drop" and len(parts) == 3 and parts[2]:
            return Injection("drop", ns, parts[2], at, text.strip())
        if kind in ("freeze", "nan", "fault", "resume") and len(parts) == 2:
            return Injection(kind, ns, None, at, text.strip())
    raise ValueError(f"{_SPEC_HELP}, found {text!r}")


# ------------------------------------------------------------------------------------ state machine
class CrtkState:
    """The CRTK operating state of one fake device (see the module docstring)."""

    def __init__(self, homing_s: float = HOMING_S):
        self.state = "DISABLED"
        self.is_homed = False
        self.is_busy = False
        self.homing_s = float(homing_s)
        self._busy_until = math.inf

    @property
    def key(self) -> tuple[str, bool, bool]:
        return self.state, self.is_homed, self.is_busy

    @property
    def enabled(self) -> bool:
        return self.state == "ENABLED"

    def command(self, cmd: str, now: float) -> str | None:
        """Apply a state command at ``now`` (s); None if taken, else why it was ignored."""
        s = self.state
        if cmd == "enable":
            if s == "FAULT":
                return "enable in FAULT (disable first)"
            self.state = "ENABLED"
        elif cmd == "disable":
            self.state = "DISABLED"
            self._stop_homing()
        elif cmd == "home":
            if s == "FAULT":
                return "home in FAULT (disable, then enable)"
            if s == "PAUSED":
                return "home while PAUSED"
            self.state = "ENABLED"
            self.is_busy = True
            self._busy_until = now + self.homing_s
        elif cmd == "unhome":
            if self.is_busy:
                return "unhome while homing"
            self.is_homed = False
        elif cmd == "pause":
            if s != "ENABLED":
                return f"pause while {s}"
            self.state = "PAUSED"
            self._stop_homing()
        elif cmd == "resume":
            if s != "PAUSED":
                return f"resume while {s}"
            self.state = "ENABLED"
        else:
            return "unknown state command"
        return None

    def fault(self) -> None:
        self.state = "FAULT"
        self._stop_homing()

    def tick(self, now: float) -> None:
        """End homing once its time is up."""
        if self.is_busy and now >= self._busy_until:
            self.is_busy = False
            self.is_homed = True
            self._busy_until = math.inf

    def _stop_homing(self) -> None:
        self.is_busy = False
        self._busy_until = math.inf


# ------------------------------------------------------------------------------------ helpers
def ros_time(wall: float) -> cdr.Time:
    sec = int(wall)
    return cdr.Time(sec, min(int((wall - sec) * 1e9), 999_999_999))


def stamp_s(header: cdr.Header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def _percentiles_us(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"median": None, "p99": None, "max": None}
    us = 1e6 * x
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


_STAMP = struct.Struct("<iI")


class JointStateTemplate:
    """``cdr.JointState`` with fixed ``names`` and frame and ``n`` positions and velocities, encoded
    fast: the codec's bytes for the layout, made once, with the stamp and the two arrays written
    in place (the same bytes ``cdr.JointState.encode`` gives; checked when made)."""

    def __init__(self, names: list[str], n: int, frame_id: str = ""):
        self.names, self.n, self.frame_id = list(names), int(n), frame_id
        p = (np.arange(self.n) + 1.0) * math.pi * 1e100        # values no name or count can spell
        v = -p
        payload = cdr.JointState(cdr.Header(cdr.Time(0, 0), frame_id), self.names, p, v).encode()
        self._template = bytes(payload)
        self._p = payload.find(p.tobytes())
        self._v = payload.find(v.tobytes())
        if self._p < 0 or self._v < 0 or payload.count(p.tobytes()) != 1 or payload.count(v.tobytes()) != 1:
            raise AssertionError("JointStateTemplate: the arrays cannot be located in the encoding")
        probe_p, probe_v = np.linspace(-1.0, 1.0, self.n), np.linspace(2.0, 3.0, self.n)
        t = cdr.Time(1_700_000_000, 123_456_789)
        if self.encode(t, probe_p, probe_v) != cdr.JointState(cdr.Header(t, frame_id), self.names, probe_p,
                                                              probe_v).encode():
            raise AssertionError("JointStateTemplate: differs from cdr.JointState.encode")

    def encode(self, stamp: cdr.Time, position, velocity) -> bytes:
        buf = bytearray(self._template)
        _STAMP.pack_into(buf, 4, stamp.sec, stamp.nanosec)
        nb = 8 * self.n
        buf[self._p:self._p + nb] = np.asarray(position, "<f8").reshape(self.n).tobytes()
        buf[self._v:self._v + nb] = np.asarray(velocity, "<f8").reshape(self.n).tobytes()
        return bytes(buf)


class Probe:
    """Rows of ``columns`` times (s) in a preallocated ring: the latest ``capacity`` rows are kept,
    all are counted."""

    def __init__(self, columns: int = 2, capacity: int = PROBE_CAPACITY):
        self.capacity = int(capacity)
        self._rows = np.zeros((self.capacity, int(columns)))
        self.count = 0

    def add(self, *values: float) -> None:
        self._rows[self.count % self.capacity] = values
        self.count += 1

    def snapshot(self) -> tuple[int, tuple[np.ndarray, ...]]:
        """(count, the held columns oldest row first, copies), both from one reading of the count:
        a probe that a zenoh callback thread fills may gain rows meanwhile (``add`` writes a row
        before it counts it, so the rows up to that count are complete)."""
        n = self.count
        if n <= self.capacity:
            rows = self._rows[:n]
        else:
            i = n % self.capacity
            rows = np.concatenate((self._rows[i:], self._rows[:i]))
        return n, tuple(rows[:, j].copy() for j in range(rows.shape[1]))

    def values(self) -> tuple[np.ndarray, ...]:
        """The held columns, oldest row first (copies)."""
        return self.snapshot()[1]


def source_stamp(header: cdr.Header) -> float:
    """The master sample a servo_jp follows, from a bridge with ``latency_probe = true``
    (frame_id ``src SEC.NSEC``); 0.0 if none."""
    f = header.frame_id
    if f.startswith("src "):
        try:
            v = float(f[4:])
        except ValueError:
            return 0.0
        return v if math.isfinite(v) and v > 0.0 else 0.0
    return 0.0


_HEADER = struct.Struct("<4xiII")       # CDR encapsulation, then std_msgs/Header: sec, nanosec, frame_id length


def header_stamps(payload: bytes) -> tuple[float, float]:
    """A JointState payload's header stamp (s) and the ``src`` stamp of its frame_id (0.0 if none),
    read without decoding the rest; ValueError or struct.error if it is too short."""
    if payload[:2] != b"\x00\x01":
        raise ValueError("not little-endian CDR")
    sec, nsec, n = _HEADER.unpack_from(payload)
    stamp = sec + nsec * 1e-9
    if n < 6 or len(payload) < _HEADER.size + n:
        return stamp, 0.0
    frame = payload[_HEADER.size:_HEADER.size + n - 1]
    if not frame.startswith(b"src "):
        return stamp, 0.0
    v = float(frame[4:])
    return stamp, (v if math.isfinite(v) and v > 0.0 else 0.0)


class _Stream:
    """A published key: drop / freeze switches, the last payload (for freeze), a counter."""

    __slots__ = ("name", "key", "pub", "published", "dropped", "frozen", "last")

    def __init__(self, name: str, key: str):
        self.name, self.key = name, key
        self.pub = None
        self.published = 0
        self.dropped = False
        self.frozen = False
        self.last: bytes | None = None

    @property
    def wanted(self) -> bool:
        """A fresh sample is to be encoded (not dropped, not repeating a frozen one)."""
        return not self.dropped and not (self.frozen and self.last is not None)

    def put(self, payload: bytes | None = None) -> bool:
        """Publish ``payload`` (None: repeat the frozen sample); False if nothing was sent."""
        if self.dropped:
            return False
        if self.frozen and self.last is not None:
            payload = self.last
        if payload is None:
            return False
        self.pub.put(payload)
        self.last = payload
        self.published += 1
        return True


def _drain(sub) -> list:
    """Every sample waiting in a ring-channel subscriber (polled, never blocks)."""
    out = []
    if sub is None:
        return out
    while (s := sub.try_recv()) is not None:
        out.append(s)
    return out


class _Device:
    """What a fake robot and a fake master share: name, keys, streams, state, counters, injection."""

    kind = "device"
    DATA_STREAMS: tuple[str, ...] = ()

    def __init__(self, name: str, settings, log: Callable[[str], None]):
        self.name = name
        self.settings = settings
        self.namespace = settings.namespace
        self.full_namespace = settings.prefix + settings.namespace
        self.log = log
        self.crtk = CrtkState()
        self.streams: dict[str, _Stream] = {}
        self.subs: dict[str, object] = {}
        self.received: collections.Counter = collections.Counter()
        self.ignored: collections.Counter = collections.Counter()
        self.applied = 0
        self.nan = False
        self.faults: list[str] = []
        self.token = None
        self._state_sent: tuple | None = None

    def _stream(self, name: str, key: str) -> _Stream:
        st = self.streams[name] = _Stream(name, key)
        return st

    def ignore(self, reason: str) -> None:
        self.ignored[reason] += 1

    # -- injection
    def inject(self, inj: Injection) -> None:
        if inj.kind == "drop":
            for st in self._streams_named(inj.stream):
                st.dropped = True
        elif inj.kind == "freeze":
            for name in self.DATA_STREAMS:
                if name in self.streams:
                    self.streams[name].frozen = True
        elif inj.kind == "nan":
            self.nan = True
        elif inj.kind == "fault":
            self.enter_fault(f"injected ({inj.text})")
        elif inj.kind == "resume":
            self.nan = False
            for st in self.streams.values():
                st.dropped = st.frozen = False
                st.last = None

    def _streams_named(self, stream: str) -> list[_Stream]:
        if stream == "all":
            return list(self.streams.values())
        if stream not in self.streams:
            raise ValueError(f"{self.namespace} has no stream {stream!r}; its streams: "
                             f"{', '.join(self.streams)}, all")
        return [self.streams[stream]]

    # -- state
    def state_commands(self, now: float) -> None:
        for sample in _drain(self.subs.get("state_command")):
            self.received["state_command"] += 1
            try:
                cmd = cdr.StringStamped.decode(sample.payload.to_bytes()).string
            except cdr.DecodeError as exc:
                self.ignore(f"state_command: {exc.reason}")
                continue
            before = self.crtk.state
            why = self.crtk.command(cmd, now)
            if why is not None:
                self.ignore(f"state_command: {why}")
                continue
            if before == "FAULT" and self.crtk.state != "FAULT":
                self.log(f"{self.namespace}: left FAULT ({cmd})")
            self.on_state_change(now)

    def enter_fault(self, why: str, now: float | None = None) -> None:
        if self.crtk.state != "FAULT":
            self.crtk.fault()
            self.faults.append(why)
            self.log(f"{self.namespace}: FAULT: {why}")
            self.on_state_change(now)

    def on_state_change(self, now: float | None) -> None:
        """Hook: mirror the CRTK state onto the model (hold, zero force)."""

    def publish_state(self, wall: float, periodic: bool) -> None:
        key = self.crtk.key
        st = self.streams["operating_state"]
        if key != self._state_sent or periodic:
            if st.wanted:
                msg = cdr.OperatingState(cdr.Header(ros_time(wall), ""), key[0], key[1], key[2])
                st.put(msg.encode())
            else:
                st.put()
            self._state_sent = key

    def summary(self) -> dict:
        return {"kind": self.kind, "name": self.name, "state": self.crtk.state, "is_homed": self.crtk.is_homed,
                "published": {n: s.published for n, s in self.streams.items()},
                "received": dict(self.received), "applied": self.applied, "ignored": dict(self.ignored),
                "faults": list(self.faults)}

    def status_text(self) -> str:
        n_ign = sum(self.ignored.values())
        homed = " homed" if self.crtk.is_homed else ""
        return f"{self.namespace} {self.crtk.state}{homed} cmds {sum(self.received.values())} ignored {n_ign}"


# ------------------------------------------------------------------------------------ robots
class FakeArm(_Device):
    """A fake PSM: ``SimSlave`` servo model, CRTK states, heartbeat watchdog."""

    kind = "robot"
    DATA_STREAMS = ("measured_js", "setpoint_js", "jaw/measured_js")
    JAW_LIMITS = (-0.698, 1.396)   # rad, the PSM jaw (REFERENCE.md section 2)

    def __init__(self, name: str, settings, kin, q0: np.ndarray, opt: A.SimOptions, period_s: float,
                 log: Callable[[str], None], probe_capacity: int = PROBE_CAPACITY, watchdog_s: float = WATCHDOG_S):
        super().__init__(name, settings, log)
        self.watchdog_s = float(watchdog_s)
        lo, hi = A.hard_stops(kin, opt)
        # The model's own state machine is kept ENABLED while the fake's is and DISABLED otherwise
        # (that holds position); the fake runs its own watchdog, so the model's is off.
        self.sim = SimSlave(name, kin.joint_types, q0, bandwidth_hz=opt.servo_bandwidth_hz,
                            delay_cycles=opt.delay_cycles, period_s=period_s,
                            quantization_rad=opt.quantization_rad, quantization_m=opt.quantization_m,
                            velocity_feedforward=opt.velocity_feedforward, q_min=lo, q_max=hi,
                            watchdog_s=math.inf, history_len=1)
        self.sim.configure()
        self.sim.activate()
        self.n = self.sim.n_joints
        self.joint_names = [str(x) for x in list(kin.model.names)[1:]][:self.n]
        if len(self.joint_names) != self.n:
            self.joint_names = [f"joint{i + 1}" for i in range(self.n)]
        self._js = JointStateTemplate(self.joint_names, self.n)
        self._jaw_js = JointStateTemplate(["jaw"], 1)
        self.keys = arm_keys(settings)
        k = self.keys
        self._stream("measured_js", k.measured_js)
        self._stream("setpoint_js", k.setpoint_js)
        self._stream("operating_state", k.operating_state)
        if settings.jaw:
            self._stream("jaw/measured_js", k.jaw_measured_js)
        self.jaw = 0.0
        self._inner_enabled = False
        self._heartbeat = 0
        self._armed = False            # a servo_jp was taken since enable / hold
        self._last_servo = 0.0
        self._sp_velocity = np.zeros(self.n)
        self._nan = np.full(self.n, np.nan)
        self.probe = Probe(3, probe_capacity)   # arrival time, header stamp, source stamp of each servo_jp
        # the same, with the arrival taken when zenoh delivers it (a callback that only reads the
        # header), not when the loop polls it: the latency probe without this loop's own period
        self.arrival_probe = Probe(3, probe_capacity)
        self._arrival_sub = None

    def open(self, z) -> None:
        import zenoh

        k = self.keys
        for st in self.streams.values():
            st.pub = z.declare_publisher(st.key)
        self.subs["servo_jp"] = z.declare_subscriber(k.servo_jp, zenoh.handlers.RingChannel(SERVO_QUEUE))
        self._arrival_sub = z.declare_subscriber(k.servo_jp, self._on_servo_arrival)
        self.subs["state_command"] = z.declare_subscriber(k.state_command, zenoh.handlers.RingChannel(COMMAND_QUEUE))
        self.subs["hold"] = z.declare_subscriber(k.hold, zenoh.handlers.RingChannel(COMMAND_QUEUE))
        if self.settings.jaw:
            self.subs["jaw/servo_jp"] = z.declare_subscriber(k.jaw_servo_jp, zenoh.handlers.RingChannel(SERVO_QUEUE))

    def _on_servo_arrival(self, sample) -> None:
        """On a zenoh thread, for the latency probe only: the arrival time and the header's
        stamps (a few microseconds; the sample itself is taken by the loop from its ring)."""
        t = time.time()
        try:
            stamp, source = header_stamps(sample.payload.to_bytes())
        except Exception:           # not a JointState: the loop counts it when it decodes it
            return
        self.arrival_probe.add(t, stamp, source)

    def on_state_change(self, now: float | None) -> None:
        want = self.crtk.enabled
        if want != self._inner_enabled:
            self.sim.request_state("enable" if want else "disable")   # applied at the model's next read/write
            self._inner_enabled = want
            self._sp_velocity[:] = 0.0
        if not want:
            self._armed = False

    def cycle(self, now: float, wall: float, data: bool, periodic: bool) -> None:
        """One loop cycle at ``now`` (monotonic s; ``wall`` for stamps): measure, take commands,
        run the watchdog, publish (data streams if ``data``; operating_state on change or if
        ``periodic``)."""
        snap = self.sim.read(now)                 # the encoders at the start of the cycle
        self.state_commands(now)
        self._holds()
        self._servo(now)
        if self.settings.jaw:
            self._jaw()
        self.crtk.tick(now)
        if self.crtk.is_busy:
            # homing: the arm moves on its own and takes no servo_jp, so the watchdog waits (it
            # starts again with the first servo_jp taken after homing)
            self._armed = False
        if self.crtk.enabled and self._armed and now - self._last_servo > self.watchdog_s:
            self.enter_fault(f"watchdog: no servo_jp for {1e3 * (now - self._last_servo):.1f} ms "
                             f"(limit {1e3 * self.watchdog_s:.0f} ms)", now)
        if data:
            t = ros_time(wall)
            st = self.streams["measured_js"]
            if st.wanted:
                pos, vel = (self._nan, self._nan) if self.nan else (snap.position, snap.velocity)
                st.put(self._js.encode(t, pos, vel))
            else:
                st.put()
            st = self.streams["setpoint_js"]
            if st.wanted:
                st.put(self._js.encode(t, self.sim.setpoint, self._sp_velocity))
            else:
                st.put()
            if self.settings.jaw:
                st = self.streams["jaw/measured_js"]
                if st.wanted:
                    st.put(self._jaw_js.encode(t, [math.nan if self.nan else self.jaw], [0.0]))
                else:
                    st.put()
        self.publish_state(wall, periodic)

    def _holds(self) -> None:
        for sample in _drain(self.subs.get("hold")):
            self.received["hold"] += 1
            try:
                cdr.Empty.decode(sample.payload.to_bytes())
            except cdr.DecodeError as exc:
                self.ignore(f"hold: {exc.reason}")
                continue
            if self._inner_enabled:
                self.sim.request_state("disable")   # the model holds its current position...
                self.sim.request_state("enable")    # ...and takes setpoints again
            self._sp_velocity[:] = 0.0
            self._armed = False

    def _servo(self, now: float) -> None:
        samples = _drain(self.subs.get("servo_jp"))
        if not samples:
            return
        arrival = time.time()
        latest = None
        n = self.n
        for sample in samples:
            self.received["servo_jp"] += 1
            try:
                msg = cdr.JointState.decode(sample.payload.to_bytes())
            except cdr.DecodeError as exc:
                self.ignore(f"servo_jp: {exc.reason}")
                continue
            self.probe.add(arrival, stamp_s(msg.header), source_stamp(msg.header))
            pos, vel = msg.position, msg.velocity
            if pos.size != n or (vel.size and vel.size != n):
                self.ignore("servo_jp: wrong number of joints")
                continue
            if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
                self.ignore("servo_jp: non-finite values")
                continue
            if not self.crtk.enabled:
                self.ignore(f"servo_jp: {self.crtk.state}")
                continue
            if self.crtk.is_busy:
                self.ignore("servo_jp: homing")
                continue
            latest = (pos, vel if vel.size else np.zeros(n))
        if latest is None:
            return
        self._heartbeat += 1
        self.sim.write(now, SlaveCommand(latest[0], latest[1], self._heartbeat))
        self._sp_velocity = latest[1] if self.sim.velocity_feedforward else np.zeros(n)
        self.applied += 1
        self._armed = True
        self._last_servo = now

    def _jaw(self) -> None:
        for sample in _drain(self.subs.get("jaw/servo_jp")):
            self.received["jaw/servo_jp"] += 1
            try:
                msg = cdr.JointState.decode(sample.payload.to_bytes())
            except cdr.DecodeError as exc:
                self.ignore(f"jaw/servo_jp: {exc.reason}")
                continue
            if msg.position.size != 1 or not np.isfinite(msg.position).all():
                self.ignore("jaw/servo_jp: not one finite position")
                continue
            if not self.crtk.enabled:
                self.ignore(f"jaw/servo_jp: {self.crtk.state}")
                continue
            self.jaw = float(np.clip(msg.position[0], *self.JAW_LIMITS))

    def status_text(self) -> str:
        return super().status_text() + f" servo_jp {self.received['servo_jp']}"


# ------------------------------------------------------------------------------------ masters
class _Clock0:
    """A scripted operator whose time 0 is set when serving starts (``assemble._Shifted``'s job)."""

    def __init__(self, op: ScriptedOperator):
        self.op, self.t0 = op, 0.0

    def hand(self, t):
        return self.op.hand(t - self.t0)

    def hand_state(self, t):
        return self.op.hand_state(t - self.t0)

    def buttons(self, t):
        return self.op.buttons(t - self.t0)


class FakeMaster(_Device):
    """A fake MTM: ``SimMaster`` (the hand, the spring), CRTK states, the operator's buttons."""

    kind = "master"
    DATA_STREAMS = ("measured_cp", "gripper/measured_js")

    def __init__(self, name: str, settings, operator: ScriptedOperator, hand_stiffness: float,
                 log: Callable[[str], None], probe_capacity: int = PROBE_CAPACITY, *,
                 handle_mass: float = HANDLE_MASS_KG, hand_damping: float = HAND_DAMPING_NS_M):
        super().__init__(name, settings, log)
        self.operator = _Clock0(operator)
        self.sim = SimMaster(name, self.operator, hand_stiffness=hand_stiffness, history_len=1,
                             handle_mass=handle_mass, hand_damping=hand_damping)
        self.sim.configure()
        self.sim.activate()
        self.keys = master_keys(settings)
        k = self.keys
        self._stream("measured_cp", k.measured_cp)
        if settings.gripper:
            self._stream("gripper/measured_js", k.gripper_measured_js)
        self._stream("operating_state", k.operating_state)
        self._inner_enabled = False
        self.script_from_enable = False          # FakeDvrk(script_start="enable")
        self._script_started = False
        self._heartbeat = 0
        self._gripper_js = JointStateTemplate(["gripper"], 1)
        self.gravity_compensation: bool | None = None
        self.buttons = (False, False)            # clutch, operator present
        self.orientation = np.array(IDENTITY_QUATERNION, float)
        self.probe = Probe(2, probe_capacity)    # header stamp, put returned, of each measured_cp
        self._wrench_cmd = (np.zeros(3), np.zeros(3))   # the last wrench taken (body frame)
        self._wrench_now = (np.zeros(3), np.zeros(3))   # the wrench acting on the handle (lagged)
        self._t_last: float | None = None

    def open(self, z) -> None:
        import zenoh

        k = self.keys
        for st in self.streams.values():
            st.pub = z.declare_publisher(st.key)
        self.subs["servo_cf"] = z.declare_subscriber(k.servo_cf, zenoh.handlers.RingChannel(SERVO_QUEUE))
        self.subs["state_command"] = z.declare_subscriber(k.state_command, zenoh.handlers.RingChannel(COMMAND_QUEUE))
        self.subs["use_gravity_compensation"] = z.declare_subscriber(
            k.use_gravity_compensation, zenoh.handlers.RingChannel(COMMAND_QUEUE))

    def on_state_change(self, now: float | None) -> None:
        want = self.crtk.enabled
        if want != self._inner_enabled:
            self.sim.request_state("enable" if want else "disable")   # disable: zero force
            self._inner_enabled = want
        if want and self.script_from_enable and now is not None and not self._script_started:
            self._script_started = True          # the operator starts when teleoperation does
            self.operator.t0 = now
            self.log(f"{self.namespace}: operator script started (first ENABLED)")

    def cycle(self, now: float, wall: float, data: bool, periodic: bool) -> None:
        snap = self.sim.read(now)                 # hand + R F / k at the start of the cycle
        self.orientation = snap.orientation
        self.buttons = (bool(snap.clutch), bool(snap.operator_present))
        self.state_commands(now)
        self._gravity()
        self._wrench(now)
        self.crtk.tick(now)
        if data:
            t = ros_time(wall)
            h = cdr.Header(t, "")
            st = self.streams["measured_cp"]
            if st.wanted:
                if self.nan:
                    p, q = _NAN3, _NAN4
                else:
                    p, o = snap.position, snap.orientation
                    q = np.array([o[1], o[2], o[3], o[0]])
                if st.put(cdr.PoseStamped(h, p, q).encode()):
                    self.probe.add(wall, time.time())
            else:
                st.put()
            st = self.streams.get("gripper/measured_js")
            if st is not None:
                if st.wanted:
                    st.put(self._gripper_js.encode(t, [float(snap.gripper)], [0.0]))
                else:
                    st.put()
        self.publish_state(wall, periodic)

    def _gravity(self) -> None:
        for sample in _drain(self.subs.get("use_gravity_compensation")):
            self.received["use_gravity_compensation"] += 1
            try:
                value = cdr.Bool.decode(sample.payload.to_bytes()).data
            except cdr.DecodeError as exc:
                self.ignore(f"use_gravity_compensation: {exc.reason}")
                continue
            if value != self.gravity_compensation:
                self.log(f"{self.namespace}: gravity compensation {'on' if value else 'off'}")
            self.gravity_compensation = value

    def _wrench(self, now: float) -> None:
        samples = _drain(self.subs.get("servo_cf"))
        key = "servo_cf"
        latest = None
        for sample in samples:
            self.received[key] += 1
            try:
                msg = cdr.WrenchStamped.decode(sample.payload.to_bytes())
            except cdr.DecodeError as exc:
                self.ignore(f"{key}: {exc.reason}")
                continue
            if not (np.isfinite(msg.force).all() and np.isfinite(msg.torque).all()):
                self.ignore(f"{key}: non-finite values (force set to zero)")
                if self.crtk.enabled:
                    latest = (np.zeros(3), np.zeros(3))
                continue
            if not self.crtk.enabled:
                self.ignore(f"{key}: {self.crtk.state}")
                continue
            latest = (msg.force, msg.torque)
        if latest is not None:
            f, t = latest
            if self.settings.wrench == "spatial":     # SimMaster takes the body frame
                R = to_matrix(self.orientation)
                f, t = R.T @ f, R.T @ t
            self._wrench_cmd = (np.array(f, float), np.array(t, float))
            self.applied += 1
        self._apply_wrench(now)

    def _apply_wrench(self, now: float) -> None:
        """Move the wrench acting on the handle towards the last one taken (``HANDLE_TAU_S``)."""
        dt = 0.0 if self._t_last is None else max(0.0, now - self._t_last)
        self._t_last = now
        if not self.crtk.enabled:
            self._wrench_cmd = self._wrench_now = (np.zeros(3), np.zeros(3))
            return
        a = 1.0 - math.exp(-dt / HANDLE_TAU_S)
        f = self._wrench_now[0] + a * (self._wrench_cmd[0] - self._wrench_now[0])
        t = self._wrench_now[1] + a * (self._wrench_cmd[1] - self._wrench_now[1])
        self._wrench_now = (f, t)
        self._heartbeat += 1
        self.sim.write(now, MasterCommand(f.copy(), t.copy(), self._heartbeat))

    def summary(self) -> dict:
        out = super().summary()
        out["gravity_compensation"] = self.gravity_compensation
        out["force_n"] = self.sim.applied_force.tolist()
        return out

    def status_text(self) -> str:
        return super().status_text() + f" servo_cf {self.received['servo_cf']}"


class _Joy:
    """One console Joy key, shared by every master that names it (the OR of their buttons)."""

    def __init__(self, key: str):
        self.key = key
        self.stream = _Stream(key, key)
        self.entries: list[tuple[FakeMaster, int, int]] = []   # (master, 0 clutch / 1 present, button)
        self.sent: tuple | None = None

    def add(self, master: FakeMaster, which: int, button: int) -> None:
        self.entries.append((master, which, button))

    def buttons(self) -> np.ndarray:
        b = np.zeros(max(e[2] for e in self.entries) + 1, np.int32)
        for m, which, button in self.entries:
            if m.buttons[which]:
                b[button] = 1
        return b

    def publish(self, wall: float, periodic: bool) -> None:
        b = self.buttons()
        key = tuple(b.tolist())
        if key != self.sent or periodic:
            self.stream.put(cdr.Joy(cdr.Header(ros_time(wall), ""), np.zeros(0, np.float32), b).encode())
            self.sent = key


# ------------------------------------------------------------------------------------ workcell
def serving_endpoints(section: ZenohSection, listen: str | None) -> tuple[list[str], list[str]]:
    """(listen, connect) endpoints of the fake: ``listen`` if given; else where the bridge connects
    (``connect[0]``); else, for a bridge that only listens, connect to its ``listen[0]``."""
    if listen:
        return [listen], []
    if section.connect:
        return [section.connect[0]], []
    if section.listen:
        return [], [section.listen[0]]
    raise ValueError("the workcell's [zenoh] table has no connect or listen endpoint: give --listen")


def zenoh_config(section: ZenohSection, listen: list[str], connect: list[str], base_dir: pathlib.Path | None = None):
    """The fake's session: the section's config file first, then peer mode, multicast scouting
    off, the explicit endpoints and the section's lease."""
    import zenoh

    if section.config_file:
        path = pathlib.Path(section.config_file)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        cfg = zenoh.Config.from_file(str(path))
    else:
        cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("transport/link/tx/lease", json.dumps(int(round(section.lease_s * 1000))))
    return cfg


def own_zenoh_config(path: str | pathlib.Path, section: ZenohSection, listen: str | None = None):
    """The fake's session from its own zenoh JSON5 file (``sim-dvrk --zenoh-config``, e.g.
    deploy/zenoh/sim-dvrk.json5: a client of the lab router with its user and password): mode,
    endpoints and credentials from the file, ``listen`` if given, multicast scouting off, the
    section's lease. Returns (config, mode, listen endpoints, connect endpoints); ValueError when
    the file cannot be read or names no endpoint."""
    import zenoh

    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such file")
    try:
        cfg = zenoh.Config.from_file(str(p))
    except Exception as exc:
        raise ValueError(f"{p}: not a zenoh configuration: {exc}") from None
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps([listen]))
    cfg.insert_json5("transport/link/tx/lease", json.dumps(int(round(section.lease_s * 1000))))

    def get(key, default):
        try:
            v = json.loads(cfg.get_json(key))
        except Exception:
            return default
        return default if v is None else v

    mode = get("mode", "peer")
    lst, con = get("listen/endpoints", []), get("connect/endpoints", [])
    if isinstance(lst, dict):     # per-mode form {router: [...], peer: [...], client: [...]}
        lst = lst.get(mode, [])
    if isinstance(con, dict):
        con = con.get(mode, [])
    if not (lst or con):
        raise ValueError(f"{p}: no listen or connect endpoint (sim-dvrk uses explicit endpoints only)")
    return cfg, mode, list(lst), list(con)


def _stderr_log(text: str) -> None:
    sys.stderr.write(f"sim-dvrk: {text}\n")
    sys.stderr.flush()


class FakeDvrk:
    """The devices of a workcell's ``crtk_zenoh`` robots and masters, their session and loop.

    ``FakeDvrk(wc, rate_hz, ros_period_s)`` builds the models (ConfigError if there is nothing to
    serve); ``open(listen)`` opens the session and declares keys and tokens; ``serve(duration,
    should_stop, injections)`` runs the loop; ``close()`` undeclares everything and closes the
    session; ``stats()`` is the counters and the probe.
    """

    def __init__(self, wc: W.Workcell, rate_hz: float = 1000.0, ros_period_s: float = 0.001,
                 log: Callable[[str], None] = _stderr_log, probe_capacity: int = PROBE_CAPACITY,
                 watchdog_s: float = WATCHDOG_S, script_start: str = "serve"):
        if script_start not in ("serve", "enable"):
            raise ValueError(f"script_start must be 'serve' or 'enable', got {script_start!r}")
        self.script_start = script_start
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.period_s = 1.0 / rate_hz
        if not (math.isfinite(ros_period_s) and ros_period_s >= self.period_s * (1.0 - _GRID_TOL)):
            raise ValueError(f"the ROS period ({ros_period_s!r} s) must be at least the loop period "
                             f"({self.period_s:g} s)")
        self.wc = wc
        self.rate_hz = float(rate_hz)
        self.ros_period_s = float(ros_period_s)
        self.log = log
        if not any(it.device.driver == "crtk_zenoh" for it in (*wc.robots, *wc.masters)):
            raise W.ConfigError(W.source_of(wc), [W.Issue("robots", "no crtk_zenoh robot or master: sim-dvrk has "
                                                          "nothing to serve", None, False)])
        if wc.zenoh is None:
            raise W.ConfigError(W.source_of(wc), [W.Issue("zenoh", "sim-dvrk needs a [zenoh] table", None, False)])
        scene = A.build_scene(wc)
        opt = A.sim_options(wc)
        pairs = A.pair_configs(wc)
        plans = A.operator_plans(wc, scene, pairs, opt)
        self.arms = [FakeArm(r.name, r.device, scene.kins[i], scene.q0[i], opt, self.period_s, log, probe_capacity,
                             watchdog_s) for i, r in enumerate(wc.robots) if r.device.driver == "crtk_zenoh"]
        self.masters = []
        for m in wc.masters:
            if m.device.driver != "crtk_zenoh":
                continue
            plan = plans.get(m.name)
            if plan is None:
                op = ScriptedOperator(np.zeros(3), [])
                log(f"{m.device.namespace}: no [masters.operator] in the workcell: the hand stays at the origin, "
                    "no button pressed (clutch released; operator_present 0 where the master has that key)")
            else:
                op = plan.operator
            self.masters.append(FakeMaster(m.name, m.device, op, opt.hand_stiffness, log, probe_capacity,
                                          handle_mass=opt.handle_mass, hand_damping=opt.hand_damping))
        self.devices: list[_Device] = [*self.arms, *self.masters]
        self._cycle_order: list[_Device] = [*self.masters, *self.arms]
        self.joys: dict[str, _Joy] = {}
        for fm in self.masters:
            s, k = fm.settings, fm.keys
            for which, key in ((0, k.clutch), (1, k.operator_present)):
                if key is not None:
                    self.joys.setdefault(key, _Joy(key)).add(fm, which, s.joy_button)
        self.prefixes = sorted({d.settings.prefix for d in self.devices})
        self.session = None
        self.listen: list[str] = []
        self.connect: list[str] = []
        self.injections: list[dict] = []
        self.inject_subs: list = []
        self.scheduler: Scheduler | None = None
        self.t_start: float | None = None
        self.wall_start: float | None = None
        self.stop_reason: str | None = None
        self.elapsed_s: float | None = None
        self._pending: list[Injection] = []
        self._ignored_injections: collections.Counter = collections.Counter()

    # -- lookup
    def device(self, namespace: str) -> _Device:
        for d in self.devices:
            if namespace in (d.namespace, d.full_namespace):
                return d
        raise ValueError(f"no device {namespace!r}; served: {', '.join(d.full_namespace for d in self.devices)}")

    def check_injection(self, inj: Injection) -> None:
        """ValueError if ``inj`` names a device or stream not served here."""
        if inj.kind == "kill":
            return
        d = self.device(inj.namespace)
        if inj.kind == "drop":
            d._streams_named(inj.stream)

    # -- session
    def open(self, listen: str | None = None, config_file: str | None = None) -> None:
        """Open the session: on the workcell's endpoints (``serving_endpoints``), or with
        ``config_file`` from that zenoh file (``own_zenoh_config``)."""
        import zenoh

        section = self.wc.zenoh
        mode = "peer"
        if config_file:
            cfg, mode, self.listen, self.connect = own_zenoh_config(config_file, section, listen)
        else:
            self.listen, self.connect = serving_endpoints(section, listen)
            cfg = zenoh_config(section, self.listen, self.connect, W.base_dir_of(self.wc))
        if section.multicast_scouting:
            self.log("[zenoh] multicast_scouting = true is ignored: sim-dvrk uses explicit endpoints only")
        self.session = z = zenoh.open(cfg)
        try:
            for d in self.devices:
                d.open(z)
            for j in self.joys.values():
                j.stream.pub = z.declare_publisher(j.key)
            for p in self.prefixes:
                self.inject_subs.append(z.declare_subscriber(p + INJECT_KEY, zenoh.handlers.RingChannel(COMMAND_QUEUE)))
            for d in self.devices:
                if d.settings.liveliness:
                    d.token = z.liveliness().declare_token(d.keys.liveliness)
        except BaseException:
            self.close()
            raise
        for key, j in self.joys.items():
            if len({id(e[0]) for e in j.entries}) > 1:
                names = " and ".join(e[0].namespace for e in j.entries)
                self.log(f"{key}: shared by {names} (the console's one pedal): its buttons are the OR of theirs")
        where = ", ".join([f"listening on {e}" for e in self.listen] + [f"connecting to {e}" for e in self.connect])
        tokens = [d.keys.liveliness for d in self.devices if d.token is not None]
        self.log(f"zenoh session {str(z.zid())}: {mode}, multicast scouting off, {where}, lease "
                 f"{section.lease_s:g} s; liveliness tokens: {', '.join(tokens) or 'none'}")

    def close(self) -> None:
        """Undeclare tokens, subscribers and publishers; close the session (idempotent)."""
        z, self.session = self.session, None
        if z is None:
            return
        for d in self.devices:
            if d.token is not None:
                try:
                    d.token.undeclare()
                except Exception:
                    pass
                d.token = None
        for obj in [*(s for d in self.devices for s in d.subs.values()), *self.inject_subs,
                    *(st.pub for d in self.devices for st in d.streams.values()),
                    *(j.stream.pub for j in self.joys.values())]:
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:
                    pass
        for d in self.devices:
            d.subs.clear()
        self.inject_subs.clear()
        z.close()

    # -- injection
    def apply(self, inj: Injection, source: str) -> None:
        el = 0.0 if self.t_start is None else time.monotonic() - self.t_start
        if inj.kind == "kill":
            self.log(f"inject {inj.text} ({source}, t={el:.3f} s): exiting at once (os._exit(9)); the liveliness "
                     "tokens vanish with the session")
            os._exit(9)
        d = self.device(inj.namespace)
        d.inject(inj)
        self.injections.append({"spec": inj.text, "source": source, "t_s": round(el, 6)})
        self.log(f"inject {inj.text} ({source}, t={el:.3f} s)")

    def _runtime_injections(self, el: float) -> None:
        for sub in self.inject_subs:
            for sample in _drain(sub):
                try:
                    text = sample.payload.to_bytes().decode("utf-8")
                except UnicodeDecodeError:
                    self._ignored_injections["not UTF-8"] += 1
                    self.log("inject: a payload that is not UTF-8 ignored")
                    continue
                try:
                    inj = parse_injection(text)
                    self.check_injection(inj)
                except ValueError as exc:
                    self._ignored_injections["bad spec"] += 1
                    self.log(f"inject ignored: {exc}")
                    continue
                if inj.at_s is not None and inj.at_s > el:
                    self._schedule(inj)
                    self.log(f"inject {inj.text}: scheduled")
                else:
                    self.apply(inj, "runtime")
        while self._pending and self._pending[0].at_s <= el:
            inj = self._pending.pop(0)
            self.apply(inj, f"scheduled @{inj.at_s:g} s")

    def _schedule(self, inj: Injection) -> None:
        self._pending.append(inj)
        self._pending.sort(key=lambda i: i.at_s)

    # -- loop
    def serve(self, duration: float | None = None, should_stop: Callable[[], object] | None = None,
              injections: Iterable[Injection] = ()) -> dict:
        """Run the loop until ``duration`` s passed or ``should_stop()`` is true; returns ``stats()``."""
        if self.session is None:
            raise RuntimeError("FakeDvrk.serve: open() first")
        injections = list(injections)
        for inj in injections:
            self.check_injection(inj)
        clock = RealClock()
        self.scheduler = sched = Scheduler(clock, self.period_s, overrun_fault_count=None, stats_capacity=60_000)
        import gc

        gc.collect()
        gc.freeze()                       # the models and sessions: never scanned again
        self.t_start = t0 = clock.now()
        self.wall_start = time.time()
        for m in self.masters:
            m.script_from_enable = self.script_start == "enable"
            m.operator.t0 = math.inf if m.script_from_enable else t0
        self.log(f"serving {', '.join(d.full_namespace for d in self.devices)} at {self.rate_hz:g} Hz, ROS period "
                 f"{self.ros_period_s * 1e3:g} ms; operator script time 0 = "
                 f"{time.strftime('%Y-%m-%dT%H:%M:%S', time.localtime(self.wall_start))}"
                 f".{int(1e6 * (self.wall_start % 1)):06d} (time.time() {self.wall_start:.6f})")
        for inj in injections:
            if inj.at_s is None or inj.at_s <= 0.0:
                self.apply(inj, "--inject")
            else:
                self._schedule(inj)
        last = {"data": -1, "state": -1, "status": 0}
        ros, state_p = self.ros_period_s, STATE_PERIOD_S
        lap = sched.stats.lap

        def step(k: int, now: float) -> bool:
            el = now - t0
            wall = time.time()
            self._runtime_injections(el)
            n = math.floor(el / ros + _GRID_TOL)
            data = n > last["data"]
            if data:
                last["data"] = n
            n = math.floor(el / state_p + _GRID_TOL)
            periodic = n > last["state"]
            if periodic:
                last["state"] = n
            lap("read")
            # the masters first: their samples (stamped at the start of this cycle) then go out
            # before the arms' servo work, as a dVRK publishes a reading soon after taking it
            for d in self._cycle_order:
                d.cycle(now, wall, data, periodic)
            for j in self.joys.values():
                j.publish(wall, periodic)
            lap("publish")
            n = math.floor(el / STATUS_PERIOD_S + _GRID_TOL)
            if n > last["status"]:
                last["status"] = n
                self._status(el)
            return True

        def stop() -> bool:
            why = should_stop() if should_stop is not None else None
            if why and self.stop_reason is None:
                self.stop_reason = why if isinstance(why, str) else "stop requested"
            return bool(why)

        sched.run(step, duration=duration, should_stop=stop)
        self.elapsed_s = clock.now() - t0
        return self.stats()

    def _status(self, el: float) -> None:
        s = self.scheduler.stats
        self.log(f"{el:.0f} s: " + "; ".join(d.status_text() for d in self.devices)
                 + f"; overruns {s.overruns}")

    def stats(self, raw: bool = False) -> dict:
        """Counters (published, received, ignored by reason, overruns) and the latency probe."""
        out = {"rate_hz": self.rate_hz, "ros_period_s": self.ros_period_s, "listen": self.listen,
               "connect": self.connect, "started_at": self.wall_start,
               "elapsed_s": self.elapsed_s, "stopped_by": self.stop_reason}
        if self.scheduler is not None:
            s = self.scheduler.stats.summary()
            out["loop"] = {k: s[k] for k in ("cycles", "overruns", "skipped_slots", "max_consecutive_overruns",
                                              "lateness_us", "phases_us")}
        out["devices"] = {d.full_namespace: d.summary() for d in self.devices}
        out["joy"] = {k: {"published": j.stream.published, "shared_by": [e[0].namespace for e in j.entries]}
                      for k, j in self.joys.items()}
        out["injections"] = list(self.injections)
        out["ignored_injections"] = dict(self._ignored_injections)
        probe: dict = {"servo_jp": {}, "measured_cp": {}}
        for a in self.arms:
            polled, (arrival, stamp, source) = a.probe.snapshot()
            entry = {"count": polled, "one_way_us": _percentiles_us((arrival - stamp)[stamp > 0.0]),
                     "from_master_sample_us": _percentiles_us((arrival - source)[source > 0.0]),
                     "note": "arrival = time.time() when the loop polled it (up to one loop period late); "
                             "from_master_sample: arrival - the measured_cp stamp a latency_probe bridge names"}
            if raw:
                entry["arrival_s"], entry["stamp_s"], entry["source_s"] = (arrival.tolist(), stamp.tolist(),
                                                                           source.tolist())
            delivered, (arrival, stamp, source) = a.arrival_probe.snapshot()   # filled by a zenoh callback
            entry["delivered"] = {"count": delivered,
                                  "from_master_sample_us": _percentiles_us((arrival - source)[source > 0.0]),
                                  "note": "arrival = time.time() when zenoh delivered it (a callback that reads "
                                          "only the header)"}
            if raw:
                entry["delivered"].update(arrival_s=arrival.tolist(), stamp_s=stamp.tolist(), source_s=source.tolist())
            probe["servo_jp"][a.full_namespace] = entry
        for m in self.masters:
            puts, (stamp, put) = m.probe.snapshot()
            entry = {"count": puts, "stamp_to_put_us": _percentiles_us(put - stamp),
                     "note": "stamp = time.time() at the start of the cycle; put_s = when its put returned"}
            if len(stamp) > 1:
                entry["interval_us"] = _percentiles_us(np.diff(stamp))
            if raw:
                entry["stamp_s"], entry["put_s"] = stamp.tolist(), put.tolist()
            probe["measured_cp"][m.full_namespace] = entry
        out["probe"] = probe
        return out
