"""Lockstep runs are reproducible: the same script over real UDP gives bit-identical
trajectories, because nothing in the world or the autopilots reads a wall clock and a
packet is always consumed at the step after it was sent."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import AutopilotConfig, Px4LikeAutopilot
from sim.world import World, ground_poses
from tests.sim.mavclient import ScriptedClient


def _scripted_run() -> np.ndarray:
    world = World.build(2, ground_poses([[0.0, 0.0, 0.0], [2.0, 0.0, 1.0]]))
    clients = [ScriptedClient(system_id=200 + k) for k in range(2)]
    aps = [Px4LikeAutopilot(world, k, AutopilotConfig(instance=k, bind_port=0,
                                                       remote_port=clients[k].port)).start()
           for k in range(2)]
    trace = []
    try:
        n = int(round(12.0 / world.timestep_s))
        for step in range(n):
            t = world.time_s
            for ap in aps:
                ap.step(t)
            for k, c in enumerate(clients):
                c.poll()
                sysid = k + 1
                if c.peer is None:
                    continue
                if step == 600:
                    c.command(sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                elif step == 610:
                    c.command(sysid, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan,
                              math.nan, math.nan)
                elif step >= 2500 and step % 25 == 0:           # 20 Hz stream
                    c.velocity_body(sysid, int(t * 1000), 0.5 + 0.3 * k, -0.2, 0.0, 0.3 - 0.6 * k)
                if step == 3200:
                    c.command(sysid, mavlink.MAV_CMD_DO_SET_MODE, 1, 6)
            world.step()
            if step % 100 == 0:
                trace.append(world.data.qpos.copy())
        assert all(ap.mode.name == "OFFBOARD" for ap in aps)
        return np.array(trace)
    finally:
        for ap in aps:
            ap.close()
        for c in clients:
            c.close()


def test_two_identical_lockstep_runs_are_bit_identical():
    a = _scripted_run()
    b = _scripted_run()
    assert np.array_equal(a, b)
    assert np.ptp(a[:, 0]) > 1.0        # and the vehicles did fly
