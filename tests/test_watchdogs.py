"""The watchdogs as pure functions: each rule on its own, with the limits at their edges."""
import math

import numpy as np
import pytest

from bridge import watchdogs as WD
from bridge.events import Code
from drivers.base import MasterSnapshot, OperatingState, SlaveSnapshot

DT = 0.001
LIM = WD.Limits(period_s=DT, slave_timeout_s=3 * DT, master_timeout_s=3 * DT,
                track=(np.array([0.5, 0.5, 0.05]),))
NOW = 10.0


def slave(**kw):
    base = dict(stamp=NOW, position=np.array([0.1, -0.2, 0.1]), velocity=np.zeros(3),
                state=OperatingState.ENABLED, is_homed=True)
    base.update(kw)
    return SlaveSnapshot(**base)


def master(**kw):
    base = dict(stamp=NOW, position=np.zeros(3), orientation=np.array([1.0, 0.0, 0.0, 0.0]),
                state=OperatingState.ENABLED, operator_present=True)
    base.update(kw)
    return MasterSnapshot(**base)


def test_fresh_is_one_rule_with_half_a_period_of_slack():
    assert WD.fresh(NOW - 2.5 * DT, NOW, 3 * DT, DT)
    assert not WD.fresh(NOW - 2.5 * DT - 1e-9, NOW, 3 * DT, DT)
    assert not WD.fresh(0.0, NOW, 3 * DT, DT)        # stamp 0: no valid data
    assert not WD.fresh(-1.0, 0.5, 3 * DT, DT)


Q_CMD = np.array([0.1, -0.2, 0.1])


@pytest.mark.parametrize("snap, code", [
    (None, Code.SLAVE_NO_DATA),
    (slave(stamp=0.0), Code.SLAVE_NO_DATA),
    (slave(stamp=NOW - 3 * DT), Code.SLAVE_STALE),
    (slave(state=OperatingState.FAULT), Code.SLAVE_FAULT),
    (slave(state=OperatingState.PAUSED), Code.SLAVE_NOT_ENABLED),
    (slave(state=OperatingState.DISABLED), Code.SLAVE_NOT_ENABLED),
    (slave(position=np.array([0.1, np.nan, 0.1])), Code.SLAVE_NON_FINITE),
    (slave(velocity=np.array([0.0, np.inf, 0.0])), Code.SLAVE_NON_FINITE),
    (slave(position=np.zeros(2), velocity=np.zeros(2)), Code.SLAVE_SHAPE),
    (slave(position=Q_CMD + [0.0, 0.0, 0.0501]), Code.TRACKING_ERROR),
    (slave(position=Q_CMD + [-0.5001, 0.0, 0.0]), Code.TRACKING_ERROR),
])
def test_each_slave_rule_faults_with_its_code(snap, code):
    f = WD.slave_fault("PSM1", snap, Q_CMD, LIM.track[0], NOW, LIM, detail="amplifier off")
    assert f is not None and f.code is code and f.source == "PSM1"
    if code is Code.SLAVE_FAULT:
        assert "amplifier off" in f.message
    if code is Code.TRACKING_ERROR:
        assert "joint" in f.message and "limit" in f.message


def test_a_good_slave_within_its_tracking_limits_passes():
    snap = slave(position=Q_CMD + [0.4999, -0.4999, 0.0499])
    assert WD.slave_fault("PSM1", snap, Q_CMD, LIM.track[0], NOW, LIM) is None
    assert WD.slave_unusable(snap, 3, NOW, LIM) is None


@pytest.mark.parametrize("snap, why", [
    (None, "no data"), (slave(stamp=NOW - 0.01), "stale"), (slave(state=OperatingState.DISABLED), "DISABLED"),
    (slave(velocity=np.zeros(2)), "joint values"), (slave(position=np.array([0.0, math.nan, 0.0])), "non-finite"),
])
def test_slave_unusable_names_the_reason(snap, why):
    assert why in WD.slave_unusable(snap, 3, NOW, LIM)


@pytest.mark.parametrize("snap, code", [
    (master(position=np.array([0.0, np.nan, 0.0])), Code.MASTER_NON_FINITE),
    (master(orientation=np.zeros(4)), Code.MASTER_NON_FINITE),
    (master(orientation=np.array([3.0, 0.0, 0.0, 0.0])), Code.MASTER_NON_FINITE),
    (master(state=OperatingState.FAULT), Code.MASTER_FAULT),
])
def test_master_faults(snap, code):
    f = WD.master_fault("MTMR", snap)
    assert f is not None and f.code is code


def test_stale_or_disabled_master_is_unusable_but_not_a_fault():
    for snap in (master(stamp=NOW - 0.01), master(state=OperatingState.DISABLED), None):
        assert WD.master_fault("MTMR", snap) is None
        assert WD.master_unusable(snap, NOW, LIM) is not None
    assert WD.master_unusable(master(), NOW, LIM) is None
    # a slightly unnormalised quaternion is a rounding error, not garbage
    assert WD.master_unusable(master(orientation=np.array([1.2, 0.0, 0.0, 0.0])), NOW, LIM) is None


# --------------------------------------------------------------------------- edges and messages
# Binary-exact times (multiples of 2**-10 s) put a value exactly on each limit, where the rule
# must not fire; the messages are the operator's only account of a fault, so each one is checked
# word for word, with numbers large enough that a wrong unit or scale shows in the printed digits.
P2 = 2.0 ** -10
LIM2 = WD.Limits(period_s=P2, slave_timeout_s=3 * P2, master_timeout_s=3 * P2,
                 track=(np.array([0.5, 0.5, 0.05]),), future_s=2 * P2)


def test_fresh_and_in_future_at_their_limits():
    """Exactly at the freshness limit (timeout less half a period) a sample is still fresh, by
    stamp and by arrival; a stamp of exactly 0 is never valid, even right after time 0; a stamp
    exactly future_s ahead is not yet 'in the future'."""
    limit = 2.5 * P2
    assert WD.fresh(NOW - limit, NOW, 3 * P2, P2)
    assert WD.fresh(NOW, NOW, 3 * P2, P2, arrival=NOW - limit)
    assert not WD.fresh(NOW, NOW, 3 * P2, P2, arrival=NOW - limit - P2)
    assert not WD.fresh(0.0, P2, 3 * P2, P2)
    assert not WD.in_future(NOW + 2 * P2, NOW, LIM2)
    assert WD.in_future(NOW + 3 * P2, NOW, LIM2)


def test_quat_ok_rejects_the_norm_limits_and_other_shapes():
    """Squared norms of exactly 0.25 and 4 are outside the open window; a 3- or 5-vector is no
    quaternion whatever its norm."""
    assert WD.quat_ok(np.array([0.5 + 1e-9, 0.0, 0.0, 0.0])) and WD.quat_ok(np.array([2.0 - 1e-9, 0.0, 0.0, 0.0]))
    assert not WD.quat_ok(np.array([0.5, 0.0, 0.0, 0.0]))
    assert not WD.quat_ok(np.array([2.0, 0.0, 0.0, 0.0]))
    assert not WD.quat_ok(np.array([1.0, 0.0, 0.0]))
    assert not WD.quat_ok(np.array([1.0, 0.0, 0.0, 0.0, 0.0]))


SLOW = WD.Limits(period_s=DT, slave_timeout_s=0.1, master_timeout_s=0.1, track=LIM.track, future_s=0.05)


@pytest.mark.parametrize("snap, kw, code, message", [
    (None, {}, Code.SLAVE_NO_DATA, "no valid joint state"),
    (slave(stamp=NOW + 0.2), {}, Code.SLAVE_STAMP_FUTURE, "joint state stamped 200.0 ms in the future (tolerance 50.0 ms)"),
    (slave(stamp=NOW - 0.2), {}, Code.SLAVE_STALE, "joint state is 200.0 ms old (limit 100.0 ms)"),
    (slave(seq=7), {"arrival": NOW - 0.2}, Code.SLAVE_STALE, "no new sample for 200.0 ms (seq 7 re-stamped; limit 100.0 ms)"),
    (slave(state=OperatingState.FAULT), {}, Code.SLAVE_FAULT, "slave reports FAULT (no detail)"),
    (slave(state=OperatingState.FAULT), {"detail": "PSM1: encoder"}, Code.SLAVE_FAULT, "slave reports FAULT (PSM1: encoder)"),
    (slave(velocity=np.zeros(2)), {}, Code.SLAVE_SHAPE, "(3,) joint positions and (2,) velocities, expected (3,)"),
    (slave(position=np.zeros(4)), {}, Code.SLAVE_SHAPE, "(4,) joint positions and (3,) velocities, expected (3,)"),
    (slave(position=Q_CMD + [0.0, 0.0, 0.06]), {}, Code.TRACKING_ERROR, "joint 3 is 0.0600 from its setpoint (limit 0.0500)"),
    (slave(position=Q_CMD + [0.0, -0.7, 0.0]), {}, Code.TRACKING_ERROR, "joint 2 is 0.7000 from its setpoint (limit 0.5000)"),
])
def test_each_slave_fault_says_what_happened(snap, kw, code, message):
    """Each slave rule's fault carries the slave's name, the rule's code and a message with the
    measured numbers (ages and limits in ms, the 1-based joint that is furthest beyond its own
    limit, its error and that limit)."""
    f = WD.slave_fault("PSM1", snap, Q_CMD, SLOW.track[0], NOW, SLOW, **kw)
    assert (f.source, f.code, f.message) == ("PSM1", code, message)


def test_slave_fault_state_message_names_the_state():
    f = WD.slave_fault("PSM1", slave(state=OperatingState.PAUSED), Q_CMD, LIM.track[0], NOW, LIM)
    assert f.code is Code.SLAVE_NOT_ENABLED and OperatingState.PAUSED.value in f.message


def test_tracking_error_names_the_joint_furthest_beyond_its_own_limit():
    """Several joints beyond their limits: the report names the one with the largest excess over
    its own limit (the first of equal ones), not the one with the largest error."""
    track = np.array([0.5, 0.5, 0.05])
    cases = [([0.6, 0.0, 0.06], "joint 1 is 0.6000 from its setpoint (limit 0.5000)"),   # 0.1 > 0.01
             ([0.52, 0.0, 0.08], "joint 3 is 0.0800 from its setpoint (limit 0.0500)"),  # 0.03 > 0.02
             ([0.0, -0.7, 0.3], "joint 3 is 0.3000 from its setpoint (limit 0.0500)"),   # 0.25 > 0.2
             ([0.75, -0.75, 0.0], "joint 1 is 0.7500 from its setpoint (limit 0.5000)")]  # equal: the first
    for d, message in cases:
        f = WD.slave_fault("PSM1", slave(position=np.array(d)), np.zeros(3), track, NOW, LIM)
        assert f.code is Code.TRACKING_ERROR and f.message == message, d
    rng = np.random.default_rng(8)      # against the vector form: err > track, argmax(err - track)
    for _ in range(2000):
        q, cmd = rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3)
        err = np.abs(q - cmd)
        f = WD.slave_fault("PSM1", slave(position=q), cmd, track, NOW, LIM)
        if (err > track).any():
            j = int(np.argmax(err - track))
            assert f.message == f"joint {j + 1} is {err[j]:.4f} from its setpoint (limit {track[j]:.4f})"
        else:
            assert f is None


def test_tracking_error_exactly_at_the_limit_is_no_fault():
    """An error equal to the limit (exact in binary) is within it."""
    q = np.zeros(3)
    snap = slave(position=np.array([0.5, -0.5, 0.0]))
    assert WD.slave_fault("PSM1", snap, q, np.array([0.5, 0.5, 0.05]), NOW, LIM) is None


def test_slave_unusable_reasons_word_for_word():
    """Each reason a slave cannot be held while enabling: a future stamp (in ms), a non-finite
    velocity alone, the others as in test_slave_unusable_names_the_reason."""
    assert WD.slave_unusable(slave(stamp=NOW + 0.2), 3, NOW, SLOW) == "stamp 200.0 ms in the future"
    assert WD.slave_unusable(slave(velocity=np.array([0.0, np.nan, 0.0])), 3, NOW, LIM) == "non-finite joint state"


def test_master_rules_word_for_word():
    """A master with a valid stamp (also one below 1 s) and a NaN pose is a fault; a master that
    reports FAULT quotes its detail; a finite pose with an invalid quaternion is unusable."""
    f = WD.master_fault("MTMR", master(stamp=0.5, position=np.array([np.nan, 0.0, 0.0])))
    assert (f.source, f.code, f.message) == ("MTMR", Code.MASTER_NON_FINITE, "non-finite master pose (or a position beyond 10 m) or invalid quaternion")
    assert WD.master_fault("MTMR", master(state=OperatingState.FAULT)).message == "master reports FAULT ()"
    assert WD.master_fault("MTMR", master(state=OperatingState.FAULT), "MTMR: cable").message == \
        "master reports FAULT (MTMR: cable)"
    assert WD.master_unusable(master(orientation=np.zeros(4)), NOW, LIM) == "non-finite master pose (or a position beyond 10 m) or invalid quaternion"
    assert WD.master_unusable(master(position=np.array([0.0, np.inf, 0.0])), NOW, LIM) == \
        "non-finite master pose (or a position beyond 10 m) or invalid quaternion"


def test_master_jump_is_speed_between_samples():
    """No previous sample: no jump. The speed is |p - p_prev| over the time between the stamps
    (at least one period): 1 m in 200 ms (5 m/s) is a jump, reported in mm, ms and m/s; exactly the
    limit (binary-exact 2 m/s) is not, a hair more is; the same position again is not; 3 cm in
    10 ms (3 m/s) is, 3 cm in 20 ms (1.5 m/s) is not."""
    LJ = WD.Limits(period_s=P2, slave_timeout_s=3 * P2, master_timeout_s=3 * P2, track=LIM.track, master_speed_m_s=2.0)
    p = np.array([0.1, 0.0, 0.0])
    assert WD.master_jump(None, NOW - 0.01, master(position=p + 1.0), LJ) is None
    assert WD.master_jump(p, NOW - 0.2, master(position=p + [1.0, 0.0, 0.0]), LJ) == \
        "master moved 1000.0 mm in 200.0 ms (5.00 m/s, limit 2 m/s)"
    assert WD.master_jump(p, NOW - 2 ** -7, master(position=p + [2 ** -6, 0.0, 0.0]), LJ) is None
    assert WD.master_jump(p, NOW - 2 ** -7, master(position=p + [2 ** -6 + 1e-9, 0.0, 0.0]), LJ) is not None
    assert WD.master_jump(p, NOW - 0.01, master(position=p.copy()), LJ) is None
    assert WD.master_jump(p, NOW - 0.01, master(position=p + [0.03, 0.0, 0.0]), LJ) is not None
    assert WD.master_jump(p, NOW - 0.02, master(position=p + [0.03, 0.0, 0.0]), LJ) is None
    # every axis counts, and the distance is the Euclidean one: 30 mm along y or z in 10 ms is a
    # jump; 18 mm in x and 24 mm in y (30 mm) is too, though each alone is below 2 m/s
    for d in ([0.0, 0.03, 0.0], [0.0, 0.0, -0.03], [0.018, 0.024, 0.0], [0.0, 0.018, -0.024]):
        assert WD.master_jump(p, NOW - 0.01, master(position=p + d), LJ) == \
            "master moved 30.0 mm in 10.0 ms (3.00 m/s, limit 2 m/s)"
    assert WD.master_jump(p.tolist(), NOW - 0.01, master(position=p + [0.009, 0.012, 0.0]), LJ) is None


@pytest.mark.parametrize("x, ok", [(1e300, False), (-1e300, False), (1e20, False), (10.000001, False),
                                   (-10.000001, False), (10.0, True), (-10.0, True), (0.5, True)])
def test_a_master_position_beyond_10_m_on_any_axis_is_no_pose(x, ok):
    """A huge finite master position (1e300 overflowed the mapping: an OverflowError in the cycle)
    is garbage like a NaN: not a usable pose, and a fault with the non-finite master's code."""
    for axis in range(3):
        p = np.zeros(3)
        p[axis] = x
        snap = master(stamp=0.5, position=p)
        assert WD.master_pose_ok(snap) is ok
        f = WD.master_fault("MTMR", snap)
        assert (f is None) is ok
        if not ok:
            assert f.code is Code.MASTER_NON_FINITE and "beyond 10 m" in f.message


def test_quat_ok_weighs_every_component_alike():
    """The norm check adds all four squares: a unit quaternion along any axis is usable (a half
    turn about z included), one of norm 2.1 along any axis is not."""
    for axis in range(4):
        q = np.zeros(4)
        q[axis] = 1.0
        assert WD.quat_ok(q)
        q[axis] = 2.1
        assert not WD.quat_ok(q)
    assert WD.quat_ok(np.array([0.1, 0.1, 0.1, 0.98]))


def test_a_master_position_of_the_wrong_shape_is_named_as_such_while_enabling():
    assert WD.master_unusable(master(position=np.zeros(2)), NOW, LIM) == "master position of shape (2,), expected (3,)"
