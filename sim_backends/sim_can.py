"""Simulated CiA 402 drives on python-can, the stand-ins for a lab's CAN motor drives.

Each ``SimDrive`` is one CANopen node: NMT (start, stop, pre-operational, resets), an expedited
SDO server for the objects the ``can402`` driver uses (PDO communication and mapping, 0x6060 /
0x6061, 0x1016, 0x1017, 0x6064, 0x606C, 0x6065), a heartbeat consumer (0x1016:1: the watched node
silent beyond its time is EMCY 0x8130 and a FAULT), the 402 statusword state machine driven by the
controlword, cyclic synchronous position following through the servo model of the simulated
scenarios (``sim_backends.servo.servo_step``, critically damped at ``bandwidth_hz``, in encoder
counts), heartbeats, TPDOs on SYNC (built from their mapping), RPDOs (unpacked by their mapping),
and EMCY. Faults are injected by name (``SimDrive.inject``): ``following_error`` (FAULT,
statusword bit 13, EMCY 0x8611), ``following_error_bit`` (bit 13 only), ``leave_enabled`` (drops
to SWITCH ON DISABLED, as a safe-torque-off would), ``emcy`` (FAULT with a given code),
``heartbeat_loss``, ``tpdo_loss`` and ``bus_off`` (an error frame, as the local controller would
send). A fault reset (controlword bit 7 rising) clears the latched fault.

``SimCanNetwork`` holds the drives of a workcell's ``can402`` robots on their buses. In one
process (unit tests, python-can ``virtual``) call ``pump(now)`` after each bridge cycle (frames
are handled in order, deterministically), or ``serving()`` for a thread that answers while the
driver's blocking set-up runs. ``run_forever`` serves on the real clock, one thread per bus that
wakes on a frame or when a heartbeat is due.

``SimCanServer`` is ``teleop-bridge sim-can``: the drives in their own process, the way real
drives are separate devices. A bus with ``interface = "loopback"`` (channel
``tcp://127.0.0.1:PORT``) is a ``sim_backends.can_loopback.LoopbackServerBus`` listening on
127.0.0.1:PORT: the drives sit on it, a client's frames reach the drives and every other client,
and the drives' answers leave in one write per client once the frames that came in are handled
(a cycle's RPDOs and SYNC come in one write from the driver: ``drivers.can402.loopback``). A bus
with ``interface = "remote"`` (channel
``ws://127.0.0.1:PORT/``) is a python-can ``virtual`` bus of this process that the drives sit on,
served by a python-can-remote ``RemoteServer`` bound to 127.0.0.1:PORT: one listening port per
bus, all in this one process, because a RemoteServer serves exactly one channel (its own
configuration overrides the client's), and each websocket client gets its own ``virtual`` bus on
that channel, so the bridge's frames reach the drives (and every other client) and theirs reach
it. A frame crosses one websocket hop each way. A bus on a SocketCAN ``vcan*`` interface is used
as it is (the kernel carries it between processes); ``virtual`` (in-process only) and real CAN
interfaces are refused: simulated drives never go on a bus that may carry real ones.
Fault injection (``CanInjection``, ``parse_can_injection``): ``BUS:NODE:WHAT`` with WHAT one of
``INJECTIONS`` (``emcy`` takes ``:CODE[:REGISTER]``, hex or decimal), ``BUS:NODE:clear`` (ends the
ongoing ones), or ``kill`` (``os._exit(9)``: every connection drops at once); ``@T`` = T s after
serving started. Given at start or, at run time, one SPEC a line on standard input.
Positions are int32 counts, velocities counts/s; times are seconds on the clock given.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable

from drivers.can402 import protocol as P
from drivers.can402.settings import loopback_port, remote_port
from sim_backends.can_loopback import LoopbackServerBus
from sim_backends.inject import split_at
from sim_backends.servo import servo_step

STAMP_WINDOW_S = 0.1   # s: a loopback frame's send stamp older than this (or ahead of now) is not used

_OBJECT_SIZE = {P.CONTROLWORD: 2, P.STATUSWORD: 2, P.MODES_OF_OPERATION: 1, P.MODES_DISPLAY: 1,
                P.POSITION_ACTUAL: 4, P.VELOCITY_ACTUAL: 4, P.TARGET_POSITION: 4, 0x6065: 4,
                P.HEARTBEAT_PRODUCER: 2, P.HEARTBEAT_CONSUMER: 4, P.ABORT_CONNECTION: 2, P.ERROR_BEHAVIOUR: 1}
_SIGNED = {P.ABORT_CONNECTION, P.MODES_OF_OPERATION, P.MODES_DISPLAY, P.POSITION_ACTUAL, P.VELOCITY_ACTUAL, P.TARGET_POSITION}
_READ_ONLY = {P.STATUSWORD, P.MODES_DISPLAY, P.POSITION_ACTUAL, P.VELOCITY_ACTUAL}
_PDO_COMM = {P.RPDO1_COMM: P.RPDO1_BASE, P.TPDO1_COMM: P.TPDO1_BASE, P.TPDO2_COMM: P.TPDO2_BASE}
_PDO_MAP = {P.RPDO1_MAP: P.RPDO1_COMM, P.TPDO1_MAP: P.TPDO1_COMM, P.TPDO2_MAP: P.TPDO2_COMM}
INJECTIONS = ("following_error", "following_error_bit", "leave_enabled", "emcy", "heartbeat_loss", "tpdo_loss",
              "bus_off")


HEARTBEAT_IDLE_S = 0.05         # the longest a bus thread sleeps without a frame


class SimDrive:
    """One simulated CiA 402 drive (see the module docstring). ``send(cob_id, data)`` puts a
    frame on its bus; ``error_frame(id, data)`` an error frame."""

    def __init__(self, node: int, position: int = 0, bandwidth_hz: float = 30.0, csp_supported: bool = True):
        self.node = node
        self.send = None
        self.error_frame = None
        self.omega = 2.0 * math.pi * bandwidth_hz
        self.csp_supported = csp_supported
        self.nmt = P.HB_PRE_OP
        self.state = P.State.SWITCH_ON_DISABLED
        self.q = float(position)        # counts (true, unquantized)
        self.qd = 0.0                   # counts/s
        self.ref = self.q               # the target being followed (latched at SYNC)
        self.controlword = 0
        self.fault_bits = 0             # extra statusword bits (following error)
        self.injected: set[str] = set()
        self.sync_t = None
        self.hb_t = None
        self.watched_t = None           # the last heartbeat of the node 0x1016:1 watches (None: not yet)
        self.watch_events = 0           # heartbeat consumer timeouts (each an EMCY 0x8130 and a FAULT)
        self.syncs = 0
        self.rpdos = 0
        self.targets: list[int] = []    # every target received in an RPDO while enabled (tests)
        n = node
        self.od: dict[tuple[int, int], int] = {
            (P.RPDO1_COMM, 1): P.RPDO1_BASE + n, (P.RPDO1_COMM, 2): 0xFF,
            (P.TPDO1_COMM, 1): P.PDO_INVALID | (P.TPDO1_BASE + n), (P.TPDO1_COMM, 2): 0xFF,
            (P.TPDO2_COMM, 1): P.PDO_INVALID | (P.TPDO2_BASE + n), (P.TPDO2_COMM, 2): 0xFF,
            (P.RPDO1_MAP, 0): 0, (P.TPDO1_MAP, 0): 0, (P.TPDO2_MAP, 0): 0,
            (P.MODES_OF_OPERATION, 0): 0, (P.MODES_DISPLAY, 0): 0, (P.HEARTBEAT_PRODUCER, 0): 0,
            (P.HEARTBEAT_CONSUMER, 0): 1, (P.HEARTBEAT_CONSUMER, 1): 0,
            # as many drives leave the factory: a lost heartbeat only an EMCY, and NMT pre-operational
            (P.ABORT_CONNECTION, 0): 0, (P.ERROR_BEHAVIOUR, 0): 1, (P.ERROR_BEHAVIOUR, 1): 0,
            (P.CONTROLWORD, 0): 0, (P.TARGET_POSITION, 0): int(position), (0x6065, 0): 0x7FFFFFFF,
        }
        self._power_on_od = dict(self.od)

    # ------------------------------------------------------------------ injection
    def inject(self, what: str, code: int = 0x2310, register: int = 0x03) -> None:
        """Inject a fault by name (``INJECTIONS``); ``code``/``register`` for ``emcy``."""
        if what not in INJECTIONS:
            raise ValueError(f"unknown injection {what!r}; known: {', '.join(INJECTIONS)}")
        if what == "following_error":
            self._fault(P.SW_FOLLOWING_ERROR, 0x8611, 0x21)
        elif what == "following_error_bit":
            self.fault_bits |= P.SW_FOLLOWING_ERROR
        elif what == "leave_enabled":
            self.state = P.State.SWITCH_ON_DISABLED
        elif what == "emcy":
            self._fault(0, code, register)
        elif what == "bus_off":
            self.error_frame(P.CAN_ERR_BUSOFF, bytes(8))
        else:
            self.injected.add(what)

    def clear(self) -> None:
        """Stop the ongoing injections (heartbeat and TPDO loss, the following-error bit)."""
        self.injected.clear()
        if self.state is not P.State.FAULT:
            self.fault_bits = 0

    def _lost_connection(self) -> None:
        """A heartbeat consumer event: EMCY 0x8130, then the reaction of 0x6007 (0 none, 1 fault,
        2 disable voltage, 3 quick stop) if the drive is energized, and the NMT change of 0x1029:1
        (0 pre-operational, which also powers it off; 1 none; 2 stopped)."""
        S = P.State
        reaction = self.od[(P.ABORT_CONNECTION, 0)]
        if reaction == 1:
            self._fault(0, P.EMCY_HEARTBEAT, 0x11)
        else:
            self._emcy(P.EMCY_HEARTBEAT, 0x11)
            if self.state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE) and reaction in (2, 3):
                self.state = S.SWITCH_ON_DISABLED if reaction == 2 else S.QUICK_STOP_ACTIVE
                self.ref = self.q
        behaviour = self.od[(P.ERROR_BEHAVIOUR, 1)]
        if self.nmt == P.HB_OPERATIONAL and behaviour in (0, 2):
            self._nmt(P.NMT_PRE_OP if behaviour == 0 else P.NMT_STOP)

    def _emcy(self, code: int, register: int) -> None:
        self.send(P.EMCY_BASE + self.node, code.to_bytes(2, "little") + bytes([register]) + bytes(5))

    def _fault(self, bits: int, code: int, register: int) -> None:
        self.state = P.State.FAULT
        self.fault_bits |= bits
        self.ref, self.qd = self.q, 0.0
        self._emcy(code, register)

    # ------------------------------------------------------------------ frames in
    def statusword(self) -> int:
        return P.STATUSWORD_OF[self.state] | (1 << 9) | self.fault_bits      # bit 9: remote

    def position(self) -> int:
        return max(P.INT32_MIN, min(P.INT32_MAX, round(self.q)))

    def on_frame(self, cob: int, data: bytes, now: float) -> None:
        if cob == P.NMT_ID and len(data) == 2 and data[1] in (0, self.node):
            self._nmt(data[0])
        elif cob == P.SYNC_ID:
            self._sync(now)
        elif cob == P.SDO_RX_BASE + self.node and len(data) == 8:
            self._sdo(data)
        elif cob == self.od[(P.RPDO1_COMM, 1)] and self.nmt == P.HB_OPERATIONAL:
            self._rpdo(data)
        elif (cob & ~0x7F) == P.HEARTBEAT_BASE and len(data) == 1 and self._watched() == (cob & 0x7F, True):
            self.watched_t = now        # the watch (re)starts with the watched node's heartbeat

    def _watched(self) -> tuple[int, bool]:
        """(the node 0x1016:1 watches, whether a consumer time is set)."""
        e = self.od[(P.HEARTBEAT_CONSUMER, 1)]
        return (e >> 16) & 0x7F, bool(e & 0xFFFF)

    def _nmt(self, cmd: int) -> None:
        new = {P.NMT_START: P.HB_OPERATIONAL, P.NMT_STOP: P.HB_STOPPED, P.NMT_PRE_OP: P.HB_PRE_OP,
               P.NMT_RESET_NODE: P.HB_PRE_OP, P.NMT_RESET_COMM: P.HB_PRE_OP}.get(cmd)
        if new is None:
            return
        if cmd in (P.NMT_RESET_NODE, P.NMT_RESET_COMM):
            # CiA 301: a reset restores the objects to their power-on values (reset communication
            # those of 0x1000-0x1FFF only): PDOs, heartbeat, the watch on the bridge are gone
            for key, value in self._power_on_od.items():
                if cmd == P.NMT_RESET_NODE or key[0] < 0x2000:
                    self.od[key] = value
            self.watched_t = None
            if cmd == P.NMT_RESET_NODE:
                self.state, self.ref, self.qd = P.State.SWITCH_ON_DISABLED, self.q, 0.0
            self.send(P.HEARTBEAT_BASE + self.node, bytes([P.HB_BOOTUP]))
        if new != P.HB_OPERATIONAL and self.state is P.State.OPERATION_ENABLED:
            self.state = P.State.SWITCH_ON_DISABLED        # leaving operational: the drive powers off
        self.nmt = new
        if self.od[(P.HEARTBEAT_PRODUCER, 0)] and "heartbeat_loss" not in self.injected:
            self.send(P.HEARTBEAT_BASE + self.node, bytes([self.nmt]))

    def _sdo(self, data: bytes) -> None:
        cs, index, sub = data[0], data[1] | data[2] << 8, data[3]
        reply = P.SDO_TX_BASE + self.node
        if cs == 0x40:
            if (index, sub) not in self.od and index not in (P.STATUSWORD, P.POSITION_ACTUAL, P.VELOCITY_ACTUAL):
                return self.send(reply, P.sdo_abort(index, sub, 0x06020000))
            value, size = self._read(index, sub)
            body = (value & ((1 << (8 * size)) - 1)).to_bytes(4, "little")
            return self.send(reply, bytes([0x43 | ((4 - size) << 2), data[1], data[2], sub]) + body)
        if cs & 0xE0 != 0x20 or not cs & 0x02:
            return self.send(reply, P.sdo_abort(index, sub, 0x05040001))
        size = 4 - ((cs >> 2) & 3) if cs & 0x01 else 4
        value = int.from_bytes(data[4:4 + size], "little")
        code = self._write(index, sub, value)
        self.send(reply, P.sdo_abort(index, sub, code) if code else bytes([0x60, data[1], data[2], sub, 0, 0, 0, 0]))

    def _read(self, index: int, sub: int) -> tuple[int, int]:
        if index == P.STATUSWORD:
            return self.statusword(), 2
        if index == P.POSITION_ACTUAL:
            return self.position(), 4
        if index == P.VELOCITY_ACTUAL:
            return round(self.qd), 4
        size = _OBJECT_SIZE.get(index, 1 if sub == 0 and index in _PDO_MAP else 4)
        if index in _PDO_COMM and sub == 2:
            size = 1
        return self.od[(index, sub)], size

    def _write(self, index: int, sub: int, value: int) -> int:
        """An SDO write; 0 or the abort code."""
        if index in _READ_ONLY:
            return 0x06010002
        if index in _PDO_MAP:
            if not self.od[(_PDO_MAP[index], 1)] & P.PDO_INVALID:
                return 0x08000022        # mapping changes only while the PDO is disabled
            if sub == 0:
                if value > 8 or any((index, s) not in self.od for s in range(1, value + 1)):
                    return 0x06040042
                if sum(self.od[(index, s)] & 0xFF for s in range(1, value + 1)) > 64:
                    return 0x06040042
            elif (self.od.get(((value >> 16), (value >> 8) & 0xFF)) is None
                  and (value >> 16) not in (P.STATUSWORD, P.POSITION_ACTUAL, P.VELOCITY_ACTUAL)):
                return 0x06040041
            self.od[(index, sub)] = value
            return 0
        if index in _PDO_COMM:
            if sub not in (1, 2):
                return 0x06090011
            if sub == 1 and value & 0x7FF != _PDO_COMM[index] + self.node:
                return 0x06090030
            self.od[(index, sub)] = value
            return 0
        if index == P.MODES_OF_OPERATION:
            self.od[(index, 0)] = value
            self.od[(P.MODES_DISPLAY, 0)] = value if (value != P.MODE_CSP or self.csp_supported) else 1
            return 0
        if (index, sub) not in self.od:
            return 0x06020000
        if index in (P.HEARTBEAT_CONSUMER, P.ERROR_BEHAVIOUR) and sub == 0:
            return 0x06010002        # the number of entries is read-only
        self.od[(index, sub)] = value
        if index == P.HEARTBEAT_CONSUMER:
            self.watched_t = None    # a new watch starts with the next heartbeat
        return 0

    def _mapped(self, map_index: int) -> list[tuple[int, int, int]]:
        return [((e := self.od[(map_index, s)]) >> 16, (e >> 8) & 0xFF, e & 0xFF)
                for s in range(1, self.od[(map_index, 0)] + 1)]

    def _rpdo(self, data: bytes) -> None:
        fields = self._mapped(P.RPDO1_MAP)
        if len(data) != sum(bits for _, _, bits in fields) // 8:
            self.send(P.EMCY_BASE + self.node, (0x8210).to_bytes(2, "little") + bytes([0x11]) + bytes(5))
            return
        self.rpdos += 1
        off = 0
        for index, sub, bits in fields:
            n = bits // 8
            v = int.from_bytes(data[off:off + n], "little", signed=index in _SIGNED)
            off += n
            if index == P.CONTROLWORD:
                self._controlword(v)
            else:
                self.od[(index, sub)] = v
        if self.state is P.State.OPERATION_ENABLED:
            self.targets.append(self.od[(P.TARGET_POSITION, 0)])

    def _controlword(self, cw: int) -> None:
        prev, self.controlword = self.controlword, cw
        st, S = self.state, P.State
        if st is S.FAULT:
            if cw & 0x80 and not prev & 0x80:
                self.state, self.fault_bits = S.SWITCH_ON_DISABLED, 0
            return
        if cw & 0x82 == 0x00:
            new = S.SWITCH_ON_DISABLED
        elif cw & 0x86 == 0x02:
            new = S.QUICK_STOP_ACTIVE if st in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE) else S.SWITCH_ON_DISABLED
        elif cw & 0x87 == 0x06:
            new = S.READY_TO_SWITCH_ON if st in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED,
                                                 S.READY_TO_SWITCH_ON) else st
        elif cw & 0x8F == 0x07:
            new = S.SWITCHED_ON if st in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED, S.SWITCHED_ON) else st
        elif cw & 0x8F == 0x0F:
            new = S.OPERATION_ENABLED if st in (S.SWITCHED_ON, S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED) else st
        else:
            new = st
        if new is S.OPERATION_ENABLED and st is not S.OPERATION_ENABLED:
            if self.nmt != P.HB_OPERATIONAL or self.od[(P.MODES_DISPLAY, 0)] != P.MODE_CSP:
                return
        if new is not S.OPERATION_ENABLED:
            self.ref = self.q                       # power off or quick stop: hold where it is
        self.state = new

    def _sync(self, now: float) -> None:
        """Sample and send the TPDOs, then take the target received since the last SYNC (CSP)."""
        self.syncs += 1
        if self.sync_t is not None and now > self.sync_t:
            if self.state is P.State.OPERATION_ENABLED:
                q, qd = servo_step(self.q, self.qd, self.ref, 0.0, self.omega, now - self.sync_t)
                self.q, self.qd = float(q), float(qd)
            else:
                self.qd = 0.0
        self.sync_t = now
        if self.nmt == P.HB_OPERATIONAL and "tpdo_loss" not in self.injected:
            for comm, mapping in ((P.TPDO1_COMM, P.TPDO1_MAP), (P.TPDO2_COMM, P.TPDO2_MAP)):
                cob = self.od[(comm, 1)]
                if cob & P.PDO_INVALID:
                    continue
                body = b""
                for index, sub, bits in self._mapped(mapping):
                    v, _ = self._read(index, sub)
                    body += (v & ((1 << bits) - 1)).to_bytes(bits // 8, "little")
                self.send(cob & 0x7FF, body)
        if self.state is P.State.OPERATION_ENABLED:
            self.ref = float(self.od[(P.TARGET_POSITION, 0)])
            if abs(self.ref - self.q) > self.od[(0x6065, 0)]:
                self._fault(P.SW_FOLLOWING_ERROR, 0x8611, 0x21)

    def watch_deadline(self) -> float | None:
        """When the watched node's heartbeat is overdue (None: no watch running)."""
        ms = self.od[(P.HEARTBEAT_CONSUMER, 1)] & 0xFFFF
        if not ms or self.watched_t is None:
            return None
        return self.watched_t + ms * 1e-3

    def tick(self, now: float) -> None:
        """The heartbeat consumer (0x1016:1: a watched node silent beyond its time is an EMCY
        0x8130 and a FAULT, the drive holding where it is; the watch then waits for the next
        heartbeat), and heartbeat production (0x1017 ms)."""
        due = self.watch_deadline()
        if due is not None and now > due:
            self.watched_t = None
            self.watch_events += 1
            self._lost_connection()
        period = self.od[(P.HEARTBEAT_PRODUCER, 0)] * 1e-3
        if not period or "heartbeat_loss" in self.injected:
            return
        if self.hb_t is None or now - self.hb_t >= period - 1e-9:
            self.hb_t = now
            self.send(P.HEARTBEAT_BASE + self.node, bytes([self.nmt]))

    def reset_time(self) -> None:
        self.sync_t = self.hb_t = self.watched_t = None


class SimCanNetwork:
    """Simulated drives on their buses. ``buses``: name -> (interface, channel), or a bus object
    already open (a ``LoopbackServerBus``); ``drives``:
    (bus name, SimDrive). Frames other than the drives' (a driver's, a fuzzer's) are ignored by
    the nodes they are not for."""

    def __init__(self, buses: dict[str, tuple[str, str]], drives: list[tuple[str, SimDrive]], clock=None):
        import can

        self.clock = clock
        self._can = can
        self.buses = {name: can.Bus(interface=spec[0], channel=spec[1]) if isinstance(spec, tuple) else spec
                      for name, spec in buses.items()}
        self.drives: dict[str, list[SimDrive]] = {name: [] for name in buses}
        self._lock = threading.Lock()
        for bus, d in drives:
            self.drives[bus].append(d)
            d.send = self._sender(self.buses[bus])
            d.error_frame = self._error_sender(self.buses[bus])
        self.frames = 0

    def _sender(self, bus):
        Message = self._can.Message

        def send(cob, data):
            bus.send(Message(arbitration_id=cob, data=data, is_extended_id=False))
        return send

    def _error_sender(self, bus):
        Message = self._can.Message

        def send(cob, data):
            bus.send(Message(arbitration_id=cob, data=data, is_extended_id=False, is_error_frame=True))
        return send

    def drive(self, bus: str, node: int) -> SimDrive:
        return next(d for d in self.drives[bus] if d.node == node)

    def all_drives(self) -> list[SimDrive]:
        return [d for ds in self.drives.values() for d in ds]

    def pump(self, now: float | None = None) -> int:
        """Handle every frame waiting on every bus, then the heartbeats; the number of frames."""
        if now is None:
            now = self.clock.now() if self.clock is not None else time.monotonic()
        n = 0
        with self._lock:
            for name, bus in self.buses.items():
                drives = self.drives[name]
                while (m := bus.recv(timeout=0.0)) is not None:
                    n += 1
                    if m.is_error_frame or m.is_extended_id or m.is_remote_frame:
                        continue
                    data = bytes(m.data)
                    for d in drives:
                        d.on_frame(m.arbitration_id, data, now)
                for d in drives:
                    d.tick(now)
        self.frames += n
        return n

    @contextlib.contextmanager
    def serving(self, interval_s: float = 0.0005):
        """Answer from a thread (real time) while the block runs: for the driver's blocking
        set-up. The drives' time base restarts before and afterwards."""
        stop = threading.Event()
        for d in self.all_drives():      # no time carried over from the caller's clock
            d.reset_time()

        def run():
            while not stop.is_set():
                if not self.pump(time.monotonic()):
                    time.sleep(interval_s)

        th = threading.Thread(target=run, name="sim-can", daemon=True)
        th.start()
        try:
            yield self
        finally:
            stop.set()
            th.join()
            for d in self.all_drives():
                d.reset_time()

    def run_forever(self, stop: threading.Event | None = None) -> None:
        """Serve on real time until ``stop`` is set: one thread per bus (``serve_bus``)."""
        stop = stop or threading.Event()
        threads = [threading.Thread(target=self.serve_bus, args=(name, stop), name=f"sim-can-{name}", daemon=True)
                   for name in self.buses]
        for th in threads:
            th.start()
        try:
            stop.wait()
        finally:
            stop.set()
            for th in threads:
                th.join(2.0)

    def serve_bus(self, name: str, stop: threading.Event) -> None:
        """Answer the frames of one bus as they arrive (a blocking receive that wakes when the next
        heartbeat is due), on the real clock, until ``stop`` is set."""
        bus, drives = self.buses[name], self.drives[name]
        recv = bus.recv
        # A loopback client stamps its frames with their send time on CLOCK_MONOTONIC (the clock
        # used here): a frame is taken at that instant, as a drive takes a SYNC when it is on the
        # wire. The receive time instead is when this bus's thread got to it, which on a loaded
        # machine lags by milliseconds, differently on each bus: an arm's axes on two buses would
        # sample and follow their targets on different time bases (a reading that no one
        # configuration of the arm had). A frame is taken at its stamp only if that lies within
        # the last STAMP_WINDOW_S before now (an unstamped frame, 0, a foreign client's clock, a
        # stamp ahead of now or garbage: the receive time), and never before the drives' last SYNC
        # (a stamp older than that is taken at the last SYNC's instant: a servo step of 0 s).
        stamped = isinstance(bus, LoopbackServerBus)
        while not stop.is_set():
            now = time.monotonic()
            wait = HEARTBEAT_IDLE_S
            for d in drives:
                period = d.od[(P.HEARTBEAT_PRODUCER, 0)] * 1e-3
                if period and "heartbeat_loss" not in d.injected:
                    wait = min(wait, 0.0 if d.hb_t is None else d.hb_t + period - now)
                due = d.watch_deadline()
                if due is not None:
                    wait = min(wait, due - now + 1e-4)
            try:
                m = recv(timeout=max(wait, 0.0))
            except Exception:          # the bus was shut down under us (close)
                if stop.is_set():
                    return
                raise
            with self._lock:
                now = time.monotonic()
                if m is not None:
                    self.frames += 1
                    if not (m.is_error_frame or m.is_extended_id or m.is_remote_frame):
                        data = bytes(m.data)
                        at = now
                        if stamped and now - STAMP_WINDOW_S <= m.timestamp <= now:
                            at = max(m.timestamp, max((d.sync_t for d in drives if d.sync_t is not None),
                                                      default=m.timestamp))
                        for d in drives:
                            d.on_frame(m.arbitration_id, data, at)
                for d in drives:
                    d.tick(now)

    @contextlib.contextmanager
    def locked(self):
        """Hold off the bus threads (an injection from another thread)."""
        with self._lock:
            yield self

    def close(self) -> None:
        for bus in self.buses.values():
            bus.shutdown()


def network_for(wc, clock=None, bandwidth_hz: float | None = None, buses: dict | None = None) -> SimCanNetwork:
    """Simulated drives for every ``can402`` robot of a validated workcell, at the joints of its
    placement (or zero), on the workcell's buses (``buses``: name -> (interface, channel), or an
    open bus, to override, e.g. a remote server's virtual bus or a loopback server bus)."""
    from bridge import assemble as A

    scene = A.build_scene(wc)
    bw = wc.sim.servo_bandwidth_hz if bandwidth_hz is None else bandwidth_hz
    spec = {b.name: (b.interface, b.channel) for b in wc.can.buses} if wc.can is not None else {}
    spec.update(buses or {})
    drives = []
    for r, q0 in zip(wc.robots, scene.q0):
        if r.device.driver != "can402":
            continue
        for a, q in zip(r.device.axes, q0):
            counts = round((float(q) - a.offset) * a.counts_per_unit())
            drives.append((a.bus, SimDrive(a.node, counts, bw)))
    used = {b for b, _ in drives}
    return SimCanNetwork({k: v for k, v in spec.items() if k in used}, drives, clock)



# ----------------------------------------------------------------------------- sim-can
INJECT_WHAT = (*INJECTIONS, "clear")
_SPEC_HELP = ("expected BUS:NODE:WHAT with WHAT one of " + ", ".join(INJECT_WHAT)
              + " (emcy[:CODE[:REGISTER]]), or kill, each with an optional @SECONDS")
STATUS_PERIOD_S = 5.0


@dataclass(frozen=True)
class CanInjection:
    """One fault injection of ``sim-can``: ``what`` in ``INJECT_WHAT`` or ``kill``; the drive
    (``bus``, ``node``); ``code``/``register`` of an ``emcy``; ``at_s`` s after serving started."""

    what: str
    bus: str | None = None
    node: int | None = None
    code: int = 0x2310
    register: int = 0x03
    at_s: float | None = None
    text: str = ""


def parse_can_injection(text: str) -> CanInjection:
    """A ``sim-can`` injection SPEC (see the module docstring); ValueError saying what is wrong."""
    if not isinstance(text, str):
        raise ValueError(f"{_SPEC_HELP}, found {text!r}")
    raw, at = split_at(text)
    spec = text.strip()
    if raw == "kill":
        return CanInjection("kill", at_s=at, text=spec)
    parts = raw.split(":")
    if len(parts) >= 3 and parts[0] and parts[2] in INJECT_WHAT and (len(parts) == 3 or parts[2] == "emcy"):
        try:
            node = int(parts[1])
            nums = [int(x, 0) for x in parts[3:5]]
        except ValueError:
            raise ValueError(f"{_SPEC_HELP}, found {spec!r}") from None
        if len(parts) <= 5 and 1 <= node <= 127:
            code, register = (nums + [None, None])[:2]
            if code is not None and not 0 < code <= 0xFFFF or register is not None and not 0 <= register <= 0xFF:
                raise ValueError(f"{spec!r}: an EMCY code is 0x0001-0xFFFF and an error register 0x00-0xFF")
            return CanInjection(parts[2], parts[0], node, 0x2310 if code is None else code,
                                0x03 if register is None else register, at, spec)
    raise ValueError(f"{_SPEC_HELP}, found {spec!r}")


def _stderr_log(text: str) -> None:
    sys.stderr.write(f"sim-can: {text}\n")
    sys.stderr.flush()


class SimCanSetupError(ValueError):
    """A bus of the workcell that sim-can cannot serve, or a port it cannot listen on: the
    message names the bus (``path``: its key in the file)."""

    def __init__(self, path: str, message: str):
        super().__init__(message)
        self.path = path


class SimCanServer:
    """``teleop-bridge sim-can``: the workcell's simulated drives in this process, their buses
    served to a bridge in another one (see the module docstring).

    ``SimCanServer(wc)`` checks the buses (SimCanSetupError naming the bus) and builds the drives;
    ``open()`` binds every remote bus's port on 127.0.0.1 (SimCanSetupError: in use, say);
    ``serve(duration, should_stop, injections)`` runs the bus threads; ``close()`` closes every
    websocket (the bridge sees the bus lost), the servers and the buses; ``stats()``."""

    def __init__(self, wc, bandwidth_hz: float | None = None, log: Callable[[str], None] = _stderr_log):
        if not any(r.device.driver == "can402" for r in wc.robots) or wc.can is None:
            raise SimCanSetupError("robots", "no can402 robot: sim-can has nothing to serve")
        self.wc, self.log = wc, log
        used = {a.bus for r in wc.robots if r.device.driver == "can402" for a in r.device.axes}
        self.ports: dict[str, int] = {}
        self._loopback: set[str] = set()
        override = {}
        for j, b in enumerate(wc.can.buses):
            if b.name not in used:
                continue
            where = f"can.buses[{j}]"
            if b.interface == "remote":
                self.ports[b.name] = remote_port(b.channel)
                override[b.name] = ("virtual", f"sim-can/{b.name}/{os.getpid()}")
            elif b.interface == "loopback":
                self.ports[b.name] = loopback_port(b.channel)
                self._loopback.add(b.name)
            elif b.interface == "socketcan" and b.channel.startswith("vcan"):
                pass
            elif b.interface == "virtual":
                raise SimCanSetupError(f"{where}.interface", f"bus {b.name!r}: a virtual bus exists in one process "
                                       "only, a bridge in another could not reach it: give it interface = \"remote\" "
                                       "and channel = \"ws://127.0.0.1:PORT/\", or interface = \"loopback\" and "
                                       "channel = \"tcp://127.0.0.1:PORT\"")
            else:
                raise SimCanSetupError(f"{where}.interface", f"bus {b.name!r} is {b.interface} channel {b.channel!r}: "
                                       "sim-can puts simulated drives only on interface = \"loopback\" "
                                       "(tcp://127.0.0.1:PORT), \"remote\" (ws://127.0.0.1:PORT/) or a SocketCAN "
                                       "vcan*, never on a bus that may carry real drives")
        self._override = override
        self._bandwidth = bandwidth_hz
        self.net: SimCanNetwork | None = None
        self.servers: dict[str, object] = {}
        self.loopbacks: dict[str, object] = {}
        self._server_threads: list[threading.Thread] = []
        self.injections: list[dict] = []
        self.ignored_injections = 0
        self._pending: list[CanInjection] = []
        self._queue: list[CanInjection] = []
        self._queue_lock = threading.Lock()
        self.t_start: float | None = None
        self.elapsed_s: float | None = None
        self.stop_reason: str | None = None
        self.connections: dict[str, int] = {}

    # -- set-up
    def check_injection(self, inj: CanInjection) -> None:
        """ValueError if ``inj`` names a bus or node that is not served here."""
        if inj.what == "kill":
            return
        drives = {(a.bus, a.node) for r in self.wc.robots if r.device.driver == "can402" for a in r.device.axes}
        if (inj.bus, inj.node) not in drives:
            raise ValueError(f"no drive {inj.bus}:{inj.node}; served: "
                             + ", ".join(f"{b}:{n}" for b, n in sorted(drives)))

    def open(self) -> None:
        """Bind every remote and loopback bus's port on 127.0.0.1, then put the drives on their buses."""
        from sim_backends.can_loopback import LoopbackServerBus

        buses = {j: b for j, b in enumerate(self.wc.can.buses) if b.name in self.ports}
        override: dict = dict(self._override)
        try:
            for j, b in buses.items():
                port = self.ports[b.name]
                try:
                    if b.name in self._loopback:
                        override[b.name] = self.loopbacks[b.name] = LoopbackServerBus(port, b.name)
                        continue
                    from can_remote import RemoteServer

                    logging.getLogger("can_remote").setLevel(logging.WARNING)
                    srv = RemoteServer("127.0.0.1", port, interface="virtual", channel=self._override[b.name][1])
                except OSError as exc:
                    raise SimCanSetupError(f"can.buses[{j}].channel", f"bus {b.name!r}: cannot listen on "
                                           f"127.0.0.1:{port}: {exc.strerror or exc}") from None
                self.servers[b.name] = srv
            try:
                self.net = network_for(self.wc, bandwidth_hz=self._bandwidth, buses=override)
            except Exception as exc:      # a vcan interface that is not there (OSError, can.CanError)
                raise SimCanSetupError("can.buses", f"cannot open the drives' buses: {type(exc).__name__}: "
                                       f"{exc}") from None
        except BaseException:
            self.close()
            raise
        for name, srv in self.servers.items():
            th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1}, name=f"sim-can-ws-{name}",
                                  daemon=True)
            th.start()
            self._server_threads.append(th)
        where = [f"{name} on tcp://127.0.0.1:{self.ports[name]} (loopback)" if name in self._loopback else
                 f"{name} on ws://127.0.0.1:{self.ports[name]}/ (python-can-remote)" if name in self.ports else
                 f"{name} on socketcan {dict((b.name, b.channel) for b in self.wc.can.buses)[name]}"
                 for name in self.net.buses]
        self.log("buses: " + ", ".join(where) + " (bound to 127.0.0.1 only)")

    def close(self) -> None:
        """Close every client's websocket, stop the servers and the buses (idempotent)."""
        for srv in self.servers.values():
            for proto in list(srv.clients):
                proto.running = False
                try:
                    proto.close()
                except OSError:
                    pass
            if self._server_threads:      # serve_forever runs: stop it (shutdown waits for it)
                srv.shutdown()
            srv.server_close()
        self.servers.clear()
        self._server_threads.clear()
        for lb in self.loopbacks.values():
            lb.shutdown()              # every client's connection closed (idempotent)
        if self.net is not None:
            net, self.net = self.net, None
            net.close()

    # -- injection
    def submit(self, text: str, source: str = "stdin") -> None:
        """A SPEC from another thread (standard input): parsed, checked, applied by the serve loop."""
        try:
            inj = parse_can_injection(text)
            self.check_injection(inj)
        except ValueError as exc:
            self.ignored_injections += 1
            self.log(f"inject ignored: {exc}")
            return
        with self._queue_lock:
            self._queue.append(inj)

    def apply(self, inj: CanInjection, source: str) -> None:
        el = 0.0 if self.t_start is None else time.monotonic() - self.t_start
        if inj.what == "kill":
            self.log(f"inject {inj.text} ({source}, t={el:.3f} s): exiting at once (os._exit(9)); every "
                     "connection drops")
            os._exit(9)
        with self.net.locked():
            d = self.net.drive(inj.bus, inj.node)
            if inj.what == "clear":
                d.clear()
            else:
                d.inject(inj.what, inj.code, inj.register)
        self.injections.append({"spec": inj.text, "source": source, "t_s": round(el, 6)})
        self.log(f"inject {inj.text} ({source}, t={el:.3f} s)")

    def _injections_due(self, el: float) -> None:
        with self._queue_lock:
            queued, self._queue = self._queue, []
        for inj in queued:
            if inj.at_s is not None and inj.at_s > el:
                self._pending.append(inj)
            else:
                self.apply(inj, "stdin")
        self._pending.sort(key=lambda i: i.at_s)
        while self._pending and self._pending[0].at_s <= el:
            inj = self._pending.pop(0)
            self.apply(inj, f"scheduled @{inj.at_s:g} s")

    # -- serving
    def serve(self, duration: float | None = None, should_stop: Callable[[], object] | None = None,
              injections: Iterable[CanInjection] = ()) -> dict:
        """Serve until ``duration`` s passed or ``should_stop()`` is true; returns ``stats()``."""
        if self.net is None:
            raise RuntimeError("SimCanServer.serve: open() first")
        stop = threading.Event()
        threads = [threading.Thread(target=self.net.serve_bus, args=(name, stop), name=f"sim-can-{name}",
                                    daemon=True) for name in self.net.buses]
        self.t_start = t0 = time.monotonic()
        for inj in injections:
            self.check_injection(inj)
            if inj.at_s is None or inj.at_s <= 0.0:
                self.apply(inj, "--inject")
            else:
                self._pending.append(inj)
        for th in threads:
            th.start()
        n = sum(len(ds) for ds in self.net.drives.values())
        self.log(f"serving {n} drives on {len(self.net.buses)} buses, servo bandwidth "
                 f"{self.net.all_drives()[0].omega / (2 * math.pi):g} Hz; injections on stdin, one SPEC a line")
        next_status = STATUS_PERIOD_S
        seen = {id(d): 0 for d in self.net.all_drives()}
        try:
            while True:
                el = time.monotonic() - t0
                self._log_watch_events(seen, el)
                why = should_stop() if should_stop is not None else None
                if why:
                    self.stop_reason = why if isinstance(why, str) else "stop requested"
                    break
                if duration is not None and el >= duration:
                    break
                self._injections_due(el)
                if el >= next_status:
                    next_status += STATUS_PERIOD_S
                    self.log(f"{el:.0f} s: {self._status()}")
                time.sleep(0.01)
        finally:
            stop.set()
            for th in threads:
                th.join(2.0)
            self.elapsed_s = time.monotonic() - t0
        return self.stats()

    def _clients(self) -> dict[str, int]:
        return {name: len(srv.clients) for name, srv in {**self.servers, **self.loopbacks}.items()}

    def _status(self) -> str:
        states: dict[str, int] = {}
        for d in self.net.all_drives():
            states[d.state.value] = states.get(d.state.value, 0) + 1
        return (f"frames {self.net.frames}; drives " + ", ".join(f"{v} {k}" for k, v in states.items())
                + "; clients " + ", ".join(f"{k} {v}" for k, v in self._clients().items()))

    def _log_watch_events(self, seen: dict, el: float) -> None:
        """One line per bus whose drives faulted on the bridge's missing heartbeat since the last look."""
        net = self.net                  # (None once closed from another thread)
        for bus, ds in (net.drives.items() if net is not None else ()):
            new = [d for d in ds if d.watch_events != seen[id(d)]]
            if not new:
                continue
            for d in new:
                seen[id(d)] = d.watch_events
            e = new[0].od[(P.HEARTBEAT_CONSUMER, 1)]
            self.log(f"t={el:.3f} s: bus {bus}: the bridge's heartbeat (node {(e >> 16) & 0x7F}) stopped for "
                     f"{e & 0xFFFF} ms: node{'s' if len(new) > 1 else ''} {', '.join(str(d.node) for d in new)} FAULT "
                     "(EMCY 0x8130)")

    def stats(self) -> dict:
        """Counters per bus and per drive, the injections, the time served."""
        out = {"elapsed_s": self.elapsed_s, "stopped_by": self.stop_reason,
               "ports": dict(self.ports), "injections": list(self.injections),
               "ignored_injections": self.ignored_injections}
        if self.net is not None:
            out["frames"] = self.net.frames
            out["clients"] = self._clients()
            out["drives"] = {f"{bus}:{d.node}": {"state": d.state.value, "nmt": P.HB_NAMES.get(d.nmt, d.nmt),
                                                 "syncs": d.syncs, "rpdos": d.rpdos, "position": d.position(),
                                                 "injected": sorted(d.injected), "watch_events": d.watch_events}
                             for bus, ds in self.net.drives.items() for d in ds}
        return out
