"""The per-cycle output of the bridge: one preallocated record that ``Bridge.update`` and
``Bridge.write`` fill, and that the recorder and telemetry read (they read nothing else).

A short ring of the last records is kept (no per-cycle allocation: the slots are reused); a fault
event carries copies of them, like libfranka's control-exception log.
"""
from __future__ import annotations

import numpy as np

FAULT_LOG_CYCLES = 8  # cycle records a fault event carries (the cycles before it, and its own)


ARRAYS = ("q_cmd", "q_meas", "qdot", "t_d", "r_d", "state", "force", "master_pos", "dist")


class CycleRecord:
    """What one cycle produced (SI units; ``nan`` where there was no value)."""

    __slots__ = ("t", "cycle", "q_cmd", "q_meas", "qdot", "t_d", "r_d", "state", "force",
                 "master_pos", "dist", "qp_ok", "qp_status", "qp_solver", "qp_step_us", "qp_iterations")

    def __init__(self, n_joints: int, n_robots: int, n_pairs: int, n_rows: int = 0):
        self.t = 0.0
        self.cycle = 0
        self.q_cmd = np.zeros(n_joints)            # rad or m, the setpoints sent
        self.q_meas = np.full(n_joints, np.nan)    # rad or m, the encoders (nan: no valid reading)
        self.qdot = np.zeros(n_joints)             # rad/s or m/s, the QP's joint velocities
        self.t_d = np.zeros((n_robots, 3))         # m, desired tool positions
        self.r_d = np.zeros((n_robots, 4))         # desired tool orientations (w, x, y, z)
        self.state = np.zeros(n_pairs, dtype=np.int8)
        self.force = np.zeros((n_pairs, 3))        # N, master force (master base frame)
        self.master_pos = np.full((n_pairs, 3), np.nan)
        self.dist = np.full(n_rows, np.nan)        # m or rad, VFI distance per row at the setpoints
        self.qp_ok = False                         # a QP step ran this cycle and succeeded
        self.qp_status = ""                        # "" when no QP step ran
        self.qp_solver = ""
        self.qp_step_us = 0.0
        self.qp_iterations = 0

    def copy_from(self, other: "CycleRecord") -> None:
        """Overwrite this record with ``other`` (no allocation)."""
        self.t, self.cycle = other.t, other.cycle
        for name in ARRAYS:
            np.copyto(getattr(self, name), getattr(other, name))
        self.qp_ok, self.qp_status, self.qp_solver = other.qp_ok, other.qp_status, other.qp_solver
        self.qp_step_us, self.qp_iterations = other.qp_step_us, other.qp_iterations

    def as_dict(self) -> dict:
        """Plain values (for a fault event's log and for JSON)."""
        out = {name: getattr(self, name) for name in self.__slots__}
        for k, v in out.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist()
        return out


class CycleLog:
    """A ring of ``size`` records; ``current`` is the one being filled this cycle."""

    def __init__(self, n_joints: int, n_robots: int, n_pairs: int, size: int = FAULT_LOG_CYCLES,
                 n_rows: int = 0):
        self.slots = [CycleRecord(n_joints, n_robots, n_pairs, n_rows) for _ in range(size)]
        self.k = 0
        self.filled = 0
        self.current = self.slots[0]

    def advance(self) -> None:
        """Start the next cycle's record, seeded with this one (values that a cycle does not
        rewrite, such as a held setpoint, carry over)."""
        prev = self.current
        self.filled = min(len(self.slots), self.filled + 1)
        self.k = (self.k + 1) % len(self.slots)
        self.current = self.slots[self.k]
        self.current.copy_from(prev)

    def last(self) -> list[dict]:
        """The filled records, oldest first, with the current one last (copies)."""
        n = len(self.slots)
        order = [self.slots[(self.k - i) % n] for i in range(min(n, self.filled + 1))][::-1]
        return [r.as_dict() for r in order]
