"""Controller tick latency and real-time behaviour, each beside the bare ONNX inference time.

Networks: random tanh MLPs of a realistic size (2 x 256 hidden), V_h [1, 8], Q_h [1, 10] and
[grid+1, 10], policy [1, 15]; with --models DIR the networks of that folder instead (the shipped
models/: V_h, Q_h and the SAC policy, whose inference then runs every tick; a random policy
where the folder has none). The scenario keeps the controller ACTIVE with the CARS shield
evaluating its grid every tick: the most expensive tick.

1. Free-running: >= 100,000 ticks of `Controller.step()` (receive-drain -> update -> send on
   python-can's in-process virtual bus) back to back; the vehicle's frames for the next tick
   are encoded and queued outside the timed region. In the same run, interleaved in blocks:
   the bare inference of the three networks (one row each) and of exactly the network calls an
   ACTIVE tick makes (V_h, Q_h(x, u_d), policy, shield grid).
2. Soak: `Controller.run()` at 100 Hz on CLOCK_MONOTONIC for --soak-s seconds (the vehicle's
   frames are queued in the slack after each tick): tick start jitter against the absolute
   deadline, period, compute time, overruns.

    PYTHONPATH=$PWD python benchmarks/bench_controller.py [--ticks 100000] [--soak-s 60] [--rt] [--models models]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import can
import numpy as np
import onnx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.config import parse_config  # noqa: E402
from controller.geometry import POLICY_FEATURES, QH_FEATURES, VH_FEATURES  # noqa: E402
from controller.loop import Controller, MonotonicClock  # noqa: E402
from controller.manifest import MANIFEST_NAME, load_manifest  # noqa: E402
from controller.models import Inference, load_models  # noqa: E402
from controller.rt import RealtimeConfig, apply_realtime, freeze_gc  # noqa: E402
from controller.safety import Mode  # noqa: E402
from tests.controller import onnx_models as om  # noqa: E402
from tests.controller.vehicle import FakeClock, Vehicle  # noqa: E402

BLOCK = 1000  # ticks per block; blocks of ticks and of bare inference alternate


def _pct(samples_s: np.ndarray) -> dict[str, float]:
    us = samples_s * 1e6
    return {
        "n": int(us.size),
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "p99.9_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
    }


def _models(directory: Path, hidden: tuple[int, ...], source: Path | None = None):
    """Random networks, or those of `source` (its manifest's files; a random policy where it has none)."""
    if source is None:
        nets = (om.mlp(len(VH_FEATURES), hidden, seed=1, features=VH_FEATURES),
                om.mlp(len(QH_FEATURES), hidden, seed=2, features=QH_FEATURES))  # fmt: skip
        policy = None
    else:
        manifest = load_manifest(source / MANIFEST_NAME)
        nets = (onnx.load(source / manifest.vh.file), onnx.load(source / manifest.qh.file))
        policy = onnx.load(source / manifest.policy.file) if manifest.policy is not None else None
    om.write_models(directory, *nets, policy or om.mlp(len(POLICY_FEATURES), hidden, seed=3, features=POLICY_FEATURES))
    return load_models(directory, require_policy=True)


def _config(channel: str, shield_q_margin: float):
    # recovery of 10 ticks: the benchmark should reach ACTIVE quickly; a margin far below any
    # Q_h the random nets produce keeps the shield replacing (and shaping) every tick.
    return parse_config({
        "bus": {"interface": "virtual", "channel": channel},
        "safety": {"modes": {"recovery_ticks": 10}, "shield": {"q_margin": shield_q_margin}},
        # always intervening on the random nets: the paper-scale offset, V_h alone decides
        "authority": {"vh_activation": -15.0, "c_caa": 15.0, "qh_driver_engage": float("-inf")},
    })


class DirectBus(can.BusABC):
    """Two ends of an in-process link that hand over the Message objects themselves: unlike
    python-can's virtual bus (a deepcopy and a locked queue per frame) it costs next to
    nothing, so a tick on it is the controller's own cost."""

    def __init__(self, inbox: deque, outbox: deque) -> None:
        self._inbox, self._outbox = inbox, outbox
        super().__init__(channel="direct")

    @classmethod
    def pair(cls) -> tuple["DirectBus", "DirectBus"]:
        a, b = deque(), deque()
        return cls(a, b), cls(b, a)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._outbox.append(msg)

    def _recv_internal(self, timeout: float | None):
        return (self._inbox.popleft() if self._inbox else None), False


class _Setup:
    def __init__(self, models, channel: str, clock, bus_kind: str = "virtual") -> None:
        self.cfg = _config(channel, -1e6)
        if bus_kind == "direct":
            self.bus, self.car = DirectBus.pair()
        else:
            self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
            self.car = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.ctl = Controller(self.cfg, models, self.bus, clock=clock)
        self.vehicle = Vehicle(period_s=self.cfg.loop.period_s)
        self.k = 0
        rng = np.random.default_rng(0)
        self._driver = rng.uniform(-0.05, 0.05, size=4096)

    def queue_inputs(self) -> None:
        """The vehicle's frames due at the next tick, with a varying driver angle."""
        self.vehicle.values["DRIVER_Input"]["delta_d_rad"] = float(self._driver[self.k % self._driver.size])
        for m in self.vehicle.frames(self.k):
            self.car.send(m)
        while self.car.recv(timeout=0) is not None:  # what the controller sent
            pass
        self.k += 1

    def close(self) -> None:
        self.bus.shutdown()
        self.car.shutdown()


def _bare(inf: Inference, n: int, tick_calls: bool, grid: np.ndarray, state: np.ndarray) -> np.ndarray:
    out = np.empty(n)
    pc = time.perf_counter_ns
    for i in range(n):
        inf.set_state(state, 100.0)  # a new tick: the Q_h grid is evaluated whole (Inference keeps it per state)
        t = pc()
        inf.vh()
        inf.qh(0.01)
        inf.policy(-5.0, 0.4, 0.6, 0.3, 0.01, 100.0, 0.0)
        if tick_calls:
            inf.qh_grid(grid)
        out[i] = pc() - t
    return out * 1e-9


def free_running(models, ticks: int, bus_kind: str) -> dict:
    clock = FakeClock()
    s = _Setup(models, f"bench-free-{bus_kind}", clock, bus_kind)
    ctl, period = s.ctl, s.cfg.loop.period_s
    for m in s.vehicle.warm_up():
        s.car.send(m)
    for _ in range(50):
        s.queue_inputs()
        clock.t_s += period
        ctl.step()
    assert ctl.last_output is not None and ctl.last_output.mode is Mode.ACTIVE, ctl.last_output
    inf = ctl.inference
    grid = np.linspace(-0.3, 0.3, inf.grid_rows)
    freeze_gc()
    tick = np.empty(ticks)
    bare3, bare_tick = [], []
    pc = time.perf_counter_ns
    modes = np.zeros(4, dtype=np.int64)
    shield_ticks = 0
    i = 0
    while i < ticks:
        n = min(BLOCK, ticks - i)
        for j in range(n):
            s.queue_inputs()
            clock.t_s += period
            t = pc()
            out = ctl.step()
            tick[i + j] = (pc() - t) * 1e-9
            modes[out.mode] += 1
            shield_ticks += bool(out.faults & out.faults.SHIELD_ACTIVE)
        state = ctl._state.copy()
        bare3.append(_bare(inf, n // 4, False, grid, state))
        bare_tick.append(_bare(inf, n // 4, True, grid, state))
        i += n
    s.close()
    b3, bt = np.concatenate(bare3), np.concatenate(bare_tick)
    res = {
        "bus": bus_kind,
        "tick": _pct(tick),
        "bare_three_networks_one_row": _pct(b3),
        "bare_network_calls_of_a_tick": _pct(bt),
        "ratio_p50_tick_to_bare_three": float(np.median(tick) / np.median(b3)),
        "ratio_p50_tick_to_bare_tick_calls": float(np.median(tick) / np.median(bt)),
        "modes": {m.name: int(modes[m]) for m in Mode},
        "shield_replaced_ticks": int(shield_ticks),
        "overruns": ctl.overruns,
        "send_errors": ctl.send_errors,
    }
    return res


def soak(models, seconds: float) -> dict:
    clock = MonotonicClock()
    s = _Setup(models, "bench-soak", clock)
    ctl, period = s.ctl, s.cfg.loop.period_s
    for m in s.vehicle.warm_up():
        s.car.send(m)
    n_max = int(seconds / period) + 10
    starts = np.zeros(n_max)
    deadlines = np.zeros(n_max)
    computes = np.zeros(n_max)
    count = [0]
    t_end = clock.now() + seconds
    inf = ctl.inference
    grid = np.linspace(-0.3, 0.3, inf.grid_rows)
    bare = []

    def slack() -> None:
        c = count[0]
        if c < n_max:
            starts[c] = ctl.last_start_s
            deadlines[c] = ctl.last_deadline_s
            computes[c] = ctl.last_compute_s
            count[0] = c + 1
        s.queue_inputs()
        if c % 20 == 10:  # bare inference in the same run, in the slack
            bare.append(_bare(inf, 5, True, grid, ctl._state.copy()))

    freeze_gc()
    ctl.run(should_stop=lambda: clock.now() >= t_end, on_slack=slack)
    s.close()
    n = count[0]
    st = starts[:n]
    lateness = st - deadlines[:n]  # start of each tick against its absolute deadline
    periods = np.diff(st)
    return {
        "seconds": float(st[-1] - st[0]),
        "ticks": int(n),
        "start_lateness": _pct(lateness),
        "period_us": {"mean": float(periods.mean() * 1e6), "std": float(periods.std() * 1e6),
                      "min": float(periods.min() * 1e6), "max": float(periods.max() * 1e6)},
        "compute": _pct(computes[:n]),
        "bare_network_calls_of_a_tick": _pct(np.concatenate(bare)),
        "overruns": ctl.overruns,
        "final_mode": ctl.last_output.mode.name if ctl.last_output else None,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=100_000, help="free-running ticks per bus (0: soak only)")
    p.add_argument("--soak-s", type=float, default=60.0)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256], help="random networks' hidden layers")
    p.add_argument("--models", type=Path, help="this folder's V_h, Q_h and policy instead of random networks")
    p.add_argument("--rt", action="store_true", help="SCHED_FIFO 80 + mlockall + the last CPU, as deployed")
    p.add_argument("--bus", choices=["virtual", "direct", "both"], default="both",
                   help="free-running on python-can's virtual bus, on a zero-copy in-process bus, or both")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args()
    realtime = []
    if args.rt:
        cfg = RealtimeConfig(sched_fifo_priority=80, mlockall=True, cpu_affinity=(max(os.sched_getaffinity(0)),))
        realtime = [o.__dict__ for o in apply_realtime(cfg)]
    with tempfile.TemporaryDirectory() as d:
        models = _models(Path(d), tuple(args.hidden), args.models)
        result = {
            "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform(),
                        "load_avg_1m_at_start": os.getloadavg()[0]},
            "command": " ".join(sys.argv),
            "networks": {"models": str(args.models), **models.hashes()} if args.models else {"hidden": args.hidden},
            "realtime": realtime,
        }
        for kind in (["virtual", "direct"] if args.bus == "both" else [args.bus]) if args.ticks > 0 else []:
            result[f"free_running_{kind}"] = free_running(models, args.ticks, kind)
        if args.soak_s > 0:
            result["soak"] = soak(models, args.soak_s)
        result["machine"]["load_avg_1m_at_end"] = os.getloadavg()[0]
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
