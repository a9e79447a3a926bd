"""The cost of the path model's guidance (controller/threat.py: path_escape, path_floor,
clearer_than) in the tick where it costs most: engaged at a creep (5 m/s), the argmin's angle
not clearing the obstacle, so both bisections run. The analytic fixture networks of the loop
tests (tests/controller/onnx_models.py) keep the networks' share small; `[held_path]
path_escape` on and off in interleaved blocks of 100 ticks, the same run.

    PYTHONPATH=$PWD python benchmarks/bench_creep_tick.py [--blocks 20]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.models import load_models  # noqa: E402
from tests.controller import onnx_models as om  # noqa: E402
from tests.controller.test_loop import RECOVERY, make_rig  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", type=int, default=20, help="blocks of 100 ticks per setting")
    args = ap.parse_args()
    models = load_models(om.write_default_models(Path(tempfile.mkdtemp())), require_policy=True)
    times: dict[bool, list[float]] = {False: [], True: []}
    rigs = {}
    for on in (False, True):
        r = make_rig(models, models={"action_source": "reachability"}, held_path={"path_escape": on})
        r.vehicle.values["INS_Motion"]["vx_mps"] = 5.0
        r.vehicle.values["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = 131.0  # the loop test's creep
        r.run(RECOVERY + 3)
        update = r.ctl.update

        def timed(now_s: float, _update=update, _t=times[on]):  # type: ignore[no-untyped-def]
            t0 = time.perf_counter()
            out = _update(now_s)
            _t.append(time.perf_counter() - t0)
            return out

        r.ctl.update = timed  # type: ignore[method-assign]
        rigs[on] = r
    try:
        for _ in range(args.blocks):
            for r in rigs.values():
                r.run(100)
        for on, r in rigs.items():
            t = sorted(times[on])
            print(f"path_escape {str(on):5}: {len(t)} ticks, update() p50 {1e6 * statistics.median(t):.0f} us, "
                  f"p99 {1e6 * t[int(0.99 * len(t))]:.0f} us, mode {r.run(1)[-1].mode.name}")  # fmt: skip
    finally:
        for r in rigs.values():
            r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
