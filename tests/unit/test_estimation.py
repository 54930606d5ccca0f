"""planner.estimation: consistency (NEES), convergence, eq. (10), unobservable motion, robustness.

Statistical tolerances: a consistent filter's NEES at tf is chi-square with n degrees of
freedom (n = 8 for 3 robots); the sum over M independent runs is chi-square(M n), so the mean
must lie in [chi2.ppf(0.025, M n), chi2.ppf(0.975, M n)] / M (the 95 % band).  Seeds are fixed
so the tests are deterministic; the band says why the fixed seed is not cherry-picked noise.
"""

from __future__ import annotations

import json
import io
import math
from contextlib import redirect_stdout
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from planner.estimation import (CentralizedEKF, DecentralizedEKF, EstimationConfig,
                                RangeMeasurement, UpdateStatus, ZohGroupStep, ci_weight,
                                group_ranges, is_spd, iterated_update, joseph_update,
                                leader_orbit_moments, nees, range_curvature_moments)
from planner.estimation_bench import (main as bench_main, measure_ranges, random_formation,
                                      random_inputs, run_centralized, run_decentralized)
from planner.model import leader_frame_state, leader_frame_step, propagate_global, rot_z

KAPPA = 4
TF_S = 15.0
# The Monte Carlo truth has no process noise, so the filters are run with Q = 0 (a filter is
# consistent with respect to the model that generated the data); every pair is measured
# (d_up = inf), as the paper does for its random paths.
MC_CONFIG = EstimationConfig(d_up_m=math.inf, q_vel_m2_s=0.0, q_yaw_rad2_s=0.0)
N_RUNS_CENTRAL = 20
N_RUNS_DECENTRAL = 6


def _band(n_runs: int, dof: int) -> tuple[float, float]:
    return (chi2.ppf(0.025, n_runs * dof) / n_runs, chi2.ppf(0.975, n_runs * dof) / n_runs)


def _monte_carlo(runner, n_runs: int, seed: int):
    rng = np.random.default_rng(seed)
    k_steps = int(round(TF_S / MC_CONFIG.ts_s))
    results = []
    for _ in range(n_runs):
        q0 = random_formation(rng, 3)
        u = random_inputs(rng, 3, k_steps, MC_CONFIG.ts_s)
        assert np.max(np.abs(u)) <= 1.0
        results.append(runner(rng, q0, u, MC_CONFIG))
    return results


@pytest.fixture(scope="module")
def central_runs():
    return _monte_carlo(run_centralized, N_RUNS_CENTRAL, seed=11)


@pytest.fixture(scope="module")
def decentral_runs():
    return _monte_carlo(run_decentralized, N_RUNS_DECENTRAL, seed=12)


# ------------------------------------------------------------------ consistency / convergence
def test_centralized_mean_nees_at_tf_in_95_percent_band(central_runs):
    lo, hi = _band(N_RUNS_CENTRAL, 8)      # 20 runs x 8 states: [6.34, 9.85]
    mean_nees = float(np.mean([r.nees[-1] for r in central_runs]))
    assert lo <= mean_nees <= hi, (mean_nees, lo, hi)


def test_centralized_time_averaged_nees_after_initialization_not_overconfident(central_runs):
    # after the last batch solve (8 s) the filter must stay consistent on its own: the mean
    # NEES over runs at 10, 12.5 and 15 s each lies below the band's upper end
    _, hi = _band(N_RUNS_CENTRAL, 8)
    for t in (10.0, 12.5, 15.0):
        k = int(round(t / MC_CONFIG.ts_s))
        assert np.mean([r.nees[k] for r in central_runs]) <= hi


def test_decentralized_not_overconfident_and_conservatism_bounded(decentral_runs):
    # per-follower 4-state blocks; 6 runs x 2 followers.  Covariance intersection makes the
    # filter conservative by construction: the mean block NEES must not exceed the 97.5 %
    # point of a consistent filter, and must stay above 1/4 of its expectation (bounded
    # inflation: P at most ~4x too large on average).
    blocks = np.concatenate([r.nees_blocks[-1] for r in decentral_runs])
    _, hi = _band(blocks.size, KAPPA)
    assert float(np.mean(blocks)) <= hi
    assert float(np.mean(blocks)) >= 0.25 * KAPPA


def test_exciting_trajectories_converge(central_runs, decentral_runs):
    for runs, limit in ((central_runs, 0.1), (decentral_runs, 0.15)):
        rmse0 = math.sqrt(np.mean([r.rmse(0) ** 2 for r in runs]))
        rmse_tf = math.sqrt(np.mean([r.rmse(-1) ** 2 for r in runs]))
        assert rmse0 > 0.3                       # P0: 0.63 m / 0.55 rad standard deviations
        assert rmse_tf < limit * rmse0, (rmse_tf, rmse0)


def test_covariances_stay_symmetric_positive_definite(central_runs, decentral_runs):
    for r in central_runs + decentral_runs:
        assert np.all(np.isfinite(r.P))
        assert np.allclose(r.P, np.swapaxes(r.P, -1, -2), atol=1e-12)
        assert np.min(np.linalg.eigvalsh(r.P)) > 0.0


def _rigid_translation(rng, vel_world, n_steps):
    q0 = random_formation(rng, 3)
    u = np.zeros((n_steps, 3, 4))
    for i in range(3):
        u[:, i, :3] = rot_z(q0[i, 3]).T @ np.asarray(vel_world)   # same world velocity, no yaw rate
    q = propagate_global(q0, u, MC_CONFIG.ts_s)
    return q0, u, q, leader_frame_state(q)


@pytest.mark.parametrize("vel_world", [(0.5, 0.3, 0.0), (0.0, 0.0, 0.0)])
def test_rigid_translation_keeps_formation_rotation_uncertain(vel_world):
    """No relative motion: the rotations of the formation about horizontal axes through the
    leader leave every range unchanged for all time, so their variance must stay near the
    prior's 0.4 m^2 (it would collapse with Jacobians taken at moving estimates)."""
    rng = np.random.default_rng(21)
    cfg = EstimationConfig(d_up_m=math.inf)
    k_steps = int(round(TF_S / cfg.ts_s))
    q0, u, q, x_true = _rigid_translation(rng, vel_world, k_steps)
    x0 = x_true[0] + rng.normal(size=(2, KAPPA)) * np.sqrt(cfg.p0_diag)
    ekf = CentralizedEKF(3, x0, config=cfg)
    for k in range(k_steps):
        ekf.predict(u[k])
        ekf.update(*measure_ranges(rng, q[k + 1], cfg.r_m2))
    p_hat = ekf.x_hat[:, :3]
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        v = np.zeros(8)
        v[0:3], v[4:7] = np.cross(axis, p_hat[0]), np.cross(axis, p_hat[1])
        v /= np.linalg.norm(v)
        assert v @ ekf.P @ v > 0.3
    assert np.linalg.eigvalsh(ekf.P)[-1] > 0.3


# ------------------------------------------------------------------ eq. (10)
def test_information_matches_constructability_gramian_eq10():
    """Noise-free, exciting, Q = 0, estimate started at the truth (so the EKF linearizes at
    the truth, as the Gramian does): P^-1(tf) = T G~c T^T up to the discrete-vs-continuous
    difference, O(Ts) (measured 0.1 % Frobenius, 0.9 % on eigenvalues at Ts = 0.05 s, halving
    with Ts).  Tolerance 3 %."""
    gramian = pytest.importorskip("planner.gramian")
    rng = np.random.default_rng(3)
    cfg = replace(MC_CONFIG)
    k_steps = int(round(TF_S / cfg.ts_s))
    q0 = random_formation(rng, 3)
    u = random_inputs(rng, 3, k_steps, cfg.ts_s)
    q = propagate_global(q0, u, cfg.ts_s)
    x_true = leader_frame_state(q)
    ekf = CentralizedEKF(3, x_true[0], config=cfg)
    for k in range(k_steps):
        ekf.predict(u[k])
        res = ekf.update(*measure_ranges(rng, q[k + 1], 0.0))
        assert res.n_accepted == 6
    assert np.max(np.abs(ekf.x - x_true[-1].ravel())) < 1e-9
    p0 = np.kron(np.eye(2), cfg.p0())
    g_z = gramian.constructability_gramian(q0, u, cfg.ts_s, noise_var=cfg.range_intensity_m2_s,
                                           d_low=1e3, d_up=2e3, prior_info=np.linalg.inv(p0))
    T = gramian.coordinate_transform_full(x_true[-1][:, 3])
    g_x = T @ g_z @ T.T
    info = np.linalg.inv(ekf.P)
    assert np.linalg.norm(info - g_x) / np.linalg.norm(g_x) < 0.03
    eig_e, eig_g = np.linalg.eigvalsh(info), np.linalg.eigvalsh(g_x)
    assert np.max(np.abs(eig_e / eig_g - 1.0)) < 0.03


def test_info_z_is_transformed_inverse_covariance():
    gramian = pytest.importorskip("planner.gramian")
    rng = np.random.default_rng(4)
    A = rng.normal(size=(4, 4))
    P = A @ A.T + 0.1 * np.eye(4)
    f = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.7], P0=P)
    T = gramian.coordinate_transform(0.7)
    P_i = f.P_i          # the reported covariance (curvature-corrected moments)
    assert np.allclose(f.info_z(), T.T @ np.linalg.inv(P_i) @ T)
    assert np.allclose(np.linalg.eigvalsh(f.info_z()), np.linalg.eigvalsh(np.linalg.inv(P_i)))
    c = CentralizedEKF(3, np.array([[3.0, 1.0, 0.0, 0.7], [0.0, 4.0, 1.0, -0.3]]))
    T2 = gramian.coordinate_transform(-0.3)
    assert np.allclose(c.info_z(2), T2.T @ np.linalg.inv(c.P_i(2)) @ T2)


# ------------------------------------------------------------------ pure functions
def test_group_step_equals_leader_frame_step():
    rng = np.random.default_rng(5)
    x = rng.normal(size=12) * np.array([3, 3, 1, 1] * 3)
    u = rng.uniform(-1, 1, (4, 4))
    x_next, F = ZohGroupStep(u, 0.05)(x)
    for k in range(3):
        xr, Fr = leader_frame_step(x[4 * k:4 * k + 4], u[k + 1], u[0], 0.05)
        assert np.allclose(x_next[4 * k:4 * k + 3], xr[:3], atol=1e-14)
        assert np.allclose(F[4 * k:4 * k + 4, 4 * k:4 * k + 4], Fr, atol=1e-14)


def test_group_ranges_jacobian_by_finite_differences():
    rng = np.random.default_rng(6)
    x = rng.normal(size=12) * 3
    pairs = np.array([[0, 1], [1, 0], [2, 3], [3, 1], [2, 0]])
    h, H = group_ranges(x, pairs)
    pos = np.vstack([np.zeros(3), x.reshape(3, 4)[:, :3]])
    assert np.allclose(h, np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1))
    eps = 1e-6
    for c in range(12):
        d = np.zeros(12)
        d[c] = eps
        fd = (group_ranges(x + d, pairs)[0] - group_ranges(x - d, pairs)[0]) / (2 * eps)
        assert np.allclose(fd, H[:, c], atol=1e-7)


def test_single_iteration_is_the_ekf_update_and_joseph_matches_standard_form():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(4, 4))
    P = A @ A.T + np.eye(4)
    H = rng.normal(size=(2, 4))
    R = np.diag([0.2, 0.3])
    x = rng.normal(size=4)
    z = rng.normal(size=2)
    x_new, P_new, _ = iterated_update(x, P, z, lambda v: (H @ v, H), R, n_iterations=1,
                                      wrap_yaw=False)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    assert np.allclose(x_new, x + K @ (z - H @ x))
    assert np.allclose(P_new, (np.eye(4) - K @ H) @ P)
    assert np.allclose(joseph_update(P, K, H, R), (np.eye(4) - K @ H) @ P)
    # linear model: more iterations change nothing
    x5, P5, _ = iterated_update(x, P, z, lambda v: (H @ v, H), R, n_iterations=5, wrap_yaw=False)
    assert np.allclose(x5, x_new) and np.allclose(P5, P_new)


def test_ci_weight_minimizes_fused_trace():
    rng = np.random.default_rng(8)
    A = rng.normal(size=(4, 4))
    P = A @ A.T + 0.1 * np.eye(4)
    H = rng.normal(size=(2, 4))
    R = np.diag([0.1, 0.2])
    w = ci_weight(P, H, R)

    def tr(v):
        return np.trace(np.linalg.inv(v * np.linalg.inv(P) + (1 - v) * H.T @ np.linalg.solve(R, H)))
    grid = np.linspace(0.001, 0.999, 999)
    assert abs(w - grid[np.argmin([tr(v) for v in grid])]) < 2e-3


def test_nees_wraps_yaw():
    P = np.eye(4)
    assert nees([0, 0, 0, math.pi - 0.05], [0, 0, 0, -math.pi + 0.05], P) == pytest.approx(0.01)


# ------------------------------------------------------------------ robustness
def _converged_central(seed=9, n_steps=60):
    rng = np.random.default_rng(seed)
    cfg = EstimationConfig(d_up_m=math.inf)
    q0 = random_formation(rng, 3)
    u = random_inputs(rng, 3, n_steps, cfg.ts_s)
    q = propagate_global(q0, u, cfg.ts_s)
    x_true = leader_frame_state(q)
    ekf = CentralizedEKF(3, x_true[0], config=cfg)
    for k in range(n_steps):
        ekf.predict(u[k])
        ekf.update(*measure_ranges(rng, q[k + 1], cfg.r_m2))
    return ekf, q[-1], rng


@pytest.mark.parametrize("bad, status", [
    (math.nan, UpdateStatus.REJECTED_NONFINITE),
    (math.inf, UpdateStatus.REJECTED_NONFINITE),
    (-math.inf, UpdateStatus.REJECTED_NONFINITE),
    (-0.5, UpdateStatus.REJECTED_NEGATIVE),
    (7.5, UpdateStatus.REJECTED_BEYOND_RANGE),
])
def test_bad_range_leaves_both_filters_unchanged(bad, status):
    c = CentralizedEKF(3, np.array([[3.0, 1.0, 0.0, 0.2], [0.0, 4.0, 0.5, -0.3]]))
    x, P = c.x.copy(), c.P.copy()
    res = c.update([[1, 2]], [bad])
    assert res.statuses == (status,) and res.n_accepted == 0
    assert np.array_equal(c.x, x) and np.array_equal(c.P, P)
    assert c.counters[status] == 1
    d = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.2])
    x, P = d.x.copy(), d.P.copy()
    res = d.update_range(bad, 0)
    assert res.status is status
    assert np.array_equal(d.x, x) and np.array_equal(d.P, P)
    assert d.counters[status] == 1


@pytest.mark.parametrize("where", ["x", "P"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_nonfinite_neighbor_estimate_leaves_filter_unchanged(where, value):
    d = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.2])
    x_j = np.array([0.0, 4.0, 0.5, -0.3])
    P_j = np.diag([0.1, 0.1, 0.1, 0.05])
    if where == "x":
        x_j[1] = value
    else:
        P_j[0, 1] = value
    x, P = d.x.copy(), d.P.copy()
    res = d.update_range(4.0, 2, x_j, P_j)
    assert res.status is UpdateStatus.REJECTED_NEIGHBOR
    assert np.array_equal(d.x, x) and np.array_equal(d.P, P)
    # a good measurement in the same call is still used
    res = d.update([RangeMeasurement(3.0, 0), RangeMeasurement(4.0, 2, x_j, P_j)])
    assert res.statuses == (UpdateStatus.ACCEPTED, UpdateStatus.REJECTED_NEIGHBOR)


def test_nonfinite_inputs_do_not_predict():
    d = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.2])
    x, P, t = d.x.copy(), d.P.copy(), d.t_s
    assert not d.predict([math.nan, 0, 0, 0], [0, 0, 0, 0])
    assert np.array_equal(d.x, x) and np.array_equal(d.P, P) and d.t_s == t
    c = CentralizedEKF(3, np.ones((2, 4)))
    assert not c.predict(np.full((3, 4), math.inf))


def test_gating_rejects_20_sigma_outlier_centralized():
    ekf, q_now, rng = _converged_central()
    pairs, d = measure_ranges(rng, q_now, 0.0)
    # innovation standard deviation of the pair (1, 2) at the current prior
    probe = ekf.update(pairs[:0], d[:0])
    assert probe.statuses == ()
    h, H = group_ranges(ekf.x, pairs)
    s = float(H[2] @ ekf.P @ H[2] + ekf.config.r_m2)
    d_bad = d.copy()
    d_bad[2] = h[2] + 20.0 * math.sqrt(s)
    res = ekf.update(pairs, d_bad)
    assert res.statuses[2] is UpdateStatus.GATED
    assert res.mahalanobis2[2] == pytest.approx(400.0, rel=0.05)
    assert all(st is UpdateStatus.ACCEPTED for k, st in enumerate(res.statuses) if k != 2)
    assert ekf.counters[UpdateStatus.GATED] >= 1
    assert is_spd(ekf.P)


def test_gating_rejects_20_sigma_outlier_decentralized():
    d = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.2], P0=np.diag([0.01, 0.01, 0.01, 0.01]))
    s = 0.01 + d.config.r_m2      # H P H^T + r with |H| = 1 and isotropic P
    h = math.hypot(3.0, 1.0)
    x, P = d.x.copy(), d.P.copy()
    res = d.update_range(h + 20.0 * math.sqrt(s), 0)
    assert res.status is UpdateStatus.GATED
    assert res.mahalanobis2[0] == pytest.approx(400.0, rel=1e-6)
    assert res.innovation[0] == pytest.approx(20.0 * math.sqrt(s))
    assert np.array_equal(d.x, x) and np.array_equal(d.P, P)
    # gating off: the same outlier is applied
    d2 = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.2], P0=np.diag([0.01] * 4),
                          config=EstimationConfig(gate_sigma=None))
    assert d2.update_range(h + 20.0 * math.sqrt(s), 0).status is UpdateStatus.ACCEPTED


def test_stale_and_future_measurements_are_dropped_without_touching_P():
    d = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.2])
    for _ in range(4):
        assert d.predict([0.1, 0, 0, 0], [0, 0, 0, 0])
    assert d.t_s == pytest.approx(0.2)
    x, P = d.x.copy(), d.P.copy()
    assert d.update_range(3.1, 0, t_s=0.1).status is UpdateStatus.STALE
    assert d.update_range(3.1, 0, t_s=0.3).status is UpdateStatus.FUTURE
    x_j, P_j = np.array([0.0, 4.0, 0.5, -0.3]), np.diag([0.1, 0.1, 0.1, 0.05])
    assert d.update_range(4.0, 2, x_j, P_j, t_neighbor_s=0.1).status is UpdateStatus.STALE
    assert np.array_equal(d.x, x) and np.array_equal(d.P, P)
    assert d.counters[UpdateStatus.STALE] == 2 and d.counters[UpdateStatus.FUTURE] == 1
    # within half a period of the filter time: applied at the filter time
    assert d.update_range(3.1, 0, t_s=0.21).status is UpdateStatus.ACCEPTED
    c = CentralizedEKF(3, np.array([[3.0, 1.0, 0.0, 0.2], [0.0, 4.0, 0.5, -0.3]]))
    c.predict(np.zeros((3, 4)))
    x, P = c.x.copy(), c.P.copy()
    res = c.update([[0, 1], [1, 2]], [3.1, 4.0], t_s=-0.05)
    assert res.statuses == (UpdateStatus.STALE, UpdateStatus.STALE)
    assert np.array_equal(c.x, x) and np.array_equal(c.P, P)


def test_update_result_exposes_innovation_and_mahalanobis():
    d = DecentralizedEKF(1, [3.0, 4.0, 0.0, 0.2])
    res = d.update_range(5.5, 0)
    assert res.status is UpdateStatus.ACCEPTED
    assert res.innovation[0] == pytest.approx(0.5)
    s = 0.4 + d.config.r_m2
    assert res.innovation_var[0] == pytest.approx(s)
    assert res.mahalanobis2[0] == pytest.approx(0.25 / s)


def test_decentralized_with_only_the_leader_equals_centralized_for_two_robots():
    rng = np.random.default_rng(13)
    cfg = EstimationConfig(d_up_m=math.inf)
    q0 = random_formation(rng, 2)
    u = random_inputs(rng, 2, 60, cfg.ts_s)
    q = propagate_global(q0, u, cfg.ts_s)
    x0 = leader_frame_state(q0)[0] + np.array([0.3, -0.2, 0.1, 0.2])
    c = CentralizedEKF(2, x0, config=cfg)
    d = DecentralizedEKF(1, x0, config=cfg)
    for k in range(60):
        c.predict(u[k])
        d.predict(u[k, 1], u[k, 0])
        pairs, dist = measure_ranges(rng, q[k + 1], cfg.r_m2)
        c.update(pairs, dist)
        d.update([RangeMeasurement(float(v), 0) for v in dist])
    assert np.allclose(c.x, d.x, atol=1e-9) and np.allclose(c.P, d.P, atol=1e-12)


def test_config_conventions_and_validation():
    cfg = EstimationConfig()
    assert cfg.r_m2 == pytest.approx(0.3 * cfg.ts_s)
    assert cfg.range_intensity_m2_s == pytest.approx(cfg.r_m2 * cfg.ts_s)
    assert np.allclose(np.diag(cfg.p0()), [0.4, 0.4, 0.4, 0.3])
    assert cfg.gate_threshold == pytest.approx(16.0)
    assert EstimationConfig(ts_s=0.1, range_var_m2=0.01).r_m2 == 0.01
    for bad in (dict(ts_s=0.0), dict(range_var_m2=-1.0), dict(n_iterations=0),
                dict(gate_sigma=math.nan), dict(neighbor_fusion="x"),
                dict(batch_times_s=(2.0, 1.0)), dict(p0_diag=(1.0, 1.0, 1.0))):
        with pytest.raises(ValueError):
            EstimationConfig(**bad)
    with pytest.raises(ValueError):
        DecentralizedEKF(0, np.zeros(4))
    with pytest.raises(ValueError):
        CentralizedEKF(3, np.zeros((2, 4)), P0=-np.eye(8))


def test_benchmark_command_prints_json():
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert bench_main(["--json", "--repeat", "3", "--no-batch"]) == 0
    out = json.loads(buf.getvalue())
    assert len(out["timing"]) == 6
    assert all(row["us_per_step"] > 0 for row in out["timing"])


# ------------------------------------------------------------------ one range neighbour
# A follower whose only range neighbour is the leader (the other follower silent or out of
# range).  With the leader not translating, the rotation of the follower about the leader's
# z axis leaves every range unchanged: the posterior is an arc of a circle on the range
# sphere, which the linearized (x, P) represents by its tangent line (docs/estimation.md,
# "One range neighbour").
SINGLE_CONFIG = MC_CONFIG
N_RUNS_SINGLE = 16
TF_SINGLE_S = 15.0


def _single_range_run(seed: int, cfg: EstimationConfig, tf_s: float, leader_hover: bool = True,
                      hover_s: float = 0.0):
    """NEES of the reported (x_hat_i, P_i) at every step, leader ranges d_12 and d_21 only."""
    rng = np.random.default_rng(seed)
    k_steps = int(round(tf_s / cfg.ts_s))
    q0 = random_formation(rng, 2)
    u = random_inputs(rng, 2, k_steps, cfg.ts_s)
    if leader_hover:
        u[:, 0] = 0.0
    u[:int(round(hover_s / cfg.ts_s))] = 0.0
    q = propagate_global(q0, u, cfg.ts_s)
    x_true = leader_frame_state(q)[:, 0]
    f = DecentralizedEKF(1, x_true[0] + rng.normal(size=KAPPA) * np.sqrt(cfg.p0_diag), config=cfg)
    out = np.empty(k_steps + 1)
    out[0] = nees(x_true[0], f.x_hat_i, f.P_i)
    for k in range(k_steps):
        f.predict(u[k, 1], u[k, 0])
        d = np.linalg.norm(q[k + 1, 1, :3] - q[k + 1, 0, :3]) + rng.normal(0.0, math.sqrt(cfg.r_m2), 2)
        f.update([RangeMeasurement(float(v), 0) for v in d])
        out[k + 1] = nees(x_true[k + 1], f.x_hat_i, f.P_i)
    return out, f


@pytest.fixture(scope="module")
def single_range_runs():
    return [_single_range_run(400 + s, SINGLE_CONFIG, TF_SINGLE_S)[0] for s in range(N_RUNS_SINGLE)]


def test_single_range_neighbour_follower_is_consistent(single_range_runs):
    """Leader hovering, follower on random smooth inputs, ranges to the leader only: after the
    last scheduled batch solve (8 s) the mean NEES (4 states) at 10 and 15 s lies in the 95 %
    band of 16 runs, [2.74, 5.50] (two correlated tests at 95 % each).  Without the curvature
    moments and the extended batch schedule the same runs give means in the hundreds."""
    lo, hi = _band(N_RUNS_SINGLE, KAPPA)
    for t in (10.0, 15.0):
        k = int(round(t / SINGLE_CONFIG.ts_s))
        mean_nees = float(np.mean([run[k] for run in single_range_runs]))
        assert lo <= mean_nees <= hi, (t, mean_nees, lo, hi)


def _tangent_basis(u):
    a = np.cross(u, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    return a, np.cross(u, a)


def test_range_curvature_moments_match_points_on_the_sphere():
    """Independent computation: sample points *on* the range sphere (central projection of a
    Gaussian tangent error t, plus a small radial error) and compare their mean and radial
    variance with the second-order moments.  With w = |t|^2 the radial error is
    d (1 + w/d^2)^(-1/2) - d = -(w / 2d) + 3 w^2 / (8 d^3) - ...; the first neglected terms are
    3 E w^2 / (8 d^3) = 4.9e-4 m on the mean (against a shift of 0.020 m) and
    -(3/2) Cov(w, w^2) / (d^2 Var w) = -9.6 % on the radial variance.  Monte Carlo standard
    errors (4e5 samples): 4e-5 m, and 0.6 % on a variance (kurtosis of chi-square(1): 15).
    Tolerances: 2x the first neglected term + 4 standard errors."""
    rng = np.random.default_rng(31)
    d = 3.0
    u = np.array([2.0, 2.0, 1.0]) / 3.0
    a, b = _tangent_basis(u)
    var_a, var_b, var_r = 0.1, 0.02, 1e-6
    x = np.concatenate([d * u, [0.4]])
    P = np.zeros((4, 4))
    P[:3, :3] = var_a * np.outer(a, a) + var_b * np.outer(b, b) + var_r * np.outer(u, u)
    P[3, 3] = 0.05
    x_m, P_m, c, beta = range_curvature_moments(x, P)
    assert beta == pytest.approx(1.0 - var_r / (0.5 * (var_a + var_b)))
    assert c > 1.0                         # the linearized radial variance is far too small
    n = 400_000
    t = rng.normal(size=(n, 1)) * math.sqrt(var_a) * a + rng.normal(size=(n, 1)) * math.sqrt(var_b) * b
    s = rng.normal(size=(n, 1)) * math.sqrt(var_r)
    pts = (d + s) * (d * u + t) / np.linalg.norm(d * u + t, axis=1, keepdims=True)
    shift = (pts.mean(axis=0) - d * u) @ u
    e4 = 3 * var_a ** 2 + 3 * var_b ** 2 + 2 * var_a * var_b          # E|t|^4
    tol_mean = 2 * 3 * e4 / (8 * d ** 3) + 4 * math.sqrt((var_a ** 2 + var_b ** 2) / (2 * d * d) / n)
    assert abs(shift - (x_m[:3] - x[:3]) @ u) < tol_mean, (shift, (x_m[:3] - x[:3]) @ u, tol_mean)
    assert abs(shift) > 10 * tol_mean      # the effect tested is not within the tolerance
    rad_var = float(np.var(pts @ u))
    expected = u @ P_m[:3, :3] @ u
    ew, ew2 = var_a + var_b, e4
    ew3 = 15 * var_a ** 3 + 15 * var_b ** 3 + 9 * var_a * var_b * (var_a + var_b)
    rel_next = 1.5 * (ew3 - ew * ew2) / (d * d * 2 * (var_a ** 2 + var_b ** 2))
    assert abs(rad_var / expected - 1.0) < 2 * rel_next + 4 * math.sqrt(14 / n), (rad_var, expected, rel_next)
    assert rad_var > 20 * var_r
    # tangent variances and the yaw are left as they are
    assert a @ P_m[:3, :3] @ a == pytest.approx(var_a) and P_m[3, 3] == P[3, 3]
    assert x_m[3] == x[3]


def test_range_curvature_moments_leave_a_round_prior_alone():
    # no range yet: the Gaussian prior is the posterior (beta = 0), and the filter reports it
    x, P = np.array([3.0, 1.0, 0.5, 0.2]), np.diag([0.4, 0.4, 0.4, 0.3])
    x_m, P_m, _, beta = range_curvature_moments(x, P)
    assert beta == 0.0 and np.array_equal(x_m, x) and np.array_equal(P_m, P)
    f = DecentralizedEKF(1, x, P0=P)
    assert np.array_equal(f.x_hat_i, f.x) and np.array_equal(f.P_i, f.P)


def test_leader_orbit_moments_match_rotated_samples():
    """Independent computation: rotate the state about the leader's z axis by a ~ N(0, s2)
    exactly (R_z(a) p, psi + a) and compare the sample mean and variance along
    g2 = (-x, -y, 0, 0) with the second-order moments.  Neglected: the a^4 / 24 term of the
    mean, s2^2 / 8 |g2| = 6e-4 m here (against a shift of 0.06 m); on the variance
    Var(cos a) = (1 - exp(-s2))^2 / 2 = (s2^2 / 2)(1 - s2 + ...), -4 %; standard errors
    (4e5 samples) 1e-4 m and 0.6 % (kurtosis 15, as above).  Tolerances: 2x the first
    neglected term + 4 standard errors."""
    rng = np.random.default_rng(32)
    x = np.array([2.4, 1.8, 0.7, 0.3])
    g = np.array([-x[1], x[0], 0.0, 1.0])
    s2 = 0.04
    P = s2 * np.outer(g, g) + 1e-6 * np.eye(4)
    s2_cond = 1.0 / (g @ np.linalg.solve(P, g))
    x_m, P_m = leader_orbit_moments(x, P)
    aa = rng.normal(size=400_000) * math.sqrt(s2_cond)
    c, s = np.cos(aa), np.sin(aa)
    px = c * x[0] - s * x[1]
    py = s * x[0] + c * x[1]
    g2 = np.array([-x[0], -x[1]])
    n2 = g2 / np.linalg.norm(g2)
    proj = (np.stack([px, py], axis=1) - x[:2]) @ n2
    shift_model = (x_m[:2] - x[:2]) @ n2
    tol = 2 * s2_cond ** 2 / 8 * np.linalg.norm(g2) + 4 * 1e-4
    assert abs(proj.mean() - shift_model) < tol, (proj.mean(), shift_model, tol)
    assert abs(shift_model) > 20 * tol
    var_model = n2 @ (P_m[:2, :2] - P[:2, :2]) @ n2
    assert abs(proj.var() / var_model - 1.0) < 2 * s2_cond + 4 * math.sqrt(14 / 400_000)


def test_batch_schedule_extends_while_the_posterior_is_curved():
    """Everything hovers for the first 8 s (no relative motion: the ranges fix |1p| only), then
    moves: the 8 s solve is still far from linear (curvature ratio c >> 1), so the history is
    kept and re-solved every batch_extension_period_s until the motion has made it linear;
    the fixed schedule drops it at 8 s."""
    cfg = SINGLE_CONFIG
    _, f = _single_range_run(500, cfg, 14.0, leader_hover=False, hover_s=8.0)
    assert f.n_batch_extensions >= 1
    assert f._history is None and f.curvature_ratio() <= cfg.batch_release_curvature
    assert f.n_batch_solves == len(cfg.batch_times_s) + f.n_batch_extensions
    _, g = _single_range_run(500, replace(cfg, batch_release_curvature=None), 14.0,
                             leader_hover=False, hover_s=8.0)
    assert g.n_batch_extensions == 0 and g.n_batch_solves == len(cfg.batch_times_s)
    # leader hovering for good: the rotation about it stays unobservable, c stays large, and
    # the history is capped at batch_max_history_s
    short = replace(cfg, batch_max_history_s=12.0)
    _, h = _single_range_run(501, short, 14.0)
    assert h._history is None and h.n_batch_extensions == 2        # 10 s and 12 s


def test_batch_closed_form_equals_step_by_step_propagation_and_finite_differences():
    """The batch problem evaluates x(t_k) in closed form in x(t0); independent computation:
    leader_frame_step applied step by step (per follower), ranges from those states, and
    central finite differences of the ranges for the Jacobian (O(eps^2) = 1e-10 truncation)."""
    from planner.estimation import BatchHistory, _BatchProblem
    rng = np.random.default_rng(41)
    n, k_steps, dt = 4, 80, 0.05
    u = random_inputs(rng, n, k_steps, dt)
    u[:, :, 3] *= 2.0                       # large turns: the closed form's rotations matter
    hist = BatchHistory(n - 1)
    pairs = np.array([[0, 1], [2, 1], [3, 0], [2, 3]])
    sel = np.zeros((len(pairs), n))
    sel[np.arange(len(pairs)), pairs[:, 0]] += 1.0
    sel[np.arange(len(pairs)), pairs[:, 1]] -= 1.0
    sel = sel[:, 1:]
    offsets = rng.normal(size=(len(pairs), 3))
    for k in range(k_steps):
        hist.add_step(ZohGroupStep(u[k], dt), np.zeros((12, 12)))
        if k % 7 == 0:
            hist.add_ranges(sel, offsets, np.ones(len(pairs)), 0.01 * np.eye(len(pairs)))
    prob = _BatchProblem(hist)
    x0 = rng.normal(size=12) * np.array([3, 3, 1, 1.5] * 3)
    xs = prob.states(x0)
    ref = np.empty((k_steps + 1, 3, 4))
    ref[0] = x0.reshape(3, 4)
    for k in range(k_steps):
        for f in range(3):
            ref[k + 1, f] = leader_frame_step(ref[k, f], u[k, f + 1], u[k, 0], dt)[0]
    assert np.allclose(xs[..., :3], ref[..., :3], atol=1e-12)
    assert np.allclose(np.cos(xs[..., 3] - ref[..., 3]), 1.0, atol=1e-14)
    h, H = prob.ranges(x0, want_jac=True)
    steps = [k + 1 for k in range(k_steps) if k % 7 == 0]
    h_ref = np.concatenate([np.linalg.norm(sel @ ref[s, :, :3] + offsets, axis=1) for s in steps])
    assert np.allclose(h, h_ref, atol=1e-12)
    eps = 1e-5
    for c in range(12):
        d = np.zeros(12)
        d[c] = eps
        fd = (prob.ranges(x0 + d)[0] - prob.ranges(x0 - d)[0]) / (2 * eps)
        assert np.allclose(fd, H[:, c], atol=1e-8)


def test_extra_process_noise_adds_to_the_predicted_covariance_and_bad_noise_changes_nothing():
    """predict(..., q_extra): P' = F P F^T + Q + q_extra; the mean is the same (the noise is
    additive); q_extra not a finite symmetric PSD 4 x 4 matrix returns False, unchanged."""
    u_i, u_1 = np.array([0.4, -0.2, 0.1, 0.3]), np.array([0.5, 0.1, 0.0, -0.2])
    a = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.7])
    b = DecentralizedEKF(1, [3.0, 1.0, 0.0, 0.7])
    q = np.diag([0.01, 0.02, 0.03, 0.04])
    assert a.predict(u_i, u_1) and b.predict(u_i, u_1, q_extra=q)
    assert np.array_equal(a.x, b.x)
    assert np.allclose(b.P - a.P, q, atol=1e-15)
    for bad in (np.diag([0.1, 0.1, -0.1, 0.1]), np.full((4, 4), np.nan),
                np.triu(np.ones((4, 4))), np.eye(3)):
        x, P = b.x.copy(), b.P.copy()
        assert not b.predict(u_i, u_1, q_extra=bad)
        assert np.array_equal(b.x, x) and np.array_equal(b.P, P)


def test_batch_solve_is_skipped_when_its_history_holds_none_of_the_fused_ranges():
    """A follower beyond Du of the leader ranges only three other followers, fused by
    covariance intersection, which the batch history does not hold.  A batch solve from that
    history has nothing but the prior and put the follower back on its prior's yaw error
    (an 8-robot experiment's follower ended 13 m off that way).  So at 8.05 s, just after the
    last scheduled batch time, the estimate must keep what the ranges gave it: a yaw error
    below one prior sigma (0.55 rad; measured 0.34, and 0.91 with the batch solves made) and
    a NEES below the chi2(4) 99.9 % point (18.5) on this seed."""
    cfg = EstimationConfig()
    rng = np.random.default_rng(5)
    k_steps = int(round(8.05 / cfg.ts_s))
    q0 = np.array([[0.0, 0.0, 0.0, 0.0],           # leader, 10 m from everyone else
                   [10.0, 0.0, 0.0, 0.3],          # the filter's robot
                   [13.0, 1.0, 0.3, 0.0], [9.0, 3.5, -0.2, 1.0], [11.0, -3.5, 0.1, -2.0]])
    u = np.zeros((k_steps, 5, KAPPA))
    u[:, 1] = 0.5 * random_inputs(rng, 1, k_steps, cfg.ts_s)[:, 0]   # only it moves
    q = propagate_global(q0, u, cfg.ts_s)
    x_true = leader_frame_state(q)                                    # (K+1, 4, 4)
    x0 = x_true[0, 0].copy()
    x0[:3] += np.array([0.4, -0.3, 0.2])
    x0[3] += 1.1                                                      # 2 sigma of P0's yaw
    f = DecentralizedEKF(1, x0, config=cfg)
    p_nbr = np.diag([1e-4, 1e-4, 1e-4, 1e-4])
    for k in range(k_steps):
        f.predict(u[k, 1], u[k, 0])
        meas = []
        for j in (2, 3, 4):
            d = np.linalg.norm(q[k + 1, 1, :3] - q[k + 1, j, :3])
            assert d < cfg.d_up_m and np.linalg.norm(q[k + 1, 1, :3] - q[k + 1, 0, :3]) > cfg.d_up_m
            meas.append(RangeMeasurement(float(d + rng.normal(0.0, math.sqrt(cfg.r_m2))), j,
                                         x_true[k + 1, j - 1], p_nbr))
        f.update(meas)
    assert f.n_batch_skipped == len(cfg.batch_times_s) and f.n_batch_solves == 0
    yaw_err = abs((f.x_hat_i[3] - x_true[-1, 0, 3] + np.pi) % (2 * np.pi) - np.pi)
    assert yaw_err < 0.55, yaw_err          # one prior sigma
    assert nees(x_true[-1, 0], f.x_hat_i, f.P_i) < chi2.ppf(0.999, KAPPA)


def test_batch_map_compares_starts_by_truncated_cost_not_by_the_ranges_they_kept():
    """A start 8.5 m off ends its first solve in a wrong basin that misses many of the 30
    ranges by more than the gate; its re-solve without them fits the rest well.  Compared on
    the kept residuals only, it beat the start that explains all 30 ranges (whose cost is a
    plausible chi-square(34)), and the batch solve took the wrong basin (Table III: a
    follower moved 5 m off at its 10 s solve).  Each gated range now costs gate_sigma^2,
    so adding the far start changes nothing: the solution is the near start's."""
    from planner.estimation import BatchHistory, batch_map
    rng = np.random.default_rng(3)
    dt, k_steps, sd = 0.05, 120, 0.05
    u = np.zeros((k_steps, 2, 4))
    u[:, 1] = (0.8, 0.0, 0.0, 0.4)                     # the follower circles, the leader hovers
    q0 = np.array([[0.0, 0.0, 0.0, 0.0], [3.0, 0.5, 0.0, 1.0]])
    x_true = leader_frame_state(propagate_global(q0, u, dt))[:, 0]      # (K+1, 4)
    hist = BatchHistory(1)
    for k in range(k_steps):
        hist.add_step(ZohGroupStep(u[k], dt), np.zeros((4, 4)))
        if k % 4 == 3:
            z = np.linalg.norm(x_true[k + 1, :3]) + rng.normal(0.0, sd)
            hist.add_ranges(np.ones((1, 1)), np.zeros((1, 3)), np.array([z]), np.array([[sd * sd]]))
    P0 = np.diag([0.4, 0.4, 0.4, 0.3])
    x_prior = x_true[0] + np.array([0.5, -0.4, 0.2, 0.3])
    far = x_true[0] + np.array([-6.0, -6.0, 0.0, 0.0])
    near = batch_map(x_prior, P0, hist, x0_init=x_prior, gate_sigma=4.0)
    alone = batch_map(x_prior, P0, hist, x0_init=far, gate_sigma=4.0)
    both = batch_map(x_prior, P0, hist, x0_init=x_prior, extra_starts=[far], gate_sigma=4.0)
    # the near start explains the data: few ranges gated, cost a plausible chi-square
    assert near[6] == 30 and near[4] <= 2 and near[5] < chi2.ppf(0.999, 30 + 4)
    # the far start gates a third or more of them; on the kept residuals it would have won
    assert alone[4] >= 10 and alone[5] >= alone[4] * 4.0 ** 2
    assert alone[5] - alone[4] * 4.0 ** 2 < near[5] - near[4] * 4.0 ** 2
    # with both starts the near one wins: the same solution and cost as from it alone
    assert np.allclose(both[0], near[0]) and both[5] == near[5] and both[4] == near[4]
