"""The held-path certificate (controller/threat.py): what it calls clear and what it does not."""

from __future__ import annotations

import math

import pytest

from controller.threat import HeldPathConfig, held_path

CFG = HeldPathConfig()
L_M, K_US = 2.8, 0.0035  # the envelope's defaults (safety/limits.py)
STRAIGHT = (0.0, 0.0, 0.0, 12.5, 0.0, 0.0)  # X, Y, yaw, vx, vy, r
OBSTACLE_A_M, OBSTACLE_B_M = 5.0, 2.5


def check(x=STRAIGHT, delta_rad=0.0, oy_m=0.0, ox_m=20.0, vel=(0.0, 0.0), mu=0.85, cfg=CFG, oyaw=0.0):  # noqa: ANN001, ANN201
    return held_path(cfg, x, delta_rad, (ox_m, oy_m, oyaw, OBSTACLE_A_M, OBSTACLE_B_M), vel, mu, L_M, K_US)


def test_an_obstacle_on_the_path_is_reached_when_the_straight_path_gets_there() -> None:
    got = check()
    assert not got.clear
    # the centre line reaches the ellipse inflated by the margin at x = 20 - 5.5 m: 1.16 s at 12.5 m/s
    assert got.t_reach_s == pytest.approx((20.0 - OBSTACLE_A_M - CFG.margin_m) / 12.5, abs=CFG.step_s)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_beside_the_path_it_is_clear_only_beyond_the_margin(side: float) -> None:
    edge = OBSTACLE_B_M + CFG.margin_m  # the straight path passes the centre at this lateral distance
    assert check(oy_m=side * (edge + 0.05)).clear
    assert not check(oy_m=side * (edge - 0.05)).clear
    assert check(oy_m=side * (edge - 0.05), cfg=CFG.model_copy(update={"margin_m": 0.3})).clear


def test_steering_towards_an_obstacle_beside_the_path_is_no_clear_path() -> None:
    beside = OBSTACLE_B_M + 1.5
    assert check(oy_m=beside).clear
    # 0.03 rad towards it: curvature 0.009 1/m, 1.2 m across at 16 m
    assert not check(oy_m=beside, delta_rad=0.03).clear
    assert check(oy_m=beside, delta_rad=-0.03).clear  # away from it


def test_the_measured_yaw_rate_counts_until_the_held_angle_takes_over() -> None:
    beside = OBSTACLE_B_M + CFG.margin_m + 0.5  # the straight path passes 0.5 m beyond the margin
    assert check(oy_m=beside).clear
    # yawing at 0.3 rad/s towards it, the wheel already straight: the lag's 0.045 rad of heading
    # take the path 0.7 m across by the obstacle
    assert not check(x=(0.0, 0.0, 0.0, 12.5, 0.0, 0.3), oy_m=beside).clear
    assert check(x=(0.0, 0.0, 0.0, 12.5, 0.0, -0.3), oy_m=beside).clear  # yawing away


def test_a_lead_at_our_speed_is_clear_a_slower_one_is_not() -> None:
    assert check(ox_m=15.0, vel=(12.5, 0.0)).clear
    assert check(ox_m=15.0, vel=(11.0, 0.0)).clear  # closing 1.5 m/s: 9.5 m take 6.3 s, beyond the horizon
    assert not check(ox_m=15.0, vel=(8.0, 0.0)).clear  # closing 4.5 m/s: 2.1 s
    assert not check(ox_m=15.0, vel=(0.0, 0.0)).clear


def test_the_obstacle_frame_velocity_turns_with_the_obstacle() -> None:
    # an obstacle beside the path, turned a quarter: its own x axis points across our path
    # (semi-axes swapped in the track frame), moving along it towards the lane at 3 m/s
    crossing = check(ox_m=20.0, oy_m=6.0, oyaw=-math.pi / 2, vel=(3.0, 0.0))
    assert not crossing.clear
    assert check(ox_m=20.0, oy_m=8.0, oyaw=-math.pi / 2, vel=(-3.0, 0.0)).clear  # moving away


def test_beyond_the_linear_tyre_range_nothing_is_certified() -> None:
    far = OBSTACLE_B_M + 20.0
    # 0.2 rad at 12.5 m/s: steady-state 7.9 m/s^2, above 0.7 x 0.85 g = 5.8
    assert not check(oy_m=far, delta_rad=0.2).clear
    assert check(oy_m=far, delta_rad=0.05).clear
    assert not check(oy_m=far, delta_rad=0.05, mu=0.2).clear  # ice: 1.4 m/s^2 allowed, 2.0 asked


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_input_certifies_nothing(bad: float) -> None:
    far = OBSTACLE_B_M + 20.0
    assert not check(x=(0.0, 0.0, 0.0, bad, 0.0, 0.0), oy_m=far).clear
    assert not check(delta_rad=bad, oy_m=far).clear
    assert not check(oy_m=far, vel=(bad, 0.0)).clear
    assert not check(oy_m=far, mu=bad).clear
    assert not held_path(CFG, STRAIGHT, 0.0, (20.0, far, 0.0, 0.0, OBSTACLE_B_M), (0.0, 0.0), 0.85, L_M, K_US).clear


def test_the_horizon_bounds_what_is_checked() -> None:
    assert check(ox_m=45.0).clear  # the margin reached at 39.5 m: 3.16 s, beyond the 3 s horizon
    assert not check(ox_m=45.0, cfg=CFG.model_copy(update={"horizon_s": 3.5})).clear
