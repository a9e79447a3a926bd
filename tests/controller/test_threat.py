"""The held-path certificate (controller/threat.py): what it calls clear and what it does not."""

from __future__ import annotations

import math

import pytest

from controller.threat import HeldPath, HeldPathConfig, PathScene, clearer_than, held_path, path_escape, path_floor, turning_away

CFG = HeldPathConfig()
L_M, K_US = 2.8, 0.0035  # the envelope's defaults (safety/limits.py)
STRAIGHT = (0.0, 0.0, 0.0, 12.5, 0.0, 0.0)  # X, Y, yaw, vx, vy, r
OBSTACLE_A_M, OBSTACLE_B_M = 5.0, 2.5


def check(x=STRAIGHT, delta_rad=0.0, oy_m=0.0, ox_m=20.0, vel=(0.0, 0.0), mu=0.85, cfg=CFG, oyaw=0.0):  # noqa: ANN001, ANN201
    return held_path(cfg, scene(x, ox_m, oy_m, oyaw, vel, mu), delta_rad)


def scene(x, ox_m, oy_m, oyaw, vel, mu, a_m=OBSTACLE_A_M, b_m=OBSTACLE_B_M) -> PathScene:  # noqa: ANN001
    return PathScene(x, (ox_m, oy_m, oyaw, a_m, b_m), vel, mu, L_M, K_US)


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
    assert not held_path(CFG, scene(STRAIGHT, 20.0, far, 0.0, (0.0, 0.0), 0.85, a_m=0.0), 0.0).clear


def test_the_horizon_bounds_what_is_checked() -> None:
    assert check(ox_m=45.0).clear  # the margin reached at 39.5 m: 3.16 s, beyond the 3 s horizon
    assert not check(ox_m=45.0, cfg=CFG.model_copy(update={"horizon_s": 3.5})).clear


CREEP = (0.0, 0.0, 0.0, 3.0, 0.0, 0.0)  # a braking driver's creep towards the obstacle


def test_at_a_creep_a_larger_angle_away_passes_further_off_and_a_smaller_one_less() -> None:
    # 3 m/s, the obstacle 5 m ahead and 0.5 m to the right: 0.35 rad left clears by the model, 0.15 reaches it
    wide, narrow = (check(x=CREEP, delta_rad=d, oy_m=-0.5, ox_m=5.0 + OBSTACLE_A_M) for d in (0.35, 0.15))
    assert wide.clear and not narrow.clear
    assert clearer_than(wide, narrow) and not clearer_than(narrow, wide)
    wider = check(x=CREEP, delta_rad=0.45, oy_m=-0.5, ox_m=5.0 + OBSTACLE_A_M)
    assert clearer_than(wider, wide) and not clearer_than(wide, wider)  # both clear: the smaller h_max
    nearer = check(x=CREEP, delta_rad=0.0, oy_m=-0.5, ox_m=5.0 + OBSTACLE_A_M)
    assert clearer_than(narrow, nearer)  # both reach it: the later reach
    assert not clearer_than(narrow, narrow)


def test_an_untrusted_path_is_never_the_clearer() -> None:
    fast = check(x=STRAIGHT, delta_rad=0.3)  # 12.5 m/s, 0.3 rad: beyond the linear tyre range
    assert not math.isfinite(fast.h_max)
    slow = check()
    assert not clearer_than(fast, slow) and not clearer_than(slow, fast)
    assert not clearer_than(HeldPath(True, -1.0, math.inf), HeldPath(False, math.inf, 0.0))


@pytest.mark.parametrize("threshold_rad", [0.05, 0.2, 0.31, 0.399])
def test_the_path_floor_is_the_smallest_clear_weight(threshold_rad: float) -> None:
    u_d, u_m, g0 = 0.0, 0.4, 0.1  # clear from threshold_rad up: weights from threshold / 0.4 on
    calls: list[float] = []

    def clear(d: float) -> bool:
        calls.append(d)
        return d >= threshold_rad

    g = path_floor(g0, u_m, u_d, clear)
    g_exact = max(g0, threshold_rad / u_m)
    assert clear(u_d + g * (u_m - u_d))  # what it returns is a weight tested clear
    assert g_exact <= g <= g_exact + (1.0 - g0) / 64 + 1e-12  # and no more than one bisection step above the least
    assert len(calls) <= 2 + 6 + 1


def test_the_path_floor_leaves_a_clear_blend_and_an_unclear_machine_alone() -> None:
    assert path_floor(0.3, 0.4, 0.0, lambda d: d >= 0.1) == 0.3  # the blend, 0.12 rad, is clear already
    assert path_floor(0.3, 0.4, 0.0, lambda d: d >= 0.45) == 0.3  # u_m itself does not clear: nothing to gain
    assert path_floor(0.3, -0.4, 0.0, lambda d: d <= -0.3) == pytest.approx(0.75, abs=0.7 / 64)  # the other side
    assert path_floor(1.0, 0.4, 0.0, lambda d: False) == 1.0
    for bad in (math.nan, math.inf):
        assert path_floor(bad, 0.4, 0.0, lambda d: True) is bad
        assert path_floor(0.3, bad, 0.0, lambda d: True) == 0.3
        assert path_floor(0.3, 0.4, bad, lambda d: True) == 0.3


def test_at_a_creep_the_path_floor_turns_the_blend_clear() -> None:
    # the driver holds 0.0 rad into the obstacle 5 m ahead, the machine asks 0.45 rad (clear, above)
    def clear(d: float) -> bool:
        return check(x=CREEP, delta_rad=d, oy_m=-0.5, ox_m=5.0 + OBSTACLE_A_M).clear

    g = path_floor(0.1, 0.45, 0.0, clear)
    assert 0.1 < g < 1.0 and clear(0.45 * g) and not clear(0.45 * (g - 0.9 / 32))


@pytest.mark.parametrize("edge_rad", [0.5, -0.5])
def test_the_path_escape_is_the_nearest_clear_angle_on_the_way_to_the_edge(edge_rad: float) -> None:
    u_from = 0.1 * math.copysign(1.0, edge_rad)
    start = abs(0.37 * edge_rad / 0.5)  # clear from here on, outwards

    def clear(d: float) -> bool:
        return abs(d) >= start and d * edge_rad > 0.0

    got = path_escape(u_from, (edge_rad, -edge_rad), clear)
    assert clear(got) and abs(got) - start <= abs(edge_rad - u_from) / 32 + 1e-12
    assert path_escape(u_from, (edge_rad, -edge_rad), lambda d: False) == u_from  # neither bound clears: unchanged


@pytest.mark.parametrize("edge_rad", [0.5, -0.5])
def test_where_only_the_other_bound_clears_the_path_escape_crosses_to_it(edge_rad: float) -> None:
    u_from = 0.1 * math.copysign(1.0, edge_rad)  # on the machine's side, whose bound does not clear
    start = 0.3  # clear from 0.3 rad on towards the other side

    def clear(d: float) -> bool:
        return -d * edge_rad / 0.5 >= start

    got = path_escape(u_from, (edge_rad, -edge_rad), clear)
    assert clear(got) and got * edge_rad < 0.0 and abs(got) - start <= abs(edge_rad + u_from) / 32 + 1e-12
    assert path_escape(u_from, (edge_rad, -edge_rad), lambda d: d == edge_rad) == edge_rad  # its own side first


def test_at_a_creep_the_path_escape_widens_a_too_small_angle() -> None:
    def clear(d: float) -> bool:  # the creep above: 0.35 rad clears, 0.15 does not
        return check(x=CREEP, delta_rad=d, oy_m=-0.5, ox_m=5.0 + OBSTACLE_A_M).clear

    got = path_escape(0.15, (0.5, -0.5), clear)
    assert 0.15 < got < 0.35 and clear(got) and not clear(got - 0.35 / 32)


def away(x=STRAIGHT, delta_rad=0.0, oy_m=0.0, ox_m=20.0, vel=(0.0, 0.0), mu=0.85, cfg=CFG, oyaw=0.0):  # noqa: ANN001, ANN201
    return turning_away(cfg, scene(x, ox_m, oy_m, oyaw, vel, mu), delta_rad)


def test_turning_away_hard_from_an_obstacle_the_course_passes_is_certified_beyond_the_linear_range() -> None:
    beside = OBSTACLE_B_M + CFG.margin_m + 0.5  # left of the course line, 0.5 m beyond the margin
    swerve = (0.0, 0.0, 0.0, 12.5, 0.0, -0.5)  # yawing right at 0.5 rad/s: 6.3 m/s^2, beyond 0.7 x 0.85 g
    assert not check(x=swerve, delta_rad=-0.2, oy_m=beside).clear  # the held path claims nothing there
    assert away(x=swerve, delta_rad=-0.2, oy_m=beside)
    assert not away(x=swerve, delta_rad=-0.2, oy_m=beside - 0.6)  # the inflated ellipse reaches the course line
    assert not away(x=swerve, delta_rad=0.2, oy_m=beside)  # steering back towards it
    assert not away(x=(0.0, 0.0, 0.0, 12.5, 0.0, 0.5), delta_rad=-0.2, oy_m=beside)  # still yawing towards it


def test_the_course_line_is_the_velocitys_not_the_headings() -> None:
    beside = OBSTACLE_B_M + CFG.margin_m + 0.5
    assert away(oy_m=beside)
    # heading straight, sliding left at 1 m/s: the course points 0.08 rad left, across the obstacle at 20 m
    assert not away(x=(0.0, 0.0, 0.0, 12.5, 1.0, 0.0), oy_m=beside)
    # the heading turned 0.1 rad right: the obstacle 20 m ahead is 2 m further off that line
    assert away(x=(0.0, 0.0, -0.1, 12.5, 0.0, 0.0), oy_m=beside - 1.5)


def test_a_slight_angle_towards_the_obstacle_counts_its_whole_drift_over_the_horizon() -> None:
    # 0.003 rad towards it: kappa 1.1e-3 1/m, s = 37.5 m: 0.75 m of drift, more than the 0.5 m spare
    beside = OBSTACLE_B_M + CFG.margin_m + 0.5
    assert away(oy_m=beside, delta_rad=0.001)
    assert not away(oy_m=beside, delta_rad=0.003)


def test_a_held_angle_that_may_turn_the_car_half_round_within_the_horizon_is_not_certified() -> None:
    beside = OBSTACLE_B_M + CFG.margin_m + 0.5
    # 0.4 rad: at the speed where friction and the kinematic curvature meet (7.6 m/s at mu 0.85) the
    # course turns at 1.09 rad/s, 3.3 rad in 3 s: it could come round again, whatever the speed now
    assert not away(x=(0.0, 0.0, 0.0, 8.0, 0.0, -0.5), delta_rad=-0.4, oy_m=beside)
    assert away(x=(0.0, 0.0, 0.0, 8.0, 0.0, -0.5), delta_rad=-0.3, oy_m=beside)  # 0.94 rad/s: 2.8 rad


def test_an_obstacle_moving_towards_the_course_line_must_keep_clear_of_it_over_the_horizon() -> None:
    beside = OBSTACLE_B_M + CFG.margin_m + 2.0
    assert away(oy_m=beside, vel=(0.0, -0.6))  # 1.8 m closer after 3 s: still 0.2 m clear
    assert not away(oy_m=beside, vel=(0.0, -0.7))
    assert away(oy_m=beside, vel=(0.0, 3.0))  # moving away


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_turning_away_certifies_nothing_on_non_finite_input(bad: float) -> None:
    far = OBSTACLE_B_M + 20.0
    assert away(oy_m=far)
    assert not away(x=(0.0, 0.0, 0.0, bad, 0.0, 0.0), oy_m=far)
    assert not away(delta_rad=bad, oy_m=far)
    assert not away(oy_m=far, vel=(bad, 0.0))
    assert not away(oy_m=far, mu=bad)
