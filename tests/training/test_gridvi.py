import math

import numpy as np
import pytest
from pydantic import ValidationError

from training.reach.gridvi import ReducedModel, ValueGrid, value_iteration
from training.reach.shapes import Ellipse, TShape

MODEL = ReducedModel(mu=0.85, wheelbase_m=2.8, max_steer_rad=0.6)


def test_transition_is_exact_for_lines_arcs_and_stops():
    acts = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 5.0], [-0.5, 3.0]])
    dx, dy, yaw1, v1 = MODEL.transition(np.array([0.3]), np.array([10.0]), acts, 0.1)
    # straight, no braking: v dt along the heading
    assert dx[0, 0] == pytest.approx(math.cos(0.3)) and dy[0, 0] == pytest.approx(math.sin(0.3))
    # full lateral at 10 m/s: curvature mu g / v^2, the end point lies on the circle of radius 1/kappa
    kappa = 0.85 * 9.81 / 100.0
    centre = np.array([-math.sin(0.3), math.cos(0.3)]) / kappa
    assert np.hypot(dx[0, 1] - centre[0], dy[0, 1] - centre[1]) == pytest.approx(1.0 / kappa, rel=1e-9)
    assert yaw1[0, 1] - 0.3 == pytest.approx(kappa * 1.0)
    # braking at 5 m/s^2: s = v dt - d dt^2 / 2
    assert np.hypot(dx[0, 2], dy[0, 2]) == pytest.approx(10 * 0.1 - 0.5 * 5.0 * 0.01)
    assert v1[0, 2] == pytest.approx(9.5)
    # stop inside the step: s = v^2 / (2 d), v' = 0
    dx, dy, _, v1 = MODEL.transition(np.array([0.0]), np.array([0.2]), acts, 0.1)
    assert dx[0, 2] == pytest.approx(0.04 / 10.0) and v1[0, 2] == 0.0
    # friction circle: braking at 3 m/s^2 leaves sqrt((mu g)^2 - 9) laterally, half of it used
    dx, dy, yaw1, _ = MODEL.transition(np.array([0.0]), np.array([10.0]), acts, 0.1)
    s = 10 * 0.1 - 0.5 * 3.0 * 0.01
    assert yaw1[0, 3] == pytest.approx(-0.5 * math.sqrt((0.85 * 9.81) ** 2 - 9.0) / 100.0 * s)


def test_steering_end_stop_bounds_the_curvature_at_low_speed():
    _, _, yaw1, _ = MODEL.transition(np.array([0.0]), np.array([2.0]), np.array([[1.0, 0.0]]), 0.1)
    assert yaw1[0, 0] == pytest.approx(math.tan(0.6) / 2.8 * 0.2)


def _straight_only() -> ReducedModel:
    return ReducedModel(mu=0.85, wheelbase_m=2.8, max_steer_rad=0.6, lateral_fractions=(0.0,), decel_fractions=(0.0,))


@pytest.mark.parametrize("gamma", [1.0, 0.95])
def test_uncontrolled_motion_matches_the_backward_recursion(gamma):
    # v dt = grid step, so every successor is a node: the grid VI must equal the operator applied
    # exactly along the path, computed here independently by a backward recursion.
    ob = Ellipse(4.0, 3.0)
    grid = ValueGrid(x_range_m=(-16.0, 8.0), y_range_m=(-6.0, 6.0), xy_step_m=0.5, yaw_max_rad=0.2, yaw_step_rad=0.1,
                     v_levels_mps=(0.0, 5.0))
    gv = value_iteration(ob, _straight_only(), grid, gamma, dt_s=0.1, tol=1e-12, max_sweeps=200)
    assert gv.converged
    for y in (0.0, 1.5, 2.5, 4.0):
        xs = np.arange(-16.0, 8.0 + 0.5 + 2 * 0.5, 0.5)  # path beyond the domain edge: V = h there
        h = ob.h(xs, y)
        v = np.empty_like(h)
        v[-1] = h[-1]
        for k in range(len(xs) - 2, -1, -1):
            v[k] = (1 - gamma) * h[k] + gamma * max(h[k], v[k + 1])
        inside = xs <= 8.0
        got = gv(xs[inside], np.full(inside.sum(), y), 0.0, 5.0)
        np.testing.assert_allclose(got, v[inside], atol=1e-9)


def test_braking_only_front_of_the_cars_is_the_stopping_distance():
    # a wide wall (ellipse 3 x 40 m) cannot be steered around; braking at 0.9 mu g stops in v^2 / (2 d)
    ob = Ellipse(3.0, 40.0)
    model = ReducedModel(mu=0.85, wheelbase_m=2.8, max_steer_rad=0.6, lateral_fractions=(0.0,), decel_fractions=(1.0,))
    grid = ValueGrid(x_range_m=(-24.0, -2.0), y_range_m=(-2.0, 2.0), xy_step_m=0.25, yaw_max_rad=0.1,
                     yaw_step_rad=0.1, v_levels_mps=tuple(float(v) for v in np.arange(0.0, 12.01, 0.25)))
    gv = value_iteration(ob, model, grid, 1.0, dt_s=0.1, tol=1e-9)
    d = 0.9 * 0.85 * 9.81
    xs = np.arange(-24.0, -3.0, 0.05)
    for v in (6.0, 10.0, 12.0):
        unsafe = gv(xs, np.zeros_like(xs), 0.0, v) > 0.0
        front = xs[np.argmax(unsafe)]
        assert front == pytest.approx(-3.0 - v * v / (2 * d), abs=0.3), v


@pytest.fixture(scope="module")
def ellipse_vi():
    grid = ValueGrid(x_range_m=(-30.0, 12.0), y_range_m=(-10.0, 10.0), xy_step_m=1.0, yaw_step_rad=0.1,
                     v_levels_mps=tuple(float(v) for v in np.arange(0.0, 16.01, 1.0)))
    return value_iteration(Ellipse(8.0, 5.0), MODEL, grid, 1.0, dt_s=0.1, tol=1e-5)


def test_value_properties_on_the_ellipse(ellipse_vi):
    gv = ellipse_vi
    assert gv.converged
    x, y = np.meshgrid(np.arange(-30.0, 12.1, 1.0), np.arange(-10.0, 10.1, 1.0), indexing="ij")
    for v in (0.0, 8.0, 15.0):
        val = gv(x.ravel(), y.ravel(), 0.0, v)
        h = Ellipse(8.0, 5.0).h(x.ravel(), y.ravel())
        assert np.all(val >= h - 1e-9)  # γ = 1: the worst future is at least as bad as now
        assert np.all(val[h > 0] > 0)  # inside: unavoidable
    assert gv(-28.0, 0.0, 0.0, 8.0) < 0  # far away: brake in time
    assert gv(-5.0, 9.0, 0.0, 15.0) < 0  # beside it: drive past
    assert gv(-10.0, 0.0, 0.0, 15.0) > 0  # 2 m before a 10 m wide obstacle at 15 m/s
    assert gv(-10.0, 0.0, 0.0, 0.0) < 0  # standing still outside is safe
    # faster is never safer in front of the obstacle
    xs = np.arange(-30.0, -8.0, 1.0)
    counts = [(gv(xs, np.zeros_like(xs), 0.0, v) > 0).sum() for v in (4.0, 8.0, 12.0, 16.0)]
    assert counts == sorted(counts) and counts[-1] > counts[0]


def test_vh_fn_interface(ellipse_vi):
    f = np.array([[-28.0, 0.0, 0.0, 8.0, 0.0, 0.0, 8.0, 5.0, 0.0, 0.85], [-10.0, 0.0, 0.0, 15.0, 0.0, 0.0, 8.0, 5.0, 0.0, 0.85]])
    v = ellipse_vi.vh_fn(f)
    assert v.shape == (2,) and v[0] < 0 < v[1]
    with pytest.raises(ValueError, match="vy_mps"):
        ellipse_vi.vh_fn(np.array([[0.0, 0.0, 0.0, 8.0, 0.5, 0.0, 8.0, 5.0, 0.0, 0.85]]))
    with pytest.raises(ValueError, match="obstacle_a_m"):
        ellipse_vi.vh_fn(np.array([[0.0, 0.0, 0.0, 8.0, 0.0, 0.0, 6.5, 4.5, 0.0, 0.85]]))
    with pytest.raises(ValueError, match=r"\[N, 10\]"):
        ellipse_vi.vh_fn(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="speed"):
        ellipse_vi(0.0, 0.0, 0.0, 30.0)


def test_t_shape_h():
    t = TShape()
    assert t.h(-4.0, 0.0) == pytest.approx(1.0)  # centre of the cross-bar
    assert t.h(-5.0, 3.0) == pytest.approx(0.0)  # its front face
    assert t.h(1.0, 0.0) == pytest.approx(1.0)  # centre of the stem
    assert t.h(1.0, 3.0) < 0 and t.h(-4.0, 7.0) < 0
    assert t.x_max_m == pytest.approx(5.0) and t.semi_axes_m is None


def test_config_errors_name_the_field():
    with pytest.raises(ValidationError, match="v_levels_mps"):
        ValueGrid(v_levels_mps=(1.0, 2.0))
    with pytest.raises(ValidationError, match="mu"):
        ReducedModel(mu=-1.0, wheelbase_m=2.8, max_steer_rad=0.6)
    with pytest.raises(ValueError, match="gamma"):
        value_iteration(Ellipse(8, 5), MODEL, ValueGrid(), 1.5, 0.1)
    with pytest.raises(ValueError, match="a_m"):
        Ellipse(0.0, 5.0)


def test_a_thin_wall_cannot_be_jumped_between_decision_steps():
    # 0.6 m thick wall, 1.6 m per 0.1 s step: only the in-step path samples see every crossing
    wall = Ellipse(0.3, 20.0)
    grid = ValueGrid(x_range_m=(-10.0, 4.0), y_range_m=(-2.0, 2.0), xy_step_m=0.25, yaw_max_rad=0.1, yaw_step_rad=0.1,
                     v_levels_mps=(0.0, 16.0))
    xs = np.arange(-9.0, -0.5, 0.25)
    with_samples = value_iteration(wall, _straight_only(), grid, 1.0, 0.1, path_samples=7)
    assert np.all(with_samples(xs, np.zeros_like(xs), 0.0, 16.0) > 0.0)
    decision_states_only = value_iteration(wall, _straight_only(), grid, 1.0, 0.1, path_samples=0)
    assert np.any(decision_states_only(xs, np.zeros_like(xs), 0.0, 16.0) < 0.0)
