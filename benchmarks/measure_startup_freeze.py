"""Why a fresh-clone CI run failed HIL (a) with "FAULT with fault bits INPUT_TIMEOUT|INPUT_INVALID|
DEADLINE_OVERRUN|ACTUATOR_FAULT (first at t = 0.51 s)": freeze the whole rig in the start-up.

    sudo PYTHONPATH=$PWD python benchmarks/measure_startup_freeze.py OUT_DIR [AFTER_S ...]

Runs the steady scenario on the real processes (tests/tools/test_hil.py's rig: root, unshare, ip,
udp_multicast) with a 0.3 s freeze of controller, simulator and witnesses AFTER_S (default 0.3
and 0.6) after the simulator saw the controller. Prints when the start-up FAULT ended and which
bits it latched, and whether "no FAULT after 0.5 s" passes with the start-up rule
(scenarios.startup_ticks: the measured lateness) and without any lateness (the rule blind).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.safety import FaultFlags, Mode  # noqa: E402
from tests.tools import scenarios as sc  # noqa: E402
from tests.tools.test_hil import run_hil, stall_report  # noqa: E402


def verdict(trace, stalled) -> str:  # noqa: ANN001
    try:
        sc.assert_no_fault_but_late_ticks(trace, sc.STARTUP_S, True, stalled)
        return "passes"
    except sc.TickFailure as e:
        return str(e)


def main() -> int:
    base = Path(sys.argv[1])
    models = sc.steady_models(base / "models")
    for i, after_s in enumerate(float(a) for a in (sys.argv[2:] or ["0.3", "0.6"])):
        run = run_hil(base / f"run{i}", "udp_multicast", sc.STEADY, models, freeze={"after_s": after_s, "for_s": 0.3})
        tr = run["trace"]
        up = np.flatnonzero((tr.ctrl_mode >= 0) & (tr.ctrl_mode != Mode.FAULT))
        k = min(int(np.searchsorted(tr.wall_s, run["result"]["frozen_at"])), tr.steps - 1)
        print(f"freeze {after_s} s after the controller was seen (t = {tr.t_s[k]:.2f} s): start-up FAULT ends at "
              f"t = {tr.t_s[up[0]]:.2f} s with {FaultFlags(int(tr.ctrl_fault_bits[up[0] - 1]) & 0xFFF)!r}; {stall_report(run)}")  # fmt: skip
        print(f"  with the measured lateness: {verdict(tr, run['stalled'])}")
        tr.wall_s[:] = tr.wall_s[0] + tr.t_s  # no late simulator tick, no overrun, no stall
        tr.ctrl_overruns[:] = 0
        print(f"  without any lateness: {verdict(tr, None)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
