"""A geometric stand-in for the learned reachability value V_h(x).

THIS IS A PROXY, NOT THE PAPER'S V_h. The paper learns V_h from data (section III.A); until
that network exists the driver model and the episode runner call this function through the
same interface, `vh_fn(features[..., len(VH_FEATURES)]) -> vh[...]`, so the network plugs in
unchanged later.

Idea: a point mass that can accelerate at mu*g in any direction (friction circle) tries a
fan of single escape manoeuvres from the current state, starting now: constant acceleration
at an angle alpha between full braking (alpha = 0) and a full swerve (alpha = 90 deg) to either
side, in the frame of its current velocity, until it stops or has passed the obstacle.
Along each path it measures the signed clearance `penetration(x, y)` to the ellipse, in metres:
half-width of the ellipse at x minus |y| where |x| <= a (positive inside), and -(|x| - a) - |y|
beyond the tips. A manoeuvre's shortfall is its worst (largest) penetration; the crash counts as
unavoidable when every manoeuvre hits, so

    V_h = clip(scale * min over manoeuvres of shortfall, vh_min, vh_max).

Every path starts at the current position, so V_h >= scale * penetration(now): like the true
value (the maximum of h over the best future), it never calls a state safer than it is now.
The sign is the point of the proxy; its magnitude is a clearance in metres times `scale`.

Sign convention as the learned V_h (Definition 1): V_h > 0 is the CARS, V_h < 0 safe, more
negative is safer. With scale = 2 /m an 8x5 m obstacle whose edge is 15 m ahead of a car at
12.5 m/s gives V_h of about -10, and V_h crosses 0 some 9 m before the edge, so the paper's
interesting range [-15, 0] spans the seconds in which avoiding is still possible.

Limits (why it is only a proxy): the point mass ignores yaw and tire lag (optimistic) and
tries only constant-direction manoeuvres (pessimistic). The obstacle is taken as static, as the
network's features carry no obstacle velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from controller.geometry import VH_FEATURES

F64 = NDArray[np.float64]

_X, _Y, _PSI, _VX, _VY, _A, _B = (
    VH_FEATURES.index(n) for n in ("x_rel_m", "y_rel_m", "yaw_rel_rad", "vx_mps", "vy_mps", "obstacle_a_m", "obstacle_b_m")
)
_MIN_SPEED_MPS = 0.1  # below this the car is taken as standing: no manoeuvre brings it anywhere


@dataclass(frozen=True, eq=False)
class GeometricVh:
    """Callable V_h proxy. `mu` is a scalar or an array that broadcasts against the features'
    leading dimensions (one friction value per episode)."""

    mu: float | F64 = 0.85
    scale_per_m: float = 2.0
    vh_min: float = -30.0  # the value of "nothing ahead": bounded as a network output would be
    vh_max: float = 10.0
    n_angles: int = 4  # manoeuvre angles from full braking to full swerve, both sides
    n_samples: int = 24  # points along each manoeuvre's path
    gravity_mps2: float = 9.81
    _fan: tuple[F64, F64, F64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mu = np.asarray(self.mu, dtype=np.float64)
        if not (np.all(np.isfinite(mu)) and np.all(mu > 0.0)):
            raise ValueError(f"GeometricVh.mu must be finite and > 0, got {self.mu!r}")
        if not self.scale_per_m > 0.0:
            raise ValueError(f"GeometricVh.scale_per_m must be > 0, got {self.scale_per_m!r}")
        if not self.vh_min < 0.0 < self.vh_max:
            raise ValueError(f"GeometricVh needs vh_min < 0 < vh_max, got {self.vh_min!r}, {self.vh_max!r}")
        if self.n_angles < 2 or self.n_samples < 4:
            raise ValueError(f"GeometricVh needs n_angles >= 2 and n_samples >= 4, got {self.n_angles}, {self.n_samples}")
        alpha = np.linspace(0.0, 0.5 * np.pi, self.n_angles)
        # one braking path, then each steering angle to the left and to the right
        angle = np.concatenate([alpha[:1], alpha[1:], alpha[1:]])
        side = np.concatenate([[0.0], np.ones(self.n_angles - 1), -np.ones(self.n_angles - 1)])
        along = np.where(np.isclose(angle, 0.5 * np.pi), 0.0, np.cos(angle))  # exact 0 for the pure swerve
        lateral = side * np.sin(angle)
        frac = np.linspace(0.0, 1.0, self.n_samples)
        object.__setattr__(self, "_fan", (along, lateral, frac))

    def shortfall_m(self, features: ArrayLike) -> F64:
        """min over the escape manoeuvres of the worst penetration into the ellipse, metres."""
        f = np.asarray(features, dtype=np.float64)
        if f.ndim == 0 or f.shape[-1] != len(VH_FEATURES):
            raise ValueError(f"features must have last dimension {len(VH_FEATURES)} (VH_FEATURES), got {f.shape}")
        lead = f.shape[:-1]
        mu = np.asarray(self.mu, dtype=np.float64)
        try:
            mu_flat = np.ascontiguousarray(np.broadcast_to(mu, lead)).reshape(-1)
        except ValueError:
            raise ValueError(f"GeometricVh.mu of shape {mu.shape} does not broadcast to features {lead}") from None
        out = np.empty(mu_flat.shape[0])
        _shortfall_kernel(np.ascontiguousarray(f.reshape(-1, f.shape[-1])), mu_flat, *self._fan, self.gravity_mps2, out)
        return out.reshape(lead)

    def __call__(self, features: ArrayLike) -> F64:
        return np.clip(self.scale_per_m * self.shortfall_m(features), self.vh_min, self.vh_max)


def penetration(x: ArrayLike, y: ArrayLike, a: ArrayLike, b: ArrayLike) -> F64:
    """Signed lateral clearance to the ellipse, metres: > 0 inside (h > 0 there), < 0 outside."""
    return _pen_vec(*(np.asarray(v, dtype=np.float64) for v in (x, y, a, b)))


@numba.njit(cache=True)
def _pen(x, y, a, b):  # noqa: ANN001, ANN202 - numba kernel
    ax = abs(x)
    if ax <= a:
        return b * math.sqrt(max(1.0 - (x / a) ** 2, 0.0)) - abs(y)
    return a - ax - abs(y)


@numba.vectorize(cache=True)
def _pen_vec(x, y, a, b):  # noqa: ANN001, ANN202 - numba ufunc
    return _pen(x, y, a, b)


@numba.njit(cache=True)
def _shortfall_kernel(f, mu, along, lateral, frac, g, out):  # noqa: ANN001, ANN202 - numba kernel
    n_mu = mu.shape[0]
    for i in range(f.shape[0]):
        x, y, a, b = f[i, _X], f[i, _Y], f[i, _A], f[i, _B]
        vx, vy = f[i, _VX], f[i, _VY]
        accel = mu[i if n_mu > 1 else 0] * g
        now = _pen(x, y, a, b)  # every path starts here
        speed = math.hypot(vx, vy)
        if speed <= _MIN_SPEED_MPS:
            out[i] = now
            continue
        course = f[i, _PSI] + math.atan2(vy, vx)  # direction of travel in the obstacle frame
        dx, dy = math.cos(course), math.sin(course)
        # Horizon: until the path stops or its along-track position passes the obstacle's far
        # end (no point of the ellipse lies further than max(a, b) from its centre).
        remaining = max(max(a, b) - (x * dx + y * dy), 0.0)
        best = math.inf
        for m in range(along.shape[0]):
            decel = accel * along[m]
            reach = speed * speed - 2.0 * decel * remaining
            if reach > 0.0:
                t_end = 2.0 * remaining / (speed + math.sqrt(reach))
            else:
                t_end = speed / decel
            worst = now
            for k in range(1, frac.shape[0]):
                t = t_end * frac[k]
                s_along = speed * t - 0.5 * decel * t * t
                s_lat = 0.5 * accel * lateral[m] * t * t
                p = _pen(x + dx * s_along - dy * s_lat, y + dy * s_along + dx * s_lat, a, b)
                if p > worst:
                    worst = p
                    if worst >= best:  # cannot beat the best manoeuvre so far
                        break
            best = min(best, worst)
        out[i] = best
