"""The harness's tables (markdown + JSON + CSV), the goal table and plots of the worst cases."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tools.evaluate.cases import NO_DANGER_KINDS, Case
from tools.evaluate.harness import DRIVER_ALONE, finite, made_worse
from tools.evaluate.stats import wilson

Row = dict[str, Any]
MAX_LEVELS = 6  # a factor with more distinct values (a random sample) is binned into tertiles

# The issue's goals: (name, subset, metric, comparison, bound)
HIGH_INSIGHT_CAI = 0.9


def _mean(xs: Sequence[Any]) -> float | None:
    v = [float(x) for x in xs if finite(x)]
    return float(np.mean(v)) if v else None


def avoidable_danger(r: Row) -> bool:
    return r["case"]["kind"] == "sudden_obstacle" and r["avoidable"] is not False


def stats(rows: list[Row], source: str) -> dict[str, Any]:
    """One table row: `source`'s arm over `rows`."""
    arms = [r["arms"][source] for r in rows]
    ok = sum(not a["collided"] for a in arms)
    p = wilson(ok, len(arms))
    return {
        "n": len(arms), "success": p.rate, "success_low": p.low, "success_high": p.high,
        "mfd_m": _mean([a["mfd_m"] for a in arms]), "mnsad": _mean([a["mnsad"] for a in arms]),
        "mnsad_paper": _mean([a["mnsad_paper"] for a in arms]),
        "lateral_deviation_m": _mean([a["lateral_deviation_m"] for a in arms]),
        "cars_entries": int(sum(a["cars_entries"] for a in arms)),
        "engagement_share": _mean([a["engagement_share_after_event"] for a in arms]),
        "engaged_cases": int(sum(a["engaged_ticks"] > 0 for a in arms)),
        "made_worse": 0 if source == DRIVER_ALONE else int(sum(made_worse(r, source) for r in rows)),
    }  # fmt: skip


def _pct(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def _num(x: float | None, fmt: str = ".2f") -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:{fmt}}"


HEADER = ("arm", "n", "success [95 % CI]", "M.F.D. [m]", "M.N.S.A.D.", "M.N.S.A.D. (paper-style)",
          "max lat. dev. [m]", "CARS entries", "engaged share", "cases engaged", "made worse")  # fmt: skip


def table_lines(groups: list[tuple[str, list[Row]]], sources: Sequence[str]) -> list[str]:
    lines = ["| group | " + " | ".join(HEADER) + " |", "|---|" + "---|" * len(HEADER)]
    for name, rows in groups:
        if not rows:
            continue
        for src in (DRIVER_ALONE, *sources):
            s = stats(rows, src)
            ci = f"{_pct(s['success'])} [{_pct(s['success_low'])}, {_pct(s['success_high'])}]"
            lines.append(
                f"| {name} | {src} | {s['n']} | {ci} | {_num(s['mfd_m'], '.1f')} | {_pct(s['mnsad'])} | "
                f"{_pct(s['mnsad_paper'])} | {_num(s['lateral_deviation_m'])} | {s['cars_entries']} | "
                f"{_pct(s['engagement_share'])} | {s['engaged_cases']} | {s['made_worse']} |"
            )
    return lines


def _levels(rows: list[Row], factor: str) -> list[tuple[str, Callable[[Row], bool]]]:
    values = [r["factors"][factor] for r in rows]
    distinct = sorted(set(values), key=lambda v: (isinstance(v, str), v))
    if len(distinct) <= MAX_LEVELS or isinstance(values[0], str):
        return [(f"{v:g}" if isinstance(v, float) else str(v), lambda r, v=v: r["factors"][factor] == v) for v in distinct]
    edges = np.quantile(np.asarray(values, dtype=float), [0.0, 1 / 3, 2 / 3, 1.0])
    out = []
    for i in range(3):
        lo, hi = edges[i], edges[i + 1]
        last = i == 2
        out.append((f"[{lo:.3g}, {hi:.3g}{']' if last else ')'}",
                    lambda r, lo=lo, hi=hi, last=last: lo <= r["factors"][factor] < hi or (last and r["factors"][factor] == hi)))
    return out


def goals(rows: list[Row], source: str) -> list[dict[str, Any]]:
    """The issue's goals for one action source, each with its figure."""
    sudden = [r for r in rows if avoidable_danger(r)]

    def at(cai: float) -> list[Row]:
        return [r for r in sudden if abs(r["case"]["cai"] - cai) < 1e-9]

    s03, s07 = stats(at(0.3), source) if at(0.3) else None, stats(at(0.7), source) if at(0.7) else None
    good = [r for r in at(HIGH_INSIGHT_CAI) if not r["arms"][DRIVER_ALONE]["collided"]]
    no_danger = [r for r in rows if r["case"]["kind"] in NO_DANGER_KINDS]
    worse = sum(made_worse(r, source) for r in rows)
    out = [
        {"goal": "success, CAI 0.3, avoidable", "target": ">= 95 %", "value": s03 and s03["success"], "n": s03 and s03["n"],
         "met": bool(s03 and s03["success"] >= 0.95)},
        {"goal": "success, CAI 0.7, avoidable", "target": ">= 99 %", "value": s07 and s07["success"], "n": s07 and s07["n"],
         "met": bool(s07 and s07["success"] >= 0.99)},
        {"goal": "made-worse cases (all kinds)", "target": "0", "value": worse, "n": len(rows), "met": worse == 0},
        {"goal": "M.N.S.A.D., CAI 0.7, avoidable", "target": "<= 15 %", "value": s07 and s07["mnsad"],
         "n": s07 and s07["n"], "met": bool(s07 and s07["mnsad"] is not None and s07["mnsad"] <= 0.15)},
    ]  # fmt: skip
    sg = stats(good, source) if good else None
    out.append({"goal": f"M.N.S.A.D., CAI {HIGH_INSIGHT_CAI} driver who avoids alone", "target": "<= 5 %",
                "value": sg and sg["mnsad"], "n": sg and sg["n"],
                "met": bool(sg and sg["mnsad"] is not None and sg["mnsad"] <= 0.05)})  # fmt: skip
    engaged = sum(r["arms"][source]["engaged_ticks"] > 0 for r in no_danger)
    out.append({"goal": "no-danger cases with any engagement", "target": "0", "value": engaged, "n": len(no_danger),
                "met": bool(no_danger) and engaged == 0})  # fmt: skip
    return out


def goal_lines(rows: list[Row], sources: Sequence[str]) -> list[str]:
    lines = ["| goal | target | " + " | ".join(sources) + " |", "|---|---|" + "---|" * len(sources)]
    per = {s: goals(rows, s) for s in sources}
    for i, g in enumerate(per[sources[0]]):
        cells = []
        for s in sources:
            v = per[s][i]
            val = v["value"]
            txt = _pct(val) if isinstance(val, float) else ("–" if val is None else str(val))
            cells.append(f"{txt} (n={v['n']}) {'✓' if v['met'] else '✗'}")
        lines.append(f"| {g['goal']} | {g['target']} | " + " | ".join(cells) + " |")
    return lines


def markdown(rows: list[Row], sources: Sequence[str], meta: dict[str, Any]) -> str:
    sudden = [r for r in rows if r["case"]["kind"] == "sudden_obstacle"]
    groups = [
        ("sudden obstacle, avoidable", [r for r in sudden if r["avoidable"] is not False]),
        ("sudden obstacle, unavoidable at detection", [r for r in sudden if r["avoidable"] is False]),
        ("lead braking", [r for r in rows if r["case"]["kind"] == "lead_braking"]),
        ("no danger", [r for r in rows if r["case"]["kind"] in NO_DANGER_KINDS]),
    ]
    md = [f"# reachsteer evaluate: {meta['label']}", "",
          f"{len(rows)} cases, {meta['duration_s']:g} s each; arms: driver alone, " + ", ".join(sources)
          + f"; {meta['wall_s']:.0f} s wall on {meta['workers']} worker(s) ({meta['cpu_s']:.0f} s CPU), "
          f"load average at start {meta['load_start']}, at end {meta['load_end']}.", "",
          "## Goals", "", *goal_lines(rows, sources), "", "## Overall", "", *table_lines(groups, sources), ""]  # fmt: skip
    avoidable = groups[0][1]
    for factor in ("cai", "v0_mps", "mu", "size_m", "obstacle_a_m", "obstacle_b_m", "offset_m", "t_m_s", "k_lambda",
                   "gap_m"):  # fmt: skip
        levels = {r["factors"][factor] for r in avoidable}
        # the grid's sizes are categories; a sample's (one per case) are broken down by their semi-axes
        redundant = factor == "size_m" and len(levels) > MAX_LEVELS
        same_as_size = factor in ("obstacle_a_m", "obstacle_b_m") and len(levels) <= MAX_LEVELS
        if len(levels) < 2 or redundant or same_as_size:
            continue
        md += [f"## Sudden obstacle (avoidable) by {factor}", ""]
        md += table_lines([(f"{factor} {lab}", [r for r in avoidable if sel(r)]) for lab, sel in _levels(avoidable, factor)],
                          sources)  # fmt: skip
        md.append("")
    kinds = sorted({r["case"]["kind"] for r in rows})
    if len(kinds) > 1:
        md += ["## By scenario kind", "", *table_lines([(k, [r for r in rows if r["case"]["kind"] == k]) for k in kinds],
                                                       sources), ""]  # fmt: skip
    worse = [(s, r) for s in sources for r in rows if made_worse(r, s)]
    md += ["## Made-worse cases", ""]
    md += [f"- {s}: case {r['case']['case_id']} {json.dumps(r['factors'])}" for s, r in worse] or ["none"]
    md += ["", "Metrics: docs/shared_control.md. Worst cases: worst_*.png.", ""]
    return "\n".join(md)


def write_tables(out: Path, rows: list[Row], sources: Sequence[str], meta: dict[str, Any]) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "cases.json", "csv": out / "cases.csv", "md": out / "summary.md",
             "goals": out / "goals.json"}  # fmt: skip
    paths["json"].write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=str) + "\n", encoding="utf-8")
    with paths["csv"].open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        case_keys = list(rows[0]["case"]) if rows else []
        arm_keys = [k for k in rows[0]["arms"][DRIVER_ALONE] if k != "fault_bits"] if rows else []
        w.writerow(case_keys + ["avoidable", "arm", *arm_keys, "made_worse"])
        for r in rows:
            for arm, m in r["arms"].items():
                w.writerow([r["case"][k] for k in case_keys] + [r["avoidable"], arm] + [m[k] for k in arm_keys]
                           + [arm != DRIVER_ALONE and made_worse(r, arm)])  # fmt: skip
    paths["md"].write_text(markdown(rows, sources, meta), encoding="utf-8")
    paths["goals"].write_text(json.dumps({s: goals(rows, s) for s in sources}, indent=1) + "\n", encoding="utf-8")
    return paths


def worst_cases(rows: list[Row], source: str, k: int) -> list[Row]:
    """Made worse first, then other collisions of avoidable cases, then the largest M.N.S.A.D."""

    def key(r: Row) -> tuple[int, int, float]:
        a = r["arms"][source]
        return (-int(made_worse(r, source)), -int(a["collided"] and avoidable_danger(r)),
                -(a["mnsad"] if finite(a["mnsad"]) else 0.0))  # fmt: skip

    return sorted(rows, key=key)[:k]


def plot_worst(out: Path, rows: list[Row], sources: Sequence[str], config: Any, models: Any, duration_s: float,
               k: int = 4) -> list[Path]:  # fmt: skip
    """Rerun the worst cases of each source with traces (same seeds: the same runs) and plot them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tools.evaluate.harness import run_arm

    paths = []
    for src in sources:
        for r in worst_cases(rows, src, k):
            case = Case(**r["case"])
            runs = {arm: run_arm(case, arm, config, models, duration_s) for arm in (DRIVER_ALONE, src)}
            fig, (ax_p, ax_s) = plt.subplots(2, 1, figsize=(9, 7))
            tr0 = runs[DRIVER_ALONE].trace
            ox, oy = tr0.obstacle_xy_m[-1]
            t = np.linspace(0, 2 * np.pi, 100)
            ax_p.fill(ox + tr0.obstacle_a_m * np.cos(t), oy + tr0.obstacle_b_m * np.sin(t), color="0.85", label="obstacle envelope")
            for arm, res in runs.items():
                tr = res.trace
                ax_p.plot(tr.x[:, 0], tr.x[:, 1], label=f"{arm} ({'collision' if res.summary['outcome']['collided'] else 'avoids'})")
            ax_p.set_xlabel("X [m]"), ax_p.set_ylabel("Y [m]"), ax_p.set_aspect("equal", adjustable="datalim"), ax_p.legend(fontsize=8)
            trs = runs[src].trace
            ax_s.plot(trs.t_s, trs.u_d[:, 0], label="driver δ_d")
            ax_s.plot(trs.t_s, np.where(trs.following, trs.delta_cmd_rad, np.nan), label="command δ_f (engaged)")
            ax_s.plot(trs.t_s, trs.delta_actual_rad, ":", label="axle")
            ax_s.plot(tr0.t_s, tr0.u_d[:, 0], "--", alpha=0.6, label="driver alone δ_d")
            ax_s.set_xlabel("t [s]"), ax_s.set_ylabel("front-wheel angle [rad]"), ax_s.legend(fontsize=8)
            m = r["arms"][src]
            fig.suptitle(f"{src}, case {case.case_id}: {json.dumps(r['factors'])}\n"
                         f"M.N.S.A.D. {_pct(m['mnsad'])}, made worse: {made_worse(r, src)}", fontsize=8)  # fmt: skip
            fig.tight_layout()
            p = out / f"worst_{src}_{case.case_id}.png"
            fig.savefig(p, dpi=90)
            plt.close(fig)
            paths.append(p)
    return paths
