"""Could the machine still have avoided the cases shared control lost? The harness's machine oracle
(tools/evaluate/oracle.py: steering only, inside the envelope) asked twice more per case:

- with the driver's own pedal: his wheel torque as recorded in the driver-alone run of the case,
  from detection on (the machine cannot command the brakes, eq 32; a driver who brakes fully takes
  the tyres' friction that the escape needs);
- and with the machine's start latency as well: every steering manoeuvre begins `--latency-s`
  after detection (default 0.06 s: the 50 ms perception cycle of PERCEPTION_Obstacle*, one 10 ms
  tick, the steer-by-wire's lag).

    PYTHONPATH=$PWD python benchmarks/measure_failure_oracle.py --run docs/evaluate/RUN [--source reachability]

Reads the run's cases.json, takes the avoidable sudden-obstacle cases that the given arm lost, and
prints one line per case and the counts. A case that stays avoidable with both is one the machine
could have saved with a steering manoeuvre of the oracle's library; the others were lost to the
driver's braking or to the latency. Diagnostic only: the harness's goals keep the oracle at detection.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.controller_setup import load_controller  # noqa: E402
from tools.evaluate import harness  # noqa: E402
from tools.evaluate.cases import Case  # noqa: E402
from tools.evaluate.oracle import MachineOracle  # noqa: E402
from tools.vsim.config import parse_sim_config  # noqa: E402
from training.reach.shapes import Ellipse  # noqa: E402


def avoidable(case: Case, limits: object, torque_nm: np.ndarray | None, latency_s: float) -> bool:
    """The machine oracle from the detection state, with the driver's torque and a delayed start."""
    segments = None if torque_nm is None else tuple((round(0.01 * i, 6), float(v)) for i, v in enumerate(torque_nm))

    class Delayed(MachineOracle):
        def library(self, vx0_mps: float):  # type: ignore[no-untyped-def]
            out = []
            for m in super().library(vx0_mps):
                if latency_s > 0.0:
                    m = dataclasses.replace(m, steer=((0.0, 0.0), *((t + latency_s, d) for t, d in m.steer)))
                if segments is not None:
                    m = dataclasses.replace(m, torque=segments, torque_rate_nmps=1e9)
                out.append(m)
            return out

    params = parse_sim_config({"scenario": case.scenario()}).vehicle_params()
    oracle = Delayed(Ellipse(case.obstacle_a_m, case.obstacle_b_m), params, case.mu, limits)
    return bool(oracle.evaluate(case.detection_state()[None, :]).avoidable[0])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="a `reachsteer evaluate` output folder")
    ap.add_argument("--source", default="reachability", help="the shared-control arm to look at")
    ap.add_argument("--latency-s", type=float, default=0.06)
    args = ap.parse_args()
    rows = json.loads((args.run / "cases.json").read_text())
    rows = rows["rows"] if isinstance(rows, dict) else rows
    lost = [r for r in rows if r["case"]["kind"] == "sudden_obstacle" and r.get("avoidable")
            and r["arms"][args.source]["collided"]]  # fmt: skip
    config, models = load_controller(None, None)
    limits = config.safety.limits.build()
    tally: Counter[tuple[bool, bool]] = Counter()
    for r in lost:
        case = Case(**r["case"])
        res = harness.run_arm(case, harness.DRIVER_ALONE, config, models, 8.0)
        tr, t_ev = res.trace, res.summary["outcome"]["t_event_s"]
        torque = tr.u_d[int(np.searchsorted(tr.t_s, t_ev - 1e-9)):, 1]
        key = (avoidable(case, limits, torque, 0.0), avoidable(case, limits, torque, args.latency_s))
        tally[key] += 1
        print(f"case {case.case_id}: CAI {case.cai}, {case.v0_mps:.1f} m/s, gap {case.gap_m:.1f} m; "
              f"with his pedal {key[0]}, and {args.latency_s:.2f} s latency {key[1]}", flush=True)  # fmt: skip
    print(f"{len(lost)} lost avoidable cases: still avoidable with pedal and latency {tally[(True, True)]}, "
          f"only without the latency {tally[(True, False)]}, not with his pedal {tally[(False, False)]}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
