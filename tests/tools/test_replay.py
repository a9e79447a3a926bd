"""Log replay: the replayed controller reproduces the live one (its TickOutputs are the
independent reference), deterministically, from every log format; the diff catches altered
frames; restarts are followed; nothing is transmitted unless asked; the committed reference
logs still give their expected outputs."""

from __future__ import annotations

import gzip
import importlib.util
import json
import math
import textwrap
import time
from pathlib import Path

import can
import numpy as np
import pytest

from tools import cli
from controller.can import CanCodec
from controller.config import ControllerConfig, parse_config
from controller.loop import COMMAND, STATUS, Controller, TickOutput
from controller.models import Models, load_models
from controller.safety import Mode
from tools.replay import LogReplay, ReplayError, controller_factory, read_log, replay_log
from tools.ticks import CSV_COLUMNS, TickTable, read_csv
from tests.controller import onnx_models as om
from tests.controller.vehicle import Vehicle

T0_UNIX_S = 1.7e9
LAG_S = 0.002  # the live controller ticks this long after the vehicle's frames
RECOVERY = 20
N_TICKS = 300


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory) -> Path:
    return om.write_default_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def models(models_dir: Path) -> Models:
    return load_models(models_dir, require_policy=True)


@pytest.fixture(scope="module")
def config() -> ControllerConfig:
    return parse_config({"bus": {"interface": "virtual", "channel": "unused"}, "safety": {"modes": {"recovery_ticks": RECOVERY}},
                         "authority": om.PAPER_AUTHORITY})  # the fixture networks' scale


def config_file(tmp_path: Path, models_dir: Path) -> Path:
    path = tmp_path / "controller.toml"
    path.write_text(textwrap.dedent(f"""\
        [bus]
        interface = "socketcan"
        channel = "can0"
        [models]
        dir = "{models_dir}"
        [safety.modes]
        recovery_ticks = {RECOVERY}
        [authority]
        """) + "".join(f"{k} = {v}\n" for k, v in om.PAPER_AUTHORITY.items()))  # the fixture networks' scale
    return path


def live_run(config: ControllerConfig, models: Models, n: int = N_TICKS, *, stamp: str = "bus",
             restart_at: int | None = None) -> tuple[list[can.Message], list[TickOutput]]:  # fmt: skip
    """The live loop's work, tick by tick, against a car that drives at the obstacle and whose
    steer-by-wire follows the active command. Returns the bus as a recorder would have stamped it
    ("bus": inputs when sent, controller frames when sent; "controller": the controller's own
    recorder, every frame of a tick at the tick's time) and the controller's outputs."""
    car = Vehicle()
    ctl = Controller(config, models, None)
    log: list[can.Message] = []
    outs: list[TickOutput] = []
    wheel = 0.02
    for k in range(n):
        t = k * 0.01
        tick_t = t + LAG_S
        if k == restart_at:  # SIGTERM: a final inactive command, then a fresh process
            final = ctl.inactive_command()
            final.timestamp = T0_UNIX_S + t - 0.01 + LAG_S
            log.append(final)
            ctl = Controller(config, models, None)
        car.values["INS_Pose"]["x_m"] = 100.0 + 15.0 * t
        car.values["DRIVER_Input"]["delta_d_rad"] = 0.03 * math.sin(2.0 * t)
        car.values["SBW_Feedback"]["delta_f_actual_rad"] = round(wheel, 4)
        for m in car.frames(k):
            m.timestamp = T0_UNIX_S + (t if stamp == "bus" else tick_t)
            log.append(m)
            ctl.receive(m, tick_t)
        out = ctl.update(tick_t)
        outs.append(out)
        for m in ctl.frames(out):
            m.timestamp = T0_UNIX_S + tick_t
            log.append(m)
        wheel = out.command_angle_rad if out.active else car.values["DRIVER_Input"]["delta_d_rad"]
    return log, outs


def write_log(messages: list[can.Message], path: Path) -> Path:
    with can.Logger(path) as logger:
        for m in messages:
            logger.on_message_received(m)
        if isinstance(logger, can.SqliteWriter):  # its writer thread drops what is still queued at stop()
            deadline = time.monotonic() + 30.0
            while logger.num_frames < len(messages) and time.monotonic() < deadline:
                time.sleep(0.02)
    return path


@pytest.fixture(scope="module")
def live(config, models, tmp_path_factory) -> tuple[Path, list[TickOutput], list[can.Message]]:
    msgs, outs = live_run(config, models)
    return write_log(msgs, tmp_path_factory.mktemp("live") / "live.blf"), outs, msgs


def assert_reproduces(result, outs: list[TickOutput]) -> None:
    c = result.table.columns()
    assert len(result.table) == len(outs)
    for col, attr in (("u_f_rad", "command_angle_rad"), ("gamma", "gamma"), ("v_h", "vh"), ("q_h_driver", "qh_driver"),
                      ("caa", "caa"), ("cai", "cai"), ("u_m_rad", "u_m_rad"), ("target_rad", "target_angle_rad")):  # fmt: skip
        np.testing.assert_array_equal(c[col], [getattr(o, attr) for o in outs], err_msg=col)
    np.testing.assert_array_equal(c["mode"], [int(o.mode) for o in outs])
    np.testing.assert_array_equal(c["fault_bits"], [int(o.faults) for o in outs])
    np.testing.assert_array_equal(c["cmd_active"], [float(o.active) for o in outs])


# -- reproduction and determinism ------------------------------------------------------------


def test_replay_reproduces_the_live_controller_tick_by_tick(live, config, models) -> None:
    path, outs, _ = live
    modes = {o.mode for o in outs}
    assert {Mode.FAULT, Mode.STANDBY, Mode.ACTIVE} <= modes  # the log exercises start-up and intervention
    result = replay_log(path, config, models)
    assert result.summary["ticks_from"] == "commands"
    assert_reproduces(result, outs)
    diff = result.diff
    assert diff["matched"] and diff["compared_ticks"] == N_TICKS and diff["first_mismatch"] is None
    c = result.table.columns()
    np.testing.assert_allclose(c["t_s"], np.arange(N_TICKS) * 0.01 + LAG_S, atol=1e-9)
    d = result.summary["decisions"]
    assert d["active_share"] == pytest.approx(np.mean([o.active for o in outs]))
    assert d["first_active_s"] == pytest.approx(next(o.t_s for o in outs if o.active))
    assert d["mode_share"]["ACTIVE"] == pytest.approx(np.mean([o.mode is Mode.ACTIVE for o in outs]))
    np.testing.assert_array_equal(c["log_cmd_active"], c["cmd_active"])


def test_a_controller_recording_replays_identically(config, models, tmp_path: Path) -> None:
    msgs, outs = live_run(config, models, stamp="controller")
    result = replay_log(write_log(msgs, tmp_path / "own.log"), config, models)
    assert_reproduces(result, outs)
    assert result.diff["matched"]


def test_two_runs_write_identical_csv(live, config, models, tmp_path: Path) -> None:
    path, _, _ = live
    a = replay_log(path, config, models).write(tmp_path / "a")["ticks"].read_bytes()
    b = replay_log(path, config, models).write(tmp_path / "b")["ticks"].read_bytes()
    assert a == b
    header = a.split(b"\n", 1)[0].decode()
    assert header.split(",") == list(CSV_COLUMNS)


def test_the_tick_table_gives_the_same_csv_across_its_column_chunks(live, config, models, tmp_path: Path,
                                                                      monkeypatch) -> None:  # fmt: skip
    path, _, _ = live
    whole = replay_log(path, config, models)
    monkeypatch.setattr(TickTable, "_CHUNK", 7)  # many chunks, logged values filled across a boundary
    chunked = replay_log(path, config, models)
    assert len(chunked.table._chunks) == len(chunked.table) // 7 > 1
    assert whole.write(tmp_path / "a")["ticks"].read_bytes() == chunked.write(tmp_path / "b")["ticks"].read_bytes()
    for name in ("log_u_f_rad", "v_h", "x_m"):
        np.testing.assert_array_equal(chunked.table.column(name), whole.table.column(name))


def test_grid_ticks_on_the_inputs_alone_give_the_same_decisions(live, config, models, tmp_path: Path) -> None:
    """Without the controller's frames the 10 ms grid from the first frame partitions the
    inputs as the live loop did, so every decision is the same (only t_s differs by the lag)."""
    _, outs, msgs = live
    tx = CanCodec().tx_ids
    inputs_only = write_log([m for m in msgs if m.arbitration_id not in tx], tmp_path / "inputs.asc")
    result = replay_log(inputs_only, config, models)
    assert result.summary["ticks_from"] == "grid" and result.diff is None
    assert_reproduces(result, outs)
    np.testing.assert_allclose(result.table.column("t_s"), np.arange(N_TICKS) * 0.01, atol=1e-9)


_HAS_ASAMMDF = importlib.util.find_spec("asammdf") is not None
SUFFIXES = [".blf", ".asc", ".log", ".csv", ".trc", ".db", ".asc.gz", ".log.gz", ".csv.gz",
            pytest.param(".mf4", marks=pytest.mark.skipif(not _HAS_ASAMMDF, reason="MF4 needs asammdf"))]


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_every_log_format_gives_the_same_csv(live, config, models, tmp_path: Path, suffix: str) -> None:
    path, _, msgs = live
    reference = replay_log(path, config, models).write(tmp_path / "ref")["ticks"].read_bytes()
    other = write_log([m.__copy__() for m in msgs], tmp_path / f"copy{suffix}")
    result = replay_log(other, config, models)
    assert result.diff["matched"]
    assert result.write(tmp_path / "other")["ticks"].read_bytes() == reference


# -- the diff ----------------------------------------------------------------------------------


def _altered(msgs: list[can.Message], tick: int, delta_rad: float) -> list[can.Message]:
    """The log with the command of `tick` re-encoded (valid CRC, same counter) at another angle."""
    codec = CanCodec()
    spec = codec.spec(COMMAND)
    commands = [i for i, m in enumerate(msgs) if m.arbitration_id == spec.frame_id]
    i = commands[tick]
    frame = codec.decode(msgs[i])
    values = dict(frame.values)
    values["delta_f_cmd_rad"] += delta_rad
    altered = codec.encode(COMMAND, values, counter=frame.counter)
    altered.timestamp = msgs[i].timestamp
    return msgs[:i] + [altered] + msgs[i + 1 :]


def test_the_diff_finds_an_altered_command_frame(live, config, models, tmp_path: Path) -> None:
    _, outs, msgs = live
    k = next(i for i, o in enumerate(outs) if o.active) + 10
    result = replay_log(write_log(_altered(msgs, k, 0.01), tmp_path / "altered.blf"), config, models)
    diff = result.diff
    assert not diff["matched"] and diff["mismatched_ticks"] == 1
    first = diff["first_mismatch"]
    assert (first["tick"], first["message"], first["signal"]) == (k, COMMAND, "delta_f_cmd_rad")
    assert first["logged"] == pytest.approx(outs[k].command_angle_rad + 0.01, abs=1e-4)
    assert first["replayed"] == pytest.approx(outs[k].command_angle_rad, abs=1e-4)
    assert diff["per_signal"][f"{COMMAND}.delta_f_cmd_rad"]["mismatches"] == 1
    assert_reproduces(result, outs)  # the altered reference does not change what the replay computes


def test_the_tolerance_is_in_dbc_steps(live, config, models, tmp_path: Path) -> None:
    _, outs, msgs = live
    k = next(i for i, o in enumerate(outs) if o.active) + 5
    one_lsb = write_log(_altered(msgs, k, 1e-4), tmp_path / "lsb.blf")
    assert replay_log(one_lsb, config, models, tolerance_lsb=1.0).diff["matched"]
    strict = replay_log(one_lsb, config, models, tolerance_lsb=0.0).diff
    assert not strict["matched"] and strict["first_mismatch"]["tick"] == k


def test_a_corrupted_logged_frame_is_a_mismatch(live, config, models, tmp_path: Path) -> None:
    _, _, msgs = live
    i = [j for j, m in enumerate(msgs) if m.arbitration_id == CanCodec().spec(COMMAND).frame_id][50]
    bad = msgs[i].__copy__()
    bad.data = bytearray(bad.data)
    bad.data[0] ^= 0xFF  # CRC byte
    diff = replay_log(write_log(msgs[:i] + [bad] + msgs[i + 1 :], tmp_path / "crc.blf"), config, models).diff
    assert diff["undecodable_frames"] == 1 and diff["first_mismatch"]["tick"] == 50


def test_the_diff_checks_in_blocks_with_the_same_result(live, config, models, tmp_path: Path, monkeypatch) -> None:
    """Two altered commands and a corrupted status frame, checked in blocks of 7 frames (the
    frames of a tick never split): the same report, the same records in order, the same table."""
    from tools.replay_diff import FrameDiff

    _, outs, msgs = live
    k = next(i for i, o in enumerate(outs) if o.active) + 4
    altered = _altered(_altered(msgs, k, 0.01), k + 9, -0.02)
    i = [j for j, m in enumerate(altered) if m.arbitration_id == CanCodec().spec(STATUS).frame_id][k + 2]
    bad = altered[i].__copy__()
    bad.data = bytearray(bad.data)
    bad.data[3] ^= 0x10
    log = write_log(altered[:i] + [bad] + altered[i + 1 :], tmp_path / "three.blf")
    whole = replay_log(log, config, models, tolerance_lsb=0.0)
    monkeypatch.setattr(FrameDiff, "_FLUSH_ENTRIES", 7)
    blocks = replay_log(log, config, models, tolerance_lsb=0.0)
    assert blocks.diff == whole.diff
    assert whole.diff["mismatched_ticks"] == 3 and whole.diff["undecodable_frames"] == 1
    assert [(m["tick"], m["signal"]) for m in whole.diff["mismatches"]] == [
        (k, "delta_f_cmd_rad"), (k + 2, "(frame)"), (k + 9, "delta_f_cmd_rad")]  # fmt: skip
    assert (blocks.write(tmp_path / "b")["ticks"].read_bytes() == whole.write(tmp_path / "w")["ticks"].read_bytes())
    logged_mode = whole.table.column("log_mode")
    assert np.isnan(logged_mode[k + 2]) and logged_mode[k + 1] == logged_mode[k + 3] == int(outs[k + 1].mode)


def test_the_cli_exits_1_on_a_mismatch_and_names_it(live, models_dir, tmp_path: Path, capsys) -> None:
    _, outs, msgs = live
    k = next(i for i, o in enumerate(outs) if o.active) + 3
    log = write_log(_altered(msgs, k, -0.02), tmp_path / "bad.log")
    cfg = str(config_file(tmp_path, models_dir))
    assert cli.main(["replay", str(log), "--config", cfg, "--out", str(tmp_path / "o"), "--no-plots", "--quiet"]) == 1
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["diff"]["first_mismatch"]["tick"] == k
    assert cli.main(["replay", str(log), "--config", cfg, "--out", str(tmp_path / "p"), "--no-plots", "--report-only"]) == 0
    err = capsys.readouterr().err
    assert f"MISMATCH on 1 of {N_TICKS} ticks; first: tick {k}" in err and "delta_f_cmd_rad" in err


def test_the_cli_writes_csv_plots_and_summary(live, models_dir, tmp_path: Path, capsys) -> None:
    path, outs, _ = live
    out = tmp_path / "report"
    code = cli.main(["replay", str(path), "--config", str(config_file(tmp_path, models_dir)), "--out", str(out)])
    assert code == 0
    assert capsys.readouterr().out.strip() == str(out)
    for name in ("ticks.csv", "summary.json", "events.jsonl", "path.png", "vh.png", "steering.png", "overview.png"):
        assert (out / name).stat().st_size > 0, name
    csv = read_csv(out / "ticks.csv")
    np.testing.assert_array_equal(csv["u_f_rad"], [o.command_angle_rad for o in outs])
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "mode_change" and e["to"] == "ACTIVE" for e in events)


# -- restarts ------------------------------------------------------------------------------------


def test_a_restart_in_the_log_restarts_the_replayed_controller(config, models, tmp_path: Path) -> None:
    msgs, outs = live_run(config, models, restart_at=150)
    assert outs[149].active and not outs[150].active  # the fresh controller starts over
    result = replay_log(write_log(msgs, tmp_path / "restart.blf"), config, models)
    frames = result.summary["frames"]
    assert frames["restarts"] == 1 and frames["stop_frames"] == 1
    assert result.diff["matched"], result.diff["first_mismatch"]
    assert_reproduces(result, outs)


# -- transmission ------------------------------------------------------------------------------


def test_nothing_opens_a_bus_without_transmit_on(live, models_dir, tmp_path: Path, monkeypatch) -> None:
    def refuse(*a, **k):
        raise AssertionError("replay created a bus")

    for target in (can, can.interface):
        monkeypatch.setattr(target, "Bus", refuse)
    monkeypatch.setattr(can, "ThreadSafeBus", refuse)
    path, _, _ = live
    cfg = str(config_file(tmp_path, models_dir))
    assert cli.main(["replay", str(path), "--config", cfg, "--out", str(tmp_path / "o"), "--quiet", "--no-plots"]) == 0


def test_transmit_on_sends_exactly_the_replayed_controller_frames(live, models_dir, tmp_path: Path) -> None:
    path, outs, _ = live
    channel = f"replay-tx-{id(tmp_path)}"
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        code = cli.main(["replay", str(path), "--config", str(config_file(tmp_path, models_dir)), "--out",
                         str(tmp_path / "o"), "--quiet", "--no-plots", "--transmit-on", channel,
                         "--interface", "virtual", "--transmit-speed", "0"])  # fmt: skip
        assert code == 0
        got = []
        while (m := listener.recv(timeout=0)) is not None:
            got.append(m)
    finally:
        listener.shutdown()
    codec = CanCodec()
    assert {m.arbitration_id for m in got} == set(codec.tx_ids) and len(got) == 3 * N_TICKS
    commands = [codec.decode(m).values for m in got if m.arbitration_id == codec.spec(COMMAND).frame_id]
    np.testing.assert_allclose([c["delta_f_cmd_rad"] for c in commands], [o.command_angle_rad for o in outs], atol=0.5e-4)


def test_transmit_options_are_checked(live, tmp_path: Path, capsys) -> None:
    path, _, _ = live
    assert cli.main(["replay", str(path), "--transmit-on", "vcan0"]) == 2
    assert "--interface" in capsys.readouterr().err


# -- bad input ----------------------------------------------------------------------------------


def test_missing_models_name_the_manifest(live, tmp_path: Path, capsys) -> None:
    path, _, _ = live
    assert cli.main(["replay", str(path), "--models", str(tmp_path / "none")]) == 78
    assert str(tmp_path / "none" / "manifest.json") in capsys.readouterr().err


@pytest.mark.parametrize("name, content, problem", [
    ("missing.blf", None, "no such log file"),
    ("log.xyz", b"junk", "xyz"),
    ("broken.blf", b"\x00" * 64, "cannot read the log"),
    ("empty.asc", b"", "no frames"),
], ids=["missing", "unknown-suffix", "corrupt", "empty"])  # fmt: skip
def test_bad_logs_are_refused_with_the_file_named(config, models, tmp_path: Path, name, content, problem) -> None:
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ReplayError, match=problem) as e:
        replay_log(path, config, models)
    assert name in str(e.value) or problem == "no frames"


def test_the_engine_needs_a_resolved_tick_source(config, models) -> None:
    with pytest.raises(ValueError, match="resolve 'auto'"):
        LogReplay(controller_factory(config, models), ticks="auto")  # type: ignore[arg-type]


def test_read_log_yields_every_frame(live) -> None:
    path, _, msgs = live
    assert sum(1 for _ in read_log(path)) == len(msgs)


# -- committed reference logs (benchmarks/make_replay_refs.py) -------------------------------------

REF_DIR = Path(__file__).parent / "data" / "replay"
REFERENCES: dict[str, dict] = json.loads((REF_DIR / "references.json").read_text())
_INTEGER_COLUMNS = ("frames_in", "sbw_status", "obstacle_valid", "enable_request", "cmd_active", "mode", "fault_bits",
                    "log_cmd_active", "log_mode", "log_fault_bits")  # fmt: skip


@pytest.fixture(scope="module")
def fixture_models(tmp_path_factory) -> dict[str, Path]:
    from tests.tools import scenarios as sc

    root = tmp_path_factory.mktemp("ref-models")
    return {"default": om.write_default_models(root / "default"), "steady": sc.steady_models(root / "steady")}


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_reference_log_gives_its_expected_outputs(name: str, fixture_models, tmp_path: Path) -> None:
    ref = REFERENCES[name]
    log = REF_DIR / ref["log"]
    assert log.stat().st_size < 200_000
    directory = fixture_models[ref["models"]]
    nets = load_models(directory, require_policy=True)
    assert nets.hashes() == ref["models_sha256"], "the fixture networks changed: regenerate with benchmarks/make_replay_refs.py"
    cfg = parse_config({"bus": {"interface": "virtual"}, **ref["controller_config"]})
    result = replay_log(log, cfg, nets)
    assert result.summary["ticks_from"] == ref["ticks_from"] and len(result.table) == ref["ticks"]
    assert result.summary["frames"] == ref["frames"]
    if ref["diff_ticks"] is None:
        assert result.diff is None
    else:  # the recorded controller's own frames: same inputs, same outputs
        assert result.diff["matched"], result.diff["first_mismatch"]
        assert result.diff["compared_ticks"] == ref["diff_ticks"]
    with gzip.open(REF_DIR / ref["expected"], "rt", encoding="utf-8") as f:
        expected_path = tmp_path / "expected.csv"
        expected_path.write_text(f.read(), encoding="utf-8")
    want, got = read_csv(expected_path), read_csv(result.write(tmp_path / "out")["ticks"])
    for column in want:
        if column in _INTEGER_COLUMNS:
            np.testing.assert_array_equal(got[column], want[column], err_msg=column)
        else:  # float32 networks may round differently on another CPU; decisions above are exact
            np.testing.assert_allclose(got[column], want[column], rtol=1e-6, atol=1e-9, err_msg=column)


def test_the_reference_script_refuses_a_fault_its_scenario_does_not_inject(tmp_path: Path) -> None:
    """benchmarks/make_replay_refs.py must not bake a defect into a reference: after the start-up
    only the injected bits may come with FAULT (informational bits aside)."""
    spec = importlib.util.spec_from_file_location("make_replay_refs", Path(__file__).parents[2] / "benchmarks" / "make_replay_refs.py")
    refs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(refs)  # type: ignore[union-attr]
    rows = [("0.00", "FAULT", "INPUT_TIMEOUT|ACTUATOR_FAULT"), ("0.01", "STANDBY", ""), ("0.02", "ACTIVE", "SHIELD_ACTIVE"),
            ("0.03", "FAULT", "ACTUATOR_FAULT|SHIELD_ACTIVE"), ("0.04", "FAULT", "ENVELOPE_REJECT")]  # fmt: skip
    path = tmp_path / "ticks.csv"
    path.write_text("t_s,mode_name,fault_names\n" + "".join(f"{t},{m},{f}\n" for t, m, f in rows))
    assert refs.unexpected_faults(path, {"ACTUATOR_FAULT"}) == ["t=0.04s FAULT ENVELOPE_REJECT"]
    assert refs.unexpected_faults(path, set()) == ["t=0.03s FAULT ACTUATOR_FAULT|SHIELD_ACTIVE", "t=0.04s FAULT ENVELOPE_REJECT"]
