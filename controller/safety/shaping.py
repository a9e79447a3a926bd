"""Command shaping: from the measured front-wheel angle toward the target, inside the envelope.

The shaper's own command starts from the measured angle (steer-by-wire feedback), so
there is no jump at start, at re-arming or after a restart, and then moves at most one
rate step per tick toward the target, never outside the speed-dependent angle bound.

Given the wire's resolution (the DBC scale of the command signal), every command lies on
that grid and the admissible interval is quantised inward first: the encoder then sends
exactly the value that was shaped and gated, never one rounded outward past a limit.
"""

from __future__ import annotations

import math

from controller.safety.limits import Envelope

# Inward quantisation allowance in resolution steps: absorbs the float error of limit / resolution
# (about 1e-12 LSB at these magnitudes) so a limit that is an exact multiple of the resolution
# stays reachable. Smaller than the wire gate's allowance (WIRE_TOL_LSB), so the gate accepts it.
QUANT_TOL_LSB = 1e-9


class CommandShaper:
    def __init__(self, envelope: Envelope, resolution_rad: float | None = None) -> None:
        if resolution_rad is not None and not (math.isfinite(resolution_rad) and 0.0 < resolution_rad < envelope.max_step_rad):
            raise ValueError(f"command resolution {resolution_rad!r} rad must be positive and below one rate step")
        self._envelope = envelope
        self._resolution_rad = resolution_rad
        self._last_rad: float | None = None

    @property
    def last_rad(self) -> float | None:
        """The last shaped command (or the measured angle after a reset); None when unknown."""
        return self._last_rad

    def reset(self, measured_angle_rad: float) -> None:
        """Start over from the measured angle; a non-finite measurement leaves no starting point."""
        self._last_rad = float(measured_angle_rad) if math.isfinite(measured_angle_rad) else None

    def step(self, target_angle_rad: float, vx_mps: float, driver_angle_rad: float | None = None) -> float | None:
        """The next command, or None when no admissible command exists.

        None: no starting point, speed NaN or above the envelope, or the bound has moved
        more than one rate step away from the last command (the envelope and the rate
        interval do not meet). A non-finite target holds the last command.
        """
        last = self._last_rad
        # widened on the driver's side to his own angle: the envelope bounds the machine's share
        interval = self._envelope.command_interval_rad(vx_mps, driver_angle_rad, last)
        if last is None or interval is None:
            return None
        step = self._envelope.max_step_rad
        lo = max(last - step, interval.lo_rad)
        hi = min(last + step, interval.hi_rad)
        target = target_angle_rad if math.isfinite(target_angle_rad) else last
        q = self._resolution_rad
        if q is None:
            if lo > hi:
                return None
            command = min(max(float(target), lo), hi)
        else:
            n_lo = math.ceil(lo / q - QUANT_TOL_LSB)
            n_hi = math.floor(hi / q + QUANT_TOL_LSB)
            if n_lo > n_hi:  # no grid point inside: also covers lo > hi
                return None
            command = min(max(round(float(target) / q), n_lo), n_hi) * q
        self._last_rad = command
        return command
