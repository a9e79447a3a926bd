"""The shipped V_h against the rollout oracle on the validation's static, friction and turning
slices, and with --lead its lead-car slices (`reachsteer validate-reach --config full`: the same
slices and oracle, without the grid VI and the richer check library, so minutes instead of most of
an hour), with its safety margin and with the margin taken off again (training/reach/supervise.py,
margin_alpha).

    PYTHONPATH=$PWD python benchmarks/measure_vh_margin.py [--models models] [--margins 0 0.02 0.05] [--lead]

Per slice family: false-safe pooled / worst, false-unsafe worst, IoU mean / worst, IoU over h < 0,
P95 boundary distance (training/reach/validate.py definitions), for V_h - margin + m at each m asked
(default: 0 and the recorded margin, i.e. before and as shipped).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    from controller.manifest import load_manifest
    from training.reach.oracle import RolloutOracle
    from training.reach.shapes import Ellipse
    from training.reach.validate import PRESETS, Slice, _axis, compare_sets, load_learned_vh
    from training.sim.vehicle import VehicleParams

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--margins", type=float, nargs="*", help="margins m to compare (default: 0 and the recorded one)")
    ap.add_argument("--lead", action="store_true", help="also the lead-car slices (cruising, same speed, braking)")
    ap.add_argument("--only-lead", action="store_true", help="only the lead-car slices")
    args = ap.parse_args()
    recorded = float(load_manifest(args.models / "manifest.json").vh.training.validation.get("margin", 0.0))
    margins = args.margins if args.margins else [0.0, recorded]
    cfg = PRESETS["full"]
    params = VehicleParams()
    mu0 = float(params.friction_nominal)
    learned = load_learned_vh(args.models)
    xs, ys = _axis(*cfg.window_x_m, cfg.step_m), _axis(*cfg.window_y_m, cfg.step_m)
    slices: list[tuple[str, RolloutOracle, Slice]] = []
    if args.lead or args.only_lead:
        lead_ob = Ellipse(*cfg.lead_ellipse_m)
        for case in cfg.lead_cases:
            for m in cfg.lead_mus:
                for vx in cfg.lead_speeds_mps:
                    lead = case.lead(vx, m, params.gravity_mps2)
                    o = RolloutOracle(lead_ob, params, mu=m, config=cfg.oracle, lead=lead)
                    slices.append((f"{case.label}, mu {m:g}", o, Slice(lead_ob, vx, 0.0, xs, ys, m, lead.v0_mps)))
    for a, b in cfg.ellipses_m if not args.only_lead else ():
        ob = Ellipse(a, b)
        for m in (mu0, *cfg.mu_sensitivity):
            o = RolloutOracle(ob, params, mu=m, config=cfg.oracle)
            for vx in cfg.speeds_mps:
                for yaw in cfg.yaws_rad if m == mu0 else (0.0,):
                    slices.append((f"{ob.label}, mu {m:g}", o, Slice(ob, vx, yaw, xs, ys, m)))
    ob = Ellipse(*cfg.ellipses_m[0])
    o = RolloutOracle(ob, params, mu=mu0, config=cfg.oracle)
    for vy, r in cfg.body_rates if not args.only_lead else ():
        for vx in cfg.speeds_mps:
            slices.append((f"{ob.label}, vy {vy:g} m/s, r {r:g} rad/s", o, Slice(ob, vx, 0.0, xs, ys, mu0, vy_mps=vy,
                                                                                 yaw_rate_radps=r)))  # fmt: skip
    families: dict[tuple[str, float], list] = {}
    for label, oracle, sl in slices:
        ref = ~oracle.evaluate(sl.states()).avoidable.reshape(sl.shape)
        v = np.asarray(learned.vh_fn(sl.features()), dtype=np.float64).reshape(sl.shape) - recorded
        for m in margins:
            families.setdefault((label, m), []).append(compare_sets(ref, v + m > 0.0, sl.free(), xs, ys))
    print(f"{args.models}: recorded margin {recorded:.4f}")
    print("| family | margin | slices | ref-unsafe (h<0) | false-safe pooled / worst | false-unsafe worst | IoU mean / worst "
          "| IoU h<0 mean | P95 worst |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (label, m), cs in families.items():
        n_ref = sum(c.n_ref_unsafe for c in cs)
        pooled = sum(c.n_false_safe for c in cs) / n_ref if n_ref else float("nan")
        print(f"| {label} | {m:.4f} | {len(cs)} | {n_ref} | {pooled:.2%} / {max(c.false_safe_rate for c in cs):.2%} | "
              f"{max(c.false_unsafe_rate for c in cs):.2%} | {np.mean([c.iou for c in cs]):.2f} / "
              f"{min(c.iou for c in cs):.2f} | {np.mean([c.iou_free for c in cs]):.2f} | "
              f"{max(c.boundary_p95_m for c in cs):.2f} m |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
