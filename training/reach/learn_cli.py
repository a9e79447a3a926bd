"""`reachsteer train-reach --dataset DIR --out models/ [--config FILE] [--seed N]`: train V_h and Q_h
(learn.py), then export the ONNX files and the manifest (export.py). The command line lives apart
from both so that neither library module imports the other's caller."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import structlog
from pydantic import ValidationError

from controller.validation import first_error
from training.reach.dataset import TransitionDataset
from training.reach.export import export_models
from training.reach.learn import LearnConfig, ResumeError, train

log = structlog.get_logger("reachsteer.train_reach")


def load_config(path: Path | None, seed: int | None, steps: int | None) -> LearnConfig:
    raw: dict[str, Any] = {}
    if path is not None:
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"config {path}: {e}") from None
    if seed is not None:
        raw["seed"] = seed
    if steps is not None:
        raw["steps"] = steps
    try:
        return LearnConfig.model_validate(raw)
    except ValidationError as e:
        field, problem = first_error(e)
        raise ValueError(f"config {path or '(defaults)'}: {field}: {problem}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="transition dataset folder (with manifest.json)")
    parser.add_argument("--out", type=Path, default=Path("models"), help="where vh.onnx, qh.onnx, manifest.json go")
    parser.add_argument("--config", type=Path, default=None, help="JSON file of LearnConfig fields")
    parser.add_argument("--seed", type=int, default=None, help="overrides the config's seed")
    parser.add_argument("--steps", type=int, default=None, help="overrides the config's steps")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="checkpoint and log folder (default runs/reach-seed<seed>); an existing checkpoint is resumed")
    parser.add_argument("--recipe", default=None, help="the full command that made dataset and models, for the manifest")
    parser.add_argument("--no-export", action="store_true", help="train only")


def main(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config, args.seed, args.steps)
        ds = TransitionDataset(args.dataset)
        run_dir = args.run_dir or Path("runs") / f"reach-seed{cfg.seed}"
        result = train(ds, cfg, run_dir)
    except (ValueError, ResumeError) as e:  # DatasetError is a ValueError
        log.error("train_reach_failed", error=str(e))
        return 2
    if not args.no_export:
        command = f"reachsteer train-reach --dataset {args.dataset} --out {args.out} --seed {cfg.seed}"
        command += f" --config {args.config}" if args.config else ""
        command += f" --steps {args.steps}" if args.steps is not None else ""
        manifest_path = export_models(result, ds, args.out, recipe=args.recipe, train_command=command)
        log.info("exported", manifest=str(manifest_path))
    return 0
