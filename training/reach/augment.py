"""Data augmentation that the physics allows.

* Mirroring about the obstacle's major axis: the vehicle is left-right symmetric and the ellipse
  is symmetric about its x axis, so (y, yaw, vy, r, delta) -> -(y, yaw, vy, r, delta) maps every
  trajectory onto another valid one with the same h at every step (h depends on y only as y^2).
  Applied to finished transitions: outcome, done and h are unchanged.
* Translation along the obstacle frame's x: a static obstacle on a flat road makes the dynamics
  independent of position, so a trajectory shifted by dx is as valid as the original - but h,
  the collision step and the terminal checks change with position. Translation therefore shifts
  the *fine* trajectory and sends it through `transitions.build_transitions` again, which
  recomputes h, h_next, the collision cut and done; nothing is copied from the original.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.geometry import NOMINAL_FRICTION_MU, VH_FEATURES, wrap_angle
from training.reach.dataset import FIELDS
from training.reach.transitions import EpisodeRules, add_stats, build_transitions

# obstacle_vx_mps and friction_mu are unchanged by the mirror (the obstacle moves along its axis)
_MIRROR_STATE = [VH_FEATURES.index(n) for n in ("y_rel_m", "yaw_rel_rad", "vy_mps", "yaw_rate_radps")]
_YAW = VH_FEATURES.index("yaw_rel_rad")


def mirror_batch(batch: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
    """The mirror image of a transition batch (a new dict; the input is not modified)."""
    out = dict(batch)
    for key in ("x", "x_next"):
        arr = np.array(batch[key], copy=True)
        arr[:, _MIRROR_STATE] *= -1.0
        arr[:, _YAW] = wrap_angle(arr[:, _YAW])  # keeps -pi in [-pi, pi)
        out[key] = arr
    u = np.array(batch["u"], copy=True)
    u[:, 0] *= -1.0
    out["u"] = u
    return out


def translate_states(states: NDArray[np.float64], dx_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Fine obstacle-frame trajectories [E, T+1, 6] shifted by dx_m[E] along the obstacle's x axis."""
    out = np.array(states, dtype=np.float64, copy=True)
    out[..., 0] += np.asarray(dx_m, dtype=np.float64).reshape(-1, *([1] * (out.ndim - 2)))
    return out


class AugmentedTransitions:
    """The transitions of one batch of state sequences (simulated or logged) and of their
    augmented copies, with the statistics per source ("original", "translated", "mirrored").
    `add` builds one set of sequences (the originals or a translated copy) and, if `mirror`,
    its mirror image; `merged` joins everything in the dataset's field types."""

    def __init__(self, inputs: NDArray[np.float64], a_m: NDArray[np.float64], b_m: NDArray[np.float64],
                 steps_per_decision: int, rules: EpisodeRules, stats: dict[str, Any], *, mirror: bool,
                 friction_mu: NDArray[np.float64] | float = NOMINAL_FRICTION_MU, obstacle_vx_mps: NDArray[np.float64] | None = None,
                 n_steps: NDArray[np.int64] | None = None) -> None:  # fmt: skip
        self._args = (inputs, a_m, b_m, steps_per_decision, rules, n_steps)
        self._context = {"friction_mu": friction_mu, "obstacle_vx_mps": obstacle_vx_mps}
        self.stats = stats
        self._mirror = mirror
        self._parts: list[dict[str, NDArray[Any]]] = []

    def add(self, source: str, states: NDArray[np.float64]) -> NDArray[np.int64]:
        """Transitions of `states` (and their mirror image); returns each sequence's outcome."""
        inputs, a_m, b_m, spd, rules, n_steps = self._args
        batch, outcome, n_trans = build_transitions(states, inputs, a_m, b_m, spd, rules, n_steps, **self._context)
        add_stats(self.stats, source, outcome, n_trans, batch)
        self._parts.append(batch)
        if self._mirror:
            add_stats(self.stats, "mirrored", outcome, n_trans, batch)
            self._parts.append(mirror_batch(batch))
        return outcome

    def merged(self) -> dict[str, NDArray[Any]]:
        return {k: np.concatenate([p[k] for p in self._parts]).astype(FIELDS[k][0], copy=False) for k in FIELDS}
