import numpy as np
import pytest

from training.reach.dataset import DatasetError, ShardWriter, TransitionDataset


def _batch(rng, n):
    return {
        "x": rng.normal(size=(n, 10)),
        "u": rng.normal(size=(n, 2)),
        "x_next": rng.normal(size=(n, 10)),
        "h": rng.normal(size=n),
        "h_next": rng.normal(size=n),
        "done": rng.random(n) < 0.1,
    }


def test_round_trip_across_shards(tmp_path):
    rng = np.random.default_rng(1)
    batches = [_batch(rng, n) for n in (70, 45, 130)]
    w = ShardWriter(tmp_path / "ds", decision_dt_s=0.1, shard_size=100)
    for b in batches:
        w.append(b)
    m = w.close(recipe={"seed": 1}, stats={"episodes": 3})
    assert m.shard_sizes == [100, 100, 45]
    ds = TransitionDataset(tmp_path / "ds")
    assert len(ds) == 245 and ds.manifest.recipe == {"seed": 1}
    full = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
    idx = rng.integers(0, 245, size=500)  # unsorted, with repeats, across shard borders
    got = ds.gather(idx)
    for k in full:
        np.testing.assert_array_equal(got[k], full[k][idx].astype(got[k].dtype))


def test_incomplete_dataset_is_refused(tmp_path):
    w = ShardWriter(tmp_path / "ds", decision_dt_s=0.1, shard_size=10)
    w.append(_batch(np.random.default_rng(0), 25))  # two shards on disk, no manifest yet
    with pytest.raises(DatasetError, match="manifest"):
        TransitionDataset(tmp_path / "ds")


def test_bad_batches_are_rejected_whole(tmp_path):
    w = ShardWriter(tmp_path / "ds", decision_dt_s=0.1)
    b = _batch(np.random.default_rng(0), 5)
    with pytest.raises(DatasetError, match="'u'"):
        w.append({**b, "u": b["u"][:, :1]})
    with pytest.raises(DatasetError, match="non-finite"):
        w.append({**b, "h": np.full(5, np.nan)})
    with pytest.raises(DatasetError, match="missing"):
        w.append({k: v for k, v in b.items() if k != "done"})
    assert w.close().n_transitions == 0


def test_existing_dataset_not_overwritten_by_accident(tmp_path):
    ShardWriter(tmp_path / "ds", decision_dt_s=0.1).close()
    with pytest.raises(DatasetError, match="already"):
        ShardWriter(tmp_path / "ds", decision_dt_s=0.1)
