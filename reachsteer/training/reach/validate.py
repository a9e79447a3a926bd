"""`reachsteer validate-reach`: the learned V_h against independent ground truths, with a report.

References (none of them uses the learned networks):
- oracle      the rollout oracle (`oracle.py`): full vehicle model, manoeuvre library; a lower
              bound on avoidability, i.e. its unsafe set is an upper bound of the true one.
- vi_1        grid value iteration of the same operator at γ = 1 (`gridvi.py`), reduced model.
- vi_learner  the same at the learner's γ (and h clip): what a perfect learner would converge to.

The comparisons separate the errors: learned vs oracle is the goal; vi_1 vs oracle is the
reduced model's error; vi_learner vs vi_1 is the discount bias; learned vs vi_learner is the
learning error (on the reduced model's states, vy = r = 0).

Slices: (x_rel, y_rel) at fixed vx and yaw_rel, vy = r = 0. Rates and IoU are counted over
states not already in collision (h < 0): the obstacle interior is unsafe for every method and
would only flatter the numbers. The boundary distance uses the whole unsafe sets.

V_h enters as a plain callable vh_fn(features[N, 8]) -> [N] in geometry.VH_FEATURES order, so the
same code evaluates the ONNX network, a grid value or a test double. Unsafe means V_h > 0 (CARS).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from reachsteer.controller.geometry import VH_FEATURES
from reachsteer.training.reach.gridvi import GridValue, ReducedModel, ValueGrid, value_iteration
from reachsteer.training.reach.oracle import LibraryConfig, OracleConfig, RolloutOracle
from reachsteer.training.reach.shapes import Ellipse, Obstacle, TShape, circle

VhFn = Callable[[NDArray[np.float64]], NDArray[np.float64]]
REPORT_NAME = "reachability_validation.md"
METRICS_NAME = "reachability_validation.json"
GOAL_FALSE_SAFE = 0.02
GOAL_IOU = 0.90


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SetComparison:
    """A predicted unsafe set against a reference unsafe set on one slice.

    false_safe_rate   = |ref unsafe and pred safe| / |ref unsafe|   (over h < 0; NaN if no ref-unsafe state)
    false_unsafe_rate = |ref safe and pred unsafe| / |ref safe|     (over h < 0)
    iou               = |both unsafe| / |either unsafe|             (over h < 0; 1 if both are empty)
    boundary_p95_m    = 95th percentile of the distances from each boundary point of one set to the
                        nearest boundary point of the other, both directions pooled (inf if exactly
                        one set has a boundary, 0 if neither has)
    """

    iou: float
    false_safe_rate: float
    false_unsafe_rate: float
    boundary_p95_m: float
    n_ref_unsafe: int
    n_ref_safe: int
    n_false_safe: int
    n_false_unsafe: int


def boundary_points(mask: NDArray[np.bool_], xs: NDArray[np.float64], ys: NDArray[np.float64]) -> NDArray[np.float64]:
    """Midpoints between 4-neighbour nodes on opposite sides of the set's edge, [n, 2] in metres."""
    m = np.asarray(mask, dtype=bool)
    ix, iy = np.nonzero(m[1:, :] != m[:-1, :])
    px = np.column_stack([0.5 * (xs[ix] + xs[ix + 1]), ys[iy]])
    jx, jy = np.nonzero(m[:, 1:] != m[:, :-1])
    py = np.column_stack([xs[jx], 0.5 * (ys[jy] + ys[jy + 1])])
    return np.concatenate([px, py])


def _nearest_distances(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.empty(len(a))
    for i in range(0, len(a), 2048):
        d2 = ((a[i : i + 2048, None, :] - b[None, :, :]) ** 2).sum(-1)
        out[i : i + 2048] = np.sqrt(d2.min(axis=1))
    return out


def boundary_p95_m(
    mask_a: NDArray[np.bool_], mask_b: NDArray[np.bool_], xs: NDArray[np.float64], ys: NDArray[np.float64]
) -> float:
    pa, pb = boundary_points(mask_a, xs, ys), boundary_points(mask_b, xs, ys)
    if len(pa) == 0 and len(pb) == 0:
        return 0.0
    if len(pa) == 0 or len(pb) == 0:
        return math.inf
    d = np.concatenate([_nearest_distances(pa, pb), _nearest_distances(pb, pa)])
    return float(np.percentile(d, 95))


def compare_sets(
    ref_unsafe: ArrayLike, pred_unsafe: ArrayLike, free: ArrayLike, xs: ArrayLike, ys: ArrayLike
) -> SetComparison:
    """Masks [len(xs), len(ys)] on a slice; `free` marks the states not already in collision (h < 0)."""
    ref, pred, ok = (np.asarray(a, dtype=bool) for a in (ref_unsafe, pred_unsafe, free))
    xs_a, ys_a = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    shape = (len(xs_a), len(ys_a))
    for name, arr in (("ref_unsafe", ref), ("pred_unsafe", pred), ("free", ok)):
        if arr.shape != shape:
            raise ValueError(f"{name} has shape {arr.shape}, expected {shape} (len(xs), len(ys))")
    r, p = ref & ok, pred & ok
    n_ref_unsafe, n_ref_safe = int(r.sum()), int((ok & ~ref).sum())
    fs, fu = int((r & ~p).sum()), int((ok & ~ref & pred).sum())
    union = int((r | p).sum())
    return SetComparison(
        iou=1.0 if union == 0 else float((r & p).sum()) / union,
        false_safe_rate=fs / n_ref_unsafe if n_ref_unsafe else math.nan,
        false_unsafe_rate=fu / n_ref_safe if n_ref_safe else math.nan,
        boundary_p95_m=boundary_p95_m(ref, pred, xs_a, ys_a),
        n_ref_unsafe=n_ref_unsafe,
        n_ref_safe=n_ref_safe,
        n_false_safe=fs,
        n_false_unsafe=fu,
    )


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------
class TShapeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    bar_width_m: float = Field(12.0, gt=0.0)
    bar_depth_m: float = Field(2.0, gt=0.0)
    stem_length_m: float = Field(8.0, gt=0.0)
    stem_width_m: float = Field(3.0, gt=0.0)


class ValidationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    speeds_mps: tuple[float, ...] = (8.0, 12.5, 15.0)
    yaws_rad: tuple[float, ...] = (-0.1, 0.0, 0.1)
    ellipses_m: tuple[tuple[float, float], ...] = Field(
        ((8.0, 5.0), (6.5, 4.5)), description="(a, b) semi-axes: the training size, then held-out sizes"
    )
    window_x_m: tuple[float, float] = (-30.0, 12.0)
    window_y_m: tuple[float, float] = (-10.0, 10.0)
    step_m: float = Field(0.5, gt=0.0, description="slice resolution; a multiple of grid.xy_step_m")
    mu: float | None = Field(None, description="friction of the oracle and the reduced model; None: vehicle nominal")
    mu_sensitivity: tuple[float, ...] = Field((0.75, 0.9), description="extra oracle frictions for the learned V_h")
    decision_dt_s: float = Field(0.1, gt=0.0, description="step of the operator; the learner's manifest overrides it")
    gamma_learner: float = Field(0.999, gt=0.0, lt=1.0, description="used when no learned model gives its own")
    h_clip_min: float | None = Field(-20.0, description="learner's h clip; the learned model's manifest overrides it")
    oracle: OracleConfig = OracleConfig()
    grid: ValueGrid = ValueGrid()
    vi_tol: float = Field(1e-5, gt=0.0)
    figure_speeds_mps: tuple[float, ...] = (8.0, 12.5, 15.0)
    circle_radius_m: float = Field(5.0, gt=0.0)
    t_shape: TShapeConfig = TShapeConfig()


PRESETS: dict[str, ValidationConfig] = {
    # what docs/reachability_validation.md is made from: ~10 min on 2 cores
    "full": ValidationConfig(name="full"),
    # a quick look (and the CLI test): coarse grids, a smaller library, no friction sweep
    "small": ValidationConfig(
        name="small",
        step_m=1.0,
        mu_sensitivity=(),
        grid=ValueGrid(xy_step_m=1.0, yaw_step_rad=0.1, v_levels_mps=tuple(float(v) for v in np.arange(0.0, 16.01, 0.5))),
        oracle=OracleConfig(
            horizon_s=7.0,
            library=LibraryConfig(
                amplitude_multiples=(0.75, 1.0, 1.5, 2.0),
                amplitude_end_stop_fractions=(1.0,),
                steer_rates_radps=(0.8, 1.5),
                counter_hold_s=(0.4, 0.8),
                brake_levels=(0.8, 1.0),
                brake_rise_s=(0.1,),
                brake_steer_levels=(0.5, 1.0),
                brake_then_s=(0.4,),
                steer_then_s=(0.5,),
            ),
        ),
    ),
}


# ----------------------------------------------------------------------------------------------
# Slices
# ----------------------------------------------------------------------------------------------
def _axis(lo: float, hi: float, step: float) -> NDArray[np.float64]:
    return lo + step * np.arange(round((hi - lo) / step) + 1)


@dataclass(frozen=True)
class Slice:
    obstacle: Ellipse
    vx_mps: float
    yaw_rad: float
    xs_m: NDArray[np.float64]
    ys_m: NDArray[np.float64]

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.xs_m), len(self.ys_m))

    def states(self) -> NDArray[np.float64]:
        """[N, 6] obstacle-frame states [x_rel, y_rel, yaw_rel, vx, vy = 0, r = 0], x-major."""
        x, y = np.meshgrid(self.xs_m, self.ys_m, indexing="ij")
        n = x.size
        return np.column_stack([x.ravel(), y.ravel(), np.full(n, self.yaw_rad), np.full(n, self.vx_mps), np.zeros((n, 2))])

    def features(self) -> NDArray[np.float64]:
        """[N, 8] V_h network input in VH_FEATURES order."""
        a, b = self.obstacle.semi_axes_m
        s = self.states()
        return np.column_stack([s, np.full(len(s), a), np.full(len(s), b)])

    def free(self) -> NDArray[np.bool_]:
        x, y = np.meshgrid(self.xs_m, self.ys_m, indexing="ij")
        return self.obstacle.h(x, y) < 0.0


def unsafe_from_vh(vh_fn: VhFn, sl: Slice) -> NDArray[np.bool_]:
    v = np.asarray(vh_fn(sl.features()), dtype=np.float64).reshape(-1)
    if v.shape != (sl.xs_m.size * sl.ys_m.size,):
        raise ValueError(f"vh_fn returned {v.shape} values for {sl.xs_m.size * sl.ys_m.size} states")
    if not np.isfinite(v).all():
        raise ValueError("vh_fn returned non-finite values")
    return (v > 0.0).reshape(sl.shape)


@dataclass
class SliceResult:
    obstacle: str
    vx_mps: float
    yaw_rad: float
    unsafe: dict[str, NDArray[np.bool_]]  # method -> mask
    comparisons: dict[str, SetComparison] = field(default_factory=dict)  # "pred|ref" -> metrics


COMPARISONS: tuple[tuple[str, str, str], ...] = (
    # (pred, ref, what the difference measures)
    ("learned", "oracle", "the goal: learned V_h against the full-vehicle rollout oracle"),
    ("vi_1", "oracle", "reduced-model error (grid VI at γ = 1 against the oracle)"),
    ("vi_learner", "vi_1", "discount bias (the learner's γ against γ = 1, same grid)"),
    ("learned", "vi_learner", "learning error (learned against a perfect learner of the same operator)"),
)


# ----------------------------------------------------------------------------------------------
# Learned model
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LearnedVh:
    vh_fn: VhFn
    gamma: float | None
    h_clip_min: float | None
    decision_dt_s: float | None
    description: str


def load_learned_vh(models_dir: str | Path) -> LearnedVh:
    """The shipped V_h network (checked against models/manifest.json) as a vh_fn, with its γ."""
    from reachsteer.controller.manifest import MANIFEST_NAME as MODELS_MANIFEST
    from reachsteer.controller.manifest import load_manifest
    from reachsteer.controller.models import Network

    models_dir = Path(models_dir)
    manifest = load_manifest(models_dir / MODELS_MANIFEST)
    net = Network("vh", models_dir / manifest.vh.file, manifest.vh)
    if tuple(net.features) != VH_FEATURES:
        raise ValueError(f"{net.path}: V_h features {net.features} are not geometry.VH_FEATURES")
    cfg = manifest.vh.training.config

    def vh_fn(features: NDArray[np.float64]) -> NDArray[np.float64]:
        f = np.ascontiguousarray(features, dtype=np.float32)
        out = [net.session.run(None, {net.entry.input_name: f[i : i + 65536]})[0][:, 0] for i in range(0, len(f), 65536)]
        return np.concatenate(out).astype(np.float64) if out else np.zeros(0)

    def _num(*keys: str) -> float | None:
        for k in keys:
            if isinstance(cfg.get(k), (int, float)):
                return float(cfg[k])
        return None

    return LearnedVh(
        vh_fn=vh_fn,
        gamma=_num("gamma_end", "gamma"),
        h_clip_min=_num("h_clip_min"),
        decision_dt_s=_num("decision_dt_s"),
        description=f"{manifest.vh.file} (sha256 {manifest.vh.sha256[:12]}, git {manifest.vh.training.git_commit})",
    )


# ----------------------------------------------------------------------------------------------
# Run
# ----------------------------------------------------------------------------------------------
@dataclass
class Validation:
    config: ValidationConfig
    mu: float
    gamma_learner: float
    h_clip_min: float | None
    decision_dt_s: float
    learned: str | None
    slices: list[SliceResult]
    sensitivity: list[dict[str, Any]]
    vi_runs: list[dict[str, Any]]
    oracle_library: dict[str, int]
    grids: dict[str, GridValue]  # "label|gamma" -> value, for the figures
    timings_s: dict[str, float]


def run_validation(
    config: ValidationConfig,
    learned: LearnedVh | None,
    params: Any | None = None,
    progress: bool = False,
) -> Validation:
    """Evaluate every slice with every reference (and the learned V_h if given)."""
    import structlog
    from tqdm import tqdm

    from reachsteer.training.sim.vehicle import VehicleParams

    log = structlog.get_logger("reachsteer.validate_reach")
    params = params or VehicleParams()
    mu = float(params.friction_nominal if config.mu is None else config.mu)
    gamma_l = learned.gamma if learned and learned.gamma is not None else config.gamma_learner
    clip = learned.h_clip_min if learned and learned.h_clip_min is not None else config.h_clip_min
    dt = learned.decision_dt_s if learned and learned.decision_dt_s is not None else config.decision_dt_s
    model = ReducedModel.from_vehicle(params, mu=mu)
    timings: dict[str, float] = {"oracle": 0.0, "grid_vi": 0.0, "learned": 0.0}
    grids: dict[str, GridValue] = {}
    vi_runs: list[dict[str, Any]] = []

    def solve(ob: Obstacle, gamma: float, h_clip: float | None) -> GridValue:
        t0 = time.perf_counter()
        gv = value_iteration(ob, model, config.grid, gamma, dt, h_clip_min=h_clip, tol=config.vi_tol, progress=progress)
        timings["grid_vi"] += time.perf_counter() - t0
        vi_runs.append({"obstacle": ob.label, "gamma": gamma, "h_clip_min": h_clip, "sweeps": gv.sweeps,
                        "residual": gv.residual, "converged": gv.converged})
        log.info("grid_vi", obstacle=ob.label, gamma=gamma, sweeps=gv.sweeps, residual=gv.residual)
        grids[f"{ob.label}|{gamma:g}"] = gv
        return gv

    slices: list[SliceResult] = []
    sensitivity: list[dict[str, Any]] = []
    xs = _axis(*config.window_x_m, config.step_m)
    ys = _axis(*config.window_y_m, config.step_m)
    library_counts: dict[str, int] = {}
    for a, b in config.ellipses_m:
        ob = Ellipse(a, b)
        vi1, vil = solve(ob, 1.0, None), solve(ob, gamma_l, clip)
        oracles = {m: RolloutOracle(ob, params, mu=m, config=config.oracle) for m in (mu, *config.mu_sensitivity)}
        library_counts = _count(oracles[mu].library(10.0))
        todo = [(v, y) for v in config.speeds_mps for y in config.yaws_rad]
        for vx, yaw in tqdm(todo, desc=f"slices {ob.label}", disable=not progress, leave=False):
            sl = Slice(ob, vx, yaw, xs, ys)
            st = sl.states()
            t0 = time.perf_counter()
            res = {m: o.evaluate(st) for m, o in oracles.items()}
            timings["oracle"] += time.perf_counter() - t0
            unsafe = {
                "oracle": ~res[mu].avoidable.reshape(sl.shape),
                "vi_1": unsafe_from_vh(vi1.vh_fn, sl),
                "vi_learner": unsafe_from_vh(vil.vh_fn, sl),
            }
            if learned is not None:
                t0 = time.perf_counter()
                unsafe["learned"] = unsafe_from_vh(learned.vh_fn, sl)
                timings["learned"] += time.perf_counter() - t0
            r = SliceResult(ob.label, vx, yaw, unsafe)
            free = sl.free()
            for pred, ref, _ in COMPARISONS:
                if pred in unsafe and ref in unsafe:
                    r.comparisons[f"{pred}|{ref}"] = compare_sets(unsafe[ref], unsafe[pred], free, xs, ys)
            if learned is not None:
                for m in config.mu_sensitivity:
                    c = compare_sets(~res[m].avoidable.reshape(sl.shape), unsafe["learned"], free, xs, ys)
                    sensitivity.append({"obstacle": ob.label, "vx_mps": vx, "yaw_rad": yaw, "mu": m, **asdict(c)})
            slices.append(r)
            log.info("slice", obstacle=ob.label, vx_mps=vx, yaw_rad=yaw,
                     **{k: round(c.iou, 4) for k, c in r.comparisons.items()})
    # shapes the learned network cannot take: only the grid value of the same operator
    for ob in (circle(config.circle_radius_m), _t_shape(config)):
        solve(ob, 1.0, None)
    return Validation(
        config=config, mu=mu, gamma_learner=gamma_l, h_clip_min=clip, decision_dt_s=dt,
        learned=learned.description if learned else None, slices=slices, sensitivity=sensitivity,
        vi_runs=vi_runs, oracle_library=library_counts, grids=grids, timings_s=timings,
    )


def _t_shape(config: ValidationConfig) -> TShape:
    return TShape(**config.t_shape.model_dump())


def _count(lib: list[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for m in lib:
        out[m.family] = out.get(m.family, 0) + 1
    return out


# ----------------------------------------------------------------------------------------------
# Aggregates, report, plots
# ----------------------------------------------------------------------------------------------
def summary(val: Validation) -> dict[str, dict[str, float]]:
    """Per comparison: worst false-safe, mean and worst IoU, worst boundary P95, pooled false-safe."""
    out: dict[str, dict[str, float]] = {}
    for pred, ref, _ in COMPARISONS:
        key = f"{pred}|{ref}"
        cs = [s.comparisons[key] for s in val.slices if key in s.comparisons]
        if not cs:
            continue
        n_ru = sum(c.n_ref_unsafe for c in cs)
        out[key] = {
            "false_safe_pooled": sum(c.n_false_safe for c in cs) / n_ru if n_ru else math.nan,
            "false_safe_worst": float(np.nanmax([c.false_safe_rate for c in cs])),
            "false_unsafe_worst": float(np.nanmax([c.false_unsafe_rate for c in cs])),
            "iou_mean": float(np.mean([c.iou for c in cs])),
            "iou_worst": float(np.min([c.iou for c in cs])),
            "boundary_p95_worst_m": float(np.max([c.boundary_p95_m for c in cs])),
        }
    return out


def _fmt(x: float, pct: bool = False) -> str:
    if isinstance(x, float) and math.isnan(x):
        return "–"
    if isinstance(x, float) and math.isinf(x):
        return "∞"
    return f"{100 * x:.1f}%" if pct else f"{x:.2f}"


def metrics_json(val: Validation) -> dict[str, Any]:
    return {
        "config": val.config.model_dump(mode="json"),
        "mu": val.mu,
        "gamma_learner": val.gamma_learner,
        "h_clip_min": val.h_clip_min,
        "decision_dt_s": val.decision_dt_s,
        "learned": val.learned,
        "summary": summary(val),
        "slices": [
            {"obstacle": s.obstacle, "vx_mps": s.vx_mps, "yaw_rad": s.yaw_rad,
             "comparisons": {k: asdict(c) for k, c in s.comparisons.items()}}
            for s in val.slices
        ],
        "friction_sensitivity": val.sensitivity,
        "grid_vi": val.vi_runs,
        "oracle_library": val.oracle_library,
        "timings_s": val.timings_s,
    }


def plot_slices(val: Validation, out_dir: Path) -> list[Path]:
    """One PNG per ellipse: every slice with the boundaries of every method drawn over each other."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {
        "oracle": ("black", "-", "rollout oracle (full vehicle)"),
        "learned": ("tab:red", "--", "learned V_h = 0"),
        "vi_1": ("tab:blue", ":", "grid VI, γ = 1"),
        "vi_learner": ("tab:green", "-.", f"grid VI, γ = {val.gamma_learner:g}"),
    }
    xs = _axis(*val.config.window_x_m, val.config.step_m)
    ys = _axis(*val.config.window_y_m, val.config.step_m)
    paths = []
    for a, b in val.config.ellipses_m:
        ob = Ellipse(a, b)
        rows = [s for s in val.slices if s.obstacle == ob.label]
        speeds, yaws = val.config.speeds_mps, val.config.yaws_rad
        fig, axes = plt.subplots(len(speeds), len(yaws), figsize=(4.2 * len(yaws), 2.6 * len(speeds)),
                                 sharex=True, sharey=True, squeeze=False)
        for s in rows:
            ax = axes[speeds.index(s.vx_mps)][yaws.index(s.yaw_rad)]
            outline = ob.outline()
            ax.fill(outline[:, 0], outline[:, 1], color="0.85", zorder=0)
            for method, (color, ls, _) in style.items():
                if method in s.unsafe and s.unsafe[method].any() and not s.unsafe[method].all():
                    ax.contour(xs, ys, s.unsafe[method].T.astype(float), levels=[0.5], colors=color, linestyles=ls,
                               linewidths=1.3)
            c = s.comparisons.get("learned|oracle") or s.comparisons["vi_1|oracle"]
            tag = "learned" if "learned|oracle" in s.comparisons else "VI γ=1"
            ax.set_title(f"vx {s.vx_mps:g} m/s, yaw {s.yaw_rad:+g} rad\n{tag} vs oracle: IoU {c.iou:.2f}, "
                         f"false-safe {100 * c.false_safe_rate:.1f}%", fontsize=8)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
        for ax in axes[-1]:
            ax.set_xlabel("x_rel [m]", fontsize=8)
        for ax in axes[:, 0]:
            ax.set_ylabel("y_rel [m]", fontsize=8)
        handles = [plt.Line2D([], [], color=c, ls=ls, label=lab) for m, (c, ls, lab) in style.items()
                   if any(m in s.unsafe for s in rows)]
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
        fig.suptitle(f"CARS boundaries, {ob.label} (vehicle travels +x; grey: obstacle)", fontsize=10)
        fig.tight_layout(rect=(0, 0.04, 1, 0.96))
        path = out_dir / f"reach_validation_{_slug(ob.label)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in text).strip("_").replace("__", "_")


def plot_figure2(
    val: Validation, learned: LearnedVh | None, params: Any, out_dir: Path
) -> tuple[Path, list[str]]:
    """Paper Fig. 2: V_h heatmaps with the CARS boundary (V_h = 0) for T, circle and ellipse at several speeds.

    Learned V_h where the network can take the shape (ellipse; circle as a = b), grid VI at γ = 1
    for the T-shape (and for everything without a learned model). The oracle boundary is overlaid.
    Returns the path and one caption line per row.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = val.config
    shapes: list[Obstacle] = [_t_shape(cfg), circle(cfg.circle_radius_m), Ellipse(*cfg.ellipses_m[0])]
    xs = _axis(*cfg.window_x_m, cfg.step_m)
    ys = _axis(*cfg.window_y_m, cfg.step_m)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    speeds = cfg.figure_speeds_mps
    fig, axes = plt.subplots(len(shapes), len(speeds), figsize=(4.3 * len(speeds), 2.9 * len(shapes)),
                             sharex=True, sharey=True, squeeze=False)
    captions = []
    vmin, vmax = -10.0, 1.0
    im = None
    for row, ob in enumerate(shapes):
        use_learned = learned is not None and ob.semi_axes_m is not None
        source = "learned V_h (ONNX)" if use_learned else "grid VI of the same operator, γ = 1"
        captions.append(f"({'abc'[row]}) {ob.label}: {source}; black: rollout-oracle boundary")
        oracle = RolloutOracle(ob, params, mu=val.mu, config=cfg.oracle)
        for col, v in enumerate(speeds):
            ax = axes[row][col]
            states = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size), np.full(X.size, v), np.zeros((X.size, 2))])
            if use_learned:
                a, b = ob.semi_axes_m
                values = learned.vh_fn(np.column_stack([states, np.full(X.size, a), np.full(X.size, b)]))  # type: ignore[union-attr]
            else:
                values = val.grids[f"{ob.label}|1"](X.ravel(), Y.ravel(), 0.0, v)
            values = np.asarray(values, dtype=np.float64).reshape(X.shape)
            im = ax.pcolormesh(xs, ys, np.clip(values, vmin, vmax).T, cmap="viridis", vmin=vmin, vmax=vmax,
                               shading="nearest")
            if values.max() > 0 > values.min():
                ax.contour(xs, ys, values.T, levels=[0.0], colors="tab:blue", linestyles="--", linewidths=1.4)
            unsafe = ~oracle.evaluate(states).avoidable.reshape(X.shape)
            if unsafe.any():
                ax.contour(xs, ys, unsafe.T.astype(float), levels=[0.5], colors="black", linewidths=0.9)
            outline = ob.outline()
            ax.plot(outline[:, 0], outline[:, 1], color="white", lw=0.8)
            ax.set_title(f"{'abc'[row]}) {ob.name}, vx = {v:g} m/s", fontsize=9)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("x_rel [m]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("y_rel [m]", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6, label=f"V_h (clipped to [{vmin:g}, {vmax:g}])")
    fig.suptitle("V_h and the CARS boundary (blue dashed, V_h = 0); yaw = vy = r = 0", fontsize=10)
    path = out_dir / "reach_fig2.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path, captions


def write_report(val: Validation, out_dir: Path, slice_plots: list[Path], fig2: Path, fig2_captions: list[str]) -> Path:
    cfg = val.config
    s = summary(val)
    lines = [
        "# Reachability validation: V_h against independent ground truths",
        "",
        f"Generated by `reachsteer validate-reach --config {cfg.name}` (do not edit by hand; rerun it).",
        "",
        "## What is compared",
        "",
        "- **oracle**: rollout oracle in the full vehicle model (10 ms steps, friction "
        f"μ = {val.mu:g}). A state is avoidable if any of {sum(val.oracle_library.values())} manoeuvres "
        "keeps h < 0 until the CG has passed the obstacle or the car has stopped "
        f"(horizon {cfg.oracle.horizon_s:g} s). Library by family: "
        + ", ".join(f"{k} {v}" for k, v in val.oracle_library.items())
        + ". The oracle is a **lower bound on avoidability**: all manoeuvres start now and the library is "
        "finite, so a cleverer escape may exist; its unsafe set is an upper bound of the true CARS. "
        "An avoidable verdict is proven by a simulated witness manoeuvre.",
        "- **vi_1** / **vi_learner**: grid value iteration of the same operator "
        "V ← (1−γ)h + γ max(h, min_u V(x')) on a reduced state (x_rel, y_rel, yaw, v) with a friction-limited "
        f"point model (no steering rate or yaw lag), decision step {val.decision_dt_s:g} s, "
        f"grid {cfg.grid.xy_step_m:g} m × {cfg.grid.yaw_step_rad:g} rad × {len(cfg.grid.v_levels_mps)} speeds; "
        f"at γ = 1 and at the learner's γ = {val.gamma_learner:g} (h clipped at {val.h_clip_min}).",
        f"- **learned**: {val.learned or 'no learned model was given: only the references are compared'}.",
        "",
        "Slices: (x_rel, y_rel) with vy = r = 0, window "
        f"x {cfg.window_x_m}, y {cfg.window_y_m} m at {cfg.step_m:g} m. Rates and IoU are over states not "
        "already in collision (h < 0). **False-safe rate** = truly unavoidable states (reference unsafe) "
        "that the method calls safe, divided by all truly unavoidable states; **false-unsafe rate** = "
        "reference-safe states called unsafe over all reference-safe states; **boundary P95** = 95th "
        "percentile of the nearest-point distances between the two boundaries, both directions pooled.",
        "",
        f"Goal (learned vs oracle): false-safe ≤ {100 * GOAL_FALSE_SAFE:g}% and IoU ≥ {GOAL_IOU:g} on every slice.",
        "",
        "## Summary",
        "",
        "| comparison | what it measures | false-safe (pooled / worst) | false-unsafe (worst) | IoU (mean / worst) | boundary P95 worst |",
        "|---|---|---|---|---|---|",
    ]
    for pred, ref, what in COMPARISONS:
        k = f"{pred}|{ref}"
        if k in s:
            m = s[k]
            lines.append(
                f"| {pred} vs {ref} | {what} | {_fmt(m['false_safe_pooled'], True)} / {_fmt(m['false_safe_worst'], True)} "
                f"| {_fmt(m['false_unsafe_worst'], True)} | {_fmt(m['iou_mean'])} / {_fmt(m['iou_worst'])} "
                f"| {_fmt(m['boundary_p95_worst_m'])} m |"
            )
    if "learned|oracle" in s:
        m = s["learned|oracle"]
        met = m["false_safe_worst"] <= GOAL_FALSE_SAFE and m["iou_worst"] >= GOAL_IOU
        lines += ["", f"Goal {'met' if met else '**not met**'}: worst false-safe "
                  f"{_fmt(m['false_safe_worst'], True)}, worst IoU {_fmt(m['iou_worst'])}."]
    lines += ["", "## Per slice", ""]
    keys = [f"{p}|{r}" for p, r, _ in COMPARISONS if any(f"{p}|{r}" in x.comparisons for x in val.slices)]
    lines += ["| obstacle | vx m/s | yaw rad | oracle-unsafe states | " + " | ".join(
        f"{k.replace('|', ' vs ')}: FS / FU / IoU / P95 m" for k in keys) + " |",
        "|---|---|---|---|" + "---|" * len(keys)]
    for x in val.slices:
        ref_n = x.comparisons["vi_1|oracle"].n_ref_unsafe
        cells = []
        for k in keys:
            c = x.comparisons[k]
            cells.append(f"{_fmt(c.false_safe_rate, True)} / {_fmt(c.false_unsafe_rate, True)} / {_fmt(c.iou)} / "
                         f"{_fmt(c.boundary_p95_m)}")
        lines.append(f"| {x.obstacle} | {x.vx_mps:g} | {x.yaw_rad:+g} | {ref_n} | " + " | ".join(cells) + " |")
    if val.sensitivity:
        lines += ["", "## Friction sensitivity (learned vs oracle at other μ)", "",
                  "The networks take no friction input; the data spans μ 0.75-0.9. Against the oracle at:", "",
                  "| μ | false-safe pooled | false-safe worst | IoU mean |", "|---|---|---|---|"]
        for mu in cfg.mu_sensitivity:
            rows = [r for r in val.sensitivity if r["mu"] == mu]
            n_ru = sum(r["n_ref_unsafe"] for r in rows)
            fs = sum(r["n_false_safe"] for r in rows) / n_ru if n_ru else math.nan
            lines.append(f"| {mu:g} | {_fmt(fs, True)} | {_fmt(float(np.nanmax([r['false_safe_rate'] for r in rows])), True)} "
                         f"| {_fmt(float(np.mean([r['iou'] for r in rows])))} |")
    lines += ["", "## Boundaries", ""]
    for p in slice_plots:
        lines.append(f"![{p.stem}]({p.name})")
        lines.append("")
    lines += ["## Figure 2: V_h heatmaps and the CARS boundary", "", f"![fig2]({fig2.name})", ""]
    lines += [f"- {c}" for c in fig2_captions]
    lines += ["", "## Grid value iteration runs", "", "| obstacle | γ | sweeps | residual | converged |", "|---|---|---|---|---|"]
    for r in val.vi_runs:
        lines.append(f"| {r['obstacle']} | {r['gamma']:g} | {r['sweeps']} | {r['residual']:.1e} | {r['converged']} |")
    t = val.timings_s
    lines += ["", f"Timings on this machine: oracle {t['oracle']:.0f} s, grid VI {t['grid_vi']:.0f} s, "
              f"learned V_h {t['learned']:.1f} s. Metrics as JSON: [{METRICS_NAME}]({METRICS_NAME}).", ""]
    path = out_dir / REPORT_NAME
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", type=Path, default=Path("models"),
                        help="folder with manifest.json and the V_h network (skipped with a note if it has none)")
    parser.add_argument("--out", type=Path, default=Path("docs"), help="folder for the report, metrics and PNGs")
    parser.add_argument("--config", choices=sorted(PRESETS), default="full", help="resolution and library size")
    parser.add_argument("--no-learned", action="store_true", help="compare only the references")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    import structlog

    log = structlog.get_logger("reachsteer.validate_reach")
    config = PRESETS[args.config]
    learned: LearnedVh | None = None
    manifest = Path(args.models) / "manifest.json"
    if not args.no_learned:
        if manifest.is_file():
            learned = load_learned_vh(args.models)
        else:
            log.warning("no_learned_model", manifest=str(manifest), note="only the references are compared")
    from reachsteer.training.sim.vehicle import VehicleParams

    params = VehicleParams()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    val = run_validation(config, learned, params=params, progress=not args.quiet)
    plots = plot_slices(val, out_dir)
    fig2, captions = plot_figure2(val, learned, params, out_dir)
    (out_dir / METRICS_NAME).write_text(json.dumps(metrics_json(val), indent=1, allow_nan=True), encoding="utf-8")
    report = write_report(val, out_dir, plots, fig2, captions)
    log.info("report", path=str(report), summary=summary(val))
    print(report)
    return 0
