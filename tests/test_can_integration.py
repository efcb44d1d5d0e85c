"""The bridge and the simulated CiA 402 drives (`teleop-bridge sim-can`) as two processes, over
sim-can's loopback transport on 127.0.0.1 (the shipped file's buses): the infant peg transfer end
to end on the real clock, faults injected in the sim-can process and caught by the bridge, and
sim-can's errors and exit.

Timing on these shared 2-core VMs (the bridge, sim-can and the test compete for two cores with
other jobs): the runs use the shipped 2 ms period (over python-can-remote, one websocket message
per frame, 2 ms did not hold here and the runs used 5 ms; the loopback transport sends a cycle's
frames in one write), but the watchdogs at the schema's cap, 50 ms (the shipped 6 ms faulted
twice in two runs here on one late TPDO round, in the first second, with another job loading the
machine), a TPDO budget of 25 SYNCs (50 ms at 2 ms; 3 on a real bus; at 10 SYNCs, 20 ms, one
run in eight faulted on a late round), 100 ms drive heartbeat timeouts and no velocity PDO (14
frames fewer per cycle). No SCHED_FIFO: a FIFO bridge pinned to a CPU would starve sim-can's
threads on that CPU."""
import json
import os
import pathlib
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("can_remote")

from bridge import assemble as A  # noqa: E402
from bridge import workcell as W  # noqa: E402
from bridge.bench_can import SimCanProcess, free_ports, workcell_text  # noqa: E402
from bridge.teleop import TeleopState  # noqa: E402
from conftest import RealClockLoop, real_clock_retry, shipped_variant, wait_for_process  # noqa: E402

# The two sim-can runs on the real clock (two processes, a websocket each way, 50 ms watchdogs)
# pass alone but starve in the full suite on a 2-core VM (a stream 50 ms late: FAULT, the watchdog
# doing its job). They run with `make test-sim-can` (TELEOP_BRIDGE_SIM_CAN=1), not in `make test`.
SIM_CAN_REAL_CLOCK = pytest.mark.skipif(not os.environ.get("TELEOP_BRIDGE_SIM_CAN"),
                                        reason="real-clock sim-can run: make test-sim-can")
from drivers.can402 import protocol as P  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parent.parent
# the bench's workcell (bench_can.LOOSE: 50 ms watchdogs, 25 SYNCs, 100 ms heartbeats) at the
# shipped 2 ms, with the velocity PDO off: 14 frames fewer per cycle through sim-can
SLOWER = {"velocity_pdo = true": "velocity_pdo = false"}
ONE_TRANSFER = {"transfers = 3": "transfers = 1"}
PERIOD_S = 0.002                # the shipped file's


def _workcell(folder, extra=None, ports=None) -> tuple[pathlib.Path, list[int]]:
    ports = ports or free_ports(4)
    path = folder / "infant-can-variant.toml"
    path.write_text(workcell_text(ports, PERIOD_S, {**SLOWER, **(extra or {})}))
    return path, ports


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))


class SimCan(SimCanProcess):
    """`teleop-bridge sim-can` in a subprocess (stderr to a file, injections through its stdin)."""

    def __init__(self, tmp_path, cfg, *extra: str):
        super().__init__(cfg, tmp_path, *extra)

    def wait_for(self, pred, timeout: float, what: str):
        return wait_for_process(self.proc, pred, timeout, what, lambda: self.stderr, "sim-can")

    def close(self) -> tuple[int, dict]:
        """SIGTERM, then the exit status and the stats."""
        stats = self.stop()
        return self.proc.returncode, stats


def _bridge_run(tmp_path, cfg, duration) -> tuple[int, dict, str]:
    summary = tmp_path / "summary.json"
    p = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--duration", str(duration),
                        "--quiet", "--out", str(tmp_path / "out"), "--summary", str(summary)],
                       capture_output=True, text=True, timeout=duration + 120, cwd=tmp_path, env=_env())
    return p.returncode, json.loads(summary.read_text()) if summary.exists() else {}, p.stderr


@SIM_CAN_REAL_CLOCK
@real_clock_retry()
def test_infant_peg_transfer_end_to_end_on_sim_can(tmp_path):
    """sim-can and `teleop-bridge run` as two processes on the real clock, the file switched to
    sim-can's ports only: the arms follow to the end and the same fixture checks as in simulated
    time hold, with tolerances for the transport (stated at each assertion). One transfer (the
    script is 14.8 s)."""
    cfg, _ = _workcell(tmp_path, ONE_TRANSFER)
    sim = SimCan(tmp_path, cfg)
    try:
        rc, s, err = _bridge_run(tmp_path, cfg, 15.5)
    finally:
        sim_rc, stats = sim.close()
    assert rc == 0, err
    # warnings and faults, but for the readings the driver held back because a host pause split a
    # cycle's SYNCs between an arm's two buses (can.max_sync_skew_s): the driver doing its job
    held = [e for e in s["faults"] if e["code"] == "device_notice" and "held back" in e["message"]]
    others = [e for e in s["faults"] if e not in held]
    assert s["final_state"] == "FOLLOWING" and not others, others
    c = s["constraints"]
    entry = max(c[f"{side}/entry_sphere"]["max_violation_mm"] for side in ("left", "right"))
    planes = max(v["max_violation_mm"] for k, v in c.items() if "/cuboid/" in k)
    # Simulated time asserts 0.05 and 0.014 mm (test_scenarios). The walls meet it here (0.0 in
    # every run); the entry spheres do not, on the readings (the commanded joints never cross):
    # 0.02-0.2 mm before sim-can took a SYNC at its send time and the driver held back the
    # readings of SYNCs split between an arm's buses (axes sampled milliseconds apart, poses the
    # arm never held); after both 0.010-0.047 mm in three runs with the massless simulated master,
    # and 0.071-0.089 mm in three with its mass (2026-12-18, a quiet machine; the same with eta 20,
    # 0.021-0.087, so not the 2 ms chatter of README "Known limits" alone). Bound: 0.25 mm.
    assert entry <= 0.25 and planes <= 0.014, (entry, planes)
    # the operators really pressed: shafts at the entry-sphere boundary, tips at the walls
    assert min(c[f"{side}/entry_sphere"]["max_distance_mm"] for side in ("left", "right")) > 1.9
    assert min(v["min_distance_mm"] for k, v in c.items() if "/cuboid/" in k) < 0.5
    codes = [e["code"] for e in s["events"] if e["source"] == "right"]
    assert "clutched" in codes and codes.count("following") >= 2
    # the readings were the drives': every drive took the bridge's SYNCs and RPDOs all along
    assert sim_rc == 0 and stats["stopped_by"] == "SIGTERM", sim.stderr[-2000:]
    assert len(stats["drives"]) == 14
    for name, d in stats["drives"].items():
        assert d["syncs"] >= 0.9 * s["cycles"] and d["rpdos"] >= 0.9 * s["cycles"], (name, d, s["cycles"])


class _Loop(RealClockLoop):
    """The bridge in this process over sim-can; records the targets each cycle sends."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.sent: list[list[int]] = []

    def record(self, b):
        self.sent.append(list(self.system.slaves[0].targets))

    def fault_after(self, sim, spec, timeout=2.0):
        """Inject ``spec`` in sim-can; the time to the bridge's FAULT and the fault events."""
        n0 = len(self.b.events)
        sim.inject(spec)
        t0 = time.monotonic()
        assert self.run(timeout, lambda b: b.state is TeleopState.FAULT, self.record), \
            f"no FAULT after {spec}: {[e.message for e in self.b.events[n0:]]}\n{sim.stderr[-1500:]}"
        return time.monotonic() - t0, [e for e in self.b.events[n0:] if e.level == "fault"]


# spec, what the fault event says, the time bound after the injection reached sim-can (s)
WIRE_FAULTS = [
    ("left-b:5:emcy:0x4310:0x09", "node 5 on bus left-b (joint 5): EMCY 0x4310 temperature, error register "
     "0x09 (generic, temperature)", 0.1),
    ("left-a:2:following_error", "node 2 on bus left-a (joint 2): EMCY 0x8611 following error", 0.1),
    ("left-b:6:bus_off", "bus left-b: bus-off (controller error frame)", 0.1),
    # the driver's budget (25 SYNCs at 2 ms) and the bridge's staleness watchdog (50 ms) are the same time
    # here: whichever counts first reports it (in tests/test_can402.py the driver's 3 SYNCs do)
    ("left-a:3:tpdo_loss", ("node 3 on bus left-a (joint 3): no TPDO for 25 SYNCs", "joint state is"), 0.05 + 0.1),
    ("left-b:7:heartbeat_loss", "node 7 on bus left-b (joint 7): heartbeat lost", 0.1 + 0.1),
]


def _following_before(loop) -> list[str]:
    """The bridge follows before an injection. A fault that came before it is not the injected one
    (on this 2-core VM a host pause now and then stalls the TPDOs past the 50 ms watchdog): it is
    returned by name, the bridge is enabled again once, and it must follow again."""
    if loop.b.state is TeleopState.FOLLOWING:
        return []
    came = [f"{e.source}: {e.message}" for e in loop.b.events if e.level == "fault"][-1:]
    assert came, f"not following and no fault event: {loop.b.state.name}"
    loop.follow()
    loop.run(0.3, each=loop.record)
    assert loop.b.state is TeleopState.FOLLOWING, came
    return came


@SIM_CAN_REAL_CLOCK
@real_clock_retry()
def test_faults_injected_in_sim_can_are_caught_held_and_recovered_on_enable(tmp_path):
    """Each fault injected in the sim-can process at run time (its stdin): one fault event naming
    the node and the decoded reason, within the watchdog's time plus 0.1 s for the transport and
    this VM; no RPDO target that moves afterwards; every drive of the arm quick-stopped; back to
    following only on an explicit enable. Then sim-can killed: a FAULT naming the lost bus."""
    cfg, _ = _workcell(tmp_path)
    sim = SimCan(tmp_path, cfg)
    loop = None
    try:
        loop = _Loop(cfg)
        loop.follow()
        loop.run(0.5, each=loop.record)
        spurious: list[str] = []
        for spec, text, limit in WIRE_FAULTS:
            spurious += _following_before(loop)
            dt, faults = loop.fault_after(sim, spec)
            assert len(faults) == 1 and faults[0].source == "left", [e.message for e in faults]
            assert any(t in faults[0].message for t in ((text,) if isinstance(text, str) else text)), \
                faults[0].message
            assert dt <= limit, (spec, dt)
            frozen = loop.sent[-1]
            loop.run(0.3, each=loop.record)
            assert all(t == frozen for t in loop.sent[-50:]), spec      # held: no target moves
            dev = loop.system.slaves[0]
            assert all(ax.controlword == P.CW_QUICK_STOP for ax in dev.axes)
            assert loop.b.state is TeleopState.FAULT                     # no recovery by itself
            sim.inject(f"{spec.split(':')[0]}:{spec.split(':')[1]}:clear")
            loop.run(0.2)
            loop.follow()                                                # explicit enable recovers
            loop.run(0.3, each=loop.record)
            assert loop.b.state is TeleopState.FOLLOWING
        # at most one fault of this machine (not injected) in the whole test, and never a silent one
        assert len(spurious) <= 1, spurious
        spurious += _following_before(loop)
        n0 = len(loop.b.events)
        sim.inject("kill")
        assert loop.run(2.0, lambda b: b.state is TeleopState.FAULT)
        faults = [e for e in loop.b.events[n0:] if e.level == "fault"]
        # the next read finds the websocket closed ("receive failed ... is lost"), or, when the kill
        # falls between a read and a write, that write fails first
        assert len(faults) == 1 and ("receive failed" in faults[0].message and "is lost" in faults[0].message
                                     or "send failed" in faults[0].message), [e.message for e in faults]
        assert sim.proc.wait(10) == 9
    finally:
        if loop is not None:
            loop.close()
        sim.close()
    stats = sim.stats_path
    assert not stats.exists()          # killed: no stats


def _cli(tmp_path, *args, timeout=60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=tmp_path, env=_env())


def _listening(pid: int) -> list[tuple[str, int]]:
    """(address, port) of the TCP sockets process ``pid`` listens on (IPv4 and IPv6)."""
    inodes = set()
    for fd in pathlib.Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table in ("tcp", "tcp6"):
        for line in pathlib.Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:             # 0A: LISTEN
                addr, port = f[1].split(":")
                if table == "tcp":
                    ip = socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1])
                else:
                    raw = bytes.fromhex(addr)
                    ip = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
                out.append((ip, int(port, 16)))
    return out


def test_sim_can_stops_on_sigterm_and_writes_its_stats(tmp_path):
    cfg, ports = _workcell(tmp_path)
    sim = SimCan(tmp_path, cfg, "--inject", "right-a:4:tpdo_loss@0.5")
    sim.wait_for(lambda: "inject right-a:4:tpdo_loss@0.5 (scheduled @0.5 s" in sim.stderr, 10,
                 "the scheduled injection")
    # every port sim-can listens on is bound to 127.0.0.1, nothing else (Linux: /proc/net/tcp{,6})
    listening = _listening(sim.proc.pid)
    assert sorted(port for _, port in listening) == sorted(ports), listening
    assert {addr for addr, _ in listening} == {"127.0.0.1"}, listening
    rc, stats = sim.close()
    assert rc == 0
    assert "sim-can: SIGTERM received: stopping (connections closed, buses shut down)" in sim.stderr
    assert stats["stopped_by"] == "SIGTERM" and stats["ports"] == dict(zip(["left-a", "left-b", "right-a", "right-b"],
                                                                           ports))
    assert stats["drives"]["right-a:4"]["injected"] == ["tpdo_loss"]
    assert stats["injections"][0]["spec"] == "right-a:4:tpdo_loss@0.5"
    assert stats["drives"]["left-a:1"]["nmt"] == "pre-operational" and stats["frames"] == 0
    # each drive starts at the file's placement, in its axis's counts
    wc = W.load(cfg)
    q0 = A.build_scene(wc).q0
    for r, q in zip(wc.robots, q0):
        for a, qj in zip(r.device.axes, q):
            assert stats["drives"][f"{a.bus}:{a.node}"]["position"] == round((qj - a.offset) * a.counts_per_unit())


def test_sim_can_errors_are_one_line_with_an_exit_status(tmp_path):
    cfg, ports = _workcell(tmp_path)
    # a port in use: exit 3, naming the bus and the port
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", ports[1]))
        busy.listen()
        p = _cli(tmp_path, "sim-can", "--config", str(cfg), "--duration", "1")
    assert p.returncode == 3, p.stderr
    assert p.stderr.strip().splitlines()[-1] == (
        f"teleop-bridge: configuration error: {cfg}: can.buses[1].channel: bus 'left-b': cannot listen on "
        f"127.0.0.1:{ports[1]}: Address already in use")
    # a virtual bus cannot be shared with another process: exit 3
    (tmp_path / "virtual").mkdir()
    first_bus = ('interface = "loopback"          # sim-can on this machine; the lab: "socketcan"\n'
                 'channel = "tcp://127.0.0.1:54701"')
    virt, _ = _workcell(tmp_path / "virtual", {first_bus: 'interface = "virtual"\nchannel = "x"'},
                        ports=[54701, *ports[1:]])
    p = _cli(tmp_path, "sim-can", "--config", str(virt), "--duration", "1")
    assert p.returncode == 3 and "can.buses[0].interface: bus 'left-a': a virtual bus exists in one process only" \
        in p.stderr, p.stderr
    # a bad channel URL: the file's validation, exit 3
    (tmp_path / "bad").mkdir()
    bad = shipped_variant(tmp_path / "bad", "infant-can", {"tcp://127.0.0.1:54702": "tcp://192.168.1.5:54702"})
    p = _cli(tmp_path, "sim-can", "--config", str(bad), "--duration", "1")
    assert p.returncode == 3 and "can.buses[1].channel: expected tcp://127.0.0.1:PORT" in p.stderr, p.stderr
    assert "found 'tcp://192.168.1.5:54702'" in p.stderr
    # a bad --inject: exit 2, naming the flag; a drive that is not served: exit 2
    p = _cli(tmp_path, "sim-can", "--config", str(cfg), "--inject", "left-a:1:explode")
    assert p.returncode == 2 and "argument --inject: expected BUS:NODE:WHAT" in p.stderr, p.stderr
    p = _cli(tmp_path, "sim-can", "--config", str(cfg), "--inject", "left-a:9:emcy")
    assert p.returncode == 2 and "--inject left-a:9:emcy: no drive left-a:9" in p.stderr, p.stderr


def test_a_bridge_without_sim_can_says_so_in_one_line(tmp_path):
    """Nothing listens on the file's ports: the run does not start its loop, the reason names the
    bus, the URL and what to start; exit status 4 (a FAULT at start-up), in seconds."""
    cfg, ports = _workcell(tmp_path)
    t0 = time.monotonic()
    rc, s, err = _bridge_run(tmp_path, cfg, 1.0)
    assert time.monotonic() - t0 < 60
    assert rc == 4, err
    want = (f"bus left-a: cannot open loopback channel 'tcp://127.0.0.1:{ports[0]}': nothing listens there (is "
            "teleop-bridge sim-can running on this workcell file?)")
    assert want in err, err
    assert s["final_state"] == "FAULT"


def test_a_killed_bridge_leaves_every_sim_can_drive_faulted_and_a_finished_one_none(tmp_path):
    """The drives watch the bridge's heartbeat (0x1016, 200 ms in the file). A bridge killed with
    SIGKILL while its loop runs: every one of the 14 drives in sim-can's process faults (EMCY
    0x8130), and sim-can says so per bus. A bridge whose run ends in order (--duration): none
    does, however the run went (on this machine it may end in FAULT on a late TPDO; the drives
    are then quick-stopped, still not faulted by the watch)."""
    cfg, _ = _workcell(tmp_path)
    sim = SimCan(tmp_path, cfg)
    try:
        rc, summary, err = _bridge_run(tmp_path, cfg, 1.0)
        assert rc in (0, 4), err                     # 4: the run ended in FAULT (see the docstring)
        time.sleep(0.5)                              # more than the drives' 0.2 s watch
        run = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--duration", "60",
                                "--out", str(tmp_path / "out2")], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=_env())
        try:
            line = ""
            t_end = time.monotonic() + 60.0
            while "0.5/60.0 s" not in line:          # its progress line: the loop has run 0.5 s
                assert time.monotonic() < t_end and run.poll() is None, "the bridge did not start its loop"
                line = run.stderr.readline()
            run.kill()
            run.wait(10)
        finally:
            if run.poll() is None:
                run.kill()
        sim.wait_for(lambda: sim.stderr.count("the bridge's heartbeat (node 127) stopped for 200 ms") == 4, 5.0,
                     "a watch event on each of the four buses")
        rc, stats = sim.close()
    finally:
        if sim.proc.poll() is None:
            sim.close()
    drives = stats["drives"]
    assert len(drives) == 14
    assert {d["watch_events"] for d in drives.values()} == {1}, drives     # the first run's end: none
    assert {d["state"] for d in drives.values()} == {"FAULT"}
    assert "bus left-b: the bridge's heartbeat (node 127) stopped for 200 ms: nodes 5, 6, 7 FAULT (EMCY 0x8130)" \
        in sim.stderr
