"""Shaft-shaft collision avoidance for every relative pose, checked against distances computed
independently of ``controllers/`` (mpmath at 60 digits, and a numpy enumeration of the
closest-pair candidates written here).

Near parallel the segment distance is the minimum of smooth branches, one per end of the overlap;
a single VFI row on whichever branch is closest now let the shafts pass through each other (issue
7: 12 mm -> 0.3 mm with every step 'solved'). These tests drive two PSMs into each other through
``TeleopQP`` at exactly parallel, 1e-12 .. 1e-2 rad and crossing, with and without stagger, two
lateral offsets and two push directions, at the dVRK scenario's gains and at Table II's.
"""
import itertools

import mpmath as mp
import numpy as np
import pytest

from controllers import constraints as C
from controllers import geometry as G
from controllers.kinematics import RobotKinematics
from controllers.qp import QPConfig, TeleopQP
from sim_backends.scenes import aim_base

mp.mp.dps = 60
D_SAFE = 0.009
LENGTH = 0.3


# ----------------------------------------------------------------------------- independent references
def exact_distance_np(a0, a1, b0, b1) -> np.ndarray:
    """Minimum of |a0 + s (a1 - a0) - b0 - t (b1 - b0)| over s, t in [0, 1], for arrays of
    segments (..., 3): the four ends against the other segment, and the interior stationary point
    of the 2x2 normal equations (Cramer's rule) where it lies inside."""
    a0, a1, b0, b1 = (np.asarray(x, dtype=float) for x in (a0, a1, b0, b1))
    da, db, r = a1 - a0, b1 - b0, a0 - b0
    dot = lambda x, y: np.einsum("...i,...i->...", x, y)
    A, B, E = dot(da, da), dot(da, db), dot(db, db)
    c, f = dot(da, r), dot(db, r)
    dist = lambda s, t: np.linalg.norm(r + s[..., None] * da - t[..., None] * db, axis=-1)
    one, zero = np.ones_like(A), np.zeros_like(A)
    cands = [dist(s, np.clip((f + B * s) / E, 0.0, 1.0)) for s in (zero, one)]
    cands += [dist(np.clip((B * t - c) / A, 0.0, 1.0), t) for t in (zero, one)]
    det = A * E - B * B
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (B * f - c * E) / det
        t = (A * f - B * c) / det
    inside = (det > 1e-300) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    cands.append(np.where(inside, dist(np.where(inside, s, 0.0), np.where(inside, t, 0.0)), np.inf))
    return np.min(cands, axis=0)


def _mp(x):
    return x if isinstance(x, mp.mpf) else mp.mpf(float(x))


def exact_D_mp(p1, u1, lo1, hi1, p2, u2, lo2, hi2):
    """Squared segment distance in 60-digit arithmetic (candidate enumeration in mpmath; the
    directions are used as given, unit or not, and perturbed inputs keep all their digits)."""
    p1, u1, p2, u2 = (mp.matrix([_mp(x) for x in v]) for v in (p1, u1, p2, u2))
    lo1, hi1, lo2, hi2 = (_mp(x) for x in (lo1, hi1, lo2, hi2))
    dot = lambda a, b: sum(a[i] * b[i] for i in range(3))
    r = p1 - p2

    def D(s, t):
        d = r + s * u1 - t * u2
        return dot(d, d)

    clamp = lambda v, lo, hi: max(lo, min(hi, v))
    a, e = dot(u1, u1), dot(u2, u2)
    b, c, f = dot(u1, u2), dot(u1, r), dot(u2, r)
    cands = [D(s, clamp((f + b * s) / e, lo2, hi2)) for s in (lo1, hi1)]
    cands += [D(clamp((b * t - c) / a, lo1, hi1), t) for t in (lo2, hi2)]
    den = a * e - b * b
    if den > mp.mpf(10) ** -45:
        s = (b * f - c * e) / den
        t = (f + b * s) / e
        if lo1 <= s <= hi1 and lo2 <= t <= hi2:
            cands.append(D(s, t))
    return min(cands)


def rot_mp(u, axis, h):
    """Rodrigues rotation of u about unit axis by angle h, in mpmath."""
    u = [_mp(x) for x in u]
    k = [_mp(x) for x in axis]
    ku = sum(a * b for a, b in zip(k, u))
    kxu = [k[1] * u[2] - k[2] * u[1], k[2] * u[0] - k[0] * u[2], k[0] * u[1] - k[1] * u[0]]
    return [u[i] * mp.cos(h) + kxu[i] * mp.sin(h) + k[i] * ku * (1 - mp.cos(h)) for i in range(3)]


def fd_gradients_mp(p1, u1, p2, u2, lo, hi, h):
    """Central differences of the exact squared distance (60 digits) w.r.t. translation of each
    segment and rotation of each about its own point: (dp1, dw1, dp2, dw2)."""
    out = []
    for which in (0, 1):
        gp, gw = [], []
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1.0
            vals = []
            for sgn in (1, -1):
                P = [_mp(x) for x in (p1 if which == 0 else p2)]
                P[i] += sgn * h
                args = [P, u1, p2, u2] if which == 0 else [p1, u1, P, u2]
                vals.append(exact_D_mp(args[0], args[1], lo, hi, args[2], args[3], lo, hi))
            gp.append((vals[0] - vals[1]) / (2 * h))
            vals = []
            for sgn in (1, -1):
                U = rot_mp(u1 if which == 0 else u2, e, sgn * h)
                args = [p1, U, p2, u2] if which == 0 else [p1, u1, p2, U]
                vals.append(exact_D_mp(args[0], args[1], lo, hi, args[2], args[3], lo, hi))
            gw.append((vals[0] - vals[1]) / (2 * h))
        out += [np.array([float(x) for x in gp]), np.array([float(x) for x in gw])]
    return out


# ----------------------------------------------------------------------------- geometry
def _pose(angle, stagger, lateral, skew=0.0):
    """Shaft 1 along +z from the origin; shaft 2 `lateral` away along x (and `skew` along y),
    shifted by `stagger` along z and rotated by `angle` about y."""
    p1, u1 = np.zeros(3), np.array([0.0, 0.0, 1.0])
    p2 = np.array([lateral, skew, stagger])
    u2 = np.array([np.sin(angle), 0.0, np.cos(angle)])
    return p1, u1, p2, u2


ANGLES = [1e-12, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2, -1e-9, -1e-5]


@pytest.mark.parametrize("angle", [0.0] + ANGLES + [0.3, 1.2, np.pi - 1e-9, np.pi - 1e-3])
@pytest.mark.parametrize("stagger", [0.0, -0.05, 0.12, 0.35])
def test_segment_distance_equals_exact(angle, stagger):
    """The minimum over the five branches is the exact segment distance (60 digits), for every
    angle including exactly parallel, antiparallel, and ends beyond the other segment."""
    for lateral, skew in ((0.01, 0.0), (0.009, 0.004), (0.0, 0.0)):
        p1, u1, p2, u2 = _pose(angle, stagger, lateral, skew)
        D, g, s, t = G.segment_segment(p1, u1, -LENGTH, 0.0, p2, u2, -LENGTH, 0.0)
        ref = exact_D_mp(p1, u1, -LENGTH, 0.0, p2, u2, -LENGTH, 0.0)
        assert abs(D - float(ref)) <= 1e-15 * max(D, 1e-4)
        # (s, t) realise D
        delta = p1 + s * u1 - p2 - t * u2
        assert abs(delta @ delta - D) <= 1e-18
        assert -LENGTH <= s <= 0.0 and -LENGTH <= t <= 0.0


@pytest.mark.parametrize("angle", ANGLES)
@pytest.mark.parametrize("stagger, lateral, skew", [(-0.05, 0.01, 0.0), (0.12, 0.009, 0.003), (-0.2, 0.012, -0.002)])
def test_near_parallel_gradient_matches_exact_finite_differences(angle, stagger, lateral, skew):
    """Full gradient (translation and rotation of both shafts) of the segment distance against
    central differences of the exact distance at 60 digits, at 1e-12 .. 1e-2 rad, where the
    closest pair is at an end of the overlap (the distance is differentiable there; the step is
    far below the angle so the difference stays on one branch)."""
    p1, u1, p2, u2 = _pose(angle, stagger, lateral, skew)
    D, g, s, t = G.segment_segment(p1, u1, -LENGTH, 0.0, p2, u2, -LENGTH, 0.0)
    h = mp.mpf(abs(angle)) * mp.mpf(10) ** -12
    dp1, dw1, dp2, dw2 = fd_gradients_mp(p1, u1, p2, u2, -LENGTH, 0.0, h)
    want = [g, s * np.cross(u1, g), -g, -t * np.cross(u2, g)]
    for fd, w in zip((dp1, dw1, dp2, dw2), want):
        assert np.allclose(w, fd, rtol=1e-7, atol=1e-12 * np.linalg.norm(g)), (w, fd)
    # the rotation part is not negligible here: it is what closes the far end of the overlap
    assert np.linalg.norm(dw1) + np.linalg.norm(dw2) > 1e-2 * np.linalg.norm(dp1)


@pytest.mark.parametrize("angle", [1e-12, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2, 0.3, 1.2, np.pi - 1e-3, np.pi - 1e-9])
def test_crossing_gradient_matches_exact_finite_differences(angle):
    """Shafts whose closest pair is inside both segments (interior branch): same check."""
    # shaft 2 passes 10 mm (along y) beside shaft 1's point s = -0.14 at its own t = -0.15
    p2 = np.array([0.15 * np.sin(angle), 0.01, 0.15 * np.cos(angle) - 0.14])
    p1, u1 = np.zeros(3), np.array([0.0, 0.0, 1.0])
    u2 = np.array([np.sin(angle), 0.0, np.cos(angle)])
    D, g, s, t = G.segment_segment(p1, u1, -LENGTH, 0.0, p2, u2, -LENGTH, 0.0)
    assert -LENGTH < s < 0.0 and -LENGTH < t < 0.0  # interior
    h = mp.mpf(min(angle, np.pi - angle)) * mp.mpf(10) ** -12
    dp1, dw1, dp2, dw2 = fd_gradients_mp(p1, u1, p2, u2, -LENGTH, 0.0, h)
    for fd, w in zip((dp1, dw1, dp2, dw2), [g, s * np.cross(u1, g), -g, -t * np.cross(u2, g)]):
        assert np.allclose(w, fd, rtol=1e-6, atol=1e-10 * np.linalg.norm(g)), (w, fd)


def test_every_branch_gradient_matches_finite_differences():
    """Each of the five branch functions (not only the minimum) has the envelope gradient: the
    rows of the constraint linearise their own branch correctly (exact arithmetic, fixed end or
    clamped projection recomputed at each perturbed pose)."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        p1, p2 = rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.05, 0.05, 3)
        u1, u2 = rng.normal(size=3), rng.normal(size=3)
        u1, u2 = u1 / np.linalg.norm(u1), u2 / np.linalg.norm(u2)
        br = G.segment_branches(p1, u1, -LENGTH, 0.0, p2, u2, -LENGTH, 0.0)
        for k, (s, t, D) in enumerate(br):
            if not np.isfinite(D):
                continue
            g = 2.0 * (p1 + s * u1 - p2 - t * u2)

            def branch(P1, U1, P2, U2):
                got = G.segment_branches(P1, U1, -LENGTH, 0.0, P2, U2, -LENGTH, 0.0)[k]
                return got[2]

            H = 1e-7
            for i in range(3):
                e = np.zeros(3)
                e[i] = H
                num = (branch(p1 + e, u1, p2, u2) - branch(p1 - e, u1, p2, u2)) / (2 * H)
                assert abs(num - g[i]) <= 1e-6, (k, i)
                rp = lambda a: u1 * np.cos(a) + np.cross(e / H, u1) * np.sin(a) + (e / H) * ((e / H) @ u1) * (1 - np.cos(a))
                num = (branch(p1, rp(H), p2, u2) - branch(p1, rp(-H), p2, u2)) / (2 * H)
                assert abs(num - (s * np.cross(u1, g))[i]) <= 1e-6, (k, i)


def test_independent_references_agree():
    """The numpy enumeration used by the QP sweeps agrees with the 60-digit reference."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        p1, p2 = rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.05, 0.05, 3)
        u1, u2 = rng.normal(size=3), rng.normal(size=3)
        if rng.random() < 0.3:
            u2 = u1 + rng.normal(size=3) * 10.0 ** rng.uniform(-12, -3)
        u1, u2 = u1 / np.linalg.norm(u1), u2 / np.linalg.norm(u2)
        ref = float(mp.sqrt(exact_D_mp(p1, u1, -LENGTH, 0.0, p2, u2, -LENGTH, 0.0)))
        got = float(exact_distance_np(p1 - LENGTH * u1, p1, p2 - LENGTH * u2, p2))
        assert abs(got - ref) <= 1e-9


# ----------------------------------------------------------------------------- driven through Problem (6)
GAINS = {"dvrk": (20.0, 5.0), "table2": (1.0, 1.0)}


def _drive(angle, stagger, lateral, push, gains, steps=1500):
    """Two PSMs with vertical shafts whose remote centres are `lateral` apart along x, the right
    one `stagger` higher; the right shaft turned by `angle` (about whichever of its yaw and pitch
    axes, and in whichever sense, starts the shafts farthest apart: the sweep starts outside the
    fixture); both tips commanded 30 mm along `push`. Perfect servos. Returns the minimum exact
    shaft distance seen (m), the starting distance and the statuses."""
    eta, eta_d = gains
    kins = [RobotKinematics("left", "psm", aim_base([0.0, 0.0, 0.1], [0.0, 0.0, 0.0])),
            RobotKinematics("right", "psm", aim_base([lateral, 0.0, 0.1 + stagger], [lateral, 0.0, 0.0]))]
    cons = [C.shaft_shaft("shaft_shaft", 0, 1, d_safe=D_SAFE, eta_d=eta_d),
            C.JointLimits("left/joint_limits", 0, eta_d=eta_d), C.JointLimits("right/joint_limits", 1, eta_d=eta_d)]
    qp = TeleopQP(kins, cons, QPConfig(beta=0.5, eta=eta, lambdas=[[0.01] * 6] * 2))

    def distance():
        return float(exact_distance_np(*kins[0].shaft_segment(), *kins[1].shaft_segment()))

    q_left = np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])
    kins[0].update(q_left)
    starts = []
    for joint, sense in itertools.product((0, 1), (1.0, -1.0)):
        q = q_left.copy()
        q[joint] = sense * angle
        kins[1].update(q)
        starts.append((distance(), joint, sense, q))
    d0, _, _, q_right = max(starts, key=lambda x: x[0])
    qs = [q_left, q_right]
    for k, q in zip(kins, qs):
        k.update(q)
    td = [k.t + 0.03 * np.asarray(push) for k in kins]
    rd = [k.r.copy() for k in kins]
    statuses = set()
    segs = np.zeros((steps, 4, 3))
    for i in range(steps):
        res = qp.step(qs, td, rd)
        statuses.add(res.status)
        qs = [q + 0.001 * res.qdot[s] for q, s in zip(qs, qp.cols)]
        for k, q in zip(kins, qs):
            k.update(q)
        segs[i, :2] = kins[0].shaft_segment()
        segs[i, 2:] = kins[1].shaft_segment()
    dmin = float(exact_distance_np(segs[:, 0], segs[:, 1], segs[:, 2], segs[:, 3]).min())
    return dmin, d0, statuses


# at 0.3 rad the shafts cross (the interior branch binds)
SWEEP_ANGLES = [0.0, 1e-12, 1e-9, 1e-6, 1e-4, 1e-2, 0.3]


@pytest.mark.parametrize("gains", list(GAINS))
@pytest.mark.parametrize("angle", SWEEP_ANGLES)
def test_shafts_never_pass_through_each_other(angle, gains):
    """For each relative angle: no stagger or 60 mm of stagger, remote centres 9.2 mm or 12 mm
    apart, pushed along the line of centres or diagonally (four runs), 1500 steps each. The exact distance
    never falls below d_safe - 0.05 mm; the case is real (the distance comes close to d_safe
    where the push closes the shafts). (Without stagger the shafts' distance can never exceed
    the centres' distance: both shafts pass through their remote centres.)"""
    worst = np.inf
    # half of the 2x2x2 design: each level of each factor twice, each pair of levels once
    for stagger, lateral, push in ((0.06, 0.0092, (-1.0, 0.0, 0.0)), (0.0, 0.0092, (-0.6, 0.8, 0.0)),
                                   (0.06, 0.012, (-0.6, 0.8, 0.0)), (0.0, 0.012, (-1.0, 0.0, 0.0))):
        dmin, d0, statuses = _drive(angle, stagger, lateral, push, GAINS[gains])
        assert d0 >= D_SAFE  # the case starts outside the fixture
        assert statuses <= {"solved", "solved_inaccurate"}, (stagger, lateral, push, statuses)
        assert dmin >= D_SAFE - 5e-5, (stagger, lateral, push, dmin)
        worst = min(worst, dmin)
    assert worst < D_SAFE + 5e-4  # the push reached the constraint


def test_parallel_at_d_safe_holds_on_the_first_step():
    """Exactly parallel, overlapping shafts starting at d = d_safe: the first steps keep d_safe
    (one linearised closest pair missed the rotation that closes the other end: 8.687 mm)."""
    dmin, d0, statuses = _drive(0.0, 0.06, D_SAFE, (-1.0, 0.0, 0.0), GAINS["dvrk"], steps=5)
    assert abs(d0 - D_SAFE) < 1e-12
    assert statuses == {"solved"}
    assert dmin >= D_SAFE - 1e-6


def test_a_shaft_shaft_constraint_is_reported_once_under_its_own_name():
    """The five branch rows of a shaft-shaft constraint are one fixture: the check before enabling
    (``fixture_violations``) and the run summary (``constraint_summary``) name it once, by the
    constraint's name (not its branch rows ``/a_lo`` ...), with the exact segment distance.
    Two parallel vertical PSM shafts whose remote centres are 6 mm apart, d_safe 9 mm."""
    from bridge.recorder import constraint_summary
    from bridge.watchdogs import fixture_violations

    kins = [RobotKinematics("left", "psm", aim_base([0.0, 0.0, 0.1], [0.0, 0.0, 0.0])),
            RobotKinematics("right", "psm", aim_base([0.006, 0.0, 0.16], [0.006, 0.0, 0.0]))]
    qs = [np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])] * 2
    cons = [C.shaft_shaft("shafts", 0, 1, d_safe=D_SAFE)]
    qp = TeleopQP(kins, cons, QPConfig(lambdas=[[0.01] * 6] * 2))
    for k, q in zip(kins, qs):
        k.update(q)
    exact = float(exact_distance_np(*kins[0].shaft_segment(), *kins[1].shaft_segment()))
    assert exact == pytest.approx(0.006, abs=1e-9)
    found = fixture_violations(cons, kins, qs)
    assert [(name, d_safe, zone) for name, _, d_safe, zone in found] == [("shafts", D_SAFE, C.RESTRICTED)]
    assert found[0][1] == pytest.approx(exact, abs=1e-12)
    qp.step(qs, [k.t.copy() for k in kins], [k.r.copy() for k in kins])
    summary = constraint_summary(qp, qp.dist[None, :].copy())
    assert list(summary) == ["shafts"]
    assert summary["shafts"]["min_distance_mm"] == pytest.approx(exact * 1e3, abs=1e-4)
