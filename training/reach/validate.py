"""The learned V_h against independent ground truths (`reachsteer validate-reach`, in validate_cli.py;
the report in validate_report.py).

References (none of them uses the learned networks):
- oracle      the rollout oracle (`oracle.py`): full vehicle model, manoeuvre library; a lower
              bound on avoidability, i.e. its unsafe set is an upper bound of the true one.
- vi_1        grid value iteration of the same operator at γ = 1 (`gridvi.py`), reduced model.
- vi_learner  the same at the learner's γ (and h clip): what a perfect learner would converge to.

The comparisons separate the errors: learned vs oracle is the goal; vi_1 vs oracle is the
reduced model's error; vi_learner vs vi_1 is the discount bias; learned vs vi_learner is the
learning error (on the reduced model's states, vy = r = 0).

Slices: (x_rel, y_rel) at fixed vx and yaw_rel, vy = r = 0. The rates are counted over states
not already in collision (h < 0): the obstacle interior is unsafe for every sound method and
would only flatter them. IoU is given both ways: of the unsafe sets as they are, and over h < 0.
The boundary distance uses the whole unsafe sets.

V_h enters as a plain callable vh_fn(features[N, 8]) -> [N] in geometry.VH_FEATURES order, so the
same code evaluates the ONNX network, a grid value or a test double. Unsafe means V_h > 0 (CARS).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from controller.geometry import VH_FEATURES
from training.reach.gridvi import GridValue, ReducedModel, ValueGrid, value_iteration
from training.reach.oracle import LeadMotion, LibraryConfig, OracleConfig, RolloutOracle
from training.reach.shapes import Ellipse, Obstacle, TShape, circle

VhFn = Callable[[NDArray[np.float64]], NDArray[np.float64]]
GOAL_FALSE_SAFE = 0.01  # issue 10: false-safe <= 1 %, IoU >= 0.9, P95 boundary distance <= 0.5 m on every slice
GOAL_IOU = 0.90
GOAL_P95_M = 0.5


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SetComparison:
    """A predicted unsafe set against a reference unsafe set on one slice.

    false_safe_rate   = |ref unsafe and pred safe| / |ref unsafe|   (over h < 0; NaN if no ref-unsafe state)
    false_unsafe_rate = |ref safe and pred unsafe| / |ref safe|     (over h < 0)
    iou               = |both unsafe| / |either unsafe|             (the unsafe sets as they are, obstacle
                                                                      interior included; 1 if both are empty)
    iou_free          = the same over h < 0 only: the crescent where the verdict matters, much stricter
    boundary_p95_m    = 95th percentile of the distances from each boundary point of one set to the
                        nearest boundary point of the other, both directions pooled (inf if exactly
                        one set has a boundary, 0 if neither has)
    """

    iou: float
    iou_free: float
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
    union, union_free = int((ref | pred).sum()), int((r | p).sum())
    return SetComparison(
        iou=1.0 if union == 0 else float((ref & pred).sum()) / union,
        iou_free=1.0 if union_free == 0 else float((r & p).sum()) / union_free,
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
# ~1000 manoeuvres: finer amplitudes, rates and brake levels, more switch times (same physical limits)
RICH_LIBRARY = LibraryConfig(
    amplitude_multiples=(0.4, 0.5, 0.6, 0.75, 0.9, 1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0),
    amplitude_end_stop_fractions=(0.25, 0.5, 0.75, 1.0),
    steer_rates_radps=(0.3, 0.6, 0.9, 1.2, 1.5),
    counter_hold_s=(0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.4),
    brake_levels=(0.3, 0.5, 0.7, 0.8, 0.9, 1.0, 1.1, 1.3, 2.0),
    brake_rise_s=(0.05, 0.1, 0.2, 0.3),
    brake_steer_levels=(0.1, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0),
    brake_then_s=(0.15, 0.3, 0.45, 0.6, 0.8, 1.0, 1.3),
    steer_then_s=(0.2, 0.4, 0.6, 0.8, 1.2),
)


class TShapeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    bar_width_m: float = Field(12.0, gt=0.0)
    bar_depth_m: float = Field(2.0, gt=0.0)
    stem_length_m: float = Field(8.0, gt=0.0)
    stem_width_m: float = Field(3.0, gt=0.0)


class LeadCase(BaseModel):
    """A moving-obstacle slice family: a lead car on the ego's heading (yaw 0, vy = r = 0) that
    drives at speed_ratio x the ego's speed and brakes from t = 0 at decel_frac x mu g."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    label: str
    speed_ratio: float = Field(ge=0.0, le=2.0)
    decel_frac: float = Field(0.0, ge=0.0, le=1.0)

    def lead(self, vx_mps: float, mu: float, gravity_mps2: float) -> LeadMotion:
        return LeadMotion(self.speed_ratio * vx_mps, self.decel_frac * mu * gravity_mps2)


class ValidationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    speeds_mps: tuple[float, ...] = (8.0, 12.5, 16.0)
    yaws_rad: tuple[float, ...] = (-0.2, 0.0, 0.2)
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
    library_check: LibraryConfig | None = Field(
        RICH_LIBRARY, description="a denser library run on the yaw = 0 slices of the first ellipse: how converged the oracle is"
    )
    lead_ellipse_m: tuple[float, float] = Field((5.0, 2.5), description="the lead car's envelope (the lead_braking scenario's)")
    lead_cases: tuple[LeadCase, ...] = (
        LeadCase(label="lead cruising at 0.6 v", speed_ratio=0.6),
        LeadCase(label="lead at the same speed", speed_ratio=1.0),
        LeadCase(label="lead at the same speed braking at 0.8 mu g", speed_ratio=1.0, decel_frac=0.8),
    )
    lead_speeds_mps: tuple[float, ...] = (8.0, 12.5, 16.0)
    lead_mus: tuple[float, ...] = (0.75, 0.85, 0.9)
    body_rates: tuple[tuple[float, float], ...] = Field(
        ((-0.4, 0.2), (0.3, -0.1)),
        description="(vy m/s, r rad/s) of extra static slices (first ellipse, nominal mu, yaw 0, every speed): "
        "a car already turning or sliding; learned vs oracle only (the grid VI has vy = r = 0)",
    )


PRESETS: dict[str, ValidationConfig] = {
    # what docs/reachability_validation.md is made from: ~10 min on 2 cores
    "full": ValidationConfig(name="full"),
    # iterating on a model: every slice family and the full oracle, on 1 m slices and a coarse VI grid
    "medium": ValidationConfig(
        name="medium",
        step_m=1.0,
        library_check=None,
        figure_speeds_mps=(),
        grid=ValueGrid(xy_step_m=1.0, yaw_step_rad=0.1, v_levels_mps=tuple(float(v) for v in np.arange(0.0, 16.01, 0.5))),
    ),
    # a quick look (and the CLI test): coarse grids, a smaller library, no friction sweep
    "small": ValidationConfig(
        name="small",
        step_m=1.0,
        mu_sensitivity=(),
        library_check=None,
        lead_speeds_mps=(12.5,),
        lead_mus=(0.85,),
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
    mu: float
    obstacle_vx_mps: float = 0.0
    vy_mps: float = 0.0
    yaw_rate_radps: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.xs_m), len(self.ys_m))

    def states(self) -> NDArray[np.float64]:
        """[N, 6] obstacle-frame states [x_rel, y_rel, yaw_rel, vx, vy, r], x-major."""
        x, y = np.meshgrid(self.xs_m, self.ys_m, indexing="ij")
        n = x.size
        return np.column_stack([x.ravel(), y.ravel(), np.full(n, self.yaw_rad), np.full(n, self.vx_mps),
                                np.full(n, self.vy_mps), np.full(n, self.yaw_rate_radps)])

    def features(self) -> NDArray[np.float64]:
        """[N, len(VH_FEATURES)] V_h input in VH_FEATURES order: a static obstacle, friction mu."""
        a, b = self.obstacle.semi_axes_m
        s = self.states()
        n = len(s)
        return np.column_stack([s, np.full(n, a), np.full(n, b), np.full(n, self.obstacle_vx_mps), np.full(n, self.mu)])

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
    from controller.manifest import MANIFEST_NAME as MODELS_MANIFEST
    from controller.manifest import load_manifest
    from controller.models import Network

    models_dir = Path(models_dir)
    manifest = load_manifest(models_dir / MODELS_MANIFEST)
    net = Network("vh", models_dir / manifest.vh.file, manifest.vh)
    cfg = manifest.vh.training.config

    def vh_fn(features: NDArray[np.float64]) -> NDArray[np.float64]:
        return net.evaluate(features, VH_FEATURES)  # an older network takes its subset of the columns

    def _num(*keys: str) -> float | None:
        # breadth first through nested sections (the export nests them: {"learn": ..., "dataset": ...})
        level: list[dict[str, Any]] = [cfg]
        while level:
            for d in level:
                for k in keys:
                    if isinstance(d.get(k), (int, float)) and not isinstance(d.get(k), bool):
                        return float(d[k])
            level = [v for d in level for v in d.values() if isinstance(v, dict)]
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
@dataclass(frozen=True)
class FigurePanel:
    """One heatmap of paper Fig. 2: V on the window at yaw = vy = r = 0 and the oracle's unsafe set."""

    obstacle: Obstacle
    vx_mps: float
    source: str
    values: NDArray[np.float64]  # [len(xs), len(ys)]
    oracle_unsafe: NDArray[np.bool_]


@dataclass
class Validation:
    config: ValidationConfig
    mu: float
    gamma_learner: float
    h_clip_min: float | None
    decision_dt_s: float
    learned: str | None
    xs_m: NDArray[np.float64]
    ys_m: NDArray[np.float64]
    slices: list[SliceResult]
    sensitivity: list[dict[str, Any]]  # learned vs oracle at other frictions, per slice
    moving: list[SliceResult]  # lead-car slices: learned vs oracle (obstacle label names the case and mu)
    by_mu: list[SliceResult]  # yaw-0 static slices at the other frictions: learned vs oracle (label names mu)
    turning: list[SliceResult]  # static slices with vy, r != 0: learned vs oracle (label names vy, r)
    library_check: list[dict[str, Any]]  # oracle vs the richer check library, per slice
    vi_runs: list[dict[str, Any]]
    oracle_library: dict[str, int]  # family -> count
    figure: list[FigurePanel]
    timings_s: dict[str, float]


def run_validation(
    config: ValidationConfig,
    learned: LearnedVh | None,
    params: Any | None = None,
    progress: bool = False,
) -> Validation:
    """Evaluate every slice with every reference (and the learned V_h if given), and the Fig. 2 panels."""
    import structlog
    from tqdm import tqdm

    from training.sim.vehicle import VehicleParams

    log = structlog.get_logger("reachsteer.validate_reach")
    params = params or VehicleParams()
    mu = float(params.friction_nominal if config.mu is None else config.mu)
    gamma_l = learned.gamma if learned and learned.gamma is not None else config.gamma_learner
    clip = learned.h_clip_min if learned and learned.h_clip_min is not None else config.h_clip_min
    dt = learned.decision_dt_s if learned and learned.decision_dt_s is not None else config.decision_dt_s
    model = ReducedModel.from_vehicle(params, mu=mu)
    timings = {"oracle": 0.0, "grid_vi": 0.0, "learned": 0.0}
    vi_runs: list[dict[str, Any]] = []

    def solve(ob: Obstacle, gamma: float, h_clip: float | None) -> GridValue:
        t0 = time.perf_counter()
        gv = value_iteration(ob, model, config.grid, gamma, dt, h_clip_min=h_clip, tol=config.vi_tol, progress=progress)
        timings["grid_vi"] += time.perf_counter() - t0
        vi_runs.append({"obstacle": ob.label, "gamma": gamma, "h_clip_min": h_clip, "sweeps": gv.sweeps,
                        "residual": gv.residual, "converged": gv.converged})
        log.info("grid_vi", obstacle=ob.label, gamma=gamma, sweeps=gv.sweeps, residual=gv.residual)
        return gv

    def oracle_unsafe(o: RolloutOracle, states: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.bool_]:
        t0 = time.perf_counter()
        out = ~o.evaluate(states).avoidable.reshape(shape)
        timings["oracle"] += time.perf_counter() - t0
        return out

    def learned_unsafe(sl: Slice) -> NDArray[np.bool_]:
        t0 = time.perf_counter()
        out = unsafe_from_vh(learned.vh_fn, sl)  # type: ignore[union-attr]
        timings["learned"] += time.perf_counter() - t0
        return out

    xs = _axis(*config.window_x_m, config.step_m)
    ys = _axis(*config.window_y_m, config.step_m)
    slices: list[SliceResult] = []
    sensitivity: list[dict[str, Any]] = []
    by_mu: list[SliceResult] = []
    library_check: list[dict[str, Any]] = []
    vi_one: dict[str, GridValue] = {}
    for i, (a, b) in enumerate(config.ellipses_m):
        ob = Ellipse(a, b)
        vi1 = solve(ob, 1.0, None)
        # undiscounted learner: the clip changes no sign, so its grid VI is the γ = 1 one
        vil = vi1 if gamma_l >= 1.0 else solve(ob, gamma_l, clip)
        vi_one[ob.label] = vi1
        oracles = {m: RolloutOracle(ob, params, mu=m, config=config.oracle) for m in (mu, *config.mu_sensitivity)}
        todo = [(v, y) for v in config.speeds_mps for y in config.yaws_rad]
        for vx, yaw in tqdm(todo, desc=f"slices {ob.label}", disable=not progress, leave=False):
            sl = Slice(ob, vx, yaw, xs, ys, mu)
            st, free = sl.states(), sl.free()
            unsafe = {
                "oracle": oracle_unsafe(oracles[mu], st, sl.shape),
                "vi_1": unsafe_from_vh(vi1.vh_fn, sl),
                "vi_learner": unsafe_from_vh(vil.vh_fn, sl),
            }
            if learned is not None:
                unsafe["learned"] = learned_unsafe(sl)
                for m in config.mu_sensitivity:  # the learned V_h told the friction (a network input)
                    pred = learned_unsafe(Slice(ob, vx, yaw, xs, ys, m))
                    ref = oracle_unsafe(oracles[m], st, sl.shape)
                    c = compare_sets(ref, pred, free, xs, ys)
                    sensitivity.append({"obstacle": ob.label, "vx_mps": vx, "yaw_rad": yaw, "mu": m, **asdict(c)})
                    if yaw == 0.0:
                        by_mu.append(SliceResult(f"{ob.label}, μ {m:g}", vx, yaw, {"oracle": ref, "learned": pred},
                                                 {"learned|oracle": c}))
            if i == 0 and yaw == 0.0 and config.library_check is not None:
                rich = RolloutOracle(ob, params, mu=mu, config=config.oracle.model_copy(update={"library": config.library_check}))
                rich_unsafe = oracle_unsafe(rich, st, sl.shape)
                library_check.append({
                    "obstacle": ob.label, "vx_mps": vx, "yaw_rad": yaw, "n_library": len(oracles[mu].library(vx)),
                    "n_check_library": len(rich.library(vx)), "unsafe": int((unsafe["oracle"] & free).sum()),
                    "unsafe_check": int((rich_unsafe & free).sum()),
                    "rescued_by_check": int((unsafe["oracle"] & ~rich_unsafe & free).sum()),
                    "lost_by_check": int((~unsafe["oracle"] & rich_unsafe & free).sum()),
                })
            r = SliceResult(ob.label, vx, yaw, unsafe)
            for pred, ref, _ in COMPARISONS:
                if pred in unsafe and ref in unsafe:
                    r.comparisons[f"{pred}|{ref}"] = compare_sets(unsafe[ref], unsafe[pred], free, xs, ys)
            slices.append(r)
            log.info("slice", obstacle=ob.label, vx_mps=vx, yaw_rad=yaw,
                     **{k: round(c.iou, 4) for k, c in r.comparisons.items()})

    moving: list[SliceResult] = []
    lead_ob = Ellipse(*config.lead_ellipse_m)
    todo_lead = [(c, v, m) for c in config.lead_cases for m in config.lead_mus for v in config.lead_speeds_mps]
    for case, vx, m in tqdm(todo_lead if learned is not None else [], desc="lead slices", disable=not progress, leave=False):
        lead = case.lead(vx, m, params.gravity_mps2)
        sl = Slice(lead_ob, vx, 0.0, xs, ys, m, lead.v0_mps)
        o = RolloutOracle(lead_ob, params, mu=m, config=config.oracle, lead=lead)
        unsafe = {"oracle": oracle_unsafe(o, sl.states(), sl.shape), "learned": learned_unsafe(sl)}
        r = SliceResult(f"{case.label}, μ {m:g}", vx, 0.0, unsafe)
        r.comparisons["learned|oracle"] = compare_sets(unsafe["oracle"], unsafe["learned"], sl.free(), xs, ys)
        moving.append(r)
        log.info("lead_slice", case=case.label, mu=m, vx_mps=vx, iou=round(r.comparisons["learned|oracle"].iou, 4))

    turning: list[SliceResult] = []
    first = Ellipse(*config.ellipses_m[0])
    todo_turn = [(v, vy, r) for vy, r in config.body_rates for v in config.speeds_mps]
    o_turn = RolloutOracle(first, params, mu=mu, config=config.oracle)
    for vx, vy, yr in tqdm(todo_turn if learned is not None else [], desc="turning slices", disable=not progress, leave=False):
        sl = Slice(first, vx, 0.0, xs, ys, mu, vy_mps=vy, yaw_rate_radps=yr)
        unsafe = {"oracle": oracle_unsafe(o_turn, sl.states(), sl.shape), "learned": learned_unsafe(sl)}
        r = SliceResult(f"{first.label}, vy {vy:g} m/s, r {yr:g} rad/s", vx, 0.0, unsafe)
        r.comparisons["learned|oracle"] = compare_sets(unsafe["oracle"], unsafe["learned"], sl.free(), xs, ys)
        turning.append(r)
        log.info("turning_slice", vy_mps=vy, r_radps=yr, vx_mps=vx, iou=round(r.comparisons["learned|oracle"].iou, 4))

    figure: list[FigurePanel] = []
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    figure_shapes = (_t_shape(config), circle(config.circle_radius_m), Ellipse(*config.ellipses_m[0]))
    for ob in figure_shapes if config.figure_speeds_mps else ():
        axes = ob.semi_axes_m
        use_learned = learned is not None and axes is not None
        gv = None if use_learned else vi_one.get(ob.label) or solve(ob, 1.0, None)
        o = RolloutOracle(ob, params, mu=mu, config=config.oracle)
        for v in config.figure_speeds_mps:
            st = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size), np.full(X.size, v), np.zeros((X.size, 2))])
            if use_learned:
                feats = np.column_stack([st, np.full(X.size, axes[0]), np.full(X.size, axes[1]),  # type: ignore[index]
                                         np.zeros(X.size), np.full(X.size, mu)])  # fmt: skip
                values = np.asarray(learned.vh_fn(feats), dtype=np.float64)  # type: ignore[union-attr]
                source = "learned V_h (ONNX)"
            else:
                values = gv(X.ravel(), Y.ravel(), 0.0, v)  # type: ignore[misc]
                source = "grid VI of the same operator at γ = 1"
            figure.append(FigurePanel(ob, v, source, values.reshape(X.shape), oracle_unsafe(o, st, X.shape)))
    return Validation(
        config=config, mu=mu, gamma_learner=gamma_l, h_clip_min=clip, decision_dt_s=dt,
        learned=learned.description if learned else None, xs_m=xs, ys_m=ys, slices=slices,
        sensitivity=sensitivity, moving=moving, by_mu=by_mu, turning=turning, library_check=library_check, vi_runs=vi_runs,
        oracle_library=_count(RolloutOracle(Ellipse(*config.ellipses_m[0]), params, mu=mu, config=config.oracle).library(10.0)),
        figure=figure, timings_s=timings,
    )


def _t_shape(config: ValidationConfig) -> TShape:
    return TShape(**config.t_shape.model_dump())


def _count(lib: list[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for m in lib:
        out[m.family] = out.get(m.family, 0) + 1
    return out
