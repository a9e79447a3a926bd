"""Rollout oracle: is a state avoidable by any manoeuvre of a rich library, in the full simulator?

Ground truth for the learned V_h that does not come from any network: from the state, every
manoeuvre of the library is simulated with the full vehicle model (`training.sim.vehicle`,
10 ms steps), and the state is avoidable if at least one keeps h < 0 until the vehicle has
passed the obstacle (its CG beyond the obstacle's largest x) or has come to a stop. A
manoeuvre that has done neither by the horizon does not count as an escape.

This is a lower bound on avoidability: the library is finite, with every manoeuvre starting
now, so it may miss a cleverer escape (a later onset, a modulated steer, a braking pulse),
and a state it calls unavoidable may be avoidable. A state it calls avoidable is avoidable in
this vehicle model, and `OracleResult.witness` names the manoeuvre that proves it.

Library (per initial speed vx0; amplitudes relative to the friction-limited kinematic angle
delta_mu = atan(L mu g / vx0^2), so that every speed gets useful ones, plus fractions of the
rack end stop up to the physical maximum; front-wheel rates up to 1.5 rad/s, the fastest the
driver model's arms manage, since the vehicle model itself has no rate limit; braking up to
1.3 x the torque at the ABS limit, and the ABS caps each wheel there):
  coast        no input
  brake        torque ramps to k * T_abs (T_abs: torque at the ABS limit), several k and rise times
  steer        left/right ramp to A at rate r and hold, several A and r
  counter      steer to A, hold, counter-steer to -A for as long, return to 0 (several hold times)
  brake_steer  steer and brake together (several A, r and brake levels)
  brake_then   brake hard for t_b, then release and steer
  steer_then   steer for t_s, then brake hard while holding the steer

Moving obstacles (`LeadMotion`): the obstacle drives along its own x axis at v0 and, from
`brake_onset_s` on, brakes at a constant deceleration until it stands; it is known to the
oracle (the learned V_h sees only its present velocity). Relative to it, an escape is also a
car that ends the horizon behind it without closing in (x_rel < 0, its speed along the
obstacle's axis at most the obstacle's): following, or falling back. "Stopped" counts only
where the obstacle cannot come closer (it never reverses).

Batching: the vehicle model is invariant under translation and rotation of the ground frame
(X, Y and yaw enter only the pose integration), so each distinct body state (vx, vy, r) is
simulated once per manoeuvre from the origin, all of them in one vehicle call per step, and
every state's trajectory is that canonical one moved to its pose. tests/training/test_oracle.py
checks this against direct simulation.

Graded value (`RolloutOracle.value`, `graded_values`; used as a training label by supervise.py):
V_oracle(x) = min over the library of max over the rollout (until it has passed) of max(h, h_clip),
h(x) itself included, where a manoeuvre that does not escape by the rules above counts at least
`NO_ESCAPE_VALUE` (> 0). V_oracle > 0 exactly where the binary verdict says unavoidable, and it is
an upper bound of the true undiscounted reachability value max(h, h_clip) of the vehicle model
(a restricted policy class). Ellipses with a static or cruising obstacle (per-state semi-axes and
velocity), so that one set of canonical rollouts serves many obstacles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from training.reach.shapes import Ellipse, Obstacle

# Value of a manoeuvre that neither passes, stops nor follows by the horizon: above 0 (not an escape)
# yet small, so that the value stays continuous where such a manoeuvre is the best one.
NO_ESCAPE_VALUE = 0.05

FAMILIES: tuple[str, ...] = ("coast", "brake", "steer", "counter", "brake_steer", "brake_then", "steer_then")


class LibraryConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    amplitude_multiples: tuple[float, ...] = Field(
        (0.5, 0.75, 1.0, 1.5, 2.0, 3.0), description="steer amplitudes as multiples of delta_mu(vx0)"
    )
    amplitude_end_stop_fractions: tuple[float, ...] = Field(
        (0.5, 1.0), description="further steer amplitudes as fractions of the rack end stop"
    )
    steer_rates_radps: tuple[float, ...] = Field((0.4, 0.8, 1.5), description="front-wheel steering rates")
    counter_hold_s: tuple[float, ...] = (0.3, 0.6, 1.0)
    brake_levels: tuple[float, ...] = Field((0.5, 0.8, 1.0, 1.3), description="fractions of T_abs")
    brake_rise_s: tuple[float, ...] = (0.1, 0.3)
    brake_steer_levels: tuple[float, ...] = (0.3, 0.6, 1.0)
    brake_then_s: tuple[float, ...] = (0.3, 0.6, 1.0)
    steer_then_s: tuple[float, ...] = (0.4, 0.8)


class OracleConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    dt_s: float = Field(0.01, gt=0.0, le=0.05, description="simulation step")
    horizon_s: float = Field(8.0, gt=0.0, description="longest rollout; must cover a full stop")
    stop_speed_mps: float = Field(0.05, gt=0.0, description="below this the vehicle counts as stopped")
    max_batch_elements: int = Field(8_000_000, gt=0, description="states x manoeuvres x steps per h chunk")
    library: LibraryConfig = LibraryConfig()


@dataclass(frozen=True)
class Manoeuvre:
    """Piecewise-constant targets followed under rate limits, starting now.

    steer: ((t_s, delta_rad), ...) and torque: ((t_s, torque_nm), ...): target from t_s on.
    """

    family: str
    name: str
    steer: tuple[tuple[float, float], ...]
    steer_rate_radps: float
    torque: tuple[tuple[float, float], ...]
    torque_rate_nmps: float


def library(params: Any, vx0_mps: float, mu: float, config: LibraryConfig) -> list[Manoeuvre]:
    """The manoeuvre library for an initial speed; the same structure (and length) for every speed."""
    wheelbase = params.wheelbase_m
    d_max = params.max_steer_rad
    v = max(abs(vx0_mps), 1.0)
    d_mu = math.atan(wheelbase * mu * params.gravity_mps2 / v**2)
    amps = [min(k * d_mu, d_max) for k in config.amplitude_multiples]
    amps += [f * d_max for f in config.amplitude_end_stop_fractions]
    t_abs = min(
        params.abs_force_fraction * mu * params.mass_kg * params.gravity_mps2 * params.wheel_radius_m,
        params.max_brake_torque_nm,
    )
    fast_rise = t_abs / min(config.brake_rise_s)
    fast_rate = max(config.steer_rates_radps)
    out = [Manoeuvre("coast", "coast", ((0.0, 0.0),), 1.0, ((0.0, 0.0),), 1.0)]
    for k in config.brake_levels:
        for rise in config.brake_rise_s:
            tq = -min(k * t_abs, params.max_brake_torque_nm)
            out.append(Manoeuvre("brake", f"brake {k:g}Tabs rise {rise:g}s", ((0.0, 0.0),), 1.0, ((0.0, tq),), abs(tq) / rise))
    for side in (1.0, -1.0):
        tag = "L" if side > 0 else "R"
        for a in amps:
            for rate in config.steer_rates_radps:
                out.append(
                    Manoeuvre("steer", f"steer {tag} {a:.3f}rad @{rate:g}", ((0.0, side * a),), rate, ((0.0, 0.0),), 1.0)
                )
        for a in amps:
            for hold in config.counter_hold_s:
                steer = ((0.0, side * a), (hold, -side * a), (2.0 * hold, 0.0))
                out.append(
                    Manoeuvre("counter", f"counter {tag} {a:.3f}rad hold {hold:g}s", steer, fast_rate, ((0.0, 0.0),), 1.0)
                )
        for a in amps:
            for k in config.brake_steer_levels:
                out.append(
                    Manoeuvre(
                        "brake_steer", f"brake {k:g} + steer {tag} {a:.3f}rad", ((0.0, side * a),), fast_rate,
                        ((0.0, -k * t_abs),), fast_rise,
                    )
                )
        for a in amps:
            for tb in config.brake_then_s:
                out.append(
                    Manoeuvre(
                        "brake_then", f"brake {tb:g}s then steer {tag} {a:.3f}rad", ((0.0, 0.0), (tb, side * a)),
                        fast_rate, ((0.0, -t_abs), (tb, 0.0)), fast_rise,
                    )
                )
            for ts in config.steer_then_s:
                out.append(
                    Manoeuvre(
                        "steer_then", f"steer {tag} {a:.3f}rad then brake at {ts:g}s", ((0.0, side * a),), fast_rate,
                        ((0.0, 0.0), (ts, -t_abs)), fast_rise,
                    )
                )
    return out


def inputs(manoeuvres: list[Manoeuvre], dt_s: float, n_steps: int) -> NDArray[np.float64]:
    """u[M, n_steps, 2]: each manoeuvre's targets followed from u = 0 under its rate limits."""
    t = dt_s * np.arange(n_steps)
    m = len(manoeuvres)
    target = np.zeros((m, n_steps, 2))
    rate = np.empty((m, 2))
    for i, man in enumerate(manoeuvres):
        for j, segments in enumerate((man.steer, man.torque)):
            for t0, value in segments:
                target[i, t >= t0 - 1e-12, j] = value
        rate[i] = (man.steer_rate_radps, man.torque_rate_nmps)
    u = np.empty((m, n_steps, 2))
    cur = np.zeros((m, 2))
    for k in range(n_steps):
        cur = cur + np.clip(target[:, k] - cur, -rate * dt_s, rate * dt_s)
        u[:, k] = cur
    return u


@dataclass(frozen=True)
class LeadMotion:
    """A moving obstacle along its own x axis (>= 0 m/s): v0, then braking from onset on."""

    v0_mps: float
    decel_mps2: float = 0.0
    brake_onset_s: float = 0.0

    def track(self, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(distance covered since t = 0, velocity) at the times t_s."""
        t = np.asarray(t_s, dtype=np.float64)
        t_stop = self.v0_mps / self.decel_mps2 if self.decel_mps2 > 0.0 else math.inf
        tau = np.clip(t - self.brake_onset_s, 0.0, t_stop)
        pos = self.v0_mps * np.minimum(t, self.brake_onset_s) + self.v0_mps * tau - 0.5 * self.decel_mps2 * tau**2
        return pos, np.maximum(self.v0_mps - self.decel_mps2 * tau, 0.0)


@dataclass(frozen=True)
class OracleResult:
    avoidable: NDArray[np.bool_]  # [N]
    witness: NDArray[np.int64]  # [N] library index of a successful manoeuvre (first found), -1 if none
    families: tuple[str, ...]  # family of each library index (the structure is the same at every speed)


class RolloutOracle:
    """Avoidability of obstacle-frame states [x_rel, y_rel, yaw_rel, vx, vy, r] by the manoeuvre library."""

    def __init__(self, obstacle: Obstacle, params: Any, mu: float | None = None, config: OracleConfig | None = None,
                 lead: LeadMotion | None = None):
        from training.sim import vehicle

        self._vehicle = vehicle
        self.obstacle = obstacle
        self.params = params
        self.mu = float(params.friction_nominal if mu is None else mu)
        if not (math.isfinite(self.mu) and self.mu > 0.0):
            raise ValueError(f"mu must be finite and > 0, got {mu!r}")
        self.config = config or OracleConfig()
        self.n_steps = int(round(self.config.horizon_s / self.config.dt_s))
        self.lead = lead
        if lead is not None and not (lead.v0_mps >= 0.0 and lead.decel_mps2 >= 0.0):
            raise ValueError(f"a lead moves forward and brakes (v0, decel >= 0), got {lead}")
        t = self.config.dt_s * np.arange(self.n_steps + 1)
        self._lead_pos, self._lead_vel = lead.track(t) if lead is not None else (np.zeros_like(t), np.zeros_like(t))

    def library(self, vx0_mps: float) -> list[Manoeuvre]:
        return library(self.params, vx0_mps, self.mu, self.config.library)

    def canonical(self, body_states: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Rollouts from the origin for body states [K, 3] = (vx, vy, r) under every manoeuvre.

        Returns CG positions [K, M, n_steps + 1, 2] (from X = Y = yaw = 0) and stopped-at-the-end flags [K, M].
        """
        body = np.asarray(body_states, dtype=np.float64).reshape(-1, 3)
        u = np.stack([inputs(self.library(float(b[0])), self.config.dt_s, self.n_steps) for b in body])  # [K, M, T, 2]
        k, m = u.shape[:2]
        x = np.zeros((k, m, 6))
        x[..., 3:6] = body[:, None, :]
        pos = np.zeros((k, m, self.n_steps + 1, 2))
        for step in range(self.n_steps):  # one vehicle call per step for all states x manoeuvres
            x = self._vehicle.step(x, u[:, :, step], self.params, self.config.dt_s, mu=self.mu)
            pos[:, :, step + 1] = x[..., :2]
        stopped = np.hypot(x[..., 3], x[..., 4]) < self.config.stop_speed_mps
        return pos, stopped

    def value(self, states: ArrayLike, h_clip_min: float = -20.0, stride: int = 1) -> NDArray[np.float64]:
        """Graded V_oracle [N] of obstacle-frame states [N, 6] (an ellipse, static or a cruising lead)."""
        if not isinstance(self.obstacle, Ellipse):
            raise ValueError("the graded value needs an ellipse (per-state semi-axes)")
        if self.lead is not None and (self.lead.decel_mps2 > 0.0 or self.lead.brake_onset_s > 0.0):
            raise ValueError("the graded value supports a static or cruising obstacle only")
        s = np.asarray(states, dtype=np.float64).reshape(-1, 6)
        out = np.empty(len(s))
        body, group = np.unique(s[:, 3:6], axis=0, return_inverse=True)
        group = group.reshape(-1)
        n = len(s)
        vo = np.full(n, self.lead.v0_mps if self.lead is not None else 0.0)
        for k in range(len(body)):
            pos, stopped = self.canonical(body[k : k + 1])
            idx = np.flatnonzero(group == k)
            out[idx] = graded_values(s[idx, :3], np.full(len(idx), self.obstacle.a_m), np.full(len(idx), self.obstacle.b_m),
                                     vo[idx], pos[0], stopped[0], self.config.dt_s, h_clip_min, stride).value
        return out

    def evaluate(self, states: ArrayLike, progress: bool = False) -> OracleResult:
        s = np.asarray(states, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != 6:
            raise ValueError(f"states must be [N, 6] = [x_rel, y_rel, yaw_rel, vx, vy, r], got shape {s.shape}")
        if not np.isfinite(s).all():
            raise ValueError("states contain non-finite values")
        avoidable = np.zeros(len(s), dtype=bool)
        witness = np.full(len(s), -1, dtype=np.int64)
        body, group = np.unique(s[:, 3:6], axis=0, return_inverse=True)
        group = group.reshape(-1)
        lib = self.library(float(body[0, 0])) if len(body) else self.library(10.0)
        # distinct body states share rollout batches; positions cost K * M * (T + 1) * 16 bytes
        k_chunk = max(1, self.config.max_batch_elements // (len(lib) * (self.n_steps + 1)))
        from tqdm import tqdm

        with tqdm(total=len(body), desc="oracle rollouts", disable=not progress, leave=False) as bar:
            for k0 in range(0, len(body), k_chunk):
                pos, stopped = self.canonical(body[k0 : k0 + k_chunk])
                for j in range(len(pos)):
                    idx = np.flatnonzero(group == k0 + j)
                    avoidable[idx], witness[idx] = self._check(s[idx, :3], pos[j], stopped[j])
                    bar.update(1)
        return OracleResult(avoidable=avoidable, witness=witness, families=tuple(m.family for m in lib))

    def _check(
        self, poses: NDArray[np.float64], pos: NDArray[np.float64], stopped: NDArray[np.bool_]
    ) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
        """Poses [P, 3] against canonical positions [M, T+1, 2]; manoeuvres in chunks, found escapes drop out."""
        n_pose, (m, t1, _) = len(poses), pos.shape
        ok = np.zeros(n_pose, dtype=bool)
        wit = np.full(n_pose, -1, dtype=np.int64)
        open_ = np.flatnonzero(self.obstacle.h(poses[:, 0], poses[:, 1]) < 0.0)  # inside: unavoidable
        x_pass = self.obstacle.x_max_m
        m_chunk = max(1, min(m, self.config.max_batch_elements // (512 * t1)))
        for m0 in range(0, m, m_chunk):
            if len(open_) == 0:
                break
            sl = slice(m0, min(m, m0 + m_chunk))
            for p0 in range(0, len(open_), 512):
                sel = open_[p0 : p0 + 512]
                c = np.cos(poses[sel, 2])[:, None, None]
                sn = np.sin(poses[sel, 2])[:, None, None]
                px = poses[sel, 0][:, None, None] + c * pos[None, sl, :, 0] - sn * pos[None, sl, :, 1]
                px -= self._lead_pos  # relative to a moving obstacle (0 for a static one)
                py = poses[sel, 1][:, None, None] + sn * pos[None, sl, :, 0] + c * pos[None, sl, :, 1]
                passed = np.logical_or.accumulate(px > x_pass, axis=-1)
                h = np.where(passed, -np.inf, self.obstacle.h(px, py))
                end = passed[..., -1] | stopped[None, sl]
                if self.lead is not None:
                    v_end = self._lead_vel[-1]
                    end = (passed[..., -1] | (stopped[None, sl] & (v_end == 0.0))
                           | ((px[..., -1] < 0.0) & ((px[..., -1] - px[..., -2]) <= 0.0)))  # fmt: skip
                success = (h.max(axis=-1) < 0.0) & end  # [P, m_chunk]
                hit = success.any(axis=1)
                ok[sel[hit]] = True
                wit[sel[hit]] = m0 + np.argmax(success[hit], axis=1)
            open_ = open_[~ok[open_]]
        return ok, wit


@dataclass(frozen=True)
class GradedValues:
    value: NDArray[np.float64]  # [P] V_oracle
    witness: NDArray[np.int64]  # [P] library index attaining it


def graded_values(poses: ArrayLike, a_m: ArrayLike, b_m: ArrayLike, obstacle_vx_mps: ArrayLike,
                  pos: NDArray[np.float64], stopped: NDArray[np.bool_], dt_s: float, h_clip_min: float = -20.0,
                  stride: int = 1) -> GradedValues:
    """V_oracle for poses [P, 3] with per-pose ellipse (a, b) and obstacle speed along its axis
    (>= 0, constant), from one body state's canonical rollouts pos [M, T+1, 2], stopped [M].
    `stride` > 1 checks h every stride-th step only (and the last), for cheaper labels."""
    p = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    arrays = [np.ascontiguousarray(np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))) for v in (a_m, b_m, obstacle_vx_mps)]
    if (arrays[2] < 0.0).any():
        raise ValueError("obstacle_vx_mps must be >= 0 (an obstacle moving along its axis, away from the car)")
    out_v, out_w = np.empty(n), np.empty(n, dtype=np.int64)
    _graded_kernel(p, arrays[0], arrays[1], arrays[2], np.ascontiguousarray(pos), np.ascontiguousarray(stopped),
                   float(dt_s), float(h_clip_min), int(stride), NO_ESCAPE_VALUE, out_v, out_w)
    return GradedValues(out_v, out_w)


def _kernel():  # numba compiled on first use, so importing the oracle stays cheap
    from numba import njit

    @njit(cache=True)
    def kernel(poses, a, b, vo, pos, stopped, dt, h_clip, stride, no_escape, out_v, out_w):  # pragma: no cover
        m_count, t1 = pos.shape[0], pos.shape[1]
        hint = 0
        for i in range(poses.shape[0]):
            x0, y0 = poses[i, 0], poses[i, 1]
            c, s = math.cos(poses[i, 2]), math.sin(poses[i, 2])
            ai, bi, v = a[i], b[i], vo[i]
            h0 = max(1.0 - (x0 / ai) ** 2 - (y0 / bi) ** 2, h_clip)
            best, wit = math.inf, -1
            for jj in range(m_count):
                m = hint if jj == 0 else (jj - 1 if jj <= hint else jj)  # last pose's best first: a tight bound early
                run = h0
                if run >= best:
                    break  # nothing beats h(x) itself
                passed = x0 > ai
                cut = False
                t = 0
                px = x0
                while not passed and t < t1 - 1:
                    t = min(t + stride, t1 - 1)
                    px = x0 + c * pos[m, t, 0] - s * pos[m, t, 1] - v * dt * t
                    if px > ai:
                        passed = True
                        break
                    py = y0 + s * pos[m, t, 0] + c * pos[m, t, 1]
                    h = 1.0 - (px / ai) ** 2 - (py / bi) ** 2
                    if h > run:
                        run = h
                        if run >= best:
                            cut = True
                            break
                if cut:
                    continue
                if not passed:
                    if v > 0.0:  # behind a moving obstacle at the end, not closing in: following
                        px_prev = x0 + c * pos[m, t1 - 2, 0] - s * pos[m, t1 - 2, 1] - v * dt * (t1 - 2)
                        escaped = px < 0.0 and px - px_prev <= 0.0
                    else:
                        escaped = stopped[m]
                    if not escaped:
                        run = max(run, no_escape)
                if run < best:
                    best, wit = run, m
            hint = max(wit, 0)
            out_v[i], out_w[i] = best, wit

    return kernel


_KERNEL: list[Any] = []


def _graded_kernel(*args: Any) -> None:
    if not _KERNEL:
        _KERNEL.append(_kernel())
    _KERNEL[0](*args)
