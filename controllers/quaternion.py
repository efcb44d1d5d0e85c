"""Unit-quaternion helpers in the paper's notation: vec4 = (w, x, y, z), Hamilton product.

``hamiplus4(a) @ vec4(b) == vec4(a * b)`` and ``haminus4(b) @ vec4(a) == vec4(a * b)``;
``C4`` is the conjugation matrix. All functions take and return plain numpy arrays.
"""
from __future__ import annotations

import math

import numpy as np

C4 = np.diag([1.0, -1.0, -1.0, -1.0])


def hamiplus4(a: np.ndarray) -> np.ndarray:
    w, x, y, z = a
    return np.array([[w, -x, -y, -z],
                     [x, w, -z, y],
                     [y, z, w, -x],
                     [z, -y, x, w]])


def haminus4(b: np.ndarray) -> np.ndarray:
    w, x, y, z = b
    return np.array([[w, -x, -y, -z],
                     [x, w, z, -y],
                     [y, -z, w, x],
                     [z, y, -x, w]])


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b."""
    return hamiplus4(a) @ b


def conj(a: np.ndarray) -> np.ndarray:
    return a * np.array([1.0, -1.0, -1.0, -1.0])


def normalize(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a)


def from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif m00 > m11 and m00 > m22:
        s = 2.0 * np.sqrt(1.0 + m00 - m11 - m22)
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif m11 > m22:
        s = 2.0 * np.sqrt(1.0 + m11 - m00 - m22)
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m22 - m00 - m11)
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> quaternion (w, x, y, z) exactly as ``pinocchio.Quaternion(R)`` gives it
    (Eigen's ``Quaternion(Matrix3)``, Shoemake's form of Shepperd's method), bit for bit, without
    the pinocchio call (with pinocchio 4.1 / eigenpy 3.13 it leaks 80 B per call for a C-ordered R).

    Pivot: w when the trace is > 0 (then w >= 1/2), else the axis of the largest diagonal entry
    (then that component is >= 1/2): the divisor is never small, so no cancellation near identity
    or near 180 deg. Hemisphere (kept from pinocchio, so nothing downstream changes): w > 0 when the
    trace is > 0, else the pivot component is > 0 and w may be negative (rotations of 120 deg or
    more). Not renormalised (R is orthonormal to rounding). ``from_matrix`` is the w >= 0,
    normalised variant for registration matrices.

    Plain floats, one allocation: a kinematics update calls this every cycle.
    """
    return np.array(quat_from_rotation_floats(R.tolist()))


def quat_from_rotation_floats(R) -> tuple[float, float, float, float]:
    """``from_rotation`` on a rotation given as three rows of plain floats; returns (w, x, y, z)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R
    t = m00 + (m11 + m22)  # Eigen's unrolled trace sums this way (the last bit of w depends on it)
    if t > 0.0:
        t = math.sqrt(t + 1.0)
        w = 0.5 * t
        t = 0.5 / t
        return (w, (m21 - m12) * t, (m02 - m20) * t, (m10 - m01) * t)
    if m11 > m00:
        i = 2 if m22 > m11 else 1
    else:
        i = 2 if m22 > m00 else 0
    if i == 0:
        t = math.sqrt(m00 - m11 - m22 + 1.0)
        x = 0.5 * t
        t = 0.5 / t
        return ((m21 - m12) * t, x, (m10 + m01) * t, (m20 + m02) * t)
    if i == 1:
        t = math.sqrt(m11 - m22 - m00 + 1.0)
        y = 0.5 * t
        t = 0.5 / t
        return ((m02 - m20) * t, (m01 + m10) * t, y, (m21 + m12) * t)
    t = math.sqrt(m22 - m00 - m11 + 1.0)
    z = 0.5 * t
    t = 0.5 / t
    return ((m10 - m01) * t, (m02 + m20) * t, (m12 + m21) * t, z)


def to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate(([np.cos(angle / 2.0)], np.sin(angle / 2.0) * axis))


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle (rad, in [0, pi]) between the orientations a and b (sign-invariant); 0 when
    either has a zero or non-finite norm. Plain floats (called every cycle by the speed cap)."""
    aw, ax, ay, az = a.tolist() if type(a) is np.ndarray else a
    bw, bx, by, bz = b.tolist() if type(b) is np.ndarray else b
    den = math.sqrt(aw * aw + ax * ax + ay * ay + az * az) * math.sqrt(bw * bw + bx * bx + by * by + bz * bz)
    c = abs(aw * bw + ax * bx + ay * by + az * bz) / den if den else math.nan
    return 2.0 * math.acos(min(1.0, c))   # min(1.0, nan) is 1.0: a NaN gives 0, as numpy's arccos form did


def slerp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The orientation a fraction ``s`` in [0, 1] of the way from a to b along the shorter arc."""
    b = b if float(np.dot(a, b)) >= 0.0 else -b
    c = min(1.0, float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))
    th = math.acos(c)
    if th < 1e-9:
        return normalize(a + s * (b - a))
    return normalize((math.sin((1.0 - s) * th) * a + math.sin(s * th) * b) / math.sin(th))


def switching_error(r: np.ndarray, r_d: np.ndarray) -> tuple[np.ndarray, float]:
    """The paper's switching rotation error r~ = r* r_d -/+ 1 and the sign used (-1 or +1).

    Picks the closer of r and -r so the controller never unwinds (Sec. IV-A.4).
    """
    e = mul(conj(r), r_d)
    minus = e - np.array([1.0, 0.0, 0.0, 0.0])
    plus = e + np.array([1.0, 0.0, 0.0, 0.0])
    if np.dot(minus, minus) < np.dot(plus, plus):
        return minus, -1.0
    return plus, 1.0


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
