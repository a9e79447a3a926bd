"""Simulation speed: steps per second beside a numpy baseline timed in the same run.

    PYTHONPATH=. python benchmarks/bench_sim.py [--section vehicle] [--repeats 7] [--json out.json]

Each figure is the median of several repeats, pinned to one core where the OS allows. The
baseline is one np.sin over an array as long as the batch, so `ratio` (model time / baseline
time) carries over between machines better than the absolute rate. Add a section by writing
a function that returns Rows and registering it in SECTIONS.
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

from reachsteer.training.sim.vehicle import VehicleParams, step

DT_S = 0.01
BATCHES = (1, 100, 10_000)


@dataclass(frozen=True)
class Row:
    section: str
    case: str
    batch: int
    call_us: float  # median wall time of one call
    steps_per_s: float  # batch / call time
    baseline_us: float  # median time of np.sin over `batch` elements, same run
    ratio: float  # call_us / baseline_us


def median_call_s(fn: Callable[[], object], repeats: int, repeat_time_s: float = 0.2) -> float:
    """Median over `repeats` of the mean call time in loops of about repeat_time_s each."""
    fn()  # warm-up: JIT compilation, caches
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        elapsed = time.perf_counter() - t0
        if elapsed >= repeat_time_s / 10:
            break
        n *= 2
    loops = max(1, round(n * repeat_time_s / elapsed))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(loops):
            fn()
        samples.append((time.perf_counter() - t0) / loops)
    return statistics.median(samples)


def baseline_s(batch: int, repeats: int) -> float:
    a = np.linspace(0.0, 1.0, batch)
    return median_call_s(lambda: np.sin(a), repeats)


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


def vehicle_section(repeats: int) -> list[Row]:
    params = VehicleParams()
    rows = []
    for batch in BATCHES:
        x, u, mu = random_states(batch)
        if batch == 1:  # the virtual-CAN simulator's call: one vehicle, unbatched arrays
            x, u, mu = x[0], u[0], float(mu[0])
        call = median_call_s(lambda: step(x, u, params, DT_S, mu), repeats)
        base = baseline_s(batch, repeats)
        rows.append(Row("vehicle", "step dt=10ms", batch, call * 1e6, batch / call, base * 1e6, call / base))
    return rows


SECTIONS: dict[str, Callable[[int], list[Row]]] = {
    "vehicle": vehicle_section,
}


def pin_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        core = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {core})
        return f"pinned to core {core}"
    return "not pinned (no sched_setaffinity)"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", choices=sorted(SECTIONS), action="append", help="default: all")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    pinned = pin_one_core()
    print(f"{platform.processor() or platform.machine()}, numpy {np.__version__}, {pinned}, {args.repeats} repeats (medians)")
    print(f"{'section':<9} {'case':<14} {'batch':>7} {'call_us':>10} {'steps/s':>12} {'np.sin_us':>10} {'ratio':>8}")
    rows: list[Row] = []
    for name in args.section or list(SECTIONS):
        for row in SECTIONS[name](args.repeats):
            rows.append(row)
            print(
                f"{row.section:<9} {row.case:<14} {row.batch:>7} {row.call_us:>10.2f} {row.steps_per_s:>12.3g}"
                f" {row.baseline_us:>10.3f} {row.ratio:>8.1f}"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump([asdict(r) for r in rows], f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
