"""Export of the learned V_h and Q_h to ONNX with `models/manifest.json` (the controller's schema).

Each graph takes one float32 tensor [N, n_features] of raw SI features in the role's order and
returns float32 [N, 1] in units of h; the normalisation is inside the graph. An export is refused
unless onnxruntime reproduces torch within `PARITY_ATOL` on `PARITY_ROWS` samples.
"""

from __future__ import annotations

import json
import os
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import structlog
import torch
from numpy.typing import NDArray
from torch import nn

from controller.version import __version__
from controller.geometry import QH_FEATURES, VH_FEATURES
from controller.manifest import (
    MANIFEST_NAME,
    Manifest,
    ManifestError,
    NetworkEntry,
    Role,
    Training,
    load_manifest,
    network_entry,
    write_manifest,
)
from controller.models import FEATURES_METADATA_KEY, session_options
from training.reach.dataset import TransitionDataset
from training.reach.learn import Networks, QEnsemble, TrainResult, dataset_fingerprint
from training.reach.provenance import git_commit

OPSET = 17
INPUT_NAME = "features"
PARITY_ROWS = 10_000
PARITY_ATOL = 1e-5
FILES: dict[Role, str] = {"vh": "vh.onnx", "qh": "qh.onnx"}
log = structlog.get_logger("reachsteer.export")


class ExportError(RuntimeError):
    """The exported graph does not reproduce the torch network."""


def export_onnx(net: nn.Module, features: tuple[str, ...], output_name: str, path: Path, atol: float = PARITY_ATOL) -> float:
    """Write `net` as ONNX (dynamic batch, opset 17, feature names in the metadata); returns the
    largest |torch - onnxruntime| over PARITY_ROWS in-range samples, and raises ExportError above
    `atol` (float32 cannot promise 1e-5 on the far-out inputs where |V_h| grows large)."""
    net = net.eval()
    example = torch.zeros(2, len(features))
    tmp = path.with_name(path.name + ".tmp")
    with warnings.catch_warnings():
        # The TorchScript exporter needs no onnxscript and handles these plain MLPs exactly.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        torch.onnx.export(net, (example,), str(tmp), input_names=[INPUT_NAME], output_names=[output_name],
                          dynamic_axes={INPUT_NAME: {0: "batch"}, output_name: {0: "batch"}},
                          opset_version=OPSET, dynamo=False)
    model = onnx.load(str(tmp))
    onnx.helper.set_model_props(model, {FEATURES_METADATA_KEY: json.dumps(list(features))})
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    err = parity_error(net, tmp)
    if not err <= atol:
        tmp.unlink()
        raise ExportError(f"{path.name}: onnxruntime differs from torch by {err:.3g} > {atol}")
    os.replace(tmp, path)
    return err


def parity_samples(net: nn.Module, n: int = PARITY_ROWS, seed: int = 0) -> NDArray[np.float32]:
    """Raw features within the data's range (mean +- 2 std of the network's own normalisation)."""
    first = net.heads[0] if isinstance(net, QEnsemble) else net
    mean, std = first.in_mean.numpy().astype(np.float64), first.in_std.numpy().astype(np.float64)
    rng = np.random.default_rng(seed)
    return (mean + std * rng.uniform(-2.0, 2.0, size=(n, len(mean)))).astype(np.float32)


def parity_error(net: nn.Module, onnx_path: Path, n: int = PARITY_ROWS) -> float:
    """Largest |torch - onnxruntime| on n in-range samples, run with the controller's session options."""
    x = parity_samples(net, n)
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    sess = ort.InferenceSession(str(onnx_path), session_options(), providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {INPUT_NAME: x})
    if got.shape != want.shape or got.dtype != np.float32:
        return float("inf")
    return float(np.max(np.abs(got - want)))


def training_record(result: TrainResult, ds: TransitionDataset, recipe: str | None, train_command: str | None) -> Training:
    """Provenance stored with both networks: config as run, dataset identity, recipe, metrics."""
    cfg = result.networks.config
    source = git_commit()
    # bool(): an unknown tree (outside git) is recorded as not dirty, as before.
    commit, dirty = source["git_commit"], bool(source["git_dirty"])
    config: dict[str, Any] = {
        "learn": cfg.model_dump(),
        "steps_done": result.step,
        "dataset": {
            "path": str(ds.root),
            "manifest_sha256": dataset_fingerprint(ds),
            "n_transitions": len(ds),
            "decision_dt_s": ds.manifest.decision_dt_s,
            "recipe": ds.manifest.recipe,
            "stats": ds.manifest.stats,
        },
        "recipe": recipe,
        "train_command": train_command,
        # The operator's parameters at the top level, where validation reads them.
        "gamma_end": cfg.gamma_end,
        "decision_dt_s": ds.manifest.decision_dt_s,
        "h_clip_min": cfg.h_clip_min,
        "collision_value": cfg.collision_value,
        "git_dirty": dirty,
        "torch_version": torch.__version__,
        "train_steps_per_s": round(result.steps_per_s, 1),
        "train_wall_s": round(result.wall_s, 1),
    }
    return Training(config=config, seed=cfg.seed, git_commit=commit, validation={k: float(v) for k, v in result.metrics.items()})


def _warn_if_policy_dropped(out_dir: Path) -> None:
    # The policy takes V_h as an input: one trained against the old V_h must not run with the new one.
    try:
        old = load_manifest(out_dir / MANIFEST_NAME)
    except ManifestError:
        return
    if old.policy is not None:
        log.warning("policy_dropped", file=old.policy.file, reason="V_h changed; retrain the policy against it")


def export_models(result: TrainResult, ds: TransitionDataset, out_dir: Path | str, recipe: str | None = None,
                  train_command: str | None = None) -> Path:
    """vh.onnx, qh.onnx and manifest.json into out_dir (manifest written last); returns the manifest path.
    `recipe` is the one command that rebuilds dataset and models, `train_command` the training half."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    nets: Networks = result.networks
    training = training_record(result, ds, recipe, train_command)
    entries: dict[Role, NetworkEntry] = {}
    for role, net, features in (("vh", nets.vh, VH_FEATURES), ("qh", nets.qh, QH_FEATURES)):
        path = out_dir / FILES[role]
        export_onnx(net, features, role, path)
        entries[role] = network_entry(role, path, INPUT_NAME, role, training)
    manifest = Manifest(created_utc=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                        reachsteer_version=__version__, vh=entries["vh"], qh=entries["qh"])
    _warn_if_policy_dropped(out_dir)
    return write_manifest(manifest, out_dir)
