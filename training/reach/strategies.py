"""Scripted avoidance manoeuvres for dataset generation, batched over episodes.

Every scripted strategy is one parametric profile with per-episode parameters:
steering goes to `steer_dir * steer_amp_rad` at `steer_onset_s`, holds that target for
`steer_hold_s`, counter-steers to `-counter_ratio * steer_amp_rad` for `counter_hold_s`, then
returns to straight; the wheel angle follows its target at `steer_rate_radps` (a driver's or
actuator's rate limit). Braking builds up to `brake_torque_nm` (negative) from `brake_onset_s`
at `brake_rate_nmps`. "nothing" leaves both at zero, "swerve" steers only, "brake" brakes only,
"brake_steer" does both with independent onsets.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

SCRIPTED: tuple[str, ...] = ("nothing", "swerve", "brake", "brake_steer")

Range = tuple[float, float]


def check_ranges(model: BaseModel) -> None:
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, tuple) and len(value) == 2 and not value[0] <= value[1]:
            raise ValueError(f"{name}: lower bound {value[0]} exceeds upper bound {value[1]}")


class ScriptedRanges(BaseModel):
    """Uniform sampling ranges of the scripted manoeuvre parameters."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    steer_onset_s: Range = (0.0, 1.8)
    steer_rate_radps: Range = Field((0.2, 1.2), description="front-wheel angle rate")
    steer_amp_rad: Range = Field((0.02, 0.20), description="front-wheel angle of the swerve")
    steer_hold_s: Range = (0.3, 2.0)
    counter_ratio: Range = Field((0.0, 1.2), description="counter-steer amplitude / swerve amplitude")
    counter_hold_s: Range = (0.2, 1.5)
    brake_onset_s: Range = (0.0, 1.8)
    brake_fraction: Range = Field((0.3, 0.95), description="brake torque / (m g r_wheel); 0.95 stays inside the DBC torque range")
    brake_build_s: Range = Field((0.1, 0.4), description="time for the brake torque to build up")

    @model_validator(mode="after")
    def _ordered(self) -> ScriptedRanges:
        check_ranges(self)
        if self.steer_rate_radps[0] <= 0.0 or self.brake_build_s[0] <= 0.0:
            raise ValueError("steer_rate_radps and brake_build_s must be > 0")
        return self


@dataclass(frozen=True)
class ScriptedPlan:
    """Per-episode manoeuvre parameters, arrays of shape [E]."""

    steer_dir: NDArray[np.float64]  # +1 left, -1 right, 0 no steering
    steer_onset_s: NDArray[np.float64]
    steer_rate_radps: NDArray[np.float64]
    steer_amp_rad: NDArray[np.float64]
    steer_hold_s: NDArray[np.float64]
    counter_ratio: NDArray[np.float64]
    counter_hold_s: NDArray[np.float64]
    brake_onset_s: NDArray[np.float64]  # inf: never brakes
    brake_torque_nm: NDArray[np.float64]  # <= 0
    brake_rate_nmps: NDArray[np.float64]  # > 0

    def take(self, index: NDArray[np.int64]) -> ScriptedPlan:
        return ScriptedPlan(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


def sample_plan(
    rng: np.random.Generator, kind: NDArray[np.str_], ranges: ScriptedRanges, full_brake_torque_nm: float
) -> ScriptedPlan:
    """Draw parameters for episodes of the given scripted kinds (values of SCRIPTED)."""
    n = len(kind)
    unknown = set(np.unique(kind)) - set(SCRIPTED)
    if unknown:
        raise ValueError(f"unknown scripted strategies {sorted(unknown)}; known: {SCRIPTED}")

    def u(r: Range) -> NDArray[np.float64]:
        return rng.uniform(r[0], r[1], size=n)

    steers = np.isin(kind, ("swerve", "brake_steer"))
    brakes = np.isin(kind, ("brake", "brake_steer"))
    side = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    onset, rate, amp, hold = u(ranges.steer_onset_s), u(ranges.steer_rate_radps), u(ranges.steer_amp_rad), u(
        ranges.steer_hold_s
    )
    counter, counter_hold = u(ranges.counter_ratio), u(ranges.counter_hold_s)
    b_onset, b_frac, b_build = u(ranges.brake_onset_s), u(ranges.brake_fraction), u(ranges.brake_build_s)
    torque = -b_frac * full_brake_torque_nm
    return ScriptedPlan(
        steer_dir=np.where(steers, side, 0.0),
        steer_onset_s=onset,
        steer_rate_radps=rate,
        steer_amp_rad=amp,
        steer_hold_s=hold,
        counter_ratio=counter,
        counter_hold_s=counter_hold,
        brake_onset_s=np.where(brakes, b_onset, np.inf),
        brake_torque_nm=np.where(brakes, torque, 0.0),
        brake_rate_nmps=-torque / b_build,
    )


class ScriptedDriver:
    """Steps a batch of scripted plans: `action(t_s, dt_s) -> u[E, 2]` (held over [t, t + dt))."""

    def __init__(self, plan: ScriptedPlan):
        self.plan = plan
        n = len(plan.steer_dir)
        self.delta_rad = np.zeros(n)
        self.torque_nm = np.zeros(n)

    def targets(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p = self.plan
        t1 = p.steer_onset_s + p.steer_hold_s
        t2 = t1 + p.counter_hold_s
        swerve = (t_s >= p.steer_onset_s) & (t_s < t1)
        counter = (t_s >= t1) & (t_s < t2)
        delta = p.steer_dir * p.steer_amp_rad * np.where(swerve, 1.0, np.where(counter, -p.counter_ratio, 0.0))
        torque = np.where(t_s >= p.brake_onset_s, p.brake_torque_nm, 0.0)
        return delta, torque

    def action(self, t_s: float, dt_s: float) -> NDArray[np.float64]:
        delta_target, torque_target = self.targets(t_s)
        p = self.plan
        step_d = p.steer_rate_radps * dt_s
        self.delta_rad = self.delta_rad + np.clip(delta_target - self.delta_rad, -step_d, step_d)
        step_t = p.brake_rate_nmps * dt_s
        self.torque_nm = self.torque_nm + np.clip(torque_target - self.torque_nm, -step_t, step_t)
        return np.stack([self.delta_rad, self.torque_nm], axis=-1)
