"""The drone agent's MAVLink client: one link to one autopilot (ArduPilot or PX4).

Transport only: no Zenoh and no MPC here.  The agent opens a :class:`FlightLink` on any
pymavlink connection string (``tcp:127.0.0.1:5760`` for ArduPilot SITL, instance N on
5760 + 10 N; ``udpin:0.0.0.0:14540`` for PX4 SITL's offboard port, instance N on
14540 + N), waits for the vehicle, flies it through blocking calls that check every
COMMAND_ACK, and streams SET_POSITION_TARGET_LOCAL_NED from its controller loop.

Frames: every position here is MAVLink LOCAL_NED (north, east, down in metres, z
negative up) relative to the autopilot's EKF origin, which is home on the ground for a
simulated or freshly booted vehicle; yaw is radians clockwise from north.  Converting to
and from the site frame is :mod:`sim_bridge.vehicle`'s job, not this module's.

Threads: one background thread owns the socket.  It parses everything the vehicle sends
and keeps the latest message of each type, COMMAND_ACKs by command id and the time of the
last autopilot HEARTBEAT; it sends our own HEARTBEAT at 1 Hz (ArduPilot's GCS failsafe and
PX4's data-link check need one), and it reconnects.  Callers' threads only send and wait.

Telemetry: an ArduPilot sends nothing but its heartbeat until asked, so the agent asks
(:meth:`FlightLink.request_message_rates`) as soon as the first heartbeat names the
autopilot, before it waits for the vehicle's health, which it reads from those messages;
a message asked for and not coming is named in what the vehicle still lacks.

Link loss: :attr:`FlightLink.link_ok` turns False when no autopilot heartbeat has arrived
for ``HEARTBEAT_TIMEOUT_S`` (2 s); the caller must then stop streaming setpoints (the
autopilot's own failsafe takes over).  A TCP link is recreated after EOF, a reset, or
``TCP_STALE_S`` without a heartbeat, with a backoff from ``RECONNECT_MIN_S`` doubling to
``RECONNECT_MAX_S``; a UDP link keeps listening.  Heartbeats coming back turn ``link_ok``
True again and re-send the message rates asked for earlier (a restarted autopilot forgets
them).  ``on_link_change(ok)`` reports each transition, or poll ``link_ok`` /
:meth:`FlightLink.wait_heartbeat`.

Flying, per autopilot (:meth:`FlightLink.takeoff`, :meth:`FlightLink.start_offboard`):

- ArduPilot (ArduCopter custom modes: GUIDED 4, LOITER 5, LAND 9, set by
  MAV_CMD_DO_SET_MODE with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED): takeoff is GUIDED,
  arm and MAV_CMD_NAV_TAKEOFF (param7 = altitude above home) in one call, because
  ArduCopter disarms by itself about 10 s after arming without a takeoff.  GUIDED keeps
  the last position target, so setpoints need not stream.
- PX4 (custom mode = main << 16 | sub << 24; OFFBOARD is main 6, AUTO.LOITER 4/3,
  AUTO.LAND 4/6): takeoff is arm and MAV_CMD_NAV_TAKEOFF, which PX4 flies in
  AUTO.TAKEOFF and then holds in AUTO.LOITER, so nothing has to stream while it climbs;
  PX4 reads param7 as an altitude above mean sea level, so it gets home's AMSL altitude
  plus the requested height.  OFFBOARD is accepted only while setpoints stream at more
  than 2 Hz, so :meth:`FlightLink.start_offboard` sends ``OFFBOARD_PRESTREAM_COUNT``
  setpoints over ``OFFBOARD_PRESTREAM_S`` before asking, and PX4 leaves OFFBOARD (its
  failsafe) when they stop.

Every command is a COMMAND_LONG retried up to ``retries`` times (``confirmation``
counting the tries) until its COMMAND_ACK; anything but MAV_RESULT_ACCEPTED raises
:class:`FlightError` naming the command and the result.
"""

from __future__ import annotations

import enum
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any, Self

# pymavlink picks MAVLink 1 or 2 when it loads a dialect; MAVLINK20 asks for 2 (messages
# with ids above 255, and what both autopilots speak).  If mavutil was already imported
# without it, its dialect is reloaded as MAVLink 2.
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

log = logging.getLogger(__name__)

HEARTBEAT_TIMEOUT_S = 2.0  # link_ok is False after this long without an autopilot heartbeat
GCS_HEARTBEAT_PERIOD_S = 1.0
TCP_STALE_S = 5.0  # a TCP link silent this long is recreated (a peer gone without a FIN)
TCP_CONNECT_TIMEOUT_S = 2.0
UDP_CLIENT_TIMEOUT_S = 5  # a udpin link stops replying to a sender silent this long
RECONNECT_MIN_S = 0.1
RECONNECT_MAX_S = 2.0
RECEIVE_POLL_S = 0.05  # the receive thread's select timeout: the link-state resolution
ACK_TIMEOUT_S = 1.0
COMMAND_RETRIES = 3
OFFBOARD_PRESTREAM_COUNT = 10  # PX4 wants setpoints at > 2 Hz before OFFBOARD
OFFBOARD_PRESTREAM_S = 0.5
HEALTHY_TIMEOUT_S = 120.0  # real ArduCopter SITL needs about 40 s to be ready to arm
PX4_POSITION_FRESH_S = 2.0  # PX4 publishes its position messages only while valid

_IGNORE_VELOCITY = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
                    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_IGNORE_ACCEL = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
TYPE_MASK_POSITION_YAW = (_IGNORE_VELOCITY | _IGNORE_ACCEL
                          | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)  # 2552, 0x09F8
TYPE_MASK_POSITION_VELOCITY_YAW = (_IGNORE_ACCEL
                                   | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)  # 2496, 0x09C0

# ArduCopter's custom modes (a few more than we command, so that heartbeats read well).
ARDUCOPTER_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4,
                    "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
# PX4's (main mode, sub mode) pairs.
PX4_MODES = {"MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0),
             "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4),
             "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6), "OFFBOARD": (6, 0)}

# Telemetry rates (Hz) asked for by request_message_rates(): the controller runs at 20 Hz,
# so its state inputs come at least that fast; health and status at a few Hz.
DEFAULT_RATES_HZ = {
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 30.0,
    "GLOBAL_POSITION_INT": 5.0,
    "SYS_STATUS": 2.0,
    "GPS_RAW_INT": 2.0,
    "EXTENDED_SYS_STATE": 2.0,
    "HOME_POSITION": 1.0,
}
ARDUPILOT_EXTRA_RATES_HZ = {"EKF_STATUS_REPORT": 2.0}  # an ardupilotmega message
# The legacy REQUEST_DATA_STREAM group of each message, as ArduPilot files them: the
# fallback for an autopilot (or a router in between) that refuses or drops
# MAV_CMD_SET_MESSAGE_INTERVAL.  A group's rate is the fastest asked of its messages.
DATA_STREAM_OF = {
    "SYS_STATUS": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "GPS_RAW_INT": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "EXTENDED_SYS_STATE": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "LOCAL_POSITION_NED": mavlink.MAV_DATA_STREAM_POSITION,
    "GLOBAL_POSITION_INT": mavlink.MAV_DATA_STREAM_POSITION,
    "ATTITUDE": mavlink.MAV_DATA_STREAM_EXTRA1,
    "EKF_STATUS_REPORT": mavlink.MAV_DATA_STREAM_EXTRA3,
}
STREAM_GRACE_S = 3.0
"""How long after asking a message may take to come before :meth:`FlightLink.
health_missing` names it as asked for and not streaming."""


SIGNING_KEY_SUFFIX = ".signing.key"
"""A drone's MAVLink 2 signing key file, ``<drone>.signing.key`` (`ommatidia certs`)."""
SIGNING_KEY_BYTES = 32


class SigningKeyError(ValueError):
    """A signing key file that cannot be used; the message names the file."""


def read_signing_key(path: str | os.PathLike) -> bytes:
    """The 32-byte MAVLink 2 signing key of a key file: 64 hex digits, as `ommatidia
    certs` writes it (ArduPilot's SETUP_SIGNING takes the same 32 bytes)."""
    try:
        text = open(path, encoding="ascii").read().strip()
    except OSError as err:
        raise SigningKeyError(f"{path}: cannot read the signing key: {err.strerror}") from None
    except UnicodeDecodeError:
        raise SigningKeyError(f"{path}: not a signing key (expected 64 hex digits)") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(f"{path}: not a signing key (expected 64 hex digits, "
                              f"{SIGNING_KEY_BYTES} bytes)")
    if not any(key):
        raise SigningKeyError(f"{path}: an all-zero key turns signing off; make a real one "
                              "with `ommatidia certs`")
    return key


def write_signing_key(path: str | os.PathLike) -> None:
    """A new random signing key, readable by its owner only; an existing file is kept
    (a vehicle provisioned with it would no longer answer a new one)."""
    if os.path.exists(path):
        return
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(os.urandom(SIGNING_KEY_BYTES).hex() + "\n")


class FlightError(RuntimeError):
    """A flight operation that failed: a refused or unanswered command, a timeout, no
    link.  ``command`` and ``result`` name the MAVLink command and MAV_RESULT when a
    command was refused (``result`` is None when it was never answered)."""

    def __init__(self, message: str, command: str | None = None, result: str | None = None):
        super().__init__(message)
        self.command = command
        self.result = result


class Autopilot(enum.Enum):
    """The firmware family, from HEARTBEAT.autopilot: it decides modes and takeoff."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    OTHER = "other"


def command_name(command: int) -> str:
    """``MAV_CMD_...`` for a command id (the number when the dialect does not know it)."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    """A MAV_RESULT without its prefix, e.g. ``TEMPORARILY_REJECTED``."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else str(result)


def _autopilot_of(heartbeat: Any) -> Autopilot | None:
    if heartbeat is None:
        return None
    if heartbeat.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Autopilot.ARDUPILOT
    if heartbeat.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return Autopilot.PX4
    return Autopilot.OTHER


def _message_id(name: str) -> int:
    return getattr(mavlink, f"MAVLINK_MSG_ID_{name}")


class _LinkDropped(ConnectionError):
    """The TCP peer closed or reset the connection."""


class _TcpConnection(mavutil.mavtcp):
    """pymavlink's TCP client with one bounded connect attempt, and EOF or reset raised
    instead of printed, so that the receive thread can recreate it with a backoff."""

    def do_connect(self) -> None:
        self.port = socket.create_connection(self.destination_addr,
                                             timeout=TCP_CONNECT_TIMEOUT_S)
        self.port.setblocking(False)
        self.port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def handle_eof(self) -> None:
        raise _LinkDropped("EOF on TCP socket")

    def handle_disconnect(self) -> None:
        raise _LinkDropped("TCP connection reset")


class FlightLink:
    """A MAVLink 2 link to one vehicle (see the module docstring for threads, frames,
    link loss and the per-autopilot flight rules).

    ``url`` is a pymavlink connection string; a malformed one or a UDP port that cannot
    be bound raises at once, while a TCP peer that is not up yet is retried in the
    background (:meth:`wait_heartbeat` reports it).  ``source_system`` and
    ``source_component`` identify us (255 / MAV_COMP_ID_MISSIONPLANNER, what ArduPilot's
    SYSID_MYGCS expects by default); ``mav_type`` is the type in our heartbeat (GCS, or
    MAV_TYPE_ONBOARD_CONTROLLER for a companion computer).  ``target_system`` pins the
    vehicle; by default the first autopilot heartbeat picks it.
    """

    def __init__(self, url: str, *, source_system: int = 255,
                 source_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
                 mav_type: int = mavlink.MAV_TYPE_GCS, target_system: int | None = None,
                 on_link_change: Callable[[bool], None] | None = None,
                 signing_key: bytes | None = None):
        self.url = url
        self._signing_key = signing_key
        self._source = (source_system, source_component)
        self._mav_type = mav_type
        self._on_link_change = on_link_change
        self._target_system = target_system
        self._target_component = mavlink.MAV_COMP_ID_AUTOPILOT1
        self._cond = threading.Condition()  # guards the telemetry below; notified per message
        self._send_lock = threading.Lock()  # pymavlink's encoder (sequence numbers) is not thread-safe
        self._messages: dict[str, Any] = {}
        self._received_at: dict[str, float] = {}
        self._acks: dict[int, Any] = {}
        self._ack_counts: dict[int, int] = {}
        self._heartbeat: Any = None
        self._last_heartbeat: float | None = None
        self._link_ok = False
        self._rates_hz: dict[str, float] = {}
        self._asked_at: dict[str, float] = {}  # when each rate was last asked for
        self._by_stream: set[str] = set()  # asked for by REQUEST_DATA_STREAM instead
        self._epoch = time.monotonic()
        self._stop = threading.Event()
        self._tcp_address = self._parse_tcp(url)
        self._conn: Any = None
        if self._tcp_address is None:
            self._conn = self._signed(mavutil.mavlink_connection(
                url, source_system=source_system, source_component=source_component,
                udp_timeout=UDP_CLIENT_TIMEOUT_S))
        self._thread = threading.Thread(target=self._run, name=f"mavlink {url}", daemon=True)
        self._thread.start()

    # -- telemetry --------------------------------------------------------------------
    @property
    def link_ok(self) -> bool:
        """True while autopilot heartbeats arrive (none missing for 2 s)."""
        with self._cond:
            return self._heartbeat_fresh(time.monotonic())

    @property
    def last_heartbeat(self) -> float | None:
        """``time.monotonic()`` of the last autopilot heartbeat, None before the first."""
        with self._cond:
            return self._last_heartbeat

    @property
    def autopilot(self) -> Autopilot | None:
        """ArduPilot, PX4 or other, from the last heartbeat; None before the first."""
        with self._cond:
            return _autopilot_of(self._heartbeat)

    @property
    def target_system(self) -> int | None:
        """The vehicle's MAVLink system id, once a heartbeat has named it."""
        with self._cond:
            return self._target_system

    @property
    def armed(self) -> bool:
        """The armed flag of the last heartbeat (False before the first)."""
        with self._cond:
            hb = self._heartbeat
        return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def custom_mode(self) -> int | None:
        """The last heartbeat's custom mode, as the autopilot encodes it."""
        with self._cond:
            hb = self._heartbeat
        return None if hb is None else hb.custom_mode

    @property
    def mode(self) -> str | None:
        """The flight mode's name (``GUIDED``, ``OFFBOARD``, ``AUTO.LOITER``, ...)."""
        with self._cond:
            hb = self._heartbeat
        if hb is None:
            return None
        mode, autopilot = hb.custom_mode, _autopilot_of(hb)
        if autopilot is Autopilot.PX4:
            pair = ((mode >> 16) & 0xFF, (mode >> 24) & 0xFF)
            return next((n for n, p in PX4_MODES.items() if p == pair), f"PX4 {pair[0]}/{pair[1]}")
        if autopilot is Autopilot.ARDUPILOT:
            return next((n for n, m in ARDUCOPTER_MODES.items() if m == mode), f"MODE {mode}")
        return f"MODE {mode}"

    @property
    def landed_state(self) -> int | None:
        """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE_*), None if never received."""
        msg = self.latest("EXTENDED_SYS_STATE")
        return None if msg is None else msg.landed_state

    @property
    def gps_fix_type(self) -> int:
        """GPS_RAW_INT.fix_type (3 = 3-D fix); 0 before the first."""
        msg = self.latest("GPS_RAW_INT")
        return 0 if msg is None else msg.fix_type

    @property
    def position_ned(self) -> tuple[float, float, float] | None:
        """(north, east, down) in metres from LOCAL_POSITION_NED, relative to the EKF origin."""
        msg = self.latest("LOCAL_POSITION_NED")
        return None if msg is None else (msg.x, msg.y, msg.z)

    @property
    def velocity_ned(self) -> tuple[float, float, float] | None:
        """(vn, ve, vd) in m/s from LOCAL_POSITION_NED."""
        msg = self.latest("LOCAL_POSITION_NED")
        return None if msg is None else (msg.vx, msg.vy, msg.vz)

    @property
    def yaw_rad(self) -> float | None:
        """Heading from ATTITUDE, radians clockwise from north."""
        msg = self.latest("ATTITUDE")
        return None if msg is None else msg.yaw

    def latest(self, message_type: str) -> Any:
        """The last message of a type from the vehicle (e.g. ``"HOME_POSITION"``), or None."""
        with self._cond:
            return self._messages.get(message_type)

    def message_age(self, message_type: str) -> float:
        """Seconds since the last message of a type arrived (inf if never)."""
        with self._cond:
            at = self._received_at.get(message_type)
        return math.inf if at is None else time.monotonic() - at

    def last_ack(self, command: int) -> Any:
        """The last COMMAND_ACK received for a command id, or None."""
        with self._cond:
            return self._acks.get(command)

    def health_missing(self) -> list[str]:
        """What the vehicle still lacks before it may arm, in words; empty when ready.

        ArduPilot: the prearm-check bit in SYS_STATUS health, an EKF_STATUS_REPORT with
        absolute horizontal position, a 3-D GPS fix.  PX4 (which publishes its position
        messages only while the estimate is valid): fresh LOCAL_POSITION_NED and
        GLOBAL_POSITION_INT, a 3-D GPS fix.
        """
        autopilot = self.autopilot
        if autopilot is None or not self.link_ok:
            return ["a heartbeat"]
        missing = self.silent_streams()
        if autopilot is Autopilot.ARDUPILOT:
            status = self.latest("SYS_STATUS")
            if status is None or not (status.onboard_control_sensors_health
                                      & mavlink.MAV_SYS_STATUS_PREARM_CHECK):
                missing.append("prearm checks (SYS_STATUS)")
            ekf = self.latest("EKF_STATUS_REPORT")
            if ekf is None or not ekf.flags & mavlink.EKF_POS_HORIZ_ABS:
                missing.append("EKF absolute horizontal position (EKF_STATUS_REPORT)")
        else:
            for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                if self.message_age(name) > PX4_POSITION_FRESH_S:
                    missing.append(f"a position estimate ({name})")
        fix = self.gps_fix_type
        if fix < mavlink.GPS_FIX_TYPE_3D_FIX:
            missing.append(f"a 3-D GPS fix (fix type {fix})")
        return missing

    def silent_streams(self, grace_s: float = STREAM_GRACE_S) -> list[str]:
        """The messages asked for (:meth:`request_message_rates`) more than ``grace_s``
        ago that have not come since, in words: what the autopilot, or a router between
        us, does not stream."""
        now = time.monotonic()
        with self._cond:
            asked = dict(self._asked_at)
            rates = dict(self._rates_hz)
            received = dict(self._received_at)
        return [f"{name} (asked for at {rates[name]:g} Hz, not streaming)"
                for name, at in asked.items()
                if now - at > grace_s and received.get(name, -math.inf) < at]

    # -- waiting ----------------------------------------------------------------------
    def wait_heartbeat(self, timeout_s: float = 10.0) -> Autopilot:
        """Block until the link is up (a heartbeat within 2 s); returns the autopilot.
        With a signing key, silence because of refused signatures says so."""
        try:
            self._wait_for(lambda: self._heartbeat_fresh(time.monotonic()), timeout_s,
                           f"no heartbeat from {self.url}")
        except FlightError:
            refused = self.refused_signatures()
            if refused:
                raise FlightError(
                    f"no heartbeat from {self.url}: {refused} messages from it failed the "
                    "MAVLink signature check (is the key the vehicle's, and does the "
                    "vehicle sign?)") from None
            raise
        autopilot = self.autopilot
        assert autopilot is not None
        return autopilot

    def wait_healthy(self, timeout_s: float = HEALTHY_TIMEOUT_S,
                     on_progress: Callable[[str], None] | None = None) -> float:
        """Block until :meth:`health_missing` is empty; returns the seconds it took.

        ``on_progress`` gets a line ("waiting for a 3-D GPS fix (fix type 1), ...") each
        time what is missing changes.  Raises FlightError naming what was still missing.
        """
        start = time.monotonic()
        deadline = start + timeout_s
        reported: list[str] | None = None
        while True:
            missing = self.health_missing()
            if not missing:
                return time.monotonic() - start
            if missing != reported and on_progress is not None:
                on_progress("waiting for " + ", ".join(missing))
            reported = missing
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise FlightError(f"vehicle not ready after {timeout_s:g} s: still waiting for "
                                  + ", ".join(missing))
            with self._cond:
                self._cond.wait(min(remaining, 0.5))

    def wait_altitude(self, altitude_m: float, tolerance_m: float = 0.3,
                      timeout_s: float = 30.0) -> None:
        """Block until LOCAL_POSITION_NED's height (-down, above the EKF origin) is within
        ``tolerance_m`` of ``altitude_m``."""
        def reached() -> bool:
            msg = self._messages.get("LOCAL_POSITION_NED")
            return msg is not None and abs(-msg.z - altitude_m) <= tolerance_m
        self._wait_for(reached, timeout_s, f"altitude {altitude_m:g} m not reached")

    def wait_disarmed(self, timeout_s: float = 60.0) -> None:
        """Block until a heartbeat reports the vehicle disarmed (after landing, say)."""
        def disarmed() -> bool:
            hb = self._heartbeat
            return hb is not None and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        self._wait_for(disarmed, timeout_s, "vehicle still armed")

    # -- commands ---------------------------------------------------------------------
    def command_long(self, command: int, *params: float, ack_timeout_s: float = ACK_TIMEOUT_S,
                     retries: int = COMMAND_RETRIES) -> Any:
        """Send COMMAND_LONG (up to 7 params, the rest 0) and return its accepting
        COMMAND_ACK.  Resent ``retries`` more times without an answer; an IN_PROGRESS
        ack extends the wait.  Raises FlightError on refusal or silence."""
        if len(params) > 7:
            raise ValueError("COMMAND_LONG takes at most 7 params")
        values = [float(p) for p in params] + [0.0] * (7 - len(params))
        name = command_name(command)
        for confirmation in range(retries + 1):
            with self._cond:
                seen = self._ack_counts.get(command, 0)
            self._send("command_long", *self._target(), command, confirmation, *values)
            deadline = time.monotonic() + ack_timeout_s
            while True:
                with self._cond:
                    answered = self._cond.wait_for(
                        lambda seen=seen: self._ack_counts.get(command, 0) > seen,
                        max(0.0, deadline - time.monotonic()))
                    if not answered:
                        break
                    seen = self._ack_counts[command]
                    ack = self._acks[command]
                if ack.result == mavlink.MAV_RESULT_ACCEPTED:
                    return ack
                if ack.result != mavlink.MAV_RESULT_IN_PROGRESS:
                    result = result_name(ack.result)
                    raise FlightError(f"{name} refused: {result}", name, result)
                deadline = time.monotonic() + ack_timeout_s
        raise FlightError(f"{name}: no COMMAND_ACK after {retries + 1} tries"
                          + self._unsigned_hint(), name)

    def _unsigned_hint(self) -> str:
        """Why a vehicle may not answer: it signs its messages, and we do not."""
        with self._send_lock:
            conn = self._conn
        if self._signing_key is None and conn is not None and conn.mav.signing.sig_count:
            return (" (the vehicle signs its MAVLink messages and may refuse unsigned "
                    "ones: give the drone its key, --mavlink-key)")
        return ""

    def request_message_rates(self, rates_hz: dict[str, float] | None = None) -> list[str]:
        """Ask for telemetry rates (message name -> Hz; default :data:`DEFAULT_RATES_HZ`,
        plus EKF_STATUS_REPORT on ArduPilot), which an ArduPilot needs before it sends
        anything but its heartbeat: MAV_CMD_SET_MESSAGE_INTERVAL per message, and for
        those it refuses or leaves unanswered the REQUEST_DATA_STREAM group
        (:data:`DATA_STREAM_OF`) at the fastest rate asked of its messages.  The rates
        are remembered and asked for again when the link comes back (a reconnection, a
        rebooted autopilot).  Returns the messages asked for by stream group."""
        if rates_hz is None:
            rates_hz = dict(DEFAULT_RATES_HZ)
            if self.autopilot is Autopilot.ARDUPILOT:
                rates_hz.update(ARDUPILOT_EXTRA_RATES_HZ)
        for name, hz in rates_hz.items():
            if not hz > 0:
                raise ValueError(f"rate for {name} must be positive, got {hz}")
        by_stream = []
        for name, hz in rates_hz.items():
            try:
                self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, _message_id(name),
                                  1e6 / hz, retries=1)
            except FlightError as exc:
                if name not in DATA_STREAM_OF:
                    raise
                log.info("%s: %s; asking for %s by its data stream", self.url, exc, name)
                by_stream.append(name)
            with self._cond:
                self._rates_hz[name] = hz
                self._asked_at[name] = time.monotonic()
                if name in by_stream:
                    self._by_stream.add(name)
        self._request_streams()
        return by_stream

    def _request_streams(self) -> None:
        """REQUEST_DATA_STREAM for the groups of the messages asked for that way."""
        with self._cond:
            groups: dict[int, float] = {}
            for name in self._by_stream:
                group = DATA_STREAM_OF[name]
                groups[group] = max(groups.get(group, 0.0), self._rates_hz[name])
        for group, hz in groups.items():
            self._send("request_data_stream", *self._target(), group, max(1, round(hz)), 1)

    def set_mode(self, mode: str) -> None:
        """Switch flight mode by name: ArduCopter's (``GUIDED``, ``LOITER``, ``LAND``, ...)
        or PX4's (``OFFBOARD``, ``AUTO.LOITER``, ``AUTO.LAND``, ...), via
        MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED."""
        autopilot = self._require_autopilot()
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if autopilot is Autopilot.ARDUPILOT and mode in ARDUCOPTER_MODES:
            self.command_long(mavlink.MAV_CMD_DO_SET_MODE, flag, ARDUCOPTER_MODES[mode])
        elif autopilot is Autopilot.PX4 and mode in PX4_MODES:
            self.command_long(mavlink.MAV_CMD_DO_SET_MODE, flag, *PX4_MODES[mode])
        else:
            raise FlightError(f"no mode {mode!r} on {autopilot.value}")

    def arm(self) -> None:
        """Arm the motors (MAV_CMD_COMPONENT_ARM_DISARM, param1 = 1)."""
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def disarm(self) -> None:
        """Disarm the motors (refused in flight by both autopilots)."""
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)

    def takeoff(self, altitude_m: float) -> None:
        """Arm and climb to ``altitude_m`` above home; returns once the takeoff command is
        accepted (then :meth:`wait_altitude`).  ArduPilot: GUIDED, arm, NAV_TAKEOFF at
        once (it disarms ~10 s after arming without one).  PX4: arm, NAV_TAKEOFF with
        home's AMSL altitude + ``altitude_m``; PX4 then holds in AUTO.LOITER."""
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"takeoff altitude must be positive and finite, got {altitude_m}")
        autopilot = self._require_autopilot()
        if autopilot is Autopilot.ARDUPILOT:
            if self.mode != "GUIDED":
                self.set_mode("GUIDED")
            if not self.armed:
                self.arm()
            self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m)
        elif autopilot is Autopilot.PX4:
            target_amsl = self._home_amsl() + altitude_m
            if not self.armed:
                self.arm()
            self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan,
                              math.nan, math.nan, target_amsl)
        else:
            raise FlightError(f"takeoff on {autopilot.value} autopilots is not supported")

    def start_offboard(self, north: float, east: float, down: float, yaw_rad: float) -> None:
        """Enter the mode that follows streamed setpoints, holding the given one: GUIDED
        on ArduPilot; OFFBOARD on PX4 after streaming ``OFFBOARD_PRESTREAM_COUNT``
        setpoints over ``OFFBOARD_PRESTREAM_S``.  The caller then streams
        :meth:`send_position_target` (PX4 needs > 2 Hz to stay in OFFBOARD)."""
        autopilot = self._require_autopilot()
        if autopilot is Autopilot.PX4:
            period = OFFBOARD_PRESTREAM_S / OFFBOARD_PRESTREAM_COUNT
            for _ in range(OFFBOARD_PRESTREAM_COUNT):
                self.send_position_target(north, east, down, yaw_rad)
                time.sleep(period)
            self.send_position_target(north, east, down, yaw_rad)
            self.set_mode("OFFBOARD")
        else:
            # always asked for: the mode of the last heartbeat (1 Hz) can be a second old,
            # and still say GUIDED just after a hold switched to LOITER
            self.set_mode("GUIDED")
            self.send_position_target(north, east, down, yaw_rad)

    def send_position_target(self, north: float, east: float, down: float, yaw_rad: float,
                             velocity: tuple[float, float, float] | None = None) -> None:
        """Send SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED: position (m from the
        EKF origin, down negative up) and yaw (rad from north), optionally with a velocity
        feed-forward (vn, ve, vd in m/s).  type_mask 2552 (position + yaw) or 2496
        (position + velocity + yaw).  NaN or infinite values raise ValueError and
        nothing is sent."""
        values = [north, east, down, yaw_rad]
        if velocity is not None:
            if len(velocity) != 3:
                raise ValueError(f"velocity must be (vn, ve, vd), got {velocity!r}")
            values += list(velocity)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"position target must be finite, got {values}")
        vn, ve, vd = velocity if velocity is not None else (0.0, 0.0, 0.0)
        mask = TYPE_MASK_POSITION_YAW if velocity is None else TYPE_MASK_POSITION_VELOCITY_YAW
        time_boot_ms = int((time.monotonic() - self._epoch) * 1000) & 0xFFFFFFFF
        self._send("set_position_target_local_ned", time_boot_ms, *self._target(),
                   mavlink.MAV_FRAME_LOCAL_NED, mask, north, east, down, vn, ve, vd,
                   0.0, 0.0, 0.0, yaw_rad, 0.0)

    def hold(self) -> None:
        """Hold position in the autopilot's own hold mode (ArduCopter LOITER, PX4
        AUTO.LOITER), which needs no setpoints; :meth:`start_offboard` resumes."""
        self.set_mode("LOITER" if self._require_autopilot() is Autopilot.ARDUPILOT
                      else "AUTO.LOITER")

    def land(self) -> None:
        """Land where the vehicle is (ArduCopter LAND, PX4 AUTO.LAND); both disarm on
        touchdown (:meth:`wait_disarmed`)."""
        self.set_mode("LAND" if self._require_autopilot() is Autopilot.ARDUPILOT
                      else "AUTO.LAND")

    def close(self) -> None:
        """Stop the receive thread and close the connection; idempotent."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join()
        self._close_connection()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------
    @staticmethod
    def _parse_tcp(url: str) -> tuple[str, int] | None:
        """(host, port) of a ``tcp:host:port`` URL, None for other URLs."""
        if not url.startswith("tcp:"):
            return None
        host, sep, port = url[4:].rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ValueError(f"TCP URL must be tcp:host:port, got {url!r}")
        return host, int(port)

    def _heartbeat_fresh(self, now: float) -> bool:
        return self._last_heartbeat is not None and now - self._last_heartbeat < HEARTBEAT_TIMEOUT_S

    def _wait_for(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Wait (under the lock) until ``predicate`` holds; FlightError after timeout."""
        with self._cond:
            if not self._cond.wait_for(predicate, timeout_s):
                raise FlightError(f"{what} after {timeout_s:g} s")

    def _require_autopilot(self) -> Autopilot:
        autopilot = self.autopilot
        if autopilot is None:
            raise FlightError("no heartbeat from a vehicle yet")
        return autopilot

    def _target(self) -> tuple[int, int]:
        with self._cond:
            if self._target_system is None:
                raise FlightError("no heartbeat from a vehicle yet")
            return self._target_system, self._target_component

    def _home_amsl(self) -> float:
        """Home's altitude above mean sea level (m), from HOME_POSITION or else from
        GLOBAL_POSITION_INT (alt - relative_alt)."""
        home = self.latest("HOME_POSITION")
        if home is not None:
            return home.altitude / 1000.0
        position = self.latest("GLOBAL_POSITION_INT")
        if position is not None:
            return (position.alt - position.relative_alt) / 1000.0
        raise FlightError("home altitude unknown: no HOME_POSITION or GLOBAL_POSITION_INT yet")

    def _send(self, message: str, *fields: Any) -> None:
        """Encode and send one message; FlightError when there is no connection."""
        with self._send_lock:
            conn = self._conn
            if conn is None:
                raise FlightError(f"cannot send {message.upper()}: not connected to {self.url}")
            try:
                getattr(conn.mav, f"{message}_send")(*fields)
            except OSError as exc:  # _LinkDropped included; the receive thread reconnects
                raise FlightError(f"cannot send {message.upper()}: {exc}") from exc

    def _send_heartbeat(self) -> None:
        try:
            self._send("heartbeat", self._mav_type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                       mavlink.MAV_STATE_ACTIVE)
        except FlightError as exc:
            log.debug("%s: %s", self.url, exc)

    def _resend_rates(self) -> None:
        """Re-send the remembered rates without waiting for acks (called by the receive
        thread, which cannot wait for what it receives itself)."""
        with self._cond:
            rates = {n: hz for n, hz in self._rates_hz.items() if n not in self._by_stream}
            now = time.monotonic()
            for name in self._asked_at:
                self._asked_at[name] = now
        try:
            for name, hz in rates.items():
                self._send("command_long", *self._target(), mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                           0, _message_id(name), 1e6 / hz, 0, 0, 0, 0, 0)
            self._request_streams()
        except FlightError as exc:
            log.debug("%s: %s", self.url, exc)

    def _close_connection(self) -> None:
        with self._send_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except OSError:
                pass

    def _connect_tcp(self) -> bool:
        assert self._tcp_address is not None
        host, port = self._tcp_address
        try:
            conn = _TcpConnection(f"{host}:{port}", source_system=self._source[0],
                                  source_component=self._source[1], retries=0)
        except OSError as exc:
            log.debug("%s: connect failed: %s", self.url, exc)
            return False
        with self._send_lock:
            self._conn = self._signed(conn)
        log.info("%s: connected", self.url)
        return True

    def _signed(self, conn: Any) -> Any:
        """``conn`` signing everything it sends and accepting only what is signed with
        the key (MAVLink 2 signing), when there is a key."""
        if self._signing_key is not None:
            # a callback that refuses, rather than none, so that refusals are counted
            conn.setup_signing(self._signing_key, sign_outgoing=True,
                               allow_unsigned_callback=lambda mav, msg_id: False)
        return conn

    def refused_signatures(self) -> int:
        """Messages from the vehicle dropped for a missing or wrong signature."""
        with self._send_lock:
            conn = self._conn
        if conn is None or self._signing_key is None:
            return 0
        signing = conn.mav.signing
        return signing.badsig_count + signing.reject_count

    def setup_signing_on_vehicle(self, key: bytes) -> None:
        """Give the vehicle ``key`` (SETUP_SIGNING, ArduPilot's convention: sent once
        over a trusted link, USB say; the autopilot stores it and from then on takes
        only messages signed with it), then sign this link with it too.  Sent on a link
        without a key (a vehicle that has none sends unsigned messages); not
        acknowledged by the protocol: :meth:`wait_heartbeat` afterwards checks it took."""
        if self._signing_key is not None:
            raise FlightError("this link is signed already: give the vehicle its key over "
                              "a link without one")
        with self._send_lock:
            conn = self._conn
        if conn is None:
            raise FlightError(f"cannot send SETUP_SIGNING: not connected to {self.url}")
        epoch_2015 = 1420070400
        timestamp = int((time.time() - epoch_2015) * 1e5)  # signing time: 10 us since 2015
        self._send("setup_signing", *self._target(), list(key), timestamp)
        self._signing_key = key
        with self._send_lock:
            if self._conn is not None:
                self._signed(self._conn)

    def _run(self) -> None:
        """The receive thread: (re)connect, read, send our heartbeat, track the link."""
        backoff = RECONNECT_MIN_S
        next_connect = 0.0
        connected_at = time.monotonic()
        next_heartbeat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._conn is None:
                if now < next_connect:
                    self._stop.wait(min(next_connect - now, RECEIVE_POLL_S))
                elif self._connect_tcp():
                    connected_at, next_heartbeat = time.monotonic(), 0.0
                else:
                    next_connect, backoff = now + backoff, min(2 * backoff, RECONNECT_MAX_S)
            else:
                try:
                    self._drain(self._conn)
                except Exception as exc:  # _LinkDropped, a socket error, or a bug: never die
                    if not isinstance(exc, OSError):
                        log.exception("%s: receive failed", self.url)
                    if self._tcp_address is None:
                        log.warning("%s: receive failed (%s); still listening", self.url, exc)
                        self._stop.wait(RECEIVE_POLL_S)
                    else:
                        log.info("%s: link dropped (%s); reconnecting", self.url, exc)
                        self._close_connection()
                        next_connect = time.monotonic() + backoff
                if self._tcp_address is not None and self._conn is not None:
                    with self._cond:
                        last = max(connected_at, self._last_heartbeat or 0.0)
                    if last > connected_at:
                        backoff = RECONNECT_MIN_S  # this connection reached the vehicle
                    if time.monotonic() - last > TCP_STALE_S:
                        log.info("%s: no heartbeat for %g s; reconnecting", self.url, TCP_STALE_S)
                        self._close_connection()
            now = time.monotonic()
            if now >= next_heartbeat:
                self._send_heartbeat()
                next_heartbeat = now + GCS_HEARTBEAT_PERIOD_S
            self._update_link_state(now)

    def _drain(self, conn: Any) -> None:
        """Handle every message waiting, then wait up to RECEIVE_POLL_S for more."""
        while (msg := conn.recv_msg()) is not None:
            self._handle(msg)
        conn.select(RECEIVE_POLL_S)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        now = time.monotonic()
        with self._cond:
            if kind == "HEARTBEAT":
                if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                    return  # a GCS or companion, not the vehicle
                if self._target_system is None:
                    self._target_system = msg.get_srcSystem()
                if msg.get_srcSystem() != self._target_system:
                    return
                self._target_component = msg.get_srcComponent()
                self._heartbeat, self._last_heartbeat = msg, now
            elif msg.get_srcSystem() != self._target_system:
                return
            elif kind == "COMMAND_ACK":
                self._acks[msg.command] = msg
                self._ack_counts[msg.command] = self._ack_counts.get(msg.command, 0) + 1
            self._messages[kind] = msg
            self._received_at[kind] = now
            self._cond.notify_all()

    def _update_link_state(self, now: float) -> None:
        with self._cond:
            ok = self._heartbeat_fresh(now)
            changed, self._link_ok = ok != self._link_ok, ok
            if changed:
                self._cond.notify_all()
        if not changed:
            return
        log.info("%s: link %s", self.url, "up" if ok else "lost")
        if ok:  # answer at once: over UDP our earlier heartbeats had nowhere to go
            self._send_heartbeat()
            self._resend_rates()
        if self._on_link_change is not None:
            try:
                self._on_link_change(ok)
            except Exception:
                log.exception("%s: on_link_change callback failed", self.url)
