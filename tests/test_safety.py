"""Regression tests for the runtime safety review (issue 9): master jumps, failing writes,
stale-but-fresh data, events that flood, and messages that say what happened.

Each test runs the bridge on mock devices in simulated time (see tests/test_bridge.py: `make`).
"""
import math

import numpy as np
import pytest

from bridge.events import Code, EventLog, Level
from bridge.teleop import TeleopState
from test_bridge import DT, make

T0_RUN = 1.0  # s of run time at which the fault starts


def cycle_of(b, t):
    """Recorder row of the first recorded cycle at or after run time t (s)."""
    rec = b.recorder
    return int(np.searchsorted(rec.t[: rec.n] - rec.t[0], t - 1e-9))


def _codes(b, source=None):
    return [e.code for e in b.events if source is None or e.source == source]


def _wrap_read(dev, fn):
    """Replace a device's driver read by fn(real_read, now)."""
    real = dev.on_read
    dev.on_read = lambda now: fn(real, now)


def _slave_speeds(b, robot):
    rec = b.recorder
    s = b.qp.cols[robot]
    q = rec.q_cmd[: rec.n, s]
    return np.abs(np.diff(q, axis=0)).max(axis=1) / DT


@pytest.mark.parametrize("step_m", [1.0, 9.0, 0.02])   # (beyond 10 m a position is no pose: a fault)
def test_a_master_jump_holds_the_pair_and_follows_again_through_aligning(step_m):
    """Finding 1: a step of the master while FOLLOWING is not followed: the pair holds (ALIGNING)
    with a master_jump event, the slave target does not move, and following resumes (references
    re-captured at the new master position, so nothing jumps) after the settle time."""
    b, runner, slaves, masters = make()
    t_abs = runner.clock.now() + T0_RUN

    def jumped(real, now):
        snap = real(now)
        if now >= t_abs and snap.stamp > 0:
            snap.position = snap.position + np.array([step_m, 0.0, 0.0])
        return snap

    _wrap_read(masters[0], jumped)
    runner.run(2.0)
    ev = [e for e in b.events if e.code is Code.MASTER_JUMP]
    assert len(ev) == 1 and ev[0].source == "MTM0" and ev[0].level is Level.WARNING
    assert abs(ev[0].t - t_abs) < 2 * DT
    rec = b.recorder
    k = cycle_of(b, T0_RUN)
    assert rec.state[k, 0] == TeleopState.ALIGNING
    # the desired pose never moved by more than the normal motion (10 mm sine at 0.5 scale)
    running = np.nonzero(rec.state[: rec.n, 0] >= TeleopState.ALIGNING)[0]
    td = rec.t_d[running, 0]
    assert np.abs(td - td[0]).max() < 0.01
    # the slave never ran: joint speeds stay those of the scripted motion
    assert _slave_speeds(b, 0)[running[1:] - 1].max() < 0.1
    # following resumed after the settle cycles, at the new master position
    assert rec.state[rec.n - 1, 0] == TeleopState.FOLLOWING
    follow = [e.t for e in b.events if e.code is Code.FOLLOWING and e.source == "pair0"]
    assert len(follow) == 2 and follow[1] - ev[0].t >= b.params.master_settle_cycles * DT - 1e-9
    # the other pair was not touched
    assert (rec.state[k:rec.n, 1] == TeleopState.FOLLOWING).all()


def test_the_tool_speed_cap_bounds_the_desired_pose():
    """Finding 1, second line of defence: with the jump gate out of the way (a huge master speed
    limit), a master step still moves the desired tool pose no faster than the cap."""
    b, runner, slaves, masters = make()
    b.limits = type(b.limits)(**{**b.limits.__dict__, "master_speed_m_s": 1e12})
    t_abs = runner.clock.now() + T0_RUN

    def jumped(real, now):
        snap = real(now)
        if now >= t_abs and snap.stamp > 0:
            snap.position = snap.position + np.array([0.2, 0.0, 0.0])
        return snap

    _wrap_read(masters[0], jumped)
    runner.run(1.5)
    rec = b.recorder
    following = rec.state[: rec.n, 0] == TeleopState.FOLLOWING
    both = following[1:] & following[:-1]
    step = np.linalg.norm(np.diff(rec.t_d[: rec.n, 0], axis=0), axis=1)[both]
    cap = b.params.tool_speed_limit_m_s * DT
    assert step.max() <= cap * (1 + 1e-9)
    assert (step > 0.99 * cap).sum() > 50   # the cap was what limited the motion


def test_a_failing_master_write_holds_its_pair_and_zeroes_its_force():
    """Finding 2: a master whose write raises every cycle: one warning saying "write", its pair
    holds (ALIGNING, force zero), and when writes get through again the first command carries
    zero force; the pair follows again only after that."""
    b, runner, slaves, masters = make()
    m = masters[0]
    t_abs = runner.clock.now() + T0_RUN
    real_write = m.on_write
    sent = []

    def write(now, cmd):
        if t_abs <= now < t_abs + 0.5:
            raise OSError("link down")
        sent.append((now, cmd.force.copy()))
        real_write(now, cmd)

    m.on_write = write
    runner.run(2.0)
    ev = [e for e in b.events if e.code is Code.MASTER_WRITE_FAILED]
    assert len(ev) == 1 and "write raised OSError: link down" in ev[0].message and ev[0].source == "MTM0"
    rec = b.recorder
    k0, k1 = cycle_of(b, T0_RUN + 0.01), cycle_of(b, T0_RUN + 0.49)
    assert (rec.state[k0:k1, 0] == TeleopState.ALIGNING).all()
    assert not rec.force[k0:k1, 0].any()
    after = [f for t, f in sent if t >= t_abs + 0.5]
    assert after and not after[0].any()          # the next successful write: zero force
    assert rec.state[rec.n - 1, 0] == TeleopState.FOLLOWING
    assert b.state is not TeleopState.FAULT


def test_a_failing_slave_write_is_a_fault():
    """Finding 2: setpoints that cannot be sent are a FAULT (every master at zero force)."""
    b, runner, slaves, masters = make()
    t_abs = runner.clock.now() + T0_RUN
    real_write = slaves[1].on_write

    def write(now, cmd):
        if now >= t_abs:
            raise OSError("bus off")
        real_write(now, cmd)

    slaves[1].on_write = write
    runner.run(1.5)
    ev = [e for e in b.events if e.level is Level.FAULT]
    assert len(ev) == 1 and ev[0].code is Code.SLAVE_WRITE_FAILED and ev[0].source == slaves[1].name
    assert "write raised OSError: bus off" in ev[0].message
    assert ev[0].records and ev[0].records[-1]["cycle"] <= ev[0].cycle  # the fault log came along
    assert b.state is TeleopState.FAULT
    assert not masters[0].last_command.force.any() and not masters[1].last_command.force.any()


def test_a_restamped_hung_slave_is_stale():
    """Finding 4: a driver that re-stamps a hung sample (same seq, fresh stamp) is stale by
    arrival, within the slave timeout."""
    b, runner, slaves, masters = make()
    t_abs = runner.clock.now() + T0_RUN
    held = {}

    def hung(real, now):
        snap = real(now)
        if now >= t_abs:
            if "snap" not in held:
                held["snap"] = snap
            old = held["snap"]
            snap.position, snap.velocity, snap.seq = old.position.copy(), old.velocity.copy(), old.seq
        return snap

    _wrap_read(slaves[0], hung)
    runner.run(1.5)
    ev = [e for e in b.events if e.level is Level.FAULT]
    assert len(ev) == 1 and ev[0].code is Code.SLAVE_STALE and "re-stamped" in ev[0].message
    assert ev[0].t - t_abs <= b.params.slave_timeout_cycles * DT + 1e-9


def test_a_restamped_hung_master_holds_its_pair():
    """Finding 4: the same for a master: its pair holds (stale), the other pair follows."""
    b, runner, slaves, masters = make()
    t_abs = runner.clock.now() + T0_RUN
    held = {}

    def hung(real, now):
        snap = real(now)
        if now >= t_abs:
            held.setdefault("seq", snap.seq)
            snap.seq = held["seq"]
        return snap

    _wrap_read(masters[1], hung)
    runner.run(1.5)
    rec = b.recorder
    assert rec.state[rec.n - 1, 1] == TeleopState.ALIGNING and rec.state[rec.n - 1, 0] == TeleopState.FOLLOWING
    stale = [e for e in b.events if e.code is Code.MASTER_STALE]
    assert stale and stale[0].source == "MTM1" and stale[0].t - t_abs <= 3 * DT + 1e-9


@pytest.mark.parametrize("kind", ["slave", "master"])
def test_stamps_in_the_future_are_rejected(kind):
    """Finding 4: a sample stamped 10 s ahead is never fresh (it was followed for the rest of the
    run): a slave's is a FAULT, a master's holds its pair; both say so."""
    b, runner, slaves, masters = make()
    dev = slaves[0] if kind == "slave" else masters[0]
    t_abs = runner.clock.now() + T0_RUN

    def ahead(real, now):
        snap = real(now)
        if now >= t_abs and snap.stamp > 0:
            snap.stamp = now + 10.0
        return snap

    _wrap_read(dev, ahead)
    runner.run(1.5)
    rec = b.recorder
    if kind == "slave":
        ev = [e for e in b.events if e.level is Level.FAULT]
        assert len(ev) == 1 and ev[0].code is Code.SLAVE_STAMP_FUTURE and "in the future" in ev[0].message
    else:
        ev = [e for e in b.events if e.code is Code.MASTER_STAMP_FUTURE]
        assert len(ev) == 1 and "in the future" in ev[0].message
        k = cycle_of(b, T0_RUN + 0.01)
        assert (rec.state[k:rec.n, 0] == TeleopState.ALIGNING).all()
        assert not rec.force[k:rec.n, 0].any()


def test_a_wrong_length_slave_velocity_while_running_is_a_fault():
    """Finding 9: a velocity array of the wrong length is caught while running, not only during
    ENABLING."""
    b, runner, slaves, masters = make()
    t_abs = runner.clock.now() + T0_RUN

    def short(real, now):
        snap = real(now)
        if now >= t_abs:
            snap.velocity = snap.velocity[:-1]
        return snap

    _wrap_read(slaves[1], short)
    runner.run(1.5)
    ev = [e for e in b.events if e.level is Level.FAULT]
    assert len(ev) == 1 and ev[0].code is Code.SLAVE_SHAPE and ev[0].source == slaves[1].name


def test_enable_timeout_names_the_device_and_the_reason():
    """Finding 9: "not enabled after 5.0 s: unknown" named nothing; the message names each device
    that was not ready and why (a NaN master, a stale slave)."""
    b, runner, slaves, masters = make(duration=7.0)
    masters[1].inject("nan", at=runner.clock.now(), duration=None)
    slaves[0].inject("stop", at=runner.clock.now() + 0.0005, duration=None)
    runner.run(6.0)
    ev = [e for e in b.events if e.code is Code.ENABLE_TIMEOUT]
    assert len(ev) == 1
    msg = ev[0].message
    assert f"{slaves[0].name} (stale" in msg and "MTM1 (non-finite" in msg and "unknown" not in msg


def test_a_raising_read_every_cycle_gives_a_bounded_number_of_events():
    """Finding 6: a master whose read raises every cycle gave a warning per cycle; repeats are
    coalesced (the first one, then a count per interval)."""
    b, runner, slaves, masters = make(duration=5.0)
    t_abs = runner.clock.now() + T0_RUN

    def broken(real, now):
        if now >= t_abs:
            raise RuntimeError("decoder bug")
        return real(now)

    _wrap_read(masters[0], broken)
    runner.run(4.0)
    b.log.flush(b.now, b.cycle)
    raised = [e for e in b.events if e.code is Code.DRIVER_EXCEPTION]
    assert 1 <= len(raised) <= 4                    # about 3 s of failures, 1 s interval
    assert "read raised RuntimeError: decoder bug" in raised[0].message
    counts = [e for e in b.events if e.code is Code.REPEATED and e.source == "MTM0"]
    total = len(raised) + sum(int(e.message.split(" repeated ")[1].split()[0]) for e in counts)
    assert abs(total - 3000) <= 3                   # every failure is accounted for


def test_toggling_clutch_every_cycle_does_not_flood_the_log():
    """Finding 6: clutch toggled every cycle gave 900 events/s; coalesced, the log stays small."""
    ev = [(0.0, "operator_present", True)] + [(1.0 + k * DT, "clutch", k % 2 == 0) for k in range(2000)]
    b, runner, slaves, masters = make(events=[ev, [(0.0, "operator_present", True)]])
    runner.run(3.5)
    assert len(b.events) < 40
    assert Code.REPEATED in _codes(b, "pair0")


def test_event_log_is_bounded_and_never_coalesces_faults():
    log = EventLog(coalesce_s=1.0, capacity=100)
    for k in range(1000):
        log.emit(k * 0.01, k, Level.WARNING, f"dev{k}", Code.MASTER_STALE, "x")  # all distinct sources
    assert len(log.events) == 100 and log.dropped == 900
    log = EventLog(coalesce_s=1.0)
    for k in range(5):
        log.emit(k * 0.001, k, Level.FAULT, "bridge", Code.OVERRUN_STORM, "storm")
    assert len(log.events) == 5


# --------------------------------------------------------------------------- Bridge._check, cycle by cycle
# Short runs stepped by hand (tens of cycles each), so that every event of the device checks can
# be compared with what happened, cycle for cycle: the watchdogs in DISABLED after a disable
# request, each kind of master dropout and its end, and the ENABLING hand-over.
from bridge.clock import SimClock  # noqa: E402
from drivers.base import MasterSnapshot, OperatingState  # noqa: E402


class _Stepper:
    """The bridge's loop by hand in simulated time: ``step(n)`` runs n whole cycles; ``times`` are
    the cycle times so far."""

    def __init__(self, b, runner, enable=True):
        self.b, self.clock, self.k, self.times = b, runner.clock, 0, []
        assert b.startup()
        if enable:
            b.enable()

    def step(self, n=1):
        for _ in range(n):
            self.clock.sleep_until(self.clock.now() + DT)
            self.times.append(self.clock.now())
            self.b.step(self.k, self.clock.now())
            self.k += 1

    def until(self, cond, limit=200):
        for _ in range(limit):
            if cond():
                return
            self.step()
        raise AssertionError("condition not reached")


def _following(b):
    return all(pr.state is TeleopState.FOLLOWING for pr in b.pairs)


def _quick_bridge(t0=1.0):
    b, runner, slaves, masters = make(clock=SimClock(t0), duration=1.0)
    b.log.coalesce_s = 0.0  # keep every event (episodes here are milliseconds apart)
    return b, runner, slaves, masters


def test_disable_by_request_holds_everything_and_keeps_the_watchdogs_quiet():
    """A disable request while following: one `disabled` event, every pair DISABLED, slaves held,
    masters at zero force. The devices then report DISABLED (they were asked to), and a master
    even goes silent: in DISABLED that is no fault and no warning (nothing is running), but each
    master's freshness is still judged every cycle (why it is unusable). Enabling again follows."""
    b, runner, slaves, masters = _quick_bridge()
    s = _Stepper(b, runner)
    s.until(lambda: _following(b))
    s.step(5)
    n0 = len(b.events)
    b.disable()
    s.step(1)
    ev = b.events[n0:]
    assert [(e.level, e.source, e.code, e.message) for e in ev] == [
        (Level.INFO, "bridge", Code.DISABLED, "teleoperation disabled by request")]
    assert b.state is TeleopState.DISABLED and all(pr.state is TeleopState.DISABLED for pr in b.pairs)
    assert all(not qd.any() for qd in b.qdot) and all(not pr.force.any() for pr in b.pairs)
    masters[0].inject("stop", at=runner.clock.now() + DT / 2)
    s.step(20)
    assert b.events[n0 + 1:] == [], [e.as_dict() for e in b.events[n0 + 1:]]
    assert b.fault_reason is None and b.state is TeleopState.DISABLED
    assert all(sl.read(runner.clock.now()).state is OperatingState.DISABLED for sl in slaves)
    # master 0: its last sample is 20 cycles old; master 1 is fresh but disabled
    assert b.pairs[0].fresh is False and b.pairs[0].why_unusable.startswith("stale (")
    assert b.pairs[1].fresh is False and b.pairs[1].why_unusable == OperatingState.DISABLED.value
    masters[0].clear()
    b.enable()
    s.until(lambda: _following(b))
    assert b.fault_reason is None


def test_a_disable_from_fault_clears_the_reason_and_driver_errors_are_reported_again():
    """Review: after a FAULT an operator's disable left the fault reason latched: the status still
    said `fault` while DISABLED, and a driver's read errors were no longer reported (they are
    held back only while a fault is latched)."""
    b, runner, slaves, masters = _quick_bridge()
    s = _Stepper(b, runner)
    s.until(lambda: _following(b))
    b.fault("bridge", Code.OVERRUN_STORM, "test fault")
    s.step(2)
    assert b.state is TeleopState.FAULT and b.telemetry()["fault"] == "bridge: test fault"
    b.disable()
    s.step(1)
    assert b.state is TeleopState.DISABLED and b.fault_reason is None and b.telemetry()["fault"] is None
    n0 = len(b.events)
    _wrap_read(masters[0], lambda real, now: (_ for _ in ()).throw(RuntimeError("decoder bug")))
    s.step(3)
    raised = [e for e in b.events[n0:] if e.code is Code.DRIVER_EXCEPTION]
    assert raised and "read raised RuntimeError: decoder bug" in raised[0].message


def _wrap_master(m, fn):
    real = m.on_read
    m.on_read = lambda now: fn(real(now), now)


def test_every_master_dropout_is_reported_once_with_what_it_was_and_its_end():
    """One master drops out in six ways in turn, each followed by good data: silent (its last
    sample repeated), a read that raises, samples with no valid stamp, the master disabled, samples
    stamped in the future, samples stamped 60 ms late. Each is one warning naming the master, the
    pair and what was wrong (the age from the stamps: 3.0 ms and 60.0 ms; "inf" when there is no
    stamp), then one `master_fresh` when good data is back; the pair holds meanwhile and follows
    again. The clock starts at 0.01 s, so stamps below 1 s are handled like any other."""
    b, runner, slaves, masters = _quick_bridge(t0=0.01)
    m, pair = masters[0], b.pairs[0]
    mode = {"kind": None}
    state = {"last": None}

    def read(snap, now):
        kind = mode["kind"]
        if kind == "late":
            snap.stamp = now - 0.06
        elif kind == "raise":
            raise RuntimeError("usb")
        elif kind == "no_stamp":
            snap = MasterSnapshot(0.0, np.full(3, np.nan), np.full(4, np.nan), seq=snap.seq)
        elif kind == "future":
            snap.stamp = now + 0.01
        return snap

    _wrap_master(m, read)
    s = _Stepper(b, runner)
    s.until(lambda: _following(b))
    expected = []
    for kind in ("stop", "raise", "no_stamp", "disable", "future", "late"):
        s.step(3 if kind != "late" else max(3, int((0.07 - s.times[-1]) / DT)))
        t_good = s.times[-1]           # the last good sample's stamp
        if kind == "stop":
            m.inject("stop", at=t_good + DT / 2)
        elif kind == "disable":
            m.request_state("disable")
        else:
            mode["kind"] = kind
        n0 = len(b.events)
        s.step(6)
        assert pair.state is not TeleopState.FOLLOWING and not pair.force.any()
        mine = [e for e in b.events[n0:] if e.source == m.name and e.code is not Code.DRIVER_EXCEPTION]
        assert len(mine) == 1, [e.as_dict() for e in b.events[n0:]]
        e = mine[0]
        if kind == "stop":
            age = (e.t - t_good) * 1e3
            assert abs(age - 3.0) < 1e-6
            expected.append((Code.MASTER_STALE, f"master data {age:.1f} ms old: pair0 holds, force zero, "
                                                 "re-align to follow"))
        elif kind == "late":
            expected.append((Code.MASTER_STALE, "master data 60.0 ms old: pair0 holds, force zero, re-align to follow"))
        elif kind in ("raise", "no_stamp"):
            expected.append((Code.MASTER_STALE, "master data inf ms old: pair0 holds, force zero, re-align to follow"))
        elif kind == "disable":
            expected.append((Code.MASTER_NOT_ENABLED, "master is DISABLED: pair0 holds, force zero, re-align to follow"))
        else:
            expected.append((Code.MASTER_STAMP_FUTURE, "master sample rejected: stamp 10.0 ms in the future; "
                                                       "pair0 holds, force zero"))
        assert (e.level, e.code, e.message) == (Level.WARNING, *expected[-1]), e.as_dict()
        mode["kind"] = None
        m.clear()
        if kind == "disable":
            m.request_state("enable")
        n1 = len(b.events)
        s.until(lambda: pair.fresh)
        s.step(1)
        back = [e for e in b.events[n1:] if e.source == m.name]
        assert [(e.level, e.code, e.message) for e in back] == [(Level.INFO, Code.MASTER_FRESH, "master data fresh again")]
        s.until(lambda: _following(b))
    assert b.fault_reason is None and b.pairs[1].state is TeleopState.FOLLOWING


def _restamped(dev, stepper, at_cycle):
    """From cycle ``at_cycle`` on, ``dev``'s driver re-stamps its last sample (same seq, same values,
    a fresh stamp): a hung device behind a driver that keeps stamping. Returns the held sample."""
    held = {}

    def read(snap, now):
        if stepper.k >= at_cycle:
            old = held.setdefault("snap", snap)
            snap.position, snap.seq = old.position.copy(), old.seq
            if hasattr(snap, "velocity"):
                snap.velocity = old.velocity.copy()
        return snap

    _wrap_master(dev, read)
    return held


@pytest.mark.parametrize("case", ["slave_fault", "slave_nan", "slave_restamped", "master_fault", "master_nan"])
def test_a_device_fault_while_following_is_one_fault_event_naming_the_device(case):
    """While following, each slave watchdog and each master fault rule ends in FAULT with exactly
    one event, at fault level, from that device, with its code and a message that says what the
    device did (its own status message for a FAULT it reports; the re-stamped seq and how long no
    new sample came, from the cycle times)."""
    b, runner, slaves, masters = _quick_bridge()
    s = _Stepper(b, runner)
    s.until(lambda: _following(b))
    s.step(3)
    dev = {"slave_fault": slaves[1], "slave_nan": slaves[0], "slave_restamped": slaves[0],
           "master_fault": masters[1], "master_nan": masters[0]}[case]
    at = runner.clock.now() + DT / 2  # the next read
    if case == "slave_restamped":
        held = _restamped(dev, s, s.k)
        arrival = s.times[-1] + DT    # the held sample arrives in the next cycle, then only re-stamps
    else:
        dev.inject(case.split("_")[1], at=at)
    n0 = len(b.events)
    s.step(6)
    ev = b.events[n0:]
    assert len(ev) == 1, [e.as_dict() for e in ev]
    e = ev[0]
    assert (e.level, e.source) == (Level.FAULT, dev.name)
    if case == "slave_fault":
        assert (e.code, e.message) == (Code.SLAVE_FAULT, f"slave reports FAULT ({dev.status.message})")
        assert "injected fault" in dev.status.message
    elif case == "slave_nan":
        assert (e.code, e.message) == (Code.SLAVE_NON_FINITE, "non-finite joint state")
    elif case == "slave_restamped":
        age_ms = (e.t - arrival) * 1e3
        assert 2.5 < age_ms <= 3.0 + 1e-9
        assert (e.code, e.message) == (Code.SLAVE_STALE, f"no new sample for {age_ms:.1f} ms (seq {held['snap'].seq} "
                                                         "re-stamped; limit 3.0 ms)")
    elif case == "master_fault":
        assert (e.code, e.message) == (Code.MASTER_FAULT, f"master reports FAULT ({dev.status.message})")
        assert "injected fault" in dev.status.message
    else:
        assert (e.code, e.message) == (Code.MASTER_NON_FINITE, "non-finite master pose (or a position beyond 10 m) or invalid quaternion")
    assert b.state is TeleopState.FAULT and b.fault_reason == f"{dev.name}: {e.message}"


def test_a_restamped_hung_master_is_stale_by_arrival():
    """A master whose driver re-stamps a hung sample is stale once no new seq has arrived for the
    timeout (the stamps alone look fresh): one master_stale warning, its pair holds."""
    b, runner, slaves, masters = _quick_bridge()
    s = _Stepper(b, runner)
    s.until(lambda: _following(b))
    s.step(3)
    _restamped(masters[0], s, s.k)
    n0 = len(b.events)
    s.step(6)
    ev = [e for e in b.events[n0:] if e.level is not Level.INFO]
    assert [(e.level, e.source, e.code) for e in ev] == [(Level.WARNING, masters[0].name, Code.MASTER_STALE)]
    assert b.pairs[0].why_unusable.startswith("stale (") and b.pairs[0].state is not TeleopState.FOLLOWING
    assert b.pairs[1].state is TeleopState.FOLLOWING and b.fault_reason is None


def _not_homed_until(slave, t):
    real = slave.on_read

    def read(now):
        snap = real(now)
        if now < t:
            snap.is_homed = False
        return snap

    slave.on_read = read


def test_enabling_holds_the_ready_slaves_waits_for_every_device_then_aligns():
    """ENABLING with slave 1 silent (no sample yet) for 10 ms, slave 0 not homed for 20 ms and
    master 1 silent for 30 ms: the bridge waits; a slave is never commanded before its first
    usable sample, and from then on it is commanded at exactly its measured position each cycle
    (held where it is, its heartbeat fed); once everything is ready, one
    `enabled` event, every pair ALIGNING with the desired pose at the held pose (forward
    kinematics of the measured joints) and a good QP step in that cycle; following starts no
    earlier than the next cycle."""
    b, runner, slaves, masters = _quick_bridge()
    t0 = runner.clock.now()
    _not_homed_until(slaves[0], t0 + 0.020)
    slaves[1].inject("stop", at=t0, duration=0.010)
    masters[1].inject("stop", at=t0, duration=0.030)
    s = _Stepper(b, runner)
    s.step(1)
    n0 = len(b.events)
    while b.state is TeleopState.ENABLING:
        assert s.k < 100
        snaps = [sl.read(runner.clock.now()) for sl in slaves]
        s.step(1)
        if b.state is TeleopState.ENABLING:
            for i, sl in enumerate(slaves):
                if i == 1 and s.times[-1] < t0 + 0.010:
                    assert not sl.commands  # no sample yet: nothing to hold it at
                    continue
                t_last, cmd = sl.commands[-1]
                assert t_last == s.times[-1]
                assert np.array_equal(cmd.position, sl.position) and not cmd.velocity.any()
    k_on = s.k - 1
    assert s.times[k_on] >= t0 + 0.030 and s.times[k_on - 1] < t0 + 0.030 + DT
    ev = b.events[n0:]
    assert [(e.level, e.source, e.code, e.message, e.cycle) for e in ev] == [
        (Level.INFO, "bridge", Code.ENABLED, "slaves enabled and homed; aligning", k_on)]
    assert all(pr.state is TeleopState.ALIGNING for pr in b.pairs)
    rec = b.recorder
    assert rec.qp_ok[rec.n - 1]
    for i, k in enumerate(b.kins):
        kk = k.clone()
        kk.update(snaps[i].position)
        assert np.allclose(b.t_d[i], kk.t, atol=1e-12) and np.allclose(b.r_d[i], kk.r, atol=1e-12)
    s.until(lambda: _following(b))
    follow = [e for e in b.events if e.code is Code.FOLLOWING]
    assert follow and min(e.cycle for e in follow) > k_on


def test_enable_timeout_fires_in_the_first_cycle_past_the_limit_and_names_each_waiting_device():
    """With slave 0 never homed, slave 1's driver re-stamping its first sample (hung: stale by
    arrival) and master 1 never sending, ENABLING ends in FAULT in the first
    cycle whose time since the enable request exceeds enable_timeout_s (set here to the exact
    difference of two cycle times, so the boundary is hit to the last bit and must not fire), with
    one event from the bridge naming every device that was not ready, and why, in order."""
    b, runner, slaves, masters = _quick_bridge()
    t0 = runner.clock.now()
    times = [t0 + DT]
    for _ in range(110):
        times.append(times[-1] + DT)   # the simulated clock's cycle times (checked below)
    b.params.enable_timeout_s = times[100] - times[0]
    _not_homed_until(slaves[0], math.inf)
    masters[1].inject("stop", at=t0)
    s = _Stepper(b, runner)
    _restamped(slaves[1], s, 0)
    s.step(1)
    s.until(lambda: b.state is not TeleopState.ENABLING, limit=120)
    assert s.times == times[:len(s.times)]
    faults = [e for e in b.events if e.level is Level.FAULT]
    assert len(faults) == 1
    e = faults[0]
    assert e.cycle == 101 and b.state is TeleopState.FAULT
    assert (e.source, e.code, e.message) == (
        "bridge", Code.ENABLE_TIMEOUT,
        f"not enabled after {b.params.enable_timeout_s:.1f} s: {slaves[0].name} (not homed), "
        f"{slaves[1].name} (stale ({(times[101] - times[0]) * 1e3:.1f} ms old)), {masters[1].name} (no data)")


def test_a_master_sample_the_cycle_record_cannot_take_is_a_fault_not_an_exception_out_of_the_loop():
    """Review hR: ``Bridge.update`` filled the cycle record outside its try: a master position
    of shape (3,) that numpy cannot convert to floats (here strings) faulted in the checks, then
    raised ValueError out of the loop from ``_fill_record``."""
    b, runner, slaves, masters = make()
    t_abs = runner.clock.now() + T0_RUN

    def garbage(real, now):
        snap = real(now)
        if now >= t_abs and snap.stamp > 0:
            snap.position = np.array(["a", "b", "c"])
        return snap

    _wrap_read(masters[0], garbage)
    runner.run(1.5)                      # must not raise
    assert b.state is TeleopState.FAULT
    assert not np.any(masters[0].applied_force)


@pytest.mark.parametrize("big", [1e300, 1e8, -11.0])
def test_a_master_position_beyond_10_m_is_a_fault_naming_it_not_an_exception(big):
    """A finite but absurd master position while following (1e300 used to overflow the mapping:
    an OverflowError in the cycle): one fault with the non-finite master's code and a message that
    says what was wrong; every slave holds."""
    b, runner, slaves, masters = _quick_bridge()
    st = _Stepper(b, runner)
    st.until(lambda: _following(b), 3000)

    def bad(snap, now):
        snap.position = snap.position + np.array([0.0, big, 0.0])
        return snap
    _wrap_master(masters[0], bad)
    st.step(5)
    faults = [e for e in b.events if e.level is Level.FAULT]
    assert b.state is TeleopState.FAULT and len(faults) == 1, [e.message for e in b.events[-4:]]
    assert faults[0].code is Code.MASTER_NON_FINITE and "beyond 10 m" in faults[0].message
    assert not any(e.code is Code.EXCEPTION for e in b.events)


@pytest.mark.parametrize("kind", ["slave", "master"])
def test_a_device_that_says_it_is_not_ready_keeps_the_bridge_enabling_with_its_reason(kind):
    """A driver's own verdict (``not_ready``, asked with the watchdog's timeout in seconds: a
    stream too slow for it, a CAN walk still going) holds ENABLING: one DEVICE_TOO_SLOW warning
    quoting it, no pair aligns; once the device is ready the bridge enables."""
    b, runner, slaves, masters = _quick_bridge()
    dev = slaves[0] if kind == "slave" else masters[0]
    cycles = b.params.slave_timeout_cycles if kind == "slave" else b.params.master_timeout_cycles
    ready = [False]
    dev.not_ready = lambda now, timeout_s: None if ready[0] else f"stream at 10 Hz, needs {1.0 / timeout_s:.0f} Hz"
    st = _Stepper(b, runner)
    st.step(50)
    assert b.state is TeleopState.ENABLING
    slow = [e for e in b.events if e.code is Code.DEVICE_TOO_SLOW]
    want = f"not following yet: stream at 10 Hz, needs {1.0 / (cycles * DT):.0f} Hz"
    assert len(slow) == 1 and slow[0].source == dev.name and slow[0].message == want, [e.message for e in slow]
    ready[0] = True
    st.until(lambda: b.state is not TeleopState.ENABLING, 50)
    assert all(pr.state in (TeleopState.ALIGNING, TeleopState.FOLLOWING) for pr in b.pairs)
