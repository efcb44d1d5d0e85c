"""MasterImpedance: sign and magnitude (hand-computed), saturation, rate limit, zeroing."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.impedance import MasterImpedance
from controllers.mapping import MotionMapping
from controllers.quaternion import to_matrix, from_axis_angle

DT = 1e-3
Z = np.zeros(3)


def _settled(imp: MasterImpedance, *args, n: int = 100) -> np.ndarray:
    """Output once the rate limiter has caught up (each call sees the same input)."""
    for _ in range(n):
        f = imp.compute(*args)
    return f


def _wall_case(scale: float, R_reg: np.ndarray, push_master: np.ndarray):
    """Slave stopped at a wall at its start position while the master moves by push_master."""
    mp = MotionMapping(scale, R_reg)
    p_m0, p_s0 = np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, -0.1])
    mp.capture(p_m0, np.array([1.0, 0, 0, 0]), p_s0, np.array([1.0, 0, 0, 0]))
    t_d, _ = mp.target(p_m0 + push_master, np.array([1.0, 0, 0, 0]))
    t_err = p_s0 - t_d                          # t - t_d, slave stuck at p_s0
    return t_err, mp.R_master_from_slave


@pytest.mark.parametrize("scale", [0.5, 1.0 / 3.0])
def test_wall_in_plus_x_resists_the_operator(scale):
    # master pushed 10 mm in +x; the slave should have gone scale*10 mm but stays at the wall
    t_err, R_ms = _wall_case(scale, np.eye(3), np.array([0.01, 0.0, 0.0]))
    np.testing.assert_allclose(t_err, [-scale * 0.01, 0, 0], atol=1e-15)
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT)
    f = _settled(imp, t_err, R_ms, scale, Z)
    # hand-computed: 350 N/m * 10 mm of master displacement = 3.5 N, pointing back in -x
    np.testing.assert_allclose(f, [-3.5, 0.0, 0.0], atol=1e-12)
    assert f @ np.array([1.0, 0, 0]) < 0.0                     # opposes the push
    # Eq. (7) read literally (-eta_f * t~^master with t~ = t - t_d) would point the other way
    literal = -350.0 * (R_ms @ t_err) / scale
    assert literal[0] > 0.0


def test_registration_90_deg_about_z():
    # master +x maps to slave +y; slave blocked in +y; master pushed 6 mm in +x, scale 1/3
    R_reg = to_matrix(from_axis_angle([0, 0, 1], np.pi / 2))
    t_err, R_ms = _wall_case(1.0 / 3.0, R_reg, np.array([0.006, 0.0, 0.0]))
    np.testing.assert_allclose(t_err, [0.0, -0.002, 0.0], atol=1e-15)   # error in the slave frame is along -y
    imp = MasterImpedance(eta_f=100.0, eta_v=10.0, dt=DT)
    f = _settled(imp, t_err, R_ms, 1.0 / 3.0, Z)
    np.testing.assert_allclose(f, [-0.6, 0.0, 0.0], atol=1e-12)        # 100 N/m * 6 mm, back along -x


def test_damping_opposes_master_velocity():
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT)
    f = _settled(imp, Z, np.eye(3), 0.5, np.array([0.0, 0.2, -0.1]))
    np.testing.assert_allclose(f, [0.0, -2.0, 1.0], atol=1e-12)
    # stiffness and damping add: error 1 mm (slave frame) at scale 1/2 -> 2 mm master -> 0.7 N
    f = _settled(imp, np.array([0.0, 0.0, 0.001]), np.eye(3), 0.5, np.array([0.01, 0.0, 0.0]))
    np.testing.assert_allclose(f, [-0.1, 0.0, 0.7], atol=1e-12)


def test_saturation_keeps_direction():
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT, force_max=10.0)
    e = np.array([0.03, -0.04, 0.0])                   # 50 mm, scale 1 -> 17.5 N unsaturated
    f = _settled(imp, e, np.eye(3), 1.0, Z, n=200)
    assert imp.saturated
    np.testing.assert_allclose(np.linalg.norm(f), 10.0, rtol=1e-12)
    np.testing.assert_allclose(f / np.linalg.norm(f), e / np.linalg.norm(e), atol=1e-12)


def test_rate_limit_bounds_per_cycle_change():
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT, rate_max=500.0)
    e = np.array([0.0, 0.0, 0.02])                      # 7 N target at scale 1
    fs = [imp.compute(e, np.eye(3), 1.0, Z).copy() for _ in range(20)]
    np.testing.assert_allclose(fs[0], [0, 0, 0.5], atol=1e-12)          # 500 N/s * 1 ms
    np.testing.assert_allclose(fs[9], [0, 0, 5.0], atol=1e-12)
    np.testing.assert_allclose(fs[13], [0, 0, 7.0], atol=1e-12)         # reached after 14 cycles
    assert imp.rate_limited is False
    np.testing.assert_allclose(imp.force, fs[-1])


vec3 = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(np.array)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(vec3, vec3), min_size=2, max_size=40))
def test_rate_and_saturation_hold_for_any_input(seq):
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT)
    prev = np.zeros(3)
    for e, v in seq:
        f = imp.compute(0.1 * e, np.eye(3), 0.5, v)
        assert np.linalg.norm(f - prev) <= 500.0 * DT + 1e-12
        assert np.linalg.norm(f) <= 10.0 + 1e-12
        prev = f


def test_zero_is_immediate_and_restarts_the_ramp():
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT)
    e = np.array([0.02, 0.0, 0.0])
    _settled(imp, e, np.eye(3), 1.0, Z)
    np.testing.assert_allclose(imp.force, [7.0, 0, 0])
    imp.zero()
    np.testing.assert_array_equal(imp.force, 0.0)                       # exactly zero, not ramped
    f = imp.compute(e, np.eye(3), 1.0, Z)
    np.testing.assert_allclose(f, [0.5, 0, 0], atol=1e-12)              # ramps up again from zero


@pytest.mark.parametrize("where", ["t_err", "R", "scale", "velocity", "scale<=0"])
def test_non_finite_input_gives_zero_at_once(where):
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT)
    e, R, s, v = np.array([0.02, 0.0, 0.0]), np.eye(3), 1.0, np.zeros(3)
    _settled(imp, e, R, s, v)
    assert imp.last_valid and np.linalg.norm(imp.force) > 6.9
    if where == "t_err":
        e = np.array([np.nan, 0.0, 0.0])
    elif where == "R":
        R = R.copy()
        R[1, 2] = np.inf
    elif where == "scale":
        s = np.nan
    elif where == "velocity":
        v = np.array([0.0, -np.inf, 0.0])
    else:
        s = 0.0
    f = imp.compute(e, R, s, v)
    np.testing.assert_array_equal(f, 0.0)
    np.testing.assert_array_equal(imp.force, 0.0)
    assert not imp.last_valid
    f = imp.compute(np.array([0.02, 0.0, 0.0]), np.eye(3), 1.0, np.zeros(3))
    assert imp.last_valid
    np.testing.assert_allclose(f, [0.5, 0, 0], atol=1e-12)              # restarts from zero


def test_rejects_bad_parameters():
    for kw in ({"eta_f": -1.0}, {"dt": 0.0}, {"force_max": np.nan}, {"rate_max": 0.0}):
        args = {"eta_f": 350.0, "eta_v": 10.0, "dt": DT, **kw}
        with pytest.raises(ValueError):
            MasterImpedance(**args)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 14), st.sampled_from([np.nan, np.inf, -np.inf]), st.sampled_from([0.0, 10.0]))
def test_any_non_finite_entry_gives_zero(index, bad, eta):
    """One bad entry anywhere in t_err (0-2), R (3-11) or velocity (12-14), for zero gains too."""
    imp = MasterImpedance(eta_f=eta, eta_v=eta, dt=DT)
    flat = np.concatenate([[0.01, 0.0, -0.02], np.eye(3).ravel(), [0.0, 0.1, 0.0]])
    _settled(imp, flat[:3], flat[3:12].reshape(3, 3), 0.5, flat[12:])
    flat[index] = bad
    f = imp.compute(flat[:3], flat[3:12].reshape(3, 3), 0.5, flat[12:])
    np.testing.assert_array_equal(f, 0.0)
    assert not imp.last_valid


class VectorImpedance:
    """The numpy vector form the float path replaced (the specification of its arithmetic)."""

    def __init__(self, imp: MasterImpedance):
        self.imp, self.f = imp, np.zeros(3)

    def compute(self, e, R, scale, v):
        imp = self.imp
        if not (np.isfinite(scale) and scale > 0.0) or not (np.isfinite(e).all() and np.isfinite(R).all()
                                                            and np.isfinite(v).all()):
            self.f = np.zeros(3)
            return self.f.copy(), False, False
        f = (imp.eta_f / scale) * (R @ e) - imp.eta_v * v
        n = np.linalg.norm(f)
        sat = n > imp.force_max
        if sat:
            f = f * (imp.force_max / n)
        d = f - self.f
        nd = np.linalg.norm(d)
        lim = nd > imp.rate_max * imp.dt
        if lim:
            f = self.f + d * (imp.rate_max * imp.dt / nd)
        self.f = f
        return f.copy(), bool(sat), bool(lim)


def test_float_path_matches_the_vector_form_on_random_input():
    """Random errors, rotations, scales and velocities (some saturating, some rate limited, some
    with a NaN or inf entry): the same force to 1e-12 N and the same flags."""
    rng = np.random.default_rng(9)
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT, force_max=10.0, rate_max=500.0)
    ref = VectorImpedance(imp)
    seen = {"sat": 0, "lim": 0, "bad": 0}
    for k in range(3000):
        e = rng.normal(0, rng.choice([1e-4, 3e-3, 0.05]), 3)
        R = to_matrix(from_axis_angle(rng.normal(size=3), rng.uniform(-np.pi, np.pi)))
        v = rng.normal(0, 0.2, 3)
        scale = rng.uniform(0.1, 1.0)
        if rng.random() < 0.05:
            arr = [e, R.ravel(), v][rng.integers(3)]
            arr[rng.integers(arr.size)] = rng.choice([np.nan, np.inf, -np.inf])
            seen["bad"] += 1
        as_lists = k % 2 == 1    # the bridge passes plain sequences; tests pass arrays
        args = (e.tolist(), tuple(map(tuple, R.tolist())), scale, v.tolist()) if as_lists else (e, R, scale, v)
        f = imp.compute(*args)
        with np.errstate(invalid="ignore"):
            f_ref, sat, lim = ref.compute(e, R, scale, v)
        np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(imp.force, f_ref, rtol=0, atol=1e-12)
        if np.isfinite(f_ref).all() and f_ref.any():
            assert (imp.saturated, imp.rate_limited) == (sat, lim)
            seen["sat"] += sat
            seen["lim"] += lim
        assert f is not imp.force and f.shape == (3,)
    assert min(seen.values()) > 50, seen


@pytest.mark.parametrize("j", range(15))
def test_inputs_whose_squares_overflow_are_refused_like_non_finite_ones(j):
    """Two entries of 1e154 (squares 1e308, the sum of the 15 inputs' squares beyond the largest
    double): refused like a NaN (zero force, last_valid False), whichever entry of the error,
    the velocity or the rotation is the second. A sign flipped in the finiteness sum would let
    the two squares cancel and pass such garbage on as a force."""
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT)
    flat = np.zeros(15)
    flat[6:] = np.eye(3).ravel()
    flat[j] = flat[(j + 1) % 15] = 1e154
    f = imp.compute(flat[0:3], flat[6:].reshape(3, 3), 1.0, flat[3:6])
    assert not imp.last_valid and np.array_equal(f, np.zeros(3)), (j, f)


def test_a_rotation_with_zeros_on_its_diagonal_is_a_valid_input():
    """The cyclic permutation (a proper rotation, 120 deg about (1, 1, 1)) has exact zeros on its
    diagonal: a valid input, the force is eta_f R e / scale (a finiteness test that divided an
    entry by itself would have refused it as NaN)."""
    R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert np.linalg.det(R) == pytest.approx(1.0)
    imp = MasterImpedance(eta_f=100.0, eta_v=10.0, dt=DT)
    f = _settled(imp, np.array([0.001, -0.002, 0.003]), R, 0.5, Z)
    assert imp.last_valid
    np.testing.assert_allclose(f, 200.0 * (R @ [0.001, -0.002, 0.003]), atol=1e-12)


def test_zero_clears_the_saturation_and_rate_limit_flags():
    """After a saturated, rate-limited step, ``zero()`` outputs zero and reports neither flag
    (they describe the output, which is now exactly zero)."""
    imp = MasterImpedance(eta_f=350.0, eta_v=10.0, dt=DT, force_max=10.0, rate_max=500.0)
    imp.compute(np.array([0.1, 0.0, 0.0]), np.eye(3), 1.0, Z)   # 35 N asked: saturated, and a jump
    assert imp.saturated and imp.rate_limited
    imp.zero()
    assert imp.saturated is False and imp.rate_limited is False


@pytest.mark.parametrize("kw, message", [
    ({"eta_f": -1.0}, "eta_f must be finite and >= 0, got -1.0"),
    ({"eta_v": float("nan")}, "eta_v must be finite and >= 0, got nan"),
    ({"dt": 0.0}, "dt must be finite and > 0, got 0.0"),
    ({"force_max": float("inf")}, "force_max must be finite and > 0, got inf"),
    ({"rate_max": -5.0}, "rate_max must be finite and > 0, got -5.0"),
])
def test_a_bad_gain_or_limit_is_an_error_naming_it_and_its_value(kw, message):
    args = {"eta_f": 100.0, "eta_v": 10.0, "dt": DT, **kw}
    with pytest.raises(ValueError) as info:
        MasterImpedance(**args)
    assert str(info.value) == message
