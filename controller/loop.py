"""The 100 Hz controller daemon (openpilot controlsd style): `update` computes one tick from
the latest checked inputs, `publish` sends the controller's own frames, `run` keeps the
fixed rate on absolute deadlines of an injected clock.

One tick: drain the receive queue (`bus.recv(timeout=0)` until empty, in this thread) ->
input monitor -> obstacle-frame features -> V_h -> intervention trigger (hysteresis; the
driver's held path certified clear blocks a start and ends a running one, his turning away from an
obstacle his course passes blocks a start, threat.py) ->
Q_h(x, u_d) -> CAA, CAI, gamma (eqs 8-10) -> machine action u_m (policy, or argmin of Q_h
over the steering grid, or the least-restrictive filter) -> blend (eq 11) -> safety layer (modes and hand-back, CARS shield,
shaping from the measured angle, final gate) -> send.

Nothing in a tick raises: an exception anywhere makes the command inactive with the
INTERNAL_ERROR bit. `update` needs no bus, so a log replay drives `receive` and `update`
with the log's timestamps and gets the same result as the car did.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from enum import IntEnum
from typing import Any, Protocol

import can
import numpy as np

from controller.authority import AuthorityParams, InterventionTrigger, allocate, blend, reachability_floor
from controller.can.codec import CanCodec
from controller.can.errors import DbcContractError, RxFault
from controller.can.monitor import InputMonitor
from controller.config import ControllerConfig
from controller.filter import LEFT, RIGHT, LeastRestrictiveFilter, safe_level
from controller.geometry import STATE_FEATURES, ObstacleFrame, nearest_frame, state_features
from controller.logs import EventLog
from controller.models import Inference, Models
from controller.recorder import BusRecorder
from controller.safety import INFORMATIONAL, CarsShield, FaultFlags, Mode, SafetyLayer, finite_or_zero
from controller.simclock import TIME_TOLERANCE_S, SimulationClock
from controller.threat import (PathScene, clearer_than, held_path, linear_angle_rad, path_escape, path_floor,
                              turning_away)

POSE, MOTION, DRIVER, SBW = "INS_Pose", "INS_Motion", "DRIVER_Input", "SBW_Feedback"
CENTRE, SHAPE, ARMING = "PERCEPTION_ObstacleCentre", "PERCEPTION_ObstacleShape", "OPERATOR_Arming"
OBSTACLE_MOTION, FRICTION = "PERCEPTION_ObstacleMotion", "ESC_Friction"
REQUIRED_INPUTS = (POSE, MOTION, DRIVER, SBW, CENTRE, SHAPE, ARMING)  # also OBSTACLE_MOTION if a network takes it
# ESC_Friction is optional: a car without an estimator never sends it and the nominal mu is
# used; once seen it is monitored like any other input (a lost estimator is a fault).
MONITORED_INPUTS = (*REQUIRED_INPUTS, OBSTACLE_MOTION, FRICTION)
COMMAND, STATUS, AUTHORITY = "REACHSTEER_Command", "REACHSTEER_Status", "REACHSTEER_Authority"
COMMAND_ANGLE = "delta_f_cmd_rad"


class SbwStatus(IntEnum):
    """SBW_Feedback.sbw_status; checked against the DBC's value table at start-up."""

    INIT = 0
    DRIVER = 1  # follows the driver, accepts commands
    COMMAND = 2  # follows the command
    FAULT = 3


SBW_FOLLOWS = (SbwStatus.DRIVER, SbwStatus.COMMAND)  # INIT and FAULT cannot follow a command
# The DBC value tables the code copies as enums: (message, signal, enum). A mismatch refuses to start.
VALUE_TABLES: tuple[tuple[str, str, type[IntEnum]], ...] = (
    ("REACHSTEER_Status", "mode", Mode),
    ("SBW_Feedback", "sbw_status", SbwStatus),
)


def check_value_tables(codec: CanCodec) -> None:
    """Each enum the code uses for a DBC signal has exactly the DBC's values and labels."""
    for message, signal, enum in VALUE_TABLES:
        dbc = dict(codec.spec(message).signals[signal].choices)
        code = {int(m): m.name for m in enum}
        for value in sorted(dbc.keys() | code.keys()):
            if dbc.get(value) != code.get(value):
                raise DbcContractError(
                    f"{message}.{signal}: value {value} is {dbc.get(value)!r} in the DBC's value table but "
                    f"{code.get(value)!r} in the code ({enum.__module__}.{enum.__name__}); refusing to start"
                )
_TIMEOUT_FAULTS = (RxFault.TIMEOUT, RxFault.NO_DATA)

# The tick accumulates fault bits as plain ints: IntFlag arithmetic costs a microsecond an operation.
_INPUT_TIMEOUT = int(FaultFlags.INPUT_TIMEOUT)
_INPUT_INVALID = int(FaultFlags.INPUT_INVALID)
_MODEL_ERROR = int(FaultFlags.MODEL_ERROR)
_NONFINITE_OUTPUT = int(FaultFlags.NONFINITE_OUTPUT)
_DEADLINE_OVERRUN = int(FaultFlags.DEADLINE_OVERRUN)
_ACTUATOR_FAULT = int(FaultFlags.ACTUATOR_FAULT)
_SEND_ERROR = int(FaultFlags.SEND_ERROR)
_INTERNAL_ERROR = int(FaultFlags.INTERNAL_ERROR)
_POLICY_FALLBACK = int(FaultFlags.POLICY_FALLBACK)
_SHIELD_ACTIVE = int(FaultFlags.SHIELD_ACTIVE)
_REAL = 0xFFFF & ~int(INFORMATIONAL)  # the bits that mean FAULT (as safety.faults.fault_bits)


class Clock(Protocol):
    def now(self) -> float: ...
    def sleep_until(self, deadline_s: float) -> None: ...


class MonotonicClock:
    """CLOCK_MONOTONIC; Python's sleep uses clock_nanosleep, so a deadline is met to tens of us."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline_s: float) -> None:
        delay = deadline_s - time.monotonic()
        if delay > 0.0:
            time.sleep(delay)


@dataclasses.dataclass(slots=True)  # not frozen: a frozen dataclass costs 3 us to build
class TickOutput:
    """Everything one tick decided; what `publish` sends and what a replay compares."""

    t_s: float
    mode: Mode
    active: bool
    command_angle_rad: float
    gamma: float  # of the command: 0 when inactive
    vh: float  # NaN when not computed this tick
    qh_driver: float
    caa: float
    cai: float
    u_m_rad: float
    target_angle_rad: float
    faults: FaultFlags
    # the encoded command frame, its raw angle checked by the wire gate; None after a tick exception
    frame: can.Message | None = dataclasses.field(default=None, compare=False, repr=False)


class Controller:
    def __init__(
        self,
        config: ControllerConfig,
        models: Models,
        bus: can.BusABC | None = None,
        *,
        clock: Clock | None = None,
        logger: Any = None,
        codec: CanCodec | None = None,
        recorder: BusRecorder | None = None,
    ) -> None:
        self.config = config
        self.bus = bus
        self.recorder = recorder  # records every frame drained (at the tick's time) and sent
        if clock is None:  # the configured one: the car's monotonic clock, or the simulator's (lock-step)
            path = config.loop.simulation_clock_path  # set whenever clock = simulation (LoopConfig checks it)
            clock = SimulationClock(path) if config.loop.clock == "simulation" and path is not None else MonotonicClock()
        self.clock: Clock = clock
        self.period_s = config.loop.period_s
        self.codec = codec or CanCodec(config.dbc)
        check_value_tables(self.codec)
        self.monitor = InputMonitor(self.codec, config.monitor, MONITORED_INPUTS)
        self._check_command_range()
        moving = models.uses("obstacle_vx_mps") or models.uses("obstacle_vy_mps")
        self._required = (*REQUIRED_INPUTS, OBSTACLE_MOTION) if moving else REQUIRED_INPUTS
        self._uses_friction = models.uses("friction_mu")
        # commands are shaped on the wire's grid and the encoded raw value is gated (WireGate)
        command_lsb_rad = self.codec.spec(COMMAND).signals[COMMAND_ANGLE].scale
        self.safety = SafetyLayer.from_config(config.safety, self.period_s, command_lsb_rad)
        # the calibrated thresholds of the loaded networks where the configuration sets none (docs/reachability.md)
        self._authority: AuthorityParams = models.authority(config.authority)
        self._trigger = InterventionTrigger(self._authority)  # the one place the intervention decision lives
        self._source = config.models.action_source
        self._filter_config = models.filter(config.filter)  # its margin on these networks' scale
        self._filter = LeastRestrictiveFilter(self._filter_config)
        if self._source == "policy" and models.policy is None:
            raise ValueError("models.action_source is 'policy' but no policy network is loaded")
        # The reachability action and the policy fallback: the shield's grid argmin, own buffers.
        self._argmin = CarsShield(config.safety.shield.build())
        self.inference = Inference(models, self._argmin.batch_size)
        self._size_floor_m = models.obstacle_size_floor_m()
        if self.safety.shield_batch_size not in (None, self._argmin.batch_size):
            raise ValueError("the shield and the action grid must have the same size")
        self.events = EventLog(logger if logger is not None else _NullLogger(), config.logging.rate_limit_s)

        self.ticks = 0
        self.overruns = 0
        self.send_errors = 0
        self.last_start_s = math.nan
        self.last_deadline_s = math.nan
        self.last_compute_s = 0.0
        self.max_compute_s = 0.0
        self.frames_drained = 0
        self.echoes = 0
        self._echo: dict[int, bytes] | None = {} if config.loop.own_echo else None  # id -> last frame sent
        self._pending = 0  # fault bits found outside update (deadline, send): reported next tick
        self._u_m_prev_rad: float | None = None
        self._committed = False  # this intervention's weight has risen above the floor (its side is a commitment)
        self._obstacle: tuple[float, float, float, float, float] | None = None  # x, y, yaw, a, b
        self._obstacle_vel_mps = (0.0, 0.0)  # obstacle frame; stays 0 when no network takes it
        self._held_path_vel_mps = (0.0, 0.0)  # the same where a network takes it, else the optional motion frame's
        self._obstacle_present = False
        self._obstacle_id: int | None = None
        self._obstacle_consistent_s: float | None = None
        # How long the two obstacle frames may disagree: the monitor's timeout of the shape frame.
        self._obstacle_mismatch_limit_s = self.codec.spec(SHAPE).cycle_time_s * config.monitor.timeout_cycles
        self._state = np.empty(len(STATE_FEATURES))  # this tick's state vector, written in place
        self._last_mode = Mode.OFF
        self._last_faults = 0
        self.last_output: TickOutput | None = None

    def _check_command_range(self) -> None:
        sig = self.codec.spec(COMMAND).signals[COMMAND_ANGLE]
        if sig.offset != 0.0:
            raise ValueError(f"{COMMAND}.{COMMAND_ANGLE}: the wire gate needs offset 0, the DBC has {sig.offset}")
        max_angle = self.config.safety.limits.max_angle_rad
        if not (sig.minimum <= -max_angle and max_angle <= sig.maximum):
            raise ValueError(
                f"safety.limits.max_angle_rad ({max_angle}) exceeds the DBC range of "
                f"{COMMAND}.delta_f_cmd_rad [{sig.minimum}, {sig.maximum}]"
            )

    # -- inputs ---------------------------------------------------------------------------

    def receive(self, msg: can.Message, now_s: float) -> None:
        """One received frame into the monitor (the replay entry point)."""
        if self.monitor.rx(msg, now_s) is RxFault.TX_ID_CONFLICT:
            self._pending |= _INPUT_INVALID
            self.events.add("warning", "tx_id_conflict", now_s, frame_id=f"0x{msg.arbitration_id:X}")

    def drain(self, now_s: float) -> int:
        """Every frame waiting on the bus, up to the per-tick cap; never blocks."""
        bus, n = self.bus, 0
        if bus is None:
            return 0
        cap = self.config.loop.max_frames_per_tick
        try:
            while n < cap:
                msg = bus.recv(timeout=0)
                if msg is None:
                    break
                n += 1
                if self._echo is not None and self._echo.get(msg.arbitration_id) == msg.data:
                    self.echoes += 1
                    continue
                self.receive(msg, now_s)
                if self.recorder is not None:
                    self.recorder.record(msg, now_s, is_rx=True)
            else:
                self.events.add("warning", "drain_capped", now_s, frames=n)
        except Exception as e:  # a failing bus shows up as input timeouts; say why once a while
            self.events.add("error", "bus_receive_error", now_s, error=repr(e))
        self.frames_drained += n
        return n

    def _input_faults(self) -> int:
        flags = 0
        for name in self._required:
            if not self.monitor.valid(name):
                timed_out = self.monitor.fault(name) in _TIMEOUT_FAULTS
                flags |= _INPUT_TIMEOUT if timed_out else _INPUT_INVALID
        if self._uses_friction and not self.monitor.valid(FRICTION):
            fault = self.monitor.fault(FRICTION)
            if fault is not RxFault.NO_DATA:  # never sent: no estimator, the nominal mu applies
                flags |= _INPUT_TIMEOUT if fault is RxFault.TIMEOUT else _INPUT_INVALID
        return flags

    def _friction_mu(self) -> float:
        """The estimate while the ESC sends a valid one, else the configured nominal mu."""
        v = self.monitor.values(FRICTION) if self.monitor.valid(FRICTION) else None
        return float(v["friction_mu"]) if v is not None and v["friction_valid"] else self.config.models.nominal_friction_mu

    def _update_obstacle(self, now_s: float) -> int:
        """Keep the last consistent description (both frames agree on id and validity); the two
        frames of one update arrive apart, so a short disagreement is normal, a long one is not."""
        centre, shape = self.monitor.values(CENTRE), self.monitor.values(SHAPE)
        motion = self.monitor.values(OBSTACLE_MOTION) if OBSTACLE_MOTION in self._required else shape
        if centre is None or shape is None or motion is None:
            return 0  # already an input fault
        if all(f["obstacle_id"] == centre["obstacle_id"] and f["obstacle_valid"] == centre["obstacle_valid"]
               for f in (shape, motion)):
            if centre["obstacle_id"] != self._obstacle_id:
                self._obstacle_id = centre["obstacle_id"]
                self._trigger.reset()  # another obstacle: its own V_h decides afresh whether to intervene
            self._obstacle_consistent_s = now_s
            self._obstacle_present = bool(centre["obstacle_valid"])
            self._obstacle = (
                centre["obstacle_x_m"], centre["obstacle_y_m"], shape["obstacle_yaw_rad"],
                shape["obstacle_a_m"], shape["obstacle_b_m"],
            )
            if motion is not shape:
                self._obstacle_vel_mps = (motion["obstacle_vx_mps"], motion["obstacle_vy_mps"])
            self._held_path_vel_mps = self._obstacle_vel_mps if motion is not shape else self._optional_motion(centre)
            return 0
        if self._obstacle_consistent_s is None or now_s - self._obstacle_consistent_s > self._obstacle_mismatch_limit_s:
            return _INPUT_INVALID
        return 0

    def _optional_motion(self, centre: dict[str, Any]) -> tuple[float, float]:
        """The obstacle's velocity for the held path where no network takes it: the motion frame's
        while it is valid and describes the same obstacle, else standing (the networks' view)."""
        m = self.monitor.values(OBSTACLE_MOTION) if self.monitor.valid(OBSTACLE_MOTION) else None
        if m is None or m["obstacle_id"] != centre["obstacle_id"] or not m["obstacle_valid"]:
            return (0.0, 0.0)
        return (m["obstacle_vx_mps"], m["obstacle_vy_mps"])

    # -- one tick -------------------------------------------------------------------------

    def update(self, now_s: float) -> TickOutput:
        """Compute this tick from the inputs received so far. Never raises."""
        try:
            out = self._update(now_s)
            self._record(out)
        except Exception as e:
            out = self._fail_safe(now_s, e)
        return out

    def _update(self, now_s: float) -> TickOutput:
        self.monitor.tick(now_s)
        faults = self._pending | self._input_faults()
        self._pending = 0
        faults |= self._update_obstacle(now_s)

        sbw = self.monitor.values(SBW)
        measured = sbw["delta_f_actual_rad"] if sbw is not None else math.nan
        if sbw is not None and sbw["sbw_status"] not in SBW_FOLLOWS:
            faults |= _ACTUATOR_FAULT
        motion, pose, driver = self.monitor.values(MOTION), self.monitor.values(POSE), self.monitor.values(DRIVER)
        arming = self.monitor.values(ARMING)
        armed = bool(arming is not None and arming["enable_request"])
        vx = motion["vx_mps"] if motion is not None else math.nan

        nan = math.nan
        vh = qh_d = caa = cai = gamma = u_m = nan
        # Without intervention the target is the driver's own angle, which a hand-back returns
        # to (a NaN target is a fault).
        target = driver["delta_d_rad"] if driver is not None else finite_or_zero(measured)
        intervene = False
        q_h = None
        if not faults & _REAL and self._obstacle_present:
            # No fault bit means every required input is valid, so none of these is None.
            vh, qh_d, caa, cai, gamma, u_m, faults = self._reachability(now_s, pose, motion, driver, measured, faults)
            if faults & _REAL:
                self._u_m_prev_rad = None  # a failed tick is a gap for the policy's own history too
                self._committed = False
            else:
                intervene = self._trigger.intervening
                if intervene:
                    target = float(blend(gamma, u_m, driver["delta_d_rad"]))
                q_h = self.inference.qh_grid
        else:
            self._u_m_prev_rad = None  # the machine action's history restarts after a gap
            self._committed = False

        driver_angle = driver["delta_d_rad"] if driver is not None else None
        s = self.safety.update(
            armed=armed, intervene=intervene, faults=faults, measured_angle_rad=measured,
            vx_mps=vx, target_angle_rad=target, q_h=q_h, driver_angle_rad=driver_angle,
        )
        # An inactive frame carries the measured angle only while the feedback is fresh (valid;
        # an invalid feedback is an input fault, so the layer never commands from it), else 0.0.
        command_rad = s.command_angle_rad if s.active or self.monitor.valid(SBW) else 0.0
        out = TickOutput(  # gamma 0 while handing back: the machine adds no action of its own
            now_s, s.mode, s.active, command_rad, gamma if s.active and intervene else 0.0,
            vh, qh_d, caa, cai, u_m, s.target_angle_rad, s.faults,
        )
        out.frame = self._command_frame(out)
        wire = self.codec.unpack(out.frame).raw  # the integers that go on the bus
        if out.active and not (wire["cmd_active"] == 1 and self.safety.check_wire(wire[COMMAND_ANGLE], vx, measured, driver_angle)):
            # what would go on the wire breaks a limit: inactive, ENVELOPE_REJECT, FAULT (the layer is there now)
            out.mode, out.active, out.gamma = Mode.FAULT, False, 0.0
            out.command_angle_rad = finite_or_zero(measured)  # valid: the tick had no input fault
            out.faults = FaultFlags(int(out.faults) | int(FaultFlags.ENVELOPE_REJECT))
            out.frame = self._command_frame(out)
            self.events.add("error", "wire_gate_reject", now_s, raw=self.codec.unpack(out.frame).raw[COMMAND_ANGLE])
        if out.mode in (Mode.FAULT, Mode.OFF) or not self._obstacle_present:
            # so does the intervention: after a gap it needs V_h above the threshold again; FAULT
            # also covers what the safety layer found (shield, shaping, gates) and its recovery,
            # OFF a disarmed controller (re-arming is a new engagement)
            self._trigger.reset()
        return out

    def _reachability(self, now_s: float, pose: Any, motion: Any, driver: Any, measured: float, faults: int):
        """V_h, Q_h(x, u_d), CAA, CAI, gamma and u_m for a described obstacle and valid inputs;
        steps the intervention trigger with this tick's V_h and Q_h(x, u_d).

        One Q_h batch over the steering grid per tick (row 0 is u_d clipped into the envelope):
        its minimum gives CAI (authority.cai), and while intervening the machine
        action comes from it: the argmin (reachability), or the least-restrictive filter. The
        shield later reuses its grid rows (the Inference keeps them for this tick's state).
        The policy runs every tick: it needs its own previous action.
        """
        ox, oy, oyaw, a, b = self._obstacle  # type: ignore[misc]
        vx = motion["vx_mps"]
        x = (pose["x_m"], pose["y_m"], motion["yaw_rad"], vx, motion["vy_mps"], motion["yaw_rate_radps"])
        # the networks' view: the obstacle's frame nearest the car's heading (their data's), and never smaller
        # than their data (a containing ellipse); the held path keeps the obstacle as reported
        net = nearest_frame(x[2], ObstacleFrame(oyaw, a, b, self._obstacle_vel_mps))
        a_floor_m, b_floor_m = self._size_floor_m
        state = state_features(x, (ox, oy), net.yaw_rad, max(net.a_m, a_floor_m), max(net.b_m, b_floor_m), net.vel_mps,
                               self._friction_mu(), out=self._state)  # fmt: skip
        delta_d, torque_d = driver["delta_d_rad"], driver["torque_d_nm"]
        inf = self.inference
        nan = math.nan
        bound = self.safety.envelope.angle_bound_rad(vx)  # None: too fast for any command
        grid = q = None
        try:
            inf.set_state(state, torque_d)
            vh = inf.vh()
            if bound is not None:
                got = self._argmin.evaluate(delta_d, bound, inf.qh_grid)
                if got is None:
                    return vh, nan, nan, nan, nan, nan, faults | _MODEL_ERROR
                grid, q = got
            # row 0 of the grid batch is u_d clipped into the envelope
            qh_d = float(q[0]) if q is not None and -bound <= delta_d <= bound else inf.qh(delta_d)  # type: ignore[operator]
        except Exception as e:
            self.events.add("error", "model_error", now_s, error=repr(e))
            return nan, nan, nan, nan, nan, nan, faults | _MODEL_ERROR
        if not (math.isfinite(vh) and math.isfinite(qh_d)):
            return vh, qh_d, nan, nan, nan, nan, faults | _NONFINITE_OUTPUT
        # the held path certifies the driver's own action; computed only where it can decide: a
        # start (which needs V_h above the activation anyway) and, with a release margin, the end
        hp = self.config.held_path
        running = self._trigger.intervening
        margin = hp.release_margin_m if running else hp.margin_m
        # every path check of this tick asks about the same state, obstacle and friction: one scene, built only
        # where a check can run (an intervention needs V_h above the activation to start)
        checkable = hp.enabled and (running or vh > self._authority.vh_activation)
        decides = checkable and margin is not None
        scene = self._scene(x) if checkable else None  # type: ignore[arg-type]
        # turning away blocks a start only: as a release it handed a capable driver back mid-swerve and the
        # machine re-engaged on his return (scenario b's M.N.S.A.D. 0.26 -> 0.28; docs/shared_control.md)
        clear = decides and (held_path(hp, scene, delta_d, margin).clear  # type: ignore[arg-type]
                             or (hp.turning_away and not running and turning_away(hp, scene, delta_d, margin)))  # type: ignore[arg-type]
        intervening = self._trigger.update(vh, qh_d, path_clear=clear, vx_mps=vx)
        q_best = float(q[1:].min()) if q is not None else None
        caa_a, cai_a, gamma_a = allocate(vh, qh_d, self._authority, intervening, q_best=q_best)
        caa, cai, gamma = float(caa_a), float(cai_a), float(gamma_a)
        if not intervening:
            self._filter.reset()
        # the path model's guidance (threat.py) asks the same angles more than once a tick: one memo per tick
        guided = intervening and hp.enabled and hp.path_escape
        path_clear = self._path_clear(scene, hp.margin_m) if guided else None  # type: ignore[arg-type]
        if self._source == "reachability" or (self._source == "filter" and bound is None):
            if not intervening:
                u_m = nan
            elif q is None:
                u_m = delta_d
            elif self.config.filter.argmin_side_hold:
                # while the machine has only nudged (its weight at a floor below half all through this intervention:
                # the driver held the majority of the command, so the car's course is his), the driver's side may
                # replace its own; once the weight has risen above the floor, the side it steered is a commitment
                nudged = not self._committed and self._authority.gamma_min < 0.5
                tie = self._tie_side(scene, float(grid[-1])) if hp.enabled and self._filter.side == 0 else 0  # type: ignore[arg-type, index]
                pick = self._filter.argmin(delta_d, grid, q[1:], nudged, tie)
                u_m = pick.u_m_rad
                if hp.enabled and hp.guides_argmin and (delta_d - u_m) * pick.side > 0.0 and clearer_than(
                        held_path(hp, scene, delta_d, 0.0), held_path(hp, scene, u_m, 0.0)):  # type: ignore[arg-type]
                    u_m = delta_d  # further out on the machine's own side, and clearer by the path model
                if path_clear is not None and not path_clear(u_m):
                    bounds = (float(grid[-1]), float(grid[0])) if pick.side == LEFT else (float(grid[0]), float(grid[-1]))  # type: ignore[index]
                    u_m = path_escape(u_m, bounds, path_clear)  # widened on its side, or across where only the other clears
            else:
                u_m = self._argmin.pick(q, delta_d).target_rad
        elif self._source == "filter":
            u_m = self._filter.step(delta_d, grid, q[1:]).u_m_rad if intervening else nan
        else:
            u_prev = self._u_m_prev_rad if self._u_m_prev_rad is not None else measured
            try:
                u_m = inf.policy(vh, caa, cai, gamma, delta_d, torque_d, u_prev)
            except Exception as e:
                self.events.add("error", "model_error", now_s, error=repr(e))
                return vh, qh_d, caa, cai, gamma, nan, faults | _MODEL_ERROR
            if not math.isfinite(u_m):
                faults |= _POLICY_FALLBACK
                if bound is None:
                    u_m = delta_d  # the safety layer keeps the command inactive at this speed
                else:
                    u_m = self._argmin.pick(q, delta_d).target_rad
            self._u_m_prev_rad = u_m
        # the argmin's or the filter's u_m is an escape; a learned policy's is not, and keeps the weights it was trained with
        escape = self._source != "policy" or bool(faults & _POLICY_FALLBACK)
        if intervening and q is not None and self._authority.reachability_floor:
            # the safety layer's part of eq 10: the blend keeps the safe level wherever u_m does
            gamma = reachability_floor(gamma, u_m, delta_d, grid, q[1:], safe_level(self._filter_config, q[1:]),
                                       u_m_is_escape=escape)  # fmt: skip
        if path_clear is not None and escape:
            gamma = path_floor(gamma, u_m, delta_d, path_clear)
        self._committed = intervening and (self._committed or gamma > self._authority.gamma_min)
        return vh, qh_d, caa, cai, gamma, u_m, faults

    def _tie_side(self, scene: PathScene, bound_rad: float) -> int:
        """For a side taken afresh where Q_h ties: the one side whose held path clears the obstacle by the
        margin while the other's does not, each probed at the largest angle the path model trusts (inside
        the envelope's bound); 0 where both or neither clear (a centred obstacle)."""
        hp = self.config.held_path
        e = min(bound_rad, linear_angle_rad(hp, scene))
        left, right = held_path(hp, scene, e).clear, held_path(hp, scene, -e).clear
        return LEFT if left and not right else RIGHT if right and not left else 0

    def _path_clear(self, scene: PathScene, margin_m: float) -> Callable[[float], bool]:
        """Whether the held path of an angle clears the obstacle by margin_m, remembered per angle (this tick's scene)."""
        seen: dict[float, bool] = {}

        def clear(delta_rad: float) -> bool:
            if delta_rad not in seen:
                seen[delta_rad] = held_path(self.config.held_path, scene, delta_rad, margin_m).clear
            return seen[delta_rad]

        return clear

    def _scene(self, x: tuple[float, float, float, float, float, float]) -> PathScene:
        """This tick's state and obstacle for the path checks, on the envelope's vehicle model."""
        limits = self.safety.envelope.limits
        return PathScene(x, self._obstacle, self._held_path_vel_mps, self._friction_mu(),  # type: ignore[arg-type]
                         limits.wheelbase_m, limits.understeer_gradient_radpmps2)  # fmt: skip

    def _fail_safe(self, now_s: float, error: Exception) -> TickOutput:
        """After an unexpected exception: FAULT through the safety layer, else by hand. Never
        raises: each step that may fail (the monitor, the layer, the logger) is guarded alone."""
        self._log_quietly("tick_exception", now_s, error=repr(error))
        measured = self._inactive_angle_rad()
        faults = FaultFlags.INTERNAL_ERROR
        mode = Mode.FAULT
        self._trigger.reset()
        try:
            s = self.safety.update(
                armed=False, intervene=False, faults=faults, measured_angle_rad=measured,
                vx_mps=math.nan, target_angle_rad=math.nan, q_h=None,
            )
            mode, faults = s.mode, s.faults | faults
        except Exception as e:
            self._log_quietly("tick_exception", now_s, key="fail_safe_exception", error=repr(e))
        nan = math.nan
        out = TickOutput(now_s, mode, False, measured, 0.0, nan, nan, nan, nan, nan, nan, faults)
        try:
            self._record(out)
        except Exception as e:  # the log of the tick failed (a broken monitor report): count it anyway
            self.ticks += 1
            self.last_output = out
            self._log_quietly("tick_exception", now_s, key="record_exception", error=repr(e))
        return out

    def _log_quietly(self, event: str, now_s: float, **fields: Any) -> None:
        """An error event that cannot itself raise (the logger may be what is broken)."""
        try:
            self.events.add("error", event, now_s, **fields)
        except Exception:
            pass  # nothing left to report to; the status frame's INTERNAL_ERROR bit says it

    def _record(self, out: TickOutput) -> None:
        self.ticks += 1
        self.last_output = out
        faults = int(out.faults)
        real = faults & _REAL
        if out.mode is not self._last_mode:
            self.events.add("info", "mode_change", out.t_s, key=f"mode:{out.mode.name}",
                            **{"from": self._last_mode.name, "to": out.mode.name, "faults": _names(out.faults)})
        if real & ~self._last_faults:
            self.events.add("warning", "fault", out.t_s, key=f"fault:{real}",
                            faults=_names(FaultFlags(real)), inputs=self._input_report())
        if faults & _POLICY_FALLBACK:
            self.events.add("warning", "policy_fallback", out.t_s)
        self._last_mode, self._last_faults = out.mode, faults

    def _input_report(self) -> dict[str, str]:
        report = {}
        for name in (*self._required, FRICTION):
            st = self.monitor.status(name)
            if not st.valid and not (name == FRICTION and st.fault is RxFault.NO_DATA):
                report[name] = f"{st.fault.name}" + (f" (last reject: {st.last_reject_detail})" if st.last_reject_detail else "")
        return report

    # -- output ---------------------------------------------------------------------------

    def frames(self, out: TickOutput) -> list[can.Message]:
        """Command, status and authority frames of a tick; the command first."""
        enc = self.codec.encode
        # the frame the wire gate checked; an active output without one is never sent as active
        frames = [out.frame if out.frame is not None else self._command_frame(out) if not out.active
                  else self.inactive_command()]
        try:
            frames.append(enc(STATUS, {
                "mode": int(out.mode),
                "shield_active": 1 if out.faults & _SHIELD_ACTIVE else 0,
                "fault_bits": int(out.faults) & 0xFFFF,
                "compute_time_s": self.last_compute_s,
                "overrun_count": min(self.overruns, 0xFFFF),
            }, saturate=True))
            frames.append(enc(AUTHORITY, {
                "v_h": finite_or_zero(out.vh), "q_h_driver": finite_or_zero(out.qh_driver),
                "caa": finite_or_zero(out.caa), "cai": finite_or_zero(out.cai),
            }, saturate=True))
        except Exception as e:  # telemetry only; the command frame is already built
            self.events.add("error", "status_encode_error", out.t_s, error=repr(e))
        return frames

    def _command_frame(self, out: TickOutput) -> can.Message:
        try:
            return self.codec.encode(COMMAND, {
                COMMAND_ANGLE: out.command_angle_rad, "cmd_active": int(out.active), "gamma": out.gamma,
            })
        except Exception as e:  # cannot happen inside the envelope; if it does, let go
            self._pending |= _INTERNAL_ERROR
            self.events.add("error", "command_encode_error", out.t_s, error=repr(e))
            return self.inactive_command()

    def inactive_command(self) -> can.Message:
        return self.codec.encode(COMMAND, {COMMAND_ANGLE: self._inactive_angle_rad(), "cmd_active": 0, "gamma": 0.0})

    def _inactive_angle_rad(self) -> float:
        """What an inactive frame carries: the measured angle while the steer-by-wire feedback
        is valid (fresh), else 0.0 (docs/safety.md). Never raises (the monitor may be broken)."""
        try:
            sbw = self.monitor.values(SBW)
            if sbw is None or not self.monitor.valid(SBW):
                return 0.0
            return finite_or_zero(float(sbw["delta_f_actual_rad"]))
        except Exception:
            return 0.0

    def publish(self, out: TickOutput) -> None:
        """Send this tick's frames; a failing send is SEND_ERROR on the next tick, never a raise."""
        if self.bus is None:
            return
        for msg in self.frames(out):
            try:
                self.bus.send(msg)
            except Exception as e:
                self.send_errors += 1
                self._pending |= _SEND_ERROR
                self.events.add("error", "send_error", out.t_s, error=repr(e))
                continue
            if self._echo is not None:
                self._echo[msg.arbitration_id] = bytes(msg.data)
            if self.recorder is not None:
                self.recorder.record(msg, out.t_s, is_rx=False)

    def step(self) -> TickOutput:
        """drain -> update -> publish at the clock's now; measures the compute time."""
        t0 = self.clock.now()
        self.last_start_s = t0
        self.drain(t0)
        out = self.update(t0)
        self.publish(out)
        dt = self.clock.now() - t0
        self.last_compute_s = dt
        if dt > self.max_compute_s:
            self.max_compute_s = dt
        return out

    # -- fixed rate -----------------------------------------------------------------------

    def run(self, should_stop: Callable[[], bool], on_slack: Callable[[], None] | None = None) -> None:
        """Tick on the absolute deadlines t0 + k*period until should_stop(); then send the final
        inactive command. A tick finishing after the next deadline is an overrun: counted,
        DEADLINE_OVERRUN on the next tick, and the missed deadlines are skipped, not caught up."""
        clock, period = self.clock, self.period_s
        t0 = clock.now()
        k = 0
        try:
            while not should_stop():
                deadline = t0 + k * period
                self.last_deadline_s = deadline
                clock.sleep_until(deadline)
                self.step()
                done = clock.now()
                # ending on the next deadline is on time: on the simulation clock it is where the simulator, its
                # command taken, already stepped on; floats put it a few 1e-12 s either side (a false overrun)
                if done > deadline + period + TIME_TOLERANCE_S:
                    self.overruns += 1
                    self._pending |= _DEADLINE_OVERRUN
                    self.events.add("warning", "deadline_overrun", done, late_s=done - deadline - period)
                    k = math.floor((done - t0) / period) + 1
                else:
                    k += 1
                self.events.flush()  # after the frames are out: stdout may be slow
                if on_slack is not None:
                    on_slack()
        finally:
            self.stop()

    def stop(self) -> None:
        """Final inactive command (and status) so the steer-by-wire follows the driver now."""
        if self.bus is None:
            return
        try:
            msg = self.inactive_command()
            self.bus.send(msg)
            if self.recorder is not None:
                self.recorder.record(msg, self.clock.now(), is_rx=False)
        except Exception as e:
            self.events.add("error", "final_command_send_error", self.clock.now(), error=repr(e))
        self.events.flush()


def _names(flags: FaultFlags) -> list[str]:
    named = [f.name for f in FaultFlags if f & flags]
    unnamed = int(flags) & ~sum(int(f) for f in FaultFlags)
    return named + [f"bit{i}" for i in range(16) if unnamed >> i & 1]


class _NullLogger:
    def __getattr__(self, name: str) -> Callable[..., None]:
        return lambda *a, **k: None

