"""Run a workcell through the bridge and summarise it (``teleop-bridge run``)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import assemble as A
from . import workcell as W
from .clock import RealClock, SimClock
from .realtime import RealtimeSettings
from .monitor_pub import start_monitoring
from .recorder import Recorder, constraint_summary, joint_limit_summary, summarize_series
from .runtime import SIM_START_S, LoopConfig, Runner
from .teleop import Bridge, TeleopState

SCRIPT_LEAD_S = 0.05   # s, the scripts start this long after the clock's start


@dataclass
class RunResult:
    scenario: A.System
    bridge: Bridge
    stats: object
    summary: dict
    metrics: dict
    recording: object = None     # the recording.McapRecorder of a recorded run


def loop_config(wc: W.Workcell) -> LoopConfig:
    """The loop of a workcell: its period and overrun limit; on the real clock its
    ``[loop.realtime]`` settings, or the recommended ones when there is no such table."""
    lp = wc.loop
    if lp.realtime is not None:
        rt = RealtimeSettings(**lp.realtime.model_dump())
    elif wc.realtime:
        rt = RealtimeSettings.recommended()
    else:
        rt = RealtimeSettings()
    return LoopConfig(period_s=lp.period_s, overrun_fault_count=lp.overrun_fault_count, realtime=rt,
                      simulated=not wc.realtime, align_to=lp.align_to, align_age_s=lp.align_age_s)


def run_workcell(wc: W.Workcell, progress=None, on_event=None, stop=None, monitor_session=None,
                 record=None) -> RunResult:
    """Build workcell ``wc``, run it on the simulated (or, with ``realtime``, the real) clock, and
    summarise it from the encoders.

    ``stop``: a ``runtime.SignalStop`` (or anything with ``attach(masters, now, heartbeat)`` and a
    ``should_stop`` call): it is given the masters and ends the loop when it says so; the summary's
    ``loop.stopped_by`` is its reason (None for a run that ran its duration).

    With ``[monitoring] enabled`` the remote-monitoring publisher (``bridge.monitor_pub``) is
    started before the loop (so before the real-time settings) and closed after the shutdown
    (its liveliness token goes last); ``monitor_session`` replaces its ``zenoh.open`` (tests).
    ``record`` (``recording.RecordOptions``-like: path, split_bytes, split_s, foxglove_port): an MCAP
    recorder fed from a cycle tap and the events, closed after the run."""
    loop = loop_config(wc)
    clock = RealClock() if wc.realtime else SimClock(start=SIM_START_S)
    t0 = clock.now() + SCRIPT_LEAD_S
    scn = A.build(wc, clock=clock, t0=t0)
    duration = scn.duration_s
    bridge = Bridge(scn.scene, scn.slaves, scn.masters, scn.pairs, scn.params, on_event=on_event)
    bridge.recorder = Recorder(bridge, capacity=int(math.ceil(duration / loop.period_s)) + 16)
    runner = Runner(bridge, loop, clock)
    recorder = None
    if record is not None:
        from .recording import McapRecorder

        meta = {**scn.scene.meta, **scn.meta, "scenario": scn.name, "beta": float(scn.scene.config.beta)}
        recorder = McapRecorder(bridge, record.path, workcell=wc, meta=meta, split_bytes=record.split_bytes,
                                split_s=record.split_s, foxglove_port=record.foxglove_port,
                                stats=lambda: runner.scheduler.stats, clock_now=clock.now)
    try:
        monitor = start_monitoring(wc, bridge, runner, open_session=monitor_session)
    except BaseException:
        if recorder is not None:
            recorder.close()
        raise
    if stop is not None:
        stop.attach([pr.master for pr in bridge.pairs], clock.now, lambda: bridge.heartbeat)
    # the scripts start at t0; start the loop there too so operator time and run time agree
    try:
        clock.sleep_until(t0)
        stats = runner.run(duration, progress=progress, should_stop=stop)
    finally:
        try:
            if recorder is not None:
                recorder.close()
        finally:
            if monitor is not None:
                monitor.close()
            # what the writer threads posted after the loop's last publish phase (an error while
            # the recorder drained its queue at close) goes into the log now, after `shutdown`
            bridge.drain_posted()
    metrics = bridge.recorder.encoder_metrics(bridge)
    summary = summarize(scn, bridge, stats, metrics, duration, wc.realtime)
    summary["loop"]["stopped_by"] = runner.stop_reason
    if monitor is not None:
        summary["monitoring"] = monitor.summary()
    if recorder is not None:
        summary["recording"] = recorder.status()
    return RunResult(scn, bridge, stats, summary, metrics, recorder)


def run_scenario(name: str, overrides: dict | None = None, *, beta: float | None = None,
                 duration: float | None = None, realtime: bool = False, progress=None, on_event=None,
                 stop=None) -> RunResult:
    """Run the shipped workcell ``deploy/configs/NAME.toml`` with dotted-key ``overrides``
    (``{"controller.beta": 0.99}``) validated with the file; ``beta``, ``duration`` and
    ``realtime`` are shortcuts for the command-line options."""
    ov = dict(overrides or {})
    if beta is not None:
        ov["controller.beta"] = beta
    if duration is not None:
        ov["duration_s"] = duration
    if realtime:
        ov["realtime"] = True
    return run_workcell(W.load(W.shipped(name), ov), progress=progress, on_event=on_event, stop=stop)


def summarize(scn: A.System, b: Bridge, stats, metrics: dict, duration: float, realtime: bool) -> dict:
    rec = b.recorder
    n = rec.n
    s = stats.summary()
    running = (rec.state[:n] >= TeleopState.ALIGNING).all(axis=1) & (rec.state[:n] != TeleopState.FAULT).all(axis=1)
    robots = {}
    for r, k in enumerate(b.kins):
        err = np.linalg.norm(metrics["tips"][:, r] - rec.t_d[metrics["idx"], r], axis=1)
        err = err[running[metrics["idx"]]]
        te = summarize_series(err * 1e3)
        robots[k.name] = {"tracking_error_mm": {key: (None if v is None else round(v, 4)) for key, v in te.items()}}
    masters = {}
    for p, pr in enumerate(b.pairs):
        f = np.linalg.norm(rec.force[:n, p], axis=1)
        fs = summarize_series(f)
        masters[pr.master.name] = {"pair": pr.name, "force_N": {"max": round(fs["max"] or 0.0, 4),
                                                                "rms": round(fs["rms"] or 0.0, 4)}}
    cons = constraint_summary(b.qp, metrics["dist"][running[metrics["idx"]]])
    jl = joint_limit_summary(b, rec.q_meas[:n][running])
    step = rec.step_us[:n][running]
    loop = {
        "step_time_us": {"median": _r(np.median(step)), "p99": _r(np.percentile(step, 99)), "max": _r(step.max())}
        if step.size else None,
        "cycle_total_us": s["phases_us"]["total"],
        "overruns": s["overruns"], "skipped_slots": s["skipped_slots"],
        "lateness_us": s["lateness_us"] if realtime else None,
    }
    faults = [e.as_dict() for e in b.events if e.level in ("fault", "warning")]
    return {
        "scenario": scn.name, "beta": float(scn.scene.config.beta), "cycles": int(s["cycles"]),
        "period_s": b.dt, "duration_s": duration, "realtime": realtime,
        "parameters": {"alpha": scn.scene.config.alpha, "eta": scn.scene.config.eta,
                       "eta_d": sorted({c.eta_d for c in b.qp.constraints}),
                       "scale": scn.meta.get("scale")},
        "loop": loop,
        # steps DAQP solved: its fallbacks under solver = "osqp", all its steps under "daqp"
        "qp": {"failures": b.qp_failures_total,
               "daqp_fallbacks" if scn.scene.config.solver == "osqp" else "daqp_steps": int(rec.qp_daqp[:n].sum())},
        "robots": robots, "constraints": cons, "joint_limits": jl, "masters": masters,
        "faults": faults, "final_state": b.state.name,
        "events": [e.as_dict() for e in b.events],
    }


def _r(x):
    return None if x is None else round(float(x), 1)


def summary_table(summary: dict) -> str:
    """A terminal table of the main results."""
    lines = [f"scenario {summary['scenario']}  beta {summary['beta']}  {summary['cycles']} cycles "
             f"at {1.0 / summary['period_s']:.0f} Hz  final state {summary['final_state']}"]
    st = summary["loop"]["step_time_us"]
    if st:
        lines.append(f"control step (kinematics + constraints + QP): median {st['median']} us, "
                     f"p99 {st['p99']} us, max {st['max']} us; overruns {summary['loop']['overruns']}")
    lines.append("")
    lines.append(f"{'robot':<10}{'tracking error max':>20}{'rms':>10}{'final':>10}  (mm, from encoders)")
    for name, r in summary["robots"].items():
        t = r["tracking_error_mm"]
        lines.append(f"{name:<10}{_f(t['max']):>20}{_f(t['rms']):>10}{_f(t['final']):>10}")
    lines.append("")
    lines.append(f"{'constraint':<28}{'closest':>14}{'limit':>9}{'max violation':>15}  (mm; restricted zone: "
                 "min distance vs d_safe, safe zone: max distance vs radius)")
    for name, c in summary["constraints"].items():
        if c["zone"] == "safe":
            closest, limit = "max " + format(c["max_distance_mm"], ".3f"), "r " + format(c["d_safe_mm"], ".3f")
        else:
            closest, limit = "min " + format(c["min_distance_mm"], ".3f"), format(c["d_safe_mm"], ".3f")
        lines.append(f"{name:<28}{closest:>14}{limit:>9}{c['max_violation_mm']:>15.5f}")
    for name, c in summary["joint_limits"].items():
        lines.append(f"{name:<28}{'margin ' + format(c['min_margin'], '.4f'):>14}{'':>9}{c['max_violation']:>15.5f}")
    lines.append("")
    lines.append(f"{'master':<10}{'force max':>12}{'rms':>10}  (N)")
    for name, m in summary["masters"].items():
        lines.append(f"{name:<10}{m['force_N']['max']:>12.3f}{m['force_N']['rms']:>10.3f}")
    if summary["faults"]:
        lines.append("")
        lines.append("faults and warnings:")
        for e in summary["faults"]:
            lines.append(f"  t={e['t']:.3f}s {e['level']} {e['source']}: {e['message']}")
    return "\n".join(lines)


def _f(x):
    return "-" if x is None else f"{x:.3f}"
