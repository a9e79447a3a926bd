"""Episode plots (matplotlib, Agg backend: no display needed).

`plot_episodes` draws one or more recorded episodes on shared axes: the path with the
obstacle envelope, the steering (driver / machine / final, and gamma), yaw, speed, and the
safety values h and V_h.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from training.sim.episode import Trajectory

_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _ellipse_xy(cx: float, cy: float, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 2.0 * np.pi, 181)
    return cx + a * np.cos(t), cy + b * np.sin(t)


def plot_episodes(runs: Sequence[tuple[str, Trajectory]], out_path: str | Path, title: str = "") -> Path:
    """Write a PNG of the first episode of each (label, trajectory) pair; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not runs:
        raise ValueError("plot_episodes needs at least one run")
    fig = plt.figure(figsize=(11, 10), constrained_layout=True)
    grid = fig.add_gridspec(4, 2, height_ratios=[1.3, 1, 1, 1])
    ax_path = fig.add_subplot(grid[0, :])
    ax_steer = fig.add_subplot(grid[1, :])
    ax_yaw = fig.add_subplot(grid[2, 0])
    ax_speed = fig.add_subplot(grid[2, 1])
    ax_h = fig.add_subplot(grid[3, 0])
    ax_vh = fig.add_subplot(grid[3, 1])
    ax_gamma = None
    t_end = 0.0

    for n, (label, traj) in enumerate(runs):
        c = _COLOURS[n % len(_COLOURS)]
        t, x = traj.t_s, traj.x[0]
        valid = np.isfinite(x[:, 0])
        last = int(np.flatnonzero(valid)[-1])
        t_end = max(t_end, float(t[last]))
        ax_path.plot(x[valid, 0], x[valid, 1], color=c, label=label)
        # the obstacle where it was at the closest approach (the sudden obstacle stands still)
        k_close = int(np.nanargmax(traj.h[0]))
        ox, oy = traj.obstacle_xy_m[0, k_close]
        ex, ey = _ellipse_xy(ox, oy, traj.obstacle_a_m[0], traj.obstacle_b_m[0])
        ax_path.fill(ex, ey, color=c, alpha=0.12, lw=0)
        ax_path.plot(ex, ey, color=c, lw=0.8, ls=":")
        ax_path.plot(x[k_close, 0], x[k_close, 1], "o", color=c, ms=4)
        if traj.h[0, last] >= 0.0:
            ax_path.plot(x[last, 0], x[last, 1], "x", color=c, ms=10, mew=2, label=f"{label}: collision")

        ax_steer.plot(t, np.degrees(traj.u_d[0, :, 0]), color=c, ls="--", label=f"{label} driver")
        if np.isfinite(traj.u_m[0]).any():
            ax_steer.plot(t, np.degrees(traj.u_m[0]), color=c, ls=":", label=f"{label} machine")
            ax_gamma = ax_gamma or ax_steer.twinx()
            ax_gamma.plot(t, traj.gamma[0], color=c, lw=0.8, alpha=0.6)
        ax_steer.plot(t, np.degrees(traj.u_f[0, :, 0]), color=c, label=f"{label} final")
        ax_yaw.plot(t, np.degrees(x[:, 2]), color=c)
        ax_speed.plot(t, x[:, 3], color=c)
        ax_h.plot(t, traj.h[0], color=c)
        ax_vh.plot(t, traj.vh[0], color=c)

    ax_path.set(xlabel="X [m]", ylabel="Y [m]", title=title or "episode")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.legend(loc="upper left", fontsize=8)
    ax_steer.set(xlabel="t [s]", ylabel="front-wheel angle [deg]")
    ax_steer.legend(loc="upper right", fontsize=7, ncol=2)
    if ax_gamma is not None:
        ax_gamma.set(ylabel="gamma (thin)", ylim=(0.0, 1.05))
    ax_yaw.set(xlabel="t [s]", ylabel="yaw [deg]")
    ax_speed.set(xlabel="t [s]", ylabel="vx [m/s]")
    ax_h.axhline(0.0, color="k", lw=0.6)
    ax_h.set(xlabel="t [s]", ylabel="h(x) (>= 0: collision)", ylim=(max(ax_h.get_ylim()[0], -10.0), None))
    ax_vh.axhline(0.0, color="k", lw=0.6)
    ax_vh.set(xlabel="t [s]", ylabel="V_h as perceived")
    for ax in (ax_path, ax_steer, ax_yaw, ax_speed, ax_h, ax_vh):
        ax.grid(alpha=0.3)
    for ax in (ax_steer, ax_yaw, ax_speed, ax_h, ax_vh):
        ax.set_xlim(0.0, t_end)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
