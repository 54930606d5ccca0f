"""The z-coordinate Constructability Gramian against independent computations.

The reference is the CG of eqs. (9)/(11) computed in the ORIGINAL leader-frame coordinates
x: A = df/dx and H = dh/dx by central finite differences of eq. (2) and of the ranges, the
transition matrix Phi by RK4 integration of eq. (7), the integral by the trapezoid rule on
a fine grid.  None of planner.gramian's closed forms is used by the reference.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner import gramian as gm
from planner.model import (D_LOW_M, D_UP_M, leader_frame_rate, leader_frame_state,
                           propagate_global, sensing_weight)

R_INTENSITY = 0.3 * 0.05 * 0.05      # r = 0.3 Ts m^2 at Ts = 0.05 s, R = r Ts


def smooth_inputs(rng, k_steps, n, dt, amp=0.6):
    """Random smooth body twists (sums of two sinusoids per channel), |u| <= 2 amp."""
    t = (np.arange(k_steps) + 0.5) * dt
    freq = rng.uniform(0.05, 0.3, size=(2, n, 4))
    phase = rng.uniform(0, 2 * np.pi, size=(2, n, 4))
    u = amp * (np.sin(2 * np.pi * freq[0] * t[:, None, None] + phase[0])
               + np.sin(2 * np.pi * freq[1] * t[:, None, None] + phase[1])) / 2
    u[:, :, 2] *= 0.3
    return u


def initial_poses(rng, n, spread=2.5):
    q0 = np.zeros((n, 4))
    q0[:, :3] = rng.uniform(-spread, spread, size=(n, 3))
    q0[:, 2] *= 0.3
    q0[:, 3] = rng.uniform(-np.pi, np.pi, size=n)
    return q0


# ----------------------------------------------------------------- x-coordinate reference
def _f_stacked(x_flat, u_step, n):
    x = x_flat.reshape(n - 1, 4)
    return np.concatenate([leader_frame_rate(x[i], u_step[i + 1], u_step[0]) for i in range(n - 1)])


def _ranges(x_flat, n):
    p = np.vstack([np.zeros(3), x_flat.reshape(n - 1, 4)[:, :3]])
    return np.array([np.linalg.norm(p[j] - p[i]) for i in range(n) for j in range(n) if i != j])


def _jac(fun, x, eps=1e-6):
    cols = []
    for k in range(x.size):
        dx = np.zeros_like(x)
        dx[k] = eps
        cols.append((fun(x + dx) - fun(x - dx)) / (2 * eps))
    return np.stack(cols, axis=-1)


def x_coordinate_reference(q0, inputs, dt, r_intensity, info0_x=None, substeps=1):
    """(Gc_x(t0, tf) [+ Phi^T(t0,tf) Y0 Phi(t0,tf)], Y(tf) from the information Riccati ODE,
    x at tf).  Fine grid: substeps per input step."""
    n = q0.shape[0]
    h = dt / substeps
    k_steps = inputs.shape[0]
    u_fine = np.repeat(inputs, substeps, axis=0)
    q = propagate_global(q0, u_fine, h)
    xs = leader_frame_state(q).reshape(q.shape[0], -1)
    m = xs.shape[1]
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]

    def a_of(k_state, k_input):
        return _jac(lambda x: _f_stacked(x, u_fine[k_input], n), xs[k_state])

    def info_rate(k_state):
        hmat = _jac(lambda x: _ranges(x, n), xs[k_state])
        p = np.vstack([q[k_state, :, :3]])
        w = np.array([sensing_weight(np.linalg.norm(p[j] - p[i])) ** 2 for i, j in pairs])
        return hmat.T @ np.diag(w / r_intensity) @ hmat

    # Phi(t_k, t_0) by RK4 of eq. (7); inside a sub-step A is taken at its ends / midpoint
    # from the exact trajectory (midpoint state by averaging is second order; fine grid).
    phis = [np.eye(m)]
    ys = [np.zeros((m, m)) if info0_x is None else info0_x.copy()]
    for k in range(k_steps * substeps):
        a0 = a_of(k, k)
        a1 = a_of(k + 1, k)
        am = 0.5 * (a0 + a1)
        ph = phis[-1]
        k1 = a0 @ ph
        k2 = am @ (ph + 0.5 * h * k1)
        k3 = am @ (ph + 0.5 * h * k2)
        k4 = a1 @ (ph + h * k3)
        phis.append(ph + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        # information form of the Riccati equation: dY/dt = -Y A - A^T Y + H^T R^-1 H
        i0, i1 = info_rate(k), info_rate(k + 1)
        im = 0.5 * (i0 + i1)
        y = ys[-1]

        def ydot(yy, a, ii):
            return -yy @ a - a.T @ yy + ii
        l1 = ydot(y, a0, i0)
        l2 = ydot(y + 0.5 * h * l1, am, im)
        l3 = ydot(y + 0.5 * h * l2, am, im)
        l4 = ydot(y + h * l3, a1, i1)
        ys.append(y + h / 6 * (l1 + 2 * l2 + 2 * l3 + l4))
    phi_f_inv = np.linalg.inv(phis[-1])
    integrand = []
    for k, ph in enumerate(phis):
        phi_k_f = ph @ phi_f_inv                       # Phi(t_k, tf)
        integrand.append(phi_k_f.T @ info_rate(k) @ phi_k_f)
    integrand = np.array(integrand)
    gc = h * (integrand[1:-1].sum(0) + 0.5 * (integrand[0] + integrand[-1]))
    if info0_x is not None:
        gc = gc + phi_f_inv.T @ info0_x @ phi_f_inv
    return gc, ys[-1], xs[-1].reshape(n - 1, 4)


def _t_final(x_final):
    return gm.coordinate_transform_full(x_final[:, 3])


# ----------------------------------------------------------------- tests
def test_z_gramian_matches_x_coordinate_gramian_eigenvalues_and_similarity():
    """Eigenvalues within 1 % and eq. (33) at dt = 0.01 s over 15 s (the issue's setting)."""
    rng = np.random.default_rng(7)
    n, dt, k_steps = 3, 0.01, 1500
    q0 = initial_poses(rng, n)
    u = smooth_inputs(rng, k_steps, n, dt)
    g_z = gm.constructability_gramian(q0, u, dt, noise_var=R_INTENSITY)
    g_x, _, x_f = x_coordinate_reference(q0, u, dt, R_INTENSITY)
    ev_z, ev_x = np.linalg.eigvalsh(g_z), np.linalg.eigvalsh(g_x)
    assert np.all(np.abs(ev_z - ev_x) <= 0.01 * ev_x)
    t_f = _t_final(x_f)
    similar = t_f @ g_z @ t_f.T
    assert np.linalg.norm(similar - g_x) <= 1e-3 * np.linalg.norm(g_x)


def test_prior_transform_form():
    """With an anisotropic prior only T^T P^-1 T (not eq. 31's printed T P^-1 T^T) matches."""
    rng = np.random.default_rng(3)
    n, dt, k_steps = 3, 0.05, 120
    q0 = initial_poses(rng, n)
    q0[1:, 3] = [1.0, -0.8]                        # clearly rotated relative yaws
    u = smooth_inputs(rng, k_steps, n, dt)
    blocks = []
    for _ in range(n - 1):
        a = rng.normal(size=(4, 4))
        blocks.append(np.diag([0.4, 0.05, 0.3, 0.3]) + 0.02 * a @ a.T)   # anisotropic in xy
    p0 = gm.NumpyOps.block_diag(blocks)
    info0 = np.linalg.inv(p0)
    g_x, _, x_f = x_coordinate_reference(q0, u, dt, R_INTENSITY, info0_x=info0, substeps=4)
    t_f = _t_final(x_f)
    correct = t_f @ gm.constructability_gramian(q0, u, dt, noise_var=R_INTENSITY,
                                                prior_info=info0) @ t_f.T
    # the printed form of eq. (31), built by hand
    t0 = gm.coordinate_transform_full(leader_frame_state(q0)[:, 3])
    poses = propagate_global(q0, u, dt)
    phi = gm.NumpyOps.block_diag([gm.phi_tilde(q0[i], poses[-1, i]) for i in range(1, n)])
    wrong_z = gm.constructability_gramian(q0, u, dt, noise_var=R_INTENSITY) \
        + phi.T @ (t0 @ info0 @ t0.T) @ phi
    wrong = t_f @ wrong_z @ t_f.T
    err_correct = np.linalg.norm(correct - g_x) / np.linalg.norm(g_x)
    err_wrong = np.linalg.norm(wrong - g_x) / np.linalg.norm(g_x)
    assert err_correct < 1e-3
    assert err_wrong > 20 * err_correct


def test_eq10_riccati_information_equals_shifted_prior_plus_gramian():
    """Eq. (10): P^-1(tf) from the information Riccati ODE = Phi^T P0^-1 Phi + Gc."""
    rng = np.random.default_rng(11)
    n, dt, k_steps = 3, 0.05, 200
    q0 = initial_poses(rng, n)
    u = smooth_inputs(rng, k_steps, n, dt)
    p0 = np.kron(np.eye(n - 1), np.diag([0.4, 0.4, 0.4, 0.3]))       # the paper's P0
    info0 = np.linalg.inv(p0)
    _, y_tf, x_f = x_coordinate_reference(q0, u, dt, R_INTENSITY, info0_x=info0, substeps=4)
    t_f = _t_final(x_f)
    g = t_f @ gm.constructability_gramian(q0, u, dt, noise_var=R_INTENSITY,
                                          prior_info=info0) @ t_f.T
    # RK4 at h = 12.5 ms on a 10 s horizon: relative error far below 1e-4
    assert np.linalg.norm(g - y_tf) <= 1e-4 * np.linalg.norm(y_tf)


def _neighbour_table(poses, i, d_up=D_UP_M):
    """Robots whose distance to i falls within Du at some sample (1-hop on the horizon)."""
    d = np.linalg.norm(poses[:, :, :3] - poses[:, i:i + 1, :3], axis=-1).min(axis=0)
    return [j for j in range(poses.shape[1]) if j != i and d[j] <= d_up]


def test_block_rows_from_one_hop_data_equal_centralized_assembly():
    """Every robot's block row from its own and its neighbours' data = the assembly's."""
    rng = np.random.default_rng(5)
    n, dt, k_steps = 5, 0.05, 200
    q0 = initial_poses(rng, n, spread=3.0)
    q0[4, :3] = [40.0, 0.0, 0.0]                   # robot 5 never within Du of anyone
    u = smooth_inputs(rng, k_steps, n, dt, amp=0.4)
    p0_blocks = [np.diag([0.4, 0.3, 0.35, 0.3]) for _ in range(n - 1)]
    info0 = np.linalg.inv(gm.NumpyOps.block_diag(p0_blocks))
    full = gm.constructability_gramian(q0, u, dt, noise_var=R_INTENSITY, prior_info=info0)
    poses, quad_w = gm.sample_trajectory(q0, u, dt)
    rel_yaw0 = leader_frame_state(q0)[:, 3]
    for i in range(1, n):
        nbrs = _neighbour_table(poses, i)
        diag, off = gm.constructability_block_row(
            poses[:, i], {j: poses[:, j] for j in nbrs}, quad_w,
            {j: 2.0 / R_INTENSITY for j in nbrs},
            prior_info_z_own=gm.prior_info_z(p0_blocks[i - 1], rel_yaw0[i - 1]))
        rows = slice(4 * (i - 1), 4 * i)
        scale = np.linalg.norm(full)
        assert np.linalg.norm(diag - full[rows, rows]) <= 1e-10 * scale
        for j in range(1, n):
            block = full[rows, 4 * (j - 1):4 * j]
            if j == i:
                continue
            if j in off:
                assert np.linalg.norm(off[j] - block) <= 1e-10 * scale
            else:
                assert np.all(block == 0.0)
    assert 4 not in _neighbour_table(poses, 1)
    assert np.all(full[12:16, :12] == 0.0)


def test_diagonal_block_kernel_matches_block_row():
    rng = np.random.default_rng(2)
    q0 = initial_poses(rng, 3)
    u = smooth_inputs(rng, 100, 3, 0.05)
    poses, quad_w = gm.sample_trajectory(q0, u, 0.05)
    diag, _ = gm.observability_block_row(poses[:, 1], {0: poses[:, 0], 2: poses[:, 2]}, quad_w,
                                         {0: 1.0, 2: 1.0})
    cols = lambda p: tuple(p[:, k] for k in range(3))  # noqa: E731
    kernel = gm.diagonal_block(cols(poses[:, 1]), tuple(poses[0, 1]),
                               [cols(poses[:, 0]), cols(poses[:, 2])], quad_w, [1.0, 1.0])
    assert np.allclose(kernel, diag, rtol=1e-12, atol=1e-12)


def test_pairs_beyond_du_contribute_nothing():
    rng = np.random.default_rng(4)
    q0 = initial_poses(rng, 3, spread=1.5)
    q0[2, :3] = [30.0, 0.0, 0.0]
    u = smooth_inputs(rng, 100, 3, 0.05, amp=0.3)
    g = gm.constructability_gramian(q0, u, 0.05, noise_var=R_INTENSITY)
    noise = np.full((3, 3), R_INTENSITY)
    noise[2, :] = noise[:, 2] = np.inf
    g_without = gm.constructability_gramian(q0, u, 0.05, noise_var=noise)
    assert np.array_equal(g, g_without)
    assert np.all(g[4:, :] == 0.0) and np.all(g[:, 4:] == 0.0)


def test_sensing_weight_is_c1_at_thresholds():
    h = 1e-6
    for d0 in (D_LOW_M, D_UP_M):
        left = (sensing_weight(d0) - sensing_weight(d0 - h)) / h
        right = (sensing_weight(d0 + h) - sensing_weight(d0)) / h
        assert abs(sensing_weight(d0 - h) - sensing_weight(d0 + h)) < 1e-9
        assert abs(left) < 1e-6 and abs(right) < 1e-6      # both one-sided slopes vanish
    assert sensing_weight(D_LOW_M - 1) == 1.0 and sensing_weight(D_UP_M + 1e-9) == 0.0
    d = np.linspace(D_LOW_M, D_UP_M, 101)
    assert np.all(np.diff(sensing_weight(d)) <= 0)


def test_phi_tilde_closed_form_matches_integrated_eq27():
    rng = np.random.default_rng(9)
    q0 = initial_poses(rng, 1)
    dt, k_steps = 0.01, 300
    u = smooth_inputs(rng, k_steps, 1, dt)
    poses = propagate_global(q0, u, dt)
    phi = np.eye(4)
    for k in range(k_steps):                      # A~ constant over a step: exact expm
        from scipy.linalg import expm
        phi = expm(gm.a_tilde(u[k, 0]) * dt) @ phi
    assert np.allclose(gm.phi_tilde(poses[-1, 0], poses[0, 0]), phi, atol=1e-10)


def test_h_tilde_is_h_times_t():
    rng = np.random.default_rng(1)
    q = initial_poses(rng, 3)
    x = leader_frame_state(q)
    n = 3
    hmat = _jac(lambda xf: _ranges(xf, n), x.reshape(-1))
    row = hmat[[k for k, (i, j) in enumerate((i, j) for i in range(n) for j in range(n) if i != j)
                if (i, j) == (1, 2)][0]]
    h_i, h_j = gm.h_tilde_pair(q[1], q[2])
    assert np.allclose(row[:4] @ gm.coordinate_transform(x[0, 3]), h_i, atol=1e-8)
    assert np.allclose(row[4:] @ gm.coordinate_transform(x[1, 3]), h_j, atol=1e-8)


@pytest.mark.parametrize("kwargs, name", [
    (dict(q0=np.zeros((3, 3))), "q0"),
    (dict(q0=np.full((3, 4), np.nan)), "q0"),
    (dict(inputs=np.zeros((10, 2, 4))), "inputs"),
    (dict(inputs=np.full((10, 3, 4), np.inf)), "inputs"),
    (dict(dt=-0.1), "dt"),
    (dict(dt=np.array([0.1, 0.1])), "dt"),
    (dict(noise_var=-1.0), "noise_var"),
    (dict(noise_var=np.ones((2, 2))), "noise_var"),
    (dict(noise_var=np.nan), "noise_var"),
    (dict(d_low=7.0, d_up=5.0), "d_low"),
    (dict(prior_info=np.eye(7)), "prior_info"),
    (dict(prior_info=np.triu(np.ones((8, 8)))), "prior_info"),
])
def test_bad_input_raises_value_error_naming_argument(kwargs, name):
    args = dict(q0=np.zeros((3, 4)) + np.arange(3)[:, None], inputs=np.zeros((10, 3, 4)),
                dt=0.1, noise_var=0.01)
    args.update(kwargs)
    q0, inputs, dt = args.pop("q0"), args.pop("inputs"), args.pop("dt")
    with pytest.raises(ValueError, match=name):
        gm.constructability_gramian(q0, inputs, dt, **args)
