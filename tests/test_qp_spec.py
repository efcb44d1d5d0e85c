"""The specification of the QP that the control step hands to its solver (issue 14).

``reference_problem`` below builds P, q, A, l, u of Problem (6) the plain way, dense, straight
from the paper and from what the constraint classes document: its own pinocchio calls for every
frame, its own quaternion algebra (``test_qp_cost``), one VFI row at a time in the unified form
(h, J_h, zeta, h_safe, row scale), the drift compensation written out, the joint-limit and velocity
bounds and the margin. It is slow and meant to be read. The production assembly (``TeleopQP.step``)
is fast and may be structured any way; these tests capture what it actually passes to OSQP (the
sparsity patterns given at setup and the data arrays of every ``update``) and compare the dense
matrices with the reference to 1e-12 (relative, per entry) on random configurations of the infant,
dVRK and three-PSM workcells and of a scene with every primitive kind, moving features and a
growing d_safe: inside and beyond the joint limits, and along teleoperation paths that press
walls, entry spheres and shafts (contact-rich), with the drift compensation active.

The segment-segment branches themselves (closest-point parameters) come from
``controllers.geometry.segment_branches``, which ``test_shaft_shaft`` checks against exact
references; everything built on them here is the reference's own.
"""
from dataclasses import replace

import numpy as np
import osqp
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from controllers import constraints as C
from controllers import geometry
from controllers.kinematics import RobotKinematics
from controllers.qp import DRIFT_CURVATURE_BOUND, JUMP_PERIODS, OSQP_INFTY, QPConfig, TeleopQP
from sim_backends.scenes import Scene, aim_base, dvrk_scene, infant_scene, shipped_scene, yaw_base
from test_qp_cost import CONJ, haminus, qmul, switching_error

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


# ----------------------------------------------------------------------------- reference kinematics
class Frames:
    """One robot at q, from pinocchio directly: tip (t, r, J) and shaft (p, u, Js) in the world."""

    def __init__(self, k: RobotKinematics, q: np.ndarray):
        model, data = k.model, k.model.createData()
        q = np.array(q, dtype=float)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        pin.computeJointJacobians(model, data, q)
        tip, shaft = data.oMf[k.tip_id], data.oMf[k.shaft_id]
        self.n = k.n
        self.t = np.array(tip.translation)
        x, y, z, w = Rotation.from_matrix(np.array(tip.rotation)).as_quat()
        self.r = np.array([w, x, y, z])   # either hemisphere: P and q do not depend on it
        self.J = np.array(pin.getFrameJacobian(model, data, k.tip_id, LWA))
        self.p = np.array(shaft.translation)
        self.u = np.array(shaft.rotation)[:, 2]
        self.Js = np.array(pin.getFrameJacobian(model, data, k.shaft_id, LWA))
        self.length = k.shaft_length

    def point(self, frame: str):
        """Position and linear Jacobian (3 x n) of a robot point feature."""
        return (self.t, self.J[:3]) if frame == "tip" else (self.p, self.Js[:3])


# ----------------------------------------------------------------------------- reference rows
def _embed(n, cols, parts):
    """A row over all n joints from (robot, 1 x n_robot row) parts."""
    row = np.zeros(n)
    for robot, part in parts:
        row[cols[robot]] += part
    return row


def _point_feature(F, f):
    """(x, J over the robot or None, robot or None, velocity) of a point feature."""
    if isinstance(f, C.RobotPoint):
        x, J = F[f.robot].point(f.frame)
        return x, J, f.robot, np.zeros(3)
    return f.position, None, None, f.velocity


def _line_feature(F, f):
    """(p, u, lo, hi, Jt, Jw, robot, velocity, omega) of a line or segment feature."""
    if isinstance(f, C.RobotShaft):
        fr = F[f.robot]
        return fr.p, fr.u, -fr.length, 0.0, fr.Js[:3], fr.Js[3:], f.robot, np.zeros(3), np.zeros(3)
    return f.point, f.direction, f.lo, f.hi, None, None, None, f.velocity, f.omega


def reference_rows(c, F, n, cols):
    """Every row of constraint ``c`` as a dict: h, h_safe, J_h (n,), zeta, h_safe_dot, scale,
    reported distance, whether the drift compensation applies; None for a row that cannot bind.

    h_dot = J_h qdot + zeta. Planes: h = n.x - c (signed, m), row scale 1. Otherwise h = D, the
    squared distance, h_safe = d_safe^2 and scale 2 max(d, d_safe, ROW_SCALE_FLOOR)."""
    ds = c.d_safe
    sq = dict(h_safe=ds * ds, h_safe_dot=2.0 * ds * c.d_safe_rate)

    def squared(D, Jh, zeta, dist=None):
        d = np.sqrt(max(D, 0.0))
        return dict(h=D, J=Jh, zeta=zeta, scale=2.0 * max(d, ds, C.ROW_SCALE_FLOOR),
                    dist=d if dist is None else dist, smooth=True, **sq)

    if isinstance(c, C.PointPlane):
        x, J, robot, _ = _point_feature(F, c.point)
        rows = []
        for nrm, off, v in zip(c.N, c.c, c.plane_velocity):
            d = float(nrm @ x - off)
            rows.append(dict(h=d, h_safe=ds, J=_embed(n, cols, [(robot, nrm @ J)]), zeta=-float(nrm @ v),
                             h_safe_dot=c.d_safe_rate, scale=1.0, dist=d, smooth=True))
        return rows
    if isinstance(c, C.PointPoint):
        xa, Ja, ra, _ = _point_feature(F, c.a)
        xb, Jb, rb, vb = _point_feature(F, c.b)
        delta = xa - xb
        parts = [(ra, 2.0 * delta @ Ja)] + ([(rb, -2.0 * delta @ Jb)] if Jb is not None else [])
        return [squared(float(delta @ delta), _embed(n, cols, parts), -2.0 * float(delta @ vb))]
    if isinstance(c, C.PointLine):
        x, Jx, rx, vx = _point_feature(F, c.point)
        p, u, _, _, Jt, Jw, rl, vl, wl = _line_feature(F, c.line)
        # D = |w|^2, w = v - (v.u) u, v = x - p: dD/dx = 2w, dD/dp = -2w, dD/du = -2 (v.u) w, and
        # du/dt = omega x u, so g_u . du/dt = omega . (u x g_u)
        v = x - p
        wv = v - (v @ u) * u
        g_x, g_u = 2.0 * wv, -2.0 * (v @ u) * wv
        parts = []
        zeta = 0.0
        if Jx is not None:
            parts.append((rx, g_x @ Jx))
        else:
            zeta += float(g_x @ vx)
        if Jt is not None:
            parts.append((rl, -g_x @ Jt + np.cross(u, g_u) @ Jw))
        else:
            zeta += float(-g_x @ vl + g_u @ np.cross(wl, u))
        return [squared(float(wv @ wv), _embed(n, cols, parts), zeta)]
    if isinstance(c, C.LineLine):
        p1, u1, lo1, hi1, Jt1, Jw1, r1, v1, w1 = _line_feature(F, c.a)
        p2, u2, lo2, hi2, Jt2, Jw2, r2, v2, w2 = _line_feature(F, c.b)
        branches = geometry.segment_branches(p1, u1, lo1, hi1, p2, u2, lo2, hi2)
        dist = np.sqrt(min(D for _, _, D in branches))
        rows = []
        for r, (s, t, D) in enumerate(branches):
            if not np.isfinite(D):
                rows.append(None)
                continue
            # envelope theorem: dD = g.(dp1 + s du1) - g.(dp2 + t du2), g = 2 delta
            g = 2.0 * (p1 + s * u1 - p2 - t * u2)
            parts, zeta = [], 0.0
            if Jt1 is not None:
                parts.append((r1, g @ Jt1 + s * np.cross(u1, g) @ Jw1))
            else:
                zeta += float(g @ v1 + s * g @ np.cross(w1, u1))
            if Jt2 is not None:
                parts.append((r2, -g @ Jt2 - t * np.cross(u2, g) @ Jw2))
            else:
                zeta -= float(g @ v2 + t * g @ np.cross(w2, u2))
            row = squared(D, _embed(n, cols, parts), zeta, dist=dist)
            row["smooth"] = r != 0   # the interior branch appears and disappears: not compensated
            rows.append(row)
        return rows
    raise AssertionError(type(c))


def reference_vfi(constraints, F, n, cols):
    """W, w (plain VFI, before the drift compensation and the margin), per-row slack g, scale,
    reported distance and drift mask, from the unified form of paper Eqs. (2)-(5):

    restricted (stay out): -J_h/s qdot <= (eta_d (h - h_safe) + zeta_safe)/s,  g = h - h_safe
    safe (stay in):         J_h/s qdot <= (eta_d (h_safe - h) - zeta_safe)/s,  g = h_safe - h
    zeta_safe = zeta - h_safe_dot; a row that cannot bind is 0 qdot <= INACTIVE_ROW_BOUND."""
    W, w, g, sigma, dist, smooth = [], [], [], [], [], []
    for c in constraints:
        rows = reference_rows(c, F, n, cols)
        reported = [r for r in rows if r is not None]
        for row in rows:
            if row is None:
                W.append(np.zeros(n))
                w.append(C.INACTIVE_ROW_BOUND)
                g.append(C.INACTIVE_ROW_BOUND)
                sigma.append(1.0)
                dist.append(reported[0]["dist"])
                smooth.append(False)
                continue
            s = row["scale"]
            zeta_safe = row["zeta"] - row["h_safe_dot"]
            if c.zone == C.RESTRICTED:
                W.append(-row["J"] / s)
                w.append((c.eta_d * (row["h"] - row["h_safe"]) + zeta_safe) / s)
                g.append(row["h"] - row["h_safe"])
            else:
                W.append(row["J"] / s)
                w.append((c.eta_d * (row["h_safe"] - row["h"]) - zeta_safe) / s)
                g.append(row["h_safe"] - row["h"])
            sigma.append(s)
            dist.append(row["dist"])
            smooth.append(row["smooth"])
    return (np.array(W, dtype=float).reshape(len(W), n), np.array(w, dtype=float), np.array(g, dtype=float),
            np.array(sigma, dtype=float), np.array(dist, dtype=float), np.array(smooth, dtype=bool))


def reference_problem(qp: TeleopQP, qs, t_d, r_d, prev=None):
    """(P, q, A, l, u) of Problem (6) as OSQP should see it at joint positions ``qs``, with the
    reported row distances. ``prev`` is the previous call's (qs, reference_vfi) for the drift
    compensation (None: the first step, no compensation)."""
    cfg, kins = qp.config, qp.kins
    sizes = [k.n for k in kins]
    off = np.cumsum([0] + sizes)
    cols = [slice(int(off[i]), int(off[i + 1])) for i in range(len(kins))]
    n = int(off[-1])
    F = [Frames(k, q) for k, q in zip(kins, qs)]
    N = len(kins)
    weights = (list(cfg.weights) if cfg.weights is not None else [1.0] if N == 1
               else [cfg.beta, 1.0 - cfg.beta] if N == 2 else [1.0 / N] * N)
    lambdas = cfg.lambdas or [[0.0] * s for s in sizes]
    # objective: 0.5 x'Px + q'x = 0.5 (sum_i w_i F_i(x) - const), see test_qp_cost
    P, qv = np.zeros((n, n)), np.zeros(n)
    a, eta = cfg.alpha, cfg.eta
    for i, fr in enumerate(F):
        Jt = fr.J[:3]
        Jr = np.column_stack([0.5 * qmul(np.concatenate(([0.0], fr.J[3:, j])), fr.r) for j in range(fr.n)])
        Jrt = haminus(r_d[i]) @ CONJ @ Jr            # J_r~ = haminus4(r_d) C4 J_r
        tt = fr.t - t_d[i]
        rt = switching_error(fr.r, r_d[i])
        L2 = np.diag(np.asarray(lambdas[i], float) ** 2)
        s = cols[i]
        P[s, s] = weights[i] * (a * Jt.T @ Jt + (1.0 - a) * Jrt.T @ Jrt + L2)
        qv[s] = weights[i] * eta * (a * Jt.T @ tt + (1.0 - a) * Jrt.T @ rt)
    vfi_constraints = qp.constraints
    W, w_plain, g, sigma, dist, smooth = reference_vfi(vfi_constraints, F, n, cols)
    w = w_plain.copy()
    qall = np.concatenate([np.asarray(q, float) for q in qs])
    eta_d = np.array([c.eta_d for c in vfi_constraints for _ in range(c.rows)])
    if cfg.drift_compensation and prev is not None and len(w):
        # the slack g should follow its first-order prediction g' + sigma' (dt w' - W' dq) - dt eta_d g';
        # a shortfall (clamped at 0, capped at DRIFT_CURVATURE_BOUND |dq|^2) tightens the row by
        # shortfall / (sigma dt); no compensation across a jump of more than JUMP_PERIODS periods
        q_prev, (W0, w0, g0, s0, _, _) = prev
        dq = qall - q_prev
        v_max = np.concatenate([k.v_max for k in kins])
        if dq @ dq <= (JUMP_PERIODS * cfg.dt) ** 2 * (v_max @ v_max):
            predicted = g0 + s0 * (cfg.dt * w0 - W0 @ dq) - cfg.dt * eta_d * g0
            short = np.clip(predicted - g, 0.0, DRIFT_CURVATURE_BOUND * (dq @ dq))
            w -= np.where(smooth, short, 0.0) / sigma / cfg.dt
    # joint limits (with their margin and eta_d) and velocity limits as bounds on qdot
    lo, hi, jl_eta = np.full(n, -1e9), np.full(n, 1e9), np.ones(n)
    for jl in qp.joint_limits:
        k, s = kins[jl.robot], cols[jl.robot]
        lo[s], hi[s], jl_eta[s] = k.q_min + jl.margin, k.q_max - jl.margin, jl.eta_d
    v_max = np.concatenate([k.v_max for k in kins])
    lb = np.minimum(np.maximum(jl_eta * (lo - qall), -v_max), v_max)
    ub = np.maximum(np.minimum(jl_eta * (hi - qall), v_max), -v_max)
    # the solver sees every bound tightened by the margin; a box narrower than 2 margin is its middle
    m = len(w)
    A = np.vstack([W, np.eye(n)])
    u = np.concatenate([w - cfg.margin, ub - cfg.margin])
    l = np.concatenate([np.full(m, -OSQP_INFTY), lb + cfg.margin])
    crossed = l[m:] > u[m:]
    mid = 0.5 * (lb + ub)
    u[m:][crossed], l[m:][crossed] = mid[crossed], mid[crossed]
    return (P, qv, A, l, u), dist, (qall, (W, w_plain, g, sigma, dist, smooth))


# ----------------------------------------------------------------------------- capture
class _Recorder:
    """Stands in for the OSQP extension object: records every update, forwards everything."""

    def __init__(self, ext):
        self._inner = ext
        self.vec = self.mat = None

    def update_data_vec(self, q=None, l=None, u=None):
        self.vec = (np.array(q), np.array(l), np.array(u))
        return self._inner.update_data_vec(q=q, l=l, u=u)

    def update_data_mat(self, P_x=None, P_i=None, A_x=None, A_i=None):
        self.mat = (np.array(P_x), np.array(A_x))
        return self._inner.update_data_mat(P_x=P_x, P_i=P_i, A_x=A_x, A_i=A_i)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def captured_qp(scene: Scene, monkeypatch) -> tuple[TeleopQP, dict]:
    """The scene's QP with OSQP's setup patterns recorded and every numeric update captured. The
    fallback streak is off so that OSQP sees every step (it does not change the assembly)."""
    patterns = {}
    real_setup = osqp.OSQP.setup

    def setup(self, P, q, A, l, u, **kw):
        patterns["P"], patterns["A"] = P.copy(), A.copy()
        return real_setup(self, P, q, A, l, u, **kw)

    monkeypatch.setattr(osqp.OSQP, "setup", setup)
    scene.config = replace(scene.config, fallback_cycles=0)
    qp = scene.make_qp()
    monkeypatch.setattr(osqp.OSQP, "setup", real_setup)
    assert qp._ext is not None, "the fast OSQP path is expected"
    qp._ext = _Recorder(qp._ext)
    return qp, patterns


def _dense(pattern, data, symmetric_upper=False):
    M = pattern.copy()
    assert len(data) == M.nnz
    M.data = np.array(data, dtype=float)
    D = M.toarray()
    if symmetric_upper:
        assert not np.tril(D, -1).any()
        D = D + np.triu(D, 1).T
    return D


def assert_close(name, got, ref, rtol=1e-12):
    err = np.abs(np.asarray(got) - np.asarray(ref))
    bound = rtol * (1.0 + np.abs(ref))
    i = np.unravel_index(np.argmax(err - bound), np.shape(err)) if np.size(err) else ()
    assert np.all(err <= bound), f"{name}: entry {i} is {np.asarray(got)[i]!r}, reference {np.asarray(ref)[i]!r}"


def check_step(qp, patterns, qs, td, rd, prev):
    """One production step against the reference; returns the reference state for the next step."""
    rec = qp._ext
    rec.vec = rec.mat = None
    res = qp.step([q.copy() for q in qs], [t.copy() for t in td], [r.copy() for r in rd])
    assert rec.vec is not None and rec.mat is not None, "the step did not reach OSQP"
    (P, qv, A, l, u), dist, state = reference_problem(qp, qs, td, rd, prev)
    Px, Ax = rec.mat
    q_got, l_got, u_got = rec.vec
    assert_close("P", _dense(patterns["P"], Px, symmetric_upper=True), P)
    assert_close("q", q_got, qv)
    assert_close("A", _dense(patterns["A"], Ax), A)
    assert_close("l", l_got, l)
    assert_close("u", u_got, u)
    assert_close("distance", [c["distance"] for c in qp.diagnostics(res)["constraints"]], dist)
    return state, (P, qv, A, l, u), res


# ----------------------------------------------------------------------------- scenes
def mixed_scene() -> Scene:
    """A PSM and an infant arm (block sizes 6 and 7) with every primitive kind and zone: moving
    planes (restricted and safe), robot-robot and robot-world point-point, a tip against a moving,
    rotating world line, a tip against the other robot's shaft, an entry sphere with a moving
    centre and a growing radius, shaft-shaft, shaft against a moving world segment, joint limits
    on one robot only (the other has the velocity bounds alone)."""
    kins = [RobotKinematics("psm", "psm", aim_base([-0.1, 0.0, 0.1], [0.0, 0.0, 0.0])),
            RobotKinematics("arm", "infant_arm", yaw_base([0.4, 0.0, 0.0], np.pi))]
    q0 = [np.array([0.1, -0.1, 0.12, 0.3, 0.2, -0.1]), np.array([0.358, 1.009, 1.951, -1.984, 1.627, -0.033, -0.449])]
    for k, q in zip(kins, q0):
        k.update(q)
    tip0, tip1 = kins[0].t.copy(), kins[1].t.copy()
    planes = C.PointPlane("box", C.RobotPoint(0), np.vstack([np.eye(3), -np.eye(3)]),
                          np.concatenate([tip0 - 0.01, -(tip0 + 0.01)]), d_safe=0.001, eta_d=3.0)
    planes.plane_velocity = np.random.default_rng(0).normal(0.0, 0.01, (6, 3))
    ceiling = C.PointPlane("ceiling", C.RobotPoint(1, "shaft"), [[0.0, 0.3, 1.0]], [tip1[2] + 0.2],
                           zone=C.SAFE, d_safe=0.002, eta_d=2.0)
    ceiling.plane_velocity = [[0.0, 0.0, 0.02]]
    mover = C.WorldPoint(tip1 + [0.01, 0.0, 0.0], velocity=[0.01, -0.02, 0.005])
    sphere = C.entry_sphere("entry", 1, kins[1].shaft_p + [0.001, 0.0, 0.0], 0.003, eta_d=1.5)
    sphere.point.velocity = np.array([0.002, 0.001, -0.003])
    sphere.d_safe_rate = 0.001
    wline = C.WorldLine(tip0 + [0.0, 0.02, 0.0], [1.0, 0.2, 0.1], velocity=[0.0, 0.01, 0.0], omega=[0.1, -0.2, 0.3])
    wseg = C.WorldLine(kins[1].shaft_p + [0.0, 0.02, 0.0], [0.2, 1.0, 0.3], lo=-0.05, hi=0.05,
                       velocity=[0.01, 0.0, -0.01], omega=[0.0, 0.3, 0.1])
    pp = C.PointPoint("tips", C.RobotPoint(0), C.RobotPoint(1), d_safe=0.01, eta_d=2.0)
    pp.d_safe_rate = -0.002
    cons = [planes, ceiling,
            pp,
            C.PointPoint("tip-mover", C.RobotPoint(1), mover, zone=C.SAFE, d_safe=0.05, eta_d=1.0),
            C.PointLine("tip-line", C.RobotPoint(0), wline, d_safe=0.004, eta_d=2.5),
            C.PointLine("tip-shaft", C.RobotPoint(0, "shaft"), C.RobotShaft(1), d_safe=0.005),
            sphere,
            C.shaft_shaft("shafts", 0, 1, d_safe=0.008, eta_d=4.0),
            C.LineLine("shaft-seg", C.RobotShaft(1), wseg, d_safe=0.003, eta_d=2.0),
            C.JointLimits("arm/jl", 1, eta_d=3.0, margin=0.02)]
    cfg = QPConfig(alpha=0.9, beta=0.3, eta=15.0, lambdas=[[0.02] * 6, [0.01] * 6 + [0.0]], dt=0.001)
    return Scene("mixed", kins, cons, cfg, q0)


def one_row_scene() -> Scene:
    """A PSM with no VFI row at all, then an infant arm with exactly one (a floor under its tip)
    and joint limits: a robot without rows before one with rows, and m = 1 (mutants that stopped
    W's product at the first robot without rows, or skipped the drift compensation for a single
    row, matched every other scene)."""
    kins = [RobotKinematics("psm", "psm", aim_base([-0.1, 0.0, 0.1], [0.0, 0.0, 0.0])),
            RobotKinematics("arm", "infant_arm", yaw_base([0.4, 0.0, 0.0], np.pi))]
    q0 = [np.array([0.1, -0.1, 0.12, 0.3, 0.2, -0.1]), np.array([0.358, 1.009, 1.951, -1.984, 1.627, -0.033, -0.449])]
    for k, q in zip(kins, q0):
        k.update(q)
    floor = C.PointPlane("floor", C.RobotPoint(1), [[0.0, 0.0, 1.0]], [kins[1].t[2] - 0.004], d_safe=0.001, eta_d=2.0)
    cons = [floor, C.JointLimits("arm/jl", 1, eta_d=3.0, margin=0.02)]
    cfg = QPConfig(alpha=0.9, beta=0.4, eta=15.0, lambdas=[[0.02] * 6, [0.01] * 6 + [0.0]], dt=0.001)
    return Scene("one-row", kins, cons, cfg, q0)


SCENES = {"infant": infant_scene, "dvrk": dvrk_scene, "three-psm": lambda: shipped_scene("three-psm"),
          "mixed": mixed_scene, "one-row": one_row_scene}


def _targets(t0, r0, k, push):
    """Teleoperation targets: each tip moved by ``push`` (m) over 150 steps, slowly turning."""
    td = [t + push[i] * min(1.0, k / 150.0) for i, t in enumerate(t0)]
    rd = []
    for i, r in enumerate(r0):
        ang = 0.3 * min(1.0, k / 150.0)
        axis = np.array([np.sin(i + 1.0), np.cos(i + 2.0), 0.5])
        rd.append(qmul(np.concatenate(([np.cos(ang / 2)], np.sin(ang / 2) * axis / np.linalg.norm(axis))), r))
    return td, rd


@pytest.mark.parametrize("name", list(SCENES))
def test_solver_data_equals_the_reference_assembly(name, monkeypatch):
    """Along a contact-rich teleoperation path (targets 40 mm through the constraints, the drift
    compensation running) and at random configurations inside and up to 0.3 rad / 30 mm beyond the
    joint limits (each followed by a small step, so the compensation applies there too), P, q, A,
    l, u as OSQP receives them equal the reference to 1e-12 and so do the reported distances.
    Also checks that the path was contact-rich: rows near or past their boundary, bounds set by
    the joint limits, and joints beyond a limit."""
    scene = SCENES[name]()
    qp, patterns = captured_qp(scene, monkeypatch)
    rng = np.random.default_rng(len(name))
    t0, r0 = scene.home_targets()
    qs = [q.copy() for q in scene.q0]
    prev = None
    # every tip past the middle of the tips and 20 mm down (shafts, walls, boards), a little random
    mid = np.mean(t0, axis=0)
    push = [1.3 * (mid - t) + [0.0, 0.0, -0.02] + rng.normal(0.0, 0.005, 3) for t in t0]
    near = beyond = limited = 0
    for k in range(240):
        td, rd = _targets(t0, r0, k, push)
        prev, _, res = check_step(qp, patterns, qs, td, rd, prev)
        near += int(qp.active(res.qdot).sum())
        x = res.qdot
        qs = [q + qp.config.dt * x[s] for q, s in zip(qs, qp.cols)]
    for trial in range(40):
        qs = []
        for kin in qp.kins:
            span = kin.q_max - kin.q_min
            over = np.where(np.array(kin.joint_types) == "P", 0.03, 0.3)
            qs.append(kin.q_min - over + (span + 2 * over) * rng.random(kin.n))
        beyond += sum(int(np.sum((q < kin.q_min) | (q > kin.q_max))) for q, kin in zip(qs, qp.kins))
        td = [t + rng.normal(0.0, 0.03, 3) for t in t0]
        rd = [qmul(r, np.concatenate(([1.0], rng.normal(0.0, 0.3, 3)))) for r in r0]
        rd = [r / np.linalg.norm(r) for r in rd]
        prev, (P, qv, A, l, u), _ = check_step(qp, patterns, qs, td, rd, prev)
        v_max = np.concatenate([kin.v_max for kin in qp.kins])
        m = qp.m
        limited += int(np.sum(u[m:] < v_max - qp.config.margin - 1e-9) + np.sum(l[m:] > -v_max + qp.config.margin + 1e-9))
        small = [rng.normal(size=kin.n) for kin in qp.kins]
        qs = [q + 0.5 * qp.config.dt * kin.v_max * s / np.linalg.norm(s) for q, s, kin in zip(qs, small, qp.kins)]
        prev, _, _ = check_step(qp, patterns, qs, td, rd, prev)
    print(f"{name}: rows at or past their boundary {near}, joints beyond a limit {beyond}, "
          f"bounds set by a joint limit {limited}")
    assert beyond > 20
    if name != "three-psm" or qp.joint_limits:
        assert limited > 20
    assert near > 100


def test_the_reference_rows_are_the_derivatives_of_their_distances():
    """The reference's J_h and zeta are what they claim: h(q + e v, t) and h(q, t + e) by central
    differences, for every row of the mixed scene (every primitive kind, moving features) at
    random configurations. Protects the reference against a convention error it could share with
    the production code (a sign of zeta, a factor 2, a wrong frame)."""
    sc = mixed_scene()
    kins = sc.kins
    sizes = [k.n for k in kins]
    off = np.cumsum([0] + sizes)
    cols = [slice(int(off[i]), int(off[i + 1])) for i in range(len(kins))]
    n = int(off[-1])
    rng = np.random.default_rng(11)
    moving = {}

    def shift(c, dtau):
        """Move the features of ``c`` on their own by dtau seconds (in place, undone by -dtau)."""
        if isinstance(c, C.PointPlane):
            c.c = c.c + dtau * np.einsum("ij,ij->i", c.N, c.plane_velocity)
        for f in (getattr(c, a, None) for a in ("a", "b", "point", "line")):
            if isinstance(f, C.WorldPoint):
                f.position = f.position + dtau * f.velocity
            elif isinstance(f, C.WorldLine):
                f.point = f.point + dtau * f.velocity
                th = np.linalg.norm(f.omega) * dtau
                if th:
                    f.direction = Rotation.from_rotvec(f.omega * dtau).apply(f.direction)
        c.d_safe += dtau * c.d_safe_rate
    checked = 0
    for trial in range(6):
        qs = [q + rng.normal(0.0, 0.05, len(q)) for q in sc.q0]
        v = rng.normal(size=n)
        eps = 1e-6
        for c in sc.constraints:
            if isinstance(c, C.JointLimits):
                continue
            base = reference_rows(c, [Frames(k, q) for k, q in zip(kins, qs)], n, cols)
            plus = reference_rows(c, [Frames(k, q + eps * v[s]) for k, q, s in zip(kins, qs, cols)], n, cols)
            minus = reference_rows(c, [Frames(k, q - eps * v[s]) for k, q, s in zip(kins, qs, cols)], n, cols)
            shift(c, eps)
            later = reference_rows(c, [Frames(k, q) for k, q in zip(kins, qs)], n, cols)
            shift(c, -2 * eps)
            earlier = reference_rows(c, [Frames(k, q) for k, q in zip(kins, qs)], n, cols)
            shift(c, eps)
            for b, p, mi, la, ea in zip(base, plus, minus, later, earlier):
                if b is None or p is None or mi is None or la is None or ea is None:
                    continue
                dh = (p["h"] - mi["h"]) / (2 * eps)
                assert abs(dh - b["J"] @ v) <= 1e-6 * (1 + abs(dh)), c.name
                dht = (la["h"] - ea["h"]) / (2 * eps)
                assert abs(dht - b["zeta"]) <= 1e-6 * (1 + abs(dht)), c.name
                dsafe = (la["h_safe"] - ea["h_safe"]) / (2 * eps)
                assert abs(dsafe - b["h_safe_dot"]) <= 1e-8, c.name
                checked += 1
                moving[c.name] = moving.get(c.name, False) or abs(b["zeta"]) > 1e-6
    assert checked > 60
    assert sum(moving.values()) >= 5, moving   # the zeta terms were exercised, not all zero


@pytest.mark.parametrize("name", ["infant", "mixed"])
def test_a_joint_far_beyond_its_limit_gets_the_collapsed_box(name, monkeypatch):
    """A joint further beyond a limit than its velocity limit over eta_d saturates both of its
    bounds at the same velocity limit, so the tightened box [lb + margin, ub - margin] is empty and
    both bounds collapse to its middle. The random trials above stay short of that; here joints
    are put past either limit by 1.5 v_max / eta_d, and OSQP's data equals the reference with the
    collapse (and only those joints collapsed)."""
    scene = SCENES[name]()
    qp, patterns = captured_qp(scene, monkeypatch)
    t0, r0 = scene.home_targets()
    qs = [q.copy() for q in scene.q0]
    back = {}   # joint (over all robots) -> the velocity it must move back at
    for jl in qp.joint_limits:
        k, s = qp.kins[jl.robot], qp.cols[jl.robot]
        over = 1.5 * k.v_max / jl.eta_d
        qs[jl.robot][0] = k.q_max[0] + over[0]      # first joint past its upper limit
        qs[jl.robot][-1] = k.q_min[-1] - over[-1]   # last joint past its lower limit
        back[s.start], back[s.stop - 1] = -k.v_max[0], k.v_max[-1]
    _, (P, qv, A, l, u), _ = check_step(qp, patterns, qs, t0, r0, None)
    m = qp.m
    assert sorted(np.flatnonzero(l[m:] == u[m:]).tolist()) == sorted(back)
    for j, v in back.items():
        assert l[m + j] == u[m + j] == v
