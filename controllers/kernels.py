"""The control step's array work as compiled kernels (numba): plain loops over preallocated
arrays, one call per step, instead of some forty numpy calls on arrays of 6 to 200 entries
(each numpy call costs about half a microsecond before it does any arithmetic).

``finish_step`` turns what the Python side wrote (each robot's Jacobians, the objective's
right-hand side v, every constraint's gradient blocks G and w) into the solver's data: P and f,
W = G J per robot, the drift compensation, the joint-limit and velocity bounds, A's data, l and u,
and returns the sum of everything the solver sees and of v (finite exactly when all of it is).
``violation`` is the certification's worst excess. ``controllers/qp.py`` documents what each
quantity means; ``tests/test_qp_spec.py`` holds the plain reference assembly these must equal.

The arithmetic is IEEE (no fastmath) and NaN propagates as in numpy's ``minimum``/``maximum``
(``_min``, ``_max``): a NaN anywhere in the inputs reaches the returned sum, never a clamp that
would hide it. With ``NUMBA_DISABLE_JIT=1`` (``make mutate``) the same functions
run as plain Python: the same results, about 15x slower per step (``COMPILED`` is then False, and
the import warns, on stderr).

Compilation: at import, for one signature each (C-contiguous float64 and int64 arrays), or loaded
from numba's on-disk cache (``cache=True``: ``__pycache__`` next to this file, or
``NUMBA_CACHE_DIR``); nothing is compiled later, so never in the loop. ``TeleopQP`` calls both
kernels once at set-up on its own arrays, so an array of another type fails there, not in a step.
"""
from __future__ import annotations

from .jit import COMPILED, numba
from .jit import jit as _jit

# argument types: float64 and int64 arrays, C-contiguous
_F1, _F2, _F4, _I1 = "float64[::1]", "float64[:, ::1]", "float64[:, :, :, ::1]", "int64[::1]"


def _min(a, b):
    """np.minimum on two floats: NaN if either is NaN."""
    if a != a or b != b:
        return a + b
    return a if a <= b else b


def _max(a, b):
    """np.maximum on two floats: NaN if either is NaN."""
    if a != a or b != b:
        return a + b
    return a if a >= b else b


_min = _jit(_min, "float64(float64, float64)")
_max = _jit(_max, "float64(float64, float64)")


def _finish_step(Jb, c6, col0, v, S, P_full, prow, pcol, Px, lam_px, f,
                 G, rslot0, slot_frame, W,
                 flags, w, slack, scale, one_minus_eta_dt, drift_rows, drift_a, drift_b,
                 q, q_prev, dq, dq_jump2, dt, inv_dt, curvature_bound,
                 JL, jl_eta, v_max, margin, B, l, u,
                 W_ext, aidx, Ax, arena):
    """One step's solver data (see the module docstring). ``flags``: [drift compensation on,
    a previous step to compensate against (set here), every row smooth]."""
    N = c6.shape[0]
    m, n = W.shape
    # --- objective: S_i = diag(c_i) J6_i; P = S^T S (block diagonal) + Lambda terms; f = S^T v
    for i in range(N):
        c0, c1 = col0[i], col0[i + 1]
        for k in range(6):
            ck = c6[i, k]
            for c in range(c0, c1):
                S[6 * i + k, c] = ck * Jb[i, 0, k, c - c0]
        for r in range(c0, c1):
            fr = 0.0
            for k in range(6):
                fr += v[6 * i + k] * S[6 * i + k, r]
            f[r] = fr
            for c in range(c0, c1):
                p = 0.0
                for k in range(6):
                    p += S[6 * i + k, r] * S[6 * i + k, c]
                P_full[r, c] = p
    for j in range(Px.shape[0]):
        Px[j] = P_full[prow[j], pcol[j]] + lam_px[j]
    # --- W = G J per robot: W[:, cols_i] = sum over the robot's frame slots of G_slot @ J_slot
    for i in range(N):
        s0, s1 = rslot0[i], rslot0[i + 1]
        if s0 == s1:
            continue   # no row touches this robot: its columns of W stay zero
        c0, c1 = col0[i], col0[i + 1]
        for r in range(m):
            for c in range(c0, c1):
                acc = 0.0
                for s in range(s0, s1):
                    fr = slot_frame[s]
                    for k in range(6):
                        acc += G[r, 6 * s + k] * Jb[i, fr, k, c - c0]
                W[r, c] = acc
    # --- drift compensation (see README, "Why the plain VFI leaks"). Each row keeps the slack
    # g >= 0 of its constraint (g = h - h_safe, or h_safe - h for a safe zone; h = d for planes,
    # d**2 otherwise) through g_dot >= -eta_d g. A step moves along the linearisation, so g falls
    # short of its first-order prediction g + sigma (dt w - W dq) - dt eta g by about
    # 1/2 dq^T (d2g/dq2) dq; eta_d g alone pulls back only eta_d dt of that per step, and the drift
    # settles at drift / (eta_d dt). Here the last step's shortfall, measured along the actual
    # joint displacement, tightens the row by shortfall / dt. It only ever tightens, is capped at
    # curvature_bound |dq|^2 (a kink of a segment distance is not drift), applies to smooth rows
    # only (drift_rows), and is skipped after a jump in q (re-enable).
    if flags[0] != 0 and m > 0:
        compensate = False
        cap = 0.0
        if flags[1] != 0:
            dq2 = 0.0
            for c in range(n):
                dq[c] = q[c] - q_prev[c]
                dq2 += dq[c] * dq[c]
            if dq2 <= dq_jump2:
                compensate = True
                cap = curvature_bound * dq2
        for r in range(m):
            sr = scale[r]
            # this step's prediction of the next slack, from w before its own correction
            b_next = sr * w[r] * dt + slack[r] * one_minus_eta_dt[r]
            if compensate:
                pred = 0.0
                for c in range(n):
                    pred += drift_a[r, c] * dq[c]
                short = _min(_max(drift_b[r] - pred - slack[r], 0.0), cap)
                if flags[2] == 0:
                    short *= drift_rows[r]
                w[r] -= short / sr * inv_dt
            for c in range(n):
                drift_a[r, c] = sr * W[r, c]
            drift_b[r] = b_next
        flags[1] = 1
    # --- bounds: max(-v_max, eta_jl (q_lim - q)) clipped to the velocity limits, then the margin
    crossed = False
    for c in range(n):
        vm = v_max[c]
        for h in range(2):
            B[h, c] = _max(_min((JL[h, c] - q[c]) * jl_eta[c], vm), -vm)
        l[m + c] = B[0, c] + margin
        u[m + c] = B[1, c] - margin
        if l[m + c] > u[m + c]:
            crossed = True
    if crossed:   # a box narrower than 2 margin collapses to its middle
        for c in range(n):
            mid = 0.5 * (B[0, c] + B[1, c])
            u[m + c] = _max(u[m + c], mid)
            l[m + c] = _min(l[m + c], mid)
    for r in range(m):
        u[r] = w[r] - margin
    for j in range(Ax.shape[0]):
        Ax[j] = W_ext[aidx[j]]
    for c in range(n):
        q_prev[c] = q[c]
    total = 0.0
    for j in range(arena.shape[0]):
        total += arena[j]
    # and v itself: a robot without joints has no column of f its targets could reach
    for j in range(v.shape[0]):
        total += v[j]
    return total


def _violation(W, w, x, lb, ub):
    """Worst violation of W x <= w and lb <= x <= ub (0 if none; NaN if any datum is NaN)."""
    m, n = W.shape
    worst = 0.0
    for r in range(m):
        e = 0.0
        for c in range(n):
            e += W[r, c] * x[c]
        worst = _max(worst, e - w[r])
    for c in range(n):
        worst = _max(worst, _max(x[c] - ub[c], lb[c] - x[c]))
    return worst


finish_step = _jit(_finish_step, f"float64({_F4}, {_F2}, {_I1}, {_F1}, {_F2}, {_F2}, {_I1}, {_I1}, {_F1}, {_F1}, {_F1}, "
                                 f"{_F2}, {_I1}, {_I1}, {_F2}, "
                                 f"{_I1}, {_F1}, {_F1}, {_F1}, {_F1}, {_F1}, {_F2}, {_F1}, "
                                 f"{_F1}, {_F1}, {_F1}, float64, float64, float64, float64, "
                                 f"{_F2}, {_F1}, {_F1}, float64, {_F2}, {_F1}, {_F1}, "
                                 f"{_F1}, {_I1}, {_F1}, {_F1})")
violation = _jit(_violation, f"float64({_F2}, {_F1}, {_F1}, {_F1}, {_F1})")
