"""The drone agent: its flight over real MAVLink against the simulator's autopilots, its
failsafes, `ommatidia drone --goto` end to end, and drones joining the tracking."""

import math
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from drone_agent.agent import DroneError, Flight, Viewpoints, check_in_fence, goto
from drone_agent.flight import FlightLink
from services.pipeline import run_scene
from sim_bridge.autopilot import AutopilotEndpoint
from sim_bridge.site import load_site
from sim_bridge.vehicle import Geofence, Vehicle

EXACT = {"lag_s": 0, "position_bias_m": 0, "position_noise_m": 0, "yaw_bias_deg": 0,
         "attitude_noise_deg": 0}


def with_exact_estimate(site):
    """``site`` with autopilots that report their true state (the flight loop's tests:
    where a drone truly ends up; the estimate's own tests are in test_vehicle.py), and
    drones' trackers that know it is exact (an RTK-grade pose: no pose uncertainty)."""
    flight = site.flight.model_copy(update={
        "estimate": site.flight.estimate.model_copy(update=EXACT)})
    assumed = site.measurement_noise.model_copy(update={"drone_position_std_m": 0.0,
                                                        "drone_yaw_std_deg": 0.0})
    return site.model_copy(update={"flight": flight, "measurement_noise": assumed})


_STREET = with_exact_estimate(load_site("street-sparse"))
SITE = _STREET.model_copy(update={"flight": _STREET.flight.model_copy(
    update={"health_delay_s": 0.5})})


def free_port(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s, what):
    give_up = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < give_up, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.fixture(params=["ardupilot", "px4"])
def flight(request):
    """drone1 of the street behind a simulated autopilot of each style, and the drone
    agent's flight over a real socket to it, taken off."""
    style = request.param
    vehicle = Vehicle.from_site(SITE, "drone1")
    if style == "ardupilot":
        ep = AutopilotEndpoint("drone1", vehicle, "ardupilot", 0)
        url = f"tcp:127.0.0.1:{ep.port}"
    else:
        port = free_port(socket.SOCK_DGRAM)
        url = f"udpin:127.0.0.1:{port}"
        ep = AutopilotEndpoint("drone1", vehicle, "px4", port, bind_port=0)
    link = FlightLink(url)
    ep.start()
    f = Flight(SITE, "drone1", link)
    f.take_off(progress=lambda _: None, health_timeout_s=20)
    yield f, ep
    link.close()
    ep.stop()


def test_the_agent_takes_off_and_streams_setpoints_in_each_autopilots_way(flight):
    f, ep = flight
    # ArduPilot: GUIDED (custom mode 4); PX4: OFFBOARD, entered only after streaming.
    expected = "GUIDED" if ep.style == "ardupilot" else "OFFBOARD"
    wait_until(lambda: f.link.mode == expected, 3, expected)  # heartbeats come at 1 Hz
    assert f.link.armed and f.streaming
    height = SITE.drones[0].start[2]
    assert ep.flight_state().position[2] == pytest.approx(height, abs=0.5)
    give_up = time.monotonic() + 5  # the autopilot finishes its climb first
    while (ep.vehicle.target() is None or ep.vehicle.target().velocity is None) \
            and time.monotonic() < give_up:
        f.step(np.array([8.0, 16.0, height, 30.0]))
        time.sleep(0.05)
    # What the autopilot decoded from our SET_POSITION_TARGET_LOCAL_NED (type_mask 2496,
    # MAV_FRAME_LOCAL_NED): a position, a velocity feed-forward and a yaw.
    target = ep.vehicle.target()
    assert target is not None and target.position is not None and target.velocity is not None
    assert target.yaw_deg is not None and target.yaw_rate_deg_s is None
    assert ep.stats().refused_setpoints == 0


def test_goto_reaches_the_viewpoint_within_half_a_metre_and_5_degrees(flight):
    f, ep = flight
    viewpoint = np.array([14.0, 18.0, 12.0, 120.0])
    goto(f, viewpoint, timeout_s=30)
    st = ep.flight_state()
    assert math.dist(st.position, viewpoint[:3]) <= 0.5
    assert abs((st.yaw_deg - 120.0 + 180) % 360 - 180) <= 5
    assert ep.stats().breaches == 0 and f.clamped == 0
    assert f.solve_s  # every step solved the MPC (its times: `ommatidia bench --mpc`)


def test_no_viewpoint_for_a_second_means_hold(flight):
    f, ep = flight
    views = Viewpoints(SITE, "drone1", rule=False)  # nobody publishes viewpoints
    assert views.current() is None
    f.step(views.current())
    expected = "LOITER" if ep.style == "ardupilot" else "AUTO.LOITER"
    wait_until(lambda: f.link.mode == expected, 3, f"{expected}")
    assert not f.streaming
    # A viewpoint again: back to following setpoints, from where it is.
    f.step(np.array([6.0, 14.0, 10.0, 0.0]))
    wait_until(lambda: f.link.mode in ("GUIDED", "OFFBOARD"), 3, "setpoint mode again")


def test_a_policy_or_mesh_gone_silent_means_hold_inside_the_fence(flight):
    # viewpoints come (from the drone's policy, or over the mesh), then stop: a second
    # later the drone holds where it is, and it never left the geofence
    f, ep = flight
    views = Viewpoints(SITE, "drone1", rule=False)
    viewpoint = np.array([10.0, 15.0, 11.0, 90.0])
    give_up = time.monotonic() + 5  # the autopilot finishes its climb first
    while ep.vehicle.target() is None and time.monotonic() < give_up:
        views.put(viewpoint)
        f.step(views.current())
        time.sleep(0.05)
    assert f.streaming and ep.vehicle.target() is not None
    time.sleep(1.1)  # silence longer than VIEWPOINT_TIMEOUT_S
    assert views.current() is None
    f.step(views.current())
    expected = "LOITER" if ep.style == "ardupilot" else "AUTO.LOITER"
    wait_until(lambda: f.link.mode == expected, 3, expected)
    assert not f.streaming and ep.stats().breaches == 0


def test_a_viewpoint_right_after_a_hold_is_flown(flight):
    # the last heartbeat still says GUIDED when the hold's LOITER is already in effect:
    # resuming must not trust it, or every setpoint after it is refused
    f, ep = flight
    f.step(None)
    give_up = time.monotonic() + 5
    while ep.vehicle.target() is None and time.monotonic() < give_up:
        f.step(np.array([6.0, 14.0, 10.0, 0.0]))
        time.sleep(0.05)
    assert ep.stats().refused_setpoints == 0
    assert f.link.mode in ("GUIDED", "OFFBOARD") or ep.style == "px4"


def test_an_agent_restarted_in_flight_takes_the_vehicle_over(flight):
    # the first agent dies in the air; the next finds the vehicle armed and flying and
    # follows setpoints from there (a takeoff would be refused: it is not on the ground)
    f, ep = flight
    f.link.close()
    url = f.link.url
    said = []
    again = Flight(SITE, "drone1", FlightLink(url))
    try:
        again.take_off(progress=said.append, health_timeout_s=20)
        assert any("already flying" in line for line in said), said
        assert again.streaming and ep.stats().rejected_commands == 0
        goto(again, np.array([12.0, 16.0, 11.0, 45.0]), timeout_s=30)
        assert ep.stats().refused_setpoints == 0
    finally:
        again.link.close()


def test_a_lost_link_stops_the_stream_without_an_error(flight):
    f, ep = flight
    ep.stop()
    wait_until(lambda: not f.link.link_ok, 4, "the link to drop")
    assert f.step(np.array([10.0, 10.0, 10.0, 0.0])) is None
    assert not f.streaming


def test_a_viewpoint_outside_the_geofence_is_refused_before_flying():
    fence = Geofence.for_site(SITE.bounds, SITE.flight)
    with pytest.raises(DroneError, match="outside the geofence"):
        check_in_fence(fence, np.array([500.0, 0.0, 10.0, 0.0]))
    with pytest.raises(DroneError, match="outside the geofence"):
        check_in_fence(fence, np.array([10.0, 10.0, 0.5, 0.0]))  # below the floor
    check_in_fence(fence, np.array([10.0, 10.0, 10.0, 0.0]))


def _cli(*args):
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.mark.parametrize("style", ["ardupilot", "px4"])
def test_sim_and_drone_goto_as_separate_processes(style):
    mavlink = free_port(socket.SOCK_DGRAM if style == "px4" else socket.SOCK_STREAM)
    zenoh_port = free_port()
    sim = _cli("sim", "street-sparse", "--mesh-mode", "peer", "--listen",
               f"tcp/127.0.0.1:{zenoh_port}", "--realtime", "--wait-agents", "0",
               "--frames", "4000", "--autopilot", style, "--mavlink-base-port", str(mavlink))
    try:
        time.sleep(2.0)
        assert sim.poll() is None, sim.stderr.read()
        url = (f"tcp:127.0.0.1:{mavlink}" if style == "ardupilot"
               else f"udpin:127.0.0.1:{mavlink}")
        drone = subprocess.run(
            [sys.executable, "-m", "services.cli", "drone", "street-sparse", "--id", "drone1",
             "--mavlink", url, "--goto", "20,12,9,90"],
            capture_output=True, text=True, timeout=120)
        assert drone.returncode == 0, drone.stderr[-2000:]
        assert "reached" in drone.stderr
    finally:
        sim.send_signal(signal.SIGINT)
        _, err = sim.communicate(timeout=30)
    assert "drone1: geofence breaches 0" in err, err[-2000:]


def test_a_signing_sim_flies_a_signing_drone_and_refuses_an_unsigned_one(tmp_path):
    """`sim --mavlink-signing DIR` with the keys of `ommatidia certs`: `drone --goto`
    with its key flies; without it its commands go unanswered (refused and counted, the
    autopilot says so) and the drone says why."""
    certs = subprocess.run([sys.executable, "-m", "services.cli", "certs", "street-sparse",
                            "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert certs.returncode == 0, certs.stderr
    key = tmp_path / "drone1.signing.key"
    mavlink, zenoh_port = free_port(), free_port()
    sim = _cli("sim", "street-sparse", "--mesh-mode", "peer", "--listen",
               f"tcp/127.0.0.1:{zenoh_port}", "--realtime", "--wait-agents", "0",
               "--frames", "4000", "--autopilot", "ardupilot", "--mavlink-base-port",
               str(mavlink), "--mavlink-signing", str(tmp_path))
    url = f"tcp:127.0.0.1:{mavlink}"
    try:
        time.sleep(2.0)
        assert sim.poll() is None, sim.stderr.read()
        unsigned = subprocess.run(
            [sys.executable, "-m", "services.cli", "drone", "street-sparse", "--id", "drone1",
             "--mavlink", url, "--goto", "20,12,9,90"],
            capture_output=True, text=True, timeout=120)
        assert unsigned.returncode != 0
        assert "the vehicle signs its MAVLink messages" in unsigned.stderr, unsigned.stderr
        signed = subprocess.run(
            [sys.executable, "-m", "services.cli", "drone", "street-sparse", "--id", "drone1",
             "--mavlink", url, "--goto", "20,12,9,90", "--mavlink-key", str(key)],
            capture_output=True, text=True, timeout=120)
        assert signed.returncode == 0, signed.stderr[-2000:]
    finally:
        sim.send_signal(signal.SIGINT)
        _, err = sim.communicate(timeout=30)
    assert "refused a message without a valid signature" in err, err[-2000:]


def test_bad_signing_flags_are_one_line(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "services.cli", *args],
                              capture_output=True, text=True, timeout=60)
    bad = run("drone", "street-sparse", "--id", "drone1", "--mavlink", "tcp:127.0.0.1:9",
              "--goto", "10,10,5,0", "--mavlink-key", str(tmp_path / "none.key"))
    assert bad.returncode == 2 and "none.key: cannot read the signing key" in bad.stderr
    bad = run("drone", "street-sparse", "--id", "drone1", "--mavlink", "tcp:127.0.0.1:9",
              "--setup-signing")
    assert bad.returncode == 2 and "--setup-signing gives the vehicle" in bad.stderr
    bad = run("sim", "street-sparse", "--mavlink-signing", str(tmp_path))
    assert bad.returncode == 2 and "drone1.signing.key: cannot read" in bad.stderr
    assert all("Traceback" not in r.stderr for r in [bad])


def test_goto_outside_the_fence_exits_non_zero_with_the_reason():
    drone = subprocess.run(
        [sys.executable, "-m", "services.cli", "drone", "street-sparse", "--id", "drone1",
         "--mavlink", "tcp:127.0.0.1:9", "--goto", "500,0,10,0"],
        capture_output=True, text=True, timeout=60)
    assert drone.returncode == 1 and "outside the geofence" in drone.stderr


def _worst_overshoot(pilot):
    """Fly drone1 of the street in-process from its start height to 30 m away; how far
    past the viewpoint it ever gets (m)."""
    from sim_bridge.vehicle import Mode, Setpoint
    vehicle = Vehicle.from_site(SITE, "drone1")
    vehicle.arm()
    vehicle.takeoff(10.0, then=Mode.GUIDED)
    vehicle.step(8.0)
    goal = np.array([vehicle.position[0] + 30.0, vehicle.position[1], 10.0, 0.0])
    worst = 0.0
    for _ in range(300):
        cmd = pilot.command(vehicle.position, vehicle.velocity, vehicle.yaw_deg, goal)
        vehicle.set_setpoint(Setpoint(tuple(map(float, cmd.position)),
                                      tuple(map(float, cmd.velocity)), yaw_deg=cmd.yaw_deg))
        vehicle.step(pilot.config.dt)
        worst = max(worst, vehicle.position[0] - goal[0])
    return worst, math.dist(vehicle.position, goal[:3])


def test_the_pilot_leads_the_autopilots_velocity_lag():
    from drone_agent.pilot import Pilot, mpc_config_for
    led, led_error = _worst_overshoot(Pilot.for_site(SITE))
    naive, _ = _worst_overshoot(Pilot(mpc_config_for(SITE), lead_s=0.0))
    assert led < 0.3 and led_error < 0.1
    assert naive > 5.0  # the k = 1 velocity brakes at dt / lag of the plan: far too late


def test_flying_drones_reach_their_viewpoints_and_join_the_tracking():
    site = load_site("street-busy")
    static = run_scene(site, "collaborative", 0, 160)
    flying = run_scene(site, "collaborative", 0, 160, drones=2, policy="hover")
    assert flying.drones["geofence_breaches"] == 0
    assert flying.drones["mpc_fallbacks"] == 0
    # there by their own estimate, truly off by its error (the site's default: a bias
    # of 0.3 m per axis, white noise of 0.05 m, 50 ms of lag)
    assert max(flying.drones["distance_to_viewpoint_m"].values()) < 0.5
    assert all(0.05 < e < 2.0 for e in flying.drones["estimate_error_m"].values())
    # The drones join the tracking without costing the network its accuracy, with their
    # estimated poses (and that uncertainty in their R) as with exact ones.  Not "better": three static cameras already score ~98
    # ground MOTA on this sensor model, and over 160 frames of one seed the drones move
    # it by a few tenths either way (the README has the means over seeds).
    exact = run_scene(with_exact_estimate(site), "collaborative", 0, 160, drones=2,
                      policy="hover")
    ground = lambda rec: rec.metrics["ground_plane"]  # noqa: E731
    for rec in (flying, exact):
        assert ground(rec)["mota"] >= ground(static)["mota"] - 1.0
        assert ground(rec)["idf1"] >= ground(static)["idf1"] - 1.0


# -- the drone's pose is its own estimate ---------------------------------------------------


def _tracked_cameras(monkeypatch, site, frames=12):
    """Run collaborative with both drones: (drone, camera) each drone's tracker observed
    with, in order, and per frame the fleet's true and estimated cameras then."""
    import services.pipeline as pipeline
    from camera_agent.manager import CameraTracker
    used, fleets = [], []

    class Recording(pipeline.InProcessFleet):
        def __init__(self, *args):
            super().__init__(*args)
            fleets.append(self)
            self.moments = []

        def cameras(self):
            true = super().cameras()
            self.moments.append((true, self.estimated_cameras()))
            return true

    observe = CameraTracker.observe

    def recording_observe(self, frame, time, camera, *rest):
        if self.camera_id in ("drone1", "drone2"):
            used.append((self.camera_id, camera))
        return observe(self, frame, time, camera, *rest)

    monkeypatch.setattr(pipeline, "InProcessFleet", Recording)
    monkeypatch.setattr(CameraTracker, "observe", recording_observe)
    run_scene(site, "collaborative", 3, frames, drones=2, policy="hover")
    return used, fleets[0].moments


def _pose(camera):
    return np.concatenate([camera.rotation.ravel(), camera.position])


def test_a_drones_tracker_places_detections_with_its_estimated_pose(monkeypatch):
    used, moments = _tracked_cameras(monkeypatch, load_site("street-busy"))
    assert len(used) == 2 * len(moments) == 24
    for k, (drone, camera) in enumerate(used):
        true, estimated = (moment[drone] for moment in moments[k // 2])
        assert np.array_equal(_pose(camera), _pose(estimated))
        assert not np.allclose(_pose(camera), _pose(true), atol=1e-3)


def test_with_an_exact_estimate_a_drones_tracker_has_the_true_pose(monkeypatch):
    used, moments = _tracked_cameras(monkeypatch, with_exact_estimate(load_site("street-busy")))
    assert len(used) == 2 * len(moments) == 24
    for k, (drone, camera) in enumerate(used):
        assert np.array_equal(_pose(camera), _pose(moments[k // 2][0][drone]))


def test_the_drone_agent_ignores_the_pose_in_its_sensor_frames():
    # the same detections sent with two different poses: the drone's agent places them
    # where its telemetry says it is, so its estimates are the same
    from camera_agent.agent import CameraAgent
    from protocol import decode_estimates, encode_sensor
    from sim_bridge.publisher import sensor_message
    from sim_bridge.world import World

    site = load_site("street-busy")
    spec = site.drones[0]
    here = (np.array([30.0, 10.0, 10.0]), 20.0)
    world = World(site, 0, 5, [spec.id])
    frames = [world.step({spec.id: spec.model(*here)})[1][spec.id] for _ in range(5)]
    elsewhere = spec.model(np.array([60.0, 20.0, 12.0]), -70.0)

    class Collect:
        def __init__(self):
            self.sent = []

        def put(self, data):
            self.sent.append(data)

    def estimates(pose_in_message):
        agent = CameraAgent(site, spec.id, None, own_pose=lambda: here)
        out = Collect()
        for f in frames:
            agent._cycle(encode_sensor(sensor_message(f, pose_in_message)), Collect(), out)
        return [decode_estimates(data) for data in out.sent]

    honest, off = estimates(None), estimates(elsewhere)
    assert len(honest) == 5 and sum(len(e.ids) for e in honest) > 0
    for a, b in zip(honest, off):
        assert np.array_equal(a.x, b.x) and np.array_equal(a.global_ids, b.global_ids)


def test_a_drone_cannot_track_without_its_flight():
    from camera_agent.agent import CameraAgent
    from sim_bridge.site import SiteError
    with pytest.raises(SiteError, match="flight telemetry"):
        CameraAgent(load_site("street-busy"), "drone1", None)


def test_in_process_and_mesh_drones_assume_the_same_pose_uncertainty(monkeypatch):
    # each tracker's R assumes what its own camera is: a drone unsure of its pose by
    # the site's [measurement_noise] figures, a static camera calibrated; the mesh
    # drone agent's tracker assumes what the in-process one does
    from camera_agent.agent import CameraAgent
    from camera_agent.manager import CameraTracker
    site = load_site("street-busy")
    assumed = {}
    observe = CameraTracker.observe

    def recording_observe(self, *args):
        assumed[self.camera_id] = self.noise
        return observe(self, *args)

    monkeypatch.setattr(CameraTracker, "observe", recording_observe)
    run_scene(site, "collaborative", 0, 2, drones=2, policy="hover")
    drones, cameras = ["drone1", "drone2"], [c.id for c in site.cameras]
    assert sorted(assumed) == sorted(cameras + drones)
    for c in cameras:
        assert assumed[c].pose_position_std_m == assumed[c].pose_yaw_std_deg == 0.0
    for d in drones:
        assert assumed[d].pose_position_std_m > 0 and assumed[d].pose_yaw_std_deg > 0
        agent = CameraAgent(site, d, None, own_pose=lambda: (np.zeros(3), 0.0))
        assert agent.tracker.noise == assumed[d] == site.tracker_noise(d)


def test_the_agent_flies_an_ardupilot_through_mavproxy_asking_for_its_own_telemetry(tmp_path):
    """MAVProxy (a MAVLink router and ground station, PyPI's ``mavproxy``) between the
    drone agent and an ArduPilot-style autopilot, told not to ask for telemetry itself
    (``--streamrate -1``): the agent's own requests travel through it, the vehicle gets
    healthy, takes off and reaches a viewpoint."""
    mavproxy = [sys.executable, "-m", "MAVProxy.mavproxy"]
    if subprocess.run([*mavproxy, "--help"], capture_output=True).returncode != 0:
        pytest.fail("MAVProxy is missing: pip install -e '.[test]'")
    vehicle = Vehicle.from_site(SITE, "drone1")
    ep = AutopilotEndpoint("drone1", vehicle, "ardupilot", 0)
    ep.start()
    port = free_port()
    router = subprocess.Popen(
        [*mavproxy, f"--master=tcp:127.0.0.1:{ep.port}", f"--out=tcpin:127.0.0.1:{port}",
         "--streamrate=-1", "--daemon", "--non-interactive", "--default-modules=",
         f"--state-basedir={tmp_path}"], cwd=tmp_path, stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    link = None
    try:
        link = FlightLink(f"tcp:127.0.0.1:{port}")
        f = Flight(SITE, "drone1", link)
        said = []
        f.take_off(progress=said.append, health_timeout_s=60)
        viewpoint = np.array([9.0, 15.0, 6.0, 45.0])
        goto(f, viewpoint, timeout_s=60)
        assert math.dist(ep.flight_state().position, viewpoint[:3]) <= 0.5
        assert any("vehicle healthy" in s for s in said)
    finally:
        if link is not None:
            link.close()
        router.terminate()
        router.wait(10)
        ep.stop()
