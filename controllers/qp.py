"""The paper's Problem (6) for N >= 1 robots, solved by OSQP.

    min_qdot  sum_i w_i F_i     s.t.  W qdot <= w,   lb <= qdot <= ub
    F_i = alpha ||J_t,i qdot_i + eta t~_i||^2 + (1 - alpha) ||J_r~,i qdot_i + eta r~_i||^2
          + ||Lambda_i qdot_i||^2

with w = (beta, 1 - beta) for two robots (a weight per robot for more), the switching rotation
error r~ (``quaternion.switching_error``) and its Jacobian J_r~ = haminus4(r_d) C4 J_r.
Because haminus4(r_d) and C4 are orthogonal, J_r~^T J_r~ = J_r^T J_r = J_w^T J_w / 4, which the
assembly uses; tests check it against the explicit form.

Performance (see DESIGN.md habits): the sparsity patterns of P (block diagonal, dense blocks) and
A = [W; I] (each row dense over the robots it involves) are fixed at setup; each cycle only
numeric arrays are written in place and passed to ``OSQP.update`` in pattern order.

Hard constraints: OSQP meets constraints only to its tolerance, so the solver sees w tightened by
``margin`` and the returned solution is then certified: if any row still exceeds w by more than
``tolerance`` the solution is scaled back towards zero (feasible when w >= 0) until it holds.
Every failure (infeasible, time limit, iteration limit, non-finite data) gives ``ok=False``,
an explicit ``status`` and qdot = 0 (hold), never an exception.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import osqp
import scipy.sparse as sp

from . import quaternion as Q
from .constraints import Constraint, JointLimits

_S = osqp.SolverStatus


@dataclass
class QPConfig:
    """Problem (6) parameters (Table II names) and solver settings."""

    alpha: float = 0.99
    beta: float = 0.5                       # two robots: weights (beta, 1-beta)
    weights: Sequence[float] | None = None  # more than two robots: one weight per robot
    eta: float = 1.0                        # 1/s, kinematic controller gain
    lambdas: Sequence[Sequence[float]] | None = None  # Lambda diagonal per robot
    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 4000
    time_limit_s: float = 0.0               # 0 = no limit
    margin: float = 2e-5                    # tightening of w (distance-rate units, m/s or rad/s)
    tolerance: float = 1e-6                 # certified max violation of W qdot <= w
    failures_to_fault: int = 5              # used by the bridge

    def validate(self, n_robots: int) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta}")
        if self.eta < 0 or not math.isfinite(self.eta):
            raise ValueError(f"eta must be finite and >= 0, got {self.eta}")
        if self.weights is not None and len(self.weights) != n_robots:
            raise ValueError(f"weights needs {n_robots} entries, got {len(self.weights)}")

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
    """What one control step produced, with diagnostics."""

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


class TeleopQP:
    """Problem (6) over ``kins`` (a list of RobotKinematics) with VFI constraints and joint limits."""

    def __init__(self, kins: Sequence, constraints: Sequence[Constraint | JointLimits], config: QPConfig):
        config.validate(len(kins))
        self.kins = list(kins)
        self.config = config
        self.N = len(self.kins)
        sizes = [k.n for k in self.kins]
        self.col0 = np.cumsum([0] + sizes)
        self.cols = [slice(int(self.col0[i]), int(self.col0[i + 1])) for i in range(self.N)]
        self.n = int(self.col0[-1])
        self.weights = config.robot_weights(self.N)
        self.joint_limits = [c for c in constraints if isinstance(c, JointLimits)]
        self.constraints = [c for c in constraints if not isinstance(c, JointLimits)]
        for c in self.constraints:
            c.bind(self.cols)
        lam = config.lambdas or [[0.0] * s for s in sizes]
        if len(lam) != self.N or any(len(l) != s for l, s in zip(lam, sizes)):
            raise ValueError("lambdas must give one value per joint of each robot")
        self.lam2 = [np.asarray(l, dtype=float) ** 2 for l in lam]
        a = config.alpha
        self.row_w = np.array([a, a, a] + [(1.0 - a) / 4.0] * 3)  # J6 rows: [J_t; J_w] weights

        # Constraint row layout.
        self.m = sum(c.rows for c in self.constraints)
        self.row0 = np.cumsum([0] + [c.rows for c in self.constraints])
        self.names: list[str] = [nm for c in self.constraints for nm in c.names]
        self.kinds: list[str] = [c.kind for c in self.constraints for _ in range(c.rows)]
        self.d_safe = np.array([c.d_safe for c in self.constraints for _ in range(c.rows)])
        self.W = np.zeros((self.m, self.n))
        self.w = np.zeros(self.m)
        self.dist = np.zeros(self.m)
        self._Wviews = [(c, self.W[self.row0[i]:self.row0[i + 1]], self.w[self.row0[i]:self.row0[i + 1]],
                         self.dist[self.row0[i]:self.row0[i + 1]]) for i, c in enumerate(self.constraints)]
        self.lb = np.zeros(self.n)
        self.ub = np.zeros(self.n)
        self.v_max = np.concatenate([k.v_max for k in self.kins])

        # Fixed sparsity patterns.
        Pmask = np.zeros((self.n, self.n), dtype=bool)
        for s in self.cols:
            Pmask[s, s] = True
        Pmask = np.triu(Pmask)
        Amask = np.zeros((self.m + self.n, self.n), dtype=bool)
        for i, c in enumerate(self.constraints):
            for r in c.robots:
                Amask[self.row0[i]:self.row0[i + 1], self.cols[r]] = True
        Amask[self.m:, :] = np.eye(self.n, dtype=bool)
        self.P = np.zeros((self.n, self.n))
        self.A = np.zeros((self.m + self.n, self.n))
        self.A[self.m:, :] = np.eye(self.n)
        self._pidx, Pcsc = self._pattern(Pmask)
        self._aidx, Acsc = self._pattern(Amask)
        self.l = np.full(self.m + self.n, -np.inf)
        self.u = np.full(self.m + self.n, np.inf)
        self.f = np.zeros(self.n)
        self.solver = osqp.OSQP()
        self.solver.setup(Pcsc, self.f, Acsc, self.l, self.u, verbose=False, polish=False,
                          eps_abs=config.eps_abs, eps_rel=config.eps_rel, max_iter=config.max_iter,
                          time_limit=config.time_limit_s, warm_starting=True,
                          adaptive_rho_interval=25, check_termination=10)
        self.zero = np.zeros(self.n)
        self.last_x = np.zeros(self.n)

    @property
    def rows_total(self) -> int:
        """Inequality rows of W qdot <= w, counting each joint limit as two rows."""
        return self.m + 2 * sum(self.kins[j.robot].n for j in self.joint_limits)

    def _pattern(self, mask: np.ndarray):
        cols, rows = np.nonzero(mask.T)  # column-major order = CSC data order
        csc = sp.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=mask.shape)
        csc.sort_indices()
        return rows * mask.shape[1] + cols, csc

    # ------------------------------------------------------------------ per cycle
    def _fail(self, status: str, t0: float, te=None, re=None) -> QPResult:
        return QPResult(False, status, self.zero.copy(), step_time_us=(time.perf_counter() - t0) * 1e6,
                        translation_error=te if te is not None else np.full(self.N, np.nan),
                        rotation_error=re if re is not None else np.full(self.N, np.nan))

    def step(self, qs: Sequence[np.ndarray], t_d: Sequence[np.ndarray], r_d: Sequence[np.ndarray]) -> QPResult:
        """One control step at joint positions ``qs`` towards tip targets (t_d, r_d) per robot."""
        t0 = time.perf_counter()
        cfg = self.config
        for i in range(self.N):
            if not (np.isfinite(qs[i]).all() and np.isfinite(t_d[i]).all() and np.isfinite(r_d[i]).all()):
                return self._fail("non_finite_input", t0)
        te = np.empty(self.N)
        re = np.empty(self.N)
        P, f = self.P, self.f
        for i, k in enumerate(self.kins):
            k.update(qs[i])
            s = self.cols[i]
            wi = self.weights[i]
            e_t = k.t - t_d[i]
            rd = r_d[i]
            r_err, _ = Q.switching_error(k.r, rd)
            # J_r~^T r~ = J_w^T g with g = 0.5 haminus4(r)[:,1:]^T C4 haminus4(r_d)^T r~
            g = 0.5 * (Q.haminus4(k.r)[:, 1:].T @ (Q.C4 @ (Q.haminus4(rd).T @ r_err)))
            J6 = k.J6
            Jw = J6 * self.row_w[:, None]
            Pi = J6.T @ Jw
            Pi.flat[:: k.n + 1] += self.lam2[i]
            P[s, s] = wi * Pi
            f[s] = (wi * cfg.eta) * (J6.T @ np.concatenate((cfg.alpha * e_t, (1.0 - cfg.alpha) * g)))
            te[i] = math.sqrt(float(e_t @ e_t))
            re[i] = 2.0 * math.acos(min(1.0, abs(float(Q.mul(Q.conj(k.r), rd)[0]))))
        W, w = self.W, self.w
        W.fill(0.0)
        for c, Wc, wc, dc in self._Wviews:
            c.evaluate(self.kins, Wc, wc, dc)
        np.negative(self.v_max, out=self.lb)
        np.copyto(self.ub, self.v_max)
        for jl in self.joint_limits:
            lo, hi = jl.bounds(self.kins[jl.robot])
            s = self.cols[jl.robot]
            np.maximum(self.lb[s], lo, out=self.lb[s])
            np.minimum(self.ub[s], hi, out=self.ub[s])
        # A joint already beyond a limit must move back, but never faster than its velocity limit.
        np.minimum(self.lb, self.v_max, out=self.lb)
        np.maximum(self.ub, -self.v_max, out=self.ub)
        if not (np.isfinite(W).all() and np.isfinite(w).all() and np.isfinite(P).all() and np.isfinite(f).all()):
            return self._fail("non_finite_data", t0, te, re)
        m = self.m
        self.A[:m] = W
        u, l = self.u, self.l
        np.subtract(w, cfg.margin, out=u[:m])
        # Tighten the bounds by the margin too; a box narrower than 2*margin collapses to its middle.
        mid = 0.5 * (self.lb + self.ub)
        np.maximum(self.ub - cfg.margin, mid, out=u[m:])
        np.minimum(self.lb + cfg.margin, mid, out=l[m:])
        self.solver.update(Px=P.ravel()[self._pidx], Ax=self.A.ravel()[self._aidx], q=f, l=l, u=u)
        res = self.solver.solve()
        info = res.info
        status = info.status_val
        solve_us = info.solve_time * 1e6
        x = res.x
        if status != _S.OSQP_SOLVED or x is None or not np.isfinite(x).all():
            name = {_S.OSQP_PRIMAL_INFEASIBLE: "infeasible", _S.OSQP_PRIMAL_INFEASIBLE_INACCURATE: "infeasible",
                    _S.OSQP_DUAL_INFEASIBLE: "unbounded", _S.OSQP_DUAL_INFEASIBLE_INACCURATE: "unbounded",
                    _S.OSQP_MAX_ITER_REACHED: "max_iterations", _S.OSQP_TIME_LIMIT_REACHED: "time_limit",
                    _S.OSQP_SOLVED_INACCURATE: "inaccurate"}.get(status, "solver_error")
            if status == _S.OSQP_SOLVED and (x is None or not np.isfinite(x).all()):
                name = "non_finite_output"
            r = self._fail(name, t0, te, re)
            r.iterations, r.solve_time_us = int(info.iter), solve_us
            # A failed solve leaves the ADMM iterates wherever they stopped: start clean next time.
            self.solver.warm_start(x=self.zero, y=np.zeros(m + self.n))
            return r
        x = np.array(x)
        scaled = 1.0
        viol = self._violation(x)
        if viol > cfg.tolerance:
            scaled = self._certify(x)
            x *= scaled
            viol = self._violation(x)
        self.last_x = x
        result = QPResult(viol <= cfg.tolerance, "solved" if viol <= cfg.tolerance else "violation",
                          x if viol <= cfg.tolerance else self.zero.copy(), int(info.iter), solve_us,
                          (time.perf_counter() - t0) * 1e6, viol, scaled, te, re)
        return result

    def _violation(self, x: np.ndarray) -> float:
        v = 0.0
        if self.m:
            v = float(np.max(self.W @ x - self.w))
        v = max(v, float(np.max(x - self.ub)), float(np.max(self.lb - x)))
        return max(v, 0.0)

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
        return self.P.copy(), self.f.copy(), self.W.copy(), self.w.copy(), self.lb.copy(), self.ub.copy()
