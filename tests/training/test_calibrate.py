"""`reachsteer calibrate`: the paper's thresholds mapped through time before the CARS boundary."""

import json
from pathlib import Path

import numpy as np
import pytest

from controller.geometry import VH_FEATURES
from training.reach.calibrate import CalibrationConfig, CalibrationError, calibrate, write_deploy_authority

X = VH_FEATURES.index("x_rel_m")


def linear_vh(boundary_x_m: float, per_m: float):
    """V_h rising linearly along the approach, 0 at boundary_x_m."""
    return lambda f: per_m * (f[:, X] - boundary_x_m)


def test_thresholds_follow_the_time_mapping():
    cfg = CalibrationConfig()
    v = cfg.speed_mps
    cal = calibrate(linear_vh(-20.0, 0.5), cfg)  # boundary 12 m before the 8 m tip
    t = cal["thresholds"]
    assert cal["cars_boundary_m_before_tip"] == pytest.approx(12.0, abs=0.05)
    # -10 on the paper's scale is 1 s before the boundary: 0.5 / m x v m
    assert t["vh_activation"] == pytest.approx(-0.5 * v, rel=1e-3)
    assert t["cai_window"][0] == pytest.approx(-0.5 * 1.5 * v, rel=1e-3) and t["cai_window"][1] == 0.0
    assert t["c_caa"] == pytest.approx(0.5 * 1.5 * v, rel=1e-3)
    # CAA at the boundary equals the paper's 1 / (1 + 0.2 * 15)
    assert 1.0 / (1.0 + t["alpha_caa"] * t["c_caa"]) == pytest.approx(1.0 / (1.0 + 0.2 * 15.0))
    assert t["driver_vh_brake"] == pytest.approx(-0.5 * 0.3 * v, rel=1e-3)
    # lambda = k CAI / |V_h| is the paper's at its -5
    assert t["driver_k_lambda"] / abs(-0.5 * 0.5 * v) == pytest.approx(15.0 / 5.0, rel=1e-3)
    # a V_h on the paper's own scale (10 per second) maps onto the paper's numbers
    paper = calibrate(linear_vh(-20.0, 10.0 / v), cfg)["thresholds"]
    assert paper["vh_activation"] == pytest.approx(-10.0, rel=1e-3) and paper["c_caa"] == pytest.approx(15.0, rel=1e-3)
    assert paper["alpha_caa"] == pytest.approx(0.2, rel=1e-3) and paper["driver_vh_brake"] == pytest.approx(-3.0, rel=1e-3)


def test_a_scale_without_meaning_is_refused():
    cfg = CalibrationConfig()
    with pytest.raises(CalibrationError, match="start safe"):
        calibrate(lambda f: np.full(len(f), -1.0), cfg)  # never reaches the CARS
    with pytest.raises(CalibrationError, match="rise"):
        calibrate(lambda f: np.where(f[:, X] > -30.0, 0.5 * (f[:, X] + 20.0), -5.0 + 3.0 * np.sin(f[:, X])), cfg)


def test_deploy_thresholds_are_rewritten_in_place(tmp_path: Path):
    p = tmp_path / "controller.toml"
    p.write_text("[authority]\nalpha_caa = 0.2\nc_caa = 15.0\nk_cai1 = 10.0\nvh_activation = -10.0   # comment\n")
    write_deploy_authority(p, {"alpha_caa": 0.31, "c_caa": 9.62, "vh_activation": -4.96})
    text = p.read_text()
    assert "alpha_caa = 0.31\n" in text and "c_caa = 9.62\n" in text and "vh_activation = -4.96   # comment" in text
    assert "k_cai1 = 10.0" in text
