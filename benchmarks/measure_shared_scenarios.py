"""The two shared-control scenarios of tests/tools/scenarios.py for any model folders (a quick look
before the harness): (a) a low-insight driver (CAI 0.3) and (b) a capable one (CAI 0.9), sudden 8 x 5 m
obstacle 15 m ahead at 12.5 m/s, in-process at 100 Hz with the controller's defaults and the folder's
calibration. Prints, per folder and run, whether it collided, the machine's steering change after the
event (MNSAD; the tests' bound for (b) is tests.tools.scenarios.MNSAD_SMALL_MAX) and the mean gamma.

    PYTHONPATH=$PWD python benchmarks/measure_shared_scenarios.py --models models [--models other] [--cai-q-ref -1.0]
        [--action-source policy reachability filter]   # default: the scenarios' own (the configured default)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    from controller.config import parse_config
    from controller.loop import Controller
    from controller.models import load_models
    from tests.tools import scenarios as sc
    from tools.vsim.config import parse_sim_config
    from tools.vsim.rig import InProcessRig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, action="append", required=True)
    parser.add_argument("--cai-q-ref", type=float, default=None, help="override [authority] cai_q_ref")
    parser.add_argument("--action-source", nargs="+", choices=("policy", "reachability", "filter"),
                        help="run each of these machine actions (default: the scenarios' own)")
    args = parser.parse_args()
    out = {}
    for d in args.models:
        raw = sc.controller_raw(d, {"interface": "virtual"})
        if args.cai_q_ref is not None:
            raw["authority"] = {**raw.get("authority", {}), "cai_q_ref": args.cai_q_ref}
        for source in args.action_source or [raw["models"]["action_source"]]:
            cfg = parse_config({**raw, "models": {**raw["models"], "action_source": source}})
            models = load_models(d, require_policy=source == "policy")
            runs = {}
            for name, scenario in (("a_low_insight", sc.SCENARIO_A), ("b_capable", sc.SCENARIO_B)):
                rig = InProcessRig(parse_sim_config(scenario), lambda bus, clock: Controller(cfg, models, bus, clock=clock))
                with rig:
                    s = rig.run().summary
                runs[name] = {"collided": bool(s["outcome"]["collided"]), "mnsad_after_event": s["steering"]["mnsad_after_event"],
                              "gamma_mean_while_following": s["controller"]["gamma_mean_while_following"],
                              "engagement_share_after_event": s["controller"]["engagement_share_after_event"]}
            out[f"{d}:{source}"] = runs
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
