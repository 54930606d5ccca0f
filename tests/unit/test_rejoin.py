"""planner.rejoin: a follower's leader-frame pose from a window of ranges.

The scenarios are simulated independently of the module: world-frame poses of the leader,
the rejoining follower i and a second follower j, integrated from body twists with 200 Euler
substeps per step (not the model's ZOH formulas), ranges from world distances plus Gaussian
noise, and the true leader-frame state from the world poses.  The neighbour's broadcast
position carries an error drawn from its covariance and constant over the window.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from planner.model import wrap_angle
from planner.rejoin import (YAW_UNINFORMED_VAR, WindowModel, WindowRange, fix_from_ranges,
                            fix_yaw_from_probe)

DT = 0.05
K = 40                     # a 2 s window
R_VAR = 0.03               # the SITL radio's range variance, m^2
P_J = np.diag([0.02, 0.02, 0.03])   # the neighbour's broadcast covariance (converged EKF)
WEAK_R_VAR = 0.015         # the daemon tests' radio (sigma 0.12 m; DW1000 class: ~0.1 m)


def simulate(rng, *, own_moves=True, z_spread=True, K=K, n=3, probe=False):
    """World poses (K+1, n vehicles, 4) and the body twists of each step (K, n, 4):
    0 the leader, 1 the rejoining follower i, 2 (and 3) other followers."""
    poses = np.zeros((K + 1, n, 4))
    poses[0, 0] = [0.0, 0.0, 5.0, 0.3]
    poses[0, 1] = [2.5, 3.0, 5.0 + (2.0 if z_spread else 0.0), -0.7]   # i, the rejoining one
    poses[0, 2] = [-3.0, 1.5, 5.0 - (1.5 if z_spread else 0.0), 1.2]   # j
    if n > 3:
        poses[0, 3] = [1.0, -3.5, 5.3, 2.0]
    tw = np.zeros((K, n, 4))
    t = np.arange(K) * DT
    tw[:, 0] = np.stack([0.8 * np.ones(K), 0.3 * np.sin(t), 0.5 * np.cos(t) if z_spread
                         else np.zeros(K), 0.4 * np.ones(K)], axis=1)
    if own_moves:
        tw[:, 1] = np.stack([0.6 * np.cos(0.7 * t), 0.5 * np.ones(K), 0.1 * np.ones(K),
                             -0.3 * np.ones(K)], axis=1)
    if probe:            # the daemon's join probe: 0.3 m/s forward, then back, body frame
        tw[:, 1] = 0.0
        tw[:, 1, 0] = np.where(np.arange(K) < K // 2, 0.3, -0.3)
    tw[:, 2] = np.stack([0.3 * np.ones(K), -0.4 * np.ones(K), np.zeros(K), 0.2 * np.ones(K)],
                        axis=1)
    if n > 3:
        tw[:, 3] = np.stack([-0.2 * np.ones(K), 0.5 * np.ones(K), 0.1 * np.ones(K),
                             -0.1 * np.ones(K)], axis=1)
    n_sub = 200
    h = DT / n_sub
    for k in range(K):
        p = poses[k].copy()
        for _ in range(n_sub):
            for v in range(n):
                vx, vy, vz, w = tw[k, v]
                c, s = math.cos(p[v, 3]), math.sin(p[v, 3])
                p[v, 0] += h * (c * vx - s * vy)
                p[v, 1] += h * (s * vx + c * vy)
                p[v, 2] += h * vz
                p[v, 3] += h * w
        poses[k + 1] = p
    return poses, tw


def leader_frame(pl, pi):
    d = pi[:3] - pl[:3]
    c, s = math.cos(pl[3]), math.sin(pl[3])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2],
                     float(wrap_angle(pi[3] - pl[3]))])


def window(rng, poses, tw, *, noise=True, anchor_bias=True, anchors=(0, 2)):
    """The module's inputs: twists (K, 2, 4), ranges at 10 Hz per ordered pair (i-1, 1-i,
    i-j, j-i alternating between even and odd steps) and j's broadcast positions."""
    inputs = np.stack([tw[:, 0], tw[:, 1]], axis=1)
    bias = {a: rng.multivariate_normal(np.zeros(3), P_J) if anchor_bias else np.zeros(3)
            for a in anchors}
    return inputs, range_records(rng, poses, anchors, bias, R_VAR, noise=noise, alternate=True)


def range_records(rng, poses, anchors, bias, var_m2, *, noise=True, alternate=False):
    """Both directions (d_ia and d_ai) of every pair (i = 1, j in ``anchors``) at every
    step, or, with ``alternate``, the leader's at even and the others' at odd steps; j's
    broadcast position off by ``bias[j]``."""
    out = []
    for k in range(K + 1):
        for a in anchors:
            if alternate and (k + (a > 0)) % 2:
                continue
            d = float(np.linalg.norm(poses[k, 1, :3] - poses[k, a, :3]))
            for _ in range(2):
                z = d + (rng.normal(0.0, math.sqrt(var_m2)) if noise else 0.0)
                if a == 0:
                    out.append(WindowRange(k, z, var_m2, 0))
                else:
                    pos = leader_frame(poses[k, 0], poses[k, a])[:3] + bias[a]
                    out.append(WindowRange(k, z, var_m2, a, pos, P_J))
    return out


def test_the_closed_form_window_model_matches_an_independent_integration():
    rng = np.random.default_rng(1)
    poses, tw = simulate(rng)
    m = WindowModel(np.stack([tw[:, 0], tw[:, 1]], axis=1), DT)
    x0 = leader_frame(poses[0, 0], poses[0, 1])
    for k in (1, 10, K):
        true = leader_frame(poses[k, 0], poses[k, 1])
        got = m.state(x0, k)
        # 200 Euler substeps: O(h) = 2.5e-4 s steps at ~1 m/s and ~0.5 rad/s
        assert np.linalg.norm(got[:3] - true[:3]) < 2e-3, (k, got, true)
        assert abs(wrap_angle(got[3] - true[3])) < 1e-6


def test_noise_free_ranges_while_moving_recover_the_pose_including_yaw():
    rng = np.random.default_rng(2)
    poses, tw = simulate(rng, n=4)
    inputs, rs = window(rng, poses, tw, noise=False, anchor_bias=False, anchors=(0, 2, 3))
    # without noise the maximum a posteriori is the truth up to the pull of the weak priors
    # (the yaw prior's cost at the truth is 0.30): measured in the posterior's own
    # standard deviations it is within one (a 2 s window leaves a curved valley along
    # which 0.3 m cost 0.013: the error in metres says little; measured 0.37)
    fix = fix_from_ranges(inputs, DT, rs, pos_prior_sigma_m=1e4)
    true = leader_frame(poses[K, 0], poses[K, 1])
    assert fix is not None and fix.yaw_observed
    e_map = fix.x_map - true
    e_map[3] = wrap_angle(e_map[3])
    assert e_map @ np.linalg.solve(fix.P, e_map) < 1.0, (fix.x_map, true, fix.P)
    assert abs(e_map[3]) < 0.1
    assert fix.n_ranges == len(rs)
    err = fix.x - true
    err[3] = wrap_angle(err[3])
    assert err @ np.linalg.solve(fix.P, err) < chi2.ppf(0.99, 4)


def test_a_hovering_vehicle_gets_its_position_and_an_honest_unknown_yaw():
    rng = np.random.default_rng(3)
    poses, tw = simulate(rng, own_moves=False)
    inputs, rs = window(rng, poses, tw)
    fix = fix_from_ranges(inputs, DT, rs, yaw_guess=0.0)
    true = leader_frame(poses[K, 0], poses[K, 1])
    assert not fix.yaw_observed
    # no own motion: the ranges carry no yaw information, P keeps the uniform's variance
    assert fix.P[3, 3] == pytest.approx(YAW_UNINFORMED_VAR, rel=0.02)
    err = fix.x[:3] - true[:3]
    assert err @ np.linalg.solve(fix.P[:3, :3], err) < chi2.ppf(0.999, 3), (err, fix.P)
    assert fix.pos_sigma_max_m < 1.0


def test_a_mirror_ambiguity_shows_in_the_covariance_not_as_a_guess():
    """All three vehicles at one height and the leader moving horizontally: the fix cannot
    tell z from -z.  Both modes are kept; P covers the truth."""
    rng = np.random.default_rng(4)
    poses, tw = simulate(rng, z_spread=False)
    inputs, rs = window(rng, poses, tw, noise=False, anchor_bias=False)
    # the truth is at z = 0 of the leader frame: put i 1.5 m up so that +-z differ
    poses[:, 1, 2] += 1.5
    inputs, rs = window(rng, poses, tw, noise=False, anchor_bias=False)
    fix = fix_from_ranges(inputs, DT, rs)
    true = leader_frame(poses[K, 0], poses[K, 1])
    assert fix.n_modes >= 2, fix
    assert math.sqrt(fix.P[2, 2]) > 0.5 * abs(true[2]), fix.P
    err = fix.x - true
    err[3] = wrap_angle(err[3])
    assert err @ np.linalg.solve(fix.P, err) < chi2.ppf(0.999, 4)


@pytest.mark.parametrize("own_moves", [True, False])
def test_with_three_anchors_the_covariance_is_not_over_confident_monte_carlo_nees(own_moves):
    """NEES over 20 independent 2 s windows (range noise and neighbour errors redrawn) of a
    4-vehicle swarm (anchors: the leader and two followers).  Moving: the mean NEES is
    inside the two-sided 99 % interval of chi2(20 d) / 20, d = 4.  Hovering (d = 3, the yaw
    is uninformed): the mean is below the upper end (measured: 1.9, i.e. conservative, the
    sampled moments of a curved posterior are wider than its Gaussian core)."""
    rng = np.random.default_rng(5 + own_moves)
    poses, tw = simulate(rng, own_moves=own_moves, n=4)
    true = leader_frame(poses[K, 0], poses[K, 1])
    n, d = 20, (4 if own_moves else 3)
    vals = []
    for _ in range(n):
        inputs, rs = window(rng, poses, tw, anchors=(0, 2, 3))
        fix = fix_from_ranges(inputs, DT, rs)
        err = fix.x - true
        err[3] = wrap_angle(err[3])
        e, P = err[:d], fix.P[:d, :d]
        vals.append(float(e @ np.linalg.solve(P, e)))
        # the yaw's variance is that of an angle: at most the uniform's (the samples are
        # unwrapped about their circular mean; about a yaw pi from the mass it was ~pi^2)
        assert fix.P[3, 3] <= YAW_UNINFORMED_VAR * 1.0001, fix.P[3, 3]
    mean = float(np.mean(vals))
    lo, hi = chi2.ppf([0.005, 0.995], n * d) / n
    assert mean <= hi, (mean, lo, hi)
    if own_moves:
        assert lo <= mean, (mean, lo, hi)


def test_the_probe_fix_of_yaw_is_consistent_with_two_anchors_monte_carlo_nees():
    """The daemon's probe (3 s: 0.3 m/s forward, then back) with two anchors (leader and one
    follower: a 3-vehicle swarm) and a position prior as a hover fix gives it (drawn from
    its covariance about the truth): over 20 windows the mean NEES (d = 4) is inside the
    two-sided 99 % interval of chi2(80) / 20, and every yaw error inside 4 sigma."""
    rng = np.random.default_rng(11)
    k = 60
    poses, tw = simulate(rng, own_moves=False, probe=True, K=k)
    true0 = leader_frame(poses[0, 0], poses[0, 1])
    true = leader_frame(poses[k, 0], poses[k, 1])
    P_prior = np.diag([0.08, 0.08, 0.15])
    vals = []
    import tests.unit.test_rejoin as me
    old_k, me.K = me.K, k
    try:
        for _ in range(20):
            inputs, rs = window(rng, poses, tw)
            p_prior = true0[:3] + rng.multivariate_normal(np.zeros(3), P_prior)
            fix = fix_yaw_from_probe(inputs, DT, rs, p_prior, P_prior)
            err = fix.x - true
            err[3] = wrap_angle(err[3])
            assert abs(err[3]) < 4 * math.sqrt(fix.P[3, 3]), (err, fix.P)
            vals.append(float(err @ np.linalg.solve(fix.P, err)))
    finally:
        me.K = old_k
    mean = float(np.mean(vals))
    lo, hi = chi2.ppf([0.005, 0.995], 80) / 20
    assert lo <= mean <= hi, (mean, lo, hi, vals)


def test_no_usable_range_gives_none_and_nan_never_enters():
    inputs = np.zeros((K, 2, 4))
    assert fix_from_ranges(inputs, DT, []) is None
    bad = [WindowRange(3, float("nan"), R_VAR, 0), WindowRange(4, 3.0, float("nan"), 0),
           WindowRange(5, 3.0, R_VAR, 2, np.array([np.nan, 0, 0]), P_J)]
    assert fix_from_ranges(inputs, DT, bad) is None
    with pytest.raises(ValueError):
        fix_from_ranges(np.full((K, 2, 4), np.nan), DT, [WindowRange(3, 3.0, R_VAR, 0)])


def weak_geometry(rng, *, second_anchor: bool, K=K):
    """A random weak geometry (world poses (K+1, 3, 4), body twists (K, 3, 4)): the leader
    flies an arc at one height (0.2-0.8 m/s, turning at -0.4..0.4 rad/s, from a random
    heading), follower i hovers 2.5-6 m away at a height -1.5..1.5 m from the leader's
    (the ranges to the leader alone are the same for i's mirror image about the leader's
    plane, and over a 2 s arc nearly the same along a ring about its path); with
    ``second_anchor``, follower j hovers 3-5 m from the leader within 0.3 m of its height
    (nearly coplanar: it barely breaks the mirror)."""
    v, w = rng.uniform(0.2, 0.8), rng.uniform(-0.4, 0.4)
    poses = np.zeros((K + 1, 3, 4))
    poses[0, 0] = [0.0, 0.0, 5.0, rng.uniform(-math.pi, math.pi)]
    for a, (lo, hi), dz in ((1, (2.5, 6.0), rng.uniform(-1.5, 1.5)),
                            (2, (3.0, 5.0), rng.uniform(-0.3, 0.3))):
        r, az = rng.uniform(lo, hi), rng.uniform(-math.pi, math.pi)
        poses[0, a] = [r * math.cos(az), r * math.sin(az), 5.0 + dz, rng.uniform(-math.pi, math.pi)]
    tw = np.zeros((K, 3, 4))
    tw[:, 0] = [v, 0.0, 0.0, w]
    n_sub = 200
    h = DT / n_sub
    for k in range(K):            # Euler substeps (not the module's ZOH formulas)
        p = poses[k].copy()
        for _ in range(n_sub):
            c, s = math.cos(p[0, 3]), math.sin(p[0, 3])
            p[0, 0] += h * c * v
            p[0, 1] += h * s * v
            p[0, 3] += h * w
        poses[k + 1] = p
    return poses, tw


def weak_ranges(rng, poses, tw, *, anchors, var_m2=WEAK_R_VAR):
    """The module's inputs for :func:`weak_geometry`: both directions of every pair at every
    step (20 Hz each, as the daemon tests' radio), j's broadcast position off by an error
    drawn from P_J (constant over the window)."""
    inputs = np.stack([tw[:, 0], tw[:, 1]], axis=1)
    bias = {a: rng.multivariate_normal(np.zeros(3), P_J) for a in anchors}
    return inputs, range_records(rng, poses, anchors, bias, var_m2)


def test_weak_geometries_the_fix_covariance_holds_its_error_nees_coverage():
    """NEES coverage over 20 seeded weak windows (2 s, the vehicle hovering, 3 dof): 14 with
    the leader as the only anchor, 6 with a second, nearly coplanar one.

    If the fix's covariance is its posterior's, each NEES exceeds the 99 % point of chi2(3)
    with probability ~1 %, so the count above it is ~Binomial(20, 0.01): P(count >= 3) =
    0.1 %, and the test allows 2.  The code before this test was over-confident there (the
    least squares stopped on the z = 0 critical point of the mirror pair, the sampler did
    not leave it): 6 of these 20 windows above the point, NEES up to 22 000 (5 of 20 with
    another seed, 12 of 30 in a wider study); at a rate of 25 % P(count <= 2) = 9 %, at 30 %
    3.5 %.  Measured now: 0 of 20, mean 2.83 (another seed: 0, 2.20).  And the covariance is
    not uselessly wide: the mean NEES is at least the 0.5 % point of chi2(60) / 20 = 1.78
    (the mean of a posterior's NEES is its dimension, d = 3, whatever its shape)."""
    rng = np.random.default_rng(20)
    n, d = 20, 3
    vals = []
    for m in range(n):
        second = m >= 14
        poses, tw = weak_geometry(rng, second_anchor=second)
        inputs, rs = weak_ranges(rng, poses, tw, anchors=(0, 2) if second else (0,))
        fix = fix_from_ranges(inputs, DT, rs, seed=m)
        true = leader_frame(poses[K, 0], poses[K, 1])
        err = fix.x[:3] - true[:3]
        vals.append(float(err @ np.linalg.solve(fix.P[:3, :3], err)))
    vals = np.array(vals)
    above = int(np.sum(vals > chi2.ppf(0.99, d)))
    assert above <= 2, (above, np.round(vals, 1))
    assert np.mean(vals) >= chi2.ppf(0.005, n * d) / n, (np.mean(vals), np.round(vals, 1))


def _drifting_window(rng, poses, tw, k_steps, tau_s):
    """The daemon's window: leader ranges at even steps, i-j at odd ones (10 Hz each), j's
    broadcast error a Gauss-Markov process with j's covariance P_J as its stationary one
    and correlation time ``tau_s`` (an EKF's error: correlated, but not constant, over a
    window of seconds)."""
    rho = math.exp(-DT / tau_s)
    L = np.linalg.cholesky(P_J)
    b = L @ rng.normal(size=3)
    out = []
    for k in range(k_steps + 1):
        d0 = float(np.linalg.norm(poses[k, 1, :3] - poses[k, 0, :3]))
        d2 = float(np.linalg.norm(poses[k, 1, :3] - poses[k, 2, :3]))
        if k % 2 == 0:
            out.append(WindowRange(k, d0 + rng.normal(0.0, math.sqrt(R_VAR)), R_VAR, 0))
        else:
            pos = leader_frame(poses[k, 0], poses[k, 2])[:3] + b
            out.append(WindowRange(k, d2 + rng.normal(0.0, math.sqrt(R_VAR)), R_VAR, 2, pos, P_J))
        b = rho * b + math.sqrt(1.0 - rho ** 2) * (L @ rng.normal(size=3))
    return np.stack([tw[:, 0], tw[:, 1]], axis=1), out


def test_a_neighbours_drifting_error_keeps_the_yaw_honest_monte_carlo():
    """A daemon-like join window (5.5 s, the last 3 s the daemon's probe: 0.5 m/s forward
    and 0.3 m/s up, then back) with two anchors, the follower's broadcast error drifting
    with a 1.5 s correlation time (as the SITL neighbour's did: 0.35 m over the window with
    sigma ~0.17 m per axis), the leader turning: over 20 windows every yaw error is inside
    3.5 sigma (Gaussian: P(|z| > 3.5) = 5e-4 per window) and the mean squared yaw z is below
    the 99.5 % point of chi2(20) / 20 (2.0)."""
    rng = np.random.default_rng(21)
    k_steps, hover = 110, 50
    poses, tw = simulate(rng, own_moves=False, z_spread=True, K=k_steps)
    tw[:, 1] = 0.0
    probe = np.arange(k_steps) >= hover
    first = np.arange(k_steps) < hover + (k_steps - hover) // 2
    tw[:, 1, 0] = np.where(probe, np.where(first, 0.5, -0.5), 0.0)
    tw[:, 1, 2] = np.where(probe, np.where(first, 0.3, -0.3), 0.0)
    tw[:, 0, 3] = 0.8 * np.sin(0.9 * np.arange(k_steps) * DT)      # the leader turns
    poses, tw = _resimulate(poses[0], tw)
    true = leader_frame(poses[k_steps, 0], poses[k_steps, 1])
    z = []
    for _ in range(20):
        inputs, rs = _drifting_window(rng, poses, tw, k_steps, tau_s=1.5)
        fix = fix_from_ranges(inputs, DT, rs)
        z.append(float(wrap_angle(fix.x[3] - true[3])) / math.sqrt(fix.P[3, 3]))
    assert np.all(np.abs(z) < 3.5), np.round(z, 2)
    assert np.mean(np.square(z)) < chi2.ppf(0.995, 20) / 20, np.round(z, 2)


SITL_WINDOWS = Path(__file__).parent / "data" / "sitl_join_windows.npz"


def _sitl_window(data, tag):
    rs = []
    for k, r, v, a, pos, cov in zip(data[f"{tag}_k"], data[f"{tag}_range_m"], data[f"{tag}_var_m2"],
                                    data[f"{tag}_anchor"], data[f"{tag}_anchor_pos"],
                                    data[f"{tag}_anchor_cov"]):
        rs.append(WindowRange(int(k), float(r), float(v), 0) if a == 0 else
                  WindowRange(int(k), float(r), float(v), int(a), pos, cov))
    return data[f"{tag}_inputs"], rs, data[f"{tag}_truth_end"]


@pytest.mark.parametrize("tag", ["a", "b"])
def test_the_recorded_sitl_join_windows_give_an_honest_yaw(tag):
    """Two join windows recorded by the restarted daemon 3 of `cg-sim run --fault
    restart:vehicle=3,at=2,after=0.5` (tests/system/test_restart.py; the inputs and ranges
    the daemon collected, its neighbour's broadcast estimates, and the truth from the run's
    recording at the window's end).  With one constant error per anchor over the window the
    fix put the yaw 6.3 and 4.4 sigma off (the neighbour's error moved 0.35 m meanwhile; the
    system test failed in 5 of 7 runs): asserted, so that the data still shows the failure.
    With one error per ANCHOR_SEGMENT_S: inside 3.5 sigma, and the position inside its
    covariance (99.9 % of chi2(3))."""
    data = np.load(SITL_WINDOWS)
    inputs, rs, true = _sitl_window(data, tag)
    const = fix_from_ranges(inputs, DT, rs, seed=3, anchor_segment_s=None)
    assert abs(wrap_angle(const.x[3] - true[3])) > 3.5 * math.sqrt(const.P[3, 3])
    fix = fix_from_ranges(inputs, DT, rs, seed=3)
    e = fix.x - true
    e[3] = wrap_angle(e[3])
    assert abs(e[3]) < 3.5 * math.sqrt(fix.P[3, 3]), (e, fix.P[3, 3])
    assert e[:3] @ np.linalg.solve(fix.P[:3, :3], e[:3]) < chi2.ppf(0.999, 3), (e, fix.P)


def _resimulate(pose0, tw):
    """World poses from ``pose0`` (n, 4) and the twists (K, n, 4), 200 Euler substeps."""
    K_, n = tw.shape[0], tw.shape[1]
    poses = np.zeros((K_ + 1, n, 4))
    poses[0] = pose0
    h = DT / 200
    for k in range(K_):
        p = poses[k].copy()
        for _ in range(200):
            c, s = np.cos(p[:, 3]), np.sin(p[:, 3])
            p[:, 0] += h * (c * tw[k, :, 0] - s * tw[k, :, 1])
            p[:, 1] += h * (s * tw[k, :, 0] + c * tw[k, :, 1])
            p[:, 2] += h * tw[k, :, 2]
            p[:, 3] += h * tw[k, :, 3]
        poses[k + 1] = p
    return poses, tw


def _leader_only_probe_window(seed):
    """The daemon rejoin test's weak geometry (tests/daemon/test_rejoin.py): the leader
    circling at 0.3 m/s and 0.15 rad/s (from a random point of its circle), the only anchor;
    the follower 4.7 m away, 0.8 m below, hovering 2.5 s, then the probe (0.5 m/s forward
    and 0.3 m/s up, ramped at 1 m/s^2, for 1.5 s each way), then 0.5 s of hover; both
    directions of the pair ranged at every step (the daemon test's 20 Hz radio)."""
    rng = np.random.default_rng(seed)
    n_hover, n_probe, n_after = 50, 60, 10
    K_ = n_hover + n_probe + n_after
    tw = np.zeros((K_, 2, 4))
    tw[:, 0] = [0.3, 0.0, 0.0, 0.15]
    t_p = (np.arange(K_) - n_hover) * DT
    half = 0.5 * n_probe * DT
    probe = (t_p >= 0) & (t_p < 2 * half)
    out, back = t_p < half, t_p - half

    def ramp(t, v):                          # 1 m/s^2 to speed v
        return v * np.clip(t / v, 0.0, 1.0)
    tw[:, 1, 0] = np.where(probe, np.where(out, ramp(t_p, 0.5), -ramp(back, 0.5)), 0.0)
    tw[:, 1, 2] = np.where(probe, np.where(out, ramp(t_p, 0.3), -ramp(back, 0.3)), 0.0)
    ph = rng.uniform(0.0, 2 * math.pi)
    lead0 = [2 * math.sin(ph), 2 - 2 * math.cos(ph), 0.0, ph]
    poses, _ = _resimulate(np.array([lead0, [3.5, -1.0, -0.8, 0.3]]), tw)
    rs = []
    for k in range(K_ + 1):
        d = float(np.linalg.norm(poses[k, 1, :3] - poses[k, 0, :3]))
        rs.extend(WindowRange(k, d + rng.normal(0.0, math.sqrt(WEAK_R_VAR)), WEAK_R_VAR, 0)
                  for _ in range(2))
    return tw, rs, leader_frame(poses[K_, 0], poses[K_, 1])


def _yaw_quadrature(tw, rs, n_yaw=72, n_starts=20, s_pos=14.0):
    """An independent posterior of a leader-only window: for each of ``n_yaw`` yaws, the
    position by least squares from ``n_starts`` directions on the first range's sphere,
    each minimum weighted by its Laplace mass and the module's priors.  Returns the mean and
    covariance at the window's end (yaw unwrapped about the mean)."""
    from scipy.optimize import least_squares
    model = WindowModel(tw, DT)
    ks = np.array([r.k for r in rs])
    zs = np.array([r.range_m for r in rs])
    w = 1.0 / math.sqrt(rs[0].var_m2)
    radius = float(np.mean(zs[ks <= 4]))
    dirs = np.random.default_rng(0).normal(size=(n_starts, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    ends, covs, logw = [], [], []
    for yaw in -math.pi + (np.arange(n_yaw) + 0.5) * 2 * math.pi / n_yaw:
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        shift = model.e[ks] @ R.T - model.f[ks]

        def res(p):
            q = np.einsum("mij,j->mi", model.M[ks], p) + shift
            return np.concatenate([(np.linalg.norm(q, axis=1) - zs) * w, p / s_pos])
        found = []
        for u in dirs:
            sol = least_squares(res, model.M[0].T @ (radius * u - shift[0]), method="lm")
            if any(np.linalg.norm(sol.x - f) < 0.05 for f in found):
                continue
            found.append(sol.x)
            C = np.linalg.inv(sol.jac.T @ sol.jac)
            ends.append(model.state(np.array([*sol.x, yaw]), model.K))
            covs.append(model.M[-1] @ C @ model.M[-1].T)
            logw.append(-sol.cost + 0.5 * np.linalg.slogdet(C)[1]
                        - 0.5 * yaw ** 2 / YAW_UNINFORMED_VAR)
    wt = np.exp(np.array(logw) - max(logw))
    wt /= wt.sum()
    ends = np.array(ends)
    mu_yaw = math.atan2(wt @ np.sin(ends[:, 3]), wt @ np.cos(ends[:, 3]))
    ends[:, 3] = mu_yaw + wrap_angle(ends[:, 3] - mu_yaw)
    mean = wt @ ends
    P = np.zeros((4, 4))
    for wi, x, C in zip(wt, ends, covs):
        P[:3, :3] += wi * C
        P += wi * np.outer(x - mean, x - mean)
    return mean, P


def test_a_leader_only_window_with_a_short_probe_matches_a_yaw_quadrature():
    """With the leader the only anchor and a 3 s probe, the posterior is a thin ridge in
    (position, yaw): the ranges pin the position for each yaw, hardly the yaw.  Samples from
    the minima and the range shell alone missed most of it; in this window the fix's
    position covariance was so small that the truth's NEES was 373 (3 dof), where the
    quadrature's is 2.3.  Now the fix follows the ridge (planner.rejoin._ridge): its
    moments agree with a yaw quadrature's (72 yaws x 20 least-squares starts, Laplace in the
    position): the position covariances' ratio within [1/2, 2] in every direction (the
    sampler's estimate has an effective size >= 300, the quadrature 5 degree steps: both
    within a few tens of percent) and the means within one sigma of the quadrature's."""
    tw, rs, true = _leader_only_probe_window(38)
    mean, P = _yaw_quadrature(tw, rs)
    e_ref = mean[:3] - true[:3]
    assert e_ref @ np.linalg.solve(P[:3, :3], e_ref) < chi2.ppf(0.999, 3)   # the reference
    fix = fix_from_ranges(tw, DT, rs, seed=3)
    L = np.linalg.cholesky(P[:3, :3])
    ratio = np.linalg.eigvalsh(np.linalg.solve(L, np.linalg.solve(L, fix.P[:3, :3]).T))
    assert 0.5 < ratio.min() and ratio.max() < 2.0, ratio
    d = fix.x - mean
    d[3] = wrap_angle(d[3])
    assert d[:3] @ np.linalg.solve(P[:3, :3], d[:3]) < 1.0, (d, P)
    assert abs(d[3]) < math.sqrt(P[3, 3]), (d, P[3, 3])


def test_leader_only_windows_with_a_short_probe_give_honest_covariances_monte_carlo():
    """12 such windows (the leader starting from 12 points of its circle): whatever the
    posterior's shape, the truth's mean squared Mahalanobis distance is the dimension when
    the covariance is the posterior's (E[e' P^-1 e] = trace(P^-1 Cov e)): the mean position
    NEES is below the 99.9 % point of chi2(36) / 12 (5.3) and the mean squared yaw z below
    that of chi2(12) / 12 (2.7).  Before the ridge: mean NEES 38 over these 12 (one 373)."""
    nees, z2 = [], []
    for seed in range(30, 42):
        tw, rs, true = _leader_only_probe_window(seed)
        fix = fix_from_ranges(tw, DT, rs, seed=3)
        e = fix.x - true
        e[3] = wrap_angle(e[3])
        nees.append(float(e[:3] @ np.linalg.solve(fix.P[:3, :3], e[:3])))
        z2.append(float(e[3] ** 2 / fix.P[3, 3]))
    assert np.mean(nees) < chi2.ppf(0.999, 36) / 12, np.round(nees, 1)
    assert np.mean(z2) < chi2.ppf(0.999, 12) / 12, np.round(z2, 2)
