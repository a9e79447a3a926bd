import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from controller.authority import AuthorityParams, InterventionTrigger, allocate, blend, caa, cai, gamma

P = AuthorityParams()
finite = st.floats(-1e6, 1e6, allow_nan=False)


def test_caa_matches_eq8_in_its_range():
    for vh in (-P.c_caa, P.vh_activation, -1.0, 0.0, 2.0):
        expected = 1.0 / (1.0 + P.alpha_caa * (vh + P.c_caa))
        assert caa(vh, P) == pytest.approx(expected)


def test_caa_denominator_is_clamped_below_minus_c():
    # eq 8's denominator would vanish at V_h = -C - 1/alpha; the clamp keeps CAA = 1 there and beyond
    assert caa(-P.c_caa - 1.0 / P.alpha_caa, P) == 1.0
    assert caa(-1e9, P) == 1.0


@given(finite, finite)
def test_caa_bounded_and_monotone(v1, v2):
    lo, hi = sorted((v1, v2))
    a_lo, a_hi = caa(lo, P), caa(hi, P)
    assert 0.0 < a_hi <= a_lo <= 1.0


PAPER = AuthorityParams(cai_q_ref=0.0, vh_activation=-10.0, c_caa=15.0, alpha_caa=0.2)


def test_cai_is_the_papers_ratio_with_its_references():
    # Q_ref = 0 and Q_best = V_h: eq 9 as printed
    assert cai(-5.0, -10.0, PAPER) == pytest.approx(0.5)
    assert cai(-10.0, -10.0, PAPER) == pytest.approx(1.0)
    assert cai(0.5, -10.0, PAPER) == 0.0  # Q_h > 0: the driver's action leads into collision
    assert cai(-1.0, 0.0, PAPER) == 0.0  # at the CARS boundary
    assert cai(-1.0, 2.0, PAPER) == 0.0  # inside the CARS
    assert cai(-12.0, -10.0, PAPER) == 1.0  # learned Q slightly below V: clipped
    assert cai(float("nan"), -10.0, PAPER) == 0.0
    # the default reference: (Q_ref - Q_d) / (Q_ref - Q_best), Q_ref = cai_q_ref
    r = P.cai_q_ref
    assert cai(-5.0, -10.0, P) == pytest.approx((r + 5.0) / (r + 10.0))


def test_cai_is_defined_at_and_around_vh_zero_with_the_grid_minimum():
    """The loop passes Q_best = min over the steering grid, which the shipped Q_h puts below V_h:
    CAI then stays graded as V_h crosses 0 instead of dividing two numbers near 0."""
    r = P.cai_q_ref
    for vh in (-1e-4, 0.0, 1e-4, 0.3):  # at and just inside the learned CARS
        assert cai(-1.0, vh, P, q_best=-1.5) == pytest.approx((r + 1.0) / (r + 1.5))
        assert cai(-1.5, vh, P, q_best=-1.5) == pytest.approx(1.0)  # the best action: full insight
        assert cai(0.2, vh, P, q_best=-1.5) == 0.0  # an action past the margin: none
    # continuous in Q_best through the point where the paper's ratio breaks down
    vals = [float(cai(-0.6, 0.0, P, q_best=b)) for b in np.linspace(-0.6, -3.0, 1000)]
    assert all(abs(a - b) < 0.01 for a, b in zip(vals, vals[1:]))
    # where even the best action keeps no margin (deep in the CARS): 0, as the paper's Q > 0 rule
    assert cai(0.5, 1.0, P, q_best=r + P.vh_epsilon / 2) == 0.0


@given(finite, finite)
def test_cai_always_in_unit_interval(q, v):
    c = cai(q, v, P)
    assert 0.0 <= c <= 1.0


@given(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1))
def test_gamma_bounded_and_decreasing_in_insight_and_ability(i1, i2, a1, a2):
    (i_lo, i_hi), (a_lo, a_hi) = sorted((i1, i2)), sorted((a1, a2))
    g = gamma(i_lo, a_lo, P)
    assert P.gamma_min <= g <= 1.0
    assert gamma(i_hi, a_lo, P) <= g + 1e-12
    assert gamma(i_lo, a_hi, P) <= g + 1e-12


def test_gamma_eq10_value():
    s = lambda z: 1.0 / (1.0 + math.exp(-z))  # noqa: E731 - reference sigmoid as printed in the paper
    i, a = 0.3, 0.4
    expected = max(P.gamma_min, (1 - s(P.k_cai1 * (i - P.k_cai2))) * (1 - s(P.k_caa1 * (a - P.k_caa2))))
    assert gamma(i, a, P) == pytest.approx(expected, rel=1e-12)


@given(st.floats(0, 1), finite, finite)
def test_blend_is_convex_combination(g, um, ud):
    uf = blend(g, um, ud)
    assert min(um, ud) - 1e-6 * (abs(um) + abs(ud)) <= uf <= max(um, ud) + 1e-6 * (abs(um) + abs(ud))


def test_blend_vector_actions():
    uf = blend(np.array([0.0, 1.0])[:, None], np.array([[1.0, 100.0]] * 2), np.array([[0.0, -100.0]] * 2))
    np.testing.assert_allclose(uf, [[0.0, -100.0], [1.0, 100.0]])


def test_allocate_gives_the_machine_weight_only_while_intervening():
    vh, qh = np.array([-20.0, -10.5, -9.9, 1.0, np.nan]), np.array([-20.0, -9.0, -9.0, 2.0, -1.0])
    _, _, g = allocate(vh, qh, P, np.array([False, True, True, True, True]))
    assert g[0] == 0.0 and g[4] == 0.0  # not intervening; a NaN V_h never gets a weight
    # inside the hysteresis band (-10.5 < vh_activation) eq 10 still holds while intervening
    assert g[1] == pytest.approx(gamma(cai(-9.0, -10.5, P), caa(-10.5, P), P)) and g[1] >= P.gamma_min
    assert g[2] >= P.gamma_min and g[3] == pytest.approx(gamma(0.0, caa(1.0, P), P))
    assert np.all(allocate(vh, qh, P, False)[2] == 0.0)


def _trigger_run(vh: list[float], p: AuthorityParams = P) -> list[bool]:
    trigger = InterventionTrigger(p)
    return [trigger.update(v) for v in vh]


def test_trigger_enters_above_the_activation_and_leaves_below_the_release_threshold():
    act, m = P.vh_activation, P.vh_release_margin
    assert m > 0.0
    vh = [act - 0.01, act, act + 0.01, act - 0.01, act - m + 0.01, act - m, act - m - 0.01, act - 0.01, act + 0.01]
    assert _trigger_run(vh) == [False, False, True, True, True, True, False, False, True]


def test_trigger_holds_through_noise_around_the_threshold():
    rng = np.random.default_rng(3)
    noise = 0.4 * P.vh_release_margin
    vh = P.vh_activation + rng.uniform(-noise, noise, 500)
    vh[0] = P.vh_activation + 0.01  # enters on the first tick
    out = _trigger_run(list(vh))
    assert all(out)  # one intervention, no chatter
    without = _trigger_run(list(vh), AuthorityParams(vh_release_margin=0.0))
    assert sum(a != b for a, b in zip(without[1:], without[:-1])) > 50  # what the margin prevents


def test_trigger_forgets_on_reset_and_on_a_nonfinite_vh():
    trigger = InterventionTrigger(P)
    band = P.vh_activation - 0.5 * P.vh_release_margin
    assert trigger.update(P.vh_activation + 1.0) and trigger.update(band)
    for forget in (trigger.reset, lambda: trigger.update(math.nan)):
        assert trigger.update(P.vh_activation + 1.0)
        forget()
        assert not trigger.intervening and not trigger.update(band)  # needs V_h above the activation again


def test_params_validation_names_the_field():
    with pytest.raises(ValidationError, match="gamma_min"):
        AuthorityParams(gamma_min=1.5)
    with pytest.raises(ValidationError, match="vh_activation"):
        AuthorityParams(vh_activation=-20.0, c_caa=15.0)
    with pytest.raises(ValidationError, match="extra"):
        AuthorityParams(gama_min=0.1)
    for bad in (-0.1, 6.0):
        with pytest.raises(ValidationError, match="vh_release_margin"):
            AuthorityParams(vh_release_margin=bad)
    with pytest.raises(ValidationError, match="moving_off_mps .* must be >= standstill_mps"):
        AuthorityParams(standstill_mps=0.5, moving_off_mps=0.3)
    assert AuthorityParams(standstill_mps=0.4, moving_off_mps=0.4).moving_off_mps == 0.4  # equal: no hysteresis, allowed


# The loop calls the authority functions on scalars, training on arrays: both must give the same bits.
_EDGES = (0.0, -0.0, -P.vh_epsilon, -P.vh_epsilon / 2, P.vh_activation, -P.c_caa, -P.c_caa - 1 / P.alpha_caa,
          math.nan, math.inf, -math.inf, 1e-300, -1e300)


def _same_bits(a, b) -> bool:
    """Identical values, sign of zero included; any NaN equals any NaN (payloads carry no meaning)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    return bool(np.all(np.where(np.isnan(a) & np.isnan(b), True, (a == b) & (np.signbit(a) == np.signbit(b)))))


@given(st.lists(st.tuples(st.one_of(finite, st.sampled_from(_EDGES)), st.one_of(finite, st.sampled_from(_EDGES))),
                min_size=1, max_size=20))
def test_scalar_calls_give_the_bits_of_the_array_call(pairs):
    vh = np.array([p[0] for p in pairs])
    qh = np.array([p[1] for p in pairs])
    with np.errstate(invalid="ignore"):  # 0 * inf in the blend of the non-finite edges
        arrays = allocate(vh, qh, P, vh > P.vh_activation)
        u_f = blend(arrays[2], qh, vh)
        for k, (v, q) in enumerate(pairs):
            scalars = allocate(v, q, P, v > P.vh_activation)
            for s, a in zip(scalars, arrays):
                assert np.ndim(s) == 0 and _same_bits(np.float64(s), a[k])
            assert _same_bits(np.float64(blend(float(scalars[2]), q, v)), u_f[k])


def test_trigger_leaves_a_driver_whose_own_action_is_safe_alone():
    trigger = InterventionTrigger(P)
    vh = P.vh_activation + 1.0
    q_on, q_off = P.qh_driver_engage, P.qh_driver_engage - P.qh_driver_release
    assert not trigger.update(vh, q_on - 0.01)  # V_h above the trigger, but the driver's action is safe
    assert trigger.update(vh, q_on + 0.01)  # unsafe: the machine intervenes
    assert trigger.update(vh, q_off + 0.01)  # inside the hysteresis band: still intervening
    assert not trigger.update(vh, q_off - 0.01)  # safe again by the release margin: released


def test_gamma_falls_to_zero_not_gamma_min_once_released():
    trigger = InterventionTrigger(P)
    vh, q_unsafe = P.vh_activation + 2.0, P.qh_driver_engage + 1.0
    q_safe = P.qh_driver_engage - P.qh_driver_release - 0.5
    on = trigger.update(vh, q_unsafe)
    g_on = allocate(vh, q_unsafe, P, on, q_best=q_unsafe - 3.0)[2]
    off = trigger.update(vh, q_safe)
    g_off = allocate(vh, q_safe, P, off, q_best=q_unsafe - 3.0)[2]
    assert on and g_on >= P.gamma_min > 0.0
    assert not off and g_off == 0.0


def test_paper_trigger_without_the_driver_condition():
    trigger = InterventionTrigger(PAPER.model_copy(update={"qh_driver_engage": -math.inf}))
    assert trigger.update(-9.0, -100.0)  # V_h alone decides, however safe the driver's action


def test_activation_threshold_may_sit_exactly_at_minus_c_caa():
    AuthorityParams(vh_activation=-P.c_caa)
    with pytest.raises(ValidationError):
        AuthorityParams(vh_activation=math.nextafter(-P.c_caa, -math.inf))


@pytest.mark.parametrize("params", [
    P.model_copy(update={"cai_q_ref": -0.25, "vh_epsilon": 2.0**-10}),  # the margin exact in binary
    P,  # the shipped values: the switch lies between two adjacent floats of Q_best
])
def test_cai_switches_to_defined_exactly_beyond_a_margin_of_epsilon(params):
    """CAI = (Q_ref - Q_d) / (Q_ref - Q_best) is defined only where the best action's margin
    Q_ref - Q_best exceeds vh_epsilon (strictly); at (or below) vh_epsilon it is 0. Q_best is
    V_h without a grid minimum, or the given q_best."""
    best = params.cai_q_ref - params.vh_epsilon
    while params.cai_q_ref - best > params.vh_epsilon:  # the last float whose margin is not beyond epsilon
        best = math.nextafter(best, math.inf)
    while params.cai_q_ref - math.nextafter(best, -math.inf) <= params.vh_epsilon:
        best = math.nextafter(best, -math.inf)
    inside = math.nextafter(best, -math.inf)  # the next float down: the margin just beyond epsilon
    assert params.cai_q_ref - best <= params.vh_epsilon < params.cai_q_ref - inside
    if params is not P:
        assert params.cai_q_ref - best == params.vh_epsilon  # exactly at epsilon: not defined
    q_d = params.cai_q_ref - 0.5 * params.vh_epsilon  # half the margin kept: 0.5 where defined
    assert cai(q_d, best, params) == 0.0  # Q_best = V_h
    assert cai(q_d, inside, params) == pytest.approx(0.5)
    assert cai(q_d, 0.0, params, q_best=best) == 0.0  # Q_best from the grid, V_h irrelevant
    assert cai(q_d, 0.0, params, q_best=inside) == pytest.approx(0.5)
    assert cai(np.array([q_d, q_d]), np.array([best, inside]), params).tolist() == [0.0, pytest.approx(0.5)]


def test_float_maximum_and_minimum_pick_as_numpy_on_signed_zeros():
    from controller.authority import _Floats

    for a, b in ((0.0, -0.0), (-0.0, 0.0)):
        assert math.copysign(1.0, _Floats.maximum(a, b)) == math.copysign(1.0, float(np.maximum(a, b)))
        assert math.copysign(1.0, _Floats.minimum(a, b)) == math.copysign(1.0, float(np.minimum(a, b)))


# -- the reachability floor on gamma (the safety layer's part of eq 10) -------------------------

from controller.authority import reachability_floor  # noqa: E402

GRID = np.linspace(-0.2, 0.2, 41)
RIDGE_Q = 0.5 - 10.0 * np.abs(GRID)  # worst straight ahead, safe (<= -0.5) beyond |u| = 0.1


def _q_at(u: float) -> float:
    return float(np.interp(u, GRID, RIDGE_Q))


def test_floor_is_the_smallest_weight_whose_blend_is_safe():
    g = reachability_floor(0.2, 0.2, 0.0, GRID, RIDGE_Q, -0.5)
    u_f = float(blend(g, 0.2, 0.0))
    assert _q_at(u_f) <= -0.5 + 1e-9
    assert u_f == pytest.approx(0.1)  # the safe set's edge: no larger weight than needed
    assert _q_at(float(blend(g - 1e-6, 0.2, 0.0))) > -0.5


def test_floor_leaves_a_safe_blend_and_an_unsafe_policy_action_alone():
    assert reachability_floor(0.6, 0.2, 0.0, GRID, RIDGE_Q, -0.5) == 0.6  # blend at 0.12: safe already
    assert reachability_floor(0.3, 0.05, 0.0, GRID, RIDGE_Q, -0.5) == 0.3  # u_m itself is not safe
    assert reachability_floor(0.3, math.nan, 0.0, GRID, RIDGE_Q, -0.5, u_m_is_escape=True) == 0.3


def test_where_u_m_keeps_no_margin_the_blend_is_no_worse_than_u_m():
    """u_m = 0.05 (Q_h 0, above the level -0.5): eq 10's blend from u_d = 0 at 0.3 lies at 0.015
    (Q_h 0.35), worse than u_m, and Q_h falls to u_m's only at u_m: full weight. From u_d = 0.1
    (Q_h -0.5, better than u_m) the blend at 0.3 lies at 0.085 (Q_h -0.35): no worse, kept."""
    esc = {"u_m_is_escape": True}
    assert reachability_floor(0.3, 0.05, 0.0, GRID, RIDGE_Q, -0.5, **esc) == pytest.approx(1.0, abs=1e-12)
    assert reachability_floor(0.3, 0.05, 0.1, GRID, RIDGE_Q, -0.5, **esc) == 0.3
    # a flank between: u_m at 0.1 (Q_h -0.5) with the level at -0.8, u_d at 0.04 (Q_h 0.1): the
    # blend reaches Q_h -0.5 only at u_m
    assert reachability_floor(0.5, 0.1, 0.04, GRID, RIDGE_Q, -0.8, **esc) == pytest.approx(1.0, abs=1e-12)
    # mirrored, and crossed inside a segment: u_m -0.2 (Q_h -1.5) above the level -1.6, u_d -0.095
    # (Q_h -0.45): eq 10's blend at 0.5 lies at -0.1475 (Q_h -0.975); Q_h -1.5 is met only at u_m
    assert reachability_floor(0.5, -0.2, -0.095, GRID, RIDGE_Q, -1.6, **esc) == pytest.approx(1.0, abs=1e-12)


@given(st.floats(0.0, 1.0), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-1.5, 0.5), st.booleans())
def test_floor_keeps_the_level_wherever_u_m_does_and_an_escape_s_own_elsewhere(g0, u_m, u_d, level, escape):
    g = reachability_floor(g0, u_m, u_d, GRID, RIDGE_Q, level, u_m_is_escape=escape)
    assert g0 <= g <= 1.0
    if _q_at(u_m) <= level or escape:  # the level where u_m keeps it, else the escape's own Q_h
        target = max(level, _q_at(u_m))
        assert _q_at(float(blend(g, u_m, u_d))) <= target + 1e-9
        if _q_at(float(blend(g0, u_m, u_d))) <= target:
            assert g == g0
    else:
        assert g == g0


def test_with_the_filter_the_command_is_the_nearest_safe_angle():
    from controller.filter import FilterConfig, LeastRestrictiveFilter, safe_level

    cfg = FilterConfig()
    f = LeastRestrictiveFilter(cfg)
    level = safe_level(cfg, RIDGE_Q)
    u_d = 0.02  # unsafe, left of the ridge
    u_m = f.step(u_d, GRID, RIDGE_Q).u_m_rad
    g = reachability_floor(0.1, u_m, u_d, GRID, RIDGE_Q, level)
    assert float(blend(g, u_m, u_d)) == pytest.approx(u_m, abs=1e-9)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_floor_finds_the_crossing_inside_a_grid_segment_on_either_side(sign):
    """Level -0.45 lies between grid points (Q_h -0.4 at 0.09, -0.5 at 0.1): from the blend at
    0.09 toward u_m = 0.2 the level is crossed at 0.095, so the weight is 0.475 exactly; mirrored
    (the grid's points are then met in descending order)."""
    g = reachability_floor(0.45, sign * 0.2, 0.0, GRID, RIDGE_Q, -0.45)
    assert g == pytest.approx(0.475, abs=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_floor_from_an_unsafe_driver_across_the_ridge(sign):
    """The driver at -0.05 (Q_h 0, unsafe), u_m at 0.2: eq 10's blend at 0.3 lies at 0.025, still
    unsafe; the safe edge is 0.1, so the weight is 0.15 / 0.25 = 0.6. (A blend computed on the
    wrong side of u_d would land at -0.125, inside the safe set, and keep 0.3.)"""
    g = reachability_floor(0.3, sign * 0.2, sign * -0.05, GRID, RIDGE_Q, -0.5)
    assert g == pytest.approx(0.6, abs=1e-12)


def test_floor_passes_a_non_finite_weight_through():
    assert math.isnan(reachability_floor(math.nan, 0.2, 0.0, GRID, RIDGE_Q, -0.5))
    assert reachability_floor(0.3, 0.2, math.nan, GRID, RIDGE_Q, -0.5) == 0.3  # no driver angle: eq 10's weight


def test_floor_on_the_same_side_near_the_edge():
    """u_d just short of the safe edge (-0.095; edge -0.1) and u_m beyond it: eq 10's blend at 0.02
    is still unsafe, the smallest weight reaches the edge exactly: 0.005 / 0.105."""
    g = reachability_floor(0.02, -0.2, -0.095, GRID, RIDGE_Q, -0.5)
    assert g == pytest.approx(0.005 / 0.105, abs=1e-12)


def _smallest_safe_weight(g0: float, u_m: float, u_d: float, q: np.ndarray, level: float) -> float:
    """Brute force on a fine grid of weights: the reference the exact crossing must meet."""
    w = np.linspace(g0, 1.0, 200_001)
    safe = np.interp(u_d + w * (u_m - u_d), GRID, q) <= level
    return float(w[np.argmax(safe)]) if safe.any() else g0


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_floor_follows_a_curved_q_through_every_grid_point(sign):
    """A curved Q_h (a parabola: its slope changes at every grid point) crossed between grid
    points on either side: the floor equals the brute-force smallest safe weight."""
    q = 0.5 - 30.0 * GRID**2
    g = reachability_floor(0.1, sign * 0.2, 0.0, GRID, q, -0.5)
    assert g == pytest.approx(_smallest_safe_weight(0.1, sign * 0.2, 0.0, q, -0.5), abs=1e-5)
