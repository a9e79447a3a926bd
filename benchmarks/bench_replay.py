"""Replay speed: `reachsteer replay`'s engine on a recorded log, beside its two baselines
measured in the same run (medians of --runs repetitions, interleaved):

- read: iterating the log with python-can's reader alone (parsing);
- controller: the same ticks computed by a bare loop over the pre-read frames
  (`Controller.receive` / `update` / `frames` at each logged command), i.e. the work the
  replay cannot avoid;
- replay: `replay_log` from the file (reading, tick schedule, controller, diff, tick table),
  and writing its CSV.

The log (unless --log is given) comes from the in-process rig: the steady-intervention
scenario of the HIL tests, the controller ACTIVE from ~1.1 s on, so nearly every tick runs V_h,
Q_h, the policy and the shield's Q_h grid (the most expensive tick), recorded by the simulator
as .blf. Networks: the fixture ones the log was recorded with (the diff matches), and random
2 x 256 tanh MLPs of a realistic size (--nets), whose outputs differ from the log's (the diff
then reports mismatches; its cost is the same), and with --models DIR a trained set such as
the shipped models/ (3 x 128 MLPs; results under "models:DIR", diff mismatching likewise), then
again on a log those networks recorded themselves in scenario (a) over --log-s ("models:DIR:own_log":
ACTIVE from the event on, the most expensive ticks for them, and the diff matches).

    PYTHONPATH=$PWD python benchmarks/bench_replay.py [--log-s 20] [--runs 5] [--nets fixture mlp] [--models models]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.config import ControllerConfig, parse_config  # noqa: E402
from controller.geometry import POLICY_FEATURES, QH_FEATURES, VH_FEATURES  # noqa: E402
from controller.loop import COMMAND, Controller  # noqa: E402
from controller.models import Models, load_models  # noqa: E402
from controller.recorder import BusRecorder  # noqa: E402
from tools.replay import read_log, replay_log  # noqa: E402
from tools.vsim.config import parse_sim_config  # noqa: E402
from tools.vsim.rig import InProcessRig  # noqa: E402
from tests.controller import onnx_models as om  # noqa: E402
from tests.tools import scenarios as sc  # noqa: E402


def record_log(path: Path, models_dir: Path, duration_s: float, scenario: dict[str, Any] = sc.STEADY) -> ControllerConfig:
    config = parse_config(sc.controller_raw(models_dir, {"interface": "virtual"}))
    models = load_models(models_dir, require_policy=config.models.action_source == "policy")
    recorder = BusRecorder(path, channel=0)  # the rig's random channel name breaks BLF
    try:
        make = lambda bus, clock: Controller(config, models, bus, clock=clock)  # noqa: E731
        with InProcessRig(parse_sim_config({**scenario, "duration_s": duration_s}), make, recorder=recorder) as rig:
            rig.run()
    finally:
        recorder.close()
    return config


def mlp_models(directory: Path) -> Models:
    om.write_models(
        directory,
        om.mlp(len(VH_FEATURES), (256, 256), seed=1, features=VH_FEATURES),
        om.mlp(len(QH_FEATURES), (256, 256), seed=2, features=QH_FEATURES),
        om.mlp(len(POLICY_FEATURES), (256, 256), seed=3, features=POLICY_FEATURES),
    )
    return load_models(directory, require_policy=True)


def bare_controller(config: ControllerConfig, models: Models, messages: list) -> tuple[float, int]:
    """The replay's ticks (one per logged command, the inputs before it) without the replay."""
    ctl = Controller(config, models, None)
    tx = ctl.codec.tx_ids
    command_id = ctl.codec.spec(COMMAND).frame_id
    t0 = messages[0].timestamp
    ticks = 0
    start = time.perf_counter()
    for m in messages:
        if m.arbitration_id == command_id:
            out = ctl.update(m.timestamp - t0)
            ctl.frames(out)
            ticks += 1
        elif m.arbitration_id not in tx:
            ctl.receive(m, m.timestamp - t0)
    return time.perf_counter() - start, ticks


def measure(log: Path, config: ControllerConfig, models: Models, runs: int, out_dir: Path) -> dict[str, Any]:
    messages = list(read_log(log))
    samples: dict[str, list[float]] = {"read_s": [], "controller_s": [], "replay_s": [], "csv_s": []}
    result = None
    ticks = 0
    for _ in range(runs):  # interleaved, so load changes hit all three alike
        t = time.perf_counter()
        n = sum(1 for _ in read_log(log))
        samples["read_s"].append(time.perf_counter() - t)
        dt, ticks = bare_controller(config, models, messages)
        samples["controller_s"].append(dt)
        t = time.perf_counter()
        result = replay_log(log, config, models)
        samples["replay_s"].append(time.perf_counter() - t)
        t = time.perf_counter()
        result.table.write_csv(out_dir / "ticks.csv")
        samples["csv_s"].append(time.perf_counter() - t)
    assert result is not None and n == len(messages)
    med = {k: statistics.median(v) for k, v in samples.items()}
    duration = result.summary["log_duration_s"]
    diff = result.diff
    return {
        "log_s": duration,
        "frames": len(messages),
        "ticks": len(result.table),
        "bare_ticks": ticks,
        "active_share": float((result.table.column("cmd_active") > 0).mean()),
        "diff_matched": None if diff is None else diff["matched"],
        "median_s": med,
        "all_s": samples,
        "replay_frames_per_s": len(messages) / med["replay_s"],
        "replay_ticks_per_s": len(result.table) / med["replay_s"],
        "replay_x_realtime": duration / med["replay_s"],
        "replay_with_csv_x_realtime": duration / (med["replay_s"] + med["csv_s"]),
        "controller_x_realtime": duration / med["controller_s"],
        "read_frames_per_s": len(messages) / med["read_s"],
        "ratio_replay_to_controller": med["replay_s"] / med["controller_s"],
        "ratio_replay_to_read_plus_controller": med["replay_s"] / (med["read_s"] + med["controller_s"]),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--log", type=Path, help="replay this log instead of recording one")
    p.add_argument("--log-s", type=float, default=20.0, help="simulated seconds of the recorded log")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--nets", nargs="+", choices=("fixture", "mlp"), default=["fixture", "mlp"])
    p.add_argument("--models", type=Path, action="append", default=[], metavar="DIR",
                   help="also measure with the networks of this folder (manifest.json), e.g. models; repeatable")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args()
    result: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform(),
                    "load_avg_1m_at_start": os.getloadavg()[0]},
        "command": " ".join(sys.argv),
    }  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        fixture_dir = sc.steady_models(d / "steady")
        log = args.log
        config = parse_config(sc.controller_raw(fixture_dir, {"interface": "virtual"}))
        if log is None:
            log = d / "steady.blf"
            t = time.perf_counter()
            config = record_log(log, fixture_dir, args.log_s)
            result["recording_wall_s"] = time.perf_counter() - t
        result["log"] = {"file": str(log) if args.log else f"<recorded {args.log_s:g} s>", "bytes": log.stat().st_size}
        for nets in args.nets:
            models = load_models(fixture_dir, require_policy=True) if nets == "fixture" else mlp_models(d / "mlp")
            result[nets] = measure(log, config, models, args.runs, d)
        for directory in args.models:
            # its own action source: the reachability argmin where the folder has no policy (models/)
            config_dir = parse_config(sc.controller_raw(directory, {"interface": "virtual"}))
            models = load_models(directory, require_policy=config_dir.models.action_source == "policy")
            result[f"models:{directory}"] = {"action_source": config_dir.models.action_source,
                                             **measure(log, config_dir, models, args.runs, d)}
            # ... and on a log these networks recorded themselves: scenario (a), ACTIVE from the
            # event on, so most ticks run V_h, the Q_h grid and the shield (the diff matches)
            own_log = d / "sudden_own.blf"
            record_log(own_log, directory, args.log_s, sc.SCENARIO_A)
            result[f"models:{directory}:own_log"] = {"action_source": config_dir.models.action_source,
                                                     **measure(own_log, config_dir, models, args.runs, d)}
        result["machine"]["load_avg_1m_at_end"] = os.getloadavg()[0]
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
