"""Real-time settings for the loop process: SCHED_FIFO, CPU affinity, mlockall, frozen gc,
and ``/dev/cpu_dma_latency`` held at 0.

``apply`` tries each requested item, logs one line for each that could not be applied (with the
OS error) and never raises; the returned ``AppliedRealtime`` records what took effect and undoes
it in ``restore``.

Linux scope: the scheduling policy and the affinity are per *thread*. They are set on the thread
that calls ``apply`` (and restored on that same thread); threads created afterwards inherit them,
so start helper threads (zenoh sessions, loggers) before ``apply`` if they must not run at FIFO
priority on the loop's CPU. mlockall and gc are process-wide. With gc disabled, reference cycles
are not collected until ``restore``: keep the hot path free of cycles.
"""
from __future__ import annotations

import ctypes
import gc
import logging
import os
import struct
import threading
from dataclasses import dataclass, field

from bridge.clock import load_libc

__all__ = ["RealtimeSettings", "AppliedRealtime", "apply", "fifo_permitted"]

_LOG = logging.getLogger("teleop_bridge.realtime")

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


@dataclass
class RealtimeSettings:
    """What to ask of the OS; ``None``/False leaves an item alone."""

    fifo_priority: int | None = None   # SCHED_FIFO priority (1..99), None = keep the policy
    cpu: int | None = None             # pin the loop thread to this CPU
    mlockall: bool = False             # lock current and future pages in RAM
    freeze_gc: bool = True             # gc.collect(); gc.freeze(); gc.disable()
    cpu_dma_latency: bool = False      # hold /dev/cpu_dma_latency open with 0 written

    @classmethod
    def recommended(cls) -> "RealtimeSettings":
        """SCHED_FIFO 80 on the last CPU, mlockall, gc frozen, /dev/cpu_dma_latency held at 0:
        what kept the 1 kHz loop at p99 lateness ~60 us on the 2-core lab VMs."""
        return cls(fifo_priority=80, cpu=(os.cpu_count() or 1) - 1, mlockall=True, freeze_gc=True,
                   cpu_dma_latency=True)


def _os_error(call: str) -> OSError:
    err = ctypes.get_errno()
    return OSError(err, f"{call}: {os.strerror(err)}")


@dataclass
class AppliedRealtime:
    """What ``apply`` changed, and how to undo it (``restore``; also a context manager)."""

    fifo_priority: int | None = None
    cpu: int | None = None
    mlockall: bool = False
    gc_frozen: bool = False
    cpu_dma_latency: bool = False
    failures: dict[str, str] = field(default_factory=dict)   # item -> error text
    # how to undo (set by apply)
    _tid: int = field(default=0, repr=False)
    _prev_policy: int | None = field(default=None, repr=False)
    _prev_param: object = field(default=None, repr=False)
    _prev_affinity: set[int] | None = field(default=None, repr=False)
    _gc_was_enabled: bool = field(default=True, repr=False)
    _dma_fd: int | None = field(default=None, repr=False)
    _log: logging.Logger = field(default=_LOG, repr=False)

    def as_dict(self) -> dict:
        """What took effect, e.g. ``{"fifo_priority": 80, "cpu": 1, "mlockall": True, ...}``."""
        return {
            "fifo_priority": self.fifo_priority,
            "cpu": self.cpu,
            "mlockall": self.mlockall,
            "gc_frozen": self.gc_frozen,
            "cpu_dma_latency": self.cpu_dma_latency,
        }

    def restore(self) -> None:
        """Undo every change that took effect; idempotent, never raises."""
        if self._dma_fd is not None:
            try:
                os.close(self._dma_fd)
            except OSError as exc:
                self._log.warning("realtime restore: closing %s failed: %s", _CPU_DMA_LATENCY, exc)
            self._dma_fd = None
            self.cpu_dma_latency = False
        if self.gc_frozen:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
            self.gc_frozen = False
        if self.mlockall:
            libc = load_libc()
            if libc is None or libc.munlockall() != 0:
                self._log.warning("realtime restore: munlockall failed: %s", _os_error("munlockall"))
            self.mlockall = False
        if self._prev_affinity is not None:
            try:
                os.sched_setaffinity(self._tid, self._prev_affinity)
            except OSError as exc:
                self._log.warning("realtime restore: affinity back to %s failed: %s",
                                  sorted(self._prev_affinity), exc)
            self._prev_affinity = None
            self.cpu = None
        if self._prev_policy is not None:
            try:
                os.sched_setscheduler(self._tid, self._prev_policy, self._prev_param)
            except OSError as exc:
                self._log.warning("realtime restore: scheduler back to policy %d failed: %s",
                                  self._prev_policy, exc)
            self._prev_policy = None
            self.fifo_priority = None

    def __enter__(self) -> AppliedRealtime:
        return self

    def __exit__(self, *exc_info) -> None:
        self.restore()


def apply(settings: RealtimeSettings, log: logging.Logger = _LOG) -> AppliedRealtime:
    """Apply ``settings`` to the calling thread/process as far as permitted; never raises."""
    tid = threading.get_native_id()
    done = AppliedRealtime(_tid=tid, _log=log)

    def failed(item: str, what: str, exc: BaseException) -> None:
        done.failures[item] = str(exc)
        log.warning("realtime: %s not applied: %s", what, exc)

    if settings.fifo_priority is not None:
        prio = int(settings.fifo_priority)
        try:
            prev_policy, prev_param = os.sched_getscheduler(tid), os.sched_getparam(tid)
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError, ValueError, OverflowError) as exc:
            failed("fifo_priority", f"SCHED_FIFO priority {prio}", exc)
        else:
            done.fifo_priority, done._prev_policy, done._prev_param = prio, prev_policy, prev_param

    if settings.cpu is not None:
        cpu = int(settings.cpu)
        try:
            prev_affinity = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {cpu})
        except (OSError, AttributeError, ValueError, OverflowError) as exc:
            failed("cpu", f"CPU affinity {{{cpu}}}", exc)
        else:
            done.cpu, done._prev_affinity = cpu, prev_affinity

    if settings.mlockall:
        libc = load_libc()
        if libc is None:
            failed("mlockall", "mlockall", OSError("libc not found"))
        elif libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            failed("mlockall", "mlockall(MCL_CURRENT|MCL_FUTURE)", _os_error("mlockall"))
        else:
            done.mlockall = True

    if settings.freeze_gc:
        done._gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        done.gc_frozen = True

    if settings.cpu_dma_latency:
        fd = None
        try:
            fd = os.open(_CPU_DMA_LATENCY, os.O_WRONLY)
            os.write(fd, struct.pack("=i", 0))   # the request holds while the fd stays open
        except OSError as exc:
            if fd is not None:
                os.close(fd)
            failed("cpu_dma_latency", f"{_CPU_DMA_LATENCY} = 0", exc)
        else:
            done._dma_fd, done.cpu_dma_latency = fd, True

    return done


def fifo_permitted() -> bool:
    """Whether this thread may switch to SCHED_FIFO (sets priority 1, then restores at once)."""
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(os.sched_get_priority_min(os.SCHED_FIFO)))
    except (OSError, AttributeError):
        return False
    try:
        os.sched_setscheduler(0, policy, param)
    except OSError as exc:
        _LOG.warning("realtime: could not restore scheduler policy %d after probe: %s", policy, exc)
    return True
