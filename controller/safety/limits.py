"""The steering envelope: every front-wheel angle command the controller may send.

Three limits, each with units: a fixed maximum angle, a maximum rate (turned into a
maximum step per tick of the fixed-rate loop), and a maximum lateral acceleration,
turned into a speed-dependent angle limit with the steady-state bicycle model

    a_y = v^2 * delta / (L + K_us * v^2)   <=>   delta = a_y * (L / v^2 + K_us)

(L wheelbase, K_us understeer gradient in rad per m/s^2). The shaper uses the angle
form, the gate the acceleration form, so one formula checks the other.
The defaults and their reasoning are in docs/safety.md.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

from pydantic import BaseModel, ConfigDict, Field, model_validator

# Allowance for floating-point rounding only (a nanoradian): a command that the shaper
# put exactly on a limit must pass the gate.
ANGLE_TOL_RAD = 1e-9
LAT_ACCEL_RTOL = 1e-9


class SteerLimitsConfig(BaseModel):
    """Envelope limits (front-wheel angle, SI). Upper bounds catch unit mistakes (degrees for radians)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    max_angle_rad: float = Field(0.5, gt=0.0, le=1.0, allow_inf_nan=False, description="|command| limit")
    max_rate_radps: float = Field(0.8, gt=0.0, le=5.0, allow_inf_nan=False, description="|d command / dt| limit")
    max_lat_accel_mps2: float = Field(
        8.0, gt=0.0, le=15.0, allow_inf_nan=False, description="steady-state lateral acceleration limit"
    )
    wheelbase_m: float = Field(2.8, ge=1.5, le=5.0, allow_inf_nan=False)
    understeer_gradient_radpmps2: float = Field(
        0.0035, ge=0.0, le=0.05, allow_inf_nan=False, description="K_us, rad per m/s^2 of lateral acceleration"
    )
    min_speed_for_lat_limit_mps: float = Field(
        2.0, gt=0.0, allow_inf_nan=False, description="below this speed the lateral limit is held at its value here"
    )
    max_speed_mps: float = Field(
        40.0, gt=0.0, le=100.0, allow_inf_nan=False, description="above this |vx| no command is admissible"
    )

    @model_validator(mode="after")
    def _speeds_ordered(self) -> SteerLimitsConfig:
        if self.min_speed_for_lat_limit_mps >= self.max_speed_mps:
            raise ValueError(
                f"min_speed_for_lat_limit_mps ({self.min_speed_for_lat_limit_mps}) must be below "
                f"max_speed_mps ({self.max_speed_mps})"
            )
        return self

    def build(self) -> SteerLimits:
        return SteerLimits(**self.model_dump())


@dataclasses.dataclass(frozen=True, slots=True)
class SteerLimits:
    """Validated envelope limits; build from SteerLimitsConfig (which holds the defaults)."""

    max_angle_rad: float
    max_rate_radps: float
    max_lat_accel_mps2: float
    wheelbase_m: float
    understeer_gradient_radpmps2: float
    min_speed_for_lat_limit_mps: float
    max_speed_mps: float

    def __post_init__(self) -> None:
        # One set of constraints: the config model's. Raises ValidationError naming the field.
        SteerLimitsConfig.model_validate(dataclasses.asdict(self))


def _lat_speed_mps(limits: SteerLimits, vx_mps: float) -> float:
    return max(abs(vx_mps), limits.min_speed_for_lat_limit_mps)


def lat_accel_angle_limit_rad(limits: SteerLimits, vx_mps: float) -> float:
    """Largest |front-wheel angle| whose steady-state lateral acceleration is within the limit (finite vx)."""
    v = _lat_speed_mps(limits, vx_mps)
    return limits.max_lat_accel_mps2 * (limits.wheelbase_m / (v * v) + limits.understeer_gradient_radpmps2)


def steady_state_lat_accel_mps2(limits: SteerLimits, delta_f_rad: float, vx_mps: float) -> float:
    """|a_y| of the steady-state bicycle model at front-wheel angle delta_f (finite vx, |vx| <= max_speed)."""
    v2 = _lat_speed_mps(limits, vx_mps) ** 2
    return v2 * abs(delta_f_rad) / (limits.wheelbase_m + limits.understeer_gradient_radpmps2 * v2)


class CommandInterval(NamedTuple):
    """Admissible commands lo_rad <= command <= hi_rad (front-wheel angle)."""

    lo_rad: float
    hi_rad: float


@dataclasses.dataclass(frozen=True, slots=True)
class Envelope:
    """The limits at the loop period: what one tick may command."""

    limits: SteerLimits
    period_s: float
    max_step_rad: float = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.period_s, (int, float)) and 0.0 < self.period_s <= 0.1):
            raise ValueError(f"period_s must be in (0, 0.1] s, got {self.period_s!r}")
        object.__setattr__(self, "max_step_rad", self.limits.max_rate_radps * self.period_s)

    def angle_bound_rad(self, vx_mps: float) -> float | None:
        """Largest admissible |command| at this speed; None when no command is admissible (vx NaN or too fast)."""
        if not abs(vx_mps) <= self.limits.max_speed_mps:  # also False for NaN
            return None
        return min(self.limits.max_angle_rad, lat_accel_angle_limit_rad(self.limits, vx_mps))

    def command_interval_rad(self, vx_mps: float, driver_angle_rad: float | None,
                             last_rad: float | None = None) -> CommandInterval | None:
        """The admissible interval of an engaged command; None when no command is admissible.

        One-sided machine-share rule: from (-bound, +bound), the envelope's bound at this speed, only
        the side the driver steers to widens, and only to his own angle (capped at max_angle_rad):
        driver > bound: hi = min(driver, max); driver < -bound: lo = max(driver, -max). The lateral
        limit bounds what the machine adds; the driver's own steering is his (without the controller
        the steer-by-wire follows it unlimited). The machine never goes past the lateral bound on the
        side against him. The way back: a command left outside by a driver who unwound faster than
        the rate limit comes back one rate step a tick on the side where it is: last - step > hi:
        hi = min(last - step, max); last + step < lo: lo = max(last + step, -max) (only with a
        driver angle). A NaN driver angle widens nothing."""
        bound = self.angle_bound_rad(vx_mps)
        if bound is None:
            return None
        lo, hi = -bound, bound
        max_angle = self.limits.max_angle_rad
        if driver_angle_rad is None:
            return CommandInterval(lo, hi)
        if driver_angle_rad > hi:  # NaN: False
            hi = min(driver_angle_rad, max_angle)
        if driver_angle_rad < lo:
            lo = max(driver_angle_rad, -max_angle)
        if last_rad is not None:
            if last_rad - self.max_step_rad > hi:
                hi = min(last_rad - self.max_step_rad, max_angle)
            if last_rad + self.max_step_rad < lo:
                lo = max(last_rad + self.max_step_rad, -max_angle)
        return CommandInterval(lo, hi)

    def admits_angle(self, angle_rad: float, vx_mps: float) -> bool:
        """The angle lies inside the envelope at this speed (rate not considered)."""
        bound = self.angle_bound_rad(vx_mps)
        return bound is not None and abs(angle_rad) <= bound
