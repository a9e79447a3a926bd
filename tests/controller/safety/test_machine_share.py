"""The envelope bounds the machine's share, not the driver: an engaged command may reach the
driver's own angle beyond the lateral-acceleration bound, on his side only, and comes back at the
rate limit on the side where it is."""

from __future__ import annotations

import math

import pytest

from controller.safety import CommandShaper, Envelope, SafetyGate, SteerLimitsConfig
from controller.safety.limits import ANGLE_TOL_RAD

ENV = Envelope(SteerLimitsConfig().build(), 0.01)
V = 15.0  # lateral bound about 0.128 rad here


def test_command_interval_widens_on_the_drivers_side_to_him_and_no_further():
    bound = ENV.angle_bound_rad(V)
    assert bound is not None and bound < 0.2
    assert ENV.command_interval_rad(V, None) == (-bound, bound)
    assert ENV.command_interval_rad(V, 0.05) == (-bound, bound)  # inside: the envelope's own bound
    assert ENV.command_interval_rad(V, -0.2) == (-0.2, bound)  # his side only
    assert ENV.command_interval_rad(V, 0.9) == (-bound, ENV.limits.max_angle_rad)  # never past the command range
    assert ENV.command_interval_rad(V, float("nan")) == (-bound, bound)
    assert ENV.command_interval_rad(50.0, 0.2) is None  # too fast for any command


def test_shaper_follows_a_driver_beyond_the_lateral_bound():
    shaper = CommandShaper(ENV)
    shaper.reset(0.0)
    cmds = [shaper.step(0.25, V, driver_angle_rad=0.25) for _ in range(40)]
    assert cmds[-1] == pytest.approx(0.25)  # reached the driver's angle, at the rate limit
    shaper2 = CommandShaper(ENV)
    shaper2.reset(0.0)
    clipped = [shaper2.step(0.25, V) for _ in range(40)]
    assert clipped[-1] == pytest.approx(ENV.angle_bound_rad(V))  # without the driver's angle: the bound


def test_a_driver_who_unwinds_fast_is_followed_back_at_the_rate_limit():
    shaper, gate = CommandShaper(ENV), SafetyGate(ENV)
    shaper.reset(0.25)
    assert gate.check(0.25, V, 0.25, driver_angle_rad=0.25)
    last = 0.25
    for _ in range(30):  # the driver is back at 0 at once; the command may not jump there
        cmd = shaper.step(0.0, V, driver_angle_rad=0.0)
        assert cmd is not None and abs(cmd - last) <= ENV.max_step_rad + 1e-12
        assert gate.check(cmd, V, cmd, driver_angle_rad=0.0)
        last = cmd
    assert last == pytest.approx(0.25 - 30 * ENV.max_step_rad)


def test_gate_still_rejects_the_machine_beyond_the_driver():
    gate = SafetyGate(ENV)
    assert gate.check(0.12, V, 0.12, driver_angle_rad=0.0)
    assert not gate.admissible(0.125 + ENV.max_step_rad, V, 0.125, driver_angle_rad=0.0)  # past the bound
    gate2 = SafetyGate(ENV)
    assert gate2.check(0.2, V, 0.2, driver_angle_rad=0.2)
    assert not gate2.admissible(0.2 + ENV.max_step_rad, V, 0.2, driver_angle_rad=0.2)  # the machine adds beyond him


# -- named after the code they pin (Envelope.command_interval_rad, SafetyGate.admissible, WireGate), so
# the mutation runner (tools/mutation.py) picks them first for mutants there


def test_envelope_command_interval_rad_widens_one_side_and_on_the_way_back():
    bound = ENV.angle_bound_rad(V)
    step = ENV.max_step_rad
    m = ENV.limits.max_angle_rad
    assert ENV.command_interval_rad(V, -0.2) == (-0.2, bound) and ENV.command_interval_rad(V, 0.2) == (-bound, 0.2)
    assert ENV.command_interval_rad(V, 0.0, None) == (-bound, bound)
    assert ENV.command_interval_rad(V, None, -0.3) == (-bound, bound)
    assert ENV.command_interval_rad(V, 0.0, -0.3) == (-0.3 + step, bound)  # left at -0.3: back one step a tick
    assert ENV.command_interval_rad(V, 0.0, 0.3) == (-bound, 0.3 - step)
    assert ENV.command_interval_rad(V, 0.0, 0.9) == (-bound, m) and ENV.command_interval_rad(V, 0.0, -0.9) == (-m, bound)
    assert ENV.command_interval_rad(V, 0.0, bound) == (-bound, bound)  # inside: no widening
    assert ENV.command_interval_rad(50.0, 0.2, 0.3) is None and ENV.command_interval_rad(float("nan"), -0.2) is None


def test_safety_gate_admissible_takes_the_drivers_angle_and_the_reference_on_their_side():
    assert SafetyGate(ENV).admissible(-0.2, V, -0.2, driver_angle_rad=-0.2)  # at a negative driver angle
    assert not SafetyGate(ENV).admissible(-0.2, V, -0.2, driver_angle_rad=0.0)  # the machine alone: past the bound
    # on the way back from -0.3 (measured, the reference): |reference| - one step is the driver's
    assert SafetyGate(ENV).admissible(-0.3 + ENV.max_step_rad, V, -0.3, driver_angle_rad=0.0)
    assert SafetyGate(ENV).admissible(-0.3 + 2 * ENV.max_step_rad, V, -0.3 + ENV.max_step_rad, driver_angle_rad=0.0)
    assert not SafetyGate(ENV).admissible(-0.3 + ENV.max_step_rad, V, -0.3 + ENV.max_step_rad, driver_angle_rad=None)


def test_wire_gate_init_rejects_a_resolution_it_cannot_check_with():
    from controller.safety.gate import WireGate

    for bad in (0.0, -1e-4, float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="resolution"):
            WireGate(ENV, bad)
    WireGate(ENV, 1e-4)


# -- the one-sided rule: beyond the lateral bound only on the driver's side, and only to his angle
# (12.5 m/s: lateral bound 0.17136 rad, 1713.6 LSB; one rate step 0.008 rad, 80 LSB)

V12 = 12.5
Q = 1e-4


def test_shaper_never_exceeds_the_lateral_bound_against_the_driver():
    bound = ENV.angle_bound_rad(V12)
    for q in (None, Q):
        shaper = CommandShaper(ENV, q)
        shaper.reset(0.0)
        cmds = [shaper.step(0.3, V12, driver_angle_rad=-0.3) for _ in range(60)]
        assert all(c is not None and c <= bound for c in cmds), q
        assert cmds[-1] == pytest.approx(bound, abs=Q)  # rides the lateral bound, no further
        mirror = CommandShaper(ENV, q)
        mirror.reset(0.0)
        cmds = [mirror.step(-0.3, V12, driver_angle_rad=0.3) for _ in range(60)]
        assert all(c is not None and c >= -bound for c in cmds), q
        assert cmds[-1] == pytest.approx(-bound, abs=Q)


@pytest.mark.parametrize("sign", [1, -1])
def test_shaper_follows_the_driver_on_his_side_only_to_his_angle(sign: int):
    for q in (None, Q):
        shaper = CommandShaper(ENV, q)
        shaper.reset(0.0)
        cmds = [shaper.step(sign * 0.4, V12, driver_angle_rad=sign * 0.3) for _ in range(60)]
        assert all(c is not None and sign * c <= 0.3 + 1e-12 for c in cmds)
        assert cmds[-1] == pytest.approx(sign * 0.3)


@pytest.mark.parametrize("sign", [1, -1])
def test_shaper_way_back_is_on_the_side_of_the_last_command(sign: int):
    step = ENV.max_step_rad
    shaper = CommandShaper(ENV)
    shaper.reset(sign * 0.3)
    # the driver let go to the other side at once: back one rate step a tick, not a jump
    assert shaper.step(-sign * 0.3, V12, driver_angle_rad=-sign * 0.3) == pytest.approx(sign * (0.3 - step))
    shaper.reset(sign * 0.3)
    assert shaper.step(sign * 0.3, V12, driver_angle_rad=0.0) == pytest.approx(sign * (0.3 - step))


def test_safety_gate_rejects_the_machine_past_the_lateral_bound_against_the_driver():
    bound = ENV.angle_bound_rad(V12)
    assert not SafetyGate(ENV).admissible(0.3, V12, 0.3, driver_angle_rad=-0.3)
    assert not SafetyGate(ENV).admissible(-0.3, V12, -0.3, driver_angle_rad=0.3)
    assert SafetyGate(ENV).admissible(bound, V12, bound, driver_angle_rad=-0.3)
    assert not SafetyGate(ENV).admissible(bound + 2 * ANGLE_TOL_RAD, V12, bound, driver_angle_rad=-0.3)
    assert SafetyGate(ENV).admissible(-bound, V12, -bound, driver_angle_rad=0.3)
    assert not SafetyGate(ENV).admissible(-bound - 2 * ANGLE_TOL_RAD, V12, -bound, driver_angle_rad=0.3)


@pytest.mark.parametrize("sign", [1, -1])
def test_safety_gate_admissible_on_the_drivers_side_up_to_his_angle(sign: int):
    d = sign * 0.3
    assert SafetyGate(ENV).admissible(d, V12, d, driver_angle_rad=d)
    assert SafetyGate(ENV).admissible(d + sign * 0.5 * ANGLE_TOL_RAD, V12, d, driver_angle_rad=d)
    assert not SafetyGate(ENV).admissible(d + sign * 2 * ANGLE_TOL_RAD, V12, d, driver_angle_rad=d)
    # the way back from the reference (the last command), on its side: |ref| - one step
    back = sign * (0.3 - ENV.max_step_rad)
    assert SafetyGate(ENV).admissible(back, V12, d, driver_angle_rad=-d)
    assert not SafetyGate(ENV).admissible(back + sign * 2 * ANGLE_TOL_RAD, V12, d, driver_angle_rad=-d)
    assert not SafetyGate(ENV).admissible(back, V12, d, driver_angle_rad=None)


@pytest.mark.parametrize("sign", [1, -1])
def test_wire_gate_one_sided_limits_exact_to_one_lsb(sign: int):
    from controller.safety.gate import WireGate

    lateral = 1713  # floor(0.17136 / 1e-4)
    assert WireGate(ENV, Q).check(sign * lateral, V12, sign * lateral * Q, -sign * 0.3)
    assert not WireGate(ENV, Q).check(sign * (lateral + 1), V12, sign * lateral * Q, -sign * 0.3)
    assert WireGate(ENV, Q).check(sign * 3000, V12, sign * 0.3, sign * 0.3)
    assert not WireGate(ENV, Q).check(sign * 3001, V12, sign * 0.3, sign * 0.3)
    # the way back, on the side of the reference: |ref| - 80 LSB, with the driver on the other side
    assert WireGate(ENV, Q).check(sign * 2920, V12, sign * 0.3, -sign * 0.3)
    assert not WireGate(ENV, Q).check(sign * 2921, V12, sign * 0.3, -sign * 0.3)
    gate = WireGate(ENV, Q)
    assert gate.check(sign * 2920, V12, sign * 0.3, -sign * 0.3)
    assert gate.check(sign * 2840, V12, sign * 0.3, -sign * 0.3)
    assert not WireGate(ENV, Q).check(-sign * 1714, V12, -sign * 0.1714, sign * 0.3)


def test_envelope_command_interval_rad_one_sided():
    b = ENV.angle_bound_rad(V12)
    step = ENV.max_step_rad
    m = ENV.limits.max_angle_rad
    ci = ENV.command_interval_rad
    assert ci(V12, None) == (-b, b) and ci(V12, 0.05) == (-b, b) and ci(V12, float("nan")) == (-b, b)
    assert ci(V12, -0.3) == (-0.3, b) and ci(V12, 0.3) == (-b, 0.3)
    assert ci(V12, 0.9) == (-b, m) and ci(V12, -0.9) == (-m, b)
    assert ci(V12, b) == (-b, b) and ci(V12, -b) == (-b, b)
    up, down = math.nextafter(b, math.inf), math.nextafter(-b, -math.inf)
    assert ci(V12, up) == (-b, up) and ci(V12, down) == (down, b)
    assert ci(V12, 0.0, 0.3) == (-b, 0.3 - step) and ci(V12, 0.0, -0.3) == (-0.3 + step, b)
    assert ci(V12, -0.3, 0.3) == (-0.3, 0.3 - step) and ci(V12, 0.3, -0.3) == (-0.3 + step, 0.3)
    assert ci(V12, 0.0, 0.9) == (-b, m) and ci(V12, 0.0, -0.9) == (-m, b)
    assert ci(V12, 0.0, b + step) == (-b, b) and ci(V12, 0.0, -b - step) == (-b, b)
    up = math.nextafter(b + step, math.inf)
    assert ci(V12, 0.0, up)[1] == up - step and ci(V12, 0.0, -up)[0] == -up + step
    assert ci(V12, None, 0.3) == (-b, b) and ci(V12, 0.0, None) == (-b, b)
    assert ci(V12, 0.0, 0.3).hi_rad == 0.3 - step and ci(V12, 0.0, -0.3).lo_rad == -0.3 + step
    assert ci(50.0, 0.2, 0.3) is None and ci(float("nan"), -0.2) is None
