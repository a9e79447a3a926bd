"""Export of the deterministic policy to ONNX for the controller's `policy` action source.

The graph takes one float32 tensor [N, 15] of raw SI features in `geometry.POLICY_FEATURES`
order and returns float32 [N, 1]: u_m = max_angle_rad * tanh(mean) in rad, the normalisation
inside. The ONNX writer and the parity check (onnxruntime within 1e-5 of torch on 10,000 samples
in the range of the normalisation, else `ExportError`) are the reachability export's.
The manifest gets the role `policy` next to the V_h and Q_h the policy was trained against
(copied with their entries from the source models folder), with its provenance: the SAC args,
the env configuration, the recipe, seed, commit and the evaluation metrics given.
"""

from __future__ import annotations

import dataclasses
import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from controller.geometry import POLICY_FEATURES
from controller.manifest import MANIFEST_NAME, Training, load_manifest, network_entry, write_manifest
from controller.resources import models_dir as shipped_models_dir
from training.reach.export import INPUT_NAME, export_onnx
from training.reach.provenance import git_commit
from training.rl.env import steering_limit_rad
from training.rl.sac import Actor, Args, DeterministicPolicy
from training.rl.train import env_config

POLICY_FILE = "policy.onnx"
OUTPUT_NAME = "u_m"


class ExportablePolicy(DeterministicPolicy):
    """The deterministic policy with the normalisation statistics where the export's parity
    sampler looks for them (in_mean, in_std)."""

    @property
    def in_mean(self) -> torch.Tensor:
        return self.actor.norm.mean

    @property
    def in_std(self) -> torch.Tensor:
        return self.actor.norm.std


def export_policy_onnx(actor: Actor, scale_rad: float, path: Path) -> float:
    """Write policy.onnx; returns the torch/onnxruntime parity error (raises ExportError above 1e-5)."""
    return export_onnx(ExportablePolicy(actor, scale_rad), POLICY_FEATURES, OUTPUT_NAME, path)


def export_policy(actor: Actor, args: Args, out_dir: Path | str, metrics: dict[str, float] | None = None,
                  recipe: str | None = None) -> Path:  # fmt: skip
    """policy.onnx + manifest.json (with the source folder's V_h, Q_h and calibration) into out_dir."""
    if args.method != "reach":
        raise ValueError(f"only the 'reach' policy takes the controller's POLICY_FEATURES, not {args.method!r}")
    out_dir = Path(out_dir)
    src = Path(args.models_dir) if args.models_dir else shipped_models_dir()
    manifest = load_manifest(src / MANIFEST_NAME)
    out_dir.mkdir(parents=True, exist_ok=True)
    if out_dir.resolve() != src.resolve():  # the manifest is copied whole: every file it names goes along
        files = [manifest.vh.file, manifest.qh.file] + ([manifest.calibration.file] if manifest.calibration else [])
        for name in files:
            shutil.copy2(src / name, out_dir / name)
    cfg = env_config(args)
    path = out_dir / POLICY_FILE
    parity = export_policy_onnx(actor, steering_limit_rad(cfg), path)
    source = git_commit()
    config: dict[str, Any] = {
        "sac": dataclasses.asdict(args), "env": cfg.model_dump(mode="json"), "recipe": recipe,
        "vh_sha256": manifest.vh.sha256, "qh_sha256": manifest.qh.sha256, "git_dirty": bool(source["git_dirty"]),
        "torch_version": torch.__version__, "decision_dt_s": 0.01,
    }  # fmt: skip
    validation = {"onnx_parity_max_abs_rad": parity, **{k: float(v) for k, v in (metrics or {}).items()}}
    training = Training(config=config, seed=args.seed, git_commit=source["git_commit"], validation=validation)
    entry = network_entry("policy", path, INPUT_NAME, OUTPUT_NAME, training)
    created = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return write_manifest(manifest.model_copy(update={"policy": entry, "created_utc": created}), out_dir)


def load_actor(checkpoint: Path | str, args: Args, n_obs: int = len(POLICY_FEATURES)) -> Actor:
    """The actor of a train-rl checkpoint."""
    actor = Actor(n_obs, 1, args.hidden)
    actor.load_state_dict(torch.load(checkpoint, weights_only=False)["actor"])
    return actor.eval()
