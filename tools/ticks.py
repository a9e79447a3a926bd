"""Per-tick record of a controller: what it saw (the latest accepted inputs) and what it decided.

One row per tick, kept as float64 columns. Used by the log replay (its CSV and plots) and by
the demo (the same plots for the live runs).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.loop import (
    ARMING,
    CENTRE,
    DRIVER,
    MOTION,
    POSE,
    SBW,
    SHAPE,
    Controller,
    TickOutput,
)
from controller.safety import FaultFlags, Mode

# (column, message, signal): the inputs as the controller's monitor last accepted them.
INPUT_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("x_m", POSE, "x_m"),
    ("y_m", POSE, "y_m"),
    ("yaw_rad", MOTION, "yaw_rad"),
    ("vx_mps", MOTION, "vx_mps"),
    ("vy_mps", MOTION, "vy_mps"),
    ("yaw_rate_radps", MOTION, "yaw_rate_radps"),
    ("delta_d_rad", DRIVER, "delta_d_rad"),  # u_d: the driver's front-wheel angle
    ("torque_d_nm", DRIVER, "torque_d_nm"),
    ("delta_actual_rad", SBW, "delta_f_actual_rad"),
    ("sbw_status", SBW, "sbw_status"),
    ("obstacle_valid", CENTRE, "obstacle_valid"),
    ("obstacle_x_m", CENTRE, "obstacle_x_m"),
    ("obstacle_y_m", CENTRE, "obstacle_y_m"),
    ("obstacle_yaw_rad", SHAPE, "obstacle_yaw_rad"),
    ("obstacle_a_m", SHAPE, "obstacle_a_m"),
    ("obstacle_b_m", SHAPE, "obstacle_b_m"),
    ("enable_request", ARMING, "enable_request"),
)
# The controller's decision (TickOutput). u_f is the command frame's angle: the blended,
# shielded and shaped command while active, the measured angle while inactive.
OUTPUT_COLUMNS: tuple[str, ...] = (
    "v_h", "q_h_driver", "caa", "cai", "gamma", "u_m_rad", "u_f_rad", "target_rad", "cmd_active", "mode", "fault_bits",
)  # fmt: skip
# What the log's own controller frames said at this tick (NaN where the log has none).
LOGGED_COLUMNS: tuple[tuple[str, str], ...] = (
    ("log_u_f_rad", "delta_f_cmd_rad"),
    ("log_cmd_active", "cmd_active"),
    ("log_gamma", "gamma"),
    ("log_mode", "mode"),
    ("log_fault_bits", "fault_bits"),
    ("log_v_h", "v_h"),
    ("log_q_h_driver", "q_h_driver"),
    ("log_caa", "caa"),
    ("log_cai", "cai"),
)
NUMERIC_COLUMNS: tuple[str, ...] = (
    ("t_s", "frames_in") + tuple(c for c, _, _ in INPUT_COLUMNS) + OUTPUT_COLUMNS + tuple(c for c, _ in LOGGED_COLUMNS)
)
CSV_COLUMNS: tuple[str, ...] = NUMERIC_COLUMNS + ("mode_name", "fault_names")
_LOGGED = frozenset(c for c, _ in LOGGED_COLUMNS)
_NAN = math.nan


def fault_names(bits: int) -> str:
    """'INPUT_TIMEOUT|SHIELD_ACTIVE'; bits the enum does not name as 'bitN'."""
    named = [f.name for f in FaultFlags if f.value and bits & f.value]
    unnamed = bits & ~sum(int(f) for f in FaultFlags)
    return "|".join(named + [f"bit{i}" for i in range(16) if unnamed >> i & 1])


class TickTable:
    """Rows appended per tick; `column(name)` as a float64 array; `write_csv` once at the end.

    A tick keeps references only (its TickOutput and the monitor's value mappings, which the
    monitor replaces whole on each accepted frame, never mutates), so it costs one small list
    instead of 45 appends; every `_CHUNK` rows they become float64 columns, which bounds the
    memory (a one-hour log is 360,000 ticks).
    """

    _CHUNK = 4096

    def __init__(self) -> None:
        self._chunks: list[dict[str, NDArray[np.float64]]] = []  # _CHUNK rows each
        self._rows: list[list[Any]] = []  # [TickOutput, frames_in, input mappings]
        self._logged: list[tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]] = []  # (rows, signal -> values)
        self._inputs = tuple(dict.fromkeys(msg for _, msg, _ in INPUT_COLUMNS))
        self._input_index = tuple((c, self._inputs.index(msg), sig) for c, msg, sig in INPUT_COLUMNS)
        self._cols: dict[str, NDArray[np.float64]] | None = None  # all rows, built when read

    def __len__(self) -> int:
        return len(self._chunks) * self._CHUNK + len(self._rows)

    def add(self, ctl: Controller, out: TickOutput, frames_in: int) -> None:
        values = ctl.monitor.values
        self._rows.append([out, frames_in, tuple(values(msg) for msg in self._inputs)])
        self._cols = None
        if len(self._rows) == self._CHUNK:
            self._chunks.append(self._build(self._rows))
            self._rows = []

    def set_logged(self, rows: NDArray[np.int64], values: Mapping[str, NDArray[np.float64]]) -> None:
        """The log's own controller values (by signal name) at earlier rows: they are known
        only after the tick, and the replay's diff hands them over in blocks."""
        self._cols = None
        self._logged.append((np.asarray(rows, dtype=np.int64), dict(values)))

    def _columns(self) -> dict[str, NDArray[np.float64]]:
        if self._cols is None:
            parts = self._chunks + [self._build(self._rows)]
            cols = {name: np.concatenate([p[name] for p in parts]) for name in NUMERIC_COLUMNS if name not in _LOGGED}
            for name, sig in LOGGED_COLUMNS:
                col = cols[name] = np.full(len(self), _NAN)
                for rows, values in self._logged:
                    col[rows] = values[sig]
            self._cols = cols
        return self._cols

    def _build(self, rows: list[list[Any]]) -> dict[str, NDArray[np.float64]]:
        n = len(rows)
        outs: list[TickOutput] = [r[0] for r in rows]

        def col(values: Iterable[float]) -> NDArray[np.float64]:
            return np.fromiter(values, dtype=np.float64, count=n)

        c = {"t_s": col(o.t_s for o in outs), "frames_in": col(r[1] for r in rows)}
        for name, i, sig in self._input_index:
            c[name] = col(_NAN if r[2][i] is None else r[2][i][sig] for r in rows)
        c["v_h"] = col(o.vh for o in outs)
        c["q_h_driver"] = col(o.qh_driver for o in outs)
        c["caa"] = col(o.caa for o in outs)
        c["cai"] = col(o.cai for o in outs)
        c["gamma"] = col(o.gamma for o in outs)
        c["u_m_rad"] = col(o.u_m_rad for o in outs)
        c["u_f_rad"] = col(o.command_angle_rad for o in outs)
        c["target_rad"] = col(o.target_angle_rad for o in outs)
        c["cmd_active"] = col(1.0 if o.active else 0.0 for o in outs)
        c["mode"] = col(int(o.mode) for o in outs)
        c["fault_bits"] = col(int(o.faults) for o in outs)
        return c

    def column(self, name: str) -> NDArray[np.float64]:
        return self._columns()[name].copy() if len(self) else np.zeros(0)

    def columns(self) -> dict[str, NDArray[np.float64]]:
        return {name: self.column(name) for name in NUMERIC_COLUMNS}

    def write_csv(self, path: str | Path) -> Path:
        """Numbers in Python's shortest round-trip form, so two identical runs give identical bytes.
        Built column by column (a replay of an hour writes 360,000 rows); no cell needs quoting."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        built = self._columns()
        cells = [_cells(built[name].tolist(), name in _INT_COLUMNS) for name in NUMERIC_COLUMNS]
        modes = {int(m): m.name for m in Mode}
        cells.append([modes[int(v)] for v in built["mode"].tolist()])
        bits = built["fault_bits"].astype(np.int64)
        names = {int(b): fault_names(int(b)) for b in np.unique(bits)}
        cells.append([names[b] for b in bits.tolist()])
        with path.open("w", newline="", encoding="utf-8") as f:
            f.write(",".join(CSV_COLUMNS) + "\n")
            f.writelines(",".join(row) + "\n" for row in zip(*cells))
        return path


_INT_COLUMNS = frozenset(("frames_in", "cmd_active", "mode", "fault_bits", "sbw_status", "obstacle_valid", "enable_request"))


def _cells(values: list[float], integer: bool) -> list[str]:
    """Empty for NaN (nothing known), else the integer or the shortest round-trip float."""
    if integer:
        return [str(int(v)) if v == v else "" for v in values]
    return [repr(v) if v == v else "" for v in values]


def read_csv(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """The numeric columns of a tick CSV (empty cells as NaN): for tests and comparisons."""
    with Path(path).open(encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    return {name: np.array([float(r[name]) if r[name] != "" else np.nan for r in rows]) for name in NUMERIC_COLUMNS}


def decisions(table: TickTable) -> dict[str, Any]:
    """What the controller did over the table: mode shares, intervention, V_h and gamma maxima, faults."""
    n = len(table)
    if not n:
        return {"ticks": 0}
    c = {k: table.column(k) for k in ("t_s", "mode", "cmd_active", "v_h", "gamma", "fault_bits")}
    active = c["cmd_active"] > 0.5
    vh = c["v_h"][np.isfinite(c["v_h"])]
    bits = int(np.bitwise_or.reduce(c["fault_bits"].astype(np.int64)))
    return {
        "ticks": n,
        "mode_share": {m.name: float(np.mean(c["mode"] == int(m))) for m in Mode},
        "active_share": float(active.mean()),
        "first_active_s": float(c["t_s"][np.argmax(active)]) if active.any() else None,
        "v_h_max": float(vh.max()) if vh.size else None,
        "gamma_max": float(c["gamma"].max()),
        "fault_bits_seen": fault_names(bits).split("|") if bits else [],
    }
