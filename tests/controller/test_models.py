"""Model loading: manifest checks (each mismatch names file and field) and inference with bound buffers."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import onnx
import pytest

from controller.geometry import ACTION_FEATURES, POLICY_FEATURES, POSE_FEATURES, STATE_FEATURES, VH_FEATURES
from controller.manifest import MANIFEST_NAME, ManifestError, load_manifest
from controller.models import Inference, load_models
from tests.controller import onnx_models as om


@pytest.fixture()
def models_dir(tmp_path: Path) -> Path:
    return om.write_default_models(tmp_path / "models")


def _edit_manifest(d: Path, edit) -> None:
    path = d / MANIFEST_NAME
    raw = json.loads(path.read_text())
    edit(raw)
    path.write_text(json.dumps(raw))


def _raises(d: Path, file_part: str, field: str, require_policy: bool = True) -> ManifestError:
    with pytest.raises(ManifestError) as e:
        load_models(d, require_policy=require_policy)
    assert file_part in e.value.file, e.value
    assert e.value.field == field, e.value
    assert file_part in str(e.value) and field in str(e.value)
    return e.value


def test_outputs_match_the_analytic_reference(models_dir: Path) -> None:
    m = load_models(models_dir, require_policy=True)
    rng = np.random.default_rng(1)
    s = rng.normal(size=(5, om.N_STATE))
    delta = rng.normal(scale=0.1, size=5)

    vb = m.vh.batch(5)
    vb.x[:] = s
    np.testing.assert_allclose(vb.run(), s @ om.W_VH + om.C_VH, rtol=1e-5, atol=1e-5)

    qb = m.qh.batch(5)
    qb.x[:, : om.N_STATE] = s
    qb.x[:, om.DELTA_COL] = delta
    want_q = s @ om.W_VH + om.C_VH + om.K_DELTA * (delta - s @ om.W_OPT) ** 2
    np.testing.assert_allclose(qb.run(), want_q, rtol=1e-5, atol=1e-5)

    pb = m.policy.batch(1)
    p = rng.normal(size=len(POLICY_FEATURES))
    pb.x[0] = p
    np.testing.assert_allclose(pb.run()[0], p @ om.W_POL + om.C_POL, rtol=1e-5, atol=1e-6)


def test_bound_buffers_are_reused_in_place(models_dir: Path) -> None:
    b = load_models(models_dir, require_policy=False).vh.batch(1)
    y = b.y
    outs = []
    for x_rel in (-10.0, -2.0, 3.0):
        b.x[0, 0] = x_rel
        assert b.run() is y
        outs.append(float(y[0]))
    np.testing.assert_allclose(outs, [om.W_VH[0] * v + om.C_VH for v in (-10.0, -2.0, 3.0)], rtol=1e-6)


def test_manifest_round_trip_and_hashes(models_dir: Path) -> None:
    m = load_models(models_dir, require_policy=True)
    assert set(m.hashes()) == {"vh", "qh", "policy"}
    assert m.manifest == load_manifest(models_dir / MANIFEST_NAME)
    assert [f.name for f in m.manifest.qh.inputs] == list(POSE_FEATURES + ACTION_FEATURES)


def test_policy_is_optional_only_when_not_required(tmp_path: Path) -> None:
    d = om.write_default_models(tmp_path, with_policy=False)
    assert load_models(d, require_policy=False).policy is None
    _raises(d, MANIFEST_NAME, "policy", require_policy=True)


def test_missing_file(models_dir: Path) -> None:
    (models_dir / "qh.onnx").unlink()
    _raises(models_dir, "qh.onnx", "qh.file")


def test_missing_manifest(tmp_path: Path) -> None:
    _raises(tmp_path, MANIFEST_NAME, "(file)")


def test_hash_mismatch(models_dir: Path) -> None:
    _edit_manifest(models_dir, lambda r: r["vh"].update(sha256="0" * 64))
    e = _raises(models_dir, "vh.onnx", "vh.sha256")
    assert "0" * 64 in e.problem


def test_corrupt_file_with_matching_hash(models_dir: Path) -> None:
    from controller.manifest import sha256_file

    (models_dir / "policy.onnx").write_bytes(b"not an onnx model")
    _edit_manifest(models_dir, lambda r: r["policy"].update(sha256=sha256_file(models_dir / "policy.onnx")))
    _raises(models_dir, "policy.onnx", "policy.file")


def test_feature_order_in_manifest(models_dir: Path) -> None:
    """The manifest may name any order, but it must be the order the model was exported for."""
    def swap(r):
        r["vh"]["inputs"][0], r["vh"]["inputs"][1] = r["vh"]["inputs"][1], r["vh"]["inputs"][0]
    _edit_manifest(models_dir, swap)
    _raises(models_dir, "vh.onnx", "vh.inputs")


@pytest.mark.parametrize("role", ["vh", "qh"])
def test_a_model_whose_inputs_the_runtime_cannot_supply_is_refused(models_dir: Path, role: str) -> None:
    _edit_manifest(models_dir, lambda r: r[role]["inputs"][1].update(name="road_grade_rad", unit="rad"))
    e = _raises(models_dir, MANIFEST_NAME, f"{role}.inputs", require_policy=False)
    assert "road_grade_rad" in e.problem


def test_a_qh_without_the_steering_input_is_refused(models_dir: Path) -> None:
    _edit_manifest(models_dir, lambda r: r["qh"].update(inputs=r["qh"]["inputs"][:8]))
    e = _raises(models_dir, MANIFEST_NAME, "qh.inputs", require_policy=False)
    assert "delta_f_rad" in e.problem


def test_todays_inputs_are_fed_by_name_from_the_state_vector(tmp_path: Path) -> None:
    """A network on today's VH_FEATURES (obstacle velocity and friction included) gets each of
    its inputs from the runtime's state vector by name, next to an old 8-input Q_h."""
    w = np.arange(1.0, len(VH_FEATURES) + 1.0) / 10.0
    d = om.write_models(tmp_path, om.vh_linear(w, 0.5, state=VH_FEATURES),
                        om.qh_quadratic(om.W_VH, om.C_VH, om.W_OPT, om.K_DELTA))  # fmt: skip
    m = load_models(d, require_policy=False)
    assert m.uses("friction_mu") and m.uses("obstacle_vx_mps") and not m.uses("obstacle_vy_mps")
    inf = Inference(m, 3)
    state = np.random.default_rng(2).normal(size=len(STATE_FEATURES))
    inf.set_state(state, 0.0)
    want = state[[STATE_FEATURES.index(n) for n in VH_FEATURES]] @ w + 0.5
    assert inf.vh() == pytest.approx(want, rel=1e-5)
    q_want = state[: om.N_STATE] @ om.W_VH + om.C_VH + om.K_DELTA * (0.1 - state[: om.N_STATE] @ om.W_OPT) ** 2
    assert inf.qh(0.1) == pytest.approx(q_want, rel=1e-5)


def test_feature_unit_in_manifest(models_dir: Path) -> None:
    _edit_manifest(models_dir, lambda r: r["qh"]["inputs"][3].update(unit="km/h"))
    _raises(models_dir, MANIFEST_NAME, "qh.inputs[3].unit")


def test_output_sign_in_manifest(models_dir: Path) -> None:
    _edit_manifest(models_dir, lambda r: r["vh"]["output"].update(sign="negative_unsafe"))
    _raises(models_dir, MANIFEST_NAME, "vh.output.sign")


def test_schema_error_names_the_field(models_dir: Path) -> None:
    _edit_manifest(models_dir, lambda r: r["qh"].pop("training"))
    _raises(models_dir, MANIFEST_NAME, "qh.training")


def _replace_model(d: Path, role: str, model: onnx.ModelProto) -> None:
    from controller.manifest import sha256_file

    onnx.save(model, d / f"{role}.onnx")
    _edit_manifest(d, lambda r: r[role].update(sha256=sha256_file(d / f"{role}.onnx")))


def test_model_exported_for_another_feature_order(models_dir: Path) -> None:
    reordered = (POSE_FEATURES[1], POSE_FEATURES[0]) + POSE_FEATURES[2:]
    _replace_model(models_dir, "vh", om.linear(om.W_VH, om.C_VH, reordered))
    _raises(models_dir, "vh.onnx", "vh.inputs")


def test_wrong_input_width(models_dir: Path) -> None:
    _replace_model(models_dir, "qh", om.linear(np.ones(om.N_STATE), 0.0))  # a V_h-shaped net as Q_h
    _raises(models_dir, "qh.onnx", "qh.inputs")


def test_wrong_input_name(models_dir: Path) -> None:
    _replace_model(models_dir, "vh", om.linear(om.W_VH, om.C_VH, input_name="state"))
    _raises(models_dir, "vh.onnx", "vh.input_name")


def test_wrong_output_shape(models_dir: Path) -> None:
    from onnx import helper

    n = om.N_STATE
    nodes = [helper.make_node("MatMul", ["x", "w"], ["y"])]
    model = om._model(nodes, [om._const("w", np.ones((n, 2)))], n, None, n_out=2)
    _replace_model(models_dir, "vh", model)
    err = _raises(models_dir, "vh.onnx", "vh.output.name")
    # the probe's shape check, not the name or type checks that share the field label
    assert re.search(r"returns shape \[\d+, 2\] for \d+ rows, expected \[\d+, 1\]", str(err)), err


def test_qh_grid_keeps_its_rows_for_the_state(models_dir: Path) -> None:
    """A second batch at the same state with the same rows 1.. (the action grid, then the
    shield's) gives what a fresh evaluation gives, in one single-row call; a new state, new
    angles or a new torque evaluate the whole batch again."""
    m = load_models(models_dir, require_policy=False)
    inf = Inference(m, 6)
    fresh = Inference(m, 6)
    rng = np.random.default_rng(3)
    grid = np.linspace(-0.2, 0.2, 5)
    calls: list[int] = []
    inf._qh_grid.run = _counting(inf._qh_grid.run, calls, 6)  # type: ignore[method-assign]
    inf._qh_one.run = _counting(inf._qh_one.run, calls, 1)  # type: ignore[method-assign]

    def want(state: np.ndarray, torque: float, angles: np.ndarray) -> np.ndarray:
        fresh.set_state(state, torque)
        return fresh.qh_grid(angles).copy()

    state = rng.normal(size=len(STATE_FEATURES))
    inf.set_state(state, 10.0)
    first = np.concatenate([[0.05], grid])
    np.testing.assert_array_equal(inf.qh_grid(first), want(state, 10.0, first))
    second = np.concatenate([[-0.13], grid])
    got = inf.qh_grid(second).copy()
    np.testing.assert_allclose(got, want(state, 10.0, second), rtol=1e-6, atol=1e-6)
    assert calls == [6, 1]
    other = np.concatenate([[-0.13], grid * 0.5])
    np.testing.assert_array_equal(inf.qh_grid(other), want(state, 10.0, other))
    assert calls == [6, 1, 6]
    state2 = state + 0.5
    inf.set_state(state2, 10.0)
    np.testing.assert_array_equal(inf.qh_grid(other), want(state2, 10.0, other))
    inf.set_state(state2, -300.0)
    np.testing.assert_array_equal(inf.qh_grid(other), want(state2, -300.0, other))
    assert calls == [6, 1, 6, 6, 6]


def test_qh_grid_keeps_nothing_for_a_batch_of_another_size(models_dir: Path) -> None:
    """Rows 1.. of a one-angle batch are empty, as the kept rows are right after set_state:
    that must not return the rows kept for the previous state."""
    m = load_models(models_dir, require_policy=False)
    inf, fresh = Inference(m, 6), Inference(m, 6)
    rng = np.random.default_rng(5)
    inf.set_state(rng.normal(size=len(STATE_FEATURES)), 10.0)
    inf.qh_grid(np.linspace(-0.2, 0.2, 6))
    state = rng.normal(size=len(STATE_FEATURES))
    inf.set_state(state, 10.0)
    fresh.set_state(state, 10.0)
    got = inf.qh_grid(np.array([0.05]))
    np.testing.assert_allclose(got, np.full(6, fresh.qh(0.05)), rtol=1e-6, atol=1e-7)  # one angle, broadcast


def _counting(run, calls: list[int], rows: int):
    def wrapped():
        calls.append(rows)
        return run()

    return wrapped


def _calibrate(d: Path, thresholds: dict, vh_sha: str | None = None) -> None:
    from controller.manifest import sha256_file

    raw = json.loads((d / MANIFEST_NAME).read_text())
    cal = {"thresholds": thresholds, "vh_sha256": vh_sha or raw["vh"]["sha256"]}
    (d / "calibration.json").write_text(json.dumps(cal))
    raw["calibration"] = {"file": "calibration.json", "sha256": sha256_file(d / "calibration.json")}
    (d / MANIFEST_NAME).write_text(json.dumps(raw))


def test_calibrated_thresholds_apply_where_the_configuration_sets_none(models_dir: Path) -> None:
    from controller.authority import AuthorityParams

    _calibrate(models_dir, {"vh_activation": -4.5, "c_caa": 8.7, "alpha_caa": 0.35})
    m = load_models(models_dir, require_policy=False)
    p = m.authority(AuthorityParams())
    assert (p.vh_activation, p.c_caa, p.alpha_caa) == (-4.5, 8.7, 0.35)
    mine = m.authority(AuthorityParams(vh_activation=-5.5))  # the operator's own value wins
    assert (mine.vh_activation, mine.c_caa) == (-5.5, 8.7)


def test_a_calibration_of_another_vh_or_edited_is_refused(models_dir: Path) -> None:
    _calibrate(models_dir, {"vh_activation": -4.5, "c_caa": 8.7, "alpha_caa": 0.35}, vh_sha="0" * 64)
    _raises(models_dir, "calibration.json", "calibration.file", require_policy=False)
    _calibrate(models_dir, {"vh_activation": -4.5, "c_caa": 8.7, "alpha_caa": 0.35})
    (models_dir / "calibration.json").write_text("{}")
    _raises(models_dir, "calibration.json", "calibration.sha256", require_policy=False)


def test_the_driver_engagement_is_a_time_on_the_calibrated_scale(models_dir: Path) -> None:
    from controller.authority import AuthorityParams

    thresholds = {"vh_activation": -4.5, "c_caa": 8.7, "alpha_caa": 0.35}
    raw = json.loads((models_dir / MANIFEST_NAME).read_text())
    profile = [{"s_before_cars_boundary": s, "vh": -4.0 * s} for s in (0.0, 0.25, 0.5, 1.0)]
    cal = {"thresholds": thresholds, "vh_sha256": raw["vh"]["sha256"], "vh_profile": profile}
    (models_dir / "calibration.json").write_text(json.dumps(cal))
    from controller.manifest import sha256_file

    raw["calibration"] = {"file": "calibration.json", "sha256": sha256_file(models_dir / "calibration.json")}
    (models_dir / MANIFEST_NAME).write_text(json.dumps(raw))
    m = load_models(models_dir, require_policy=False)
    assert m.authority(AuthorityParams(engage_lead_s=0.3)).qh_driver_engage == pytest.approx(-1.2)
    assert m.authority(AuthorityParams(qh_driver_engage=-2.0)).qh_driver_engage == -2.0  # a set threshold wins
    # eq 9's reference likewise: the insight margin is a time before the boundary
    assert m.authority(AuthorityParams(cai_lead_s=0.2)).cai_q_ref == pytest.approx(-0.8)
    assert m.authority(AuthorityParams(cai_lead_s=0.2, cai_q_ref=-0.3)).cai_q_ref == -0.3
    with pytest.raises(ValueError, match="outside the calibration's profile"):
        m.authority(AuthorityParams(cai_lead_s=2.0))
    # the filter's safe level likewise (it is also the blend's reachability floor)
    from controller.filter import FilterConfig

    assert m.filter(FilterConfig(margin_lead_s=0.25)).q_margin == pytest.approx(-1.0)
    assert m.filter(FilterConfig(margin_lead_s=0.25, q_margin=-0.3)).q_margin == -0.3


def test_the_shipped_networks_size_floor_is_their_label_ranges_lower_end() -> None:
    from controller.resources import models_dir

    m = load_models(models_dir(), require_policy=False)
    labels = m.vh.entry.training.config["supervise"]["labels"]
    assert m.obstacle_size_floor_m() == (labels["a_m"][0], labels["b_m"][0]) == (4.0, 2.5)
