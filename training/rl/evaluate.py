"""`reachsteer eval-rl`: machine-action sources on the same episodes of the reachability env.

Sources: `policy:DIR` (the ONNX policy of DIR/manifest.json, loaded and checked by the
controller's own loader, run on onnxruntime), `argmin` (the controller's reachability action: the
argmin of Q_h over the shield's steering grid, `CarsShield.least_unsafe`, while intervening), and
`driver` (u_m = u_d: the machine adds nothing of its own; the safety layer still shapes).
Common random numbers: car i's k-th episode is drawn from the generator seeded with seed + i
whatever the source does, so every source meets the same scenarios, drivers and noise.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from controller.models import load_models
from controller.safety import CarsShield
from training.rl.env import EnvConfig, ReachSteerVectorEnv, _Cars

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
                done[i].append(ep)
                bar.update(1)
    bar.close()
    eps = [e for d in done for e in d]
    n, k = len(eps), sum(e["success"] for e in eps)
    lo, hi = wilson_interval(k, n)
    metrics = {
        "episodes": n, "success_rate": k / n, "success_ci95": [lo, hi],
        "cars_entries": sum(e["cars_entry"] for e in eps), "collisions": sum(e["collided"] for e in eps),
        "mean_return": float(np.mean([e["return"] for e in eps])),
        "mean_progress_m": float(np.mean([e["progress_m"] for e in eps])),
        "mnsad_mean": _nanmean([e["mnsad"] for e in eps]), "mfd_mean_m": _nanmean([e["mfd_m"] for e in eps]),
        "active_share": float(sum(e["active_ticks"] for e in eps) / sum(e["length"] for e in eps)),
        "shield_ticks": sum(e["shield_ticks"] for e in eps),
    }  # fmt: skip
    return {"metrics": metrics, "episodes": eps}


def _nanmean(values: list[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    return float(np.nanmean(v)) if np.isfinite(v).any() else math.nan


def resolve(spec: str, config: EnvConfig) -> Source:
    if spec == "argmin":
        return argmin_source(config)
    if spec == "driver":
        return driver_source
    if spec.startswith("policy:"):
        return onnx_policy(spec.split(":", 1)[1])
    raise ValueError(f"unknown source {spec!r}: policy:DIR, argmin or driver")


def markdown(results: dict[str, dict[str, Any]], command: str) -> str:
    lines = [f"Command: `{command}`", "", "| source | episodes | success (95 % CI) | CARS entries | collisions | "
             "M.N.S.A.D. | M.F.D. [m] | mean return | mean X_t - X_r [m] | active share |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, r in results.items():
        m = r["metrics"]
        lo, hi = m["success_ci95"]
        lines.append(f"| {name} | {m['episodes']} | {100 * m['success_rate']:.1f} % ({100 * lo:.1f}-{100 * hi:.1f}) | "
                     f"{m['cars_entries']} | {m['collisions']} | {m['mnsad_mean']:.3f} | {m['mfd_mean_m']:.1f} | {m['mean_return']:.2f} | {m['mean_progress_m']:.1f} | "
                     f"{m['active_share']:.3f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", action="append", required=True, help="policy:DIR, argmin or driver (repeat)")
    parser.add_argument("--cars", type=int, default=16, help="cars stepped together")
    parser.add_argument("--episodes-per-car", type=int, default=4)
    parser.add_argument("--seed", type=int, default=10_000, help="car i uses seed + i (disjoint from training seeds)")
    parser.add_argument("--cai", type=float, help="fix the driver's CAI (Table I: 0.3, 0.7); default U[0.2, 0.9]")
    parser.add_argument("--detection-vh", type=float, help="fix the V_h at which the driver detects (Table I: -10); "
                        "default U[-15, 0]")
    parser.add_argument("--scenario", default="sudden_obstacle", choices=["sudden_obstacle", "lead_braking"])
    parser.add_argument("--models-dir", help="V_h/Q_h of the env (default: shipped)")
    parser.add_argument("--out", type=Path, required=True, help="writes OUT.md and OUT.json")


def main(ns: argparse.Namespace) -> int:
    import sys

    scenario: dict[str, Any] = {"kind": ns.scenario}
    if ns.cai is not None:
        scenario["cai"] = (ns.cai, ns.cai)
    if ns.detection_vh is not None:
        scenario["detection_vh"] = (ns.detection_vh, ns.detection_vh)
    config = EnvConfig(models_dir=ns.models_dir, scenario=scenario)
    results = {s: evaluate(resolve(s, config), config, ns.cars, ns.episodes_per_car, ns.seed, progress=True)
               for s in ns.source}  # fmt: skip
    command = "reachsteer " + " ".join(sys.argv[1:])
    ns.out.parent.mkdir(parents=True, exist_ok=True)
    ns.out.with_suffix(".json").write_text(json.dumps({"command": command, "config": config.model_dump(mode="json"),
                                                       "results": results}, indent=1) + "\n")  # fmt: skip
    ns.out.with_suffix(".md").write_text(markdown(results, command))
    print(markdown(results, command))
    return 0
