"""Fig. 8 style learning curves: average episode return against episodes, mean ± standard error
over the seeds of each method (a single seed: its curve alone).

Seeds log at the same env steps but not after the same number of episodes (episodes end when
they end), so each seed's curve is interpolated onto one episode grid per method, from the
latest first logged episode count to the earliest last one, before the mean and the standard
error (std with ddof 1 / sqrt(seeds)) are taken.

    python -m training.rl.plots runs/rl/sweep/*-s* --out docs/rl_eval/fig8.png   # from the runs' progress.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

GRID_POINTS = 60


class MethodCurve(NamedTuple):
    episodes: np.ndarray
    mean: np.ndarray
    se: np.ndarray  # NaN with one seed
    seeds: int


def method_label(args: dict[str, Any]) -> str:
    """The run's method; `reach` without the reachability-aware initialisation is its own (the ablation)."""
    if args["method"] == "reach" and not args.get("reach_init", True):
        return "reach_no_init"
    return str(args["method"])


def curve_stats(summaries: list[dict[str, Any]], min_step: int = 0) -> dict[str, MethodCurve]:
    """summaries: train.summary() of each run (args.method, args.seed, curve rows); rows logged
    before env step min_step are left out."""
    by_method: dict[str, list[list[dict[str, float]]]] = defaultdict(list)
    for s in summaries:
        by_method[method_label(s["args"])].append(s["curve"])
    out: dict[str, MethodCurve] = {}
    for method, curves in sorted(by_method.items()):
        rows = [[r for r in c if math.isfinite(r["episodic_return"]) and r.get("global_step", 0) >= min_step] for c in curves]
        rows = [r for r in rows if r]
        if not rows:
            continue
        eps = [np.array([r["episodes"] for r in c], dtype=float) for c in rows]
        ret = [np.array([r["episodic_return"] for r in c], dtype=float) for c in rows]
        lo, hi = max(e[0] for e in eps), min(e[-1] for e in eps)
        grid = np.linspace(lo, hi, GRID_POINTS) if hi > lo else np.array([lo])
        ys = np.array([np.interp(grid, e, r) for e, r in zip(eps, ret)])
        se = ys.std(axis=0, ddof=1) / np.sqrt(len(ys)) if len(ys) > 1 else np.full(grid.size, np.nan)
        out[method] = MethodCurve(grid, ys.mean(axis=0), se, len(ys))
    return out


def learning_curves(summaries: list[dict[str, Any]], path: Path | str, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # right panel: from twice the random-action phase on (an episode that began under random
    # actions ends up to one episode length later), where the learned policy alone is on the scale
    starts = [int(s["args"].get("learning_starts", 0)) for s in summaries]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, min_step, sub in ((axes[0], 0, "all episodes"), (axes[1], 2 * max(starts), "after the random-action phase")):
        for method, c in curve_stats(summaries, min_step).items():
            ax.plot(c.episodes, c.mean, label=f"{method} ({c.seeds} seed{'s' if c.seeds > 1 else ''})")
            if c.seeds > 1:
                ax.fill_between(c.episodes, c.mean - c.se, c.mean + c.se, alpha=0.25)
        ax.set_xlabel("episodes (all cars)")
        ax.set_title(sub, fontsize=10)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend()
    axes[0].set_ylabel("average episode return (training policy)")
    fig.suptitle(title or "SAC learning curves (mean ± standard error over seeds)")
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def load_run(run_dir: Path | str) -> dict[str, Any]:
    """A run folder's args.json and progress.csv as a summary (its curve rows)."""
    d = Path(run_dir)
    with open(d / "progress.csv", newline="") as f:
        curve = [{k: float(v) if v not in ("", "nan") else math.nan for k, v in r.items()} for r in csv.DictReader(f)]
    return {"args": json.loads((d / "args.json").read_text()), "curve": curve}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Fig. 8 from train-rl run folders")
    p.add_argument("runs", nargs="+", type=Path, help="run folders (args.json, progress.csv)")
    p.add_argument("--out", type=Path, required=True, help="PNG; the curves' numbers go next to it as .json")
    ns = p.parse_args(argv)
    summaries = [load_run(d) for d in ns.runs]
    learning_curves(summaries, ns.out)
    stats = {m: {"episodes": c.episodes.tolist(), "mean": c.mean.tolist(), "se": c.se.tolist(), "seeds": c.seeds}
             for m, c in curve_stats(summaries).items()}  # fmt: skip
    ns.out.with_suffix(".json").write_text(json.dumps({"runs": [str(d) for d in ns.runs], "curves": stats}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
