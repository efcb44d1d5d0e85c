"""The bridge runtime on mock devices in simulated time: fault-injection matrix, clutch,
scaling and registration, the follow ramp, and a short real-clock run."""
import math

import numpy as np
import pytest

from bridge.clock import RealClock, SimClock
from bridge.recorder import Recorder
from bridge.runtime import LoopConfig, Runner
from bridge.teleop import Bridge, PairConfig, TeleopParams, TeleopState
from controllers import quaternion as Q
from controllers.qp import QPResult
from drivers.base import MasterSnapshot
from drivers.mock import MockSlave, ScriptedMaster
from sim_backends.scenes import dvrk_scene

DT = 0.001
T_FAULT = 1.0


def make(events=None, trajectory=None, registration=None, scale=0.5, overruns=3, clock=None, duration=4.0):
    sc = dvrk_scene()
    t0, r0 = sc.home_targets()
    clock = clock or SimClock(1.0)
    T0 = clock.now()  # devices see clock time; scripts below are in run time (from 0)
    slaves = [MockSlave(k.name, k.n, q0=q, clock=clock) for k, q in zip(sc.kins, sc.q0)]
    masters = []
    for i, r in enumerate(r0):
        R = np.eye(3) if registration is None else registration
        # the master's orientation maps onto the slave's: aligned from the start
        rm = Q.mul(Q.conj(Q.from_matrix(R)), r)
        traj = trajectory[i] if trajectory else (lambda t, rm=rm: (np.array([0.01 * math.sin(t), 0.0, 0.0]), rm))
        ev = events[i] if events else [(0.0, "operator_present", True)]
        masters.append(ScriptedMaster(f"MTM{i}", trajectory=(lambda t, f=traj: f(t - T0)),
                                      events=[(T0 + te, f, v) for te, f, v in ev], clock=clock))
    pairs = [PairConfig(f"pair{i}", m.name, i, scale=scale, R_registration=registration) for i, m in enumerate(masters)]
    b = Bridge(sc, slaves, masters, pairs, TeleopParams(period_s=DT))
    b.recorder = Recorder(b, int(duration / DT) + 10)
    runner = Runner(b, LoopConfig(period_s=DT, overrun_fault_count=overruns, simulated=not isinstance(clock, RealClock)), clock)
    return b, runner, slaves, masters


def cycle_of(b, t):
    """Recorder row of the first cycle at or after run time t (s)."""
    return int(np.searchsorted(b.recorder.t - b.recorder.t[0], t - 1e-9))


def slave_commands_after(slave, t):
    return [c for (tt, c) in slave.commands if tt >= t]


FAULTS = [
    # (device kind, index, fault, params, expected code, global fault?)
    ("slave", 0, "stop", {}, "slave_stale", True),
    ("slave", 1, "freeze", {}, "slave_stale", True),
    ("slave", 0, "nan", {}, "slave_non_finite", True),
    ("slave", 1, "fault", {}, "slave_fault", True),
    ("slave", 0, "slow", {"delay_s": 0.004}, "overrun_storm", True),
    ("master", 0, "nan", {}, "master_non_finite", True),
    ("master", 1, "fault", {}, "master_fault", True),
    ("master", 0, "slow", {"delay_s": 0.004}, "overrun_storm", True),
    ("master", 0, "stop", {}, "master_stale", False),
    ("master", 1, "freeze", {}, "master_stale", False),
]


@pytest.mark.parametrize("kind, idx, fault, params, code, is_global", FAULTS,
                         ids=[f"{k}{i}-{f}" for k, i, f, *_ in FAULTS])
def test_fault_matrix(kind, idx, fault, params, code, is_global):
    b, runner, slaves, masters = make()
    dev = (slaves if kind == "slave" else masters)[idx]
    t_abs = runner.clock.now() + T_FAULT
    dev.inject(fault, at=t_abs, duration=0.3, **params)
    actions = [(2.0, lambda br: br.enable())] if is_global else []
    runner.run(4.0, actions=actions)
    rec = b.recorder
    k0 = cycle_of(b, T_FAULT)
    assert (rec.state[k0 - 1] == TeleopState.FOLLOWING).all()  # it was following before
    bad = [e for e in b.events if e.level in ("fault", "warning") and e.t >= t_abs - 1e-9]
    # one clear event, naming the device and the reason
    first = [e for e in bad if e.t < t_abs + 0.5]
    assert len(first) == 1, [e.as_dict() for e in bad]
    assert first[0].code == code and first[0].message
    assert first[0].source in (dev.name, "bridge")
    # safe state within 3 cycles of the first cycle that delivers bad data (a freeze repeats, from
    # the next cycle on, the genuine sample it froze on)
    k_bad = k0 + (1 if fault == "freeze" else 0)
    k_safe = cycle_of(b, first[0].t - runner.t_start)
    assert k_safe - k_bad <= 2, (k_bad, k_safe)
    p = idx if kind == "master" else None
    if is_global:
        # an overrun storm is known at the end of its last overrunning cycle: FAULT from the next
        k_state = k_safe + (1 if code == "overrun_storm" else 0)
        assert k_state - k_bad <= 3
        assert (rec.state[k_state:k_state + 50] == TeleopState.FAULT).all()
        assert np.all(rec.force[k_state:k_state + 50] == 0.0)
        # slaves hold: every command after the fault is the same frozen, finite setpoint
        for s in slaves:
            cmds = slave_commands_after(s, first[0].t + 1e-9)
            cmds = [c for c in cmds if c.heartbeat <= b.heartbeat and True]
            held = [c.position for c in cmds[:50]]
            assert held and all(np.all(np.isfinite(h)) for h in held)
            assert all(np.array_equal(h, held[0]) for h in held)
        # the masters got exactly zero force from then on
        for m in masters:
            after = [c for (tt, c) in m.commands if first[0].t + 1e-9 <= tt < first[0].t + 0.05]
            assert after and all(np.all(c.force == 0.0) for c in after)
    else:
        assert (rec.state[k_safe:k_safe + 50, p] != TeleopState.FOLLOWING).all()
        assert np.all(rec.force[k_safe:k_safe + 50, p] == 0.0)
    # nothing derived from bad data: no non-finite command was ever sent
    for s in slaves:
        assert all(np.all(np.isfinite(c.position)) and np.all(np.isfinite(c.velocity)) for _, c in s.commands)
    for m in masters:
        assert all(np.all(np.isfinite(c.force)) for _, c in m.commands)
    # recovery: re-enabled (global) or fresh again (pair) -> following at the end
    assert (rec.state[rec.n - 1] == TeleopState.FOLLOWING).all(), [e.as_dict() for e in b.events]


# --------------------------------------------------------------------------- watchdogs the matrix leaves out
T_ENABLE = 2.0


def _assert_global_safe_state(b, runner, slaves, masters, code, source, t_bad):
    """The whole bridge is in its safe state from the cycle that saw the bad data until the
    explicit enable at T_ENABLE: one fault event (this code, this device), every pair FAULT,
    every slave's setpoint frozen with zero velocity, every master at exactly zero force.
    Returns the fault event."""
    rec = b.recorder
    row = lambda t_abs: int(np.searchsorted(rec.t[:rec.n], t_abs - 1e-9))  # noqa: E731
    k_bad = row(t_bad)
    assert (rec.state[k_bad - 1] == TeleopState.FOLLOWING).all()  # it was following before
    bad = [e for e in b.events if e.level in ("fault", "warning") and e.t >= t_bad - 1e-9]
    assert len(bad) == 1, [e.as_dict() for e in bad]
    ev = bad[0]
    assert (ev.level, ev.code, ev.source) == ("fault", code, source), ev.as_dict()
    k_fault = row(ev.t)
    assert k_fault == k_bad            # caught in the cycle that read the bad data
    k_enable = row(runner.t_start + T_ENABLE)
    assert (rec.state[k_fault:k_enable] == TeleopState.FAULT).all()  # latched until the enable
    assert (rec.state[k_enable] != TeleopState.FAULT).all()
    assert np.all(rec.force[k_fault:k_enable] == 0.0)
    t_fault, t_enable = ev.t, rec.t[k_enable]
    for s in slaves:
        before = [c for (tt, c) in s.commands if tt < t_fault]
        after = [c for (tt, c) in s.commands if t_fault <= tt < t_enable]
        assert before and len(after) >= 0.9 * (t_enable - t_fault) / DT  # still commanded: held, not dropped
        # frozen at the last setpoint before the fault (nothing derived from the bad reading)
        assert all(np.array_equal(c.position, before[-1].position) for c in after)
        assert all(np.all(c.velocity == 0.0) for c in after)
    for m in masters:
        after = [c for (tt, c) in m.commands if t_fault <= tt < t_enable]
        assert after and all(np.all(c.force == 0.0) and np.all(c.torque == 0.0) for c in after)
    return ev


def _displace_encoders(slave, at, joint, offset):
    """From clock time ``at`` on, ``slave``'s encoders read ``joint`` ``offset`` (rad or m) away
    from where it was commanded (the arm knocked aside, a joint the servo cannot hold): the
    measured position no longer follows the setpoint. Until a re-enable re-captures the setpoint."""
    real = slave.on_read
    state = {"displaced": True}

    def read(now):
        snap = real(now)
        if now >= at and state["displaced"] and snap.stamp > 0.0:
            snap.position = snap.position.copy()
            snap.position[joint] += offset
        return snap

    slave.on_read = read
    return state


TRACKING = [
    # (slave, joint, offset, fault expected): dVRK PID limits 0.5 rad (yaw, pitch, wrist) / 0.05 m (insertion)
    (1, 0, 0.55, True),
    (0, 2, -0.06, True),
    (1, 4, -0.52, True),
    (0, 0, 0.45, False),
    (1, 2, 0.045, False),
]


@pytest.mark.parametrize("idx, joint, offset, faults", TRACKING,
                         ids=[f"slave{i}-joint{j + 1}-{o:+g}" for i, j, o, _ in TRACKING])
def test_tracking_error_watchdog(idx, joint, offset, faults):
    """Measured encoder position too far from the setpoint (dVRK PID tracking-error limits):
    FAULT, slaves held, masters at zero force, one `tracking_error` event naming the slave and
    the joint. Within the limit (and with the other joint type's limit, which a rad/m mix-up
    would use) the bridge keeps following."""
    b, runner, slaves, masters = make()
    t_bad = runner.clock.now() + T_FAULT
    displaced = _displace_encoders(slaves[idx], t_bad, joint, offset)

    def reenable(br):
        displaced["displaced"] = False  # the arm is back where it should be; the operator re-enables
        br.enable()

    runner.run(3.0, actions=[(T_ENABLE, reenable)] if faults else [])
    rec = b.recorder
    if not faults:
        assert not [e for e in b.events if e.level in ("fault", "warning")], [e.as_dict() for e in b.events]
        assert (rec.state[cycle_of(b, 0.5):rec.n] == TeleopState.FOLLOWING).all()
        return
    ev = _assert_global_safe_state(b, runner, slaves, masters, "tracking_error", slaves[idx].name, t_bad)
    assert f"joint {joint + 1} " in ev.message and f"{abs(offset):.4f}" in ev.message
    # recovery through the explicit enable only
    assert (rec.state[rec.n - 1] == TeleopState.FOLLOWING).all(), [e.as_dict() for e in b.events]


NOT_ENABLED = [(0, "pause"), (1, "disable"), (1, "pause")]


@pytest.mark.parametrize("idx, command", NOT_ENABLED, ids=[f"slave{i}-{c}" for i, c in NOT_ENABLED])
def test_slave_not_enabled_watchdog(idx, command):
    """A slave that stops being ENABLED while teleoperating (paused or disabled on the arm's side,
    still streaming fresh, finite joint states): FAULT, slaves held, masters at zero force, one
    `slave_not_enabled` event naming the slave; left only by an explicit enable."""
    b, runner, slaves, masters = make()
    runner.run(3.0, actions=[(T_FAULT, lambda br: slaves[idx].request_state(command)),
                             (T_ENABLE, lambda br: br.enable())])
    # the request is applied by the slave's next read, in the cycle of the action
    t_bad = b.recorder.t[cycle_of(b, T_FAULT)]
    ev = _assert_global_safe_state(b, runner, slaves, masters, "slave_not_enabled", slaves[idx].name, t_bad)
    assert ("paused" if command == "pause" else "disabled") in ev.message.lower()
    rec = b.recorder
    assert (rec.state[rec.n - 1] == TeleopState.FOLLOWING).all(), [e.as_dict() for e in b.events]


def test_fault_is_left_only_by_explicit_enable():
    b, runner, slaves, masters = make()
    slaves[0].inject("nan", at=runner.clock.now() + 0.5, duration=0.1)
    runner.run(2.0)
    assert b.state is TeleopState.FAULT  # the device recovered, the bridge did not by itself


def _fail_qp_steps(b, first: int, count: int) -> None:
    """Make QP steps first .. first+count-1 (1-based call count) fail with a time limit."""
    real_step = b.qp.step
    calls = {"n": 0}

    def failing(qs, td, rd):
        calls["n"] += 1
        res = real_step(qs, td, rd)
        return QPResult(False, "time_limit", np.zeros(b.qp.n)) if first <= calls["n"] < first + count else res

    b.qp.step = failing


def test_qp_failures_hold_then_fault():
    b, runner, slaves, masters = make()
    _fail_qp_steps(b, 1000, 100)
    runner.run(1.5)
    faults = [e for e in b.events if e.level == "fault"]
    assert len(faults) == 1 and faults[0].code == "qp_failures"
    assert b.state is TeleopState.FAULT
    assert b.qp_failures_total == b.params.qp_failures_to_fault


def test_clutch_and_reengage_without_jump():
    ev = [(0.0, "operator_present", True), (1.0, "clutch", True), (1.6, "clutch", False)]
    # the hand keeps moving during the clutch: on release nothing may jump
    r0 = dvrk_scene().home_targets()[1]
    b2, runner2, slaves2, masters2 = make(events=[ev, ev], trajectory=[
        (lambda t, r=r: (np.array([0.02 * t, 0.01 * math.sin(3 * t), 0.0]), r)) for r in r0])
    runner2.run(3.0)
    rec = b2.recorder
    k_c, k_r = cycle_of(b2, 1.0), cycle_of(b2, 1.6)
    assert (rec.state[k_c + 2:k_r - 2] == TeleopState.CLUTCHED).all()
    assert (rec.state[k_r + 2:k_r + 500] == TeleopState.FOLLOWING).all()
    assert np.all(rec.force[k_c + 2:k_r] == 0.0)
    # the slave holds during the clutch
    q = rec.q_cmd[k_c + 5:k_r - 2]
    assert np.max(np.abs(q - q[0])) < 1e-6
    # no jump in the slave command at release: per-cycle change stays small
    dq = np.abs(np.diff(rec.q_cmd[k_r - 5:k_r + 200], axis=0)).max()
    dq_follow = np.abs(np.diff(rec.q_cmd[k_c - 200:k_c - 5], axis=0)).max()
    assert dq < 2.0 * dq_follow + 1e-5
    # the desired pose right after release equals the slave's pose (re-captured references)
    assert np.linalg.norm(rec.t_d[k_r + 1, 0] - rec.t_d[k_r - 2, 0]) < 1e-4


@pytest.mark.parametrize("scale", [0.5, 1.0 / 3.0])
def test_scaling_and_registration(scale):
    """A master moving +10 mm along its x, registered with a 90 deg rotation about z, moves the
    slave target by scale * 10 mm along world +y."""
    Rz = Q.to_matrix(Q.from_axis_angle([0, 0, 1], math.pi / 2))
    b0, *_ = make()
    r0 = b0.scene.home_targets()[1]
    rm = [Q.mul(Q.conj(Q.from_matrix(Rz)), r) for r in r0]

    def traj(rm):
        return lambda t: (np.array([0.01 * min(max(t - 1.5, 0.0), 1.0), 0.0, 0.0]), rm)

    b, runner, *_ = make(trajectory=[traj(rm[0]), traj(rm[1])], registration=Rz, scale=scale)
    runner.run(3.5)
    rec = b.recorder
    k1, k2 = cycle_of(b, 1.4), rec.n - 1
    moved = rec.t_d[k2, 0] - rec.t_d[k1, 0]
    assert np.allclose(moved, [0.0, 0.01 * scale, 0.0], atol=1e-6)


def test_follow_start_is_ramped_not_stepped():
    """The master starts 4 deg away from the slave's orientation: following starts (within the
    5 deg tolerance) and the desired orientation moves there smoothly over many cycles."""
    b0, *_ = make()
    r0 = b0.scene.home_targets()[1]
    tilt = Q.from_axis_angle([1, 0, 0], math.radians(4.0))
    rm = [Q.mul(tilt, r) for r in r0]
    b, runner, *_ = make(trajectory=[(lambda t, r=r: (np.zeros(3), r)) for r in rm])
    runner.run(2.0)
    rec = b.recorder
    k = int(np.argmax(rec.state[:, 0] == TeleopState.FOLLOWING))
    ang = np.array([Q.angle_between(rec.r_d[i, 0], r0[0]) for i in range(k - 1, k + 1500)])
    assert ang[0] < 1e-6 and abs(ang[-1] - math.radians(4.0)) < 1e-4
    steps = np.abs(np.diff(ang))
    assert steps.max() < math.radians(4.0) / 50  # no step: at least ~50 cycles to get there
    assert np.all(np.diff(ang) >= -1e-9)         # monotone


def test_real_clock_loop_runs_and_reports_statistics():
    b, runner, *_ = make(clock=RealClock(), overruns=1000, duration=0.5)
    stats = runner.run(0.3)
    s = stats.summary()
    assert s["cycles"] + s["skipped_slots"] >= 280
    assert s["lateness_us"]["median"] is not None and s["lateness_us"]["median"] >= 0.0
    assert set(s["phases_us"]) >= {"read", "control", "write", "publish", "total"}
    assert b.state in (TeleopState.FOLLOWING, TeleopState.ALIGNING)


def test_telemetry_exposes_state_and_loop_timing():
    b, runner, *_ = make()
    runner.run(0.5)
    tel = runner.telemetry()
    assert tel["state"] == "FOLLOWING" and tel["heartbeat"] == 500
    assert set(tel["pairs"]) == {"pair0", "pair1"}
    assert tel["loop"]["cycles"] == 500
    phases = tel["loop"]["phases_us"]
    assert set(phases) == {"read", "check", "map", "solve", "command", "feedback", "write", "publish",
                           "control", "total"}
    # every phase was lapped while following; the update's laps add up to its whole
    assert all(v["median"] is not None and v["median"] > 0.0 for v in phases.values())
    assert phases["solve"]["median"] < phases["control"]["median"] < phases["total"]["median"]
    assert tel["qp"]["status"] == "solved"


def test_slaves_stop_when_the_bridge_dies():
    """The bridge's heartbeat rides on every command: when the loop stops (a crash, a hang),
    the slaves' watchdog (dVRK FPGA-style, 30 ms) holds them and reports FAULT."""
    b, runner, slaves, masters = make()
    clock = runner.clock
    b.startup()
    b.enable()
    for k in range(500):
        clock.sleep_until(clock.now() + DT)
        b.step(k, clock.now())
    assert b.state is TeleopState.FOLLOWING
    held = [s.read(clock.now()).position.copy() for s in slaves]
    clock.sleep_until(clock.now() + 0.05)  # the bridge is gone: no more commands for 50 ms
    for s, q in zip(slaves, held):
        snap = s.read(clock.now())
        assert snap.state.name == "FAULT"
        assert np.allclose(snap.position, q)
        assert "watchdog" in s.status.message.lower() or "heartbeat" in s.status.message.lower()


# --------------------------------------------------------------------------- review regressions
def test_zero_norm_master_quaternion_is_a_fault_not_a_crash():
    def traj(t, r):
        return (np.zeros(3), np.zeros(4) if 1.0 <= t < 1.005 else r)

    r0 = dvrk_scene().home_targets()[1]
    b, runner, slaves, masters = make(trajectory=[lambda t, r=r: traj(t, r) for r in r0])
    runner.run(1.5)  # would raise out of the loop if a bad quaternion reached the mapping
    faults = [e for e in b.events if e.level == "fault"]
    assert len(faults) == 1 and faults[0].code == "master_non_finite"
    assert b.state is TeleopState.FAULT


def test_exceptions_in_a_driver_become_a_fault():
    b, runner, slaves, masters = make()
    calls = {"n": 0}
    real = masters[0].read

    def broken(now):
        calls["n"] += 1
        if calls["n"] == 700:
            raise RuntimeError("driver bug")
        snap = real(now)
        if calls["n"] == 800:
            snap.position = np.zeros(5)  # wrong shape
        return snap

    masters[0].on_read = broken
    runner.run(1.0)
    assert any(e.source == masters[0].name for e in b.events if e.level == "warning")
    # the loop survived both and every command it sent stayed finite
    assert all(np.all(np.isfinite(c.position)) for s in slaves for _, c in s.commands)


def test_reenable_does_not_follow_a_stale_master():
    b, runner, slaves, masters = make()
    t0 = runner.clock.now()
    masters[1].inject("fault", at=t0 + 0.5, duration=0.1)       # FAULT the bridge
    slaves[1].inject("stop", at=t0 + 0.9, duration=0.5)        # slave 1 silent over the re-enable
    masters[0].inject("stop", at=t0 + 1.05, duration=0.6)      # master 0 silent from just after it
    runner.run(2.5, actions=[(1.0, lambda br: br.enable())])
    rec = b.recorder
    k_stop = cycle_of(b, 1.05) + 3
    k_back = cycle_of(b, 1.65)
    # pair 0 must not follow while its master is silent, whatever the enabling did meanwhile
    assert not (rec.state[k_stop:k_back, 0] == TeleopState.FOLLOWING).any()
    assert np.all(rec.force[k_stop:k_back, 0] == 0.0)


def test_enabling_never_commands_a_stale_slave():
    b, runner, slaves, masters = make()
    t0 = runner.clock.now()
    slaves[0].inject("stop", at=t0 + 0.0005)  # silent from the first cycles on, forever
    runner.run(0.5)
    assert b.state in (TeleopState.ENABLING, TeleopState.FAULT)
    assert not b.cmd_valid[0] or all(np.all(np.isfinite(c.position)) for _, c in slaves[0].commands)
    assert not (b.recorder.state[: b.recorder.n] >= TeleopState.ALIGNING).any()


def test_master_that_stops_being_enabled_holds_its_pair():
    b, runner, slaves, masters = make()
    runner.run(2.0, actions=[(1.0, lambda br: masters[0].request_state("disable"))])
    rec = b.recorder
    k = cycle_of(b, 1.0) + 3
    assert (rec.state[k:rec.n, 0] == TeleopState.ALIGNING).all()
    assert (rec.state[k:rec.n, 1] == TeleopState.FOLLOWING).all()
    assert np.all(rec.force[k:rec.n, 0] == 0.0)
    assert any(e.code == "master_not_enabled" for e in b.events)


def test_failed_qp_step_sends_zero_force():
    b, runner, slaves, masters = make()
    _fail_qp_steps(b, 900, 3)
    runner.run(1.2)
    f = b.recorder.force[: b.recorder.n]
    bad = np.nonzero(~b.recorder.qp_ok[: b.recorder.n] & (b.recorder.state[: b.recorder.n, 0] == 3))[0]
    assert len(bad) == 3 and np.all(f[bad] == 0.0)
    assert b.state is TeleopState.FOLLOWING


class Keeping:
    """Mixin for a device that keeps every command object it is handed, as given (no copy), with
    copies of its arrays at the time of the write: a driver may keep what it is handed."""

    def on_write(self, now, command):
        self.kept.append((command, {k: v.copy() for k in command.__slots__
                                    if isinstance(v := getattr(command, k), np.ndarray)}))
        super().on_write(now, command)

    def unchanged(self) -> int:
        """Assert every kept command still holds the values it was written with; their number."""
        for command, arrays in self.kept:
            for k, v in arrays.items():
                np.testing.assert_array_equal(getattr(command, k), v)
        return len(self.kept)


class KeepingSlave(Keeping, MockSlave):
    kept: list


class KeepingMaster(Keeping, ScriptedMaster):
    kept: list


def _keeping_bridge(reuse_qp_buffer: bool = False):
    """Two keeping slaves and masters on the dVRK scene; with ``reuse_qp_buffer`` the QP's result
    hands out one solution buffer, overwritten by every step (a QP that reuses its result)."""
    sc = dvrk_scene()
    _, r0 = sc.home_targets()
    clock = SimClock(1.0)
    slaves = [KeepingSlave(k.name, k.n, q0=q, clock=clock) for k, q in zip(sc.kins, sc.q0)]
    masters = [KeepingMaster(f"MTM{i}", clock=clock,
                             trajectory=(lambda t, r=r, i=i: (np.array([0.02 * math.sin(3 * t + i), 0.01 * t % 0.02, 0.0]), r)),
                             events=[(1.0, "operator_present", True), (1.6, "clutch", True), (1.8, "clutch", False)])
               for i, r in enumerate(r0)]
    for d in (*slaves, *masters):
        d.kept = []
    pairs = [PairConfig(f"pair{i}", m.name, i, scale=0.5) for i, m in enumerate(masters)]
    b = Bridge(sc, slaves, masters, pairs, TeleopParams(period_s=DT))
    if reuse_qp_buffer:
        import dataclasses

        step, buf = b.qp.step, np.zeros(sum(k.n for k in sc.kins))

        def reusing_step(*args):
            res = step(*args)
            buf[:] = res.qdot
            return dataclasses.replace(res, qdot=buf)
        b.qp.step = reusing_step
    return b, slaves, masters, clock


@pytest.mark.parametrize("reuse_qp_buffer", [False, True])
def test_commands_handed_to_devices_are_never_changed_afterwards(reuse_qp_buffer):
    """The bridge hands its setpoint, velocity and force arrays to the devices without copies:
    through following, clutch, a QP hold, a fault, re-enabling and disabling, no command a device
    kept changes after its write (a changed one would be a wrong setpoint sent later), also when
    the QP reuses its solution buffer from step to step."""
    b, slaves, masters, clock = _keeping_bridge(reuse_qp_buffer)
    slaves[1].inject("nan", at=2.2, duration=0.05)            # FAULT (safe state), then enable again
    runner = Runner(b, LoopConfig(period_s=DT, simulated=True), clock)
    runner.run(2.8, actions=[(1.4, lambda br: br.safe_state()), (1.9, lambda br: br.safe_state()),
                             (2.4, lambda br: br.enable()), (2.7, lambda br: br.disable())])
    codes = {e.code.value for e in b.events}
    assert {"following", "clutched", "slave_non_finite"} <= codes
    assert all(dev.unchanged() > 1000 for dev in (*slaves, *masters))
    moved = sum(not np.array_equal(a[1]["velocity"], c[1]["velocity"])
                for dev in slaves for a, c in zip(dev.kept, dev.kept[1:]))
    forces = sum(bool(arrays["force"].any()) for dev in masters for _, arrays in dev.kept)
    assert moved > 500 and forces > 500     # the setpoints did move and forces were sent


def test_rotate_into_body_matches_scipy():
    """R(q)^T v against scipy's Rotation on random (also non-unit) quaternions."""
    from scipy.spatial.transform import Rotation

    from bridge.teleop import _rotate_into_body

    rng = np.random.default_rng(4)
    for _ in range(500):
        q = rng.normal(size=4) * rng.uniform(0.5, 2.0)
        v = rng.normal(size=3) * 10.0
        want = Rotation.from_quat([q[1], q[2], q[3], q[0]]).inv().apply(v)
        np.testing.assert_allclose(_rotate_into_body(q, v), want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(_rotate_into_body(q.tolist(), tuple(v)), want, rtol=0, atol=1e-12)


def test_body_frame_force_reaches_a_rotated_master():
    """A registration of 90 deg about z, so the aligned master handle is turned away from the
    base frame: the force it is sent is the Eq. (7) force rotated into its body frame (what the
    device gets is R(q_master)^T f, f in the master base frame)."""
    rz = Q.from_axis_angle([0, 0, 1], math.pi / 2)
    sc = dvrk_scene()
    _, r0 = sc.home_targets()
    traj = [(lambda t, r=Q.mul(Q.conj(rz), r): (np.array([0.03 * t, 0.0, 0.0]), r)) for r in r0]
    b, runner, slaves, masters = make(trajectory=traj, registration=Q.to_matrix(rz))
    runner.run(1.0)
    rec = b.recorder
    R_body = Q.to_matrix(Q.mul(Q.conj(rz), r0[0]))       # the master's constant orientation
    row = {t: k for k, t in enumerate(rec.t[:rec.n])}
    checked = 0
    for t, cmd in masters[0].commands:
        k = row.pop(t, None)      # the cycle's own write (the shutdown writes zero at the same time)
        if k is not None and rec.state[k, 0] == TeleopState.FOLLOWING and np.linalg.norm(rec.force[k, 0]) > 0.05:
            np.testing.assert_allclose(cmd.force, R_body.T @ rec.force[k, 0], atol=1e-12)
            assert not np.allclose(cmd.force, rec.force[k, 0], atol=1e-3)    # the rotation matters
            checked += 1
    assert checked > 300


@pytest.mark.parametrize("shape", [2, 4])
def test_mis_shaped_master_position_faults_without_a_crash(shape):
    """A master driver that delivers a position of the wrong length: FAULT naming the shape,
    the loop runs on (the cycle record takes NaN for that master), the slaves hold."""
    bad_at = 1.0
    r0 = dvrk_scene().home_targets()[1]
    traj = [(lambda t, r=r0[0]: (np.zeros(shape) if t >= bad_at else np.zeros(3), r)),
            (lambda t, r=r0[1]: (np.zeros(3), r))]

    class LooseMaster(ScriptedMaster):   # a driver that does not check the shape it delivers
        def _fresh_snapshot(self, now):
            p, q = self.trajectory(now)
            b = self._buttons(now)
            return MasterSnapshot(now, np.array(p, dtype=float), np.array(q, dtype=float), b.clutch,
                                  b.operator_present, b.gripper, self.state)

    b, runner, slaves, masters = make(trajectory=traj)
    m = masters[0]
    loose = LooseMaster(m.name, trajectory=m.trajectory, events=m.buttons.events, clock=runner.clock)
    b.pairs[0].master = loose
    runner.run(1.5)
    assert b.state is TeleopState.FAULT
    fault = next(e for e in b.events if e.level.value == "fault")
    assert fault.code.value == "master_non_finite" and f"shape ({shape},)" in fault.message
    rec = b.recorder
    k = cycle_of(b, bad_at + 0.01)
    assert np.isnan(rec.master_pos[k:rec.n, 0]).all() and not np.isnan(rec.master_pos[k:rec.n, 1]).any()
