"""V_h noise along simulated runs, and what the intervention trigger and the hand-back make of it.

    PYTHONPATH=$PWD python benchmarks/measure_handback.py [--seeds 5] [--margins 0 0.25 0.5 1 1.5] [--json out.json]

The numbers behind the defaults of `authority.vh_release_margin` and `[safety.modes]`
`handback_*` (docs/safety.md, "Intervention trigger and hand-back"). Each run is the in-process
rig (simulator + controller, virtual time) with the trained networks of models/ and the
reachability action, armed from the start, in three scenarios:

- sudden_low / sudden_high: the paper's sudden 8 x 5 m obstacle 15 m ahead at 12.5 m/s, the
  low-insight (CAI 0.3, T_m 0.75 s) and the high-insight (CAI 0.9, T_m 0.3 s) driver;
- approach: the same obstacle appearing 60 m ahead, high-insight driver: V_h climbs through
  the threshold gradually, and the machine's own steering pushes it back down;

each without sensor noise and with it (per frame, 1 sigma: INS position 0.02 m, heading
2 mrad, speeds 0.02 m/s, yaw rate 5 mrad/s; obstacle centre 0.2 m; driver angle 2 mrad), and
with the noise doubled. Per run: V_h's tick-to-tick step and its residual about a centred
0.2 s moving average (the noise), the deepest dip of V_h below vh_activation between the
first entry and the last exit of an intervention-wanted stretch (what the release margin must
ride through), the count of interventions and of ACTIVE <-> STANDBY switches, and per
hand-back its length and the step it leaves at release (|last active command - driver angle|).
Not a speed measurement: no timing here.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.config import parse_config  # noqa: E402
from controller.loop import Controller  # noqa: E402
from controller.models import load_models  # noqa: E402
from controller.safety import FaultFlags, Mode  # noqa: E402
from controller.resources import models_dir  # noqa: E402
from tools.vsim.config import parse_sim_config  # noqa: E402
from tools.vsim.rig import InProcessRig  # noqa: E402

SUDDEN = {"kind": "sudden_obstacle", "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "gap_m": 15.0, "v0_mps": 12.5,
          "pre_event_s": 2.0, "mu": 0.85}  # fmt: skip
SCENARIOS: dict[str, dict[str, Any]] = {
    "sudden_low": {"scenario": SUDDEN, "cai": 0.3, "driver": {"t_m_s": 0.75}},
    "sudden_high": {"scenario": SUDDEN, "cai": 0.9, "driver": {"t_m_s": 0.3}},
    "approach": {"scenario": {**SUDDEN, "gap_m": 60.0}, "cai": 0.9, "driver": {"t_m_s": 0.3}},
}
NOISE_STD: dict[str, dict[str, float]] = {
    "INS_Pose": {"x_m": 0.02, "y_m": 0.02},
    "INS_Motion": {"yaw_rad": 0.002, "vx_mps": 0.02, "vy_mps": 0.02, "yaw_rate_radps": 0.005},
    "PERCEPTION_ObstacleCentre": {"obstacle_x_m": 0.2, "obstacle_y_m": 0.2},
    "DRIVER_Input": {"delta_d_rad": 0.002},
}
_HANDBACK = int(FaultFlags.HANDBACK)


def noise_faults(scale: float) -> list[dict[str, Any]]:
    if scale == 0.0:
        return []
    return [{"kind": "noise", "message": m, "start_s": 0.0, "std": {k: scale * v for k, v in std.items()}}
            for m, std in NOISE_STD.items()]  # fmt: skip


def run(scenario: str, noise: float, seed: int, margin: float, models: Any, duration_s: float) -> dict[str, Any]:
    config = parse_config({"bus": {"interface": "virtual"}, "models": {"action_source": "reachability"},
                           "authority": {"vh_release_margin": margin}})  # fmt: skip
    sim = parse_sim_config({**SCENARIOS[scenario], "duration_s": duration_s, "seed": seed,
                            "faults": noise_faults(noise)})  # fmt: skip
    with InProcessRig(sim, lambda bus, clock: Controller(config, models, bus, clock=clock)) as rig:
        result = rig.run()
        outs = list(rig.outputs)
    n = min(len(outs), result.trace.steps)
    outs = outs[:n]
    u_d = result.trace.u_d[:n, 0]
    vh = np.array([o.vh for o in outs])
    mode = np.array([int(o.mode) for o in outs])
    active = np.array([o.active for o in outs])
    command = np.array([o.command_angle_rad for o in outs])
    handback = np.array([bool(int(o.faults) & _HANDBACK) for o in outs])
    return {"vh": vh, "mode": mode, "active": active, "command": command, "handback": handback, "u_d": u_d,
            "collided": bool(result.summary["outcome"]["collided"]), "vh_activation": config.authority.vh_activation}  # fmt: skip


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def analyse(r: dict[str, Any]) -> dict[str, Any]:
    vh, act = r["vh"], r["vh_activation"]
    steps, residuals = [], []
    for a, b in _runs(np.isfinite(vh)):
        v = vh[a:b]
        steps.append(np.abs(np.diff(v)))
        if b - a > 40:
            k = 21
            residuals.append(v[k // 2 : -(k // 2)] - np.convolve(v, np.ones(k) / k, mode="valid"))
    step = np.concatenate(steps) if steps else np.zeros(1)
    resid = np.concatenate(residuals) if residuals else np.zeros(1)
    above = np.flatnonzero(np.isfinite(vh) & (vh > act))
    dip = 0.0
    if above.size:  # between the first and the last tick above the threshold
        seg = vh[above[0] : above[-1] + 1]
        dip = float(max(0.0, act - np.nanmin(seg)))
    mode = r["mode"]
    switches = int(np.sum((mode[1:] == Mode.ACTIVE) != (mode[:-1] == Mode.ACTIVE)))
    stretches = _runs(mode == Mode.ACTIVE)
    interventions = len(stretches)
    shortest = min((int(b - a) for a, b in stretches), default=0)
    handbacks = []
    for a, b in _runs(r["handback"]):
        k = b  # the tick after the last hand-back tick
        released = k < len(mode) and not r["active"][k]
        step_at_release = float(abs(r["command"][b - 1] - r["u_d"][k])) if released else None
        handbacks.append({"ticks": int(b - a), "released": released, "step_rad": step_at_release,
                          "resumed": bool(k < len(mode) and r["active"][k])})  # fmt: skip
    # the delay the margin adds: from the last tick above vh_activation to the end of the intervention
    band_ticks = []
    for a, b in stretches:
        if b < len(mode):
            above_in = np.flatnonzero(vh[a:b] > act)
            if above_in.size:
                band_ticks.append(int(b - (a + above_in[-1] + 1)))
    direct = []  # ACTIVE -> inactive without a hand-back tick before (a fault, disarming, or within tolerance)
    for k in np.flatnonzero(r["active"][:-1] & ~r["active"][1:]) + 1:
        if not r["handback"][k - 1]:
            direct.append(float(abs(r["command"][k - 1] - r["u_d"][k])))
    return {"step_p99": float(np.percentile(step, 99)), "step_max": float(step.max()),
            "resid_std": float(resid.std()), "resid_max": float(np.abs(resid).max()), "dip_below_activation": dip,
            "interventions": interventions, "shortest_active_ticks": shortest, "active_switches": switches,
            "band_ticks_at_exit": band_ticks,
            "handbacks": handbacks,
            "direct_release_steps_rad": direct, "collided": r["collided"]}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.25, 0.5, 1.0, 1.5])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 1.0, 2.0], help="noise scales (1: the levels above)")
    ap.add_argument("--duration", type=float, default=14.0, help="simulated seconds per run (the event at 2 s)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    models = load_models(models_dir(), require_policy=False)
    rows = []
    for margin in args.margins:
        for scenario in SCENARIOS:
            for noise in args.noise:
                for seed in range(args.seeds):
                    a = analyse(run(scenario, noise, seed, margin, models, args.duration))
                    rows.append({"margin": margin, "scenario": scenario, "noise": noise, "seed": seed, **a})
                    hb = a["handbacks"]
                    print(f"margin {margin:4.2f} {scenario:12s} noise x{noise:g} seed {seed}: "
                          f"V_h step p99 {a['step_p99']:.3f} max {a['step_max']:.3f}, residual std {a['resid_std']:.3f} "
                          f"max {a['resid_max']:.3f}, dip {a['dip_below_activation']:.3f}; "
                          f"{a['interventions']} intervention(s) (shortest {a['shortest_active_ticks']} ticks), "
                          f"{a['active_switches']} ACTIVE switches, ticks in the band at exit {a['band_ticks_at_exit']}; "
                          f"hand-backs {[(h['ticks'], h['step_rad'] and round(h['step_rad'], 4)) for h in hb]} "
                          f"direct {[round(s, 4) for s in a['direct_release_steps_rad']]}"
                          f"{' COLLIDED' if a['collided'] else ''}", flush=True)  # fmt: skip
    print("\nper margin and noise scale (all scenarios and seeds):")
    for margin in args.margins:
        for noise in args.noise:
            sel = [r for r in rows if r["margin"] == margin and r["noise"] == noise]
            hb = [h for r in sel for h in r["handbacks"]]
            steps = [h["step_rad"] for h in hb if h["step_rad"] is not None]
            print(f"  margin {margin:4.2f} noise x{noise:g}: interventions/run max {max(r['interventions'] for r in sel)}, "
                  f"shortest ACTIVE {min(r['shortest_active_ticks'] for r in sel)} ticks, "
                  f"ticks in the band at exit max {max([t for r in sel for t in r['band_ticks_at_exit']], default=0)}, "
                  f"ACTIVE switches/run max {max(r['active_switches'] for r in sel)}, "
                  f"dip below activation max {max(r['dip_below_activation'] for r in sel):.3f}, "
                  f"residual std max {max(r['resid_std'] for r in sel):.3f} |res| max {max(r['resid_max'] for r in sel):.3f}, "
                  f"hand-backs {len(hb)} (max {max([h['ticks'] for h in hb], default=0)} ticks, "
                  f"release step max {max(steps, default=0.0):.4f} rad), collisions {sum(r['collided'] for r in sel)}")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
