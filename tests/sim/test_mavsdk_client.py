"""A standard MAVLink client, MAVSDK, flies a simulated vehicle as it would PX4 SITL.

Client: the ``mavsdk`` wheel (v4.x, MAVSDK's native Python binding: the C++ MAVSDK core as
``libcmavsdk.so`` inside the wheel, no ``mavsdk_server`` process; the gRPC wrapper of
MAVSDK-Python < 4 lives on as ``mavsdk-grpc`` and runs the same C++ core behind gRPC).
Nothing is mocked: a MuJoCo vehicle with the PX4-like autopilot, as ``cg-sim vehicles
--robots 1`` runs it (``SitlFleet``, paced to the wall clock in a background thread), and
MAVSDK listening on a UDP port the way PX4 SITL clients do (``udpin://...:14540`` there, a
free port here: the vehicle sends to it, MAVSDK answers to the vehicle's source address).

Flow, as in MAVSDK's examples: discover the autopilot, wait for health (SYS_STATUS bits,
HOME_POSITION), arm, ``action.takeoff()`` (MIS_TAKEOFF_ALT 2.5 m), a refused disarm in the
air, the offboard hand-over (``set_velocity_body`` then ``offboard.start()``), a step in
body velocity and yaw rate, ``offboard.stop()`` (HOLD), ``action.land()``, disarm.

Real time (speed 1): MAVSDK's offboard stream (20 Hz), its command time-outs and retries
run on the wall clock, and the autopilot's offboard rules on the simulation clock; at 1x
they agree, as with PX4 SITL.  Settling times are measured on the vehicle's clock (the
ODOMETRY/ATTITUDE time stamps that MAVSDK hands over), so a loaded machine on which the
simulation falls behind the wall clock makes the test slower, not looser.

Bounds (docs/sim.md, tests/sim/test_autopilot_sitl.py): no sensor noise, no disturbance,
so after settling the error is the residual of the closed-loop transient.  The velocity
loop (2 1/s) over the attitude loop (7 1/s) is a first-order lag of ~0.65 s: 3 s after the
step the linear residual of a 1 m/s step is exp(-3/0.65) ~ 1 % (0.01 m/s), the velocity
integrator's tail is of the same order; the yaw-rate loop (feed-forward + 3 1/s yaw loop)
leaves < 0.35 * exp(-3 * 3) rad/s.  The turn's centripetal acceleration is fed forward.
Bounds: 0.05 m/s per body axis, 0.02 rad/s on the yaw rate (2.5-5x the estimates, the
lockstep test's bounds: MAVSDK's stream is a constant setpoint, and telemetry is checked on
its own time stamps, so the wall-clock transport adds no error in steady state).  Derived:
horizontal speed from LOCAL_POSITION_NED within 0.05 * sqrt(2) ~ 0.07 m/s of the
commanded one; yaw rate from ATTITUDE's yaw (a least-squares slope over 1 s of 50 Hz
samples) within the same 0.02 rad/s.

Not covered (docs/sim.md, "Standard clients"): the parameter protocol (``param``,
``action.get_takeoff_altitude`` time out), missions, PING; the autopilot wants the
setpoint stream for 1 s before OFFBOARD where PX4's code takes one recent setpoint, so
MAVSDK's immediate ``offboard.start()`` is refused by default (``--offboard-stream-s 0``
accepts it; both are pinned below).
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from mavsdk import Autopilot
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError, ActionResult
from mavsdk.plugins.offboard import OffboardError, OffboardResult, VelocityBodyYawspeed
from mavsdk.plugins.telemetry import FlightMode, LandedState

from sim.autopilot import AutopilotConfig
from sim.vehicles import FleetConfig, SitlFleet

TEST_BUDGET_S = 90.0            # wall clock for one flight; a hang fails here, not at pytest's 300 s
WAIT_S = 10.0                   # wall clock for one state change (mode, landed state, ...)
TAKEOFF_ALTITUDE_M = 2.5        # AutopilotConfig.takeoff_altitude_m (PX4's MIS_TAKEOFF_ALT)
TAKEOFF_ALTITUDE_TOL_M = 0.2    # HOLD comes within 0.1 m of the target at < 0.2 m/s; the 5 Hz
                                # GLOBAL_POSITION_INT lags <= 0.2 s x 0.2 m/s: < 0.14 m (measured 0.05)
OFFBOARD_STREAM_S = 1.0         # AutopilotConfig.offboard_stream_required_s default
SETTLE_S = 3.0                  # vehicle time after the step before the check
WINDOW_S = 1.0                  # vehicle time over which every sample is checked
VEL_TOL_M_S = 0.05
YAW_RATE_TOL_RAD_S = 0.02

# the step: forward 1 m/s, 0.5 m/s to the left, level, turning right (clockwise) at 20 deg/s
STEP = VelocityBodyYawspeed(forward_m_s=1.0, right_m_s=-0.5, down_m_s=0.0, yawspeed_deg_s=20.0)


def _udp_port_probe() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", random.randint(20000, 60000)))
        return s.getsockname()[1]


async def _listen(mavsdk: Mavsdk) -> int:
    """MAVSDK listens on a free loopback UDP port (its bind is exclusive: a port another
    test holds fails with BIND_ERROR and another one is tried)."""
    for _ in range(50):
        try:
            port = _udp_port_probe()
        except OSError:
            continue
        try:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            return port
        except MavsdkConnectionError:
            continue
    raise RuntimeError("no free UDP port for MAVSDK after 50 tries")


class _Fleet:
    """One simulated vehicle (``cg-sim vehicles --robots 1``) paced to the wall clock in a
    background thread, sending to ``remote_port``."""

    def __init__(self, remote_port: int, autopilot: AutopilotConfig) -> None:
        self.fleet = SitlFleet(FleetConfig(n_vehicles=1, local_port_base=0,
                                           remote_port_base=remote_port, autopilot=autopilot))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sitl-fleet", daemon=True)
        self.error: BaseException | None = None

    def _run(self) -> None:
        try:
            self.fleet.run(realtime=True, speed=1.0, should_stop=self._stop.is_set)
        except BaseException as exc:     # surfaced by the test
            self.error = exc

    def __enter__(self) -> _Fleet:
        self.fleet.start()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.fleet.close()


@dataclass(frozen=True)
class _OdometrySample:
    time_s: float                   # vehicle time (ODOMETRY time_usec)
    velocity_body_frd_m_s: tuple[float, float, float]
    yaw_rate_frd_rad_s: float


@dataclass(frozen=True)
class _AttitudeSample:
    time_s: float                   # vehicle time (ATTITUDE time_boot_ms)
    yaw_deg: float


class _Telemetry:
    """MAVSDK's telemetry subscriptions recorded as they arrive."""

    def __init__(self, telemetry: TelemetryAsync) -> None:
        self.telemetry = telemetry
        self.odometry: list[_OdometrySample] = []
        self.attitude: list[_AttitudeSample] = []
        self.speed_ned: list[tuple[float, float, float]] = []   # (vehicle time of the last odometry, |v_h|, v_down)
        self._tasks: list[asyncio.Task] = []

    def start(self) -> None:
        self._tasks = [asyncio.create_task(self._odometry()), asyncio.create_task(self._attitude()),
                       asyncio.create_task(self._position_velocity())]

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _odometry(self) -> None:
        async for o in self.telemetry.subscribe_odometry():
            v = o.velocity_body
            self.odometry.append(_OdometrySample(o.time_usec * 1e-6, (v.x_m_s, v.y_m_s, v.z_m_s),
                                                 o.angular_velocity_body.yaw_rad_s))

    async def _attitude(self) -> None:
        async for e in self.telemetry.subscribe_attitude_euler():
            self.attitude.append(_AttitudeSample(e.timestamp_us * 1e-6, e.yaw_deg))

    async def _position_velocity(self) -> None:
        # LOCAL_POSITION_NED has a time stamp on the wire but MAVSDK drops it: stamp each
        # sample with the newest ODOMETRY time (both come at >= 30 Hz: <= 33 ms apart).
        async for pv in self.telemetry.subscribe_position_velocity_ned():
            v = pv.velocity
            if self.odometry:
                self.speed_ned.append((self.odometry[-1].time_s, math.hypot(v.north_m_s, v.east_m_s),
                                       v.down_m_s))

    def vehicle_time_s(self) -> float:
        return self.odometry[-1].time_s if self.odometry else -math.inf

    async def until_vehicle_time(self, t_s: float, fleet: _Fleet) -> None:
        end = time.monotonic() + WAIT_S + (t_s - self.vehicle_time_s())
        while self.vehicle_time_s() < t_s:
            assert fleet.error is None, fleet.error
            assert time.monotonic() < end, f"vehicle time stuck at {self.vehicle_time_s():.2f} s"
            await asyncio.sleep(0.02)


async def _until(pred, what: str, timeout_s: float = WAIT_S):
    end = time.monotonic() + timeout_s
    while True:
        value = await pred()
        if value:
            return value
        assert time.monotonic() < end, f"timed out after {timeout_s} s waiting for {what}"
        await asyncio.sleep(0.05)


async def _connect(mavsdk: Mavsdk, autopilot: AutopilotConfig):
    port = await _listen(mavsdk)
    fleet = _Fleet(port, autopilot)
    fleet.__enter__()
    try:
        system = await mavsdk.first_autopilot(timeout_s=5.0)       # heartbeats at 1 Hz
        assert system is not None, "MAVSDK discovered no autopilot"
        assert await system.is_connected()
        assert await system.get_system_id() == 1
        assert await system.autopilot_type() == Autopilot.PX4
    except BaseException:
        fleet.__exit__(None, None, None)
        raise
    return fleet, system


async def _fly_offboard_velocity_step() -> None:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
        fleet, system = await _connect(mavsdk, AutopilotConfig())
        tel = TelemetryAsync(system)
        action, offboard = ActionAsync(system), OffboardAsync(system)
        rec = _Telemetry(tel)
        rec.start()
        try:
            # health as MAVSDK's examples wait for it (SYS_STATUS every 1 s, HOME_POSITION)
            health = await _until(lambda: _healthy(tel), "MAVSDK health all ok")
            assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
            assert health.is_magnetometer_calibration_ok and health.is_local_position_ok
            assert await tel.flight_mode() == FlightMode.HOLD
            assert await tel.landed_state() == LandedState.ON_GROUND
            home = await tel.home()
            assert home.latitude_deg == pytest.approx(47.397742, abs=1e-6)
            assert home.absolute_altitude_m == pytest.approx(488.0, abs=0.01)

            await action.arm()
            assert await _until(tel.armed, "armed")
            await action.takeoff()
            await _until(lambda: _is(tel.landed_state, LandedState.IN_AIR), "in air")
            await _until(lambda: _is(tel.flight_mode, FlightMode.HOLD), "HOLD after the take-off")
            alt = (await tel.position()).relative_altitude_m
            assert abs(alt - TAKEOFF_ALTITUDE_M) < TAKEOFF_ALTITUDE_TOL_M, alt
            # PX4 refuses a disarm in the air (COMMAND_ACK DENIED -> COMMAND_DENIED)
            with pytest.raises(ActionError) as denied:
                await action.disarm()
            assert denied.value.result == ActionResult.COMMAND_DENIED
            assert await tel.armed()

            # the offboard hand-over: MAVSDK streams the setpoint at 20 Hz from here on
            await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
            t_stream = rec.vehicle_time_s()
            with pytest.raises(OffboardError) as refused:    # < 1 s of stream (see docstring)
                await offboard.start()
            assert refused.value.result == OffboardResult.COMMAND_DENIED
            await rec.until_vehicle_time(t_stream + OFFBOARD_STREAM_S + 0.2, fleet)
            await offboard.start()
            await _until(lambda: _is(tel.flight_mode, FlightMode.OFFBOARD), "OFFBOARD")
            assert await offboard.is_active()

            await offboard.set_velocity_body(STEP)
            t_step = rec.vehicle_time_s()
            await rec.until_vehicle_time(t_step + SETTLE_S + WINDOW_S, fleet)
            _check_tracking(rec, t_step + SETTLE_S, t_step + SETTLE_S + WINDOW_S)

            await offboard.stop()
            await _until(lambda: _is(tel.flight_mode, FlightMode.HOLD), "HOLD after offboard.stop()")
            await action.land()
            await _until(lambda: _is(tel.flight_mode, FlightMode.LAND), "LAND")
            # 2.5 m at 0.7 m/s: ~4 s of descent
            await _until(lambda: _is(tel.landed_state, LandedState.ON_GROUND), "on the ground", 15.0)
            await action.disarm()            # accepted on the ground (even if auto-disarm came first)
            await _until(lambda: _not(tel.armed), "disarmed", 3.0)
            assert fleet.error is None, fleet.error
            ap = fleet.fleet.autopilots[0]
            assert not ap.armed and ap.stats.setpoints_accepted > 0 and ap.stats.setpoints_rejected == 0
        finally:
            await rec.stop()
            fleet.__exit__(None, None, None)


async def _immediate_offboard_start_with_no_stream_requirement() -> None:
    """MAVSDK's own order (set_velocity_body, offboard.start() at once, as in its
    offboard_velocity_body.py example) against ``cg-sim vehicles --offboard-stream-s 0``."""
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
        fleet, system = await _connect(mavsdk, AutopilotConfig(offboard_stream_required_s=0.0))
        tel = TelemetryAsync(system)
        action, offboard = ActionAsync(system), OffboardAsync(system)
        try:
            await _until(lambda: _healthy(tel), "MAVSDK health all ok")
            await action.arm()
            await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
            await offboard.start()
            await _until(lambda: _is(tel.flight_mode, FlightMode.OFFBOARD), "OFFBOARD")
            await offboard.stop()
            await _until(lambda: _is(tel.flight_mode, FlightMode.HOLD), "HOLD after offboard.stop()")
            await action.disarm()
            await _until(lambda: _not(tel.armed), "disarmed", 3.0)
            assert fleet.error is None, fleet.error
        finally:
            fleet.__exit__(None, None, None)


async def _healthy(tel: TelemetryAsync):
    h = await tel.health()
    return h if (h.is_global_position_ok and h.is_home_position_ok and h.is_armable) else None


async def _is(getter, value) -> bool:
    return await getter() == value


async def _not(getter) -> bool:
    return not await getter()


def _check_tracking(rec: _Telemetry, t0_s: float, t1_s: float) -> None:
    cmd_body = np.array([STEP.forward_m_s, STEP.right_m_s, STEP.down_m_s])
    cmd_yaw_rate = math.radians(STEP.yawspeed_deg_s)

    odo = [s for s in rec.odometry if t0_s <= s.time_s <= t1_s]
    assert len(odo) >= 0.8 * 50 * (t1_s - t0_s), len(odo)                    # ODOMETRY at 50 Hz
    vel = np.array([s.velocity_body_frd_m_s for s in odo])
    err = np.abs(vel - cmd_body).max(axis=0)
    assert np.all(err < VEL_TOL_M_S), f"body velocity error (fwd, right, down) {err} m/s"
    yaw_err = max(abs(s.yaw_rate_frd_rad_s - cmd_yaw_rate) for s in odo)
    assert yaw_err < YAW_RATE_TOL_RAD_S, f"yaw rate error {yaw_err} rad/s"

    ned = [(h, d) for t, h, d in rec.speed_ned if t0_s <= t <= t1_s]
    assert len(ned) >= 0.8 * 30 * (t1_s - t0_s), len(ned)                    # LOCAL_POSITION_NED at 30 Hz
    speed_err = max(abs(h - math.hypot(cmd_body[0], cmd_body[1])) for h, _ in ned)
    assert speed_err < VEL_TOL_M_S * math.sqrt(2.0), f"horizontal speed error {speed_err} m/s"
    assert max(abs(d) for _, d in ned) < VEL_TOL_M_S

    att = [s for s in rec.attitude if t0_s <= s.time_s <= t1_s]
    assert len(att) >= 0.8 * 50 * (t1_s - t0_s), len(att)                    # ATTITUDE at 50 Hz
    t = np.array([s.time_s for s in att])
    yaw = np.unwrap(np.radians([s.yaw_deg for s in att]))
    slope = np.polyfit(t - t[0], yaw, 1)[0]          # NED yaw grows clockwise, as the FRD rate
    assert abs(slope - cmd_yaw_rate) < YAW_RATE_TOL_RAD_S, f"ATTITUDE yaw rate {slope} rad/s"


@pytest.mark.slow
def test_mavsdk_arms_takes_off_flies_offboard_velocity_and_lands():
    asyncio.run(asyncio.wait_for(_fly_offboard_velocity_step(), TEST_BUDGET_S))


def test_mavsdk_immediate_offboard_start_is_accepted_without_a_stream_requirement():
    asyncio.run(asyncio.wait_for(_immediate_offboard_start_with_no_stream_requirement(), 30.0))
