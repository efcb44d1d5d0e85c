"""Distance functions and their gradients against central finite differences and brute force."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from controllers import geometry as G

vec = arrays(np.float64, 3, elements=st.floats(-0.2, 0.2))
H = 1e-6


def unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-3 else np.array([0.0, 0.0, 1.0])


def fd(f, x, h=H):
    g = np.zeros(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        g[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def fd_dir(f, u, h=H):
    """Directional derivatives of f along rotations of the unit vector u: returns g with
    g . (w x u) = d/dt f(rot(w t) u) for w in the basis; compare with g_u projected."""
    out = []
    for i in range(3):
        w = np.zeros(3)
        w[i] = 1.0
        def rot(a):
            th = a
            k = w
            return u * np.cos(th) + np.cross(k, u) * np.sin(th) + k * (k @ u) * (1 - np.cos(th))
        out.append((f(rot(h)) - f(rot(-h))) / (2 * h))
    return np.array(out)


@settings(max_examples=200, deadline=None)
@given(vec, vec, vec)
def test_point_line_gradients(x, p, u):
    u = unit(u)
    D, gx, gu = G.point_line(x, p, u)
    assert np.allclose(fd(lambda y: G.point_line(y, p, u)[0], x), gx, atol=1e-7)
    assert np.allclose(fd(lambda y: G.point_line(x, y, u)[0], p), -gx, atol=1e-7)
    # rotating u about axis w changes u by w x u: dD = gu . (w x u) = (u x gu) . w
    assert np.allclose(fd_dir(lambda v: G.point_line(x, p, v)[0], u), np.cross(u, gu), atol=1e-7)
    v = x - p
    assert np.isclose(D, np.linalg.norm(np.cross(v, u)) ** 2)


@settings(max_examples=200, deadline=None)
@given(vec, vec)
def test_point_point_gradient(a, b):
    D, g = G.point_point(a, b)
    assert np.isclose(D, np.sum((a - b) ** 2))
    assert np.allclose(fd(lambda y: G.point_point(y, b)[0], a), g, atol=1e-7)


def brute_segment(p1, u1, lo1, hi1, p2, u2, lo2, hi2, n=801):
    s = np.linspace(lo1, hi1, n)
    t = np.linspace(lo2, hi2, n)
    c1 = p1[None, :] + s[:, None] * u1
    c2 = p2[None, :] + t[:, None] * u2
    d = np.linalg.norm(c1[:, None, :] - c2[None, :, :], axis=2)
    return d.min()


@settings(max_examples=60, deadline=None)
@given(vec, vec, vec, vec)
def test_segment_distance_matches_brute_force(p1, u1, p2, u2):
    u1, u2 = unit(u1), unit(u2)
    D, *_ = G.segment_segment(p1, u1, -0.3, 0.0, p2, u2, -0.3, 0.0)
    ref = brute_segment(p1, u1, -0.3, 0.0, p2, u2, -0.3, 0.0)
    assert np.sqrt(D) <= ref + 1e-12
    assert np.sqrt(D) >= ref - 0.3 * 2 / 800  # grid resolution bound


@settings(max_examples=200, deadline=None)
@given(vec, vec, vec, vec)
def test_segment_gradients_fd(p1, u1, p2, u2):
    u1, u2 = unit(u1), unit(u2)
    args = (-0.3, 0.0)
    D, g, s, t = G.segment_segment(p1, u1, *args, p2, u2, *args)
    if abs(abs(u1 @ u2) - 1.0) < 1e-6:
        return  # near parallel: covered with exact arithmetic in test_shaft_shaft.py
    f1 = lambda y: G.segment_segment(y, u1, *args, p2, u2, *args)[0]
    f2 = lambda y: G.segment_segment(p1, u1, *args, y, u2, *args)[0]
    fu1 = lambda v: G.segment_segment(p1, v, *args, p2, u2, *args)[0]
    fu2 = lambda v: G.segment_segment(p1, u1, *args, p2, v, *args)[0]
    # The distance is C1 but its curvature jumps where the closest pair moves from one branch to
    # another (an end starts or stops being the closest): a small step keeps the central
    # difference's error there (h times the jump) below the tolerance.
    h = 1e-7
    assert np.allclose(fd(f1, p1, h), g, atol=2e-6)
    assert np.allclose(fd(f2, p2, h), -g, atol=2e-6)
    assert np.allclose(fd_dir(fu1, u1, h), np.cross(u1, s * g), atol=2e-6)
    assert np.allclose(fd_dir(fu2, u2, h), np.cross(u2, -t * g), atol=2e-6)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-4, -1e-9, -1e-6])
def test_parallel_and_nearly_parallel_shafts(angle):
    """Two 300 mm shafts 10 mm apart, at a tiny angle: finite, correct distance, finite gradient,
    matching finite differences where the distance is differentiable."""
    p1 = np.array([0.0, 0.0, 0.0])
    u1 = np.array([0.0, 0.0, 1.0])
    p2 = np.array([0.01, 0.0, -0.05])  # ends offset: no corner-to-corner coincidence (a real kink)
    u2 = np.array([np.sin(angle), 0.0, np.cos(angle)])
    D, g, s, t = G.segment_segment(p1, u1, -0.3, 0.0, p2, u2, -0.3, 0.0)
    ref = brute_segment(p1, u1, -0.3, 0.0, p2, u2, -0.3, 0.0, n=2001)
    assert np.isfinite(D) and np.all(np.isfinite(g))
    assert abs(np.sqrt(D) - ref) < 1e-6
    # translation gradient is well defined even for parallel shafts: it pushes them apart along x
    assert np.allclose(g / np.linalg.norm(g), [-1.0, 0.0, 0.0], atol=1e-3)
    f1 = lambda y: G.segment_segment(y, u1, -0.3, 0.0, p2, u2, -0.3, 0.0)[0]
    assert np.allclose(fd(f1, p1), g, atol=1e-7)


def test_no_jump_through_parallel():
    """Sweep the angle between two shafts through zero: the distance changes continuously
    (Lipschitz in the angle), unlike infinite-line formulas that jump or return inf."""
    p1, u1 = np.zeros(3), np.array([0.0, 0.0, 1.0])
    p2 = np.array([0.01, 0.002, 0.0])
    angles = np.linspace(-1e-3, 1e-3, 2001)
    d = []
    for a in angles:
        u2 = np.array([np.sin(a), 0.0, np.cos(a)])
        d.append(np.sqrt(G.segment_segment(p1, u1, -0.3, 0.0, p2, u2, -0.3, 0.0)[0]))
    d = np.array(d)
    assert np.all(np.isfinite(d))
    # |dd/dangle| <= segment length: the max step between samples is bounded accordingly
    assert np.max(np.abs(np.diff(d))) <= 0.3 * (angles[1] - angles[0]) + 1e-12


def test_parallel_overlap_gives_an_end_of_the_overlap():
    """Parallel overlapping segments: every pair across the overlap is closest; the branches give
    an end of the overlap (where a rotation would first close the gap)."""
    s, t = G.segment_params(np.zeros(3), np.array([0, 0, 1.0]), -0.3, 0.0,
                            np.array([0.01, 0, -0.1]), np.array([0, 0, 1.0]), -0.3, 0.0)
    # overlap on line 1 is s in [-0.3, -0.1]; t is the matching point on line 2
    assert np.isclose(s, -0.3) or np.isclose(s, -0.1)
    assert np.isclose(t, s + 0.1)


def test_point_plane():
    n = np.array([0.0, 0.0, 1.0])
    assert G.point_plane(np.array([0.1, 0.2, 0.05]), n, 0.02) == pytest.approx(0.03)


def test_every_segment_branch_stays_in_both_ranges_and_minimises_over_its_own():
    """Each of the five branches of ``segment_branches`` with ranges of different lengths and
    offsets (a shaft [-L, 0] against a world segment [lo, hi], or any two): s in [lo1, hi1], t in
    [lo2, hi2], D = |p1 + s u1 - p2 - t u2|^2, and an end branch's free parameter minimises D over
    its own range (a dense grid, independent of the closed form); the interior pair, when there
    is one, is interior to both."""
    rng = np.random.default_rng(11)
    grid = np.linspace(0.0, 1.0, 2001)
    for _ in range(300):
        p1, p2 = rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.05
        u1, u2 = rng.normal(size=3), rng.normal(size=3)
        u1, u2 = u1 / np.linalg.norm(u1), u2 / np.linalg.norm(u2)
        lo1, lo2 = -rng.random() * 0.2, -rng.random() * 0.1
        hi1, hi2 = lo1 + rng.random() * 0.2 + 1e-3, lo2 + rng.random() * 0.3 + 1e-3

        def D(s, t):
            d = p1 + np.multiply.outer(s, u1) - p2 - np.multiply.outer(t, u2)
            return np.sum(d * d, axis=-1)

        br = G.segment_branches(p1, u1, lo1, hi1, p2, u2, lo2, hi2)
        for j, (s, t, d2) in enumerate(br):
            if j == 0 and d2 == np.inf:
                continue
            if j == 0:
                assert lo1 < s < hi1 and lo2 < t < hi2
            assert lo1 <= s <= hi1 and lo2 <= t <= hi2, (j, s, t, (lo1, hi1, lo2, hi2))
            assert d2 == pytest.approx(float(D(s, t)), rel=1e-12, abs=1e-18)
            if j in (1, 2):
                assert s == (lo1 if j == 1 else hi1)
                assert d2 <= D(s, lo2 + (hi2 - lo2) * grid).min() + 1e-15
            elif j in (3, 4):
                assert t == (lo2 if j == 3 else hi2)
                assert d2 <= D(lo1 + (hi1 - lo1) * grid, t).min() + 1e-15


def test_no_interior_pair_is_nan_nan_inf_whatever_the_buffer_held():
    """Parallel segments have no interior pair: branch 0 is (nan, nan, inf) as documented, also
    when the output buffer held numbers from an earlier call (the rows reuse theirs)."""
    out = np.full((5, 3), 7.0)
    G.branches((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), -1.0, 1.0, (0.0, 0.1, 0.0), (1.0, 0.0, 0.0), -1.0, 1.0, out)
    assert np.isnan(out[0, 0]) and np.isnan(out[0, 1]) and out[0, 2] == np.inf
    s, t, d2 = G.segment_branches(np.zeros(3), np.array([1.0, 0, 0]), -1.0, 1.0, np.array([0, 0.1, 0]),
                                  np.array([1.0, 0, 0]), -1.0, 1.0)[0]
    assert np.isnan(s) and np.isnan(t) and d2 == np.inf
