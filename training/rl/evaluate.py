"""`reachsteer eval-rl`: machine-action sources on the same episodes of the reachability env.

Sources: `policy:DIR` (the ONNX policy of DIR/manifest.json, loaded and checked by the
controller's own loader, run on onnxruntime), `run:DIR` (the deterministic actor, tanh of the
mean, of a train-rl run folder's checkpoint.pt, on the observation of the run's method: the way
to evaluate the baselines, whose inputs are not the policy contract), `argmin` (the controller's
reachability action: the argmin of Q_h over the shield's steering grid, `CarsShield.least_unsafe`,
while intervening), and `driver` (u_m = u_d: the machine adds nothing of its own; the safety
layer still shapes). `run:DIR1,DIR2,...` (the seeds of one method) drives car block k with run k
(`car_blocks`): one row over all the episodes, the runs' own rows under "members". `NAME=SPEC`
names a source in the tables (default: the spec; the run folders' names for `run:`).
Common random numbers: car i's k-th episode is drawn from the generator seeded with seed + i
whatever the source does, so every source meets the same scenarios, drivers and noise; fixing a
range (--cai, --t-m, ...) still draws from it, so the cells of a grid meet the same episodes too.
Robustness (Fig. 13): --grid-t-m and --grid-k-lambda run every source in every (T_m, k_lambda)
cell and count the CARS entries (V_h > 0) and successes; OUT.png shows them.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from tqdm import tqdm

from controller.models import load_models
from controller.safety import CarsShield
from training.rl.env import OBSERVATION_FEATURES, EnvConfig, Method, ReachSteerVectorEnv, _Cars

# obs [N, n_features], the env's cars -> actions [N, 1] in [-1, 1]
Source = Callable[[np.ndarray, _Cars], np.ndarray]


def onnx_policy(models_dir: str | Path) -> Source:
    models = load_models(models_dir, require_policy=True)
    net = models.policy
    assert net is not None

    def act(obs: np.ndarray, cars: _Cars) -> np.ndarray:
        (u_m,) = net.session.run(None, {net.entry.input_name: obs.astype(np.float32)})
        return np.clip(u_m / cars.max_angle_rad, -1.0, 1.0)

    return act


def argmin_source(config: EnvConfig) -> Source:
    shield = CarsShield(config.safety.shield.build())

    def act(obs: np.ndarray, cars: _Cars) -> np.ndarray:
        u_m = cars.u_d[:, 0].copy()
        bounds = cars.angle_bounds()
        on = [i for i in range(cars.n) if cars.intervening[i] and bounds[i] is not None]
        rows = cars.shield_rows(cars.u_d[:, 0], bounds, on)
        for i in on:
            best = shield.least_unsafe(float(cars.u_d[i, 0]), bounds[i], cars.qh_fn(i, rows[i]))  # type: ignore[arg-type]
            if not best.error:
                u_m[i] = best.target_rad
        return np.clip(u_m / cars.max_angle_rad, -1.0, 1.0)[:, None]

    return act


def driver_source(obs: np.ndarray, cars: _Cars) -> np.ndarray:
    return np.clip(cars.u_d[:, 0] / cars.max_angle_rad, -1.0, 1.0)[:, None]


def car_blocks(n_cars: int, k: int) -> list[range]:
    """k contiguous blocks of cars, as equal as possible (the first ones one car larger)."""
    edges = np.linspace(0, n_cars, k + 1).round().astype(int)
    return [range(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def run_source(run_dirs: list[Path]) -> tuple[Source, Method]:
    """The deterministic actors (tanh of the mean) of train-rl run folders (args.json,
    checkpoint.pt) of one method; with several folders (seeds), car block k (`car_blocks`) is
    driven by run k, so the runs together meet the same episodes as any other source."""
    import torch

    from training.rl.export import load_actor
    from training.rl.sac import Args, DeterministicPolicy

    policies, methods = [], set()
    for d in run_dirs:
        args = Args(**json.loads((d / "args.json").read_text()))
        actor = load_actor(d / "checkpoint.pt", args, n_obs=len(OBSERVATION_FEATURES[args.method]))
        policies.append(DeterministicPolicy(actor, 1.0))  # tanh(mean): the action in [-1, 1]
        methods.add(args.method)
    if len(methods) != 1:
        raise ValueError(f"run folders of one method only, got {sorted(methods)}")

    def act(obs: np.ndarray, cars: _Cars) -> np.ndarray:
        out = np.empty((obs.shape[0], 1), dtype=np.float32)
        x = torch.from_numpy(obs.astype(np.float32))
        with torch.no_grad():
            for policy, rows in zip(policies, car_blocks(obs.shape[0], len(policies))):
                out[rows.start : rows.stop] = policy(x[rows.start : rows.stop]).numpy()
        return out

    return act, methods.pop()  # type: ignore[return-value]


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k / n."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def evaluate(source: Source, config: EnvConfig, cars: int, episodes_per_car: int, seed: int,
             progress: bool = False) -> dict[str, Any]:  # fmt: skip
    """The first `episodes_per_car` episodes of each car; metrics and the episode list."""
    env = ReachSteerVectorEnv(cars, config)
    obs, _ = env.reset(seed=seed)
    done: list[list[dict[str, Any]]] = [[] for _ in range(cars)]
    bar = tqdm(total=cars * episodes_per_car, desc="eval", unit="episode", disable=not progress)
    while min(len(d) for d in done) < episodes_per_car:
        obs, _, _, _, info = env.step(source(obs, env.cars))
        for i, ep in info.get("episodes", []):
            if len(done[i]) < episodes_per_car:
                done[i].append({**ep, "car": i})
                bar.update(1)
    bar.close()
    eps = [e for d in done for e in d]
    return {"metrics": episode_metrics(eps), "episodes": eps}


def episode_metrics(eps: list[dict[str, Any]]) -> dict[str, Any]:
    """Success (95 % Wilson interval), CARS entries, collisions, the two M.N.S.A.D.s, M.F.D., ..."""
    n, k = len(eps), sum(e["success"] for e in eps)
    lo, hi = wilson_interval(k, n)
    return {
        "episodes": n, "success_rate": k / n, "success_ci95": [lo, hi],
        "cars_entries": sum(e["cars_entry"] for e in eps), "collisions": sum(e["collided"] for e in eps),
        "mean_return": float(np.mean([e["return"] for e in eps])),
        "mean_progress_m": float(np.mean([e["progress_m"] for e in eps])),
        "mnsad_mean": _nanmean([e["mnsad"] for e in eps]),
        "mnsad_paper_mean": _nanmean([e.get("mnsad_paper", math.nan) for e in eps]),
        "mfd_mean_m": _nanmean([e["mfd_m"] for e in eps]),
        "active_share": float(sum(e["active_ticks"] for e in eps) / sum(e["length"] for e in eps)),
        "shield_ticks": sum(e["shield_ticks"] for e in eps),
    }  # fmt: skip


def member_metrics(result: dict[str, Any], members: tuple[str, ...], n_cars: int) -> dict[str, dict[str, Any]]:
    """Per run of a several-run source: the metrics of its car block's episodes."""
    blocks = car_blocks(n_cars, len(members))
    return {m: episode_metrics([e for e in result["episodes"] if e["car"] in b]) for m, b in zip(members, blocks)}


def _nanmean(values: list[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    return float(np.nanmean(v)) if np.isfinite(v).any() else math.nan


class Resolved(NamedTuple):
    name: str
    act: Source
    method: Method  # the observation the source takes (argmin and driver ignore it)
    members: tuple[str, ...] = ()  # the run folders of a several-run source, one per car block


def resolve(spec: str, config: EnvConfig) -> Resolved:
    name, sep, body = spec.partition("=")
    if not sep or ":" in name:  # no NAME= prefix (a path may hold '=' only after the kind)
        name, body = "", spec
    if body == "argmin":
        return Resolved(name or body, argmin_source(config), config.method)
    if body == "driver":
        return Resolved(name or body, driver_source, config.method)
    if body.startswith("policy:"):
        return Resolved(name or body, onnx_policy(body.split(":", 1)[1]), "reach")
    if body.startswith("run:"):
        dirs = [Path(d) for d in body.split(":", 1)[1].split(",")]
        act, method = run_source(dirs)
        return Resolved(name or ",".join(d.name for d in dirs), act, method, tuple(d.name for d in dirs) if len(dirs) > 1 else ())
    raise ValueError(f"unknown source {spec!r}: [NAME=]policy:DIR, run:DIR[,DIR...], argmin or driver")


def markdown(results: dict[str, dict[str, Any]], command: str) -> str:
    lines = [f"Command: `{command}`", "", "| source | episodes | success (95 % CI) | CARS entries | collisions | "
             "M.N.S.A.D. | M.N.S.A.D. (paper-style) | M.F.D. [m] | mean return | mean X_t - X_r [m] | active share |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    rows = [(name, r["metrics"]) for name, r in results.items()]
    rows = [x for name, m in rows for x in [(name, m)] + [(f"  {name}: {k}", v) for k, v in m.get("members", {}).items()]]
    for name, m in rows:
        lo, hi = m["success_ci95"]
        lines.append(f"| {name} | {m['episodes']} | {100 * m['success_rate']:.1f} % ({100 * lo:.1f}-{100 * hi:.1f}) | "
                     f"{m['cars_entries']} | {m['collisions']} | {m['mnsad_mean']:.3f} | {m['mnsad_paper_mean']:.3f} | "
                     f"{m['mfd_mean_m']:.1f} | {m['mean_return']:.2f} | {m['mean_progress_m']:.1f} | {m['active_share']:.3f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def robustness_markdown(cells: list[dict[str, Any]], command: str) -> str:
    names = list(cells[0]["results"])
    lines = [f"Command: `{command}`", "", "CARS entries (V_h > 0) / collisions / success rate per (T_m, k_lambda) cell:", "",
             "| T_m [s] | k_lambda | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]  # fmt: skip
    for c in cells:
        row = [f"{c['results'][n]['cars_entries']} / {c['results'][n]['collisions']} / {100 * c['results'][n]['success_rate']:.1f} %"
               for n in names]  # fmt: skip
        lines.append(f"| {c['t_m_s']:.2f} | {c['k_lambda']:.1f} | " + " | ".join(row) + " |")
    total = {n: sum(c["results"][n]["cars_entries"] for c in cells) for n in names}
    episodes = {n: sum(c["results"][n]["episodes"] for c in cells) for n in names}
    lines.append("| all | | " + " | ".join(f"**{total[n]}** CARS entries in {episodes[n]}" for n in names) + " |")
    return "\n".join(lines) + "\n"


def robustness_figure(cells: list[dict[str, Any]], path: Path) -> Path:
    """One panel per source: CARS entries per (T_m, k_lambda) cell, success rate written in."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(cells[0]["results"])
    t_m = sorted({c["t_m_s"] for c in cells})
    k_l = sorted({c["k_lambda"] for c in cells})
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.4), squeeze=False)
    top = max(1, max(c["results"][n]["cars_entries"] for c in cells for n in names))
    for ax, n in zip(axes[0], names):
        grid = np.zeros((len(t_m), len(k_l)))
        for c in cells:
            i, j = t_m.index(c["t_m_s"]), k_l.index(c["k_lambda"])
            r = c["results"][n]
            grid[i, j] = r["cars_entries"]
            ax.text(j, i, f"{r['cars_entries']}\n{100 * r['success_rate']:.0f}%", ha="center", va="center", fontsize=8)
        ax.imshow(grid, cmap="Reds", vmin=0, vmax=top, origin="lower", aspect="auto")
        ax.set_xticks(range(len(k_l)), [f"{k:g}" for k in k_l])
        ax.set_yticks(range(len(t_m)), [f"{t:g}" for t in t_m])
        ax.set_xlabel("k_lambda")
        ax.set_title(n, fontsize=9)
    axes[0][0].set_ylabel("T_m [s]")
    fig.suptitle("CARS entries (V_h > 0) and success per driver (T_m, k_lambda)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", action="append", required=True, help="policy:DIR, argmin or driver (repeat)")
    parser.add_argument("--cars", type=int, default=16, help="cars stepped together")
    parser.add_argument("--episodes-per-car", type=int, default=4)
    parser.add_argument("--seed", type=int, default=10_000, help="car i uses seed + i (disjoint from training seeds)")
    parser.add_argument("--cai", type=float, help="fix the driver's CAI (Table I: 0.3, 0.7); default U[0.2, 0.9]")
    parser.add_argument("--detection-vh", type=float, help="fix the V_h at which the driver detects (Table I: -10); "
                        "default U[-15, 0]")
    parser.add_argument("--t-m", type=float, help="fix the driver's reaction time T_m [s]; default U[0.1, 0.75]")
    parser.add_argument("--k-lambda", type=float, help="fix the driver's preview gain k_lambda; default U[8, 25]")
    parser.add_argument("--grid-t-m", type=float, nargs="+", help="robustness grid (Fig. 13): these T_m [s] ...")
    parser.add_argument("--grid-k-lambda", type=float, nargs="+", help="... times these k_lambda")
    parser.add_argument("--scenario", default="sudden_obstacle", choices=["sudden_obstacle", "lead_braking"])
    parser.add_argument("--models-dir", help="V_h/Q_h of the env (default: shipped)")
    parser.add_argument("--out", type=Path, required=True, help="writes OUT.md, OUT.json and OUT.episodes.json.gz (a grid: OUT.md, OUT.json, OUT.png)")


def main(ns: argparse.Namespace) -> int:
    import sys

    scenario: dict[str, Any] = {"kind": ns.scenario}
    if ns.cai is not None:
        scenario["cai"] = (ns.cai, ns.cai)
    if ns.detection_vh is not None:
        scenario["detection_vh"] = (ns.detection_vh, ns.detection_vh)
    for key, value in (("t_m_s", ns.t_m), ("k_lambda", ns.k_lambda)):
        if value is not None:
            scenario[key] = (value, value)
    config = EnvConfig(models_dir=ns.models_dir, scenario=scenario)
    sources = [resolve(s, config) for s in ns.source]
    command = "reachsteer " + " ".join(sys.argv[1:])
    ns.out.parent.mkdir(parents=True, exist_ok=True)

    def run_all(cfg: EnvConfig) -> dict[str, dict[str, Any]]:
        out = {}
        for s in sources:
            r = evaluate(s.act, cfg.model_copy(update={"method": s.method}), ns.cars, ns.episodes_per_car, ns.seed,
                         progress=True)  # fmt: skip
            if s.members:
                r["metrics"]["members"] = member_metrics(r, s.members, ns.cars)
            out[s.name] = r
        return out

    if ns.grid_t_m or ns.grid_k_lambda:
        cells = []
        for t_m in ns.grid_t_m or [config.scenario.t_m_s[0]]:
            for k_l in ns.grid_k_lambda or [config.scenario.k_lambda[0]]:
                r = config.scenario.model_copy(update={"t_m_s": (t_m, t_m), "k_lambda": (k_l, k_l)})
                res = run_all(config.model_copy(update={"scenario": r}))
                cells.append({"t_m_s": t_m, "k_lambda": k_l, "results": {n: v["metrics"] for n, v in res.items()},
                              "failures": {n: [e for e in v["episodes"] if not e["success"]] for n, v in res.items()}})
        ns.out.with_suffix(".json").write_text(json.dumps({"command": command, "config": config.model_dump(mode="json"),
                                                           "cells": cells}, indent=1) + "\n")  # fmt: skip
        ns.out.with_suffix(".md").write_text(robustness_markdown(cells, command))
        robustness_figure(cells, ns.out.with_suffix(".png"))
        print(robustness_markdown(cells, command))
        return 0
    results = run_all(config)
    summary = {n: {"metrics": r["metrics"]} for n, r in results.items()}
    ns.out.with_suffix(".json").write_text(json.dumps({"command": command, "config": config.model_dump(mode="json"),
                                                       "results": summary}, indent=1) + "\n")  # fmt: skip
    with gzip.open(ns.out.with_suffix(".episodes.json.gz"), "wt") as f:  # every episode of every source
        json.dump({n: r["episodes"] for n, r in results.items()}, f)
    ns.out.with_suffix(".md").write_text(markdown(results, command))
    print(markdown(results, command))
    return 0
