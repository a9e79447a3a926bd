"""The env computes what the controller computes: the same episode fed to the real controller
(`controller.loop.Controller` with action_source = "policy") on python-can's virtual bus, tick
by tick. Differences come only from the DBC's quantisation of the inputs (1 cm, 1e-4 rad, ...)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from controller.config import parse_config
from controller.models import load_models
from tests.controller.vehicle import Rig
from training.rl.env import EnvConfig, ReachSteerEnv, _Cars
from training.rl.evaluate import onnx_policy
from training.rl.export import export_policy
from training.rl.sac import Actor, Args


def _feed(rig: Rig, cars: _Cars, valid: int) -> None:
    x, v = cars.x[0], rig.vehicle.values
    obstacle = cars.scen.obstacle(cars.tick * 0.01)
    v["INS_Pose"].update(x_m=x[0], y_m=x[1])
    v["INS_Motion"].update(yaw_rad=x[2], vx_mps=x[3], vy_mps=x[4], yaw_rate_radps=x[5])
    v["DRIVER_Input"].update(delta_d_rad=cars.u_d[0, 0], torque_d_nm=cars.u_d[0, 1])
    v["SBW_Feedback"].update(delta_f_actual_rad=cars.measured[0], sbw_status=1)
    v["PERCEPTION_ObstacleCentre"].update(obstacle_x_m=obstacle.xy_m[0, 0], obstacle_y_m=obstacle.xy_m[0, 1],
                                          obstacle_valid=valid)  # fmt: skip
    v["PERCEPTION_ObstacleShape"].update(obstacle_yaw_rad=0.0, obstacle_a_m=obstacle.a_m[0],
                                         obstacle_b_m=obstacle.b_m[0], obstacle_valid=valid)  # fmt: skip
    vx_obstacle = float(np.broadcast_to(obstacle.vx_mps, (1,))[0])
    v["PERCEPTION_ObstacleMotion"].update(obstacle_vx_mps=vx_obstacle, obstacle_vy_mps=0.0, obstacle_valid=valid)
    v["ESC_Friction"].update(friction_mu=float(cars.scen.mu[0]), friction_valid=1)  # the episode's, as the env's V_h


def test_env_matches_the_controller_on_the_bus(tmp_path: Path) -> None:
    torch.manual_seed(3)
    actor = Actor(15, 1, 32)
    actor.norm.fit(np.random.default_rng(0).normal(0.0, 5.0, size=(100, 15)))
    export_policy(actor, Args(hidden=32), tmp_path)
    models = load_models(tmp_path, require_policy=True)
    cfg = parse_config({"bus": {"interface": "virtual", "channel": "unused"},
                        "models": {"dir": str(tmp_path), "action_source": "policy"}})  # fmt: skip
    rig = Rig(models, cfg)
    env = ReachSteerEnv(EnvConfig(models_dir=str(tmp_path), scenario={"gap_m": (22.0, 22.0), "duration_s": 4.0}))
    obs, _ = env.reset(seed=4)
    cars = env.cars
    _feed(rig, cars, valid=0)  # healthy and armed, no obstacle yet: the policy's history starts afresh
    rig.run(cfg.safety.modes.recovery_ticks + 10)
    policy = onnx_policy(tmp_path)
    mode_mismatch, active_ticks = 0, 0
    try:
        for k in range(400):
            _feed(rig, cars, valid=1)
            out = rig.tick()
            action = policy(obs[None], cars)
            assert abs(out.vh - cars.vh[0]) < 0.05, k
            # CAI within 0.03: where it falls to 0 it moves by up to 0.27 a tick (the networks with their safety
            # margin, tick 28: 0.46 -> 0.19), and the DBC's quantisation of the state moves V_h by up to 3e-3
            assert abs(out.cai - cars.cai[0]) < 0.03 and abs(out.caa - cars.caa[0]) < 0.01, k
            assert abs(out.u_m_rad - 0.5 * float(action[0, 0])) < 2e-3, k
            obs, _, term, trunc, _ = env.step(action[0])
            env_active = cars.layers[0].mode.name == "ACTIVE"
            if out.active != env_active:
                mode_mismatch += 1
            elif out.active:
                active_ticks += 1
                assert abs(out.command_angle_rad - cars.measured[0]) < 2e-3, k
            if term or trunc:
                break
    finally:
        rig.close()
    assert active_ticks > 50 and mode_mismatch <= 2
