"""``teleop-bridge bench zenoh`` and ``bench loop --driver crtk_zenoh``: the bridge's loop doing its
zenoh I/O against the fake dVRK (``teleop-bridge sim-dvrk``) in another process, on loopback.

End to end: the fake stamps each MTM ``measured_cp`` with its clock (``time.time()``) when it
publishes it; the bridge (``latency_probe = true``) names, in each PSM ``servo_jp``, the stamp of
the master sample that setpoint follows; the fake takes the difference when the setpoint arrives.
Both ends are one clock (one machine). ``end_to_end_us``: the servo_jp's arrival is when zenoh
delivered it to the fake's process (a callback that reads only the header's stamps);
``end_to_end_polled_us``: when the fake's 1 kHz loop polled it (up to one fake period later, the
fake's own delay, not the bridge's; the figure this bench reported before). ``lost``: master samples published
while following, between the first and the last one a setpoint named, that no setpoint named.
"""
from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
START_TIMEOUT_S = 60.0
# The bench measures latency, not the watchdogs: on a shared 2-core VM the fake's Python servo
# models do not hold 1 kHz next to the bridge (its streams arrived every 5-6 ms in trials), which
# a 3 ms watchdog refuses; the bench's workcell uses the schema's largest timeouts instead.
WATCHDOG_S = 0.05


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _workcell_text(port: int, period_s: float, align: bool = False) -> str:
    """The shipped dvrk-zenoh file on ``port`` at ``period_s`` with the bench's watchdogs and the
    latency probe; ``align``: the loop's phase locked to MTML's stream (``[loop] align_to``, with
    the clocks declared synchronised: one machine, one clock)."""
    text = (REPO / "deploy" / "configs" / "dvrk-zenoh.toml").read_text()
    T = period_s
    for old, new in (('connect = ["tcp/127.0.0.1:7447"]', f'connect = ["tcp/127.0.0.1:{port}"]'),
                     ("period_s = 0.001                # 1 kHz", f"period_s = {T}"),
                     ("master_timeout_s = 0.003", f"master_timeout_s = {WATCHDOG_S}"),
                     ("slave_timeout_s = 0.003", f"slave_timeout_s = {WATCHDOG_S}"),
                     ("overrun_fault_count = 10", "overrun_fault_count = 100"),
                     ('namespace = "PSM2" }', 'namespace = "PSM2", latency_probe = true }'),
                     ('namespace = "PSM1" }', 'namespace = "PSM1", latency_probe = true }')):
        if old not in text:
            raise RuntimeError(f"deploy/configs/dvrk-zenoh.toml changed: {old!r} not found")
        text = text.replace(old, new)
    if align:
        text = text.replace("[zenoh]\n", "[zenoh]\nclocks_synchronized = true\n", 1)
        text = text.replace("[loop]\n", '[loop]\nalign_to = "MTML"\n', 1)
    return text


def _fake_at_fifo() -> None:
    """sim-dvrk's process (before exec): SCHED_FIFO 70 on CPU 0, the bridge's loop at FIFO being
    pinned to the last CPU: each has a CPU, as a dVRK has its own PC."""
    os.sched_setaffinity(0, {0})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(70))


class _Fake:
    def __init__(self, cfg: pathlib.Path, port: int, workdir: pathlib.Path, seconds: float, fifo: bool = False):
        self.stats_path = workdir / "fake-stats.json"
        self.err_path = workdir / "fake-stderr.txt"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
        with self.err_path.open("w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "bridge.cli", "sim-dvrk", "--config", str(cfg), "--listen",
                 f"tcp/127.0.0.1:{port}", "--stats", str(self.stats_path), "--duration", str(seconds + 120),
                 "--script-start", "enable"],
                stdout=subprocess.DEVNULL, stderr=err, cwd=workdir, env=env,
                preexec_fn=_fake_at_fifo if fifo else None)
        t_end = time.monotonic() + START_TIMEOUT_S
        while "sim-dvrk: serving " not in self.err_path.read_text():
            if self.proc.poll() is not None or time.monotonic() > t_end:
                self.stop()
                raise RuntimeError(f"sim-dvrk did not start:\n{self.err_path.read_text()[-2000:]}")
            time.sleep(0.01)

    def stop(self) -> dict:
        stop_process(self.proc)
        return json.loads(self.stats_path.read_text()) if self.stats_path.exists() else {}


def stop_process(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    """SIGTERM to a serving subprocess (sim-dvrk, sim-can), SIGKILL if it is not gone within
    ``timeout`` s; its exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _run_bridge(cfg: pathlib.Path, seconds: float, realtime: bool, rt=None):
    from . import assemble as A
    from . import workcell as W
    from .clock import RealClock
    from .realtime import RealtimeSettings, fifo_permitted
    from .runtime import LoopConfig, Runner
    from .teleop import Bridge

    wc = W.load(cfg)
    clock = RealClock()
    system = A.build(wc, clock=clock)
    bridge = Bridge(system.scene, system.slaves, system.masters, system.pairs, system.params)
    if rt is None:
        rt = RealtimeSettings.recommended() if realtime and fifo_permitted() else RealtimeSettings(freeze_gc=True)
    runner = Runner(bridge, LoopConfig(period_s=wc.loop.period_s, overrun_fault_count=1_000_000, realtime=rt,
                                       align_to=wc.loop.align_to, align_age_s=wc.loop.align_age_s,
                                       simulated=False), clock)
    stats = runner.run(seconds)
    return bridge, runner, stats


def _loop_figures(bridge, runner, stats) -> dict:
    s = stats.summary()
    cycles = s["cycles"]
    following = [e.t for e in bridge.events if e.code == "following"]
    return {"cycles": cycles, "overruns": s["overruns"], "skipped_slots": s["skipped_slots"],
            "overrun_pct": round(100.0 * s["overruns"] / max(1, cycles), 3), "lateness_us": s["lateness_us"],
            "phases_us": s["phases_us"], "settings": runner.applied_settings, "final_state": bridge.state.name,
            "following_after_s": round(following[0] - runner.t_start, 3) if following else None,
            "faults": [f"{e.source}: {e.message}" for e in bridge.events if e.level == "fault"]}


def _latencies(entries, delivered: bool) -> tuple[np.ndarray, np.ndarray]:
    """(latency us, source stamps) of every servo_jp that names its master sample."""
    arrivals, sources = [], []
    for entry in entries:
        e = entry.get("delivered", {}) if delivered else entry
        a, src = np.array(e.get("arrival_s", [])), np.array(e.get("source_s", []))
        keep = src > 0.0
        arrivals.append(a[keep])
        sources.append(src[keep])
    a = np.concatenate(arrivals) if arrivals else np.zeros(0)
    src = np.concatenate(sources) if sources else np.zeros(0)
    return (a - src) * 1e6, src


def _pcts(lat: np.ndarray) -> dict | None:
    return ({"median": round(float(np.median(lat)), 1), "p99": round(float(np.percentile(lat, 99)), 1),
             "max": round(float(lat.max()), 1)} if lat.size else None)


def _end_to_end(fake_stats: dict) -> dict:
    """``end_to_end_us``: master sample stamp to the servo_jp naming it, delivered to the fake
    dVRK process (zenoh's delivery, not the fake's loop); ``end_to_end_polled_us``: the same to
    when the fake's 1 kHz loop took it (up to one of its periods later)."""
    probe = fake_stats.get("probe", {})
    entries = list(probe.get("servo_jp", {}).values())
    lat, src = _latencies(entries, delivered=True)
    polled, _ = _latencies(entries, delivered=False)
    published, puts = [], []
    for entry in probe.get("measured_cp", {}).values():
        published.append(np.array(entry.get("stamp_s", [])))
        puts.append(np.array(entry.get("put_s", [])))
    lost = 0
    if src.size:
        named = set(np.round(src, 9).tolist())
        for stamps in published:
            st = np.round(stamps, 9)
            window = st[(st >= src.min()) & (st <= src.max())]
            lost += int(sum(1 for x in window.tolist() if x not in named))
    return {"samples": int(lat.size), "lost": lost, "end_to_end_us": _pcts(lat), "end_to_end_polled_us": _pcts(polled),
            **_split(lat, src, published, puts)}


def _split(lat: np.ndarray, src: np.ndarray, published, puts) -> dict:
    """The end to end of each named sample in two parts: ``fake_stamp_to_put_us``, the fake's own
    delay from a master sample's stamp to its put returning (the fake's cycle, not the bridge), and
    ``put_to_arrival_us``, the rest (zenoh both ways and the bridge: read phase, cycle, write)."""
    if not lat.size or not published:
        return {}
    stamps, put = np.concatenate(published), np.concatenate(puts)
    if stamps.size != put.size or not stamps.size:
        return {}
    delay = dict(zip(np.round(stamps, 9).tolist(), ((put - stamps) * 1e6).tolist()))
    d = np.array([delay.get(x, np.nan) for x in np.round(src, 9).tolist()])
    keep = np.isfinite(d)
    return {"fake_stamp_to_put_us": _pcts(d[keep]), "put_to_arrival_us": _pcts(lat[keep] - d[keep])}


def zenoh(seconds: float = 10.0, period_s: float = 0.001, realtime: bool = False) -> dict:
    """The end-to-end latency master sample -> PSM servo_jp through the bridge (see the module
    docstring), over ``seconds`` of the dvrk-zenoh workcell against the fake dVRK, the CDR
    codec's microseconds per message type, and what a cycle's puts cost the loop, express against
    batched (``publish``). ``realtime``: the bridge's loop with SCHED_FIFO, pinned to the last
    CPU, and (where there are two CPUs or more) the fake's process at SCHED_FIFO 70 on CPU 0, so
    that neither starves the other (on a 2-core machine a FIFO bridge starved a SCHED_OTHER
    fake: its setpoints then reached the fake 9 ms late)."""
    from drivers.crtk_zenoh.bench import codec_benchmark, publish_benchmark

    from .realtime import fifo_permitted

    codec = codec_benchmark(1.0)
    publish = publish_benchmark()
    fake_fifo = bool(realtime and fifo_permitted() and (os.cpu_count() or 1) >= 2)
    runs = {}
    with tempfile.TemporaryDirectory(prefix="bench-zenoh-") as tmp:
        for align in (False, True):
            work = pathlib.Path(tmp) / ("aligned" if align else "shipped")
            work.mkdir()
            port = _free_port()
            cfg = work / "dvrk-zenoh-bench.toml"
            cfg.write_text(_workcell_text(port, period_s, align))
            fake = _Fake(cfg, port, work, seconds, fifo=fake_fifo)
            try:
                bridge, runner, stats = _run_bridge(cfg, seconds, realtime)
            finally:
                fake_stats = fake.stop()
            runs[align] = {**_end_to_end(fake_stats), "bridge_loop": _loop_figures(bridge, runner, stats),
                           "fake_loop": fake_stats.get("loop")}
            if runner.phase_lock is not None:
                runs[align]["phase_lock"] = runner.phase_lock.summary()
    return {"seconds": seconds, "period_s": period_s, "fake_fifo": fake_fifo, **runs[False], "codec_us": codec,
            "publish": publish, "aligned": runs[True],
            "note": "top level: the shipped dvrk-zenoh file (the loop's phase free); aligned: the same with "
                    "[loop] align_to = \"MTML\" and [zenoh] clocks_synchronized = true, run next in the same session"}


def loop_crtk_zenoh(seconds: float = 10.0, period_s: float = 0.001, modes: tuple[str, ...] | None = None) -> dict:
    """``bench loop --driver crtk_zenoh``: the loop figures of the dvrk-zenoh workcell doing its zenoh
    I/O (2 PSMs, 2 MTMs and the console) against the fake dVRK, next to the mock-driver loop run in
    the same session (``bench.loop``)."""
    from . import bench

    mock = bench.loop(seconds=seconds, period_s=period_s, modes=modes)
    with tempfile.TemporaryDirectory(prefix="bench-loop-zenoh-") as tmp:
        work = pathlib.Path(tmp)
        port = _free_port()
        cfg = work / "dvrk-zenoh-bench.toml"
        cfg.write_text(_workcell_text(port, period_s))
        fake = _Fake(cfg, port, work, seconds)
        runs = {}
        try:
            for label, rt in (("default", False), ("fifo", True)):
                if modes is not None and label not in modes:
                    continue
                bridge, runner, stats = _run_bridge(cfg, seconds, rt)
                runs[label] = _loop_figures(bridge, runner, stats)
        finally:
            fake.stop()
    return {"mock": mock, "crtk_zenoh": runs,
            "note": "mock: the infant workcell on mock devices (bench loop); crtk_zenoh: the dvrk-zenoh workcell "
                    "against sim-dvrk in another process, the same machine and session"}
