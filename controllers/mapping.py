"""Master-to-slave motion mapping in the manner of the dVRK teleoperation component.

Translation is incremental and scaled from the reference poses captured when following starts
and on every clutch release: ``p_s = p_s0 + scale * R_registration @ (p_m - p_m0)``, so a
re-capture never makes the target jump. Orientation is absolute once aligned:
``q_s = q_reg * q_m * q_tool_offset`` (Hamilton product, quaternions (w, x, y, z)), where
``q_reg`` is the quaternion of ``R_registration`` (master base frame -> slave base / camera frame)
and ``q_tool_offset`` maps the master handle frame onto the slave tool frame. A misaligned
capture therefore gives an orientation step equal to ``alignment_error``; the caller gates
following on it (5 deg in the dVRK).

The per-cycle methods (``target``, ``mapped_orientation``, ``alignment_error``) compute in plain
floats: on 3- and 4-vectors numpy's per-call cost is larger than the arithmetic. They take arrays
or sequences and return arrays (tests/test_mapping.py checks them against the matrix form).
"""
from __future__ import annotations

import math

import numpy as np

from controllers.quaternion import from_matrix, hamiplus4, haminus4, to_matrix

_IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])


def _finite(*arrays: np.ndarray) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


def _floats(a) -> list[float]:
    """The entries of a 1-D array or sequence as plain floats."""
    return a.tolist() if type(a) is np.ndarray else np.asarray(a, dtype=float).tolist()


def _unit4(q) -> tuple[float, float, float, float]:
    """A 4-vector divided by its norm; ValueError for a zero (or non-finite) norm."""
    w, x, y, z = _floats(q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 1e-9:
        raise ValueError("master_quat has zero norm")
    return w / n, x / n, y / n, z / n


class MotionMapping:
    """Scaled, registered master-to-slave pose mapping with clutch re-capture."""

    def __init__(self, scale: float, R_registration: np.ndarray | None = None,
                 q_tool_offset: np.ndarray | None = None):
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"scale must be finite and > 0, got {scale}")
        R = np.eye(3) if R_registration is None else np.asarray(R_registration, dtype=float)
        q_off = _IDENTITY_Q if q_tool_offset is None else np.asarray(q_tool_offset, dtype=float)
        if R.shape != (3, 3) or not _finite(R) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0.0:
            raise ValueError("R_registration must be a rotation matrix")
        if q_off.shape != (4,) or not _finite(q_off) or abs(np.linalg.norm(q_off) - 1.0) > 1e-6:
            raise ValueError("q_tool_offset must be a unit quaternion (w, x, y, z)")
        self.scale = float(scale)
        self.q_reg = from_matrix(R)
        self._R = to_matrix(self.q_reg)      # re-orthonormalised, consistent with q_reg
        self.q_tool_offset = q_off / np.linalg.norm(q_off)
        # q_reg * q_m * q_off == hamiplus4(q_reg) @ haminus4(q_off) @ q_m
        self._M = hamiplus4(self.q_reg) @ haminus4(self.q_tool_offset)
        self._Mf = tuple(tuple(row) for row in self._M.tolist())     # the same, in floats
        self._Rf = tuple(tuple(row) for row in self._R.tolist())
        # R_registration.T as nested tuples (immutable: handed out without a copy)
        self.R_master_from_slave_rows = tuple(tuple(row) for row in self._R.T.tolist())
        self._p_m0: np.ndarray | None = None
        self._p_s0: np.ndarray | None = None
        self._p_m0f = self._p_s0f = (0.0, 0.0, 0.0)
        self.capture_alignment_error = math.nan

    @property
    def R_registration(self) -> np.ndarray:
        """Rotation from the master base frame to the slave base (camera) frame."""
        return self._R.copy()

    @property
    def R_master_from_slave(self) -> np.ndarray:
        """``R_registration.T``: rotates slave-frame vectors (tracking error) into the master frame."""
        return self._R.T.copy()

    @property
    def captured(self) -> bool:
        return self._p_m0 is not None

    def mapped_orientation(self, master_quat: np.ndarray) -> np.ndarray:
        """``q_reg * q_m * q_tool_offset`` (unit; ``master_quat`` is normalised first)."""
        return np.array(self._mapped(master_quat))

    def _mapped(self, master_quat) -> list[float]:
        w, x, y, z = _unit4(master_quat)
        (a0, b0, c0, d0), (a1, b1, c1, d1), (a2, b2, c2, d2), (a3, b3, c3, d3) = self._Mf
        return [a0 * w + b0 * x + c0 * y + d0 * z, a1 * w + b1 * x + c1 * y + d1 * z,
                a2 * w + b2 * x + c2 * y + d2 * z, a3 * w + b3 * x + c3 * y + d3 * z]

    def capture(self, master_pos: np.ndarray, master_quat: np.ndarray,
                slave_pos: np.ndarray, slave_quat: np.ndarray) -> None:
        """Store the reference poses (follow start, clutch release); records the alignment error."""
        pm, qm = np.asarray(master_pos, dtype=float), np.asarray(master_quat, dtype=float)
        ps, qs = np.asarray(slave_pos, dtype=float), np.asarray(slave_quat, dtype=float)
        if pm.shape != (3,) or ps.shape != (3,) or qm.shape != (4,) or qs.shape != (4,):
            raise ValueError("expected positions (3,) and quaternions (4,)")
        if not _finite(pm, qm, ps, qs):
            raise ValueError("capture needs finite poses")
        if not (np.linalg.norm(qm) > 1e-9 and np.linalg.norm(qs) > 1e-9):
            raise ValueError("zero-norm quaternion")
        self._p_m0 = pm.copy()
        self._p_s0 = ps.copy()
        self._p_m0f, self._p_s0f = tuple(pm.tolist()), tuple(ps.tolist())
        self.capture_alignment_error = self.alignment_error(qm, qs)

    def target(self, master_pos: np.ndarray, master_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Desired slave pose ``(position (3,), quaternion (4,))`` for the current master pose.

        Inputs are not checked for finiteness (the caller does); finite inputs give finite outputs.
        """
        if self._p_m0 is None:
            raise RuntimeError("capture() must be called before target()")
        x, y, z = _floats(master_pos)
        m0, s0, k = self._p_m0f, self._p_s0f, self.scale
        dx, dy, dz = x - m0[0], y - m0[1], z - m0[2]
        (a0, b0, c0), (a1, b1, c1), (a2, b2, c2) = self._Rf
        p = np.array([s0[0] + k * (a0 * dx + b0 * dy + c0 * dz), s0[1] + k * (a1 * dx + b1 * dy + c1 * dz),
                      s0[2] + k * (a2 * dx + b2 * dy + c2 * dz)])
        return p, np.array(self._mapped(master_quat))

    def alignment_error(self, master_quat: np.ndarray, slave_quat: np.ndarray) -> float:
        """Angle (rad, [0, pi]) between the mapped master orientation and the slave orientation."""
        bw, bx, by, bz = _floats(slave_quat)
        if not bw * bw + bx * bx + by * by + bz * bz > 1e-18:
            raise ValueError("slave_quat has zero norm")
        aw, ax, ay, az = self._mapped(master_quat)
        # e = conj(a) * b: the relative rotation (any norm)
        ew = aw * bw + ax * bx + ay * by + az * bz
        ex = aw * bx - ax * bw - ay * bz + az * by
        ey = aw * by + ax * bz - ay * bw - az * bx
        ez = aw * bz - ax * by + ay * bx - az * bw
        # atan2 form: accurate for small angles (acos of the dot product is not), sign-invariant
        return 2.0 * math.atan2(math.sqrt(ex * ex + ey * ey + ez * ez), abs(ew))
