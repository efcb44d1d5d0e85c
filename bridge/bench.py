"""Benchmarks that print figures (not timed tests): ``teleop-bridge bench controller|loop``."""
from __future__ import annotations

import gc
import math
import time

import numpy as np

from controllers import quaternion as Q


def _pct(a, p):
    return float(np.percentile(a, p)) if len(a) else None


def _teleop_targets(scene, k: int, dt: float, t0, r0):
    """A smooth master-like motion: each tip circles 20 mm around its start at 0.25 Hz and
    leans towards the other robot, pressing cuboid walls, entry-sphere limits or the other shaft."""
    s = k * dt
    out = []
    for i, t in enumerate(t0):
        side = -1.0 if i == 0 else 1.0
        ph = 2 * math.pi * 0.25 * s + i
        off = np.array([-side * 0.012 + 0.02 * math.cos(ph), 0.02 * math.sin(ph), 0.015 * math.sin(0.5 * ph)])
        if scene.name == "dvrk" and i == 1:
            off[:] = 0.0  # the right tool holds its peg, as in the paper
        if scene.name == "dvrk" and i == 0:
            off = np.array([0.03 + 0.02 * math.cos(ph), 0.01 * math.sin(ph), 0.0])
        out.append(t + off)
    return out, r0


def controller(steps: int = 3000, dt: float = 0.001, quadprog_reference: bool = True) -> dict:
    """Times ``steps`` consecutive teleoperation steps (kinematics of both robots, every
    constraint row, the OSQP solve) for the infant and dVRK cases."""
    from sim_backends.scenes import dvrk_scene, infant_scene

    try:
        import quadprog  # noqa: F401  (test extra; the reference figure is skipped without it)
    except ImportError:
        quadprog_reference = False
    results = {}
    for scene in (infant_scene(), dvrk_scene()):
        qp = scene.make_qp()
        t0, r0 = scene.home_targets()
        qs = [q.copy() for q in scene.q0]
        step_us, solve_us, iters, viol = [], [], [], []
        statuses: dict[str, int] = {}
        ref_us = []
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
                key = res.status if res.solver == "osqp" else f"{res.status}({res.solver})"
                statuses[key] = statuses.get(key, 0) + 1
                if quadprog_reference and k % 10 == 0:
                    ref_us.append(_quadprog_time(qp))
                qs = [q + dt * res.qdot[s] for q, s in zip(qs, qp.cols)]
        finally:
            gc.enable()
        case = {
            "steps": steps,
            "step_median_us": round(_pct(step_us, 50), 1), "step_p99_us": round(_pct(step_us, 99), 1),
            "step_max_us": round(max(step_us), 1),
            "solve_median_us": round(_pct(solve_us, 50), 1), "solve_p99_us": round(_pct(solve_us, 99), 1),
            "iterations_median": float(np.median(iters)), "rows": qp.rows_total,
            "max_violation": float(max(viol)), "statuses": statuses,
            "active_rows_last": int(qp.active(res.qdot).sum()),
        }
        if ref_us:
            case["quadprog_dense_solve_median_us"] = round(_pct(ref_us, 50), 1)
        results["infant" if scene.name == "infant" else "dvrk"] = case
    return results


def _quadprog_time(qp) -> float:
    """Time of quadprog alone on the same dense problem (an independent reference figure)."""
    import quadprog

    P, f, W, w, lb, ub = qp.dense_problem()
    P = P + 1e-9 * np.eye(len(f))
    n = len(f)
    Cm = np.vstack([-W, np.eye(n), -np.eye(n)]).T
    b = np.concatenate([-w, lb, -ub])
    t = time.perf_counter()
    quadprog.solve_qp(P, -f, Cm, b, 0)
    return (time.perf_counter() - t) * 1e6


def loop(seconds: float = 10.0, period_s: float = 0.001) -> dict:
    """The real-clock loop at 1 kHz with the infant controller and mock devices: ``default``
    (no real-time privileges used; gc frozen) and ``fifo`` (SCHED_FIFO 80, pinned to the last
    CPU, mlockall, gc frozen, /dev/cpu_dma_latency held at 0) when SCHED_FIFO is permitted."""
    from drivers import create
    from sim_backends.scenes import infant_scene

    from .clock import RealClock
    from .realtime import RealtimeSettings, fifo_permitted
    from .runtime import LoopConfig, Runner
    from .teleop import Bridge, PairConfig, TeleopParams

    runs = {"default": RealtimeSettings(freeze_gc=True)}
    if fifo_permitted():
        runs["fifo"] = RealtimeSettings.recommended()
    out = {}
    for label, rt in runs.items():
        sc = infant_scene()
        clock = RealClock()
        t0, r0 = sc.home_targets()
        slaves = [create("slave", "mock", name=k.name, n_joints=k.n, q0=q, clock=clock) for k, q in zip(sc.kins, sc.q0)]
        masters = [create("master", "mock", name=f"M{i}", events=[(0.0, "operator_present", True)], clock=clock,
                          trajectory=(lambda t, r=r, i=i: (np.array([0.03 * math.cos(t + i), 0.03 * math.sin(t + i),
                                                                      0.01 * math.sin(0.5 * t)]), r)))
                   for i, r in enumerate(r0)]
        pairs = [PairConfig(f"p{i}", m.name, i, scale=1.0 / 3.0, eta_f=100.0) for i, m in enumerate(masters)]
        bridge = Bridge(sc, slaves, masters, pairs, TeleopParams(period_s=period_s))
        runner = Runner(bridge, LoopConfig(period_s=period_s, overrun_fault_count=1_000_000, realtime=rt,
                                           simulated=False), clock)
        stats = runner.run(seconds)
        s = stats.summary()
        cycles = s["cycles"]
        out[label] = {
            "cycles": cycles, "overruns": s["overruns"], "skipped_slots": s["skipped_slots"],
            "overrun_pct": round(100.0 * s["overruns"] / max(1, cycles), 3),
            "lateness_us": s["lateness_us"], "phases_us": s["phases_us"],
            "settings": runner.applied_settings,
            "final_state": bridge.state.name,
            "qp_failures": bridge.qp_failures_total,
        }
    return out
