"""`reachsteer sim`: its frames against the controller's own input checks, the steer-by-wire,
fault injection, the flood, recording, configuration and CLI, agreement with the episode
runner, and the HIL scenarios (a)-(e) in one process (virtual bus, virtual time)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from tools import cli
from controller.can import CanCodec, InputMonitor, MonitorConfig, RxFault
from controller.config import ConfigError, parse_config
from controller.loop import MONITORED_INPUTS, REQUIRED_INPUTS, Controller
from controller.models import load_models
from controller.recorder import BusRecorder, RecorderError
from controller.safety import FaultFlags, Mode
from controller.safety.limits import SteerLimitsConfig
from tools.vsim.actuator import ActuatorParams, SbwStatus, SteerByWire
from tools.vsim.config import FloodConfig, SimConfig, load_sim_config, parse_sim_config
from tools.vsim.faults import FaultInjector, Flood
from tools.vsim.rig import InProcessRig
from tools.vsim.sim import VehicleSimulator
from tools.vsim.summary import event_window, machine_change
from tools.vsim.trace import Trace
from training.sim.episode import run_episodes
from tests.tools import scenarios as sc

CODEC = CanCodec()  # the controller's view


def _virtual(overrides: dict[str, Any], channel: str) -> SimConfig:
    return load_sim_config(None, {"clock": "virtual", "bus": {"interface": "virtual", "channel": channel}, **overrides})


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append(m)
    return out


# -- the frames on the bus ----------------------------------------------------------------


@pytest.fixture(scope="module")
def listened_run() -> dict[str, Any]:
    """A driver-only run of (b) past the event, every frame checked by the controller's monitor at its tick."""
    cfg = _virtual({**sc.SCENARIO_B, "duration_s": 2.5}, "listen")
    listener = can.Bus(interface="virtual", channel="listen")
    codec = CanCodec()
    monitor = InputMonitor(codec, MonitorConfig(), MONITORED_INPUTS)
    frames: list[tuple[float, Any]] = []
    rejects: list[RxFault] = []
    valid_from: dict[str, float] = {}
    with VehicleSimulator(cfg) as sim:
        while not sim.finished:
            t = sim.now_s
            sim.step(t)
            for msg in _drain(listener):
                fault = monitor.rx(msg, t)
                if fault is not RxFault.NONE:
                    rejects.append(fault)
                frames.append((t, codec.decode(msg)))
            monitor.tick(t)
            for n in MONITORED_INPUTS:
                if monitor.valid(n):
                    valid_from.setdefault(n, t)
        result = sim.result()
    listener.shutdown()
    return {"frames": frames, "rejects": rejects, "valid_from": valid_from, "monitor": monitor, "result": result}


def test_every_frame_passes_the_controllers_input_checks(listened_run: dict[str, Any]) -> None:
    assert listened_run["rejects"] == []
    mon = listened_run["monitor"]
    for name in MONITORED_INPUTS:
        assert mon.valid(name), name
        cycle = CODEC.spec(name).cycle_time_s
        # valid after recovery_frames (3) frames at its own cycle time, from t = 0
        assert listened_run["valid_from"][name] == pytest.approx(2 * cycle, abs=1e-9), name


def test_each_message_at_its_dbc_cycle_time(listened_run: dict[str, Any]) -> None:
    n_ticks = listened_run["result"].trace.steps
    times: dict[str, list[float]] = {}
    for t, f in listened_run["frames"]:
        times.setdefault(f.name, []).append(t)
    assert set(times) == set(MONITORED_INPUTS)
    for name, ts in times.items():
        cycle = CODEC.spec(name).cycle_time_s
        assert np.allclose(np.diff(ts), cycle), name
        assert len(ts) == math.ceil(n_ticks * 0.01 / cycle - 1e-9), name


def test_frame_values_are_the_simulated_state(listened_run: dict[str, Any]) -> None:
    tr = listened_run["result"].trace
    k_of = {round(t, 6): k for k, t in enumerate(tr.t_s)}
    for t, f in listened_run["frames"]:
        k = k_of[round(t, 6)]
        v = f.values
        if f.name == "INS_Pose":
            assert v["x_m"] == pytest.approx(tr.x[k, 0], abs=0.006) and v["y_m"] == pytest.approx(tr.x[k, 1], abs=0.006)
        elif f.name == "INS_Motion":
            assert v["vx_mps"] == pytest.approx(tr.x[k, 3], abs=0.006)
            assert v["yaw_rate_radps"] == pytest.approx(tr.x[k, 5], abs=0.0006)
        elif f.name == "DRIVER_Input":
            assert v["delta_d_rad"] == pytest.approx(tr.u_d[k, 0], abs=6e-5)
            assert v["torque_d_nm"] == pytest.approx(tr.u_d[k, 1], abs=0.11)
        elif f.name == "SBW_Feedback":
            assert v["delta_f_actual_rad"] == pytest.approx(tr.delta_actual_rad[k], abs=6e-5)
            assert v["sbw_status"] == tr.sbw_status[k]


def test_the_obstacle_appears_at_the_event(listened_run: dict[str, Any]) -> None:
    s = sc.SUDDEN
    t_event = listened_run["result"].summary["outcome"]["t_event_s"]
    assert t_event == pytest.approx(s["pre_event_s"], abs=0.011)
    centre = [(t, f.values) for t, f in listened_run["frames"] if f.name == "PERCEPTION_ObstacleCentre"]
    shape = {t: f.values for t, f in listened_run["frames"] if f.name == "PERCEPTION_ObstacleShape"}
    for t, v in centre:
        assert v["obstacle_valid"] == int(t >= t_event) == shape[t]["obstacle_valid"]
        assert v["obstacle_id"] == shape[t]["obstacle_id"]
        if v["obstacle_valid"]:
            # the obstacle's edge is gap_m ahead after pre_event_s at v0
            assert v["obstacle_x_m"] == pytest.approx(s["gap_m"] + s["obstacle_a_m"] + s["v0_mps"] * s["pre_event_s"])
            assert (shape[t]["obstacle_a_m"], shape[t]["obstacle_b_m"]) == (s["obstacle_a_m"], s["obstacle_b_m"])


def test_a_dbc_message_without_a_signal_source_is_refused(tmp_path: Path) -> None:
    from controller.can import DbcContractError
    from controller.resources import dbc_path
    from tools.vsim.ecus import EcuSet

    text = dbc_path().read_text()
    extra = 'BO_ 336 INS_Extra: 8 INS_ESC\n SG_ crc : 0|8@1+ (1,0) [0|255] "" REACHSTEER\n' \
            ' SG_ counter : 8|4@1+ (1,0) [0|15] "" REACHSTEER\n SG_ z_m : 12|16@1- (0.01,0) [-300|300] "m" REACHSTEER\n\n'
    text = text.replace("BO_ 768 REACHSTEER_Status", extra + "BO_ 768 REACHSTEER_Status")
    text = text.replace('BA_ "E2E_DataID" BO_ 768', 'BA_ "GenMsgCycleTime" BO_ 336 10;\nBA_ "E2E_DataID" BO_ 336 23200;\nBA_ "E2E_DataID" BO_ 768')
    path = tmp_path / "more.dbc"
    path.write_text(text)
    with pytest.raises(DbcContractError, match="INS_Extra"):
        EcuSet(CanCodec(path, node="SBW"))


# -- steer-by-wire --------------------------------------------------------------------------

PARAMS = ActuatorParams(time_constant_s=0.02, max_rate_radps=2.0, max_angle_rad=0.6, init_s=0.0)
DT = 0.01


def _sbw(params: ActuatorParams = PARAMS) -> SteerByWire:
    return SteerByWire(params, CanCodec(node="SBW"), MonitorConfig(), DT)


def _command(codec: CanCodec, angle: float, active: int = 1, **kw: Any) -> can.Message:
    return codec.encode("REACHSTEER_Command", {"delta_f_cmd_rad": angle, "cmd_active": active, "gamma": 0.5}, **kw)


def _drive(sbw: SteerByWire, ticks: int, angle: float, driver: float = 0.0, t0: float = 0.0, active: int = 1,
           codec: CanCodec | None = None, send: bool = True) -> list[tuple[float, SbwStatus]]:  # fmt: skip
    codec = codec or CanCodec()
    out = []
    for k in range(ticks):
        t = t0 + k * DT
        if send:
            sbw.rx(_command(codec, angle, active), t)
        out.append((sbw.advance(), sbw.select(t, driver, fault=False)))
    return out


def test_the_actuator_follows_an_active_command_through_its_first_order_lag() -> None:
    sbw = _sbw()
    codec = CanCodec()
    _drive(sbw, 3, 0.0, codec=codec)  # three good frames make the command valid (recovery_frames)
    assert sbw.status is SbwStatus.COMMAND and sbw.angle_rad == 0.0
    target = 0.01  # small: the rate limit (0.02 rad per tick) never binds
    angles = [a for a, _ in _drive(sbw, 20, target, t0=0.03, codec=codec)]
    # the first tick moves towards the previous target (0): the new target acts from the next tick on
    expected = [0.0] + [target * (1.0 - math.exp(-n * DT / PARAMS.time_constant_s)) for n in range(1, 20)]
    assert angles == pytest.approx(expected, abs=1e-12)


def test_the_actuator_is_rate_limited_and_stops_at_the_rack() -> None:
    sbw = _sbw()
    codec = CanCodec()
    _drive(sbw, 4, 0.0, codec=codec)
    angles = [a for a, _ in _drive(sbw, 40, 0.79, t0=0.04, codec=codec)]
    steps = np.diff(angles)
    assert np.max(steps) == pytest.approx(PARAMS.max_rate_radps * DT)
    assert sbw.target_rad == PARAMS.max_angle_rad  # the rack end stop, not the commanded 0.79
    assert max(angles) <= PARAMS.max_angle_rad and angles[-1] == pytest.approx(PARAMS.max_angle_rad, abs=1e-3)


def test_without_a_valid_active_command_the_actuator_follows_the_driver() -> None:
    codec = CanCodec()
    inactive = _sbw()
    states = _drive(inactive, 30, 0.3, driver=-0.05, active=0, codec=codec)
    assert {s for _, s in states} == {SbwStatus.DRIVER}
    assert inactive.angle_rad == pytest.approx(-0.05, abs=1e-4)

    silent = _sbw()
    assert {s for _, s in _drive(silent, 10, 0.3, driver=0.02, send=False)} == {SbwStatus.DRIVER}

    booting = _sbw(ActuatorParams(0.02, 2.0, 0.6, init_s=0.1))
    states = _drive(booting, 15, 0.3, codec=CanCodec())
    assert [s for _, s in states[:10]] == [SbwStatus.INIT] * 10 and states[-1][1] is SbwStatus.COMMAND

    faulty = _sbw()
    codec = CanCodec()
    for k in range(10):
        faulty.rx(_command(codec, 0.3), k * DT)
        faulty.advance()
        assert faulty.select(k * DT, 0.0, fault=True) is SbwStatus.FAULT
    assert faulty.angle_rad == 0.0


def test_a_command_that_stops_times_out_to_the_driver() -> None:
    sbw = _sbw()
    codec = CanCodec()
    _drive(sbw, 5, 0.1, codec=codec)
    last_frame_t = 4 * DT
    timeout = 5 * CODEC.spec("REACHSTEER_Command").cycle_time_s
    statuses = _drive(sbw, 10, 0.1, t0=5 * DT, send=False)
    for k, (_, status) in enumerate(statuses):
        t = (5 + k) * DT
        assert status is (SbwStatus.COMMAND if t <= last_frame_t + timeout + 1e-9 else SbwStatus.DRIVER), t


def test_corrupted_commands_never_steer() -> None:
    sbw = _sbw()
    codec = CanCodec()
    for k in range(20):
        msg = _command(codec, 0.3)
        msg.data[0] ^= 0xFF
        assert sbw.rx(msg, k * DT) is RxFault.CRC
        sbw.advance()
        assert sbw.select(k * DT, 0.0, fault=False) is SbwStatus.DRIVER
    assert sbw.angle_rad == 0.0


# -- fault injection --------------------------------------------------------------------------


def _inject(faults: list[dict[str, Any]], name: str, ticks: int, values: dict[str, float] | None = None,
            seed: int = 0) -> tuple[FaultInjector, list[tuple[float, can.Message]]]:  # fmt: skip
    """(injector, [(time it left, frame)]) for `name` sent every tick."""
    cfg = parse_sim_config({"faults": faults})
    codec = CanCodec(node="SBW")
    inj = FaultInjector(cfg.faults, codec, [name], seed)
    from tests.controller.vehicle import INPUT_VALUES

    base = values or INPUT_VALUES[name]
    out = []
    for k in range(ticks):
        t = k * DT
        msg = inj.transmit(name, base, t)
        out += [(t, m) for m in inj.due(t)]
        if msg is not None:
            out.append((t, msg))
    return inj, out


def _monitor_faults(frames: list[tuple[float, can.Message]]) -> list[RxFault]:
    mon = InputMonitor(CanCodec(), MonitorConfig(), REQUIRED_INPUTS)
    return [mon.rx(m, t) for t, m in frames]


@pytest.mark.parametrize(
    ("fault", "seen"),
    [
        ({"kind": "crc"}, RxFault.CRC),
        ({"kind": "counter", "mode": "jump"}, RxFault.COUNTER_JUMP),
        ({"kind": "counter", "mode": "repeat"}, RxFault.COUNTER_REPEAT),
        ({"kind": "stuck"}, RxFault.COUNTER_REPEAT),
    ],
)
def test_e2e_faults_are_what_the_controller_sees(fault: dict[str, Any], seen: RxFault) -> None:
    inj, frames = _inject([{**fault, "message": "INS_Motion", "start_s": 0.1, "duration_s": 0.05}], "INS_Motion", 30)
    faults = _monitor_faults(frames)
    assert faults[:10] == [RxFault.NONE] * 10  # before the window
    assert set(faults[11:15]) == {seen}
    assert inj.hits == [5]


def test_a_stuck_frame_repeats_bytes_and_counter_and_a_live_one_freezes_only_values() -> None:
    moving = {"yaw_rad": 0.0, "vx_mps": 10.0, "vy_mps": 0.0, "yaw_rate_radps": 0.0}
    frozen = [{"kind": "stuck", "message": "INS_Motion", "start_s": 0.0}]
    _, frames = _inject(frozen, "INS_Motion", 5, moving)
    assert len({bytes(m.data) for _, m in frames}) == 1
    live = [{**frozen[0], "freeze_e2e": False}]
    cfg = parse_sim_config({"faults": live})
    codec = CanCodec(node="SBW")
    inj = FaultInjector(cfg.faults, codec, ["INS_Motion"], 0)
    decoded = [CODEC.decode(inj.transmit("INS_Motion", {**moving, "vx_mps": 10.0 + k}, k * DT)) for k in range(5)]  # type: ignore[arg-type]
    assert [d.values["vx_mps"] for d in decoded] == [10.0] * 5
    assert [d.counter for d in decoded] == [0, 1, 2, 3, 4]
    assert set(_monitor_faults([(k * DT, codec.encode("INS_Motion", moving)) for k in range(3)])) == {RxFault.NONE}


def test_dropped_frames_cost_the_next_one_a_counter_jump_and_a_long_gap_a_timeout() -> None:
    _, frames = _inject([{"kind": "drop", "message": "INS_Motion", "start_s": 0.1, "duration_s": 0.03}], "INS_Motion", 20)
    assert [t for t, _ in frames] == pytest.approx([k * DT for k in range(20) if not 10 <= k < 13])
    assert _monitor_faults(frames)[10] is RxFault.COUNTER_JUMP
    mon = InputMonitor(CanCodec(), MonitorConfig(), REQUIRED_INPUTS)
    _, frames = _inject([{"kind": "drop", "message": "INS_Motion", "start_s": 0.1, "duration_s": 0.1}], "INS_Motion", 30)
    for t, m in frames:
        mon.rx(m, t)
        if t == pytest.approx(0.09):
            mon.tick(0.09 + 0.05)
            assert mon.valid("INS_Motion")
            mon.tick(0.09 + 0.05 + 1e-6)
            assert mon.fault("INS_Motion") is RxFault.TIMEOUT


def test_delayed_frames_leave_late_in_their_order() -> None:
    _, frames = _inject([{"kind": "delay", "message": "DRIVER_Input", "start_s": 0.1, "duration_s": 0.05,
                          "delay_s": 0.1}], "DRIVER_Input", 30)  # fmt: skip
    sent = [(t, m.data[1] & 0x0F) for t, m in frames]
    assert [c for t, c in sent if t < 0.1] == list(range(10))
    assert not [t for t, _ in sent if 0.1 - 1e-9 <= t < 0.15 - 1e-9]  # nothing left in the window
    late = [(t, c) for t, c in sent if 0.2 - 1e-9 <= t < 0.25 and 10 <= c <= 14]
    assert [c for _, c in late] == [10, 11, 12, 13, 14]  # the window's frames, 0.1 s late, in order
    assert [t for t, _ in late] == pytest.approx([0.2, 0.21, 0.22, 0.23, 0.24])


def test_noise_has_the_configured_spread_and_probability_the_configured_share() -> None:
    base = {"yaw_rad": 0.0, "vx_mps": 12.5, "vy_mps": 0.0, "yaw_rate_radps": 0.0}
    _, frames = _inject([{"kind": "noise", "message": "INS_Motion", "start_s": 0.0, "std": {"vx_mps": 0.2}}],
                        "INS_Motion", 2000, base)  # fmt: skip
    vx = np.array([CODEC.decode(m).values["vx_mps"] for _, m in frames])
    assert vx.mean() == pytest.approx(12.5, abs=0.03) and vx.std() == pytest.approx(0.2, rel=0.08)
    inj, frames = _inject([{"kind": "crc", "message": "INS_Motion", "start_s": 0.0, "probability": 0.25}],
                          "INS_Motion", 4000, base)  # fmt: skip
    bad = sum(f is RxFault.CRC for f in _monitor_faults(frames))
    assert inj.hits == [bad] and abs(bad - 1000) < 4 * math.sqrt(4000 * 0.25 * 0.75)


@pytest.mark.parametrize(
    ("fault", "field"),
    [
        ({"kind": "drop", "message": "REACHSTEER_Command", "start_s": 0}, "faults.0.message"),
        ({"kind": "drop", "message": "NOPE", "start_s": 0}, "faults.0.message"),
        ({"kind": "noise", "message": "SBW_Feedback", "start_s": 0, "std": {"sbw_status": 1.0}}, "faults.0.std.sbw_status"),
    ],
)
def test_fault_config_errors_name_the_field(fault: dict[str, Any], field: str) -> None:
    cfg = parse_sim_config({"faults": [fault], "bus": {"interface": "virtual", "channel": "cfgerr"}})
    with pytest.raises(ConfigError) as e:
        VehicleSimulator(cfg)
    assert e.value.field == field


def test_the_flood_keeps_its_rate_with_ids_outside_the_dbc() -> None:
    flood = Flood(FloodConfig(rate_hz=5000.0, start_s=0.5, seed=3), CanCodec())
    assert flood.frames(0.2, 0.2) == []
    frames = [m for k in range(101) for m in flood.frames(1.0 + k * 0.01, 0.5 + k * 0.01)]
    assert len(frames) == 5000 and flood.sent == 5000
    dbc_ids = {s.frame_id for s in CODEC.messages.values()}
    assert not {m.arbitration_id for m in frames} & dbc_ids
    assert len({m.arbitration_id for m in frames}) > 1000 and {m.dlc for m in frames} == set(range(9))
    mon = InputMonitor(CanCodec(), MonitorConfig(), REQUIRED_INPUTS)
    assert all(mon.rx(m, 1.0) is None for m in frames) and mon.ignored_count == 5000
    again = Flood(FloodConfig(rate_hz=5000.0, start_s=0.5, seed=3), CanCodec())
    assert [bytes(m.data) for k in range(101) for m in again.frames(1.0 + k * 0.01, 0.5 + k * 0.01)] == [
        bytes(m.data) for m in frames
    ]


# -- recording ---------------------------------------------------------------------------------


HAS_ASAMMDF = importlib.util.find_spec("asammdf") is not None


@pytest.mark.parametrize(
    "suffix", [".blf", ".asc", ".log", pytest.param(".mf4", marks=pytest.mark.skipif(not HAS_ASAMMDF, reason="no asammdf"))]
)
def test_the_recorder_writes_every_format_readably(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"bus{suffix}"
    sent = [CODEC.encode("REACHSTEER_Command", {"delta_f_cmd_rad": 0.001 * k, "cmd_active": 1, "gamma": 0.5})
            for k in range(50)]  # fmt: skip
    with BusRecorder(path, origin_s=100.0) as rec:
        for k, m in enumerate(sent):
            rec.record(m, 100.0 + 0.01 * k, is_rx=k % 2 == 0)
    assert rec.written == 50 and rec.dropped == 0 and rec.error is None
    back = list(can.LogReader(path))
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in sent]
    assert {m.arbitration_id for m in back} == {0x0A0}
    assert np.allclose(np.diff([m.timestamp for m in back]), 0.01, atol=2e-6)
    if suffix != ".log":  # candump logs carry no direction
        assert [m.is_rx for m in back] == [k % 2 == 0 for k in range(50)]


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_the_recorder_survives_channel_names_with_large_trailing_digits(tmp_path: Path, suffix: str) -> None:
    # BLF/ASC store a small channel number parsed from the name's trailing digits; a bus
    # named like the in-process rig's ("...-<uuid>") used to overflow it and lose the file.
    path = tmp_path / f"bus{suffix}"
    sent = [CODEC.encode("REACHSTEER_Command", {"delta_f_cmd_rad": 0.0, "cmd_active": 0, "gamma": 0.0}) for _ in range(20)]
    with BusRecorder(path) as rec:
        for k, m in enumerate(sent):
            m.channel = "reachsteer-rig-3f2a9c0d41b7499a98765" if k % 2 else "can1"
            rec.record(m, 0.01 * k, is_rx=False)
    assert rec.written == 20 and rec.error is None
    assert len(list(can.LogReader(path))) == 20


def test_the_recorder_rotates_long_recordings(tmp_path: Path) -> None:
    path = tmp_path / "long.asc"
    with BusRecorder(path, max_bytes=20_000) as rec:
        for k in range(3000):
            rec.record(CODEC.encode("INS_Pose", {"x_m": 0.01 * k, "y_m": 0.0}), 0.01 * k, is_rx=False)
    files = rec.files()
    assert len(files) >= 3 and files[-1] == path
    frames = [m for f in files for m in can.LogReader(f)]
    assert len(frames) == 3000
    assert all(f.stat().st_size < 30_000 for f in files)


@pytest.mark.parametrize(
    ("name", "max_bytes", "match"),
    [("bus.txt", 0, "not supported"), ("bus.mf4", 1000, "rotation"), ("bus", 0, "not supported")],
)
def test_the_recorder_refuses_what_it_cannot_write(tmp_path: Path, name: str, max_bytes: int, match: str) -> None:
    with pytest.raises(RecorderError, match=match):
        BusRecorder(tmp_path / name, max_bytes=max_bytes)


def test_mf4_without_asammdf_is_refused_by_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "asammdf" else real(name, *a))
    with pytest.raises(RecorderError, match="asammdf"):
        BusRecorder(tmp_path / "bus.mf4")


def test_the_simulator_records_what_it_sent_and_received(tmp_path: Path, steady_models: Path) -> None:
    path = tmp_path / "sim.blf"
    cfg = parse_sim_config({**sc.STEADY, "duration_s": 0.5, "record": {"path": str(path)}})
    rig = InProcessRig(cfg, _factory(steady_models))
    with rig:
        result = rig.run()
    back = list(can.LogReader(path))
    b = result.summary["bus"]
    assert len(back) == b["frames_sent"] + b["frames_received"]
    assert sum(not m.is_rx for m in back) == b["frames_sent"]
    tx_ids = {CODEC.spec(n).frame_id for n in CODEC.tx_names}
    assert {m.arbitration_id for m in back if m.is_rx} == tx_ids
    t = np.array([m.timestamp for m in back])
    assert np.all(np.diff(t) >= 0.0) and t[-1] - t[0] == pytest.approx(0.5, abs=0.011)


# -- configuration and CLI ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"scenario.mu": 5.0}, "scenario.mu"),
        ({"cai": 1.5}, "cai"),
        ({"driver.t_m_s": -1}, "driver.t_m_s"),
        ({"vehicle": {"mass_kg": -1.0}}, "vehicle"),
        ({"vehicle": {"mass": 1.0}}, "vehicle"),
        ({"clock": "sundial"}, "clock"),
        ({"arming": {"start_s": 2.0, "stop_s": 1.0}}, "(root)"),
        ({"faults": [{"kind": "drop"}]}, "faults.0.drop.message"),
        ({"faults": [{"kind": "melt", "message": "INS_Pose", "start_s": 0}]}, "faults.0"),
        ({"record": {"path": "x.blf", "max_bytes": -1}}, "record.max_bytes"),
    ],
)
def test_config_errors_name_the_field(over: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_sim_config(None, over)
    assert e.value.field == field


def test_flags_override_the_file(tmp_path: Path) -> None:
    path = tmp_path / "sim.toml"
    path.write_text('clock = "lockstep"\ncai = 0.4\n[bus]\ninterface = "virtual"\nchannel = "f"\n'
                    '[scenario]\nmu = 0.8\ngap_m = 20.0\n[[faults]]\nkind = "crc"\nmessage = "INS_Pose"\nstart_s = 1.0\n')  # fmt: skip
    cfg = load_sim_config(path, {"cai": 0.6, "scenario.mu": 0.75})
    assert (cfg.clock, cfg.cai, cfg.scenario.mu, cfg.scenario.gap_m) == ("lockstep", 0.6, 0.75, 20.0)
    assert cfg.faults[0].kind == "crc"


def test_the_cli_runs_and_prints_the_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["sim", "--clock", "virtual", "--interface", "virtual", "--channel", "cli", "--cai", "0.3",
                   "--t-m", "0.75", "--pre-event", "1.5", "--duration", "4", "--fault",
                   "kind=noise,message=INS_Motion,start_s=0.5,std.vx_mps=0.01", "--flood", "2000",
                   "--record", str(tmp_path / "r.log"), "--summary", str(tmp_path / "s.json")])  # fmt: skip
    assert rc == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary == json.loads((tmp_path / "s.json").read_text())
    assert summary["outcome"]["collided"] is True and summary["driver"]["cai"] == 0.3
    flood_s = summary["outcome"]["duration_s"]  # sent from t = 0 until the collision ended the run
    assert summary["faults"][0]["frames_hit"] > 0 and summary["flood"]["frames_sent"] == pytest.approx(2000 * flood_s, abs=25)
    assert summary["recording"]["frames_written"] == summary["bus"]["frames_sent"] + summary["flood"]["frames_sent"]
    assert "M.F.D. [m]" in err and "collision" in err


def test_the_cli_reports_a_bad_value_by_its_field(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["sim", "--clock", "virtual", "--interface", "virtual", "--mu", "7"]) == 2
    assert "scenario.mu" in capsys.readouterr().err
    assert cli.main(["sim", "--interface", "virtual", "--fault", "kind=drop,message"]) == 2
    assert "--fault" in capsys.readouterr().err


# -- against the episode runner (independent reference) ------------------------------------------


@pytest.mark.parametrize("scenario", [sc.SCENARIO_A, sc.SCENARIO_B], ids=["low_insight", "high_insight"])
def test_with_an_ideal_actuator_the_driver_alone_matches_the_episode_runner(scenario: dict[str, Any]) -> None:
    """The simulator adds one tick of transport delay and the axle's lag; with an ideal axle the
    driver-alone run is run_episodes' up to that delay."""
    ideal = {"time_constant_s": 1e-4, "max_rate_radps": 10.0, "init_s": 0.0}
    cfg = _virtual({**scenario, "actuator": ideal}, "reference")
    with VehicleSimulator(cfg) as sim:
        res = sim.run()
    ref = run_episodes(cfg.scenario, cfg.driver, cfg.cai, seed=cfg.seed, duration_s=cfg.duration_s)
    upto = min(res.trace.steps, int(3.0 / 0.01))  # up to the low-insight collision
    assert np.max(np.abs(res.trace.x[:upto, :2] - ref.trajectory.x[0, :upto, :2])) < 0.05
    assert res.summary["outcome"]["collided"] == bool(ref.outcome.collided[0])
    assert res.summary["outcome"]["t_event_s"] == pytest.approx(ref.outcome.t_event_s[0])


# -- the HIL scenarios in one process --------------------------------------------------------------


@pytest.fixture(scope="module")
def steady_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sc.steady_models(tmp_path_factory.mktemp("steady"))


@pytest.fixture(scope="module")
def scenario_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sc.scenario_models(tmp_path_factory.mktemp("scenario"))


def _factory(models_dir: Path, **extra: Any):  # noqa: ANN202
    cfg = parse_config({**sc.controller_raw(models_dir, {"interface": "virtual"}), **extra})
    models = load_models(models_dir, require_policy=cfg.models.action_source == "policy")
    return lambda bus, clock: Controller(cfg, models, bus, clock=clock)


def _run(raw: dict[str, Any], models_dir: Path | None, on_tick: Any = None) -> tuple[Any, InProcessRig]:
    rig = InProcessRig(parse_sim_config(raw), _factory(models_dir) if models_dir else None)
    with rig:
        return rig.run(on_tick), rig


def test_a_low_insight_driver_alone_collides(scenario_models: Path) -> None:
    res, _ = _run({**sc.SCENARIO_A, "arming": {"enabled": False}}, scenario_models)
    assert res.summary["outcome"]["collided"] is True
    assert res.summary["controller"]["engagement_share"] == 0.0
    assert set(np.unique(res.trace.ctrl_mode[res.trace.t_s > 0.5])) == {Mode.OFF}


@pytest.fixture(scope="module")
def shared_a(scenario_models: Path) -> Any:
    return _run(sc.SCENARIO_A, scenario_models)[0]


def test_a_low_insight_driver_with_shared_control_mechanics(shared_a: Any) -> None:
    sc.assert_healthy_intervention(shared_a.summary, shared_a.trace)


@sc.needs_real_models
def test_a_low_insight_driver_with_shared_control_avoids_the_obstacle(shared_a: Any) -> None:
    assert shared_a.summary["outcome"]["collided"] is False


def test_a_high_insight_driver_alone_avoids(scenario_models: Path) -> None:
    res, _ = _run({**sc.SCENARIO_B, "arming": {"enabled": False}}, scenario_models)
    assert res.summary["outcome"]["collided"] is False


@pytest.fixture(scope="module")
def shared_b(scenario_models: Path) -> Any:
    return _run(sc.SCENARIO_B, scenario_models)[0]


def test_a_high_insight_driver_with_shared_control_mechanics(shared_b: Any) -> None:
    sc.assert_healthy_intervention(shared_b.summary, shared_b.trace)


@sc.needs_real_models
def test_a_high_insight_driver_with_shared_control_avoids_with_little_intervention(shared_a: Any, shared_b: Any) -> None:
    s = shared_b.summary
    assert s["outcome"]["collided"] is False
    # the machine changed the steering by well under half of what the driver steered; for the
    # low-insight driver of the same scene it had to change more than twice as much (measured
    # with the shipped v3 networks: 2.48 against 0.23)
    assert s["steering"]["mnsad_after_event"] < sc.MNSAD_SMALL_MAX
    assert shared_a.summary["steering"]["mnsad_after_event"] > 2 * s["steering"]["mnsad_after_event"]
    # the insight term (CAI, eq 9) gives the capable driver less machine authority than the
    # low-insight driver of the same scene gets (sc.GAMMA_CAPABLE_MAX: why not much less here)
    gamma_a = shared_a.summary["controller"]["gamma_mean_while_following"]
    gamma_b = s["controller"]["gamma_mean_while_following"]
    assert gamma_b < gamma_a and gamma_b < sc.GAMMA_CAPABLE_MAX, (gamma_a, gamma_b)


@sc.needs_real_models
def test_a_machine_that_takes_over_fails_the_small_intervention_bound(scenario_models: Path) -> None:
    """The bound can fail: a machine that takes over (the argmin of Q_h, which ignores the driver, with
    gamma_min 1, engaged on V_h alone as in the paper rather than only while the driver's own action
    is unsafe) steers (b) alone, and still avoids."""
    raw = sc.controller_raw(scenario_models, {"interface": "virtual"})
    takeover = {**raw.get("authority", {}), "gamma_min": 1.0, "qh_driver_engage": -math.inf}
    models = {**raw["models"], "action_source": "reachability"}
    rig = InProcessRig(parse_sim_config(sc.SCENARIO_B), _factory(scenario_models, authority=takeover, models=models))
    with rig:
        s = rig.run().summary
    assert s["outcome"]["collided"] is False
    assert s["steering"]["mnsad_after_event"] > 1.3 * sc.MNSAD_SMALL_MAX


@sc.needs_real_policy
def test_the_shipped_policy_runs_scenarios_a_and_b_on_the_virtual_bus() -> None:
    """action_source = "policy" with the shipped SAC policy and the networks it was trained against
    (sc.real_policy_dir: models/candidates/v1, docs/rl.md): the controller runs it every tick, the CARS
    shield and the envelope still guard it, and both drivers avoid. Measured
    (benchmarks/measure_shared_scenarios.py --models models/candidates/v1 --action-source policy):
    (a) M.N.S.A.D. 1.14, gamma 0.73; (b) M.N.S.A.D. 1.03, gamma 0.71: the capable driver gets
    less machine than the low-insight one, but more than scenario (b)'s small-intervention bound
    (sc.MNSAD_SMALL_MAX 0.5) that the default machine action keeps: the policy is not the
    default (docs/rl.md)."""
    scenario_models = sc.real_policy_dir()
    assert scenario_models is not None
    raw = sc.controller_raw(scenario_models, {"interface": "virtual"})
    models = {**raw["models"], "action_source": "policy"}
    runs = {}
    for name, scenario in (("a", sc.SCENARIO_A), ("b", sc.SCENARIO_B)):
        rig = InProcessRig(parse_sim_config(scenario), _factory(scenario_models, models=models))
        with rig:
            res = rig.run()
        sc.assert_healthy_intervention(res.summary, res.trace)
        assert "POLICY_FALLBACK" not in res.summary["controller"]["fault_bits_seen"], name  # the policy's own u_m
        assert res.summary["outcome"]["collided"] is False, name
        runs[name] = res.summary
    mnsad = {k: s["steering"]["mnsad_after_event"] for k, s in runs.items()}
    gamma = {k: s["controller"]["gamma_mean_while_following"] for k, s in runs.items()}
    assert mnsad["b"] < mnsad["a"] and gamma["b"] < gamma["a"], (mnsad, gamma)
    assert mnsad["a"] > 2 * sc.MNSAD_SMALL_MAX  # the low-insight driver needs the machine's steering


@pytest.mark.parametrize("name", sorted(sc.FAULTS))
def test_an_injected_fault_makes_the_command_inactive_within_the_timeout(steady_models: Path, name: str) -> None:
    res, rig = _run({**sc.STEADY, "faults": [sc.fault(name)]}, steady_models)
    tr, f = res.trace, res.summary["faults"][0]
    before = (tr.t_s > sc.FAULT_AT_S - 0.3) & (tr.t_s < sc.FAULT_AT_S)
    assert np.all(tr.following[before]), "the controller was not intervening before the fault"
    message = sc.FAULTS[name].get("message", "SBW_Feedback")
    timeout = 5 * CODEC.spec(message).cycle_time_s
    # detection (timeout, counter limit or status) + the controller's tick + the axle's next tick
    assert f["command_released_after_s"] is not None and f["command_released_after_s"] <= timeout + 0.03
    assert f["controller_fault_after_s"] is not None and f["controller_fault_after_s"] <= timeout + 0.03
    assert len(rig.outputs) == tr.steps  # the controller ticked every tick: nothing crashed


def test_sensor_noise_is_not_a_fault(steady_models: Path) -> None:
    noise = {"kind": "noise", "message": "INS_Motion", "start_s": 0.5, "std": {"vx_mps": 0.05, "yaw_rate_radps": 0.005}}
    res, _ = _run({**sc.STEADY, "faults": [noise]}, steady_models)
    tr = res.trace
    assert res.summary["faults"][0]["frames_hit"] > 200
    assert not np.any(tr.ctrl_mode[tr.t_s > 0.5] == Mode.FAULT) and np.all(tr.following[tr.t_s > 1.0])


def test_a_controller_restart_does_not_jump_the_command(steady_models: Path) -> None:
    def restart(rig: InProcessRig) -> None:
        t = rig.sim.now_s
        if abs(t - 1.5) < 1e-6:
            rig.stop_controller()
        elif abs(t - 1.8) < 1e-6:
            rig.start_controller()

    res, rig = _run({**sc.STEADY, "duration_s": 3.0}, steady_models, restart)
    tr = res.trace
    assert rig.starts == 2
    gone = (tr.t_s > 1.5 + 0.06) & (tr.t_s < 1.8)
    assert not np.any(tr.following[gone])  # the axle went back to the driver
    back = np.flatnonzero(tr.following & (tr.t_s > 1.8))
    assert back.size and tr.t_s[back[0]] < 2.5, "the restarted controller did not take over again"
    # the first command after the restart starts from the angle the axle had, then ramps
    k = back[0]
    max_step = SteerLimitsConfig().max_rate_radps * 0.01
    assert abs(tr.delta_cmd_rad[k] - tr.delta_actual_rad[k - 1]) <= max_step + 2e-4
    sc.assert_in_envelope(tr)
    assert abs(tr.delta_cmd_rad[back[-1]] - tr.delta_actual_rad[k - 1]) > 5 * max_step  # it did move on


def test_the_frame_flood_is_drained_without_starving_the_loop(steady_models: Path) -> None:
    res, rig = _run({**sc.STEADY, "flood": {"rate_hz": 5000.0}}, steady_models)
    tr = res.trace
    flood_sent = res.summary["flood"]["frames_sent"]
    assert flood_sent == pytest.approx(5000 * sc.STEADY["duration_s"], abs=60)
    (stats,) = rig.controller_stats
    # every frame that reached the controller was drained by the end, none ever waited a tick
    assert stats["frames_drained"] == flood_sent + res.summary["bus"]["frames_sent"]
    assert stats["max_frames_per_tick"] < parse_config({"bus": {"interface": "virtual"}}).loop.max_frames_per_tick
    assert not np.any(tr.ctrl_mode[tr.t_s > 0.5] == Mode.FAULT) and np.all(tr.following[tr.t_s > 1.0])
    assert res.summary["controller"]["command_rejections"] == {}


def _late_tick_at(t_s: float, rig: InProcessRig) -> None:
    """What Controller.run does after a tick that finished past the next deadline (the rig ticks
    without deadlines): DEADLINE_OVERRUN on the next tick."""
    if abs(rig.sim.now_s - t_s) < 1e-6 and rig.controller is not None:
        rig.controller.overruns += 1
        rig.controller._pending |= int(FaultFlags.DEADLINE_OVERRUN)


def test_a_late_ticks_fault_and_recovery_are_told_apart_from_any_other_fault(steady_models: Path) -> None:
    """The tolerance the process tests apply on shared machines (scenarios.late_tick_ticks):
    exactly a late tick's FAULT and its recovery ticks, never another fault."""
    res, _ = _run(sc.STEADY, steady_models, lambda rig: _late_tick_at(2.0, rig))
    tr = res.trace
    fault = (tr.ctrl_mode == Mode.FAULT) & (tr.t_s > 0.5)  # before: start-up (the axle's INIT)
    assert int(np.sum(fault)) == sc.RECOVERY_TICKS  # the overrun's tick, then recovery_ticks - 1 healthy ones
    assert np.array_equal(sc.late_tick_ticks(tr, 0) & (tr.t_s > 0.5), fault)
    with pytest.raises(AssertionError, match="DEADLINE_OVERRUN"):
        sc.assert_no_fault_but_late_ticks(tr, 0.5, allow_late_ticks=False)
    late = sc.assert_no_fault_but_late_ticks(tr, 0.5, allow_late_ticks=True)
    assert not np.any(tr.following[fault]) and np.all(tr.following[(tr.t_s > 1.0) & ~late])
    assert int(np.sum(late & ~fault)) == 4  # two ticks either side

    # an input fault during the recovery is latched with the overrun: no late tick explains it
    drop = {**sc.fault("drop", start_s=2.05), "duration_s": 0.1}
    res, _ = _run({**sc.STEADY, "faults": [drop]}, steady_models, lambda rig: _late_tick_at(2.0, rig))
    with pytest.raises(AssertionError, match="INPUT"):
        sc.assert_no_fault_but_late_ticks(res.trace, 0.5, allow_late_ticks=True)


def test_a_late_tick_may_prolong_the_start_up_but_an_input_fault_may_not(steady_models: Path) -> None:
    """The start-up FAULT carries the start-up's bits (no inputs, no measured angle, the axle's INIT),
    so a late tick in it is latched with them. Where the late tick alone made it outlast 0.5 s it is
    excused (scenarios.startup_ticks); an input lost in the start-up, not late, is not."""
    res, _ = _run(sc.STEADY, steady_models, lambda rig: _late_tick_at(0.35, rig))
    tr = res.trace
    up = np.flatnonzero((tr.ctrl_mode >= 0) & (tr.ctrl_mode != Mode.FAULT))[0]  # the first status out of FAULT
    assert 0.5 < tr.t_s[up] <= 0.35 + sc.STARTUP_RESTART_S  # prolonged by the late tick's recovery
    with pytest.raises(sc.TickFailure, match="INPUT_TIMEOUT.*DEADLINE_OVERRUN|DEADLINE_OVERRUN.*INPUT"):
        sc.assert_no_fault_but_late_ticks(tr, 0.5, allow_late_ticks=False)
    sc.assert_no_fault_but_late_ticks(tr, 0.5, allow_late_ticks=True)

    drop = {**sc.fault("drop", start_s=0.3), "duration_s": 0.1}  # INS_Motion times out in the start-up
    res, _ = _run({**sc.STEADY, "faults": [drop]}, steady_models)
    assert res.trace.t_s[np.flatnonzero((res.trace.ctrl_mode >= 0) & (res.trace.ctrl_mode != Mode.FAULT))[0]] > 0.5
    with pytest.raises(sc.TickFailure, match="INPUT_TIMEOUT"):
        sc.assert_no_fault_but_late_ticks(res.trace, 0.5, allow_late_ticks=True)


@pytest.mark.parametrize("own_echo", [True, False])
def test_the_controller_takes_an_exact_copy_of_its_last_frame_as_the_interfaces_echo(steady_models: Path,
                                                                                   own_echo: bool) -> None:  # fmt: skip
    """udp_multicast delivers a sender's frames back to it: with loop.own_echo that copy is not
    another sender on our IDs, while anything else on our IDs still is."""
    from tools.vsim.rig import RigClock

    cfg = parse_config({**sc.controller_raw(steady_models, {"interface": "virtual"}), "loop": {"own_echo": own_echo}})
    bus, mirror = can.Bus(interface="virtual", channel="echo"), can.Bus(interface="virtual", channel="echo")
    try:
        ctl = Controller(cfg, load_models(steady_models, require_policy=True), bus, clock=RigClock())
        ctl.step()
        sent = _drain(mirror)
        assert len(sent) == 3
        for m in sent:  # the interface's echo
            mirror.send(m)
        ctl.drain(0.01)
        assert (ctl.echoes, ctl.monitor.tx_conflict_count) == ((3, 0) if own_echo else (0, 3))
        forged = sent[0]
        forged.data[2] ^= 0x01
        mirror.send(forged)
        ctl.drain(0.02)
        assert ctl.monitor.tx_conflict_count == (1 if own_echo else 4)
    finally:
        bus.shutdown()
        mirror.shutdown()


def test_the_trace_saves_loads_and_plots_as_an_episode(listened_run: dict[str, Any], tmp_path: Path) -> None:
    from tools.plots import plot_episodes

    trace = listened_run["result"].trace
    back = Trace.load(trace.save(tmp_path / "run.npz"))
    assert back.steps == trace.steps and np.array_equal(back.x, trace.x, equal_nan=True)
    assert np.array_equal(back.following, trace.following) and back.obstacle_a_m == trace.obstacle_a_m
    traj = back.trajectory()
    assert traj.x.shape == (1, trace.steps, 6) and np.array_equal(traj.u_f[0, :, 0], trace.delta_actual_rad)
    assert np.all(np.isnan(traj.u_m)) and np.all(traj.gamma == 0.0)  # driver alone: no command followed
    png = plot_episodes([("driver alone", traj)], tmp_path / "run.png")
    assert png.stat().st_size > 10_000


def _hand_trace(delta_d: list[float], delta_cmd: list[float], following: list[bool]) -> Trace:
    tr = Trace.allocate(len(delta_d), 8.0, 5.0)
    tr.t_s[:] = 0.01 * np.arange(len(delta_d))
    tr.u_d[:, 0] = delta_d
    tr.delta_cmd_rad[:] = delta_cmd
    tr.following[:] = following
    tr.steps = len(delta_d)
    return tr


def test_the_machines_steering_change_is_the_commanded_minus_the_drivers_angle_after_the_event() -> None:
    # ticks 0-1 lie before the event (t = 0.02 s): tick 1's large change must not count; tick 4's
    # command is not followed, so the axle holds the driver's angle there
    tr = _hand_trace(delta_d=[0.0, 0.1, 0.2, -0.2, 0.1, 0.0], delta_cmd=[np.nan, 0.5, 0.25, -0.1, 0.3, 0.05],
                     following=[False, True, True, True, False, True])  # fmt: skip
    got = machine_change(tr, tr.t_s >= 0.02)
    # after the event: |delta_f - delta_d| = 0.05, 0.1, 0, 0.05 (sum 0.2); |delta_d| = 0.2, 0.2, 0.1, 0 (sum 0.5)
    assert got["mean_abs_machine_change_after_event_rad"] == pytest.approx(0.2 / 4)
    assert got["mean_abs_driver_after_event_rad"] == pytest.approx(0.5 / 4)
    assert got["mnsad_after_event"] == pytest.approx(0.4)


def test_the_steering_change_is_zero_for_the_driver_alone_and_undefined_without_a_scale() -> None:
    alone = _hand_trace([0.1, -0.2, 0.3], [np.nan, 0.4, 0.0], [False, False, False])
    assert machine_change(alone, np.ones(3, dtype=bool))["mnsad_after_event"] == 0.0
    no_driver = _hand_trace([0.0, 0.0, 0.0], [0.1, 0.2, 0.3], [True, True, True])
    got = machine_change(no_driver, np.ones(3, dtype=bool))
    assert got["mnsad_after_event"] is None and got["mean_abs_machine_change_after_event_rad"] == pytest.approx(0.2)
    assert set(machine_change(alone, np.zeros(3, dtype=bool)).values()) == {None}  # no event


def test_the_after_event_window_ends_at_the_collision() -> None:
    t = np.arange(6) * 0.01
    assert event_window(t, {"t_event_s": 0.02, "t_collision_s": None}).tolist() == [False, False, True, True, True, True]
    hit = event_window(t, {"t_event_s": 0.02, "t_collision_s": 0.03})
    assert hit.tolist() == [False, False, True, True, False, False]  # the collision's own tick is in
    assert not event_window(t, {"t_event_s": None, "t_collision_s": None}).any()
    # what the machine steered through the obstacle after the hit does not count
    tr = _hand_trace(delta_d=[0.0, 0.0, 0.1, 0.1, 0.1, 0.1], delta_cmd=[np.nan, np.nan, 0.2, 0.2, 0.6, 0.6],
                     following=[False, False, True, True, True, True])  # fmt: skip
    assert machine_change(tr, hit)["mnsad_after_event"] == pytest.approx(1.0)
    assert machine_change(tr, event_window(t, {"t_event_s": 0.02, "t_collision_s": None}))["mnsad_after_event"] == pytest.approx(3.0)


class _DeadBus(can.BusABC):
    """Receives nothing but errors; sends fine."""

    def __init__(self) -> None:
        super().__init__(channel="dead")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None):  # noqa: ANN202
        raise can.CanOperationError("interface went down")


def test_a_failing_interface_is_counted_not_raised() -> None:
    cfg = _virtual({**sc.SCENARIO_B, "duration_s": 0.2}, "dead")
    with VehicleSimulator(cfg, _DeadBus()) as sim:
        res = sim.run()
    assert res.summary["bus"]["receive_errors"] == res.trace.steps


def test_the_simulator_publishes_its_clock_only_in_lockstep() -> None:
    with pytest.raises(ConfigError, match="clock_path needs clock = 'lockstep'"):
        parse_sim_config({"clock": "realtime", "clock_path": "/dev/shm/x"})
    assert parse_sim_config({"clock": "lockstep", "clock_path": "/dev/shm/x"}).clock_path == Path("/dev/shm/x")
