"""`reachsteer evaluate`: statistics against hand-computed values, made-worse detection, and the
harness end to end on a tiny case set with the shipped networks."""

from __future__ import annotations

import json

import pytest

from tools.evaluate.cases import Case, GridSpec, SampleSpec, grid_cases, sample_cases
from tools.evaluate.harness import DRIVER_ALONE, HarnessConfig, made_worse, run_cases
from tools.evaluate.report import goals, markdown, stats, write_tables
from tools.evaluate.stats import wilson


def test_wilson_interval_against_hand_computed_values():
    # 8 of 10, z = 1.96: (0.8 + z²/20 ± z sqrt(0.016 + z²/400)) / (1 + z²/10)
    p = wilson(8, 10)
    assert p.rate == 0.8
    assert p.low == pytest.approx(0.4902, abs=1e-4) and p.high == pytest.approx(0.9433, abs=1e-4)
    zero, full = wilson(0, 10), wilson(10, 10)
    assert zero.low == 0.0 and zero.high == pytest.approx(0.2775, abs=1e-4)  # z²/(n + z²)
    assert full.high == 1.0 and full.low == pytest.approx(0.7225, abs=1e-4)
    with pytest.raises(ValueError):
        wilson(3, 2)


def _row(case_id: int, alone_hits: bool, shared_hits: bool, cai: float = 0.3, kind: str = "sudden_obstacle") -> dict:
    arm = {"mfd_m": 10.0, "mnsad": 0.1, "mnsad_paper": 0.1, "lateral_deviation_m": 1.0, "cars_entries": 0,
           "engagement_share_after_event": 0.0, "engaged_ticks": 0}  # fmt: skip
    case = Case(case_id=case_id, cai=cai, kind=kind)  # type: ignore[arg-type]
    return {"case": case.model_dump(), "factors": case.factors(), "avoidable": True, "danger": case.danger,
            "arms": {DRIVER_ALONE: {**arm, "collided": alone_hits}, "filter": {**arm, "collided": shared_hits}}}


def test_made_worse_is_driver_alone_avoids_and_shared_control_does_not():
    rows = [_row(0, False, True), _row(1, True, True), _row(2, True, False), _row(3, False, False)]
    assert [made_worse(r, "filter") for r in rows] == [True, False, False, False]
    s = stats(rows, "filter")
    assert s["made_worse"] == 1 and s["n"] == 4 and s["success"] == 0.5
    g = {x["goal"]: x for x in goals(rows, "filter")}
    assert g["made-worse cases (all kinds)"]["value"] == 1 and not g["made-worse cases (all kinds)"]["met"]
    assert g["success, CAI 0.3, avoidable"]["value"] == 0.5


def test_grid_and_sample_cover_every_kind_and_are_reproducible():
    grid = grid_cases(GridSpec())
    assert len({c.case_id for c in grid}) == len(grid)
    assert {c.kind for c in grid} >= {"sudden_obstacle", "lead_cruising", "obstacle_passed", "obstacle_far"}
    on_path = [c for c in grid if c.kind == "sudden_obstacle"]
    assert all(abs(c.obstacle_y_m) < c.obstacle_b_m for c in on_path)
    a, b = sample_cases(SampleSpec(), 50, seed=3), sample_cases(SampleSpec(), 50, seed=3)
    assert a == b and a != sample_cases(SampleSpec(), 50, seed=4)
    beside = [c for c in a + grid if c.kind in ("obstacle_passed", "obstacle_far")]
    assert all(abs(c.obstacle_y_m) > c.obstacle_b_m for c in beside)


def test_harness_runs_the_real_controller_on_a_tiny_case_set(tmp_path):
    cases = [
        Case(case_id=0, cai=0.9, t_m_s=0.3, v0_mps=10.0, obstacle_a_m=5.0, obstacle_b_m=4.0),  # the driver avoids
        Case(case_id=1, kind="obstacle_far", obstacle_y_m=12.0, gap_m=20.0),
        Case(case_id=2, kind="lead_cruising"),
    ]
    cfg = HarnessConfig(duration_s=4.0, action_sources=("filter",), workers=1)
    rows = list(run_cases(cases, cfg, progress=False))
    assert [r["case"]["case_id"] for r in rows] == [0, 1, 2]
    assert rows[0]["avoidable"] is True and rows[2]["avoidable"] is None  # the oracle knows no moving lead
    for r in rows:
        assert r["arms"][DRIVER_ALONE]["engaged_ticks"] == 0  # unarmed: the driver alone
        assert set(r["arms"]) == {DRIVER_ALONE, "filter"}
    assert not rows[0]["arms"][DRIVER_ALONE]["collided"]
    far = rows[1]["arms"]["filter"]
    assert not far["collided"] and far["engaged_ticks"] == 0  # nothing to do: the machine stays out
    meta = {"label": "test", "duration_s": 4.0, "wall_s": 1.0, "cpu_s": 1.0, "workers": 1, "load_start": "-",
            "load_end": "-"}  # fmt: skip
    paths = write_tables(tmp_path, rows, cfg.action_sources, meta)
    md = paths["md"].read_text(encoding="utf-8")
    assert "## Goals" in md and "| sudden obstacle, avoidable | filter | 1 |" in md
    assert len(paths["csv"].read_text(encoding="utf-8").splitlines()) == 1 + 2 * len(rows)
    assert json.loads(paths["json"].read_text(encoding="utf-8"))["rows"][1]["case"]["kind"] == "obstacle_far"


def test_a_samples_sizes_are_broken_down_by_their_semi_axes_a_grids_by_size():
    def rows(sizes: list[tuple[float, float]]) -> list[dict]:
        out = []
        for i, (a, b) in enumerate(sizes):
            r = _row(i, True, False)
            r["case"] = Case(case_id=i, obstacle_a_m=a, obstacle_b_m=b).model_dump()
            r["factors"] = Case(case_id=i, obstacle_a_m=a, obstacle_b_m=b).factors()
            out.append(r)
        return out

    meta = {"label": "t", "duration_s": 8.0, "wall_s": 1.0, "workers": 1, "cpu_s": 1.0, "load_start": "", "load_end": ""}
    sample = markdown(rows([(5.0 + 0.1 * i, 3.0 + 0.05 * i) for i in range(12)]), ["filter"], meta)
    assert "by size_m" not in sample and "by obstacle_a_m" in sample and "by obstacle_b_m" in sample
    assert sample.count("| obstacle_a_m [") == 6  # tertiles x (driver alone, filter)
    grid = markdown(rows([(8.0, 5.0), (6.5, 4.5)] * 3), ["filter"], meta)
    assert "by size_m" in grid and "by obstacle_a_m" not in grid and "| size_m 8x5 |" in grid


@pytest.mark.parametrize(("name", "text", "field"), [
    ("reversed.toml", "v0_mps = [16.0, 8.0]\n", "v0_mps: the range (16.0, 8.0)"),
    ("too_fast.toml", "v0_mps = [8.0, 30.0]\n", "v0_mps: Input should be less than or equal to 25"),
    ("unknown.toml", "speed = [8.0, 12.0]\n", "speed: Extra inputs are not permitted"),
    ("shares.json", '{"share_no_danger": 0.6, "share_lead_braking": 0.5}', "share_lead_braking + share_no_danger"),
    ("broken.toml", "v0_mps = [8.0", "cannot read the case set"),
])  # fmt: skip
def test_a_case_set_file_that_does_not_check_out_is_refused_naming_the_field(tmp_path, name, text, field):
    from tools.evaluate.cases import SpecError, load_spec

    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SpecError) as e:
        load_spec(path, SampleSpec, n=200, seed=1)
    assert str(path) in str(e.value) and field in str(e.value)


def test_a_case_set_file_changes_only_the_fields_it_names(tmp_path):
    from tools.evaluate.cases import load_spec

    (tmp_path / "wide.toml").write_text("v0_mps = [16.0, 17.0]\nshare_no_danger = 0.0\n", encoding="utf-8")
    spec = load_spec(tmp_path / "wide.toml", SampleSpec)
    assert spec == SampleSpec(v0_mps=(16.0, 17.0), share_no_danger=0.0)
    cases = sample_cases(spec, 40, seed=2)
    assert all(16.0 <= c.v0_mps <= 17.0 for c in cases) and not any(c.kind in ("obstacle_far", "lead_cruising") for c in cases)
    (tmp_path / "grid.json").write_text('{"v0_mps": [9.0], "cai": [0.5], "no_danger_per_kind": 0}', encoding="utf-8")
    grid = grid_cases(load_spec(tmp_path / "grid.json", GridSpec))
    assert {(c.v0_mps, c.cai) for c in grid} == {(9.0, 0.5)} and len(grid) == 3 * 2 * 2
    assert load_spec(None, SampleSpec) == SampleSpec()


def test_evaluate_refuses_a_bad_case_set_before_any_run(tmp_path, capsys):
    import argparse

    from tools.evaluate import cli

    (tmp_path / "bad.toml").write_text("mu = [0.9, 0.7]\n", encoding="utf-8")
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path / "out"), "--spec", str(tmp_path / "bad.toml"), "--quiet"])
    assert cli.main(args) == cli.EX_CONFIG
    assert "mu: the range (0.9, 0.7)" in capsys.readouterr().err and not (tmp_path / "out").exists()
