"""Cases the mutation run (tools/mutation.py) showed untested: configuration objects frozen and
strict, the parameter dataclasses validating themselves, the reference of the gates after a
rejection and after an inactive tick, the latched bits after recovery, a hand-back at an
inadmissible speed, the shield's error results, the envelope's own angle test."""

from __future__ import annotations

import math

import pytest
from pydantic import BaseModel, ValidationError

from controller.authority import AuthorityParams
from controller.can import CanCodec
from controller.can.monitor import MonitorConfig
from controller.safety import (
    CarsShield, Envelope, FaultFlags, Mode, ModeConfig, ModeParams, SafetyConfig, SafetyLayer, ShieldConfig,
    ShieldParams, SteerLimitsConfig,
)
from controller.safety.limits import ANGLE_TOL_RAD

Q = CanCodec().spec("REACHSTEER_Command").signals["delta_f_cmd_rad"].scale
ENV = Envelope(SteerLimitsConfig().build(), 0.01)
NO_SHIELD = ShieldParams(enabled=False, q_margin=0.0, q_tie=0.0, grid_points=3)


@pytest.mark.parametrize("cls", [SafetyConfig, SteerLimitsConfig, ModeConfig, ShieldConfig, MonitorConfig, AuthorityParams],
                         ids=lambda c: c.__name__)
def test_configuration_objects_are_frozen(cls: type[BaseModel]) -> None:
    cfg = cls()
    name = next(iter(cls.model_fields))
    with pytest.raises(ValidationError):
        setattr(cfg, name, getattr(cfg, name))


@pytest.mark.parametrize(("cls", "field", "value"), [
    (SteerLimitsConfig, "max_angle_rad", "0.5"), (ModeConfig, "recovery_ticks", 2.0), (ShieldConfig, "enabled", 1),
    (SafetyConfig, "modes", {"recovery_ticks": "3"}),
], ids=["SteerLimitsConfig", "ModeConfig", "ShieldConfig", "SafetyConfig"])
def test_configuration_objects_are_strict(cls: type[BaseModel], field: str, value: object) -> None:
    """No coercion: a string or a float where the field wants a number or an int is a mistake."""
    with pytest.raises(ValidationError):
        cls(**{field: value})


def test_parameter_dataclasses_validate_themselves() -> None:
    with pytest.raises(ValidationError):
        ModeParams(recovery_ticks=0, handback_tolerance_rad=0.008, handback_max_ticks=50)
    with pytest.raises(ValidationError):
        ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=4)


def _layer(recovery_ticks: int = 1) -> SafetyLayer:
    return SafetyLayer(ENV, ModeConfig(recovery_ticks=recovery_ticks).build(), NO_SHIELD, resolution_rad=Q)


def _tick(layer: SafetyLayer, measured: float, target: float = 0.3, vx: float = 12.5, intervene: bool = True):
    return layer.update(armed=True, intervene=intervene, faults=0, measured_angle_rad=measured, vx_mps=vx,
                        target_angle_rad=target)


def _wire(angle: float) -> int:
    return round(angle / Q)


def test_after_a_wire_rejection_the_next_active_tick_starts_from_the_new_measured_angle() -> None:
    """recovery_ticks = 1: ACTIVE again on the next tick, the wheel now elsewhere. Shaping and
    both gates must start from the new measured angle, not from the rejected command."""
    lay = _layer()
    s = _tick(lay, 0.0)
    assert s.active and lay.check_wire(_wire(s.command_angle_rad), 12.5, 0.0)
    s = _tick(lay, 0.0)
    assert s.active and lay.check_wire(_wire(s.command_angle_rad), 12.5, 0.0) is True
    assert lay.check_wire(_wire(s.command_angle_rad) + 81, 12.5, 0.0) is False  # rejected
    s = _tick(lay, 0.1)
    assert s.mode is Mode.ACTIVE and s.active and s.command_angle_rad == pytest.approx(0.108, abs=1e-12)
    assert lay.check_wire(_wire(s.command_angle_rad), 12.5, 0.1)


def test_after_an_inactive_tick_the_wire_gate_starts_from_the_measured_angle() -> None:
    lay = _layer()
    for _ in range(3):
        s = _tick(lay, 0.0)
        assert lay.check_wire(_wire(s.command_angle_rad), 12.5, 0.0)
    assert not lay.update(armed=True, intervene=True, faults=FaultFlags.INPUT_TIMEOUT, measured_angle_rad=0.0,
                          vx_mps=12.5, target_angle_rad=0.3).active
    s = _tick(lay, -0.1)  # the driver moved the wheel meanwhile
    assert s.active and s.command_angle_rad == pytest.approx(-0.092, abs=1e-12)
    assert lay.check_wire(_wire(s.command_angle_rad), 12.5, -0.1)  # not checked against the stale 0.024


def test_latched_faults_are_cleared_once_recovered() -> None:
    lay = _layer(recovery_ticks=3)
    for _ in range(3):
        _tick(lay, 0.0)
    out = lay.update(armed=True, intervene=True, faults=FaultFlags.DEADLINE_OVERRUN, measured_angle_rad=0.0,
                     vx_mps=12.5, target_angle_rad=0.3)
    assert out.mode is Mode.FAULT
    outs = [_tick(lay, 0.0) for _ in range(3)]
    assert all(o.faults & FaultFlags.DEADLINE_OVERRUN for o in outs[:2])  # latched while recovering
    assert outs[2].mode is Mode.ACTIVE and outs[2].faults == FaultFlags.NONE
    # and a second fault of another kind latches only itself
    lay.update(armed=True, intervene=True, faults=FaultFlags.SEND_ERROR, measured_angle_rad=0.0, vx_mps=12.5,
               target_angle_rad=0.3)
    assert _tick(lay, 0.0).faults == FaultFlags.SEND_ERROR


def test_at_driver_never_holds_at_an_inadmissible_speed_so_the_handback_faults() -> None:
    """No command is admissible above max_speed: a running hand-back there cannot go on (and
    must not pass for 'handed back'): FAULT with ENVELOPE_REJECT."""
    lay = _layer()
    for _ in range(3):
        _tick(lay, 0.0, target=0.05)
    out = _tick(lay, 0.0, target=0.3, vx=41.0, intervene=False)
    assert out.mode is Mode.FAULT and not out.active and out.faults & FaultFlags.ENVELOPE_REJECT


def test_a_handback_tolerance_of_exactly_one_step_plus_the_rounding_allowance_is_accepted() -> None:
    tol = ENV.max_step_rad + ANGLE_TOL_RAD
    SafetyLayer(ENV, ModeConfig(handback_tolerance_rad=tol).build(), NO_SHIELD)
    with pytest.raises(ValueError, match="exceeds one rate step"):
        SafetyLayer(ENV, ModeConfig(handback_tolerance_rad=math.nextafter(tol, 1.0)).build(), NO_SHIELD)


def test_shield_error_results_never_claim_a_replacement() -> None:
    shield = CarsShield(ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=5))

    def broken(angles):
        raise RuntimeError("ORT")

    for fn in (broken, lambda a: [0.0] * 3, lambda a: [math.nan] * len(a)):
        for result in (shield.least_unsafe(0.05, 0.2, fn), shield.apply(0.05, 0.2, fn)):
            assert result.error and result.replaced is False and result.target_rad == 0.05
            assert math.isnan(result.q_target) and math.isnan(result.q_best)
    ok = shield.least_unsafe(0.05, 0.2, lambda a: [1.0] * len(a))
    assert not ok.error and ok.replaced is False
    assert shield.batch_size == 6


def test_shield_without_ties_takes_the_grid_minimum_whatever_the_target() -> None:
    shield = CarsShield(ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=5))  # grid -0.2 -0.1 0 0.1 0.2
    q = lambda a: [5.0, 3.0, 1.0, 2.0, 4.0, 6.0]  # noqa: E731  row 0 the target; minimum at grid -0.1
    for target in (0.2, -0.2, 0.0):
        assert shield.least_unsafe(target, 0.2, q).target_rad == pytest.approx(-0.1, abs=1e-15)


@pytest.mark.parametrize("vx", [0.0, 12.5, -12.5])
def test_the_envelope_admits_exactly_its_bound(vx: float) -> None:
    b = ENV.angle_bound_rad(vx)
    for sign in (1.0, -1.0):
        assert ENV.admits_angle(sign * b, vx)
        assert not ENV.admits_angle(sign * math.nextafter(b, 1.0), vx)
    assert not ENV.admits_angle(0.0, 41.0) and not ENV.admits_angle(0.0, math.nan)


def test_speed_range_must_be_ordered_even_when_equal() -> None:
    with pytest.raises(ValidationError, match="must be below"):
        SteerLimitsConfig(min_speed_for_lat_limit_mps=20.0, max_speed_mps=20.0)
    SteerLimitsConfig(min_speed_for_lat_limit_mps=math.nextafter(20.0, 0.0), max_speed_mps=20.0)


def test_force_fault_ends_a_running_handback_at_once() -> None:
    from controller.safety import ModeMachine

    machine = ModeMachine(ModeConfig(recovery_ticks=1).build())
    machine.step(armed=True, intervene=True, faults=0, engage_ok=True, at_driver=False)
    machine.step(armed=True, intervene=False, faults=0, engage_ok=True, at_driver=False)
    assert machine.mode is Mode.ACTIVE and machine.handing_back
    machine.force_fault(FaultFlags.ENVELOPE_REJECT)
    assert machine.mode is Mode.FAULT and not machine.handing_back and machine.handback_ticks == 0
