"""Runs one HIL plan inside the private network namespace it was started in
(`unshare -n python -m tests.tools.hil_netns PLAN.json`): sets up the namespace's own bus
(vcan0, or multicast on its loopback), starts a host-stall witness on each CPU
(stall_watch.py), then `reachsteer run` and `reachsteer sim` as separate processes, optionally
stops and restarts the controller or freezes the whole rig mid-run, and writes what happened to
PLAN's out_dir/result.json. Nothing leaves the namespace: it has no interface but its own lo
(and the vcan0 it creates).

Once the simulator has seen the controller it runs at SCHED_FIFO `SIM_PRIORITY` (below the
controller's 80), as the car's own ECUs would: other work on these shared cores then cannot
delay the car's frames, which the controller would rightly call timed out.

Plan keys: transport ("udp_multicast" | "vcan"), controller_config, sim_config (paths),
out_dir, timeout_s, restart (null or {"stop_after_s", "down_s"}: wall seconds after the
simulator saw the controller, and how long the controller stays down), freeze (null or
{"after_s", "for_s"}: SIGSTOP controller, simulator and witnesses together for for_s, as a host
stall stops the whole machine; the test of the stall logic uses it).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
SIM_PRIORITY = 70


def setup_network(transport: str) -> None:
    steps = {
        "udp_multicast": [["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                          ["ip", "route", "add", "239.0.0.0/8", "dev", "lo"]],
        "vcan": [["ip", "link", "set", "lo", "up"], ["ip", "link", "add", "dev", "vcan0", "type", "vcan"],
                 ["ip", "link", "set", "up", "vcan0"]],
    }[transport]  # fmt: skip
    for cmd in steps:
        subprocess.run(cmd, check=True, capture_output=True, text=True)


def _start(args: list[str], out: Path, name: str, module: str = "tools.cli") -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=(out / f"{name}.out").open("wb"), stderr=(out / f"{name}.err").open("wb"), env=env, cwd=REPO,
    )  # fmt: skip


def _wait_for_line(path: Path, text: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.02)
    return False


def _terminate(p: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        return p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait()


def main(plan_path: str) -> int:
    plan: dict[str, Any] = json.loads(Path(plan_path).read_text())
    out = Path(plan["out_dir"])
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"controllers": []}
    setup_network(plan["transport"])
    cpus = sorted(os.sched_getaffinity(0))
    witnesses = [_start([str(c), str(out / f"stalls{c}.json")], out, f"witness{c}", "tests.tools.stall_watch")
                 for c in cpus]  # fmt: skip
    run_args = ["run", "--config", plan["controller_config"]]
    controllers = [_start(run_args, out, "controller0")]
    sim = _start(["sim", "--config", plan["sim_config"], "--quiet"], out, "sim")
    restart, freeze = plan.get("restart"), plan.get("freeze")
    try:
        result["controller_seen"] = _wait_for_line(out / "sim.err", "controller_seen", plan["timeout_s"])
        try:
            os.sched_setscheduler(sim.pid, os.SCHED_FIFO, os.sched_param(SIM_PRIORITY))
            result["sim_priority"] = SIM_PRIORITY
        except (PermissionError, ProcessLookupError) as e:
            result["sim_priority"] = str(e)
        if freeze is not None:
            time.sleep(freeze["after_s"])
            frozen = [*witnesses, *controllers, sim]  # the witnesses stop first and resume last
            for p in frozen:
                p.send_signal(signal.SIGSTOP)
            result["frozen_at"] = time.monotonic()
            time.sleep(freeze["for_s"])
            for p in reversed(frozen):
                p.send_signal(signal.SIGCONT)
        if restart is not None:
            time.sleep(restart["stop_after_s"])
            result["controllers"].append({"rc": _terminate(controllers[0]), "stopped_at": time.monotonic()})
            time.sleep(restart["down_s"])
            controllers.append(_start(run_args, out, "controller1"))
        result["sim_rc"] = sim.wait(plan["timeout_s"])
    except subprocess.TimeoutExpired:
        result["sim_rc"] = "timeout"
        _terminate(sim)
    finally:
        result["controllers"].append({"rc": _terminate(controllers[-1])})
        for w in witnesses:
            _terminate(w)
    result["witnesses"] = [json.loads((out / f"stalls{c}.json").read_text()) for c in cpus
                           if (out / f"stalls{c}.json").exists()]  # fmt: skip
    (out / "result.json").write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
