"""The reference control step the README compares ours with: DQ Robotics kinematics and distance
Jacobians, the same Problem (6) as the infant case, solved by quadprog (dense active set).

Written the way a DQ Robotics user writes it (as the paper's authors did, with CPLEX in place of
quadprog): ``fkm`` and ``pose_jacobian`` per arm, translation and rotation Jacobians, the switching
rotation error with J_r~ = haminus4(r_d) C4 J_r, ``point_to_plane_distance_jacobian`` for each
cuboid wall and ``line_to_point_distance_jacobian`` for the entry sphere, rows scaled and
bounds tightened as ours, no drift compensation. ``bench controller`` times it in the same run
as our step (``dq_reference``); ``tests/test_bench_reference.py`` checks that it builds our
problem. Needs ``dqrobotics`` (optional: ``pip install dqrobotics``).
"""
from __future__ import annotations

import gc
import math
import time

import numpy as np
import quadprog
from dqrobotics import C4, DQ, E_, conj, haminus4, k_, rotation, translation, vec4
from dqrobotics.robot_modeling import DQ_Kinematics, DQ_SerialManipulatorMDH
from dqrobotics.utils import DQ_Geometry

from controllers import constraints as C
from controllers import quaternion as Q
from controllers.constraints import ROW_SCALE_FLOOR
from controllers.models.generate_urdf import INFANT_DH, INFANT_DRIVE_LENGTH, INFANT_SHAFT_LENGTH

from .bench import _pct, _teleop_targets


def infant_arm(base: np.ndarray) -> DQ_SerialManipulatorMDH:
    """The infant arm (controllers/models: modified DH rows + forceps roll + shaft) in DQ
    Robotics, at the 4x4 ``base``. The roll joint's fixed placement after joint 6, Tz(drive)
    Ry(pi/2) = Tz(drive) Rz(pi/2) Rx(pi/2) Rz(-pi/2), goes into joint 6's d and offset and a row
    of its own (alpha pi/2, offset -pi/2); the tip is the shaft end."""
    theta = [r.offset for r in INFANT_DH] + [-math.pi / 2]
    d = [r.d for r in INFANT_DH] + [0.0]
    a = [r.a for r in INFANT_DH] + [0.0]
    alpha = [r.alpha for r in INFANT_DH] + [math.pi / 2]
    theta[5] += math.pi / 2
    d[5] += INFANT_DRIVE_LENGTH
    robot = DQ_SerialManipulatorMDH(np.array([theta, d, a, alpha, [0.0] * 7]))
    r = DQ(Q.from_matrix(base[:3, :3]))
    b = r + 0.5 * E_ * DQ([0.0, *base[:3, 3]]) * r
    robot.set_reference_frame(b)
    robot.set_base_frame(b)
    robot.set_effector(1 + 0.5 * E_ * (INFANT_SHAFT_LENGTH * k_))
    return robot


class ReferenceStep:
    """Problem (6) of a scene of infant arms, assembled with DQ Robotics, solved by quadprog."""

    def __init__(self, scene, bases):
        cfg = scene.config
        self.robots = [infant_arm(b) for b in bases]
        self.n_i = [k.n for k in scene.kins]
        self.off = np.cumsum([0] + self.n_i)
        self.n = int(self.off[-1])
        self.alpha, self.eta, self.margin = cfg.alpha, cfg.eta, cfg.margin
        self.weights = [float(w) for w in cfg.robot_weights(len(scene.kins))]
        self.lam2 = [np.asarray(l, float) ** 2 for l in cfg.lambdas]
        self.rows, self.limits = [], []   # VFI rows in the QP's order
        for c in scene.constraints:
            if isinstance(c, C.PointPlane):
                for nrm, off in zip(c.N, c.c):
                    self.rows.append(("plane", c.point.robot, DQ([0.0, *nrm]) + E_ * float(off), c.d_safe, c.eta_d,
                                      c.zone))
            elif isinstance(c, C.PointLine) and c.zone == C.SAFE and isinstance(c.point, C.WorldPoint):
                self.rows.append(("sphere", c.line.robot, DQ([0.0, *c.point.position]), c.d_safe, c.eta_d, c.zone))
            elif isinstance(c, C.JointLimits):
                k = scene.kins[c.robot]
                self.limits.append((c.robot, k.q_min + c.margin, k.q_max - c.margin, c.eta_d))
            else:
                raise ValueError(f"the reference step has no {c.kind} rows")
        self.v_max = np.concatenate([k.v_max for k in scene.kins])

    def problem(self, qs, t_d, r_d):
        """(P, f, W, w, lb, ub): objective, VFI rows and bounds, before the margin."""
        n, a = self.n, self.alpha
        P, f = np.zeros((n, n)), np.zeros(n)
        W, w = [], []
        frames = []
        for i, (robot, q) in enumerate(zip(self.robots, qs)):
            s = slice(int(self.off[i]), int(self.off[i + 1]))
            x = robot.fkm(q)
            J = robot.pose_jacobian(q)
            t, r = translation(x), rotation(x)
            Jt = DQ_Kinematics.translation_jacobian(J, x)
            Jr = DQ_Kinematics.rotation_jacobian(J)
            e_t = vec4(t) - np.concatenate(([0.0], t_d[i]))
            e = vec4(conj(r) * DQ(r_d[i]))
            one = np.array([1.0, 0.0, 0.0, 0.0])
            e_r = e - one if np.linalg.norm(e - one) < np.linalg.norm(e + one) else e + one
            Jre = haminus4(DQ(r_d[i])) @ C4() @ Jr
            wi = self.weights[i]
            P[s, s] = wi * (a * Jt.T @ Jt + (1.0 - a) * Jre.T @ Jre + np.diag(self.lam2[i]))
            f[s] = wi * self.eta * (a * Jt.T @ e_t + (1.0 - a) * Jre.T @ e_r)
            frames.append((s, x, J, t, r, Jt))
        for kind, robot, feature, ds, eta_d, zone in self.rows:
            s, x, J, t, r, Jt = frames[robot]
            row = np.zeros(n)
            if kind == "plane":
                Jd = DQ_Kinematics.point_to_plane_distance_jacobian(Jt, t, feature)
                d = DQ_Geometry.point_to_plane_distance(t, feature)
                if zone == C.RESTRICTED:       # -J_d qdot <= eta_d (d - d_safe)
                    row[s] = -Jd[0]
                    w.append(eta_d * (d - ds))
                else:                          # J_d qdot <= eta_d (d_safe - d)
                    row[s] = Jd[0]
                    w.append(eta_d * (ds - d))
            else:                              # safe zone: J_D qdot <= eta_d (ds^2 - D), scaled
                Jl = DQ_Kinematics.line_jacobian(J, x, k_)
                l_dir = r * k_ * conj(r)
                line = l_dir + E_ * DQ_cross(t, l_dir)
                D = DQ_Geometry.point_to_line_squared_distance(feature, line)
                Jd = DQ_Kinematics.line_to_point_distance_jacobian(Jl, line, feature)
                scale = 2.0 * max(math.sqrt(max(D, 0.0)), ds, ROW_SCALE_FLOOR)
                row[s] = Jd[0] / scale
                w.append(eta_d * (ds * ds - D) / scale)
            W.append(row)
        qall = np.concatenate(qs)
        lo, hi, jl_eta = np.full(n, -1e9), np.full(n, 1e9), np.ones(n)
        for robot, qmin, qmax, eta_d in self.limits:
            s = slice(int(self.off[robot]), int(self.off[robot + 1]))
            lo[s], hi[s], jl_eta[s] = qmin, qmax, eta_d
        lb = np.clip(jl_eta * (lo - qall), -self.v_max, self.v_max)
        ub = np.clip(jl_eta * (hi - qall), -self.v_max, self.v_max)
        return P, f, np.array(W), np.array(w), lb, ub

    def step(self, qs, t_d, r_d) -> np.ndarray:
        """One reference step: assemble, tighten by the margin, solve with quadprog."""
        P, f, W, w, lb, ub = self.problem(qs, t_d, r_d)
        m = self.margin
        lo, hi = lb + m, ub - m
        if (lo > hi).any():   # a box narrower than 2 margin collapses to its middle
            mid = 0.5 * (lb + ub)
            lo, hi = np.minimum(lo, mid), np.maximum(hi, mid)
        n = self.n
        Cm = np.vstack([-W, np.eye(n), -np.eye(n)]).T
        b = np.concatenate([-(w - m), lo, -hi])
        return quadprog.solve_qp(P, -f, Cm, b, 0)[0]


def DQ_cross(a: DQ, b: DQ) -> DQ:
    """Cross product of pure quaternions, (a b - b a) / 2."""
    return 0.5 * (a * b - b * a)


def dq_reference_step(steps: int = 1000, dt: float = 0.001) -> dict:
    """Times ``steps`` reference steps along the bench's infant trajectory (each integrating its own
    solution): median, p99 and max in microseconds, and quadprog's share."""
    from sim_backends.scenes import infant_scene

    from . import workcell as W

    scene = infant_scene()
    wc = W.load(W.shipped("infant-peg-transfer"))
    ref = ReferenceStep(scene, [W.base_transform(r.base) for r in wc.robots])
    t0, r0 = scene.home_targets()
    qs = [q.copy() for q in scene.q0]
    step_us = []
    gc.collect()
    gc.disable()
    try:
        for k in range(steps):
            td, rd = _teleop_targets(scene, k, dt, t0, r0)
            t = time.perf_counter()
            x = ref.step(qs, td, rd)
            step_us.append((time.perf_counter() - t) * 1e6)
            qs = [q + dt * x[int(ref.off[i]):int(ref.off[i + 1])] for i, q in enumerate(qs)]
    finally:
        gc.enable()
    return {"what": "DQ Robotics kinematics + quadprog, infant case, no drift compensation",
            "steps": steps, "step_median_us": round(_pct(step_us, 50), 1),
            "step_p99_us": round(_pct(step_us, 99), 1), "step_max_us": round(max(step_us), 1)}
