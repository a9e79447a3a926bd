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
    x: ArrayLike, obstacle_xy_m: ArrayLike, obstacle_yaw_rad: ArrayLike
) -> NDArray[np.float64]:
    """Vehicle state x[..., 6] = [X, Y, yaw, vx, vy, r] (global) -> [x_rel, y_rel, yaw_rel, vx, vy, r].

    obstacle_xy_m[..., 2] and obstacle_yaw_rad[...] broadcast against x's leading dims.
    """
    x = np.asarray(x, dtype=np.float64)
    c = np.asarray(obstacle_xy_m, dtype=np.float64)
    psi = np.asarray(obstacle_yaw_rad, dtype=np.float64)
    dx = x[..., 0] - c[..., 0]
    dy = x[..., 1] - c[..., 1]
    cos_p, sin_p = np.cos(psi), np.sin(psi)
    out = np.empty(np.broadcast_shapes(x.shape, c.shape[:-1] + (6,), psi.shape + (6,)))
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


def vh_features(
    x: ArrayLike, obstacle_xy_m: ArrayLike, obstacle_yaw_rad: ArrayLike, a_m: ArrayLike, b_m: ArrayLike
) -> NDArray[np.float64]:
    """Global state + obstacle -> V_h network input [..., len(VH_FEATURES)] in VH_FEATURES order."""
    rel = to_obstacle_frame(x, obstacle_xy_m, obstacle_yaw_rad)
    a = np.broadcast_to(np.asarray(a_m, dtype=np.float64), rel.shape[:-1])
    b = np.broadcast_to(np.asarray(b_m, dtype=np.float64), rel.shape[:-1])
    return np.concatenate([rel, a[..., None], b[..., None]], axis=-1)
