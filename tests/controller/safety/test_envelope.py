"""Shaping and the final gate against an envelope reference computed here, for several limit sets.

The reference uses exact rational arithmetic and the turning-circle form of the lateral
limit, so it shares no formula with the code under test.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from fractions import Fraction

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controller.safety import CommandShaper, Envelope, SafetyGate, SteerLimits, SteerLimitsConfig

TOL = 1e-9  # the documented rounding allowance (rad, and relative for the lateral limit)
BAND = 1e-12  # cases this close to a boundary are left out: float and exact may round apart there

# The contract's properties run once per case class; Hypothesis sees one function called
# from several classes, which is the intent here.
contract = settings(suppress_health_check=[HealthCheck.differing_executors])

finite_big = st.floats(-1e300, 1e300)
nonfinite = st.sampled_from([math.nan, math.inf, -math.inf])


class EnvelopeReference:
    def __init__(self, envelope: Envelope) -> None:
        self.lim = envelope.limits
        self.period_s = envelope.period_s

    def speed_ok(self, vx: float) -> bool:
        return math.isfinite(vx) and abs(vx) <= self.lim.max_speed_mps

    def bound(self, vx: float) -> float:
        """Front-wheel angle that corners at exactly the lateral limit: L / R + K_us a, R = v^2 / a."""
        v = max(abs(vx), self.lim.min_speed_for_lat_limit_mps)
        a = self.lim.max_lat_accel_mps2
        radius = v * v / a
        return min(self.lim.max_angle_rad, self.lim.wheelbase_m / radius + self.lim.understeer_gradient_radpmps2 * a)

    def step(self) -> float:
        return self.lim.max_rate_radps * self.period_s

    def margins(self, cmd: float, vx: float, ref: float) -> list[Fraction]:
        """Signed slack of each constraint (>= 0: satisfied), exact; requires finite inputs and speed_ok."""
        c, r, f = Fraction(cmd), Fraction(ref), Fraction
        v = max(f(abs(vx)), f(self.lim.min_speed_for_lat_limit_mps))
        lat_lhs = v * v * abs(c)
        denominator = f(self.lim.wheelbase_m) + f(self.lim.understeer_gradient_radpmps2) * v * v
        lat_rhs = f(self.lim.max_lat_accel_mps2) * (1 + f(TOL)) * denominator
        return [
            f(self.lim.max_angle_rad) + f(TOL) - abs(c),
            f(self.lim.max_rate_radps) * f(self.period_s) + f(TOL) - abs(c - r),
            (lat_rhs - lat_lhs) / denominator,
        ]


@st.composite
def gate_case(draw: st.DrawFn, env: Envelope) -> tuple[float, float, float]:
    """(command, vx, rate reference), concentrated around the envelope's edges."""
    ref_model = EnvelopeReference(env)
    lim = env.limits
    slow = st.floats(-lim.min_speed_for_lat_limit_mps * 3, lim.min_speed_for_lat_limit_mps * 3)  # max angle binds
    vx = draw(st.one_of(st.floats(-1.1 * lim.max_speed_mps, 1.1 * lim.max_speed_mps), slow, nonfinite, finite_big))
    edges = [lim.max_angle_rad] + ([ref_model.bound(vx)] if ref_model.speed_ok(vx) else [])
    near_edge = st.tuples(st.sampled_from(edges), st.sampled_from([-1.0, 1.0]), st.floats(-2e-3, 2e-3)).map(
        lambda t: t[0] * t[1] + t[2]
    )
    anywhere = st.floats(-1.2 * lim.max_angle_rad, 1.2 * lim.max_angle_rad)
    cmd = draw(st.one_of(anywhere, near_edge, nonfinite, finite_big))
    step = ref_model.step()
    near_cmd = st.floats(-2 * step, 2 * step).map(lambda d: cmd + d if math.isfinite(cmd) else d)
    ref = draw(st.one_of(near_cmd, anywhere, nonfinite))
    return cmd, vx, ref


@st.composite
def shaper_ops(draw: st.DrawFn, env: Envelope) -> list[tuple]:
    lim = env.limits
    angle = st.one_of(st.floats(-1.5 * lim.max_angle_rad, 1.5 * lim.max_angle_rad), nonfinite, finite_big)
    speed = st.one_of(st.floats(-1.1 * lim.max_speed_mps, 1.1 * lim.max_speed_mps), nonfinite, finite_big)
    # the third kind keeps speeds valid, so runs of admissible steps happen
    op = st.one_of(
        st.tuples(st.just("reset"), angle),
        st.tuples(st.just("step"), angle, speed),
        st.tuples(st.just("step"), angle, st.floats(0.0, lim.max_speed_mps)),
    )
    return draw(st.lists(op, min_size=1, max_size=60))


class EnvelopeContract(abc.ABC):
    """Each case fills in the limits and the loop period; every property runs on each."""

    @abc.abstractmethod
    def limits(self) -> SteerLimits: ...

    period_s = 0.01

    def envelope(self) -> Envelope:
        return Envelope(self.limits(), self.period_s)

    # -- the gate ---------------------------------------------------------------------------

    def _expected(self, ref_model: EnvelopeReference, cmd: float, vx: float, ref: float) -> bool:
        if not (math.isfinite(cmd) and math.isfinite(ref) and ref_model.speed_ok(vx)):
            return False
        margins = ref_model.margins(cmd, vx, ref)
        assume(all(abs(m) > BAND for m in margins))
        return all(m >= 0 for m in margins)

    @contract
    @given(data=st.data())
    def test_gate_accepts_exactly_the_envelope(self, data: st.DataObject) -> None:
        env = self.envelope()
        cmd, vx, measured = data.draw(gate_case(env))
        expected = self._expected(EnvelopeReference(env), cmd, vx, measured)
        gate = SafetyGate(env)  # fresh: the rate reference is the measured angle
        assert gate.check(cmd, vx, measured) is expected
        assert gate.last_sent_rad == (cmd if expected else None)

    @contract
    @given(data=st.data())
    def test_gate_rate_reference_is_the_last_sent_command(self, data: st.DataObject) -> None:
        env = self.envelope()
        gate = SafetyGate(env)
        assert gate.check(0.0, 0.0, 0.0)  # straight ahead at standstill is always admissible
        cmd, vx, _ = data.draw(gate_case(env))
        measured = data.draw(st.one_of(st.floats(-1.0, 1.0), nonfinite))  # must not matter now
        expected = self._expected(EnvelopeReference(env), cmd, vx, 0.0)
        assert gate.check(cmd, vx, measured) is expected
        if expected:  # after a release the measured angle is the reference again
            gate.release()
            expected_after = self._expected(EnvelopeReference(env), cmd, vx, measured)
            assert gate.admissible(cmd, vx, measured) is expected_after

    def test_gate_edges(self) -> None:
        """Each limit on its own, a micro-radian inside and outside."""
        env = self.envelope()
        lim, step = env.limits, env.max_step_rad
        ref_model = EnvelopeReference(env)
        slow, fast = 0.5 * lim.min_speed_for_lat_limit_mps, 0.9 * lim.max_speed_mps
        gate = SafetyGate(env)
        for sign in (-1.0, 1.0):
            edge = sign * lim.max_angle_rad  # at low speed only the angle limit binds
            assert gate.admissible(edge - sign * 1e-6, slow, edge - sign * 1e-6)
            assert not gate.admissible(edge + sign * 1e-6, slow, edge + sign * 1e-6)
            edge = sign * ref_model.bound(fast)  # at speed the lateral limit binds
            assert gate.admissible(edge - sign * 1e-6, fast, edge)
            assert not gate.admissible(edge + sign * 1e-6, fast, edge)
            assert gate.admissible(sign * (step - 1e-6), 0.0, 0.0)  # the rate limit
            assert not gate.admissible(sign * (step + 1e-6), 0.0, 0.0)
        assert not gate.admissible(0.0, lim.max_speed_mps + 1e-6, 0.0)  # no command above the speed range
        assert gate.admissible(0.0, -lim.max_speed_mps, 0.0)

    def test_gate_rejection_forgets_the_last_command(self) -> None:
        env = self.envelope()
        gate = SafetyGate(env)
        step = env.max_step_rad
        assert gate.check(step, 0.0, 0.0)
        assert not gate.check(math.nan, 0.0, 0.0)
        assert gate.last_sent_rad is None
        # the next command is judged against the measured angle, not the forgotten one
        assert gate.check(-step, 0.0, -step)

    # -- shaping ----------------------------------------------------------------------------

    @contract
    @given(data=st.data())
    def test_shaped_command_never_leaves_the_envelope(self, data: st.DataObject) -> None:
        env = self.envelope()
        ref = EnvelopeReference(env)
        shaper, gate = CommandShaper(env), SafetyGate(env)
        prev: float | None = None  # what the next command must stay within a step of
        measured = math.nan
        for op in data.draw(shaper_ops(env)):
            if op[0] == "reset":
                measured = op[1]
                shaper.reset(measured)
                gate.release()
                prev = measured if math.isfinite(measured) else None
                continue
            _, target, vx = op
            command = shaper.step(target, vx)
            if command is None:  # only when the rate interval around prev cannot reach the bound
                assert prev is None or not ref.speed_ok(vx) or abs(prev) > ref.bound(vx) + ref.step() - TOL
                continue
            assert prev is not None and ref.speed_ok(vx)
            assert math.isfinite(command)
            assert abs(command) <= ref.bound(vx) + TOL
            assert abs(command - prev) <= ref.step() + TOL
            assert gate.check(command, vx, measured), (command, vx, prev)
            # moves as far toward the target as the limits allow, no further
            lo = max(prev - ref.step(), -ref.bound(vx))
            hi = min(prev + ref.step(), ref.bound(vx))
            goal = target if math.isfinite(target) else prev
            assert math.isclose(command, min(max(goal, lo), hi), rel_tol=0, abs_tol=1e-12)
            prev = command

    @contract
    @given(where=st.floats(-1.0, 1.0), target=st.one_of(st.floats(-10, 10), nonfinite), vx=st.floats(-40, 40))
    def test_no_jump_from_the_measured_angle(self, where: float, target: float, vx: float) -> None:
        env = self.envelope()
        ref = EnvelopeReference(env)
        assume(ref.speed_ok(vx))
        measured = where * ref.bound(vx)  # anywhere inside the envelope
        shaper = CommandShaper(env)
        shaper.reset(measured)
        command = shaper.step(target, vx)
        assert command is not None
        assert abs(command - measured) <= ref.step() + TOL

    def test_shaper_without_a_start_gives_no_command(self) -> None:
        shaper = CommandShaper(self.envelope())
        assert shaper.step(0.0, 10.0) is None  # never reset
        shaper.reset(math.nan)
        assert shaper.step(0.0, 10.0) is None
        shaper.reset(0.0)
        assert shaper.step(0.0, math.nan) is None
        assert shaper.step(0.0, 10.0) == 0.0


class TestDefaultSedan(EnvelopeContract):
    def limits(self) -> SteerLimits:
        return SteerLimitsConfig().build()


class TestCommissioningLimits(EnvelopeContract):
    """Tight limits for the first track runs."""

    def limits(self) -> SteerLimits:
        return SteerLimitsConfig(
            max_angle_rad=0.2, max_rate_radps=0.3, max_lat_accel_mps2=3.0, understeer_gradient_radpmps2=0.005
        ).build()


class TestNeutralSteerLongWheelbaseFastLoop(EnvelopeContract):
    """K_us = 0 (pure Ackermann), a van's wheelbase, a 200 Hz loop."""

    period_s = 0.005

    def limits(self) -> SteerLimits:
        return dataclasses.replace(
            SteerLimitsConfig().build(), understeer_gradient_radpmps2=0.0, wheelbase_m=4.5, max_speed_mps=30.0
        )


class TestStepLargerThanTheRange(EnvelopeContract):
    """A 10 Hz loop with a fast actuator: one step spans the whole bound at speed."""

    period_s = 0.1

    def limits(self) -> SteerLimits:
        return SteerLimitsConfig(max_rate_radps=5.0).build()
