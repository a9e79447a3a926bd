"""Policy export: ONNX parity with torch on 10,000 samples, the manifest, the controller's loader;
the evaluation's common random numbers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from controller.geometry import NOMINAL_FRICTION_MU, POLICY_FEATURES, STATE_FEATURES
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
    state = np.zeros(len(STATE_FEATURES))  # the pose features, a static obstacle, the nominal friction
    state[:8] = x[0, :8]
    state[STATE_FEATURES.index("friction_mu")] = NOMINAL_FRICTION_MU
    inf.set_state(state, float(x[0, 13]))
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
    first = load_models(tmp_path / "models", require_policy=True).policy
    assert first is not None and first.entry.training.validation["train_steps"] == 320
    # a finished run exports again from its checkpoint (--resume, nothing left to train): the same
    # network, with the recipe and an eval-rl table's metrics of a named source in the manifest
    table = tmp_path / "table1_cai03.json"
    seed7 = {"success_rate": 0.5, "success_ci95": [0.2, 0.8], "episodes": 2}
    table.write_text(json.dumps({"results": {"reach": {"metrics": {"success_rate": 0.75, "success_ci95": [0.5, 0.9],
                                                                   "episodes": 4, "members": {"reach-s7": seed7}}}}}))
    (tmp_path / "protocol.json").write_text(table.read_text())
    rc = main(["train-rl", "--total-timesteps", "320", "--num-envs", "4", "--learning-starts", "160", "--hidden", "16",
               "--out-dir", str(tmp_path / "run"), "--resume", "--no-progress", "--export", str(tmp_path / "again"),
               "--recipe", "the recipe", "--export-metrics", f"{table}:reach",
               "--export-metrics", f"{tmp_path / 'protocol.json'}:reach/reach-s7"])  # fmt: skip
    again = load_models(tmp_path / "again", require_policy=True).policy
    assert rc == 0 and again.entry.sha256 == first.entry.sha256
    v = again.entry.training.validation
    assert v["table1_cai03.success_rate"] == 0.75 and v["table1_cai03.success_ci95_lo"] == 0.5
    assert v["train_steps"] == 320 and again.entry.training.config["recipe"] == "the recipe"
    assert v["protocol.success_rate"] == 0.5 and v["protocol.episodes"] == 2  # the one run of a several-run source
    with pytest.raises(SystemExit, match="no source"):
        main(["train-rl", "--total-timesteps", "320", "--num-envs", "4", "--hidden", "16", "--out-dir", str(tmp_path / "run"),
              "--resume", "--no-progress", "--export", str(tmp_path / "bad"), "--export-metrics", f"{table}:argmin"])


def test_learning_curves_mean_and_standard_error(tmp_path: Path) -> None:
    from training.rl.plots import curve_stats, learning_curves

    def run(method: str, seed: int, offset: float) -> dict:
        curve = [{"episodes": 10 * k, "episodic_return": -50.0 + 5 * k + offset} for k in range(1, 6)]
        return {"args": {"method": method, "seed": seed}, "curve": curve}

    runs = [run("reach", 1, 0.0), run("reach", 2, 2.0), run("state", 1, -3.0)]
    runs[1]["curve"] = [{**r, "episodes": r["episodes"] + 5} for r in runs[1]["curve"]]  # seeds end episodes apart
    out = learning_curves(runs, tmp_path / "f8.png")
    assert out.stat().st_size > 1000
    stats = curve_stats(runs)
    reach = stats["reach"]
    assert reach.seeds == 2 and reach.episodes[0] == 15.0 and reach.episodes[-1] == 50.0
    # each seed interpolated on the common grid: seed 1 -50 + 0.5 e, seed 2 (5 episodes later) -50 + 0.5 (e - 5) + 2
    k = int(np.argmin(np.abs(reach.episodes - 20.0)))
    e = reach.episodes[k]
    y1, y2 = -50.0 + 0.5 * e, -50.0 + 0.5 * (e - 5.0) + 2.0
    assert reach.mean[k] == pytest.approx((y1 + y2) / 2) and reach.se[k] == pytest.approx(abs(y1 - y2) / 2)
    assert stats["state"].seeds == 1 and np.isnan(stats["state"].se).all()
    ablation = {**run("reach", 3, 0.0), "args": {"method": "reach", "seed": 3, "reach_init": False}}
    assert set(curve_stats([*runs, ablation])) == {"reach", "reach_no_init", "state"}  # the ablation is its own curve


def _run_folder(d: Path, method: str, hidden: int, seed: int) -> Path:
    from training.rl.env import OBSERVATION_FEATURES

    torch.manual_seed(seed)
    d.mkdir(parents=True)
    (d / "args.json").write_text(json.dumps({"method": method, "hidden": hidden, "seed": seed}))
    torch.save({"actor": Actor(len(OBSERVATION_FEATURES[method]), 1, hidden).state_dict()}, d / "checkpoint.pt")
    return d


def test_run_folders_of_one_method_split_the_cars_and_meet_the_same_episodes(tmp_path: Path) -> None:
    from training.rl.evaluate import car_blocks, member_metrics, resolve

    cfg = EnvConfig(scenario={"duration_s": 0.3, "gap_m": (20.0, 30.0)})
    dirs = [_run_folder(tmp_path / f"state-s{s}", "state", 8, s) for s in (1, 2)]
    src = resolve("m1=run:" + ",".join(str(d) for d in dirs), cfg)
    assert src.name == "m1" and src.method == "state" and src.members == ("state-s1", "state-s2")
    r = evaluate(src.act, cfg.model_copy(update={"method": src.method}), cars=3, episodes_per_car=2, seed=5)
    d = evaluate(driver_source, cfg, cars=3, episodes_per_car=2, seed=5)
    keys = ("cai", "mu", "v0_mps", "t_m_s", "car")
    assert sorted([e[k] for k in keys] for e in r["episodes"]) == sorted([e[k] for k in keys] for e in d["episodes"])
    members = member_metrics(r, src.members, 3)
    assert [m["episodes"] for m in members.values()] == [4, 2] and [len(b) for b in car_blocks(3, 2)] == [2, 1]
    # each block is its own run's actor: car 2 alone equals an evaluation with run 2 alone
    alone = evaluate(resolve(f"run:{dirs[1]}", cfg).act, cfg.model_copy(update={"method": "state"}), cars=3,
                     episodes_per_car=2, seed=5)  # fmt: skip
    mine = [e["return"] for e in r["episodes"] if e["car"] == 2]
    assert mine == pytest.approx([e["return"] for e in alone["episodes"] if e["car"] == 2], rel=1e-6)  # batch-size float noise
    other = evaluate(resolve(f"run:{dirs[0]}", cfg).act, cfg.model_copy(update={"method": "state"}), cars=3,
                     episodes_per_car=2, seed=5)  # fmt: skip
    assert mine != pytest.approx([e["return"] for e in other["episodes"] if e["car"] == 2], rel=1e-6)
    with pytest.raises(ValueError, match="one method"):
        resolve(f"run:{dirs[0]},{_run_folder(tmp_path / 'reach-s1', 'reach', 8, 1)}", cfg)


def test_robustness_table_counts_cars_entries(tmp_path: Path) -> None:
    from training.rl.evaluate import robustness_figure, robustness_markdown

    def m(entries: int) -> dict:
        return {"cars_entries": entries, "collisions": 0, "success_rate": 1 - entries / 10, "episodes": 10}

    cells = [{"t_m_s": t, "k_lambda": k, "results": {"reach": m(int(t > 0.5)), "argmin": m(0)}}
             for t in (0.3, 0.75) for k in (8.0, 25.0)]  # fmt: skip
    text = robustness_markdown(cells, "cmd")
    assert "**2** CARS entries in 40 | **0** CARS entries in 40" in text and "| 0.75 | 25.0 | 1 / 0 / 90.0 % |" in text
    assert robustness_figure(cells, tmp_path / "f13.png").stat().st_size > 1000


def test_table1_joins_files_of_the_same_episodes_and_states_the_ordering(tmp_path: Path) -> None:
    from training.rl.table1 import load_cell, main

    def m(success: float, mnsad: float) -> dict:
        return {"metrics": {"episodes": 10, "success_rate": success, "success_ci95": [0.0, 1.0], "cars_entries": 0,
                            "collisions": 0, "mfd_mean_m": 20.0, "mnsad_mean": mnsad, "mnsad_paper_mean": mnsad,
                            "mean_return": -1.0}}  # fmt: skip

    layout = "reachsteer eval-rl --cai 0.3 --cars 4 --seed 1 --out x"
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    a.write_text(json.dumps({"command": f"{layout} --source argmin", "results": {"argmin": m(1.0, 0.5)}}))
    b.write_text(json.dumps({"command": f"{layout} --source reach=run:x", "results": {
        "reach": m(0.9, 0.2), "potential": m(0.9, 0.3), "state": m(0.95, 0.1)}}))
    c.write_text(json.dumps({"command": "reachsteer eval-rl --cai 0.7 --cars 4 --seed 1", "results": {"driver": m(1, 0)}}))
    assert list(load_cell([a, b])) == ["state", "potential", "reach", "argmin"]
    with pytest.raises(ValueError, match="different episodes"):
        load_cell([a, c])
    assert main(["--cell", f"CAI 0.3={a},{b}", "--out", str(tmp_path / "t1")]) == 0
    text = (tmp_path / "t1.md").read_text()
    assert "does not hold (by success, then M.N.S.A.D.: state > reach > potential)" in text
    assert "| CAI 0.3 | Method 1 (SAC on the state) | 10 | 95.0 % (0.0-100.0) |" in text
