"""Simulated autopilots: each drone's :class:`~sim_bridge.vehicle.Vehicle` behind a real
MAVLink 2 endpoint, so a flight stack (or any ground tool: MAVSDK, MAVProxy, pymavlink)
talks to it exactly as it would to ArduCopter SITL or PX4 SITL.

Two styles, following what the real SITLs do:

- ``"ardupilot"``: a TCP server on 5760 + 10 i for drone i (one client at a time, a new
  connection replaces the old one, so a restarted ground station reconnects at once);
  HEARTBEAT autopilot MAV_AUTOPILOT_ARDUPILOTMEGA, ArduCopter custom modes (STABILIZE 0,
  GUIDED 4, LOITER 5, LAND 9; POSHOLD 16 and BRAKE 17 are accepted as LOITER),
  EKF_STATUS_REPORT.  Takeoff (MAV_CMD_NAV_TAKEOFF, param7
  = metres above home) needs GUIDED, armed, on the ground; setpoints are flown in GUIDED
  once airborne and ignored (refused) otherwise.  Refusals answer MAV_RESULT_FAILED, as
  ArduCopter does.
- ``"px4"``: UDP, bound to 14580 + i and sending to 14540 + i on the same host (PX4
  SITL's offboard-API link, ``mavlink start -u 14580 -o 14540``; both bases are
  configurable), answering whoever wrote to it last; autopilot MAV_AUTOPILOT_PX4, custom mode ``main << 16 | sub << 24``
  (POSCTL 3, AUTO 4 with TAKEOFF 2 / LOITER 3 / LAND 6, OFFBOARD 6).  OFFBOARD is
  accepted only while setpoints stream (the newest younger than 0.5 s, the gap of a
  2 Hz stream: like PX4, this checks the signal's freshness, so a client may send one
  setpoint and switch at once, as MAVSDK's offboard start does) and is left for
  AUTO.LOITER when they stop for ``setpoint_timeout_s``; takeoff param7 is an altitude
  above mean sea level (NaN: the site's ``takeoff_altitude_m``).  Refusals answer
  MAV_RESULT_TEMPORARILY_REJECTED, as PX4 does.

Both report the autopilot's state estimate, not the truth (LOCAL_POSITION_NED,
GLOBAL_POSITION_INT, GPS_RAW_INT, ATTITUDE, VFR_HUD: :meth:`Vehicle.estimate`, with the
site's ``[flight.estimate]`` lag, bias and noise), and fly setpoints in its frame.
Both: sensors go healthy (GPS 3-D fix, EKF position, pre-arm check) ``health_delay_s``
after start; arming before that is refused.  An armed drone that does not take off
disarms after ``auto_disarm_s``.  Unknown commands get MAV_RESULT_UNSUPPORTED, bad
parameters MAV_RESULT_DENIED; every COMMAND_LONG / COMMAND_INT gets a COMMAND_ACK.
Telemetry rates follow MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE sends one
message, and the legacy REQUEST_DATA_STREAM sets rates per ArduPilot stream group.  As
the real ones do, the ArduPilot style sends nothing but its HEARTBEAT until a client
asks for telemetry (the rates asked for then hold until the endpoint restarts, across
reconnections, as ArduPilot keeps a serial port's rates), while the PX4 style streams
its default set (:data:`DEFAULT_RATES_HZ`) unasked.
Malformed bytes are counted and skipped (the parser resynchronises), messages that are
not simulated (parameters, missions, ground stations' heartbeats) are ignored, and no
input is fatal.

:class:`AutopilotEndpoint` is one drone's endpoint: steppable (:meth:`~AutopilotEndpoint.poll`,
:meth:`~AutopilotEndpoint.tick`) or run in a thread; :class:`Fleet` runs every drone of
a site in one background thread.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, Self

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from .site import Site
from .vehicle import (FlightState, Mode, NavigationEstimate, Setpoint, Vehicle,
                      VehicleError, ned_to_site,
                      ned_velocity_to_site, ned_yaw_to_site, site_to_geodetic, site_to_ned,
                      site_velocity_to_ned, site_yaw_to_ned)

log = logging.getLogger(__name__)

Style = Literal["ardupilot", "px4"]
STYLES: tuple[Style, ...] = ("ardupilot", "px4")

ARDUPILOT_TCP_BASE = 5760  # ArduPilot SITL instance N listens on 5760 + 10 N
ARDUPILOT_PORT_STEP = 10
PX4_REMOTE_BASE = 14540  # PX4 SITL instance N sends its offboard link to 14540 + N ...
PX4_LOCAL_BASE = 14580   # ... from its own port 14580 + N
COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1

# ArduCopter's flight-mode numbers as reported; a takeoff runs inside GUIDED.
ARDUCOPTER_MODES = {Mode.STANDBY: 0, Mode.GUIDED: 4, Mode.HOLD: 5, Mode.LAND: 9,
                    Mode.TAKEOFF: 4}
# ArduCopter modes a client may request: BRAKE (17, what MAVSDK's offboard stop asks
# for) and POSHOLD (16) stop and hold like LOITER, with no pilot to move the sticks.
ARDUCOPTER_REQUESTS = {0: Mode.STANDBY, 4: Mode.GUIDED, 5: Mode.HOLD, 9: Mode.LAND,
                       16: Mode.HOLD, 17: Mode.HOLD}
PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 3, 4, 6
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_LAND = 2, 3, 6
PX4_MODES = {Mode.STANDBY: (PX4_MAIN_POSCTL, 0), Mode.GUIDED: (PX4_MAIN_OFFBOARD, 0),
             Mode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_LOITER),
             Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
             Mode.LAND: (PX4_MAIN_AUTO, PX4_SUB_LAND)}

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (set = ignore the field).
MASK_POSITION = 0b111
MASK_VELOCITY = 0b111 << 3
MASK_ACCELERATION = 0b111 << 6
MASK_FORCE = 1 << 9
MASK_YAW = 1 << 10
MASK_YAW_RATE = 1 << 11
MASK_KNOWN = (1 << 12) - 1
TYPE_MASK_POSITION = 3576      # 0x0DF8: position only
TYPE_MASK_POSITION_YAW = 2552  # 0x09F8: position and yaw
TYPE_MASK_VELOCITY = 3527      # 0x0DC7: velocity only
TYPE_MASK_VELOCITY_YAW_RATE = 1479  # 0x05C7: velocity and yaw rate

# PX4 accepts OFFBOARD only with a live setpoint stream of at least 2 Hz: the newest
# setpoint no older than one period of such a stream.
OFFBOARD_MAX_AGE_S = 1.0 / 2.0

DEFAULT_RATES_HZ = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,  # ArduPilot style only
}
# REQUEST_DATA_STREAM groups, as ArduPilot files these messages.
DATA_STREAM_GROUPS = {
    mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT,
        mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
        mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    mavlink2.MAV_DATA_STREAM_POSITION: (
        mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    mavlink2.MAV_DATA_STREAM_EXTRA1: (mavlink2.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink2.MAV_DATA_STREAM_EXTRA2: (mavlink2.MAVLINK_MSG_ID_VFR_HUD,),
    mavlink2.MAV_DATA_STREAM_EXTRA3: (mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT,),
}

SENSORS = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
           | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink2.MAV_SYS_STATUS_AHRS
           | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink2.MAV_SYS_STATUS_PREARM_CHECK)
# What stays unhealthy until the simulated GPS has a fix and the EKF a position.
SENSORS_NEEDING_FIX = (mavlink2.MAV_SYS_STATUS_SENSOR_GPS
                       | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                       | mavlink2.MAV_SYS_STATUS_AHRS | mavlink2.MAV_SYS_STATUS_PREARM_CHECK)
EKF_FLAGS_HEALTHY = (mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_HORIZ
                     | mavlink2.EKF_VELOCITY_VERT | mavlink2.EKF_POS_HORIZ_REL
                     | mavlink2.EKF_POS_HORIZ_ABS | mavlink2.EKF_POS_VERT_ABS
                     | mavlink2.EKF_PRED_POS_HORIZ_REL | mavlink2.EKF_PRED_POS_HORIZ_ABS)
EKF_FLAGS_STARTING = (mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_VERT
                      | mavlink2.EKF_POS_VERT_ABS | mavlink2.EKF_CONST_POS_MODE)
CAPABILITIES = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
# Reported firmware versions (major, minor, patch): recent releases of each autopilot.
FIRMWARE_VERSIONS = {"ardupilot": (4, 5, 7), "px4": (1, 15, 4)}
BATTERY_VOLTAGE_MV = 16_200  # a full 4S pack; the simulation does not drain it
HOVER_THROTTLE_PERCENT = 50
GPS_SATELLITES = 12
MAX_TICK_STEP_S = 1.0  # a stalled loop catches up at most this much physics at once
REFUSAL_LOG_INTERVAL_S = 1.0
#: Setpoints beyond this rate (after a burst of SETPOINT_BURST, which a network that
#: bunches packets may deliver at once) are refused: a client looping out of control or
#: flooding the link, not a controller (the drone agent streams 20 Hz; ArduPilot's
#: GUIDED is fed at up to 50 Hz).
MAX_SETPOINT_RATE_HZ = 100.0
SETPOINT_BURST = 20
TCP_MAX_PENDING_BYTES = 1 << 20  # a client that stops reading loses telemetry beyond this


class SetpointRefused(ValueError):
    """A SET_POSITION_TARGET_LOCAL_NED the simulated autopilot will not fly."""


# -- pure MAVLink conventions -----------------------------------------------------------
def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def custom_mode_of(style: Style, mode: Mode) -> int:
    """The HEARTBEAT custom_mode an autopilot of ``style`` reports for ``mode``."""
    if style == "ardupilot":
        return ARDUCOPTER_MODES[mode]
    return px4_custom_mode(*PX4_MODES[mode])


def mode_from_custom(style: Style, custom_mode: int) -> Mode | None:
    """The mode a custom_mode requests (None: one this simulation does not fly).  PX4's
    sub mode matters only under AUTO."""
    if style == "ardupilot":
        return ARDUCOPTER_REQUESTS.get(custom_mode)
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for mode, (m, s) in PX4_MODES.items():
        if m == main and (main != PX4_MAIN_AUTO or s == sub):
            return mode
    return None


def setpoint_from_local_ned(frame: int, type_mask: int, position: Sequence[float],
                            velocity: Sequence[float], yaw_rad: float, yaw_rate_rad_s: float,
                            home: tuple[float, float]) -> Setpoint:
    """Decode a SET_POSITION_TARGET_LOCAL_NED into a site-frame :class:`Setpoint`.

    Supported: MAV_FRAME_LOCAL_NED; position and/or velocity (each group used whole or
    ignored whole); a yaw or a yaw rate (a yaw wins when both are used, as in PX4).
    Raises :class:`SetpointRefused` naming the reason for anything else, including NaN
    in a used field and acceleration or force setpoints.
    """
    if frame != mavlink2.MAV_FRAME_LOCAL_NED:
        raise SetpointRefused(f"coordinate frame {frame} unsupported (only "
                              f"MAV_FRAME_LOCAL_NED = {mavlink2.MAV_FRAME_LOCAL_NED})")
    if type_mask & ~MASK_KNOWN:
        raise SetpointRefused(f"type_mask {type_mask:#06x} has bits above 11 (takeoff, land, "
                              "loiter or idle setpoints), unsupported")

    def used(bits: int, name: str) -> bool:
        ignored = type_mask & bits
        if ignored not in (0, bits):
            raise SetpointRefused(f"type_mask {type_mask:#06x} ignores only part of the "
                                  f"{name}; use all three axes or none")
        return ignored == 0

    use_position = used(MASK_POSITION, "position")
    use_velocity = used(MASK_VELOCITY, "velocity")
    if used(MASK_ACCELERATION, "acceleration") or type_mask & MASK_FORCE:
        raise SetpointRefused("acceleration and force setpoints are unsupported")
    if not (use_position or use_velocity):
        raise SetpointRefused(f"type_mask {type_mask:#06x} uses neither position nor velocity")
    use_yaw = not type_mask & MASK_YAW
    use_yaw_rate = not type_mask & MASK_YAW_RATE and not use_yaw
    values = ((list(position) if use_position else []) + (list(velocity) if use_velocity else [])
              + ([yaw_rad] if use_yaw else []) + ([yaw_rate_rad_s] if use_yaw_rate else []))
    if not all(math.isfinite(v) for v in values):
        raise SetpointRefused("NaN or infinite value in a used field")
    return Setpoint(
        position=ned_to_site(tuple(position), home) if use_position else None,
        velocity=ned_velocity_to_site(tuple(velocity)) if use_velocity else None,
        yaw_deg=ned_yaw_to_site(math.degrees(yaw_rad)) if use_yaw else None,
        yaw_rate_deg_s=-math.degrees(yaw_rate_rad_s) if use_yaw_rate else None)


def _as_int(value: float) -> int | None:
    """A command parameter that must be an integer, or None if it is not one."""
    if not math.isfinite(value) or value != int(value):
        return None
    return int(value)


# -- transport --------------------------------------------------------------------------
class _TcpServerLink:
    """ArduPilot SITL's serial-over-TCP port: one client at a time; a new connection
    replaces the old one."""

    def __init__(self, host: str, port: int):
        self._server = socket.create_server((host, port))
        self._server.setblocking(False)
        self._client: socket.socket | None = None
        self._pending = bytearray()
        self.connections = 0  # bumped per accepted client, so the endpoint resets its parser

    @property
    def port(self) -> int:
        return self._server.getsockname()[1]

    def sockets(self) -> list[socket.socket]:
        return [self._server] + ([self._client] if self._client is not None else [])

    def receive(self) -> list[bytes]:
        self._accept()
        chunks = []
        while self._client is not None:
            try:
                data = self._client.recv(65536)
            except BlockingIOError:
                break
            except OSError as exc:
                self._drop(f"error {exc}")
                break
            if not data:
                self._drop("closed by the client")
                break
            chunks.append(data)
        return chunks

    def write(self, data: bytes) -> None:
        if self._client is None or len(self._pending) + len(data) > TCP_MAX_PENDING_BYTES:
            return
        self._pending += data

    def flush(self) -> None:
        if self._client is None or not self._pending:
            return
        try:
            sent = self._client.send(self._pending)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(f"error {exc}")
            return
        del self._pending[:sent]

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        self._server.close()

    def _accept(self) -> None:
        while True:
            try:
                conn, addr = self._server.accept()
            except BlockingIOError:
                return
            if self._client is not None:
                log.info("tcp %d: new client %s replaces the old one", self.port, addr)
                self._client.close()
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._client = conn
            self._pending.clear()
            self.connections += 1

    def _drop(self, why: str) -> None:
        log.info("tcp %d: client gone (%s); waiting for the next", self.port, why)
        if self._client is not None:
            self._client.close()
        self._client = None
        self._pending.clear()


class _UdpLink:
    """PX4 SITL's offboard link: bound to a local port, sending to a remote port, and
    answering whoever last wrote to it."""

    def __init__(self, host: str, local_port: int, remote_port: int):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, local_port))
        self._sock.setblocking(False)
        self._peer = (host, remote_port)
        self.connections = 0  # datagrams hold whole packets: the parser never needs a reset

    @property
    def port(self) -> int:
        return self._sock.getsockname()[1]

    @property
    def peer(self) -> tuple[str, int]:
        return self._peer

    def sockets(self) -> list[socket.socket]:
        return [self._sock]

    def receive(self) -> list[bytes]:
        chunks = []
        while True:
            try:
                data, addr = self._sock.recvfrom(65536)
            except BlockingIOError:
                break
            except ConnectionRefusedError:
                continue  # an earlier send found nobody listening; PX4 keeps sending too
            if addr != self._peer:
                log.info("udp %d: now answering %s:%d", self.port, *addr)
                self._peer = addr
            chunks.append(data)
        return chunks

    def write(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._peer)
        except (BlockingIOError, ConnectionRefusedError):
            pass  # nobody listening yet, or the socket buffer is full: telemetry is lossy

    def flush(self) -> None:
        """Datagrams go out as they are written."""

    def close(self) -> None:
        self._sock.close()


# -- the endpoint -----------------------------------------------------------------------
@dataclass(frozen=True)
class EndpointStats:
    """What an endpoint refused or had to correct, for logs and tests."""

    breaches: int           # geofence breaches of the vehicle (must stay 0)
    clamped: int            # setpoints and takeoffs moved inside the geofence
    refused_setpoints: int  # SET_POSITION_TARGET_LOCAL_NED not flown
    rejected_commands: int  # commands answered with anything but MAV_RESULT_ACCEPTED
    bad_messages: int       # stray bytes and frames failing their checks, or messages
    #                         whose handling failed
    unsigned_refused: int = 0  # with signing on: messages without a valid signature


class _Served:
    """Serving one or more endpoints with a :class:`_Runner`: :meth:`start` a background
    thread or :meth:`serve_forever` in the calling one, :meth:`stop` from another (which
    also closes the sockets).  Subclasses say what to serve, how fast, under what name
    (:meth:`_serving`), and how to :meth:`close`."""

    _runner: "_Runner | None" = None

    def _serving(self) -> tuple[list, float, str]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def _new_runner(self) -> "_Runner":
        endpoints, physics_hz, name = self._serving()
        if self._runner is not None:
            raise RuntimeError(f"{name} is already running")
        self._runner = _Runner(endpoints, physics_hz, name)
        return self._runner

    def start(self) -> Self:
        """Serve in a background thread (physics at the site's physics_hz)."""
        self._new_runner().start()
        return self

    def serve_forever(self) -> None:
        """Serve in the calling thread until :meth:`stop` is called from another."""
        self._new_runner().run()

    def stop(self) -> None:
        """Stop serving (if running) and close the sockets."""
        if self._runner is not None:
            self._runner.stop()
            self._runner = None
        self.close()


class AutopilotEndpoint(_Served):
    """One drone's simulated autopilot on a real socket.

    ``port`` is the port ground tools use: the TCP port they connect to (ArduPilot
    style, default 5760; 0 lets the system choose, see :attr:`port`) or the UDP port
    they listen on (PX4 style, default 14540), in which case the endpoint binds
    ``bind_port`` (default 14580; 0 lets the system choose).  The sockets open here.

    Steppable: :meth:`poll` handles what has arrived, :meth:`tick` advances the vehicle
    to ``now`` and sends the telemetry due; or :meth:`start` a thread that does both at
    the site's ``physics_hz`` (:meth:`serve_forever` in the calling thread), and
    :meth:`stop` it.  :meth:`flight_state` and :meth:`stats` are safe from any thread.
    """

    def __init__(self, drone_id: str, vehicle: Vehicle, style: Style = "ardupilot",
                 port: int | None = None, *, bind_port: int | None = None,
                 host: str = "127.0.0.1", system_id: int = 1,
                 signing_key: bytes | None = None):
        if style not in STYLES:
            raise ValueError(f"unknown autopilot style '{style}' (known: {', '.join(STYLES)})")
        if not 1 <= system_id <= 255:
            raise ValueError(f"system_id must be in 1..255, got {system_id}")
        if style == "ardupilot" and bind_port is not None:
            raise ValueError("bind_port is for the PX4 style (ArduPilot style listens on port)")
        self.drone_id = drone_id
        self.vehicle = vehicle
        self.style: Style = style
        self.system_id = system_id
        vehicle.exit_guided_on_setpoint_loss = style == "px4"
        local = port if style == "ardupilot" else bind_port
        if local is None:
            local = ARDUPILOT_TCP_BASE if style == "ardupilot" else PX4_LOCAL_BASE
        try:
            if style == "ardupilot":
                self._link: _TcpServerLink | _UdpLink = _TcpServerLink(host, local)
            else:
                self._link = _UdpLink(host, local, PX4_REMOTE_BASE if port is None else port)
        except OSError as exc:
            raise OSError(exc.errno, f"drone '{drone_id}': cannot open its {style} MAVLink "
                                     f"port {host}:{local}: {exc.strerror}") from exc
        self._mav = mavlink2.MAVLink(self._link, srcSystem=system_id, srcComponent=COMPONENT_ID)
        # one signing state for what is sent and received, across reconnections (stream
        # timestamps included: a replayed message stays refused)
        self._signing = self._mav.signing
        self._signing.allow_unsigned_callback = self._unsigned_allowed
        if signing_key is not None:
            self._require_signing(bytes(signing_key), None)
        self._unsigned_refused = 0
        self._parser = self._new_parser()
        self._connections = 0
        self._lock = threading.RLock()
        self._runner: _Runner | None = None
        self._boot: float | None = None
        self._now = 0.0
        self._last_tick: float | None = None
        self._last_setpoint = -math.inf
        self._setpoint_budget, self._budget_time = float(SETPOINT_BURST), 0.0
        self._refused = self._rejected = self._bad = 0
        self._last_refusal_log = -math.inf
        self._after_ack: list = []
        self._refusal = (mavlink2.MAV_RESULT_FAILED if style == "ardupilot"
                         else mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
        self._builders: dict[int, Callable[[], object | None]] = {
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink2.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mavlink2.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target,
            mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        if style == "ardupilot":
            self._builders[mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT] = self._ekf_status_report
        self._intervals: dict[int, float | None] = {
            i: self._default_interval(i) for i in self._builders}
        self._due: dict[int, float] = {}
        self._handlers = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "SETUP_SIGNING": self._on_setup_signing,
        }
        self._commands: dict[int, Callable[..., int]] = {
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink2.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink2.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink2.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink2.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink2.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
        }

    # -- public ---------------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The port ground tools use (TCP to connect to, or UDP to listen on)."""
        return self._link.port if isinstance(self._link, _TcpServerLink) else self._link.peer[1]

    @property
    def bind_port(self) -> int:
        """The local port the endpoint's socket is bound to."""
        return self._link.port

    @property
    def healthy(self) -> bool:
        """Whether the simulated start-up (GPS fix, EKF, pre-arm checks) is over."""
        return self._boot is not None and \
            self._now - self._boot >= self.vehicle.flight.health_delay_s

    def flight_state(self) -> FlightState:
        """The vehicle's current true flight state (thread-safe snapshot)."""
        with self._lock:
            return self.vehicle.state()

    def estimate(self) -> NavigationEstimate:
        """What the autopilot reports of its flight now (thread-safe snapshot)."""
        with self._lock:
            return self.vehicle.estimate()

    def stats(self) -> EndpointStats:
        """Counters of breaches, clamps and refusals (thread-safe)."""
        with self._lock:
            return EndpointStats(self.vehicle.breaches, self.vehicle.clamped, self._refused,
                                 self._rejected, self._bad, self._unsigned_refused)

    def sockets(self) -> list[socket.socket]:
        """The sockets to wait on for inbound data."""
        return self._link.sockets()

    def poll(self, now: float) -> None:
        """Handle every inbound message that has arrived (``now``: monotonic seconds)."""
        with self._lock:
            self._clock(now)
            for chunk in self._link.receive():
                if self._link.connections != self._connections:
                    self._connections = self._link.connections
                    self._parser = self._new_parser()
                for msg in self._parse(chunk):
                    self._handle(msg)
            self._link.flush()

    def tick(self, now: float) -> None:
        """Advance the vehicle to ``now`` (monotonic seconds) and send due telemetry."""
        with self._lock:
            self._clock(now)
            dt = 0.0 if self._last_tick is None else now - self._last_tick
            self._last_tick = now
            if dt > MAX_TICK_STEP_S:
                log.warning("%s: loop stalled %.1f s; catching up %.1f s of flight",
                            self.drone_id, dt, MAX_TICK_STEP_S)
                dt = MAX_TICK_STEP_S
            self.vehicle.step(max(dt, 0.0))
            for msg_id, interval in self._intervals.items():
                if interval is None:
                    continue
                due = self._due.get(msg_id, now)
                if now < due:
                    continue
                self._due[msg_id] = due + interval if due + interval > now else now + interval
                msg = self._builders[msg_id]()
                if msg is not None:
                    self._mav.send(msg)
            self._link.flush()

    def _serving(self) -> tuple[list["AutopilotEndpoint"], float, str]:
        return [self], self.vehicle.flight.physics_hz, f"autopilot-{self.drone_id}"

    def close(self) -> None:
        """Close the sockets."""
        with self._lock:
            self._link.close()

    # -- inbound --------------------------------------------------------------------------
    def _clock(self, now: float) -> None:
        if self._boot is None:
            self._boot = now
        self._now = now

    def _new_parser(self) -> mavlink2.MAVLink:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True  # bad bytes become BAD_DATA messages, not exceptions
        parser.signing = self._signing
        return parser

    # -- MAVLink 2 signing (ArduPilot's way) ------------------------------------------------
    def _require_signing(self, key: bytes, timestamp: int | None) -> None:
        """From now on sign what is sent and take only messages signed with ``key``
        (an all-zero key turns signing off, as ArduPilot's SETUP_SIGNING does)."""
        if not any(key):
            self._signing.secret_key, self._signing.sign_outgoing = None, False
            log.warning("%s: MAVLink signing turned off", self.drone_id)
            return
        self._signing.secret_key, self._signing.sign_outgoing = key, True
        epoch_2015 = 1420070400
        now = int((time.time() - epoch_2015) * 1e5)  # signing time: 10 us since 2015
        self._signing.timestamp = max(self._signing.timestamp, now, timestamp or 0)

    def _unsigned_allowed(self, mav, msg_id: int) -> bool:
        """With signing on, ArduPilot takes unsigned RADIO_STATUS only (a radio's own
        link report); everything else unsigned or wrongly signed is refused, counted."""
        if msg_id == mavlink2.MAVLINK_MSG_ID_RADIO_STATUS:
            return True
        self._unsigned_refused += 1
        if self._now - self._last_refusal_log >= REFUSAL_LOG_INTERVAL_S:
            self._last_refusal_log = self._now
            log.warning("%s: refused a message without a valid signature (%d so far)",
                        self.drone_id, self._unsigned_refused)
        return False

    def _on_setup_signing(self, msg) -> None:
        if self._addressed_here(msg):
            self._require_signing(bytes(msg.secret_key), msg.initial_timestamp)
            log.info("%s: MAVLink signing key set by SETUP_SIGNING", self.drone_id)

    def _parse(self, chunk: bytes) -> list:
        """The messages decoded from ``chunk``.  Where a candidate frame fails its checks
        the scan resumes at its second byte, as autopilots resynchronise: pymavlink alone
        would drop the whole length the bad frame claimed, good frames after it included."""
        good, data = [], chunk
        while True:
            try:
                msg = self._parser.parse_char(data)
            except Exception as exc:  # a parser confused by garbage must not stop us
                self._bad += 1
                log.warning("%s: undecodable MAVLink (%s); resynchronising", self.drone_id, exc)
                self._parser = self._new_parser()
                return good
            data = b""
            if msg is None:
                return good
            if msg.get_type() != "BAD_DATA":
                good.append(msg)
                continue
            if "signature" in str(getattr(msg, "reason", "")):
                continue  # a whole frame, refused and counted (_unsigned_allowed)
            self._bad += 1
            if len(msg.data) > 1:
                # buf[buf_index:] is what the parser has not consumed yet (pymavlink's
                # own bookkeeping, stable across its releases)
                data = bytes(msg.data[1:]) + bytes(self._parser.buf[self._parser.buf_index:])
                self._parser = self._new_parser()

    def _handle(self, msg) -> None:
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return  # heartbeats of ground stations, parameters, missions: not simulated
        try:
            handler(msg)
        except Exception:  # one bad message must not stop the endpoint
            self._bad += 1
            log.exception("%s: failed to handle %s", self.drone_id, msg.get_type())

    def _addressed_here(self, msg, component: bool = True) -> bool:
        if msg.target_system not in (0, self.system_id):
            return False
        return not component or msg.target_component in (0, COMPONENT_ID)

    def _on_command_long(self, msg) -> None:
        if self._addressed_here(msg):
            self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                             msg.param5, msg.param6, msg.param7))

    def _on_command_int(self, msg) -> None:
        if self._addressed_here(msg):
            self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                             float(msg.x), float(msg.y), msg.z))

    def _command(self, msg, command: int, params: tuple[float, ...]) -> None:
        self._after_ack = []
        handler = self._commands.get(command)
        if handler is None:
            result = mavlink2.MAV_RESULT_UNSUPPORTED
        else:
            try:
                result = handler(*params)
            except Exception:  # answer, so the sender does not wait for a timeout
                log.exception("%s: command %d failed", self.drone_id, command)
                result = mavlink2.MAV_RESULT_FAILED
        self._ack(msg, command, result)
        for reply in self._after_ack:
            self._mav.send(reply)

    def _ack(self, msg, command: int, result: int) -> None:
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            self._rejected += 1
            name = mavlink2.enums["MAV_CMD"].get(command)
            log.info("%s: %s answered %s", self.drone_id, name.name if name else command,
                     mavlink2.enums["MAV_RESULT"][result].name)
        self._mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(),
                                   msg.get_srcComponent())

    def _on_set_mode(self, msg) -> None:
        if not self._addressed_here(msg, component=False):
            return
        if msg.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = self._change_mode(msg.custom_mode)
        else:
            result = mavlink2.MAV_RESULT_DENIED
        # ArduPilot acknowledges SET_MODE under the message's id; PX4 turns it into
        # MAV_CMD_DO_SET_MODE and acknowledges that.
        command = (mavlink2.MAVLINK_MSG_ID_SET_MODE if self.style == "ardupilot"
                   else mavlink2.MAV_CMD_DO_SET_MODE)
        self._ack(msg, command, result)

    def _on_setpoint(self, msg) -> None:
        """A streamed setpoint, refused when it comes too fast, cannot be flown, or is a
        position outside the geofence (as ArduCopter's fence refuses GUIDED destinations
        beyond it: the drone keeps its previous target rather than fly to the edge)."""
        if not self._addressed_here(msg, component=False):
            return
        if not self._within_setpoint_rate():
            self._refuse_setpoint(f"setpoints faster than {MAX_SETPOINT_RATE_HZ:g} Hz")
            return
        try:
            setpoint = setpoint_from_local_ned(
                msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz), msg.yaw, msg.yaw_rate, self.vehicle.home)
        except SetpointRefused as exc:
            self._refuse_setpoint(str(exc))
            return
        v = self.vehicle
        if setpoint.position is not None and v.fence.outside(setpoint.position):
            self._refuse_setpoint(f"position {np.round(setpoint.position, 2).tolist()} is "
                                  "outside the geofence")
            return
        if self.style == "ardupilot":
            if v.mode not in (Mode.GUIDED, Mode.TAKEOFF):
                self._refuse_setpoint("ArduCopter flies setpoints in GUIDED only")
                return
            if v.landed:
                self._refuse_setpoint("ArduCopter flies setpoints only after a takeoff")
                return
        self._last_setpoint = self._now
        v.set_setpoint(setpoint)

    def _within_setpoint_rate(self) -> bool:
        """A token bucket: MAX_SETPOINT_RATE_HZ on average, SETPOINT_BURST at once."""
        self._setpoint_budget = min(float(SETPOINT_BURST), self._setpoint_budget
                                    + (self._now - self._budget_time) * MAX_SETPOINT_RATE_HZ)
        self._budget_time = self._now
        if self._setpoint_budget < 1.0:
            return False
        self._setpoint_budget -= 1.0
        return True

    def _refuse_setpoint(self, reason: str) -> None:
        self._refused += 1
        if self._now - self._last_refusal_log >= REFUSAL_LOG_INTERVAL_S:
            self._last_refusal_log = self._now
            log.warning("%s: setpoint refused: %s (%d refused so far)", self.drone_id, reason,
                        self._refused)

    def _on_request_data_stream(self, msg) -> None:
        if not self._addressed_here(msg):
            return
        groups = (DATA_STREAM_GROUPS.values() if msg.req_stream_id == mavlink2.MAV_DATA_STREAM_ALL
                  else [DATA_STREAM_GROUPS.get(msg.req_stream_id, ())])
        on = msg.start_stop != 0 and msg.req_message_rate > 0
        for group in groups:
            for msg_id in group:
                if msg_id in self._builders:
                    self._intervals[msg_id] = 1.0 / msg.req_message_rate if on else None
                    self._due[msg_id] = self._now

    # -- commands (each returns a MAV_RESULT) ---------------------------------------------
    def _cmd_arm_disarm(self, arm: float, *_) -> int:
        if arm == 1:
            return self._arm()
        if arm == 0:
            return self._disarm()
        return mavlink2.MAV_RESULT_DENIED

    def _arm(self) -> int:
        v = self.vehicle
        if v.armed:
            return mavlink2.MAV_RESULT_ACCEPTED
        if not self.healthy:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL,
                             "PreArm: waiting for GPS 3D fix and EKF position")
            return self._refusal
        if self.style == "ardupilot" and v.mode is Mode.LAND:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
            return self._refusal
        v.arm()
        log.info("%s: armed", self.drone_id)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _disarm(self) -> int:
        v = self.vehicle
        if not v.armed:
            return mavlink2.MAV_RESULT_ACCEPTED
        try:
            v.disarm()
        except VehicleError as exc:  # flying: even a forced disarm would drop it
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, f"Disarm refused: {exc}")
            return self._refusal
        log.info("%s: disarmed", self.drone_id)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, *params: float) -> int:
        v, altitude = self.vehicle, params[6]
        if self.style == "ardupilot":
            if not math.isfinite(altitude) or altitude <= 0:
                return mavlink2.MAV_RESULT_DENIED
            if v.mode is not Mode.GUIDED or not v.armed or not v.landed:
                self._statustext(mavlink2.MAV_SEVERITY_WARNING,
                                 "Takeoff needs GUIDED, armed and on the ground")
                return self._refusal
            v.takeoff(altitude, then=Mode.GUIDED)
            return mavlink2.MAV_RESULT_ACCEPTED
        return self._px4_takeoff(altitude)

    def _px4_takeoff(self, altitude_amsl: float) -> int:
        v = self.vehicle
        altitude = (v.flight.takeoff_altitude_m if not math.isfinite(altitude_amsl)
                    else altitude_amsl - v.flight.origin.alt_m)
        if altitude <= 0:
            return mavlink2.MAV_RESULT_DENIED
        if not self.healthy or not v.armed:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Takeoff denied: arm first")
            return self._refusal
        v.takeoff(altitude, then=Mode.HOLD)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _cmd_land(self, *_) -> int:
        self.vehicle.land()
        return mavlink2.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, base_mode: float, custom: float, sub: float, *_) -> int:
        base, main, sub_mode = _as_int(base_mode), _as_int(custom), _as_int(sub)
        if base is None or main is None or not base & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink2.MAV_RESULT_DENIED
        if self.style == "ardupilot":
            return self._change_mode(main)
        return self._change_mode(px4_custom_mode(main, sub_mode or 0))

    def _change_mode(self, custom_mode: int) -> int:
        v = self.vehicle
        mode = mode_from_custom(self.style, custom_mode)
        if mode is None:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, f"Unsupported mode {custom_mode}")
            return mavlink2.MAV_RESULT_DENIED
        if custom_mode_of(self.style, mode) == custom_mode_of(self.style, v.mode):
            return mavlink2.MAV_RESULT_ACCEPTED
        if mode in (Mode.GUIDED, Mode.HOLD, Mode.TAKEOFF) and not self.healthy:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Mode change failed: no position")
            return self._refusal
        if mode is Mode.STANDBY and not v.landed:
            return self._refusal
        if self.style == "px4" and mode is Mode.GUIDED and not self._offboard_signal():
            self._statustext(mavlink2.MAV_SEVERITY_WARNING,
                             "Switching to Offboard rejected: no setpoint stream")
            return self._refusal
        if mode is Mode.TAKEOFF:
            return self._px4_takeoff(math.nan)
        v.set_mode(mode)
        log.info("%s: mode %s", self.drone_id, mode.name)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _offboard_signal(self) -> bool:
        return self._now - self._last_setpoint <= OFFBOARD_MAX_AGE_S

    def _cmd_set_message_interval(self, message_id: float, interval_us: float, *_) -> int:
        msg_id = _as_int(message_id)
        if msg_id not in self._builders or not math.isfinite(interval_us):
            return mavlink2.MAV_RESULT_DENIED
        if interval_us == -1:
            self._intervals[msg_id] = None
        elif interval_us == 0:
            self._intervals[msg_id] = self._default_interval(msg_id)
        elif interval_us > 0:
            self._intervals[msg_id] = interval_us / 1e6
        else:
            return mavlink2.MAV_RESULT_DENIED
        self._due[msg_id] = self._now
        return mavlink2.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, message_id: float, *_) -> int:
        return self._reply_with(_as_int(message_id))

    def _cmd_request_capabilities(self, request: float, *_) -> int:
        if request != 1:
            return mavlink2.MAV_RESULT_DENIED
        return self._reply_with(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _cmd_get_home_position(self, *_) -> int:
        return self._reply_with(mavlink2.MAVLINK_MSG_ID_HOME_POSITION)

    def _reply_with(self, msg_id: int | None) -> int:
        """Queue one message to follow the COMMAND_ACK (refused while not available,
        e.g. the home position before the GPS fix)."""
        builder = self._builders.get(msg_id)
        if builder is None:
            return mavlink2.MAV_RESULT_DENIED
        msg = builder()
        if msg is None:
            return self._refusal
        self._after_ack.append(msg)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _statustext(self, severity: int, text: str) -> None:
        self._mav.statustext_send(severity, text.encode("ascii", "replace")[:50])

    def _default_interval(self, msg_id: int) -> float | None:
        """What streams unasked: ArduPilot on a telemetry port sends only its heartbeat
        until a ground station asks (its SRn_ stream rates are 0 on SITL's TCP port),
        PX4 streams its link's default set."""
        if self.style == "ardupilot" and msg_id != mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            return None
        rate = DEFAULT_RATES_HZ.get(msg_id)
        return None if rate is None else 1.0 / rate

    # -- telemetry (each builder returns a message, or None when there is nothing) --------
    def _boot_ms(self) -> int:
        return int((self._now - (self._boot or self._now)) * 1000) & 0xFFFFFFFF

    def _geodetic(self, estimate: NavigationEstimate) -> tuple[int, int, int]:
        """The estimate's latitude, longitude (degE7) and altitude above mean sea level
        (mm)."""
        lat, lon, alt = site_to_geodetic(estimate.position, self.vehicle.flight.origin)
        return round(lat * 1e7), round(lon * 1e7), round(alt * 1000)

    def _heartbeat(self):
        v = self.vehicle
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.style == "ardupilot":
            base |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if v.mode in (Mode.GUIDED, Mode.TAKEOFF, Mode.LAND):
                base |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
            autopilot = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
        else:
            base |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
            base |= (mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED if v.mode is Mode.STANDBY
                     else mavlink2.MAV_MODE_FLAG_AUTO_ENABLED)
            autopilot = mavlink2.MAV_AUTOPILOT_PX4
        if v.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink2.MAV_STATE_ACTIVE if v.armed else mavlink2.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, autopilot, base,
                                          custom_mode_of(self.style, v.mode), state)

    def _sys_status(self):
        health = SENSORS if self.healthy else SENSORS & ~SENSORS_NEEDING_FIX
        return self._mav.sys_status_encode(SENSORS, SENSORS, health, 150, BATTERY_VOLTAGE_MV,
                                           -1, 100, 0, 0, 0, 0, 0, 0)

    def _gps_raw_int(self):
        v = self.vehicle
        t_us = self._boot_ms() * 1000
        if not self.healthy:
            return self._mav.gps_raw_int_encode(t_us, mavlink2.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                                0xFFFF, 0xFFFF, 0, 0xFFFF, 3)
        estimate = v.estimate()
        lat, lon, alt = self._geodetic(estimate)
        vn, ve, _ = site_velocity_to_ned(estimate.velocity)
        speed = math.hypot(vn, ve)
        course = round(math.degrees(math.atan2(ve, vn)) % 360 * 100) % 36000 \
            if speed > 0.1 else 0xFFFF
        return self._mav.gps_raw_int_encode(t_us, mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt,
                                            70, 110, round(speed * 100), course, GPS_SATELLITES)

    def _global_position_int(self):
        if not self.healthy:
            return None
        estimate = self.vehicle.estimate()
        lat, lon, alt = self._geodetic(estimate)
        vn, ve, vd = site_velocity_to_ned(estimate.velocity)
        heading = round(site_yaw_to_ned(estimate.yaw_deg) % 360 * 100) % 36000
        return self._mav.global_position_int_encode(
            self._boot_ms(), lat, lon, alt, round(estimate.position[2] * 1000),
            round(vn * 100), round(ve * 100), round(vd * 100), heading)

    def _local_position_ned(self):
        if not self.healthy:
            return None
        estimate = self.vehicle.estimate()
        n, e, d = site_to_ned(estimate.position, self.vehicle.home)
        vn, ve, vd = site_velocity_to_ned(estimate.velocity)
        return self._mav.local_position_ned_encode(self._boot_ms(), n, e, d, vn, ve, vd)

    def _attitude(self):
        estimate = self.vehicle.estimate()
        return self._mav.attitude_encode(self._boot_ms(), estimate.roll_rad, estimate.pitch_rad,
                                         math.radians(site_yaw_to_ned(estimate.yaw_deg)), 0.0,
                                         0.0, math.radians(-estimate.yaw_rate_deg_s))

    def _vfr_hud(self):
        v = self.vehicle
        estimate = v.estimate()
        speed = float(math.hypot(*estimate.velocity[:2]))
        throttle = 0 if not v.armed or v.landed else HOVER_THROTTLE_PERCENT
        return self._mav.vfr_hud_encode(speed, speed,
                                        round(site_yaw_to_ned(estimate.yaw_deg)) % 360,
                                        throttle, v.flight.origin.alt_m + estimate.position[2],
                                        estimate.velocity[2])

    def _home_position(self):
        if not self.healthy:
            return None
        v = self.vehicle
        lat, lon, alt = site_to_geodetic((v.home[0], v.home[1], 0.0), v.flight.origin)
        return self._mav.home_position_encode(round(lat * 1e7), round(lon * 1e7),
                                              round(alt * 1000), 0.0, 0.0, 0.0,
                                              [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                              self._boot_ms() * 1000)

    def _extended_sys_state(self):
        v = self.vehicle
        if v.landed:
            state = mavlink2.MAV_LANDED_STATE_ON_GROUND
        elif v.mode is Mode.TAKEOFF:
            state = mavlink2.MAV_LANDED_STATE_TAKEOFF
        elif v.mode is Mode.LAND:
            state = mavlink2.MAV_LANDED_STATE_LANDING
        else:
            state = mavlink2.MAV_LANDED_STATE_IN_AIR
        return self._mav.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, state)

    def _ekf_status_report(self):
        if self.healthy:
            return self._mav.ekf_status_report_encode(EKF_FLAGS_HEALTHY, 0.02, 0.01, 0.01,
                                                      0.02, 0.0)
        return self._mav.ekf_status_report_encode(EKF_FLAGS_STARTING, 0.8, 1.0, 0.3, 0.5, 0.0)

    def _position_target(self):
        """The external setpoint being flown, after clamping, as the autopilot echoes it."""
        target = self.vehicle.target()
        if target is None:
            return None
        mask = MASK_ACCELERATION
        pos = vel = (0.0, 0.0, 0.0)
        if target.position is None:
            mask |= MASK_POSITION
        else:
            pos = site_to_ned(target.position, self.vehicle.home)
        if target.velocity is None:
            mask |= MASK_VELOCITY
        else:
            vel = site_velocity_to_ned(target.velocity)
        yaw = yaw_rate = 0.0
        if target.yaw_deg is None:
            mask |= MASK_YAW
        else:
            yaw = math.radians(site_yaw_to_ned(target.yaw_deg))
        if target.yaw_rate_deg_s is None:
            mask |= MASK_YAW_RATE
        else:
            yaw_rate = math.radians(-target.yaw_rate_deg_s)
        return self._mav.position_target_local_ned_encode(
            self._boot_ms(), mavlink2.MAV_FRAME_LOCAL_NED, mask, *pos, *vel, 0.0, 0.0, 0.0,
            yaw, yaw_rate)

    def _autopilot_version(self):
        major, minor, patch = FIRMWARE_VERSIONS[self.style]
        version = major << 24 | minor << 16 | patch << 8 | mavlink2.FIRMWARE_VERSION_TYPE_OFFICIAL
        return self._mav.autopilot_version_encode(CAPABILITIES, version, 0, 0, 0, [0] * 8,
                                                  [0] * 8, [0] * 8, 0, 0, self.system_id)


# -- running ----------------------------------------------------------------------------
class _Runner:
    """Serves endpoints in one thread: inbound handled as it arrives, physics and
    telemetry at ``physics_hz``; :meth:`run` in the calling thread or :meth:`start` a
    background one, and :meth:`stop` from any other."""

    def __init__(self, endpoints: list[AutopilotEndpoint], physics_hz: float, name: str):
        self._endpoints = endpoints
        self._period = 1.0 / physics_hz
        self._name = name
        self._stop = threading.Event()
        self._done = threading.Event()
        self._serving: threading.Thread | None = None

    def start(self) -> None:
        threading.Thread(target=self.run, name=self._name, daemon=True).start()

    def stop(self) -> None:
        """Ask the loop to end and wait until it has (the sockets may close after)."""
        self._stop.set()
        if self._serving is not None and self._serving is not threading.current_thread():
            self._done.wait()

    def run(self) -> None:
        self._serving = threading.current_thread()
        try:
            self._loop()
        finally:
            self._done.set()

    def _loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            sockets = [s for ep in self._endpoints for s in ep.sockets()]
            select.select(sockets, [], [], max(0.0, next_tick - time.monotonic()))
            now = time.monotonic()
            for ep in self._endpoints:
                self._guarded(ep, ep.poll, now)
            if now >= next_tick:
                for ep in self._endpoints:
                    self._guarded(ep, ep.tick, now)
                next_tick += self._period
                if next_tick < now:  # fell behind: skip the missed ticks, keep the rate
                    next_tick = now + self._period

    @staticmethod
    def _guarded(ep: AutopilotEndpoint, step: Callable[[float], None], now: float) -> None:
        try:
            step(now)
        except Exception:  # keep the other drones flying
            log.exception("%s: endpoint step failed", ep.drone_id)


class Fleet(_Served):
    """Every drone of a site behind its own simulated autopilot, served by one
    background thread (:meth:`start` / :meth:`stop`, or ``with Fleet(site) as fleet``).

    Drone i (in site order) is MAVLink system i + 1.  ArduPilot style: it listens on TCP
    ``base_port + 10 i`` (default base 5760; base 0 lets the system pick each port, see
    :attr:`ports`).  PX4 style: it sends to UDP ``base_port + i`` (default 14540) from
    ``bind_base + i`` (default 14580; 0 lets the system pick).  ``style`` defaults to the
    site's ``[flight] autopilot``; ``seed`` (the run's) draws the estimates' errors.
    """

    def __init__(self, site: Site, *, style: Style | None = None, base_port: int | None = None,
                 bind_base: int | None = None, host: str = "127.0.0.1", seed: int = 0,
                 signing_keys: dict[str, bytes] | None = None):
        style = style or site.flight.autopilot
        if style not in STYLES:
            raise ValueError(f"unknown autopilot style '{style}' (known: {', '.join(STYLES)})")
        if style == "px4" and base_port == 0:
            raise ValueError("PX4 style sends to base_port + i: it needs a real port, not 0")
        if style == "ardupilot" and bind_base is not None:
            raise ValueError("bind_base is for the PX4 style")
        self.site = site
        self.style: Style = style
        self.seed = seed
        self.signing_keys = signing_keys or {}
        self.endpoints: dict[str, AutopilotEndpoint] = {}
        self._runner: _Runner | None = None
        try:
            for i, spec in enumerate(site.drones):
                self.endpoints[spec.id] = self._endpoint(i, spec.id, base_port, bind_base, host)
        except BaseException:
            self.close()
            raise

    def _endpoint(self, i: int, drone_id: str, base_port: int | None, bind_base: int | None,
                  host: str) -> AutopilotEndpoint:
        vehicle = Vehicle.from_site(self.site, drone_id, self.seed)
        key = self.signing_keys.get(drone_id)
        if self.style == "ardupilot":
            base = ARDUPILOT_TCP_BASE if base_port is None else base_port
            port = base + ARDUPILOT_PORT_STEP * i if base else 0
            return AutopilotEndpoint(drone_id, vehicle, "ardupilot", port, host=host,
                                     system_id=i + 1, signing_key=key)
        remote = (PX4_REMOTE_BASE if base_port is None else base_port) + i
        local_base = PX4_LOCAL_BASE if bind_base is None else bind_base
        return AutopilotEndpoint(drone_id, vehicle, "px4", remote,
                                 bind_port=local_base + i if local_base else 0, host=host,
                                 system_id=i + 1, signing_key=key)

    @property
    def ports(self) -> dict[str, int]:
        """Per drone, the port its ground tools use (TCP to connect to / UDP to listen on)."""
        return {d: ep.port for d, ep in self.endpoints.items()}

    def states(self) -> dict[str, FlightState]:
        """Every drone's true flight state (the drone camera's pose: position, yaw_deg)."""
        return {d: ep.flight_state() for d, ep in self.endpoints.items()}

    def estimates(self) -> dict[str, NavigationEstimate]:
        """What every drone's autopilot reports of its flight now."""
        return {d: ep.estimate() for d, ep in self.endpoints.items()}

    def stats(self) -> dict[str, EndpointStats]:
        """Every drone's breach, clamp and refusal counters."""
        return {d: ep.stats() for d, ep in self.endpoints.items()}

    def _serving(self) -> tuple[list[AutopilotEndpoint], float, str]:
        return (list(self.endpoints.values()), self.site.flight.physics_hz,
                f"autopilots-{self.site.name}")

    def close(self) -> None:
        """Close every endpoint's sockets."""
        for ep in self.endpoints.values():
            ep.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
