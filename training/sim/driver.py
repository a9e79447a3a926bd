"""Preview driver model for collision avoidance (paper section IV.A, eqs 13-20), batched.

One `DriverModel` drives a batch of B cars; a single car is batch 1. Per step and car:

1. phase: CRUISE until the obstacle is perceived, then COLLISION until the CG has passed the
   obstacle's widest point (it crosses the obstacle's minor axis, x_rel = 0 in the obstacle
   frame), then RECOVERY for the rest of the episode. Deterministic and latched: one obstacle
   per episode, no way back.
2. preview angle theta (eq 13 / 16) plus Gaussian noise N(0, sigma^2) drawn per step:
   COLLISION aims at the tangent point of the lambda-scaled ellipse (eq 14) on the avoidance
   side, lambda = k_lambda * CAI / |V_h| (eq 15) clipped to [lambda_min, lambda_max];
   CRUISE and RECOVERY use the single-point preview at l_s to the original lane (eq 16), which
   is zero on the lane centre: before the obstacle appears the driver just drives straight.
3. target speed v_td: v_ori in CRUISE, eq 20 afterwards.
4. cognitive delay T_m (eq 17): (theta, v_td) go through a delay line (a ring buffer, linear
   interpolation between samples for delays that are not a multiple of dt). The delay applies
   to the longitudinal channel too: a driver perceives the obstacle once, not twice.
5. neuromuscular lead-lag G(s) = (T_n1 s + 1)/(T_n2 s + 1) (eqs 18-19), discretised exactly
   for a zero-order-hold input, times the steering gain k_steer, saturated at max_steer_rad.
6. PID on total wheel torque tracking the delayed v_td, saturated at the actuator limits,
   with conditional-integration anti-windup and the derivative on the measurement.

V_h enters as a callable `vh_fn(features[..., len(VH_FEATURES)]) -> vh[...]` with the features
in `geometry.VH_FEATURES` order, so the learned network replaces the geometric proxy
(`vh_proxy.GeometricVh`) without changes here. Numpy only; no torch.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.geometry import NOMINAL_FRICTION_MU, vh_features, wrap_angle

F64 = NDArray[np.float64]
VhFn = Callable[[F64], F64]

_NOISE_BLOCK_STEPS = 256  # noise is drawn per episode in blocks: one generator per episode


class Phase(IntEnum):
    CRUISE = 0
    COLLISION = 1
    RECOVERY = 2


_CRUISE, _COLLISION, _RECOVERY = int(Phase.CRUISE), int(Phase.COLLISION), int(Phase.RECOVERY)  # fast in the loop


class DriverParams(BaseModel):
    """One driver. Field limits reject nonsense; `ROBUSTNESS_RANGES` gives the ranges a study
    of driver variation samples from. Reasoning for every default: docs/driver.md."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    t_m_s: float = Field(0.3, ge=0.0, le=1.5, description="T_m, cognitive delay (eq 17)")
    t_n1_s: float = Field(0.3, ge=0.0, le=2.0, description="T_n1, neuromuscular lead time (eq 18)")
    t_n2_s: float = Field(0.1, ge=0.02, le=2.0, description="T_n2, neuromuscular lag time (eq 18)")
    k_steer: float = Field(
        0.35, gt=0.0, le=3.0, description="preview angle -> front-wheel angle gain (the paper's G has unit DC gain)"
    )
    max_steer_rad: float = Field(0.35, gt=0.0, le=0.7, description="largest front-wheel angle the driver applies")
    max_steer_rate_radps: float = Field(
        1.5, gt=0.0, le=10.0, description="fastest front-wheel angle change the driver's arms manage"
    )
    k_lambda: float = Field(15.0, gt=0.0, le=100.0, description="k_lambda, envelope scale per CAI/|V_h| (eq 15)")
    lambda_min: float = Field(0.5, gt=0.0, le=5.0, description="lower bound on the envelope scale lambda")
    lambda_max: float = Field(1.6, gt=0.0, le=5.0, description="upper bound on lambda, used at and inside the CARS")
    l_s_m: float = Field(25.0, gt=0.5, le=100.0, description="l_s, recovery preview distance (eq 16)")
    sigma_rad: float = Field(0.005, ge=0.0, le=0.2, description="std of the preview-angle noise, per step (eq 13)")
    alpha_vd: float = Field(1.0, gt=0.0, le=1.5, description="alpha_vd, target-speed scale (eq 20)")
    vh_brake: float = Field(-3.0, le=0.0, description="V_h above which the target speed is 0 (eq 20: -3)")
    speed_kp_nm_per_mps: float = Field(1500.0, ge=0.0, le=1e5, description="speed PID proportional gain")
    speed_ki_nm_per_m: float = Field(300.0, ge=0.0, le=1e5, description="speed PID integral gain")
    speed_kd_nm_per_mps2: float = Field(0.0, ge=0.0, le=1e4, description="speed PID derivative gain (on measurement)")
    preferred_side: Literal["left", "right"] = Field(
        "left", description="side to pass an obstacle straight ahead (otherwise the side the car is already on)"
    )

    @model_validator(mode="after")
    def _lambda_range(self) -> "DriverParams":
        if self.lambda_min > self.lambda_max:
            raise ValueError(f"lambda_min ({self.lambda_min}) must be <= lambda_max ({self.lambda_max})")
        return self


# Ranges for robustness studies (paper section V.C varies T_m up to 0.75 s and k_lambda).
# The lateral ones are chosen so that every corner of the box still holds the lane after a
# disturbance (tests/training/test_driver.py checks all corners): a slower driver with a higher
# gain or a shorter preview would oscillate, which real drivers avoid by lowering their gain.
ROBUSTNESS_RANGES: dict[str, tuple[float, float]] = {
    "t_m_s": (0.1, 0.75),
    "t_n1_s": (0.25, 0.4),
    "t_n2_s": (0.08, 0.12),
    "k_steer": (0.25, 0.35),
    "l_s_m": (22.0, 35.0),
    "k_lambda": (8.0, 25.0),
    "sigma_rad": (0.0, 0.01),
    "alpha_vd": (0.8, 1.2),
}


class Obstacle(NamedTuple):
    """Obstacle pose and envelope per car: xy_m (B, 2), yaw_rad (B,), a_m (B,), b_m (B,);
    vx_mps: its velocity over the ground along its major axis ((B,) or a scalar; 0: static)."""

    xy_m: F64
    yaw_rad: F64
    a_m: F64
    b_m: F64
    vx_mps: F64 | float = 0.0


class DriverStep(NamedTuple):
    """What one step produced, per car (B,) unless noted."""

    u_d: F64  # (B, 2) [delta_f_rad, torque_nm]
    features: F64  # (B, 8) V_h network input, geometry.VH_FEATURES order
    vh: F64  # V_h(x) the driver used (NaN before the obstacle is perceived)
    phase: NDArray[np.int8]
    theta_rad: F64  # preview angle now, before the delay
    lambda_: F64  # envelope scale (NaN outside COLLISION)
    v_target_mps: F64  # delayed target speed the PID tracks


@dataclass
class _Columns:
    """DriverParams of all cars as (B,) arrays."""

    t_m_s: F64
    k_steer: F64
    max_steer_rad: F64
    max_steer_rate_radps: F64
    k_lambda: F64
    lambda_min: F64
    lambda_max: F64
    l_s_m: F64
    sigma_rad: F64
    alpha_vd: F64
    vh_brake: F64
    kp: F64
    ki: F64
    kd: F64
    side_pref: F64
    lag_decay: F64
    lead_ratio: F64


def lead_lag_coefficients(t_n1_s: ArrayLike, t_n2_s: ArrayLike, dt_s: float) -> tuple[F64, F64]:
    """Exact zero-order-hold discretisation of G(s) = (T_n1 s + 1)/(T_n2 s + 1).

    State form: s' = (u - s)/T_n2, y = (T_n1/T_n2) u + (1 - T_n1/T_n2) s. With u held over a
    step: s[k+1] = e s[k] + (1 - e) u[k], e = exp(-dt/T_n2); y[k] = r u[k] + (1 - r) s[k],
    r = T_n1/T_n2. Returns (e, r). The sampled step response equals the continuous one exactly.
    """
    t1 = np.asarray(t_n1_s, dtype=np.float64)
    t2 = np.asarray(t_n2_s, dtype=np.float64)
    return np.exp(-dt_s / t2), t1 / t2


class DriverModel:
    """B drivers stepping together. `params` is one DriverParams for all cars or one per car."""

    def __init__(
        self,
        params: DriverParams | Sequence[DriverParams],
        batch: int,
        dt_s: float,
        vh_fn: VhFn,
        seeds: int | ArrayLike,
        torque_limits_nm: tuple[float, float],
        friction_mu: float | ArrayLike = NOMINAL_FRICTION_MU,
        max_delay_s: float = 0.0,
    ) -> None:
        if not (isinstance(batch, (int, np.integer)) and batch >= 1):
            raise ValueError(f"batch must be an int >= 1, got {batch!r}")
        if not (np.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
        brake_nm, drive_nm = torque_limits_nm
        if not brake_nm <= 0.0 <= drive_nm:
            raise ValueError(f"torque_limits_nm must be (brake <= 0, drive >= 0), got {torque_limits_nm!r}")
        plist = [params] if isinstance(params, DriverParams) else list(params)
        if not all(isinstance(p, DriverParams) for p in plist):
            raise ValueError("params must be a DriverParams or a sequence of DriverParams")
        if len(plist) not in (1, batch):
            raise ValueError(f"params has {len(plist)} entries for a batch of {batch}")
        seed_arr = np.broadcast_to(np.asarray(seeds, dtype=np.int64), (batch,)) if np.ndim(seeds) == 0 else np.asarray(seeds)
        if seed_arr.shape != (batch,):
            raise ValueError(f"seeds must be an int or {batch} ints, got shape {seed_arr.shape}")
        self.batch = int(batch)
        self.dt_s = float(dt_s)
        self.vh_fn = vh_fn
        self.friction_mu = np.broadcast_to(np.asarray(friction_mu, dtype=np.float64), (batch,)).copy()  # V_h input
        self.torque_limits_nm = (float(brake_nm), float(drive_nm))
        self.params = plist
        self._seeds = [int(s) for s in seed_arr]
        self._c = self._columns(plist)
        # Delay line: the slot written now is index `_head`; delay d steps reads d slots back.
        delay_steps = self._c.t_m_s / self.dt_s
        self._delay_int = np.floor(delay_steps).astype(np.int64)
        self._delay_frac = delay_steps - self._delay_int
        # max_delay_s sizes the delay line for drivers that `reset_rows` brings in later.
        self._n_slots = int(max(self._delay_int.max(), math.floor(max_delay_s / self.dt_s))) + 2
        self._rows = np.arange(self.batch)
        self._initialised = False

    def _columns(self, plist: list[DriverParams]) -> _Columns:
        def col(name: str) -> F64:
            return np.broadcast_to(np.array([getattr(p, name) for p in plist], dtype=np.float64), (self.batch,)).copy()

        decay, ratio = lead_lag_coefficients(col("t_n1_s"), col("t_n2_s"), self.dt_s)
        side = np.broadcast_to(np.array([1.0 if p.preferred_side == "left" else -1.0 for p in plist]), (self.batch,))
        return _Columns(
            t_m_s=col("t_m_s"), k_steer=col("k_steer"), max_steer_rad=col("max_steer_rad"),
            max_steer_rate_radps=col("max_steer_rate_radps"),
            k_lambda=col("k_lambda"), lambda_min=col("lambda_min"), lambda_max=col("lambda_max"),
            l_s_m=col("l_s_m"), sigma_rad=col("sigma_rad"), alpha_vd=col("alpha_vd"), vh_brake=col("vh_brake"),
            kp=col("speed_kp_nm_per_mps"), ki=col("speed_ki_nm_per_m"), kd=col("speed_kd_nm_per_mps2"),
            side_pref=side.copy(), lag_decay=decay, lead_ratio=ratio,
        )  # fmt: skip

    def reset(self, x0: ArrayLike, v_ori_mps: ArrayLike) -> None:
        """Start of an episode: the lane is the line through x0's position along its heading;
        v_ori is the original (cruise) speed. Fills the delay line with the steady cruise input."""
        x0 = self._state(x0)
        v_ori = np.broadcast_to(np.asarray(v_ori_mps, dtype=np.float64), (self.batch,)).copy()
        if not (np.all(np.isfinite(v_ori)) and np.all(v_ori >= 0.0)):
            raise ValueError("v_ori_mps must be finite and >= 0")
        self._lane_xy = x0[:, :2].copy()
        self._lane_yaw = x0[:, 2].copy()
        self._v_ori = v_ori
        self.phase = np.full(self.batch, Phase.CRUISE, dtype=np.int8)
        self._side = np.zeros(self.batch)  # avoidance side in the obstacle frame, set on perception
        self._approach = np.zeros(self.batch)  # sign of x_rel when the obstacle was perceived
        theta0 = self._lane_preview(x0)
        self._buf = np.empty((self.batch, self._n_slots, 2))
        self._buf[:, :, 0] = theta0[:, None]
        self._buf[:, :, 1] = v_ori[:, None]
        self._head = 0
        self._lag_state = self._c.k_steer * theta0  # lead-lag in steady state
        self._delta_prev = np.clip(self._lag_state, -self._c.max_steer_rad, self._c.max_steer_rad)
        self._integral = np.zeros(self.batch)
        self._vx_prev = x0[:, 3].copy()
        self._rngs = [np.random.default_rng(s) for s in self._seeds]
        self._noise = np.empty((self.batch, _NOISE_BLOCK_STEPS))
        self._noise_idx = _NOISE_BLOCK_STEPS
        self._initialised = True

    def reset_rows(self, rows: ArrayLike, params: Sequence[DriverParams], seeds: ArrayLike, x0: ArrayLike,
                   v_ori_mps: ArrayLike) -> None:  # fmt: skip
        """Start a new episode for some cars only (a vectorised env's autoreset), each with its own
        driver and seed; the others go on. Car i then behaves as car 0 of a fresh batch-1 model
        reset with the same driver, seed and state (the noise stream included)."""
        if not self._initialised:
            raise RuntimeError("DriverModel.reset_rows called before reset")
        idx = np.asarray(rows, dtype=np.int64).reshape(-1)
        plist = list(params)
        seed_list = [int(s) for s in np.asarray(seeds, dtype=np.int64).reshape(-1)]
        if len(plist) != idx.size or len(seed_list) != idx.size:
            raise ValueError(f"{idx.size} rows need as many params and seeds, got {len(plist)} and {len(seed_list)}")
        x0 = np.asarray(x0, dtype=np.float64).reshape(idx.size, 6)
        v_ori = np.broadcast_to(np.asarray(v_ori_mps, dtype=np.float64), (idx.size,))
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(v_ori)) and np.all(v_ori >= 0.0)):
            raise ValueError("x0 and v_ori_mps must be finite, v_ori_mps >= 0")
        fresh = DriverModel(plist, idx.size, self.dt_s, self.vh_fn, seed_list, self.torque_limits_nm)
        if int(fresh._delay_int.max()) + 2 > self._n_slots:
            raise ValueError(f"T_m up to {max(p.t_m_s for p in plist)} s exceeds the delay line; give max_delay_s")
        for name in vars(self._c):
            getattr(self._c, name)[idx] = getattr(fresh._c, name)
        self._delay_int[idx], self._delay_frac[idx] = fresh._delay_int, fresh._delay_frac
        if len(self.params) != self.batch:
            self.params = self.params * self.batch  # one entry per car from now on
        for k, i in enumerate(idx):
            self.params[i] = plist[k]
            self._seeds[i] = seed_list[k]
        self._lane_xy[idx] = x0[:, :2]
        self._lane_yaw[idx] = x0[:, 2]
        self._v_ori[idx] = v_ori
        self.phase[idx] = Phase.CRUISE
        self._side[idx] = 0.0
        self._approach[idx] = 0.0
        theta0 = np.zeros(idx.size)  # the lane runs through x0 along its heading: eq 16 gives 0 there
        self._buf[idx, :, 0] = theta0[:, None]
        self._buf[idx, :, 1] = v_ori[:, None]
        self._lag_state[idx] = self._c.k_steer[idx] * theta0
        self._delta_prev[idx] = np.clip(self._lag_state[idx], -self._c.max_steer_rad[idx], self._c.max_steer_rad[idx])
        self._integral[idx] = 0.0
        self._vx_prev[idx] = x0[:, 3]
        # The car's noise stream starts at the current block position: drawing in pieces gives
        # the same numbers as one block (numpy's generators are sequential).
        for k, i in enumerate(idx):
            self._rngs[i] = np.random.default_rng(seed_list[k])
            self._noise[i, self._noise_idx :] = self._rngs[i].standard_normal(_NOISE_BLOCK_STEPS - self._noise_idx)

    def step(self, x: ArrayLike, obstacle: Obstacle, perceived: ArrayLike, cai: ArrayLike) -> DriverStep:
        """One step at the model's dt. `perceived[B]` marks cars whose driver sees the obstacle
        (latched by the caller); `cai[B]` is the collision-avoidance insight used in eqs 15, 20."""
        if not self._initialised:
            raise RuntimeError("DriverModel.step called before reset")
        x = self._state(x)
        seen = np.asarray(perceived, dtype=bool)
        cai_arr = np.asarray(cai, dtype=np.float64)
        if seen.shape != (self.batch,) or cai_arr.shape != (self.batch,):
            raise ValueError(f"perceived and cai must have shape ({self.batch},), got {seen.shape} and {cai_arr.shape}")
        if not np.all((cai_arr >= 0.0) & (cai_arr <= 1.0)):
            raise ValueError("cai must lie in [0, 1]")
        c = self._c

        feats = vh_features(x, obstacle.xy_m, obstacle.yaw_rad, obstacle.a_m, obstacle.b_m,
                            obstacle_vx_mps=obstacle.vx_mps, friction_mu=self.friction_mu)
        x_rel, y_rel, yaw_rel = feats[:, 0], feats[:, 1], feats[:, 2]
        vh = np.where(seen, np.asarray(self.vh_fn(feats), dtype=np.float64), np.nan)

        # Phase switches (latched). The driver evades only an obstacle his course meets: his
        # heading line in the obstacle frame crosses the ellipse scaled by lambda_max, the largest
        # envelope he keeps. One seen far off his path he drives past in his lane (CRUISE), until
        # his course meets it.
        on_course = course_meets_envelope(x_rel, y_rel, yaw_rel, c.lambda_max * obstacle.a_m, c.lambda_max * obstacle.b_m)
        start = seen & (self.phase == _CRUISE) & on_course
        if start.any():
            self.phase[start] = _COLLISION
            self._approach[start] = np.where(x_rel[start] > 0.0, 1.0, -1.0)
            # Pass on the side the car is already on; straight on, on the preferred side of the
            # car (its left in the obstacle frame is +y when it heads along the obstacle's +x).
            heading_sign = np.where(np.cos(yaw_rel[start]) < 0.0, -1.0, 1.0)
            already = np.abs(y_rel[start]) > 0.05 * obstacle.b_m[start]
            self._side[start] = np.where(already, np.sign(y_rel[start]), c.side_pref[start] * heading_sign)
        passed = (self.phase == _COLLISION) & (x_rel * self._approach <= 0.0)
        self.phase[passed] = _RECOVERY
        colliding = self.phase == _COLLISION
        cruising = self.phase == _CRUISE

        lam = envelope_scale(cai_arr, vh, c.k_lambda, c.lambda_min, c.lambda_max)
        theta_c = tangent_preview(x_rel, y_rel, yaw_rel, obstacle.a_m, obstacle.b_m, lam, self._side, self._approach)
        theta_lane = self._lane_preview(x)
        # Evading, he never steers towards the obstacle beyond what keeping his lane would: of the
        # tangent preview and the lane preview, the one further to the avoidance side. A small
        # lambda's tangent point lies on the obstacle's side of a car already clear of it (eqs 13-15
        # would draw him into an obstacle beside his lane); on the path the tangent is the further.
        car_side = self._side * np.where(np.cos(yaw_rel) < 0.0, -1.0, 1.0)  # +1: to the car's left
        theta_c = car_side * np.maximum(car_side * theta_c, car_side * theta_lane)
        theta = np.where(colliding, theta_c, theta_lane) + c.sigma_rad * self._next_noise()
        v_td = np.where(cruising, self._v_ori, np.where(vh <= c.vh_brake, c.alpha_vd * self._v_ori * cai_arr, 0.0))

        theta_p, v_target = self._delay(theta, v_td)

        # Neuromuscular lead-lag (exact ZOH), gain, saturation.
        u_nm = c.k_steer * theta_p
        delta = c.lead_ratio * u_nm + (1.0 - c.lead_ratio) * self._lag_state
        self._lag_state = c.lag_decay * self._lag_state + (1.0 - c.lag_decay) * u_nm
        step_max = c.max_steer_rate_radps * self.dt_s
        delta = np.minimum(np.maximum(delta, self._delta_prev - step_max), self._delta_prev + step_max)
        delta = np.minimum(np.maximum(delta, -c.max_steer_rad), c.max_steer_rad)
        self._delta_prev = delta

        torque = self._speed_pid(v_target, x[:, 3])
        return DriverStep(
            u_d=np.stack([delta, torque], axis=-1),
            features=feats,
            vh=vh,
            phase=self.phase.copy(),
            theta_rad=theta,
            lambda_=np.where(colliding, lam, np.nan),
            v_target_mps=v_target,
        )

    # -- pieces -------------------------------------------------------------------------------

    def _state(self, x: ArrayLike) -> F64:
        arr = np.asarray(x, dtype=np.float64)
        if arr.shape != (self.batch, 6):
            raise ValueError(f"x must have shape ({self.batch}, 6), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("x must be finite")
        return arr

    def _lane_preview(self, x: F64) -> F64:
        """eq 16: theta_f = atan(dY / l_s) + e_phi towards the original lane."""
        dx = x[:, 0] - self._lane_xy[:, 0]
        dy = x[:, 1] - self._lane_xy[:, 1]
        lateral = -np.sin(self._lane_yaw) * dx + np.cos(self._lane_yaw) * dy  # left of the lane > 0
        return np.arctan(-lateral / self._c.l_s_m) + wrap_angle(self._lane_yaw - x[:, 2])

    def _next_noise(self) -> F64:
        if self._noise_idx == _NOISE_BLOCK_STEPS:
            for i, rng in enumerate(self._rngs):
                self._noise[i] = rng.standard_normal(_NOISE_BLOCK_STEPS)
            self._noise_idx = 0
        n = self._noise[:, self._noise_idx]
        self._noise_idx += 1
        return n

    def _delay(self, theta: F64, v_td: F64) -> tuple[F64, F64]:
        self._head = (self._head + 1) % self._n_slots
        self._buf[:, self._head, 0] = theta
        self._buf[:, self._head, 1] = v_td
        newer = self._buf[self._rows, (self._head - self._delay_int) % self._n_slots]
        older = self._buf[self._rows, (self._head - self._delay_int - 1) % self._n_slots]
        out = newer + self._delay_frac[:, None] * (older - newer)
        return out[:, 0], out[:, 1]

    def _speed_pid(self, v_target: F64, vx: F64) -> F64:
        c = self._c
        lo, hi = self.torque_limits_nm
        err = v_target - vx
        accel = (vx - self._vx_prev) / self.dt_s
        self._vx_prev = vx.copy()
        unclipped = c.kp * err + c.ki * self._integral - c.kd * accel
        torque = np.minimum(np.maximum(unclipped, lo), hi)
        # Conditional integration: hold the integral while saturated and the error pushes further.
        winding = ((unclipped >= hi) & (err > 0.0)) | ((unclipped <= lo) & (err < 0.0))
        self._integral = np.where(winding, self._integral, self._integral + err * self.dt_s)
        return torque


def envelope_scale(cai: ArrayLike, vh: ArrayLike, k_lambda: ArrayLike, lam_min: ArrayLike, lam_max: ArrayLike) -> F64:
    """eq 15, lambda = k_lambda * CAI / |V_h|, clipped to [lam_min, lam_max].

    eq 15 is singular at V_h = 0, and with |V_h| it would shrink the envelope again inside the
    CARS (V_h > 0); the driver takes lam_max for V_h >= 0 (and for NaN: nothing perceived), so
    lambda never decreases as the state gets more dangerous.
    """
    v = np.asarray(vh, dtype=np.float64)
    lo = np.asarray(lam_min, dtype=np.float64)
    hi = np.asarray(lam_max, dtype=np.float64)
    safe = v < 0.0
    ratio = np.asarray(k_lambda) * np.asarray(cai) / np.where(safe, -v, 1.0)
    return np.where(safe, np.minimum(np.maximum(ratio, lo), hi), hi)


def course_meets_envelope(x_rel: ArrayLike, y_rel: ArrayLike, yaw_rel: ArrayLike, a_m: ArrayLike,
                          b_m: ArrayLike) -> NDArray[np.bool_]:
    """Whether the car's heading line ahead (obstacle frame) enters the ellipse with semi-axes
    a_m, b_m, or the car is inside it: min over s >= 0 of the ellipse's quadratic along the ray."""
    x = np.asarray(x_rel, dtype=np.float64) / np.asarray(a_m, dtype=np.float64)
    y = np.asarray(y_rel, dtype=np.float64) / np.asarray(b_m, dtype=np.float64)
    dx = np.cos(yaw_rel) / np.asarray(a_m, dtype=np.float64)
    dy = np.sin(yaw_rel) / np.asarray(b_m, dtype=np.float64)
    quad = dx * dx + dy * dy  # > 0: a and b are finite
    s = np.maximum(0.0, -(x * dx + y * dy) / quad)
    return (x + s * dx) ** 2 + (y + s * dy) ** 2 <= 1.0


def tangent_preview(
    x_rel: ArrayLike,
    y_rel: ArrayLike,
    yaw_rel: ArrayLike,
    a_m: ArrayLike,
    b_m: ArrayLike,
    lam: ArrayLike,
    side: ArrayLike,
    approach: ArrayLike,
) -> F64:
    """eqs 13-14 without the noise: angle from the heading to the tangent point of the ellipse
    scaled by lambda (obstacle frame), on the avoidance side (+1: +y, -1: -y); `approach` is the
    sign of x_rel the car came from.

    Of the two tangent points the one further to `side` is the one that passes the obstacle on
    that side while the car is before the widest point. Inside the scaled ellipse there is no
    tangent point; the driver heads along the contour of the ellipse similar to it through the
    car (the limit of the tangent direction as the car reaches the scaled ellipse), around the
    obstacle on the avoidance side: the preview stays continuous there.
    """
    x = np.asarray(x_rel, dtype=np.float64)
    y = np.asarray(y_rel, dtype=np.float64)
    a = np.asarray(a_m, dtype=np.float64)
    b = np.asarray(b_m, dtype=np.float64)
    sa, sb = np.asarray(lam) * a, np.asarray(lam) * b
    s = np.asarray(side, dtype=np.float64)
    # in coordinates where the scaled ellipse is the unit circle
    px, py = x / sa, y / sb
    d = np.hypot(px, py)
    centre_dir = np.arctan2(py, px)
    half = np.arccos(1.0 / np.maximum(d, 1.0))
    t1, t2 = centre_dir + half, centre_dir - half
    pick = np.where(s * np.sin(t1) >= s * np.sin(t2), t1, t2)
    to_tangent = np.arctan2(sb * np.sin(pick) - y, sa * np.cos(pick) - x)
    # contour direction at the car's own parameter angle: travelling from the approach side
    # over the avoidance side is clockwise about the centre for approach * side < 0
    spin = np.asarray(approach, dtype=np.float64) * s
    along_contour = np.arctan2(spin * b * np.cos(centre_dir), -spin * a * np.sin(centre_dir))
    return wrap_angle(np.where(d > 1.0, to_tangent, along_contour) - np.asarray(yaw_rel))
