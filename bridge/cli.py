"""Command line: ``teleop-bridge run | bench | check-config``."""
from __future__ import annotations

import argparse
import json
import sys


def _bench(args) -> int:
    from . import bench

    if args.what == "controller":
        out = bench.controller(steps=args.steps)
    else:
        out = bench.loop(seconds=args.seconds)
    print(json.dumps(out, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleop-bridge", description=__doc__)
    sub = p.add_subparsers(dest="command")
    b = sub.add_parser("bench", help="benchmarks that print figures (JSON, last on stdout)")
    b.add_argument("what", choices=["controller", "loop"])
    b.add_argument("--steps", type=int, default=3000, help="controller: consecutive steps per case")
    b.add_argument("--seconds", type=float, default=10.0, help="loop: seconds per run")
    b.set_defaults(func=_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
