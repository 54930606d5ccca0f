"""Swarm TOML config: defaults are the paper's values; every bad value names its key."""

from __future__ import annotations

import pytest

from planner.config import (SwarmConfig, SwarmConfigError, load_swarm_config,
                            parse_swarm_config)


def test_defaults_are_the_papers_values():
    cfg = SwarmConfig()
    assert cfg.swarm.vehicle_ids == (1, 2, 3) and cfg.swarm.leader_id == 1
    assert cfg.estimation.p0_diag == (0.4, 0.4, 0.4, 0.3)
    assert cfg.estimation.r_m2 == pytest.approx(0.3 * cfg.estimation.ts_s)
    assert (cfg.planner.d_low_m, cfg.planner.d_up_m) == (5.0, 7.0)
    assert (cfg.planner.u_low, cfg.planner.u_up) == (-1.0, 1.0)
    assert cfg.planner.n_ctrl == 6 and cfg.planner.horizon_s == 15.0
    assert cfg.safety.auto_engage is False
    pc = cfg.planner.planner_config()
    assert pc.n_ctrl == 6 and pc.d_up_m == 7.0
    ec = cfg.estimation_config()
    assert ec.d_up_m == 7.0 and ec.ts_s == 0.05


def test_a_full_file_round_trips(tmp_path):
    p = tmp_path / "swarm.toml"
    p.write_text("""
[swarm]
vehicle_ids = [1, 2, 5]
leader_id = 1
[estimation]
ts_s = 0.1
range_var_m2 = 0.01
[planner]
objective = "trace"
horizon_mode = "fixed_tf"
horizon_s = 15.0
replan_period_s = 2.0
separation_speed_m_s = 0.4
edge_shrink_speed_m_s = 0.75
edge_penalty_per_m2 = 20
warm_acceptable_tol = 0.001
[safety]
after_hold = "hold"
[vehicles.2]
x0 = [3.0, 0.0, 0.0, 0.1]
mavlink = "udpin:127.0.0.1:14541"
[vehicles.5]
x0 = [0, 3, 0, 0]
""")
    cfg = load_swarm_config(p)
    assert cfg.swarm.vehicle_ids == (1, 2, 5)
    assert cfg.swarm.index_of(5) == 2 and cfg.swarm.id_of(2) == 5
    assert cfg.estimation.r_m2 == 0.01
    assert cfg.planner.objective == "trace" and cfg.planner.horizon_mode == "fixed_tf"
    pc = cfg.planner.planner_config()     # what the daemon's solver is built with
    assert (pc.separation_speed_m_s, pc.edge_shrink_speed_m_s, pc.edge_penalty_per_m2,
            pc.warm_acceptable_tol) == (0.4, 0.75, 20.0, 0.001)
    assert cfg.vehicle(2).mavlink == "udpin:127.0.0.1:14541"
    assert list(cfg.initial_estimate(5)) == [0, 3, 0, 0]
    with pytest.raises(Exception):
        cfg.planner.horizon_s = 1.0   # frozen


@pytest.mark.parametrize("data, key", [
    ({"swarm": {"vehicle_ids": [1]}}, "swarm.vehicle_ids"),
    ({"swarm": {"vehicle_ids": [1, 1]}}, "swarm.vehicle_ids"),
    ({"swarm": {"vehicle_ids": [1, 2], "leader_id": 3}}, "swarm.leader_id"),
    ({"swarm": {"vehicle_ids": [1, "2"]}}, "swarm.vehicle_ids"),
    ({"swarm": {"colour": "red"}}, "swarm.colour"),
    ({"estimation": {"ts_s": -0.05}}, "estimation.ts_s"),
    ({"estimation": {"ts_s": True}}, "estimation.ts_s"),
    ({"estimation": {"p0_diag": [0.4, 0.4, 0.4]}}, "estimation.p0_diag"),
    ({"estimation": {"range_var_m2": 0.0}}, "estimation.range_var_m2"),
    ({"planner": {"objective": "lambda_min"}}, "planner.objective"),
    ({"planner": {"u_low": 1.0, "u_up": 1.0}}, "planner.u_up"),
    ({"planner": {"d_low_m": 8.0}}, "planner.d_up_m"),
    ({"planner": {"horizon_s": float("nan")}}, "planner.horizon_s"),
    ({"planner": {"replan_period_s": 0}}, "planner.replan_period_s"),
    ({"planner": {"n_ctrl": 3}}, "planner.n_ctrl"),
    ({"planner": {"horizon_mode": "sliding"}}, "planner.horizon_mode"),
    ({"planner": {"separation_speed_m_s": 0.0}}, "planner.separation_speed_m_s"),
    ({"planner": {"edge_shrink_speed_m_s": -0.5}}, "planner.edge_shrink_speed_m_s"),
    ({"planner": {"edge_penalty_per_m2": float("inf")}}, "planner.edge_penalty_per_m2"),
    ({"planner": {"warm_acceptable_tol": 1e-6}}, "planner.warm_acceptable_tol"),   # < tol
    ({"safety": {"after_hold": "land"}}, "safety.after_hold"),
    ({"safety": {"auto_engage": "yes"}}, "safety.auto_engage"),
    ({"safety": {"brake_s": -1}}, "safety.brake_s"),
    ({"daemon": {"setpoint_rate_hz": 1.0}}, "daemon.setpoint_rate_hz"),
    ({"vehicles": {"2": {"x0": [1, 2]}}}, "vehicles.2.x0"),
    ({"vehicles": {"9": {"x0": [1, 2, 3, 4]}}}, "vehicles.9"),
    ({"vehicles": {"two": {}}}, "vehicles.two"),
    ({"vehicles": {"2": {"speed": 1}}}, "vehicles.2.speed"),
    ({"mission": {}}, "mission"),
])
def test_bad_values_raise_an_error_naming_the_key(data, key):
    with pytest.raises(SwarmConfigError) as err:
        parse_swarm_config(data)
    assert key in str(err.value)
    assert isinstance(err.value, ValueError)


def test_a_follower_without_x0_is_refused_by_name():
    cfg = parse_swarm_config({})
    with pytest.raises(SwarmConfigError, match=r"vehicles\.2\.x0"):
        cfg.initial_estimate(2)


def test_unreadable_and_invalid_files_are_clear_errors(tmp_path):
    with pytest.raises(SwarmConfigError, match="cannot read"):
        load_swarm_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[swarm\nvehicle_ids = [1, 2]")
    with pytest.raises(SwarmConfigError, match="invalid TOML"):
        load_swarm_config(bad)
