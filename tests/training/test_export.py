import json

import numpy as np
import onnxruntime as ort
import pytest
import torch
from numpy.typing import NDArray

from controller.geometry import FEATURE_UNITS, QH_FEATURES, VH_FEATURES
from controller.manifest import load_manifest, sha256_file
from controller.models import FEATURES_METADATA_KEY, load_models
from training.reach import export
from training.reach.dataset import TransitionDataset
from training.reach.learn import LearnConfig, build_networks, train

from . import point_mass


def sample_features(features: tuple[str, ...], n: int, seed: int = 0) -> NDArray[np.float32]:
    """Raw features spread over (and beyond) the range the vehicle sees: far from the normalisation."""
    span = {
        "x_rel_m": (-80.0, 40.0), "y_rel_m": (-25.0, 25.0), "yaw_rel_rad": (-0.8, 0.8), "vx_mps": (0.0, 20.0),
        "vy_mps": (-3.0, 3.0), "yaw_rate_radps": (-1.0, 1.0), "obstacle_a_m": (1.0, 12.0),
        "obstacle_b_m": (0.5, 8.0), "delta_f_rad": (-0.6, 0.6), "torque_nm": (-6000.0, 3000.0),
        "obstacle_vx_mps": (-5.0, 30.0), "friction_mu": (0.3, 1.2),
    }
    rng = np.random.default_rng(seed)
    lo, hi = np.array([span[f] for f in features]).T
    return rng.uniform(lo, hi, size=(n, len(features))).astype(np.float32)


SMALL = dict(steps=100, batch_size=64, hidden=16, layers=2, n_q=2, eval_every=50, checkpoint_every=50,
             block_steps=50, val_rows=500, norm_rows=2000)


def _numpy_forward(net, x):
    """Independent forward pass of a ValueNet from its weights: normalise, MLP (SiLU), rescale."""
    sd = {k: v.detach().numpy().astype(np.float64) for k, v in net.state_dict().items()}
    z = (x.astype(np.float64) - sd["in_mean"]) / sd["in_std"]
    linears = sorted({int(k.split(".")[1]) for k in sd if k.startswith("body.")})
    for i, idx in enumerate(linears):
        z = z @ sd[f"body.{idx}.weight"].T + sd[f"body.{idx}.bias"]
        if i < len(linears) - 1:
            z = z / (1.0 + np.exp(-z))
    return sd["out_offset"] + sd["out_scale"] * z


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    ds = TransitionDataset(point_mass.write_dataset(root / "ds", 4000, seed=3))
    result = train(ds, LearnConfig(**SMALL), root / "run", progress=False)
    out = root / "models"
    export.export_models(result, ds, out, recipe="pytest")
    return result, ds, out


def test_graph_applies_normalisation_to_raw_features(tmp_path):
    nets = build_networks(LearnConfig(hidden=16, layers=2))
    with torch.no_grad():  # far from identity, so a graph without it would be badly off
        nets.vh.in_mean.copy_(torch.tensor([-20.0, 1.0, 0.0, 12.0, 0.0, 0.0, 8.0, 5.0, 4.0, 0.82]))
        nets.vh.in_std.copy_(torch.tensor([15.0, 6.0, 0.1, 2.5, 0.5, 0.2, 2.0, 1.5, 5.0, 0.07]))
        nets.vh.out_offset.fill_(-6.0)
        nets.vh.out_scale.fill_(4.0)
    path = tmp_path / "vh.onnx"
    export.export_onnx(nets.vh, VH_FEATURES, "vh", path)
    x = sample_features(VH_FEATURES, 1000, seed=5)
    (got,) = ort.InferenceSession(str(path)).run(None, {export.INPUT_NAME: x})
    np.testing.assert_allclose(got[:, 0], _numpy_forward(nets.vh, x)[:, 0], atol=1e-4, rtol=1e-5)


def test_parity_on_10000_samples_and_dynamic_batch(trained):
    result, _, out = trained
    for name, net, features in (("vh", result.networks.vh, VH_FEATURES), ("qh", result.networks.qh, QH_FEATURES)):
        assert export.parity_error(net, out / f"{name}.onnx", n=10_000) <= 1e-5
        sess = ort.InferenceSession(str(out / f"{name}.onnx"))
        for n in (1, 7):
            (y,) = sess.run(None, {export.INPUT_NAME: sample_features(features, n)})
            assert y.shape == (n, 1) and y.dtype == np.float32


def test_exported_q_is_the_largest_head(trained):
    result, _, out = trained
    xu = sample_features(QH_FEATURES, 500, seed=9)
    heads = [_numpy_forward(h, xu)[:, 0] for h in result.networks.qh.heads]
    (got,) = ort.InferenceSession(str(out / "qh.onnx")).run(None, {export.INPUT_NAME: xu})
    np.testing.assert_allclose(got[:, 0], np.max(heads, axis=0), atol=1e-4, rtol=1e-5)


def test_manifest_follows_the_controller_schema_and_the_loader_accepts_it(trained):
    result, ds, out = trained
    m = load_manifest(out / "manifest.json")
    for role, features in (("vh", VH_FEATURES), ("qh", QH_FEATURES)):
        e = m.entry(role)
        assert e.file == f"{role}.onnx" and e.sha256 == sha256_file(out / e.file)
        assert [(f.name, f.unit) for f in e.inputs] == [(f, FEATURE_UNITS[f]) for f in features]
        assert e.output.sign == "positive_unsafe"
        assert e.training.seed == result.networks.config.seed
        cfg = e.training.config
        assert cfg["learn"] == result.networks.config.model_dump() and cfg["recipe"] == "pytest"
        assert cfg["h_clip_min"] == result.networks.config.h_clip_min
        assert cfg["dataset"]["n_transitions"] == len(ds)
        assert e.training.validation == pytest.approx(result.metrics)
        meta = ort.InferenceSession(str(out / e.file)).get_modelmeta().custom_metadata_map
        assert json.loads(meta[FEATURES_METADATA_KEY]) == list(features)
    models = load_models(out, require_policy=False)
    batch = models.vh.batch(4)
    batch.x[:] = sample_features(VH_FEATURES, 4, seed=2)
    np.testing.assert_allclose(batch.run(), result.networks.vh_numpy(batch.x), atol=1e-5)


def test_export_refuses_a_graph_that_does_not_reproduce_torch(tmp_path, monkeypatch):
    nets = build_networks(LearnConfig(hidden=8, layers=1))
    monkeypatch.setattr(export, "parity_error", lambda *a, **k: 1e-3)
    with pytest.raises(export.ExportError, match="differs from torch"):
        export.export_onnx(nets.vh, VH_FEATURES, "vh", tmp_path / "vh.onnx")
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_shipped_models_load_and_tell_obvious_states_apart():
    # The committed artifacts (models/reproduce.sh): the controller's loader accepts them, and
    # V_h separates a state 2 m in front of the 8 x 5 m ellipse at 15 m/s from one 60 m away.
    from pathlib import Path

    models = load_models(Path(__file__).parents[2] / "models", require_policy=False)
    batch = models.vh.batch(2)
    near_state = {"x_rel_m": -10.0, "vx_mps": 15.0, "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "friction_mu": 0.85}
    far_state = {**near_state, "x_rel_m": -68.0}
    batch.x[:] = [[s.get(f, 0.0) for f in models.vh.features] for s in (near_state, far_state)]
    near, far = batch.run()
    assert near > 0.0 > far
