"""The soak's resource sampler (`sim.resources`) and `cg-sim soak` on a short real run.

* `/proc` readings of this very process agree with what the kernel reports elsewhere
  (`getrusage`'s peak RSS, `time.process_time`), grow when memory is touched and CPU is
  burnt, and a process that is gone (or a zombie) reads as None;
* the fit and the summary are exact on made-up samples (a restarted process is a new
  segment);
* `cg-sim soak --robots 3 --duration 3 --sample-period 0.5 --profile` (MuJoCo, autopilots, three real
  `cg-planner run` daemons in lockstep): one sample per 0.5 simulated s of the mission,
  every daemon and the runner in each, RSS and CPU within sane bounds, CPU never going
  back, CPU share below the machine's cores, the fits, the plot, and `--report` rebuilding
  the same summary from the JSON lines; the profile has one barrier wait per clock step (~45-60 s of wall time on the loaded 2-core machine).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim.resources import ResourceSampler, linear_fit, proc_sample, read_samples, summarize

ROOT = Path(__file__).resolve().parents[2]


def test_proc_sample_of_this_process_agrees_with_the_kernel_and_tracks_memory_and_cpu():
    s0 = proc_sample(os.getpid(), threads=True)
    assert s0 is not None and s0["pid"] == os.getpid()
    assert 10 < s0["rss_mb"] <= s0["hwm_mb"] + 0.5
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    assert abs(s0["hwm_mb"] - peak_mb) < 2.0
    assert abs(s0["cpu_s"] - time.process_time()) < 0.1
    assert s0["threads"] >= 1 and sum(s0["thread_cpu_s"].values()) <= s0["cpu_s"] + 0.05
    block = bytearray(64 * 2**20)
    for i in range(0, len(block), 4096):       # touch every page
        block[i] = 1
    t0 = time.process_time()
    while time.process_time() - t0 < 0.3:
        pass
    s1 = proc_sample(os.getpid())
    assert s1["rss_mb"] - s0["rss_mb"] > 60
    assert s1["cpu_s"] - s0["cpu_s"] > 0.25
    del block


def test_a_gone_or_zombie_process_reads_as_none():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10
    while Path(f"/proc/{p.pid}/stat").read_text().split(")")[-1].split()[0] != "Z":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert proc_sample(p.pid) is None        # zombie: exited, not reaped
    p.wait()
    assert proc_sample(p.pid) is None        # gone


def test_fit_and_summary_on_made_up_samples(tmp_path):
    assert linear_fit([0, 1, 2], [1.0, 3.0, 5.0])["slope"] == pytest.approx(2.0)
    assert linear_fit([0, 1], [1.0, 3.0]) is None
    samples = []
    for k in range(13):   # 1 MB per simulated minute, 0.5 CPU s per sim s; a restart at 60 s
        t = 10.0 * k
        pid = 100 if t < 60 else 200
        samples.append({"t_sim_s": t, "wall_s": 2 * t, "load1": 1.0, "procs": {
            "d": {"pid": pid, "cpu_s": 0.5 * t, "rss_mb": 100 + t / 60.0, "hwm_mb": 120.0,
                  "threads": 9, "thread_cpu_s": {"python": 0.4 * t, "rx": 0.1 * t}},
            "gone": None}})
    s = summarize(samples, warmup_s=0.0)
    assert s["gone"] is None
    d = s["d"]
    assert d["pids"] == [100, 200] and d["t_first_s"] == 60.0     # the longer segment
    assert d["rss_fit"]["mb_per_sim_min"] == pytest.approx(1.0, abs=1e-3)
    assert d["rss_fit"]["se"] == pytest.approx(0.0, abs=1e-3) and d["rss_fit"]["n"] == 7
    assert d["cpu_s_per_sim_s"] == pytest.approx(0.5) and d["cpu_share"] == pytest.approx(0.25)
    assert d["thread_cpu_s"] == {"python": pytest.approx(24.0), "rx": pytest.approx(6.0)}
    # the sampler: periods of simulated time, JSON lines flushed per sample
    path = tmp_path / "r.jsonl"
    smp = ResourceSampler(path, lambda: {"me": os.getpid(), "none": 2**22 + 7}, period_s=1.0)
    taken = [smp.maybe_sample(t) for t in (None, 0.0, 0.5, 0.99, 1.0, 2.7, 2.9, 3.0)]
    assert [r["t_sim_s"] for r in taken if r] == [0.0, 1.0, 2.7, 3.0]
    header, rows = read_samples(path)           # readable before close: flushed
    assert header["period_s"] == 1.0 and len(rows) == 4 and rows[0]["procs"]["none"] is None
    smp.close()


@pytest.mark.slow
def test_cg_sim_soak_records_sane_resources_of_every_daemon(tmp_path):
    out = tmp_path / "soak"
    cmd = [sys.executable, "-m", "sim.cli", "soak", "--robots", "3", "--duration", "3",
           "--sample-period", "0.5", "--profile", "--plan-max-age", "6", "--out", str(out)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "plan_max_age_s = 6.0" in (out / "swarm.toml").read_text()   # the daemons' config
    header, samples = read_samples(out / "resources.jsonl")
    assert header["robots"] == 3 and header["period_s"] == 0.5
    t = [s["t_sim_s"] for s in samples]
    assert len(t) >= 5 and t == sorted(t) and len(set(t)) == len(t)
    assert 0.0 <= t[0] < 0.5 and 2.0 <= t[-1] <= 3.0 + 1e-6
    ncpu = os.cpu_count()
    names = ["daemon1", "daemon2", "daemon3", "runner"]
    for s in samples:
        assert sorted(s["procs"]) == names
        for name in names:
            r = s["procs"][name]
            assert r is not None, (name, s["t_sim_s"])
            assert 30 < r["rss_mb"] < 3000 and r["rss_mb"] <= r["hwm_mb"] + 0.5
            assert r["threads"] >= 3                # Python + Zenoh's runtime threads
            assert sum(r["thread_cpu_s"].values()) <= r["cpu_s"] + 0.05
    pids = {n: {s["procs"][n]["pid"] for s in samples} for n in names}
    assert all(len(v) == 1 for v in pids.values())              # nothing restarted
    assert len({next(iter(v)) for v in pids.values()}) == 4      # four distinct processes
    for name in names:                          # CPU time never goes back
        cpu = [s["procs"][name]["cpu_s"] for s in samples]
        assert cpu == sorted(cpu)
    data = json.loads((out / "resources.json").read_text())
    assert data["status"] == "completed" and data["record"]["n_plans"] >= 3
    assert data["n_samples"] == len(samples)
    for name in names:
        s = data["processes"][name]
        assert s["samples"] == len(samples) and s["rss_fit"] is not None
        assert s["rss_fit"]["n"] == len(samples)
        rss = [x["procs"][name]["rss_mb"] for x in samples]
        slope = np.polyfit([x["t_sim_s"] / 60.0 for x in samples], rss, 1)[0]
        assert s["rss_fit"]["mb_per_sim_min"] == pytest.approx(slope, rel=1e-3, abs=1e-3)
        assert max(rss) - min(rss) < 1000       # MB: the first solves add ~80 per daemon
        assert s["cpu_s"] > 0.05, name              # every daemon ticked (and solved)
        assert 0 < s["cpu_share"] <= ncpu + 0.1
    for vid in (1, 2, 3):                       # the daemons' own CPU accounting
        own = data["daemon_stats"][f"daemon{vid}"]
        assert own["solves"] >= 1 and own["ticks"] >= 50
        first, last = (samples[k]["procs"][f"daemon{vid}"]["cpu_s"] for k in (0, -1))
        assert own["solver_cpu_s"] + own["loop_cpu_s"] <= own["cpu_s"] + 0.05
        # its own process_time spans its whole loop, the samples a part of it
        assert own["cpu_s"] >= last - first - 0.05
    prof = data["profile"]                      # --profile: one barrier wait per clock step
    assert prof["steps"] == data["record"]["clock_ticks"] == 60
    assert [k for k, _ in prof["barrier_wait_per_step_s"]] == list(range(60))
    assert prof["steps_over_0.3s"] >= 1             # the ticks that waited for the solves
    parts = prof["parts_wall_s"]
    assert 0 < parts["mujoco"] < parts["physics_with_taps"] < prof["mission_wall_s"]
    assert parts["barrier_wait"] <= prof["mission_wall_s"]
    png = (out / "resources.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    (out / "resources.json").unlink()
    p2 = subprocess.run([sys.executable, "-m", "sim.cli", "soak", "--report", str(out)],
                        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p2.returncode == 0, p2.stderr[-2000:]
    again = json.loads((out / "resources.json").read_text())
    assert again["processes"] == data["processes"]
    assert "daemon1" in p2.stdout and "MB/sim-min" in p2.stdout
