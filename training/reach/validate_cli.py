"""`reachsteer validate-reach [--models DIR] [--out DIR] [--config full|...]`: run the validation
(validate.py) and write its report (validate_report.py). Apart from both so that the report, which
reads the validation's results, and the validation never import each other."""

from __future__ import annotations

import argparse
from pathlib import Path

import structlog

from training.reach.validate import PRESETS, LearnedVh, load_learned_vh, run_validation
from training.reach.validate_report import write_all
from training.sim.vehicle import VehicleParams


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", type=Path, default=Path("models"),
                        help="folder with manifest.json and the V_h network (skipped with a note if it has none)")
    parser.add_argument("--out", type=Path, default=Path("docs"), help="folder for the report, metrics and PNGs")
    parser.add_argument("--config", choices=sorted(PRESETS), default="full", help="resolution and library size")
    parser.add_argument("--no-learned", action="store_true", help="compare only the references")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    log = structlog.get_logger("reachsteer.validate_reach")
    config = PRESETS[args.config]
    learned: LearnedVh | None = None
    manifest = Path(args.models) / "manifest.json"
    if not args.no_learned:
        if manifest.is_file():
            learned = load_learned_vh(args.models)
        else:
            log.warning("no_learned_model", manifest=str(manifest), note="only the references are compared")
    params = VehicleParams()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    val = run_validation(config, learned, params=params, progress=not args.quiet)
    report = write_all(val, out_dir)
    log.info("report", path=str(report))
    print(report)
    return 0
