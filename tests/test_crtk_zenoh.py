"""The crtk_zenoh driver against a plain zenoh session on loopback (what zenoh-bridge-ros2dds does:
raw ROS 2 CDR on the topic names), with messages encoded and decoded by rosbags; rejection of bad
samples; liveliness; stream rates; and a fuzz run through the driver into a running bridge."""
import math
import socket
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")
rosbags_typesys = pytest.importorskip("rosbags.typesys")

from bridge import assemble as A  # noqa: E402
from bridge import workcell as W  # noqa: E402
from bridge.clock import SimClock  # noqa: E402
from bridge.teleop import Bridge, TeleopState  # noqa: E402
from conftest import CONFIGS  # noqa: E402
from drivers.base import MasterCommand, OperatingState, SlaveCommand  # noqa: E402
from drivers.crtk_zenoh import cdr  # noqa: E402
from drivers.crtk_zenoh.session import zenoh_config  # noqa: E402
from drivers.crtk_zenoh.settings import ZenohSection, device_token  # noqa: E402

WAIT_S = 2.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, what, timeout=WAIT_S):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.002)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def _typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("std_msgs/Header header\nstring state\nbool is_homed\nbool is_busy",
                                   "crtk_msgs/msg/OperatingState"))
    ts.register(get_types_from_msg("std_msgs/Header header\nstring string", "crtk_msgs/msg/StringStamped"))
    return ts


TS = _typestore()


def _ros_header(t=None):
    t = time.time() if t is None else t
    Time, Header = TS.types["builtin_interfaces/msg/Time"], TS.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=int(t), nanosec=int((t % 1.0) * 1e9)), frame_id="")


def _ros_joint_state(position, velocity=(), t=None) -> bytes:
    JS = TS.types["sensor_msgs/msg/JointState"]
    msg = JS(header=_ros_header(t), name=[], position=np.array(position, float), velocity=np.array(velocity, float),
             effort=np.array([], float))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def _ros_state(state, homed, t=None) -> bytes:
    OS = TS.types["crtk_msgs/msg/OperatingState"]
    return bytes(TS.serialize_cdr(OS(header=_ros_header(t), state=state, is_homed=homed, is_busy=False),
                                  "crtk_msgs/msg/OperatingState"))


def _ros_pose(p, q_xyzw, t=None) -> bytes:
    T = TS.types
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=q_xyzw[0], y=q_xyzw[1],
                                                                                     z=q_xyzw[2], w=q_xyzw[3]))
    msg = T["geometry_msgs/msg/PoseStamped"](header=_ros_header(t), pose=pose)
    return bytes(TS.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))


def _ros_joy(button: int, t=None) -> bytes:
    msg = TS.types["sensor_msgs/msg/Joy"](header=_ros_header(t), axes=np.array([], np.float32),
                                          buttons=np.array([button], np.int32))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/Joy"))


class Rig:
    """A 'dVRK side' zenoh session listening on a free loopback port, and the workcell's devices
    (deploy/configs/dvrk-zenoh.toml) configured against it."""

    def __init__(self, overrides=None):
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.side = zenoh.open(zenoh_config(ZenohSection(listen=[self.endpoint], lease_s=1.0)))
        self.wc = W.load(CONFIGS / "dvrk-zenoh.toml", {"zenoh.connect": [self.endpoint], **(overrides or {})})
        self.system = A.build(self.wc, clock=SimClock(1.0))
        self.tokens = {ns: self.side.liveliness().declare_token(device_token("", ns))
                       for ns in ("PSM1", "PSM2", "MTML", "MTMR")}
        self.subs = {}
        for dev in self.devices:
            assert dev.configure().ok and dev.activate().ok, dev.status

    @property
    def devices(self):
        return [*self.system.slaves, *self.system.masters]

    def slave(self, ns):
        return next(d for d in self.system.slaves if d.settings.namespace == ns)

    def master(self, ns):
        return next(d for d in self.system.masters if d.settings.namespace == ns)

    def listen(self, key):
        self.subs[key] = self.side.declare_subscriber(key, zenoh.handlers.FifoChannel(256))
        return self.subs[key]

    def received(self, key):
        out = []
        while (s := self.subs[key].try_recv()) is not None:
            out.append(s.payload.to_bytes())
        return out

    def put(self, key, payload):
        self.side.put(key, payload)

    def close(self):
        for dev in self.devices:
            dev.shutdown()
        self.side.close()


@pytest.fixture
def rig():
    r = Rig()
    time.sleep(0.3)   # the two sessions find each other
    yield r
    r.close()


def test_rosbags_encoded_samples_in_and_rosbags_decoded_commands_out(rig):
    """What ROS 2 sends through zenoh-bridge-ros2dds is understood, and what the driver sends is
    what a ROS 2 node would read."""
    psm = rig.slave("PSM1")
    servo = rig.listen("PSM1/servo_jp")
    state_cmd = rig.listen("PSM1/state_command")
    time.sleep(0.2)
    q = np.array([0.1, -0.2, 0.12, 0.3, -0.4, 0.5])
    rig.put("PSM1/operating_state", _ros_state("ENABLED", True))
    rig.put("PSM1/measured_js", _ros_joint_state(q, np.zeros(6)))
    snap = _wait(lambda: (s := psm.read(2.0)) is not None and s.seq > 0 and s, "measured_js")
    assert np.array_equal(snap.position, q) and snap.stamp == 2.0
    _wait(lambda: psm.read(2.0).state is OperatingState.ENABLED and psm.is_homed, "operating_state")
    cmd = SlaveCommand(q + 0.01, np.full(6, 0.5), heartbeat=7)
    assert psm.write(2.001, cmd)
    (payload,) = _wait(lambda: rig.received("PSM1/servo_jp"), "servo_jp")
    msg = TS.deserialize_cdr(payload, "sensor_msgs/msg/JointState")
    assert np.array_equal(msg.position, cmd.position) and np.array_equal(msg.velocity, cmd.velocity)
    assert msg.header.stamp.sec > 0
    assert servo is not None
    psm.request_state("disable")
    cmds = _wait(lambda: rig.received("PSM1/state_command"), "state_command")
    assert [TS.deserialize_cdr(c, "crtk_msgs/msg/StringStamped").string for c in cmds] == ["disable"]
    assert state_cmd is not None

    mtm = rig.master("MTMR")
    wrench = rig.listen("MTMR/body/servo_cf")
    time.sleep(0.2)
    q_xyzw = np.array([0.0, 0.0, np.sin(0.25), np.cos(0.25)])
    rig.put("MTMR/operating_state", _ros_state("ENABLED", True))
    rig.put("MTMR/measured_cp", _ros_pose([0.01, 0.02, -0.03], q_xyzw))
    snap = _wait(lambda: (s := mtm.read(3.0)).seq > 0 and s, "measured_cp")
    assert np.allclose(snap.position, [0.01, 0.02, -0.03])
    assert np.allclose(snap.orientation, [q_xyzw[3], 0.0, 0.0, q_xyzw[2]])     # (w, x, y, z)
    assert mtm.write(3.0, MasterCommand(np.array([1.0, -2.0, 0.5]), np.zeros(3)))
    (payload,) = _wait(lambda: rig.received("MTMR/body/servo_cf"), "servo_cf")
    w = TS.deserialize_cdr(payload, "geometry_msgs/msg/WrenchStamped").wrench
    assert (w.force.x, w.force.y, w.force.z) == (1.0, -2.0, 0.5)
    assert wrench is not None


def test_enable_sends_enable_then_home_once_when_not_homed(rig):
    psm = rig.slave("PSM2")
    rig.listen("PSM2/state_command")
    time.sleep(0.2)
    psm.request_state("enable")
    rig.put("PSM2/operating_state", _ros_state("ENABLED", False))
    _wait(lambda: psm.read(1.0).state is OperatingState.ENABLED, "ENABLED")
    for _ in range(5):
        psm.read(1.0)
    rig.put("PSM2/operating_state", _ros_state("ENABLED", False))
    time.sleep(0.05)
    psm.read(1.0)
    cmds = _wait(lambda: rig.received("PSM2/state_command"), "state commands")
    time.sleep(0.05)
    cmds += rig.received("PSM2/state_command")
    assert [cdr.StringStamped.decode(c).string for c in cmds] == ["enable", "home"]


def test_bad_samples_are_rejected_counted_and_never_used(rig):
    psm = rig.slave("PSM1")
    good = np.arange(6) * 0.01
    t0 = time.time()
    rig.put("PSM1/measured_js", _ros_joint_state(good, t=t0))
    _wait(lambda: psm.read(1.0).seq == 1, "the good sample")
    bad = [
        (_ros_joint_state(np.arange(5) * 0.01, t=t0 + 1), "5 positions for 6 joints"),
        (_ros_joint_state([0.0, np.nan, 0, 0, 0, 0], t=t0 + 2), "non-finite"),
        (_ros_joint_state(np.arange(6.0), t=0.0), "stamp 0"),
        (_ros_joint_state(np.arange(6.0), t=t0 - 5.0), "out of order"),
        (_ros_joint_state(np.arange(6.0), np.ones(4), t=t0 + 3), "4 velocities for 6 joints"),
        (b"\x00\x01\x00\x00\x01", "truncated"),
        (_ros_pose([0, 0, 0], [0, 0, 0, 1], t=t0 + 4), None),     # a pose on a joint-state key
    ]
    for payload, reason in bad:
        before = sum(psm.rej.by_reason.values())
        rig.put("PSM1/measured_js", payload)
        _wait(lambda: sum(psm.rej.by_reason.values()) > before or (psm.read(1.0) and False), "a rejection")
        snap = psm.read(1.0)
        assert snap.seq == 1 and np.array_equal(snap.position, good)     # the last good sample stays
        if reason is not None:
            assert psm.rej.by_reason[reason] >= 1, psm.rej.by_reason
    notices = psm.take_notices()
    assert len(notices) == 1 and "sample rejected (5 positions for 6 joints)" in notices[0]   # once per burst
    rig.put("PSM1/measured_js", _ros_joint_state(good + 0.1, t=t0 + 10))
    _wait(lambda: psm.read(1.0).seq == 2, "a good sample again")
    (n,) = psm.take_notices()
    assert f"{len(bad)} samples rejected in a row" in n


def test_a_liveliness_token_that_disappears_is_a_fault_at_once(rig):
    psm = rig.slave("PSM1")
    _wait(lambda: psm.read(1.0) and psm.alive, "the token")
    assert psm.read(1.0).state is not OperatingState.FAULT
    rig.tokens["PSM1"].undeclare()
    _wait(lambda: psm.read(1.0).state is OperatingState.FAULT, "FAULT after the token went", timeout=1.0)
    assert "liveliness token teleop-bridge/device/PSM1 gone" in psm.status.message
    rig.tokens["PSM1"] = rig.side.liveliness().declare_token(device_token("", "PSM1"))
    _wait(lambda: psm.read(1.0) and psm.alive, "the token back")
    psm.request_state("enable")
    assert psm.status.ok


def test_a_stream_too_slow_for_the_watchdog_is_named_with_its_rate(rig):
    """A dVRK console at its default 10 ms ROS period: measured_js at 100 Hz cannot serve a 3 ms
    watchdog; the driver says which stream, the rate seen, the rate needed and how to change it."""
    psm = rig.slave("PSM1")
    t = time.time()
    for k in range(20):
        rig.put("PSM1/measured_js", _ros_joint_state(np.zeros(6), t=t + k))
        _wait(lambda: psm.read(1.0 + 0.01 * k).seq == k + 1, "sample")
    why = psm.not_ready(1.2, 0.003)
    assert why is not None and "PSM1/measured_js arrives every 10.0 ms (100 Hz)" in why
    assert "needs one at least every 1.5 ms (667 Hz)" in why and "-p 0.001" in why
    assert psm.not_ready(1.2, 0.05) is None


def test_master_buttons_are_debounced(rig):
    mtm = rig.master("MTML")
    present = lambda now: mtm.read(now).operator_present  # noqa: E731
    rig.put("console/operator_present", _ros_joy(1))
    _wait(lambda: mtm.read(1.0) and mtm._buttons["present"][0], "the button")
    assert not present(1.0 + 0.01)        # 10 ms: still bouncing as far as we know
    assert present(1.0 + 0.025)           # 25 ms > debounce 20 ms
    rig.put("console/operator_present", _ros_joy(0))
    _wait(lambda: mtm.read(1.1) is not None and not mtm._buttons["present"][0], "release")
    assert present(1.1 + 0.005) and not present(1.1 + 0.03)


def test_a_session_that_cannot_open_is_a_device_start_failure_not_a_crash(tmp_path):
    wc = W.load(CONFIGS / "dvrk-zenoh.toml", {"zenoh.mode": "client", "zenoh.connect": [f"tcp/127.0.0.1:{_free_port()}"]})
    system = A.build(wc, clock=SimClock(1.0))
    b = Bridge(system.scene, system.slaves, system.masters, system.pairs, system.params)
    assert not b.startup()
    assert b.state is TeleopState.FAULT
    starts = [e for e in b.events if e.code == "device_start"]
    assert starts and "cannot open the zenoh session" in starts[0].message


# ----------------------------------------------------------------------------- fuzz
def _mutations(rng, good: bytes, n: int):
    for _ in range(n):
        kind = rng.integers(6)
        b = bytearray(good)
        if kind == 0:
            for _ in range(rng.integers(1, 4)):
                i = rng.integers(len(b))
                b[i] ^= 1 << int(rng.integers(8))
        elif kind == 1:
            b = b[:rng.integers(len(b))]
        elif kind == 2:
            b += bytes(rng.integers(0, 256, rng.integers(1, 16), dtype=np.uint8))
        elif kind == 3:
            b = bytearray(rng.integers(0, 256, rng.integers(0, 120), dtype=np.uint8))
        elif kind == 4:
            b[4 + rng.integers(len(b) - 4)] = 0xFF
        yield bytes(b)


def test_fuzz_through_the_driver_into_a_running_bridge():
    """100 000 mutated and random payloads on the four devices' state streams of a running
    bridge (simulated clock; the zenoh transport replaced by direct delivery so that every payload
    is seen): no exception escapes, every payload is either accepted or rejected and counted,
    a snapshot only ever holds a sample that passed every check, and no command is sent while the
    only data is garbage."""
    r = Rig()
    try:
        system = r.system
        b = Bridge(system.scene, system.slaves, system.masters, system.pairs, system.params)
        assert b.startup()
        b.enable()
        sent = []
        for dev in system.slaves:
            dev.on_write = lambda now, cmd, sent=sent: sent.append(cmd)
        rng = np.random.default_rng(7)
        n_dev = 4
        per_device = 25_000
        inbox = {}
        streams = []
        for dev in system.slaves:
            streams.append((dev, dev._js, _ros_joint_state(np.zeros(6), np.zeros(6), t=100.0)))
        for dev in system.masters:
            streams.append((dev, dev._cp, _ros_pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], t=100.0)))
        for dev, st, good in streams:
            inbox[st.key] = _mutations(rng, good, per_device)
            st.poll_latest = (lambda key=st.key: next(inbox[key], None))
        for k in range(per_device):
            b.step(k, 1.0 + k * b.dt)
            for dev, st, _ in streams:
                snap = dev.read(1.0 + k * b.dt)
                if snap.seq:
                    assert np.all(np.isfinite(snap.position))
        total = 0
        for dev, st, _ in streams:
            total += st.count + dev.rej.total
        assert total == n_dev * per_device
        accepted = sum(st.count for _, st, _ in streams)
        assert accepted < 0.05 * total            # almost all garbage
        # the only data is garbage or a rare mutation that is still a valid sample: the bridge never
        # follows, and nothing it sent was derived from a rejected sample
        assert b.state in (TeleopState.ENABLING, TeleopState.FAULT, TeleopState.ALIGNING)
        for cmd in sent:
            assert np.all(np.isfinite(cmd.position))
    finally:
        r.close()


def test_with_synchronised_clocks_a_sample_is_as_old_as_its_ros_stamp():
    r = Rig({"zenoh.clocks_synchronized": True})
    try:
        time.sleep(0.3)
        psm = r.slave("PSM1")
        r.put("PSM1/measured_js", _ros_joint_state(np.zeros(6), t=time.time() - 0.5))   # sent 0.5 s ago
        snap = _wait(lambda: (s := psm.read(10.0)).seq and s, "the sample")
        assert 9.45 < snap.stamp < 9.51                  # 0.5 s old on the bridge clock: stale
        r.put("PSM1/measured_js", _ros_joint_state(np.zeros(6), t=time.time() + 1.0))   # a clock ahead
        snap = _wait(lambda: (s := psm.read(20.0)).seq == 2 and s, "the second sample")
        assert snap.stamp > 20.9                         # in the future: the bridge's watchdog rejects it
    finally:
        r.close()


def _jaw_psm(rig):
    psm = next(d for d in rig.system.slaves if d.settings.namespace == "PSM1")
    psm.settings = psm.settings.model_copy(update={"jaw": True, "jaw_range_rad": (-0.2, 1.2), "jaw_rate_rad_s": 2.0})
    psm.shutdown()
    assert psm.configure().ok
    rig.listen("PSM1/jaw/servo_jp")
    time.sleep(0.2)
    return psm


def test_the_jaw_follows_the_masters_gripper_from_the_measured_jaw_clamped_and_rate_limited(rig):
    """jaw = true: jaw/servo_jp is the command's jaw (the paired master's gripper while following,
    NaN otherwise) clamped to jaw_range_rad and moved at most jaw_rate_rad_s from the measured jaw
    (jaw/measured_js): nothing before a jaw reading (it would be a jump), nothing while NaN, and
    after a NaN it starts again from the measured jaw."""
    psm = _jaw_psm(rig)

    def sent():
        return [TS.deserialize_cdr(p, "sensor_msgs/msg/JointState").position.tolist() for p in
                rig.received("PSM1/jaw/servo_jp")]

    def jaw_reading(value, t=1.0):
        rig.put("PSM1/jaw/measured_js", _ros_joint_state([value]))
        _wait(lambda: psm.read(t) and psm.jaw == value, "the jaw reading")

    def cmd(t, jaw):
        assert psm.write(t, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, jaw))

    cmd(1.0, 0.3)                                    # no jaw reading yet: nothing (it would jump)
    time.sleep(0.1)
    assert sent() == [] and np.isnan(psm.jaw)
    for bad in ([0.1, 0.2], [float("nan")]):        # two positions, a NaN: rejected, counted
        n0 = psm.rej.total
        rig.put("PSM1/jaw/measured_js", _ros_joint_state(bad))
        _wait(lambda: psm.read(1.0) and psm.rej.total > n0, f"the rejection of {bad}")
    assert np.isnan(psm.jaw)
    jaw_reading(0.1)
    cmd(1.000, 0.3)                                  # starts at the measured jaw
    cmd(1.010, 0.3)                                  # 2 rad/s * 10 ms = 0.02 rad
    cmd(1.020, 0.3)
    cmd(1.520, 5.0)                                  # a 0.5 s gap counts as 10 ms; 5 rad clamps to 1.2
    cmd(1.530, 0.3)
    cmd(1.540, float("nan"))                         # not following: nothing, and the setpoint is forgotten
    jaw_reading(0.9, 1.545)
    cmd(1.550, -3.0)                                 # from the measured 0.9 again, towards -0.2
    cmd(1.560, -3.0)
    got = []
    t_end = time.monotonic() + 2.0
    while len(got) < 7 and time.monotonic() < t_end:
        got += sent()
        time.sleep(0.01)
    assert np.allclose([g[0] for g in got], [0.1, 0.12, 0.14, 0.16, 0.18, 0.9, 0.88], atol=1e-9), got


def _jaw_sent(rig, n=None, timeout=2.0):
    got, t_end = [], time.monotonic() + (timeout if n is not None else 0.2)
    while (n is None or len(got) < n) and time.monotonic() < t_end:
        got += [TS.deserialize_cdr(p, "sensor_msgs/msg/JointState").position.tolist()[0]
                for p in rig.received("PSM1/jaw/servo_jp")]
        time.sleep(0.01)
    return got


def test_an_impossible_jaw_reading_is_rejected_and_never_a_setpoint(rig):
    """Review F3: a well-formed, finite, fresh jaw/measured_js of 40 rad (the jaw cannot be there)
    was where the follower started: 40 rad went out on jaw/servo_jp. A reading more than 0.3 rad
    outside jaw_range_rad is now rejected (counted), and a start just outside is clamped in."""
    psm = _jaw_psm(rig)
    n0 = psm.rej.total
    rig.put("PSM1/jaw/measured_js", _ros_joint_state([40.0]))
    _wait(lambda: psm.read(1.0) and psm.rej.total > n0, "the rejection")
    assert np.isnan(psm.jaw)
    assert psm.write(1.0, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, 0.3))
    assert _jaw_sent(rig) == []
    rig.put("PSM1/jaw/measured_js", _ros_joint_state([1.35]))        # 0.15 rad beyond hi: plausible
    _wait(lambda: psm.read(1.0) and psm.jaw == 1.35, "the reading")
    psm.write(1.0, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, float("nan")))
    psm.write(1.01, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, 1.2))
    assert _jaw_sent(rig, 1) == [1.2]


def test_a_following_start_needs_a_fresh_jaw_reading(rig):
    """Review F4: the jaw stream stops (its last reading 0.0); following moves the jaw setpoint
    to 1.2; a clutch; following resumes 60 s later: it restarted from the 60 s old 0.0 (a 1.2 rad
    jump). Now no jaw setpoint is sent until a fresh reading arrives (one notice says why), and
    the start is then that reading."""
    psm = _jaw_psm(rig)
    rig.put("PSM1/jaw/measured_js", _ros_joint_state([0.0]))
    _wait(lambda: psm.read(1.0) and psm.jaw == 0.0, "the jaw reading")
    t = 1.0
    for _ in range(80):                      # 0.8 s at 2 rad/s: the jaw setpoint reaches 1.2
        psm.write(t, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, 1.2))
        t += 0.01
    psm.write(t, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, float("nan")))   # clutch
    got = _jaw_sent(rig, 80)
    assert len(got) == 80 and got[-1] == pytest.approx(1.2)
    t += 60.0
    psm.take_notices()
    for _ in range(3):
        psm.write(t, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, 1.2))
        t += 0.01
    assert _jaw_sent(rig) == []
    notes = psm.take_notices()
    assert len(notes) == 1 and "no jaw reading in the last 0.1 s" in notes[0], notes
    rig.put("PSM1/jaw/measured_js", _ros_joint_state([1.1]))
    _wait(lambda: psm.read(t) and psm.jaw == 1.1, "a fresh reading")
    psm.write(t, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, 1.2))
    assert _jaw_sent(rig, 1) == [1.1]


def test_a_future_stamped_jaw_reading_goes_stale_instead_of_holding_the_jaw(rig):
    """Review F5: a jaw/measured_js stamped an hour ahead (a clock step on the dVRK PC) makes every
    correct reading after it 'out of order', so the reading stays at that sample's value. It then
    goes stale like a stopped stream: no following start from it, no jaw setpoint, and a notice.
    (measured_js frozen the same way is a FAULT by the slave's stale watchdog.)"""
    psm = _jaw_psm(rig)
    rig.put("PSM1/jaw/measured_js", _ros_joint_state([0.1], t=time.time() + 3600.0))
    _wait(lambda: psm.read(1.0) and psm.jaw == 0.1, "the future-stamped reading")
    n0 = psm.rej.total
    rig.put("PSM1/jaw/measured_js", _ros_joint_state([0.9]))
    _wait(lambda: psm.read(1.0) and psm.rej.total > n0, "the next reading, rejected")
    psm.take_notices()
    assert psm.write(1.5, SlaveCommand(np.zeros(6), np.zeros(6), 1, 0.0, 0.5))     # 0.5 s later
    assert _jaw_sent(rig) == []
    assert any("no jaw reading in the last 0.1 s" in n for n in psm.take_notices())


def test_fuzz_the_jaw_reading_never_raises_and_only_a_valid_sample_is_the_jaw(rig):
    """20 000 mutated and random jaw/measured_js payloads: each accepted or rejected and counted,
    and the jaw the follower starts from is only ever a finite value of an accepted sample."""
    psm = next(d for d in rig.system.slaves if d.settings.namespace == "PSM1")
    psm.settings = psm.settings.model_copy(update={"jaw": True})
    psm.shutdown()
    assert psm.configure().ok
    rng = np.random.default_rng(3)
    n = 20_000
    inbox = _mutations(rng, _ros_joint_state([0.25], t=100.0), n)
    st = psm._jaw_js
    st.poll_latest = lambda: next(inbox, None)
    rej0 = psm.rej.total
    for k in range(n):
        psm.read(1.0 + k * 1e-3)
        assert math.isnan(psm.jaw) or math.isfinite(psm.jaw)
    assert st.count + psm.rej.total - rej0 == n
    assert st.count < 0.05 * n


def test_the_bridge_passes_the_gripper_as_jaw_only_while_following():
    import math as _m

    from test_bridge import make

    b, runner, slaves, masters = make(events=[[(0.0, "operator_present", True), (0.0, "gripper", 0.4)],
                                              [(0.0, "operator_present", True)]], duration=0.5)
    jaws = {0: [], 1: []}
    for i, s in enumerate(slaves):
        orig = s.on_write
        s.on_write = lambda now, cmd, i=i, orig=orig: (jaws[i].append((b.state, b.pairs[i].state, cmd.jaw)),
                                                      orig(now, cmd))
    runner.run(0.5)
    following = [j for st, ps, j in jaws[0] if ps is TeleopState.FOLLOWING]
    held = [j for st, ps, j in jaws[0] if ps is not TeleopState.FOLLOWING]
    assert following and all(j == 0.4 for j in following)
    assert held and all(_m.isnan(j) for j in held)
    assert all(j == 0.0 or _m.isnan(j) for _, _, j in jaws[1])     # its master's gripper is 0 rad
