"""Envelope limits: config errors, the lateral limit against independent derivations, defaults."""

import dataclasses
import math
import tomllib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from controller.safety import (
    Envelope,
    SafetyConfig,
    SteerLimits,
    SteerLimitsConfig,
    lat_accel_angle_limit_rad,
    steady_state_lat_accel_mps2,
)

DEFAULTS = SteerLimitsConfig().build()


def _error_locs(exc: ValidationError) -> set[str]:
    return {".".join(str(p) for p in e["loc"]) for e in exc.errors()}


@pytest.mark.parametrize(
    ("section", "loc"),
    [
        ({"limits": {"max_angle_rad": 28.6}}, "limits.max_angle_rad"),  # degrees by mistake
        ({"limits": {"max_rate_radps": -1.0}}, "limits.max_rate_radps"),
        ({"limits": {"max_lat_accel_mps2": float("nan")}}, "limits.max_lat_accel_mps2"),
        ({"limits": {"wheelbase_m": "2.8"}}, "limits.wheelbase_m"),  # a string is not a number
        ({"limits": {"max_angle": 0.5}}, "limits.max_angle"),  # misspelled key
        ({"modes": {"recovery_ticks": 0}}, "modes.recovery_ticks"),
        ({"modes": {"recovery_ticks": 1.5}}, "modes.recovery_ticks"),
        ({"shield": {"grid_points": 40}}, "shield.grid_points"),  # even: no straight-ahead candidate
        ({"shield": {"q_margin": 0.5}}, "shield.q_margin"),  # would tolerate entering the CARS
        ({"shield": {"enabled": "yes"}}, "shield.enabled"),
        ({"shields": {}}, "shields"),
    ],
)
def test_config_errors_name_the_field(section: dict, loc: str) -> None:
    with pytest.raises(ValidationError) as err:
        SafetyConfig.model_validate(section)
    assert loc in _error_locs(err.value)


def test_speed_order_is_checked() -> None:
    with pytest.raises(ValidationError, match="min_speed_for_lat_limit_mps"):
        SteerLimitsConfig(min_speed_for_lat_limit_mps=30.0, max_speed_mps=20.0)


def test_dataclass_validates_like_its_config() -> None:
    good = dataclasses.asdict(DEFAULTS)
    with pytest.raises(ValidationError, match="max_angle_rad"):
        SteerLimits(**{**good, "max_angle_rad": -0.1})
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULTS.max_angle_rad = 1.0  # type: ignore[misc]
    # the dataclass and its config carry the same fields, so build() cannot drop one
    assert {f.name for f in dataclasses.fields(SteerLimits)} == set(SteerLimitsConfig.model_fields)


def test_toml_section_builds() -> None:
    text = """
    [limits]
    max_angle_rad = 0.4
    max_lat_accel_mps2 = 4
    [modes]
    recovery_ticks = 20
    [shield]
    enabled = false
    """
    cfg = SafetyConfig.model_validate(tomllib.loads(text))
    limits = cfg.limits.build()
    assert limits.max_angle_rad == 0.4 and limits.max_lat_accel_mps2 == 4.0
    assert limits.wheelbase_m == SteerLimitsConfig().wheelbase_m  # untouched fields keep defaults
    assert cfg.modes.build().recovery_ticks == 20
    assert cfg.shield.build().enabled is False


@pytest.mark.parametrize("period_s", [0.0, -0.01, 0.2, float("nan")])
def test_envelope_rejects_bad_period(period_s: float) -> None:
    with pytest.raises(ValueError, match="period_s"):
        Envelope(DEFAULTS, period_s)


def test_lateral_limit_matches_turning_geometry() -> None:
    # Independent derivation: steady cornering at a_y on radius R = v^2 / a_y needs the
    # Ackermann angle L / R plus the understeer K_us * a_y.
    for v in (8.0, 12.5, 16.0, 30.0):
        radius = v**2 / DEFAULTS.max_lat_accel_mps2
        expected = DEFAULTS.wheelbase_m / radius + DEFAULTS.understeer_gradient_radpmps2 * DEFAULTS.max_lat_accel_mps2
        assert lat_accel_angle_limit_rad(DEFAULTS, v) == pytest.approx(expected, rel=1e-12)
    # 12.5 m/s, the paper's test speed: about 10 degrees of front-wheel angle
    assert math.degrees(lat_accel_angle_limit_rad(DEFAULTS, 12.5)) == pytest.approx(9.82, abs=0.01)


@given(
    v=st.floats(-40.0, 40.0),
    a_max=st.floats(0.5, 15.0),
    k_us=st.floats(0.0, 0.05),
)
def test_forward_and_inverse_forms_agree(v: float, a_max: float, k_us: float) -> None:
    limits = dataclasses.replace(DEFAULTS, max_lat_accel_mps2=a_max, understeer_gradient_radpmps2=k_us)
    delta = lat_accel_angle_limit_rad(limits, v)
    assert steady_state_lat_accel_mps2(limits, delta, v) == pytest.approx(a_max, rel=1e-12)
    assert steady_state_lat_accel_mps2(limits, -delta, v) == pytest.approx(a_max, rel=1e-12)


def test_bound_shape() -> None:
    env = Envelope(DEFAULTS, 0.01)
    speeds = np.linspace(0.0, 40.0, 4001)
    forward = np.array([env.angle_bound_rad(v) for v in speeds])
    reverse = np.array([env.angle_bound_rad(-v) for v in speeds])
    assert np.all(forward <= DEFAULTS.max_angle_rad) and np.all(forward > 0.0)
    np.testing.assert_array_equal(forward, reverse)  # reversing does not change the limit
    assert np.all(np.diff(forward) <= 0.0)  # never looser at higher speed
    assert forward[0] == DEFAULTS.max_angle_rad
    for v in (float("nan"), float("inf"), -float("inf"), 40.001, 1e300):
        assert env.angle_bound_rad(v) is None
    assert not env.admits_angle(0.0, float("nan"))
    assert not env.admits_angle(float("nan"), 10.0)


def test_default_bound_follows_plausible_acceleration() -> None:
    # docs/safety.md: at the defaults, 5.5 m/s^2 of acceleration never shrinks the bound by
    # more than one rate step per tick, so shaping never runs out of room in real driving.
    env = Envelope(DEFAULTS, 0.01)
    speeds = np.linspace(0.0, 39.0, 39001)

    def worst_shrink(accel_mps2: float) -> float:
        dv = accel_mps2 * env.period_s
        return max(env.angle_bound_rad(v) - env.angle_bound_rad(v + dv) for v in speeds)

    assert worst_shrink(5.5) <= env.max_step_rad
    assert worst_shrink(11.0) > env.max_step_rad  # not vacuous: twice that does outrun the rate limit
