"""The hand-back, rule by rule, on several sets of limits: when the intervention ends the
command returns to the driver's angle at the rate limit and goes inactive once it is within
the tolerance (or after the time limit); a fault or disarming lets go at once."""

from __future__ import annotations

import abc
import math

import numpy as np
import pytest

from controller.safety import (
    Envelope,
    FaultFlags,
    Mode,
    ModeConfig,
    ModeParams,
    SafetyLayer,
    SafetyOutput,
    ShieldParams,
    SteerLimits,
    SteerLimitsConfig,
)

N = 3  # recovery_ticks
NO_SHIELD = ShieldParams(enabled=False, q_margin=0.0, q_tie=0.0, grid_points=3)


class Car:
    """Steer-by-wire stand-in: the wheel follows an active command, else the driver's angle."""

    def __init__(self, layer: SafetyLayer, vx_mps: float) -> None:
        self.layer, self.vx_mps = layer, vx_mps
        self.wheel_rad = 0.0
        self.outs: list[SafetyOutput] = []

    def tick(self, *, intervene: bool, target_rad: float, driver_rad: float, armed: bool = True,
             faults: FaultFlags = FaultFlags.NONE, measured_rad: float | None = None) -> SafetyOutput:  # fmt: skip
        """target_rad: the blend while intervening; without intervention the service sends the driver's angle."""
        out = self.layer.update(
            armed=armed, intervene=intervene, faults=faults,
            measured_angle_rad=self.wheel_rad if measured_rad is None else measured_rad, vx_mps=self.vx_mps,
            target_angle_rad=target_rad if intervene else driver_rad,
        )  # fmt: skip
        self.wheel_rad = out.command_angle_rad if out.active else driver_rad
        self.outs.append(out)
        return out

    def handback(self, driver_rad: float, ticks: int, **kw) -> list[SafetyOutput]:
        return [self.tick(intervene=False, target_rad=math.nan, driver_rad=driver_rad, **kw) for _ in range(ticks)]


class HandbackContract(abc.ABC):
    """Each case fills in the limits, the mode config and the loop period; every rule runs on each."""

    period_s = 0.01
    vx_mps = 12.5

    @abc.abstractmethod
    def limits(self) -> SteerLimits: ...

    @abc.abstractmethod
    def modes(self) -> ModeParams: ...

    @property
    def step(self) -> float:
        return self.limits().max_rate_radps * self.period_s

    def bound(self) -> float:
        """Front-wheel angle that corners at exactly the lateral limit, computed here: L / R + K_us a."""
        lim = self.limits()
        v, a = max(self.vx_mps, lim.min_speed_for_lat_limit_mps), lim.max_lat_accel_mps2
        return min(lim.max_angle_rad, lim.wheelbase_m * a / v**2 + lim.understeer_gradient_radpmps2 * a)

    def engaged(self, blend_rad: float, driver_rad: float, ticks: int = 30) -> Car:
        """ACTIVE for `ticks` ticks, the command moving from straight ahead toward blend_rad."""
        car = Car(SafetyLayer(Envelope(self.limits(), self.period_s), self.modes(), NO_SHIELD), self.vx_mps)
        for _ in range(N - 1 + ticks):
            car.tick(intervene=True, target_rad=blend_rad, driver_rad=driver_rad)
        assert car.outs[-1].mode is Mode.ACTIVE and car.outs[-1].faults == FaultFlags.NONE
        return car

    def test_ramps_to_the_driver_at_the_rate_limit_and_releases_within_the_tolerance(self) -> None:
        tol = self.modes().handback_tolerance_rad
        car = self.engaged(blend_rad=0.8 * self.bound(), driver_rad=0.0)
        c0 = car.outs[-1].command_angle_rad
        gap = min(1.5 * self.bound(), 0.5 * self.modes().handback_max_ticks * self.step)  # inside the time limit
        driver = c0 - gap
        assert -self.bound() < driver
        expected = math.ceil((gap - tol) / self.step - 1e-9)  # ticks until the gap is within the tolerance
        assert 3 <= expected < self.modes().handback_max_ticks
        outs = car.handback(driver, expected + 3)
        handing = outs[:expected]
        assert all(o.mode is Mode.ACTIVE and o.active and o.faults == FaultFlags.HANDBACK for o in handing)
        commands = np.array([c0] + [o.command_angle_rad for o in handing])
        np.testing.assert_allclose(np.diff(commands), -self.step, rtol=0, atol=1e-12)  # at the rate limit, toward u_d
        release = outs[expected]
        assert release.mode is Mode.STANDBY and not release.active and release.faults == FaultFlags.NONE
        # the step the release leaves: from the last active command to the driver's angle
        assert abs(commands[-1] - driver) <= tol <= self.step + 1e-12
        assert release.command_angle_rad == commands[-1]  # the inactive frame carries the wheel, still there
        assert all(o.mode is Mode.STANDBY for o in outs[expected:])

    def test_releases_at_once_when_the_command_is_already_at_the_driver(self) -> None:
        tol = self.modes().handback_tolerance_rad
        car = self.engaged(blend_rad=0.05, driver_rad=0.05, ticks=100)
        c0 = car.outs[-1].command_angle_rad
        assert c0 == pytest.approx(0.05)
        (out,) = car.handback(c0 + 0.9 * tol, 1)
        assert out.mode is Mode.STANDBY and not out.active and out.faults == FaultFlags.NONE

    def test_ends_after_the_time_limit_when_the_driver_steers_away_faster(self) -> None:
        max_ticks = self.modes().handback_max_ticks
        away = self.modes().handback_tolerance_rad + 2 * self.step
        car = self.engaged(blend_rad=0.0, driver_rad=0.0, ticks=5)
        outs = []
        for k in range(max_ticks + 3):  # a driver sawing at the wheel faster than the rate limit
            outs += car.handback(car.outs[-1].command_angle_rad + (away if k % 2 else -away), 1)
        assert all(o.mode is Mode.ACTIVE and o.faults == FaultFlags.HANDBACK for o in outs[:max_ticks])
        assert outs[max_ticks].mode is Mode.STANDBY and not outs[max_ticks].active

    def test_a_fault_during_the_handback_releases_at_once(self) -> None:
        for fault in ({"faults": FaultFlags.INPUT_TIMEOUT}, {"measured_rad": math.nan}):
            car = self.engaged(blend_rad=0.8 * self.bound(), driver_rad=-0.5 * self.bound())
            assert car.handback(-0.5 * self.bound(), 2)[-1].faults == FaultFlags.HANDBACK
            (out,) = car.handback(-0.5 * self.bound(), 1, **fault)
            assert out.mode is Mode.FAULT and not out.active and not out.faults & FaultFlags.HANDBACK

    def test_disarming_during_the_handback_releases_at_once(self) -> None:
        car = self.engaged(blend_rad=0.8 * self.bound(), driver_rad=-0.5 * self.bound())
        car.handback(-0.5 * self.bound(), 2)
        (out,) = car.handback(-0.5 * self.bound(), 1, armed=False)
        assert out.mode is Mode.OFF and not out.active and out.faults == FaultFlags.NONE

    def test_an_intervention_during_the_handback_resumes_the_blend_without_a_jump(self) -> None:
        blend, driver = 0.8 * self.bound(), -0.5 * self.bound()
        car = self.engaged(blend_rad=blend, driver_rad=driver)
        last = car.handback(driver, 3)[-1].command_angle_rad
        out = car.tick(intervene=True, target_rad=blend, driver_rad=driver)
        assert out.mode is Mode.ACTIVE and out.faults == FaultFlags.NONE
        assert out.command_angle_rad == pytest.approx(last + self.step)  # from the last command, toward the blend

    def test_a_driver_beyond_the_envelope_is_released_at_the_bound(self) -> None:
        bound = self.bound()
        car = self.engaged(blend_rad=bound - 4.5 * self.step, driver_rad=bound - 4.5 * self.step, ticks=200)
        outs = car.handback(bound + 0.1, 10)  # steering further than the envelope allows at this speed
        handing = [o for o in outs if o.faults & FaultFlags.HANDBACK]
        assert 3 <= len(handing) <= 5 and all(o.command_angle_rad <= bound + 1e-12 for o in handing)
        release = outs[len(handing)]
        assert release.mode is Mode.STANDBY and abs(handing[-1].command_angle_rad - bound) <= self.modes().handback_tolerance_rad

    def test_a_tolerance_above_one_rate_step_is_refused(self) -> None:
        modes = self.modes()
        too_wide = ModeConfig(recovery_ticks=N, handback_tolerance_rad=min(1.5 * self.step, 0.05),
                              handback_max_ticks=modes.handback_max_ticks).build()  # fmt: skip
        with pytest.raises(ValueError, match="handback_tolerance_rad"):
            SafetyLayer(Envelope(self.limits(), self.period_s), too_wide, NO_SHIELD)


class TestDefaults(HandbackContract):
    def limits(self) -> SteerLimits:
        return SteerLimitsConfig().build()

    def modes(self) -> ModeParams:
        return ModeConfig(recovery_ticks=N).build()


class TestCommissioningLimits(HandbackContract):
    """Tight limits for the first track runs, a tolerance below the step and a short time limit."""

    vx_mps = 10.0

    def limits(self) -> SteerLimits:
        return SteerLimitsConfig(max_angle_rad=0.2, max_rate_radps=0.3, max_lat_accel_mps2=3.0).build()

    def modes(self) -> ModeParams:
        return ModeConfig(recovery_ticks=N, handback_tolerance_rad=0.002, handback_max_ticks=20).build()


class TestFastLoop(HandbackContract):
    """A 200 Hz loop: one step is 4 mrad; the time limit in ticks is twice as many for the same time."""

    period_s = 0.005
    vx_mps = 16.0

    def limits(self) -> SteerLimits:
        return SteerLimitsConfig().build()

    def modes(self) -> ModeParams:
        return ModeConfig(recovery_ticks=N, handback_tolerance_rad=0.004, handback_max_ticks=100).build()


def _bowl(center_rad: float):
    return lambda angles: (angles - center_rad) ** 2 - 1e-4


def test_the_shield_still_guards_the_handback() -> None:
    layer = SafetyLayer(Envelope(SteerLimitsConfig().build(), 0.01), ModeConfig(recovery_ticks=N).build(),
                        ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=41))  # fmt: skip
    kw = dict(armed=True, faults=FaultFlags.NONE, measured_angle_rad=0.0, vx_mps=12.5)
    for _ in range(N + 5):
        out = layer.update(intervene=True, target_angle_rad=0.04, q_h=_bowl(0.04), **kw)
    assert out.mode is Mode.ACTIVE and out.faults == FaultFlags.NONE
    # the driver's angle leads into the CARS (Q_h > 0 there): the shield keeps the target safe
    out = layer.update(intervene=False, target_angle_rad=-0.15, q_h=_bowl(0.04), **kw)
    assert out.mode is Mode.ACTIVE and out.faults == FaultFlags.HANDBACK | FaultFlags.SHIELD_ACTIVE
    assert out.target_angle_rad == pytest.approx(0.04, abs=0.01)
