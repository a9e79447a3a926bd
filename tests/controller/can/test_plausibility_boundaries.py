"""The cross-signal plausibility checks of the two reachability-v2 inputs (PERCEPTION_ObstacleMotion,
ESC_Friction) at their exact thresholds, and the monitor configuration's immutability.

Each bound is tried on it (accepted: the checks reject only beyond it) and one representable step
beyond it on each side that has one; "no obstacle" / "no estimate" carries no meaning and is never
rejected for its values.
"""

import math

import pytest
from pydantic import ValidationError

from controller.can import CanCodec, InputMonitor, MonitorConfig, RxFault
from controller.can.monitor import plausibility_checks
from tests.controller.can.test_monitor import Rig

CONFIG = MonitorConfig(max_obstacle_speed_mps=50.0, friction_mu_range=(0.25, 1.25))


def _motion(vx_mps: float, vy_mps: float, valid: int = 1) -> tuple[str, str] | None:
    # the checks are made per call, not once at import: they are closures over the configuration
    return plausibility_checks(CONFIG)["PERCEPTION_ObstacleMotion"]({"obstacle_vx_mps": vx_mps, "obstacle_vy_mps": vy_mps,
                                                "obstacle_valid": valid, "obstacle_id": 1})  # fmt: skip


def _friction(mu: float, valid: int = 1) -> tuple[str, str] | None:
    return plausibility_checks(CONFIG)["ESC_Friction"]({"friction_mu": mu, "friction_valid": valid})


def test_obstacle_speed_is_the_length_of_the_velocity_vector_and_its_limit_is_allowed():
    assert _motion(30.0, 40.0) is None  # |(30, 40)| = 50 exactly: on the limit
    assert _motion(-30.0, -40.0) is None
    assert _motion(50.0, 0.0) is None and _motion(0.0, -50.0) is None
    for vx, vy in [(30.0, math.nextafter(40.0, math.inf)), (math.nextafter(50.0, math.inf), 0.0),
                   (0.0, -math.nextafter(50.0, math.inf)), (36.0, 36.0)]:  # fmt: skip
        signal, reason = _motion(vx, vy)
        assert signal == "obstacle_vx_mps" and "exceeds 50" in reason, (vx, vy)
    # neither component alone exceeds the limit; their vector does (not their difference, not a sum of cubes)
    assert _motion(49.0, 49.0) is not None and _motion(-35.5, 35.5) is not None
    assert _motion(1.0, 1.0) is None  # a slow obstacle is plausible (not a length of 0 or 2)


def test_no_obstacle_carries_no_motion_to_check():
    assert _motion(59.0, 59.0, valid=0) is None
    assert _motion(59.0, 59.0, valid=1) is not None


def test_friction_range_ends_are_allowed_and_one_step_beyond_is_not():
    assert _friction(0.25) is None and _friction(1.25) is None and _friction(0.85) is None
    for mu in (math.nextafter(0.25, -math.inf), math.nextafter(1.25, math.inf), 0.0, 1.5):
        signal, reason = _friction(mu)
        assert signal == "friction_mu" and "outside [0.25, 1.25]" in reason, mu
    assert _friction(0.0, valid=0) is None and _friction(1.5, valid=0) is None  # no estimate: the nominal mu applies


def test_the_monitor_rejects_implausible_motion_and_friction_frames():
    rig = Rig(max_obstacle_speed_mps=20.0, friction_mu_range=(0.3, 1.2))
    assert rig.send("PERCEPTION_ObstacleMotion", obstacle_vx_mps=12.0, obstacle_vy_mps=16.0) is RxFault.NONE
    assert rig.send("PERCEPTION_ObstacleMotion", obstacle_vx_mps=12.0, obstacle_vy_mps=16.5, dt_s=0.05) is RxFault.PLAUSIBILITY
    assert "obstacle speed" in rig.monitor.status("PERCEPTION_ObstacleMotion").last_reject_detail
    assert rig.send("ESC_Friction", friction_mu=1.2) is RxFault.NONE
    assert rig.send("ESC_Friction", friction_mu=1.25, dt_s=0.1) is RxFault.PLAUSIBILITY
    assert rig.send("ESC_Friction", friction_mu=0.3, dt_s=0.1) is RxFault.NONE


def test_the_monitor_configuration_cannot_be_changed_under_a_running_monitor():
    monitor = InputMonitor(CanCodec(), MonitorConfig())
    with pytest.raises(ValidationError, match="frozen"):
        monitor.config.timeout_cycles = 1  # type: ignore[misc]
    assert monitor.config.timeout_cycles == 5


def test_rx_state_counts_accepted_rejected_frames_and_counter_errors_from_zero():
    """Named after _RxState and _accept: the mutation runner tries the tests named after a mutated
    function first, and these counts are otherwise checked only by the slow replay test."""
    rig = Rig()
    start = rig.monitor.status("INS_Pose")
    assert (start.accepted_count, start.rejected_count, start.counter_errors, start.valid) == (0, 0, 0, False)
    assert rig.send("INS_Pose", dt_s=0.01) is RxFault.NONE
    st = rig.monitor.status("INS_Pose")
    assert (st.accepted_count, st.rejected_count, st.counter_errors) == (1, 0, 0)
    repeat = (rig.vehicle._tx_counter["INS_Pose"] - 1) % 16  # the counter of the frame just sent
    assert rig.send("INS_Pose", counter=repeat, dt_s=0.01) is RxFault.COUNTER_REPEAT
    st = rig.monitor.status("INS_Pose")
    assert (st.accepted_count, st.rejected_count, st.counter_errors) == (1, 1, 1)
    assert rig.send("INS_Pose", dt_s=0.01) is RxFault.NONE
    st = rig.monitor.status("INS_Pose")
    assert (st.accepted_count, st.rejected_count, st.counter_errors) == (2, 1, 0)  # an accepted frame forgives one
