"""`reachsteer train-rl`: SAC for the machine action on the reachability env, one run or a
seed x method sweep (Ray on a cluster with --address, else local processes or a local Ray
instance), optionally exporting the run's deterministic policy to ONNX with a manifest.

Every field of `training.rl.sac.Args` is an option (--total-timesteps, --no-reach-init, ...)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import structlog

from training.rl.sac import Args, field_docs

log = structlog.get_logger("reachsteer.train_rl")


def add_args_options(parser: argparse.ArgumentParser) -> None:
    docs = field_docs(Args)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=f.default,
                                help=docs[f.name])  # fmt: skip
        else:
            kind = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            parser.add_argument(flag, dest=f.name, type=kind, default=f.default, help=f"{docs[f.name]} (default {f.default})")


def args_from(ns: argparse.Namespace) -> Args:
    return Args(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(Args)})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_args_options(parser)
    parser.add_argument("--seeds", type=int, nargs="+", help="sweep: these seeds (each run in out_dir/METHOD-sSEED)")
    parser.add_argument("--methods", nargs="+", choices=["reach", "state", "potential"], help="sweep: these methods")
    parser.add_argument("--backend", choices=["process", "ray"], default="process",
                        help="sweep runner without --address: local processes (default) or a local Ray instance")
    parser.add_argument("--address", help="sweep on this Ray cluster (ray.init(address=...))")
    parser.add_argument("--workers", type=int, default=2, help="sweep: runs at once on this machine")
    parser.add_argument("--export", type=Path, help="single run: write policy.onnx + manifest (with V_h, Q_h) here")


def main(ns: argparse.Namespace) -> int:
    args = args_from(ns)
    if ns.seeds or ns.methods:
        from training.rl.sweep import run_sweep

        results = run_sweep(args, ns.seeds or [args.seed], ns.methods or [args.method], backend=ns.backend,
                            address=ns.address, workers=ns.workers)  # fmt: skip
        out = Path(args.out_dir) / "sweep.json"
        out.write_text(json.dumps(results, indent=2) + "\n")
        from training.rl.plots import learning_curves

        learning_curves(results, Path(args.out_dir) / "learning_curves.png")
        log.info("sweep_done", runs=len(results), summary=str(out))
        return 0
    from training.rl.train import run, summary

    res = run(args)
    s = summary(args, res)
    Path(args.out_dir, "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    from training.rl.plots import learning_curves

    learning_curves([s], Path(args.out_dir) / "learning_curve.png")
    if ns.export is not None:
        from training.rl.export import export_policy

        path = export_policy(res.agent.actor, args, ns.export, metrics=res.metrics)
        log.info("exported", manifest=str(path))
    log.info("done", steps=res.global_step, episodes=res.episodes, cars_entries=res.cars_entries, wall_s=round(res.wall_s, 1))
    return 0
