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

