"""CAN-log import against transitions built directly from the same simulated episodes.

The test records its own logs: simulated episodes are encoded frame by frame with the project's
codec (the vehicle team's bus layout: 10 ms motion/driver/SbW frames, 50 ms obstacle frames) in a
global track frame and written with can.Logger; the import must recover the obstacle-frame
transitions up to the DBC's quantisation.
"""

import can
import numpy as np
import pytest

from controller.can import CanCodec
from controller.geometry import h_ellipse, wrap_angle
from training.reach.canlog import LogImportConfig, import_logs, read_log, segments
from training.reach.dataset import TransitionDataset
from training.reach.generate import GenerateConfig, full_brake_torque_nm, simulate
from training.reach.strategies import ScriptedDriver, sample_plan
from training.reach.transitions import build_transitions
from training.sim.vehicle import VehicleParams

DT = 0.01
N_FINE = 450
# Obstacle poses in the track frame and sizes, one per episode.
OBSTACLES = [((120.3, -45.7), 0.4, 8.0, 5.0), ((-30.0, 12.0), -2.0, 5.0, 4.0), ((300.0, 80.0), 1.2, 7.0, 5.0)]


@pytest.fixture(scope="module")
def episodes():
    rng = np.random.default_rng(21)
    kinds = np.array(["swerve", "brake_steer", "nothing"])
    params = VehicleParams()
    plan = sample_plan(rng, kinds, GenerateConfig().scripted, full_brake_torque_nm(params))
    x0 = np.array([[-30.0, 1.0, 0.05, 12.5, 0.0, 0.0], [-28.0, -2.0, -0.05, 14.0, 0.1, 0.02], [-40.0, 0.5, 0.0, 10.0, 0.0, 0.0]])
    drv = ScriptedDriver(plan)
    states, inputs = simulate(x0, np.full(3, 0.8), lambda t, x, active: drv.action(t, DT), params, DT, N_FINE)
    return states, inputs


def _to_track(rel, centre, psi):
    c, s = np.cos(psi), np.sin(psi)
    out = rel.copy()
    out[:, 0] = centre[0] + c * rel[:, 0] - s * rel[:, 1]
    out[:, 1] = centre[1] + s * rel[:, 0] + c * rel[:, 1]
    out[:, 2] = wrap_angle(rel[:, 2] + psi)
    return out


def _frames(codec, states, inputs, gap_at=None):
    """can.Messages of all episodes, 1 s apart, obstacle invalid between them."""
    msgs = []
    t = 1000.0
    for e, ((cx, cy), psi, a, b) in enumerate(OBSTACLES):
        track = _to_track(states[e], (cx, cy), psi)
        for i in range(N_FINE + 1):
            if gap_at is not None and e == 0 and gap_at <= i < gap_at + 20:
                continue  # the INS and driver frames drop out for 0.2 s
            u = inputs[e, min(i, N_FINE - 1)]
            X, Y, yaw, vx, vy, r = track[i]
            frames = []
            if i % 5 == 0:  # the obstacle is described before the first motion frame
                frames += [
                    ("PERCEPTION_ObstacleCentre", {"obstacle_x_m": cx, "obstacle_y_m": cy, "obstacle_valid": 1, "obstacle_id": 7 + e}),
                    (
                        "PERCEPTION_ObstacleShape",
                        {"obstacle_yaw_rad": psi, "obstacle_a_m": a, "obstacle_b_m": b, "obstacle_valid": 1, "obstacle_id": 7 + e},
                    ),
                ]
            frames += [
                ("INS_Pose", {"x_m": X, "y_m": Y}),
                ("INS_Motion", {"yaw_rad": yaw, "vx_mps": vx, "vy_mps": vy, "yaw_rate_radps": r}),
                ("DRIVER_Input", {"delta_d_rad": u[0], "torque_d_nm": u[1]}),
                ("SBW_Feedback", {"delta_f_actual_rad": u[0], "sbw_status": 1}),
            ]
            for name, values in frames:
                m = codec.encode(name, values)
                # Motion, driver and SbW frames carry the same sample time; the obstacle comes 50 us earlier.
                m.timestamp = t + i * DT - (5e-5 if name.startswith("PERCEPTION") else 0.0)
                msgs.append(m)
        t += N_FINE * DT + 1.0
        for name, values in (
            ("PERCEPTION_ObstacleCentre", {"obstacle_x_m": 0.0, "obstacle_y_m": 0.0, "obstacle_valid": 0, "obstacle_id": 0}),
            ("PERCEPTION_ObstacleShape", {"obstacle_yaw_rad": 0.0, "obstacle_a_m": 0.0, "obstacle_b_m": 0.0, "obstacle_valid": 0, "obstacle_id": 0}),
        ):
            m = codec.encode(name, values)
            m.timestamp = t - 0.9
            msgs.append(m)
    return sorted(msgs, key=lambda m: m.timestamp)


def _write(path, msgs):
    with can.Logger(str(path)) as logger:
        for m in msgs:
            logger.on_message_received(m)


def _direct(states, inputs, rules):
    a = np.array([o[2] for o in OBSTACLES])
    b = np.array([o[3] for o in OBSTACLES])
    batch, outcome, n_trans = build_transitions(states, inputs, a, b, 10, rules)
    return batch, outcome, n_trans


# Half an LSB of each DBC signal plus float slack (x, y: rotated into the obstacle frame, so sqrt(2)
# half-LSBs), per VH_FEATURES column and per u column.
X_TOL = np.array([0.0075, 0.0075, 1e-4, 0.006, 0.003, 6e-4, 0.006, 0.006, 0.0, 1e-6])  # + obstacle_vx (0), mu
U_TOL = np.array([1e-4, 0.11])


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log"])
def test_log_import_matches_direct_transitions(tmp_path, episodes, suffix):
    states, inputs = episodes
    codec = CanCodec()
    path = tmp_path / f"track{suffix}"
    _write(path, _frames(codec, states, inputs))
    cfg = LogImportConfig(mirror=False)
    m = import_logs([path], tmp_path / "ds", cfg, progress=False)
    ds = TransitionDataset(tmp_path / "ds")
    got = ds.gather(np.arange(len(ds)))
    ref, outcome, n_trans = _direct(states, inputs, cfg.rules)
    assert m.stats["logs"][0]["segments"] == 3 and m.stats["logs"][0]["steering_signal"] == "sbw_actual"
    assert m.stats["logs"][0]["frames_rejected"] == 0
    assert len(got["h"]) == len(ref["h"]) == n_trans.sum()
    assert m.stats["episodes"]["original"]["collision"] == int(np.sum(outcome == 0)) >= 1
    np.testing.assert_array_equal(got["done"], ref["done"])
    for key, tol in (("x", X_TOL), ("x_next", X_TOL), ("u", U_TOL)):
        err = np.abs(got[key].astype(np.float64) - ref[key])
        assert np.all(err <= tol), (key, err.max(axis=0))
    # h is recomputed from the decoded pose: consistent with x, and close to the simulator's h.
    np.testing.assert_allclose(got["h"], h_ellipse(got["x"][:, 0], got["x"][:, 1], got["x"][:, 6], got["x"][:, 7]), rtol=1e-5, atol=1e-5)
    bound = 2 * (np.abs(ref["x"][:, 0]) / ref["x"][:, 6] ** 2 + np.abs(ref["x"][:, 1]) / ref["x"][:, 7] ** 2) * 0.006 + 1e-4
    assert np.all(np.abs(got["h"] - ref["h"]) <= bound)


def test_bad_frames_are_counted_and_skipped_and_gaps_split_segments(tmp_path, episodes):
    states, inputs = episodes
    codec = CanCodec()
    msgs = _frames(codec, states, inputs, gap_at=200)
    bad = []
    for m in msgs[::97]:
        corrupt = can.Message(arbitration_id=m.arbitration_id, data=bytes([m.data[0] ^ 0xFF]) + bytes(m.data[1:]), timestamp=m.timestamp, is_extended_id=False)
        bad.append(corrupt)  # wrong CRC
    unknown = [can.Message(arbitration_id=0x7AB, data=bytes(8), timestamp=m.timestamp, is_extended_id=False) for m in msgs[::211]]
    path = tmp_path / "noisy.blf"
    _write(path, sorted(msgs + bad + unknown, key=lambda m: m.timestamp))
    streams = read_log(path, codec)
    assert streams.frames_rejected == len(bad) and streams.frames_ignored == len(unknown)
    segs, _ = segments(streams, LogImportConfig())
    assert len(segs) == 4  # episode 0 is cut in two by the 0.2 s drop-out
    assert [s.obstacle_id for s in segs] == [7, 7, 8, 9]
    assert segs[0].t_s[-1] < segs[1].t_s[0] - 0.15


def test_mirror_and_translation_apply_to_logs(tmp_path, episodes):
    states, inputs = episodes
    path = tmp_path / "track.blf"
    _write(path, _frames(CanCodec(), states, inputs))
    m = import_logs([path], tmp_path / "ds", LogImportConfig(mirror=True, translations=2, seed=3), progress=False)
    tr = m.stats["transitions"]
    assert tr["mirrored"] == tr["original"] + tr["translated"] and tr["translated"] > 0
    assert m.recipe["config"]["translations"] == 2 and m.recipe["git_commit"]
    ds = TransitionDataset(tmp_path / "ds")
    for shard in ds.iter_shards():
        x = np.asarray(shard["x"], dtype=np.float64)
        np.testing.assert_allclose(shard["h"], h_ellipse(x[:, 0], x[:, 1], x[:, 6], x[:, 7]), rtol=1e-5, atol=1e-5)
        assert np.all(shard["done"][shard["h_next"] >= 0])


def test_missing_log_and_bad_config_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.blf"):
        import_logs([tmp_path / "nope.blf"], tmp_path / "ds", progress=False)
    with pytest.raises(ValueError, match="decision_dt_s"):
        LogImportConfig(decision_dt_s=0.015)
    with pytest.raises(ValueError, match="translate_m"):
        LogImportConfig(translate_m=(5.0, -5.0))



def test_cli_from_log(tmp_path, episodes, capsys):
    import json

    from tools.cli import main

    states, inputs = episodes
    logs = [tmp_path / "a.blf", tmp_path / "b.asc"]
    for p in logs:
        _write(p, _frames(CanCodec(), states, inputs))
    cfg = tmp_path / "import.json"
    cfg.write_text(json.dumps({"mirror": False}))
    assert main(["dataset", "from-log", *map(str, logs), "--out", str(tmp_path / "ds"), "--config", str(cfg), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    ds = TransitionDataset(tmp_path / "ds")
    assert summary["transitions"] == len(ds) == 2 * _direct(states, inputs, LogImportConfig().rules)[2].sum()
    assert [entry["log"] for entry in ds.manifest.stats["logs"]] == ["a.blf", "b.asc"]
    assert main(["dataset", "from-log", str(tmp_path / "missing.blf"), "--out", str(tmp_path / "ds2")]) == 1
    assert "missing.blf" in capsys.readouterr().err
