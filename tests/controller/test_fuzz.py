"""Whole-service fuzz on the bus (issue 13): the controller on python-can's virtual bus, a car
that drives and steers, and an attacker on the same bus. Bounded (a fixed number of ticks per
seed), deterministic (numpy seeds).

Hostile traffic: random IDs, lengths and frame types; valid IDs with a broken CRC or a wrong
counter; good-CRC frames with out-of-range values; the controller's own IDs from another sender;
E2E-valid frames with wild values and the next counter (spoofs); bursts of up to 300 frames in
one tick. Injected input faults: stream outages of one input, a run of corrupted frames of one
input, a counter storm, the steer-by-wire reporting FAULT.

Checked every tick: the service stays up; it sends only its own IDs, each with a valid E2E
(CRC and the next alive counter, checked by an independent codec); every active command on the
wire (decoded raw value) lies inside the envelope at a speed the car really had within the
input timeout and moves at most one rate step per tick; and every input fault makes the command
inactive within its documented timeout. The figures go to the test's output (pytest -s)."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from controller.can import CanCodec, e2e
from controller.loop import REQUIRED_INPUTS
from tests.controller.can.test_codec import assemble
from tests.controller.test_loop import RECOVERY, config, models  # noqa: F401  (fixture)
from tests.controller.vehicle import Rig

TICKS = 2000  # 20 s per seed
WINDOW = 150  # ticks of one attack mode
PERIOD_S = 0.01
OWN = {0x0A0, 0x300, 0x301}
INPUT_IDS = [0x0B0, 0x110, 0x111, 0x120, 0x130, 0x131, 0x140]
TIMEOUT_CYCLES = 5


def _deadline_ticks(codec: CanCodec, name: str) -> int:
    """Ticks from the last good frame of `name` until the command must be inactive: the monitor
    times out strictly after timeout_cycles x cycle time, seen at the next tick."""
    return math.floor(codec.spec(name).cycle_time_s * TIMEOUT_CYCLES / PERIOD_S + 1e-9) + 1


class Attacker:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.foreign = CanCodec(node="SBW")  # its own counters: E2E-valid frames under any ID
        self.sent = 0

    # per window of ticks, one mode: which kinds of hostile frames, and how many a tick
    MODES = {
        "quiet": ((), 0),
        "noise": ((0, 1), 8),  # random frames and broken CRCs: rejected, no effect on validity
        "e2e": ((2, 3, 5), 0.15),  # wrong counters, out of range, spoofs: sparse (each costs a counter error)
        "conflict": ((4,), 0.5),  # our own IDs from another node: a fault while it lasts
        "mixed": ((0, 1, 2, 3, 4, 5), 4),
    }

    def frames(self, vehicle_values: dict, next_counter, mode: str) -> list[can.Message]:
        rng, out = self.rng, []
        kinds, rate = self.MODES[mode]
        if not kinds:
            return out
        n = int(rng.poisson(rate)) if rng.random() > 0.02 else int(rng.integers(100, 300))  # bursts
        for _ in range(n):
            kind = int(rng.choice(kinds)) if rng.random() > 0.05 or mode != "noise" else 0
            if kind == 0:  # random ID, length, type
                data = bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8))
                out.append(can.Message(arbitration_id=int(rng.integers(0, 0x800)), is_extended_id=bool(rng.random() < 0.2),
                                       is_remote_frame=bool(rng.random() < 0.05), data=data))
            elif kind == 1:  # a valid ID with random bytes (broken CRC nearly always)
                out.append(can.Message(arbitration_id=int(rng.choice(INPUT_IDS)), is_extended_id=False,
                                       data=bytes(rng.integers(0, 256, 8, dtype=np.uint8))))
            elif kind == 2:  # good CRC, wrong counter
                name = REQUIRED_INPUTS[int(rng.integers(len(REQUIRED_INPUTS)))]
                out.append(self.foreign.encode(name, vehicle_values[name], counter=int(rng.integers(16))))
            elif kind == 3:  # good CRC, a raw value out of range
                name = ("INS_Motion", "SBW_Feedback", "DRIVER_Input")[int(rng.integers(3))]
                sig = {"INS_Motion": "vx_mps", "SBW_Feedback": "sbw_status", "DRIVER_Input": "delta_d_rad"}[name]
                raw = {s: round(v / self.foreign.spec(name).signals[s].scale) for s, v in vehicle_values[name].items()}
                raw[sig] = {"vx_mps": 4001, "sbw_status": 5, "delta_d_rad": -8001}[sig]
                msg = can.Message(arbitration_id=self.foreign.spec(name).frame_id, is_extended_id=False,
                                  data=assemble(name, raw, int(rng.integers(16))))
                out.append(msg)
            elif kind == 4:  # the controller's own IDs from another sender
                name = ("REACHSTEER_Command", "REACHSTEER_Status", "REACHSTEER_Authority")[int(rng.integers(3))]
                values = {"REACHSTEER_Command": {"delta_f_cmd_rad": 0.7, "cmd_active": 1, "gamma": 1.0},
                          "REACHSTEER_Status": {"mode": 2, "shield_active": 0, "fault_bits": 0, "compute_time_s": 0.0,
                                                "overrun_count": 0},
                          "REACHSTEER_Authority": {"v_h": 0.0, "q_h_driver": 0.0, "caa": 0.0, "cai": 0.0}}[name]
                out.append(self.foreign.encode(name, values))
            else:  # a spoof: E2E-valid, the sender's next counter, a wild but in-range value
                name = ("INS_Motion", "SBW_Feedback", "DRIVER_Input", "INS_Pose")[int(rng.integers(4))]
                wild = dict(vehicle_values[name])
                key = {"INS_Motion": "vx_mps", "SBW_Feedback": "delta_f_actual_rad", "DRIVER_Input": "delta_d_rad",
                       "INS_Pose": "x_m"}[name]
                wild[key] = {"vx_mps": 2.0, "delta_f_actual_rad": -0.7, "delta_d_rad": 0.75, "x_m": 0.0}[key]
                out.append(self.foreign.encode(name, wild, counter=next_counter(name)))
        self.sent += len(out)
        return out


def _fuzz(models, seed: int) -> dict:  # noqa: F811
    rng = np.random.default_rng(seed)
    r = Rig(models, config(loop={"max_frames_per_tick": 512}))
    reader = CanCodec()  # independent E2E check of what the controller sends
    q = reader.spec("REACHSTEER_Command").signals["delta_f_cmd_rad"].scale
    env = r.ctl.safety.envelope
    attacker = Attacker(rng)
    nets_policy = r.ctl.inference.policy
    # the policy's output is untrusted: now and then it asks for the end stop
    r.ctl.inference.policy = lambda *a: float(rng.choice([0.8, -0.8])) if rng.random() < 0.3 else nets_policy(*a)
    counters: dict[int, int] = {}
    vx_history: list[float] = []
    driver_history: list[float] = []
    prev_raw: int | None = None
    faults: list[dict] = []
    fault: dict | None = None
    stats: dict = {"ticks": 0, "controller_frames": 0, "active_ticks": 0, "modes": {}, "faults_on_active": 0}
    t_drive = 0.0
    mode, fault_in_window = "quiet", False
    try:
        for k in range(TICKS):
            t_drive += PERIOD_S
            v = r.vehicle.values
            # the car: speed 9..15 m/s (|a| <= 1.3 m/s^2), the driver steering +-0.25 rad at 0.8 rad/s at most
            v["INS_Motion"]["vx_mps"] = round(12.0 + 3.0 * math.sin(0.43 * t_drive), 2)
            v["DRIVER_Input"]["delta_d_rad"] = round(0.25 * math.sin(3.1 * t_drive), 4)
            v["INS_Pose"]["x_m"] = round(120.5 + 0.0 * t_drive, 2)
            vx_history.append(v["INS_Motion"]["vx_mps"])
            driver_history.append(v["DRIVER_Input"]["delta_d_rad"])
            last = r.ctl.last_output
            if last is not None and last.active:  # the steer-by-wire follows an active command
                v["SBW_Feedback"]["delta_f_actual_rad"] = round(last.command_angle_rad, 4)
            else:
                v["SBW_Feedback"]["delta_f_actual_rad"] = v["DRIVER_Input"]["delta_d_rad"]
            # inject an input fault now and then (one at a time), lift it after a while
            in_window = k % WINDOW
            if (fault is None and mode in ("quiet", "noise") and not fault_in_window and 30 < in_window < WINDOW - 90
                    and (last is not None and last.active or in_window > 60)):
                fault_in_window = True
                kind = ("outage", "corrupt", "counter_storm", "sbw_fault")[int(rng.integers(4))]
                name = "SBW_Feedback" if kind == "sbw_fault" else REQUIRED_INPUTS[int(rng.integers(len(REQUIRED_INPUTS)))]
                fault = {"kind": kind, "name": name, "start": k, "ticks": int(rng.integers(15, 60)), "inactive_at": None,
                         "deadline": {"outage": _deadline_ticks(r.reader, name), "corrupt": _deadline_ticks(r.reader, name),
                                      "counter_storm": 3 * r.vehicle.every[name] + 1, "sbw_fault": 1}[kind]}
                stats["faults_on_active"] += bool(last is not None and last.active)
                if kind == "outage" or kind == "corrupt":
                    r.vehicle.silent = {name}
                elif kind == "sbw_fault":
                    v["SBW_Feedback"]["sbw_status"] = 3
            extra: list[can.Message] = []
            if fault is not None and k - fault["start"] < fault["ticks"] and k % r.vehicle.every[fault["name"]] == 0:
                if fault["kind"] == "corrupt":
                    good = r.vehicle.frame(fault["name"])
                    data = bytearray(good.data)
                    data[5] ^= 0x21
                    extra.append(can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=data))
                elif fault["kind"] == "counter_storm":
                    # the sender repeats its last counter (stuck)
                    extra.append(r.vehicle.codec.encode(fault["name"], v[fault["name"]],
                                                        counter=(r.vehicle.codec._tx_counter[fault["name"]] - 1) % 16))
                    r.vehicle.silent = {fault["name"]}
            if k % WINDOW == 0:
                mode = ("quiet", "noise", "quiet", "noise", "e2e", "conflict", "mixed")[int(rng.integers(7))] if k else "quiet"
                stats["modes"][mode] = stats["modes"].get(mode, 0) + 1
                fault_in_window = False
            extra += attacker.frames(v, lambda n: e2e.next_counter((r.vehicle.codec._tx_counter[n] - 1) % 16), mode)
            sent_before = len(r.sent)
            out = r.tick(extra=extra)  # must not raise
            stats["ticks"] += 1
            new = r.sent[sent_before:]
            stats["controller_frames"] += len(new)
            assert [m.arbitration_id for m in new] == [0x0A0, 0x300, 0x301], new  # only its own IDs, every tick
            for m in new:
                decoded = reader.decode(m)  # CRC and ranges, independent codec
                assert not m.is_extended_id and m.dlc == 8
                if m.arbitration_id in counters:
                    assert decoded.counter == e2e.next_counter(counters[m.arbitration_id]), "alive counter"
                counters[m.arbitration_id] = decoded.counter
            raw = reader.unpack(new[0]).raw
            if raw["cmd_active"]:
                stats["active_ticks"] += 1
                window = vx_history[-(TIMEOUT_CYCLES + 2):]  # speeds the car had within the input timeout
                drivers = driver_history[-(TIMEOUT_CYCLES + 2):]  # and the driver's angles
                # the machine-share envelope (docs/shared_control.md), one-sided: the lateral bound, widened
                # on the driver's side only to his angle (capped at max_angle) and, on the way back, to
                # last -/+ one rate step on the side of the last command
                lateral = max(env.angle_bound_rad(x) for x in window)
                m = env.limits.max_angle_rad
                back = [prev_raw * q] if prev_raw is not None else []
                hi = max(lateral, min(max(drivers), m), *(b - env.max_step_rad for b in back))
                lo = min(-lateral, max(min(drivers), -m), *(b + env.max_step_rad for b in back))
                cmd = raw["delta_f_cmd_rad"] * q
                assert lo - 1e-12 <= cmd <= hi + 1e-12, (k, raw, window, drivers)
                if prev_raw is not None:
                    assert abs(raw["delta_f_cmd_rad"] - prev_raw) <= 80, (k, raw, prev_raw)
                prev_raw = raw["delta_f_cmd_rad"]
            else:
                prev_raw = None
            if fault is not None:
                elapsed = k - fault["start"]
                if fault["inactive_at"] is None and not raw["cmd_active"]:
                    fault["inactive_at"] = elapsed
                if fault["inactive_at"] is None:
                    assert elapsed < fault["deadline"], (fault, k)
                if elapsed + 1 >= fault["ticks"] and elapsed >= fault["deadline"]:
                    r.vehicle.silent = set()
                    v["SBW_Feedback"]["sbw_status"] = 1
                    faults.append(fault)
                    fault = None
            del out
    finally:
        r.close()
    lat = [f["inactive_at"] for f in faults]
    worst: dict[str, tuple[int, int]] = {}
    for f in faults:
        key = f"{f['kind']}:{f['name']}"
        if key not in worst or f["inactive_at"] > worst[key][0]:
            worst[key] = (f["inactive_at"], f["deadline"])
    return stats | {"hostile_frames": attacker.sent, "frames_received": r.ctl.frames_drained, "faults": len(faults),
                    "worst_latency_by_fault_ticks": {k: f"{a} (limit {d})" for k, (a, d) in sorted(worst.items())},
                    "by_kind": {kd: sum(f["kind"] == kd for f in faults) for kd in ("outage", "corrupt", "counter_storm", "sbw_fault")},
                    "worst_latency_ticks": max(lat) if lat else None,
                    "worst_margin_ticks": min(f["deadline"] - f["inactive_at"] for f in faults) if faults else None,
                    "tx_conflicts": r.ctl.monitor.tx_conflict_count}


@pytest.mark.parametrize("seed", [1, 2])
def test_the_service_survives_a_hostile_bus(models, seed: int) -> None:  # noqa: F811
    figures = _fuzz(models, seed)
    print(f"\nfuzz seed {seed}: {figures}")
    assert figures["ticks"] == TICKS and figures["hostile_frames"] > 5_000
    assert figures["faults"] >= 4 and figures["faults_on_active"] >= 2
    assert figures["active_ticks"] > 300  # it did command, under attack
    assert figures["tx_conflicts"] > 0
