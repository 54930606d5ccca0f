"""`cg-sim run` end to end: MuJoCo world, PX4-like autopilots on UDP loopback, the radio
and the clock on loopback Zenoh, three `cg-planner run` daemons as separate processes.

* a seeded 3-vehicle lockstep run takes off, hands over to the daemons, flies their plans,
  lands, and ends with a smaller estimation error and covariance than it started with;
  its .tlogs hold the whole flight (ground station and daemon traffic), its processes
  are all gone afterwards;
* the same seeded run, run beside it as `cg-sim run`, records exactly the same thing
  (truth, estimates, setpoints, plans: bit for bit), which is what the lockstep barrier is
  for (the two run at once: lockstep results do not depend on the load);
* a daemon that dies mid-run ends the run with a clear error naming it, and no process
  of the run survives;
* Ctrl-C stops every daemon and exits 130;
* bad command-line input is one line on stderr and a non-zero exit, no traceback.

The run is the issue's 15 s scenario (shorter missions do not move the vehicles enough for
the range-only EKF to gain on its prior); 30-75 s of wall time each on the loaded 2-core
build machine.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flight.tlog import read_tlog
from sim.runner import RunConfig, RunError, SitlRun, _jsonable

ROOT = Path(__file__).resolve().parents[2]


def _pids_alive(pids) -> list[int]:
    out = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        # a zombie is not a survivor only if it has been reaped: check /proc state
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split()[2]
        except OSError:
            continue
        if state != "Z":
            out.append(pid)
    return out


@pytest.fixture(scope="module")
def seeded_run(tmp_path_factory):
    """The seeded 15 s lockstep run, and the same run as `cg-sim run` started beside it
    (at the same moment, so that both load the same code in a tree others edit)."""
    out = tmp_path_factory.mktemp("seeded_a")
    out_b = tmp_path_factory.mktemp("seeded_b")
    twin = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--robots", "3",
                             "--duration", "15", "--seed", "0", "--out", str(out_b),
                             "--json", str(out_b / "run.json")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        run = SitlRun(RunConfig(n_robots=3, duration_s=15.0, seed=0, out_dir=str(out)))
        res = run.run()
        _, err = twin.communicate(timeout=600)
    finally:
        if twin.poll() is None:
            twin.kill()
    return run, res, out, (twin.returncode, err, out_b)


@pytest.mark.slow
def test_seeded_three_vehicle_lockstep_run_reduces_the_estimation_error(seeded_run):
    run, res, tmp_path, _ = seeded_run
    r = res.record
    # the estimate improved: error and covariance
    assert res.final_rmse < res.initial_rmse, (res.initial_rmse, res.final_rmse)
    assert r["trace_P_tf"] < 2 * sum([0.4, 0.4, 0.4, 0.3])       # trace of the two P0
    # the daemons planned, flew and stopped cleanly; everything was recorded
    assert r["n_plans"] >= 3 and r["ranges_published"] > 300
    assert r["daemon_exit_codes"] == {1: 0, 2: 0, 3: 0}
    assert r["barrier_stalls"] == 0
    assert r["clock_ticks"] == 300                                # one per 50 ms of 15 s
    # every State, Plan, twist, Status and TickAck the observer got was accepted: none was
    # malformed or a replay (a Status published twice at t = 0 used to be one)
    counters = run.bus.counters()
    assert {k: v for k, v in counters.items() if ".rejected." in k} == {}
    assert counters["tick.accepted"] == 3 * 300 and counters["status.accepted"] > 3 * 20
    assert r["min_height_m"] > 0.2                                # no ground contact
    assert _pids_alive([d.proc.pid for d in run.daemons]) == []
    for name in ("trajectories.png", "lambda_max_P.png", "recording.npz", "plans.json",
                 "swarm.toml"):
        assert (tmp_path / name).stat().st_size > 0
    assert "| same | 1 |" in res.table and "lambda_max(P_tf)" in res.table
    for vid in (1, 2, 3):
        types: dict[str, int] = {}
        for rec in read_tlog(tmp_path / f"vehicle{vid}.tlog"):
            t = rec.msg.get_type()
            types[t] = types.get(t, 0) + 1
        # ground station take-off and landing, the daemon's offboard stream, the telemetry
        assert types.get("COMMAND_LONG", 0) >= 3          # arm, takeoff, land (+ daemon's)
        assert types.get("SET_POSITION_TARGET_LOCAL_NED", 0) > 100
        assert types.get("ODOMETRY", 0) > 500 and types.get("COMMAND_ACK", 0) >= 3
        sp = np.load(tmp_path / "recording.npz")[f"setpoints_{vid}"]
        assert sp.shape[1] == 5 and np.all(np.abs(sp[:, 1:4]) <= 1.0 + 1e-6)
        # the stream runs on simulation time: one setpoint per 50 ms tick during the mission
        mission = sp[(sp[:, 0] > r["t_handover_s"] + 2.0) & (sp[:, 0] < r["t_handover_s"] + 14.0)]
        assert np.allclose(np.diff(mission[:, 0]), 0.05, atol=0.0021), np.diff(mission[:, 0])


#: what a run records that is not a function of simulation time: wall time and the solvers'
#: wall-clock durations (Status), and the daemons' modes read from their last Status, a
#: best-effort (DROP) monitoring message
_WALL_KEYS = ("wall_s", "solve_time_median_s", "modes_at_mission_end")


@pytest.mark.slow
def test_the_run_records_lose_nothing_that_was_received(seeded_run):
    """Every State, Plan and Status the daemons published reached the run's observer, was
    accepted (lockstep: nothing is lost on loopback, and nothing valid is refused), and is
    in the run's records: recording.npz holds every State, plans.json every Plan,
    statuses.jsonl every Status.  Every velocity setpoint a daemon sent reached its
    vehicle, and recording.npz and the .tlog hold each one."""
    run, res, out, _ = seeded_run
    recording = np.load(out / "recording.npz")
    assert bool(recording["complete"])    # a run that flew its mission and landed
    plans = json.loads((out / "plans.json").read_text())
    daemons = [json.loads(p.read_text())["counters"] for p in sorted(out.glob("daemon*.json"))]
    assert len(daemons) == 3
    observed = run.bus.counters()         # the observer's bus, read after the run closed it
    for kind, recorded in (("state", recording["state_t"].size), ("plan", len(plans))):
        published = sum(c.get(f"{kind}.published", 0) for c in daemons)
        assert published > 0, kind
        assert observed.get(f"{kind}.received") == observed.get(f"{kind}.accepted") \
            == published == recorded, (kind, observed, published, recorded)
    assert not [k for k in observed if k.startswith(("state.rejected", "plan.rejected"))]
    # every recorded State is a distinct message (no duplicates padding the count)
    keys = set(zip(recording["state_vehicle"].tolist(), recording["state_t"].tolist()))
    assert len(keys) == recording["state_t"].size
    # Status: published (the daemon's bus counter, which includes the final STOPPED one of
    # its shutdown) = received = accepted by the observer = one line each in statuses.jsonl
    lines = [json.loads(x) for x in (out / "statuses.jsonl").read_text().splitlines()]
    acc = json.loads((out / "records.json").read_text())
    assert acc == json.loads(json.dumps(_jsonable(res.record["records"])))
    for vid, c in zip((1, 2, 3), daemons):
        mine = [x for x in lines if x["vehicle_id"] == vid]
        assert c["status.published"] == acc["status"][str(vid)]["published"] == \
            acc["status"][str(vid)]["recorded"] == len(mine) > 2 * 15, (vid, acc["status"])
        assert len({x["t_s"] for x in mine}) == len(mine) and mine[-1]["mode"] == "stopped"
    assert observed["status.received"] == observed["status.accepted"] == len(lines)
    # setpoints: the daemon's stream sent = its tap read = forwarded to the autopilot = what
    # the autopilot received and accepted = recorded (recording.npz, and the .tlog, which
    # holds the ground station's traffic too but no setpoint of its) - the last one
    # included: the shutdown's zero at the mission's end (setpoints_at_stop_<id>)
    for vid, c in zip((1, 2, 3), daemons):
        sp = acc["setpoints"][str(vid)]
        rec, at_stop = recording[f"setpoints_{vid}"], recording[f"setpoints_at_stop_{vid}"]
        in_tlog = sum(1 for r in read_tlog(out / f"vehicle{vid}.tlog")
                      if r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
        assert c["mavlink.setpoints_sent"] == sp["sent"] == sp["read"] == sp["forwarded"] == \
            sp["vehicle_received"] == sp["vehicle_accepted"] == sp["recorded"] == \
            rec.shape[0] + at_stop.shape[0] == in_tlog > 250, sp
        assert sp["dropped_closed"] == sp["dropped_link_lost"] == sp["send_failed"] == 0
        # no datagram lost from the tap to the autopilot (the rule's precondition)
        assert sp["datagrams_lost_to_vehicle"] == 0, sp
        assert sp["recorded_at_stop"] == at_stop.shape[0] == 1 and np.all(at_stop[0, 1:] == 0)
        assert abs(at_stop[0, 0] - recording["t_handover"] - 15.0) < 1e-6, at_stop


def _daemon_differences(out_a, out_b) -> dict:
    """What the two runs' daemons counted differently: where a divergence started."""
    diff = {}
    for path in sorted(out_a.glob("daemon*.json")):
        other = out_b / path.name
        if not other.exists():
            diff[path.name] = "missing in the twin"
            continue
        ca = json.loads(path.read_text()).get("counters", {})
        cb = json.loads(other.read_text()).get("counters", {})
        d = {k: (ca.get(k), cb.get(k)) for k in sorted(set(ca) | set(cb))
             if ca.get(k) != cb.get(k) and not k.startswith(("cpu.", "mavlink."))}
        if d:
            diff[path.name] = d
    return diff


def _first_state_difference(a, b) -> dict | None:
    """The first State (in recording order) that differs between two recordings: when and
    in which vehicle a divergence started (the start-up, or a tick in the mission)."""
    n = min(len(a["state_t"]), len(b["state_t"]))
    for k in range(n):
        if not (a["state_t"][k] == b["state_t"][k] and a["state_vehicle"][k] == b["state_vehicle"][k]
                and np.array_equal(a["state_x_hat"][k], b["state_x_hat"][k])):
            th = float(a["t_handover"])
            return {"index": k, "t_mission_s": [float(a["state_t"][k]) - th,
                                                float(b["state_t"][k]) - th],
                    "vehicle": [int(a["state_vehicle"][k]), int(b["state_vehicle"][k])]}
    return None if len(a["state_t"]) == len(b["state_t"]) else {"index": n, "lengths_differ": True}


@pytest.mark.slow
def test_a_seeded_lockstep_run_is_reproducible(seeded_run):
    _, first, out_a, (rc, err, out_b) = seeded_run
    assert rc == 0, err
    a, b = np.load(out_a / "recording.npz"), np.load(out_b / "recording.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:     # truth every 10 ms, every State, every setpoint: bit for bit
        assert a[key].shape == b[key].shape and np.array_equal(a[key], b[key]), \
            json.dumps({"key": key, "shapes": [a[key].shape, b[key].shape],
                        "first_state_difference": _first_state_difference(a, b),
                        "counters": _daemon_differences(out_a, out_b)}, default=str)
    assert (out_a / "plans.json").read_text() == (out_b / "plans.json").read_text()
    twin = json.loads((out_b / "run.json").read_text())["record"]
    mine = json.loads(json.dumps(_jsonable(first.record)))
    assert {k: v for k, v in mine.items() if k not in _WALL_KEYS} == \
        {k: v for k, v in twin.items() if k not in _WALL_KEYS}


@pytest.mark.slow
def test_a_daemon_that_dies_ends_the_run_with_a_clear_error_and_no_survivors(tmp_path):
    killed = {}

    def progress(phase, t, run):
        if phase == "mission" and not killed and t - run.t_handover > 1.0:
            d = run.daemons[1]
            os.kill(d.proc.pid, signal.SIGKILL)
            killed["pids"] = [x.proc.pid for x in run.daemons]

    run = SitlRun(RunConfig(duration_s=6.0, seed=1, out_dir=str(tmp_path)), progress)
    with pytest.raises(RunError, match=r"planner daemon 2 exited with status -9 during mission"):
        run.run()
    assert killed
    deadline = time.monotonic() + 5.0
    while _pids_alive(killed["pids"]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _pids_alive(killed["pids"]) == []
    assert run.bus is not None and not run.bus.is_open
    assert run.fleet.autopilots == []


@pytest.mark.slow
def test_a_frozen_daemon_stalls_the_barrier_and_the_error_names_it(tmp_path):
    frozen = {}

    def progress(phase, t, run):
        if phase == "mission" and not frozen and t - run.t_handover > 0.5:
            d = run.daemons[2]
            os.kill(d.proc.pid, signal.SIGSTOP)      # alive, but it acknowledges nothing
            frozen["pids"] = [x.proc.pid for x in run.daemons]

    # the neighbours of a daemon frozen right after its TickAck wait LOCKSTEP_NAMED_LOST_S
    # (5 s) for the Plan that ack names (at a lower priority, it can still be in the frozen
    # process): the run's stall timeout must be longer, or it names them too (a CI flake
    # at 5 s)
    run = SitlRun(RunConfig(duration_s=6.0, seed=1, out_dir=str(tmp_path), stall_timeout_s=8.0),
                  progress)
    t0 = time.monotonic()
    with pytest.raises(RunError, match=r"daemons \[3\] did not acknowledge clock step \d+ "
                                       r"\(t = [\d.]+ s\) within 8 s of wall time") as info:
        run.run()
    assert frozen and "last lines of" in str(info.value) and "daemon3.log" in str(info.value)
    assert time.monotonic() - t0 < 120.0
    deadline = time.monotonic() + 10.0
    while _pids_alive(frozen["pids"]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _pids_alive(frozen["pids"]) == []


@pytest.mark.parametrize("args, message", [
    (["--robots", "1"], "robots: need an integer in [2, 8]"),
    (["--duration", "-3"], "must be a positive number"),
    (["--metric", "lambda_min"], "invalid choice"),
    (["--seed", "x"], "not an integer"),
    (["--robots", "4", "--config", "2"], "--config applies to 3 robots only"),
])
def test_bad_input_is_one_clear_line_and_a_non_zero_exit(args, message):
    p = subprocess.run([sys.executable, "-m", "sim.cli", "run", *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    assert message in p.stderr
    assert "Traceback" not in p.stderr


def _run_processes(swarm: str) -> list[int]:
    """Pids of live processes whose command line names ``swarm`` (the run's daemons)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if swarm.encode() in cmd:
            out.append(int(d.name))
    return _pids_alive(out)


@pytest.mark.slow
def test_ctrl_c_stops_every_daemon_and_exits_130(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--duration", "60",
                          "--out", str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    swarm = f"sitl{p.pid}"
    try:
        deadline = time.monotonic() + 120.0
        while len(_run_processes(swarm)) < 3:        # the three daemons are up
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.2)
        time.sleep(3.0)                              # well into take-off or the mission
        daemons = _run_processes(swarm)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=180)    # shutdown of 4 processes on a loaded machine
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert _pids_alive(daemons) == [] and _run_processes(swarm) == []
    # what was recorded up to the interrupt is kept, marked incomplete: 3 s into take-off
    # at least some 10 ms truth samples of all three vehicles
    with np.load(tmp_path / "recording.npz") as rec:
        assert not bool(rec["complete"])
        assert rec["truth_t"].size > 10 and rec["truth_poses"].shape[1:] == (3, 4)
        assert np.all(np.diff(rec["truth_t"]) > 0)
