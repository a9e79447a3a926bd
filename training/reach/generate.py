"""Simulated collision-avoidance episodes -> reachability transition dataset.

The simulation runs in the obstacle frame (ellipse centre at the origin, major axis along x,
road along x as well up to the initial yaw), so the vehicle state *is* the obstacle-frame state.
A batch of episodes is stepped together through the vehicle kernel at sim_dt (10 ms), through
collisions, until every shifted copy of an episode has ended (or the horizon);
`transitions.build_transitions` then cuts each copy at its own end (docs/dataset.md). Simulating
past a collision is what makes translation augmentation possible: a copy of the trajectory
shifted along x meets the obstacle elsewhere, or not at all.

Determinism: batch i draws everything from SeedSequence(seed, spawn_key=(i,)), and batches are
written in order, so the dataset's bytes depend on the config (seed included) only, not on the
number of worker processes.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import math
import multiprocessing
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from tqdm import tqdm

from controller.version import __version__
from training.reach.augment import AugmentedTransitions, translate_states
from training.reach.dataset import DatasetManifest, ShardWriter
from training.reach.provenance import git_commit
from training.reach.strategies import (
    SCRIPTED,
    Range,
    ScriptedDriver,
    ScriptedRanges,
    check_ranges,
    sample_plan,
)
from training.reach.transitions import (
    OUTCOMES,
    EndTracker,
    EpisodeRules,
    decision_steps,
    empty_stats,
    merge_stats,
    summarize,
)
from training.sim.driver import ROBUSTNESS_RANGES, DriverModel, DriverParams, Obstacle
from training.sim.vehicle import VehicleParams, step
from training.sim.vh_proxy import GeometricVh

log = structlog.get_logger(__name__)

STRATEGIES: tuple[str, ...] = (*SCRIPTED, "driver")


class InitialRanges(BaseModel):
    """Uniform ranges of the initial conditions (obstacle frame)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    speed_mps: Range = (8.0, 16.0)
    friction: Range = Field(
        (0.7, 0.95), description="tire-road mu, per episode (Table II's 0.75-0.9 and a margin; a network input)"
    )
    lateral_offset_m: Range = Field((-7.0, 7.0), description="initial y_rel of the CG")
    yaw_rad: Range = (-0.15, 0.15)
    vy_mps: Range = (-0.2, 0.2)
    yaw_rate_radps: Range = (-0.05, 0.05)
    start_time_gap_s: Range = Field(
        (0.2, 4.0), description="initial distance from the CG to the ellipse's near tip, over the initial speed"
    )

    @model_validator(mode="after")
    def _ordered(self) -> InitialRanges:
        check_ranges(self)
        if self.speed_mps[0] <= 0.0 or self.start_time_gap_s[0] < 0.0:
            raise ValueError("speed_mps must be > 0 and start_time_gap_s >= 0")
        return self


class ObstacleRanges(BaseModel):
    """Ellipse semi-axes: a ~ U(a_m), b ~ U(b_m[0], min(b_m[1], a)); held-out sizes never drawn."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    a_m: Range = (4.0, 10.0)
    b_m: Range = (2.5, 6.0)
    held_out: list[tuple[float, float]] = Field(
        default_factory=lambda: [(6.5, 4.5)], description="(a, b) kept out of training for validation"
    )
    held_out_margin_m: float = Field(0.25, ge=0.0, description="no drawn size within this of a held-out one (both axes)")

    @model_validator(mode="after")
    def _ordered(self) -> ObstacleRanges:
        check_ranges(self)
        if self.b_m[0] <= 0.0 or self.b_m[0] > self.a_m[1]:
            raise ValueError("b_m must start above 0 and not above a_m's upper bound")
        return self


class LeadRanges(BaseModel):
    """Moving obstacles: a lead car ahead on the obstacle's major axis (its heading), which
    cruises, or brakes at a constant deceleration up to the friction limit until it stands.
    Its velocity over the ground is the networks' obstacle_vx_mps (never negative)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind_weights: dict[str, float] = Field(
        default_factory=lambda: {"static": 0.5, "cruise": 0.2, "brake": 0.3},
        description="static obstacle, lead cruising, lead braking",
    )
    speed_ratio: Range = Field((0.2, 1.1), description="lead's initial speed over the car's")
    extra_gap_m: Range = Field(
        (1.0, 25.0), description="moving: near tip ahead of the CG = closing speed x start_time_gap + this"
    )
    brake_onset_s: Range = Field((0.0, 3.0), description="when a braking lead starts to brake")
    brake_decel_frac: Range = Field((0.3, 1.0), description="its deceleration over mu g")

    @model_validator(mode="after")
    def _valid(self) -> LeadRanges:
        check_ranges(self)
        unknown = set(self.kind_weights) - set(LEAD_KINDS)
        w = list(self.kind_weights.values())
        if unknown or any(not math.isfinite(x) or x < 0.0 for x in w) or sum(w) <= 0.0:
            raise ValueError(f"kind_weights: kinds among {list(LEAD_KINDS)}, finite, >= 0, not all zero")
        return self


LEAD_KINDS: tuple[str, ...] = ("static", "cruise", "brake")


class AugmentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    mirror: bool = Field(True, description="add the mirror image of every episode")
    translations: int = Field(2, ge=0, description="shifted copies per episode (new start gap drawn as for originals)")


class DriverRanges(BaseModel):
    """The driver-model strategy (training/sim/driver.py, paper eqs 13-20) with random drivers.

    `params` are uniform ranges of DriverParams fields (default: driver.ROBUSTNESS_RANGES, T_m up
    to 0.75 s); the driver perceives the obstacle once the CG is `perception_gap_m` or less before
    its near tip (along the obstacle's x) and then avoids it with insight CAI ~ U(cai); the
    preferred side is left or right 50/50. V_h inside the driver model is the geometric proxy
    (`vh_proxy.GeometricVh`, each episode's friction) until a learned network is plugged in.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    params: dict[str, Range] = Field(default_factory=lambda: dict(ROBUSTNESS_RANGES))
    cai: Range = Field((0.2, 0.9), description="collision-avoidance insight (paper V.A: U(0.2, 0.9))")
    perception_gap_m: Range = Field((5.0, 40.0), description="CG to near tip when the obstacle is perceived")

    @model_validator(mode="after")
    def _valid(self) -> DriverRanges:
        check_ranges(self)
        unknown = set(self.params) - set(DriverParams.model_fields)
        if unknown:
            raise ValueError(f"params: unknown DriverParams fields {sorted(unknown)}")
        for name, (lo, hi) in self.params.items():
            if not lo <= hi:
                raise ValueError(f"params.{name}: lower bound {lo} exceeds upper bound {hi}")
            DriverParams(**{name: lo})  # the driver model's own limits name the field
            DriverParams(**{name: hi})
        if not (0.0 <= self.cai[0] and self.cai[1] <= 1.0):
            raise ValueError("cai must lie in [0, 1]")
        return self


class GenerateConfig(BaseModel):
    """Everything that determines a generated dataset (recorded in the manifest's recipe)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    episodes: int = Field(1000, ge=1, description="simulated (original) episodes")
    seed: int = Field(0, ge=0)
    batch_size: int = Field(1024, ge=1, description="episodes per call of the vehicle kernel")
    sim_dt_s: float = Field(0.01, gt=0.0)
    decision_dt_s: float = Field(0.1, gt=0.0, description="time between x and x_next; a multiple of sim_dt_s")
    horizon_s: float = Field(7.0, gt=0.0, description="time limit of an episode")
    initial: InitialRanges = Field(default_factory=InitialRanges)
    obstacle: ObstacleRanges = Field(default_factory=ObstacleRanges)
    lead: LeadRanges = Field(default_factory=LeadRanges)
    strategy_weights: dict[str, float] = Field(
        default_factory=lambda: {"nothing": 0.06, "swerve": 0.38, "brake": 0.12, "brake_steer": 0.24, "driver": 0.20}
    )
    scripted: ScriptedRanges = Field(default_factory=ScriptedRanges)
    driver: DriverRanges = Field(default_factory=DriverRanges)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    rules: EpisodeRules = Field(default_factory=EpisodeRules)

    @model_validator(mode="after")
    def _consistent(self) -> GenerateConfig:
        decision_steps(self.decision_dt_s, self.sim_dt_s)
        if self.horizon_s < self.decision_dt_s:
            raise ValueError("horizon_s must cover at least one decision interval")
        unknown = set(self.strategy_weights) - set(STRATEGIES)
        if unknown:
            raise ValueError(f"strategy_weights: unknown strategies {sorted(unknown)}; known: {list(STRATEGIES)}")
        w = list(self.strategy_weights.values())
        if any(not math.isfinite(x) or x < 0.0 for x in w) or sum(w) <= 0.0:
            raise ValueError("strategy_weights must be finite, >= 0 and not all zero")
        return self

    @property
    def steps_per_decision(self) -> int:
        return decision_steps(self.decision_dt_s, self.sim_dt_s)

    @property
    def fine_steps(self) -> int:
        return self.steps_per_decision * int(self.horizon_s / self.decision_dt_s + 1e-9)

    @property
    def n_batches(self) -> int:
        return -(-self.episodes // self.batch_size)


@dataclasses.dataclass(frozen=True)
class EpisodeBatch:
    """Sampled episode set-up, arrays [E]."""

    strategy: NDArray[np.str_]
    x0: NDArray[np.float64]  # [E, 6] obstacle-frame initial state
    friction: NDArray[np.float64]
    a_m: NDArray[np.float64]
    b_m: NDArray[np.float64]
    lead_v0_mps: NDArray[np.float64]  # 0 for a static obstacle
    lead_brake_s: NDArray[np.float64]  # onset of braking (inf: never)
    lead_decel_mps2: NDArray[np.float64]

    def obstacle_track(self, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(position along its x axis since t = 0 [E, T], velocity [E, T]) at the times t_s[T]."""
        t = np.asarray(t_s)[None, :]
        v0, tb, d = self.lead_v0_mps[:, None], self.lead_brake_s[:, None], self.lead_decel_mps2[:, None]
        t_brake = np.minimum(t, tb)
        tau = np.clip(t - tb, 0.0, np.where(d > 0.0, v0 / np.maximum(d, 1e-9), 0.0))  # braking time until it stands
        return v0 * t_brake + v0 * tau - 0.5 * d * tau**2, np.maximum(v0 - d * tau, 0.0)


def sample_obstacles(rng: np.random.Generator, n: int, cfg: ObstacleRanges) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = np.empty(n)
    b = np.empty(n)
    todo = np.arange(n)
    while len(todo):
        a[todo] = rng.uniform(*cfg.a_m, size=len(todo))
        b[todo] = rng.uniform(cfg.b_m[0], np.minimum(cfg.b_m[1], a[todo]))
        held = np.zeros(len(todo), dtype=bool)
        for ha, hb in cfg.held_out:
            held |= (np.abs(a[todo] - ha) <= cfg.held_out_margin_m) & (np.abs(b[todo] - hb) <= cfg.held_out_margin_m)
        todo = todo[held]
    return a, b


def start_x_m(rng: np.random.Generator, speed_mps: NDArray[np.float64], a_m: NDArray[np.float64], cfg: InitialRanges,
              lead_v0_mps: NDArray[np.float64], lead: LeadRanges) -> NDArray[np.float64]:
    """Initial x_rel: the near tip of the ellipse lies closing speed * time_gap ahead of the CG,
    plus, for a moving obstacle, an extra gap (a lead at the car's speed is met only if it brakes)."""
    closing = np.maximum(speed_mps - lead_v0_mps, 0.0)
    extra = np.where(lead_v0_mps > 0.0, rng.uniform(*lead.extra_gap_m, size=len(a_m)), 0.0)
    return -(a_m + closing * rng.uniform(*cfg.start_time_gap_s, size=len(a_m)) + extra)


def sample_episodes(rng: np.random.Generator, n: int, cfg: GenerateConfig) -> EpisodeBatch:
    names = list(cfg.strategy_weights)
    p = np.array([cfg.strategy_weights[k] for k in names])
    strategy = np.array(names)[rng.choice(len(names), size=n, p=p / p.sum())]
    a, b = sample_obstacles(rng, n, cfg.obstacle)
    ini = cfg.initial
    speed = rng.uniform(*ini.speed_mps, size=n)
    friction = rng.uniform(*ini.friction, size=n)
    kinds = list(cfg.lead.kind_weights)
    kw = np.array([cfg.lead.kind_weights[k] for k in kinds])
    kind = np.array(kinds)[rng.choice(len(kinds), size=n, p=kw / kw.sum())]
    v0 = np.where(kind == "static", 0.0, speed * rng.uniform(*cfg.lead.speed_ratio, size=n))
    brake_s = np.where(kind == "brake", rng.uniform(*cfg.lead.brake_onset_s, size=n), np.inf)
    decel = np.where(kind == "brake", rng.uniform(*cfg.lead.brake_decel_frac, size=n) * friction * 9.81, 0.0)
    x0 = np.stack(
        [
            start_x_m(rng, speed, a, ini, v0, cfg.lead),
            rng.uniform(*ini.lateral_offset_m, size=n),
            rng.uniform(*ini.yaw_rad, size=n),
            speed,
            rng.uniform(*ini.vy_mps, size=n),
            rng.uniform(*ini.yaw_rate_radps, size=n),
        ],
        axis=-1,
    )
    return EpisodeBatch(strategy, x0, friction, a, b, v0, brake_s, decel)


Policy = Callable[[float, NDArray[np.float64], NDArray[np.bool_]], NDArray[np.float64]]


def simulate(
    x0: NDArray[np.float64],
    friction: NDArray[np.float64],
    policy: Policy,
    params: VehicleParams,
    sim_dt_s: float,
    n_fine: int,
    tracker: EndTracker | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Step all episodes together: policy(t_s, x[E, 6], active[E]) -> u[E, 2] held for sim_dt_s.

    Returns states[E, n_fine + 1, 6] and the applied inputs[E, n_fine, 2], clipped to the
    vehicle's steering and torque limits so that the recorded input is the one that acted.
    With a tracker, episodes that have ended in all their copies are no longer stepped (their
    state is held; no transition reads it) and the loop stops when none is left.
    """
    n = len(x0)
    states = np.empty((n, n_fine + 1, 6))
    inputs = np.zeros((n, n_fine, 2))
    lo = np.array([-params.max_steer_rad, -params.max_brake_torque_nm])
    hi = np.array([params.max_steer_rad, params.max_drive_torque_nm])
    friction = np.asarray(friction, dtype=np.float64)
    x = np.asarray(x0, dtype=np.float64)
    states[:, 0] = x
    active = np.ones(n, dtype=bool)
    for i in range(n_fine):
        if tracker is not None:
            active = ~tracker.update(i, x)
            if not active.any():
                states[:, i + 1 :] = x[:, None]
                break
        u = np.clip(policy(i * sim_dt_s, x, active), lo, hi)
        inputs[:, i] = u
        if active.all():
            x = step(x, u, params, sim_dt_s, friction)
        else:
            x = x.copy()
            x[active] = step(x[active], u[active], params, sim_dt_s, friction[active])
        states[:, i + 1] = x
    return states, inputs


def full_brake_torque_nm(params: VehicleParams) -> float:
    """Torque that decelerates the car at 1 g: the scale of the brake_fraction range."""
    return params.mass_kg * params.gravity_mps2 * params.wheel_radius_m


def _driver_policy(
    rng: np.random.Generator, episodes: EpisodeBatch, idx: NDArray[np.int64], cfg: GenerateConfig, params: VehicleParams,
    track: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> Callable[[int, NDArray[np.float64]], NDArray[np.float64]]:
    """Driver-model inputs for the episodes `idx` of the batch: f(fine step i, x_all[E, 6]) -> u[len(idx), 2]."""
    n = len(idx)
    ranges = cfg.driver
    draws = {k: rng.uniform(lo, hi, size=n) for k, (lo, hi) in ranges.params.items()}
    side = np.where(rng.random(n) < 0.5, "left", "right")
    drivers = [DriverParams(**{k: float(v[i]) for k, v in draws.items()}, preferred_side=side[i]) for i in range(n)]
    cai = rng.uniform(*ranges.cai, size=n)
    gap = rng.uniform(*ranges.perception_gap_m, size=n)
    seeds = rng.integers(0, 2**62, size=n)
    a, b = episodes.a_m[idx], episodes.b_m[idx]
    pos, vel = track[0][idx], track[1][idx]
    # Braking torque capped like the scripted brakes: beyond about m g r the ABS adds nothing.
    torque_limits = (-cfg.scripted.brake_fraction[1] * full_brake_torque_nm(params), params.max_drive_torque_nm)
    model = DriverModel(drivers, n, cfg.sim_dt_s, GeometricVh(mu=episodes.friction[idx]), seeds, torque_limits,
                        episodes.friction[idx])
    model.reset(episodes.x0[idx], episodes.x0[idx, 3])
    perceived = np.zeros(n, dtype=bool)

    def act(i: int, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Steps every driver (the model has no per-car skip); the caller skips when none is active."""
        xs = x[idx]
        obstacle = Obstacle(np.column_stack([pos[:, i], np.zeros(n)]), np.zeros(n), a, b, vel[:, i])
        perceived[:] |= pos[:, i] - xs[:, 0] - a <= gap
        return model.step(xs, obstacle, perceived, cai).u_d

    return act


def _mixed_policy(
    rng: np.random.Generator, episodes: EpisodeBatch, cfg: GenerateConfig, params: VehicleParams,
    track: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> Policy:
    """One policy for the batch: scripted plans everywhere, driver-model inputs where drawn."""
    plan = sample_plan(rng, np.where(episodes.strategy == "driver", "nothing", episodes.strategy), cfg.scripted, full_brake_torque_nm(params))
    scripted = ScriptedDriver(plan)
    idx = np.flatnonzero(episodes.strategy == "driver")
    driver = _driver_policy(rng, episodes, idx, cfg, params, track) if len(idx) else None

    def policy(t_s: float, x: NDArray[np.float64], active: NDArray[np.bool_]) -> NDArray[np.float64]:
        u = scripted.action(t_s, cfg.sim_dt_s)
        if driver is not None and active[idx].any():
            u[idx] = driver(round(t_s / cfg.sim_dt_s), x)
        return u

    return policy


def generate_batch(cfg: GenerateConfig, index: int, params: VehicleParams | None = None) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Transitions and statistics of batch `index` (episodes index*batch_size ...), deterministic."""
    params = params or VehicleParams()
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(index,)))
    n = min(cfg.batch_size, cfg.episodes - index * cfg.batch_size)
    episodes = sample_episodes(rng, n, cfg)
    # The simulation runs in the obstacle's frame at t = 0; a lead car moves along its x axis.
    track = episodes.obstacle_track(np.arange(cfg.fine_steps + 1) * cfg.sim_dt_s)
    policy = _mixed_policy(rng, episodes, cfg, params, track)
    spd = cfg.steps_per_decision
    # Shifted copies redraw the start gap as originals do; drawn first so that the simulation
    # can stop each episode once every copy of it has ended.
    shifts = np.column_stack(
        [np.zeros(n)]
        + [start_x_m(rng, episodes.x0[:, 3], episodes.a_m, cfg.initial, episodes.lead_v0_mps, cfg.lead) - episodes.x0[:, 0]
           for _ in range(cfg.augment.translations)]
    )  # fmt: skip
    tracker = EndTracker(shifts, episodes.a_m, episodes.b_m, spd, cfg.rules, track)
    states, inputs = simulate(episodes.x0, episodes.friction, policy, params, cfg.sim_dt_s, cfg.fine_steps, tracker)
    states[..., 0] -= track[0]  # relative to the (moving) obstacle: the obstacle-frame state

    out = AugmentedTransitions(inputs, episodes.a_m, episodes.b_m, spd, cfg.rules, empty_stats(STRATEGIES),
                               mirror=cfg.augment.mirror, friction_mu=episodes.friction,
                               obstacle_vx_mps=track[1])  # fmt: skip
    outcome = out.add("original", states)
    for s in STRATEGIES:
        sel = episodes.strategy == s
        for i, name in enumerate(OUTCOMES):
            out.stats["by_strategy"][s][name] += int(np.sum(outcome[sel] == i))
    for j in range(1, shifts.shape[1]):
        out.add("translated", translate_states(states, shifts[:, j]))
    return out.merged(), out.stats


def recipe(cfg: GenerateConfig, params: VehicleParams) -> dict[str, Any]:
    return {
        "generator": "training.reach.generate",
        "reachsteer_version": __version__,
        **git_commit(),
        "config": cfg.model_dump(mode="json"),
        "vehicle_params": dataclasses.asdict(params),
        "held_out_obstacle_sizes_m": [list(s) for s in cfg.obstacle.held_out],
        "u_definition": "mean of the inputs applied over the interval's sim_dt steps",
    }


def _batches(cfg: GenerateConfig, workers: int) -> Iterator[tuple[dict[str, NDArray[Any]], dict[str, Any]]]:
    """Batch results in index order; up to 2 * workers batches in flight."""
    if workers <= 1:
        for i in range(cfg.n_batches):
            yield generate_batch(cfg, i)
        return
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        pending: deque[cf.Future[Any]] = deque()
        nxt = 0
        while nxt < cfg.n_batches or pending:
            while nxt < cfg.n_batches and len(pending) < 2 * workers:
                pending.append(pool.submit(generate_batch, cfg, nxt))
                nxt += 1
            yield pending.popleft().result()


def generate(
    cfg: GenerateConfig,
    out: Path | str,
    workers: int = 1,
    shard_size: int = 1_000_000,
    overwrite: bool = False,
    progress: bool = True,
) -> DatasetManifest:
    """Generate the dataset described by cfg into folder `out`; returns its manifest."""
    params = VehicleParams()
    writer = ShardWriter(out, decision_dt_s=cfg.decision_dt_s, shard_size=shard_size, overwrite=overwrite)
    log.info("dataset_generate_start", out=str(out), episodes=cfg.episodes, seed=cfg.seed, workers=workers)
    totals: dict[str, Any] = {}
    with tqdm(total=cfg.episodes, unit="ep", desc="episodes", disable=not progress) as bar:
        for batch, stats in _batches(cfg, workers):
            writer.append(batch)
            merge_stats(totals, stats)
            bar.update(sum(stats["episodes"]["original"].values()))
            bar.set_postfix(transitions=sum(totals["transitions"].values()), refresh=False)
    manifest = writer.close(recipe=recipe(cfg, params), stats=summarize(totals, episodes_simulated=cfg.episodes))
    log.info(
        "dataset_generate_done",
        out=str(out),
        transitions=manifest.n_transitions,
        collision_episode_share=manifest.stats["collision_episode_share"],
    )
    return manifest
