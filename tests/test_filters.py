"""VelocityKalman: equivalence with filterpy, noise reduction vs finite differences, lag, NaN."""
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from controllers.filters import VelocityKalman, build_filterpy_model, finite_difference

DT = 1e-3


def _run(f: VelocityKalman, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Filtered and finite-difference velocity for every sample (row 0 is the reset sample)."""
    f.reset(z[0])
    est = np.zeros_like(z)
    fd = np.zeros_like(z)
    for k in range(1, len(z)):
        est[k] = f.update(z[k])
        fd[k] = finite_difference(z[k - 1], z[k], DT)
    return est, fd


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a ** 2)))


def test_gain_is_the_riccati_solution():
    f = VelocityKalman(3, DT)
    kf = build_filterpy_model(DT, f.accel_noise, f.meas_noise)
    P = solve_discrete_are(kf.F.T, kf.H.T, kf.Q, kf.R)
    K = (P @ kf.H.T / (kf.H @ P @ kf.H.T + kf.R))[:, 0]
    np.testing.assert_allclose(f.gain, K, rtol=1e-9)
    np.testing.assert_allclose(f.covariance, (np.eye(2) - np.outer(K, kf.H)) @ P, rtol=1e-7)
    assert f.gain.shape == (2,)


def test_equals_filterpy_after_convergence():
    rng = np.random.default_rng(1)
    n_axes, n_conv, n_cmp = 3, 3000, 2000
    t = np.arange(n_conv + n_cmp) * DT
    z = 0.02 * np.sin(2 * np.pi * np.array([1.0, 2.0, 0.7]) * t[:, None]) + rng.normal(0, 3e-5, (len(t), n_axes))
    f = VelocityKalman(n_axes, DT)
    kfs = [build_filterpy_model(DT, f.accel_noise, f.meas_noise) for _ in range(n_axes)]
    for a, kf in enumerate(kfs):
        kf.x = np.array([[z[0, a]], [0.0]])
        kf.P = np.diag([1e-6, 1.0])
    for k in range(1, n_conv):
        for a, kf in enumerate(kfs):
            kf.predict()
            kf.update(z[k, a])
    np.testing.assert_allclose(kfs[0].K[:, 0], f.gain, rtol=1e-9)     # filterpy's gain has converged
    f.reset(np.array([kf.x[0, 0] for kf in kfs]), np.array([kf.x[1, 0] for kf in kfs]))
    worst_v = worst_p = 0.0
    for k in range(n_conv, n_conv + n_cmp):
        v = f.update(z[k])
        for a, kf in enumerate(kfs):
            kf.predict()
            kf.update(z[k, a])
            worst_v = max(worst_v, abs(v[a] - kf.x[1, 0]))
            worst_p = max(worst_p, abs(f.position[a] - kf.x[0, 0]))
    assert worst_v < 1e-9 and worst_p < 1e-9


def _signals():
    w1, w3 = 2 * np.pi * 1.0, 2 * np.pi * 3.0
    return {
        "sine 1 Hz 20 mm": (lambda t: 0.02 * np.sin(w1 * t), lambda t: 0.02 * w1 * np.cos(w1 * t)),
        "sine 3 Hz 10 mm": (lambda t: 0.01 * np.sin(w3 * t), lambda t: 0.01 * w3 * np.cos(w3 * t)),
        "ramp 0.1 m/s": (lambda t: 0.1 * t, lambda t: 0.1 + 0.0 * t),
    }


@pytest.mark.parametrize("noise", [2e-5, 5e-5])
@pytest.mark.parametrize("name", list(_signals()))
def test_lower_rms_error_than_finite_difference(name, noise):
    pos, vel = _signals()[name]
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 2.0, DT)
    z = pos(t)[:, None] + rng.normal(0.0, noise, (len(t), 3))
    v_true = np.repeat(vel(t)[:, None], 3, axis=1)
    est, fd = _run(VelocityKalman(3, DT), z)
    m = t > 0.2                       # skip the start-up transient (reset with zero velocity)
    ratio = _rms(est[m] - v_true[m]) / _rms(fd[m] - v_true[m])
    assert ratio < 0.35, ratio        # measured about 0.25 (0.28 for the 3 Hz sine at 20 um)


def test_lag_is_bounded():
    """Noise-free 3 Hz sine: the estimate matches the true velocity delayed by tau ~ 1.6 ms."""
    t = np.arange(0.0, 2.0, DT)
    w = 2 * np.pi * 3.0
    est, _ = _run(VelocityKalman(1, DT), (0.01 * np.sin(w * t))[:, None])
    m = t > 0.2
    taus = np.arange(0.0, 0.01, 1e-5)
    errs = [_rms(est[m, 0] - 0.01 * w * np.cos(w * (t[m] - tau))) for tau in taus]
    tau = taus[int(np.argmin(errs))]
    assert 1e-3 < tau < 2.5e-3, tau
    assert min(errs) < 1e-3 * 0.01 * w            # a pure delay explains the estimate to 0.1 %


def test_ramp_settles_with_no_steady_state_error():
    t = np.arange(0.0, 0.5, DT)
    est, _ = _run(VelocityKalman(2, DT), np.stack([0.1 * t, -0.05 * t], axis=1))
    bad = np.abs(est[:, 0] - 0.1) > 0.002                 # outside 2 % of the ramp speed
    assert t[np.nonzero(bad)[0].max() + 1] <= 0.015        # measured 9 ms after a zero-velocity reset
    np.testing.assert_allclose(est[-1], [0.1, -0.05], atol=1e-9)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_measurement_predicts_only(bad):
    f = VelocityKalman(3, DT)
    f.reset(np.zeros(3))
    for k in range(1, 100):
        f.update(np.full(3, 0.1 * k * DT))
    p, v = f.position.copy(), f.velocity.copy()
    z = np.full(3, 0.1 * 100 * DT)
    z[1] = bad
    out = f.update(z)
    assert not f.last_valid and f.n_invalid == 1
    np.testing.assert_allclose(out, v)
    np.testing.assert_allclose(f.position, p + DT * v)
    assert np.all(np.isfinite(f.position)) and np.all(np.isfinite(f.velocity))
    f.update(np.full(3, np.nan))
    assert f.n_invalid == 2 and np.all(np.isfinite(f.position))
    f.update(np.full(3, 0.1 * 102 * DT))
    assert f.last_valid and f.n_invalid == 0 and np.all(np.isfinite(f.velocity))


def test_uninitialised_filter_starts_at_first_finite_sample():
    f = VelocityKalman(2, DT)
    f.update(np.array([np.nan, 1.0]))
    assert not f.initialized and not f.last_valid
    np.testing.assert_array_equal(f.velocity, 0.0)
    f.update(np.array([0.5, 1.0]))
    assert f.initialized and f.last_valid
    np.testing.assert_array_equal(f.position, [0.5, 1.0])
    np.testing.assert_array_equal(f.velocity, 0.0)


def test_reset_and_views():
    f = VelocityKalman(3, DT)
    with pytest.raises(ValueError):
        f.reset(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError):
        f.reset(np.zeros(2))
    f.reset(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(f.position, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(f.velocity, 0.0)
    with pytest.raises(ValueError):
        f.velocity[0] = 1.0                      # read-only view of the state
    with pytest.raises(ValueError):
        VelocityKalman(3, 0.0)


def test_finite_difference():
    np.testing.assert_allclose(finite_difference(np.array([0.0, 1.0]), np.array([1e-3, 0.5]), 1e-3), [1.0, -500.0])


class NumpyKalman:
    """The vectorised numpy form the float hot path replaced (the specification of its arithmetic)."""

    def __init__(self, f: VelocityKalman):
        self.dt, self.kp, self.kv = f.dt, float(f.gain[0]), float(f.gain[1])
        self.p, self.v = np.zeros(f.n_axes), np.zeros(f.n_axes)
        self.last_valid, self.n_invalid = True, 0

    def reset(self, z, v):
        self.p[:], self.v[:] = z, v

    def update(self, z):
        tmp = self.v * self.dt
        self.p += tmp
        r = z - self.p
        if np.isfinite(float(np.dot(r, r))):
            self.p += r * self.kp
            self.v += r * self.kv
            self.last_valid, self.n_invalid = True, 0
        else:
            self.last_valid, self.n_invalid = False, self.n_invalid + 1
        return self.v


@pytest.mark.parametrize("n_axes", [1, 3, 4])
def test_float_path_equals_the_numpy_form_with_nan_and_inf(n_axes):
    """Random positions with NaN, +inf and -inf entries at random samples: bit-for-bit the same
    state and flags as the vectorised numpy form (same operations in the same order)."""
    rng = np.random.default_rng(11 + n_axes)
    z = rng.uniform(-0.2, 0.2, (3000, n_axes)) + np.cumsum(rng.normal(0, 1e-4, (3000, n_axes)), axis=0)
    bad = rng.random(z.shape) < 0.02
    z[bad] = rng.choice([np.nan, np.inf, -np.inf], bad.sum())
    f = VelocityKalman(n_axes, DT)
    ref = NumpyKalman(f)
    v0 = rng.normal(0, 0.1, n_axes)
    f.reset(np.full(n_axes, 0.05), v0)
    ref.reset(np.full(n_axes, 0.05), v0)
    for k in range(1, len(z)):
        out = f.update(z[k])
        want = ref.update(z[k])
        np.testing.assert_array_equal(out, want)
        np.testing.assert_array_equal(f.position, ref.p)
        assert (f.last_valid, f.n_invalid) == (ref.last_valid, ref.n_invalid)
        assert f.velocity_floats == want.tolist()
    assert np.isfinite(f.position).all() and (~bad.any(axis=1)).sum() > 2500


def test_equals_filterpy_at_the_steady_state_on_random_input():
    """filterpy's KalmanFilter with its covariance held at the steady state (so its gain is the
    steady-state one) gives the same estimates to 1e-12 on random, jumpy input; a sample with a
    NaN is skipped by both (filterpy: predict only)."""
    rng = np.random.default_rng(5)
    f = VelocityKalman(3, DT)
    kfs = [build_filterpy_model(DT, f.accel_noise, f.meas_noise) for _ in range(3)]
    z = rng.uniform(-0.05, 0.05, (2000, 3))
    z[rng.random(2000) < 0.03, 1] = np.nan
    f.reset(z[0])
    for a, kf in enumerate(kfs):
        kf.x = np.array([[z[0, a]], [0.0]])
    for k in range(1, len(z)):
        v = f.update(z[k])
        for a, kf in enumerate(kfs):
            kf.P = f.covariance
            kf.predict()
            if np.isfinite(z[k]).all():
                kf.update(z[k, a])
            assert abs(v[a] - kf.x[1, 0]) <= 1e-12 * max(1.0, abs(kf.x[1, 0]))
            assert abs(f.position[a] - kf.x[0, 0]) <= 1e-12


def test_wrong_shape_measurement_raises():
    f = VelocityKalman(3, DT)
    f.reset(np.zeros(3))
    for z in (np.zeros(2), np.zeros(4), np.zeros((3, 1)), np.zeros(1)):
        with pytest.raises(ValueError):
            f.update(z)
    np.testing.assert_array_equal(f.position, 0.0)


def test_a_measurement_given_as_a_list_is_taken_like_the_same_array():
    """``update`` accepts any sequence (a driver may hand over a list): the estimates are the
    array's to the last bit, from the first sample on."""
    rng = np.random.default_rng(3)
    z = np.cumsum(rng.normal(0.0, 1e-4, (50, 3)), axis=0)
    a, b = VelocityKalman(3, DT), VelocityKalman(3, DT)
    for zk in z:
        va, vb = np.array(a.update(zk)), np.array(b.update(zk.tolist()))
        assert np.array_equal(va, vb)
    assert b.initialized and np.abs(va).max() > 0.0
