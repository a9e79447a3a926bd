"""InterventionTrigger at its exact thresholds (the documented hysteresis, controller/authority.py):
it starts when V_h > vh_activation while Q_h(x, u_d) > qh_driver_engage, and ends when V_h <
vh_activation - vh_release_margin or Q_h(x, u_d) <= qh_driver_engage - qh_driver_release;
no steering at a standstill: it ends below standstill_mps and starts only above moving_off_mps.
Each threshold is tried on it and one representable step to either side. The values are exact
in binary floating point, so "on the threshold" is exactly that."""

import math

from controller.authority import AuthorityParams, InterventionTrigger

P = AuthorityParams(vh_activation=-4.0, vh_release_margin=1.0, qh_driver_engage=-1.0, qh_driver_release=0.5)
Q_ENTER = -1.0  # qh_driver_engage
Q_LEAVE = -1.5  # qh_driver_engage - qh_driver_release
V_ENTER = -4.0
V_LEAVE = -5.0
UNSAFE_Q = 0.0  # the driver's action is unsafe (Q_h > Q_ENTER)
HIGH_V = -1.0  # well above the activation


def _up(step: float) -> float:
    return math.nextafter(step, math.inf)


def _down(step: float) -> float:
    return math.nextafter(step, -math.inf)


def _running() -> InterventionTrigger:
    t = InterventionTrigger(P)
    assert t.update(HIGH_V, UNSAFE_Q)
    return t


def test_it_starts_only_while_the_drivers_action_is_unsafe_by_more_than_the_engage_margin():
    assert not InterventionTrigger(P).update(HIGH_V, Q_ENTER)  # on it: the driver's action is safe enough
    assert not InterventionTrigger(P).update(HIGH_V, _down(Q_ENTER))
    assert InterventionTrigger(P).update(HIGH_V, _up(Q_ENTER))


def test_it_starts_only_above_the_activation():
    assert not InterventionTrigger(P).update(V_ENTER, UNSAFE_Q)  # on it: not above
    assert InterventionTrigger(P).update(_up(V_ENTER), UNSAFE_Q)


def test_it_is_released_when_the_drivers_action_is_safe_by_the_release_margin():
    t = _running()
    assert t.update(HIGH_V, _up(Q_LEAVE)) and t.update(HIGH_V, Q_ENTER)  # inside the hysteresis band: held
    assert not t.update(HIGH_V, Q_LEAVE)  # on it: released
    t = _running()
    assert not t.update(HIGH_V, _down(Q_LEAVE))


def test_it_holds_down_to_the_release_level_of_v_h():
    t = _running()
    assert t.update(V_LEAVE, UNSAFE_Q)  # on it: not below, held
    assert t.update(_down(V_ENTER), UNSAFE_Q)
    assert not t.update(_down(V_LEAVE), UNSAFE_Q)


def test_once_released_it_needs_both_conditions_again():
    t = _running()
    assert not t.update(HIGH_V, Q_LEAVE)
    assert not t.update(HIGH_V, Q_ENTER)  # back in the hysteresis band, but not unsafe enough to start
    assert t.update(HIGH_V, _up(Q_ENTER))


def test_a_certified_clear_held_path_keeps_it_from_starting():
    assert not InterventionTrigger(P).update(HIGH_V, UNSAFE_Q, path_clear=True)
    t = InterventionTrigger(P)
    assert not t.update(HIGH_V, UNSAFE_Q, path_clear=True)
    assert t.update(HIGH_V, UNSAFE_Q, path_clear=False)  # the next tick's path is not clear: it starts


def test_while_running_a_clear_held_path_ends_it():
    # the loop passes path_clear while intervening only with a release margin (HeldPathConfig)
    t = _running()
    assert t.update(HIGH_V, UNSAFE_Q, path_clear=False)
    assert not t.update(HIGH_V, UNSAFE_Q, path_clear=True)


def test_it_ends_at_a_standstill_and_starts_only_once_moving_off():
    stopped, moving = P.standstill_mps, P.moving_off_mps
    t = _running()
    assert t.update(HIGH_V, UNSAFE_Q, vx_mps=stopped)  # on it: not below, held
    assert not t.update(HIGH_V, UNSAFE_Q, vx_mps=_down(stopped))  # standing: released though V_h and Q_h say unsafe
    assert not t.update(HIGH_V, UNSAFE_Q, vx_mps=moving)  # on it: not above, no start
    assert t.update(HIGH_V, UNSAFE_Q, vx_mps=_up(moving))  # moving off: the other conditions decide afresh


def test_reversing_counts_as_standing_and_an_unknown_speed_starts_nothing():
    t = _running()
    assert not t.update(HIGH_V, UNSAFE_Q, vx_mps=-1.0)
    assert not InterventionTrigger(P).update(HIGH_V, UNSAFE_Q, vx_mps=-1.0)
    assert not InterventionTrigger(P).update(HIGH_V, UNSAFE_Q, vx_mps=math.nan)
    t = _running()
    assert t.update(HIGH_V, UNSAFE_Q, vx_mps=math.nan)  # a NaN speed ends nothing either: the monitor faults it
