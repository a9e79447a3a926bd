"""The final gate (opendbc safety style): an independent check of the command about to be sent.

It keeps its own record of the last command it let through, shares no state with the
shaper, and checks the lateral limit in acceleration form (the shaper uses the angle
form). A violating command is rejected, never clipped: the caller sends an inactive
command and raises ENVELOPE_REJECT.
"""

from __future__ import annotations

import math

from controller.safety.limits import (
    ANGLE_TOL_RAD,
    LAT_ACCEL_RTOL,
    Envelope,
    steady_state_lat_accel_mps2,
)


class SafetyGate:
    def __init__(self, envelope: Envelope) -> None:
        self._envelope = envelope
        self._last_sent_rad: float | None = None

    @property
    def last_sent_rad(self) -> float | None:
        """The last accepted active command; None after a release or a rejection."""
        return self._last_sent_rad

    def release(self) -> None:
        """The command went inactive: the next active command is checked against the measured angle."""
        self._last_sent_rad = None

    def admissible(self, command_rad: float, vx_mps: float, measured_angle_rad: float,
                   driver_angle_rad: float | None = None) -> bool:
        """Would the command pass? The rate reference is the last sent command, else the measured angle.
        driver_angle_rad: the lateral limit admits up to the driver's own |angle| (Envelope.command_bound_rad)."""
        limits = self._envelope.limits
        ref = self._last_sent_rad if self._last_sent_rad is not None else measured_angle_rad
        own = 0.0  # the part of |command| that is the driver's own steering, not the machine's
        if driver_angle_rad is not None and math.isfinite(driver_angle_rad) and math.isfinite(ref):
            # up to his angle, or on the way back from it at the rate limit (he unwound faster)
            own = min(max(abs(driver_angle_rad), abs(ref) - self._envelope.max_step_rad), limits.max_angle_rad)
        command_lat_rad = 0.0 if abs(command_rad) <= own + ANGLE_TOL_RAD else command_rad
        return (
            math.isfinite(command_rad)
            and math.isfinite(ref)
            and abs(vx_mps) <= limits.max_speed_mps  # False for NaN
            and abs(command_rad) <= limits.max_angle_rad + ANGLE_TOL_RAD
            and abs(command_rad - ref) <= self._envelope.max_step_rad + ANGLE_TOL_RAD
            and steady_state_lat_accel_mps2(limits, command_lat_rad, vx_mps)
            <= limits.max_lat_accel_mps2 * (1.0 + LAT_ACCEL_RTOL)
        )

    def check(self, command_rad: float, vx_mps: float, measured_angle_rad: float,
              driver_angle_rad: float | None = None) -> bool:
        """Accept (and remember as last sent) or reject (and forget the last sent)."""
        ok = self.admissible(command_rad, vx_mps, measured_angle_rad, driver_angle_rad)
        self._last_sent_rad = float(command_rad) if ok else None
        return ok
