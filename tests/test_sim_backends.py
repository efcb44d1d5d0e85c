"""Simulated hardware (sim_backends): servo model, scripted operator, spring-held master."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import MasterCommand, OperatingState, SlaveCommand, create
from sim_backends.operator import ScriptedOperator, SimMaster, Waypoint
from sim_backends.servo import SimSlave

DT = 0.001                       # s
W = 2.0 * math.pi * 30.0         # rad/s, 30 Hz servo


def step_response(t):
    t = np.maximum(np.asarray(t, dtype=float), 0.0)
    return 1.0 - (1.0 + W * t) * np.exp(-W * t)


def enabled(dev):
    dev.configure()
    dev.activate()
    dev.request_state("enable")
    return dev


def sim_slave(**kw) -> SimSlave:
    args = dict(name="psm", joint_types="RP", q0=[0.0, 0.0])
    args.update(kw)
    return enabled(SimSlave(**args))


def drive(dev: SimSlave, setpoint, n: int, t0: float = 0.0, dt: float = DT, hb0: int = 0):
    """n cycles of read then write of a constant setpoint; returns snapshots and true positions."""
    snaps, true = [], []
    sp = np.asarray(setpoint, dtype=float)
    for k in range(n):
        t = t0 + k * dt
        snaps.append(dev.read(t))
        true.append(dev.true_position)
        dev.write(t, SlaveCommand(sp, np.zeros_like(sp), hb0 + k + 1))
    return snaps, np.array(true)


# --- servo ------------------------------------------------------------------------------------

def test_registry_builds_sim_devices():
    op = ScriptedOperator([0, 0, 0], [])
    assert isinstance(create("slave", "sim", name="s", joint_types="R", q0=[0.0]), SimSlave)
    assert isinstance(create("master", "sim", name="m", operator=op), SimMaster)


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_step_response_matches_closed_form_with_delay(delay):
    s = sim_slave(delay_cycles=delay)
    _, true = drive(s, [1.0, 0.02], 60)
    t = np.arange(60) * DT
    # written at cycle 0 (t = 0), acting from the read of cycle `delay`
    np.testing.assert_allclose(true[:, 0], step_response(t - delay * DT), atol=1e-9, rtol=0)
    np.testing.assert_allclose(true[:, 1], 0.02 * step_response(t - delay * DT), atol=1e-9, rtol=0)


def test_one_cycle_delay_is_visible():
    s = sim_slave(delay_cycles=1)
    snaps, true = drive(s, [1.0, 0.0], 3)
    assert true[0, 0] == 0.0 and true[1, 0] == 0.0     # the read after the write: not yet acting
    assert true[2, 0] == pytest.approx(step_response(DT), abs=1e-12)


def test_integration_is_exact_for_any_read_spacing():
    fine, coarse = sim_slave(delay_cycles=0), sim_slave(delay_cycles=0)
    for dev in (fine, coarse):
        dev.read(0.0)
        dev.write(0.0, SlaveCommand(np.array([0.5, 0.01]), np.zeros(2), 1))
    for k in range(1, 21):
        fine.read(k * 0.0005)
        fine.write(k * 0.0005, SlaveCommand(np.array([0.5, 0.01]), np.zeros(2), k + 1))
    coarse.read(0.007)
    coarse.write(0.007, SlaveCommand(np.array([0.5, 0.01]), np.zeros(2), 2))
    coarse.read(0.010)
    np.testing.assert_allclose(fine.true_position, coarse.true_position, atol=1e-12, rtol=0)
    np.testing.assert_allclose(fine.true_position, [0.5 * step_response(0.01), 0.01 * step_response(0.01)],
                               atol=1e-12, rtol=0)


def test_reported_position_is_quantized():
    s = sim_slave(delay_cycles=0)
    snaps, true = drive(s, [0.123456789, 0.0123456789], 40)
    for snap, q in zip(snaps[1:], true[1:]):
        np.testing.assert_allclose(snap.position, [np.round(q[0] / 1e-5) * 1e-5, np.round(q[1] / 1e-6) * 1e-6],
                                   atol=1e-15, rtol=0)
        assert np.all(np.abs(snap.position - q) <= [0.5e-5 + 1e-15, 0.5e-6 + 1e-15])
    assert np.any(snaps[-1].position != true[-1])      # quantization is not a no-op


def test_velocity_feedforward_removes_ramp_lag():
    lags = {}
    for ff in (True, False):
        s = sim_slave(delay_cycles=0, velocity_feedforward=ff)
        v = 0.1  # rad/s
        for k in range(300):
            t = k * DT
            s.read(t)
            s.write(t, SlaveCommand(np.array([v * t, 0.0]), np.array([v, 0.0]), k + 1))
        lags[ff] = v * 299 * DT - s.true_position[0]
    assert lags[False] == pytest.approx(2 * 0.1 / W + 0.1 * DT, rel=0.05)   # 2 v / w plus the ZOH
    assert abs(lags[True]) < 0.2 * lags[False]


def test_hard_stops_clip_and_zero_velocity():
    s = sim_slave(delay_cycles=0, q_min=[-0.5, 0.0], q_max=[0.3, 0.24])
    snaps, true = drive(s, [2.0, -1.0], 100)
    assert np.all(true[:, 0] <= 0.3) and np.all(true[:, 1] >= 0.0)
    assert true[-1, 0] == 0.3 and true[-1, 1] == 0.0
    np.testing.assert_array_equal(s.true_velocity, [0.0, 0.0])


def test_servo_is_deterministic():
    def scenario():
        s = sim_slave(q0=[0.1, 0.05], delay_cycles=2)
        s.inject("freeze", at=0.02, duration=0.005)
        out = []
        for k in range(80):
            t = k * DT
            snap = s.read(t)
            out.append(np.concatenate([[snap.stamp, snap.seq], snap.position, snap.velocity]))
            q = np.array([0.1 + 0.2 * math.sin(20 * t), 0.05 + 0.01 * k * DT])
            s.write(t, SlaveCommand(q, np.zeros(2), k + 1))
        return np.array(out)

    np.testing.assert_array_equal(scenario(), scenario())


def test_sim_slave_watchdog_holds_and_faults():
    s = sim_slave(delay_cycles=0)
    drive(s, [0.5, 0.0], 20)
    k = 20
    while k < 100 and s.read(k * DT).state is OperatingState.ENABLED:
        s.write(k * DT, SlaveCommand(np.array([0.5, 0.0]), np.zeros(2), 20))   # heartbeat frozen
        k += 1
    assert s.read(k * DT).state is OperatingState.FAULT and 0.045 <= k * DT <= 0.051
    held = s.setpoint
    s.write(k * DT, SlaveCommand(np.array([1.0, 0.1]), np.zeros(2), 999))  # ignored in FAULT
    np.testing.assert_array_equal(s.setpoint, held)
    s.read(k * DT + 0.2)
    np.testing.assert_allclose(s.true_position, held, atol=1e-6)                 # came to rest where it was


def test_sim_slave_rejects_non_finite_and_keeps_faults():
    s = sim_slave(delay_cycles=0)
    drive(s, [0.2, 0.0], 5)
    sp = s.setpoint
    s.write(0.005, SlaveCommand(np.array([np.nan, 0.0]), np.zeros(2), 100))
    np.testing.assert_array_equal(s.setpoint, sp)
    assert s.n_rejected == 1
    s.inject("stop", at=0.006, duration=0.002)
    s.inject("nan", at=0.010, duration=0.001)
    a, b, c = s.read(0.006), s.read(0.007), s.read(0.010)
    assert a.stamp == b.stamp == 0.004 and a.seq == b.seq
    assert np.all(np.isnan(c.position)) and c.stamp == 0.010


def test_enable_holds_current_position():
    s = enabled(SimSlave("psm", "RRP", [0.1, -0.2, 0.05]))
    snaps, true = drive(s, [0.1, -0.2, 0.05], 10)
    np.testing.assert_allclose(true[-1], [0.1, -0.2, 0.05], atol=1e-15)


# --- scripted operator ------------------------------------------------------------------------

WAYPOINTS = [Waypoint([0.05, 0.02, 0.0], hold_s=0.3),
             Waypoint([0.05, -0.03, 0.04], hold_s=0.2, quaternion=[math.cos(0.3), 0.0, 0.0, math.sin(0.3)]),
             Waypoint([0.0, 0.0, 0.0], hold_s=0.1)]


def operator(**kw) -> ScriptedOperator:
    return ScriptedOperator([0.0, 0.0, 0.0], WAYPOINTS, start_delay_s=0.2, **kw)


def test_operator_passes_through_waypoints_with_holds():
    op = operator()
    times = op.waypoint_times
    assert times[0][0] > 0.2 and op.duration == pytest.approx(times[-1][1])
    for (arrive, leave), wp in zip(times, WAYPOINTS):
        assert leave - arrive == pytest.approx(wp.hold_s)
        for t in np.linspace(arrive, leave, 7):
            np.testing.assert_allclose(op.hand(t)[0], wp.position, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(op.hand(0.1)[0], np.zeros(3))        # start delay
    np.testing.assert_array_equal(op.hand(op.duration + 5.0)[0], WAYPOINTS[-1].position)


def test_operator_reaches_waypoint_orientation():
    op = operator()
    q = op.hand(op.waypoint_times[1][0] + 0.05)[1]
    target = WAYPOINTS[1].quaternion
    assert abs(abs(float(np.dot(q, target))) - 1.0) < 1e-12
    qs = np.array([op.hand(t)[1] for t in np.arange(0.0, op.duration, 0.01)])
    assert np.all(np.einsum("ij,ij->i", qs[1:], qs[:-1]) > 0.99)       # smooth and sign-continuous


def _max_derivatives(op: ScriptedOperator, dt: float) -> tuple[float, float]:
    t = np.arange(0.0, op.duration + 0.1, dt)
    p = np.array([op.hand(x)[0] for x in t])
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
    a = np.linalg.norm(np.diff(p, 2, axis=0), axis=1) / dt ** 2
    return float(v.max()), float(a.max())


def test_operator_respects_velocity_and_acceleration_limits():
    op = operator(max_velocity=0.05, max_acceleration=0.5, max_jerk=5.0)
    vmax, amax = _max_derivatives(op, 0.001)
    assert vmax <= 0.05 * (1 + 1e-6) and vmax > 0.049                  # limit reached, never exceeded
    assert amax <= 0.5 * (1 + 1e-6) and amax > 0.45


@settings(max_examples=10, deadline=None)
@given(points=st.lists(st.tuples(*[st.floats(-0.05, 0.05)] * 3), min_size=1, max_size=3),
       vmax=st.floats(0.01, 0.2), amax=st.floats(0.1, 2.0))
def test_property_limits_hold_for_any_waypoints(points, vmax, amax):
    op = ScriptedOperator([0.0, 0.0, 0.0], [Waypoint(p, 0.05) for p in points],
                          max_velocity=vmax, max_acceleration=amax, max_jerk=10 * amax)
    v, a = _max_derivatives(op, 0.002)
    assert v <= vmax * (1 + 1e-6) and a <= amax * (1 + 1e-6)
    for (arrive, _), p in zip(op.waypoint_times, points):
        np.testing.assert_allclose(op.hand(arrive)[0], p, atol=1e-6, rtol=0)


def test_tremor_rms_band_and_determinism():
    op = ScriptedOperator([0.0, 0.0, 0.0], [], tremor_rms_m=1e-4, tremor_hz=(8.0, 12.0), seed=3)
    t = np.arange(0.0, 10.0, 0.001)
    d = np.array([op.hand(x)[0] for x in t])
    rms = math.sqrt(float(np.mean(np.sum(d ** 2, axis=1))))
    assert rms == pytest.approx(1e-4, rel=0.05)
    spectrum = np.abs(np.fft.rfft(d, axis=0)).sum(axis=1)
    freqs = np.fft.rfftfreq(len(t), 0.001)
    in_band = spectrum[(freqs >= 8.0) & (freqs <= 12.0)] ** 2
    assert in_band.sum() > 0.95 * (spectrum ** 2).sum()
    again = ScriptedOperator([0.0, 0.0, 0.0], [], tremor_rms_m=1e-4, seed=3)
    other = ScriptedOperator([0.0, 0.0, 0.0], [], tremor_rms_m=1e-4, seed=4)
    np.testing.assert_array_equal(again.hand(1.234)[0], op.hand(1.234)[0])
    assert not np.array_equal(other.hand(1.234)[0], op.hand(1.234)[0])


def test_operator_events_script_buttons():
    op = operator(events=[(0.0, "operator_present", True), (0.5, "clutch", True), (0.7, "clutch", False)])
    assert op.buttons(0.0).operator_present and not op.buttons(0.4).clutch
    assert op.buttons(0.6).clutch and not op.buttons(0.7).clutch


# --- simulated master -------------------------------------------------------------------------

def test_sim_master_spring_gives_way_to_commanded_force():
    op = operator(events=[(0.0, "operator_present", True)])
    m = enabled(SimMaster("mtm", op, hand_stiffness=300.0))
    force = np.array([3.0, -1.5, 0.6])                                   # N, master base frame
    m.read(0.0)
    for k in range(1, 500):
        t = k * DT
        m.write(t - DT, MasterCommand(force, np.zeros(3), k))
        snap = m.read(t)
        np.testing.assert_allclose(snap.position, op.hand(t)[0] + force / 300.0, atol=1e-15, rtol=0)
        np.testing.assert_array_equal(snap.orientation, op.hand(t)[1])
    assert snap.operator_present


def test_sim_master_without_force_follows_hand_and_rejects_nan():
    op = operator()
    m = enabled(SimMaster("mtm", op))
    m.read(0.0)
    m.write(0.0, MasterCommand(np.array([1.0, 0.0, 0.0])))
    m.write(0.001, MasterCommand(np.array([np.inf, 0.0, 0.0])))
    np.testing.assert_array_equal(m.read(0.5).position, op.hand(0.5)[0])
    m.write(0.5, MasterCommand(np.array([1.0, 0.0, 0.0])))
    m.request_state("disable")
    np.testing.assert_array_equal(m.read(0.6).position, op.hand(0.6)[0])   # unpowered: no force


def test_sim_master_fault_injection():
    m = enabled(SimMaster("mtm", operator()))
    m.inject("nan", at=0.3, duration=0.01)
    m.inject("stop", at=0.5)
    a, b = m.read(0.3), m.read(0.4)
    assert np.all(np.isnan(a.position)) and np.all(np.isfinite(b.position))
    c, d = m.read(0.5), m.read(0.9)
    assert c.stamp == d.stamp == 0.4 and c.seq == d.seq == b.seq
