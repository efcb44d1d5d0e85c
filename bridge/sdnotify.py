"""systemd's notification protocol (``sd_notify(3)``), without libsystemd.

The service manager passes ``NOTIFY_SOCKET``: the path of an ``AF_UNIX`` datagram socket, or an
abstract-namespace name written with a leading ``@``. A notification is one datagram of
newline-separated ``VARIABLE=value`` lines: ``READY=1`` (start-up finished: with ``Type=notify``
the unit is "active" only then), ``STATUS=...`` (one line shown by ``systemctl status``),
``STOPPING=1`` (the orderly stop began), ``WATCHDOG=1`` (keep-alive). With ``WatchdogSec=`` set
the manager passes ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``: the watchdog is for that process
only); a service that stays silent for that long is killed (SIGABRT) and, with
``Restart=on-failure``, started again.

Outside systemd (no ``NOTIFY_SOCKET``) every call is a no-op. Nothing here raises: a
notification that cannot be sent is counted in ``Notifier.errors`` and the bridge goes on (the
protocol is advisory; a lost ``WATCHDOG=1`` only makes systemd act sooner). A small module of our
own rather than a dependency: the protocol is a single ``sendto``; the PyPI ``sdnotify`` package
is unmaintained and ``systemd-python`` needs libsystemd's headers to build.
"""
from __future__ import annotations

import os
import socket
import time
from typing import Mapping

__all__ = ["Notifier", "WatchdogPinger"]


def _address(value: str | None) -> str | bytes | None:
    """The socket address of a ``NOTIFY_SOCKET`` value: a path, ``@name`` (abstract namespace,
    a leading NUL byte), or None for an unset, empty or unsupported (``vsock:``) value."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


class Notifier:
    """Sends notifications to the service manager named by ``environ`` (default ``os.environ``).

    ``enabled`` is False outside systemd; ``watchdog_usec`` is the manager's watchdog timeout for
    this process (0 when there is none, or when ``WATCHDOG_PID`` names another process)."""

    def __init__(self, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        self.address = _address(env.get("NOTIFY_SOCKET"))
        self.errors = 0
        self.last_error: str | None = None
        self.sent = 0
        self._sock: socket.socket | None = None
        if self.address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)   # never wait on a full manager queue
            except OSError as exc:
                self._fail(exc)
        self.watchdog_usec = 0
        try:
            usec = int(env.get("WATCHDOG_USEC", "0"))
            pid = env.get("WATCHDOG_PID")
            if usec > 0 and (not pid or int(pid) == os.getpid()):
                self.watchdog_usec = usec
        except ValueError:
            self.watchdog_usec = 0

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *lines: str) -> bool:
        """Send ``lines`` as one notification; True if it was sent (False, and counted, if not)."""
        if self._sock is None:
            return False
        return self.send("\n".join(lines).encode())

    def send(self, datagram: bytes) -> bool:
        """Send an encoded notification (the loop's path: no encoding, one ``sendto``)."""
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.sendto(datagram, self.address)
            self.sent += 1
            return True
        except OSError as exc:
            self._fail(exc)
            return False

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (with a ``STATUS=`` line): start-up is complete."""
        return self.notify("READY=1", *([f"STATUS={_line(status)}"] if status else []))

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: the orderly stop began."""
        return self.notify("STOPPING=1", *([f"STATUS={_line(status)}"] if status else []))

    def status(self, text: str) -> bool:
        """``STATUS=``: one line for ``systemctl status``."""
        return self.notify(f"STATUS={_line(text)}")

    def pinger(self, clock=time.monotonic) -> "WatchdogPinger":
        """The loop's watchdog keep-alive (a no-op one when there is no watchdog)."""
        return WatchdogPinger(self, self.watchdog_usec * 1e-6 / 2.0, clock)

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None

    def _fail(self, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"


def _line(text: str) -> str:
    return " ".join(str(text).split())   # STATUS= is one line


_WATCHDOG = b"WATCHDOG=1"


class WatchdogPinger:
    """``WATCHDOG=1`` at most once every ``interval_s`` (half the manager's timeout), sent from
    the control loop itself: ``tick()`` is called once a cycle, so a loop that stops cycling
    (a read that blocks, a deadlock) stops the keep-alives and systemd kills the process.

    ``tick`` compares one clock reading with the next due time and, when due, makes one
    ``sendto`` of a preencoded datagram; with no watchdog (``interval_s`` 0) it returns at once.
    The first tick sends (the manager's timer starts at READY=1)."""

    def __init__(self, notifier: Notifier, interval_s: float, clock=time.monotonic):
        self.notifier = notifier
        self.interval_s = float(interval_s) if notifier.enabled else 0.0
        self.active = self.interval_s > 0.0
        self._clock = clock
        self._due = 0.0
        self.sent = 0

    def tick(self) -> None:
        if not self.active:
            return
        now = self._clock()
        if now < self._due:
            return
        self._due = now + self.interval_s
        if self.notifier.send(_WATCHDOG):
            self.sent += 1
