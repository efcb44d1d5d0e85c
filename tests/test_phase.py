"""bridge/phase.py (the loop's phase locked to a master's stream) and the scheduler's deadline
shift: convergence against a simulated stream, the slew bound, the wrap of the age, the dead
band, and the workcell rules of [loop] align_to."""
import math
import random

import pytest

from bridge import workcell as W
from bridge.clock import SimClock
from bridge.phase import PhaseLock
from bridge.scheduler import Scheduler
from conftest import CONFIGS

T = 0.001


def _simulate(lock, arrival_phase, read_phase, cycles, jitter=30e-6, transport=150e-6, seed=1):
    """A stream stamped at arrival_phase + n T, arriving ``transport`` (+ jitter) later; the loop
    reads at read_phase + k T (moved by lock.shift() after each cycle). Returns the per-cycle
    shifts and the ages of the new samples taken."""
    rng = random.Random(seed)
    shifts, ages, last = [], [], None
    for k in range(cycles):
        t_read = read_phase + k * T
        # the newest sample that has arrived by t_read
        n = math.floor((t_read - arrival_phase - transport - jitter * rng.random()) / T)
        if n != last:
            last = n
            age = t_read - (arrival_phase + n * T)
            ages.append(age)
            lock.observe(age)
        d = lock.shift()
        shifts.append(d)
        read_phase += d
    return shifts, ages


@pytest.mark.parametrize("start", [0.0, 0.1e-3, 0.3e-3, 0.55e-3, 0.8e-3, 0.99e-3])
def test_the_read_settles_at_the_target_age_from_any_phase_by_bounded_steps(start):
    lock = PhaseLock(T, 0.4e-3)
    shifts, ages = _simulate(lock, arrival_phase=0.0, read_phase=start, cycles=3000)
    assert max(abs(d) for d in shifts) <= 0.02 * T + 1e-15            # never more than 2 % a cycle
    tail = ages[-300:]
    assert all(abs(a - 0.4e-3) <= 0.05e-3 + 30e-6 for a in tail), (start, tail[:5], lock.summary())
    # the shorter way round: never more than half a period in all
    assert abs(lock.shifted_s) <= 0.5 * T + 1e-12


def test_inside_the_dead_band_nothing_moves():
    lock = PhaseLock(T, 0.4e-3)
    # reads 0.42 ms after each stamp: 20 us from the target, inside the 50 us band
    shifts, _ = _simulate(lock, arrival_phase=0.0, read_phase=0.42e-3, cycles=2000, jitter=0.0, transport=0.0)
    assert all(d == 0.0 for d in shifts) and lock.adjustments == 0 and lock.age_s == pytest.approx(0.42e-3)


def test_ages_around_the_wrap_are_averaged_on_the_circle():
    """Reads right at the arrival: half the samples are seen at once (age ~0), half one period
    later (age ~T). The plain mean would say T/2 and move the wrong way; the circular mean says
    ~0 and moves the read later by ~0.4 ms."""
    lock = PhaseLock(T, 0.4e-3, window=8)
    for a in [0.01e-3, 0.99e-3] * 4:
        lock.observe(a)
    assert lock.age_s == pytest.approx(0.0, abs=1e-9) or lock.age_s == pytest.approx(T, abs=1e-9)
    assert lock.remaining == pytest.approx(0.4e-3, abs=1e-9)


def test_ages_during_a_slew_and_nonsense_ages_are_not_used():
    lock = PhaseLock(T, 0.4e-3, window=8)
    for _ in range(8):
        lock.observe(0.9e-3)
    assert lock.remaining == pytest.approx(-0.5e-3 + 0.0, abs=1e-9) or lock.remaining == pytest.approx(0.5e-3)
    r = lock.remaining
    for _ in range(100):
        lock.observe(0.1e-3)          # ignored while moving
    assert lock.remaining == r and lock.adjustments == 1
    lock.observe(-1.0)
    lock.observe(1.0)                 # 1 s: a clock problem
    assert lock.ignored == 0          # (still moving: not even looked at)
    while lock.remaining:
        lock.shift()
    lock.observe(-1.0)
    lock.observe(1.0)
    assert lock.ignored == 2


@pytest.mark.parametrize("kw", [dict(period_s=0.0, target_age_s=1e-4), dict(period_s=T, target_age_s=T),
                                dict(period_s=T, target_age_s=0.0), dict(period_s=T, target_age_s=1e-4, window=4),
                                dict(period_s=T, target_age_s=1e-4, max_slew_s=0.2 * T)])
def test_bad_settings_are_refused(kw):
    with pytest.raises(ValueError):
        PhaseLock(**kw)


def test_the_scheduler_moves_later_deadlines_by_the_shift_bounded_to_10_percent():
    clock = SimClock(0.0)
    sched = Scheduler(clock, T, None)
    plan = [0.05e-3] * 4 + [-0.05e-3] * 2 + [5e-3] + [math.nan] + [0.0] * 3
    sched.phase_shift = lambda: plan.pop(0) if plan else 0.0
    times = []
    sched.run(lambda k, now: times.append(now) or True, cycles=11)
    gaps = [round((b - a) * 1e6, 3) for a, b in zip(times, times[1:])]
    assert gaps == [1050.0] * 4 + [950.0] * 2 + [1100.0] + [1000.0] * 3
    assert sched.stats.overruns == 0


def _zenoh_data():
    data = W.read_toml(CONFIGS / "dvrk-zenoh.toml")
    data["loop"]["align_to"] = "MTML"
    data["zenoh"]["clocks_synchronized"] = True
    return data


def test_align_to_is_accepted_for_a_crtk_master_with_synchronised_clocks():
    wc = W.parse(_zenoh_data(), "x.toml", base_dir=CONFIGS)
    assert wc.loop.align_to == "MTML" and wc.loop.align_age_s == 0.0007


@pytest.mark.parametrize("change, message", [
    ({"loop.align_to": "MTMX"}, "no master 'MTMX'"),
    ({"zenoh.clocks_synchronized": False}, "needs [zenoh] clocks_synchronized = true"),
    ({"loop.align_age_s": 0.002}, "expected less than the period"),
])
def test_align_to_rules(change, message):
    data = _zenoh_data()
    for key, v in change.items():
        sec, name = key.split(".")
        data[sec][name] = v
    with pytest.raises(W.ConfigError) as info:
        W.parse(data, "x.toml", base_dir=CONFIGS)
    assert any(message in e.message for e in info.value.errors), [e.message for e in info.value.errors]


def test_align_to_a_simulated_master_is_refused():
    data = W.read_toml(CONFIGS / "dvrk-priority.toml")
    data.setdefault("loop", {})["align_to"] = data["masters"][0]["name"]
    with pytest.raises(W.ConfigError) as info:
        W.parse(data, "x.toml", base_dir=CONFIGS)
    assert any("only a crtk_zenoh master's samples carry the stamp" in e.message for e in info.value.errors)


def test_the_runner_feeds_the_lock_with_each_new_samples_age_and_the_deadlines_move():
    """The runner's wiring: the aligned master's new samples (by seq) are aged against the wall
    clock when the cycle's read began, and the lock's shifts move the scheduler's deadlines.
    The master here stamps every sample 0.9 ms before it is read, so the lock keeps asking for
    earlier reads (a real stream would then be read 0.5 ms sooner after its arrivals)."""
    import time

    from bridge.runtime import LoopConfig, Runner
    from test_bridge import DT, make

    b, _, slaves, masters = make(duration=1.0)
    m = masters[0]
    real_read = m.on_read

    def read(now):
        s = real_read(now)
        s.source_stamp = time.time() - 0.9e-3
        return s
    m.on_read = read
    runner = Runner(b, LoopConfig(period_s=DT, simulated=True, align_to=m.name), b.slaves[0].clock)
    stats = runner.run(1.0)
    lock = runner.phase_lock
    assert lock.adjustments >= 2 and lock.age_s == pytest.approx(0.9e-3, abs=0.05e-3), lock.summary()
    assert lock.shifted_s < -0.4e-3                           # earlier and earlier
    assert stats.cycles >= 1000 and runner.telemetry()["loop"]["phase_lock"]["adjustments"] == lock.adjustments

def _run_against(master_hz, T=0.001, latency=0.00015, cycles=100_000):
    lock = PhaseLock(T, 0.0004)
    t0, seen = 0.0003, -1
    Tm = 1.0 / master_hz
    for k in range(cycles):
        r = t0 + k * T
        n = math.floor((r - latency) / Tm)       # the newest sample delivered by this read
        if n > seen:
            seen = n
            lock.observe(r - n * Tm)
        t0 += lock.shift()
    return lock


def test_a_master_whose_rate_is_not_the_loops_does_not_keep_the_loop_moving():
    """Review F6: a 700 Hz master (a haptic device at its own rate) and a 1 kHz loop: the ages of
    new samples are spread over the whole period whatever the loop's phase, so there is no phase
    to lock to (the circular mean's resultant is near 0). The lock used to decide a correction in
    most windows and slew the loop by up to half a period each time, for ever; it now leaves such
    a stream alone and counts the windows."""
    lock = _run_against(700.0)
    windows = 100_000 * 0.7 / lock.window
    assert lock.unlocked_windows > 0.9 * windows and lock.summary()["unlocked_windows"] == lock.unlocked_windows
    assert lock.adjustments < 0.1 * windows, \
        f"{lock.adjustments} corrections in {windows:.0f} windows, the loop moved {lock.shifted_s * 1e3:.1f} ms in 100 s"


def test_a_master_at_the_loops_rate_locks_once():
    lock = _run_against(1000.0)
    assert lock.adjustments <= 1 and abs(lock.age_s - 0.0004) < 0.05e-3
