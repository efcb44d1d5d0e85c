"""``quaternion.from_rotation`` (used by ``RobotKinematics`` instead of ``pin.Quaternion(R)``,
which leaks 80 B per call with pinocchio 4.1 / eigenpy 3.13) against pinocchio's own conversion:
same values to the last bit and the same hemisphere, near identity, near 180 deg and across the
pivot switch at 120 deg (trace 0)."""
import numpy as np
import pinocchio as pin
import pytest

from controllers import quaternion as Q
from controllers.kinematics import RobotKinematics

MODELS = ["psm", "infant_arm", "mtm_right", "mtm_left"]


def pin_quat(R: np.ndarray) -> np.ndarray:
    """pinocchio's quaternion of R as (w, x, y, z) (a Fortran-ordered copy: that call does not leak)."""
    x, y, z, w = pin.Quaternion(np.asfortranarray(R)).coeffs()
    return np.array([w, x, y, z])


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = Q.skew(a)
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def rotations() -> list[np.ndarray]:
    rng = np.random.default_rng(20190520)
    out = []
    for _ in range(3000):  # uniform on SO(3): about 30 % have trace <= 0 (angle >= 120 deg)
        out.append(Q.to_matrix(Q.normalize(rng.normal(size=4))))
    axes = rng.normal(size=(3000, 3))
    for i, e in enumerate(np.geomspace(1e-15, 1e-1, 1000)):
        out.append(axis_angle(axes[i], e))                           # near identity
        out.append(axis_angle(axes[1000 + i], np.pi - e))            # near 180 deg
        out.append(axis_angle(axes[2000 + i], 2.0 * np.pi / 3.0 + (e if i % 2 else -e)))  # trace near 0
    for ax in np.eye(3):                                             # exactly 180 deg, ties on the diagonal
        out.append(axis_angle(ax, np.pi))
        out.append(2.0 * np.outer(ax, ax) - np.eye(3))
    out += [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    # pinocchio's own placements are orthonormal only to rounding: perturbed matrices too
    out += [R + 1e-12 * rng.normal(size=(3, 3)) for R in out[:500]]
    return out


ROTATIONS = rotations()


def test_from_rotation_equals_pinocchio_bit_for_bit():
    worst = 0.0
    mismatches = []
    for i, R in enumerate(ROTATIONS):
        got, want = Q.from_rotation(R), pin_quat(R)
        worst = max(worst, float(np.abs(got - want).max()))
        if not np.array_equal(got, want):
            mismatches.append(i)
    assert worst <= 1e-12
    assert not mismatches, f"{len(mismatches)} of {len(ROTATIONS)} differ in the last bits (max {worst:.2e})"


def test_from_rotation_keeps_pinocchios_hemisphere():
    """w > 0 when the trace is > 0; otherwise the component of the largest diagonal entry is > 0
    and w may be negative (it is not the w >= 0 convention of ``from_matrix``)."""
    negative_w = 0
    for R in ROTATIONS:
        q = Q.from_rotation(R)
        assert q @ pin_quat(R) > 0.0
        tr = R[0, 0] + (R[1, 1] + R[2, 2])
        if tr > 0.0:
            assert q[0] > 0.0
        else:
            i = 0 if R[0, 0] >= R[1, 1] else 1
            i = 2 if R[2, 2] > R[i, i] else i
            assert q[1 + i] > 0.0
        negative_w += q[0] < 0.0
    assert negative_w > 100  # the convention matters: many of these rotations have w < 0


def test_from_rotation_is_a_unit_quaternion_of_R():
    for R in ROTATIONS[:6000]:  # the exactly orthonormal ones
        q = Q.from_rotation(R)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-14
        assert np.allclose(Q.to_matrix(q), R, atol=1e-14, rtol=0.0)


def test_from_rotation_accepts_any_layout():
    R = ROTATIONS[7]
    for M in (R, np.asfortranarray(R), R.T.copy().T, np.ascontiguousarray(R[::1, ::1])):
        assert np.array_equal(Q.from_rotation(M), pin_quat(R))


@pytest.mark.parametrize("model", MODELS)
def test_kinematics_quaternion_is_pinocchios(model):
    """RobotKinematics.update and .forward give pinocchio's quaternion of the tip rotation, bit for
    bit, on both of update's paths (one frame: the MTMs; tip and shaft frames: PSM, infant arm)."""
    k = RobotKinematics(model, model)
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = k.q_min + (k.q_max - k.q_min) * rng.random(k.n)
        k.update(q)
        want = pin_quat(k.R)
        assert np.array_equal(k.r, want)
        t, r = k.forward(q)
        assert np.array_equal(r, want)
        assert np.array_equal(t, k.t)
