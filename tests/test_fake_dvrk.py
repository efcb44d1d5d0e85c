"""`teleop-bridge sim-dvrk` (sim_backends/fake_dvrk.py), the fake dVRK, seen from a plain zenoh
session the way a bridge sees a dVRK: keys, CDR payloads, liveliness tokens, the CRTK state
machine, the servo and spring models, fault injection, kill and SIGTERM.

Loopback only: the fake listens on tcp/127.0.0.1 at a free port, the test session connects to it,
multicast scouting is off on both sides. Every wait has a timeout. The workcell is a copy of
deploy/configs/dvrk-zenoh.toml with that endpoint; in it MTMR's operator does not press into the
board and the hands have no tremor (so that a handle moves by exactly R F / k).
"""
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from bridge import cli
from conftest import shipped_variant, wait_for_process
from drivers.crtk_zenoh import cdr
from sim_backends.fake_dvrk import CrtkState, Injection, JointStateTemplate, parse_injection

zenoh = pytest.importorskip("zenoh")

REPO = pathlib.Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 60.0      # imports, the scene's IK and the session, on a loaded 2-core VM
K_HAND = 300.0              # [sim] hand_stiffness of dvrk-zenoh.toml, N/m
DEVICES = {"PSM1", "PSM2", "MTML", "MTMR"}
TOKEN = "teleop-bridge/device/"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _workcell(tmp_path, port: int) -> pathlib.Path:
    return shipped_variant(tmp_path, "dvrk-zenoh", {
        'connect = ["tcp/127.0.0.1:7447"]': f'connect = ["tcp/127.0.0.1:{port}"]',
        "press_s = 2.0": "press_s = 0.0",
        "tremor_rms_m = 0.0003": "tremor_rms_m = 0.0"})


def _client(port: int):
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(c)


def _header() -> cdr.Header:
    t = time.time()
    return cdr.Header(cdr.Time(int(t), int((t % 1.0) * 1e9)), "")


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


class Fake:
    """`teleop-bridge sim-dvrk` in a subprocess (stderr to a file) and a zenoh session on it."""

    def __init__(self, tmp_path, *extra: str, cfg: pathlib.Path | None = None, port: int | None = None):
        self.port = _free_port() if port is None else port
        self.cfg = _workcell(tmp_path, self.port) if cfg is None else cfg
        self.stats_path = tmp_path / "stats.json"
        self.err_path = tmp_path / "stderr.txt"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
        with self.err_path.open("w") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "sim-dvrk", "--config", str(self.cfg),
                                          "--stats", str(self.stats_path), *extra],
                                         stdout=subprocess.DEVNULL, stderr=err, cwd=tmp_path, env=env)
        self.z = None
        self._subs = {}
        try:
            self.wait_for(lambda: "sim-dvrk: serving " in self.stderr, START_TIMEOUT_S, "the 'serving' line")
            self.z = _client(self.port)
        except BaseException:
            self.close()
            raise

    @property
    def stderr(self) -> str:
        return self.err_path.read_text()

    def wait_for(self, pred, timeout: float, what: str, poll: float = 0.002):
        return wait_for_process(self.proc, pred, timeout, what, lambda: self.stderr, "sim-dvrk", poll)

    def sub(self, key: str, depth: int = 4096):
        if key not in self._subs:
            self._subs[key] = self.z.declare_subscriber(key, zenoh.handlers.RingChannel(depth))
        return self._subs[key]

    def drain(self, key: str, typ) -> list:
        out, sub = [], self.sub(key)
        while (s := sub.try_recv()) is not None:
            out.append(typ.decode(s.payload.to_bytes()))
        return out

    def next(self, key: str, typ, pred=lambda m: True, timeout: float = 3.0, what: str = "", fresh: bool = True):
        """The first sample of ``key`` that satisfies ``pred``: published from now on (``fresh``:
        what is waiting is dropped first), or also among those waiting."""
        got = []
        if fresh:
            self.drain(key, typ)

        def find():
            for m in self.drain(key, typ):
                if pred(m):
                    got.append(m)
                    return True
            return False
        self.wait_for(find, timeout, what or f"a sample on {key}")
        return got[0]

    def put(self, key: str, msg) -> None:
        self.z.put(key, msg.encode() if hasattr(msg, "encode") and not isinstance(msg, str) else msg)

    def command(self, ns: str, *commands: str) -> None:
        """Send state commands; the states published before them are dropped (``state`` waits
        for one published after)."""
        self.drain(f"{ns}/operating_state", cdr.OperatingState)
        for c in commands:
            self.put(f"{ns}/state_command", cdr.StringStamped(_header(), c))

    def state(self, ns: str, pred, timeout: float = 3.0, what: str = "") -> cdr.OperatingState:
        return self.next(f"{ns}/operating_state", cdr.OperatingState, pred, timeout, what or f"{ns} state",
                         fresh=False)

    def stop(self, sig=signal.SIGTERM, timeout: float = 10.0) -> tuple[int, float]:
        t = time.monotonic()
        self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.close()
            pytest.fail(f"sim-dvrk did not exit within {timeout} s of {sig!r}:\n{self.stderr}")
        return rc, time.monotonic() - t

    def close(self) -> None:
        if self.z is not None:
            for s in self._subs.values():
                s.undeclare()
            self._subs.clear()
            self.z.close()
            self.z = None
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    f = Fake(tmp_path_factory.mktemp("sim-dvrk"))
    yield f
    f.close()


def _tokens(z) -> set[str]:
    replies = z.liveliness().get(TOKEN + "*", timeout=1.0)
    return {str(r.ok.key_expr)[len(TOKEN):] for r in replies if r.ok is not None}


def _servo(fake, ns: str, target: np.ndarray, seconds: float) -> float:
    """Stream servo_jp ``target`` at about 1 kHz for ``seconds``; the stamp of the last one."""
    t_end = time.monotonic() + seconds
    while True:
        h = _header()
        fake.put(f"{ns}/servo_jp", cdr.JointState(h, [], target, np.zeros(target.size)))
        if time.monotonic() >= t_end:
            return _stamp(cdr.JointState(h))
        time.sleep(0.001)


# ------------------------------------------------------------------------------ one fake process
@pytest.mark.parametrize("frame_id, stamp, source", [
    ("src 1765432100.123456789", 1765432100.5, 1765432100.123456789), ("", 12.25, 0.0), ("src nan", 3.0, 0.0),
    ("src -1", 3.0, 0.0), ("base", 7.0, 0.0), ("src 5", 7.0, 5.0)])
def test_the_delivery_probe_reads_the_header_stamps_of_a_ros_joint_state(frame_id, stamp, source):
    """header_stamps (the fake's delivery-time probe) against a rosbags-encoded JointState."""
    from rosbags.typesys import Stores, get_typestore

    from sim_backends.fake_dvrk import header_stamps

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T, H = ts.types["sensor_msgs/msg/JointState"], ts.types["std_msgs/msg/Header"]
    sec = int(stamp)
    msg = T(header=H(stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9)),
                     frame_id=frame_id), name=["a"], position=np.array([1.0]), velocity=np.array([], float),
            effort=np.array([], float))
    got = header_stamps(bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/JointState")))
    assert got[0] == pytest.approx(stamp, abs=1e-9) and got[1] == pytest.approx(source, abs=1e-9)
    with pytest.raises(Exception):
        header_stamps(b"\x00\x01\x00\x00garbage")


def test_a_liveliness_token_per_device(fake):
    found = fake.wait_for(lambda: _tokens(fake.z) >= DEVICES and _tokens(fake.z), 10.0, "the four tokens")
    assert found == DEVICES


def test_measured_js_arrives_at_the_ros_period(fake):
    fake.next("PSM2/measured_js", cdr.JointState, timeout=5.0)       # the subscription is in place
    fake.drain("PSM2/measured_js", cdr.JointState)
    time.sleep(0.5)
    msgs = fake.drain("PSM2/measured_js", cdr.JointState)
    stamps = np.array([_stamp(m) for m in msgs])
    dt = np.diff(stamps)
    print(f"\nPSM2/measured_js: {len(msgs)} samples in 0.5 s; stamp interval median {1e3 * np.median(dt):.3f} ms, "
          f"p99 {1e3 * np.percentile(dt, 99):.3f} ms, max {1e3 * dt.max():.3f} ms")
    assert 250 <= len(msgs) <= 560                     # 1 kHz, and a loaded VM may skip slots
    # on the ROS period's grid: not faster than it in the median (one late publish followed by an
    # on-time one makes a short interval), most slots served (a loaded VM skips some; the sample
    # count above bounds it from both sides). Not a timing test.
    assert 0.9e-3 <= np.median(dt) <= 3e-3
    assert np.all(dt > 0)                              # every sample newer than the one before
    for m in msgs:
        assert m.position.size == 6 and m.velocity.size == 6 and np.isfinite(m.position).all()
        assert m.header.stamp.sec > 0
        assert m.name[0] == "outer_yaw"
    assert abs(stamps[-1] - time.time()) < 1.0         # the process's clock time


def test_enable_and_home(fake):
    s = fake.state("PSM1", lambda m: True, what="PSM1's operating_state (10 Hz)")
    assert (s.state, s.is_homed, s.is_busy) == ("DISABLED", False, False)
    fake.command("PSM1", "enable")
    fake.state("PSM1", lambda m: m.state == "ENABLED" and not m.is_homed, what="PSM1 ENABLED, not homed")
    fake.command("PSM1", "home")
    busy = fake.state("PSM1", lambda m: m.is_busy, what="PSM1 busy homing")
    done = fake.state("PSM1", lambda m: m.is_homed and not m.is_busy, what="PSM1 homed")
    assert done.state == "ENABLED"
    assert 0.05 <= _stamp(done) - _stamp(busy) <= 0.5  # homing takes about 0.1 s


def test_servo_jp_moves_measured_js_to_the_setpoint(fake):
    q0 = fake.next("PSM1/measured_js", cdr.JointState).position
    target = q0 + np.array([0.05, -0.03, 0.01, 0.0, 0.0, 0.0])
    for attempt in range(3):
        _servo(fake, "PSM1", target, 0.4)
        q = fake.next("PSM1/measured_js", cdr.JointState).position      # before the watchdog trips
        sp = fake.next("PSM1/setpoint_js", cdr.JointState).position
        if np.abs(q - target).max() < 1e-4 or attempt == 2:
            break
        # a pause of this process longer than 30 ms between two sends tripped the watchdog: again
        fake.command("PSM1", "disable", "enable")
        fake.state("PSM1", lambda m: m.state == "ENABLED")
    moved = q - q0
    print(f"\nPSM1 moved {moved[:3]} towards the servo_jp step {target[:3] - q0[:3]} in 0.4 s")
    # 30 Hz critically damped servo: after 0.4 s within an encoder step of the setpoint
    assert np.abs(q - target).max() < 1e-4, (q, target)
    np.testing.assert_allclose(sp, target, atol=1e-4)


def test_no_servo_jp_for_50_ms_is_a_fault(fake):
    fake.command("PSM1", "disable", "enable")
    fake.state("PSM1", lambda m: m.state == "ENABLED", what="PSM1 ENABLED again")
    q = fake.next("PSM1/measured_js", cdr.JointState).position
    fake.drain("PSM1/operating_state", cdr.OperatingState)
    last = _servo(fake, "PSM1", q, 0.1)
    time.sleep(0.05)
    fault = fake.state("PSM1", lambda m: m.state == "FAULT", timeout=1.0, what="PSM1 FAULT")
    silent = _stamp(fault) - last
    print(f"\nwatchdog: FAULT {1e3 * silent:.1f} ms after the last servo_jp")
    assert 0.028 <= silent <= 0.2   # 30 ms on the fake's clock from the cycle that polled the last one
    # a servo_jp in FAULT is ignored; enable alone does not leave FAULT
    fake.command("PSM1", "enable")
    fake.put("PSM1/servo_jp", cdr.JointState(_header(), [], q + 0.01, np.zeros(6)))
    time.sleep(0.25)
    states = fake.drain("PSM1/operating_state", cdr.OperatingState)
    assert states and {m.state for m in states} == {"FAULT"}
    fake.command("PSM1", "disable", "enable")
    s = fake.state("PSM1", lambda m: m.state == "ENABLED", what="PSM1 out of FAULT")
    assert s.is_homed


def test_wrong_servo_jp_is_ignored(fake):
    q = fake.next("PSM1/measured_js", cdr.JointState).position
    fake.put("PSM1/servo_jp", cdr.JointState(_header(), [], q[:5] + 0.1, np.zeros(5)))
    fake.put("PSM1/servo_jp", cdr.JointState(_header(), [], np.full(6, np.nan), np.zeros(6)))
    fake.put("PSM1/servo_jp", b"\x00\x01\x00\x00garbage")
    # a bridge with latency_probe = true names the master sample a servo_jp follows (PSM2 is
    # DISABLED: the command is ignored, the probe records it)
    cp = fake.next("MTML/measured_cp", cdr.PoseStamped)
    fake.put("PSM2/servo_jp", cdr.JointState(cdr.Header(_header().stamp, f"src {_stamp(cp):.9f}"), [], q, []))
    time.sleep(0.1)
    q1 = fake.next("PSM1/measured_js", cdr.JointState).position
    np.testing.assert_allclose(q1, q, atol=1e-5)


def test_body_servo_cf_moves_the_handle_by_f_over_k(fake):
    fake.command("MTMR", "enable")
    fake.state("MTMR", lambda m: m.state == "ENABLED", what="MTMR ENABLED")
    before = fake.next("MTMR/measured_cp", cdr.PoseStamped)
    F = np.array([2.0, -1.0, 3.0])
    x, y, z, w = before.orientation_xyzw
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    for _ in range(20):
        fake.put("MTMR/body/servo_cf", cdr.WrenchStamped(_header(), F, np.zeros(3)))
        time.sleep(0.002)
    # the handle's mass (5 Hz, damping ratio 0.69 in the 300 N/m grip) and the 20 ms force lag
    # (HANDLE_TAU_S): settled to 1 um about 0.5 s after the step
    after = fake.next("MTMR/measured_cp", cdr.PoseStamped,
                      lambda m: np.abs(m.position - before.position - R @ F / K_HAND).max() < 1e-6,
                      what="the handle settled at R F / k")
    moved = after.position - before.position
    print(f"\nMTMR handle moved {1e3 * moved} mm for body force {F} N (expected {1e3 * R @ F / K_HAND} mm)")
    np.testing.assert_allclose(moved, R @ F / K_HAND, atol=1e-6)
    np.testing.assert_allclose(after.orientation_xyzw, before.orientation_xyzw, atol=1e-9)
    fake.put("MTMR/body/servo_cf", cdr.WrenchStamped(_header(), np.zeros(3), np.zeros(3)))
    fake.next("MTMR/measured_cp", cdr.PoseStamped,
              lambda m: np.abs(m.position - before.position).max() < 1e-6, what="the handle back")
    # the scripted operators are present; they share the console's pedals (one Joy key each)
    joy = fake.next("console/operator_present", cdr.Joy)
    assert joy.buttons[0] == 1
    assert fake.next("console/clutch", cdr.Joy).buttons[0] == 0
    g = fake.next("MTMR/gripper/measured_js", cdr.JointState)
    assert g.position.tolist() == [0.0]


def test_runtime_injection_nan_then_resume(fake):
    fake.put("sim-dvrk/inject", b"PSM1:nan")
    m = fake.next("PSM1/measured_js", cdr.JointState, lambda m: np.isnan(m.position).all(), what="NaN positions")
    assert m.header.stamp.sec > 0
    fake.put("sim-dvrk/inject", b"PSM1:resume")
    fake.next("PSM1/measured_js", cdr.JointState, lambda m: np.isfinite(m.position).all(), what="finite again")
    fake.put("sim-dvrk/inject", b"PSM9:nan")           # no such device: logged, ignored
    fake.wait_for(lambda: "inject ignored: no device 'PSM9'" in fake.stderr, 3.0, "the ignored injection")


def test_sigterm_exits_0_within_2_s_with_the_stats(fake):
    rc, took = fake.stop(signal.SIGTERM)
    err = fake.stderr
    assert rc == 0, err
    assert took < 2.0, took
    assert "SIGTERM received" in err and "Traceback" not in err
    s = json.loads(fake.stats_path.read_text())
    assert s["stopped_by"] == "SIGTERM"
    psm1 = s["devices"]["PSM1"]
    assert psm1["received"]["servo_jp"] > 300
    assert 100 < psm1["applied"] <= psm1["received"]["servo_jp"]   # one applied per cycle: the latest
    assert psm1["ignored"]["servo_jp: wrong number of joints"] == 1
    assert psm1["ignored"]["servo_jp: non-finite values"] == 1
    assert psm1["ignored"]["servo_jp: truncated"] == 1
    assert psm1["ignored"]["servo_jp: FAULT"] >= 1
    assert psm1["ignored"]["state_command: enable in FAULT (disable first)"] == 1
    assert any(f.startswith("watchdog") for f in psm1["faults"])
    assert s["devices"]["MTMR"]["received"]["servo_cf"] == 21
    assert [i["spec"] for i in s["injections"]] == ["PSM1:nan", "PSM1:resume"]
    loop, probe = s["loop"], s["probe"]
    assert loop["cycles"] > 1000 and "overruns" in loop
    sj = probe["servo_jp"]["PSM1"]
    assert sj["count"] == len(sj["arrival_s"]) > 300
    src = probe["servo_jp"]["PSM2"]
    assert src["count"] == 1 and src["source_s"][0] > 0.0 and 0.0 < src["from_master_sample_us"]["max"] < 1e6
    # the delivery-time probe saw the same samples (the truncated one in neither), with the same stamps
    assert sj["delivered"]["count"] == sj["count"] and len(sj["delivered"]["arrival_s"]) == len(sj["arrival_s"])
    d2 = src["delivered"]
    assert d2["count"] == 1 and d2["source_s"] == src["source_s"] and d2["stamp_s"] == src["stamp_s"]
    assert abs(d2["arrival_s"][0] - src["arrival_s"][0]) < 0.05
    assert s["devices"]["PSM2"]["ignored"] == {"servo_jp: DISABLED": 1}
    cp = probe["measured_cp"]["MTMR"]
    assert cp["count"] == s["devices"]["MTMR"]["published"]["measured_cp"]
    print(f"\nsim-dvrk stats: {loop['cycles']} cycles, {loop['overruns']} overruns "
          f"(lateness us {loop['lateness_us']}); servo_jp one-way (arrival at poll - stamp) us {sj['one_way_us']}; "
          f"MTMR measured_cp interval us {cp['interval_us']}; SIGTERM to exit {took:.2f} s")


# ------------------------------------------------------------------------------ start-time injections, kill
def test_start_injections_and_kill(tmp_path):
    f = Fake(tmp_path, "--rate", "500", "--ros-period", "0.002", "--inject", "MTMR:freeze",
             "--inject", "PSM2:drop:measured_js")
    try:
        live = f.z.liveliness().declare_subscriber(TOKEN + "*", zenoh.handlers.RingChannel(64), history=True)
        seen = {}

        def events():
            while (s := live.try_recv()) is not None:
                seen.setdefault(str(s.key_expr)[len(TOKEN):], []).append(s.kind)
            return seen
        f.wait_for(lambda: set(events()) == DEVICES, 10.0, "the four tokens")
        # MTMR frozen: the same sample, same stamp; PSM2's measured_js dropped, PSM1's flowing
        a = f.next("MTMR/measured_cp", cdr.PoseStamped, timeout=5.0)
        f.next("PSM1/measured_js", cdr.JointState, timeout=5.0)
        f.drain("PSM2/measured_js", cdr.JointState)
        time.sleep(0.1)
        b = f.drain("MTMR/measured_cp", cdr.PoseStamped)[-1]
        assert _stamp(a) == _stamp(b) and a.encode() == b.encode()
        assert f.drain("PSM2/measured_js", cdr.JointState) == []
        assert len(f.drain("PSM1/measured_js", cdr.JointState)) >= 20
        t_kill = time.monotonic()
        f.put("sim-dvrk/inject", b"kill")
        while not all(zenoh.SampleKind.DELETE in k for k in events().values()):   # the process is gone too
            assert time.monotonic() - t_kill < 1.0, f"tokens still there 1 s after kill: {seen}\n{f.stderr}"
            time.sleep(0.002)
        gone = time.monotonic() - t_kill
        rc = f.proc.wait(5.0)
        print(f"\nkill: tokens gone {1e3 * gone:.1f} ms after the inject put")
        assert rc == 9
        assert "inject kill (runtime" in f.stderr
        live.undeclare()
    finally:
        f.close()


# ------------------------------------------------------------------------------ in process
def test_parse_injection():
    assert parse_injection("PSM1:drop:measured_js") == Injection("drop", "PSM1", "measured_js", None,
                                                                 "PSM1:drop:measured_js")
    assert parse_injection("MTMR:drop:gripper/measured_js@2.5").at_s == 2.5
    assert parse_injection(" kill@3 ") == Injection("kill", None, None, 3.0, "kill@3")
    for kind in ("freeze", "nan", "fault", "resume"):
        assert parse_injection(f"PSM2:{kind}").kind == kind
    for bad in ("", "kill:now", "PSM1", "PSM1:drop", "PSM1:drop:", "PSM1:nan:x", ":nan", "PSM1:melt",
                "PSM1:nan@-1", "PSM1:nan@soon", "PSM1:nan@inf"):
        with pytest.raises(ValueError):
            parse_injection(bad)


def test_crtk_state_machine():
    s = CrtkState(homing_s=0.1)
    assert s.key == ("DISABLED", False, False)
    assert s.command("enable", 0.0) is None and s.key == ("ENABLED", False, False)
    assert s.command("home", 1.0) is None and s.key == ("ENABLED", False, True)
    s.tick(1.05)
    assert s.is_busy
    s.tick(1.1)
    assert s.key == ("ENABLED", True, False)
    assert s.command("pause", 2.0) is None and s.state == "PAUSED"
    assert s.command("resume", 2.0) is None and s.state == "ENABLED"
    s.fault()
    assert s.command("enable", 3.0) is not None and s.state == "FAULT"
    assert s.command("home", 3.0) is not None and s.state == "FAULT"
    assert s.command("disable", 3.0) is None and s.command("enable", 3.0) is None
    assert s.key == ("ENABLED", True, False)
    assert s.command("unhome", 4.0) is None and not s.is_homed
    assert s.command("dance", 4.0) == "unknown state command"
    s.command("disable", 5.0)
    assert s.command("home", 5.0) is None and s.state == "ENABLED" and s.is_busy   # home enables, as a dVRK


def test_joint_state_template_is_the_codec():
    names = ["outer_yaw", "outer_pitch", "outer_insertion", "outer_roll", "outer_wrist_pitch", "outer_wrist_yaw"]
    for nm in (names, ["gripper"]):
        tpl = JointStateTemplate(nm, len(nm))
        rng = np.random.default_rng(len(nm))
        for _ in range(5):
            p, v = rng.normal(size=len(nm)), rng.normal(size=len(nm))
            t = cdr.Time(int(rng.integers(1, 2**31)), int(rng.integers(0, 10**9)))
            assert tpl.encode(t, p, v) == cdr.JointState(cdr.Header(t, ""), nm, p, v).encode()
        nan = np.full(len(nm), np.nan)
        assert np.isnan(cdr.JointState.decode(tpl.encode(cdr.Time(1, 0), nan, nan)).position).all()


def test_usage_errors(capsys):
    cfg = REPO / "deploy" / "configs" / "dvrk-zenoh.toml"
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--inject", "PSM1:melt"]) == cli.EXIT_USAGE
    assert "--inject" in capsys.readouterr().err
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--rate", "100", "--ros-period", "0.001"]) == cli.EXIT_USAGE
    assert "--ros-period" in capsys.readouterr().err
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--listen", "127.0.0.1:7447"]) == cli.EXIT_USAGE
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--inject", "PSM7:nan"]) == cli.EXIT_USAGE
    assert "no device 'PSM7'" in capsys.readouterr().err
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--inject", "PSM1:drop:measured_cp"]) == cli.EXIT_USAGE
    assert "PSM1 has no stream 'measured_cp'" in capsys.readouterr().err
    assert cli.main(["sim-dvrk", "--config", str(REPO / "deploy" / "configs" / "dvrk-priority.toml")]) \
        == cli.EXIT_CONFIG
    assert "nothing to serve" in capsys.readouterr().err
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:   # an endpoint already taken
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert cli.main(["sim-dvrk", "--config", str(cfg), "--listen", f"tcp/127.0.0.1:{port}"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert f"--listen: cannot open the zenoh session on tcp/127.0.0.1:{port}" in err, err


class _Sample:
    def __init__(self, payload: bytes):
        self.payload = self
        self._b = payload

    def to_bytes(self) -> bytes:
        return self._b


class _Queue:
    """A subscriber stand-in: ``try_recv`` pops what the test pushed."""

    def __init__(self):
        self.items = []

    def push(self, msg) -> None:
        self.items.append(_Sample(msg.encode()))

    def try_recv(self):
        return self.items.pop(0) if self.items else None


class _Sink:
    def __init__(self):
        self.payloads = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def test_hold_and_the_watchdog_in_process():
    """No zenoh: a FakeArm's subscribers and publishers replaced by queues. ``hold`` holds where
    the arm is and the watchdog waits for the next servo_jp; without hold 30 ms of silence faults."""
    from bridge import workcell as W
    from sim_backends.fake_dvrk import FakeDvrk

    fake = FakeDvrk(W.load(REPO / "deploy" / "configs" / "dvrk-zenoh.toml"), log=lambda s: None)
    arm = fake.device("PSM1")
    subs = {k: _Queue() for k in ("servo_jp", "state_command", "hold")}
    arm.subs.update(subs)
    sinks = {n: _Sink() for n in arm.streams}
    for n, st in arm.streams.items():
        st.pub = sinks[n]
    t, dt = 100.0, 0.001

    def run(seconds: float, servo=None) -> None:
        nonlocal t
        for _ in range(round(seconds / dt)):
            if servo is not None:
                subs["servo_jp"].push(cdr.JointState(_header(), [], servo, []))
            arm.cycle(t, time.time(), True, False)
            t += dt

    def measured() -> np.ndarray:
        return cdr.JointState.decode(sinks["measured_js"].payloads[-1]).position

    run(0.01)
    q0 = measured()
    for c in ("enable", "home"):
        subs["state_command"].push(cdr.StringStamped(_header(), c))
    run(0.2)
    assert arm.crtk.key == ("ENABLED", True, False)
    target = q0 + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    run(0.02, servo=target)                     # on its way, not there
    subs["hold"].push(cdr.Empty())
    run(0.1)
    q_hold = measured()
    assert 0.01 < q_hold[0] - q0[0] < 0.19
    run(0.1)
    np.testing.assert_allclose(measured(), q_hold, atol=2e-5)   # held (it had some speed: a few encoder steps)
    assert arm.crtk.state == "ENABLED"          # no watchdog after hold...
    run(0.01, servo=q_hold)
    run(0.05)
    assert arm.crtk.state == "FAULT"            # ...until the next servo_jp
    assert arm.faults and arm.faults[0].startswith("watchdog")
    states = [(m.state, m.is_homed, m.is_busy) for m in map(cdr.OperatingState.decode,
                                                            sinks["operating_state"].payloads)]
    # on change only (no 10 Hz here); enable and home arrived in one cycle
    assert states == [("DISABLED", False, False), ("ENABLED", False, True), ("ENABLED", True, False),
                      ("FAULT", True, False)]
