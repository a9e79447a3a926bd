"""Table I from eval-rl results: one block per cell (CAI 0.3, CAI 0.7, ...), one row per source,
in the paper's order (Method 1, Method 2, ours) and then the non-learned rows; every file of a
cell must come from the same episodes (same --seed, --cars, --episodes-per-car and scenario, so
common random numbers hold across files; checked).

    python -m training.rl.table1 --cell "CAI 0.3=a.json,b.json" --cell "CAI 0.7=c.json" --out docs/rl_eval/table1
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

# source name in eval-rl -> the row's label (the paper's names where it has them)
LABELS = {"state": "Method 1 (SAC on the state)", "potential": "Method 2 (SAC + potential field)",
          "reach": "ours (reachability-aware SAC)",
          "reach_no_init": "ours without the reachability-aware initialisation (ablation)",
          "argmin": "Q_h argmin (not learned)",
          "driver": "u_m = u_d (not learned)"}  # fmt: skip
ORDER = list(LABELS)


def _episode_layout(doc: dict[str, Any]) -> str:
    cmd = shlex.split(doc["command"])
    keep = {"--cars", "--episodes-per-car", "--seed", "--cai", "--detection-vh", "--t-m", "--k-lambda", "--scenario"}
    pairs = sorted((cmd[i], cmd[i + 1]) for i in range(len(cmd) - 1) if cmd[i] in keep)
    return json.dumps(pairs)


def load_cell(files: list[Path]) -> dict[str, dict[str, Any]]:
    docs = [json.loads(f.read_text()) for f in files]
    layouts = {_episode_layout(d) for d in docs}
    if len(layouts) != 1:
        raise ValueError(f"files of one cell meet different episodes: {sorted(layouts)}")
    out: dict[str, dict[str, Any]] = {}
    for d in docs:
        out.update({name: r["metrics"] for name, r in d["results"].items()})
    return dict(sorted(out.items(), key=lambda kv: ORDER.index(kv[0]) if kv[0] in ORDER else len(ORDER)))


def ordering(cell: dict[str, dict[str, Any]]) -> str:
    """Whether ours >= Method 2 >= Method 1 holds on success (then on M.N.S.A.D., lower first)."""
    if not all(k in cell for k in ("reach", "potential", "state")):
        return "n/a"
    key = {k: (cell[k]["success_rate"], -cell[k]["mnsad_mean"]) for k in ("reach", "potential", "state")}
    holds = key["reach"] >= key["potential"] >= key["state"]
    rank = " > ".join(sorted(key, key=lambda k: key[k], reverse=True))
    return f"{'holds' if holds else 'does not hold'} (by success, then M.N.S.A.D.: {rank})"


def markdown(cells: dict[str, dict[str, dict[str, Any]]], command: str) -> str:
    lines = [f"Command: `{command}`", "", "| cell | method | episodes | success (95 % CI) | CARS entries | collisions | M.F.D. [m] | "
             "M.N.S.A.D. | M.N.S.A.D. (paper-style) | mean return | success per seed |", "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for cell, rows in cells.items():
        for name, m in rows.items():
            lo, hi = m["success_ci95"]
            seeds = ", ".join(f"{100 * v['success_rate']:.1f}" for v in m.get("members", {}).values())
            lines.append(f"| {cell} | {LABELS.get(name, name)} | {m['episodes']} | {100 * m['success_rate']:.1f} % "
                         f"({100 * lo:.1f}-{100 * hi:.1f}) | {m['cars_entries']} | {m['collisions']} | {m['mfd_mean_m']:.1f} | "
                         f"{100 * m['mnsad_mean']:.1f} % | {100 * m['mnsad_paper_mean']:.1f} % | {m['mean_return']:.2f} | {seeds} |")  # fmt: skip
    lines += ["", "Ordering ours >= Method 2 >= Method 1:", ""]
    lines += [f"- {cell}: {ordering(rows)}" for cell, rows in cells.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Table I from eval-rl OUT.json files")
    p.add_argument("--cell", action="append", required=True, metavar="NAME=FILE[,FILE...]")
    p.add_argument("--out", type=Path, required=True, help="writes OUT.md and OUT.json")
    ns = p.parse_args(argv)
    cells = {}
    for spec in ns.cell:
        name, _, files = spec.partition("=")
        cells[name] = load_cell([Path(f) for f in files.split(",")])
    command = "python -m training.rl.table1 " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    ns.out.parent.mkdir(parents=True, exist_ok=True)
    ns.out.with_suffix(".json").write_text(json.dumps({"command": command, "cells": cells,
                                                       "ordering": {c: ordering(r) for c, r in cells.items()}}, indent=1) + "\n")  # fmt: skip
    text = markdown(cells, command)
    ns.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
