"""Training speed of the reachability learner (steps/s, transitions/s) on this machine.

    PYTHONPATH=$PWD python benchmarks/bench_learn.py [--config models/train_reach.json] [--steps 500] [--runs 3]

Times the full loop of `learn.train` (memory-mapped gather, both losses, Adam, Polyak update) and,
as the baseline in the same run, the bare gradient step of the same networks on tensors already in
memory; their ratio is the share of time the loop spends on its own work besides the maths.
Medians over --runs; timings on two shared cores are noisy.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from training.reach.dataset import ShardWriter
from training.reach.learn import LearnConfig, build_networks, losses, to_tensors, train
from training.reach.learn_cli import load_config


def random_dataset(root: Path, n: int) -> Path:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, 8)) * [15, 5, 0.1, 3, 0.5, 0.2, 1, 1] + [-20, 0, 0, 12, 0, 0, 8, 5]
    h = 1 - (x[:, 0] / 8) ** 2 - (x[:, 1] / 5) ** 2
    w = ShardWriter(root, decision_dt_s=0.1, shard_size=n // 4)
    w.append({"x": x, "u": rng.normal(size=(n, 2)) * [0.1, 1000], "x_next": x + 0.1, "h": h, "h_next": h + 0.01,
              "done": rng.random(n) < 0.01})
    w.close()
    return root


def bare_steps_per_s(cfg: LearnConfig, rows: dict, steps: int) -> float:
    torch.set_num_threads(cfg.num_threads)
    nets = build_networks(cfg, rows)
    q_targ = build_networks(cfg, rows).qh
    opt = torch.optim.Adam(list(nets.qh.parameters()) + list(nets.vh.parameters()), lr=cfg.lr)
    batch = {k: v[: cfg.batch_size] for k, v in to_tensors(rows).items()}
    t0 = time.perf_counter()
    for _ in range(steps):
        q_loss, v_loss = losses(nets, q_targ, batch, 0.99)
        opt.zero_grad(set_to_none=True)
        (q_loss + v_loss).backward()
        opt.step()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=Path("models/train_reach.json"))
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--rows", type=int, default=400_000)
    a = p.parse_args()
    base = load_config(a.config if a.config.exists() else None, seed=None, steps=None)
    steps = a.steps - a.steps % base.block_steps
    cfg = LearnConfig(**{**base.model_dump(), "steps": steps, "eval_every": steps, "checkpoint_every": steps})
    with tempfile.TemporaryDirectory() as tmp:
        ds = random_dataset(Path(tmp) / "ds", a.rows)
        from training.reach.dataset import TransitionDataset

        rows = TransitionDataset(ds).gather(np.arange(cfg.batch_size * 2))
        loop, bare = [], []
        for i in range(a.runs):
            loop.append(train(ds, cfg, Path(tmp) / f"run{i}", progress=False).steps_per_s)
            bare.append(bare_steps_per_s(cfg, rows, steps))
    loop_med, bare_med = statistics.median(loop), statistics.median(bare)
    print(json.dumps({
        "config": str(a.config), "hidden": cfg.hidden, "layers": cfg.layers, "n_q": cfg.n_q, "batch_size": cfg.batch_size,
        "threads": cfg.num_threads, "steps_per_run": steps, "runs": a.runs,
        "loop_steps_per_s_median": round(loop_med, 1), "loop_transitions_per_s_median": round(loop_med * cfg.batch_size),
        "bare_steps_per_s_median": round(bare_med, 1), "loop_over_bare": round(loop_med / bare_med, 3),
        "loop_steps_per_s_all": [round(x, 1) for x in loop], "bare_steps_per_s_all": [round(x, 1) for x in bare],
    }, indent=2))


if __name__ == "__main__":
    main()
