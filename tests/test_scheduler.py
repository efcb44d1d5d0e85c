"""Scheduler, CycleStats, clocks and real-time settings."""
from __future__ import annotations

import gc
import math
import os

import numpy as np
import pytest

from bridge.clock import RealClock, SimClock
from bridge.realtime import AppliedRealtime, RealtimeSettings, apply, fifo_permitted
from bridge.scheduler import CONTROL_PHASES, PHASES, CycleStats, Scheduler

P = 0.001


def recorder(clock, actions=None):
    """A step that logs (k, now) and runs ``actions[cycle_index](clock)`` when given."""
    log: list[tuple[int, float]] = []

    def step(k, now):
        if actions and len(log) in actions:
            actions[len(log)](clock)
        log.append((k, now))

    return step, log


# -- clocks -------------------------------------------------------------------------------------

def test_sim_clock_jumps_and_consumes():
    c = SimClock(start=5.0)
    assert c.simulated and c.now() == 5.0
    c.sleep_until(4.0)
    assert c.now() == 5.0            # past deadline: no change
    c.sleep_until(6.5)
    assert c.now() == 6.5
    c.consume(0.25)
    assert c.now() == 6.75


def test_real_clock_sleep_until_absolute():
    c = RealClock()
    assert not c.simulated and c.uses_clock_nanosleep
    t = c.now() + 0.002
    c.sleep_until(t)
    assert c.now() >= t
    before = c.now()
    c.sleep_until(before - 1.0)      # in the past: returns at once
    assert c.now() - before < 0.05


def test_real_clock_fallback_without_clock_nanosleep():
    c = RealClock()
    c._nanosleep = None              # as on a libc without clock_nanosleep
    t = c.now() + 0.002
    c.sleep_until(t)
    assert c.now() >= t


# -- scheduler on SimClock ----------------------------------------------------------------------

def test_exact_deadlines_on_grid():
    clock = SimClock(start=2.0)
    step, log = recorder(clock)
    stats = Scheduler(clock, period_s=P).run(step, cycles=50)
    assert [k for k, _ in log] == list(range(50))
    assert [now for _, now in log] == [2.0 + k * P for k in range(50)]
    s = stats.summary()
    assert (s["cycles"], s["overruns"], s["skipped_slots"]) == (50, 0, 0)
    assert s["lateness_us"] == {"median": 0.0, "p99": 0.0, "max": 0.0}
    np.testing.assert_array_equal(stats.samples()["slot"], np.arange(50))


def test_overrun_skips_missed_slots_and_realigns():
    clock = SimClock()
    step, log = recorder(clock, {3: lambda c: c.consume(2.5 * P)})
    stats = Scheduler(clock, period_s=P).run(step, cycles=8)
    # cycle 3 runs slot 3 and ends at 5.5 periods: slots 4 and 5 are missed, slot 6 is next
    assert [k for k, _ in log] == [0, 1, 2, 3, 6, 7, 8, 9]
    assert log[4][1] == 6 * P        # next wake on the grid
    assert (stats.overruns, stats.skipped_slots, stats.max_consecutive_overruns) == (1, 2, 1)
    assert stats.summary()["lateness_us"]["max"] == 0.0


def test_step_ending_exactly_on_next_deadline_is_not_an_overrun():
    clock = SimClock()
    step, log = recorder(clock, {0: lambda c: c.consume(P), 1: lambda c: c.consume(2 * P)})
    stats = Scheduler(clock, period_s=P).run(step, cycles=3)
    # cycle 0 ends exactly at slot 1: on time. Cycle 1 ends at slot 3: overrun, slot 2 skipped,
    # slot 3 has not passed (it is now) so it runs at once.
    assert [k for k, _ in log] == [0, 1, 3]
    assert (stats.overruns, stats.skipped_slots) == (1, 1)


def test_storm_callback_once_per_storm():
    clock = SimClock()
    slow = {i: (lambda c: c.consume(1.5 * P)) for i in [*range(0, 12), *range(15, 18), *range(20, 25)]}
    step, _ = recorder(clock, slow)
    sched = Scheduler(clock, period_s=P, overrun_fault_count=4)
    calls: list[int] = []
    sched.on_overrun_storm = calls.append
    stats = sched.run(step, cycles=30)
    # storms: 12 in a row (fires once), 3 in a row (no), 5 in a row (fires once)
    assert calls == [4, 4]
    assert stats.storms == 2
    assert stats.overruns == 12 + 3 + 5
    assert stats.max_consecutive_overruns == 12
    assert stats.skipped_slots == stats.overruns   # 1.5 periods: one slot lost each time


def test_storm_disabled():
    clock = SimClock()
    step, _ = recorder(clock, {i: (lambda c: c.consume(3 * P)) for i in range(20)})
    sched = Scheduler(clock, period_s=P, overrun_fault_count=None)
    sched.on_overrun_storm = lambda n: pytest.fail("storm handler called")
    assert sched.run(step, cycles=20).overruns == 20


def test_stop_conditions():
    clock = SimClock()
    sched = Scheduler(clock, period_s=P)

    stats = sched.run(lambda k, now: None, duration=0.3)
    assert stats.cycles == 300
    assert clock.now() == pytest.approx(sched.t0 + 299 * P)

    stats = sched.run(lambda k, now: k < 9)              # False at k == 9 stops after that cycle
    assert stats.cycles == 10

    n = {"calls": 0}

    def should_stop():
        n["calls"] += 1
        return n["calls"] > 7

    assert sched.run(lambda k, now: None, should_stop=should_stop).cycles == 7
    assert sched.run(lambda k, now: None, cycles=0).cycles == 0
    assert sched.run(lambda k, now: None, duration=0.0).cycles == 0

    # duration counts clock time: skipped slots use it up
    step, _ = recorder(clock, {0: lambda c: c.consume(4.5 * P)})
    stats = sched.run(step, duration=10 * P)
    assert stats.cycles == 10 - 4 and stats.skipped_slots == 4


def test_fresh_stats_per_run_and_laps_from_step():
    clock = SimClock()
    sched = Scheduler(clock, period_s=P, stats_capacity=64)
    first = sched.stats

    def step(k, now):
        for name in PHASES:
            sched.stats.lap(name)

    a = sched.run(step, cycles=5)
    assert a is first
    b = sched.run(step, cycles=3)
    assert b is sched.stats and b is not a and (a.cycles, b.cycles) == (5, 3)
    for name in PHASES:
        assert (b.samples()[name] >= 0).all()
        assert b.summary()["phases_us"][name]["max"] is not None


# -- CycleStats ---------------------------------------------------------------------------------

class FakeTimer:
    """perf_counter_ns stand-in returning scripted values."""

    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


def feed(stats: CycleStats, timer: FakeTimer, lateness_ns, phase_ns, start_slot=0):
    """Drive begin/lap/end with known numbers; phase_ns[c][p] = duration of phase p in cycle c."""
    for c, (late, phases) in enumerate(zip(lateness_ns, phase_ns)):
        deadline = 1.0 + (start_slot + c) * P
        stats.begin(deadline + late * 1e-9, deadline, start_slot + c)
        for p, d in enumerate(phases):
            timer.t += int(d)
            stats.lap(PHASES[p])
        timer.t += 100                      # time after the last lap still counts in total
        stats.end()


def expected(x_ns):
    us = np.asarray(x_ns, dtype=float) / 1e3
    return {"median": np.median(us), "p99": np.percentile(us, 99), "max": us.max()}


def assert_stats_close(got, want):
    assert set(got) == {"median", "p99", "max"}
    for key in got:
        assert got[key] == pytest.approx(want[key], rel=1e-12, abs=1e-9)


def test_summary_empty_is_none_not_nan():
    s = CycleStats(10).summary()
    assert (s["cycles"], s["overruns"], s["skipped_slots"]) == (0, 0, 0)
    assert s["lateness_us"] == {"median": None, "p99": None, "max": None}
    assert set(s["phases_us"]) == {*PHASES, "control", "total"}
    for v in s["phases_us"].values():
        assert v == {"median": None, "p99": None, "max": None}


def test_summary_matches_numpy():
    rng = np.random.default_rng(7)
    n = 257
    late = rng.integers(0, 500_000, n)
    phases = rng.integers(1_000, 90_000, (n, len(PHASES)))
    timer = FakeTimer()
    stats = CycleStats(1000, timer=timer)
    feed(stats, timer, late, phases)
    s = stats.summary()
    assert s["cycles"] == n
    assert_stats_close(s["lateness_us"], expected(late))
    for p, name in enumerate(PHASES):
        assert_stats_close(s["phases_us"][name], expected(phases[:, p]))
    assert_stats_close(s["phases_us"]["total"], expected(phases.sum(axis=1) + 100))
    rows = [PHASES.index(name) for name in CONTROL_PHASES]   # the bridge's update, summed per cycle
    assert_stats_close(s["phases_us"]["control"], expected(phases[:, rows].sum(axis=1)))
    assert not any(math.isnan(v) for v in s["lateness_us"].values())


def test_unlapped_phase_left_out():
    timer = FakeTimer()
    stats = CycleStats(8, timer=timer)
    feed(stats, timer, [0, 0, 0], [[10_000, 20_000], [30_000], [50_000, 60_000]])
    s = stats.summary()["phases_us"]
    assert_stats_close(s["read"], expected([10_000, 30_000, 50_000]))
    assert_stats_close(s["check"], expected([20_000, 60_000]))
    # control sums the update's laps of a cycle; a cycle with none of them is left out
    assert_stats_close(s["control"], expected([20_000, 60_000]))
    assert s["write"]["median"] is None and s["solve"]["median"] is None


def test_ring_wraps_keeping_last_capacity_cycles():
    cap, n = 16, 41
    late = np.arange(n) * 1_000
    phases = np.tile(np.arange(1, len(PHASES) + 1) * 1_000, (n, 1)) + np.arange(n)[:, None]
    timer = FakeTimer()
    stats = CycleStats(cap, timer=timer)
    feed(stats, timer, late, phases)
    stats.note_overrun(3)
    s = stats.summary()
    assert (s["cycles"], s["overruns"], s["skipped_slots"]) == (n, 1, 3)   # counters over all
    assert stats.held == cap
    assert_stats_close(s["lateness_us"], expected(late[-cap:]))
    assert_stats_close(s["phases_us"]["check"], expected(phases[-cap:, 1]))
    assert_stats_close(s["phases_us"]["control"], expected(phases[-cap:, 1:6].sum(axis=1)))
    got = stats.samples()
    np.testing.assert_array_equal(got["slot"], np.arange(n - cap, n))        # oldest first
    np.testing.assert_array_equal(got["lateness_ns"], late[-cap:])
    assert np.all(np.diff(got["deadline"]) > 0)


# -- RealClock run ------------------------------------------------------------------------------

def test_real_clock_short_run_sane():
    clock = RealClock()
    sched = Scheduler(clock, period_s=P, overrun_fault_count=None)
    seen: list[float] = []

    def step(k, now):
        seen.append(now)
        sched.stats.lap(PHASES[0])

    stats = sched.run(step, cycles=300)
    assert stats.cycles == 300
    smp = stats.samples()
    assert np.all(np.diff(smp["slot"]) >= 1)
    assert np.all(np.diff(smp["deadline"]) > 0)
    assert np.all(np.diff(seen) > 0)
    assert np.all(smp["lateness_ns"] >= 0)
    # every wake is at or after its deadline, and deadlines sit on the grid
    np.testing.assert_allclose(smp["deadline"], sched.t0 + smp["slot"] * P, rtol=0, atol=1e-9)
    assert np.all(np.asarray(seen) >= smp["deadline"])
    assert stats.skipped_slots == smp["slot"][-1] - 299
    s = stats.summary()
    assert s["lateness_us"]["median"] >= 0 and s["phases_us"]["read"]["max"] is not None


# -- real-time settings -------------------------------------------------------------------------

def test_apply_default_settings_and_restore_gc():
    was_enabled, frozen_before = gc.isenabled(), gc.get_freeze_count()
    applied = apply(RealtimeSettings())
    try:
        assert isinstance(applied, AppliedRealtime)
        assert applied.as_dict() == {"fifo_priority": None, "cpu": None, "mlockall": False,
                                     "gc_frozen": True, "cpu_dma_latency": False}
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    finally:
        applied.restore()
    assert gc.isenabled() == was_enabled
    assert gc.get_freeze_count() <= frozen_before
    assert applied.as_dict()["gc_frozen"] is False
    applied.restore()                        # idempotent


def test_apply_nothing_is_a_no_op():
    with apply(RealtimeSettings(freeze_gc=False)) as applied:
        assert not any(applied.as_dict().values())
        assert gc.isenabled()


def test_apply_reports_failures_without_raising(caplog):
    with caplog.at_level("WARNING", logger="teleop_bridge.realtime"):
        with apply(RealtimeSettings(fifo_priority=1000, cpu=10_000, freeze_gc=False)) as applied:
            assert applied.fifo_priority is None and applied.cpu is None
            assert set(applied.failures) == {"fifo_priority", "cpu"}
    lines = [r.getMessage() for r in caplog.records]
    assert any("SCHED_FIFO" in m for m in lines) and any("affinity" in m for m in lines)


def test_fifo_and_affinity_applied_and_restored():
    if not fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted for this user")
    policy_before = os.sched_getscheduler(0)
    affinity_before = os.sched_getaffinity(0)
    cpu = max(affinity_before)
    with apply(RealtimeSettings(fifo_priority=10, cpu=cpu, freeze_gc=False)) as applied:
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 10
        assert os.sched_getaffinity(0) == {cpu}
        assert applied.as_dict()["fifo_priority"] == 10 and applied.as_dict()["cpu"] == cpu
    assert os.sched_getscheduler(0) == policy_before == os.SCHED_OTHER
    assert os.sched_getaffinity(0) == affinity_before
