"""`reachsteer calibrate`: the thresholds that carry the paper's meaning, derived from the shipped V_h.

The paper states its thresholds on its own V_h scale: the intervention trigger V_h = -10, the
CAA offset and slope of eq 8 (c_CAA = 15, alpha_CAA = 0.2), the driver model's brake threshold
(eq 20: -3) and envelope gain k_lambda (eq 15: 15), and the window [-15, 0] in which training
assigns CAI (section V.A). A retrained network has a scale of its own, so these numbers cannot
be copied; they are mapped through a physical quantity both scales share.

Mapping (a choice, the paper gives none): **a paper value p < 0 is the state -p / 10 seconds
before the CARS boundary** on the straight centreline approach to the scenario's obstacle
(8 x 5 m, static, at the scenario's speed 12.5 m/s and the nominal friction 0.85, yaw 0,
vy = r = 0), i.e. 10 paper units per second; p = 0 is the CARS boundary itself on both scales.
So the trigger (-10) fires 1 s before the car would enter the CARS, the CAI window starts 1.5 s
before it, and the driver model's brake threshold (-3) is 0.3 s before it. Why 10 per second: the
paper's sudden obstacle appears about 1 s before the CARS boundary at its speeds (15 m gap at
12.5-15 m/s), and its trigger, its CAI window and its driver model's brake point are all meant
to lie inside that last second and a half before the point of no steady escape.

The calibrated value of p is then the shipped V_h at that state: f(p) = V_h(x_p). The boundary is
the network's own (where its V_h crosses 0 on the approach), so the controller acts at the right
time relative to its own CARS; the rollout oracle's boundary is recorded next to it. Derived:

  vh_activation = f(-10);  cai_window = [f(-15), 0];  driver vh_brake = f(-3)
  c_caa = -f(-15) (CAA = 1 where the CAI window starts, as the paper's 15 does) and
  alpha_caa = 0.2 * 15 / c_caa (so CAA at the CARS boundary, 1 / (1 + alpha c), is the paper's 0.25)
  k_lambda = 15 * |f(-5)| / 5: lambda = k_lambda CAI / |V_h| (eq 15) equals the paper's in the
  middle of the trigger window.

Written to models/calibration.json (recorded in models/manifest.json with its SHA-256 and the
V_h hash it was derived from) and into deploy/controller.toml's [authority] section.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.geometry import NOMINAL_FRICTION_MU, VH_FEATURES

CALIBRATION_NAME = "calibration.json"
PAPER_UNITS_PER_S = 10.0  # the mapping's one choice: 10 paper units of V_h per second before the CARS boundary
PAPER = {"vh_activation": -10.0, "c_caa": 15.0, "alpha_caa": 0.2, "vh_brake": -3.0, "k_lambda": 15.0,
         "cai_window_lo": -15.0, "k_lambda_at": -5.0}  # fmt: skip


class CalibrationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    obstacle_a_m: float = Field(8.0, gt=0.0, description="the scenario's (and paper's) obstacle")
    obstacle_b_m: float = Field(5.0, gt=0.0)
    speed_mps: float = Field(12.5, gt=0.0, description="the scenario's speed")
    friction_mu: float = Field(NOMINAL_FRICTION_MU, gt=0.0)
    step_m: float = Field(0.05, gt=0.0, description="resolution of the approach line")
    approach_m: float = Field(80.0, gt=0.0, description="how far before the obstacle's tip the line starts")


class CalibrationError(ValueError):
    pass


def approach_features(cfg: CalibrationConfig, x_rel_m: np.ndarray) -> np.ndarray:
    n = len(x_rel_m)
    f = np.zeros((n, len(VH_FEATURES)))
    cols = {name: i for i, name in enumerate(VH_FEATURES)}
    f[:, cols["x_rel_m"]] = x_rel_m
    f[:, cols["vx_mps"]] = cfg.speed_mps
    f[:, cols["obstacle_a_m"]] = cfg.obstacle_a_m
    f[:, cols["obstacle_b_m"]] = cfg.obstacle_b_m
    f[:, cols["friction_mu"]] = cfg.friction_mu
    return f


def calibrate(vh_fn: Any, cfg: CalibrationConfig) -> dict[str, Any]:
    """Thresholds from V_h on the centreline approach; vh_fn(features[N, len(VH_FEATURES)]) -> [N]."""
    a, v = cfg.obstacle_a_m, cfg.speed_mps
    xs = np.arange(-(a + cfg.approach_m), -a + 1e-9, cfg.step_m)
    vh = np.asarray(vh_fn(approach_features(cfg, xs)), dtype=np.float64)
    inside = np.flatnonzero(vh > 0.0)
    if len(inside) == 0 or vh[0] >= 0.0:
        raise CalibrationError("V_h on the approach must start safe (< 0) and reach the CARS (> 0) before the tip")
    k = int(inside[0])  # first CARS state; the boundary lies between xs[k - 1] and xs[k]
    x_b = float(np.interp(0.0, [vh[k - 1], vh[k]], [xs[k - 1], xs[k]]))
    before = xs < x_b
    # V_h must rise along the approach up to the boundary, or a threshold would be met twice
    tol = 0.02 * float(np.ptp(vh[before]))
    if np.any(np.diff(vh[before]) < -tol):
        raise CalibrationError("V_h does not rise along the approach before the CARS boundary: no monotone scale")

    def f(p: float) -> float:
        x_p = x_b - (-p / PAPER_UNITS_PER_S) * v
        if x_p < xs[0]:
            raise CalibrationError(f"paper value {p} lies before the approach line (approach_m too short)")
        return float(np.interp(x_p, xs, vh))

    c_caa = -f(PAPER["cai_window_lo"])
    if not c_caa > 0.0:
        raise CalibrationError("V_h 1.5 s before the CARS boundary is not negative")
    thresholds = {
        "vh_activation": f(PAPER["vh_activation"]),
        "c_caa": c_caa,
        "alpha_caa": PAPER["alpha_caa"] * PAPER["c_caa"] / c_caa,
        "driver_vh_brake": f(PAPER["vh_brake"]),
        "driver_k_lambda": PAPER["k_lambda"] * abs(f(PAPER["k_lambda_at"])) / abs(PAPER["k_lambda_at"]),
        "cai_window": [f(PAPER["cai_window_lo"]), 0.0],
    }
    meaning = {
        name: {"paper_value": p, "s_before_cars_boundary": -p / PAPER_UNITS_PER_S,
               "m_before_cars_boundary": -p / PAPER_UNITS_PER_S * v, "vh": f(p)}
        for name, p in (("vh_activation", PAPER["vh_activation"]), ("cai_window_lo", PAPER["cai_window_lo"]),
                        ("driver_vh_brake", PAPER["vh_brake"]), ("k_lambda_reference", PAPER["k_lambda_at"]))
    }  # fmt: skip
    grid_s = np.arange(0.0, 3.01, 0.25)
    profile = [{"s_before_cars_boundary": float(t), "vh": float(np.interp(x_b - t * v, xs, vh))} for t in grid_s]
    return {
        "mapping": f"paper value p < 0 = the state -p/{PAPER_UNITS_PER_S:g} s before the learned CARS boundary on the "
                   "centreline approach at the reference speed; 0 = the boundary (docs/reachability.md)",
        "reference": cfg.model_dump(),
        "cars_boundary_m_before_tip": -a - x_b,
        "thresholds": thresholds,
        "meaning": meaning,
        "vh_profile": profile,
    }


def oracle_boundary_m_before_tip(cfg: CalibrationConfig) -> float:
    """The rollout oracle's CARS boundary on the same approach (its library, full vehicle model)."""
    from training.reach.oracle import RolloutOracle
    from training.reach.shapes import Ellipse
    from training.sim.vehicle import VehicleParams

    a = cfg.obstacle_a_m
    xs = np.arange(-(a + 40.0), -a + 1e-9, 0.25)
    st = np.column_stack([xs, np.zeros((len(xs), 2)), np.full(len(xs), cfg.speed_mps), np.zeros((len(xs), 2))])
    ok = RolloutOracle(Ellipse(a, cfg.obstacle_b_m), VehicleParams(), mu=cfg.friction_mu).evaluate(st).avoidable
    unsafe = np.flatnonzero(~ok)
    return float(-a - xs[unsafe[0]]) if len(unsafe) else math.nan


def write_deploy_authority(toml_path: Path, thresholds: dict[str, Any]) -> None:
    """Replace the three calibrated keys of [authority] in deploy/controller.toml, comments kept."""
    text = toml_path.read_text(encoding="utf-8")
    for key in ("alpha_caa", "c_caa", "vh_activation"):
        new, n = re.subn(rf"(?m)^{key} = [-0-9.e]+", f"{key} = {thresholds[key]:.4g}", text)
        if n != 1:
            raise CalibrationError(f"{toml_path}: expected one '{key} = ...' line, found {n}")
        text = new
    toml_path.write_text(text, encoding="utf-8")


def load_calibration(models_dir: str | Path) -> dict[str, Any]:
    """models/calibration.json, checked against the V_h it was derived from (manifest hash)."""
    from controller.manifest import MANIFEST_NAME, load_manifest

    models_dir = Path(models_dir)
    cal = json.loads((models_dir / CALIBRATION_NAME).read_text(encoding="utf-8"))
    vh_sha = load_manifest(models_dir / MANIFEST_NAME).vh.sha256
    if cal.get("vh_sha256") != vh_sha:
        raise CalibrationError(f"{models_dir / CALIBRATION_NAME} was derived from V_h {cal.get('vh_sha256')}, "
                               f"the shipped one is {vh_sha}: rerun `reachsteer calibrate`")
    return cal


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", type=Path, default=Path("models"), help="folder with manifest.json and vh.onnx")
    parser.add_argument("--deploy", type=Path, default=Path("deploy/controller.toml"),
                        help="controller configuration whose [authority] thresholds are rewritten")
    parser.add_argument("--no-deploy", action="store_true", help="write models/calibration.json only (a candidate)")
    parser.add_argument("--no-oracle", action="store_true", help="skip the oracle's boundary (a few seconds)")


def main(args: argparse.Namespace) -> int:
    import structlog

    from controller.manifest import MANIFEST_NAME, CalibrationRef, load_manifest, sha256_file, write_manifest
    from controller.models import Network

    log = structlog.get_logger("reachsteer.calibrate")
    models_dir = Path(args.models)
    try:
        manifest = load_manifest(models_dir / MANIFEST_NAME)
        net = Network("vh", models_dir / manifest.vh.file, manifest.vh)
        cfg = CalibrationConfig()
        cal = calibrate(lambda f: net.evaluate(f, VH_FEATURES), cfg)
    except ValueError as e:  # ManifestError and a V_h that does not rise along the approach
        log.error("calibrate_failed", error=str(e))
        return 2
    cal["vh_sha256"] = manifest.vh.sha256
    cal["qh_sha256"] = manifest.qh.sha256
    if not args.no_oracle:
        cal["oracle_cars_boundary_m_before_tip"] = oracle_boundary_m_before_tip(cfg)
    path = models_dir / CALIBRATION_NAME
    path.write_text(json.dumps(cal, indent=1) + "\n", encoding="utf-8")
    write_manifest(manifest.model_copy(update={"calibration": CalibrationRef(file=CALIBRATION_NAME, sha256=sha256_file(path))}),
                   models_dir)
    if not args.no_deploy:
        write_deploy_authority(Path(args.deploy), cal["thresholds"])
    log.info("calibrated", path=str(path), **{k: v for k, v in cal["thresholds"].items() if k != "cai_window"})
    print(json.dumps(cal["thresholds"], indent=1))
    return 0
