"""Simulated CiA 402 drives on python-can, the stand-ins for a lab's CAN motor drives.

Each ``SimDrive`` is one CANopen node: NMT (start, stop, pre-operational, resets), an expedited
SDO server for the objects the ``can402`` driver uses (PDO communication and mapping, 0x6060 /
0x6061, 0x1017, 0x6064, 0x606C, 0x6065), the 402 statusword state machine driven by the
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
driver's blocking set-up runs. ``teleop-bridge sim-can`` runs it in its own process.
Positions are int32 counts, velocities counts/s; times are seconds on the clock given.
"""
from __future__ import annotations

import contextlib
import math
import threading
import time

from drivers.can402 import protocol as P
from sim_backends.servo import servo_step

_OBJECT_SIZE = {P.CONTROLWORD: 2, P.STATUSWORD: 2, P.MODES_OF_OPERATION: 1, P.MODES_DISPLAY: 1,
                P.POSITION_ACTUAL: 4, P.VELOCITY_ACTUAL: 4, P.TARGET_POSITION: 4, 0x6065: 4,
                P.HEARTBEAT_PRODUCER: 2}
_SIGNED = {P.MODES_OF_OPERATION, P.MODES_DISPLAY, P.POSITION_ACTUAL, P.VELOCITY_ACTUAL, P.TARGET_POSITION}
_READ_ONLY = {P.STATUSWORD, P.MODES_DISPLAY, P.POSITION_ACTUAL, P.VELOCITY_ACTUAL}
_PDO_COMM = {P.RPDO1_COMM: P.RPDO1_BASE, P.TPDO1_COMM: P.TPDO1_BASE, P.TPDO2_COMM: P.TPDO2_BASE}
_PDO_MAP = {P.RPDO1_MAP: P.RPDO1_COMM, P.TPDO1_MAP: P.TPDO1_COMM, P.TPDO2_MAP: P.TPDO2_COMM}
INJECTIONS = ("following_error", "following_error_bit", "leave_enabled", "emcy", "heartbeat_loss", "tpdo_loss",
              "bus_off")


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
            (P.CONTROLWORD, 0): 0, (P.TARGET_POSITION, 0): int(position), (0x6065, 0): 0x7FFFFFFF,
        }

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

    def _fault(self, bits: int, code: int, register: int) -> None:
        self.state = P.State.FAULT
        self.fault_bits |= bits
        self.ref, self.qd = self.q, 0.0
        self.send(P.EMCY_BASE + self.node, code.to_bytes(2, "little") + bytes([register]) + bytes(5))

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

    def _nmt(self, cmd: int) -> None:
        new = {P.NMT_START: P.HB_OPERATIONAL, P.NMT_STOP: P.HB_STOPPED, P.NMT_PRE_OP: P.HB_PRE_OP,
               P.NMT_RESET_NODE: P.HB_PRE_OP, P.NMT_RESET_COMM: P.HB_PRE_OP}.get(cmd)
        if new is None:
            return
        if cmd in (P.NMT_RESET_NODE, P.NMT_RESET_COMM):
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
        self.od[(index, sub)] = value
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

    def tick(self, now: float) -> None:
        """Heartbeat production (0x1017 ms)."""
        period = self.od[(P.HEARTBEAT_PRODUCER, 0)] * 1e-3
        if not period or "heartbeat_loss" in self.injected:
            return
        if self.hb_t is None or now - self.hb_t >= period - 1e-9:
            self.hb_t = now
            self.send(P.HEARTBEAT_BASE + self.node, bytes([self.nmt]))

    def reset_time(self) -> None:
        self.sync_t = self.hb_t = None


class SimCanNetwork:
    """Simulated drives on their buses. ``buses``: name -> (interface, channel); ``drives``:
    (bus name, SimDrive). Frames other than the drives' (a driver's, a fuzzer's) are ignored by
    the nodes they are not for."""

    def __init__(self, buses: dict[str, tuple[str, str]], drives: list[tuple[str, SimDrive]], clock=None):
        import can

        self.clock = clock
        self._can = can
        self.buses = {name: can.Bus(interface=iface, channel=ch) for name, (iface, ch) in buses.items()}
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
        set-up. The drives' time base restarts afterwards."""
        stop = threading.Event()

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

    def run_forever(self, stop: threading.Event | None = None, interval_s: float = 0.0002) -> None:
        """Serve on real time until ``stop`` is set (``teleop-bridge sim-can``)."""
        stop = stop or threading.Event()
        while not stop.is_set():
            if not self.pump(time.monotonic()):
                time.sleep(interval_s)

    def close(self) -> None:
        for bus in self.buses.values():
            bus.shutdown()


def network_for(wc, clock=None, bandwidth_hz: float | None = None, buses: dict | None = None) -> SimCanNetwork:
    """Simulated drives for every ``can402`` robot of a validated workcell, at the joints of its
    placement (or zero), on the workcell's buses (``buses``: name -> (interface, channel) to
    override, e.g. a remote server's virtual bus)."""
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

