"""controllers/jaw.py: the jaw setpoint from the master's gripper, clamped and rate-limited from
the measured jaw, against a step-by-step hand computation."""
import math
import random

import pytest

from controllers.jaw import JawFollower

NAN = float("nan")


def test_no_setpoint_without_a_jaw_reading_or_while_the_gripper_is_nan():
    f = JawFollower(-0.7, 1.4, 2.0)
    assert f.step(0.5, NAN, 0.0) is None             # nothing to start from
    assert f.step(NAN, 0.3, 0.0) is None             # not following
    assert f.step(0.5, math.inf, 0.0) is None


def test_it_starts_at_the_measured_jaw_and_moves_at_most_rate_dt():
    f = JawFollower(-0.7, 1.4, 2.0)
    assert f.step(1.0, 0.2, 10.0) == 0.2             # no jump at the start
    assert f.step(1.0, 0.9, 10.01) == pytest.approx(0.22)       # the measurement is used only to start
    assert f.step(1.0, 0.9, 10.02) == pytest.approx(0.24)
    assert f.step(0.245, 0.9, 10.03) == pytest.approx(0.245)    # within reach: exactly there
    assert f.step(-1.0, 0.9, 10.04) == pytest.approx(0.225)     # and back down at the same rate


def test_the_target_is_clamped_to_the_range():
    f = JawFollower(-0.2, 1.2, 1000.0)
    assert f.step(5.0, 1.0, 0.0) == 1.0
    assert f.step(5.0, 1.0, 0.01) == 1.2             # 1000 rad/s would reach 11: clamped at hi
    assert f.step(-5.0, 1.0, 0.02) == -0.2           # and lo
    g = JawFollower(-0.2, 1.2, 1.0)
    assert g.step(0.0, 1.3, 0.0) == 1.2              # measured beyond the range: the start is inside it
    assert g.step(0.0, 1.3, 0.01) == pytest.approx(1.19)
    assert JawFollower(-0.2, 1.2, 1.0).step(0.0, -0.5, 0.0) == -0.2


def test_a_pause_is_not_a_large_step_and_time_never_runs_backwards():
    f = JawFollower(-0.7, 1.4, 2.0, max_dt=0.01)
    f.step(1.4, 0.0, 0.0)
    assert f.step(1.4, 0.0, 5.0) == pytest.approx(0.02)        # 5 s gap counts as max_dt
    assert f.step(1.4, 0.0, 4.0) == pytest.approx(0.02)        # a clock going back: no step
    assert f.step(1.4, 0.0, 4.005) == pytest.approx(0.03)


def test_after_a_nan_it_starts_again_from_the_measured_jaw():
    f = JawFollower(-0.7, 1.4, 2.0)
    f.step(1.0, 0.0, 0.0)
    f.step(1.0, 0.0, 0.01)
    assert f.step(NAN, 0.0, 0.02) is None
    assert f.step(1.0, 0.8, 0.03) == 0.8


def test_random_sequences_never_exceed_the_rate_or_the_range_once_inside():
    rng = random.Random(5)
    for _ in range(200):
        lo, hi = -rng.random(), rng.random() + 0.1
        rate = rng.uniform(0.1, 10.0)
        f = JawFollower(lo, hi, rate, max_dt=0.01)
        t, prev = 0.0, None
        for _ in range(200):
            t += rng.choice((0.001, 0.002, 0.02, -0.001))
            g = rng.choice((NAN, rng.uniform(-3, 3)))
            out = f.step(g, rng.uniform(lo, hi), t)
            if out is None:
                assert math.isnan(g)
                prev = None
                continue
            if prev is not None:
                assert abs(out - prev[0]) <= rate * min(max(t - prev[1], 0.0), 0.01) + 1e-12
            assert lo - 1e-12 <= out <= hi + 1e-12
            prev = (out, t)


@pytest.mark.parametrize("args", [(1.0, 0.5, 1.0), (0.0, 0.0, 1.0), (NAN, 1.0, 1.0), (0.0, 1.0, 0.0),
                                  (0.0, 1.0, -1.0), (0.0, 1.0, math.inf)])
def test_bad_settings_are_refused(args):
    with pytest.raises(ValueError):
        JawFollower(*args)


@pytest.mark.parametrize("max_dt", [0.0, -0.01, NAN])
def test_a_bad_max_dt_is_refused_naming_it(max_dt):
    with pytest.raises(ValueError, match=r"max_dt: expected > 0, got"):
        JawFollower(0.0, 1.0, 1.0, max_dt)


@pytest.mark.parametrize("lo, hi, start, gripper", [
    (-1.0, 0.6407893801613523, -0.9574787852169906, 5.0),      # s + (hi - s) is 2 ulp above hi
    (-1.6600752061328554, 2.0, 0.8132367571723567, -5.0),      # s - (s - lo) is 2 ulp below lo
])
def test_a_step_that_just_reaches_the_edge_of_the_range_is_exactly_the_edge(lo, hi, start, gripper):
    """When the step is exactly the distance left, the setpoint is the target itself, never the
    sum (which rounds past the edge of the range for these numbers): the jaw is never commanded
    outside its range, not even by an ulp."""
    edge = hi if gripper > hi else lo
    j = JawFollower(lo, hi, 1.0, max_dt=5.0)
    assert j.step(gripper, start, 0.0) == start
    dt = abs(edge - start)                     # rate 1: the limit is exactly the distance left
    assert j.step(gripper, start, dt) == edge
    assert lo <= j.setpoint <= hi


def test_a_bad_range_or_rate_is_an_error_that_says_which_and_what_it_got():
    with pytest.raises(ValueError, match=r"^jaw range: expected finite lo < hi, got \[1\.0, 0\.5\]$"):
        JawFollower(1.0, 0.5, 1.0)
    with pytest.raises(ValueError, match=r"^jaw rate: expected a positive finite rad/s, got -2\.0$"):
        JawFollower(-0.2, 1.2, -2.0)
