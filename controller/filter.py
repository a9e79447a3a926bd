"""Least-restrictive reachability filter: the machine action that respects the driver.

Each intervening tick, Q_h(x, u) is known on the shield's steering grid over the envelope's
angle bound [-B, B] (one batched call; the shield reuses its rows). Between grid points Q_h is
interpolated linearly, so the safe set S = {u : Q_h(x, u) <= m} has exact edges that move
continuously with the state; m = min(q_margin, Q_best + q_slack), the margin and at most q_slack
above the best angle's Q_h (the shipped Q_h is flat away from straight ahead, so a margin alone
admits angles too small to clear anything). The machine action is

  - u_d itself when u_d (clipped into the envelope) lies in S: nothing to correct;
  - otherwise the angle of S nearest u_d on one side of the Q_h ridge (the worst angle, aimed at
    the obstacle: left of it passes left, right of it passes right). The side: the held one
    while it has a safe angle (a reversal costs about 0.5 s at the rate limit, and a driver who
    commits late to the other side is one whose insight is low: the blend gives him less
    weight); else the driver's (the side his angle lies on, once more than driver_side_min_rad
    off the ridge); else the side with more room (the lower best Q_h). A held side that has
    lost its safe angles is kept (at its edge) unless the other side is better by
    `side_switch_q` (hysteresis);
  - when S is empty (no angle keeps the margin: at and inside the learned CARS), the edge of
    the envelope on the chosen side: there the differences in Q_h between angles are below
    the shipped network's error (its argmin jumps), while full steering away is the escape
    with the most lateral acceleration the machine may command. The side is the held one (those
    differences cannot justify a reversal), else the one with the lower best Q_h.

Planned within the limits rather than clipped by them: the action lies inside the
envelope's angle bound at this speed by construction, and it moves only continuously (the
interpolated edge of S follows the state) or to the held side's edge, never across to the
other side without cause, so the shaper's rate limit is a ramp toward it, never a 0.5 s
reversal of an argmin that jumped between the bounds. The blend (eq 11) and the shaper
then take the command there at the rate limit. Pure numpy, a few small arrays per tick.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

LEFT, RIGHT = 1, -1


class FilterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    q_margin: float = Field(
        -0.3, le=0.0, allow_inf_nan=False,
        description="the filter's goal is safe with a margin, Q_h(x, u) <= q_margin: Q_h assumes the angle now and "
        "the command moves at the rate limit (docs/shared_control.md); with calibrated networks set from "
        "margin_lead_s unless configured",
    )  # fmt: skip
    margin_lead_s: float = Field(
        0.3, gt=0.0, le=3.0, allow_inf_nan=False,
        description="the same margin as a time: an angle is safe once it keeps this much before the learned CARS "
        "boundary, on the calibration's time scale (Models.filter sets q_margin from it where the configuration "
        "does not). 0.3 s: the machine's own reaction time, as eq 9's reference (authority.cai_lead_s). On the "
        "reachability-v3 networks the fixed -0.3 was 0.1 s: the filter's safe angles grazed (the published grid: "
        "52.8 % of the avoidable cases, 2 made worse; at 0.3 s 77.8 %, none; docs/shared_control.md)",
    )  # fmt: skip
    q_slack: float = Field(
        0.3, ge=0.0, allow_inf_nan=False,
        description="the goal also lies within this of the best Q_h on the grid: safe := Q_h <= min(q_margin, "
        "Q_best + q_slack). The shipped Q_h is flat in the steering angle away from straight ahead, so an absolute "
        "margin alone admits angles a few hundredths of a radian off the driver's, too small to clear anything",
    )  # fmt: skip
    side_switch_q: float = Field(
        0.3, ge=0.0, allow_inf_nan=False,
        description="hysteresis: change side only when the other side's best Q_h is lower by this much",
    )  # fmt: skip
    argmin_side_hold: bool = Field(
        True, description="the argmin action source (action_source = 'reachability') keeps its side of the Q_h ridge "
        "as the filter does, and follows a driver who steers beyond the envelope's edge where that edge is the "
        "side's best (LeastRestrictiveFilter.argmin); false: the plain grid argmin of Q_h",
    )  # fmt: skip
    driver_side_min_rad: float = Field(
        0.01, ge=0.0, le=0.2, description="|u_d| above which the driver has chosen a side (below: the nearer safe angle)"
    )
    provisional_ticks: int = Field(
        30, ge=0, le=1000, description="a side the argmin took before the driver chose one stays open to his first "
        "choice for this many ticks: 0.3 s at 100 Hz, the machine's own reaction time (its ramp to the envelope's "
        "bound, 0.21 s at 12.5 m/s, plus 0.1 s lag), in which its steering has not yet turned the car",
    )
    side_tie_q: float = Field(
        0.05, ge=0.0, le=1.0, allow_inf_nan=False,
        description="the argmin takes a side (at the start of an intervention) by Q_h only where the two sides' "
        "best Q_h differ by this much or more: below it they are within the networks' error (held-out mean error "
        "near the boundary 0.03) and the side is the one whose held path alone clears the obstacle by the path "
        "model (the loop's tie_side). Where Q_h is flat over the angle (at a creep: spread 0.01-0.03) its sign flips with "
        "the fit; traced on unseen seed 24, case 425 (docs/shared_control.md); 0: Q_h alone",
    )
    driver_choice_min_rad: float = Field(
        0.03, ge=0.0, le=0.2, description="the argmin takes the driver's side where its own is provisional or it has "
        "only nudged once his angle "
        "lies this far beyond the ridge and 0: three times the driver model's largest steering noise (0.01 rad), "
        "so noise is no choice (LeastRestrictiveFilter.argmin)",
    )


class FilterResult(NamedTuple):
    u_m_rad: float  # the machine action: inside [-B, B], or the driver's own angle (argmin: further out on its side)
    side: int  # LEFT, RIGHT or 0 (the driver's own angle is safe)
    safe: bool  # the goal lies in the safe set


def _crossings(g: NDArray[np.float64], q: NDArray[np.float64], m: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Edges of {Q <= m} under linear interpolation: angles where Q crosses m, plus grid points inside."""
    below = q <= m
    i = np.flatnonzero(below[1:] != below[:-1])  # segment i..i+1 crosses
    t = (m - q[i]) / (q[i + 1] - q[i])
    return g[i] + t * (g[i + 1] - g[i]), below


def safe_level(config: FilterConfig, q_grid: NDArray[np.floating]) -> float:
    """The Q_h level at and below which an angle is safe: min(q_margin, Q_best + q_slack). The filter's
    goal and the blend's reachability floor (authority.reachability_floor) use this one definition."""
    return min(config.q_margin, float(np.min(q_grid)) + config.q_slack)


def _side_best(g: NDArray[np.float64], q: NDArray[np.float64], ridge_rad: float) -> dict[int, int]:
    """Per side of the ridge (LEFT: angles >= it, RIGHT: <= it), the grid index of its lowest Q_h."""
    return {s_: int(np.flatnonzero(sel)[np.argmin(q[sel])])
            for s_, sel in ((LEFT, g >= ridge_rad), (RIGHT, g <= ridge_rad)) if sel.any()}  # fmt: skip


def interpolate(g: NDArray[np.float64], q: NDArray[np.float64], u: float) -> float:
    return float(np.interp(u, g, q))


class LeastRestrictiveFilter:
    """The filter with its one piece of memory, the held side (`reset` forgets it)."""

    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        self.side = 0
        self.provisional = 0  # ticks left in which the argmin's side, taken before the driver chose one, is open

    def reset(self) -> None:
        self.side = 0
        self.provisional = 0

    def step(self, u_d_rad: float, grid_rad: NDArray[np.float64], q_grid: NDArray[np.floating]) -> FilterResult:
        """This tick's action. grid_rad: ascending angles spanning [-B, B]; q_grid: Q_h there."""
        g = grid_rad
        q = np.asarray(q_grid, dtype=np.float64)
        lo_b, hi_b = float(g[0]), float(g[-1])
        u_d = min(max(u_d_rad, lo_b), hi_b)
        m = safe_level(self.config, q)
        ridge = float(g[int(np.argmax(q))])  # the worst angle: aimed at the obstacle; the sides lie either side
        if interpolate(g, q, u_d) <= m:
            goal, safe = u_d, True
            side = 0 if abs(u_d - ridge) < self.config.driver_side_min_rad else (LEFT if u_d > ridge else RIGHT)
            self.side = side or self.side
        else:
            edges, below = _crossings(g, q, m)
            pts = np.concatenate([edges, g[below]])
            options: dict[int, float] = {}
            for s_, part in ((LEFT, pts[pts > ridge]), (RIGHT, pts[pts < ridge])):
                if part.size:
                    options[s_] = float(part[np.argmin(np.abs(part - u_d))])
            best = {s_: (float(g[i]), float(q[i])) for s_, i in _side_best(g, q, ridge).items()}
            driver_side = LEFT if u_d > ridge else RIGHT
            committed = abs(u_d - ridge) >= self.config.driver_side_min_rad
            if options:
                safe = True
                if self.side in options:
                    side = self.side
                elif committed and driver_side in options:
                    side = driver_side
                else:
                    side = min(options, key=lambda s_: best[s_][1])
                goal = options[side]
                # a held side that lost its safe angles is left only for a clear gain
                if (self.side not in (0, side) and self.side not in options and self.side in best
                        and best[self.side][1] <= m + self.config.side_switch_q):
                    side, goal, safe = self.side, hi_b if self.side == LEFT else lo_b, False
            else:
                safe = False
                # a held side is kept: no angle has a margin, and the Q_h differences between the sides here
                # are below the network's error, too small to justify a 0.5 s reversal at the rate limit
                side = self.side if self.side in best else min(best, key=lambda s_: best[s_][1])
                goal = hi_b if side == LEFT else lo_b
            self.side = side
        return FilterResult(goal, side, safe)

    def argmin(self, u_d_rad: float, grid_rad: NDArray[np.float64], q_grid: NDArray[np.floating],
               nudged_only: bool = False, tie_side: int = 0) -> FilterResult:
        """The reachability action, the argmin of Q_h, with the filter's memory of the side.

        The side of the ridge is the argmin's at the start of an intervention and is kept while its
        best Q_h is within `side_switch_q` of the other side's, and always while no angle keeps the
        safe level (at and inside the learned CARS, where the argmin of the shipped network jumps
        between the bounds on differences below its error; each jump costs 0.5 s at the rate
        limit). On the held side the action is that side's best angle, or the driver's own angle
        where that best is the envelope's edge and he steers further out, beyond the bound: Q_h is
        held at the grid's ends beyond it, so it cannot tell his larger angle worse, and the
        envelope lets the command follow the driver on his side (docs/shared_control.md, the
        envelope); the CARS shield still checks the blend. Inside the bound Q_h decides: a side's
        best may lie inside it (a braking driver), and an angle further from the ridge is not
        always a better one (with the ridge at the grid's end, every angle is on one side).

        The driver's side (his angle driver_choice_min_rad beyond the ridge and 0) replaces the held
        one where that side's best is within side_switch_q of the best and some angle keeps the safe
        level, while the held side is no commitment: provisional (taken before he chose one, for
        provisional_ticks; his first choice ends it) or `nudged_only` (the loop: the machine's weight
        was at a floor below one half, so the car's course is his).

        A side taken afresh by Q_h where the sides' bests lie within side_tie_q of each other is
        `tie_side` instead (LEFT or RIGHT: the loop's path model; 0: none known)."""
        g = grid_rad
        q = np.asarray(q_grid, dtype=np.float64)
        ridge = float(g[int(np.argmax(q))])
        best = _side_best(g, q, ridge)
        free = min(best, key=lambda s_: q[best[s_]])
        m = safe_level(self.config, q)
        band = self.config.side_switch_q
        # his side: his angle beyond the ridge and steering that way (a ridge that wanders where Q_h is flat is no choice)
        lo = min(ridge, 0.0) - self.config.driver_choice_min_rad
        hi = max(ridge, 0.0) + self.config.driver_choice_min_rad
        driver = LEFT if u_d_rad > hi else RIGHT if u_d_rad < lo else 0
        fresh = self.side not in best
        if (nudged_only or self.provisional > 0) and driver in best and q[best[free]] <= m and \
                q[best[driver]] <= q[best[free]] + band:
            side = driver  # the machine has not committed the car to its own side: his, as good within the band
        elif not fresh and (q[best[free]] > m or q[best[self.side]] <= q[best[free]] + band):
            side = self.side
        elif fresh and tie_side in best and len(best) == 2 and \
                abs(q[best[LEFT]] - q[best[RIGHT]]) < self.config.side_tie_q:
            side = tie_side  # Q_h cannot tell the sides apart: the path model's
        else:
            side = free
        # a side taken before he chose one is open to his first choice for provisional_ticks (then it is held)
        self.provisional = 0 if driver else self.config.provisional_ticks if fresh else max(self.provisional - 1, 0)
        self.side = side
        i = best[side]
        u = float(g[i])
        if (side == LEFT and i == g.size - 1 and u_d_rad > u) or (side == RIGHT and i == 0 and u_d_rad < u):
            u = u_d_rad  # beyond the bound, where the bound is the side's best: Q_h cannot tell his angle worse
        return FilterResult(u, side, bool(q[i] <= m))
