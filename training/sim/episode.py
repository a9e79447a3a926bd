"""Episode runner: scenario + driver model + optional machine controller + vehicle model.

One code path for one episode and for many: everything is a batch of B episodes (B = 1 for a
single run), stepped together at a fixed dt. Per step, for each episode:

  obstacle pose -> event latch -> driver step (u_d, V_h) -> machine (u_m, gamma) ->
  u_f = [gamma*delta_m + (1-gamma)*delta_d, torque_d]  (eq 11 on the steering, eq 32: the
  machine never brakes or drives) -> vehicle step.

An episode ends at its first collision (h >= 0 at the CG): its state is held there and the
recorded trajectory is NaN from the next step on. Deterministic: the same inputs and seeds
give the same result, and episode i of a batch equals a single run with episode i's inputs.

Outcome per episode (see docs/driver.md):
- collided, t_collision_s, h_max (closest approach; >= 0 is a collision)
- mfd_m, maximum forward distance: the largest progress along the original lane after the
  event (the obstacle appearing / the lead braking), up to the end or the collision, over the
  episode's remaining time (duration_s - pre_event_s; 6 s by default, as in the paper's test)
- lateral_deviation_m: the largest |distance from the lane centre| up to the end or collision
- duration_s: time until the collision, or the full duration
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from controller.authority import blend
from controller.geometry import h_ellipse
from training.sim import vehicle
from training.sim.driver import DriverModel, DriverParams, Obstacle, VhFn
from training.sim.scenario import ScenarioBatch, ScenarioParams
from training.sim.vh_proxy import GeometricVh

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Observation:
    """What a machine controller sees at time t_s, per episode (B leading). Before the obstacle
    is perceived its pose, the features and V_h are NaN: the car's perception has nothing yet."""

    t_s: float
    x: F64  # (B, 6) vehicle state
    obstacle: Obstacle
    perceived: NDArray[np.bool_]  # (B,)
    features: F64  # (B, 8) in geometry.VH_FEATURES order
    vh: F64  # (B,)
    u_d: F64  # (B, 2) the driver's [delta_f_rad, torque_nm]


# Returns (delta_m_rad[B], gamma[B]); gamma in [0, 1] weights the machine's steering (eq 11).
MachineController = Callable[[Observation], tuple[ArrayLike, ArrayLike]]


@dataclass(frozen=True)
class Trajectory:
    """Recorded episode data, (B, T, ...) with T = steps + 1 samples at t_s; NaN after the end."""

    t_s: F64  # (T,)
    x: F64  # (B, T, 6)
    u_d: F64  # (B, T, 2)
    u_m: F64  # (B, T) machine steering, NaN without a controller
    u_f: F64  # (B, T, 2) what the vehicle got
    gamma: F64  # (B, T)
    h: F64  # (B, T)
    vh: F64  # (B, T) as perceived (NaN before the event)
    phase: NDArray[np.int8]  # (B, T) driver phase (driver.Phase), -1 after the end
    obstacle_xy_m: F64  # (B, T, 2)
    obstacle_a_m: F64  # (B,)
    obstacle_b_m: F64  # (B,)

    def episode(self, i: int) -> "Trajectory":
        """Episode i as a batch of one."""
        parts = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Trajectory(**{k: (v if k == "t_s" else v[i : i + 1]) for k, v in parts.items()})


@dataclass(frozen=True)
class Outcome:
    collided: NDArray[np.bool_]
    t_collision_s: F64  # NaN without a collision
    h_max: F64
    mfd_m: F64  # NaN if the event never happened
    lateral_deviation_m: F64
    duration_s: F64
    t_event_s: F64  # NaN if the event never happened

    def summary(self, i: int) -> dict[str, Any]:
        """Episode i as JSON-ready numbers (NaN -> None)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)[i].item()
            out[f.name] = None if isinstance(v, float) and not np.isfinite(v) else v
        return out


@dataclass(frozen=True)
class EpisodeResult:
    outcome: Outcome
    trajectory: Trajectory | None  # None when run with record=False
    scenarios: list[ScenarioParams]
    drivers: list[DriverParams]
    cai: F64
    seeds: NDArray[np.int64]
    dt_s: float


class OutcomeMeter:
    """The outcome metrics of B episodes, updated once per step: the one implementation, used by
    `run_episodes` and by the virtual-CAN vehicle simulator. The lane is the line through the
    initial position along the initial heading."""

    def __init__(self, x0: ArrayLike) -> None:
        x0 = np.asarray(x0, dtype=np.float64)
        n = x0.shape[0]
        self._lane_xy = x0[:, :2].copy()
        self._lane_dir = np.stack([np.cos(x0[:, 2]), np.sin(x0[:, 2])], axis=-1)
        self.done = np.zeros(n, dtype=bool)  # collided: the episode has ended
        self._t_event = np.full(n, np.nan)
        self._t_collision = np.full(n, np.nan)
        self._h_max = np.full(n, -np.inf)
        self._forward_at_event = np.full(n, np.nan)
        self._mfd = np.full(n, np.nan)
        self._lateral_dev = np.zeros(n)

    def update(self, t_s: float, x: F64, h: F64, newly_perceived: NDArray[np.bool_],
               perceived: NDArray[np.bool_]) -> NDArray[np.bool_]:  # fmt: skip
        """One step: state x (B, 6) and h (B,) at t_s; the event latch. Returns the new collisions."""
        alive = ~self.done
        self._t_event[newly_perceived] = t_s
        rel = x[:, :2] - self._lane_xy
        forward = np.einsum("bi,bi->b", rel, self._lane_dir)
        lateral = self._lane_dir[:, 0] * rel[:, 1] - self._lane_dir[:, 1] * rel[:, 0]
        self._forward_at_event[newly_perceived] = forward[newly_perceived]
        counting = alive & perceived
        self._mfd = np.where(counting, np.fmax(self._mfd, forward - self._forward_at_event), self._mfd)
        self._lateral_dev = np.where(alive, np.maximum(self._lateral_dev, np.abs(lateral)), self._lateral_dev)
        self._h_max = np.where(alive, np.maximum(self._h_max, h), self._h_max)
        hit = alive & (h >= 0.0)
        self._t_collision[hit] = t_s
        self.done |= hit
        return hit

    def outcome(self, t_end_s: float) -> Outcome:
        """The metrics so far; `t_end_s` is the duration of the episodes that did not collide."""
        return Outcome(
            collided=~np.isnan(self._t_collision),
            t_collision_s=self._t_collision.copy(),
            h_max=self._h_max.copy(),
            mfd_m=self._mfd.copy(),
            lateral_deviation_m=self._lateral_dev.copy(),
            duration_s=np.where(np.isnan(self._t_collision), t_end_s, self._t_collision),
            t_event_s=self._t_event.copy(),
        )


def _batch_size(explicit: int | None, **sizes: int) -> int:
    n = explicit if explicit is not None else max(sizes.values())
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"batch must be an int >= 1, got {n!r}")
    for name, size in sizes.items():
        if size not in (1, n):
            raise ValueError(f"{name} has {size} entries for a batch of {n}")
    return int(n)


def run_episodes(
    scenario: ScenarioParams | Sequence[ScenarioParams],
    driver: DriverParams | Sequence[DriverParams],
    cai: ArrayLike,
    *,
    seed: int | ArrayLike = 0,
    batch: int | None = None,
    controller: MachineController | None = None,
    vh_fn: VhFn | None = None,
    vehicle_params: vehicle.VehicleParams | None = None,
    dt_s: float = 0.01,
    duration_s: float = 7.0,
    record: bool = True,
    progress: bool = False,
) -> EpisodeResult:
    """Run B episodes. Sequences give one entry per episode, single values are shared; a
    scalar seed gives episode i the seed seed + i. vh_fn defaults to the geometric proxy with
    each episode's friction. `cai` in [0, 1] per episode (the driver model's insight)."""
    slist = [scenario] if isinstance(scenario, ScenarioParams) else list(scenario)
    dlist = [driver] if isinstance(driver, DriverParams) else list(driver)
    cai_arr = np.asarray(cai, dtype=np.float64).reshape(-1)
    seed_arr = np.asarray(seed, dtype=np.int64).reshape(-1)
    n = _batch_size(batch, scenario=len(slist), driver=len(dlist), cai=cai_arr.size, seed=seed_arr.size)
    if not (np.all(np.isfinite(cai_arr)) and np.all((cai_arr >= 0.0) & (cai_arr <= 1.0))):
        raise ValueError("cai must lie in [0, 1]")
    if not (np.isfinite(dt_s) and 0.0 < dt_s <= 0.1):
        raise ValueError(f"dt_s must be in (0, 0.1], got {dt_s!r}")
    if not (np.isfinite(duration_s) and 0.0 < duration_s <= 600.0):
        raise ValueError(f"duration_s must be in (0, 600], got {duration_s!r}")
    seeds = seed_arr + np.arange(n) if seed_arr.size == 1 else seed_arr
    cai_b = np.broadcast_to(cai_arr, (n,)).copy()
    vp = vehicle_params if vehicle_params is not None else vehicle.VehicleParams()

    scen = ScenarioBatch(slist, n)
    vh_callable = vh_fn if vh_fn is not None else GeometricVh(mu=scen.mu)
    drv = DriverModel(dlist, n, dt_s, vh_callable, seeds, (-vp.max_brake_torque_nm, vp.max_drive_torque_nm), scen.mu)
    x = scen.initial_state()
    drv.reset(x, scen.v0_mps)
    meter = OutcomeMeter(x)

    n_steps = int(round(duration_s / dt_s))
    t_grid = np.arange(n_steps + 1) * dt_s
    rec = _Recorder(n, n_steps + 1, scen) if record else None

    perceived = np.zeros(n, dtype=bool)

    steps = tqdm(range(n_steps + 1), desc="episodes", unit="step", disable=not progress)
    for k in steps:
        t = float(t_grid[k])
        obstacle = scen.obstacle(t)
        newly = scen.event(t, x, obstacle) & ~perceived & ~meter.done
        perceived |= newly

        ds = drv.step(x, obstacle, perceived, cai_b)
        h = h_ellipse(ds.features[:, 0], ds.features[:, 1], obstacle.a_m, obstacle.b_m)
        if controller is not None:
            delta_m, gamma = _machine(controller, t, x, obstacle, perceived, ds, n)
            u_f = np.stack([blend(gamma, delta_m, ds.u_d[:, 0]), ds.u_d[:, 1]], axis=-1)
        else:
            delta_m, gamma = np.full(n, np.nan), np.zeros(n)
            u_f = ds.u_d

        alive = ~meter.done
        meter.update(t, x, h, newly, perceived)
        if rec is not None:
            rec.write(k, alive, x, ds, delta_m, u_f, gamma, h, obstacle)
        if k < n_steps:
            x = np.where(meter.done[:, None], x, vehicle.step(x, u_f, vp, dt_s, mu=scen.mu))

    outcome = meter.outcome(float(t_grid[-1]))
    traj = rec.finish(t_grid) if rec is not None else None
    return EpisodeResult(outcome, traj, slist, dlist, cai_b, seeds, float(dt_s))


def _machine(
    controller: MachineController, t: float, x: F64, obstacle: Obstacle, perceived: NDArray[np.bool_], ds: Any, n: int
) -> tuple[F64, F64]:
    hidden = ~perceived
    masked = Obstacle(*(np.where(hidden.reshape(-1, *([1] * (v.ndim - 1))), np.nan, v) for v in obstacle))
    feats = np.where(hidden[:, None], np.nan, ds.features)
    obs = Observation(t, x.copy(), masked, perceived.copy(), feats, ds.vh.copy(), ds.u_d.copy())
    delta_m, gamma = controller(obs)
    delta_m = np.broadcast_to(np.asarray(delta_m, dtype=np.float64), (n,))
    gamma = np.broadcast_to(np.asarray(gamma, dtype=np.float64), (n,))
    if not np.all(np.isfinite(delta_m)):
        raise ValueError(f"controller returned a non-finite machine steering angle at t = {t:.2f} s")
    if not np.all((gamma >= 0.0) & (gamma <= 1.0)):
        raise ValueError(f"controller returned gamma outside [0, 1] at t = {t:.2f} s")
    return delta_m, gamma


class _Recorder:
    """Preallocated time-major buffers; episodes that ended are written as NaN."""

    def __init__(self, n: int, n_t: int, scen: ScenarioBatch) -> None:
        self._scen = scen
        self.x = np.full((n_t, n, 6), np.nan)
        self.u_d = np.full((n_t, n, 2), np.nan)
        self.u_m = np.full((n_t, n), np.nan)
        self.u_f = np.full((n_t, n, 2), np.nan)
        self.gamma = np.full((n_t, n), np.nan)
        self.h = np.full((n_t, n), np.nan)
        self.vh = np.full((n_t, n), np.nan)
        self.phase = np.full((n_t, n), -1, dtype=np.int8)
        self.obstacle_xy = np.full((n_t, n, 2), np.nan)

    def write(self, k: int, alive: NDArray[np.bool_], x: F64, ds: Any, delta_m: F64, u_f: F64, gamma: F64,
              h: F64, obstacle: Obstacle) -> None:  # fmt: skip
        a = alive
        self.x[k, a], self.u_d[k, a], self.u_m[k, a], self.u_f[k, a] = x[a], ds.u_d[a], delta_m[a], u_f[a]
        self.gamma[k, a], self.h[k, a], self.vh[k, a], self.phase[k, a] = gamma[a], h[a], ds.vh[a], ds.phase[a]
        self.obstacle_xy[k, a] = obstacle.xy_m[a]

    def finish(self, t_grid: F64) -> Trajectory:
        def bm(v: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(np.swapaxes(v, 0, 1))

        return Trajectory(
            t_s=t_grid, x=bm(self.x), u_d=bm(self.u_d), u_m=bm(self.u_m), u_f=bm(self.u_f), gamma=bm(self.gamma),
            h=bm(self.h), vh=bm(self.vh), phase=bm(self.phase), obstacle_xy_m=bm(self.obstacle_xy),
            obstacle_a_m=self._scen.a_m.copy(), obstacle_b_m=self._scen.b_m.copy(),
        )  # fmt: skip
