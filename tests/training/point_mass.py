"""A synthetic reachability problem with a known answer, for testing the learner.

A point moves forward at constant speed vx and commands its lateral speed directly,
vy = VY_PER_RAD * delta_f in [-VY_MAX, VY_MAX], past an ellipse of semi-axes (a, b) centred at
the origin. Collisions are checked at the discrete steps, as in Definition 1.

Ground truth: y_k = y_0 + dt * sum(vy_i) is largest (smallest) at every k at once under full left
(right) commands. A path that avoids the ellipse passes it on one side at every step inside its
x-range (a step moves 0.2 m sideways and >= 0.8 m forward: too little to hop across the ellipse,
which is > 0.2 m tall half a step in from either tip). Hence a state is avoidable iff full left or
full right avoids the ellipse.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from controller.geometry import h_ellipse
from training.reach.dataset import ShardWriter

DT_S = 0.1
VY_MAX_MPS = 2.0
DELTA_MAX_RAD = 0.1
VY_PER_RAD = VY_MAX_MPS / DELTA_MAX_RAD
A_RANGE_M = (3.0, 6.0)
B_RANGE_M = (1.5, 3.0)
VX_RANGE_MPS = (8.0, 12.0)


def features(x_m, y_m, vx_mps, a_m, b_m) -> NDArray[np.float64]:
    z = np.zeros_like(x_m)
    return np.stack([x_m, y_m, z, vx_mps, z, z, a_m, b_m, z, np.full_like(x_m, 0.85)], axis=-1)  # static, mu 0.85


def sample_states(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    """Features of collision-free states in the region where the answer is in doubt."""
    out = np.empty((0, 10))
    while len(out) < n:
        a = rng.uniform(*A_RANGE_M, size=2 * n)
        b = rng.uniform(*B_RANGE_M, size=2 * n)
        x = rng.uniform(-a - 12.0, a + 1.0)
        y = rng.uniform(-b - 1.0, b + 1.0)
        vx = rng.uniform(*VX_RANGE_MPS, size=2 * n)
        f = features(x, y, vx, a, b)
        out = np.concatenate([out, f[h_ellipse(x, y, a, b) < 0.0]])
    return out[:n]


def step(f: NDArray[np.float64], delta_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    g = f.copy()
    g[:, 0] += f[:, 3] * DT_S
    g[:, 1] += VY_PER_RAD * np.clip(delta_rad, -DELTA_MAX_RAD, DELTA_MAX_RAD) * DT_S
    return g


def true_unsafe(f: NDArray[np.float64]) -> NDArray[np.bool_]:
    """V_h(x) >= 0 by the bang-bang argument of the module docstring."""
    avoidable = np.zeros(len(f), dtype=bool)
    for sign in (1.0, -1.0):
        g = f.copy()
        hit = h_ellipse(g[:, 0], g[:, 1], g[:, 6], g[:, 7]) >= 0.0
        while True:
            ahead = g[:, 0] <= g[:, 6]
            if not ahead.any():
                break
            g = step(g, np.full(len(g), sign * DELTA_MAX_RAD))
            hit |= ahead & (h_ellipse(g[:, 0], g[:, 1], g[:, 6], g[:, 7]) >= 0.0)
        avoidable |= ~hit
    return ~avoidable


def write_dataset(root: Path, n: int, seed: int = 0) -> Path:
    """n transitions from random states; actions: a third full left, a third full right, a third uniform."""
    rng = np.random.default_rng(seed)
    x = sample_states(rng, n)
    delta = rng.choice([-DELTA_MAX_RAD, DELTA_MAX_RAD, np.nan], size=n)
    free = np.isnan(delta)
    delta[free] = rng.uniform(-DELTA_MAX_RAD, DELTA_MAX_RAD, size=int(free.sum()))
    x_next = step(x, delta)
    h = h_ellipse(x[:, 0], x[:, 1], x[:, 6], x[:, 7])
    h_next = h_ellipse(x_next[:, 0], x_next[:, 1], x_next[:, 6], x_next[:, 7])
    done = (h_next >= 0.0) | (x_next[:, 0] > x_next[:, 6] + 1.0)
    u = np.stack([delta, rng.uniform(-500.0, 500.0, size=n)], axis=1)  # torque is irrelevant here
    w = ShardWriter(root, decision_dt_s=DT_S, shard_size=max(1, n // 3))
    w.append({"x": x, "u": u, "x_next": x_next, "h": h, "h_next": h_next, "done": done})
    w.close(recipe={"generator": "tests/training/point_mass.py", "n": n, "seed": seed})
    return root
