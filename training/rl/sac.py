"""Soft Actor-Critic for the machine action (paper section IV.D), CleanRL's single-file structure
(sac_continuous_action.py): args, networks, replay buffer, one training loop.

- Twin critics Q1, Q2 with target networks (polyak tau), the clipped double-Q soft Bellman target
  (eq 38); the actor minimises alpha * log pi - min Q (eq 39); alpha (the paper's epsilon) is
  tuned automatically toward the target entropy -|A| * target_entropy_scale.
- Reachability-aware initialisation (`--reach-init`, the default; `--no-reach-init` is the
  ablation): only the *target* critics are pre-trained, the online critics start at random. The
  reachability pair (x, u) maps to the RL pair (s, u_m) as follows: x is s's first eight columns
  (the obstacle-frame state and envelope, geometry.VH_FEATURES: the same features Q_h takes), u
  is the front-wheel angle the car would get for the action, the controller's blend (eq 11)
  u_f = gamma * u_m + (1 - gamma) * delta_d with s's own gamma and driver angle (u_f = delta_d
  when gamma = 0: not intervening), and the driver's torque from s. The regression target is
  the safety part of the return that Q_h predicts, -k_hc * sigmoid((Q_h(x, u) - k_sf2) / d0):
  about -k_hc where u leads into the CARS, near 0 far from it (constants of RewardParams). The
  data ("avoidance data") are the states of the first `learning_starts` environment steps (the
  random-policy rollouts toward the obstacle), each with `pretrain_actions` uniform actions.
- Inputs are normalised inside the networks with the mean and std of the observations of those
  first steps (frozen afterwards; the ONNX export carries them).
- Seeded (torch, numpy, env), resumable: `checkpoint.pt` holds the networks, optimisers, alpha,
  the replay buffer, the log so far and the generators; a resumed run continues from the saved
  step with the environment reset from seed + step (so it equals an uninterrupted run only up to
  the checkpoint).
- Log: CSV (`progress.csv`), one row per `log_every` env steps: episodes, mean return and success
  rate of the episodes finished since the last row, CARS entries so far, alpha, losses, SPS.
"""

from __future__ import annotations

import ast
import csv
import dataclasses
import inspect
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import structlog
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

log = structlog.get_logger("reachsteer.sac")
LOG_STD_MAX = 2.0
LOG_STD_MIN = -5.0
STD_FLOOR = 0.1


@dataclasses.dataclass
class Args:
    seed: int = 1
    """seed of torch, numpy and the environment (car i of the vector env gets seed + i)"""
    method: str = "reach"
    """observation: reach (eq 31, the controller's POLICY_FEATURES), state (Method 1), potential (Method 2)"""
    scenario: str = "sudden_obstacle"
    """scenario of section V: sudden_obstacle or lead_braking"""
    models_dir: str = ""
    """folder with the V_h and Q_h networks and their manifest (empty: the shipped models/)"""
    total_timesteps: int = 300_000
    """environment transitions (ticks of all cars together) to train for"""
    num_envs: int = 16
    """cars stepped together by the vector env"""
    buffer_size: int = 1_000_000
    """replay buffer capacity, transitions"""
    gamma: float = 0.995
    """discount per 10 ms tick: a 2 s horizon, the time an avoidance takes"""
    tau: float = 0.005
    """polyak rate of the target critics"""
    batch_size: int = 256
    """minibatch size of each gradient update"""
    learning_starts: int = 20_000
    """transitions collected with uniform random actions before learning (and the data of --reach-init)"""
    policy_lr: float = 3e-4
    """actor learning rate (Adam)"""
    q_lr: float = 1e-3
    """critic learning rate (Adam)"""
    updates_per_step: int = 2
    """gradient updates of the critics per vector-env step (num_envs transitions): 1 per 8 transitions at
    16 cars, what one core of this machine affords (about 4 ms per update at hidden 128)"""
    policy_frequency: int = 2
    """actor and alpha updates every this many critic updates (delayed, as TD3 and CleanRL)"""
    target_network_frequency: int = 1
    """polyak update of the targets every this many critic updates"""
    autotune: bool = True
    """tune alpha toward the target entropy (eq 39's epsilon); else alpha stays fixed"""
    alpha: float = 0.2
    """initial (or, without autotune, fixed) entropy temperature"""
    target_entropy_scale: float = 1.0
    """target entropy = -scale * action dimensions (the SAC default, 1.0)"""
    hidden: int = 128
    """units of the two hidden layers of actor and critics (a 15-input, 1-output problem; 256 costs 3x)"""
    reach_init: bool = True
    """pre-train the target critics from Q_h (section IV.D); --no-reach-init is the ablation"""
    pretrain_actions: int = 4
    """uniform random actions per collected state in the reach-init data set"""
    pretrain_steps: int = 2000
    """Adam steps of the target-critic pre-training"""
    log_every: int = 5000
    """env transitions between CSV rows"""
    checkpoint_every: int = 50_000
    """env transitions between checkpoints"""
    torch_threads: int = 1
    """torch intra-op threads (the machine is shared: 1)"""
    out_dir: str = "runs/rl"
    """where checkpoint.pt, progress.csv, args.json go"""
    resume: bool = False
    """continue from out_dir/checkpoint.pt"""
    progress: bool = True
    """tqdm progress bar"""


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string below each field), as tyro reads them."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = str(nxt.value.value)  # type: ignore[union-attr]
    return docs


# -- networks ---------------------------------------------------------------------------------


class Normalizer(nn.Module):
    """(s - mean) / std with frozen statistics (buffers: they travel with state_dict and ONNX).
    std is floored at 0.1 (in the feature's SI unit): a feature that did not vary in the first
    steps (gamma before any intervention) must not blow up once it does."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(n))
        self.register_buffer("std", torch.ones(n))

    def fit(self, obs: np.ndarray) -> None:
        self.mean.copy_(torch.as_tensor(obs.mean(axis=0), dtype=torch.float32))
        self.std.copy_(torch.as_tensor(np.maximum(obs.std(axis=0), STD_FLOOR), dtype=torch.float32))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.mean) / self.std


class SoftQNetwork(nn.Module):
    def __init__(self, n_obs: int, n_act: int, hidden: int) -> None:
        super().__init__()
        self.norm = Normalizer(n_obs)
        self.net = nn.Sequential(nn.Linear(n_obs + n_act, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))  # fmt: skip

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.norm(s), a], dim=1))


class Actor(nn.Module):
    """Gaussian policy squashed by tanh to [-1, 1] (the env scales to the steering limit)."""

    def __init__(self, n_obs: int, n_act: int, hidden: int) -> None:
        super().__init__()
        self.norm = Normalizer(n_obs)
        self.trunk = nn.Sequential(nn.Linear(n_obs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.fc_mean = nn.Linear(hidden, n_act)
        self.fc_logstd = nn.Linear(hidden, n_act)

    def forward(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.trunk(self.norm(s))
        log_std = torch.tanh(self.fc_logstd(x))
        return self.fc_mean(x), LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)

    def get_action(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sampled action, its log-probability, the deterministic action tanh(mean))."""
        mean, log_std = self(s)
        normal = torch.distributions.Normal(mean, log_std.exp())
        x_t = normal.rsample()
        y_t = torch.tanh(x_t)
        log_prob = normal.log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)
        return y_t, log_prob.sum(1, keepdim=True), torch.tanh(mean)


class DeterministicPolicy(nn.Module):
    """What the car runs: raw observation -> scale * tanh(mean) (u_m in rad), normalisation inside."""

    def __init__(self, actor: Actor, scale: float) -> None:
        super().__init__()
        self.actor = actor
        self.scale = scale

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        mean, _ = self.actor(s)
        return self.scale * torch.tanh(mean)


# -- replay buffer ----------------------------------------------------------------------------


class ReplayBuffer:
    def __init__(self, capacity: int, n_obs: int, n_act: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, n_obs), dtype=np.float32)
        self.next_obs = np.zeros((capacity, n_obs), dtype=np.float32)
        self.actions = np.zeros((capacity, n_act), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs: np.ndarray, next_obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
            dones: np.ndarray) -> None:  # fmt: skip
        for k in range(obs.shape[0]):
            i = self.pos
            self.obs[i], self.next_obs[i], self.actions[i] = obs[k], next_obs[k], actions[k]
            self.rewards[i], self.dones[i] = rewards[k], dones[k]
            self.pos = (self.pos + 1) % self.capacity
            self.full = self.full or self.pos == 0

    def sample(self, rng: np.random.Generator, n: int) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(0, len(self), size=n)
        return tuple(torch.from_numpy(a[idx]) for a in (self.obs, self.actions, self.next_obs, self.rewards, self.dones))

    def state(self) -> dict[str, Any]:
        n = len(self)
        return {"obs": self.obs[:n], "next_obs": self.next_obs[:n], "actions": self.actions[:n],
                "rewards": self.rewards[:n], "dones": self.dones[:n], "pos": self.pos, "full": self.full}  # fmt: skip

    def load(self, st: dict[str, Any]) -> None:
        n = len(st["rewards"])
        for k in ("obs", "next_obs", "actions", "rewards", "dones"):
            getattr(self, k)[:n] = st[k]
        self.pos, self.full = int(st["pos"]), bool(st["full"])


# -- the agent --------------------------------------------------------------------------------


@dataclasses.dataclass
class Agent:
    actor: Actor
    qf1: SoftQNetwork
    qf2: SoftQNetwork
    qf1_target: SoftQNetwork
    qf2_target: SoftQNetwork
    q_optimizer: torch.optim.Optimizer
    actor_optimizer: torch.optim.Optimizer
    log_alpha: torch.Tensor
    a_optimizer: torch.optim.Optimizer | None
    target_entropy: float

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "qf1": self.qf1, "qf2": self.qf2, "qf1_target": self.qf1_target,
                "qf2_target": self.qf2_target}  # fmt: skip

    def fit_normalizers(self, obs: np.ndarray) -> None:
        for m in self.modules().values():
            m.norm.fit(obs)  # type: ignore[operator]


def make_agent(args: Args, n_obs: int, n_act: int) -> Agent:
    actor = Actor(n_obs, n_act, args.hidden)
    qf1, qf2 = SoftQNetwork(n_obs, n_act, args.hidden), SoftQNetwork(n_obs, n_act, args.hidden)
    qf1_target, qf2_target = SoftQNetwork(n_obs, n_act, args.hidden), SoftQNetwork(n_obs, n_act, args.hidden)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    log_alpha = torch.tensor(math.log(args.alpha), requires_grad=args.autotune)
    a_optimizer = torch.optim.Adam([log_alpha], lr=args.q_lr) if args.autotune else None
    return Agent(actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, actor_optimizer, log_alpha, a_optimizer,
                 -args.target_entropy_scale * n_act)  # fmt: skip


@dataclasses.dataclass
class Losses:
    qf_loss: float = math.nan
    actor_loss: float = math.nan
    alpha_loss: float = math.nan


def update(agent: Agent, args: Args, batch: tuple[torch.Tensor, ...], n_update: int, losses: Losses) -> None:
    """One critic update (eq 38); the actor and alpha (eq 39) every policy_frequency; targets polyak."""
    obs, actions, next_obs, rewards, dones = batch
    alpha = agent.log_alpha.exp().detach()
    with torch.no_grad():
        next_a, next_logp, _ = agent.actor.get_action(next_obs)
        q_next = torch.min(agent.qf1_target(next_obs, next_a), agent.qf2_target(next_obs, next_a)) - alpha * next_logp
        target = rewards + (1.0 - dones) * args.gamma * q_next.view(-1)
    qf1_a, qf2_a = agent.qf1(obs, actions).view(-1), agent.qf2(obs, actions).view(-1)
    qf_loss = F.mse_loss(qf1_a, target) + F.mse_loss(qf2_a, target)
    agent.q_optimizer.zero_grad()
    qf_loss.backward()
    agent.q_optimizer.step()
    losses.qf_loss = float(qf_loss.detach())

    if n_update % args.policy_frequency == 0:
        for _ in range(args.policy_frequency):  # compensate for the delay (CleanRL)
            pi, log_pi, _ = agent.actor.get_action(obs)
            min_q = torch.min(agent.qf1(obs, pi), agent.qf2(obs, pi))
            actor_loss = (agent.log_alpha.exp().detach() * log_pi - min_q).mean()
            agent.actor_optimizer.zero_grad()
            actor_loss.backward()
            agent.actor_optimizer.step()
            losses.actor_loss = float(actor_loss.detach())
            if agent.a_optimizer is not None:
                with torch.no_grad():
                    _, log_pi, _ = agent.actor.get_action(obs)
                alpha_loss = (-agent.log_alpha.exp() * (log_pi + agent.target_entropy)).mean()
                agent.a_optimizer.zero_grad()
                alpha_loss.backward()
                agent.a_optimizer.step()
                losses.alpha_loss = float(alpha_loss.detach())

    if n_update % args.target_network_frequency == 0:
        with torch.no_grad():
            for net, tgt in ((agent.qf1, agent.qf1_target), (agent.qf2, agent.qf2_target)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.mul_(1.0 - args.tau).add_(args.tau * p)


# The critic initialisation hook: (agent, observations of the first steps, numpy generator) -> metrics.
CriticInit = Callable[[Agent, np.ndarray, np.random.Generator], dict[str, float]]


def pretrain_target_critics(agent: Agent, states: np.ndarray, actions: np.ndarray, labels: np.ndarray,
                            steps: int, rng: np.random.Generator, batch_size: int = 512) -> float:  # fmt: skip
    """Regress only the target critics on (s, a) -> label; returns the final MSE on all the data."""
    s, a, y = (torch.from_numpy(v.astype(np.float32)) for v in (states, actions, labels))
    for tgt in (agent.qf1_target, agent.qf2_target):
        opt = torch.optim.Adam(tgt.net.parameters(), lr=1e-3)
        for _ in range(steps):
            idx = torch.from_numpy(rng.integers(0, len(y), size=batch_size))
            loss = F.mse_loss(tgt(s[idx], a[idx]).view(-1), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        return float(max(F.mse_loss(t(s, a).view(-1), y) for t in (agent.qf1_target, agent.qf2_target)))


# -- the loop ---------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainResult:
    agent: Agent
    global_step: int
    episodes: int
    cars_entries: int
    log_rows: list[dict[str, float]]
    wall_s: float
    metrics: dict[str, float]


LOG_FIELDS = ("global_step", "episodes", "episodic_return", "success_rate", "cars_entries", "alpha", "qf_loss",
              "actor_loss", "alpha_loss", "sps")  # fmt: skip


def train(args: Args, make_env: Callable[[Args], gym.vector.VectorEnv], critic_init: CriticInit | None = None) -> TrainResult:
    """The SAC loop on the vector env `make_env(args)` (SAME_STEP autoreset: the last observation
    of an ended episode in info["final_obs"], summaries in info["episodes"] with "return" and
    optionally "success" and "cars_entry"). critic_init: run once after learning_starts."""
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    envs = make_env(args)
    n_envs = envs.num_envs
    n_obs = int(np.prod(envs.single_observation_space.shape))
    n_act = int(np.prod(envs.single_action_space.shape))
    agent = make_agent(args, n_obs, n_act)
    rb = ReplayBuffer(args.buffer_size, n_obs, n_act)
    global_step, n_update, episodes, cars_entries = 0, 0, 0, 0
    rows: list[dict[str, float]] = []
    metrics: dict[str, float] = {}
    ckpt = out / "checkpoint.pt"
    if args.resume and ckpt.is_file():
        st = torch.load(ckpt, weights_only=False)
        for k, m in agent.modules().items():
            m.load_state_dict(st[k])
        agent.q_optimizer.load_state_dict(st["q_optimizer"])
        agent.actor_optimizer.load_state_dict(st["actor_optimizer"])
        with torch.no_grad():
            agent.log_alpha.copy_(st["log_alpha"])
        if agent.a_optimizer is not None:
            agent.a_optimizer.load_state_dict(st["a_optimizer"])
        rb.load(st["buffer"])
        global_step, n_update, episodes, cars_entries = st["global_step"], st["n_update"], st["episodes"], st["cars_entries"]
        rows, metrics = st["log_rows"], st["metrics"]
        rng.bit_generator.state = st["numpy_rng"]
        torch.set_rng_state(st["torch_rng"])
        log.info("resumed", step=global_step)
    (out / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
    obs, _ = envs.reset(seed=args.seed + global_step)
    losses = Losses()
    recent: list[dict[str, Any]] = []
    t0, step0 = time.perf_counter(), global_step
    bar = tqdm(total=args.total_timesteps, initial=global_step, desc=f"sac {args.method} seed {args.seed}",
               unit="step", disable=not args.progress)  # fmt: skip
    next_log = (global_step // args.log_every + 1) * args.log_every
    next_ckpt = (global_step // args.checkpoint_every + 1) * args.checkpoint_every
    while global_step < args.total_timesteps:
        if global_step < args.learning_starts:
            actions = rng.uniform(-1.0, 1.0, size=(n_envs, n_act)).astype(np.float32)
        else:
            with torch.no_grad():
                actions = agent.actor.get_action(torch.from_numpy(obs))[0].numpy()
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        real_next_obs = next_obs.copy()
        if "_final_obs" in infos:
            mask = infos["_final_obs"]
            real_next_obs[mask] = infos["final_obs"][mask]
        for _, ep in infos.get("episodes", []):
            episodes += 1
            cars_entries += int(ep.get("cars_entry", False))
            recent.append(ep)
        rb.add(obs, real_next_obs, actions, rewards, terminations.astype(np.float32))
        obs = next_obs
        global_step += n_envs
        bar.update(n_envs)

        if global_step >= args.learning_starts:
            if n_update == 0:
                data = rb.obs[: len(rb)]
                agent.fit_normalizers(data)
                if critic_init is not None:
                    metrics.update(critic_init(agent, data, rng))
                else:
                    for net, tgt in ((agent.qf1, agent.qf1_target), (agent.qf2, agent.qf2_target)):
                        tgt.load_state_dict(net.state_dict())
            for _ in range(args.updates_per_step):
                n_update += 1
                update(agent, args, rb.sample(rng, args.batch_size), n_update, losses)

        if global_step >= next_log or global_step >= args.total_timesteps:
            next_log += args.log_every
            row = {
                "global_step": global_step, "episodes": episodes,
                "episodic_return": float(np.mean([e["return"] for e in recent])) if recent else math.nan,
                "success_rate": float(np.mean([e.get("success", math.nan) for e in recent])) if recent else math.nan,
                "cars_entries": cars_entries, "alpha": agent.alpha, "qf_loss": losses.qf_loss,
                "actor_loss": losses.actor_loss, "alpha_loss": losses.alpha_loss,
                "sps": (global_step - step0) / max(time.perf_counter() - t0, 1e-9),
            }  # fmt: skip
            rows.append(row)
            recent = []
            _write_csv(out / "progress.csv", rows)
            bar.set_postfix(ret=f"{row['episodic_return']:.2f}", succ=f"{row['success_rate']:.2f}", alpha=f"{agent.alpha:.3f}")
        if global_step >= next_ckpt or global_step >= args.total_timesteps:
            next_ckpt += args.checkpoint_every
            _save(ckpt, agent, rb, rng, global_step, n_update, episodes, cars_entries, rows, metrics)
    bar.close()
    envs.close()
    wall = time.perf_counter() - t0
    return TrainResult(agent, global_step, episodes, cars_entries, rows, wall, metrics)


def _write_csv(path: Path, rows: list[dict[str, float]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)


def _save(path: Path, agent: Agent, rb: ReplayBuffer, rng: np.random.Generator, global_step: int, n_update: int,
          episodes: int, cars_entries: int, rows: list[dict[str, float]], metrics: dict[str, float]) -> None:  # fmt: skip
    st: dict[str, Any] = {k: m.state_dict() for k, m in agent.modules().items()}
    st.update(q_optimizer=agent.q_optimizer.state_dict(), actor_optimizer=agent.actor_optimizer.state_dict(),
              log_alpha=agent.log_alpha.detach().clone(),
              a_optimizer=agent.a_optimizer.state_dict() if agent.a_optimizer is not None else None,
              buffer=rb.state(), global_step=global_step, n_update=n_update, episodes=episodes,
              cars_entries=cars_entries, log_rows=rows, metrics=metrics, numpy_rng=rng.bit_generator.state,
              torch_rng=torch.get_rng_state())  # fmt: skip
    tmp = path.with_name(path.name + ".tmp")
    torch.save(st, tmp)
    tmp.replace(path)
