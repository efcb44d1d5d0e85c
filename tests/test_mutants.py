"""Tests written to kill mutants that survived `make mutate` (mutmut over controllers/).

Each test names the behaviour it protects; together they close the gaps the mutation run showed
in controllers/constraints.py, controllers/qp.py, controllers/quaternion.py and
controllers/geometry.py. Deterministic (fixed seeds and states), a few seconds in all.
"""
import types
from dataclasses import replace

import numpy as np
import pytest

from controllers import constraints as C
from controllers import geometry as G
from controllers import qp as qp_module
from controllers import quaternion as Q
from controllers.kinematics import RobotKinematics
from controllers.qp import QPConfig, QPResult, TeleopQP
from sim_backends.scenes import aim_base, infant_scene


# ----------------------------------------------------------------------------- constraint rows
def _psms():
    out = []
    for name, x, ang in (("left", -0.1, 0.4), ("right", 0.1, -0.4)):
        b = np.eye(4)
        b[:3, :3] = Q.to_matrix(Q.from_axis_angle([0, 1, 0], ang))
        b[:3, 3] = [x, 0.0, 0.15]
        out.append(RobotKinematics(name, "psm", b))
    return out


def _q(k, seed):
    rng = np.random.default_rng(seed)
    return k.q_min + (k.q_max - k.q_min) * (0.1 + 0.8 * rng.random(k.n))


def _rotate(u, omega, t):
    """u rotated by the angular velocity omega for time t (exact, Rodrigues)."""
    w = np.linalg.norm(omega)
    if w == 0.0:
        return u.copy()
    return Q.to_matrix(Q.from_axis_angle(omega, w * t)) @ u


def _world(f, t):
    """Position of a self-moving primitive at time t: a point, or a line's (point, direction)."""
    if isinstance(f, C.WorldPoint):
        return f.position + t * f.velocity
    return f.point + t * f.velocity, _rotate(f.direction, f.omega, t)


def _point_of(kins, f, t):
    if isinstance(f, C.RobotPoint):
        k = kins[f.robot]
        return (k.t if f.frame == "tip" else k.shaft_p).copy()
    return _world(f, t)


def _line_of(kins, f, t):
    if isinstance(f, C.RobotShaft):
        k = kins[f.robot]
        return k.shaft_p.copy(), k.shaft_u.copy()
    return _world(f, t)


def _h(c, kins, t):
    """The row's distance-like function, computed here from first principles (not geometry.py):
    signed plane distances, squared point-point and point-line distances."""
    if isinstance(c, C.PointPlane):
        x = _point_of(kins, c.point, t)
        offsets = c.c + t * np.einsum("ij,ij->i", c.N, c.plane_velocity)
        return c.N @ x - offsets
    if isinstance(c, C.PointPoint):
        d = _point_of(kins, c.a, t) - _point_of(kins, c.b, t)
        return np.array([d @ d])
    x = _point_of(kins, c.point, t)
    p, u = _line_of(kins, c.line, t)
    v = x - p
    w = v - (v @ u) * u
    return np.array([w @ w])


def _check_rows(c, kins, qs, rate=0.0, eps=1e-6):
    """Every row of ``c`` against the VFI formula of the module docstring, built independently:
    restricted ``-J_h qdot <= eta_d (h - h_safe) + zeta_safe``, safe ``J_h qdot <= eta_d (h_safe - h)
    - zeta_safe``, zeta_safe = zeta - h_safe_dot, all divided by the row scale (1 for planes,
    2 max(d, d_safe, ROW_SCALE_FLOOR) otherwise); slack = h - h_safe (restricted) or h_safe - h."""
    cols = [slice(0, kins[0].n), slice(kins[0].n, kins[0].n + kins[1].n)]
    n = cols[-1].stop
    # the QP binds a scale array of ones (planes keep scale 1 and never write it)
    slack, scale = np.full(c.rows, np.nan), np.ones(c.rows) if isinstance(c, C.PointPlane) else np.full(c.rows, np.nan)
    c.bind(cols, slack, scale)
    c.d_safe_rate = rate
    for k, q in zip(kins, qs):
        k.update(q)
    W, w, dist = np.zeros((c.rows, n)), np.zeros(c.rows), np.zeros(c.rows)
    c.evaluate(kins, W, w, dist)
    h = _h(c, kins, 0.0)
    J = np.zeros((c.rows, n))
    for i, (k, q) in enumerate(zip(kins, qs)):
        for j in range(k.n):
            dq = np.zeros(k.n)
            dq[j] = eps
            k.update(q + dq)
            hp = _h(c, kins, 0.0)
            k.update(q - dq)
            hm = _h(c, kins, 0.0)
            J[:, cols[i].start + j] = (hp - hm) / (2 * eps)
        k.update(q)
    zeta = (_h(c, kins, eps) - _h(c, kins, -eps)) / (2 * eps)
    plane = isinstance(c, C.PointPlane)
    d = h if plane else np.sqrt(h)
    h_safe = c.d_safe if plane else c.d_safe ** 2
    h_safe_rate = rate if plane else 2.0 * c.d_safe * rate
    sigma = np.ones(c.rows) if plane else 2.0 * np.maximum(np.maximum(d, c.d_safe), C.ROW_SCALE_FLOOR)
    zeta_safe = zeta - h_safe_rate
    if c.zone == C.RESTRICTED:
        W_ref = -J / sigma[:, None]
        w_ref = (c.eta_d * (h - h_safe) + zeta_safe) / sigma
        g_ref = h - h_safe
    else:
        W_ref = J / sigma[:, None]
        w_ref = (c.eta_d * (h_safe - h) - zeta_safe) / sigma
        g_ref = h_safe - h
    assert np.allclose(dist, d, rtol=1e-12, atol=1e-15)
    assert np.allclose(scale, sigma, rtol=1e-12, atol=0.0), (c.name, scale, sigma)
    assert np.allclose(slack, g_ref, rtol=1e-9, atol=1e-15), (c.name, slack, g_ref)
    assert np.allclose(w, w_ref, rtol=1e-6, atol=1e-9), (c.name, w, w_ref)
    assert np.allclose(W, W_ref, rtol=1e-6, atol=1e-8), (c.name, W, W_ref)
    return d


def _constraint_cases(kins):
    """One of every row path: robot/world/moving primitives, tip and shaft points."""
    mp = C.WorldPoint([0.03, -0.02, 0.05], velocity=[0.01, -0.02, 0.005])
    ml = C.WorldLine([0.0, 0.05, 0.02], [0.3, 0.2, 1.0], velocity=[0.0, 0.01, 0.0], omega=[0.1, -0.2, 0.05])
    plane = lambda name, **kw: C.PointPlane(name, C.RobotPoint(0), [[0.0, 0.2, 1.0], [1.0, 0.0, 0.0]],
                                             [0.05, -0.1], **kw)
    return {
        "plane": plane,
        "tip_vs_moving_point": lambda name, **kw: C.PointPoint(name, C.RobotPoint(0), mp, **kw),
        "tip_vs_other_shaft_point": lambda name, **kw: C.PointPoint(name, C.RobotPoint(0), C.RobotPoint(1, "shaft"), **kw),
        "entry_point_vs_shaft": lambda name, **kw: C.PointLine(name, mp, C.RobotShaft(0), **kw),
        "tip_vs_other_shaft": lambda name, **kw: C.PointLine(name, C.RobotPoint(1), C.RobotShaft(0), **kw),
        "tip_vs_own_shaft": lambda name, **kw: C.PointLine(name, C.RobotPoint(0), C.RobotShaft(0), **kw),
        "tip_vs_moving_line": lambda name, **kw: C.PointLine(name, C.RobotPoint(0), ml, **kw),
        "moving_point_vs_moving_line": lambda name, **kw: C.PointLine(name, mp, ml, **kw),
        # (ml moves along y only: each of the three terms of zeta's -(dD/dp . v) needs its own axis)
        "tip_vs_line_moving_along_every_axis": lambda name, **kw: C.PointLine(
            name, C.RobotPoint(0), C.WorldLine(ml.point, ml.direction, velocity=[0.015, 0.01, -0.02], omega=ml.omega), **kw),
    }


@pytest.mark.parametrize("case", list(_constraint_cases(_psms())))
@pytest.mark.parametrize("zone", [C.RESTRICTED, C.SAFE])
@pytest.mark.parametrize("ratio", [0.5, 2.0])
def test_vfi_rows_match_the_formula_with_gain_rate_and_scale(case, zone, ratio):
    """Every VFI row (W, w, slack, scale) equals the module docstring's formula rebuilt here from
    finite differences, with eta_d != 1, a growing d_safe, moving primitives, and d_safe both below
    (ratio 0.5) and above (ratio 2) the current distance, in both zones."""
    kins = _psms()
    qs = [_q(k, 3 + i) for i, k in enumerate(kins)]
    for k, q in zip(kins, qs):
        k.update(q)
    make = _constraint_cases(kins)[case]
    probe = make("probe")
    d0 = np.abs(_check_rows(probe, kins, qs))
    d_safe = float(ratio * d0.min())
    if case == "tip_vs_own_shaft":  # the tip is on its own shaft axis up to the wrist offset
        assert d0.min() > 1e-3
    c = make(case, zone=zone, d_safe=d_safe, eta_d=3.0)
    if isinstance(c, C.PointPlane):
        c.plane_velocity = [[0.0, 0.0, 0.01], [0.02, 0.0, 0.0]]
    _check_rows(c, kins, qs, rate=0.02)


@pytest.mark.parametrize("zone", [C.RESTRICTED, C.SAFE])
def test_coincident_primitives_give_a_finite_row(zone):
    """A distance and its d_safe both zero (a world point exactly on the tip, an entry point exactly
    on the shaft axis, a line through the tip): the row scale is 2 ROW_SCALE_FLOOR, not 0, so the
    row stays finite instead of dividing by zero."""
    kins = _psms()
    qs = [_q(k, 3 + i) for i, k in enumerate(kins)]
    for k, q in zip(kins, qs):
        k.update(q)
    k0 = kins[0]
    cases = [C.PointPoint("pp", C.RobotPoint(0), C.WorldPoint(k0.t.copy()), zone=zone),
             C.PointLine("entry", C.WorldPoint(k0.shaft_p.copy()), C.RobotShaft(0), zone=zone),
             C.PointLine("line", C.RobotPoint(0), C.WorldLine(k0.t.copy(), [0.0, 0.3, 1.0]), zone=zone)]
    for c in cases:
        slack, scale = np.zeros(1), np.zeros(1)
        c.bind([slice(0, 6), slice(6, 12)], slack, scale)
        W, w, dist = np.zeros((1, 12)), np.zeros(1), np.zeros(1)
        c.evaluate(kins, W, w, dist)
        assert dist[0] == pytest.approx(0.0, abs=1e-12)
        assert scale[0] == 2.0 * C.ROW_SCALE_FLOOR, c.name
        assert np.all(np.isfinite(W)) and np.all(np.isfinite(w))


def test_constraint_defaults_and_forwarded_gains():
    """Constructor defaults are the documented ones (restricted, d_safe 0, eta_d 1, the given
    name) and entry_sphere forwards its radius and eta_d."""
    for c in (C.PointPoint("pp", C.RobotPoint(0), C.RobotPoint(1)),
              C.PointLine("pl", C.RobotPoint(0), C.RobotShaft(1)),
              C.LineLine("ll", C.RobotShaft(0), C.RobotShaft(1)),
              C.PointPlane("pn", C.RobotPoint(0), [[0.0, 0.0, 1.0]], [0.0])):
        assert (c.zone, c.d_safe, c.eta_d) == (C.RESTRICTED, 0.0, 1.0)
        assert c.name == c.names[0].split("/")[0]
    e = C.entry_sphere("es", 1, [0.0, 0.0, 0.1], 0.003, eta_d=4.0)
    assert (e.zone, e.d_safe, e.eta_d, e.line.robot) == (C.SAFE, 0.003, 4.0, 1)
    assert C.entry_sphere("es", 0, [0.0, 0.0, 0.1], 0.003).eta_d == 1.0


def test_world_primitives_are_float64_3_vectors():
    """WorldPoint and WorldLine store float64 3-vectors whatever they are given (ints, float32,
    nested lists), so a float32 input cannot lose precision downstream."""
    p = C.WorldPoint(np.array([[1.0, 2.0, 3.0]], dtype=np.float32), velocity=np.array([[1, 0, 0]]))
    line = C.WorldLine(np.array([[0.0, 1.0, 0.0]], dtype=np.float32), np.array([[0.0, 0.0, 2.0]], dtype=np.float32),
                       velocity=np.array([[0, 1, 0]], dtype=np.float32), omega=np.array([[0, 0, 1]], dtype=np.float32))
    for a in (p.position, p.velocity, line.point, line.direction, line.velocity, line.omega):
        assert a.shape == (3,) and a.dtype == np.float64
    assert np.array_equal(line.direction, [0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- quaternions
def test_skew_is_the_cross_product_matrix():
    """skew(v) @ w == v x w (used for du/dt = omega x u in the inverse kinematics)."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        v, w = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(Q.skew(v) @ w, np.cross(v, w), atol=1e-15)


def test_angle_between_does_not_need_unit_quaternions():
    """angle_between normalises both arguments: scaled quaternions give the same angle."""
    a = Q.from_axis_angle([0.0, 0.0, 1.0], 0.0)
    b = Q.from_axis_angle([0.0, 0.0, 1.0], 0.6)
    assert Q.angle_between(3.0 * a, 0.5 * b) == pytest.approx(0.6, abs=1e-12)
    assert Q.angle_between(0.5 * a, -4.0 * b) == pytest.approx(0.6, abs=1e-12)


# ----------------------------------------------------------------------------- QP: failures, fallback, timing
class _Clock:
    """A perf_counter that advances exactly 0.5 s per call (exact in binary floating point)."""

    def __init__(self):
        self.now = 1000.0

    def perf_counter(self):
        self.now += 0.5
        return self.now


def _whole_half_seconds_us(us):
    """us is a positive whole number of the fake clock's 0.5 s ticks, in microseconds."""
    k = us / 5e5
    return k == round(k) and 1 <= k <= 50


def _stalling_qp(monkeypatch, daqp_solve):
    """Infant scene whose OSQP 'stalls' (max iterations, 0 us) and whose DAQP is ``daqp_solve``,
    on the fake clock."""
    sc = infant_scene()
    qp = sc.make_qp()
    monkeypatch.setattr(qp, "_solve", lambda: (np.zeros(qp.n), 7, 150, 0.0))  # 7 = max iterations
    monkeypatch.setattr(qp_module, "daqp", types.SimpleNamespace(solve=daqp_solve))
    monkeypatch.setattr(qp_module, "time", types.SimpleNamespace(perf_counter=_Clock().perf_counter))
    return qp, sc


def test_a_raising_fallback_is_a_failed_step(monkeypatch):
    """DAQP raising is a failed step (status of the OSQP failure, ok False, zero command), never
    an accepted solution; the times reported are the fake clock's."""
    def boom(*a, **k):
        raise RuntimeError("daqp")

    qp, sc = _stalling_qp(monkeypatch, boom)
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert res.ok is False and res.status == "max_iterations" and not res.qdot.any()
    assert _whole_half_seconds_us(res.solve_time_us), res.solve_time_us
    assert _whole_half_seconds_us(res.step_time_us), res.step_time_us


def test_a_fallback_that_did_not_converge_is_not_used(monkeypatch):
    """A DAQP result without exitflag 1 is refused even when its x is finite (and feasible)."""
    qp, sc = _stalling_qp(monkeypatch, lambda *a, **k: (np.zeros(14), 0.0, -1, {}))
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert res.ok is False and res.status == "max_iterations"


def test_a_converged_fallback_is_used_and_timed(monkeypatch):
    """A converged DAQP solution is returned (solver 'daqp'); its solve time is DAQP's own time in
    microseconds and the step time covers the whole step."""
    x = np.full(14, 1e-4)
    qp, sc = _stalling_qp(monkeypatch, lambda *a, **k: (x.copy(), 0.0, 1, {}))
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert res.ok and res.solver == "daqp" and np.array_equal(res.qdot, x)
    assert res.solve_time_us == 5e5  # one tick between the two clock reads around daqp.solve
    assert _whole_half_seconds_us(res.step_time_us) and res.step_time_us > res.solve_time_us


def test_in_the_daqp_streak_the_solve_time_is_daqps_alone(monkeypatch):
    """After a fallback the next cycles go to DAQP directly (OSQP not run): the step's solve time
    is DAQP's own, nothing added for the OSQP solve that did not happen."""
    x = np.full(14, 1e-4)
    qp, sc = _stalling_qp(monkeypatch, lambda *a, **k: (x.copy(), 0.0, 1, {}))
    t, r = sc.home_targets()
    assert qp.step(sc.q0, t, r).solver == "daqp"              # the fallback: a streak starts
    res = qp.step(sc.q0, t, r)
    assert res.ok and res.solver == "daqp" and res.iterations == 0
    assert res.solve_time_us == 5e5                           # one tick of the fake clock: DAQP's


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_solution_is_non_finite_output_and_resets_the_warm_start(monkeypatch, bad):
    """OSQP 'solved' with a NaN or infinite entry in x: status non_finite_output (not a
    violation), zero command, and OSQP's iterates are reset before the next step. The step checks
    the violation first and sums x only when that is not finite, so this protects the order."""
    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    for j in (0, qp.n - 1):
        x = np.zeros(qp.n)
        x[j] = bad
        monkeypatch.setattr(qp, "_solve", lambda x=x: (x, 1, 10, 1.0))   # 1 = solved
        resets = []
        monkeypatch.setattr(qp.solver, "warm_start", lambda **kw: resets.append(kw))
        res = qp.step(sc.q0, t, r)
        assert res.ok is False and res.status == "non_finite_output" and res.solver == "osqp"
        assert np.array_equal(res.qdot, np.zeros(qp.n)) and len(resets) == 1


def _infant_step_targets(sc):
    t, r = sc.home_targets()
    return [t[0] + [0.003, 0.0, 0.001], t[1] + [0.0, 0.004, 0.0]], r


def test_a_solve_cut_at_max_iter_is_continued_next_cycle_not_restarted():
    """With the fallback off, a step stopped at max_iter keeps OSQP's iterates: the next cycle
    (the same problem) goes on from them and converges within max_iter, where a cold start
    would stop at max_iter again. This is what makes a time or iteration budget that ran out
    cost one held cycle, not every cycle after it (the warm start is reset only after an
    infeasibility certificate)."""
    sc = infant_scene()
    td, r = _infant_step_targets(sc)
    cold = sc.make_qp().step(sc.q0, td, r)
    assert cold.ok and cold.iterations >= 20
    budget = cold.iterations // 2
    sc.config = replace(sc.config, max_iter=budget, fallback=False)
    qp = sc.make_qp()
    first = qp.step(sc.q0, td, r)
    assert first.ok is False and first.status == "max_iterations" and first.iterations == budget
    again = sc.make_qp()
    again.step(sc.q0, td, r)
    again.solver.warm_start(x=again.zero, y=np.zeros(again.m + again.n))  # what a reset would do
    redo = again.step(sc.q0, td, r)
    assert redo.iterations == budget and redo.status != "solved"            # reset: the budget again
    second = qp.step(sc.q0, td, r)
    assert second.ok and second.status == "solved" and second.iterations < budget
    assert np.allclose(second.qdot, cold.qdot, atol=1e-2)


def test_after_an_infeasible_step_osqp_itself_starts_cold():
    """The controller resets OSQP's iterates after an infeasibility certificate (their duals
    diverge). OSQP 1.x already does so itself (``store_solution`` cold-starts x, z and y when
    there is no solution), so the next step is bit for bit the same with the controller's reset
    as without it: this is why the mutants that weaken that reset (docs/mutation.md, ``step``
    73, 80, 81) are equivalent with this OSQP. If an OSQP upgrade stops doing it, this fails and
    the controller's own reset is then the one that counts."""
    def run(reset):
        sc = infant_scene()
        slab = C.PointPlane("slab", C.RobotPoint(0), [[0, 0, 1.0], [0, 0, -1.0]], [0.05, 0.05], eta_d=50.0)
        sc.constraints = [*sc.constraints, slab]   # z >= c0 and -z >= c1: no qdot meets both
        td, r = _infant_step_targets(sc)
        qp = sc.make_qp()
        if not reset:
            qp.solver.warm_start = lambda **kw: None
        bad = qp.step(sc.q0, td, r)
        assert bad.ok is False and bad.status == "infeasible", bad.status
        slab.c[:] = -1.0                           # inactive: feasible again
        return [qp.step(sc.q0, td, r) for _ in range(3)]

    with_reset, without = run(True), run(False)
    for a, b in zip(with_reset, without):
        assert a.ok and (a.status, a.iterations, a.solver) == (b.status, b.iterations, b.solver)
        assert np.array_equal(a.qdot, b.qdot)


def test_a_failed_step_still_reports_the_tracking_errors():
    """On failure (infeasible) ok is the bool False and translation/rotation errors are the real
    per-robot errors, not placeholders."""
    sc = infant_scene()
    cons = [C.PointPlane("impossible", C.RobotPoint(0), [[0, 0, 1.0], [0, 0, -1.0]], [0.05, 0.05], eta_d=50.0)]
    qp = TeleopQP(sc.kins, cons, sc.config)
    t, r = sc.home_targets()
    td = [t[0] + [0.003, 0.0, 0.0], t[1] + [0.0, 0.004, 0.0]]
    rd = [Q.mul(Q.from_axis_angle([0, 0, 1.0], 0.2), r[0]), r[1]]
    res = qp.step(sc.q0, td, rd)
    assert res.ok is False and res.status == "infeasible"
    assert np.allclose(res.translation_error, [0.003, 0.004], atol=1e-12)
    assert np.allclose(res.rotation_error, [0.2, 0.0], atol=1e-7)


def _certify_qp():
    kins = [RobotKinematics("psm", "psm", aim_base([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]))]
    cons = [C.PointPlane("p", C.RobotPoint(0), [[0, 0, 1.0], [0, 1.0, 0]], [-1.0, -1.0])]
    qp = TeleopQP(kins, cons, QPConfig(lambdas=[[0.01] * 6]))
    qp.W = np.zeros((2, 6))
    qp.w = np.ones(2)
    qp.lb = -np.ones(6)
    qp.ub = np.ones(6)
    return qp


def test_certification_scale_for_each_kind_of_violation():
    """_certify returns the largest s in [0, 1] with s x feasible: for a violated upper bound, a
    violated lower bound and a violated row (s = w / (W x)); s = 0 for a violated row with w = 0;
    a group whose violated rows include one with w < 0 cannot be fixed by scaling and is left as is;
    rows within the tolerance of their bound do not count as violated."""
    qp = _certify_qp()
    x = np.zeros(6)
    x[0] = 2.0
    assert qp._certify(x) == 0.5                  # upper bound 1
    x[0] = -4.0
    assert qp._certify(x) == 0.25                 # lower bound -1
    qp.W[0, 1] = 1.0
    qp.w[0] = 0.25
    x = np.zeros(6)
    x[1] = 0.8
    assert qp._certify(x) == pytest.approx(0.3125, rel=1e-15)   # 0.25 / 0.8
    qp.w[0] = 0.0
    assert qp._certify(x) == 0.0                  # a violated row at w = 0: hold
    qp.w[0] = 0.25
    qp.W[1, 2] = 1.0
    qp.w[1] = -1e-7
    x[2] = -1e-7 + 5e-7                           # within the 1e-6 tolerance of its (negative) bound
    assert qp._certify(x) == pytest.approx(0.3125, rel=1e-15)
    x[2] = -1e-7 + 5e-6                           # now violated, with w < 0: scaling cannot help
    assert qp._certify(x) == 1.0


def test_active_rows_and_diagnostics_fields():
    """active(q) marks exactly the rows with w - W qdot < tol; diagnostics carries every result
    field under its documented key, and each constraint's 'active' flag."""
    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    res = qp.step(sc.q0, [x + [0.0, 0.0, 0.03] for x in t], r)
    act = qp.active(res.qdot)
    assert act.dtype == bool
    assert np.array_equal(act, (qp.w - qp.W @ res.qdot) < 1e-4)
    assert act.any() and not act.all()
    d = qp.diagnostics(res)
    assert set(d) == {"status", "iterations", "solve_time_us", "step_time_us", "max_violation",
                      "constraints", "robots"}
    assert (d["step_time_us"], d["max_violation"]) == (res.step_time_us, res.max_violation)
    assert [c["active"] for c in d["constraints"]] == list(act)
    for i, rb in enumerate(d["robots"]):
        assert rb == {"name": qp.kins[i].name, "translation_error": res.translation_error[i],
                      "rotation_error": res.rotation_error[i]}


def test_a_qp_without_vfi_rows_has_empty_diagnostics():
    """With joint limits only (no W rows), active() is an empty bool array and diagnostics lists
    no constraints (no crash on the m = 0 path)."""
    kins = [RobotKinematics("psm", "psm", aim_base([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]))]
    qp = TeleopQP(kins, [C.JointLimits("jl", 0)], QPConfig(lambdas=[[0.01] * 6]))
    q = np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])
    kins[0].update(q)
    res = qp.step([q], [kins[0].t + [0.0, 0.0, 0.01]], [kins[0].r.copy()])
    assert res.ok
    act = qp.active(res.qdot)
    assert act.dtype == bool and act.shape == (0,)
    assert qp.diagnostics(res)["constraints"] == []


def _canonical(q):
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def _rotations():
    """Random rotations (a third of them with trace <= 0, so every Shepperd branch is used),
    half-turns about each axis, rotations whose computed w is negative in a diagonal branch, and a
    rotation by about a half-turn about an axis close to z with tiny x > y, where the x branch
    would cancel catastrophically (the z branch must be chosen: the largest diagonal element)."""
    rng = np.random.default_rng(42)
    qs = [_canonical(rng.normal(size=4)) for _ in range(300)]
    for axis in np.eye(3):
        for angle in (np.pi, np.pi - 1e-3):
            qs.append(_canonical(Q.from_axis_angle(axis, angle)))
    for axis in ([1e-7, 0.0, 1.0], [3e-8, 1e-8, 1.0]):
        for angle in (np.pi, np.pi - 0.01):
            qs.append(_canonical(Q.from_axis_angle(axis, angle)))
    qs.append(_canonical(np.array([0.05, -0.9, 0.3, 0.2])))
    qs.append(_canonical(np.array([0.05, 0.2, -0.9, 0.3])))
    qs.append(_canonical(np.array([0.05, 0.3, 0.2, -0.9])))
    return qs


def test_from_matrix_inverts_to_matrix_on_every_branch():
    """from_matrix(to_matrix(q)) is q (the representative with w >= 0), to rounding, for rotations
    that exercise the trace branch and each of the three diagonal branches of Shepperd's method."""
    branches = set()
    for q in _rotations():
        R = Q.to_matrix(q)
        tr, diag = np.trace(R), np.diag(R)
        branches.add("w" if tr > 0 else "xyz"[int(np.argmax(diag))])
        p = Q.from_matrix(R)
        assert p[0] >= 0.0
        assert np.allclose(p, q, atol=1e-9), (q, p)
        assert np.allclose(Q.to_matrix(p), R, atol=1e-12)
    assert branches == {"w", "x", "y", "z"}


def test_from_matrix_returns_a_unit_quaternion_for_a_slightly_non_orthonormal_matrix():
    """A measured rotation a little off orthonormal (scaled by 1 + 1e-6) still gives a unit
    quaternion (to rounding) of the same rotation (to the size of the error)."""
    for q in _rotations()[:40]:
        p = Q.from_matrix((1.0 + 1e-6) * Q.to_matrix(q))
        assert np.linalg.norm(p) == pytest.approx(1.0, abs=1e-15)
        assert np.allclose(p, q, atol=1e-5)


def test_from_axis_angle_normalises_in_double_precision():
    """A float32 axis is normalised in float64: the quaternion is unit to 1e-15."""
    axis = np.array([0.1, 0.7, 0.3], dtype=np.float32)
    q = Q.from_axis_angle(axis, 1.0)
    ref = Q.from_axis_angle(axis.astype(float), 1.0)
    assert q.dtype == np.float64
    assert np.allclose(q, ref, atol=1e-15, rtol=0.0)


# ----------------------------------------------------------------------------- shaft-shaft rows
def _segment_of(kins, f, t):
    if isinstance(f, C.RobotShaft):
        k = kins[f.robot]
        return k.shaft_p.copy(), k.shaft_u.copy(), -k.shaft_length, 0.0
    p, u = _world(f, t)
    return p, u, f.lo, f.hi


def _branch_D(c, kins, t):
    """The five branch distances; inf for a missing interior pair (turned into nan by the
    differences below, and masked out)."""
    p1, u1, lo1, hi1 = _segment_of(kins, c.a, t)
    p2, u2, lo2, hi2 = _segment_of(kins, c.b, t)
    return np.array([br[2] for br in G.segment_branches(p1, u1, lo1, hi1, p2, u2, lo2, hi2)])


def _check_lineline_rows(c, kins, qs, rate, eps=1e-6):
    """Each branch row of a LineLine against the VFI formula (h = that branch's squared distance,
    from geometry.segment_branches, differentiated numerically); a branch that does not exist
    (no interior pair) is the row 0 <= INACTIVE_ROW_BOUND."""
    cols = [slice(0, kins[0].n), slice(kins[0].n, kins[0].n + kins[1].n)]
    n = cols[-1].stop
    slack, scale = np.full(c.rows, np.nan), np.full(c.rows, np.nan)
    c.bind(cols, slack, scale)
    c.d_safe_rate = rate
    for k, q in zip(kins, qs):
        k.update(q)
    W, w, dist = np.zeros((c.rows, n)), np.zeros(c.rows), np.zeros(c.rows)
    c.evaluate(kins, W, w, dist)
    D = _branch_D(c, kins, 0.0)
    live = np.isfinite(D)
    J = np.zeros((c.rows, n))
    for i, (k, q) in enumerate(zip(kins, qs)):
        for j in range(k.n):
            dq = np.zeros(k.n)
            dq[j] = eps
            k.update(q + dq)
            Dp = _branch_D(c, kins, 0.0)
            k.update(q - dq)
            Dm = _branch_D(c, kins, 0.0)
            J[live, cols[i].start + j] = (Dp - Dm)[live] / (2 * eps)
        k.update(q)
    zeta = np.zeros(c.rows)
    zeta[live] = ((_branch_D(c, kins, eps) - _branch_D(c, kins, -eps)) / (2 * eps))[live]
    assert np.allclose(dist, np.sqrt(D[live].min()), rtol=1e-12)
    h_safe, h_safe_rate = c.d_safe ** 2, 2.0 * c.d_safe * rate
    for r in range(c.rows):
        if not live[r]:
            assert not W[r].any() and w[r] == C.INACTIVE_ROW_BOUND and slack[r] == C.INACTIVE_ROW_BOUND
            continue
        sigma = 2.0 * max(np.sqrt(D[r]), c.d_safe, C.ROW_SCALE_FLOOR)
        if c.zone == C.RESTRICTED:
            W_ref, w_ref, g_ref = -J[r] / sigma, (c.eta_d * (D[r] - h_safe) + zeta[r] - h_safe_rate) / sigma, D[r] - h_safe
        else:
            W_ref, w_ref, g_ref = J[r] / sigma, (c.eta_d * (h_safe - D[r]) - zeta[r] + h_safe_rate) / sigma, h_safe - D[r]
        name = c.names[r]
        assert scale[r] == pytest.approx(sigma, rel=1e-12), name
        assert slack[r] == pytest.approx(g_ref, rel=1e-9, abs=1e-15), name
        assert w[r] == pytest.approx(w_ref, rel=1e-6, abs=1e-9), name
        assert np.allclose(W[r], W_ref, rtol=1e-6, atol=1e-8), name
    return D


def _lineline_cases(kins):
    k0, k1 = kins
    mid = k0.shaft_p - 0.5 * k0.shaft_length * k0.shaft_u      # middle of shaft 0
    across = np.cross(k0.shaft_u, k1.shaft_u)
    moving = dict(velocity=[0.0, 0.01, -0.02], omega=[0.1, -0.2, 0.05])
    crossing = lambda: C.WorldLine(mid + 0.01 * across / np.linalg.norm(across), k1.shaft_u, lo=-0.05, hi=0.05, **moving)
    # (``moving`` has no x velocity: each term of zeta's dD/dp . v needs its own axis)
    oblique = lambda: C.WorldLine(mid + 0.01 * across / np.linalg.norm(across), k1.shaft_u, lo=-0.05, hi=0.05,
                                  velocity=[0.015, 0.01, -0.02], omega=moving["omega"])
    parallel = lambda: C.WorldLine(mid + [0.0, 0.012, 0.0], k0.shaft_u, lo=-0.05, hi=0.05, **moving)
    return {
        "shaft_vs_shaft": lambda **kw: C.LineLine("ll", C.RobotShaft(0), C.RobotShaft(1), **kw),
        "moving_segment_vs_shaft": lambda **kw: C.LineLine("ll", crossing(), C.RobotShaft(0), **kw),
        "shaft_vs_moving_segment": lambda **kw: C.LineLine("ll", C.RobotShaft(0), crossing(), **kw),
        "shaft_vs_parallel_segment": lambda **kw: C.LineLine("ll", C.RobotShaft(0), parallel(), **kw),
        "segment_moving_along_every_axis_vs_shaft": lambda **kw: C.LineLine("ll", oblique(), C.RobotShaft(0), **kw),
        "shaft_vs_segment_moving_along_every_axis": lambda **kw: C.LineLine("ll", C.RobotShaft(0), oblique(), **kw),
        "moving_segment_vs_moving_segment": lambda **kw: C.LineLine(
            "ll", crossing(), C.WorldLine(mid - [0.0, 0.0, 0.02], [1.0, 0.3, 0.0], lo=-0.05, hi=0.05,
                                          velocity=[0.02, 0.0, 0.01], omega=[0.0, 0.3, 0.1]), **kw),
    }


@pytest.mark.filterwarnings("ignore:invalid value encountered in subtract:RuntimeWarning")
@pytest.mark.parametrize("case", list(_lineline_cases(_psms())))
@pytest.mark.parametrize("zone", [C.RESTRICTED, C.SAFE])
@pytest.mark.parametrize("ratio", [0.5, 2.0])
def test_segment_branch_rows_match_the_formula(case, zone, ratio):
    """Every branch row of a segment-segment constraint (W, w, slack, scale) equals the VFI
    formula with eta_d != 1, a growing d_safe and segments moving on their own (as either
    primitive), in both zones and with d_safe below and above the distance; a missing interior
    pair (parallel segments) is the row 0 <= INACTIVE_ROW_BOUND exactly."""
    kins = _psms()
    qs = [_q(k, 11 + i) for i, k in enumerate(kins)]
    for k, q in zip(kins, qs):
        k.update(q)
    make = _lineline_cases(kins)[case]
    D = _branch_D(make(), kins, 0.0)
    d = float(np.sqrt(D[np.isfinite(D)].min()))
    assert d > 1e-3
    c = make(zone=zone, d_safe=ratio * d, eta_d=3.0)
    D = _check_lineline_rows(c, kins, qs, rate=0.02)
    if case == "shaft_vs_parallel_segment":
        assert not np.isfinite(D[0])
    if case == "moving_segment_vs_shaft":
        assert np.isfinite(D[0])


def test_intersecting_segments_give_a_finite_row():
    """Segments that intersect, with d_safe 0: every row's scale is at least 2 ROW_SCALE_FLOOR
    (no division by zero) and the rows are finite."""
    kins = _psms()
    qs = [_q(k, 11 + i) for i, k in enumerate(kins)]
    for k, q in zip(kins, qs):
        k.update(q)
    k0 = kins[0]
    mid = k0.shaft_p - 0.5 * k0.shaft_length * k0.shaft_u
    c = C.LineLine("x", C.RobotShaft(0), C.WorldLine(mid, [0.2, 1.0, 0.1], lo=-0.05, hi=0.05))
    slack, scale = np.zeros(5), np.zeros(5)
    c.bind([slice(0, 6), slice(6, 12)], slack, scale)
    W, w, dist = np.zeros((5, 12)), np.zeros(5), np.zeros(5)
    c.evaluate(kins, W, w, dist)
    assert dist[0] < 1e-9
    assert scale[0] == 2.0 * C.ROW_SCALE_FLOOR
    assert np.all(scale >= 2.0 * C.ROW_SCALE_FLOOR)
    assert np.all(np.isfinite(W)) and np.all(np.isfinite(w))


def test_shaft_shaft_defaults():
    """shaft_shaft builds the restricted five-row LineLine between two robots' shafts with the
    given d_safe and eta_d (default 1)."""
    c = C.shaft_shaft("ss", 0, 1, d_safe=0.004)
    assert (c.zone, c.d_safe, c.eta_d, c.robots, c.rows) == (C.RESTRICTED, 0.004, 1.0, (0, 1), 5)
    assert C.shaft_shaft("ss", 1, 0, d_safe=0.004, eta_d=2.5).eta_d == 2.5


# ----------------------------------------------------------------------------- geometry
def test_segment_branches_accepts_plain_sequences():
    """segment_branches takes numpy arrays or plain sequences (lists, tuples) for its points and
    directions, with identical results."""
    p1, u1 = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    p2, u2 = np.array([0.3, 0.2, 0.1]), Q.normalize(np.array([0.2, 1.0, 0.3]))
    ref = G.segment_branches(p1, u1, -0.5, 0.5, p2, u2, -0.4, 0.4)
    assert np.isfinite(ref[0][2])
    for conv in (list, tuple):
        got = G.segment_branches(conv(p1), conv(u1), -0.5, 0.5, conv(p2), conv(u2), -0.4, 0.4)
        assert got == ref


def _exact_interior(p1, u1, p2, u2):
    """The infinite lines' closest pair (s, t) for these float inputs, in 60-digit arithmetic."""
    import mpmath as mp

    with mp.workdps(60):
        P1, U1, P2, U2 = (mp.matrix([mp.mpf(float(x)) for x in v]) for v in (p1, u1, p2, u2))
        dot = lambda a, b: sum(a[i] * b[i] for i in range(3))
        r = P1 - P2
        a, e, b, c, f = dot(U1, U1), dot(U2, U2), dot(U1, U2), dot(U1, r), dot(U2, r)
        den = a * e - b * b
        return float((b * f - c * e) / den), float((a * f - b * c) / den)


@pytest.mark.parametrize("angle, tol", [(1e-6, 1e-11), (1e-9, 1e-8)])
@pytest.mark.parametrize("antiparallel", [False, True])
def test_interior_pair_is_accurate_near_parallel_and_antiparallel(angle, tol, antiparallel):
    """The interior closest pair of nearly parallel, and nearly antiparallel, segments in a
    generic orientation is found and accurate (against 60 digits): the near-(anti)parallel
    cross product is formed without cancellation on both sides of b = 0."""
    for quat in ([0.8, 0.3, -0.4, 0.2], [0.1, -0.7, 0.5, 0.45], [0.6, 0.6, 0.3, -0.4]):
        R = Q.to_matrix(Q.normalize(np.array(quat)))
        a = np.pi - angle if antiparallel else angle
        u1, u2 = R @ np.array([0.0, 0.0, 1.0]), R @ np.array([np.sin(a), 0.0, np.cos(a)])
        t0 = 0.12 if antiparallel else -0.12
        p2 = R @ np.array([0.0, 0.003, -0.1]) - t0 * u2      # the lines pass 3 mm apart near s = -0.1
        s_ref, t_ref = _exact_interior(np.zeros(3), u1, p2, u2)
        assert -0.3 < s_ref < 0.0 and -0.3 < t_ref < 0.3
        s, t, D = G.segment_branches(np.zeros(3), u1, -0.3, 0.0, p2, u2, -0.3, 0.3)[0]
        assert np.isfinite(D)
        assert abs(s - s_ref) <= tol and abs(t - t_ref) <= tol, (s - s_ref, t - t_ref)


def test_certification_and_active_rows_at_their_exact_tolerances():
    """A bound exceeded by exactly the certification tolerance counts as met (no scaling), one
    exceeded by a little more does not; a row whose slack is exactly the active tolerance is not
    active, one with less slack is."""
    qp = _certify_qp()
    tol = qp.config.tolerance
    x = np.zeros(6)
    x[0] = 1.0 + tol                      # ub + tolerance, the same float the check forms
    assert qp._certify(x) == 1.0
    x[0] = 1.0 + 4 * tol
    assert qp._certify(x) == pytest.approx(1.0 / x[0], rel=1e-15)
    qp.w = np.array([1e-4, 0.5e-4])
    assert qp.active(np.zeros(6), tol=1e-4).tolist() == [False, True]


# ----------------------------------------------------------------------------- mapping, kinematics, impedance
def test_capture_says_which_input_is_wrong():
    """capture refuses each bad input on its own, with the reason: a wrong shape of any one of the
    four (a 3-vector quaternion would otherwise fail deep in the product), a NaN in any one, a
    quaternion of norm exactly 1e-9 (the zero-norm threshold is exclusive); nothing is captured."""
    from controllers.mapping import MotionMapping

    good = [np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])]
    for i, (bad_shape, nan) in enumerate(((np.zeros(4), np.array([0.0, np.nan, 0.0])),
                                          (np.zeros(3), np.array([1.0, np.nan, 0.0, 0.0])),
                                          (np.zeros(2), np.array([np.nan, 0.0, 0.0])),
                                          (np.zeros(3), np.array([1.0, 0.0, 0.0, np.nan])))):
        mp = MotionMapping(0.5)
        args = list(good)
        args[i] = bad_shape
        with pytest.raises(ValueError, match=r"^expected positions \(3,\) and quaternions \(4,\)$"):
            mp.capture(*args)
        args[i] = nan
        with pytest.raises(ValueError, match=r"^capture needs finite poses$"):
            mp.capture(*args)
        assert not mp.captured
    for i in (1, 3):
        mp = MotionMapping(0.5)
        args = list(good)
        args[i] = np.array([1e-9, 0.0, 0.0, 0.0])
        with pytest.raises(ValueError, match=r"^zero-norm quaternion$"):
            mp.capture(*args)
        args[i] = np.array([2e-9, 0.0, 0.0, 0.0])
        mp.capture(*args)
        assert mp.captured


def test_shaft_segment_is_the_segment_the_shaft_constraints_use():
    """shaft_segment() gives the proximal and distal ends of the segment that LineLine rows treat
    as the shaft (shaft_p + s shaft_u, s in [-shaft_length, 0]): the proximal end is one shaft
    length from the distal end, back along the distal direction."""
    k = _psms()[0]
    k.update(_q(k, 5))
    p, u, lo, hi = C.LineLine._line([k], C.RobotShaft(0))
    p, u = np.array(p), np.array(u)
    a, b = k.shaft_segment()
    assert np.allclose(a, p + lo * u, atol=1e-15) and np.allclose(b, p + hi * u, atol=1e-15)
    assert np.linalg.norm(b - a) == pytest.approx(k.shaft_length, rel=1e-12)
    assert (b - a) @ k.shaft_u > 0.0


def test_invalid_impedance_input_sets_last_valid_to_false():
    """last_valid is a bool: False after a non-finite input, True after a good one."""
    from controllers.impedance import MasterImpedance

    imp = MasterImpedance(100.0, 1.0, 0.001)
    imp.compute(np.array([np.nan, 0.0, 0.0]), np.eye(3), 0.5, np.zeros(3))
    assert imp.last_valid is False
    imp.compute(np.zeros(3), np.eye(3), 0.5, np.zeros(3))
    assert imp.last_valid is True


# ----------------------------------------------------------------------------- slerp
def test_slerp_turns_a_fraction_of_the_way_about_the_relative_axis():
    """slerp(a, b, s) with b = rot(axis, theta) a is rot(axis, s theta) a (built here from the axis
    and angle), for b or -b (the shorter arc either way), at s = 0 and 1 too; for a tiny angle
    (1e-10 rad, where the sine formula would divide by ~0) the result is still that rotation to
    rounding (a linear blend, to 1e-15); slerp(a, a) is a even when the rounded cosine of a with
    itself exceeds 1."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        a = Q.normalize(rng.normal(size=4))
        axis = Q.normalize(rng.normal(size=3))
        theta = rng.uniform(0.05, 3.0)
        b = Q.mul(Q.from_axis_angle(axis, theta), a)
        for s in (0.0, 0.3, 0.5, 1.0):
            ref = Q.mul(Q.from_axis_angle(axis, s * theta), a)
            for bb in (b, -b):
                got = Q.slerp(a, bb, s)
                assert np.linalg.norm(got) == pytest.approx(1.0, abs=1e-12)
                # shorter arc: the result turns s*theta from a when b is within 180 deg, else
                # s*(2 pi - theta) the other way; either way it is sign-equivalent to ref here
                if theta <= np.pi:
                    assert min(np.linalg.norm(got - ref), np.linalg.norm(got + ref)) < 1e-12, (theta, s)
    a = Q.normalize(np.array([0.3, -0.5, 0.7, 0.1]))
    axis = np.array([0.0, 0.0, 1.0])
    b = Q.mul(Q.from_axis_angle(axis, 1e-10), a)
    for s in (0.25, 0.5):
        ref = Q.mul(Q.from_axis_angle(axis, s * 1e-10), a)
        assert np.abs(Q.slerp(a, b, s) - ref).max() < 1e-15 and np.abs(ref - a).max() > 1e-12
    over = [q for q in (Q.normalize(rng.normal(size=4)) for _ in range(2000))
            if float(np.dot(q, q)) / (np.linalg.norm(q) * np.linalg.norm(q)) > 1.0]
    assert over
    for q in over[:5]:
        assert np.abs(Q.slerp(q, q, 0.4) - q).max() < 1e-15


def test_slerp_of_equally_scaled_quaternions_is_that_of_the_unit_ones():
    """The same rotation scaled by the same factor (1.5 here) on both ends: the angle between them
    is measured on the normalised quaternions, so the interpolated orientation is unchanged."""
    rng = np.random.default_rng(8)
    for _ in range(10):
        a, b = Q.normalize(rng.normal(size=4)), Q.normalize(rng.normal(size=4))
        for s in (0.2, 0.7):
            assert np.abs(Q.slerp(1.5 * a, 1.5 * b, s) - Q.slerp(a, b, s)).max() < 1e-12


# ----------------------------------------------------------------------------- QP: violation, certified, drift rows
def test_violation_is_the_worst_excess_of_rows_and_bounds_or_zero():
    """_violation(x) is the largest of the row excesses W x - w, x - ub and lb - x, or 0 when x is
    strictly inside; each kind on its own."""
    qp = _certify_qp()
    qp.W[0, 1] = 1.0
    qp.w = np.array([0.25, 1.0])
    x = np.zeros(6)
    assert qp._violation(x) == 0.0                       # strictly feasible: 0, not a negative margin
    x[1] = 0.75                                          # row 0: 0.75 - 0.25
    assert qp._violation(x) == 0.5
    x[1] = 0.0
    x[3] = 1.125                                         # ub = 1
    assert qp._violation(x) == 0.125
    x[3] = -1.375                                        # lb = -1
    assert qp._violation(x) == 0.375


def test_a_step_that_needs_no_certification_reports_scale_one():
    """A normal solved step reports scaled = 1 (the certification did not scale it) and a
    violation within the tolerance."""
    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    res = qp.step(sc.q0, [x + [0.0, 0.0, 0.003] for x in t], r)
    assert res.ok and res.status == "solved"
    assert res.scaled == 1.0 and res.max_violation <= qp.config.tolerance


def _point_rows_qp(drift):
    from sim_backends.scenes import yaw_base

    k = RobotKinematics("arm", "infant_arm", yaw_base([-0.4, 0.0, 0.0], 0.0))
    q0 = np.array([0.358, 1.009, 1.951, -1.984, 1.627, -0.033, -0.449])
    k.update(q0)
    near, far = k.t + [0.01, 0.0, 0.0], k.t + [0.0, 0.03, 0.0]
    cons = [C.PointPoint("keep_within", C.RobotPoint(0), C.WorldPoint(near), zone=C.SAFE, d_safe=0.05, eta_d=2.0),
            C.PointPoint("keep_away", C.RobotPoint(0), C.WorldPoint(far), zone=C.RESTRICTED, d_safe=0.01, eta_d=2.0)]
    cfg = QPConfig(alpha=0.99, eta=20.0, lambdas=[[0.01] * 7], drift_compensation=drift)
    return TeleopQP([k], cons, cfg), q0, k.t.copy(), k.r.copy(), (near, far)


def test_drift_compensation_of_squared_distance_rows_is_the_shortfall_over_scale_and_dt():
    """For squared-distance rows (row scale sigma = 2 max(d, d_safe) != 1, unlike planes) the
    tightening after a step is max(shortfall, 0) / (sigma dt), the shortfall being the slack's
    first-order prediction along the step (a central difference of the slack, computed here from
    the tip position) minus its value after the step; a step exactly at the jump threshold is
    still a step (compensated)."""
    def slack(k, q, pts):
        kk = k.clone()
        kk.update(q)
        D = [float((kk.t - p) @ (kk.t - p)) for p in pts]
        return np.array([0.05 ** 2 - D[0], D[1] - 0.01 ** 2]), np.sqrt(D)

    for at_threshold in (False, True):
        qp, q0, t, r, pts = _point_rows_qp(True)
        ref, *_ = _point_rows_qp(False)
        k = qp.kins[0]
        dq = 0.5 * k.v_max * qp.config.dt * np.array([1.0, -0.7, 0.4, 0.9, -1.0, 0.3, 0.6])
        if at_threshold:
            step = (q0 + dq) - q0             # the joint step as the QP forms it, to the last bit
            qp._dq_jump2 = float(step @ step)
        for q in (q0, q0 + dq):
            qp.step([q], [t], [r])
            ref.step([q], [t], [r])
        g0, _ = slack(k, q0, pts)
        eps = 1e-3
        gp, _ = slack(k, q0 + eps * dq, pts)
        gm, _ = slack(k, q0 - eps * dq, pts)
        g1, d1 = slack(k, q0 + dq, pts)
        short = g0 + (gp - gm) / (2 * eps) - g1
        sigma = 2.0 * np.maximum(d1, [0.05, 0.01])
        cap = 10.0 * float(dq @ dq)
        expected = np.clip(short, 0.0, cap) / (sigma * qp.config.dt)
        assert short.max() > 1e-9 and np.all(short < cap)
        assert np.allclose(ref.w - qp.w, expected, rtol=1e-5, atol=1e-9), (ref.w - qp.w, expected)


def test_reported_solve_time_is_osqp_time_in_microseconds():
    """solve_time_us is OSQP's own solve time in microseconds: the time OSQP reports for the
    step's solve (its info, read after the step) times 1e6 exactly, more than 1 us (no solve of
    this problem is faster) and no more than the whole step, which is no more than the wall time
    measured around the call."""
    import time

    sc = infant_scene()
    qp = sc.make_qp()
    t, r = sc.home_targets()
    for k in range(3):
        t0 = time.perf_counter()
        res = qp.step(sc.q0, [x + [0.0, 0.0, 0.002 * k] for x in t], r)
        wall_us = (time.perf_counter() - t0) * 1e6
        assert res.ok and res.solver == "osqp"
        assert 1.0 < res.solve_time_us <= res.step_time_us <= wall_us
        assert res.solve_time_us == qp._ext.info.solve_time * 1e6



def test_a_fallback_after_a_timed_osqp_solve_reports_both_solve_times(monkeypatch):
    """A step that ran OSQP (123 us, stopped at max_iter) and then DAQP's fallback reports the
    two solves' times together: OSQP's 123 us plus DAQP's one tick of the fake clock."""
    x = np.full(14, 1e-4)
    qp, sc = _stalling_qp(monkeypatch, lambda *a, **k: (x.copy(), 0.0, 1, {}))
    monkeypatch.setattr(qp, "_solve", lambda: (np.zeros(qp.n), 7, 150, 123.0))
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert res.ok and res.solver == "daqp" and res.solve_time_us == 123.0 + 5e5


def test_an_inaccurate_solution_that_is_feasible_is_used_and_labelled_so():
    """OSQP's 'solved inaccurate' x goes to DAQP's fallback first (its exact solution, status
    solved); without the fallback it is used once certified feasible, as status
    solved_inaccurate (not solved): the label tells a user the optimum was not reached."""
    sc = infant_scene()
    t, r = sc.home_targets()
    for fallback, want in ((True, (True, "solved", "daqp")), (False, (True, "solved_inaccurate", "osqp"))):
        qp = TeleopQP(sc.kins, sc.constraints, replace(sc.config, fallback=fallback))
        x = np.full(qp.n, 1e-5)
        qp._solve = lambda x=x: (x.copy(), qp_module._S.OSQP_SOLVED_INACCURATE, 150, 1.0)
        res = qp.step(sc.q0, t, r)
        assert (res.ok, res.status, res.solver) == want
        assert res.max_violation <= qp.config.tolerance
        if not fallback:
            assert np.array_equal(res.qdot, x)


def test_a_solution_still_violating_after_certification_is_refused_with_a_zero_command():
    """A tip 10 mm beyond a plane (its row's w < 0: zero motion violates it too, so scaling x
    back cannot help) and a 'solved' x that moves it further: status violation, ok False, the
    command zero (not the violating x, nor its scaled copy), the violation reported."""
    sc = infant_scene()
    t, r = sc.home_targets()
    z = sc.make_qp().kins[0].t[2]
    cons = list(sc.constraints) + [C.PointPlane("behind", C.RobotPoint(0), [[0, 0, 1.0]], [z + 0.01])]
    qp = TeleopQP(sc.kins, cons, sc.config)
    x = np.full(qp.n, 0.05)
    qp._solve = lambda: (x.copy(), 1, 10, 1.0)         # 1 = solved
    res = qp.step(sc.q0, t, r)
    assert qp.w[-1] < 0.0
    assert (res.ok, res.status) == (False, "violation")
    assert np.array_equal(res.qdot, np.zeros(qp.n)) and res.max_violation > qp.config.tolerance


def test_a_fallback_that_fails_in_the_daqp_streak_ends_the_streak(monkeypatch):
    """In the DAQP streak that follows a fallback (OSQP not run), a DAQP failure is a failed step
    with status fallback_failed (OSQP was not run, so no OSQP status applies), zero command, and
    the streak ends: the next step runs OSQP again."""
    x = np.full(14, 1e-4)
    answers = [(x.copy(), 0.0, 1, {}), (x.copy(), 0.0, -1, {})]
    qp, sc = _stalling_qp(monkeypatch, lambda *a, **k: answers.pop(0) if answers else (x.copy(), 0.0, 1, {}))
    osqp_runs = []
    monkeypatch.setattr(qp, "_solve", lambda: osqp_runs.append(1) or (np.zeros(qp.n), 7, 150, 0.0))
    t, r = sc.home_targets()
    assert qp.step(sc.q0, t, r).solver == "daqp" and len(osqp_runs) == 1   # the fallback: a streak
    res = qp.step(sc.q0, t, r)
    assert (res.ok, res.status) == (False, "fallback_failed") and not res.qdot.any()
    assert len(osqp_runs) == 1                                               # OSQP was not run
    qp.step(sc.q0, t, r)
    assert len(osqp_runs) == 2                                               # the streak ended


def test_the_period_given_to_the_controller_overrides_the_configs():
    """TeleopQP(..., dt=...) (the loop passes its own period): the controller's dt is that one,
    in its rows too (the VFI's 1 - eta_d dt), and the caller's config is left as it was."""
    sc = infant_scene()
    assert sc.config.dt != 0.004
    qp = TeleopQP(sc.kins, sc.constraints, sc.config, dt=0.004)
    assert qp.config.dt == 0.004 and sc.config.dt != 0.004
    eta_d = np.array([c.eta_d for c in qp.constraints for _ in range(c.rows)])
    assert np.allclose(qp._one_minus_eta_dt, 1.0 - 0.004 * eta_d, rtol=0.0, atol=1e-15)


def test_without_lambdas_the_damping_is_zero_and_a_wrong_length_is_refused():
    """QPConfig.lambdas None: no joint damping (the same P as explicit zeros); lambdas with the
    right number of robots but a wrong number of joints for one is refused, naming the rule."""
    sc = infant_scene()
    t, r = sc.home_targets()
    zeros = [[0.0] * k.n for k in sc.kins]
    Ps = []
    for lam in (None, zeros):
        qp = TeleopQP(sc.kins, sc.constraints, replace(sc.config, lambdas=lam))
        qp.step(sc.q0, [x + [0.002, 0.0, 0.0] for x in t], r)
        Ps.append(qp.dense_problem()[0])
    assert np.array_equal(Ps[0], Ps[1])
    bad = [list(sc.config.lambdas[0]), list(sc.config.lambdas[1])[:-1]]
    with pytest.raises(ValueError, match="one value per joint of each robot"):
        TeleopQP(sc.kins, sc.constraints, replace(sc.config, lambdas=bad))
