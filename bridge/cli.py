"""teleop-bridge: constrained teleoperation of surgical robots (Marinho et al., ICRA 2019).

  teleop-bridge run [--config FILE | --scenario NAME] [--beta B] [--duration S] [--realtime]
                    [--summary FILE.json] [--plots DIR] [--out DIR] [--quiet]
                    [--record FILE.mcap] [--foxglove PORT]
  teleop-bridge serve --config FILE [--out DIR] [--log-format text|json] [--console]
                      (the systemd service: real clock, until signalled, starts DISABLED)
  teleop-bridge operator enable|disable --name NAME --as OPERATOR [--connect ENDPOINT]
                      [--zenoh-config FILE] [--reason TEXT] [--timeout S]   (ask a serving bridge, over zenoh)
  teleop-bridge plot FILE.mcap|DIR ... [--out DIR] [--salvage]   (the scenario plots from a recording)
  teleop-bridge check-config FILE        (exit 0 and the workcell, or every error and exit 3)
  teleop-bridge monitor [--connect ENDPOINT ...] [--zenoh-config FILE] [--prefix P] [--find-timeout S]
                        [--duration S] [NAME ...]   (live view; Ctrl-C quits)
  teleop-bridge bench controller|loop|record|soak|zenoh|can|gil [--steps N] [--seconds S] [--minutes M]
                      [--driver mock|crtk_zenoh|can402] [--telemetry] [--rounds N] [--mode default|fifo]
                      [--switch-interval S] [--no-align]   (a flag the bench does not take: exit 2)
  teleop-bridge sim-dvrk --config FILE [--listen ENDPOINT] [--zenoh-config FILE] [--rate HZ] [--ros-period S] [--duration S]
                         [--heartbeat-ms MS] [--script-start serve|enable] [--inject SPEC ...]
                         [--stats FILE.json]   (a fake dVRK over zenoh)
  teleop-bridge sim-can --config FILE [--bandwidth-hz HZ] [--duration S] [--inject SPEC ...]
                        [--stats FILE.json]   (simulated CAN drives on 127.0.0.1)

SIGTERM or SIGINT stops a run in order (slaves hold, masters zero force, outputs written, exit 0);
a second one exits at once (128 + the signal number) after zeroing the masters.
Exit status: 0 done, 2 usage (a bad flag or value, an output place that cannot be written),
3 configuration error, 4 the run ended in FAULT, 130/143 a second SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import pathlib
import sys
import tempfile
import time


def _progress_printer(stream=sys.stderr):
    tty = stream.isatty()
    start = time.monotonic()
    last = {"pct": -10}

    def show(el: float, total: float) -> None:
        pct = min(100, int(100 * el / total)) if total > 0 else 100
        wall = time.monotonic() - start
        speed = el / wall if wall > 0 else 0.0
        bar = "#" * (pct // 4) + "-" * (25 - pct // 4)
        line = f"[{bar}] {pct:3d}%  {el:6.1f}/{total:.1f} s  ({speed:4.1f}x real time)"
        if tty:
            stream.write("\r" + line + ("\n" if pct >= 100 else ""))
            stream.flush()
        elif pct >= last["pct"] + 10 or pct >= 100 and last["pct"] < 100:
            last["pct"] = pct
            stream.write(line + "\n")
            stream.flush()

    return show


# Exit status of every command (README, "Usage").
EXIT_OK = 0          # done (also: stopped by SIGTERM or SIGINT, outputs written)
EXIT_USAGE = 2       # bad command line: unknown flag, bad flag value, an output path that cannot be written
EXIT_CONFIG = 3      # configuration error: the file, or the file combined with the flags
EXIT_FAULT = 4       # the run ended in FAULT (outputs written; the summary says why)
# A second SIGTERM or SIGINT exits at once with 128 + the signal number (143, 130): runtime.SignalStop.


class UsageError(Exception):
    """A command-line value that cannot be used; the message names the flag."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")


def _duration_arg(unit: str, per_second: float):
    """argparse type: a finite duration in ``unit`` (``per_second`` units a second) in
    (0, config.DURATION_MAX_S] (the cap the configuration file puts on ``duration_s``)."""

    def parse(text: str) -> float:
        from .workcell import DURATION_MAX_S

        hi = DURATION_MAX_S * per_second
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of {unit}, found {text!r}") from None
        if not (math.isfinite(v) and 0.0 < v <= hi):
            raise argparse.ArgumentTypeError(f"expected {unit} in (0, {hi:g}], found {text}")
        return v

    return parse


_seconds_arg = _duration_arg("seconds", 1.0)
_minutes_arg = _duration_arg("minutes", 1.0 / 60.0)


def _float_arg(doc: str, not_a_number: str, out_of_range: str, ok):
    """argparse type: a finite float with ``ok(v)``; the messages say what was expected
    (``not_a_number`` for text that is no number, ``out_of_range`` otherwise)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{not_a_number}, found {text!r}") from None
        if not (math.isfinite(v) and ok(v)):
            raise argparse.ArgumentTypeError(f"{out_of_range}, found {text}")
        return v

    parse.__doc__ = doc
    return parse


_heartbeat_arg = _float_arg("a watchdog in ms, in [5, 1000]", "expected milliseconds in [5, 1000]",
                            "expected milliseconds in [5, 1000]", lambda v: 5.0 <= v <= 1000.0)


def _port_arg(text: str) -> int:
    """argparse type: a TCP port in [1, 65535] (0: any free port)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, found {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in [0, 65535], found {text}")
    return v


def _steps_arg(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {text}")
    return v


def _beta_arg(text: str) -> float:
    """argparse type: beta in (0, 1) (controllers.qp.validate_beta says why not 0 or 1)."""
    from controllers.qp import validate_beta

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), found {text!r}") from None
    try:
        validate_beta(v)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return v


_rate_arg = _float_arg("a loop rate in Hz, in [1, 10000]", "expected a rate in Hz",
                       "expected a rate in [1, 10000] Hz", lambda v: 1.0 <= v <= 10_000.0)
_ros_period_arg = _float_arg("the fake dVRK's ROS period in s, in (0, 1]", "expected seconds",
                             "expected seconds in (0, 1]", lambda v: 0.0 < v <= 1.0)


_bandwidth_arg = _float_arg("a servo bandwidth in Hz, in (0, 1000]", "expected a bandwidth in Hz",
                            "expected a bandwidth in (0, 1000] Hz", lambda v: 0.0 < v <= 1000.0)


def _endpoint_arg(text: str) -> str:
    """argparse type: an explicit zenoh endpoint, e.g. tcp/127.0.0.1:7447."""
    import re

    if not re.fullmatch(r"(tcp|udp|tls|quic|unixsock-stream)/.+", text):
        raise argparse.ArgumentTypeError(f"expected an endpoint such as tcp/127.0.0.1:7447, found {text!r}")
    return text


def _spec_arg(module: str, parser: str):
    """argparse type: a fault injection SPEC, parsed by ``module.parser`` (imported when used)."""

    def parse(text: str):
        import importlib

        try:
            return getattr(importlib.import_module(module), parser)(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


_inject_arg = _spec_arg("sim_backends.fake_dvrk", "parse_injection")          # sim-dvrk --inject
_can_inject_arg = _spec_arg("sim_backends.sim_can", "parse_can_injection")    # sim-can --inject


def _writable_dir(flag: str, path, what: str = "folder") -> pathlib.Path:
    """``path`` as a folder that exists (created with its parents) and takes a new file."""
    p = pathlib.Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(flag, f"{p} is a file, expected a {what}")
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as exc:
        raise UsageError(flag, f"cannot write in {what} {p}: {exc.strerror or exc}") from None
    return p


def _writable_file(flag: str, path) -> pathlib.Path:
    """``path`` as a file that can be written (checked before a run, not after it)."""
    p = pathlib.Path(path)
    if p.is_dir():
        raise UsageError(flag, f"{p} is a folder, expected a file name")
    _writable_dir(flag, p.parent, what="folder for the file")
    if p.exists():
        try:
            with p.open("a"):   # opened for appending: the contents are left alone
                pass
        except OSError as exc:
            raise UsageError(flag, f"cannot write {p}: {exc.strerror or exc}") from None
    return p


def _config_errors(exc) -> str:
    """A ConfigError for the terminal: one line for one error, a count and a line each for more."""
    errors = getattr(exc, "errors", None) or [exc]
    if len(errors) == 1:
        return f"teleop-bridge: configuration error: {exc}"
    return f"teleop-bridge: {len(errors)} configuration errors:\n{exc}"


def _load_workcell(args):
    """The workcell of ``run``: ``--config FILE`` or ``--scenario NAME`` (a shipped file, default
    dvrk-priority), with the flags applied to the file and validated with it."""
    from . import workcell as W

    path = args.config if args.config else W.shipped(args.scenario or "dvrk-priority")
    overrides = {}
    if args.beta is not None:
        overrides["controller.beta"] = args.beta
    if args.duration is not None:
        overrides["duration_s"] = args.duration
    if args.realtime:
        overrides["realtime"] = True
    return W.load(path, overrides)


def _run(args) -> int:
    from . import workcell as W

    if args.config and args.scenario:
        print("teleop-bridge: --config and --scenario: give one of them", file=sys.stderr)
        return EXIT_USAGE
    try:
        wc = _load_workcell(args)
    except W.ConfigError as exc:
        print(_config_errors(exc), file=sys.stderr)
        return EXIT_CONFIG
    name = wc.name or pathlib.Path(args.config).stem

    # Every output place is checked before the run: a run must not end with nowhere to put it.
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    try:
        out_root = _writable_dir("--out", args.out)
        summary_path = _writable_file("--summary", args.summary) if args.summary else None
        plots_dir = _writable_dir("--plots", args.plots) if args.plots else None
        out_dir = _writable_dir("--out", out_root / f"{stamp}-{name}")
    except UsageError as exc:
        print(f"teleop-bridge: {exc}", file=sys.stderr)
        return EXIT_USAGE
    summary_path = summary_path or out_dir / "summary.json"
    plots_dir = plots_dir or out_dir
    events_path = out_dir / "events.jsonl"
    try:
        record = _record_options(args, wc, out_dir, stamp, name)
    except UsageError as exc:
        print(f"teleop-bridge: {exc}", file=sys.stderr)
        return EXIT_USAGE

    from .event_file import EventFileWriter
    from .plots import plot_run
    from .recording import RecordingError
    from .runtime import SignalStop
    from .scenario_run import run_workcell, summary_table

    if wc.monitoring.enabled:
        from .monitor_pub import bridge_name

        mz = wc.monitoring.zenoh or wc.zenoh
        where = ", ".join([f"listening on {e}" for e in mz.listen] + [f"connecting to {e}" for e in mz.connect])
        print(f"teleop-bridge: monitoring: {wc.monitoring.prefix}{bridge_name(wc)}/{{status,events,telemetry,config,"
              f"alive}} over zenoh ({mz.mode or ('per ' + mz.config_file if mz.config_file else 'peer')}, {where})", file=sys.stderr)
    mode = "real clock" if wc.realtime else "simulated time"
    beta_txt = f" beta {wc.controller.beta}" if wc.controller.beta is not None else ""
    print(f"teleop-bridge: workcell {name}{beta_txt}, {mode}; outputs in {out_dir}/", file=sys.stderr)
    # SIGTERM/SIGINT stop the run in order until the outputs are written (the previous handlers
    # are back afterwards). The events file is written by its own thread, started here, before
    # the run applies the real-time settings (a thread inherits the FIFO policy and CPU).
    with SignalStop() as stop:
        writer = EventFileWriter(events_path.open("w"))
        try:
            res = run_workcell(wc, progress=None if args.quiet else _progress_printer(), on_event=writer.put,
                               stop=stop, record=record)
        except RecordingError as exc:   # raised before the loop starts: nothing ran
            print(f"teleop-bridge: recording: {exc}", file=sys.stderr)
            return EXIT_USAGE
        finally:
            writer_done = writer.close()
        summary = res.summary
        summary["events_file"] = {"path": str(events_path), "written": writer.written,
                                  "dropped": writer.dropped + writer.lost, "error": writer.error}
        summary_path.write_text(json.dumps(summary, indent=2))
        pngs = plot_run(res, plots_dir)
        print(summary_table(summary))
        print()
        print(f"summary: {summary_path}")
        print(f"events:  {events_path}")
        rs = summary.get("recording")
        if rs:
            for f in rs["files"]:
                print(f"record:  {f}")
            if rs["error"]:
                print(f"teleop-bridge: recording stopped early: {rs['error']} ({rs['records']} cycles recorded); "
                      f"teleoperation went on", file=sys.stderr)
            elif rs["missed"]:
                print(f"teleop-bridge: the recorder missed {rs['missed']} cycle records (too slow)", file=sys.stderr)
        for p in pngs:
            print(f"plot:    {p}")
        if not pngs:
            print(f"plots:   none (the run recorded {summary['cycles']} cycles)")
        sys.stdout.flush()
        if not writer_done:
            print(f"teleop-bridge: {events_path}: the writer did not finish (a stuck file?); "
                  f"{writer.pending} events not written", file=sys.stderr)
        if writer.dropped or writer.error:
            print(f"teleop-bridge: {events_path}: {writer.dropped + writer.lost} of "
                  f"{len(summary['events'])} events not written"
                  + (f" ({writer.dropped} found the queue full)" if writer.dropped else "")
                  + (f" (write error: {writer.error})" if writer.error else "")
                  + "; the summary has them all", file=sys.stderr)
        stopped_by = summary["loop"].get("stopped_by")
        if stopped_by:
            print(f"teleop-bridge: stopped by {stopped_by} after {summary['cycles']} cycles; slaves held, "
                  f"masters at zero force, devices shut down, outputs written", file=sys.stderr)
        if summary["final_state"] == "FAULT":
            print(f"teleop-bridge: the run ended in FAULT ({res.bridge.fault_reason}); exit status {EXIT_FAULT}",
                  file=sys.stderr)
            return EXIT_FAULT
    return EXIT_OK


def _serve(args) -> int:
    from .service import serve

    return serve(args.config, args.out, args.log_format, args.console, _config_errors)


def _operator(args) -> int:
    import zenoh

    from .operator import send

    cfg = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    cfg.insert_json5("mode", json.dumps("client" if args.connect else "peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if args.connect:
        cfg.insert_json5("connect/endpoints", json.dumps([args.connect]))
    try:
        session = zenoh.open(cfg)
    except Exception as exc:
        print(f"teleop-bridge: operator: cannot open the zenoh session: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        answer = send(session, args.name, args.command, getattr(args, "as"), args.reason, args.timeout)
    finally:
        session.close()
    if answer.get("ok"):
        print(f"{args.name}: {args.command} requested by {getattr(args, 'as')} (state was {answer['state']})")
        return EXIT_OK
    print(f"teleop-bridge: operator: {args.name}: {args.command} refused: {answer.get('error')}", file=sys.stderr)
    return EXIT_FAULT


def _record_options(args, wc, out_dir: pathlib.Path, stamp: str, name: str):
    """The run's recording: ``--record FILE`` or the workcell's ``[recording]`` (enabled), or None.
    The file's folder is checked (and created) before the run."""
    from . import workcell as W
    from .recording import RecordOptions

    rc = wc.recording
    if args.record:
        path = _writable_file("--record", args.record)
    elif rc.enabled or args.foxglove is not None:
        base = W.base_dir_of(wc)
        if rc.path:
            path = _writable_file("recording.path", base / rc.path)
        elif rc.dir:
            path = _writable_dir("recording.dir", base / rc.dir) / f"{stamp}-{name}.mcap"
        else:
            path = out_dir / "recording.mcap"
    else:
        return None
    split_bytes = None if rc.split_size_mb is None else int(rc.split_size_mb * 1e6)
    return RecordOptions(pathlib.Path(path), split_bytes, rc.split_duration_s, args.foxglove)


def _plot(args) -> int:
    from .plots import PlotData, plot
    from .recording import RecordingError, read

    try:
        rec = read(args.files, salvage=args.salvage)
    except RecordingError as exc:
        print(f"teleop-bridge: plot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for note in rec.notes:
        print(f"teleop-bridge: plot: {note}", file=sys.stderr)
    try:
        out = _writable_dir("--out", args.out)
    except UsageError as exc:
        print(f"teleop-bridge: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        data = PlotData.of_recording(rec)
    except Exception as exc:   # a workcell whose models are not on this machine, ...
        print(f"teleop-bridge: plot: {rec.files[0]}: cannot rebuild the recorded workcell here: "
              f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    pngs = plot(data, out)
    n = rec.recorder.n
    print(f"{', '.join(map(str, rec.files))}: workcell {rec.name}, {n} cycles, {len(rec.events)} events")
    for p in pngs:
        print(f"plot:    {p}")
    if not pngs:
        print(f"plots:   none (the recording has {n} cycles)")
    return EXIT_OK


def _check_config(args) -> int:
    from . import assemble as A
    from . import workcell as W
    from .watchdogs import describe_violations, fixture_violations

    try:
        wc = W.load(args.file)
        scene = A.build_scene(wc)
    except W.ConfigError as exc:
        print(_config_errors(exc), file=sys.stderr)
        return EXIT_CONFIG
    simulated = [i for i, r in enumerate(wc.robots) if r.placement is not None]
    if simulated:
        found = fixture_violations(scene.constraints, scene.kins, scene.q0)
        if found:
            print(f"teleop-bridge: configuration error: {args.file}: robots: a simulated robot starts in a "
                  f"fixture: {describe_violations(found)}", file=sys.stderr)
            return EXIT_CONFIG
    print(workcell_table(wc, args.file))
    return EXIT_OK


def workcell_table(wc, source) -> str:
    """A short table of a workcell: robots, masters, pairs, constraints."""
    lines = [f"{source}: ok: workcell {wc.name or '(unnamed)'}, period {wc.loop.period_s * 1e3:g} ms, "
             f"{'real clock' if wc.realtime else 'simulated time'}", ""]
    lines.append(f"{'robot':<14}{'model':<16}{'driver':<12}")
    for r in wc.robots:
        model = r.model if isinstance(r.model, str) else f"urdf {pathlib.Path(r.model.urdf).name}"
        lines.append(f"{r.name:<14}{model:<16}{r.device.driver:<12}")
    lines.append("")
    lines.append(f"{'master':<14}{'driver':<12}{'operator':<28}")
    for m in wc.masters:
        lines.append(f"{m.name:<14}{m.device.driver:<12}{m.operator.script if m.operator else '-':<28}")
    lines.append("")
    lines.append(f"{'pair':<14}{'master':<10}{'robot':<10}{'scale':>8}{'force max N':>13}")
    for p in wc.pairs:
        lines.append(f"{p.name or p.robot:<14}{p.master:<10}{p.robot:<10}{p.scale:>8.4g}{p.force_max:>13.4g}")
    lines.append("")
    lines.append(f"{'constraint':<24}{'kind':<14}{'robots':<16}{'d_safe mm':>10}")
    for f in wc.constraints:
        robots = f.robot if hasattr(f, "robot") else ", ".join(f.robots)
        d = getattr(f, "d_safe", getattr(f, "radius", None))
        d_txt = "-" if d is None else f"{d * 1e3:.3f}" + (" (r)" if f.kind == "entry_sphere" else "")
        lines.append(f"{f.name or robots + '/joint_limits':<24}{f.kind:<14}{robots:<16}{d_txt:>10}")
    listed = {f.robot for f in wc.constraints if f.kind == "joint_limits"}
    for r in wc.robots:
        if r.name not in listed:
            lines.append(f"{r.name + '/joint_limits':<24}{'joint_limits':<14}{r.name:<16}{'-':>10}")
    from .workcell import can_bus_loads

    loads = can_bus_loads(wc)
    if loads:
        lines.append("")
        lines.append(f"{'CAN bus':<14}{'axes':>6}{'kbit/s':>10}{'load':>9}  (at {1.0 / wc.loop.period_s:g} Hz, "
                     "worst-case bit stuffing; at most 80 %)")
        for b in loads:
            lines.append(f"{b.bus:<14}{b.axes:>6}{b.bits_per_s / 1e3:>10.0f}{b.load * 100:>8.1f}%")
    return "\n".join(lines)


class _StopOnSignal:
    """SIGTERM and SIGINT for sim-dvrk and sim-can: the first stops the loop (its name is returned
    by the instance, the loop's ``should_stop``), a second exits at once with 128 + its number.
    ``prog`` and ``stopping`` (what the stop does) are for the line on stderr."""

    def __init__(self, prog: str = "sim-dvrk", stopping: str = "tokens undeclared, session closed"):
        import signal

        self.signals = (signal.SIGTERM, signal.SIGINT)
        self.reason: str | None = None
        self.prog, self.stopping = prog, stopping
        self._previous: dict = {}

    def __call__(self) -> str | None:
        return self.reason

    def __enter__(self) -> "_StopOnSignal":
        import signal

        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for sig, prev in self._previous.items():
            signal.signal(sig, prev if prev is not None else signal.SIG_DFL)

    def _handle(self, signum, frame) -> None:
        import os
        import signal

        name = signal.Signals(signum).name
        if self.reason is None:
            self.reason = name
            os.write(2, f"{self.prog}: {name} received: stopping ({self.stopping}); a second "
                        f"signal exits at once\n".encode())
            return
        os.write(2, f"{self.prog}: second signal ({name}): exiting at once with status {128 + signum}\n".encode())
        os._exit(128 + signum)


def _sim_dvrk(args) -> int:
    from . import workcell as W

    try:
        stats_path = _writable_file("--stats", args.stats) if args.stats else None
    except UsageError as exc:
        print(f"teleop-bridge: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.ros_period < 1.0 / args.rate * (1.0 - 1e-9):
        print(f"teleop-bridge: --ros-period: {args.ros_period:g} s is shorter than the loop period "
              f"(1/--rate = {1.0 / args.rate:g} s)", file=sys.stderr)
        return EXIT_USAGE
    try:
        wc = W.load(args.config)
        from sim_backends.fake_dvrk import FakeDvrk

        fake = FakeDvrk(wc, rate_hz=args.rate, ros_period_s=args.ros_period, watchdog_s=args.heartbeat_ms * 1e-3,
                        script_start=args.script_start)
    except W.ConfigError as exc:
        print(_config_errors(exc), file=sys.stderr)
        return EXIT_CONFIG
    for inj in args.inject:
        try:
            fake.check_injection(inj)
        except ValueError as exc:
            print(f"teleop-bridge: --inject {inj.text}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if args.zenoh_config:
        from sim_backends.fake_dvrk import own_zenoh_config

        try:
            own_zenoh_config(args.zenoh_config, wc.zenoh, args.listen)
        except ValueError as exc:
            print(f"teleop-bridge: --zenoh-config: {exc}", file=sys.stderr)
            return EXIT_USAGE
    try:
        fake.open(args.listen, config_file=args.zenoh_config)
    except ValueError as exc:        # no endpoint to serve on
        print(f"teleop-bridge: configuration error: {args.config}: zenoh: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except Exception as exc:         # zenoh.ZError: the endpoint cannot be listened on
        where = "--listen" if args.listen else f"configuration error: {args.config}: zenoh.connect[0]"
        print(f"teleop-bridge: {where}: cannot open the zenoh session on "
              f"{', '.join(fake.listen + fake.connect)}: {exc}", file=sys.stderr)
        return EXIT_USAGE if args.listen else EXIT_CONFIG
    try:
        with _StopOnSignal() as stop:
            fake.serve(duration=args.duration, should_stop=stop, injections=args.inject)
    finally:
        fake.close()
    stats = fake.stats(raw=True)
    loop = stats.get("loop", {})
    cmds = ", ".join(f"{ns} {sum(d['received'].values())} in / {sum(d['ignored'].values())} ignored"
                     for ns, d in stats["devices"].items())
    print(f"sim-dvrk: stopped{' by ' + fake.stop_reason if fake.stop_reason else ''} after "
          f"{fake.elapsed_s:.1f} s, {loop.get('cycles', 0)} cycles, {loop.get('overruns', 0)} overruns; "
          f"commands: {cmds}; session closed", file=sys.stderr)
    if stats_path is not None:
        stats_path.write_text(json.dumps(stats))
        print(f"sim-dvrk: stats: {stats_path}", file=sys.stderr)
    return EXIT_OK


def _sim_can(args) -> int:
    from sim_backends.sim_can import SimCanServer, SimCanSetupError

    from . import workcell as W

    try:
        stats_path = _writable_file("--stats", args.stats) if args.stats else None
    except UsageError as exc:
        print(f"teleop-bridge: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        wc = W.load(args.config)
        server = SimCanServer(wc, bandwidth_hz=args.bandwidth_hz)
    except W.ConfigError as exc:
        print(_config_errors(exc), file=sys.stderr)
        return EXIT_CONFIG
    except SimCanSetupError as exc:
        print(f"teleop-bridge: configuration error: {args.config}: {exc.path}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    for inj in args.inject:
        try:
            server.check_injection(inj)
        except ValueError as exc:
            print(f"teleop-bridge: --inject {inj.text}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    try:
        server.open()
    except ImportError as exc:
        print(f"teleop-bridge: sim-can needs python-can-remote (pip install python-can-remote): {exc}",
              file=sys.stderr)
        return EXIT_CONFIG
    except SimCanSetupError as exc:   # a port in use; a vcan interface that is not there
        print(f"teleop-bridge: configuration error: {args.config}: {exc.path}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    stdin = _stdin_lines(server.submit)
    try:
        with _StopOnSignal("sim-can", "connections closed, buses shut down") as stop:
            server.serve(duration=args.duration, should_stop=stop, injections=args.inject)
        stats = server.stats()
    finally:
        server.close()
        if stdin is not None:
            stdin.join(0.0)
    drives = stats.get("drives", {})
    states = sorted({d["state"] for d in drives.values()})
    print(f"sim-can: stopped{' by ' + server.stop_reason if server.stop_reason else ''} after "
          f"{server.elapsed_s:.1f} s, {stats.get('frames', 0)} frames, {len(drives)} drives "
          f"({', '.join(states)}); connections closed", file=sys.stderr)
    if stats_path is not None:
        stats_path.write_text(json.dumps(stats))
        print(f"sim-can: stats: {stats_path}", file=sys.stderr)
    return EXIT_OK


def _stdin_lines(handle):
    """A daemon thread passing each line of standard input to ``handle`` (sim-can's run-time
    injections), or None when stdin is closed or not there."""
    import threading

    if sys.stdin is None or sys.stdin.closed:
        return None

    def run():
        try:
            for line in sys.stdin:
                if line.strip():
                    handle(line.strip())
        except (OSError, ValueError):   # stdin closed under us
            pass
    th = threading.Thread(target=run, name="sim-can-stdin", daemon=True)
    th.start()
    return th


def _monitor(args) -> int:
    from .monitor_view import main as monitor_main

    if args.zenoh_config:
        import pathlib as _p

        if not _p.Path(args.zenoh_config).is_file():
            print(f"teleop-bridge: --zenoh-config: {args.zenoh_config}: no such file", file=sys.stderr)
            return EXIT_USAGE
    connect = args.connect or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    try:
        return monitor_main(connect, args.names, config_file=args.zenoh_config, prefix=args.prefix,
                            find_timeout_s=args.find_timeout, duration_s=args.duration)
    except KeyboardInterrupt:
        return EXIT_OK
    except Exception as exc:   # zenoh.ZError: the session cannot be opened (a bad file, refused credentials)
        print(f"teleop-bridge: monitor: cannot open the zenoh session on {', '.join(connect) or args.zenoh_config}: "
              f"{exc}", file=sys.stderr)
        return EXIT_USAGE


def _prefix_arg(text: str) -> str:
    """argparse type: a key prefix ending in / (teleop_bridge/)."""
    import re

    if not re.fullmatch(r"([A-Za-z0-9_-]+/)+", text):
        raise argparse.ArgumentTypeError(f"expected a key prefix such as teleop_bridge/, found {text!r}")
    return text


def _name_arg(text: str) -> str:
    """argparse type: a bridge name (one key segment, no wildcards)."""
    import re

    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_.-]{0,63}", text):
        raise argparse.ArgumentTypeError(f"expected a bridge name (a letter, then letters, digits, _ . -), found {text!r}")
    return text


# the flags each bench takes (any other, given with a value other than its default, is a usage
# error: a flag silently ignored, e.g. `bench loop --driver can402 --mode default` running FIFO)
_BENCH_FLAGS = {
    "controller": {"steps"}, "soak": {"minutes"}, "record": {"seconds", "rounds"}, "zenoh": {"seconds", "mode"},
    "can": {"seconds"}, "gil": {"seconds", "switch_interval"},
    "loop": {"driver", "telemetry", "no_align", "rounds", "mode", "switch_interval", "seconds"},
    "loop-device": {"driver", "mode", "seconds"},   # loop --driver crtk_zenoh|can402
}
_BENCH_DEFAULTS = {"driver": "mock", "telemetry": False, "no_align": False, "rounds": None, "mode": None,
                   "switch_interval": None, "steps": 3000, "seconds": 10.0, "minutes": 30.0}


def _bench_flags_apply(args) -> bool:
    kind = "loop-device" if args.what == "loop" and args.driver != "mock" else args.what
    extra = [k for k, d in _BENCH_DEFAULTS.items() if getattr(args, k) != d and k not in _BENCH_FLAGS[kind]]
    if extra:
        what = "loop --driver " + args.driver if kind == "loop-device" else args.what
        flags = ", ".join("--" + k.replace("_", "-") for k in extra)
        print(f"teleop-bridge: bench {what} does not take {flags}", file=sys.stderr)
        return False
    return True


def _bench(args) -> int:
    from . import bench

    if not _bench_flags_apply(args):
        return EXIT_USAGE
    modes = tuple(args.mode) if args.mode else None
    if args.what == "controller":
        out = bench.controller(steps=args.steps)
    elif args.what == "soak":
        out = bench.soak(minutes=args.minutes)
    elif args.what == "record":
        out = bench.record(seconds=args.seconds, rounds=args.rounds or 3)
    elif args.what == "zenoh":
        from .bench_zenoh import zenoh

        if modes is not None and len(modes) != 1:
            print("teleop-bridge: bench zenoh: give one --mode (default or fifo)", file=sys.stderr)
            return EXIT_USAGE
        out = zenoh(seconds=args.seconds, realtime=modes == ("fifo",))
    elif args.what == "can":
        from .bench_can import can

        out = can(seconds=args.seconds)
    elif args.what == "gil":
        from .bench_monitor import gil

        out = gil(seconds=args.seconds, switch_interval=args.switch_interval)
    elif args.driver == "can402":
        from .bench_can import loop_can402

        out = loop_can402(seconds=args.seconds, modes=modes)
    elif args.driver == "crtk_zenoh":
        from .bench_zenoh import loop_crtk_zenoh

        out = loop_crtk_zenoh(seconds=args.seconds, modes=modes)
    else:
        out = bench.loop(seconds=args.seconds, telemetry=args.telemetry, rounds=args.rounds or 1,
                         switch_interval=args.switch_interval, modes=modes,
                         align=not args.no_align)
    print(json.dumps(out, indent=2))
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleop-bridge", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("run", help="run the bridge (default: scenario dvrk-priority, beta 0.5, simulated)")
    from .workcell import shipped_names

    r.add_argument("--config", help="workcell file (TOML; see deploy/configs/ and docs/configuration.md)")
    r.add_argument("--scenario", choices=shipped_names(), help="a shipped workcell, deploy/configs/NAME.toml")
    r.add_argument("--beta", type=_beta_arg, help="robot priority weight in (0, 1) (Table I: 0.5, 0.99, 0.01)")
    r.add_argument("--duration", type=_seconds_arg,
                   help="seconds to run, at most 86400 (default: the scenario's script)")
    r.add_argument("--realtime", action="store_true", help="run on the real clock instead of simulated time")
    r.add_argument("--summary", help="write the summary JSON here (default: in the run folder)")
    r.add_argument("--plots", help="write the PNG plots here (default: in the run folder)")
    r.add_argument("--out", default="runs", help="folder for run outputs (default: runs/)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--record", metavar="FILE.mcap",
                   help="record the run to MCAP (Foxglove); default: the workcell's [recording] table")
    r.add_argument("--foxglove", type=_port_arg, metavar="PORT",
                   help="serve the recording's channels live to Foxglove on ws://127.0.0.1:PORT (records too)")
    r.set_defaults(func=_run)
    sv = sub.add_parser("serve", help="the bridge as a service: real clock, until SIGTERM/SIGINT, starts DISABLED "
                        "(deploy/teleop-bridge.service)")
    sv.add_argument("--config", required=True, help="workcell file (/etc/teleop-bridge/bridge.toml in the service)")
    sv.add_argument("--out", help="folder for each start's outputs (default: $STATE_DIRECTORY, else runs/)")
    sv.add_argument("--log-format", choices=["text", "json"], default="text",
                    help="log lines on stdout: text (default) or json, one object per line")
    sv.add_argument("--console", action="store_true", help="operator commands (enable, disable) on standard input")
    sv.set_defaults(func=_serve)
    op = sub.add_parser("operator", help="ask a serving bridge to enable or disable teleoperation (zenoh)")
    op.add_argument("command", choices=["enable", "disable"])
    op.add_argument("--name", required=True, help="the bridge's workcell name (teleop_bridge/NAME/operator/...)")
    op.add_argument("--as", required=True, metavar="OPERATOR", help="who asks (written in the bridge's event log)")
    op.add_argument("--connect", type=_endpoint_arg, help="zenoh endpoint of the router or the bridge")
    op.add_argument("--zenoh-config", help="zenoh JSON5 configuration (user/password, TLS) applied first")
    op.add_argument("--reason", help="a short text for the event log")
    op.add_argument("--timeout", type=_seconds_arg, default=5.0, help="seconds to wait for the answer")
    op.set_defaults(func=_operator)
    pl = sub.add_parser("plot", help="the scenario plots (PNG) from an MCAP recording")
    pl.add_argument("files", nargs="+", metavar="FILE.mcap",
                    help="a recording, a part of a split one (its other parts are found), or a folder")
    pl.add_argument("--out", default=".", help="folder for the PNGs (default: the current folder)")
    pl.add_argument("--salvage", action="store_true",
                    help="read a file that was never closed (killed process, full disk) up to the damage")
    pl.set_defaults(func=_plot)
    c = sub.add_parser("check-config", help="validate a configuration file")
    c.add_argument("file")
    c.set_defaults(func=_check_config)
    mo = sub.add_parser("monitor", help="a live terminal view of bridges over zenoh (state, forces, constraint "
                        "margins, loop lateness, events); Ctrl-C quits")
    mo.add_argument("names", nargs="*", type=_name_arg, metavar="NAME",
                    help="bridges to watch (default: every bridge found)")
    mo.add_argument("--connect", type=_endpoint_arg, action="append",
                    help="zenoh endpoint to connect to, repeatable (default tcp/127.0.0.1:7447)")
    mo.add_argument("--zenoh-config", metavar="FILE",
                    help="zenoh JSON5 file (e.g. deploy/zenoh/monitor.json5: the lab router, user/password)")
    mo.add_argument("--prefix", type=_prefix_arg, default="teleop_bridge/", help="key prefix (default teleop_bridge/)")
    mo.add_argument("--find-timeout", type=_float_arg("seconds", "expected seconds", "expected seconds in (0, 600]",
                                                      lambda v: 0.0 < v <= 600.0), default=3.0,
                    help="a named bridge without a liveliness token after this long is NOT FOUND (default 3 s)")
    mo.add_argument("--duration", type=_seconds_arg, help="quit after this many seconds (default: at Ctrl-C)")
    mo.set_defaults(func=_monitor)
    b = sub.add_parser("bench", help="benchmarks that print figures (JSON, last on stdout)")
    b.add_argument("what", choices=["controller", "loop", "soak", "zenoh", "can", "gil", "record"])
    b.add_argument("--driver", choices=["mock", "crtk_zenoh", "can402"], default="mock",
                   help="loop: mock devices (default), crtk_zenoh against sim-dvrk or can402 against sim-can in "
                        "another process (reported next to the mock run)")
    b.add_argument("--telemetry", action="store_true",
                   help="loop: each run without and with the remote-monitoring publisher (zenoh on loopback)")
    b.add_argument("--no-align", action="store_true",
                   help="loop --telemetry: the publisher does not wait for the loop's idle part of the period")
    b.add_argument("--rounds", type=_steps_arg,
                   help="loop --telemetry: rounds of off/on, alternating (default 1); record: runs without and "
                        "with recording, each (default 3)")
    b.add_argument("--mode", action="append", choices=["default", "fifo"],
                   help="loop: only these (default: default, and fifo where permitted); zenoh: fifo runs the "
                        "bridge's loop at SCHED_FIFO (default: default)")
    b.add_argument("--switch-interval", type=_float_arg("seconds", "expected seconds", "expected seconds in [1e-6, 0.1]",
                                                        lambda v: 1e-6 <= v <= 0.1),
                   help="loop, gil: sys.setswitchinterval for the bench (Python's default 0.005)")
    b.add_argument("--steps", type=_steps_arg, default=3000, help="controller: consecutive steps per case")
    b.add_argument("--seconds", type=_seconds_arg, default=10.0,
                   help="loop, zenoh, record, gil: seconds per run; can: seconds per measurement (default 10)")
    b.add_argument("--minutes", type=_minutes_arg, default=30.0, help="soak: minutes per scenario (real clock)")
    b.set_defaults(func=_bench)
    f = sub.add_parser("sim-dvrk", help="a fake dVRK: serve the workcell's crtk_zenoh robots and masters over zenoh")
    f.add_argument("--config", required=True, help="workcell file with crtk_zenoh devices (e.g. "
                   "deploy/configs/dvrk-zenoh.toml)")
    f.add_argument("--listen", type=_endpoint_arg,
                   help="zenoh endpoint to listen on (default: the workcell's [zenoh] connect[0])")
    f.add_argument("--zenoh-config", metavar="FILE",
                   help="the fake's own zenoh JSON5 file (mode, endpoints, user/password), e.g. "
                        "deploy/zenoh/sim-dvrk.json5 to serve through the lab router; multicast scouting stays off")
    f.add_argument("--rate", type=_rate_arg, default=1000.0, help="loop rate in Hz (default 1000)")
    f.add_argument("--ros-period", type=_ros_period_arg, default=0.001,
                   help="period of the data streams in s (default 0.001; 0.01 is the dVRK console's default)")
    f.add_argument("--heartbeat-ms", type=_heartbeat_arg, default=30.0,
                   help="the arms' servo_jp watchdog in ms (default 30, the dVRK FPGA's; longer only to try "
                        "things on a loaded machine)")
    f.add_argument("--script-start", choices=["serve", "enable"], default="serve",
                   help="the operators' script time 0: when serving starts (default), or when each master is "
                        "first ENABLED (the operator starts when teleoperation does)")
    f.add_argument("--duration", type=_seconds_arg, help="seconds to serve (default: until SIGTERM/SIGINT)")
    f.add_argument("--inject", type=_inject_arg, action="append", default=[], metavar="SPEC",
                   help="fault injection, repeatable: NS:drop:STREAM, NS:freeze, NS:nan, NS:fault, NS:resume, "
                        "kill, each with an optional @SECONDS after start")
    f.add_argument("--stats", help="write counters and the latency probe as JSON here at exit")
    f.set_defaults(func=_sim_dvrk)
    g = sub.add_parser("sim-can", help="simulated CiA 402 drives: serve the workcell's can402 buses to a bridge "
                       "in another process (on 127.0.0.1)")
    g.add_argument("--config", required=True, help="workcell file with can402 robots whose buses are interface "
                   "\"loopback\", channel \"tcp://127.0.0.1:PORT\" (sim-can's own transport), or \"remote\", "
                   "channel \"ws://127.0.0.1:PORT/\" (python-can-remote) (e.g. deploy/configs/infant-can.toml)")
    g.add_argument("--bandwidth-hz", type=_bandwidth_arg, help="the drives' servo bandwidth in Hz (default: the "
                   "workcell's [sim] servo_bandwidth_hz)")
    g.add_argument("--duration", type=_seconds_arg, help="seconds to serve (default: until SIGTERM/SIGINT)")
    g.add_argument("--inject", type=_can_inject_arg, action="append", default=[], metavar="SPEC",
                   help="fault injection, repeatable (also at run time, one SPEC a line on stdin): "
                        "BUS:NODE:emcy[:CODE[:REGISTER]], BUS:NODE:following_error, BUS:NODE:following_error_bit, "
                        "BUS:NODE:leave_enabled, BUS:NODE:heartbeat_loss, BUS:NODE:tpdo_loss, BUS:NODE:bus_off, "
                        "BUS:NODE:clear, kill, each with an optional @SECONDS after start")
    g.add_argument("--stats", help="write the counters (per bus and drive) and the injections as JSON here at exit")
    g.set_defaults(func=_sim_can)
    return p


def main(argv: list[str] | None = None) -> int:
    import logging

    logging.basicConfig(level=logging.INFO, format="teleop-bridge: %(message)s")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:   # argparse: --help (0) or bad usage (2, with a message naming the flag)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args)
    except BrokenPipeError:   # `teleop-bridge check-config F | head`: the reader left, not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
