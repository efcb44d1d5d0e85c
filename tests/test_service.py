"""The bridge as a systemd service (issue 13): sd_notify (READY after the devices are active,
WATCHDOG from the loop at WatchdogSec/2, STOPPING), `serve` (real clock, starts DISABLED, enabled
only by an operator's command), the orderly stop on SIGTERM/SIGINT step by step, the log lines,
the unit file, and the lock the installs come from.

Real-clock tests bound every wait and compare rates with generous margins (a loaded 2-core VM).
"""
import json
import os
import pathlib
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque

import numpy as np
import pytest

from bridge import workcell as W
from bridge.events import Code, Event, Level
from bridge.logs import LogLines, stdout_is_journal
from bridge.operator import OperatorCommands, ZenohOperatorServer, parse_request, send
from bridge.runtime import LoopConfig, Runner, SignalStop
from bridge.sdnotify import Notifier, WatchdogPinger
from bridge.service import Service, default_out
from conftest import SLOW_REAL_CLOCK, shipped_variant

REPO = pathlib.Path(__file__).resolve().parents[1]
UNIT = REPO / "deploy" / "teleop-bridge.service"
START_TIMEOUT_S = 120.0
EXIT_TIMEOUT_S = 60.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class NotifySocket:
    """A bound AF_UNIX datagram socket standing in for systemd's; a thread stamps each datagram."""

    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.1)
        self.got: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            self.got.append((time.monotonic(), data.decode()))

    def times(self, line):
        return [t for t, d in list(self.got) if line in d.split("\n")]

    def wait(self, line, timeout, proc=None):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.times(line):
                return self.times(line)[0]
            if proc is not None and proc.poll() is not None:
                pytest.fail(f"the process exited ({proc.returncode}) before {line}")
            time.sleep(0.01)
        pytest.fail(f"no {line} within {timeout} s; got {self.got[-5:]}")

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.sock.setblocking(False)
        while True:                       # what arrived after the thread's last recv
            try:
                self.got.append((time.monotonic(), self.sock.recv(65536).decode()))
            except OSError:
                break
        self.sock.close()


# ---------------------------------------------------------------- sd_notify, in process
def test_notifier_is_a_no_op_outside_systemd_and_never_raises(tmp_path):
    n = Notifier({})
    assert not n.enabled and n.watchdog_usec == 0
    assert n.ready("x") is False and n.stopping() is False and n.status("y") is False
    assert not n.pinger().active
    # unsupported addresses (vsock:, relative) are off, not errors
    assert not Notifier({"NOTIFY_SOCKET": "vsock:2:1234"}).enabled
    assert not Notifier({"NOTIFY_SOCKET": "relative/path"}).enabled
    # a socket nobody listens on: False and counted, no exception
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody.sock")})
    assert gone.enabled and gone.ready() is False and gone.errors == 1 and gone.last_error


def test_notifier_sends_one_datagram_per_notification_also_to_an_abstract_socket(tmp_path):
    path = tmp_path / "notify.sock"
    rx = NotifySocket(path)
    abstract = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    abstract.bind(b"\0teleop-bridge-test-%d" % os.getpid())
    abstract.settimeout(5)
    try:
        n = Notifier({"NOTIFY_SOCKET": str(path)})
        assert n.ready("all\ndevices active") and n.status("ENABLED") and n.stopping()
        rx.wait("STOPPING=1", 5)
        assert [d for _, d in rx.got] == ["READY=1\nSTATUS=all devices active", "STATUS=ENABLED", "STOPPING=1"]
        a = Notifier({"NOTIFY_SOCKET": "@teleop-bridge-test-%d" % os.getpid()})
        assert a.address.startswith(b"\0") and a.ready()
        assert abstract.recv(100) == b"READY=1"
    finally:
        rx.close()
        abstract.close()


def test_watchdog_is_for_this_process_only_and_pings_at_half_the_timeout():
    pid = str(os.getpid())
    env = {"NOTIFY_SOCKET": "/run/nonexistent.sock", "WATCHDOG_USEC": "2000000"}
    assert Notifier(env).watchdog_usec == 2_000_000
    assert Notifier({**env, "WATCHDOG_PID": pid}).watchdog_usec == 2_000_000
    assert Notifier({**env, "WATCHDOG_PID": str(os.getpid() + 1)}).watchdog_usec == 0   # another process's
    assert Notifier({**env, "WATCHDOG_USEC": "soon"}).watchdog_usec == 0

    class Counting(Notifier):
        def send(self, datagram):
            self.sent += 1
            return True

    t = [0.0]
    n = Counting(env)
    p = n.pinger(clock=lambda: t[0])
    assert p.active and p.interval_s == pytest.approx(1.0)
    for _ in range(3000):             # 3 s of 1 ms ticks: at 0, 1, 2 s
        p.tick()
        t[0] += 0.001
    assert p.sent == 3 and n.sent == 3
    quiet = WatchdogPinger(Notifier({}), 1.0)
    quiet.tick()
    assert not quiet.active and quiet.sent == 0


# ---------------------------------------------------------------- a stalled loop stops pinging
def test_a_stalled_loop_stops_sending_watchdog(tmp_path, monkeypatch):
    """The keep-alive comes from the cycle: while a device's read blocks, no WATCHDOG=1 (systemd
    would kill the process); once the read returns, the pings resume."""
    from bridge import assemble as A
    from bridge.clock import RealClock
    from bridge.teleop import Bridge

    wc = W.load(shipped_variant(tmp_path, "dvrk-priority", SLOW_REAL_CLOCK), {"realtime": True})
    clock = RealClock()
    scn = A.build(wc, clock=clock, t0=clock.now())
    bridge = Bridge(scn.scene, scn.slaves, scn.masters, scn.pairs, scn.params)
    stall, release = threading.Event(), threading.Event()
    dev = scn.slaves[0]
    real_read = dev.on_read

    def read(now):
        if stall.is_set():
            release.wait(30)
        return real_read(now)

    monkeypatch.setattr(dev, "on_read", read)
    rx = NotifySocket(tmp_path / "n.sock")
    monkeypatch.setenv("NOTIFY_SOCKET", rx.path)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")          # pings every 50 ms
    stop = threading.Event()
    runner = Runner(bridge, LoopConfig(period_s=wc.loop.period_s, overrun_fault_count=0, simulated=False), clock)
    th = threading.Thread(target=runner.run, args=(None,),
                          kwargs=dict(enable=False, should_stop=stop.is_set, notifier=Notifier()), daemon=True)
    th.start()
    try:
        rx.wait("READY=1", START_TIMEOUT_S)
        time.sleep(1.0)
        before = len(rx.times("WATCHDOG=1"))
        assert before >= 5, rx.got
        stall.set()
        time.sleep(0.3)                                     # the read in progress blocks now
        n_stalled = len(rx.times("WATCHDOG=1"))
        time.sleep(1.0)
        assert len(rx.times("WATCHDOG=1")) == n_stalled, "WATCHDOG=1 while the loop was stuck"
        stall.clear()
        release.set()
        time.sleep(1.0)
        assert len(rx.times("WATCHDOG=1")) >= n_stalled + 5, "no WATCHDOG=1 after the loop came back"
    finally:
        stall.clear()
        release.set()
        stop.set()
        th.join(30)
        rx.close()
    assert not th.is_alive()
    assert rx.times("STOPPING=1")


# ---------------------------------------------------------------- the stop, step by step (in process)
class StopAfter:
    """A stop request after 50 checks: bounds a test if the loop runs anyway."""
    calls = 0

    def attach(self, *a):
        pass

    def __call__(self):
        self.calls += 1
        return "TEST" if self.calls > 50 else None


def _service_workcell(tmp_path, zenoh_port=None):
    append = f'\n[zenoh]\nlisten = ["tcp/127.0.0.1:{zenoh_port}"]\n' if zenoh_port else ""
    return shipped_variant(tmp_path, "dvrk-priority", SLOW_REAL_CLOCK, append=append)


class RecordingNotifier(Notifier):
    """A Notifier that records each notification (and the devices' lifecycles at READY)."""

    def __init__(self, devices_of, order):
        super().__init__({})
        self.devices_of, self.order, self.lines = devices_of, order, []
        self.ready_lifecycles = None

    @property
    def enabled(self):
        return True

    def notify(self, *lines):
        self.lines.append(lines)
        if lines[0] == "READY=1" and self.ready_lifecycles is None:
            self.ready_lifecycles = [d.lifecycle.value for d in self.devices_of()]
        self.order.append(lines[0].split("=")[0])
        return True


class FakeRecorder:
    """Stands in for the MCAP recorder: an output of the service."""

    def __init__(self, order):
        self.events, self.order, self.closed = [], order, False

    def put(self, event):
        self.events.append(event.code if not self.closed else "put after close")

    def close(self):
        self.closed = True
        self.order.append("recorder closed")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_serve_stops_in_order_on_a_signal(tmp_path, sig):
    """The service's stop, each step checked: it came up DISABLED and READY only with every device
    active; an operator enabled it (the event names who); on the signal: STOPPING=1, the slaves
    hold (their last setpoint repeated, zero velocity), the masters get zero force, every device
    is disabled, deactivated and shut down after that, the recording outputs are closed after
    the `shutdown` event, and the exit status is 0."""
    wc = W.load(_service_workcell(tmp_path), {"realtime": True})
    order: list = []
    out = tmp_path / "session"
    out.mkdir()
    with SignalStop() as stop:
        svc = Service(wc, out, None, None, None, stop)
        svc.notifier = RecordingNotifier(lambda: svc.bridge._devices(), order)
        svc.outputs[1].notifier = svc.notifier                  # STATUS= lines too
        rec = FakeRecorder(order)
        svc.outputs.append(rec)
        svc.build()
        b = svc.bridge
        for dev in b._devices():
            for meth in ("deactivate", "shutdown", "request_state"):
                real = getattr(dev, meth)

                def spy(*a, _real=real, _m=meth, _d=dev.name):
                    order.append((_m, _d) + a)
                    return _real(*a)
                setattr(dev, meth, spy)
        states = []

        def operator():
            t_end = time.monotonic() + START_TIMEOUT_S
            while "READY" not in order and time.monotonic() < t_end:
                time.sleep(0.01)
            time.sleep(0.3)
            states.append(b.state.name)                    # before any command: DISABLED
            states.append(svc.commands.request("enable", "alice", "a test"))
            while b.state.name not in ("FOLLOWING", "FAULT") and time.monotonic() < t_end:
                time.sleep(0.01)
            time.sleep(0.3)
            states.append(b.state.name)
            os.kill(os.getpid(), sig)

        th = threading.Thread(target=operator, daemon=True)
        th.start()
        rc = svc.run()
        th.join(10)
    assert rc == 0
    # the enable took effect (FOLLOWING, unless a pause of this loaded VM faulted a slave's
    # 30 ms heartbeat watchdog: the stop's steps are the same from any state)
    assert states[0] == "DISABLED" and states[1]["ok"] and states[2] != "DISABLED", states
    assert svc.notifier.ready_lifecycles == ["active"] * 4
    assert order.count("READY") == 1
    codes = [e.code for e in b.events]
    assert codes.index(Code.OPERATOR_COMMAND) < codes.index(Code.ENABLING), codes     # not enabled by itself
    op = next(e for e in b.events if e.code is Code.OPERATOR_COMMAND)
    assert "enable requested by alice via a test" in op.message
    assert codes[-2:] == [Code.STOP_REQUESTED, Code.SHUTDOWN]
    assert sig.name in b.events[-2].message
    # STOPPING before the devices go down; each device: disable, deactivate, shutdown, in order
    i_stop = order.index("STOPPING")
    assert order.index("READY") < i_stop
    for dev in b._devices():
        mine = [o[0] for o in order[i_stop:] if isinstance(o, tuple) and o[1] == dev.name]
        assert mine == ["request_state", "deactivate", "shutdown"], (dev.name, mine)
        assert ("request_state", dev.name, "disable") in order[i_stop:]
        assert dev.lifecycle.value == "finalized"
    # hold and zero force: the slaves' last two setpoints equal with zero velocity, masters zero
    for dev in b.slaves:
        (_, c1), (_, c2) = list(dev.commands)[-2:]
        assert np.array_equal(c1.position, c2.position) and not np.any(c2.velocity)
    for pr in b.pairs:
        assert not np.any(pr.master.last_command.force) and not np.any(pr.master.last_command.torque)
    # outputs closed after the last event, and they got every event
    assert rec.closed and order.count("recorder closed") == 1 and order[-1] == "recorder closed"
    assert rec.events == codes
    lines = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert [x["code"] for x in lines] == [c.value for c in codes]
    assert svc.events_file._closed
    statuses = [ln[0] for ln in svc.notifier.lines if ln[0].startswith("STATUS=")]
    assert any(s.startswith("STATUS=enabled") for s in statuses), statuses


def test_serve_without_every_device_active_sends_no_ready_and_exits_4(tmp_path):
    """A device that fails to start: no READY=1, no loop, the devices shut down, exit 4 (so that
    Restart=on-failure tries again, DISABLED again)."""
    wc = W.load(_service_workcell(tmp_path), {"realtime": True})
    order: list = []
    svc = Service(wc, tmp_path, None, None, None, StopAfter())
    svc.notifier = RecordingNotifier(lambda: svc.bridge._devices(), order)
    svc.build()
    dev = svc.bridge.pairs[1].master

    def broken():
        raise OSError("no such device")
    dev.on_activate = broken
    assert svc.run() == 4
    assert "READY" not in order and "STOPPING" in order
    assert any(ln[0].startswith("STATUS=a device failed to start") for ln in svc.notifier.lines)
    assert svc.runner.scheduler.stats.cycles == 0
    codes = [e.code for e in svc.bridge.events]
    assert Code.DEVICE_START in codes and codes[-1] is Code.SHUTDOWN
    assert all(d.lifecycle.value in ("finalized", "error") for d in svc.bridge._devices())


# ---------------------------------------------------------------- the command in a subprocess
def test_serve_command_notifies_systemd_and_is_enabled_only_by_an_operator(tmp_path):
    """`teleop-bridge serve` with a fake NOTIFY_SOCKET and WATCHDOG_USEC: READY=1 with every
    device active, WATCHDOG=1 at WatchdogSec/2, DISABLED until `teleop-bridge operator enable`
    over zenoh (a malformed request changes nothing), JSON log lines on stdout (one per event),
    SIGTERM: STOPPING=1, the shutdown event last, exit 0."""
    port = _free_port()
    cfg = _service_workcell(tmp_path, port)
    rx = NotifySocket(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=rx.path, WATCHDOG_USEC="400000",
               PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
    env.pop("JOURNAL_STREAM", None)
    out_path, err_path = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with out_path.open("w") as out, err_path.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "serve", "--config", str(cfg), "--out",
                                 str(tmp_path / "rec"), "--log-format", "json"], stdout=out, stderr=err, env=env,
                                cwd=tmp_path)
    try:
        t_ready = rx.wait("READY=1", START_TIMEOUT_S, proc)
        time.sleep(3.0)
        pings = [t for t in rx.times("WATCHDOG=1") if t >= t_ready]
        stdout_disabled = out_path.read_text()
        # a malformed request is refused and changes nothing
        bad = subprocess.run([sys.executable, "-c", (
            "import json, zenoh; c = zenoh.Config(); c.insert_json5('mode', '\"client\"');"
            "c.insert_json5('scouting/multicast/enabled', 'false');"
            f"c.insert_json5('connect/endpoints', '[\"tcp/127.0.0.1:{port}\"]'); s = zenoh.open(c);"
            "r = list(s.get('teleop_bridge/dvrk-priority/operator/enable', payload=b'{not json', timeout=5));"
            "print(r[0].err.payload.to_string()); s.close()")], env=env, capture_output=True, text=True,
            timeout=60)
        ok = subprocess.run([sys.executable, "-m", "bridge.cli", "operator", "enable", "--name", "dvrk-priority",
                             "--as", "alice", "--reason", "start of session", "--connect", f"tcp/127.0.0.1:{port}"],
                            env=env, capture_output=True, text=True, timeout=60)
        t_end = time.monotonic() + 30
        while '"code": "following"' not in out_path.read_text() and time.monotonic() < t_end:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(EXIT_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        rx.close()
    err = err_path.read_text()
    assert rc == 0, err
    assert "Traceback" not in err, err
    ready = [d for _, d in rx.got if d.startswith("READY=1")]
    assert ready == ["READY=1\nSTATUS=2 slaves and 2 masters active; teleoperation DISABLED until an operator "
                     "enables it"]
    # WatchdogSec/2 = 0.2 s: about 15 pings in 3 s; median interval within generous bounds
    gaps = np.diff(pings)
    assert len(pings) >= 8, pings
    assert 0.18 <= float(np.median(gaps)) <= 0.4, gaps
    assert float(gaps.min()) >= 0.15, gaps               # rate-limited: never faster than WatchdogSec/2
    assert rx.times("STOPPING=1") and rx.times("STOPPING=1")[0] > pings[-1] - 1.0
    # DISABLED until the operator's command
    assert '"code": "enabling"' not in stdout_disabled and '"code": "operator_command"' not in stdout_disabled
    assert "the payload must be JSON" in bad.stdout, bad.stdout + bad.stderr
    assert ok.returncode == 0 and "enable requested by alice" in ok.stdout, ok.stdout + ok.stderr
    lines = [json.loads(x) for x in out_path.read_text().splitlines()]
    for x in lines:
        assert set(x) == {"ts", "level", "source", "code", "message", "fields"}, x
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", x["ts"])
    codes = [x["code"] for x in lines]
    op = [x for x in lines if x["code"] == "operator_command"]
    assert len(op) == 1 and "enable requested by alice via zenoh" in op[0]["message"]
    assert "start of session" in op[0]["message"]
    assert codes.index("operator_command") < codes.index("enabling")
    assert codes[-2:] == ["stop_requested", "shutdown"], codes
    assert len(lines) < 40, "log lines per cycle?"             # events only, no per-cycle output
    session = list((tmp_path / "rec").glob("*-dvrk-priority"))
    assert len(session) == 1
    recorded = [json.loads(x)["code"] for x in (session[0] / "events.jsonl").read_text().splitlines()]
    assert recorded == [c for c in codes if c != "log"]


# ---------------------------------------------------------------- operator requests
@pytest.mark.parametrize("payload, why", [
    (b"", "must be JSON"), (b"[1]", "JSON object"), (b'{"operator": ""}', "operator"),
    (b'{"operator": "a b"}', "operator"), (b'{"operator": 3}', "operator"), (b'{"who": "x"}', "unknown keys"),
    (b'{"operator": "al", "reason": 5}', "reason"), (b'{"operator": "al", "reason": "' + b"x" * 201 + b'"}', "reason"),
    (b"\xff\xfe", "must be JSON"), (b'{"operator": NaN}', "operator")])
def test_malformed_operator_requests_are_refused(payload, why):
    with pytest.raises(ValueError, match=why):
        parse_request(payload)


def test_operator_request_names_who_asked_and_times_out_when_the_loop_is_gone():
    assert parse_request(b'{"operator": "alice@lab", "reason": " new\\nsession "}') == ("alice@lab", "new session")
    ops = OperatorCommands(deque(), timeout_s=0.2)
    assert ops.request("reboot", "alice", "x") == {"ok": False, "error": "unknown command 'reboot'; expected "
                                                   "enable or disable"}
    ans = ops.request("enable", "alice", "x")                  # nobody runs the queue
    assert not ans["ok"] and "did not take the request" in ans["error"] and "will not run" in ans["error"]


def _loopback_pair():
    """A peer session listening on a free loopback port and a client session connected to it
    (multicast scouting off)."""
    import zenoh

    port = _free_port()

    def cfg(**kw):
        c = zenoh.Config()
        c.insert_json5("scouting/multicast/enabled", "false")
        for k, v in kw.items():
            c.insert_json5(k, json.dumps(v))
        return c

    srv_s = zenoh.open(cfg(mode="peer", **{"listen/endpoints": [f"tcp/127.0.0.1:{port}"]}))
    return srv_s, zenoh.open(cfg(mode="client", **{"connect/endpoints": [f"tcp/127.0.0.1:{port}"]}))


def test_zenoh_operator_queries_reach_the_loop_and_bad_ones_change_nothing():
    srv_s, cli_s = _loopback_pair()
    ops = OperatorCommands()
    srv = ZenohOperatorServer(srv_s, "lab1", ops)
    calls, stop = [], threading.Event()

    class FakeBridge:
        state = type("S", (), {"name": "DISABLED"})()

        def emit(self, level, source, code, message):
            calls.append(("event", code, message))

        def enable(self):
            calls.append("enable")

        def disable(self):
            calls.append("disable")

    def loop():
        while not stop.is_set():
            while ops.queue:
                ops.queue.popleft()(FakeBridge())
            time.sleep(0.001)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        time.sleep(0.3)
        assert send(cli_s, "lab1", "disable", "bob")["ok"]
        assert calls[-1] == "disable" and "disable requested by bob via zenoh" in calls[-2][2]
        n = len(calls)
        r = list(cli_s.get("teleop_bridge/lab1/operator/enable", payload=b'{"operator": "x y"}', timeout=5))
        assert r[0].err is not None and "operator" in r[0].err.payload.to_string()
        r = list(cli_s.get("teleop_bridge/lab1/operator/selfdestruct", payload=b'{"operator": "x"}', timeout=5))
        assert r[0].err is not None and "unknown command" in r[0].err.payload.to_string()
        assert len(calls) == n and srv.refused == 2
        other = send(cli_s, "lab2", "enable", "bob", timeout_s=1.0)
        assert not other["ok"] and "no bridge 'lab2' answered" in other["error"]
    finally:
        stop.set()
        srv.close()
        cli_s.close()
        srv_s.close()


# ---------------------------------------------------------------- log lines
def _ev(code=Code.ENABLED, level=Level.INFO, message="slaves enabled"):
    return Event(t=12.5, cycle=2500, level=level, source="bridge", code=code, message=message)


class _Stream:
    def __init__(self):
        self.text = ""

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_json_log_lines_have_ts_level_source_code_message_and_fields():
    import logging

    s = _Stream()
    lines = LogLines("json", s, journal=False)
    lines.put(_ev())
    lines.put(_ev(Code.SLAVE_STALE, Level.FAULT, "no fresh sample\nfor 3 cycles"))
    lines.handler().handle(logging.LogRecord("teleop_bridge.realtime", logging.WARNING, "f", 1,
                                             "mlockall failed: %s", ("EPERM",), None))
    assert lines.close()
    objs = [json.loads(x) for x in s.text.splitlines()]
    assert len(objs) == 3
    assert objs[0]["level"] == "info" and objs[0]["source"] == "bridge" and objs[0]["code"] == "enabled"
    assert objs[0]["fields"] == {"t": 12.5, "cycle": 2500} and objs[0]["message"] == "slaves enabled"
    assert objs[1]["level"] == "fault" and objs[1]["message"] == "no fresh sample\nfor 3 cycles"
    assert objs[2] == {"ts": objs[2]["ts"], "level": "warning", "source": "teleop_bridge.realtime", "code": "log",
                       "message": "mlockall failed: EPERM", "fields": {}}
    with pytest.raises(ValueError, match="text, json"):
        LogLines("xml", s)


def test_text_log_lines_are_one_line_each_with_a_journal_priority_when_stdout_is_the_journal(tmp_path):
    s = _Stream()
    lines = LogLines("text", s, journal=True)
    lines.put(_ev(Code.SLAVE_STALE, Level.FAULT, "no fresh sample\nfor 3 cycles"))
    lines.put(_ev(Code.MASTER_STALE, Level.WARNING, "stale"))
    lines.put(_ev())
    lines.close()
    out = s.text.splitlines()
    assert len(out) == 3
    assert out[0].startswith("<3>") and out[0].endswith(
        "fault bridge slave_stale: no fresh sample for 3 cycles (t=12.5 cycle=2500)")
    assert out[1].startswith("<4>") and out[2].startswith("<6>")
    f = (tmp_path / "out.txt").open("w")
    st = os.fstat(f.fileno())
    assert stdout_is_journal(f, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
    assert not stdout_is_journal(f, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
    assert not stdout_is_journal(f, {})
    f.close()


def test_default_outputs_go_to_the_state_directory():
    assert default_out({"STATE_DIRECTORY": "/var/lib/teleop-bridge"}) == pathlib.Path("/var/lib/teleop-bridge")
    assert default_out({"STATE_DIRECTORY": "/var/lib/a:/var/lib/b"}) == pathlib.Path("/var/lib/a")
    assert default_out({}) == pathlib.Path("runs")


# ---------------------------------------------------------------- the unit file
def _unit(text):
    out, section = {}, None
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(section, {}).setdefault(key, []).append(value)
    return out


def test_unit_file_has_the_required_directives():
    u = _unit(UNIT.read_text())
    s = {k: v[-1] for k, v in u["Service"].items()}
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert float(s["WatchdogSec"].rstrip("s")) > 0
    assert s["Restart"] == "on-failure"
    assert s["User"] == "teleop-bridge"
    exe = s["ExecStart"].split()
    assert exe[1:4] == ["serve", "--config", "/etc/teleop-bridge/bridge.toml"]
    assert s["CPUSchedulingPolicy"] == "fifo" and 1 <= int(s["CPUSchedulingPriority"]) <= 99
    assert s["CPUAffinity"] and s["LimitMEMLOCK"] == "infinity" and int(s["LimitRTPRIO"]) >= 80
    assert s["StateDirectory"] == "teleop-bridge"
    assert s["KillSignal"] == "SIGTERM" and float(s["TimeoutStopSec"].rstrip("s")) > 0
    assert u["Install"]["WantedBy"] == ["multi-user.target"]
    # the command line parses: the service's entry point and its flags exist
    from bridge.cli import build_parser

    args = build_parser().parse_args(exe[1:])
    assert args.command == "serve" and args.log_format == "json"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    """`systemd-analyze verify` on the unit, with ExecStart pointing at an executable that exists
    here (the venv of /opt/teleop-bridge is a lab PC's). It exits 0 on mere warnings, so any
    output is a failure."""
    text = UNIT.read_text().replace("/opt/teleop-bridge/venv/bin/teleop-bridge", shutil.which("true"))
    assert shutil.which("true") in text
    unit = tmp_path / "teleop-bridge.service"
    unit.write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and not (r.stdout + r.stderr).strip(), r.stdout + r.stderr
    bad = tmp_path / "bad" / "teleop-bridge.service"
    bad.parent.mkdir()
    bad.write_text(text.replace("Type=notify", "Type=notifyy"))
    r = subprocess.run(["systemd-analyze", "verify", str(bad)], capture_output=True, text=True, timeout=120)
    assert "notifyy" in r.stdout + r.stderr                # the check does see a broken unit


# ---------------------------------------------------------------- the lock
def test_the_lock_pins_every_dependency_with_hashes_and_the_installs_use_it():
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"])
    # the extras the lock is resolved with (Makefile LOCK_EXTRAS); `reference` (DQ Robotics, a
    # pre-release, for one bench figure) is installed by hand and stays out of the lock
    extras = re.findall(r"--extra (\S+)", re.search(r"^LOCK_EXTRAS :=(.*)$", (REPO / "Makefile").read_text(), re.M).group(1))
    assert "test" in extras
    for extra in extras:
        wanted += project["optional-dependencies"][extra]
    text = (REPO / "requirements.lock").read_text()
    pins = dict(re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)", text, re.M))
    norm = {re.sub(r"[-_.]+", "-", k).lower(): v for k, v in pins.items()}
    for req in wanted:
        name = re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9_.-]+", req).group()).lower()
        assert name in norm, f"{req} is in pyproject.toml but not in requirements.lock: run `make lock`"
    blocks = re.split(r"\n(?=[A-Za-z0-9])", text[text.index("\n" + next(iter(pins))) + 1:])
    for block in blocks:
        assert "--hash=sha256:" in block, block[:80]
    mk = (REPO / "Makefile").read_text()
    assert "pip install -q --require-hashes -r $(LOCK)" in mk and "--no-deps" in mk
    assert "make test" in (REPO / ".ci" / "run").read_text()


def test_a_second_signal_during_the_services_stop_zeroes_every_master_and_exits_at_once(tmp_path, monkeypatch):
    """The service gives its masters to SignalStop: a second signal writes zero force to each of
    them and exits at once with 128 + its number (os._exit, stubbed here)."""
    from bridge import runtime as RT

    wc = W.load(_service_workcell(tmp_path), {"realtime": True})
    exits = []
    monkeypatch.setattr(RT.os, "_exit", exits.append)
    err = tmp_path / "stderr.txt"
    with err.open("w") as stream, SignalStop(stream=stream) as stop:
        svc = Service(wc, tmp_path, None, Notifier({}), None, stop)
        svc.build()
        written = {}
        for pr in svc.bridge.pairs:
            def spy(now, cmd, _name=pr.master.name, _real=pr.master.write):
                written[_name] = cmd
                return _real(now, cmd)
            monkeypatch.setattr(pr.master, "write", spy)
        stop._handle(signal.SIGTERM, None)
        assert stop() == "SIGTERM" and exits == []
        stop._handle(signal.SIGINT, None)
        svc.close()
    assert exits == [130]
    assert sorted(written) == ["MTML", "MTMR"]
    assert not any(np.any(c.force) or np.any(c.torque) for c in written.values())
    assert "zero force written to MTML, MTMR" in err.read_text()


def test_serve_exits_4_with_a_log_line_when_the_operator_session_cannot_open(tmp_path, capsys):
    """The zenoh endpoint is taken: no READY, the devices were never started, a log line says
    why, exit 4 (systemd tries again); a missing config file is exit 3, also with a log line."""
    from bridge.cli import _config_errors
    from bridge.service import serve

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        cfg = _service_workcell(tmp_path, busy.getsockname()[1])
        assert serve(str(cfg), str(tmp_path / "rec"), "json", False, _config_errors) == 4
    finally:
        busy.close()
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert lines[-1]["level"] == "error" and "the service stopped" in lines[-1]["message"]
    assert serve(str(tmp_path / "none.toml"), str(tmp_path), "text", False, _config_errors) == 3
    assert "configuration error" in capsys.readouterr().out


def test_serve_publishes_its_status_for_monitors_and_withdraws_its_token_at_the_stop(tmp_path):
    """With [monitoring] enabled the service starts the publisher: a monitor on loopback sees the
    status (DISABLED: the service never enables itself) and the bridge's liveliness token, which
    goes when the service stops on SIGTERM (exit 0)."""
    zenoh = pytest.importorskip("zenoh")
    port = _free_port()
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    z = zenoh.open(c)
    try:
        status = z.declare_subscriber("teleop_bridge/*/status", zenoh.handlers.RingChannel(100))
        wc = W.load(_service_workcell(tmp_path), {"realtime": True, "monitoring.enabled": True,
                                                  "monitoring.zenoh": {"connect": [f"tcp/127.0.0.1:{port}"]}})
        seen, tokens = [], []

        def monitor():
            t_end = time.monotonic() + START_TIMEOUT_S
            while not seen and time.monotonic() < t_end:
                s = status.try_recv()
                if s is None:
                    time.sleep(0.02)
                    continue
                seen.append((str(s.key_expr), json.loads(s.payload.to_bytes())))
            tokens.append([str(r.ok.key_expr) for r in z.liveliness().get("teleop_bridge/**", timeout=5.0)
                           if r.ok is not None])
            os.kill(os.getpid(), signal.SIGTERM)

        out = tmp_path / "session"
        out.mkdir()
        with SignalStop() as stop:
            svc = Service(wc, out, None, None, None, stop)
            svc.build()
            th = threading.Thread(target=monitor, daemon=True)
            th.start()
            rc = svc.run()
            th.join(10)
        assert rc == 0
        (key, st), = seen
        assert key == f"teleop_bridge/{wc.name}/status" and st["state"] == "DISABLED"
        assert tokens and any(wc.name in t for t in tokens[0]), tokens
        assert svc.monitor is None                              # closed with the service
        left = [str(r.ok.key_expr) for r in z.liveliness().get("teleop_bridge/**", timeout=2.0) if r.ok is not None]
        assert not any(wc.name in t for t in left), left
    finally:
        z.close()


def test_an_operator_request_that_timed_out_never_runs_later():
    """Review hR: a request answered "did not take the request" stayed queued and ran once the
    loop got to it (e.g. an enable asked while the devices were still starting, executed after
    the operator was told it failed)."""
    ops = OperatorCommands(deque(), timeout_s=0.1)
    ans = ops.request("enable", "alice", "x")          # the loop is not cycling yet
    assert not ans["ok"] and "will not run" in ans["error"]
    calls = []

    class FakeBridge:
        state = type("S", (), {"name": "DISABLED"})()

        def emit(self, *a):
            calls.append("event")

        def enable(self):
            calls.append("enable")

        def disable(self):
            calls.append("disable")

    while ops.queue:                                   # the loop starts cycling afterwards
        ops.queue.popleft()(FakeBridge())
    assert calls == []
    # a request the loop takes in time still runs and is answered
    t = threading.Thread(target=lambda: (time.sleep(0.02), ops.queue.popleft()(FakeBridge())))
    t.start()
    assert ops.request("disable", "alice", "x")["ok"]
    t.join()
    assert calls == ["event", "disable"]


def test_a_flood_of_operator_queries_does_not_stop_the_sessions_device_data():
    """Review hR: the operator queryable used zenoh's default FIFO channel (bounded, blocking):
    with the loop not taking requests (starting its devices, or stalled) a few hundred queries
    filled it and blocked zenoh's receive thread, so the session (shared with the crtk_zenoh
    devices) delivered no more samples."""
    srv_s, cli_s = _loopback_pair()
    got = []
    sub = srv_s.declare_subscriber("dev/measured_js", lambda s: got.append(1))
    srv = ZenohOperatorServer(srv_s, "lab1", OperatorCommands(deque(maxlen=64), timeout_s=0.5))
    try:
        time.sleep(0.3)
        pub = cli_s.declare_publisher("dev/measured_js")
        pending = [cli_s.get("teleop_bridge/lab1/operator/enable", payload=b'{"operator": "bob"}', timeout=30)
                   for _ in range(400)]                       # nobody runs the queue
        time.sleep(1.0)
        for _ in range(5):
            pub.put(b"q")
            time.sleep(0.1)
        t_end = time.monotonic() + 3.0
        while len(got) < 5 and time.monotonic() < t_end:
            time.sleep(0.05)
        assert len(got) == 5, f"{len(got)} of 5 device samples delivered during the query flood"
        del pending
    finally:
        srv.close()
        sub.undeclare()
        cli_s.close()
        srv_s.close()


def test_a_run_that_starts_disabled_asks_every_device_to_disable_before_its_first_cycle():
    """Review hR: ``Runner.run(enable=False)`` (serve) left every device as its activate left it
    (a can402 robot: every drive in OPERATION ENABLED; tests/test_can402.py shows the effect).
    Now every device is asked to disable once started, before the loop's first cycle."""
    from test_bridge import make

    b, runner, slaves, masters = make()
    asked: dict[str, list[str]] = {}
    for dev in [*slaves, *masters]:
        real = dev.on_request_state

        def rec(command, dev=dev, real=real):
            asked.setdefault(dev.name, []).append(command)
            return real(command)
        dev.on_request_state = rec
    at_first_cycle = {}
    runner.run(0.01, actions=[(0.0, lambda br: at_first_cycle.update({k: list(v) for k, v in asked.items()}))],
               enable=False)
    assert at_first_cycle == {dev.name: ["disable"] for dev in [*slaves, *masters]}
    assert b.state.name == "DISABLED"


def _serve_until(svc, pred, timeout_s=START_TIMEOUT_S, sig=signal.SIGTERM):
    """Run ``svc`` in this (the main) thread until ``pred()`` holds, then signal the stop."""
    def watcher():
        t_end = time.monotonic() + timeout_s
        while not pred() and time.monotonic() < t_end:
            time.sleep(0.02)
        os.kill(os.getpid(), sig)

    th = threading.Thread(target=watcher, daemon=True)
    th.start()
    rc = svc.run()
    th.join(10)
    return rc


@pytest.mark.parametrize("where", ["default", "unwritable"])
def test_serve_records_each_start_when_the_workcell_says_so(tmp_path, where):
    """[recording] enabled: each start of the service writes recording.mcap in its output folder,
    closed after the shutdown event (read back: cycles, the service's events, the workcell). A
    recording that cannot be opened is a warning event and the service runs unrecorded."""
    from bridge.recording import read

    ov = {"realtime": True, "recording.enabled": True}
    if where == "unwritable":
        blocker = tmp_path / "a-file"
        blocker.write_text("not a folder")
        ov["recording.path"] = str(blocker / "rec.mcap")
    wc = W.load(_service_workcell(tmp_path), ov)
    out = tmp_path / "session"
    out.mkdir()
    with SignalStop() as stop:
        svc = Service(wc, out, None, None, None, stop)
        svc.build()
        b = svc.bridge
        rc = _serve_until(svc, lambda: b.cycle > 200)
    assert rc == 0 and svc.recorder is None
    codes = [e.code for e in b.events]
    if where == "unwritable":
        (warn,) = [e for e in b.events if e.code is Code.RECORDER_ERROR]
        assert "not recording" in warn.message and "runs unrecorded" in warn.message
        assert Code.SHUTDOWN in codes and not (out / "recording.mcap").exists()
        return
    rec = read(out / "recording.mcap")
    assert rec.recorder.n > 150                     # the cycles of the run, from the file
    got = [e["code"] for e in rec.events]
    assert got[-1] == "shutdown" and "stop_requested" in got and "service" in got
    assert rec.name == wc.name and Code.RECORDER_ERROR not in codes


def test_close_goes_on_past_a_part_that_raises_and_always_closes_the_events_file(tmp_path, capsys):
    """Review: a zenoh session whose release raised left the events file open. Each part that
    raises is named on stderr and the next ones are still closed."""
    from bridge.service import Service

    wc = W.load(shipped_variant(tmp_path, "dvrk-priority", SLOW_REAL_CLOCK), {"realtime": True})
    svc = Service(wc, tmp_path)
    closed = []

    class Part:
        def __init__(self, name, fail):
            self.name, self.fail = name, fail

        def close(self):
            closed.append(self.name)
            if self.fail:
                raise RuntimeError(f"{self.name} broke")
        release = close

    svc.monitor, svc.zenoh_server, svc._zenoh = Part("monitor", True), Part("server", True), Part("session", True)
    svc.outputs.insert(0, Part("first output", True))
    svc.close()
    assert closed == ["monitor", "server", "session", "first output"]
    assert svc.events_file._closed and svc.events_file.file.closed
    err = capsys.readouterr().err
    for what in ("the monitoring publisher: RuntimeError: monitor broke", "the operator queryables: RuntimeError",
                 "the zenoh session: RuntimeError: session broke", "Part: RuntimeError: first output broke"):
        assert f"teleop-bridge: closing {what}" in err, err
