"""The RL environment: gymnasium contract, batched = single, reward terms, the controller's features."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from controller.geometry import POLICY_FEATURES
from training.rl.env import (
    OBSERVATION_FEATURES,
    EnvConfig,
    ReachSteerEnv,
    ReachSteerVectorEnv,
    RewardParams,
    reward_terms,
)
from training.sim.driver import DriverModel, DriverParams, Obstacle


def test_check_env_passes() -> None:
    check_env(ReachSteerEnv(), skip_render_check=True)


def test_observation_is_the_policy_contract() -> None:
    assert OBSERVATION_FEATURES["reach"] == POLICY_FEATURES
    env = ReachSteerEnv()
    assert env.observation_space.shape == (len(POLICY_FEATURES),)
    obs, _ = env.reset(seed=3)
    cars = env.cars
    # the authority columns are the controller's own values of this tick
    i = POLICY_FEATURES.index
    assert obs[i("vh")] == np.float32(cars.vh[0]) and obs[i("gamma")] == np.float32(cars.gamma[0])
    assert obs[i("u_m_prev_rad")] == 0.0  # after a gap the controller feeds the measured angle


def _rollout_actions(seed: int, steps: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, size=(steps, n, 1)).astype(np.float32)


@pytest.mark.parametrize("method", ["reach", "potential"])
def test_batched_and_single_agree_step_for_step(method: str) -> None:
    n, steps = 3, 260
    # short episodes close to the obstacle: the machine intervenes and the autoreset happens within the run
    cfg = EnvConfig(method=method, scenario={"duration_s": 1.2, "gap_m": (20.0, 40.0)})
    actions = _rollout_actions(7, steps, n)
    venv = ReachSteerVectorEnv(n, cfg)
    vobs, _ = venv.reset(seed=100)
    singles = [ReachSteerEnv(cfg) for _ in range(n)]
    sobs = [e.reset(seed=100 + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_allclose(vobs, np.stack(sobs), rtol=0, atol=1e-5)
    ends, active = 0, 0
    for k in range(steps):
        vobs, vr, vterm, vtrunc, vinfo = venv.step(actions[k])
        for i, e in enumerate(singles):
            o, r, term, trunc, info = e.step(actions[k, i])
            assert (term, trunc) == (vterm[i], vtrunc[i]), (k, i)
            assert r == pytest.approx(vr[i], abs=1e-6), (k, i)
            if term or trunc:
                ends += 1
                np.testing.assert_allclose(vinfo["final_obs"][i], o, atol=1e-5)
                active += info["episode"]["active_ticks"]
                o, _ = e.reset()
            np.testing.assert_allclose(vobs[i], o, rtol=0, atol=1e-5, err_msg=f"tick {k} car {i}")
    assert ends >= n  # every car went through at least one autoreset
    assert active > 0  # and the controller's command path (blend, shield, shaping) was exercised


def test_reward_terms_by_hand() -> None:
    p = RewardParams(k_sf1=-0.05, k_sf2=0.0, d0=2.0, k_co=0.5, k_sm=50.0, k_hc=20.0, k_od=0.2)
    vh = np.array([-4.0, 0.5, -10.0])
    gamma = np.array([0.4, 1.0, 0.0])
    u_m = np.array([0.1, -0.2, 0.3])
    u_d = np.array([0.05, 0.0, 0.0])
    u_prev = np.array([0.09, -0.2, 0.0])
    cars = np.array([False, True, False])
    ended = np.array([False, False, True])
    x_end, x_r = np.array([10.0, 20.0, 70.0]), np.array([60.0, 60.0, 60.0])
    t = reward_terms(p, vh, gamma, u_m, u_d, u_prev, cars, ended, x_end, x_r)
    np.testing.assert_allclose(t.safety, [-0.05 * np.exp(-2.0), -0.05 * np.exp(0.25), -0.05 * np.exp(-5.0)])
    np.testing.assert_allclose(t.collaboration, [-0.5 * 0.4 * 0.05**2, -0.5 * 1.0 * 0.2**2, 0.0])
    np.testing.assert_allclose(t.smoothness, [-50.0 * 0.01**2, 0.0, -50.0 * 0.09])
    np.testing.assert_allclose(t.terminal, [0.0, -20.0, 0.2 * 10.0])
    np.testing.assert_allclose(t.total, t.safety + t.collaboration + t.smoothness + t.terminal)


def test_env_reward_matches_the_terms_it_reports() -> None:
    env = ReachSteerEnv(EnvConfig(scenario={"duration_s": 0.3}))
    env.reset(seed=5)
    total = 0.0
    while True:
        _, r, term, trunc, info = env.step(np.array([0.2], dtype=np.float32))
        assert r == pytest.approx(info["safety"] + info["collaboration"] + info["smoothness"] + info["terminal"])
        total += r
        if term or trunc:
            break
    assert trunc and info["terminal"] == pytest.approx(0.2 * info["episode"]["progress_m"])
    assert info["episode"]["return"] == pytest.approx(total)


def test_driver_reset_rows_equals_a_fresh_driver() -> None:
    """The vector env's autoreset: a car reset mid-run drives as a fresh batch-1 driver."""
    dt, n = 0.01, 3
    vh = lambda f: -0.5 * np.hypot(f[..., 0], f[..., 1])  # noqa: E731 - any V_h will do
    lims = (-8000.0, 3000.0)
    drv = DriverModel(DriverParams(), n, dt, vh, [1, 2, 3], lims, max_delay_s=0.75)
    x = np.zeros((n, 6))
    x[:, 3] = 12.0
    drv.reset(x, 12.0)
    obst = Obstacle(np.tile([40.0, 0.5], (n, 1)), np.zeros(n), np.full(n, 8.0), np.full(n, 5.0), np.zeros(n))
    for _ in range(37):  # an odd position in the noise block
        drv.step(x, obst, np.ones(n, dtype=bool), np.full(n, 0.5))
    new = DriverParams(t_m_s=0.6, k_lambda=20.0, sigma_rad=0.01)
    drv.reset_rows([1], [new], [99], x[1:2], [12.0])
    fresh = DriverModel(new, 1, dt, vh, [99], lims)
    fresh.reset(x[1:2], 12.0)
    for k in range(300):
        xs = x.copy()
        xs[:, 1] = 0.01 * k
        a = drv.step(xs, obst, np.ones(n, dtype=bool), np.full(n, 0.5))
        b = fresh.step(xs[1:2], Obstacle(*(v[1:2] for v in obst)), np.ones(1, dtype=bool), np.full(1, 0.5))
        np.testing.assert_array_equal(a.u_d[1], b.u_d[0])


def test_lead_braking_scenario_moves_the_obstacle() -> None:
    env = ReachSteerEnv(EnvConfig(scenario={"kind": "lead_braking", "gap_m": (20.0, 20.0), "duration_s": 3.0}))
    env.reset(seed=2)
    cars = env.cars
    lead_x = [float(cars.scen.obstacle(cars.tick * 0.01).xy_m[0, 0])]
    while True:
        _, _, term, trunc, info = env.step(np.array([0.0], dtype=np.float32))
        lead_x.append(float(cars.scen.obstacle(cars.tick * 0.01).xy_m[0, 0]))
        if term or trunc:
            break
    moves = np.diff(lead_x)
    assert moves[0] > 0.1 and moves[-1] < 0.5 * moves[0]  # drives at v0, then brakes
    assert "episode" in info


def test_baseline_observations() -> None:
    from training.rl.env import potential_risk

    for method, n in (("state", 11), ("potential", 12)):
        env = ReachSteerEnv(EnvConfig(method=method))
        obs, _ = env.reset(seed=1)
        assert obs.shape == (n,) == env.observation_space.shape
        assert len(OBSERVATION_FEATURES[method]) == n and "vh" not in OBSERVATION_FEATURES[method]
    edge = np.array([[8.0, 0.0, 0, 0, 0, 0, 8.0, 5.0], [0.0, 10.0, 0, 0, 0, 0, 8.0, 5.0]])
    np.testing.assert_allclose(potential_risk(edge), [1.0, np.exp(-3.0)])  # h = 0 at the edge, -3 at y = 2b
