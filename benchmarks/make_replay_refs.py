"""Regenerate the reference logs of the replay regression tests (tests/tools/data/replay/).

    PYTHONPATH=$PWD python benchmarks/make_replay_refs.py [--out tests/tools/data/replay]

Each case runs the project's own simulator and controller on the in-process rig (virtual bus,
virtual time) with the service tests' fixture networks, records the bus, then replays the
recording and stores the tick CSV as the expected output (gzipped). references.json lists the
cases with what the test needs to rebuild them: the networks (by fixture name and SHA-256),
the controller configuration, and the tick source the replay must pick.

Run it again only when a deliberate change alters the controller's outputs (the regression
test then fails on purpose), and say why in the commit.

A reference must not bake a defect in: after the start-up (the ticks before the first one out of
FAULT, while the inputs arrive and the actuator starts following) a case may show FAULT only with
the bits its scenario injects (CASES[...]["faults"]). Any other bit fails the run loudly and
nothing in --out is changed (every case is first generated into a scratch folder).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.config import parse_config  # noqa: E402
from controller.loop import Controller  # noqa: E402
from controller.models import load_models  # noqa: E402
from controller.recorder import BusRecorder  # noqa: E402
from controller.safety import INFORMATIONAL, FaultFlags  # noqa: E402
from tools.replay import replay_log  # noqa: E402
from tools.vsim.config import parse_sim_config  # noqa: E402
from tools.vsim.rig import InProcessRig  # noqa: E402
from tests.controller import onnx_models as om  # noqa: E402
from tests.tools import scenarios as sc  # noqa: E402

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "tests" / "tools" / "data" / "replay"
MAX_BYTES = 200_000

FIXTURES = {"default": om.write_default_models, "steady": sc.steady_models}

# recorder: "sim" (the simulator records the bus: inputs when sent, controller frames when
# received) or "controller" (the controller's own [record]: every frame at its tick's time).
CASES: dict[str, dict[str, Any]] = {
    "sudden_shared": {
        "file": "sudden_shared.blf", "models": "default", "recorder": "sim", "sim": sc.SCENARIO_A,
        "what": "scenario (a): sudden 8x5 m obstacle, low-insight driver, controller armed",
    },
    "sudden_driver_only": {
        "file": "sudden_driver_only.log", "models": "default", "recorder": "sim", "controller": False,
        "sim": {**sc.SCENARIO_A, "duration_s": 3.0},
        "what": "the same scenario without a controller on the bus (grid ticks, nothing to diff)",
    },
    "steady_actuator_fault": {
        "file": "steady_actuator_fault.asc", "models": "steady", "recorder": "sim",
        "sim": {**sc.STEADY, "duration_s": 2.6, "faults": [sc.fault("actuator")]},
        "what": "steady intervention; the steer-by-wire reports FAULT at 1.6 s for 0.3 s: FAULT, then recovery",
        "faults": {"ACTUATOR_FAULT"},
    },
    "steady_restart": {
        "file": "steady_restart.blf", "models": "steady", "recorder": "sim", "restart_s": (1.5, 1.8),
        "sim": sc.STEADY,
        "what": "steady intervention; the controller is stopped at 1.5 s and started again at 1.8 s",
        "faults": {"INPUT_TIMEOUT"},  # the controller's own inputs are stale when it starts again
    },
    "steady_controller_recording": {
        "file": "steady_controller_recording.log", "models": "steady", "recorder": "controller",
        "sim": {**sc.STEADY, "duration_s": 2.5, "faults": [
            {"kind": "noise", "message": "INS_Motion", "start_s": 1.2, "std": {"yaw_rate_radps": 0.01}}]},
        "what": "steady intervention with yaw-rate noise, recorded by the controller itself",
    },
}


_INFO_NAMES = {f.name for f in FaultFlags if f & INFORMATIONAL}


def unexpected_faults(csv_path: Path, allowed: set[str]) -> list[str]:
    """'t_s MODE BITS' for each tick after the start-up in FAULT with a bit outside `allowed`
    (informational bits aside): a fault the case does not inject."""
    found: list[str] = []
    started = False
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            started = started or row["mode_name"] != "FAULT"
            if not started or row["mode_name"] != "FAULT":
                continue
            names = {n for n in (row["fault_names"] or "").split("|") if n}
            if names - allowed - _INFO_NAMES:
                found.append(f"t={float(row['t_s']):.2f}s FAULT {row['fault_names']}")
    return found


def generate(name: str, case: dict[str, Any], out: Path, work: Path) -> tuple[dict[str, Any], list[str]]:
    models_dir = FIXTURES[case["models"]](work / f"models-{case['models']}")
    raw = sc.controller_raw(models_dir, {"interface": "virtual"})
    config = parse_config(raw)
    models = load_models(models_dir, require_policy=True)
    log = out / case["file"]
    log.unlink(missing_ok=True)
    # channel 0: the rig's virtual channel is a random name, which BLF would read as a channel number
    sim_rec = BusRecorder(log, channel=0) if case["recorder"] == "sim" else None
    ctl_rec = BusRecorder(log, channel=0) if case["recorder"] == "controller" else None

    def make(bus: Any, clock: Any) -> Controller:
        return Controller(config, models, bus, clock=clock, recorder=ctl_rec)

    stop_s, start_s = case.get("restart_s", (None, None))

    def restart(rig: InProcessRig) -> None:
        t = rig.sim.now_s
        if stop_s is not None and abs(t - stop_s) < 1e-6:
            rig.stop_controller()
        elif start_s is not None and abs(t - start_s) < 1e-6:
            rig.start_controller()

    factory = make if case.get("controller", True) else None
    try:
        with InProcessRig(parse_sim_config(case["sim"]), factory, recorder=sim_rec) as rig:
            rig.run(restart)
    finally:
        for rec in (sim_rec, ctl_rec):
            if rec is not None:
                rec.close()
    size = log.stat().st_size
    if size > MAX_BYTES:
        raise SystemExit(f"{log.name}: {size} bytes, over the {MAX_BYTES} limit; shorten the case")
    result = replay_log(log, config, models)
    diff = result.diff
    if diff is not None and not diff["matched"]:
        raise SystemExit(f"{name}: the replay does not reproduce the recording: {diff['first_mismatch']['text']}")
    csv_path = result.table.write_csv(work / f"{name}.csv")
    problems = unexpected_faults(csv_path, case.get("faults", set()))
    expected = out / f"{name}.expected.csv.gz"
    with open(csv_path, "rb") as src, open(expected, "wb") as raw_out:
        with gzip.GzipFile(filename="", mode="wb", fileobj=raw_out, mtime=0) as gz:  # byte-stable
            shutil.copyfileobj(src, gz)
    print(f"{name}: {log.name} {size} B, {len(result.table)} ticks from {result.summary['ticks_from']}, "
          f"diff {'-' if diff is None else 'matched ' + str(diff['compared_ticks'])}", file=sys.stderr)  # fmt: skip
    return {
        "log": case["file"], "expected": expected.name, "what": case["what"], "models": case["models"],
        "models_sha256": models.hashes(), "controller_config": {**{k: v for k, v in raw.items() if k not in ("bus", "models")},
                                                          "models": {k: v for k, v in raw["models"].items() if k != "dir"}},
        "ticks_from": result.summary["ticks_from"], "ticks": len(result.table),
        "diff_ticks": None if diff is None else diff["compared_ticks"], "frames": result.summary["frames"],
    }, problems  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--case", action="append", choices=sorted(CASES), help="only these (default: all)")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    index_path = args.out / "references.json"
    index = json.loads(index_path.read_text()) if index_path.is_file() else {}
    bad: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / "out"  # nothing reaches --out unless every case is clean
        stage.mkdir()
        names = args.case or sorted(CASES)
        for name in names:
            index[name], problems = generate(name, CASES[name], stage, Path(tmp))
            if problems:
                bad[name] = problems
        if bad:
            for name, problems in bad.items():
                print(f"{name}: FAULT the scenario does not inject in {len(problems)} ticks, first "
                      f"{problems[0]}, last {problems[-1]}", file=sys.stderr)  # fmt: skip
            print(f"references NOT written ({args.out} unchanged)", file=sys.stderr)
            return 1
        for name in names:
            for key in ("log", "expected"):
                shutil.copyfile(stage / index[name][key], args.out / index[name][key])
    index_path.write_text(json.dumps(dict(sorted(index.items())), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
