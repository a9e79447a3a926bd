"""The HIL scenarios, shared by the in-process tests (virtual bus, virtual time) and the
process tests (real `reachsteer run` against real `reachsteer sim`), and the models they use.

(a) sudden 8x5 m obstacle, low-insight driver (CAI 0.3, T_m 0.75 s)
(b) the same obstacle, high-insight driver (CAI 0.9, T_m 0.3 s)
(c)-(e) a steady intervention: a lead vehicle cruising 20 m ahead, 4 m to the right of the lane,
    with "mechanics" models that keep V_h above the activation threshold, so the controller is
    ACTIVE from ~1.1 s on and its command differs from the driver's; then a fault (c), a restart
    (d) or the frame flood (e).

Until trained networks exist in models/, (a) and (b) run with the analytic fixture networks of
the service tests: they exercise every mechanism, but "shared control avoids the obstacle" and
"the intervention stays small" need the real V_h/Q_h and are skipped without models/manifest.json.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.can import CanCodec, MonitorConfig
from controller.geometry import POLICY_FEATURES, POSE_FEATURES
from controller.loop import REQUIRED_INPUTS
from controller.manifest import load_manifest
from controller.safety import INFORMATIONAL, FaultFlags, Mode
from controller.safety.limits import Envelope, SteerLimitsConfig
from controller.resources import share_dir
from tests.controller import onnx_models as om
from tools.controller_setup import DEFAULT_MACHINE_SOURCE

# On a bench rig with its cores to itself, set REACHSTEER_HIL_STRICT_TIMING=1: a late tick then
# fails the process tests. On shared CI machines a late tick is reported, and only its own
# consequence (DEADLINE_OVERRUN -> FAULT -> recovery) is tolerated.
STRICT_TIMING = os.environ.get("REACHSTEER_HIL_STRICT_TIMING", "") not in ("", "0")

# Fewer healthy ticks before STANDBY/ACTIVE than on the car (100): shorter runs, same rule.
RECOVERY_TICKS = 20

SUDDEN = {"kind": "sudden_obstacle", "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "gap_m": 15.0, "v0_mps": 12.5,
          "pre_event_s": 1.5}  # fmt: skip
SCENARIO_A: dict[str, Any] = {"scenario": SUDDEN, "cai": 0.3, "driver": {"t_m_s": 0.75}, "duration_s": 4.5}
SCENARIO_B: dict[str, Any] = {"scenario": SUDDEN, "cai": 0.9, "driver": {"t_m_s": 0.3}, "duration_s": 4.5}
STEADY: dict[str, Any] = {
    # pre_event_s beyond the end: the lead never brakes and the driver keeps cruising in lane
    "scenario": {"kind": "lead_braking", "obstacle_a_m": 5.0, "obstacle_b_m": 2.5, "obstacle_y_m": -4.0,
                 "gap_m": 15.0, "v0_mps": 12.5, "pre_event_s": 30.0},
    "cai": 0.9,
    "duration_s": 3.0,
}  # fmt: skip
FAULT_AT_S = 1.6

# "The machine's intervention stays small" in (b): its steering change after the event is at most
# half of the driver's own mean steering (M.N.S.A.D., the simulator summary's mnsad_after_event;
# definition in docs/vsim.md, Summary). Measured with the shipped networks over
# driver-noise seeds (benchmarks/measure_intervention.py --seeds 12, reachability v3 with its safety margin):
# (b) 0.246-0.255, 0.210-0.263 at friction 0.75 / 0.9, 0.230-0.895 (median 0.256) at 4x the noise,
# 0.19 in the demo's scene over 6 s; (a) 0.96-1.00; (b) with gamma_min 0.9 (takes over) 0.52-0.53.
# Before the margin (20 seeds): (b) 0.219-0.233, (a) 2.48-2.63. With v1: (b) 0.24-0.25, (a) 0.82-1.52.
MNSAD_SMALL_MAX = 0.5
# (b)'s mean machine weight while following. With the shipped networks (reachability v3, a CARS as
# tight as the oracle's) the obstacle appears 0.35 s before the learned boundary: inside the machine's
# own reaction time (authority.cai_lead_s, 0.3 s), so eq 9 gives even the capable driver CAI 0 until
# his swerve keeps that margin, and the machine, which steers the way he does, holds gamma near 0.9
# for about 1 s: 0.61 in process (0.48-0.62 over 12 noise seeds; 0.55 before the networks' safety margin and
# the filter's margin as a time; v1, whose CARS started 3.8 m early, read 0.31). The properties
# are the small steering change (MNSAD_SMALL_MAX), less authority than the low-insight driver of the
# same scene gets (test_vsim; (a) 0.71) and this absolute bound, which a machine that takes over
# (gamma 0.9-1 throughout) fails.
GAMMA_CAPABLE_MAX = 0.65

# One of each injected fault on a required input; the window outlasts every timeout (5 cycles).
FAULTS: dict[str, dict[str, Any]] = {
    "drop": {"kind": "drop", "message": "INS_Motion", "duration_s": 0.3},
    "delay": {"kind": "delay", "message": "DRIVER_Input", "delay_s": 0.2, "duration_s": 0.3},
    "counter_jump": {"kind": "counter", "message": "INS_Pose", "mode": "jump", "duration_s": 0.3},
    "counter_repeat": {"kind": "counter", "message": "SBW_Feedback", "mode": "repeat", "duration_s": 0.3},
    "crc": {"kind": "crc", "message": "PERCEPTION_ObstacleCentre", "duration_s": 0.5},
    "stuck": {"kind": "stuck", "message": "OPERATOR_Arming", "duration_s": 0.8},
    "actuator": {"kind": "actuator", "duration_s": 0.3},
}


def fault(name: str, start_s: float = FAULT_AT_S) -> dict[str, Any]:
    return {**FAULTS[name], "start_s": start_s}


def real_models_dir() -> Path | None:
    try:
        d = share_dir("models")
    except FileNotFoundError:
        return None
    return d if (d / "manifest.json").is_file() else None


def real_policy_dir() -> Path | None:
    """The shipped models/ where its manifest lists a policy, else the first shipped networks'
    folder with the policy trained against them (models/candidates/v1; docs/rl.md: the policy
    trained against today's networks is not shipped)."""
    d = real_models_dir()
    for p in (d, d / "candidates" / "v1") if d is not None else ():
        if (p / "manifest.json").is_file() and load_manifest(p / "manifest.json").policy is not None:
            return p
    return None


needs_real_policy = pytest.mark.skipif(real_policy_dir() is None, reason="no trained policy shipped (models/, "
                                       "models/candidates/v1)")

needs_real_models = pytest.mark.skipif(
    real_models_dir() is None,
    reason="needs the trained V_h/Q_h (models/manifest.json absent): the fixture networks cannot avoid the obstacle",
)


def scenario_models(directory: Path) -> Path:
    """Best available networks for (a)/(b): the shipped ones, else the service tests' fixture."""
    return real_models_dir() or om.write_default_models(directory)


def steady_models(directory: Path) -> Path:
    """V_h = -5 everywhere (always above the -10 activation); Q_h grows fast away from
    delta* = 0.05 y_rel, so the driver's straight-ahead action has little insight (CAI ~ 0.2) and
    gamma is large; the policy steers away from the obstacle's axis (0.01 rad per metre)."""
    n = len(POSE_FEATURES)  # the fixtures' networks take the pose features (as the first shipped ones)
    w_opt = np.zeros(n)
    w_opt[POSE_FEATURES.index("y_rel_m")] = 0.05
    w_pol = np.zeros(len(POLICY_FEATURES))
    w_pol[POLICY_FEATURES.index("y_rel_m")] = 0.01
    return om.write_models(directory, om.vh_linear(np.zeros(n), -5.0), om.qh_quadratic(np.zeros(n), -5.0, w_opt, 100.0),
                           om.policy_linear(w_pol, 0.0))  # fmt: skip


def controller_raw(models_dir: Path, bus: dict[str, Any]) -> dict[str, Any]:
    """The controller configuration of every scenario (as a TOML-shaped dict)."""
    # the fixtures' analytic policy where they have one; the trained networks run the tools'
    # configured default machine action (whether or not a policy is shipped: test_vsim runs the
    # shipped policy on its own). The fixture networks live on the paper's V_h scale, the
    # defaults on the shipped networks': fixtures get the paper's authority settings.
    manifest = load_manifest(models_dir / "manifest.json")
    fixture = bool(manifest.vh.training.config.get("fixture"))
    source = "policy" if fixture and manifest.policy is not None else DEFAULT_MACHINE_SOURCE
    raw = {"bus": bus, "models": {"dir": str(models_dir), "action_source": source},
           "safety": {"modes": {"recovery_ticks": RECOVERY_TICKS}}}
    if fixture:  # ... and the paper's trigger: V_h alone (the steady scenes' lead lies beside the path)
        raw["authority"] = dict(om.PAPER_AUTHORITY)
        raw["held_path"] = {"enabled": False}
    return raw


# -- checks shared by the in-process and the process runs ------------------------------------


class TickFailure(AssertionError):
    """A check that failed at a tick: `t_s` is the simulated time of the first failing one (the
    HIL tests hold it against the host stalls measured around it)."""

    def __init__(self, message: str, t_s: float) -> None:
        super().__init__(f"{message} (first at t = {t_s:.2f} s)")
        self.t_s = t_s


class OutcomeFailure(AssertionError):
    """A check of the run's outcome (a collision, the size of the intervention) that failed: it
    needs the controller in the loop from `from_s` to `to_s` (simulated; the event to the collision
    or the end). The HIL tests hold it only against the host stalls that took the controller out
    of the loop in that window."""

    def __init__(self, message: str, from_s: float, to_s: float) -> None:
        super().__init__(f"{message} (the controller needed from t = {from_s:.2f} s to {to_s:.2f} s)")
        self.from_s, self.to_s = from_s, to_s


def assert_outcome(ok: bool, message: str, summary: dict[str, Any], *, until_collision: bool = False) -> None:
    """An OutcomeFailure unless `ok`; its window starts at the event and ends at the collision
    (`until_collision`, where there was one) or at the end of the run."""
    if not ok:
        o = summary["outcome"]
        end = o["t_collision_s"] if until_collision and o["t_collision_s"] is not None else o["duration_s"]
        raise OutcomeFailure(message, o["t_event_s"], end)


def assert_every_tick(ok: np.ndarray, trace: Any, message: str) -> None:
    """`ok` holds at every tick, else a TickFailure at the first tick where it does not."""
    bad = np.flatnonzero(~np.asarray(ok, dtype=bool))
    if bad.size:
        raise TickFailure(message, float(trace.t_s[bad[0]]))


_OVERRUN = int(FaultFlags.DEADLINE_OVERRUN)
_REAL = 0xFFFF & ~int(INFORMATIONAL)


_STALL_BITS = int(FaultFlags.DEADLINE_OVERRUN | FaultFlags.INPUT_TIMEOUT)  # all a host stall can cause
_TIMEOUT = int(FaultFlags.INPUT_TIMEOUT)

# The checks leave the start-up out: until then the controller is in FAULT for want of inputs.
STARTUP_S = 0.5
# What the start-up FAULT carries (controller/loop.py, safety/layer.py): no inputs yet (INPUT_TIMEOUT),
# no measured angle or speed yet (INPUT_INVALID: NaN), the axle's INIT (ACTUATOR_FAULT), a late tick.
_STARTUP_BITS = int(FaultFlags.INPUT_TIMEOUT | FaultFlags.INPUT_INVALID | FaultFlags.ACTUATOR_FAULT
                    | FaultFlags.DEADLINE_OVERRUN)  # fmt: skip
# From a late tick or a stall in the start-up to its end at most: every input valid again (the
# monitor's recovery_frames of the slowest required input, OPERATOR_Arming at 100 ms), then the
# recovery ticks, then a tick for the status to reach the simulator and one of margin.
STARTUP_RESTART_S = (MonitorConfig().recovery_frames * max(CanCodec().spec(n).cycle_time_s for n in REQUIRED_INPUTS)
                     + (RECOVERY_TICKS + 2) * 0.01)  # fmt: skip
SLOW_TICK_S = 0.020  # the simulator's tick this much beyond its period: its inputs stopped like a stall's


def _startup_disturbed(trace: Any, stalled: np.ndarray | None) -> np.ndarray:
    """Per tick: the controller's start-up recovery was restarted by lateness that is no controller
    defect: its own late tick (the status's overrun count rose), the simulator's late tick (its inputs
    came late: the first ticks' warm-up, a lock-step wait) or a measured host stall."""
    valid = trace.ctrl_mode >= 0
    seen = np.maximum.accumulate(np.where(valid, trace.ctrl_overruns, 0))
    out = valid & (trace.ctrl_overruns > np.r_[0, seen[:-1]])
    out[1:] |= np.diff(trace.wall_s) - 0.01 >= SLOW_TICK_S
    return out | stalled if stalled is not None else out


def startup_ticks(trace: Any, stalled: np.ndarray | None = None) -> np.ndarray:
    """The start-up FAULT (from the first tick to the first valid status that is not FAULT), where it
    outlasts STARTUP_S only because a late tick or a stall restarted its recovery: its bits are the
    start-up's alone and it ends within STARTUP_RESTART_S of the last such lateness in it. A start-up
    that never ends, ends later, or latched any other fault is not among them."""
    out = np.zeros(trace.steps, dtype=bool)
    up = np.flatnonzero((trace.ctrl_mode >= 0) & (trace.ctrl_mode != Mode.FAULT))
    if not up.size or trace.t_s[up[0]] <= STARTUP_S + 1e-9:
        return out
    end = up[0]
    bits = trace.ctrl_fault_bits[:end]
    if np.any((bits[bits >= 0] & _REAL) & ~_STARTUP_BITS):
        return out
    disturbed = np.flatnonzero(_startup_disturbed(trace, stalled)[:end])
    if disturbed.size and trace.t_s[end] <= trace.t_s[disturbed[-1]] + STARTUP_RESTART_S + 1e-9:
        out[:end] = True
    return out


def late_tick_ticks(trace: Any, slack_ticks: int, stalled: np.ndarray | None = None) -> np.ndarray:
    """The ticks a late controller tick alone explains: FAULT whose status names DEADLINE_OVERRUN
    as its only real fault bit (the status carries the bits latched since FAULT was entered, so
    the recovery ticks count, and any other fault during them does not), the silence just
    before (status not valid: the late tick itself, seen from the simulator), and `slack_ticks`
    either side (status and command a tick apart, the axle's hand-back). With slack (the
    functional checks' view) also the re-engagement the envelope held off after each such
    stretch (blocked_reengagement_ticks).

    `stalled` (the process tests: per tick, a host stall was measured just before it): also a
    FAULT whose real bits are DEADLINE_OVERRUN and INPUT_TIMEOUT alone, where INPUT_TIMEOUT first
    shows at a stalled tick: the controller woke from the stall to inputs that had gone stale
    while nothing ran (the simulator's frames included), which it rightly calls timed out.

    And the start-up FAULT where lateness alone made it outlast STARTUP_S (startup_ticks)."""
    real = trace.ctrl_fault_bits & _REAL
    fault = trace.ctrl_mode == Mode.FAULT
    late = fault & ((real == _OVERRUN) | startup_ticks(trace, stalled))
    if stalled is not None:
        starts = np.flatnonzero(fault & ~np.r_[False, fault[:-1]])
        ends = np.flatnonzero(fault & ~np.r_[fault[1:], False]) + 1
        for a, b in zip(starts, ends):
            timeouts = np.flatnonzero(real[a:b] & _TIMEOUT)
            if not np.any(real[a:b] & ~_STALL_BITS) and timeouts.size and stalled[a + timeouts[0]]:
                late[a:b] = True
    for k in np.flatnonzero(late[1:] & ~late[:-1]) + 1:  # each episode's first tick
        j = k - 1
        while j >= 0 and trace.ctrl_mode[j] < 0:
            late[j] = True
            j -= 1
    out = late.copy()
    for s in range(1, slack_ticks + 1):
        out[s:] |= late[:-s]
        out[:-s] |= late[s:]
    if slack_ticks:  # what the functional checks leave out: also the re-engagement the envelope held off
        out |= blocked_reengagement_ticks(trace, out)
    return out


_ENGAGE_BLOCKED = int(FaultFlags.ENGAGE_BLOCKED)
_ENVELOPE = Envelope(SteerLimitsConfig().build(), 0.01)  # the scenarios run the controller's default limits
_ANGLE_LSB_RAD = 1e-4  # SBW_Feedback's angle resolution: what the controller measured may differ by this


def blocked_reengagement_ticks(trace: Any, excused: np.ndarray) -> np.ndarray:
    """The ticks right after each `excused` stretch (a late tick's or a stall's FAULT) in which
    the envelope, not the controller, kept the command off: the FAULT handed the axle back to the
    driver, and the controller may engage again only once the measured angle is back inside the
    envelope's bound at its speed (controller/safety/layer.py, ENGAGE_BLOCKED). Each such tick is
    STANDBY with ENGAGE_BLOCKED in its status, and the trace's own angle confirms it: outside the
    bound at the tick or the one before (the status answers the previous tick's feedback). The
    stretch ends at the first tick that is not such, with two ticks of slack (status and command a
    tick apart, the axle's take-over). A controller that stays off for any other reason is not
    among them."""
    bound = np.array([_ENVELOPE.angle_bound_rad(float(v)) or 0.0 for v in trace.x[: trace.steps, 3]])
    outside = np.abs(trace.delta_actual_rad[: trace.steps]) > bound + _ANGLE_LSB_RAD
    outside[1:] |= outside[:-1].copy()
    blocked = ((trace.ctrl_mode == Mode.STANDBY) & ((trace.ctrl_fault_bits & _ENGAGE_BLOCKED) != 0) & outside)
    out = np.zeros(trace.steps, dtype=bool)
    for k in np.flatnonzero(excused[:-1] & ~excused[1:]) + 1:  # the first tick after each excused stretch
        j = k
        while j < trace.steps and blocked[j]:
            j += 1
        if j > k:
            out[k : min(j + 2, trace.steps)] = True
    return out


def assert_no_fault_but_late_ticks(trace: Any, after_s: float, allow_late_ticks: bool,
                                   stalled: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """No FAULT after `after_s`, except (with allow_late_ticks) one a late tick or a measured host
    stall alone explains (late_tick_ticks). Returns the ticks to leave out of the functional
    checks (empty without allow_late_ticks): those, their slack and the re-engagement the envelope
    held off after them (late_tick_ticks with slack)."""
    late = late_tick_ticks(trace, 0, stalled) if allow_late_ticks else np.zeros(trace.steps, dtype=bool)
    fault = (trace.ctrl_mode == Mode.FAULT) & (trace.t_s > after_s)
    bad = np.flatnonzero(fault & ~late)
    if bad.size:
        raise TickFailure(f"FAULT with fault bits {FaultFlags(int(trace.ctrl_fault_bits[bad[0]]) & 0xFFFF)!r}",
                          float(trace.t_s[bad[0]]))  # fmt: skip
    excused = late_tick_ticks(trace, 2, stalled) if allow_late_ticks else late
    if excused.any():
        print(f"  {int(np.sum(late))} ticks in FAULT after a late tick or a host stall; "
              f"{int(np.sum(excused))} ticks left out of the functional checks")  # fmt: skip
    return excused


def assert_healthy_intervention(summary: dict[str, Any], trace: Any, slack_ticks: int = 0,
                                allow_late_ticks: bool = False, stalled: np.ndarray | None = None) -> None:  # fmt: skip
    """The controller became ACTIVE after the event, the axle followed its commands (and only
    them), nothing faulted after start-up, every command stayed in the envelope. The status and
    the command of one controller tick arrive together; `slack_ticks` allows for a status frame
    that came a tick apart from its command (separate processes; there the envelope is checked
    on every recorded command frame instead: a tick may have seen two). `allow_late_ticks`
    (separate processes on a shared machine): a FAULT that a late tick alone explains, and its
    recovery, is no failure, nor (with `stalled`) one a measured host stall explains; any other
    fault is."""
    c = summary["controller"]
    assert c["seen"] and c["engagement_share_after_event"] > 0.0
    healthy = trace.t_s > STARTUP_S
    assert_no_fault_but_late_ticks(trace, STARTUP_S, allow_late_ticks, stalled)
    active = trace.ctrl_mode == Mode.ACTIVE
    near = active.copy()
    for s in range(1, slack_ticks + 1):
        near[s:] |= active[:-s]
        near[:-s] |= active[s:]
    following = trace.following & healthy
    assert_every_tick(near | ~following, trace, "the axle followed a command the controller did not call ACTIVE")
    if slack_ticks == 0:
        assert np.array_equal(following[healthy], active[healthy])
        assert_in_envelope(trace)


MAX_STEP_RAD = SteerLimitsConfig().max_rate_radps * 0.01 + 2e-4  # the envelope's step per tick + one CAN LSB each side


def assert_in_envelope(trace: Any) -> None:
    """Every command the axle followed lies in the controller's envelope, in angle and in rate
    (one command per tick: the in-process rig)."""
    f = trace.following
    assert np.all(np.abs(trace.delta_cmd_rad[f]) <= SteerLimitsConfig().max_angle_rad + 1e-9)
    both = f[1:] & f[:-1]
    assert np.all(np.abs(np.diff(trace.delta_cmd_rad))[both] <= MAX_STEP_RAD)


def assert_commands_in_envelope(commands: list[dict[str, float]]) -> None:
    """The same on the controller's command frames in the order sent (decoded SI values)."""
    angle = np.array([c["delta_f_cmd_rad"] for c in commands])
    active = np.array([c["cmd_active"] == 1 for c in commands])
    assert np.all(np.abs(angle[active]) <= SteerLimitsConfig().max_angle_rad + 1e-9)
    both = active[1:] & active[:-1]
    assert np.all(np.abs(np.diff(angle))[both] <= MAX_STEP_RAD)
