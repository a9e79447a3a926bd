"""The seed x method sweep: a local Ray instance and local processes give the same results."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training.rl.sac import Args
from training.rl.sweep import run_sweep, sweep_jobs

TIMING = {"wall_s", "sps"}


def _tiny(tmp: Path) -> Args:
    return Args(total_timesteps=480, num_envs=4, learning_starts=240, pretrain_steps=10, pretrain_actions=1,
                log_every=240, checkpoint_every=480, hidden=16, batch_size=32, updates_per_step=1, out_dir=str(tmp))


def _strip(results: list[dict]) -> list[str]:
    """Everything but the timings, as JSON (NaN compares equal there: no episode ended yet)."""
    out = []
    for r in results:
        r = {k: v for k, v in r.items() if k not in TIMING}
        r["curve"] = [{k: v for k, v in row.items() if k not in TIMING} for row in r["curve"]]
        r["args"] = {k: v for k, v in r["args"].items() if k != "out_dir"}
        out.append(json.dumps(r, sort_keys=True))
    return out


def test_sweep_jobs_one_per_method_and_seed(tmp_path: Path) -> None:
    jobs = sweep_jobs(_tiny(tmp_path), [1, 2], ["reach", "state"])
    assert [(j.method, j.seed, j.reach_init) for j in jobs] == [
        ("reach", 1, True), ("reach", 2, True), ("state", 1, False), ("state", 2, False)]
    assert len({j.out_dir for j in jobs}) == 4


@pytest.mark.slow
def test_two_run_sweep_on_local_ray_equals_local_processes(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    ray_res = run_sweep(_tiny(tmp_path / "ray"), [1, 2], ["reach"], backend="ray", workers=2)
    proc_res = run_sweep(_tiny(tmp_path / "proc"), [1, 2], ["reach"], backend="process", workers=2)
    assert len(ray_res) == 2 and _strip(ray_res) == _strip(proc_res)
    assert _strip(ray_res)[0] != _strip(ray_res)[1]  # the seeds differ
    assert (tmp_path / "ray" / "reach-s2" / "progress.csv").is_file()


@pytest.mark.slow
def test_a_sweep_run_equals_the_single_run_of_its_seed(tmp_path: Path) -> None:
    """The shipped policy comes from a sweep run; models/reproduce.sh rebuilds it with the single-run
    command of its seed: both are `train.run` of the same args but the folder and the progress bar."""
    import torch

    from training.rl.train import run

    (swept,) = run_sweep(_tiny(tmp_path / "sweep"), [3], ["reach"], workers=1)
    single = run(Args(**{**_tiny(tmp_path / "single").__dict__, "seed": 3, "progress": True}))
    actor = single.agent.actor.state_dict()
    swept_actor = torch.load(tmp_path / "sweep" / "reach-s3" / "checkpoint.pt", weights_only=False)["actor"]
    assert all(torch.equal(actor[k], swept_actor[k]) for k in actor)
    same = ("episodes", "episodic_return", "alpha", "qf_loss", "actor_loss")  # JSON: NaN (no episode yet) reads equal
    assert json.dumps([[r[k] for k in same] for r in swept["curve"]]) == json.dumps([[r[k] for k in same] for r in single.log_rows])


@pytest.mark.slow
def test_the_checkpoint_at_k_steps_of_a_longer_run_is_the_end_of_a_k_step_run(tmp_path: Path, monkeypatch) -> None:
    """So a longer run's k-step checkpoint (and its log rows up to k) stands for a k-step run of that seed."""
    import torch

    from training.rl import sac
    from training.rl.train import run

    short = _tiny(tmp_path / "short")
    long = Args(**{**short.__dict__, "total_timesteps": 2 * short.total_timesteps, "out_dir": str(tmp_path / "long"),
                   "checkpoint_every": short.total_timesteps})  # fmt: skip
    end = run(short)
    first: list[dict] = []  # the long run's first checkpoint, read before the next one overwrites it
    save = sac._save

    def save_and_read(path, *a, **k):  # noqa: ANN001, ANN002, ANN003
        save(path, *a, **k)
        if not first:
            first.append(torch.load(path, weights_only=False))

    monkeypatch.setattr(sac, "_save", save_and_read)
    run(long)
    (at_k,) = first
    assert at_k["global_step"] == short.total_timesteps
    actor = end.agent.actor.state_dict()
    assert all(torch.equal(actor[k], at_k["actor"][k]) for k in actor)
    same = ("episodes", "episodic_return", "alpha", "qf_loss")
    assert json.dumps([[r[k] for k in same] for r in at_k["log_rows"]]) == json.dumps([[r[k] for k in same] for r in end.log_rows])
