"""The 100 Hz loop on python-can's virtual bus: the computation against an independent
reference, every input rule, faults, the envelope, own IDs only, fixed-rate timing."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.can import e2e
from controller.config import parse_config
from controller.geometry import VH_FEATURES
from controller.loop import Controller, REQUIRED_INPUTS
from controller.models import load_models
from controller.safety import FaultFlags, Mode
from tests.controller import onnx_models as om
from tests.controller.vehicle import FakeClock, Rig, Vehicle

RECOVERY = 5
MAX_STEP = 0.8 * 0.01  # default max_rate_radps x period


def deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def config(**over: Any):
    base = {"bus": {"interface": "virtual", "channel": "unused"}, "safety": {"modes": {"recovery_ticks": RECOVERY}},
            "authority": {**om.PAPER_AUTHORITY, "reachability_floor": False},  # eqs 8-11 as the paper; the floor: below
            "models": {"action_source": "policy"}}  # the fixtures' policy network (the default is the argmin)
    return parse_config(deep_merge(base, over))


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return load_models(om.write_default_models(tmp_path_factory.mktemp("models")), require_policy=True)


@pytest.fixture()
def rig(models):
    r = Rig(models, config())
    yield r
    r.close()


def make_rig(nets, **over) -> Rig:
    return Rig(nets, config(**over))


# -- an independent reference of eqs 8-11 with the analytic fixture networks ----------------


def _sig(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def reference(values: dict[str, dict[str, float]], p) -> dict[str, float]:
    pose, mot, drv = values["INS_Pose"], values["INS_Motion"], values["DRIVER_Input"]
    c, shp = values["PERCEPTION_ObstacleCentre"], values["PERCEPTION_ObstacleShape"]
    dx, dy, psi = pose["x_m"] - c["obstacle_x_m"], pose["y_m"] - c["obstacle_y_m"], shp["obstacle_yaw_rad"]
    s = np.array([math.cos(psi) * dx + math.sin(psi) * dy, -math.sin(psi) * dx + math.cos(psi) * dy,
                  mot["yaw_rad"] - psi, mot["vx_mps"], mot["vy_mps"], mot["yaw_rate_radps"],
                  shp["obstacle_a_m"], shp["obstacle_b_m"]])
    vh = float(s @ om.W_VH + om.C_VH)
    d_opt = float(s @ om.W_OPT)
    qh = vh + om.K_DELTA * (drv["delta_d_rad"] - d_opt) ** 2
    caa = 1.0 / (1.0 + p.alpha_caa * max(vh + p.c_caa, 0.0))
    # eq 9 with Q_best the minimum of Q_h over the loop's steering grid (authority.cai), the envelope's bound
    bound = min(0.5, 8.0 * (2.8 / max(abs(mot["vx_mps"]), 2.0) ** 2 + 0.0035))
    grid = np.linspace(-bound, bound, 41)
    q_best = vh + om.K_DELTA * float(np.min((grid - d_opt) ** 2))
    cai = min(max(qh / q_best, 0.0), 1.0) if q_best < -p.vh_epsilon else 0.0
    gamma = max(p.gamma_min, (1 - _sig(p.k_cai1 * (cai - p.k_cai2))) * (1 - _sig(p.k_caa1 * (caa - p.k_caa2))))
    if vh <= p.vh_activation:
        gamma = 0.0
    u_m_policy = float(s[1] * om.W_POL[1] + om.C_POL)  # the fixture policy reads only y_rel
    return {"vh": vh, "qh": qh, "caa": caa, "cai": cai, "gamma": gamma, "d_opt": d_opt, "u_m_policy": u_m_policy,
            "s": s}


def test_reaches_active_and_matches_the_reference(models) -> None:
    rig = make_rig(models)  # the paper's eq 10 alone (config: no floor)
    try:
        _matches_the_reference(rig)
    finally:
        rig.close()


def test_the_floor_raises_gamma_until_the_blend_is_safe(models) -> None:
    from controller.authority import reachability_floor
    from controller.filter import FilterConfig, safe_level

    rig = make_rig(models, authority={"reachability_floor": True})
    try:
        rig.vehicle.values["DRIVER_Input"]["delta_d_rad"] = 0.08
        out = rig.run(RECOVERY + 40)[-1]
        ref = reference(rig.vehicle.values, rig.ctl.config.authority)
        bound = min(0.5, 8.0 * (2.8 / max(abs(rig.vehicle.values["INS_Motion"]["vx_mps"]), 2.0) ** 2 + 0.0035))
        grid = np.linspace(-bound, bound, 41)
        q = ref["vh"] + om.K_DELTA * (grid - ref["d_opt"]) ** 2
        level = safe_level(FilterConfig(), q)
        u_f = out.gamma * out.u_m_rad + (1 - out.gamma) * 0.08
        assert ref["gamma"] < 0.2 < out.gamma  # this driver angle needs more than eq 10 gives
        assert out.active and out.gamma >= ref["gamma"] - 2e-5
        assert float(np.interp(u_f, grid, q)) <= level + 1e-4 or float(np.interp(out.u_m_rad, grid, q)) > level
        assert out.gamma == pytest.approx(reachability_floor(ref["gamma"], out.u_m_rad, 0.08, grid, q, level), abs=1e-3)
    finally:
        rig.close()


def _matches_the_reference(rig: Rig) -> None:
    rig.vehicle.values["DRIVER_Input"]["delta_d_rad"] = 0.08
    outs = rig.run(RECOVERY + 40)
    ref = reference(rig.vehicle.values, rig.ctl.config.authority)
    first_active = next(i for i, o in enumerate(outs) if o.mode is Mode.ACTIVE)
    assert first_active == RECOVERY - 1  # the RECOVERY-th healthy tick
    assert all(o.mode is Mode.OFF and not o.active for o in outs[:first_active])
    out = outs[-1]
    assert out.mode is Mode.ACTIVE and out.active and out.faults == FaultFlags.NONE
    for key in ("vh", "caa", "cai", "gamma"):
        assert getattr(out, key) == pytest.approx(ref[key], abs=2e-5), key
    assert out.qh_driver == pytest.approx(ref["qh"], abs=2e-5)
    assert out.u_m_rad == pytest.approx(ref["u_m_policy"], abs=1e-6)
    u_f = ref["gamma"] * ref["u_m_policy"] + (1 - ref["gamma"]) * 0.08
    assert out.target_angle_rad == pytest.approx(u_f, abs=2e-5)
    assert out.command_angle_rad == pytest.approx(out.target_angle_rad, abs=0.5e-4)  # converged, on the wire's 1e-4 grid
    # ... and on the bus, through the DBC scaling.
    cmd = rig.decoded("REACHSTEER_Command")[-1]
    assert cmd["cmd_active"] == 1 and cmd["delta_f_cmd_rad"] == pytest.approx(u_f, abs=1e-4)
    assert cmd["gamma"] == pytest.approx(ref["gamma"], abs=1e-3)
    auth = rig.decoded("REACHSTEER_Authority")[-1]
    assert auth["v_h"] == pytest.approx(ref["vh"], abs=0.01) and auth["q_h_driver"] == pytest.approx(ref["qh"], abs=0.01)
    assert auth["caa"] == pytest.approx(ref["caa"], abs=1e-3) and auth["cai"] == pytest.approx(ref["cai"], abs=1e-3)
    status = rig.decoded("REACHSTEER_Status")[-1]
    assert status["mode"] == int(Mode.ACTIVE) and status["fault_bits"] == 0 and status["overrun_count"] == 0


def test_command_starts_from_the_measured_angle_and_respects_the_rate(rig: Rig) -> None:
    rig.vehicle.values["SBW_Feedback"]["delta_f_actual_rad"] = -0.05
    rig.vehicle.values["DRIVER_Input"]["delta_d_rad"] = 0.1
    outs = rig.run(RECOVERY + 30)
    active = [o for o in outs if o.active]
    assert abs(active[0].command_angle_rad - -0.05) <= MAX_STEP + 1e-12
    steps = np.diff([o.command_angle_rad for o in active])
    assert np.all(np.abs(steps) <= MAX_STEP + 1e-12) and steps.max() > MAX_STEP * 0.99
    inactive = [o for o in outs if not o.active]
    assert all(o.command_angle_rad == -0.05 for o in inactive)  # inactive frames carry the measured angle


def test_inactive_frames_carry_the_measured_angle_only_while_it_is_fresh(rig: Rig) -> None:
    """docs/safety.md: an inactive frame carries the measured angle while the steer-by-wire
    feedback is valid, 0.0 otherwise (never the last angle of a timed-out feedback)."""
    rig.vehicle.values["SBW_Feedback"]["delta_f_actual_rad"] = 0.05
    rig.run(RECOVERY + 3)
    rig.vehicle.silent = {"SBW_Feedback"}
    outs = rig.run(10)
    cmds = rig.decoded("REACHSTEER_Command")[-10:]
    stale = [(o.faults, c) for o, c in zip(outs, cmds) if not c["cmd_active"]]
    assert stale and all(o & FaultFlags.INPUT_TIMEOUT for o, _ in stale)
    assert all(c["delta_f_cmd_rad"] == 0.0 for _, c in stale), stale
    rig.ctl.stop()  # the final frame too
    assert rig.decoded("REACHSTEER_Command", rig.collect())[0]["delta_f_cmd_rad"] == 0.0
    rig.vehicle.silent = set()
    rig.run(4)  # fresh again (recovery frames), still recovering from the fault: inactive
    last = rig.decoded("REACHSTEER_Command")[-1]
    assert last["cmd_active"] == 0 and last["delta_f_cmd_rad"] == pytest.approx(0.05, abs=1e-12)


@pytest.mark.parametrize("driver", ["beyond", "against", "inside"])
@pytest.mark.parametrize("vx_mps", [8.3, 11.0, 12.5, 15.0, 23.7])
def test_the_command_on_the_wire_never_exceeds_the_bound_nor_the_rate(models, vx_mps: float, driver: str) -> None:
    """Checked on the raw integer the frame carries: a command riding the bound must not be
    rounded outward by the encoder (12.5 m/s: bound 0.17136 rad, 1713.6 LSB), nor a rate step
    rounded to one LSB over 0.008 rad (80 LSB). The bound is the machine-share envelope
    (docs/shared_control.md, Envelope), one-sided: the lateral bound widened on the driver's side
    only, to his angle capped at max_angle (driver at +0.6 rad: max_angle on the + side; at -0.6 rad
    against the machine's +0.6: the + side stays at the lateral bound; 5 mrad inside the lateral
    bound: not widened, the machine's share takes the command to the lateral bound itself)."""
    r = make_rig(models)
    try:
        lateral = r.ctl.safety.envelope.angle_bound_rad(vx_mps)
        driver_rad = {"beyond": 0.6, "against": -0.6, "inside": lateral - 0.005}[driver]
        r.vehicle.values["INS_Motion"]["vx_mps"] = vx_mps
        r.vehicle.values["DRIVER_Input"]["delta_d_rad"] = driver_rad
        r.vehicle.values["SBW_Feedback"]["delta_f_actual_rad"] = -0.0123
        r.ctl.inference.policy = lambda *a: 0.6  # any network output: the gate must hold whatever it is
        r.run(RECOVERY + 70)
        env = r.ctl.safety.envelope
        hi = max(lateral, min(driver_rad, env.limits.max_angle_rad))
        lo = min(-lateral, max(driver_rad, -env.limits.max_angle_rad))
        assert env.command_interval_rad(vx_mps, driver_rad) == (lo, hi)
        q = r.reader.spec("REACHSTEER_Command").signals["delta_f_cmd_rad"].scale
        frames = [r.reader.unpack(m).raw for m in r.sent if m.arbitration_id == 0xA0]
        active = [f["delta_f_cmd_rad"] for f in frames if f["cmd_active"]]
        assert len(active) > 60 and max(active) * q <= hi and min(active) * q >= lo
        if driver != "against":  # against him the blended target (gamma < 1) need not reach the bound
            assert max(active) == math.floor(hi / q + 1e-9)  # rides the + side's bound, and gets there
        assert abs(active[0] - round(-0.0123 / q)) <= 80  # from the measured angle
        assert max(abs(b - a) for a, b in zip(active, active[1:])) <= 80
    finally:
        r.close()


def test_the_wire_gate_rejects_a_command_the_encoder_would_round_past_the_bound(models) -> None:
    """With the shaper's grid taken away (as a bug would), 0.17136 rad at 12.5 m/s encodes to
    1714 LSB, over the 1713 the bound allows: the wire gate sends an inactive frame instead,
    ENVELOPE_REJECT, FAULT, in the same tick and on the status frame."""
    from controller.safety import CommandShaper

    r = make_rig(models)
    try:
        r.vehicle.values["INS_Motion"]["vx_mps"] = 12.5
        # the driver inside the lateral bound (0.16 < 0.17136 rad): no widening, the machine rides the bound
        r.vehicle.values["DRIVER_Input"]["delta_d_rad"] = 0.16
        r.ctl.inference.policy = lambda *a: 0.6
        r.ctl.safety._shaper = CommandShaper(r.ctl.safety.envelope)  # no grid
        outs = r.run(RECOVERY + 30)
        rejected = [i for i, o in enumerate(outs) if o.faults & FaultFlags.ENVELOPE_REJECT]
        assert rejected, "the encoder's outward rounding went unnoticed"
        i = rejected[0]
        assert outs[i].mode is Mode.FAULT and not outs[i].active and outs[i].gamma == 0.0
        cmds, statuses = r.decoded("REACHSTEER_Command"), r.decoded("REACHSTEER_Status")
        assert cmds[i]["cmd_active"] == 0 and statuses[i]["mode"] == int(Mode.FAULT)
        assert statuses[i]["fault_bits"] & int(FaultFlags.ENVELOPE_REJECT)
        q = r.reader.spec("REACHSTEER_Command").signals["delta_f_cmd_rad"].scale
        bound = r.ctl.safety.envelope.angle_bound_rad(12.5)
        assert all(abs(r.reader.unpack(m).raw["delta_f_cmd_rad"]) * q <= bound
                   for m in r.sent if m.arbitration_id == 0xA0 and r.reader.unpack(m).raw["cmd_active"])
    finally:
        r.close()


def test_one_spoofed_speed_frame_never_moves_the_envelope(models) -> None:
    """The fuzz finding of issue 13: an E2E-valid INS_Motion claiming 2.0 m/s, with the right next
    alive counter, while the car runs at 12.7 m/s and the command rides the bound there. The
    monitor rejects it (PLAUSIBILITY: no car changes speed by 10.7 m/s in 10 ms), so no active
    command on the wire leaves the true-speed bound (the driver inside it: nothing widens it)."""
    from controller.can import RxFault

    r = make_rig(models)
    try:
        r.vehicle.values["INS_Motion"]["vx_mps"] = 12.7
        # the driver 5 mrad inside the lateral bound: no widening to his angle, the machine rides the bound
        r.vehicle.values["DRIVER_Input"]["delta_d_rad"] = -(r.ctl.safety.envelope.angle_bound_rad(12.7) - 0.005)
        r.ctl.inference.policy = lambda *a: -0.6
        r.run(RECOVERY + 40)  # on the bound by now
        results = []
        for spoofs in range(6):
            spoof = dict(r.vehicle.values["INS_Motion"], vx_mps=2.0)
            real = r.vehicle.codec._tx_counter["INS_Motion"]  # the counter of this tick's real frame
            msg = r.vehicle.codec.encode("INS_Motion", spoof, counter=e2e.next_counter(real))  # good CRC
            r.tick(extra=[msg])  # right after the real frame: the last word before the tick
            results.append(r.ctl.monitor.status("INS_Motion").last_reject)
            r.run(10)
        assert results == [RxFault.PLAUSIBILITY] * 6
        q = r.reader.spec("REACHSTEER_Command").signals["delta_f_cmd_rad"].scale
        bound = r.ctl.safety.envelope.angle_bound_rad(12.7)
        raws = [r.reader.unpack(m).raw for m in r.sent if m.arbitration_id == 0xA0]
        active = [abs(f["delta_f_cmd_rad"]) * q for f in raws if f["cmd_active"]]
        assert len(active) > 90 and max(active) <= bound
        assert max(active) > bound - 1e-4  # it did ride the bound
    finally:
        r.close()


def test_reachability_source_takes_the_argmin_of_qh(models) -> None:
    r = make_rig(models, models={"action_source": "reachability"})
    try:
        out = r.run(RECOVERY + 5)[-1]
        ref = reference(r.vehicle.values, r.ctl.config.authority)
        bound = r.ctl.safety.envelope.angle_bound_rad(15.0)
        spacing = 2 * bound / (r.ctl.config.safety.shield.grid_points - 1)
        assert out.mode is Mode.ACTIVE
        assert -bound <= out.u_m_rad <= bound
        # Q_h is quadratic in delta: the grid angle nearest delta* (clipped to the envelope) is its argmin
        assert abs(out.u_m_rad - np.clip(ref["d_opt"], -bound, bound)) <= spacing / 2 + 1e-9
        assert not out.faults & FaultFlags.POLICY_FALLBACK
    finally:
        r.close()


def test_reachability_action_only_while_intervening(models) -> None:
    """Below the activation threshold the reachability argmin is not evaluated (u_m NaN, the
    target is the driver's angle); above it, one tick runs V_h once, the Q_h grid once (its
    row 0 is Q_h(x, u_d)) and one single-row Q_h for the shield's blended target."""
    r = make_rig(models, models={"action_source": "reachability"})
    calls: list[str] = []
    inf = r.ctl.inference
    for name in ("_vh", "_qh_one", "_qh_grid"):
        batch = getattr(inf, name)
        batch.run = (lambda run, n: lambda: calls.append(n) or run())(batch.run, name)
    try:
        r.vehicle.values["DRIVER_Input"]["delta_d_rad"] = 0.03
        r.vehicle.values["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = 141.5  # V_h = 0.5 * -21 + 1.5 - 2 = -11 < -10
        out = r.run(RECOVERY + 3)[-1]
        ref = reference(r.vehicle.values, r.ctl.config.authority)
        assert ref["vh"] < r.ctl.config.authority.vh_activation
        assert out.mode is Mode.STANDBY and not out.active and math.isnan(out.u_m_rad)
        assert out.qh_driver == pytest.approx(ref["qh"], abs=2e-5) and out.gamma == 0.0
        assert out.target_angle_rad == r.ctl.monitor.values("DRIVER_Input")["delta_d_rad"]  # as decoded
        calls.clear()
        r.vehicle.values["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = 131.0
        r.run(4)  # the obstacle frames come every 50 ms
        calls.clear()
        out = r.run(1)[-1]
        ref = reference(r.vehicle.values, r.ctl.config.authority)
        assert out.mode is Mode.ACTIVE and math.isfinite(out.u_m_rad)
        assert out.qh_driver == pytest.approx(ref["qh"], abs=2e-5)
        assert out.gamma == pytest.approx(ref["gamma"], abs=2e-5)
        assert sorted(calls) == ["_qh_grid", "_qh_one", "_vh"]
    finally:
        r.close()


@pytest.mark.parametrize("enabled", [True, False])
def test_a_driver_on_a_clear_path_past_the_obstacle_is_left_alone(models, enabled: bool) -> None:
    """The fixture's V_h ignores the lateral offset, so it asks for an intervention beside the
    path too; the held-path certificate (controller/threat.py) keeps the machine out while the
    driver's held angle passes the obstacle 1.25 m clear, and lets it in once he steers at it."""
    r = make_rig(models, models={"action_source": "reachability"}, held_path={"enabled": enabled})
    try:
        v = r.vehicle.values
        v["PERCEPTION_ObstacleCentre"]["obstacle_y_m"] = 3.0  # b = 5: its edge 1.25 m beside the car's y = -3.25
        out = r.run(RECOVERY + 3)[-1]
        assert reference(v, r.ctl.config.authority)["vh"] > r.ctl.config.authority.vh_activation
        assert out.mode is (Mode.STANDBY if enabled else Mode.ACTIVE)
        assert out.gamma == 0.0 if enabled else out.gamma > 0.0
        # 0.08 rad towards it: 5.0 m/s^2 at 15 m/s, inside the tyres' linear range; the path
        # (the yaw rate still 0, the lag) reaches the inflated ellipse 11 m on
        v["DRIVER_Input"]["delta_d_rad"] = 0.08
        out = r.run(3)[-1]
        assert out.mode is Mode.ACTIVE and out.gamma > 0.0
    finally:
        r.close()


@pytest.mark.parametrize("turning_away", [True, False])
def test_a_driver_swerving_away_from_an_obstacle_his_course_passes_is_left_alone(models, turning_away: bool) -> None:
    """Beyond the tyres' linear range the held path certifies nothing; the turning-away
    certificate (threat.turning_away) still keeps the machine out while the driver's course line
    passes the obstacle and his angle turns the car away from it, and lets it in once he turns back."""
    r = make_rig(models, models={"action_source": "reachability"}, held_path={"turning_away": turning_away})
    try:
        v = r.vehicle.values
        # b = 5: its edge 0.75 m beside the car's y = -3.25, inside the release margin (1 m), outside the start's (0.5 m)
        v["PERCEPTION_ObstacleCentre"]["obstacle_y_m"] = 2.5
        # 0.1 rad away from it at 15 m/s: 6.3 m/s^2 steady state, above 0.7 x 0.85 g
        v["DRIVER_Input"]["delta_d_rad"] = -0.1
        out = r.run(RECOVERY + 3)[-1]
        assert reference(v, r.ctl.config.authority)["vh"] > r.ctl.config.authority.vh_activation
        assert out.mode is (Mode.STANDBY if turning_away else Mode.ACTIVE)
        assert out.gamma == 0.0 if turning_away else out.gamma > 0.0
        for delta_d_rad in (-0.05, 0.0, 0.04, 0.08):  # back towards it (a plausible rate): neither certificate holds
            v["DRIVER_Input"]["delta_d_rad"] = delta_d_rad
            out = r.run(3)[-1]
        assert out.mode is Mode.ACTIVE and out.gamma > 0.0
        # straight again (the held path passes 0.75 m off: not the release margin), then away beyond the linear
        # range (not -0.05 rad: there the held path itself is clear by the release margin): turning away only
        # blocks a start, it does not end a running intervention
        for delta_d_rad in (0.04, 0.0, -0.1):
            v["DRIVER_Input"]["delta_d_rad"] = delta_d_rad
            out = r.run(3)[-1]
            assert out.mode is Mode.ACTIVE and out.gamma > 0.0
    finally:
        r.close()


def test_networks_that_take_no_obstacle_velocity_leave_the_held_path_the_motion_frame(tmp_path: Path) -> None:
    """Pose-only networks (the shipped ones) see every obstacle standing; the held path takes the
    velocity of PERCEPTION_ObstacleMotion while it is valid for the same obstacle, else standing.
    A lead at our own speed 2 m ahead of the inflated ellipse is then never reached."""
    from tests.tools.scenarios import steady_models  # V_h -5 everywhere, over the pose features only

    nets = load_models(steady_models(tmp_path), require_policy=True)
    assert not nets.uses("obstacle_vx_mps")
    r = make_rig(nets, models={"action_source": "reachability"})
    try:
        v = r.vehicle.values
        v["PERCEPTION_ObstacleMotion"]["obstacle_vx_mps"] = v["INS_Motion"]["vx_mps"]
        out = r.run(RECOVERY + 3)[-1]
        assert out.mode is Mode.STANDBY and out.gamma == 0.0 and out.faults == FaultFlags.NONE
        v["PERCEPTION_ObstacleMotion"]["obstacle_valid"] = 0  # no velocity for it: standing, on the path
        out = r.run(6)[-1]  # the motion frame comes every 50 ms
        assert out.mode is Mode.ACTIVE and out.gamma > 0.0
        v["PERCEPTION_ObstacleMotion"]["obstacle_valid"] = 1
        v["PERCEPTION_ObstacleMotion"]["obstacle_id"] = 8  # another obstacle's velocity: not this one's
        out = r.run(30)[-1]
        assert out.mode is Mode.ACTIVE and out.gamma > 0.0  # its own velocity would have released it
        v["PERCEPTION_ObstacleMotion"]["obstacle_id"] = 7
        out = r.run(30)[-1]
        assert out.mode is Mode.STANDBY and out.gamma == 0.0  # clear by the release margin: handed back
    finally:
        r.close()


def _creep_path_clear(r: Rig, obstacle_x_m: float, delta_rad: float) -> bool:
    """The held path of an angle at the creep tests' 5 m/s, against their 8 x 5 m obstacle on the lane."""
    from controller.threat import PathScene, held_path

    v, lim = r.vehicle.values, r.ctl.safety.envelope.limits
    x = (v["INS_Pose"]["x_m"], v["INS_Pose"]["y_m"], 0.0, 5.0, 0.0, 0.0)
    scene = PathScene(x, (obstacle_x_m, 0.0, 0.0, 8.0, 5.0), (0.0, 0.0), 0.8, lim.wheelbase_m, lim.understeer_gradient_radpmps2)
    return held_path(r.ctl.config.held_path, scene, delta_rad).clear


@pytest.mark.parametrize("path_escape", [True, False])
def test_at_a_creep_the_path_floor_raises_gamma_until_the_blend_clears(models, path_escape: bool) -> None:
    """At 5 m/s the path model is trusted at every angle of the envelope. The driver holds 0.02 rad
    on a path into the 8 x 5 m obstacle, the argmin asks -0.175 rad (its held path clear); eq 10's
    gamma is 0.1 (the fixture's CAI), whose blend is not clear: the path floor raises gamma to the
    smallest weight whose blend's held path is (controller/threat.py, path_floor)."""
    r = make_rig(models, models={"action_source": "reachability"}, held_path={"path_escape": path_escape})
    try:
        v = r.vehicle.values
        v["INS_Motion"]["vx_mps"] = 5.0
        v["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = 136.0  # V_h = 0.5 * -15.5 + 0.5 - 2 = -9.25 > -10
        out = r.run(RECOVERY + 3)[-1]
        assert out.mode is Mode.ACTIVE and reference(v, r.ctl.config.authority)["gamma"] == pytest.approx(0.1)
        u_d = r.ctl.monitor.values("DRIVER_Input")["delta_d_rad"]

        def clear(g: float) -> bool:
            return _creep_path_clear(r, 136.0, u_d + g * (out.u_m_rad - u_d))

        assert out.u_m_rad < 0.0 and clear(1.0) and not clear(0.1)
        if path_escape:
            assert clear(out.gamma) and not clear(out.gamma - 0.9 / 32)  # the least clear weight, to a bisection step
        else:
            assert out.gamma == pytest.approx(0.1)
    finally:
        r.close()


@pytest.mark.parametrize("path_escape", [True, False])
def test_at_a_creep_the_path_escape_widens_an_argmin_that_does_not_clear(models, path_escape: bool) -> None:
    """As above, the obstacle 5 m nearer: the argmin's -0.175 rad no longer clears it by the path
    model, the envelope's -0.5 rad does; the machine's angle is widened to the nearest angle on
    its side whose held path clears (threat.path_escape), and gamma raised until the blend's does."""
    r = make_rig(models, models={"action_source": "reachability"}, held_path={"path_escape": path_escape})
    try:
        v = r.vehicle.values
        v["INS_Motion"]["vx_mps"] = 5.0
        v["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = 131.0
        out = r.run(RECOVERY + 3)[-1]

        def clear(d: float) -> bool:
            return _creep_path_clear(r, 131.0, d)

        assert out.mode is Mode.ACTIVE and not clear(-0.175) and clear(-0.5)
        if path_escape:
            assert -0.5 <= out.u_m_rad < -0.175 and clear(out.u_m_rad) and not clear(out.u_m_rad + 0.325 / 32)
            assert out.gamma > 0.1
        else:
            assert out.u_m_rad == pytest.approx(-0.175) and out.gamma == pytest.approx(0.1)
    finally:
        r.close()


@pytest.mark.parametrize("release_margin_m", [1.0, None])
def test_with_a_release_margin_a_driver_who_steers_clear_is_handed_back(models, release_margin_m) -> None:
    """An intervention runs while the driver steers at a narrow obstacle 1.25 m beside the path;
    he straightens, and his held path passes it 1.25 m clear: with a release margin of 1 m that
    ends the intervention (the hand-back), without one only V_h and Q_h(x, u_d) could."""
    r = make_rig(models, models={"action_source": "reachability"}, held_path={"release_margin_m": release_margin_m})
    try:
        v = r.vehicle.values
        v["PERCEPTION_ObstacleShape"]["obstacle_b_m"] = 2.0  # its edge 1.25 m beside the car's y = -3.25
        v["DRIVER_Input"]["delta_d_rad"] = 0.08  # at it (the obstacle lies at y = 0, left of the car)
        out = r.run(RECOVERY + 3)[-1]
        assert out.mode is Mode.ACTIVE and out.gamma > 0.0
        v["DRIVER_Input"]["delta_d_rad"] = 0.0
        out = r.run(30)[-1]  # the hand-back is over well within 0.3 s
        if release_margin_m is None:
            assert out.mode is Mode.ACTIVE and out.gamma > 0.0
        else:
            assert out.mode is Mode.STANDBY and not out.active and out.gamma == 0.0
    finally:
        r.close()


def test_the_networks_are_asked_about_an_obstacle_no_smaller_than_their_data(tmp_path) -> None:
    """Networks whose manifest records label sizes a >= 4 m, b >= 2.5 m are given a 3 x 1.5 m obstacle
    as 4 x 2.5 m (an ellipse that contains it), a 6 x 3 m one as it is; the held path keeps the real
    shape. The fixture V_h is linear in a and b, so the V_h the loop reports shows what it asked."""
    from controller.manifest import Training

    w = om.W_VH.copy()
    w[VH_FEATURES.index("obstacle_a_m")], w[VH_FEATURES.index("obstacle_b_m")] = 0.2, 0.5
    labels = Training(config={"supervise": {"labels": {"a_m": [4.0, 10.0], "b_m": [2.5, 6.0]}}}, seed=0,
                      git_commit="unknown", validation={})  # fmt: skip
    d = om.write_models(tmp_path, om.vh_linear(w, om.C_VH), om.qh_quadratic(w, om.C_VH, om.W_OPT, om.K_DELTA),
                        training=labels)  # fmt: skip
    models = load_models(d, require_policy=False)
    assert models.obstacle_size_floor_m() == (4.0, 2.5)
    for (a, b), (a_net, b_net) in (((3.0, 1.5), (4.0, 2.5)), ((6.0, 3.0), (6.0, 3.0)), ((3.0, 4.0), (4.0, 4.0))):
        r = make_rig(models, models={"action_source": "reachability"})
        try:
            v = r.vehicle.values
            v["PERCEPTION_ObstacleShape"]["obstacle_a_m"], v["PERCEPTION_ObstacleShape"]["obstacle_b_m"] = a, b
            out = r.run(RECOVERY + 3)[-1]
            ref = reference(v, r.ctl.config.authority)  # om.W_VH: the same weights, none on a and b
            assert out.vh == pytest.approx(ref["vh"] + 0.2 * a_net + 0.5 * b_net, abs=1e-5)
            assert r.ctl._obstacle[3:] == pytest.approx((a, b))  # the real shape, for the held path
        finally:
            r.close()
    assert load_models(om.write_default_models(tmp_path / "plain"), False).obstacle_size_floor_m() == (0.0, 0.0)


def test_an_obstacle_reported_along_another_of_its_axes_reads_the_same(models) -> None:
    """The same standing ellipse reported with its heading turned by a half turn, or by a quarter turn with
    the semi-axes swapped: the networks see the description nearest the car's heading (their data's), so
    V_h and Q_h(x, u_d) are those of the lane-aligned report (up to the DBC's 1e-4 rad heading step)."""
    import math

    outs = []
    for yaw, swap in ((0.0, False), (math.pi, False), (math.pi / 2, True), (-math.pi / 2, True)):
        r = make_rig(models)
        try:
            shape = r.vehicle.values["PERCEPTION_ObstacleShape"]
            if swap:
                shape["obstacle_a_m"], shape["obstacle_b_m"] = shape["obstacle_b_m"], shape["obstacle_a_m"]
            shape["obstacle_yaw_rad"] = round(yaw, 4) if abs(yaw) < 3.1416 else math.copysign(3.1416, yaw)
            outs.append(r.run(RECOVERY + 3)[-1])
        finally:
            r.close()
    for out in outs[1:]:
        assert out.vh == pytest.approx(outs[0].vh, abs=1e-3) and out.qh_driver == pytest.approx(outs[0].qh_driver, abs=1e-3)


# -- intervention trigger (hysteresis) and hand-back, end to end ------------------------------


def _set_vh(r: Rig, vh: float) -> None:
    """Move the obstacle along its axis to where the fixture's V_h = w_x x_rel + w_v vx + c is `vh`
    (the obstacle, not the car: a car that jumps metres in one frame is rejected as implausible)."""
    v = r.vehicle.values
    rest = om.W_VH[VH_FEATURES.index("vx_mps")] * v["INS_Motion"]["vx_mps"] + om.C_VH
    x_rel = (vh - rest) / om.W_VH[VH_FEATURES.index("x_rel_m")]
    v["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = v["INS_Pose"]["x_m"] - x_rel


def _switches(outs) -> int:
    active = np.array([o.mode is Mode.ACTIVE for o in outs])
    return int(np.sum(active[1:] != active[:-1]))


@pytest.mark.parametrize("margin", [1.0, 0.0])
def test_vh_wandering_around_the_threshold_does_not_chatter(models, margin: float) -> None:
    r = make_rig(models, models={"action_source": "reachability"}, authority={"vh_release_margin": margin})
    try:
        act = r.ctl.config.authority.vh_activation
        _set_vh(r, act + 0.5)
        assert r.run(RECOVERY + 5)[-1].mode is Mode.ACTIVE
        outs = []
        for k in range(200):  # +-0.6 around the threshold, period 0.2 s: noise inside the 1.0 margin
            _set_vh(r, act + 0.6 * math.sin(2 * math.pi * k / 20))
            outs.append(r.tick())
        vh = np.array([o.vh for o in outs])
        assert vh.min() < act - 0.5 and vh.max() > act + 0.5  # it did cross the threshold, often
        if margin == 0.0:  # without hysteresis: the chatter the margin prevents
            assert _switches(outs) > 10
            return
        assert all(o.mode is Mode.ACTIVE and o.faults == FaultFlags.NONE for o in outs)  # no hand-back either
        assert all(o.gamma > 0.0 and math.isfinite(o.u_m_rad) for o in outs)  # eq 10 and the argmin in the band
        _set_vh(r, act - 1.5)  # now below the release threshold: one hand-back, then the driver
        after = r.run(30)
        assert after[0].faults & FaultFlags.HANDBACK or after[0].mode is Mode.STANDBY
        assert after[-1].mode is Mode.STANDBY and _switches(after) == 1
        assert math.isnan(after[-1].u_m_rad) and after[-1].gamma == 0.0
    finally:
        r.close()


def _handback_rig(models) -> tuple[Rig, list]:
    """ACTIVE with a large machine weight, then V_h drops below the release threshold."""
    r = make_rig(models, authority={"gamma_min": 0.5})
    r.vehicle.values["DRIVER_Input"]["delta_d_rad"] = 0.1
    act = r.ctl.config.authority.vh_activation
    _set_vh(r, act + 1.0)
    before = r.run(RECOVERY + 60)
    assert before[-1].mode is Mode.ACTIVE and before[-1].gamma >= 0.5
    _set_vh(r, act - r.ctl.config.authority.vh_release_margin - 1.0)
    return r, before


def test_the_handback_brings_the_command_to_the_driver_without_a_step(models) -> None:
    r, before = _handback_rig(models)
    try:
        driver = r.ctl.monitor.values("DRIVER_Input")["delta_d_rad"]  # as decoded
        gap = abs(before[-1].command_angle_rad - driver)
        assert gap > 10 * MAX_STEP  # what the release would have jumped without a hand-back
        outs = r.run(40)
        handing = [o for o in outs if o.faults & FaultFlags.HANDBACK]
        n = len(handing)
        assert n >= 10 and all(o.mode is Mode.ACTIVE and o.active for o in outs[:n])  # the hand-back comes first
        assert all(o.gamma == 0.0 and o.target_angle_rad == driver for o in handing)
        commands = np.array([before[-1].command_angle_rad] + [o.command_angle_rad for o in handing])
        assert np.all(np.abs(np.diff(commands)) <= MAX_STEP + 1e-12)
        tolerance = r.ctl.config.safety.modes.handback_tolerance_rad
        assert abs(commands[-1] - driver) <= tolerance <= MAX_STEP  # the step the release leaves
        assert outs[n].mode is Mode.STANDBY and not outs[n].active and outs[n].faults == FaultFlags.NONE
        # on the bus: active frames with gamma 0 while handing back, then inactive ones
        cmds = r.decoded("REACHSTEER_Command")[-40:]
        assert all(c["cmd_active"] == 1 and c["gamma"] == 0.0 for c in cmds[:n])
        assert all(c["cmd_active"] == 0 for c in cmds[n:])
        assert abs(cmds[n - 1]["delta_f_cmd_rad"] - driver) <= MAX_STEP + 1e-4  # one DBC LSB
    finally:
        r.close()


def test_a_fault_during_the_handback_lets_go_at_once(models) -> None:
    r, _ = _handback_rig(models)
    try:
        assert all(o.faults & FaultFlags.HANDBACK for o in r.run(3))
        r.vehicle.values["SBW_Feedback"]["sbw_status"] = 3  # the steer-by-wire reports FAULT
        out = r.tick()
        assert out.mode is Mode.FAULT and not out.active and out.faults & FaultFlags.ACTUATOR_FAULT
        assert r.decoded("REACHSTEER_Command")[-1]["cmd_active"] == 0
    finally:
        r.close()


def test_after_a_fault_an_intervention_needs_vh_above_the_threshold_again(models) -> None:
    r = make_rig(models)
    try:
        act = r.ctl.config.authority.vh_activation
        _set_vh(r, act + 0.5)
        r.run(RECOVERY + 5)
        _set_vh(r, act - 0.5)  # inside the band: the intervention goes on
        assert r.run(5)[-1].mode is Mode.ACTIVE
        r.vehicle.values["SBW_Feedback"]["sbw_status"] = 3
        assert r.tick().mode is Mode.FAULT
        r.vehicle.values["SBW_Feedback"]["sbw_status"] = 1
        outs = r.run(RECOVERY + 5)
        assert outs[-1].mode is Mode.STANDBY and outs[-1].gamma == 0.0  # still in the band, but not re-entered
        _set_vh(r, act + 0.5)
        assert r.run(6)[-1].mode is Mode.ACTIVE  # the obstacle frame comes every 50 ms
    finally:
        r.close()


@pytest.mark.parametrize("event", ["safety_layer_fault", "disarm", "new_obstacle"])
def test_a_new_engagement_needs_vh_above_the_threshold(models, event: str) -> None:
    """Intervening with V_h inside the hysteresis band, then: a fault the safety layer finds (the
    shield's Q_h fails once, not the service), disarming and re-arming, or another obstacle (a new
    id). Afterwards V_h still inside the band does not resume the intervention (armed and ACTIVE,
    it ends through a hand-back); V_h above the threshold starts a new one."""
    r = make_rig(models)
    try:
        act = r.ctl.config.authority.vh_activation
        _set_vh(r, act + 0.5)
        r.run(RECOVERY + 5)
        _set_vh(r, act - 0.5)
        assert r.run(5)[-1].mode is Mode.ACTIVE  # inside the band: the intervention holds
        if event == "safety_layer_fault":
            r.ctl.inference.qh_grid = lambda angles: np.full(len(angles), np.nan, dtype=np.float32)
            out = r.tick()
            assert out.mode is Mode.FAULT and out.faults & FaultFlags.MODEL_ERROR
            del r.ctl.inference.qh_grid
        elif event == "disarm":
            r.vehicle.values["OPERATOR_Arming"]["enable_request"] = 0
            assert r.run(30)[-1].mode is Mode.OFF  # the arming frame's cycle is longer than a tick
            r.vehicle.values["OPERATOR_Arming"]["enable_request"] = 1
        else:
            for name in ("PERCEPTION_ObstacleCentre", "PERCEPTION_ObstacleShape"):
                r.vehicle.values[name]["obstacle_id"] = 8
        outs = r.run(RECOVERY + 40)
        assert not any(o.mode is Mode.ACTIVE and not o.faults & FaultFlags.HANDBACK for o in outs)
        assert outs[-1].mode is Mode.STANDBY and not outs[-1].active and outs[-1].vh < act
        _set_vh(r, act + 0.5)
        assert r.run(6)[-1].mode is Mode.ACTIVE  # the obstacle frame comes every 50 ms
    finally:
        r.close()


def test_the_obstacle_vanishing_during_an_intervention_hands_back_without_a_fault(models) -> None:
    """Perception stops describing the obstacle while ACTIVE: no Q_h can be computed, yet that
    is no CONFIG fault; the command returns to the driver at the rate limit and lets go."""
    r, before = _handback_rig(models)
    try:
        for name in ("PERCEPTION_ObstacleCentre", "PERCEPTION_ObstacleShape"):
            r.vehicle.values[name]["obstacle_valid"] = 0
        outs = r.run(40)
        assert all(o.mode is not Mode.FAULT and not o.faults & ~FaultFlags.HANDBACK for o in outs)
        handing = [o for o in outs if o.faults & FaultFlags.HANDBACK]
        assert handing and all(o.active and o.gamma == 0.0 for o in handing)
        commands = np.array([before[-1].command_angle_rad] + [o.command_angle_rad for o in handing])
        assert np.all(np.abs(np.diff(commands)) <= MAX_STEP + 1e-12)
        assert outs[-1].mode is Mode.STANDBY and not outs[-1].active
    finally:
        r.close()


def test_a_failed_policy_call_restarts_its_history_from_the_measured_angle(models) -> None:
    """The policy's input u_m_prev after a MODEL_ERROR tick is the measured angle (as after any
    gap), not the action of the tick before the failure."""
    r = make_rig(models)
    try:
        r.vehicle.values["SBW_Feedback"]["delta_f_actual_rad"] = -0.05
        assert r.run(RECOVERY + 3)[-1].mode is Mode.ACTIVE
        inf = r.ctl.inference
        real = inf.policy
        seen: list[float] = []

        def broken(*args: float) -> float:
            raise RuntimeError("onnxruntime failed")

        inf.policy = broken  # type: ignore[method-assign]
        assert r.tick().faults & FaultFlags.MODEL_ERROR

        def recording(*args: float) -> float:
            seen.append(args[-1])
            return real(*args)

        inf.policy = recording  # type: ignore[method-assign]
        r.tick()
        measured = r.ctl.monitor.values("SBW_Feedback")["delta_f_actual_rad"]
        assert seen and seen[0] == measured
    finally:
        r.close()


def test_reachability_source_needs_no_policy(tmp_path: Path) -> None:
    m = load_models(om.write_default_models(tmp_path, with_policy=False), require_policy=False)
    r = Rig(m, config(models={"action_source": "reachability"}))
    try:
        assert r.run(RECOVERY + 2)[-1].mode is Mode.ACTIVE
    finally:
        r.close()
    with pytest.raises(ValueError, match="policy"):
        Controller(config(), m, None)


def test_nonfinite_policy_falls_back_to_the_reachability_action(tmp_path: Path) -> None:
    d = om.write_models(tmp_path, om.vh_linear(om.W_VH, om.C_VH), om.qh_quadratic(om.W_VH, om.C_VH, om.W_OPT, om.K_DELTA),
                        om.policy_nan())
    r = Rig(load_models(d, require_policy=True), config())
    try:
        out = r.run(RECOVERY + 3)[-1]
        ref = reference(r.vehicle.values, r.ctl.config.authority)
        assert out.mode is Mode.ACTIVE and out.faults & FaultFlags.POLICY_FALLBACK
        bound = r.ctl.safety.envelope.angle_bound_rad(15.0)
        assert math.isfinite(out.u_m_rad) and abs(out.u_m_rad - np.clip(ref["d_opt"], -bound, bound)) < 0.01
        assert r.decoded("REACHSTEER_Status")[-1]["fault_bits"] & int(FaultFlags.POLICY_FALLBACK)
    finally:
        r.close()


def test_shield_replaces_a_blend_that_enters_the_cars(models) -> None:
    # 1 m before the centre: V_h = -0.5 + 1.5 - 2 = -1; a driver steering hard the wrong way
    # (delta_d = 0.45, delta* = -0.16) and a low gamma (CAA's midpoint moved to 0.1) give a
    # blend that, even where the envelope clips it, has Q_h(x, u_f) > 0.
    r = make_rig(models, authority={"k_caa2": 0.1})
    try:
        r.vehicle.values["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = 121.5
        r.vehicle.values["DRIVER_Input"]["delta_d_rad"] = 0.45
        outs = r.run(RECOVERY + 3)
        ref = reference(r.vehicle.values, r.ctl.config.authority)
        out = outs[-1]
        bound = r.ctl.safety.envelope.angle_bound_rad(15.0)
        u_f = np.clip(ref["gamma"] * ref["u_m_policy"] + (1 - ref["gamma"]) * 0.45, -bound, bound)
        assert ref["vh"] + om.K_DELTA * (u_f - ref["d_opt"]) ** 2 > 0  # the blend would enter the CARS
        assert out.mode is Mode.ACTIVE and out.faults & FaultFlags.SHIELD_ACTIVE
        # the least-unsafe grid angle nearest the blend: Q_h within q_tie of the grid's best (the best itself, the
        # bound nearest delta* = -0.16, with q_tie = 0)
        grid = np.linspace(-bound, bound, r.ctl.config.safety.shield.grid_points)
        q_grid = ref["vh"] + om.K_DELTA * (grid - ref["d_opt"]) ** 2
        expected = grid[q_grid <= q_grid.min() + r.ctl.config.safety.shield.q_tie].max()  # the blend lies right of all
        assert abs(out.target_angle_rad - expected) < 1e-6
        assert abs(expected - np.clip(ref["d_opt"], -bound, bound)) < 0.02  # near the least-unsafe angle
        assert r.decoded("REACHSTEER_Status")[-1]["shield_active"] == 1
    finally:
        r.close()


def test_no_obstacle_is_standby_without_fault(rig: Rig) -> None:
    for name in ("PERCEPTION_ObstacleCentre", "PERCEPTION_ObstacleShape"):
        rig.vehicle.values[name]["obstacle_valid"] = 0
    out = rig.run(RECOVERY + 2)[-1]
    assert out.mode is Mode.STANDBY and not out.active and out.faults == FaultFlags.NONE
    assert math.isnan(out.vh)


def test_far_from_the_obstacle_is_standby(rig: Rig) -> None:
    rig.vehicle.values["PERCEPTION_ObstacleCentre"]["obstacle_x_m"] = 160.0  # V_h = -20.25 < -10
    out = rig.run(RECOVERY + 2)[-1]
    assert out.mode is Mode.STANDBY and not out.active and out.gamma == 0.0 and out.vh < -10


def test_obstacle_frames_disagreeing_briefly_is_normal_persistently_a_fault(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    rig.vehicle.values["PERCEPTION_ObstacleCentre"]["obstacle_id"] = 8  # shape still describes id 7
    outs = rig.run(40)
    first = next(i for i, o in enumerate(outs) if o.faults & FaultFlags.INPUT_INVALID)
    assert first >= 20 and all(o.mode is Mode.ACTIVE for o in outs[:first])  # held the last description
    assert outs[-1].mode is Mode.FAULT


def test_not_armed_is_off(rig: Rig) -> None:
    rig.vehicle.values["OPERATOR_Arming"]["enable_request"] = 0
    outs = rig.run(RECOVERY + 5)
    assert all(o.mode is Mode.OFF and not o.active for o in outs)


@pytest.mark.parametrize("name", REQUIRED_INPUTS)
def test_a_silent_input_faults_within_its_timeout(rig: Rig, name: str) -> None:
    rig.run(RECOVERY + 2)
    assert rig.ctl.last_output.mode is Mode.ACTIVE
    rig.vehicle.silent.add(name)
    cycles = rig.ctl.config.monitor.timeout_cycles
    every = rig.vehicle.every[name]
    outs = rig.run(every * (cycles + 2))
    first = next(i for i, o in enumerate(outs) if o.mode is Mode.FAULT)
    # the last frame went out at a tick <= 0; timeout after cycles x cycle time, strictly later
    assert first <= every * cycles + 1
    assert outs[first].faults & FaultFlags.INPUT_TIMEOUT and not outs[first].active
    assert all(not o.active for o in outs[first:])
    rig.vehicle.silent.clear()  # back: FAULT until the input is valid and RECOVERY healthy ticks
    back = rig.run(every * 5 + RECOVERY + 2)
    assert back[-1].mode is Mode.ACTIVE


def _with_bad_crc(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[0] ^= 0x5A
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)


def _raw_frame(rig: Rig, name: str, raw: dict[str, int], counter: int) -> can.Message:
    """A frame with a correct CRC whose raw signal values the test chooses (e.g. out of range)."""
    spec = rig.reader.spec(name)
    data = bytearray(spec._dbc.encode({"crc": 0, "counter": counter, **raw}, scaling=False, strict=False))
    data[0] = e2e.frame_crc(e2e.crc_start(spec.data_id), data)
    return can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False)


def test_bad_crc_frames_are_rejected_and_the_input_times_out(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    rig.vehicle.silent.add("INS_Motion")
    good = rig.vehicle.values["INS_Motion"]
    bad_values = dict(good, vx_mps=35.0)
    outs = [rig.tick(extra=[_with_bad_crc(rig.vehicle.codec.encode("INS_Motion", bad_values))]) for _ in range(10)]
    assert rig.ctl.monitor.status("INS_Motion").last_reject.name == "CRC"
    assert outs[-1].mode is Mode.FAULT and outs[-1].faults & FaultFlags.INPUT_TIMEOUT
    assert all(math.isnan(o.vh) or o.vh == pytest.approx(-5.75, abs=1e-5) for o in outs)  # 35 m/s never used


def test_counter_jumps_make_the_input_invalid(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    rig.vehicle.silent.add("DRIVER_Input")
    limit = rig.ctl.config.monitor.counter_error_limit
    for i in range(limit):  # every frame jumps by 3; invalid at the limit, before the timeout
        m = rig.vehicle.codec.encode("DRIVER_Input", rig.vehicle.values["DRIVER_Input"], counter=(3 * i + 7) % 16)
        out = rig.tick(extra=[m])
        assert (out.mode is Mode.FAULT) == (i == limit - 1)
    assert out.faults & FaultFlags.INPUT_INVALID and not out.faults & FaultFlags.INPUT_TIMEOUT
    assert rig.ctl.monitor.fault("DRIVER_Input").name == "COUNTER_LIMIT"


def test_repeated_counters_are_rejected(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    rig.vehicle.silent.add("SBW_Feedback")
    m = rig.vehicle.codec.encode("SBW_Feedback", rig.vehicle.values["SBW_Feedback"], counter=4)
    outs = [rig.tick(extra=[m]) for _ in range(6)]
    assert rig.ctl.monitor.status("SBW_Feedback").last_reject.name == "COUNTER_REPEAT"
    assert outs[-1].mode is Mode.FAULT


def test_out_of_range_signals_never_reach_the_computation(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    rig.vehicle.silent.add("INS_Motion")
    outs = []
    for i in range(8):  # raw 4095 = 40.95 m/s fits the 13 bits but lies outside the DBC's [-40, 40]
        outs.append(rig.tick(extra=[_raw_frame(rig, "INS_Motion", {"yaw_rad": 0, "vx_mps": 4095, "vy_mps": 0,
                                                                    "yaw_rate_radps": 0}, counter=i)]))
    assert rig.ctl.monitor.status("INS_Motion").last_reject.name == "RANGE"
    assert outs[-1].mode is Mode.FAULT and not outs[-1].active


def test_actuator_that_cannot_follow_is_a_fault(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    rig.vehicle.values["SBW_Feedback"]["sbw_status"] = 3  # FAULT
    out = rig.run(2)[-1]
    assert out.mode is Mode.FAULT and out.faults & FaultFlags.ACTUATOR_FAULT and not out.active


def test_another_node_sending_our_ids_is_a_fault(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    impostor = rig.reader.encode("REACHSTEER_Command", {"delta_f_cmd_rad": 0.3, "cmd_active": 1, "gamma": 1.0})
    out = rig.tick(extra=[impostor])
    out = rig.tick()
    assert out.mode is Mode.FAULT and out.faults & FaultFlags.INPUT_INVALID


def test_unknown_ids_are_ignored(rig: Rig) -> None:
    junk = [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in (0x1, 0x7FF, 0x3FF)]
    junk.append(can.Message(arbitration_id=0x1FFFFFFF, data=bytes(8), is_extended_id=True))
    outs = [rig.tick(extra=junk) for _ in range(RECOVERY + 2)]
    assert outs[-1].mode is Mode.ACTIVE and rig.ctl.monitor.ignored_count >= 4 * (RECOVERY + 2)


class _FailingBus(can.BusABC):
    """A bus whose send raises (a full tx queue, a bus-off controller, a vanished interface)."""

    def __init__(self, inner: can.BusABC, fail_from: int) -> None:
        self.inner, self.fail_from, self.sends = inner, fail_from, 0
        super().__init__(channel=None)

    def send(self, msg, timeout=None):
        self.sends += 1
        if self.sends >= self.fail_from:
            raise can.CanOperationError("Transmit buffer full")
        self.inner.send(msg)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False


def test_a_bus_that_raises_on_send_faults_and_never_raises(rig: Rig) -> None:
    rig.run(RECOVERY + 2)
    rig.ctl.bus = _FailingBus(rig.bus, fail_from=1)
    outs = rig.run(5)
    assert outs[-1].mode is Mode.FAULT and outs[-1].faults & FaultFlags.SEND_ERROR
    assert rig.ctl.send_errors == 5 * 3


def test_a_bus_that_raises_on_receive_times_the_inputs_out(rig: Rig) -> None:
    class _DeadBus(_FailingBus):
        def _recv_internal(self, timeout):
            raise can.CanOperationError("Network is down")

    rig.run(RECOVERY + 2)
    rig.ctl.bus = _DeadBus(rig.bus, fail_from=10**9)
    outs = rig.run(10)
    assert outs[-1].mode is Mode.FAULT and outs[-1].faults & FaultFlags.INPUT_TIMEOUT


def test_a_model_that_raises_is_a_model_error(rig: Rig, monkeypatch) -> None:
    rig.run(RECOVERY + 2)
    def failing(delta_f_rad: float) -> float:
        raise RuntimeError("ORT failure")

    monkeypatch.setattr(rig.ctl.inference, "qh", failing)
    out = rig.tick()
    assert out.mode is Mode.FAULT and out.faults & FaultFlags.MODEL_ERROR and not out.active


def test_a_nonfinite_vh_is_a_fault(tmp_path: Path) -> None:
    nan_vh = om.linear(np.zeros(om.N_STATE), float("nan"), om.POSE_FEATURES)
    d = om.write_models(tmp_path, nan_vh, om.qh_quadratic(om.W_VH, om.C_VH, om.W_OPT, om.K_DELTA),
                        om.policy_linear(om.W_POL, om.C_POL))
    r = Rig(load_models(d, require_policy=True), config())
    try:
        out = r.run(RECOVERY + 2)[-1]
        assert out.mode is Mode.FAULT and out.faults & FaultFlags.NONFINITE_OUTPUT and not out.active
    finally:
        r.close()


def test_an_exception_anywhere_in_a_tick_is_an_internal_error(rig: Rig, monkeypatch) -> None:
    rig.run(RECOVERY + 2)
    monkeypatch.setattr(rig.ctl, "_update_obstacle", lambda now: 1 / 0)
    out = rig.tick()
    assert out.mode is Mode.FAULT and out.faults & FaultFlags.INTERNAL_ERROR and not out.active
    cmd = rig.decoded("REACHSTEER_Command")[-1]
    assert cmd["cmd_active"] == 0
    monkeypatch.undo()
    assert rig.run(RECOVERY + 2)[-1].mode is Mode.ACTIVE  # and it recovers


def test_even_a_broken_safety_layer_gives_an_inactive_command(rig: Rig, monkeypatch) -> None:
    rig.run(RECOVERY + 2)

    def broken(**kw):
        raise ValueError("broken")

    monkeypatch.setattr(rig.ctl.safety, "update", broken)
    out = rig.tick()
    assert out.mode is Mode.FAULT and not out.active and out.faults & FaultFlags.INTERNAL_ERROR
    assert rig.decoded("REACHSTEER_Command")[-1]["cmd_active"] == 0


def test_a_tick_never_raises_even_when_the_monitor_itself_is_broken(rig: Rig, monkeypatch) -> None:
    rig.run(RECOVERY + 2)

    def broken(name):
        raise RuntimeError("broken monitor")

    monkeypatch.setattr(rig.ctl.monitor, "values", broken)
    out = rig.ctl.update(1.0)
    assert out.mode is Mode.FAULT and not out.active and out.faults & FaultFlags.INTERNAL_ERROR
    assert out.command_angle_rad == 0.0


# -- random traffic: the loop never raises, never leaves the envelope, sends only its IDs ----

_INPUT_IDS = [0x110, 0x111, 0x120, 0x130, 0x131, 0x140, 0xB0, 0xA0, 0x300]
_frame = st.builds(
    lambda i, ext, data, dlc: can.Message(arbitration_id=i, is_extended_id=ext, data=data[:dlc], dlc=dlc),
    st.one_of(st.sampled_from(_INPUT_IDS), st.integers(0, 0x7FF)),
    st.booleans(),
    st.binary(min_size=8, max_size=8),
    st.integers(0, 8),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.integers(0, 5), st.lists(_frame, max_size=6)), min_size=20, max_size=60),
       st.floats(-0.6, 0.6), st.floats(-0.3, 0.3))
def test_random_traffic(models, ticks, driver_rad, measured_rad) -> None:
    r = make_rig(models)
    try:
        r.vehicle.values["DRIVER_Input"]["delta_d_rad"] = driver_rad
        r.vehicle.values["SBW_Feedback"]["delta_f_actual_rad"] = measured_rad
        env, mon = r.ctl.safety.envelope, r.ctl.monitor
        prev = None
        for silent_every, junk in ticks:
            if silent_every:
                r.vehicle.silent = {REQUIRED_INPUTS[r.k % len(REQUIRED_INPUTS)]} if r.k % silent_every == 0 else set()
            out = r.tick(extra=junk)
            if out.active:  # against the inputs the controller had (a random frame may pass every check)
                # inside the envelope, widened on the driver's side to his angle (it bounds the machine's share)
                interval = env.command_interval_rad(mon.values("INS_Motion")["vx_mps"],
                                                    mon.values("DRIVER_Input")["delta_d_rad"])
                assert interval is not None
                assert interval.lo_rad - 1e-9 <= out.command_angle_rad <= interval.hi_rad + 1e-9
                ref = prev if prev is not None else mon.values("SBW_Feedback")["delta_f_actual_rad"]
                assert abs(out.command_angle_rad - ref) <= MAX_STEP + 1e-9
                prev = out.command_angle_rad
            else:
                prev = None
        assert {m.arbitration_id for m in r.sent} <= r.ctl.codec.tx_ids
        assert all(not m.is_extended_id and m.dlc == 8 for m in r.sent)
    finally:
        r.close()


# -- fixed rate ----------------------------------------------------------------------------


class _ClockedBus(can.BusABC):
    """A bus on a fake clock that takes `delay_s` per send on chosen ticks (a slow tick)."""

    def __init__(self, clock: FakeClock, slow_ticks: set[int]) -> None:
        self.clock, self.slow_ticks, self.tick, self.sent = clock, slow_ticks, 0, []
        super().__init__(channel=None)

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.now(), msg))
        if msg.arbitration_id == 0x301:  # the authority frame: the last of a tick
            if self.tick in self.slow_ticks:
                self.clock.advance(0.025)
            self.tick += 1

    def _recv_internal(self, timeout):
        self.clock.advance(1e-4)  # 100 us of work per tick: still on the deadline grid
        return None, False


@pytest.mark.parametrize(("late_s", "overruns"), [(3e-12, 0), (1e-6, 0), (2e-6, 1)])
def test_a_tick_that_ends_on_the_next_deadline_is_on_time(models, late_s: float, overruns: int) -> None:
    """Seen in a fresh-clone HIL run on the simulation clock: the simulator, the command taken, stepped on while
    the controller finished its tick; the time then read was the next deadline as a different sum of periods,
    9e-12 s after it, and counted as an overrun (FAULT). Within the clock's tolerance it is on time; beyond it
    an overrun as before."""
    from controller.simclock import TIME_TOLERANCE_S

    clock = FakeClock(100.0)
    ctl: Controller | None = None

    class EndsLate(_ClockedBus):
        def send(self, msg, timeout=None):
            super().send(msg, timeout)
            if msg.arbitration_id == 0x301 and self.tick == 4:  # tick 3 ends at the next deadline, plus late_s
                self.clock.t_s = ctl.last_deadline_s + ctl.period_s + late_s  # type: ignore[union-attr]

    bus = EndsLate(clock, slow_ticks=set())
    ctl = Controller(config(), models, bus, clock=clock)
    ticks: list[float] = []
    try:
        ctl.run(should_stop=lambda: len(ticks) >= 6, on_slack=lambda: ticks.append(ctl.last_start_s))
    finally:
        bus.shutdown()
    assert TIME_TOLERANCE_S == 1e-6 and ctl.overruns == overruns


def test_run_ticks_on_absolute_deadlines_and_skips_after_an_overrun(models) -> None:
    clock = FakeClock(100.0)
    bus = _ClockedBus(clock, slow_ticks={5})
    ctl = Controller(config(), models, bus, clock=clock)
    starts: list[float] = []
    ctl.run(should_stop=lambda: len(starts) >= 12, on_slack=lambda: starts.append(ctl.last_start_s))
    t = np.array(starts) - 100.0
    k = t / 0.01
    assert np.allclose(k, np.round(k), atol=1e-6)  # every tick starts on the grid t0 + k*period: no drift
    assert list(np.round(k[:6]).astype(int)) == [0, 1, 2, 3, 4, 5]
    # tick 5 ended at 5*10 + 25 ms: deadlines 60 and 70 ms were missed, the next tick starts at 80 ms
    assert int(round(k[6])) == 8
    assert ctl.overruns == 1
    statuses = [m for _, m in bus.sent if m.arbitration_id == 0x300]
    reader = ctl.codec
    faults = [reader.decode(m).values["fault_bits"] for m in statuses]
    assert faults[6] & int(FaultFlags.DEADLINE_OVERRUN)  # reported on the tick after the overrun
    assert reader.decode(statuses[7]).values["overrun_count"] == 1
    # stop: the final frame is an inactive command
    last = bus.sent[-1][1]
    assert last.arbitration_id == 0xA0 and reader.decode(last).values["cmd_active"] == 0


def test_stop_sends_a_final_inactive_command_after_active_ones(rig: Rig) -> None:
    rig.run(RECOVERY + 5)
    assert rig.decoded("REACHSTEER_Command")[-1]["cmd_active"] == 1
    rig.ctl.stop()
    final = rig.collect()
    assert [m.arbitration_id for m in final] == [0xA0]
    assert rig.decoded("REACHSTEER_Command", final)[0]["cmd_active"] == 0


def test_update_without_a_bus_reproduces_the_live_loop(models) -> None:
    """The replay path (receive + update at the logged times, no bus) against the live loop on the
    virtual bus (drain, step, publish) fed the same frames at the same ticks: equal outputs tick by
    tick; and the last tick, ACTIVE, matches the independent reference of eqs 8-11."""
    car = Vehicle()
    log: list[tuple[float, list[can.Message]]] = []
    for k in range(RECOVERY + 20):
        car.values["DRIVER_Input"]["delta_d_rad"] = 0.005 * (k % 7)
        log.append((k * 0.01, (car.warm_up() if k == 0 else []) + car.frames(k)))
    live = Rig(models, config(), warm=False)
    try:
        live.vehicle.silent = set(REQUIRED_INPUTS)  # only the logged frames go on the bus
        live_outs = [live.tick(extra=frames) for _, frames in log]
    finally:
        live.close()
    ctl = Controller(config(), models, None, clock=FakeClock())
    replayed = []
    for t, frames in log:
        for m in frames:
            ctl.receive(m, t)
        replayed.append(ctl.update(t))
    assert replayed == live_outs
    last = replayed[-1]
    assert last.mode is Mode.ACTIVE
    ref = reference(car.values, ctl.config.authority)
    for key in ("vh", "caa", "cai", "gamma"):
        assert getattr(last, key) == pytest.approx(ref[key], abs=2e-5), key


# -- obstacle velocity and friction as network inputs (issue 10) ----------------------------

# V_h over today's inputs: the fixture's pose weights plus obstacle velocity and friction.
_W_NEW = np.concatenate([om.W_VH, [-0.2, 3.0]])  # VH_FEATURES order: ..., obstacle_vx_mps, friction_mu


@pytest.fixture(scope="module")
def moving_models(tmp_path_factory):
    d = om.write_models(tmp_path_factory.mktemp("moving"), om.vh_linear(_W_NEW, om.C_VH, state=VH_FEATURES),
                        om.qh_quadratic(_W_NEW, om.C_VH, np.concatenate([om.W_OPT, [0.0, 0.0]]), om.K_DELTA,
                                        state=VH_FEATURES))  # fmt: skip
    return load_models(d, require_policy=False)


def _vh_new(values: dict[str, dict[str, float]], mu: float) -> float:
    s = reference(values, config().authority)["s"]
    return float(s @ om.W_VH + om.C_VH + _W_NEW[8] * values["PERCEPTION_ObstacleMotion"]["obstacle_vx_mps"]
                 + _W_NEW[9] * mu)  # fmt: skip


def test_obstacle_velocity_and_friction_reach_the_networks(moving_models) -> None:
    r = make_rig(moving_models, models={"action_source": "reachability"})
    try:
        r.vehicle.values["PERCEPTION_ObstacleMotion"]["obstacle_vx_mps"] = 6.0
        r.vehicle.values["ESC_Friction"]["friction_mu"] = 0.78
        out = r.run(RECOVERY + 10)[-1]
        assert out.faults == FaultFlags.NONE
        assert out.vh == pytest.approx(_vh_new(r.vehicle.values, 0.78), abs=2e-5)
        r.vehicle.values["ESC_Friction"]["friction_valid"] = 0  # the estimator has no estimate: nominal mu
        out = r.run(12)[-1]
        nominal = r.ctl.config.models.nominal_friction_mu
        assert out.faults == FaultFlags.NONE and out.vh == pytest.approx(_vh_new(r.vehicle.values, nominal), abs=2e-5)
    finally:
        r.close()


def test_a_car_without_a_friction_estimator_uses_the_nominal_mu(moving_models) -> None:
    r = Rig(moving_models, config(models={"action_source": "reachability", "nominal_friction_mu": 0.9}),
            silent={"ESC_Friction"})
    try:
        out = r.run(RECOVERY + 10)[-1]
        assert out.mode is Mode.ACTIVE and out.faults == FaultFlags.NONE
        assert out.vh == pytest.approx(_vh_new(r.vehicle.values, 0.9), abs=2e-5)
    finally:
        r.close()


@pytest.mark.parametrize("name", ["PERCEPTION_ObstacleMotion", "ESC_Friction"])
def test_a_lost_obstacle_motion_or_friction_estimate_is_an_input_fault(moving_models, name: str) -> None:
    """Once the estimator has spoken, its silence is a timeout like any input's; the motion
    frame is required from the start because the networks take the obstacle's velocity."""
    r = make_rig(moving_models, models={"action_source": "reachability"})
    try:
        assert r.run(RECOVERY + 2)[-1].mode is Mode.ACTIVE
        r.vehicle.silent.add(name)
        outs = r.run(r.vehicle.every[name] * (r.ctl.config.monitor.timeout_cycles + 2))
        assert outs[-1].mode is Mode.FAULT and outs[-1].faults & FaultFlags.INPUT_TIMEOUT
    finally:
        r.close()


def test_models_without_the_new_inputs_do_not_need_their_frames(models) -> None:
    r = Rig(models, config(), silent={"PERCEPTION_ObstacleMotion", "ESC_Friction"})
    try:
        assert r.run(RECOVERY + 5)[-1].mode is Mode.ACTIVE
    finally:
        r.close()


def test_a_motion_frame_of_another_obstacle_is_inconsistent(moving_models) -> None:
    r = make_rig(moving_models, models={"action_source": "reachability"})
    try:
        assert r.run(RECOVERY + 2)[-1].mode is Mode.ACTIVE
        r.vehicle.values["PERCEPTION_ObstacleMotion"]["obstacle_id"] = 9
        outs = r.run(40)
        assert outs[-1].faults & FaultFlags.INPUT_INVALID
    finally:
        r.close()


# -- the DBC's value tables against the code's copies ---------------------------------------


@pytest.mark.parametrize(
    ("line", "edited", "table", "value"),
    [
        ('VAL_ 176 sbw_status 0 "INIT" 1 "DRIVER" 2 "COMMAND" 3 "FAULT" ;',
         'VAL_ 176 sbw_status 0 "INIT" 1 "DRIVER" 2 "FAULT" 3 "COMMAND" ;', "SBW_Feedback.sbw_status", 2),
        ('VAL_ 176 sbw_status 0 "INIT" 1 "DRIVER" 2 "COMMAND" 3 "FAULT" ;',
         'VAL_ 176 sbw_status 0 "INIT" 1 "DRIVER" 2 "COMMAND" ;', "SBW_Feedback.sbw_status", 3),
        ('VAL_ 768 mode 0 "OFF" 1 "STANDBY" 2 "ACTIVE" 3 "FAULT" ;',
         'VAL_ 768 mode 0 "OFF" 1 "ACTIVE" 2 "STANDBY" 3 "FAULT" ;', "REACHSTEER_Status.mode", 1),
    ],
)
def test_a_dbc_value_table_that_differs_from_the_code_refuses_to_start(models, tmp_path: Path, line, edited, table,
                                                                        value) -> None:
    from controller.can import DbcContractError
    from controller.resources import dbc_path

    text = dbc_path().read_text(encoding="cp1252")
    assert line in text
    path = tmp_path / "edited.dbc"
    path.write_text(text.replace(line, edited), encoding="cp1252")
    with pytest.raises(DbcContractError, match=rf"{table}.*value {value}\b"):
        Controller(config(dbc=str(path)), models, None, clock=FakeClock())


def test_the_shipped_dbc_value_tables_match_the_code(models) -> None:
    from controller.loop import SBW_FOLLOWS, SbwStatus

    ctl = Controller(config(), models, None, clock=FakeClock())
    assert dict(ctl.codec.spec("SBW_Feedback").signals["sbw_status"].choices) == {s.value: s.name for s in SbwStatus}
    assert dict(ctl.codec.spec("REACHSTEER_Status").signals["mode"].choices) == {m.value: m.name for m in Mode}
    assert set(SBW_FOLLOWS) == {SbwStatus.DRIVER, SbwStatus.COMMAND}


def test_a_flooded_bus_cannot_starve_the_loop(models) -> None:
    """More frames queued than the per-tick cap: each tick drains exactly the cap, says so once
    in a while (drain_capped), and still computes and sends its frames; the backlog is worked
    off over the next ticks, and the controller's inputs stay valid behind the flood."""
    events: list[tuple[str, dict]] = []

    class Log:
        def __getattr__(self, level):
            return lambda event, **kw: events.append((event, kw))

    r = Rig(models, config(loop={"max_frames_per_tick": 16}), logger=Log())
    try:
        r.run(RECOVERY + 3)
        junk = [can.Message(arbitration_id=0x5FF, is_extended_id=False, data=bytes(8)) for _ in range(100)]
        for m in junk:
            r.car.send(m)
        before = r.ctl.frames_drained
        out = r.tick()
        assert r.ctl.frames_drained - before == 16  # the cap, not the 100 + 5 queued
        assert len(r.decoded("REACHSTEER_Command")) == RECOVERY + 4  # the tick still sent its command
        r.ctl.events.flush()
        assert any(e == "drain_capped" and kw.get("frames") == 16 for e, kw in events)
        outs = r.run(8)  # 105 frames behind, 16 a tick: the backlog is gone after 7 ticks
        assert r.car.recv(timeout=0) is None
        assert all(o.mode in (Mode.ACTIVE, Mode.FAULT) for o in [out, *outs])
        assert r.run(RECOVERY + 10)[-1].mode is Mode.ACTIVE  # inputs valid again once drained
        assert r.ctl.frames_drained - before < 16 * (1 + 8 + RECOVERY + 10) + 1
    finally:
        r.close()


@pytest.mark.parametrize("hold", [True, False])
def test_the_argmin_follows_a_driver_further_out_on_its_side(models, hold: bool) -> None:
    """The fixture's Q_h = V_h + K (delta - delta_opt)^2 has one side (its ridge is the grid's far
    end) and, in this state, its best beyond the envelope's bound: the grid's edge. A driver 0.05 rad
    beyond delta_opt is followed by the argmin with its held side; `argmin_side_hold = false` is
    the plain grid argmin (the edge)."""
    rig = make_rig(models, models={"action_source": "reachability"}, filter={"argmin_side_hold": hold})
    try:
        d_opt = reference(rig.vehicle.values, rig.ctl.config.authority)["d_opt"]  # of the state alone
        bound = min(0.5, 8.0 * (2.8 / max(abs(rig.vehicle.values["INS_Motion"]["vx_mps"]), 2.0) ** 2 + 0.0035))
        assert abs(d_opt) > bound  # the side's best is the grid's edge: beyond it Q_h cannot tell angles apart
        d = d_opt + math.copysign(0.05, d_opt)
        rig.vehicle.values["DRIVER_Input"]["delta_d_rad"] = d  # from the first frame (a jump is implausible)
        out = rig.run(RECOVERY + 5)[-1]
        assert out.active and math.isfinite(out.u_m_rad)
        if hold:
            assert out.u_m_rad == pytest.approx(d, abs=1e-3)  # his own angle (as decoded from the bus)
        else:
            assert out.u_m_rad == pytest.approx(math.copysign(bound, d_opt), abs=1e-6)
            assert abs(out.u_m_rad - d) > 0.03
    finally:
        rig.close()
