"""controllers/kernels.py: the compiled kernels themselves (their results are checked against the
plain reference assembly in test_qp_spec.py): NaN propagation as numpy's, one signature compiled
at import and nothing compiled later, and the plain-Python form (``make mutate`` runs it) equal to
the compiled one."""
from __future__ import annotations

import itertools
import math
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import numba

from controllers import constraints, geometry, kernels
from controllers import constraints as C
from controllers.kinematics import RobotKinematics
from controllers.qp import QPConfig, TeleopQP
from sim_backends.scenes import dvrk_scene, infant_scene, yaw_base

JIT = kernels.COMPILED
VALUES = [-math.inf, -2.5, -0.0, 0.0, 1e-300, 3.0, math.inf, math.nan]


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b)) or a == b


def test_min_and_max_are_numpys_minimum_and_maximum_nan_included():
    """A NaN on either side is NaN (a clamp never hides one: the step's finiteness check would
    then pass a bound derived from a NaN)."""
    for a, b in itertools.product(VALUES, VALUES):
        assert _same(kernels._min(a, b), float(np.minimum(a, b))), ("min", a, b)
        assert _same(kernels._max(a, b), float(np.maximum(a, b))), ("max", a, b)


def test_violation_is_the_worst_excess_and_nan_when_any_datum_is():
    rng = np.random.default_rng(3)
    for trial in range(200):
        m, n = int(rng.integers(0, 6)), int(rng.integers(1, 8))
        W, x = rng.normal(size=(m, n)), rng.normal(size=n)
        w, lb, ub = rng.normal(size=m), -rng.random(n), rng.random(n)
        ref = max(float(np.max(np.concatenate([W @ x - w, x - ub, lb - x]))), 0.0)
        assert kernels.violation(W, w, x, lb, ub) == pytest.approx(ref, abs=1e-14)
        if trial % 3 == 0:
            arrays = [a for a in (W.reshape(-1), w, x, lb, ub) if a.size]
            a = arrays[trial % len(arrays)]
            a[int(rng.integers(a.size))] = math.nan
            assert math.isnan(kernels.violation(W, w, x, lb, ub))


@pytest.mark.skipif(not JIT, reason="numba's JIT is off here")
def test_one_signature_each_compiled_at_import_and_no_other_type_accepted():
    """Explicit signatures: compiled once (at import or from the cache), never again in a step;
    an array of another layout is a TypeError (at TeleopQP's set-up, which calls both)."""
    for scene in (infant_scene, dvrk_scene):
        sc = scene()
        qp = sc.make_qp()
        t0, r0 = sc.home_targets()
        for _ in range(5):
            assert qp.step(sc.q0, t0, r0).ok
    compiled = [getattr(mod, name) for mod in (kernels, geometry, constraints) for name in dir(mod)
                if isinstance(getattr(mod, name), numba.core.registry.CPUDispatcher)]
    assert {f.py_func.__name__ for f in compiled} >= {"_finish_step", "_violation", "_min", "_max", "_branches",
                                                      "_line_line_rows", "_plane_rows", "_point_line_row"}
    assert all(len(f.signatures) == 1 for f in compiled), {f.py_func.__name__: f.signatures for f in compiled}
    W = np.zeros((3, 4))
    with pytest.raises(TypeError):
        kernels.violation(W[:, ::2], np.zeros(3), np.zeros(2), np.zeros(2), np.zeros(2))


@pytest.mark.skipif(not JIT, reason="numba's JIT is off here")
def test_the_plain_python_kernel_gives_the_compiled_kernels_numbers():
    """What ``make mutate`` runs (the functions without numba) is the same arithmetic: along a
    teleoperation path with the drift compensation running, every array the kernel writes and its
    sum agree to the last bits (1e-15 relative)."""
    sc = infant_scene()
    qp = sc.make_qp()
    t0, r0 = sc.home_targets()
    qs = [q.copy() for q in sc.q0]
    for k in range(60):
        td = [t + np.array([0.0, 0.0, -0.03]) * min(1.0, k / 30.0) for t in t0]
        for kin, q in zip(qp.kins, qs):
            kin.update(q)
        qp._assemble_objective(td, r0)
        for c, wc, dc in qp._rowviews:
            c.gradients(qp.kins, wc, dc)
        for i in qp._shaft_copies:
            qp._Jb_shaft[i][:] = qp.kins[i].J6_shaft
        np.concatenate(qs, out=qp._qall)
        arrays = [a for a in qp._kargs if isinstance(a, np.ndarray)]   # (some are views of others)
        before = [a.copy() for a in arrays]
        total_py = kernels._finish_step(*qp._kargs)
        plain = [a.copy() for a in arrays]
        for a, b in zip(arrays, before):   # the same state again, then the compiled kernel
            np.copyto(a, b)
        total = kernels.finish_step(*qp._kargs)
        assert total_py == pytest.approx(total, rel=1e-15, abs=1e-300)
        for a, b in zip(plain, arrays):
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-300)
        res = qp._solve_with_fallback()
        x = res[0]
        assert kernels._violation(qp.W, qp.w, x, qp.lb, qp.ub) == pytest.approx(qp._violation(x), rel=1e-15, abs=1e-18)
        qs = [q + qp.config.dt * x[s] for q, s in zip(qs, qp.cols)]


# ----------------------------------------------------------------------------- review hR4 (2026-12-18)
REPO = pathlib.Path(__file__).resolve().parent.parent


def _python(code: str, cwd, **env) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, env={**clean, **env},
                          capture_output=True, text=True, timeout=300)


class _NoJoints:
    """A robot with no joints (a fixed holder), duck-typed RobotKinematics."""

    def __init__(self, tip):
        self.name, self.n = "fixed", 0
        self.q_min = self.q_max = self.v_max = np.zeros(0)
        self.J6 = self.J6_shaft = np.zeros((6, 0))
        self.tip_xyz, self.quat = tuple(float(v) for v in tip), (1.0, 0.0, 0.0, 0.0)
        self.shaft_xyz, self.shaft_dir, self.shaft_length, self.shared_frame = self.tip_xyz, (0.0, 0.0, 1.0), 0.1, True
        self.t, self.r = np.array(self.tip_xyz), np.array(self.quat)

    def update(self, q):
        pass


def test_a_nan_target_of_a_robot_without_joints_is_refused():
    """Its targets reach no column of f (the old f = v S over all robots carried a NaN from any
    of them): the kernel's sum includes v, so the step is non_finite_input, qdot 0."""
    arm = RobotKinematics("arm", "infant_arm", yaw_base([0.4, 0.0, 0.0], np.pi))
    q = np.array([0.358, 1.009, 1.951, -1.984, 1.627, -0.033, -0.449])
    arm.update(q)
    kins = [arm, _NoJoints(arm.t + [0.0, 0.05, 0.0])]
    qp = TeleopQP(kins, [C.PointPoint("tips", C.RobotPoint(0), C.RobotPoint(1), d_safe=0.01), C.JointLimits("jl", 0)],
                  QPConfig(weights=[0.5, 0.5], lambdas=[[0.01] * 7, []], eta=10.0))
    qs = [q, np.zeros(0)]
    t0, r0 = [k.t.copy() for k in kins], [np.array(k.r) for k in kins]
    assert qp.step(qs, t0, r0).ok
    for bad in (math.nan, math.inf):
        td = [t0[0], t0[1] + [bad, 0.0, 0.0]]
        res = qp.step(qs, td, r0)
        assert not res.ok and res.status == "non_finite_input" and not res.qdot.any(), res.status
    rd = [r0[0], np.array([math.nan, 0.0, 0.0, 1.0])]
    assert qp.step(qs, t0, rd).status == "non_finite_input"


def test_d_safe_rate_is_one_number_or_a_clear_error():
    """A one-element array is that number (the step never raises); anything else is an error at
    assignment, naming the constraint."""
    plane = C.PointPlane("ceiling", C.RobotPoint(0), [[0.0, 0.0, 1.0]], [0.1])
    plane.d_safe_rate = np.array([0.001])
    assert plane.d_safe_rate == 0.001 and isinstance(plane.d_safe_rate, float)
    with pytest.raises(ValueError, match="ceiling: d_safe_rate must be one number"):
        plane.d_safe_rate = [0.001, 0.002]
    sc = infant_scene()
    qp = sc.make_qp()
    t0, r0 = sc.home_targets()
    for c in qp.constraints:
        c.d_safe_rate = np.array([1e-4])
    assert qp.step(sc.q0, t0, r0).ok


@pytest.mark.skipif(not JIT, reason="numba's JIT is off here")
def test_a_truncated_cache_file_recompiles_with_a_warning(tmp_path):
    """A cache entry cut short (a power cut, a full disk) must not stop the import (the service
    would not start until someone deleted the cache): compiled without it, with a warning."""
    cache = tmp_path / "numba"
    code = "import controllers.kernels, controllers.constraints; print('ok')"
    first = _python(code, REPO, NUMBA_CACHE_DIR=str(cache))
    assert first.returncode == 0, first.stderr
    files = list(cache.rglob("*.nbc"))
    assert files
    for f in files:
        f.write_bytes(b"")
    again = _python(code, REPO, NUMBA_CACHE_DIR=str(cache))
    assert again.returncode == 0 and again.stdout.strip() == "ok", again.stderr[-800:]
    assert "cache for controllers." in again.stderr and "compiled without it" in again.stderr, again.stderr[-800:]


@pytest.mark.skipif(not JIT, reason="numba's JIT is off here")
def test_a_change_to_geometry_reaches_the_shaft_shaft_rows(tmp_path):
    """numba's cache checks only a compiled function's own file: a change to geometry.py alone
    must still reach the LineLine rows (they take geometry's branches as data, not by a compiled
    call into geometry)."""
    src = tmp_path / "src"
    shutil.copytree(REPO / "controllers", src / "controllers", ignore=shutil.ignore_patterns("__pycache__"))
    probe = """
        import numpy as np
        from controllers import constraints as C
        c = C.shaft_shaft("ss", 0, 1, d_safe=0.01)
        c.a, c.b = (C.WorldLine([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], -1.0, 1.0),
                    C.WorldLine([0.0, 0.1, 0.0], [0.0, 0.0, 1.0], -1.0, 1.0))
        c.robots, c.frames = (), ()
        c.bind([])
        w, dist = np.zeros(5), np.zeros(5)
        c.gradients([], w, dist)
        print(dist[0])
    """
    env = dict(NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    before = _python(probe, src, **env)
    assert before.returncode == 0, before.stderr
    geo = src / "controllers" / "geometry.py"
    text = geo.read_text()
    old = "    return dx * dx + dy * dy + dz * dz\n"
    assert text.count(old) == 1
    geo.write_text(text.replace(old, "    return 4.0 * (dx * dx + dy * dy + dz * dz)\n"))   # distances doubled
    after = _python(probe, src, **env)
    assert after.returncode == 0, after.stderr
    assert float(after.stdout) == pytest.approx(2.0 * float(before.stdout), rel=1e-12), (before.stdout, after.stdout)


def test_a_numba_that_does_not_import_is_an_error_naming_it(tmp_path):
    """Not plain-Python kernels without a word (a step of about 1 ms, an overrun storm at the
    first enable): the import fails and says why and what to do."""
    shadow = tmp_path / "shadow" / "numba"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('Numba needs NumPy 2.3 or less; got NumPy 2.4.')\n")
    r = _python("import controllers.kernels", REPO, PYTHONPATH=str(tmp_path / "shadow"))
    assert r.returncode != 0
    assert "controllers.kernels: numba does not import (ImportError: Numba needs NumPy 2.3 or less" in r.stderr
    assert "NUMBA_DISABLE_JIT=1" in r.stderr
    r = _python("import controllers.kernels as k; print(k.COMPILED)", REPO, PYTHONPATH=str(tmp_path / "shadow"),
                NUMBA_DISABLE_JIT="1")
    assert r.returncode == 0 and r.stdout.strip() == "False" and "plain Python" in r.stderr, r.stderr


def test_segments_that_touch_report_distance_zero_and_a_violated_row():
    """Crossing segments (squared distance exactly 0): the distance reported is 0, not a
    placeholder (the start-in-fixture check and the summaries read it), and every live row's
    slack is -d_safe^2."""
    c = C.LineLine("cross", C.WorldLine([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), C.WorldLine([0.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
                   d_safe=0.01)
    c.bind([])
    w, dist = np.zeros(5), np.full(5, np.nan)
    c.gradients([], w, dist)
    assert dist.tolist() == [0.0] * 5
    assert c.slack[0] == -1e-4
