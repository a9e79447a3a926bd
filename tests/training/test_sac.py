"""SAC learns a small problem, resumes from its checkpoint, and pre-trains only the target critics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from training.rl.sac import Args, field_docs, make_agent, pretrain_target_critics, train

HORIZON = 40


class PointVectorEnv(gym.vector.VectorEnv):
    """1-D point, x' = x + 0.1 a, reward -x^2 per step, start uniform in [-1, 1], 40 steps.
    Holding still scores -12.9 on the evaluation starts, the greedy optimum (full speed to 0) -0.62."""

    def __init__(self, n: int) -> None:
        self.num_envs = n
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        self.rng = np.random.default_rng(seed)
        self.x = self.rng.uniform(-1, 1, self.num_envs)
        self.t = np.zeros(self.num_envs, dtype=int)
        self.ret = np.zeros(self.num_envs)
        return self.x[:, None].astype(np.float32), {}

    def step(self, a: np.ndarray) -> tuple:
        self.x = self.x + 0.1 * np.clip(a[:, 0], -1, 1)
        r = -self.x**2
        self.ret += r
        self.t += 1
        trunc = self.t >= HORIZON
        term = np.zeros(self.num_envs, dtype=bool)
        obs = self.x[:, None].astype(np.float32)
        info: dict[str, Any] = {}
        if trunc.any():
            rows = np.flatnonzero(trunc)
            info = {"final_obs": obs.copy(), "_final_obs": trunc.copy(),
                    "episodes": [(int(i), {"return": float(self.ret[i])}) for i in rows]}
            self.x[rows] = self.rng.uniform(-1, 1, rows.size)
            self.t[rows] = 0
            self.ret[rows] = 0.0
            obs = self.x[:, None].astype(np.float32)
        return obs, r, term, trunc, info


def _evaluate(actor: torch.nn.Module, seed: int = 123) -> float:
    env = PointVectorEnv(64)
    obs, _ = env.reset(seed=seed)
    total = np.zeros(64)
    for _ in range(HORIZON):
        with torch.no_grad():
            a = actor.get_action(torch.from_numpy(obs))[2].numpy()
        obs, r, *_ = env.step(a)
        total += r
    return float(total.mean())


def _args(tmp_path: Path, **kw: Any) -> Args:
    base = dict(seed=3, total_timesteps=6000, num_envs=8, learning_starts=800, updates_per_step=1, gamma=0.95,
                hidden=64, batch_size=128, log_every=1000, checkpoint_every=3000, out_dir=str(tmp_path),
                progress=False)  # fmt: skip
    base.update(kw)
    return Args(**base)


def test_sac_learns_the_point_problem(tmp_path: Path) -> None:
    res = train(_args(tmp_path), lambda a: PointVectorEnv(a.num_envs))
    score = _evaluate(res.agent.actor)
    assert score > -3.0, score  # stated bound: holding still -12.9, optimum -0.62 (this seed reaches -0.96)
    rows = (tmp_path / "progress.csv").read_text().splitlines()
    assert rows[0].startswith("global_step,episodes,episodic_return")
    assert len(rows) == 1 + 6 and np.isfinite(res.agent.alpha)


def test_resume_continues_from_the_checkpoint(tmp_path: Path) -> None:
    train(_args(tmp_path, total_timesteps=3000), lambda a: PointVectorEnv(a.num_envs))
    res = train(_args(tmp_path, total_timesteps=4000, resume=True), lambda a: PointVectorEnv(a.num_envs))
    assert res.global_step == 4000 and res.log_rows[0]["global_step"] == 1000  # the log so far came back


def test_pretraining_touches_only_the_target_critics() -> None:
    agent = make_agent(Args(hidden=32), 3, 1)
    before = {k: [p.clone() for p in m.parameters()] for k, m in agent.modules().items()}
    rng = np.random.default_rng(0)
    s, a = rng.normal(size=(500, 3)), rng.uniform(-1, 1, size=(500, 1))
    y = -5.0 / (1.0 + np.exp(-2.0 * s[:, 0]))  # a smooth safety-like label
    mse = pretrain_target_critics(agent, s, a, y, steps=300, rng=rng)
    assert mse < 0.1 * np.var(y)
    for k, m in agent.modules().items():
        changed = any(not torch.equal(p, q) for p, q in zip(m.parameters(), before[k]))
        assert changed == k.endswith("_target"), k


def test_every_arg_has_a_docstring() -> None:
    docs = field_docs(Args)
    assert set(docs) == {f for f in Args.__dataclass_fields__} and all(docs.values())
