"""Problem (6) on OSQP: optimum against an independent solver, beta split, switching error,
joint limits, near-parallel shafts, and explicit statuses with a safe command on failure."""
from dataclasses import replace

import numpy as np
import pytest
import quadprog

from controllers import constraints as C
from controllers import quaternion as Q
from controllers.kinematics import RobotKinematics
from controllers.qp import QPConfig, TeleopQP, rotation_term
from sim_backends.scenes import aim_base, dvrk_scene, infant_scene


def integrate(qp, qs, qdot, dt=0.001):
    return [q + dt * qdot[s] for q, s in zip(qs, qp.cols)]


def objective(P, f, x):
    return 0.5 * x @ P @ x + f @ x


def quadprog_solve(P, f, W, w, lb, ub):
    n = len(f)
    Cm = np.vstack([-W, np.eye(n), -np.eye(n)]).T
    b = np.concatenate([-w, lb, -ub])
    return quadprog.solve_qp(P, -f, Cm, b, 0)[0]


@pytest.mark.parametrize("scene", ["infant", "dvrk"])
def test_optimum_matches_quadprog_along_trajectories(scene):
    """Drive targets far outside the constraints so many rows become active; every 20 steps
    compare with quadprog (dense active set) on the same problem: same optimum, constraints met."""
    sc = infant_scene() if scene == "infant" else dvrk_scene()
    # quadprog needs a strictly convex objective: damping on every joint for this comparison
    sc.config = replace(sc.config, lambdas=[[0.01] * k.n for k in sc.kins])
    qp = sc.make_qp()
    t0, r0 = sc.home_targets()
    qs = [q.copy() for q in sc.q0]
    rng = np.random.default_rng(7)
    compared = active_rows = 0
    worst_gap = 0.0
    offs = [np.zeros(3) for _ in qs]
    rots = list(r0)
    for segment in range(6):
        # the master moves the targets continuously (30-60 mm/s) towards points 40 mm away,
        # through cuboid walls, entry-sphere limits and the other tool's shaft
        goal = [rng.uniform(-0.04, 0.04, 3) for _ in qs]
        rgoal = [Q.mul(Q.from_axis_angle(rng.normal(size=3), rng.uniform(0, 0.3)), r) for r in r0]
        for k in range(400):
            a = min(1.0, (k + 1) / 300.0)
            td = [t + o + a * (g - o) for t, o, g in zip(t0, offs, goal)]
            rd = [Q.normalize((1 - a) * r + a * (g if g @ r > 0 else -g)) for r, g in zip(rots, rgoal)]
            res = qp.step(qs, td, rd)
            assert res.ok, res.status
            assert res.max_violation <= 1e-6
            if k % 40 == 0:
                P, f, W, w, lb, ub = qp.dense_problem()
                x_ref = quadprog_solve(P, f, W, w, lb, ub)
                assert np.max(W @ x_ref - w) <= 1e-9
                # OSQP solved the problem tightened by the margin: its objective is at most a
                # little worse, never better than the exact optimum.
                J, Jref = objective(P, f, res.qdot), objective(P, f, x_ref)
                assert J >= Jref - 1e-9 * (1 + abs(Jref))
                assert J - Jref <= 5e-3 * abs(Jref) + 1e-7
                # Joint velocities along a redundant arm's null space, and rotations (weight
                # (1 - alpha)/4), are weakly determined; what the optimum pins down is the
                # objective and, for a feasible point, dx^T P dx <= 2 (J - J*).
                dx = res.qdot - x_ref
                assert dx @ P @ dx <= 2.0 * (J - Jref) + 1e-9
                for kin, s in zip(qp.kins, qp.cols):
                    v, v_ref = kin.J_t @ res.qdot[s], kin.J_t @ x_ref[s]
                    assert np.linalg.norm(v - v_ref) <= 2e-2 * np.linalg.norm(v_ref) + 2e-4
                worst_gap = max(worst_gap, (J - Jref) / abs(Jref))
                compared += 1
                active_rows += int(qp.active(res.qdot).sum())
            qs = integrate(qp, qs, res.qdot)
        offs, rots = goal, rgoal
    assert compared == 60
    print(f'{scene}: worst relative objective gap {worst_gap:.2e}, active rows seen {active_rows}')
    assert active_rows > 10  # the comparison covered active constraints, not just free motion


def test_rotation_term_equals_explicit_jacobian_form():
    k = RobotKinematics("arm", "infant_arm")
    rng = np.random.default_rng(1)
    for _ in range(50):
        k.update(k.q_min + (k.q_max - k.q_min) * rng.random(k.n))
        rd = Q.normalize(rng.normal(size=4))
        r_err, sign = Q.switching_error(k.r, rd)
        Jre = Q.haminus4(rd) @ Q.C4 @ k.rotation_jacobian()
        sigma, g, angle = rotation_term(k.r, rd)
        assert sigma == sign
        assert np.allclose(k.J_w.T @ np.array(g), Jre.T @ r_err, atol=1e-12)
        assert np.isclose(angle, Q.angle_between(k.r, rd), atol=1e-9)


def test_switching_error_picks_the_closer_of_r_and_minus_r():
    r = Q.normalize(np.array([0.3, -0.5, 0.2, 0.7]))
    e, sign = Q.switching_error(r, -r)
    assert sign == 1.0 and np.allclose(e, 0.0, atol=1e-15)
    e, sign = Q.switching_error(r, r)
    assert sign == -1.0 and np.allclose(e, 0.0, atol=1e-15)
    # a QP asked to reach -r (the same orientation) does not move
    sc = infant_scene()
    qp = sc.make_qp()
    t, rr = sc.home_targets()
    res = qp.step(sc.q0, t, [-x for x in rr])
    assert res.ok and np.max(np.abs(res.qdot)) < 1e-4
    assert np.allclose(res.rotation_error, 0.0, atol=1e-7)


def _tip_tip_qp(beta):
    """Two infant arms whose tips start 30 mm apart, exactly at d_safe, and are both asked to
    move 5 mm towards each other: 10 mm of tracking error must be added in total."""
    sc = infant_scene()
    cons = [C.PointPoint("tip_tip", C.RobotPoint(0), C.RobotPoint(1), d_safe=0.030, eta_d=1.0),
            C.JointLimits("l", 0), C.JointLimits("r", 1)]
    cfg = QPConfig(alpha=0.99, beta=beta, eta=80.0, lambdas=[[0.01] * 7, [0.01] * 7])
    return TeleopQP(sc.kins, cons, cfg), sc


@pytest.mark.parametrize("beta, left_mm, right_mm", [(0.5, 5.0, 5.0), (0.99, 0.1, 9.9), (0.01, 9.9, 0.1)])
def test_beta_splits_the_added_tracking_error(beta, left_mm, right_mm):
    qp, sc = _tip_tip_qp(beta)
    t0, r0 = sc.home_targets()
    assert np.isclose(np.linalg.norm(t0[0] - t0[1]), 0.030, atol=1e-9)
    td = [t0[0] + [0.005, 0.0, 0.0], t0[1] - [0.005, 0.0, 0.0]]
    qs = [q.copy() for q in sc.q0]
    for _ in range(3000):
        res = qp.step(qs, td, r0)
        assert res.ok
        qs = integrate(qp, qs, res.qdot)
    res = qp.step(qs, td, r0)
    e = res.translation_error * 1e3
    assert abs(e[0] + e[1] - 10.0) < 0.1                 # the constraint holds the 30 mm
    assert abs(e[0] - left_mm) < 0.03 * 10.0             # and the split is (1 - beta) : beta
    assert abs(e[1] - right_mm) < 0.03 * 10.0
    assert qp.dist[0] >= 0.030 - 1e-6


def test_joint_limits_never_crossed_under_random_targets():
    sc = dvrk_scene()
    qp = sc.make_qp()
    qs = [q.copy() for q in sc.q0]
    t0, r0 = sc.home_targets()
    rng = np.random.default_rng(11)
    for seg in range(10):
        td = [t + rng.uniform(-0.3, 0.3, 3) for t in t0]
        rd = [Q.normalize(rng.normal(size=4)) for _ in r0]
        for _ in range(150):
            res = qp.step(qs, td, rd)
            if res.ok:
                qs = integrate(qp, qs, res.qdot)
            for k, q in zip(qp.kins, qs):
                assert np.all(q >= k.q_min - 1e-9) and np.all(q <= k.q_max + 1e-9)


def test_nearly_parallel_shafts_keep_their_distance():
    """Two PSMs with parallel shafts 14 mm apart are driven into each other: the controller
    stays finite and keeps the 9 mm clearance, including through exact parallelism."""
    kins = [RobotKinematics("left", "psm", aim_base([-0.007, 0, 0.1], [-0.007, 0, 0.0])),
            RobotKinematics("right", "psm", aim_base([0.007, 0, 0.1], [0.007, 0, 0.0]))]
    cons = [C.shaft_shaft("shaft_shaft", 0, 1, d_safe=0.009, eta_d=5.0), C.JointLimits("l", 0), C.JointLimits("r", 1)]
    qp = TeleopQP(kins, cons, QPConfig(beta=0.5, eta=20.0, lambdas=[[0.01] * 6] * 2))
    qs = [np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])] * 2
    for k, q in zip(kins, qs):
        k.update(q)
    assert abs(abs(kins[0].shaft_u @ kins[1].shaft_u) - 1.0) < 1e-12  # exactly parallel
    t0 = [k.t.copy() for k in kins]
    r0 = [k.r.copy() for k in kins]
    td = [t0[0] + [0.01, 0, 0], t0[1] - [0.01, 0, 0]]
    dmin = np.inf
    for _ in range(2000):
        res = qp.step(qs, td, r0)
        assert res.ok, res.status
        assert np.all(np.isfinite(res.qdot))
        qs = integrate(qp, qs, res.qdot)
        dmin = min(dmin, qp.dist[0])
    assert dmin >= 0.009 - 1e-5
    assert dmin < 0.0095  # the constraint was actually reached


def test_infeasible_problem_gives_status_and_zero_command():
    sc = infant_scene()
    cons = [C.PointPlane("impossible", C.RobotPoint(0), [[0, 0, 1.0], [0, 0, -1.0]], [0.05, 0.05], eta_d=50.0)]
    qp = TeleopQP(sc.kins, cons, sc.config)
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert not res.ok and res.status == "infeasible"
    assert np.all(res.qdot == 0.0)


@pytest.mark.parametrize("where", ["q", "t_d", "r_d"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_inputs_give_status_and_zero_command(where, value):
    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    qs = [q.copy() for q in sc.q0]
    args = {"q": qs, "t_d": [x.copy() for x in t], "r_d": [x.copy() for x in r]}
    args[where][1][0] = value
    res = qp.step(args["q"], args["t_d"], args["r_d"])
    assert not res.ok and res.status == "non_finite_input"
    assert np.all(res.qdot == 0.0)
    # and the next good step works again
    res = qp.step(sc.q0, t, r)
    assert res.ok


@pytest.mark.parametrize("value", [np.nan, np.inf])
@pytest.mark.parametrize("where", ["plane offset", "sphere centre"])
def test_non_finite_constraint_data_gives_status_and_zero_command(where, value):
    """Finite inputs but a constraint whose data is not finite (a plane offset or an entry-sphere
    centre set to NaN or inf by a caller): non_finite_data, zero command, OSQP never sees it, and
    the very next step with the data repaired works (the drift compensation does not carry the
    bad step's rows over). The offset reaches only w (u's rows), the centre W (A's data) and w:
    the finiteness check covers both, not only the objective."""
    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    plane = next(c for c in qp.constraints if isinstance(c, C.PointPlane))
    sphere = next(c for c in qp.constraints if isinstance(c, C.PointLine))
    saved = plane.c.copy(), sphere.point.position.copy()
    if where == "plane offset":
        plane.c = plane.c.copy()
        plane.c[2] = value
    else:
        sphere.point.position = sphere.point.position.copy()
        sphere.point.position[1] = value
    res = qp.step(sc.q0, t, r)
    assert not res.ok and res.status == "non_finite_data"
    assert np.all(res.qdot == 0.0) and res.iterations == 0
    plane.c, sphere.point.position = saved
    assert qp.step(sc.q0, t, r).ok


def test_a_step_refused_for_non_finite_constraint_data_still_reports_the_tracking_errors():
    """The tracking errors do not depend on the constraints: a step refused as non_finite_data
    (a NaN plane offset) reports each robot's real translation and rotation error, as a
    feasible step would (targets 3 and 4 mm away and 0.2 rad about z for the first robot),
    not NaN placeholders."""
    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    td = [t[0] + [0.003, 0.0, 0.0], t[1] + [0.0, 0.004, 0.0]]
    rd = [Q.mul(Q.from_axis_angle([0, 0, 1.0], 0.2), r[0]), r[1]]
    plane = next(c for c in qp.constraints if isinstance(c, C.PointPlane))
    plane.c = plane.c.copy()
    plane.c[0] = np.nan
    res = qp.step(sc.q0, td, rd)
    assert not res.ok and res.status == "non_finite_data"
    assert np.allclose(res.translation_error, [0.003, 0.004], rtol=0.0, atol=1e-12)
    assert np.allclose(res.rotation_error, [0.2, 0.0], rtol=0.0, atol=1e-7)


@pytest.mark.parametrize("status", ["OSQP_NON_CVX", "OSQP_SIGINT", "OSQP_UNSOLVED"])
def test_an_osqp_failure_without_a_status_name_is_a_solver_error(monkeypatch, status):
    """OSQP ending with a status that has no name of its own here (non-convex, interrupted,
    unsolved), with no fallback: ok False, status "solver_error" (a string, as every status),
    zero command."""
    import osqp

    sc = infant_scene()
    qp = TeleopQP(sc.kins, sc.constraints, replace(sc.config, fallback=False))
    code = int(getattr(osqp.SolverStatus, status))
    monkeypatch.setattr(qp, "_solve", lambda: (np.full(qp.n, 0.01), code, 10, 1.0))
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert (res.ok, res.status, res.solver) == (False, "solver_error", "osqp")
    assert np.all(res.qdot == 0.0)


def test_iteration_limit_gives_status_and_zero_command():
    sc = infant_scene()
    sc.config = replace(sc.config, max_iter=1, fallback=False)
    qp = sc.make_qp()
    t, r = sc.home_targets()
    res = qp.step(sc.q0, [x + 0.02 for x in t], r)
    assert not res.ok and res.status == "max_iterations"
    assert np.all(res.qdot == 0.0)


def test_daqp_fallback_when_osqp_stalls():
    """With OSQP cut off after one iteration the fallback still returns the exact optimum."""
    sc = infant_scene()
    sc.config = replace(sc.config, lambdas=[[0.01] * 7] * 2, max_iter=1)
    qp = sc.make_qp()
    t, r = sc.home_targets()
    res = qp.step(sc.q0, [x + [0.03, 0.0, 0.03] for x in t], r)
    assert res.ok and res.solver == "daqp" and res.max_violation <= 1e-6
    P, f, W, w, lb, ub = qp.dense_problem()
    # the fallback solved the margin-tightened problem; compare on that one
    m = qp.m
    x_ref = quadprog_solve(P, f, W, qp.u[:m], qp.l[m:], qp.u[m:])
    assert np.allclose(res.qdot, x_ref, atol=1e-6)


def test_certification_scales_a_violating_solution_back():
    sc = infant_scene()
    # no tightening: OSQP's tolerance alone would leave violations
    sc.config = replace(sc.config, margin=0.0, eps_abs=1e-3, eps_rel=1e-3)
    qp = sc.make_qp()
    t, r = sc.home_targets()
    qs = [q.copy() for q in sc.q0]
    scaled = 0
    for k in range(400):
        res = qp.step(qs, [x + [0.03, 0.0, 0.03] for x in t], r)
        assert res.max_violation <= 1e-6
        scaled += res.scaled < 1.0
        qs = integrate(qp, qs, res.qdot)
    assert scaled > 0


def test_config_validation():
    with pytest.raises(ValueError):
        QPConfig(beta=1.5).validate(2)
    with pytest.raises(ValueError):
        QPConfig(weights=[1.0]).validate(2)
    assert np.allclose(QPConfig(beta=0.99).robot_weights(2), [0.99, 0.01])


@pytest.mark.parametrize("kw", [{"beta": 0.0}, {"beta": 1.0}, {"weights": [0.5, 0.0, 0.5]},
                                {"weights": [0.5, -0.1, 0.6]}, {"weights": [0.5, float("nan"), 0.5]}])
def test_a_robot_without_objective_is_rejected(kw):
    """beta = 0 or 1 (or a zero robot weight) zeroes that robot's whole objective block, Lambda
    included, so its motion would be arbitrary whenever a coupling constraint binds (at beta = 1
    the right tip moved 31 mm when the left target was pushed into it). Rejected, saying why."""
    n = 3 if "weights" in kw else 2
    with pytest.raises(ValueError, match="undetermined"):
        QPConfig(**kw).validate(n)
    if "beta" in kw:
        with pytest.raises(ValueError, match="undetermined"):
            dvrk_scene(beta=kw["beta"]).make_qp()


def test_near_absolute_priority_keeps_the_low_priority_robot_determined():
    """beta = 0.999 (the closest to absolute priority a user may ask for): the right tool gives
    way to the left one by what the constraint needs, not by an arbitrary amount."""
    qp, sc = _tip_tip_qp(0.999)
    t0, r0 = sc.home_targets()
    td = [t0[0] + [0.005, 0.0, 0.0], t0[1]]  # only the left target pushes 5 mm into the right tip
    qs = [q.copy() for q in sc.q0]
    for _ in range(3000):
        res = qp.step(qs, td, r0)
        assert res.ok
        qs = integrate(qp, qs, res.qdot)
    res = qp.step(qs, td, r0)
    e = res.translation_error * 1e3
    assert e[0] < 0.05                  # the high-priority tool tracks
    assert abs(e[1] - 5.0) < 0.1        # the other gives way by the 5 mm needed, no more


def test_three_robots_with_a_weight_each():
    """Problem (6) for N = 3: one weight per robot; the heaviest-weighted robot tracks best when
    all three must separate along shared constraints."""
    bases = [aim_base([x, 0.0, 0.1], [x, 0.0, 0.0]) for x in (-0.02, 0.0, 0.02)]
    kins = [RobotKinematics(f"psm{i}", "psm", b) for i, b in enumerate(bases)]
    cons = [C.PointPoint("01", C.RobotPoint(0), C.RobotPoint(1), d_safe=0.02, eta_d=5.0),
            C.PointPoint("12", C.RobotPoint(1), C.RobotPoint(2), d_safe=0.02, eta_d=5.0)]
    cfg = QPConfig(weights=[0.1, 0.8, 0.1], eta=20.0, lambdas=[[0.01] * 6] * 3)
    qp = TeleopQP(kins, cons, cfg)
    qs = [np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])] * 3
    for k, q in zip(kins, qs):
        k.update(q)
    t0 = [k.t.copy() for k in kins]
    r0 = [k.r.copy() for k in kins]
    # robot 1 wants to move 8 mm towards robot 0, which wants to stay: they share the conflict
    td = [t0[0], t0[1] + [-0.008, 0, 0], t0[2]]
    for _ in range(1500):
        res = qp.step(qs, td, r0)
        assert res.ok
        qs = integrate(qp, qs, res.qdot)
    e = qp.step(qs, td, r0).translation_error
    assert qp.dist.min() >= 0.02 - 1e-5
    assert e[1] < e[0]                      # weight 0.8 vs 0.1: robot 1 gets most of its way
    assert abs(e[0] + e[1] - 0.008) < 5e-4  # and the 8 mm conflict is shared between the two


def test_diagnostics_name_every_constraint_and_robot():
    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    res = qp.step(sc.q0, [x + [0.0, 0.0, 0.03] for x in t], r)
    d = qp.diagnostics(res)
    names = [c["name"] for c in d["constraints"]]
    assert names[:7] == ["left/cuboid/-x", "left/cuboid/+x", "left/cuboid/-y", "left/cuboid/+y",
                         "left/cuboid/-z", "left/cuboid/+z", "left/entry_sphere"]
    assert len(names) == 14
    for c in d["constraints"]:
        assert set(c) == {"name", "kind", "distance", "d_safe", "active"}
        assert np.isfinite(c["distance"])
    assert [rb["name"] for rb in d["robots"]] == ["left", "right"]
    assert d["status"] == "solved" and d["iterations"] > 0 and d["solve_time_us"] > 0
    # the entry spheres bind (the shaft is asked to tilt out of them), the distant walls do not
    act = {c["name"]: c["active"] for c in d["constraints"]}
    assert not act["left/cuboid/-x"]


def test_osqp_is_retried_after_a_fallback_streak():
    sc = infant_scene()
    sc.config = replace(sc.config, fallback_cycles=5)
    qp = sc.make_qp()
    t, r = sc.home_targets()
    real = qp._solve
    calls = {"n": 0}

    def stalls_once():
        calls["n"] += 1
        x, st, it, us = real()
        return (x, 7, 150, us) if calls["n"] == 1 else (x, st, it, us)  # 7 = max iterations

    qp._solve = stalls_once
    solvers = [qp.step(sc.q0, t, r).solver for _ in range(10)]
    assert solvers == ["daqp"] * 6 + ["osqp"] * 4  # the stalled cycle, 5 streak cycles, OSQP again
    assert calls["n"] == 5
