import json

import numpy as np
import pytest
import torch

from training.reach import learn, learn_cli
from training.reach.dataset import TransitionDataset
from training.reach.learn import LearnConfig, ResumeError, expectile_loss, gamma_at, q_target, train

from . import point_mass

# Small enough for seconds on two cores, large enough to resolve the point-mass CARS.
RECOVER = dict(steps=3000, batch_size=512, hidden=64, layers=2, n_q=2, lr=1e-3, gamma_start=0.9, gamma_end=0.999,
               polyak_tau=0.02, expectile_v=0.99, eval_every=1000, checkpoint_every=1000, val_rows=5000, norm_rows=20_000)
TINY = dict(steps=200, batch_size=64, hidden=16, layers=2, n_q=2, eval_every=50, checkpoint_every=100,
            block_steps=50, val_rows=500, norm_rows=2000)


@pytest.fixture(scope="module")
def recovered(tmp_path_factory):
    root = tmp_path_factory.mktemp("recover")
    ds = TransitionDataset(point_mass.write_dataset(root / "ds", 50_000, seed=0))
    return ds, train(ds, LearnConfig(**RECOVER), root / "run", progress=False)


def test_point_mass_truth_is_what_it_claims():
    # Independent of the learner: the bang-bang answer against exhaustive 3-action search on a few states.
    rng = np.random.default_rng(4)
    f = point_mass.sample_states(rng, 60)
    f[:, 0] = -f[:, 6] - rng.uniform(0.0, 3.0, size=60)  # close in front: short horizons, mixed answers
    truth = point_mass.true_unsafe(f)
    for i in range(len(f)):
        frontier = f[i : i + 1]
        escaped = False
        while len(frontier):
            nxt = np.concatenate([point_mass.step(frontier, np.full(len(frontier), d))
                                  for d in (-point_mass.DELTA_MAX_RAD, 0.0, point_mass.DELTA_MAX_RAD)])
            nxt = nxt[point_mass.h_ellipse(nxt[:, 0], nxt[:, 1], nxt[:, 6], nxt[:, 7]) < 0.0]
            if (nxt[:, 0] > nxt[:, 6]).any():
                escaped = True
                break
            frontier = np.unique(np.round(nxt, 6), axis=0)
        assert escaped == (not truth[i])
    assert 0 < truth.sum() < len(truth)


def test_learner_recovers_the_known_cars(recovered):
    _, result = recovered
    f = point_mass.sample_states(np.random.default_rng(123), 20_000)
    truth = point_mass.true_unsafe(f)
    pred = result.networks.vh_numpy(f) > 0.0
    assert 0.05 < truth.mean() < 0.5
    # This small config reaches ~92 % agreement, ~1 % false-safe, ~9 % false-unsafe (docs/reachability.md):
    # the errors lean to "unsafe", and the bounds leave room for platform differences only.
    assert (pred == truth).mean() >= 0.88
    assert (truth & ~pred).sum() / truth.sum() <= 0.04  # false-safe rate of the unavoidable states


def test_v_lies_below_q_on_the_data(recovered):
    ds, result = recovered
    rows = ds.gather(np.arange(0, len(ds), 7))
    v = result.networks.vh_numpy(rows["x"])
    q = result.networks.qh_numpy(np.concatenate([rows["x"], rows["u"]], axis=1))
    assert np.mean(v <= q) >= 0.8
    assert np.mean(q - v) > 0.0


def test_training_log_has_losses_and_validation(recovered):
    _, result = recovered
    rows = [json.loads(line) for line in (result.run_dir / learn.LOG_NAME).read_text().splitlines()]
    assert [r["step"] for r in rows] == [1000, 2000, 3000]
    assert rows[-1]["q_loss"] < rows[0]["q_loss"]
    assert rows[-1]["val_q_pos_before_collision"] >= 0.95  # Q_h >= h(x') >= 0 when the successor collides


def test_resume_continues_identically(tmp_path):
    ds = TransitionDataset(point_mass.write_dataset(tmp_path / "ds", 3000, seed=1))
    cfg = LearnConfig(**TINY)
    straight = train(ds, cfg, tmp_path / "a", progress=False)
    train(ds, cfg, tmp_path / "b", stop_after=100, progress=False)
    resumed = train(ds, cfg, tmp_path / "b", progress=False)
    assert resumed.step == straight.step == cfg.steps
    for a, b in ((straight.networks.vh, resumed.networks.vh), (straight.networks.qh, resumed.networks.qh)):
        for (name, ta), tb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
            assert torch.equal(ta, tb), name
    log_a = [json.loads(x) for x in (tmp_path / "a" / learn.LOG_NAME).read_text().splitlines()]
    log_b = [json.loads(x) for x in (tmp_path / "b" / learn.LOG_NAME).read_text().splitlines()]
    drop = ("steps_per_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in log_a] == [
        {k: v for k, v in r.items() if k not in drop} for r in log_b]


def test_resume_refuses_another_config(tmp_path):
    ds = TransitionDataset(point_mass.write_dataset(tmp_path / "ds", 3000, seed=1))
    train(ds, LearnConfig(**TINY), tmp_path / "run", stop_after=50, progress=False)
    with pytest.raises(ResumeError, match="expectile_v"):
        train(ds, LearnConfig(**{**TINY, "expectile_v": 0.97}), tmp_path / "run", progress=False)


def test_gamma_schedule_rises_to_gamma_end():
    cfg = LearnConfig(steps=1000, gamma_start=0.9, gamma_end=0.999, gamma_ramp_frac=0.5)
    g = np.array([gamma_at(s, cfg) for s in range(1001)])
    assert g[0] == pytest.approx(0.9) and g[500] == pytest.approx(0.999) and g[-1] == pytest.approx(0.999)
    assert np.all(np.diff(g) >= 0.0)
    assert 1.0 / (1.0 - g[250]) == pytest.approx(np.sqrt(10.0 * 1000.0))  # horizon grows geometrically


def test_bellman_target_eq3_with_terminals_and_clip():
    cfg = LearnConfig(h_clip_min=-20.0, collision_value=1.0)
    h = torch.tensor([-2.0, -2.0, -0.5, -50.0, -3.0, -4.0, -0.5])
    v_next = torch.tensor([-5.0, -1.0, -9.0, -40.0, -30.0, 3.0, -9.0])
    h_next = torch.tensor([-3.0, -1.5, 0.1, -45.0, -25.0, -6.0, 0.2])
    done = torch.tensor([False, False, True, False, False, True, False])
    g = 0.9
    got = q_target(h, v_next, h_next, done, g, cfg).numpy()
    want = [
        0.1 * -2.0 + 0.9 * -2.0,  # max{h, V'} = h
        0.1 * -2.0 + 0.9 * -1.0,  # bootstrapped V'
        0.1 * -0.5 + 0.9 * 1.0,  # collided successor: absorbing at collision_value
        0.1 * -20.0 + 0.9 * -20.0,  # both clipped
        0.1 * -3.0 + 0.9 * -3.0,  # V' below h' is lifted to h' = -25, then max with h
        0.1 * -4.0 + 0.9 * -4.0,  # terminal without collision: V' = h' = -6 (the network's 3 is ignored)
        0.1 * -0.5 + 0.9 * 1.0,  # h' >= 0 is a collision even if not flagged done
    ]
    np.testing.assert_allclose(got, want, rtol=1e-6)


@pytest.mark.parametrize("v", [0.7, 0.9, 0.99])
def test_eq6_minimiser_leans_to_the_smallest_q(v):
    q = torch.tensor([-3.0, 1.0, 2.0, 4.0])
    grid = torch.linspace(-4.0, 5.0, 90_001)
    loss = expectile_loss(q[None, :] - grid[:, None], v).mean(dim=1)
    best = float(grid[torch.argmin(loss)])
    # Closed form of the reverse expectile: v * sum_{q<V}(V-q) = (1-v) * sum_{q>V}(q-V).
    lo = q[q < best]
    hi = q[q > best]
    assert v * float((best - lo).sum()) == pytest.approx((1 - v) * float((hi - best).sum()), abs=1e-3)
    assert best < float(q.mean())


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="expectile_v"):
        LearnConfig(expectile_v=0.3)  # v <= 0.5 would make V_h the mean or max of Q_h
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"gamma_end": 1.5}))
    with pytest.raises(ValueError, match="gamma_end"):
        learn_cli.load_config(path, seed=None, steps=None)
    path.write_text(json.dumps({"eval_every": 75, "block_steps": 50}))
    with pytest.raises(ValueError, match="eval_every"):
        learn_cli.load_config(path, seed=None, steps=None)


def test_cli_trains_and_exports(tmp_path):
    from tools.cli import main

    point_mass.write_dataset(tmp_path / "ds", 3000, seed=2)
    (tmp_path / "cfg.json").write_text(json.dumps(TINY))
    argv = ["train-reach", "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "models"),
            "--config", str(tmp_path / "cfg.json"), "--seed", "4", "--run-dir", str(tmp_path / "run")]
    assert main(argv) == 0
    manifest = json.loads((tmp_path / "models" / "manifest.json").read_text())
    assert manifest["vh"]["training"]["seed"] == 4
    assert main(argv[:-2] + ["--run-dir", str(tmp_path / "run"), "--steps", "300"]) == 2  # config differs: refused
