"""Transition dataset for reachability learning, stored as memory-mapped numpy shards.

Layout of a dataset folder:

    manifest.json          DatasetManifest: fields, dtypes, shard sizes, recipe, outcome mix
    shard-00000/x.npy      [n, 8] float32, state features in geometry.VH_FEATURES order (obstacle frame)
    shard-00000/u.npy      [n, 2] float32, action [delta_f_rad, torque_nm]
    shard-00000/x_next.npy [n, 8] float32, successor features one decision step later
    shard-00000/h.npy      [n]    float32, h(x) (Definition-1 sign: >= 0 collision)
    shard-00000/h_next.npy [n]    float32, h(x_next)
    shard-00000/done.npy   [n]    bool, x_next is terminal (collision or the episode ended)
    ...

Shards are written whole and then renamed into place, and the manifest is written last,
so a crashed generation run never leaves a dataset that reads as complete.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from controller.geometry import VH_FEATURES

FIELDS: dict[str, tuple[type, int | None]] = {
    # name: (dtype, width of the last axis or None for a vector)
    "x": (np.float32, len(VH_FEATURES)),
    "u": (np.float32, 2),
    "x_next": (np.float32, len(VH_FEATURES)),
    "h": (np.float32, None),
    "h_next": (np.float32, None),
    "done": (np.bool_, None),
}
MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1


class DatasetManifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format_version: int = FORMAT_VERSION
    features: list[str] = Field(default_factory=lambda: list(VH_FEATURES))
    action: list[str] = Field(default_factory=lambda: ["delta_f_rad", "torque_nm"])
    decision_dt_s: float = Field(gt=0.0, description="time between x and x_next")
    shard_sizes: list[int] = Field(default_factory=list)
    recipe: dict[str, Any] = Field(default_factory=dict, description="how the data was made: enough to reproduce it")
    stats: dict[str, Any] = Field(default_factory=dict, description="episode and outcome counts, augmentation share")

    @property
    def n_transitions(self) -> int:
        return int(sum(self.shard_sizes))


class DatasetError(ValueError):
    """A dataset folder is missing, incomplete or does not match its manifest."""


def _check_batch(batch: dict[str, NDArray[Any]]) -> int:
    missing = set(FIELDS) - set(batch)
    extra = set(batch) - set(FIELDS)
    if missing or extra:
        raise DatasetError(f"transition batch fields: missing {sorted(missing)}, unexpected {sorted(extra)}")
    n = len(batch["h"])
    for name, (_, width) in FIELDS.items():
        arr = np.asarray(batch[name])
        expected = (n,) if width is None else (n, width)
        if arr.shape != expected:
            raise DatasetError(f"field {name!r} has shape {arr.shape}, expected {expected}")
        if arr.dtype != np.bool_ and not np.all(np.isfinite(arr)):
            raise DatasetError(f"field {name!r} holds non-finite values")
    return n


class ShardWriter:
    """Append transition batches; writes a shard each `shard_size` transitions; `close()` writes the manifest."""

    def __init__(self, root: Path | str, decision_dt_s: float, shard_size: int = 1_000_000, overwrite: bool = False):
        self.root = Path(root)
        if (self.root / MANIFEST_NAME).exists() and not overwrite:
            raise DatasetError(f"{self.root} already holds a dataset (pass overwrite=True to replace it)")
        if self.root.exists() and overwrite:
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest = DatasetManifest(decision_dt_s=decision_dt_s)
        self.shard_size = int(shard_size)
        self._pending: dict[str, list[NDArray[Any]]] = {k: [] for k in FIELDS}
        self._n_pending = 0

    def append(self, batch: dict[str, NDArray[Any]]) -> None:
        n = _check_batch(batch)
        for name, (dtype, _) in FIELDS.items():
            self._pending[name].append(np.asarray(batch[name], dtype=dtype))
        self._n_pending += n
        while self._n_pending >= self.shard_size:
            self._flush(self.shard_size)

    def _flush(self, n: int) -> None:
        joined = {k: np.concatenate(v) for k, v in self._pending.items()}
        index = len(self.manifest.shard_sizes)
        tmp = self.root / f".tmp-shard-{index:05d}"
        tmp.mkdir(exist_ok=True)
        for name, arr in joined.items():
            np.save(tmp / f"{name}.npy", arr[:n])
        os.replace(tmp, self.root / f"shard-{index:05d}")
        self.manifest.shard_sizes.append(n)
        self._pending = {k: [v[n:]] for k, v in joined.items()}
        self._n_pending -= n

    def close(self, recipe: dict[str, Any] | None = None, stats: dict[str, Any] | None = None) -> DatasetManifest:
        if self._n_pending:
            self._flush(self._n_pending)
        self.manifest.recipe = recipe or {}
        self.manifest.stats = stats or {}
        tmp = self.root / (MANIFEST_NAME + ".tmp")
        tmp.write_text(self.manifest.model_dump_json(indent=2))
        os.replace(tmp, self.root / MANIFEST_NAME)
        return self.manifest


class TransitionDataset:
    """Read-only view over a dataset folder; arrays are memory-mapped, never loaded whole."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        path = self.root / MANIFEST_NAME
        if not path.exists():
            raise DatasetError(f"{self.root}: no {MANIFEST_NAME} (not a dataset, or generation did not finish)")
        self.manifest = DatasetManifest.model_validate(json.loads(path.read_text()))
        if self.manifest.format_version != FORMAT_VERSION:
            raise DatasetError(f"{path}: format_version {self.manifest.format_version}, expected {FORMAT_VERSION}")
        if tuple(self.manifest.features) != VH_FEATURES:
            raise DatasetError(f"{path}: features {self.manifest.features} differ from {list(VH_FEATURES)}")
        self.shards: list[dict[str, NDArray[Any]]] = []
        for i, n in enumerate(self.manifest.shard_sizes):
            shard = {name: np.load(self.root / f"shard-{i:05d}" / f"{name}.npy", mmap_mode="r") for name in FIELDS}
            for name, arr in shard.items():
                if len(arr) != n:
                    raise DatasetError(f"shard {i} field {name!r} has {len(arr)} rows, manifest says {n}")
            self.shards.append(shard)
        self._offsets = np.concatenate([[0], np.cumsum(self.manifest.shard_sizes)]).astype(np.int64)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def gather(self, index: NDArray[np.int64]) -> dict[str, NDArray[Any]]:
        """Rows at global indices (any order), as in-memory arrays."""
        index = np.asarray(index, dtype=np.int64)
        shard_of = np.searchsorted(self._offsets, index, side="right") - 1
        out = {
            name: np.empty((len(index),) + (() if w is None else (w,)), dtype=dt) for name, (dt, w) in FIELDS.items()
        }
        for s in np.unique(shard_of):
            sel = shard_of == s
            local = np.sort(index[sel] - self._offsets[s])
            order = np.argsort(np.argsort(index[sel] - self._offsets[s]))
            for name in FIELDS:
                out[name][sel] = self.shards[s][name][local][order]
        return out

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, NDArray[Any]]:
        return self.gather(rng.integers(0, len(self), size=batch_size))

    def iter_shards(self) -> Iterator[dict[str, NDArray[Any]]]:
        yield from self.shards
