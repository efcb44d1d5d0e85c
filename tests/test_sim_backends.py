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
from controllers.quaternion import to_matrix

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
# The handle: m x'' = k (h - x) + c (h' - x') + R F (sim_backends.operator.SimMaster). The numbers
# below are the closed-form responses of a mass-spring-damper, written out here independently of
# the model's state-transition form.

K, M, C = 300.0, 0.3, 13.0                      # N/m, kg, N s/m: the [sim] defaults


def test_sim_master_defaults_are_the_workcell_defaults():
    from bridge.workcell import SimSection
    m = SimMaster("mtm", operator())
    sim = SimSection()
    assert (m.hand_stiffness, m.handle_mass, m.hand_damping) == (K, M, C)
    assert (sim.hand_stiffness, sim.handle_mass, sim.hand_damping) == (K, M, C)
    assert m.omega == pytest.approx(31.6228, abs=1e-4) and m.damping_ratio == pytest.approx(0.6852, abs=1e-4)


def _step_offset(t, c: float, a: float):
    """Offset x - h (m) of a handle of the module's K and M and damper ``c``, at rest at the hand at
    t = 0 when a constant force gives it the static deflection ``a`` (m), the hand still."""
    t = np.asarray(t, dtype=float)
    wn, zeta = math.sqrt(K / M), c / (2.0 * math.sqrt(K * M))
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta ** 2)
        return a * (1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t)))
    if zeta == 1.0:
        return a * (1.0 - (1.0 + wn * t) * np.exp(-wn * t))
    r1, r2 = -wn * (zeta - math.sqrt(zeta ** 2 - 1.0)), -wn * (zeta + math.sqrt(zeta ** 2 - 1.0))
    return a * (1.0 + (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r1 - r2))


@pytest.mark.parametrize("c", [C, 2.0 * math.sqrt(K * M), 40.0, 0.0])     # under-, critically, over-, undamped
def test_sim_master_handle_step_response_matches_the_closed_form(c):
    turn = [math.cos(0.4), 0.0, 0.0, math.sin(0.4)]                      # the handle turned 46 deg about z
    op = ScriptedOperator([0.01, -0.02, 0.03], [], orientation=turn)
    m = enabled(SimMaster("mtm", op, handle_mass=M, hand_damping=c))
    body = np.array([3.0, -1.5, 0.6])                                    # N, body frame
    base = np.array([3.0 * math.cos(0.8) + 1.5 * math.sin(0.8), 3.0 * math.sin(0.8) - 1.5 * math.cos(0.8), 0.6])
    a = base / K                                                         # static deflection, m
    t0 = 0.25
    m.read(t0)
    m.write(t0, MasterCommand(body, np.zeros(3), 1))
    times = t0 + np.arange(1, 600) * DT
    got = np.array([m.read(t).position for t in times]) - op.hand(0.0)[0]
    want = np.outer(_step_offset(times - t0, c, 1.0), a)
    np.testing.assert_allclose(got, want, atol=1e-12, rtol=0)
    if c == C:   # independent numbers: peak overshoot 5.21 % at pi / w_d = 0.1366 s, 99 % by 0.25 s
        x = got @ a / (a @ a)
        assert x[0] == pytest.approx(0.5 * K / M * DT ** 2, rel=0.02)   # F / m: accelerated, not displaced
        assert x.max() == pytest.approx(1.0521, abs=2e-4) and (times[x.argmax()] - t0) == pytest.approx(0.1364, abs=1e-3)
        assert abs(x[(times - t0) >= 0.25] - 1.0).max() < 0.01


def test_sim_master_handle_is_accelerated_not_displaced_by_a_force():
    """The defect a massless handle had: the force moved the reported position within the cycle."""
    op = ScriptedOperator([0.0, 0.0, 0.0], [])
    heavy, massless = (enabled(SimMaster("mtm", op, handle_mass=mass)) for mass in (M, 0.0))
    for m in (heavy, massless):
        m.read(0.0)
        m.write(0.0, MasterCommand(np.array([3.0, 0.0, 0.0]), np.zeros(3), 1))
    assert massless.read(DT).position[0] == pytest.approx(0.01, abs=1e-15)          # F / k at once
    assert heavy.read(DT).position[0] == pytest.approx(3.0 / M * DT ** 2 / 2, rel=0.02)   # 5 um
    np.testing.assert_allclose(heavy.handle_velocity, [3.0 / M * DT, 0.0, 0.0], rtol=0.03)


def _handle_track(reads, writes, op, **kw):
    """Positions at ``reads`` (s) of a handle commanded ``writes`` ((t, body force)) in time order."""
    m = enabled(SimMaster("mtm", op, **kw))
    events = sorted([(t, 1, None) for t in reads] + [(t, 0, f) for t, f in writes], key=lambda e: (e[0], e[1]))
    out, hb = {}, 0
    for t, kind, f in events:
        if kind:
            out[t] = m.read(t).position
        else:
            hb += 1
            m.write(t, MasterCommand(np.asarray(f, dtype=float), np.zeros(3), hb))
    return m, np.array([out[t] for t in reads])


def test_sim_master_handle_does_not_depend_on_the_read_spacing():
    rng = np.random.default_rng(7)
    writes = [(0.3, [2.0, 0.0, -1.0]), (0.45, [0.0, 1.5, 0.0]), (0.9, [-1.0, -1.0, 2.0]), (1.2, [0.0, 0.0, 0.0])]
    check = [0.0, 0.3, 0.45, 0.6, 0.9, 1.2, 1.5]                         # read by every schedule
    still = ScriptedOperator([0.0, 0.0, 0.0], [], orientation=[math.cos(0.3), math.sin(0.3), 0.0, 0.0])
    moving = operator(tremor_rms_m=3e-4, seed=2)                          # waypoints and 8-12 Hz tremor
    # moving: the hand's acceleration is taken constant over steps of at most 2 ms (0.3 um apart
    # from 0.1 ms reads with this tremor, measured); still: exact
    for op, tol in ((still, 1e-13), (moving, 1e-6)):
        tracks = []
        for spacing in (0.0005, 0.001, 0.002, 0.005, 0.05, "random"):
            if spacing == "random":
                reads = np.cumsum(rng.uniform(1e-4, 0.01, 400))
                reads = reads[reads < 1.5]
            else:
                reads = np.arange(1, int(round(1.5 / spacing)) + 1) * spacing
            reads = sorted(set(np.round(reads, 9)) | set(check))
            _, pos = _handle_track(reads, writes, op)
            tracks.append(pos[[reads.index(t) for t in check]])
        for other in tracks[1:]:
            np.testing.assert_allclose(other, tracks[0], atol=tol, rtol=0)
    # with the hand still the force steps are superposed step responses, exactly
    _, pos = _handle_track(check, writes, still)
    R = to_matrix(still.orientation)
    want = sum(np.outer(_step_offset(np.maximum(np.array(check) - t, 0.0), C, 1.0), R @ (np.asarray(f) - np.asarray(prev)) / K)
               for (t, f), prev in zip(writes, [[0.0, 0.0, 0.0]] + [f for _, f in writes[:-1]]))
    np.testing.assert_allclose(pos, want, atol=1e-13, rtol=0)


def test_sim_master_handle_follows_the_hand_without_force():
    """At rest at the hand at the first read (even mid-motion); without force it follows the hand,
    lagging by m a / k while the hand accelerates, nothing at constant speed or at rest."""
    op = operator(tremor_rms_m=0.0)
    m = enabled(SimMaster("mtm", op))
    t_first = 0.31                                                        # moving
    p, v, q = op.hand_state(t_first)
    assert np.linalg.norm(v) > 0.01
    snap = m.read(t_first)
    np.testing.assert_array_equal(snap.position, op.hand(t_first)[0])
    np.testing.assert_array_equal(snap.orientation, op.hand(t_first)[1])
    np.testing.assert_array_equal(m.handle_velocity, v)
    lag = []
    for k in range(1, int((op.duration + 1.0 - t_first) / DT)):
        t = t_first + k * DT
        lag.append(np.linalg.norm(m.read(t).position - op.hand(t)[0]))
    assert max(lag) < 1.2 * M * op.max_acceleration / K                 # 0.5 mm at the 0.5 m/s^2 limit
    assert max(lag) > 0.5 * M * op.max_acceleration / K
    assert lag[-1] < 1e-9                                                 # at rest at the hand again
    np.testing.assert_array_equal(m.read(op.duration + 2.0).orientation, op.hand(op.duration + 2.0)[1])


def test_sim_master_hand_state_is_hand_and_its_derivative():
    op = operator(tremor_rms_m=3e-4, seed=5)
    h = 1e-6
    for t in np.linspace(0.0, op.duration + 0.5, 97):
        p, v, q = op.hand_state(t)
        np.testing.assert_array_equal(p, op.hand(t)[0])
        np.testing.assert_array_equal(q, op.hand(t)[1])
        np.testing.assert_allclose(v, (op.hand(t + h)[0] - op.hand(t - h)[0]) / (2 * h), atol=1e-7, rtol=0)


def test_sim_master_without_hand_state_takes_the_velocity_by_difference():
    op = operator(tremor_rms_m=3e-4, seed=5)

    class HandOnly:
        hand, buttons = op.hand, op.buttons

    times = np.arange(1, 1500) * DT
    writes = [(0.4, [1.0, 2.0, 0.0]), (0.8, [0.0, 0.0, 0.0])]
    _, a = _handle_track(times, writes, op)
    _, b = _handle_track(times, writes, HandOnly())
    np.testing.assert_allclose(a, b, atol=1e-10, rtol=0)


def test_sim_master_force_stops_when_disabled_and_the_handle_comes_back():
    op = ScriptedOperator([0.0, 0.01, 0.0], [], events=[(0.0, "operator_present", True)])
    m = enabled(SimMaster("mtm", op))
    m.read(0.0)
    m.write(0.0, MasterCommand(np.array([3.0, 0.0, 0.0]), np.zeros(3), 1))
    pushed = m.read(0.5).position - op.hand(0.5)[0]
    np.testing.assert_allclose(pushed, [0.01, 0.0, 0.0], atol=1e-6)      # settled at F / k
    m.request_state("disable")                                           # acts at the next read
    first = m.read(0.5 + DT).position - op.hand(0.0)[0]
    assert first[0] == pytest.approx(0.01, abs=1e-6)                     # no jump: the force is gone, the
    np.testing.assert_array_equal(m.applied_force, np.zeros(3))          # handle is where it was
    m.write(0.6, MasterCommand(np.array([3.0, 0.0, 0.0]), np.zeros(3), 2))   # ignored: DISABLED
    np.testing.assert_allclose(m.read(1.5).position, op.hand(1.5)[0], atol=1e-9, rtol=0)
    m.request_state("enable")
    m.read(1.6)
    m.write(1.6, MasterCommand(np.array([np.inf, 0.0, 0.0]), np.zeros(3), 3))   # rejected: zero wrench
    np.testing.assert_allclose(m.read(2.0).position, op.hand(2.0)[0], atol=1e-12, rtol=0)
    assert m.read(2.0).operator_present


def test_sim_master_handle_moves_on_under_faults_and_pause():
    """An injected "stop" or "freeze" hides the handle, a "nan" poisons the reading; the handle
    moves on under all of them and under pause/resume, as an untouched twin does."""
    op = operator(tremor_rms_m=3e-4)
    twin, m = (enabled(SimMaster("mtm", op)) for _ in range(2))
    m.inject("stop", at=0.3, duration=0.05)
    m.inject("freeze", at=0.4, duration=0.05)
    m.inject("nan", at=0.5, duration=0.05)
    force = np.array([1.0, -2.0, 0.5])
    for k in range(1000):
        t = k * DT
        if k == 700:
            for dev in (twin, m):
                dev.request_state("pause")
        if k == 800:
            for dev in (twin, m):
                dev.request_state("resume")
        a, b = twin.read(t), m.read(t)
        if not (0.3 <= t < 0.55):
            np.testing.assert_array_equal(b.position, a.position)
        for dev in (twin, m):
            dev.write(t, MasterCommand(force, np.zeros(3), k + 1))
    assert b.state is OperatingState.ENABLED


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")   # sin(-inf)
def test_sim_master_handle_starts_at_the_first_finite_hand():
    """A hand that is not defined yet (fake_dvrk's script time before it starts is -inf: NaN
    tremor) is reported as it is; the handle starts at rest at the first finite one."""
    op = operator(tremor_rms_m=3e-4)

    class Late:
        t0 = math.inf

        def hand_state(self, t):
            return op.hand_state(t - self.t0)

        def hand(self, t):
            return op.hand(t - self.t0)

        def buttons(self, t):
            return op.buttons(t - self.t0)

    late = Late()
    m = enabled(SimMaster("mtm", late))
    assert np.all(np.isnan(m.read(0.1).position))
    m.write(0.1, MasterCommand(np.array([1.0, 0.0, 0.0]), np.zeros(3), 1))
    assert np.all(np.isnan(m.read(0.2).position))
    late.t0 = 0.25
    np.testing.assert_array_equal(m.read(0.3).position, late.hand(0.3)[0])     # at the hand, at rest
    twin = enabled(SimMaster("twin", op))                  # the same handle on script time, force from its start
    twin.read(0.3 - 0.25)
    twin.write(0.3 - 0.25, MasterCommand(np.array([1.0, 0.0, 0.0]), np.zeros(3), 1))
    for t in (0.4, 1.0):
        np.testing.assert_allclose(m.read(t).position, twin.read(t - 0.25).position, atol=1e-12, rtol=0)


def test_massless_sim_master_spring_gives_way_to_commanded_force():
    """``handle_mass = 0``: the massless handle of earlier versions (hand + R F / k at once), kept
    for comparison (tests/test_scenarios.py shows what it did to the closed loop)."""
    op = operator(events=[(0.0, "operator_present", True)])
    m = enabled(SimMaster("mtm", op, hand_stiffness=300.0, handle_mass=0.0))
    force = np.array([3.0, -1.5, 0.6])                                   # N, master base frame
    m.read(0.0)
    for k in range(1, 500):
        t = k * DT
        m.write(t - DT, MasterCommand(force, np.zeros(3), k))
        snap = m.read(t)
        np.testing.assert_allclose(snap.position, op.hand(t)[0] + force / 300.0, atol=1e-15, rtol=0)
        np.testing.assert_array_equal(snap.orientation, op.hand(t)[1])
    assert snap.operator_present


def test_massless_sim_master_without_force_follows_hand_and_rejects_nan():
    op = operator()
    m = enabled(SimMaster("mtm", op, handle_mass=0.0))
    m.read(0.0)
    m.write(0.0, MasterCommand(np.array([1.0, 0.0, 0.0])))
    m.write(0.001, MasterCommand(np.array([np.inf, 0.0, 0.0])))
    np.testing.assert_array_equal(m.read(0.5).position, op.hand(0.5)[0])
    m.write(0.5, MasterCommand(np.array([1.0, 0.0, 0.0])))
    m.request_state("disable")
    np.testing.assert_array_equal(m.read(0.6).position, op.hand(0.6)[0])   # unpowered: no force


@pytest.mark.parametrize("kw, message", [
    (dict(handle_mass=-0.1), "handle_mass must be >= 0 kg"),
    (dict(handle_mass=math.nan), "handle_mass must be >= 0 kg"),
    (dict(hand_damping=-1.0), "hand_damping must be >= 0 N s/m"),
    (dict(hand_stiffness=0.0), "hand_stiffness must be > 0 N/m"),
])
def test_sim_master_rejects_bad_handle_parameters(kw, message):
    with pytest.raises(ValueError, match=message):
        SimMaster("mtm", operator(), **kw)


def test_sim_master_fault_injection():
    m = enabled(SimMaster("mtm", operator()))
    m.inject("nan", at=0.3, duration=0.01)
    m.inject("stop", at=0.5)
    a, b = m.read(0.3), m.read(0.4)
    assert np.all(np.isnan(a.position)) and np.all(np.isfinite(b.position))
    c, d = m.read(0.5), m.read(0.9)
    assert c.stamp == d.stamp == 0.4 and c.seq == d.seq == b.seq


def test_sim_master_handle_pushed_on_a_turning_hand_matches_a_fine_integration():
    """A body-frame force on a handle whose hand turns 90 deg about z in about a second: the
    force's direction turns with it. The closed-form steps (reads 1 ms apart) against RK4 at
    10 us of m x'' = k (h - x) + c (h' - x') + R(t) F: within 0.5 um (with R taken at each
    step's start instead of its mean, a review measured 3.4-5.1 um)."""
    quarter = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    op = ScriptedOperator([0.0, 0.0, 0.0], [Waypoint(np.zeros(3), hold_s=0.0, quaternion=quarter)])
    m = enabled(SimMaster("mtm", op, handle_mass=M, hand_damping=C))
    body = np.array([2.0, 0.0, 0.0])
    m.read(0.0)
    m.write(0.0, MasterCommand(body, np.zeros(3), 1))
    t_end = 1.2
    got = None
    for t in np.arange(1, int(t_end / DT) + 1) * DT:
        got = m.read(t).position

    def accel(t, x, v):
        h, hv, q = op.hand_state(t)
        return (K * (h - x) + C * (hv - v) + to_matrix(q) @ body) / M

    x, v, h = np.zeros(3), np.zeros(3), 1e-5
    for i in range(int(round(t_end / h))):
        t = i * h
        k1x, k1v = v, accel(t, x, v)
        k2x, k2v = v + 0.5 * h * k1v, accel(t + 0.5 * h, x + 0.5 * h * k1x, v + 0.5 * h * k1v)
        k3x, k3v = v + 0.5 * h * k2v, accel(t + 0.5 * h, x + 0.5 * h * k2x, v + 0.5 * h * k2v)
        k4x, k4v = v + h * k3v, accel(t + h, x + h * k3x, v + h * k3v)
        x, v = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x), v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    assert np.abs(op.hand_state(0.5)[2] - op.hand_state(0.0)[2]).max() > 0.1      # it did turn
    np.testing.assert_allclose(got, x, atol=5e-7, rtol=0)


def test_sim_master_handle_restarts_settled_after_a_long_gap_and_never_keeps_a_nan():
    """A read 60 s after the last: the handle is settled at the hand plus R F / k (no stepping
    through the gap). A finite force that overflows once rotated (1.7e308 per axis) does not
    leave the handle NaN for ever: once the force is zeroed it follows the hand again."""
    op = ScriptedOperator([0.01, 0.0, 0.0], [])
    m = enabled(SimMaster("mtm", op, handle_mass=M, hand_damping=C))
    m.read(0.0)
    m.write(0.0, MasterCommand(np.array([3.0, 0.0, 0.0]), np.zeros(3), 1))
    m.read(0.001)
    np.testing.assert_allclose(m.read(60.0).position, [0.01 + 3.0 / K, 0.0, 0.0], atol=1e-15, rtol=0)
    u = np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0)            # an orientation taking u onto base x
    axis = np.cross(u, [1.0, 0.0, 0.0])
    axis /= np.linalg.norm(axis)
    ang = math.acos(u[0])
    q = [math.cos(ang / 2), *(math.sin(ang / 2) * axis)]
    m2 = enabled(SimMaster("mtm", ScriptedOperator([0.0, 0.0, 0.0], [], orientation=q), handle_mass=M))
    m2.read(0.0)
    with np.errstate(over="ignore", invalid="ignore"):
        m2.write(0.0, MasterCommand(np.array([1.7e308, -1.7e308, 1.7e308]), np.zeros(3), 1))
        m2.read(0.001)
        m2.write(0.001, MasterCommand(np.zeros(3), np.zeros(3), 2))
        p = m2.read(0.5).position
    assert np.all(np.isfinite(p)) and np.abs(p).max() < 1e-9, p
