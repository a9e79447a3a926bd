"""The steer-by-wire front axle.

It checks every REACHSTEER_Command frame with an InputMonitor from its own (SBW) point of
view: counter, CRC, range, timeout. While the command is valid, says `cmd_active = 1` and
the SbW is healthy and past INIT, the axle follows the commanded angle (COMMAND); otherwise it
follows the driver's angle (DRIVER). Either target goes through the same motor: a first-order
lag, discretised exactly for a target held over the tick, then a rate limit and the rack end
stop. So a hand-over in either direction moves the wheels smoothly, as a real axle does.
"""

from __future__ import annotations

import dataclasses
import math
from enum import IntEnum

import can

from controller.can import CanCodec, InputMonitor, MonitorConfig, RxFault
from controller.loop import COMMAND


class SbwStatus(IntEnum):
    """SBW_Feedback.sbw_status, as the DBC's value table defines it."""

    INIT = 0
    DRIVER = 1
    COMMAND = 2
    FAULT = 3


@dataclasses.dataclass(frozen=True, slots=True)
class ActuatorParams:
    time_constant_s: float
    max_rate_radps: float
    max_angle_rad: float
    init_s: float


class SteerByWire:
    def __init__(self, params: ActuatorParams, codec: CanCodec, monitor_config: MonitorConfig, period_s: float,
                 initial_angle_rad: float = 0.0) -> None:  # fmt: skip
        if codec.node != "SBW":
            raise ValueError(f"the steer-by-wire checks commands as node SBW, the codec is for {codec.node}")
        choices = dict(codec.spec("SBW_Feedback").signals["sbw_status"].choices)
        if choices != {s.value: s.name for s in SbwStatus}:
            raise ValueError(f"SBW_Feedback.sbw_status in the DBC is {choices}, the simulator knows {list(SbwStatus)}")
        self.params = params
        self.period_s = period_s
        self.monitor = InputMonitor(codec, monitor_config, messages=[COMMAND])
        self._alpha = 1.0 - math.exp(-period_s / params.time_constant_s)
        self._max_step = params.max_rate_radps * period_s
        self.angle_rad = self._clip(initial_angle_rad)
        self.target_rad = self.angle_rad
        self.status = SbwStatus.INIT

    def _clip(self, angle_rad: float) -> float:
        m = self.params.max_angle_rad
        return min(max(angle_rad, -m), m)

    def rx(self, msg: can.Message, now_s: float) -> RxFault | None:
        """A received frame; None if it is not the command."""
        return self.monitor.rx(msg, now_s)

    def advance(self) -> float:
        """Move over one tick towards the current target; returns the new measured angle."""
        step = self._alpha * (self.target_rad - self.angle_rad)
        step = min(max(step, -self._max_step), self._max_step)
        self.angle_rad = self._clip(self.angle_rad + step)
        return self.angle_rad

    def select(self, now_s: float, driver_angle_rad: float, fault: bool) -> SbwStatus:
        """Choose what to follow from now on: the valid, active command or the driver."""
        self.monitor.tick(now_s)
        command = self.monitor.values(COMMAND) if self.monitor.valid(COMMAND) else None
        if fault:
            self.status = SbwStatus.FAULT
        elif now_s < self.params.init_s:
            self.status = SbwStatus.INIT
        elif command is not None and command["cmd_active"] == 1:
            self.status = SbwStatus.COMMAND
        else:
            self.status = SbwStatus.DRIVER
        following = self.status is SbwStatus.COMMAND
        self.target_rad = self._clip(command["delta_f_cmd_rad"] if following else driver_angle_rad)  # type: ignore[index]
        return self.status

    @property
    def following_command(self) -> bool:
        return self.status is SbwStatus.COMMAND

    def command(self) -> tuple[float, float] | None:
        """(angle, gamma) of the last accepted command frame, or None if there is none."""
        v = self.monitor.values(COMMAND)
        return None if v is None else (v["delta_f_cmd_rad"], v["gamma"])
