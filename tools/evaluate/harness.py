"""Run cases: the driver alone and shared control (one run per action source) on the in-process
rig (`tools.vsim.rig.InProcessRig`: the CAN simulator and the `Controller` class that
`reachsteer run` runs, on a virtual bus in virtual time), in parallel over processes.

Common random numbers: both arms of a case use the same driver noise seed, scenario and
vehicle, so a difference between them is the controller's. The driver-alone arm runs without
a controller process at all: an unarmed controller only monitors (its command is inactive,
the steer-by-wire follows the driver), so the car does exactly the same.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tools.evaluate.cases import Case

DRIVER_ALONE = "driver_alone"


class HarnessConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    duration_s: float = Field(8.0, gt=2.0, le=60.0, description="simulated seconds per run (the event is at 2 s)")
    action_sources: tuple[str, ...] = Field(("filter",), min_length=1)
    workers: int = Field(2, ge=1, le=64)
    controller_config: Path | None = Field(None, description="controller TOML; default: the defaults")
    models_dir: Path | None = None
    oracle: bool = Field(True, description="flag cases unavoidable at detection (tools.evaluate.oracle)")


# -- one case ----------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_worker(cfg: HarnessConfig) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from tools.controller_setup import load_controller
    from tools.replay_plots import network_vh

    config, models = load_controller(cfg.controller_config, cfg.models_dir)
    _WORKER.update(cfg=cfg, config=config, models=models, vh=network_vh(models.vh))


def controller_config_for(config: Any, source: str) -> Any:
    return config.model_copy(update={"models": config.models.model_copy(update={"action_source": source})})


def run_arm(case: Case, source: str, config: Any, models: Any, duration_s: float) -> Any:
    """One run; returns the simulator's SimResult (summary and trace)."""
    from controller.loop import Controller
    from tools.vsim.rig import InProcessRig

    armed = source != DRIVER_ALONE
    factory = None
    if armed:
        cc = controller_config_for(config, source)

        def factory(bus: Any, clock: Any) -> Controller:
            return Controller(cc, models, bus, clock=clock)

    with InProcessRig(case.sim_config(armed, duration_s), factory) as rig:
        return rig.run()


def arm_metrics(result: Any, vh_fn: Any, friction_mu: float) -> dict[str, Any]:
    """Per-arm numbers of a run (docs/shared_control.md, Metrics); friction_mu: the case's, the
    networks' friction input (as the simulated ESC sends it)."""
    from controller.geometry import vh_features
    from tools.vsim.summary import event_window

    s, tr = result.summary, result.trace
    o = s["outcome"]
    t_event = o["t_event_s"]
    after = event_window(tr.t_s, o)  # the summary's own window: the event to the end or the collision
    delta_d = tr.u_d[:, 0]
    delta_f = np.where(tr.following, tr.delta_cmd_rad, delta_d)
    # paper-style M.N.S.A.D.: per engaged tick |d_f - d_d| / (|d_f| + |d_d|), in [0, 1], averaged
    eng = after & tr.following
    denom = np.abs(delta_f[eng]) + np.abs(delta_d[eng])
    ok = denom > 1e-6
    mnsad_paper = float(np.mean(np.abs(delta_f[eng][ok] - delta_d[eng][ok]) / denom[ok])) if ok.any() else 0.0
    # CARS entries: rising edges of V_h > 0 of the shipped network along the car's own path
    # the obstacle's ground speed along its (lane-aligned) major axis, from its recorded track
    obstacle_vx = np.gradient(tr.obstacle_xy_m[:, 0], tr.t_s) if tr.steps > 1 else np.zeros(tr.steps)
    feats = vh_features(tr.x, tr.obstacle_xy_m, np.zeros(tr.steps), tr.obstacle_a_m, tr.obstacle_b_m,
                        obstacle_vx_mps=obstacle_vx, friction_mu=friction_mu)
    vh = vh_fn(feats[after]) if after.any() else np.zeros(0)
    inside = vh > 0.0
    entries = int(np.count_nonzero(inside[1:] & ~inside[:-1]) + (inside[0] if inside.size else 0))
    c = s["controller"]
    return {
        "collided": bool(o["collided"]), "t_collision_s": o["t_collision_s"], "h_max": o["h_max"],
        "mfd_m": o["mfd_m"], "lateral_deviation_m": o["lateral_deviation_m"], "t_event_s": t_event,
        "mnsad": s["steering"]["mnsad_after_event"], "mnsad_paper": mnsad_paper,
        "mean_abs_change_rad": s["steering"]["mean_abs_machine_change_after_event_rad"],
        "engaged_ticks": int(np.count_nonzero(tr.following)),
        "engagement_share_after_event": c["engagement_share_after_event"] if c["seen"] else 0.0,
        "gamma_mean_engaged": c["gamma_mean_while_following"],
        "cars_entries": entries, "vh_max": float(vh.max()) if vh.size else None,
        "fault_bits": c["fault_bits_seen"],
    }  # fmt: skip


def evaluate_case(case: Case, *, limits: Any | None = None) -> dict[str, Any]:
    """Every arm of one case, in this process (the worker's models and config)."""
    import time

    cpu0 = time.process_time()
    cfg: HarnessConfig = _WORKER["cfg"]
    config, models, vh = _WORKER["config"], _WORKER["models"], _WORKER["vh"]
    row: dict[str, Any] = {"case": case.model_dump(), "factors": case.factors(), "danger": case.danger}
    if cfg.oracle:
        from tools.evaluate.oracle import avoidable_at_detection

        row["avoidable"] = avoidable_at_detection(case, limits or config.safety.limits.build())
    else:
        row["avoidable"] = None
    arms: dict[str, Any] = {}
    for source in (DRIVER_ALONE, *cfg.action_sources):
        arms[source] = arm_metrics(run_arm(case, source, config, models, cfg.duration_s), vh, case.mu)
    row["arms"] = arms
    row["cpu_s"] = time.process_time() - cpu0  # the worker's own CPU time (a forkserver pool's is not our child's)
    return row


def _evaluate_one(case: Case) -> dict[str, Any]:
    return evaluate_case(case)


# -- many cases --------------------------------------------------------------------------------


def run_cases(cases: list[Case], cfg: HarnessConfig, *, progress: bool = True) -> Iterator[dict[str, Any]]:
    """Rows in case order; `workers` processes (1: this process)."""
    from tqdm import tqdm

    bar = tqdm(total=len(cases), desc="cases", unit="case", disable=not progress, smoothing=0.1)
    rows: dict[int, dict[str, Any]] = {}
    try:
        if cfg.workers == 1:
            _init_worker(cfg)
            results: Iterable[dict[str, Any]] = map(_evaluate_one, cases)
            for r in results:
                rows[r["case"]["case_id"]] = r
                bar.update()
        else:
            import multiprocessing as mp

            ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg,)) as pool:
                chunk = max(1, min(8, len(cases) // (4 * cfg.workers)))
                for r in pool.imap_unordered(_evaluate_one, cases, chunksize=chunk):
                    rows[r["case"]["case_id"]] = r
                    bar.update()
                pool.close()
                pool.join()  # joined, not terminated: the workers' CPU time then counts in os.times()
    finally:
        bar.close()
    for c in cases:
        yield rows[c.case_id]


def made_worse(row: dict[str, Any], source: str) -> bool:
    """The driver alone avoids the obstacle and shared control does not."""
    return (not row["arms"][DRIVER_ALONE]["collided"]) and row["arms"][source]["collided"]


def finite(x: Any) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)
