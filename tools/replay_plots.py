"""Plots of controller runs from their tick tables (matplotlib, Agg backend), in the manner of
the paper's Figs. 11-12: the path with the obstacle and the CARS contour, V_h over time, and
the steering inputs with the machine weight gamma.

A run is a `TickTable` (the replay's, or one per demo run) with a label. The CARS contour is
the V_h = 0 level of the V_h network over the (X, Y) plane, evaluated with the car's heading
and speed at one reference tick (the first intervention, else the highest V_h), yaw rate and
lateral speed zero: the region from which, at that speed, no steering avoids the obstacle.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.geometry import NOMINAL_FRICTION_MU, VH_FEATURES, vh_features
from controller.models import Network
from controller.safety import Mode
from tools.ticks import TickTable

F64 = NDArray[np.float64]
VhFn = Callable[[F64], F64]  # features [N, len(VH_FEATURES)] -> V_h [N]
# The paper's Fig. 12 colours: final input green, driver blue (dashed), machine red.
FINAL, DRIVER, MACHINE, GAMMA = "tab:green", "tab:blue", "tab:red", "0.3"
_RUN_COLOURS = ("0.25", "tab:green", "tab:purple", "tab:orange")  # the first run dark grey
_ACTIVE = int(Mode.ACTIVE)
_OBSTACLE_COLUMNS = ("obstacle_x_m", "obstacle_y_m", "obstacle_yaw_rad", "obstacle_a_m", "obstacle_b_m")
Obstacle = tuple[float, float, float, float, float]  # centre x, y, heading, semi-axes a, b
Limits = tuple[tuple[float, float], tuple[float, float]]


def network_vh(network: Network) -> VhFn:
    """The V_h network as a batch function (float32 inference): features [..., len(VH_FEATURES)]
    in VH_FEATURES order (the network takes its own columns) -> V_h [...]. Also the simulated
    driver's vh_fn (`vsim.sim.driver_vh`)."""

    def vh(features: F64) -> F64:
        return network.evaluate(features, VH_FEATURES)

    return vh


@dataclass(frozen=True)
class Run:
    """One run's columns (from a TickTable) and its label."""

    label: str
    c: dict[str, F64]
    collision_xy_m: tuple[float, float] | None = None

    @classmethod
    def from_table(cls, label: str, table: TickTable, collision_xy_m: tuple[float, float] | None = None) -> Run:
        return cls(label, table.columns(), collision_xy_m)

    @property
    def active(self) -> NDArray[np.bool_]:
        return self.c["cmd_active"] > 0.5

    @property
    def final_rad(self) -> F64:
        """u_f as the wheels get it: the command while active, the driver's angle otherwise (gamma = 0)."""
        return np.where(self.active, self.c["u_f_rad"], self.c["delta_d_rad"])

    def reference_tick(self, vh_activation: float) -> int | None:
        """The first intervention, else the first V_h above the threshold, else the highest V_h."""
        vh = self.c["v_h"]
        for mask in (self.c["mode"] == _ACTIVE, np.isfinite(vh) & (vh > vh_activation)):
            hits = np.flatnonzero(mask)
            if hits.size:
                return int(hits[0])
        finite = np.flatnonzero(np.isfinite(vh))
        return int(finite[np.argmax(vh[finite])]) if finite.size else None

    def obstacle(self, k: int) -> Obstacle | None:
        c = self.c
        if not c["obstacle_valid"][k] > 0.5:
            return None
        return tuple(float(c[n][k]) for n in _OBSTACLE_COLUMNS)  # type: ignore[return-value]


@dataclass(frozen=True)
class CarsContour:
    x_m: F64
    y_m: F64
    vh: F64  # [len(y), len(x)]
    t_s: float
    vx_mps: float
    yaw_rad: float


def cars_contour(vh_fn: VhFn, obstacle: Obstacle, yaw_rad: float, vx_mps: float,
                 xlim: tuple[float, float], ylim: tuple[float, float], t_s: float, n: int = 161, *,
                 obstacle_vx_mps: float = 0.0, friction_mu: float = NOMINAL_FRICTION_MU) -> CarsContour:  # fmt: skip
    """V_h over a grid of CG positions, for a car heading `yaw_rad` at `vx_mps` (vy = r = 0);
    by default a static obstacle on a road of the nominal friction."""
    ox, oy, oyaw, a, b = obstacle
    xs = np.linspace(*xlim, n)
    ys = np.linspace(*ylim, max(41, int(n * (ylim[1] - ylim[0]) / max(xlim[1] - xlim[0], 1e-9))))
    gx, gy = np.meshgrid(xs, ys)
    states = np.zeros(gx.shape + (6,))
    states[..., 0], states[..., 1], states[..., 2], states[..., 3] = gx, gy, yaw_rad, vx_mps
    feats = vh_features(states.reshape(-1, 6), (ox, oy), oyaw, a, b, obstacle_vx_mps=obstacle_vx_mps,
                        friction_mu=friction_mu)
    return CarsContour(xs, ys, vh_fn(feats).reshape(gx.shape), t_s, vx_mps, yaw_rad)


def _ellipse(ax: Any, obstacle: Obstacle, **kw: Any) -> None:
    from matplotlib.patches import Ellipse

    ox, oy, oyaw, a, b = obstacle
    ax.add_patch(Ellipse((ox, oy), 2 * a, 2 * b, angle=float(np.degrees(oyaw)), **kw))


def _limits(runs: Sequence[Run], obstacle: Obstacle | None) -> Limits:
    xs = np.concatenate([r.c["x_m"] for r in runs])
    ys = np.concatenate([r.c["y_m"] for r in runs])
    xs, ys = xs[np.isfinite(xs)], ys[np.isfinite(ys)]
    lo_x, hi_x = (float(xs.min()), float(xs.max())) if xs.size else (0.0, 1.0)
    lo_y, hi_y = (float(ys.min()), float(ys.max())) if ys.size else (0.0, 1.0)
    if obstacle is not None:
        ox, oy, _, a, b = obstacle
        r = max(a, b)
        lo_x, hi_x, lo_y, hi_y = min(lo_x, ox - r), max(hi_x, ox + r), min(lo_y, oy - r), max(hi_y, oy + r)
    mx, my = 0.05 * (hi_x - lo_x) + 1.0, 0.15 * (hi_y - lo_y) + 2.0
    return (lo_x - mx, hi_x + mx), (lo_y - my, hi_y + my)


def draw_path(ax: Any, runs: Sequence[Run], obstacle: Obstacle | None,
              contour: CarsContour | None, vh_activation: float) -> None:  # fmt: skip
    if obstacle is not None:
        _ellipse(ax, obstacle, facecolor="0.6", alpha=0.35, edgecolor="k", lw=0.8, label="obstacle (h >= 0)")
    if contour is not None:
        ax.contourf(contour.x_m, contour.y_m, contour.vh, levels=[0.0, np.inf], colors=["tab:red"], alpha=0.15)
        ax.contour(contour.x_m, contour.y_m, contour.vh, levels=[0.0], colors=["tab:red"], linewidths=1.2)
        ax.contour(contour.x_m, contour.y_m, contour.vh, levels=[vh_activation], colors=["tab:orange"],
                   linewidths=0.9, linestyles="--")  # fmt: skip
        ax.plot([], [], color="tab:red", lw=1.2,
                label=f"CARS (V_h = 0) at {contour.vx_mps:.1f} m/s, t = {contour.t_s:.2f} s")  # fmt: skip
        ax.plot([], [], color="tab:orange", lw=0.9, ls="--", label=f"V_h = {vh_activation:g} (intervention)")
    for i, run in enumerate(runs):
        colour = _RUN_COLOURS[i % len(_RUN_COLOURS)]
        x, y = run.c["x_m"], run.c["y_m"]
        ax.plot(x, y, color=colour, lw=1.4, label=run.label)
        if run.active.any():
            ax.plot(np.where(run.active, x, np.nan), np.where(run.active, y, np.nan), color=colour, lw=4.0,
                    alpha=0.35, solid_capstyle="butt", label=f"{run.label}: machine active")  # fmt: skip
        if run.collision_xy_m is not None:
            ax.plot(*run.collision_xy_m, "x", color=colour, ms=10, mew=2.5, label=f"{run.label}: collision")
    xlim, ylim = _limits(runs, obstacle)
    ax.set(xlim=xlim, ylim=ylim, xlabel="X [m]", ylabel="Y [m]", title="path")
    ax.set_aspect("equal", adjustable="box")
    ax.legend(loc="upper left", fontsize=7)


def draw_vh(ax: Any, runs: Sequence[Run], vh_activation: float) -> None:
    for i, run in enumerate(runs):
        colour = _RUN_COLOURS[i % len(_RUN_COLOURS)]
        ax.plot(run.c["t_s"], run.c["v_h"], color=colour, label=f"{run.label}: V_h(x)")
        _shade_active(ax, run, colour)
    ax.axhline(0.0, color="tab:red", lw=0.9, label="CARS boundary (V_h = 0)")
    ax.axhline(vh_activation, color="tab:orange", lw=0.9, ls="--", label=f"intervention threshold ({vh_activation:g})")
    ax.set(xlabel="t [s]", ylabel="V_h (> 0: crash unavoidable)", title="reachability value", xlim=_time_span(runs))
    ax.legend(loc="upper left", fontsize=7)


def draw_steering(ax: Any, run: Run, others: Sequence[Run] = ()) -> None:
    """Fig. 12: driver u_d, machine u_m and final u_f of `run`, gamma on the right axis;
    `others` add their final angle (thin) for comparison."""
    t = run.c["t_s"]
    for other in others:
        ax.plot(other.c["t_s"], np.degrees(other.final_rad), color="0.55", lw=1.0, label=f"{other.label}: final")
    ax.plot(t, np.degrees(run.c["delta_d_rad"]), color=DRIVER, ls="--", label="driver u_d")
    if np.isfinite(run.c["u_m_rad"]).any():
        ax.plot(t, np.degrees(run.c["u_m_rad"]), color=MACHINE, lw=1.0, label="machine u_m")
    ax.plot(t, np.degrees(run.final_rad), color=FINAL, lw=1.6, label="final u_f")
    ax.plot(t, np.degrees(run.c["delta_actual_rad"]), color="k", lw=0.7, ls=":", label="wheel angle (SbW)")
    ax.set(xlabel="t [s]", ylabel="front-wheel angle [deg]", title=f"steering: {run.label}", xlim=_time_span([run, *others]))
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    g = ax.twinx()
    g.plot(t, run.c["gamma"], color=GAMMA, lw=1.0, label="gamma")
    g.set(ylabel="machine weight gamma", ylim=(0.0, 1.05))
    g.legend(loc="upper right", fontsize=7)


def _time_span(runs: Sequence[Run]) -> tuple[float, float]:
    t = np.concatenate([r.c["t_s"] for r in runs])
    return (0.0, float(t.max())) if t.size else (0.0, 1.0)


def _shade_active(ax: Any, run: Run, colour: str) -> None:
    t, active = run.c["t_s"], run.active
    if not active.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[start], t[stop - 1], color=colour, alpha=0.08, lw=0)


def path_contour(runs: Sequence[Run], vh_fn: VhFn | None, vh_activation: float) -> tuple[
        Obstacle | None, CarsContour | None]:  # fmt: skip
    """The obstacle and CARS contour at the reference tick of the first run that has one."""
    for run in runs:
        k = run.reference_tick(vh_activation)
        if k is None or run.obstacle(k) is None:
            continue
        obstacle = run.obstacle(k)
        if vh_fn is None:
            return obstacle, None
        xlim, ylim = _limits(runs, obstacle)
        c = run.c
        contour = cars_contour(vh_fn, obstacle, float(c["yaw_rad"][k]), float(c["vx_mps"][k]), xlim, ylim, float(c["t_s"][k]))
        return obstacle, contour
    for run in runs:  # no V_h anywhere: still show the last described obstacle
        valid = np.flatnonzero(run.c["obstacle_valid"] > 0.5)
        if valid.size:
            return run.obstacle(int(valid[-1])), None
    return None, None


def _figure(height_in: float) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, plt.figure(figsize=(11, height_in), constrained_layout=True)


def _save(plt: Any, fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_run_plots(runs: Sequence[Run], out_dir: str | Path, vh_fn: VhFn | None, vh_activation: float,
                    steering_run: int = 0, prefix: str = "", title: str = "") -> dict[str, Path]:  # fmt: skip
    """path.png, vh.png, steering.png and the three together in overview.png (titled `title`)."""
    if not runs or not len(runs[0].c["t_s"]):
        raise ValueError("nothing to plot: no ticks")
    out = Path(out_dir)
    obstacle, contour = path_contour(runs, vh_fn, vh_activation)
    steer, others = runs[steering_run], [r for i, r in enumerate(runs) if i != steering_run]
    paths: dict[str, Path] = {}
    for name, draw, height in (
        ("path", lambda ax: draw_path(ax, runs, obstacle, contour, vh_activation), 4.5),
        ("vh", lambda ax: draw_vh(ax, runs, vh_activation), 3.5),
        ("steering", lambda ax: draw_steering(ax, steer, others), 3.5),
    ):
        plt, fig = _figure(height)
        draw(fig.add_subplot(1, 1, 1))
        paths[name] = _save(plt, fig, out / f"{prefix}{name}.png")
    plt, fig = _figure(11.5)
    if title:
        fig.suptitle(title, fontsize=10)
    grid = fig.add_gridspec(3, 1, height_ratios=[1.3, 1, 1])
    draw_path(fig.add_subplot(grid[0]), runs, obstacle, contour, vh_activation)
    draw_steering(fig.add_subplot(grid[1]), steer, others)
    draw_vh(fig.add_subplot(grid[2]), runs, vh_activation)
    paths["overview"] = _save(plt, fig, out / f"{prefix}overview.png")
    return paths
