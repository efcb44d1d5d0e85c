"""`teleop-bridge run` as an operator and systemd see it: signals, exit status, messages, and
events.jsonl written off the control cycle (issue 9, findings 3, 6, 7, 8).

The signal tests run the real command in a subprocess on the real clock; every subprocess is
bounded by a timeout.
"""
import gc
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from bridge import cli
from conftest import SLOW_REAL_CLOCK, shipped_variant
from bridge import runtime as RT
from bridge.event_file import EventFileWriter
from bridge.events import Code, Event, Level
from bridge.runtime import SignalStop
from bridge.scenario_run import run_scenario

REPO = pathlib.Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 120.0   # building the scene and enabling, on a loaded 2-core VM
EXIT_TIMEOUT_S = 60.0
# The signal tests are about signals: on these shared VMs a real-clock run can end in an overrun
# storm (FAULT, exit 4), so that watchdog is set out of reach here; the rest is the default.
# (conftest.SLOW_REAL_CLOCK: the dVRK workcell at 200 Hz, 100 overruns in a row before the storm fault)


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


# ---------------------------------------------------------------- signals (finding 3)
class _Run:
    """`teleop-bridge run --realtime --duration 30` in a subprocess, stdout/stderr to files."""

    def __init__(self, tmp_path):
        cfg = shipped_variant(tmp_path, "dvrk-priority", SLOW_REAL_CLOCK)
        self.out = tmp_path / "out"
        self.err_path = tmp_path / "stderr.txt"
        self.out_path = tmp_path / "stdout.txt"
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
        with self.err_path.open("w") as err, self.out_path.open("w") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--realtime",
                 "--duration", "30", "--quiet", "--out", str(self.out)],
                stdout=out, stderr=err, cwd=tmp_path, env=env)

    @property
    def stderr(self):
        return self.err_path.read_text()

    def run_dir(self):
        dirs = list(self.out.glob("*-dvrk-priority"))
        return dirs[0] if dirs else None

    def wait_for(self, pred, timeout, what):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if pred():
                return
            if self.proc.poll() is not None:
                pytest.fail(f"the run exited ({self.proc.returncode}) before {what}:\n{self.stderr}")
            time.sleep(0.005)
        self.kill()
        pytest.fail(f"timed out waiting for {what}:\n{self.stderr}")

    def wait_until_running(self):
        def running():
            d = self.run_dir()
            if d is None or not (d / "events.jsonl").exists():
                return False
            text = (d / "events.jsonl").read_text()
            return '"code": "enabled"' in text or '"code": "following"' in text
        self.wait_for(running, START_TIMEOUT_S, "an 'enabled' event in events.jsonl")

    def wait_exit(self, timeout=EXIT_TIMEOUT_S):
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"the run did not exit within {timeout} s:\n{self.stderr}")

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_stops_a_realtime_run_in_order(tmp_path, sig):
    """SIGTERM (systemd, `timeout`) and SIGINT (Ctrl-C): the loop ends, the slaves hold, the
    masters get zero force, the devices shut down, events, summary and plots are written, exit 0."""
    run = _Run(tmp_path)
    try:
        run.wait_until_running()
        t_sig = time.monotonic()
        run.proc.send_signal(sig)
        rc = run.wait_exit()
        took = time.monotonic() - t_sig
    finally:
        run.kill()
    err = run.stderr
    name = sig.name
    assert rc == 0, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert f"{name} received: stopping" in err
    assert f"stopped by {name} after" in err
    assert took < 30.0                               # it stopped, it did not run its 30 s
    d = run.run_dir()
    s = json.loads((d / "summary.json").read_text())
    assert s["loop"]["stopped_by"] == name
    assert s["cycles"] > 0 and s["final_state"] in ("ENABLING", "ALIGNING", "FOLLOWING", "CLUTCHED")
    events = _lines(d / "events.jsonl")
    assert events, "events.jsonl is empty"
    codes = [e["code"] for e in events]
    assert codes[-2:] == ["stop_requested", "shutdown"], codes
    assert name in events[-2]["message"] and "zero force" in events[-1]["message"]
    # every event of the run reached the file, in order (the summary holds them all)
    assert events == s["events"]
    assert s["events_file"]["dropped"] == 0 and s["events_file"]["written"] == len(events)
    assert sorted(p.name for p in d.glob("*.png")) == ["fig3_trajectories_force.png", "shaft_distance.png"]


def test_a_second_signal_exits_at_once_after_zeroing_every_master(tmp_path):
    """The first SIGTERM starts the orderly stop; a second signal (here SIGINT) while it is under
    way exits at once with 128 + its number (130), after a zero-force write to each master."""
    run = _Run(tmp_path)
    try:
        run.wait_until_running()
        run.proc.send_signal(signal.SIGTERM)
        run.wait_for(lambda: "SIGTERM received" in run.stderr, EXIT_TIMEOUT_S, "the first signal's message")
        t_second = time.monotonic()
        run.proc.send_signal(signal.SIGINT)
        rc = run.wait_exit()
        took = time.monotonic() - t_second
    finally:
        run.kill()
    err = run.stderr
    assert rc == 128 + signal.SIGINT == 130, err
    assert "second signal (SIGINT)" in err and "exiting at once with status 130" in err
    assert "zero force written to MTML, MTMR" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert took < 5.0
    assert not (run.run_dir() / "summary.json").exists()   # "at once": no outputs after it


def test_signal_handlers_are_installed_only_for_the_run_and_restored(tmp_path):
    """Within the block SIGTERM/SIGINT set the stop reason (no exception); after it the previous
    handlers are back, also after a run through the command line."""
    before = {s: signal.getsignal(s) for s in SignalStop.SIGNALS}
    with SignalStop() as stop:
        assert stop.installed and stop() is None
        for s in SignalStop.SIGNALS:
            assert signal.getsignal(s) == stop._handle
        os.kill(os.getpid(), signal.SIGTERM)
        t_end = time.monotonic() + 5.0
        while stop() is None and time.monotonic() < t_end:
            time.sleep(0.001)
        assert stop() == "SIGTERM"
    assert {s: signal.getsignal(s) for s in SignalStop.SIGNALS} == before
    assert cli.main(["run", "--duration", "0.05", "--quiet", "--out", str(tmp_path)]) == 0
    assert {s: signal.getsignal(s) for s in SignalStop.SIGNALS} == before


class _StopAfter:
    """A ``stop`` for run_scenario that asks to stop after ``n`` checks (simulated time)."""

    def __init__(self, n):
        self.n, self.calls, self.masters = n, 0, []

    def attach(self, masters, now, heartbeat):
        self.masters = masters

    def __call__(self):
        self.calls += 1
        return "TEST" if self.calls > self.n else None


def test_a_stopped_run_holds_zeroes_the_masters_shuts_down_and_restores_the_settings(monkeypatch):
    """In order, after the stop: the cycle ends; every slave gets its current setpoint again
    (hold) and every master zero force; the devices shut down (`shutdown`, the last event); and
    the real-time settings are restored after that."""
    order = []
    real_apply = RT.apply_realtime

    def spy_apply(settings, log):
        applied = real_apply(settings, log)
        restore = applied.restore

        def spy_restore():
            order.append(("restore", [e.code for e in res_bridge[0].events][-1:]))
            restore()
        applied.restore = spy_restore
        return applied

    res_bridge = []
    real_init = RT.Runner.__init__

    def spy_init(self, bridge, *a, **kw):
        res_bridge.append(bridge)
        real_init(self, bridge, *a, **kw)

    monkeypatch.setattr(RT, "apply_realtime", spy_apply)
    monkeypatch.setattr(RT.Runner, "__init__", spy_init)
    stop = _StopAfter(2500)
    res = run_scenario("dvrk-priority", duration=10.0, stop=stop)
    b = res.bridge
    assert res.summary["cycles"] == 2500 and res.summary["loop"]["stopped_by"] == "TEST"
    assert [e.code for e in b.events][-2:] == [Code.STOP_REQUESTED, Code.SHUTDOWN]
    assert order == [("restore", [Code.SHUTDOWN])]          # restored after the shutdown
    assert gc.isenabled()
    assert b.state.name == "FOLLOWING"
    for m in stop.masters:                                  # the masters the stop was given
        assert m.last_command is not None and not np.any(m.last_command.force)
    assert any(np.any(c.force) for _, c in b.pairs[0].master.commands), "no force before the stop"
    for dev in b.slaves:                                    # the last setpoints repeat: hold
        (t1, c1), (t2, c2) = list(dev.commands)[-2:]
        assert np.array_equal(c1.position, c2.position) and not np.any(c2.velocity)


def test_zero_masters_writes_zero_force_to_every_attached_master():
    class M:
        def __init__(self, name):
            self.name, self.writes = name, []

        def write(self, now, cmd):
            self.writes.append((now, cmd))
            return True

    ms = [M("a"), M("b")]
    stop = SignalStop()
    stop.attach(ms, now=lambda: 12.5, heartbeat=lambda: 41)
    assert stop.zero_masters() == ["a", "b"]
    for m in ms:
        (now, cmd), = m.writes
        assert now == 12.5 and cmd.heartbeat == 42 and not cmd.force.any() and not cmd.torque.any()


# ---------------------------------------------------------------- events.jsonl off the cycle (finding 6)
def _event(i):
    return Event(t=1.0 + i * 1e-3, cycle=i, level=Level.INFO, source="bridge", code=Code.FOLLOWING,
                 message=f"event {i}")


class SlowFile:
    """A file whose every write takes ``delay`` s (a slow disk, an NFS mount)."""

    def __init__(self, delay=0.05, gate=None):
        self.delay, self.gate = delay, gate
        self.chunks, self.closed, self.writing = [], False, threading.Event()

    def write(self, text):
        self.writing.set()
        if self.gate is not None:
            self.gate.wait(10.0)
        time.sleep(self.delay)
        self.chunks.append(text)

    def flush(self):
        time.sleep(self.delay)

    def close(self):
        self.closed = True


def test_the_event_sink_does_no_io_and_every_event_reaches_the_file_in_order():
    f = SlowFile(delay=0.05)
    w = EventFileWriter(f, interval_s=0.01)
    n = 2000
    t0 = time.perf_counter()
    for i in range(n):
        w.put(_event(i))
        if i % 500 == 0:
            time.sleep(0.03)   # let the writer start on a slow write while the "loop" goes on
    caller = time.perf_counter() - t0 - 4 * 0.03
    # Writing in the caller would cost at least one 50 ms write (and flush) per event, 200 s in
    # all; the caller took well under a second (the bound leaves room for a loaded VM).
    assert caller < 1.0, caller
    assert w.close()
    assert f.closed
    lines = [json.loads(x) for x in "".join(f.chunks).splitlines()]
    assert lines == [_event(i).as_dict() for i in range(n)]
    assert w.written == n and w.dropped == 0 and w.error is None


def test_a_full_event_queue_drops_and_counts_never_blocks():
    gate = threading.Event()
    f = SlowFile(delay=0.0, gate=gate)
    w = EventFileWriter(f, capacity=5, interval_s=0.001)
    w.put(_event(0))
    assert f.writing.wait(5.0)           # the writer holds event 0 in a stuck write
    t = time.perf_counter()
    for i in range(1, 21):
        w.put(_event(i))
    assert time.perf_counter() - t < 1.0      # blocking on the stuck write would take 10 s
    assert w.dropped == 15 and w.pending == 5
    gate.set()
    assert w.close()
    lines = [json.loads(x) for x in "".join(f.chunks).splitlines()]
    assert [e["cycle"] for e in lines] == [0, 1, 2, 3, 4, 5]
    assert w.written == 6 and w.dropped == 15


def test_an_event_file_that_fails_is_reported_not_raised():
    class Broken(SlowFile):
        def write(self, text):
            raise OSError(28, "No space left on device")

    w = EventFileWriter(Broken(delay=0.0), interval_s=0.001)
    for i in range(10):
        w.put(_event(i))
    assert w.close()
    assert w.written == 0 and w.lost == 10 and "No space left" in w.error


# ---------------------------------------------------------------- exit status (finding 7)
def test_a_run_that_ends_in_fault_exits_4_with_its_outputs(tmp_path, capsys):
    """The right tool starts inside a restricted zone (the board plane moved up to 20 mm, the tip
    is at 10 mm): the bridge does not enable, a deterministic FAULT in simulated time. Exit 4, the
    outputs are written anyway and say why."""
    cfg = shipped_variant(tmp_path, "dvrk-priority", {"offset = 0.0 ": "offset = 0.02 "})
    rc = cli.main(["run", "--config", str(cfg), "--duration", "2", "--quiet", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == cli.EXIT_FAULT == 4, err
    assert "the run ended in FAULT (bridge: not enabling: board inside the restricted zone" in err, err
    assert "distance -10.000 mm, d_safe 2.000 mm" in err
    d = next((tmp_path / "out").iterdir())
    s = json.loads((d / "summary.json").read_text())
    assert s["final_state"] == "FAULT" and s["faults"]
    events = _lines(d / "events.jsonl")
    assert events == s["events"] and events[-1]["code"] == "shutdown"
    assert any(e["level"] == "fault" for e in events)


def test_a_run_that_ends_well_exits_0(tmp_path):
    assert cli.main(["run", "--duration", "0.2", "--quiet", "--out", str(tmp_path)]) == cli.EXIT_OK == 0


# ---------------------------------------------------------------- messages, not tracebacks (finding 8)
def _bad_cases(tmp):
    a_file = tmp / "a_file"
    a_file.write_text("x")
    a_dir = tmp / "a_dir"
    a_dir.mkdir()
    out = ["--out", str(tmp / "out"), "--quiet"]
    return [
        (["run", "--duration", "inf", *out], 2, "argument --duration: expected seconds in (0, 86400], found inf"),
        (["run", "--duration", "nan", *out], 2, "argument --duration: expected seconds in (0, 86400], found nan"),
        (["run", "--duration", "1e9", *out], 2, "argument --duration: expected seconds in (0, 86400], found 1e9"),
        (["run", "--duration", "0", *out], 2, "argument --duration: expected seconds in (0, 86400], found 0"),
        (["run", "--duration", "ten", *out], 2, "argument --duration: expected a number of seconds, found 'ten'"),
        (["run", "--beta", "1.5", *out], 2, "argument --beta: beta must be in (0, 1), got 1.5"),
        (["run", "--scenario", "nope", *out], 2, "argument --scenario: invalid choice: 'nope'"),
        (["run", "--out", str(a_file), "--quiet"], 2, f"--out: {a_file} is a file, expected a folder"),
        (["run", "--out", str(a_file / "sub"), "--quiet"], 2, f"--out: cannot write in folder {a_file / 'sub'}"),
        (["run", "--plots", str(a_file), *out], 2, f"--plots: {a_file} is a file, expected a folder"),
        (["run", "--plots", str(a_file / "p"), *out], 2, f"--plots: cannot write in folder {a_file / 'p'}"),
        (["run", "--summary", str(a_dir), *out], 2, f"--summary: {a_dir} is a folder, expected a file name"),
        (["run", "--summary", str(a_file / "s.json"), *out], 2,
         f"--summary: {a_file} is a file, expected a folder for the file"),
        (["bench", "controller", "--steps", "0"], 2, "argument --steps: expected an integer >= 1, found 0"),
        (["bench", "controller", "--steps", "1.5"], 2, "argument --steps: expected an integer >= 1, found '1.5'"),
        (["bench", "loop", "--seconds", "-1"], 2, "argument --seconds: expected seconds in (0, 86400], found -1"),
        (["bench", "loop", "--seconds", "inf"], 2, "argument --seconds: expected seconds in (0, 86400], found inf"),
        (["run", "--no-such-flag"], 2, "unrecognized arguments: --no-such-flag"),
        (["run", "--config", str(tmp / "missing.toml"), *out], 3, "configuration error: "),
        (["run", "--config", str(a_file), *out], 3, "configuration error: "),
    ]


CASE_IDS = ["duration-inf", "duration-nan", "duration-1e9", "duration-0", "duration-text", "beta", "scenario",
            "out-file", "out-under-file", "plots-file", "plots-under-file", "summary-dir", "summary-under-file",
            "steps-0", "steps-float", "seconds-negative", "seconds-inf", "unknown-flag", "config-missing",
            "config-bad"]


@pytest.mark.parametrize("case", range(len(CASE_IDS)), ids=CASE_IDS)
def test_bad_usage_exits_with_a_message_naming_the_flag(tmp_path, capsys, case):
    argv, code, message = _bad_cases(tmp_path)[case]
    rc = cli.main(argv)   # any exception (a traceback) fails the test
    err = capsys.readouterr().err
    assert rc == code, err
    assert message in err, err
    assert "Traceback" not in err
    assert not list((tmp_path / "out").glob("*-*-*"))   # nothing ran: no run folder was made


def test_a_run_shorter_than_one_period_writes_its_summary_and_says_there_are_no_plots(tmp_path, capsys):
    rc = cli.main(["run", "--duration", "1e-9", "--quiet", "--out", str(tmp_path)])
    out, err = capsys.readouterr()
    assert rc == 0 and "Traceback" not in err
    assert "plots:   none (the run recorded 0 cycles)" in out
    s = json.loads((next(tmp_path.iterdir()) / "summary.json").read_text())
    assert s["cycles"] == 0 and s["final_state"] == "DISABLED"


def test_a_bad_flag_value_exits_2_from_the_real_entry_point(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
    p = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "--duration", "inf"], capture_output=True,
                       text=True, timeout=EXIT_TIMEOUT_S, cwd=tmp_path, env=env)
    assert p.returncode == 2
    assert "argument --duration: expected seconds in (0, 86400], found inf" in p.stderr
    assert "Traceback" not in p.stderr
