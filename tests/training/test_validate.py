import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.geometry import h_ellipse
from training.reach.gridvi import ValueGrid
from training.reach.oracle import LibraryConfig, OracleConfig
from training.reach.validate import (
    LearnedVh,
    ValidationConfig,
    boundary_p95_m,
    compare_sets,
    run_validation,
)
from training.reach.validate_report import METRICS_NAME, REPORT_NAME, summary, write_all

STEP = 0.05
XS = np.arange(-10.0, 10.0 + STEP / 2, STEP)
YS = np.arange(-10.0, 10.0 + STEP / 2, STEP)
X, Y = np.meshgrid(XS, YS, indexing="ij")
R = np.hypot(X, Y)


def test_metrics_on_concentric_discs_with_known_answers():
    r0, r1, r2 = 2.0, 4.0, 6.0  # obstacle, predicted unsafe, reference unsafe
    free = R >= r0
    c = compare_sets(R <= r2, R <= r1, free, XS, YS)
    assert c.iou == pytest.approx(r1**2 / r2**2, rel=0.02)
    assert c.iou_free == pytest.approx((r1**2 - r0**2) / (r2**2 - r0**2), rel=0.02)
    assert c.false_safe_rate == pytest.approx((r2**2 - r1**2) / (r2**2 - r0**2), rel=0.02)
    assert c.false_unsafe_rate == 0.0
    assert c.boundary_p95_m == pytest.approx(r2 - r1, abs=STEP)
    # swapped roles: the prediction is too large, nothing unavoidable is called safe
    s = compare_sets(R <= r1, R <= r2, free, XS, YS)
    assert s.false_safe_rate == 0.0
    window_m2 = (XS[-1] - XS[0]) * (YS[-1] - YS[0])
    assert s.false_unsafe_rate == pytest.approx(math.pi * (r2**2 - r1**2) / (window_m2 - math.pi * r1**2), rel=0.02)
    assert s.n_false_unsafe == c.n_false_safe


def test_boundary_distance_of_shifted_half_planes_is_the_shift():
    for d in (0.5, 1.5, 3.0):
        assert boundary_p95_m(X < 0.0, X < d, XS, YS) == pytest.approx(d, abs=STEP)
    # a small far-away blob moves the 95th percentile only if it is more than 5 % of the points
    a = X < 0.0
    b = a | ((X - 8) ** 2 + (Y - 8) ** 2 < 0.2**2)
    assert boundary_p95_m(a, b, XS, YS) < STEP


def test_metric_edge_cases():
    none = np.zeros_like(X, dtype=bool)
    everything_free = np.ones_like(X, dtype=bool)
    c = compare_sets(none, none, everything_free, XS, YS)
    assert c.iou == 1.0 and c.boundary_p95_m == 0.0 and math.isnan(c.false_safe_rate)
    assert math.isinf(compare_sets(R < 3, none, everything_free, XS, YS).boundary_p95_m)
    with pytest.raises(ValueError, match="pred_unsafe"):
        compare_sets(R < 3, (R < 3)[:-1], everything_free, XS, YS)


TINY = ValidationConfig(
    name="tiny",
    speeds_mps=(12.5,),
    yaws_rad=(0.0,),
    ellipses_m=((8.0, 5.0),),
    window_x_m=(-24.0, 10.0),
    window_y_m=(-8.0, 8.0),
    step_m=1.0,
    mu_sensitivity=(0.75,),
    library_check=None,
    figure_speeds_mps=(12.5,),
    grid=ValueGrid(x_range_m=(-26.0, 12.0), y_range_m=(-10.0, 10.0), xy_step_m=1.0, yaw_step_rad=0.1,
                   v_levels_mps=(0.0, *np.arange(1.0, 12.01, 1.0), 12.5, 13.0)),
    oracle=OracleConfig(horizon_s=5.0, library=LibraryConfig(
        amplitude_multiples=(1.0, 2.0), amplitude_end_stop_fractions=(1.0,), steer_rates_radps=(1.5,),
        counter_hold_s=(0.6,), brake_levels=(1.3,), brake_rise_s=(0.1,), brake_steer_levels=(1.0,),
        brake_then_s=(0.4,), steer_then_s=(0.5,))),
)


def _obstacle_only(features):
    # a model that knows the obstacle but not the dynamics: V = h, no CARS in front of it
    f = np.asarray(features)
    return h_ellipse(f[:, 0], f[:, 1], f[:, 6], f[:, 7])


@pytest.fixture(scope="module")
def tiny_run():
    learned = LearnedVh(vh_fn=_obstacle_only, gamma=0.99, h_clip_min=-20.0, decision_dt_s=0.1, description="V = h double")
    return run_validation(TINY, learned)


def test_pipeline_catches_a_model_that_ignores_the_dynamics(tiny_run):
    c = tiny_run.slices[0].comparisons["learned|oracle"]
    assert c.n_ref_unsafe > 20  # the oracle finds a crescent in front of the obstacle ...
    assert c.false_safe_rate == 1.0 and c.iou_free == 0.0  # ... which V = h calls safe throughout
    assert c.boundary_p95_m > 2.0
    assert tiny_run.gamma_learner == 0.99 and tiny_run.h_clip_min == -20.0
    assert {r["mu"] for r in tiny_run.sensitivity} == {0.75}
    # the turning slices (vy, r != 0) run the oracle on the slice's own body state
    assert [(r.vx_mps, r.obstacle) for r in tiny_run.turning] == [
        (12.5, "ellipse a=8 m, b=5 m, vy -0.4 m/s, r 0.2 rad/s"), (12.5, "ellipse a=8 m, b=5 m, vy 0.3 m/s, r -0.1 rad/s")]
    turning = tiny_run.turning[0]
    assert turning.comparisons["learned|oracle"].false_safe_rate == 1.0  # V = h misses the crescent there too
    assert not np.array_equal(turning.unsafe["oracle"], tiny_run.slices[0].unsafe["oracle"])  # the body state matters


def test_grid_vi_at_gamma_one_agrees_with_the_oracle_on_most_of_a_slice(tiny_run):
    sl = tiny_run.slices[0]
    agree = (sl.unsafe["vi_1"] == sl.unsafe["oracle"]).mean()
    c = sl.comparisons["vi_1|oracle"]
    assert agree >= 0.95
    assert c.iou >= 0.8
    # the reduced model is the more agile one: what it calls unsafe the full vehicle cannot escape either
    assert c.false_unsafe_rate <= 0.02
    # the discount bias at γ = 0.99 over a 0.1 s step is small on this slice
    assert sl.comparisons["vi_learner|vi_1"].iou >= 0.9


def test_report_files(tiny_run, tmp_path: Path):
    report = write_all(tiny_run, tmp_path)
    text = report.read_text()
    assert report.name == REPORT_NAME
    assert "learned vs oracle" in text and "Goal not met" in text  # the V = h double must fail the goal
    data = json.loads((tmp_path / METRICS_NAME).read_text())
    assert data["goal_met"] is False
    assert data["summary"]["learned|oracle"]["false_safe_worst"] == 1.0
    assert len(data["turning"]) == 2 and "Turning or sliding car" in text
    fam = {f["family"]: f for f in data["families"]}
    assert fam["static ellipse a=8 m, b=5 m, μ 0.85"]["false_safe_worst"] == 1.0
    assert {"static ellipse a=8 m, b=5 m, μ 0.75", "ellipse a=8 m, b=5 m, vy -0.4 m/s, r 0.2 rad/s"} <= set(fam)
    assert summary(tiny_run)["learned|oracle"]["false_safe_pooled"] == 1.0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert "reach_fig2.png" in pngs and "reach_validation_turning.png" in pngs and any(p.startswith("reach_validation_ellipse") for p in pngs)
    for p in pngs:
        assert (tmp_path / p).stat().st_size > 10_000
        assert f"({p})" in text


def test_cli_is_registered_and_rejects_unknown_configs(capsys):
    from tools.cli import COMMANDS, main

    assert COMMANDS["validate-reach"][0] == "training.reach.validate_cli"
    with pytest.raises(SystemExit):
        main(["validate-reach", "--config", "huge"])
    assert "invalid choice" in capsys.readouterr().err


def test_learned_vh_loads_from_a_models_folder_with_its_gamma(tmp_path: Path):
    import onnx

    from controller.manifest import Manifest, Training, network_entry, write_manifest
    from training.reach.validate import load_learned_vh
    from controller.geometry import POSE_FEATURES, VH_FEATURES
    from tests.controller.onnx_models import C_VH, W_VH, qh_quadratic, vh_linear

    config = {"learn": {"gamma_end": 0.995, "h_clip_min": -15.0}, "dataset": {"decision_dt_s": 0.1}}
    training = Training(config=config, seed=3, git_commit="abc1234", validation={})
    entries = {}
    for role, model in (("vh", vh_linear(W_VH, C_VH)), ("qh", qh_quadratic(W_VH, C_VH, W_VH, 1.0))):
        path = tmp_path / f"{role}.onnx"
        onnx.save(model, path)
        features = POSE_FEATURES + (("delta_f_rad", "torque_nm") if role == "qh" else ())
        entries[role] = network_entry(role, path, model.graph.input[0].name, model.graph.output[0].name, training,
                                      features)  # fmt: skip
    write_manifest(Manifest(created_utc="2026-01-01T00:00:00Z", reachsteer_version="test", **entries), tmp_path)
    learned = load_learned_vh(tmp_path)  # an 8-input network fed from VH_FEATURES rows by name
    assert learned.gamma == 0.995 and learned.h_clip_min == -15.0 and learned.decision_dt_s == 0.1
    f = np.random.default_rng(0).normal(size=(70_000, len(VH_FEATURES))) * 10  # more rows than one inference chunk
    np.testing.assert_allclose(learned.vh_fn(f), f[:, :8] @ W_VH + C_VH, rtol=1e-5, atol=1e-4)
    (tmp_path / "vh.onnx").write_bytes(b"tampered")
    with pytest.raises(ValueError, match="sha256"):
        load_learned_vh(tmp_path)


MODELS = Path(__file__).resolve().parents[2] / "models"
# Regression bounds for the shipped V_h on a coarse grid (the goals, false-safe <= 1 % and IoU >= 0.9 at
# full resolution, are reported in docs/reach_v3/reachability_validation.md). The shipped v3 boundary
# lies within a grid cell of the oracle's, so on this coarse grid its false-safe states are boundary
# cells: measured 4.6 % pooled (worst slice 7.8 %), IoU mean 0.97. The first networks (v1) read 0 % /
# 0.73 here: their CARS was too large, not too small.
CI_FALSE_SAFE_POOLED = 0.06
CI_IOU_MIN = 0.9


@pytest.mark.skipif(not (MODELS / "manifest.json").is_file(), reason="no trained V_h shipped in models/ yet")
def test_shipped_vh_against_the_oracle_on_a_small_config():
    from training.reach.validate import load_learned_vh

    learned = load_learned_vh(MODELS)
    cfg = TINY.model_copy(update={"speeds_mps": (8.0, 12.5), "ellipses_m": ((8.0, 5.0), (6.5, 4.5)),
                                  "mu_sensitivity": (), "figure_speeds_mps": ()})
    val = run_validation(cfg, learned)
    s = summary(val)["learned|oracle"]
    assert s["false_safe_pooled"] <= CI_FALSE_SAFE_POOLED, s
    assert s["iou_worst"] >= CI_IOU_MIN, s
