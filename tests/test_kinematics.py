"""Every kinematic and constraint Jacobian against central finite differences, for every model."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from controllers import constraints as C
from controllers import quaternion as Q
from controllers.kinematics import RobotKinematics

MODELS = ["psm", "infant_arm", "mtm_right", "mtm_left"]
EPS = 1e-6
_KIN = {m: RobotKinematics(m, m) for m in MODELS}


def random_q(k, seed):
    rng = np.random.default_rng(seed)
    lo, hi = k.q_min, k.q_max
    span = hi - lo
    return lo + span * (0.05 + 0.9 * rng.random(k.n))


def state(k, q):
    k.update(q)
    return k.t.copy(), k.r.copy(), k.shaft_p.copy(), k.shaft_u.copy()


@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_jacobians_match_finite_differences(model, seed):
    k = _KIN[model]
    q = random_q(k, seed)
    k.update(q)
    J_t, J_r, J6s = k.J_t.copy(), k.rotation_jacobian(), k.J6_shaft.copy()
    r0 = k.r.copy()
    u0 = k.shaft_u.copy()
    for j in range(k.n):
        dq = np.zeros(k.n)
        dq[j] = EPS
        tp, rp, pp, up = state(k, q + dq)
        tm, rm, pm, um = state(k, q - dq)
        # quaternion sign is arbitrary: align with r0 before differencing
        rp = rp if rp @ r0 > 0 else -rp
        rm = rm if rm @ r0 > 0 else -rm
        assert np.allclose((tp - tm) / (2 * EPS), J_t[:, j], atol=1e-6)
        assert np.allclose((rp - rm) / (2 * EPS), J_r[:, j], atol=1e-6)
        assert np.allclose((pp - pm) / (2 * EPS), J6s[:3, j], atol=1e-6)
        assert np.allclose((up - um) / (2 * EPS), np.cross(J6s[3:, j], u0), atol=1e-6)


def test_rotation_error_jacobian_identity():
    """J_r~ = haminus4(r_d) C4 J_r; the QP uses J_r~^T J_r~ = J_w^T J_w / 4: check it."""
    k = _KIN["infant_arm"]
    rng = np.random.default_rng(3)
    for _ in range(20):
        k.update(random_q(k, int(rng.integers(1 << 30))))
        rd = Q.normalize(rng.normal(size=4))
        Jr = k.rotation_jacobian()
        Jre = Q.haminus4(rd) @ Q.C4 @ Jr
        assert np.allclose(Jre.T @ Jre, k.J_w.T @ k.J_w / 4, atol=1e-12)
        # and d(r* r_d)/dq by finite differences equals J_r~
        q = k.q.copy()
        for j in range(k.n):
            dq = np.zeros(k.n)
            dq[j] = EPS
            _, rp, _, _ = state(k, q + dq)
            _, rm, _, _ = state(k, q - dq)
            k.update(q)
            rp = rp if rp @ k.r > 0 else -rp
            rm = rm if rm @ k.r > 0 else -rm
            fd = (Q.mul(Q.conj(rp), rd) - Q.mul(Q.conj(rm), rd)) / (2 * EPS)
            assert np.allclose(fd, Jre[:, j], atol=1e-6)


# ----------------------------------------------------------------------------- constraint rows
def _two_arms():
    base_l = np.eye(4)
    base_l[:3, 3] = [-0.45, 0.0, 0.0]
    base_r = np.eye(4)
    base_r[:3, :3] = Q.to_matrix(Q.from_axis_angle([0, 0, 1], np.pi))
    base_r[:3, 3] = [0.45, 0.0, 0.0]
    return [RobotKinematics("left", "infant_arm", base_l), RobotKinematics("right", "infant_arm", base_r)]


def _psms():
    out = []
    for name, x, ang in (("left", -0.1, 0.4), ("right", 0.1, -0.4)):
        b = np.eye(4)
        b[:3, :3] = Q.to_matrix(Q.from_axis_angle([0, 1, 0], ang))
        b[:3, 3] = [x, 0.0, 0.15]
        out.append(RobotKinematics(name, "psm", b))
    return out


def _constraints():
    moving_pt = C.WorldPoint([0.01, 0.02, 0.3], velocity=[0.01, -0.02, 0.005])
    moving_line = C.WorldLine([0.0, 0.05, 0.2], [0.3, 0.2, 1.0], lo=-0.2, hi=0.2,
                              velocity=[0.0, 0.01, 0.0], omega=[0.1, -0.2, 0.05])
    plane = C.PointPlane("plane", C.RobotPoint(0), [[0.0, 0.2, 1.0], [1.0, 0.0, 0.0]], [0.05, -0.1])
    plane.plane_velocity = [[0.0, 0.0, 0.01], [0.02, 0.0, 0.0]]
    return [
        plane,
        C.PointPlane("plane_safe", C.RobotPoint(1, "shaft"), [[0.0, 0.0, 1.0]], [0.5], zone=C.SAFE, d_safe=0.1),
        C.PointPoint("tip_tip", C.RobotPoint(0), C.RobotPoint(1), d_safe=0.002),
        C.PointPoint("tip_moving_point", C.RobotPoint(1), moving_pt, zone=C.SAFE, d_safe=0.5),
        C.PointLine("entry_sphere_moving", moving_pt, C.RobotShaft(0), zone=C.SAFE, d_safe=0.002),
        C.PointLine("tip_to_robot_shaft", C.RobotPoint(1), C.RobotShaft(0)),
        C.PointLine("tip_to_moving_line", C.RobotPoint(0), moving_line),
        C.LineLine("shaft_shaft", C.RobotShaft(0), C.RobotShaft(1), d_safe=0.008),
        C.LineLine("shaft_moving_line", C.RobotShaft(1), moving_line),
    ]


def _h(c, dist, k, slack=None):
    """Distance-like function the row is built on, and the row scale sigma (see constraints).
    A segment pair has a row per branch: its h is the branch's own squared distance, read back
    from the row's slack (h - d_safe^2), not the reported (minimum) distance."""
    d = dist[k]
    if isinstance(c, C.PointPlane):
        return d, 1.0
    if isinstance(c, C.LineLine):
        D = slack[k] + c.d_safe ** 2
        return D, 2.0 * max(np.sqrt(D), c.d_safe, C.ROW_SCALE_FLOOR)
    return d * d, 2.0 * max(d, c.d_safe, C.ROW_SCALE_FLOOR)


def _move(cons, dt):
    """Advance every self-moving primitive by dt (first order; the FD step is tiny)."""
    seen = set()
    for c in cons:
        for f in vars(c).values():
            if isinstance(f, C.WorldPoint) and id(f) not in seen:
                seen.add(id(f))
                f.position = f.position + dt * f.velocity
            if isinstance(f, C.WorldLine) and id(f) not in seen:
                seen.add(id(f))
                f.point = f.point + dt * f.velocity
                f.direction = f.direction + dt * np.cross(f.omega, f.direction)
                f.direction /= np.linalg.norm(f.direction)
        if isinstance(c, C.PointPlane):
            c.c = c.c + dt * np.einsum("ij,ij->i", c.N, c.plane_velocity)


@pytest.mark.parametrize("scene", ["infant", "psm"])
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_constraint_rows_predict_distance_rate(scene, seed):
    """With eta_d = 0 each row encodes h_dot = J_h qdot + zeta exactly; compare with the
    numerical derivative of h along a random joint velocity while primitives move."""
    kins = _two_arms() if scene == "infant" else _psms()
    rng = np.random.default_rng(seed)
    qs = [random_q(k, int(rng.integers(1 << 30))) for k in kins]
    qdots = [rng.normal(size=k.n) * 0.3 for k in kins]
    cols = [slice(0, kins[0].n), slice(kins[0].n, kins[0].n + kins[1].n)]
    n = kins[0].n + kins[1].n
    cons = _constraints()
    for c in cons:
        c.eta_d = 0.0
        c.bind(cols)

    def evaluate(sign):
        for k, q, qd in zip(kins, qs, qdots):
            k.update(q + sign * EPS * qd)
        out = []
        for c in cons:
            W = np.zeros((c.rows, n))
            w = np.zeros(c.rows)
            dist = np.zeros(c.rows)
            c.evaluate(kins, W, w, dist)
            out.append((W, w, dist, c.slack.copy()))
        return out

    now = evaluate(0.0)
    _move(cons, EPS)
    plus = evaluate(1.0)
    _move(cons, -2 * EPS)
    minus = evaluate(-1.0)
    _move(cons, EPS)
    qdot = np.concatenate(qdots)
    rows_checked = 0
    for c, (W, w, dist, g), (_, _, dp, gp), (_, _, dm, gm) in zip(cons, now, plus, minus):
        for r in range(c.rows):
            if isinstance(c, C.LineLine) and g[r] >= C.INACTIVE_ROW_BOUND:
                assert not W[r].any()  # no interior pair: the row cannot bind
                continue
            rows_checked += 1
            h, sigma = _h(c, dist, r, g)
            hp, _ = _h(c, dp, r, gp)
            hm, _ = _h(c, dm, r, gm)
            fd_rate = (hp - hm) / (2 * EPS)
            if c.zone == C.RESTRICTED:
                pred = sigma * (w[r] - W[r] @ qdot)
            else:
                pred = sigma * (W[r] @ qdot - w[r])
            assert np.isfinite(pred)
            assert abs(pred - fd_rate) <= 1e-6 + 1e-5 * abs(fd_rate), (c.names[r], pred, fd_rate)
    assert rows_checked >= sum(c.rows for c in cons) - 2  # at most the two interior rows skipped


@pytest.mark.parametrize("zone", [C.RESTRICTED, C.SAFE])
def test_growing_d_safe_tightens_restricted_and_loosens_safe_zones_alike(zone):
    """zeta_safe = zeta - d_safe_dot for every constraint type: planes and squared distances agree."""
    kins = _two_arms()
    for k in kins:
        k.update(random_q(k, 5))
    cols = [slice(0, 7), slice(7, 14)]
    n = 14
    out = {}
    for c in (C.PointPlane("p", C.RobotPoint(0), [[0, 0, 1.0]], [-5.0], zone=zone, d_safe=0.01),
              C.PointPoint("pp", C.RobotPoint(0), C.WorldPoint([0, 0, -5.0]), zone=zone, d_safe=0.01)):
        c.bind(cols)
        vals = []
        for rate in (0.0, 1.0):
            c.d_safe_rate = rate
            W, w, d = np.zeros((1, n)), np.zeros(1), np.zeros(1)
            c.evaluate(kins, W, w, d)
            vals.append(w[0])
        out[c.kind] = vals[1] - vals[0]
    sign = -1.0 if zone == C.RESTRICTED else 1.0
    assert all(np.sign(v) == sign for v in out.values()), out
