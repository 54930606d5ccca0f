"""Smoke test of `cg-planner bench` (a benchmark command, not a timed test)."""

from __future__ import annotations

import json
import math
import time

import pytest

from planner.cli import main


def _times(node):
    """Every value of a key ending in '_s' that holds a time, recursively."""
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("median_s", "p90_s", "min_s", "max_s"):
                yield key, value
            else:
                yield from _times(value)
    elif isinstance(node, list):
        for item in node:
            yield from _times(item)


def test_bench_quick_gramian_metric(tmp_path, capsys):
    out = tmp_path / "bench.json"
    start = time.perf_counter()
    rc = main(["bench", "--quick", "--only", "gramian,metric", "--json", str(out)])
    elapsed = time.perf_counter() - start
    assert rc == 0
    assert elapsed < 20.0
    report = json.loads(out.read_text())
    assert {"machine", "settings", "gramian", "metric", "elapsed_s"} <= set(report)
    assert "local" not in report and "central" not in report and "baseline" not in report
    machine = report["machine"]
    for key in ("nproc", "cpu_model", "python", "casadi", "numpy", "loadavg_start"):
        assert key in machine
    assert machine["nproc"] >= 1

    assert [r["robots"] for r in report["gramian"]] == [3, 8]
    for row in report["gramian"]:
        assert row["steps"] == 300 and row["dt_s"] == 0.05
        assert row["size"] == 4 * (row["robots"] - 1)
        assert row["wall"]["n"] >= 1 and row["lambda_min"] > 0

    assert [r["neighbours"] for r in report["metric"]] == [2, 7]
    for row in report["metric"]:
        for key in ("eval", "gradient", "eval_and_gradient"):
            assert row[key]["wall"]["n"] >= 1
        assert math.isfinite(row["value"]) and row["value"] > 0
        assert row["gradient_fd_rel_err"] < 1e-4       # the timed gradient is the right one

    times = list(_times({"g": report["gramian"], "m": report["metric"]}))
    assert times
    for key, value in times:
        assert math.isfinite(value) and value > 0, (key, value)

    text = capsys.readouterr().out
    assert "constructability_gramian" in text and "| 8 |" in text


def test_bench_rejects_unknown_section(capsys):
    assert main(["bench", "--only", "gramian,nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_bench_json_to_stdout(capsys):
    assert main(["bench", "--quick", "--only", "gramian", "--repeats", "1", "--json", "-"]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["gramian"][0]["wall"]["median_s"] > 0
    assert "constructability_gramian" in captured.err


def test_the_baselines_constraint_rows_are_the_planners():
    """planner.bench evaluates the collision/connectivity rows in numpy for the SLSQP
    baseline and the violation column; they must be the planner's rows, including its
    separation and edge-shrink rules (checked on a scenario with a pair found too close and
    a tree edge found too long, against the planner's own single-shooting rows)."""
    import numpy as np

    from planner import bench as B
    from planner.optimize import LocalPlanner, Objective, Role, _build_local, _flat

    rng = np.random.default_rng(5)
    sc = B.local_scenario(rng, 2)
    others = [j for j in range(sc.n_robots) if j != sc.me]
    poses = sc.poses.copy()
    poses[others[0], :3] = poses[sc.me, :3] + [1.2, 0.0, 0.0]           # inside yl + margin
    poses[others[1], :3] = poses[sc.me, :3] + [0.0, -6.5, 0.0]          # beyond keep_within
    sc = B.replace(sc, poses=poses, parent={sc.me: others[1]})   # the long edge is the tree's
    nbrs = sc.neighbours()
    assert [nb.tree_edge for nb in nbrs] == [False, True]
    planner = LocalPlanner(sc.cfg, Role.FOLLOWER, 2, Objective.SAME)
    values, lbg = planner.parameters(*sc.solve_args())
    built = _build_local(sc.cfg, Role.FOLLOWER, 2, Objective.SAME)
    c = _flat(B.random_plan(rng, 0.0, B.TF_S, sc.cfg.n_ctrl, 1.0).control_points)
    g = np.asarray(built.constraints_fn(c, built.params.pack(values))).ravel() - lbg
    pos = [B.predict_poses(nb.pose0, nb.plan, sc.t0_s, sc.horizon_s, sc.cfg.n_steps)[:, :3]
           for nb in nbrs]
    ours = B._constraint_values(sc, c, pos, [nb.tree_edge for nb in nbrs],
                                [nb.clearance_m for nb in nbrs])
    n_con = sc.cfg.n_samples - 1           # per slot: collision rows, then connectivity rows
    planner_rows = np.concatenate([g[2 * k * n_con:(2 * k + (2 if nb.tree_edge else 1)) * n_con]
                                   for k, nb in enumerate(nbrs)])
    # the rules are in play: the close pair's bound is relaxed, the long edge's too
    assert np.min(sc.cfg.collision_lower_bounds(1.2, 0.0, sc.horizon_s)) < 0
    assert ours.shape == planner_rows.shape
    assert np.allclose(ours, planner_rows, atol=1e-9)


def test_bench_central_with_the_limited_memory_hessian(tmp_path, capsys):
    """`--central-hessian limited-memory` benches that problem and says so; the cold solve
    it times is a real one (a plan accepted)."""
    out = tmp_path / "central.json"
    assert main(["bench", "--only", "central", "--central-repeats", "1", "--central-hessian",
                 "limited-memory", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    central = report["central"]
    assert central["robots"] == 3 and central["hessian"] == "limited-memory"
    assert report["settings"]["central_hessian"] == "limited-memory"
    assert central["cold_random"]["wall"]["n"] == 1 and central["warm"]["wall"]["n"] >= 1
    assert set(central["cold_random"]["status"]) <= {"optimal", "acceptable", "feasible"}
    for key, value in _times(central):
        assert math.isfinite(value) and value > 0, (key, value)
    assert any("limited-memory Hessian" in t["target"] for t in report["targets"])
    assert "3 robots, limited-memory Hessian" in capsys.readouterr().out


def test_bench_baseline_compares_cold_and_receding_horizon_solves(tmp_path, capsys):
    """One scenario per neighbour count: SLSQP on our cold solve's problem and guess, and on
    each of our warm re-solves' problems from the same shifted plan in force."""
    out = tmp_path / "bench.json"
    assert main(["bench", "--only", "baseline", "--repeats", "1", "--baseline-repeats", "1",
                 "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert "local" not in report
    assert [r["neighbours"] for r in report["baseline"]] == [2, 7]
    for row in report["baseline"]:
        assert len(row["runs"]) == 1
        warm = row["warm"]
        assert len(warm["runs"]) == 3                     # the bench's warm chain
        for run in warm["runs"]:
            assert run["wall_s"] > 0 and run["ours_wall_s"] > 0
            assert math.isfinite(run["objective"]) and run["objective"] > 0
        assert warm["speed_ratio_median"] > 0 and math.isfinite(warm["objective_ratio_per_run_median"])
    targets = [t["target"] for t in report["targets"]]
    assert sum("re-solve from the same shifted plan" in t for t in targets) == 2
    assert "Receding-horizon re-solves" in capsys.readouterr().out
