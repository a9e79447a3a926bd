import numpy as np
import pytest

from controller.geometry import h_ellipse, to_obstacle_frame
from training.sim.driver import DriverParams, Phase
from training.sim.episode import Observation, run_episodes
from training.sim.scenario import lead_braking, sudden_obstacle

SEEDS = [0, 1, 2]
MUS = [0.85, 0.9]  # nominal friction and the top of Table II's range (docs/driver.md: why not 0.75)


def gap_batch(cai, t_m):
    scenarios = [sudden_obstacle("8x5", mu=mu) for mu in MUS for _ in SEEDS]
    return run_episodes(scenarios, DriverParams(t_m_s=t_m), cai, seed=SEEDS * len(MUS))


def test_the_gap_the_controller_must_close():
    """Driver alone, 8x5 m obstacle appearing 15 m ahead at 12.5 m/s: high insight and a quick
    reaction avoid it, low insight and a slow reaction hit it, for every seed and friction."""
    high = gap_batch(cai=0.9, t_m=0.3).outcome
    low = gap_batch(cai=0.3, t_m=0.75).outcome
    assert not high.collided.any(), high.h_max
    assert np.all(high.h_max < -0.05)  # with a margin, not by a hair
    assert low.collided.all(), low.h_max
    assert np.all(high.lateral_deviation_m > 4.0)  # it went around
    assert np.all(low.mfd_m < 16.0)  # hit right where the obstacle was: ~15 m past the event


def test_trajectory_is_consistent_with_the_outcome():
    r = run_episodes([sudden_obstacle(mu=0.85), sudden_obstacle(mu=0.85)], [DriverParams(), DriverParams(t_m_s=0.75)],
                     [0.9, 0.3], seed=0)  # fmt: skip
    tr, o = r.trajectory, r.outcome
    for i in range(2):
        valid = np.isfinite(tr.x[i, :, 0])
        x = tr.x[i, valid]
        # h recomputed independently from the recorded pose and obstacle
        rel = to_obstacle_frame(x, tr.obstacle_xy_m[i, valid], 0.0)
        np.testing.assert_allclose(tr.h[i, valid], h_ellipse(rel[:, 0], rel[:, 1], 8.0, 5.0))
        assert o.h_max[i] == pytest.approx(tr.h[i, valid].max())
        t_valid = tr.t_s[valid]
        after = t_valid >= o.t_event_s[i]
        assert o.t_event_s[i] == pytest.approx(1.0, abs=0.011)
        assert o.mfd_m[i] == pytest.approx(np.max(x[after, 0] - x[after][0, 0]))
        assert o.lateral_deviation_m[i] == pytest.approx(np.max(np.abs(x[:, 1])))
        assert np.all(tr.phase[i, valid][~after] == Phase.CRUISE)
        assert np.all(np.isnan(tr.vh[i, valid][~after])) and np.all(np.isfinite(tr.vh[i, valid][after]))
        np.testing.assert_array_equal(tr.u_f[i, valid], tr.u_d[i, valid])  # no controller: the driver alone
    # the collided episode ends at the first h >= 0 and is NaN afterwards
    assert o.collided.tolist() == [False, True]
    k_end = np.flatnonzero(np.isfinite(tr.x[1, :, 0]))[-1]
    assert tr.h[1, k_end] >= 0.0 and np.all(tr.h[1, :k_end] < 0.0)
    assert o.t_collision_s[1] == pytest.approx(tr.t_s[k_end]) == o.duration_s[1]
    assert np.all(np.isnan(tr.x[1, k_end + 1 :])) and np.all(tr.phase[1, k_end + 1 :] == -1)
    assert o.duration_s[0] == pytest.approx(7.0) and np.isnan(o.t_collision_s[0])


def test_batched_episodes_equal_single_runs_and_repeat_exactly():
    scenarios = [sudden_obstacle("8x5", mu=0.8), sudden_obstacle("5x4", mu=0.9, obstacle_y_m=0.8),
                 sudden_obstacle("7x5", mu=0.85)]  # fmt: skip
    drivers = [DriverParams(sigma_rad=0.01), DriverParams(t_m_s=0.5, k_lambda=20.0), DriverParams(t_m_s=0.1)]
    cai, seeds = [0.9, 0.5, 0.7], [11, 12, 13]
    batch = run_episodes(scenarios, drivers, cai, seed=seeds)
    again = run_episodes(scenarios, drivers, cai, seed=seeds)
    np.testing.assert_array_equal(batch.trajectory.x, again.trajectory.x)
    for i in range(3):
        single = run_episodes(scenarios[i], drivers[i], cai[i], seed=seeds[i])
        np.testing.assert_array_equal(single.trajectory.x[0], batch.trajectory.x[i])
        np.testing.assert_array_equal(single.trajectory.u_d[0], batch.trajectory.u_d[i])
        assert single.outcome.summary(0) == batch.outcome.summary(i)
    # different seeds give different noise
    other = run_episodes(scenarios[0], drivers[0], cai[0], seed=99)
    assert not np.array_equal(other.trajectory.u_d[0], batch.trajectory.u_d[0])


def test_outcome_without_recording_is_the_same():
    kw = dict(scenario=sudden_obstacle(mu=0.85), driver=DriverParams(), cai=[0.9, 0.3], seed=5)
    rec = run_episodes(**kw)
    lean = run_episodes(**kw, record=False)
    assert lean.trajectory is None
    for i in range(2):
        assert lean.outcome.summary(i) == rec.outcome.summary(i)


def test_machine_steering_is_blended_per_eq_11_and_torque_stays_the_drivers():
    seen: list[Observation] = []

    def machine(obs: Observation):
        seen.append(obs)
        return np.full(obs.x.shape[0], 0.05), np.where(obs.perceived, 0.4, 0.0)

    r = run_episodes(sudden_obstacle(mu=0.85), DriverParams(), [0.9, 0.3], controller=machine, seed=0)
    tr = r.trajectory
    valid = np.isfinite(tr.x[..., 0])
    np.testing.assert_allclose(tr.u_f[..., 0][valid], (tr.gamma * 0.05 + (1 - tr.gamma) * tr.u_d[..., 0])[valid])
    np.testing.assert_array_equal(tr.u_f[..., 1][valid], tr.u_d[..., 1][valid])
    np.testing.assert_array_equal(tr.u_m[valid], 0.05)
    # what the machine saw: nothing before the obstacle appeared, the driver's V_h afterwards
    before, after = seen[50], seen[150]
    assert not before.perceived.any() and np.isnan(before.vh).all() and np.isnan(before.obstacle.xy_m).all()
    assert after.perceived.all() and np.isfinite(after.features).all()
    np.testing.assert_array_equal(after.vh, tr.vh[:, 150])
    np.testing.assert_array_equal(after.u_d, tr.u_d[:, 150])


def test_machine_at_full_authority_can_avoid_where_the_driver_alone_hits():
    """A crude scripted machine (full left steer at gamma 1 from the moment the obstacle appears)
    turns the low-insight driver's crash into an avoidance: the blend really drives the car."""
    def machine(obs: Observation):
        return np.full(obs.x.shape[0], 0.2), obs.perceived.astype(float)

    alone = run_episodes(sudden_obstacle(mu=0.9), DriverParams(t_m_s=0.75), 0.3, seed=0).outcome
    helped = run_episodes(sudden_obstacle(mu=0.9), DriverParams(t_m_s=0.75), 0.3, seed=0, controller=machine).outcome
    assert alone.collided[0] and not helped.collided[0]


def test_bad_controller_output_and_arguments_are_rejected():
    with pytest.raises(ValueError, match="gamma"):
        run_episodes(sudden_obstacle(), DriverParams(), 0.5, controller=lambda o: (0.0, 1.5), duration_s=0.1)
    with pytest.raises(ValueError, match="non-finite"):
        run_episodes(sudden_obstacle(), DriverParams(), 0.5, controller=lambda o: (np.nan, 0.5), duration_s=0.1)
    with pytest.raises(ValueError, match="cai"):
        run_episodes(sudden_obstacle(), DriverParams(), 1.2)
    with pytest.raises(ValueError, match="entries"):
        run_episodes([sudden_obstacle()] * 2, [DriverParams()] * 3, 0.5)
    with pytest.raises(ValueError, match="dt_s"):
        run_episodes(sudden_obstacle(), DriverParams(), 0.5, dt_s=0.0)


def test_lead_braking_episode():
    r = run_episodes(lead_braking(), [DriverParams(), DriverParams(t_m_s=0.75)], [0.9, 0.3], seed=0)
    tr, o = r.trajectory, r.outcome
    assert np.all(o.t_event_s == pytest.approx(1.0))
    lead_x = tr.obstacle_xy_m[0, :, 0]
    assert np.all(np.diff(lead_x) >= -1e-12) and lead_x[-1] > lead_x[0] + 12.5  # it drove, then stopped
    assert lead_x[-1] == pytest.approx(lead_x[-50])
    assert o.collided.tolist() == [False, True]  # overtakes / runs into the stopped lead car
