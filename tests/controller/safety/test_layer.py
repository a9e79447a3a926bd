"""The whole safety layer tick by tick: no jump, faults, shield, gate rejection, and random abuse."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.safety import (
    CommandShaper,
    Envelope,
    FaultFlags,
    Mode,
    ModeConfig,
    SafetyConfig,
    SafetyLayer,
    SafetyOutput,
    ShieldParams,
    SteerLimitsConfig,
)

N = 4  # recovery_ticks
PERIOD_S = 0.01
LIMITS = SteerLimitsConfig().build()
STEP = LIMITS.max_rate_radps * PERIOD_S
NO_SHIELD = ShieldParams(enabled=False, q_margin=0.0, q_tie=0.0, grid_points=3)
SHIELD = ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=41)


def bound_rad(vx: float) -> float:
    """Turning-circle form of the lateral limit, computed here: L / R + K_us a with R = v^2 / a."""
    v = max(abs(vx), LIMITS.min_speed_for_lat_limit_mps)
    a = LIMITS.max_lat_accel_mps2
    return min(LIMITS.max_angle_rad, LIMITS.wheelbase_m * a / v**2 + LIMITS.understeer_gradient_radpmps2 * a)


def make_layer(shield: ShieldParams = NO_SHIELD, shaper: CommandShaper | None = None) -> SafetyLayer:
    return SafetyLayer(Envelope(LIMITS, PERIOD_S), ModeConfig(recovery_ticks=N).build(), shield, shaper=shaper)


class Car:
    """Steer-by-wire stand-in: the wheel follows an active command, else the driver."""

    def __init__(self, layer: SafetyLayer, wheel_rad: float = 0.0, vx_mps: float = 12.5) -> None:
        self.layer = layer
        self.wheel_rad = wheel_rad
        self.vx_mps = vx_mps
        self.prev: SafetyOutput | None = None

    def tick(
        self,
        *,
        armed: bool = True,
        intervene: bool = True,
        driver_rad: float | None = None,
        target_rad: float = -0.15,
        faults: FaultFlags = FaultFlags.NONE,
        q_h=None,
    ) -> SafetyOutput:
        out = self.layer.update(
            armed=armed,
            intervene=intervene,
            faults=faults,
            measured_angle_rad=self.wheel_rad,
            vx_mps=self.vx_mps,
            target_angle_rad=target_rad,
            q_h=q_h,
        )
        if out.active:  # never a jump: from the last active command, or from the wheel
            ref = self.prev.command_angle_rad if self.prev is not None and self.prev.active else self.wheel_rad
            assert abs(out.command_angle_rad - ref) <= STEP + 1e-9
            assert abs(out.command_angle_rad) <= bound_rad(self.vx_mps) + 1e-9
            self.wheel_rad = out.command_angle_rad
        else:
            assert out.command_angle_rad == self.wheel_rad
            if driver_rad is not None:
                self.wheel_rad = driver_rad
        self.prev = out
        return out

    def run(self, ticks: int, **kw) -> list[SafetyOutput]:
        return [self.tick(**kw) for _ in range(ticks)]


def test_first_command_starts_from_the_measured_angle() -> None:
    car = Car(make_layer(), wheel_rad=0.12)
    outs = car.run(N + 30, target_rad=-0.15)
    first = next(o for o in outs if o.active)
    assert first.command_angle_rad == pytest.approx(0.12 - STEP)
    assert outs[-1].command_angle_rad == pytest.approx(0.12 - 31 * STEP)


def test_no_jump_at_re_arming() -> None:
    car = Car(make_layer())
    car.run(N + 10, target_rad=-0.15)
    assert car.wheel_rad == pytest.approx(-11 * STEP)
    car.tick(armed=False, driver_rad=0.09)  # the driver takes the wheel to 0.09 while disarmed
    car.run(5, armed=False)
    outs = car.run(2, armed=True, target_rad=-0.15)
    assert outs[0].mode is Mode.ACTIVE  # healthy all along, so no recovery wait
    assert outs[0].command_angle_rad == pytest.approx(0.09 - STEP)  # from the wheel, not from -0.088


def test_no_jump_after_a_restart() -> None:
    car = Car(make_layer(), wheel_rad=0.0)
    car.run(N + 20, target_rad=0.15)
    wheel = car.wheel_rad
    restarted = Car(make_layer(), wheel_rad=wheel)  # a fresh service process, the wheel where it was
    outs = restarted.run(N, target_rad=-0.15)
    assert [o.mode for o in outs] == [Mode.OFF] * (N - 1) + [Mode.ACTIVE]
    assert outs[-1].command_angle_rad == pytest.approx(wheel - STEP)


@pytest.mark.parametrize(
    "fault", [FaultFlags.INPUT_TIMEOUT, FaultFlags.INPUT_INVALID, FaultFlags.DEADLINE_OVERRUN, FaultFlags.SEND_ERROR]
)
def test_a_service_fault_drops_the_command_at_once(fault: FaultFlags) -> None:
    car = Car(make_layer())
    assert car.run(N + 3)[-1].active
    out = car.tick(faults=fault)
    assert out.mode is Mode.FAULT and not out.active and out.faults == fault
    outs = car.run(N)
    assert [o.active for o in outs] == [False] * (N - 1) + [True]
    # back from the wheel, which stayed where the driver left it
    assert outs[-1].command_angle_rad == pytest.approx(outs[-2].command_angle_rad - STEP)


def test_nonfinite_target_is_a_fault() -> None:
    car = Car(make_layer())
    car.run(N + 3)
    for bad in (math.nan, math.inf, -math.inf):
        out = car.tick(target_rad=bad)
        assert out.mode is Mode.FAULT and not out.active
        assert out.faults & FaultFlags.NONFINITE_OUTPUT


def test_speed_jump_is_rejected_and_shaping_restarts_from_the_wheel() -> None:
    shaper = CommandShaper(Envelope(LIMITS, PERIOD_S))
    car = Car(make_layer(shaper=shaper), vx_mps=7.0)
    car.run(N + 70, target_rad=0.5)
    assert car.wheel_rad == pytest.approx(bound_rad(7.0))  # sitting on the lateral bound
    car.vx_mps = 20.0  # a corrupt speed: the bound falls from 0.485 to 0.084 rad in one tick
    out = car.tick(target_rad=0.5, driver_rad=0.1)
    assert out.mode is Mode.FAULT and not out.active and out.faults == FaultFlags.ENVELOPE_REJECT
    assert shaper.last_rad == pytest.approx(bound_rad(7.0))  # reset to the measured angle of that tick
    car.vx_mps = 12.5
    outs = car.run(N, target_rad=0.5)
    assert outs[-1].active and outs[-1].command_angle_rad == pytest.approx(0.1 + STEP)


@pytest.mark.parametrize(
    ("vx", "bit"),
    [(41.0, FaultFlags.ENVELOPE_REJECT), (-1e9, FaultFlags.ENVELOPE_REJECT), (math.nan, FaultFlags.INPUT_INVALID)],
)
def test_inadmissible_speed_while_active_drops_the_command(vx: float, bit: FaultFlags) -> None:
    car = Car(make_layer())
    car.run(N + 2)
    car.vx_mps = vx
    out = car.tick()
    assert out.mode is Mode.FAULT and out.faults == bit and not out.active


def test_nonfinite_measured_angle_while_active_drops_the_command() -> None:
    car = Car(make_layer())
    car.run(N + 2)
    out = car.layer.update(
        armed=True,
        intervene=True,
        faults=FaultFlags.NONE,
        measured_angle_rad=math.inf,
        vx_mps=12.5,
        target_angle_rad=0.0,
    )
    assert out.mode is Mode.FAULT and out.faults == FaultFlags.INPUT_INVALID
    assert not out.active and out.command_angle_rad == 0.0


class OvershootingShaper(CommandShaper):
    """A broken shaper: one rate step further than allowed. The gate must catch it."""

    def step(self, target_angle_rad: float, vx_mps: float, driver_angle_rad: float | None = None) -> float | None:
        command = super().step(target_angle_rad, vx_mps, driver_angle_rad)
        return None if command is None else command - STEP


def test_gate_rejects_what_a_broken_shaper_produces() -> None:
    layer = make_layer(shaper=OvershootingShaper(Envelope(LIMITS, PERIOD_S)))
    outs = [
        layer.update(
            armed=True,
            intervene=True,
            faults=FaultFlags.NONE,
            measured_angle_rad=0.02,
            vx_mps=12.5,
            target_angle_rad=-0.15,
        )
        for _ in range(N)
    ]
    assert outs[-1].mode is Mode.FAULT and outs[-1].faults == FaultFlags.ENVELOPE_REJECT
    assert not outs[-1].active and outs[-1].command_angle_rad == 0.02  # inactive frame carries the wheel angle


def test_engagement_waits_for_the_wheel_inside_the_envelope() -> None:
    car = Car(make_layer(), wheel_rad=0.3)  # the driver steers beyond the 12.5 m/s bound (0.17 rad)
    outs = car.run(N + 2, target_rad=0.1)
    assert outs[-1].mode is Mode.STANDBY and outs[-1].faults == FaultFlags.ENGAGE_BLOCKED and not outs[-1].active
    car.tick(driver_rad=0.16)
    out = car.tick(target_rad=0.1)
    assert out.mode is Mode.ACTIVE and out.command_angle_rad == pytest.approx(0.16 - STEP)


def _bowl(center_rad: float):
    def q_h(angles):
        return (angles - center_rad) ** 2 - 1e-4

    return q_h


def test_shield_redirects_an_unsafe_blend_and_says_so() -> None:
    car = Car(make_layer(SHIELD))
    calls = []

    def q_h(angles):
        calls.append(len(angles))
        return _bowl(0.1)(angles)

    car.run(N - 1, q_h=q_h, intervene=False)
    assert calls == []  # no Q_h call outside ACTIVE
    outs = car.run(10, q_h=q_h, target_rad=-0.15)
    assert len(calls) == 10 and set(calls) == {42}  # one batched call per ACTIVE tick
    assert all(o.faults == FaultFlags.SHIELD_ACTIVE for o in outs)
    assert outs[-1].target_angle_rad == pytest.approx(0.1, abs=0.5 * 2 * bound_rad(12.5) / 40)
    assert outs[-1].command_angle_rad == pytest.approx(10 * STEP)  # toward the shield's target at the rate limit
    out = car.tick(q_h=_bowl(-0.15), target_rad=-0.15)  # now the blend itself is safe
    assert out.faults == FaultFlags.NONE and out.target_angle_rad == -0.15


def test_shield_errors_are_faults() -> None:
    car = Car(make_layer(SHIELD))
    car.run(N + 2, q_h=_bowl(-0.15))
    out = car.tick(q_h=lambda a: np.full(a.shape, np.nan))
    assert out.mode is Mode.FAULT and out.faults == FaultFlags.MODEL_ERROR and not out.active
    car.run(N, q_h=_bowl(-0.15))

    def raising(angles):
        raise RuntimeError("onnxruntime failed")

    out = car.tick(q_h=raising)
    assert out.mode is Mode.FAULT and out.faults == FaultFlags.MODEL_ERROR
    car.run(N, q_h=_bowl(-0.15))
    out = car.tick(q_h=None)
    assert out.mode is Mode.FAULT and out.faults == FaultFlags.CONFIG


def test_from_config() -> None:
    cfg = SafetyConfig.model_validate({"modes": {"recovery_ticks": 2}, "shield": {"grid_points": 11}})
    layer = SafetyLayer.from_config(cfg, PERIOD_S)
    assert layer.shield_batch_size == 12 and layer.envelope.max_step_rad == pytest.approx(0.008)
    assert SafetyLayer.from_config(SafetyConfig(shield={"enabled": False}), PERIOD_S).shield_batch_size is None


ANY_FLOAT = st.one_of(
    st.floats(-0.6, 0.6), st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1e300, -1e300])
)
SPEED = st.one_of(st.floats(0.0, 45.0), st.floats(allow_nan=True, allow_infinity=True))
SERVICE_FAULTS = st.sampled_from([FaultFlags.NONE] * 8 + [FaultFlags.INPUT_TIMEOUT, FaultFlags.MODEL_ERROR])


def _q_kinds():
    def raising(angles):
        raise ValueError("boom")

    return st.sampled_from([None, _bowl(0.05), _bowl(-0.3), raising, lambda a: np.full(a.shape, np.nan)])


TICKS = st.lists(
    st.tuples(st.booleans(), st.booleans(), SERVICE_FAULTS, ANY_FLOAT, SPEED, ANY_FLOAT, _q_kinds()),
    max_size=120,
)


@settings(max_examples=150)
@given(shield_on=st.booleans(), ticks=TICKS)
def test_random_ticks_never_raise_and_never_leave_the_envelope(shield_on: bool, ticks) -> None:
    layer = make_layer(SHIELD if shield_on else NO_SHIELD)
    prev_active: float | None = None
    # Ticks since the last fault the service reported; the layer's own faults (shield, gate)
    # also restart its count, so this is an upper bound, and >= N a necessary condition.
    healthy_run = 0
    for armed, intervene, faults, measured, vx, target, q_h in ticks:
        out = layer.update(
            armed=armed,
            intervene=intervene,
            faults=faults,
            measured_angle_rad=measured,
            vx_mps=vx,
            target_angle_rad=target,
            q_h=q_h,
        )
        assert math.isfinite(out.command_angle_rad)
        assert out.active is (out.mode is Mode.ACTIVE)
        assert out.faults & faults == faults  # what the service reported is never hidden
        tick_fault = bool(faults) or not all(map(math.isfinite, (target, measured, vx)))
        healthy_run = 0 if tick_fault else healthy_run + 1
        if tick_fault:
            assert out.mode is Mode.FAULT
        if out.active:
            # blending, or handing back after an active tick (never a hand-back without one)
            assert armed and (intervene or prev_active is not None) and healthy_run >= N
            assert bool(out.faults & FaultFlags.HANDBACK) is (not intervene)
            ref = prev_active if prev_active is not None else measured
            assert abs(out.command_angle_rad - ref) <= STEP + 1e-9
            assert math.isfinite(vx) and abs(vx) <= LIMITS.max_speed_mps
            assert abs(out.command_angle_rad) <= bound_rad(vx) + 1e-9
            prev_active = out.command_angle_rad
        else:
            assert out.command_angle_rad == (measured if math.isfinite(measured) else 0.0)
            prev_active = None
