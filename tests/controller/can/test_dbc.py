"""The DBC file is the contract between controller, vehicle and simulator."""

import math
import re
import warnings
from pathlib import Path

import cantools
import pytest

from controller.can import CanCodec, DbcContractError
from controller.resources import dbc_path
from tests.controller.can.frames import CONTROLLER_FRAMES, INPUTS

# message -> (ID, sender, cycle ms, {signal: unit}) the issue asks for
REQUIRED = {
    "INS_Pose": (0x110, "INS_ESC", 10, {"x_m": "m", "y_m": "m"}),
    "INS_Motion": (0x111, "INS_ESC", 10, {"yaw_rad": "rad", "vx_mps": "m/s", "vy_mps": "m/s", "yaw_rate_radps": "rad/s"}),
    "DRIVER_Input": (0x120, "DRIVER_HMI", 10, {"delta_d_rad": "rad", "torque_d_nm": "N.m"}),
    "PERCEPTION_ObstacleCentre": (0x130, "PERCEPTION", 50, {"obstacle_x_m": "m", "obstacle_y_m": "m", "obstacle_valid": "", "obstacle_id": ""}),
    "PERCEPTION_ObstacleShape": (
        0x131, "PERCEPTION", 50,
        {"obstacle_yaw_rad": "rad", "obstacle_a_m": "m", "obstacle_b_m": "m", "obstacle_valid": "", "obstacle_id": ""},
    ),
    "PERCEPTION_ObstacleMotion": (
        0x132, "PERCEPTION", 50, {"obstacle_vx_mps": "m/s", "obstacle_vy_mps": "m/s", "obstacle_valid": "", "obstacle_id": ""},
    ),
    "ESC_Friction": (0x112, "INS_ESC", 100, {"friction_mu": "", "friction_valid": ""}),
    "OPERATOR_Arming": (0x140, "OPERATOR", 100, {"enable_request": ""}),
    "SBW_Feedback": (0x0B0, "SBW", 10, {"delta_f_actual_rad": "rad", "sbw_status": ""}),
    "REACHSTEER_Command": (0x0A0, "REACHSTEER", 10, {"delta_f_cmd_rad": "rad", "cmd_active": "", "gamma": ""}),
    "REACHSTEER_Status": (
        0x300, "REACHSTEER", 10,
        {"mode": "", "shield_active": "", "fault_bits": "", "compute_time_s": "s", "overrun_count": ""},
    ),
    "REACHSTEER_Authority": (0x301, "REACHSTEER", 10, {"v_h": "", "q_h_driver": "", "caa": "", "cai": ""}),
}


def load_strict(path: Path) -> cantools.database.can.Database:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return cantools.database.load_file(str(path), database_format="dbc", strict=True)


def test_loads_without_warnings():
    db = load_strict(dbc_path())
    assert {m.name for m in db.messages} == set(REQUIRED)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        CanCodec()


def test_frames_ids_senders_cycles_units():
    db = load_strict(dbc_path())
    for name, (frame_id, sender, cycle_ms, units) in REQUIRED.items():
        m = db.get_message_by_name(name)
        assert (m.frame_id, m.senders, m.cycle_time, m.length) == (frame_id, [sender], cycle_ms, 8), name
        assert not m.is_extended_frame and not m.is_fd
        assert m.comment, name
        payload = {s.name: (s.unit or "") for s in m.signals if s.name not in ("crc", "counter")}
        assert payload == units, name
        for s in m.signals:
            assert s.comment, f"{name}.{s.name} has no comment"
            assert s.receivers, f"{name}.{s.name} has no receivers"


def test_bus_is_500k_classic_and_not_overloaded():
    db = load_strict(dbc_path())
    assert db.dbc.attributes["Baudrate"].value == 500_000
    # worst case per classic 8-byte 11-bit frame: 111 bits + 24 stuff bits
    load = sum(135 / (m.cycle_time / 1000.0) for m in db.messages) / 500_000
    assert load < 0.30


def test_every_frame_carries_crc8_and_alive_counter_with_a_unique_data_id():
    db = load_strict(dbc_path())
    ids = []
    for m in db.messages:
        crc, counter = m.get_signal_by_name("crc"), m.get_signal_by_name("counter")
        assert (crc.start, crc.length, counter.start, counter.length) == (0, 8, 8, 4), m.name
        ids.append(m.dbc.attributes["E2E_DataID"].value)
    assert len(set(ids)) == len(ids) and 0 not in ids
    # the global comment names the scheme and its parameters
    global_comment = re.search(r'^CM_ "([^"]*)";', dbc_path().read_text(), re.MULTILINE)
    assert global_comment is not None
    for phrase in ("CRC-8 SAE J1850", "poly 0x1D", "init 0xFF", "E2E_DataID", "alive counter"):
        assert phrase in global_comment.group(1)


def test_controller_frames_come_from_the_dbc_senders():
    codec = CanCodec()
    assert codec.tx_names == frozenset(CONTROLLER_FRAMES)
    assert codec.tx_ids == frozenset(REQUIRED[n][0] for n in CONTROLLER_FRAMES)
    assert codec.rx_names == frozenset(INPUTS)
    sbw = CanCodec(node="SBW")
    assert sbw.tx_names == {"SBW_Feedback"} and "REACHSTEER_Command" in sbw.rx_names


@pytest.mark.parametrize(
    ("message", "signal", "lo", "hi", "resolution"),
    [
        ("INS_Pose", "x_m", -5000.0, 5000.0, 0.01),
        ("INS_Pose", "y_m", -5000.0, 5000.0, 0.01),
        ("INS_Motion", "yaw_rad", -math.pi, math.pi, 1e-4),
        ("INS_Motion", "vx_mps", -40.0, 40.0, 0.01),
        ("INS_Motion", "yaw_rate_radps", -2.0, 2.0, 0.001),
        ("DRIVER_Input", "torque_d_nm", -5000.0, 5000.0, 0.2),
        ("DRIVER_Input", "delta_d_rad", -0.8, 0.8, 1e-4),
        ("PERCEPTION_ObstacleShape", "obstacle_yaw_rad", -math.pi, math.pi, 1e-4),
        ("PERCEPTION_ObstacleCentre", "obstacle_x_m", -5000.0, 5000.0, 0.01),
        ("PERCEPTION_ObstacleMotion", "obstacle_vx_mps", -60.0, 60.0, 0.01),
        ("ESC_Friction", "friction_mu", 0.0, 1.5, 0.001),
        ("REACHSTEER_Command", "delta_f_cmd_rad", -0.8, 0.8, 1e-4),
        ("REACHSTEER_Status", "compute_time_s", 0.0, 0.065, 1e-6),
    ],
)
def test_resolution_and_range_cover_the_physical_range(message, signal, lo, hi, resolution):
    """The declared range contains the physical range and the raw bits can carry it."""
    s = load_strict(dbc_path()).get_message_by_name(message).get_signal_by_name(signal)
    assert s.scale <= resolution
    assert s.minimum <= lo and s.maximum >= hi
    raw_lo = -(2 ** (s.length - 1)) if s.is_signed else 0
    raw_hi = 2 ** (s.length - 1) - 1 if s.is_signed else 2**s.length - 1
    assert raw_lo * s.scale + s.offset <= s.minimum and raw_hi * s.scale + s.offset >= s.maximum


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = dbc_path().read_text()
    assert old in text
    path = tmp_path / "variant.dbc"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    ("old", "new", "complaint"),
    [
        ('BA_ "E2E_DataID" BO_ 272 23057;', "", "INS_Pose: E2E_DataID"),
        ('BA_ "E2E_DataID" BO_ 272 23057;', 'BA_ "E2E_DataID" BO_ 272 23058;', "unique"),
        ('BA_ "GenMsgCycleTime" BO_ 288 10;', "", "DRIVER_Input: GenMsgCycleTime"),
        ("SG_ enable_request : 12|1@1+", "SG_ enable_request : 12|1@0+", "OPERATOR_Arming.enable_request: only Intel"),
        ("SG_ x_m : 12|20@1- (0.01,0)", "SG_ x_m : 12|20@0- (0.01,0)", "overlapping"),
        ("[-5000|5000] \"m\" REACHSTEER\n SG_ y_m", "[-6000|6000] \"m\" REACHSTEER\n SG_ y_m", "INS_Pose.x_m: range"),
        (" SG_ counter : 8|4@1+ (1,0) [0|15] \"\" REACHSTEER\n SG_ enable", " SG_ counter : 8|3@1+ (1,0) [0|7] \"\" REACHSTEER\n SG_ enable", "OPERATOR_Arming.counter"),
        ("BO_ 320 OPERATOR_Arming: 8 OPERATOR", "BO_ 320 OPERATOR_Arming: 7 OPERATOR", "OPERATOR_Arming: length"),
        ('VAL_ 176 sbw_status 0 "INIT"', 'VAL_ 176 sbw_status 6 "BOGUS" 0 "INIT"', "sbw_status: enumeration value 6"),
    ],
)
def test_loader_refuses_a_dbc_that_breaks_the_contract(tmp_path, old, new, complaint):
    with pytest.raises(DbcContractError, match=complaint):
        CanCodec(_variant(tmp_path, old, new))


def test_loader_refuses_float_signals(tmp_path):
    path = _variant(tmp_path, 'SG_ enable_request : 12|1@1+ (1,0) [0|1]', 'SG_ enable_request : 16|32@1- (1,0) [0|1]')
    path.write_text(path.read_text() + "SIG_VALTYPE_ 320 enable_request : 1;\n")
    with pytest.raises(DbcContractError, match="OPERATOR_Arming.enable_request: IEEE float"):
        CanCodec(path)


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(DbcContractError, match="nope.dbc"):
        CanCodec(tmp_path / "nope.dbc")


def test_unknown_node_is_refused():
    with pytest.raises(DbcContractError, match="node 'ECU_X'"):
        CanCodec(node="ECU_X")
