"""The can402 driver against simulated CiA 402 drives on python-can ``virtual`` (one process,
simulated clock, every frame handled in order): set-up, a bridge built from a CAN workcell
following on the drives, each fault injected one at a time, recovery only on enable, a fuzz run
of bad frames, and the bus-load rule."""
import itertools
import pathlib
import time
import tomllib

import numpy as np
import pytest

can = pytest.importorskip("can")

from bridge import assemble as A  # noqa: E402
from bridge import workcell as W  # noqa: E402
from bridge.events import Level  # noqa: E402
from bridge.teleop import Bridge, TeleopState  # noqa: E402
from conftest import CONFIGS  # noqa: E402
from drivers.base import OperatingState, SlaveCommand  # noqa: E402
from drivers.can402 import protocol as P  # noqa: E402
from drivers.can402 import settings as S  # noqa: E402
from sim_backends import sim_can  # noqa: E402

_channels = itertools.count()


def _data(velocity_pdo=True, sdo_timeout=0.5) -> dict:
    """infant-can.toml with its buses on fresh virtual channels (no frame of another test)."""
    data = tomllib.loads((CONFIGS / "infant-can.toml").read_text())
    for b in data["can"]["buses"]:
        b["interface"], b["channel"] = "virtual", f"t-can402-{next(_channels)}"
    data["can"]["sdo_timeout_s"] = sdo_timeout
    for r in data["robots"]:
        r["device"]["velocity_pdo"] = velocity_pdo
    return data


def _wc(**kw) -> W.Workcell:
    return W.parse(_data(**kw), "infant-can.toml", base_dir=CONFIGS)


class Rig:
    """A bridge built by bridge.assemble from the CAN workcell, its simulated drives, and the cycle."""

    def __init__(self, wc=None):
        self.wc = wc or _wc()
        self.net = sim_can.network_for(self.wc)
        self.system = A.build(self.wc)
        s = self.system
        self.b = Bridge(s.scene, s.slaves, s.masters, s.pairs, s.params)
        self.dt = self.wc.loop.period_s
        self.k = 0
        self.sent: list[list[list[int]]] = []     # per cycle, per slave: the RPDO targets

    def start(self):
        with self.net.serving():
            assert self.b.startup(), [e.message for e in self.b.events]
        self.b.enable()

    def cycle(self, n=1):
        b = self.b
        for _ in range(n):
            t = 1.0 + self.k * self.dt
            b.read(self.k, t)
            b.update()
            b.write()
            b.publish()
            self.sent.append([list(dev.targets) for dev in self.system.slaves])
            self.net.pump(t)
            self.k += 1

    def until(self, pred, limit, what):
        for _ in range(limit):
            if pred():
                return self.k
            self.cycle()
        pytest.fail(f"not {what} after {limit} cycles: {self.b.state}; "
                    f"{[e.message for e in self.b.events][-5:]}")

    def close(self):
        for dev in self.system.slaves:
            dev.shutdown()
        self.net.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _following(rig):
    rig.start()
    rig.until(lambda: rig.b.state is TeleopState.FOLLOWING, 3000, "FOLLOWING")
    rig.cycle(100)
    assert rig.b.state is TeleopState.FOLLOWING


# ----------------------------------------------------------------------------- set-up
def test_configure_maps_the_pdos_sets_csp_and_heartbeat_and_activate_enables_without_a_jump():
    wc = _wc()
    net = sim_can.network_for(wc)
    dev = A.build(wc).slaves[0]
    try:
        before = {d.node: (bus, d.position()) for bus, ds in net.drives.items() for d in ds if bus.startswith("left")}
        with net.serving():
            assert dev.configure().ok, dev.status.message
            assert dev.activate().ok, dev.status.message
        for bus, ds in net.drives.items():
            if not bus.startswith("left"):
                continue
            for d in ds:
                n = d.node
                # activate stops at SWITCHED ON: no drive energized before it watches the bridge
                assert d.nmt == P.HB_OPERATIONAL and d.state is P.State.SWITCHED_ON
                assert d.od[(P.RPDO1_COMM, 1)] == 0x200 + n and d.od[(P.RPDO1_COMM, 2)] == 1
                assert [d.od[(P.RPDO1_MAP, s)] for s in range(3)] == [2, 0x60400010, 0x607A0020]
                assert d.od[(P.TPDO1_COMM, 1)] == 0x180 + n and d.od[(P.TPDO1_COMM, 2)] == 1
                assert [d.od[(P.TPDO1_MAP, s)] for s in range(3)] == [2, 0x60410010, 0x60640020]
                assert [d.od[(P.TPDO2_MAP, s)] for s in range(2)] == [1, 0x606C0020]
                assert d.od[(P.MODES_OF_OPERATION, 0)] == 8 and d.od[(P.MODES_DISPLAY, 0)] == 8
                assert d.od[(P.HEARTBEAT_PRODUCER, 0)] == 10       # 30 ms timeout / 3
                assert d.od[(P.HEARTBEAT_CONSUMER, 1)] == (127 << 16) | 200   # watches the bridge, 200 ms
                assert d.od[(P.ABORT_CONNECTION, 0)] == 1 and d.od[(P.ERROR_BEHAVIOUR, 1)] == 1
                assert d.watched_t is None and not d.targets
        # nothing more without an enable: the walk waits at SWITCHED ON, the snapshot DISABLED
        cmd = SlaveCommand(np.array([ax.to_si(ax.target) for ax in dev.axes]), np.zeros(7))
        for k in range(10):
            t = 0.98 + 0.002 * k
            dev.read(t)
            dev.write(t, cmd)
            net.pump(t)
        assert dev.read(0.999).state is OperatingState.DISABLED
        assert all(d.state is P.State.SWITCHED_ON for bus, ds in net.drives.items() if bus.startswith("left") for d in ds)
        assert "at SWITCHED ON" not in (dev.not_ready(0.999, 1.0) or "")
        # enable: the next cycle carries the bridge's heartbeat, the one after the last step
        dev.request_state("enable")
        assert dev.not_ready(0.999, 1.0) == "402 state walk: at SWITCHED ON, waiting for the bridge's heartbeat to " \
            "reach every bus"
        for k in range(6):
            t = 1.0 + 0.002 * k
            snap = dev.read(t)
            dev.write(t, cmd)
            net.pump(t)
            if k == 0:
                assert snap.state is OperatingState.DISABLED
                assert all(d.watched_t == 1.0 and d.state is P.State.SWITCHED_ON
                           for bus, ds in net.drives.items() if bus.startswith("left") for d in ds)
        assert dev.read(1.02).state is OperatingState.ENABLED
        for bus, ds in net.drives.items():
            for d in ds if bus.startswith("left") else ():
                assert d.state is P.State.OPERATION_ENABLED
                # no jump: every target the drive got while enabled is where it stood
                assert d.targets and set(d.targets) == {before[d.node][1]}
    finally:
        dev.shutdown()
        net.close()


def test_a_node_that_does_not_answer_is_named_with_the_step():
    wc = _wc(sdo_timeout=0.05)
    net = sim_can.network_for(wc)
    net.drives["left-b"] = [d for d in net.drives["left-b"] if d.node != 6]
    dev = A.build(wc).slaves[0]
    try:
        with net.serving():
            st = dev.configure()
        assert not st.ok
        assert "node 6 on bus left-b (joint 6)" in st.message
        assert "SDO write 0x1400:01 (RPDO1 disable): no answer within 0.05 s" in st.message
    finally:
        dev.shutdown()
        net.close()


def test_a_drive_without_csp_is_refused_after_reading_0x6061():
    wc = _wc()
    net = sim_can.network_for(wc)
    net.drive("left-a", 3).csp_supported = False
    dev = A.build(wc).slaves[0]
    try:
        with net.serving():
            st = dev.configure()
        assert not st.ok and "node 3 on bus left-a" in st.message and "0x6061 is 1" in st.message
    finally:
        dev.shutdown()
        net.close()


def test_a_drive_stuck_in_its_walk_names_node_and_state():
    wc = W.parse({**_data(), "can": {**_data()["can"], "state_timeout_s": 0.1}}, "x.toml", base_dir=CONFIGS)
    net = sim_can.network_for(wc)
    stuck = net.drive("left-b", 7)
    stuck._controlword = lambda cw: None         # never leaves SWITCH ON DISABLED
    dev = A.build(wc).slaves[0]
    try:
        with net.serving():
            assert dev.configure().ok
            st = dev.activate()
        assert not st.ok
        assert "node 7 on bus left-b (joint 7) in SWITCH ON DISABLED" in st.message and "timed out" in st.message
    finally:
        dev.shutdown()
        net.close()


# ----------------------------------------------------------------------------- following
def test_the_bridge_follows_on_simulated_can_drives(rig):
    _following(rig)
    rig.cycle(400)
    b = rig.b
    assert b.state is TeleopState.FOLLOWING
    for i, dev in enumerate(rig.system.slaves):
        snap = dev.read(1.0 + rig.k * rig.dt)
        # the readings are the drives' encoders through the configured conversion
        side = "left" if i == 0 else "right"
        for j, ax in enumerate(rig.wc.robots[i].device.axes):
            d = rig.net.drive(ax.bus, ax.node)
            assert snap.position[j] == pytest.approx(ax.offset + d.position() / ax.counts_per_unit(), abs=1e-5), side
        assert np.abs(snap.position - b.q_cmd[i]).max() < 0.05
        assert sum(dev.bad.values()) == 0, dev.bad
    moved = np.ptp(np.array([c[0] for c in rig.sent[-400:]]), axis=0)
    assert moved.max() > 0, "the targets sent to the drives never moved"
    assert not [e for e in b.events if e.level is Level.FAULT]


# ----------------------------------------------------------------------------- faults
def _fail_sends(link):
    """Every send on ``link`` fails as a full SocketCAN queue does (``del link.bus.send`` ends it)."""
    def fail(msg, timeout=None):
        raise can.CanOperationError("Failed to transmit: No buffer space available [Error Code 105]")
    link.bus.send = fail


def _send_failure(rig, d):
    _fail_sends(rig.system.slaves[0].links["left-b"])


FAULTS = {
    # name: (inject, expected text in the fault event, cycles after injection before the deadline counts)
    "emcy": (lambda rig, d: d.inject("emcy", 0x2310, 0x03), "node 5 on bus left-b (joint 5): EMCY 0x2310 output "
             "current, error register 0x03 (generic, current)", 0),
    "following_error": (lambda rig, d: d.inject("following_error"), "node 5 on bus left-b (joint 5): EMCY 0x8611 "
                        "following error", 0),
    "following_error_bit": (lambda rig, d: d.inject("following_error_bit"), "node 5 on bus left-b (joint 5): "
                            "following error (statusword 0x", 0),
    "leave_enabled": (lambda rig, d: d.inject("leave_enabled"), "node 5 on bus left-b (joint 5): statusword 0x0240 "
                      "(SWITCH ON DISABLED): left OPERATION ENABLED", 0),
    "heartbeat_loss": (lambda rig, d: d.inject("heartbeat_loss"), "node 5 on bus left-b (joint 5): heartbeat lost",
                       15),
    "tpdo_loss": (lambda rig, d: d.inject("tpdo_loss"), "node 5 on bus left-b (joint 5): no TPDO for 3 SYNCs", 2),
    "bus_off": (lambda rig, d: d.inject("bus_off"), "bus left-b: bus-off", 0),
    "send_failure": (_send_failure, "RPDO1 to node 5 on bus left-b (joint 5): send failed", 0),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_each_fault_is_a_safe_state_within_3_cycles_naming_node_and_reason_recovery_only_on_enable(rig, name):
    inject, text, grace = FAULTS[name]
    _following(rig)
    d = rig.net.drive("left-b", 5)
    k0 = rig.k
    inject(rig, d)
    rig.until(lambda: rig.b.state is TeleopState.FAULT, grace + 3, "FAULT")
    k_fault = rig.k
    faults = [e for e in rig.b.events if e.level is Level.FAULT]
    assert len(faults) == 1, [e.message for e in faults]
    assert text in faults[0].message, faults[0].message
    assert faults[0].source == "left"
    # from the cycle the fault was seen: no RPDO target that moves, on any axis of that robot
    rig.cycle(50)
    frozen = rig.sent[k_fault - 1 - 0][0]
    for targets in rig.sent[k_fault:]:
        assert targets[0] == frozen
    # every other drive of the robot was told to quick-stop (and stopped following)
    dev = rig.system.slaves[0]
    assert all(ax.controlword == P.CW_QUICK_STOP for ax in dev.axes)
    if name != "send_failure":
        for ax in rig.wc.robots[0].device.axes:
            dd = rig.net.drive(ax.bus, ax.node)
            if dd is not d:
                assert dd.state in (P.State.QUICK_STOP_ACTIVE, P.State.SWITCH_ON_DISABLED), (ax.node, dd.state)
    # no recovery without an explicit enable
    assert rig.b.state is TeleopState.FAULT and dev.read(1.0 + rig.k * rig.dt).state is OperatingState.FAULT
    # the cause goes away; enable: fault reset and the walk, back to following
    d.clear()
    if name == "send_failure":
        del dev.links["left-b"].bus.send     # the instance attribute: the class's send again
    rig.b.enable()
    rig.until(lambda: rig.b.state in (TeleopState.ALIGNING, TeleopState.FOLLOWING), 2000, "re-enabled")
    assert all(rig.net.drive(ax.bus, ax.node).state is P.State.OPERATION_ENABLED for ax in rig.wc.robots[0].device.axes)
    assert k0 < k_fault


# ----------------------------------------------------------------------------- bad frames
def _bad_frames(rng, n):
    """Unknown COB-IDs, wrong DLCs on our COB-IDs, TPDOs with garbage data, another SYNC producer."""
    ours = [0x180 + 5, 0x280 + 5, 0x700 + 5, 0x080 + 5, 0x180 + 6, 0x180 + 7]
    # not the frames that go to the drives (NMT, their RPDOs and SDO requests): a sender of those
    # commands the drives directly, which no driver can tell from the wire; nor a heartbeat on the
    # bridge's own node (127), which keeps the drives' watch on the bridge alive: a FAULT (its test below)
    to_drives = {0x000, 0x77F} | {base + n for base in (0x200, 0x600) for n in (5, 6, 7)}
    unknown = [c for c in range(0x001, 0x800) if c not in {0x080, 0x185, 0x186, 0x187, 0x285, 0x286, 0x287, 0x705,
                                                          0x706, 0x707, 0x085, 0x086, 0x087} | to_drives]
    for i in range(n):
        kind = i % 4
        if kind == 0:
            cob = int(rng.choice(unknown))
            yield cob, bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8))
        elif kind == 1:
            cob = int(rng.choice(ours))
            good = {0x185: 6, 0x186: 6, 0x187: 6, 0x285: 4, 0x705: 1, 0x085: 8}[cob]
            dlc = int(rng.choice([x for x in range(9) if x != good]))
            yield cob, bytes(rng.integers(0, 256, dlc, dtype=np.uint8))
        elif kind == 2:
            # a TPDO1 with a statusword that is no 402 state, or a position far from the drive's
            node = int(rng.choice([5, 6, 7]))
            if rng.integers(2):
                sw = int(rng.choice([0x0001, 0x0010, 0x0022, 0x0025, 0x002F, 0x0061, 0x0067]))
                yield 0x180 + node, P.encode_tpdo1(sw, int(rng.integers(-2**31, 2**31)))
            else:
                yield 0x180 + node, P.encode_tpdo1(0x0227, int(rng.choice([-1, 1])) * int(rng.integers(10**8, 2**31)))
        else:
            yield P.SYNC_ID, b""


def test_fuzz_100k_bad_frames_are_counted_and_never_a_reading(rig):
    """100 000 bad frames on bus left-b (nodes 5-7) of a following bridge: each counted by reason,
    none a joint reading (the snapshots stay the drives' encoders), the bridge keeps following."""
    _following(rig)
    dev = rig.system.slaves[0]
    spam = can.Bus(interface="virtual", channel=rig.wc.can.buses[1].channel)
    try:
        rng = np.random.default_rng(12)
        frames = list(_bad_frames(rng, 100_000))
        per_cycle = 250
        t0 = time.monotonic()
        for i in range(0, len(frames), per_cycle):
            for cob, data in frames[i:i + per_cycle]:
                spam.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
            rig.cycle()
            snap = dev.read(1.0 + rig.k * rig.dt)   # re-read: the same snapshot as the bridge's
            for j, ax in enumerate(rig.wc.robots[0].device.axes):
                d = rig.net.drive(ax.bus, ax.node)
                assert snap.position[j] == pytest.approx(ax.offset + d.position() / ax.counts_per_unit(), abs=1e-5)
        wall = time.monotonic() - t0
        rig.cycle(5)
        assert sum(dev.bad.values()) == len(frames), dev.bad
        reasons = {r for (_, r) in dev.bad}
        assert {"unknown COB-ID", "wrong DLC", "SYNC from another producer"} <= reasons
        assert any(r.startswith("garbage TPDO") for r in reasons)
        assert rig.b.state is TeleopState.FOLLOWING, [e.message for e in rig.b.events][-3:]
        assert wall < 120
    finally:
        spam.shutdown()


# ----------------------------------------------------------------------------- bus load
def test_frame_bits_with_worst_case_stuffing():
    assert S.frame_bits(0) == 55 and S.frame_bits(1) == 65 and S.frame_bits(4) == 95 and S.frame_bits(6) == 115
    assert S.frame_bits(8) == 135


def test_seven_axes_at_1khz_on_one_1mbit_bus_are_rejected_naming_the_bus_its_load_and_what_to_change():
    data = _data()
    data["loop"]["period_s"] = 0.001
    data["teleop"] = {"master_timeout_s": 0.003, "slave_timeout_s": 0.003}
    for r in data["robots"]:
        for a in r["device"]["axes"]:
            a["bus"] = f"{r['name']}-a"
    with pytest.raises(W.ConfigError) as info:
        W.parse(data, "run.toml", base_dir=CONFIGS)
    text = str(info.value)
    # 7 x (115 + 115 + 95) + 55 bits per 1 ms cycle + 7 heartbeats of 65 bits every 10 ms + the
    # bridge's heartbeat of 65 bits every 50 ms
    load = (7 * 325 + 55) * 1000 + 7 * 6500 + 65 * 20
    assert f"run.toml: can.buses[0]: bus 'left-a' would be loaded {load / 1e4:.1f} % at 1000 Hz (7 axes" in text
    assert "put at most 2 axes on it (move 5 to another bus)" in text
    assert "or set velocity_pdo = false" in text
    assert "can.buses[2]: bus 'right-a'" in text


def test_the_shipped_split_config_is_accepted_with_its_loads():
    wc = W.load(CONFIGS / "infant-can.toml")
    loads = {}
    for b in wc.can.buses:
        axes = [(a, r.device.velocity_pdo) for r in wc.robots for a in r.device.axes if a.bus == b.name]
        loads[b.name] = S.bus_load(b.name, b.bitrate, wc.loop.period_s, axes).load
    # the bridge's heartbeat: 65 bits every 50 ms, 0.13 % of 1 Mbit/s on each bus
    loads_hb = {name: S.bus_load(name, 1_000_000, wc.loop.period_s, [(a, True) for r in wc.robots for a in r.device.axes
                                                                      if a.bus == name], wc.can.bridge_heartbeat_ms).load
                for name in loads}
    assert loads == pytest.approx({"left-a": 0.7035, "left-b": 0.5345, "right-a": 0.7035, "right-b": 0.5345}, abs=1e-4)
    assert loads_hb == pytest.approx({k: v + 0.0013 for k, v in loads.items()}, abs=1e-4)
    assert max(loads.values()) <= S.BUS_LOAD_LIMIT


@pytest.mark.parametrize("change, key, message", [
    (lambda d: d["robots"][0]["device"]["axes"][1].update(node=1), "robots[0].device.axes[1].node",
     "node 1 on bus 'left-a' is already robots[0].device.axes[0]"),
    (lambda d: d["robots"][0]["device"]["axes"][1].update(bus="nope"), "robots[0].device.axes[1].bus",
     "no bus 'nope'; buses: left-a, left-b, right-a, right-b"),
    (lambda d: d["robots"][0]["device"]["axes"].pop(), "robots[0].device.axes",
     "expected 7 axes (one per joint of infant_arm, in joint order), found 6"),
    (lambda d: d["robots"][1]["device"]["axes"][0].update(bus="left-a", node=9), "robots[1].device.axes[0].bus",
     "bus 'left-a' already carries robot 'left': one robot per bus"),
    (lambda d: d["robots"][0]["device"]["axes"][0].update(lead_m=0.002), "robots[0].device.axes[0].lead_m",
     "joint 1 is revolute: drop lead_m"),
    (lambda d: d.pop("can"), "can", "a workcell with can402 robots needs a [can] section"),
    (lambda d: d["can"].update(bridge_node=4), "robots[0].device.axes[3].node",
     "node 4 is the bridge's own heartbeat node (can.bridge_node)"),
])
def test_can_rules_of_the_whole_file(change, key, message):
    data = _data()
    change(data)
    with pytest.raises(W.ConfigError) as info:
        W.parse(data, "run.toml", base_dir=CONFIGS)
    assert any(e.path == key and message in e.message for e in info.value.errors), str(info.value)


def test_a_faulted_driver_sends_only_quick_stop_and_its_frozen_targets_whatever_it_is_commanded(rig):
    """Behind the bridge's own hold: once latched, the driver itself ignores new setpoints."""
    _following(rig)
    dev = rig.system.slaves[0]
    rig.net.drive("left-a", 2).inject("emcy", 0x4310, 0x09)
    t = 1.0 + rig.k * rig.dt
    snap = dev.read(t)
    assert snap.state is OperatingState.FAULT and "EMCY 0x4310 temperature" in dev.status.message
    frozen = list(dev.targets)
    for i in range(5):
        dev.write(t, SlaveCommand(snap.position + 0.01 * (i + 1), np.zeros(7)))
        assert dev.targets == frozen and all(ax.controlword == P.CW_QUICK_STOP for ax in dev.axes)


def test_recovery_enables_each_drive_at_where_it_is_now_not_at_its_old_target(rig):
    """An arm pushed by hand while in FAULT: the walk sends target = actual at every step, so
    OPERATION ENABLED starts where the joint is (no jump back to the old target)."""
    _following(rig)
    d = rig.net.drive("left-b", 7)          # the forceps roll: turning it leaves the shaft in place
    d.inject("emcy", 0x5000, 0x01)
    rig.until(lambda: rig.b.state is TeleopState.FAULT, 3, "FAULT")
    old_target = rig.system.slaves[0].targets[6]
    for _ in range(40):                  # turned by hand at 5 rad/s: 0.38 rad from the frozen target
        d.q += 500.0
        d.ref = d.q
        rig.cycle()
    n_before = len(d.targets)
    rig.b.enable()
    rig.until(lambda: rig.b.state in (TeleopState.ALIGNING, TeleopState.FOLLOWING), 2000, "re-enabled")
    first = d.targets[n_before]
    assert abs(first - d.position()) < 50 < abs(first - old_target)


# ----------------------------------------------------------------------------- remote buses, sim-can set-up
@pytest.mark.parametrize("channel, ok", [
    ("ws://127.0.0.1:54701/", True), ("ws://127.0.0.1:1", True), ("ws://127.0.0.1:65535/", True),
    ("ws://127.0.0.1:0/", False), ("ws://127.0.0.1:65536/", False), ("ws://localhost:54701/", False),
    ("ws://0.0.0.0:54701/", False), ("ws://10.1.2.3:54701/", False), ("wss://127.0.0.1:54701/", False),
    ("ws://127.0.0.1:54701/can0", False), ("127.0.0.1:54701", False), ("ws://127.0.0.1.evil:1/", False),
])
def test_a_remote_bus_is_a_websocket_on_127_0_0_1_only(channel, ok):
    data = _data()
    data["can"]["buses"][2].update(interface="remote", channel=channel)
    if ok:
        wc = W.parse(data, "run.toml", base_dir=CONFIGS)
        assert S.remote_port(wc.can.buses[2].channel) == int(channel.rstrip("/").rsplit(":", 1)[1])
        return
    with pytest.raises(W.ConfigError) as info:
        W.parse(data, "run.toml", base_dir=CONFIGS)
    e = info.value.errors
    assert len(e) == 1 and e[0].path == "can.buses[2].channel" and "expected ws://127.0.0.1:PORT/" in e[0].message


def test_sim_can_puts_drives_only_on_remote_or_vcan_buses():
    from sim_backends.sim_can import SimCanServer, SimCanSetupError

    data = _data()
    for b, port in zip(data["can"]["buses"], (54701, 54702, 54703, 54704)):
        b.update(interface="remote", channel=f"ws://127.0.0.1:{port}/")
    assert SimCanServer(W.parse(data, "x.toml", base_dir=CONFIGS)).ports == {
        "left-a": 54701, "left-b": 54702, "right-a": 54703, "right-b": 54704}
    data["can"]["buses"][3].update(interface="socketcan", channel="vcan3")
    assert "right-b" not in SimCanServer(W.parse(data, "x.toml", base_dir=CONFIGS)).ports
    for iface, channel, phrase in (("socketcan", "can3", "never on a bus that may carry real drives"),
                                   ("pcan", "PCAN_USBBUS1", "never on a bus that may carry real drives"),
                                   ("virtual", "x", "a virtual bus exists in one process only")):
        data["can"]["buses"][3].update(interface=iface, channel=channel)
        with pytest.raises(SimCanSetupError) as info:
            SimCanServer(W.parse(data, "x.toml", base_dir=CONFIGS))
        assert info.value.path == "can.buses[3].interface" and "bus 'right-b'" in str(info.value)
        assert phrase in str(info.value)


def test_the_tpdo_budget_is_the_configured_number_of_syncs():
    data = _data()
    data["can"]["tpdo_missing_syncs"] = 6
    data["teleop"] = {"master_timeout_s": 0.05, "slave_timeout_s": 0.05}   # the bridge's staleness later
    rig = Rig(W.parse(data, "x.toml", base_dir=CONFIGS))
    try:
        _following(rig)
        rig.net.drive("left-a", 2).inject("tpdo_loss")
        k0 = rig.k
        rig.until(lambda: rig.b.state is TeleopState.FAULT, 10, "FAULT")
        assert rig.k - k0 == 7            # the SYNC of the injection cycle + 6 unanswered, read the next cycle
        faults = [e for e in rig.b.events if e.level is Level.FAULT]
        assert len(faults) == 1 and "node 2 on bus left-a (joint 2): no TPDO for 6 SYNCs" in faults[0].message
    finally:
        rig.close()


@pytest.mark.parametrize("text, want", [
    ("left-b:5:emcy", ("emcy", "left-b", 5, 0x2310, 0x03, None)),
    ("left-b:5:emcy:0x4310:0x09@2.5", ("emcy", "left-b", 5, 0x4310, 0x09, 2.5)),
    ("right-a:1:emcy:17168", ("emcy", "right-a", 1, 17168, 0x03, None)),
    ("right-a:7:heartbeat_loss", ("heartbeat_loss", "right-a", 7, 0x2310, 0x03, None)),
    ("left-a:3:clear@0", ("clear", "left-a", 3, 0x2310, 0x03, 0.0)),
    ("kill@1", ("kill", None, None, 0x2310, 0x03, 1.0)),
])
def test_sim_can_injection_specs(text, want):
    from sim_backends.sim_can import parse_can_injection

    i = parse_can_injection(text)
    assert (i.what, i.bus, i.node, i.code, i.register, i.at_s) == want


@pytest.mark.parametrize("text", ["left-b:5", "left-b:x:emcy", "left-b:0:emcy", "left-b:128:emcy", "left-b:5:boom",
                                  "left-b:5:tpdo_loss:1", "left-b:5:emcy:0x10000", "left-b:5:emcy:0:1",
                                  "left-b:5:emcy:1:256", "left-b:5:emcy@-1", "left-b:5:emcy@nan", ":5:emcy", "kill:1"])
def test_bad_sim_can_injection_specs_say_what_is_expected(text):
    from sim_backends.sim_can import parse_can_injection

    with pytest.raises(ValueError, match=r"expected|EMCY code"):
        parse_can_injection(text)


def test_a_bus_whose_receive_fails_is_a_fault_naming_it_and_enable_does_not_hide_it(rig):
    """A remote bus's websocket that closed (the receive raises): FAULT naming the bus and why,
    quick-stop to every drive; enable does not recover it (not_ready says to restart)."""
    _following(rig)
    dev = rig.system.slaves[0]
    link = dev.links["left-b"]

    def closed(timeout=None):
        raise ConnectionResetError(104, "Connection reset by peer")
    link.bus.recv = closed
    rig.until(lambda: rig.b.state is TeleopState.FAULT, 3, "FAULT")
    faults = [e for e in rig.b.events if e.level is Level.FAULT]
    assert len(faults) == 1 and "bus left-b: receive failed: ConnectionResetError" in faults[0].message
    assert "is lost; restart the bridge" in faults[0].message
    assert all(ax.controlword == P.CW_QUICK_STOP for ax in dev.axes)
    rig.b.enable()
    rig.cycle(200)
    assert rig.b.state is not TeleopState.FOLLOWING
    assert "bus left-b: receive failed" in dev.not_ready(0.0, 0.05)


def test_a_remote_bus_whose_peer_stops_reading_never_blocks_a_send(monkeypatch):
    """Review hR: a remote (python-can-remote) bus whose peer stops reading (sim-can stopped or
    hung, the connection still open) filled the TCP buffers and then blocked the loop in the
    websocket's sendall for good (seen with sim-can under SIGSTOP: the loop stopped after about
    100 s of FAULT, in the RPDO/SYNC sends). A send now waits at most REMOTE_IO_TIMEOUT_S, loses
    the link, and later sends fail at once."""
    import socket
    import threading

    from drivers.can402 import driver as D

    a, b = socket.socketpair()               # b: the peer, which never reads
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    b.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)

    class FakeRemoteBus:                     # what RemoteBus.send does: a blocking sendall
        socket = a

        def send(self, msg):
            self.socket.sendall(bytes(64))

    link = D._Link(S.CanBus(name="left-a", interface="remote", channel="ws://127.0.0.1:1/"))
    monkeypatch.setattr(D._Link, "_open_remote", lambda self, can: FakeRemoteBus())
    link.open()
    outcome = {}

    def flood():
        try:
            for _ in range(100_000):
                link.send(P.SYNC_ID, b"")
            outcome["error"] = None
        except Exception as exc:
            outcome["error"] = exc

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    th.join(5.0)
    try:
        assert not th.is_alive(), "a send to a peer that stopped reading blocked"
        assert outcome["error"] is not None and link.lost is not None and "send failed" in link.lost
        t0 = time.monotonic()
        with pytest.raises(ConnectionError):
            link.send(P.SYNC_ID, b"")
        assert time.monotonic() - t0 < 0.01
    finally:
        b.close()                             # unblocks a send stuck in sendall (without the fix)
        th.join(5.0)
        a.close()


def test_a_run_that_starts_disabled_leaves_no_drive_energized_and_enables_on_request():
    """Review hR: ``serve`` starts DISABLED, but the can402 activate walks every drive to
    OPERATION ENABLED (power stage on) and nothing asked them to disable: after every start,
    also a restart by systemd, all 14 drives stayed energized while the bridge said DISABLED
    (after an operator's disable they are READY TO SWITCH ON). ``Runner.run(enable=False)`` now
    calls ``Bridge.disable_devices`` (tests/test_service.py checks that); this is its effect, and
    an operator's enable walks the drives again."""
    r = Rig()
    with r.net.serving():
        assert r.b.startup(), [e.message for e in r.b.events]
    r.cycle(5)
    for dev in r.system.slaves:                # what activate leaves: not energized, not watched yet
        assert {ax.state for ax in dev.axes} == {P.State.SWITCHED_ON}, dev.name
    r.b.disable_devices()
    r.cycle(20)
    for dev in r.system.slaves:
        assert {ax.state for ax in dev.axes} == {P.State.READY_TO_SWITCH_ON}, dev.name
    assert r.b.state is TeleopState.DISABLED
    r.b.enable()
    r.until(lambda: r.b.state not in (TeleopState.DISABLED, TeleopState.ENABLING), 2000, "enabled")
    for dev in r.system.slaves:
        assert {ax.state for ax in dev.axes} == {P.State.OPERATION_ENABLED}, dev.name


# ----------------------------------------------------------------------------- the drives watch the bridge
def _bridge_beats(rig):
    """Times (sim clock) at which the drives took the bridge's heartbeat, per drive."""
    return {(bus, d.node): d.watched_t for bus, ds in rig.net.drives.items() for d in ds}


def test_configure_sets_every_drive_to_watch_the_bridge_and_the_loop_sends_the_heartbeat(rig):
    """0x1016:1 = node 127 << 16 | 200 ms on every drive; the watch starts only with the loop's
    first heartbeat (nothing during the set-up), then one heartbeat per bus every 50 ms (a quarter
    of 200 ms): 25 cycles at the shipped 2 ms."""
    with rig.net.serving():
        assert rig.b.startup(), [e.message for e in rig.b.events]
    drives = rig.net.all_drives()
    assert {d.od[(P.HEARTBEAT_CONSUMER, 1)] for d in drives} == {(127 << 16) | 200}
    assert all(d.watched_t is None for d in drives)           # not watching before the loop
    rig.b.enable()
    seen = []
    for _ in range(110):
        rig.cycle(1)
        beats = set(_bridge_beats(rig).values())
        assert len(beats) == 1                                 # every drive of every bus took each one
        seen.append(beats.pop())
    times = sorted({t for t in seen if t is not None})
    # the first with the first cycle's frames (the second read: the bridge writes nothing while
    # ENABLING, its cycle goes out then), then every 50 ms
    assert times == pytest.approx([1.002, 1.052, 1.102, 1.152, 1.202], abs=1e-9)
    per_robot_buses = [len(dev.links) for dev in rig.system.slaves]
    assert [dev.heartbeats_sent for dev in rig.system.slaves] == [5 * n for n in per_robot_buses]
    assert not any(d.watch_events for d in drives)


def test_a_bridge_that_stops_leaves_every_drive_faulted_within_the_watch_time(rig):
    """The bridge's loop stops (a crash, a hang) while following: every drive, of both robots,
    holds where it is and faults (EMCY 0x8130) once 200 ms have passed since the last heartbeat,
    and not before. The drives' EMCY is what the bridge reports when its loop runs again, and an
    enable recovers (the watch starts again with the next heartbeat)."""
    _following(rig)
    drives = rig.net.all_drives()
    last = max(_bridge_beats(rig).values())
    assert all(d.state is P.State.OPERATION_ENABLED for d in drives)
    t = 1.0 + rig.k * rig.dt
    while t < last + 0.2 - 1e-6:                               # the drives alone, no bridge cycle
        rig.net.pump(t)
        t += rig.dt
    assert all(d.state is P.State.OPERATION_ENABLED for d in drives) and not any(d.watch_events for d in drives)
    rig.net.pump(last + 0.2 + 1e-3)
    assert all(d.state is P.State.FAULT and d.watch_events == 1 for d in drives)
    assert all(d.ref == d.q for d in drives)                   # holding where it is
    rig.k = int(round((last + 0.2 + 2e-3 - 1.0) / rig.dt))     # the bridge's loop again, later
    rig.until(lambda: rig.b.state is TeleopState.FAULT, 3, "FAULT")
    faults = [e.message for e in rig.b.events if e.level is Level.FAULT]
    assert len(faults) == 1 and "EMCY 0x8130 life guard or heartbeat error" in faults[0], faults
    rig.b.enable()
    rig.until(lambda: rig.b.state in (TeleopState.ALIGNING, TeleopState.FOLLOWING), 2000, "re-enabled")
    assert all(d.state is P.State.OPERATION_ENABLED for d in drives)
    rig.cycle(200)                                              # 0.4 s: heartbeats again, no new fault
    assert all(d.watch_events == 1 for d in drives) and rig.b.state is not TeleopState.FAULT


def test_an_orderly_stop_clears_the_watch_so_no_drive_faults_afterwards(rig):
    _following(rig)
    for dev in rig.system.slaves:
        with rig.net.serving():
            assert dev.deactivate().ok, dev.status.message
    drives = rig.net.all_drives()
    assert {d.od[(P.HEARTBEAT_CONSUMER, 1)] for d in drives} == {0}
    rig.net.pump(1.0 + rig.k * rig.dt + 5.0)
    assert not any(d.watch_events for d in drives) and not any(d.state is P.State.FAULT for d in drives)


def test_with_the_watch_off_no_heartbeat_is_sent_and_0x1016_is_cleared():
    data = _data()
    data["can"]["bridge_heartbeat_timeout_s"] = 0.0
    rig = Rig(W.parse(data, "infant-can.toml", base_dir=CONFIGS))
    try:
        for d in rig.net.all_drives():
            d.od[(P.HEARTBEAT_CONSUMER, 1)] = (127 << 16) | 100    # a drive left watching by an earlier run
        _following(rig)
        assert [dev.heartbeats_sent for dev in rig.system.slaves] == [0, 0]
        assert {d.od[(P.HEARTBEAT_CONSUMER, 1)] for d in rig.net.all_drives()} == {0}
    finally:
        rig.close()


def test_the_sim_drives_watch_starts_with_the_watched_nodes_heartbeat_only():
    d = sim_can.SimDrive(3)
    sent = []
    d.send = lambda cob, data: sent.append((cob, bytes(data)))
    d._write(P.HEARTBEAT_CONSUMER, 1, (0x7F << 16) | 100)
    d._write(P.ABORT_CONNECTION, 0, 1)
    assert d._write(P.HEARTBEAT_CONSUMER, 0, 2) == 0x06010002     # the count is read-only
    d.tick(10.0)
    assert d.watch_deadline() is None                              # no heartbeat yet: not watching
    d.on_frame(P.HEARTBEAT_BASE + 0x7E, bytes([5]), 10.0)          # another node's heartbeat
    d.on_frame(P.HEARTBEAT_BASE + 0x7F, bytes([5, 0]), 10.0)       # wrong DLC
    assert d.watch_deadline() is None
    d.on_frame(P.HEARTBEAT_BASE + 0x7F, bytes([5]), 10.0)
    assert d.watch_deadline() == pytest.approx(10.1)
    d.tick(10.1)
    assert d.state is not P.State.FAULT and not sent
    d.tick(10.1001)
    assert d.state is P.State.FAULT and d.watch_events == 1
    assert sent == [(P.EMCY_BASE + 3, (0x8130).to_bytes(2, "little") + bytes([0x11]) + bytes(5))]
    d.tick(20.0)                                                   # one event per silence
    assert d.watch_events == 1 and len(sent) == 1


def _enabled_sim_drive(abort, behaviour):
    d = sim_can.SimDrive(3)
    sent = []
    d.send = lambda cob, data: sent.append((cob, bytes(data)))
    for index, sub, value in ((P.HEARTBEAT_CONSUMER, 1, (0x7F << 16) | 100), (P.ABORT_CONNECTION, 0, abort),
                              (P.ERROR_BEHAVIOUR, 1, behaviour), (P.MODES_OF_OPERATION, 0, 8)):
        assert d._write(index, sub, value) == 0
    d._nmt(P.NMT_START)
    d.state = P.State.OPERATION_ENABLED
    d.on_frame(P.HEARTBEAT_BASE + 0x7F, bytes([5]), 0.0)
    sent.clear()
    d.tick(0.2)
    return d, sent


@pytest.mark.parametrize("abort, state", [(0, "OPERATION ENABLED"), (1, "FAULT"), (2, "SWITCH ON DISABLED"),
                                          (3, "QUICK STOP ACTIVE")])
def test_the_sim_drives_reaction_to_a_lost_bridge_is_its_0x6007(abort, state):
    """0x6007 as CiA 402 defines it (0 none, 1 fault, 2 disable voltage, 3 quick stop): as shipped
    by many vendors (0) a lost heartbeat is only an EMCY and the drive stays energized, which is
    why configure sets 1."""
    d, sent = _enabled_sim_drive(abort, 1)
    assert d.state.value == state and d.nmt == P.HB_OPERATIONAL
    assert (P.EMCY_BASE + 3, (0x8130).to_bytes(2, "little") + bytes([0x11, 0, 0, 0, 0, 0])) in sent


@pytest.mark.parametrize("behaviour, nmt", [(0, P.HB_PRE_OP), (1, P.HB_OPERATIONAL), (2, P.HB_STOPPED)])
def test_the_sim_drives_nmt_change_on_a_lost_bridge_is_its_0x1029(behaviour, nmt):
    d, _ = _enabled_sim_drive(1, behaviour)
    assert d.nmt == nmt and d.state is P.State.FAULT


def test_a_drive_left_at_the_factory_reaction_would_stay_energized_so_configure_sets_it(rig):
    """The sim's drives start as many leave the factory (0x6007 = 0, 0x1029:1 = 0); configure
    sets 0x6007 = 1 and 0x1029:1 = 1 on every one, so a lost bridge is a FAULT and the drive
    stays NMT operational (an enable recovers without a restart)."""
    drives = rig.net.all_drives()
    assert {(d.od[(P.ABORT_CONNECTION, 0)], d.od[(P.ERROR_BEHAVIOUR, 1)]) for d in drives} == {(0, 0)}
    with rig.net.serving():
        assert rig.b.startup(), [e.message for e in rig.b.events]
    assert {(d.od[(P.ABORT_CONNECTION, 0)], d.od[(P.ERROR_BEHAVIOUR, 1)]) for d in drives} == {(1, 1)}


def test_a_heartbeat_on_the_bridges_node_from_another_device_is_a_fault(rig):
    _following(rig)
    other = can.Bus(interface="virtual", channel=rig.wc.can.buses[0].channel)
    try:
        other.send(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False))
        rig.until(lambda: rig.b.state is TeleopState.FAULT, 3, "FAULT")
    finally:
        other.shutdown()
    faults = [e.message for e in rig.b.events if e.level is Level.FAULT]
    assert len(faults) == 1 and "bus left-a: another device sends heartbeats as node 127, the bridge's own"         in faults[0], faults


def test_while_disabled_or_faulted_the_heartbeat_goes_on(rig):
    """The heartbeat says the bridge's loop runs, whatever its state: 0.6 s DISABLED, then 0.6 s
    in FAULT, and no drive faults on the watch; an enable then follows again."""
    _following(rig)
    rig.b.disable()
    rig.cycle(300)
    drives = rig.net.all_drives()
    assert not any(d.watch_events for d in drives) and rig.b.state is TeleopState.DISABLED
    rig.b.enable()
    rig.until(lambda: rig.b.state is TeleopState.FOLLOWING, 3000, "FOLLOWING")
    rig.net.drive("left-b", 5).inject("emcy", 0x2310, 0x03)
    rig.until(lambda: rig.b.state is TeleopState.FAULT, 3, "FAULT")
    rig.cycle(300)
    assert not any(d.watch_events for d in drives)
    rig.net.drive("left-b", 5).clear()
    rig.b.enable()
    rig.until(lambda: rig.b.state in (TeleopState.ALIGNING, TeleopState.FOLLOWING), 2000, "re-enabled")


def test_a_second_run_of_the_same_devices_energizes_nothing_before_its_loop(rig):
    """deactivate, then configure and activate the same devices again (a restart in one process):
    the second set-up sends no heartbeat (the watch would start and then lapse before the loop)
    and leaves the drives at SWITCHED ON until the new loop's first heartbeat."""
    _following(rig)
    devs = rig.system.slaves
    with rig.net.serving():
        for dev in devs:
            assert dev.deactivate().ok, dev.status.message
        sent = [dev.heartbeats_sent for dev in devs]
        for dev in devs:
            assert dev.configure().ok and dev.activate().ok, dev.status.message
        assert [dev.heartbeats_sent for dev in devs] == sent
    drives = rig.net.all_drives()
    assert {d.state for d in drives} == {P.State.SWITCHED_ON}
    assert {d.od[(P.HEARTBEAT_CONSUMER, 1)] for d in drives} == {(127 << 16) | 200}


def test_deactivate_leaves_the_watch_on_a_drive_it_could_not_de_energize(rig):
    """The final Shutdown cycle fails on bus left-a (ENOBUFS): its drives are still OPERATION
    ENABLED and left-b's got the quick-stop of that failure (QUICK STOP ACTIVE, energized), so
    all of the left arm's keep their watch (and fault 200 ms later); the right arm's drives,
    de-energized, have it cleared. Said in a notice."""
    _following(rig)
    dev = rig.system.slaves[0]
    link = dev.links["left-a"]
    _fail_sends(link)
    with rig.net.serving():
        for d in rig.system.slaves:
            d.deactivate()
    del link.bus.send
    for bus, ds in rig.net.drives.items():
        for dd in ds:
            watched = dd.od[(P.HEARTBEAT_CONSUMER, 1)]
            if bus.startswith("left"):
                want = P.State.OPERATION_ENABLED if bus == "left-a" else P.State.QUICK_STOP_ACTIVE
                assert dd.state is want and watched == (127 << 16) | 200, (bus, dd.node, dd.state)
            else:
                assert dd.state is P.State.READY_TO_SWITCH_ON and watched == 0, (bus, dd.node, dd.state)
    notes = dev.take_notices()
    assert any("still watching the bridge's heartbeat, so faulting when it stops: node 1 on bus left-a" in n
               for n in notes), notes
    t = 1.0 + rig.k * rig.dt
    for d in rig.net.drives["left-a"]:
        d.on_frame(0x77F, bytes([5]), t)      # (serving() reset the drives' clocks) a last heartbeat
    rig.net.pump(t + 0.201)
    assert {d.state for d in rig.net.drives["left-a"]} == {P.State.FAULT}


def test_an_orderly_bridge_shutdown_clears_every_watch_before_any_bus_closes():
    """Bridge.shutdown deactivates every device (Shutdown, the watch cleared) before it shuts any
    down: a robot whose buses take 0.25 s to close (a remote bus's close waits up to 1 s) keeps no
    other robot's drives watching a heartbeat that ended with the loop (review hR2, finding 5).
    On the real clock, the drives served by threads."""
    import threading

    rig = Rig()
    stop = threading.Event()
    th = threading.Thread(target=rig.net.run_forever, args=(stop,), daemon=True)
    th.start()
    try:
        assert rig.b.startup(), [e.message for e in rig.b.events]
        rig.b.enable()
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 0.4:
            rig.b.step(k, time.monotonic())
            k += 1
            time.sleep(0.002)
        drives = rig.net.all_drives()
        assert any(d.watched_t is not None for d in drives)          # watching the loop's heartbeat
        first = rig.system.slaves[0]
        slow_close = first.shutdown

        def slow():
            time.sleep(0.25)
            return slow_close()
        first.shutdown = slow
        rig.b.shutdown()
        time.sleep(0.3)
        assert not any(d.watch_events for d in drives), [(d.node, d.watch_events) for d in drives]
        assert {d.od[(P.HEARTBEAT_CONSUMER, 1)] for d in drives} == {0}
    finally:
        stop.set()
        th.join(2.0)
        rig.net.close()


def test_an_orderly_stop_after_a_fault_powers_the_quick_stopped_drives_off_and_clears_their_watch(rig):
    """After a FAULT every drive of the robot is in QUICK STOP ACTIVE (energized, holding);
    Shutdown (0x06) does not leave that state in CiA 402, disable voltage (0x00) does: deactivate
    sends it there, so the drives end SWITCH ON DISABLED and their watch is cleared."""
    _following(rig)
    rig.net.drive("left-b", 5).inject("emcy", 0x2310, 0x03)
    rig.until(lambda: rig.b.state is TeleopState.FAULT, 3, "FAULT")
    rig.cycle(5)
    left = [d for bus, ds in rig.net.drives.items() if bus.startswith("left") for d in ds if d.node != 5]
    assert {d.state for d in left} == {P.State.QUICK_STOP_ACTIVE}
    with rig.net.serving():
        rig.system.slaves[0].deactivate()       # (its status stays the FAULT's)
    assert {d.state for d in left} == {P.State.SWITCH_ON_DISABLED}
    assert {d.od[(P.HEARTBEAT_CONSUMER, 1)] for d in left} == {0}


# ----------------------------------------------------------------------------- review hR3
def _reboot(d, autostart):
    """A drive power-cycles (review hR3): its objects back to their power-on values (0x1016:1 = 0,
    0x6007 = 0, 0x1029:1 = 0), SWITCH ON DISABLED, the boot-up heartbeat; with ``autostart`` it
    goes NMT operational by itself (a mapping stored at commissioning, say)."""
    stored = {k: v for k, v in d.od.items() if 0x1400 <= k[0] <= 0x1A01 or k[0] in (0x6060, 0x6061, 0x1017)}
    d._nmt(P.NMT_RESET_NODE)
    assert d.od[(P.HEARTBEAT_CONSUMER, 1)] == 0 and d.od[(P.ABORT_CONNECTION, 0)] == 0
    if autostart:                  # the PDO mapping, CSP and the heartbeat as stored at commissioning
        d.od.update(stored)
        d._nmt(P.NMT_START)


@pytest.mark.parametrize("while_disabled", [False, True])
def test_a_drive_that_reboots_is_a_fault_that_only_a_restart_clears(rig, while_disabled):
    """A rebooted drive has lost its configuration and its watch on the bridge: the boot-up
    heartbeat is a FAULT (also while DISABLED), an enable does not clear it (an enable would
    energize the drive unwatched), and not_ready says to restart."""
    _following(rig)
    if while_disabled:
        rig.b.disable()
        rig.cycle(20)
    d = rig.net.drive("left-a", 1)
    _reboot(d, autostart=True)
    rig.cycle(3)
    dev = rig.system.slaves[0]
    assert dev.fault_reason is not None and "node 1 on bus left-a (joint 1): rebooted" in dev.fault_reason
    rig.b.enable()
    rig.cycle(300)
    assert d.state is not P.State.OPERATION_ENABLED and rig.b.state is not TeleopState.FOLLOWING
    assert "restart the bridge" in dev.not_ready(1.0 + rig.k * rig.dt, 1.0)


def test_after_a_watch_lapse_an_enable_energizes_only_after_a_new_heartbeat(rig):
    """Bus left-a's sends fail for 0.3 s: its drives fault on the watch (their consumer then waits
    for the next heartbeat). The bus comes back just after a heartbeat slot and the operator
    enables: no drive is ever OPERATION ENABLED without its watch running (the enable re-arms the
    walk on a heartbeat sent after it)."""
    _following(rig)
    dev = rig.system.slaves[0]
    link = dev.links["left-a"]
    _fail_sends(link)
    rig.cycle(150)
    a = rig.net.drives["left-a"]
    assert all(d.state is P.State.FAULT and d.watched_t is None for d in a)
    nxt = dev._hb_next
    while dev._hb_next == nxt:                 # just past a heartbeat slot (it failed on left-a)
        rig.cycle(1)
    del link.bus.send
    rig.b.enable()
    for _ in range(60):
        rig.cycle(1)
        assert not [d.node for d in rig.net.all_drives() if d.state is P.State.OPERATION_ENABLED and d.watched_t is None]
    assert {d.state for d in a} == {P.State.OPERATION_ENABLED}


def test_a_disable_after_a_fault_powers_the_quick_stopped_drives_off(rig):
    _following(rig)
    rig.net.drive("left-b", 5).inject("emcy", 0x2310, 0x03)
    rig.until(lambda: rig.b.state is TeleopState.FAULT, 3, "FAULT")
    rig.net.drive("left-b", 5).clear()
    rig.b.disable()
    rig.cycle(20)
    assert rig.b.state is TeleopState.DISABLED
    left = [d for bus, ds in rig.net.drives.items() if bus.startswith("left") for d in ds if d.node != 5]
    assert {d.state for d in left} == {P.State.SWITCH_ON_DISABLED}


def test_when_one_robot_fails_to_start_the_other_is_not_energized():
    """Bridge.startup goes on after a device fails (every failure is reported) and the bridge is
    in FAULT: the robot that did start stays at SWITCHED ON (activate leaves the last step to an
    enable), never OPERATION ENABLED, however long the loop runs."""
    r = Rig()
    try:
        def boom():
            raise RuntimeError("injected configure failure")
        r.system.slaves[1].on_configure = boom
        with r.net.serving():
            assert not r.b.startup()
        r.cycle(200)
        assert r.b.state is TeleopState.FAULT
        left = [d for bus, ds in r.net.drives.items() if bus.startswith("left") for d in ds]
        assert {d.state for d in left} == {P.State.SWITCHED_ON}
    finally:
        r.close()


@pytest.mark.parametrize("period, watch, ok", [(0.002, 0.019, False), (0.002, 0.02, True), (0.003, 0.029, False),
                                               (0.003, 0.03, True), (0.002, 0.0, True)])
def test_a_watch_shorter_than_20_ms_or_10_periods_is_a_config_error(period, watch, ok):
    data = _data()
    data["loop"]["period_s"] = period
    data["can"]["bridge_heartbeat_timeout_s"] = watch
    if ok:
        W.parse(data, "x.toml", base_dir=CONFIGS)
    else:
        with pytest.raises(W.ConfigError) as info:
            W.parse(data, "x.toml", base_dir=CONFIGS)
        assert any(e.path == "can.bridge_heartbeat_timeout_s" and "too short a watch" in e.message
                   for e in info.value.errors), str(info.value)


def test_a_bus_whose_sync_failed_gets_no_heartbeat(rig):
    rig.start()
    link = rig.system.slaves[0].links["left-b"]
    real = link.bus.send

    def send(msg, timeout=None):
        if msg.arbitration_id == P.SYNC_ID:
            raise can.CanOperationError("ENOBUFS")
        return real(msg, timeout)
    link.bus.send = send
    rig.cycle(3)
    assert all(d.watched_t is None for d in rig.net.drives["left-b"])
    assert all(d.watched_t is not None for d in rig.net.drives["left-a"])


def test_an_enable_re_arms_the_walk_on_a_heartbeat_sent_after_it(rig):
    """The heartbeats on bus left-a are lost on the way for 0.3 s (the sends succeed: a wire
    problem the controller does not report), so its drives fault on the watch and wait for the
    next heartbeat. An enable just past a heartbeat slot: the walk energizes no drive before a
    heartbeat sent after the enable, so no drive is OPERATION ENABLED with its watch not running."""
    _following(rig)
    dev = rig.system.slaves[0]
    a = rig.net.drives["left-a"]
    hear = {d: d.on_frame for d in a}
    for d in a:
        d.on_frame = (lambda real: lambda cob, data, now: None if cob == 0x77F else real(cob, data, now))(hear[d])
    rig.cycle(150)
    assert all(d.state is P.State.FAULT and d.watched_t is None for d in a)
    for d in a:
        d.on_frame = hear[d]
    nxt = dev._hb_next
    while dev._hb_next == nxt:                 # just past a heartbeat slot (not heard on left-a)
        rig.cycle(1)
    rig.b.enable()
    for _ in range(60):
        rig.cycle(1)
        assert not [d.node for d in rig.net.all_drives() if d.state is P.State.OPERATION_ENABLED and d.watched_t is None]
    assert {d.state for d in a} == {P.State.OPERATION_ENABLED}


def test_a_heartbeat_on_the_bridges_node_heard_in_the_set_up_fails_the_activate():
    """Another device on the bridge's node, heard in the set-up (here between configure and
    activate): activate fails naming it, rather than clearing the fault it was (review hR3)."""
    wc = _wc()
    net = sim_can.network_for(wc)
    dev = A.build(wc).slaves[0]
    other = can.Bus(interface="virtual", channel=wc.can.buses[0].channel)
    try:
        with net.serving():
            assert dev.configure().ok
            other.send(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False))
            st = dev.activate()
        assert not st.ok and "bus left-a: another device sends heartbeats as node 127" in st.message, st.message
        assert not any(d.state is P.State.SWITCHED_ON for d in net.all_drives())
    finally:
        other.shutdown()
        dev.shutdown()
        net.close()


# ----------------------------------------------------------------------------- SYNC skew
class _SkewClock:
    """The driver's skew clock for a test: 1 us per read, plus the pauses injected."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        self.t += 1e-6
        return self.t


def _pause_before_second_bus(dev, pauses: list):
    """Each of the next cycles' sends pauses ``pauses.pop(0)`` s (on the driver's skew clock)
    before the robot's second bus (a host pause between two buses' writes), none once the list is
    empty. Virtual buses are served at the simulated instant (the driver measures no skew there):
    these sends are timed as on a wire, on a clock of the test's (the machine's load plays no part)."""
    link = dev._link_axes[1][0]
    hold = link.hold
    clock = dev._skew_clock = _SkewClock()

    def paused_hold():
        if pauses:
            clock.t += pauses.pop(0)
        hold()

    link.hold = paused_hold


def test_a_reading_whose_syncs_left_the_buses_apart_is_held_back_and_a_run_of_them_trips_the_watchdog(rig):
    """The left arm's axes are on two buses. A cycle whose second bus's SYNC left 3 ms after the
    first's (over can.max_sync_skew_s, 0.5 ms) gives no new joint sample at the next read (its
    axes were sampled 3 ms apart: a pose the arm never held); the last sample stays, the round is
    counted, a notice says why, and the next coherent round is published. A run of skewed
    rounds is a stale robot: FAULT by the staleness watchdog, not readings of poses never held."""
    _following(rig)
    b, dev = rig.b, rig.system.slaves[0]
    assert len(dev._link_axes) == 2 and rig.wc.can.max_sync_skew_s == 0.0005
    taken = []                        # every notice the driver gives (the event log folds repeats)
    take = dev.take_notices
    dev.take_notices = lambda: taken.extend(out := take()) or out
    pauses = []
    _pause_before_second_bus(dev, pauses)
    seqs = []
    for k in range(6):
        if k == 2:
            pauses.append(0.003)          # the write of cycle 2: its round answers at read 3
        rig.cycle()
        seqs.append(b.slave_snaps[0].seq)
    steps = np.diff(seqs).tolist()
    assert steps == [1, 0, 1, 1, 1] or steps == [1, 1, 0, 1, 1], (steps, seqs)
    assert dev.skewed_rounds == 1
    notes = [e.message for e in b.events if e.source == dev.name and "held back" in e.message]
    assert len(notes) == 1 and "apart (limit 0.50 ms)" in notes[0], notes
    assert b.state is TeleopState.FOLLOWING and rig.system.slaves[1].skewed_rounds == 0
    pauses.extend([0.003, 0.0, 0.003, 0.0, 0.003, 0.0])  # three more, apart: the watchdog holds
    rig.cycle(6)
    assert dev.skewed_rounds == 4 and b.state is TeleopState.FOLLOWING
    # one notice for the four (at most one every SKEW_NOTICE_INTERVAL_S: the event log folds a
    # device's notices within a second, so more would hide its other notices)
    assert len([m for m in taken if "held back" in m]) == 1, taken
    pauses.extend([0.003] * 10)
    rig.cycle(10)
    assert b.state is TeleopState.FAULT
    assert "left" in b.fault_reason and ("old" in b.fault_reason or "no new sample" in b.fault_reason), b.fault_reason
    assert dev.skewed_rounds >= 6


def test_with_the_skew_check_off_every_complete_round_is_published():
    """can.max_sync_skew_s = 0: the same pauses hold nothing back. (And on virtual buses, which
    sim-can serves in this process at the simulated instant, nothing is measured at all.)"""
    data = _data()
    data["can"]["max_sync_skew_s"] = 0.0
    r = Rig(W.parse(data, "infant-can.toml", base_dir=CONFIGS))
    try:
        _following(r)
        dev = r.system.slaves[0]
        _pause_before_second_bus(dev, [0.003] * 3)
        assert dev._skew_clock is not None
        seqs = []
        for _ in range(5):
            r.cycle()
            seqs.append(r.b.slave_snaps[0].seq)
        assert np.diff(seqs).tolist() == [1, 1, 1, 1] and dev.skewed_rounds == 0
        assert r.b.state is TeleopState.FOLLOWING
    finally:
        r.close()


def test_on_virtual_buses_no_skew_is_measured(rig):
    """Virtual buses are served in this process at the cycle's simulated instant: a host pause
    between two buses' sends holds no reading back there (the in-process tests stay independent
    of the machine's load), while every other interface is timed (test above)."""
    _following(rig)
    dev = rig.system.slaves[0]
    assert dev._skew_clock is None
    link = dev._link_axes[1][0]
    hold = link.hold
    link.hold = lambda: (time.sleep(0.003), hold())
    seqs = []
    for _ in range(4):
        rig.cycle()
        seqs.append(rig.b.slave_snaps[0].seq)
    assert np.diff(seqs).tolist() == [1, 1, 1] and dev.skewed_rounds == 0


def test_the_skew_counts_from_each_buss_sync_not_from_the_end_of_its_write(rig):
    """A pause inside the first bus's write, after its SYNC was queued (a loopback SYNC is stamped
    when queued, and a drive on a wire takes it when it leaves), splits the two SYNCs just the
    same: the reading is held back. (Timed after each bus's write instead, the pause would hide
    in the first bus's time: measured, that let 0.08-0.19 mm crossings of the entry sphere through
    in the two-process peg transfer.)"""
    _following(rig)
    dev = rig.system.slaves[0]
    clock = dev._skew_clock = _SkewClock()
    link = dev._link_axes[0][0]
    flush = link.flush
    pause = [0.003]

    def paused_flush():
        flush()
        if pause:
            clock.t += pause.pop()

    link.flush = paused_flush
    seqs = []
    for _ in range(4):
        rig.cycle()
        seqs.append(rig.b.slave_snaps[0].seq)
    assert dev.skewed_rounds == 1 and np.diff(seqs).tolist().count(0) == 1, seqs


def _pump_bus(net, name, now):
    """SimCanNetwork.pump for one bus only."""
    bus, drives = net.buses[name], net.drives[name]
    while (m := bus.recv(timeout=0.0)) is not None:
        if m.is_error_frame or m.is_extended_id or m.is_remote_frame:
            continue
        for d in drives:
            d.on_frame(m.arbitration_id, bytes(m.data), now)
    for d in drives:
        d.tick(now)


def _pump_all_but(net, skip, now):
    for name in net.buses:
        if name != skip:
            _pump_bus(net, name, now)


def test_a_skewed_round_answered_late_is_held_back_too():
    """A cycle whose SYNCs left 3 ms apart and whose late bus also answers late (a host pause, or
    a lagging sim-can bus thread): the next read is incomplete, and the read after it is complete
    but mixes rounds (one bus answering SYNC k+1, the other SYNC k). It is judged by the widest
    skew since the last complete reading, so it is held back (a review found it published,
    judged by cycle k+1's 2 us)."""
    rig = Rig()
    try:
        _following(rig)
        b, dev = rig.b, rig.system.slaves[0]
        late_bus = dev._link_axes[1][0].name          # "left-b"
        pauses = []
        _pause_before_second_bus(dev, pauses)
        seq0 = b.slave_snaps[0].seq

        def t():
            return 1.0 + rig.k * rig.dt

        # cycle k: the second bus's SYNC leaves 3 ms after the first's (over the 0.5 ms limit)
        b.read(rig.k, t()); b.update()
        pauses.append(0.003)
        b.write(); b.publish()
        assert dev._sync_skew > 0.0029
        _pump_all_but(rig.net, late_bus, t())         # the late bus's drives answer only later
        rig.k += 1
        # cycle k+1: the late bus's axes have not answered yet -> incomplete, nothing published
        b.read(rig.k, t()); b.update()
        assert b.slave_snaps[0].seq == seq0 + 1       # (the round before k, published normally)
        seq1 = b.slave_snaps[0].seq
        _pump_bus(rig.net, late_bus, t())             # now they answer SYNC k (sampled 3 ms late)
        b.write(); b.publish()                        # cycle k+1's SYNCs: no pause, ~2 us apart
        _pump_all_but(rig.net, late_bus, t())
        rig.k += 1
        # cycle k+2: first bus answered SYNC k+1, late bus SYNC k: complete, judged by cycle k+1's skew
        b.read(rig.k, t())
        published = b.slave_snaps[0].seq - seq1
        # the round whose SYNCs left 3 ms apart was never held back:
        assert dev.skewed_rounds == 1, (
            f"the skewed round went out as a joint sample (skewed_rounds={dev.skewed_rounds}, "
            f"{published} new sample at read k+2)")
        assert published == 0
    finally:
        rig.close()


def test_on_a_real_bus_each_syncs_instant_counts_the_rpdos_queued_ahead_of_it():
    """SocketCAN (or any adapter): a bus's SYNC reaches the drives after the RPDOs written ahead
    of it, 115 bit each (worst-case stuffing) at the bus's bitrate: 4 axes on one bus at 1 Mbit/s
    are 0.46 ms, 3 on the other 0.345 ms. The simulated transports take a frame when written."""
    data = _data()
    for i, b in enumerate(data["can"]["buses"]):
        b["interface"], b["channel"] = "socketcan", f"can{i}"
    wc = W.parse(data, "infant-can.toml", base_dir=CONFIGS)
    dev = A.build(wc).slaves[0]
    per = {link.name: sum(1 for ax in dev.axes if ax.link is link) for link in dev.links.values()}
    for name, n in per.items():
        bitrate = next(b.bitrate for b in wc.can.buses if b.name == name)
        assert dev._wire_s[name] == pytest.approx(n * S.frame_bits(S.RPDO_BYTES) / bitrate, rel=1e-12)
    assert S.frame_bits(S.RPDO_BYTES) == 115 and sorted(per.values()) == [3, 4]
    r = Rig()                       # virtual buses: no wire time
    try:
        assert set(r.system.slaves[0]._wire_s.values()) == {0.0}
    finally:
        r.close()


def test_a_split_made_on_the_wire_is_held_back_whichever_bus_is_written_first(rig):
    """The SYNC instants are the earliest and the latest over the buses, not the first and the
    last written: the second bus written with no wire time, the first with 0.6 ms of RPDOs
    ahead of its SYNC, are 0.6 ms apart (over the 0.5 ms limit): held back."""
    _following(rig)
    dev = rig.system.slaves[0]
    dev._skew_clock = _SkewClock()
    first_bus = dev._link_axes[0][0].name
    dev._wire_s = {name: (0.0006 if name == first_bus else 0.0) for name in dev._wire_s}
    seqs = []
    for _ in range(3):
        rig.cycle()
        seqs.append(rig.b.slave_snaps[0].seq)
    assert dev.skewed_rounds >= 2 and np.diff(seqs).tolist() == [0, 0], (dev.skewed_rounds, seqs)


def _on_socketcan(data, left_a_axes):
    """The buses on SocketCAN (can0..), the left arm's first ``left_a_axes`` axes on left-a and
    the rest on left-b."""
    for i, b in enumerate(data["can"]["buses"]):
        b["interface"], b["channel"] = "socketcan", f"can{i}"
    for j, ax in enumerate(data["robots"][0]["device"]["axes"]):
        ax["bus"] = "left-a" if j < left_a_axes else "left-b"
        ax["node"] = j + 1
    return data


def test_a_robot_whose_syncs_the_wire_splits_beyond_the_limit_is_refused_naming_it():
    """6 axes on one real bus and 1 on the other (1 Mbit/s, no velocity PDO, so that the bus
    load passes): the SYNCs leave 0.575 ms apart on the
    wire every cycle, over can.max_sync_skew_s (0.5 ms): no reading would ever be published, so
    the file is refused with the split per bus and what to do. 4 + 3 (the shipped split, 0.115
    ms), a raised limit, or the simulated transports pass."""
    with pytest.raises(W.ConfigError) as info:
        W.parse(_on_socketcan(_data(velocity_pdo=False), 6), "run.toml", base_dir=CONFIGS)
    msgs = [e.message for e in info.value.errors if e.path == "robots[0].device.axes"]
    assert msgs and "0.575 ms apart on the wire" in msgs[0] and "left-a 0.690 ms, left-b 0.115 ms" in msgs[0], msgs
    assert "balance its axes over the buses" in msgs[0]
    W.parse(_on_socketcan(_data(velocity_pdo=False), 4), "run.toml", base_dir=CONFIGS)
    raised = _on_socketcan(_data(velocity_pdo=False), 6)
    raised["can"]["max_sync_skew_s"] = 0.001
    W.parse(raised, "run.toml", base_dir=CONFIGS)
    sim = _data(velocity_pdo=False)                                       # virtual buses: no wire split
    for j, ax in enumerate(sim["robots"][0]["device"]["axes"]):
        ax["bus"], ax["node"] = ("left-a" if j < 6 else "left-b"), j + 1
    W.parse(sim, "run.toml", base_dir=CONFIGS)
