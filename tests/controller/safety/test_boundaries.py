"""Exact boundaries (issue 13): each limit at its value and one representable step on each side
(math.nextafter), where the tests elsewhere stop at a micro-radian. Floats are chosen so that the
arithmetic on the way to the comparison is exact (powers of two), so the boundary is the value."""

from __future__ import annotations

import math

import pytest

from controller.safety import CommandShaper, Envelope, FaultFlags, Mode, ModeConfig, SafetyGate, SafetyLayer
from controller.safety import ShieldParams, SteerLimitsConfig
from controller.safety.limits import ANGLE_TOL_RAD, LAT_ACCEL_RTOL, lat_accel_angle_limit_rad

UP, DOWN = math.inf, -math.inf
NO_SHIELD = ShieldParams(enabled=False, q_margin=0.0, q_tie=0.0, grid_points=3)
# max_rate 0.125 rad/s at a 0.0625 s period: one step is 2^-7 rad exactly
EXACT = Envelope(SteerLimitsConfig(max_rate_radps=0.125).build(), 0.0625)
STEP = EXACT.max_step_rad
assert STEP == 2.0**-7
DEFAULT = Envelope(SteerLimitsConfig().build(), 0.01)


def test_shaping_interval_of_a_single_point_gives_that_point() -> None:
    """lo == hi: the last command sits exactly one step beyond the bound (0.5 + 2^-7), the command
    is the bound; one representable step further out there is no command."""
    bound = EXACT.angle_bound_rad(1.0)
    assert bound == 0.5
    shaper = CommandShaper(EXACT)
    shaper.reset(bound + STEP)
    assert shaper.step(0.6, 1.0) == bound  # lo == hi == 0.5
    shaper.reset(math.nextafter(bound + STEP, UP))
    assert shaper.step(0.6, 1.0) is None  # lo > hi
    shaper.reset(math.nextafter(bound + STEP, DOWN))
    assert shaper.step(0.6, 1.0) == bound
    shaper.reset(-(bound + STEP))
    assert shaper.step(-0.6, 1.0) == -bound
    # on a 2^-10 grid: n_lo == n_hi == 512; half a grid step further out there is no grid point
    q = 2.0**-10
    grid = CommandShaper(EXACT, q)
    grid.reset(bound + STEP)
    assert grid.step(0.6, 1.0) == bound
    grid.reset(bound + STEP + q / 2)
    assert grid.step(0.6, 1.0) is None


def _engage(measured_rad: float, vx_mps: float = 1.0) -> tuple[Mode, FaultFlags]:
    layer = SafetyLayer(EXACT, ModeConfig(recovery_ticks=1, handback_tolerance_rad=STEP).build(), NO_SHIELD)
    out = layer.update(armed=True, intervene=True, faults=0, measured_angle_rad=measured_rad, vx_mps=vx_mps,
                       target_angle_rad=0.0)
    return out.mode, out.faults


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_measured_angle_equal_to_the_bound_engages(sign: float) -> None:
    bound = EXACT.angle_bound_rad(1.0)
    assert _engage(sign * bound)[0] is Mode.ACTIVE
    assert _engage(sign * math.nextafter(bound, 0.0))[0] is Mode.ACTIVE
    mode, faults = _engage(sign * math.nextafter(bound, UP))
    assert mode is Mode.STANDBY and faults & FaultFlags.ENGAGE_BLOCKED


def test_measured_angle_equal_to_the_lateral_bound_at_speed_engages() -> None:
    vx = 20.0
    bound = DEFAULT.angle_bound_rad(vx)
    assert bound == lat_accel_angle_limit_rad(DEFAULT.limits, vx) < DEFAULT.limits.max_angle_rad
    layer = lambda: SafetyLayer(DEFAULT, ModeConfig(recovery_ticks=1).build(), NO_SHIELD)  # noqa: E731
    for measured, mode in ((bound, Mode.ACTIVE), (math.nextafter(bound, UP), Mode.STANDBY)):
        out = layer().update(armed=True, intervene=True, faults=0, measured_angle_rad=measured, vx_mps=vx,
                             target_angle_rad=0.0)
        assert out.mode is mode, measured


@pytest.mark.parametrize(("offset", "released"), [(0.0, True), (-1.0, True), (1.0, False)])
def test_handback_tolerance_at_its_value_and_one_step_each_side(offset: float, released: bool) -> None:
    """The command sits at 0.0; the driver's angle is the tolerance (2^-7 rad, exactly one step)
    away, or one representable step nearer or farther: release (STANDBY) only within it."""
    tol = STEP
    layer = SafetyLayer(EXACT, ModeConfig(recovery_ticks=1, handback_tolerance_rad=tol).build(), NO_SHIELD)
    out = layer.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=1.0, target_angle_rad=0.0)
    assert out.active and out.command_angle_rad == 0.0
    driver = tol if offset == 0.0 else math.nextafter(tol, UP if offset > 0 else DOWN)
    out = layer.update(armed=True, intervene=False, faults=0, measured_angle_rad=0.0, vx_mps=1.0,
                       target_angle_rad=driver)
    if released:
        assert out.mode is Mode.STANDBY and not out.active
    else:
        assert out.mode is Mode.ACTIVE and out.active and out.faults & FaultFlags.HANDBACK


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_gate_angle_tolerance_at_its_value_and_one_step_each_side(sign: float) -> None:
    env = DEFAULT
    edge = env.limits.max_angle_rad + ANGLE_TOL_RAD  # the gate's own expression
    slow = 0.5  # at 0.5 m/s only the angle limit binds
    for command, ok in ((edge, True), (math.nextafter(edge, 0.0), True), (math.nextafter(edge, UP), False)):
        assert SafetyGate(env).admissible(sign * command, slow, sign * command) is ok, command


def test_gate_rate_tolerance_at_its_value_and_one_step_each_side() -> None:
    env = DEFAULT
    edge = env.max_step_rad + ANGLE_TOL_RAD
    for sign in (1.0, -1.0):
        for step, ok in ((edge, True), (math.nextafter(edge, 0.0), True), (math.nextafter(edge, UP), False)):
            gate = SafetyGate(env)
            assert gate.check(0.0, 0.5, 0.0)
            assert gate.check(sign * step, 0.5, 0.0) is ok, step


def test_gate_lateral_tolerance_at_its_value_and_one_step_beyond() -> None:
    """At 20 m/s the lateral limit binds: the largest command whose steady-state a_y is within
    a_max (1 + rtol) passes, the next representable one does not."""
    env, vx = DEFAULT, 20.0
    lim = env.limits
    v2 = vx * vx
    limit = lim.max_lat_accel_mps2 * (1.0 + LAT_ACCEL_RTOL)
    accel = lambda d: v2 * abs(d) / (lim.wheelbase_m + lim.understeer_gradient_radpmps2 * v2)  # noqa: E731
    d = lat_accel_angle_limit_rad(lim, vx) * (1.0 + LAT_ACCEL_RTOL)
    while accel(d) > limit:
        d = math.nextafter(d, 0.0)
    while accel(math.nextafter(d, UP)) <= limit:
        d = math.nextafter(d, UP)
    for sign in (1.0, -1.0):
        assert SafetyGate(env).admissible(sign * d, vx, sign * d)
        assert not SafetyGate(env).admissible(sign * math.nextafter(d, UP), vx, sign * math.nextafter(d, UP))


def test_speed_at_the_envelope_limit_and_one_step_beyond() -> None:
    vmax = DEFAULT.limits.max_speed_mps
    for v in (vmax, -vmax, math.nextafter(vmax, 0.0)):
        assert DEFAULT.angle_bound_rad(v) is not None and SafetyGate(DEFAULT).admissible(0.0, v, 0.0)
    for v in (math.nextafter(vmax, UP), -math.nextafter(vmax, UP)):
        assert DEFAULT.angle_bound_rad(v) is None and not SafetyGate(DEFAULT).admissible(0.0, v, 0.0)


def test_lateral_limit_speed_floor_at_its_value() -> None:
    """Below min_speed_for_lat_limit the bound is the one at that speed (the formula's floor)."""
    lim = SteerLimitsConfig(max_angle_rad=1.0, min_speed_for_lat_limit_mps=8.0).build()
    at = lat_accel_angle_limit_rad(lim, 8.0)
    assert lat_accel_angle_limit_rad(lim, math.nextafter(8.0, 0.0)) == at == lat_accel_angle_limit_rad(lim, 0.0)
    assert lat_accel_angle_limit_rad(lim, math.nextafter(8.0, UP)) < at
    assert lat_accel_angle_limit_rad(lim, -8.5) == lat_accel_angle_limit_rad(lim, 8.5)
