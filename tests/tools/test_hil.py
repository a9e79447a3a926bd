"""Hardware-in-the-loop: the real `reachsteer run` process against the real `reachsteer sim`
process, each scenario in a private network namespace of its own (`unshare -n`), so nothing
reaches any interface outside it. Two transports: SocketCAN vcan0 where the kernel has vcan,
python-can's udp_multicast on the namespace's loopback otherwise. The simulator runs in
lock-step with the controller's 100 Hz loop; the same scenarios run in one process in
test_vsim.py. Without root, unshare or ip, or without the kernel's vcan, the tests skip with
the reason.

Timing is reported, not asserted: on shared CI cores a tick may start late even on SCHED_FIFO,
and the controller then rightly enters FAULT (DEADLINE_OVERRUN) and recovers. The checks
tolerate exactly that (`scenarios.late_tick_ticks`) and fail on any other fault or a wrong
command; REACHSTEER_HIL_STRICT_TIMING=1 (a bench rig) also fails on any overrun.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from controller.can import CanCodec
from controller.safety import FaultFlags, Mode
from tools.vsim.trace import Trace
from tests.tools import scenarios as sc

pytestmark = [pytest.mark.hil, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
CODEC = CanCodec()
GROUP = "239.74.163.2"  # administratively scoped; routed only to the namespace's own lo
INPUT_IDS = sorted(CODEC.spec(n).frame_id for n in CODEC.rx_names)


@functools.cache
def _namespace_problem() -> str | None:
    if os.geteuid() != 0:
        return "HIL needs root for a private network namespace (unshare -n)"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"HIL needs {tool!r} (util-linux / iproute2)"
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"cannot create a private network namespace: {probe.stderr.strip()}"
    return None


@functools.cache
def _transport_problem(transport: str) -> str | None:
    if transport == "vcan":
        probe = subprocess.run(["unshare", "-n", "ip", "link", "add", "dev", "vcan0", "type", "vcan"],
                               capture_output=True, text=True)  # fmt: skip
        if probe.returncode != 0:
            return f"the kernel has no vcan ({probe.stderr.strip() or probe.returncode}); udp_multicast runs instead"
        return None
    try:
        import msgpack  # noqa: F401  python-can's udp_multicast needs it
    except ImportError:
        return "udp_multicast needs msgpack (pip install msgpack)"
    return None


@pytest.fixture(params=["vcan", "udp_multicast"])
def transport(request: pytest.FixtureRequest) -> str:
    problem = _namespace_problem() or _transport_problem(request.param)
    if problem is not None:
        print(f"skipping HIL on {request.param}: {problem}")
        pytest.skip(problem)
    return request.param


def _bus(transport: str) -> dict[str, Any]:
    if transport == "vcan":
        return {"interface": "socketcan", "channel": "vcan0"}
    return {"interface": "udp_multicast", "channel": GROUP, "port": 43113}


def _toml(d: dict[str, Any], prefix: str = "") -> str:
    """Just enough TOML for these configs: scalars, arrays of scalars, tables, arrays of tables."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, (str, Path)):
            return json.dumps(str(v))
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(v)

    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append(f"\n[{prefix}{k}]\n" + _toml(v, f"{prefix}{k}."))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables += [f"\n[[{prefix}{k}]]\n" + _toml(x, f"{prefix}{k}.") for x in v]
        else:
            lines.append(f"{k} = {value(v)}")
    return "\n".join(lines) + "\n" + "".join(tables)


def run_hil(tmp_path: Path, transport: str, sim_raw: dict[str, Any], models_dir: Path, *,
            controller_extra: dict[str, Any] | None = None, restart: dict[str, float] | None = None,
            timeout_s: float = 60.0) -> dict[str, Any]:  # fmt: skip
    out = tmp_path / "out"
    # as deployed (deploy/controller.toml): SCHED_FIFO 80 and mlockall, so other processes on these 2 cores cannot delay a tick
    controller_cfg = {**sc.controller_raw(models_dir, _bus(transport)), "realtime": {"sched_fifo_priority": 80, "mlockall": True},
                      **(controller_extra or {})}  # fmt: skip
    if transport == "udp_multicast":  # the interface hears its own frames (and filters only in software)
        controller_cfg["loop"] = {"own_echo": True}
    sim_cfg = {"clock": "lockstep", "wait_for_controller_s": 30.0, **sim_raw, "bus": _bus(transport),
               "trace_path": str(out / "trace.npz"), "record": {"path": str(out / "sim.blf")}}  # fmt: skip
    (tmp_path / "controller.toml").write_text(_toml(controller_cfg))
    (tmp_path / "sim.toml").write_text(_toml(sim_cfg))
    plan = {"transport": transport, "controller_config": str(tmp_path / "controller.toml"),
            "sim_config": str(tmp_path / "sim.toml"), "out_dir": str(out), "timeout_s": timeout_s, "restart": restart}  # fmt: skip
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    proc = subprocess.run(["unshare", "-n", sys.executable, "-m", "tests.tools.hil_netns", str(tmp_path / "plan.json")],
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                          timeout=timeout_s + 60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads((out / "result.json").read_text())
    logs = {p.stem: p.read_text(errors="replace") for p in out.glob("*.err")}
    assert result["sim_rc"] == 0, logs
    assert all(c["rc"] == 0 for c in result["controllers"]), logs  # SIGTERM: a clean stop
    summary = json.loads((out / "sim.out").read_text())
    controllers = [_records(out / f"controller{i}.out") for i in range(len(result["controllers"]))]
    return {"summary": summary, "trace": Trace.load(out / "trace.npz"), "controllers": controllers, "out": out,
            "result": result}  # fmt: skip


def _bus_log(out: Path) -> list[tuple[str, dict[str, float], bool]]:
    """The simulator's recording, decoded: (message, SI values, received) in order."""
    return [(d.name, d.values, m.is_rx) for m in can.LogReader(out / "sim.blf")
            for d in [CODEC.decode(m)]]  # fmt: skip


def _commands(out: Path) -> list[dict[str, float]]:
    return [v for name, v, _ in _bus_log(out) if name == "REACHSTEER_Command"]


def _records(path: Path) -> dict[str, dict[str, Any]]:
    """The controller's JSON log records by event (the last of each)."""
    out = {}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        out[rec.get("event", "")] = rec
    return out


def _timing(name: str, run: dict[str, Any], *, lockstep_timeouts_max: int | None = None) -> None:
    """Print the run's timing figures; assert them only with REACHSTEER_HIL_STRICT_TIMING=1."""
    stops = [c["stop"] for c in run["controllers"] if "stop" in c]
    overruns = sum(s["overruns"] for s in stops)
    timeouts = run["summary"]["timing"]["lockstep_timeouts"]
    print(f"{name}: controller overruns {overruns} over {sum(s['ticks'] for s in stops)} ticks, max compute "
          f"{max(s['max_compute_s'] for s in stops) * 1e3:.2f} ms, simulator lockstep timeouts {timeouts}")  # fmt: skip
    if sc.STRICT_TIMING:
        assert overruns == 0
        assert lockstep_timeouts_max is None or timeouts <= lockstep_timeouts_max  # the simulator ran at the controller's pace


def _driver_alone(tmp_path: Path, raw: dict[str, Any]) -> dict[str, Any]:
    """The simulator process on its own, driver alone, as fast as it computes."""
    path = tmp_path / "alone.toml"
    path.write_text(_toml({**raw, "clock": "virtual", "bus": {"interface": "virtual", "channel": "alone"}}))
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--config", str(path), "--quiet"],
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


# -- (a) and (b) ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scenario_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sc.scenario_models(tmp_path_factory.mktemp("scenario"))


@pytest.fixture(scope="module")
def steady_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sc.steady_models(tmp_path_factory.mktemp("steady"))


def test_low_insight_driver_alone_collides(tmp_path: Path) -> None:
    s = _driver_alone(tmp_path, sc.SCENARIO_A)
    assert s["outcome"]["collided"] is True and s["controller"]["engagement_share"] == 0.0


def test_high_insight_driver_alone_avoids(tmp_path: Path) -> None:
    s = _driver_alone(tmp_path, sc.SCENARIO_B)
    assert s["outcome"]["collided"] is False


def test_low_insight_driver_with_shared_control(tmp_path: Path, transport: str, scenario_models: Path) -> None:
    rec = tmp_path / "controller.asc"
    run = run_hil(tmp_path, transport, sc.SCENARIO_A, scenario_models, controller_extra={"record": {"path": str(rec)}})
    summary, trace = run["summary"], run["trace"]
    _timing(f"(a) on {transport}", run, lockstep_timeouts_max=2)
    sc.assert_healthy_intervention(summary, trace, slack_ticks=1, allow_late_ticks=not sc.STRICT_TIMING)
    sc.assert_commands_in_envelope(_commands(run["out"]))
    stop = run["controllers"][0]["stop"]
    assert stop["ticks"] >= trace.steps and stop["send_errors"] == 0
    # the controller's own recording: one command per tick, the inputs the simulator sent
    frames = list(can.LogReader(rec))
    commands = [m for m in frames if m.arbitration_id == CODEC.spec("REACHSTEER_Command").frame_id]
    assert len(commands) == stop["ticks"] + 1  # + the final inactive command
    assert {m.arbitration_id for m in frames if m.is_rx} == set(INPUT_IDS)
    if sc.real_models_dir() is not None:  # needs the trained V_h/Q_h: the fixture cannot avoid the obstacle
        assert summary["outcome"]["collided"] is False


def test_high_insight_driver_with_shared_control(tmp_path: Path, transport: str, scenario_models: Path) -> None:
    run = run_hil(tmp_path, transport, sc.SCENARIO_B, scenario_models)
    summary = run["summary"]
    _timing(f"(b) on {transport}", run)
    print(f"(b) on {transport}: M.N.S.A.D. {summary['steering']['mnsad_after_event']:.3f}, mean gamma while "
          f"following {summary['controller']['gamma_mean_while_following']:.3f}")  # fmt: skip
    sc.assert_healthy_intervention(summary, run["trace"], slack_ticks=1, allow_late_ticks=not sc.STRICT_TIMING)
    sc.assert_commands_in_envelope(_commands(run["out"]))
    if sc.real_models_dir() is not None:  # needs the trained V_h/Q_h
        assert summary["outcome"]["collided"] is False
        assert summary["steering"]["mnsad_after_event"] < sc.MNSAD_SMALL_MAX  # the machine's change stays small
        assert summary["controller"]["gamma_mean_while_following"] < 0.3


# -- (c) each injected fault, one after the other in one run ---------------------------------------

_INPUT = int(FaultFlags.INPUT_TIMEOUT | FaultFlags.INPUT_INVALID)
_ACTUATOR = int(FaultFlags.ACTUATOR_FAULT)
RECOVER_S = 0.8  # a fault's end to the next one: inputs valid again (arming: 3 x 100 ms) + recovery ticks


def _fault_schedule() -> list[dict[str, Any]]:
    t, out = 1.2, []
    for name in sorted(sc.FAULTS):
        out.append(sc.fault(name, start_s=round(t, 2)))
        t += sc.FAULTS[name]["duration_s"] + RECOVER_S
    return out


def test_each_injected_fault_releases_the_command_within_its_timeout(tmp_path: Path, transport: str,
                                                                      steady_models: Path) -> None:  # fmt: skip
    faults = _fault_schedule()
    end = faults[-1]["start_s"] + faults[-1]["duration_s"] + 0.3
    run = run_hil(tmp_path, transport, {**sc.STEADY, "duration_s": end, "faults": faults}, steady_models)
    trace = run["trace"]
    _timing(f"(c) on {transport}", run)
    late = sc.late_tick_ticks(trace, 2) if not sc.STRICT_TIMING else np.zeros(trace.steps, dtype=bool)
    if late.any():
        print(f"  {int(np.sum(late))} ticks around a late tick's FAULT left out of 'intervening before the fault'")
    for f in run["summary"]["faults"]:
        before = (trace.t_s > f["start_s"] - 0.2) & (trace.t_s < f["start_s"])
        assert np.all(trace.following[before & ~late]), f"not intervening before {f}"
        timeout = 5 * CODEC.spec(f["message"]).cycle_time_s
        assert f["frames_hit"] > 0  # frames, or ticks for the actuator
        assert f["command_released_after_s"] is not None and f["command_released_after_s"] <= timeout + 0.05, f
        # the controller names this fault (not a late tick's FAULT) within the timeout, and lets go at once
        bits = _ACTUATOR if f["kind"] == "actuator" else _INPUT
        named = np.flatnonzero((trace.ctrl_mode == Mode.FAULT) & ((trace.ctrl_fault_bits & bits) != 0)
                               & (trace.t_s >= f["start_s"] - 1e-9))  # fmt: skip
        assert named.size and trace.t_s[named[0]] - f["start_s"] <= timeout + 0.05, f
        assert not trace.following[named[0] + 1], f  # its command of that tick is inactive
    assert set(run["summary"]["controller"]["fault_bits_seen"]) >= {"INPUT_TIMEOUT", "INPUT_INVALID", "ACTUATOR_FAULT"}


# -- (d) restart -------------------------------------------------------------------------------------


def test_a_controller_restart_mid_run_does_not_jump_the_command(tmp_path: Path, transport: str,
                                                                 steady_models: Path) -> None:  # fmt: skip
    run = run_hil(tmp_path, transport, {**sc.STEADY, "duration_s": 5.0}, steady_models,
                  restart={"stop_after_s": 1.5, "down_s": 0.3})  # fmt: skip
    trace = run["trace"]
    _timing(f"(d) on {transport}", run)
    assert len(run["controllers"]) == 2 and "stop" in run["controllers"][0] and "start" in run["controllers"][1]
    following = trace.following
    # the restart: the longest stretch without a valid controller status (a late tick's is a few ticks)
    silent = np.concatenate([[False], (trace.ctrl_mode < 0) & (trace.t_s > 0.5), [False]]).astype(np.int8)
    starts, ends = np.flatnonzero(np.diff(silent) == 1), np.flatnonzero(np.diff(silent) == -1)
    assert starts.size >= 1, "the controller's status never went silent"
    down = starts[np.argmax(ends - starts)]
    gaps = np.flatnonzero(following[:-1] & ~following[1:])  # last tick of each intervention
    gaps = gaps[gaps < down]
    assert gaps.size >= 1, "the controller never let go"
    resumed = np.flatnonzero(~following[:-1] & following[1:]) + 1
    resumed = resumed[resumed > down]
    assert resumed.size >= 1, "the restarted controller never took over again"
    k = resumed[0]
    # the axle followed the driver while no controller ran: from the final inactive command on
    assert not np.any(following[gaps[-1] + 1 : k])
    # on the bus: the restarted controller's first active command starts from the angle the axle
    # reported last, and every command moves no faster than the envelope
    log = _bus_log(run["out"])
    sc.assert_commands_in_envelope([v for name, v, _ in log if name == "REACHSTEER_Command"])
    measured, was_active, engagements = None, False, []
    for name, v, _ in log:
        if name == "SBW_Feedback":
            measured = v["delta_f_actual_rad"]
        elif name == "REACHSTEER_Command":
            if v["cmd_active"] and not was_active and measured is not None:
                engagements.append(v["delta_f_cmd_rad"] - measured)
            was_active = bool(v["cmd_active"])
    assert len(engagements) >= 2  # the first controller's, and the restarted one's
    assert np.all(np.abs(engagements) <= sc.MAX_STEP_RAD), engagements
    assert run["summary"]["timing"]["lockstep_timeouts"] >= 10  # the simulator went on without a controller


# -- (e) flood ---------------------------------------------------------------------------------------


def test_under_the_frame_flood_the_loop_keeps_up(tmp_path: Path, transport: str, steady_models: Path) -> None:
    run = run_hil(tmp_path, transport, {**sc.STEADY, "flood": {"rate_hz": 5000.0}}, steady_models)
    summary, trace = run["summary"], run["trace"]
    stop = run["controllers"][0]["stop"]
    sent = summary["flood"]["frames_sent"]
    wall_s = trace.steps * 0.01  # lock-step: the run lasted about its simulated time
    assert sent >= 0.9 * 5000 * wall_s
    # the controller drained the flood with everything else, and never needed more than its deadline
    assert stop["frames_received"] >= 0.9 * (sent + summary["bus"]["frames_sent"])
    print(f"(e) on {transport}: {sent} foreign frames, {stop['frames_received']} frames received by the controller")
    _timing(f"(e) on {transport}", run)
    # no input ever timed out or was invalid: the flood never crowded out a frame the controller needs
    seen = (trace.ctrl_mode >= 0) & (trace.t_s > 0.5)
    assert not np.any(trace.ctrl_fault_bits[seen] & _INPUT), sorted(set(trace.ctrl_fault_bits[seen].tolist()))
    # and it kept commanding, except while a late tick's DEADLINE_OVERRUN held it in FAULT
    late = sc.assert_no_fault_but_late_ticks(trace, 0.5, allow_late_ticks=not sc.STRICT_TIMING)
    assert np.all(trace.following[(trace.t_s > 1.0) & ~late])
