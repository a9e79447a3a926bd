"""Dataset generation rate and peak memory, beside a write-only baseline timed in the same run.

    PYTHONPATH=. python benchmarks/bench_dataset.py [--episodes 20000] [--workers 2] [--repeats 3]
    PYTHONPATH=. python benchmarks/bench_dataset.py --target 31000000 --repeats 1   # the paper's size

Each repeat generates a dataset with the default recipe (`reachsteer dataset generate`, all
augmentation included, written to shards on disk). Two baselines are timed in the same run:
`physics` - the bare vehicle kernel for the same number of vehicle steps on one core, divided by
the worker count (what the simulation alone costs at perfect scaling); `write` - np.save of the
same number of bytes (what storing the data alone costs on this disk). Reported: median
transitions per second including augmentation and writing, generation time over each baseline,
the projected time for the paper's 31 million samples, and the peak resident memory of the main
process and of the largest worker (resource.getrusage), and the peak of their sum (sampled
from /proc every 0.2 s).  --target N picks the episode count that gives about N transitions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from training.reach.dataset import FIELDS
from training.reach.generate import GenerateConfig, generate, generate_batch
from training.sim.vehicle import VehicleParams, step

PAPER_SAMPLES = 31_000_000
BYTES_PER_TRANSITION = sum(np.dtype(dt).itemsize * (w or 1) for dt, w in FIELDS.values())


class PeakRss:
    """Samples the summed resident memory of this process and its children (Linux /proc)."""

    def __init__(self, period_s: float = 0.2):
        self.period_s = period_s
        self.peak_mib = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _rss_mib(pid: int | str) -> float:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return 0.0

    def _children(self) -> list[str]:
        out: list[str] = []
        for task in Path("/proc/self/task").iterdir():
            try:
                out += (task / "children").read_text().split()
            except OSError:
                pass
        return out

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            total = self._rss_mib("self") + sum(self._rss_mib(c) for c in self._children())
            self.peak_mib = max(self.peak_mib, total)

    def __enter__(self) -> PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _baseline_write_s(n: int, root: Path) -> float:
    """np.save of n transitions' worth of float32/bool data, in 1M-row shards like the writer."""
    root.mkdir(parents=True, exist_ok=True)
    rows = min(n, 1_000_000)
    block = {k: np.zeros((rows,) + (() if w is None else (w,)), dtype=dt) for k, (dt, w) in FIELDS.items()}
    t0 = time.perf_counter()
    for i in range(-(-n // rows)):
        d = root / f"s{i}"
        d.mkdir()
        for k, arr in block.items():
            np.save(d / f"{k}.npy", arr)
    elapsed = time.perf_counter() - t0
    shutil.rmtree(root)
    return elapsed * n / (rows * -(-n // rows))


def _physics_s(cfg: GenerateConfig, workers: int, repeats: int = 5) -> float:
    """Bare vehicle-kernel time for cfg's episodes over the full horizon, split over the workers."""
    n = cfg.batch_size
    x = np.tile([-30.0, 0.0, 0.0, 12.0, 0.0, 0.0], (n, 1))
    u = np.tile([0.05, -500.0], (n, 1))
    mu = np.full(n, 0.8)
    params = VehicleParams()
    step(x, u, params, cfg.sim_dt_s, mu)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(50):
            step(x, u, params, cfg.sim_dt_s, mu)
        samples.append((time.perf_counter() - t0) / 50)
    per_step_s = statistics.median(samples)
    return per_step_s * cfg.fine_steps * cfg.n_batches / workers


def _episodes_for(target: int, seed: int) -> int:
    """Episodes that give about `target` transitions with the default recipe (from one batch)."""
    cfg = GenerateConfig(episodes=1024, seed=seed)
    batch, _ = generate_batch(cfg, 0)
    return max(1, round(target / (len(batch["h"]) / 1024)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20_000)
    ap.add_argument("--target", type=int, help="about this many transitions (overrides --episodes)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", type=Path, default=None, help="scratch folder (default: system temp)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()

    episodes = _episodes_for(args.target, args.seed) if args.target else args.episodes
    scratch = Path(tempfile.mkdtemp(prefix="bench-dataset-", dir=args.dir))
    runs = []
    try:
        generate(GenerateConfig(episodes=min(episodes, 256), seed=args.seed), scratch / "warm", workers=1, progress=False)
        shutil.rmtree(scratch / "warm")
        for r in range(args.repeats):
            out = scratch / f"ds{r}"
            cfg = GenerateConfig(episodes=episodes, seed=args.seed + r)
            with PeakRss() as rss:
                t0 = time.perf_counter()
                m = generate(cfg, out, workers=args.workers, progress=False)
                gen_s = time.perf_counter() - t0
            n = m.n_transitions
            shutil.rmtree(out)
            base_s = _baseline_write_s(n, scratch / "baseline")
            phys_s = _physics_s(cfg, args.workers)
            runs.append(
                {"transitions": n, "gen_s": gen_s, "baseline_write_s": base_s, "physics_s": phys_s, "peak_total_mib": rss.peak_mib, "stats": m.stats}
            )
            print(
                f"run {r}: {n} transitions in {gen_s:.1f} s ({n / gen_s:,.0f}/s); "
                f"baselines: physics {phys_s:.1f} s, write {base_s:.1f} s"
            )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    rate = statistics.median(run["transitions"] / run["gen_s"] for run in runs)
    ratio = statistics.median(run["gen_s"] / run["baseline_write_s"] for run in runs)
    phys_ratio = statistics.median(run["gen_s"] / run["physics_s"] for run in runs)
    main_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    last = runs[-1]["stats"]
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "episodes": episodes,
        "workers": args.workers,
        "repeats": args.repeats,
        "transitions_per_run": [run["transitions"] for run in runs],
        "bytes_per_transition": BYTES_PER_TRANSITION,
        "transitions_per_s_median": round(rate),
        "generation_over_physics_baseline": round(phys_ratio, 2),
        "generation_over_write_baseline": round(ratio, 2),
        "projected_s_for_31M": round(PAPER_SAMPLES / rate, 1),
        "peak_rss_sum_main_and_workers_mib": round(max(run["peak_total_mib"] for run in runs), 1),
        "peak_rss_main_mib": round(main_kib / 1024, 1),
        "peak_rss_largest_worker_mib": round(child_kib / 1024, 1),
        "collision_episode_share": last["collision_episode_share"],
        "collision_transition_share": last["collision_transition_share"],
        "augmented_share": last["augmented_share"],
        "episodes_by_source": last["episodes"],
        "original_episodes_by_strategy": last["by_strategy"],
        "transitions_by_source": last["transitions"],
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
