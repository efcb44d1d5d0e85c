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
