"""Per-robot kinematics on pinocchio: tool-tip pose, Jacobians and the shaft line.

One ``RobotKinematics`` per slave holds an immutable pinocchio ``Model`` (with the robot's base
placement in the world folded into its first joint) and a preallocated ``Data``. ``update(q)``
refreshes, in place, everything the controller needs at configuration q (world frame, SI units):

- ``t`` (3,) tip translation, ``R`` (3,3), ``r`` (4,) unit quaternion (w, x, y, z);
- ``J6`` (6,n) tip frame Jacobian [linear; angular] in LOCAL_WORLD_ALIGNED, ``J_t = J6[:3]``;
- ``J_r`` (4,n) with d vec4(r)/dt = J_r qdot (computed on request: ``rotation_jacobian()``);
- shaft: distal end ``shaft_p``, unit distal direction ``shaft_u``, its frame Jacobian ``J6_shaft``;
  the shaft occupies ``shaft_p + s*shaft_u`` for s in [-shaft_length, 0].

For any robot-attached feature the gradient of a distance can be written as a 6-vector applied to a
frame Jacobian: a point at the frame origin with gradient g gives ``[g, 0] @ J6``; the frame's z axis
u with gradient g_u gives ``[0, u x g_u] @ J6`` (because du/dt = omega x u).
"""
from __future__ import annotations

import copy

import numpy as np
import pinocchio as pin

from . import models
from .quaternion import from_rotation, haminus4

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def joint_types(model: pin.Model) -> list[str]:
    """'R' or 'P' per joint of a model made of 1-DOF joints."""
    out = []
    for j in model.joints[1:]:
        name = j.shortname()
        if "Prismatic" in name or name.startswith("JointModelP"):
            out.append("P")
        elif "Revolute" in name or name.startswith("JointModelR"):
            out.append("R")
        else:
            raise ValueError(f"unsupported joint type {name}")
    return out


class RobotKinematics:
    """Kinematics of one robot at its place in the world (see module docstring)."""

    def __init__(self, name: str, model_name: "str | models.ModelSpec", base: np.ndarray | None = None):
        model, spec = models.load(model_name)
        model_name = spec.name
        if model.nq != model.nv:
            raise ValueError(f"{model_name}: only 1-DOF joints are supported")
        if base is not None:
            base = np.asarray(base, dtype=float)
            if base.shape != (4, 4) or not np.all(np.isfinite(base)):
                raise ValueError(f"{name}: base must be a finite 4x4 homogeneous transform")
            model.jointPlacements[1] = pin.SE3(base[:3, :3], base[:3, 3]) * model.jointPlacements[1]
        self.name = name
        self.model_name = model_name
        self.spec = spec
        self.model = model
        self.data = model.createData()
        self.n = model.nq
        self.q_min = np.array(model.lowerPositionLimit, dtype=float)
        self.q_max = np.array(model.upperPositionLimit, dtype=float)
        self.v_max = np.array(model.velocityLimit, dtype=float)
        self.joint_types = joint_types(model)
        self.tip_id = model.getFrameId(spec.tip_frame)
        self.has_shaft = spec.shaft_frame is not None
        self.shaft_id = model.getFrameId(spec.shaft_frame) if self.has_shaft else self.tip_id
        self.shaft_length = float(spec.shaft_length or 0.0)
        self.shaft_radius = float(spec.shaft_radius or 0.0)
        self.q = np.zeros(self.n)
        self.t = np.zeros(3)
        self.R = np.eye(3)
        self.r = np.array([1.0, 0.0, 0.0, 0.0])
        self.J6 = np.zeros((6, self.n))
        self.J6_shaft = self.J6
        self.shaft_p = np.zeros(3)
        self.shaft_u = np.array([0.0, 0.0, 1.0])
        self.update(np.clip(np.zeros(self.n), self.q_min, self.q_max))

    def clone(self) -> "RobotKinematics":
        """The same robot (shared immutable model) with its own ``Data`` and state, for work off
        the loop (the loop's ``Data`` is never shared)."""
        k = copy.copy(self)
        k.data = self.model.createData()
        k.q = self.q.copy()
        return k

    @property
    def J_t(self) -> np.ndarray:
        return self.J6[:3]

    @property
    def J_w(self) -> np.ndarray:
        return self.J6[3:]

    def update(self, q: np.ndarray) -> None:
        """Recompute pose, Jacobians and shaft at q (must be finite; the caller checks)."""
        m, d = self.model, self.data
        self.q[:] = q
        if self.shaft_id == self.tip_id:
            # one frame: pinocchio's single-frame path (forward kinematics + that frame's Jacobian)
            self.J6 = pin.computeFrameJacobian(m, d, self.q, self.tip_id, _LWA)
            M = pin.updateFramePlacement(m, d, self.tip_id)
            self.J6_shaft = self.J6
            Ms = M
        else:
            pin.computeJointJacobians(m, d, self.q)
            M = pin.updateFramePlacement(m, d, self.tip_id)
            Ms = pin.updateFramePlacement(m, d, self.shaft_id)
            self.J6 = pin.getFrameJacobian(m, d, self.tip_id, _LWA)
            self.J6_shaft = pin.getFrameJacobian(m, d, self.shaft_id, _LWA)
        # the placements returned above are fresh copies: no aliasing with the next update
        self.t = M.translation.copy()
        self.R = M.rotation.copy()
        # not pin.Quaternion(R): with pinocchio 4.1 / eigenpy 3.13 it leaks 80 B per call when R is
        # a C-ordered array, as here (measured; a Fortran-ordered R does not leak). from_rotation
        # gives the same quaternion, bit for bit and in the same hemisphere.
        self.r = from_rotation(self.R)
        self.shaft_p = Ms.translation.copy()
        self.shaft_u = Ms.rotation[:, 2].copy()

    def rotation_jacobian(self) -> np.ndarray:
        """J_r (4,n): d vec4(r)/dt = 0.5 * omega * r  =>  J_r = 0.5 * haminus4(r)[:, 1:] @ J_w."""
        return 0.5 * haminus4(self.r)[:, 1:] @ self.J_w

    def shaft_segment(self) -> tuple[np.ndarray, np.ndarray]:
        """Proximal and distal end points of the shaft segment (world frame, m)."""
        return self.shaft_p - self.shaft_length * self.shaft_u, self.shaft_p.copy()

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip translation and quaternion at q without touching the cached state used by the loop."""
        d = self.model.createData()
        pin.framesForwardKinematics(self.model, d, np.asarray(q, dtype=float))
        M = d.oMf[self.tip_id]
        return M.translation.copy(), from_rotation(M.rotation)
