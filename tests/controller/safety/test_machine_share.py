"""The envelope bounds the machine's share, not the driver: an engaged command may reach the
driver's own angle beyond the lateral-acceleration bound, and comes back at the rate limit."""

from __future__ import annotations

import pytest

from controller.safety import CommandShaper, Envelope, SafetyGate, SteerLimitsConfig

ENV = Envelope(SteerLimitsConfig().build(), 0.01)
V = 15.0  # lateral bound about 0.128 rad here


def test_command_bound_widens_to_the_driver_and_no_further():
    bound = ENV.angle_bound_rad(V)
    assert bound is not None and bound < 0.2
    assert ENV.command_bound_rad(V, None) == bound
    assert ENV.command_bound_rad(V, 0.05) == bound  # inside: the envelope's own bound
    assert ENV.command_bound_rad(V, -0.2) == pytest.approx(0.2)
    assert ENV.command_bound_rad(V, 0.9) == ENV.limits.max_angle_rad  # never past the command range
    assert ENV.command_bound_rad(V, float("nan")) == bound
    assert ENV.command_bound_rad(50.0, 0.2) is None  # too fast for any command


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


# -- named after the code they pin (Envelope.command_bound_rad, SafetyGate.admissible, WireGate), so
# the mutation runner (tools/mutation.py) picks them first for mutants there


def test_envelope_command_bound_rad_widens_on_either_side_and_on_the_way_back():
    bound = ENV.angle_bound_rad(V)
    step = ENV.max_step_rad
    assert ENV.command_bound_rad(V, -0.2) == 0.2 and ENV.command_bound_rad(V, 0.2) == 0.2
    assert ENV.command_bound_rad(V, 0.0, None) == bound and ENV.command_bound_rad(V, None, -0.3) == bound
    assert ENV.command_bound_rad(V, 0.0, -0.3) == 0.3 - step  # left at -0.3: back one step a tick
    assert ENV.command_bound_rad(V, 0.0, 0.3) == 0.3 - step
    assert ENV.command_bound_rad(V, 0.0, 0.9) == ENV.limits.max_angle_rad  # capped
    assert ENV.command_bound_rad(V, 0.0, bound) == bound  # inside: no widening
    assert ENV.command_bound_rad(50.0, 0.2, 0.3) is None and ENV.command_bound_rad(float("nan"), -0.2) is None


def test_safety_gate_admissible_takes_the_drivers_angle_and_the_reference_by_magnitude():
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
