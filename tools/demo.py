"""`reachsteer demo`: the sudden obstacle, driven by the low-insight driver alone and then with
shared control, on a simulated car, with a report.

Both runs use the in-process rig (`tools.vsim.rig`): the CAN simulator (vehicle, driver model,
every ECU of the DBC, steer-by-wire) and the controller class `reachsteer run` runs, on a
private python-can virtual bus, stepping in virtual time (as fast as they compute). The same
driver (CAI 0.3, T_m 0.75 s, same noise seed) meets the same 8 x 5 m obstacle 15 m ahead at
12.5 m/s (the paper's vehicle test):

1. driver alone: the operator never arms the controller, so it only monitors: it computes V_h
   (shown in the plots) but its command stays inactive and the steer-by-wire follows the driver;
2. shared control: the operator arms it from the start.

The report folder gets summary.md (the table), summary.json (both simulator summaries in
full), the plots (overview.png: paths with the obstacle and the CARS contour, the steering
inputs with gamma, V_h over time; path/steering/vh.png separately; episodes.png with yaw,
speed and h), one tick CSV per run in the `reachsteer replay` format, and the shared-control
run's bus recording (shared_control.blf), which `reachsteer replay` reproduces.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from controller.config import ControllerConfig
from controller.loop import Controller
from controller.models import Models
from controller.recorder import BusRecorder
from controller.safety.faults import fault_bits
from tools.ticks import TickTable, fault_names
from tools.vsim.config import SimConfig, parse_sim_config
from tools.vsim.rig import InProcessRig  # the simulator: needs the [sim] extra (numba)

DEFAULT_DURATION_S = 8.0  # 2 s cruise, then the paper's 6 s after the obstacle appears
# The controller needs recovery_ticks (1 s) of healthy inputs after its start before it may act.
SCENARIO: dict[str, Any] = {"kind": "sudden_obstacle", "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "gap_m": 15.0,
                            "v0_mps": 12.5, "pre_event_s": 2.0, "mu": 0.85}  # fmt: skip
DRIVER_CAI = 0.3
DRIVER: dict[str, Any] = {"t_m_s": 0.75}
RUNS: tuple[tuple[str, str, bool], ...] = (("driver_alone", "driver alone", False), ("shared_control", "shared control", True))


@dataclass(frozen=True)
class DemoRun:
    key: str
    label: str
    summary: dict[str, Any]  # the simulator's end-of-run summary
    table: TickTable  # the controller's ticks
    trajectory: Any  # episode.Trajectory of the simulated car
    collision_xy_m: tuple[float, float] | None


def sim_config(armed: bool, duration_s: float, seed: int) -> SimConfig:
    return parse_sim_config({
        "scenario": SCENARIO, "cai": DRIVER_CAI, "driver": DRIVER, "duration_s": duration_s, "seed": seed,
        "arming": {"enabled": armed}, "stop_on_collision": True,
    })  # fmt: skip


def run_one(key: str, label: str, armed: bool, config: ControllerConfig, models: Models, *, duration_s: float,
            seed: int, record_path: Path | None, progress: bool) -> DemoRun:  # fmt: skip
    cfg = sim_config(armed, duration_s, seed)

    def make(bus: Any, clock: Any) -> Controller:
        return Controller(config, models, bus, clock=clock)

    # channel 0: the rig's virtual channel is a random name, which BLF would read as a channel number
    recorder = BusRecorder(record_path, channel=0) if record_path is not None else None
    table = TickTable()
    try:
        with InProcessRig(cfg, make, recorder=recorder) as rig, tqdm(
            total=rig.sim.n_steps + 1, desc=f"{label:>14}", unit="tick", disable=not progress, leave=True
        ) as bar:
            running = True
            while running:
                ctl = rig.controller
                drained = ctl.frames_drained
                running = rig.tick()
                table.add(ctl, rig.outputs[-1], ctl.frames_drained - drained)
                bar.update()
            result = rig.sim.result()
    finally:
        if recorder is not None:
            recorder.close()
    summary = result.summary
    if recorder is not None:
        summary["recording"] = {"file": record_path.name, "frames_written": recorder.written,
                                "frames_dropped": recorder.dropped, "error": recorder.error}  # fmt: skip
    collision = None
    if summary["outcome"]["collided"]:
        x = result.trace.x[result.trace.steps - 1]
        collision = (float(x[0]), float(x[1]))
    return DemoRun(key, label, summary, table, result.trace.trajectory(), collision)


SCENARIO_TEXT = (f"sudden {SCENARIO['obstacle_a_m']:g} x {SCENARIO['obstacle_b_m']:g} m obstacle {SCENARIO['gap_m']:g} m "
                 f"ahead at {SCENARIO['v0_mps']:g} m/s; driver CAI {DRIVER_CAI}, T_m {DRIVER['t_m_s']} s")


def is_fixture(models: Models) -> bool:
    """The service tests' analytic networks (their manifest says so), not trained ones."""
    return bool(models.manifest.vh.training.config.get("fixture"))


def models_text(models: Models) -> str:
    return f"networks {models.directory.name}/ (V_h {models.vh.sha256[:10]})" + (
        ": FIXTURE networks from the tests, not trained" if is_fixture(models) else ""
    )


def _f(v: Any, fmt: str = ".3g", unit: str = "") -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:{fmt}}{unit}"


def summary_table(runs: list[DemoRun]) -> str:
    """The comparison as a Markdown table (one column per run)."""
    rows: list[tuple[str, Callable[[dict[str, Any]], str]]] = [
        ("collision", lambda s: _f(s["outcome"]["collided"])),
        ("time of collision [s]", lambda s: _f(s["outcome"]["t_collision_s"], ".2f")),
        ("closest approach h_max (>= 0: collision)", lambda s: _f(s["outcome"]["h_max"], ".3f")),
        ("max. forward distance M.F.D. [m]", lambda s: _f(s["outcome"]["mfd_m"], ".1f")),
        ("max. lateral deviation [m]", lambda s: _f(s["outcome"]["lateral_deviation_m"], ".2f")),
        ("max. driver front-wheel angle [deg]", lambda s: _f(_deg(s["steering"]["max_abs_delta_driver_rad"]), ".1f")),
        ("max. actual front-wheel angle [deg]", lambda s: _f(_deg(s["steering"]["max_abs_delta_actual_rad"]), ".1f")),
        ("machine's steering change after the event, M.N.S.A.D.",
         lambda s: _f(s["steering"]["mnsad_after_event"], ".0%")),
        ("mean \\|δ_f − δ_d\\| after the event [deg]",
         lambda s: _f(_deg(s["steering"]["mean_abs_machine_change_after_event_rad"]), ".2f")),
        ("ticks with the machine's command engaged, after the event",
         lambda s: _f(s["controller"]["engagement_share_after_event"], ".0%")),
        ("max. gamma", lambda s: _f(s["controller"]["gamma_max"], ".2f")),
    ]  # fmt: skip
    lines = ["| | " + " | ".join(r.label for r in runs) + " |", "|---|" + "---|" * len(runs)]
    lines += [f"| {name} | " + " | ".join(get(r.summary) for r in runs) + " |" for name, get in rows]
    lines.append("| controller faults after start-up | " + " | ".join(faults_after_start(r.table) for r in runs) + " |")
    return "\n".join(lines)


def faults_after_start(table: TickTable) -> str:
    """Fault bits from the first fault-free tick on (the start-up's NO_DATA and INIT are expected)."""
    bits = table.column("fault_bits").astype(np.int64) & int(fault_bits(0xFFFF))
    healthy = np.flatnonzero(bits == 0)
    if not healthy.size:
        return "never healthy"
    seen = int(np.bitwise_or.reduce(bits[healthy[0]:])) if bits.size else 0
    return fault_names(seen).replace("|", ", ") or "none"


def _deg(rad: float | None) -> float | None:
    return None if rad is None else float(np.degrees(rad))


def write_report(out_dir: Path, runs: list[DemoRun], config: ControllerConfig, models: Models,
                 meta: dict[str, Any]) -> dict[str, Path]:  # fmt: skip
    from tools.plots import plot_episodes
    from tools.replay_plots import Run, network_vh, write_run_plots

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for r in runs:
        paths[f"{r.key}_ticks"] = r.table.write_csv(out_dir / f"{r.key}_ticks.csv")
    plot_runs = [Run.from_table(r.label, r.table, r.collision_xy_m) for r in runs]
    shared = next(i for i, r in enumerate(runs) if r.key == "shared_control")
    trigger = models.authority(config.authority).vh_activation  # calibrated to these networks
    paths.update(write_run_plots(plot_runs, out_dir, network_vh(models.vh), trigger, steering_run=shared,
                                 title=f"{SCENARIO_TEXT}\n{models_text(models)}"))  # fmt: skip
    paths["episodes"] = plot_episodes([(r.label, r.trajectory) for r in runs], out_dir / "episodes.png", title=SCENARIO_TEXT)
    table = summary_table(runs)
    authority = models.authority(config.authority)  # as the controller runs it: the calibrated thresholds
    md = [
        "# reachsteer demo: sudden obstacle, low-insight driver",
        "",
        f"{SCENARIO_TEXT}, friction {SCENARIO['mu']}, driver noise seed {meta['seed']}; up to {meta['duration_s']:g} s "
        "simulated per run (a collision ends it).",
        "",
        table,
        "",
        "M.N.S.A.D. = mean |δ_f − δ_d| / mean |δ_d| over the ticks from the event to the end of the run: δ_f the "
        "front-wheel angle the steer-by-wire was told to hold (the controller's command while it follows one, "
        "else the driver's), δ_d the driver's; 0 by construction for the driver alone (docs/vsim.md, Summary). "
        "The engaged share counts ticks with an active command, however little it changed.",
        "",
        f"Machine action: {config.models.action_source} (docs/shared_control.md); intervention while V_h > "
        f"{authority.vh_activation:g} and Q_h(x, u_d) > {authority.qh_driver_engage:g}"
        + "; gamma floored so the blend stays safe wherever u_m is" * authority.reachability_floor + ".",
        "",
        f"Networks: {models.directory} (" + ", ".join(f"{k} {v[:12]}" for k, v in models.hashes().items()) + ")"
        + (". These are the FIXTURE networks of the tests, not trained ones." if is_fixture(models) else ""),
        "",
        "![overview](overview.png)",
        "",
    ]
    paths["summary_md"] = out_dir / "summary.md"
    paths["summary_md"].write_text("\n".join(md), encoding="utf-8")
    paths["summary_json"] = out_dir / "summary.json"
    paths["summary_json"].write_text(json.dumps({
        **meta, "models": {"dir": str(models.directory), "sha256": models.hashes()},
        "controller_config": config.model_dump(mode="json", exclude={"bus"}),
        "runs": {r.key: r.summary for r in runs},
    }, indent=2, default=str) + "\n", encoding="utf-8")  # fmt: skip
    return paths


def run_demo(out_dir: str | Path, config: ControllerConfig, models: Models, *, duration_s: float = DEFAULT_DURATION_S,
             seed: int = 0, record: bool = True, progress: bool = True) -> tuple[list[DemoRun], dict[str, Path]]:  # fmt: skip
    """Both runs and the report; returns the runs and the report's files."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    runs = [
        run_one(key, label, armed, config, models, duration_s=duration_s, seed=seed, progress=progress,
                record_path=out / f"{key}.blf" if record and armed else None)  # fmt: skip
        for key, label, armed in RUNS
    ]
    meta = {"scenario": SCENARIO, "driver": {"cai": DRIVER_CAI, **DRIVER}, "seed": seed, "duration_s": duration_s,
            "simulation_wall_s": time.perf_counter() - wall0}  # fmt: skip
    return runs, write_report(out, runs, config, models, meta)
