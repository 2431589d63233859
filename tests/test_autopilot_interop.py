"""Interoperability: MAVSDK, an independent MAVLink implementation (the C++ library that
ground stations and companion computers fly PX4 and ArduPilot with), connects to the
simulated autopilots, finds them healthy, arms, takes off, reads the position and lands.
PX4 style over UDP (including offboard control), ArduPilot style over TCP."""

import asyncio
import math
import socket

import pytest

from shared_data import missing

try:
    import mavsdk.asyncio  # noqa: F401
except ImportError:
    # a test dependency (pyproject's [test] extra): under CI its absence fails the run
    missing("mavsdk >= 4 (the ctypes binding)", "pip install -e '.[test]'")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.autopilot import Autopilot
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from sim_bridge.autopilot import Fleet
from sim_bridge.site import EstimateModel, FlightModel, load_site
from sim_bridge.vehicle import site_to_geodetic

# An agile drone and a short start-up keep these real-time flights to a few seconds; the
# conventions (frames, units, modes) are checked on an exact estimate, so a position the
# client reads is where the vehicle is (test_autopilot.py checks the estimate's error).
FLIGHT = FlightModel(health_delay_s=0.5, max_accel_m_s2=8.0, velocity_time_constant_s=0.15,
                     position_gain=3.0, land_speed_m_s=3.0,
                     estimate=EstimateModel(lag_s=0, position_bias_m=0, position_noise_m=0,
                                            yaw_bias_deg=0, attitude_noise_deg=0))
STEP_TIMEOUT_S = 10.0


def street():
    return load_site("street").model_copy(update={"flight": FLIGHT})


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def first(stream, condition=lambda value: True):
    """The first value of an async telemetry stream meeting ``condition``."""
    async def scan():
        async for value in stream:
            if condition(value):
                return value
    return await asyncio.wait_for(scan(), STEP_TIMEOUT_S)


async def connect(mavsdk: Mavsdk, url: str):
    await mavsdk.add_any_connection(url)
    system = await mavsdk.first_autopilot(timeout_s=STEP_TIMEOUT_S)
    assert system is not None, f"MAVSDK found no autopilot on {url}"
    return system, TelemetryAsync(system), ActionAsync(system)


async def take_off_when_healthy(fleet: Fleet, telemetry: TelemetryAsync, action: ActionAsync):
    """Health all ok, home where the drone stands, arm, take off; returns the position."""
    await first(telemetry.subscribe_health_all_ok(), bool)
    health = await telemetry.health()
    assert health.is_global_position_ok and health.is_home_position_ok and health.is_armable
    home = await first(telemetry.subscribe_home())
    lat, lon, alt = site_to_geodetic((5.0, 13.5, 0.0), fleet.site.flight.origin)  # drone1
    assert home.latitude_deg == pytest.approx(lat, abs=1e-6)
    assert home.longitude_deg == pytest.approx(lon, abs=1e-6)
    assert home.absolute_altitude_m == pytest.approx(alt, abs=0.01)
    await action.arm()
    assert await first(telemetry.subscribe_armed(), bool)
    await action.takeoff()
    assert await first(telemetry.subscribe_in_air(), bool)
    return await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 1.9)


async def land_and_disarm(telemetry: TelemetryAsync, action: ActionAsync):
    await action.land()
    await first(telemetry.subscribe_armed(), lambda armed: not armed)
    await first(telemetry.subscribe_in_air(), lambda in_air: not in_air)


def test_mavsdk_flies_the_px4_style_autopilot_offboard():
    port = free_udp_port()  # MAVSDK listens there, as for PX4 SITL's 14540

    async def fly(fleet: Fleet):
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            system, telemetry, action = await connect(mavsdk, f"udpin://127.0.0.1:{port}")
            assert await system.autopilot_type() == Autopilot.PX4
            position = await take_off_when_healthy(fleet, telemetry, action)
            assert position.relative_altitude_m < FLIGHT.takeoff_altitude_m + 0.2
            await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            offboard = OffboardAsync(system)
            await offboard.set_position_ned(PositionNedYaw(2.0, -1.5, -3.0, 90.0))
            await offboard.start()
            assert await offboard.is_active()
            await first(telemetry.subscribe_position_velocity_ned(),
                        lambda pv: math.dist((pv.position.north_m, pv.position.east_m,
                                              pv.position.down_m), (2.0, -1.5, -3.0)) < 0.1)
            heading = await first(telemetry.subscribe_heading(),
                                  lambda h: abs(h.heading_deg - 90.0) < 1.0)
            assert heading.heading_deg == pytest.approx(90.0, abs=1.0)  # facing east
            state = fleet.states()["drone1"]
            assert state.position == pytest.approx((3.5, 15.5, 3.0), abs=0.15)  # site frame
            assert state.yaw_deg == pytest.approx(0.0, abs=1.0)
            await offboard.stop()
            await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            await land_and_disarm(telemetry, action)

    with Fleet(street(), style="px4", base_port=port, bind_base=0) as fleet:
        asyncio.run(fly(fleet))
        stats = fleet.stats()["drone1"]
    assert (stats.breaches, stats.refused_setpoints, stats.rejected_commands) == (0, 0, 0)


def ask_for_telemetry(port: int) -> None:
    """What sets an ArduPilot's telemetry rates on a real vehicle before MAVSDK connects
    (its SRn_ parameters, or a ground station such as MAVProxy): MAVSDK asks only for
    what its plugins' set_rate calls name, and an ArduPilot sends nothing but heartbeats
    until asked.  The rates outlive this connection, as a serial port's do."""
    from pymavlink import mavutil
    gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=254)
    try:
        assert gcs.wait_heartbeat(timeout=STEP_TIMEOUT_S) is not None
        gcs.mav.request_data_stream_send(1, 1, mavutil.mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                  mavutil.mavlink.MAVLINK_MSG_ID_HOME_POSITION, 1e6, 0, 0,
                                  0, 0, 0)
        assert gcs.recv_match(type="COMMAND_ACK", blocking=True,
                              timeout=STEP_TIMEOUT_S) is not None
    finally:
        gcs.close()


def test_mavsdk_flies_the_ardupilot_style_autopilot_over_tcp():
    async def fly(fleet: Fleet):
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            url = f"tcpout://127.0.0.1:{fleet.ports['drone1']}"  # as to ArduPilot SITL's 5760
            system, telemetry, action = await connect(mavsdk, url)
            assert await system.autopilot_type() == Autopilot.ARDUPILOT
            await action.set_takeoff_altitude(3.0)  # MAVSDK sends it as param7 to ArduPilot
            position = await take_off_when_healthy(fleet, telemetry, action)
            await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 2.85)
            assert position.latitude_deg == pytest.approx(
                site_to_geodetic((5.0, 13.5, 0.0), fleet.site.flight.origin)[0], abs=1e-6)
            assert await telemetry.flight_mode() == FlightMode.OFFBOARD  # MAVSDK's GUIDED
            await land_and_disarm(telemetry, action)

    with Fleet(street(), style="ardupilot", base_port=0) as fleet:
        ask_for_telemetry(fleet.ports["drone1"])
        asyncio.run(fly(fleet))
        stats = fleet.stats()["drone1"]
    assert (stats.breaches, stats.refused_setpoints, stats.rejected_commands) == (0, 0, 0)
