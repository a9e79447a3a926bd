"""`reachsteer demo`: sudden obstacle, low-insight driver, alone and with shared control (see
tools.demo). Prints the report folder. Exit status 0 when both runs completed (a
collision is a result), 78 when the models or the config do not check out."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EX_USAGE = 2
EX_CONFIG = 78


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, metavar="DIR", help="report folder (default: ./reachsteer-demo-<timestamp>)")
    parser.add_argument("--models", type=Path, metavar="DIR", help="folder with manifest.json (default: models/)")
    parser.add_argument("--config", type=Path, metavar="FILE", help="controller TOML (default: the defaults; its [bus] is not used)")
    parser.add_argument("--duration", type=float, default=8.0, metavar="S", help="simulated seconds per run (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="driver noise seed (the same for both runs)")
    parser.add_argument("--no-record", action="store_true", help="do not record the shared-control run's bus")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or table")


def main(args: argparse.Namespace) -> int:
    import time

    from tools.controller_setup import SetupError, load_controller
    from tools.demo import run_demo, summary_table  # first: a missing extra is the only line printed

    if not 2.0 < args.duration <= 60.0:
        print(f"reachsteer demo: --duration must be in (2, 60] s (the obstacle appears at 2 s), got {args.duration}",
              file=sys.stderr)  # fmt: skip
        return EX_USAGE
    try:
        config, models = load_controller(args.config, args.models)
    except SetupError as e:
        print(f"reachsteer demo: {e}", file=sys.stderr)
        return EX_CONFIG
    out = args.out if args.out is not None else Path.cwd() / time.strftime("reachsteer-demo-%Y%m%d-%H%M%S")
    if not args.quiet:
        print(f"reachsteer demo: writing the report to {out}", file=sys.stderr)
    runs, _ = run_demo(out, config, models, duration_s=args.duration, seed=args.seed, record=not args.no_record,
                       progress=not args.quiet)  # fmt: skip
    if not args.quiet:
        print(summary_table(runs), file=sys.stderr)
    for r in runs:
        rec = r.summary.get("recording")
        if rec is not None and (rec["error"] or rec["frames_dropped"]):
            print(f"reachsteer demo: the {r.label} recording is incomplete: {rec['frames_dropped']} frames dropped, "
                  f"{rec['error']}", file=sys.stderr)  # fmt: skip
    print(out)
    return 0
