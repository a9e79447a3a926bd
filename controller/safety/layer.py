"""The safety layer: between the learned parts (V_h, Q_h, policy, gamma) and the bus.

One call per tick. Order: mode step (with the faults the service found, and its own
finiteness checks of the target, the measured angle and the speed) -> in ACTIVE
only: CARS shield -> shaping from the measured angle -> final gate. Anything that
goes wrong on the way makes this tick's command inactive, raises its fault bit and
puts the mode machine in FAULT at once. It never raises on numeric input (NaN, inf,
huge values); a Q_h callable that raises is a MODEL_ERROR.

When the intervention ends the layer hands back: it stays ACTIVE with the driver's angle
as target, so the shaper brings the command there at the rate limit, and lets go once the
command is within the hand-back tolerance of it (or after handback_max_ticks).
"""

from __future__ import annotations

import dataclasses
import math

from controller.safety.config import SafetyConfig
from controller.safety.faults import FaultFlags
from controller.safety.gate import SafetyGate, WireGate
from controller.safety.limits import ANGLE_TOL_RAD, Envelope
from controller.safety.modes import Mode, ModeMachine, ModeParams
from controller.safety.shaping import CommandShaper
from controller.safety.shield import CarsShield, QhBatch, ShieldParams

# The tick accumulates plain ints (IntFlag arithmetic costs half a microsecond an operation).
_NONFINITE_OUTPUT = int(FaultFlags.NONFINITE_OUTPUT)
_INPUT_INVALID = int(FaultFlags.INPUT_INVALID)
_CONFIG = int(FaultFlags.CONFIG)
_MODEL_ERROR = int(FaultFlags.MODEL_ERROR)
_SHIELD_ACTIVE = int(FaultFlags.SHIELD_ACTIVE)
_ENGAGE_BLOCKED = int(FaultFlags.ENGAGE_BLOCKED)
_HANDBACK = int(FaultFlags.HANDBACK)


def finite_or_zero(value: float) -> float:
    """The value, or 0.0 when it is NaN/inf: what an inactive frame or a telemetry signal carries."""
    return value if math.isfinite(value) else 0.0


@dataclasses.dataclass(frozen=True, slots=True)
class SafetyOutput:
    mode: Mode
    active: bool  # the command frame's active flag
    command_angle_rad: float  # when inactive: the measured angle (0.0 if that is not finite)
    target_angle_rad: float  # what the shaper aimed at: the blended target, or the shield's replacement
    faults: FaultFlags  # this tick's bits, the faults latched since FAULT was entered, informational bits


class SafetyLayer:
    def __init__(
        self,
        envelope: Envelope,
        mode_params: ModeParams,
        shield_params: ShieldParams,
        *,
        resolution_rad: float | None = None,
        shaper: CommandShaper | None = None,
    ) -> None:
        if mode_params.handback_tolerance_rad > envelope.max_step_rad + ANGLE_TOL_RAD:
            raise ValueError(
                f"safety.modes.handback_tolerance_rad ({mode_params.handback_tolerance_rad}) exceeds one rate step "
                f"(max_rate_radps x period = {envelope.max_step_rad:g} rad): the release would be a larger step"
            )
        self.envelope = envelope
        self._tolerance_rad = mode_params.handback_tolerance_rad
        self._modes = ModeMachine(mode_params)
        self._shield = CarsShield(shield_params) if shield_params.enabled else None
        self._shaper = shaper if shaper is not None else CommandShaper(envelope, resolution_rad)
        self._gate = SafetyGate(envelope)
        # resolution_rad: the wire's (DBC scale of the command signal); commands are shaped on
        # its grid and the encoded raw value is checked by the wire gate (check_wire).
        self._wire = WireGate(envelope, resolution_rad) if resolution_rad is not None else None
        self._commanding = False  # the previous tick sent an active command

    @classmethod
    def from_config(cls, config: SafetyConfig, period_s: float, resolution_rad: float | None = None) -> SafetyLayer:
        return cls(
            Envelope(config.limits.build(), period_s), config.modes.build(), config.shield.build(),
            resolution_rad=resolution_rad,
        )

    @property
    def mode(self) -> Mode:
        return self._modes.mode

    @property
    def shield_batch_size(self) -> int | None:
        """Rows of the shield's one Q_h call per tick; None when the shield is disabled."""
        return self._shield.batch_size if self._shield is not None else None

    def update(
        self,
        *,
        armed: bool,
        intervene: bool,
        faults: FaultFlags | int,
        measured_angle_rad: float,
        vx_mps: float,
        target_angle_rad: float,
        q_h: QhBatch | None = None,
        driver_angle_rad: float | None = None,
    ) -> SafetyOutput:
        """One tick.

        armed: operator enable request. intervene: the service's intervention trigger
        (V_h with hysteresis). faults: what the service found this tick (inputs, models,
        deadline, bus). target_angle_rad: the blended u_f front-wheel angle while
        intervening, the driver's angle otherwise (what a hand-back returns to). q_h: Q_h
        at the current state for a batch of angles (required when the shield is enabled,
        except during a hand-back: without it the shield is skipped there). driver_angle_rad:
        the driver's own angle; the shaper and the gates let the command reach it beyond the
        lateral-acceleration bound, on his side only (Envelope.command_interval_rad: the envelope
        bounds the machine's share; None: not).
        """
        flags = int(faults)
        # Checked here too, whatever the service found: a NaN must never reach the shaper as a start.
        if not math.isfinite(target_angle_rad):
            flags |= _NONFINITE_OUTPUT
        if not (math.isfinite(measured_angle_rad) and math.isfinite(vx_mps)):
            flags |= _INPUT_INVALID
        bound = self.envelope.angle_bound_rad(vx_mps)
        engage_ok = bound is not None and abs(measured_angle_rad) <= bound
        mode = self._modes.step(
            armed=armed, intervene=intervene, faults=flags, engage_ok=engage_ok,
            at_driver=self._at_driver(target_angle_rad, bound),
        )  # fmt: skip

        target = target_angle_rad
        command: float | None = None
        if mode is Mode.ACTIVE:
            if self._modes.handing_back:
                flags |= _HANDBACK
            if not self._commanding:
                self._shaper.reset(measured_angle_rad)
            if self._shield is not None and bound is not None:
                if q_h is None:
                    # A hand-back without Q_h (the obstacle is no longer described) has nothing to
                    # check its return to the driver's angle against; an intervention must have it.
                    if not self._modes.handing_back:
                        flags |= _CONFIG
                else:
                    result = self._shield.apply(target, bound, q_h)
                    if result.error:
                        flags |= _MODEL_ERROR
                    elif result.replaced:
                        target = result.target_rad
                        flags |= _SHIELD_ACTIVE
            if flags & (_CONFIG | _MODEL_ERROR):
                self._modes.force_fault(flags)
            else:
                command = self._shaper.step(target, vx_mps, driver_angle_rad)
                if command is None or not self._gate.check(command, vx_mps, measured_angle_rad, driver_angle_rad):
                    # latched into the output; the next active tick restarts from the measured angle
                    command = None
                    self._modes.force_fault(FaultFlags.ENVELOPE_REJECT)
        elif mode is Mode.STANDBY and intervene:
            flags |= _ENGAGE_BLOCKED  # armed and healthy: only the envelope kept it out of ACTIVE

        self._commanding = command is not None
        if command is None:
            self._gate.release()
            if self._wire is not None:
                self._wire.release()
            command_out = finite_or_zero(measured_angle_rad)
        else:
            command_out = command
        return SafetyOutput(
            mode=self._modes.mode,
            active=command is not None,
            command_angle_rad=float(command_out),
            target_angle_rad=float(target),
            faults=FaultFlags(flags | int(self._modes.latched)),
        )

    def check_wire(self, raw: int, vx_mps: float, measured_angle_rad: float, driver_angle_rad: float | None = None) -> bool:
        """The wire gate on the raw value of this tick's encoded active command. False (reject)
        also puts the layer in FAULT with ENVELOPE_REJECT; the tick counts as inactive, so the
        next active one restarts the shaping and both gates from the measured angle (the wire
        gate forgot its reference itself). The caller sends an inactive command instead.
        Without a resolution (no wire gate) nothing can be checked: rejected. driver_angle_rad: the
        one given to this tick's update (the wire limit widens to it as the shaper's did)."""
        if self._wire is not None and self._wire.check(raw, vx_mps, measured_angle_rad, driver_angle_rad):
            return True
        self._modes.force_fault(FaultFlags.ENVELOPE_REJECT)
        self._gate.release()
        self._commanding = False
        return False

    def _at_driver(self, driver_angle_rad: float, bound: float | None) -> bool:
        """The last command lies within the hand-back tolerance of the driver's angle, clipped
        into the envelope: a driver beyond the envelope is as close as a command may come."""
        last = self._shaper.last_rad
        if not self._commanding or last is None or bound is None:
            return False
        return abs(last - min(max(driver_angle_rad, -bound), bound)) <= self._tolerance_rad  # False for NaN
