"""`reachsteer evaluate`: the shared-control harness (tools.evaluate). Writes cases.json, cases.csv,
summary.md, goals.json and worst_*.png into --out; exit 0 when every run completed (the goals
are results, not the exit status), 78 when the models or the config do not check out."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# The simulator and plots at import: a missing [sim] extra is named before any work starts.
import tools.evaluate.report  # noqa: F401  (matplotlib)
import tools.vsim.rig  # noqa: F401  (numba, through the vehicle model)
from tools.controller_setup import DEFAULT_MACHINE_SOURCE

EX_CONFIG = 78


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="report folder")
    parser.add_argument("--cases", choices=("grid", "sample"), default="sample",
                        help="the published grid (GridSpec defaults) or a random sample (SampleSpec)")
    parser.add_argument("--spec", type=Path, metavar="FILE",
                        help="TOML or JSON with the fields of the case set to change (SampleSpec for --cases sample, "
                        "GridSpec for --cases grid; docs/shared_control.md): cases beyond the defaults' ranges")
    parser.add_argument("-n", "--n-cases", type=int, default=500, help="sample size (--cases sample)")
    parser.add_argument("--seed", type=int, default=1, help="sample seed (--cases sample)")
    parser.add_argument("--action-source", nargs="+", default=[DEFAULT_MACHINE_SOURCE], choices=("filter", "reachability", "policy"),
                        help=f"shared-control arms, one per machine action source (default: {DEFAULT_MACHINE_SOURCE})")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    parser.add_argument("--duration", type=float, default=8.0, metavar="S", help="simulated seconds per run")
    parser.add_argument("--config", type=Path, metavar="FILE", help="controller TOML (default: the defaults)")
    parser.add_argument("--models", type=Path, metavar="DIR", help="folder with manifest.json (default: models/)")
    parser.add_argument("--no-oracle", action="store_true", help="do not flag unavoidable cases")
    parser.add_argument("--plots", type=int, default=3, metavar="K", help="worst cases plotted per arm (0: none)")
    parser.add_argument("--limit", type=int, help="only the first N cases (a quick look)")
    parser.add_argument("--quiet", action="store_true")


def main(args: argparse.Namespace) -> int:
    from tools.controller_setup import SetupError, load_controller
    from tools.evaluate.cases import GridSpec, SampleSpec, SpecError, grid_cases, load_spec, sample_cases
    from tools.evaluate.harness import HarnessConfig, run_cases
    from tools.evaluate.report import plot_worst, write_tables

    try:
        config, models = load_controller(args.config, args.models)
    except SetupError as e:
        print(f"reachsteer evaluate: {e}", file=sys.stderr)
        return EX_CONFIG
    try:
        spec = load_spec(args.spec, GridSpec if args.cases == "grid" else SampleSpec, args.n_cases, args.seed)
    except SpecError as e:
        print(f"reachsteer evaluate: {e}", file=sys.stderr)
        return EX_CONFIG
    cfg = HarnessConfig(duration_s=args.duration, action_sources=tuple(args.action_source), workers=args.workers,
                        controller_config=args.config, models_dir=args.models, oracle=not args.no_oracle)
    cases = grid_cases(spec) if isinstance(spec, GridSpec) else sample_cases(spec, args.n_cases, args.seed)
    if args.limit is not None:
        cases = cases[: args.limit]
    label = "grid" if args.cases == "grid" else f"random sample, seed {args.seed}"
    label += f", spec {args.spec.name}" if args.spec is not None else (" (GridSpec defaults)" if args.cases == "grid" else "")
    load_start = " ".join(f"{x:.2f}" for x in os.getloadavg())
    t0, c0 = time.perf_counter(), _cpu_s()
    rows = list(run_cases(cases, cfg, progress=not args.quiet))
    meta = {"label": label, "cases": args.cases, "seed": args.seed, "n": len(cases), "duration_s": args.duration,
            "workers": args.workers, "spec": spec.model_dump(mode="json"), "wall_s": time.perf_counter() - t0,
            # with one worker the cases ran in this process, whose own time already holds them
            "cpu_s": _cpu_s() - c0 + (sum(r.get("cpu_s", 0.0) for r in rows) if args.workers > 1 else 0.0),
            "load_start": load_start, "load_end": " ".join(f"{x:.2f}" for x in os.getloadavg()),
            "action_sources": list(args.action_source), "models": models.hashes(),
            "authority": models.authority(config.authority).model_dump()}  # as the controller uses it: calibrated  # fmt: skip
    paths = write_tables(args.out, rows, cfg.action_sources, meta)
    if args.plots > 0:
        plot_worst(args.out, rows, cfg.action_sources, config, models, args.duration, k=args.plots)
    if not args.quiet:
        print(paths["md"].read_text(encoding="utf-8").split("## Overall")[0], file=sys.stderr)
    print(args.out)
    return 0


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the workers' own are added per case)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system
