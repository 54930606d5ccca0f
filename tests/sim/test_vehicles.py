"""The fleet (world + autopilots) and the ``cg-sim vehicles`` subcommand."""

from __future__ import annotations

import random
import time

import numpy as np
import pytest

from flight.cli import dispatch
from sim.vehicles import FleetConfig, SitlFleet, grid_poses
from tests.sim.mavclient import ScriptedClient


def _consecutive_clients(n: int) -> list[ScriptedClient]:
    """n scripted clients on consecutive free loopback ports (probing random bases)."""
    for _ in range(50):
        base = random.randint(20000, 60000)
        clients: list[ScriptedClient] = []
        try:
            for k in range(n):
                clients.append(ScriptedClient(port=base + k))
            return clients
        except OSError:
            for c in clients:
                c.close()
    pytest.skip("no consecutive free UDP ports found")


def test_grid_poses_keep_everyone_within_du_of_the_leader():
    poses = grid_poses(8)
    assert poses.shape == (8, 4)
    assert np.all(np.linalg.norm(poses[:, :2] - poses[0, :2], axis=1) <= 7.0)
    with pytest.raises(ValueError):
        grid_poses(0)


def test_fleet_answers_on_px4_style_consecutive_ports():
    clients = _consecutive_clients(3)
    try:
        cfg = FleetConfig(n_vehicles=3, local_port_base=0, remote_port_base=clients[0].port)
        with SitlFleet(cfg) as fleet:
            assert len(set(fleet.local_ports)) == 3
            fleet.run(0.5, realtime=False, on_step=lambda t: [c.poll() for c in clients])
            for k, c in enumerate(clients):
                hb = c.last["HEARTBEAT"]
                assert hb.get_srcSystem() == k + 1
                assert c.peer == ("127.0.0.1", fleet.local_ports[k])
    finally:
        for c in clients:
            c.close()


def test_realtime_pacing_follows_the_wall_clock():
    cfg = FleetConfig(n_vehicles=1, local_port_base=0, remote_port_base=9)   # discard port
    with SitlFleet(cfg) as fleet:
        t0 = time.monotonic()
        seen = []
        fleet.run(0.3, realtime=True, on_step=seen.append)
        assert len(seen) == 150 and seen[-1] == pytest.approx(0.3)
        assert time.monotonic() - t0 >= 0.29
        assert fleet.time_s == pytest.approx(0.3, abs=fleet.world.timestep_s)


def test_vehicles_subcommand_runs_and_rejects_bad_input(capsys):
    rc = dispatch("cg-sim", "test", ("sim.vehicles",),
                  ["vehicles", "--robots", "2", "--no-realtime", "--duration", "0.2",
                   "--local-port-base", "0", "--remote-port-base", "9", "--log-level", "WARNING"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "vehicle 1: sysid 2" in out and "simulated 0.20 s" in out
    assert dispatch("cg-sim", "test", ("sim.vehicles",), ["vehicles", "--robots", "0"]) == 2
    assert "--robots must be >= 1" in capsys.readouterr().err


def test_eight_vehicle_fleet_takes_off_over_mavlink_and_holds():
    """One client commands all eight autopilots (system ids 1..8) on their own ports."""
    import math

    from pymavlink.dialects.v20 import common as mavlink

    from sim.autopilot import FlightMode

    client = ScriptedClient()
    try:
        cfg = FleetConfig(n_vehicles=8, local_port_base=0, remote_port_base=client.port)
        # every autopilot sends to remote_port_base + k: only vehicle 0's telemetry reaches
        # the client; commands go to each autopilot's own port
        with SitlFleet(cfg) as fleet:
            fleet.run(0.1, realtime=False)
            for k, port in enumerate(fleet.local_ports):
                client.peer = ("127.0.0.1", port)
                client.command(k + 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                client.command(k + 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan,
                               math.nan, math.nan)
            fleet.run(5.0, realtime=False, on_step=lambda t: client.poll())
            assert all(ap.armed and ap.mode == FlightMode.HOLD for ap in fleet.autopilots)
            poses = fleet.world.poses()
            homes = np.array([ap.home_enu_m for ap in fleet.autopilots])
            assert np.allclose(poses[:, 2] - homes[:, 2], 2.5, atol=0.15)
            assert np.allclose(poses[:, :2], homes[:, :2], atol=0.05)
    finally:
        client.close()
