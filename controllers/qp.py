"""The paper's Problem (6) for N >= 1 robots, solved by OSQP.

    min_qdot  sum_i w_i F_i     s.t.  W qdot <= w,   lb <= qdot <= ub
    F_i = alpha ||J_t,i qdot_i + eta t~_i||^2 + (1 - alpha) ||J_r~,i qdot_i + eta r~_i||^2
          + ||Lambda_i qdot_i||^2

with w = (beta, 1 - beta) for two robots (a weight per robot for more), the switching rotation
error r~ (``quaternion.switching_error``) and its Jacobian J_r~ = haminus4(r_d) C4 J_r.
Because haminus4(r_d) and C4 are orthogonal, J_r~^T J_r~ = J_r^T J_r = J_w^T J_w / 4, which the
assembly uses; tests check it against the explicit form.

Performance: the sparsity patterns of P (block diagonal, dense blocks) and
A = [W; I] (each row dense over the robots it involves) are fixed at setup; each cycle only
numeric arrays are written in place and passed to OSQP in pattern order. P = S^T S + diag(w
Lambda^2) with S the stacked, pre-scaled tip Jacobians (one product, one gather); each constraint
writes 6-vector gradients per robot frame and one product per robot turns them into W; A's data
is one gather from W; one sum over one buffer checks everything the solver sees for NaN and inf.
``tests/test_qp_spec.py`` holds the plain reference assembly this must equal.

``QPConfig.solver = "daqp"`` solves every step with DAQP's model instead (warm-started from the
previous active set; exact; no fallback), certified the same way.

Hard constraints: OSQP meets constraints only to its tolerance, so the solver sees w tightened by
``margin`` and the returned solution is then certified: if any row still exceeds w by more than
``tolerance`` the solution is scaled back towards zero (feasible when w >= 0) until it holds.
ADMM can stall on degenerate active sets; when OSQP returns no acceptable solution the same
tightened problem is solved by DAQP (a dense dual active-set method) and certified the same way.
Every failure (infeasible, time limit, iteration limit, non-finite data) gives ``ok=False``,
an explicit ``status`` and qdot = 0 (hold), never an exception.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from . import kernels
from . import quaternion as Q
from .constraints import Constraint, JointLimits

_S = osqp.SolverStatus
OSQP_INFTY = 1e30
# Bound on |d2 g / dq2| for every row here (g in m or m^2, q in rad or m): about 10x the largest
# curvature of a tip or shaft distance of these arms. Caps the drift compensation (kernels.py).
DRIFT_CURVATURE_BOUND = 10.0
# A joint displacement between two steps longer than this many periods at full joint speed is a
# jump (a re-enable that re-captured the setpoint), not a step: no drift compensation across it.
JUMP_PERIODS = 1.5
SOLVERS = ("osqp", "daqp")
# DAQP exit flags (daqp's documentation): 1 optimal, 2 soft optimal; failures by name
_DAQP_STATUS = {-1: "infeasible", -3: "unbounded", -4: "max_iterations", -7: "time_limit"}
_STATUS_NAMES = {-1: "fallback_failed", _S.OSQP_PRIMAL_INFEASIBLE: "infeasible", _S.OSQP_PRIMAL_INFEASIBLE_INACCURATE: "infeasible",
                 _S.OSQP_DUAL_INFEASIBLE: "unbounded", _S.OSQP_DUAL_INFEASIBLE_INACCURATE: "unbounded",
                 _S.OSQP_MAX_ITER_REACHED: "max_iterations", _S.OSQP_TIME_LIMIT_REACHED: "time_limit",
                 }


def rotation_term(r: np.ndarray, r_d: np.ndarray) -> tuple[float, list[float], float]:
    """Switching sign sigma, g with J_r~^T r~ = J_w^T g, and the rotation error angle (rad).

    With r~ = r* r_d + sigma (sigma = -1 when r and r_d are on the same hemisphere), and
    haminus4(b)^T a = a b* for unit b, J_r~^T r~ = J_w^T (0.5 sigma vec3(r_d r*)).
    """
    return rotation_term_floats(r.tolist(), r_d.tolist())


def rotation_term_floats(r, r_d) -> tuple[float, list[float], float]:
    """``rotation_term`` on quaternions given as 4 plain floats each (w, x, y, z): a few dozen
    flops are cheaper than numpy calls on 4-vectors."""
    a0, a1, a2, a3 = r_d
    b0, b1, b2, b3 = r
    dot = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
    sigma = -1.0 if dot >= 0.0 else 1.0
    # vec3(r_d * conj(r)) = -a0 b_v + b0 a_v - a_v x b_v
    x = -a0 * b1 + b0 * a1 - (a2 * b3 - a3 * b2)
    y = -a0 * b2 + b0 * a2 - (a3 * b1 - a1 * b3)
    z = -a0 * b3 + b0 * a3 - (a1 * b2 - a2 * b1)
    h = 0.5 * sigma
    angle = 2.0 * math.acos(min(1.0, abs(dot)))
    return sigma, [h * x, h * y, h * z], angle


def validate_beta(beta: float) -> float:
    """beta in the open interval (0, 1), or ValueError saying why.

    Lambda is weighted by the robot weight too (the paper's cost), so at beta = 0 or 1 one robot's
    objective block is zero: its motion is arbitrary whenever a constraint couples it to the other
    robot (the solver may move it anywhere the constraints allow). Near-absolute priority is
    beta = 0.99 or 0.01 (Table I)."""
    if not (isinstance(beta, (int, float)) and 0.0 < beta < 1.0):
        raise ValueError(f"beta must be in (0, 1), got {beta}: at 0 or 1 one robot's objective vanishes "
                         "and its motion is undetermined when a coupling constraint binds "
                         "(use 0.99 or 0.01 for near-absolute priority)")
    return float(beta)


@dataclass(frozen=True)
class QPConfig:
    """Problem (6) parameters (Table II names) and solver settings. Immutable: a built QP keeps
    the configuration it was built with (use ``dataclasses.replace`` for a variant)."""

    alpha: float = 0.99
    beta: float = 0.5                       # two robots: weights (beta, 1-beta), beta in (0, 1)
    weights: Sequence[float] | None = None  # more than two robots: one weight per robot
    eta: float = 1.0                        # 1/s, kinematic controller gain
    lambdas: Sequence[Sequence[float]] | None = None  # Lambda diagonal per robot
    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    relaxation: float = 1.8                 # OSQP over-relaxation; 1.8 halves iterations on active sets
    max_iter: int = 150                     # then the DAQP fallback (bounded step time)
    time_limit_s: float = 0.0               # 0 = no limit
    # Tightening of w (distance-rate units, m/s or rad/s) so ADMM's tolerance cannot cross a hard
    # constraint; it moves a VFI's resting boundary inwards by margin/eta_d (20 um at eta_d = 1/s).
    margin: float = 2e-5
    tolerance: float = 1e-6                 # certified max violation of W qdot <= w
    fallback: bool = True                   # DAQP on the same problem when OSQP does not converge
    fallback_cycles: int = 20               # after a fallback, DAQP directly for this many cycles
    dt: float = 0.001                       # s, control period (for the drift compensation)
    drift_compensation: bool = True         # tighten each VFI row by last step's linearisation drift
    # "osqp" (default): OSQP, with the DAQP fallback; "daqp": DAQP's warm-started model solves
    # every step (OSQP unused; no fallback: a DAQP failure holds)
    solver: str = "osqp"

    def validate(self, n_robots: int) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        validate_beta(self.beta)
        if self.eta < 0 or not math.isfinite(self.eta):
            raise ValueError(f"eta must be finite and >= 0, got {self.eta}")
        if self.weights is not None:
            if len(self.weights) != n_robots:
                raise ValueError(f"weights needs {n_robots} entries, got {len(self.weights)}")
            if not all(math.isfinite(x) and x > 0.0 for x in self.weights):
                raise ValueError(f"every robot weight must be finite and > 0, got {list(self.weights)}: "
                                 "a zero weight leaves that robot's motion undetermined")

    def robot_weights(self, n_robots: int) -> np.ndarray:
        if self.weights is not None:
            return np.asarray(self.weights, dtype=float)
        if n_robots == 1:
            return np.ones(1)
        if n_robots == 2:
            return np.array([self.beta, 1.0 - self.beta])
        return np.full(n_robots, 1.0 / n_robots)


@dataclass
class QPResult:
    """What one control step produced, with diagnostics.

    ``status``: solved | solved_inaccurate (certified feasible) | infeasible | unbounded |
    max_iterations | time_limit | non_finite_input | non_finite_data | non_finite_output |
    violation | solver_error. ``ok`` False always comes with qdot = 0.
    """

    ok: bool
    status: str
    qdot: np.ndarray
    iterations: int = 0
    solve_time_us: float = 0.0
    step_time_us: float = 0.0
    max_violation: float = 0.0
    scaled: float = 1.0                     # 1 unless the certification step scaled qdot back
    translation_error: np.ndarray = field(default_factory=lambda: np.zeros(0))  # m, per robot
    rotation_error: np.ndarray = field(default_factory=lambda: np.zeros(0))     # rad, per robot
    solver: str = "osqp"                    # "daqp" when DAQP (fallback or primary) produced it


class TeleopQP:
    """Problem (6) over ``kins`` (a list of RobotKinematics) with VFI constraints and joint limits."""

    def __init__(self, kins: Sequence, constraints: Sequence[Constraint | JointLimits], config: QPConfig,
                 dt: float | None = None):
        """``dt`` (s): the control period, overriding ``config.dt`` (the loop passes its own)."""
        if dt is not None:
            config = replace(config, dt=float(dt))
        config.validate(len(kins))
        self.kins = list(kins)
        self.config = config
        self.N = len(self.kins)
        self._objective_setup()
        self._row_layout(constraints)
        self._bounds_setup()
        self._sparsity_and_solver()

    def _objective_setup(self) -> None:
        """Set-up 1: columns per robot, robot weights, Lambda^2 and the stacked, pre-scaled
        Jacobian S with P = S^T S + diag(w Lambda^2) and f = S^T v (see ``_assemble_objective``)."""
        config = self.config
        sizes = [k.n for k in self.kins]
        self.col0 = np.cumsum([0] + sizes)
        self.cols = [slice(int(self.col0[i]), int(self.col0[i + 1])) for i in range(self.N)]
        self.n = int(self.col0[-1])
        self.weights = config.robot_weights(self.N)
        lam = config.lambdas or [[0.0] * s for s in sizes]
        if len(lam) != self.N or any(len(l) != s for l, s in zip(lam, sizes)):
            raise ValueError("lambdas must give one value per joint of each robot")
        self.lam2 = [np.asarray(l, dtype=float) ** 2 for l in lam]
        a, eta = float(config.alpha), float(config.eta)
        w = [float(x) for x in self.weights]
        # w_i (alpha J_t^T J_t + (1 - alpha) J_r~^T J_r~) = S_i^T S_i with S_i = diag(c_i) J6_i,
        # c_i = sqrt(w_i alpha) on the linear rows, sqrt(w_i (1 - alpha) / 4) on the angular rows
        # (J_r~^T J_r~ = J_w^T J_w / 4); and f_i = S_i^T v_i with v_i = eta [sqrt(w_i alpha) t~;
        # 2 sqrt(w_i (1 - alpha)) g] (g from ``rotation_term``), so that c v = w eta [alpha t~; (1 - alpha) g].
        self._c6 = np.array([[math.sqrt(wi * a)] * 3 + [0.5 * math.sqrt(wi * (1.0 - a))] * 3 for wi in w]).reshape(self.N, 6)
        self._vt = [eta * math.sqrt(wi * a) for wi in w]
        self._vr = [2.0 * eta * math.sqrt(wi * (1.0 - a)) for wi in w]
        # every robot's tip and shaft Jacobians, copied in each step for the kernel: [robot, frame
        # (0 tip, 1 shaft), 6, joint] (zero past a robot's joints)
        self._Jb = np.zeros((self.N, 2, 6, max(sizes, default=0)))
        self._Jb_tip = [self._Jb[i, 0, :, :nk] for i, nk in enumerate(sizes)]   # (views made once)
        self._Jb_shaft = [self._Jb[i, 1, :, :nk] for i, nk in enumerate(sizes)]
        self._S = np.zeros((6 * self.N, self.n))
        self._v = np.zeros(6 * self.N)
        self._v_blocks = [self._v[6 * i:6 * i + 6] for i in range(self.N)]   # (views made once)
        self._P_full = np.zeros((self.n, self.n))   # S^T S (without Lambda), dense
        self._lam_diag = np.concatenate([wi * l2 for wi, l2 in zip(w, self.lam2)]) if self.n else np.zeros(0)
        self._P_dense = np.zeros((self.n, self.n))

    def _row_layout(self, constraints) -> None:
        """Set-up 2: the VFI rows (each constraint bound to its slice of w, slack, scale and to its
        gradient blocks, per robot one block column per frame Jacobian) and the drift state."""
        config = self.config
        self.joint_limits = [c for c in constraints if isinstance(c, JointLimits)]
        self.constraints = [c for c in constraints if not isinstance(c, JointLimits)]
        self.m = sum(c.rows for c in self.constraints)
        self.row0 = np.cumsum([0] + [c.rows for c in self.constraints])
        self._slack = np.zeros(self.m)
        self._scale = np.ones(self.m)
        # W, with one constant 1 kept just past its entries: A's data (W's pattern entries and the
        # identity rows) is one gather from this buffer (see _sparsity_and_solver)
        self._W_ext = np.zeros(self.m * self.n + 1)
        self._W_ext[-1] = 1.0
        self.W = self._W_ext[:self.m * self.n].reshape(self.m, self.n)
        self.w = np.zeros(self.m)
        self.dist = np.zeros(self.m)
        # Per robot, the frames whose Jacobians its rows chain through ('tip', 'shaft'; a shaft with
        # the tip's placement is the tip), stacked: W[:, cols_i] = G_i @ [J_f1; J_f2; ...]. A
        # constraint that uses one frame twice (a point of a robot against its own shaft) gets a
        # second block for it, so no two gradient views of one constraint alias.
        self._slots: list[list[str]] = [[] for _ in self.kins]
        placed = []
        for c in self.constraints:
            used: set[tuple[int, int]] = set()
            where = []
            for robot, frame in c.frames:
                key = "tip" if frame == "tip" or self.kins[robot].shared_frame else "shaft"
                slots = self._slots[robot]
                j = next((j for j, sk in enumerate(slots) if sk == key and (robot, j) not in used), None)
                if j is None:
                    slots.append(key)
                    j = len(slots) - 1
                used.add((robot, j))
                where.append((robot, j))
            placed.append(where)
        # all gradient blocks in one array, robot after robot, slot after slot (the kernel's G)
        rslot0 = np.cumsum([0] + [len(sl) for sl in self._slots])
        self._G_all = np.zeros((self.m, 6 * int(rslot0[-1])))
        self._G = [self._G_all[:, 6 * int(rslot0[i]):6 * int(rslot0[i + 1])] for i in range(self.N)]
        self._rslot0 = rslot0.astype(np.int64)
        self._slot_frame = np.array([0 if sk == "tip" else 1 for sl in self._slots for sk in sl], dtype=np.int64)
        self._shaft_copies = [i for i, sl in enumerate(self._slots) if "shaft" in sl]
        self._rowviews = []
        for i, c in enumerate(self.constraints):
            r0, r1 = int(self.row0[i]), int(self.row0[i + 1])
            grads = [self._G[robot][r0:r1, 6 * j:6 * j + 6] for robot, j in placed[i]]
            c.bind(self.cols, self._slack[r0:r1], self._scale[r0:r1], grads)
            self._rowviews.append((c, self.w[r0:r1], self.dist[r0:r1]))
        self.names: list[str] = [nm for c in self.constraints for nm in c.names]
        self.kinds: list[str] = [c.kind for c in self.constraints for _ in range(c.rows)]
        self.d_safe = np.array([c.d_safe for c in self.constraints for _ in range(c.rows)])
        self._one_minus_eta_dt = 1.0 - config.dt * np.array([c.eta_d for c in self.constraints
                                                               for _ in range(c.rows)])
        self._drift_a = np.zeros((self.m, self.n))   # sigma * W of the previous step
        self._drift_b = np.zeros(self.m)             # predicted slack terms of the previous step
        # [drift compensation on, a previous step to compensate against, every row smooth]
        self._flags = np.zeros(3, dtype=np.int64)
        self._flags[0] = bool(config.drift_compensation)
        # Rows that are not one smooth function over a step (the interior branch of a segment
        # distance, which appears and disappears) keep the plain VFI; the others are compensated.
        self._drift_rows = np.array([1.0 if c.smooth_rows is None or c.smooth_rows[r] else 0.0
                                     for c in self.constraints for r in range(c.rows)])
        self._flags[2] = bool(self._drift_rows.all())   # then the row mask is skipped
        self._inv_dt = 1.0 / config.dt
        self._q_prev = np.zeros(self.n)
        self._dq = np.zeros(self.n)

    def _bounds_setup(self) -> None:
        """Set-up 3: velocity limits and the joint limits as variable bounds over all joints."""
        config = self.config
        self._B = np.zeros((2, self.n))               # rows lb, ub (before the margin)
        self.lb, self.ub = self._B[0], self._B[1]
        self.v_max = np.concatenate([k.v_max for k in self.kins])
        # a joint step longer than JUMP_PERIODS periods at full speed is a jump (re-enable), not a step
        self._dq_jump2 = float((JUMP_PERIODS * config.dt) ** 2 * (self.v_max @ self.v_max))
        # Joint limits as bound vectors over all joints (no limits: the velocity bound alone).
        self._qall = np.zeros(self.n)
        self._JL = np.vstack([np.full(self.n, -1e9), np.full(self.n, 1e9)])
        self._jl_eta = np.ones(self.n)
        for jl in self.joint_limits:
            k, s = self.kins[jl.robot], self.cols[jl.robot]
            self._JL[0, s] = k.q_min + jl.margin
            self._JL[1, s] = k.q_max - jl.margin
            self._jl_eta[s] = jl.eta_d

    def _sparsity_and_solver(self) -> None:
        """Set-up 4: the fixed sparsity patterns of P and A = [W; I], the index maps that gather
        this cycle's numbers in OSQP's data order, one arena for everything the solver sees, and
        the solvers."""
        config = self.config
        m, n = self.m, self.n
        Pmask = np.zeros((n, n), dtype=bool)
        for s in self.cols:
            Pmask[s, s] = True
        Pmask = np.triu(Pmask)
        Amask = np.zeros((m + n, n), dtype=bool)
        for i, c in enumerate(self.constraints):
            for r in c.robots:
                Amask[self.row0[i]:self.row0[i + 1], self.cols[r]] = True
        Amask[m:, :] = np.eye(n, dtype=bool)
        Pcsc, Acsc = self._csc(Pmask), self._csc(Amask)
        # CSC data order is column by column, rows ascending (np.nonzero of the transpose)
        cols_p, rows_p = np.nonzero(Pmask.T)
        self._prow, self._pcol = rows_p.astype(np.int64), cols_p.astype(np.int64)
        cols_a, rows_a = np.nonzero(Amask.T)
        # A's data gathered from W with one index map; the identity rows read the constant 1
        self._aidx = np.where(rows_a < m, rows_a * n + cols_a, m * n).astype(np.int64)
        # One arena: f | P data | A data | l | u, so one sum checks all of it for NaN and inf.
        nP, nA = len(self._prow), len(self._aidx)
        self._arena = np.zeros(n + nP + nA + 2 * (m + n))
        o = 0
        self.f = self._arena[o:o + n]
        o += n
        self._Px = self._arena[o:o + nP]
        o += nP
        self._Ax = self._arena[o:o + nA]
        o += nA
        self._LU = self._arena[o:].reshape(2, m + n)
        self.l, self.u = self._LU[0], self._LU[1]
        self.l[:] = -OSQP_INFTY
        self.u[:] = OSQP_INFTY
        self._Ax[:] = np.where(rows_a >= m, 1.0, 0.0)
        # Lambda^2 (times the robot weight) in P's data order: on the diagonal entries
        self._lam_px = np.where(rows_p == cols_p, self._lam_diag[cols_p] if n else 0.0, 0.0)
        self.solver = osqp.OSQP()
        self.solver.setup(Pcsc, self.f, Acsc, self.l, self.u, verbose=False, polishing=False,
                          eps_abs=config.eps_abs, eps_rel=config.eps_rel, max_iter=config.max_iter,
                          time_limit=config.time_limit_s if config.time_limit_s > 0 else 1e10,
                          warm_starting=True, alpha=config.relaxation,
                          adaptive_rho_interval=25, check_termination=10)
        # The extension object behind the wrapper: its update/solve skip the wrapper's per-call
        # copies and warnings (about 3x cheaper). Fall back to the public API if it changes.
        ext = getattr(self.solver, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "update_data_mat", "solve", "info")) else None
        self._daqp_model = None          # controller.solver = "daqp": set up on the first step
        self._daqp_bu = np.zeros(m + n)  # DAQP's bounds: the n simple bounds first, then the rows
        self._daqp_bl = np.full(m + n, -1e30)
        self.zero = np.zeros(self.n)
        self._daqp_streak = 0
        # the kernel's arguments: arrays made once and the constant floats
        self._kargs = (self._Jb, self._c6, self.col0.astype(np.int64), self._v, self._S, self._P_full, self._prow,
                       self._pcol, self._Px, self._lam_px, self.f,
                       self._G_all, self._rslot0, self._slot_frame, self.W,
                       self._flags, self.w, self._slack, self._scale, self._one_minus_eta_dt, self._drift_rows,
                       self._drift_a, self._drift_b, self._qall, self._q_prev, self._dq,
                       self._dq_jump2, float(config.dt), self._inv_dt, DRIFT_CURVATURE_BOUND,
                       self._JL, self._jl_eta, self.v_max, float(config.margin), self._B, self.l, self.u,
                       self._W_ext, self._aidx, self._Ax, self._arena)
        # compile (or load from numba's cache) now, never in the loop: both kernels run once on
        # this problem's arrays (all zero; nothing a step reads is left changed)
        kernels.finish_step(*self._kargs)
        self._flags[1] = 0
        kernels.violation(self.W, self.w, self.zero, self.lb, self.ub)

    @property
    def rows_total(self) -> int:
        """Inequality rows of W qdot <= w, counting each joint limit as two rows."""
        return self.m + 2 * sum(self.kins[j.robot].n for j in self.joint_limits)

    @staticmethod
    def _csc(mask: np.ndarray) -> sp.csc_matrix:
        cols, rows = np.nonzero(mask.T)  # column-major order = CSC data order
        csc = sp.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=mask.shape)
        csc.sort_indices()
        return csc

    # ------------------------------------------------------------------ per cycle
    def _fail(self, status: str, t0: float, te=None, re=None) -> QPResult:
        return QPResult(False, status, self.zero.copy(), step_time_us=(time.perf_counter() - t0) * 1e6,
                        translation_error=np.array(te) if te is not None else np.full(self.N, np.nan),
                        rotation_error=np.array(re) if re is not None else np.full(self.N, np.nan))

    def step(self, qs: Sequence[np.ndarray], t_d: Sequence[np.ndarray], r_d: Sequence[np.ndarray]) -> QPResult:
        """One control step at joint positions ``qs`` towards tip targets (t_d, r_d) per robot:
        assemble, solve (with the DAQP fallback), certify. Never raises; a failure is a result
        with ``ok`` False and qdot = 0."""
        t0 = time.perf_counter()
        for k, q in zip(self.kins, qs):
            k.update(q)
        te, re = self._assemble_objective(t_d, r_d)
        total = self._assemble_constraints(qs)
        # One finiteness check over what the solver will see (the kernel's sum of it): a NaN or
        # inf in q, the targets or the kinematics propagates into f (and P, from the same
        # Jacobians), A, u or the bounds.
        if not math.isfinite(total):
            # this step's rows are no linearisation to compensate the next step against (a NaN
            # kept there would fail the next step too): the next step starts afresh, as after a jump
            self._flags[1] = 0
            bad_input = not all(np.isfinite(a).all() for a in (*qs, *t_d, *r_d))
            return self._fail("non_finite_input" if bad_input else "non_finite_data", t0, te, re)
        x, status, iters, solve_us, solver, accepted = self._solve_with_fallback()
        # The violation is finite whenever x is (every datum it uses was checked finite above), so
        # x itself is summed only when the violation is not: one reduction less per step.
        viol = self._violation(x) if accepted else math.nan
        if not accepted or (not math.isfinite(viol) and not math.isfinite(float(x.sum()))):
            name = status if isinstance(status, str) else _STATUS_NAMES.get(status, "solver_error")
            if accepted:
                name = "non_finite_output"
            r = self._fail(name, t0, te, re)
            r.iterations, r.solve_time_us, r.solver = iters, solve_us, solver
            if status in (_S.OSQP_PRIMAL_INFEASIBLE, _S.OSQP_DUAL_INFEASIBLE, _S.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
                          _S.OSQP_DUAL_INFEASIBLE_INACCURATE) or not math.isfinite(float(x.sum())):
                # after an infeasibility certificate the iterates diverge: start clean next time
                if solver == "osqp":
                    self.solver.warm_start(x=self.zero, y=np.zeros(self.m + self.n))
                else:
                    self._daqp_model = None
            return r
        x, viol, scaled = self._certified(x, viol)
        # An inaccurate solution is used only once certified feasible (it is then safe, just not
        # quite optimal); anything still violating a hard constraint is refused.
        ok = viol <= self.config.tolerance
        label = ("solved" if status == _S.OSQP_SOLVED else "solved_inaccurate") if ok else "violation"
        return QPResult(ok, label, x if ok else self.zero.copy(), iters, solve_us,
                        (time.perf_counter() - t0) * 1e6, viol, scaled, np.array(te), np.array(re), solver)

    def _assemble_objective(self, t_d, r_d) -> tuple[list[float], list[float]]:
        """The objective's per-robot part: each tip Jacobian into the kernel's buffer and the
        right-hand side v (P = S^T S + diag(w Lambda^2) and f = S^T v with S the stacked,
        pre-scaled tip Jacobians, see ``_objective_setup``, are the kernel's); returns the
        tracking errors (m, rad) per robot."""
        te, re = [], []
        for i, k in enumerate(self.kins):
            self._Jb_tip[i][:] = k.J6
            tx, ty, tz = k.tip_xyz
            dx, dy, dz = t_d[i].tolist()
            ex, ey, ez = tx - dx, ty - dy, tz - dz
            sigma, g, angle = rotation_term_floats(k.quat, r_d[i].tolist())
            ct, cr = self._vt[i], self._vr[i]
            self._v_blocks[i][:] = (ct * ex, ct * ey, ct * ez, cr * g[0], cr * g[1], cr * g[2])
            te.append(math.sqrt(ex * ex + ey * ey + ez * ez))
            re.append(angle)
        return te, re

    def _assemble_constraints(self, qs) -> float:
        """Every VFI row's gradients and w (the constraints'), then the kernel: P and f, W = G J
        per robot, the drift compensation (see ``kernels``), the joint-limit and velocity
        bounds, the tightened l, u and A's data. Returns the sum of everything the solver sees.

        Bounds: max(-v_max, eta_jl (q_min' - q)) <= qdot <= min(v_max, eta_jl (q_max' - q)), so a
        joint already beyond a limit moves back no faster than its velocity limit; tightened by
        the margin too, and a box narrower than 2 margin collapses to its middle."""
        kins = self.kins
        for c, wc, dc in self._rowviews:
            c.gradients(kins, wc, dc)
        for i in self._shaft_copies:
            self._Jb_shaft[i][:] = kins[i].J6_shaft
        np.concatenate(qs, out=self._qall)   # (one call, not one slice assignment per robot)
        return kernels.finish_step(*self._kargs)

    def _solve_with_fallback(self):
        """OSQP, or DAQP when ADMM stalls (and for a streak of cycles after that); or DAQP's
        warm-started model alone (``solver = "daqp"``).
        Returns (x, status, iterations, solve us, solver name, accepted)."""
        cfg = self.config
        if cfg.solver == "daqp":
            x, flag, iters, us = self._solve_daqp_model()
            if flag in (1, 2):
                return x, _S.OSQP_SOLVED, iters, us, "daqp", True
            return x, _DAQP_STATUS.get(flag, "solver_error"), iters, us, "daqp", False
        in_streak = self._daqp_streak > 0 and cfg.fallback
        if in_streak:
            # OSQP stalled moments ago: this contact-rich stretch goes to DAQP directly for a few
            # cycles (no 150 wasted ADMM iterations per cycle), then OSQP is tried again.
            self._daqp_streak -= 1
            x, status, iters, solve_us = self.zero, _S.OSQP_MAX_ITER_REACHED, 0, 0.0
        else:
            x, status, iters, solve_us = self._solve()
        accepted = status == _S.OSQP_SOLVED
        solver = "osqp"
        # The fallback is not used when OSQP proved infeasibility, nor when the configured time
        # budget ran out (time_limit bounds the whole solve: the cycle holds instead).
        if not accepted and cfg.fallback and status not in (_S.OSQP_PRIMAL_INFEASIBLE, _S.OSQP_DUAL_INFEASIBLE,
                                                            _S.OSQP_TIME_LIMIT_REACHED):
            # ADMM can stall on degenerate active sets (many walls binding with tiny multipliers).
            # Solve the same tightened problem with an exact dual active-set method instead.
            xf, ok_f, us_f = self._solve_daqp()
            solve_us += us_f
            if ok_f:
                x, accepted, solver, status = xf, True, "daqp", _S.OSQP_SOLVED
                if not in_streak:  # OSQP itself stalled this cycle: skip it for a while
                    self._daqp_streak = cfg.fallback_cycles
            elif in_streak:
                status = -1  # reported as "fallback_failed" (OSQP was not run this cycle)
                self._daqp_streak = 0
            # OSQP's own iterates stay as they are: close to the solution, they warm start the
            # next cycle better than anything reset (zeroed duals make the next solve cold).
        if status == _S.OSQP_SOLVED_INACCURATE:
            accepted = True  # used only if certified feasible (see step), and labelled as such
        return x, status, iters, solve_us, solver, accepted

    def _certified(self, x: np.ndarray, viol: float) -> tuple[np.ndarray, float, float]:
        """Scale x back towards zero if a row still exceeds w (``viol``: x's violation): (x, its
        violation, the scale)."""
        scaled = 1.0
        if viol > self.config.tolerance:
            scaled = self._certify(x)
            x = x * scaled
            viol = self._violation(x)
        return x, viol, scaled

    def _dense_P(self) -> np.ndarray:
        """Block-diagonal P of this step, dense: S^T S + diag(w Lambda^2)."""
        P = self._P_dense
        np.copyto(P, self._P_full)
        P.flat[:: self.n + 1] += self._lam_diag
        return P

    def _daqp_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The tightened problem's bounds in DAQP's order: the n simple bounds, then the rows."""
        m, bu, bl = self.m, self._daqp_bu, self._daqp_bl
        bu[:self.n] = self.u[m:]
        bu[self.n:] = self.u[:m]
        bl[:self.n] = self.l[m:]
        return bu, bl

    def _solve_daqp(self) -> tuple[np.ndarray, bool, float]:
        """The current (tightened) problem, dense, on DAQP: (x, ok, solve time in us)."""
        P, f, W = self._dense_P(), self.f, self.W
        bu, bl = self._daqp_bounds()
        t = time.perf_counter()
        try:
            x, _, exitflag, _ = daqp.solve(P.copy(), f.copy(), W.copy(), bu.copy(), bl.copy(), iter_limit=500)
        except Exception:  # a solver error is a failed step, never an exception in the loop
            return self.zero.copy(), False, (time.perf_counter() - t) * 1e6
        us = (time.perf_counter() - t) * 1e6
        x = np.asarray(x, dtype=float)
        return x, bool(exitflag == 1 and np.isfinite(x).all()), us

    def _solve_daqp_model(self) -> tuple[np.ndarray, int, int, float]:
        """The current (tightened) problem on DAQP's model, warm-started from the previous
        step's active set: (x, exit flag, iterations, solve time in us)."""
        P, bu, bl = self._dense_P(), *self._daqp_bounds()
        t = time.perf_counter()
        try:
            if self._daqp_model is None:
                model = daqp.Model()
                model.settings = {"iter_limit": 500}
                flag, _ = model.setup(P, self.f, self.W, bu, bl)
                if flag < 0:
                    return self.zero.copy(), int(flag), 0, (time.perf_counter() - t) * 1e6
                self._daqp_model = model
            else:
                self._daqp_model.update(H=P, f=self.f, A=self.W, bupper=bu, blower=bl)
            x, _, flag, info = self._daqp_model.solve()
        except Exception:  # a solver error is a failed step, never an exception in the loop
            self._daqp_model = None
            return self.zero.copy(), -100, 0, (time.perf_counter() - t) * 1e6
        us = (time.perf_counter() - t) * 1e6
        x = np.array(x, dtype=float)
        return x, int(flag), int(info.get("iterations", 0)), us

    def _solve(self):
        """Update the numeric data in place and solve; returns (x copy, status, iterations, us)."""
        ext = self._ext
        if ext is not None:
            ext.update_data_vec(q=self.f, l=self.l, u=self.u)
            ext.update_data_mat(P_x=self._Px, P_i=None, A_x=self._Ax, A_i=None)
            ext.solve()
            info = ext.info
            # (osqp 1.x hands out a fresh copy of x at every access: no second copy; a test checks it)
            return ext.solution.x, info.status_val, int(info.iter), info.solve_time * 1e6
        # the public API keeps the arrays it is given (as its scipy matrices' data): hand it copies
        self.solver.update(Px=self._Px.copy(), Ax=self._Ax.copy(), q=self.f.copy(), l=self.l.copy(),
                           u=self.u.copy())
        res = self.solver.solve(raise_error=False)
        return np.array(res.x), res.info.status_val, int(res.info.iter), res.info.solve_time * 1e6

    def _violation(self, x: np.ndarray) -> float:
        """Worst violation of W x <= w and lb <= x <= ub (0 if none)."""
        return kernels.violation(self.W, self.w, x, self.lb, self.ub)

    def _certify(self, x: np.ndarray) -> float:
        """Largest s in [0, 1] with s*x feasible, where rows allow it (w >= 0 there)."""
        s = 1.0
        Wx = self.W @ x if self.m else np.zeros(0)
        for num, den in ((self.w, Wx), (self.ub, x), (-self.lb, -x)):
            over = den > num + self.config.tolerance
            if over.any():
                ok = num[over] >= 0.0
                if ok.all():
                    s = min(s, float(np.min(num[over] / den[over])))
        return max(0.0, min(1.0, s))

    # ------------------------------------------------------------------ diagnostics
    def active(self, qdot: np.ndarray, tol: float = 1e-4) -> np.ndarray:
        """Boolean per VFI row: the row binds at ``qdot`` (slack below ``tol`` in m/s)."""
        if not self.m:
            return np.zeros(0, dtype=bool)
        return (self.w - self.W @ qdot) < tol

    def diagnostics(self, result: QPResult) -> dict:
        """Per-constraint and per-robot diagnostics (built on request, off the hot path)."""
        act = self.active(result.qdot)
        return {
            "status": result.status, "iterations": result.iterations,
            "solve_time_us": result.solve_time_us, "step_time_us": result.step_time_us,
            "max_violation": result.max_violation,
            "constraints": [{"name": n, "kind": k, "distance": float(d), "d_safe": float(ds), "active": bool(a)}
                            for n, k, d, ds, a in zip(self.names, self.kinds, self.dist, self.d_safe, act)],
            "robots": [{"name": k.name, "translation_error": float(result.translation_error[i]),
                        "rotation_error": float(result.rotation_error[i])} for i, k in enumerate(self.kins)],
        }

    def dense_problem(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P, f, W, w, lb, ub) of the last step in dense form, for independent solvers in tests."""
        return (self._dense_P().copy(), self.f.copy(), self.W.copy(), self.w.copy(), self.lb.copy(),
                self.ub.copy())
