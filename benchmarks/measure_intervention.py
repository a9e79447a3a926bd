"""How much the machine steers in the HIL scenarios (a) and (b): the distribution over driver-noise
seeds of the figures the scenario tests bound (tests/tools/scenarios.py, MNSAD_SMALL_MAX).

    PYTHONPATH=$PWD python benchmarks/measure_intervention.py [--seeds 20] [--models models/]

Each case runs the simulator and the controller of `reachsteer run` on the in-process rig (virtual
bus, virtual time) with the given networks. Per case and figure: min / median / max over the seeds.
M.N.S.A.D. and the engaged share are the simulator summary's (docs/vsim.md, Summary); "envelope
part" is the share of the machine's steering change after the event that the controller's steering
envelope (angle, rate, lateral acceleration) made: |command - blended target| from its own tick
outputs. Where the driver steers beyond the envelope, an engaged command clips the driver too.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.config import parse_config  # noqa: E402
from controller.loop import Controller  # noqa: E402
from controller.models import load_models  # noqa: E402
from tools import demo  # noqa: E402
from tools.vsim.config import parse_sim_config  # noqa: E402
from tools.vsim.rig import InProcessRig  # noqa: E402
from tests.tools import scenarios as sc  # noqa: E402

# (name, simulator config, controller config overrides)
CASES: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    ("(a) CAI 0.3, T_m 0.75 s", sc.SCENARIO_A, {}),
    ("(b) CAI 0.9, T_m 0.3 s", sc.SCENARIO_B, {}),
    ("(b), friction 0.75", {**sc.SCENARIO_B, "scenario": {**sc.SUDDEN, "mu": 0.75}}, {}),
    ("(b), friction 0.9", {**sc.SCENARIO_B, "scenario": {**sc.SUDDEN, "mu": 0.9}}, {}),
    ("(b), driver noise x4", {**sc.SCENARIO_B, "driver": {**sc.SCENARIO_B["driver"], "sigma_rad": 0.02}}, {}),
    ("(b), the demo's scene and 6 s", {"scenario": demo.SCENARIO, "cai": 0.9, "driver": {"t_m_s": 0.3},
                                      "duration_s": 8.0}, {}),  # fmt: skip
    ("(a), the demo's scene and 6 s", {"scenario": demo.SCENARIO, "cai": demo.DRIVER_CAI, "driver": demo.DRIVER,
                                      "duration_s": 8.0}, {}),  # fmt: skip
    ("(b) with gamma_min 0.9 (takes over)", sc.SCENARIO_B, {"authority": {"gamma_min": 0.9}}),
]
FIGURES = ("mnsad", "mean_change_rad", "mean_driver_rad", "gamma_mean", "engaged", "envelope_part", "h_max")


def run_case(models_dir: Path, raw: dict[str, Any], extra: dict[str, Any], seed: int) -> dict[str, Any]:
    cfg = parse_config({**sc.controller_raw(models_dir, {"interface": "virtual"}), **extra})
    models = load_models(models_dir, require_policy=cfg.models.action_source == "policy")
    with InProcessRig(parse_sim_config({**raw, "seed": seed, "stop_on_collision": True}),
                      lambda bus, clock: Controller(cfg, models, bus, clock=clock)) as rig:  # fmt: skip
        res = rig.run()
        outputs = rig.outputs
    s = res.summary
    t_event = s["outcome"]["t_event_s"]
    st = s["steering"]
    n_after = int(np.sum(res.trace.t_s >= t_event))
    envelope = sum(abs(o.command_angle_rad - o.target_angle_rad) for o in outputs if o.active and o.t_s >= t_event)
    change = st["mean_abs_machine_change_after_event_rad"] * n_after
    return {"collided": s["outcome"]["collided"], "h_max": s["outcome"]["h_max"], "mnsad": st["mnsad_after_event"],
            "mean_change_rad": st["mean_abs_machine_change_after_event_rad"],
            "mean_driver_rad": st["mean_abs_driver_after_event_rad"],
            "gamma_mean": s["controller"]["gamma_mean_while_following"],
            "engaged": s["controller"]["engagement_share_after_event"],
            "envelope_part": envelope / change if change else 0.0}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="driver-noise seeds 0..N-1 per case")
    ap.add_argument("--models", type=Path, default=sc.real_models_dir(), help="networks (default: models/)")
    args = ap.parse_args()
    if args.models is None or not (args.models / "manifest.json").is_file():
        print(f"no networks: {args.models}/manifest.json not found", file=sys.stderr)
        return 2
    print(f"networks {args.models}, seeds 0..{args.seeds - 1}, bound MNSAD_SMALL_MAX = {sc.MNSAD_SMALL_MAX}")
    print(f"| case | collisions | {' | '.join(FIGURES)} |")
    print("|---|---|" + "---|" * len(FIGURES))
    for name, raw, extra in CASES:
        rows = [run_case(args.models, raw, extra, seed) for seed in tqdm(range(args.seeds), desc=name, leave=False)]
        cells = []
        for f in FIGURES:
            v = np.array([r[f] for r in rows], dtype=float)
            cells.append(f"{v.min():.3f} / {np.median(v):.3f} / {v.max():.3f}")
        print(f"| {name} | {sum(r['collided'] for r in rows)} / {len(rows)} | {' | '.join(cells)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
