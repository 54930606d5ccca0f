"""The benchmark runs (tiny sizes; its figures go in docs/sim.md, not into assertions)."""

from sim.bench_physics import bench, main


def test_bench_runs_every_case(tmp_path, capsys):
    results = bench((1,), steps=20, repeat=1)
    assert [r.case for r in results] == ["physics, airborne", "physics, on ground",
                                         "+ controller (250 Hz)", "full SITL (MAVLink)"]
    assert all(r.cpu_s > 0 and r.wall_s > 0 for r in results)
    out = tmp_path / "b.json"
    assert main(["--steps", "20", "--repeat", "1", "--vehicles", "1", "--json", str(out)]) == 0
    assert out.exists() and "x real time" in capsys.readouterr().out
    assert main(["--steps", "5"]) == 2
