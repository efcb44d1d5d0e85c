"""Tests that can catch a wrong Problem (6) (issue 7, section 3).

- The objective (P, f) handed to the solver, against the paper's explicit form built here without
  ``controllers/qp.py`` or ``controllers/quaternion.py`` (own Hamilton product, own haminus4 and C4,
  J_r~ = haminus4(r_d) C4 J_r with J_r from the frame Jacobian, itself checked against finite
  differences of the forward kinematics), for N = 1, 2, 3 robots and both switching branches.
- The joint-limit bounds lb/ub against max(-v_max, eta_d (q_min' - q)) <= qdot <= min(v_max, eta_d
  (q_max' - q)) with eta_d != 1.
- The beta split at beta = 0.8 and 0.3, to a tolerance far below 0.1 mm.
- The drift compensation of the VFI rows: it only ever tightens, by the documented shortfall/dt,
  and never by more than DRIFT_CURVATURE_BOUND |dq|^2 / dt; it is skipped after a jump in q.

Objective convention (worked out from the code and asserted exactly below): OSQP minimises
0.5 x'Px + f'x, and the code's P and f are HALF the Hessian and the gradient at 0 of the paper's
cost sum_i w_i F_i, i.e. 0.5 x'Px + f'x = 0.5 (sum_i w_i F_i(x) - sum_i w_i F_i(0)) for all x:

    P_i = w_i (alpha J_t'J_t + (1 - alpha) J_r~'J_r~ + Lambda^2),
    f_i = w_i eta (alpha J_t' t~ + (1 - alpha) J_r~' r~).
"""
import numpy as np
import pytest

from controllers import constraints as C
from controllers.kinematics import RobotKinematics
from controllers.qp import DRIFT_CURVATURE_BOUND, QPConfig, TeleopQP
from sim_backends.scenes import aim_base, yaw_base
from test_qp import _tip_tip_qp, integrate


# ----------------------------------------------------------------------------- own quaternions
def qmul(a, b):
    """Hamilton product of quaternions (w, x, y, z), written out from i^2 = j^2 = k^2 = ijk = -1."""
    a0, av = a[0], np.asarray(a[1:])
    b0, bv = b[0], np.asarray(b[1:])
    return np.concatenate(([a0 * b0 - av @ bv], a0 * bv + b0 * av + np.cross(av, bv)))


def qconj(a):
    return np.array([a[0], -a[1], -a[2], -a[3]])


def haminus(b):
    """The 4x4 matrix M with M vec4(a) = vec4(a b), built column by column from qmul."""
    return np.column_stack([qmul(e, b) for e in np.eye(4)])


CONJ = np.diag([1.0, -1.0, -1.0, -1.0])  # vec4(a*) = CONJ vec4(a)


def rotation_jacobian(k):
    """J_r (4 x n), d vec4(r)/dt = J_r qdot, from r_dot = 0.5 omega r (omega in the world frame,
    the angular rows of the LOCAL_WORLD_ALIGNED frame Jacobian)."""
    return np.column_stack([0.5 * qmul(np.concatenate(([0.0], k.J6[3:, j])), k.r) for j in range(k.n)])


def switching_error(r, r_d):
    """The paper's r~ = r* r_d - 1 if ||r* r_d - 1|| < ||r* r_d + 1||, else r* r_d + 1."""
    e = qmul(qconj(r), r_d)
    one = np.array([1.0, 0.0, 0.0, 0.0])
    return e - one if np.linalg.norm(e - one) < np.linalg.norm(e + one) else e + one


def random_unit_quaternion(rng):
    v = rng.normal(size=4)
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------- robots
def _robots(n_robots):
    """(model, base) per robot: one infant arm; two infant arms; PSM, infant arm, PSM (block
    sizes 6, 7, 6, so a wrong column offset shows)."""
    if n_robots == 1:
        return [("infant_arm", yaw_base([-0.4, 0.0, 0.0], 0.0))]
    if n_robots == 2:
        return [("infant_arm", yaw_base([-0.4, 0.0, 0.0], 0.0)), ("infant_arm", yaw_base([0.4, 0.0, 0.0], np.pi))]
    return [("psm", aim_base([-0.1, 0.0, 0.1], [0.0, 0.0, 0.0])),
            ("infant_arm", yaw_base([0.0, -0.4, 0.0], 0.5 * np.pi)),
            ("psm", aim_base([0.1, 0.0, 0.1], [0.0, 0.0, 0.0]))]


def test_reference_jacobians_match_finite_differences():
    """The test's own J_t and J_r (used for the reference objective below) are what they claim:
    central differences of the forward kinematics, for both models. Protects the reference
    against a convention error (frame, quaternion order, factor 1/2) it could share with the code."""
    rng = np.random.default_rng(3)
    for model, base in _robots(3)[:2]:
        k = RobotKinematics("k", model, base)
        for _ in range(5):
            q = k.q_min + (k.q_max - k.q_min) * rng.uniform(0.1, 0.9, k.n)
            k.update(q)
            Jr = rotation_jacobian(k)
            h = 1e-6
            for j in range(k.n):
                dq = np.zeros(k.n)
                dq[j] = h
                tp, rp = k.forward(q + dq)
                tm, rm = k.forward(q - dq)
                rp = rp if rp @ k.r > 0 else -rp
                rm = rm if rm @ k.r > 0 else -rm
                assert np.allclose((tp - tm) / (2 * h), k.J6[:3, j], atol=1e-7)
                assert np.allclose((rp - rm) / (2 * h), Jr[:, j], atol=1e-7)
    # and the own product/haminus agree with each other and with the definition of r~'s Jacobian
    a, b = random_unit_quaternion(rng), random_unit_quaternion(rng)
    assert np.allclose(haminus(b) @ a, qmul(a, b), atol=1e-15)
    assert np.allclose(qmul(np.array([0.0, 1, 0, 0]), np.array([0.0, 0, 1, 0])), [0, 0, 0, 1])  # i j = k


def _paper_problem(kins, qs, t_d, r_d, alpha, eta, lambdas, weights):
    """Hessian H and gradient g at qdot = 0 of sum_i w_i F_i, and a function evaluating the cost
    itself (with the norms, not expanded), all straight from Problem (6)."""
    sizes = [k.n for k in kins]
    off = np.cumsum([0] + sizes)
    n = int(off[-1])
    H, g = np.zeros((n, n)), np.zeros(n)
    terms = []
    for i, k in enumerate(kins):
        k.update(qs[i])
        s = slice(int(off[i]), int(off[i + 1]))
        Jt = k.J6[:3]
        Jrt = haminus(r_d[i]) @ CONJ @ rotation_jacobian(k)   # J_r~ = haminus4(r_d) C4 J_r
        tt = k.t - t_d[i]
        rt = switching_error(k.r, r_d[i])
        L = np.diag(lambdas[i])
        wi = weights[i]
        H[s, s] = 2.0 * wi * (alpha * Jt.T @ Jt + (1.0 - alpha) * Jrt.T @ Jrt + L.T @ L)
        g[s] = 2.0 * wi * eta * (alpha * Jt.T @ tt + (1.0 - alpha) * Jrt.T @ rt)
        terms.append((s, wi, Jt, Jrt, tt, rt, L))

    def cost(x):
        return sum(wi * (alpha * np.sum((Jt @ x[s] + eta * tt) ** 2)
                         + (1.0 - alpha) * np.sum((Jrt @ x[s] + eta * rt) ** 2)
                         + np.sum((L @ x[s]) ** 2))
                   for s, wi, Jt, Jrt, tt, rt, L in terms)
    return H, g, cost


@pytest.mark.parametrize("hemisphere", ["same", "opposite"])
@pytest.mark.parametrize("n_robots", [1, 2, 3])
def test_cost_matches_the_papers_explicit_form(n_robots, hemisphere):
    """P and f of the assembled QP equal half the Hessian and gradient of sum_i w_i F_i built from
    the paper (explicit J_r~ = haminus4(r_d) C4 J_r, switching r~), to 1e-12 relative, with random
    alpha, beta (or per-robot weights for N = 3), per-joint Lambda and eta. Also the joint-limit
    bounds against max(-v_max, eta_d (q_min' - q)) <= qdot <= min(v_max, eta_d (q_max' - q)) with
    eta_d != 1. Protects against: a rotation weight of (1 - alpha) instead of (1 - alpha)/4 (the
    J_r~'J_r~ = J_w'J_w/4 shortcut), Lambda^2 not multiplied by the robot weight, the robot weight
    squared, beta and 1 - beta swapped, a wrong switching branch or sign of r~, a wrong common
    factor, a wrong column offset between robots, and the joint-limit eta_d ignored."""
    rng = np.random.default_rng(100 + 10 * n_robots + (hemisphere == "opposite"))
    specs = _robots(n_robots)
    for trial in range(4):
        kins = [RobotKinematics(f"r{i}", m, b) for i, (m, b) in enumerate(specs)]
        ref = [RobotKinematics(f"r{i}", m, b) for i, (m, b) in enumerate(specs)]  # for the reference
        alpha = rng.uniform(0.05, 0.95)
        eta = rng.uniform(0.5, 100.0)
        beta = rng.choice([rng.uniform(0.05, 0.4), rng.uniform(0.6, 0.95)])
        lambdas = [rng.uniform(0.05, 0.6, k.n) for k in kins]
        weights_cfg = list(rng.uniform(0.1, 1.0, 3)) if n_robots == 3 else None
        weights = {1: [1.0], 2: [beta, 1.0 - beta], 3: weights_cfg}[n_robots]
        jl_eta = rng.uniform(2.0, 6.0, n_robots)
        margin = 0.01
        cons = [C.JointLimits(f"jl{i}", i, eta_d=float(jl_eta[i]), margin=margin) for i in range(n_robots)]
        cfg = QPConfig(alpha=alpha, beta=beta, eta=eta, weights=weights_cfg,
                       lambdas=[list(l) for l in lambdas])
        qp = TeleopQP(kins, cons, cfg)
        qs, t_d, r_d = [], [], []
        for k in ref:
            lo, hi = k.q_min + margin, k.q_max - margin
            q = lo + (hi - lo) * rng.uniform(0.1, 0.9, k.n)
            # two joints close to a limit, where eta_d (limit - q) is below v_max
            j_lo, j_hi = rng.choice(k.n, 2, replace=False)
            q[j_lo] = lo[j_lo] + rng.uniform(0.02, 0.15) * k.v_max[j_lo]
            q[j_hi] = hi[j_hi] - rng.uniform(0.02, 0.15) * k.v_max[j_hi]
            k.update(q)
            qs.append(q)
            t_d.append(k.t + rng.normal(0.0, 0.02, 3))
            rd = random_unit_quaternion(rng)
            while not 0.1 < abs(rd @ k.r) < 0.95:  # well away from the switch and from r itself
                rd = random_unit_quaternion(rng)
            same = rd @ k.r > 0
            rd = rd if same == (hemisphere == "same") else -rd
            r_d.append(rd)
        qp.step([q.copy() for q in qs], [t.copy() for t in t_d], [r.copy() for r in r_d])
        P, f, W, w, lb, ub = qp.dense_problem()

        H, g, cost = _paper_problem(ref, qs, t_d, r_d, alpha, eta, lambdas, weights)
        # the branch under test is the one the reference took
        for k, rd in zip(ref, r_d):
            rt = switching_error(k.r, rd)
            e = qmul(qconj(k.r), rd)
            assert np.allclose(rt, e - [1, 0, 0, 0] if hemisphere == "same" else e + [1, 0, 0, 0])
        assert np.linalg.norm(P - 0.5 * H) <= 1e-12 * np.linalg.norm(H)
        assert np.linalg.norm(f - 0.5 * g) <= 1e-12 * np.linalg.norm(g)
        # the same statement on the cost itself: 0.5 x'Px + f'x = 0.5 (F(x) - F(0))
        for _ in range(3):
            x = rng.normal(size=len(f))
            lhs = 0.5 * x @ P @ x + f @ x
            assert abs(lhs - 0.5 * (cost(x) - cost(np.zeros(len(f))))) <= 1e-11 * (abs(lhs) + cost(x))

        # joint-limit bounds, with the margin and eta_d of each robot's JointLimits
        off = np.cumsum([0] + [k.n for k in ref])
        for i, k in enumerate(ref):
            s = slice(int(off[i]), int(off[i + 1]))
            lo = np.maximum(-k.v_max, jl_eta[i] * (k.q_min + margin - qs[i]))
            hi = np.minimum(k.v_max, jl_eta[i] * (k.q_max - margin - qs[i]))
            assert np.allclose(lb[s], lo, rtol=1e-12, atol=1e-15)
            assert np.allclose(ub[s], hi, rtol=1e-12, atol=1e-15)
            # the scenario is one where eta_d matters: with eta_d = 1 the bounds would differ
            lo1 = np.maximum(-k.v_max, k.q_min + margin - qs[i])
            hi1 = np.minimum(k.v_max, k.q_max - margin - qs[i])
            assert np.abs(lo - lo1).max() > 1e-3 and np.abs(hi - hi1).max() > 1e-3


# ----------------------------------------------------------------------------- beta split
# Measured on the tip-tip set-up after 3000 steps (beta = 0.1 .. 0.9): the left arm's share
# e_left / (e_left + e_right) equals 1 - beta to 4e-12 to 9e-12; the total is 10.019 mm, because the
# margin (2e-5 m/s) keeps the tips margin/eta_d = 0.02 mm inside the 30 mm boundary (reached with
# eta_d = 1/s time constant); so each arm is within 0.0152 mm of (1 - beta) 10 mm and beta 10 mm.
@pytest.mark.parametrize("beta", [0.8, 0.3])
def test_beta_split_at_other_betas(beta):
    """Two infant arms whose tips must jointly give up 10 mm: the left arm takes (1 - beta) 10 mm
    and the right arm beta 10 mm. The share is checked to 1e-6 (10 nm of the 10 mm) and each arm
    to 0.025 mm, so a 0.1 mm error in either fails, and so do beta and 1 - beta swapped and a
    squared robot weight (split 1:16 instead of 1:4 at beta = 0.8). Not sensitive to Lambda: at the
    resting point qdot = 0, so the damping does not enter the split (the cost test covers it)."""
    qp, sc = _tip_tip_qp(beta)
    t0, r0 = sc.home_targets()
    td = [t0[0] + [0.005, 0.0, 0.0], t0[1] - [0.005, 0.0, 0.0]]
    qs = [q.copy() for q in sc.q0]
    for _ in range(3000):
        res = qp.step(qs, td, r0)
        assert res.ok, res.status
        qs = integrate(qp, qs, res.qdot)
    res = qp.step(qs, td, r0)
    e = res.translation_error * 1e3  # mm
    total = e.sum()
    margin_mm = qp.config.margin / 1.0 * 1e3  # boundary offset margin/eta_d (eta_d = 1/s there), mm
    assert 10.0 - 1e-3 <= total <= 10.0 + margin_mm + 1e-3
    assert abs(e[0] / total - (1.0 - beta)) < 1e-6
    assert abs(e[0] - (1.0 - beta) * 10.0) < 0.025
    assert abs(e[1] - beta * 10.0) < 0.025


# ----------------------------------------------------------------------------- drift compensation
def _plane_qp(drift_compensation, half=0.05):
    """One infant arm, its tip inside a 6-plane cube of half-size ``half`` around its start (planes:
    signed distance, row scale 1), eta_d = 2/s, no joint limits. Opposite planes have slack
    curvatures of opposite sign along any step, so every step has rows whose slack ends above its
    linear prediction and rows that end below it."""
    k = RobotKinematics("arm", "infant_arm", yaw_base([-0.4, 0.0, 0.0], 0.0))
    q0 = np.array([0.358, 1.009, 1.951, -1.984, 1.627, -0.033, -0.449])
    k.update(q0)
    N = np.vstack([np.eye(3), -np.eye(3)])
    c = np.concatenate([k.t - half, -(k.t + half)])
    plane = C.PointPlane("cube", C.RobotPoint(0), N, c, d_safe=0.001, eta_d=2.0)
    cfg = QPConfig(alpha=0.99, eta=20.0, lambdas=[[0.01] * 7], drift_compensation=drift_compensation)
    return TeleopQP([k], [plane], cfg), plane, q0, k.t.copy(), k.r.copy()


def _shortfall(prev, now, dq):
    """Independent shortfall of a plane row's slack g = d - d_safe below its first-order prediction
    g_prev + J_g dq (J_g = -W_prev for a restricted plane row, static planes): (prediction - actual)."""
    (d0, W0, ds), (d1, _, _) = prev, now
    return (d0 - ds) - W0 @ dq - (d1 - ds)


def test_drift_compensation_only_tightens_by_the_shortfall():
    """Along a curved joint path at about 0.8 v_max (each step far below the jump threshold), the
    compensated w never exceeds the plain VFI w of a twin QP without compensation, and is lower by
    exactly shortfall/dt where the slack fell below its linear prediction, unchanged where it ended
    above. Protects against losing the >= 0 clamp (the compensation would loosen hard rows by
    |shortfall|/dt on the planes that curve the other way) and against a wrong sign or scale of the
    tightening."""
    qp, _, q0, t, r = _plane_qp(True)
    ref, _, _, _, _ = _plane_qp(False)
    v_max = qp.kins[0].v_max
    dt = qp.config.dt
    rng = np.random.default_rng(5)
    freq = rng.uniform(1.0, 3.0, 7)
    phase = rng.uniform(0, 2 * np.pi, 7)
    amp = 0.8 * v_max / (2 * np.pi * freq)       # peak speed 0.8 v_max per joint
    prev = None
    loosening_seen = tightened = 0
    for step in range(600):
        q = q0 + amp * np.sin(2 * np.pi * freq * (step * dt) + phase)
        qp.step([q], [t], [r])
        ref.step([q], [t], [r])
        assert np.array_equal(qp.W, ref.W) and np.array_equal(qp.dist, ref.dist)
        tighten = ref.w - qp.w
        assert np.all(tighten >= 0.0), tighten.min()  # only ever tightens
        now = (qp.dist.copy(), ref.W.copy(), qp.d_safe.copy())
        if prev is not None:
            dq = q - q_prev
            s = _shortfall(prev, now, dq)
            cap = DRIFT_CURVATURE_BOUND * float(dq @ dq)
            assert np.all(s < cap)                     # smooth motion: the cap does not bind here
            expected = np.maximum(s, 0.0) / dt
            assert np.allclose(tighten, expected, rtol=1e-6, atol=1e-11)
            loosening_seen += int((s < -1e-9).sum())  # an unclamped compensation would loosen these
            tightened += int((s > 1e-9).sum())
        prev, q_prev = now, q
    assert loosening_seen > 500 and tightened > 500


def test_drift_compensation_is_capped_and_skipped_after_a_jump():
    """A plane jumps 2 mm towards the tip (unannounced: a tracking update, like a distance kink)
    while the joints take a step just under the jump threshold (1.5 periods at full speed): the
    row's shortfall is 2 mm, far above DRIFT_CURVATURE_BOUND |dq|^2, and the tightening is exactly
    that cap / dt, no more. Just over the threshold no compensation is applied at all.
    Protects against losing the cap (the row would be tightened by shortfall/dt = 2 m/s here)."""
    for factor, expect_capped in ((0.95, True), (1.05, False)):
        qp, plane, q0, t, r = _plane_qp(True)
        ref, plane_ref, _, _, _ = _plane_qp(False)
        dt = qp.config.dt
        v_max = qp.kins[0].v_max
        jump2 = (1.5 * dt) ** 2 * float(v_max @ v_max)
        qp.step([q0], [t], [r])
        ref.step([q0], [t], [r])
        prev = (qp.dist.copy(), ref.W.copy(), qp.d_safe.copy())
        direction = np.random.default_rng(9).normal(size=7)
        dq = direction / np.linalg.norm(direction) * np.sqrt(factor * jump2)
        for p in (plane, plane_ref):  # the +x wall (row 0, normal +x) moves 2 mm towards the tip
            p.c = p.c.copy()
            p.c[0] += 0.002
        qp.step([q0 + dq], [t], [r])
        ref.step([q0 + dq], [t], [r])
        tighten = ref.w - qp.w
        assert np.all(tighten >= 0.0)
        if not expect_capped:
            assert np.all(tighten == 0.0)  # a jump (re-enable), not a step: no compensation
            continue
        s = _shortfall(prev, (qp.dist.copy(), ref.W, qp.d_safe), dq)
        cap = DRIFT_CURVATURE_BOUND * float(dq @ dq)
        assert s[0] > 0.0019 and cap < 0.2 * s[0]    # the jumped wall: shortfall far above the cap
        assert np.isclose(tighten[0], cap / dt, rtol=1e-9)
        assert np.all(tighten <= cap / dt * (1 + 1e-9))
        assert np.allclose(tighten[1:], np.clip(s[1:], 0.0, cap) / dt, rtol=1e-6, atol=1e-11)
