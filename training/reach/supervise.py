"""V_h and Q_h regressed on the rollout oracle's graded value (reachability v3, issue 10).

`reachsteer train-reach-oracle --out DIR [--config FILE]` labels states, fits, exports (ONNX +
manifest, the same roles and inputs as train-reach). Why not the Bellman learner (learn.py): its
expectile's pessimism is handed upstream along the approach with gamma near 1, so its CARS grows
2-3 m too deep (docs/reachability.md). Here no value is bootstrapped from a network's own error:

- **V labels.** V_oracle(x) = min over the oracle's manoeuvre library of max over the rollout of
  max(h, h_clip) (oracle.graded_values): the undiscounted reachability value over that policy
  class, so an upper bound of the true one (conservative) and > 0 exactly where the rollout
  oracle calls x unavoidable. The oracle simulates each distinct body state (vx, vy, r, mu) once
  per manoeuvre and moves the result to every pose, so states are drawn as `n_body` random body
  states with `poses_per_body` poses each (pose, ellipse size, obstacle speed), and poses near the
  boundary (|V| < keep_abs_value) are all kept, the others with probability keep_far_fraction.
- **Q labels.** Q(x, u) = max(max h over the decision step holding u, V(x')) with x' the state after
  the step (one 0.1 s simulation of the full vehicle model) and V the fitted V_h network: the
  oracle's one-step backup, exact up to V_h's fit, smooth in u because V_h is.
- Obstacles move along their axis at a constant speed in the labels (a cruising lead): V_h sees the
  present speed only, so a lead's future braking is not in the label (the same limit as v2's).
- Mirror images (y, yaw, vy, r, delta -> -) of every row are added: the library is symmetric.
- **Safety margin.** After both fits, V_h and Q_h are raised by one margin: the (1 - margin_alpha)
  quantile of V_h's under-estimate on the held-out unsafe rows (split conformal), so at most
  margin_alpha of them read safe. It lives in the networks' own output offset (the ONNX files
  carry it; the manifest records it as the `margin` metric).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import structlog
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from controller.geometry import QH_FEATURES, VH_FEATURES

log = structlog.get_logger("reachsteer.train_reach_oracle")
PARITY_REL = 1e-5  # ONNX vs torch, relative to the network's output scale


def net_scale(net: Any) -> float:
    first = net.heads[0] if hasattr(net, "heads") else net
    return float(first.out_scale)

Range = tuple[float, float]


class LabelConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    n_body: int = Field(1200, gt=0, description="random body states (vx, vy, r, mu), one oracle rollout set each")
    poses_per_body: int = Field(6000, gt=0, description="candidate poses per body state before the boundary filter")
    keep_abs_value: float = Field(2.5, gt=0.0, description="candidates with |V_oracle| below this are all kept")
    keep_far_fraction: float = Field(0.25, ge=0.0, le=1.0, description="share of the other candidates kept")
    speed_mps: Range = (0.5, 17.5)
    friction: Range = (0.7, 0.95)
    straight_fraction: float = Field(0.35, ge=0.0, le=1.0, description="body states with vy = r = 0 (cruising)")
    vy_mps: float = Field(0.8, ge=0.0, description="|vy| up to this (scaled by min(1, vx / 8 m/s))")
    yaw_rate_radps: float = Field(0.6, ge=0.0, description="|r| up to this and up to 0.8 mu g / vx")
    yaw_rad: float = Field(0.35, ge=0.0, description="|yaw_rel| up to this")
    a_m: Range = (4.0, 10.0)
    b_m: Range = (2.5, 6.0)
    held_out_m: tuple[tuple[float, float], ...] = ((6.5, 4.5),)
    held_out_margin_m: float = 0.25
    moving_fraction: float = Field(0.5, ge=0.0, le=1.0, description="poses with a cruising obstacle")
    obstacle_speed_ratio: Range = Field((0.1, 1.1), description="obstacle speed / vx for a moving obstacle")
    actions_per_state: int = Field(2, ge=1, description="Q_h rows per V_h row")
    steer_mu_multiple: float = Field(2.5, gt=0.0, description="most delta within this x atan(L mu g / vx^2)")
    wide_steer_fraction: float = Field(0.2, ge=0.0, le=1.0, description="the others anywhere up to the end stop")
    brake_fraction: float = Field(0.45, ge=0.0, le=1.0, description="rows braking, U(0, 0.95 m g r) of brake torque")
    drive_fraction: float = Field(0.15, ge=0.0, le=1.0, description="rows driving, U(0, drive_torque_nm)")
    drive_torque_nm: float = Field(800.0, ge=0.0)
    decision_dt_s: float = Field(0.1, gt=0.0, description="the Q_h step (the dataset's decision step)")
    h_clip_min: float = Field(-20.0, lt=0.0)
    horizon_s: float = Field(8.0, gt=0.0, description="oracle rollout horizon (the validation oracle's)")


class FitConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    hidden: int = Field(128, gt=0)
    layers: int = Field(3, gt=0)
    steps_v: int = Field(20_000, gt=0)
    steps_q: int = Field(20_000, gt=0)
    batch_size: int = Field(1024, gt=0)
    lr: float = Field(1e-3, gt=0.0)
    lr_final_frac: float = Field(0.03, gt=0.0, le=1.0)
    boundary_weight: float = Field(4.0, ge=0.0, description="extra loss weight near V = 0: 1 + w exp(-|y| / scale)")
    boundary_scale: float = Field(0.5, gt=0.0)
    unsafe_weight: float = Field(2.0, ge=1.0, description="weight of an under-estimate of a positive label (false safe)")
    val_fraction: float = Field(0.03, gt=0.0, lt=0.5)
    margin_alpha: float = Field(
        0.005, ge=0.0, lt=0.5, description="safety margin: V_h and Q_h are raised by the (1 - alpha) quantile of "
        "V_h's held-out under-estimate on unsafe rows (label > 0), so at most alpha of them read safe (a split-"
        "conformal bound; 0: none). 0.005, half the validation goal of 1 %: the held-out rows share the training "
        "sizes, the validation's worst slices are a held-out size, and a shift that doubles the error rate "
        "still meets the goal (docs/reachability.md, the margin)",
    )


class SuperviseConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = 0
    labels: LabelConfig = LabelConfig()
    fit: FitConfig = FitConfig()
    num_threads: int = Field(1, gt=0)


# ----------------------------------------------------------------------------------------------
# Labels
# ----------------------------------------------------------------------------------------------
def _body_states(cfg: LabelConfig, rng: np.random.Generator, g: float) -> NDArray[np.float64]:
    """[n_body, 4] = vx, vy, r, mu."""
    n = cfg.n_body
    vx = rng.uniform(*cfg.speed_mps, n)
    mu = rng.uniform(*cfg.friction, n)
    r_max = np.minimum(cfg.yaw_rate_radps, 0.8 * mu * g / vx)
    turning = rng.random(n) >= cfg.straight_fraction
    r = np.where(turning, rng.uniform(-1.0, 1.0, n) * r_max, 0.0)
    vy = np.where(turning, rng.uniform(-1.0, 1.0, n) * cfg.vy_mps * np.minimum(1.0, vx / 8.0), 0.0)
    return np.column_stack([vx, vy, r, mu])


def _sizes(cfg: LabelConfig, rng: np.random.Generator, n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a, b = rng.uniform(*cfg.a_m, n), rng.uniform(*cfg.b_m, n)
    for ha, hb in cfg.held_out_m:  # held-out sizes stay unseen: redraw inside their margin box
        bad = (np.abs(a - ha) < cfg.held_out_margin_m) & (np.abs(b - hb) < cfg.held_out_margin_m)
        while bad.any():
            a[bad], b[bad] = rng.uniform(*cfg.a_m, bad.sum()), rng.uniform(*cfg.b_m, bad.sum())
            bad = (np.abs(a - ha) < cfg.held_out_margin_m) & (np.abs(b - hb) < cfg.held_out_margin_m)
    return a, b


def _label_body(args: tuple[int, NDArray[np.float64], LabelConfig, int]) -> dict[str, NDArray[np.float64]]:
    """V_oracle rows [n, 10] (VH_FEATURES) for one body state; worker entry point."""
    from training.reach.oracle import OracleConfig, RolloutOracle, graded_values
    from training.reach.shapes import Ellipse
    from training.sim.vehicle import VehicleParams

    k, body, cfg, seed = args
    rng = np.random.default_rng([seed, 1, k])
    vx, vy, r, mu = (float(v) for v in body)
    params = VehicleParams()
    oracle = RolloutOracle(Ellipse(8.0, 5.0), params, mu=mu, config=OracleConfig(horizon_s=cfg.horizon_s))
    pos, stopped = oracle.canonical(np.array([[vx, vy, r]]))
    n = cfg.poses_per_body
    a, b = _sizes(cfg, rng, n)
    moving = rng.random(n) < cfg.moving_fraction
    vo = np.where(moving, rng.uniform(*cfg.obstacle_speed_ratio, n) * vx, 0.0)
    focus = rng.random(n) < 0.5  # half in front of the obstacle where the boundary lies, half anywhere
    x = np.where(focus, rng.uniform(-(a + 2.0 * vx + 5.0), a), rng.uniform(-45.0, a + 3.0))
    y = np.where(focus, rng.uniform(-1.0, 1.0, n) * (b + 5.0), rng.uniform(-1.0, 1.0, n) * (b + 10.0))
    yaw = rng.uniform(-cfg.yaw_rad, cfg.yaw_rad, n)
    v = graded_values(np.column_stack([x, y, yaw]), a, b, vo, pos[0], stopped[0], oracle.config.dt_s, cfg.h_clip_min).value
    keep = (np.abs(v) < cfg.keep_abs_value) | (rng.random(n) < cfg.keep_far_fraction)
    m = int(keep.sum())
    feats = np.column_stack([x, y, yaw, np.full(n, vx), np.full(n, vy), np.full(n, r), a, b, vo, np.full(n, mu)])
    return {"x": feats[keep], "v": v[keep], "n": np.array([m])}


def label_values(cfg: LabelConfig, seed: int, workers: int, progress: bool = True) -> dict[str, NDArray[np.float64]]:
    """V_oracle labels: x [N, len(VH_FEATURES)], v [N]."""
    from tqdm import tqdm

    from training.sim.vehicle import VehicleParams

    g = VehicleParams().gravity_mps2
    bodies = _body_states(cfg, np.random.default_rng([seed, 0]), g)
    jobs = [(k, bodies[k], cfg, seed) for k in range(len(bodies))]
    with tqdm(total=len(jobs), desc="oracle labels", disable=not progress) as bar:
        if workers <= 1:
            parts = []
            for j in jobs:
                parts.append(_label_body(j))
                bar.update(1)
        else:
            with ProcessPoolExecutor(workers) as ex:
                parts = []
                for p in ex.map(_label_body, jobs, chunksize=4):
                    parts.append(p)
                    bar.update(1)
    return {"x": np.concatenate([p["x"] for p in parts]), "v": np.concatenate([p["v"] for p in parts])}


def mirror_features(x: NDArray[np.float64], cols: tuple[str, ...]) -> NDArray[np.float64]:
    """The mirror image y -> -y of feature rows (the library and vehicle are left-right symmetric)."""
    out = x.copy()
    for name in ("y_rel_m", "yaw_rel_rad", "vy_mps", "yaw_rate_radps", "delta_f_rad"):
        if name in cols:
            out[:, cols.index(name)] *= -1.0
    return out


def sample_actions(cfg: LabelConfig, x: NDArray[np.float64], rng: np.random.Generator, params: Any) -> NDArray[np.float64]:
    """u [N, 2] = (delta_f, torque) for the states x (VH_FEATURES rows), as the controller asks them."""
    n = len(x)
    vx = np.maximum(x[:, VH_FEATURES.index("vx_mps")], 1.0)
    mu = x[:, VH_FEATURES.index("friction_mu")]
    d_mu = np.arctan(params.wheelbase_m * mu * params.gravity_mps2 / vx**2)
    near = np.minimum(cfg.steer_mu_multiple * d_mu, params.max_steer_rad)
    wide = rng.random(n) < cfg.wide_steer_fraction
    delta = rng.uniform(-1.0, 1.0, n) * np.where(wide, params.max_steer_rad, near)
    full = 0.95 * params.mass_kg * params.gravity_mps2 * params.wheel_radius_m
    kind = rng.random(n)
    torque = np.where(kind < cfg.brake_fraction, -rng.uniform(0.0, full, n),
                      np.where(kind < cfg.brake_fraction + cfg.drive_fraction, rng.uniform(0.0, cfg.drive_torque_nm, n), 0.0))
    return np.column_stack([delta, torque])


def one_step(x: NDArray[np.float64], u: NDArray[np.float64], cfg: LabelConfig, params: Any,
             sim_dt_s: float = 0.01) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Hold u for decision_dt_s from the states x (VH_FEATURES rows): (x' rows, max h over the step, clipped)."""
    from controller.geometry import h_ellipse
    from training.sim import vehicle

    col = VH_FEATURES.index
    a, b, vo, mu = x[:, col("obstacle_a_m")], x[:, col("obstacle_b_m")], x[:, col("obstacle_vx_mps")], x[:, col("friction_mu")]
    s = x[:, :6].copy()
    h_max = h_ellipse(s[:, 0], s[:, 1], a, b)
    for _ in range(int(round(cfg.decision_dt_s / sim_dt_s))):
        s = vehicle.step(s, u, params, sim_dt_s, mu=mu)
        s[:, 0] -= vo * sim_dt_s  # relative to the obstacle moving along its x axis
        h_max = np.maximum(h_max, h_ellipse(s[:, 0], s[:, 1], a, b))
    out = x.copy()
    out[:, :6] = s
    return out, np.maximum(h_max, cfg.h_clip_min)


# ----------------------------------------------------------------------------------------------
# Fit
# ----------------------------------------------------------------------------------------------
def _weights(y: Any, pred: Any, fit: FitConfig) -> Any:
    import torch

    w = 1.0 + fit.boundary_weight * torch.exp(-y.abs() / fit.boundary_scale)
    return torch.where((y > 0) & (pred < y), w * fit.unsafe_weight, w)


class Regression(NamedTuple):
    metrics: dict[str, float]  # held-out metrics, keys prefixed with the label
    val_pred: NDArray[np.float64]  # the network on the held-out rows
    val_label: NDArray[np.float64]


def regress(net: Any, x: NDArray[np.float64], y: NDArray[np.float64], steps: int, fit: FitConfig, seed: int,
            label: str, progress: bool = True) -> Regression:
    """Weighted MSE regression of net(x) on y (cosine lr); returns held-out metrics and values."""
    import torch
    from tqdm import tqdm

    from training.reach.learn import _set_normalisation

    rng = np.random.default_rng([seed, 7])
    perm = rng.permutation(len(x))
    n_val = max(1, int(fit.val_fraction * len(x)))
    val, tr = perm[:n_val], perm[n_val:]
    xt = torch.as_tensor(x, dtype=torch.float32)
    yt = torch.as_tensor(y, dtype=torch.float32)
    with torch.no_grad():
        for m in net.heads if hasattr(net, "heads") else [net]:
            _set_normalisation(m, x[tr[:200_000]], y[tr[:200_000]])
    opt = torch.optim.Adam(net.parameters(), lr=fit.lr)
    net.train()
    for step in tqdm(range(steps), desc=f"fit {label}", disable=not progress, mininterval=2.0):
        c = 0.5 * (1.0 + math.cos(math.pi * step / steps))
        for g_ in opt.param_groups:
            g_["lr"] = fit.lr * (fit.lr_final_frac + (1.0 - fit.lr_final_frac) * c)
        idx = torch.as_tensor(tr[rng.integers(0, len(tr), fit.batch_size)])
        xb, yb = xt[idx], yt[idx]
        pred = net(xb)[:, 0]
        loss = (_weights(yb, pred.detach(), fit) * (pred - yb).square()).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
    net.eval()
    with torch.no_grad():
        pv = torch.cat([net(xt[torch.as_tensor(val[i : i + 65536])])[:, 0] for i in range(0, n_val, 65536)]).numpy()
    yv = y[val]
    near = np.abs(yv) < 1.0
    metrics = {
        f"{label}_val_mse": float(np.mean((pv - yv) ** 2)),
        f"{label}_val_mae_near_boundary": float(np.mean(np.abs(pv - yv)[near])) if near.any() else math.nan,
        f"{label}_val_sign_agreement": float(np.mean((pv > 0) == (yv > 0))),
        f"{label}_val_rows": float(n_val),
        **_sign_errors(pv, yv, 0.0, f"{label}_val"),
    }
    return Regression(metrics, pv.astype(np.float64), yv)


def _sign_errors(pred: NDArray[np.floating], label: NDArray[np.floating], margin: float, key: str) -> dict[str, float]:
    """False-safe (label > 0, pred + margin <= 0) and false-unsafe rates, NaN where a class is empty."""
    p, unsafe = pred + margin, label > 0
    return {f"{key}_false_safe": float(np.mean(p[unsafe] <= 0)) if unsafe.any() else math.nan,
            f"{key}_false_unsafe": float(np.mean(p[~unsafe] > 0)) if (~unsafe).any() else math.nan}


def safety_margin(v_pred: NDArray[np.floating], v_label: NDArray[np.floating], alpha: float) -> float:
    """The smallest margin m >= 0 with at most alpha of the held-out unsafe rows at pred + m <= 0:
    the (1 - alpha) quantile of -pred over them (0 without unsafe rows or with alpha 0)."""
    unsafe = v_label > 0
    if alpha <= 0.0 or not unsafe.any():
        return 0.0
    q = float(np.quantile(-np.asarray(v_pred, dtype=np.float64)[unsafe], 1.0 - alpha, method="higher"))
    return max(0.0, math.nextafter(q, math.inf))  # a row exactly at the quantile reads unsafe (pred + m > 0)


def raise_output(net: Any, margin: float) -> None:
    """Add `margin` to the network's output (every Q head alike: their max moves by it too)."""
    for m in net.heads if hasattr(net, "heads") else [net]:
        m.out_offset.add_(margin)


@dataclass
class SuperviseResult:
    networks: Any  # learn.Networks
    metrics: dict[str, float]
    timings_s: dict[str, float]
    n_v_rows: int
    n_q_rows: int


def cached_labels(cfg: SuperviseConfig, workers: int, progress: bool, cache: Path | None) -> dict[str, NDArray[np.float64]]:
    """The V labels, from `cache` (an .npz) when it was made with the same label config and seed."""
    key = hashlib.sha256(json.dumps({"labels": cfg.labels.model_dump(), "seed": cfg.seed}, sort_keys=True).encode()).hexdigest()
    if cache is not None and cache.is_file():
        with np.load(cache) as z:
            if str(z["key"]) == key:
                log.info("labels_cached", path=str(cache))
                return {"x": z["x"], "v": z["v"]}
        log.info("labels_cache_stale", path=str(cache))
    lab = label_values(cfg.labels, cfg.seed, workers, progress)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(cache.stem + ".tmp.npz")
        np.savez(tmp, key=np.array(key), **lab)
        os.replace(tmp, cache)
    return lab


def run(cfg: SuperviseConfig, workers: int, progress: bool = True, label_cache: Path | None = None) -> SuperviseResult:
    import torch

    from training.reach.learn import LearnConfig, Networks, QEnsemble, ValueNet
    from training.sim.vehicle import VehicleParams

    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    params = VehicleParams()
    t0 = time.perf_counter()
    lab = cached_labels(cfg, workers, progress, label_cache)
    x_v = np.concatenate([lab["x"], mirror_features(lab["x"], VH_FEATURES)])
    v = np.concatenate([lab["v"], lab["v"]])
    t_label = time.perf_counter() - t0
    log.info("labels", rows=len(v), unsafe=float((v > 0).mean()), wall_s=round(t_label, 1))

    lcfg = LearnConfig(seed=cfg.seed, hidden=cfg.fit.hidden, layers=cfg.fit.layers, n_q=1, h_clip_min=cfg.labels.h_clip_min)
    vh = ValueNet(len(VH_FEATURES), lcfg)
    t1 = time.perf_counter()
    fit_v = regress(vh, x_v, v, cfg.fit.steps_v, cfg.fit, cfg.seed, "vh", progress)
    metrics = dict(fit_v.metrics)
    t_fit_v = time.perf_counter() - t1

    t2 = time.perf_counter()
    rng = np.random.default_rng([cfg.seed, 3])
    x_rep = np.repeat(lab["x"], cfg.labels.actions_per_state, axis=0)
    u = sample_actions(cfg.labels, x_rep, rng, params)
    x_next, h_step = one_step(x_rep, u, cfg.labels, params)
    with torch.no_grad():
        v_next = np.concatenate([vh(torch.as_tensor(x_next[i : i + 65536], dtype=torch.float32))[:, 0].numpy()
                                 for i in range(0, len(x_next), 65536)])
    q = np.maximum(h_step, v_next.astype(np.float64))
    xu = np.concatenate([x_rep, u], axis=1)
    x_q = np.concatenate([xu, mirror_features(xu, QH_FEATURES)])
    q = np.concatenate([q, q])
    t_qlab = time.perf_counter() - t2
    qh = QEnsemble(lcfg)
    t3 = time.perf_counter()
    fit_q = regress(qh, x_q, q, cfg.fit.steps_q, cfg.fit, cfg.seed + 1, "qh", progress)
    metrics.update(fit_q.metrics)
    t_fit_q = time.perf_counter() - t3
    # the safety margin, after the Q labels (they use the fitted V_h as it is): one margin for both
    # networks keeps V_h = min_u Q_h where the fit has it
    margin = safety_margin(fit_v.val_pred, fit_v.val_label, cfg.fit.margin_alpha)
    for net in (vh, qh):
        raise_output(net, margin)
    metrics["margin"] = margin
    metrics.update(_sign_errors(fit_v.val_pred, fit_v.val_label, margin, "vh_val_with_margin"))
    metrics.update(_sign_errors(fit_q.val_pred, fit_q.val_label, margin, "qh_val_with_margin"))
    timings = {"labels_v": t_label, "fit_v": t_fit_v, "labels_q": t_qlab, "fit_q": t_fit_q,
               "total": time.perf_counter() - t0}
    log.info("fitted", **{k: round(val, 4) for k, val in metrics.items()}, **{f"{k}_s": round(t, 1) for k, t in timings.items()})
    return SuperviseResult(Networks(vh, qh, lcfg), metrics, timings, len(v), len(q))


def export(result: SuperviseResult, cfg: SuperviseConfig, out_dir: Path, recipe: str | None, command: str) -> Path:
    """vh.onnx, qh.onnx and manifest.json (same roles, inputs and output contract as train-reach)."""
    from controller.manifest import Manifest, Training, network_entry, write_manifest
    from controller.version import __version__
    from training.reach.export import FILES, INPUT_NAME, export_onnx
    from training.reach.provenance import git_commit

    out_dir.mkdir(parents=True, exist_ok=True)
    source = git_commit()
    config: dict[str, Any] = {
        "method": "regression on the rollout oracle's graded value (training.reach.supervise)",
        "supervise": cfg.model_dump(),
        "recipe": recipe,
        "train_command": command,
        # the operator's parameters where validation reads them: undiscounted, the same h clip
        "gamma": 1.0,
        "decision_dt_s": cfg.labels.decision_dt_s,
        "h_clip_min": cfg.labels.h_clip_min,
        "n_v_rows": result.n_v_rows,
        "n_q_rows": result.n_q_rows,
        "wall_s": {k: round(v, 1) for k, v in result.timings_s.items()},
        "git_dirty": bool(source["git_dirty"]),
    }
    training = Training(config=config, seed=cfg.seed, git_commit=source["git_commit"],
                        validation={k: float(v) for k, v in result.metrics.items() if math.isfinite(v)})
    entries = {}
    for role, net, features in (("vh", result.networks.vh, VH_FEATURES), ("qh", result.networks.qh, QH_FEATURES)):
        path = out_dir / FILES[role]
        # float32 rounding of values up to |20|: 1e-5 relative to the output scale, not absolute
        export_onnx(net, features, role, path, atol=PARITY_REL * max(1.0, float(net_scale(net))))
        entries[role] = network_entry(role, path, INPUT_NAME, role, training)
    manifest = Manifest(created_utc=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                        reachsteer_version=__version__, vh=entries["vh"], qh=entries["qh"])
    return write_manifest(manifest, out_dir)


# ----------------------------------------------------------------------------------------------
# Command
# ----------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="where vh.onnx, qh.onnx, manifest.json go")
    parser.add_argument("--config", type=Path, default=None, help="JSON file of SuperviseConfig fields")
    parser.add_argument("--seed", type=int, default=None, help="overrides the config's seed")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="oracle label processes")
    parser.add_argument("--recipe", default=None, help="the full command that made the models, for the manifest")
    parser.add_argument("--label-cache", type=Path, default=None,
                        help="an .npz of V labels reused when made with the same label config and seed (else written)")


def main(args: argparse.Namespace) -> int:
    import torch  # noqa: F401  (a missing [train] extra is named before the labelling starts)

    raw: dict[str, Any] = json.loads(args.config.read_text()) if args.config else {}
    if args.seed is not None:
        raw["seed"] = args.seed
    try:
        cfg = SuperviseConfig.model_validate(raw)
    except ValueError as e:
        log.error("train_reach_oracle_failed", error=str(e))
        return 2
    result = run(cfg, args.workers, label_cache=args.label_cache)
    command = f"reachsteer train-reach-oracle --out {args.out}" + (f" --config {args.config}" if args.config else "")
    command += f" --seed {args.seed}" if args.seed is not None else ""
    path = export(result, cfg, args.out, args.recipe, command)
    log.info("exported", manifest=str(path))
    return 0
