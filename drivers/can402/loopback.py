"""The ``loopback`` CAN transport: CAN frames between two processes of this machine over one TCP
connection on 127.0.0.1, batched per cycle. It exists for ``teleop-bridge sim-can`` (simulated
drives in their own process): python-can-remote (``remote``) carries one websocket message per
frame, and at the shipped 2 ms period (about 45 frames a cycle on four buses) it delivered 16 000
frames/s where 23 000 are needed. Here a cycle's RPDOs and SYNC leave in one ``send`` and the
drives' answers to that SYNC come back in one, so the cost is per cycle, not per frame.

The wire: the client sends ``HELLO``, the server answers ``HELLO`` (anything else: not a sim-can
loopback server), then both sides send a stream of ``FRAME`` records (24 bytes, little-endian:
timestamp f64, id u32 with the flags below in its top bits, dlc u8, 3 pad bytes, 8 data bytes).
The server is ``sim_backends.can_loopback.LoopbackServerBus``; it passes a client's frames to the
drives and to every other client (a bus is a broadcast medium).

``LoopbackBus`` is the client, a python-can ``BusABC``: ``send`` writes at once unless a batch is
held (``hold()``, then ``flush()`` sends everything held in one write); ``recv`` reads whatever
the socket has without blocking longer than asked. A socket operation waits at most
``io_timeout`` s (kernel SO_SNDTIMEO / SO_RCVTIMEO, the socket otherwise blocking: one syscall per
call); a send that fails or times out may have sent part of a record, so the bus is then unusable
and says so (``CanOperationError``) on every later call. A closed connection is a
``CanOperationError`` from ``recv``.
"""
from __future__ import annotations

import select
import socket
import struct
import time
from collections import deque

import can

from .settings import REMOTE_HOST as HOST, loopback_port  # noqa: F401 (re-exported)

HELLO = b"teleop-bridge can loopback 1\n"
FRAME = struct.Struct("<dIB3x8s")
FRAME_SIZE = FRAME.size
ERROR_FLAG = 1 << 31
EXTENDED_FLAG = 1 << 30
REMOTE_FLAG = 1 << 29
ID_MASK = (1 << 29) - 1
RECV_CHUNK = 1 << 16


def encode(msg: can.Message) -> bytes:
    flags = (ERROR_FLAG if msg.is_error_frame else 0) | (EXTENDED_FLAG if msg.is_extended_id else 0) \
        | (REMOTE_FLAG if msg.is_remote_frame else 0)
    data = bytes(msg.data)
    if len(data) > 8:
        raise ValueError(f"a classic CAN frame carries at most 8 bytes, not {len(data)}")
    return FRAME.pack(msg.timestamp or 0.0, (msg.arbitration_id & ID_MASK) | flags, len(data), data)


class Frame:
    """A received frame: the attributes of ``can.Message`` that readers of a bus use, at a
    quarter of its construction cost (0.2 against 0.8 us; a cycle receives about 30)."""

    __slots__ = ("timestamp", "arbitration_id", "is_extended_id", "is_error_frame", "is_remote_frame", "dlc", "data",
                 "channel", "is_fd", "is_rx")

    def __init__(self, timestamp, ident, dlc, data, channel):
        self.timestamp = timestamp
        self.arbitration_id = ident & ID_MASK
        self.is_extended_id = bool(ident & EXTENDED_FLAG)
        self.is_error_frame = bool(ident & ERROR_FLAG)
        self.is_remote_frame = bool(ident & REMOTE_FLAG)
        self.dlc = dlc
        self.data = data
        self.channel = channel
        self.is_fd = False
        self.is_rx = True

    def __repr__(self) -> str:
        return (f"Frame(0x{self.arbitration_id:X}, {self.data.hex()}, error={self.is_error_frame}, "
                f"extended={self.is_extended_id}, remote={self.is_remote_frame})")


def decode_into(buf: bytearray, out, channel=None) -> None:
    """Append a ``Frame`` to ``out`` for every whole record at the start of ``buf`` and remove
    them from it (a partial record stays). A dlc above 8 is cut to 8."""
    n = len(buf) // FRAME_SIZE * FRAME_SIZE
    if not n:
        return
    for ts, ident, dlc, data in FRAME.iter_unpack(memoryview(buf)[:n]):
        if dlc > 8:
            dlc = 8
        out.append(Frame(ts, ident, dlc, data[:dlc], channel))
    del buf[:n]


def bound_io(sock: socket.socket, seconds: float) -> None:
    """Every later blocking send or receive on ``sock`` waits at most ``seconds`` (SO_SNDTIMEO,
    SO_RCVTIMEO; the socket stays in blocking mode, so a call is one syscall)."""
    sec = int(seconds)
    tv = struct.pack("ll", sec, int(round((seconds - sec) * 1e6)))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, tv)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, tv)


class LoopbackBus(can.BusABC):
    """The client end of a ``loopback`` bus (see the module docstring)."""

    def __init__(self, channel: str, connect_timeout: float = 5.0, io_timeout: float = 0.05, **kwargs):
        port = loopback_port(channel)
        self.channel_info = channel
        self._broken: str | None = None
        self._held = False
        self._tx = bytearray()
        self._rx = bytearray()
        self._queue: deque = deque()
        try:
            sock = socket.create_connection((HOST, port), timeout=connect_timeout)
        except ConnectionRefusedError:
            raise can.CanInitializationError("nothing listens there (is teleop-bridge sim-can running on this "
                                             "workcell file?)") from None
        except OSError as exc:
            raise can.CanInitializationError(f"cannot connect: {exc.strerror or exc}") from None
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.sendall(HELLO)
            got = b""
            t_end = time.monotonic() + connect_timeout
            while len(got) < len(HELLO) and HELLO.startswith(got):
                sock.settimeout(max(t_end - time.monotonic(), 1e-3))
                part = sock.recv(len(HELLO) - len(got))
                if not part:
                    break
                got += part
            if got != HELLO:
                raise can.CanInitializationError("the peer is not a teleop-bridge sim-can loopback bus "
                                                 f"(answered {got[:40]!r})")
            sock.settimeout(None)
            bound_io(sock, io_timeout)
        except socket.timeout:
            sock.close()
            raise can.CanInitializationError(f"no answer to the hello within {connect_timeout:g} s") \
                from None
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(f"{exc.strerror or exc}") from None
        except BaseException:
            sock.close()
            raise
        self.socket = sock
        super().__init__(channel=channel, **kwargs)

    def _check(self) -> None:
        if self._broken is not None:
            raise can.CanOperationError(self._broken)

    # -- out
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check()
        self._tx += encode(msg)
        if not self._held:
            self.flush()

    def send_frame(self, arbitration_id: int, data: bytes) -> None:
        """``send`` of a standard data frame without building a ``can.Message`` (the cycle's
        RPDOs and SYNC)."""
        if self._broken is not None:
            raise can.CanOperationError(self._broken)
        if len(data) > 8:
            raise ValueError(f"a classic CAN frame carries at most 8 bytes, not {len(data)}")
        # stamped with its send time on CLOCK_MONOTONIC (the clock of every process of this
        # machine): sim-can's drives take a SYNC at that instant, as a drive on a wire would,
        # not when a thread of the other process gets to it (sim_can.SimCanNetwork.serve_bus)
        self._tx += FRAME.pack(time.monotonic(), arbitration_id & ID_MASK, len(data), data)
        if not self._held:
            self.flush()

    def hold(self) -> None:
        """Keep the next sends until ``flush()`` (one write for a cycle's frames)."""
        self._held = True

    def discard(self) -> None:
        """Drop every held frame; the hold ends."""
        self._held = False
        self._tx.clear()

    def flush(self) -> None:
        """Send every held frame in one write; the hold ends."""
        self._held = False
        if not self._tx:
            return
        self._check()
        data = bytes(self._tx)
        self._tx.clear()
        # one send: it waits at most io_timeout in all (sendall would wait again after each part
        # that went out); what did not go out is a peer that stopped reading: the bus is lost
        try:
            sent = self.socket.send(data)
        except (OSError, ValueError) as exc:
            self._broken = f"loopback send failed: {type(exc).__name__}: {exc or 'timed out'}"
            raise can.CanOperationError(self._broken) from None
        if sent != len(data):
            self._broken = (f"loopback send failed: {sent} of {len(data)} bytes went out within the I/O timeout "
                            "(the peer stopped reading)")
            raise can.CanOperationError(self._broken)

    # -- in
    def _fill(self, timeout: float | None) -> None:
        sock = self.socket
        if timeout is None or timeout > 0.0:
            r, _, _ = select.select([sock], [], [], timeout)
            if not r:
                return
        try:
            data = sock.recv(RECV_CHUNK, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._broken = f"loopback receive failed: {type(exc).__name__}: {exc}"
            raise can.CanOperationError(self._broken) from None
        if not data:
            self._broken = "loopback: the server closed the connection"
            raise can.CanOperationError(self._broken)
        self._rx += data
        decode_into(self._rx, self._queue, self.channel_info)

    def _recv_internal(self, timeout: float | None):
        if not self._queue:
            self._check()
            self._fill(timeout)
        if self._queue:
            return self._queue.popleft(), False
        return None, False

    def drain(self) -> list:
        """Every frame already received, without waiting (the cycle's read)."""
        if not self._queue:
            self._check()
            self._fill(0.0)
        out = list(self._queue)
        self._queue.clear()
        return out

    def shutdown(self) -> None:
        try:
            self.socket.close()
        except OSError:
            pass
        super().shutdown()
