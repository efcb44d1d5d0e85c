"""Per-robot kinematics on pinocchio: tool-tip pose, Jacobians and the shaft line.

One ``RobotKinematics`` per slave holds an immutable pinocchio ``Model`` (with the robot's base
placement in the world folded into its first joint) and a preallocated ``Data``. ``update(q)``
refreshes, in place, everything the controller needs at configuration q (world frame, SI units):

- ``t`` (3,) tip translation, ``R`` (3,3), ``r`` (4,) unit quaternion (w, x, y, z);
- ``J6`` (6,n) tip frame Jacobian [linear; angular] in LOCAL_WORLD_ALIGNED, ``J_t = J6[:3]``;
- ``J_r`` (4,n) with d vec4(r)/dt = J_r qdot (computed on request: ``rotation_jacobian()``);
- shaft: distal end ``shaft_p``, unit distal direction ``shaft_u``, its frame Jacobian ``J6_shaft``;
  the shaft occupies ``shaft_p + s*shaft_u`` for s in [-shaft_length, 0].

For the control step the same numbers are kept as plain floats (``tip_xyz``, ``quat``,
``shaft_xyz``, ``shaft_dir``: tuples), read once per update from one placement per frame; the
arrays ``t``, ``R``, ``r``, ``shaft_p``, ``shaft_u`` are built from them on first use after each
update (fresh arrays: a caller may keep one across updates). A shaft frame with the tip's
placement (the infant arm: the tip is the shaft end) is computed once.

For any robot-attached feature the gradient of a distance can be written as a 6-vector applied to a
frame Jacobian: a point at the frame origin with gradient g gives ``[g, 0] @ J6``; the frame's z axis
u with gradient g_u gives ``[0, u x g_u] @ J6`` (because du/dt = omega x u).
"""
from __future__ import annotations

import copy

import numpy as np
import pinocchio as pin

from . import models
from .quaternion import from_rotation, haminus4, quat_from_rotation_floats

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


class _ArrayOf:
    """A read-only attribute: a fresh array of the plain floats in attribute ``src``, built on
    first use after each update (``update`` resets the cache ``_<name>`` to None)."""

    def __init__(self, src: str, doc: str):
        self.src, self.__doc__ = src, doc

    def __set_name__(self, owner, name):
        self.cache = "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        v = getattr(obj, self.cache)
        if v is None:
            v = np.array(getattr(obj, self.src))
            setattr(obj, self.cache, v)
        return v


class RobotKinematics:
    """Kinematics of one robot at its place in the world (see module docstring)."""

    t = _ArrayOf("tip_xyz", "(3,) tip translation, m (world).")
    R = _ArrayOf("_rot", "(3, 3) tip rotation (world).")
    r = _ArrayOf("quat", "(4,) tip orientation, unit quaternion (w, x, y, z) as pinocchio.Quaternion(R) gives it.")
    shaft_p = _ArrayOf("shaft_xyz", "(3,) distal shaft end, m (world).")
    shaft_u = _ArrayOf("shaft_dir", "(3,) unit shaft direction, distal (world).")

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
        # one placement for both frames when the shaft frame is the tip frame or coincides with it
        ft, fs = model.frames[self.tip_id], model.frames[self.shaft_id]
        self.shared_frame = bool(ft.parentJoint == fs.parentJoint and
                                 np.array_equal(ft.placement.homogeneous, fs.placement.homogeneous))
        self.q = np.zeros(self.n)
        self.J6 = np.zeros((6, self.n))
        self.J6_shaft = self.J6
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
        if self.shared_frame:
            # one frame: pinocchio's single-frame path (forward kinematics + that frame's Jacobian)
            self.J6 = self.J6_shaft = pin.computeFrameJacobian(m, d, self.q, self.tip_id, _LWA)
            H = Hs = pin.updateFramePlacement(m, d, self.tip_id).homogeneous.tolist()
        else:
            pin.computeJointJacobians(m, d, self.q)
            H = pin.updateFramePlacement(m, d, self.tip_id).homogeneous.tolist()
            Hs = pin.updateFramePlacement(m, d, self.shaft_id).homogeneous.tolist()
            self.J6 = pin.getFrameJacobian(m, d, self.tip_id, _LWA)
            self.J6_shaft = pin.getFrameJacobian(m, d, self.shaft_id, _LWA)
        # (the Jacobians returned above are fresh arrays: no aliasing with the next update)
        (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz), _ = H
        self._rot = ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))
        self.tip_xyz = (tx, ty, tz)
        # not pin.Quaternion(R): with pinocchio 4.1 / eigenpy 3.13 it leaks 80 B per call when R is
        # a C-ordered array (measured). This gives the same quaternion, bit for bit, same hemisphere.
        self.quat = quat_from_rotation_floats(self._rot)
        self.shaft_xyz = (Hs[0][3], Hs[1][3], Hs[2][3])
        self.shaft_dir = (Hs[0][2], Hs[1][2], Hs[2][2])
        self._t = self._R = self._r = self._shaft_p = self._shaft_u = None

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
