import argparse

import numpy as np

from controller.geometry import QH_FEATURES, VH_FEATURES, h_ellipse
from controller.manifest import load_manifest
from controller.models import load_models
from training.reach import supervise
from training.reach.oracle import OracleConfig, RolloutOracle
from training.reach.shapes import Ellipse
from training.sim.vehicle import VehicleParams

PARAMS = VehicleParams()
TINY = {"labels": {"n_body": 4, "poses_per_body": 400, "horizon_s": 6.0},
        "fit": {"steps_v": 60, "steps_q": 60, "batch_size": 128, "hidden": 16, "layers": 2}}


def test_labels_are_the_oracle_value_of_their_own_states_and_skip_held_out_sizes():
    cfg = supervise.LabelConfig(**TINY["labels"])
    lab = supervise.label_values(cfg, seed=3, workers=1, progress=False)
    x, v = lab["x"], lab["v"]
    assert x.shape[1] == len(VH_FEATURES) and len(x) == len(v) > 100
    col = VH_FEATURES.index
    a, b = x[:, col("obstacle_a_m")], x[:, col("obstacle_b_m")]
    assert not np.any((np.abs(a - 6.5) < 0.25) & (np.abs(b - 4.5) < 0.25))
    assert (v > 0).any() and (v < 0).any()
    # re-derive a few static rows with the plain oracle (one ellipse, one body state at a time)
    static = np.flatnonzero(x[:, col("obstacle_vx_mps")] == 0.0)[:20]
    for i in static:
        o = RolloutOracle(Ellipse(a[i], b[i]), PARAMS, mu=x[i, col("friction_mu")], config=OracleConfig(horizon_s=6.0))
        assert o.value(x[i : i + 1, :6])[0] == np.float64(v[i])


def test_one_step_moves_with_the_obstacle_and_records_the_worst_h():
    cfg = supervise.LabelConfig()
    x = np.array([[-20.0, 0.0, 0.0, 12.0, 0.0, 0.0, 8.0, 5.0, 0.0, 0.85],
                  [-20.0, 0.0, 0.0, 12.0, 0.0, 0.0, 8.0, 5.0, 12.0, 0.85]])
    nxt, h = supervise.one_step(x, np.zeros((2, 2)), cfg, PARAMS)
    assert nxt[0, 0] > -20.0 + 1.1  # closes in on a static obstacle
    assert abs(nxt[1, 0] + 20.0) < 0.05  # keeps the gap to one at its own speed
    # straight running: h is monotone over the step, so its worst is at one end
    ends = np.maximum(h_ellipse(nxt[:, 0], nxt[:, 1], 8.0, 5.0), h_ellipse(x[:, 0], x[:, 1], 8.0, 5.0))
    np.testing.assert_allclose(h, np.maximum(ends, -20.0))


def test_mirror_flips_the_lateral_features_only():
    xu = np.arange(len(QH_FEATURES), dtype=float)[None] + 1.0
    m = supervise.mirror_features(xu, QH_FEATURES)[0]
    flipped = {"y_rel_m", "yaw_rel_rad", "vy_mps", "yaw_rate_radps", "delta_f_rad"}
    for i, name in enumerate(QH_FEATURES):
        assert m[i] == (-xu[0, i] if name in flipped else xu[0, i])


def test_command_exports_networks_the_controller_loads(tmp_path):
    import json

    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(TINY))
    out = tmp_path / "models"
    rc = supervise.main(argparse.Namespace(out=out, config=cfg_path, seed=1, workers=1, recipe="test recipe",
                                            label_cache=tmp_path / "labels.npz"))
    assert rc == 0
    manifest = load_manifest(out / "manifest.json")
    assert tuple(f.name for f in manifest.vh.inputs) == VH_FEATURES
    assert tuple(f.name for f in manifest.qh.inputs) == QH_FEATURES
    assert manifest.vh.training.config["recipe"] == "test recipe"
    assert manifest.vh.training.config["supervise"]["labels"]["n_body"] == 4
    models = load_models(out, require_policy=False)
    assert np.isfinite(models.vh.evaluate(np.zeros((3, len(VH_FEATURES))) + 1.0, VH_FEATURES)).all()


def test_safety_margin_leaves_at_most_alpha_of_the_held_out_unsafe_rows_safe():
    rng = np.random.default_rng(0)
    label = rng.uniform(-1.0, 1.0, 20_000)
    pred = label + rng.normal(0.0, 0.1, label.size)  # an unbiased fit with errors
    for alpha in (0.01, 0.005):
        m = supervise.safety_margin(pred, label, alpha)
        unsafe = label > 0
        assert m > 0.0
        assert np.mean(pred[unsafe] + m <= 0) <= alpha  # the bound on the rows it was computed on
        assert np.mean(pred[unsafe] + 0.9 * m <= 0) > alpha  # and no larger than needed
    assert supervise.safety_margin(pred, label, 0.0) == 0.0  # alpha 0: no margin
    assert supervise.safety_margin(label + 5.0, label, 0.01) == 0.0  # never negative
    assert supervise.safety_margin(pred, -np.abs(label), 0.01) == 0.0  # no unsafe rows


def test_raise_output_moves_every_q_head_and_the_value_alike():
    import torch

    from training.reach.learn import LearnConfig, QEnsemble, ValueNet

    cfg = LearnConfig(seed=0, hidden=8, layers=2, n_q=2)
    vh, qh = ValueNet(len(VH_FEATURES), cfg), QEnsemble(cfg)
    x, xu = torch.randn(5, len(VH_FEATURES)), torch.randn(5, len(QH_FEATURES))
    with torch.no_grad():
        v0, q0 = vh(x), qh(xu)
        for net in (vh, qh):
            supervise.raise_output(net, 0.25)
        assert torch.allclose(vh(x), v0 + 0.25) and torch.allclose(qh(xu), q0 + 0.25)
