"""Damped least-squares inverse kinematics, used off the hot path to place robots in a scene.

Solves for q such that the tool tip is at ``t_target`` and (optionally) the shaft points along
``u_target``, within joint limits. Deterministic; not used in the 1 kHz loop.
"""
from __future__ import annotations

import numpy as np

from .quaternion import skew


def solve_tip(kin, t_target: np.ndarray, q_init: np.ndarray, u_target: np.ndarray | None = None,
              iterations: int = 500, damping: float = 1e-3, tol: float = 1e-9) -> tuple[np.ndarray, float]:
    """Returns (q, residual norm). ``kin`` is a RobotKinematics; its cached state is updated."""
    q = np.clip(np.asarray(q_init, dtype=float).copy(), kin.q_min, kin.q_max)
    t_target = np.asarray(t_target, dtype=float)
    if u_target is not None:
        u_target = np.asarray(u_target, dtype=float) / np.linalg.norm(u_target)
    err = np.inf
    for _ in range(iterations):
        kin.update(q)
        e = [t_target - kin.t]
        J = [kin.J6[:3]]
        if u_target is not None:
            u = kin.shaft_u
            e.append(u_target - u)
            J.append(-skew(u) @ kin.J6_shaft[3:])  # du/dt = omega x u
        e = np.concatenate(e)
        J = np.vstack(J)
        err = float(np.linalg.norm(e))
        if err < tol:
            break
        dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(len(e)), e)
        q = np.clip(q + dq, kin.q_min, kin.q_max)
    kin.update(q)
    return q, err
