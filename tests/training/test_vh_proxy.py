import numpy as np
import pytest

from controller.geometry import VH_FEATURES, h_ellipse
from training.sim.vh_proxy import GeometricVh, penetration

A, B = 8.0, 5.0


def feats(x, y, yaw=0.0, vx=12.5, vy=0.0, a=A, b=B):
    return np.array([x, y, yaw, vx, vy, 0.0, a, b, 0.0, 0.85], dtype=float)  # static obstacle, mu input unused


def simulated_best_clearance(f, mu, n_angles, dt=1e-3):
    """Time-step every manoeuvre of the proxy's fan (constant acceleration at angle alpha from
    full braking to full swerve, in the frame of the initial velocity) with explicit Euler and
    return, per state, the largest over manoeuvres of the smallest clearance along the path."""
    x, y, yaw, vx, vy, _, a, b = (f[:, i, None] for i in range(8))
    alpha = np.linspace(0.0, np.pi / 2, n_angles)
    alpha = np.concatenate([alpha, alpha[1:]])
    side = np.concatenate([np.ones(n_angles), -np.ones(n_angles - 1)])
    g = mu * 9.81
    course = yaw + np.arctan2(vy, vx)
    dx, dy = np.cos(course), np.sin(course)
    px, py = x + 0 * alpha, y + 0 * alpha
    v_along, v_lat = np.hypot(vx, vy) + 0 * alpha, 0 * px
    worst = penetration(px, py, a, b)
    active = np.ones_like(px, dtype=bool)
    for _ in range(8000):
        v_along = v_along - g * np.cos(alpha) * dt
        active &= (v_along > 0.0) & (px * dx + py * dy <= np.maximum(a, b))
        if not active.any():
            break
        v_lat = v_lat + side * g * np.sin(alpha) * dt
        px = np.where(active, px + (v_along * dx - v_lat * dy) * dt, px)
        py = np.where(active, py + (v_along * dy + v_lat * dx) * dt, py)
        worst = np.maximum(worst, penetration(px, py, a, b))
    return np.max(-worst, axis=1)


def test_sign_agrees_with_time_stepped_manoeuvres():
    rng = np.random.default_rng(3)
    proxy = GeometricVh(mu=0.8)
    n = 200
    f = np.stack(
        [feats(*v) for v in zip(rng.uniform(-35, 4, n), rng.uniform(-7, 7, n), rng.normal(0, 0.15, n),
                                 rng.uniform(4, 15, n), rng.normal(0, 0.3, n))]
    )  # fmt: skip
    vh = proxy(f)
    keep = (np.abs(vh) > 0.3) & (vh > proxy.vh_min) & (vh < proxy.vh_max)  # not the boundary or clipped ends
    assert keep.sum() >= 60
    clearance = simulated_best_clearance(f[keep], 0.8, proxy.n_angles)
    np.testing.assert_array_equal(np.sign(clearance), -np.sign(vh[keep]))
    np.testing.assert_allclose(clearance, -vh[keep] / proxy.scale_per_m, atol=0.15)


def test_straight_approach_rises_through_zero_and_appearance_is_in_the_interesting_range():
    for mu in (0.75, 0.85, 0.9):
        proxy = GeometricVh(mu=mu)
        xs = np.linspace(-40.0, -9.0, 63)
        vh = proxy(np.stack([feats(x, 0.0) for x in xs]))
        assert np.all(np.diff(vh) >= -1e-9)  # never safer while closing in
        assert vh[0] == proxy.vh_min and vh[-1] > 0.0
        appear = float(proxy(feats(-23.0, 0.0)))  # 8x5 obstacle, edge 15 m ahead at 12.5 m/s
        assert -20.0 < appear < -10.0
        # more friction: safer
    assert GeometricVh(mu=0.9)(feats(-20.0, 0.0)) < GeometricVh(mu=0.75)(feats(-20.0, 0.0))


def test_inside_standing_passed_and_symmetric():
    proxy = GeometricVh()
    inside = feats(-2.0, 1.0, vx=0.0)
    assert h_ellipse(-2.0, 1.0, A, B) > 0
    assert proxy(inside) == pytest.approx(2.0 * penetration(-2.0, 1.0, A, B)) and proxy(inside) > 0
    standing_outside = feats(-12.0, 0.0, vx=0.0)
    assert proxy(standing_outside) == pytest.approx(2.0 * -4.0)  # 4 m clearance, nowhere to go
    leaving = feats(12.0, 0.0, vx=12.5)  # behind the obstacle, driving away
    assert proxy(leaving) == pytest.approx(2.0 * -4.0)
    f = feats(-18.0, 1.5, 0.1, 11.0, 0.4)
    mirrored = f * np.array([1, -1, -1, 1, -1, -1, 1, 1, 1, 1])
    assert proxy(mirrored) == pytest.approx(proxy(f))


def test_batched_and_per_episode_friction():
    f = np.stack([feats(-20.0, 0.0)] * 4).reshape(2, 2, len(VH_FEATURES))
    mu = np.array([[0.75, 0.9], [0.75, 0.9]])
    out = GeometricVh(mu=mu)(f)
    assert out.shape == (2, 2)
    assert out[0, 0] == pytest.approx(float(GeometricVh(mu=0.75)(f[0, 0])))
    assert out[1, 1] == pytest.approx(float(GeometricVh(mu=0.9)(f[0, 0])))


@pytest.mark.parametrize(
    "kwargs, match",
    [({"mu": -0.1}, "mu"), ({"scale_per_m": 0.0}, "scale_per_m"), ({"vh_min": 1.0}, "vh_min"), ({"n_angles": 1}, "n_angles")],
)
def test_bad_configuration_is_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GeometricVh(**kwargs)


def test_bad_features_are_rejected():
    with pytest.raises(ValueError, match="last dimension"):
        GeometricVh()(np.zeros(7))
    with pytest.raises(ValueError, match="broadcast"):
        GeometricVh(mu=np.array([0.8, 0.9]))(np.zeros((3, 10)))
