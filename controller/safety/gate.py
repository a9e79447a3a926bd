"""The final gates (opendbc safety style): independent checks of the command about to be sent.

`SafetyGate` checks the float command: it keeps its own record of the last command it let
through, shares no state with the shaper, and checks the lateral limit in acceleration form
(the shaper uses the angle form) where the one-sided machine-share interval is the envelope's own. `WireGate` checks what is actually sent: the raw integer
of the encoded command frame, against the limits in raw units. A violating command is
rejected, never clipped: the caller sends an inactive command and raises ENVELOPE_REJECT.
"""

from __future__ import annotations

import math

from controller.safety.limits import (
    ANGLE_TOL_RAD,
    LAT_ACCEL_RTOL,
    Envelope,
    steady_state_lat_accel_mps2,
)

# Allowance of the raw-unit limits, in resolution steps (LSB): only the float error of
# limit / resolution where a limit is an exact multiple of the resolution (0.5 rad / 1e-4 may
# come out as 4999.999999999999). 1e-6 LSB is 1e-10 rad at the command's 1e-4 rad resolution:
# a raw value over a limit by one LSB is always rejected.
WIRE_TOL_LSB = 1e-6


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

        driver_angle_rad: the machine-share interval (Envelope.command_interval_rad, reference as
        the last command): beyond the lateral bound only on the driver's side, up to his angle, or
        on the way back from the reference at one rate step a tick. Independently of that interval,
        the lateral limit in acceleration form holds for a command on a side where neither the
        driver's angle nor the reference lies (there the interval is the envelope's own bound): a
        wrongly widened side is caught by both."""
        limits = self._envelope.limits
        ref = self._last_sent_rad if self._last_sent_rad is not None else measured_angle_rad
        interval = self._envelope.command_interval_rad(vx_mps, driver_angle_rad, ref)
        # the driver's or the reference's side: only there may the interval widen past the lateral bound
        owned = driver_angle_rad is not None and (driver_angle_rad * command_rad > 0.0 or ref * command_rad > 0.0)
        return (
            interval is not None  # False for |vx| > max_speed or NaN
            and math.isfinite(command_rad)
            and math.isfinite(ref)
            and abs(vx_mps) <= limits.max_speed_mps  # False for NaN
            and abs(command_rad) <= limits.max_angle_rad + ANGLE_TOL_RAD
            and interval.lo_rad - ANGLE_TOL_RAD <= command_rad <= interval.hi_rad + ANGLE_TOL_RAD
            and abs(command_rad - ref) <= self._envelope.max_step_rad + ANGLE_TOL_RAD
            and (owned or steady_state_lat_accel_mps2(limits, command_rad, vx_mps)
                 <= limits.max_lat_accel_mps2 * (1.0 + LAT_ACCEL_RTOL))
        )

    def check(self, command_rad: float, vx_mps: float, measured_angle_rad: float,
              driver_angle_rad: float | None = None) -> bool:
        """Accept (and remember as last sent) or reject (and forget the last sent)."""
        ok = self.admissible(command_rad, vx_mps, measured_angle_rad, driver_angle_rad)
        self._last_sent_rad = float(command_rad) if ok else None
        return ok


class WireGate:
    """The last check: the raw integer the command frame carries, against the envelope in raw units.

    limits, each in LSB of the command signal (resolution q, offset 0):
    ceil(lo / q - WIRE_TOL_LSB) <= raw <= floor(hi / q + WIRE_TOL_LSB), (lo, hi) =
    Envelope.command_interval_rad(vx, driver angle, reference), the same interval the shaper used
    (the angle and lateral limits at this speed, widened on the driver's side only to his angle and,
    on the way back, to reference -/+ one rate step on the reference's side, capped at max_angle;
    none when |vx| > max_speed or NaN), and the step from the last raw value it let
    through <= floor(max_step / q + WIRE_TOL_LSB); after an inactive tick the step is taken
    from the measured angle, measured / q, against max_step / q + WIRE_TOL_LSB.
    """

    def __init__(self, envelope: Envelope, resolution_rad: float) -> None:
        if not (math.isfinite(resolution_rad) and resolution_rad > 0.0):
            raise ValueError(f"command resolution must be positive, got {resolution_rad!r}")
        self._envelope = envelope
        self._resolution_rad = resolution_rad
        self._max_step_lsb = envelope.max_step_rad / resolution_rad
        self._max_step_raw = math.floor(self._max_step_lsb + WIRE_TOL_LSB)
        self._last_raw: int | None = None

    @property
    def last_raw(self) -> int | None:
        """The last accepted raw command; None after a release or a rejection."""
        return self._last_raw

    def release(self) -> None:
        """The command went inactive: the next active one is checked against the measured angle."""
        self._last_raw = None

    def check(self, raw: int, vx_mps: float, measured_angle_rad: float, driver_angle_rad: float | None = None) -> bool:
        """Accept (and remember) or reject (and forget) the raw command about to be sent.
        driver_angle_rad: the interval widens on his side to his own angle (the machine-share envelope)."""
        ok = self._admissible(raw, vx_mps, measured_angle_rad, driver_angle_rad)
        self._last_raw = raw if ok else None
        return ok

    def _admissible(self, raw: int, vx_mps: float, measured_angle_rad: float, driver_angle_rad: float | None) -> bool:
        q = self._resolution_rad
        # the rate reference in rad: the last raw value let through, else the measured angle (as the shaper's reset)
        ref_rad = self._last_raw * q if self._last_raw is not None else measured_angle_rad
        interval = self._envelope.command_interval_rad(vx_mps, driver_angle_rad, ref_rad)
        if interval is None or not isinstance(raw, int):
            return False
        if not math.ceil(interval.lo_rad / q - WIRE_TOL_LSB) <= raw <= math.floor(interval.hi_rad / q + WIRE_TOL_LSB):
            return False
        if self._last_raw is not None:
            return abs(raw - self._last_raw) <= self._max_step_raw
        return abs(raw - measured_angle_rad / q) <= self._max_step_lsb + WIRE_TOL_LSB  # False for NaN
