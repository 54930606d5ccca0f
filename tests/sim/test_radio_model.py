"""Statistics of the ranging-radio model match its configuration.

Tolerances come from the sample size.  With n independent samples of standard deviation
sigma, the sample mean has standard error sigma / sqrt(n) and the sample variance
sigma^2 sqrt(2 / (n - 1)) (Gaussian); a proportion p has standard error
sqrt(p (1 - p) / n).  Every check allows 5 standard errors: a correct model fails one
with probability ~6e-7 (the generator is seeded, so the tests are also deterministic).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.radio_model import RadioConfig, RangeMeasurement, RangingRadioModel

N = 20_000
K = 5.0


def _errors(model: RangingRadioModel, d: float, blocked: bool = False, pair=(0, 1)) -> np.ndarray:
    out = [model.measure_pair(*pair, d, blocked) for _ in range(N)]
    return np.array([r for r in out if r is not None]) - d


def test_gaussian_noise_mean_and_variance_match_the_configuration():
    cfg = RadioConfig(noise_variance_m2=0.03)
    e = _errors(RangingRadioModel(2, cfg, rng=1), d=4.0)
    sigma2 = cfg.noise_variance_m2
    assert len(e) == N
    assert abs(e.mean()) < K * math.sqrt(sigma2 / N)
    assert abs(e.var(ddof=1) - sigma2) < K * sigma2 * math.sqrt(2.0 / (N - 1))


def test_per_pair_bias_shifts_the_mean():
    cfg = RadioConfig(noise_variance_m2=0.01)
    model = RangingRadioModel(3, cfg, rng=2, pair_bias_m={(0, 1): 0.08, (1, 2): -0.05})
    assert model.pair_bias_m[(0, 2)] == 0.0
    for pair, bias in [((0, 1), 0.08), ((2, 1), -0.05)]:
        e = _errors(model, 3.0, pair=pair)
        assert abs(e.mean() - bias) < K * math.sqrt(cfg.noise_variance_m2 / N)
    drawn = RangingRadioModel(40, RadioConfig(pair_bias_std_m=0.05), rng=3).pair_bias_m
    b = np.array(list(drawn.values()))          # 780 pairs
    assert abs(b.std(ddof=1) - 0.05) < K * 0.05 / math.sqrt(2 * (len(b) - 1))


def test_outlier_rate_and_magnitude():
    cfg = RadioConfig(noise_variance_m2=1e-4, outlier_probability=0.05, outlier_magnitude_m=2.0)
    e = _errors(RangingRadioModel(2, cfg, rng=4), d=5.0)
    # an outlier term is uniform in [-2, 2]; with sigma = 1 cm, |e| > 0.1 m flags an
    # outlier except those with |o| < 0.1 m (a fraction 0.05 of them): expected 0.95 p
    frac = np.mean(np.abs(e) > 0.1)
    p = 0.05 * 0.95
    assert abs(frac - p) < K * math.sqrt(p * (1 - p) / N)
    assert np.abs(e).max() <= 2.0 + 0.06


def test_packet_loss_rises_near_max_range_and_nothing_beyond_du():
    cfg = RadioConfig(loss_probability=0.02, edge_loss_probability=0.3, edge_loss_start_m=5.0)
    model = RangingRadioModel(2, cfg, rng=5)
    for d, p in [(2.0, 0.02), (6.0, 0.02 + 0.3 * 0.5), (6.99, model.loss_probability(6.99))]:
        lost = np.mean([model.measure_pair(0, 1, d, False) is None for _ in range(N)])
        assert abs(lost - p) < K * math.sqrt(p * (1 - p) / N), (d, lost, p)
    assert model.loss_probability(4.0) < model.loss_probability(6.0) < model.loss_probability(6.9)
    assert all(model.measure_pair(0, 1, 7.01, False) is None for _ in range(1000))


def test_blocked_line_of_sight_adds_a_positive_bias():
    cfg = RadioConfig(noise_variance_m2=0.01, nlos_bias_mean_m=0.3)
    e = _errors(RangingRadioModel(2, cfg, rng=6), d=3.0, blocked=True)
    # excess ~ Exponential(mean 0.3), std 0.3, plus noise: std sqrt(0.09 + 0.01)
    assert abs(e.mean() - 0.3) < K * math.sqrt((0.09 + 0.01) / N)
    assert np.median(e) > 0.1


def test_scheduled_sampling_rate_tdma_and_injected_line_of_sight():
    cfg = RadioConfig(rate_hz=10.0, noise_variance_m2=0.0, nlos_bias_mean_m=0.5)
    blocked_pairs = {(0, 2)}
    model = RangingRadioModel(3, cfg, rng=7, line_of_sight=lambda i, j: (min(i, j), max(i, j)) not in blocked_pairs)
    pos = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [0.0, 4.0, 1.0]])
    got: list[RangeMeasurement] = []
    dt = 0.002
    for k in range(int(round(2.0 / dt))):     # 2 s
        got += model.sample(k * dt, pos)
    by_pair: dict = {}
    for m in got:
        by_pair.setdefault((m.initiator, m.responder), []).append(m)
    assert sorted(by_pair) == [(0, 1), (0, 2), (1, 2)]
    for pair, ms in by_pair.items():
        assert len(ms) == 20                   # 10 Hz for 2 s
        times = np.array([m.time_s for m in ms])
        assert np.allclose(np.diff(times), 0.1, atol=dt + 1e-9)
    # TDMA: pairs are offset by a third of the period
    firsts = sorted(ms[0].time_s for ms in by_pair.values())
    assert np.allclose(np.diff(firsts), 0.1 / 3, atol=dt + 1e-9)
    assert all(m.range_m == pytest.approx(3.0) for m in by_pair[(0, 1)])
    assert all(m.range_m > 4.0 for m in by_pair[(0, 2)])    # NLOS: only longer
    assert all(m.variance_m2 == 0.0 for m in got)


def test_with_the_world_line_of_sight_helper():
    from sim.world import BoxObstacle, World, ground_poses
    world = World.build(2, ground_poses([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]),
                        obstacles=[BoxObstacle((2.0, 0.0, 1.0), (0.2, 1.0, 1.0))])
    model = RangingRadioModel(2, RadioConfig(noise_variance_m2=0.0, nlos_bias_mean_m=0.3), rng=8,
                              line_of_sight=world.line_of_sight)
    ms = model.sample(0.0, world.positions_enu_m())
    assert len(ms) == 1 and ms[0].range_m > 4.0


def test_bad_configuration_and_input_are_clear_errors():
    with pytest.raises(ValueError, match="rate_hz"):
        RadioConfig(rate_hz=0.0)
    with pytest.raises(ValueError, match="outlier_probability"):
        RadioConfig(outlier_probability=1.5)
    with pytest.raises(ValueError):
        RadioConfig(loss_probability=0.8, edge_loss_probability=0.5)
    model = RangingRadioModel(3, rng=0)
    with pytest.raises(ValueError, match="shape"):
        model.sample(0.0, np.zeros((2, 3)))
    with pytest.raises(ValueError):
        model.measure_pair(0, 1, -1.0, False)
    with pytest.raises(ValueError, match="pair"):
        RangingRadioModel(3, pair_bias_m={(1, 0): 0.1})
