"""Input monitoring of received frames, in the manner of panda's rx checks.

Per monitored message, every frame goes through, in order: frame type, DLC, CRC (codec),
alive counter, range (codec), plausibility. The first failing check rejects the frame
whole and is reported; only a frame that passes all of them replaces the message's
latest values. Validity:

- a message is valid after `recovery_frames` consecutive accepted frames: at start,
  after a timeout and after a counter-error latch;
- it times out when no frame has been accepted for `timeout_cycles` x its DBC cycle time
  (strictly later than that); the counter history is then forgotten;
- counter errors (repeat or jump) count up, accepted frames count down (not below 0);
  reaching `counter_error_limit` makes the message invalid (COUNTER_LIMIT).

Other rejected frames (CRC, range, ...) do not invalidate a message by themselves; if
they persist, the message times out. The counter is tracked over every frame whose CRC
is good, so one out-of-range frame does not also cost the next frame a counter error.

Time is the caller's `now_s` (a monotonic clock), never read here: replay is deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Callable, Iterable, Mapping, NamedTuple

import can
from pydantic import BaseModel, ConfigDict, Field

from controller.can import e2e
from controller.can.codec import CanCodec, MessageSpec
from controller.can.errors import CanFrameError, RxFault

# values -> None if plausible, else (signal, reason)
Plausibility = Callable[[Mapping[str, float]], "tuple[str, str] | None"]


class MonitorConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    timeout_cycles: int = Field(
        5, ge=1, description="DBC cycle times without an accepted frame after which a message times out"
    )
    counter_error_limit: int = Field(
        3, ge=1, le=100, description="counter errors (each accepted frame forgives one) that make a message invalid"
    )
    recovery_frames: int = Field(
        3, ge=1, le=1000, description="consecutive accepted frames before an invalid message is valid (also at start)"
    )
    max_lateral_accel_mps2: float = Field(
        30.0, gt=0.0, description="INS_Motion plausibility: |vx * yaw_rate| above this means one of them is wrong"
    )
    min_obstacle_semi_axis_m: float = Field(
        0.1, gt=0.0, description="PERCEPTION_ObstacleShape plausibility: smallest semi-axis (a or b) of a valid obstacle"
    )
    max_obstacle_speed_mps: float = Field(
        50.0, gt=0.0, description="PERCEPTION_ObstacleMotion plausibility: obstacle speed over the ground (180 km/h)"
    )
    friction_mu_range: tuple[float, float] = Field(
        (0.05, 1.3), description="ESC_Friction plausibility: a valid estimate outside this is no road surface"
    )
    # Rate of change per frame (docs/can.md, "Rate plausibility"): |change| <= rate * dt + allowance,
    # dt = max(one DBC cycle, time since the message's last accepted frame). The rates are what a
    # car can do (friction mu <= 1.2 on dry asphalt, 1.2 g = 11.8 m/s^2), with margin; each
    # allowance covers the sensor noise of two frames (5 sigma of the difference) and the LSB.
    max_long_accel_mps2: float = Field(15.0, gt=0.0, le=100.0, description="vx: mu 1.2 x g = 11.8 m/s^2, + 25 %")
    max_lat_vel_rate_mps2: float = Field(
        30.0, gt=0.0, le=200.0, description="vy: dvy/dt = a_y - vx*r, both terms at most mu*g: 2 x 15 m/s^2"
    )
    max_yaw_accel_radps2: float = Field(
        15.0, gt=0.0, le=200.0, description="yaw rate: 2*mu*g/L (both axles at friction, I_z = m*lf*lr) = 8.4 "
        "rad/s^2 at L = 2.8 m, + 80 %",
    )
    max_yaw_rate_radps: float = Field(2.0, gt=0.0, le=10.0, description="yaw angle: the DBC's yaw-rate range")
    max_speed_mps: float = Field(45.0, gt=0.0, le=200.0, description="position: |(dx, dy)|, the DBC's vx and vy ranges")
    max_wheel_angle_rate_radps: float = Field(
        2.5, gt=0.0, le=50.0, description="measured and driver's front-wheel angle: a 2150 deg/s hand wheel at 15:1 "
        "(drivers reach 1000-1500 deg/s, rack actuators about 1 rad/s)",
    )
    speed_allowance_mps: float = Field(0.3, ge=0.0, le=5.0, description="vx, vy: INS noise 0.04 m/s (1 sigma)")
    yaw_rate_allowance_radps: float = Field(0.1, ge=0.0, le=1.0, description="yaw rate: noise 0.01 rad/s (1 sigma)")
    yaw_allowance_rad: float = Field(0.05, ge=0.0, le=1.0, description="yaw: noise 4 mrad (1 sigma)")
    position_allowance_m: float = Field(0.3, ge=0.0, le=10.0, description="position: noise 0.04 m (1 sigma)")
    wheel_angle_allowance_rad: float = Field(0.015, ge=0.0, le=0.5, description="angles: noise 2 mrad (1 sigma)")


def plausibility_checks(config: MonitorConfig) -> dict[str, Plausibility]:
    """Cross-signal checks that a per-signal DBC range cannot express, per message name."""

    def ins_motion(v: Mapping[str, float]) -> tuple[str, str] | None:
        lateral = abs(v["vx_mps"] * v["yaw_rate_radps"])
        if lateral > config.max_lateral_accel_mps2:
            return "yaw_rate_radps", f"|vx*yaw_rate| = {lateral:.1f} m/s^2 exceeds {config.max_lateral_accel_mps2:g}"
        return None

    def obstacle_shape(v: Mapping[str, float]) -> tuple[str, str] | None:
        if not v["obstacle_valid"]:
            return None  # "no obstacle": the shape signals carry no meaning
        # Either semi-axis may be the larger: a lies along the obstacle's heading, b across it, and an
        # obstacle wider than it is long, seen along the lane, is the networks' own representation
        # (their data draw a and b independently). An a >= b rule faulted the controller before every
        # near-round obstacle (a 4.3 x 4.5 m one) and would flicker with a noisy estimate of a circle.
        for name in ("obstacle_a_m", "obstacle_b_m"):
            if v[name] < config.min_obstacle_semi_axis_m:
                return name, f"{v[name]:g} m below {config.min_obstacle_semi_axis_m:g} m"
        return None

    def obstacle_motion(v: Mapping[str, float]) -> tuple[str, str] | None:
        if not v["obstacle_valid"]:
            return None
        speed = (v["obstacle_vx_mps"] ** 2 + v["obstacle_vy_mps"] ** 2) ** 0.5
        if speed > config.max_obstacle_speed_mps:
            return "obstacle_vx_mps", f"obstacle speed {speed:.1f} m/s exceeds {config.max_obstacle_speed_mps:g}"
        return None

    def friction(v: Mapping[str, float]) -> tuple[str, str] | None:
        lo, hi = config.friction_mu_range
        if v["friction_valid"] and not lo <= v["friction_mu"] <= hi:
            return "friction_mu", f"{v['friction_mu']:g} outside [{lo:g}, {hi:g}]"
        return None

    return {
        "INS_Motion": ins_motion,
        "PERCEPTION_ObstacleShape": obstacle_shape,
        "PERCEPTION_ObstacleMotion": obstacle_motion,
        "ESC_Friction": friction,
    }


class RateBound(NamedTuple):
    """|change| <= rate * dt + allowance between two accepted frames of one message."""

    signals: tuple[str, ...]  # one signal, or (x, y): the change of the planar vector
    rate: float  # per second
    allowance: float  # per frame, absolute
    wraps: bool = False  # an angle in [-pi, pi]: the change is wrapped


def rate_bounds(config: MonitorConfig) -> dict[str, tuple[RateBound, ...]]:
    """Per message name: the physical rate bounds of every signal that sets a limit or feeds the
    networks (speed, yaw rate, pose, the measured and the driver's angle)."""
    c = config
    return {
        "INS_Motion": (
            RateBound(("vx_mps",), c.max_long_accel_mps2, c.speed_allowance_mps),
            RateBound(("vy_mps",), c.max_lat_vel_rate_mps2, c.speed_allowance_mps),
            RateBound(("yaw_rate_radps",), c.max_yaw_accel_radps2, c.yaw_rate_allowance_radps),
            RateBound(("yaw_rad",), c.max_yaw_rate_radps, c.yaw_allowance_rad, wraps=True),
        ),
        "INS_Pose": (RateBound(("x_m", "y_m"), c.max_speed_mps, c.position_allowance_m),),
        "SBW_Feedback": (RateBound(("delta_f_actual_rad",), c.max_wheel_angle_rate_radps, c.wheel_angle_allowance_rad),),
        # Not the driver's torque: a pedal request may step from full drive to full brake in one
        # frame (the simulated driver does), and it sets no limit; its DBC range still applies.
        "DRIVER_Input": (RateBound(("delta_d_rad",), c.max_wheel_angle_rate_radps, c.wheel_angle_allowance_rad),),
    }


def rate_violation(
    bounds: tuple[RateBound, ...], values: Mapping[str, float], previous: Mapping[str, float], dt_s: float
) -> tuple[str, str] | None:
    """None if every bound holds from `previous` to `values` over dt_s, else (signal, reason)."""
    for b in bounds:
        if len(b.signals) == 1:
            change = abs(values[b.signals[0]] - previous[b.signals[0]])
            if b.wraps:
                change = abs((change + math.pi) % (2.0 * math.pi) - math.pi)
        else:
            change = math.hypot(*(values[n] - previous[n] for n in b.signals))
        limit = b.rate * dt_s + b.allowance
        if not change <= limit:
            return "/".join(b.signals), f"changed by {change:.6g} in {dt_s * 1e3:.1f} ms, at most {limit:.6g}"
    return None


@dataclass(frozen=True, slots=True)
class RxStatus:
    """Snapshot of one monitored message, for logs and tests."""

    name: str
    valid: bool
    fault: RxFault  # why the message is invalid now; NONE while valid
    last_reject: RxFault  # first failing check of the most recent rejected frame
    last_reject_detail: str
    last_accept_s: float | None
    accepted_count: int
    rejected_count: int
    counter_errors: int


class _RxState:
    __slots__ = (
        "spec", "timeout_s", "plausible", "valid", "fault", "last_reject", "last_reject_detail", "values",
        "last_accept_s", "deadline_s", "last_counter", "counter_errors", "good_streak", "accepted", "rejected",
        "rates", "reference",
    )

    def __init__(
        self, spec: MessageSpec, timeout_s: float, plausible: Plausibility | None, rates: tuple[RateBound, ...]
    ) -> None:
        self.spec = spec
        self.timeout_s = timeout_s
        self.plausible = plausible
        self.rates = rates
        # the last accepted values and their time, for the rate bounds; None at start and after a timeout
        self.reference: tuple[Mapping[str, float], float] | None = None
        self.valid = False
        self.fault = RxFault.NO_DATA
        self.last_reject = RxFault.NONE
        self.last_reject_detail = ""
        self.values: Mapping[str, float] | None = None
        self.last_accept_s: float | None = None
        self.deadline_s = float("inf")
        self.last_counter: int | None = None
        self.counter_errors = 0
        self.good_streak = 0
        self.accepted = 0
        self.rejected = 0


class InputMonitor:
    """Checks every received frame of the messages `node` receives (by the DBC) and
    keeps, per message, validity, the latest accepted SI values and a fault code.

    Call `rx(msg, now_s)` for every frame drained from the bus and `tick(now_s)` once per
    loop cycle after draining. Frames of IDs outside the DBC are ignored with one dict
    lookup; a data frame carrying one of `node`'s own IDs is reported as TX_ID_CONFLICT.
    """

    def __init__(
        self,
        codec: CanCodec,
        config: MonitorConfig | None = None,
        messages: Iterable[str] | None = None,
    ) -> None:
        self.codec = codec
        self.config = config or MonitorConfig()
        names = sorted(codec.rx_names) if messages is None else list(messages)
        for name in names:
            spec = codec.spec(name)
            if name in codec.tx_names:
                raise ValueError(f"{name} is sent by {codec.node} itself and cannot be monitored as an input")
            if codec.node not in spec.receivers:
                raise ValueError(f"{name} does not list {codec.node} as a receiver in the DBC")
        checks = plausibility_checks(self.config)
        rates = rate_bounds(self.config)
        self._states: dict[int, _RxState] = {}
        self._by_name: dict[str, _RxState] = {}
        for name in names:
            spec = codec.spec(name)
            timeout_s = spec.cycle_time_s * self.config.timeout_cycles
            state = _RxState(spec, timeout_s, checks.get(name), rates.get(name, ()))
            self._states[spec.frame_id] = state
            self._by_name[name] = state
        self.names: tuple[str, ...] = tuple(names)
        self.ignored_count = 0  # frames of IDs the monitor does not watch, error frames included
        self.tx_conflict_count = 0

    # -- per frame ----------------------------------------------------------------------

    def rx(self, msg: can.Message, now_s: float) -> RxFault | None:
        """Check one received frame. None: not a monitored frame (ignored). RxFault.NONE:
        accepted. Otherwise the first failing check; the frame changed no values."""
        state = None if msg.is_error_frame else self._states.get(msg.arbitration_id)
        if state is None:
            if (
                msg.arbitration_id in self.codec.tx_ids
                and not (msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame)
            ):
                self.tx_conflict_count += 1
                return RxFault.TX_ID_CONFLICT
            self.ignored_count += 1
            return None
        if now_s > state.deadline_s:
            self._time_out(state)
        try:
            frame = self.codec.unpack(msg)
        except CanFrameError as exc:
            return self._reject(state, exc.fault, str(exc))
        previous = state.last_counter
        fault = self._check_counter(state, frame.counter)
        if fault is not RxFault.NONE:
            return self._reject(state, fault, f"{state.spec.name}.counter: {frame.counter} after {previous}")
        try:
            values = self.codec.to_physical(frame)
        except CanFrameError as exc:
            return self._reject(state, exc.fault, str(exc))
        if state.plausible is not None:
            failed = state.plausible(values)
            if failed is not None:
                return self._reject(state, RxFault.PLAUSIBILITY, f"{state.spec.name}.{failed[0]}: {failed[1]}")
        if state.rates and state.reference is not None:
            previous, previous_s = state.reference
            # one cycle at least: consecutive counters are samples one cycle apart, however they arrive
            dt_s = max(state.spec.cycle_time_s, now_s - previous_s)
            failed = rate_violation(state.rates, values, previous, dt_s)
            if failed is not None:
                return self._reject(state, RxFault.PLAUSIBILITY, f"{state.spec.name}.{failed[0]}: {failed[1]}")
        self._accept(state, values, now_s)
        return RxFault.NONE

    def _check_counter(self, state: _RxState, counter: int) -> RxFault:
        previous = state.last_counter
        state.last_counter = counter
        if previous is None:
            return RxFault.NONE
        if counter == previous:
            fault = RxFault.COUNTER_REPEAT
        elif counter != e2e.next_counter(previous):
            fault = RxFault.COUNTER_JUMP
        else:
            return RxFault.NONE
        state.counter_errors = min(state.counter_errors + 1, self.config.counter_error_limit)
        if state.counter_errors >= self.config.counter_error_limit:
            state.valid = False
            state.fault = RxFault.COUNTER_LIMIT
        return fault

    def _reject(self, state: _RxState, fault: RxFault, detail: str) -> RxFault:
        state.rejected += 1
        state.good_streak = 0
        state.last_reject = fault
        state.last_reject_detail = detail
        return fault

    def _accept(self, state: _RxState, values: dict[str, float], now_s: float) -> None:
        state.values = MappingProxyType(values)
        state.reference = (state.values, now_s)
        state.last_accept_s = now_s
        state.deadline_s = now_s + state.timeout_s
        state.accepted += 1
        if state.counter_errors:
            state.counter_errors -= 1
        if not state.valid:
            state.good_streak += 1
            if state.good_streak >= self.config.recovery_frames:
                state.valid = True
                state.fault = RxFault.NONE
                state.counter_errors = 0

    @staticmethod
    def _time_out(state: _RxState) -> None:
        state.valid = False
        state.fault = RxFault.TIMEOUT
        state.deadline_s = float("inf")
        state.last_counter = None
        state.reference = None  # after an outage any value may be true: recovery_frames decide
        state.counter_errors = 0
        state.good_streak = 0

    # -- per tick -----------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Apply timeouts at `now_s`; call once per loop cycle after draining the bus."""
        for state in self._by_name.values():
            if now_s > state.deadline_s:
                self._time_out(state)

    # -- queries ------------------------------------------------------------------------

    def valid(self, name: str) -> bool:
        return self._by_name[name].valid

    def values(self, name: str) -> Mapping[str, float] | None:
        """Latest accepted SI values (read-only; replaced whole on each accepted frame), or None."""
        return self._by_name[name].values

    def fault(self, name: str) -> RxFault:
        return self._by_name[name].fault

    def status(self, name: str) -> RxStatus:
        s = self._by_name[name]
        return RxStatus(
            name=name,
            valid=s.valid,
            fault=s.fault,
            last_reject=s.last_reject,
            last_reject_detail=s.last_reject_detail,
            last_accept_s=s.last_accept_s,
            accepted_count=s.accepted,
            rejected_count=s.rejected,
            counter_errors=s.counter_errors,
        )
