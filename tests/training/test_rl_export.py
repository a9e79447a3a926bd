"""Policy export: ONNX parity with torch on 10,000 samples, the manifest, the controller's loader;
the evaluation's common random numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from controller.geometry import POLICY_FEATURES
from controller.models import Inference, load_models, session_options
from training.rl.env import EnvConfig
from training.rl.evaluate import argmin_source, driver_source, evaluate, wilson_interval
from training.rl.export import DeterministicPolicy, export_policy
from training.rl.sac import Actor, Args


def _actor() -> Actor:
    torch.manual_seed(0)
    actor = Actor(len(POLICY_FEATURES), 1, 32)
    rng = np.random.default_rng(1)
    actor.norm.fit(rng.normal(5.0, 3.0, size=(1000, len(POLICY_FEATURES))))
    return actor.eval()


def test_export_parity_manifest_and_controller_load(tmp_path: Path) -> None:
    actor = _actor()
    manifest = export_policy(actor, Args(hidden=32, seed=7), tmp_path, metrics={"success_rate": 0.5})
    models = load_models(tmp_path, require_policy=True)  # the controller's checks: sha256, features, shapes
    entry = models.policy.entry
    assert [f.name for f in entry.inputs] == list(POLICY_FEATURES) and entry.output.unit == "rad"
    assert entry.training.seed == 7 and entry.training.validation["success_rate"] == 0.5
    assert entry.training.validation["onnx_parity_max_abs_rad"] <= 1e-5
    assert manifest.parent == tmp_path and (tmp_path / "vh.onnx").is_file()
    # parity on 10,000 samples over the normalisation's range, checked here on its own
    rng = np.random.default_rng(2)
    x = (actor.norm.mean.numpy() + actor.norm.std.numpy() * rng.uniform(-3, 3, (10_000, len(POLICY_FEATURES))))
    x = x.astype(np.float32)
    with torch.no_grad():
        want = DeterministicPolicy(actor, 0.5)(torch.from_numpy(x)).numpy()
    sess = ort.InferenceSession(str(tmp_path / "policy.onnx"), session_options())
    (got,) = sess.run(None, {"features": x})
    assert np.max(np.abs(got - want)) <= 1e-5 and np.max(np.abs(want)) <= 0.5
    # the controller's per-tick call gives the same number
    inf = Inference(models, 42)
    inf.set_state(x[0, :8].astype(np.float64), float(x[0, 13]))
    u = inf.policy(*(float(v) for v in x[0, 8:]))
    assert u == pytest.approx(float(want[0, 0]), abs=1e-5)


def test_only_the_reach_policy_exports(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="POLICY_FEATURES"):
        export_policy(Actor(11, 1, 8), Args(method="state", hidden=8), tmp_path)


def test_sources_meet_the_same_episodes() -> None:
    cfg = EnvConfig(scenario={"duration_s": 0.5, "gap_m": (20.0, 30.0)})
    a = evaluate(argmin_source(cfg), cfg, cars=2, episodes_per_car=2, seed=11)
    d = evaluate(driver_source, cfg, cars=2, episodes_per_car=2, seed=11)
    keys = ("cai", "mu", "v0_mps", "t_m_s", "k_lambda")
    assert [[e[k] for k in keys] for e in a["episodes"]] == [[e[k] for k in keys] for e in d["episodes"]]
    assert a["metrics"]["episodes"] == 4 and a["metrics"]["active_share"] > 0.0


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(93, 100)
    assert lo == pytest.approx(0.8625, abs=1e-3) and hi == pytest.approx(0.9657, abs=1e-3)


def test_reach_labels_follow_qh_of_the_blended_angle() -> None:
    from controller.geometry import POLICY_FEATURES as F
    from training.rl.env import _Networks
    from training.rl.train import reach_labels

    cfg = EnvConfig()
    nets = _Networks(None)
    s = np.zeros((3, len(F)))
    s[:, :8] = [[-30.0, 0.0, 0.0, 12.5, 0.0, 0.0, 8.0, 5.0]] * 3
    s[:, F.index("gamma")] = [0.0, 1.0, 0.5]
    s[:, F.index("delta_d_rad")] = 0.1
    a = np.array([[1.0], [-0.4], [0.6]])
    u_f = np.array([0.1, -0.2, 0.5 * 0.3 + 0.5 * 0.1])  # gamma 0: the driver's angle whatever the action
    x = np.column_stack([s[:, :8], np.zeros(3), np.full(3, 0.85)])  # a static obstacle, nominal friction
    q = nets.qh(x, u_f, np.zeros(3))
    want = -20.0 / (1.0 + np.exp(-q / 2.0))
    np.testing.assert_allclose(reach_labels(nets, cfg, s, a), want, rtol=1e-6)


def test_train_rl_command_runs_and_exports(tmp_path: Path) -> None:
    from tools.cli import main

    rc = main(["train-rl", "--total-timesteps", "320", "--num-envs", "4", "--learning-starts", "160",
               "--pretrain-steps", "5", "--hidden", "16", "--batch-size", "32", "--log-every", "160",
               "--out-dir", str(tmp_path / "run"), "--no-progress", "--export", str(tmp_path / "models")])
    assert rc == 0 and (tmp_path / "run" / "summary.json").is_file() and (tmp_path / "run" / "learning_curve.png").is_file()
    assert load_models(tmp_path / "models", require_policy=True).policy is not None


def test_learning_curves_mean_and_standard_error(tmp_path: Path) -> None:
    from training.rl.plots import learning_curves

    def run(method: str, seed: int, offset: float) -> dict:
        curve = [{"episodes": 10 * k, "episodic_return": -50.0 + 5 * k + offset} for k in range(1, 6)]
        return {"args": {"method": method, "seed": seed}, "curve": curve}

    out = learning_curves([run("reach", 1, 0.0), run("reach", 2, 2.0), run("state", 1, -3.0)], tmp_path / "f8.png")
    assert out.stat().st_size > 1000
