"""RL speed, ratios in one run: vector-env steps per second (V_h/Q_h, trigger, allocation and
the safety layer in the loop) against the bare vehicle kernel at the same batch, and SAC updates
per second.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/bench_rl.py [--batch 256] [--steps 200] [--json out.json]

Rates use CPU time of this process (the machine is shared; wall time is printed too). Two env
cases: u_m = 0 from the start (the cars far from the obstacle: STANDBY mostly) and the cars
placed 20-40 m before it (intervening: the shield's Q_h batch of 42 rows per car every tick).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np
import torch

from training.rl.env import EnvConfig, ReachSteerVectorEnv
from training.rl.sac import Args, ReplayBuffer, make_agent, update, Losses
from training.sim.vehicle import VehicleParams, step


def timed(fn: Callable[[], None], n: int) -> tuple[float, float]:
    """(CPU s, wall s) per call, over n calls after one warm-up call."""
    fn()
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        fn()
    return (time.process_time() - c0) / n, (time.perf_counter() - w0) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--json")
    a = ap.parse_args()
    torch.set_num_threads(1)
    n = a.batch
    rows: dict[str, dict[str, float]] = {}

    vp = VehicleParams()
    x = np.zeros((n, 6))
    x[:, 3] = 12.5
    u = np.zeros((n, 2))
    cpu, wall = timed(lambda: step(x, u, vp, 0.01), a.steps)
    rows["vehicle_kernel"] = {"car_steps_per_s": n / cpu, "wall_car_steps_per_s": n / wall}

    for case, scenario in (("env_far", {}), ("env_intervening", {"gap_m": (20.0, 40.0), "duration_s": 60.0})):
        env = ReachSteerVectorEnv(n, EnvConfig(scenario=scenario))
        env.reset(seed=0)
        act = np.zeros((n, 1), dtype=np.float32)
        cpu, wall = timed(lambda: env.step(act), a.steps)
        active = float(np.mean(env.cars.intervening))
        rows[case] = {"car_steps_per_s": n / cpu, "wall_car_steps_per_s": n / wall, "intervening_share": active}
    for case in ("env_far", "env_intervening"):
        rows[case]["ratio_to_vehicle_kernel"] = rows["vehicle_kernel"]["car_steps_per_s"] / rows[case]["car_steps_per_s"]

    args = Args()
    agent = make_agent(args, 15, 1)
    rb = ReplayBuffer(10_000, 15, 1)
    rng = np.random.default_rng(0)
    rb.add(rng.normal(size=(10_000, 15)).astype(np.float32), rng.normal(size=(10_000, 15)).astype(np.float32),
           rng.uniform(-1, 1, (10_000, 1)).astype(np.float32), rng.normal(size=10_000), np.zeros(10_000))  # fmt: skip
    k = [0]
    losses = Losses()

    def one_update() -> None:
        k[0] += 1
        update(agent, args, rb.sample(rng, args.batch_size), k[0], losses)

    cpu, wall = timed(one_update, a.updates)
    rows["sac_update"] = {"updates_per_s": 1 / cpu, "wall_updates_per_s": 1 / wall, "hidden": args.hidden,
                          "batch_size": args.batch_size}  # fmt: skip
    for name, r in rows.items():
        print(name, {k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()})
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"batch": n, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
