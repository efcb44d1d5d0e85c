"""``teleop-bridge monitor`` in a pseudo-terminal, read back with pyte (a terminal emulator), against
a simulated ``teleop-bridge run`` whose monitoring publisher listens on loopback: the screen shows
the bridge's state, per-pair forces, constraint margins and loop lateness, then GONE when the run
ends; a name no bridge has is NOT FOUND; Ctrl-C exits 0. Every wait has a timeout."""
import fcntl
import os
import pathlib
import pty
import re
import signal
import struct
import subprocess
import sys
import termios
import threading
import time

import pytest

pyte = pytest.importorskip("pyte")
pytest.importorskip("rich")
pytest.importorskip("zenoh")

from conftest import shipped_variant  # noqa: E402
from test_fake_dvrk import _free_port  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
COLS, ROWS = 140, 60


def _env():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]),
               TERM="xterm-256color")
    env.pop("COLUMNS", None)
    env.pop("LINES", None)
    return env


class PtyProcess:
    """A CLI process whose controlling terminal is a pty we read with pyte."""

    def __init__(self, args, cwd):
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, COLS, 0, 0))

        def ctty():
            os.setsid()
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)
        self.proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", *args], stdin=slave, stdout=slave,
                                     stderr=slave, cwd=cwd, env=_env(), preexec_fn=ctty, close_fds=True)
        os.close(slave)
        self.screen = pyte.Screen(COLS, ROWS)
        self.stream = pyte.ByteStream(self.screen)
        self.lock = threading.Lock()
        self.raw = bytearray()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            if not data:
                return
            with self.lock:
                self.raw += data
                self.stream.feed(data)

    def text(self) -> str:
        with self.lock:
            return "\n".join(self.screen.display)

    def wait_screen(self, pred, timeout, what):
        t_end = time.monotonic() + timeout
        while True:
            txt = self.text()
            if pred(txt):
                return txt
            if self.proc.poll() is not None:
                time.sleep(0.2)
                txt = self.text()
                if pred(txt):
                    return txt
                pytest.fail(f"the monitor exited ({self.proc.returncode}) before {what}:\n{txt}")
            if time.monotonic() > t_end:
                pytest.fail(f"timed out after {timeout} s waiting for {what}; screen:\n{txt}")
            time.sleep(0.1)

    def ctrl_c(self):
        os.write(self.master, b"\x03")

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        try:
            os.close(self.master)
        except OSError:
            pass


def test_the_monitor_shows_a_running_bridge_then_gone_and_ctrl_c_exits_0(tmp_path):
    port = _free_port()
    cfg = shipped_variant(tmp_path, "dvrk-priority", append=(
        f'\n[monitoring]\nenabled = true\ntelemetry_hz = 20.0\nstatus_hz = 4.0\n'
        f'[monitoring.zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'))
    mon = PtyProcess(["monitor", "--connect", f"tcp/127.0.0.1:{port}", "dvrk-priority"], tmp_path)
    run = None
    try:
        mon.wait_screen(lambda t: "dvrk-priority" in t, 60.0, "the monitor's first screen")
        with (tmp_path / "run.txt").open("w") as out:
            run = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--duration", "10",
                                    "--quiet", "--out", str(tmp_path / "runs")], stdout=out, stderr=subprocess.STDOUT,
                                   cwd=tmp_path, env=_env())
        screen = mon.wait_screen(lambda t: "FOLLOWING" in t and "shaft_shaft" in t and "lateness" in t
                                 and "MTML" in t, 120.0, "the bridge FOLLOWING, its constraints and loop")
        print("\n" + screen)
        lines = screen.splitlines()
        # one row per pair with its state and force; one per constraint with distance, margin, a bar
        rows = [ln.strip("│ ") for ln in lines]
        assert any(r.startswith("left") and "MTML -> left" in r and "FOLLOWING" in r for r in rows), screen
        board = next(r for r in rows if r.startswith("board"))
        assert "█" in board or "░" in board
        assert "lateness median" in screen and "p99" in screen
        assert "GONE" not in screen and "NOT FOUND" not in screen
        # recent events, one a line (which ones depends on when the screen was read)
        assert "events:" in screen and re.search(r"t=\d+\.\d{3} (info|warning|fault) ", screen), screen
        assert run.wait(120) == 0, (tmp_path / "run.txt").read_text()
        screen = mon.wait_screen(lambda t: "GONE since" in t, 30.0, "GONE after the run ended")
        assert "liveliness token withdrawn" in screen
        mon.ctrl_c()
        assert mon.proc.wait(30) == 0
        assert "monitor: stopped by SIGINT" in mon.wait_screen(lambda t: "monitor: stopped" in t, 10.0, "the last line")
    finally:
        if run is not None and run.poll() is None:
            run.send_signal(signal.SIGTERM)
            run.wait(30)
        mon.close()


def test_a_bridge_that_is_not_there_is_not_found_and_ctrl_c_exits_0(tmp_path):
    port = _free_port()
    mon = PtyProcess(["monitor", "--connect", f"tcp/127.0.0.1:{port}", "--find-timeout", "1", "nobody"], tmp_path)
    try:
        screen = mon.wait_screen(lambda t: "NOT FOUND" in t, 60.0, "NOT FOUND")
        assert "nobody: NOT FOUND: no bridge nobody on tcp/127.0.0.1:" in screen
        mon.ctrl_c()
        assert mon.proc.wait(30) == 0
    finally:
        mon.close()


def test_the_view_ignores_payloads_that_are_not_json_objects_and_tracks_liveliness():
    """In process: what the monitor makes of garbage, of a status and of a token that comes and goes."""
    import json as _json

    import zenoh

    from bridge.monitor_view import Monitor, render

    port = _free_port()

    def session(listen=None, connect=None):
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("listen/endpoints", _json.dumps(listen or []))
        c.insert_json5("connect/endpoints", _json.dumps(connect or []))
        return zenoh.open(c)
    bridge = session(listen=[f"tcp/127.0.0.1:{port}"])
    watcher = session(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        mon = Monitor(watcher, ["lab"], find_timeout_s=0.5)
        token = bridge.liveliness().declare_token("teleop_bridge/lab/alive")
        pub = bridge.declare_publisher("teleop_bridge/lab/status")

        def until(pred, what, timeout=20.0):
            t_end = time.monotonic() + timeout
            while not pred():
                if time.monotonic() > t_end:
                    pytest.fail(f"timed out waiting for {what}")
                pub.put(payload[0])
                mon.poll()
                time.sleep(0.05)
        payload = [b"\xff not json"]
        until(lambda: mon.bad_payloads > 0, "a bad payload counted")
        payload = [b"[1, 2]"]
        n = mon.bad_payloads
        until(lambda: mon.bad_payloads > n, "a JSON array counted as bad")
        payload = [_json.dumps({"state": "FOLLOWING", "pairs": {"p": {"state": "FOLLOWING", "force_norm_N": None}},
                                "loop": {"lateness_us": {"median": 1.0, "p99": None, "max": 2.0}},
                                "recent_events": [{"t": 1.0, "cycle": 3, "level": "info", "source": "bridge",
                                                   "code": "enabling", "message": "hello"}, "junk"]}).encode()]
        until(lambda: mon.views["lab"].status is not None and mon.label(mon.views["lab"]) == "ALIVE", "the status")
        assert [e["message"] for e in mon.views["lab"].events] == ["hello"]   # once, though sent many times
        from rich.console import Console

        con = Console(width=120, record=True, file=open(os.devnull, "w"))
        con.print(render(mon, "here"))
        text = con.export_text()
        assert "lab  FOLLOWING" in text and "hello" in text and "payloads were not JSON objects" in text
        token.undeclare()
        until(lambda: mon.label(mon.views["lab"]) == "GONE", "GONE")
        mon.close()
    finally:
        watcher.close()
        bridge.close()
