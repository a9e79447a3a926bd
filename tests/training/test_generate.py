import hashlib
import json

import numpy as np
import pytest
from pydantic import ValidationError

from training.reach.augment import mirror_batch, translate_states
from training.reach.dataset import FIELDS, TransitionDataset
from training.reach.generate import (
    GenerateConfig,
    full_brake_torque_nm,
    generate,
    generate_batch,
    sample_obstacles,
    simulate,
)
from training.reach.strategies import ScriptedDriver, sample_plan
from training.reach.transitions import OUTCOMES, EpisodeRules, build_transitions
from training.sim.vehicle import VehicleParams

RULES = EpisodeRules()
N = 10  # fine steps per decision


def _line(x0, y0, vx, vy_world, n_fine, dt=0.01, decel=0.0):
    """Point-mass trajectory, yaw 0: states[1, T+1, 6] and zero inputs, for hand-checkable cases."""
    t = np.arange(n_fine + 1) * dt
    v = np.maximum(vx - decel * t, 0.0)
    x = x0 + np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])
    s = np.zeros((1, n_fine + 1, 6))
    s[0, :, 0] = x
    s[0, :, 1] = y0 + vy_world * t
    s[0, :, 3] = v
    s[0, :, 4] = vy_world
    u = np.zeros((1, n_fine, 2))
    u[0, :, 0] = np.linspace(0.0, 0.1, n_fine)  # a ramp, so the interval mean is checkable
    return s, u


def _first_hit(s, a, b):
    for i, (x, y) in enumerate(s[0, :, :2]):
        if 1.0 - (x / a) ** 2 - (y / b) ** 2 >= 0.0:
            return i
    return None


def test_collision_cuts_the_interval_at_the_impact_step():
    s, u = _line(-20.03, 0.5, 10.0, 0.0, 300)
    batch, outcome, n_trans = build_transitions(s, u, [5.0], [4.0], N, RULES)
    hit = _first_hit(s, 5.0, 4.0)
    assert outcome[0] == OUTCOMES.index("collision")
    assert n_trans[0] == (hit - 1) // N + 1 == len(batch["h"])
    np.testing.assert_allclose(batch["x_next"][-1, :2], s[0, hit, :2], rtol=1e-6)
    assert batch["h_next"][-1] >= 0.0 and np.all(batch["h_next"][:-1] < 0.0)
    assert batch["done"][-1] and not batch["done"][:-1].any()
    k = n_trans[0] - 1
    np.testing.assert_allclose(batch["u"][-1, 0], u[0, k * N : hit, 0].mean(), rtol=1e-6)
    np.testing.assert_allclose(batch["u"][0, 0], u[0, :N, 0].mean(), rtol=1e-6)
    # Full intervals: x_next of one transition is x of the next.
    np.testing.assert_array_equal(batch["x_next"][:-2], batch["x"][1:-1])


def test_passing_is_terminal_once_beyond_the_tip_and_moving_away():
    s, u = _line(-20.03, 4.5, 10.0, 0.0, 600)  # lateral offset 4.5 > b: never hits
    batch, outcome, n_trans = build_transitions(s, u, [5.0], [4.0], N, RULES)
    k_ref = next(k for k in range(1, 61) if s[0, k * N, 0] > 5.0)
    assert outcome[0] == OUTCOMES.index("passed") and n_trans[0] == k_ref
    assert batch["done"][-1] and batch["done"].sum() == 1
    assert batch["x_next"][-1, 0] > 5.0 and np.all(batch["h_next"] < 0.0)


def test_stopping_is_terminal_and_leaving_or_time_limit_truncate():
    s, u = _line(-40.0, 0.0, 10.0, 0.0, 400, decel=8.0)  # stops after 12.5 m, 1.25 s
    batch, outcome, n_trans = build_transitions(s, u, [5.0], [4.0], N, RULES)
    k_ref = next(k for k in range(1, 41) if s[0, k * N, 3] <= RULES.v_stop_mps)
    assert outcome[0] == OUTCOMES.index("stopped") and n_trans[0] == k_ref and batch["done"][-1]

    s, u = _line(-40.0, 3.0, 10.0, 6.0, 400)  # drifts sideways out of the region
    batch, outcome, n_trans = build_transitions(s, u, [5.0], [4.0], N, RULES)
    k_ref = next(k for k in range(1, 41) if abs(s[0, k * N, 1]) > 4.0 + RULES.roi_lateral_m)
    assert outcome[0] == OUTCOMES.index("left_roi") and n_trans[0] == k_ref and not batch["done"].any()

    s, u = _line(-80.0, 0.0, 10.0, 0.0, 200)  # 2 s are not enough to reach the obstacle
    batch, outcome, n_trans = build_transitions(s, u, [5.0], [4.0], N, RULES)
    assert outcome[0] == OUTCOMES.index("time_limit") and n_trans[0] == 20 and not batch["done"].any()

    # Only the first n_steps of a trajectory count (a log segment that ends early).
    batch, outcome, n_trans = build_transitions(s, u, [5.0], [4.0], N, RULES, n_steps=np.array([95]))
    assert n_trans[0] == 9


def test_episode_starting_in_collision_yields_nothing():
    s, u = _line(0.0, 0.0, 10.0, 0.0, 100)
    batch, outcome, n_trans = build_transitions(s, u, [5.0], [4.0], N, RULES)
    assert n_trans[0] == 0 and outcome[0] == -1 and len(batch["h"]) == 0


def _run(plan, x0, n_fine=400):
    drv = ScriptedDriver(plan)
    return simulate(x0, np.full(len(x0), 0.8), lambda t, x, active: drv.action(t, 0.01), VehicleParams(), 0.01, n_fine)


def _rows_close(b1, b2, atol=1e-4):
    assert len(b1["h"]) == len(b2["h"])
    for k in FIELDS:
        np.testing.assert_allclose(b1[k].astype(np.float64), b2[k].astype(np.float64), atol=atol, err_msg=k)


def test_mirror_and_translation_match_direct_simulation():
    rng = np.random.default_rng(5)
    n = 64
    kinds = rng.choice(["swerve", "brake_steer", "nothing"], size=n)
    plan = sample_plan(rng, kinds, GenerateConfig().scripted, full_brake_torque_nm(VehicleParams()))
    a, b = np.full(n, 7.0), np.full(n, 4.0)
    x0 = np.column_stack(
        [rng.uniform(-40, -15, n), rng.uniform(-5, 5, n), rng.uniform(-0.1, 0.1, n), rng.uniform(8, 16, n),
         rng.uniform(-0.2, 0.2, n), rng.uniform(-0.05, 0.05, n)]
    )
    states, inputs = _run(plan, x0)
    base, outcome, _ = build_transitions(states, inputs, a, b, N, RULES)
    assert len(set(outcome.tolist())) >= 2  # the check covers more than one kind of ending

    # Mirror: simulate the mirrored start with mirrored steering.
    mx0 = x0 * np.array([1, -1, -1, 1, -1, -1])
    mplan = type(plan)(**{**plan.__dict__, "steer_dir": -plan.steer_dir})
    ms, mi = _run(mplan, mx0)
    direct, m_outcome, _ = build_transitions(ms, mi, a, b, N, RULES)
    np.testing.assert_array_equal(m_outcome, outcome)
    _rows_close(mirror_batch(base), direct)

    # Translation: start further away or closer, same manoeuvre; h recomputed, not copied.
    dx = rng.uniform(-8.0, 8.0, n)
    shifted, s_outcome, _ = build_transitions(translate_states(states, dx), inputs, a, b, N, RULES)
    ts, ti = _run(plan, x0 + np.column_stack([dx, np.zeros((n, 5))]))
    direct, d_outcome, _ = build_transitions(ts, ti, a, b, N, RULES)
    np.testing.assert_array_equal(s_outcome, d_outcome)
    _rows_close(shifted, direct)
    assert not np.array_equal(s_outcome, outcome)  # the shift changed some endings


def _tiny(**kw):
    return GenerateConfig(episodes=160, batch_size=64, seed=11, horizon_s=5.0, **kw)


def _digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_same_seed_same_bytes_any_worker_count(tmp_path):
    generate(_tiny(), tmp_path / "a", workers=1, shard_size=5000, progress=False)
    generate(_tiny(), tmp_path / "b", workers=2, shard_size=5000, progress=False)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    generate(_tiny().model_copy(update={"seed": 12}), tmp_path / "c", workers=1, shard_size=5000, progress=False)
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")


def test_manifest_recipe_and_stats_describe_the_data(tmp_path):
    cfg = _tiny()
    m = generate(cfg, tmp_path / "ds", workers=1, shard_size=4000, progress=False)
    ds = TransitionDataset(tmp_path / "ds")
    assert ds.manifest.decision_dt_s == pytest.approx(0.1)
    assert ds.manifest.recipe["config"] == json.loads(cfg.model_dump_json())
    assert ds.manifest.recipe["git_commit"]
    st = m.stats
    assert st["transitions_total"] == len(ds) == sum(st["transitions"].values())
    done = sum(int(s["done"].sum()) for s in ds.iter_shards())
    h_hit = sum(int((s["h_next"] >= 0).sum()) for s in ds.iter_shards())
    assert st["done"] == done and st["h_next_nonneg"] == h_hit
    assert sum(st["episodes"]["original"][o] for o in OUTCOMES) + st["episodes"]["original"]["starts_in_collision"] == 160
    # Every h_next >= 0 is a terminal transition; every terminal is a collision, pass or stop.
    for s in ds.iter_shards():
        assert np.all(s["done"][s["h_next"] >= 0])
        np.testing.assert_allclose(s["h"], 1 - (s["x"][:, 0] / s["x"][:, 6]) ** 2 - (s["x"][:, 1] / s["x"][:, 7]) ** 2, rtol=1e-5, atol=1e-5)
    n_orig = st["transitions"]["original"]
    assert st["transitions"]["mirrored"] == n_orig + st["transitions"]["translated"]
    assert st["augmented_share"] == pytest.approx(1 - n_orig / st["transitions_total"], abs=1e-6)
    assert 0.0 < st["collision_episode_share"]["original"] < 1.0


def test_held_out_obstacle_size_is_never_drawn():
    cfg = GenerateConfig()
    a, b = sample_obstacles(np.random.default_rng(0), 200_000, cfg.obstacle)
    near = (np.abs(a - 6.5) <= 0.25) & (np.abs(b - 4.5) <= 0.25)
    assert not near.any() and np.all(b <= a)
    assert a.min() < 5.0 and a.max() > 8.0 and b.min() < 4.0 and b.max() > 5.0  # covers 5x4 .. 8x5 and beyond
    batch, _ = generate_batch(GenerateConfig(episodes=256, batch_size=256, horizon_s=2.0), 0)
    assert not ((np.abs(batch["x"][:, 6] - 6.5) <= 0.25) & (np.abs(batch["x"][:, 7] - 4.5) <= 0.25)).any()


@pytest.mark.parametrize(
    ("update", "field"),
    [
        ({"decision_dt_s": 0.015}, "decision_dt_s"),
        ({"initial": {"speed_mps": (16.0, 8.0)}}, "speed_mps"),
        ({"strategy_weights": {"teleport": 1.0}}, "teleport"),
        ({"scripted": {"steer_rate_radps": (0.0, 1.0)}}, "steer_rate_radps"),
        ({"episodes": 0}, "episodes"),
    ],
)
def test_bad_config_names_the_field(update, field):
    with pytest.raises(ValidationError, match=field):
        GenerateConfig(**update)


def test_cli_generate_info_and_errors(tmp_path, capsys):
    from tools.cli import main

    cfg = tmp_path / "recipe.toml"
    cfg.write_text('horizon_s = 3.0\nbatch_size = 32\n[augment]\ntranslations = 1\n')
    argv = ["dataset", "generate", "--out", str(tmp_path / "ds"), "--episodes", "40", "--seed", "4"]
    assert main(argv + ["--config", str(cfg), "--workers", "1", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    ds = TransitionDataset(tmp_path / "ds")
    assert summary["transitions"] == len(ds) > 0
    rc = ds.manifest.recipe["config"]
    assert (rc["episodes"], rc["seed"], rc["horizon_s"], rc["augment"]["translations"]) == (40, 4, 3.0, 1)
    assert main(["dataset", "info", str(tmp_path / "ds")]) == 0
    assert json.loads(capsys.readouterr().out)["transitions"] == len(ds)
    # An existing dataset is not replaced by accident; a bad field is named.
    assert main(argv + ["--workers", "1", "--no-progress"]) == 1
    assert "already holds a dataset" in capsys.readouterr().err
    cfg.write_text("horizon_s = -1.0\n")
    assert main(argv + ["--config", str(cfg), "--overwrite", "--no-progress"]) == 1
    assert "horizon_s" in capsys.readouterr().err


def test_driver_strategy_reproduces_the_episode_runner():
    """A driver-model episode of the generator equals the project's episode runner for the same
    driver, insight, perception distance and obstacle (the runner starts at the origin instead)."""
    import dataclasses

    from training.reach.generate import EpisodeBatch, _mixed_policy
    from training.sim.driver import DriverParams
    from training.sim.episode import run_episodes
    from training.sim.scenario import ScenarioParams

    fixed = {"t_m_s": 0.4, "t_n1_s": 0.2, "t_n2_s": 0.1, "k_lambda": 12.0, "l_s_m": 20.0, "sigma_rad": 0.0, "alpha_vd": 1.0}
    cfg = GenerateConfig(driver={"params": {k: (v, v) for k, v in fixed.items()}, "cai": (0.4, 0.4), "perception_gap_m": (15.0, 15.0)})
    a, b, v0, start_gap, y0, mu = 8.0, 5.0, 12.5, 27.5, 1.0, 0.8
    episodes = EpisodeBatch(
        strategy=np.array(["driver"]),
        x0=np.array([[-(a + start_gap), y0, 0.0, v0, 0.0, 0.0]]),
        friction=np.array([mu]),
        a_m=np.array([a]),
        b_m=np.array([b]),
        lead_v0_mps=np.zeros(1),
        lead_brake_s=np.full(1, np.inf),
        lead_decel_mps2=np.zeros(1),
    )
    params = VehicleParams()
    policy = _mixed_policy(np.random.default_rng(0), episodes, cfg, params, episodes.obstacle_track(np.arange(301) * 0.01))
    states, inputs = simulate(episodes.x0, episodes.friction, policy, params, 0.01, 300)

    capped = dataclasses.replace(params, max_brake_torque_nm=0.95 * full_brake_torque_nm(params))
    scenario = ScenarioParams(obstacle_a_m=a, obstacle_b_m=b, obstacle_y_m=-y0, gap_m=15.0, v0_mps=v0, pre_event_s=(start_gap - 15.0) / v0, mu=mu)
    ref = run_episodes(scenario, DriverParams(**fixed), 0.4, vehicle_params=capped, duration_s=3.0)
    n = 300 if not ref.outcome.collided[0] else int(round(ref.outcome.t_collision_s[0] / 0.01))
    np.testing.assert_allclose(inputs[0, :n], ref.trajectory.u_d[0, :n], atol=1e-9)
    track = states[0, : n + 1].copy()
    track[:, 0] += a + start_gap  # the runner's car starts at X = 0
    track[:, 1] -= y0
    np.testing.assert_allclose(track, ref.trajectory.x[0, : n + 1], atol=1e-6)
    assert np.ptp(inputs[0, :n, 0]) > 0.02  # the driver did steer


def test_stopping_ended_episodes_early_changes_no_transition(monkeypatch):
    from training.reach import transitions

    cfg = GenerateConfig(episodes=120, batch_size=120, seed=8)
    early, early_stats = generate_batch(cfg, 0)
    monkeypatch.setattr(transitions.EndTracker, "update", lambda self, i, x: np.zeros(len(x), dtype=bool))
    full, full_stats = generate_batch(cfg, 0)
    assert early_stats == full_stats and sum(full_stats["episodes"]["translated"].values()) == 240
    for k in FIELDS:
        np.testing.assert_array_equal(early[k], full[k], err_msg=k)


def test_bad_driver_ranges_name_the_field():
    with pytest.raises(ValidationError, match="t_m_s"):
        GenerateConfig(driver={"params": {"t_m_s": (0.1, 9.0)}})
    with pytest.raises(ValidationError, match="cai"):
        GenerateConfig(driver={"cai": (0.2, 1.5)})
    with pytest.raises(ValidationError, match="bogus"):
        GenerateConfig(driver={"params": {"bogus": (0.0, 1.0)}})


def test_lead_track_cruises_brakes_to_a_stop_and_stands():
    from training.reach.generate import EpisodeBatch

    n = 3
    ep = EpisodeBatch(strategy=np.array(["nothing"] * n), x0=np.zeros((n, 6)), friction=np.full(n, 0.8),
                      a_m=np.full(n, 5.0), b_m=np.full(n, 2.5), lead_v0_mps=np.array([0.0, 10.0, 10.0]),
                      lead_brake_s=np.array([np.inf, np.inf, 1.0]), lead_decel_mps2=np.array([0.0, 0.0, 5.0]))  # fmt: skip
    t = np.arange(0.0, 6.0, 0.01)
    pos, vel = ep.obstacle_track(t)
    np.testing.assert_array_equal(pos[0], 0.0)
    np.testing.assert_allclose(pos[1], 10.0 * t)
    np.testing.assert_allclose(vel[2][t <= 1.0], 10.0)
    assert vel[2][-1] == 0.0 and pos[2][-1] == pytest.approx(10.0 + 10.0**2 / (2 * 5.0))  # v0^2 / 2d after onset
    np.testing.assert_allclose(np.diff(pos[2]) / 0.01, 0.5 * (vel[2][1:] + vel[2][:-1]), atol=1e-9)


def test_moving_obstacles_and_friction_are_in_the_features():
    from controller.geometry import VH_FEATURES

    cfg = GenerateConfig(episodes=64, batch_size=64, seed=4)
    batch, _ = generate_batch(cfg, 0)
    x = batch["x"]
    ovx, mu = x[:, VH_FEATURES.index("obstacle_vx_mps")], x[:, VH_FEATURES.index("friction_mu")]
    assert (ovx == 0.0).any() and (ovx > 0.0).any() and (ovx >= 0.0).all()
    assert cfg.initial.friction[0] <= mu.min() and mu.max() <= cfg.initial.friction[1]
    # h is the constraint of the relative position: the obstacle-frame state moves with the lead
    a, b = x[:, VH_FEATURES.index("obstacle_a_m")], x[:, VH_FEATURES.index("obstacle_b_m")]
    np.testing.assert_allclose(batch["h"], 1.0 - (x[:, 0] / a) ** 2 - (x[:, 1] / b) ** 2, rtol=1e-4, atol=1e-4)
