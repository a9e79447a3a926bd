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

from reachsteer.controller.geometry import VH_FEATURES, wrap_angle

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
