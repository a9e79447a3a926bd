"""`reachsteer episode`: run one driver-only episode of a scenario and write a PNG and a JSON summary.

    reachsteer episode --cai 0.9 --t-m 0.3 --mu 0.85 --out docs/driver_gap_high_insight.png

Driver parameters not given as flags can be set with --driver NAME=VALUE (DriverParams fields).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=("sudden_obstacle", "lead_braking"), default="sudden_obstacle")
    parser.add_argument("--size", default=None, help="sudden_obstacle envelope preset: 8x5 (default), 7x5, 5x4")
    parser.add_argument("--a-m", type=float, default=None, help="envelope semi-axis along the road (overrides --size)")
    parser.add_argument("--b-m", type=float, default=None, help="envelope semi-axis across the road")
    parser.add_argument("--gap-m", type=float, default=None, help="obstacle edge ahead of the car at the event")
    parser.add_argument("--v0-mps", type=float, default=None, help="initial speed")
    parser.add_argument("--mu", type=float, default=None, help="friction coefficient")
    parser.add_argument("--cai", type=float, default=0.7, help="driver's collision-avoidance insight in [0, 1]")
    parser.add_argument("--t-m", type=float, default=None, help="driver's cognitive delay T_m [s]")
    parser.add_argument("--k-lambda", type=float, default=None, help="driver's envelope sensitivity k_lambda")
    parser.add_argument("--driver", action="append", default=[], metavar="NAME=VALUE", help="any DriverParams field")
    parser.add_argument("--seed", type=int, default=0, help="preview-noise seed")
    parser.add_argument("--duration-s", type=float, default=7.0)
    parser.add_argument("--dt-s", type=float, default=0.01)
    parser.add_argument("--out", type=Path, default=Path("episode.png"), help="PNG path; the JSON goes beside it")
    parser.add_argument("--title", default=None)


def _driver_overrides(args: argparse.Namespace) -> dict[str, Any]:
    fields: dict[str, Any] = {}
    for item in args.driver:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--driver expects NAME=VALUE, got {item!r}")
        fields[name.strip()] = value.strip()  # pydantic converts and validates
    if args.t_m is not None:
        fields["t_m_s"] = args.t_m
    if args.k_lambda is not None:
        fields["k_lambda"] = args.k_lambda
    return fields


def _scenario_fields(args: argparse.Namespace) -> dict[str, Any]:
    given = {"obstacle_a_m": args.a_m, "obstacle_b_m": args.b_m, "gap_m": args.gap_m, "v0_mps": args.v0_mps, "mu": args.mu}
    return {k: v for k, v in given.items() if v is not None}


def main(args: argparse.Namespace) -> int:
    import json
    import sys

    import structlog
    from pydantic import ValidationError

    from tools.plots import plot_episodes
    from training.sim.driver import DriverParams
    from training.sim.episode import run_episodes
    from training.sim.scenario import lead_braking, sudden_obstacle

    log = structlog.get_logger("reachsteer.episode")
    try:
        driver = DriverParams(**_driver_overrides(args))
        if args.scenario == "sudden_obstacle":
            scenario = sudden_obstacle(args.size or "8x5", **_scenario_fields(args))
        else:
            if args.size is not None:
                raise ValueError("--size applies to sudden_obstacle only; use --a-m/--b-m")
            scenario = lead_braking(**_scenario_fields(args))
        result = run_episodes(scenario, driver, args.cai, seed=args.seed, dt_s=args.dt_s, duration_s=args.duration_s)
    except (ValidationError, ValueError) as exc:
        print(f"reachsteer episode: {exc}", file=sys.stderr)
        return 2

    summary = result.outcome.summary(0)
    title = args.title or (
        f"{scenario.kind} {scenario.obstacle_a_m:g}x{scenario.obstacle_b_m:g} m, mu {scenario.mu:g}: "
        f"CAI {args.cai:g}, T_m {driver.t_m_s:g} s -> {'collision' if summary['collided'] else 'avoided'}"
    )
    png = plot_episodes([(f"CAI {args.cai:g}, T_m {driver.t_m_s:g} s", result.trajectory)], args.out, title)
    report = {
        "outcome": summary,
        "scenario": scenario.model_dump(),
        "driver": driver.model_dump(),
        "cai": args.cai,
        "seed": args.seed,
        "dt_s": args.dt_s,
        "duration_s": args.duration_s,
        "vh": "geometric proxy (training.sim.vh_proxy.GeometricVh)",
        "png": str(png),
    }
    json_path = png.with_suffix(".json")
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    log.info("episode", png=str(png), json=str(json_path), **summary)
    return 0
