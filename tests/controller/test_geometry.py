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
