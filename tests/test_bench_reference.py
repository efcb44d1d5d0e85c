"""The DQ Robotics + quadprog reference step of ``bench controller`` builds our problem: its P, f,
W, w and bounds equal the control step's (drift compensation off) along the bench trajectory, so
the README's timing comparison is between two ways of computing the same thing."""
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("dqrobotics")

from bridge import workcell as W  # noqa: E402
from bridge.bench import _teleop_targets  # noqa: E402
from bridge.bench_reference import ReferenceStep, dq_reference_step  # noqa: E402
from sim_backends.scenes import infant_scene  # noqa: E402


def test_the_reference_step_builds_our_problem():
    scene = infant_scene()
    scene.config = replace(scene.config, drift_compensation=False)
    qp = scene.make_qp()
    wc = W.load(W.shipped("infant-peg-transfer"))
    ref = ReferenceStep(scene, [W.base_transform(r.base) for r in wc.robots])
    t0, r0 = scene.home_targets()
    qs = [q.copy() for q in scene.q0]
    for k in range(300):
        td, rd = _teleop_targets(scene, k, qp.config.dt, t0, r0)
        res = qp.step(qs, td, rd)
        if k % 30 == 0:
            ours = qp.dense_problem()
            theirs = ref.problem(qs, td, rd)
            for name, a, b in zip("P f W w lb ub".split(), ours, theirs):
                assert np.abs(a - b).max() <= 1e-9 * (1.0 + np.abs(b).max()), name
            x = ref.step(qs, td, rd)
            assert np.abs(x - res.qdot).max() < 0.5   # same problem; OSQP is not exact on the roll
        qs = [q + qp.config.dt * res.qdot[s] for q, s in zip(qs, qp.cols)]


def test_the_reference_benchmark_reports_its_figures():
    out = dq_reference_step(steps=20)
    assert out["steps"] == 20 and 0 < out["step_median_us"] <= out["step_max_us"]
