"""The two validation scenarios of the paper (section V): an obstacle appearing ahead, and a
lead vehicle braking abruptly. Both are an elliptical envelope (a along the road, b across)
around the obstacle; the car is a point at its CG, h >= 0 inside (geometry.h_ellipse).

The car starts at the origin on the lane centre, heading along +X at v0, and cruises for
`pre_event_s` before the event:
- sudden_obstacle: the obstacle stands on the road; it appears (the event) when its near edge
  is `gap_m` ahead of the CG. Placed so that this happens after `pre_event_s` at v0.
- lead_braking: a lead vehicle drives ahead at v0 with its rear edge `gap_m` ahead of the CG;
  at `pre_event_s` it brakes (the event), its deceleration rising at `lead_jerk_mps3` to
  `lead_decel_mps2`, until it stands.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from training.sim.driver import Obstacle

F64 = NDArray[np.float64]
ScenarioKind = Literal["sudden_obstacle", "lead_braking"]

# Envelopes (semi-axes a x b, metres) the paper uses: 8x5 in training and the vehicle test,
# 5x4 and 7x5 in the driver-model calibration (Fig. 5).
OBSTACLE_SIZES_M: dict[str, tuple[float, float]] = {"8x5": (8.0, 5.0), "7x5": (7.0, 5.0), "5x4": (5.0, 4.0)}


class ScenarioParams(BaseModel):
    """One episode's scenario. Defaults: the paper's sudden 8x5 m obstacle at 15 m, 12.5 m/s."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: ScenarioKind = "sudden_obstacle"
    obstacle_a_m: float = Field(8.0, gt=0.0, le=50.0, description="semi-axis along the road")
    obstacle_b_m: float = Field(5.0, gt=0.0, le=20.0, description="semi-axis across the road")
    obstacle_y_m: float = Field(0.0, ge=-20.0, le=20.0, description="lateral offset of the obstacle centre from the lane")
    gap_m: float = Field(15.0, gt=0.0, le=200.0, description="obstacle edge ahead of the CG at the event")
    v0_mps: float = Field(12.5, ge=0.0, le=40.0, description="initial and original (cruise) speed")
    pre_event_s: float = Field(1.0, ge=0.0, le=30.0, description="straight cruising before the event")
    mu: float = Field(0.85, ge=0.1, le=1.2, description="tire-road friction of the episode (Table II: 0.75-0.9)")
    lead_decel_mps2: float = Field(8.0, gt=0.0, le=12.0, description="lead_braking: full deceleration")
    lead_jerk_mps3: float = Field(40.0, gt=0.0, le=1000.0, description="lead_braking: rise rate of the deceleration")


def sudden_obstacle(size: str = "8x5", **overrides: float) -> ScenarioParams:
    """Scenario (a) with one of OBSTACLE_SIZES_M."""
    if size not in OBSTACLE_SIZES_M:
        raise ValueError(f"size must be one of {sorted(OBSTACLE_SIZES_M)}, got {size!r}")
    a, b = OBSTACLE_SIZES_M[size]
    return ScenarioParams(**{"kind": "sudden_obstacle", "obstacle_a_m": a, "obstacle_b_m": b, **overrides})


def lead_braking(**overrides: float) -> ScenarioParams:
    """Scenario (b). Default envelope 5 x 2.5 m: two 4.8 x 1.9 m cars touch when their centres
    are 4.8 m apart lengthwise or 1.9 m across; the CG-point envelope adds 0.6 m lateral margin."""
    return ScenarioParams(**{"kind": "lead_braking", "obstacle_a_m": 5.0, "obstacle_b_m": 2.5, **overrides})


class ScenarioBatch:
    """B scenarios of one kind as arrays: initial states, obstacle poses over time, events."""

    def __init__(self, scenarios: ScenarioParams | Sequence[ScenarioParams], batch: int) -> None:
        slist = [scenarios] if isinstance(scenarios, ScenarioParams) else list(scenarios)
        if not slist or not all(isinstance(s, ScenarioParams) for s in slist):
            raise ValueError("scenarios must be a ScenarioParams or a non-empty sequence of them")
        if len(slist) not in (1, batch):
            raise ValueError(f"scenarios has {len(slist)} entries for a batch of {batch}")
        kinds = {s.kind for s in slist}
        if len(kinds) != 1:
            raise ValueError(f"one batch runs one scenario kind, got {sorted(kinds)}")
        self.kind: ScenarioKind = kinds.pop()
        self.batch = batch
        self.params = slist

        def col(name: str) -> F64:
            return np.broadcast_to(np.array([getattr(s, name) for s in slist], dtype=np.float64), (batch,)).copy()

        self.a_m, self.b_m, self.mu = col("obstacle_a_m"), col("obstacle_b_m"), col("mu")
        self.v0_mps, self.gap_m, self.t_event_s = col("v0_mps"), col("gap_m"), col("pre_event_s")
        self._decel, self._jerk = col("lead_decel_mps2"), col("lead_jerk_mps3")
        # Obstacle centre at t = 0. The sudden obstacle is where its edge is gap_m ahead after
        # pre_event_s at v0; the lead vehicle is gap_m ahead from the start.
        lead_dist = self.gap_m + self.a_m
        if self.kind == "sudden_obstacle":
            lead_dist = lead_dist + self.v0_mps * self.t_event_s
        self._xy0 = np.stack([lead_dist, col("obstacle_y_m")], axis=-1)
        self._yaw = np.zeros(batch)

    def initial_state(self) -> F64:
        x0 = np.zeros((self.batch, 6))
        x0[:, 3] = self.v0_mps
        return x0

    def obstacle(self, t_s: float) -> Obstacle:
        xy = self._xy0.copy()
        if self.kind == "lead_braking":
            xy[:, 0] += self.lead_travel_m(t_s)
            return Obstacle(xy, self._yaw, self.a_m, self.b_m, self.lead_speed_mps(t_s))
        return Obstacle(xy, self._yaw, self.a_m, self.b_m, np.zeros(self.batch))

    def event(self, t_s: float, x: F64, obstacle: Obstacle) -> NDArray[np.bool_]:
        """Whether the event condition holds now (the caller latches it)."""
        if self.kind == "sudden_obstacle":
            edge_ahead = obstacle.xy_m[:, 0] - obstacle.a_m - x[:, 0]
            return edge_ahead <= self.gap_m
        return np.full(self.batch, t_s >= self.t_event_s)

    def lead_speed_mps(self, t_s: float) -> F64:
        """The lead vehicle's speed: the time derivative of lead_travel_m."""
        v0, j, d = self.v0_mps, self._jerk, self._decel
        tau = np.maximum(t_s - self.t_event_s, 0.0)
        t_ramp = d / j
        v_ramp = v0 - 0.5 * j * np.minimum(tau, t_ramp) ** 2
        v = np.where(tau <= t_ramp, v_ramp, v_ramp - d * (tau - t_ramp))
        return np.maximum(v, 0.0)

    def lead_travel_m(self, t_s: float) -> F64:
        """Distance the lead vehicle has covered since t = 0: v0 until the event, then a
        deceleration that rises linearly to its full value, until it stands."""
        v0, j, d = self.v0_mps, self._jerk, self._decel
        tau = np.maximum(t_s - self.t_event_s, 0.0)
        cruise = v0 * np.minimum(t_s, self.t_event_s)
        t_ramp = d / j
        v_ramp_end = v0 - 0.5 * j * t_ramp**2
        stops_in_ramp = v_ramp_end <= 0.0
        t_stop = np.where(stops_in_ramp, np.sqrt(2.0 * v0 / j), t_ramp + np.maximum(v_ramp_end, 0.0) / d)
        tau = np.minimum(tau, t_stop)
        in_ramp = tau <= t_ramp
        ramp = v0 * tau - j * tau**3 / 6.0
        s_ramp_end = v0 * t_ramp - j * t_ramp**3 / 6.0
        after = tau - t_ramp
        full = s_ramp_end + v_ramp_end * after - 0.5 * d * after**2
        return cruise + np.where(in_ramp, ramp, full)
