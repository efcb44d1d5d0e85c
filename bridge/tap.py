"""Cycle records for readers in other threads (telemetry, recording), handed over without locks.

The loop thread calls ``CycleTap.push(record)`` in its publish phase. Every ``every``-th cycle
the record is copied into the next slot of a preallocated ring (``CycleRecord.copy_from``: no
allocation, no encoding, no I/O, no lock, never blocks). Any number of reader threads each hold
a ``TapReader`` and take the records published since their last look, oldest first, copied into
their own preallocated record.

A slot is guarded like a seqlock: the writer marks it as being written (``-1``), copies, then
stamps it with the record's sequence number. A reader copies a slot and keeps the copy only if the
stamp was the expected sequence number both before and after the copy; otherwise the loop lapped
it (the reader was slower than ``slots`` published records) and the record is counted as missed.
This works under the GIL as well as without it: a reader never sees a half-written record as valid.
"""
from __future__ import annotations

import numpy as np

from .cycle import CycleRecord

__all__ = ["CycleTap", "TapReader"]


class CycleTap:
    """A ring of ``slots`` records of the bridge's shape, filled every ``every``-th cycle."""

    def __init__(self, template: CycleRecord, slots: int = 256, every: int = 1):
        if slots < 2:
            raise ValueError(f"a tap needs at least 2 slots, got {slots}")
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        shape = (template.q_cmd.size, template.t_d.shape[0], template.state.size, template.dist.size)
        self.slots = [CycleRecord(*shape) for _ in range(int(slots))]
        self.stamps = [-1] * len(self.slots)    # the sequence number a slot holds, -1: none / writing
        self.every = int(every)
        self.seq = 0                             # records published so far
        self._k = 0
        self.shape = shape

    def push(self, rec: CycleRecord) -> None:
        """The loop's side: publish ``rec`` if this is an ``every``-th cycle (O(size of a record))."""
        k = self._k
        self._k = k + 1
        if k % self.every:
            return
        seq = self.seq
        i = seq % len(self.slots)
        self.stamps[i] = -1
        self.slots[i].copy_from(rec)
        self.stamps[i] = seq
        self.seq = seq + 1

    def reader(self, from_start: bool = False) -> "TapReader":
        """A reader that starts with the next record published (or the oldest still in the ring)."""
        return TapReader(self, from_start)


class TapReader:
    """One thread's view of a tap. ``take()`` gives the records published since the last call
    (each in ``self.record``, valid until the next record is taken); ``missed`` counts the ones
    the loop overwrote before this reader got to them."""

    def __init__(self, tap: CycleTap, from_start: bool = False):
        self.tap = tap
        self.record = CycleRecord(*tap.shape)
        n = len(tap.slots)
        self.next = max(0, tap.seq - n + 1) if from_start else tap.seq
        self.missed = 0
        self.taken = 0

    def pending(self) -> int:
        return self.tap.seq - self.next

    def take(self, limit: int | None = None):
        """Yield this reader's record, filled with each new published record in turn."""
        tap, n = self.tap, len(self.tap.slots)
        done = 0
        while self.next < tap.seq and (limit is None or done < limit):
            seq = self.next
            head = tap.seq
            if head - seq >= n:               # lapped: skip to the oldest slot that can still be valid
                oldest = head - n + 1
                self.missed += oldest - seq
                self.next = oldest
                continue
            i = seq % n
            if tap.stamps[i] != seq:
                self.missed += 1
                self.next = seq + 1
                continue
            self.record.copy_from(tap.slots[i])
            if tap.stamps[i] != seq:          # overwritten while copying
                self.missed += 1
                self.next = seq + 1
                continue
            self.next = seq + 1
            self.taken += 1
            done += 1
            yield self.record

    def latest(self) -> CycleRecord | None:
        """The newest published record (older ones are skipped, not counted as missed), or None
        when nothing was published yet."""
        tap = self.tap
        for _ in range(4):                    # the loop lapped the slot while we copied: retry
            seq = tap.seq - 1
            if seq < 0:
                return None
            i = seq % len(tap.slots)
            if tap.stamps[i] != seq:
                continue
            self.record.copy_from(tap.slots[i])
            if tap.stamps[i] == seq:
                self.next = max(self.next, seq + 1)
                return self.record
        return None


def as_arrays(rec: CycleRecord) -> dict[str, np.ndarray]:
    """The record's arrays by name (views, for consumers that encode them)."""
    from .cycle import ARRAYS

    return {name: getattr(rec, name) for name in ARRAYS}
