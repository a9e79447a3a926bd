import itertools

import numpy as np
import pytest
from pydantic import ValidationError

from training.sim import vehicle
from training.sim.driver import (
    ROBUSTNESS_RANGES,
    DriverModel,
    DriverParams,
    Obstacle,
    Phase,
    course_meets_envelope,
    envelope_scale,
    tangent_preview,
)
from training.sim.vh_proxy import GeometricVh

DT = 0.01
LIMITS = (-8000.0, 3000.0)
# linear, noise-free driver: no saturation or rate limit in the way of the dynamics under test
LINEAR = dict(sigma_rad=0.0, max_steer_rad=0.7, max_steer_rate_radps=10.0)


def far_obstacle(n):
    return Obstacle(np.tile([1e4, 0.0], (n, 1)), np.zeros(n), np.full(n, 8.0), np.full(n, 5.0))


def make(params, n=1, vh=-10.0, seeds=0):
    vh_fn = vh if callable(vh) else (lambda f: np.full(f.shape[:-1], vh))
    d = DriverModel(params, n, DT, vh_fn, seeds, LIMITS)
    x = np.zeros((n, 6))
    x[:, 3] = 12.5
    d.reset(x, 12.5)
    return d, x


# -- parameters ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [("t_m_s", -0.1), ("t_m_s", 2.0), ("t_n2_s", 0.0), ("k_lambda", 0.0), ("sigma_rad", -1e-3), ("l_s_m", 0.1),
     ("max_steer_rad", 1.2), ("alpha_vd", 0.0), ("speed_kp_nm_per_mps", -1.0), ("preferred_side", "up")],
)  # fmt: skip
def test_nonsense_parameters_fail_naming_the_field(field, value):
    with pytest.raises(ValidationError, match=field):
        DriverParams(**{field: value})


def test_parameter_cross_checks_and_unknown_fields():
    with pytest.raises(ValidationError, match="lambda_min"):
        DriverParams(lambda_min=2.0, lambda_max=1.5)
    with pytest.raises(ValidationError, match="t_m"):
        DriverParams(t_m=0.3)  # typo of t_m_s
    assert DriverParams(t_m_s=0.75).t_m_s == 0.75  # the slow end of the robustness range


def test_robustness_ranges_are_valid_parameters():
    for name, (lo, hi) in ROBUSTNESS_RANGES.items():
        assert lo < hi
        DriverParams(**{name: lo})
        DriverParams(**{name: hi})


# -- neuromuscular lead-lag and delay line -------------------------------------------------------


@pytest.mark.parametrize("t1, t2", [(0.3, 0.1), (0.05, 0.2), (0.0, 0.15), (0.2, 0.2)])
def test_lead_lag_step_response_matches_the_continuous_one(t1, t2):
    """A preview-angle step (the car put 0.5 m right of the lane) through G(s) with T_m = 0:
    at the samples the ZOH discretisation equals k*theta*(1 + (T1/T2 - 1) exp(-t/T2))."""
    k = 0.35
    d, x = make(DriverParams(t_m_s=0.0, t_n1_s=t1, t_n2_s=t2, k_steer=k, **LINEAR))
    x[0, 1] = -0.5
    theta = np.arctan(0.5 / 25.0)
    t = np.arange(200) * DT
    delta = np.array([d.step(x, far_obstacle(1), [False], [0.5]).u_d[0, 0] for _ in t])
    expected = k * theta * (1.0 + (t1 / t2 - 1.0) * np.exp(-t / t2))
    np.testing.assert_allclose(delta, expected, rtol=1e-12, atol=1e-15)


def test_delay_line_delays_each_episode_by_its_own_t_m():
    """A preview-angle ramp theta = c*t (the car's yaw turning away from the lane) arrives at
    the wheels T_m later; fractional delays interpolate, which is exact for a ramp."""
    tms = [0.0, 0.1, 0.255, 0.75]
    params = [DriverParams(t_m_s=tm, t_n1_s=0.1, t_n2_s=0.1, k_steer=1.0, **LINEAR) for tm in tms]
    d, x = make(params, n=len(tms))
    c = 0.05
    out = []
    for k in range(150):
        x[:, 2] = -c * k * DT
        out.append(d.step(x, far_obstacle(4), np.zeros(4, bool), np.full(4, 0.5)).u_d[:, 0])
    out = np.array(out)
    t = np.arange(150) * DT
    for i, tm in enumerate(tms):
        expected = c * np.maximum(t - tm, 0.0)
        settled = t >= tm + DT  # before that the line still holds the pre-filled cruise value
        np.testing.assert_allclose(out[settled, i], expected[settled], atol=1e-12)
        assert np.all(out[t < tm, i] == 0.0)


# -- collision-phase geometry -------------------------------------------------------------------


def test_tangent_preview_touches_the_scaled_ellipse_once():
    rng = np.random.default_rng(1)
    n = 300
    x, y = rng.uniform(-40, -9, n), rng.uniform(-4, 4, n)
    yaw = rng.normal(0, 0.3, n)
    lam = rng.uniform(0.5, 1.6, n)
    side = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    a, b = 8.0 * lam, 5.0 * lam
    outside = (x / a) ** 2 + (y / b) ** 2 > 1.0
    theta = tangent_preview(x, y, yaw, 8.0, 5.0, lam, side, -1.0)
    # the sight line is tangent: the ray meets the scaled ellipse with a zero discriminant
    ux, uy = np.cos(theta + yaw), np.sin(theta + yaw)
    qa = (ux / a) ** 2 + (uy / b) ** 2
    qb = 2 * (x * ux / a**2 + y * uy / b**2)
    qc = (x / a) ** 2 + (y / b) ** 2 - 1
    disc = qb**2 - 4 * qa * qc
    np.testing.assert_allclose(disc[outside] / (qb[outside] ** 2), 0.0, atol=1e-9)
    # ... and forward, touching on the chosen side
    s_touch = -qb / (2 * qa)
    assert np.all(s_touch[outside] > 0)
    y_touch = y + s_touch * uy
    assert np.all((side * y_touch)[outside] > 0)


def test_inside_the_envelope_the_driver_follows_its_contour():
    x, y, lam = -6.0, 2.0, 1.5  # inside the 12 x 7.5 envelope
    theta = tangent_preview(x, y, 0.0, 8.0, 5.0, lam, 1.0, -1.0)
    direction = np.array([np.cos(theta), np.sin(theta)])
    gradient = np.array([x / 8.0**2, y / 5.0**2])
    assert direction @ gradient == pytest.approx(0.0, abs=1e-12)
    assert direction[0] > 0 and direction[1] > 0  # forward and out to the left
    # continuous at the envelope: just outside, the tangent direction is the same
    t = np.arctan2(y / 5.0, x / 8.0)
    on = np.array([8.0 * lam * np.cos(t), 5.0 * lam * np.sin(t)])
    just_in = tangent_preview(*(on * 0.9999), 0.0, 8.0, 5.0, lam, 1.0, -1.0)
    just_out = tangent_preview(*(on * 1.0001), 0.0, 8.0, 5.0, lam, 1.0, -1.0)
    assert just_in == pytest.approx(just_out, abs=0.03)


def test_envelope_scale_follows_eq_15_and_never_shrinks_towards_the_cars():
    assert envelope_scale(0.9, -10.0, 15.0, 0.5, 1.6) == pytest.approx(1.35)
    assert envelope_scale(0.9, -20.0, 15.0, 0.5, 1.6) == pytest.approx(0.675)
    assert envelope_scale(0.1, -20.0, 15.0, 0.5, 1.6) == 0.5
    vh = np.linspace(-30.0, 5.0, 500)
    lam = envelope_scale(0.6, vh, 15.0, 0.5, 1.6)
    assert np.all(np.diff(lam) >= 0.0) and lam[-1] == 1.6
    assert envelope_scale(0.6, 0.0, 15.0, 0.5, 1.6) == 1.6
    assert envelope_scale(0.6, np.nan, 15.0, 0.5, 1.6) == 1.6


# -- phases, side, longitudinal --------------------------------------------------------------------


def test_phases_switch_once_at_perception_and_at_the_widest_point():
    d, x = make(DriverParams(**LINEAR))
    obs = Obstacle(np.array([[30.0, 0.0]]), np.zeros(1), np.array([8.0]), np.array([5.0]))
    assert d.step(x, obs, [False], [0.5]).phase[0] == Phase.CRUISE
    x[0, 0] = 10.0
    out = d.step(x, obs, [True], [0.5])
    assert out.phase[0] == Phase.COLLISION and out.theta_rad[0] > 0.0  # left by default
    assert np.isfinite(out.lambda_[0])
    x[0, :2] = [30.5, 6.0]
    assert d.step(x, obs, [True], [0.5]).phase[0] == Phase.RECOVERY
    x[0, :2] = [25.0, 6.0]  # back before the centre: no way back
    out = d.step(x, obs, [True], [0.5])
    assert out.phase[0] == Phase.RECOVERY and np.isnan(out.lambda_[0])


def test_course_meets_envelope_looks_along_the_heading_line_ahead():
    a, b = 8.0, 5.0
    x = np.array([-30.0, -30.0, -30.0, -30.0, 20.0, 1.0, -30.0])
    y = np.array([0.0, 4.9, 5.1, -12.0, 0.0, 1.0, -12.0])
    yaw = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.arctan2(12.0, 30.0)])
    meets = course_meets_envelope(x, y, yaw, a, b)
    # on the axis; just inside / just outside the semi-axis; far beside; behind it going away;
    # inside it; far beside but heading at its centre
    assert meets.tolist() == [True, True, False, False, False, True, True]


def test_an_obstacle_off_the_drivers_course_leaves_him_in_his_lane():
    """Seen 12 m beside the lane (beyond lambda_max * b = 8 m), the obstacle does not start the
    evasion: no phase change, no steering towards it, no braking; one on the course does."""
    obs = Obstacle(np.array([[40.0, -12.0], [40.0, 0.0]]), np.zeros(2), np.full(2, 8.0), np.full(2, 5.0))
    d, x = make([DriverParams(t_m_s=0.0, **LINEAR)] * 2, n=2, vh=-2.0)
    out = d.step(x, obs, np.ones(2, bool), np.full(2, 0.3))
    assert out.phase.tolist() == [Phase.CRUISE, Phase.COLLISION]
    assert out.theta_rad[0] == 0.0 and out.v_target_mps[0] == 12.5
    assert out.theta_rad[1] > 0.0 and out.v_target_mps[1] == 0.0  # left, and braking (V_h above -3)


def test_evading_he_never_steers_towards_the_obstacle_beyond_his_lane():
    """A low-insight driver (small lambda) beside an obstacle that his course meets: eqs 13-15's
    tangent to the small envelope lies on the obstacle's side of him; he keeps his lane instead."""
    obs = Obstacle(np.array([[20.0, -6.0]]), np.zeros(1), np.array([8.0]), np.array([5.0]))
    d, x = make(DriverParams(t_m_s=0.0, lambda_min=0.5, k_lambda=1.0, **LINEAR), vh=-10.0)
    out = d.step(x, obs, [True], [0.3])  # lambda = 1 * 0.3 / 10 -> lambda_min 0.5
    assert out.phase[0] == Phase.COLLISION
    raw = tangent_preview(-20.0, 6.0, 0.0, 8.0, 5.0, 0.5, 1.0, -1.0)
    assert raw < 0.0  # the paper's preview would turn him right, towards the obstacle
    assert out.theta_rad[0] == 0.0  # the lane preview: straight on


def test_side_is_the_one_the_car_is_on_else_the_preferred_one():
    obs = Obstacle(np.array([[30.0, 0.0]] * 3), np.zeros(3), np.full(3, 8.0), np.full(3, 5.0))
    params = [DriverParams(**LINEAR), DriverParams(preferred_side="right", **LINEAR), DriverParams(**LINEAR)]
    d, x = make(params, n=3)
    x[2, 1] = -1.0  # already right of the obstacle's centre line
    theta = d.step(x, obs, np.ones(3, bool), np.full(3, 0.9)).theta_rad
    assert theta[0] > 0 and theta[1] < 0 and theta[2] < 0


def test_target_speed_follows_eq_20_after_the_delay():
    level = {"vh": -10.0}
    d, x = make(DriverParams(t_m_s=0.2, alpha_vd=0.9, **LINEAR), vh=lambda f: np.full(f.shape[:-1], level["vh"]))
    obs = Obstacle(np.array([[60.0, 0.0]]), np.zeros(1), np.array([8.0]), np.array([5.0]))
    targets = [d.step(x, obs, [False], [0.5]).v_target_mps[0] for _ in range(10)]
    assert targets == [12.5] * 10  # cruise: the original speed
    targets = [d.step(x, obs, [True], [0.5]).v_target_mps[0] for _ in range(30)]
    assert targets[19] == 12.5 and targets[20] == pytest.approx(0.9 * 12.5 * 0.5)  # 20 steps of T_m
    level["vh"] = -2.0  # above eq 20's -3: stop
    targets = [d.step(x, obs, [True], [0.5]).v_target_mps[0] for _ in range(30)]
    assert targets[20] == 0.0


def test_speed_pid_saturates_and_does_not_wind_up():
    level = {"vh": 1.0}  # CARS: target 0
    d, x = make(DriverParams(t_m_s=0.0, **LINEAR), vh=lambda f: np.full(f.shape[:-1], level["vh"]))
    obs = Obstacle(np.array([[60.0, 0.0]]), np.zeros(1), np.array([8.0]), np.array([5.0]))
    torques = [d.step(x, obs, [True], [1.0]).u_d[0, 1] for _ in range(500)]  # car held at 12.5 m/s
    assert np.all(np.array(torques) == LIMITS[0])
    x[0, 3] = 10.0
    level["vh"] = -10.0  # target back to 12.5 m/s: the error turns positive
    torque = d.step(x, obs, [True], [1.0]).u_d[0, 1]
    assert torque > 0.0  # a wound-up integral (5 s at -12.5 m/s) would still hold the brake


def test_noise_is_gaussian_seeded_and_per_episode():
    sigma = 0.01
    d, x = make(DriverParams(sigma_rad=sigma), n=3, seeds=[4, 5, 6])
    x3 = np.repeat(x[:1], 3, axis=0)
    thetas = np.array([d.step(x3, far_obstacle(3), np.zeros(3, bool), np.full(3, 0.5)).theta_rad for _ in range(3000)])
    assert np.std(thetas[:, 0]) == pytest.approx(sigma, rel=0.08)
    assert abs(np.mean(thetas[:, 0])) < 4 * sigma / np.sqrt(3000)
    assert abs(np.corrcoef(thetas[:, 0], thetas[:, 1])[0, 1]) < 0.1
    single, xs = make(DriverParams(sigma_rad=sigma), n=1, seeds=5)
    again = np.array([single.step(xs, far_obstacle(1), [False], [0.5]).theta_rad[0] for _ in range(3000)])
    np.testing.assert_array_equal(again, thetas[:, 1])  # episode 1 of the batch == a single run with its seed


def test_bad_inputs_are_rejected():
    d, x = make(DriverParams())
    with pytest.raises(ValueError, match="shape"):
        d.step(np.zeros((2, 6)), far_obstacle(1), [False], [0.5])
    with pytest.raises(ValueError, match="cai"):
        d.step(x, far_obstacle(1), [False], [1.5])
    with pytest.raises(ValueError, match="finite"):
        d.step(np.full((1, 6), np.nan), far_obstacle(1), [False], [0.5])
    with pytest.raises(ValueError, match="entries"):
        DriverModel([DriverParams()] * 2, 3, DT, GeometricVh(), 0, LIMITS)
    with pytest.raises(ValueError, match="torque_limits_nm"):
        DriverModel(DriverParams(), 1, DT, GeometricVh(), 0, (100.0, 3000.0))
    with pytest.raises(RuntimeError, match="reset"):
        DriverModel(DriverParams(), 1, DT, GeometricVh(), 0, LIMITS).step(x, far_obstacle(1), [False], [0.5])


# -- closed loop with the vehicle ----------------------------------------------------------------


def test_every_corner_of_the_robustness_ranges_holds_the_lane():
    """1 m off the lane at 12.5 m/s, the drivers at the corners of the lateral robustness ranges
    (T_m up to 0.75 s) steer back and settle: no limit cycle."""
    names = ("t_m_s", "t_n1_s", "t_n2_s", "k_steer", "l_s_m")
    corners = list(itertools.product(*(ROBUSTNESS_RANGES[n] for n in names)))
    params = [DriverParams(sigma_rad=0.0, **dict(zip(names, c))) for c in corners]
    n = len(params)
    d, x = make(params, n=n)
    x[:, 1] = 1.0
    vp = vehicle.VehicleParams()
    y = []
    for _ in range(2000):
        u = d.step(x, far_obstacle(n), np.zeros(n, bool), np.full(n, 0.5)).u_d
        x = vehicle.step(x, u, vp, DT)
        y.append(x[:, 1].copy())
    y = np.array(y)
    assert np.all(np.abs(y[-500:]) < 0.1), [corners[i] for i in np.flatnonzero(np.abs(y[-500:]).max(0) >= 0.1)]
    assert np.all(-y.min(axis=0) < 0.5)  # overshoot across the lane stays small
