"""Fig. 8 style learning curves: average episode return against episodes, mean ± standard error
over the seeds of each method (a single seed: its curve alone)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np


def learning_curves(summaries: list[dict[str, Any]], path: Path | str, title: str = "") -> Path:
    """summaries: train.summary() of each run (args.method, args.seed, curve rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_method: dict[str, list[list[dict[str, float]]]] = defaultdict(list)
    for s in summaries:
        by_method[s["args"]["method"]].append(s["curve"])
    fig, ax = plt.subplots(figsize=(7, 4))
    for method, curves in sorted(by_method.items()):
        rows = [[r for r in c if np.isfinite(r["episodic_return"])] for c in curves]
        n = min(len(r) for r in rows)
        if n == 0:
            continue
        ep = np.array([r["episodes"] for r in rows[0][:n]], dtype=float)
        ret = np.array([[r["episodic_return"] for r in c[:n]] for c in rows])
        mean = ret.mean(axis=0)
        ax.plot(ep, mean, label=f"{method} ({len(rows)} seed{'s' if len(rows) > 1 else ''})")
        if len(rows) > 1:
            se = ret.std(axis=0, ddof=1) / np.sqrt(len(rows))
            ax.fill_between(ep, mean - se, mean + se, alpha=0.25)
    ax.set_xlabel("episodes (all cars)")
    ax.set_ylabel("average episode return (training policy)")
    ax.set_title(title or "SAC learning curves")
    ax.grid(alpha=0.3)
    ax.legend()
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
