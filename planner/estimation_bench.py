"""Benchmark and Monte Carlo consistency runs of :mod:`planner.estimation`.

    python -m planner.estimation_bench            # timing table
    python -m planner.estimation_bench --json     # the same as JSON
    python -m planner.estimation_bench --nees 50  # also a Monte Carlo NEES run (50 runs)

The simulation helpers (random exciting inputs, noisy ordered-pair ranges, closed loops of
both filters) are reused by ``tests/unit/test_estimation.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from planner.estimation import (CentralizedEKF, DecentralizedEKF, EstimationConfig,
                                RangeMeasurement, nees)
from planner.model import KAPPA, leader_frame_state, propagate_global, wrap_angle

__all__ = ["random_inputs", "random_formation", "simulate_truth", "measure_ranges",
           "RunResult", "run_centralized", "run_decentralized", "main"]


def random_inputs(rng: np.random.Generator, n_robots: int, n_steps: int, dt_s: float,
                  n_harmonics: int = 3, f_max_hz: float = 0.25) -> np.ndarray:
    """Smooth random body twists (K, N, 4), each component a sum of sinusoids with |u| <= 1."""
    t = np.arange(n_steps) * dt_s
    amp = rng.uniform(0.0, 1.0, (n_robots, KAPPA, n_harmonics))
    amp /= np.maximum(1.0, amp.sum(axis=-1, keepdims=True))
    freq = rng.uniform(0.02, f_max_hz, (n_robots, KAPPA, n_harmonics))
    phase = rng.uniform(0.0, 2 * np.pi, (n_robots, KAPPA, n_harmonics))
    u = np.einsum("nch,knch->knc", amp,
                  np.sin(2 * np.pi * freq[None] * t[:, None, None, None] + phase[None]))
    return np.clip(u, -1.0, 1.0)


def random_formation(rng: np.random.Generator, n_robots: int, r_min: float = 2.0,
                     r_max: float = 5.0) -> np.ndarray:
    """Global poses (N, 4): leader at the origin with yaw 0, followers at r_min..r_max of it."""
    q0 = np.zeros((n_robots, 4))
    for k in range(1, n_robots):
        while True:
            p = rng.uniform(-r_max, r_max, 3)
            p[2] *= 0.4
            d = np.linalg.norm(p)
            if r_min <= d <= r_max and all(np.linalg.norm(p - q0[m, :3]) >= 1.0 for m in range(1, k)):
                break
        q0[k, :3] = p
        q0[k, 3] = rng.uniform(-np.pi, np.pi)
    return q0


def simulate_truth(q0, inputs, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Global poses (K+1, N, 4) and leader-frame states (K+1, N-1, 4) under ZOH inputs."""
    q = propagate_global(q0, inputs, dt_s)
    return q, leader_frame_state(q)


def measure_ranges(rng: np.random.Generator, q_k: np.ndarray, r_m2: float,
                   d_up_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Noisy ranges of all ordered pairs (i, j), i != j, within d_up_m: pairs (M, 2), d (M,)."""
    n = q_k.shape[0]
    ii, jj = np.nonzero(~np.eye(n, dtype=bool))
    d_true = np.linalg.norm(q_k[ii, :3] - q_k[jj, :3], axis=1)
    m = d_true <= d_up_m
    pairs = np.stack([ii[m], jj[m]], axis=1)
    return pairs, d_true[m] + rng.normal(0.0, np.sqrt(r_m2), m.sum())


@dataclass
class RunResult:
    """Errors and covariances of one closed-loop run at every step (index 0 = t0)."""

    x_true: np.ndarray    # (K+1, N-1, 4)
    x_hat: np.ndarray     # (K+1, N-1, 4)
    P: np.ndarray         # (K+1, N-1, 4, 4) diagonal blocks
    nees: np.ndarray      # (K+1,) of the whole state (centralized) or sum of blocks
    nees_blocks: np.ndarray  # (K+1, N-1) per-follower NEES

    def error(self) -> np.ndarray:
        e = self.x_true - self.x_hat
        e[..., 3] = wrap_angle(e[..., 3])
        return e

    def rmse(self, k: int = -1) -> float:
        """RMSE over all components of the state at step k (m and rad mixed, as the paper)."""
        return float(np.sqrt(np.mean(self.error()[k] ** 2)))


def _blocks(P_full: np.ndarray, n_f: int) -> np.ndarray:
    return np.stack([P_full[KAPPA * k:KAPPA * (k + 1), KAPPA * k:KAPPA * (k + 1)] for k in range(n_f)])


def run_centralized(rng, q0, inputs, config: EstimationConfig, x0_hat=None,
                    d_up_sim_m: float = np.inf) -> RunResult:
    """Closed loop of the centralized EKF on a noisy simulation; x0_hat default ~ N(x0, P0)."""
    dt = config.ts_s
    _, x_true = simulate_truth(q0, inputs, dt)
    n_f = x_true.shape[1]
    if x0_hat is None:
        x0_hat = x_true[0] + rng.normal(size=(n_f, KAPPA)) * np.sqrt(np.asarray(config.p0_diag))
    q_all = propagate_global(q0, inputs, dt)
    ekf = CentralizedEKF(n_f + 1, x0_hat, config=config)
    k_steps = inputs.shape[0]
    xs = np.empty_like(x_true)
    Ps = np.empty((k_steps + 1, n_f, KAPPA, KAPPA))
    ne = np.empty(k_steps + 1)
    nb = np.empty((k_steps + 1, n_f))

    def record(k):
        xs[k] = ekf.x_hat
        Ps[k] = _blocks(ekf.P, n_f)
        ne[k] = nees(x_true[k], ekf.x, ekf.P)
        nb[k] = [nees(x_true[k, m], xs[k, m], Ps[k, m]) for m in range(n_f)]

    record(0)
    for k in range(k_steps):
        ekf.predict(inputs[k])
        pairs, d = measure_ranges(rng, q_all[k + 1], config.r_m2, d_up_sim_m)
        ekf.update(pairs, d)
        record(k + 1)
    return RunResult(x_true, xs, Ps, ne, nb)


def run_decentralized(rng, q0, inputs, config: EstimationConfig, x0_hat=None,
                      d_up_sim_m: float = np.inf) -> RunResult:
    """Closed loop of N-1 decentralized EKFs exchanging their predicted estimates each step.

    Protocol per step: every follower predicts, broadcasts (x_hat_j, P_j) of the prediction,
    then updates with all ranges that involve it (both directions, leader included).
    """
    dt = config.ts_s
    _, x_true = simulate_truth(q0, inputs, dt)
    n_f = x_true.shape[1]
    if x0_hat is None:
        x0_hat = x_true[0] + rng.normal(size=(n_f, KAPPA)) * np.sqrt(np.asarray(config.p0_diag))
    q_all = propagate_global(q0, inputs, dt)
    filters = [DecentralizedEKF(m + 1, x0_hat[m], config=config) for m in range(n_f)]
    k_steps = inputs.shape[0]
    xs = np.empty_like(x_true)
    Ps = np.empty((k_steps + 1, n_f, KAPPA, KAPPA))
    nb = np.empty((k_steps + 1, n_f))

    def record(k):
        for m, f in enumerate(filters):
            xs[k, m], Ps[k, m] = f.moments()      # what the filter reports (x_hat_i, P_i)
            nb[k, m] = nees(x_true[k, m], xs[k, m], Ps[k, m])

    record(0)
    for k in range(k_steps):
        for m, f in enumerate(filters):
            f.predict(inputs[k, m + 1], inputs[k, 0])
        snap = [f.moments() for f in filters]
        pairs, d = measure_ranges(rng, q_all[k + 1], config.r_m2, d_up_sim_m)
        for m, f in enumerate(filters):
            me = m + 1
            meas = []
            for (a, b), dist in zip(pairs, d):
                if a != me and b != me:
                    continue
                other = b if a == me else a
                if other == 0:
                    meas.append(RangeMeasurement(dist, 0))
                else:
                    xj, Pj = snap[other - 1]
                    meas.append(RangeMeasurement(dist, int(other), xj, Pj))
            f.update(meas)
        record(k + 1)
    return RunResult(x_true, xs, Ps, nb.sum(axis=1), nb)


# --------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------


def _time_call(fn, n_rep: int) -> float:
    fn()  # warm up
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n_rep):
            fn()
        best = min(best, (time.perf_counter() - t0) / n_rep)
    return best * 1e6


def bench(n_rep: int = 300, seed: int = 0, with_batch: bool = True) -> list[dict]:
    """Microseconds per filter step (predict + update of one period's ranges).

    "steady state" is the filter after its initialization (first-estimate Jacobians, one
    update iteration); "initialization" is the iterated update (5 iterations) used before
    the batch solves; the batch solve itself is timed once for 8 robots and an 8 s history.
    """
    rng = np.random.default_rng(seed)
    cfg = EstimationConfig(d_up_m=np.inf, batch_times_s=())
    rows = []
    for n_nbr in (2, 7):
        # follower 1 with the leader and n_nbr - 1 other followers as neighbours
        q0 = random_formation(rng, n_nbr + 1)
        x = leader_frame_state(q0)
        u = rng.uniform(-1, 1, (n_nbr + 1, 4))
        meas = [RangeMeasurement(float(np.linalg.norm(q0[1, :3] - q0[j, :3])), j,
                                 None if j == 0 else x[j - 1], None if j == 0 else 0.1 * cfg.p0())
                for j in [0] + list(range(2, n_nbr + 1)) for _ in (0, 1)]
        for phase in ("steady state", "initialization"):
            f = DecentralizedEKF(1, x[0], config=cfg)
            if phase == "steady state":
                f._x_lin = f.x.copy()
            state0 = (f.x.copy(), f.P.copy(), f.t_s)

            def step(f=f, state0=state0, u=u, meas=meas):
                f.x, f.P, f.t_s = state0[0].copy(), state0[1].copy(), state0[2] - cfg.ts_s
                f.predict(u[1], u[0])
                f.update(meas)

            rows.append({"case": f"decentralized, {n_nbr} neighbours ({2 * n_nbr} ranges), {phase}",
                         "us_per_step": _time_call(step, n_rep)})
    n = 8
    q0 = random_formation(rng, n, r_min=2.0, r_max=6.0)
    x = leader_frame_state(q0)
    u = rng.uniform(-1, 1, (n, 4))
    pairs, d = measure_ranges(rng, q0, 0.0)
    for phase in ("steady state", "initialization"):
        c = CentralizedEKF(n, x, config=cfg)
        if phase == "steady state":
            c._x_lin = c.x.copy()
        state0 = (c.x.copy(), c.P.copy(), c.t_s)

        def cstep(c=c, state0=state0):
            c.x, c.P, c.t_s = state0[0].copy(), state0[1].copy(), state0[2] - cfg.ts_s
            c.predict(u)
            c.update(pairs, d)

        rows.append({"case": f"centralized, {n} robots ({len(d)} ranges, 28 states), {phase}",
                     "us_per_step": _time_call(cstep, max(10, n_rep // 5))})
    if not with_batch:
        return rows
    # one batch solve: 8 robots, 8 s of history
    cfg_b = EstimationConfig(d_up_m=np.inf, batch_times_s=(8.0,))
    k_steps = int(round(8.0 / cfg_b.ts_s))
    inputs = random_inputs(rng, n, k_steps, cfg_b.ts_s)
    q_all = propagate_global(q0, inputs, cfg_b.ts_s)
    c = CentralizedEKF(n, x + rng.normal(size=x.shape) * np.sqrt(cfg_b.p0_diag), config=cfg_b)
    elapsed = 0.0
    for k in range(k_steps):
        c.predict(inputs[k])
        pk, dk = measure_ranges(rng, q_all[k + 1], cfg_b.r_m2)
        t0 = time.perf_counter()
        c.update(pk, dk)
        if k == k_steps - 1:
            elapsed = time.perf_counter() - t0
    rows.append({"case": "centralized, 8 robots: step with the batch solve of an 8 s history",
                 "us_per_step": elapsed * 1e6})
    # a whole episode, as sim.kinematic.replay runs it: 3 robots, 15 s, 2 decentralized
    # followers exchanging estimates (every pair measured), batch solves included
    cfg_e = EstimationConfig(d_up_m=np.inf)
    k_e = int(round(15.0 / cfg_e.ts_s))
    q0_e = random_formation(rng, 3)
    u_e = random_inputs(rng, 3, k_e, cfg_e.ts_s)
    t0, c0 = time.perf_counter(), time.process_time()
    run_decentralized(rng, q0_e, u_e, cfg_e)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    rows.append({"case": f"decentralized episode, 3 robots, 15 s ({k_e} steps x 2 followers)",
                 "us_per_step": elapsed * 1e6 / k_e, "s_total": elapsed, "s_cpu": cpu})
    return rows


def nees_study(n_runs: int, seed: int = 1, n_robots: int = 3, tf_s: float = 15.0,
               config: EstimationConfig | None = None) -> dict:
    """Mean NEES and RMSE at tf over n_runs independent runs of both filters."""
    cfg = EstimationConfig(d_up_m=np.inf) if config is None else config
    k_steps = int(round(tf_s / cfg.ts_s))
    out = {"n_runs": n_runs, "n_robots": n_robots, "tf_s": tf_s, "ts_s": cfg.ts_s}
    for name, runner in (("centralized", run_centralized), ("decentralized", run_decentralized)):
        rng = np.random.default_rng(seed)
        ne, rm, rm0, tr = [], [], [], []
        for _ in range(n_runs):
            q0 = random_formation(rng, n_robots)
            u = random_inputs(rng, n_robots, k_steps, cfg.ts_s)
            res = runner(rng, q0, u, cfg)
            ne.append(res.nees[-1])
            rm.append(res.rmse(-1))
            rm0.append(res.rmse(0))
            tr.append(np.trace(res.P[-1].sum(axis=0)))
        out[name] = {"mean_nees_tf": float(np.mean(ne)), "median_nees_tf": float(np.median(ne)),
                     "rmse_tf": float(np.sqrt(np.mean(np.square(rm)))),
                     "rmse_t0": float(np.sqrt(np.mean(np.square(rm0)))),
                     "mean_trace_P_tf": float(np.mean(tr))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m planner.estimation_bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--repeat", type=int, default=300, help="steps per timing sample")
    ap.add_argument("--nees", type=int, default=0, metavar="RUNS",
                    help="also run a Monte Carlo NEES study with RUNS runs (3 robots, 15 s)")
    ap.add_argument("--no-batch", action="store_true", help="skip timing the batch solve")
    args = ap.parse_args(argv)
    rows = bench(args.repeat, with_batch=not args.no_batch)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    study = nees_study(args.nees) if args.nees > 0 else None
    if args.json:
        json.dump({"timing": rows, "nees": study, "load_average": load}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    if load is not None:
        print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    width = max(len(r["case"]) for r in rows)
    print(f"{'case':<{width}} {'us/step':>10}")
    for r in rows:
        extra = f"   (whole run {r['s_total']:.2f} s, CPU {r['s_cpu']:.2f} s)" if "s_total" in r else ""
        print(f"{r['case']:<{width}} {r['us_per_step']:>10.1f}{extra}")
    if study is not None:
        print(f"\nMonte Carlo: {study['n_runs']} runs, {study['n_robots']} robots, "
              f"tf = {study['tf_s']} s, Ts = {study['ts_s']} s")
        for name in ("centralized", "decentralized"):
            s = study[name]
            print(f"  {name:<14} mean NEES(tf) {s['mean_nees_tf']:.2f}  median {s['median_nees_tf']:.2f}"
                  f"  RMSE t0 {s['rmse_t0']:.3f} -> tf {s['rmse_tf']:.4f}  mean trace P(tf) {s['mean_trace_P_tf']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
