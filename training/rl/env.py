"""Reachability-aware RL environment (paper sections IV.C and V.A): the machine action u_m of the
shared-steering controller, trained against what the controller and the car do with it.

`ReachSteerVectorEnv` steps N cars at once through the project's batched vehicle kernel
(`training.sim.vehicle.step`) and batched driver model (`training.sim.driver.DriverModel`);
`ReachSteerEnv` is the same machinery with N = 1 (one `_Cars` core, so the same physics).

Per 10 ms tick and car, in the controller's order (controller/loop.py) and with its own code:
obstacle-frame features (`geometry.vh_features`) -> V_h (the shipped ONNX network, onnxruntime,
one batch for all cars) -> intervention trigger (`authority.InterventionTrigger`, hysteresis) ->
Q_h(x, u_d) (ONNX, batched) -> CAA, CAI, gamma (`authority.allocate`, eqs 8-10) -> observation
(eq 31) -> the agent's u_m -> blend (`authority.blend`, eq 11) -> safety layer
(`controller.safety.SafetyLayer`: modes, hand-back, CARS shield with batched Q_h, shaping from
the measured angle on the DBC command grid, final gate, then the wire gate on the raw value the
codec would send, as the loop) -> the command, or the driver's angle when the command is
inactive (the steer-by-wire follows the driver) -> vehicle step.

Decision rate: the controller's 100 Hz (dt 0.01 s), no action repeat: the controller runs the
policy every tick with its own previous action as input (u_m_prev_rad), and so does this env.
Assumptions: the steer-by-wire is ideal (the applied angle is the command; the measured angle of
the next tick is the angle applied in this one); the controller is armed from the start and its
mode machine healthy (each car's safety layer is stepped through `recovery_ticks` healthy ticks
before the episode); perception and the obstacle are exact.

Observation (method "reach", the deployable one): exactly `geometry.POLICY_FEATURES`, the
controller's order and SI units. Baselines of section V.A (not deployable: their inputs differ
from the policy contract): "state" (Method 1: vehicle state in the obstacle frame, obstacle
envelope, driver action, previous u_m; no V_h, CAA, CAI, gamma) and "potential" (Method 2: the
same plus a potential-field risk exp(h(x)), h the ellipse constraint of geometry.h_ellipse, 1 at
the obstacle's edge, falling with the squared normalised distance outside it).
Action: a in [-1, 1], u_m = a * safety.limits.max_angle_rad (0.5 rad, the envelope's angle
limit; the ONNX export scales the same way).

Rewards (eqs 33-37) and the constants: `RewardParams`. Scenario protocol: `ScenarioRanges`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.can.codec import CanCodec
from controller.authority import AuthorityParams, InterventionTrigger, allocate, blend, reachability_floor
from controller.filter import FilterConfig, safe_level
from controller.geometry import POLICY_FEATURES, POSE_FEATURES, QH_FEATURES, VH_FEATURES, h_ellipse, vh_features
from controller.models import load_models
from controller.resources import models_dir as default_models_dir
from controller.safety import FaultFlags, Mode, SafetyConfig, SafetyLayer
from training.sim import vehicle
from training.sim.driver import ROBUSTNESS_RANGES, DriverModel, DriverParams
from training.sim.scenario import ScenarioBatch, ScenarioKind, ScenarioParams

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
Method = Literal["reach", "state", "potential"]
DT_S = 0.01  # the controller's loop period (controller.config.LoopConfig.period_s default)

# The cars carry the V_h inputs (VH_FEATURES: pose, obstacle velocity, friction); each network takes
# its own columns by name. Observations carry the obstacle-frame pose (POSE_FEATURES), as eq 31.
_N_POSE = len(POSE_FEATURES)
_STATE_FEATURES = POSE_FEATURES + ("delta_d_rad", "torque_d_nm", "u_m_prev_rad")
# Observation feature names per method; "reach" is the controller's policy contract.
OBSERVATION_FEATURES: dict[str, tuple[str, ...]] = {
    "reach": POLICY_FEATURES,
    "state": _STATE_FEATURES,
    "potential": _STATE_FEATURES + ("risk_pf",),
}


class RewardParams(BaseModel):
    """Constants of eqs 33-37, per 10 ms tick. The paper gives none; chosen so that, over a 7 s
    episode (700 ticks), the terms rank as the paper intends: the CARS entry (k_hc) outweighs any
    sum of the other terms, progress (k_od) outweighs collaboration and smoothness, and the
    collaboration and smoothness terms are comparable for an agent that follows the driver."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    k_sf1: float = Field(-0.05, le=0.0, description="eq 33 weight (negative): -0.05 per tick at V_h = k_sf2; "
                         "a car held at V_h = -2 for the 1 s of an avoidance sums to -1.8")
    k_sf2: float = Field(0.0, description="eq 33 offset: V_h at which the penalty is k_sf1 (the CARS boundary)")
    d0: float = Field(2.0, gt=0.0, description="eq 33 scale in units of V_h: the penalty falls by e per 2 units "
                      "(at the trigger, V_h = -10, it is 0.7 %% of its boundary value)")
    k_co: float = Field(0.5, ge=0.0, description="eq 34 per rad^2 per tick: a 0.1 rad disagreement at gamma 1 "
                        "for 1 s costs 0.5")
    k_sm: float = Field(50.0, ge=0.0, description="eq 35 per rad^2 per tick: a change of one rate step "
                        "(0.008 rad) costs 0.003, a 0.1 rad jump 0.5")
    k_hc: float = Field(20.0, ge=0.0, description="eq 36.1: CARS entry (V_h > 0) or collision ends the episode "
                        "with -k_hc, more than 100 m of progress is worth")
    k_od: float = Field(0.2, ge=0.0, description="eq 36.2 per metre of X_t - X_r at the end of the episode")


class ScenarioRanges(BaseModel):
    """Scenario protocol of section V.A, randomised per episode (uniform in each range).

    "CAI was initialised to 0 and assigned random values within [0.2, 0.9] when V_h fell in the
    range [-15, 0] ... emulates various levels of urgency, reflecting how drivers detect
    obstacles": the driver model's CAI is 0 (the driver has not noticed the obstacle and cruises
    on) until V_h reaches the episode's detection value, drawn uniformly from detection_vh =
    [-15, 0], and then takes a value drawn from cai. Read so, the moment of detection is the
    urgency; a fixed early detection would let every driver of this model stop in time (eq 20
    brakes to a stand once V_h > -3), and the machine would have nothing to do. The window
    [-15, 0] is on the shipped V_h's scale (models/manifest.json of 2026-12-12, h clipped at -20):
    wider than the paper's [-15, 0] mapped by models/calibration.json ([-9.62, 0], 1.5 s before
    the learned CARS boundary at 12.5 m/s), so a third of the episodes detect earlier than the
    paper's earliest. Table I's evaluation triggers at the calibrated equivalent of the paper's
    V_h = -10, calibration.json's vh_activation: detection_vh = (-4.96, -4.96), 1 s before the
    boundary (docs/rl.md). The controller's authority is the calibrated one (Models.authority).
    V_h = -15 lies 35-45 m before the obstacle at 12.5-15 m/s; the episode starts further away
    (gap_m), outside the window. The machine sees the obstacle from the start (perception is
    exact); only the driver's attention is modelled."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: ScenarioKind = "sudden_obstacle"
    obstacle_a_m: float = Field(8.0, gt=0.0, description="semi-axis along the road (section V.A: 8 m)")
    obstacle_b_m: float = Field(5.0, gt=0.0, description="semi-axis across the road (section V.A: 5 m)")
    obstacle_y_m: tuple[float, float] = (-1.0, 1.0)
    gap_m: tuple[float, float] = Field((50.0, 60.0), description="sudden obstacle: its near edge ahead of the CG "
                                       "at t = 0; lead braking: the lead's rear edge ahead at t = 0")
    v0_mps: tuple[float, float] = Field((10.0, 15.0), description="initial speed (Table II: 12.5 m/s)")
    mu: tuple[float, float] = Field((0.75, 0.9), description="tire-road friction (Table II)")
    cai: tuple[float, float] = Field((0.2, 0.9), description="driver insight once the obstacle is detected")
    detection_vh: tuple[float, float] = Field((-15.0, 0.0), description="V_h at which the driver detects the obstacle")
    t_m_s: tuple[float, float] = ROBUSTNESS_RANGES["t_m_s"]
    k_lambda: tuple[float, float] = ROBUSTNESS_RANGES["k_lambda"]
    sigma_rad: tuple[float, float] = ROBUSTNESS_RANGES["sigma_rad"]
    lead_pre_event_s: tuple[float, float] = Field((1.0, 2.0), description="lead braking: cruise before it brakes")
    lead_decel_mps2: tuple[float, float] = (6.0, 9.0)
    duration_s: float = Field(7.0, gt=0.0, le=60.0, description="episode length (truncation) unless it ends earlier")

    @model_validator(mode="after")
    def _ordered(self) -> ScenarioRanges:
        for name, v in self:
            if isinstance(v, tuple) and v[0] > v[1]:
                raise ValueError(f"{name}: low {v[0]} > high {v[1]}")
        return self


class EnvConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    method: Method = "reach"
    models_dir: str | None = Field(None, description="folder with manifest.json, vh.onnx, qh.onnx; default: shipped")
    reward: RewardParams = RewardParams()
    scenario: ScenarioRanges = ScenarioRanges()
    authority: AuthorityParams = AuthorityParams()
    filter: FilterConfig = FilterConfig()  # its safe level is the blend's reachability floor, as in the loop
    safety: SafetyConfig = SafetyConfig()


class RewardTerms(NamedTuple):
    safety: F64  # eq 33
    collaboration: F64  # eq 34
    smoothness: F64  # eq 35
    terminal: F64  # eq 36 (0 where the episode goes on)

    @property
    def total(self) -> F64:  # eq 37
        return self.safety + self.collaboration + self.smoothness + self.terminal


def reward_terms(p: RewardParams, vh_next: F64, gamma: F64, u_m: F64, u_d: F64, u_m_prev: F64, cars: F64,
                 ended: F64, x_end_m: F64, x_r_m: F64) -> RewardTerms:  # fmt: skip
    """eqs 33-37 for one tick. vh_next: V_h after the tick; gamma, u_d: the tick's machine weight and
    driver angle; cars: the tick ended in the CARS (or a collision); ended: the episode ends now
    (time limit) without it; x_end_m, x_r_m: longitudinal position now and the reference X_r."""
    safety = p.k_sf1 * np.exp((np.minimum(vh_next, 50.0) - p.k_sf2) / p.d0)
    collaboration = -p.k_co * gamma * (u_m - u_d) ** 2
    smoothness = -p.k_sm * (u_m - u_m_prev) ** 2
    terminal = np.where(cars, -p.k_hc, np.where(ended, p.k_od * (x_end_m - x_r_m), 0.0))
    return RewardTerms(safety, collaboration, smoothness, terminal)


def potential_risk(features: F64) -> F64:
    """Method 2's risk: exp(h) of the ellipse constraint at the CG (1 at the edge)."""
    return np.exp(np.minimum(h_ellipse(features[:, 0], features[:, 1], features[:, 6], features[:, 7]), 1.0))


class Episode(NamedTuple):
    """One car's episode draw (from its own generator)."""

    scenario: ScenarioParams
    driver: DriverParams
    cai: float
    detection_vh: float
    driver_seed: int


def draw_episode(rng: np.random.Generator, r: ScenarioRanges) -> Episode:
    def u(lo_hi: tuple[float, float]) -> float:
        return float(rng.uniform(*lo_hi))

    lead = r.kind == "lead_braking"
    scenario = ScenarioParams(
        kind=r.kind, obstacle_a_m=r.obstacle_a_m, obstacle_b_m=r.obstacle_b_m, obstacle_y_m=u(r.obstacle_y_m),
        gap_m=u(r.gap_m), v0_mps=u(r.v0_mps), mu=u(r.mu),
        pre_event_s=u(r.lead_pre_event_s) if lead else 0.0,
        lead_decel_mps2=u(r.lead_decel_mps2) if lead else 8.0,
    )  # fmt: skip
    driver = DriverParams(t_m_s=u(r.t_m_s), k_lambda=u(r.k_lambda), sigma_rad=u(r.sigma_rad),
                          preferred_side="left" if rng.random() < 0.5 else "right")
    return Episode(scenario, driver, u(r.cai), u(r.detection_vh), int(rng.integers(0, 2**31 - 1)))


class _Networks:
    """V_h and Q_h of the models folder on onnxruntime with the controller's session options,
    checked against the manifest by the controller's own loader."""

    def __init__(self, models_dir: str | None) -> None:
        models = load_models(models_dir or default_models_dir(), require_policy=False)
        self._vh, self._qh = models.vh, models.qh
        self.directory = models.directory
        self.models = models  # the calibrated authority thresholds come with the networks (Models.authority)

    def vh(self, features: F64) -> F64:
        """V_h of VH_FEATURES rows (an older network takes its subset of the columns)."""
        return self._vh.evaluate(features, VH_FEATURES)

    def qh(self, features: F64, delta_f_rad: F64, torque_nm: F64) -> F64:
        return self._qh.evaluate(np.column_stack([features, delta_f_rad, torque_nm]), QH_FEATURES)


class _Cars:
    """N cars with their drivers and per-car controller state; the core of both envs."""

    def __init__(self, n: int, config: EnvConfig) -> None:
        self.n = n
        self.config = config
        self.obs_features = OBSERVATION_FEATURES[config.method]
        self.nets = _Networks(config.models_dir)
        self.vp = vehicle.VehicleParams()
        limits = config.safety.limits
        self.max_angle_rad = limits.max_angle_rad
        self._recovery_ticks = config.safety.modes.recovery_ticks
        g = config.safety.shield.grid_points
        half = np.linspace(0.0, 1.0, g // 2 + 1)
        self._unit_grid = np.concatenate([-half[:0:-1], half])  # the shield's candidate grid (checked per call)
        r = config.scenario
        self._steps = int(round(r.duration_s / DT_S))
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(n)]
        self.episodes: list[Episode | None] = [None] * n
        first = draw_episode(np.random.default_rng(0), r)
        codec = CanCodec()
        torque = codec.spec("DRIVER_Input").signals["torque_d_nm"]
        # The command signal of the CAN contract: the loop's safety layer shapes on its grid and
        # the wire gate checks the raw value that would go on the bus; the env does the same.
        self._command = codec.spec("REACHSTEER_Command").signals["delta_f_cmd_rad"]
        # The driver cannot demand more than the CAN contract carries (as tools/vsim): the car and
        # the controller's Q_h get the same torque.
        limits = (max(-self.vp.max_brake_torque_nm, torque.minimum), min(self.vp.max_drive_torque_nm, torque.maximum))
        self.driver = DriverModel([first.driver] * n, n, DT_S, self._cached_vh, [0] * n, limits,
                                  max_delay_s=r.t_m_s[1])  # fmt: skip
        self.driver.reset(np.zeros((n, 6)), np.full(n, first.scenario.v0_mps))
        self.scen: ScenarioBatch | None = None
        self.x = np.zeros((n, 6))
        self.tick = np.zeros(n, dtype=np.int64)
        self.cai_driver = np.zeros(n)  # the driver model's insight: 0 until detection
        self.cai_drawn = np.zeros(n)
        self.detection_vh = np.zeros(n)
        self.perceived = np.zeros(n, dtype=bool)
        self.measured = np.zeros(n)
        self.u_m_prev = np.zeros(n)
        self.u_d = np.zeros((n, 2))
        self.x_r = np.zeros(n)
        # the controller's authority: the configuration, with these networks' calibrated thresholds
        # wherever it sets none (controller.models.Models.authority), as the loop does
        self.authority: AuthorityParams = self.nets.models.authority(config.authority)
        self.filter_config: FilterConfig = self.nets.models.filter(config.filter)  # as the loop: calibrated margin
        self.triggers = [InterventionTrigger(self.authority) for _ in range(n)]
        self.layers: list[SafetyLayer] = [self._new_layer() for _ in range(n)]
        self.ep_return = np.zeros(n)
        self.ep_cars = np.zeros(n, dtype=bool)
        self.ep_collided = np.zeros(n, dtype=bool)
        self.ep_shield = np.zeros(n, dtype=np.int64)
        self.ep_active = np.zeros(n, dtype=np.int64)
        self.ep_vh_max = np.full(n, -np.inf)
        self.ep_change_rad = np.zeros(n)  # sum |delta_f - delta_d| after the driver's detection (M.N.S.A.D.)
        self.ep_driver_rad = np.zeros(n)  # sum |delta_d| after it
        self.ep_paper_sum = np.zeros(n)  # sum of |delta_f - delta_d| / (|delta_f| + |delta_d|) over engaged ticks after it
        self.ep_paper_ticks = np.zeros(n, dtype=np.int64)
        self.ep_x_detect = np.full(n, np.nan)  # X at the detection (M.F.D.)
        self.ep_x_max = np.full(n, -np.inf)
        # the pending tick's controller quantities (computed with the observation)
        self.feats = np.zeros((n, len(VH_FEATURES)))
        self.vh = np.zeros(n)
        self.qh_d = np.zeros(n)
        self.caa = np.zeros(n)
        self.cai = np.zeros(n)
        self.gamma = np.zeros(n)
        self.q_rows: list[tuple[F64, F32] | None] = [None] * n  # this tick's Q_h grid rows (the floor's)
        self.intervening = np.zeros(n, dtype=bool)

    def _new_layer(self) -> SafetyLayer:
        layer = SafetyLayer.from_config(self.config.safety, DT_S, self._command.scale)
        for _ in range(self._recovery_ticks):  # armed and healthy before the episode (see module doc)
            layer.update(armed=True, intervene=False, faults=0, measured_angle_rad=0.0, vx_mps=10.0,
                         target_angle_rad=0.0, q_h=None)  # fmt: skip
        if layer.mode is not Mode.STANDBY:
            raise RuntimeError(f"safety layer did not reach STANDBY after warm-up ({layer.mode.name})")
        return layer

    # -- V_h of this tick, shared by the controller and the driver model -----------------
    def _cached_vh(self, features: F64) -> F64:
        if features.shape == self.feats.shape and np.array_equal(features, self.feats):
            return self.vh
        return self.nets.vh(features).astype(np.float64)

    def reset_rows(self, rows: NDArray[np.int64]) -> None:
        """New episodes for these cars, each drawn from its own generator."""
        eps = [draw_episode(self.rngs[i], self.config.scenario) for i in rows]
        for i, e in zip(rows, eps):
            self.episodes[i] = e
        self.scen = ScenarioBatch([e.scenario for e in self.episodes], self.n)  # type: ignore[union-attr]
        x0 = self.scen.initial_state()[rows]
        self.x[rows] = x0
        self.driver.reset_rows(rows, [e.driver for e in eps], [e.driver_seed for e in eps], x0, x0[:, 3])
        self.driver.friction_mu[rows] = self.scen.mu[rows]  # the driver's V_h is told the episode's friction
        self.tick[rows] = 0
        self.cai_drawn[rows] = [e.cai for e in eps]
        self.detection_vh[rows] = [e.detection_vh for e in eps]
        self.cai_driver[rows] = 0.0
        self.perceived[rows] = False
        self.measured[rows] = 0.0  # straight ahead on the lane centre
        self.u_m_prev[rows] = self.measured[rows]  # the controller's history after a gap: the measured angle
        self.u_d[rows] = 0.0  # the driver's cruise input at t = 0 (module doc of DriverModel: its delay line)
        obstacle = self.scen.obstacle(0.0)
        self.x_r[rows] = obstacle.xy_m[rows, 0] + obstacle.a_m[rows]  # X_r: the obstacle's far edge at t = 0
        for i in rows:
            self.triggers[i] = InterventionTrigger(self.authority)
            self.layers[i] = self._new_layer()
        for a in (self.ep_return, self.ep_cars, self.ep_collided, self.ep_shield, self.ep_active):
            a[rows] = 0
        self.ep_vh_max[rows] = -np.inf
        self.ep_change_rad[rows] = 0.0
        self.ep_driver_rad[rows] = 0.0
        self.ep_paper_sum[rows] = 0.0
        self.ep_paper_ticks[rows] = 0
        self.ep_x_detect[rows] = np.nan
        self.ep_x_max[rows] = -np.inf
        self._controller_inputs(rows)

    def _controller_inputs(self, rows: NDArray[np.int64] | slice) -> None:
        """V_h, trigger, Q_h(x, u_d), CAA, CAI, gamma of the pending tick for these cars."""
        assert self.scen is not None
        obstacle = self.scen.obstacle(self.tick * DT_S)
        self.feats[rows] = vh_features(self.x[rows], obstacle.xy_m[rows], obstacle.yaw_rad[rows],
                                       obstacle.a_m[rows], obstacle.b_m[rows],
                                       obstacle_vx_mps=np.broadcast_to(obstacle.vx_mps, (self.n,))[rows],
                                       friction_mu=self.scen.mu[rows])  # fmt: skip
        self.vh[rows] = self.nets.vh(self.feats[rows])
        self._authority_step(np.arange(self.n)[rows])

    def _authority_step(self, idx: NDArray[np.int64]) -> None:
        """Q_h(x, u_d), the trigger and (CAA, CAI, gamma) of these cars, as the loop's
        `_reachability`: one Q_h batch over the shield's steering grid per car (row 0: u_d
        clipped into the envelope, Q_h(x, u_d) when u_d lies inside it); the grid minimum is
        CAI's Q_best. A car too fast for any command gets Q_h(x, u_d) alone and Q_best = V_h."""
        bounds = self.angle_bounds()
        graded = [int(i) for i in idx if bounds[i] is not None]
        rows = self.shield_rows(self.u_d[:, 0], bounds, graded)
        q_best = self.vh[idx].copy()
        for k, i in enumerate(idx):
            b = bounds[i]
            if i in rows and -b <= self.u_d[i, 0] <= b:  # type: ignore[operator]
                self.qh_d[i] = rows[i][1][0]
            else:
                self.qh_d[i] = self.nets.qh(self.feats[i : i + 1], self.u_d[i : i + 1, 0], self.u_d[i : i + 1, 1])[0]
            self.q_rows[i] = rows.get(i)
            if i in rows:
                q_best[k] = float(rows[i][1][1:].min())
            self.intervening[i] = self.triggers[i].update(float(self.vh[i]), float(self.qh_d[i]),
                                                          vx_mps=float(self.x[i, 3]))
        caa, cai, gamma = allocate(self.vh[idx], self.qh_d[idx], self.authority, self.intervening[idx], q_best=q_best)
        self.caa[idx], self.cai[idx], self.gamma[idx] = caa, cai, gamma

    def observation(self) -> F32:
        cols = [self.feats[:, :_N_POSE]]
        if self.config.method == "reach":
            cols.append(np.stack([self.vh, self.caa, self.cai, self.gamma], axis=-1))
        cols.append(np.stack([self.u_d[:, 0], self.u_d[:, 1], self.u_m_prev], axis=-1))
        if self.config.method == "potential":
            cols.append(potential_risk(self.feats[:, :_N_POSE])[:, None])
        return np.concatenate(cols, axis=-1).astype(np.float32)

    def step(self, action: NDArray[np.floating]) -> tuple[F64, NDArray[np.bool_], NDArray[np.bool_], RewardTerms]:
        """One tick for every car with u_m = action * max_angle; returns (reward, terminated,
        truncated, terms). The observation of the next tick is then pending."""
        assert self.scen is not None
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n), -1.0, 1.0)
        u_m = a * self.max_angle_rad
        delta_d, torque_d = self.u_d[:, 0].copy(), self.u_d[:, 1].copy()
        gamma = self.gamma.copy()
        if self.authority.reachability_floor:  # as the loop: the safety layer's part of eq 10
            for i in np.flatnonzero(self.intervening):
                row = self.q_rows[i]
                if row is not None:
                    grid, q = row[0][1:], row[1][1:]
                    gamma[i] = reachability_floor(float(gamma[i]), float(u_m[i]), float(delta_d[i]), grid, q,
                                                  safe_level(self.filter_config, q))  # fmt: skip
        target = np.where(self.intervening, blend(gamma, u_m, delta_d), delta_d)
        applied, active = self._safety(target, delta_d)
        after = self.perceived  # this tick's angles count once the driver has detected the obstacle
        change = np.abs(applied - delta_d)
        self.ep_change_rad += np.where(after, change, 0.0)
        self.ep_driver_rad += np.where(after, np.abs(delta_d), 0.0)
        # the harness's paper-style M.N.S.A.D. (tools/evaluate/harness.py): engaged ticks after detection
        denom = np.abs(applied) + np.abs(delta_d)
        paper = after & active & (denom > 1e-6)
        self.ep_paper_sum += np.where(paper, change / np.where(paper, denom, 1.0), 0.0)
        self.ep_paper_ticks += paper
        self.x = vehicle.step(self.x, np.stack([applied, torque_d], axis=-1), self.vp, DT_S, mu=self.scen.mu)
        self.measured = applied
        u_m_prev = self.u_m_prev.copy()
        self.u_m_prev = u_m
        self.tick += 1

        # the next tick: perception latch, driver, controller inputs
        obstacle = self.scen.obstacle(self.tick * DT_S)
        self.feats = vh_features(self.x, obstacle.xy_m, obstacle.yaw_rad, obstacle.a_m, obstacle.b_m,
                                 obstacle_vx_mps=obstacle.vx_mps, friction_mu=self.scen.mu)
        self.vh = self.nets.vh(self.feats).astype(np.float64)
        detected = self.scen.event(self.tick * DT_S, self.x, obstacle) & (self.vh >= self.detection_vh)
        newly = detected & ~self.perceived
        self.perceived |= newly
        self.ep_x_detect = np.where(newly, self.x[:, 0], self.ep_x_detect)
        self.ep_x_max = np.where(self.perceived, np.maximum(self.ep_x_max, self.x[:, 0]), self.ep_x_max)
        self.cai_driver = np.where(self.perceived, self.cai_drawn, 0.0)
        ds = self.driver.step(self.x, obstacle, self.perceived, self.cai_driver)  # V_h from the cache above
        self.u_d = ds.u_d
        self._authority_step(np.arange(self.n))

        h = h_ellipse(self.feats[:, 0], self.feats[:, 1], self.feats[:, 6], self.feats[:, 7])
        cars_entry = self.vh > 0.0
        collided = h >= 0.0
        terminated = cars_entry | collided
        truncated = ~terminated & (self.tick >= self._steps)
        terms = reward_terms(self.config.reward, self.vh, gamma, u_m, delta_d, u_m_prev,
                             terminated, truncated, self.x[:, 0], self.x_r)  # fmt: skip
        reward = terms.total
        self.ep_return += reward
        self.ep_cars |= cars_entry
        self.ep_collided |= collided
        self.ep_vh_max = np.maximum(self.ep_vh_max, self.vh)
        return reward, terminated, truncated, terms

    def _safety(self, target: F64, delta_d: F64) -> tuple[F64, NDArray[np.bool_]]:
        """Each car's safety layer; the shield's Q_h rows of all cars that may be ACTIVE this
        tick (intervening, or commanding last tick: a hand-back) in one batch. Returns the applied
        angles and which cars' commands were active."""
        n = self.n
        bounds = self.angle_bounds()
        maybe = [i for i in range(n) if bounds[i] is not None and (self.intervening[i] or self.layers[i].mode is Mode.ACTIVE)]
        rows = self.shield_rows(target, bounds, maybe)
        applied = delta_d.copy()
        on = np.zeros(n, dtype=bool)
        for i in range(n):
            s = self.layers[i].update(
                armed=True, intervene=bool(self.intervening[i]), faults=0, measured_angle_rad=float(self.measured[i]),
                vx_mps=float(self.x[i, 3]), target_angle_rad=float(target[i]), q_h=self.qh_fn(i, rows.get(i)),
                driver_angle_rad=float(delta_d[i]),  # the envelope bounds the machine, not the driver (as the loop)
            )  # fmt: skip
            active, mode = s.active, s.mode
            if active and not self.layers[i].check_wire(self._raw_command(s.command_angle_rad), float(self.x[i, 3]),
                                                         float(self.measured[i]), float(delta_d[i])):  # fmt: skip
                active, mode = False, Mode.FAULT  # as the loop: inactive, ENVELOPE_REJECT, FAULT
            if mode in (Mode.FAULT, Mode.OFF):
                self.triggers[i].reset()  # as the controller: a new engagement needs V_h above the threshold
            if active:
                on[i] = True
                applied[i] = s.command_angle_rad
                self.ep_active[i] += 1
                self.ep_shield[i] += int(bool(s.faults & FaultFlags.SHIELD_ACTIVE))
        return applied, on

    def _raw_command(self, angle_rad: float) -> int:
        """The raw value the codec would put on the wire for this command angle (its rounding)."""
        return round((angle_rad - self._command.offset) / self._command.scale)

    def angle_bounds(self) -> list[float | None]:
        """The envelope's angle bound of each car at its speed (None: no command admissible)."""
        return [self.layers[i].envelope.angle_bound_rad(float(self.x[i, 3])) for i in range(self.n)]

    def shield_rows(self, target: F64, bounds: list[float | None], cars: list[int]) -> dict[int, tuple[F64, F32]]:
        """Q_h at this tick's state and driver torque for the shield's candidates [clip(target),
        grid * bound] of these cars, one batch; car -> (candidates, Q_h). `qh_fn` checks that the
        shield asks for exactly these angles."""
        if not cars:
            return {}
        g = self._unit_grid.size
        cand = np.empty((len(cars), g + 1))
        b = np.array([bounds[i] for i in cars], dtype=np.float64)
        cand[:, 0] = np.clip(target[cars], -b, b)
        cand[:, 1:] = self._unit_grid[None, :] * b[:, None]
        feats = np.repeat(self.feats[cars], g + 1, axis=0)
        torque = np.repeat(self.u_d[cars, 1], g + 1)
        q = self.nets.qh(feats, cand.reshape(-1), torque).reshape(len(cars), g + 1)
        return {i: (cand[k], q[k]) for k, i in enumerate(cars)}

    def qh_fn(self, i: int, pre: tuple[F64, F32] | None) -> Callable[[F64], Any]:
        def q_h(angles: F64) -> F32:
            if pre is not None and np.array_equal(angles, pre[0]):
                return pre[1]
            m = angles.shape[0]  # not precomputed (never expected): the same network, one car
            return self.nets.qh(np.repeat(self.feats[i : i + 1], m, axis=0), angles, np.full(m, self.u_d[i, 1]))

        return q_h

    def episode_info(self, i: int) -> dict[str, Any]:
        e = self.episodes[i]
        assert e is not None
        return {
            "return": float(self.ep_return[i]), "length": int(self.tick[i]),
            "success": bool(not (self.ep_cars[i] or self.ep_collided[i])),
            "cars_entry": bool(self.ep_cars[i]), "collided": bool(self.ep_collided[i]),
            "vh_max": float(self.ep_vh_max[i]), "progress_m": float(self.x[i, 0] - self.x_r[i]),
            "active_ticks": int(self.ep_active[i]),
            # the project's M.N.S.A.D. (tools/vsim/summary.py): sum |delta_f - delta_d| / sum |delta_d| after
            # the detection; M.F.D.: the largest forward distance after it (the lane is +X). NaN without one.
            "mnsad": float(self.ep_change_rad[i] / self.ep_driver_rad[i]) if self.ep_driver_rad[i] > 0 else math.nan,
            # paper-style (the harness's): mean over the engaged ticks after detection of |d_f - d_d| / (|d_f| + |d_d|), 0 without
            "mnsad_paper": float(self.ep_paper_sum[i] / self.ep_paper_ticks[i]) if self.ep_paper_ticks[i] else 0.0,
            "mfd_m": float(self.ep_x_max[i] - self.ep_x_detect[i]), "shield_ticks": int(self.ep_shield[i]),
            "cai": e.cai, "detection_vh": e.detection_vh, "mu": e.scenario.mu, "v0_mps": e.scenario.v0_mps, "t_m_s": e.driver.t_m_s,
            "k_lambda": e.driver.k_lambda,
        }  # fmt: skip


def _spaces(method: Method) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    n = len(OBSERVATION_FEATURES[method])
    obs = gym.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    return obs, act


class ReachSteerEnv(gym.Env):
    """One car (gymnasium.Env). See the module doc; `info` at the end of an episode holds "episode"."""

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None) -> None:
        self.config = config or EnvConfig()
        self.observation_space, self.action_space = _spaces(self.config.method)
        self._cars = _Cars(1, self.config)
        self._started = False

    @property
    def cars(self) -> _Cars:
        return self._cars

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[F32, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None or not self._started:
            self._cars.rngs[0] = np.random.default_rng(seed)
        self._started = True
        self._cars.reset_rows(np.array([0]))
        return self._cars.observation()[0], {}

    def step(self, action: Any) -> tuple[F32, float, bool, bool, dict[str, Any]]:
        reward, term, trunc, terms = self._cars.step(np.asarray(action, dtype=np.float64).reshape(1))
        info: dict[str, Any] = {k: float(v[0]) for k, v in terms._asdict().items()}
        if term[0] or trunc[0]:
            info["episode"] = self._cars.episode_info(0)
        return self._cars.observation()[0], float(reward[0]), bool(term[0]), bool(trunc[0]), info


class ReachSteerVectorEnv(gym.vector.VectorEnv):
    """N cars stepped together (native batching, not a SyncVectorEnv). reset(seed=s) seeds car i
    with s + i, so car i equals a `ReachSteerEnv` reset with seed s + i, step for step. Autoreset
    in the same step: a car that ends is reset at once; its last observation is in
    info["final_obs"] (rows marked by info["_final_obs"]) and its episode summary in
    info["episodes"] (a list of (car, summary))."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, config: EnvConfig | None = None) -> None:
        self.config = config or EnvConfig()
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self.config.method)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._cars = _Cars(num_envs, self.config)

    @property
    def cars(self) -> _Cars:
        return self._cars

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[F32, dict[str, Any]]:
        for i in range(self.num_envs):
            self._cars.rngs[i] = np.random.default_rng(None if seed is None else seed + i)
        self._cars.reset_rows(np.arange(self.num_envs))
        return self._cars.observation(), {}

    def step(self, actions: Any) -> tuple[F32, F64, NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        reward, term, trunc, terms = self._cars.step(np.asarray(actions, dtype=np.float64).reshape(self.num_envs))
        obs = self._cars.observation()
        info: dict[str, Any] = {k: v for k, v in terms._asdict().items()}
        done = term | trunc
        if done.any():
            rows = np.flatnonzero(done)
            info["final_obs"] = obs.copy()
            info["_final_obs"] = done.copy()
            info["episodes"] = [(int(i), self._cars.episode_info(int(i))) for i in rows]
            self._cars.reset_rows(rows)
            obs = self._cars.observation()
        return obs, reward, term, trunc, info


def steering_limit_rad(config: EnvConfig) -> float:
    """u_m = action * this (the policy's output scale)."""
    return float(config.safety.limits.max_angle_rad)
