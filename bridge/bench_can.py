"""``teleop-bridge bench can`` and ``bench loop --driver can402``: the CAN transport, the can402
driver's per-cycle I/O, and the bridge's loop doing that I/O against the simulated drives of
``teleop-bridge sim-can`` in another process on 127.0.0.1, over sim-can's ``loopback`` transport
(as shipped: a cycle's frames in one write) and over ``remote`` (python-can-remote: one websocket
message per frame), side by side in one run, at the shipped 2 ms period.

- ``round_trip_us``: one frame out, one back: an expedited SDO read of the statusword (0x6041)
  answered by a simulated drive, on python-can ``virtual`` (the drives served from a thread of
  this process, one thread per bus as in sim-can) and over ``loopback`` and ``remote`` (sim-can's
  process; the frame crosses a socket twice).
- ``sync_to_tpdo_us``: from the RPDOs and SYNCs of a cycle sent to the last TPDO1 of every axis
  received, on the 14 axes and 4 buses of the infant-can workcell with the drives operational
  (the driver's own configure and activate), the buses polled with a 50 us sleep when empty.
- ``throughput_frames_per_s``: frames sent back to back by one client, received by another on
  the same bus (``virtual``: two buses of this process; otherwise two clients of sim-can);
  ``throughput_batched_frames_per_s`` (loopback): the same with 45 frames per write, as a cycle's.
- ``driver_cycle_us``: the can402 driver's ``read`` (drain, decode, checks) and ``write``
  (encode, 14 RPDOs and 4 SYNCs) of both arms per cycle at the period, ``virtual`` (the drives
  pumped between cycles, not timed), ``loopback`` and ``remote``.

Figures are medians and 99th percentiles in microseconds of ``time.perf_counter``; no SCHED_FIFO
(on a 2-core machine a FIFO loop starves sim-can's threads).
"""
from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
START_TIMEOUT_S = 60.0
SHIPPED_PORTS = (54701, 54702, 54703, 54704)
# The bench's workcell: the shipped file at PERIOD_S with the watchdogs at the schema's caps (the
# bench measures the transport, not the watchdogs; see tests/test_can_integration.py for why a
# loaded VM needs them).
PERIOD_S = 0.005
SHIPPED_PERIOD_S = 0.002
TRANSPORTS = ("loopback", "remote")
FRAMES_PER_CYCLE = 45           # the shipped workcell's 4 buses: 14 RPDOs, 4 SYNCs, 28 TPDOs (less the heartbeats)
POLL_S = 50e-6                  # sync_to_tpdo: the sleep between empty polls (the figures' resolution)
LOOSE = {"period_s = 0.002                # 500 Hz: see the bus load above":
         "period_s = {T}\noverrun_fault_count = 100",
         "master_timeout_s = 0.006        # 3 periods": "master_timeout_s = 0.05",
         "slave_timeout_s = 0.006": "slave_timeout_s = 0.05",
         "sdo_timeout_s = 0.5": "sdo_timeout_s = 0.5\ntpdo_missing_syncs = 25",
         "heartbeat_timeout_s = 0.03": "heartbeat_timeout_s = 0.1"}


def _pct(x) -> dict | None:
    a = np.asarray(x, float) * 1e6
    if not a.size:
        return None
    return {"median": round(float(np.median(a)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1), "n": int(a.size)}


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 now."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


SHIPPED_INTERFACE = 'interface = "loopback"          # sim-can on this machine; the lab: "socketcan"'


def workcell_text(ports, period_s: float = PERIOD_S, extra: dict | None = None, transport: str = "loopback") -> str:
    """deploy/configs/infant-can.toml on ``ports`` (4), at ``period_s``, with the bench's watchdogs;
    ``transport`` "loopback" (sim-can's own, as shipped) or "remote" (python-can-remote)."""
    text = (REPO / "deploy" / "configs" / "infant-can.toml").read_text()
    if transport == "remote":
        moved = {f"tcp://127.0.0.1:{old}\"": f"ws://127.0.0.1:{new}/\"" for old, new in zip(SHIPPED_PORTS, ports)}
        moved[SHIPPED_INTERFACE] = 'interface = "remote"'
    elif transport == "loopback":
        moved = {f"tcp://127.0.0.1:{old}\"": f"tcp://127.0.0.1:{new}\"" for old, new in zip(SHIPPED_PORTS, ports)}
    else:
        raise ValueError(f"transport: expected loopback or remote, not {transport!r}")
    for old, new in {**LOOSE, **moved, **(extra or {})}.items():
        if old not in text:
            raise RuntimeError(f"deploy/configs/infant-can.toml changed: {old!r} not found")
        text = text.replace(old, new.replace("{T}", repr(period_s)))
    return text + "\n[loop.realtime]\nfreeze_gc = true\n"


class SimCanProcess:
    """``teleop-bridge sim-can --config CFG`` in a subprocess: stderr to a file in ``workdir``,
    injections written to its stdin; ``stop()`` sends SIGTERM and returns its stats."""

    def __init__(self, cfg: pathlib.Path, workdir: pathlib.Path, *extra: str, timeout: float = START_TIMEOUT_S):
        self.stats_path = workdir / "sim-can-stats.json"
        self.err_path = workdir / "sim-can-stderr.txt"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
        with self.err_path.open("w") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "sim-can", "--config", str(cfg),
                                          "--stats", str(self.stats_path), *extra],
                                         stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err, cwd=workdir,
                                         env=env)
        t_end = time.monotonic() + timeout
        while "sim-can: serving " not in self.stderr:
            if self.proc.poll() is not None or time.monotonic() > t_end:
                self.stop()
                raise RuntimeError(f"sim-can did not start:\n{self.stderr[-2000:]}")
            time.sleep(0.01)

    @property
    def stderr(self) -> str:
        return self.err_path.read_text()

    def inject(self, spec: str) -> None:
        self.proc.stdin.write(f"{spec}\n".encode())
        self.proc.stdin.flush()

    def stop(self) -> dict:
        from .bench_zenoh import stop_process

        stop_process(self.proc)
        try:
            self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        return json.loads(self.stats_path.read_text()) if self.stats_path.exists() else {}


# ----------------------------------------------------------------------------- measurements
def _round_trips(dev, seconds: float) -> list[float]:
    """Expedited SDO reads of 0x6041 from the first axis, back to back (one frame each way)."""
    from drivers.can402 import protocol as P

    ax = dev.axes[0]
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        t = time.perf_counter()
        dev._sdo_read(ax, P.STATUSWORD, 0, "statusword", 1.0)
        out.append(time.perf_counter() - t)
    return out


def _sync_to_tpdo(devs, seconds: float, period_s: float) -> list[float]:
    """Per cycle: every RPDO and SYNC sent (the driver's write), then the buses polled until every
    axis's TPDO1 is in; each frame is handed to the driver as its read would."""
    from drivers.base import SlaveCommand

    cmds = [SlaveCommand(np.array([ax.to_si(ax.target) for ax in d.axes]), np.zeros(len(d.axes))) for d in devs]
    out = []
    t_end = time.monotonic() + seconds
    nxt = time.monotonic()
    while time.monotonic() < t_end:
        now = time.monotonic()
        t = time.perf_counter()
        for d, c in zip(devs, cmds):
            d.write(now, c)
        pending = {(d.name, ax.node, ax.link.name) for d in devs for ax in d.axes}
        deadline = time.monotonic() + 0.5
        while pending and time.monotonic() < deadline:
            got = 0
            for d in devs:
                for link in d.links.values():
                    for m in link.drain():
                        got += 1
                        h = d._handlers.get((link.name, m.arbitration_id))
                        if h is not None and h[0] == d._tpdo1:
                            pending.discard((d.name, h[1].node, link.name))
                        d._frame(link, m, time.monotonic())
            if not got:
                time.sleep(POLL_S)    # lets the drives' threads run (in-process: the GIL)
        if not pending:
            out.append(time.perf_counter() - t)
        for d in devs:
            d.read(time.monotonic())
        nxt = _pace(nxt, period_s)
    return out


def _pace(nxt: float, period_s: float) -> float:
    """Sleep until ``nxt + period_s`` (absolute, monotonic); the next deadline (now, if late)."""
    nxt += period_s
    delay = nxt - time.monotonic()
    if delay > 0:
        time.sleep(delay)
        return nxt
    return time.monotonic()


def _driver_cycles(devs, seconds: float, period_s: float, pump=None) -> dict:
    """The driver's read and write of every robot per cycle at ``period_s`` (``pump``: the
    in-process drives' turn between cycles, not timed)."""
    from drivers.base import SlaveCommand

    reads, writes, both = [], [], []
    cmds = [SlaveCommand(np.array([ax.to_si(ax.target) for ax in d.axes]), np.zeros(len(d.axes))) for d in devs]
    t_end = time.monotonic() + seconds
    nxt = time.monotonic()
    faults = set()
    while time.monotonic() < t_end:
        now = time.monotonic()
        t0 = time.perf_counter()
        for d in devs:
            d.read(now)
        t1 = time.perf_counter()
        for d, c in zip(devs, cmds):
            d.write(now, c)
        t2 = time.perf_counter()
        reads.append(t1 - t0)
        writes.append(t2 - t1)
        both.append(t2 - t0)
        faults.update(d.fault_reason for d in devs if d.fault_reason)
        if pump is not None:
            pump(now)
        nxt = _pace(nxt, period_s)
    return {"cycles": len(both), "read_us": _pct(reads), "write_us": _pct(writes), "read_and_write_us": _pct(both),
            "faults": sorted(faults)}


def _throughput(make_bus, n: int = 20_000, batch: int = 1) -> dict:
    """Frames/s from one client to another on one bus (``make_bus()`` opens a client); ``batch``
    > 1: that many frames held and sent in one write (a loopback bus), as a cycle's are."""
    import can

    tx, rx = make_bus(), make_bus()
    try:
        msg = can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False)
        got = 0
        t0 = time.perf_counter()
        for i in range(n):
            if batch > 1 and i % batch == 0:
                tx.hold()
            tx.send(msg)
            if batch > 1:
                if i % batch != batch - 1 and i != n - 1:
                    continue
                tx.flush()
            while rx.recv(timeout=0.0) is not None:
                got += 1
        t_sent = time.perf_counter()
        t_last = t_sent
        while got < n:
            m = rx.recv(timeout=1.0)
            if m is None:
                break
            got += 1
            t_last = time.perf_counter()
        return {"frames": n, "received": got, "send_frames_per_s": round(n / (t_sent - t0)),
                "frames_per_s": round(got / (t_last - t0))}
    finally:
        from drivers.can402.driver import close_bus

        for b in (tx, rx):
            close_bus(b)


def _devices(wc):
    from . import assemble as A

    return A.build(wc).slaves


def can(seconds: float = 5.0, period_s: float = SHIPPED_PERIOD_S) -> dict:
    """``teleop-bridge bench can``: see the module docstring. ``seconds`` per measurement."""
    import can as pycan

    from sim_backends import sim_can

    from . import workcell as W

    out: dict = {"seconds_each": seconds, "period_s": period_s, "axes": 14, "buses": 4}
    with tempfile.TemporaryDirectory(prefix="bench-can-") as tmp:
        work = pathlib.Path(tmp)
        # --- virtual: the drives in this process, answering from a thread (round trip), pumped (cycle)
        data = W.read_toml(REPO / "deploy" / "configs" / "infant-can.toml")
        for i, b in enumerate(data["can"]["buses"]):
            b["interface"], b["channel"] = "virtual", f"bench-can-{os.getpid()}-{i}"
        data["loop"]["period_s"] = period_s
        data["teleop"] = {"master_timeout_s": 0.05, "slave_timeout_s": 0.05}
        data["can"]["tpdo_missing_syncs"] = 25
        wc = W.parse(data, "infant-can (virtual)", base_dir=REPO / "deploy" / "configs")
        net = sim_can.network_for(wc)
        devs = _devices(wc)
        virtual: dict = {}
        try:
            stop = threading.Event()
            server = threading.Thread(target=net.run_forever, args=(stop,), daemon=True)
            server.start()
            try:
                for d in devs:
                    _ok(d.configure(), d)
                    _ok(d.activate(), d)
                    d.request_state("enable")     # (activate stops at SWITCHED ON; the loop's cycles enable)
                virtual["round_trip_us"] = _pct(_round_trips(devs[0], seconds))
                virtual["sync_to_tpdo_us"] = _pct(_sync_to_tpdo(devs, seconds, period_s))
            finally:
                stop.set()
                server.join()
            for d in net.all_drives():
                d.reset_time()
            virtual["driver_cycle_us"] = _driver_cycles(devs, seconds, period_s, pump=net.pump)
        finally:
            for d in devs:
                d.shutdown()
            net.close()
        ch = f"bench-can-tp-{os.getpid()}"
        virtual["throughput_frames_per_s"] = _throughput(lambda: pycan.Bus(interface="virtual", channel=ch))
        out["virtual"] = virtual
        # --- sim-can in another process, over each transport
        for transport in TRANSPORTS:
            out[transport] = _other_process(work, transport, seconds, period_s)
    out["note"] = ("virtual: python-can virtual buses in this process (the drives answer from a thread per bus "
                   "for the round trips, are pumped between cycles for driver_cycle_us); loopback: sim-can's own "
                   "transport (a cycle's frames in one write) to teleop-bridge sim-can in another process on "
                   "127.0.0.1; remote: python-can-remote (a websocket message per frame) to the same; no SCHED_FIFO")
    return out


def _other_process(work: pathlib.Path, transport: str, seconds: float, period_s: float) -> dict:
    """The round trips, SYNC to TPDO, driver cycles and throughput against sim-can in another
    process over ``transport``."""
    import can as pycan

    from . import workcell as W

    ports = free_ports(4)
    cfg = work / f"infant-can-bench-{transport}.toml"
    cfg.write_text(workcell_text(ports, period_s, transport=transport))
    wc = W.load(cfg)
    sim = SimCanProcess(cfg, work)
    res: dict = {}
    try:
        devs = _devices(wc)
        try:
            t = time.perf_counter()
            for d in devs:
                _ok(d.configure(), d)
            res["configure_s"] = round(time.perf_counter() - t, 3)
            for d in devs:
                _ok(d.activate(), d)
                d.request_state("enable")         # (activate stops at SWITCHED ON; the loop's cycles enable)
            res["round_trip_us"] = _pct(_round_trips(devs[0], seconds))
            res["sync_to_tpdo_us"] = _pct(_sync_to_tpdo(devs, seconds, period_s))
            res["driver_cycle_us"] = _driver_cycles(devs, seconds, period_s)
        finally:
            for d in devs:
                d.deactivate()
                d.shutdown()
        if transport == "remote":
            url = f"ws://127.0.0.1:{ports[0]}/"
            res["throughput_frames_per_s"] = _throughput(lambda: pycan.Bus(interface="remote", channel=url))
        else:
            from drivers.can402.loopback import LoopbackBus

            url = f"tcp://127.0.0.1:{ports[0]}"
            res["throughput_frames_per_s"] = _throughput(lambda: LoopbackBus(url))
            res["throughput_batched_frames_per_s"] = _throughput(lambda: LoopbackBus(url), batch=FRAMES_PER_CYCLE)
    finally:
        res["sim_can"] = {k: v for k, v in sim.stop().items() if k in ("frames", "elapsed_s", "stopped_by")}
    return res


def _ok(status, dev) -> None:
    if not status.ok:
        raise RuntimeError(f"{dev.name}: {status.message}")


def loop_can402(seconds: float = 10.0, period_s: float = SHIPPED_PERIOD_S, modes: tuple[str, ...] | None = None,
                transports: tuple[str, ...] = TRANSPORTS) -> dict:
    """``bench loop --driver can402``: the loop figures of the infant-can workcell doing its CAN
    I/O (14 axes, 4 buses) against sim-can in another process at ``period_s`` (the shipped 2 ms),
    over each of ``transports``, next to the mock-device loop run in the same session
    (``bench.loop``, at its 1 kHz). ``modes``: "default" (gc frozen) and, where permitted,
    "fifo": the loop thread at SCHED_FIFO 80 with mlockall but not pinned to a CPU (pinned, on a
    2-core machine it starves sim-can's threads on that CPU; sim-can stays SCHED_OTHER)."""
    from . import bench
    from .bench_zenoh import _loop_figures, _run_bridge
    from .realtime import RealtimeSettings, fifo_permitted

    settings = {"default": RealtimeSettings(freeze_gc=True)}
    if fifo_permitted():
        settings["fifo"] = RealtimeSettings(fifo_priority=80, mlockall=True, freeze_gc=True)
    if modes is not None:
        settings = {k: v for k, v in settings.items() if k in modes}
    mock = bench.loop(seconds=seconds, modes=modes)     # at its own 1 kHz (its watchdogs are 3 ms: it faults at 5 ms)
    out: dict = {"period_s": period_s, "mock": mock}
    with tempfile.TemporaryDirectory(prefix="bench-loop-can-") as tmp:
        work = pathlib.Path(tmp)
        for transport in transports:
            cfg = work / f"infant-can-bench-{transport}.toml"
            cfg.write_text(workcell_text(free_ports(4), period_s, transport=transport))
            res: dict = {}
            for mode, rt in settings.items():
                sim = SimCanProcess(cfg, work)
                try:
                    bridge, runner, stats = _run_bridge(cfg, seconds, False, rt)
                    res[mode] = _loop_figures(bridge, runner, stats)
                finally:
                    sim_stats = sim.stop()
                res[mode]["sim_can"] = {k: sim_stats.get(k) for k in ("frames", "elapsed_s")}
            out[f"can402_{transport}"] = res
    out["note"] = ("mock: the infant workcell on mock devices (bench loop, 1 kHz); can402_loopback / can402_remote: "
                   "the infant-can workcell against sim-can in another process on 127.0.0.1 at period_s, over "
                   "sim-can's loopback transport and over python-can-remote, the same machine and session; the "
                   "bench's watchdogs (50 ms, 25 SYNCs: 50 ms at 2 ms, overrun_fault_count 100); fifo: the loop thread at FIFO 80, "
                   "not pinned, sim-can at SCHED_OTHER")
    return out
