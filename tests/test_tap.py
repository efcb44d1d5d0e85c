"""bridge.tap: records handed from the loop to reader threads, in order, never torn."""
import sys
import threading

import numpy as np
import pytest

from bridge.cycle import ARRAYS, CycleRecord
from bridge.tap import CycleTap


def _rec(k: int) -> CycleRecord:
    r = CycleRecord(n_joints=7, n_robots=2, n_pairs=2, n_rows=5)
    _fill(r, k)
    return r


def _fill(r: CycleRecord, k: int) -> None:
    r.t, r.cycle = k * 1e-3, k
    for name in ARRAYS:
        getattr(r, name)[...] = k % 100 if name == "state" else k


def _consistent(r: CycleRecord) -> bool:
    return all(np.all(getattr(r, n) == (r.cycle % 100 if n == "state" else r.cycle)) for n in ARRAYS)


def test_readers_get_every_record_in_order_and_their_own_copy():
    src = _rec(0)
    tap = CycleTap(src, slots=8)
    a, b = tap.reader(), tap.reader()
    for k in range(5):
        _fill(src, k)
        tap.push(src)
    got = [r.cycle for r in a.take()]
    assert got == [0, 1, 2, 3, 4]
    assert a.pending() == 0 and list(a.take()) == []
    rec = next(iter(b.take(limit=1)))
    assert rec.cycle == 0 and rec is not tap.slots[0] and rec is b.record
    rec.q_cmd[:] = -1.0                       # a reader's copy is its own
    assert tap.slots[0].q_cmd[0] == 0.0
    assert [r.cycle for r in b.take()] == [1, 2, 3, 4]


def test_every_nth_cycle_and_dist_carried():
    src = _rec(0)
    tap = CycleTap(src, slots=8, every=3)
    rd = tap.reader()
    for k in range(10):
        _fill(src, k)
        tap.push(src)
    out = [(r.cycle, r.dist.copy()) for r in rd.take()]
    assert [c for c, _ in out] == [0, 3, 6, 9]
    assert np.array_equal(out[-1][1], np.full(5, 9.0))


def test_a_slow_reader_counts_what_it_missed_and_resumes_at_the_oldest():
    src = _rec(0)
    tap = CycleTap(src, slots=4)
    rd = tap.reader()
    for k in range(11):
        _fill(src, k)
        tap.push(src)
    got = [r.cycle for r in rd.take()]
    assert got == [8, 9, 10]                  # the ring holds 4; the oldest (7) may be half-written
    assert rd.missed == 8 and rd.taken == 3
    late = tap.reader(from_start=True)
    assert [r.cycle for r in late.take()] == [8, 9, 10]
    assert tap.reader().latest() is not None and tap.reader().latest().cycle == 10
    assert CycleTap(src).reader().latest() is None


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        CycleTap(_rec(0), slots=1)
    with pytest.raises(ValueError):
        CycleTap(_rec(0), every=0)


def test_a_record_being_overwritten_is_never_taken():
    """The seqlock check: a slot stamped -1 (the loop is writing it) or with another sequence
    number is skipped and counted, not read."""
    src = _rec(0)
    tap = CycleTap(src, slots=4)
    rd = tap.reader()
    tap.push(src)
    tap.stamps[0] = -1                        # as if the loop were writing slot 0 right now
    assert list(rd.take()) == [] and rd.missed == 1


def test_no_torn_record_under_thread_switches():
    """A writer thread and a reader thread with the GIL switched every microsecond: every record
    the reader keeps has all of its arrays from one cycle, and the sequence only moves forward."""
    src = _rec(0)
    tap = CycleTap(src, slots=4)
    rd = tap.reader()
    n = 20_000
    done = threading.Event()
    bad, seen = [], []

    def reader():
        while not done.is_set() or rd.pending():
            for r in rd.take():
                if not _consistent(r):
                    bad.append(r.cycle)
                seen.append(r.cycle)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    th = threading.Thread(target=reader)
    th.start()
    try:
        for k in range(n):
            _fill(src, k)
            tap.push(src)
    finally:
        done.set()
        th.join(30)
        sys.setswitchinterval(old)
    assert not bad
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert seen and seen[-1] == n - 1
    assert len(seen) + rd.missed == n


def test_event_log_hands_each_event_to_every_sink_and_survives_a_raising_one():
    from bridge.events import Code, EventLog, Level

    got_a, got_b = [], []
    log = EventLog(got_a.append, coalesce_s=0.0)
    log.add_sink(lambda ev: (_ for _ in ()).throw(RuntimeError("sink broke")))
    log.add_sink(got_b.append)
    log.emit(1.0, 1, Level.INFO, "bridge", Code.SHUTDOWN, "x")
    log.emit(2.0, 2, Level.FAULT, "PSM1", Code.SHUTDOWN, "y")
    assert [e.message for e in got_a] == ["x", "y"] == [e.message for e in got_b]
