"""The drone agent's MAVLink client against the simulated autopilots of
:mod:`sim_bridge.autopilot`, over real loopback sockets (ArduPilot style on TCP, PX4 style
on UDP), plus a bare scripted peer for what the simulator cannot show (the exact bytes
we send, commands nobody answers)."""

import math
import socket
import threading
import time

import pytest

from drone_agent import flight
from drone_agent.flight import (
    TYPE_MASK_POSITION_VELOCITY_YAW,
    TYPE_MASK_POSITION_YAW,
    Autopilot,
    FlightError,
    FlightLink,
    mavlink,
)
from sim_bridge.autopilot import AutopilotEndpoint
from sim_bridge.site import EstimateModel, FlightModel
from sim_bridge.vehicle import Geofence, Vehicle

# Fast vehicles and a short start-up, so that every flight takes seconds.
# An exact state estimate: these tests check the link, not the estimate (test_vehicle.py).
FLIGHT = FlightModel(health_delay_s=0.5, max_speed_m_s=8.0, max_accel_m_s2=8.0,
                     land_speed_m_s=3.0, velocity_time_constant_s=0.1, position_gain=3.0,
                     estimate=EstimateModel(lag_s=0, position_bias_m=0, position_noise_m=0,
                                            yaw_bias_deg=0, attitude_noise_deg=0))
FENCE = Geofence(-50.0, 50.0, -50.0, 50.0, 1.0, 30.0)


def endpoint(style, port=0, flight=FLIGHT, vehicle=None):
    """A running simulated autopilot; ``port``: TCP to connect to / UDP we listen on."""
    vehicle = vehicle or Vehicle("d0", (0.0, 0.0), 90.0, FENCE, flight)
    kwargs = {"bind_port": 0} if style == "px4" else {}
    ep = AutopilotEndpoint("d0", vehicle, style, port, **kwargs)
    ep.start()
    return ep


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)
    return True


def distance(a, b):
    return math.dist(a, b)


@pytest.fixture
def ardupilot():
    # A start-up long enough to see the health wait report progress after the first
    # heartbeat (which comes at 1 Hz).
    ep = endpoint("ardupilot", flight=FLIGHT.model_copy(update={"health_delay_s": 1.5}))
    link = FlightLink(f"tcp:127.0.0.1:{ep.port}")
    yield ep, link
    link.close()
    ep.stop()


@pytest.fixture
def px4():
    port = free_udp_port()
    link = FlightLink(f"udpin:127.0.0.1:{port}")
    ep = endpoint("px4", port)
    yield ep, link
    link.close()
    ep.stop()


def test_ardupilot_guided_takeoff_targets_and_land(ardupilot):
    ep, link = ardupilot
    assert link.wait_heartbeat(5) is Autopilot.ARDUPILOT
    assert link.mode == "STABILIZE" and not link.armed
    link.request_message_rates()
    link.request_message_rates({"POSITION_TARGET_LOCAL_NED": 10.0})  # the echo read below
    progress = []
    took = link.wait_healthy(10, on_progress=progress.append)
    assert took < 3.0
    assert progress and "prearm checks" in progress[0] and "3-D GPS fix" in progress[0]
    assert link.health_missing() == []

    # LOCAL_POSITION_NED asked for at 30 Hz: count distinct samples over a second.
    stamps = set()
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        stamps.add(link.latest("LOCAL_POSITION_NED").time_boot_ms)
        time.sleep(0.005)
    assert len(stamps) >= 20

    link.takeoff(4.0)
    assert link.last_ack(mavlink.MAV_CMD_NAV_TAKEOFF).result == mavlink.MAV_RESULT_ACCEPTED
    wait_until(lambda: link.mode == "GUIDED" and link.armed, 2, "GUIDED and armed")
    link.wait_altitude(4.0, tolerance_m=0.2, timeout_s=10)

    target = (6.0, -3.0, -5.0)
    deadline = time.monotonic() + 10
    while distance(link.position_ned, target) > 0.2:  # stream at 20 Hz, as the agent does
        assert time.monotonic() < deadline, f"target not reached, at {link.position_ned}"
        link.send_position_target(*target, yaw_rad=math.pi / 2)
        time.sleep(0.05)
    echo = link.latest("POSITION_TARGET_LOCAL_NED")
    assert distance((echo.x, echo.y, echo.z), target) < 1e-4
    assert echo.yaw == pytest.approx(math.pi / 2, abs=1e-4)
    wait_until(lambda: abs(link.yaw_rad - math.pi / 2) < 0.05, 5, "yaw east")
    state = ep.flight_state()  # the site frame: x east, y north, z up
    assert state.position == pytest.approx((-3.0, 6.0, 5.0), abs=0.25)

    link.hold()
    wait_until(lambda: link.mode == "LOITER", 2, "LOITER")
    link.land()
    wait_until(lambda: link.mode == "LAND", 2, "LAND")
    link.wait_disarmed(15)
    wait_until(lambda: link.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND, 2, "on ground")
    assert link.position_ned[2] == pytest.approx(0.0, abs=0.05)
    stats = ep.stats()
    assert stats.refused_setpoints == 0 and stats.breaches == 0


def test_px4_offboard_needs_a_setpoint_stream(px4):
    ep, link = px4
    assert link.wait_heartbeat(5) is Autopilot.PX4
    link.request_message_rates()
    link.wait_healthy(10)
    link.takeoff(3.0)  # NAV_TAKEOFF with an AMSL altitude; PX4 holds after it
    link.wait_altitude(3.0, tolerance_m=0.2, timeout_s=10)
    wait_until(lambda: link.mode == "AUTO.LOITER", 2, "AUTO.LOITER after takeoff")

    with pytest.raises(FlightError, match="MAV_CMD_DO_SET_MODE refused: TEMPORARILY_REJECTED"):
        link.set_mode("OFFBOARD")

    here = link.position_ned
    link.start_offboard(*here, yaw_rad=0.0)
    wait_until(lambda: link.mode == "OFFBOARD", 2, "OFFBOARD")
    target = (here[0] + 4.0, here[1], -4.0)
    deadline = time.monotonic() + 10
    while distance(link.position_ned, target) > 0.2:
        assert time.monotonic() < deadline, f"target not reached, at {link.position_ned}"
        link.send_position_target(*target, yaw_rad=0.0, velocity=(0.0, 0.0, 0.0))
        time.sleep(0.05)
    # The stream stops: PX4 leaves OFFBOARD for its hold mode.
    wait_until(lambda: link.mode == "AUTO.LOITER", 3, "failsafe to AUTO.LOITER")

    link.land()
    wait_until(lambda: link.mode == "AUTO.LAND", 2, "AUTO.LAND")
    link.wait_disarmed(15)
    assert ep.stats().refused_setpoints == 0


def test_refused_command_names_command_and_result():
    slow = FlightModel(health_delay_s=60.0)
    port = free_udp_port()
    link = FlightLink(f"udpin:127.0.0.1:{port}")
    ep = endpoint("px4", port, flight=slow)
    try:
        link.wait_heartbeat(5)
        wait_until(lambda: link.latest("GPS_RAW_INT") is not None, 2, "GPS_RAW_INT")
        assert "a 3-D GPS fix (fix type 1)" in link.health_missing()
        with pytest.raises(FlightError) as refusal:
            link.arm()
        assert str(refusal.value) == ("MAV_CMD_COMPONENT_ARM_DISARM refused: "
                                      "TEMPORARILY_REJECTED")
        assert refusal.value.command == "MAV_CMD_COMPONENT_ARM_DISARM"
        assert refusal.value.result == "TEMPORARILY_REJECTED"
        with pytest.raises(FlightError, match="not ready after 0.3 s: still waiting for .*"
                                              "position estimate"):
            link.wait_healthy(0.3)
        with pytest.raises(FlightError, match="no mode 'GUIDED' on px4"):
            link.set_mode("GUIDED")
    finally:
        link.close()
        ep.stop()


class ScriptedPeer:
    """A bare autopilot on UDP: sends heartbeats, records what it receives, and answers
    only the commands it is told to (so others time out and are retried): for a command
    id, ``answers`` gives how many tries to ignore and the results to send for each
    later one."""

    def __init__(self, port):
        self.answers = {}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.target = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.received = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        parser = mavlink.MAVLink(None)
        next_heartbeat = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_heartbeat:
                hb = self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                               mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
                self.sock.sendto(hb.pack(self.mav), self.target)
                next_heartbeat = time.monotonic() + 0.2
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, ConnectionRefusedError):
                continue
            for msg in parser.parse_buffer(data) or []:
                self.received.append(msg)
                if msg.get_type() == "COMMAND_LONG" and msg.command in self.answers:
                    self._answer(msg)

    def _answer(self, msg):
        ignore, results = self.answers[msg.command]
        if msg.confirmation < ignore:
            return
        for result in results:
            ack = self.mav.command_ack_encode(msg.command, result, 0, 0, 255, 190)
            self.sock.sendto(ack.pack(self.mav), self.target)

    def of_type(self, kind):
        return [m for m in self.received if m.get_type() == kind]

    def close(self):
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture
def scripted():
    port = free_udp_port()
    link = FlightLink(f"udpin:127.0.0.1:{port}")
    peer = ScriptedPeer(port)
    link.wait_heartbeat(5)
    yield peer, link
    link.close()
    peer.close()


def test_setpoint_wire_format_and_non_finite_values_never_sent(scripted):
    peer, link = scripted
    link.send_position_target(1.0, 2.0, -3.0, 0.5)
    link.send_position_target(1.0, 2.0, -3.0, 0.5, velocity=(0.1, 0.2, -0.3))
    for bad in ((math.nan, 0.0, -3.0, 0.0), (0.0, math.inf, -3.0, 0.0),
                (0.0, 0.0, -3.0, -math.inf)):
        with pytest.raises(ValueError, match="finite"):
            link.send_position_target(*bad)
    with pytest.raises(ValueError, match="finite"):
        link.send_position_target(0.0, 0.0, -3.0, 0.0, velocity=(0.0, math.nan, 0.0))
    wait_until(lambda: len(peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) >= 2, 2, "setpoints")
    time.sleep(0.2)  # anything else sent would have arrived by now
    sent = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")
    assert len(sent) == 2
    assert [m.type_mask for m in sent] == [2552, TYPE_MASK_POSITION_VELOCITY_YAW]
    assert TYPE_MASK_POSITION_YAW == 0x09F8 and TYPE_MASK_POSITION_VELOCITY_YAW == 0x09C0
    first, second = sent
    assert first.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert (first.target_system, first.target_component) == (1, 1)
    assert (first.x, first.y, first.z, first.yaw) == pytest.approx((1.0, 2.0, -3.0, 0.5))
    assert (second.vx, second.vy, second.vz) == pytest.approx((0.1, 0.2, -0.3))
    # Our own heartbeat, as a ground station (sent as soon as the vehicle was heard).
    hb = peer.of_type("HEARTBEAT")[0]
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID)
    assert hb.get_srcSystem() == 255


def test_unanswered_command_is_retried_then_fails(scripted):
    peer, link = scripted
    with pytest.raises(FlightError, match="MAV_CMD_COMPONENT_ARM_DISARM: no COMMAND_ACK "
                                          "after 3 tries"):
        link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, ack_timeout_s=0.1,
                          retries=2)
    sent = peer.of_type("COMMAND_LONG")
    assert [m.confirmation for m in sent] == [0, 1, 2]
    assert all(m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1
               for m in sent)


def test_lost_ack_is_retried_and_in_progress_waits_for_the_result(scripted):
    peer, link = scripted
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    peer.answers[arm] = (1, [mavlink.MAV_RESULT_IN_PROGRESS, mavlink.MAV_RESULT_ACCEPTED])
    ack = link.command_long(arm, 1, ack_timeout_s=0.2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert [m.confirmation for m in peer.of_type("COMMAND_LONG")] == [0, 1]
    takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
    peer.answers[takeoff] = (0, [mavlink.MAV_RESULT_IN_PROGRESS, mavlink.MAV_RESULT_DENIED])
    with pytest.raises(FlightError, match="MAV_CMD_NAV_TAKEOFF refused: DENIED"):
        link.command_long(takeoff, 0, 0, 0, 0, 0, 0, 5)


def test_tcp_heartbeat_loss_and_reconnect():
    events = []
    ep = endpoint("ardupilot")
    port = ep.port
    link = FlightLink(f"tcp:127.0.0.1:{port}", on_link_change=events.append)
    try:
        link.wait_heartbeat(5)
        link.request_message_rates({"LOCAL_POSITION_NED": 25.0})
        ep.stop()  # the autopilot goes away; its socket closes
        # generous give-ups, not timing checks: a loaded machine may take longer
        wait_until(lambda: not link.link_ok, 30, "link loss")
        wait_until(lambda: events == [True, False], 1, "the loss event")
        with pytest.raises(FlightError, match="not connected"):
            link.send_position_target(0.0, 0.0, -2.0, 0.0)

        ep = endpoint("ardupilot", port)  # back on the same port
        link.wait_heartbeat(30)
        wait_until(lambda: events == [True, False, True], 1, "the recovery event")
        # The rate asked for before the loss was asked for again.
        wait_until(lambda: link.message_age("LOCAL_POSITION_NED") < 0.1, 3, "telemetry")
        samples = set()
        end = time.monotonic() + 0.4
        while time.monotonic() < end:
            samples.add(link.latest("LOCAL_POSITION_NED").time_boot_ms)
            time.sleep(0.005)
        assert len(samples) >= 8  # 25 Hz, not the endpoint's default 10 Hz
    finally:
        link.close()
        ep.stop()


def test_refused_message_intervals_fall_back_to_data_streams_and_silence_is_named():
    """An autopilot (or a router) that refuses MAV_CMD_SET_MESSAGE_INTERVAL still streams
    what REQUEST_DATA_STREAM asks for; one that ignores both is named in what the vehicle
    lacks, message by message."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2
    ep = endpoint("ardupilot")
    ep._commands[mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL] = (
        lambda *_: mavlink2.MAV_RESULT_UNSUPPORTED)
    link = FlightLink(f"tcp:127.0.0.1:{ep.port}")
    try:
        link.wait_heartbeat(5)
        asked = link.request_message_rates({"LOCAL_POSITION_NED": 20.0, "SYS_STATUS": 2.0})
        assert asked == ["LOCAL_POSITION_NED", "SYS_STATUS"]
        wait_until(lambda: link.message_age("LOCAL_POSITION_NED") < 0.2, 10, "position")
        wait_until(lambda: link.latest("SYS_STATUS") is not None, 10, "status")
        ep._handlers["REQUEST_DATA_STREAM"] = lambda msg: None  # deaf to both ways now
        link.request_message_rates({"ATTITUDE": 10.0})
        wait_until(lambda: link.silent_streams(grace_s=0.3) == [
            "ATTITUDE (asked for at 10 Hz, not streaming)"], 10, "the silent stream named")
    finally:
        link.close()
        ep.stop()


def test_silent_tcp_peer_is_reconnected(monkeypatch):
    """An autopilot that hangs with its socket open sends no FIN: the link redials."""
    monkeypatch.setattr(flight, "TCP_STALE_S", 0.3)
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(3)
    link = FlightLink(f"tcp:127.0.0.1:{server.getsockname()[1]}")
    try:
        first, _ = server.accept()
        second, _ = server.accept()  # redialled after 0.3 s of silence
        first.close()
        second.close()
        assert not link.link_ok
    finally:
        link.close()
        server.close()


def test_udp_heartbeat_loss_and_recovery():
    port = free_udp_port()
    link = FlightLink(f"udpin:127.0.0.1:{port}")
    ep = endpoint("px4", port)
    try:
        link.wait_heartbeat(5)
        ep.stop()
        wait_until(lambda: not link.link_ok, 2.5, "link loss")
        ep = endpoint("px4", port)  # a new autopilot process, from a new source port
        link.wait_heartbeat(3)
        assert link.autopilot is Autopilot.PX4
        link.request_message_rates({"ATTITUDE": 20.0})  # our replies reach the new peer
    finally:
        link.close()
        ep.stop()


def test_bad_urls_and_no_vehicle():
    with pytest.raises(ValueError, match="tcp:host:port"):
        FlightLink("tcp:localhost")
    link = FlightLink(f"tcp:127.0.0.1:{free_udp_port()}")  # nobody listens there
    try:
        with pytest.raises(FlightError, match="no heartbeat"):
            link.wait_heartbeat(0.3)
        with pytest.raises(FlightError, match="no heartbeat from a vehicle yet"):
            link.arm()
        assert not link.link_ok and link.autopilot is None and link.position_ned is None
    finally:
        link.close()


KEY = bytes(range(1, 33))


def test_signed_links_fly_and_unsigned_or_wrongly_signed_ones_are_refused():
    """MAVLink 2 signing both ways: the agent's signed link gets a healthy vehicle; a
    link without the key has its commands refused and counted; a wrong key is named."""
    vehicle = Vehicle("d0", (0.0, 0.0), 90.0, FENCE, FLIGHT)
    ep = AutopilotEndpoint("d0", vehicle, "ardupilot", 0, signing_key=KEY)
    ep.start()
    try:
        signed = FlightLink(f"tcp:127.0.0.1:{ep.port}", signing_key=KEY)
        signed.wait_heartbeat(5)
        assert signed.request_message_rates() == []  # every interval acknowledged
        signed.wait_healthy(10)
        signed.close()
        assert ep.stats().unsigned_refused == 0

        plain = FlightLink(f"tcp:127.0.0.1:{ep.port}")
        plain.wait_heartbeat(5)  # the autopilot's signed heartbeats read without a key
        with pytest.raises(FlightError, match="no COMMAND_ACK"):
            plain.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, retries=1)
        plain.close()
        assert ep.stats().unsigned_refused >= 2 and not ep.vehicle.armed

        wrong = FlightLink(f"tcp:127.0.0.1:{ep.port}", signing_key=bytes(range(2, 34)))
        with pytest.raises(FlightError, match="failed the MAVLink signature check"):
            wrong.wait_heartbeat(3)
        wrong.close()
    finally:
        ep.stop()


def test_setup_signing_gives_an_unsigned_vehicle_its_key():
    """ArduPilot's convention: SETUP_SIGNING over a trusted link stores the key; from
    then on only signed messages are taken."""
    ep = endpoint("ardupilot")
    try:
        link = FlightLink(f"tcp:127.0.0.1:{ep.port}")  # a vehicle without a key
        link.wait_heartbeat(5)
        link.setup_signing_on_vehicle(KEY)
        wait_until(lambda: ep._signing.secret_key == KEY, 5, "the key stored")
        assert link.request_message_rates({"ATTITUDE": 5.0}) == []  # signed now
        link.wait_heartbeat(5)
        link.close()
        plain = FlightLink(f"tcp:127.0.0.1:{ep.port}")
        plain.wait_heartbeat(5)
        with pytest.raises(FlightError, match="no COMMAND_ACK"):
            plain.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 1e5, retries=0)
        plain.close()
    finally:
        ep.stop()


def test_signing_key_files(tmp_path):
    path = tmp_path / "drone1.signing.key"
    flight.write_signing_key(path)
    key = flight.read_signing_key(path)
    assert len(key) == 32 and (path.stat().st_mode & 0o777) == 0o600
    flight.write_signing_key(path)  # kept: a provisioned vehicle knows only this one
    assert flight.read_signing_key(path) == key
    for text, says in (("abc", "expected 64 hex digits"), ("00" * 32, "all-zero key")):
        (tmp_path / "bad.key").write_text(text)
        with pytest.raises(flight.SigningKeyError, match=says):
            flight.read_signing_key(tmp_path / "bad.key")
    with pytest.raises(flight.SigningKeyError, match="cannot read the signing key"):
        flight.read_signing_key(tmp_path / "missing.key")
