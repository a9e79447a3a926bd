"""The project's glue around the generic SAC loop: the reachability env, the reachability-aware
critic initialisation (section IV.D; the mapping is described in training/rl/sac.py), one run
from args to a result summary (used by `reachsteer train-rl` and by the sweep)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from controller.authority import blend
from controller.geometry import NOMINAL_FRICTION_MU, POLICY_FEATURES, POSE_FEATURES
from training.rl.env import EnvConfig, ReachSteerVectorEnv, _Networks, steering_limit_rad
from training.rl.sac import Agent, Args, CriticInit, TrainResult, pretrain_target_critics, train

_COL = POLICY_FEATURES.index


def env_config(args: Args) -> EnvConfig:
    return EnvConfig(method=args.method, models_dir=args.models_dir or None, scenario={"kind": args.scenario})  # type: ignore[arg-type]


def make_vector_env(args: Args) -> ReachSteerVectorEnv:
    return ReachSteerVectorEnv(args.num_envs, env_config(args))


def reach_labels(nets: _Networks, cfg: EnvConfig, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """-k_hc * sigmoid((Q_h(x, u_f) - k_sf2) / d0) for eq 31 states and actions in [-1, 1]:
    x = s[:8], u_f = blend(gamma, a * max_angle, delta_d) (eq 11), the driver's torque. The eq 31
    state carries no obstacle velocity or friction: the labels take a static obstacle at the
    nominal friction (what the avoidance data of section IV.D is); a network without those inputs
    ignores them."""
    p = cfg.reward
    u_m = actions[:, 0].astype(np.float64) * steering_limit_rad(cfg)
    u_f = blend(states[:, _COL("gamma")], u_m, states[:, _COL("delta_d_rad")])
    n = len(POSE_FEATURES)
    x = np.column_stack([states[:, :n], np.zeros(len(states)), np.full(len(states), NOMINAL_FRICTION_MU)])
    q = nets.qh(x, u_f, states[:, _COL("torque_d_nm")])
    return -p.k_hc / (1.0 + np.exp(-(q - p.k_sf2) / p.d0))


def reach_critic_init(args: Args, cfg: EnvConfig) -> CriticInit:
    if cfg.method != "reach":
        raise ValueError(f"--reach-init needs method 'reach' (its state carries gamma and u_d), got {cfg.method!r}")
    nets = _Networks(cfg.models_dir)

    def init(agent: Agent, obs: np.ndarray, rng: np.random.Generator) -> dict[str, float]:
        states = np.repeat(obs, args.pretrain_actions, axis=0)
        actions = rng.uniform(-1.0, 1.0, size=(states.shape[0], 1)).astype(np.float32)
        labels = reach_labels(nets, cfg, states, actions)
        mse = pretrain_target_critics(agent, states, actions, labels, args.pretrain_steps, rng)
        return {"reach_init_mse": mse, "reach_init_rows": float(labels.size), "reach_init_label_mean": float(labels.mean())}

    return init


def run(args: Args) -> TrainResult:
    cfg = env_config(args)
    init = reach_critic_init(args, cfg) if args.reach_init else None
    return train(args, make_vector_env, init)


def summary(args: Args, res: TrainResult) -> dict[str, Any]:
    """JSON-ready: the args, the counters and the learning curve of one run."""
    return {"args": dataclasses.asdict(args), "global_step": res.global_step, "episodes": res.episodes,
            "cars_entries": res.cars_entries, "wall_s": res.wall_s, "metrics": res.metrics,
            "curve": res.log_rows}  # fmt: skip
