"""MotionMapping: scaling, registration, clutch re-capture, absolute orientation, alignment error."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.mapping import MotionMapping
from controllers.quaternion import angle_between, from_axis_angle, mul, to_matrix

QI = np.array([1.0, 0.0, 0.0, 0.0])
RZ90 = to_matrix(from_axis_angle([0, 0, 1], np.pi / 2))


@pytest.mark.parametrize("scale", [0.5, 1.0 / 3.0])
def test_translation_scaling(scale):
    mp = MotionMapping(scale)
    p_m0, p_s0 = np.array([0.1, -0.2, 0.05]), np.array([0.01, 0.02, -0.12])
    mp.capture(p_m0, QI, p_s0, QI)
    d = np.array([0.03, -0.06, 0.012])
    p, _ = mp.target(p_m0 + d, QI)
    np.testing.assert_allclose(p, p_s0 + scale * d, atol=1e-15)


def test_registration_rotation():
    mp = MotionMapping(0.5, RZ90)                      # master +x -> slave +y, master +y -> slave -x
    mp.capture(np.zeros(3), QI, np.zeros(3), mp.mapped_orientation(QI))
    np.testing.assert_allclose(mp.target(np.array([0.02, 0, 0]), QI)[0], [0, 0.01, 0], atol=1e-15)
    np.testing.assert_allclose(mp.target(np.array([0, 0.02, 0]), QI)[0], [-0.01, 0, 0], atol=1e-15)
    np.testing.assert_allclose(mp.target(np.array([0, 0, 0.02]), QI)[0], [0, 0, 0.01], atol=1e-15)
    np.testing.assert_allclose(mp.R_master_from_slave, RZ90.T, atol=1e-15)
    np.testing.assert_allclose(mp.R_master_from_slave @ mp.R_registration, np.eye(3), atol=1e-15)


def test_clutch_recapture_has_no_jump():
    mp = MotionMapping(1.0 / 3.0, RZ90)
    q_m = from_axis_angle([1, 2, 3], 0.4)
    mp.capture(np.zeros(3), q_m, np.array([0.0, 0.0, -0.1]), mp.mapped_orientation(q_m))
    p1, _ = mp.target(np.array([0.03, 0.0, 0.0]), q_m)           # follow: slave moves 10 mm in +y
    np.testing.assert_allclose(p1, [0.0, 0.01, -0.1], atol=1e-15)
    # clutch: operator repositions the master by 0.2 m in -x, slave held (and lagging a bit) at p_hold
    p_hold = p1 + np.array([0.0, -0.0005, 0.0])
    q_m2 = from_axis_angle([1, 2, 3], 0.41)
    q_hold = mp.mapped_orientation(q_m2)                          # MTM wrist kept aligned during clutch
    p_m_rel = np.array([-0.17, 0.0, 0.0])
    mp.capture(p_m_rel, q_m2, p_hold, q_hold)
    p2, q2 = mp.target(p_m_rel, q_m2)                             # right after release: the slave's pose
    np.testing.assert_allclose(p2, p_hold, atol=1e-15)
    assert angle_between(q2, q_hold) < 1e-7
    assert mp.capture_alignment_error < 1e-7
    p3, _ = mp.target(p_m_rel + np.array([0.0, 0.0, 0.003]), q_m2)
    np.testing.assert_allclose(p3, p_hold + [0.0, 0.0, 0.001], atol=1e-15)


def test_absolute_orientation():
    q_off = from_axis_angle([0, 1, 0], np.pi / 2)
    mp = MotionMapping(0.5, RZ90, q_off)
    q_reg = from_axis_angle([0, 0, 1], np.pi / 2)
    q_m0 = from_axis_angle([1, 0, 0], 0.3)
    mp.capture(np.zeros(3), q_m0, np.zeros(3), mul(mul(q_reg, q_m0), q_off))
    q_m = from_axis_angle([0.3, -1, 0.2], 1.1)                    # orientation not relative to capture
    _, q_s = mp.target(np.zeros(3), q_m)
    assert angle_between(q_s, mul(mul(q_reg, q_m), q_off)) < 1e-7
    np.testing.assert_allclose(to_matrix(q_s), RZ90 @ to_matrix(q_m) @ to_matrix(q_off), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q_s), 1.0, atol=1e-12)
    _, q_n = mp.target(np.zeros(3), 3.0 * q_m)                    # non-unit input is normalised
    np.testing.assert_allclose(q_n, q_s, atol=1e-12)


@pytest.mark.parametrize("angle_deg", [0.0, 1e-4, 2.0, 5.0, 30.0, 90.0, 179.0])
def test_alignment_error_against_axis_angle(angle_deg):
    mp = MotionMapping(0.5, RZ90)
    q_m = from_axis_angle([0.2, 0.5, -1.0], 0.7)
    q_aligned = mp.mapped_orientation(q_m)
    q_s = mul(q_aligned, from_axis_angle([1, -1, 0.5], np.radians(angle_deg)))
    assert mp.alignment_error(q_m, q_s) == pytest.approx(np.radians(angle_deg), abs=1e-12)
    assert mp.alignment_error(q_m, -q_s) == pytest.approx(np.radians(angle_deg), abs=1e-12)   # sign-invariant
    gate = np.radians(5.0)
    assert (mp.alignment_error(q_m, q_s) <= gate + 1e-12) == (angle_deg <= 5.0)


def test_capture_rejects_non_finite_and_target_needs_capture():
    mp = MotionMapping(0.5)
    with pytest.raises(RuntimeError):
        mp.target(np.zeros(3), QI)
    for bad in ((np.array([np.nan, 0, 0]), QI, np.zeros(3), QI),
                (np.zeros(3), QI, np.zeros(3), np.array([np.inf, 0, 0, 0])),
                (np.zeros(3), np.zeros(4), np.zeros(3), QI)):
        with pytest.raises(ValueError):
            mp.capture(*bad)
    assert not mp.captured
    for kw in ({"scale": 0.0}, {"scale": 0.5, "R_registration": 2 * np.eye(3)},
               {"scale": 0.5, "R_registration": np.diag([1.0, 1.0, -1.0])},
               {"scale": 0.5, "q_tool_offset": np.array([1.0, 1.0, 0, 0])}):
        with pytest.raises(ValueError):
            MotionMapping(**kw)


finite = st.floats(-1.0, 1.0)
vec = lambda n: st.lists(finite, min_size=n, max_size=n).map(np.array)  # noqa: E731


@settings(max_examples=100, deadline=None)
@given(vec(3), vec(4), vec(3), vec(3), vec(4))
def test_finite_input_gives_finite_output_and_no_jump(p_m0, q_m0, p_s0, p_m, q_m):
    q_m0 = q_m0 + np.array([2.0, 0, 0, 0])                        # keep away from the zero quaternion
    q_m = q_m + np.array([2.0, 0, 0, 0])
    mp = MotionMapping(1.0 / 3.0, to_matrix(from_axis_angle([1, 1, 0], 0.3)))
    mp.capture(p_m0, q_m0, p_s0, mp.mapped_orientation(q_m0))
    np.testing.assert_allclose(mp.target(p_m0, q_m0)[0], p_s0, atol=1e-15)
    p, q = mp.target(p_m, q_m)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-12)


def _reference(mp: MotionMapping, p_m0, p_s0, p_m, q_m, q_s):
    """The matrix form the float hot path replaced: target position and orientation, and the
    alignment error, from the mapping's registration matrix and quaternions."""
    from controllers.quaternion import conj, hamiplus4, haminus4

    p = p_s0 + mp.scale * (mp.R_registration @ (p_m - p_m0))
    q = hamiplus4(mp.q_reg) @ haminus4(mp.q_tool_offset) @ (q_m / np.linalg.norm(q_m))
    e = mul(conj(q), q_s)
    return p, q, 2.0 * np.arctan2(np.linalg.norm(e[1:]), abs(e[0]))


def test_float_path_matches_the_matrix_form_on_random_input():
    rng = np.random.default_rng(3)
    for _ in range(300):
        R = to_matrix(from_axis_angle(rng.normal(size=3), rng.uniform(-np.pi, np.pi)))
        q_off = from_axis_angle(rng.normal(size=3), rng.uniform(-np.pi, np.pi))
        mp = MotionMapping(rng.uniform(0.05, 2.0), R, q_off)
        p_m0, p_s0 = rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.5, 0.5, 3)
        mp.capture(p_m0, QI, p_s0, QI)
        p_m, q_m, q_s = rng.uniform(-0.5, 0.5, 3), rng.normal(size=4) * rng.uniform(0.1, 3), rng.normal(size=4)
        p, q = mp.target(p_m, q_m)
        p_ref, q_ref, err_ref = _reference(mp, p_m0, p_s0, p_m, q_m, q_s)
        np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mp.mapped_orientation(list(q_m)), q_ref, rtol=0, atol=1e-12)
        assert mp.alignment_error(q_m, q_s) == pytest.approx(err_ref, abs=1e-12)
        assert p.shape == (3,) and q.shape == (4,)


def _outcome(fn, *args):
    """What a call gives: 'raises', or the finiteness pattern of its (array) results."""
    try:
        out = fn(*args)
    except ValueError:
        return "raises"
    return tuple(tuple(np.isfinite(np.atleast_1d(o)).tolist()) for o in (out if isinstance(out, tuple) else (out,)))


def _matrix_form(mp):
    """target and alignment_error in the matrix form, with the old checks (zero/NaN norm raises)."""
    from controllers.quaternion import conj, hamiplus4, haminus4

    M = hamiplus4(mp.q_reg) @ haminus4(mp.q_tool_offset)

    def mapped(q):
        n = np.sqrt(float(q @ q))
        if not n > 1e-9:
            raise ValueError("zero norm")
        return M @ (q / n)

    def target(p_m, q_m):
        return 0.5 * (mp.R_registration @ (p_m - np.zeros(3))), mapped(q_m)

    def alignment(q_m, q_s):
        if not float(q_s @ q_s) > 1e-18:
            raise ValueError("zero norm")
        e = mul(conj(mapped(q_m)), q_s)
        return 2.0 * np.arctan2(np.linalg.norm(e[1:]), abs(e[0]))
    return target, alignment


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_behaves_as_the_matrix_form(bad):
    """The caller checks finiteness; with NaN or inf anywhere the float path gives the same
    outcome as the matrix form: the same entries non-finite, or ValueError (a zero or NaN norm)."""
    mp = MotionMapping(0.5, RZ90)
    mp.capture(np.zeros(3), QI, np.zeros(3), QI)
    target, alignment = _matrix_form(mp)
    with np.errstate(all="ignore"):
        for i in range(4):
            p_m, q = np.zeros(3), QI.copy()
            if i < 3:
                p_m[i] = bad
            q_bad = QI.copy()
            q_bad[i] = bad
            for args in ((p_m, QI), (np.zeros(3), q_bad), (np.zeros(3), np.zeros(4))):
                assert _outcome(mp.target, *args) == _outcome(target, *args)
            for args in ((q_bad, QI), (QI, q_bad), (np.zeros(4), QI), (QI, np.zeros(4))):
                assert _outcome(mp.alignment_error, *args) == _outcome(alignment, *args)
    assert _outcome(mp.target, np.array([bad, 0, 0]), QI)[0] == (False, False, False)  # 0 * NaN is NaN
    for shape in (2, 4):
        with pytest.raises(ValueError):
            mp.target(np.zeros(shape), QI)
    with pytest.raises(ValueError):
        mp.target(np.zeros(3), np.array([1.0, 0.0, 0.0]))


def test_master_from_slave_rows_are_the_transpose():
    mp = MotionMapping(0.5, to_matrix(from_axis_angle([1, 2, 3], 0.7)))
    np.testing.assert_array_equal(np.array(mp.R_master_from_slave_rows), mp.R_master_from_slave)


def test_angle_between_matches_scipy_and_the_numpy_form():
    """The float angle_between against scipy's relative-rotation magnitude on random, non-unit
    quaternions (1e-7 rad: acos near 0 loses digits, in both forms), and against numpy's
    arccos form to 1e-12, NaN and zero norms included (NaN gives 0 there, as it did)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(12)
    for _ in range(500):
        a, b = rng.normal(size=4) * rng.uniform(0.2, 3), rng.normal(size=4) * rng.uniform(0.2, 3)
        ra, rb = (Rotation.from_quat([q[1], q[2], q[3], q[0]]) for q in (a, b))
        assert angle_between(a, b) == pytest.approx((ra.inv() * rb).magnitude(), abs=1e-7)
        c = abs(float(np.dot(a, b))) / (np.linalg.norm(a) * np.linalg.norm(b))
        assert angle_between(a, b) == pytest.approx(2.0 * float(np.arccos(min(1.0, c))), abs=1e-12)
        assert angle_between(list(a), tuple(b)) == angle_between(a, b)
    for bad in (np.array([np.nan, 0.0, 0.0, 1.0]), np.zeros(4), np.array([np.inf, 0.0, 0.0, 0.0])):
        assert angle_between(bad, QI) == 0.0 and angle_between(QI, bad) == 0.0
