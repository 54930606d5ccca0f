"""The simulated radio driver over real Zenoh (loopback TCP): the ranges a subscriber
receives have the configured statistics, keys, ids, time stamps and variance, and the
simulation clock reaches a subscriber tick by tick.

Statistics are checked within 5 standard errors (n ~ 3000-6000 ranges): mean error
(SE = sigma / sqrt(n)), sample variance (SE = sigma^2 sqrt(2 / (n - 1)) for Gaussian noise)
and the loss rate (SE = sqrt(p (1 - p) / n)).
"""

from __future__ import annotations

import itertools
import math
import socket

import numpy as np
import pytest

from planner.peers import Kind, PeerBus, zenoh_config
from sim.clock import ClockPublisher, TickBarrier
from sim.radio import RadioDriver
from sim.radio_model import RadioConfig, RangingRadioModel

POSITIONS = np.array([[0.0, 0.0, 3.0], [3.0, 0.0, 3.0], [0.0, 4.0, 3.5], [9.0, 0.0, 3.0]])
IDS = (1, 2, 3, 4)        # vehicle 4 is beyond Du (7 m) of vehicles 1 and 3, 6 m from 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def buses():
    ep = f"tcp/127.0.0.1:{_free_port()}"
    sub = PeerBus("radiotest", None).open(zenoh_config(listen=[ep]))
    pub = PeerBus("radiotest", None, kinds=[Kind.STATUS]).open(
        zenoh_config(listen=["tcp/127.0.0.1:0"], connect=[ep]))
    try:
        yield sub, pub
    finally:
        pub.close()
        sub.close()


def _wait_connected(sub, pub, timeout_s=10.0) -> int:
    """Publish probe ranges (vehicles 99 -> 98) until the subscriber gets one (the sessions
    are connected); empty its queue; return its accepted-range count."""
    from planner.peers import Range
    for k in range(1, int(timeout_s / 0.05)):
        pub.publish_range(Range(99, 98, k * 1e-3, 1.0, 0.01))
        if sub.wait_until(lambda: sub.counters().get("range.accepted", 0) > 0, 0.05):
            sub.wait_until(lambda: False, 0.2)     # stragglers of the probe
            sub.drain_ranges()
            return sub.counters()["range.accepted"]
    raise AssertionError("subscriber never connected")


def test_published_ranges_reach_a_subscriber_with_the_configured_statistics(buses):
    sub, pub = buses
    base = _wait_connected(sub, pub)
    cfg = RadioConfig(rate_hz=10.0, noise_variance_m2=0.04, loss_probability=0.2)
    model = RangingRadioModel(len(IDS), cfg, rng=7)
    radio = RadioDriver(model, pub, IDS)
    dt, t_end = 0.002, 250.0
    published, got = [], []
    for k in range(1, int(round(t_end / dt)) + 1):
        published += radio.sample(k * dt, POSITIONS)
        if k % 2500 == 0:           # drain as we go (the queue holds 4096)
            sub.wait_until(lambda: sub.counters()["range.accepted"] - base >= len(published), 10.0)
            got += sub.drain_ranges()
    assert sub.wait_until(lambda: sub.counters()["range.accepted"] - base >= len(published), 20.0)
    got += sub.drain_ranges()
    assert len(got) == len(published) == radio.stats.total
    assert sub.counters().get("range.queue_overflow", 0) == 0
    assert not any(".rejected." in k for k in sub.counters() if k.startswith("range"))

    dist = {(IDS[i], IDS[j]): float(np.linalg.norm(POSITIONS[i] - POSITIONS[j]))
            for i, j in itertools.combinations(range(len(IDS)), 2)}
    by_pair: dict = {}
    for r in got:
        assert r.measurer_id < r.peer_id          # the initiator measures and publishes
        assert r.variance_m2 == pytest.approx(cfg.noise_variance_m2)
        by_pair.setdefault((r.measurer_id, r.peer_id), []).append(r)
    # nothing beyond Du; everything within
    in_range = {p for p, d in dist.items() if d <= cfg.max_range_m}
    assert set(by_pair) == in_range
    assert (1, 4) not in by_pair and (3, 4) not in by_pair
    sigma = math.sqrt(cfg.noise_variance_m2)
    n_pairs = len(dist)
    for p, rs in by_pair.items():
        err = np.array([r.distance_m for r in rs]) - dist[p]
        n = err.size
        assert abs(err.mean()) < 5 * sigma / math.sqrt(n), (p, err.mean())
        assert abs(err.var(ddof=1) - sigma ** 2) < 5 * sigma ** 2 * math.sqrt(2 / (n - 1)), p
        exchanges = t_end * cfg.rate_hz
        loss = 1 - n / exchanges
        assert abs(loss - 0.2) < 5 * math.sqrt(0.2 * 0.8 / exchanges), (p, loss)
        # TDMA slot times: pair index q of P at (k + q / P) / rate
        q = list(itertools.combinations(range(len(IDS)), 2)).index((IDS.index(p[0]), IDS.index(p[1])))
        phase = (np.array([r.t_s for r in rs]) * cfg.rate_hz - q / n_pairs) % 1.0
        assert np.all(np.minimum(phase, 1 - phase) < dt * cfg.rate_hz + 1e-6)
    # time stamps strictly increase per pair (the bus would drop a replay)
    for rs in by_pair.values():
        t = np.array([r.t_s for r in rs])
        assert np.all(np.diff(t) > 0)


def test_radio_stamps_carry_the_time_offset_and_refuse_zero_variance(buses):
    sub, pub = buses
    _wait_connected(sub, pub)
    with pytest.raises(ValueError, match="variance"):
        RadioDriver(RangingRadioModel(2, RadioConfig(noise_variance_m2=0.0)), pub, (1, 2))
    with pytest.raises(ValueError, match="2 ids"):
        RadioDriver(RangingRadioModel(2, RadioConfig()), pub, (1, 2, 3))
    radio = RadioDriver(RangingRadioModel(2, RadioConfig(), rng=1), pub, (5, 9), time_offset_s=100.0)
    out = []
    for k in range(1, 200):
        out += radio.sample(k * 0.005, POSITIONS[:2])
    assert out and all(100.0 < r.t_s < 101.0 and (r.measurer_id, r.peer_id) == (5, 9) for r in out)
    assert sub.wait_until(lambda: len(sub.inbox.drain_ranges()) > 0, 5.0)


def test_clock_ticks_reach_a_subscriber_and_the_tick_barrier_waits_for_every_daemon(buses):
    sub, pub = buses
    _wait_connected(sub, pub)
    seen = []
    sub.on_message(lambda m: seen.append((m.step, m.t_s)), kinds=[Kind.CLOCK])
    clock = ClockPublisher(pub, 0.05)
    steps0 = None
    t = 0.0
    while t < 1.0:
        if clock.due(t):
            msg = clock.publish(t)
            steps0 = msg.step if steps0 is None else steps0
        t += 0.002
    assert sub.wait_until(lambda: any(s == clock.step - 1 for s, _ in seen), 5.0)
    ticks = [(s, ts) for s, ts in seen if s >= steps0]
    assert len(ticks) == clock.step - steps0 == 20
    assert np.allclose(np.diff([ts for _, ts in ticks]), 0.05, atol=0.0021)

    from planner.peers import TickAck
    barrier = TickBarrier((1, 2, 3))
    assert barrier.behind(0) == [1, 2, 3]
    barrier.on_message(TickAck(2, 0, 1e-6))
    barrier.on_message(TickAck(1, 0, 1e-6))
    barrier.on_message(TickAck(4, 5, 0.25))                # not one of the run's daemons
    assert barrier.behind(0) == [3] and barrier.steps() == {1: 0, 2: 0}
    assert barrier.wait_all(0, 0.05) is False and barrier.stalls == 1
    assert barrier.wait_all(0, 5.0, alive=lambda: False) is False and barrier.stalls == 2
    barrier.on_message(TickAck(3, 0, 1e-6))
    assert barrier.wait_all(0, 1.0) is True
    barrier.on_message(TickAck(3, 0, 1e-6))                # a replay changes nothing
    assert barrier.behind(1) == [1, 2, 3]
