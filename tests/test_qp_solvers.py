"""The solver behind the control step (issue 14): ``controller.solver = "daqp"`` (DAQP's
warm-started model every step) against an exact reference, its failure statuses, the data it is
given, and OSQP's public-API path against the extension path it stands in for."""
import types
from dataclasses import replace

import daqp
import numpy as np
import pytest

from bridge import assemble, workcell
from bridge.bench import _teleop_targets
from controllers import constraints as C
from controllers import qp as qp_module
from controllers.qp import QPConfig, TeleopQP
from sim_backends.scenes import infant_scene, shipped_scene
from test_qp import quadprog_solve
from test_qp_spec import assert_close, reference_problem

SCENES = {"infant": infant_scene, "three-psm": lambda: shipped_scene("three-psm")}


def _drive(qp, scene, steps, check=None):
    t0, r0 = scene.home_targets()
    qs = [q.copy() for q in scene.q0]
    out = []
    for k in range(steps):
        td, rd = _teleop_targets(scene, k, qp.config.dt, t0, r0)
        res = qp.step(qs, td, rd)
        if check is not None:
            check(k, qs, td, rd, res)
        out.append(res)
        qs = [q + qp.config.dt * res.qdot[s] for q, s in zip(qs, qp.cols)]
    return out


@pytest.mark.parametrize("name", list(SCENES))
def test_daqp_solver_gives_the_exact_optimum_and_is_certified(name):
    """solver = "daqp": every step along the bench's contact-rich path is solved by DAQP (status
    solved, solver daqp), certified (violation <= tolerance) and equals quadprog's optimum of the
    same tightened problem to 1e-8 rad/s, on the infant arm's forceps roll too (Lambda = 0 there:
    P's smallest eigenvalue is about 2.5e-5, where OSQP at eps 1e-5 lands far from the optimum)."""
    scene = SCENES[name]()
    scene.config = replace(scene.config, solver="daqp")
    qp = scene.make_qp()
    worst = [0.0]
    active = [0]

    def check(k, qs, td, rd, res):
        assert res.ok and res.status == "solved" and res.solver == "daqp", res.status
        assert res.max_violation <= qp.config.tolerance
        if k % 25 == 0:
            P, f, W, _, _, _ = qp.dense_problem()
            m = qp.m
            x_ref = quadprog_solve(P, f, W, qp.u[:m], qp.l[m:], qp.u[m:])
            worst[0] = max(worst[0], float(np.abs(res.qdot - x_ref).max()))
            active[0] += int(qp.active(res.qdot).sum())
    _drive(qp, scene, 400, check)
    assert worst[0] <= 1e-8, worst[0]
    assert active[0] > 10   # the comparison covered binding rows


def test_daqp_solver_sees_the_reference_problem(monkeypatch):
    """The dense problem handed to DAQP's model (H, f, A, simple bounds first, then the rows) is
    the reference assembly of test_qp_spec, on every step, with the model set up once and then
    updated (warm start)."""
    calls = []
    real = qp_module.daqp.Model

    class Recording:
        def __init__(self):
            self._m = real()

        def setup(self, H, f, A, bu, bl):
            calls.append(("setup", H.copy(), f.copy(), A.copy(), bu.copy(), bl.copy()))
            return self._m.setup(H, f, A, bu, bl)

        def update(self, H, f, A, bupper, blower):
            calls.append(("update", H.copy(), f.copy(), A.copy(), bupper.copy(), blower.copy()))
            return self._m.update(H=H, f=f, A=A, bupper=bupper, blower=blower)

        def __getattr__(self, name):
            return getattr(self._m, name)

        def __setattr__(self, name, value):
            if name == "_m":
                object.__setattr__(self, name, value)
            else:
                setattr(self._m, name, value)

    monkeypatch.setattr(qp_module.daqp, "Model", Recording)
    scene = infant_scene()
    scene.config = replace(scene.config, solver="daqp")
    qp = scene.make_qp()
    prev = [None]

    def check(k, qs, td, rd, res):
        (P, q, A, l, u), _, state = reference_problem(qp, qs, td, rd, prev[0])
        prev[0] = state
        kind, H, f, W, bu, bl = calls[-1]
        assert kind == ("setup" if k == 0 else "update")
        m, n = qp.m, qp.n
        assert_close("H", H, P)
        assert_close("f", f, q)
        assert_close("A", W, A[:m])
        assert_close("bupper", bu, np.concatenate([u[m:], u[:m]]))
        assert_close("blower", bl[:n], l[m:])
        assert np.all(bl[n:] <= -1e30)
    _drive(qp, scene, 60, check)
    assert len(calls) == 60


def test_daqp_solver_failure_holds_with_the_status():
    """An infeasible problem under solver = "daqp" is a failed step: ok False, status infeasible,
    solver daqp, qdot = 0; the next feasible problem is solved again."""
    sc = infant_scene()
    cons = [C.PointPlane("impossible", C.RobotPoint(0), [[0, 0, 1.0], [0, 0, -1.0]], [0.05, 0.05], eta_d=50.0)]
    qp = TeleopQP(sc.kins, cons, replace(sc.config, solver="daqp"))
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert not res.ok and res.status == "infeasible" and res.solver == "daqp"
    assert np.all(res.qdot == 0.0)
    cons[0].c = np.array([-1.0, -1.0])   # now both planes are far away
    res = qp.step(sc.q0, t, r)
    assert res.ok and res.solver == "daqp"


def test_solver_setting_in_the_workcell():
    """controller.solver reaches the QP; an unknown solver is refused by the file check and by
    QPConfig itself."""
    wc = workcell.load(workcell.shipped("infant-peg-transfer"), {"controller.solver": "daqp"})
    assert assemble.build_scene(wc).config.solver == "daqp"
    assert assemble.build_scene(workcell.load(workcell.shipped("infant-peg-transfer"))).config.solver == "osqp"
    with pytest.raises(Exception, match="solver"):
        workcell.load(workcell.shipped("infant-peg-transfer"), {"controller.solver": "cplex"})
    with pytest.raises(ValueError, match="solver must be one of osqp, daqp"):
        QPConfig(solver="cplex").validate(2)


@pytest.mark.parametrize("name", list(SCENES))
def test_the_public_osqp_api_path_gives_the_extension_paths_solutions(name):
    """When OSQP's extension object is not reachable, _solve goes through the public
    OSQP.update/solve. Forced onto that path, a QP gives the same qdot, status and solver, bit for
    bit, as one on the extension path, step for step along the bench's contact-rich path (the
    infant case interleaves DAQP fallbacks). A previous session saw that path 0.92 rad/s off;
    not reproduced with osqp 1.1 (the distance it saw is OSQP's own on the forceps roll, see
    bench controller's qdot_vs_exact)."""
    a_scene, b_scene = SCENES[name](), SCENES[name]()
    a, b = a_scene.make_qp(), b_scene.make_qp()
    assert a._ext is not None
    b._ext = None
    ra, rb = _drive(a, a_scene, 500), _drive(b, b_scene, 500)
    assert [(x.status, x.solver) for x in ra] == [(x.status, x.solver) for x in rb]
    assert all(np.array_equal(x.qdot, y.qdot) for x, y in zip(ra, rb))
    assert any(x.solver == "osqp" for x in ra)


def test_osqp_hands_out_a_fresh_solution_array_per_access():
    """_solve returns OSQP's ``solution.x`` without copying it: that is safe only while the
    extension gives a new array at every access (osqp 1.x does), never a view of its workspace
    that the next solve would overwrite. A step's qdot must survive the next step unchanged."""
    sc = infant_scene()
    qp = sc.make_qp()
    t0, r0 = sc.home_targets()
    first = qp.step(sc.q0, t0, r0)
    assert first.solver == "osqp"
    kept = first.qdot.copy()
    a, b = qp._ext.solution.x, qp._ext.solution.x
    assert a is not b and not np.shares_memory(a, b) and a.flags.owndata
    qp.step(sc.q0, [t + 0.01 for t in t0], r0)
    assert np.array_equal(first.qdot, kept)


def _daqp_qp(monkeypatch, constraints=None):
    """The infant scene under solver = "daqp" (its own constraints, or ``constraints``) on a clock
    that advances exactly 0.5 s per read (test_mutants._Clock)."""
    from test_mutants import _Clock

    sc = infant_scene()
    cfg = replace(sc.config, solver="daqp")
    qp = TeleopQP(sc.kins, sc.constraints if constraints is None else constraints, cfg)
    monkeypatch.setattr(qp_module, "time", types.SimpleNamespace(perf_counter=_Clock().perf_counter))
    return qp, sc


def _fresh_daqp(qp):
    """The last step's tightened problem solved by a DAQP model set up here: (x, iterations)."""
    P, f, W, _, _, _ = qp.dense_problem()
    m, n = qp.m, qp.n
    bu = np.concatenate([qp.u[m:], qp.u[:m]])
    bl = np.concatenate([qp.l[m:], np.full(m, -1e30)])
    model = daqp.Model()
    assert model.setup(P, f, W, bu, bl)[0] == 1
    x, _, flag, info = model.solve()
    assert flag == 1
    return np.asarray(x), info["iterations"]


def test_daqp_solver_reports_daqps_iterations_and_the_solve_time(monkeypatch):
    """solver = "daqp": a step's iterations are DAQP's own (those of a model set up here on the same
    problem, several with the targets 30 mm into the board) and its solve time is the time around
    DAQP's calls, in microseconds (one 0.5 s tick of the fake clock: 5e5)."""
    qp, sc = _daqp_qp(monkeypatch)
    t, r = sc.home_targets()
    res = qp.step(sc.q0, [x + [0.0, 0.0, -0.03] for x in t], r)
    assert res.ok and res.solver == "daqp" and qp.active(res.qdot).any()
    x_ref, iters = _fresh_daqp(qp)
    assert iters > 1 and res.iterations == iters
    assert np.allclose(res.qdot, x_ref, rtol=0.0, atol=1e-12)
    assert res.solve_time_us == 5e5


def test_a_daqp_setup_that_fails_holds_with_its_status(monkeypatch):
    """A plane 1e31 m away that the tip must stay beyond (finite data, so it reaches the solver):
    DAQP's setup already finds the row bound below the row's lower bound and returns infeasible.
    The step holds with status infeasible, solver daqp, 0 iterations and the time DAQP took; no
    model is kept, so the next step (the plane moved out of the way) is set up and solved."""
    hopeless = C.PointPlane("hopeless", C.RobotPoint(0), [[0.0, 0.0, 1.0]], [1e31])
    qp, sc = _daqp_qp(monkeypatch, [hopeless])
    t, r = sc.home_targets()
    res = qp.step(sc.q0, t, r)
    assert (res.ok, res.status, res.solver, res.iterations) == (False, "infeasible", "daqp", 0)
    assert res.solve_time_us == 5e5 and not res.qdot.any()
    hopeless.c = np.array([-1.0])
    res = qp.step(sc.q0, t, r)
    assert res.ok and res.status == "solved" and res.solver == "daqp"
    assert np.allclose(res.qdot, _fresh_daqp(qp)[0], rtol=0.0, atol=1e-12)


def test_a_daqp_error_fails_one_step_and_the_next_step_starts_a_new_model(monkeypatch):
    """DAQP raising (here its model's update) is one failed step: solver_error, 0 iterations, the
    time until the error, zero command; the broken model is dropped, so the next step sets up a
    new one and is solved (the optimum of a model set up here)."""
    qp, sc = _daqp_qp(monkeypatch)
    t, r = sc.home_targets()
    assert qp.step(sc.q0, t, r).ok

    def broken(**kw):
        raise RuntimeError("daqp")

    qp._daqp_model = types.SimpleNamespace(update=broken)
    res = qp.step(sc.q0, t, r)
    assert (res.ok, res.status, res.solver, res.iterations) == (False, "solver_error", "daqp", 0)
    assert res.solve_time_us == 5e5 and not res.qdot.any()
    td = [x + [0.0, 0.0, -0.03] for x in t]
    res = qp.step(sc.q0, td, r)
    assert res.ok and res.status == "solved" and res.solver == "daqp"
    assert np.allclose(res.qdot, _fresh_daqp(qp)[0], rtol=0.0, atol=1e-12)


def test_a_non_finite_daqp_solution_fails_one_step_and_the_next_step_starts_a_new_model(monkeypatch):
    """DAQP's model reporting success with a NaN in x is refused (non_finite_output, zero command)
    and its model is dropped: the next step sets up a new one and is solved (a kept model, or
    anything but None in its place, would fail that step too)."""
    qp, sc = _daqp_qp(monkeypatch)
    t, r = sc.home_targets()
    assert qp.step(sc.q0, t, r).ok
    model = qp._daqp_model

    def nan_solve():
        x, fval, flag, info = model.solve()
        x = np.array(x)
        x[0] = np.nan
        return x, fval, 1, info

    qp._daqp_model = types.SimpleNamespace(update=model.update, solve=nan_solve)
    res = qp.step(sc.q0, t, r)
    assert (res.ok, res.status, res.solver) == (False, "non_finite_output", "daqp")
    assert not res.qdot.any() and qp._daqp_model is None
    td = [x + [0.0, 0.0, -0.03] for x in t]
    res = qp.step(sc.q0, td, r)
    assert res.ok and res.status == "solved" and res.solver == "daqp"
    assert np.allclose(res.qdot, _fresh_daqp(qp)[0], rtol=0.0, atol=1e-12)


def test_the_public_osqp_api_path_reports_osqps_solve_time_and_warns_nothing():
    """On the public-API path a step's solve time is the time OSQP reports for that solve (its
    info, read after the step) in microseconds, exactly; and the step emits no warning (OSQP's
    ``solve`` warns on every call unless ``raise_error`` is given: a warning per control cycle)."""
    import warnings

    sc = infant_scene()
    qp = sc.make_qp()
    qp._ext = None
    t, r = sc.home_targets()
    for k in range(3):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            res = qp.step(sc.q0, [x + [0.0, 0.0, 0.002 * k] for x in t], r)
        assert res.ok and res.solver == "osqp" and res.iterations > 0
        assert res.solve_time_us == qp.solver._solver.info.solve_time * 1e6 > 1.0
