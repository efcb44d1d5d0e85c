"""Regression tests for the runtime safety review (issue 9): master jumps, failing writes,
stale-but-fresh data, events that flood, and messages that say what happened.

Each test runs the bridge on mock devices in simulated time (see tests/test_bridge.py: `make`).
"""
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


@pytest.mark.parametrize("step_m", [1.0, 1e8, 0.02])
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
