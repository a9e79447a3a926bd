"""Simulation speed: steps per second beside a numpy baseline timed in the same run.

    PYTHONPATH=. python benchmarks/bench_sim.py [--section vehicle] [--repeats 7] [--json out.json]

Each figure is the median of several repeats, pinned to one core where the OS allows; rates
use CPU time (wall time is printed too). The baseline is one np.sin over an array as long as
the batch, so `ratio` (model time / baseline time) carries over between machines better than
the absolute rate. Add a section by writing a function that returns Rows (see `row`) and
registering it in SECTIONS.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from controller.geometry import vh_features
from training.sim.driver import DriverModel, DriverParams, Obstacle
from training.sim.vehicle import VehicleParams, step
from training.sim.vh_proxy import GeometricVh

DT_S = 0.01
BATCHES = (1, 100, 10_000)


@dataclass(frozen=True)
class Row:
    section: str
    case: str
    batch: int
    call_us: float  # median wall time of one call
    cpu_us: float  # median CPU time of one call: what the process ran, not its waits for the core
    steps_per_s: float  # batch / cpu_us
    baseline_us: float  # median CPU time of np.sin over `batch` elements, same run
    ratio: float  # cpu_us / baseline_us


@dataclass(frozen=True)
class Timing:
    wall_s: float
    cpu_s: float


def median_call(fn: Callable[[], object], repeats: int, repeat_time_s: float = 0.2) -> Timing:
    """Medians over `repeats` of the mean call time (wall and CPU) in loops of ~repeat_time_s.

    CPU time (time.process_time) leaves out the time the process waited for its core, so on a
    shared, busy machine it is the better estimate of what one core does.
    """
    fn()  # warm-up: JIT compilation, caches
    n = 1
    while True:
        t0 = time.process_time()
        for _ in range(n):
            fn()
        elapsed = time.process_time() - t0
        if elapsed >= repeat_time_s / 10:
            break
        n *= 2
    loops = max(1, round(n * repeat_time_s / elapsed))
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(loops):
            fn()
        wall.append((time.perf_counter() - w0) / loops)
        cpu.append((time.process_time() - c0) / loops)
    return Timing(statistics.median(wall), statistics.median(cpu))


def baseline(batch: int, repeats: int) -> Timing:
    a = np.linspace(0.0, 1.0, batch)
    return median_call(lambda: np.sin(a), repeats)


def random_states(batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Driving states and inputs spread over the scenarios' range, including the friction limit."""
    rng = np.random.default_rng(seed)
    x = np.column_stack(
        [
            rng.uniform(-50, 50, batch),
            rng.uniform(-5, 5, batch),
            rng.uniform(-0.5, 0.5, batch),
            rng.uniform(0.0, 15.0, batch),
            rng.normal(0.0, 0.3, batch),
            rng.normal(0.0, 0.3, batch),
        ]
    )
    u = np.column_stack([rng.uniform(-0.3, 0.3, batch), rng.uniform(-8000.0, 3000.0, batch)])
    mu = rng.uniform(0.75, 0.9, batch)
    return x, u, mu


def row(section: str, case: str, batch: int, call: Timing, base: Timing) -> Row:
    return Row(section, case, batch, call.wall_s * 1e6, call.cpu_s * 1e6, batch / call.cpu_s, base.cpu_s * 1e6,
               call.cpu_s / base.cpu_s)


def vehicle_section(repeats: int) -> list[Row]:
    params = VehicleParams()
    rows = []
    for batch in BATCHES:
        x, u, mu = random_states(batch)
        if batch == 1:  # the virtual-CAN simulator's call: one vehicle, unbatched arrays
            x, u, mu = x[0], u[0], float(mu[0])
        call = median_call(lambda: step(x, u, params, DT_S, mu), repeats)
        base = baseline(batch, repeats)
        rows.append(row("vehicle", "step dt=10ms", batch, call, base))
    return rows


def driver_section(repeats: int) -> list[Row]:
    """Closed loop: one driver-model step (with the geometric V_h proxy) plus one vehicle step,
    for cars spread around the 8x5 m obstacle, all of them reacting to it; and the proxy alone."""
    params = VehicleParams()
    limits = (-params.max_brake_torque_nm, params.max_drive_torque_nm)
    rows = []
    for batch in BATCHES:
        x, _, mu = random_states(batch)
        proxy = GeometricVh(mu=mu)
        driver = DriverModel(DriverParams(), batch, DT_S, proxy, np.arange(batch), limits)
        driver.reset(x, 12.5)
        obstacle = Obstacle(np.tile([35.5, 0.0], (batch, 1)), np.zeros(batch), np.full(batch, 8.0), np.full(batch, 5.0))
        perceived, cai = np.ones(batch, dtype=bool), np.full(batch, 0.6)

        def closed_loop() -> np.ndarray:
            return step(x, driver.step(x, obstacle, perceived, cai).u_d, params, DT_S, mu)

        features = vh_features(x, obstacle.xy_m, obstacle.yaw_rad, obstacle.a_m, obstacle.b_m, obstacle_vx_mps=0.0,
                               friction_mu=mu)
        base = baseline(batch, repeats)
        for case, fn in (("driver+vehicle", closed_loop), ("V_h proxy", lambda: proxy(features))):
            rows.append(row("driver", case, batch, median_call(fn, repeats), base))
    return rows


SECTIONS: dict[str, Callable[[int], list[Row]]] = {
    "vehicle": vehicle_section,
    "driver": driver_section,
}


def pin_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        core = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {core})
        return f"pinned to core {core}"
    return "not pinned (no sched_setaffinity)"


def load_average() -> str:
    """1-minute load average where the OS reports it: timings on a busy machine run slow."""
    try:
        return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    except OSError:
        return "load average unknown"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", choices=sorted(SECTIONS), action="append", help="default: all")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    pinned = pin_one_core()
    print(f"{platform.processor() or platform.machine()}, numpy {np.__version__}, {pinned}, {args.repeats} repeats (medians)")
    print(f"start: {load_average()}")
    print(f"{'section':<9} {'case':<14} {'batch':>7} {'wall_us':>10} {'cpu_us':>10} {'steps/s':>10} {'np.sin_us':>10} {'ratio':>7}")
    rows: list[Row] = []
    for name in args.section or list(SECTIONS):
        for r in SECTIONS[name](args.repeats):
            rows.append(r)
            print(
                f"{r.section:<9} {r.case:<14} {r.batch:>7} {r.call_us:>10.2f} {r.cpu_us:>10.2f} {r.steps_per_s:>10.3g}"
                f" {r.baseline_us:>10.3f} {r.ratio:>7.1f}"
            )
    print(f"end: {load_average()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([asdict(r) for r in rows], f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
