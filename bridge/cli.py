"""teleop-bridge: constrained teleoperation of surgical robots (Marinho et al., ICRA 2019).

  teleop-bridge run [--config FILE | --scenario NAME] [--beta B] [--duration S] [--realtime]
                    [--summary FILE.json] [--plots DIR] [--out DIR]
  teleop-bridge check-config FILE
  teleop-bridge bench controller|loop
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import pathlib
import sys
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


def _run(args) -> int:
    from controllers.qp import validate_beta

    from . import config as C
    from .realtime import RealtimeSettings

    try:
        cfg = C.load(args.config) if args.config else C.RunConfig()
    except C.ConfigError as exc:
        print(f"teleop-bridge: configuration error: {exc}", file=sys.stderr)
        return 3
    if args.scenario:
        cfg.scenario = args.scenario
    if args.beta is not None:
        try:
            validate_beta(args.beta)
        except ValueError as exc:
            print(f"teleop-bridge: --beta: {exc}", file=sys.stderr)
            return 3
        cfg.beta = args.beta
    if args.duration is not None:
        if not args.duration > 0:
            print(f"teleop-bridge: --duration: expected seconds > 0, found {args.duration}", file=sys.stderr)
            return 3
        cfg.duration_s = args.duration
    if args.realtime:
        cfg.realtime = True
    try:
        C.check_combination(cfg, f"{cfg.source} with the command-line options")
    except C.ConfigError as exc:
        print(f"teleop-bridge: configuration error: {exc}", file=sys.stderr)
        return 3
    if cfg.realtime and cfg.loop.realtime == RealtimeSettings():
        # No [loop.realtime] section: use the settings that hold 1 kHz on these machines; each
        # is applied only when permitted (a log line says which were not).
        cfg.loop.realtime = RealtimeSettings.recommended()

    from .plots import plot_run
    from .scenario_run import run_scenario, summary_table

    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out_dir = pathlib.Path(args.out) / f"{stamp}-{cfg.scenario}"
    out_dir.mkdir(parents=True, exist_ok=True)
    mode = "real clock" if cfg.realtime else "simulated time"
    beta_txt = f" beta {cfg.beta}" if cfg.beta is not None else ""
    print(f"teleop-bridge: scenario {cfg.scenario}{beta_txt}, {mode}; outputs in {out_dir}/", file=sys.stderr)
    events_path = out_dir / "events.jsonl"
    with events_path.open("w") as ev_file:
        def on_event(ev):
            ev_file.write(json.dumps(ev.as_dict()) + "\n")

        res = run_scenario(cfg.scenario, beta=cfg.beta, duration=cfg.duration_s, realtime=cfg.realtime,
                           loop=cfg.loop, sim=cfg.sim, controller=cfg.controller, teleop=cfg.teleop,
                           progress=None if args.quiet else _progress_printer(), on_event=on_event)
    summary = res.summary
    summary_path = pathlib.Path(args.summary) if args.summary else out_dir / "summary.json"
    summary_path.parent.mkdir(parents=True, exist_ok=True)
    summary_path.write_text(json.dumps(summary, indent=2))
    plots_dir = pathlib.Path(args.plots) if args.plots else out_dir
    pngs = plot_run(res, plots_dir)
    print(summary_table(summary))
    print()
    print(f"summary: {summary_path}")
    print(f"events:  {events_path}")
    for p in pngs:
        print(f"plot:    {p}")
    return 0


def _check_config(args) -> int:
    from . import config as C

    try:
        cfg = C.load(args.file)
    except C.ConfigError as exc:
        print(f"teleop-bridge: configuration error: {exc}", file=sys.stderr)
        return 3
    print(f"{args.file}: ok (scenario {cfg.scenario}, period {cfg.loop.period_s * 1e3:g} ms, "
          f"driver {cfg.sim.driver}, {'real clock' if cfg.realtime else 'simulated time'})")
    return 0


def _bench(args) -> int:
    from . import bench

    if args.what == "controller":
        out = bench.controller(steps=args.steps)
    else:
        out = bench.loop(seconds=args.seconds)
    print(json.dumps(out, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleop-bridge", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("run", help="run the bridge (default: scenario dvrk-priority, beta 0.5, simulated)")
    r.add_argument("--config", help="TOML configuration file (see deploy/examples/)")
    r.add_argument("--scenario", choices=["dvrk-priority", "infant-peg-transfer"])
    r.add_argument("--beta", type=float, help="robot priority weight in (0, 1) (Table I: 0.5, 0.99, 0.01)")
    r.add_argument("--duration", type=float, help="seconds to run (default: the scenario's script)")
    r.add_argument("--realtime", action="store_true", help="run on the real clock instead of simulated time")
    r.add_argument("--summary", help="write the summary JSON here (default: in the run folder)")
    r.add_argument("--plots", help="write the PNG plots here (default: in the run folder)")
    r.add_argument("--out", default="runs", help="folder for run outputs (default: runs/)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_run)
    c = sub.add_parser("check-config", help="validate a configuration file")
    c.add_argument("file")
    c.set_defaults(func=_check_config)
    b = sub.add_parser("bench", help="benchmarks that print figures (JSON, last on stdout)")
    b.add_argument("what", choices=["controller", "loop"])
    b.add_argument("--steps", type=int, default=3000, help="controller: consecutive steps per case")
    b.add_argument("--seconds", type=float, default=10.0, help="loop: seconds per run")
    b.set_defaults(func=_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    import logging

    logging.basicConfig(level=logging.INFO, format="teleop-bridge: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
