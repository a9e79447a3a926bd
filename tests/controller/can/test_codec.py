import math
import os
import shutil

import can
import numpy as np
import cantools
import pytest
from hypothesis import given, settings, strategies as st

from controller.can import e2e
from controller.can import (
    CanCodec,
    CanFrameError,
    CrcError,
    DbcContractError,
    DlcError,
    FrameTypeError,
    NotFiniteError,
    SignalRangeError,
    SignalSetError,
    UnknownFrameError,
)
from controller.resources import dbc_path
from tests.controller.can.frames import NOMINAL, crc8_sae_j1850_bitwise

DB = cantools.database.load_file(str(dbc_path()), strict=True)
NAMES = sorted(m.name for m in DB.messages)
SHARED = CanCodec()  # for property tests: decoding is stateless, explicit counters leave the sequence alone
PAYLOAD = {m.name: [s for s in m.signals if s.name not in ("crc", "counter")] for m in DB.messages}


def raw_limits(s) -> tuple[int, int]:
    return math.ceil(s.minimum / s.scale - 1e-6), math.floor(s.maximum / s.scale + 1e-6)


def raw_strategy(name: str):
    return st.fixed_dictionaries(
        {
            s.name: st.sampled_from(sorted(s.choices)) if s.choices else st.integers(*raw_limits(s))
            for s in PAYLOAD[name]
        }
    )


def physical(name: str, raw: dict[str, int]) -> dict[str, float]:
    return {s.name: raw[s.name] * s.scale + s.offset for s in PAYLOAD[name]}


def assemble(name: str, raw: dict[str, int], counter: int) -> bytes:
    """Independent reference: Intel bit placement from the DBC's start/length, then the E2E CRC."""
    m = DB.get_message_by_name(name)
    word = counter << 8
    for s in PAYLOAD[name]:
        word |= (raw[s.name] & ((1 << s.length) - 1)) << s.start
    frame = bytearray(word.to_bytes(8, "little"))
    data_id = m.dbc.attributes["E2E_DataID"].value
    frame[0] = crc8_sae_j1850_bitwise(data_id.to_bytes(2, "little") + bytes(frame[1:]))
    return bytes(frame)


def with_raw(name: str, overrides: dict[str, int], counter: int = 0) -> can.Message:
    """A frame with a correct CRC but arbitrary raw values (possibly outside the DBC range)."""
    base = {s.name: round((NOMINAL[name][s.name] - s.offset) / s.scale) for s in PAYLOAD[name]}
    base.update(overrides)
    m = DB.get_message_by_name(name)
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=assemble(name, base, counter))


@pytest.fixture
def codec() -> CanCodec:
    return CanCodec()


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(NAMES).flatmap(lambda n: st.tuples(st.just(n), raw_strategy(n), st.integers(0, 15))))
def test_encode_matches_independent_bit_layout_and_decodes_back(case):
    name, raw, counter = case
    codec = SHARED
    msg = codec.encode(name, physical(name, raw), counter=counter)
    assert bytes(msg.data) == assemble(name, raw, counter)
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc) == (DB.get_message_by_name(name).frame_id, False, 8)
    decoded = codec.decode(msg)
    assert decoded.name == name and decoded.counter == counter
    for s in PAYLOAD[name]:
        assert decoded.values[s.name] == pytest.approx(raw[s.name] * s.scale + s.offset, abs=1e-9)
    # and cantools' own decoder reads the same physical values
    reference = DB.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
    for k, v in decoded.values.items():
        assert v == pytest.approx(reference[k], abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(NAMES), st.binary(min_size=7, max_size=7))
def test_raw_unpack_matches_cantools_bit_for_bit(name, payload):
    """The codec's own shift-and-mask unpacking against cantools' decoder, signed signals included."""
    m = DB.get_message_by_name(name)
    data = bytearray(8)
    data[1:] = payload
    data[0] = crc8_sae_j1850_bitwise(m.dbc.attributes["E2E_DataID"].value.to_bytes(2, "little") + payload)
    frame = SHARED.unpack(can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data))
    assert frame.raw == m.decode(bytes(data), decode_choices=False, scaling=False)
    assert all(type(v) is int for v in frame.raw.values())


def si_strategy(name: str):
    def one(s):
        if s.choices:
            return st.sampled_from(sorted(s.choices))
        if s.scale == 1 and s.offset == 0:
            return st.integers(int(s.minimum), int(s.maximum))
        return st.floats(s.minimum, s.maximum, allow_nan=False)

    return st.fixed_dictionaries({s.name: one(s) for s in PAYLOAD[name]})


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(NAMES).flatmap(lambda n: st.tuples(st.just(n), si_strategy(n))))
def test_si_round_trip_within_half_a_resolution_step(case):
    name, values = case
    codec = SHARED
    decoded = codec.decode(codec.encode(name, values))
    for s in PAYLOAD[name]:
        assert abs(decoded.values[s.name] - values[s.name]) <= s.scale / 2 + 1e-9, s.name
        if s.scale == 1 and s.offset == 0:
            assert isinstance(decoded.values[s.name], int)


def test_values_on_the_dbc_limits_are_accepted(codec):
    values = dict(NOMINAL["INS_Motion"], yaw_rad=math.pi, vx_mps=-40.0, vy_mps=5.0, yaw_rate_radps=-2.0)
    decoded = codec.decode(codec.encode("INS_Motion", values))
    assert decoded.values["yaw_rad"] == pytest.approx(3.1416)
    assert decoded.values["vx_mps"] == pytest.approx(-40.0)


def test_alive_counter_advances_per_message_and_wraps(codec):
    counters = [codec.encode("INS_Pose", NOMINAL["INS_Pose"]).data[1] & 0xF for _ in range(18)]
    assert counters == list(range(16)) + [0, 1]
    # another message and another codec keep their own sequences
    assert codec.encode("DRIVER_Input", NOMINAL["DRIVER_Input"]).data[1] & 0xF == 0
    assert CanCodec().encode("INS_Pose", NOMINAL["INS_Pose"]).data[1] & 0xF == 0
    # an explicit counter (fault injection) leaves the sequence alone
    assert codec.encode("INS_Pose", NOMINAL["INS_Pose"], counter=9).data[1] & 0xF == 9
    assert codec.encode("INS_Pose", NOMINAL["INS_Pose"]).data[1] & 0xF == 2


@pytest.mark.parametrize("bad", [-1, 16, 3.0, "3"])
def test_explicit_counter_must_be_4_bit_int(codec, bad):
    with pytest.raises(ValueError, match="alive counter"):
        codec.encode("INS_Pose", NOMINAL["INS_Pose"], counter=bad)


# -- receive errors ---------------------------------------------------------------------


def test_unknown_id_is_not_an_error_of_any_message(codec):
    assert codec.lookup(0x7FF) is None
    assert codec.lookup(0x110).name == "INS_Pose"
    with pytest.raises(UnknownFrameError, match="0x7FF"):
        codec.decode(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))


@pytest.mark.parametrize("dlc", range(8))
def test_wrong_dlc(codec, dlc):
    good = codec.encode("INS_Pose", NOMINAL["INS_Pose"])
    msg = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=good.data[:dlc])
    with pytest.raises(DlcError, match=rf"INS_Pose: DLC {dlc}"):
        codec.decode(msg)


@pytest.mark.parametrize(
    ("flags", "kind"),
    [
        ({"is_extended_id": True}, "extended-ID"),
        ({"is_remote_frame": True, "is_extended_id": False}, "remote"),
        ({"is_fd": True, "is_extended_id": False}, "CAN FD"),
    ],
)
def test_wrong_frame_type(codec, flags, kind):
    good = codec.encode("DRIVER_Input", NOMINAL["DRIVER_Input"])
    msg = can.Message(arbitration_id=good.arbitration_id, data=good.data, **flags)
    with pytest.raises(FrameTypeError, match=f"DRIVER_Input: {kind}"):
        codec.decode(msg)


def test_error_frame(codec):
    # an error frame's ID is an error class: 0x0A0 must not be read as REACHSTEER_Command
    msg = can.Message(arbitration_id=0x0A0, is_error_frame=True, is_extended_id=False, data=bytes(8))
    with pytest.raises(FrameTypeError, match="error frame"):
        codec.decode(msg)


@pytest.mark.parametrize("bit", range(64))
def test_any_single_bit_flip_fails_the_crc(codec, bit):
    data = bytearray(codec.encode("SBW_Feedback", NOMINAL["SBW_Feedback"]).data)
    data[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(CrcError, match="SBW_Feedback.crc"):
        codec.decode(can.Message(arbitration_id=0x0B0, is_extended_id=False, data=data))


def test_frame_under_another_id_fails_the_crc(codec):
    data = codec.encode("PERCEPTION_ObstacleCentre", NOMINAL["PERCEPTION_ObstacleCentre"]).data
    with pytest.raises(CrcError, match="PERCEPTION_ObstacleShape"):
        codec.decode(can.Message(arbitration_id=0x131, is_extended_id=False, data=data))


@pytest.mark.parametrize(
    ("name", "signal", "raw"),
    [
        ("INS_Pose", "x_m", 500_001),  # 5000.01 m: fits the 20 bits, outside [-5000, 5000]
        ("INS_Pose", "y_m", -500_001),
        ("INS_Motion", "yaw_rad", 31_417),
        ("INS_Motion", "vx_mps", -4001),
        ("DRIVER_Input", "torque_d_nm", 25_001),
        ("DRIVER_Input", "delta_d_rad", -8001),
        ("PERCEPTION_ObstacleShape", "obstacle_a_m", 4001),
        ("SBW_Feedback", "sbw_status", 5),  # not a defined enumeration value
        ("REACHSTEER_Command", "gamma", 1001),
    ],
)
def test_out_of_range_raw_value_with_good_crc(codec, name, signal, raw):
    with pytest.raises(SignalRangeError, match=rf"{name}\.{signal}: raw {raw}"):
        codec.decode(with_raw(name, {signal: raw}))


def _corrupt(name: str, raw: dict[str, int], counter: int, how: str, pick: int) -> tuple[can.Message, type | None]:
    """A valid frame of `name`, then one corruption; the expected exception (None: decodes)."""
    m = DB.get_message_by_name(name)
    data = bytearray(assemble(name, raw, counter))
    if how == "none":
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data), None
    if how == "bit":  # one flipped bit anywhere: CRC-8 detects every single-bit error
        data[pick % 8] ^= 1 << (pick // 8 % 8)
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data), CrcError
    if how == "other_id":  # an intact frame under another message's ID: its data ID differs
        other = [x for x in DB.messages if x.frame_id != m.frame_id][pick % (len(DB.messages) - 1)]
        return can.Message(arbitration_id=other.frame_id, is_extended_id=False, data=data), CrcError
    if how == "short":
        n = pick % 8
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data[:n], dlc=n), DlcError
    if how == "extended":
        return can.Message(arbitration_id=m.frame_id, is_extended_id=True, data=data), FrameTypeError
    if how == "remote":
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, is_remote_frame=True, dlc=8), FrameTypeError
    # "range": one signal's raw value just beyond its DBC range (or an undefined enum value), CRC right
    sigs = [x for x in PAYLOAD[name] if _beyond(x) is not None]
    if not sigs:
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data), None
    sig = sigs[pick % len(sigs)]
    bad = dict(raw, **{sig.name: _beyond(sig)})
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=assemble(name, bad, counter)), SignalRangeError


def _beyond(s) -> int | None:
    """A raw value that fits the signal's bits but not its range or value table; None if none exists."""
    lo_bits = -(1 << (s.length - 1)) if s.is_signed else 0
    hi_bits = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
    if s.choices:
        free = [v for v in range(lo_bits, hi_bits + 1) if v not in s.choices]
        return free[0] if free else None
    lo, hi = raw_limits(s)
    return hi + 1 if hi < hi_bits else lo - 1 if lo > lo_bits else None


@settings(max_examples=500, deadline=None)
@given(
    st.sampled_from(NAMES).flatmap(lambda n: st.tuples(st.just(n), raw_strategy(n), st.integers(0, 15))),
    st.sampled_from(["none", "bit", "other_id", "short", "extended", "remote", "range"]),
    st.integers(0, 63),
)
def test_valid_frames_corrupted_one_way_fail_exactly_that_check(case, how, pick):
    """Valid frames, then one corruption each: the decode fails with the check's own error (or
    decodes to the encoded values when untouched), so every example reaches an assertion."""
    name, raw, counter = case
    msg, expected = _corrupt(name, raw, counter, how, pick)
    if expected is None:
        decoded = SHARED.decode(msg)
        assert decoded.name == name and decoded.counter == counter
        assert decoded.values == pytest.approx(physical(name, raw), abs=1e-9)
        return
    with pytest.raises(expected):
        SHARED.decode(msg)


@settings(max_examples=300, deadline=None)
@given(
    st.one_of(st.integers(0, 0x7FF), st.sampled_from([0x0A0, 0x0B0, 0x110, 0x111, 0x120, 0x130, 0x131, 0x140, 0x300, 0x301])),
    st.binary(max_size=8),
    st.booleans(),
    st.booleans(),
)
def test_random_frames_raise_only_contract_errors(arbitration_id, data, extended, remote):
    """Arbitrary bytes (almost never a matching CRC): only contract errors, never another exception."""
    msg = can.Message(arbitration_id=arbitration_id, is_extended_id=extended, is_remote_frame=remote, data=data)
    try:
        decoded = SHARED.decode(msg)
    except (CanFrameError, UnknownFrameError):
        return
    # the rare accepted one: a classic data frame whose CRC matched and whose values are in range
    assert not extended and not remote and len(data) == 8
    spec = SHARED.lookup(arbitration_id)
    assert all(spec.signals[k].minimum - 1e-9 <= v <= spec.signals[k].maximum + 1e-9 for k, v in decoded.values.items())


@given(st.sampled_from(NAMES), st.lists(st.tuples(st.binary(min_size=8, max_size=8), st.booleans()), min_size=1, max_size=30))
def test_decode_many_is_decode_on_each_frame(name, payloads):
    """Random payloads, about half with their CRC set right (so the range checks are reached):
    the same pass/fail and the same values as `decode`, bit for bit."""
    spec = SHARED.spec(name)
    frames = []
    for data, fix_crc in payloads:
        data = bytearray(data)
        if fix_crc:
            data[0] = e2e.frame_crc(spec._crc_start, data)
        frames.append(bytes(data))
    values, ok = SHARED.decode_many(name, np.frombuffer(b"".join(frames), dtype=np.uint8).reshape(-1, 8))
    for k, data in enumerate(frames):
        try:
            want = SHARED.decode(can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data)).values
        except CanFrameError:
            assert not ok[k]
            continue
        assert ok[k]
        for sig, v in want.items():
            assert float(v) == values[sig][k], sig


# -- encode errors ----------------------------------------------------------------------


def test_encode_unknown_name(codec):
    with pytest.raises(UnknownFrameError, match="INS_Posee"):
        codec.encode("INS_Posee", {})


def test_encode_missing_and_unknown_signals(codec):
    with pytest.raises(SignalSetError, match=r"missing signals \['y_m'\], unknown signals \['z_m'\]"):
        codec.encode("INS_Pose", {"x_m": 1.0, "z_m": 2.0})


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_encode_not_finite(codec, value):
    with pytest.raises(NotFiniteError, match="REACHSTEER_Authority.v_h"):
        codec.encode("REACHSTEER_Authority", dict(NOMINAL["REACHSTEER_Authority"], v_h=value), saturate=True)


def test_encode_out_of_range_and_not_a_number(codec):
    with pytest.raises(SignalRangeError, match="REACHSTEER_Command.delta_f_cmd_rad"):
        codec.encode("REACHSTEER_Command", dict(NOMINAL["REACHSTEER_Command"], delta_f_cmd_rad=0.81))
    with pytest.raises(SignalRangeError, match="REACHSTEER_Status.mode: 7"):
        codec.encode("REACHSTEER_Status", dict(NOMINAL["REACHSTEER_Status"], mode=7), saturate=True)
    with pytest.raises(SignalRangeError, match="not a number"):
        codec.encode("REACHSTEER_Command", dict(NOMINAL["REACHSTEER_Command"], gamma="high"))


def test_encode_saturates_telemetry_on_request(codec):
    msg = codec.encode("REACHSTEER_Authority", dict(NOMINAL["REACHSTEER_Authority"], v_h=-1e6, q_h_driver=900.0), saturate=True)
    values = codec.decode(msg).values
    assert values["v_h"] == pytest.approx(-320.0) and values["q_h_driver"] == pytest.approx(320.0)


def test_encode_leaves_the_counter_alone_when_it_fails(codec):
    with pytest.raises(SignalRangeError):
        codec.encode("INS_Pose", {"x_m": 1e5, "y_m": 0.0})
    assert codec.encode("INS_Pose", NOMINAL["INS_Pose"]).data[1] & 0xF == 0


def test_codecs_of_one_dbc_share_its_parse_but_not_their_counters(tmp_path):
    path = tmp_path / "contract.dbc"
    shutil.copy(dbc_path(), path)
    a, b = CanCodec(path), CanCodec(path)
    assert a.spec("REACHSTEER_Command") is b.spec("REACHSTEER_Command")  # parsed once
    assert a.encode("REACHSTEER_Command", {"delta_f_cmd_rad": 0.0, "cmd_active": 0, "gamma": 0.0}).data[1] & 0xF == 0
    assert a.encode("REACHSTEER_Command", {"delta_f_cmd_rad": 0.0, "cmd_active": 0, "gamma": 0.0}).data[1] & 0xF == 1
    assert b.encode("REACHSTEER_Command", {"delta_f_cmd_rad": 0.0, "cmd_active": 0, "gamma": 0.0}).data[1] & 0xF == 0
    # an edited file is read again
    text = path.read_text()
    path.write_text(text.replace("BO_ ", "BO_  ", 1))
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 1_000_000))
    assert CanCodec(path).spec("REACHSTEER_Command") is not a.spec("REACHSTEER_Command")
    path.write_text("not a dbc")
    with pytest.raises(DbcContractError):
        CanCodec(path)


def test_a_replaced_dbc_of_the_same_size_and_time_is_read_again(tmp_path):
    """rsync -a, tar and cp -p keep the modification time: a new contract of the same length
    installed that way must not be served from the parse of the old one."""
    path = tmp_path / "contract.dbc"
    shutil.copy(dbc_path(), path)
    old = CanCodec(path)
    text = path.read_text()
    cycle = 'BA_ "GenMsgCycleTime" BO_ 160 10;'
    assert cycle in text
    new = tmp_path / "contract.dbc.new"
    new.write_text(text.replace(cycle, 'BA_ "GenMsgCycleTime" BO_ 160 20;'))
    st = path.stat()
    os.utime(new, ns=(st.st_atime_ns, st.st_mtime_ns))
    os.replace(new, path)
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns
    assert old.spec("REACHSTEER_Command").cycle_time_s == 0.01
    assert CanCodec(path).spec("REACHSTEER_Command").cycle_time_s == 0.02
