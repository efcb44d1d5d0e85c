"""Clocks the loop runs on: a real monotonic clock with absolute deadlines, and a simulated one.

Both expose the same small interface (``Clock``), so the scheduler, the bridge and the mock
devices run the same code in the service and in tests. Times are seconds (float).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import functools
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "RealClock", "SimClock", "load_libc"]

_CLOCK_MONOTONIC = time.CLOCK_MONOTONIC   # 1 on Linux
_TIMER_ABSTIME = 1                        # <time.h>, Linux


@runtime_checkable
class Clock(Protocol):
    """What the loop needs from a clock."""

    simulated: bool

    def now(self) -> float:
        """Current time, seconds."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return once ``now() >= t`` (immediately if t is already past)."""
        ...

    def consume(self, dt: float) -> None:
        """Spend ``dt`` seconds (a mock device simulating a slow read)."""
        ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


@functools.cache
def load_libc() -> ctypes.CDLL | None:
    """The C library through ctypes (errno kept), or None where it cannot be loaded."""
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


def _load_clock_nanosleep():
    """libc ``clock_nanosleep`` through ctypes, or None where it is unavailable."""
    try:
        fn = load_libc().clock_nanosleep
    except AttributeError:            # no libc, or no clock_nanosleep in it
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
    fn.restype = ctypes.c_int
    return fn


class RealClock:
    """CLOCK_MONOTONIC; ``sleep_until`` sleeps to an absolute deadline (no drift).

    ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` is called through ctypes, which releases
    the GIL while sleeping, so other Python threads (zenoh callbacks) run meanwhile. Falls back
    to ``time.sleep`` on the remaining time where libc has no ``clock_nanosleep``.
    """

    simulated = False

    def __init__(self) -> None:
        self._nanosleep = _load_clock_nanosleep()
        self._ts = _Timespec()                 # reused: no allocation per sleep
        self._ts_ref = ctypes.byref(self._ts)

    @property
    def uses_clock_nanosleep(self) -> bool:
        """True when absolute sleeps go through libc ``clock_nanosleep``."""
        return self._nanosleep is not None

    def now(self) -> float:
        """Seconds on CLOCK_MONOTONIC."""
        return time.clock_gettime(_CLOCK_MONOTONIC)

    def sleep_until(self, t: float) -> None:
        """Sleep until CLOCK_MONOTONIC reaches ``t`` (absolute); retries on EINTR."""
        fn = self._nanosleep
        if fn is None:
            while (remaining := t - self.now()) > 0.0:
                time.sleep(remaining)
            return
        ns = int(t * 1e9)
        if ns <= 0:
            return
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(ns, 1_000_000_000)
        while True:
            rc = fn(_CLOCK_MONOTONIC, _TIMER_ABSTIME, self._ts_ref, None)
            if rc != errno.EINTR:   # 0 = reached; other errors (EINVAL) cannot be helped by retrying
                return

    def consume(self, dt: float) -> None:
        """Spend ``dt`` seconds of real time (sleeps)."""
        if dt > 0.0:
            time.sleep(dt)

    def __repr__(self) -> str:
        return f"RealClock(clock_nanosleep={self.uses_clock_nanosleep})"


class SimClock:
    """Deterministic simulated time: sleeping jumps forward instantly, ``consume`` adds work time."""

    simulated = True

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)

    def now(self) -> float:
        """Current simulated time, seconds."""
        return self._now

    def sleep_until(self, t: float) -> None:
        """Jump to ``t`` if it is in the future; otherwise return at once."""
        if t > self._now:
            self._now = t

    def consume(self, dt: float) -> None:
        """Advance time by ``dt`` (a slow device read costs simulated time)."""
        if dt > 0.0:
            self._now += dt

    def __repr__(self) -> str:
        return f"SimClock(now={self._now!r})"
