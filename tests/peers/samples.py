"""Valid sample messages and hypothesis strategies for them (shared by the peers tests)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from planner.peers import (Clock, Health, LeaderTwist, Mode, Plan, Range, State, Status)
from planner.peers.wire import MAX_CONTROL_POINTS, MAX_COUNTERS

P0 = np.diag([0.4, 0.4, 0.4, 0.3])  # the paper's initial covariance


def plan(vehicle_id: int = 2, seq: int = 1, t_start_s: float = 10.0, n: int = 6,
         scale: float = 0.5) -> Plan:
    cp = scale * np.sin(np.arange(4 * n, dtype=float).reshape(4, n))
    return Plan(vehicle_id=vehicle_id, seq=seq, t_start_s=t_start_s, duration_s=15.0,
                control_points=cp, x_hat=np.array([1.0, -2.0, 0.5, 0.1]), P=P0)


def state(vehicle_id: int = 2, t_s: float = 10.0) -> State:
    return State(vehicle_id=vehicle_id, t_s=t_s, x_hat=np.array([1.0, 2.0, 3.0, -0.2]), P=P0)


def twist(t_s: float = 10.0, vehicle_id: int = 1) -> LeaderTwist:
    return LeaderTwist(vehicle_id=vehicle_id, t_s=t_s, v_body_flu_m_s=np.array([0.5, 0.0, 0.1]),
                       yaw_rate_rad_s=0.05)


def rng(measurer_id: int = 2, peer_id: int = 3, t_s: float = 10.0) -> Range:
    return Range(measurer_id=measurer_id, peer_id=peer_id, t_s=t_s, distance_m=4.2,
                 variance_m2=0.03)


def status(vehicle_id: int = 2, t_s: float = 10.0) -> Status:
    return Status(vehicle_id=vehicle_id, t_s=t_s, mode=Mode.RUNNING,
                  health=Health.RANGES | Health.SOLVER, last_solve_duration_s=0.031,
                  neighbour_ids=tuple(i for i in (1, 3, 4) if i != vehicle_id), counters={"plan.accepted": 12, "solves_failed": 0})


def clock(step: int = 1, t_s: float = 0.01) -> Clock:
    return Clock(t_s=t_s, step=step)


def all_samples():
    return [plan(), state(), twist(), rng(), status(), clock()]


# ------------------------------------------------------------------ hypothesis strategies

ids = st.integers(1, 0xFFFF)
times = st.floats(0.0, 1e9, allow_nan=False)
small = st.floats(-10.0, 10.0, allow_nan=False)


@st.composite
def covariances(draw):
    a = draw(arrays(np.float64, (4, 4), elements=st.floats(-3, 3)))
    p = a @ a.T + np.diag(draw(st.lists(st.floats(0, 5), min_size=4, max_size=4)))
    return 0.5 * (p + p.T)


@st.composite
def plans(draw):
    degree = draw(st.integers(1, 5))
    n = draw(st.integers(degree + 1, MAX_CONTROL_POINTS))
    cp = draw(arrays(np.float64, (4, n), elements=small))
    return Plan(vehicle_id=draw(ids), seq=draw(st.integers(0, 2**64 - 1)),
                t_start_s=draw(times), duration_s=draw(st.floats(0.01, 600)),
                control_points=cp, x_hat=np.array(draw(st.lists(small, min_size=4, max_size=4))),
                P=draw(covariances()), degree=degree)


@st.composite
def states(draw):
    return State(vehicle_id=draw(ids), t_s=draw(times),
                 x_hat=np.array(draw(st.lists(small, min_size=4, max_size=4))), P=draw(covariances()))


@st.composite
def twists(draw):
    return LeaderTwist(vehicle_id=draw(ids), t_s=draw(times),
                       v_body_flu_m_s=np.array(draw(st.lists(small, min_size=3, max_size=3))),
                       yaw_rate_rad_s=draw(small))


@st.composite
def ranges(draw):
    m = draw(ids)
    p = draw(ids.filter(lambda x: x != m))
    return Range(measurer_id=m, peer_id=p, t_s=draw(times), distance_m=draw(st.floats(0, 1000)),
                 variance_m2=draw(st.floats(1e-9, 1e4)))


counter_names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_.-", min_size=1,
                        max_size=48)


@st.composite
def statuses(draw):
    vid = draw(ids)
    nbs = draw(st.lists(ids.filter(lambda x: x != vid), max_size=64, unique=True))
    counters = draw(st.dictionaries(counter_names, st.integers(0, 2**64 - 1),
                                    max_size=MAX_COUNTERS))
    return Status(vehicle_id=vid, t_s=draw(times), mode=draw(st.sampled_from(list(Mode))),
                  health=Health(draw(st.integers(0, 127))),
                  last_solve_duration_s=draw(st.floats(0, 100)), neighbour_ids=tuple(nbs),
                  counters=counters)


@st.composite
def clocks(draw):
    return Clock(t_s=draw(times), step=draw(st.integers(0, 2**64 - 1)))


messages = st.one_of(plans(), states(), twists(), ranges(), statuses(), clocks())


def all_finite(msg) -> bool:
    """True if every float and array field of ``msg`` is finite."""
    from dataclasses import fields
    for f in fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, np.ndarray) and not np.all(np.isfinite(v)):
            return False
        if isinstance(v, float) and not np.isfinite(v):
            return False
    return True
