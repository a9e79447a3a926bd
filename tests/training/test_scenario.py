import numpy as np
import pytest
from pydantic import ValidationError

from training.sim.scenario import (
    OBSTACLE_SIZES_M,
    ScenarioBatch,
    ScenarioParams,
    lead_braking,
    sudden_obstacle,
)

DT = 0.01


def cruise_states(batch, t, v0=12.5):
    x = batch.initial_state()
    x[:, 0] += v0 * t
    return x


def test_paper_sizes_and_defaults():
    assert OBSTACLE_SIZES_M["8x5"] == (8.0, 5.0) and set(OBSTACLE_SIZES_M) == {"8x5", "7x5", "5x4"}
    s = sudden_obstacle("5x4", gap_m=12.0)
    assert (s.obstacle_a_m, s.obstacle_b_m, s.gap_m, s.v0_mps) == (5.0, 4.0, 12.0, 12.5)
    with pytest.raises(ValueError, match="size"):
        sudden_obstacle("9x9")


@pytest.mark.parametrize("size", sorted(OBSTACLE_SIZES_M))
def test_sudden_obstacle_appears_when_its_edge_is_gap_ahead(size):
    b = ScenarioBatch(sudden_obstacle(size), 1)
    a_m, _ = OBSTACLE_SIZES_M[size]
    fired = None
    for k in range(300):
        t = k * DT
        x = cruise_states(b, t)
        obs = b.obstacle(t)
        np.testing.assert_allclose(obs.xy_m, [[12.5 * 1.0 + 15.0 + a_m, 0.0]])  # it stands still
        if b.event(t, x, obs)[0]:
            fired = t
            break
    assert fired == pytest.approx(1.0, abs=DT)
    edge_ahead = obs.xy_m[0, 0] - a_m - x[0, 0]
    assert 15.0 - 12.5 * DT <= edge_ahead <= 15.0


def test_lead_vehicle_keeps_the_gap_then_brakes_like_the_integrated_profile():
    s = lead_braking(lead_decel_mps2=8.0, lead_jerk_mps3=30.0, pre_event_s=1.0)
    b = ScenarioBatch(s, 1)
    # independent reference: integrate the jerk-limited deceleration with a fine step
    h = 1e-4
    t_fine = np.arange(0.0, 6.0, h)
    decel = np.clip((t_fine - 1.0) * 30.0, 0.0, 8.0)
    v = np.maximum(12.5 - np.concatenate([[0.0], np.cumsum(decel[:-1]) * h]), 0.0)
    s_fine = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * h)])
    for t in (0.0, 0.5, 1.0, 1.2, 1.5, 2.0, 2.7, 4.0, 5.9):
        assert b.lead_travel_m(t)[0] == pytest.approx(np.interp(t, t_fine, s_fine), abs=5e-3)
    # before the event the lead keeps the gap to a car cruising at v0; no event yet
    x = cruise_states(b, 0.7)
    obs = b.obstacle(0.7)
    assert obs.xy_m[0, 0] - s.obstacle_a_m - x[0, 0] == pytest.approx(15.0)
    assert not b.event(0.7, x, obs)[0] and b.event(1.0, x, obs)[0]
    assert b.lead_travel_m(20.0)[0] == pytest.approx(b.lead_travel_m(30.0)[0])  # it stands


def test_lead_that_stops_during_the_ramp():
    b = ScenarioBatch(lead_braking(v0_mps=1.0, lead_jerk_mps3=2.0, lead_decel_mps2=8.0, pre_event_s=0.0), 1)
    t_stop = np.sqrt(2 * 1.0 / 2.0)  # v0 = j t^2 / 2
    assert b.lead_travel_m(t_stop)[0] == pytest.approx(1.0 * t_stop - 2.0 * t_stop**3 / 6)
    assert b.lead_travel_m(10.0)[0] == pytest.approx(b.lead_travel_m(t_stop)[0])


def test_batches_carry_per_episode_values_and_reject_mixtures():
    b = ScenarioBatch([sudden_obstacle("8x5", mu=0.75), sudden_obstacle("5x4", mu=0.9, obstacle_y_m=1.0)], 2)
    np.testing.assert_allclose(b.mu, [0.75, 0.9])
    np.testing.assert_allclose(b.obstacle(0.0).a_m, [8.0, 5.0])
    np.testing.assert_allclose(b.obstacle(0.0).xy_m[:, 1], [0.0, 1.0])
    assert ScenarioBatch(sudden_obstacle(), 3).initial_state().shape == (3, 6)
    with pytest.raises(ValueError, match="one scenario kind"):
        ScenarioBatch([sudden_obstacle(), lead_braking()], 2)
    with pytest.raises(ValueError, match="entries"):
        ScenarioBatch([sudden_obstacle()] * 2, 3)


@pytest.mark.parametrize(
    "field, value",
    [("obstacle_a_m", -1.0), ("obstacle_b_m", 0.0), ("gap_m", 0.0), ("mu", 0.0), ("v0_mps", -1.0), ("kind", "tunnel")],
)
def test_nonsense_scenarios_fail_naming_the_field(field, value):
    with pytest.raises(ValidationError, match=field):
        ScenarioParams(**{field: value})
