"""Modified Magic Formula tire curve (paper eqs 26-29) in normalised form.

The paper writes one axis as F = mu*Fz*sin(C*atan(B*phi)), phi = (1-E)*s + (E/B)*atan(B*s).
With z = B*s this is F/(mu*Fz) = sin(C*atan((1-E)*z + E*atan(z))), so the curve shape depends
only on (C, E) and B only scales the slip axis. The vehicle model picks B per wheel from a
cornering (or slip) stiffness, see `vehicle.py`.

Scalar numba functions, called from the vehicle kernels; they also run as plain Python.
"""

from __future__ import annotations

import math

import numba


@numba.njit(cache=True)
def mf_fraction(z: float, c: float, e: float) -> float:
    """F/(mu*Fz) at normalised slip z = B*slip (eqs 26-29). Odd in z, peak 1 at z_peak when c > 1."""
    return math.sin(c * math.atan((1.0 - e) * z + e * math.atan(z)))


@numba.njit(cache=True, inline="always")
def mf_fraction_and_rising_slope(z: float, c: float, e: float) -> tuple[float, float]:
    """mf_fraction(z) and its derivative with respect to z, clipped at 0 past the peak.

    cos(theta) is taken as sqrt(1 - sin^2) on the rising part (|theta| < pi/2), which is
    exact there and spares a cos call.
    """
    g = (1.0 - e) * z + e * math.atan(z)
    theta = c * math.atan(g)
    f = math.sin(theta)
    if abs(theta) >= 0.5 * math.pi:
        return f, 0.0
    zz1 = 1.0 + z * z
    # d/dz = c * cos(theta) * g'(z) / (1 + g^2), g'(z) = ((1-e)(1+z^2) + e) / (1+z^2)
    return f, c * math.sqrt(max(1.0 - f * f, 0.0)) * ((1.0 - e) * zz1 + e) / (zz1 * (1.0 + g * g))


@numba.njit(cache=True)
def mf_inverse_rising(f: float, c: float, e: float) -> float:
    """Normalised slip z >= 0 on the rising branch with mf_fraction(z) = f, for 0 <= f <= 1.

    Closed form through the sine and outer arctangent, then Newton on the monotone
    g(z) = (1-E)*z + E*atan(z) (E <= 1 keeps g' > 0).
    """
    f = min(max(f, 0.0), 1.0)
    g_target = math.tan(math.asin(f) / c)
    z = g_target  # exact when e == 0; g(z) ~ z near 0
    for _ in range(8):
        g = (1.0 - e) * z + e * math.atan(z)
        dg = (1.0 - e) + e / (1.0 + z * z)
        step = (g - g_target) / dg
        z -= step
        if abs(step) < 1e-12 * (1.0 + z):
            break
    return z


def peak_z(c: float, e: float) -> float:
    """Normalised slip of the curve's peak (mf_fraction = 1); needs c > 1."""
    if not c > 1.0:
        raise ValueError(f"Magic Formula shape factor C must be > 1 for a peak, got {c}")
    return float(mf_inverse_rising(1.0, c, e))
