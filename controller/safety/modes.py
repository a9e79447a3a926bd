"""Mode machine: OFF / STANDBY / ACTIVE / FAULT, one step per tick.

Time enters only as ticks: the caller steps once per loop period, and any missed
deadline is itself a fault. The transition table is in docs/safety.md; in short:

- any fault, from any mode                                -> FAULT (healthy count = 0)
- FAULT, until recovery_ticks consecutive healthy ticks   -> FAULT
- not armed                                               -> OFF
- armed, fewer than recovery_ticks healthy ticks (OFF)    -> OFF
- armed, healthy, intervention wanted, and the measured
  angle inside the envelope (or already ACTIVE)           -> ACTIVE
- ACTIVE, armed, healthy, intervention over, the command
  not yet back at the driver's angle (hand-back)          -> ACTIVE, handing back, at most
                                                             handback_max_ticks ticks
- armed, healthy, otherwise                               -> STANDBY

So STANDBY and ACTIVE imply arming and recovery_ticks consecutive healthy ticks. A fault
or disarming ends a hand-back at once, like any intervention.
"""

from __future__ import annotations

import dataclasses
from enum import IntEnum

from pydantic import BaseModel, ConfigDict, Field

from controller.safety.faults import FaultFlags, fault_bits


class Mode(IntEnum):
    OFF = 0  # operator has not armed (or not yet healthy long enough): monitoring only
    STANDBY = 1  # armed and healthy, no intervention needed: command inactive
    ACTIVE = 2  # armed, healthy, intervening: command active
    FAULT = 3  # a fault, or recovering from one: command inactive


class ModeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    recovery_ticks: int = Field(
        100, ge=1, le=60_000, description="consecutive healthy ticks before STANDBY/ACTIVE (start-up and after a fault)"
    )
    handback_tolerance_rad: float = Field(
        0.008,
        gt=0.0,
        le=0.05,
        description="a hand-back ends once the last command lies this close to the driver's angle (clipped into "
        "the envelope); at most one rate step (max_rate_radps * period), the step the release may leave",
    )
    handback_max_ticks: int = Field(
        50, ge=1, le=1000, description="a hand-back ends after this many ticks wherever the command is (a driver "
        "steering away faster than the rate limit)"
    )

    def build(self) -> ModeParams:
        return ModeParams(**self.model_dump())


@dataclasses.dataclass(frozen=True, slots=True)
class ModeParams:
    recovery_ticks: int
    handback_tolerance_rad: float
    handback_max_ticks: int

    def __post_init__(self) -> None:
        ModeConfig.model_validate(dataclasses.asdict(self))


class ModeMachine:
    def __init__(self, params: ModeParams) -> None:
        self._recovery_ticks = params.recovery_ticks
        self._handback_max_ticks = params.handback_max_ticks
        self.mode = Mode.OFF
        self.healthy_ticks = 0  # consecutive fault-free ticks, saturating at recovery_ticks
        self.latched = FaultFlags.NONE  # every fault since FAULT was entered; cleared on leaving it
        self.handback_ticks = 0  # ticks of the running hand-back (ACTIVE without intervention); 0: none

    @property
    def handing_back(self) -> bool:
        return self.handback_ticks > 0

    def step(self, *, armed: bool, intervene: bool, faults: FaultFlags | int, engage_ok: bool, at_driver: bool) -> Mode:
        """Advance one tick. engage_ok: the measured angle lies inside the envelope (needed to enter
        ACTIVE). at_driver: the last command lies within the hand-back tolerance of the driver's angle."""
        real = fault_bits(faults)
        if real:
            return self.force_fault(real)
        self.healthy_ticks = min(self.healthy_ticks + 1, self._recovery_ticks)
        healthy = self.healthy_ticks >= self._recovery_ticks
        handing_back = False
        if self.mode is Mode.FAULT and not healthy:
            new = Mode.FAULT
        elif not armed or not healthy:
            new = Mode.OFF
        elif intervene and (self.mode is Mode.ACTIVE or engage_ok):
            new = Mode.ACTIVE
        elif self.mode is Mode.ACTIVE and not (at_driver or self.handback_ticks >= self._handback_max_ticks):
            new = Mode.ACTIVE
            handing_back = True
        else:
            new = Mode.STANDBY
        self.handback_ticks = self.handback_ticks + 1 if handing_back else 0
        if new is not Mode.FAULT:
            self.latched = FaultFlags.NONE
        self.mode = new
        return new

    def force_fault(self, faults: FaultFlags | int) -> Mode:
        """Enter FAULT now (also for a fault found later in the tick, such as a gate rejection).
        The latched bits start empty: step() clears them on every tick outside FAULT."""
        self.latched |= fault_bits(faults)
        self.mode = Mode.FAULT
        self.healthy_ticks = 0
        self.handback_ticks = 0  # a fault ends a running hand-back at once
        return Mode.FAULT
