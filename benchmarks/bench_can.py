"""Per-frame cost of the CAN layer, beside cantools' own decode/encode measured in the same run.

    PYTHONPATH=$PWD python benchmarks/bench_can.py [--runs 7] [--iterations 20000]

Reports the median over runs of the mean time per call (microseconds). "tick" is one
100 Hz cycle's CAN work: the five 100 Hz inputs through the monitor, timeouts, and the
three controller frames encoded.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable

from controller.can import CanCodec, InputMonitor

NOMINAL = {
    "INS_Pose": {"x_m": 120.5, "y_m": -3.25},
    "INS_Motion": {"yaw_rad": 0.05, "vx_mps": 15.0, "vy_mps": 0.1, "yaw_rate_radps": 0.02},
    "DRIVER_Input": {"delta_d_rad": 0.01, "torque_d_nm": 150.0},
    "SBW_Feedback": {"delta_f_actual_rad": 0.01, "sbw_status": 1},
    "PERCEPTION_ObstacleShape": {
        "obstacle_yaw_rad": 0.0, "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "obstacle_valid": 1, "obstacle_id": 7,
    },
    "REACHSTEER_Command": {"delta_f_cmd_rad": -0.05, "cmd_active": 1, "gamma": 0.4},
    "REACHSTEER_Status": {"mode": 2, "shield_active": 0, "fault_bits": 0, "compute_time_s": 0.000412, "overrun_count": 0},
    "REACHSTEER_Authority": {"v_h": -3.5, "q_h_driver": -2.0, "caa": 0.31, "cai": 0.57},
}
TICK_INPUTS = ("INS_Pose", "INS_Motion", "DRIVER_Input", "SBW_Feedback", "PERCEPTION_ObstacleShape")
OUTPUTS = ("REACHSTEER_Command", "REACHSTEER_Status", "REACHSTEER_Authority")


def median_us(fn: Callable[[], object], runs: int, iterations: int) -> float:
    per_call = []
    for _ in range(runs):
        t0 = time.perf_counter_ns()
        for _ in range(iterations):
            fn()
        per_call.append((time.perf_counter_ns() - t0) / iterations / 1e3)
    return statistics.median(per_call)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--iterations", type=int, default=20_000)
    args = parser.parse_args()
    runs, n = args.runs, args.iterations

    codec = CanCodec()
    vehicle = CanCodec()
    frames = {name: vehicle.encode(name, NOMINAL[name]) for name in NOMINAL}
    rows: list[tuple[str, float, float]] = []
    for name in ("INS_Motion", "PERCEPTION_ObstacleShape"):
        msg, dbc = frames[name], codec.spec(name)._dbc
        data = bytes(msg.data)
        ours = median_us(lambda: codec.decode(msg), runs, n)
        base = median_us(lambda: dbc.decode(data, decode_choices=False), runs, n)
        rows.append((f"decode {name} (all checks)", ours, base))
    for name in ("REACHSTEER_Command", "REACHSTEER_Authority"):
        values, dbc = NOMINAL[name], codec.spec(name)._dbc
        ours = median_us(lambda: codec.encode(name, values), runs, n)
        cantools_values = dict(values, crc=0, counter=0)
        base = median_us(lambda: dbc.encode(cantools_values), runs, n)
        rows.append((f"encode {name} (+counter, CRC, Message)", ours, base))

    # one tick: each frame carries the next counter, so the monitor accepts all of them
    monitor = InputMonitor(codec)
    streams = {name: [vehicle.encode(name, NOMINAL[name]) for _ in range(16)] for name in TICK_INPUTS}
    state = {"i": 0, "t": 0.0}

    def tick() -> None:
        i = state["i"] = (state["i"] + 1) % 16
        t = state["t"] = state["t"] + 0.01
        for name in TICK_INPUTS:
            monitor.rx(streams[name][i], t)
        monitor.tick(t)
        for name in OUTPUTS:
            codec.encode(name, NOMINAL[name])

    raw_inputs = [(codec.spec(name)._dbc, bytes(streams[name][0].data)) for name in TICK_INPUTS]
    raw_outputs = [(codec.spec(name)._dbc, dict(NOMINAL[name], crc=0, counter=0)) for name in OUTPUTS]

    def bare_tick() -> None:
        for dbc, data in raw_inputs:
            dbc.decode(data, decode_choices=False)
        for dbc, values in raw_outputs:
            dbc.encode(values)

    tick_us = median_us(tick, runs, n // 4)
    base_tick = median_us(bare_tick, runs, n // 4)
    assert all(monitor.valid(name) for name in TICK_INPUTS)

    print(f"CAN layer, median of {runs} runs, microseconds per call")
    print(f"{'operation':52s} {'reachsteer':>10s} {'cantools':>10s} {'ratio':>6s}")
    for label, ours, base in rows:
        print(f"{label:52s} {ours:10.2f} {base:10.2f} {ours / base:6.2f}")
    print(f"{'tick: 5 inputs rx + tick() + 3 encodes':52s} {tick_us:10.2f} {base_tick:10.2f} {tick_us / base_tick:6.2f}")
    print("cantools column: bare cantools decode/encode of the same frames (no E2E, no checks)")


if __name__ == "__main__":
    main()
