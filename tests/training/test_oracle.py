import numpy as np
import pytest

from training.reach.oracle import FAMILIES, LibraryConfig, OracleConfig, RolloutOracle, inputs
from training.reach.shapes import Ellipse, TShape
from training.sim import vehicle
from training.sim.vehicle import VehicleParams

PARAMS = VehicleParams()
SMALL = OracleConfig(
    horizon_s=6.0,
    library=LibraryConfig(
        amplitude_multiples=(0.75, 1.0, 1.5, 2.0), amplitude_end_stop_fractions=(1.0,), steer_rates_radps=(0.8, 1.5),
        counter_hold_s=(0.4, 0.8), brake_levels=(0.8, 1.3), brake_rise_s=(0.1,), brake_steer_levels=(0.5, 1.0),
        brake_then_s=(0.4,), steer_then_s=(0.5,),
    ),
)
ELLIPSE = Ellipse(8.0, 5.0)


def _direct_verdicts(oracle: RolloutOracle, states: np.ndarray) -> np.ndarray:
    """Reference: every manoeuvre simulated from each state's own pose, the definition applied literally."""
    n = len(states)
    ok = np.zeros(n, dtype=bool)
    for i, s in enumerate(states):
        lib = oracle.library(s[3])
        u = inputs(lib, oracle.config.dt_s, oracle.n_steps)
        x = np.tile(s, (len(lib), 1))
        worst = oracle.obstacle.h(x[:, 0], x[:, 1])
        passed = x[:, 0] > oracle.obstacle.x_max_m
        for k in range(oracle.n_steps):
            x = vehicle.step(x, u[:, k], PARAMS, oracle.config.dt_s, mu=oracle.mu)
            passed |= x[:, 0] > oracle.obstacle.x_max_m
            worst = np.where(passed, worst, np.maximum(worst, oracle.obstacle.h(x[:, 0], x[:, 1])))
        stopped = np.hypot(x[:, 3], x[:, 4]) < oracle.config.stop_speed_mps
        ok[i] = np.any((worst < 0) & (passed | stopped))
    return ok


def test_library_covers_every_family_and_the_physical_limits():
    o = RolloutOracle(ELLIPSE, PARAMS)
    for v in (8.0, 15.0):
        lib = o.library(v)
        assert {m.family for m in lib} == set(FAMILIES)
        u = inputs(lib, 0.01, 300)
        assert np.isclose(np.abs(u[..., 0]).max(), PARAMS.max_steer_rad)  # up to the end stop
        assert (u[..., 0] > 0).any() and (u[..., 0] < 0).any()  # both sides
        assert u[..., 1].min() < -0.9 * PARAMS.abs_force_fraction * 0.85 * PARAMS.mass_kg * 9.81 * PARAMS.wheel_radius_m
    assert len(o.library(8.0)) == len(o.library(15.0))
    # rate limits hold: the steer never moves faster than the fastest configured rate
    u = inputs(o.library(12.5), 0.01, 300)
    assert np.abs(np.diff(u[..., 0], axis=1)).max() <= max(o.config.library.steer_rates_radps) * 0.01 + 1e-12


def test_pose_invariance_shortcut_matches_direct_simulation():
    rng = np.random.default_rng(4)
    oracle = RolloutOracle(ELLIPSE, PARAMS, config=SMALL)
    # states near the CARS boundary, with non-zero side slip and yaw rate, two share a body state
    n = 14
    states = np.column_stack([
        rng.uniform(-22, -9, n), rng.uniform(-6, 6, n), rng.uniform(-0.15, 0.15, n),
        rng.choice([10.0, 13.0], n), rng.choice([0.0, 0.3], n), rng.choice([0.0, -0.1], n),
    ])
    res = oracle.evaluate(states)
    ref = _direct_verdicts(oracle, states)
    np.testing.assert_array_equal(res.avoidable, ref)
    assert 0 < res.avoidable.sum() < n  # the sample straddles the boundary, so the check has teeth
    assert np.all((res.witness >= 0) == res.avoidable)


def test_witness_manoeuvre_really_avoids_the_obstacle():
    oracle = RolloutOracle(ELLIPSE, PARAMS, config=SMALL)
    s = np.array([[-19.0, 0.5, 0.0, 12.5, 0.0, 0.0]])
    res = oracle.evaluate(s)
    assert res.avoidable[0]
    man = oracle.library(12.5)[res.witness[0]]
    u = inputs([man], oracle.config.dt_s, oracle.n_steps)[0]
    x = s[0].copy()
    for k in range(oracle.n_steps):
        x = vehicle.step(x, u[k], PARAMS, oracle.config.dt_s)
        if x[0] > ELLIPSE.x_max_m:
            break
        assert ELLIPSE.h(x[0], x[1]) < 0, (man.name, k)
    assert x[0] > ELLIPSE.x_max_m or np.hypot(x[3], x[4]) < oracle.config.stop_speed_mps


@pytest.mark.parametrize(
    ("state", "avoidable"),
    [
        ([-28.0, 0.0, 0.0, 8.0, 0.0, 0.0], True),  # far away: braking stops in ~4.7 m
        ([-5.0, 8.0, 0.0, 15.0, 0.0, 0.0], True),  # beside the obstacle: drive past
        ([9.0, 0.0, 0.0, 15.0, 0.0, 0.0], True),  # already past it
        ([-2.0, 1.0, 0.0, 12.5, 0.0, 0.0], False),  # inside
        ([-10.0, 0.0, 0.0, 15.0, 0.0, 0.0], False),  # 2 m before a 10 m wide obstacle at 15 m/s
        ([-8.5, 3.0, -0.3, 12.5, 0.0, 0.0], False),  # close and heading into it
    ],
)
def test_analytic_cases(state, avoidable):
    oracle = RolloutOracle(ELLIPSE, PARAMS, config=SMALL)
    assert oracle.evaluate(np.array([state])).avoidable[0] == avoidable


def test_in_front_of_a_wall_the_cars_starts_at_the_stopping_distance():
    # The T's 12 m cross-bar cannot be steered around from its centre line at 8 m/s, so the front
    # of the unsafe set must sit at the braking distance at the ABS limit (plus the brake's rise).
    wall = TShape()
    oracle = RolloutOracle(wall, PARAMS, config=SMALL)
    xs = np.arange(-16.0, -5.0, 0.1)
    v = 8.0
    st = np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs), np.full_like(xs, v), np.zeros((len(xs), 2))])
    unsafe = ~oracle.evaluate(st).avoidable
    front = xs[np.argmax(unsafe)]
    assert unsafe[np.argmax(unsafe):].all()  # one contiguous unsafe run up to the wall
    decel = PARAMS.abs_force_fraction * 0.85 * 9.81
    rise = min(SMALL.library.brake_rise_s) * min(1.0, 1.0 / max(SMALL.library.brake_levels))
    d_stop = v * v / (2 * decel) + 0.5 * v * rise
    assert front == pytest.approx(-5.0 - d_stop, abs=0.5)


def test_lower_friction_only_grows_the_unsafe_set():
    xs, ys = np.meshgrid(np.arange(-24.0, -6.0, 1.0), np.arange(-6.0, 6.1, 1.0), indexing="ij")
    st = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size), np.full(xs.size, 12.5), np.zeros((xs.size, 2))])
    hi = RolloutOracle(ELLIPSE, PARAMS, mu=0.9, config=SMALL).evaluate(st).avoidable
    lo = RolloutOracle(ELLIPSE, PARAMS, mu=0.75, config=SMALL).evaluate(st).avoidable
    assert np.all(hi | ~lo)  # avoidable at 0.75 implies avoidable at 0.9
    assert (hi & ~lo).sum() > 0


def test_bad_input_is_rejected():
    oracle = RolloutOracle(ELLIPSE, PARAMS, config=SMALL)
    with pytest.raises(ValueError, match=r"\[N, 6\]"):
        oracle.evaluate(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="non-finite"):
        oracle.evaluate(np.array([[np.nan, 0, 0, 10, 0, 0]]))
    with pytest.raises(ValueError, match="mu"):
        RolloutOracle(ELLIPSE, PARAMS, mu=0.0)


def test_following_a_lead_is_safe_and_a_hard_braking_lead_too_close_is_not():
    from training.reach.oracle import LeadMotion

    lead_env = Ellipse(5.0, 2.5)
    v = 12.5
    # CG 15 m behind the lead's envelope tip, both at 12.5 m/s: coasting behind it is an escape
    follow = np.array([[-(5.0 + 15.0), 0.0, 0.0, v, 0.0, 0.0]])
    cruising = RolloutOracle(lead_env, PARAMS, mu=0.85, config=SMALL, lead=LeadMotion(v))
    assert cruising.evaluate(follow).avoidable.all()
    # the same state against a static obstacle 15 m ahead at 12.5 m/s: only steering helps, and a
    # lead that stands at 2 m ahead at this speed cannot be avoided
    close = np.array([[-(5.0 + 2.0), 0.0, 0.0, v, 0.0, 0.0]])
    standing = RolloutOracle(lead_env, PARAMS, mu=0.85, config=SMALL, lead=LeadMotion(0.0))
    assert not standing.evaluate(close).avoidable.any()
    # a lead braking at 0.8 mu g right in front: braking as hard keeps the gap (an escape), from 2 m too
    braking = RolloutOracle(lead_env, PARAMS, mu=0.85, config=SMALL, lead=LeadMotion(v, 0.8 * 0.85 * 9.81))
    assert braking.evaluate(follow).avoidable.all()


def test_a_standing_lead_is_the_static_obstacle():
    from training.reach.oracle import LeadMotion

    rng = np.random.default_rng(2)
    states = np.column_stack([rng.uniform(-30, -8, 40), rng.uniform(-6, 6, 40), np.zeros(40), np.full(40, 12.0),
                              np.zeros((40, 2))])  # fmt: skip
    static = RolloutOracle(ELLIPSE, PARAMS, config=SMALL).evaluate(states).avoidable
    lead0 = RolloutOracle(ELLIPSE, PARAMS, config=SMALL, lead=LeadMotion(0.0)).evaluate(states).avoidable
    np.testing.assert_array_equal(static, lead0)


@pytest.mark.parametrize("lead_speed", [None, 0.0, 7.0, 12.0])
def test_graded_value_is_positive_exactly_where_the_verdict_is_unavoidable(lead_speed):
    from training.reach.oracle import LeadMotion

    rng = np.random.default_rng(5)
    n = 300
    ob = ELLIPSE if lead_speed is None else Ellipse(5.0, 2.5)
    x_lo = -26.0 if lead_speed is None else -9.0  # behind a moving lead the unsafe set is thin
    states = np.column_stack([
        rng.uniform(x_lo, 9, n), rng.uniform(-8, 8, n) * ob.b_m / 5.0, rng.uniform(-0.3, 0.3, n),
        rng.choice([9.0, 13.0], n), rng.choice([0.0, 0.3], n), rng.choice([0.0, -0.1], n),
    ])
    lead = None if lead_speed is None else LeadMotion(lead_speed)
    oracle = RolloutOracle(ob, PARAMS, config=SMALL, lead=lead)
    free = ob.h(states[:, 0], states[:, 1]) < 0.0
    verdict = oracle.evaluate(states).avoidable
    value = oracle.value(states)
    assert 5 < (~verdict & free).sum() and 10 < verdict.sum()  # both sides are sampled
    np.testing.assert_array_equal(value[free] > 0.0, ~verdict[free])
    # an upper bound of the reachability value: never below h itself, and bounded by the clip and 1
    assert np.all(value >= np.maximum(ob.h(states[:, 0], states[:, 1]), -20.0) - 1e-12)
    assert np.all((value >= -20.0) & (value <= 1.0))


def test_graded_value_grows_along_the_approach_and_is_mirror_symmetric():
    oracle = RolloutOracle(ELLIPSE, PARAMS, config=SMALL)
    xs = np.arange(-30.0, -8.0, 1.0)
    line = np.column_stack([xs, np.full_like(xs, 0.5), np.full_like(xs, 0.05), np.full_like(xs, 12.5),
                            np.full_like(xs, 0.2), np.full_like(xs, 0.05)])
    mirrored = line * np.array([1, -1, -1, 1, -1, -1])
    v, vm = oracle.value(line), oracle.value(mirrored)
    assert np.all(np.diff(v) >= -1e-9)  # closer to the obstacle: never safer
    assert v[0] < -1.0 < 0.0 < v[-1]
    np.testing.assert_allclose(v, vm, atol=1e-9)  # the library is left-right symmetric
