"""Events: the names, levels and records of everything the operator must know.

Every event code the bridge emits is a member of ``Code`` (one place to look them up; the values
are the strings written to ``events.jsonl`` and the summary). A fault event carries the last few
cycle records (like libfranka's control-exception log), so what led up to it can be read back.
"""
from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field
from typing import Callable


class Level(str, enum.Enum):
    """How much an event matters: ``fault`` always comes with the safe state."""

    INFO = "info"
    WARNING = "warning"
    FAULT = "fault"


class Code(str, enum.Enum):
    """Machine-readable event codes (``Event.code``)."""

    # lifecycle and operator requests
    DEVICE_START = "device_start"
    STARTUP = "startup"
    ENABLING = "enabling"
    ENABLED = "enabled"
    DISABLED = "disabled"
    ENABLE_TIMEOUT = "enable_timeout"
    START_IN_FIXTURE = "start_in_fixture"   # a robot already inside a restricted zone / outside a safe one
    STATE_COMMAND = "state_command"
    STOP_REQUESTED = "stop_requested"   # the run was asked to stop (SIGTERM, SIGINT)
    SERVICE = "service"                 # the service: serving, ready (sd_notify), its outputs
    OPERATOR_COMMAND = "operator_command"   # an operator asked to enable or disable (who, how)
    SHUTDOWN = "shutdown"               # the last event of a run: devices shut down
    # per-pair state changes (the value is the state's name in lower case)
    ALIGNING = "aligning"
    FOLLOWING = "following"
    CLUTCHED = "clutched"
    # slave watchdogs (each a FAULT)
    SLAVE_NO_DATA = "slave_no_data"
    SLAVE_STALE = "slave_stale"
    SLAVE_FAULT = "slave_fault"
    SLAVE_NOT_ENABLED = "slave_not_enabled"
    SLAVE_NON_FINITE = "slave_non_finite"
    SLAVE_SHAPE = "slave_shape"
    SLAVE_STAMP_FUTURE = "slave_stamp_future"
    SLAVE_WRITE_FAILED = "slave_write_failed"
    TRACKING_ERROR = "tracking_error"
    # master watchdogs
    MASTER_NON_FINITE = "master_non_finite"
    MASTER_FAULT = "master_fault"
    MASTER_STALE = "master_stale"
    MASTER_NOT_ENABLED = "master_not_enabled"
    MASTER_FRESH = "master_fresh"
    MASTER_JUMP = "master_jump"
    MASTER_STAMP_FUTURE = "master_stamp_future"
    MASTER_WRITE_FAILED = "master_write_failed"
    # controller and loop
    QP_FAILURES = "qp_failures"
    OVERRUN_STORM = "overrun_storm"
    EXCEPTION = "exception"
    DRIVER_EXCEPTION = "driver_exception"
    DEVICE_NOTICE = "device_notice"       # what a driver reports (rejected samples, ...)
    DEVICE_TOO_SLOW = "device_too_slow"   # a stream too slow for the watchdog while enabling
    RECORDER_ERROR = "recorder_error"
    MONITOR_ERROR = "monitor_error"       # the remote-monitoring publisher stopped (zenoh failed)
    REPEATED = "repeated"


@dataclass
class Event:
    """Something the operator must know: a fault, a state change, a warning.

    ``records``: for a fault, copies of the last cycle records before it (oldest first)."""

    t: float
    cycle: int
    level: Level
    source: str         # device or pair name, or "bridge"
    code: Code
    message: str
    records: list = field(default_factory=list, repr=False)

    def as_dict(self) -> dict:
        return {"t": round(self.t, 6), "cycle": self.cycle, "level": self.level.value, "source": self.source,
                "code": self.code.value, "message": self.message}


class EventLog:
    """The events of a run, bounded and coalesced, and an optional sink called with each (a sink
    that raises is ignored: logging must never break the loop).

    Coalescing: an event whose (source, code) was emitted less than ``coalesce_s`` ago is counted,
    not kept; the next one after the interval (or ``flush``) is preceded by one ``repeated``
    event with the count. Faults are never coalesced (there is one per episode). The buffer keeps
    the last ``capacity`` events; ``dropped`` counts the older ones it let go."""

    def __init__(self, sink: Callable[[Event], None] | None = None, coalesce_s: float = 1.0,
                 capacity: int = 10_000):
        self._events: deque[Event] = deque(maxlen=max(1, int(capacity)))
        self.sink = sink
        self.sinks: list[Callable[[Event], None]] = []   # more sinks (add_sink), after ``sink``
        self.coalesce_s = float(coalesce_s)
        self.dropped = 0
        self.suppressed = 0
        self._last: dict[tuple[str, Code], list] = {}   # key -> [t of last kept, count since, cycle]

    def add_sink(self, sink: Callable[[Event], None]) -> None:
        """Also hand each event to ``sink`` (telemetry, recording, logs). A sink must return at
        once (queue the event, no I/O): it runs inside the cycle."""
        self.sinks.append(sink)

    @property
    def events(self) -> list[Event]:
        """The kept events, oldest first."""
        return list(self._events)

    def emit(self, t: float, cycle: int, level: Level, source: str, code: Code, message: str,
             records: list | None = None) -> Event | None:
        """Append an event (or count it, if coalesced) and hand it to the sink."""
        level, code = Level(level), Code(code)
        if level is not Level.FAULT and self.coalesce_s > 0.0:
            key = (source, code)
            seen = self._last.get(key)
            if seen is not None and t - seen[0] < self.coalesce_s:
                seen[1] += 1
                self.suppressed += 1
                return None
            if seen is not None and seen[1]:
                self._repeated(t, cycle, source, code, seen)
            self._last[key] = [t, 0, cycle]
        return self._keep(Event(t, cycle, level, source, code, message, records or []))

    def flush(self, t: float, cycle: int) -> None:
        """Report every pending count (at the end of a run)."""
        for (source, code), seen in list(self._last.items()):
            if seen[1]:
                self._repeated(t, cycle, source, code, seen)
                seen[1] = 0

    def _repeated(self, t: float, cycle: int, source: str, code: Code, seen: list) -> None:
        self._keep(Event(t, cycle, Level.INFO, source, Code.REPEATED,
                         f"{code.value} from {source} repeated {seen[1]} more times in {t - seen[0]:.1f} s"))

    def _keep(self, ev: Event) -> Event:
        if len(self._events) == self._events.maxlen:
            self.dropped += 1
        self._events.append(ev)
        if self.sink is not None:
            try:
                self.sink(ev)
            except Exception:  # a logging sink must never break the loop
                pass
        for sink in self.sinks:
            try:
                sink(ev)
            except Exception:
                pass
        return ev
