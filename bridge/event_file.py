"""``events.jsonl`` written off the control cycle.

The event sink the bridge calls inside the cycle (``EventFileWriter.put``) only appends the event
to a bounded in-memory queue: no JSON encoding, no file I/O, no lock, never raises. A writer thread
takes what is queued every ``interval_s``, encodes it (one JSON object per line) and writes and
flushes it, so the file follows the run closely (a reader can watch it) while a slow or stuck
disk cannot delay the loop. ``close()`` writes what is left, in order, closes the file and joins
the thread; events that found the queue full are counted (``dropped``), never block the loop.

Start the writer before the real-time settings are applied (``Runner.run`` does that after
start-up): a thread inherits the scheduling policy and CPU affinity of the thread that creates it,
and this one must not run at FIFO priority on the loop's CPU.
"""
from __future__ import annotations

import collections
import json
import threading
from typing import Callable

__all__ = ["EventFileWriter"]


class EventFileWriter:
    """Writes events to ``file`` (an open text file, which the writer then owns and closes, unless
    ``owns_file`` is False: stdout) from its own thread. ``encode(event)`` gives the JSON-able dict
    (default ``event.as_dict()``); ``line(event)``, if given, the whole line instead (with its
    newline; ``bridge.logs``' text and JSON log lines)."""

    def __init__(self, file, capacity: int = 100_000, interval_s: float = 0.05,
                 encode: Callable[[object], dict] | None = None, batch: int = 256,
                 line: Callable[[object], str] | None = None, owns_file: bool = True,
                 name: str = "events.jsonl writer"):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.file = file
        self.capacity = int(capacity)
        self.interval_s = float(interval_s)
        self.batch = int(batch)
        self._encode = encode or (lambda ev: ev.as_dict())
        self._line = line or (lambda ev: json.dumps(self._encode(ev)) + "\n")
        self.owns_file = owns_file
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self.dropped = 0          # events that found the queue full (the loop never waits)
        self.written = 0          # events written to the file
        self.error: str | None = None   # the first write error; later events are counted as lost
        self.lost = 0             # events not written because of that error
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # -------------------------------------------------------------- the loop's side
    def put(self, event) -> None:
        """The event sink: queue ``event`` (O(1), no I/O); count it as dropped if the queue is full."""
        if len(self._queue) >= self.capacity:
            self.dropped += 1
            return
        self._queue.append(event)

    __call__ = put

    # -------------------------------------------------------------- the writer thread
    def _run(self) -> None:
        while True:
            stopping = self._stop.wait(self.interval_s)
            self._drain()
            if stopping:
                return

    def _drain(self) -> None:
        q = self._queue
        wrote = False
        while q:
            lines = []
            while q and len(lines) < self.batch:
                ev = q.popleft()
                if self.error is not None:
                    self.lost += 1
                    continue
                try:
                    lines.append(self._line(ev))
                except Exception as exc:   # an event that cannot be encoded: say so in its place
                    lines.append(json.dumps({"encoding_error": f"{type(exc).__name__}: {exc}"}) + "\n")
            if not lines:
                continue
            try:
                self.file.write("".join(lines))   # one write per batch (releases the GIL)
                self.written += len(lines)
                wrote = True
            except Exception as exc:
                self.error = f"{type(exc).__name__}: {exc}"
                self.lost += len(lines)
        if wrote:
            try:
                self.file.flush()
            except Exception as exc:
                if self.error is None:
                    self.error = f"{type(exc).__name__}: {exc}"

    # -------------------------------------------------------------- shutdown
    def close(self, timeout: float | None = 10.0) -> bool:
        """Write everything queued, close the file (if owned), join the thread. False if the thread did not
        finish within ``timeout`` s (a stuck file); then the file is left open."""
        if self._closed:
            return True
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            return False
        self._closed = True
        try:
            if self.owns_file:
                self.file.close()
        except Exception as exc:
            if self.error is None:
                self.error = f"{type(exc).__name__}: {exc}"
        return True

    @property
    def pending(self) -> int:
        """Events queued and not yet written."""
        return len(self._queue)

    def __enter__(self) -> "EventFileWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
