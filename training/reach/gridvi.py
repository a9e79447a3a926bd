"""Grid value iteration of the discrete reachability operator (eqs 3-4) on a reduced state.

Reference for the learned V_h that separates its two errors: run at the learner's γ it shows
what a perfect learner of the *discounted* operator would give (the discount bias is then the
difference to the γ = 1 run); run at γ = 1 it is the undiscounted reachability value of eq 1.

Reduced model (valid for the vy = r = 0 slices of the validation): state s = (x_rel, y_rel,
yaw_rel, v) in the obstacle frame; a friction-limited point on a path of constant curvature.
An action, held for one decision step dt, is a deceleration d and a lateral acceleration a_y
inside the friction circle, d^2 + a_y^2 <= (mu g)^2, with d up to the ABS limit and the
curvature a_y / v^2 also bounded by the steering end stop tan(delta_max) / L. It has no
steering rate limit and no yaw or side-slip lag, so it can escape a little more than the
full vehicle: its unsafe set is expected slightly inside the rollout oracle's.

Operator, per grid node (Gauss-Seidel sweeps, multilinear interpolation of V at s'):
    V(s) <- (1 - γ) h(s) + γ max(h(s), min_a max(V(s'(s, a)), h_path(s, a)))
h_path is the largest h at `path_samples` points inside the step (bilinear in the h grid): like
the dataset, which cuts a transition at the first 10 ms step inside the obstacle, a path that
clips the obstacle between two decision states counts as a collision. Without it a thin
obstacle (the T's cross-bar) could be jumped over in one 0.1 s step.
Nodes in a border band around the domain hold V = h and are never updated: beyond the domain
nothing more is hit. That is exact where h falls along the remaining path (for γ < 1 too:
V = h whenever h is non-increasing from s on), which is why the domain must enclose the
obstacle with margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from controller.geometry import VH_FEATURES
from training.reach.shapes import Obstacle


class ReducedModel(BaseModel):
    """Friction-limited constant-curvature point model and its discrete action set."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mu: float = Field(gt=0.0, le=1.5, description="tire-road friction coefficient")
    gravity_mps2: float = Field(9.81, gt=0.0)
    wheelbase_m: float = Field(gt=0.0)
    max_steer_rad: float = Field(gt=0.0, lt=1.5)
    max_decel_fraction: float = Field(0.9, gt=0.0, le=1.0, description="braking limit as a fraction of mu*g (ABS)")
    lateral_fractions: tuple[float, ...] = Field(
        (-1.0, -0.5, 0.0, 0.5, 1.0), description="a_y as fractions of what the friction circle leaves"
    )
    decel_fractions: tuple[float, ...] = Field(
        (0.0, 0.6, 1.0), description="deceleration as fractions of max_decel_fraction * mu * g"
    )

    @field_validator("lateral_fractions", "decel_fractions")
    @classmethod
    def _fractions(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(not -1.0 <= f <= 1.0 for f in v):
            raise ValueError("must be a non-empty list of fractions in [-1, 1]")
        return v

    @model_validator(mode="after")
    def _decel_non_negative(self) -> ReducedModel:
        if any(f < 0.0 for f in self.decel_fractions):
            raise ValueError("decel_fractions must be >= 0 (the reduced model never accelerates)")
        return self

    @classmethod
    def from_vehicle(cls, params: object, mu: float | None = None, **overrides: object) -> ReducedModel:
        """Limits taken from a `training.sim.vehicle.VehicleParams`."""
        return cls(
            mu=params.friction_nominal if mu is None else mu,  # type: ignore[attr-defined]
            gravity_mps2=params.gravity_mps2,  # type: ignore[attr-defined]
            wheelbase_m=params.wheelbase_m,  # type: ignore[attr-defined]
            max_steer_rad=params.max_steer_rad,  # type: ignore[attr-defined]
            max_decel_fraction=params.abs_force_fraction,  # type: ignore[attr-defined]
            **overrides,
        )

    def actions(self) -> NDArray[np.float64]:
        """[n, 2] of (lateral fraction of the remaining friction, deceleration in m/s^2)."""
        mug = self.mu * self.gravity_mps2
        rows = []
        for fd in self.decel_fractions:
            d = fd * self.max_decel_fraction * mug
            lat = sorted({f for f in self.lateral_fractions}) if d < mug else [0.0]
            rows += [(f, d) for f in lat]
        return np.array(rows, dtype=np.float64)

    def transition(
        self, yaw_rad: ArrayLike, v_mps: ArrayLike, actions: NDArray[np.float64], dt_s: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Exact motion over dt_s for each (yaw, v) x action: (dx, dy, yaw', v'), shapes [..., n_actions].

        Constant deceleration until standstill and constant curvature along the arc.
        """
        yaw = np.asarray(yaw_rad, dtype=np.float64)[..., None]
        v = np.asarray(v_mps, dtype=np.float64)[..., None]
        lat_frac, decel = actions[:, 0], actions[:, 1]
        mug = self.mu * self.gravity_mps2
        ay_max = np.sqrt(np.maximum(mug**2 - decel**2, 0.0))
        kappa_steer = math.tan(self.max_steer_rad) / self.wheelbase_m
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa_fric = np.where(v > 0.0, ay_max / np.maximum(v, 1e-9) ** 2, np.inf)
        kappa = lat_frac * np.minimum(kappa_fric, kappa_steer)
        t_stop = np.where(decel > 0.0, v / np.where(decel > 0.0, decel, 1.0), np.inf)
        t = np.minimum(dt_s, t_stop)
        s = v * t - 0.5 * decel * t**2
        v_next = np.maximum(v - decel * t, 0.0)
        dpsi = kappa * s
        # arc chord in the start heading's frame: s*sinc and s*(1-cos)/dpsi, series near zero
        small = np.abs(dpsi) < 1e-6
        safe = np.where(small, 1.0, dpsi)
        fwd = np.where(small, s * (1.0 - dpsi**2 / 6.0), s * np.sin(safe) / safe)
        lat = np.where(small, s * dpsi / 2.0, s * (1.0 - np.cos(safe)) / safe)
        c, sn = np.cos(yaw), np.sin(yaw)
        out = np.broadcast_arrays(c * fwd - sn * lat, sn * fwd + c * lat, yaw + dpsi, v_next)
        return tuple(np.ascontiguousarray(a) for a in out)  # type: ignore[return-value]


class ValueGrid(BaseModel):
    """Grid of the reduced state. Slice values (x, y, yaw, v) should fall on nodes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    x_range_m: tuple[float, float] = (-32.0, 14.0)
    y_range_m: tuple[float, float] = (-12.0, 12.0)
    xy_step_m: float = Field(0.5, gt=0.0)
    yaw_max_rad: float = Field(1.6, gt=0.0, le=math.pi)
    yaw_step_rad: float = Field(0.05, gt=0.0)
    v_levels_mps: tuple[float, ...] = tuple(float(v) for v in np.arange(0.0, 16.01, 0.5))

    @model_validator(mode="after")
    def _check(self) -> ValueGrid:
        for name in ("x_range_m", "y_range_m"):
            lo, hi = getattr(self, name)
            if not hi - lo >= 4 * self.xy_step_m:
                raise ValueError(f"{name} must span at least 4 xy_step_m, got {lo}..{hi}")
        v = np.asarray(self.v_levels_mps)
        if len(v) < 2 or v[0] != 0.0 or np.any(np.diff(v) <= 0.0):
            raise ValueError("v_levels_mps must start at 0 and increase strictly, with at least 2 levels")
        return self

    def axes(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Interior node coordinates: xs, ys, yaws, vs."""
        s = self.xy_step_m
        xs = self.x_range_m[0] + s * np.arange(round((self.x_range_m[1] - self.x_range_m[0]) / s) + 1)
        ys = self.y_range_m[0] + s * np.arange(round((self.y_range_m[1] - self.y_range_m[0]) / s) + 1)
        n_yaw = round(self.yaw_max_rad / self.yaw_step_rad)
        yaws = self.yaw_step_rad * np.arange(-n_yaw, n_yaw + 1)
        return xs, ys, yaws, np.asarray(self.v_levels_mps, dtype=np.float64)


@dataclass(frozen=True)
class GridValue:
    """Converged V on the grid, V[iv, iyaw, ix, iy] over the padded x/y axes, and how it was made."""

    obstacle: Obstacle
    gamma: float
    dt_s: float
    h_clip_min: float | None
    xs_m: NDArray[np.float64]  # padded
    ys_m: NDArray[np.float64]  # padded
    yaws_rad: NDArray[np.float64]
    vs_mps: NDArray[np.float64]
    values: NDArray[np.float64]
    sweeps: int
    residual: float
    converged: bool

    def __call__(self, x_rel_m: ArrayLike, y_rel_m: ArrayLike, yaw_rad: ArrayLike, v_mps: ArrayLike) -> NDArray[np.float64]:
        """Multilinear interpolation of V; h outside the x/y domain (as in the iteration)."""
        x, y, yaw, v = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (x_rel_m, y_rel_m, yaw_rad, v_mps)))
        if np.any(v < 0.0) or np.any(v > self.vs_mps[-1] + 1e-9):
            raise ValueError(f"speed outside the grid's 0..{self.vs_mps[-1]:g} m/s")
        hx = self.xs_m[1] - self.xs_m[0]
        hy = self.ys_m[1] - self.ys_m[0]
        fx = (x - self.xs_m[0]) / hx
        fy = (y - self.ys_m[0]) / hy
        inside = (fx >= 0) & (fx <= len(self.xs_m) - 1) & (fy >= 0) & (fy <= len(self.ys_m) - 1)
        out = np.asarray(self.obstacle.h(x, y), dtype=np.float64).copy()
        if self.h_clip_min is not None:
            out = np.maximum(out, self.h_clip_min)
        if not inside.any():
            return out
        fx, fy, yaw_i, v_i = fx[inside], fy[inside], yaw[inside], v[inside]
        ix = np.minimum(np.floor(fx).astype(np.int64), len(self.xs_m) - 2)
        iy = np.minimum(np.floor(fy).astype(np.int64), len(self.ys_m) - 2)
        wx, wy = fx - ix, fy - iy
        iyaw, wyaw = _locate(self.yaws_rad, yaw_i)
        iv, wv = _locate(self.vs_mps, v_i)
        acc = np.zeros(len(fx))
        for dv, pv in ((0, 1 - wv), (1, wv)):
            for dw, pw in ((0, 1 - wyaw), (1, wyaw)):
                for dx, px in ((0, 1 - wx), (1, wx)):
                    for dy, py in ((0, 1 - wy), (1, wy)):
                        acc += pv * pw * px * py * self.values[iv + dv, iyaw + dw, ix + dx, iy + dy]
        out[inside] = acc
        return out

    def vh_fn(self, features: ArrayLike) -> NDArray[np.float64]:
        """V_h-network-shaped callable: features[N, 8] in VH_FEATURES order -> V[N].

        Defined only on the reduced model's domain: vy = r = 0 and this grid's obstacle.
        """
        f = np.asarray(features, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != len(VH_FEATURES):
            raise ValueError(f"features must be [N, {len(VH_FEATURES)}] in VH_FEATURES order, got {f.shape}")
        if np.any(f[:, 4] != 0.0) or np.any(f[:, 5] != 0.0):
            raise ValueError("the grid value is defined for vy_mps = yaw_rate_radps = 0 only")
        axes = self.obstacle.semi_axes_m
        if axes is not None and not (np.allclose(f[:, 6], axes[0]) and np.allclose(f[:, 7], axes[1])):
            raise ValueError(f"obstacle_a_m/obstacle_b_m must be this grid's {axes}")
        return self(f[:, 0], f[:, 1], f[:, 2], f[:, 3])


def _locate(nodes: NDArray[np.float64], q: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Lower node index and weight of the upper node, clamped to the axis."""
    q = np.clip(q, nodes[0], nodes[-1])
    i = np.clip(np.searchsorted(nodes, q, side="right") - 1, 0, len(nodes) - 2)
    return i, (q - nodes[i]) / (nodes[i + 1] - nodes[i])


@numba.njit(cache=True)
def _bilinear(plane, x0, y0, px, py):  # noqa: ANN001, ANN202
    return (1.0 - px) * ((1.0 - py) * plane[x0, y0] + py * plane[x0, y0 + 1]) + px * (
        (1.0 - py) * plane[x0 + 1, y0] + py * plane[x0 + 1, y0 + 1]
    )


@numba.njit(cache=True)
def _sweep(values, h, gamma, pad_x, pad_y, iv_lo, wv, iyaw_lo, wyaw, ox, wx, oy, wy, sox, swx, soy, swy):  # noqa: ANN001, ANN202
    """One Gauss-Seidel sweep in place; returns the largest change. Order: speed up, x down
    (successors mostly lie ahead at equal or lower speed, so values propagate within a sweep).
    s* are the offsets/weights of the in-step path samples [n_v, n_yaw, n_a, n_samples]."""
    n_v, n_yaw, n_x, n_y = values.shape
    n_a = iv_lo.shape[2]
    n_s = sox.shape[3]
    change = 0.0
    for iv in range(n_v):
        for ix in range(n_x - pad_x - 1, pad_x - 1, -1):
            for iw in range(n_yaw):
                for iy in range(pad_y, n_y - pad_y):
                    best = np.inf
                    for a in range(n_a):
                        v0 = iv_lo[iv, iw, a]
                        w0 = iyaw_lo[iv, iw, a]
                        x0 = ix + ox[iv, iw, a]
                        y0 = iy + oy[iv, iw, a]
                        pv = wv[iv, iw, a]
                        pw = wyaw[iv, iw, a]
                        px = wx[iv, iw, a]
                        py = wy[iv, iw, a]
                        acc = 0.0
                        for dv in range(2):
                            fv = pv if dv else 1.0 - pv
                            if fv == 0.0:
                                continue
                            for dw in range(2):
                                fw = pw if dw else 1.0 - pw
                                if fw == 0.0:
                                    continue
                                acc += fv * fw * _bilinear(values[v0 + dv, w0 + dw], x0, y0, px, py)
                        if acc >= best:
                            continue  # the path check can only raise it
                        for k in range(n_s):
                            hp = _bilinear(h, ix + sox[iv, iw, a, k], iy + soy[iv, iw, a, k], swx[iv, iw, a, k],
                                           swy[iv, iw, a, k])
                            if hp > acc:
                                acc = hp
                        if acc < best:
                            best = acc
                    hh = h[ix, iy]
                    new = (1.0 - gamma) * hh + gamma * max(hh, best)
                    d = abs(new - values[iv, iw, ix, iy])
                    if d > change:
                        change = d
                    values[iv, iw, ix, iy] = new
    return change


def value_iteration(
    obstacle: Obstacle,
    model: ReducedModel,
    grid: ValueGrid,
    gamma: float,
    dt_s: float,
    h_clip_min: float | None = None,
    path_samples: int = 3,
    tol: float = 1e-6,
    max_sweeps: int = 400,
    progress: bool = False,
) -> GridValue:
    """Iterate the reachability operator at discount gamma (1.0 = undiscounted) to a fixed point.

    dt_s is the decision interval the operator's one step spans: it must match the learner's
    for its gamma to mean the same thing. h_clip_min replaces h by max(h, h_clip_min) as a learner
    that clips h does (for gamma < 1 the magnitude of h moves the zero level; at gamma = 1 it
    does not). path_samples points strictly inside each step are checked for a collision
    (0: only the decision states, as eq 3 reads literally). Starts from V = h (a lower bound
    for gamma = 1).
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    if path_samples < 0:
        raise ValueError(f"path_samples must be >= 0, got {path_samples!r}")
    xs, ys, yaws, vs = grid.axes()
    actions = model.actions()
    dx, dy, yaw_next, v_next = model.transition(yaws[None, :], vs[:, None], actions, dt_s)  # [n_v, n_yaw, n_a]
    # in-step path samples at t = k dt / (n + 1): same action, shorter step
    samples = [model.transition(yaws[None, :], vs[:, None], actions, dt_s * k / (path_samples + 1))[:2]
               for k in range(1, path_samples + 1)]
    sdx = np.stack([d[0] for d in samples], axis=-1) if samples else np.zeros(dx.shape + (0,))
    sdy = np.stack([d[1] for d in samples], axis=-1) if samples else np.zeros(dx.shape + (0,))
    hx = hy = grid.xy_step_m
    pad_x = int(math.ceil(max(np.abs(dx).max(), np.abs(sdx).max(initial=0.0)) / hx)) + 1
    pad_y = int(math.ceil(max(np.abs(dy).max(), np.abs(sdy).max(initial=0.0)) / hy)) + 1
    xs_p = xs[0] + hx * np.arange(-pad_x, len(xs) + pad_x)
    ys_p = ys[0] + hy * np.arange(-pad_y, len(ys) + pad_y)
    h = np.asarray(obstacle.h(xs_p[:, None], ys_p[None, :]), dtype=np.float64)
    if h_clip_min is not None:
        h = np.maximum(h, h_clip_min)
    values = np.broadcast_to(h, (len(vs), len(yaws)) + h.shape).copy()

    iv_lo, wv = _locate(vs, v_next)
    # yaw is clamped at the grid's edge: escapes that need |yaw| > yaw_max are not modelled
    iyaw_lo, wyaw = _locate(yaws, yaw_next)
    fx, fy = dx / hx, dy / hy
    ox = np.floor(fx).astype(np.int64)
    oy = np.floor(fy).astype(np.int64)
    wx, wy = fx - ox, fy - oy
    sox, soy = np.floor(sdx / hx).astype(np.int64), np.floor(sdy / hy).astype(np.int64)
    swx, swy = sdx / hx - sox, sdy / hy - soy

    from tqdm import tqdm

    sweeps, residual = 0, np.inf
    with tqdm(total=max_sweeps, desc=f"grid VI {obstacle.name} γ={gamma:g}", disable=not progress, leave=False) as bar:
        while sweeps < max_sweeps and residual > tol:
            residual = float(
                _sweep(values, h, float(gamma), pad_x, pad_y, iv_lo, wv, iyaw_lo, wyaw, ox, wx, oy, wy,
                       np.ascontiguousarray(sox), np.ascontiguousarray(swx), np.ascontiguousarray(soy),
                       np.ascontiguousarray(swy))
            )
            sweeps += 1
            bar.update(1)
            bar.set_postfix(residual=f"{residual:.2e}")
    return GridValue(
        obstacle=obstacle,
        gamma=float(gamma),
        dt_s=float(dt_s),
        h_clip_min=h_clip_min,
        xs_m=xs_p,
        ys_m=ys_p,
        yaws_rad=yaws,
        vs_mps=vs,
        values=values,
        sweeps=sweeps,
        residual=residual,
        converged=residual <= tol,
    )
