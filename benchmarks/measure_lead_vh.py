"""When does V_h call a braking lead dangerous, against when a crash becomes unavoidable?

The paper's lead-vehicle scenario (training/sim/scenario.py lead_braking: a lead 15 m ahead at the
car's speed brakes at `pre_event_s`): the car does nothing (coasts). Every 0.1 s the shipped V_h is
evaluated at the state relative to the lead (told the lead's present speed and the friction), and
the rollout oracle is asked whether that state is still avoidable, knowing the lead's future
(it keeps braking at its full deceleration until it stands). Prints, per case, V_h while following
(before the event), the first time V_h > 0 and the first time the oracle calls the state unavoidable.

    PYTHONPATH=$PWD python benchmarks/measure_lead_vh.py --models models
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    from controller.geometry import VH_FEATURES, vh_features
    from controller.models import load_models
    from training.reach.oracle import LeadMotion, RolloutOracle
    from training.reach.shapes import Ellipse
    from training.sim.scenario import ScenarioBatch, lead_braking
    from training.sim.vehicle import VehicleParams, step

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    args = parser.parse_args()
    net = load_models(args.models, require_policy=False).vh
    params = VehicleParams()
    out = []
    for v0, decel in ((12.5, 4.0), (12.5, 8.0), (15.0, 8.0)):
        sc = lead_braking(v0_mps=v0, lead_decel_mps2=decel, gap_m=15.0, pre_event_s=1.0, mu=0.85)
        batch = ScenarioBatch(sc, 1)
        x = batch.initial_state()
        dt, t = 0.01, 0.0
        rows = []
        oracle_env = Ellipse(sc.obstacle_a_m, sc.obstacle_b_m)
        for k in range(500):
            ob = batch.obstacle(t)
            if k % 10 == 0:
                f = vh_features(x, ob.xy_m, ob.yaw_rad, ob.a_m, ob.b_m, obstacle_vx_mps=ob.vx_mps, friction_mu=sc.mu)
                vh = float(net.evaluate(f, VH_FEATURES)[0])
                lead = LeadMotion(float(ob.vx_mps[0]), decel, max(sc.pre_event_s - t, 0.0))
                rel = f[:, :6]
                ok = RolloutOracle(oracle_env, params, mu=sc.mu, lead=lead).evaluate(rel).avoidable[0]
                rows.append((t, vh, bool(ok), float(rel[0, 0])))
                if rel[0, 0] > -sc.obstacle_a_m or (not ok and vh > 0):
                    break
            x = step(x, np.zeros((1, 2)), params, dt, mu=sc.mu)
            t += dt
        follow = [vh for (tt, vh, _, _) in rows if tt < sc.pre_event_s]
        t_vh = next((tt for (tt, vh, _, _) in rows if vh > 0.0), math.nan)
        t_or = next((tt for (tt, _, ok, _) in rows if not ok), math.nan)
        out.append({"v0_mps": v0, "lead_decel_mps2": decel, "event_s": sc.pre_event_s,
                    "vh_following_max": max(follow), "t_vh_positive_s": t_vh, "t_oracle_unavoidable_s": t_or})  # fmt: skip
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
