import numpy as np
import pytest

from controller.geometry import (
    QH_FEATURES,
    STATE_FEATURES,
    VH_FEATURES,
    h_ellipse,
    obstacle_frame_velocity,
    state_features,
    to_obstacle_frame,
    vh_features,
)


def test_h_sign_follows_definition_1():
    assert h_ellipse(0.0, 0.0, 8.0, 5.0) == pytest.approx(1.0)
    assert h_ellipse(8.0, 0.0, 8.0, 5.0) == pytest.approx(0.0)
    assert h_ellipse(0.0, 5.0, 8.0, 5.0) == pytest.approx(0.0)
    assert h_ellipse(-23.0, 0.0, 8.0, 5.0) < 0.0


def test_obstacle_frame_rotation_round_trip():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 6)) * [20, 20, 1, 5, 1, 0.5]
    c = rng.normal(size=(50, 2)) * 20
    psi = rng.uniform(-np.pi, np.pi, size=50)
    rel = to_obstacle_frame(x, c, psi)
    # distance to the centre and body velocities are frame-invariant
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), np.hypot(*(x[:, :2] - c).T))
    np.testing.assert_allclose(rel[:, 3:], x[:, 3:])
    # a point on the rotated major axis lands on the x axis
    on_axis = np.column_stack([c[:, 0] + 3 * np.cos(psi), c[:, 1] + 3 * np.sin(psi), psi, *np.zeros((3, 50))])
    rel_axis = to_obstacle_frame(on_axis, c, psi)
    np.testing.assert_allclose(rel_axis[:, :3], np.column_stack([np.full(50, 3.0), np.zeros(50), np.zeros(50)]), atol=1e-12)


def test_feature_vector_order():
    x = np.array([1.0, 2.0, 0.1, 12.5, 0.2, 0.05])
    f = vh_features(x, [11.0, 2.0], 0.0, 8.0, 5.0, obstacle_vx_mps=9.0, friction_mu=0.8)
    assert f.shape == (len(VH_FEATURES),)
    np.testing.assert_allclose(f, [-10.0, 0.0, 0.1, 12.5, 0.2, 0.05, 8.0, 5.0, 9.0, 0.8])
    assert QH_FEATURES[: len(VH_FEATURES)] == VH_FEATURES
    s = state_features(x, [11.0, 2.0], 0.0, 8.0, 5.0, (9.0, -0.5), 0.8)
    np.testing.assert_allclose(s, [-10.0, 0.0, 0.1, 12.5, 0.2, 0.05, 8.0, 5.0, 9.0, -0.5, 0.8])
    # every V_h input is a column of the runtime's state vector, with the same value
    np.testing.assert_array_equal(f, s[[STATE_FEATURES.index(n) for n in VH_FEATURES]])


def test_obstacle_velocity_in_its_own_frame():
    # a car heading 90 deg (along global +Y) at 10 m/s moves along its own major axis
    vx, vy = obstacle_frame_velocity(0.0, 10.0, np.pi / 2)
    assert vx == pytest.approx(10.0) and vy == pytest.approx(0.0, abs=1e-12)
    vx, vy = obstacle_frame_velocity(3.0, 4.0, 0.0)
    assert (vx, vy) == (3.0, 4.0)


@pytest.mark.parametrize("out_dtype", [np.float64, np.float32])
def test_features_written_into_a_reused_buffer_equal_a_fresh_computation(out_dtype) -> None:
    """The loop writes each tick's features into one pre-allocated buffer: same values, nothing stale."""
    rng = np.random.default_rng(3)
    out = np.full(len(STATE_FEATURES), np.nan, dtype=out_dtype)
    for _ in range(50):
        x = rng.normal(size=6) * [100, 100, 4, 20, 2, 1]
        c, psi, a, b = rng.normal(size=2) * 100, float(rng.uniform(-7, 7)), float(rng.uniform(1, 9)), 1.0
        vel, mu = tuple(rng.normal(size=2) * 10), float(rng.uniform(0.7, 0.95))
        fresh = state_features(x, c, psi, a, b, vel, mu)
        assert state_features(tuple(x), tuple(c), psi, a, b, vel, mu, out=out) is out
        assert fresh.dtype == np.float64 and fresh.shape == out.shape
        np.testing.assert_array_equal(out, fresh.astype(out_dtype))  # exactly: one rounding either way
    batch = rng.normal(size=(7, 6))
    out_batch = np.empty((7, len(VH_FEATURES)))
    kw = {"obstacle_vx_mps": 4.0, "friction_mu": 0.9}
    vh_features(batch, [1.0, 2.0], 0.3, 8.0, 5.0, out=out_batch, **kw)
    np.testing.assert_array_equal(out_batch, vh_features(batch, [1.0, 2.0], 0.3, 8.0, 5.0, **kw))
    np.testing.assert_array_equal(to_obstacle_frame(batch, [1.0, 2.0], 0.3, out=np.empty((7, 6))),
                                  to_obstacle_frame(batch, [1.0, 2.0], 0.3))


def test_h_rate_matches_a_finite_difference():
    from controller.geometry import h_ellipse_rate

    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(2, 100)) * 10
    vx, vy = rng.normal(size=(2, 100)) * 5
    dt = 1e-6
    numeric = (h_ellipse(x + vx * dt, y + vy * dt, 8.0, 5.0) - h_ellipse(x - vx * dt, y - vy * dt, 8.0, 5.0)) / (2 * dt)
    np.testing.assert_allclose(h_ellipse_rate(x, y, vx, vy, 8.0, 5.0), numeric, rtol=1e-6, atol=1e-8)


def test_the_nearest_frame_describes_the_same_obstacle_with_its_x_axis_along_the_car():
    """Four descriptions of one ellipse (the heading turned by quarter turns, the semi-axes swapped for
    odd ones): the nearest to the car's heading gives the same h everywhere and the same velocity over
    the ground, with the relative yaw within a quarter of a half turn."""
    import math

    from controller.geometry import ObstacleFrame, nearest_frame

    rng = np.random.default_rng(7)
    for _ in range(500):
        psi, yaw_o = rng.uniform(-math.pi, math.pi, 2)
        a, b = rng.uniform(1.0, 9.0, 2)
        vel = tuple(rng.uniform(-12.0, 12.0, 2))
        x = np.array([*rng.uniform(-25.0, 25.0, 2), psi, 11.0, 0.2, 0.1])
        centre = tuple(rng.uniform(-5.0, 5.0, 2))
        got = nearest_frame(psi, ObstacleFrame(yaw_o, a, b, vel))
        before, after = (state_features(x, centre, f.yaw_rad, f.a_m, f.b_m, f.vel_mps, 0.8)
                         for f in (ObstacleFrame(yaw_o, a, b, vel), got))  # fmt: skip
        assert abs(after[2]) <= math.pi / 4 + 1e-12
        assert h_ellipse(after[0], after[1], got.a_m, got.b_m) == pytest.approx(h_ellipse(before[0], before[1], a, b), abs=1e-9)
        ground = [obstacle_frame_velocity(*f.vel_mps, -f.yaw_rad) for f in (ObstacleFrame(yaw_o, a, b, vel), got)]
        np.testing.assert_allclose(np.ravel(ground[0]), np.ravel(ground[1]), atol=1e-9)
        assert sorted((got.a_m, got.b_m)) == sorted((a, b))
    # an oncoming car reported along its own heading: the same car, x along ours, driving at us (vx < 0)
    oncoming = nearest_frame(0.0, ObstacleFrame(math.pi, 2.5, 1.2, (10.0, 0.0)))
    assert oncoming.yaw_rad == pytest.approx(0.0, abs=1e-12) and oncoming.vel_mps == (-10.0, -0.0)
    # a truck across the lane, its heading the major axis: the lane-aligned description, axes swapped
    across = nearest_frame(0.0, ObstacleFrame(math.pi / 2, 8.0, 3.0, (0.0, 0.0)))
    assert across.yaw_rad == pytest.approx(0.0, abs=1e-12) and (across.a_m, across.b_m) == (3.0, 8.0)
    aligned = ObstacleFrame(0.2, 8.0, 5.0, (1.0, 0.0))
    assert nearest_frame(0.1, aligned) is aligned  # already the nearest: as given
    assert nearest_frame(math.nan, aligned) is aligned and nearest_frame(3.0, aligned._replace(yaw_rad=math.inf)).a_m == 8.0
