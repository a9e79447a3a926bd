"""Offline learning of the reachability values V_h and Q_h (paper eqs 3-7), CleanRL style:
config, networks, losses, loop, top to bottom in one file (the command line is learn_cli.py).

    Q_h(x, u) <- (1 - gamma) h(x) + gamma max{h(x), V_h(x')}            (eq 3 / 7, squared error)
    V_h(x)    <- reverse expectile of Q_h(x, u) over the data's actions  (eq 6)

Sign (Definition 1): h >= 0 is a collision, V_h > 0 is the CARS. Choices the paper leaves open,
argued in docs/reachability.md and recorded in the manifest through `LearnConfig`:

- eq 6 is implemented as written, L(eps) = |v - 1(eps > 0)| eps^2 with eps = Q_h - V_h. Its minimiser
  moves toward the *smallest* Q_h over the data's actions as v -> 1 (v = 0.5 is the mean, v < 0.5
  leans to the largest), so `expectile_v` must lie in (0.5, 1).
- h = 1 - (x/a)^2 - (y/b)^2 is unbounded below. It is clipped at `h_clip_min`, a monotone map that
  keeps the sign of V_h exactly (undiscounted: V of max(h, c) = max(V, c)) and bounds the targets;
  below the clip every state reads as equally safe. The runtime's interesting range is [-15, 0].
- Successors, following the dataset's rules (transitions.py): a collided x' (h(x') >= 0) is
  absorbing at max(h(x'), `collision_value`); a terminal x' without collision (done: passed the
  obstacle moving away, or stopped) has V_h(x') = h(x') exactly; a truncated x' (not done) is
  bootstrapped with max(V_h(x'), h(x')), since V_h >= h holds at the fixed point.
- gamma grows from `gamma_start` to `gamma_end` with the horizon 1/(1 - gamma) rising geometrically
  over the first `gamma_ramp_frac` of training, then stays at `gamma_end`.
- Q_h is an ensemble of `n_q` heads; the target of V_h is the largest target head (pessimistic:
  errors lean to "unsafe"), and the exported Q_h is the largest online head.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import structlog
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn
from tqdm import tqdm

from controller.geometry import QH_FEATURES, VH_FEATURES
from training.reach.dataset import MANIFEST_NAME, TransitionDataset

log = structlog.get_logger("reachsteer.train_reach")

CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.jsonl"


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------
class LearnConfig(BaseModel):
    """Everything that determines a training run (with the dataset and the seed)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(0, ge=0, description="seeds network init, the data order and the validation split")
    steps: int = Field(60_000, gt=0, description="gradient steps")
    batch_size: int = Field(512, gt=0)
    hidden: int = Field(128, gt=0, description="width of each hidden layer")
    layers: int = Field(3, gt=0, description="number of hidden layers")
    activation: Literal["silu", "tanh"] = "silu"
    n_q: int = Field(2, ge=1, le=4, description="Q_h heads; V_h's target is the largest")
    lr: float = Field(3e-4, gt=0.0, description="Adam learning rate at the start")
    lr_final_frac: float = Field(0.1, gt=0.0, le=1.0, description="cosine decay to lr * this at the end")
    grad_clip_norm: float = Field(10.0, gt=0.0)
    gamma_start: float = Field(0.9, gt=0.0, lt=1.0)
    gamma_end: float = Field(0.999, gt=0.0, lt=1.0)
    gamma_ramp_frac: float = Field(0.6, gt=0.0, le=1.0, description="share of the steps over which gamma rises")
    expectile_v: float = Field(0.95, gt=0.5, lt=1.0, description="eq 6 v; -> 1 makes V_h the min of Q_h over actions")
    polyak_tau: float = Field(0.005, gt=0.0, le=1.0, description="target network update rate per step")
    h_clip_min: float = Field(-20.0, lt=0.0, description="h is clipped below at this value for learning")
    collision_value: float = Field(1.0, ge=0.0, description="value of an absorbing collided state (at least h)")
    val_fraction: float = Field(0.05, gt=0.0, lt=0.5, description="tail of the dataset held out for validation")
    val_rows: int = Field(100_000, gt=0, description="held-out rows evaluated (at most)")
    norm_rows: int = Field(200_000, gt=0, description="training rows used for the input/output normalisation")
    eval_every: int = Field(5_000, gt=0)
    checkpoint_every: int = Field(10_000, gt=0)
    block_steps: int = Field(50, gt=0, description="batches gathered from the memory map at once")
    num_threads: int = Field(1, gt=0, description="torch intra-op threads (fixed: results depend on it; >1 thrashes on shared cores)")

    @model_validator(mode="after")
    def _consistent(self) -> "LearnConfig":
        if self.gamma_end < self.gamma_start:
            raise ValueError(f"gamma_end ({self.gamma_end}) must be >= gamma_start ({self.gamma_start})")
        for name in ("eval_every", "checkpoint_every"):
            if getattr(self, name) % self.block_steps:
                raise ValueError(f"{name} ({getattr(self, name)}) must be a multiple of block_steps ({self.block_steps})")
        return self


def gamma_at(step: int, cfg: LearnConfig) -> float:
    """Discount at a step: the horizon 1/(1-gamma) grows geometrically, then gamma stays at gamma_end."""
    p = min(1.0, step / max(1.0, cfg.gamma_ramp_frac * cfg.steps))
    return 1.0 - (1.0 - cfg.gamma_start) * ((1.0 - cfg.gamma_end) / (1.0 - cfg.gamma_start)) ** p


def lr_at(step: int, cfg: LearnConfig) -> float:
    c = 0.5 * (1.0 + math.cos(math.pi * min(1.0, step / cfg.steps)))
    return cfg.lr * (cfg.lr_final_frac + (1.0 - cfg.lr_final_frac) * c)


# ----------------------------------------------------------------------------------------------
# Networks: raw SI features in, value in units of h out; normalisation is part of the module
# (and so of the exported graph).
# ----------------------------------------------------------------------------------------------
def _mlp(n_in: int, cfg: LearnConfig) -> nn.Sequential:
    act = {"silu": nn.SiLU, "tanh": nn.Tanh}[cfg.activation]
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(cfg.layers):
        layers += [nn.Linear(width, cfg.hidden), act()]
        width = cfg.hidden
    layers.append(nn.Linear(width, 1))
    return nn.Sequential(*layers)


class ValueNet(nn.Module):
    """[N, n_in] raw features -> [N, 1] value: offset + scale * mlp((x - mean) / std)."""

    def __init__(self, n_in: int, cfg: LearnConfig):
        super().__init__()
        self.register_buffer("in_mean", torch.zeros(n_in))
        self.register_buffer("in_std", torch.ones(n_in))
        self.register_buffer("out_offset", torch.zeros(()))
        self.register_buffer("out_scale", torch.ones(()))
        self.body = _mlp(n_in, cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out_offset + self.out_scale * self.body((x - self.in_mean) / self.in_std)


class QEnsemble(nn.Module):
    """n_q Q_h heads on [x, u]; forward returns the largest head, the pessimistic estimate."""

    def __init__(self, cfg: LearnConfig):
        super().__init__()
        self.heads = nn.ModuleList(ValueNet(len(QH_FEATURES), cfg) for _ in range(cfg.n_q))

    def all_heads(self, xu: torch.Tensor) -> torch.Tensor:
        return torch.stack([q(xu) for q in self.heads])  # [n_q, N, 1]

    def forward(self, xu: torch.Tensor) -> torch.Tensor:
        return self.all_heads(xu).amax(dim=0)


@dataclass
class Networks:
    """The learned pair, callable from torch (modules) and numpy (`vh_numpy`, `qh_numpy`)."""

    vh: ValueNet
    qh: QEnsemble
    config: LearnConfig

    @torch.no_grad()
    def vh_numpy(self, x: NDArray[Any]) -> NDArray[np.float32]:
        """V_h for features [N, 8] in VH_FEATURES order -> [N]."""
        return _run_numpy(self.vh, x, len(VH_FEATURES))

    @torch.no_grad()
    def qh_numpy(self, xu: NDArray[Any]) -> NDArray[np.float32]:
        """Q_h for features [N, 10] in QH_FEATURES order -> [N]."""
        return _run_numpy(self.qh, xu, len(QH_FEATURES))


def _run_numpy(net: nn.Module, x: NDArray[Any], width: int, chunk: int = 65_536) -> NDArray[np.float32]:
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != width:
        raise ValueError(f"features must have shape [N, {width}], got {list(x.shape)}")
    net.eval()
    out = [net(torch.from_numpy(np.ascontiguousarray(x[i : i + chunk])))[:, 0].numpy() for i in range(0, len(x), chunk)]
    return np.concatenate(out) if out else np.zeros(0, dtype=np.float32)


def _set_normalisation(net: ValueNet, x: NDArray[np.float64], y: NDArray[np.float64]) -> None:
    # A feature that barely varies in the data (one obstacle size) keeps a usable scale, so an
    # unseen value at run time is not blown up.
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), 1e-2 * np.maximum(1.0, np.abs(mean)))
    net.in_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
    net.in_std.copy_(torch.as_tensor(std, dtype=torch.float32))
    net.out_offset.fill_(float(y.mean()))
    net.out_scale.fill_(float(max(y.std(), 1e-3)))


def build_networks(cfg: LearnConfig, stats_batch: dict[str, NDArray[Any]] | None = None) -> Networks:
    """Fresh networks seeded by cfg.seed; `stats_batch` (dataset rows) sets the normalisation."""
    torch.manual_seed(cfg.seed)
    nets = Networks(ValueNet(len(VH_FEATURES), cfg), QEnsemble(cfg), cfg)
    if stats_batch is not None:
        x = stats_batch["x"].astype(np.float64)
        xu = np.concatenate([x, stats_batch["u"].astype(np.float64)], axis=1)
        y = np.maximum(stats_batch["h"].astype(np.float64), cfg.h_clip_min)
        with torch.no_grad():
            _set_normalisation(nets.vh, x, y)
            for q in nets.qh.heads:
                _set_normalisation(q, xu, y)
    return nets


# ----------------------------------------------------------------------------------------------
# Losses
# ----------------------------------------------------------------------------------------------
def successor_value(v_next: torch.Tensor, h_next: torch.Tensor, done: torch.Tensor, cfg: LearnConfig) -> torch.Tensor:
    """V_h(x') in the target: absorbing at a collision (whatever `done` says), h(x') at any other
    terminal state, else the bootstrapped V_h(x') bounded below by h(x')."""
    h_next_c = h_next.clamp(min=cfg.h_clip_min)
    value = torch.where(done, h_next_c, torch.maximum(v_next, h_next_c))
    return torch.where(h_next >= 0.0, h_next_c.clamp(min=cfg.collision_value), value)


def q_target(h: torch.Tensor, v_next: torch.Tensor, h_next: torch.Tensor, done: torch.Tensor, gamma: float,
             cfg: LearnConfig) -> torch.Tensor:
    """Eq 3: (1 - gamma) h(x) + gamma max{h(x), V_h(x')}, h clipped below."""
    h_c = h.clamp(min=cfg.h_clip_min)
    return (1.0 - gamma) * h_c + gamma * torch.maximum(h_c, successor_value(v_next, h_next, done, cfg))


def expectile_loss(eps: torch.Tensor, v: float) -> torch.Tensor:
    """Eq 6: |v - 1(eps > 0)| eps^2 with eps = Q_h - V_h, per element."""
    return torch.abs(v - (eps > 0).to(eps.dtype)) * eps.square()


def losses(nets: Networks, q_targ: QEnsemble, batch: dict[str, torch.Tensor], gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q_h loss of eq 7 summed over heads, V_h loss of eq 6) on one batch."""
    cfg = nets.config
    x, xu = batch["x"], batch["xu"]
    with torch.no_grad():
        y = q_target(batch["h"], nets.vh(batch["x_next"])[:, 0], batch["h_next"], batch["done"], gamma, cfg)
        q_for_v = q_targ(xu)[:, 0]
    q_all = nets.qh.all_heads(xu)[..., 0]  # [n_q, N]
    q_loss = (q_all - y).square().mean(dim=1).sum()
    v_loss = expectile_loss(q_for_v - nets.vh(x)[:, 0], cfg.expectile_v).mean()
    return q_loss, v_loss


# ----------------------------------------------------------------------------------------------
# Data: stateless batch order (block j is drawn from rng(seed, j)), so a resumed run sees the
# same batches as an uninterrupted one. The held-out split is the dataset's tail.
# ----------------------------------------------------------------------------------------------
def split_sizes(n: int, cfg: LearnConfig) -> tuple[int, int]:
    n_val = max(1, int(round(cfg.val_fraction * n)))
    if n - n_val < cfg.batch_size:
        raise ValueError(f"dataset has {n} transitions: too few for batch_size {cfg.batch_size} after the validation split")
    return n - n_val, n_val


def to_tensors(rows: dict[str, NDArray[Any]]) -> dict[str, torch.Tensor]:
    x = torch.from_numpy(np.ascontiguousarray(rows["x"], dtype=np.float32))
    u = torch.from_numpy(np.ascontiguousarray(rows["u"], dtype=np.float32))
    return {
        "x": x,
        "xu": torch.cat([x, u], dim=1),
        "x_next": torch.from_numpy(np.ascontiguousarray(rows["x_next"], dtype=np.float32)),
        "h": torch.from_numpy(np.ascontiguousarray(rows["h"], dtype=np.float32)),
        "h_next": torch.from_numpy(np.ascontiguousarray(rows["h_next"], dtype=np.float32)),
        "done": torch.from_numpy(np.ascontiguousarray(rows["done"], dtype=np.bool_)),
    }


def _block(ds: TransitionDataset, n_train: int, block: int, cfg: LearnConfig) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng([cfg.seed, block])
    return to_tensors(ds.gather(rng.integers(0, n_train, size=cfg.block_steps * cfg.batch_size)))


def _stats_rows(ds: TransitionDataset, n_train: int, cfg: LearnConfig) -> dict[str, NDArray[Any]]:
    rng = np.random.default_rng([cfg.seed, 2**32 - 1])
    return ds.gather(rng.integers(0, n_train, size=min(cfg.norm_rows, n_train)))


def _val_rows(ds: TransitionDataset, n_train: int, n_val: int, cfg: LearnConfig) -> dict[str, NDArray[Any]]:
    rng = np.random.default_rng([cfg.seed, 2**32 - 2])
    idx = n_train + (rng.choice(n_val, size=cfg.val_rows, replace=False) if n_val > cfg.val_rows else np.arange(n_val))
    return ds.gather(np.sort(idx))


# ----------------------------------------------------------------------------------------------
# Validation: metrics with a known answer on held-out transitions, plus the losses themselves
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def validate(nets: Networks, rows: dict[str, NDArray[Any]], gamma: float) -> dict[str, float]:
    """Held-out metrics. Ground truth that needs no model: a transition whose successor collides
    has Q_h(x, u) >= h(x') >= 0, and a collided state has V_h >= 0."""
    cfg = nets.config
    nets.vh.eval()
    nets.qh.eval()
    t = to_tensors(rows)
    chunk = 65_536
    q, v, vn = [], [], []
    for i in range(0, len(t["h"]), chunk):
        q.append(nets.qh(t["xu"][i : i + chunk])[:, 0])
        v.append(nets.vh(t["x"][i : i + chunk])[:, 0])
        vn.append(nets.vh(t["x_next"][i : i + chunk])[:, 0])
    qv, vv, vnv = torch.cat(q), torch.cat(v), torch.cat(vn)
    y = q_target(t["h"], vnv, t["h_next"], t["done"], gamma, cfg)
    collides = t["h_next"] >= 0.0
    m: dict[str, float] = {
        "val_q_bellman_mse": float((qv - y).square().mean()),
        "val_v_expectile_loss": float(expectile_loss(qv - vv, cfg.expectile_v).mean()),
        "val_frac_v_le_q": float((vv <= qv + 1e-6).float().mean()),
        "val_q_target_sign_agreement": float(((qv > 0) == (y > 0)).float().mean()),
        "val_frac_cars": float((vv > 0).float().mean()),
        "val_n_rows": float(len(qv)),
        "val_n_collision_steps": float(collides.sum()),
    }
    if bool(collides.any()):
        m["val_q_pos_before_collision"] = float((qv[collides] > 0).float().mean())
        m["val_v_pos_at_collision"] = float((vnv[collides] > 0).float().mean())
    return m


# ----------------------------------------------------------------------------------------------
# Checkpoints: one file, written atomically, holding everything the loop's future depends on
# ----------------------------------------------------------------------------------------------
def dataset_fingerprint(ds: TransitionDataset) -> str:
    return hashlib.sha256((ds.root / MANIFEST_NAME).read_bytes()).hexdigest()


def _save_checkpoint(path: Path, step: int, nets: Networks, q_targ: QEnsemble, opt: torch.optim.Optimizer,
                     fingerprint: str, last_metrics: dict[str, float], wall_s: float) -> None:
    state = {
        "step": step,
        "wall_s": wall_s,
        "config": nets.config.model_dump(),
        "dataset_sha256": fingerprint,
        "vh": nets.vh.state_dict(),
        "qh": nets.qh.state_dict(),
        "qh_target": q_targ.state_dict(),
        "optimizer": opt.state_dict(),
        "last_metrics": last_metrics,
    }
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_networks(checkpoint: Path | str) -> tuple[Networks, dict[str, Any]]:
    """Networks from a checkpoint (file or run folder), and the checkpoint's metadata."""
    path = Path(checkpoint)
    path = path / CHECKPOINT_NAME if path.is_dir() else path
    state = torch.load(path, map_location="cpu", weights_only=True)
    cfg = LearnConfig.model_validate(state["config"])
    nets = build_networks(cfg)
    nets.vh.load_state_dict(state["vh"])
    nets.qh.load_state_dict(state["qh"])
    nets.vh.eval()
    nets.qh.eval()
    meta = {k: state[k] for k in ("step", "wall_s", "dataset_sha256", "last_metrics")}
    return nets, meta


class ResumeError(ValueError):
    """A run folder holds a checkpoint that does not belong to this config or dataset."""


# ----------------------------------------------------------------------------------------------
# Loop
# ----------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    networks: Networks
    step: int
    metrics: dict[str, float]
    steps_per_s: float
    wall_s: float
    run_dir: Path


def _soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for pt, p in zip(target.parameters(), online.parameters(), strict=True):
            pt.lerp_(p, tau)


def train(dataset: TransitionDataset | Path | str, cfg: LearnConfig, run_dir: Path | str,
          stop_after: int | None = None, progress: bool = True) -> TrainResult:
    """Train (or resume from run_dir/checkpoint.pt) up to cfg.steps; `stop_after` ends early at a
    checkpoint (for time-boxed runs and tests). Writes run_dir/log.jsonl and the checkpoint."""
    ds = dataset if isinstance(dataset, TransitionDataset) else TransitionDataset(dataset)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.num_threads)
    torch.use_deterministic_algorithms(True)
    fingerprint = dataset_fingerprint(ds)
    n_train, n_val = split_sizes(len(ds), cfg)

    ckpt_path, log_path = run_dir / CHECKPOINT_NAME, run_dir / LOG_NAME
    nets = build_networks(cfg, _stats_rows(ds, n_train, cfg))
    q_targ = copy.deepcopy(nets.qh)
    opt = torch.optim.Adam(list(nets.qh.parameters()) + list(nets.vh.parameters()), lr=cfg.lr)
    step, metrics, wall_before = 0, {}, 0.0
    if ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if state["config"] != cfg.model_dump():
            diff = sorted(k for k in state["config"] if state["config"][k] != cfg.model_dump().get(k))
            raise ResumeError(f"{ckpt_path}: checkpoint was made with a different config (fields {diff}); "
                              "use another run folder or start fresh")
        if state["dataset_sha256"] != fingerprint:
            raise ResumeError(f"{ckpt_path}: checkpoint was made on another dataset than {ds.root}")
        nets.vh.load_state_dict(state["vh"])
        nets.qh.load_state_dict(state["qh"])
        q_targ.load_state_dict(state["qh_target"])
        opt.load_state_dict(state["optimizer"])
        step, metrics, wall_before = int(state["step"]), dict(state["last_metrics"]), float(state["wall_s"])
        log.info("resumed", checkpoint=str(ckpt_path), step=step)
    # Keep the log consistent with the checkpoint: drop lines written after it.
    lines = log_path.read_text().splitlines() if log_path.exists() else []
    kept = [ln for ln in lines if json.loads(ln)["step"] <= step]
    log_path.write_text("".join(ln + "\n" for ln in kept))

    val = _val_rows(ds, n_train, n_val, cfg)
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    if end % cfg.block_steps and end != cfg.steps:
        raise ValueError(f"stop_after ({stop_after}) must be a multiple of block_steps ({cfg.block_steps})")
    bar = tqdm(total=cfg.steps, initial=step, desc="train-reach", unit="step", disable=not progress, dynamic_ncols=True)
    t0 = time.perf_counter()
    q_acc = v_acc = 0.0
    n_acc = 0
    block: dict[str, torch.Tensor] = {}
    with log_path.open("a") as log_file:
        while step < end:
            if step % cfg.block_steps == 0:
                block = _block(ds, n_train, step // cfg.block_steps, cfg)
            k = (step % cfg.block_steps) * cfg.batch_size
            batch = {name: arr[k : k + cfg.batch_size] for name, arr in block.items()}
            gamma = gamma_at(step, cfg)
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            nets.vh.train()
            nets.qh.train()
            q_loss, v_loss = losses(nets, q_targ, batch, gamma)
            opt.zero_grad(set_to_none=True)
            (q_loss + v_loss).backward()
            nn.utils.clip_grad_norm_(opt.param_groups[0]["params"], cfg.grad_clip_norm)
            opt.step()
            _soft_update(q_targ, nets.qh, cfg.polyak_tau)
            step += 1
            q_acc, v_acc, n_acc = q_acc + q_loss.item(), v_acc + v_loss.item(), n_acc + 1
            bar.update(1)
            if step % cfg.eval_every == 0 or step == cfg.steps:
                metrics = validate(nets, val, gamma)
                rate = step / max(1e-9, wall_before + time.perf_counter() - t0)
                row = {"step": step, "gamma": gamma, "lr": lr_at(step, cfg), "q_loss": q_acc / n_acc,
                       "v_loss": v_acc / n_acc, "steps_per_s": rate, **metrics}
                log_file.write(json.dumps(row) + "\n")
                log_file.flush()
                bar.set_postfix(gamma=f"{gamma:.4f}", q=f"{row['q_loss']:.3g}", v=f"{row['v_loss']:.3g}",
                                sign=f"{metrics['val_q_target_sign_agreement']:.3f}")
                q_acc = v_acc = 0.0
                n_acc = 0
            if step % cfg.checkpoint_every == 0 or step == end:
                _save_checkpoint(ckpt_path, step, nets, q_targ, opt, fingerprint, metrics,
                                 wall_before + time.perf_counter() - t0)
    bar.close()
    wall = wall_before + time.perf_counter() - t0  # over all sessions of the run
    nets.vh.eval()
    nets.qh.eval()
    rate = step / max(1e-9, wall)
    log.info("trained", step=step, steps_per_s=round(rate, 1), wall_s=round(wall, 1), **metrics)
    return TrainResult(nets, step, metrics, rate, wall, run_dir)
