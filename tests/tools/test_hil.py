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

Host stalls. A VM like this one freezes whole for 30-400 ms now and then; the controller then
wakes to inputs that are rightly stale (INPUT_TIMEOUT), which no check may excuse as such. So
each run has a witness on every CPU (stall_watch.py: SCHED_FIFO above the controller, waking
every 2 ms): a gap in its wake-ups is a stretch in which the host ran nothing of ours, measured
on the clock the simulator stamps each tick with. Then:
- a FAULT whose fault bits are DEADLINE_OVERRUN and INPUT_TIMEOUT alone, where the timeout first
  shows right after a stall of at least `STALL_EXPLAINS_S`, is no failure, as a late tick's is
  not (scenarios.late_tick_ticks with `stalled`);
- a scenario whose checks fail anyway is run again (at most `ATTEMPTS` runs) only when a stall
  explains the failure: a check that fails at a tick, when that tick comes right after a stall
  or lies in a stretch a stall put the controller out of the loop (FAULT or no status, and
  `STALL_RECOVERY_S` after it: `disturbed_ticks`); an outcome (a collision, the intervention's
  size: scenarios.OutcomeFailure), when a stall put the controller out of the loop in the window
  the outcome needed it (the event to the collision or the end); another check over the whole run
  (a frame count), when a stall put it out of the loop somewhere in it. Each re-run is a
  HostStallRerun warning, with the failure and the stall;
- the start-up FAULT (its bits the start-up's) may outlast the checks' 0.5 s only by the recovery
  from a late tick, a late simulator tick or a measured stall in it (scenarios.startup_ticks).
Every check is unchanged; a failure no stall explains fails at once (a defect does not go away
with the stall: test_a_controller_defect_fails_despite_the_stall_logic). A tick's failure that
a stall explains in every run fails after the last; an outcome of the whole run that does so
is reported as skipped, inconclusive: the controller was out of the loop in every run, and the
same scenario's outcome is checked undisturbed in process (test_vsim.py).
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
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

# Runs of a scenario at most. A stall puts the controller out of the loop for its recovery (0.2 s);
# at the event of (a) that alone can end in a collision: with load average ~10 on this VM, 2 runs
# of 3 of (a) did so (docs/vsim.md). A defect fails at the first run no stall explains.
ATTEMPTS = 5
# The shortest stall that explains a failure: two controller periods. Shorter ones are only a
# late tick (excused already, DEADLINE_OVERRUN alone); an input times out after 5 cycles (50 ms).
STALL_EXPLAINS_S = 0.020
# After a stall put the controller into FAULT: its recovery (RECOVERY_TICKS = 0.2 s), then a tick or
# two to trigger and engage again, with margin.
STALL_RECOVERY_S = 0.3
STALL_WINDOW_AFTER_S = 0.05  # the simulator stamps a tick before the controller's status of it arrives
# An input timeout shows in the status at most this long after the stall that caused it: the
# controller's first tick after the stall, a tick for its status to reach the simulator, margin.
STALL_TIMEOUT_WINDOW_S = 0.1


class HostStallRerun(UserWarning):
    """A HIL scenario ran again because a measured host stall explains its failure."""


SIMULATOR = -1  # the `cpu` of a stall the simulator measured on itself: its own step took that long


@dataclass(frozen=True)
class Stall:
    cpu: int  # the witness's CPU, or SIMULATOR
    from_s: float  # CLOCK_MONOTONIC
    to_s: float

    @property
    def length_s(self) -> float:
        return self.to_s - self.from_s

    @property
    def where(self) -> str:
        return "the simulator" if self.cpu == SIMULATOR else f"cpu {self.cpu}"


def simulator_stalls(trace: Trace) -> list[Stall]:
    """The simulator's steps that took STALL_EXPLAINS_S or more of its own time (normally 1-2 ms):
    the host ran it little then (it runs at SCHED_FIFO 70, preempted only by the controller and the
    witnesses), and its frames came that late. The witnesses miss such a stall when it comes in
    pieces shorter than STALL_EXPLAINS_S (seen: 15 + 17 + 10 + 8 ms on both CPUs within 37 ms,
    the simulator's step 40 ms, and the controller's inputs timed out)."""
    slow = np.flatnonzero(trace.step_time_s[: trace.steps] >= STALL_EXPLAINS_S)
    return [Stall(SIMULATOR, float(trace.wall_s[k]), float(trace.wall_s[k] + trace.step_time_s[k])) for k in slow]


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
            freeze: dict[str, float] | None = None, record: bool = False, simulation_clock: bool = False,
            timeout_s: float = 60.0) -> dict[str, Any]:  # fmt: skip
    """One run of the scenario; `record`: the controller records the bus to out/controller.asc;
    `simulation_clock`: lock-step time (controller.simclock), a host freeze pauses both sides."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    out = tmp_path / "out"
    if record:
        controller_extra = {**(controller_extra or {}), "record": {"path": str(out / "controller.asc")}}
    # as deployed (deploy/controller.toml): SCHED_FIFO 80 and mlockall, so other processes on these 2 cores cannot delay a tick
    controller_cfg = {**sc.controller_raw(models_dir, _bus(transport)), "realtime": {"sched_fifo_priority": 80, "mlockall": True},
                      **(controller_extra or {})}  # fmt: skip
    loop: dict[str, Any] = {}
    if transport == "udp_multicast":  # the interface hears its own frames (and filters only in software)
        loop["own_echo"] = True
    sim_cfg = {"clock": "lockstep", "wait_for_controller_s": 30.0, **sim_raw, "bus": _bus(transport),
               "trace_path": str(out / "trace.npz"), "record": {"path": str(out / "sim.blf")}}  # fmt: skip
    if simulation_clock:
        loop |= {"clock": "simulation", "simulation_clock_path": str(tmp_path / "clock")}
        # the answer to each tick is awaited through a host freeze (it stops both sides, for up to 0.4 s)
        sim_cfg |= {"clock_path": str(tmp_path / "clock"), "lockstep_timeout_s": 1.0}
    if loop:
        controller_cfg["loop"] = loop
    (tmp_path / "controller.toml").write_text(_toml(controller_cfg))
    (tmp_path / "sim.toml").write_text(_toml(sim_cfg))
    plan = {"transport": transport, "controller_config": str(tmp_path / "controller.toml"),
            "sim_config": str(tmp_path / "sim.toml"), "out_dir": str(out), "timeout_s": timeout_s, "restart": restart,
            "freeze": freeze}  # fmt: skip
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
    assert result["witnesses"] and all(w["realtime"] for w in result["witnesses"]), logs
    trace = Trace.load(out / "trace.npz")
    stalls = sorted([*(Stall(w["cpu"], a, b) for w in result["witnesses"] for a, b in w["stalls"]),
                     *simulator_stalls(trace)], key=lambda x: x.from_s)  # fmt: skip
    return {"summary": summary, "trace": trace, "controllers": controllers, "out": out, "result": result,
            "stalls": stalls, "stalled": stalled_ticks(trace, stalls)}  # fmt: skip


def stalled_ticks(trace: Trace, stalls: list[Stall]) -> np.ndarray:
    """Per tick: a host stall of at least STALL_EXPLAINS_S ended at most STALL_TIMEOUT_WINDOW_S
    before the simulator's tick (or overlaps it): an input timeout that first shows there is the
    stall's (scenarios.late_tick_ticks)."""
    out = np.zeros(trace.steps, dtype=bool)
    for s in stalls:
        if s.length_s >= STALL_EXPLAINS_S:
            out |= (s.to_s >= trace.wall_s - STALL_TIMEOUT_WINDOW_S) & (s.from_s <= trace.wall_s + STALL_WINDOW_AFTER_S)
    return out


def disturbed_ticks(run: dict[str, Any]) -> np.ndarray:
    """Per tick: the controller was out of the loop because of a measured host stall. That is each
    stretch of FAULT or of no valid status (start-up included) that holds a stalled tick, and the
    STALL_RECOVERY_S after it (back to STANDBY, the trigger, ACTIVE again)."""
    trace, stalled = run["trace"], run["stalled"]
    out_of_loop = (trace.ctrl_mode == Mode.FAULT) | (trace.ctrl_mode < 0)
    starts = np.flatnonzero(out_of_loop & ~np.r_[False, out_of_loop[:-1]])
    ends = np.flatnonzero(out_of_loop & ~np.r_[out_of_loop[1:], False]) + 1
    out = np.zeros(trace.steps, dtype=bool)
    for a, b in zip(starts, ends):
        if stalled[max(a - 1, 0) : b].any():
            out[a : np.searchsorted(trace.t_s, trace.t_s[b - 1] + STALL_RECOVERY_S, side="right")] = True
    return out


def _stretches_overlapping(mask: np.ndarray, window: np.ndarray) -> np.ndarray:
    """The runs of True in `mask` that share a tick with `window`."""
    starts = np.flatnonzero(mask & ~np.r_[False, mask[:-1]])
    ends = np.flatnonzero(mask & ~np.r_[mask[1:], False]) + 1
    out = np.zeros_like(mask)
    for a, b in zip(starts, ends):
        out[a:b] = window[a:b].any()
    return out


def explaining_stall(error: AssertionError, run: dict[str, Any]) -> Stall | None:
    """The longest measured host stall that explains the failure (module docstring), or None."""
    trace = run["trace"]
    if isinstance(error, sc.TickFailure):  # the failing tick itself: just after a stall, or while one kept the controller out
        k = min(int(np.searchsorted(trace.t_s, error.t_s - 1e-9)), trace.steps - 1)
        ticks = np.zeros(trace.steps, dtype=bool)
        ticks[k] = run["stalled"][k] or disturbed_ticks(run)[k]
        if ticks[k] and not run["stalled"][k]:  # the stalls of the disturbance it lies in
            d = disturbed_ticks(run)
            a = k
            while a > 0 and d[a - 1]:
                a -= 1
            ticks[a : k + 1] = run["stalled"][a : k + 1]
    else:  # a check over the whole run: the stalls that put the controller out of the loop
        disturbed = disturbed_ticks(run)
        if isinstance(error, sc.OutcomeFailure):  # the outcome's: only those out of the loop in its window
            window = (trace.t_s >= error.from_s - 1e-9) & (trace.t_s <= error.to_s + 1e-9)
            disturbed = _stretches_overlapping(disturbed, window)
        ticks = disturbed & run["stalled"]
    wall = trace.wall_s[ticks]
    stalls = [s for s in run["stalls"] if s.length_s >= STALL_EXPLAINS_S
              and np.any((s.to_s >= wall - STALL_TIMEOUT_WINDOW_S) & (s.from_s <= wall + STALL_WINDOW_AFTER_S))]  # fmt: skip
    return max(stalls, key=lambda s: s.length_s, default=None)


def stall_report(run: dict[str, Any]) -> str:
    """The host stalls of a run, and the simulator's late ticks (>= STALL_EXPLAINS_S beyond a
    period between two ticks: a stall, or a controller that answered late or not at all)."""
    trace, stalls = run["trace"], run["stalls"]
    t0 = float(trace.wall_s[0]) if trace.steps else 0.0
    gaps = np.diff(trace.wall_s) - 0.01
    late = gaps[gaps >= STALL_EXPLAINS_S]
    big = [s for s in stalls if s.length_s >= STALL_EXPLAINS_S]
    longest = max(stalls, key=lambda s: s.length_s, default=None)
    text = f"host stalls >= 5 ms: {len(stalls)}, >= {STALL_EXPLAINS_S * 1e3:.0f} ms: {len(big)}"
    if longest is not None:
        text += f", longest {longest.length_s * 1e3:.0f} ms on {longest.where} at {longest.from_s - t0:+.2f} s"
    text += f"; simulator ticks late by >= {STALL_EXPLAINS_S * 1e3:.0f} ms: {late.size}"
    return text + (f" (longest {late.max() * 1e3:.0f} ms)" if late.size else "")


def run_scenario(tmp_path: Path, name: str, check: Callable[[dict[str, Any]], None], *args: Any,
                 first_attempt: dict[str, Any] | None = None, **kwargs: Any) -> dict[str, Any]:  # fmt: skip
    """run_hil(...) and `check` the run; again (up to ATTEMPTS runs) only while a measured host
    stall explains the failure. Returns the run that passed, the failed ones before it in its
    "earlier". `first_attempt`: run_hil arguments for the first run only (the tests of this
    logic freeze the rig in it)."""
    earlier: list[dict[str, Any]] = []
    for attempt in range(1, ATTEMPTS + 1):
        extra = first_attempt if attempt == 1 and first_attempt is not None else {}
        run = run_hil(tmp_path / f"attempt{attempt}", *args, **kwargs, **extra)
        run["attempt"] = attempt
        print(f"{name}, attempt {attempt}: {stall_report(run)}")
        try:
            check(run)
            run["earlier"] = earlier
            return run
        except AssertionError as e:
            stall = explaining_stall(e, run)
            if stall is None:
                raise
            t0 = float(run["trace"].wall_s[0])
            why = (f"{name}, attempt {attempt} of {ATTEMPTS}: {str(e).splitlines()[0]}; explained by a host stall of "
                   f"{stall.length_s * 1e3:.0f} ms on {stall.where} at {stall.from_s - t0:+.2f} s")  # fmt: skip
            if attempt == ATTEMPTS and isinstance(e, sc.TickFailure):
                raise AssertionError(f"{why}, and it failed in every attempt") from e
            if attempt == ATTEMPTS:  # an outcome of the whole run, and the controller out of the loop every time
                pytest.skip(f"inconclusive: {why}, as in every attempt (the checks before it passed); the "
                            "scenario's outcome is checked undisturbed in process (test_vsim.py)")  # fmt: skip
            warnings.warn(HostStallRerun(f"{why}: run again"), stacklevel=2)
            earlier.append(run)
    raise AssertionError("unreachable")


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
    def check(run: dict[str, Any]) -> None:
        summary, trace = run["summary"], run["trace"]
        _timing(f"(a) on {transport}", run, lockstep_timeouts_max=2)
        sc.assert_healthy_intervention(summary, trace, slack_ticks=1, allow_late_ticks=not sc.STRICT_TIMING,
                                       stalled=run["stalled"])  # fmt: skip
        sc.assert_commands_in_envelope(_commands(run["out"]))
        stop = run["controllers"][0]["stop"]
        assert stop["ticks"] >= trace.steps and stop["send_errors"] == 0
        # the controller's own recording: one command per tick, the inputs the simulator sent
        frames = list(can.LogReader(run["out"] / "controller.asc"))
        commands = [m for m in frames if m.arbitration_id == CODEC.spec("REACHSTEER_Command").frame_id]
        assert len(commands) == stop["ticks"] + 1  # + the final inactive command
        assert {m.arbitration_id for m in frames if m.is_rx} == set(INPUT_IDS)
        if sc.real_models_dir() is not None:  # needs the trained V_h/Q_h: the fixture cannot avoid the obstacle
            o = summary["outcome"]
            sc.assert_outcome(not o["collided"], f"collided at {o['t_collision_s']} s (h_max {o['h_max']:.3f})",
                              summary, until_collision=True)  # fmt: skip

    run_scenario(tmp_path, f"(a) on {transport}", check, transport, sc.SCENARIO_A, scenario_models, record=True,
                 simulation_clock=True)  # fmt: skip


def test_high_insight_driver_with_shared_control(tmp_path: Path, transport: str, scenario_models: Path) -> None:
    def check(run: dict[str, Any]) -> None:
        summary = run["summary"]
        _timing(f"(b) on {transport}", run)
        print(f"(b) on {transport}: M.N.S.A.D. {summary['steering']['mnsad_after_event']:.3f}, mean gamma while "
              f"following {summary['controller']['gamma_mean_while_following']:.3f}")  # fmt: skip
        sc.assert_healthy_intervention(summary, run["trace"], slack_ticks=1, allow_late_ticks=not sc.STRICT_TIMING,
                                       stalled=run["stalled"])  # fmt: skip
        sc.assert_commands_in_envelope(_commands(run["out"]))
        if sc.real_models_dir() is not None:  # needs the trained V_h/Q_h
            o, mnsad, gamma = summary["outcome"], summary["steering"]["mnsad_after_event"], \
                summary["controller"]["gamma_mean_while_following"]
            sc.assert_outcome(not o["collided"], f"collided at {o['t_collision_s']} s", summary, until_collision=True)
            # the machine's change stays small
            sc.assert_outcome(mnsad < sc.MNSAD_SMALL_MAX, f"M.N.S.A.D. {mnsad:.3f} >= {sc.MNSAD_SMALL_MAX}", summary)
            sc.assert_outcome(gamma < sc.GAMMA_CAPABLE_MAX, f"mean gamma while following {gamma:.3f} >= "
                              f"{sc.GAMMA_CAPABLE_MAX}", summary)  # fmt: skip

    run_scenario(tmp_path, f"(b) on {transport}", check, transport, sc.SCENARIO_B, scenario_models, simulation_clock=True)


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

    confirmed: set[str] = set()  # the faults whose checks passed in a run

    def check_fault(trace: Trace, late: np.ndarray, f: dict[str, Any]) -> None:
        before = (trace.t_s > f["start_s"] - 0.2) & (trace.t_s < f["start_s"])
        sc.assert_every_tick(trace.following | ~(before & ~late), trace, f"not intervening before {f}")
        timeout = 5 * CODEC.spec(f["message"]).cycle_time_s
        assert f["frames_hit"] > 0  # frames, or ticks for the actuator
        released = f["command_released_after_s"]
        if released is None or released > timeout + 0.05:
            raise sc.TickFailure(f"command not released within {timeout} s + 1 tick of {f}", f["start_s"])
        # the controller names this fault (not a late tick's FAULT) within the timeout, and lets go at once
        bits = _ACTUATOR if f["kind"] == "actuator" else _INPUT
        named = np.flatnonzero((trace.ctrl_mode == Mode.FAULT) & ((trace.ctrl_fault_bits & bits) != 0)
                               & (trace.t_s >= f["start_s"] - 1e-9))  # fmt: skip
        if not (named.size and trace.t_s[named[0]] - f["start_s"] <= timeout + 0.05):
            raise sc.TickFailure(f"the controller did not name {f} within its timeout", f["start_s"])
        if trace.following[named[0] + 1]:  # its command of that tick is inactive
            raise sc.TickFailure(f"a command followed in the tick the controller named {f}", float(trace.t_s[named[0] + 1]))

    def check(run: dict[str, Any]) -> None:
        trace = run["trace"]
        _timing(f"(c) on {transport}", run)
        late = sc.late_tick_ticks(trace, 2, run["stalled"]) if not sc.STRICT_TIMING else np.zeros(trace.steps, dtype=bool)
        if late.any():
            print(f"  {int(np.sum(late))} ticks around a late tick's or a stall's FAULT left out of 'intervening before the fault'")
        # Each fault stands alone (RECOVER_S apart): one whose checks a measured stall made fail is
        # checked again in the next run, one that passed is not; a failure no stall explains fails at once.
        explained = []
        for f in run["summary"]["faults"]:
            key = f"{f['kind']} at {f['start_s']} s"
            if key in confirmed:
                continue
            try:
                check_fault(trace, late, f)
            except sc.TickFailure as e:
                if explaining_stall(e, run) is None:
                    raise
                explained.append(e)
                continue
            confirmed.add(key)
        print(f"(c) on {transport}, attempt {run['attempt']}: {len(confirmed)} of {len(faults)} faults passed so far")
        assert set(run["summary"]["controller"]["fault_bits_seen"]) >= {"INPUT_TIMEOUT", "INPUT_INVALID", "ACTUATOR_FAULT"}
        if explained:
            raise explained[0]

    run_scenario(tmp_path, f"(c) on {transport}", check, transport, {**sc.STEADY, "duration_s": end, "faults": faults},
                 steady_models)  # fmt: skip


# -- (d) restart -------------------------------------------------------------------------------------


def test_a_controller_restart_mid_run_does_not_jump_the_command(tmp_path: Path, transport: str,
                                                                 steady_models: Path) -> None:  # fmt: skip
    def check(run: dict[str, Any]) -> None:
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

    run_scenario(tmp_path, f"(d) on {transport}", check, transport, {**sc.STEADY, "duration_s": 5.0}, steady_models,
                 restart={"stop_after_s": 1.5, "down_s": 0.3})  # fmt: skip


# -- (e) flood ---------------------------------------------------------------------------------------


FLOOD_HZ = 5000.0  # foreign frames per second asked of the simulator: 10x the inputs (480 frames/s by the DBC)
FLOOD_MIN_SHARE = 2.0  # a flood at all: at least twice as many foreign frames as input frames reached the bus


def test_under_the_frame_flood_the_loop_keeps_up(tmp_path: Path, transport: str, steady_models: Path) -> None:
    def check(run: dict[str, Any]) -> None:
        summary, trace = run["summary"], run["trace"]
        stop = run["controllers"][0]["stop"]
        sent, inputs = summary["flood"]["frames_sent"], summary["bus"]["frames_sent"]
        wall_s = float(trace.wall_s[trace.steps - 1] - trace.wall_s[0])
        print(f"(e) on {transport}: {sent} foreign frames ({sent / wall_s:.0f} frames/s of the {FLOOD_HZ:g} asked, "
              f"as fast as this host sent them), {inputs} input frames, {stop['frames_received']} frames received "
              "by the controller")  # fmt: skip
        # What the controller does is checked against the flood the simulator achieved, not against
        # the host's speed; a host too slow to flood at all leaves nothing to check.
        if sent < FLOOD_MIN_SHARE * inputs:
            pytest.skip(f"inconclusive: the host sent only {sent} foreign frames against {inputs} input frames")
        # the controller drained the flood with everything else, and never needed more than its deadline
        assert stop["frames_received"] >= 0.9 * (sent + inputs)
        _timing(f"(e) on {transport}", run)
        # no input ever timed out or was invalid (but where a measured host stall left the inputs stale,
        # or lateness kept the start-up's FAULT on): the flood never crowded out a frame the controller needs
        stale = sc.late_tick_ticks(trace, 0, run["stalled"])  # a late tick's own FAULT carries no input bit
        seen = (trace.ctrl_mode >= 0) & (trace.t_s > sc.STARTUP_S) & ~stale
        sc.assert_every_tick(~seen | ((trace.ctrl_fault_bits & _INPUT) == 0), trace,
                             f"an input fault under the flood (bits seen {sorted(set(trace.ctrl_fault_bits[seen].tolist()))})")  # fmt: skip
        # and it kept commanding, except while a late tick's DEADLINE_OVERRUN or a stall held it in FAULT
        late = sc.assert_no_fault_but_late_ticks(trace, 0.5, allow_late_ticks=not sc.STRICT_TIMING, stalled=run["stalled"])
        sc.assert_every_tick(trace.following | ~((trace.t_s > 1.0) & ~late), trace, "not commanding under the flood")

    run_scenario(tmp_path, f"(e) on {transport}", check, transport, {**sc.STEADY, "flood": {"rate_hz": FLOOD_HZ}},
                 steady_models)  # fmt: skip


# -- the stall logic itself --------------------------------------------------------------------------


def _steady_check(run: dict[str, Any]) -> None:
    """The steady intervention: no FAULT but a late tick's after 0.5 s, commanding from 1.2 s on."""
    trace = run["trace"]
    late = sc.assert_no_fault_but_late_ticks(trace, 0.5, allow_late_ticks=not sc.STRICT_TIMING, stalled=run["stalled"])
    sc.assert_every_tick(trace.following | ~((trace.t_s > 1.2) & ~late), trace, "not commanding the steady intervention")


FREEZE = {"after_s": 2.0, "for_s": 0.3}  # the whole rig, as the VM's own stalls (30-400 ms) freeze it


def test_a_frozen_rig_is_measured_and_only_its_own_faults_are_excused(tmp_path: Path, transport: str,
                                                                      steady_models: Path) -> None:  # fmt: skip
    """Freeze controller, simulator and witnesses together in the first run: the witnesses
    measure the freeze, the controller wakes to stale inputs and rightly reports INPUT_TIMEOUT,
    and that FAULT, which fails the check without the stall, is the stall's."""
    run = run_scenario(tmp_path, f"steady, frozen on {transport}", _steady_check, transport, sc.STEADY, steady_models,
                       first_attempt={"freeze": FREEZE})  # fmt: skip
    frozen = (run["earlier"] + [run])[0]
    trace, t_frozen = frozen["trace"], frozen["result"]["frozen_at"]
    for cpu in {w["cpu"] for w in frozen["result"]["witnesses"]}:
        assert any(s.cpu == cpu and s.length_s >= 0.25 and abs(s.from_s - t_frozen) < 0.05 for s in frozen["stalls"])
    after = np.flatnonzero(trace.wall_s >= t_frozen + FREEZE["for_s"])[:10]
    timed_out = after[(trace.ctrl_mode[after] == Mode.FAULT) & ((trace.ctrl_fault_bits[after] & _INPUT) != 0)]
    assert timed_out.size and np.all(frozen["stalled"][timed_out[0]])
    with pytest.raises(sc.TickFailure, match="INPUT_TIMEOUT"):  # the same check, blind to the stall
        sc.assert_no_fault_but_late_ticks(trace, 0.5, allow_late_ticks=True)


SIM_FREEZE = {"after_s": 0.5, "for_s": 0.3}  # lock-step runs faster than real time: early, in a longer run


def test_on_the_simulation_clock_a_frozen_rig_pauses_both_sides(tmp_path: Path, transport: str,
                                                                 steady_models: Path) -> None:  # fmt: skip
    """The same freeze on lock-step time (controller.simclock): the controller's time stands with
    the simulation's, so it never faults and commands throughout, with no stall excused. This is
    why (a) and (b) run on it: their outcome is then checked in every run, not only in undisturbed
    ones; the tests above keep CLOCK_MONOTONIC, whose timing they are about."""
    run = run_hil(tmp_path, transport, {**sc.STEADY, "duration_s": 8.0}, steady_models, freeze=SIM_FREEZE,
                  simulation_clock=True)  # fmt: skip
    print(f"frozen rig on the simulation clock: {stall_report(run)}")  # for a failure's diagnosis
    _timing("frozen rig on the simulation clock", run)
    print("the controller's last overrun:", run["controllers"][0].get("deadline_overrun"))
    trace, t_frozen = run["trace"], run["result"]["frozen_at"]
    gaps = np.diff(trace.wall_s)
    assert gaps.max() >= 0.25 and trace.wall_s[np.argmax(gaps)] <= t_frozen <= trace.wall_s[-1]  # it froze the run
    sc.assert_no_fault_but_late_ticks(trace, 0.5, allow_late_ticks=False)
    sc.assert_every_tick(trace.following | (trace.t_s <= 1.2), trace, "not commanding the steady intervention")


# After the failing tick of the broken controller below (1.2 s, later where natural stalls excuse
# ticks): the simulator's first ticks take 0.2-0.9 s of wall time, so a freeze 2 s after the
# controller was seen came at t = 1.4 s, and under heavy load (a FAULT every 0.3 s) the first
# tick no stall excused came after it and was rightly the freeze's. 3 s in a 4 s run: t >= 2.1 s.
DEFECT_FREEZE = {"after_s": 3.0, "for_s": 0.3}


def test_a_controller_defect_fails_despite_the_stall_logic(tmp_path: Path, transport: str, steady_models: Path) -> None:
    """A controller whose activation threshold is broken (V_h = -5 never reaches 0: it never
    intervenes) fails, although every run has a long measured stall (a freeze) in it."""
    broken = {"authority": {"vh_activation": 0.0}}
    with warnings.catch_warnings(record=True) as reruns, pytest.raises(AssertionError, match="not commanding the steady"):
        warnings.simplefilter("always", HostStallRerun)
        run_scenario(tmp_path, f"steady, broken threshold on {transport}", _steady_check, transport,
                     {**sc.STEADY, "duration_s": 4.0}, steady_models, controller_extra=broken,
                     freeze=DEFECT_FREEZE)  # fmt: skip
    first = json.loads((tmp_path / "attempt1" / "out" / "result.json").read_text())
    assert max(b - a for w in first["witnesses"] for a, b in w["stalls"]) >= 0.25  # the freeze was measured
    # and (after the failing tick) explained nothing: only a natural stall may have had the run
    # repeated (reported). The freeze is told apart by its length (the witnesses measure 302-326 ms for
    # it) and its time (DEFECT_FREEZE after_s after the controller was seen, the trace starting
    # shortly before): the VM's own stalls reach 400 ms, so the length alone would not do.
    named = [(int(ms), float(t)) for w in reruns
             for ms, t in re.findall(r"host stall of (\d+) ms on (?:cpu \d+|the simulator) at ([+-][\d.]+) s", str(w.message))]
    freeze_ms = DEFECT_FREEZE["for_s"] * 1e3
    assert not [(ms, t) for ms, t in named if abs(ms - freeze_ms) <= 30 and abs(t - DEFECT_FREEZE["after_s"]) <= 1.0], \
        [str(w.message) for w in reruns]


def _fake_trace(n: int = 300, timeout_at_s: float | None = None) -> SimpleNamespace:
    """A steady run, ACTIVE throughout; with `timeout_at_s` an INPUT_TIMEOUT FAULT of 0.2 s there."""
    t_s = np.arange(n) * 0.01
    mode = np.full(n, int(Mode.ACTIVE), dtype=np.int8)
    bits = np.zeros(n, dtype=np.int32)
    if timeout_at_s is not None:
        fault = (t_s >= timeout_at_s - 1e-9) & (t_s < timeout_at_s + 0.2)
        mode[fault], bits[fault] = int(Mode.FAULT), int(FaultFlags.INPUT_TIMEOUT)
    x = np.zeros((n, 6))
    x[:, 3] = 12.5  # vx_mps: the steady scenarios' speed
    return SimpleNamespace(t_s=t_s, wall_s=100.0 + t_s, steps=n, ctrl_mode=mode, ctrl_fault_bits=bits,
                           ctrl_overruns=np.zeros(n, dtype=np.int32), step_time_s=np.full(n, 0.001), x=x,
                           delta_actual_rad=np.zeros(n))  # fmt: skip


def test_a_run_is_repeated_only_while_a_stall_explains_its_failure(monkeypatch: pytest.MonkeyPatch,
                                                                   tmp_path: Path) -> None:  # fmt: skip
    """run_scenario's loop, with made-up runs: (stall, passes) per attempt; the failure is at a
    tick, or (whole_run) of the whole run, with a FAULT that the stall caused."""
    stall = Stall(0, 101.05, 101.15)

    def scenario(plan: list[tuple[Stall | None, bool]], whole_run: bool = False) -> tuple[Callable[..., dict[str, Any]], Callable[..., None]]:
        runs = iter(plan)

        def fake_run_hil(*_: Any, **__: Any) -> dict[str, Any]:
            s, ok = next(runs)
            return {**_fake_run([s] if s else [], timeout_at_s=1.16 if whole_run else None), "ok": ok}

        def check(run: dict[str, Any]) -> None:
            if not run["ok"]:
                raise AssertionError("collided") if whole_run else sc.TickFailure("FAULT", 1.2)

        return fake_run_hil, check

    for plan, whole_run, expect in [
        ([(stall, False), (None, True)], False, "passes"),
        ([(stall, False), (None, True)], True, "passes"),
        ([(None, False)], False, "fails at once"),  # no stall: a defect
        ([(None, False)], True, "fails at once"),
        ([(stall, False)] * ATTEMPTS, False, "fails in the end"),  # a tick fails after a stall every time
        ([(stall, False)] * ATTEMPTS, True, "inconclusive"),  # the outcome, the controller out of the loop every time
    ]:  # fmt: skip
        fake, check = scenario(plan, whole_run)
        monkeypatch.setattr(sys.modules[__name__], "run_hil", fake)
        if expect == "passes":
            with pytest.warns(HostStallRerun, match="host stall of 100 ms"):
                assert run_scenario(tmp_path, "s", check)["earlier"][0]["ok"] is False
        elif expect == "fails at once":
            with pytest.raises(AssertionError):
                run_scenario(tmp_path, "s", check)
        elif expect == "fails in the end":
            with pytest.warns(HostStallRerun), pytest.raises(AssertionError, match="failed in every attempt"):
                run_scenario(tmp_path, "s", check)
        else:
            with pytest.warns(HostStallRerun), pytest.raises(pytest.skip.Exception, match="inconclusive"):
                run_scenario(tmp_path, "s", check)


def _fake_run(stalls: list[Stall], timeout_at_s: float | None = None) -> dict[str, Any]:
    trace = _fake_trace(timeout_at_s=timeout_at_s)
    return {"trace": trace, "stalls": stalls, "stalled": stalled_ticks(trace, stalls)}


@pytest.mark.parametrize(
    ("stall", "error", "timeout_at_s", "explains"),
    [
        (Stall(0, 101.0, 101.2), sc.TickFailure("FAULT", 1.1), None, True),  # over the failing tick
        (Stall(0, 100.98, 101.03), sc.TickFailure("FAULT", 1.1), None, True),  # just before it
        (Stall(1, 101.12, 101.15), sc.TickFailure("FAULT", 1.1), None, True),  # just after: its status lags
        (Stall(0, 100.0, 100.3), sc.TickFailure("FAULT", 1.1), None, False),  # long before it
        (Stall(0, 101.5, 101.9), sc.TickFailure("FAULT", 1.1), None, False),  # after it
        (Stall(0, 101.0, 101.01), sc.TickFailure("FAULT", 1.1), None, False),  # too short: a late tick's
        # in the recovery from a FAULT that the stall caused (2.01-2.21 s), or right after it; not later
        (Stall(0, 101.95, 102.0), sc.TickFailure("not commanding", 2.3), 2.01, True),
        (Stall(0, 101.95, 102.0), sc.TickFailure("not commanding", 2.9), 2.01, False),
        (Stall(0, 101.5, 101.55), sc.TickFailure("not commanding", 2.3), 2.01, False),  # a FAULT, not the stall's
        # a check over the whole run: a stall that put the controller out of the loop
        (Stall(0, 101.95, 102.0), AssertionError("collided"), 2.01, True),
        (Stall(0, 101.95, 102.0), AssertionError("collided"), None, False),  # no FAULT: it disturbed nothing
        (Stall(0, 101.5, 101.55), AssertionError("collided"), 2.01, False),  # a FAULT, but not the stall's
        (Stall(0, 101.99, 102.0), AssertionError("collided"), 2.01, False),  # too short
        # an outcome that needed the controller in a window (the event to the collision): only a
        # stall that put it out of the loop there (the FAULT 2.01-2.21 s and 0.3 s of recovery)
        (Stall(0, 101.95, 102.0), sc.OutcomeFailure("collided", 1.5, 2.9), 2.01, True),
        (Stall(0, 101.95, 102.0), sc.OutcomeFailure("collided", 2.6, 2.9), 2.01, False),  # back in the loop by then
        (Stall(0, 101.95, 102.0), sc.OutcomeFailure("collided", 0.0, 1.9), 2.01, False),  # after the outcome's window
    ],
)  # fmt: skip
def test_which_stall_explains_which_failure(stall: Stall, error: AssertionError, timeout_at_s: float | None,
                                            explains: bool) -> None:  # fmt: skip
    assert (explaining_stall(error, _fake_run([stall], timeout_at_s)) == stall) is explains


def test_only_a_timeout_right_after_a_measured_stall_is_excused() -> None:
    for stall, excused in [(Stall(0, 101.95, 102.0), True), (Stall(0, 101.5, 101.55), False), (None, False)]:
        run = _fake_run([stall] if stall else [], timeout_at_s=2.01)
        fault = run["trace"].ctrl_mode == Mode.FAULT
        assert bool(np.all(sc.late_tick_ticks(run["trace"], 0, run["stalled"])[fault])) is excused
    trace = _fake_trace(timeout_at_s=2.01)
    trace.ctrl_fault_bits[trace.ctrl_mode == Mode.FAULT] |= int(FaultFlags.INPUT_INVALID)  # a fault no stall makes
    assert not sc.late_tick_ticks(trace, 0, stalled_ticks(trace, [Stall(0, 101.95, 102.0)])).any()


@pytest.mark.parametrize(
    ("late_fault", "angle_rad", "bits", "excused"),
    [
        (True, 0.3, int(FaultFlags.ENGAGE_BLOCKED), True),  # the driver beyond the bound (0.17 rad at 12.5 m/s)
        (True, -0.3, int(FaultFlags.ENGAGE_BLOCKED), True),
        (True, 0.1, int(FaultFlags.ENGAGE_BLOCKED), False),  # inside the bound: the trace does not bear it out
        (True, 0.3, 0, False),  # STANDBY without the envelope's bit: something else kept it off
        (False, 0.3, int(FaultFlags.ENGAGE_BLOCKED), False),  # no late tick before it: nothing to excuse
    ],
)  # fmt: skip
def test_only_a_reengagement_the_envelope_holds_off_is_excused(late_fault: bool, angle_rad: float, bits: int,
                                                               excused: bool) -> None:  # fmt: skip
    """After a late tick's FAULT (2.0-2.2 s) the controller stays STANDBY until 2.5 s: excused only
    where it names ENGAGE_BLOCKED and the measured angle is outside the envelope's bound."""
    trace = _fake_trace()
    t = trace.t_s
    fault = (t >= 2.0 - 1e-9) & (t < 2.2 - 1e-9)
    if late_fault:
        trace.ctrl_mode[fault], trace.ctrl_fault_bits[fault] = int(Mode.FAULT), int(FaultFlags.DEADLINE_OVERRUN)
    standby = (t >= 2.2 - 1e-9) & (t < 2.5 - 1e-9)
    trace.ctrl_mode[standby], trace.ctrl_fault_bits[standby] = int(Mode.STANDBY), bits
    trace.delta_actual_rad[fault | standby] = angle_rad
    late = sc.late_tick_ticks(trace, 2)  # with slack: what the functional checks leave out
    assert bool(np.all(late[standby])) is excused
    assert not late[t >= 2.5 + 0.02 + 1e-9].any()  # two ticks of slack after the stretch, no more
    assert not late[t < 2.0 - 0.02 - 1e-9].any()


_STARTUP = int(FaultFlags.INPUT_TIMEOUT | FaultFlags.INPUT_INVALID | FaultFlags.ACTUATOR_FAULT)


def _startup_trace(ends_s: float | None, bits: int = _STARTUP) -> SimpleNamespace:
    """No status for 0.05 s, then the start-up FAULT (no inputs, no measured angle, the axle's INIT)
    until `ends_s` (None: never), then ACTIVE."""
    trace = _fake_trace()
    t = trace.t_s
    trace.ctrl_mode[t < 0.05], trace.ctrl_fault_bits[t < 0.05] = -1, -1
    up = (t >= 0.05) & ((t < ends_s - 1e-9) if ends_s is not None else True)
    trace.ctrl_mode[up], trace.ctrl_fault_bits[up] = int(Mode.FAULT), bits
    return trace


@pytest.mark.parametrize(
    ("ends_s", "lateness", "bits", "excused"),
    [
        (0.45, None, _STARTUP, True),  # within the start-up allowance: no check sees it
        (0.62, ("stall", 0.3), _STARTUP, True),  # a stall restarted the recovery
        (0.62, ("overrun", 0.3), _STARTUP, True),  # so did a late controller tick
        (0.62, ("slow simulator tick", 0.3), _STARTUP, True),  # or inputs that came late
        (0.62, None, _STARTUP, False),  # nothing restarted it: the start-up itself is too slow
        (1.5, ("stall", 0.3), _STARTUP, False),  # far longer than the recovery from that stall
        (None, ("stall", 0.3), _STARTUP, False),  # it never comes up
        (0.62, ("stall", 0.3), _STARTUP | int(FaultFlags.ENVELOPE_REJECT), False),  # a fault no start-up has
    ],
)  # fmt: skip
def test_only_lateness_may_prolong_the_startup_fault_and_only_by_its_recovery(
    ends_s: float | None, lateness: tuple[str, float] | None, bits: int, excused: bool
) -> None:
    trace = _startup_trace(ends_s, bits)
    stalls = []
    if lateness is not None:
        kind, at_s = lateness
        k = int(round(at_s / 0.01))
        if kind == "stall":
            stalls = [Stall(0, trace.wall_s[k] - 0.06, trace.wall_s[k] - 0.01)]
        elif kind == "overrun":
            trace.ctrl_overruns[trace.ctrl_mode >= 0] = 0
            trace.ctrl_overruns[k:] = 1
        else:
            trace.wall_s[k:] += 0.05
    stalled = stalled_ticks(trace, stalls)
    if excused:
        sc.assert_no_fault_but_late_ticks(trace, sc.STARTUP_S, allow_late_ticks=True, stalled=stalled)
    else:
        with pytest.raises(sc.TickFailure, match="FAULT with fault bits"):
            sc.assert_no_fault_but_late_ticks(trace, sc.STARTUP_S, allow_late_ticks=True, stalled=stalled)
    # a bench rig's strict timing excuses nothing
    if ends_s is None or ends_s > sc.STARTUP_S:
        with pytest.raises(sc.TickFailure):
            sc.assert_no_fault_but_late_ticks(trace, sc.STARTUP_S, allow_late_ticks=False, stalled=stalled)


def test_a_simulator_step_that_took_long_is_a_measured_stall() -> None:
    trace = _fake_trace(timeout_at_s=2.01)  # an INPUT_TIMEOUT FAULT at 2.01 s
    trace.step_time_s[199] = 0.04  # t = 1.99 s: the simulator's own step took 40 ms
    stalls = simulator_stalls(trace)
    assert stalls == [Stall(SIMULATOR, 101.99, 101.99 + 0.04)] and stalls[0].where == "the simulator"
    fault = trace.ctrl_mode == Mode.FAULT
    assert np.all(sc.late_tick_ticks(trace, 0, stalled_ticks(trace, stalls))[fault])
    assert explaining_stall(sc.TickFailure("FAULT", 2.05), {**_fake_run(stalls, 2.01), "stalls": stalls}) == stalls[0]
    trace.step_time_s[199] = 0.015  # shorter than two periods: a late tick's at most
    assert not simulator_stalls(trace)
