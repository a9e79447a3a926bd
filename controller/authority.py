"""Human-machine authority allocation (paper eqs 8-11) and the intervention trigger.

One implementation, imported by the runtime loop and by training, so both compute
gamma identically. All functions are pure and broadcast over numpy arrays. The loop calls
them on Python floats every 10 ms; each formula is written once against a small set of
operations that exist for arrays (numpy) and for floats (builtins, ~20x cheaper on one
value), with the same result bit for bit. `InterventionTrigger` is the one piece with
memory: the hysteresis on V_h that decides whether the machine intervenes.

Sign convention: V_h < 0 is safe and more negative is safer; V_h > 0 is the CARS.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

F64 = NDArray[np.float64]


class AuthorityParams(BaseModel):
    """Parameters of eqs 8-10 and the intervention trigger. The paper gives no values;
    the defaults place the interesting range of V_h at [-15, 0] as in its section V.A."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Defaults on the shipped networks' V_h scale (docs/shared_control.md, "Scale"): the paper's
    # window [-15, 0] with its trigger at -10 maps to the shipped V_h by V_paper = 2.5 V_h, so
    # the paper's c_CAA 15 and alpha 0.2 become 6 and 0.5 (CAA 0.5 at the trigger, 0.25 at the
    # CARS boundary, as in the paper), and the trigger -10 becomes -4.
    alpha_caa: float = Field(0.5, gt=0.0, description="eq 8 sensitivity of CAA to V_h [1/value]")
    c_caa: float = Field(6.0, ge=0.0, description="eq 8 offset: CAA = 1 at V_h = -c_caa")
    k_cai1: float = Field(10.0, gt=0.0, description="eq 10 steepness of s_CAI")
    k_cai2: float = Field(0.5, ge=0.0, le=1.0, description="eq 10 CAI at which s_CAI = 0.5")
    k_caa1: float = Field(10.0, gt=0.0, description="eq 10 steepness of s_CAA")
    k_caa2: float = Field(0.5, ge=0.0, le=1.0, description="eq 10 CAA at which s_CAA = 0.5")
    gamma_min: float = Field(0.1, ge=0.0, le=1.0, description="eq 10 floor of the machine weight while intervening")
    vh_activation: float = Field(
        -4.0, le=0.0, description="V_h above which the machine may intervene (the paper's -10 on the shipped scale: "
        "above V_h at detection of every on-path obstacle of the standard scenarios, docs/shared_control.md)"
    )
    vh_release_margin: float = Field(
        1.0,
        ge=0.0,
        le=5.0,
        description="hysteresis: an intervention ends only once V_h falls below vh_activation - vh_release_margin "
        "(docs/safety.md: rides through the V_h dips measured on simulated runs, doubled sensor noise included)",
    )
    qh_driver_engage: float = Field(
        -2.7, le=0.0, allow_inf_nan=True, description="the machine intervenes only while the driver's own action is "
        "not safe by this margin, Q_h(x, u_d) > this (-inf: on V_h alone, as the paper); docs/shared_control.md"
    )
    engage_lead_s: float = Field(
        0.65, gt=0.0, le=3.0, description="the same condition as a time: the machine engages once the driver's own "
        "action keeps less than this before the learned CARS boundary, on the calibration's time scale "
        "(models/calibration.json vh_profile; Models.authority sets qh_driver_engage from it where the configuration "
        "does not). 0.65 s: the machine's own reaction time is 0.3 s (its ramp to the envelope's bound at 12.5 m/s, "
        "0.21 s, plus 0.1 s lag), but a low-insight driver brakes T_m = 0.3-0.75 s after detection and his braking "
        "reads safe on Q_h, so the escape must be under way before then; 0.3 s measured 77.8 % against 100 % at "
        "CAI 0.3 on a tuning sample; 0.55 s saved as many cars in the harness but made the capable driver of the "
        "HIL scenario (b) collide in 1 of 5 runs (docs/shared_control.md)"
    )
    reachability_floor: bool = Field(
        True, description="the safety layer's part of eq 10: gamma is raised to the smallest weight whose blend keeps "
        "Q_h(x, u_f) within the filter's safe level whenever u_m does (reachability_floor; False: the paper's gamma)"
    )
    qh_driver_release: float = Field(
        0.2, ge=0.0, le=5.0, description="hysteresis: the intervention ends once Q_h(x, u_d) <= qh_driver_engage - this"
    )
    cai_q_ref: float = Field(
        -0.3, le=0.0, description="eq 9's reference: the Q_h level taken as the edge of safety (the paper's 0, the "
        "CARS boundary, lowered by a margin); with calibrated networks set from cai_lead_s unless configured"
    )
    cai_lead_s: float = Field(
        0.3, gt=0.0, le=3.0, description="the same reference as a time: a driver's action that keeps less than this "
        "before the learned CARS boundary keeps no insight margin (CAI 0), on the calibration's time scale "
        "(Models.authority sets cai_q_ref from it where the configuration does not). 0.3 s: the machine's own "
        "reaction time (its ramp to the envelope's bound at 12.5 m/s, 0.21 s, plus 0.1 s lag); an action that "
        "leaves less leaves the machine no time to save the car if it turns out wrong. With a CARS as tight as "
        "the oracle's, the boundary itself (Q_h = 0) was 0.65 s too late a reference (docs/shared_control.md)"
    )
    standstill_mps: float = Field(
        0.3, ge=0.0, le=2.0, description="an intervention ends once the car's forward speed is below this, and none "
        "starts until it is above moving_off_mps: the front-wheel angle does not move a standing car, so steering "
        "neither causes nor avoids a collision there, and a lock held against the driver only loads the rack "
        "(reversing, which the networks do not model, counts as standing). "
        "0.3 m/s: braking at the friction limit stops the car 0.04 s and 6 mm later. Without it the machine held "
        "full lock against the driver for 3 s after the car had stopped beside the obstacle in 22 of 392 avoidable "
        "cases (unseen seed 24; docs/shared_control.md, Standstill)"
    )
    moving_off_mps: float = Field(
        0.5, ge=0.0, le=3.0, description="no intervention starts below this speed (hysteresis over standstill_mps, "
        "3-5 times the wheel-speed noise): moving off again, the trigger's other conditions decide afresh"
    )
    vh_epsilon: float = Field(
        1e-3, gt=0.0, description="CAI is 0 where cai_q_ref - Q_best is below this: even the best action keeps no margin"
    )

    @model_validator(mode="after")
    def _activation_inside_caa_range(self) -> "AuthorityParams":
        if self.moving_off_mps < self.standstill_mps:
            raise ValueError(f"moving_off_mps ({self.moving_off_mps}) must be >= standstill_mps ({self.standstill_mps})")
        if self.vh_activation < -self.c_caa:
            raise ValueError(
                f"vh_activation ({self.vh_activation}) must be >= -c_caa ({-self.c_caa}): "
                "below -c_caa eq 8 is clamped to CAA = 1 and intervention could never depend on it"
            )
        return self


class _Arrays:
    """numpy on arrays: what training's batches use."""

    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    isfinite = staticmethod(np.isfinite)
    where = staticmethod(np.where)
    tanh = staticmethod(np.tanh)

    @staticmethod
    def ratio(q: F64, v: F64, defined: NDArray[np.bool_]) -> F64:
        return np.divide(q, v, out=np.zeros(np.broadcast(q, v).shape), where=defined)


class _Floats:
    """The same operations on Python floats, for the 100 Hz loop: a numpy ufunc costs about a
    microsecond on one value. Same IEEE results bit for bit (tested): +, -, *, / round alike,
    maximum/minimum propagate NaN as numpy's do, and tanh is numpy's (math.tanh differs in the
    last bit)."""

    @staticmethod
    def maximum(a: float, b: float) -> float:
        return a if a != a or a > b else b  # equal: b, as numpy (signed zeros)

    @staticmethod
    def minimum(a: float, b: float) -> float:
        return a if a != a or a < b else b

    isfinite = staticmethod(math.isfinite)
    tanh = staticmethod(np.tanh)

    @staticmethod
    def where(condition: bool, a: float, b: float) -> float:
        return a if condition else b

    @staticmethod
    def ratio(q: float, v: float, defined: bool) -> float:
        return q / v if defined else 0.0


_Ops = type[_Arrays] | type[_Floats]


def _operands(*xs: ArrayLike) -> tuple[_Ops, tuple[Any, ...]]:
    """Python floats stay floats (the loop's scalars); anything else becomes float64 arrays."""
    if all(type(x) is float for x in xs):
        return _Floats, xs
    return _Arrays, tuple(np.asarray(x, dtype=np.float64) for x in xs)


def _result(x: Any) -> F64:
    return np.float64(x) if isinstance(x, float) else x[()]  # a numpy scalar for scalar input, as before


def _caa(xp: _Ops, v: Any, p: AuthorityParams) -> Any:
    return 1.0 / (1.0 + p.alpha_caa * xp.maximum(v + p.c_caa, 0.0))


def _cai(xp: _Ops, q: Any, best: Any, p: AuthorityParams) -> Any:
    span = p.cai_q_ref - best
    defined = (span > p.vh_epsilon) & xp.isfinite(q) & xp.isfinite(span)
    return xp.minimum(xp.maximum(0.0, xp.ratio(p.cai_q_ref - q, span, defined)), 1.0)  # the ratio is never NaN


def _sigmoid(xp: _Ops, z: Any) -> Any:
    return 0.5 * (1.0 + xp.tanh(0.5 * z))  # = 1/(1+exp(-z)) without overflow


def _gamma(xp: _Ops, i: Any, a: Any, p: AuthorityParams) -> Any:
    s_cai = _sigmoid(xp, p.k_cai1 * (i - p.k_cai2))
    s_caa = _sigmoid(xp, p.k_caa1 * (a - p.k_caa2))
    return xp.maximum(p.gamma_min, (1.0 - s_cai) * (1.0 - s_caa))


def caa(vh: ArrayLike, p: AuthorityParams) -> F64:
    """Collision-avoidance ability, eq 8, in (0, 1].

    The denominator 1 + alpha*(V_h + C) reaches 0 at V_h = -C - 1/alpha and goes negative
    beyond; V_h + C is clamped at 0 so CAA stays in (0, 1] and is monotone non-increasing in V_h.
    """
    xp, (v,) = _operands(vh)
    return _result(_caa(xp, v, p))


def cai(qh_driver: ArrayLike, vh: ArrayLike, p: AuthorityParams, *, q_best: ArrayLike | None = None) -> F64:
    """Collision-avoidance insight, eq 9, with its two references made explicit:

        CAI = (Q_ref - Q_h(x, u_d)) / (Q_ref - Q_best),  clipped to [0, 1]

    The paper's Q_h(x, u_d) / V_h(x) is this with Q_ref = 0 (the CARS boundary) and Q_best =
    V_h = min_u Q_h: the share of the best achievable margin to the boundary that the driver's
    action keeps (1: the best action; 0: an action at or past the boundary). Here Q_ref =
    cai_q_ref, the boundary lowered by the controller's safety margin, and Q_best is the
    minimum of Q_h over the steering grid when the loop has it (the shipped Q_h's minimum lies
    up to 1.5 below its V_h, so the paper's ratio would exceed 1 or, near the CARS, divide two
    numbers near 0). The denominator is then the margin the best steering still has; it
    stays well away from 0 as V_h crosses 0 (Q_best < V_h there), far from the obstacle it is
    large and CAI insensitive to u_d (the paper's property). Where even the best action keeps
    no margin (Q_ref - Q_best < vh_epsilon: deep in the CARS) CAI is 0, as the paper's rule
    for Q_h(x, u_d) > 0; also on non-finite input.
    """
    xp, (q, v) = _operands(qh_driver, vh)
    return _result(_cai(xp, q, _best(xp, v, q_best), p))


def _best(xp: _Ops, v: Any, q_best: ArrayLike | None) -> Any:
    if q_best is None:
        return v
    return q_best if xp is _Floats else np.asarray(q_best, dtype=np.float64)


def gamma(cai_value: ArrayLike, caa_value: ArrayLike, p: AuthorityParams) -> F64:
    """Machine weight, eq 10: max(gamma_min, (1 - s_CAI)(1 - s_CAA)). Falls as insight or ability rise."""
    xp, (i, a) = _operands(cai_value, caa_value)
    return _result(_gamma(xp, i, a, p))


def blend(gamma_value: ArrayLike, u_m: ArrayLike, u_d: ArrayLike) -> F64:
    """Final command, eq 11: u_f = gamma*u_m + (1 - gamma)*u_d.

    gamma broadcasts against the leading dims of u; give gamma[..., None] for u[..., k].
    """
    _, (g, m, d) = _operands(gamma_value, u_m, u_d)
    return _result(g * m + (1.0 - g) * d)


def allocate(vh: ArrayLike, qh_driver: ArrayLike, p: AuthorityParams, intervening: ArrayLike, *,
             q_best: ArrayLike | None = None) -> tuple[F64, F64, F64]:
    """(CAA, CAI, gamma) for the current state. gamma follows eq 10 where `intervening` (the
    trigger's decision, `InterventionTrigger`) and is 0 (the driver alone) elsewhere, so it
    falls to 0, not gamma_min, once the intervention is released; non-finite V_h gives gamma 0,
    the caller's fault handling decides what happens then. q_best: see `cai`."""
    xp, (v, q) = _operands(vh, qh_driver)
    a = _caa(xp, v, p)
    i = _cai(xp, q, _best(xp, v, q_best), p)
    on = intervening if xp is _Floats else np.asarray(intervening, dtype=bool)
    g = xp.where(xp.isfinite(v) & on, _gamma(xp, i, a, p), 0.0)
    return _result(a), _result(i), _result(g)


def reachability_floor(gamma_value: float, u_m: float, u_d: float, grid_rad: NDArray[np.float64],
                       q_grid: NDArray[np.floating], level: float, *, u_m_is_escape: bool = False) -> float:
    """The smallest weight g >= gamma_value whose blend u_d + g (u_m - u_d) (eq 11) keeps Q_h at or
    below `level` where u_m itself does; else gamma_value, or with `u_m_is_escape` (u_m is the
    reachability escape: the argmin's or the filter's) the smallest weight whose blend is no worse
    than Q_h(x, u_m): where no angle keeps a margin (at and inside the learned CARS) the driver's
    share only dilutes the best escape (the paper's gamma never exceeds (1 - s_CAI)(1 - s_CAA) < 1,
    0.92 with the shipped settings, which took 8 % of the amplitude of escapes that needed all of
    it: docs/shared_control.md). A learned policy's u_m is no such escape: it keeps eq 10's weight
    there. Where eq 10's blend already meets the level, its weight stays. Q_h is known on the grid (ascending
    angles) and interpolated linearly between its points (held at its ends beyond them), so Q_h
    along the blend is piecewise linear in g and the smallest g is exact: the first crossing of
    `level` from the eq 10 blend toward u_m. The filter's u_m is the safe angle nearest u_d, so
    with this floor its command is u_d where u_d is safe and u_m otherwise (least restrictive)."""
    g = np.asarray(grid_rad, dtype=np.float64)
    q = np.asarray(q_grid, dtype=np.float64)
    if not (math.isfinite(gamma_value) and math.isfinite(u_m) and math.isfinite(u_d)) or gamma_value >= 1.0:
        return gamma_value
    u0 = u_d + gamma_value * (u_m - u_d)
    q_m = float(np.interp(u_m, g, q))
    if q_m > level:
        if not u_m_is_escape:
            return gamma_value
        level = q_m  # no margin anywhere: no worse than the escape itself
    if float(np.interp(u0, g, q)) <= level:
        return gamma_value
    lo, hi = (u0, u_m) if u0 < u_m else (u_m, u0)
    inner = g[(g > lo) & (g < hi)]
    pts = np.concatenate(([u0], inner if u0 < u_m else inner[::-1], [u_m]))  # from the blend toward u_m
    qp = np.interp(pts, g, q)
    k = int(np.argmax(qp <= level))  # first point at or below the level (the last one, u_m, is)
    t = (level - qp[k - 1]) / (qp[k] - qp[k - 1])  # qp[k - 1] > level >= qp[k]
    u_star = pts[k - 1] + t * (pts[k] - pts[k - 1])
    return min(1.0, max(gamma_value, (u_star - u_d) / (u_m - u_d)))


class InterventionTrigger:
    """Whether the machine intervenes, with hysteresis on both conditions:

    - V_h: it may start when V_h rises above vh_activation and ends when V_h falls below
      vh_activation - vh_release_margin, so V_h wandering around the threshold does not switch
      it on and off;
    - the driver's own action (qh_driver_engage > -inf): it starts only while Q_h(x, u_d) >
      qh_driver_engage (the driver's action is unsafe) and ends once Q_h(x, u_d) <=
      qh_driver_engage - qh_driver_release: a driver whose own steering is safe is left alone,
      and gamma returns to 0.

    - standstill: it ends once the forward speed is below standstill_mps and starts only
      above moving_off_mps (steering does not move a standing car);
    - the held path (controller/threat.py): it does not start while the driver's held action
      keeps a clear path past the obstacle (`path_clear`): an upper bound on the true Q_h(x, u_d)
      that says safe, whatever the learned one reads; a running one ends when the loop reports
      the path clear by its (larger) release margin.

    `reset` (after a fault, without an obstacle, on a non-finite V_h) forgets a running
    intervention: the next one needs both conditions again.
    """

    def __init__(self, p: AuthorityParams) -> None:
        self._enter = p.vh_activation
        self._leave = p.vh_activation - p.vh_release_margin
        self._q_enter = p.qh_driver_engage
        self._q_leave = p.qh_driver_engage - p.qh_driver_release  # -inf: never released by the driver's action
        self._stopped = p.standstill_mps
        self._moving = p.moving_off_mps
        self.intervening = False

    def update(self, vh: float, qh_driver: float = math.nan, path_clear: bool = False,
               vx_mps: float = math.inf) -> bool:
        """This tick's decision from this tick's V_h and Q_h(x, u_d) (NaN: unknown, counts as
        unsafe), whether the driver's held path is certified clear (False: not known to be;
        while intervening: clear by the release margin, where one is configured) and the
        longitudinal speed (inf: not given, moving; NaN: ends nothing and starts nothing)."""
        if not math.isfinite(vh):
            self.intervening = False
        elif self.intervening:
            released = qh_driver <= self._q_leave or path_clear or vx_mps < self._stopped  # False for NaN
            self.intervening = not (vh < self._leave or released)
        else:
            unsafe = not qh_driver <= self._q_enter  # NaN: unsafe
            self.intervening = vh > self._enter and unsafe and not path_clear and vx_mps > self._moving
        return self.intervening

    def reset(self) -> None:
        self.intervening = False
