import math
import uuid
from collections import Counter

import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pydantic import ValidationError

from controller.can import CanCodec, InputMonitor, MonitorConfig, RxFault, UnknownFrameError
from tests.controller.can.frames import INPUTS, NOMINAL
from tests.controller.can.test_codec import with_raw

CYCLE_S = {
    "INS_Pose": 0.01, "INS_Motion": 0.01, "DRIVER_Input": 0.01, "SBW_Feedback": 0.01,
    "PERCEPTION_ObstacleCentre": 0.05, "PERCEPTION_ObstacleShape": 0.05, "OPERATOR_Arming": 0.1,
    "PERCEPTION_ObstacleMotion": 0.05, "ESC_Friction": 0.1,
}


class Rig:
    """A vehicle-side encoder feeding the controller's monitor, with an explicit clock."""

    def __init__(self, **config) -> None:
        self.vehicle = CanCodec()
        self.config = MonitorConfig(**config)
        self.monitor = InputMonitor(CanCodec(), self.config)
        self.now_s = 100.0

    def frame(self, name: str, counter: int | None = None, **values) -> can.Message:
        return self.vehicle.encode(name, dict(NOMINAL[name], **values), counter=counter)

    def send(self, name: str, counter: int | None = None, dt_s: float = 0.0, **values) -> RxFault | None:
        self.now_s += dt_s
        return self.monitor.rx(self.frame(name, counter, **values), self.now_s)

    def make_valid(self, name: str) -> None:
        for _ in range(self.config.recovery_frames):
            assert self.send(name, dt_s=CYCLE_S[name]) is RxFault.NONE
        assert self.monitor.valid(name)


def test_monitors_the_inputs_the_dbc_gives_the_controller():
    assert set(InputMonitor(CanCodec()).names) == set(INPUTS)


def test_valid_after_recovery_frames_at_start():
    rig = Rig(recovery_frames=3)
    assert not rig.monitor.valid("INS_Pose") and rig.monitor.fault("INS_Pose") is RxFault.NO_DATA
    assert rig.monitor.values("INS_Pose") is None
    for i in range(3):
        assert not rig.monitor.valid("INS_Pose")
        assert rig.send("INS_Pose", dt_s=0.01, x_m=0.1 * i) is RxFault.NONE
        assert rig.monitor.values("INS_Pose")["x_m"] == pytest.approx(0.1 * i)
    assert rig.monitor.valid("INS_Pose") and rig.monitor.fault("INS_Pose") is RxFault.NONE


def test_values_are_read_only_and_replaced_whole():
    rig = Rig()
    rig.make_valid("DRIVER_Input")
    before = rig.monitor.values("DRIVER_Input")
    with pytest.raises(TypeError):
        before["torque_d_nm"] = 0.0
    rig.send("DRIVER_Input", dt_s=0.01, torque_d_nm=-300.0)
    after = rig.monitor.values("DRIVER_Input")
    assert after is not before and before["torque_d_nm"] == pytest.approx(150.0)
    assert after == {"delta_d_rad": pytest.approx(0.01), "torque_d_nm": pytest.approx(-300.0)}


def _corrupt_crc(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[3] ^= 0x10
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)


# each bad frame: (how to build it from the rig, expected fault, text the detail must name)
BAD_FRAMES = {
    "dlc": (lambda r: can.Message(arbitration_id=0x111, is_extended_id=False, data=r.frame("INS_Motion").data[:6]), RxFault.DLC, "DLC 6"),
    "extended": (lambda r: can.Message(arbitration_id=0x111, is_extended_id=True, data=r.frame("INS_Motion").data), RxFault.FRAME_TYPE, "extended"),
    "remote": (lambda r: can.Message(arbitration_id=0x111, is_extended_id=False, is_remote_frame=True, dlc=8), RxFault.FRAME_TYPE, "remote"),
    "crc": (lambda r: _corrupt_crc(r.frame("INS_Motion")), RxFault.CRC, "INS_Motion.crc"),
    "range": (lambda r: with_raw("INS_Motion", {"vx_mps": 4095}, counter=r.next_counter()), RxFault.RANGE, "INS_Motion.vx_mps"),
    "plausibility": (lambda r: r.frame("INS_Motion", vx_mps=35.0, yaw_rate_radps=1.5), RxFault.PLAUSIBILITY, "INS_Motion.yaw_rate_radps"),
    "repeat": (lambda r: r.frame("INS_Motion", counter=r.last_counter()), RxFault.COUNTER_REPEAT, "INS_Motion.counter"),
    "jump": (lambda r: r.frame("INS_Motion", counter=(r.last_counter() + 3) % 16), RxFault.COUNTER_JUMP, "INS_Motion.counter"),
}


class MotionRig(Rig):
    def last_counter(self) -> int:
        return (self.vehicle._tx_counter["INS_Motion"] - 1) % 16

    def next_counter(self) -> int:
        return self.vehicle._tx_counter["INS_Motion"]


@pytest.mark.parametrize("kind", sorted(BAD_FRAMES))
def test_a_rejected_frame_changes_no_values(kind):
    build, fault, detail = BAD_FRAMES[kind]
    rig = MotionRig()
    rig.make_valid("INS_Motion")
    before = rig.monitor.values("INS_Motion")
    before_copy = dict(before)
    rig.now_s += 0.01
    assert rig.monitor.rx(build(rig), rig.now_s) is fault
    assert rig.monitor.values("INS_Motion") is before and dict(before) == before_copy
    status = rig.monitor.status("INS_Motion")
    assert status.last_reject is fault and detail in status.last_reject_detail
    assert status.rejected_count == 1 and status.last_accept_s == pytest.approx(rig.now_s - 0.01)
    assert status.valid  # one bad frame alone does not invalidate the message


def test_counter_resynchronises_after_a_jump():
    rig = Rig()
    rig.make_valid("SBW_Feedback")
    assert rig.send("SBW_Feedback", counter=9, dt_s=0.01) is RxFault.COUNTER_JUMP
    assert rig.send("SBW_Feedback", counter=10, dt_s=0.01) is RxFault.NONE


def test_counter_is_tracked_over_authentic_frames_that_fail_later_checks():
    rig = MotionRig()
    rig.make_valid("INS_Motion")
    assert rig.monitor.rx(with_raw("INS_Motion", {"vx_mps": 4095}, counter=rig.next_counter()), rig.now_s) is RxFault.RANGE
    rig.vehicle._tx_counter["INS_Motion"] += 1  # the vehicle did send that counter value
    assert rig.send("INS_Motion", dt_s=0.01) is RxFault.NONE


def test_a_corrupted_frame_counts_as_lost():
    rig = Rig()
    rig.make_valid("DRIVER_Input")
    assert rig.monitor.rx(_corrupt_crc(rig.frame("DRIVER_Input")), rig.now_s) is RxFault.CRC
    assert rig.send("DRIVER_Input", dt_s=0.01) is RxFault.COUNTER_JUMP
    assert rig.monitor.status("DRIVER_Input").counter_errors == 1


def test_several_counter_errors_invalidate_until_good_again():
    rig = Rig(counter_error_limit=3, recovery_frames=4)
    rig.make_valid("DRIVER_Input")
    stuck = rig.vehicle._tx_counter["DRIVER_Input"]
    rig.send("DRIVER_Input", counter=stuck, dt_s=0.01)
    for expected_errors in (1, 2):  # a stuck sender repeats its counter
        assert rig.send("DRIVER_Input", counter=stuck, dt_s=0.01) is RxFault.COUNTER_REPEAT
        assert rig.monitor.valid("DRIVER_Input") and rig.monitor.status("DRIVER_Input").counter_errors == expected_errors
    assert rig.send("DRIVER_Input", counter=stuck, dt_s=0.01) is RxFault.COUNTER_REPEAT
    assert not rig.monitor.valid("DRIVER_Input") and rig.monitor.fault("DRIVER_Input") is RxFault.COUNTER_LIMIT
    rig.vehicle._tx_counter["DRIVER_Input"] = (stuck + 1) % 16
    for _ in range(3):
        assert rig.send("DRIVER_Input", dt_s=0.01) is RxFault.NONE
        assert not rig.monitor.valid("DRIVER_Input")
    # a bad frame during recovery restarts it
    assert rig.monitor.rx(_corrupt_crc(rig.frame("DRIVER_Input", counter=0)), rig.now_s) is RxFault.CRC
    for _ in range(3):
        rig.send("DRIVER_Input", dt_s=0.01)
    assert not rig.monitor.valid("DRIVER_Input")
    assert rig.send("DRIVER_Input", dt_s=0.01) is RxFault.NONE
    assert rig.monitor.valid("DRIVER_Input") and rig.monitor.status("DRIVER_Input").counter_errors == 0


def test_sparse_counter_errors_are_forgiven():
    """Each accepted frame forgives one counter error: an occasional lost frame never invalidates."""
    rig = Rig(counter_error_limit=2)
    rig.make_valid("INS_Pose")
    for _ in range(20):
        skip = (rig.vehicle._tx_counter["INS_Pose"] + 1) % 16
        assert rig.send("INS_Pose", counter=skip, dt_s=0.01) is RxFault.COUNTER_JUMP
        rig.vehicle._tx_counter["INS_Pose"] = (skip + 1) % 16
        assert rig.send("INS_Pose", dt_s=0.01) is RxFault.NONE
        assert rig.monitor.valid("INS_Pose")


@pytest.mark.parametrize("name", INPUTS)
@pytest.mark.parametrize("timeout_cycles", [1, 3, 5])
def test_timeout_triggers_exactly_when_configured(name, timeout_cycles):
    rig = Rig(timeout_cycles=timeout_cycles)
    rig.make_valid(name)
    deadline = rig.monitor.status(name).last_accept_s + CYCLE_S[name] * timeout_cycles
    rig.monitor.tick(deadline)
    assert rig.monitor.valid(name)
    rig.monitor.tick(float(np.nextafter(deadline, math.inf)))
    assert not rig.monitor.valid(name) and rig.monitor.fault(name) is RxFault.TIMEOUT
    assert rig.monitor.values(name) is not None  # stale values stay readable; validity says not to use them


def test_timeout_is_applied_on_the_late_frame_itself_and_forgets_the_counter():
    rig = Rig(timeout_cycles=2, recovery_frames=2)
    rig.make_valid("SBW_Feedback")
    # after the gap, any counter is accepted as the start of a new sequence
    assert rig.send("SBW_Feedback", counter=11, dt_s=0.5) is RxFault.NONE
    assert not rig.monitor.valid("SBW_Feedback") and rig.monitor.fault("SBW_Feedback") is RxFault.TIMEOUT
    rig.vehicle._tx_counter["SBW_Feedback"] = 12
    assert rig.send("SBW_Feedback", dt_s=0.01) is RxFault.NONE
    assert rig.monitor.valid("SBW_Feedback")


def test_only_accepted_frames_keep_a_message_alive():
    rig = Rig(timeout_cycles=3)
    rig.make_valid("INS_Motion")
    for _ in range(5):  # rejected frames keep arriving on time
        rig.now_s += 0.01
        rig.monitor.rx(_corrupt_crc(rig.frame("INS_Motion")), rig.now_s)
        rig.monitor.tick(rig.now_s)
    assert rig.monitor.fault("INS_Motion") is RxFault.TIMEOUT


def test_obstacle_plausibility():
    rig = Rig(min_obstacle_semi_axis_m=0.2)
    assert rig.send("PERCEPTION_ObstacleShape", obstacle_a_m=4.0, obstacle_b_m=0.1) is RxFault.PLAUSIBILITY
    assert "PERCEPTION_ObstacleShape.obstacle_b_m: 0.1 m below 0.2 m" in rig.monitor.status("PERCEPTION_ObstacleShape").last_reject_detail
    assert rig.send("PERCEPTION_ObstacleShape", obstacle_a_m=0.15, obstacle_b_m=4.0) is RxFault.PLAUSIBILITY
    assert "PERCEPTION_ObstacleShape.obstacle_a_m: 0.15 m below" in rig.monitor.status("PERCEPTION_ObstacleShape").last_reject_detail
    # wider than long along its heading: a valid description (the networks' data have it)
    assert rig.send("PERCEPTION_ObstacleShape", obstacle_a_m=4.0, obstacle_b_m=5.0) is RxFault.NONE
    assert rig.send("PERCEPTION_ObstacleShape", obstacle_a_m=0.2, obstacle_b_m=0.2) is RxFault.NONE  # the smallest
    # "no obstacle": shape signals carry no meaning
    assert rig.send("PERCEPTION_ObstacleShape", obstacle_a_m=0.0, obstacle_b_m=0.0, obstacle_valid=0) is RxFault.NONE
    assert rig.send("PERCEPTION_ObstacleShape", obstacle_a_m=5.0, obstacle_b_m=5.0) is RxFault.NONE  # a circle


def test_lateral_acceleration_plausibility_follows_the_config():
    rig = Rig(max_lateral_accel_mps2=10.0)
    assert rig.send("INS_Motion", vx_mps=20.0, yaw_rate_radps=0.49) is RxFault.NONE
    assert rig.send("INS_Motion", vx_mps=-20.0, yaw_rate_radps=0.51) is RxFault.PLAUSIBILITY


def test_unknown_ids_and_error_frames_are_ignored():
    rig = Rig()
    rig.make_valid("INS_Pose")
    before = rig.monitor.status("INS_Pose")
    for arbitration_id in (0x7FF, 0x000, 0x111 + 0x400):
        assert rig.monitor.rx(can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=bytes(8)), rig.now_s) is None
    assert rig.monitor.rx(can.Message(arbitration_id=0x110, is_error_frame=True, data=bytes(8)), rig.now_s) is None
    assert rig.monitor.ignored_count == 4 and rig.monitor.status("INS_Pose") == before


def test_a_foreign_frame_with_the_controllers_own_id_is_a_conflict():
    rig = Rig()
    command = rig.vehicle.encode("REACHSTEER_Command", NOMINAL["REACHSTEER_Command"])
    assert rig.monitor.rx(command, rig.now_s) is RxFault.TX_ID_CONFLICT
    assert rig.monitor.tx_conflict_count == 1
    # an error frame whose error class equals the command ID is not one
    assert rig.monitor.rx(can.Message(arbitration_id=0x0A0, is_error_frame=True, data=bytes(8)), rig.now_s) is None


def test_monitor_choice_of_messages_is_checked():
    codec = CanCodec()
    with pytest.raises(UnknownFrameError, match="INS_Nope"):
        InputMonitor(codec, messages=["INS_Nope"])
    with pytest.raises(ValueError, match="REACHSTEER_Command is sent by REACHSTEER"):
        InputMonitor(codec, messages=["REACHSTEER_Command"])
    sbw_side = InputMonitor(CanCodec(node="SBW"))  # the simulator's SbW checks the command
    assert sbw_side.names == ("REACHSTEER_Command",)
    with pytest.raises(ValueError, match="INS_Pose does not list SBW"):
        InputMonitor(CanCodec(node="SBW"), messages=["INS_Pose"])


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("timeout_cycles", 0),
        ("counter_error_limit", 0),
        ("recovery_frames", 0),
        ("max_lateral_accel_mps2", -1.0),
        ("min_obstacle_semi_axis_m", 0.0),
        ("timeout_cycles", "many"),
    ],
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValidationError, match=field):
        MonitorConfig(**{field: value})


def test_config_refuses_unknown_fields():
    with pytest.raises(ValidationError, match="timeout_cycle"):
        MonitorConfig(timeout_cycle=3)


class ReferenceMonitor:
    """The validity rules of docs/can.md for good-CRC, in-range frames, written from the text
    alone (not from the monitor's code): the independent reference of the replay test below."""

    def __init__(self, config: MonitorConfig) -> None:
        self.c = config
        self.s = {n: {"valid": False, "fault": RxFault.NO_DATA, "last": None, "errors": 0, "streak": 0,
                      "deadline": math.inf, "accepted": 0, "rejected": 0} for n in INPUTS}
        self.timeouts = 0

    def _timeouts(self, name: str, t: float) -> None:
        s = self.s[name]
        if t > s["deadline"]:
            self.timeouts += 1
            s.update(valid=False, fault=RxFault.TIMEOUT, deadline=math.inf, last=None, errors=0, streak=0)

    def rx(self, name: str, counter: int, t: float) -> RxFault:
        self._timeouts(name, t)
        s = self.s[name]
        last, s["last"] = s["last"], counter
        if last is not None and counter != (last + 1) % 16:
            s["errors"] = min(s["errors"] + 1, self.c.counter_error_limit)
            if s["errors"] >= self.c.counter_error_limit:
                s.update(valid=False, fault=RxFault.COUNTER_LIMIT)
            s["rejected"] += 1
            s["streak"] = 0
            return RxFault.COUNTER_REPEAT if counter == last else RxFault.COUNTER_JUMP
        s["accepted"] += 1
        s["deadline"] = t + CYCLE_S[name] * self.c.timeout_cycles
        s["errors"] = max(s["errors"] - 1, 0)
        if not s["valid"]:
            s["streak"] += 1
            if s["streak"] >= self.c.recovery_frames:
                s.update(valid=True, fault=RxFault.NONE, errors=0)
        return RxFault.NONE

    def tick(self, t: float) -> None:
        for name in INPUTS:
            self._timeouts(name, t)


def test_replay_matches_an_independent_reference_of_the_rules():
    """400 frames at random times (gaps up to 20 ms, so some inputs time out), one in ten with a
    random counter: the monitor's verdict on every frame and its state after every tick equal the
    reference's (a rerun of the same code would agree with itself whatever the rules were)."""
    vehicle = CanCodec()
    rng = np.random.default_rng(3)
    rig = Rig()
    ref = ReferenceMonitor(rig.config)
    t = 0.0
    verdicts = Counter()
    for _ in range(400):
        t += float(rng.uniform(0.0, 0.02))
        name = INPUTS[int(rng.integers(len(INPUTS)))]
        counter = int(rng.integers(16)) if rng.random() < 0.1 else None
        msg = vehicle.encode(name, NOMINAL[name], counter=counter)
        sent = vehicle.decode(msg).counter
        got = rig.monitor.rx(msg, t)
        assert got is ref.rx(name, sent, t), (name, t)
        verdicts[got] += 1
        rig.monitor.tick(t)
        ref.tick(t)
        for n in INPUTS:
            st_, want = rig.monitor.status(n), ref.s[n]
            assert (st_.valid, st_.fault, st_.counter_errors, st_.accepted_count, st_.rejected_count) == (
                want["valid"], want["fault"], want["errors"], want["accepted"], want["rejected"]), (n, t)
    # the run exercises what it claims to
    assert verdicts[RxFault.NONE] > 250 and verdicts[RxFault.COUNTER_JUMP] > 10
    assert ref.timeouts > 20 and any(ref.s[n]["valid"] for n in INPUTS)


frame_event = st.one_of(
    st.tuples(st.just("good"), st.sampled_from(INPUTS), st.floats(-1.0, 1.0)),
    st.tuples(st.just("counter"), st.sampled_from(INPUTS), st.integers(0, 15)),
    st.tuples(
        st.just("junk"),
        st.sampled_from([0x0A0, 0x0B0, 0x110, 0x111, 0x120, 0x130, 0x131, 0x140, 0x300, 0x7FF, 0x123]),
        st.binary(max_size=8),
    ),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(frame_event, st.floats(0.0, 0.08)), max_size=60))
def test_random_traffic_never_raises_and_values_change_only_on_accept(events):
    rig = Rig()
    specs = rig.monitor.codec.messages
    for (kind, what, arg), dt_s in events:
        rig.now_s += dt_s
        if kind == "good":
            scaled = {k: v * (1.0 + 0.1 * arg) if isinstance(v, float) else v for k, v in NOMINAL[what].items()}
            msg = rig.vehicle.encode(what, scaled)
        elif kind == "counter":
            msg = rig.vehicle.encode(what, NOMINAL[what], counter=arg)
        else:
            msg = can.Message(arbitration_id=what, is_extended_id=False, data=arg)
        before = {n: rig.monitor.values(n) for n in rig.monitor.names}
        result = rig.monitor.rx(msg, rig.now_s)
        rig.monitor.tick(rig.now_s)
        for n in rig.monitor.names:
            changed = rig.monitor.values(n) is not before[n]
            assert changed == (result is RxFault.NONE and specs[n].frame_id == msg.arbitration_id)
            values = rig.monitor.values(n)
            if rig.monitor.valid(n):
                assert values is not None
                assert all(specs[n].signals[k].minimum - 1e-9 <= v <= specs[n].signals[k].maximum + 1e-9 for k, v in values.items())
                assert rig.now_s <= rig.monitor.status(n).last_accept_s + CYCLE_S[n] * rig.config.timeout_cycles


def test_end_to_end_over_a_virtual_bus():
    channel = f"reachsteer-test-{uuid.uuid4().hex}"
    vehicle = CanCodec()
    monitor = InputMonitor(CanCodec())
    with can.Bus(interface="virtual", channel=channel) as ecu, can.Bus(interface="virtual", channel=channel) as controller:
        for tick in range(12):
            for name in INPUTS:
                ecu.send(vehicle.encode(name, NOMINAL[name]))
            ecu.send(can.Message(arbitration_id=0x5FF, is_extended_id=False, data=b"\x01\x02"))  # foreign traffic
            now_s = tick * 0.01
            while (msg := controller.recv(timeout=0.0)) is not None:
                monitor.rx(msg, now_s)
            monitor.tick(now_s)
    assert all(monitor.valid(n) for n in INPUTS)
    assert monitor.values("PERCEPTION_ObstacleShape")["obstacle_a_m"] == pytest.approx(8.0)
    assert monitor.ignored_count == 12


# -- rate plausibility ------------------------------------------------------------------------

from controller.can.monitor import RateBound, rate_bounds, rate_violation  # noqa: E402


def test_rate_bounds_cover_every_signal_that_sets_a_limit_or_feeds_the_networks():
    bounds = rate_bounds(MonitorConfig())
    covered = {(m, s) for m, bs in bounds.items() for b in bs for s in b.signals}
    assert covered == {
        ("INS_Motion", "vx_mps"), ("INS_Motion", "vy_mps"), ("INS_Motion", "yaw_rate_radps"), ("INS_Motion", "yaw_rad"),
        ("INS_Pose", "x_m"), ("INS_Pose", "y_m"), ("SBW_Feedback", "delta_f_actual_rad"), ("DRIVER_Input", "delta_d_rad"),
    }
    codec = CanCodec()
    assert all(s in codec.spec(m).signals for m, s in covered)


@pytest.mark.parametrize("dt_s", [0.01, 0.037])
def test_rate_bound_at_its_limit_and_one_representable_step_beyond(dt_s: float):
    b = (RateBound(("v",), 15.0, 0.3),)
    limit = 15.0 * dt_s + 0.3  # the change from 0.0 is the value itself, exactly
    for sign in (1.0, -1.0):
        assert rate_violation(b, {"v": sign * limit}, {"v": 0.0}, dt_s) is None
        assert rate_violation(b, {"v": sign * math.nextafter(limit, 0.0)}, {"v": 0.0}, dt_s) is None
        failed = rate_violation(b, {"v": sign * math.nextafter(limit, math.inf)}, {"v": 0.0}, dt_s)
        assert failed is not None and failed[0] == "v" and "at most" in failed[1]
    assert rate_violation(b, {"v": math.nan}, {"v": 0.0}, dt_s) is not None


def test_planar_and_wrapped_rate_bounds():
    pos = (RateBound(("x", "y"), 40.0, 0.0),)
    assert rate_violation(pos, {"x": 0.3, "y": 0.4}, {"x": 0.0, "y": 0.0}, 0.0125) is None  # |(0.3, 0.4)| = 0.5
    assert rate_violation(pos, {"x": 0.3, "y": 0.4 + 1e-12}, {"x": 0.0, "y": 0.0}, 0.0125) is not None
    yaw = (RateBound(("yaw",), 2.0, 0.05, wraps=True),)
    assert rate_violation(yaw, {"yaw": -3.13}, {"yaw": 3.13}, 0.01) is None  # across +-pi: 0.023 rad
    assert rate_violation(yaw, {"yaw": 0.0}, {"yaw": 3.13}, 0.01) is not None
    assert rate_violation((RateBound(("yaw",), 2.0, 0.05),), {"yaw": -3.13}, {"yaw": 3.13}, 0.01) is not None


def test_a_wild_but_well_formed_frame_is_rejected_and_changes_nothing():
    rig = Rig()
    rig.make_valid("INS_Motion")
    before = rig.monitor.values("INS_Motion")
    assert rig.send("INS_Motion", dt_s=0.01, vx_mps=2.0) is RxFault.PLAUSIBILITY  # good CRC, next counter
    st_ = rig.monitor.status("INS_Motion")
    assert "INS_Motion.vx_mps" in st_.last_reject_detail and rig.monitor.values("INS_Motion") is before
    assert rig.monitor.valid("INS_Motion")  # one rejected frame does not invalidate the message
    assert rig.send("INS_Motion", dt_s=0.01) is RxFault.NONE  # the true value again, against the last accepted


def test_the_rate_reference_is_the_last_accepted_frame_and_dt_at_least_one_cycle():
    cfg = MonitorConfig()
    rig = Rig()
    rig.make_valid("INS_Motion")
    vx = NOMINAL["INS_Motion"]["vx_mps"]
    one = cfg.max_long_accel_mps2 * 0.01 + cfg.speed_allowance_mps  # 0.45 m/s per 10 ms cycle
    # two frames drained in the same tick (dt 0): still one cycle's change each
    assert rig.send("INS_Motion", dt_s=0.0, vx_mps=vx + one - 0.011) is RxFault.NONE
    assert rig.send("INS_Motion", dt_s=0.0, vx_mps=vx + 2 * one - 0.022) is RxFault.NONE
    assert rig.send("INS_Motion", dt_s=0.01, vx_mps=vx + 3 * one) is RxFault.PLAUSIBILITY  # beyond by 0.022
    # the rejected frame is no reference: the next change is again against the last accepted value, over the
    # time since it (here two cycles)
    assert rig.send("INS_Motion", dt_s=0.01, vx_mps=vx + 2 * one - 0.022 + one + 0.14) is RxFault.NONE


def test_after_a_timeout_the_first_frame_may_carry_any_value():
    rig = Rig()
    rig.make_valid("INS_Motion")
    rig.now_s += 1.0
    rig.monitor.tick(rig.now_s)
    assert not rig.monitor.valid("INS_Motion")
    assert rig.send("INS_Motion", dt_s=0.01, vx_mps=2.0) is RxFault.NONE  # no history: recovery frames decide
    assert rig.send("INS_Motion", dt_s=0.01, vx_mps=15.0) is RxFault.PLAUSIBILITY  # but each after it is checked


@pytest.mark.parametrize(("name", "signal", "step"), [
    ("INS_Motion", "vy_mps", 0.3 + 0.3), ("INS_Motion", "yaw_rate_radps", 0.15 + 0.1), ("INS_Motion", "yaw_rad", 0.02 + 0.05),
    ("INS_Pose", "x_m", 0.45 + 0.3), ("INS_Pose", "y_m", 0.45 + 0.3),
    ("SBW_Feedback", "delta_f_actual_rad", 0.025 + 0.015), ("DRIVER_Input", "delta_d_rad", 0.025 + 0.015),
])
def test_each_rate_bound_in_the_monitor(name: str, signal: str, step: float):
    """One cycle's limit with the default config; one LSB-scale margin each side (the values are quantised)."""
    rig = Rig()
    rig.make_valid(name)
    base = NOMINAL[name][signal]
    assert rig.send(name, dt_s=CYCLE_S[name], **{signal: base + step * 0.99}) is RxFault.NONE
    assert rig.send(name, dt_s=CYCLE_S[name], **{signal: base}) is RxFault.NONE
    assert rig.send(name, dt_s=CYCLE_S[name], **{signal: base - step * 1.02}) is RxFault.PLAUSIBILITY


# -- pinned cases (issue 13: mutants survived them) ------------------------------------------


@pytest.mark.parametrize("kind", ["extended", "remote"])
def test_an_extended_or_remote_frame_with_the_controllers_own_id_is_ignored_not_a_conflict(kind: str):
    """Only a classic data frame can collide with our own frames; an extended ID 0x0A0 is another ID."""
    rig = Rig()
    command = rig.vehicle.encode("REACHSTEER_Command", NOMINAL["REACHSTEER_Command"])
    msg = (can.Message(arbitration_id=0x0A0, is_extended_id=True, data=command.data) if kind == "extended"
           else can.Message(arbitration_id=0x0A0, is_extended_id=False, is_remote_frame=True, dlc=8))
    assert rig.monitor.rx(msg, rig.now_s) is None
    assert rig.monitor.tx_conflict_count == 0 and rig.monitor.ignored_count == 1


def test_recovery_shorter_than_the_counter_error_limit_starts_the_error_count_afresh():
    """recovery_frames (2) < counter_error_limit (5): after the latch, 2 good frames make the message
    valid and its error count 0 (accepted frames alone would only have forgiven 2 of the 5), so it
    takes 5 new errors, not 4, to latch again."""
    rig = Rig(counter_error_limit=5, recovery_frames=2)
    rig.make_valid("DRIVER_Input")
    stuck = rig.vehicle._tx_counter["DRIVER_Input"]
    rig.send("DRIVER_Input", counter=stuck, dt_s=0.002)
    for _ in range(5):
        assert rig.send("DRIVER_Input", counter=stuck, dt_s=0.002) is RxFault.COUNTER_REPEAT
    assert rig.monitor.fault("DRIVER_Input") is RxFault.COUNTER_LIMIT
    rig.vehicle._tx_counter["DRIVER_Input"] = (stuck + 1) % 16
    assert rig.send("DRIVER_Input", dt_s=0.01) is RxFault.NONE and not rig.monitor.valid("DRIVER_Input")
    assert rig.send("DRIVER_Input", dt_s=0.01) is RxFault.NONE and rig.monitor.valid("DRIVER_Input")
    assert rig.monitor.status("DRIVER_Input").counter_errors == 0
    for k in range(4):
        repeat = (rig.vehicle._tx_counter["DRIVER_Input"] - 1) % 16
        assert rig.send("DRIVER_Input", counter=repeat, dt_s=0.002) is RxFault.COUNTER_REPEAT
        assert rig.monitor.valid("DRIVER_Input"), k
    assert rig.send("DRIVER_Input", counter=repeat, dt_s=0.002) is RxFault.COUNTER_REPEAT
    assert not rig.monitor.valid("DRIVER_Input")


def test_the_counter_error_count_saturates_at_the_limit():
    rig = Rig(counter_error_limit=3, recovery_frames=3)
    rig.make_valid("SBW_Feedback")
    stuck = rig.vehicle._tx_counter["SBW_Feedback"]
    rig.send("SBW_Feedback", counter=stuck, dt_s=0.002)
    for _ in range(10):
        rig.send("SBW_Feedback", counter=stuck, dt_s=0.002)
    assert rig.monitor.status("SBW_Feedback").counter_errors == 3
    # saturated: one accepted frame forgives one, so two more good frames leave 1, not 8
    rig.vehicle._tx_counter["SBW_Feedback"] = (stuck + 1) % 16
    rig.send("SBW_Feedback", dt_s=0.01)
    rig.send("SBW_Feedback", dt_s=0.01)
    assert rig.monitor.status("SBW_Feedback").counter_errors == 1


def test_lateral_plausibility_at_its_limit_and_one_representable_step_each_side():
    from controller.can.monitor import plausibility_checks

    check = plausibility_checks(MonitorConfig(max_lateral_accel_mps2=30.0))["INS_Motion"]
    base = dict(NOMINAL["INS_Motion"], vx_mps=15.0)
    assert check(dict(base, yaw_rate_radps=2.0)) is None  # |15 * 2| = 30: on the limit, plausible
    assert check(dict(base, yaw_rate_radps=-2.0)) is None
    assert check(dict(base, yaw_rate_radps=math.nextafter(2.0, 0.0))) is None
    assert check(dict(base, yaw_rate_radps=math.nextafter(2.0, 3.0)))[0] == "yaw_rate_radps"
    assert check(dict(base, yaw_rate_radps=-math.nextafter(2.0, 3.0))) is not None
    # and through the monitor, on the DBC's grid: the limit itself passes
    rig = Rig(max_lateral_accel_mps2=30.0)
    assert rig.send("INS_Motion", vx_mps=15.0, yaw_rate_radps=2.0) is RxFault.NONE
    rig = Rig(max_lateral_accel_mps2=math.nextafter(30.0, 0.0))
    assert rig.send("INS_Motion", vx_mps=15.0, yaw_rate_radps=2.0) is RxFault.PLAUSIBILITY


def test_obstacle_semi_axis_at_its_limit():
    from controller.can.monitor import plausibility_checks

    check = plausibility_checks(MonitorConfig(min_obstacle_semi_axis_m=0.5))["PERCEPTION_ObstacleShape"]
    ok = dict(NOMINAL["PERCEPTION_ObstacleShape"], obstacle_a_m=2.0)
    assert check(dict(ok, obstacle_b_m=0.5)) is None
    assert check(dict(ok, obstacle_b_m=math.nextafter(0.5, 0.0)))[0] == "obstacle_b_m"
    assert check(dict(ok, obstacle_b_m=math.nextafter(2.0, 3.0))) is None  # b > a: valid
    assert check(dict(ok, obstacle_a_m=0.5, obstacle_b_m=3.0)) is None
    assert check(dict(ok, obstacle_a_m=math.nextafter(0.5, 0.0), obstacle_b_m=3.0))[0] == "obstacle_a_m"


def test_yaw_rate_bound_wraps_at_pi_in_the_monitor():
    rig = Rig()
    rig.make_valid("INS_Motion")
    assert rig.send("INS_Motion", dt_s=0.01, yaw_rad=3.13) is RxFault.PLAUSIBILITY  # from 0.05: a jump
    rig = Rig()
    for yaw in (3.10, 3.13, -3.13, -3.10):  # across +-pi: 0.03, 0.023, 0.03 rad
        assert rig.send("INS_Motion", dt_s=0.01, yaw_rad=yaw) is RxFault.NONE, yaw
    assert rig.send("INS_Motion", dt_s=0.01, yaw_rad=0.1) is RxFault.PLAUSIBILITY  # 3.2 rad: wrapped 3.08


def test_after_a_timeout_the_rate_history_is_forgotten_even_just_after_it():
    """Just past the 50 ms timeout the bound from the old value would still bite (0.06 s: 1.2 m/s);
    after a timeout there is no reference at all."""
    rig = Rig()
    rig.make_valid("INS_Motion")
    rig.now_s += 0.06
    rig.monitor.tick(rig.now_s)
    assert rig.monitor.fault("INS_Motion") is RxFault.TIMEOUT
    assert rig.send("INS_Motion", dt_s=0.0, vx_mps=2.0) is RxFault.NONE


def test_a_timed_out_message_keeps_the_counter_of_a_rejected_frame_until_one_is_accepted():
    """After a timeout, a good-CRC frame rejected for its range still starts the counter sequence;
    a later frame that jumps from it is a counter error (the timeout is not applied twice)."""
    rig = Rig()
    rig.make_valid("SBW_Feedback")
    rig.now_s += 0.2
    rig.monitor.tick(rig.now_s)
    assert rig.monitor.fault("SBW_Feedback") is RxFault.TIMEOUT
    assert rig.monitor.rx(with_raw("SBW_Feedback", {"sbw_status": 7}, counter=5), rig.now_s) is RxFault.RANGE
    rig.now_s += 0.01
    rig.monitor.tick(rig.now_s)
    assert rig.send("SBW_Feedback", counter=9) is RxFault.COUNTER_JUMP
