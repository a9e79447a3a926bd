"""`reachsteer demo` end to end on the fixture networks (the trained ones come later): the
report is complete, the two runs differ only in the arming, the recorded shared-control run
replays to the same decisions, the default models folder is models/, and missing models are
named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tools import cli
from controller.config import parse_config
from controller.models import load_models
from controller.safety import Mode
from tools.replay import replay_log
from tools.ticks import read_csv
from tests.controller import onnx_models as om

FAST_S = "3.0"  # the obstacle appears at 2 s


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory) -> Path:
    return om.write_default_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def report(models_dir: Path, tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("demo")
    out = work / "report"
    # the fixture networks live on the paper's V_h scale: the controller gets the paper's authority settings
    toml = work / "controller.toml"
    toml.write_text('[bus]\ninterface = "virtual"\nchannel = "unused"\n[authority]\n'
                    + "".join(f"{k} = {v}\n" for k, v in om.PAPER_AUTHORITY.items()), encoding="utf-8")
    cfg = ["--config", str(toml)]
    assert cli.main(["demo", "--models", str(models_dir), "--out", str(out), "--duration", FAST_S, "--quiet", *cfg]) == 0
    return out


def test_the_report_is_complete(report: Path) -> None:
    for name in ("summary.md", "summary.json", "overview.png", "path.png", "steering.png", "vh.png", "episodes.png",
                 "driver_alone_ticks.csv", "shared_control_ticks.csv", "shared_control.blf"):  # fmt: skip
        assert (report / name).stat().st_size > 0, name
    md = (report / "summary.md").read_text()
    assert "| | driver alone | shared control |" in md and "| collision |" in md and "M.F.D." in md and "M.N.S.A.D." in md
    summary = json.loads((report / "summary.json").read_text())
    assert set(summary["runs"]) == {"driver_alone", "shared_control"}
    assert summary["driver"] == {"cai": 0.3, "t_m_s": 0.75} and summary["duration_s"] == float(FAST_S)
    for run in summary["runs"].values():
        assert run["outcome"]["t_event_s"] == pytest.approx(2.0, abs=0.011)  # same scenario in both
    rec = summary["runs"]["shared_control"]["recording"]
    assert rec["error"] is None and rec["frames_dropped"] == 0 and rec["frames_written"] > 1000


def test_only_shared_control_intervenes(report: Path) -> None:
    summary = json.loads((report / "summary.json").read_text())
    alone, shared = (read_csv(report / f"{k}_ticks.csv") for k in ("driver_alone", "shared_control"))
    # The unarmed controller monitors (it computes V_h once the obstacle is described) but never commands.
    assert not (alone["mode"] == Mode.ACTIVE).any() and not alone["cmd_active"].any()
    assert np.isfinite(alone["v_h"]).any()
    assert summary["runs"]["driver_alone"]["controller"]["engagement_share"] == 0.0
    assert summary["runs"]["driver_alone"]["steering"]["mnsad_after_event"] == 0.0  # nothing but the driver steered
    assert (shared["mode"] == Mode.ACTIVE).any() and shared["cmd_active"].any()
    assert summary["runs"]["shared_control"]["controller"]["engagement_share"] > 0.0
    assert summary["runs"]["shared_control"]["steering"]["mnsad_after_event"] > 0.0
    # Identical until the machine first acts: same driver, same noise, same car.
    first = int(np.flatnonzero(shared["cmd_active"] > 0)[0])
    np.testing.assert_array_equal(alone["x_m"][:first], shared["x_m"][:first])
    np.testing.assert_array_equal(alone["delta_d_rad"][:first], shared["delta_d_rad"][:first])


def test_the_recorded_run_replays_to_the_same_decisions(report: Path, models_dir: Path) -> None:
    config = parse_config({"bus": {"interface": "virtual"}, "authority": om.PAPER_AUTHORITY})  # the demo's config
    result = replay_log(report / "shared_control.blf", config, load_models(models_dir, require_policy=True))
    assert result.diff["matched"], result.diff["first_mismatch"]
    live, replayed = read_csv(report / "shared_control_ticks.csv"), result.table.columns()
    n = len(replayed["t_s"])  # the last command answers a tick the simulator no longer received
    assert n >= len(live["t_s"]) - 1
    for column in ("u_f_rad", "gamma", "v_h", "mode", "fault_bits", "x_m", "delta_d_rad"):
        np.testing.assert_array_equal(replayed[column], live[column][:n], err_msg=column)


def test_models_default_to_the_models_folder(models_dir: Path, tmp_path: Path, monkeypatch) -> None:
    import controller.resources

    monkeypatch.setattr(controller.resources, "models_dir", lambda: models_dir)
    out = tmp_path / "r"
    assert cli.main(["demo", "--out", str(out), "--duration", "2.5", "--quiet", "--no-record"]) == 0
    assert json.loads((out / "summary.json").read_text())["models"]["dir"] == str(models_dir)
    assert not (out / "shared_control.blf").exists()


def test_missing_models_fail_naming_the_manifest(tmp_path: Path, monkeypatch, capsys) -> None:
    import controller.resources

    def absent() -> Path:
        raise FileNotFoundError("reachsteer resource folder 'models' not found")

    monkeypatch.setattr(controller.resources, "models_dir", absent)
    assert cli.main(["demo", "--out", str(tmp_path / "r"), "--quiet"]) == 78
    assert "models/manifest.json" in capsys.readouterr().err
    empty = tmp_path / "models"
    empty.mkdir()
    assert cli.main(["demo", "--models", str(empty), "--out", str(tmp_path / "r"), "--quiet"]) == 78
    assert str(empty / "manifest.json") in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing half-written


def test_a_duration_before_the_event_is_refused(capsys) -> None:
    assert cli.main(["demo", "--duration", "1.0"]) == 2
    assert "--duration" in capsys.readouterr().err
