"""Fine (10 ms) trajectories in the obstacle frame -> decision-step transitions (x, u, x', h, h', done).

One code path for simulated episodes, their augmented copies and recorded CAN logs, so all
data obeys the same rules (documented in docs/dataset.md):

* A transition spans `steps_per_decision` fine steps (decision_dt = steps_per_decision * sim_dt).
  x is the state at the start of the interval, x' at its end, and u is the mean of the inputs
  applied over the interval's fine steps (exact for inputs held over the interval).
* Collision ends the episode at the first fine step i with h(x_i) >= 0: that transition is cut short,
  x' = x_i (the impact state), h' = h(x_i) >= 0, u is the mean over the steps it covered, done = True.
  An episode whose first state already collides yields no transitions.
* Checked at decision boundaries, terminal (done = True, x' the full-interval state, h' < 0):
  "passed" - the CG is beyond the ellipse's tip along the major axis, moving away, and h is
  falling along the velocity (for a straight continuation h then falls for ever, so V_h(x') = h(x'));
  "stopped" - vx <= v_stop_mps (a stopped car stays where it is, so again V_h(x') = h(x')).
* Truncation (done = False, the learner bootstraps V_h(x')): the vehicle is more than
  roi_lateral_m beside the ellipse (|y_rel| > b + roi_lateral_m), or the trajectory has no full
  interval left (time limit, end of a log segment).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from controller.geometry import NOMINAL_FRICTION_MU, h_ellipse, h_ellipse_rate, vh_features

OUTCOMES: tuple[str, ...] = ("collision", "passed", "stopped", "left_roi", "time_limit")
SOURCES: tuple[str, ...] = ("original", "translated", "mirrored")  # where a transition came from
_EMPTY_START = -1  # outcome code for an episode that starts in collision (no transitions)
_ORIGIN = np.zeros(2)


class EpisodeRules(BaseModel):
    """When an episode ends, and whether its last transition is terminal."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    v_stop_mps: float = Field(0.5, ge=0.0, description="vx at or below this is 'stopped' (terminal)")
    roi_lateral_m: float = Field(8.0, gt=0.0, description="|y_rel| > b + this truncates the episode")


def decision_steps(decision_dt_s: float, sim_dt_s: float) -> int:
    """Fine steps per transition; decision_dt_s must be a whole multiple (>= 1) of sim_dt_s."""
    ratio = decision_dt_s / sim_dt_s
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise ValueError(f"decision_dt_s ({decision_dt_s}) must be a whole multiple of sim_dt_s ({sim_dt_s})")
    return round(ratio)


def build_transitions(
    states: NDArray[np.float64],
    inputs: NDArray[np.float64],
    a_m: NDArray[np.float64],
    b_m: NDArray[np.float64],
    steps_per_decision: int,
    rules: EpisodeRules,
    n_steps: NDArray[np.int64] | None = None,
    *,
    friction_mu: NDArray[np.float64] | float = NOMINAL_FRICTION_MU,
    obstacle_vx_mps: NDArray[np.float64] | None = None,
) -> tuple[dict[str, NDArray[Any]], NDArray[np.int64], NDArray[np.int64]]:
    """Transitions of a batch of episodes.

    states[E, T+1, 6]: fine-step states in the obstacle frame ([x_rel, y_rel, yaw_rel, vx, vy, r]),
    relative to the obstacle's position at that step when it moves.
    inputs[E, T, 2]: the input applied from fine step i to i+1.  a_m, b_m[E]: ellipse semi-axes.
    n_steps[E]: valid fine steps per episode (default T). friction_mu[E]: the episode's road.
    obstacle_vx_mps[E, T+1]: the obstacle's velocity along its major axis over the ground
    (None: a static obstacle).
    Returns (batch in dataset.FIELDS layout, outcome index into OUTCOMES per episode or -1 for an
    episode that starts in collision, number of transitions per episode).
    """
    states = np.asarray(states, dtype=np.float64)
    inputs = np.asarray(inputs, dtype=np.float64)
    n_ep, n_fine = states.shape[0], states.shape[1] - 1
    if states.shape[2:] != (6,) or inputs.shape != (n_ep, n_fine, 2):
        raise ValueError(f"states {states.shape} / inputs {inputs.shape}: expected [E, T+1, 6] / [E, T, 2]")
    a = np.asarray(a_m, dtype=np.float64).reshape(n_ep)
    b = np.asarray(b_m, dtype=np.float64).reshape(n_ep)
    if n_steps is None:
        n_steps = np.full(n_ep, n_fine, dtype=np.int64)
    n_steps = np.minimum(np.asarray(n_steps, dtype=np.int64), n_fine)
    n = int(steps_per_decision)
    if n < 1:
        raise ValueError(f"steps_per_decision must be >= 1, got {steps_per_decision}")
    k_max = n_fine // n
    k_avail = n_steps // n  # full intervals per episode
    if k_max == 0:
        raise ValueError(f"trajectories of {n_fine} fine steps hold no decision interval of {n} steps")
    ep = np.arange(n_ep)

    h_fine = h_ellipse(states[..., 0], states[..., 1], a[:, None], b[:, None])  # [E, T+1]
    fine_idx = np.arange(n_fine + 1)
    in_range = fine_idx[None, :] <= (k_avail * n)[:, None]
    hit = (h_fine >= 0.0) & in_range
    collided = hit.any(axis=1)
    c_step = np.where(collided, hit.argmax(axis=1), n_fine + 1)

    # Boundary checks at decision states k = 1..k_max.
    ovx = np.zeros((n_ep, n_fine + 1)) if obstacle_vx_mps is None else np.asarray(obstacle_vx_mps, dtype=np.float64)
    mu = np.broadcast_to(np.asarray(friction_mu, dtype=np.float64), (n_ep,))
    dec = states[:, n : k_max * n + 1 : n]  # [E, k_max, 6]
    passed, stopped, left = boundary_ends(dec, a[:, None], b[:, None], rules, ovx[:, n : k_max * n + 1 : n])
    ends = passed | stopped | left
    k_idx = np.arange(1, k_max + 1)
    ends &= k_idx[None, :] <= k_avail[:, None]
    has_end = ends.any(axis=1)
    k_end = np.where(has_end, ends.argmax(axis=1) + 1, k_avail)  # decision index of the last x'
    kk = np.maximum(k_end - 1, 0)
    end_code = np.where(has_end, np.select([passed[ep, kk], stopped[ep, kk]], [1, 2], 3), 4)

    # A collision within the episode's intervals (at or before the boundary end) wins.
    coll_used = collided & (c_step <= k_end * n) & (c_step > 0)
    n_trans = np.where(coll_used, (c_step - 1) // n + 1, k_end)
    outcome = np.where(coll_used, 0, end_code)
    start_hit = collided & (c_step == 0)
    n_trans = np.where(start_hit, 0, n_trans)
    outcome = np.where(start_hit, _EMPTY_START, outcome).astype(np.int64)
    n_trans = n_trans.astype(np.int64)

    # Gather rows (episode e, interval k) for k < n_trans[e].
    e_row = np.repeat(ep, n_trans)
    k_row = np.arange(n_trans.sum()) - np.repeat(np.cumsum(n_trans) - n_trans, n_trans)
    i0 = k_row * n
    i1 = (k_row + 1) * n
    last = k_row == n_trans[e_row] - 1
    is_coll = last & coll_used[e_row]
    i1 = np.where(is_coll, c_step[e_row], i1)
    cum_u = np.concatenate([np.zeros((n_ep, 1, 2)), np.cumsum(inputs, axis=1)], axis=1)
    u = (cum_u[e_row, i1] - cum_u[e_row, i0]) / (i1 - i0)[:, None]
    done = is_coll | (last & np.isin(outcome[e_row], (1, 2)))
    a_row, b_row, mu_row = a[e_row], b[e_row], mu[e_row]
    batch = {
        "x": _features(states[e_row, i0], a_row, b_row, ovx[e_row, i0], mu_row),
        "u": u,
        "x_next": _features(states[e_row, i1], a_row, b_row, ovx[e_row, i1], mu_row),
        "h": h_fine[e_row, i0],
        "h_next": h_fine[e_row, i1],
        "done": done,
    }
    return batch, outcome, n_trans


def boundary_ends(
    s: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64], rules: EpisodeRules,
    obstacle_vx_mps: NDArray[np.float64] | float = 0.0,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
    """(passed, stopped, left_roi) for obstacle-frame states s[..., 6] at decision boundaries.

    With a moving obstacle (obstacle_vx_mps along its major axis, >= 0: it never reverses)
    "passed" uses the CG's velocity relative to it, and "stopped" is terminal only where the
    obstacle cannot come closer (static, or driving away ahead of the car)."""
    x, y, yaw, vx, vy = (s[..., i] for i in range(5))
    vel_x = vx * np.cos(yaw) - vy * np.sin(yaw)  # CG velocity in the obstacle frame
    vel_y = vx * np.sin(yaw) + vy * np.cos(yaw)
    rel_x = vel_x - obstacle_vx_mps
    dh_dt = h_ellipse_rate(x, y, rel_x, vel_y, a, b)
    passed = (np.abs(x) > a) & (x * rel_x > 0.0) & (dh_dt <= 0.0)
    stopped = (vx <= rules.v_stop_mps) & (np.asarray(obstacle_vx_mps) * x <= 0.0)
    left = np.abs(y) > b + rules.roi_lateral_m
    return passed, stopped, left


class EndTracker:
    """While a batch is simulated: which episodes have ended in every copy shifted along x by
    shifts_m[E, C] (copy 0 is usually the original, shift 0), by build_transitions' rules.

    Such an episode need not be simulated further: no copy of it reads the later states.
    `obstacle`: (position along x [E, T+1], velocity [E, T+1]) of a moving obstacle whose frame
    is the simulation's at t = 0; None for a static one.
    """

    def __init__(
        self, shifts_m: NDArray[np.float64], a_m: NDArray[np.float64], b_m: NDArray[np.float64], steps_per_decision: int, rules: EpisodeRules,
        obstacle: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    ):
        self.obstacle = obstacle
        self.shifts = np.asarray(shifts_m, dtype=np.float64)
        self.a = np.asarray(a_m, dtype=np.float64)[:, None]
        self.b = np.asarray(b_m, dtype=np.float64)[:, None]
        self.n = int(steps_per_decision)
        self.rules = rules
        self.ended = np.zeros(self.shifts.shape, dtype=bool)

    def update(self, i: int, x: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Record fine-step state i (x[E, 6], obstacle frame, unshifted); returns ended-in-all-copies[E]."""
        xs = x[:, None, :].repeat(self.shifts.shape[1], axis=1)
        xs[..., 0] += self.shifts
        ovx: NDArray[np.float64] | float = 0.0
        if self.obstacle is not None:
            xs[..., 0] -= self.obstacle[0][:, i, None]
            ovx = self.obstacle[1][:, i, None]
        self.ended |= h_ellipse(xs[..., 0], xs[..., 1], self.a, self.b) >= 0.0
        if i > 0 and i % self.n == 0:
            passed, stopped, left = boundary_ends(xs, self.a, self.b, self.rules, ovx)
            self.ended |= passed | stopped | left
        return self.ended.all(axis=1)


def _features(s: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64],
              obstacle_vx_mps: NDArray[np.float64], friction_mu: NDArray[np.float64]) -> NDArray[np.float32]:
    """Obstacle-frame state rows (the obstacle sits at the origin, yaw 0) -> VH_FEATURES rows."""
    return vh_features(s, _ORIGIN, 0.0, a, b, obstacle_vx_mps=obstacle_vx_mps, friction_mu=friction_mu).astype(np.float32)


def outcome_counts(outcome: NDArray[np.int64]) -> dict[str, int]:
    counts = {name: int(np.sum(outcome == i)) for i, name in enumerate(OUTCOMES)}
    counts["starts_in_collision"] = int(np.sum(outcome == _EMPTY_START))
    return counts


def empty_stats(strategies: tuple[str, ...] = ()) -> dict[str, Any]:
    """Counters of a dataset (plain dicts of ints, so worker processes can send them)."""
    return {
        "episodes": {src: dict.fromkeys((*OUTCOMES, "starts_in_collision"), 0) for src in SOURCES},
        "by_strategy": {s: dict.fromkeys(OUTCOMES, 0) for s in strategies},
        "transitions": dict.fromkeys(SOURCES, 0),
        "transitions_of_collision_episodes": 0,
        "done": 0,
        "h_next_nonneg": 0,
    }


def add_stats(
    stats: dict[str, Any], source: str, outcome: NDArray[np.int64], n_trans: NDArray[np.int64], batch: dict[str, NDArray[Any]]
) -> None:
    for k, v in outcome_counts(outcome).items():
        stats["episodes"][source][k] += v
    stats["transitions"][source] += int(n_trans.sum())
    stats["transitions_of_collision_episodes"] += int(n_trans[outcome == 0].sum())
    stats["done"] += int(batch["done"].sum())
    stats["h_next_nonneg"] += int((batch["h_next"] >= 0.0).sum())


def merge_stats(total: dict[str, Any], part: dict[str, Any]) -> None:
    for key, value in part.items():
        if isinstance(value, dict):
            merge_stats(total.setdefault(key, {}), value)
        else:
            total[key] = total.get(key, 0) + value


def summarize(stats: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """Counts plus the shares the manifest reports (collision mix, augmented share)."""
    ep = stats["episodes"]
    tr = stats["transitions"]
    total = sum(tr.values())

    def share(num: int, den: int) -> float:
        return round(num / den, 6) if den else 0.0

    def coll_share(counts: dict[str, int]) -> float:
        return share(counts["collision"], sum(counts[o] for o in OUTCOMES))

    all_eps = {o: sum(ep[s][o] for s in SOURCES) for o in OUTCOMES}
    return {
        **stats,
        **extra,
        "transitions_total": total,
        "augmented_share": share(tr["translated"] + tr["mirrored"], total),
        "collision_episode_share": {"original": coll_share(ep["original"]), "all": coll_share(all_eps)},
        "collision_transition_share": share(stats["transitions_of_collision_episodes"], total),
    }
