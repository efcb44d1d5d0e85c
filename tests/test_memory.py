"""No memory growth per cycle (issue 9, finding 5: ``pin.Quaternion(R)`` leaked 80 B per
kinematics update, 160 B per cycle with two arms, more while a pair is ALIGNING).

Measured as the growth of RssAnon (anonymous resident memory: what a leak grows and what
mlockall keeps locked; it leaves out shared-library pages touched for the first time) after a
warm-up, with gc frozen and disabled as the loop runs. The criterion is the issue's: below 1 MB
over 200k cycles (5 B per cycle).

- 200k simulated cycles of the kinematics of both dVRK arms (update's two-frame path), with an
  MTM (the one-frame path) every 10th cycle and ``forward`` every 100th: the only pinocchio calls
  made per cycle.
- The whole loop (Runner, Bridge, Problem (6) on OSQP, mock devices, simulated time, no recorder)
  for 12k cycles through FOLLOWING, CLUTCHED, a stale master, the operator leaving and coming back
  misaligned (ALIGNING, which updates the kinematics once more per cycle), at the same 5 B per cycle:
  200k full cycles take about 4 minutes on a 2-core VM, too long for CI (``teleop-bridge bench soak``
  measures the real-clock loop for as long as wanted).
"""
import gc
import math
import os
import sys

import numpy as np
import pytest

from controllers import quaternion as Q
from controllers.kinematics import RobotKinematics
from sim_backends.scenes import dvrk_scene

pytestmark = pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads RssAnon from /proc (Linux)")

LIMIT_B_PER_CYCLE = 1_000_000 / 200_000


def rss_anon() -> int:
    """Anonymous resident memory of this process (bytes)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no RssAnon in /proc/self/status")


class frozen_gc:
    """gc.collect(); gc.freeze(); gc.disable() as the loop does (``RealtimeSettings.freeze_gc``)."""

    def __enter__(self):
        self.was = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()

    def __exit__(self, *exc):
        gc.unfreeze()
        if self.was:
            gc.enable()


def test_kinematics_over_200k_cycles_grows_below_1_mb():
    sc = dvrk_scene()
    mtm = RobotKinematics("mtm", "mtm_right")
    kins = [*sc.kins, mtm]
    assert [k.shaft_id == k.tip_id for k in kins] == [False, False, True]  # both paths of update
    rng = np.random.default_rng(5)
    qs = [[k.q_min + (k.q_max - k.q_min) * rng.random(k.n) for _ in range(64)] for k in kins]
    left, right = sc.kins
    q_left, q_right, q_mtm = qs

    def cycles(n):
        for c in range(n):
            j = c & 63
            left.update(q_left[j])
            right.update(q_right[j])
            if c % 10 == 0:
                mtm.update(q_mtm[j])
            if c % 100 == 0:
                mtm.forward(q_mtm[j])

    with frozen_gc():
        cycles(5_000)  # warm-up
        r0, b0 = rss_anon(), sys.getallocatedblocks()
        cycles(200_000)
        grown, blocks = rss_anon() - r0, sys.getallocatedblocks() - b0
    print(f"kinematics, 200k cycles: RssAnon {grown:+d} B, {blocks:+d} Python objects")
    assert grown < 1_000_000, f"RssAnon grew {grown} B over 200k cycles ({grown / 200_000:.1f} B/cycle)"
    assert blocks < 1_000, f"{blocks} Python objects more after 200k cycles"


def test_bridge_loop_grows_below_5_bytes_per_cycle_in_every_pair_state():
    from bridge.clock import SimClock
    from bridge.realtime import RealtimeSettings
    from bridge.runtime import SIM_START_S, LoopConfig, Runner
    from bridge.teleop import Bridge, PairConfig, TeleopParams
    from drivers import create

    warm_s, measure_s = 2.0, 12.0
    clock = SimClock(start=SIM_START_S)
    sc = dvrk_scene()
    t0, r0 = sc.home_targets()
    turned = [Q.mul(Q.from_axis_angle([0.0, 0.0, 1.0], math.radians(10.0)), r) for r in r0]

    def trajectory(i):
        def pose(t):
            s = t - SIM_START_S
            p = np.array([0.01 * math.cos(s + i), 0.01 * math.sin(s + i), 0.004 * math.sin(0.5 * s)])
            # master 0: turned 10 deg while its operator is away and for a second after coming back
            return p, (turned[i] if i == 0 and 6.1 <= s < 7.5 else r0[i])
        return pose

    at = lambda s: SIM_START_S + s  # noqa: E731
    events = [[(0.0, "operator_present", True), (at(6.0), "operator_present", False),
               (at(6.5), "operator_present", True)],
              [(0.0, "operator_present", True), (at(4.0), "clutch", True), (at(4.5), "clutch", False)]]
    # small command histories: full within the warm-up (the default keeps 10k, 10 s at 1 kHz)
    slaves = [create("slave", "mock", name=k.name, n_joints=k.n, q0=q, clock=clock, history_len=100)
              for k, q in zip(sc.kins, sc.q0)]
    masters = [create("master", "mock", name=f"M{i}", events=events[i], trajectory=trajectory(i), clock=clock,
                      history_len=100) for i in range(2)]
    masters[1].inject("stop", at=at(9.0), duration=0.2)  # stale master: its pair holds, then re-aligns
    pairs = [PairConfig(f"p{i}", m.name, i, scale=0.5, eta_f=100.0) for i, m in enumerate(masters)]
    bridge = Bridge(sc, slaves, masters, pairs, TeleopParams(period_s=0.001))
    runner = Runner(bridge, LoopConfig(period_s=0.001, overrun_fault_count=None,
                                       realtime=RealtimeSettings(freeze_gc=True), simulated=True), clock)
    marks = [0, 0, 0, 0]
    states = set()

    def mark(j):
        def f(b):
            marks[2 * j], marks[2 * j + 1] = rss_anon(), sys.getallocatedblocks()
        return f

    def watch(b):
        states.update(pr.state.name for pr in b.pairs)

    actions = [(warm_s, mark(0))] + [(warm_s + 0.05 * j, watch) for j in range(1, int(measure_s / 0.05))]
    actions.append((warm_s + measure_s, mark(1)))
    runner.run(warm_s + measure_s + 0.01, actions=actions)
    cycles = int(measure_s / 0.001)
    grown, blocks = marks[2] - marks[0], marks[3] - marks[1]
    print(f"bridge loop, {cycles} cycles: RssAnon {grown:+d} B, {blocks:+d} Python objects, states {sorted(states)}")
    assert {"FOLLOWING", "CLUTCHED", "ALIGNING"} <= states, states
    codes = [e.code.value for e in bridge.events]
    assert {"clutched", "aligning", "master_stale", "master_fresh"} <= set(codes), codes
    assert bridge.state.name == "FOLLOWING", bridge.fault_reason
    assert grown < LIMIT_B_PER_CYCLE * cycles, (
        f"RssAnon grew {grown} B over {cycles} cycles ({grown / cycles:.1f} B/cycle; {blocks} Python objects)")
