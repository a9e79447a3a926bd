"""The command on the wire: shaping on the DBC's grid and the wire gate on the encoded raw value.

The property test runs the safety layer and the real codec on the real DBC: every active
command's raw integer stays within the angle bound at its speed (exact rational arithmetic,
the DBC's resolution taken as the decimal it is written as) and within one rate step of the
previous raw value, or of the measured angle on the first active tick."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.can import CanCodec
from controller.safety import CommandShaper, Envelope, FaultFlags, Mode, ModeConfig, SafetyLayer, ShieldParams
from controller.safety import SteerLimitsConfig
from controller.safety.gate import WIRE_TOL_LSB, WireGate
from controller.safety.shaping import QUANT_TOL_LSB

CODEC = CanCodec()
SIGNAL = CODEC.spec("REACHSTEER_Command").signals["delta_f_cmd_rad"]
Q = SIGNAL.scale  # 1e-4 rad
Q_EXACT = Fraction(str(Q))  # the DBC's "0.0001", exactly
PERIOD_S = 0.01
ENV = Envelope(SteerLimitsConfig().build(), PERIOD_S)
STEP_RAW = 80  # 0.8 rad/s x 10 ms / 1e-4 rad
NO_SHIELD = ShieldParams(enabled=False, q_margin=0.0, q_tie=0.0, grid_points=3)


def layer() -> SafetyLayer:
    return SafetyLayer(ENV, ModeConfig(recovery_ticks=1).build(), NO_SHIELD, resolution_rad=Q)


def wire_raw(angle_rad: float) -> int:
    msg = CODEC.encode("REACHSTEER_Command", {"delta_f_cmd_rad": angle_rad, "cmd_active": 1, "gamma": 0.5})
    return CODEC.unpack(msg).raw["delta_f_cmd_rad"]


tick = st.tuples(
    st.floats(-0.8, 0.8),  # target
    st.one_of(st.floats(-45.0, 45.0), st.just(12.5), st.just(6.9), st.sampled_from([math.nan, 40.0, 40.01])),  # vx
    st.floats(-0.8, 0.8).map(lambda x: round(x / Q) * Q),  # measured angle, on the feedback's 1e-4 grid
    st.booleans(),  # intervene
    st.one_of(st.none(), st.just(math.nan), st.floats(-0.8, 0.8)),  # the driver's angle (widens his side)
)


@settings(max_examples=300, deadline=None)
@given(st.lists(tick, min_size=1, max_size=80))
def test_the_raw_value_on_the_wire_never_exceeds_a_limit(ticks) -> None:
    lay = layer()
    prev_raw: int | None = None
    for target, vx, measured, intervene, driver in ticks:
        s = lay.update(armed=True, intervene=intervene, faults=0, measured_angle_rad=measured, vx_mps=vx,
                       target_angle_rad=target, driver_angle_rad=driver)
        if not s.active:
            prev_raw = None
            continue
        raw = wire_raw(s.command_angle_rad)
        assert lay.check_wire(raw, vx, measured, driver)  # the wire gate never rejects what the shaper produced
        lateral = ENV.angle_bound_rad(vx)
        assert lateral is not None
        # the machine-share envelope (docs/shared_control.md), one-sided: beyond the lateral bound only
        # on the driver's side, to his angle, and on the way back to ref -/+ one rate step on the
        # reference's side; never beyond max_angle
        ref = prev_raw * Q if prev_raw is not None else measured
        hi, lo = lateral, -lateral
        if driver is not None:  # a driver angle given (a NaN one widens nothing itself): the way back too
            own = [driver] if math.isfinite(driver) else []
            hi = min(max(lateral, *own, ref - ENV.max_step_rad), ENV.limits.max_angle_rad)
            lo = max(min(-lateral, *own, ref + ENV.max_step_rad), -ENV.limits.max_angle_rad)
        # exact: lo <= raw * 0.0001 <= hi, with only the shaper's written-down allowance
        assert raw * Q_EXACT <= Fraction(hi) + Fraction(QUANT_TOL_LSB) * Q_EXACT
        assert raw * Q_EXACT >= Fraction(lo) - Fraction(QUANT_TOL_LSB) * Q_EXACT
        if prev_raw is None:
            assert abs(raw * Q_EXACT - Fraction(measured)) <= Fraction(ENV.max_step_rad) + Fraction(QUANT_TOL_LSB) * Q_EXACT
        else:
            assert abs(raw - prev_raw) <= STEP_RAW
        assert s.command_angle_rad == raw * Q  # the shaped float is the wire value: what was gated is what is sent
        prev_raw = raw


@pytest.mark.parametrize("vx_mps", [12.5, 15.0, 23.7, 8.3])
def test_riding_the_bound_stays_one_lsb_inside_where_the_encoder_would_round_out(vx_mps: float) -> None:
    """bound(12.5 m/s) = 0.17136 rad = 1713.6 LSB: the encoder rounds 0.17136 to 1714, so the
    shaper must stop at 1713."""
    lay = layer()
    raws = []
    for _ in range(80):
        s = lay.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=vx_mps, target_angle_rad=0.6)
        assert s.active
        raws.append(wire_raw(s.command_angle_rad))
        assert lay.check_wire(raws[-1], vx_mps, 0.0)
    assert raws[-1] == math.floor(ENV.angle_bound_rad(vx_mps) / Q)
    assert round(ENV.angle_bound_rad(vx_mps) / Q) in (raws[-1], raws[-1] + 1)


def test_shaper_without_a_grid_point_in_reach_has_no_command() -> None:
    """The rate interval and the envelope meet, but narrower than one LSB and between two grid
    points: [0.17135, 0.17136] at 12.5 m/s. Unquantised it would be a command; on the wire, none."""
    last = ENV.angle_bound_rad(12.5) + ENV.max_step_rad - 1e-5
    assert CommandShaper(ENV).step(0.6, 12.5) is None  # no starting point yet
    free = CommandShaper(ENV)
    free.reset(last)
    assert free.step(0.6, 12.5) == pytest.approx(0.17136, abs=1e-12)
    grid = CommandShaper(ENV, Q)
    grid.reset(last)
    assert grid.step(0.6, 12.5) is None
    grid.reset(0.1793)  # now 0.1713 is in reach: [0.1713, 0.17136]
    assert grid.step(0.6, 12.5) == 1713 * Q


def test_shaper_rejects_a_resolution_it_cannot_shape_with() -> None:
    for bad in (0.0, -1e-4, math.nan, ENV.max_step_rad):
        with pytest.raises(ValueError, match="resolution"):
            CommandShaper(ENV, bad)
    with pytest.raises(ValueError, match="resolution"):
        WireGate(ENV, 0.0)


# -- the wire gate's limits, each at the limit and one LSB beyond ------------------------------


@pytest.mark.parametrize("vx_mps", [0.0, 6.9, 12.5, 15.0, 23.7, 40.0, -12.5])
def test_wire_gate_angle_limit_is_exact_in_raw_units(vx_mps: float) -> None:
    limit = math.floor(ENV.angle_bound_rad(vx_mps) / Q + WIRE_TOL_LSB)
    for sign in (1, -1):
        gate = WireGate(ENV, Q)
        measured = sign * limit * Q
        assert gate.check(sign * limit, vx_mps, measured)
        gate = WireGate(ENV, Q)
        assert not gate.check(sign * (limit + 1), vx_mps, measured)


def test_wire_gate_angle_limit_at_an_exact_multiple_of_the_resolution() -> None:
    """max_angle 0.5 rad = 5000 LSB exactly (0.5 / 1e-4 may be 4999.999...): 5000 passes, 5001 not."""
    gate = WireGate(ENV, Q)
    assert gate.check(5000, 3.0, 0.5)
    assert not WireGate(ENV, Q).check(5001, 3.0, 0.5)


def test_wire_gate_rate_limit_is_exact_in_raw_units() -> None:
    gate = WireGate(ENV, Q)
    assert gate.check(100, 12.5, 0.01)
    assert gate.last_raw == 100
    assert gate.check(100 + STEP_RAW, 12.5, 0.01)
    assert gate.check(100, 12.5, 0.01)  # -80
    assert not gate.check(100 + STEP_RAW + 1, 12.5, 0.01)
    assert gate.last_raw is None  # a rejection forgets: the next is checked against the measured angle
    assert gate.check(round(0.01 / Q) - STEP_RAW, 12.5, 0.01)


@pytest.mark.parametrize("measured_rad", [0.0123, -0.05, 0.01235])  # the last one off the command grid
def test_wire_gate_first_step_is_from_the_measured_angle(measured_rad: float) -> None:
    lsb = measured_rad / Q
    for raw, ok in ((math.floor(lsb + STEP_RAW), True), (math.floor(lsb + STEP_RAW) + 1, False),
                    (math.ceil(lsb - STEP_RAW), True), (math.ceil(lsb - STEP_RAW) - 1, False)):
        assert WireGate(ENV, Q).check(raw, 12.5, measured_rad) is ok, raw
    gate = WireGate(ENV, Q)
    assert gate.check(round(lsb), 12.5, measured_rad)
    gate.release()
    assert gate.last_raw is None and not gate.check(round(lsb) + 200, 12.5, measured_rad)


@pytest.mark.parametrize("sign", [1, -1])
def test_wire_gate_angle_limit_widens_to_the_drivers_own_angle(sign: int) -> None:
    """The machine-share envelope on the wire, one-sided: at 12.5 m/s the lateral limit is 1713 LSB;
    with the driver at 0.3 rad on this side the limit is 3000 LSB (his angle), one LSB beyond is
    rejected; a driver beyond max_angle widens it to 5000 LSB only; a driver on the other side, or
    inside (or NaN, or none) does not widen this side."""
    lateral = math.floor(ENV.angle_bound_rad(12.5) / Q + WIRE_TOL_LSB)
    for driver, limit in ((sign * 0.3, 3000), (-sign * 0.3, lateral), (sign * 0.7, 5000), (-sign * 0.7, lateral),
                          (0.1, lateral), (-0.1, lateral), (math.nan, lateral), (None, lateral)):
        assert WireGate(ENV, Q).check(sign * limit, 12.5, sign * limit * Q, driver), (driver, limit)
        assert not WireGate(ENV, Q).check(sign * (limit + 1), 12.5, sign * limit * Q, driver), (driver, limit)


def test_wire_gate_comes_back_one_rate_step_a_tick_after_the_driver_unwound() -> None:
    """Left at 3000 LSB by a driver who let go faster than the rate limit: the limit is |last| - 80
    LSB (the shaper's way back), not the lateral 1713 LSB, and never |last| - 79."""
    gate = WireGate(ENV, Q)
    assert gate.check(3000, 12.5, 0.3, 0.3)
    assert not WireGate(ENV, Q).check(3000, 12.5, 0.3, 0.0)  # from the measured angle: |ref| - step = 0.292
    assert gate.check(3000 - STEP_RAW, 12.5, 0.3, 0.0)
    assert not gate.check(2920 - STEP_RAW + 1, 12.5, 0.3, 0.0)
    gate = WireGate(ENV, Q)
    assert gate.check(2920, 12.5, 0.3, 0.0)  # measured 0.3: 3000 - 80
    assert gate.check(2840, 12.5, 0.3, 0.0) and gate.check(2760, 12.5, 0.3, 0.0)


def test_a_layer_passes_the_drivers_angle_to_the_wire_gate() -> None:
    """The layer shapes up to the driver's own angle beyond the lateral bound, and its wire check
    accepts that raw value with the same driver angle (rejects it without)."""
    lay = layer()
    raws = []
    for _ in range(60):
        s = lay.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=12.5,
                       target_angle_rad=0.3, driver_angle_rad=0.3)
        assert s.active
        raws.append(wire_raw(s.command_angle_rad))
        assert lay.check_wire(raws[-1], 12.5, 0.0, 0.3)
    assert raws[-1] == 3000
    lay2 = layer()
    lay2.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.25, vx_mps=12.5, target_angle_rad=0.3,
                driver_angle_rad=0.3)
    assert not lay2.check_wire(2580, 12.5, 0.25)  # beyond the lateral bound, no driver angle given


@pytest.mark.parametrize("vx_mps", [math.nan, math.inf, 40.0 + 1e-9, -41.0])
def test_wire_gate_rejects_any_command_at_an_inadmissible_speed(vx_mps: float) -> None:
    assert not WireGate(ENV, Q).check(0, vx_mps, 0.0)


def test_wire_gate_rejects_a_non_integer_or_a_nan_reference() -> None:
    assert not WireGate(ENV, Q).check(10.0, 12.5, 0.001)  # type: ignore[arg-type]
    assert not WireGate(ENV, Q).check(0, 12.5, math.nan)


def test_a_wire_rejection_is_envelope_reject_and_fault() -> None:
    lay = SafetyLayer(ENV, ModeConfig(recovery_ticks=2).build(), NO_SHIELD, resolution_rad=Q)
    lay.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=12.5, target_angle_rad=0.1)  # OFF
    s = lay.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=12.5, target_angle_rad=0.1)
    assert s.active and lay.check_wire(wire_raw(s.command_angle_rad), 12.5, 0.0)
    s = lay.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=12.5, target_angle_rad=0.1)
    assert s.active
    assert not lay.check_wire(wire_raw(s.command_angle_rad) + STEP_RAW + 1, 12.5, 0.0)
    assert lay.mode is Mode.FAULT
    s = lay.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=12.5, target_angle_rad=0.1)
    assert not s.active and s.faults & FaultFlags.ENVELOPE_REJECT  # latched while recovering
    assert lay.update(armed=True, intervene=True, faults=0, measured_angle_rad=0.0, vx_mps=12.5,
                      target_angle_rad=0.1).active  # recovery_ticks = 2: back, from the measured angle


def test_a_layer_without_a_resolution_rejects_every_wire_check() -> None:
    lay = SafetyLayer(ENV, ModeConfig(recovery_ticks=1).build(), NO_SHIELD)
    assert not lay.check_wire(0, 12.5, 0.0)


def _speed_where_bound_lsb_is(target_lsb: float) -> float:
    """Bisection on vx (the bound falls with speed above 6.9 m/s) for bound(vx) / q = target."""
    lo, hi = 8.0, 39.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if ENV.angle_bound_rad(mid) / Q > target_lsb:
            lo = mid
        else:
            hi = mid
    return lo


@pytest.mark.parametrize(("below_lsb", "accepted"), [(0.5e-6, True), (1.5e-6, False)])
def test_wire_gate_allowance_is_exactly_the_documented_one(below_lsb: float, accepted: bool) -> None:
    """bound(vx) / q just below an integer n: n passes within WIRE_TOL_LSB (1e-6 LSB), not beyond it."""
    assert WIRE_TOL_LSB == 1e-6
    n = 1700
    vx = _speed_where_bound_lsb_is(n - below_lsb)
    assert ENV.angle_bound_rad(vx) / Q == pytest.approx(n - below_lsb, abs=2e-8)
    assert WireGate(ENV, Q).check(n, vx, n * Q) is accepted


@pytest.mark.parametrize(("below_lsb", "reached"), [(0.5e-9, True), (1.5e-9, False)])
def test_inward_quantisation_allowance_is_exactly_the_documented_one(below_lsb: float, reached: bool) -> None:
    """bound(vx) / q just below an integer n: the shaper stops at n within QUANT_TOL_LSB (1e-9 LSB),
    at n - 1 beyond it."""
    assert QUANT_TOL_LSB == 1e-9
    n = 1700
    vx = _speed_where_bound_lsb_is(n - below_lsb)
    assert ENV.angle_bound_rad(vx) / Q == pytest.approx(n - below_lsb, abs=2e-10)
    shaper = CommandShaper(ENV, Q)
    shaper.reset((n - 10) * Q)
    assert shaper.step(0.6, vx) == (n if reached else n - 1) * Q


def test_wire_gate_rate_limit_holds_in_both_directions() -> None:
    gate = WireGate(ENV, Q)
    assert gate.check(180, 12.5, 0.018)
    assert not gate.check(180 - STEP_RAW - 1, 12.5, 0.018)  # -81 LSB
    gate = WireGate(ENV, Q)
    assert gate.check(180, 12.5, 0.018) and gate.check(180 - STEP_RAW, 12.5, 0.018)


def test_wire_gate_first_step_at_exactly_the_limit_plus_allowance() -> None:
    """A measured angle for which |raw - measured / q| is exactly max_step / q + WIRE_TOL_LSB (found
    by a search over representable angles): accepted; one representable angle farther: rejected."""
    limit = ENV.max_step_rad / Q + WIRE_TOL_LSB
    raw = 80
    m = (raw - limit) * Q
    while raw - m / Q < limit:
        m = math.nextafter(m, 0.0)
    while raw - m / Q > limit:
        m = math.nextafter(m, -1.0)
    assert raw - m / Q == limit
    assert WireGate(ENV, Q).check(raw, 12.5, m)
    farther = m
    while raw - farther / Q == limit:
        farther = math.nextafter(farther, -1.0)
    assert not WireGate(ENV, Q).check(raw, 12.5, farther)


def test_wire_gate_admissible_first_step_at_exactly_its_allowance() -> None:
    """A measured angle whose distance to raw 0 is exactly max_step/q + WIRE_TOL_LSB (in float)
    is admitted: the allowance is inclusive; the next float beyond is not."""
    limit_lsb = ENV.max_step_rad / Q + WIRE_TOL_LSB
    measured = limit_lsb * Q
    assert measured / Q == limit_lsb  # exactly at the allowance
    assert WireGate(ENV, Q).check(0, 12.5, measured) and WireGate(ENV, Q).check(0, 12.5, -measured)
    beyond = math.nextafter(measured, math.inf)
    assert beyond / Q > limit_lsb and not WireGate(ENV, Q).check(0, 12.5, beyond)
