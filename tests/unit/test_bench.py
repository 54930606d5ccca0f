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
