"""Mock devices (drivers/mock.py): lifecycle, states, fault injection, watchdog, command checks."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import MasterCommand, OperatingState, SlaveCommand, create
from drivers.mock import ButtonScript, MockSlave, ScriptedMaster

DT = 0.001  # s, one bridge cycle


class StubClock:
    """Stand-in for bridge.clock: consume() advances time and is recorded."""

    def __init__(self) -> None:
        self.t = 0.0
        self.consumed: list[float] = []

    def now(self) -> float:
        return self.t

    def consume(self, dt: float) -> None:
        self.consumed.append(dt)
        self.t += dt


def active(device, enable: bool = True):
    device.configure()
    device.activate()
    if enable:
        device.request_state("enable")
    return device


def slave(n: int = 3, **kw) -> MockSlave:
    return active(MockSlave("psm", n, **kw))


def cmd(q, hb: int, v=None) -> SlaveCommand:
    q = np.asarray(q, dtype=float)
    return SlaveCommand(q, np.zeros_like(q) if v is None else np.asarray(v, dtype=float), hb)


def run(dev: MockSlave, t0: float, t1: float, q, hb0: int = 0):
    """Read/write cycles on [t0, t1) with a live heartbeat; returns the snapshots."""
    snaps = []
    for k in range(round((t1 - t0) / DT)):
        t = t0 + k * DT
        snaps.append(dev.read(t))
        dev.write(t, cmd(q, hb0 + k + 1))
    return snaps


# --- lifecycle, states ------------------------------------------------------------------------

def test_registry_builds_mock_devices():
    assert isinstance(create("slave", "mock", name="s", n_joints=2), MockSlave)
    assert isinstance(create("master", "mock", name="m"), ScriptedMaster)


def test_read_before_configure_is_invalid_and_writes_need_active():
    s = MockSlave("psm", 2)
    assert s.read(1.0).stamp == 0.0
    s.configure()
    s.request_state("enable")
    assert s.read(1.0).stamp == 1.0                     # INACTIVE: readable
    s.write(1.0, cmd([1.0, 2.0], 1))                    # INACTIVE: writes ignored
    assert s.last_command is None
    s.activate()
    s.write(1.001, cmd([1.0, 2.0], 2))
    np.testing.assert_array_equal(s.read(1.002).position, [1.0, 2.0])


def test_enable_home_pause_resume_disable():
    s = active(MockSlave("psm", 2, q0=[0.1, 0.2]), enable=False)
    snap = s.read(0.0)
    assert snap.state is OperatingState.DISABLED and not snap.is_homed
    s.write(0.0, cmd([1.0, 1.0], 1))                   # ignored while DISABLED
    np.testing.assert_array_equal(s.read(0.001).position, [0.1, 0.2])
    s.request_state("home")
    snap = s.read(0.002)
    assert snap.state is OperatingState.ENABLED and snap.is_homed
    s.request_state("pause")
    assert s.read(0.003).state is OperatingState.PAUSED
    s.write(0.003, cmd([1.0, 1.0], 2))                 # ignored while PAUSED
    s.request_state("resume")
    assert s.read(0.004).state is OperatingState.ENABLED
    np.testing.assert_array_equal(s.read(0.004).position, [0.1, 0.2])
    s.request_state("disable")
    assert s.read(0.005).state is OperatingState.DISABLED


def test_ideal_slave_applies_setpoint_and_feedforward_at_once():
    s = slave(2)
    s.read(0.0)
    s.write(0.0, cmd([0.5, -0.01], 1, v=[0.1, 0.2]))
    snap = s.read(0.001)
    np.testing.assert_array_equal(snap.position, [0.5, -0.01])
    np.testing.assert_array_equal(snap.velocity, [0.1, 0.2])
    assert snap.stamp == 0.001 and snap.seq == 2
    assert s.last_command.heartbeat == 1 and len(s.commands) == 1


def test_command_history_is_bounded():
    s = slave(1, history_len=5)
    run(s, 0.0, 0.02, [0.0])
    assert len(s.commands) == 5
    assert s.commands[-1][1].heartbeat == 20


# --- fault injection --------------------------------------------------------------------------

def test_stop_repeats_last_snapshot():
    s = slave()
    s.inject("stop", at=0.010, duration=0.005)
    snaps = run(s, 0.0, 0.020, [0.3, 0.2, 0.1])
    before = snaps[9]
    for snap in snaps[10:15]:
        assert snap.stamp == before.stamp and snap.seq == before.seq
        np.testing.assert_array_equal(snap.position, before.position)
    assert snaps[15].stamp == 0.015 and snaps[15].seq == before.seq + 1


def test_stop_before_any_sample_gives_invalid_snapshot():
    s = slave()
    s.inject("stop", at=0.0)
    assert s.read(0.0).stamp == 0.0 and s.read(1.0).stamp == 0.0


def test_freeze_keeps_stamp_and_data_but_seq_increments():
    s = slave(1)
    s.inject("freeze", at=0.005, duration=0.005)
    snaps = []
    for k in range(15):
        t = k * DT
        snaps.append(s.read(t))
        s.write(t, cmd([0.01 * k], k + 1))             # the arm keeps moving underneath
    frozen = snaps[5:10]
    assert {f.stamp for f in frozen} == {0.005}
    assert [f.seq for f in frozen] == [snaps[4].seq + i for i in range(1, 6)]
    assert {float(f.position[0]) for f in frozen} == {float(snaps[5].position[0])}
    assert snaps[10].stamp == 0.010 and snaps[10].position[0] == pytest.approx(0.09)


def test_nan_fault_poisons_values_with_fresh_stamps():
    s = slave()
    s.inject("nan", at=0.002, duration=0.002)
    snaps = run(s, 0.0, 0.006, [0.1, 0.2, 0.3])
    for k in (2, 3):
        assert np.all(np.isnan(snaps[k].position)) and snaps[k].stamp == k * DT
    assert [x.seq for x in snaps] == [1, 2, 3, 4, 5, 6]
    assert np.all(np.isfinite(snaps[4].position))


def test_fault_latches_until_enable_after_the_window():
    s = slave(1)
    s.inject("fault", at=0.010, duration=0.010)
    snaps = run(s, 0.0, 0.015, [0.0])
    assert snaps[9].state is OperatingState.ENABLED
    assert snaps[10].state is OperatingState.FAULT and not s.status.ok
    s.request_state("enable")                          # refused: fault still active
    assert s.read(0.015).state is OperatingState.FAULT
    assert s.read(0.025).state is OperatingState.FAULT  # window over: still latched
    s.request_state("enable")
    snap = s.read(0.026)
    assert snap.state is OperatingState.ENABLED and s.status.ok


def test_fault_window_between_reads_still_latches():
    s = slave(1)
    s.read(0.0)
    s.inject("fault", at=0.0101, duration=0.0002)
    assert s.read(0.011).state is OperatingState.FAULT


def test_slow_read_consumes_clock_time():
    clock = StubClock()
    s = slave(clock=clock)
    s.inject("slow", at=0.002, duration=0.002)
    s.inject("slow", at=0.010, delay_s=0.0005)
    for k in range(12):
        s.read(k * DT)
    assert clock.consumed == [0.005, 0.005, 0.0005, 0.0005]
    assert clock.t == pytest.approx(0.011)


def test_slow_without_clock_and_unknown_fault_are_refused():
    s = slave()
    with pytest.raises(ValueError, match="clock"):
        s.inject("slow", at=0.0)
    with pytest.raises(ValueError, match="unknown fault"):
        s.inject("explode", at=0.0)


def test_clear_removes_scheduled_faults():
    s = slave()
    s.inject("nan", at=0.0)
    s.clear()
    assert np.all(np.isfinite(s.read(0.0).position))


# --- watchdog and command checks --------------------------------------------------------------

def test_watchdog_trips_when_heartbeat_stops_changing_and_holds():
    s = slave(1, watchdog_s=0.03)
    run(s, 0.0, 0.050, [0.2])                          # live heartbeat: no trip
    assert s.read(0.050).state is OperatingState.ENABLED
    k = 50                                             # heartbeat changes a last time at t = 0.050
    while k < 200 and s.read(k * DT).state is OperatingState.ENABLED:
        s.write(k * DT, cmd([0.2 + k * DT], 999))      # then stays frozen at 999
        k += 1
    t = k * DT
    assert s.read(t).state is OperatingState.FAULT
    assert 0.080 <= t <= 0.081                         # tripped once more than 30 ms passed without a change
    assert "watchdog" in s.status.message and not s.status.ok
    held = s.read(t).position.copy()
    s.write(t, cmd([5.0], 1000))
    np.testing.assert_array_equal(s.read(t + DT).position, held)
    s.request_state("enable")
    assert s.read(t + 2 * DT).state is OperatingState.ENABLED


def test_watchdog_counts_from_enable():
    s = slave(1)
    assert s.read(0.0).state is OperatingState.ENABLED
    assert s.read(0.030).state is OperatingState.ENABLED
    assert s.read(0.031).state is OperatingState.FAULT   # never commanded


def test_non_finite_command_is_rejected_and_never_applied():
    s = slave(2)
    s.read(0.0)
    s.write(0.0, cmd([0.1, 0.2], 1))
    s.write(0.001, cmd([np.nan, 0.5], 2))
    s.write(0.002, cmd([0.3, 0.4], 3, v=[np.inf, 0.0]))
    s.write(0.003, cmd([1.0, 2.0, 3.0], 4))            # wrong shape
    snap = s.read(0.004)
    np.testing.assert_array_equal(snap.position, [0.1, 0.2])
    assert s.n_rejected == 3 and "rejected" in s.status.message
    assert s.status.ok and snap.state is OperatingState.ENABLED


def test_only_garbage_commands_end_in_watchdog_fault():
    s = slave(1)
    s.read(0.0)
    for k in range(40):
        s.write(k * DT, cmd([np.nan], k + 1))
    assert s.read(0.040).state is OperatingState.FAULT


finite = st.floats(-10, 10, allow_nan=False)
poison = st.sampled_from([math.nan, math.inf, -math.inf])


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.one_of(finite, poison), min_size=3, max_size=3), bad_velocity=st.booleans())
def test_property_non_finite_never_applied(values, bad_velocity):
    s = slave(3, q0=[0.1, 0.2, 0.3])
    s.read(0.0)
    q = np.array(values)
    v = np.zeros(3)
    if bad_velocity:
        v[1] = math.nan
    s.write(0.0, SlaveCommand(q, v, 1))
    snap = s.read(0.001)
    assert np.all(np.isfinite(snap.position)) and np.all(np.isfinite(snap.velocity))
    if bad_velocity or not np.all(np.isfinite(q)):
        np.testing.assert_array_equal(snap.position, [0.1, 0.2, 0.3])
    else:
        np.testing.assert_array_equal(snap.position, q)


# --- scripted master --------------------------------------------------------------------------

def circle(t: float):
    return np.array([0.01 * math.cos(t), 0.01 * math.sin(t), 0.0]), np.array([1.0, 0.0, 0.0, 0.0])


def test_scripted_master_pose_and_events():
    m = active(ScriptedMaster("mtm", trajectory=circle,
                              events=[(0.5, "operator_present", True), (1.0, "clutch", True),
                                      (1.5, "clutch", False), (0.2, "gripper", 0.3)]))
    snap = m.read(0.0)
    assert snap.stamp == 0.0 and not snap.operator_present and snap.gripper == 0.0
    snap = m.read(1.0)
    np.testing.assert_allclose(snap.position, circle(1.0)[0])
    assert snap.operator_present and snap.clutch and snap.gripper == 0.3
    assert snap.state is OperatingState.ENABLED and snap.seq == 2
    assert not m.read(1.5).clutch


def test_scripted_master_default_pose_and_records_commands():
    m = active(ScriptedMaster("mtm"))
    snap = m.read(0.1)
    np.testing.assert_array_equal(snap.position, np.zeros(3))
    np.testing.assert_array_equal(snap.orientation, [1.0, 0.0, 0.0, 0.0])
    m.write(0.1, MasterCommand(np.array([1.0, 2.0, 3.0]), np.zeros(3), 7))
    np.testing.assert_array_equal(m.applied_force, [1.0, 2.0, 3.0])
    assert m.last_command.heartbeat == 7 and len(m.commands) == 1


def test_master_non_finite_command_is_zero_force():
    m = active(ScriptedMaster("mtm"))
    m.read(0.0)
    m.write(0.0, MasterCommand(np.array([1.0, 0.0, 0.0])))
    m.write(0.001, MasterCommand(np.array([np.nan, 0.0, 0.0])))
    np.testing.assert_array_equal(m.applied_force, np.zeros(3))
    assert m.n_rejected == 1 and "rejected" in m.status.message
    assert len(m.commands) == 2


def test_master_force_only_while_enabled():
    m = active(ScriptedMaster("mtm"), enable=False)
    m.read(0.0)
    m.write(0.0, MasterCommand(np.array([1.0, 0.0, 0.0])))
    np.testing.assert_array_equal(m.applied_force, np.zeros(3))


def test_master_faults():
    m = active(ScriptedMaster("mtm", trajectory=circle))
    m.inject("nan", at=0.001, duration=0.001)
    m.inject("freeze", at=0.003, duration=0.002)
    m.inject("fault", at=0.006, duration=0.001)
    snaps = [m.read(k * DT) for k in range(8)]
    assert np.all(np.isnan(snaps[1].position)) and np.all(np.isnan(snaps[1].orientation))
    assert snaps[3].stamp == snaps[4].stamp == 0.003 and snaps[4].seq == snaps[3].seq + 1
    assert snaps[6].state is OperatingState.FAULT and snaps[7].state is OperatingState.FAULT


def test_button_script_rejects_unknown_field():
    with pytest.raises(ValueError, match="unknown button field"):
        ButtonScript([(0.0, "pedal", True)])


def test_drivers_are_found_by_name_after_importing_the_packages():
    import numpy as np

    import drivers
    import sim_backends  # noqa: F401
    from sim_backends.operator import ScriptedOperator

    s = drivers.create("slave", "mock", name="a", n_joints=3)
    assert type(s).__name__ == "MockSlave" and s.n_joints == 3
    sim = drivers.create("slave", "sim", name="b", joint_types="RRP", q0=np.zeros(3))
    assert type(sim).__name__ == "SimSlave"
    op = ScriptedOperator(np.zeros(3), [])
    assert type(drivers.create("master", "sim", name="m", operator=op)).__name__ == "SimMaster"
    try:
        drivers.create("slave", "ethercat", name="x")
    except ValueError as exc:
        assert "unknown slave driver 'ethercat'" in str(exc) and "mock" in str(exc) and "sim" in str(exc)
    else:
        raise AssertionError("an unknown driver must be a clear error")


def test_button_state_is_the_same_from_the_cache_in_any_order():
    """The buttons at a time are a pure function of it: queried forwards, backwards, at and
    around every event time, the cached answer equals the one computed from the events."""
    events = [(0.5, "operator_present", True), (1.0, "clutch", True), (1.5, "clutch", False),
              (0.2, "gripper", 0.3), (1.0, "gripper", 0.1), (2.0, "operator_present", False)]
    bs, fresh = ButtonScript(events), ButtonScript(events)
    times = [t + d for t, *_ in events for d in (-1e-9, 0.0, 1e-9)] + [-1.0, 0.0, 0.7, 1.2, 3.0, math.inf]
    rng = np.random.default_rng(0)
    for t in times + times[::-1] + list(rng.permutation(times)) + list(rng.uniform(-0.5, 2.5, 300)):
        assert bs.state(t) == fresh._state(t), t
    assert bs.state(1.0) == (True, True, 0.1) and bs.state(1.0 - 1e-9) == (False, True, 0.3)
    assert ButtonScript().state(5.0) == (False, False, 0.0)


def test_devices_own_their_copies_of_commands_and_snapshots():
    """One copy on each side of the device boundary: a caller that writes into the arrays of a
    command after handing it over, or into a snapshot it was given, changes nothing in the device
    (its history, its applied setpoint or force, its next sample)."""
    s = slave()
    q, v = np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])
    s.read(0.0)
    s.write(0.0, SlaveCommand(q, v, 1))
    q[:] = 9.0
    v[:] = 9.0
    snap = s.read(DT)
    np.testing.assert_array_equal(snap.position, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(snap.velocity, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(s.last_command.position, [0.1, 0.2, 0.3])
    snap.position[:] = -1.0
    snap.velocity[:] = -1.0
    np.testing.assert_array_equal(s.position, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(s.read(2 * DT).position, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(s.commands[-1][1].velocity, [1.0, 2.0, 3.0])

    m = active(ScriptedMaster("mtm"))
    m.read(0.0)
    f, t = np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.0, 0.0])
    m.write(0.0, MasterCommand(f, t, 1))
    f[:] = 9.0
    t[:] = 9.0
    np.testing.assert_array_equal(m.applied_force, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(m.applied_torque, [0.1, 0.0, 0.0])
    m.applied_force[:] = 5.0                      # a copy: the device's force stays
    np.testing.assert_array_equal(m.last_command.force, [1.0, 2.0, 3.0])
    ms = m.read(DT)
    ms.position[:] = 7.0
    np.testing.assert_array_equal(m.read(2 * DT).position, np.zeros(3))
