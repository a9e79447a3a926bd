"""Seed x method sweep of `train-rl` runs: on a Ray cluster when an address is given, else on
local processes (default) or a local Ray instance. Each run is `training.rl.train.run` with its
own seed, method and out_dir (out_dir/METHOD-sSEED); every run is seeded and single-threaded, so
the same seeds give the same results on every backend (only the timings differ).

Ray is an optional extra (`pip install reachsteer[rl]`); it is imported only by the Ray backend.
A cluster's workers need this package importable (the same install, or a runtime_env)."""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

from training.rl.sac import Args

Backend = Literal["process", "ray"]


def sweep_jobs(base: Args, seeds: list[int], methods: list[str]) -> list[Args]:
    """One Args per (method, seed); the reachability-aware initialisation only where it applies."""
    return [
        dataclasses.replace(base, seed=s, method=m, out_dir=str(Path(base.out_dir) / f"{m}-s{s}"),
                            reach_init=base.reach_init and m == "reach", progress=False)  # fmt: skip
        for m in methods
        for s in seeds
    ]


def run_job(args_dict: dict[str, Any]) -> dict[str, Any]:
    """One run in a worker (a plain function of plain data: picklable for both backends)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from training.rl.train import run, summary

    args = Args(**args_dict)
    return summary(args, run(args))


def run_sweep(base: Args, seeds: list[int], methods: list[str], *, backend: Backend = "process",
              address: str | None = None, workers: int = 2) -> list[dict[str, Any]]:  # fmt: skip
    """Summaries of all runs, in (method, seed) order."""
    jobs = [dataclasses.asdict(a) for a in sweep_jobs(base, seeds, methods)]
    if address is not None or backend == "ray":
        import ray

        started = not ray.is_initialized()
        if started:
            if address is not None:
                ray.init(address=address, log_to_driver=False)
            else:  # a local instance limited to `workers` CPUs, no dashboard
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                         runtime_env={"env_vars": {"PYTHONPATH": os.environ.get("PYTHONPATH", ""),
                                                   "OMP_NUM_THREADS": "1"}})  # fmt: skip
        try:
            remote = ray.remote(num_cpus=1)(run_job)
            return ray.get([remote.remote(j) for j in jobs])
        finally:
            if started:
                ray.shutdown()
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        return list(pool.map(run_job, jobs))
