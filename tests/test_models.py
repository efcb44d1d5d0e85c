"""Robot models: pinocchio FK of the URDFs against an independent numpy DH implementation.

The DH tables below are typed again from docs/dvrk-kinematics.md (and the infant-arm stand-in
geometry documented in infant_arm.urdf); nothing here imports the generator except the drift
and rpy tests.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers import models

H = math.pi / 2
D = math.pi / 180
FK_TOL = 1e-9

# (kind, alpha, a, d, offset, qmin, qmax); modified DH for PSM and infant, standard for MTM.
PSM = [
    ("R", H, 0, 0, H, -1.588, 1.588),
    ("R", -H, 0, 0, -H, -0.925, 0.925),
    ("P", H, 0, 0, -0.4318, 0.0, 0.240),
    ("R", 0, 0, 0.4162, 0, -4.538, 4.538),
    ("R", -H, 0, 0, -H, -1.396, 1.396),
    ("R", -H, 0.0091, 0, -H, -1.396, 1.396),
]
MTMR = [
    ("R", H, 0, 0, -H, -1.134, 0.698),
    ("R", 0, 0.2794, 0, -H, -0.314, 1.134),
    ("R", -H, 0.3645, 0, H, -0.873, 0.611),
    ("R", H, 0, 0.1506, 0, -1.658, 3.578),
    ("R", -H, 0, 0, 0, -1.658, 3.229),
    ("R", H, 0, 0, -H, -0.785, 0.785),
    ("R", 0, 0, 0, H, -8.378, 7.854),
]
MTML = [row[:5] + lim for row, lim in zip(
    MTMR, [(-0.698, 1.134), (-0.262, 1.134), MTMR[2][5:], (-3.578, 1.658),
           MTMR[4][5:], MTMR[5][5:], MTMR[6][5:]])]
INFANT = [
    ("R", 0, 0, 0.345, 0, -160 * D, 160 * D),
    ("R", -H, 0, 0, -H, -110 * D, 110 * D),
    ("R", 0, 0.250, 0, -H, -110 * D, 140 * D),
    ("R", -H, 0.010, 0.255, 0, -180 * D, 180 * D),
    ("R", H, 0, 0, 0, -110 * D, 110 * D),
    ("R", -H, 0, 0.070, 0, -180 * D, 180 * D),
]
INFANT_ROLL_LIMITS = (-270 * D, 270 * D)
PSM_TOOL_R = np.array([[0, -1, 0], [0, 0, 1], [-1, 0, 0]], dtype=float)

VELOCITY = {
    "psm": [1.5, 1.5, 0.15, 3, 3, 3],
    "mtm_right": [3.0] * 7,
    "mtm_left": [3.0] * 7,
    "infant_arm": [1.0] * 6 + [3.0],
}


def _hom(r=np.eye(3), p=(0, 0, 0)):
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = p
    return t


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return _hom(r)


def _tr(axis: int, v: float) -> np.ndarray:
    p = np.zeros(3)
    p[axis] = v
    return _hom(p=p)


def dh_modified(table, q) -> np.ndarray:
    t = np.eye(4)
    for (kind, alpha, a, d, off, *_), qi in zip(table, q):
        theta, dd = (qi + off, d) if kind == "R" else (0.0, d + qi + off)
        t = t @ _rot(0, alpha) @ _tr(0, a) @ _rot(2, theta) @ _tr(2, dd)
    return t


def dh_standard(table, q) -> np.ndarray:
    t = np.eye(4)
    for (_, alpha, a, d, off, *_), qi in zip(table, q):
        t = t @ _rot(2, qi + off) @ _tr(2, d) @ _tr(0, a) @ _rot(0, alpha)
    return t


def fk_psm(q):
    return dh_modified(PSM, q) @ _hom(PSM_TOOL_R)


def fk_infant(q):
    """VS050-like arm, then 60 mm drive unit, shaft along flange x, roll, 250 mm shaft."""
    flange = dh_modified(INFANT, q[:6])
    mount = _tr(2, 0.060) @ _hom(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float))
    return flange @ mount @ _rot(2, q[6]) @ _tr(2, 0.250)


def _limits(table):
    return [(row[5], row[6]) for row in table]


CASES = {
    "psm": (fk_psm, _limits(PSM)),
    "mtm_right": (functools.partial(dh_standard, MTMR), _limits(MTMR)),
    "mtm_left": (functools.partial(dh_standard, MTML), _limits(MTML)),
    "infant_arm": (fk_infant, _limits(INFANT) + [INFANT_ROLL_LIMITS]),
}


@functools.lru_cache(maxsize=None)
def _model(name):
    model, spec = models.load(name)
    return model, model.createData(), spec


def _frame(name, q, frame):
    model, data, _ = _model(name)
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
    return data.oMf[model.getFrameId(frame)].homogeneous.copy()


def _q(limits):
    return st.tuples(*[st.floats(lo, hi, allow_nan=False) for lo, hi in limits]).map(np.array)


@pytest.mark.parametrize("name", sorted(CASES))
@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_tool_tip_matches_independent_dh(name, data):
    fk, limits = CASES[name]
    q = data.draw(_q(limits))
    np.testing.assert_allclose(_frame(name, q, "tool_tip"), fk(q), atol=FK_TOL, rtol=0)


@pytest.mark.parametrize("name", sorted(CASES))
def test_joint_count_names_and_limits(name):
    model, _, spec = _model(name)
    limits = np.array(CASES[name][1])
    assert model.nq == model.nv == len(limits) == len(spec.joint_names)
    assert tuple(model.names[1:]) == spec.joint_names
    np.testing.assert_allclose(model.lowerPositionLimit, limits[:, 0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(model.upperPositionLimit, limits[:, 1], atol=1e-12, rtol=0)
    np.testing.assert_allclose(model.velocityLimit, VELOCITY[name], atol=1e-12, rtol=0)
    assert np.all(model.effortLimit > 0)
    for frame in (spec.tip_frame, spec.shaft_frame):
        if frame is not None:
            assert model.existFrame(frame), frame


def test_psm_insertion_is_the_only_prismatic_joint():
    model, _, _ = _model("psm")
    kinds = [model.joints[i].shortname() for i in range(1, model.njoints)]
    assert kinds == ["JointModelRZ"] * 2 + ["JointModelPZ"] + ["JointModelRZ"] * 3


@settings(max_examples=50, deadline=None)
@given(q=_q(_limits(PSM)))
def test_psm_shaft_line_passes_through_rcm_and_points_distally(q):
    t = _frame("psm", q, "shaft_tip")
    p, z = t[:3, 3], t[:3, 2]
    assert np.linalg.norm(np.cross(p, z)) < 1e-9  # distance from the RCM (base origin) to the line
    # The shaft_tip origin sits q3 - (0.4318 - 0.4162) beyond the RCM along z: z is distal, and
    # dot(z, p) > 0 exactly when insertion exceeds 15.6 mm.
    assert z @ p == pytest.approx(q[2] - 0.0156, abs=1e-9)
    h = 1e-4
    q2 = q.copy()
    q2[2] = q[2] - h if q[2] + h > 0.240 else q[2] + h
    dp = _frame("psm", q2, "shaft_tip")[:3, 3] - p
    np.testing.assert_allclose(dp, (q2[2] - q[2]) * z, atol=1e-12)
    # With the wrist straight the tool z axis is along the shaft too.
    q3 = q.copy()
    q3[4:] = 0
    np.testing.assert_allclose(_frame("psm", q3, "tool_tip")[:3, 2], z, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(q=_q(CASES["infant_arm"][1]), dq7=st.floats(-1.0, 1.0))
def test_infant_shaft_geometry_and_forceps_roll(q, dq7):
    base = _frame("infant_arm", q, "shaft_base")
    tip = _frame("infant_arm", q, "shaft_tip")
    np.testing.assert_allclose(_frame("infant_arm", q, "tool_tip"), tip, atol=1e-12)
    axis = tip[:3, 3] - base[:3, 3]
    assert np.linalg.norm(axis) == pytest.approx(0.25, abs=1e-12)
    np.testing.assert_allclose(axis / 0.25, tip[:3, 2], atol=1e-12)  # z distal, along the shaft
    np.testing.assert_allclose(base[:3, 2], tip[:3, 2], atol=1e-12)
    q2 = q.copy()
    q2[6] += dq7
    rolled = _frame("infant_arm", q2, "shaft_tip")
    np.testing.assert_allclose(rolled[:3, 3], tip[:3, 3], atol=1e-12)  # tip point does not move
    np.testing.assert_allclose(rolled[:3, :3], tip[:3, :3] @ _rot(2, dq7)[:3, :3], atol=1e-12)


def test_infant_arm_is_redundant_away_from_singularities():
    model, data, spec = _model("infant_arm")
    q = np.array([0.2, 0.4, 1.0, 0.3, 0.9, 0.2, 0.1])
    jac = pin.computeFrameJacobian(model, data, q, model.getFrameId(spec.tip_frame),
                                   pin.LOCAL_WORLD_ALIGNED)
    assert np.linalg.matrix_rank(jac, tol=1e-6) == 6
    assert np.linalg.norm(np.cross(jac[3:, 5], jac[3:, 6])) > 0.5  # roll axes not collinear


def test_registry():
    assert set(models.MODELS) == {"psm", "mtm_right", "mtm_left", "infant_arm"}
    for name, spec in models.MODELS.items():
        assert spec.name == name and spec.urdf.is_file()
    psm, infant = models.get_spec("psm"), models.get_spec("infant_arm")
    assert (psm.shaft_length, psm.shaft_radius) == (0.4162, 0.004)
    assert (infant.shaft_length, infant.shaft_radius) == (0.25, 0.00175)
    assert models.get_spec("mtm_left").shaft_frame is None
    with pytest.raises(ValueError, match="unknown robot model 'ecm'.*infant_arm.*mtm_left.*psm"):
        models.get_spec("ecm")
    with pytest.raises(ValueError, match="known models"):
        models.load("PSM1")


def test_urdfs_load_without_warnings(capfd):
    for name in models.MODELS:
        models.load(name)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_generator_output_matches_committed_urdfs(tmp_path):
    from controllers.models import generate_urdf

    paths = generate_urdf.write_all(tmp_path)
    assert len(paths) == 4
    for path in paths:
        committed = models.MODELS_DIR / path.name
        assert path.read_text() == committed.read_text(), (
            f"{path.name} is stale: run python -m controllers.models.generate_urdf")


@settings(max_examples=200, deadline=None)
@given(roll=st.floats(-math.pi, math.pi), yaw=st.floats(-math.pi, math.pi),
       pitch=st.one_of(st.floats(-math.pi / 2, math.pi / 2),
                       st.sampled_from([H, -H]),
                       st.floats(-1e-6, 1e-6).map(lambda e: H + e),
                       st.floats(-1e-6, 1e-6).map(lambda e: -H + e)))
def test_rpy_round_trip_including_gimbal_lock(roll, pitch, yaw):
    from controllers.models.generate_urdf import rpy_from_matrix

    r = (_rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll))[:3, :3]
    r2, p2, y2 = rpy_from_matrix(r)
    back = (_rot(2, y2) @ _rot(1, p2) @ _rot(0, r2))[:3, :3]
    np.testing.assert_allclose(back, r, atol=1e-12)
