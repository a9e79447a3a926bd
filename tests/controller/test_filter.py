"""The least-restrictive reachability filter on hand-made Q_h profiles over the steering grid."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.filter import LEFT, RIGHT, FilterConfig, LeastRestrictiveFilter

B = 0.2
G = np.linspace(-B, B, 41)
CFG = FilterConfig(q_margin=-0.3, q_slack=0.3, side_switch_q=0.3)


def ridge(centre: float = 0.0, depth_left: float = -1.0, depth_right: float = -1.0, width: float = 0.05) -> np.ndarray:
    """Q_h with its worst angle at `centre` (aimed at the obstacle), falling off linearly to each side."""
    d = np.clip(np.abs(G - centre) / width, 0.0, 1.0)
    return np.where(G >= centre, 0.5 + (depth_left - 0.5) * d, 0.5 + (depth_right - 0.5) * d)


def test_a_safe_driver_is_left_alone():
    f = LeastRestrictiveFilter(CFG)
    r = f.step(0.15, G, ridge())
    assert r.u_m_rad == 0.15 and r.safe


def test_nearest_safe_angle_on_the_drivers_side():
    f = LeastRestrictiveFilter(CFG)
    q = ridge()
    r = f.step(0.01, G, q)  # steering slightly left, into the unsafe ridge
    assert r.side == LEFT and r.safe
    # threshold min(-0.3, best + 0.3) = -0.7: the linear flank crosses it at 0.05 * 1.2 / 1.5 = 0.04
    assert r.u_m_rad == pytest.approx(0.04, abs=1e-9)
    r = LeastRestrictiveFilter(CFG).step(-0.01, G, q)
    assert r.side == RIGHT and r.u_m_rad == pytest.approx(-0.04, abs=1e-9)


def test_before_the_driver_has_chosen_the_side_with_more_room():
    f = LeastRestrictiveFilter(CFG)
    r = f.step(0.0, G, ridge(depth_left=-0.8, depth_right=-1.2))
    assert r.side == RIGHT


def test_side_is_held_without_cause():
    f = LeastRestrictiveFilter(CFG)
    f.step(-0.01, G, ridge())  # picks the right
    # the driver now steers a little to the left, both sides still have safe angles: no flip
    for u_d in (0.0, 0.01, 0.02, 0.03):
        r = f.step(u_d, G, ridge())
        assert r.side == RIGHT and r.u_m_rad < 0.0
    # the right side keeps a (worse) escape within side_switch_q of the threshold: still held
    r = f.step(0.02, G, ridge(depth_right=-0.45))
    assert r.side == RIGHT
    # the right side is lost altogether, the left is clearly better: now it switches
    r = f.step(0.02, G, ridge(depth_right=0.6, depth_left=-1.0))
    assert r.side == LEFT


def test_no_safe_angle_steers_to_the_envelope_edge_of_the_held_side():
    f = LeastRestrictiveFilter(CFG)
    f.step(-0.01, G, ridge())
    flat_unsafe = np.full_like(G, 0.4)
    flat_unsafe[5] = 0.35  # a jagged minimum on the other side: below the network's error, ignored
    r = f.step(0.0, G, flat_unsafe + 0.1 * (G > 0.1))
    assert not r.safe and r.side == RIGHT and r.u_m_rad == -B


def test_inside_the_cars_the_held_side_is_kept_however_the_other_side_reads():
    f = LeastRestrictiveFilter(CFG)
    f.step(-0.01, G, ridge())  # the right
    unsafe = np.where(G > 0.0, 0.1, 0.9)  # no margin anywhere; the left reads far better than the right
    r = f.step(0.02, G, unsafe)
    assert not r.safe and r.side == RIGHT and r.u_m_rad == -B
    assert LeastRestrictiveFilter(CFG).step(0.02, G, unsafe).side == LEFT  # nothing held: the better side


def test_reset_forgets_the_side():
    f = LeastRestrictiveFilter(CFG)
    f.step(-0.01, G, ridge())
    f.reset()
    assert f.step(0.01, G, ridge()).side == LEFT


@given(st.floats(-0.25, 0.25), st.floats(-0.03, 0.03), st.floats(-1.5, -0.5), st.floats(-1.5, -0.5))
def test_action_inside_the_envelope(u_d, centre, dl, dr):
    r = LeastRestrictiveFilter(CFG).step(u_d, G, ridge(centre, dl, dr))
    assert -B - 1e-12 <= r.u_m_rad <= B + 1e-12


def test_action_moves_smoothly_with_the_state():
    """Q_h interpolated between grid points: a ridge that widens a little moves the pick a little
    (it does not jump from grid point to grid point, 0.01 rad apart here)."""
    f = LeastRestrictiveFilter(CFG)
    picks = [f.step(0.005, G, ridge(width=w)).u_m_rad for w in np.linspace(0.05, 0.06, 21)]
    steps = np.abs(np.diff(picks))
    assert np.all(steps < 0.002) and picks[-1] > picks[0]



# -- the argmin action source with the filter's side memory ----------------------------------------


def v_profile(centre: float = 0.0, slope_left: float = 5.0, slope_right: float = 5.0, top: float = 0.5) -> np.ndarray:
    """Q_h worst at `centre`, falling linearly to each end of the grid: each side's best is its edge."""
    return np.where(G >= centre, top - slope_left * (G - centre), top - slope_right * (centre - G))


def test_argmin_starts_on_the_better_side_and_keeps_it_where_no_angle_keeps_a_margin():
    f = LeastRestrictiveFilter(CFG)
    r = f.argmin(0.0, G, v_profile(slope_left=6.0))  # left edge -0.7, right edge -0.5
    assert (r.side, r.u_m_rad, r.safe) == (LEFT, B, True)
    # inside the learned CARS (every angle above the margin -0.3): the right is better by 0.15, the
    # plain argmin would jump there; the held side stays
    r = f.argmin(0.0, G, v_profile(slope_left=1.0, slope_right=1.75))  # left 0.3, right 0.15
    assert (r.side, r.u_m_rad, r.safe) == (LEFT, B, False)
    f.reset()
    assert f.argmin(0.0, G, v_profile(slope_left=1.0, slope_right=1.75)).side == RIGHT  # nothing held


def test_argmin_changes_side_only_for_a_clear_gain_where_angles_keep_a_margin():
    f = LeastRestrictiveFilter(CFG)
    f.argmin(0.0, G, v_profile(slope_left=6.0))
    r = f.argmin(0.0, G, v_profile(slope_left=5.0, slope_right=6.0))  # right better by 0.2 < 0.3
    assert r.side == LEFT and r.u_m_rad == B
    r = f.argmin(0.0, G, v_profile(slope_left=5.0, slope_right=8.0))  # right better by 0.6
    assert r.side == RIGHT and r.u_m_rad == -B


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_argmin_follows_a_driver_beyond_the_edge_only_where_the_edge_is_the_best(sign):
    edge_best = v_profile(slope_left=6.0) if sign > 0 else v_profile(slope_right=6.0)
    f = LeastRestrictiveFilter(CFG)
    assert f.argmin(sign * 0.1, G, edge_best).u_m_rad == sign * B  # short of the edge: the edge
    assert f.argmin(sign * 0.35, G, edge_best).u_m_rad == sign * 0.35  # beyond the bound: his own angle
    assert f.argmin(-sign * 0.35, G, edge_best).u_m_rad == sign * B  # beyond the other bound: the held side's
    # each side's best at +-0.1, inside the bound (the sign's side deeper by 0.05): Q_h decides there
    inner = 0.5 - 10.0 * np.minimum(np.abs(G), 0.1) + 5.0 * np.maximum(np.abs(G) - 0.1, 0.0) - 0.05 * (sign * G > 0)
    f = LeastRestrictiveFilter(CFG)
    assert f.argmin(sign * 0.15, G, inner).u_m_rad == pytest.approx(sign * 0.1)
    assert f.argmin(sign * 0.35, G, inner).u_m_rad == pytest.approx(sign * 0.1)


def test_argmin_takes_the_drivers_side_where_its_own_was_provisional_or_only_nudged():
    """Traced on held-out seed 26, case 174 (CAI 0.7, reachability v3): the machine started on the right
    while the driver still cruised, held it at its minimum weight while he steered left with Q_h within
    0.03 of the best, and once CAI fell to 0 reversed the car into the obstacle that he alone avoided.
    While its weight is at the floor (nudged_only) his side is the machine's wherever its best is within
    side_switch_q of the best and some angle keeps the safe level; once it has steered with more weight,
    the side it committed the car to is held as before."""
    f = LeastRestrictiveFilter(CFG)
    assert f.argmin(0.0, G, v_profile(slope_right=6.0)).side == RIGHT  # he has no side yet: provisional
    r = f.argmin(0.05, G, v_profile(slope_right=6.0))  # his first choice, 0.2 worse than the best: his
    assert (r.side, r.u_m_rad) == (LEFT, B)
    assert f.argmin(-0.05, G, v_profile(slope_right=6.0)).side == LEFT  # then the side is held
    f = LeastRestrictiveFilter(CFG)
    f.argmin(0.0, G, v_profile(slope_right=6.0))
    for _ in range(CFG.provisional_ticks):  # the machine's reaction time passes without his choice
        assert f.argmin(0.0, G, v_profile(slope_right=6.0)).side == RIGHT
    assert f.argmin(0.05, G, v_profile(slope_right=6.0)).side == RIGHT  # too late: its side has turned the car
    f = LeastRestrictiveFilter(CFG)
    assert f.argmin(-0.05, G, v_profile(slope_right=6.0)).side == RIGHT  # taken with his choice: committed
    # he changes to the left, his side 0.2 worse: his side only while the machine has only nudged
    assert f.argmin(0.05, G, v_profile(slope_right=6.0)).side == RIGHT
    r = f.argmin(0.05, G, v_profile(slope_right=6.0), nudged_only=True)
    assert (r.side, r.u_m_rad) == (LEFT, B)
    f = LeastRestrictiveFilter(CFG)  # his side 0.6 worse: the better side
    assert f.argmin(0.05, G, v_profile(slope_right=8.0), nudged_only=True).side == RIGHT
    # seed 24, case 404: where Q_h is flat its ridge wanders (here to -0.05 rad); a driver at -0.02 rad steers
    # right, with the machine, though he is left of the ridge: no choice of his, the side stays
    f = LeastRestrictiveFilter(CFG)
    assert f.argmin(0.0, G, v_profile(slope_right=6.0)).side == RIGHT
    assert f.argmin(-0.02, G, v_profile(centre=-0.05, slope_left=4.0, slope_right=6.0), nudged_only=True).side == RIGHT
    # his noise is no choice: 0.02 rad beyond the ridge and 0 is within three times the driver model's 0.01 rad
    assert f.argmin(0.02, G, v_profile(centre=-0.05, slope_left=4.0, slope_right=6.0), nudged_only=True).side == RIGHT
    assert f.argmin(0.04, G, v_profile(centre=-0.05, slope_left=4.0, slope_right=6.0), nudged_only=True).side == LEFT
    f = LeastRestrictiveFilter(CFG)  # no angle keeps the margin (inside the learned CARS): the held side
    f.argmin(-0.05, G, v_profile(slope_left=1.0, slope_right=1.5))
    r = f.argmin(0.05, G, v_profile(slope_left=1.5, slope_right=1.0), nudged_only=True)
    assert (r.side, r.safe) == (RIGHT, False)


def test_argmin_takes_a_fresh_side_from_the_path_model_where_q_h_ties():
    """Traced on unseen seed 24, case 425 (CAI 0.3, reachability v3 with its margin): passing the obstacle
    on the right at 7.7 m/s under the driver's full braking, the intervention restarted where Q_h over
    the angle spread by 0.026, lowest at the left end; the machine steered left, into the obstacle, while
    the driver steered right. Within side_tie_q the sides are the path model's (tie_side); beyond it, or
    once a side is held, Q_h decides as before."""
    tie = CFG.side_tie_q
    flat = v_profile(centre=-B, slope_left=0.5 * tie / (2 * B), slope_right=0.0)  # lowest at +B, by less than the tie
    assert LeastRestrictiveFilter(CFG).argmin(0.0, G, flat).side == LEFT  # no path verdict: Q_h's
    assert LeastRestrictiveFilter(CFG).argmin(0.0, G, flat, tie_side=RIGHT).side == RIGHT
    steep = v_profile(centre=-B, slope_left=2.0 * tie / (2 * B), slope_right=0.0)  # the left end better by 2 ties
    assert LeastRestrictiveFilter(CFG).argmin(0.0, G, steep, tie_side=RIGHT).side == LEFT
    f = LeastRestrictiveFilter(CFG)
    assert f.argmin(0.0, G, flat, tie_side=RIGHT).side == RIGHT
    assert f.argmin(0.0, G, flat, tie_side=LEFT).side == RIGHT  # held: the tie picks only a fresh side
    centred = v_profile(slope_left=4.0, slope_right=4.0 + 0.5 * tie / B)  # a centred obstacle, the right better
    assert LeastRestrictiveFilter(CFG).argmin(0.0, G, centred).side == RIGHT
    assert LeastRestrictiveFilter(CFG).argmin(0.0, G, centred, tie_side=LEFT).side == LEFT


def test_argmin_with_the_ridge_at_the_grid_end_keeps_the_best_not_a_driver_further_from_it():
    """Traced on held-out seed 14, case 342 (a rule that followed any driver further from the ridge): with
    Q_h worst at the left end every angle is on the right of the ridge, the best next to it; a driver
    straight ahead is not 'further out' in any physical sense, and the machine keeps the best."""
    q = np.interp(G, [-B, G[-2], B], [-0.2, -1.0, 0.5])  # worst at +B, best next to it, rising to -B
    r = LeastRestrictiveFilter(CFG).argmin(0.0, G, q)
    assert r.side == RIGHT and r.u_m_rad == pytest.approx(G[-2])


@given(st.lists(st.floats(-2.0, 1.0), min_size=41, max_size=41), st.floats(-0.4, 0.4))
def test_argmin_is_a_best_angle_of_its_side_or_the_drivers_further_out(qs, u_d):
    q = np.array(qs)
    f = LeastRestrictiveFilter(CFG)
    r = f.argmin(u_d, G, q)
    ridge_u = G[int(np.argmax(q))]
    side = (G >= ridge_u) if r.side == LEFT else (G <= ridge_u)
    best = float(q[side].min())
    if r.u_m_rad == u_d and not np.any(np.isclose(G[side][q[side] == best], u_d)):
        assert abs(u_d) > B and q[0 if r.side == RIGHT else -1] == best  # beyond the bound, at the best edge's side
        assert u_d * r.side > 0
    else:
        assert float(np.interp(r.u_m_rad, G, q)) == best
    assert best <= float(q.min()) + CFG.side_switch_q or r.side == 0  # fresh: the better side
