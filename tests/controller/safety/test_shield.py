"""CARS shield with synthetic Q_h functions whose least-unsafe angle is known in closed form."""

from __future__ import annotations

import abc
import math

import numpy as np
import pytest
from numpy.typing import NDArray

from controller.safety import CarsShield, ShieldParams

BOUND = 0.2  # rad: the envelope's angle bound at the current speed in these tests
N = 41


class CountingQh:
    """Wraps a Q_h of the angle; counts calls and remembers what it was given."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.calls = 0
        self.seen: list[NDArray[np.float64]] = []

    def __call__(self, angles: NDArray[np.float64]) -> NDArray[np.float64]:
        self.calls += 1
        self.seen.append(angles)
        return self.fn(np.array(angles))


class ShieldCase(abc.ABC):
    """Each case gives a synthetic Q_h and where its minimum over the grid lies."""

    margin = 0.0

    @abc.abstractmethod
    def q_h(self, angles: NDArray[np.float64]) -> NDArray[np.float64]: ...

    @abc.abstractmethod
    def best_angle(self, target_rad: float) -> float:
        """The least-unsafe grid angle, found here by the case's own reasoning."""

    unsafe_targets: tuple[float, ...]  # blended targets the shield must replace
    kept_targets: tuple[float, ...]  # blended targets it must keep

    def shield(self) -> CarsShield:
        return CarsShield(ShieldParams(enabled=True, q_margin=self.margin, q_tie=0.0, grid_points=N))

    def grid(self) -> NDArray[np.float64]:
        return np.linspace(-BOUND, BOUND, N)

    def test_replaces_an_unsafe_target_by_the_least_unsafe_angle(self) -> None:
        shield = self.shield()
        assert self.unsafe_targets
        for target in self.unsafe_targets:
            q = CountingQh(self.q_h)
            result = shield.apply(target, BOUND, q)
            assert q.calls == 1
            assert result.replaced and not result.error
            assert result.target_rad == pytest.approx(self.best_angle(target), abs=1e-12)
            assert result.q_target == pytest.approx(float(self.q_h(np.array([target]))[0]))
            assert result.q_best <= result.q_target
            best = shield.least_unsafe(target, BOUND, CountingQh(self.q_h))  # the plain argmin, its Q_h beside it
            assert (best.q_target, best.q_best) == (result.q_target, result.q_best) and not best.replaced

    def test_keeps_a_target_that_is_safe_or_already_least_unsafe(self) -> None:
        shield = self.shield()
        assert self.kept_targets
        for target in self.kept_targets:
            result = shield.apply(target, BOUND, CountingQh(self.q_h))
            assert not result.replaced and not result.error
            assert result.target_rad == target

    def test_candidates_are_the_target_then_the_envelope_grid(self) -> None:
        shield = self.shield()
        q = CountingQh(self.q_h)
        shield.apply(0.05, BOUND, q)
        shield.apply(-0.07, 0.5 * BOUND, q)
        first, second = q.seen
        assert first is second  # one pre-allocated buffer, not a new array per tick
        assert not first.flags.writeable  # Q_h cannot scribble on the shield's grid
        assert first.shape == (shield.batch_size,) == (N + 1,)
        np.testing.assert_allclose(second, np.concatenate([[-0.07], np.linspace(-0.5 * BOUND, 0.5 * BOUND, N)]))
        assert 0.0 in second[1:]  # straight ahead is always a candidate
        np.testing.assert_array_equal(second[1:], -second[1:][::-1])  # left and right alike


class TestBowl(ShieldCase):
    """Q_h = (delta - 0.13)^2 - 0.001: only angles within 0.0316 rad of 0.13 are outside the CARS."""

    def q_h(self, angles):
        return (angles - 0.13) ** 2 - 0.001

    def best_angle(self, target_rad):
        grid = self.grid()
        return float(grid[np.argmin(np.abs(grid - 0.13))])  # the grid point nearest the bowl's bottom

    unsafe_targets = (-0.2, 0.0, 0.05, 0.18)
    kept_targets = (0.13, 0.11, 0.15)


class TestBowlOutsideTheEnvelope(ShieldCase):
    """The safest angle (0.35 rad) is beyond the bound: the shield goes to the edge, not beyond."""

    def q_h(self, angles):
        return 2.0 * (angles - 0.35) ** 2 - 0.01

    def best_angle(self, target_rad):
        return BOUND

    unsafe_targets = (-0.1, 0.0, 0.15)
    kept_targets = (BOUND,)  # unsafe, but already the least unsafe admissible angle


class TestEverythingUnsafePlateau(ShieldCase):
    """Q_h flat at 0.5 except a dent that the blended target may already sit in."""

    def q_h(self, angles):
        return np.where(np.abs(angles + 0.1) < 0.011, 0.2, 0.5)

    def best_angle(self, target_rad):
        grid = self.grid()
        dent = grid[np.abs(grid + 0.1) < 0.011]  # -0.11, -0.1, -0.09: equal Q_h, nearest the target wins
        return float(dent[np.argmin(np.abs(dent - target_rad))])

    unsafe_targets = (0.2, -0.2, -0.05)
    # in the dent itself: still unsafe, but no grid angle is better, so the target stays
    kept_targets = (-0.1, -0.105)


class TestNegativeMargin(ShieldCase):
    """A buffer: act as soon as Q_h exceeds -0.05, before the CARS itself."""

    margin = -0.05

    def q_h(self, angles):
        return -0.1 + angles  # steering right (negative) is safer

    def best_angle(self, target_rad):
        return -BOUND

    unsafe_targets = (0.06, 0.1)  # Q_h -0.04 and 0.0
    kept_targets = (0.04, -0.1)  # Q_h -0.06 and -0.2


@pytest.mark.parametrize(
    ("fn", "why"),
    [
        (lambda a: np.full(a.shape, np.nan), "NaN"),
        (lambda a: np.where(a > 0.1, np.inf, 0.0), "inf on part of the grid"),
        (lambda a: np.zeros(a.shape[0] - 1), "one value short"),
        (lambda a: np.float64(0.0), "a scalar"),
        (lambda a: 1 / 0, "raises"),
        (lambda a: "not numbers", "not numeric"),
        (lambda a: [None] * a.shape[0], "objects of the right length"),
    ],
)
def test_a_broken_q_h_is_an_error_not_a_decision(fn, why: str) -> None:
    shield = CarsShield(ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=N))
    result = shield.apply(0.05, BOUND, fn)
    assert result.error, why
    assert not result.replaced and result.target_rad == 0.05


def test_q_h_never_sees_an_angle_outside_the_envelope() -> None:
    shield = CarsShield(ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=N))
    q = CountingQh(lambda a: (a - 0.1) ** 2 + 0.1)
    result = shield.apply(1e300, BOUND, q)  # an absurd but finite blended target
    assert np.all(np.abs(q.seen[0]) <= BOUND) and q.seen[0][0] == BOUND
    assert result.replaced and result.q_target == pytest.approx((BOUND - 0.1) ** 2 + 0.1)
    assert shield.apply(-1e300, BOUND, q).q_target == pytest.approx((-BOUND - 0.1) ** 2 + 0.1)


def test_column_output_of_an_onnx_model_is_accepted() -> None:
    shield = CarsShield(ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=N))
    result = shield.apply(0.0, BOUND, lambda a: ((a - 0.1) ** 2 + 0.1)[:, None])  # shape [n, 1]
    assert result.replaced and not result.error
    assert result.target_rad == pytest.approx(0.1)


@pytest.mark.parametrize("target", [0.08, -0.08, 0.3, -0.3])
def test_a_two_way_tie_goes_to_the_angle_nearest_the_target(target: float) -> None:
    """Obstacle dead ahead: Q_h symmetric, its grid minimum a tie at +-0.1 rad (both exactly on the
    41-point grid over +-0.2). A target of +0.08 must steer to +0.1, never across to -0.1."""
    shield = CarsShield(ShieldParams(enabled=True, q_margin=0.0, q_tie=0.0, grid_points=N))

    def dead_ahead(angles):  # the minimum only at +-0.1 (both 0.0), everything else above it
        a = np.abs(np.asarray(angles))
        return np.where(np.isclose(a, 0.1, atol=1e-12), 0.0, 0.01 + (a - 0.1) ** 2)

    result = shield.apply(target, BOUND, dead_ahead)
    assert not result.error and result.q_best == 0.0
    assert result.replaced and result.target_rad == pytest.approx(math.copysign(0.1, target), abs=1e-15)
    best = shield.least_unsafe(target, BOUND, dead_ahead)
    assert best.target_rad == pytest.approx(math.copysign(0.1, target), abs=1e-15)


@pytest.mark.parametrize("margin", [0.0, -0.5])
def test_q_h_equal_to_the_margin_keeps_the_target_one_step_above_replaces_it(margin: float) -> None:
    shield = CarsShield(ShieldParams(enabled=True, q_margin=margin, q_tie=0.0, grid_points=N))
    target = 0.05

    def q_at(q_target: float):
        def q_h(angles):
            out = margin - 1.0 + (np.asarray(angles) + 0.1) ** 2  # the grid safer than the target, best -0.1
            out[0] = q_target
            return out
        return q_h

    assert not shield.apply(target, BOUND, q_at(margin)).replaced
    assert not shield.apply(target, BOUND, q_at(math.nextafter(margin, -math.inf))).replaced
    above = shield.apply(target, BOUND, q_at(math.nextafter(margin, math.inf)))
    assert above.replaced and above.target_rad == pytest.approx(-0.1, abs=1e-15)


def _tied(q_tie: float) -> CarsShield:
    return CarsShield(ShieldParams(enabled=True, q_margin=0.0, q_tie=q_tie, grid_points=N))


def _ramp(angles):
    """Everything inside the CARS, Q_h rising to the left by 0.1 per rad: the best is the right bound (0.05 at -0.2)."""
    return 0.07 + 0.1 * np.asarray(angles)


def test_a_blend_within_q_tie_of_the_best_is_kept():
    # the blend at +0.1: Q 0.08, the best 0.05: 0.03 apart, within a tie of 0.03 (the traced case: a standing
    # car beside the obstacle, every angle 0.006-0.035 and the plain argmin at full lock against the driver)
    kept = _tied(0.031).apply(0.1, BOUND, _ramp)
    assert not kept.replaced and kept.target_rad == 0.1 and kept.q_best == pytest.approx(0.05)
    plain = _tied(0.0).apply(0.1, BOUND, _ramp)
    assert plain.replaced and plain.target_rad == pytest.approx(-BOUND)


def test_beyond_q_tie_the_shield_takes_the_nearest_of_the_least_unsafe():
    # tie 0.01: the least unsafe are Q <= 0.06, the grid angles <= -0.1; the nearest to a +0.15 blend is -0.1
    result = _tied(0.01).apply(0.15, BOUND, _ramp)
    assert result.replaced and result.target_rad == pytest.approx(-0.1, abs=1e-12)
    # a wider tie reaches further towards the blend: Q <= 0.07 is every angle <= 0
    assert _tied(0.02).apply(0.15, BOUND, _ramp).target_rad == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("tie", [0.012, 0.045])
def test_q_h_exactly_q_tie_above_the_best_keeps_the_blend_one_step_above_replaces_it(tie: float):
    shield = _tied(tie)

    def q_at(q_target: float):
        def q_h(angles):
            out = 0.2 + (np.asarray(angles) + 0.1) ** 2  # all inside the CARS, the best 0.2 at -0.1
            out[0] = q_target
            return out
        return q_h

    level = 0.2 + tie
    assert not shield.apply(0.15, BOUND, q_at(level)).replaced
    above = shield.apply(0.15, BOUND, q_at(math.nextafter(level, math.inf)))
    # the least unsafe grid angles are (a + 0.1)^2 <= tie; the nearest to the blend at 0.15 is the largest of them
    grid = np.linspace(-BOUND, BOUND, N)
    expected = grid[grid <= math.sqrt(tie) - 0.1].max()  # 0.0 for 0.012, 0.11 for 0.045
    assert above.replaced and above.target_rad == pytest.approx(expected, abs=1e-12)


def test_the_shipped_q_tie_stays_below_the_shipped_q_h_error():
    """The tie is the networks' resolution: retrained networks whose held-out error near the boundary falls
    below the configured tie would let the shield ignore differences they do resolve."""
    import json

    import tomllib

    from controller.resources import models_dir
    from controller.safety.shield import ShieldConfig

    manifest = json.loads((models_dir() / "manifest.json").read_text(encoding="utf-8"))
    mae = manifest["qh"]["training"]["validation"]["qh_val_mae_near_boundary"]
    from pathlib import Path

    deployed = tomllib.loads((Path(__file__).resolve().parents[3] / "deploy" / "controller.toml").read_text(encoding="utf-8"))
    assert 0.0 < ShieldConfig().q_tie <= mae and deployed["safety"]["shield"]["q_tie"] == ShieldConfig().q_tie
