"""The simulator's own step time at 100 Hz, and the controller's tick under the 5,000 frames/s
flood with the simulator on the same machine.

1. In process, --runs runs of --steps ticks each, on python-can's virtual bus: the simulator's
   `step()` (drain, axle, vehicle, driver, ECU frames through the fault injector), the same with
   the 5,000 frames/s flood sent from the step, and, as the same-run baseline, the bare physics
   of a tick (vehicle.step + driver.step with the geometric V_h).
2. Processes (root: a private network namespace, udp_multicast on its loopback; skipped
   otherwise): `reachsteer run` against `reachsteer sim` in real time (both on their own 100 Hz
   deadlines) for --seconds, once without and once with the flood. The controller uses
   realistic networks (random 2 x 256 tanh MLPs; the CARS shield replaces every ACTIVE tick: the
   most expensive tick) and, as deployed, SCHED_FIFO 80 + mlockall (--no-rt: the default scheduler). Its
   compute time per tick comes from its status frames (every tick's), its overruns from its own
   stop record.

    PYTHONPATH=$PWD python benchmarks/bench_vsim.py [--runs 5] [--steps 2000] [--seconds 20] [--no-rt]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.geometry import POLICY_FEATURES, QH_FEATURES, VH_FEATURES  # noqa: E402
from tools.vsim.config import parse_sim_config  # noqa: E402
from tools.vsim.sim import VehicleSimulator  # noqa: E402
from tools.vsim.trace import Trace  # noqa: E402
from training.sim import vehicle  # noqa: E402
from training.sim.driver import DriverModel  # noqa: E402
from training.sim.scenario import ScenarioBatch  # noqa: E402
from training.sim.vh_proxy import GeometricVh  # noqa: E402
from tests.controller import onnx_models as om  # noqa: E402
from tests.tools import scenarios as sc  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PERIOD_S = 0.01


def _pct_us(x: np.ndarray) -> dict[str, float]:
    us = np.asarray(x, dtype=np.float64) * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "p99.9_us": float(np.percentile(us, 99.9)), "max_us": float(us.max()), "n": int(us.size)}  # fmt: skip


def _median_of(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.median([r[k] for r in runs])) for k in runs[0]}


# -- 1. in process ------------------------------------------------------------------------------


def _sim_steps(steps: int, flood: bool, run: int) -> np.ndarray:
    raw: dict[str, Any] = {**sc.STEADY, "clock": "virtual", "duration_s": steps * PERIOD_S, "stop_on_collision": False,
                           "bus": {"interface": "virtual", "channel": f"bench-{run}-{flood}"}}  # fmt: skip
    if flood:
        raw["flood"] = {"rate_hz": 5000.0}
    with VehicleSimulator(parse_sim_config(raw)) as sim:
        trace = sim.run().trace
    return trace.step_time_s[10:]  # the first ticks compile and warm caches


def _physics_steps(steps: int) -> np.ndarray:
    cfg = parse_sim_config(sc.STEADY)
    scen = ScenarioBatch(cfg.scenario, 1)
    vp = cfg.vehicle_params()
    drv = DriverModel(cfg.driver, 1, PERIOD_S, GeometricVh(mu=cfg.scenario.mu), 0, (-5000.0, 3000.0))
    x = scen.initial_state()
    drv.reset(x, scen.v0_mps)
    perceived, cai = np.zeros(1, dtype=bool), np.array([cfg.cai])
    out = np.empty(steps)
    pc = time.perf_counter
    u = np.zeros((1, 2))
    for k in range(steps):
        t0 = pc()
        obstacle = scen.obstacle(k * PERIOD_S)
        ds = drv.step(x, obstacle, perceived, cai)
        u[0] = ds.u_d[0]
        x = vehicle.step(x, u, vp, PERIOD_S, mu=scen.mu)
        out[k] = pc() - t0
    return out[10:]


def in_process(runs: int, steps: int) -> dict[str, Any]:
    parts: dict[str, list[dict[str, float]]] = {"physics baseline": [], "sim step": [], "sim step + flood": []}
    _sim_steps(50, False, -1)  # JIT and import warm-up
    for r in range(runs):  # interleaved, so drifting machine load hits all three alike
        parts["physics baseline"].append(_pct_us(_physics_steps(steps)))
        parts["sim step"].append(_pct_us(_sim_steps(steps, False, r)))
        parts["sim step + flood"].append(_pct_us(_sim_steps(steps, True, r)))
    out = {k: _median_of(v) for k, v in parts.items()}
    base = out["physics baseline"]["p50_us"]
    for k in ("sim step", "sim step + flood"):
        out[k]["p50_vs_physics"] = out[k]["p50_us"] / base
    return out


# -- 2. processes -------------------------------------------------------------------------------


def _namespace_problem() -> str | None:
    if os.geteuid() != 0:
        return "needs root (unshare -n)"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs unshare and ip"
    try:
        import msgpack  # noqa: F401
    except ImportError:
        return "udp_multicast needs msgpack"
    return None


def _toml(d: dict[str, Any], prefix: str = "") -> str:
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append(f"\n[{prefix}{k}]\n" + _toml(v, f"{prefix}{k}."))
        else:
            lines.append(f"{k} = {json.dumps(v) if isinstance(v, (str, bool)) else repr(v)}")
    return "\n".join(lines) + "\n" + "".join(tables)


def _inside(work: Path, seconds: float, flood: bool, rt: bool) -> dict[str, Any]:
    """One controller + simulator run; called inside the namespace."""
    bus = {"interface": "udp_multicast", "channel": "239.74.163.2", "port": 43113}
    models = work / "models"
    controller = {
        "bus": bus, "models": {"dir": str(models)}, "loop": {"own_echo": True},
        "safety": {"modes": {"recovery_ticks": 10}, "shield": {"q_margin": -1e6}},
        # always intervening on the random nets: the paper-scale offset, V_h alone decides
        "authority": {"vh_activation": -15.0, "c_caa": 15.0, "qh_driver_engage": float("-inf")},
    }  # fmt: skip
    if rt:
        controller["realtime"] = {"sched_fifo_priority": 80, "mlockall": True}  # as deploy/controller.toml
    tag = "flood" if flood else "baseline"
    sim: dict[str, Any] = {**sc.STEADY, "clock": "realtime", "duration_s": seconds, "stop_on_collision": False,
                           "wait_for_controller_s": 30.0, "bus": bus, "trace_path": str(work / f"{tag}.npz")}  # fmt: skip
    sim["scenario"] = {**sim["scenario"], "pre_event_s": 30.0}
    if flood:
        sim["flood"] = {"rate_hz": 5000.0}
    (work / "c.toml").write_text(_toml(controller))
    (work / "s.toml").write_text(_toml(sim))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ctl = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--config", str(work / "c.toml")],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, text=True)  # fmt: skip
    out = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--config", str(work / "s.toml"), "--quiet"],
                         capture_output=True, env=env, text=True, timeout=seconds + 120)  # fmt: skip
    ctl.terminate()
    log, _ = ctl.communicate(timeout=30)
    stop = [json.loads(line) for line in log.splitlines() if '"event": "stop"' in line][-1]
    summary = json.loads(out.stdout)
    trace = Trace.load(work / f"{tag}.npz")
    seen = trace.ctrl_compute_time_s[np.isfinite(trace.ctrl_compute_time_s)]
    seen = seen[len(seen) // 20 :]  # after start-up
    return {
        "controller_compute": _pct_us(seen),
        "controller_ticks": stop["ticks"],
        "controller_overruns": stop["overruns"],
        "controller_frames_received": stop["frames_received"],
        "active_share": summary["controller"]["mode_share"]["ACTIVE"],
        "flood_frames": summary["flood"]["frames_sent"] if flood else 0,
        "sim_step": summary["timing"]["step_time"],
        "sim_late_ticks": summary["timing"]["late_ticks"],
    }


def processes(seconds: float, rt: bool) -> dict[str, Any]:
    problem = _namespace_problem()
    if problem is not None:
        return {"skipped": problem}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        hidden = (256, 256)
        om.write_models(work / "models", om.mlp(len(VH_FEATURES), hidden, seed=1, features=VH_FEATURES),
                        om.mlp(len(QH_FEATURES), hidden, seed=2, features=QH_FEATURES),
                        om.mlp(len(POLICY_FEATURES), hidden, seed=3, features=POLICY_FEATURES))  # fmt: skip
        args = [sys.executable, __file__, "--inside", str(work), "--seconds", str(seconds)] + ([] if rt else ["--no-rt"])
        setup = "ip link set lo up && ip link set lo multicast on && ip route add 239.0.0.0/8 dev lo && exec \"$@\""
        proc = subprocess.run(["unshare", "-n", "sh", "-c", setup, "sh", *args], capture_output=True, text=True,
                              env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=4 * seconds + 300)  # fmt: skip
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr)
        return json.loads(proc.stdout)


def _print(results: dict[str, Any]) -> None:
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    print("\n1. simulator step at 100 Hz, in process (medians over runs), microseconds")
    for name, r in results["in_process"].items():
        ratio = f"  {r['p50_vs_physics']:.2f}x the physics" if "p50_vs_physics" in r else ""
        print(f"   {name:18s} p50 {r['p50_us']:8.1f}  p99 {r['p99_us']:8.1f}  max {r['max_us']:9.1f}{ratio}")
    p = results["processes"]
    print("\n2. reachsteer run vs reachsteer sim, real time, udp_multicast in a network namespace")
    if "skipped" in p:
        print(f"   skipped: {p['skipped']}")
        return
    for name, r in p.items():
        c = r["controller_compute"]
        print(f"   {name:9s} controller compute p50 {c['p50_us']:7.1f} us  p99 {c['p99_us']:7.1f}  p99.9 {c['p99.9_us']:7.1f}"
              f"  max {c['max_us']:7.1f}; overruns {r['controller_overruns']} / {r['controller_ticks']} ticks;"
              f" frames received {r['controller_frames_received']} (flood {r['flood_frames']});"
              f" ACTIVE {r['active_share']:.0%}; sim step median {r['sim_step']['median_us']:.0f} us,"
              f" late ticks {r['sim_late_ticks']}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--no-rt", action="store_true", help="controller on the default scheduler")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--inside", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.inside is not None:
        out = {name: _inside(args.inside, args.seconds, flood, not args.no_rt)
               for name, flood in (("baseline", False), ("flood", True))}  # fmt: skip
        print(json.dumps(out))
        return
    results = {"in_process": in_process(args.runs, args.steps), "processes": processes(args.seconds, not args.no_rt),
               "rt": not args.no_rt}  # fmt: skip
    _print(results)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
