"""Generate the robot-model URDFs of ``controllers/models`` from DH tables.

Run ``python -m controllers.models.generate_urdf [--out DIR]``. The output is deterministic, so the
committed ``*.urdf`` files can be checked against a fresh run (``tests/test_models.py`` does).

URDF link frames: for modified DH (PSM, infant arm) the child link of joint i *is* DH frame i; for
standard DH (MTM) the child link of joint i is DH frame i-1 rotated by q_i (URDF puts the motion
after the joint origin, standard DH puts it first), and ``tool_tip`` is DH frame 7.
Units: metres, radians, seconds, newtons (N m for revolute efforts).
"""
from __future__ import annotations

import argparse
import math
import pathlib
from dataclasses import dataclass

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
PI2 = math.pi / 2
DEG = math.pi / 180


@dataclass(frozen=True)
class DHRow:
    """One DH row. Revolute: theta = q + offset; prismatic: d = q + offset."""

    name: str
    kind: str  # "R" revolute or "P" prismatic
    alpha: float
    a: float
    d: float
    offset: float
    lower: float
    upper: float
    velocity: float  # rad/s or m/s
    effort: float  # N m or N
    theta: float = 0.0


@dataclass(frozen=True)
class Joint:
    """A URDF joint; ``origin`` is the 4x4 parent-to-joint transform, the axis is always z."""

    name: str
    kind: str  # "revolute" | "prismatic" | "fixed"
    parent: str
    child: str
    origin: np.ndarray
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0
    effort: float = 0.0


# --- DH tables (docs/dvrk-kinematics.md) ---------------------------------------------------

# PSM Classic with large needle driver, modified DH. Velocity limits: yaw/pitch 1.5 rad/s,
# insertion 0.15 m/s, roll/wrist 3 rad/s. Efforts: yaw/pitch 5 N m, insertion 20 N (placeholders),
# roll/wrist 0.33/0.25/0.20 N m (the dVRK tool files' ftmax).
PSM_DH = (
    DHRow("outer_yaw", "R", PI2, 0.0, 0.0, PI2, -1.588, 1.588, 1.5, 5.0),
    DHRow("outer_pitch", "R", -PI2, 0.0, 0.0, -PI2, -0.925, 0.925, 1.5, 5.0),
    DHRow("outer_insertion", "P", PI2, 0.0, 0.0, -0.4318, 0.0, 0.240, 0.15, 20.0),
    DHRow("outer_roll", "R", 0.0, 0.0, 0.4162, 0.0, -4.538, 4.538, 3.0, 0.33),
    DHRow("outer_wrist_pitch", "R", -PI2, 0.0, 0.0, -PI2, -1.396, 1.396, 3.0, 0.25),
    DHRow("outer_wrist_yaw", "R", -PI2, 0.0091, 0.0, -PI2, -1.396, 1.396, 3.0, 0.20),
)
PSM_JAW_LIMITS = (-0.698, 1.396)  # rad; the jaw is not a joint of the model
# Tool-tip rotation after joint 6 (dVRK "tooltip-offset"), translation 0.
PSM_TOOL_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


def _mtm_dh(limits: tuple[tuple[float, float], ...]) -> tuple[DHRow, ...]:
    """MTM standard DH (all revolute), 3 rad/s everywhere; efforts are placeholders."""
    geo = (  # name, alpha, a, d, offset, effort
        ("outer_yaw", PI2, 0.0, 0.0, -PI2, 1.0),
        ("shoulder_pitch", 0.0, 0.2794, 0.0, -PI2, 1.0),
        ("elbow_pitch", -PI2, 0.3645, 0.0, PI2, 1.0),
        ("wrist_platform", PI2, 0.0, 0.1506, 0.0, 0.3),
        ("wrist_pitch", -PI2, 0.0, 0.0, 0.0, 0.3),
        ("wrist_yaw", PI2, 0.0, 0.0, -PI2, 0.3),
        ("wrist_roll", 0.0, 0.0, 0.0, PI2, 0.3),
    )
    return tuple(DHRow(n, "R", al, a, d, off, lo, hi, 3.0, eff)
                 for (n, al, a, d, off, eff), (lo, hi) in zip(geo, limits))


MTM_RIGHT_LIMITS = ((-1.134, 0.698), (-0.314, 1.134), (-0.873, 0.611), (-1.658, 3.578),
                    (-1.658, 3.229), (-0.785, 0.785), (-8.378, 7.854))
MTM_LEFT_LIMITS = ((-0.698, 1.134), (-0.262, 1.134)) + MTM_RIGHT_LIMITS[2:3] + \
    ((-3.578, 1.658),) + MTM_RIGHT_LIMITS[4:]
MTM_RIGHT_DH = _mtm_dh(MTM_RIGHT_LIMITS)
MTM_LEFT_DH = _mtm_dh(MTM_LEFT_LIMITS)

# Infant-surgery arm: 6-DOF Denso VS050-like manipulator, modified DH, q = 0 is the upright pose.
# Dimensions: shoulder height 0.345, upper arm 0.250, elbow offset 0.010, forearm 0.255,
# wrist centre to flange 0.070 (m). Limits: the VS050 catalogue ranges reduced by about 10 deg
# (wrist rolls to +-180 deg). Velocity 1.0 rad/s; efforts are placeholders.
INFANT_DH = (
    DHRow("joint1", "R", 0.0, 0.0, 0.345, 0.0, -160 * DEG, 160 * DEG, 1.0, 30.0),
    DHRow("joint2", "R", -PI2, 0.0, 0.0, -PI2, -110 * DEG, 110 * DEG, 1.0, 30.0),
    DHRow("joint3", "R", 0.0, 0.250, 0.0, -PI2, -110 * DEG, 140 * DEG, 1.0, 15.0),
    DHRow("joint4", "R", -PI2, 0.010, 0.255, 0.0, -180 * DEG, 180 * DEG, 1.0, 5.0),
    DHRow("joint5", "R", PI2, 0.0, 0.0, 0.0, -110 * DEG, 110 * DEG, 1.0, 5.0),
    DHRow("joint6", "R", -PI2, 0.0, 0.070, 0.0, -180 * DEG, 180 * DEG, 1.0, 3.0),
)
INFANT_DRIVE_LENGTH = 0.060  # m, flange face to the shaft axis (forceps drive unit)
INFANT_SHAFT_LENGTH = 0.250  # m
INFANT_SHAFT_DIAMETER = 0.0035  # m
INFANT_ROLL = ("forceps_roll", -270 * DEG, 270 * DEG, 3.0, 0.5)  # name, lower, upper, vel, effort


# --- homogeneous transforms ------------------------------------------------------------------

def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def trans(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def rpy_from_matrix(r: np.ndarray) -> tuple[float, float, float]:
    """URDF (roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll), robust near gimbal lock.

    Yaw comes from the first column (any yaw is exact when that column has no xy part); pitch
    and roll then come from the well-conditioned column/row of Rz(-yaw) R = Ry(pitch) Rx(roll).
    """
    r = np.asarray(r, dtype=float)[:3, :3]
    yaw = 0.0 if math.hypot(r[0, 0], r[1, 0]) < 1e-12 else math.atan2(r[1, 0], r[0, 0])
    rr = rot_z(-yaw)[:3, :3] @ r
    pitch = math.atan2(-rr[2, 0], rr[0, 0])
    roll = math.atan2(-rr[1, 2], rr[1, 1])
    back = (rot_z(yaw) @ rot_y(pitch) @ rot_x(roll))[:3, :3]
    err = np.abs(back - r).max()
    if err > 1e-12:
        raise ValueError(f"rpy reconstruction error {err:.3g}: not a rotation matrix?")
    return roll, pitch, yaw


# --- chains ----------------------------------------------------------------------------------

def modified_dh_chain(rows: tuple[DHRow, ...], base: str, links: list[str]) -> list[Joint]:
    """Joint i origin = RotX(alpha) TransX(a) RotZ(theta0) TransZ(d0); child link = DH frame i."""
    joints, parent = [], base
    for row, child in zip(rows, links):
        theta0 = row.theta + (row.offset if row.kind == "R" else 0.0)
        d0 = row.d + (row.offset if row.kind == "P" else 0.0)
        origin = rot_x(row.alpha) @ trans(x=row.a) @ rot_z(theta0) @ trans(z=d0)
        kind = "revolute" if row.kind == "R" else "prismatic"
        joints.append(Joint(row.name, kind, parent, child, origin,
                            row.lower, row.upper, row.velocity, row.effort))
        parent = child
    return joints


def standard_dh_chain(rows: tuple[DHRow, ...], base: str,
                      links: list[str]) -> tuple[list[Joint], np.ndarray]:
    """Joint i origin = fixed part of row i-1; returns joints and the last fixed part (frame n)."""
    joints, parent, fixed = [], base, np.eye(4)
    for row, child in zip(rows, links):
        joints.append(Joint(row.name, "revolute", parent, child, fixed,
                            row.lower, row.upper, row.velocity, row.effort))
        fixed = rot_z(row.theta + row.offset) @ trans(z=row.d) @ trans(x=row.a) @ rot_x(row.alpha)
        parent = child
    return joints, fixed


def _fk_modified(rows: tuple[DHRow, ...], q: np.ndarray) -> list[np.ndarray]:
    """DH frames 1..n in the base frame (used for the generator's own checks)."""
    frames, t = [], np.eye(4)
    for row, qi in zip(rows, q):
        theta = row.theta + row.offset + qi if row.kind == "R" else row.theta
        d = row.d if row.kind == "R" else row.d + row.offset + qi
        t = t @ rot_x(row.alpha) @ trans(x=row.a) @ rot_z(theta) @ trans(z=d)
        frames.append(t)
    return frames


def psm_shaft_frame() -> np.ndarray:
    """``shaft_tip`` in DH frame 4: identity, or a flip about x if z4 pointed toward the RCM.

    Checks numerically that the line (origin of frame 4, z4) contains the RCM and that z4 is the
    direction in which insertion moves the wrist (distal).
    """
    rng = np.random.default_rng(0)
    lo = np.array([r.lower for r in PSM_DH])
    hi = np.array([r.upper for r in PSM_DH])
    signs = set()
    for _ in range(20):
        q = rng.uniform(lo, hi)
        f4 = _fk_modified(PSM_DH, q)[3]
        p, z = f4[:3, 3], f4[:3, 2]
        if np.linalg.norm(np.cross(p, z)) > 1e-12:
            raise AssertionError("PSM shaft line misses the RCM")
        h = 1e-3
        q2 = q.copy()
        q2[2] += h
        dp = _fk_modified(PSM_DH, q2)[3][:3, 3] - p
        signs.add(bool(dp @ z > 0))
    if len(signs) != 1:
        raise AssertionError("PSM insertion direction is inconsistent")
    return np.eye(4) if signs.pop() else rot_x(math.pi)


# --- URDF text -------------------------------------------------------------------------------

def _num(x: float) -> str:
    """Shortest round-trip float text; values below 1e-12 become 0."""
    x = float(x)
    if abs(x) < 1e-12:
        return "0"
    return repr(x)


def _origin(t: np.ndarray) -> str:
    xyz = " ".join(_num(v) for v in t[:3, 3])
    rpy = " ".join(_num(v) for v in rpy_from_matrix(t))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


_INERTIAL = ('    <inertial>\n      <origin xyz="0 0 0" rpy="0 0 0"/>\n      <mass value="0.01"/>\n'
             '      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>\n'
             '    </inertial>\n')


def render(robot: str, comment: str, joints: list[Joint], root: str) -> str:
    """URDF text: root link, then per joint its child link and the joint.

    Links moved by a joint get a placeholder inertial (0.01 kg, kinematics only); the root and
    fixed-frame links are massless.
    """
    out = ['<?xml version="1.0"?>\n', f"<!--\n{comment.rstrip()}\n-->\n",
           f'<robot name="{robot}">\n', f'  <link name="{root}"/>\n']
    for j in joints:
        if j.kind == "fixed":
            out.append(f'  <link name="{j.child}"/>\n')
        else:
            out.append(f'  <link name="{j.child}">\n{_INERTIAL}  </link>\n')
        out.append(f'  <joint name="{j.name}" type="{j.kind}">\n'
                   f'    <parent link="{j.parent}"/>\n    <child link="{j.child}"/>\n'
                   f"    {_origin(j.origin)}\n")
        if j.kind != "fixed":
            out.append('    <axis xyz="0 0 1"/>\n'
                       f'    <limit lower="{_num(j.lower)}" upper="{_num(j.upper)}" '
                       f'velocity="{_num(j.velocity)}" effort="{_num(j.effort)}"/>\n')
        out.append("  </joint>\n")
    out.append("</robot>\n")
    return "".join(out)


def _fixed(name: str, parent: str, origin: np.ndarray) -> Joint:
    return Joint(f"{name}_joint", "fixed", parent, name, origin)


_HEADER = "Generated by controllers/models/generate_urdf.py from DH tables; do not edit by hand."


def psm_urdf() -> str:
    links = [f"psm_link{i}" for i in range(1, 7)]
    joints = modified_dh_chain(PSM_DH, "psm_base", links)
    joints.append(_fixed("shaft_tip", "psm_link4", psm_shaft_frame()))
    tool = np.eye(4)
    tool[:3, :3] = PSM_TOOL_R
    joints.append(_fixed("tool_tip", "psm_link6", tool))
    comment = f"""{_HEADER}
dVRK PSM (Classic, large needle driver), sawIntuitiveResearchKit modified DH
(T_i = RotX(alpha) TransX(a) RotZ(theta) TransZ(d); revolute theta = q + offset, prismatic
d = q + offset). Units: m, rad, s, N, N m.
Root link psm_base is the remote centre of motion (RCM); psm_linkI is DH frame I.
shaft_tip: DH frame 4 (after the roll joint, on the wrist pitch axis), z along the shaft
pointing distally; the shaft line passes through the RCM for all q. Its origin lies
q3 - 0.0156 m beyond the RCM (0.4318 - 0.4162 = 0.0156).
tool_tip: DH frame 6 rotated by rows [0,-1,0],[0,0,1],[-1,0,0], translation 0.
The jaw (limits {PSM_JAW_LIMITS[0]} .. {PSM_JAW_LIMITS[1]} rad) is not a joint of this model.
Velocity limits: yaw/pitch 1.5 rad/s, insertion 0.15 m/s, roll/wrist 3 rad/s.
Efforts: yaw/pitch 5 N m and insertion 20 N are placeholders; roll/wrist 0.33/0.25/0.20 N m.
Inertias are placeholders (kinematics only)."""
    return render("psm", comment, joints, "psm_base")


def mtm_urdf(side: str) -> str:
    rows = MTM_RIGHT_DH if side == "right" else MTM_LEFT_DH
    links = [f"mtm_link{i}" for i in range(1, 8)]
    joints, last = standard_dh_chain(rows, "mtm_base", links)
    joints.append(_fixed("tool_tip", "mtm_link7", last))
    comment = f"""{_HEADER}
dVRK MTM ({'MTMR' if side == 'right' else 'MTML'}), standard DH
(T_i = RotZ(q + offset) TransZ(d) TransX(a) RotX(alpha)), 7 revolute joints.
Units: m, rad, s, N m. Root link mtm_base is DH frame 0.
mtm_linkI is DH frame I-1 rotated by q_I about its z axis (not DH frame I);
tool_tip is DH frame 7. The gripper is not a joint of this model.
Velocity limits 3 rad/s; efforts and inertias are placeholders."""
    return render(f"mtm_{side}", comment, joints, "mtm_base")


def infant_urdf() -> str:
    links = [f"link{i}" for i in range(1, 7)]
    joints = modified_dh_chain(INFANT_DH, "base_link", links)
    name, lo, hi, vel, eff = INFANT_ROLL
    mount = trans(z=INFANT_DRIVE_LENGTH) @ rot_y(PI2)
    joints.append(Joint(name, "revolute", "link6", "forceps_link", mount, lo, hi, vel, eff))
    tip = trans(z=INFANT_SHAFT_LENGTH)
    joints.append(_fixed("shaft_base", "forceps_link", np.eye(4)))
    joints.append(_fixed("shaft_tip", "forceps_link", tip))
    joints.append(_fixed("tool_tip", "forceps_link", tip))
    comment = f"""{_HEADER}
Infant-surgery arm (Marinho et al., ICRA 2019): a 6-DOF industrial manipulator plus a forceps
roll joint, 7 DOF. No public kinematic model of the paper's robot exists; these numbers are a
plausible stand-in based on the Denso VS050 (the arm used by the University of Tokyo SmartArm).
Units: m, rad, s, N m.
Joints 1-6: modified DH (T_i = RotX(alpha) TransX(a) RotZ(q + offset) TransZ(d)); linkI is DH
frame I, base_link is DH frame 0 (z up) and q = 0 is the upright pose. Geometry: shoulder
height 0.345, upper arm 0.250, elbow offset 0.010, forearm 0.255, wrist centre to flange 0.070.
link6 is the flange frame (z normal to the flange).
Joint 7 (forceps_roll): the forceps drive unit is {INFANT_DRIVE_LENGTH} m long along the flange
z axis; the shaft leaves it along the flange x axis (perpendicular to the flange axis, so
joints 6 and 7 are not collinear and the arm is genuinely redundant). forceps_roll rotates
about the shaft axis, which is forceps_link's z axis.
Shaft: straight, diameter {INFANT_SHAFT_DIAMETER} m, length {INFANT_SHAFT_LENGTH} m.
shaft_base: proximal shaft end (origin of forceps_link, on the roll axis).
shaft_tip: distal shaft end, z along the shaft pointing distally.
tool_tip: same point and orientation as shaft_tip.
Limits: VS050-like ranges reduced to sensible values (deg): J1 +-160, J2 +-110,
J3 -110..140, J4 +-180, J5 +-110, J6 +-180; forceps roll +-270.
Velocity limits: joints 1-6 1.0 rad/s, forceps roll 3 rad/s. Efforts and inertias are
placeholders (kinematics only)."""
    return render("infant_arm", comment, joints, "base_link")


GENERATORS = {
    "psm.urdf": psm_urdf,
    "mtm_right.urdf": lambda: mtm_urdf("right"),
    "mtm_left.urdf": lambda: mtm_urdf("left"),
    "infant_arm.urdf": infant_urdf,
}


def write_all(out_dir: pathlib.Path = HERE) -> list[pathlib.Path]:
    """Write every URDF into ``out_dir``; returns the paths written."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fname, gen in GENERATORS.items():
        path = out_dir / fname
        path.write_text(gen(), encoding="utf-8")
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=HERE, help="output directory")
    args = parser.parse_args(argv)
    for path in write_all(args.out):
        print(path)


if __name__ == "__main__":
    main()
