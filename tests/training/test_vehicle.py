"""Vehicle model validation against references computed here (linear bicycle, friction limit,
stopping distance), plus integration, symmetry, standstill and API contract checks."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from training.sim.vehicle import VehicleParams, derivatives, step, wheel_states

P = VehicleParams()
G = P.gravity_mps2


def resistance_torque_nm(v_mps: float, p: VehicleParams = P) -> float:
    """Wheel torque that balances rolling resistance and drag in straight running."""
    force = p.rolling_resistance_coeff * p.mass_kg * p.gravity_mps2 + 0.5 * p.air_density_kgpm3 * p.drag_area_m2 * v_mps**2
    return force * p.wheel_radius_m


def simulate(
    x0: np.ndarray,
    control: Callable[[float, np.ndarray], np.ndarray],
    dt_s: float,
    duration_s: float,
    mu: float | np.ndarray | None = None,
    p: VehicleParams = P,
) -> tuple[np.ndarray, np.ndarray]:
    n = int(round(duration_s / dt_s))
    xs = [np.asarray(x0, dtype=np.float64)]
    for k in range(n):
        xs.append(step(xs[-1], control(k * dt_s, xs[-1]), p, dt_s, mu))
    return np.arange(n + 1) * dt_s, np.stack(xs)


def speed_hold(delta_rad: float, v_target_mps: float) -> Callable[[float, np.ndarray], np.ndarray]:
    def control(_t: float, x: np.ndarray) -> np.ndarray:
        torque = resistance_torque_nm(v_target_mps) + 3000.0 * (v_target_mps - x[..., 3])
        return np.stack(np.broadcast_arrays(np.float64(delta_rad), torque), axis=-1)

    return control


def linear_bicycle(p: VehicleParams, v_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous linear single-track model in (vy, r): A, B from the axle cornering stiffnesses."""
    cf, cr = p.cornering_stiffness_front_npr, p.cornering_stiffness_rear_npr
    a, b, m, iz = p.cg_to_front_axle_m, p.cg_to_rear_axle_m, p.mass_kg, p.yaw_inertia_kgm2
    A = np.array(
        [
            [-(cf + cr) / (m * v_mps), -(a * cf - b * cr) / (m * v_mps) - v_mps],
            [-(a * cf - b * cr) / (iz * v_mps), -(a * a * cf + b * b * cr) / (iz * v_mps)],
        ]
    )
    B = np.array([cf / m, a * cf / iz])
    return A, B


def bicycle_yaw_gain(p: VehicleParams, v_mps: float) -> float:
    """Steady-state r/delta = v / (L + K v^2), K the understeer gradient (rad per m/s^2)."""
    k_us = p.mass_kg / p.wheelbase_m * (
        p.cg_to_rear_axle_m / p.cornering_stiffness_front_npr - p.cg_to_front_axle_m / p.cornering_stiffness_rear_npr
    )
    return v_mps / (p.wheelbase_m + k_us * v_mps**2)


# ---------------------------------------------------------------- handling references


@pytest.mark.parametrize("mu", [0.75, 0.9])
@pytest.mark.parametrize("v_mps", [8.0, 12.5, 20.0])
def test_linear_yaw_rate_gain_matches_bicycle_model(v_mps: float, mu: float) -> None:
    gain_ref = bicycle_yaw_gain(P, v_mps)
    delta = 2.0 / (v_mps * gain_ref)  # aims at ay = v*r = 2 m/s^2
    x0 = np.array([0.0, 0.0, 0.0, v_mps, 0.0, 0.0])
    _, xs = simulate(x0, speed_hold(delta, v_mps), 0.01, 4.0, mu)
    x_end = xs[-1]
    _, accel = derivatives(x_end, speed_hold(delta, v_mps)(0.0, x_end), P, mu)
    assert abs(accel[1]) <= 3.0
    gain = x_end[5] / delta
    assert gain == pytest.approx(bicycle_yaw_gain(P, x_end[3]), rel=0.05)


@pytest.mark.parametrize("mu", [0.75, 0.9])
@pytest.mark.parametrize("delta_rad", [0.25, 0.35])
def test_large_steer_saturates_near_mu_g(mu: float, delta_rad: float) -> None:
    """Step steer well past the neutral-steer angle at mu*g (L*mu*g/v^2 = 0.13-0.16 rad), coasting."""
    x0 = np.array([0.0, 0.0, 0.0, 12.5, 0.0, 0.0])
    _, xs = simulate(x0, lambda _t, _x: np.array([delta_rad, 0.0]), 0.01, 3.0, mu)
    _, accel = derivatives(xs, np.array([delta_rad, 0.0]), P, mu)
    # no tire force exceeds mu*Fz and the loads sum to m*g, so |a| <= mu*g holds exactly
    assert np.hypot(accel[:, 0], accel[:, 1]).max() <= mu * G * (1.0 + 1e-9)
    assert np.median(accel[100:, 1]) == pytest.approx(mu * G, rel=0.15)


@pytest.mark.parametrize("mu", [0.75, 0.9])
def test_full_braking_distance(mu: float) -> None:
    v0 = 12.5
    x0 = np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0])
    _, xs = simulate(x0, lambda _t, _x: np.array([0.0, -P.max_brake_torque_nm]), 0.01, 4.0, mu)
    assert xs[-1, 3] == 0.0
    distance = xs[-1, 0]
    assert distance == pytest.approx(v0**2 / (2 * mu * G), rel=0.20)
    assert np.all(np.diff(xs[:, 0]) >= 0.0)  # never rolls back


# ---------------------------------------------------------------- integration quality


def swerve(amplitude_rad: float) -> Callable[[float, np.ndarray], np.ndarray]:
    """Lane change: one 2 s sine period of steer, then straight, braking from 3.5 s."""

    def control(t: float, _x: np.ndarray) -> np.ndarray:
        delta = amplitude_rad * math.sin(math.pi * (t - 0.5)) if 0.5 <= t < 2.5 else 0.0
        torque = -800.0 if t >= 3.5 else resistance_torque_nm(12.5)
        return np.array([delta, torque])

    return control


@pytest.mark.parametrize("mu", [0.75, 0.9])
@pytest.mark.parametrize("amplitude_rad", [0.15, 0.2])
def test_halving_dt_changes_swerve_by_less_than_one_percent(amplitude_rad: float, mu: float) -> None:
    """The input is sampled at each step's midpoint, so both runs see the same continuous
    steer; sampling at the step start would add a dt/2 hold delay that is not the model's."""
    control = swerve(amplitude_rad)
    x0 = np.array([0.0, 0.0, 0.0, 12.5, 0.0, 0.0])
    _, coarse = simulate(x0, lambda t, x: control(t + 0.005, x), 0.01, 6.0, mu)
    _, fine = simulate(x0, lambda t, x: control(t + 0.0025, x), 0.005, 6.0, mu)
    fine = fine[::2]
    _, accel = derivatives(fine[:-1], np.stack([control(t + 0.005, None) for t in np.arange(600) * 0.01]), P, mu)
    assert np.abs(accel[:, 1]).max() > 0.65 * mu * G  # well into the nonlinear tire range
    lateral_extent = np.abs(fine[:, 1]).max()
    assert lateral_extent > 3.5
    scales = {0: fine[-1, 0], 1: lateral_extent, 2: np.abs(fine[:, 2]).max(), 3: 12.5, 4: np.abs(fine[:, 4]).max(),
              5: np.abs(fine[:, 5]).max()}
    for col, scale in scales.items():
        assert np.abs(coarse[:, col] - fine[:, col]).max() < 0.01 * scale, col


def test_mirrored_steering_mirrors_trajectory() -> None:
    x0 = np.array([0.0, 0.0, 0.0, 12.5, 0.1, 0.02])
    x0_m = x0 * [1, -1, -1, 1, -1, -1]

    control = swerve(0.15)

    def mirrored(t: float, x: np.ndarray) -> np.ndarray:
        return control(t, x) * [-1, 1]

    _, xs = simulate(x0, control, 0.01, 6.0)
    _, xs_m = simulate(x0_m, mirrored, 0.01, 6.0)
    np.testing.assert_allclose(xs_m, xs * [1, -1, -1, 1, -1, -1], atol=1e-9)


def test_small_step_steer_follows_linear_bicycle_without_oscillation() -> None:
    v, delta, dt = 12.5, 0.01, 0.01
    A, B = linear_bicycle(P, v)
    # exact step response of the linear model: z(t) = (e^{At} - I) A^{-1} B delta
    w, V = np.linalg.eig(A)
    t = np.arange(0, 3.0 + dt / 2, dt)
    z_ss = -np.linalg.solve(A, B * delta)
    coeffs = np.linalg.solve(V, -z_ss)
    ref = (z_ss[:, None] + (V @ (coeffs[:, None] * np.exp(np.outer(w, t))))).real
    x0 = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0])
    _, xs = simulate(x0, lambda _t, _x: np.array([delta, resistance_torque_nm(v)]), dt, 3.0)
    r, r_ref = xs[:, 5], ref[1]
    assert np.abs(r - r_ref).max() < 0.02 * abs(r_ref[-1])
    # no numerical oscillation: total variation no larger than the exact response's
    assert np.abs(np.diff(r)).sum() <= 1.02 * np.abs(np.diff(r_ref)).sum()


@pytest.mark.parametrize("v_mps,delta_rad", [(12.5, 0.1), (12.5, 0.35), (3.0, 0.3), (0.3, 0.4)])
def test_step_steer_no_numerical_oscillation(v_mps: float, delta_rad: float) -> None:
    """10 ms against 1 ms steps: no extra variation (a numerical oscillation would add its
    amplitude twice per half-cycle) and the same response. At 0.3 m/s the tire lag (~3 ms) is
    shorter than one step, so only the settled part is compared there."""
    x0 = np.array([0.0, 0.0, 0.0, v_mps, 0.0, 0.0])

    def control(_t: float, _x: np.ndarray) -> np.ndarray:
        return np.array([delta_rad, 0.0])

    _, coarse = simulate(x0, control, 0.01, 3.0)
    _, fine = simulate(x0, control, 0.001, 3.0)
    fine = fine[::10]
    compare_from = 0 if v_mps >= 3.0 else 50
    for col in (4, 5):
        tv_coarse = np.abs(np.diff(coarse[:, col])).sum()
        tv_fine = np.abs(np.diff(fine[:, col])).sum()
        assert tv_coarse <= 1.05 * tv_fine, col
        deviation = np.abs(coarse[compare_from:, col] - fine[compare_from:, col]).max()
        assert deviation <= 0.03 * np.abs(fine[:, col]).max(), col


# ---------------------------------------------------------------- standstill and braking


def test_car_at_rest_with_brake_stays_at_rest() -> None:
    x0 = np.array([3.0, -2.0, 0.4, 0.0, 0.0, 0.0])
    for u in ([0.0, -3000.0], [0.4, -P.max_brake_torque_nm], [-0.3, 0.0]):
        _, xs = simulate(x0, lambda _t, _x, u=u: np.array(u), 0.01, 2.0)
        np.testing.assert_array_equal(xs, np.broadcast_to(x0, xs.shape))


def test_braking_stops_and_never_reverses() -> None:
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.2, 0.3])
    _, xs = simulate(x0, lambda _t, _x: np.array([0.2, -2000.0]), 0.01, 3.0)
    assert np.all(xs[:, 3] >= 0.0)
    assert np.all(np.isfinite(xs))
    np.testing.assert_allclose(xs[-1, 3:], 0.0, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(
    vx=st.floats(-3.0, 3.0),
    vy=st.floats(-2.0, 2.0),
    r=st.floats(-1.5, 1.5),
    delta=st.floats(-0.6, 0.6),
    brake=st.floats(0.0, 8000.0),
    mu=st.floats(0.3, 1.0),
)
def test_low_speed_braking_is_dissipative(vx: float, vy: float, r: float, delta: float, brake: float, mu: float) -> None:
    x = np.array([0.0, 0.0, 0.0, vx, vy, r])
    x_next = step(x, np.array([delta, -brake]), P, 0.01, mu)

    def energy(s: np.ndarray) -> float:
        return 0.5 * P.mass_kg * (s[3] ** 2 + s[4] ** 2) + 0.5 * P.yaw_inertia_kgm2 * s[5] ** 2

    assert np.all(np.isfinite(x_next))
    assert energy(x_next) <= energy(x) * (1.0 + 1e-3) + 1e-9
    assert x_next[3] * vx >= 0.0 or vx == 0.0  # brakes never reverse the travel direction


def kinetic_energy_j(s: np.ndarray) -> np.ndarray:
    return 0.5 * P.mass_kg * (s[..., 3] ** 2 + s[..., 4] ** 2) + 0.5 * P.yaw_inertia_kgm2 * s[..., 5] ** 2


@pytest.mark.parametrize(
    "r_radps,brake_nm,mu",
    [(0.0234, 2417.0, 0.5), (0.0132, 3930.0, 0.49)],  # hypothesis counterexamples: energy grew 6.7 %
)
def test_braked_spin_at_standstill_stops_without_reversing(r_radps: float, brake_nm: float, mu: float) -> None:
    """A car spinning on the spot with the brakes on: saturated friction near standstill must
    bring the yaw to rest, never reverse it or add energy."""
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, r_radps])
    _, xs = simulate(x, lambda _t, _x: np.array([0.0, -brake_nm]), 0.01, 0.5, mu)
    energy = kinetic_energy_j(xs)
    assert np.all(np.diff(energy) <= 0.0)
    assert np.all(xs[:, 5] >= 0.0)
    np.testing.assert_array_equal(xs[-1, 3:], 0.0)


def test_near_standstill_braking_sweep_is_dissipative() -> None:
    """Pure spins and near-standstill states over mu, brake torque and steer, one step each:
    kinetic energy never grows (the property test's tolerance), and a pure spin's yaw rate
    and the travel direction never flip."""
    rates = np.concatenate([-np.logspace(-4, 0.2, 15), np.logspace(-4, 0.2, 15)])
    speeds = np.array([0.0, 1e-3, -0.01, 0.04, 0.2])
    r, vx, vy, mu, brake, delta = np.meshgrid(
        rates, speeds, speeds, np.linspace(0.3, 1.0, 6), np.linspace(0.0, 8000.0, 6), np.array([0.0, 0.3, -0.6]),
        indexing="ij",
    )
    x = np.stack([np.zeros_like(r), np.zeros_like(r), np.zeros_like(r), vx, vy, r], axis=-1)
    x_next = step(x, np.stack([delta, -brake], axis=-1), P, 0.01, mu)
    e0, e1 = kinetic_energy_j(x), kinetic_energy_j(x_next)
    assert np.all(e1 <= e0 * (1.0 + 1e-3) + 1e-9), np.argwhere(e1 > e0 * (1.0 + 1e-3) + 1e-9)[:5]
    assert np.all(x_next[..., 3] * vx >= 0.0)
    spin = (vx == 0.0) & (vy == 0.0)
    assert np.all(x_next[..., 5][spin] * r[spin] >= 0.0)


def test_drive_from_rest_is_traction_limited() -> None:
    """Full drive torque on the rear axle: moves forward, straight, at most what the rear tires
    carry (eta*mu times the rear load, which grows by m*a*h/L under acceleration)."""
    mu = 0.8
    _, xs = simulate(np.zeros(6), lambda _t, _x: np.array([0.0, P.max_drive_torque_nm]), 0.01, 2.0, mu)
    ax = np.diff(xs[:, 3]) / 0.01
    assert np.all(ax > 0.0)
    a = P.abs_force_fraction * mu * G
    # rear load with the transfer a*h/L: a_max solves a = eta*mu*g*(L_a + a*h/g)/L
    a_rear = a * P.cg_to_front_axle_m / (P.wheelbase_m - a * P.cg_height_m / G)
    assert ax.max() <= a_rear * 1.01
    np.testing.assert_allclose(xs[:, [1, 2, 4, 5]], 0.0, atol=1e-12)


# ---------------------------------------------------------------- API contract


def test_batch_equals_single_and_leading_dims() -> None:
    rng = np.random.default_rng(1)
    n = 40
    x = np.column_stack([rng.normal(0, 10, n), rng.normal(0, 10, n), rng.uniform(-3, 3, n),
                         rng.uniform(0, 20, n), rng.normal(0, 1, n), rng.normal(0, 0.5, n)])
    u = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-8000, 3000, n)])
    mu = rng.uniform(0.75, 0.9, n)
    batch = step(x, u, P, 0.01, mu)
    single = np.stack([step(x[i], u[i], P, 0.01, mu[i]) for i in range(n)])
    np.testing.assert_array_equal(batch, single)
    shaped = step(x.reshape(4, 10, 6), u.reshape(4, 10, 2), P, 0.01, mu.reshape(4, 10))
    np.testing.assert_array_equal(shaped.reshape(n, 6), batch)
    # one input and one mu for a whole batch broadcast
    common = step(x, u[0], P, 0.01, 0.8)
    np.testing.assert_array_equal(common[3], step(x[3], u[0], P, 0.01, 0.8))


def test_inputs_not_mutated() -> None:
    x = np.array([[0.0, 0.0, 0.0, 12.5, 0.3, 0.1]] * 3)
    u = np.array([[0.1, -2000.0]] * 3)
    mu = np.array([0.8, 0.85, 0.9])
    copies = [a.copy() for a in (x, u, mu)]
    out = step(x, u, P, 0.01, mu)
    derivatives(x, u, P, mu)
    wheel_states(x, u, P, mu)
    for a, c in zip((x, u, mu), copies):
        np.testing.assert_array_equal(a, c)
    assert not np.shares_memory(out, x)


def test_derivatives_match_small_step() -> None:
    x = np.array([1.0, 2.0, 0.3, 12.0, 0.4, 0.2])
    u = np.array([0.05, 500.0])
    xdot, accel = derivatives(x, u, P)
    h = 1e-6
    fd = (step(x, u, P, h) - x) / h
    np.testing.assert_allclose(fd, xdot, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(accel, [xdot[3] - x[5] * x[4], xdot[4] + x[5] * x[3]], rtol=1e-12)


def test_wheel_states_conserve_load_and_report_slip() -> None:
    x = np.array([0.0, 0.0, 0.0, 12.5, 0.2, 0.3])
    ws = wheel_states(x, np.array([0.05, -3000.0]), P)
    assert ws.normal_load_n.sum() == pytest.approx(P.mass_kg * G, rel=1e-12)
    assert np.all(ws.slip_ratio < 0.0) and np.all(ws.slip_ratio > -0.2)
    assert np.all(ws.longitudinal_force_n < 0.0)
    rolling = wheel_states(np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0]), np.array([0.0, 0.0]), P)
    np.testing.assert_allclose(rolling.wheel_speed_radps, 10.0 / P.wheel_radius_m, rtol=1e-3)


def test_cornering_stiffness_properties_follow_static_load() -> None:
    static_front = P.mass_kg * G * P.cg_to_rear_axle_m / P.wheelbase_m
    assert P.cornering_stiffness_front_npr == pytest.approx(P.front_cornering_coeff_per_rad * static_front)
    # the model's small-slip axle force agrees with the advertised stiffness
    alpha = 1e-4
    vy = -math.tan(alpha) * 12.5  # pure side slip, no yaw: both axles see alpha
    cruise = np.array([0.0, resistance_torque_nm(12.5)])  # no acceleration, no load transfer
    ws = wheel_states(np.array([0.0, 0.0, 0.0, 12.5, vy, 0.0]), cruise, P)
    assert ws.lateral_force_n[:2].sum() / alpha == pytest.approx(P.cornering_stiffness_front_npr, rel=1e-3)
    assert ws.lateral_force_n[2:].sum() / alpha == pytest.approx(P.cornering_stiffness_rear_npr, rel=1e-3)


@pytest.mark.parametrize(
    "x,u,dt,mu,match",
    [
        (np.zeros(5), np.zeros(2), 0.01, None, "x must have last dimension 6"),
        (np.zeros((3, 6)), np.zeros((3, 3)), 0.01, None, "u must have last dimension 2"),
        (np.zeros(6), np.zeros(2), float("nan"), None, "dt_s"),
        (np.zeros(6), np.zeros(2), float("inf"), None, "dt_s"),
        (np.zeros(6), np.zeros(2), 0.0, None, "dt_s"),
        (np.zeros(6), np.zeros(2), "10ms", None, "dt_s"),
        (np.zeros(6), np.zeros(2), 0.01, -0.5, "mu"),
        (np.zeros((3, 6)), np.zeros((4, 2)), 0.01, None, "broadcast"),
        (np.full(6, np.nan), np.zeros(2), 0.01, None, "x contains non-finite"),
        (np.zeros(6), np.array([0.0, np.inf]), 0.01, None, "u contains non-finite"),
    ],
)
def test_bad_inputs_raise(x: np.ndarray, u: np.ndarray, dt: float, mu: float | None, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        step(x, u, P, dt, mu)


def test_bad_params_name_the_field() -> None:
    with pytest.raises(ValueError, match="mass_kg"):
        VehicleParams(mass_kg=-1.0)
    with pytest.raises(ValueError, match="brake_front_share"):
        dataclasses.replace(P, brake_front_share=1.5)
    with pytest.raises(ValueError, match="lateral_shape_c"):
        VehicleParams(lateral_shape_c=float("nan"))


def test_advance_nb_serves_other_numba_kernels() -> None:
    import numba

    from training.sim.vehicle import WHEEL_ROWS, advance_nb, substeps

    @numba.njit
    def rollout(x0, u, mu, p, dt_s, n_sub, n_steps):  # noqa: ANN001, ANN202
        x = x0.copy()
        wheel = np.empty((WHEEL_ROWS, 4))
        for _ in range(n_steps):
            advance_nb(x, u[0], u[1], mu, p, dt_s, n_sub, wheel, x)
        return x

    x0 = np.array([0.0, 0.0, 0.0, 12.5, 0.0, 0.0])
    u = np.array([0.05, -1000.0])
    expected = x0
    for _ in range(50):
        expected = step(expected, u, P, 0.02, 0.8)
    got = rollout(x0, u, 0.8, P.packed, 0.02, substeps(P, 0.02), 50)
    np.testing.assert_array_equal(got, expected)


def test_tire_curve_slope_inverse_and_peak() -> None:
    from training.sim.tire import mf_fraction_and_rising_slope, mf_inverse_rising, peak_z

    def paper_curve(z: float, c: float, e: float) -> float:  # eqs 26-29 with B = 1, written out here
        phi = (1 - e) * z + e * math.atan(z)
        return math.sin(c * math.atan(phi))

    for c, e in ((P.lateral_shape_c, P.lateral_curvature_e), (P.longitudinal_shape_c, P.longitudinal_curvature_e)):
        z_peak = peak_z(c, e)
        assert paper_curve(z_peak, c, e) == pytest.approx(1.0, abs=1e-12)
        for z in np.linspace(-3 * z_peak, 3 * z_peak, 61):
            f, slope = mf_fraction_and_rising_slope(z, c, e)
            assert f == pytest.approx(paper_curve(z, c, e), abs=1e-14)
            numeric = (paper_curve(z + 1e-6, c, e) - paper_curve(z - 1e-6, c, e)) / 2e-6
            assert slope == pytest.approx(max(numeric, 0.0), abs=1e-6)
        for f in np.linspace(0.0, 1.0, 21):
            z = mf_inverse_rising(f, c, e)
            assert 0.0 <= z <= z_peak + 1e-12
            assert paper_curve(z, c, e) == pytest.approx(f, abs=1e-9)
