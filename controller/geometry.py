"""Obstacle geometry shared by the runtime and training: the obstacle frame,
the network feature order, and the constraint function h(x).

Sign convention (paper Definition 1, used everywhere in this project):
h(x) >= 0 is a collision, h(x) < 0 is safe. The paper's eq 12 writes the ellipse
with the opposite sign; h here is its negation, so that V_h > 0 is the CARS.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

# The vehicle pose in the obstacle frame (origin at the ellipse centre, x along its major
# axis); velocities body frame; the ellipse's semi-axes. The inputs of the first networks.
POSE_FEATURES: tuple[str, ...] = (
    "x_rel_m",
    "y_rel_m",
    "yaw_rel_rad",
    "vx_mps",
    "vy_mps",
    "yaw_rate_radps",
    "obstacle_a_m",
    "obstacle_b_m",
)
# Everything the runtime can supply about the state, in the order of its state vector
# (`state_features`): the pose features, the obstacle's velocity over the ground expressed in
# the obstacle frame (x along its major axis; a lead car driving ahead has obstacle_vx > 0)
# and the tyre-road friction coefficient in use (estimate, or the configured nominal value).
STATE_FEATURES: tuple[str, ...] = POSE_FEATURES + ("obstacle_vx_mps", "obstacle_vy_mps", "friction_mu")
# Inputs of the V_h network, in order (what training produces). The obstacle's lateral velocity
# is on the CAN contract but not a network input: the data's obstacles move along their major
# axis only (lead cars), so the networks have never seen it vary.
VH_FEATURES: tuple[str, ...] = POSE_FEATURES + ("obstacle_vx_mps", "friction_mu")
# Q_h takes the state features followed by the action u = [delta_f, total wheel torque].
ACTION_FEATURES: tuple[str, ...] = ("delta_f_rad", "torque_nm")
QH_FEATURES: tuple[str, ...] = VH_FEATURES + ACTION_FEATURES
# Policy input, the paper's eq 31 state s = [x, V_h, CAA, CAI, gamma, u_d, u_m]: the state
# features, the authority quantities, the driver action and the machine action of the previous tick.
# (The pose features: the RL agent's networks are trained on those.)
POLICY_EXTRA_FEATURES: tuple[str, ...] = (
    "vh",
    "caa",
    "cai",
    "gamma",
    "delta_d_rad",
    "torque_d_nm",
    "u_m_prev_rad",
)
POLICY_FEATURES: tuple[str, ...] = POSE_FEATURES + POLICY_EXTRA_FEATURES

# The friction the networks are given while no estimate is available: the middle of the data's
# range (0.7-0.95) and the scenarios' default. The controller's is `models.nominal_friction_mu`.
NOMINAL_FRICTION_MU = 0.85

FEATURE_UNITS: dict[str, str] = {
    "x_rel_m": "m",
    "y_rel_m": "m",
    "yaw_rel_rad": "rad",
    "vx_mps": "m/s",
    "vy_mps": "m/s",
    "yaw_rate_radps": "rad/s",
    "obstacle_a_m": "m",
    "obstacle_b_m": "m",
    "obstacle_vx_mps": "m/s",
    "obstacle_vy_mps": "m/s",
    "friction_mu": "1",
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


class ObstacleFrame(NamedTuple):
    """One description of an ellipse obstacle: the heading of its x axis, the semi-axes along and
    across it, and its velocity over the ground in that frame."""

    yaw_rad: float
    a_m: float
    b_m: float
    vel_mps: tuple[float, float]


def nearest_frame(vehicle_yaw_rad: float, frame: ObstacleFrame) -> ObstacleFrame:
    """The same ellipse and velocity in the one of its four equivalent frames (the heading turned by
    k quarter turns, the semi-axes swapped for odd k) whose x axis lies nearest the vehicle's heading:
    |yaw_rel| <= pi/4. An ellipse is symmetric under a half turn and, with its axes swapped, under a
    quarter turn, so nothing about the obstacle changes; but the networks' data have the obstacle's x
    axis along the car's heading (yaw_rel within 0.35 rad), and a perception stack may report the
    heading of the major axis across the lane (pi/2) or of an oncoming car (pi). The frame as given
    where it already is the nearest (k = 0)."""
    if not (math.isfinite(vehicle_yaw_rad) and math.isfinite(frame.yaw_rad)):
        return frame  # round() cannot take NaN; the networks' inputs reject it downstream anyway
    k = round(math.remainder(vehicle_yaw_rad - frame.yaw_rad, 2.0 * math.pi) / (0.5 * math.pi))  # the tick's path: floats
    if k == 0:
        return frame
    vx, vy = frame.vel_mps
    # components in a frame turned by +k quarter turns: R(-k pi/2) applied to (vx, vy)
    vel = {1: (vy, -vx), 2: (-vx, -vy), -1: (-vy, vx), -2: (-vx, -vy)}[k]
    a, b = (frame.b_m, frame.a_m) if k % 2 else (frame.a_m, frame.b_m)
    return ObstacleFrame(float(wrap_angle(frame.yaw_rad + k * 0.5 * np.pi)), a, b, vel)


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


def obstacle_frame_velocity(
    vel_x_mps: ArrayLike, vel_y_mps: ArrayLike, obstacle_yaw_rad: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """An obstacle's velocity over the ground, test-track frame -> its own frame (x along its
    major axis): what PERCEPTION_ObstacleMotion carries and the networks take (obstacle_vx_mps)."""
    psi = np.asarray(obstacle_yaw_rad, dtype=np.float64)
    vx = np.asarray(vel_x_mps, dtype=np.float64)
    vy = np.asarray(vel_y_mps, dtype=np.float64)
    cos_p, sin_p = np.cos(psi), np.sin(psi)
    return cos_p * vx + sin_p * vy, -sin_p * vx + cos_p * vy


def _pose_features(
    x: ArrayLike, obstacle_xy_m: ArrayLike, obstacle_yaw_rad: ArrayLike, a_m: ArrayLike, b_m: ArrayLike,
    n_features: int, out: NDArray[np.floating] | None,
) -> NDArray[np.float64]:
    """The POSE_FEATURES columns (the first 8) of a feature array of n_features columns."""
    if out is None:
        rel = to_obstacle_frame(x, obstacle_xy_m, obstacle_yaw_rad)
        out = np.empty(rel.shape[:-1] + (n_features,))
        out[..., :6] = rel
    else:
        to_obstacle_frame(x, obstacle_xy_m, obstacle_yaw_rad, out=out[..., :6])
    out[..., 6] = a_m
    out[..., 7] = b_m
    return out


def vh_features(
    x: ArrayLike,
    obstacle_xy_m: ArrayLike,
    obstacle_yaw_rad: ArrayLike,
    a_m: ArrayLike,
    b_m: ArrayLike,
    *,
    obstacle_vx_mps: ArrayLike,
    friction_mu: ArrayLike,
    out: NDArray[np.floating] | None = None,
) -> NDArray[np.float64]:
    """Global state + obstacle -> V_h network input [..., len(VH_FEATURES)] in VH_FEATURES order.

    a_m, b_m, obstacle_vx_mps (the obstacle's velocity along its major axis, over the ground)
    and friction_mu broadcast against the state's leading dims. `out`: an array of the
    result's shape to write into.
    """
    out = _pose_features(x, obstacle_xy_m, obstacle_yaw_rad, a_m, b_m, len(VH_FEATURES), out)
    out[..., 8] = obstacle_vx_mps
    out[..., 9] = friction_mu
    return out


def state_features(
    x: ArrayLike,
    obstacle_xy_m: ArrayLike,
    obstacle_yaw_rad: ArrayLike,
    a_m: ArrayLike,
    b_m: ArrayLike,
    obstacle_vel_mps: tuple[float, float],
    friction_mu: float,
    out: NDArray[np.floating] | None = None,
) -> NDArray[np.float64]:
    """The runtime's state vector [..., len(STATE_FEATURES)] in STATE_FEATURES order; each
    network takes its own columns of it (`models.Inference`). obstacle_vel_mps: the obstacle's
    velocity over the ground in its own frame (x along the major axis, y across).
    `out`: the loop's pre-allocated buffer (no allocation per tick)."""
    out = _pose_features(x, obstacle_xy_m, obstacle_yaw_rad, a_m, b_m, len(STATE_FEATURES), out)
    out[..., 8] = obstacle_vel_mps[0]
    out[..., 9] = obstacle_vel_mps[1]
    out[..., 10] = friction_mu
    return out
