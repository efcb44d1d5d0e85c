"""Events: the names, levels and records of everything the operator must know.

Every event code the bridge emits is a member of ``Code`` (one place to look them up; the values
are the strings written to ``events.jsonl`` and the summary). A fault event carries the last few
cycle records (like libfranka's control-exception log), so what led up to it can be read back.
"""
from __future__ import annotations

import enum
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
    STATE_COMMAND = "state_command"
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
    TRACKING_ERROR = "tracking_error"
    # master watchdogs
    MASTER_NON_FINITE = "master_non_finite"
    MASTER_FAULT = "master_fault"
    MASTER_STALE = "master_stale"
    MASTER_NOT_ENABLED = "master_not_enabled"
    MASTER_FRESH = "master_fresh"
    # controller and loop
    QP_FAILURES = "qp_failures"
    OVERRUN_STORM = "overrun_storm"
    EXCEPTION = "exception"
    DRIVER_EXCEPTION = "driver_exception"
    RECORDER_ERROR = "recorder_error"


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
    """The list of events of a run, and an optional sink called with each (a sink that raises is
    ignored: logging must never break the loop)."""

    def __init__(self, sink: Callable[[Event], None] | None = None):
        self.events: list[Event] = []
        self.sink = sink

    def emit(self, t: float, cycle: int, level: Level, source: str, code: Code, message: str,
             records: list | None = None) -> Event:
        """Append an event and hand it to the sink."""
        ev = Event(t, cycle, Level(level), source, Code(code), message, records or [])
        self.events.append(ev)
        if self.sink is not None:
            try:
                self.sink(ev)
            except Exception:  # a logging sink must never break the loop
                pass
        return ev
