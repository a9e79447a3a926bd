"""`reachsteer dataset`: build reachability transition datasets.

  reachsteer dataset generate --out DIR --episodes N --seed S [--config FILE.json|.toml] [--workers W]
  reachsteer dataset from-log LOG [LOG ...] --out DIR [--dbc FILE]
  reachsteer dataset info DIR
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)

    gen = sub.add_parser("generate", help="simulate collision-avoidance episodes into a dataset")
    gen.add_argument("--out", type=Path, required=True, help="dataset folder to create")
    gen.add_argument("--episodes", type=int, help="simulated episodes (before augmentation)")
    gen.add_argument("--seed", type=int, help="random seed; same seed and config give the same bytes")
    gen.add_argument("--config", type=Path, help="JSON or TOML file with GenerateConfig fields")
    gen.add_argument("--translations", type=int, help="translated copies per episode")
    gen.add_argument("--no-mirror", action="store_true", help="do not add mirror images")
    _common(gen)
    gen.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")

    log = sub.add_parser("from-log", help="turn recorded CAN logs (any python-can format) into a dataset")
    log.add_argument("logs", type=Path, nargs="+", metavar="LOG", help=".blf, .asc, .log, .csv, .mf4, ... files")
    log.add_argument("--out", type=Path, required=True, help="dataset folder to create")
    log.add_argument("--config", type=Path, help="JSON or TOML file with LogImportConfig fields")
    _common(log)

    info = sub.add_parser("info", help="print a dataset's manifest summary")
    info.add_argument("dataset", type=Path)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shard-size", type=int, default=1_000_000, help="transitions per shard")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _load_config(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    text = path.read_text()
    if path.suffix == ".toml":
        import tomllib

        return tomllib.loads(text)
    return json.loads(text)


def _configure_logging() -> None:
    """JSON log lines on stderr; stdout carries only the command's JSON summary."""
    import structlog

    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.JSONRenderer(),
        ],
        # Looked up per record, so a replaced sys.stderr (tests, redirection) is honoured.
        logger_factory=lambda *_: structlog.PrintLogger(sys.stderr),
        cache_logger_on_first_use=False,
    )


def main(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from training.reach.dataset import DatasetError

    _configure_logging()
    try:
        if args.dataset_command == "generate":
            return _generate(args)
        if args.dataset_command == "from-log":
            return _from_log(args)
        return _info(args)
    except (ValidationError, DatasetError, OSError, ValueError) as exc:
        print(f"reachsteer dataset {args.dataset_command}: {exc}", file=sys.stderr)
        return 1


def _generate(args: argparse.Namespace) -> int:
    from training.reach.generate import GenerateConfig, generate

    raw = _load_config(args.config)
    for key in ("episodes", "seed"):
        if getattr(args, key) is not None:
            raw[key] = getattr(args, key)
    augment = dict(raw.get("augment", {}))
    if args.translations is not None:
        augment["translations"] = args.translations
    if args.no_mirror:
        augment["mirror"] = False
    raw["augment"] = augment
    cfg = GenerateConfig.model_validate(raw)
    m = generate(cfg, args.out, workers=args.workers, shard_size=args.shard_size, overwrite=args.overwrite, progress=not args.no_progress)
    print(json.dumps(_summary(m), indent=2))
    return 0


def _from_log(args: argparse.Namespace) -> int:
    from training.reach.canlog import LogImportConfig, import_logs

    cfg = LogImportConfig.model_validate(_load_config(args.config))
    m = import_logs(args.logs, args.out, cfg, shard_size=args.shard_size, overwrite=args.overwrite, progress=not args.no_progress)
    print(json.dumps(_summary(m), indent=2))
    return 0


def _info(args: argparse.Namespace) -> int:
    from training.reach.dataset import TransitionDataset

    print(json.dumps(_summary(TransitionDataset(args.dataset).manifest), indent=2))
    return 0


def _summary(m: Any) -> dict[str, Any]:
    keys = ("transitions_total", "augmented_share", "collision_episode_share", "collision_transition_share", "episodes")
    return {
        "transitions": m.n_transitions,
        "shards": len(m.shard_sizes),
        "decision_dt_s": m.decision_dt_s,
        **{k: m.stats[k] for k in keys if k in m.stats},
    }
