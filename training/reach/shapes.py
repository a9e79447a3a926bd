"""Obstacle shapes for reachability validation and figures, behind one h interface.

Every shape gives h(x_rel, y_rel) for the vehicle CG in the obstacle frame with the
Definition-1 sign (h >= 0 inside, i.e. a collision), the x extent that the vehicle must
pass to be clear of it, and an outline for plots. The ellipse is `geometry.h_ellipse`;
the circle is the a = b ellipse, so the learned V_h (which takes semi-axes as inputs)
can evaluate it too. The T-shape has no semi-axes: only the grid value iteration and
the rollout oracle, which take any h, can evaluate it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controller.geometry import h_ellipse


class Obstacle(Protocol):
    name: str

    @property
    def label(self) -> str:
        """Human-readable name with dimensions, for reports and plots."""
        ...

    def h(self, x_rel_m: ArrayLike, y_rel_m: ArrayLike) -> NDArray[np.float64]:
        """Constraint value, >= 0 inside (collision), < 0 outside."""
        ...

    @property
    def x_max_m(self) -> float:
        """Largest x of the shape: a CG beyond it has passed the obstacle."""
        ...

    @property
    def y_max_m(self) -> float:
        """Largest |y| of the shape."""
        ...

    @property
    def semi_axes_m(self) -> tuple[float, float] | None:
        """(a, b) for the V_h network's obstacle features, or None if the shape is no ellipse."""
        ...

    def outline(self, n: int = 200) -> NDArray[np.float64]:
        """Closed boundary polyline [n, 2] (x_rel, y_rel) for plots."""
        ...


def _positive(**values: float) -> None:
    for name, value in values.items():
        if not np.isfinite(value) or value <= 0.0:
            raise ValueError(f"{name} must be a positive finite length in metres, got {value!r}")


@dataclass(frozen=True)
class Ellipse:
    a_m: float
    b_m: float
    name: str = "ellipse"

    def __post_init__(self) -> None:
        _positive(a_m=self.a_m, b_m=self.b_m)

    def h(self, x_rel_m: ArrayLike, y_rel_m: ArrayLike) -> NDArray[np.float64]:
        return h_ellipse(x_rel_m, y_rel_m, self.a_m, self.b_m)

    @property
    def x_max_m(self) -> float:
        return float(self.a_m)

    @property
    def y_max_m(self) -> float:
        return float(self.b_m)

    @property
    def semi_axes_m(self) -> tuple[float, float]:
        return (float(self.a_m), float(self.b_m))

    def outline(self, n: int = 200) -> NDArray[np.float64]:
        t = np.linspace(0.0, 2.0 * np.pi, n)
        return np.column_stack([self.a_m * np.cos(t), self.b_m * np.sin(t)])

    @property
    def label(self) -> str:
        return f"{self.name} a={self.a_m:g} m, b={self.b_m:g} m"


def circle(radius_m: float) -> Ellipse:
    """The circular obstacle is the a = b ellipse (same h, same network features)."""
    _positive(radius_m=radius_m)
    return Ellipse(radius_m, radius_m, name="circle")


def _h_box(x: NDArray[np.float64], y: NDArray[np.float64], cx: float, cy: float, hx: float, hy: float) -> NDArray[np.float64]:
    # Box analogue of the ellipse h: 1 at the centre, 0 on the edge (weighted L-infinity norm).
    return 1.0 - np.maximum(np.abs(x - cx) / hx, np.abs(y - cy) / hy)


@dataclass(frozen=True)
class TShape:
    """A 'T' whose cross-bar faces the oncoming vehicle (travelling +x) and whose stem trails behind.

    Cross-bar: x in [x_front, x_front + bar_depth], |y| <= bar_width / 2.
    Stem:      x in [x_front + bar_depth, x_front + bar_depth + stem_length], |y| <= stem_width / 2.
    The shape is centred on x = 0. h = max(h_bar, h_stem): the union of the two boxes, each with
    the box analogue of the ellipse h, so h is dimensionless, 1 at a box centre, 0 on the edge.
    """

    bar_width_m: float = 12.0
    bar_depth_m: float = 2.0
    stem_length_m: float = 8.0
    stem_width_m: float = 3.0
    name: str = "t_shape"

    def __post_init__(self) -> None:
        _positive(
            bar_width_m=self.bar_width_m,
            bar_depth_m=self.bar_depth_m,
            stem_length_m=self.stem_length_m,
            stem_width_m=self.stem_width_m,
        )

    @property
    def _x_front_m(self) -> float:
        return -0.5 * (self.bar_depth_m + self.stem_length_m)

    def h(self, x_rel_m: ArrayLike, y_rel_m: ArrayLike) -> NDArray[np.float64]:
        x = np.asarray(x_rel_m, dtype=np.float64)
        y = np.asarray(y_rel_m, dtype=np.float64)
        x0 = self._x_front_m
        bar = _h_box(x, y, x0 + 0.5 * self.bar_depth_m, 0.0, 0.5 * self.bar_depth_m, 0.5 * self.bar_width_m)
        stem = _h_box(
            x, y, x0 + self.bar_depth_m + 0.5 * self.stem_length_m, 0.0, 0.5 * self.stem_length_m, 0.5 * self.stem_width_m
        )
        return np.maximum(bar, stem)

    @property
    def x_max_m(self) -> float:
        return -self._x_front_m

    @property
    def y_max_m(self) -> float:
        return 0.5 * max(self.bar_width_m, self.stem_width_m)

    @property
    def semi_axes_m(self) -> None:
        return None

    def outline(self, n: int = 200) -> NDArray[np.float64]:
        x0, xb, x1 = self._x_front_m, self._x_front_m + self.bar_depth_m, self.x_max_m
        wb, ws = 0.5 * self.bar_width_m, 0.5 * self.stem_width_m
        return np.array(
            [[x0, -wb], [xb, -wb], [xb, -ws], [x1, -ws], [x1, ws], [xb, ws], [xb, wb], [x0, wb], [x0, -wb]]
        )

    @property
    def label(self) -> str:
        return f"T-shape (bar {self.bar_width_m:g} m, stem {self.stem_length_m:g} m)"
