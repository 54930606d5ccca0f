"""The catch-up jump's process noise (``Daemon._gap_q``): a follower whose leader twists of a
stall were lost predicts over the gap with the leader's last twist held and its own last
twist flown on for BLIND_FLY_ON_S (then its failsafe's zero), each an unknown constant about
the assumed one with sigma |ref| / 2 + BLIND_SIGMA_FLOOR per component.

The truth is integrated independently (world-frame poses, 400 Euler substeps per second,
not the EKF's ZOH step), with the true twists drawn from that stated uncertainty; the EKF's
prediction over the whole gap (``DecentralizedEKF.predict(dt_s=gap, q_extra=...)``) must
cover the truth: the frame turning about the leader with its unknown yaw rate is the
nonlinear part the linear-growth sigma is argued to bound.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from planner.daemon import BLIND_FLY_ON_S, BLIND_SIGMA_FLOOR, Daemon
from planner.estimation import DecentralizedEKF
from planner.model import leader_frame_rate, leader_frame_state, wrap_angle
from planner.rejoin import YAW_UNINFORMED_VAR

GAP_S = 3.0                      # the soak's freeze
LEAD_REF = np.array([0.8, 0.0, 0.1, 0.5])      # the leader's last twist (FLU body; rad/s)
OWN_REF = np.array([0.5, 0.3, 0.0, 0.2])       # the follower's last measured twist
X0 = np.array([4.0, 2.0, -0.5, 0.7])           # its leader-frame state at the gap's start
P0 = np.diag([0.02, 0.02, 0.03, 0.005])        # a converged estimate


def _fly(pose, twist, seconds, n_sub=400):
    p = np.array(pose, dtype=float)
    h = seconds / max(1, round(n_sub * seconds))
    for _ in range(max(1, round(n_sub * seconds))):
        c, s = math.cos(p[3]), math.sin(p[3])
        p[:3] += h * np.array([c * twist[0] - s * twist[1], s * twist[0] + c * twist[1],
                               twist[2]])
        p[3] += h * twist[3]
    return p


def _draws(rng, n):
    s_lead = 0.5 * np.abs(LEAD_REF) + BLIND_SIGMA_FLOOR
    s_own = 0.5 * np.abs(OWN_REF) + BLIND_SIGMA_FLOOR
    for _ in range(n):
        yield LEAD_REF + rng.normal(0.0, s_lead), OWN_REF + rng.normal(0.0, s_own)


def _truth(lead_tw, own_tw, x0_err):
    lead0 = np.array([0.0, 0.0, 5.0, 0.0])
    x = X0 + x0_err
    own0 = np.array([x[0], x[1], 5.0 + x[2], x[3]])
    lead1 = _fly(lead0, lead_tw, GAP_S)
    own1 = _fly(_fly(own0, own_tw, BLIND_FLY_ON_S), np.zeros(4), GAP_S - BLIND_FLY_ON_S)
    return leader_frame_state(np.array([lead1, own1]))[0]


def _nees(q_extra, draws):
    out = []
    rng = np.random.default_rng(5)
    for lead_tw, own_tw in draws:
        ekf = DecentralizedEKF(1, X0, P0)
        u_gap = OWN_REF * min(GAP_S, BLIND_FLY_ON_S) / GAP_S
        assert ekf.predict(u_gap, LEAD_REF, dt_s=GAP_S, q_extra=q_extra)
        true = _truth(lead_tw, own_tw, rng.multivariate_normal(np.zeros(4), P0))
        e = ekf.x_hat_i - true
        e[3] = wrap_angle(e[3])
        out.append(float(e @ np.linalg.solve(ekf.P_i, e)))
    return np.array(out)


def test_the_gap_noise_covers_a_leader_and_own_twist_unknown_over_the_gap_monte_carlo():
    """200 draws: every NEES (4 dof) below the 99.9 % point of chi2(4) and the mean below 4
    (the noise is argued as a bound: larger than the truth's spread); without it the same
    draws are far outside (mean NEES above 100: the soak's NEES-260 State after a freeze)."""
    draws = list(_draws(np.random.default_rng(11), 200))
    q = Daemon._gap_q(GAP_S, OWN_REF, LEAD_REF, X0, P0[3, 3])
    nees = _nees(q, draws)
    assert nees.max() < chi2.ppf(0.999, 4), np.sort(nees)[-5:]
    assert nees.mean() < 4.0, nees.mean()
    assert _nees(None, draws).mean() > 100.0


def test_the_gap_noise_never_grows_the_yaw_past_an_unknown_angle():
    q = Daemon._gap_q(30.0, OWN_REF, LEAD_REF, X0, 0.5)
    assert abs(q[3, 3] - (YAW_UNINFORMED_VAR - 0.5)) < 1e-12
    assert np.all(np.diag(q)[:3] > 0) and np.allclose(q, np.diag(np.diag(q)))
    assert Daemon._gap_q(30.0, OWN_REF, LEAD_REF, X0, 4.0)[3, 3] == 0.0


# ----------------------------------------------------------- a held twist, stepped through
HOLD_S, TS = 0.5, 0.05            # a short forward clock jump: 10 steps, below the catch-up
TURNING = np.array([0.4, 0.0, 0.0, 0.65])      # the soak's leader at its clock jump
FAR = np.array([8.0, -4.0, 0.3, 1.2])          # a follower 9 m from it, hovering


def _held_prediction(x0, q_on: bool):
    """The daemon's catch-up: HOLD_S in TS steps, the leader's last twist held, each step's
    extra noise the held-twist increment over its age interval."""
    ekf = DecentralizedEKF(1, x0, P0)
    for k in range(round(HOLD_S / TS)):
        q = Daemon.held_twist_q(k * TS, (k + 1) * TS, TURNING, ekf.x_hat_i, ekf.P_i[3, 3]) \
            if q_on else None
        assert ekf.predict(np.zeros(4), TURNING, dt_s=TS, q_extra=q)
    return ekf


def _hold_truth(lead_tw, x0):
    lead0 = np.array([0.0, 0.0, 5.0, 0.0])
    own = np.array([x0[0], x0[1], 5.0 + x0[2], x0[3]])
    return leader_frame_state(np.array([_fly(lead0, lead_tw, HOLD_S), own]))[0]


def _hold_nees(ekf, true):
    e = ekf.x_hat_i - true
    e[3] = wrap_angle(e[3])
    return float(e @ np.linalg.solve(ekf.P_i, e))


def test_a_held_twist_stepped_through_is_covered_monte_carlo():
    """The leader's true twist over the hold drawn from the stated uncertainty about the held
    one (a stall: it flew on), the truth integrated independently: every NEES below the
    99.9 % point of chi2(4), and the mean that of chi2(4), 4, within 4 standard errors
    (sd sqrt(8 / 200) = 0.2): the noise is the first-order covariance, not a bound;
    measured 3.56.  Without the held-twist noise the mean is 163 (the turn times 9 m is
    metres against a 0.15 m sigma)."""
    rng = np.random.default_rng(3)
    s_lead = 0.5 * np.abs(TURNING) + BLIND_SIGMA_FLOOR
    with_q, without = [], []
    ekf_q, ekf_0 = _held_prediction(FAR, True), _held_prediction(FAR, False)
    for _ in range(200):
        x0 = FAR + rng.multivariate_normal(np.zeros(4), P0)
        true = _hold_truth(TURNING + rng.normal(0.0, s_lead), x0)
        with_q.append(_hold_nees(ekf_q, true))
        without.append(_hold_nees(ekf_0, true))
    with_q, without = np.array(with_q), np.array(without)
    assert with_q.max() < chi2.ppf(0.999, 4), np.sort(with_q)[-5:]
    assert abs(with_q.mean() - 4.0) < 4 * math.sqrt(8 / with_q.size), with_q.mean()
    assert without.mean() > 30.0, without.mean()


def test_a_forward_clock_jump_stepped_through_with_a_held_twist_stays_consistent():
    """A clock jump: no time passed for anyone, so the leader's true motion over the hold is
    none, while the held twist turns the frame by 0.65 rad/s x 0.5 s = 0.33 rad (3 m at
    9 m: session 8's soak).  With the held-twist noise that is inside the 99.9 % ellipsoid;
    without it the NEES is in the hundreds (the ranges would be gated)."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        x0 = FAR + rng.multivariate_normal(np.zeros(4), P0)
        true = leader_frame_state(np.array([[0.0, 0.0, 5.0, 0.0],
                                            [x0[0], x0[1], 5.0 + x0[2], x0[3]]]))[0]
        assert _hold_nees(_held_prediction(FAR, True), true) < chi2.ppf(0.999, 4)
        assert _hold_nees(_held_prediction(FAR, False), true) > 100.0


def test_held_twist_noise_is_the_increment_of_a_linear_growth():
    ref, x = TURNING, FAR
    whole = Daemon.held_twist_q(0.0, HOLD_S, ref, x)
    steps = sum(Daemon.held_twist_q(k * TS, (k + 1) * TS, ref, x) for k in range(10))
    assert np.allclose(whole, steps, rtol=1e-12)
    assert np.allclose(whole, whole.T) and np.linalg.eigvalsh(whole).min() > 0
    # against B S B^T a^2 with B the input Jacobian of eq. (2) by central differences
    s = 0.5 * np.abs(ref) + BLIND_SIGMA_FLOOR
    b = np.empty((4, 4))
    for k in range(4):
        du = np.zeros(4)
        du[k] = 1e-6
        b[:, k] = (leader_frame_rate(x, np.zeros(4), ref + du)
                   - leader_frame_rate(x, np.zeros(4), ref - du)) / 2e-6
    assert np.allclose(whole, b @ np.diag(s ** 2) @ b.T * HOLD_S ** 2, rtol=1e-6)
    # the yaw is capped at an unknown angle's variance, the turn's correlation kept
    capped = Daemon.held_twist_q(0.0, 30.0, ref, x, yaw_var=0.5)
    assert math.isclose(capped[3, 3], YAW_UNINFORMED_VAR - 0.5)
    assert math.isclose(capped[0, 3], -x[1] * (YAW_UNINFORMED_VAR - 0.5))


def test_the_daemons_held_twist_bookkeeping_adds_each_age_once():
    """``Daemon._held_twist_q`` over the steps of one held stretch: the increments add up to
    the whole stretch's noise (each age interval once, from the sample's time on), a step
    with a fresh twist ends the stretch, and a new held sample starts its own."""
    d = object.__new__(Daemon)            # the bookkeeping only: no bus, link or loop
    d._held_twist, d._held_var_t_s, d._held_var_age_s = None, math.nan, 0.0
    t_sample = 10.0
    d._held_twist = (t_sample, TURNING)
    total = sum(d._held_twist_q(t_sample + 0.3 + k * TS, FAR, 0.0) for k in range(10))
    assert np.allclose(total, Daemon.held_twist_q(0.0, 0.3 + 9 * TS, TURNING, FAR))
    assert d._held_twist_q(t_sample + 0.3 + 9 * TS, FAR, 0.0) is None   # that age is covered
    d._held_twist = None                  # a fresh twist: the stretch ends
    assert d._held_twist_q(t_sample + 1.0, FAR, 0.0) is None
    d._held_twist = (t_sample + 2.0, TURNING)   # a new held sample: from its own time
    q = d._held_twist_q(t_sample + 2.4, FAR, 0.0)
    assert np.allclose(q, Daemon.held_twist_q(0.0, 0.4, TURNING, FAR))
