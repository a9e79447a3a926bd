"""Rendering of a `validate.Validation`: the markdown report, the metrics JSON and the PNGs.

Nothing here computes a verdict; it only aggregates and draws what `run_validation` produced.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from training.reach.shapes import Ellipse
from training.reach.validate import COMPARISONS, GOAL_FALSE_SAFE, GOAL_IOU, GOAL_P95_M, SetComparison, Validation

REPORT_NAME = "reachability_validation.md"
METRICS_NAME = "reachability_validation.json"
FIG2_NAME = "reach_fig2.png"
MOVING_PNG = "reach_validation_moving.png"
TURNING_PNG = "reach_validation_turning.png"
STYLE = {  # method -> (colour, line style, legend)
    "oracle": ("black", "-", "rollout oracle (full vehicle)"),
    "learned": ("tab:red", "--", "learned V_h = 0"),
    "vi_1": ("tab:blue", ":", "grid VI, γ = 1"),
    "vi_learner": ("tab:green", "-.", "grid VI, learner's γ"),
}


def summary(val: Validation) -> dict[str, dict[str, float]]:
    """Per comparison over all slices: pooled and worst false-safe, worst false-unsafe, IoUs, worst P95."""
    out: dict[str, dict[str, float]] = {}
    for pred, ref, _ in COMPARISONS:
        key = f"{pred}|{ref}"
        cs = [s.comparisons[key] for s in val.slices if key in s.comparisons]
        if not cs:
            continue
        n_ru = sum(c.n_ref_unsafe for c in cs)
        out[key] = {
            "false_safe_pooled": sum(c.n_false_safe for c in cs) / n_ru if n_ru else math.nan,
            "false_safe_worst": _nanmax([c.false_safe_rate for c in cs]),
            "false_unsafe_worst": _nanmax([c.false_unsafe_rate for c in cs]),
            "iou_mean": float(np.mean([c.iou for c in cs])),
            "iou_worst": float(np.min([c.iou for c in cs])),
            "iou_free_mean": float(np.mean([c.iou_free for c in cs])),
            "iou_free_worst": float(np.min([c.iou_free for c in cs])),
            "boundary_p95_worst_m": float(np.max([c.boundary_p95_m for c in cs])),
        }
    return out


def _nanmax(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return max(finite) if finite else math.nan


def goal_met(val: Validation) -> bool | None:
    """Learned vs oracle on every slice: false-safe <= 2 % and IoU >= 0.9; None without a learned model."""
    s = summary(val).get("learned|oracle")
    if s is None:
        return None
    return bool(s["false_safe_worst"] <= GOAL_FALSE_SAFE and s["iou_worst"] >= GOAL_IOU
                and s["boundary_p95_worst_m"] <= GOAL_P95_M)


def families(val: Validation) -> list[dict[str, Any]]:
    """Learned vs oracle per slice family: static per size at the nominal mu, static at each other mu,
    each lead case, each turning body state; pooled and worst false-safe, IoU, P95."""
    groups: dict[str, list[SetComparison]] = {}
    for sl in val.slices:
        if "learned|oracle" in sl.comparisons:
            groups.setdefault(f"static {sl.obstacle}, μ {val.mu:g}", []).append(sl.comparisons["learned|oracle"])
    for r in val.sensitivity:
        c = SetComparison(**{k: r[k] for k in SetComparison.__dataclass_fields__})
        groups.setdefault(f"static {r['obstacle']}, μ {r['mu']:g}", []).append(c)
    for r in val.moving:  # one family per lead case, all frictions and speeds
        groups.setdefault(r.obstacle.rsplit(", μ", 1)[0], []).append(r.comparisons["learned|oracle"])
    for r in val.turning:
        groups.setdefault(r.obstacle, []).append(r.comparisons["learned|oracle"])
    out = []
    for name, cs in groups.items():
        n_ru = sum(c.n_ref_unsafe for c in cs)
        out.append({
            "family": name, "slices": len(cs), "n_ref_unsafe": n_ru,
            "false_safe_pooled": sum(c.n_false_safe for c in cs) / n_ru if n_ru else math.nan,
            "false_safe_worst": _nanmax([c.false_safe_rate for c in cs]),
            "false_unsafe_worst": _nanmax([c.false_unsafe_rate for c in cs]),
            "iou_mean": float(np.mean([c.iou for c in cs])), "iou_worst": float(np.min([c.iou for c in cs])),
            "iou_free_mean": float(np.mean([c.iou_free for c in cs])),
            "p95_median_m": float(np.median([c.boundary_p95_m for c in cs])),
            "p95_worst_m": float(np.max([c.boundary_p95_m for c in cs])),
        })
    return out


def metrics_json(val: Validation) -> dict[str, Any]:
    return {
        "config": val.config.model_dump(mode="json"),
        "mu": val.mu,
        "gamma_learner": val.gamma_learner,
        "h_clip_min": val.h_clip_min,
        "decision_dt_s": val.decision_dt_s,
        "learned": val.learned,
        "goal_met": goal_met(val),
        "summary": summary(val),
        "families": families(val),
        "slices": [
            {"obstacle": s.obstacle, "vx_mps": s.vx_mps, "yaw_rad": s.yaw_rad,
             "comparisons": {k: asdict(c) for k, c in s.comparisons.items()}}
            for s in val.slices
        ],
        "friction_sensitivity": val.sensitivity,
        "moving": [{"case": r.obstacle, "vx_mps": r.vx_mps, **asdict(r.comparisons["learned|oracle"])} for r in val.moving],
        "turning": [{"case": r.obstacle, "vx_mps": r.vx_mps, **asdict(r.comparisons["learned|oracle"])} for r in val.turning],
        "library_check": val.library_check,
        "grid_vi": val.vi_runs,
        "oracle_library": val.oracle_library,
        "timings_s": val.timings_s,
    }


def _finite_or_none(obj: Any) -> Any:
    """Strict JSON: NaN (undefined rate) and inf (one boundary missing) become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def _slug(text: str) -> str:
    out = "".join(ch if ch.isalnum() else "_" for ch in text)
    while "__" in out:
        out = out.replace("__", "_")
    return out.strip("_")


def _pyplot():  # noqa: ANN202 - matplotlib module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_slices(val: Validation, out_dir: Path) -> list[Path]:
    """One PNG per ellipse: every slice with every method's CARS boundary drawn over each other."""
    plt = _pyplot()
    xs, ys = val.xs_m, val.ys_m
    speeds, yaws = val.config.speeds_mps, val.config.yaws_rad
    paths = []
    for a, b in val.config.ellipses_m:
        ob = Ellipse(a, b)
        label, outline = ob.label, ob.outline()
        rows = [s for s in val.slices if s.obstacle == label]
        fig, axes = plt.subplots(len(speeds), len(yaws), figsize=(4.0 * len(yaws), 2.3 * len(speeds) + 0.8),
                                 sharex=True, sharey=True, squeeze=False, layout="constrained")
        for s in rows:
            ax = axes[speeds.index(s.vx_mps)][yaws.index(s.yaw_rad)]
            ax.fill(outline[:, 0], outline[:, 1], color="0.85", zorder=0)
            for method, (color, ls, _) in STYLE.items():
                m = s.unsafe.get(method)
                if m is not None and m.any() and not m.all():
                    ax.contour(xs, ys, m.T.astype(float), levels=[0.5], colors=color, linestyles=ls, linewidths=1.3)
            key = "learned|oracle" if "learned|oracle" in s.comparisons else "vi_1|oracle"
            c = s.comparisons[key]
            ax.set_title(f"vx {s.vx_mps:g} m/s, yaw {s.yaw_rad:+g} rad — {key.split('|')[0]} vs oracle:\n"
                         f"IoU {c.iou:.2f} (h<0: {c.iou_free:.2f}), false-safe {_fmt(c.false_safe_rate, True)}, "
                         f"P95 {c.boundary_p95_m:.2f} m", fontsize=7)
            ax.set_aspect("equal")
            ax.set_xlim(xs[0], xs[-1])
            ax.set_ylim(ys[0], ys[-1])
            ax.tick_params(labelsize=7)
        for ax in axes[-1]:
            ax.set_xlabel("x_rel [m]", fontsize=8)
        for ax in axes[:, 0]:
            ax.set_ylabel("y_rel [m]", fontsize=8)
        handles = [plt.Line2D([], [], color=c, ls=ls, label=lab if m != "vi_learner" else f"grid VI, γ = {val.gamma_learner:g}")
                   for m, (c, ls, lab) in STYLE.items() if any(m in s.unsafe for s in rows)]
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
        fig.suptitle(f"CARS boundaries, {label}; vehicle travels +x, grey: obstacle, vy = r = 0", fontsize=10)
        path = out_dir / f"reach_validation_{_slug(label)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_rows(val: Validation, results: list[Any], outline: np.ndarray, title: str, path: Path) -> Path | None:
    """Learned over oracle boundaries: one row per result label (case, friction), one column per speed."""
    if not results:
        return None
    plt = _pyplot()
    xs, ys = val.xs_m, val.ys_m
    rows = list(dict.fromkeys(s.obstacle for s in results))
    speeds = list(dict.fromkeys(s.vx_mps for s in results))
    fig, axes = plt.subplots(len(rows), len(speeds), figsize=(4.0 * len(speeds), 2.0 * len(rows) + 0.8),
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    for s in results:
        ax = axes[rows.index(s.obstacle)][speeds.index(s.vx_mps)]
        ax.fill(outline[:, 0], outline[:, 1], color="0.85", zorder=0)
        for method in ("oracle", "learned"):
            color, ls, _ = STYLE[method]
            m = s.unsafe[method]
            if m.any() and not m.all():
                ax.contour(xs, ys, m.T.astype(float), levels=[0.5], colors=color, linestyles=ls, linewidths=1.3)
        c = s.comparisons["learned|oracle"]
        ax.set_title(f"{s.obstacle}, vx {s.vx_mps:g} m/s:\nIoU {c.iou:.2f} (h<0: {c.iou_free:.2f}), false-safe "
                     f"{_fmt(c.false_safe_rate, True)}, P95 {c.boundary_p95_m:.2f} m", fontsize=6)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    handles = [plt.Line2D([], [], color=STYLE[m][0], ls=STYLE[m][1], label=STYLE[m][2]) for m in ("oracle", "learned")]
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_figure2(val: Validation, out_dir: Path) -> tuple[Path, list[str]]:
    """Paper Fig. 2: V_h heatmaps with the CARS boundary (V_h = 0, blue dashed) and the oracle's (black)."""
    plt = _pyplot()
    shapes = list(dict.fromkeys(p.obstacle.label for p in val.figure))
    speeds = list(dict.fromkeys(p.vx_mps for p in val.figure))
    fig, axes = plt.subplots(len(shapes), len(speeds), figsize=(4.0 * len(speeds), 2.3 * len(shapes) + 0.8),
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    vmin, vmax = -6.0, 1.0
    xs, ys = val.xs_m, val.ys_m
    captions: list[str] = []
    im = None
    for p in val.figure:
        row, col = shapes.index(p.obstacle.label), speeds.index(p.vx_mps)
        letter = "abcdefgh"[row]
        if col == 0:
            captions.append(f"({letter}) {p.obstacle.label}: {p.source}")
        ax = axes[row][col]
        im = ax.pcolormesh(xs, ys, np.clip(p.values, vmin, vmax).T, cmap="viridis", vmin=vmin, vmax=vmax, shading="nearest")
        if p.values.max() > 0.0 > p.values.min():
            ax.contour(xs, ys, p.values.T, levels=[0.0], colors="tab:blue", linestyles="--", linewidths=1.5)
        if p.oracle_unsafe.any():
            ax.contour(xs, ys, p.oracle_unsafe.T.astype(float), levels=[0.5], colors="black", linewidths=0.9)
        outline = p.obstacle.outline()
        ax.plot(outline[:, 0], outline[:, 1], color="white", lw=0.8)
        ax.set_title(f"{letter}) {p.obstacle.name}, vx = {p.vx_mps:g} m/s", fontsize=8)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("x_rel [m]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("y_rel [m]", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.7, label=f"V_h, clipped to [{vmin:g}, {vmax:g}]")
    fig.suptitle("V_h and the CARS boundary (blue dashed: V_h = 0; black: rollout oracle); yaw = vy = r = 0",
                 fontsize=10)
    path = out_dir / FIG2_NAME
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path, captions


def _fmt(x: float, pct: bool = False) -> str:
    if math.isnan(x):
        return "–"
    if math.isinf(x):
        return "∞"
    return f"{100 * x:.1f}%" if pct else f"{x:.2f}"


def _slice_table(title: str, intro: str, rows: Any, tag: str, png: str) -> list[str]:
    """One markdown section: learned vs oracle per slice, then its plot."""
    lines = [f"## {title}", "", intro, "",
             "| case | vx m/s | ref-unsafe (h<0) | false-safe | false-unsafe | IoU | IoU h<0 | P95 m |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r.comparisons["learned|oracle"]
        lines.append(f"| {r.obstacle} | {r.vx_mps:g} | {c.n_ref_unsafe} | {_fmt(c.false_safe_rate, True)} | "
                     f"{_fmt(c.false_unsafe_rate, True)} | {c.iou:.2f} | {c.iou_free:.2f} | {c.boundary_p95_m:.2f} |")
    return lines + ["", f"![{tag}]({png})", ""]


def write_report(
    val: Validation, out_dir: Path, slice_plots: list[Path], fig2: Path | None, fig2_captions: list[str]
) -> Path:
    cfg, oc = val.config, val.config.oracle
    s = summary(val)
    lib_total = sum(val.oracle_library.values())
    lines = [
        "# Reachability validation: V_h against independent ground truths",
        "",
        f"Generated by `reachsteer validate-reach --config {cfg.name}`; do not edit by hand, rerun it. "
        f"Metrics as JSON: [{METRICS_NAME}]({METRICS_NAME}).",
        "",
        "## What is compared",
        "",
        f"- **oracle** (`training/reach/oracle.py`): rollouts in the full vehicle model at {1000 * oc.dt_s:g} ms, "
        f"friction μ = {val.mu:g}. A state is avoidable if any of {lib_total} manoeuvres keeps h < 0 until the CG "
        f"has passed the obstacle or the car has stopped, within {oc.horizon_s:g} s. Library by family: "
        + ", ".join(f"{k} {v}" for k, v in val.oracle_library.items())
        + ". It is a **lower bound on avoidability**: every manoeuvre starts now and the library is finite, so a "
        "cleverer escape may exist and its unsafe set is an upper bound of the true CARS. Every avoidable verdict "
        "has a simulated witness manoeuvre.",
        "- **vi_1**, **vi_learner** (`training/reach/gridvi.py`): grid value iteration of the same operator, "
        "V ← (1−γ)h + γ max(h, min_u V(x')), on a reduced state (x_rel, y_rel, yaw, v): a friction-limited point "
        f"on constant-curvature arcs (no steering rate, yaw or side-slip lag), decision step {val.decision_dt_s:g} s, "
        f"grid {cfg.grid.xy_step_m:g} m × {cfg.grid.yaw_step_rad:g} rad × {len(cfg.grid.v_levels_mps)} speeds, "
        f"at γ = 1 and at the learner's γ = {val.gamma_learner:g} with its h clip ({val.h_clip_min}).",
        f"- **learned**: {val.learned or '*no learned model was given*: only the references are compared'}.",
        "",
        f"Slices: (x_rel, y_rel) with vy = r = 0 on x {cfg.window_x_m} m, y {cfg.window_y_m} m at {cfg.step_m:g} m. "
        "Definitions, per slice, reference first:",
        "",
        "- **false-safe rate** = states the reference calls unavoidable but the method calls safe, divided by all "
        "states the reference calls unavoidable, both counted only where h < 0 (not already in collision). "
        "This is the safety-critical number.",
        "- **false-unsafe rate** = reference-avoidable states called unsafe over all reference-avoidable states (h < 0).",
        "- **IoU** of the unsafe sets as they are (obstacle interior included); **IoU h<0** counts only states "
        "outside the obstacle, i.e. the crescent in front of it where the verdict matters: much stricter.",
        "- **P95** = 95th percentile of the nearest-point distances between the two boundaries, both directions pooled.",
        "",
        f"Goal (learned vs oracle, every slice): false-safe ≤ {100 * GOAL_FALSE_SAFE:g}%, IoU ≥ {GOAL_IOU:g} and "
        f"P95 ≤ {GOAL_P95_M:g} m.",
        "",
        "## Summary",
        "",
        "| comparison | measures | false-safe pooled / worst | false-unsafe worst | IoU mean / worst | IoU h<0 mean / worst | P95 worst |",
        "|---|---|---|---|---|---|---|",
    ]
    for pred, ref, what in COMPARISONS:
        m = s.get(f"{pred}|{ref}")
        if m:
            lines.append(
                f"| {pred} vs {ref} | {what} | {_fmt(m['false_safe_pooled'], True)} / {_fmt(m['false_safe_worst'], True)} "
                f"| {_fmt(m['false_unsafe_worst'], True)} | {_fmt(m['iou_mean'])} / {_fmt(m['iou_worst'])} "
                f"| {_fmt(m['iou_free_mean'])} / {_fmt(m['iou_free_worst'])} | {_fmt(m['boundary_p95_worst_m'])} m |"
            )
    met = goal_met(val)
    if met is not None:
        m = s["learned|oracle"]
        lines += ["", f"**Goal {'met' if met else 'not met'}** (the slices above at μ {val.mu:g}): worst false-safe "
                  f"{_fmt(m['false_safe_worst'], True)} (goal ≤ {100 * GOAL_FALSE_SAFE:g}%), worst IoU "
                  f"{_fmt(m['iou_worst'])} (goal ≥ {GOAL_IOU:g}), worst P95 {_fmt(m['boundary_p95_worst_m'])} m "
                  f"(goal ≤ {GOAL_P95_M:g} m)."]
    fam = families(val)
    if fam:
        lines += ["", "### Learned vs oracle per slice family", "",
                  "| family | slices | ref-unsafe (h<0) | false-safe pooled / worst | false-unsafe worst | IoU mean / worst "
                  "| IoU h<0 mean | P95 median / worst |", "|---|---|---|---|---|---|---|---|"]
        for f in fam:
            lines.append(f"| {f['family']} | {f['slices']} | {f['n_ref_unsafe']} | {_fmt(f['false_safe_pooled'], True)} / "
                         f"{_fmt(f['false_safe_worst'], True)} | {_fmt(f['false_unsafe_worst'], True)} | "
                         f"{_fmt(f['iou_mean'])} / {_fmt(f['iou_worst'])} | {_fmt(f['iou_free_mean'])} | "
                         f"{_fmt(f['p95_median_m'])} / {_fmt(f['p95_worst_m'])} m |")
    lines += ["", "## Per slice", ""]
    for pred, ref, what in COMPARISONS:
        key = f"{pred}|{ref}"
        rows = [x for x in val.slices if key in x.comparisons]
        if not rows:
            continue
        lines += [f"### {pred} vs {ref}: {what}", "",
                  "| obstacle | vx m/s | yaw rad | ref-unsafe (h<0) | false-safe | false-unsafe | IoU | IoU h<0 | P95 m |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for x in rows:
            c = x.comparisons[key]
            lines.append(f"| {x.obstacle} | {x.vx_mps:g} | {x.yaw_rad:+g} | {c.n_ref_unsafe} | "
                         f"{_fmt(c.false_safe_rate, True)} | {_fmt(c.false_unsafe_rate, True)} | {_fmt(c.iou)} | "
                         f"{_fmt(c.iou_free)} | {_fmt(c.boundary_p95_m)} |")
        lines.append("")
    if val.library_check:
        lines += ["## How converged the oracle's library is", "",
                  "The same slices with a denser library under the same physical limits (finer amplitudes, rates "
                  "and brake levels, more hold and switch times). States it rescues are ones the main oracle wrongly "
                  "calls unavoidable: an estimate of how far its lower bound is from converged.", "",
                  "| obstacle | vx m/s | library | unsafe (h<0) | check library | unsafe (h<0) | rescued | lost |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in val.library_check:
            lines.append(f"| {r['obstacle']} | {r['vx_mps']:g} | {r['n_library']} | {r['unsafe']} | {r['n_check_library']} "
                         f"| {r['unsafe_check']} | {r['rescued_by_check']} | {r['lost_by_check']} |")
        lines.append("")
    if val.sensitivity:
        lines += ["## Friction sensitivity: learned vs the oracle at other μ", "",
                  "The networks are given the friction (an input since reachability v2; data μ 0.7-0.95).", "",
                  "| μ | false-safe pooled | false-safe worst | IoU mean | IoU h<0 mean |", "|---|---|---|---|---|"]
        for mu in cfg.mu_sensitivity:
            rows_mu = [r for r in val.sensitivity if r["mu"] == mu]
            n_ru = sum(r["n_ref_unsafe"] for r in rows_mu)
            fs = sum(r["n_false_safe"] for r in rows_mu) / n_ru if n_ru else math.nan
            lines.append(f"| {mu:g} | {_fmt(fs, True)} | {_fmt(_nanmax([r['false_safe_rate'] for r in rows_mu]), True)} | "
                         f"{_fmt(float(np.mean([r['iou'] for r in rows_mu])))} | "
                         f"{_fmt(float(np.mean([r['iou_free'] for r in rows_mu])))} |")
        lines.append("")
    if val.moving:
        lines += _slice_table("Moving obstacles: learned vs the oracle behind a lead car",
                              "The oracle knows the lead's future (cruising, or braking from now on at the case's "
                              "deceleration until it stands); the learned V_h sees only its present velocity "
                              "(obstacle_vx_mps). An escape behind a moving lead is also ending the horizon behind it "
                              "without closing in.", val.moving, "moving", MOVING_PNG)
    if val.turning:
        lines += _slice_table("Turning or sliding car: learned vs the oracle with vy, r != 0",
                              "Static slices of the first ellipse at the nominal friction, yaw 0, the car's body state "
                              "already carrying side slip and yaw rate (the grid VI has no such state).", val.turning,
                              "turning", TURNING_PNG)
    if val.by_mu:
        lines += ["Boundaries at the other frictions (yaw 0):", ""]
        lines += [f"![mu {a:g}x{b:g}](reach_validation_mu_{_slug(Ellipse(a, b).label)}.png)" for a, b in cfg.ellipses_m]
        lines.append("")
    lines += ["## Boundaries", ""]
    for p in slice_plots:
        lines += [f"![{p.stem}]({p.name})", ""]
    if fig2 is not None:
        lines += ["## Figure 2: V_h heatmaps and the CARS boundary", "", f"![Fig. 2]({fig2.name})", ""]
        lines += [f"- {c}" for c in fig2_captions]
        lines += ["- black: the rollout oracle's boundary for the same shape (the oracle takes any h)", ""]
    lines += [
        "## Limits of this validation",
        "",
        "- Slices with side slip or yaw rate (turning table) are compared with the oracle only: the grid VI has "
        "vy = r = 0.",
        "- The oracle's unsafe set over-approximates the true CARS (finite library, onset now). Where the learned "
        "V_h calls a state safe that the oracle calls unsafe, a cleverer escape may exist; the library-convergence "
        "table bounds how much that matters. Its friction is one value"
        + ("; the friction sensitivity table compares the networks with it at other μ." if val.sensitivity
           else "; these networks know no friction."),
        "- The reduced model behind the grid VI escapes a little more easily than the full vehicle (no actuator or "
        "yaw lag, full μg laterally), so vi_1 vs oracle shows a systematic false-safe share: that is the model "
        "reduction, not an error of either code. The discount-bias row compares two runs on the same model and grid.",
        "- Counts are on a grid of the slice step; the boundary distance is quantised to about half that step.",
        "",
    ]
    lines += ["## Grid value iteration runs", "", "| obstacle | γ | h clip | sweeps | residual | converged |",
              "|---|---|---|---|---|---|"]
    for r in val.vi_runs:
        lines.append(f"| {r['obstacle']} | {r['gamma']:g} | {r['h_clip_min']} | {r['sweeps']} | {r['residual']:.1e} "
                     f"| {r['converged']} |")
    t = val.timings_s
    lines += ["", f"Wall time on this machine: oracle {t['oracle']:.0f} s, grid VI {t['grid_vi']:.0f} s, "
              f"learned V_h {t['learned']:.1f} s.", ""]
    path = out_dir / REPORT_NAME
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def write_all(val: Validation, out_dir: Path) -> Path:
    """Report, metrics JSON and every PNG into out_dir; returns the report's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plots = plot_slices(val, out_dir)
    lead = val.config.lead_ellipse_m
    plot_rows(val, val.moving, Ellipse(*lead).outline(),
              f"CARS boundaries behind a moving lead (envelope {lead[0]:g} x {lead[1]:g} m), relative frame, yaw 0",
              out_dir / MOVING_PNG)
    if val.turning:
        first = Ellipse(*val.config.ellipses_m[0])
        plot_rows(val, val.turning, first.outline(), f"CARS boundaries with vy, r != 0, {first.label}, yaw 0",
                  out_dir / TURNING_PNG)
    for a, b in val.config.ellipses_m:
        ob = Ellipse(a, b)
        plot_rows(val, [r for r in val.by_mu if r.obstacle.startswith(ob.label)], ob.outline(),
                  f"CARS boundaries at other frictions (the networks are told μ), {ob.label}, yaw 0",
                  out_dir / f"reach_validation_mu_{_slug(ob.label)}.png")
    fig2, captions = plot_figure2(val, out_dir) if val.figure else (None, [])
    text = json.dumps(_finite_or_none(metrics_json(val)), indent=1, allow_nan=False)
    (out_dir / METRICS_NAME).write_text(text, encoding="utf-8")
    return write_report(val, out_dir, plots, fig2, captions)
