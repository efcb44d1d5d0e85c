"""The server end of the ``loopback`` CAN transport (``drivers.can402.loopback``): one bus of
``teleop-bridge sim-can``, listening on 127.0.0.1:PORT, that the simulated drives sit on.

``LoopbackServerBus`` has the part of python-can's bus interface that ``SimCanNetwork`` uses:
``send(msg)`` (a drive's frame, to every client), ``recv(timeout)`` (the next frame from a client;
it also accepts new clients and passes every client's frames on to the others) and
``shutdown()``. Frames to the clients are kept until ``recv`` finds nothing more to hand out,
then each client gets them in one write: the drives' answers to a SYNC go out together. A client
that sent something that is not the hello, closed, or stopped reading for ``io_timeout`` s is
dropped (its socket closed; the bridge sees the bus lost).
"""
from __future__ import annotations

import select
import socket
import threading
import time
from collections import deque

from drivers.can402.loopback import FRAME_SIZE, HELLO, HOST, RECV_CHUNK, bound_io, decode_into, encode

HELLO_TIMEOUT_S = 1.0
MAX_BACKLOG = 1 << 18          # bytes waiting for a client (about 11 000 frames) before it is dropped


class _Client:
    def __init__(self, sock: socket.socket, peer):
        self.sock, self.peer = sock, peer
        self.hello = b""              # the hello received so far; None once complete
        self.rx = bytearray()
        self.tx = bytearray()
        self.t_open = time.monotonic()
        self.stuck_since: float | None = None     # a send left bytes waiting since then


class LoopbackServerBus:
    """One sim-can bus on ``tcp://127.0.0.1:PORT`` (see the module docstring). ``OSError`` from
    the constructor when the port cannot be bound."""

    def __init__(self, port: int, name: str = "", io_timeout: float = 0.5):
        self.name, self.port, self.io_timeout = name, port, io_timeout
        lst = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            lst.bind((HOST, port))
            lst.listen(8)
        except OSError:
            lst.close()
            raise
        self._listener = lst
        self._clients: list[_Client] = []
        self._inq: deque = deque()
        self._lock = threading.Lock()      # the clients' tx buffers: drives send from other threads too
        self._closed = False
        self.frames_in = 0
        self.frames_out = 0
        self.dropped: deque = deque(maxlen=100)    # the last clients dropped, and why

    @property
    def clients(self) -> list:
        return [c for c in self._clients if c.hello is None]

    # -- out
    def send(self, msg, timeout=None) -> None:
        rec = encode(msg)
        with self._lock:
            for c in self._clients:
                if c.hello is None:
                    c.tx += rec
            self.frames_out += 1

    def _flush(self) -> None:
        """Each client what it has waiting, without blocking: a client that does not take it
        keeps the rest (in order) and is dropped once it has been stuck for ``io_timeout`` s or
        holds more than MAX_BACKLOG bytes; it never holds up the bus for the others (review F2)."""
        now = time.monotonic()
        with self._lock:
            pending = [(c, bytes(c.tx)) for c in self._clients if c.tx]
            for c, _ in pending:
                c.tx.clear()
        for c, data in pending:
            try:
                sent = c.sock.send(data, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self._drop(c, f"send failed: {type(exc).__name__}: {exc}")
                continue
            if sent == len(data):
                c.stuck_since = None
                continue
            with self._lock:
                c.tx[:0] = data[sent:]          # ahead of anything queued meanwhile
                backlog = len(c.tx)
            if c.stuck_since is None:
                c.stuck_since = now
            elif now - c.stuck_since > self.io_timeout or backlog > MAX_BACKLOG:
                self._drop(c, f"not reading: {backlog} bytes waiting for {now - c.stuck_since:.3f} s")

    # -- in
    def recv(self, timeout: float | None = None):
        if self._inq:
            return self._inq.popleft()
        if self._closed:               # shut down under a bus thread that has not stopped yet: no frames
            time.sleep(min(timeout if timeout is not None else 0.01, 0.01))
            return None
        self._flush()
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if t_end is None else max(t_end - time.monotonic(), 0.0)
            socks = [self._listener] + [c.sock for c in self._clients]
            backed_up = [c.sock for c in self._clients if c.stuck_since is not None]
            try:
                ready, writable, _ = select.select(socks, backed_up, [], left)
            except (OSError, ValueError):
                if self._closed:
                    return None
                raise
            for s in ready:
                if s is self._listener:
                    self._accept()
                else:
                    c = next((c for c in self._clients if c.sock is s), None)
                    if c is not None:
                        self._read(c)
            self._expire_hellos()
            if writable:
                self._flush()
            if self._inq:
                self._flush()          # frames passed on between clients
                return self._inq.popleft()
            if left is not None and left <= 0.0:
                return None

    def _accept(self) -> None:
        try:
            sock, peer = self._listener.accept()
        except OSError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        bound_io(sock, self.io_timeout)
        with self._lock:
            self._clients.append(_Client(sock, peer))

    def _expire_hellos(self) -> None:
        now = time.monotonic()
        for c in list(self._clients):
            if c.hello is not None and now - c.t_open > HELLO_TIMEOUT_S:
                self._drop(c, "no hello")

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(RECV_CHUNK, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            return self._drop(c, f"receive failed: {exc}")
        if not data:
            return self._drop(c, "closed")
        if c.hello is not None:
            need = len(HELLO) - len(c.hello)
            c.hello += data[:need]
            data = data[need:]
            if not HELLO.startswith(c.hello):
                return self._drop(c, "not a loopback client (wrong hello)")
            if len(c.hello) < len(HELLO):
                return
            c.hello = None
            try:
                c.sock.sendall(HELLO)
            except OSError as exc:
                return self._drop(c, f"hello failed: {exc}")
        if not data:
            return
        c.rx += data
        n = len(c.rx) // FRAME_SIZE * FRAME_SIZE
        if n:
            raw = bytes(c.rx[:n])
            with self._lock:
                for o in self._clients:
                    if o is not c and o.hello is None:
                        o.tx += raw
            before = len(self._inq)
            decode_into(c.rx, self._inq, self.name)
            self.frames_in += len(self._inq) - before

    def _drop(self, c: _Client, why: str) -> None:
        with self._lock:
            if c in self._clients:
                self._clients.remove(c)
        self.dropped.append(f"{c.peer}: {why}")
        try:
            c.sock.close()
        except OSError:
            pass

    def close_clients(self) -> None:
        """Close every client's connection (each bridge sees its bus lost)."""
        for c in list(self._clients):
            self._drop(c, "server closing")

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.close_clients()
        try:
            self._listener.close()
        except OSError:
            pass
