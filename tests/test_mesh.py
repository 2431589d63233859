"""The mesh end to end: a real Zenoh router and real agent processes on loopback."""

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from protocol import (ControlMessage, EstimatesMessage, TrackerMessage, TruthMessage,
                      decode_sensor, encode, encode_control, encode_estimates, encode_sensor,
                      encode_truth, estimates_origin, keys)
from services.evaluate import END_SETTLE_S, EVALUATOR_ID, MeshEvaluator
from services.mesh import MeshSettings, Stop, open_session, resolve_settings
from services.status import agent_status
from services.up import free_port, wait_for_port
from sim_bridge.publisher import SENSOR_RESEND_S, sensor_message, wait_for_subscribers
from sim_bridge.site import load_site
from sim_bridge.world import World

from processes import ommatidia, stop


@pytest.fixture
def router():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = ommatidia("router", "--listen", endpoint)
    assert wait_for_port(port, proc, 20), "router did not come up"
    yield endpoint
    proc.send_signal(signal.SIGTERM)
    proc.wait(10)


def wait_alive(endpoint, site, ids, timeout=30):
    session = open_session(MeshSettings(connect=(endpoint,)))
    try:
        give_up = time.monotonic() + timeout
        while time.monotonic() < give_up:
            rows = agent_status(session, site, 1.0)
            if set(ids) <= {r["id"] for r in rows}:
                return rows
            time.sleep(0.2)
        raise AssertionError(f"agents {ids} not up")
    finally:
        session.close()


def mesh_trouble(logs):
    """What the processes of an `up` run logged that would make its numbers differ from
    `ommatidia run`'s: a message past its deadline (and how late it came, if it did), an
    observation longer than it, a frame resent or never reported."""
    return [line for p in sorted(logs.glob("*.log")) for line in p.read_text().splitlines()
            if re.search(r"fused without|after the deadline|longer than|no report", line)]


def test_up_reproduces_run_exactly(tmp_path):
    logs = tmp_path / "logs"
    mesh = subprocess.run([sys.executable, "-m", "services.cli", "up", "street-sparse",
                           "--frames", "60", "--seed", "2", "--json", str(tmp_path / "up.json"),
                           "--logs", str(logs)],
                          capture_output=True, text=True, timeout=240)
    assert mesh.returncode == 0, mesh.stderr[-3000:]
    # it says where its router is, and how to look at the run from another terminal
    assert re.search(r"up: router on (tcp/127\.0\.0\.1:\d+) \(`ommatidia status --connect "
                     r"\1`\)", mesh.stderr), mesh.stderr[-3000:]
    local = subprocess.run([sys.executable, "-m", "services.cli", "run", "street-sparse",
                            "--frames", "60", "--seed", "2", "--json",
                            str(tmp_path / "run.json"), "--plot", "none", "--quiet"],
                           capture_output=True, text=True, timeout=240)
    assert local.returncode == 0, local.stderr
    a = json.loads((tmp_path / "up.json").read_text())
    b = json.loads((tmp_path / "run.json").read_text())
    assert a["frames"] == b["frames"] == 60 and a["seed"] == 2
    assert a["tracking"] == b["tracking"], mesh_trouble(logs)


def test_up_static_baseline_reproduces_run_with_its_classification(tmp_path):
    # five camera processes classify and swap beliefs with their ring neighbours over the
    # router; frame-synchronous, they score what the in-process run scores, to the bit
    flags = ["street-busy", "--static-baseline", "--frames", "40"]
    logs = tmp_path / "logs"
    mesh = subprocess.run([sys.executable, "-m", "services.cli", "up", *flags, "--json",
                           str(tmp_path / "up.json"), "--logs", str(logs)],
                          capture_output=True, text=True, timeout=240)
    assert mesh.returncode == 0, mesh.stderr[-3000:]
    assert "5 camera agents" in mesh.stderr
    assert {p.stem for p in logs.glob("*.log")} == {"router", "sim", "cam1", "cam2", "cam3",
                                                   "cam4", "cam5"}
    late = mesh_trouble(logs)
    local = subprocess.run([sys.executable, "-m", "services.cli", "run", *flags, "--json",
                            str(tmp_path / "run.json"), "--plot", "none", "--quiet"],
                           capture_output=True, text=True, timeout=240)
    assert local.returncode == 0, local.stderr
    a = json.loads((tmp_path / "up.json").read_text())
    b = json.loads((tmp_path / "run.json").read_text())
    assert a["tracking"] == b["tracking"], late
    assert a["classification"] == b["classification"], late
    assert a["classification"]["policy"] == "static"
    assert a["classification"]["tc"] > 0  # some fronts are seen within 10 s


def test_up_flies_drones_that_join_the_tracking(tmp_path):
    # the simulator serves both drones' autopilots; two `ommatidia drone` processes take
    # off and track on the mesh while the sequence runs (no faster than real time); the
    # sequence starts once both are up, so they report every frame
    mesh = subprocess.run([sys.executable, "-m", "services.cli", "up", "street-busy",
                           "--drones", "2", "--frames", "24", "--json",
                           str(tmp_path / "up.json")],
                          capture_output=True, text=True, timeout=240)
    assert mesh.returncode == 0, mesh.stderr[-3000:]
    assert "2 drone agents" in mesh.stderr
    record = json.loads((tmp_path / "up.json").read_text())
    assert record["frames"] == 24 and not record["interrupted"]
    reported = record["drones"]["frames_reported"]
    assert reported == {"drone1": 24, "drone2": 24}
    assert record["tracking"]["ground_plane"]["mota"] > 50.0
    # they classify on board (the learned policy by default) and the evaluator scores
    # their beliefs
    c = record["classification"]
    assert c["policy"] == "learned" and set(c["per_camera"]) == {"drone1", "drone2"}
    assert 0 <= c["p"] <= c["tc"] <= 100


def test_agents_hear_only_their_neighbours_and_survive_bad_bytes(router):
    # cam1's only neighbour in the street's chain is cam2; cam3 is two hops away.
    cam1 = ommatidia("camera", "street-sparse", "--id", "cam1", "--connect", router)
    try:
        wait_alive(router, "street-sparse", ["cam1"])
        session = open_session(MeshSettings(connect=(router,)))
        try:
            for sender in ("cam2", "cam3"):
                msg = TrackerMessage.empty(sender, 0, 0.0)
                session.put(keys.tracks("street-sparse", sender), encode(msg))
            session.put(keys.tracks("street-sparse", "cam2"), b"\x93garbage")
            # a message whose sender is not the key's owner is refused too, and one from
            # the far future (it would sit in the inbox for ever)
            session.put(keys.tracks("street-sparse", "cam2"),
                        encode(TrackerMessage.empty("cam3", 1, 0.25)))
            session.put(keys.tracks("street-sparse", "cam2"),
                        encode(TrackerMessage.empty("cam2", 10**9, 0.25)))
            time.sleep(1.0)
            rows = agent_status(session, "street-sparse", 2.0)
        finally:
            session.close()
        info = next(r for r in rows if r["id"] == "cam1")
        assert info["role"] == "camera" and info["neighbours"] == ["cam2"]
        assert info["received"] == {"cam2": 1}
        assert info["dropped"] == 3
        assert cam1.poll() is None  # still running
    finally:
        stop(cam1)
    assert cam1.returncode == 0, cam1.stderr.read()


def test_a_classifying_camera_takes_evidence_only_from_its_ring_neighbours(router):
    import numpy as np
    from protocol import BeliefMessage, encode_belief

    # in street-sparse's static baseline cam1's ring neighbours are cam4 and cam2
    cam1 = ommatidia("camera", "street-sparse", "--id", "cam1", "--static-baseline",
                     "--connect", router)
    try:
        wait_alive(router, "street-sparse", ["cam1"])
        session = open_session(MeshSettings(connect=(router,)))

        def belief(sender):
            return encode_belief(BeliefMessage(sender=sender, frame=0, ids=[7],
                                               log_evidence=np.zeros((1, 6))))
        try:
            for sender in ("cam2", "cam3", "cam4"):
                session.put(keys.belief("street-sparse", sender), belief(sender))
            session.put(keys.belief("street-sparse", "cam2"), belief("cam4"))  # spoofed
            session.put(keys.belief("street-sparse", "cam4"), b"\x93garbage")
            time.sleep(1.0)
            rows = agent_status(session, "street-sparse", 2.0)
        finally:
            session.close()
        info = next(r for r in rows if r["id"] == "cam1")
        assert info["beliefs_received"] == {"cam2": 1, "cam4": 1}  # never cam3's key
        assert info["dropped"] == 2
        assert cam1.poll() is None
    finally:
        stop(cam1)
    assert cam1.returncode == 0, cam1.stderr.read()


def test_a_camera_follows_the_drones_as_they_fly(router):
    # street: drone1's closest camera is cam1 at its start, cam3 at the far end.
    import numpy as np

    from protocol import PoseMessage, encode_pose
    cam1 = ommatidia("camera", "street-sparse", "--id", "cam1", "--connect", router)
    try:
        wait_alive(router, "street-sparse", ["cam1"])
        session = open_session(MeshSettings(connect=(router,)))
        try:
            def neighbours_after(position):
                pose = PoseMessage(sender="drone1", time=0.0, position=np.array(position),
                                   yaw_deg=0.0)
                give_up = time.monotonic() + 10
                while True:
                    session.put(keys.pose("street-sparse", "drone1"), encode_pose(pose))
                    time.sleep(0.3)
                    rows = agent_status(session, "street-sparse", 2.0)
                    found = next(r for r in rows if r["id"] == "cam1")["neighbours"]
                    if found != last[0] or time.monotonic() > give_up:
                        last[0] = found
                        return found

            last = [["cam2"]]
            assert neighbours_after([5.0, 13.5, 10.0]) == ["cam2", "drone1"]
            # Tracker messages from the drone now reach cam1; from drone2 (not a
            # neighbour of cam1) they do not.
            for sender in ("drone1", "drone2"):
                session.put(keys.tracks("street-sparse", sender),
                            encode(TrackerMessage.empty(sender, 0, 0.0)))
            time.sleep(0.5)
            info = next(r for r in agent_status(session, "street-sparse", 2.0)
                        if r["id"] == "cam1")
            assert info["received"] == {"drone1": 1}
            assert neighbours_after([92.0, 13.5, 10.0]) == ["cam2"]
        finally:
            session.close()
    finally:
        stop(cam1)
    assert cam1.returncode == 0, cam1.stderr.read()


def empty_report(sender, frame):
    """An agent's estimates for ``frame`` with nobody in them (what paces the simulator)."""
    return encode_estimates(EstimatesMessage(
        sender=sender, frame=frame, stamp=frame / 4.0, cycle_ms=1.0, ids=np.zeros(0, np.int64),
        global_ids=np.zeros(0, np.int64), x=np.zeros((0, 7)), P=np.zeros((0, 7, 7)),
        measured=np.zeros(0, bool), beliefs=np.zeros((0, 0))))


def test_a_missing_camera_never_blocks_the_others(router, tmp_path):
    # What holds however loaded the machine: the 50 ms deadline decides only whether a
    # late neighbour's tracks are fused, never whether a frame is reported, so the
    # assertions do not need every message in time (cam2's may miss cam1's deadline)
    env = {"OMMATIDIA_CONNECT": router}
    evaluator = ommatidia("evaluate", "street-sparse", "--json", str(tmp_path / "m.json"),
                          "--quiet", env=env)
    cams = [ommatidia("camera", "street-sparse", "--id", c, "--deadline-ms", "50", env=env)
            for c in ("cam1", "cam2")]  # cam3 never comes
    wait_alive(router, "street-sparse", ["cam1", "cam2", "evaluator"])
    session = open_session(MeshSettings(connect=(router,)))
    reported = []  # (camera, frame) of every report on the mesh
    sub = session.declare_subscriber(keys.all_estimates("street-sparse"), lambda s: reported.append(
        estimates_origin(s.payload.to_bytes())))
    # (the simulator paces on cam3 too, which never comes: 0.3 s a frame; a slow cam2
    # may fall out of its step, and still gets and reports every frame)
    sim = ommatidia("sim", "street-sparse", "--no-drones", "--frames", "20", "--wait-agents", "1",
                    "--step-timeout", "0.3", env=env)
    try:
        assert sim.wait(120) == 0, sim.stderr.read()
        assert evaluator.wait(60) == 0, evaluator.stderr.read()
    finally:
        sub.undeclare()
        session.close()
        stop(sim, evaluator, *cams)
    # the cameras whose neighbour is missing report every frame, once
    assert sorted(reported) == [(c, k) for c in ("cam1", "cam2") for k in range(20)]
    missed = {c: [line for line in cam.stderr.read().splitlines() if "fused without" in line]
              for c, cam in zip(("cam1", "cam2"), cams)}
    # cam1 (cam3 is not its neighbour) only ever misses cam2, when cam2 is late
    assert all(line.startswith("cam1: frame ") and line.endswith("the tracks of cam2 "
                                                                 "(deadline 50 ms)")
               for line in missed["cam1"]), missed
    # cam2 goes on without cam3 from frame 0 and says so once, not once a frame: again
    # only after a frame that cam1's tracks missed too (the missing set changed twice)
    assert missed["cam2"][0].startswith("cam2: frame 0: fused without the tracks of "), missed
    assert all("cam3 (deadline 50 ms)" in line for line in missed["cam2"]), missed
    alone = [line for line in missed["cam2"] if line.endswith("tracks of cam3 (deadline 50 ms)")]
    assert 1 <= len(alone) <= 1 + len(missed["cam2"]) - len(alone), missed
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["frames"] == 20
    per_cam = data["tracking"]["image_plane"]["per_camera"]
    assert per_cam["cam1"]["mota"] > 50 and per_cam["cam2"]["mota"] > 50
    assert per_cam["cam3"]["num_matches"] == 0


def sim_said(router, site, *flags):
    """What `ommatidia sim SITE --no-drones FLAGS` on ``router`` said, run to its end."""
    sim = ommatidia("sim", site, "--no-drones", *flags, env={"OMMATIDIA_CONNECT": router})
    try:
        assert sim.wait(120) == 0
    finally:
        stop(sim)
    return sim.stderr.read()


def test_the_first_frame_waits_for_the_cameras_subscriptions(router):
    # live cam1 and cam2, but only cam1 subscribed to its sensor frames: the simulator
    # waits for cam2's subscription (a token alone is not enough), then says so and
    # goes on; cam1 gets every frame from the first
    session = open_session(MeshSettings(connect=(router,)))
    frames = []
    try:
        sub = session.declare_subscriber(keys.sensor("street-sparse", "cam1"),
                                         lambda s: frames.append(s.payload.to_bytes()))
        tokens = [session.liveliness().declare_token(keys.agent("street-sparse", a))
                  for a in ("cam1", "cam2", "evaluator")]
        said = sim_said(router, "street-sparse", "--frames", "2", "--wait-agents", "1",
                        "--step-timeout", "0.2")
        for entity in [*tokens, sub]:
            entity.undeclare()
    finally:
        session.close()
    assert "starting without cam3" in said
    deaf = [line for line in said.splitlines() if "not subscribed" in line]
    assert deaf == ["sim: cam2 up but not subscribed to its sensor frames after 10 s; "
                    "starting anyway"]
    assert len(frames) == 2


def stand_in_cameras(router, site, lose, *sim_flags):
    """Run `ommatidia sim SITE` against stand-ins for its cameras that report each
    sensor frame they get, except the copies ``lose(camera, frame, copy)`` picks (copy
    0 is the first): (what the simulator said, the frames each camera got in order)."""
    cams = [c.id for c in load_site(site).cameras]
    got = {c: [] for c in cams}
    session = open_session(MeshSettings(connect=(router,)))
    try:
        reports = {c: session.declare_publisher(keys.estimates(site, c)) for c in cams}

        def on_sensor(cam):
            def take(sample):
                frame = decode_sensor(sample.payload.to_bytes()).frame
                if not lose(cam, frame, got[cam].count(frame)):
                    reports[cam].put(empty_report(cam, frame))
                got[cam].append(frame)
            return take

        subs = [session.declare_subscriber(keys.sensor(site, c), on_sensor(c)) for c in cams]
        tokens = [session.liveliness().declare_token(keys.agent(site, a))
                  for a in (*cams, EVALUATOR_ID)]
        said = sim_said(router, site, *sim_flags)
        for entity in [*tokens, *subs, *reports.values()]:
            entity.undeclare()
    finally:
        session.close()
    return said, got


def resent(said, frame):
    """Who the simulator said it sent ``frame`` again."""
    found = re.findall(rf"sim: frame {frame}: no report from (.*) after "
                       rf"{SENSOR_RESEND_S:.1f} s; sending the frame again", said)
    return [who.split(", ") for who in found]


def test_the_simulator_sends_a_frame_again_to_a_camera_that_missed_it(router):
    # the first copy of frame 0 to cam2 is "lost": the simulator hears nothing from cam2
    # for SENSOR_RESEND_S, sends it frame 0 again, and the sequence goes on with cam2's
    # report (without the resend it would wait out the 30 s step timeout)
    said, got = stand_in_cameras(router, "street-sparse",
                                 lambda cam, frame, copy: (cam, frame, copy) == ("cam2", 0, 0),
                                 "--frames", "3", "--step-timeout", "30")
    # (a stand-in slow under load may be sent its frame again too: only cam2 must be)
    assert resent(said, 0) and "cam2" in resent(said, 0)[0], said
    assert "going on" not in said, said
    # (a stand-in slow to answer under load may get a second copy too)
    assert got["cam2"][:2] == [0, 0] and all(sorted(set(f)) == [0, 1, 2] for f in got.values())


def test_the_simulator_resends_only_to_a_camera_in_step(router):
    # cam2 misses frame 0 altogether (as a camera that joins late would), then the first
    # copy of frame 1: not having reported frame 0, it is not sent frame 1 again (its
    # neighbours are done with it; it would track that frame alone), and it is in step
    # again from frame 2
    said, got = stand_in_cameras(
        router, "street-sparse",
        lambda cam, frame, copy: cam == "cam2" and (frame == 0 or (frame, copy) == (1, 0)),
        "--frames", "3", "--step-timeout", "2.5")
    assert "sim: frame 0: no report from cam2 within 2.5 s; going on" in said, said
    assert "sim: frame 1: no report from cam2 within 2.5 s; going on" in said, said
    # (the others, in step, may be sent a frame again when slow under load)
    assert not any("cam2" in who for who in resent(said, 1)), said
    assert got["cam2"].count(1) == 1, said
    assert not re.search(r"frame 2: no report from [^\n]*cam2", said), said


@contextlib.contextmanager
def fed_camera(router, site, cam_id, *flags):
    """A camera agent process on ``router`` that the test feeds sensor frames by hand:
    yields (a session, the camera's sensor publisher, the frames it has reported so far,
    the process); at the end, the run's end message after the last frame reported."""
    cam = ommatidia("camera", site.name, "--id", cam_id, *flags,
                    env={"OMMATIDIA_CONNECT": router})
    reported = []
    session = open_session(MeshSettings(connect=(router,)))
    try:
        wait_alive(router, site.name, [cam_id])
        sub = session.declare_subscriber(keys.estimates(site.name, cam_id),
                                         lambda s: reported.append(estimates_origin(
                                             s.payload.to_bytes())[1]))
        sensor = session.declare_publisher(keys.sensor(site.name, cam_id))
        assert wait_for_subscribers({cam_id: sensor}, 10, Stop()) == set()
        yield session, sensor, reported, cam
        session.put(keys.control(site.name), encode_control(ControlMessage(
            event="end", frames=max(reported, default=-1) + 1, seed=0)))
        assert cam.wait(30) == 0
        for entity in (sub, sensor):
            entity.undeclare()
    finally:
        session.close()
        stop(cam)


def test_a_camera_observes_a_resent_frame_once_and_says_how_late_a_neighbour_was(router):
    # the simulator's resend can reach an agent that had the frame after all: it must not
    # track the same detections twice (one report per frame, frames in order); and a
    # neighbour's message that misses the deadline but comes is logged with its lateness
    # (a lost one never is)
    from camera_agent.manager import CameraTracker
    site = load_site("street-sparse")
    world = World(site, seed=0, frames=2)
    steps = [world.step() for _ in range(2)]
    late_one = site.neighbours_of("cam1")[0]
    neighbour = CameraTracker(late_one)
    truth, sensed = steps[0]
    seen = sensed[late_one]
    neighbour.observe(truth.frame, truth.time, seen.camera, seen.boxes, seen.depth, seen.features)
    with fed_camera(router, site, "cam1", "--deadline-ms", "50") as (session, sensor,
                                                                     reported, cam):
        first, second = (encode_sensor(sensor_message(sensed["cam1"])) for _, sensed in steps)
        sensor.put(first)
        # the neighbour's frame-0 tracks go out once cam1 has reported frame 0: late
        # however slow the machine, not late by a race with the 50 ms deadline; so does
        # the resend of frame 0, to an agent that had it after all
        wait_for(lambda: 0 in reported, "cam1's report of frame 0")
        sensor.put(first)
        session.put(keys.tracks(site.name, late_one), encode(neighbour.outgoing()))
        wait_for(lambda: received(session, site, "cam1") == {late_one: 1}, "the late tracks")
        sensor.put(second)
        wait_for(lambda: 1 in reported, "cam1's report of frame 1")
    assert reported == [0, 1]
    said = cam.stderr.read()
    assert f"cam1: frame 0: fused without the tracks of {late_one} (deadline 50 ms)" in said
    came = re.findall(rf"cam1: frame 0: the tracks of {late_one} came (\d+) ms after the "
                      "deadline", said)
    assert len(came) == 1, said


def wait_for(condition, what, give_up_s=60):
    """Poll ``condition`` until it holds; a give-up (a minute), not a timing check."""
    give_up = time.monotonic() + give_up_s
    while not condition():
        assert time.monotonic() < give_up, f"no {what} after {give_up_s} s"
        time.sleep(0.05)


def received(session, site, agent):
    """The neighbour messages ``agent`` says it has received, by sender."""
    return next((r["received"] for r in agent_status(session, site.name, 2.0)
                 if r["id"] == agent), None)


def test_a_camera_restarted_mid_sequence_fuses_its_first_frame_with_its_neighbour(router):
    # cam1 (re)joins at frame 300: its neighbour's tracks for that frame are not "from the
    # future" although cam1 has observed nothing yet, so it fuses them (it used to refuse
    # them, 300 > -1 + 64, and track its first frame alone)
    from camera_agent.manager import CameraTracker
    site = load_site("street-sparse")
    truth, sensed = World(site, seed=0, frames=1).step()
    neighbour = site.neighbours_of("cam1")[0]
    tracker = CameraTracker(neighbour, site.tracker_config(), site.tracker_noise(),
                            site.sensor.appearance_dim)
    seen = sensed[neighbour]
    tracker.observe(300, truth.time, seen.camera, seen.boxes, seen.depth, seen.features)
    first = encode_sensor(sensor_message(sensed["cam1"]).model_copy(update={"frame": 300}))
    with fed_camera(router, site, "cam1", "--deadline-ms", "5000") as (session, sensor,
                                                                       reported, cam):
        sensor.put(first)
        time.sleep(0.2)
        session.put(keys.tracks(site.name, neighbour), encode(tracker.outgoing()))
        give_up = time.monotonic() + 20
        while not reported and time.monotonic() < give_up:
            time.sleep(0.05)
        info = next(r for r in agent_status(session, site.name, 2.0) if r["id"] == "cam1")
    said = cam.stderr.read()
    assert reported == [300], said
    assert info["received"] == {neighbour: 1} and info["dropped"] == 0, said
    assert "fused without" not in said and "dropped" not in said, said


@contextlib.contextmanager
def realtime_cam1(router):
    """A real-time camera agent cam1 of street-sparse, up, and a session beside it."""
    cam = ommatidia("camera", "street-sparse", "--id", "cam1", "--realtime",
                    env={"OMMATIDIA_CONNECT": router})
    try:
        wait_alive(router, "street-sparse", ["cam1"])
        session = open_session(MeshSettings(connect=(router,)))
        try:
            yield session
        finally:
            session.close()
    finally:
        stop(cam)


def cam1_status(session) -> dict:
    return next(r for r in agent_status(session, "street-sparse", 2.0) if r["id"] == "cam1")


def test_a_realtime_camera_takes_a_neighbour_whose_frames_run_ahead(router):
    # in real time each agent numbers its own frames (a video camera from its start):
    # a neighbour started earlier is thousands of frames "ahead", and must be heard
    with realtime_cam1(router) as session:
        session.put(keys.tracks("street-sparse", "cam2"),
                    encode(TrackerMessage.empty("cam2", 5000, 200.0)))
        time.sleep(1.0)
        info = cam1_status(session)
    assert info["received"] == {"cam2": 1} and info["dropped"] == 0


def test_a_realtime_camera_refuses_and_counts_messages_stamped_out_of_time(router):
    """A neighbour's message stamped further in the future than the clocks may differ,
    or older than the retention window, is refused, counted per neighbour and shown by
    `ommatidia status`; one in time is fused (docs/time.md)."""
    with realtime_cam1(router) as session:
        for stamp in (10.0 + 30.0, 10.0 - 5.0, 10.0 - 0.1):  # future, stale, in time
            session.put(keys.tracks("street-sparse", "cam2"),
                        encode(TrackerMessage.empty("cam2", 40, stamp)))
        time.sleep(0.5)
        _, sensed = World(load_site("street-sparse"), 0, 1).step()
        session.put(keys.sensor("street-sparse", "cam1"),
                    encode_sensor(sensor_message(sensed["cam1"], stamp=10.0)))
        give_up = time.monotonic() + 30
        while (info := cam1_status(session))["frame"] < 0 and time.monotonic() < give_up:
            time.sleep(0.2)
        res = subprocess.run([sys.executable, "-m", "services.cli", "status", "--connect",
                              router], capture_output=True, text=True, timeout=60)
    assert info["refused"] == {"cam2": {"future": 1, "stale": 1}}
    line = next(l for l in res.stdout.splitlines() if " cam1 " in l)
    assert "refused: cam2 1 future, cam2 1 stale" in line


def test_up_stops_everything_when_a_child_dies(tmp_path):
    log = tmp_path / "cam2.log"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "street-sparse",
                             "--port", str(free_port()), "--logs", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def children(pattern: str = "services.cli") -> list[int]:
        # this `up`'s own children only: another run on the machine has processes of
        # the same names
        out = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", pattern],
                             capture_output=True, text=True).stdout
        return [int(p) for p in out.split()]

    try:
        give_up = time.monotonic() + 60
        pid = None
        while pid is None and time.monotonic() < give_up:
            cams = children("services.cli camera street-sparse --id cam2")
            up = log.is_file() and "cam2: up" in log.read_text()
            pid = cams[0] if cams and up else None
            time.sleep(0.2)
        assert pid, "camera agent never started"
        time.sleep(1.0)
        spawned = children()
        os.kill(pid, signal.SIGKILL)
        code = proc.wait(60)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code != 0 and "cam2 exited" in err
    # its last output, from its log
    assert f"the last lines of {log}" in err and "cam2: up, neighbours cam1" in err
    time.sleep(0.5)
    left = [p for p in spawned if os.path.exists(f"/proc/{p}")
            and "services.cli" in Path(f"/proc/{p}/cmdline").read_text(errors="replace")]
    assert left == [], f"orphans: {left}"


def test_settings_come_from_flags_then_environment_then_site(monkeypatch):
    site = load_site("street")
    assert resolve_settings(site=site).connect == ("tcp/127.0.0.1:7447",)
    monkeypatch.setenv("OMMATIDIA_CONNECT", "tcp/127.0.0.1:1111,tcp/127.0.0.1:2222")
    assert resolve_settings(site=site).connect == ("tcp/127.0.0.1:1111", "tcp/127.0.0.1:2222")
    assert resolve_settings("tcp/127.0.0.1:3333", site=site).connect == ("tcp/127.0.0.1:3333",)
    monkeypatch.setenv("OMMATIDIA_MODE", "peer")
    assert resolve_settings(site=site).mode == "peer"
    assert resolve_settings(mode="client", site=site).mode == "client"


def test_no_router_is_a_clear_error():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    res = subprocess.run([sys.executable, "-m", "services.cli", "status", "--connect",
                          endpoint], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1
    assert res.stderr.strip() == (f"ommatidia: cannot join the mesh: no router at {endpoint}; "
                                  "start one with `ommatidia router` or point --connect at it")


def test_a_log_folder_that_cannot_be_made_is_a_clear_error(tmp_path):
    taken = tmp_path / "a-file"
    taken.write_text("not a folder")
    res = subprocess.run([sys.executable, "-m", "services.cli", "up", "street-sparse",
                          "--logs", str(taken / "logs")], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    assert f"--logs {taken / 'logs'}: cannot make the folder" in res.stderr
    assert "Traceback" not in res.stderr and "up: router" not in res.stderr


def test_keys_refuse_ids_that_would_break_the_key_space():
    assert keys.tracks("street", "cam1") == "ommatidia/street/tracks/cam1"
    with pytest.raises(ValueError, match="cannot be part of a key"):
        keys.tracks("street", "cam/1")
    with pytest.raises(ValueError):
        keys.sensor("st*", "cam1")


def test_tracker_messages_are_compact_on_real_data():
    from protocol import as_json_bytes
    from camera_agent.manager import CameraTracker
    site = load_site("street-busy")
    world = World(site, 0, 30)
    trackers = {c: CameraTracker(c) for c in world.cameras}
    packed = as_json = 0
    for _ in range(30):
        truth, sensed = world.step()
        for c, s in sensed.items():
            trackers[c].observe(truth.frame, truth.time, s.camera, s.boxes, s.depth, s.features)
        msgs = {c: t.outgoing() for c, t in trackers.items()}
        for m in msgs.values():
            if not m.appearance:  # appearance blobs would flatter the ratio
                packed += len(encode(m))
                as_json += len(as_json_bytes(m))
        for c, t in trackers.items():
            t.fuse([msgs[n] for n in site.neighbours_of(c)])
    assert as_json >= 3 * packed


def test_realtime_mode_runs_on_the_clock(router, tmp_path):
    env = {"OMMATIDIA_CONNECT": router}
    evaluator = ommatidia("evaluate", "street-sparse", "--json", str(tmp_path / "m.json"),
                          "--quiet", env=env)
    cams = [ommatidia("camera", "street-sparse", "--id", c, "--realtime", env=env)
            for c in ("cam1", "cam2", "cam3")]
    rows = wait_alive(router, "street-sparse", ["cam1", "cam2", "cam3", "evaluator"])
    assert {r["mode"] for r in rows if r["role"] == "camera"} == {"realtime"}
    started = time.monotonic()
    sim = ommatidia("sim", "street-sparse", "--no-drones", "--frames", "16", "--realtime", env=env)
    try:
        assert sim.wait(120) == 0, sim.stderr.read()
        # 16 frames at the site's 4 Hz: about 4 s, not as fast as the agents can go
        assert time.monotonic() - started >= 3.5
        assert evaluator.wait(60) == 0, evaluator.stderr.read()
    finally:
        stop(sim, evaluator, *cams)
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["frames"] == 16
    assert data["tracking"]["image_plane"]["median"]["mota"] > 50


def test_status_command_lists_live_agents(router):
    cam = ommatidia("camera", "street-sparse", "--id", "cam2", "--connect", router)
    try:
        wait_alive(router, "street-sparse", ["cam2"])
        res = subprocess.run([sys.executable, "-m", "services.cli", "status", "--connect",
                              router], capture_output=True, text=True, timeout=60)
    finally:
        stop(cam)
    assert res.returncode == 0, res.stderr
    line = next(l for l in res.stdout.splitlines() if " cam2 " in l)
    assert "camera" in line and "cam1, cam3" in line


def test_ctrl_c_on_up_scores_what_arrived_and_leaves_no_orphans(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "street-crowd",
                             "--json", str(tmp_path / "m.json")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    # Ctrl-C once the evaluator has scored a few frames (start-up time varies with the
    # machine's load), read from the progress line.
    scored = threading.Event()
    err: list[str] = []

    def watch():
        for chunk in iter(lambda: proc.stderr.read(64), ""):
            err.append(chunk)
            frames = re.findall(r"(\d+)/500 frames", "".join(err)[-400:])
            if frames and int(frames[-1]) >= 5:
                scored.set()

    reader = threading.Thread(target=watch, daemon=True)
    reader.start()
    try:
        assert scored.wait(120), "".join(err)[-2000:]
        # up's own children (router, evaluator, agents, simulator), not any other
        # ommatidia process that happens to run on the machine
        children = [int(p) for p in subprocess.run(["pgrep", "-P", str(proc.pid)],
                                                    capture_output=True, text=True).stdout.split()]
        assert len(children) >= 5
        proc.send_signal(signal.SIGINT)
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
        reader.join(5)
        proc.stdout.close()
        proc.stderr.close()
    assert code == 130, "".join(err)[-2000:]
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["interrupted"] is True and 0 < data["frames"] < 500
    time.sleep(0.5)

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        # an exited orphan is a zombie until init reaps it: that is gone too
        try:
            with open(f"/proc/{pid}/stat") as stat:
                return stat.read().split(")")[-1].split()[0] != "Z"
        except FileNotFoundError:  # reaped meanwhile
            return False

    left = [p for p in children if alive(p)]
    assert left == [], f"orphans: {left}"


def test_the_mesh_benchmark_measures_a_chain_of_cameras(tmp_path):
    from services.benchmark import chain_site, mesh_latency
    site = load_site(chain_site(4, tmp_path))
    assert [c.id for c in site.cameras] == ["cam1", "cam2", "cam3", "cam4"]
    assert site.neighbours_of("cam2") == ["cam1", "cam3"] and not site.baseline_cameras
    figures = mesh_latency(tmp_path / "street-4cams.toml", 12)
    assert figures["cameras"] == 4
    assert 0 < figures["median_ms"] <= figures["p95_ms"] and figures["in_process_ms"] > 0


def test_injected_loss_drops_what_an_agent_sends_its_neighbours_only(router):
    from protocol import encode_sensor
    from sim_bridge.publisher import sensor_message
    from sim_bridge.world import World
    cam2 = ommatidia("camera", "street-sparse", "--id", "cam2", "--connect", router,
                     "--loss", "1.0", "--deadline-ms", "50")
    try:
        wait_alive(router, "street-sparse", ["cam2"])
        session = open_session(MeshSettings(connect=(router,)))
        heard = {"tracks": 0, "estimates": 0}
        subs = [session.declare_subscriber(
            getattr(keys, kind)("street-sparse", "cam2"),
            lambda _s, kind=kind: heard.__setitem__(kind, heard[kind] + 1))
            for kind in heard]
        try:
            world = World(load_site("street-sparse"), 0, 3)
            for _ in range(3):
                _, sensed = world.step()
                session.put(keys.sensor("street-sparse", "cam2"),
                            encode_sensor(sensor_message(sensed["cam2"])))
                time.sleep(0.3)
            rows = agent_status(session, "street-sparse", 2.0)
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()
        info = next(r for r in rows if r["id"] == "cam2")
        assert info["frame"] == 2 and info["injected_losses"] == 3
        assert heard == {"tracks": 0, "estimates": 3}
    finally:
        stop(cam2)
    assert cam2.returncode == 0, cam2.stderr.read()


def test_the_evaluator_waits_for_drone_reports_that_follow_the_end_message(router):
    # The simulator paces on the drones' reports too, so they leave before its end
    # message; but messages from different publishers may arrive in any order, and
    # a drone's last report can land after the end (seen under CI load: 23 of 24).
    site = load_site("street-busy")
    drone = site.drones[0].id

    def one_frame_then_a_late_drone():
        wait_alive(router, site.name, [EVALUATOR_ID])
        session = open_session(MeshSettings(connect=(router,)))
        try:
            session.put(keys.truth(site.name), encode_truth(TruthMessage(
                frame=0, time=0.0, ids=np.zeros(0, np.int64), positions=np.zeros((0, 3)),
                velocities=np.zeros((0, 2)), headings=np.zeros(0), radii=np.zeros(0),
                heights=np.zeros(0), classes=np.zeros(0, np.int64))))
            for cam in site.cameras:
                session.put(keys.estimates(site.name, cam.id), empty_report(cam.id, 0))
            session.put(keys.control(site.name),
                        encode_control(ControlMessage(event="end", frames=1, seed=0)))
            time.sleep(0.5 * END_SETTLE_S)  # every static camera is in: complete
            session.put(keys.estimates(site.name, drone), empty_report(drone, 0))
            time.sleep(0.2)
        finally:
            session.close()

    sender = threading.Thread(target=one_frame_then_a_late_drone)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    sender.start()
    try:
        record = MeshEvaluator(site, MeshSettings(connect=(router,))).run(idle_timeout_s=20)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        sender.join(30)
    assert not record.interrupted and record.frames == 1
    assert record.drones == {"frames_reported": {d.id: int(d.id == drone) for d in site.drones}}
