"""Kinematics (eqs. 1-2), sensing graph and B-splines against independent computations."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from planner import model, spline


def test_zoh_propagation_matches_ode_integration_of_eq1():
    rng = np.random.default_rng(0)
    q0 = rng.normal(size=(3, 4))
    u = rng.uniform(-1, 1, size=(5, 3, 4))
    dt = 0.4
    exact = model.propagate_global(q0, u, dt)
    q = q0.copy()
    for k in range(5):
        sol = solve_ivp(lambda t, y: model.global_rate(y.reshape(3, 4), u[k]).ravel(),
                        (0, dt), q.ravel(), rtol=1e-11, atol=1e-12)
        q = sol.y[:, -1].reshape(3, 4)
        assert np.allclose(exact[k + 1], q, atol=1e-8)


def test_leader_frame_rate_is_derivative_of_leader_frame_state():
    """Eq. (2) against a central difference of x(t) built from the global motion (eq. 1)."""
    rng = np.random.default_rng(1)
    q0 = rng.normal(size=(3, 4))
    u = rng.uniform(-1, 1, size=(3, 4))
    h = 1e-5
    x_plus = model.leader_frame_state(model.propagate_global(q0, u[None], h)[1])
    # a backward step: propagating with -u over +h is the time reversal of eq. (1)
    x_minus = model.leader_frame_state(model.propagate_global(q0, -u[None], h)[1])
    fd = (x_plus - x_minus) / (2 * h)
    x0 = model.leader_frame_state(q0)
    for i in range(2):
        assert np.allclose(model.leader_frame_rate(x0[i], u[i + 1], u[0]), fd[i], atol=1e-6)


def test_leader_frame_step_and_jacobian():
    rng = np.random.default_rng(2)
    q0 = rng.normal(size=(2, 4))
    u = rng.uniform(-1, 1, size=(2, 4))
    dt = 0.3
    x0 = model.leader_frame_state(q0)[0]
    x1, jac = model.leader_frame_step(x0, u[1], u[0], dt)
    truth = model.leader_frame_state(model.propagate_global(q0, u[None], dt)[1])[0]
    assert np.allclose(x1, truth, atol=1e-12)
    eps = 1e-6
    fd = np.stack([(model.leader_frame_step(x0 + eps * e, u[1], u[0], dt)[0]
                    - model.leader_frame_step(x0 - eps * e, u[1], u[0], dt)[0]) / (2 * eps)
                   for e in np.eye(4)], axis=1)
    assert np.allclose(jac, fd, atol=1e-8)


def test_global_from_leader_frame_inverts_leader_frame_state():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(4, 4))
    q[:, 3] = model.wrap_angle(q[:, 3])
    back = model.global_from_leader_frame(model.leader_frame_state(q), q[0])
    assert np.allclose(back[:, :3], q[:, :3])
    assert np.allclose(model.wrap_angle(back[:, 3] - q[:, 3]), 0)


def test_casadi_propagation_equals_numpy_and_is_smooth_at_zero_yaw_rate():
    rng = np.random.default_rng(4)
    u = rng.uniform(-1, 1, size=(12, 4))
    u[3, 3] = 0.0
    pose0 = (0.3, -0.2, 1.0, 0.7)
    v = ca.SX.sym("v", 12, 4)
    cols = model.propagate_columns(pose0, v[:, 0], v[:, 1], v[:, 2], v[:, 3], 0.1)
    out = ca.horzcat(*cols)
    f = ca.Function("f", [v], [out, ca.jacobian(out, v)])
    value, jac = f(u)
    ref = model.propagate_global(np.array([pose0]), u[:, None, :], 0.1)[:, 0]
    assert np.allclose(np.array(value), ref, atol=1e-12)
    assert np.all(np.isfinite(np.array(jac)))


def test_sensing_graph_and_connectivity():
    p = np.array([[0, 0, 0], [6.9, 0, 0], [13.8, 0, 0], [30, 0, 0]], dtype=float)
    adj = model.sensing_graph(p)
    assert adj[0, 1] and adj[1, 2] and not adj[0, 2] and not adj[2, 3]
    assert np.array_equal(adj, adj.T) and not adj.diagonal().any()
    assert not model.is_connected(adj)
    assert model.is_connected(adj[:3, :3])


def test_rigidity_eigenvalue_zero_for_collinear_positive_for_triangle():
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)
    tri = np.array([[0, 0, 0], [2, 0, 0], [1, 2, 0]], dtype=float)
    assert model.rigidity_eigenvalue(line) < 1e-9
    assert model.rigidity_eigenvalue(tri) > 0.1


def test_spline_partition_of_unity_and_convex_hull():
    rng = np.random.default_rng(5)
    t = np.linspace(0, 15, 301)
    b = spline.basis_matrix(t, 6, 3, 15.0)
    assert np.allclose(b.sum(axis=1), 1.0) and np.all(b >= -1e-15)
    ctrl = rng.uniform(-1, 1, size=(4, 6))
    s = spline.InputSpline(10.0, 15.0, ctrl)
    u = s.evaluate(10.0 + t)
    assert np.all(u <= ctrl.max(axis=1) + 1e-12) and np.all(u >= ctrl.min(axis=1) - 1e-12)
    assert np.allclose(u[0], ctrl[:, 0]) and np.allclose(u[-1], ctrl[:, -1])   # clamped
    lo, hi = spline.control_point_bounds(6, -1.0, 1.0)
    assert lo.shape == (4, 6) and np.all(lo == -1) and np.all(hi == 1)


def test_spline_matches_scipy_reference_and_fit_recovers_control_points():
    from scipy.interpolate import BSpline
    rng = np.random.default_rng(6)
    ctrl = rng.normal(size=(4, 8))
    knots = spline.clamped_uniform_knots(8, 3, 4.0)
    assert knots.size == 12 and np.allclose(np.diff(knots[3:-3]), 4.0 / 5)
    t = np.linspace(0, 4, 57)
    s = spline.InputSpline(0.0, 4.0, ctrl)
    ref = np.stack([BSpline(knots, ctrl[c], 3)(t) for c in range(4)], axis=1)
    assert np.allclose(s.evaluate(t), ref)
    assert np.allclose(spline.fit_control_points(t, ref, 8, 3, 4.0), ctrl, atol=1e-9)


def test_spline_rejects_bad_input():
    with pytest.raises(ValueError, match="control_points"):
        spline.InputSpline(0.0, 1.0, np.zeros((3, 6)))
    with pytest.raises(ValueError, match="control_points"):
        spline.InputSpline(0.0, 1.0, np.full((4, 6), np.nan))
    with pytest.raises(ValueError, match="n_ctrl"):
        spline.InputSpline(0.0, 1.0, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="times_s"):
        spline.InputSpline(0.0, 1.0, np.zeros((4, 6))).evaluate(1.5)
    with pytest.raises(ValueError, match="u_low"):
        spline.control_point_bounds(6, 1.0, -1.0)


def test_plan_sequence_takes_each_plan_from_its_start():
    first = spline.InputSpline(0.0, 4.0, np.full((4, 6), 0.5))
    second = spline.InputSpline(1.0, 4.0, np.full((4, 6), -0.25))
    seq = spline.PlanSequence((first, second))
    u = seq.evaluate_clamped([-1.0, 0.5, 0.999, 1.0, 3.0, 9.0])
    np.testing.assert_allclose(u[:, 0], [0.5, 0.5, 0.5, -0.25, -0.25, -0.25])
    # ZOH midpoints: steps of 0.5 s from 0 -> mids 0.25, 0.75 (first), 1.25, 1.75 (second)
    np.testing.assert_allclose(seq.zoh_inputs(0.5, 4, 0.0)[:, 1], [0.5, 0.5, -0.25, -0.25])
    with pytest.raises(ValueError):
        spline.PlanSequence((second, first))
    with pytest.raises(ValueError):
        spline.PlanSequence(())


def test_advance_pose_flies_a_plan_from_one_time_to_another():
    from planner.optimize import advance_pose
    # body velocity (1, 0, 0) at yaw pi/2, no yaw rate: 2 s along +y
    ctrl = np.zeros((4, 6))
    ctrl[0] = 1.0
    plan = spline.InputSpline(0.0, 10.0, ctrl)
    pose = advance_pose(np.array([1.0, 0.0, 0.5, np.pi / 2]), plan, 3.0, 5.0)
    np.testing.assert_allclose(pose, [1.0, 2.0, 0.5, np.pi / 2], atol=1e-12)
    # no plan: hovering; no time: unchanged
    p0 = np.array([1.0, 2.0, 3.0, 0.1])
    np.testing.assert_allclose(advance_pose(p0, None, 0.0, 7.0), p0)
    np.testing.assert_allclose(advance_pose(p0, plan, 5.0, 5.0), p0)
    # with a yaw rate: the ZOH step integrates constant inputs exactly (test above)
    ctrl[3] = 0.5
    turning = spline.InputSpline(0.0, 10.0, ctrl)
    end = advance_pose(np.zeros(4), turning, 0.0, 2.0, max_step_s=0.01)
    # constant body speed 1 and yaw rate 0.5: a circle of radius 2 through the origin
    np.testing.assert_allclose(end[:2], [2.0 * np.sin(1.0), 2.0 * (1 - np.cos(1.0))], atol=1e-9)
    assert end[3] == pytest.approx(1.0)
