"""Log lines on stdout for journald: one line per event, never one per cycle.

``LogLines`` is an event sink (``Bridge(on_event=...)``) and a ``logging`` handler: both only queue
(``EventFileWriter``: no formatting, no I/O, no lock in the loop); its thread formats and writes.
What reaches it: the bridge's events (state changes, faults, device events and notices, operator
commands, start-up and shutdown; already coalesced by ``EventLog``) and the messages of Python's
``logging`` (the real-time settings that could not be applied, say). There is no per-cycle output.

``--log-format text``::

    2026-12-18T05:40:01.123Z info bridge enabled: slaves enabled and homed; aligning (t=12.345 cycle=1234)

``--log-format json``: one object per line, ``{"ts", "level", "source", "code", "message",
"fields"}``: ``ts`` the wall-clock time of the event (UTC, ISO 8601, ms), ``level`` info, warning
or fault (a ``logging`` record: its level name, lower case), ``source`` the device, pair,
"bridge" or the logger's name, ``code`` the event code (``bridge.events.Code``; ``log`` for a
``logging`` record), ``fields`` the rest (``t``: bridge clock s, ``cycle``).

When stdout is the journal (systemd sets ``JOURNAL_STREAM`` to its device and inode) each line
starts with the syslog priority, ``<6>`` info, ``<4>`` warning, ``<3>`` fault or error: journald
takes it as the entry's PRIORITY (``journalctl -p warning``) and keeps the rest as MESSAGE.
"""
from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import time

from .event_file import EventFileWriter

__all__ = ["LogLines", "FORMATS", "PRIORITY"]

FORMATS = ("text", "json")
PRIORITY = {"debug": 7, "info": 6, "warning": 4, "error": 3, "fault": 3, "critical": 2}


def _iso(wall: float) -> str:
    return _dt.datetime.fromtimestamp(wall, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def stdout_is_journal(stream, environ=None) -> bool:
    """True if ``stream`` is the journal stream systemd named in ``JOURNAL_STREAM`` (dev:inode)."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return st.st_dev == dev and st.st_ino == ino


class LogLines:
    """Events and ``logging`` records as lines on ``stream`` (default stdout), in ``fmt`` (text or
    json), written by a thread of their own. An event's ``ts`` is the wall-clock time it was
    handed over (``put``: one ``time.time()`` and a tuple, no formatting)."""

    def __init__(self, fmt: str = "text", stream=None, journal: bool | None = None):
        import sys

        if fmt not in FORMATS:
            raise ValueError(f"log format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        self.fmt = fmt
        self.stream = stream if stream is not None else sys.stdout
        self.journal = stdout_is_journal(self.stream) if journal is None else journal
        self.writer = EventFileWriter(self.stream, line=self._format, owns_file=False, name="log lines writer")

    def put(self, event) -> None:
        """The event sink: queue the event with the wall-clock time (O(1), no I/O)."""
        self.writer.put((time.time(), event))

    __call__ = put

    # ------------------------------------------------------------------ formatting (writer thread)
    def record(self, item) -> dict:
        """The JSON object of a (wall time, event) pair or a ``logging.LogRecord``."""
        if isinstance(item, logging.LogRecord):
            return {"ts": _iso(item.created), "level": item.levelname.lower(), "source": item.name,
                    "code": "log", "message": item.getMessage(), "fields": {}}
        wall, item = item
        return {"ts": _iso(wall), "level": _value(item.level), "source": item.source,
                "code": _value(item.code), "message": item.message,
                "fields": {"t": round(item.t, 6), "cycle": item.cycle}}

    def _format(self, item) -> str:
        r = self.record(item)
        if self.fmt == "json":
            text = json.dumps(r, ensure_ascii=False)
        else:
            extra = " ".join(f"{k}={v}" for k, v in r["fields"].items())
            text = f"{r['ts']} {r['level']} {r['source']} {r['code']}: {' '.join(r['message'].split())}" + (
                f" ({extra})" if extra else "")
        if self.journal:
            text = f"<{PRIORITY.get(r['level'], 6)}>{text}"
        return text + "\n"

    # ------------------------------------------------------------------ logging
    def handler(self, level: int = logging.INFO) -> logging.Handler:
        """A ``logging`` handler that queues each record here (formatted by the writer thread)."""
        lines = self

        class _Handler(logging.Handler):
            def emit(self, record):
                lines.writer.put(record)

        h = _Handler(level)
        return h

    def close(self, timeout: float | None = 10.0) -> bool:
        """Write what is queued and stop the thread (stdout stays open)."""
        return self.writer.close(timeout)


def _value(x):
    return getattr(x, "value", x)
