"""The solver behind the control step (issue 14): ``controller.solver = "daqp"`` (DAQP's
warm-started model every step) against an exact reference, its failure statuses, the data it is
given, and OSQP's public-API path against the extension path it stands in for."""
from dataclasses import replace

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
