"""``teleop-bridge serve``: the bridge as a systemd service (deploy/teleop-bridge.service).

On the real clock, until SIGTERM or SIGINT:

1. load the workcell (``--config``, /etc/teleop-bridge/bridge.toml under systemd), open the
   session's outputs (a folder per start in ``--out``, default ``$STATE_DIRECTORY``: events.jsonl,
   and whatever ``Service.outputs`` gets, e.g. an MCAP recorder) and the log lines on stdout;
2. build the devices and start them (configure, activate); if one fails, no loop: the devices
   are shut down and the exit status is 4, so that ``Restart=on-failure`` tries again;
3. ``READY=1`` to systemd, then the loop, with teleoperation DISABLED: it is never enabled
   automatically, after a boot or after a restart; an operator enables it (``bridge.operator``:
   a zenoh query on ``teleop_bridge/<name>/operator/enable``, or ``--console``). The loop itself
   sends ``WATCHDOG=1`` (every WatchdogSec/2): a stuck loop is killed by systemd;
4. SIGTERM or SIGINT (``runtime.SignalStop``): ``STOPPING=1``, the loop ends, the slaves hold,
   the masters get zero force, the devices are disabled, deactivated and shut down (the
   ``shutdown`` event), the outputs are closed, exit 0. A second signal exits at once
   (143 / 130) after a zero-force write to every master.
"""
from __future__ import annotations

import datetime as _dt
import logging
import os
import pathlib
import sys
from collections import deque
from typing import Callable

from . import assemble as A
from . import workcell as W
from .clock import RealClock
from .event_file import EventFileWriter
from .events import Code, Level
from .logs import LogLines
from .operator import OperatorCommands, ZenohOperatorServer, console
from .runtime import Runner, SignalStop
from .scenario_run import SCRIPT_LEAD_S, loop_config
from .sdnotify import Notifier
from .teleop import Bridge

EXIT_OK, EXIT_CONFIG, EXIT_FAULT = 0, 3, 4
log = logging.getLogger("teleop_bridge")


def default_out(environ=None) -> pathlib.Path:
    """Where the sessions' folders go: systemd's ``StateDirectory`` (``$STATE_DIRECTORY``,
    /var/lib/teleop-bridge), else ./runs."""
    env = os.environ if environ is None else environ
    first = (env.get("STATE_DIRECTORY") or "").split(":")[0]
    return pathlib.Path(first) if first else pathlib.Path("runs")


_STATUS_CODES = {Code.ENABLING, Code.ENABLED, Code.DISABLED}


class StatusLine:
    """An output that turns the bridge's state changes and faults into ``STATUS=`` lines for
    ``systemctl status`` (a non-blocking ``sendto``, a few per session; nothing per cycle)."""

    def __init__(self, notifier: Notifier):
        self.notifier = notifier

    def put(self, event) -> None:
        if event.level is Level.FAULT:
            self.notifier.status(f"FAULT: {event.source}: {event.message}")
        elif event.code in _STATUS_CODES:
            self.notifier.status(f"{event.code.value}: {event.message}")

    def close(self) -> None:
        pass


class Service:
    """One start of the service: the workcell, its bridge and loop, the outputs, the operator
    command paths. ``outputs``: objects with ``put(event)`` (the event sink: must only queue) and
    ``close()``, closed in order after the devices are shut down; append a recorder here (the
    MCAP recorder: ``bridge.recorder`` gets the cycle records, ``outputs`` closes it). The log
    lines get every event too and are closed last by ``serve``."""

    def __init__(self, wc: W.Workcell, out_dir: pathlib.Path, log_lines: LogLines | None = None,
                 notifier: Notifier | None = None, console_stream=None, stop: SignalStop | None = None):
        self.wc = wc
        self.name = wc.name or "teleop-bridge"
        self.out_dir = out_dir
        self.notifier = notifier if notifier is not None else Notifier()
        self.stop = stop
        self.events_path = out_dir / "events.jsonl"
        # writer threads start before the real-time settings (a thread inherits FIFO and the CPU)
        self.events_file = EventFileWriter(self.events_path.open("w"))
        self.outputs: list = [self.events_file, StatusLine(self.notifier)]
        self.log_lines = log_lines   # closed by its owner, after the last line (``serve``)
        self.commands = OperatorCommands(deque(maxlen=64))
        self.console_stream = console_stream
        self.zenoh_server: ZenohOperatorServer | None = None
        self._zenoh = None
        self.clock = RealClock()
        self.bridge: Bridge | None = None
        self.runner: Runner | None = None
        self.monitor = None          # bridge.monitor_pub.MonitorPublisher ([monitoring] enabled)
        self.recorder = None         # bridge.recording.McapRecorder ([recording] enabled)

    def sink(self, event) -> None:
        for out in self.outputs:
            out.put(event)
        if self.log_lines is not None:
            self.log_lines.put(event)

    def build(self) -> None:
        """The devices, the bridge and the runner (no device started yet)."""
        t0 = self.clock.now() + SCRIPT_LEAD_S
        scn = A.build(self.wc, clock=self.clock, t0=t0)
        self.bridge = Bridge(scn.scene, scn.slaves, scn.masters, scn.pairs, scn.params, on_event=self.sink)
        self.runner = Runner(self.bridge, loop_config(self.wc), self.clock)
        self.open_recording()
        if self.stop is not None:
            self.stop.attach([pr.master for pr in self.bridge.pairs], self.clock.now, lambda: self.bridge.heartbeat)

    def recording_path(self) -> pathlib.Path | None:
        """Where this start is recorded (``[recording] enabled``): ``path`` or ``dir`` (relative to
        the workcell file's folder), else ``recording.mcap`` in the start's output folder."""
        rc = self.wc.recording
        if not rc.enabled:
            return None
        base = W.base_dir_of(self.wc)
        if rc.path:
            return base / rc.path
        if rc.dir:
            return base / rc.dir / f"{self.out_dir.name}.mcap"
        return self.out_dir / "recording.mcap"

    def open_recording(self) -> None:
        """The MCAP recorder of this start (its writer thread starts here, before the loop takes
        its real-time settings). A recording that cannot be opened is a warning: the service runs
        unrecorded rather than not at all (the operator sees why in the log and the status)."""
        path = self.recording_path()
        if path is None:
            return
        from .recording import McapRecorder

        rc = self.wc.recording
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.recorder = McapRecorder(
                self.bridge, path, workcell=self.wc, meta={"workcell": self.name, "service": True},
                split_bytes=None if rc.split_size_mb is None else int(rc.split_size_mb * 1e6),
                split_s=rc.split_duration_s, stats=lambda: self.runner.scheduler.stats, clock_now=self.clock.now)
        except Exception as exc:   # an unwritable folder, a bad path
            self.bridge.emit(Level.WARNING, "recorder", Code.RECORDER_ERROR,
                             f"not recording: cannot open {path}: {exc}; the service runs unrecorded")
            return
        self.bridge.emit(Level.INFO, "service", Code.SERVICE, f"recording to {path}")

    def open_operator_paths(self) -> None:
        """The zenoh queryable (with a ``[zenoh]`` table) and the console (``--console``)."""
        b = self.bridge
        if self.wc.zenoh is not None:
            from drivers.crtk_zenoh import session as S

            self._zenoh = S.acquire(self.wc.zenoh, self.name, W.base_dir_of(self.wc))
            self.zenoh_server = ZenohOperatorServer(self._zenoh.session, self.name, self.commands)
            b.emit(Level.INFO, "service", Code.SERVICE, f"operator commands on zenoh: "
                   f"{self.zenoh_server.prefix}enable and {self.zenoh_server.prefix}disable")
        else:
            b.emit(Level.INFO, "service", Code.SERVICE, "no [zenoh] table: no remote operator commands")
        if self.console_stream is not None:
            console(self.console_stream, self.commands)
            b.emit(Level.INFO, "service", Code.SERVICE, "operator console on standard input: enable, disable")

    def run(self) -> int:
        """Start, serve until stopped, shut down, close the outputs; the exit status."""
        b = self.bridge
        b.emit(Level.INFO, "service", Code.SERVICE,
               f"serving workcell {self.name} on the real clock; teleoperation starts DISABLED; outputs in "
               f"{self.out_dir}")
        try:
            self.open_operator_paths()
            # the publisher's thread starts here, before the loop takes its real-time settings
            from .monitor_pub import start_monitoring

            self.monitor = start_monitoring(self.wc, b, self.runner)
            self.runner.run(None, enable=False, should_stop=self.stop, notifier=self.notifier,
                            commands=self.commands.queue, stop_if_startup_fails=True)
        finally:
            self.close()
        if not self.runner.started:
            return EXIT_FAULT
        return EXIT_OK

    def close(self) -> None:
        """Close everything that was opened, in order; one that raises is reported on stderr and
        never stops the next (the events file is always closed)."""
        if self.recorder is not None:   # after the shutdown event: the file ends with it
            _close_reporting("the recording", self.recorder.close)
            self.recorder = None
            if self.bridge is not None:
                self.bridge.drain_posted()   # an error met while the writer drained at close
        if self.monitor is not None:   # after the shutdown event: its liveliness token goes last
            _close_reporting("the monitoring publisher", self.monitor.close)
            self.monitor = None
        if self.zenoh_server is not None:
            _close_reporting("the operator queryables", self.zenoh_server.close)
            self.zenoh_server = None
        if self._zenoh is not None:
            _close_reporting("the zenoh session", self._zenoh.release)
            self._zenoh = None
        for out in self.outputs:
            _close_reporting(type(out).__name__, out.close)
        _close_reporting("the systemd notifier", self.notifier.close)


def _close_reporting(what: str, close: Callable[[], object]) -> None:
    try:
        close()
    except Exception as exc:
        print(f"teleop-bridge: closing {what}: {type(exc).__name__}: {exc}", file=sys.stderr)


def serve(config: str, out: str | None, log_format: str, use_console: bool,
          config_error: Callable[[Exception], str]) -> int:
    """The ``serve`` command (see the module docstring)."""
    lines = LogLines(log_format)
    root = logging.getLogger()
    previous = root.handlers[:]
    root.handlers = [lines.handler()]
    try:
        try:
            wc = W.load(config, {"realtime": True})
        except W.ConfigError as exc:
            log.error(config_error(exc))
            return EXIT_CONFIG
        name = wc.name or pathlib.Path(config).stem
        root_out = pathlib.Path(out) if out else default_out()
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        try:
            out_dir = root_out / f"{stamp}-{name}"
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            log.error(f"cannot write the session's folder in {root_out}: {exc.strerror or exc}")
            return EXIT_CONFIG
        with SignalStop() as stop:
            svc = Service(wc, out_dir, lines, Notifier(), sys.stdin if use_console else None, stop)
            try:
                svc.build()
            except W.ConfigError as exc:
                log.error(config_error(exc))
                svc.close()
                return EXIT_CONFIG
            except Exception as exc:    # a device or the zenoh session that cannot be built
                log.error(f"cannot build the workcell's devices: {type(exc).__name__}: {exc}")
                svc.close()
                return EXIT_FAULT
            try:
                rc = svc.run()
            except Exception as exc:    # e.g. the zenoh session for operator commands cannot open
                log.error(f"the service stopped: {type(exc).__name__}: {exc}")
                return EXIT_FAULT
        return rc
    finally:
        lines.close()
        root.handlers = previous
