"""Simulated autopilots over real loopback sockets, driven by a pymavlink ground station
as a flight stack would drive ArduCopter SITL (TCP) or PX4 SITL (UDP)."""

import json
import math
import os
import select
import socket
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")  # before mavutil loads: talk MAVLink 2 as the bridge does
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim_bridge.autopilot import (TYPE_MASK_POSITION, TYPE_MASK_POSITION_YAW,
                                  TYPE_MASK_VELOCITY, TYPE_MASK_VELOCITY_YAW_RATE,
                                  AutopilotEndpoint, Fleet, SetpointRefused, custom_mode_of,
                                  mode_from_custom, px4_custom_mode, setpoint_from_local_ned)
from sim_bridge.site import load_site
from sim_bridge.vehicle import Mode, Vehicle, site_to_geodetic, site_to_ned, site_yaw_to_ned

m = mavlink2
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = (
    m.MAV_RESULT_ACCEPTED, m.MAV_RESULT_TEMPORARILY_REJECTED, m.MAV_RESULT_DENIED,
    m.MAV_RESULT_UNSUPPORTED, m.MAV_RESULT_FAILED)
PREARM = m.MAV_SYS_STATUS_PREARM_CHECK
ARMED = m.MAV_MODE_FLAG_SAFETY_ARMED
GUIDED, LAND = 4, 9  # ArduCopter
PX4_OFFBOARD = px4_custom_mode(6)
PX4_LOITER = px4_custom_mode(4, 3)
PX4_TAKEOFF = px4_custom_mode(4, 2)
PX4_LAND = px4_custom_mode(4, 6)
HOME = (5.0, 5.0)  # the test site's drone start: the LOCAL_NED origin


def site_file(tmp_path, **flight) -> str:
    """A 20 m x 7 m yard with one drone; geofence 1 m around it, 10 m high.  The drone
    is more agile than the default (vehicle limits are tested in test_vehicle.py), so
    that these real-time flights stay short."""
    settings = {"fence_margin_m": 1.0, "max_altitude_m": 10.0, "health_delay_s": 0.3,
                "max_accel_m_s2": 8.0, "velocity_time_constant_s": 0.15, "position_gain": 3.0,
                "land_speed_m_s": 3.0, **flight}
    # the MAVLink conventions are checked on an exact estimate; a site's own is tested
    # in test_vehicle.py and below
    estimate = {"lag_s": 0, "position_bias_m": 0, "position_noise_m": 0, "yaw_bias_deg": 0,
                "attitude_noise_deg": 0, **settings.pop("estimate", {})}
    table = "\n".join(f"{k} = {json.dumps(v)}" for k, v in settings.items())
    table += "\n[flight.estimate]\n" + "\n".join(f"{k} = {v}" for k, v in estimate.items())
    path = tmp_path / "yard.toml"
    path.write_text(f"""
name = "yard"
bounds = {{ x_min = 0.0, x_max = 20.0, y_min = 0.0, y_max = 7.0 }}
[[cameras]]
id = "c"
position = [-1, 5, 4]
yaw_deg = 0
pitch_deg = 15
[[drones]]
id = "d1"
start = [{HOME[0]}, {HOME[1]}, 3.0]
[flight]
{table}
""")
    return str(path)


class GroundStation:
    """A pymavlink ground station (system 255) talking to drone system 1."""

    def __init__(self, url: str):
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.mav = self.conn.mav

    def recv(self, kind: str, timeout: float = 5.0, until=lambda msg: True):
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(type=kind, blocking=True, timeout=left)
            if msg is not None and until(msg):
                return msg
        raise AssertionError(f"no matching {kind} within {timeout} s")

    def first_of(self, kinds: list[str], timeout: float = 3.0) -> dict:
        """The next message of each of ``kinds``, waiting for all of them at once."""
        got, deadline = {}, time.monotonic() + timeout
        while len(got) < len(kinds) and (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(type=kinds, blocking=True, timeout=left)
            if msg is not None:
                got.setdefault(msg.get_type(), msg)
        assert len(got) == len(kinds), f"only {sorted(got)} of {kinds} within {timeout} s"
        return got

    def count(self, kind: str, seconds: float) -> int:
        n, deadline = 0, time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            if self.conn.recv_match(type=kind, blocking=True, timeout=left) is not None:
                n += 1
        return n

    def command(self, command: int, *params: float, target: int = 1) -> int:
        params = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(target, 1, command, 0, *params)
        return self.recv("COMMAND_ACK", 3.0, lambda a: a.command == command).result

    def set_mode(self, main: float, sub: float = 0.0) -> int:
        return self.command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def setpoint(self, mask: int, ned=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yaw=0.0,
                 yaw_rate=0.0, frame=m.MAV_FRAME_LOCAL_NED) -> None:
        self.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, *ned, *vel,
                                                    0.0, 0.0, 0.0, yaw, yaw_rate)

    def fly_to(self, ned, yaw=0.0, timeout=8.0, tol=0.15):
        """Stream position+yaw setpoints at 20 Hz until LOCAL_POSITION_NED is at ``ned``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.setpoint(TYPE_MASK_POSITION_YAW, ned, yaw=yaw)
            pos = self.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
            if pos is not None and math.dist((pos.x, pos.y, pos.z), ned) < tol:
                return pos
        raise AssertionError(f"did not reach {ned} within {timeout} s")

    def stream(self, seconds: float, mask: int, ned=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.setpoint(mask, ned, vel)
            self.conn.recv_match(blocking=True, timeout=0.05)

    def wait_healthy(self):
        self.recv("SYS_STATUS", 5.0, lambda s: s.onboard_control_sensors_health & PREARM)

    def mode(self) -> int:
        return self.recv("HEARTBEAT").custom_mode

    def armed(self) -> bool:
        return bool(self.recv("HEARTBEAT").base_mode & ARMED)

    def close(self):
        self.conn.close()


@pytest.fixture
def bridge(tmp_path):
    """Start a one-drone fleet on free loopback ports and connect a ground station."""
    running = []

    def start(style="ardupilot", streams=True, **flight):
        site = load_site(site_file(tmp_path, **flight))
        if style == "ardupilot":
            fleet = Fleet(site, base_port=0)
            gcs = GroundStation(f"tcp:127.0.0.1:{fleet.ports['d1']}")
        else:
            gcs = GroundStation("udpin:127.0.0.1:0")  # bind first: the bridge sends to it
            fleet = Fleet(site, style="px4", base_port=gcs.conn.port.getsockname()[1],
                          bind_base=0)
        running.append((fleet.start(), gcs))
        gcs.recv("HEARTBEAT")
        if style == "ardupilot" and streams:
            # as a ground station does (MAVProxy, QGroundControl): an ArduPilot sends
            # nothing but heartbeats until asked
            gcs.mav.request_data_stream_send(1, 1, m.MAV_DATA_STREAM_ALL, 10, 1)
        # 10 Hz heartbeats and status, so that waiting for a mode, arming or health
        # change takes 0.1 s, not 1
        for msg_id in (m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_SYS_STATUS):
            assert gcs.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 100_000) == ACCEPTED
        return fleet, gcs

    yield start
    for fleet, gcs in running:
        gcs.close()
        fleet.stop()


# -- pure MAVLink conventions -----------------------------------------------------------
def test_type_masks_decode_to_site_setpoints():
    ned, vel = (3.0, 4.0, -5.0), (1.0, 2.0, -0.5)
    sp = setpoint_from_local_ned(1, TYPE_MASK_POSITION, ned, vel, 1.0, 1.0, HOME)
    assert sp.position == (9.0, 8.0, 5.0) and sp.velocity is None and sp.yaw_deg is None
    sp = setpoint_from_local_ned(1, TYPE_MASK_POSITION_YAW, ned, vel, math.pi / 2, 0.0, HOME)
    assert sp.position == (9.0, 8.0, 5.0) and sp.yaw_deg == pytest.approx(0.0)  # east
    sp = setpoint_from_local_ned(1, TYPE_MASK_VELOCITY, ned, vel, 0.0, 0.0, HOME)
    assert sp.position is None and sp.velocity == (2.0, 1.0, 0.5) and sp.yaw_rate_deg_s is None
    sp = setpoint_from_local_ned(1, TYPE_MASK_VELOCITY_YAW_RATE, ned, vel, 0.0, 0.5, HOME)
    assert sp.yaw_rate_deg_s == pytest.approx(-math.degrees(0.5))  # NED clockwise = site CW
    both = TYPE_MASK_POSITION_YAW & ~m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    sp = setpoint_from_local_ned(1, both, ned, vel, 0.0, 0.5, HOME)
    assert sp.yaw_deg == pytest.approx(90.0) and sp.yaw_rate_deg_s is None  # yaw wins
    sp = setpoint_from_local_ned(1, 0b110000000000 | 0b111000000, ned, vel, 0, 0, HOME)
    assert sp.position == (9.0, 8.0, 5.0) and sp.velocity == (2.0, 1.0, 0.5)


@pytest.mark.parametrize("frame, mask, ned, reason", [
    (m.MAV_FRAME_BODY_NED, TYPE_MASK_POSITION, (1, 1, -3), "frame 8 unsupported"),
    (1, TYPE_MASK_POSITION & ~0b111000000, (1, 1, -3), "acceleration"),
    (1, TYPE_MASK_POSITION | (1 << 9), (1, 1, -3), "acceleration and force"),
    (1, TYPE_MASK_POSITION | 0b100, (1, 1, -3), "part of the position"),
    (1, 0b110111111111, (1, 1, -3), "neither position nor velocity"),
    (1, TYPE_MASK_POSITION | 0x1000, (1, 1, -3), "bits above 11"),
    (1, TYPE_MASK_POSITION, (math.nan, 1, -3), "NaN"),
])
def test_unflyable_setpoints_are_refused_with_a_reason(frame, mask, ned, reason):
    with pytest.raises(SetpointRefused, match=reason):
        setpoint_from_local_ned(frame, mask, ned, (0, 0, 0), 0.0, 0.0, HOME)


def test_custom_mode_encodings():
    assert custom_mode_of("ardupilot", Mode.GUIDED) == 4 and custom_mode_of("ardupilot",
                                                                            Mode.LAND) == 9
    assert custom_mode_of("ardupilot", Mode.HOLD) == 5 and custom_mode_of("ardupilot",
                                                                         Mode.STANDBY) == 0
    assert custom_mode_of("ardupilot", Mode.TAKEOFF) == 4  # ArduCopter takes off in GUIDED
    assert PX4_OFFBOARD == 6 << 16 and PX4_LOITER == 4 << 16 | 3 << 24
    assert custom_mode_of("px4", Mode.TAKEOFF) == PX4_TAKEOFF
    assert custom_mode_of("px4", Mode.LAND) == PX4_LAND
    assert mode_from_custom("px4", PX4_OFFBOARD | 5 << 24) is Mode.GUIDED  # sub ignored
    assert mode_from_custom("px4", px4_custom_mode(4, 4)) is None  # AUTO.MISSION
    assert mode_from_custom("ardupilot", 17) is Mode.HOLD  # BRAKE, MAVSDK's offboard stop
    assert mode_from_custom("ardupilot", 6) is None  # RTL


# -- a steppable endpoint ---------------------------------------------------------------
def test_endpoint_steps_deterministically(tmp_path):
    """poll/tick with a synthetic clock: exact telemetry schedule and health switch."""
    site = load_site(site_file(tmp_path, health_delay_s=1.0))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    ep = AutopilotEndpoint("d1", Vehicle.from_site(site, "d1"), "px4", rx.getsockname()[1],
                           bind_port=0)
    try:
        for k in range(306):  # 0 to 3.05 s
            ep.poll(100.0 + k * 0.01)
            ep.tick(100.0 + k * 0.01)
        assert ep.vehicle.time == pytest.approx(3.05) and ep.healthy
        parser = mavlink2.MAVLink(None)
        msgs = []
        while select.select([rx], [], [], 0.2)[0]:
            msgs += parser.parse_buffer(rx.recv(65536)) or []
        kinds = [x.get_type() for x in msgs]
        assert kinds.count("HEARTBEAT") == 4  # at 0, 1, 2 and 3 s
        assert kinds.count("ATTITUDE") == 31 and kinds.count("SYS_STATUS") == 7
        fixes = [x.fix_type for x in msgs if x.get_type() == "GPS_RAW_INT"]
        assert fixes == [1] * 5 + [3] * 11  # 5 Hz; the fix comes at health_delay_s
        assert "AUTOPILOT_VERSION" not in kinds  # only on request
        # a command from the ground station's socket is answered on the next poll
        rx.sendto(mavlink2.MAVLink(None, 255, 190).command_long_encode(
            1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(
                mavlink2.MAVLink(None, 255, 190)), ("127.0.0.1", ep.bind_port))
        assert select.select(ep.sockets(), [], [], 2.0)[0]
        ep.poll(103.06)
        select.select([rx], [], [], 2.0)
        ack = [x for x in parser.parse_buffer(rx.recv(65536)) if x.get_type() == "COMMAND_ACK"]
        assert ack and ack[0].result == ACCEPTED and ep.flight_state().armed
    finally:
        ep.close()
        rx.close()


# -- ArduPilot style over TCP -----------------------------------------------------------
def test_the_telemetry_reports_the_estimate_not_the_truth(tmp_path):
    # on the ground at home: the truth is (0, 0, 0) in LOCAL_NED; the reports are the
    # vehicle's estimate, off by its bias and noise, the same for the same seed
    site = load_site(site_file(tmp_path, health_delay_s=0.0, estimate={
        "position_bias_m": 0.4, "position_noise_m": 0.05, "yaw_bias_deg": 2.0}))

    def reports(seed):
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        ep = AutopilotEndpoint("d1", Vehicle.from_site(site, "d1", seed), "px4",
                               rx.getsockname()[1], bind_port=0)
        try:
            for k in range(101):  # 0 to 1 s; the last tick sends LOCAL_POSITION_NED
                ep.tick(100.0 + k * 0.01)
            parser = mavlink2.MAVLink(None)
            msgs = []
            while select.select([rx], [], [], 0.2)[0]:
                msgs += parser.parse_buffer(rx.recv(65536)) or []
            est, truth = ep.estimate(), ep.flight_state()
        finally:
            ep.close()
            rx.close()
        local = [x for x in msgs if x.get_type() == "LOCAL_POSITION_NED"][-1]
        attitude = [x for x in msgs if x.get_type() == "ATTITUDE"][-1]
        return local, attitude, est, truth

    local, attitude, est, truth = reports(4)
    assert (local.x, local.y, local.z) == pytest.approx(site_to_ned(est.position, HOME),
                                                        abs=1e-5)
    assert attitude.yaw == pytest.approx(math.radians(site_yaw_to_ned(est.yaw_deg)), abs=1e-6)
    assert truth.position == (HOME[0], HOME[1], 0.0) and truth.yaw_deg == 0.0
    assert 0.01 < math.dist((local.x, local.y, local.z), (0, 0, 0)) < 2.0  # 5 sigma
    assert reports(4)[0].x == local.x and reports(5)[0].x != local.x


def test_ardupilot_identity_start_up_and_refusals(bridge):
    fleet, gcs = bridge(health_delay_s=1.0)
    hb = gcs.recv("HEARTBEAT")
    assert (hb.type, hb.autopilot) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.custom_mode == 0 and hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & ARMED
    starting = gcs.first_of(["SYS_STATUS", "GPS_RAW_INT", "EKF_STATUS_REPORT"])
    assert starting["SYS_STATUS"].onboard_control_sensors_present & PREARM
    assert not starting["SYS_STATUS"].onboard_control_sensors_health & PREARM
    assert starting["GPS_RAW_INT"].fix_type < 3
    assert not starting["EKF_STATUS_REPORT"].flags & m.EKF_POS_HORIZ_ABS
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == FAILED  # as ArduCopter does
    assert "PreArm" in gcs.conn.messages["STATUSTEXT"].text  # it came before the ACK
    assert gcs.set_mode(GUIDED) == FAILED  # no position yet
    assert gcs.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION) == FAILED
    assert gcs.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == FAILED  # disarmed
    assert gcs.command(m.MAV_CMD_NAV_LOITER_UNLIM) == UNSUPPORTED
    assert gcs.command(m.MAV_CMD_REQUEST_MESSAGE, 9999) == DENIED
    assert gcs.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    version = gcs.recv("AUTOPILOT_VERSION")
    assert version.capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert version.flight_sw_version >> 24 == 4  # ArduCopter 4.x
    assert gcs.command(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == ACCEPTED
    gcs.recv("AUTOPILOT_VERSION")
    # after health_delay_s: every sensor healthy, 3-D fix, EKF absolute position, home
    gcs.wait_healthy()
    status = gcs.recv("SYS_STATUS")
    assert status.onboard_control_sensors_health == status.onboard_control_sensors_present
    gps = gcs.recv("GPS_RAW_INT", until=lambda g: g.fix_type == 3)
    assert gps.satellites_visible >= 8
    assert gcs.recv("EKF_STATUS_REPORT").flags & m.EKF_POS_HORIZ_ABS
    assert gcs.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION) == ACCEPTED
    home = gcs.recv("HOME_POSITION")
    lat, lon, alt = site_to_geodetic((*HOME, 0.0), fleet.site.flight.origin)
    assert (home.latitude, home.longitude, home.altitude) == (round(lat * 1e7),
                                                              round(lon * 1e7), round(alt * 1e3))
    gcs.mav.set_mode_send(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)  # the message
    ack = gcs.recv("COMMAND_ACK", 3.0)
    assert (ack.command, ack.result) == (m.MAVLINK_MSG_ID_SET_MODE, ACCEPTED)  # as ArduPilot
    assert gcs.recv("HEARTBEAT", until=lambda h: h.custom_mode == GUIDED)
    assert fleet.stats()["d1"].rejected_commands == 6


def test_ardupilot_guided_takeoff_setpoints_and_landing(bridge):
    fleet, gcs = bridge()
    gcs.wait_healthy()
    assert gcs.set_mode(GUIDED) == ACCEPTED
    assert gcs.recv("HEARTBEAT", until=lambda h: h.custom_mode == GUIDED)
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED and gcs.armed()
    assert gcs.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.5) == ACCEPTED
    gcs.recv("EXTENDED_SYS_STATE", until=lambda s: s.landed_state == m.MAV_LANDED_STATE_TAKEOFF)
    gcs.recv("LOCAL_POSITION_NED", until=lambda p: p.z < -2.4)
    target = (1.5, 2.0, -3.0)  # 1.5 m north, 2 m east of home, 3 m up
    gcs.fly_to(target, yaw=math.pi / 2)  # facing east
    echo = gcs.recv("POSITION_TARGET_LOCAL_NED")
    assert echo.type_mask == TYPE_MASK_POSITION_YAW and echo.coordinate_frame == 1
    assert (echo.x, echo.y, echo.z) == pytest.approx(target) and echo.yaw == pytest.approx(
        math.pi / 2)
    assert gcs.recv("ATTITUDE", until=lambda a: abs(a.yaw - math.pi / 2) < 0.02)
    position = gcs.recv("GLOBAL_POSITION_INT")
    lat, lon, _ = site_to_geodetic((HOME[0] + 2.0, HOME[1] + 1.5, 3.0), fleet.site.flight.origin)
    assert position.relative_alt == pytest.approx(3000, abs=150)
    assert position.lat == pytest.approx(lat * 1e7, abs=20)  # 20e-7 deg: about 0.2 m
    assert position.lon == pytest.approx(lon * 1e7, abs=25)
    state = fleet.states()["d1"]  # the drone camera's pose, in the site frame
    assert state.position == pytest.approx((7.0, 6.5, 3.0), abs=0.15)
    assert state.yaw_deg == pytest.approx(0.0, abs=1.0) and state.mode is Mode.GUIDED
    assert gcs.command(m.MAV_CMD_NAV_LAND) == ACCEPTED
    assert gcs.recv("HEARTBEAT", until=lambda h: h.custom_mode == LAND)
    gcs.recv("HEARTBEAT", 6.0, lambda h: not h.base_mode & ARMED)
    gcs.recv("EXTENDED_SYS_STATE", until=lambda s: s.landed_state == m.MAV_LANDED_STATE_ON_GROUND)
    stats = fleet.stats()["d1"]
    assert (stats.breaches, stats.clamped, stats.refused_setpoints) == (0, 0, 0)


def test_ardupilot_refuses_bad_and_out_of_fence_setpoints_and_holds(bridge):
    fleet, gcs = bridge()
    gcs.wait_healthy()
    assert gcs.set_mode(GUIDED) == ACCEPTED
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    gcs.setpoint(TYPE_MASK_POSITION, (0.0, 0.0, -3.0))  # ArduCopter: take off first
    assert gcs.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == ACCEPTED
    gcs.recv("LOCAL_POSITION_NED", until=lambda p: p.z < -2.9)
    gcs.setpoint(TYPE_MASK_POSITION, (math.nan, 0.0, -3.0))
    gcs.setpoint(TYPE_MASK_POSITION, (1.0, 0.0, -3.0), frame=m.MAV_FRAME_BODY_NED)
    gcs.setpoint(0, (1.0, 0.0, -3.0))  # accelerations too
    gcs.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HEARTBEAT)  # a round trip
    assert fleet.stats()["d1"].refused_setpoints == 4
    # 100 m north is outside the fence (y <= 8): refused, the drone keeps its target
    gcs.setpoint(TYPE_MASK_POSITION, (2.0, 1.0, -3.0))
    before = gcs.recv("POSITION_TARGET_LOCAL_NED", until=lambda t: abs(t.x - 2.0) < 1e-3)
    for _ in range(5):
        gcs.setpoint(TYPE_MASK_POSITION, (100.0, 0.0, -3.0))
        time.sleep(0.05)
    gcs.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HEARTBEAT)
    assert fleet.stats()["d1"].refused_setpoints == 9
    assert gcs.recv("POSITION_TARGET_LOCAL_NED").x == pytest.approx(before.x)
    # a velocity stream that stops: after setpoint_timeout_s the drone brakes and holds
    gcs.stream(0.6, TYPE_MASK_VELOCITY, vel=(0.0, 2.0, 0.0))
    gcs.recv("LOCAL_POSITION_NED", until=lambda p: math.hypot(p.vx, p.vy) < 0.05)
    held = gcs.recv("LOCAL_POSITION_NED")
    again = gcs.recv("LOCAL_POSITION_NED", until=lambda p: p.time_boot_ms > held.time_boot_ms
                     + 300)
    assert math.dist((held.x, held.y, held.z), (again.x, again.y, again.z)) < 0.03
    assert gcs.mode() == GUIDED  # ArduCopter stays in GUIDED
    stats = fleet.stats()["d1"]
    assert stats.breaches == 0 and stats.clamped == 0 and stats.refused_setpoints == 9


def test_a_setpoint_flood_is_refused_beyond_the_rate_limit(bridge):
    from sim_bridge.autopilot import MAX_SETPOINT_RATE_HZ, SETPOINT_BURST
    fleet, gcs = bridge()
    gcs.wait_healthy()
    assert gcs.set_mode(GUIDED) == ACCEPTED
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert gcs.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == ACCEPTED
    gcs.recv("LOCAL_POSITION_NED", until=lambda p: p.z < -2.9)
    start = time.monotonic()
    for _ in range(400):  # as fast as the socket takes them
        gcs.setpoint(TYPE_MASK_POSITION, (1.0, 1.0, -3.0))
    gcs.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HEARTBEAT)  # a round trip
    allowed = SETPOINT_BURST + (time.monotonic() - start) * MAX_SETPOINT_RATE_HZ
    refused = fleet.stats()["d1"].refused_setpoints
    assert 400 - allowed - 1 <= refused < 400
    # a controller's pace after it is taken again, and the vehicle flies it
    time.sleep(0.3)
    gcs.fly_to((2.0, 1.0, -3.0))
    assert fleet.stats()["d1"].refused_setpoints == refused


def test_message_intervals_and_data_streams(bridge):
    _, gcs = bridge()
    attitude = m.MAVLINK_MSG_ID_ATTITUDE
    assert gcs.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 20_000) == ACCEPTED  # 50 Hz
    assert 24 <= gcs.count("ATTITUDE", 0.6) <= 36
    assert gcs.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1) == ACCEPTED
    gcs.count("ATTITUDE", 0.1)
    assert gcs.count("ATTITUDE", 0.4) == 0
    # 0: back to the default, which on ArduPilot's telemetry port is off
    assert gcs.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0) == ACCEPTED
    gcs.count("ATTITUDE", 0.1)
    assert gcs.count("ATTITUDE", 0.4) == 0
    assert gcs.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == DENIED
    gcs.wait_healthy()
    gcs.mav.request_data_stream_send(1, 1, m.MAV_DATA_STREAM_POSITION, 25, 1)
    assert 11 <= gcs.count("GLOBAL_POSITION_INT", 0.6) <= 19
    gcs.mav.request_data_stream_send(1, 1, m.MAV_DATA_STREAM_ALL, 0, 0)
    gcs.count("SYS_STATUS", 0.1)
    assert gcs.count("SYS_STATUS", 0.5) == 0 and gcs.recv("HEARTBEAT")  # heartbeats go on


def test_ardupilot_streams_nothing_but_heartbeats_until_asked_and_px4_does(bridge):
    """As the real autopilots: ArduPilot on SITL's TCP port sends HEARTBEAT only until a
    ground station asks for telemetry; PX4 streams its default set unasked.  A flight
    stack that does not ask cannot fly an ArduPilot (tests/test_drone.py)."""
    _, ardupilot = bridge("ardupilot", streams=False)
    ardupilot.count("SYS_STATUS", 0.2)  # the fixture's own SYS_STATUS interval...
    assert ardupilot.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_SYS_STATUS,
                             -1) == ACCEPTED  # ... taken back
    heard = set()
    deadline = time.monotonic() + 1.5
    while time.monotonic() < deadline:
        msg = ardupilot.conn.recv_match(blocking=True, timeout=0.1)
        if msg is not None:
            heard.add(msg.get_type())
    assert heard <= {"HEARTBEAT", "COMMAND_ACK", "STATUSTEXT"} and "HEARTBEAT" in heard
    _, px4 = bridge("px4")
    assert px4.count("LOCAL_POSITION_NED", 0.6) >= 3


def test_bad_input_never_stops_the_endpoint_and_clients_can_reconnect(bridge):
    fleet, gcs = bridge()
    raw = gcs.conn.port  # the TCP socket under pymavlink
    frame = bytearray(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(gcs.mav))
    frame[-1] ^= 0xFF  # a bad checksum
    raw.sendall(bytes(frame))
    # noise ending in a start-of-frame byte that claims 255 bytes: what follows is held
    # until that many bytes have come, then rescanned and recovered
    raw.sendall(bytes(range(256)) * 3)
    gcs.mav.command_long_send(7, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    gcs.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, *[math.nan] * 7)
    raw.sendall(bytes(300))
    assert gcs.recv("COMMAND_ACK", 3.0).result == DENIED  # the NaN mode, recovered
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 5) == DENIED
    assert not gcs.armed()  # the command to system 7 was not for this drone
    assert fleet.stats()["d1"].bad_messages >= 1
    url = f"tcp:127.0.0.1:{fleet.ports['d1']}"
    gcs.close()
    again = GroundStation(url)
    try:
        assert again.recv("HEARTBEAT").autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA
        replacement = GroundStation(url)  # a second connection takes the link over
        try:
            assert replacement.command(m.MAV_CMD_REQUEST_MESSAGE,
                                       m.MAVLINK_MSG_ID_HEARTBEAT) == ACCEPTED
        finally:
            replacement.close()
    finally:
        again.close()


def test_armed_drone_that_does_not_take_off_disarms_itself(bridge):
    fleet, gcs = bridge(auto_disarm_s=1.0)
    gcs.wait_healthy()
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    armed_at = time.monotonic()
    gcs.recv("HEARTBEAT", 3.0, lambda h: not h.base_mode & ARMED)
    assert time.monotonic() - armed_at >= 0.9 and not fleet.states()["d1"].armed


# -- PX4 style over UDP -----------------------------------------------------------------
def test_px4_takeoff_offboard_loss_and_landing(bridge):
    fleet, gcs = bridge("px4")
    hb = gcs.recv("HEARTBEAT")
    assert hb.autopilot == m.MAV_AUTOPILOT_PX4 and hb.custom_mode == px4_custom_mode(3)
    assert "EKF_STATUS_REPORT" not in gcs.conn.messages
    gcs.wait_healthy()
    assert gcs.set_mode(6) == TEMP_REJECTED  # OFFBOARD without a setpoint stream
    assert gcs.command(m.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == TEMP_REJECTED  # disarmed
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert gcs.command(m.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == ACCEPTED
    gcs.recv("HEARTBEAT", until=lambda h: h.custom_mode == PX4_TAKEOFF)
    gcs.recv("HEARTBEAT", 5.0, lambda h: h.custom_mode == PX4_LOITER)  # takeoff done: hold
    pos = gcs.recv("LOCAL_POSITION_NED")
    assert pos.z == pytest.approx(-fleet.site.flight.takeoff_altitude_m, abs=0.15)
    target = (1.0, -1.0, -3.0)
    gcs.stream(0.3, TYPE_MASK_POSITION, target)
    assert gcs.set_mode(6) == ACCEPTED
    assert gcs.recv("HEARTBEAT", until=lambda h: h.custom_mode == PX4_OFFBOARD)
    gcs.fly_to(target)
    stopped_at = time.monotonic()
    gcs.recv("HEARTBEAT", 3.0, lambda h: h.custom_mode == PX4_LOITER)  # stream lost: hold
    assert time.monotonic() - stopped_at >= 0.9
    assert gcs.set_mode(6) == TEMP_REJECTED  # the stream is stale
    assert gcs.command(m.MAV_CMD_NAV_LAND) == ACCEPTED
    gcs.recv("HEARTBEAT", until=lambda h: h.custom_mode == PX4_LAND)
    gcs.recv("HEARTBEAT", 6.0, lambda h: not h.base_mode & ARMED)
    assert fleet.stats()["d1"].breaches == 0


def test_px4_offboard_takes_off_from_the_ground(bridge):
    fleet, gcs = bridge("px4", health_delay_s=0.6)
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMP_REJECTED  # as PX4 does
    gcs.wait_healthy()
    assert gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    gcs.stream(0.2, TYPE_MASK_POSITION, (0.0, 0.0, -3.0))
    gcs.mav.set_mode_send(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD)  # the message
    ack = gcs.recv("COMMAND_ACK", 3.0)
    assert (ack.command, ack.result) == (m.MAV_CMD_DO_SET_MODE, ACCEPTED)
    gcs.fly_to((0.0, 0.0, -3.0))
    assert not fleet.states()["d1"].landed



def test_serving_in_the_calling_thread_stops_cleanly(tmp_path):
    site = load_site(site_file(tmp_path))
    fleet = Fleet(site, base_port=0)
    server = threading.Thread(target=fleet.serve_forever)
    server.start()
    gcs = GroundStation(f"tcp:127.0.0.1:{fleet.ports['d1']}")
    try:
        assert gcs.recv("HEARTBEAT").type == m.MAV_TYPE_QUADROTOR
        with pytest.raises(RuntimeError, match="already running"):
            fleet.start()
    finally:
        gcs.close()
        fleet.stop()
        server.join(timeout=5.0)
    assert not server.is_alive()


def test_a_port_in_use_is_a_clear_error(tmp_path):
    site = load_site(site_file(tmp_path))
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        with pytest.raises(OSError, match=f"drone 'd1': cannot open its ardupilot MAVLink "
                                          f"port 127.0.0.1:{port}"):
            Fleet(site, base_port=port)
