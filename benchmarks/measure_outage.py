"""Does HIL scenario (a) avoid the obstacle by a margin, or by luck, and what does one controller
outage (what a host stall does on the rig) do to it? docs/vsim.md, "Why (a) collides after a stall".

    PYTHONPATH=$PWD python benchmarks/measure_outage.py [--seeds 20] [--outage-seeds 4]

In process (virtual bus, virtual time, the shipped networks): (a) undisturbed over driver-noise
seeds, then with one 60 ms INS_Motion drop (INPUT_TIMEOUT -> FAULT -> the recovery ticks -> the
trigger again: a stall >= 50 ms on the rig) starting at each time from the event on. Prints, per
run, whether it collided and h_max (the closest approach; h < 0 outside the obstacle's ellipse).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.config import parse_config  # noqa: E402
from controller.loop import Controller  # noqa: E402
from controller.models import load_models  # noqa: E402
from tools.vsim.config import parse_sim_config  # noqa: E402
from tools.vsim.rig import InProcessRig  # noqa: E402
from tests.tools import scenarios as sc  # noqa: E402

OUTAGE_S = 0.06  # beyond INS_Motion's timeout (5 cycles of 10 ms): the controller's inputs go stale


def run(models_dir: Path, raw: dict[str, Any]) -> tuple[bool, float]:
    cfg = parse_config(sc.controller_raw(models_dir, {"interface": "virtual"}))
    models = load_models(models_dir, require_policy=cfg.models.action_source == "policy")
    with InProcessRig(parse_sim_config(raw), lambda bus, clock: Controller(cfg, models, bus, clock=clock)) as rig:
        outcome = rig.run().summary["outcome"]
    return bool(outcome["collided"]), float(outcome["h_max"])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--outage-seeds", type=int, default=4)
    args = p.parse_args()
    models_dir = sc.real_models_dir()
    if models_dir is None:
        print("needs the shipped networks (models/manifest.json)")
        return 1
    runs = [run(models_dir, {**sc.SCENARIO_A, "seed": s}) for s in range(args.seeds)]
    h = [r[1] for r in runs]
    print(f"undisturbed, seeds 0-{args.seeds - 1}: {sum(r[0] for r in runs)} collisions, "
          f"h_max {min(h):.3f} to {max(h):.3f}")  # fmt: skip
    for start_s in np.round(np.arange(1.5, 2.61, 0.1), 2):
        drop = {"kind": "drop", "message": "INS_Motion", "start_s": float(start_s), "duration_s": OUTAGE_S}
        rows = [run(models_dir, {**sc.SCENARIO_A, "seed": s, "faults": [drop]}) for s in range(args.outage_seeds)]
        print(f"outage at {start_s:.1f} s: {sum(r[0] for r in rows)} of {len(rows)} collide, "
              f"h_max {', '.join(f'{r[1]:.3f}' for r in rows)}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
