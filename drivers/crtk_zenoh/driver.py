"""Driver ``crtk_zenoh``: CRTK arms (slaves) and haptic devices (masters) over zenoh, wire-compatible
with ROS 2 behind zenoh-bridge-ros2dds (keys = topic names, payloads = CDR).

In the loop: every subscriber is a ring channel polled with ``try_recv()`` from ``on_read`` (no
Python callbacks do work on zenoh threads: they starve under a busy loop); servo streams are
published at REAL_TIME priority with congestion control DROP, batched by zenoh's own transmit
thread unless ``[zenoh] express`` (then the calling thread writes the socket: about 20-25 us a put
here against 4-5 us, at the same measured latency; ``teleop-bridge bench zenoh`` shows both).

Decoding never trusts the wire. A sample is rejected, counted by reason (``rejected``) and never
becomes a command when it does not decode, has the wrong type or length (a JointState with 5
positions for a 6-joint PSM), holds a non-finite value, has stamp 0 (CRTK: invalid) or is not newer
than the last accepted one (out of order, or a frozen device repeating itself). The first
rejection of a burst is reported as a notice (an event, through the bridge), the rest are counted
until a good sample arrives, which reports the burst's total. A rejected sample leaves the last
good one in place, so a device that sends only garbage goes stale and trips the watchdog.

The time of a sample on the bridge clock is the read at which it was first seen (its arrival,
within one period); the ROS stamps order samples from one device only, unless the workcell declares
the clocks synchronised (``[zenoh] clocks_synchronized``): then a sample's age is its ROS stamp's.

Liveliness: each device watches its token (``settings.device_token``; ``liveliness = false`` for a
real dVRK behind zenoh-bridge-ros2dds). A token that disappears makes the device report FAULT at
once (the bridge's watchdog faults); recovery needs the token back and an explicit enable.

Enabling: ``enable`` is sent on ``state_command`` (after ``disable`` when the device reports FAULT:
the CRTK way out of FAULT, so an explicit enable is the recovery); once the device reports ENABLED
and not homed, the driver sends ``home`` (once per enable). While enabling, ``not_ready`` reports a stream whose
measured arrival interval is too long for the watchdog, with the rate seen, the rate needed and
how to change it.
"""
from __future__ import annotations

import collections
import math
import time

import numpy as np

from drivers.base import (DeviceStatus, MasterCommand, MasterDevice, MasterSnapshot, OperatingState, SlaveCommand,
                          SlaveDevice, SlaveSnapshot, register)

from controllers.jaw import JawFollower

from . import cdr
from . import session as S
from .settings import CrtkMasterSettings, CrtkSlaveSettings, ZenohSection, arm_keys, master_keys

RATE_WINDOW = 50            # arrival intervals kept per stream for the rate check
RATE_MIN_SAMPLES = 10       # a verdict on a stream's rate needs this many intervals
STATE_QUEUE = 16            # operating_state and Joy samples are all processed (no missed transition)
_STATES = {s.value: s for s in OperatingState}


class _Stream:
    """One subscribed key: the latest accepted sample, its ROS stamp, arrival intervals."""

    def __init__(self, session, key: str, depth: int = 1):
        import zenoh

        self.key = key
        self.sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(depth))
        self.last_stamp = -math.inf       # ROS stamp (s) of the last accepted sample
        self.arrivals: collections.deque = collections.deque(maxlen=RATE_WINDOW + 1)
        self.count = 0

    def poll_all(self) -> list[bytes]:
        out = []
        while True:
            s = self.sub.try_recv()
            if s is None:
                return out
            out.append(s.payload.to_bytes())

    def poll_latest(self) -> bytes | None:
        last = None
        while True:
            s = self.sub.try_recv()
            if s is None:
                return last
            last = s.payload.to_bytes()

    def accepted(self, stamp: float, now: float) -> None:
        self.last_stamp = stamp
        self.arrivals.append(now)
        self.count += 1

    def interval(self) -> float | None:
        """Median arrival interval (s) over the window, None before RATE_MIN_SAMPLES."""
        if len(self.arrivals) <= RATE_MIN_SAMPLES:
            return None
        a = np.diff(np.fromiter(self.arrivals, float))
        return float(np.median(a))

    def close(self) -> None:
        self.sub.undeclare()


class _Rejections:
    """Rejected samples by reason, reported once per burst."""

    def __init__(self):
        self.by_reason: collections.Counter = collections.Counter()
        self.burst = 0
        self.notices: list[str] = []

    def reject(self, key: str, reason: str) -> None:
        self.by_reason[reason] += 1
        if self.burst == 0:
            self.notices.append(f"{key}: sample rejected ({reason}); the last good sample stays, "
                                "later ones are counted")
        self.burst += 1

    def good(self, key: str) -> None:
        if self.burst > 1:
            self.notices.append(f"{key}: {self.burst} samples rejected in a row before this good one")
        self.burst = 0

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())


def _stamp(h: cdr.Header) -> float:
    return h.stamp.sec + 1e-9 * h.stamp.nanosec


def _ros_header(frame: str = "") -> cdr.Header:
    t = time.time()
    sec = int(t)
    return cdr.Header(cdr.Time(sec, int((t - sec) * 1e9)), frame)


class _CrtkDevice:
    """What arms and masters share: the session, publishers, liveliness, state, rejections."""

    shared = None
    _sync = False

    def _open(self, settings, zenoh: ZenohSection | None, keys, workcell_name: str, base_dir):
        if zenoh is None:
            raise ValueError(f"{self.name}: driver crtk_zenoh needs the workcell's [zenoh] section")
        try:
            self.shared = S.acquire(zenoh, workcell_name, base_dir)
        except Exception as exc:   # zenoh.ZError: no router, a bad endpoint or config file
            raise RuntimeError(f"cannot open the zenoh session ({', '.join(zenoh.connect) or 'no connect'}; "
                               f"listen {', '.join(zenoh.listen) or 'none'}): {exc}") from None
        self.shared.declare_bridge_token(settings.prefix)
        self._sync = zenoh.clocks_synchronized
        self._express = zenoh.express
        self.z = self.shared.session
        self.rej = _Rejections()
        self.state = OperatingState.DISABLED
        self.is_homed = False
        self.is_busy = False
        self.alive = not settings.liveliness   # without tokens: presence is data freshness only
        self.token_seen = False
        self._live = None
        self._streams: list[_Stream] = []
        self._pubs: list = []
        self._home_sent = True
        self._enable_requested = False

    def _stream(self, key: str, depth: int = 1) -> _Stream:
        st = _Stream(self.z, key, depth)
        self._streams.append(st)
        return st

    def _publisher(self, key: str, servo: bool):
        import zenoh

        if servo:
            pub = self.z.declare_publisher(key, express=self._express, priority=zenoh.Priority.REAL_TIME,
                                           congestion_control=zenoh.CongestionControl.DROP)
        else:
            pub = self.z.declare_publisher(key)
        self._pubs.append(pub)
        return pub

    def _watch_liveliness(self) -> None:
        import zenoh

        if self.settings.liveliness:
            self._live = self.z.liveliness().declare_subscriber(self.keys.liveliness, history=True,
                                                                handler=zenoh.handlers.RingChannel(STATE_QUEUE))

    def _poll_liveliness(self) -> None:
        if self._live is None:
            return
        import zenoh

        while True:
            s = self._live.try_recv()
            if s is None:
                return
            if s.kind == zenoh.SampleKind.PUT:
                self.alive = self.token_seen = True
            else:
                self.alive = False
                self.status = DeviceStatus(False, f"liveliness token {self.keys.liveliness} gone")

    def _poll_state(self, stream: _Stream, now: float) -> None:
        for payload in stream.poll_all():
            try:
                msg = cdr.OperatingState.decode(payload)
            except cdr.DecodeError as exc:
                self.rej.reject(stream.key, exc.reason)
                continue
            st = _STATES.get(msg.state)
            if st is None:
                self.rej.reject(stream.key, f"unknown state {msg.state[:20]!r}")
                continue
            # a state repeated with the same stamp is the same news, not out of order
            if not self._fresh_stamp(stream, msg.header, now, repeat_ok=True):
                continue
            self.state, self.is_homed, self.is_busy = st, msg.is_homed, msg.is_busy
        if self._enable_requested and not self._home_sent and self.state is OperatingState.ENABLED \
                and not self.is_homed and not self.is_busy:
            self._send_state("home")
            self._home_sent = True

    def _bridge_time(self, stream: _Stream, now: float) -> float:
        """A sample's time on the bridge clock: its arrival (``now``, the read that first saw it),
        or, with clocks declared synchronised, ``now`` less its age by its ROS stamp (a stamp
        ahead of this PC's clock gives a future time, which the bridge's watchdog rejects)."""
        if not self._sync:
            return now
        return now - (time.time() - stream.last_stamp)

    def _fresh_stamp(self, stream: _Stream, header: cdr.Header, now: float, repeat_ok: bool = False) -> bool:
        """Accept a sample by its ROS stamp: not 0 (CRTK: invalid), newer than the last accepted
        one (``repeat_ok``: or equal). Counts the rejection otherwise."""
        stamp = _stamp(header)
        if stamp <= 0.0:
            self.rej.reject(stream.key, "stamp 0")
            return False
        if stamp < stream.last_stamp or (stamp == stream.last_stamp and not repeat_ok):
            self.rej.reject(stream.key, "out of order")
            return False
        stream.accepted(stamp, now)
        self.rej.good(stream.key)
        return True

    def _send_state(self, command: str) -> None:
        self._state_pub.put(cdr.StringStamped(_ros_header(), command).encode())

    def _device_state(self) -> OperatingState:
        if not self.alive and (self.settings.liveliness and (self.token_seen or self._live is not None)):
            return OperatingState.FAULT
        return self.state

    def take_notices(self) -> list[str]:
        if not self.rej.notices:      # every cycle: no allocation when there is nothing to say
            return ()
        out, self.rej.notices = self.rej.notices, []
        return out

    def _rate_problem(self, stream: _Stream, timeout_s: float) -> str | None:
        iv = stream.interval()
        need = timeout_s / 2.0
        if iv is not None and iv > need:
            return (f"stream {stream.key} arrives every {iv * 1e3:.1f} ms ({1.0 / iv:.0f} Hz); the watchdog "
                    f"({timeout_s * 1e3:.0f} ms) needs one at least every {need * 1e3:.1f} ms "
                    f"({1.0 / need:.0f} Hz): start the dVRK console with a shorter ROS period (-p 0.001) "
                    "or raise the teleop timeout")
        return None

    def _close(self) -> None:
        if self.shared is None:
            return
        for st in self._streams:
            st.close()
        for p in self._pubs:
            p.undeclare()
        if self._live is not None:
            self._live.undeclare()
        self._streams, self._pubs, self._live = [], [], None
        self.shared.release()
        self.shared = None


JAW_MARGIN_RAD = 0.3     # a jaw reading beyond jaw_range_rad by more is implausible (rejected)
JAW_STALE_S = 0.1        # a following start needs a jaw reading at most this old


@register("slave", "crtk_zenoh")
class CrtkSlave(_CrtkDevice, SlaveDevice):
    """A CRTK arm (dVRK PSM) over zenoh; see the module docstring."""

    def __init__(self, name: str, n_joints: int, settings: CrtkSlaveSettings, zenoh: ZenohSection | None,
                 clock=None, workcell_name: str = "teleop-bridge", base_dir=None, can=None):
        SlaveDevice.__init__(self, name)
        self.n_joints = int(n_joints)
        self._args = (settings, zenoh, arm_keys(settings), workcell_name, base_dir)
        self.settings, self.keys = settings, arm_keys(settings)
        self._position = np.full(self.n_joints, np.nan)
        self._velocity = np.zeros(self.n_joints)
        self._stamp = 0.0
        self._seq = 0
        self.setpoint = np.full(self.n_joints, np.nan)
        self.commands_sent = 0
        self.jaw = math.nan             # rad, the last accepted jaw/measured_js (NaN: none yet)
        self._jaw_t = -math.inf         # bridge time it was taken
        self._jaw_withheld = False      # a jaw setpoint withheld for want of a fresh reading (reported once)

    def on_configure(self) -> None:
        """Open (or share) the zenoh session and declare subscribers, publishers and the
        liveliness watch: before the runner applies the real-time settings."""
        self._open(*self._args)
        k = self.keys
        self._js = self._stream(k.measured_js)
        self._sp = self._stream(k.setpoint_js)
        self._os = self._stream(k.operating_state, STATE_QUEUE)
        self._servo = self._publisher(k.servo_jp, servo=True)
        self._state_pub = self._publisher(k.state_command, servo=False)
        self._hold = self._publisher(k.hold, servo=False)
        self._jaw = self._publisher(k.jaw_servo_jp, servo=True) if self.settings.jaw else None
        self._jaw_js = self._stream(k.jaw_measured_js) if self.settings.jaw else None
        self.jaw = math.nan
        self._jaw_follow = JawFollower(*self.settings.jaw_range_rad, self.settings.jaw_rate_rad_s)
        self._watch_liveliness()

    def on_read(self, now: float) -> SlaveSnapshot:
        self._poll_liveliness()
        self._poll_state(self._os, now)
        payload = self._js.poll_latest()
        if payload is not None:
            self._take_joints(payload, now)
        sp = self._sp.poll_latest()
        if sp is not None:
            try:
                msg = cdr.JointState.decode(sp)
                if msg.position.shape == (self.n_joints,) and np.all(np.isfinite(msg.position)):
                    self.setpoint = msg.position
            except cdr.DecodeError:
                pass
        if self._jaw_js is not None and (jp := self._jaw_js.poll_latest()) is not None:
            self._take_jaw(jp, now)
        return SlaveSnapshot(self._stamp, self._position.copy(), self._velocity.copy(), self._device_state(),
                             self.is_homed, self._seq)

    def _take_joints(self, payload: bytes, now: float) -> None:
        key = self._js.key
        try:
            msg = cdr.JointState.decode(payload)
        except cdr.DecodeError as exc:
            return self.rej.reject(key, exc.reason)
        n = self.n_joints
        if msg.position.shape != (n,):
            return self.rej.reject(key, f"{msg.position.size} positions for {n} joints")
        if msg.velocity.size not in (0, n):
            return self.rej.reject(key, f"{msg.velocity.size} velocities for {n} joints")
        if not (np.all(np.isfinite(msg.position)) and np.all(np.isfinite(msg.velocity))):
            return self.rej.reject(key, "non-finite")
        if not self._fresh_stamp(self._js, msg.header, now):
            return
        self._position = msg.position
        self._velocity = msg.velocity if msg.velocity.size else np.zeros(n)
        self._stamp = self._bridge_time(self._js, now)
        self._seq += 1

    def _take_jaw(self, payload: bytes, now: float) -> None:
        key = self._jaw_js.key
        try:
            msg = cdr.JointState.decode(payload)
        except cdr.DecodeError as exc:
            return self.rej.reject(key, exc.reason)
        if msg.position.shape != (1,):
            return self.rej.reject(key, f"{msg.position.size} positions for the jaw (1)")
        jaw = float(msg.position[0])
        if not math.isfinite(jaw):
            return self.rej.reject(key, "non-finite")
        lo, hi = self.settings.jaw_range_rad
        if not lo - JAW_MARGIN_RAD <= jaw <= hi + JAW_MARGIN_RAD:
            return self.rej.reject(key, f"jaw angle {jaw:.4g} rad outside jaw_range_rad by more than "
                                        f"{JAW_MARGIN_RAD:g} rad")
        if not self._fresh_stamp(self._jaw_js, msg.header, now):
            return
        self.jaw, self._jaw_t = jaw, now

    def on_write(self, now: float, command: SlaveCommand) -> None:
        pos = np.asarray(command.position, float)
        vel = np.asarray(command.velocity, float) if self.settings.velocity_feedforward else np.zeros(0)
        if pos.shape != (self.n_joints,) or not np.all(np.isfinite(pos)) or not np.all(np.isfinite(vel)):
            raise ValueError("servo_jp: not finite or wrong length; not sent")
        header = _ros_header()
        if self.settings.latency_probe and command.source_stamp > 0.0:
            header.frame_id = f"src {command.source_stamp:.9f}"
        self._servo.put(cdr.JointState(header, [], pos, vel).encode())
        self.commands_sent += 1
        if self._jaw is not None:
            # a following start begins from a fresh reading only (an old one may be far from the jaw)
            fresh = now - self._jaw_t <= JAW_STALE_S
            jaw = self._jaw_follow.step(command.jaw, self.jaw if fresh else math.nan, now)
            if jaw is not None:
                self._jaw.put(cdr.JointState(header, [], np.array([jaw]), np.zeros(0)).encode())
                self._jaw_withheld = False
            elif math.isfinite(command.jaw) and not self._jaw_withheld:
                self._jaw_withheld = True
                age = "none yet" if math.isnan(self.jaw) else f"the last {now - self._jaw_t:.3g} s ago"
                self.rej.notices.append(f"{self.keys.jaw_measured_js}: no jaw reading in the last {JAW_STALE_S:g} s "
                                        f"({age}): no jaw setpoint until one arrives")

    def on_request_state(self, command: str) -> None:
        if command == "enable":
            self._enable_requested, self._home_sent = True, False
            self.status = DeviceStatus()
            if self.state is OperatingState.FAULT:   # CRTK: a FAULT is left through DISABLED
                self._send_state("disable")
        elif command == "disable":
            self._enable_requested = False
            self._hold.put(cdr.Empty().encode())
        self._send_state(command)

    def not_ready(self, now: float, timeout_s: float) -> str | None:
        return self._rate_problem(self._js, timeout_s)

    def on_shutdown(self) -> None:
        self._close()


@register("master", "crtk_zenoh")
class CrtkMaster(_CrtkDevice, MasterDevice):
    """A CRTK haptic device (dVRK MTM, Phantom Omni / Touch, Force Dimension) over zenoh."""

    def __init__(self, name: str, settings: CrtkMasterSettings, zenoh: ZenohSection | None, clock=None,
                 workcell_name: str = "teleop-bridge", base_dir=None, can=None):
        MasterDevice.__init__(self, name)
        self._args = (settings, zenoh, master_keys(settings), workcell_name, base_dir)
        self.settings, self.keys = settings, master_keys(settings)
        self._position = np.full(3, np.nan)
        self._orientation = np.array([1.0, 0.0, 0.0, 0.0])
        self._stamp = 0.0
        self._seq = 0
        self._gripper = 0.0
        present = self.keys.operator_present is None   # no presence key: always present
        # buttons: [raw value, time it changed, debounced value]
        self._buttons = {"clutch": [False, -math.inf, False], "present": [present, -math.inf, present]}

    def on_configure(self) -> None:
        """As the arm's: session, subscribers, publishers, liveliness watch."""
        self._open(*self._args)
        k = self.keys
        self._cp = self._stream(k.measured_cp)
        self._grip = self._stream(k.gripper_measured_js) if self.settings.gripper else None
        self._os = self._stream(k.operating_state, STATE_QUEUE)
        self._clutch = self._stream(k.clutch, STATE_QUEUE)
        self._present = self._stream(k.operator_present, STATE_QUEUE) if k.operator_present else None
        self._wrench = self._publisher(k.servo_cf, servo=True)
        self._state_pub = self._publisher(k.state_command, servo=False)
        self._gravity = self._publisher(k.use_gravity_compensation, servo=False)
        self._watch_liveliness()

    def on_activate(self) -> None:
        self._gravity.put(cdr.Bool(bool(self.settings.gravity_compensation)).encode())

    def on_read(self, now: float) -> MasterSnapshot:
        self._poll_liveliness()
        self._poll_state(self._os, now)
        payload = self._cp.poll_latest()
        if payload is not None:
            self._take_pose(payload, now)
        if self._grip is not None:
            g = self._grip.poll_latest()
            if g is not None:
                try:
                    msg = cdr.JointState.decode(g)
                    if msg.position.size >= 1 and math.isfinite(float(msg.position[0])):
                        self._gripper = float(msg.position[0])
                except cdr.DecodeError as exc:
                    self.rej.reject(self._grip.key, exc.reason)
        self._poll_button(self._clutch, "clutch", now)
        if self._present is not None:
            self._poll_button(self._present, "present", now)
        return MasterSnapshot(self._stamp, self._position.copy(), self._orientation.copy(),
                              self._debounced("clutch", now), self._debounced("present", now), self._gripper,
                              self._device_state(), self._seq, self._cp.last_stamp if self._seq else 0.0)

    def _take_pose(self, payload: bytes, now: float) -> None:
        key = self._cp.key
        try:
            msg = cdr.PoseStamped.decode(payload)
        except cdr.DecodeError as exc:
            return self.rej.reject(key, exc.reason)
        p, q = msg.position, msg.orientation_xyzw
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            return self.rej.reject(key, "non-finite")
        n2 = float(q @ q)
        if not 0.25 <= n2 <= 4.0:
            return self.rej.reject(key, "not a quaternion")
        if not self._fresh_stamp(self._cp, msg.header, now):
            return
        self._position = np.array(p, float)
        self._orientation = np.array([q[3], q[0], q[1], q[2]]) / math.sqrt(n2)
        self._stamp = self._bridge_time(self._cp, now)
        self._seq += 1

    def _poll_button(self, stream: _Stream, name: str, now: float) -> None:
        b = self._buttons[name]
        for payload in stream.poll_all():
            try:
                msg = cdr.Joy.decode(payload)
            except cdr.DecodeError as exc:
                self.rej.reject(stream.key, exc.reason)
                continue
            i = self.settings.joy_button
            if msg.buttons.size <= i:
                self.rej.reject(stream.key, f"no button {i}")
                continue
            value = bool(msg.buttons[i])
            if value != b[0]:
                b[0], b[1] = value, now

    def _debounced(self, name: str, now: float) -> bool:
        b = self._buttons[name]
        if b[0] != b[2] and now - b[1] >= self.settings.debounce_s:
            b[2] = b[0]
        return b[2]

    def on_write(self, now: float, command: MasterCommand) -> None:
        f = np.asarray(command.force, float)
        t = np.asarray(command.torque, float)
        if f.shape != (3,) or t.shape != (3,) or not (np.all(np.isfinite(f)) and np.all(np.isfinite(t))):
            raise ValueError("servo_cf: not finite or wrong shape; not sent")
        if self.settings.wrench == "spatial":   # the bridge's wrench is in the body frame
            from controllers.quaternion import to_matrix

            R = to_matrix(self._orientation)
            f, t = R @ f, R @ t
        self._wrench.put(cdr.WrenchStamped(_ros_header(), f, t).encode())

    def on_request_state(self, command: str) -> None:
        if command == "enable":
            self._enable_requested, self._home_sent = True, False
            self.status = DeviceStatus()
            if self.state is OperatingState.FAULT:
                self._send_state("disable")
        elif command == "disable":
            self._enable_requested = False
            self._wrench.put(cdr.WrenchStamped(_ros_header(), np.zeros(3), np.zeros(3)).encode())
        self._send_state(command)

    def not_ready(self, now: float, timeout_s: float) -> str | None:
        return self._rate_problem(self._cp, timeout_s)

    def on_shutdown(self) -> None:
        self._close()
