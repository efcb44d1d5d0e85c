"""Per-cycle recording into preallocated arrays (the publish phase), and metrics computed after
the run from the recorded encoder readings (off the critical path).

Every reported distance and violation is computed from the *measured* joint positions, as the
paper computed them from the robots' encoders; the controller's own view (at the setpoints) is
kept too.
"""
from __future__ import annotations

import math

import numpy as np

from controllers.constraints import RESTRICTED



MAX_ROWS = 600_000  # about 400 MB for two 7-DOF arms and 40 VFI rows; longer runs are decimated to fit

# The per-cycle arrays of a Recorder, in the order of a CycleRecord's fields (the MCAP reader,
# bridge.recording, fills the same ones).
ARRAYS = ("t", "q_cmd", "q_meas", "qdot", "t_d", "r_d", "state", "force", "master_pos", "dist",
          "step_us", "qp_ok", "qp_daqp")


def decimation(cycles: int) -> int:
    """Record every ``decimation(cycles)``-th cycle of a run of ``cycles`` so that it fits in MAX_ROWS."""
    return -(-max(1, int(cycles)) // MAX_ROWS)  # ceil


class Recorder:
    """Fixed-capacity arrays, one row per recorded cycle, allocated once, filled from the
    bridge's cycle records (``record``). A run longer than MAX_ROWS cycles records every
    ``every``-th cycle; when full, recording stops. ``bridge`` gives the shape (any object with
    ``kins``, ``pairs`` and ``qp``); ``Recorder.of_shape`` makes one without a bridge (the MCAP
    reader fills one from a recording, so plots and summaries read the same structure)."""

    def __init__(self, bridge, capacity: int):
        nq = sum(k.n for k in bridge.kins)
        self._allocate(nq, len(bridge.kins), len(bridge.pairs), bridge.qp.m, capacity)
        self.cols = bridge.qp.cols

    @classmethod
    def of_shape(cls, n_joints: int, n_robots: int, n_pairs: int, n_rows: int, capacity: int,
                 cols=None) -> "Recorder":
        self = cls.__new__(cls)
        self._allocate(n_joints, n_robots, n_pairs, n_rows, capacity)
        self.cols = cols
        return self

    def _allocate(self, nq: int, R: int, P: int, m: int, capacity: int) -> None:
        capacity = max(1, int(capacity))
        self.every = decimation(capacity)
        self.capacity = -(-capacity // self.every)
        self.n = 0
        self._k = 0
        self.full = False
        c = self.capacity
        self.t = np.zeros(c)
        self.q_cmd = np.zeros((c, nq))
        self.q_meas = np.full((c, nq), np.nan)
        self.qdot = np.zeros((c, nq))
        self.dist = np.full((c, m), np.nan)
        self.t_d = np.zeros((c, R, 3))
        self.r_d = np.zeros((c, R, 4))
        self.state = np.zeros((c, P), dtype=np.int8)
        self.force = np.zeros((c, P, 3))
        self.master_pos = np.full((c, P, 3), np.nan)
        self.step_us = np.zeros(c)
        self.qp_ok = np.zeros(c, dtype=bool)
        self.qp_daqp = np.zeros(c, dtype=bool)

    def record(self, rec) -> None:
        """Copy one cycle record (``bridge.cycle.CycleRecord``) into the next row."""
        self._k += 1
        if self.every > 1 and (self._k - 1) % self.every:
            return
        i = self.n
        if i >= self.capacity:
            self.full = True
            return
        self.t[i] = rec.t
        self.q_cmd[i] = rec.q_cmd
        self.q_meas[i] = rec.q_meas
        self.qdot[i] = rec.qdot
        self.dist[i] = rec.dist
        self.t_d[i] = rec.t_d
        self.r_d[i] = rec.r_d
        self.state[i] = rec.state
        self.force[i] = rec.force
        self.master_pos[i] = rec.master_pos
        self.step_us[i] = rec.qp_step_us
        self.qp_ok[i] = rec.qp_ok
        self.qp_daqp[i] = rec.qp_solver == "daqp"
        self.n = i + 1

    # ------------------------------------------------------------------ after the run
    def encoder_metrics(self, bridge, every: int = 1) -> dict:
        """Tip positions and constraint distances (m) from the measured joints, every ``every``
        recorded cycles, on copies of the bridge's kinematics (call after the loop has stopped:
        the constraints' own slack buffers are reused). ``bridge``: anything with the ``kins``
        and ``qp`` of the run (a Bridge, or a scene rebuilt from a recording's workcell)."""
        idx = np.arange(0, self.n, max(1, every))
        kins, qp = [k.clone() for k in bridge.kins], bridge.qp  # own pinocchio Data, not the loop's
        tips = np.full((len(idx), len(kins), 3), np.nan)
        dist = np.full((len(idx), qp.m), np.nan)
        blocks = [(c, int(qp.row0[i]), np.zeros((c.rows, qp.n)), np.zeros(c.rows), np.zeros(c.rows))
                  for i, c in enumerate(qp.constraints)]
        for j, i in enumerate(idx):
            q = self.q_meas[i]
            if not np.isfinite(q).all():
                continue
            for r, (k, s) in enumerate(zip(kins, qp.cols)):
                k.update(q[s])
                tips[j, r] = k.t
            for c, r0, Wc, wc, dc in blocks:
                Wc[:] = 0.0
                c.evaluate(kins, Wc, wc, dc)
                dist[j, r0:r0 + c.rows] = dc
        return {"idx": idx, "t": self.t[idx], "tips": tips, "dist": dist}


def constraint_summary(qp, dist: np.ndarray) -> dict:
    """``{name: {min_distance_mm, max_violation_mm, d_safe_mm, zone}}`` from distances (m) per row."""
    out = {}
    row = 0
    for c in qp.constraints:
        for r in range(c.rows):
            name = c.names[r]
            col = dist[:, row]
            col = col[np.isfinite(col)]
            if col.size == 0 or (c.reported_rows is not None and r not in c.reported_rows):
                row += 1
                continue
            if c.zone == RESTRICTED:
                viol = np.maximum(0.0, c.d_safe - col)
            else:
                viol = np.maximum(0.0, col - c.d_safe)
            out[name] = {"min_distance_mm": round(float(col.min()) * 1e3, 4),
                         "max_distance_mm": round(float(col.max()) * 1e3, 4),
                         "max_violation_mm": round(float(viol.max()) * 1e3, 5),
                         "d_safe_mm": round(c.d_safe * 1e3, 4), "zone": c.zone}
            row += 1
    return out


def joint_limit_summary(bridge, q_meas: np.ndarray) -> dict:
    out = {}
    for jl in bridge.qp.joint_limits:
        k, s = bridge.kins[jl.robot], bridge.qp.cols[jl.robot]
        q = q_meas[:, s]
        q = q[np.isfinite(q).all(axis=1)]
        if len(q) == 0:
            continue
        margin = np.minimum(q - k.q_min, k.q_max - q)
        out[jl.name] = {"min_margin": round(float(margin.min()), 6),
                        "max_violation": round(float(max(0.0, -margin.min())), 9)}
    return out


def summarize_series(x: np.ndarray, final_window: int = 250) -> dict:
    """max, rms and final (mean over the last ``final_window`` samples: hand tremor averaged out)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"max": None, "rms": None, "final": None}
    return {"max": float(x.max()), "rms": float(math.sqrt(float(np.mean(x * x)))),
            "final": float(np.mean(x[-final_window:]))}
