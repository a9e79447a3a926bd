"""The end-of-run summary: JSON-ready numbers, and the same as a readable table."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.safety.faults import FaultFlags
from controller.safety.modes import Mode
from tools.vsim.config import SimConfig
from tools.vsim.trace import Trace


@dataclass(frozen=True)
class RunStats:
    """What the summary needs of a finished run besides its trace: the simulator's counters, taken
    once at the end (the summary reads these, never the simulator itself)."""

    config: SimConfig
    period_s: float
    faults: tuple[Mapping[str, object], ...]  # FaultInjector.summary(): each fault and its frames hit
    lateness_s: tuple[float, ...]  # each paced step's wall-clock lateness
    counts: Mapping[str, int]  # frames_sent, frames_received, commands_received, ...
    command_faults: Mapping[str, int]  # the steer-by-wire's command rejections by reason
    saturated: Mapping[str, int]  # encoded signals clipped to their DBC range, by name


def _num(v: float | np.floating | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _max_abs(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.max(np.abs(a))) if a.size else None


def _first_after(t_s: np.ndarray, mask: np.ndarray, start_s: float) -> float | None:
    """Time from start_s to the first tick at or after it where mask holds."""
    hits = np.flatnonzero(mask & (t_s >= start_s - 1e-9))
    return float(t_s[hits[0]] - start_s) if hits.size else None


def _quantiles_us(x: np.ndarray) -> dict[str, float | None]:
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median_us": None, "p99_us": None, "max_us": None}
    return {"median_us": float(np.median(x) * 1e6), "p99_us": float(np.quantile(x, 0.99) * 1e6),
            "max_us": float(np.max(x) * 1e6)}  # fmt: skip


def event_window(t_s: np.ndarray, outcome: dict[str, Any]) -> np.ndarray:
    """The ticks the after-event figures are taken over: from the event to the end of the run, or
    to the collision (its tick included). An episode ends at its first collision, as M.F.D. and the
    lateral deviation do (training.sim.episode); the simulator has no contact model, so whatever
    is steered afterwards (through the obstacle) is no part of the case."""
    t_event, t_hit = outcome.get("t_event_s"), outcome.get("t_collision_s")
    if t_event is None:
        return np.zeros(t_s.shape, dtype=bool)
    window = t_s >= t_event - 1e-9
    return window & (t_s <= t_hit + 1e-9) if t_hit is not None else window


def machine_change(tr: Trace, after: np.ndarray) -> dict[str, float | None]:
    """How much the machine changed the steering over the ticks `after` (`event_window`):
    M.N.S.A.D. = sum |delta_f - delta_d| / sum |delta_d| = mean |delta_f - delta_d| / mean |delta_d|,
    delta_f the angle the steer-by-wire was told to hold (the controller's command while it follows
    one, else the driver's angle) and delta_d the driver's angle of the same tick. 0: the machine
    changed nothing; 0.5: it changed the wheels by half of the driver's own mean steering. The
    commanded, not the measured, angle: the axle's lag alone would read as a change.
    None without an event; also where the driver never steered but the machine did (no scale)."""
    if not after.any():
        return {"mean_abs_driver_after_event_rad": None, "mean_abs_machine_change_after_event_rad": None,
                "mnsad_after_event": None}  # fmt: skip
    delta_d = tr.u_d[after, 0]
    delta_f = np.where(tr.following[after], tr.delta_cmd_rad[after], delta_d)
    change = float(np.sum(np.abs(delta_f - delta_d)))
    driver = float(np.sum(np.abs(delta_d)))
    ratio = 0.0 if change == 0.0 else (change / driver if driver > 0.0 else None)
    return {"mean_abs_driver_after_event_rad": _num(driver / delta_d.size),
            "mean_abs_machine_change_after_event_rad": _num(change / delta_d.size),
            "mnsad_after_event": _num(ratio)}  # fmt: skip


def summarise(stats: RunStats, tr: Trace, outcome: dict[str, Any]) -> dict[str, Any]:
    cfg = stats.config
    n = tr.steps
    t = tr.t_s
    following = tr.following
    after = event_window(t, outcome)
    rate = np.diff(tr.delta_actual_rad) / stats.period_s if n > 1 else np.zeros(0)
    seen = tr.ctrl_mode >= 0
    bits = 0
    for b in np.unique(tr.ctrl_fault_bits[seen]) if seen.any() else []:
        bits |= int(b)
    mode_share = {m.name: float(np.mean(tr.ctrl_mode == m.value)) if n else 0.0 for m in Mode}
    mode_share["unknown"] = float(np.mean(~seen)) if n else 0.0
    faults: list[dict[str, Any]] = [dict(f) for f in stats.faults]
    for f in faults:
        start = float(f["start_s"])
        f["controller_fault_after_s"] = _first_after(t, tr.ctrl_mode == Mode.FAULT, start)
        f["command_released_after_s"] = _first_after(t, ~following, start)
    lateness = np.asarray(stats.lateness_s)
    return {
        "scenario": cfg.scenario.model_dump(),
        "driver": {"cai": cfg.cai, **cfg.driver.model_dump()},
        "clock": cfg.clock,
        "outcome": outcome,
        "steering": {
            "max_abs_delta_driver_rad": _max_abs(tr.u_d[:, 0]),
            "max_abs_delta_actual_rad": _max_abs(tr.delta_actual_rad),
            "max_abs_delta_command_rad": _max_abs(np.where(following, tr.delta_cmd_rad, np.nan)),
            "max_abs_actual_minus_driver_rad": _max_abs(tr.delta_actual_rad - tr.u_d[:, 0]),
            "max_abs_rate_actual_radps": _max_abs(rate),
            **machine_change(tr, after),
        },
        "controller": {
            "seen": bool(seen.any()),
            # ticks the axle followed an active command: engagement, not how much it steered
            "engagement_share": float(np.mean(following)) if n else 0.0,
            "engagement_share_after_event": float(np.mean(following[after])) if after.any() else None,
            "gamma_max": _max_abs(np.where(following, tr.gamma_cmd, np.nan)),
            "gamma_mean_while_following": _num(np.mean(tr.gamma_cmd[following])) if following.any() else None,
            "mode_share": mode_share,
            "first_fault_s": _num(t[np.argmax(tr.ctrl_mode == Mode.FAULT)]) if (tr.ctrl_mode == Mode.FAULT).any() else None,
            "fault_bits_seen": [f.name for f in FaultFlags if f.value and bits & f.value],
            "overrun_count_max": int(tr.ctrl_overruns.max()) if seen.any() else None,
            "compute_time_max_s": _max_abs(tr.ctrl_compute_time_s),
            "commands_received": stats.counts.get("commands_received", 0),
            "command_rejections": dict(stats.command_faults),
        },
        "faults": faults,
        "flood": None if cfg.flood is None else {"rate_hz": cfg.flood.rate_hz, "frames_sent": stats.counts.get("flood_sent", 0)},
        "bus": {
            "frames_sent": stats.counts.get("frames_sent", 0),
            "frames_received": stats.counts.get("frames_received", 0),
            "send_errors": stats.counts.get("send_errors", 0),
            "receive_errors": stats.counts.get("receive_errors", 0),
            "saturated_signals": dict(stats.saturated),
        },
        "timing": {
            "ticks": n,
            "period_s": stats.period_s,
            "step_time": _quantiles_us(tr.step_time_s),
            "late_ticks": int(np.sum(lateness > stats.period_s)) if lateness.size else 0,
            "lateness_max_ms": float(lateness.max() * 1e3) if lateness.size else None,
            "lockstep_timeouts": stats.counts.get("lockstep_timeouts", 0),
        },
    }


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items()) or "-"
    if isinstance(v, list):
        return ", ".join(map(str, v)) or "-"
    return str(v)


def format_table(summary: dict[str, Any]) -> str:
    """The summary as aligned `section  key  value` rows."""
    o, s, c, b, tm = (summary[k] for k in ("outcome", "steering", "controller", "bus", "timing"))
    rows: list[tuple[str, str, Any]] = [
        ("outcome", "collision", o["collided"]),
        ("", "t collision [s]", o["t_collision_s"]),
        ("", "h max (closest approach, >= 0 hit)", o["h_max"]),
        ("", "M.F.D. [m]", o["mfd_m"]),
        ("", "lateral deviation [m]", o["lateral_deviation_m"]),
        ("", "event at [s]", o["t_event_s"]),
        ("steering", "max |driver| [rad]", s["max_abs_delta_driver_rad"]),
        ("", "max |actual| [rad]", s["max_abs_delta_actual_rad"]),
        ("", "max |command| while following [rad]", s["max_abs_delta_command_rad"]),
        ("", "max |actual - driver| [rad]", s["max_abs_actual_minus_driver_rad"]),
        ("", "max |rate actual| [rad/s]", s["max_abs_rate_actual_radps"]),
        ("", "after event: mean |cmd - driver| / mean |driver| [rad]",
         f"{_fmt(s['mean_abs_machine_change_after_event_rad'])} / {_fmt(s['mean_abs_driver_after_event_rad'])}"),
        ("", "M.N.S.A.D. after event (ratio of the two)", s["mnsad_after_event"]),
        ("controller", "seen on the bus", c["seen"]),
        ("", "engaged share of ticks (all / after event)",
         f"{_fmt(c['engagement_share'])} / {_fmt(c['engagement_share_after_event'])}"),
        ("", "gamma max / mean while following", f"{_fmt(c['gamma_max'])} / {_fmt(c['gamma_mean_while_following'])}"),
        ("", "mode share", c["mode_share"]),
        ("", "first FAULT at [s]", c["first_fault_s"]),
        ("", "fault bits seen", c["fault_bits_seen"]),
        ("", "overruns (max reported)", c["overrun_count_max"]),
        ("", "commands received / rejected", f"{c['commands_received']} / {_fmt(c['command_rejections'])}"),
    ]  # fmt: skip
    for i, f in enumerate(summary["faults"]):
        rows.append(("faults" if i == 0 else "", f"{f['kind']} {f['message']} @ {f['start_s']} s",
                     f"{f['frames_hit']} frames hit; FAULT after {_fmt(f['controller_fault_after_s'])} s, "
                     f"command released after {_fmt(f['command_released_after_s'])} s"))  # fmt: skip
    if summary["flood"] is not None:
        rows.append(("flood", f"{summary['flood']['rate_hz']:g} frames/s", f"{summary['flood']['frames_sent']} sent"))
    rows += [
        ("bus", "frames sent / received", f"{b['frames_sent']} / {b['frames_received']}"),
        ("", "send / receive errors", f"{b['send_errors']} / {b['receive_errors']}"),
        ("", "saturated signals", b["saturated_signals"]),
        ("timing", "ticks", tm["ticks"]),
        ("", "step time median / p99 / max [us]",
         " / ".join(_fmt(tm["step_time"][k]) for k in ("median_us", "p99_us", "max_us"))),
        ("", "late ticks / max lateness [ms]", f"{tm['late_ticks']} / {_fmt(tm['lateness_max_ms'])}"),
        ("", "lockstep timeouts", tm["lockstep_timeouts"]),
    ]  # fmt: skip
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    return "\n".join(f"{a:<{w0}}  {k:<{w1}}  {_fmt(v)}" for a, k, v in rows)
