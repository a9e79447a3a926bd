"""Obstacle geometry shared by the runtime and training: the obstacle frame,
the network feature order, and the constraint function h(x).

Sign convention (paper Definition 1, used everywhere in this project):
h(x) >= 0 is a collision, h(x) < 0 is safe. The paper's eq 12 writes the ellipse
with the opposite sign; h here is its negation, so that V_h > 0 is the CARS.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

# Inputs of the V_h network, in order. The vehicle pose is expressed in the obstacle
# frame (origin at the ellipse centre, x along its major axis); velocities are body frame.
VH_FEATURES: tuple[str, ...] = (
    "x_rel_m",
    "y_rel_m",
    "yaw_rel_rad",
    "vx_mps",
    "vy_mps",
    "yaw_rate_radps",
    "obstacle_a_m",
    "obstacle_b_m",
)
# Q_h takes the state features followed by the action u = [delta_f, total wheel torque].
QH_FEATURES: tuple[str, ...] = VH_FEATURES + ("delta_f_rad", "torque_nm")
# Policy input, the paper's eq 31 state s = [x, V_h, CAA, CAI, gamma, u_d, u_m]: the state
# features, the authority quantities, the driver action and the machine action of the previous tick.
POLICY_FEATURES: tuple[str, ...] = VH_FEATURES + (
    "vh",
    "caa",
    "cai",
    "gamma",
    "delta_d_rad",
    "torque_d_nm",
    "u_m_prev_rad",
)

FEATURE_UNITS: dict[str, str] = {
    "x_rel_m": "m",
    "y_rel_m": "m",
    "yaw_rel_rad": "rad",
    "vx_mps": "m/s",
    "vy_mps": "m/s",
    "yaw_rate_radps": "rad/s",
    "obstacle_a_m": "m",
    "obstacle_b_m": "m",
    "delta_f_rad": "rad",
    "torque_nm": "N*m",
    "vh": "1",
    "caa": "1",
    "cai": "1",
    "gamma": "1",
    "delta_d_rad": "rad",
    "torque_d_nm": "N*m",
    "u_m_prev_rad": "rad",
}


def wrap_angle(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Wrap to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def to_obstacle_frame(
    x: ArrayLike,
    obstacle_xy_m: ArrayLike,
    obstacle_yaw_rad: ArrayLike,
    out: NDArray[np.floating] | None = None,
) -> NDArray[np.float64]:
    """Vehicle state x[..., 6] = [X, Y, yaw, vx, vy, r] (global) -> [x_rel, y_rel, yaw_rel, vx, vy, r].

    obstacle_xy_m[..., 2] and obstacle_yaw_rad[...] broadcast against x's leading dims.
    `out`: an array of the result's shape to write into (the 100 Hz loop's pre-allocated buffer);
    the values are computed in float64 either way.
    """
    x = np.asarray(x, dtype=np.float64)
    c = np.asarray(obstacle_xy_m, dtype=np.float64)
    psi = np.asarray(obstacle_yaw_rad, dtype=np.float64)
    if out is None:
        out = np.empty(np.broadcast_shapes(x.shape, c.shape[:-1] + (6,), psi.shape + (6,)))
    dx = x[..., 0] - c[..., 0]
    dy = x[..., 1] - c[..., 1]
    cos_p, sin_p = np.cos(psi), np.sin(psi)
    out[..., 0] = cos_p * dx + sin_p * dy
    out[..., 1] = -sin_p * dx + cos_p * dy
    out[..., 2] = wrap_angle(x[..., 2] - psi)
    out[..., 3:6] = x[..., 3:6]
    return out


def h_ellipse(x_rel_m: ArrayLike, y_rel_m: ArrayLike, a_m: ArrayLike, b_m: ArrayLike) -> NDArray[np.float64]:
    """h = 1 - (x/a)^2 - (y/b)^2 for the vehicle CG in the obstacle frame: >= 0 inside the ellipse."""
    x = np.asarray(x_rel_m, dtype=np.float64)
    y = np.asarray(y_rel_m, dtype=np.float64)
    return 1.0 - (x / np.asarray(a_m)) ** 2 - (y / np.asarray(b_m)) ** 2


def h_ellipse_rate(
    x_rel_m: ArrayLike, y_rel_m: ArrayLike, vel_x_mps: ArrayLike, vel_y_mps: ArrayLike, a_m: ArrayLike, b_m: ArrayLike
) -> NDArray[np.float64]:
    """dh/dt of h_ellipse for a CG moving at (vel_x, vel_y) in the obstacle frame [1/s]."""
    x = np.asarray(x_rel_m, dtype=np.float64)
    y = np.asarray(y_rel_m, dtype=np.float64)
    a = np.asarray(a_m)
    b = np.asarray(b_m)
    return -2.0 * (x * np.asarray(vel_x_mps) / a**2 + y * np.asarray(vel_y_mps) / b**2)


def vh_features(
    x: ArrayLike,
    obstacle_xy_m: ArrayLike,
    obstacle_yaw_rad: ArrayLike,
    a_m: ArrayLike,
    b_m: ArrayLike,
    out: NDArray[np.floating] | None = None,
) -> NDArray[np.float64]:
    """Global state + obstacle -> V_h network input [..., len(VH_FEATURES)] in VH_FEATURES order.

    a_m and b_m broadcast against the state's leading dims. `out`: an array of the result's
    shape to write into (the loop passes a pre-allocated one: no allocation per tick).
    """
    if out is None:
        rel = to_obstacle_frame(x, obstacle_xy_m, obstacle_yaw_rad)
        out = np.empty(rel.shape[:-1] + (len(VH_FEATURES),))
        out[..., :6] = rel
    else:
        to_obstacle_frame(x, obstacle_xy_m, obstacle_yaw_rad, out=out[..., :6])
    out[..., 6] = a_m
    out[..., 7] = b_m
    return out
