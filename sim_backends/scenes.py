"""The controller's view of a workcell (``Scene``), and the paper's two set-ups from their files.

A ``Scene`` holds everything the slave-side controller needs (kinematics, constraints, QP
parameters, initial joint positions); ``bridge.assemble`` builds it from a workcell file and adds
devices and operators on top. World frame: z up, metres.

The geometry of the paper's experiments is in the shipped files, not here:
``deploy/configs/dvrk-priority.toml`` (two PSMs over a peg board: shaft-shaft, board plane) and
``deploy/configs/infant-peg-transfer.toml`` (two infant-surgery arms: entry spheres, cuboids).
``dvrk_scene()`` and ``infant_scene()`` load those files (with a few overrides, for tests and
benchmarks).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controllers import quaternion as Q
from controllers.kinematics import RobotKinematics
from controllers.qp import QPConfig, TeleopQP


@dataclass
class Scene:
    name: str
    kins: list[RobotKinematics]
    constraints: list
    config: QPConfig
    q0: list[np.ndarray]
    meta: dict = field(default_factory=dict)

    @property
    def robot_names(self) -> list[str]:
        return [k.name for k in self.kins]

    def make_qp(self, dt: float | None = None) -> TeleopQP:
        """Problem (6) over this scene; ``dt`` (s) is the control period (default: the config's)."""
        return TeleopQP(self.kins, self.constraints, self.config, dt=dt)

    def home_targets(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Tip poses at q0 (the targets that keep every robot where it starts)."""
        t, r = [], []
        for k, q in zip(self.kins, self.q0):
            k.update(q)
            t.append(k.t.copy())
            r.append(k.r.copy())
        return t, r


def aim_base(rcm: np.ndarray, aim: np.ndarray) -> np.ndarray:
    """PSM base transform at ``rcm`` whose -z axis (the tool direction at yaw = pitch = 0)
    points at ``aim``."""
    z = -(np.asarray(aim, float) - np.asarray(rcm, float))
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    b = np.eye(4)
    b[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    b[:3, 3] = rcm
    return b


def yaw_base(position, yaw: float) -> np.ndarray:
    b = np.eye(4)
    b[:3, :3] = Q.to_matrix(Q.from_axis_angle([0.0, 0.0, 1.0], yaw))
    b[:3, 3] = position
    return b


def cuboid_planes(box: dict) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Six inward-normal planes of an axis-aligned box; names say which wall ('+z' = top)."""
    N, c, names = [], [], []
    for i, ax in enumerate("xyz"):
        lo, hi = box[ax]
        e = np.zeros(3)
        e[i] = 1.0
        N.append(e)
        c.append(lo)
        names.append(f"-{ax}")
        N.append(-e)
        c.append(-hi)
        names.append(f"+{ax}")
    return np.array(N), np.array(c), names


def shipped_scene(name: str, overrides: dict | None = None) -> Scene:
    """The scene of the shipped workcell ``deploy/configs/NAME.toml`` (dotted-key ``overrides``)."""
    from bridge import assemble, workcell

    return assemble.build_scene(workcell.load(workcell.shipped(name), overrides))


def dvrk_scene(beta: float = 0.5, eta: float = 20.0, eta_d: float = 5.0, time_limit_s: float = 0.0) -> Scene:
    """Two PSMs over a peg board (paper Sec. V-A), from ``deploy/configs/dvrk-priority.toml``."""
    return shipped_scene("dvrk-priority", {"controller.beta": beta, "controller.eta": eta,
                                           "controller.eta_d": eta_d, "controller.time_limit_s": time_limit_s})


def infant_scene(entry_radius: float = 0.002, eta: float = 80.0, eta_d: float = 1.0,
                 time_limit_s: float = 0.0) -> Scene:
    """Two infant-surgery arms (paper Sec. V-B), from ``deploy/configs/infant-peg-transfer.toml``."""
    return shipped_scene("infant-peg-transfer", {
        "controller.eta": eta, "controller.eta_d": eta_d, "controller.time_limit_s": time_limit_s,
        "constraints[1].radius": entry_radius, "constraints[4].radius": entry_radius})
