"""Four-wheel planar vehicle model (paper section IV.B, eqs 21-30), batched and numba-compiled.

State  x[..., 6] = [X_m, Y_m, yaw_rad, vx_mps, vy_mps, yaw_rate_radps]  (global pose, body velocities)
Input  u[..., 2] = [delta_f_rad, torque_nm]  (front-wheel angle, total wheel torque: + drives, - brakes)

Design (docs/vehicle.md has the reasoning and the parameter sources):
- 3-DOF body (eqs 21-22) with the forces and yaw moment of all four wheels (eqs 23-25).
- Lateral tire force from the modified Magic Formula (eqs 27, 29); B from a load-dependent
  cornering stiffness so that mu scales the peak but not the linear range.
- No wheel-speed states: each wheel is in quasi-static spin equilibrium, so its longitudinal
  force is its torque over the radius, up to what an idealised ABS/TCS lets through
  (abs_force_fraction of the peak mu*Fz). The slip ratio that produces that force is eq 26/28
  inverted (`wheel_states`). Combined slip: friction ellipse, the lateral force is scaled by
  sqrt(1 - (Fx/(mu*Fz))^2).
- Static plus dynamic load transfer: a_x as the fixed point of loads -> capped longitudinal
  forces -> a_x, a_y = r*vx (the state carries no acceleration; roll dynamics lag the rest).
- Brakes and rolling resistance oppose each wheel's rolling direction, ramped in over
  standstill_band_mps (continuous Coulomb friction): a braked car at rest stays at rest.
- Integration: one linearly implicit theta-step per sub-step in (vx, vy, r), the Jacobian
  from the tires' tangent cornering stiffness (clipped at 0 past the peak) and the brakes'
  secant coefficient; theta = 1/2 (second order) except for modes stiffer than 2/h (low
  speed), where theta rises just enough to keep them from flipping sign. Without drive, a step
  whose friction impulse would overshoot (reverse the motion it opposes: saturated forces near
  standstill) is redone with the secant coefficients, which cannot add kinetic energy.
  Trapezoidal pose update. eq 30 is the explicit Euler limit of this.
"""

from __future__ import annotations

import dataclasses
import math
from functools import cached_property
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from training.sim.tire import mf_fraction_and_rising_slope, mf_inverse_rising, peak_z

STATE_DIM = 6
INPUT_DIM = 2
WHEELS: tuple[str, ...] = ("FL", "FR", "RL", "RR")


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """A mid-size rear-driven electric sedan; Table II values where the paper gives them.

    Sources and reasoning for every value: docs/vehicle.md.
    """

    mass_kg: float = 1615.0  # Table II
    yaw_inertia_kgm2: float = 2795.0  # Table II
    cg_to_front_axle_m: float = 1.42  # L_a
    cg_to_rear_axle_m: float = 1.38  # L_b; wheelbase 2.80 m, 49.3 % static load on the front axle
    track_front_m: float = 1.58  # W_f
    track_rear_m: float = 1.59  # W_r
    cg_height_m: float = 0.50  # floor battery keeps it low
    wheel_radius_m: float = 0.326  # effective rolling radius of a 215/55 R17
    friction_nominal: float = 0.85  # default mu; Table II range 0.75-0.9
    front_cornering_coeff_per_rad: float = 14.0  # K_y/F_z at static load, incl. steering compliance
    rear_cornering_coeff_per_rad: float = 20.0  # K_y/F_z at static load
    cornering_load_degression: float = 0.15  # K_y/F_z falls by this fraction per static load added
    lateral_shape_c: float = 1.30  # C_y
    lateral_curvature_e: float = -1.0  # E_y
    slip_stiffness_coeff: float = 20.0  # K_x/F_z, per unit slip ratio
    longitudinal_shape_c: float = 1.65  # C_x
    longitudinal_curvature_e: float = -0.5  # E_x
    roll_stiffness_front_share: float = 0.55  # share of lateral load transfer on the front axle
    brake_front_share: float = 0.65  # hydraulic brake split, close to ideal at 0.8 g
    drive_front_share: float = 0.0  # rear-wheel drive (the paper's driver applies rear-axle torque)
    abs_force_fraction: float = 0.90  # ABS/TCS hold each wheel at this fraction of mu*Fz
    rolling_resistance_coeff: float = 0.010
    drag_area_m2: float = 0.51  # C_d*A = 0.23 * 2.22 m^2
    air_density_kgpm3: float = 1.20
    max_drive_torque_nm: float = 3000.0  # total at the wheels: ~330 N*m motor, 9:1 reduction
    max_brake_torque_nm: float = 8000.0  # total; enough to reach ABS on any road here
    max_steer_rad: float = 0.60  # rack end stop at the front wheels
    low_speed_mps: float = 0.5  # slip-angle denominator floor: no blow-up at standstill
    standstill_band_mps: float = 0.05  # brakes and rolling resistance ramp in over this wheel speed
    max_substep_s: float = 0.01  # step() sub-steps dt_s into pieces no longer than this
    gravity_mps2: float = 9.81

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"VehicleParams.{f.name} must be a finite number, got {v!r}")
        positive = (
            "mass_kg", "yaw_inertia_kgm2", "cg_to_front_axle_m", "cg_to_rear_axle_m", "track_front_m",
            "track_rear_m", "wheel_radius_m", "friction_nominal", "front_cornering_coeff_per_rad",
            "rear_cornering_coeff_per_rad", "slip_stiffness_coeff", "max_steer_rad", "low_speed_mps", "standstill_band_mps",
            "max_substep_s", "gravity_mps2",
        )
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {getattr(self, name)!r}")
        non_negative = (
            "cg_height_m", "cornering_load_degression", "rolling_resistance_coeff", "drag_area_m2",
            "air_density_kgpm3", "max_drive_torque_nm", "max_brake_torque_nm",
        )
        for name in non_negative:
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"VehicleParams.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("roll_stiffness_front_share", "brake_front_share", "drive_front_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"VehicleParams.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not 0.0 < self.abs_force_fraction < 1.0:
            raise ValueError(f"VehicleParams.abs_force_fraction must be in (0, 1), got {self.abs_force_fraction!r}")
        if not self.cornering_load_degression < 0.8:
            raise ValueError(
                f"VehicleParams.cornering_load_degression must be < 0.8, got {self.cornering_load_degression!r}"
            )
        for name in ("lateral_shape_c", "longitudinal_shape_c"):
            if not 1.0 < getattr(self, name) < 2.0:
                raise ValueError(f"VehicleParams.{name} must be in (1, 2) for a peaked curve, got {getattr(self, name)!r}")
        for name in ("lateral_curvature_e", "longitudinal_curvature_e"):
            if not getattr(self, name) <= 1.0:
                raise ValueError(f"VehicleParams.{name} must be <= 1 (monotone slip mapping), got {getattr(self, name)!r}")

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_axle_m + self.cg_to_rear_axle_m

    @property
    def static_axle_load_front_n(self) -> float:
        return self.mass_kg * self.gravity_mps2 * self.cg_to_rear_axle_m / self.wheelbase_m

    @property
    def static_axle_load_rear_n(self) -> float:
        return self.mass_kg * self.gravity_mps2 * self.cg_to_front_axle_m / self.wheelbase_m

    @property
    def cornering_stiffness_front_npr(self) -> float:
        """Front axle (both wheels) lateral force per slip angle at static load, N/rad."""
        return self.front_cornering_coeff_per_rad * self.static_axle_load_front_n

    @property
    def cornering_stiffness_rear_npr(self) -> float:
        """Rear axle (both wheels) lateral force per slip angle at static load, N/rad."""
        return self.rear_cornering_coeff_per_rad * self.static_axle_load_rear_n

    @property
    def lateral_peak_slip_front_rad(self) -> float:
        """Slip angle of the front tires' lateral force peak at static load and nominal mu."""
        b = self.front_cornering_coeff_per_rad / (self.lateral_shape_c * self.friction_nominal)
        return math.atan(peak_z(self.lateral_shape_c, self.lateral_curvature_e) / b)

    @cached_property
    def packed(self) -> NDArray[np.float64]:
        """Flat float64 vector the kernels read: the fields in order, then derived constants
        (layout: the _P_* indices), so the per-vehicle loop does no divisions by parameters."""
        m, wheelbase, h = self.mass_kg, self.wheelbase_m, self.cg_height_m
        derived = (
            0.5 * self.static_axle_load_front_n,  # static wheel loads
            0.5 * self.static_axle_load_rear_n,
            0.5 * m * h / wheelbase,  # longitudinal transfer per wheel per m/s^2
            m * h * self.roll_stiffness_front_share / self.track_front_m,  # lateral transfer per m/s^2
            m * h * (1.0 - self.roll_stiffness_front_share) / self.track_rear_m,
            1.0 / m,
            1.0 / self.yaw_inertia_kgm2,
            1.0 / self.wheel_radius_m,
            1.0 / self.standstill_band_mps,
            0.5 * self.air_density_kgpm3 * self.drag_area_m2,
            self.cornering_load_degression / (0.5 * self.static_axle_load_front_n),  # per N
            self.cornering_load_degression / (0.5 * self.static_axle_load_rear_n),
        )
        vec = np.array([float(getattr(self, name)) for name in _PACKED_FIELDS] + list(derived), dtype=np.float64)
        vec.flags.writeable = False
        return vec


_PACKED_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(VehicleParams))
(
    _P_M, _P_IZ, _P_LA, _P_LB, _P_WF, _P_WR, _P_H, _P_RW, _P_MU0, _P_KYF, _P_KYR, _P_KYDEG, _P_CY, _P_EY,
    _P_KX, _P_CX, _P_EX, _P_ROLLF, _P_BRAKEF, _P_DRIVEF, _P_ABS, _P_FRR, _P_CDA, _P_RHO, _P_TDMAX,
    _P_TBMAX, _P_DMAX, _P_VMIN, _P_VBAND, _P_HMAX, _P_G,
) = range(len(_PACKED_FIELDS))
(
    _P_FZ0F, _P_FZ0R, _P_KLONG, _P_KLATF, _P_KLATR, _P_INV_M, _P_INV_IZ, _P_INV_RW, _P_INV_VBAND, _P_DRAG,
    _P_DEGF, _P_DEGR,
) = range(len(_PACKED_FIELDS), len(_PACKED_FIELDS) + 12)
assert _PACKED_FIELDS[_P_G] == "gravity_mps2" and _PACKED_FIELDS[_P_KX] == "slip_stiffness_coeff"

# Rows of the per-wheel scratch the force routine fills: normal load, slip angle,
# longitudinal and lateral tire force (wheel frame), wheel-plane speed, and two
# intermediates: drive-minus-brake force and the signed rolling-resistance coefficient.
_W_FZ, _W_ALPHA, _W_FX, _W_FY, _W_VL, _W_FDRV, _W_RR = range(7)
WHEEL_ROWS = 7
_LOAD_ITERATIONS = 2  # a_x -> loads -> ABS-capped forces -> a_x contracts by ~0.15: 2 % residual


@numba.njit(cache=True, inline="always")
def _wheel_geometry(i, cd, sd, p):  # noqa: ANN001, ANN202 - numba kernel
    """(x_i, y_i, cos, sin of the wheel angle, is_front) for wheel i in FL, FR, RL, RR."""
    if i < 2:
        half_track = 0.5 * p[_P_WF]
        return p[_P_LA], half_track if i == 0 else -half_track, cd, sd, True
    half_track = 0.5 * p[_P_WR]
    return -p[_P_LB], half_track if i == 2 else -half_track, 1.0, 0.0, False


@numba.njit(cache=True, inline="always")
def _wheel_load(i, ax, ay, p):  # noqa: ANN001, ANN202 - numba kernel
    """Static plus transferred normal load of wheel i for body accelerations ax, ay.

    Transfers are capped where a wheel would lift, so the four loads always sum to m*g.
    """
    fz_static_f = p[_P_FZ0F]
    fz_static_r = p[_P_FZ0R]
    dfz_long = min(max(p[_P_KLONG] * ax, -fz_static_f), fz_static_r)
    if i < 2:
        fz_axle = fz_static_f - dfz_long
        dfz_lat = p[_P_KLATF] * ay
    else:
        fz_axle = fz_static_r + dfz_long
        dfz_lat = p[_P_KLATR] * ay
    dfz_lat = min(max(dfz_lat, -fz_axle), fz_axle)
    return fz_axle - dfz_lat if i % 2 == 0 else fz_axle + dfz_lat


@numba.njit(cache=True, inline="always")
def _forces(vx, vy, r, delta, torque, mu, p, wheel):  # noqa: ANN001, ANN202 - numba kernel
    """Body-frame force sum, yaw moment and damping matrix for one vehicle.

    The one implementation of the forces: step, derivatives and wheel_states all call it.
    Fills wheel[_W_*, 0..3] (FL, FR, RL, RR). Returns (Fx, Fy, Mz, D00, D01, D02, D11, D12, D22):
    D is the symmetric positive semi-definite matrix with d(Fx, Fy, Mz)/d(vx, vy, r) ~ -D for
    the dissipative forces: tire side force (tangent stiffness, >= 0), brakes and rolling
    resistance (secant: force / speed), drag. The step uses it as the Jacobian.
    """
    inv_m = p[_P_INV_M]
    inv_rw = p[_P_INV_RW]
    inv_band = p[_P_INV_VBAND]
    eta = p[_P_ABS]
    cy = p[_P_CY]
    ey = p[_P_EY]
    vmin = p[_P_VMIN]
    band = p[_P_VBAND]

    delta = min(max(delta, -p[_P_DMAX]), p[_P_DMAX])
    drive_nm = min(max(torque, 0.0), p[_P_TDMAX])
    brake_nm = min(max(-torque, 0.0), p[_P_TBMAX])
    cd = math.cos(delta)
    sd = math.sin(delta)
    inv_cmu = 1.0 / (cy * mu)
    drag_coeff = p[_P_DRAG] * abs(vx)

    # Longitudinal demand per wheel: a quasi-static wheel passes its torque to the road; brake
    # and rolling resistance oppose the rolling, ramped in over a small speed band (Coulomb
    # friction made continuous at standstill).
    for i in range(4):
        xi, yi, ci, si, front = _wheel_geometry(i, cd, sd, p)
        v_long = ci * vx + si * vy + (xi * si - yi * ci) * r
        roll_dir = min(max(v_long * inv_band, -1.0), 1.0)
        drive_share = p[_P_DRIVEF] if front else 1.0 - p[_P_DRIVEF]
        brake_share = p[_P_BRAKEF] if front else 1.0 - p[_P_BRAKEF]
        wheel[_W_VL, i] = v_long
        wheel[_W_FDRV, i] = 0.5 * (drive_nm * drive_share - brake_nm * brake_share * roll_dir) * inv_rw
        wheel[_W_RR, i] = p[_P_FRR] * roll_dir

    # Load transfer: a_x from the ABS/TCS-capped longitudinal forces it itself shapes (fixed
    # point), a_y = r*vx, the centripetal part (exact in steady cornering; the state carries
    # no acceleration and roll dynamics lag the rest).
    ay = min(max(r * vx, -mu * p[_P_G]), mu * p[_P_G])
    ax = 0.0
    for _ in range(_LOAD_ITERATIONS):
        fx_total = -drag_coeff * vx
        for i in range(4):
            fz = _wheel_load(i, ax, ay, p)
            cap = eta * mu * fz
            fx_i = min(max(wheel[_W_FDRV, i] - wheel[_W_RR, i] * fz, -cap), cap)
            fx_total += fx_i * (cd if i < 2 else 1.0)
        ax = fx_total * inv_m

    fx_sum = -drag_coeff * vx
    fy_sum = 0.0
    mz = 0.0
    d00 = drag_coeff
    d01 = 0.0
    d02 = 0.0
    d11 = 0.0
    d12 = 0.0
    d22 = 0.0
    for i in range(4):
        xi, yi, ci, si, front = _wheel_geometry(i, cd, sd, p)
        fz = _wheel_load(i, ax, ay, p)
        # wheel-centre velocity in the wheel frame; (ci, si, lever_*) map (vx, vy, r) onto it
        lever_long = xi * si - yi * ci
        lever_lat = xi * ci + yi * si
        v_long = wheel[_W_VL, i]
        v_lat = -si * vx + ci * vy + lever_lat * r
        inv_u = 1.0 / max(abs(v_long), vmin)
        alpha = -math.atan(v_lat * inv_u)

        fmax = mu * fz
        cap = eta * fmax
        fx = min(max(wheel[_W_FDRV, i] - wheel[_W_RR, i] * fz, -cap), cap)
        resistive = fx * v_long < 0.0 and not (drive_nm > 0.0 and wheel[_W_FDRV, i] > 0.0)
        c_long = abs(fx) / max(abs(v_long), band) if resistive else 0.0

        # lateral: eqs 27/29 with B from the load-dependent cornering stiffness
        if front:
            ky_norm = p[_P_KYF] * max(1.0 - p[_P_DEGF] * (fz - p[_P_FZ0F]), 0.2)
        else:
            ky_norm = p[_P_KYR] * max(1.0 - p[_P_DEGR] * (fz - p[_P_FZ0R]), 0.2)
        b = ky_norm * inv_cmu
        # friction ellipse: the side force can use what fx leaves of mu*Fz
        fy_max = math.sqrt(max(fmax * fmax - fx * fx, 0.0))
        frac, slope = mf_fraction_and_rising_slope(b * alpha, cy, ey)
        fy = fy_max * frac
        # tangent cornering stiffness (N/rad) over speed; 0 past the peak, where the
        # saturated force is not stiff and is left to the explicit part
        c_lat = fy_max * slope * b * inv_u

        fxb = ci * fx - si * fy
        fyb = si * fx + ci * fy
        fx_sum += fxb
        fy_sum += fyb
        mz += xi * fyb - yi * fxb
        # D += c_long * g g^T + c_lat * q q^T, g = (ci, si, lever_long), q = (-si, ci, lever_lat)
        d00 += c_long * ci * ci + c_lat * si * si
        d01 += c_long * ci * si - c_lat * si * ci
        d02 += c_long * ci * lever_long - c_lat * si * lever_lat
        d11 += c_long * si * si + c_lat * ci * ci
        d12 += c_long * si * lever_long + c_lat * ci * lever_lat
        d22 += c_long * lever_long * lever_long + c_lat * lever_lat * lever_lat

        wheel[_W_FZ, i] = fz
        wheel[_W_ALPHA, i] = alpha
        wheel[_W_FX, i] = fx
        wheel[_W_FY, i] = fy

    return fx_sum, fy_sum, mz, d00, d01, d02, d11, d12, d22


@numba.njit(cache=True, inline="always")
def _theta_update(h, f0, f1, f2, d00, d01, d02, d11, d12, d22, r, vy_r, vx_r, inv_m, inv_iz):  # noqa: ANN001, ANN202
    """(dvx, dvy, dr) of one linearly implicit theta step (I - theta*h*J) dv = h*f.

    J = -diag(1/m, 1/m, 1/Iz) D + the body-frame terms' Jacobian, whose r column is
    (vy_r, -vx_r) (the state's vy, vx; 0 freezes r in r x v). theta = 1/2 (second order)
    unless the stiffest mode (bounded by the trace) has h*lambda > 2, then the smallest theta
    that keeps every mode's amplification in [0, 1): no sign flips, no numerical oscillation.
    """
    h_lam = h * ((d00 + d11) * inv_m + d22 * inv_iz)
    th = 1.0 - 1.0 / h_lam if h_lam > 2.0 else 0.5
    th *= h
    a00 = 1.0 + th * d00 * inv_m
    a01 = th * (d01 * inv_m - r)
    a02 = th * (d02 * inv_m - vy_r)
    a10 = th * (d01 * inv_m + r)
    a11 = 1.0 + th * d11 * inv_m
    a12 = th * (d12 * inv_m + vx_r)
    a20 = th * d02 * inv_iz
    a21 = th * d12 * inv_iz
    a22 = 1.0 + th * d22 * inv_iz
    c00 = a11 * a22 - a12 * a21
    c01 = a02 * a21 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    inv_det = 1.0 / (a00 * c00 + a10 * c01 + a20 * c02)
    dvx = (c00 * f0 + c01 * f1 + c02 * f2) * inv_det
    dvy = ((a12 * a20 - a10 * a22) * f0 + (a00 * a22 - a02 * a20) * f1 + (a02 * a10 - a00 * a12) * f2) * inv_det
    dr = ((a10 * a21 - a11 * a20) * f0 + (a01 * a20 - a00 * a21) * f1 + (a00 * a11 - a01 * a10) * f2) * inv_det
    return dvx, dvy, dr


@numba.njit(cache=True, inline="always")
def _impulse_overshoot(vx, vy, r, dvx, dvy, dr, p):  # noqa: ANN001, ANN202 - numba kernel
    """dv^T M (v + dv), J: > 0 when the new motion has a component along the step's impulse
    M dv, i.e. the impulse went past bringing the motion along it to rest. The kinetic energy
    change is this minus dv^T M dv / 2, so where it is <= 0 the step adds no energy."""
    return p[_P_M] * ((vx + dvx) * dvx + (vy + dvy) * dvy) + p[_P_IZ] * (r + dr) * dr


@numba.njit(cache=True)
def _secant_damping(vx, vy, r, delta, p, wheel):  # noqa: ANN001, ANN202 - numba kernel
    """D with the secant coefficients of the forces _forces left in wheel, without drive:
    each tire force is exactly -c * its contact-patch speed, so (Fx, Fy, Mz) = -D (vx, vy, r)."""
    delta = min(max(delta, -p[_P_DMAX]), p[_P_DMAX])
    cd = math.cos(delta)
    sd = math.sin(delta)
    d00 = p[_P_DRAG] * abs(vx)
    d01 = 0.0
    d02 = 0.0
    d11 = 0.0
    d12 = 0.0
    d22 = 0.0
    for i in range(4):
        xi, yi, ci, si, _ = _wheel_geometry(i, cd, sd, p)
        lever_long = xi * si - yi * ci
        lever_lat = xi * ci + yi * si
        v_long = wheel[_W_VL, i]
        v_lat = -si * vx + ci * vy + lever_lat * r
        # a force on a contact patch at rest is ~0 and adds nothing to D
        c_long = -wheel[_W_FX, i] / v_long if abs(v_long) > 1e-12 else 0.0
        c_lat = -wheel[_W_FY, i] / v_lat if abs(v_lat) > 1e-12 else 0.0
        d00 += c_long * ci * ci + c_lat * si * si
        d01 += c_long * ci * si - c_lat * si * ci
        d02 += c_long * ci * lever_long - c_lat * si * lever_lat
        d11 += c_long * si * si + c_lat * ci * ci
        d12 += c_long * si * lever_long + c_lat * ci * lever_lat
        d22 += c_long * lever_long * lever_long + c_lat * lever_lat * lever_lat
    return d00, d01, d02, d11, d12, d22


@numba.njit(cache=True, inline="always")
def advance_nb(x_in, delta, torque, mu, p, dt_s, n_sub, wheel, x_out):  # noqa: ANN001, ANN201 - numba kernel
    """One vehicle, one step, for use inside other numba kernels (e.g. a fused driver loop).

    x_in, x_out: float64[6] (may be the same array); p: VehicleParams.packed; n_sub from
    substeps(params, dt_s); wheel: float64[WHEEL_ROWS, 4] scratch, reusable across calls.
    Inputs are not validated here: `step` is the checked entry point.
    """
    inv_m = p[_P_INV_M]
    inv_iz = p[_P_INV_IZ]
    h = dt_s / n_sub
    px = x_in[0]
    py = x_in[1]
    yaw = x_in[2]
    vx = x_in[3]
    vy = x_in[4]
    r = x_in[5]
    for _ in range(n_sub):
        fx, fy, mz, d00, d01, d02, d11, d12, d22 = _forces(vx, vy, r, delta, torque, mu, p, wheel)
        f0 = h * (fx * inv_m + r * vy)
        f1 = h * (fy * inv_m - r * vx)
        f2 = h * mz * inv_iz
        dvx, dvy, dr = _theta_update(h, f0, f1, f2, d00, d01, d02, d11, d12, d22, r, vy, vx, inv_m, inv_iz)
        if not torque > 0.0 and _impulse_overshoot(vx, vy, r, dvx, dvy, dr, p) > 0.0:
            # Without drive only friction and the energy-neutral r x v terms act, and friction
            # can at most stop the motion it opposes within a step. Near standstill the side
            # force is a stiff regularised Coulomb friction (slip angle over the v_low floor:
            # it peaks within a few cm/s of contact-patch speed), whose tangent stiffness is
            # far below its secant one (0 past the peak); the step above can then overshoot,
            # reverse the contact-patch motion and even add energy. Redo it with the secant
            # coefficients (the forces are exactly -D_sec v) and r frozen in r x v: an A-stable
            # theta step of a dissipative linear system, which adds no kinetic energy.
            d00, d01, d02, d11, d12, d22 = _secant_damping(vx, vy, r, delta, p, wheel)
            dvx, dvy, dr = _theta_update(h, f0, f1, f2, d00, d01, d02, d11, d12, d22, r, 0.0, 0.0, inv_m, inv_iz)
        vx_new = vx + dvx
        vy_new = vy + dvy
        r_new = r + dr
        if not torque > 0.0 and vx * vx_new < 0.0:
            vx_new = 0.0  # without drive nothing reverses the travel direction
        # flush speeds far below any physical meaning: exact standstill, no denormals
        vx_new = vx_new if abs(vx_new) > 1e-9 else 0.0
        vy_new = vy_new if abs(vy_new) > 1e-9 else 0.0
        r_new = r_new if abs(r_new) > 1e-9 else 0.0
        yaw_new = yaw + 0.5 * h * (r + r_new)
        yaw_mid = 0.5 * (yaw + yaw_new)
        vx_mid = 0.5 * (vx + vx_new)
        vy_mid = 0.5 * (vy + vy_new)
        c = math.cos(yaw_mid)
        s = math.sin(yaw_mid)
        px += h * (vx_mid * c - vy_mid * s)
        py += h * (vx_mid * s + vy_mid * c)
        yaw = yaw_new
        vx = vx_new
        vy = vy_new
        r = r_new
    x_out[0] = px
    x_out[1] = py
    x_out[2] = yaw
    x_out[3] = vx
    x_out[4] = vy
    x_out[5] = r


@numba.njit(cache=True)
def _step_kernel(x, u, mu, p, dt_s, n_sub, out):  # noqa: ANN001, ANN202 - numba kernel
    wheel = np.empty((WHEEL_ROWS, 4))
    n_mu = mu.shape[0]
    for k in range(x.shape[0]):
        advance_nb(x[k], u[k, 0], u[k, 1], mu[k if n_mu > 1 else 0], p, dt_s, n_sub, wheel, out[k])


@numba.njit(cache=True)
def _derivative_kernel(x, u, mu, p, xdot, accel, wheels):  # noqa: ANN001, ANN202 - numba kernel
    m = p[_P_M]
    n_mu = mu.shape[0]
    for k in range(x.shape[0]):
        yaw = x[k, 2]
        vx = x[k, 3]
        vy = x[k, 4]
        r = x[k, 5]
        fx, fy, mz = _forces(vx, vy, r, u[k, 0], u[k, 1], mu[k if n_mu > 1 else 0], p, wheels[k])[:3]
        c = math.cos(yaw)
        s = math.sin(yaw)
        xdot[k, 0] = vx * c - vy * s
        xdot[k, 1] = vx * s + vy * c
        xdot[k, 2] = r
        xdot[k, 3] = fx / m + r * vy
        xdot[k, 4] = fy / m - r * vx
        xdot[k, 5] = mz / p[_P_IZ]
        accel[k, 0] = fx / m
        accel[k, 1] = fy / m


class _Batch(NamedTuple):
    lead: tuple[int, ...]
    x: NDArray[np.float64]
    u: NDArray[np.float64]
    mu: NDArray[np.float64]


def _prepare(x: ArrayLike, u: ArrayLike, params: VehicleParams, mu: ArrayLike | None) -> _Batch:
    if not isinstance(params, VehicleParams):
        raise ValueError(f"params must be a VehicleParams, got {type(params).__name__}")
    x_arr = np.asarray(x, dtype=np.float64)
    u_arr = np.asarray(u, dtype=np.float64)
    if x_arr.ndim < 1 or x_arr.shape[-1] != STATE_DIM:
        raise ValueError(f"x must have last dimension {STATE_DIM} [X, Y, yaw, vx, vy, r], got shape {x_arr.shape}")
    if u_arr.ndim < 1 or u_arr.shape[-1] != INPUT_DIM:
        raise ValueError(f"u must have last dimension {INPUT_DIM} [delta_f, torque], got shape {u_arr.shape}")
    mu_arr = np.asarray(params.friction_nominal if mu is None else mu, dtype=np.float64)
    lead = x_arr.shape[:-1]
    if u_arr.shape[:-1] != lead or (mu_arr.ndim and mu_arr.shape != lead):
        try:
            lead = np.broadcast_shapes(lead, u_arr.shape[:-1], mu_arr.shape)
        except ValueError:
            raise ValueError(
                f"leading dimensions do not broadcast: x {x_arr.shape}, u {u_arr.shape}, mu {mu_arr.shape}"
            ) from None
    n = math.prod(lead)
    xf = np.ascontiguousarray(np.broadcast_to(x_arr, lead + (STATE_DIM,))).reshape(n, STATE_DIM)
    uf = np.ascontiguousarray(np.broadcast_to(u_arr, lead + (INPUT_DIM,))).reshape(n, INPUT_DIM)
    muf = mu_arr.reshape(1) if mu_arr.ndim == 0 else np.ascontiguousarray(np.broadcast_to(mu_arr, lead)).reshape(n)
    if not np.isfinite(xf).all():
        raise ValueError("x contains non-finite values")
    if not np.isfinite(uf).all():
        raise ValueError("u contains non-finite values")
    if not (np.isfinite(muf).all() and (muf > 0.0).all()):
        raise ValueError("mu must be finite and > 0")
    return _Batch(lead, xf, uf, muf)


def substeps(params: VehicleParams, dt_s: float) -> int:
    """Number of equal sub-steps `step` splits dt_s into (each <= params.max_substep_s)."""
    return max(1, math.ceil(dt_s / params.max_substep_s - 1e-9))


def step(
    x: ArrayLike, u: ArrayLike, params: VehicleParams, dt_s: float, mu: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Advance the state by dt_s seconds holding u; returns a new array x_next[..., 6].

    x[..., 6], u[..., 2] and mu (scalar or array, per vehicle; default params.friction_nominal)
    broadcast over the leading dimensions. Inputs are not modified. dt_s is split into
    ceil(dt_s / params.max_substep_s) equal sub-steps.
    """
    try:
        dt = float(dt_s)
    except (TypeError, ValueError):
        dt = math.nan
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    batch = _prepare(x, u, params, mu)
    n_sub = substeps(params, dt)
    out = np.empty_like(batch.x)
    _step_kernel(batch.x, batch.u, batch.mu, params.packed, dt, n_sub, out)
    return out.reshape(batch.lead + (STATE_DIM,))


def derivatives(
    x: ArrayLike, u: ArrayLike, params: VehicleParams, mu: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """State derivative xdot[..., 6] and body-frame accelerations [ax, ay][..., 2] (m/s^2).

    ax = Fx/m and ay = Fy/m are what an IMU at the CG reads (vdot plus the r x v terms).
    """
    batch = _prepare(x, u, params, mu)
    n = batch.x.shape[0]
    xdot = np.empty((n, STATE_DIM))
    accel = np.empty((n, 2))
    wheels = np.empty((n, WHEEL_ROWS, 4))
    _derivative_kernel(batch.x, batch.u, batch.mu, params.packed, xdot, accel, wheels)
    return xdot.reshape(batch.lead + (STATE_DIM,)), accel.reshape(batch.lead + (2,))


class WheelStates(NamedTuple):
    """Per-wheel quantities [..., 4] in WHEELS order (FL, FR, RL, RR); forces in the wheel frame."""

    normal_load_n: NDArray[np.float64]
    slip_angle_rad: NDArray[np.float64]
    slip_ratio: NDArray[np.float64]
    longitudinal_force_n: NDArray[np.float64]
    lateral_force_n: NDArray[np.float64]
    wheel_speed_radps: NDArray[np.float64]


def wheel_states(
    x: ArrayLike, u: ArrayLike, params: VehicleParams, mu: ArrayLike | None = None
) -> WheelStates:
    """Wheel loads, slips, forces and spin speeds for the given state and input.

    The slip ratio is the one at which the pure-slip longitudinal curve (eqs 26/28) gives the
    wheel's force, on the rising branch (what an ABS/TCS-controlled wheel runs at); the wheel
    speed follows from it, e.g. for simulated wheel-speed sensors.
    """
    batch = _prepare(x, u, params, mu)
    n = batch.x.shape[0]
    wheels = np.empty((n, WHEEL_ROWS, 4))
    _derivative_kernel(batch.x, batch.u, batch.mu, params.packed, np.empty((n, STATE_DIM)), np.empty((n, 2)), wheels)
    mu_w = np.broadcast_to(batch.mu.reshape(-1, 1), (n, 4))
    slip = _slip_ratio_kernel(wheels[:, _W_FX], wheels[:, _W_FZ], np.ascontiguousarray(mu_w), params.packed)
    v_long = wheels[:, _W_VL]
    speed = (v_long + slip * np.abs(v_long)) / params.wheel_radius_m
    shape = batch.lead + (4,)
    return WheelStates(
        normal_load_n=wheels[:, _W_FZ].reshape(shape),
        slip_angle_rad=wheels[:, _W_ALPHA].reshape(shape),
        slip_ratio=slip.reshape(shape),
        longitudinal_force_n=wheels[:, _W_FX].reshape(shape),
        lateral_force_n=wheels[:, _W_FY].reshape(shape),
        wheel_speed_radps=speed.reshape(shape),
    )


@numba.njit(cache=True)
def _slip_ratio_kernel(fx, fz, mu, p):  # noqa: ANN001, ANN202 - numba kernel
    # B_x = K_x/F_z / (C_x * mu), slip = z / B_x
    out = np.zeros(fx.shape)
    for k in range(fx.shape[0]):
        for i in range(fx.shape[1]):
            fmax = mu[k, i] * fz[k, i]
            if fmax > 0.0:
                z = mf_inverse_rising(abs(fx[k, i]) / fmax, p[_P_CX], p[_P_EX])
                out[k, i] = math.copysign(z * p[_P_CX] * mu[k, i] / p[_P_KX], fx[k, i])
    return out
