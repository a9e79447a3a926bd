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
- Static plus dynamic load transfer from the longitudinal demand and the centripetal
  acceleration r*vx (the state carries no acceleration, and roll dynamics lag it anyway).
- Integration: linearly implicit Euler in (vy, r) with the tires' secant stiffness as the
  Jacobian (stable at standstill and at 10 ms), explicit vx with a no-reversal rule for
  brakes and resistances, trapezoidal pose update. eq 30 is the explicit limit of this.
"""

from __future__ import annotations

import dataclasses
import math
from functools import cached_property
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from reachsteer.training.sim.tire import mf_fraction_and_slope, mf_inverse_rising, peak_z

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
        """Parameters as the flat float64 vector the kernels read (layout: the _P_* indices)."""
        vec = np.array([float(getattr(self, name)) for name in _PACKED_FIELDS], dtype=np.float64)
        vec.flags.writeable = False
        return vec


_PACKED_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(VehicleParams))
(
    _P_M, _P_IZ, _P_LA, _P_LB, _P_WF, _P_WR, _P_H, _P_RW, _P_MU0, _P_KYF, _P_KYR, _P_KYDEG, _P_CY, _P_EY,
    _P_KX, _P_CX, _P_EX, _P_ROLLF, _P_BRAKEF, _P_DRIVEF, _P_ABS, _P_FRR, _P_CDA, _P_RHO, _P_TDMAX,
    _P_TBMAX, _P_DMAX, _P_VMIN, _P_VBAND, _P_HMAX, _P_G,
) = range(len(_PACKED_FIELDS))
assert _PACKED_FIELDS[_P_G] == "gravity_mps2" and _PACKED_FIELDS[_P_KX] == "slip_stiffness_coeff"

# Rows of the per-wheel scratch the force routine fills: normal load, slip angle,
# longitudinal and lateral tire force (wheel frame), wheel-plane speed.
_W_FZ, _W_ALPHA, _W_FX, _W_FY, _W_VL = range(5)
_W_ROWS = 5


@numba.njit(cache=True)
def _forces(vx, vy, r, delta, torque, mu, p, wheel):  # noqa: ANN001, ANN202 - numba kernel
    """Body-frame force sum, yaw moment and damping matrix for one vehicle.

    The one implementation of the forces: step, derivatives and wheel_states all call it.
    Fills wheel[_W_*, 0..3] (FL, FR, RL, RR). Returns (Fx, Fy, Mz, D00, D01, D02, D11, D12, D22):
    D is the symmetric matrix with (Fx, Fy, Mz) ~ -D @ (vx, vy, r) for the dissipative forces
    (tire side force, brakes, rolling resistance, drag), built from secant coefficients
    (force / speed), so it is positive semi-definite; the step kernel uses it as the Jacobian.
    """
    m = p[_P_M]
    la = p[_P_LA]
    lb = p[_P_LB]
    wheelbase = la + lb
    h = p[_P_H]
    g = p[_P_G]
    rw = p[_P_RW]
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

    # Load transfer from estimated accelerations: the longitudinal demand (capped at what
    # the tires can carry) and the centripetal part r*vx of the lateral acceleration.
    # Transfers are capped where a wheel would lift, so the four loads always sum to m*g.
    a_cap = eta * mu * g
    ax_est = (drive_nm - brake_nm * min(max(vx / band, -1.0), 1.0)) / (rw * m)
    ax_est = min(max(ax_est, -a_cap), a_cap)
    ay_est = min(max(r * vx, -mu * g), mu * g)
    fz_static_f = 0.5 * m * g * lb / wheelbase
    fz_static_r = 0.5 * m * g * la / wheelbase
    dfz_long = 0.5 * m * ax_est * h / wheelbase
    dfz_long = min(max(dfz_long, -fz_static_f), fz_static_r)
    fz_axle_f = fz_static_f - dfz_long  # per wheel, before lateral transfer
    fz_axle_r = fz_static_r + dfz_long
    dfz_lat_f = m * ay_est * h * p[_P_ROLLF] / p[_P_WF]
    dfz_lat_f = min(max(dfz_lat_f, -fz_axle_f), fz_axle_f)
    dfz_lat_r = m * ay_est * h * (1.0 - p[_P_ROLLF]) / p[_P_WR]
    dfz_lat_r = min(max(dfz_lat_r, -fz_axle_r), fz_axle_r)

    drag_coeff = 0.5 * p[_P_RHO] * p[_P_CDA] * abs(vx)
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
        front = i < 2
        left = i % 2 == 0
        if front:
            xi = la
            yi = 0.5 * p[_P_WF] if left else -0.5 * p[_P_WF]
            fz = fz_axle_f + (-dfz_lat_f if left else dfz_lat_f)
            fz0 = fz_static_f
            ky_coeff = p[_P_KYF]
            ci = cd
            si = sd
            t_drive = drive_nm * 0.5 * p[_P_DRIVEF]
            t_brake = brake_nm * 0.5 * p[_P_BRAKEF]
        else:
            xi = -lb
            yi = 0.5 * p[_P_WR] if left else -0.5 * p[_P_WR]
            fz = fz_axle_r + (-dfz_lat_r if left else dfz_lat_r)
            fz0 = fz_static_r
            ky_coeff = p[_P_KYR]
            ci = 1.0
            si = 0.0
            t_drive = drive_nm * 0.5 * (1.0 - p[_P_DRIVEF])
            t_brake = brake_nm * 0.5 * (1.0 - p[_P_BRAKEF])

        # wheel-centre velocity in the wheel frame; (ci, si, lever_*) map (vx, vy, r) onto it
        lever_long = xi * si - yi * ci
        lever_lat = xi * ci + yi * si
        v_long = ci * vx + si * vy + lever_long * r
        v_lat = -si * vx + ci * vy + lever_lat * r
        u_reg = max(abs(v_long), vmin)
        alpha = -math.atan(v_lat / u_reg)

        # longitudinal: quasi-static wheel; brake and rolling resistance oppose the rolling,
        # ramped over a small speed band (Coulomb friction made continuous at standstill)
        roll_dir = min(max(v_long / band, -1.0), 1.0)
        demand = t_drive / rw - (t_brake / rw + p[_P_FRR] * fz) * roll_dir
        fmax = mu * fz
        cap = eta * fmax
        fx = min(max(demand, -cap), cap)
        c_long = abs(fx) / max(abs(v_long), band) if (t_drive == 0.0 and fx * v_long < 0.0) else 0.0

        # lateral: eqs 27/29 with B from the load-dependent cornering stiffness
        ky_norm = ky_coeff * max(1.0 - p[_P_KYDEG] * (fz - fz0) / fz0, 0.2)
        b = ky_norm / (cy * mu)
        ellipse = math.sqrt(max(1.0 - (fx / fmax) ** 2, 0.0)) if fmax > 0.0 else 0.0
        frac, slope = mf_fraction_and_slope(b * alpha, cy, ey)
        fy = fmax * frac * ellipse
        # tangent cornering stiffness, N/rad; past the peak it is negative and the
        # (then non-stiff) saturated force is left to the explicit part
        c_lat = max(fmax * ellipse * slope * b, 0.0) / u_reg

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
        wheel[_W_VL, i] = v_long

    return fx_sum, fy_sum, mz, d00, d01, d02, d11, d12, d22


@numba.njit(cache=True)
def _step_kernel(x, u, mu, p, dt_s, n_sub, out):  # noqa: ANN001, ANN202 - numba kernel
    m = p[_P_M]
    iz = p[_P_IZ]
    h = dt_s / n_sub
    wheel = np.empty((_W_ROWS, 4))
    n_mu = mu.shape[0]
    for k in range(x.shape[0]):
        px = x[k, 0]
        py = x[k, 1]
        yaw = x[k, 2]
        vx = x[k, 3]
        vy = x[k, 4]
        r = x[k, 5]
        delta = u[k, 0]
        torque = u[k, 1]
        mu_k = mu[k if n_mu > 1 else 0]
        for _ in range(n_sub):
            fx, fy, mz, d00, d01, d02, d11, d12, d22 = _forces(vx, vy, r, delta, torque, mu_k, p, wheel)
            f0 = h * (fx / m + r * vy)
            f1 = h * (fy / m - r * vx)
            f2 = h * mz / iz
            # Linearly implicit theta step: (I - theta*h*J) dv = h*f, J = -diag(1/m, 1/m, 1/Iz) D
            # + body-frame terms. theta = 1/2 (second order) unless the stiffest mode (bounded
            # by the trace) has h*lambda > 2, then the smallest theta that keeps every mode's
            # amplification in [0, 1): no sign flips, no numerical oscillation.
            h_lam = h * (d00 / m + d11 / m + d22 / iz)
            th = 1.0 - 1.0 / h_lam if h_lam > 2.0 else 0.5
            th *= h
            a00 = 1.0 + th * d00 / m
            a01 = th * (d01 / m - r)
            a02 = th * (d02 / m - vy)
            a10 = th * (d01 / m + r)
            a11 = 1.0 + th * d11 / m
            a12 = th * (d12 / m + vx)
            a20 = th * d02 / iz
            a21 = th * d12 / iz
            a22 = 1.0 + th * d22 / iz
            c00 = a11 * a22 - a12 * a21
            c01 = a02 * a21 - a01 * a22
            c02 = a01 * a12 - a02 * a11
            inv_det = 1.0 / (a00 * c00 + a10 * c01 + a20 * c02)
            vx_new = vx + (c00 * f0 + c01 * f1 + c02 * f2) * inv_det
            vy_new = vy + ((a12 * a20 - a10 * a22) * f0 + (a00 * a22 - a02 * a20) * f1 + (a02 * a10 - a00 * a12) * f2) * inv_det
            r_new = r + ((a10 * a21 - a11 * a20) * f0 + (a01 * a20 - a00 * a21) * f1 + (a00 * a11 - a01 * a10) * f2) * inv_det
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
        out[k, 0] = px
        out[k, 1] = py
        out[k, 2] = yaw
        out[k, 3] = vx
        out[k, 4] = vy
        out[k, 5] = r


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


def step(
    x: ArrayLike, u: ArrayLike, params: VehicleParams, dt_s: float, mu: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Advance the state by dt_s seconds holding u; returns a new array x_next[..., 6].

    x[..., 6], u[..., 2] and mu (scalar or array, per vehicle; default params.friction_nominal)
    broadcast over the leading dimensions. Inputs are not modified. dt_s is split into
    ceil(dt_s / params.max_substep_s) equal sub-steps.
    """
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    batch = _prepare(x, u, params, mu)
    n_sub = max(1, math.ceil(dt / params.max_substep_s - 1e-9))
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
    wheels = np.empty((n, _W_ROWS, 4))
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
    wheels = np.empty((n, _W_ROWS, 4))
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
