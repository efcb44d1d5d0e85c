"""Driver ``can402``: a robot whose joints are CiA 402 drives in cyclic synchronous position mode
(CSP, 0x6060 = 8) on one or more CAN buses, through python-can.

Set-up (blocking, before the loop; each step has a timeout and an error naming the node, the bus
and the step): ``configure`` opens the buses and, per axis, sends NMT pre-operational, maps
RPDO1 = controlword 0x6040 + target position 0x607A, TPDO1 = statusword 0x6041 + position actual
0x6064 and (``velocity_pdo``) TPDO2 = velocity actual 0x606C, both sent on every SYNC, sets
0x6060 = 8 and checks 0x6061, sets the heartbeat producer 0x1017 and the drive's watch on the
bridge (heartbeat consumer 0x1016:1: node ``can.bridge_node``, ``can.bridge_heartbeat_timeout_s``),
and starts the node (NMT operational, confirmed by its heartbeat). ``activate`` sets the drive's
watch on the bridge, reads each position, sets the target to it and walks the 402 state machine
with PDOs (no jump: the target is the actual position at every step) to SWITCHED ON when the
drives watch the bridge (an enable then takes the last step, 0x0F, once a heartbeat sent since
that enable has gone out on every bus) or to OPERATION ENABLED when not. The SDOs are expedited,
written here on python-can: the ``canopen``
library is not used (its 402 state changes block for up to a second, and the driver needs only a
dozen standard objects, so no EDS file is read).

Each cycle, from the loop, never blocking: ``read`` drains the buses (``recv(timeout=0)``) and
takes the TPDOs that answered the previous SYNC; ``write`` sends each axis its RPDO and each bus one
SYNC: the bridge's loop is the SYNC producer. Every quarter of ``bridge_heartbeat_timeout_s`` the
cycle also carries the bridge's heartbeat on each bus: a bridge that dies or hangs leaves every
drive FAULT (EMCY 0x8130) within that time, not energized at its last target. The watch starts
with the first heartbeat, from the loop, and an orderly deactivate clears it (0x1016:1 = 0) on
every drive it finds de-energized. A cycle whose write did not happen (the bridge
disabled, say) gets its RPDOs (the held target) and SYNC at the next read, so the drives' TPDOs
and the watchdogs keep going. A joint sample is published (new ``seq``, stamped with the read
that took it: its arrival, within one period of the SYNC it answered) only when every axis
answered, and not when that cycle's SYNCs left the robot's buses more than
``can.max_sync_skew_s`` apart (a host pause between two buses' writes: the axes were sampled at
different times, in a pose the robot never held; counted in ``skewed_rounds``, with a notice
at most every 10 s); a TPDO that arrives late is taken in the next read.

Faults, latched until an explicit enable: a heartbeat missing beyond its axis's timeout or one
that says the node left operational, an EMCY (code and error register decoded), a statusword
that leaves OPERATION ENABLED or shows the following-error bit, no TPDO from an axis for
``can.tpdo_missing_syncs`` SYNCs (default 3), a failed send, a bus-off or error-passive error
frame, a ``remote`` bus whose connection closed (receive failed). The snapshot then reports
FAULT with the node and the reason in ``status`` (the bridge's watchdog faults the same cycle),
every axis gets quick-stop (0x02) and its last target (nothing that moves). ``enable`` clears
the latch and walks every axis again (fault reset 0x80 on a rising edge, then the walk), cycle
by cycle; ``not_ready`` says which node is not there yet (a lost ``remote`` bus: restart).

A ``remote`` bus (python-can-remote, a websocket to ``teleop-bridge sim-can`` on 127.0.0.1) is
opened with a bounded wait (``REMOTE_OPEN_TIMEOUT_S``), its socket operations then bounded by
``REMOTE_IO_TIMEOUT_S`` (a send that fails or times out loses the link), and closed within a second.

Bad frames are counted by reason (``bad``) and reported once per burst, and never become a
joint reading: an unknown COB-ID, a wrong DLC, a TPDO whose statusword is no 402 state or whose
position or velocity implies more than the plausible speed, a SYNC from another producer, an
unexpected SDO answer. A frame that passes every check is indistinguishable from the drive's.
"""
from __future__ import annotations

import collections
import math
import time

import numpy as np

from drivers.base import DeviceStatus, OperatingState, SlaveCommand, SlaveDevice, SlaveSnapshot, register

from . import protocol as P
from .settings import Can402Axis, Can402Settings, CanBus, CanSection, sync_wire_s

SETUP_CYCLE_S = 0.002           # the SYNC interval while walking the drives to OPERATION ENABLED in activate
_HB_OPERATIONAL = bytes([P.HB_OPERATIONAL])      # the bridge's heartbeat frame's data


def _power_off(ax) -> int:
    """The controlword that de-energizes an axis: Shutdown (0x06) leaves OPERATION ENABLED, but
    from QUICK STOP ACTIVE only disable voltage (0x00) does (CiA 402)."""
    return P.CW_DISABLE_VOLTAGE if ax.state is P.State.QUICK_STOP_ACTIVE else P.CW_SHUTDOWN


# the 402 states in which a drive's power stage is off (its watch on the bridge may be cleared)
_DEENERGIZED = (P.State.SWITCH_ON_DISABLED, P.State.READY_TO_SWITCH_ON, P.State.SWITCHED_ON,
                P.State.NOT_READY_TO_SWITCH_ON, P.State.FAULT)
PLAUSIBLE_SLACK_S = 0.005       # added to the time since the last sample in the speed plausibility bound
SKEW_NOTICE_INTERVAL_S = 10.0   # s between two "joint reading held back" notices of a robot (with the count since)
REMOTE_OPEN_TIMEOUT_S = 10.0    # a remote bus's connect, websocket upgrade and bus request
# A remote bus's socket operations, once open: a peer that stops reading (hung, stopped, a
# partition) fills the TCP buffers, and python-can-remote's blocking sendall (or a read of a
# half-received frame) would then hold the loop for good. Past this the link is lost (a FAULT).
REMOTE_IO_TIMEOUT_S = 0.05


class CanSetupError(RuntimeError):
    """A set-up step failed: the message names the node, the bus and the step."""


class _Link:
    """One bus of the robot: the python-can bus, and its bad-frame burst. A ``remote`` bus is a
    python-can-remote websocket to ``teleop-bridge sim-can``: opened with a bound wait, and a
    receive that fails (the connection closed) marks the link lost (``lost``: why)."""

    def __init__(self, spec: CanBus):
        self.spec = spec
        self.name = spec.name
        self.bus = None
        self.burst = 0
        self.lost: str | None = None
        self._message = None
        self._batched = spec.interface == "loopback"     # a cycle's frames leave in one write (flush)
        self._streamed = spec.interface in ("remote", "loopback")

    def open(self) -> None:
        import can

        self._message = can.Message
        if self.spec.interface == "loopback":
            from .loopback import LoopbackBus

            try:
                self.bus = LoopbackBus(self.spec.channel, connect_timeout=REMOTE_OPEN_TIMEOUT_S,
                                       io_timeout=REMOTE_IO_TIMEOUT_S)
            except (can.CanError, ValueError) as exc:
                raise CanSetupError(f"bus {self.name}: cannot open loopback channel {self.spec.channel!r}: "
                                    f"{exc}") from None
            return
        if self.spec.interface == "remote":
            self.bus = self._open_remote(can)
            self._bound_io(self.bus)
            return
        kw = {} if self.spec.interface == "virtual" else {"bitrate": self.spec.bitrate}
        try:
            self.bus = can.Bus(interface=self.spec.interface, channel=self.spec.channel, **kw)
        except Exception as exc:   # can.CanError, OSError (no such device), ImportError (an interface's module)
            raise CanSetupError(f"bus {self.name}: cannot open {self.spec.interface} channel "
                                f"{self.spec.channel!r}: {exc}") from None

    def _open_remote(self, can):
        """can.Bus(interface="remote") in a thread, waited for at most REMOTE_OPEN_TIMEOUT_S (the
        websocket upgrade itself has no timeout: a server that accepts and never answers would
        block configure)."""
        import threading

        url = self.spec.channel
        box: dict = {}

        def connect():
            try:
                box["bus"] = can.Bus(interface="remote", channel=url)
            except Exception as exc:
                box["error"] = exc
        th = threading.Thread(target=connect, name=f"can-remote-{self.name}", daemon=True)
        th.start()
        th.join(REMOTE_OPEN_TIMEOUT_S)
        where = f"bus {self.name}: cannot open remote channel {url!r}"
        if th.is_alive():
            raise CanSetupError(f"{where}: no answer within {REMOTE_OPEN_TIMEOUT_S:g} s")
        exc = box.get("error")
        if exc is None:
            return box["bus"]
        if isinstance(exc, can.CanInterfaceNotImplementedError) or isinstance(exc, ImportError):
            raise CanSetupError(f"{where}: python-can-remote is not installed (pip install python-can-remote)")
        if isinstance(exc, ConnectionRefusedError):
            raise CanSetupError(f"{where}: nothing listens there (is teleop-bridge sim-can running on this "
                                "workcell file?)")
        raise CanSetupError(f"{where}: {type(exc).__name__}: {exc}")

    @staticmethod
    def _bound_io(bus) -> None:
        """Every later send or receive on a remote bus's socket waits at most REMOTE_IO_TIMEOUT_S.
        The kernel's SO_SNDTIMEO / SO_RCVTIMEO, not ``settimeout``: the socket stays in blocking
        mode, so a call is still one syscall (``settimeout`` adds a poll and a second release of
        the GIL to each of the cycle's sends; measured, the loop then missed its 50 ms watchdog in
        the sim-can end-to-end test)."""
        import socket
        import struct

        sock = getattr(bus, "socket", None)
        if sock is not None:
            sec = int(REMOTE_IO_TIMEOUT_S)
            tv = struct.pack("ll", sec, int(round((REMOTE_IO_TIMEOUT_S - sec) * 1e6)))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, tv)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, tv)

    def send(self, cob_id: int, data: bytes) -> None:
        if self.lost is not None:
            raise ConnectionError(self.lost)
        try:
            if self._batched:
                self.bus.send_frame(cob_id, data)
            else:
                self.bus.send(self._message(arbitration_id=cob_id, data=data, is_extended_id=False))
        except Exception as exc:
            if self._streamed:
                # a stream send that failed or timed out may have sent part of a frame: the
                # stream is unusable, and the next send must not wait again
                self.lost = f"send failed: {type(exc).__name__}: {exc or 'timed out'}"
            raise

    def hold(self) -> None:
        """A loopback bus keeps the next sends for one write at ``flush``; others send at once."""
        if self._batched and self.lost is None:
            self.bus.hold()

    def discard(self) -> None:
        """Drop whatever a loopback bus holds and end its hold (after a failed cycle)."""
        if self._batched and self.bus is not None:
            self.bus.discard()

    def flush(self) -> None:
        if not self._batched:
            return
        if self.lost is not None:
            raise ConnectionError(self.lost)
        try:
            self.bus.flush()
        except Exception as exc:
            self.lost = f"send failed: {type(exc).__name__}: {exc or 'timed out'}"
            raise

    def drain(self) -> list:
        out = []
        if self.lost is not None:
            return out
        if self._batched:
            try:
                return self.bus.drain()
            except Exception as exc:   # the connection closed or failed
                self.lost = f"receive failed: {type(exc).__name__}: {exc}"
                return out
        recv = self.bus.recv
        while True:
            try:
                m = recv(timeout=0.0)
            except Exception as exc:   # remote: the websocket closed (WebsocketClosed), a server error
                self.lost = f"receive failed: {type(exc).__name__}: {exc}"
                return out
            if m is None:
                return out
            out.append(m)

    def close(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            close_bus(bus)


def close_bus(bus) -> None:
    """Shut a python-can bus down; a remote one (``RemoteBus.shutdown`` waits without a bound for
    the server to close its side) is given at most 1 s, then its socket is closed."""
    import can

    if not hasattr(bus, "remote_protocol"):
        bus.shutdown()
        return
    try:
        bus.remote_protocol.close()
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            bus.remote_protocol.recv(0.05)
    except Exception:           # WebsocketClosed: the server closed its side; or the socket is gone
        pass
    finally:
        try:
            bus.socket.close()
        except OSError:
            pass
        can.BusABC.shutdown(bus)


class _Axis:
    """One joint's drive: conversion, the latest PDO data, the heartbeat, the state walk."""

    def __init__(self, j: int, spec: Can402Axis, link: _Link, joint_type: str, settings: Can402Settings):
        self.j, self.spec, self.link, self.node = j, spec, link, spec.node
        self.k = spec.counts_per_unit()                 # counts per rad or m, signed
        self.offset = spec.offset
        speed = settings.plausible_speed_m_s if joint_type == "P" else settings.plausible_speed_rad_s
        self.plausible_counts_s = speed * abs(self.k)
        self.label = f"node {spec.node} on bus {link.name} (joint {j + 1})"
        self.statusword = None          # last accepted
        self.state: P.State | None = None
        self.position = 0               # counts, last accepted
        self.velocity = 0               # counts/s
        self.sample_t = None            # time of the last accepted TPDO1 (plausibility bound)
        self.fresh = False              # a TPDO1 accepted since the last resolution
        self.missing = 0                # SYNCs in a row without a TPDO1
        self.hb_t = None                # time of the last heartbeat
        self.hb_state = None
        self.target = 0                 # counts, sent in the RPDO
        self.controlword = P.CW_SHUTDOWN

    def to_si(self, counts: float) -> float:
        return self.offset + counts / self.k

    def to_counts(self, q: float) -> int:
        c = round((q - self.offset) * self.k)
        if not P.INT32_MIN <= c <= P.INT32_MAX:
            raise ValueError(f"{self.label}: target {q:g} is {c} counts, outside int32")
        return c


@register("slave", "can402")
class Can402Slave(SlaveDevice):
    """A robot of CiA 402 CSP drives on CAN; see the module docstring."""

    def __init__(self, name: str, n_joints: int, settings: Can402Settings, zenoh=None, can: CanSection | None = None,
                 clock=None, workcell_name: str = "teleop-bridge", base_dir=None, joint_types=None):
        super().__init__(name)
        if can is None:
            raise ValueError(f"{name}: driver can402 needs the workcell's [can] section")
        self.n_joints = int(n_joints)
        if len(settings.axes) != self.n_joints:
            raise ValueError(f"{name}: {len(settings.axes)} axes for {self.n_joints} joints")
        self.settings, self.can = settings, can
        buses = {b.name: b for b in can.buses}
        self.links: dict[str, _Link] = {}
        types = list(joint_types) if joint_types is not None else [
            "P" if a.lead_m is not None else "R" for a in settings.axes]
        self.axes: list[_Axis] = []
        for j, a in enumerate(settings.axes):
            if a.bus not in buses:
                raise ValueError(f"{name}: axis {j + 1}: no bus {a.bus!r} in [can]")
            link = self.links.setdefault(a.bus, _Link(buses[a.bus]))
            self.axes.append(_Axis(j, a, link, types[j], settings))
        # the axes of each bus, in joint order: a cycle's frames are sent bus by bus
        self._link_axes = [(link, [ax for ax in self.axes if ax.link is link]) for link in self.links.values()]
        self._handlers: dict[tuple[str, int], tuple] = {}
        for ax in self.axes:
            n, b = ax.node, ax.link.name
            self._handlers[(b, P.TPDO1_BASE + n)] = (self._tpdo1, ax)
            self._handlers[(b, P.TPDO2_BASE + n)] = (self._tpdo2, ax)
            self._handlers[(b, P.HEARTBEAT_BASE + n)] = (self._heartbeat, ax)
            self._handlers[(b, P.EMCY_BASE + n)] = (self._emcy, ax)
        self._watched = can.bridge_consumer_ms > 0
        if self._watched:
            for link in self.links.values():
                self._handlers[(link.name, P.HEARTBEAT_BASE + can.bridge_node)] = (self._foreign_heartbeat, link)
        self.bad: collections.Counter = collections.Counter()     # (bus, reason) -> frames
        self._notices: list[str] = []
        self._fault: str | None = None
        self._fault_published = False
        self._running = False           # every axis in OPERATION ENABLED, commands followed
        self._walking = False           # walking the axes to OPERATION ENABLED (enable)
        self._reset_edge = False
        self._loop_started = False
        self._pending_sync = False      # the SYNC of this cycle is still to be sent
        self._syncs = 0                 # SYNCs sent since the last resolution
        self._sync_t = 0.0
        # how far apart (s, monotonic) the last cycle's SYNCs left this robot's buses, and the
        # complete readings held back since because that was more than can.max_sync_skew_s
        self._sync_skew = 0.0
        self.skewed_rounds = 0
        self._skew_noticed: tuple[float, int] | None = None   # (when, skewed_rounds then) of the last notice
        # what the skew is measured with: none on python-can ``virtual`` buses only, which sim-can
        # serves in this process at the simulated instant of the cycle (no wire, no skew)
        self._skew_clock = None if all(link.spec.interface == "virtual" for link in self.links.values()) \
            else time.monotonic
        # On a real bus (SocketCAN, a USB adapter) the write is not the wire: an arm with more axes
        # on one bus than the other is split by the RPDOs queued ahead of each SYNC every cycle.
        # Each bus's SYNC instant is its write plus that wire time.
        self._wire_s = {link.name: sync_wire_s(link.spec, len(axes)) for link, axes in self._link_axes}
        self._write_t = 0.0
        self._stamp = 0.0
        self._seq = 0
        self._position = np.full(self.n_joints, np.nan)
        self._velocity = np.zeros(self.n_joints)
        self._prev = None               # (stamp, counts) of the last sample (velocity without TPDO2)
        self.syncs_sent = 0
        self.rpdos_sent = 0
        self._sdo_wait: tuple | None = None   # (bus, cob) an SDO answer is awaited on
        # the bridge's own heartbeat, which every drive watches (0x1016:1): sent from the loop only
        self._hb_cob = P.HEARTBEAT_BASE + can.bridge_node
        self._hb_period = can.bridge_heartbeat_ms * 1e-3
        self._hb_next: float | None = None    # when the next one is due (None: at the next cycle)
        self._configured = False              # configure finished (a boot-up heartbeat after it: a reboot)
        self._rebooted: set[str] = set()      # axes that rebooted since configure (latched)
        self._foreign: str | None = None      # another device heard on the bridge's node (until configure)
        self._watch_armed = False             # a heartbeat went out on every bus since the last enable
        self._beat_sent = False               # a heartbeat went out on some bus since the last activate
        self._failed_links: set[str] = set()  # the buses whose last cycle's send failed
        self.heartbeats_sent = 0

    # ------------------------------------------------------------------ set-up (blocking)
    def on_configure(self) -> None:
        """Open the buses; per axis: NMT pre-operational, PDO mapping, CSP mode, heartbeat, NMT start."""
        self._new_run()
        self._configured = False
        self._rebooted = set()
        self._foreign = None
        for link in self.links.values():
            link.open()
        t = self.can.sdo_timeout_s
        for ax in self.axes:
            n = ax.node
            self._nmt(ax, P.NMT_PRE_OP)
            steps = [
                (P.RPDO1_COMM, 1, P.PDO_INVALID | (P.RPDO1_BASE + n), 4, "RPDO1 disable"),
                (P.RPDO1_MAP, 0, 0, 1, "RPDO1 mapping clear"),
                (P.RPDO1_MAP, 1, P.mapping_entry(P.CONTROLWORD, 0, 16), 4, "RPDO1 mapping 0x6040"),
                (P.RPDO1_MAP, 2, P.mapping_entry(P.TARGET_POSITION, 0, 32), 4, "RPDO1 mapping 0x607A"),
                (P.RPDO1_MAP, 0, 2, 1, "RPDO1 mapping count"),
                (P.RPDO1_COMM, 2, P.SYNC_EVERY, 1, "RPDO1 transmission type"),
                (P.RPDO1_COMM, 1, P.RPDO1_BASE + n, 4, "RPDO1 enable"),
                (P.TPDO1_COMM, 1, P.PDO_INVALID | (P.TPDO1_BASE + n), 4, "TPDO1 disable"),
                (P.TPDO1_MAP, 0, 0, 1, "TPDO1 mapping clear"),
                (P.TPDO1_MAP, 1, P.mapping_entry(P.STATUSWORD, 0, 16), 4, "TPDO1 mapping 0x6041"),
                (P.TPDO1_MAP, 2, P.mapping_entry(P.POSITION_ACTUAL, 0, 32), 4, "TPDO1 mapping 0x6064"),
                (P.TPDO1_MAP, 0, 2, 1, "TPDO1 mapping count"),
                (P.TPDO1_COMM, 2, P.SYNC_EVERY, 1, "TPDO1 transmission type (every SYNC)"),
                (P.TPDO1_COMM, 1, P.TPDO1_BASE + n, 4, "TPDO1 enable"),
                (P.TPDO2_COMM, 1, P.PDO_INVALID | (P.TPDO2_BASE + n), 4, "TPDO2 disable"),
            ]
            if self.settings.velocity_pdo:
                steps += [
                    (P.TPDO2_MAP, 0, 0, 1, "TPDO2 mapping clear"),
                    (P.TPDO2_MAP, 1, P.mapping_entry(P.VELOCITY_ACTUAL, 0, 32), 4, "TPDO2 mapping 0x606C"),
                    (P.TPDO2_MAP, 0, 1, 1, "TPDO2 mapping count"),
                    (P.TPDO2_COMM, 2, P.SYNC_EVERY, 1, "TPDO2 transmission type (every SYNC)"),
                    (P.TPDO2_COMM, 1, P.TPDO2_BASE + n, 4, "TPDO2 enable"),
                ]
            steps += [(P.MODES_OF_OPERATION, 0, P.MODE_CSP, 1, "mode of operation 0x6060 = 8 (CSP)"),
                      (P.HEARTBEAT_PRODUCER, 0, ax.spec.heartbeat_ms, 2,
                       f"heartbeat producer 0x1017 = {ax.spec.heartbeat_ms} ms")]
            if self._watched:
                # what the drive does when the bridge's heartbeat stops: a fault (power stage off),
                # staying NMT operational (so that an enable recovers, without a restart)
                steps += [(P.ABORT_CONNECTION, 0, P.ABORT_FAULT, 2, "abort connection option 0x6007 = 1 (fault)"),
                          (P.ERROR_BEHAVIOUR, 1, P.ERROR_BEHAVIOUR_KEEP, 1,
                           "communication error behaviour 0x1029:1 = 1 (NMT state unchanged)")]
            for index, sub, value, size, what in steps:
                self._sdo_write(ax, index, sub, value, size, what, t)
            mode = self._sdo_read(ax, P.MODES_DISPLAY, 0, "mode display 0x6061", t)
            mode = mode - 256 if mode > 127 else mode
            if mode != P.MODE_CSP:
                raise CanSetupError(f"{ax.label}: mode of operation display 0x6061 is {mode} after setting 0x6060 "
                                    "= 8: the drive does not run cyclic synchronous position (CSP)")
        for ax in self.axes:
            ax.hb_state = None
            self._nmt(ax, P.NMT_START)
        self._wait(lambda: all(ax.hb_state == P.HB_OPERATIONAL for ax in self.axes), self.can.state_timeout_s,
                   lambda: "NMT start: no heartbeat saying operational from " + ", ".join(
                       f"{ax.label} (last: {P.HB_NAMES.get(ax.hb_state, 'none') if ax.hb_state is not None else 'none'})"
                       for ax in self.axes if ax.hb_state != P.HB_OPERATIONAL)
                   + f" within {self.can.state_timeout_s:g} s")
        self._configured = True

    def _consumer_step(self, ms: int) -> tuple:
        """The SDO step that sets (ms > 0) or clears (0) the drive's watch on the bridge's
        heartbeat. The watch starts with the first heartbeat, which the loop sends: the set-up
        and the wait before the loop starts are not watched."""
        node = self.can.bridge_node
        return (P.HEARTBEAT_CONSUMER, 1, (node << 16) | ms if ms else 0, 4,
                f"heartbeat consumer 0x1016:1 = node {node}, {ms} ms (the drive watches the bridge)" if ms else
                "heartbeat consumer 0x1016:1 = 0 (the drive no longer watches the bridge)")

    def on_activate(self) -> None:
        """Target = actual position on every axis, then the 402 walk to OPERATION ENABLED by PDOs."""
        for ax in self.axes:
            # the drive's watch on the bridge, set here (not only in configure: a deactivate clears it)
            self._sdo_write(ax, *self._consumer_step(self.can.bridge_consumer_ms), self.can.sdo_timeout_s)
            pos = self._sdo_read(ax, P.POSITION_ACTUAL, 0, "position actual 0x6064", self.can.sdo_timeout_s)
            ax.position = ax.target = pos - (1 << 32) if pos >= 1 << 31 else pos
        if self._foreign is not None:       # heard in the set-up: the reset below must not hide it
            raise CanSetupError(self._foreign)
        self._fault = None
        self.status = DeviceStatus()
        self._begin_walk()
        t_end = time.monotonic() + self.can.state_timeout_s
        goal = "SWITCHED ON" if self._watched else "OPERATION ENABLED"
        while True:
            now = time.monotonic()
            self._poll(now)
            self._resolve(now, setup=True)
            if self._fault is not None:
                raise CanSetupError(f"while enabling: {self._fault}")
            self._walk_step()
            if not self._walking:
                break
            if self._watched and self._waiting_for_watch():
                self._walking = False   # the rest of the walk is the bridge's enable (on_request_state)
                break
            if now > t_end:
                raise CanSetupError(f"402 state walk to {goal} timed out after {self.can.state_timeout_s:g} s: "
                                    + self._walk_report())
            self._send_cycle(now)
            time.sleep(SETUP_CYCLE_S)
        self._loop_started = False

    def _new_run(self) -> None:
        """Before a configure or an activate: no loop yet, no heartbeat sent, the watch not armed."""
        self._loop_started = self._watch_armed = self._beat_sent = False
        self._hb_next = None
        self._failed_links = set()

    def _waiting_for_watch(self) -> bool:
        """Every axis at SWITCHED ON (or beyond), held there until the drives watch the bridge."""
        return all(ax.state in (P.State.SWITCHED_ON, P.State.OPERATION_ENABLED) for ax in self.axes)

    def _walk_report(self) -> str:
        goal = (P.State.SWITCHED_ON, P.State.OPERATION_ENABLED) if self._watched and not self._watch_armed else \
            (P.State.OPERATION_ENABLED,)
        return ", ".join(f"{ax.label} in {ax.state.value if ax.state else 'no statusword'} "
                         f"(controlword 0x{ax.controlword:04X} sent)"
                         for ax in self.axes if ax.state not in goal)

    def _nmt(self, ax: _Axis, command: int) -> None:
        try:
            ax.link.send(P.NMT_ID, bytes([command, ax.node]))
        except Exception as exc:
            raise CanSetupError(f"{ax.label}: NMT 0x{command:02X}: send failed: {exc}") from None

    def _sdo(self, ax: _Axis, request: bytes, what: str, timeout: float) -> bytes:
        cob = P.SDO_TX_BASE + ax.node
        try:
            ax.link.send(P.SDO_RX_BASE + ax.node, request)
        except Exception as exc:
            raise CanSetupError(f"{ax.label}: SDO {what}: send failed: {exc}") from None
        t_end = time.monotonic() + timeout
        while True:
            left = t_end - time.monotonic()
            if left <= 0.0:
                raise CanSetupError(f"{ax.label}: SDO {what}: no answer within {timeout:g} s")
            m = ax.link.bus.recv(timeout=min(left, 0.05))
            if m is None:
                continue
            if not m.is_error_frame and not m.is_extended_id and m.arbitration_id == cob and len(m.data) == 8 \
                    and m.data[1] == request[1] and m.data[2] == request[2] and m.data[3] == request[3]:
                data = bytes(m.data)
                if data[0] == P.SDO_ABORT:
                    code = int.from_bytes(data[4:8], "little")
                    raise CanSetupError(f"{ax.label}: SDO {what}: aborted {P.abort_text(code)}")
                return data
            self._frame(ax.link, m, time.monotonic())

    def _sdo_write(self, ax, index, sub, value, size, what, timeout) -> None:
        data = self._sdo(ax, P.sdo_download(index, sub, value, size), f"write 0x{index:04X}:{sub:02X} ({what})",
                         timeout)
        if data[0] != 0x60:
            raise CanSetupError(f"{ax.label}: SDO write 0x{index:04X}:{sub:02X} ({what}): unexpected answer "
                                f"0x{data[0]:02X}")

    def _sdo_read(self, ax, index, sub, what, timeout) -> int:
        data = self._sdo(ax, P.sdo_upload(index, sub), f"read 0x{index:04X}:{sub:02X} ({what})", timeout)
        cs = data[0]
        if cs & 0xE0 != 0x40 or not cs & 0x02:
            raise CanSetupError(f"{ax.label}: SDO read 0x{index:04X}:{sub:02X} ({what}): not an expedited answer "
                                f"(0x{cs:02X})")
        n = 4 - ((cs >> 2) & 3) if cs & 0x01 else 4
        return int.from_bytes(data[4:4 + n], "little")

    def _wait(self, pred, timeout: float, why) -> None:
        t_end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > t_end:
                raise CanSetupError(why())
            for link in self.links.values():
                m = link.bus.recv(timeout=0.005)
                if m is not None:
                    self._frame(link, m, time.monotonic())

    # ------------------------------------------------------------------ frames in
    def _poll(self, now: float) -> None:
        for link in self.links.values():
            lost = link.lost
            frames = link.drain()
            if link.lost is not lost:
                self._trip(f"bus {link.name}: {link.lost} (the connection to {link.spec.channel} is lost; restart "
                           "the bridge)")
            bad_before = sum(v for (b, _), v in self.bad.items() if b == link.name)
            for m in frames:
                self._frame(link, m, now)
            bad_after = sum(v for (b, _), v in self.bad.items() if b == link.name)
            if bad_after == bad_before and link.burst:
                if link.burst > 1:
                    self._notices.append(f"bus {link.name}: {link.burst} bad frames in that burst")
                link.burst = 0

    def _bad(self, link: _Link, reason: str, cob: int) -> None:
        self.bad[(link.name, reason)] += 1
        if link.burst == 0:
            self._notices.append(f"bus {link.name}: frame 0x{cob:03X} rejected ({reason}); never used as a "
                                 "reading, later ones are counted")
        link.burst += 1

    def _frame(self, link: _Link, m, now: float) -> None:
        cob = m.arbitration_id
        if m.is_error_frame:
            problem = P.error_frame_problem(cob, bytes(m.data))
            if problem is not None:
                self._trip(f"bus {link.name}: {problem} (controller error frame)")
            else:
                self._bad(link, "error frame", cob)
            return
        if m.is_extended_id or m.is_remote_frame:
            return self._bad(link, "extended or remote frame", cob)
        h = self._handlers.get((link.name, cob))
        if h is not None:
            return h[0](h[1], bytes(m.data), now)
        if cob == P.SYNC_ID:
            return self._bad(link, "SYNC from another producer", cob)
        if P.SDO_TX_BASE < cob < P.SDO_TX_BASE + 128:
            return self._bad(link, "unexpected SDO answer", cob)
        self._bad(link, "unknown COB-ID", cob)

    def _tpdo1(self, ax: _Axis, data: bytes, now: float) -> None:
        if len(data) != 6:
            return self._bad(ax.link, "wrong DLC", P.TPDO1_BASE + ax.node)
        sw, pos = P.decode_tpdo1(data)
        st = P.state_of(sw)
        if st is None:
            return self._bad(ax.link, "garbage TPDO (statusword is no 402 state)", P.TPDO1_BASE + ax.node)
        if ax.sample_t is not None:
            bound = ax.plausible_counts_s * (max(now - ax.sample_t, 0.0) + PLAUSIBLE_SLACK_S)
            if abs(pos - ax.position) > bound:
                return self._bad(ax.link, "garbage TPDO (implausible position jump)", P.TPDO1_BASE + ax.node)
        ax.statusword, ax.state, ax.position, ax.sample_t, ax.fresh = sw, st, pos, now, True
        if self._running and self._fault is None:
            if st is not P.State.OPERATION_ENABLED:
                self._trip(f"{ax.label}: statusword 0x{sw:04X} ({st.value}): left OPERATION ENABLED")
            elif sw & P.SW_FOLLOWING_ERROR:
                self._trip(f"{ax.label}: following error (statusword 0x{sw:04X}, bit 13)")

    def _tpdo2(self, ax: _Axis, data: bytes, now: float) -> None:
        if not self.settings.velocity_pdo:
            return self._bad(ax.link, "TPDO2 not configured", P.TPDO2_BASE + ax.node)
        if len(data) != 4:
            return self._bad(ax.link, "wrong DLC", P.TPDO2_BASE + ax.node)
        v = P.decode_tpdo2(data)
        if abs(v) > 2.0 * ax.plausible_counts_s:
            return self._bad(ax.link, "garbage TPDO (implausible velocity)", P.TPDO2_BASE + ax.node)
        ax.velocity = v

    def _foreign_heartbeat(self, link: _Link, data: bytes, now: float) -> None:
        # the bridge never receives its own frames: this is another device on the bridge's node
        self._bad(link, "a heartbeat on the bridge's node", self._hb_cob)
        self._foreign = (f"bus {link.name}: another device sends heartbeats as node {self.can.bridge_node}, the "
                         "bridge's own (can.bridge_node): the drives' watch on the bridge cannot be trusted; find it "
                         "or give the bridge another node")
        self._trip(self._foreign)

    def _heartbeat(self, ax: _Axis, data: bytes, now: float) -> None:
        if len(data) != 1:
            return self._bad(ax.link, "wrong DLC", P.HEARTBEAT_BASE + ax.node)
        state = data[0] & 0x7F
        if state not in P.HB_NAMES:
            return self._bad(ax.link, "garbage heartbeat", P.HEARTBEAT_BASE + ax.node)
        ax.hb_t, ax.hb_state = now, state
        if state == P.HB_BOOTUP and self._configured:
            # the drive rebooted: its configuration (PDOs, CSP, its watch on the bridge) is gone,
            # and an enable would energize it unwatched; only a restart (configure) clears this
            self._rebooted.add(ax.label)
            self._trip(f"{ax.label}: rebooted (boot-up heartbeat): its configuration and its watch on the bridge "
                       "are gone; restart the bridge")
        if (self._running or self._walking) and self._loop_started and state != P.HB_OPERATIONAL:
            self._trip(f"{ax.label}: left NMT operational (heartbeat says {P.HB_NAMES[state]})")

    def _emcy(self, ax: _Axis, data: bytes, now: float) -> None:
        if len(data) != 8:
            return self._bad(ax.link, "wrong DLC", P.EMCY_BASE + ax.node)
        code, reg = int.from_bytes(data[0:2], "little"), data[2]
        if code == 0:
            self._notices.append(f"{ax.label}: EMCY error reset")
            return
        self._trip(f"{ax.label}: EMCY {P.emcy_text(code, reg)}")

    # ------------------------------------------------------------------ faults and the walk
    def _trip(self, reason: str) -> None:
        """Latch a FAULT (the first reason is kept): every axis quick-stop, targets frozen."""
        if self._fault is None:
            self._fault = reason
            self.status = DeviceStatus(False, reason)
            self._notices.append(f"FAULT: {reason}; every drive told to quick-stop; enable to recover")
        self._running = self._walking = False
        for ax in self.axes:
            ax.controlword = P.CW_QUICK_STOP

    def _begin_walk(self) -> None:
        self._walking, self._running, self._reset_edge = True, False, False
        # the drives may have stopped watching (a lapse, a bus that failed): each enable energizes
        # them only after a heartbeat went out on every bus since (the next cycle's)
        self._watch_armed = False
        self._hb_next = None

    def _walk_step(self) -> None:
        """One step of every axis towards OPERATION ENABLED, target = actual (no jump). While the
        drives may not watch the bridge (no heartbeat has gone out on every bus since the set-up or
        the last enable), an axis stops at SWITCHED ON: no drive is energized unwatched."""
        done = True
        self._reset_edge = not self._reset_edge
        hold = self._watched and not self._watch_armed
        for ax in self.axes:
            ax.target = ax.position
            if ax.state is P.State.OPERATION_ENABLED:
                ax.controlword = P.CW_ENABLE_OPERATION
                continue
            done = False
            if ax.state is not None:
                cw = P.next_controlword(ax.state, self._reset_edge)
                if cw == P.CW_ENABLE_OPERATION and hold:
                    cw = P.CW_SWITCH_ON
                if cw is not None:
                    ax.controlword = cw
        if done:
            self._walking, self._running = False, True

    def _resolve(self, now: float, setup: bool = False) -> bool:
        """After a drain: per axis, was there a TPDO since the last SYNCs? Heartbeats in time?
        True if every axis answered (a complete sample)."""
        complete = True
        for ax in self.axes:
            if ax.fresh:
                ax.missing = 0
            else:
                complete = False
                ax.missing += self._syncs
            ax.fresh = False
            if setup:
                continue
            if ax.missing >= self.can.tpdo_missing_syncs and (self._running or self._walking):
                self._trip(f"{ax.label}: no TPDO for {ax.missing} SYNCs")
            if ax.hb_t is not None and now - ax.hb_t > ax.spec.heartbeat_timeout_s:
                self._trip(f"{ax.label}: heartbeat lost (none for {(now - ax.hb_t) * 1e3:.1f} ms, timeout "
                           f"{ax.spec.heartbeat_timeout_s * 1e3:.0f} ms)")
        self._syncs = 0
        return complete

    # ------------------------------------------------------------------ frames out
    def _send_cycle(self, now: float) -> None:
        """Per bus: its axes' RPDOs, then its SYNC (one write on a loopback bus). A bus whose
        send fails trips the robot at once (every axis quick-stop) and the other buses still get
        theirs this cycle: a lost bus never keeps the drives on the arm's other bus from the
        quick-stop (review F1). RuntimeError (the fault) after every bus had its turn."""
        failed = None
        # The bridge's heartbeat, from the loop only (the drives' watch starts with the first one),
        # after the bus's SYNC: a bus whose RPDOs or SYNC did not go out gets no heartbeat either.
        beat = self._loop_started and self._hb_period > 0.0 and (self._hb_next is None or now >= self._hb_next - 1e-6)
        if beat:
            self._hb_next = now + self._hb_period
        self._failed_links.clear()
        first = last = None            # the earliest and the latest bus's SYNC instant (monotonic)
        for link, axes in self._link_axes:
            at = None                  # the axis being sent; "sync", "flush" after them (for the message)
            try:
                link.hold()
                for at in axes:
                    link.send(P.RPDO1_BASE + at.node, P.encode_rpdo(at.controlword, at.target))
                    self.rpdos_sent += 1
                at = "sync"
                link.send(P.SYNC_ID, b"")
                if self._skew_clock is not None:   # the SYNC's instant (a loopback frame's stamp)
                    at_s = self._skew_clock() + self._wire_s[link.name]
                    first = at_s if first is None else min(first, at_s)
                    last = at_s if last is None else max(last, at_s)
                self.syncs_sent += 1
                if beat:
                    at = "heartbeat"
                    link.send(self._hb_cob, _HB_OPERATIONAL)
                at = "flush"
                link.flush()
                if beat:
                    self.heartbeats_sent += 1
                    self._beat_sent = True
            except Exception as exc:   # can.CanError, OSError (ENOBUFS on a full SocketCAN queue), a lost link
                link.discard()         # nothing of this bus stays held for a later write
                self._failed_links.add(link.name)
                self._watch_armed = False
                what = (f"bus {link.name}" if at is None else f"SYNC on bus {link.name}" if at == "sync" else
                        f"RPDOs and SYNC on bus {link.name}" if at == "flush" else
                        f"the bridge's heartbeat on bus {link.name}" if at == "heartbeat" else f"RPDO1 to {at.label}")
                self._trip(f"{what}: send failed: {exc}")
                failed = failed or self._fault
        if failed is not None:
            raise RuntimeError(self._fault)
        if beat and not self._failed_links:
            self._watch_armed = True   # every bus had its heartbeat: the walk may energize the drives
        self._syncs += 1
        self._sync_t = now
        # the widest split of any round not yet resolved into a complete reading: a late answer
        # to a skewed round is judged by that round's skew, not by the next cycle's
        self._sync_skew = max(self._sync_skew, 0.0 if first is None else last - first)

    # ------------------------------------------------------------------ the loop
    def on_read(self, now: float) -> SlaveSnapshot:
        for link in self.links.values():
            if link.bus is None:
                raise CanSetupError(f"bus {link.name} is not open: configure did not succeed")
        if not self._loop_started:         # first read of the loop: the bridge clock starts here
            self._loop_started = True
            self._sync_t = self._write_t = now
            self._hb_next = None
            for ax in self.axes:
                ax.hb_t = now
                ax.sample_t = None
        self._poll(now)
        complete = self._resolve(now)
        if complete:
            held = self._skewed(now)
            self._sync_skew = 0.0
            complete = not held
        if complete:
            pos = np.fromiter((ax.to_si(ax.position) for ax in self.axes), float, self.n_joints)
            stamp = now
            if self.settings.velocity_pdo:
                vel = np.fromiter((ax.velocity / ax.k for ax in self.axes), float, self.n_joints)
            elif self._prev is not None and stamp > self._prev[0]:
                vel = (pos - self._prev[1]) / (stamp - self._prev[0])
            else:
                vel = np.zeros(self.n_joints)
            self._prev = (stamp, pos)
            self._position, self._velocity, self._stamp = pos, vel, stamp
            self._seq += 1
        elif self._fault is not None and self._stamp > 0.0 and not self._fault_published:
            # the fault is news: published as a sample of its own (the last positions, stamped now)
            # so that the bridge reports the driver's reason rather than a stale sample
            self._stamp = now
            self._seq += 1
        self._fault_published = self._fault is not None
        if self._walking and self._fault is None:
            self._walk_step()
        if self._pending_sync:          # the last cycle wrote nothing: its RPDOs (held) and SYNC now
            try:
                self._send_cycle(now)
            except RuntimeError:
                pass
        self._pending_sync = True
        return SlaveSnapshot(self._stamp, self._position.copy(), self._velocity.copy(), self._state(), True,
                             self._seq)

    def _skewed(self, now: float) -> bool:
        """The complete reading now may answer SYNCs that left the robot's buses more than
        ``can.max_sync_skew_s`` apart (the widest split since the last complete reading: a host
        pause between two buses' writes, or the RPDOs ahead of one bus's SYNC): its axes were
        sampled at different times, in a pose the robot never held. Such a reading is held back
        and counted, and the last sample stays. A notice says so at the first one and then at most
        every ``SKEW_NOTICE_INTERVAL_S`` with the count since (the bridge's event log folds a
        device's notices within a second: more would hide its other notices)."""
        limit = self.can.max_sync_skew_s
        if limit <= 0.0 or self._sync_skew <= limit:
            return False
        self.skewed_rounds += 1
        last = self._skew_noticed
        if last is None or now - last[0] >= SKEW_NOTICE_INTERVAL_S:
            since = "" if last is None else f"; {self.skewed_rounds - last[1]} held back since the last notice"
            self._skew_noticed = (now, self.skewed_rounds)
            self._notices.append(f"joint reading held back: its SYNCs left the buses {self._sync_skew * 1e3:.2f} ms "
                                 f"apart (limit {limit * 1e3:.2f} ms){since}")
        return True

    def _state(self) -> OperatingState:
        if self._fault is not None:
            return OperatingState.FAULT
        return OperatingState.ENABLED if self._running else OperatingState.DISABLED

    def on_write(self, now: float, command: SlaveCommand) -> None:
        if self._running and self._fault is None:
            pos = np.asarray(command.position, float)
            if pos.shape != (self.n_joints,) or not np.all(np.isfinite(pos)):
                raise ValueError("servo_jp: not finite or wrong length; not sent")
            targets = [ax.to_counts(float(q)) for ax, q in zip(self.axes, pos)]
            dt = max(now - self._write_t, 0.0) + PLAUSIBLE_SLACK_S
            for ax, c in zip(self.axes, targets):
                if abs(c - ax.target) > ax.plausible_counts_s * dt:
                    raise ValueError(f"servo_jp: {ax.label}: target moves {abs(c - ax.target) / abs(ax.k):.4g} "
                                     f"in {dt * 1e3:.1f} ms, faster than the plausible speed; not sent")
            for ax, c in zip(self.axes, targets):
                ax.target, ax.controlword = c, P.CW_ENABLE_OPERATION
        # faulted: quick-stop and the frozen targets; walking: the walk's controlwords, target = actual
        self._write_t = now
        self._pending_sync = False
        self._send_cycle(now)

    def on_request_state(self, command: str) -> None:
        if command == "enable":
            if self._running and self._fault is None:
                return
            if self._rebooted:        # latched until a restart: its configuration is gone
                return
            self._fault = None
            self.status = DeviceStatus()
            for ax in self.axes:     # a heartbeat that is still missing trips again at the next read
                ax.missing = 0
            self._begin_walk()
        elif command == "disable":
            self._running = self._walking = False
            for ax in self.axes:
                ax.controlword = _power_off(ax)
                ax.target = ax.position

    def not_ready(self, now: float, timeout_s: float) -> str | None:
        for link in self.links.values():
            if link.lost is not None:
                return f"bus {link.name}: {link.lost}: restart the bridge to connect again"
        if self._rebooted:
            return f"{', '.join(sorted(self._rebooted))} rebooted: restart the bridge to configure it again"
        if self._walking:
            if self._watched and not self._watch_armed and self._waiting_for_watch():
                return "402 state walk: at SWITCHED ON, waiting for the bridge's heartbeat to reach every bus"
            return "402 state walk: " + (self._walk_report() or "finishing")
        for ax in self.axes:
            if ax.hb_state is not None and ax.hb_state != P.HB_OPERATIONAL:
                return (f"{ax.label} is NMT {P.HB_NAMES.get(ax.hb_state)}: restart the bridge to configure it "
                        "again")
        return None

    def take_notices(self) -> list[str]:
        if not self._notices:         # every cycle: no allocation when there is nothing to say
            return ()
        out, self._notices = self._notices, []
        return out

    def on_deactivate(self) -> None:
        """Shutdown (0x06) to every drive: power stage off, the brakes hold."""
        for ax in self.axes:
            ax.controlword = _power_off(ax)
            ax.target = ax.position
        self._running = self._walking = False
        if all(link.bus is not None for link in self.links.values()):
            try:
                self._send_cycle(time.monotonic())
            except RuntimeError:
                pass
        self._unwatch()

    def _unwatch(self) -> None:
        """An orderly stop: the drives stop watching the bridge's heartbeat, which ends now (else
        each would fault a moment after a clean shutdown), but only a drive that its statusword
        (read by SDO) shows de-energized: one whose last cycle did not go out (a failed bus), that
        did not answer, or that is still OPERATION ENABLED or in QUICK STOP ACTIVE keeps the watch
        and faults when the heartbeat stops, which is safe. Said in a notice."""
        self._loop_started = False
        if not self._watched or not self._beat_sent:   # no heartbeat went out: no drive watches
            return
        self._watch_armed = self._beat_sent = False
        index, sub, value, size, what = self._consumer_step(0)
        kept, timeout = [], min(self.can.sdo_timeout_s, 0.1)
        for ax in self.axes:
            if ax.link.bus is None or ax.link.lost is not None or ax.link.name in self._failed_links:
                kept.append(f"{ax.label} (its bus's last cycle failed)")
                continue
            try:
                sw = self._sdo_read(ax, P.STATUSWORD, 0, "statusword 0x6041", timeout)
                st = P.state_of(sw)
                if st not in _DEENERGIZED:
                    kept.append(f"{ax.label} ({st.value if st else f'statusword 0x{sw:04X}'})")
                    continue
                self._sdo_write(ax, index, sub, value, size, what, timeout)
            except CanSetupError as exc:
                kept.append(f"{ax.label} ({exc})")
        if kept:
            self._notices.append("still watching the bridge's heartbeat, so faulting when it stops: " + "; ".join(kept))

    def on_shutdown(self) -> None:
        for link in self.links.values():
            link.close()

    @property
    def fault_reason(self) -> str | None:
        return self._fault

    @property
    def targets(self) -> list[int]:
        """The target positions (counts) the next RPDOs carry."""
        return [ax.target for ax in self.axes]
