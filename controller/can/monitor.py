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

from dataclasses import dataclass
from types import MappingProxyType
from typing import Callable, Iterable, Mapping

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
        0.1, gt=0.0, description="PERCEPTION_ObstacleShape plausibility: smallest semi-axis b of a valid obstacle"
    )
    max_obstacle_speed_mps: float = Field(
        50.0, gt=0.0, description="PERCEPTION_ObstacleMotion plausibility: obstacle speed over the ground (180 km/h)"
    )
    friction_mu_range: tuple[float, float] = Field(
        (0.05, 1.3), description="ESC_Friction plausibility: a valid estimate outside this is no road surface"
    )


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
        if v["obstacle_b_m"] < config.min_obstacle_semi_axis_m:
            return "obstacle_b_m", f"{v['obstacle_b_m']:g} m below {config.min_obstacle_semi_axis_m:g} m"
        if v["obstacle_a_m"] < v["obstacle_b_m"]:
            return "obstacle_a_m", f"a = {v['obstacle_a_m']:g} m < b = {v['obstacle_b_m']:g} m: a is the major semi-axis"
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
    )

    def __init__(self, spec: MessageSpec, timeout_s: float, plausible: Plausibility | None) -> None:
        self.spec = spec
        self.timeout_s = timeout_s
        self.plausible = plausible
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
        self._states: dict[int, _RxState] = {}
        self._by_name: dict[str, _RxState] = {}
        for name in names:
            spec = codec.spec(name)
            timeout_s = spec.cycle_time_s * self.config.timeout_cycles
            state = _RxState(spec, timeout_s, checks.get(name))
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
