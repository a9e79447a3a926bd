"""Runtime CARS shield: never send a target that Q_h says leads into the CARS when a better one exists.

The paper enforces "never enter the CARS" only through training rewards. Here, each
ACTIVE tick, Q_h is evaluated in one batch at the blended target (clipped into the
envelope, as the shaper will clip it) and at a steering grid spanning the admissible
angles at the current speed. If Q_h(x, u_f) exceeds the
margin, the target becomes the grid angle nearest the blended target among the least unsafe
ones (those within `q_tie` of the grid's smallest Q_h), unless the blended target is itself
among them: differences of Q_h below the networks' resolution say nothing about which angle is
safer, and acting on them steered a standing car into full lock against the driver.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator

# Q_h at the current state and driver torque for a batch of front-wheel angles [rad]:
# angles[n] -> Q_h[n] (or [n, 1]). The argument is a read-only view of the shield's
# buffer, valid only during the call.
QhBatch = Callable[[NDArray[np.float64]], ArrayLike]


class ShieldConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    enabled: bool = True
    q_margin: float = Field(
        0.0, le=0.0, allow_inf_nan=False, description="act when Q_h(x, u_f) > q_margin; below 0 adds a buffer"
    )
    q_tie: float = Field(
        0.03, ge=0.0, le=0.5, allow_inf_nan=False, description="Q_h values within q_tie of the grid's smallest are "
        "equally least unsafe: the shield keeps a blend among them and otherwise takes the nearest of them. 0.03: "
        "below the shipped Q_h's held-out mean error near the CARS boundary (0.033, models/manifest.json); "
        "0 gives the plain argmin"
    )
    grid_points: int = Field(41, ge=3, le=1001, description="steering candidates over [-bound, bound]; odd")

    @field_validator("grid_points")
    @classmethod
    def _odd(cls, n: int) -> int:
        if n % 2 == 0:
            raise ValueError("must be odd, so that straight ahead (0 rad) is a candidate")
        return n

    def build(self) -> ShieldParams:
        return ShieldParams(**self.model_dump())


@dataclasses.dataclass(frozen=True, slots=True)
class ShieldParams:
    enabled: bool
    q_margin: float
    q_tie: float
    grid_points: int

    def __post_init__(self) -> None:
        ShieldConfig.model_validate(dataclasses.asdict(self))


class ShieldResult(NamedTuple):  # built twice a tick: a tuple is 1 us cheaper than a frozen dataclass
    target_rad: float  # the target to shape toward (the blended one unless replaced)
    replaced: bool  # the shield replaced the blended target
    error: bool  # Q_h raised, had the wrong size or was non-finite: nothing was decided
    q_target: float  # Q_h(x, u_f) of the blended target, clipped into the envelope (NaN on error)
    q_best: float  # the smallest Q_h on the grid (NaN on error)


class CarsShield:
    def __init__(self, params: ShieldParams) -> None:
        self.params = params
        n = params.grid_points
        half = np.linspace(0.0, 1.0, n // 2 + 1)
        self._unit_grid = np.concatenate([-half[:0:-1], half])  # exactly symmetric, exactly 0 in the middle
        self._candidates = np.empty(n + 1)  # [blended target, grid...]
        self._grid = self._candidates[1:]
        self._candidates_view = self._candidates.view()
        self._candidates_view.flags.writeable = False

    @property
    def batch_size(self) -> int:
        """Rows of the one Q_h call per tick (for pre-allocating the network input)."""
        return self._candidates.shape[0]

    def evaluate(self, target_rad: float, bound_rad: float, q_h: QhBatch) -> tuple[NDArray[np.float64], NDArray] | None:
        """The one batched call: (grid angles over [-bound, bound] ascending, Q_h of [target clipped, grid...]),
        or None when Q_h raised, had the wrong size or was non-finite. Views of the shield's buffers,
        valid until the next call."""
        cand = self._candidates
        cand[0] = min(max(target_rad, -bound_rad), bound_rad)  # where the shaper will take it; keeps Q_h in range
        np.multiply(self._unit_grid, bound_rad, out=self._grid)
        try:
            q = np.asarray(q_h(self._candidates_view)).reshape(-1)  # float32 from the network: compared as it is
            finite = np.count_nonzero(np.isfinite(q))  # = isfinite.all(), cheaper; raises on a non-numeric result
        except Exception:  # any failure of the model call is a MODEL_ERROR, never a crash
            return None
        if q.shape != cand.shape or finite != q.size:
            return None
        return self._grid, q

    def least_unsafe(self, target_rad: float, bound_rad: float, q_h: QhBatch) -> ShieldResult:
        """The grid angle with the smallest Q_h (ties: the one nearest target_rad), whatever
        Q_h(x, target) is: the reachability-optimal action. The same one batched call as
        `apply` (row 0 is target_rad clipped into the bound, its Q_h is q_target); `replaced`
        is always False."""
        got = self.evaluate(target_rad, bound_rad, q_h)
        if got is None:
            return ShieldResult(target_rad, False, True, float("nan"), float("nan"))
        return self.pick(got[1], target_rad)

    def pick(self, q: NDArray, target_rad: float, tie: float = 0.0) -> ShieldResult:
        """least_unsafe on the Q_h of the last `evaluate` (row 0 the target, then the grid): of the grid
        angles within `tie` of the smallest Q_h, the one nearest target_rad (tie 0: the argmin, exact
        ties to the nearest)."""
        grid_q = q[1:]
        i = int(grid_q.argmin())
        q_best = float(grid_q[i])
        is_best = grid_q <= q_best + tie
        if np.count_nonzero(is_best) > 1:  # several: rare without a tie, so looked for only when there are some
            ties = is_best.nonzero()[0]
            i = int(ties[np.argmin(np.abs(self._grid[ties] - target_rad))])
        return ShieldResult(float(self._grid[i]), False, False, float(q[0]), q_best)

    def apply(self, target_rad: float, bound_rad: float, q_h: QhBatch) -> ShieldResult:
        """One batched Q_h call; bound_rad is the envelope's angle bound at the current speed."""
        got = self.evaluate(target_rad, bound_rad, q_h)
        if got is None:
            return ShieldResult(target_rad, False, True, float("nan"), float("nan"))
        tie = self.params.q_tie  # the least unsafe: within the networks' resolution of the best
        best = self.pick(got[1], target_rad, tie)
        if best.q_target <= self.params.q_margin or best.q_target <= best.q_best + tie:
            return ShieldResult(target_rad, False, False, best.q_target, best.q_best)
        return best._replace(replaced=True)
