"""Is the driver's own action on a collision course? A short prediction of the held action.

The learned V_h and Q_h(x, u_d) say how close the state is to the CARS; both are approximations,
and the shipped ones read too unsafe near an obstacle beside the path (docs/shared_control.md,
"Held path"). This module gives a certificate the other way round: the path the car follows if
the driver holds his steering angle, predicted with the linear single-track model, keeps the
centre of gravity at least `margin_m` outside the obstacle's ellipse over the whole horizon.

The held action is one admissible continuation of u_d, so the maximum of h along its path is an
upper bound on the true Q_h(x, u_d) (the value takes the best continuation): a clear held path is
a state the driver's action already keeps safe, whatever the networks read. The trigger uses it
for the start of an intervention (authority.InterventionTrigger): a driver on a clear path is not
taken over. With a larger clearance (`release_margin_m`: hysteresis) it also ends a running one:
a driver whose own steering now passes the obstacle clear gets the wheel back (the hand-back),
and a new intervention starts as soon as his held path is no longer clear.

The prediction, and why it may be trusted:
- curvature: from the measured yaw rate (r / v) towards the steady-state curvature of the held
  angle, delta / (L + K_us v^2) (the envelope's own vehicle model, safety/limits.py), with a
  first-order lag `yaw_lag_s`; the measured side-slip angle is held;
- speed held (the driver's braking only shortens the path to a prefix of this one);
- the obstacle moves at constant velocity: the one the loop gives the networks, or, for networks
  that take none, PERCEPTION_ObstacleMotion's while it is valid for the same obstacle (else
  standing, the networks' own view; controller/loop.py);
- trusted only inside the linear range of the tyres: where the current or the held curvature
  asks more than `max_lat_accel_share` of mu g, the path is not claimed clear;
- `margin_m` around the ellipse (whose semi-axes already hold the car's footprint) covers the
  prediction's lateral error over the horizon and the perception's noise.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from pydantic import BaseModel, ConfigDict, Field

G_MPS2 = 9.81


class HeldPathConfig(BaseModel):
    """The held-path certificate. Values chosen here (the paper has no such check); each says why."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="False: interventions start on V_h and Q_h(x, u_d) alone, as the paper")
    horizon_s: float = Field(
        3.0, gt=0.0, le=10.0, description="prediction horizon: beyond the detection distances of the scenarios "
        "(15-25 m) at up to 15 m/s, 45 m; longer adds the prediction's error, not cases"
    )
    step_s: float = Field(0.05, gt=0.0, le=0.2, description="integration step: 0.6 m at 12.5 m/s, a tenth of the smallest semi-axis")
    margin_m: float = Field(
        0.5, ge=0.0, le=5.0, description="clearance the path keeps outside the ellipse: a curvature error of 1e-3 1/m "
        "(0.003 rad of held angle) moves the path 0.3 m at 25 m (s^2 / 2), plus twice the obstacle's position noise"
    )
    yaw_lag_s: float = Field(
        0.15, gt=0.0, le=1.0, description="first-order lag from the measured to the held angle's curvature: a car's "
        "yaw-rate response to a steering step at 10-15 m/s settles in 0.3-0.5 s"
    )
    release_margin_m: float | None = Field(
        1.0, ge=0.0, le=5.0, description="also end a running intervention once the held path keeps this clearance; "
        "None: only V_h and Q_h(x, u_d) end it. margin_m plus the hand-back's own transient: the wheel returns "
        "from the command to the driver's angle (up to 0.1 rad apart) at the 0.8 rad/s rate, which turns the "
        "heading by about 0.025 rad at 12.5 m/s and moves the path 0.5 m at 20 m"
    )
    guides_argmin: bool = Field(
        True, description="the argmin (action_source = 'reachability', argmin_side_hold) takes the driver's own "
        "angle where he steers further out on its side and his held path passes the obstacle further off than the "
        "argmin's, both inside the linear tyre range (clearer_than): there the path model is trusted, and the "
        "networks, trained from 8 m/s up, are not at the creeping speeds of a braking driver"
    )
    path_escape: bool = Field(
        True, description="while intervening, where the path model is trusted (the linear tyre range): the argmin's "
        "angle, where its held path does not clear the obstacle by margin_m, is widened on its side to the nearest "
        "angle whose path does, or across to the other side's where only that bound clears (path_escape), and gamma "
        "is raised to the smallest weight whose blend's held path clears, where u_m's does (path_floor; not for a learned policy, trained without it). The networks, trained from 8 m/s up, read a braking driver's creep "
        "(about 3 m/s) as safe step by step and ask too small an angle there"
    )
    max_lat_accel_share: float = Field(
        0.7, gt=0.0, le=1.0, description="the linear tyre range: above this share of mu g the single-track model "
        "no longer predicts the path, and nothing is claimed clear"
    )
    turning_away: bool = Field(
        True, description="no intervention starts, at any lateral acceleration, while the driver's course line passes "
        "the obstacle by margin_m and his held angle turns the car away from it (turning_away): a car turning away "
        "cannot come back within the horizon, whatever the tyres deliver. A capable driver who swerves hard is not "
        "taken over once his course clears the obstacle, nor one who steers away past an obstacle beside the lane. "
        "It does not end a running intervention (measured: docs/shared_control.md)"
    )


@dataclasses.dataclass(frozen=True, slots=True)
class HeldPath:
    """The held action's path and the obstacle it is checked against (SI, the test-track frame)."""

    clear: bool  # the path keeps margin_m outside the obstacle over the whole horizon
    h_max: float  # the largest h of the inflated ellipse along the path (>= 0: it reaches the margin)
    t_reach_s: float  # when it first reaches the inflated ellipse (inf: never within the horizon)


@dataclasses.dataclass(frozen=True, slots=True)
class PathScene:
    """What both path checks are asked about (SI, the test-track frame): the state x = (X, Y, yaw,
    vx, vy, r), the obstacle (x, y, yaw, a, b) and its velocity in its own frame, the friction
    estimate, and the envelope's vehicle model (wheelbase, understeer gradient)."""

    x: tuple[float, float, float, float, float, float]
    obstacle: tuple[float, float, float, float, float]
    obstacle_vel_mps: tuple[float, float]
    mu: float
    wheelbase_m: float
    understeer_radpmps2: float

    def finite(self, delta_rad: float) -> bool:
        """All inputs finite and the ellipse a real one: nothing is certified otherwise."""
        values = (*self.x, delta_rad, *self.obstacle, *self.obstacle_vel_mps, self.mu)
        return all(math.isfinite(v) for v in values) and self.obstacle[3] > 0.0 and self.obstacle[4] > 0.0

    def obstacle_velocity_track(self) -> tuple[float, float]:
        """The obstacle's velocity turned from its own frame into the track frame."""
        co, so = math.cos(self.obstacle[2]), math.sin(self.obstacle[2])
        vx, vy = self.obstacle_vel_mps
        return co * vx - so * vy, so * vx + co * vy


def clearer_than(a: HeldPath, b: HeldPath) -> bool:
    """Whether path a passes the obstacle further off than path b, both trusted (finite h_max):
    a path that never reaches the inflated ellipse beats one that does; of two clear paths the
    smaller h_max (further outside) wins, of two that reach it the later reach."""
    if not (math.isfinite(a.h_max) and math.isfinite(b.h_max)):
        return False
    if a.clear != b.clear:
        return a.clear
    return a.h_max < b.h_max if a.clear else a.t_reach_s > b.t_reach_s


def _first_clear(a_rad: float, b_rad: float, lo: float, clear: Callable[[float], bool], iterations: int) -> float:
    """The least t in [lo, 1], to (1 - lo) / 2**iterations, with clear(a + t (b - a)), where
    t = 1 is clear and t = lo is not: bisection, the result always a t tested clear (or 1)."""
    hi = 1.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if clear(a_rad + mid * (b_rad - a_rad)):
            hi = mid
        else:
            lo = mid
    return hi


def path_floor(gamma_value: float, u_m_rad: float, u_d_rad: float, clear: Callable[[float], bool],
               iterations: int = 6) -> float:
    """The smallest weight g >= gamma_value (to 1/2**iterations of the rest) whose blend
    u_d + g (u_m - u_d) (eq 11) has a clear held path (`clear(angle)`), where u_m's own is clear;
    else gamma_value. Clearance grows with the angle away from the obstacle in the linear range, so
    the clear weights form an interval up to 1 and bisection finds its start. Six steps: 1.6 % of
    the span, 8 held-path calls at most."""
    if not (math.isfinite(gamma_value) and math.isfinite(u_m_rad) and math.isfinite(u_d_rad)) or gamma_value >= 1.0:
        return gamma_value
    if clear(u_d_rad + gamma_value * (u_m_rad - u_d_rad)) or not clear(u_m_rad):
        return gamma_value
    return _first_clear(u_d_rad, u_m_rad, gamma_value, clear, iterations)


def path_escape(u_from_rad: float, bounds_rad: tuple[float, float], clear: Callable[[float], bool],
                iterations: int = 5) -> float:  # fmt: skip
    """The angle nearest u_from on the way to the envelope's bound on the machine's side, bounds_rad[0],
    whose held path is clear (u_from's is not), to 1/2**iterations of the way; where that bound's
    path does not clear but the other bound's (bounds_rad[1]) does, the nearest on the way across to
    that one (the networks' side is no escape at all there); u_from where neither clears. As in
    path_floor, clearance grows monotonically along either way in the linear range."""
    for edge_rad in bounds_rad:
        if clear(edge_rad):
            return u_from_rad + _first_clear(u_from_rad, edge_rad, 0.0, clear, iterations) * (edge_rad - u_from_rad)
    return u_from_rad


def turning_away(cfg: HeldPathConfig, scene: PathScene, delta_d_rad: float, margin_m: float | None = None) -> bool:
    """The turning-away certificate, for the trigger where held_path claims nothing (beyond the
    linear tyre range): the obstacle, inflated by `margin_m`, lies wholly on one side of the car's
    course line (the velocity's direction through the centre of gravity) over the horizon, and the
    held action turns the car the other way or keeps it straight.

    Why it holds without a tyre model: the path's curvature is the lateral acceleration over v^2,
    at most mu g / v^2 (friction), and for a held angle at most max(|r / v|, |delta| / L) (the
    measured and the kinematic curvature: the understeer gradient is never negative). Its course
    rate is then at most sqrt(mu g kappa) at any speed profile, braking included (the smaller of
    mu g / v and v kappa). While the course has turned less than half a turn away, the car never
    moves towards the obstacle's side of the initial course line; where the measured yaw rate or
    the held angle point towards it (kappa_t), the path drifts at most kappa_t s^2 / 2 that way
    over s = v T. So the certificate needs the half turn not to be reached within the horizon,
    and the obstacle's clearance from the line (its own motion over the horizon included) to
    exceed that drift. The one assumption, as in held_path: the car turns the way its wheels and
    its yaw rate point (no spin)."""
    px, py, yaw, vx, vy, r = scene.x
    ox, oy, oyaw, a, b = scene.obstacle
    mu = scene.mu
    if not scene.finite(delta_d_rad) or vx <= 1.0 or mu <= 0.0:
        return False
    v = math.hypot(vx, vy)
    m = cfg.margin_m if margin_m is None else margin_m
    course = yaw + math.atan2(vy, vx)
    cc, sc = math.cos(course), math.sin(course)
    lateral_m = -sc * (ox - px) + cc * (oy - py)  # the obstacle's centre left of the course line
    phi = oyaw - course
    half_width_m = math.hypot((a + m) * math.sin(phi), (b + m) * math.cos(phi))  # across the line
    side = 1.0 if lateral_m > 0.0 else -1.0
    ovx, ovy = scene.obstacle_velocity_track()
    closing_mps = max(0.0, -side * (-sc * ovx + cc * ovy))  # the obstacle's speed towards the line
    clearance_m = abs(lateral_m) - half_width_m - closing_mps * cfg.horizon_s
    kappa0, kappa_kin = r / vx, delta_d_rad / scene.wheelbase_m
    if math.sqrt(mu * G_MPS2 * max(abs(kappa0), abs(kappa_kin))) * cfg.horizon_s >= math.pi:
        return False  # it may turn past half a turn within the horizon and come back
    toward = max(0.0, side * kappa0, side * kappa_kin)
    s_m = v * cfg.horizon_s
    return clearance_m > 0.5 * toward * s_m * s_m


def linear_angle_rad(cfg: HeldPathConfig, scene: PathScene) -> float:
    """The largest held angle whose steady curvature stays inside the linear tyre range held_path
    trusts (90 % of it, so rounding never leaves it): where the path model can compare both sides."""
    vx = scene.x[3]
    a_lat_max = 0.9 * cfg.max_lat_accel_share * scene.mu * G_MPS2
    return a_lat_max * (scene.wheelbase_m + scene.understeer_radpmps2 * vx * vx) / max(vx * vx, 1e-9)


def held_path(cfg: HeldPathConfig, scene: PathScene, delta_d_rad: float, margin_m: float | None = None) -> HeldPath:
    """The held-path check of the driver's angle in `scene`; `margin_m` (default cfg.margin_m) the
    clearance asked. Plain floats: it runs every tick."""
    px, py, yaw, vx, vy, r = scene.x
    ox, oy, oyaw, a, b = scene.obstacle
    if not scene.finite(delta_d_rad):
        return HeldPath(False, math.inf, 0.0)  # nothing is certified on an input it cannot use
    v = math.hypot(vx, vy)
    kappa_ss = delta_d_rad / (scene.wheelbase_m + scene.understeer_radpmps2 * vx * vx)
    kappa = r / vx if vx > 1.0 else kappa_ss
    a_lat_max = cfg.max_lat_accel_share * scene.mu * G_MPS2
    if v * v * max(abs(kappa), abs(kappa_ss)) > a_lat_max:
        return HeldPath(False, math.inf, 0.0)
    beta = math.atan2(vy, vx) if vx > 1.0 else 0.0
    m = cfg.margin_m if margin_m is None else margin_m
    ai, bi = 1.0 / (a + m), 1.0 / (b + m)
    co, so = math.cos(oyaw), math.sin(oyaw)
    ovx, ovy = scene.obstacle_velocity_track()
    dt = cfg.step_s
    decay = math.exp(-dt / cfg.yaw_lag_s)
    h_max = -math.inf
    steps = int(math.ceil(cfg.horizon_s / dt))
    for k in range(steps + 1):
        dx, dy = px - ox, py - oy
        xr, yr = (co * dx + so * dy) * ai, (-so * dx + co * dy) * bi
        h = 1.0 - xr * xr - yr * yr
        if h > h_max:
            h_max = h
        if h >= 0.0:
            return HeldPath(False, h_max, k * dt)
        heading = yaw + beta
        px += v * math.cos(heading) * dt
        py += v * math.sin(heading) * dt
        yaw += v * kappa * dt
        kappa = kappa_ss + (kappa - kappa_ss) * decay
        ox += ovx * dt
        oy += ovy * dt
    return HeldPath(True, h_max, math.inf)
