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
    parser.add_argument("--export", type=Path, help="single run: write policy.onnx + manifest (with V_h, Q_h) here "
                        "(with --resume on a finished run: export its checkpoint without training)")
    parser.add_argument("--recipe", help="--export: the command that rebuilds this policy, into its manifest")
    parser.add_argument("--export-metrics", action="append", default=[], metavar="JSON:SOURCE[/MEMBER]",
                        help="--export: an eval-rl OUT.json and the source (or the run of a several-run source) in it "
                        "whose metrics go into the manifest (validation, keys prefixed by the file's stem); repeat")


def eval_metrics(specs: list[str]) -> dict[str, float]:
    """The scalar metrics of source SOURCE (or of run MEMBER of a several-run source: SOURCE/MEMBER)
    in each eval-rl JSON:SOURCE, keys STEM.metric."""
    out: dict[str, float] = {}
    for spec in specs:
        path, _, source = spec.rpartition(":")
        if not path:
            raise SystemExit(f"--export-metrics {spec!r}: expected JSON:SOURCE[/MEMBER]")
        results = json.loads(Path(path).read_text())["results"]
        name, _, member = source.partition("/")
        if name not in results or (member and member not in results[name]["metrics"].get("members", {})):
            raise SystemExit(f"--export-metrics: no source {source!r} in {path} (has {sorted(results)})")
        m = results[name]["metrics"]["members"][member] if member else results[name]["metrics"]
        stem = Path(path).stem
        out.update({f"{stem}.{k}": float(v) for k, v in m.items() if isinstance(v, (int, float))})
        out.update({f"{stem}.success_ci95_lo": m["success_ci95"][0], f"{stem}.success_ci95_hi": m["success_ci95"][1]})
    return out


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

        metrics = {**res.metrics, "train_steps": res.global_step, "train_episodes": res.episodes,
                   "train_cars_entries": res.cars_entries, **eval_metrics(ns.export_metrics)}  # fmt: skip
        path = export_policy(res.agent.actor, args, ns.export, metrics=metrics, recipe=ns.recipe)
        log.info("exported", manifest=str(path))
    log.info("done", steps=res.global_step, episodes=res.episodes, cars_entries=res.cars_entries, wall_s=round(res.wall_s, 1))
    return 0
