"""The two robot set-ups of the paper's experiments: robot placement, primitives and Problem (6).

A ``Scene`` holds everything the slave-side controller needs (kinematics, constraints, QP
parameters, initial joint positions); scenarios add operators and devices on top. World frame:
z up, metres. Both scenes are deterministic.

- ``dvrk_scene``: two PSMs whose RCMs stand 0.2 m apart, 0.1 m above a peg board (plane z = 0),
  both aimed at the board centre, so their shafts can collide over the board and meet at similar
  lever arms (about 0.13 m) from their RCMs. Constraints: shaft-shaft, right tool tip vs board,
  joint limits.
- ``infant_scene``: two 7-DOF infant-surgery arms facing each other, each shaft through its own
  entry point 80 mm above the workspace (entry sphere, default radius 2 mm), a cuboid per tool tip
  (6 planes each), joint limits.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controllers import constraints as C
from controllers import ik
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


def _place(kin: RobotKinematics, tip, guess, direction=None) -> np.ndarray:
    q, err = ik.solve_tip(kin, np.asarray(tip, float), np.asarray(guess, float), direction)
    if err > 1e-7:
        raise RuntimeError(f"{kin.name}: cannot place the tool at {tip} (IK residual {err:.2e})")
    return q


# ----------------------------------------------------------------------------- dVRK
DVRK_RCM_LEFT = np.array([-0.10, 0.0, 0.10])
DVRK_RCM_RIGHT = np.array([0.10, 0.0, 0.10])
DVRK_PEG_HEIGHT = 0.01  # m, tool tip height over the board when on a peg
DVRK_CENTRAL_PEG = np.array([-0.01, 0.0, DVRK_PEG_HEIGHT])
# Left tool's pegs, clockwise seen from above (x right, y away from the viewer). The loop starts
# at LEFT_START and closes at the last peg, next to the right tool, where the triangle started in
# the paper: reaching it makes the left shaft push on the right shaft.
DVRK_LEFT_START = np.array([-0.030, -0.010, DVRK_PEG_HEIGHT])
DVRK_LEFT_PEGS = [
    np.array([-0.020, -0.035, DVRK_PEG_HEIGHT]),  # 1: bottom
    np.array([-0.050, -0.015, DVRK_PEG_HEIGHT]),  # 2: lower left
    np.array([-0.050, 0.025, DVRK_PEG_HEIGHT]),   # 3: upper left
    np.array([-0.015, 0.040, DVRK_PEG_HEIGHT]),   # 4: top
    np.array([0.014, 0.002, DVRK_PEG_HEIGHT]),    # 5: right, next to the right tool (push)
]
DVRK_SHAFT_CLEARANCE = 0.001  # m, added to the sum of the shaft radii


def dvrk_scene(beta: float = 0.5, eta: float = 20.0, eta_d: float = 5.0, time_limit_s: float = 0.0) -> Scene:
    """Two PSMs over a peg board (paper Sec. V-A). ``eta`` and ``eta_d`` are in 1/s: Table II's
    value 1 would be a one-second time constant here (see README: parameters)."""
    left = RobotKinematics("left", "psm", aim_base(DVRK_RCM_LEFT, [0.0, 0.0, 0.0]))
    right = RobotKinematics("right", "psm", aim_base(DVRK_RCM_RIGHT, [0.0, 0.0, 0.0]))
    guess = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0]
    q0 = [_place(left, DVRK_LEFT_START, guess), _place(right, DVRK_CENTRAL_PEG, guess)]
    d_safe = left.shaft_radius + right.shaft_radius + DVRK_SHAFT_CLEARANCE
    cons = [
        C.shaft_shaft("shaft_shaft", 0, 1, d_safe=d_safe, eta_d=eta_d),
        C.PointPlane("right/board", C.RobotPoint(1), [[0.0, 0.0, 1.0]], [0.0], plane_names=["+z"],
                     d_safe=0.002, eta_d=eta_d),
        C.JointLimits("left/joint_limits", 0, eta_d=eta_d),
        C.JointLimits("right/joint_limits", 1, eta_d=eta_d),
    ]
    cfg = QPConfig(alpha=0.99, beta=beta, eta=eta, lambdas=[[0.01] * 6, [0.01] * 6], time_limit_s=time_limit_s)
    return Scene("dvrk", [left, right], cons, cfg, q0,
                 meta={"pegs": DVRK_LEFT_PEGS, "start": DVRK_LEFT_START, "central_peg": DVRK_CENTRAL_PEG,
                       "board_z": 0.0, "d_safe": d_safe})


# ----------------------------------------------------------------------------- infant
INFANT_ENTRY = {"left": np.array([-0.03, 0.0, 0.08]), "right": np.array([0.03, 0.0, 0.08])}
INFANT_TIP0 = {"left": np.array([-0.015, 0.0, 0.0]), "right": np.array([0.015, 0.0, 0.0])}
# Cuboid per tool tip (m): the part of the thoracic cavity model each tool may reach.
INFANT_CUBOID = {
    "left": {"x": (-0.045, 0.015), "y": (-0.025, 0.025), "z": (-0.02, 0.02)},
    "right": {"x": (-0.015, 0.045), "y": (-0.025, 0.025), "z": (-0.02, 0.02)},
}
_INFANT_GUESS = [0.358, 1.009, 1.951, -1.984, 1.627, -0.033, -0.449]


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


def infant_scene(entry_radius: float = 0.002, eta: float = 80.0, eta_d: float = 1.0,
                 time_limit_s: float = 0.0) -> Scene:
    """Two infant-surgery arms (paper Sec. V-B, Table II infant parameters)."""
    kins, q0, cons = [], [], []
    for i, (side, x, yaw) in enumerate((("left", -0.40, 0.0), ("right", 0.40, np.pi))):
        k = RobotKinematics(side, "infant_arm", yaw_base([x, 0.0, 0.0], yaw))
        tip, entry = INFANT_TIP0[side], INFANT_ENTRY[side]
        q0.append(_place(k, tip, _INFANT_GUESS, tip - entry))
        kins.append(k)
        N, c, names = cuboid_planes(INFANT_CUBOID[side])
        cons.append(C.PointPlane(f"{side}/cuboid", C.RobotPoint(i), N, c, plane_names=names, eta_d=eta_d))
        cons.append(C.entry_sphere(f"{side}/entry_sphere", i, entry, entry_radius, eta_d=eta_d))
        cons.append(C.JointLimits(f"{side}/joint_limits", i, eta_d=eta_d))
    lam = [0.01] * 6 + [0.0]
    cfg = QPConfig(alpha=0.99, beta=0.5, eta=eta, lambdas=[lam, lam], time_limit_s=time_limit_s)
    return Scene("infant", kins, cons, cfg, q0,
                 meta={"entry": INFANT_ENTRY, "cuboid": INFANT_CUBOID, "entry_radius": entry_radius})
