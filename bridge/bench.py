"""Benchmarks that print figures (not timed tests): ``teleop-bridge bench controller|loop|soak``."""
from __future__ import annotations

import collections
import ctypes
import gc
import math
import pathlib
import sys
import time
from dataclasses import replace

import numpy as np

from controllers import quaternion as Q


def _pct(a, p):
    return float(np.percentile(a, p)) if len(a) else None


def _case(scene) -> str:
    """The benchmark case of a scene: 'infant', 'dvrk' or 'three-psm' (from the workcell name)."""
    return next((c for c in ("infant", "dvrk", "three-psm") if scene.name.startswith(c)), scene.name)


def _teleop_targets(scene, k: int, dt: float, t0, r0):
    """A smooth master-like motion: each tip circles 20 mm around its start at 0.25 Hz and
    leans towards the other robot, pressing cuboid walls, entry-sphere limits or the other shaft."""
    s = k * dt
    dvrk = _case(scene) == "dvrk"
    out = []
    for i, t in enumerate(t0):
        side = -1.0 if i == 0 else 1.0
        ph = 2 * math.pi * 0.25 * s + i
        off = np.array([-side * 0.012 + 0.02 * math.cos(ph), 0.02 * math.sin(ph), 0.015 * math.sin(0.5 * ph)])
        if dvrk and i == 1:
            off[:] = 0.0  # the right tool holds its peg, as in the paper
        if dvrk and i == 0:
            off = np.array([0.03 + 0.02 * math.cos(ph), 0.01 * math.sin(ph), 0.0])
        out.append(t + off)
    return out, r0


def _scenes():
    from sim_backends.scenes import dvrk_scene, infant_scene, shipped_scene

    return (("infant", infant_scene), ("dvrk", dvrk_scene), ("three-psm", lambda: shipped_scene("three-psm")))


def controller(steps: int = 3000, dt: float = 0.001, quadprog_reference: bool = True,
               solvers: tuple[str, ...] = ("osqp", "daqp"), exact_every: int = 10,
               dq_reference: bool = True) -> dict:
    """Times ``steps`` consecutive teleoperation steps (kinematics of every robot, every
    constraint row, the solve, certification) for the infant, dVRK and three-PSM cases, once per
    solver (``controller.solver``: the osqp figures at the top level of each case, the others
    under their name). Every ``exact_every`` steps the same tightened problem is also solved
    exactly (quadprog, dense active set, when installed): ``qdot_vs_exact`` gives the distance
    |qdot - qdot_exact| (rad/s or m/s) per joint and overall, and the relative objective gap.
    With dqrobotics installed, the DQ Robotics + quadprog reference step of the infant case is
    timed in the same run (``dq_reference``)."""
    try:
        import quadprog  # noqa: F401  (test extra; the exact solutions are skipped without it)
    except ImportError:
        quadprog_reference = False
    results = {}
    for case, make in _scenes():
        out = None
        for solver in solvers:
            scene = make()
            scene.config = replace(scene.config, solver=solver)
            r = _run_case(scene, steps, dt, exact_every if quadprog_reference else 0)
            if out is None:
                out = r
            else:
                out[solver] = r
        results[case] = out
    if dq_reference:
        try:
            from .bench_reference import dq_reference_step
        except ImportError:  # dqrobotics is not installed
            dq_reference_step = None
        if dq_reference_step is not None:
            ref = dq_reference_step(steps=max(300, steps // 3), dt=dt)
            ref["ours_over_reference"] = round(results["infant"]["step_median_us"] / ref["step_median_us"], 3)
            results["infant"]["dq_reference"] = ref
        else:
            results["infant"]["dq_reference"] = "not run: needs dqrobotics (pip install '.[reference]')"
    return results


def _run_case(scene, steps: int, dt: float, exact_every: int) -> dict:
    qp = scene.make_qp()
    t0, r0 = scene.home_targets()
    qs = [q.copy() for q in scene.q0]
    names = [f"{k.name}/{j}" for k in qp.kins for j in (k.spec.joint_names or range(k.n))]
    step_us, solve_us, iters, viol = [], [], [], []
    statuses: dict[str, int] = {}
    ref_us, dist, gaps = [], [], []
    gc.collect()
    gc.disable()
    try:
        for k in range(steps):
            td, rd = _teleop_targets(scene, k, dt, t0, r0)
            res = qp.step(qs, td, rd)
            step_us.append(res.step_time_us)
            solve_us.append(res.solve_time_us)
            iters.append(res.iterations)
            viol.append(res.max_violation)
            key = res.status if res.solver == qp.config.solver else f"{res.status}({res.solver})"
            statuses[key] = statuses.get(key, 0) + 1
            # the distance of the configured solver's own solutions (not its fallback's) from the exact one
            if exact_every and k % exact_every == 0 and res.ok and res.solver == qp.config.solver:
                x_ref, us, gap = _exact(qp, res.qdot)
                if x_ref is not None:
                    ref_us.append(us)
                    dist.append(np.abs(res.qdot - x_ref))
                    gaps.append(gap)
            qs = [q + dt * res.qdot[s] for q, s in zip(qs, qp.cols)]
    finally:
        gc.enable()
    case = {
        "solver": qp.config.solver, "steps": steps,
        "step_median_us": round(_pct(step_us, 50), 1), "step_p99_us": round(_pct(step_us, 99), 1),
        "step_max_us": round(max(step_us), 1),
        "solve_median_us": round(_pct(solve_us, 50), 1), "solve_p99_us": round(_pct(solve_us, 99), 1),
        "iterations_median": float(np.median(iters)), "rows": qp.rows_total,
        "max_violation": float(max(viol)), "statuses": statuses,
        "active_rows_last": int(qp.active(res.qdot).sum()),
    }
    if ref_us:
        D = np.array(dist)
        worst = D.max(axis=1)
        case["quadprog_dense_solve_median_us"] = round(_pct(ref_us, 50), 1)
        case["qdot_vs_exact"] = {
            "samples": len(D), "median": float(np.median(worst)), "max": float(worst.max()),
            "per_joint_median": {nm: float(v) for nm, v in zip(names, np.median(D, axis=0))},
            "per_joint_max": {nm: float(v) for nm, v in zip(names, D.max(axis=0))},
            "objective_gap_rel_median": float(np.median(gaps)), "objective_gap_rel_max": float(max(gaps)),
        }
    return case


def _exact(qp, x) -> tuple[np.ndarray | None, float, float]:
    """The exact optimum of the tightened problem the solver saw (quadprog, dense active set):
    (x*, solve time in us, relative objective gap of x). None when quadprog fails."""
    import quadprog

    P, f, W, _, _, _ = qp.dense_problem()
    m, n = qp.m, qp.n
    Cm = np.vstack([-W, np.eye(n), -np.eye(n)]).T
    b = np.concatenate([-qp.u[:m], qp.l[m:], -qp.u[m:]])
    t = time.perf_counter()
    try:
        x_ref = quadprog.solve_qp(P, -f, Cm, b, 0)[0]
    except ValueError:  # "constraints are inconsistent" or P not positive definite
        return None, 0.0, 0.0
    us = (time.perf_counter() - t) * 1e6

    def J(z):
        return 0.5 * z @ P @ z + f @ z
    return x_ref, us, float((J(x) - J(x_ref)) / max(abs(J(x_ref)), 1e-300))


def _mock_infant_bridge(clock, period_s: float):
    """The infant controller with mock slaves and two mock masters circling (bench loop)."""
    from drivers import create
    from sim_backends.scenes import infant_scene

    from .teleop import Bridge, PairConfig, TeleopParams

    sc = infant_scene()
    t0, r0 = sc.home_targets()
    slaves = [create("slave", "mock", name=k.name, n_joints=k.n, q0=q, clock=clock) for k, q in zip(sc.kins, sc.q0)]
    masters = [create("master", "mock", name=f"M{i}", events=[(0.0, "operator_present", True)], clock=clock,
                      trajectory=(lambda t, r=r, i=i: (np.array([0.03 * math.cos(t + i), 0.03 * math.sin(t + i),
                                                                  0.01 * math.sin(0.5 * t)]), r)))
               for i, r in enumerate(r0)]
    pairs = [PairConfig(f"p{i}", m.name, i, scale=1.0 / 3.0, eta_f=100.0) for i, m in enumerate(masters)]
    return Bridge(sc, slaves, masters, pairs, TeleopParams(period_s=period_s))


def _mock_loop(period_s: float, rt):
    """The infant controller with mock devices on the real clock (``bench loop``, ``bench record``)."""
    from .clock import RealClock
    from .runtime import LoopConfig, Runner

    clock = RealClock()
    bridge = _mock_infant_bridge(clock, period_s)
    runner = Runner(bridge, LoopConfig(period_s=period_s, overrun_fault_count=1_000_000, realtime=rt,
                                       simulated=False), clock)
    return bridge, runner


def _run_mock_loop(period_s: float, rt, seconds: float, attach=None):
    """One ``_mock_loop`` run of ``seconds``; ``attach(bridge, runner)`` (an output with ``close()``:
    the monitoring publisher, a recorder) is made before the run and closed after it. Returns
    (bridge, runner, the run's CycleStats, the output or None)."""
    bridge, runner = _mock_loop(period_s, rt)
    out = attach(bridge, runner) if attach is not None else None
    try:
        return bridge, runner, runner.run(seconds), out
    finally:
        if out is not None:
            out.close()


def loop(seconds: float = 10.0, period_s: float = 0.001, telemetry: bool = False, rounds: int = 1,
         switch_interval: float | None = None, modes: tuple[str, ...] | None = None,
         align: bool = True) -> dict:
    """The real-clock loop at 1 kHz with the infant controller and mock devices: ``default``
    (no real-time privileges used; gc frozen) and ``fifo`` (SCHED_FIFO 80, pinned to the last
    CPU, mlockall, gc frozen, /dev/cpu_dma_latency held at 0) when SCHED_FIFO is permitted
    (``modes`` picks among them).

    ``telemetry``: each mode runs without and with the remote-monitoring publisher
    (``bridge.monitor_pub``, 50 Hz telemetry, 4 Hz status, sent over loopback zenoh to a
    subscriber session in this process), ``rounds`` times, alternating which goes first; the
    lateness figures pool the rounds, ``p99_lateness_increase_us`` is with minus without, and
    ``woken_during_a_gil_piece`` counts the cycles whose deadline fell inside one of the
    publisher's GIL-holding pieces of work (those wake-ups waited for it; load-independent).
    ``switch_interval``: ``sys.setswitchinterval`` for the bench (restored after); ``align``
    False: the publisher does not wait for the loop's idle window (``MonitorPublisher``)."""
    from .realtime import RealtimeSettings, fifo_permitted

    runs = {"default": RealtimeSettings(freeze_gc=True)}
    if fifo_permitted():
        runs["fifo"] = RealtimeSettings.recommended()
    if modes is not None:
        runs = {k: v for k, v in runs.items() if k in modes}
    old_interval = sys.getswitchinterval()
    if switch_interval is not None:
        sys.setswitchinterval(switch_interval)
    sink = _TelemetrySink() if telemetry else None
    pooled: dict[str, list] = {}
    out: dict = {"switch_interval_s": sys.getswitchinterval(), "rounds": rounds, "publisher_aligned": align}
    try:
        for rnd in range(rounds):
            for label, rt in runs.items():
                order = (False, True) if telemetry else (False,)
                if telemetry and rnd % 2:
                    order = order[::-1]
                for tel in order:
                    key = label + ("+telemetry" if tel else "")
                    bridge, runner, stats, pub = _run_mock_loop(period_s, rt, seconds,
                                              (lambda b, r: sink.publisher(b, r, align)) if tel else None)
                    s = stats.summary()
                    pooled.setdefault(key, []).append(stats.samples()["lateness_ns"])
                    cycles = s["cycles"]
                    prev = out.get(key, {"cycles": 0, "overruns": 0, "skipped_slots": 0, "p99_lateness_us_by_round": []})
                    out[key] = {
                        "cycles": prev["cycles"] + cycles, "overruns": prev["overruns"] + s["overruns"],
                        "skipped_slots": prev["skipped_slots"] + s["skipped_slots"],
                        "p99_lateness_us_by_round": prev["p99_lateness_us_by_round"]
                        + [round(s["lateness_us"]["p99"], 1)],
                        "phases_us": s["phases_us"], "settings": runner.applied_settings,
                        "final_state": bridge.state.name, "fault": bridge.fault_reason,
                        "qp_failures": bridge.qp_failures_total,
                    }
                    if pub is not None:
                        out[key]["publisher"] = pub.summary()
                        smp = stats.samples()
                        hit = _woken_during(smp["deadline"], pub.piece_log())
                        lat = smp["lateness_ns"] / 1e3
                        prev_hit = prev.get("woken_during_gil_piece", {"cycles": 0, "lateness_us": []})
                        out[key]["woken_during_gil_piece"] = {
                            "cycles": prev_hit["cycles"] + int(hit.sum()),
                            "lateness_us": prev_hit["lateness_us"] + [round(float(x), 1) for x in lat[hit]]}
    finally:
        sys.setswitchinterval(old_interval)
        if sink is not None:
            sink.close()
    for key, arrays in pooled.items():
        lat = np.concatenate(arrays) / 1e3
        o = out[key]
        o["overrun_pct"] = round(100.0 * o["overruns"] / max(1, o["cycles"]), 3)
        o["lateness_us"] = {"median": round(_pct(lat, 50), 1), "p99": round(_pct(lat, 99), 1),
                            "p99.9": round(_pct(lat, 99.9), 1), "max": round(float(lat.max()), 1)}
    for key in pooled:
        w = out[key].pop("woken_during_gil_piece", None)
        if w is not None:
            x = np.array(w["lateness_us"])
            out[key]["woken_during_a_gil_piece"] = {
                "cycles": w["cycles"], "pct": round(100.0 * w["cycles"] / max(1, out[key]["cycles"]), 3),
                "lateness_us_median": round(float(np.median(x)), 1) if x.size else None,
                "lateness_us_max": round(float(x.max()), 1) if x.size else None}
    for label in runs:
        if telemetry and label in out and label + "+telemetry" in out:
            on, off = out[label + "+telemetry"], out[label]
            on["p99_lateness_increase_us"] = round(on["lateness_us"]["p99"] - off["lateness_us"]["p99"], 1)
            # the rounds paired (each round ran both, back to back): the spread says what the load did
            diffs = [a - b for a, b in zip(on["p99_lateness_us_by_round"], off["p99_lateness_us_by_round"])]
            on["p99_increase_us_by_round"] = [round(d, 1) for d in diffs]
            on["p99_increase_us_median_of_rounds"] = round(float(np.median(diffs)), 1)
    return out


def _woken_during(deadlines: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """For each loop deadline (s), whether it fell inside one of the publisher's GIL-holding
    pieces of work ``windows`` [(start, end)] (the loop then had to wait for the piece's end)."""
    if windows.size == 0:
        return np.zeros(deadlines.shape, dtype=bool)
    order = np.argsort(windows[:, 0])
    starts, ends = windows[order, 0], windows[order, 1]
    j = np.searchsorted(starts, deadlines, side="right") - 1
    ok = j >= 0
    hit = np.zeros(deadlines.shape, dtype=bool)
    hit[ok] = deadlines[ok] <= ends[j[ok]]
    return hit


class _TelemetrySink:
    """A zenoh subscriber session on loopback for the bench's publishers (a ring channel of 1: the
    samples are received by zenoh's threads and dropped, no Python runs per sample)."""

    def __init__(self):
        import json
        import socket

        import zenoh

        with socket.socket() as so:
            so.bind(("127.0.0.1", 0))
            self.port = so.getsockname()[1]
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{self.port}"]))
        self.z = zenoh.open(cfg)
        self.sub = self.z.declare_subscriber("teleop_bridge/**", zenoh.handlers.RingChannel(1))

    def publisher(self, bridge, runner, align: bool = True):
        from drivers.crtk_zenoh.settings import ZenohSection

        from .monitor_pub import MonitorPublisher

        pub = MonitorPublisher(bridge, runner, None, "bench", ZenohSection(connect=[f"tcp/127.0.0.1:{self.port}"]),
                               align_to_loop=align)
        if not pub.start():
            raise RuntimeError(f"bench: the telemetry publisher did not start: {pub.error}")
        return pub

    def close(self):
        self.sub.undeclare()
        self.z.close()


def record(seconds: float = 5.0, rounds: int = 3, period_s: float = 0.001) -> dict:
    """What MCAP recording costs the loop: the ``bench loop`` set-up (real clock, 1 kHz, no
    real-time privileges, gc frozen) run ``rounds`` times without and with a ``McapRecorder``,
    alternating (off, on, off, on, ...) so that a changing machine load hits both alike. Reports
    lateness (wake time minus deadline) and the publish phase per mode over all its cycles, and
    the recorder's counts (records, missed, bytes, the writer thread's CPU time per record)."""
    import tempfile

    from .realtime import RealtimeSettings
    from .recording import McapRecorder

    lat = {"off": [], "on": []}
    pub = {"off": [], "on": []}
    info = []
    with tempfile.TemporaryDirectory(prefix="bench-record-") as tmp:
        for i in range(int(rounds)):
            for mode in ("off", "on"):
                path = pathlib.Path(tmp) / f"r{i}.mcap"
                _, _, stats, rec = _run_mock_loop(
                    period_s, RealtimeSettings(freeze_gc=True), seconds,
                    (lambda b, r, path=path: McapRecorder(b, path, stats=lambda: r.scheduler.stats,
                                                          clock_now=r.clock.now)) if mode == "on" else None)
                smp = stats.samples()
                lat[mode].append(smp["lateness_ns"] / 1e3)
                pub[mode].append(smp["publish"][smp["publish"] >= 0] / 1e3)
                if rec is not None:
                    st = rec.status()
                    info.append({"records": st["records"], "missed": st["missed"], "bytes": st["bytes"],
                                 "writer_cpu_us_per_record": round(rec.cpu_s / max(1, st["records"]) * 1e6, 1),
                                 "error": st["error"]})

    def pct(x):
        x = np.concatenate(x)
        return {"cycles": int(x.size), "median": round(float(np.median(x)), 1),
                "p99": round(float(np.percentile(x, 99)), 1), "p99.9": round(float(np.percentile(x, 99.9)), 1),
                "max": round(float(x.max()), 1)}

    return {"seconds_per_run": seconds, "rounds": rounds, "period_s": period_s,
            "lateness_us": {m: pct(v) for m, v in lat.items()},
            "publish_phase_us": {m: pct(v) for m, v in pub.items()},
            "recorder": info, "switch_interval_s": sys.getswitchinterval()}


# ----------------------------------------------------------------------------- soak
SOAK_SCENARIOS = ("dvrk-priority", "infant-peg-transfer")
# The scenario devices keep their last 10k commands (drivers.mock.DEFAULT_HISTORY_LEN, 10 s at
# 1 kHz): memory grows until they are full, so the slope is fitted only after a warm-up of at least
# SOAK_WARMUP_S and SOAK_WARMUP_CYCLES (when the loop overruns, 10k cycles take longer than 10 s).
SOAK_WARMUP_S = 20.0
SOAK_WARMUP_CYCLES = 12_000


def _memory() -> tuple[int, int]:
    """(VmRSS, RssAnon) of this process in bytes, from /proc/self/status (Linux)."""
    rss = anon = -1
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) * 1024
            elif line.startswith("RssAnon:"):
                anon = int(line.split()[1]) * 1024
    return rss, anon


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]


def _heap_reader():
    """A function giving the bytes allocated through malloc (glibc's mallinfo2: in use in the
    arenas plus mmapped chunks), or None where that is not available. Unlike RSS it does not
    move when pages are touched for the first time, only when memory is allocated."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        fn = libc.mallinfo2
    except (OSError, AttributeError):
        return None
    fn.restype = _MallInfo2

    def heap() -> int:
        m = fn()
        return int(m.uordblks + m.hblkhd)
    return heap


class _PingPong:
    """A scripted operator played forwards, then backwards, then forwards again, from clock time
    ``start`` (set when the loop starts): scripts start and end with the hand at rest, so the
    path, and the buttons, repeat without a jump for as long as the soak runs."""

    def __init__(self, op, length_s: float):
        self.op = op
        self.length = float(length_s)
        self.start = math.inf

    def _script_time(self, t: float) -> float:
        s = t - self.start
        if s <= 0.0:
            return s
        s = math.fmod(s, 2.0 * self.length)
        return s if s <= self.length else 2.0 * self.length - s

    def hand(self, t: float):
        return self.op.hand(self._script_time(t))

    def buttons(self, t: float):
        return self.op.buttons(self._script_time(t))


def _slope_per_s(t: np.ndarray, y: np.ndarray) -> float | None:
    """Least-squares slope of y over t (units of y per second); None with fewer than 3 samples."""
    if len(t) < 3:
        return None
    return float(np.polyfit(t - t[0], y.astype(float) - float(y[0]), 1)[0])


def _prefault(recorder) -> int:
    """Write every page of the recorder's arrays once (what mlockall does to them at start-up), so
    that recording rows later is not counted as growth. Returns the bytes touched."""
    total = 0
    for v in vars(recorder).values():
        if isinstance(v, np.ndarray) and v.size:
            np.copyto(v, v.copy())
            total += v.nbytes
    return total


def soak(minutes: float = 30.0, scenarios=SOAK_SCENARIOS, warmup_s: float = SOAK_WARMUP_S,
         sample_every_s: float = 1.0, progress_every_s: float = 5.0, period_s: float = 0.001,
         record: bool = True, realtime: bool = False, stream=None) -> dict:
    """Each scenario for ``minutes`` on the real clock at 1/period_s (default 1 kHz), its scripts
    played forwards and backwards in turn (``_PingPong``) so the operators keep working; memory
    sampled every ``sample_every_s`` from inside the loop. Prints progress to ``stream`` (stderr)
    every ``progress_every_s`` and returns, per scenario, the least-squares RSS slope in bytes per
    hour over the samples after the warm-up (``warmup_s`` and SOAK_WARMUP_CYCLES), RSS at the start
    and end of that window, cycles, overruns and events.

    The recorder is attached as in ``teleop-bridge run`` with its arrays touched before the loop
    (``record=False``: no recorder). ``realtime``: the recommended real-time settings where
    permitted (SCHED_FIFO, mlockall, ...); default: gc frozen only, no privileges used. Overrun
    storms are counted, not turned into a FAULT, so the controller keeps running for the soak."""
    minutes = float(minutes)
    if not (math.isfinite(minutes) and minutes > 0.0):
        raise ValueError(f"minutes must be a finite number > 0, got {minutes!r}")
    if not (warmup_s >= 0.0 and sample_every_s > 0.0 and progress_every_s > 0.0 and period_s > 0.0):
        raise ValueError("warmup_s must be >= 0; sample_every_s, progress_every_s and period_s > 0")
    stream = sys.stderr if stream is None else stream
    seconds = 60.0 * minutes
    out = {"minutes_per_scenario": minutes, "period_s": period_s, "warmup_s": warmup_s,
           "sample_every_s": sample_every_s, "scenarios": {}}
    for name in scenarios:
        out["scenarios"][name] = _soak_one(name, seconds, warmup_s, sample_every_s, progress_every_s, period_s,
                                           record, realtime, stream)
        gc.collect()
    return out


def _soak_one(name: str, seconds: float, warmup_s: float, sample_every_s: float, progress_every_s: float,
              period_s: float, record: bool, realtime: bool, stream) -> dict:
    from . import assemble as A
    from . import workcell as W
    from .clock import RealClock
    from .realtime import RealtimeSettings, fifo_permitted
    from .recorder import Recorder
    from .runtime import LoopConfig, Runner
    from .teleop import Bridge

    clock = RealClock()
    scn = A.build(W.load(W.shipped(name), {"loop.period_s": period_s}), clock=clock, t0=clock.now())
    script_s = scn.duration_s
    by_name = {m.name: m for m in scn.masters}
    players = []
    for spec in scn.pairs:
        master = by_name[spec.master]
        if not hasattr(master, "operator"):
            raise ValueError(f"{name}: master {master.name} is not driven by a scripted operator")
        master.operator = _PingPong(scn.operators[spec.master], script_s)
        players.append(master.operator)
    bridge = Bridge(scn.scene, scn.slaves, scn.masters, scn.pairs, scn.params)
    rec_info = None
    if record:
        bridge.recorder = Recorder(bridge, capacity=int(math.ceil(seconds / period_s)) + 16)
        rec_info = {"rows": bridge.recorder.capacity, "every": bridge.recorder.every,
                    "prefaulted_MB": round(_prefault(bridge.recorder) / 1e6, 1)}
    rt = RealtimeSettings.recommended() if realtime and fifo_permitted() else RealtimeSettings(freeze_gc=True)
    loop = LoopConfig(period_s=period_s, overrun_fault_count=LoopConfig().overrun_fault_count, realtime=rt,
                      simulated=False)
    runner = Runner(bridge, loop, clock)
    storms = [0]

    def on_storm(count: int) -> None:  # counted (the service would FAULT here), the soak goes on
        storms[0] += 1
    runner.scheduler.on_overrun_storm = on_storm

    heap = _heap_reader()
    n = int(seconds / sample_every_s) + 8
    t_s = np.full(n, np.nan)
    mem = np.zeros((n, 3), dtype=np.int64)   # VmRSS, RssAnon, malloc heap (bytes)
    cyc = np.zeros(n, dtype=np.int64)
    k = [0]
    next_print = [0.0]
    stats = runner.scheduler  # runner.scheduler.stats is replaced at the start of each run

    def sample(el: float, duration: float) -> None:
        i = k[0]
        if i >= n or el >= duration:  # the call after the loop has ended is not a sample
            return
        rss, anon = _memory()
        t_s[i], mem[i, 0], mem[i, 1] = el, rss, anon
        mem[i, 2] = heap() if heap is not None else -1
        cyc[i] = stats.stats.cycles
        k[0] = i + 1
        if el >= next_print[0]:
            next_print[0] += progress_every_s
            st = stats.stats
            stream.write(f"soak {name}: {el:6.0f}/{duration:.0f} s  cycles {st.cycles} ({st.cycles / max(el, 1e-9):.0f}/s)"
                         f"  overruns {st.overruns}  "
                         f"RSS {rss / 1e6:.1f} MB (anon {anon / 1e6:.1f})  events {len(bridge.events)}  "
                         f"{bridge.state.name}\n")
            stream.flush()

    stream.write(f"soak {name}: {seconds:.0f} s on the real clock at {1.0 / period_s:.0f} Hz, script "
                 f"{script_s:.1f} s played forwards and backwards, warm-up {warmup_s:.0f} s\n")
    stream.flush()
    for p in players:
        p.start = clock.now()
    st = runner.run(seconds, progress=sample, progress_every_s=sample_every_s)
    s = st.summary()
    m = k[0]
    t_all, mem_all, cyc_all = t_s[:m], mem[:m], cyc[:m]
    use = (t_all >= warmup_s) & (cyc_all >= SOAK_WARMUP_CYCLES)
    t_w, mem_w = t_all[use], mem_all[use]
    slopes = [_slope_per_s(t_w, mem_w[:, j]) for j in range(3)]
    cycles_per_s = _slope_per_s(t_w, cyc_all[use])

    def per_h(x):
        return None if x is None else round(x * 3600.0)

    def first_last(j):
        return (int(mem_w[0, j]), int(mem_w[-1, j])) if len(mem_w) else (None, None)

    per_cycle = slopes[0] / cycles_per_s if slopes[0] is not None and cycles_per_s else None
    events = bridge.events
    by_level = collections.Counter(e.level.value for e in events)
    by_code = collections.Counter(e.code.value for e in events)
    rss0, rss1 = first_last(0)
    anon0, anon1 = first_last(1)
    return {
        "seconds": seconds, "script_s": round(script_s, 3), "script_passes": round(seconds / script_s, 1),
        "rss_slope_B_per_h": per_h(slopes[0]),
        "rss_anon_slope_B_per_h": per_h(slopes[1]),
        "malloc_heap_slope_B_per_h": per_h(slopes[2]) if heap is not None else None,
        "rss_slope_B_per_cycle": None if per_cycle is None else round(per_cycle, 3),
        # the same per-cycle growth at the nominal rate (a loaded machine runs fewer cycles per second)
        "rss_slope_B_per_h_at_nominal_rate": None if per_cycle is None else round(per_cycle * 3600.0 / period_s),
        "cycles_per_s": None if cycles_per_s is None else round(cycles_per_s, 1),
        "rss_start_B": rss0, "rss_end_B": rss1, "rss_anon_start_B": anon0, "rss_anon_end_B": anon1,
        "rss_at_loop_start_B": int(mem_all[0, 0]) if m else None,
        "fitted_from_s": round(float(t_w[0]), 1) if len(t_w) else None, "samples_fitted": int(use.sum()),
        "cycles": s["cycles"], "overruns": s["overruns"], "skipped_slots": s["skipped_slots"],
        "max_consecutive_overruns": s["max_consecutive_overruns"],
        "overrun_storms_not_faulted": storms[0],
        "events": len(events), "events_by_level": dict(by_level), "events_by_code": dict(by_code),
        "final_state": bridge.state.name, "qp_failures": bridge.qp_failures_total,
        "lateness_us": s["lateness_us"], "phases_us": s["phases_us"],
        "recorder": rec_info, "settings": runner.applied_settings,
    }
