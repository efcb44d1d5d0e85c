"""controllers/kernels.py: the compiled kernels themselves (their results are checked against the
plain reference assembly in test_qp_spec.py): NaN propagation as numpy's, one signature compiled
at import and nothing compiled later, and the plain-Python form (``make mutate`` runs it) equal to
the compiled one."""
from __future__ import annotations

import itertools
import math
import os

import numpy as np
import pytest

import numba

from controllers import constraints, geometry, kernels
from sim_backends.scenes import dvrk_scene, infant_scene

JIT = kernels.numba is not None and os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")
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
