"""The held-path certificate against the project's vehicle model: a path the controller calls
clear (controller/threat.py) is one the car, holding the driver's angle, really drives without
touching the obstacle. The certificate only ever lets the driver alone; it must never be wrong
that way."""

from __future__ import annotations

import numpy as np

from controller.geometry import h_ellipse, to_obstacle_frame
from controller.safety.limits import SteerLimitsConfig
from controller.threat import HeldPathConfig, PathScene, held_path
from training.sim import vehicle

N = 600


def test_a_clear_held_path_is_one_the_car_drives_without_a_collision() -> None:
    rng = np.random.default_rng(7)
    params = vehicle.VehicleParams()
    limits = SteerLimitsConfig()
    cfg = HeldPathConfig()
    vx = rng.uniform(8.0, 16.0, N)
    delta = rng.uniform(-0.04, 0.04, N)
    mu = rng.uniform(0.75, 0.9, N)
    kappa = delta / (limits.wheelbase_m + limits.understeer_gradient_radpmps2 * vx**2)
    # near steady state, with the yaw rate of another angle mixed in (a driver mid-correction)
    r = vx * kappa + rng.normal(0.0, 0.03, N)
    x0 = np.stack([np.zeros(N), np.zeros(N), rng.uniform(-0.1, 0.1, N), vx, rng.normal(0.0, 0.1, N), r], axis=1)
    a = rng.uniform(3.0, 8.0, N)
    b = rng.uniform(1.5, 4.5, N)
    obstacle_xy = np.stack([rng.uniform(10.0, 40.0, N), rng.uniform(-9.0, 9.0, N)], axis=1)
    obstacle_yaw = rng.uniform(-0.3, 0.3, N)
    clear = np.array([
        held_path(cfg, PathScene(tuple(x0[i]), (*obstacle_xy[i], obstacle_yaw[i], a[i], b[i]), (0.0, 0.0), float(mu[i]),
                                 limits.wheelbase_m, limits.understeer_gradient_radpmps2), float(delta[i])).clear
        for i in range(N)
    ])  # fmt: skip
    # both answers are common in this sample, so the check below sees many clear paths near the edge
    assert 0.3 * N < clear.sum() < 0.8 * N

    x = x0.copy()
    u = np.stack([delta, np.zeros(N)], axis=1)  # the angle held, no torque: the car coasts
    dt = 0.01
    h_max = np.full(N, -np.inf)
    for _ in range(int(round(cfg.horizon_s / dt))):
        x = vehicle.step(x, u, params, dt, mu=mu)
        rel = to_obstacle_frame(x, obstacle_xy, obstacle_yaw)
        h_max = np.maximum(h_max, h_ellipse(rel[:, 0], rel[:, 1], a, b))
    collided = h_max >= 0.0
    assert collided.sum() > 0.1 * N  # the sample has collisions for the certificate to miss
    assert not np.any(clear & collided), np.flatnonzero(clear & collided)
