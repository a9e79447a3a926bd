"""Tick-to-tick stability of the reachability action: the argmin of Q_h over the steering grid.

Runs the real controller loop (action source "reachability") against the in-process simulated
car at 100 Hz over a small set of scenarios (sudden obstacle at several speeds and offsets, a
braking lead) with a low-insight driver, and counts, over the ticks on which the controller
computes u_m in two consecutive ticks, how often u_m jumps by more than JUMP_RAD (about 6x what
the rate limit lets the command move in one tick) and how often it switches sides (sign flip
with both |u_m| > SIDE_RAD). Run it for two model folders to compare:

    PYTHONPATH=$PWD python benchmarks/measure_argmin_jumps.py --models models [--models other/models]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

JUMP_RAD = 0.05
SIDE_RAD = 0.02
CASES = [
    {"kind": "sudden_obstacle", "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "gap_m": 15.0, "v0_mps": v,
     "pre_event_s": 1.0, "mu": 0.85, "obstacle_y_m": y}
    for v in (10.0, 12.5, 15.0) for y in (0.0, 1.5)
] + [{"kind": "lead_braking", "obstacle_a_m": 5.0, "obstacle_b_m": 2.5, "gap_m": 15.0, "v0_mps": 12.5,
      "pre_event_s": 1.0, "mu": 0.85, "lead_decel_mps2": 8.0}]  # fmt: skip


def run_case(models_dir: Path, scenario: dict, seed: int) -> np.ndarray:
    from controller.config import parse_config
    from controller.loop import Controller
    from controller.models import load_models
    from tools.vsim.config import parse_sim_config
    from tools.vsim.rig import InProcessRig

    models = load_models(models_dir, require_policy=False)
    config = parse_config({"bus": {"interface": "virtual", "channel": "unused"},
                           "models": {"dir": str(models_dir), "action_source": "reachability"}})  # fmt: skip
    cfg = parse_sim_config({"scenario": scenario, "cai": 0.3, "driver": {"t_m_s": 0.75}, "duration_s": 5.0,
                            "seed": seed, "arming": {"enabled": True}, "stop_on_collision": True})  # fmt: skip
    u_m = []
    with InProcessRig(cfg, lambda bus, clock: Controller(config, models, bus, clock=clock)) as rig:
        while rig.tick():
            u_m.append(rig.outputs[-1].u_m_rad)
    return np.asarray(u_m, dtype=np.float64)


def jump_stats(u_m: np.ndarray) -> dict[str, float]:
    both = np.isfinite(u_m[1:]) & np.isfinite(u_m[:-1])
    d = np.abs(np.diff(u_m))[both]
    a, b = u_m[:-1][both], u_m[1:][both]
    flips = (np.sign(a) != np.sign(b)) & (np.abs(a) > SIDE_RAD) & (np.abs(b) > SIDE_RAD)
    n = int(both.sum())
    return {"pairs": n, "jumps": int((d > JUMP_RAD).sum()), "side_flips": int(flips.sum())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, action="append", required=True)
    args = parser.parse_args()
    out = {}
    for d in args.models:
        total = {"pairs": 0, "jumps": 0, "side_flips": 0}
        for i, sc in enumerate(CASES):
            s = jump_stats(run_case(d, sc, seed=i))
            for k in total:
                total[k] += s[k]
        rate = {k: (total[k] / total["pairs"] if total["pairs"] else math.nan) for k in ("jumps", "side_flips")}
        out[str(d)] = {**total, "jump_rate": rate["jumps"], "side_flip_rate": rate["side_flips"]}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
