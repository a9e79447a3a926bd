"""Recorded CAN logs -> reachability transition dataset, the way the paper trained on track data.

1. Read any format python-can's `can.LogReader` knows (.asc, .blf, .log, .csv, .mf4, .trc, ...).
2. Decode each frame with the project's DBC through `controller.can.CanCodec`
   (CRC and range checks included; rejected frames are counted, never used).
3. Resample onto a sim_dt (10 ms) grid: vehicle motion and driver input linearly (yaw unwrapped
   first), the obstacle description held from its last frame. A grid point is usable only while
   every required stream is fresh (neighbouring samples at most max_gap_s apart) and a valid
   obstacle is described (both obstacle frames valid, same obstacle_id, last ones at most
   max_obstacle_age_s old).
4. Cut the usable stretches into segments, also where the obstacle changes (id, pose or size):
   the reachability model assumes a static obstacle. Each segment is one episode: states move
   to the obstacle frame with `geometry.to_obstacle_frame`, and `transitions.build_transitions`
   applies the same decision interval and ending rules as simulated data.
5. Optional augmentation (mirror, translations by dx ~ U(translate_m)), as for simulated data.

The input u of a transition is [front-wheel angle, driver wheel torque]: the wheel angle is the
steer-by-wire's measured angle (SBW_Feedback) when the log has it - that is what steered the car,
whether the driver or the controller commanded it - else the driver's angle (DRIVER_Input).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import can
import numpy as np
import structlog
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from tqdm import tqdm

from controller.version import __version__
from controller.can import CanCodec, CanFrameError
from controller.geometry import NOMINAL_FRICTION_MU, to_obstacle_frame, wrap_angle
from training.reach.augment import AugmentedTransitions, translate_states
from training.reach.dataset import FIELDS, DatasetManifest, ShardWriter
from training.reach.strategies import Range, check_ranges
from training.reach.provenance import git_commit
from training.reach.transitions import (
    EpisodeRules,
    decision_steps,
    empty_stats,
    merge_stats,
    summarize,
)

log = structlog.get_logger(__name__)

# (message, signals) for each stream, in the column order used below.
_POSE = ("INS_Pose", ("x_m", "y_m"))
_MOTION = ("INS_Motion", ("yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps"))
_DRIVER = ("DRIVER_Input", ("delta_d_rad", "torque_d_nm"))
_SBW = ("SBW_Feedback", ("delta_f_actual_rad",))
_CENTRE = ("PERCEPTION_ObstacleCentre", ("obstacle_x_m", "obstacle_y_m", "obstacle_valid", "obstacle_id"))
_SHAPE = ("PERCEPTION_ObstacleShape", ("obstacle_yaw_rad", "obstacle_a_m", "obstacle_b_m", "obstacle_valid", "obstacle_id"))
_STREAMS = (_POSE, _MOTION, _DRIVER, _SBW, _CENTRE, _SHAPE)


class LogImportConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    dbc: Path | None = Field(None, description="DBC file; default: the project's dbc/reachsteer.dbc")
    sim_dt_s: float = Field(0.01, gt=0.0, description="resampling grid")
    decision_dt_s: float = Field(0.1, gt=0.0, description="time between x and x_next; a multiple of sim_dt_s")
    max_gap_s: float = Field(0.05, gt=0.0, description="motion/driver samples further apart split a segment")
    max_obstacle_age_s: float = Field(0.25, gt=0.0, description="obstacle description older than this is stale")
    obstacle_tolerance_m: float = Field(0.05, ge=0.0, description="obstacle moving/resizing more than this starts a new segment")
    steering_signal: Literal["auto", "sbw_actual", "driver"] = "auto"
    min_segment_s: float = Field(0.5, ge=0.0, description="shorter segments are dropped")
    rules: EpisodeRules = Field(default_factory=EpisodeRules)
    mirror: bool = True
    translations: int = Field(0, ge=0, description="shifted copies per segment")
    translate_m: Range = Field((-15.0, 15.0), description="range of the shift along the obstacle's x axis")
    seed: int = Field(0, ge=0, description="seed of the translation draws")
    friction_mu: float = Field(
        NOMINAL_FRICTION_MU, gt=0.0, le=1.5,
        description="the logged track's friction, the networks' friction input (segments are static obstacles: "
        "one that moves starts a new segment, so obstacle_vx_mps is 0)",
    )

    @model_validator(mode="after")
    def _consistent(self) -> LogImportConfig:
        decision_steps(self.decision_dt_s, self.sim_dt_s)
        check_ranges(self)
        return self

    @property
    def steps_per_decision(self) -> int:
        return decision_steps(self.decision_dt_s, self.sim_dt_s)


@dataclass
class LogStreams:
    """Decoded samples per message: times [n] and values [n, k] in the _STREAMS column order."""

    times: dict[str, NDArray[np.float64]]
    values: dict[str, NDArray[np.float64]]
    frames_used: int
    frames_rejected: int
    frames_ignored: int  # IDs the DBC does not define, or messages not needed here


def read_log(path: Path | str, codec: CanCodec) -> LogStreams:
    """Decode every frame of a log; frames failing the codec's checks are counted and skipped."""
    wanted = {name: sigs for name, sigs in _STREAMS}
    times: dict[str, list[float]] = {name: [] for name in wanted}
    values: dict[str, list[list[float]]] = {name: [] for name in wanted}
    used = rejected = ignored = 0
    with can.LogReader(str(path)) as reader:
        for msg in reader:
            spec = codec.lookup(msg.arbitration_id)
            if spec is None or spec.name not in wanted or msg.is_error_frame:
                ignored += 1
                continue
            try:
                frame = codec.decode(msg)
            except CanFrameError:
                rejected += 1
                continue
            times[frame.name].append(float(msg.timestamp))
            values[frame.name].append([float(frame.values[s]) for s in wanted[frame.name]])
            used += 1
    out_t: dict[str, NDArray[np.float64]] = {}
    out_v: dict[str, NDArray[np.float64]] = {}
    for name, sigs in wanted.items():
        t = np.asarray(times[name], dtype=np.float64)
        v = np.asarray(values[name], dtype=np.float64).reshape(len(t), len(sigs))
        order = np.argsort(t, kind="stable")  # logs from several channels may interleave
        out_t[name], out_v[name] = t[order], v[order]
    return LogStreams(out_t, out_v, used, rejected, ignored)


def _interp(
    t_grid: NDArray[np.float64], t: NDArray[np.float64], v: NDArray[np.float64], max_gap_s: float, edge_s: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Linear interpolation per column, and whether each grid point is covered.

    Covered: the bracketing samples are at most max_gap_s apart, or (at the start or end of a
    stretch of data) a sample lies within edge_s of the grid point; that sample's value is used.
    """
    if len(t) == 0:
        return np.full((len(t_grid), v.shape[1]), np.nan), np.zeros(len(t_grid), dtype=bool)
    out = np.column_stack([np.interp(t_grid, t, v[:, j]) for j in range(v.shape[1])])
    n = len(t)
    hi = np.minimum(np.searchsorted(t, t_grid, side="left"), n - 1)  # first sample at or after
    lo = np.maximum(np.searchsorted(t, t_grid, side="right") - 1, 0)  # last sample at or before
    bracketed = (t[lo] <= t_grid) & (t[hi] >= t_grid) & (t[hi] - t[lo] <= max_gap_s)
    near = np.where(np.abs(t[hi] - t_grid) < np.abs(t_grid - t[lo]), hi, lo)
    at_edge = ~bracketed & (np.abs(t[near] - t_grid) <= edge_s)
    out[at_edge] = v[near[at_edge]]
    return out, bracketed | at_edge


def _hold(t_grid: NDArray[np.float64], t: NDArray[np.float64], v: NDArray[np.float64], max_age_s: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Last sample at or before each grid time, and whether it is at most max_age_s old."""
    if len(t) == 0:
        return np.full((len(t_grid), v.shape[1]), np.nan), np.zeros(len(t_grid), dtype=bool)
    i = np.searchsorted(t, t_grid, side="right") - 1
    ok = i >= 0
    i = np.maximum(i, 0)
    return v[i], ok & (t_grid - t[i] <= max_age_s)


@dataclass
class Segment:
    """One usable stretch of a log on the sim_dt grid."""

    t_s: NDArray[np.float64]  # [T+1]
    states: NDArray[np.float64]  # [T+1, 6] obstacle frame
    inputs: NDArray[np.float64]  # [T, 2], input applied from grid point i to i+1
    a_m: float
    b_m: float
    obstacle_id: int


def segments(streams: LogStreams, cfg: LogImportConfig) -> tuple[list[Segment], str]:
    """Resample and cut a decoded log; also returns the steering signal used."""
    steering = cfg.steering_signal
    if steering == "auto":
        steering = "sbw_actual" if len(streams.times[_SBW[0]]) else "driver"
    required = [_POSE[0], _MOTION[0], _DRIVER[0]] + ([_SBW[0]] if steering == "sbw_actual" else [])
    missing = [n for n in required if not len(streams.times[n])]
    if missing:
        log.warning("can_log_missing_messages", missing=missing)
        return [], steering
    # The grid is anchored on the INS_Pose frames, so a periodic pose stream is sampled, not interpolated.
    t_pose = streams.times[_POSE[0]]
    t_grid = t_pose[0] + cfg.sim_dt_s * np.arange(int(np.floor((t_pose[-1] - t_pose[0]) / cfg.sim_dt_s + 1e-6)) + 1)

    edge = 0.25 * cfg.sim_dt_s
    pose, ok = _interp(t_grid, streams.times[_POSE[0]], streams.values[_POSE[0]], cfg.max_gap_s, edge)
    mt, mv = streams.times[_MOTION[0]], streams.values[_MOTION[0]].copy()
    mv[:, 0] = np.unwrap(mv[:, 0])
    motion, ok_m = _interp(t_grid, mt, mv, cfg.max_gap_s, edge)
    driver, ok_d = _interp(t_grid, streams.times[_DRIVER[0]], streams.values[_DRIVER[0]], cfg.max_gap_s, edge)
    ok &= ok_m & ok_d
    delta = driver[:, 0]
    if steering == "sbw_actual":
        sbw, ok_s = _interp(t_grid, streams.times[_SBW[0]], streams.values[_SBW[0]], cfg.max_gap_s, edge)
        ok &= ok_s
        delta = sbw[:, 0]
    centre, ok_c = _hold(t_grid, streams.times[_CENTRE[0]], streams.values[_CENTRE[0]], cfg.max_obstacle_age_s)
    shape, ok_sh = _hold(t_grid, streams.times[_SHAPE[0]], streams.values[_SHAPE[0]], cfg.max_obstacle_age_s)
    ok &= ok_c & ok_sh
    ok &= (centre[:, 2] == 1) & (shape[:, 3] == 1) & (centre[:, 3] == shape[:, 4]) & (shape[:, 2] > 0) & (shape[:, 1] > 0)

    # Obstacle description per grid point: [X0, Y0, yaw, a, b, id]; a change starts a new segment.
    obst = np.column_stack([centre[:, :2], shape[:, :3], centre[:, 3]])
    change = np.zeros(len(t_grid), dtype=bool)
    if len(t_grid) > 1:
        d = np.abs(np.diff(obst, axis=0))
        d[:, 2] = np.abs(wrap_angle(np.diff(obst[:, 2])))
        change[1:] = (d[:, :5] > cfg.obstacle_tolerance_m).any(axis=1) | (d[:, 5] != 0)
    # Starts of runs: usable and (previous unusable or obstacle changed).
    prev_ok = np.concatenate([[False], ok[:-1]])
    run_start = ok & (~prev_ok | change)
    run_id = np.cumsum(run_start)
    state = np.column_stack([pose, motion[:, 0], motion[:, 1:4]])
    out: list[Segment] = []
    min_points = int(round(cfg.min_segment_s / cfg.sim_dt_s)) + 1
    for r in range(1, int(run_id.max(initial=0)) + 1):
        idx = np.flatnonzero(ok & (run_id == r))
        if len(idx) < max(min_points, cfg.steps_per_decision + 1):
            continue
        o = obst[idx[0]]
        rel = to_obstacle_frame(state[idx], o[:2], o[2])
        inputs = np.column_stack([delta[idx[:-1]], driver[idx[:-1], 1]])
        out.append(Segment(t_grid[idx], rel, inputs, float(o[3]), float(o[4]), int(o[5])))
    return out, steering


def segment_transitions(
    segs: Sequence[Segment], cfg: LogImportConfig, rng: np.random.Generator
) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """All transitions of some segments (with augmentation) and their statistics."""
    if not segs:
        return {k: np.empty((0,) + (() if w is None else (w,)), dtype=dt) for k, (dt, w) in FIELDS.items()}, empty_stats()
    n_max = max(len(s.inputs) for s in segs)
    states = np.stack([np.concatenate([s.states, np.repeat(s.states[-1:], n_max - len(s.inputs), axis=0)]) for s in segs])
    inputs = np.stack([np.concatenate([s.inputs, np.zeros((n_max - len(s.inputs), 2))]) for s in segs])
    n_steps = np.array([len(s.inputs) for s in segs], dtype=np.int64)
    a = np.array([s.a_m for s in segs])
    b = np.array([s.b_m for s in segs])
    out = AugmentedTransitions(inputs, a, b, cfg.steps_per_decision, cfg.rules, empty_stats(), mirror=cfg.mirror,
                               friction_mu=np.full(len(segs), cfg.friction_mu), n_steps=n_steps)  # fmt: skip
    out.add("original", states)
    for _ in range(cfg.translations):
        out.add("translated", translate_states(states, rng.uniform(*cfg.translate_m, size=len(segs))))
    return out.merged(), out.stats


def import_logs(
    paths: Iterable[Path | str],
    out: Path | str,
    cfg: LogImportConfig | None = None,
    shard_size: int = 1_000_000,
    overwrite: bool = False,
    progress: bool = True,
) -> DatasetManifest:
    """Build a dataset in `out` from CAN logs; returns its manifest."""
    cfg = cfg or LogImportConfig()
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"CAN log {p} does not exist")
    codec = CanCodec(cfg.dbc)
    rng = np.random.default_rng(cfg.seed)
    writer = ShardWriter(out, decision_dt_s=cfg.decision_dt_s, shard_size=shard_size, overwrite=overwrite)
    totals = empty_stats()
    per_log: list[dict[str, Any]] = []
    for path in tqdm(paths, unit="log", desc="CAN logs", disable=not progress):
        streams = read_log(path, codec)
        segs, steering = segments(streams, cfg)
        batch, stats = segment_transitions(segs, cfg, rng)
        writer.append(batch)
        merge_stats(totals, stats)
        per_log.append(
            {
                "log": path.name,
                "frames_used": streams.frames_used,
                "frames_rejected": streams.frames_rejected,
                "frames_ignored": streams.frames_ignored,
                "segments": len(segs),
                "steering_signal": steering,
                "transitions": int(len(batch["h"])),
            }
        )
        log.info("can_log_imported", **per_log[-1])
    recipe = {
        "generator": "training.reach.canlog",
        "reachsteer_version": __version__,
        **git_commit(),
        "config": cfg.model_dump(mode="json"),
        "dbc": str(codec.dbc_path),
        "logs": [str(p) for p in paths],
        "u_definition": "mean over the interval of [front-wheel angle (see steering_signal), driver wheel torque]",
    }
    return writer.close(recipe=recipe, stats=summarize(totals, logs=per_log))
