"""sim-can's ``loopback`` CAN transport (drivers/can402/loopback.py, sim_backends/can_loopback.py):
frames byte for byte both ways, a cycle's frames in one write, a bus shared by several clients,
the hello, a peer that stops reading or closes, the channel rule, and the can402 driver on it
against sim-can's drives (in this process, real clock, bounded)."""
import random
import socket
import threading
import time

import numpy as np
import pytest

can = pytest.importorskip("can")

from bridge import workcell as W  # noqa: E402
from bridge.bench_can import free_ports, workcell_text  # noqa: E402
from conftest import real_clock_retry  # noqa: E402
from drivers.can402 import loopback as L  # noqa: E402
from drivers.can402 import protocol as P  # noqa: E402
from drivers.can402 import settings as S  # noqa: E402
from sim_backends.can_loopback import LoopbackServerBus  # noqa: E402


class Served:
    """A LoopbackServerBus answered from a thread: every frame it receives is kept (``got``)."""

    def __init__(self):
        self.port = free_ports(1)[0]
        self.srv = LoopbackServerBus(self.port, "t")
        self.got: list = []
        self._stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                m = self.srv.recv(timeout=0.01)
            except OSError:
                return
            if m is not None:
                self.got.append(m)

    @property
    def url(self):
        return f"tcp://127.0.0.1:{self.port}"

    def wait(self, pred, timeout=2.0):
        t_end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > t_end:
                return False
            time.sleep(0.001)
        return True

    def close(self):
        self._stop.set()
        self.srv.shutdown()
        self.th.join(2.0)


@pytest.fixture
def served():
    s = Served()
    yield s
    s.close()


def _frames(rng, n):
    out = []
    for _ in range(n):
        ext = rng.random() < 0.2
        dlc = rng.randrange(9)
        out.append(can.Message(arbitration_id=rng.randrange(1 << 29 if ext else 1 << 11), is_extended_id=ext,
                               is_error_frame=rng.random() < 0.1, is_remote_frame=rng.random() < 0.1,
                               data=bytes(rng.randrange(256) for _ in range(dlc))))
    return out


def _same(a, b):
    return (a.arbitration_id, a.is_extended_id, a.is_error_frame, a.is_remote_frame, bytes(a.data)) == \
        (b.arbitration_id, b.is_extended_id, b.is_error_frame, b.is_remote_frame, bytes(b.data))


def _recv_all(bus, n, timeout=2.0):
    out, t_end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < t_end:
        m = bus.recv(timeout=0.01)
        if m is not None:
            out.append(m)
    return out


def test_frames_cross_byte_for_byte_both_ways_with_their_flags(served):
    rng = random.Random(7)
    sent = _frames(rng, 500)
    bus = L.LoopbackBus(served.url)
    try:
        for m in sent:
            bus.send(m)
        assert served.wait(lambda: len(served.got) == len(sent))
        assert all(_same(a, b) for a, b in zip(sent, served.got))
        back = _frames(rng, 500)
        for m in back:
            served.srv.send(m)
        got = _recv_all(bus, len(back))       # the server's sends leave at its next recv
        assert len(got) == len(back) and all(_same(a, b) for a, b in zip(back, got))
    finally:
        bus.shutdown()


def test_a_held_cycle_leaves_in_one_write_at_flush(served):
    bus = L.LoopbackBus(served.url)
    try:
        bus.hold()
        for i in range(45):
            bus.send(can.Message(arbitration_id=0x200 + i % 14, data=bytes(6), is_extended_id=False))
        time.sleep(0.05)
        assert served.got == []              # held: nothing on the wire yet
        writes = []
        real = bus.socket
        bus.socket = _Spy(bus.socket, writes)
        bus.flush()
        assert served.wait(lambda: len(served.got) == 45)
        assert writes == [45 * L.FRAME_SIZE]
        bus.socket = real
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))   # not held: at once
        assert served.wait(lambda: len(served.got) == 46)
    finally:
        bus.shutdown()


class _Spy:
    def __init__(self, sock, writes):
        self._sock, self._writes = sock, writes

    def send(self, data, *flags):
        self._writes.append(len(data))
        return self._sock.send(data, *flags)

    def __getattr__(self, name):
        return getattr(self._sock, name)


def test_a_record_split_over_two_writes_is_one_frame(served):
    sock = socket.create_connection(("127.0.0.1", served.port), timeout=1.0)
    try:
        sock.sendall(L.HELLO)
        assert sock.recv(len(L.HELLO)) == L.HELLO
        rec = L.encode(can.Message(arbitration_id=0x181, data=b"\x37\x02\x10\x00\x00\x00", is_extended_id=False))
        sock.sendall(rec[:10])
        time.sleep(0.05)
        assert served.got == []
        sock.sendall(rec[10:])
        assert served.wait(lambda: len(served.got) == 1)
        assert served.got[0].arbitration_id == 0x181 and bytes(served.got[0].data) == b"\x37\x02\x10\x00\x00\x00"
    finally:
        sock.close()


def test_a_dlc_above_8_on_the_wire_is_cut_to_8(served):
    sock = socket.create_connection(("127.0.0.1", served.port), timeout=1.0)
    try:
        sock.sendall(L.HELLO + L.FRAME.pack(0.0, 0x181, 200, bytes(range(8))))
        assert served.wait(lambda: len(served.got) == 1)
        assert served.got[0].dlc == 8 and bytes(served.got[0].data) == bytes(range(8))
    finally:
        sock.close()


def test_any_bytes_on_the_wire_decode_to_well_formed_frames_and_nothing_else():
    """4.8 MB of random bytes (200 000 records) in random chunk sizes: decoding never raises,
    each whole record is one frame with dlc <= 8 and that many data bytes and an id inside its
    29 bits, and a partial record waits for the rest."""
    rng = random.Random(11)
    blob = rng.randbytes(200_000 * L.FRAME_SIZE)
    buf, out, i = bytearray(), [], 0
    while i < len(blob):
        n = rng.randrange(1, 4 * L.FRAME_SIZE)
        buf += blob[i:i + n]
        i += n
        L.decode_into(buf, out)
        assert len(buf) < L.FRAME_SIZE
    assert len(out) == 200_000 and not buf
    assert all(f.dlc <= 8 and len(f.data) == f.dlc and 0 <= f.arbitration_id < 1 << 29 for f in out)
    for k in (0, 777, 199_999):                        # and each is the record it came from
        ts, ident, dlc, data = L.FRAME.unpack_from(blob, k * L.FRAME_SIZE)
        f = out[k]
        assert (f.arbitration_id, f.is_error_frame, f.is_extended_id, f.is_remote_frame) == (
            ident & L.ID_MASK, bool(ident >> 31), bool(ident >> 30 & 1), bool(ident >> 29 & 1))
        assert f.data == data[:min(dlc, 8)]


def test_a_bus_is_shared_every_client_sees_the_others_frames_not_its_own(served):
    a, b = L.LoopbackBus(served.url), L.LoopbackBus(served.url)
    try:
        assert served.wait(lambda: len(served.srv.clients) == 2)
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))   # "another SYNC producer"
        got = _recv_all(b, 1)
        assert len(got) == 1 and got[0].arbitration_id == 0x80
        assert a.recv(timeout=0.05) is None
        assert served.wait(lambda: len(served.got) == 1)      # and the drives got it
    finally:
        a.shutdown()
        b.shutdown()


def test_a_peer_that_is_not_sim_can_is_refused_with_what_it_answered():
    lst = socket.socket()
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)
    port = lst.getsockname()[1]

    def answer():
        c, _ = lst.accept()
        c.recv(100)
        c.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")
        time.sleep(0.5)
        c.close()
    th = threading.Thread(target=answer, daemon=True)
    th.start()
    try:
        with pytest.raises(can.CanInitializationError, match="not a teleop-bridge sim-can loopback bus.*HTTP/1.1 400"):
            L.LoopbackBus(f"tcp://127.0.0.1:{port}", connect_timeout=2.0)
    finally:
        th.join(2.0)
        lst.close()


def test_a_peer_that_never_answers_the_hello_times_out_in_bound():
    lst = socket.socket()
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)
    try:
        t0 = time.monotonic()
        with pytest.raises(can.CanInitializationError, match="no answer to the hello within 0.3 s"):
            L.LoopbackBus(f"tcp://127.0.0.1:{lst.getsockname()[1]}", connect_timeout=0.3)
        assert time.monotonic() - t0 < 2.0
    finally:
        lst.close()


def test_nothing_listening_says_so():
    with pytest.raises(can.CanInitializationError, match="nothing listens there"):
        L.LoopbackBus(f"tcp://127.0.0.1:{free_ports(1)[0]}")


def test_the_server_drops_a_client_with_a_wrong_hello_and_keeps_serving(served):
    sock = socket.create_connection(("127.0.0.1", served.port), timeout=1.0)
    try:
        sock.sendall(b"GET / HTTP/1.1\r\nUpgrade: websocket\r\n\r\n")
        assert sock.recv(100) == b""                            # closed by the server
        assert any("wrong hello" in d for d in served.srv.dropped)
        assert served.got == []
    finally:
        sock.close()
    bus = L.LoopbackBus(served.url)
    try:
        bus.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        assert served.wait(lambda: len(served.got) == 1)
    finally:
        bus.shutdown()


def test_a_closed_server_is_a_receive_error_and_the_bus_stays_broken(served):
    bus = L.LoopbackBus(served.url)
    try:
        assert served.wait(lambda: len(served.srv.clients) == 1)
        served.srv.close_clients()
        with pytest.raises(can.CanOperationError, match="the server closed the connection"):
            for _ in range(100):
                bus.recv(timeout=0.01)
        t0 = time.monotonic()
        with pytest.raises(can.CanOperationError):
            bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert time.monotonic() - t0 < 0.01
    finally:
        bus.shutdown()


def _deaf_server():
    """A server that accepts, answers the hello and then never reads (hung, stopped): its port,
    and a closer."""
    lst = socket.socket()
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)
    held = []

    def answer():
        c, _ = lst.accept()
        c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        c.recv(len(L.HELLO))
        c.sendall(L.HELLO)
        held.append(c)
    th = threading.Thread(target=answer, daemon=True)
    th.start()

    def close():
        th.join(2.0)
        for c in held:
            c.close()
        lst.close()
    return lst.getsockname()[1], close


def _flood(send, seconds=5.0):
    """``send()`` until it raises, in a thread given ``seconds``: (still blocked?, the exception, s)."""
    out = {}

    def run():
        t0 = time.monotonic()
        try:
            for _ in range(1_000_000):
                send()
        except Exception as exc:
            out["error"] = exc
        out["s"] = time.monotonic() - t0
    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(seconds)
    return th.is_alive(), out.get("error"), out.get("s")


def test_a_peer_that_stops_reading_never_blocks_a_send_past_the_io_timeout():
    """The TCP buffers fill and a send would block for good; it waits at most io_timeout, then
    the bus is broken and every later send fails at once."""
    port, close = _deaf_server()
    bus = L.LoopbackBus(f"tcp://127.0.0.1:{port}", io_timeout=0.05)
    bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    try:
        msg = can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False)
        blocked, error, _ = _flood(lambda: bus.send(msg))
        assert not blocked, "a send to a peer that stopped reading blocked"
        assert isinstance(error, can.CanOperationError) and "loopback send failed" in str(error)
        t1 = time.monotonic()
        with pytest.raises(can.CanOperationError):
            bus.send(msg)
        assert time.monotonic() - t1 < 0.01
    finally:
        bus.shutdown()
        close()


def test_a_driver_link_whose_loopback_peer_stops_reading_is_lost_and_fails_at_once():
    """The can402 driver's bus (a cycle held and flushed): the flush that times out loses the link
    (the driver then faults naming the bus); later sends fail at once, never waiting again."""
    from drivers.can402 import driver as D
    from drivers.can402 import protocol as P

    port, close = _deaf_server()
    link = D._Link(S.CanBus(name="left-a", interface="loopback", channel=f"tcp://127.0.0.1:{port}"))
    link.open()
    link.bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)

    def cycle():
        link.hold()
        for n in range(1, 5):
            link.send(P.RPDO1_BASE + n, bytes(6))
        link.send(P.SYNC_ID, b"")
        link.flush()
    try:
        blocked, error, _ = _flood(cycle)
        assert not blocked, "a cycle's flush to a peer that stopped reading blocked"
        assert error is not None and link.lost is not None and "send failed" in link.lost
        t1 = time.monotonic()
        with pytest.raises(ConnectionError):
            cycle()
        assert time.monotonic() - t1 < 0.01
        assert link.drain() == []
    finally:
        link.close()
        close()


@pytest.mark.parametrize("channel, ok", [
    ("tcp://127.0.0.1:54701", True), ("tcp://127.0.0.1:1", True), ("tcp://127.0.0.1:65535", True),
    ("tcp://127.0.0.1:0", False), ("tcp://127.0.0.1:65536", False), ("tcp://localhost:54701", False),
    ("tcp://0.0.0.0:54701", False), ("tcp://10.1.2.3:54701", False), ("tcp://127.0.0.1:54701/", False),
    ("ws://127.0.0.1:54701/", False), ("127.0.0.1:54701", False), ("tcp://127.0.0.1.evil:1", False),
])
def test_a_loopback_bus_is_tcp_on_127_0_0_1_only(channel, ok):
    from test_can402 import CONFIGS, _data

    data = _data()
    data["can"]["buses"][1].update(interface="loopback", channel=channel)
    if ok:
        wc = W.parse(data, "run.toml", base_dir=CONFIGS)
        assert S.loopback_port(wc.can.buses[1].channel) == int(channel.rsplit(":", 1)[1])
        return
    with pytest.raises(W.ConfigError) as info:
        W.parse(data, "run.toml", base_dir=CONFIGS)
    e = info.value.errors
    assert len(e) == 1 and e[0].path == "can.buses[1].channel" and "expected tcp://127.0.0.1:PORT" in e[0].message


@real_clock_retry()
def test_the_can402_driver_follows_sim_can_drives_over_loopback_and_faults_when_sim_can_goes(tmp_path):
    """The shipped infant-can workcell (loopback buses) against SimCanServer in this process, the
    driver's own read and write on the real clock at 5 ms for 0.5 s and 0.2 s holding: every cycle
    answered, the drives follow a commanded motion; then sim-can closes: FAULT naming the bus within 3 cycles,
    every axis told to quick-stop."""
    from bridge import assemble as A
    from drivers.base import SlaveCommand
    from sim_backends.sim_can import SimCanServer

    cfg = tmp_path / "infant-can.toml"
    cfg.write_text(workcell_text(free_ports(4), 0.005))
    wc = W.load(cfg)
    assert {b.interface for b in wc.can.buses} == {"loopback"}
    srv = SimCanServer(wc, log=lambda text: None)
    srv.open()
    serving = threading.Thread(target=srv.serve, kwargs={"duration": 30.0, "should_stop": lambda: stop.is_set()},
                               daemon=True)
    stop = threading.Event()
    serving.start()
    devs = A.build(wc).slaves
    # real buses are timed: a cycle whose SYNCs left an arm's buses apart is held back (test_can402)
    assert all(d._skew_clock is time.monotonic for d in devs)
    try:
        for d in devs:
            assert d.configure().ok and d.activate().ok, d.status.message
            d.request_state("enable")          # (activate stops at SWITCHED ON; the bridge enables)
        q0 = [np.array([ax.to_si(ax.target) for ax in d.axes]) for d in devs]     # where activate left them
        n0 = [d.read(time.monotonic()).seq for d in devs]
        period, cycles, t_next = 0.005, 100, time.monotonic()
        for k in range(cycles + 40):                               # then 0.2 s holding, to settle
            now = time.monotonic()
            for d, q in zip(devs, q0):
                d.read(now)
                target = q.copy()
                target[0] += 0.02 * min(k + 1, cycles) / cycles    # 20 mrad over the run on joint 1
                d.write(now, SlaveCommand(target, np.zeros_like(target)))
            t_next += period
            time.sleep(max(t_next - time.monotonic(), 0.0))
        snaps = [d.read(time.monotonic()) for d in devs]
        assert all(d.fault_reason is None for d in devs), [d.fault_reason for d in devs]
        assert all(s.seq - n > 0.8 * cycles for s, n in zip(snaps, n0)), [(s.seq, n) for s, n in zip(snaps, n0)]
        for s, q in zip(snaps, q0):
            assert abs((s.position[0] - q[0]) - 0.02) < 0.005          # followed (30 Hz servo, 0.2 s to settle)
            assert np.allclose(s.position[1:], q[1:], atol=1e-3)
        stop.set()
        serving.join(5.0)
        srv.close()
        for _ in range(3):
            now = time.monotonic()
            for d in devs:
                d.read(now)
            time.sleep(period)
        assert all(d.fault_reason is not None and "receive failed" in d.fault_reason
                   and "the connection to tcp://127.0.0.1:" in d.fault_reason for d in devs), \
            [d.fault_reason for d in devs]
        assert all(ax.controlword == P.CW_QUICK_STOP for d in devs for ax in d.axes)
    finally:
        stop.set()
        for d in devs:
            d.shutdown()
        srv.close()


def _in_process_sim_can(tmp_path):
    from bridge import assemble as A
    from sim_backends.sim_can import SimCanServer

    cfg = tmp_path / "infant-can.toml"
    cfg.write_text(workcell_text(free_ports(4), 0.005))
    wc = W.load(cfg)
    srv = SimCanServer(wc, log=lambda text: None)
    srv.open()
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"duration": 30.0, "should_stop": lambda: stop.is_set()},
                          daemon=True)
    th.start()
    devs = A.build(wc).slaves
    return srv, stop, th, devs


@real_clock_retry()
def test_losing_one_bus_of_an_arm_still_quick_stops_the_drives_on_its_other_bus(tmp_path):
    """Review F1: left-b (joints 5-7) is lost; the driver FAULTs and says every drive is told to
    quick-stop. The drives on left-a (joints 1-4) must then get the quick-stop controlword and
    their SYNC (the whole cycle used to stop at the lost bus: left-a's frames stayed held, its
    drives OPERATION ENABLED), and nothing stays held."""
    from drivers.base import SlaveCommand

    srv, stop, th, devs = _in_process_sim_can(tmp_path)
    try:
        d = devs[0]                       # the left arm
        assert d.configure().ok and d.activate().ok, d.status.message
        q = np.array([ax.to_si(ax.target) for ax in d.axes])
        for _ in range(20):
            now = time.monotonic()
            d.read(now)
            d.write(now, SlaveCommand(q, np.zeros_like(q)))
            time.sleep(0.005)
        assert d.fault_reason is None, d.fault_reason
        srv.loopbacks["left-b"].close_clients()     # sim-can drops that bus's connection
        for _ in range(40):
            now = time.monotonic()
            d.read(now)
            try:
                d.write(now, SlaveCommand(q, np.zeros_like(q)))
            except Exception:
                pass
            time.sleep(0.005)
        assert d.fault_reason is not None
        held = len(d.links["left-a"].bus._tx)
        drives_a = srv.net.drives["left-a"][:4]
        cws = [dr.controlword for dr in drives_a]
        states = [dr.state.value for dr in drives_a]
        assert held == 0 and all(cw == P.CW_QUICK_STOP for cw in cws), \
            (f"left-a keeps {held} bytes held that never leave (grows every cycle); its drives' controlwords "
             f"{[hex(c) for c in cws]}, states {states}")
    finally:
        stop.set()
        for dv in devs:
            dv.shutdown()
        srv.close()


def test_one_client_that_stops_reading_does_not_stall_the_bus_for_the_others():
    """Review F2: sim-can's bus passes every client's frames to every other client; it wrote to
    each in turn with a blocking sendall, so a second client that never reads (a stuck monitor, a
    bench tool, a paused process) stalled the bus for the bridge for about 1 s, more than its TPDO
    watchdog. Now each client is written without blocking and one that stops reading is dropped."""
    port = free_ports(1)[0]
    srv = LoopbackServerBus(port, "t")
    got, stop = [], threading.Event()

    def run():
        while not stop.is_set():
            m = srv.recv(timeout=0.01)
            if m is not None:
                got.append(time.monotonic())
    th = threading.Thread(target=run, daemon=True)
    th.start()
    a = L.LoopbackBus(f"tcp://127.0.0.1:{port}")
    deaf = socket.socket()
    deaf.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    deaf.connect(("127.0.0.1", port))
    deaf.sendall(L.HELLO)
    deaf.recv(len(L.HELLO))
    msg = can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 8.0 and not srv.dropped:
            a.hold()
            for _ in range(45):
                a.send(msg)
            a.flush()
            time.sleep(0.002)
        time.sleep(0.2)
        gaps = [y - x for x, y in zip(got, got[1:])]
        assert max(gaps) < 0.05, f"the bus stalled {max(gaps):.3f} s for the bridge's frames (dropped: {srv.dropped})"
        assert any("not reading" in d for d in srv.dropped), list(srv.dropped)
    finally:
        stop.set()
        th.join(2.0)
        a.shutdown()
        deaf.close()
        srv.shutdown()


def test_a_sync_is_taken_at_its_send_time_not_when_sim_cans_bus_thread_gets_to_it():
    """The loopback client stamps its frames with their send time (CLOCK_MONOTONIC) and sim-can's
    drives take a SYNC at that instant: a bus thread that gets to the SYNC 50 ms late (here held
    off by the network's lock; on a loaded machine, by the scheduler, differently on each bus)
    neither samples nor steps the servo at its own time. Before: the SYNC was taken at the thread's
    receive time, so an arm's axes on two buses followed and sampled on different time bases (the
    readings of the real-clock peg transfer crossed the entry sphere by up to 0.2 mm where the
    commanded joints never did)."""
    from sim_backends.servo import servo_step
    from sim_backends.sim_can import SimCanNetwork, SimDrive

    port = free_ports(1)[0]
    srv = LoopbackServerBus(port, "a")
    d = SimDrive(1, position=0, bandwidth_hz=30.0)
    d.state = P.State.OPERATION_ENABLED
    d.od[(P.TARGET_POSITION, 0)] = 100_000           # a step to follow
    net = SimCanNetwork({"a": srv}, [("a", d)])
    stop = threading.Event()
    th = threading.Thread(target=net.run_forever, args=(stop,), daemon=True)
    th.start()
    bus = L.LoopbackBus(f"tcp://127.0.0.1:{port}")
    try:
        sent = []
        for _ in range(2):
            with net.locked():                   # the bus thread gets to the SYNC 50 ms late
                t0 = time.monotonic()
                bus.send_frame(P.SYNC_ID, b"")
                t1 = time.monotonic()
                time.sleep(0.05)
            sent.append((t0, t1))
            t_end = time.monotonic() + 2.0
            while d.syncs < len(sent) and time.monotonic() < t_end:
                time.sleep(0.001)
            assert d.syncs == len(sent)
            assert t0 <= d.sync_t <= t1, (d.sync_t - t0, t1 - t0)
            if len(sent) == 1:
                q1, qd1, t_first = d.q, d.qd, d.sync_t
        # the servo stepped over the time between the two SYNCs' send times, not the receive times
        q, _ = servo_step(q1, qd1, 100_000.0, 0.0, d.omega, d.sync_t - t_first)
        assert d.q == pytest.approx(float(q), abs=1e-6)
    finally:
        bus.shutdown()
        stop.set()
        th.join(3.0)
        net.close()


def test_a_sync_stamp_that_is_garbage_or_off_the_window_is_taken_at_its_receive_time():
    """A client's SYNC stamped subnormal (a foreign clock's 'zero'), NaN, +-inf, negative, 1e300,
    or more than 0.1 s old is taken when sim-can receives it; the drive's SYNC time only moves
    forward and its servo stays finite. (A first SYNC stamped 5e-324 had made the next integrate
    about 45 000 s: the drive jumped to its target.)"""
    import math
    from sim_backends.sim_can import SimCanNetwork, SimDrive

    port = free_ports(1)[0]
    srv = LoopbackServerBus(port, "a")
    d = SimDrive(1, position=0, bandwidth_hz=30.0)
    d.state = P.State.OPERATION_ENABLED
    d.od[(P.TARGET_POSITION, 0)] = 100_000
    net = SimCanNetwork({"a": srv}, [("a", d)])
    stop = threading.Event()
    th = threading.Thread(target=net.run_forever, args=(stop,), daemon=True)
    th.start()
    c = socket.create_connection(("127.0.0.1", port))
    try:
        c.sendall(L.HELLO)
        got = b""
        while len(got) < len(L.HELLO):
            got += c.recv(64)
        prev = None
        for stamp in (5e-324, math.nan, math.inf, -math.inf, -1.0, 1e300, "old", "now"):
            n = d.syncs
            t_send = time.monotonic()
            value = t_send - 1.0 if stamp == "old" else t_send if stamp == "now" else stamp
            c.sendall(L.FRAME.pack(value, P.SYNC_ID, 0, bytes(8)))
            t_end = time.monotonic() + 2.0
            while d.syncs == n and time.monotonic() < t_end:
                time.sleep(0.0005)
            assert d.syncs == n + 1, stamp
            if stamp == "now":
                assert d.sync_t == value
            else:
                assert t_send <= d.sync_t <= time.monotonic(), (stamp, d.sync_t - t_send)
            assert prev is None or d.sync_t >= prev
            assert math.isfinite(d.q) and math.isfinite(d.qd) and abs(d.q) < 100_000, (stamp, d.q)
            prev = d.sync_t
    finally:
        c.close()
        stop.set()
        th.join(3.0)
        net.close()
