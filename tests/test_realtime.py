"""Time-consistent fusion (docs/time.md): delayed information, stamps, refusals, and the
simulator as a real-time world."""

import copy
from dataclasses import replace

import numpy as np
import pytest

from camera_agent.kalman import (delayed_information, information_form,
                                 kalman_consensus_update, predict, process_noise,
                                 transition_matrix)
from camera_agent.manager import CameraTracker
from camera_agent.tracks import TrackerConfig
from protocol import TrackerMessage
from services.pipeline import run_scene
from services.realtime import RealTime, run_realtime
from sim_bridge.clocks import CameraClock
from sim_bridge.site import load_site
from sim_bridge.world import World, at_instant, between
from site_files import assert_site_error, street_variant

ACCEL, SHAPE = 1.0, 0.01


def _random_case(rng, n=4):
    x = rng.normal(size=(n, 7))
    L = rng.normal(size=(n, 7, 7))
    P = L @ L.transpose(0, 2, 1) + np.eye(7)
    Lr = rng.normal(size=(n, 5, 5))
    R = 0.1 * Lr @ Lr.transpose(0, 2, 1) + 0.05 * np.eye(5)
    u, U = information_form(rng.normal(size=(n, 5)), R)
    return x, P, u, U


def _fuse(x, P, u, U):
    return kalman_consensus_update(x, P, u, U, np.zeros_like(x))


def _predict(x, P, dt):
    return predict(x, P, transition_matrix(dt), process_noise(dt, ACCEL, SHAPE))


def test_delayed_information_equals_fusing_then_predicting():
    """Information measured 200 ms ago, fused now, gives what fusing it then and
    predicting gives."""
    x, P, u, U = _random_case(np.random.default_rng(0))
    then = _predict(*_fuse(x, P, u, U), 0.2)
    u_now, U_now = delayed_information(u, U, x, P, np.zeros(4), np.full(4, 0.2), ACCEL, SHAPE)
    now = _fuse(*_predict(x, P, 0.2), u_now, U_now)
    np.testing.assert_allclose(now[0], then[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(now[1], then[1], rtol=0, atol=1e-9)


def test_delayed_information_within_the_interval_beats_fusing_it_as_current():
    """Measured between the tracker's previous cycle and now: the alignment lands near
    fuse-at-its-time-then-predict (not exactly: the process noise is discrete per
    step), and far nearer than fusing the information as if measured now."""
    x, P, u, U = _random_case(np.random.default_rng(1))
    P = P * 0.05
    exact = _predict(*_fuse(*_predict(x, P, 0.1), u, U), 0.2)
    prior = _predict(x, P, 0.3)
    u_now, U_now = delayed_information(u, U, x, P, np.full(4, 0.1), np.full(4, 0.2),
                                       ACCEL, SHAPE)
    aligned = _fuse(*prior, u_now, U_now)[0]
    naive = _fuse(*prior, u, U)[0]
    assert np.abs(aligned - exact[0]).max() < 0.25 * np.abs(naive - exact[0]).max()


def test_zero_lag_is_left_as_it_is():
    x, P, u, U = _random_case(np.random.default_rng(2))
    u_now, U_now = delayed_information(u, U, x, P, np.zeros(4), np.zeros(4), ACCEL, SHAPE)
    assert np.array_equal(u_now, u) and np.array_equal(U_now, U)


def test_transition_and_noise_batch_over_intervals():
    dts = np.array([0.1, 0.25, -0.3])
    F, Q = transition_matrix(dts), process_noise(dts, ACCEL, SHAPE)
    for k, dt in enumerate(dts):
        assert np.array_equal(F[k], transition_matrix(float(dt)))
        assert np.array_equal(Q[k], process_noise(float(dt), ACCEL, SHAPE))


# -- the tracker: a neighbour's message fused at another instant ----------------------
NICE = np.array([1.5, 2.0, 0.0, 0.5, 1.75, 0.5, -0.25])  # exact in float32


def _tracker_with_one_person() -> CameraTracker:
    """Camera a holding one confirmed tracker at t = 0.25 at the state NICE (a value
    float32 carries exactly, so a neighbour's message can repeat it bit for bit)."""
    a = CameraTracker("a", TrackerConfig(), feature_dim=4)
    tracks = a.tracks
    tracks.predict(0, 0.0)
    tracks.add(NICE[None].copy(), np.diag([0.3, 0.3, 0.05, 0.05, 0.05, 0.5, 0.5])[None] ** 2,
               confirmed=True)
    a.fuse([])
    a.tracks.predict(1, 0.25)
    a.tracks.x = NICE[None].copy()
    return a


def _message_from_b(a: CameraTracker, stamp: float) -> TrackerMessage:
    """Neighbour b's message at ``stamp``: its tracker where a's is, and a detection of
    the person 20 cm off."""
    z = (NICE[:5] + [0.2, -0.1, 0.0, 0.0, 0.0])[None]
    u, U = information_form(z, np.diag([0.04, 0.04, 0.01, 0.01, 0.01])[None])
    return TrackerMessage(
        sender="b", frame=1, stamp=stamp, ids=np.array([7]), global_ids=a.tracks.global_ids,
        births=np.array([0]), predictions=a.tracks.x.astype(np.float32),
        info_vectors=u.astype(np.float32), info_matrices=U.astype(np.float32),
        misses=np.array([0], dtype=np.int32), confirmed=np.array([True]))


def _cycle(tracker: CameraTracker, frame: int, t: float, messages) -> None:
    tracker.observe(frame, t, _camera(), np.zeros((0, 4)), np.zeros(0), np.zeros((0, 4)))
    tracker.fuse(messages)


def _camera():
    return load_site("street").camera_models()["cam1"]


def test_message_from_200_ms_ago_fused_now_equals_fused_then_and_predicted():
    a = _tracker_with_one_person()
    msg = _message_from_b(a, 0.25)
    then = copy.deepcopy(a)
    then.fuse([msg])                     # fused at its own time ...
    _cycle(then, 2, 0.45, [])            # ... and predicted
    now = copy.deepcopy(a)
    now.fuse([])
    _cycle(now, 2, 0.45, [msg])          # fused 200 ms late
    assert now.tracks.time == then.tracks.time == 0.45
    np.testing.assert_allclose(now.tracks.x, then.tracks.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(now.tracks.P, then.tracks.P, rtol=0, atol=1e-9)
    # without the alignment the same message pulls the tracker to where the person was
    naive = copy.deepcopy(a)
    naive.align_time = False
    naive.fuse([])
    _cycle(naive, 2, 0.45, [msg])
    assert np.abs(naive.tracks.x - then.tracks.x).max() > 1e-3


def test_an_out_of_order_message_is_refused_and_never_moves_the_state_back():
    a = _tracker_with_one_person()
    a.fuse([_message_from_b(a, 0.25)])
    _cycle(a, 2, 0.5, [])
    before = a.tracks.x.copy(), a.tracks.P.copy()
    reference = copy.deepcopy(a)
    _cycle(a, 3, 0.75, [_message_from_b(a, 0.2)])   # older than the one fused
    _cycle(reference, 3, 0.75, [])
    assert a.refused["b"]["out of order"] == 1
    assert a.tracks.time == 0.75
    np.testing.assert_array_equal(a.tracks.x, reference.tracks.x)
    assert not np.array_equal(a.tracks.x, before[0])  # it did predict on


@pytest.mark.parametrize("stamp, reason", [(0.25 + 0.4, "future"), (0.25 - 1.5, "stale")])
def test_messages_beyond_the_clock_tolerance_or_the_retention_are_refused(stamp, reason):
    a = _tracker_with_one_person()
    reference = copy.deepcopy(a)
    a.fuse([_message_from_b(a, stamp)])
    reference.fuse([])
    assert dict(a.refused["b"]) == {reason: 1}
    np.testing.assert_array_equal(a.tracks.x, reference.tracks.x)


def test_a_faster_neighbours_earlier_messages_add_their_information():
    """Two messages of one neighbour in one cycle: both measurements count."""
    a = _tracker_with_one_person()
    one = copy.deepcopy(a)
    two = copy.deepcopy(a)
    one.fuse([_message_from_b(a, 0.25)])
    two.fuse([_message_from_b(a, 0.15), _message_from_b(a, 0.25)])
    assert np.trace(two.tracks.P[0, :2, :2]) < np.trace(one.tracks.P[0, :2, :2])
    assert not two.refused


# -- the simulator as a real-time world ------------------------------------------------
def test_camera_clock_captures_and_reads():
    clock = CameraClock(10.0, phase_s=0.05, offset_s=0.01, drift=1e-4)
    np.testing.assert_allclose(clock.captures(0.0, 0.3), [0.05, 0.15, 0.25])
    assert clock.read(100.0) == pytest.approx(100.0 * 1.0001 + 0.01)


def test_between_interpolates_the_people_in_both_frames():
    site = load_site("street")
    world = World(site, 0, 3)
    a, b = world.advance(), world.advance()
    mid = between(a, b, 0.5)
    common = np.intersect1d(a.ids, b.ids)
    for i in common:
        pa, pb = a.positions[a.ids == i][0], b.positions[b.ids == i][0]
        np.testing.assert_allclose(mid.positions[mid.ids == i][0], 0.5 * (pa + pb))
    assert mid.time == pytest.approx(0.5 * (a.time + b.time))
    assert between(a, b, 0.0) is a
    assert at_instant(a, b, b.time) is b and at_instant(b, b, b.time) is b
    np.testing.assert_array_equal(at_instant(a, b, 0.5 * (a.time + b.time)).positions,
                                  mid.positions)


def test_synchronous_timing_is_run_to_the_digit():
    site = load_site("street-busy")
    sync = run_scene(site, "collaborative", 3, 30)
    real = run_realtime(site, 3, 30)
    assert real.metrics == sync.metrics


def test_alignment_pays_with_delays_offsets_and_mixed_rates():
    """100 ms +- 20 ms links, +-10 ms clocks, 4 and 10 Hz cameras (seed 0, 120
    frames): the aligned network stays near the frame-synchronous one and beats the
    same run fusing every message as current."""
    site = load_site("street-busy")
    timing = RealTime.of_site(site, 100, 20).unsynchronised(0, (4.0, 10.0), 10.0)
    sync = run_scene(site, "collaborative", 0, 120).metrics["ground_plane"]
    aligned = run_realtime(site, 0, 120, timing)
    naive = run_realtime(site, 0, 120, replace(timing, align_time=False))
    a, n = aligned.metrics["ground_plane"], naive.metrics["ground_plane"]
    assert a["mota"] > sync["mota"] - 3.0
    assert a["mota"] > n["mota"] + 1.0
    assert aligned.realtime["captures"]["cam2"] > 2 * aligned.realtime["captures"]["cam1"]
    assert 150 < aligned.realtime["message_age_ms"]["mean"] < 300


@pytest.mark.parametrize("body, key, reason", [
    ("[mesh]\njitter_ms = -5\n", "mesh.jitter_ms", "greater than or equal to 0"),
    ("[mesh]\ndelay_ms = 1e9\n", "mesh.delay_ms", "less than or equal to 60000"),
])
def test_site_link_timing_is_checked(tmp_path, body, key, reason):
    assert_site_error(street_variant(tmp_path, body), key, reason)


def test_site_camera_clocks_are_read(tmp_path):
    site = load_site("street")
    cams = [c.model_copy(update={"rate_hz": 10.0, "phase_ms": 30.0, "clock_offset_ms": -5.0})
            for c in site.cameras]
    timing = RealTime.of_site(site.model_copy(update={"cameras": cams}), 50, 5)
    assert timing.clocks["cam1"] == CameraClock(10.0, 0.03, -0.005, 0.0)
    assert (timing.delay_s, timing.jitter_s) == (0.05, 0.005)


def test_the_managers_gate_widens_for_a_neighbours_state_brought_from_the_past():
    """A neighbour's state captured 250 ms ago and predicted to now is less certain
    than one of now: the statistical gate measures the same difference in fewer
    standard deviations; at lag 0 it is the gate of the frame-synchronous network."""
    a = _tracker_with_one_person()
    theirs = a.tracks.x + [0.4, 0.0, 0, 0, 0, 0.3, 0.0]
    _, now = a._state_distance(np.array([0]), theirs, 0.0)
    _, late = a._state_distance(np.array([0]), theirs, 0.25)
    assert late[0, 0] < now[0, 0]


def test_refused_messages_read_as_one_line():
    from camera_agent.manager import refused_summary
    assert refused_summary({}) == ""
    assert refused_summary({"cam3": {"stale": 2}, "cam2": {"future": 1, "stale": 0}}) == \
        "cam2 1 future, cam3 2 stale"


def test_up_in_real_time_over_jittery_links_tracks(tmp_path):
    """`up --realtime` with delayed, jittery links, a camera whose clock is 20 ms ahead
    and one capturing at 10 Hz 30 ms after the others: separate processes on the clock,
    each fusing what has arrived, scored by the estimates' stamps; the run completes,
    the fast camera observed about 2.5 times as many frames, and the network tracks (a
    floor, not a figure: real time on a loaded machine)."""
    import json
    import re
    import subprocess
    import sys
    timing = {"cam1": "clock_offset_ms = 20.0\n", "cam2": "rate_hz = 10.0\nphase_ms = 30.0\n"}
    cameras = "".join(
        f'[[cameras]]\nid = "{c.id}"\nposition = {list(c.position)}\nyaw_deg = {c.yaw_deg}\n'
        f'pitch_deg = {c.pitch_deg}\nwidth = {c.width}\nheight = {c.height}\n'
        f'hfov_deg = {c.hfov_deg}\n{timing.get(c.id, "")}'
        for c in load_site("street-sparse").cameras)
    site = tmp_path / "rt.toml"
    site.write_text('base = "street-sparse"\n' + cameras)
    assert load_site(site).cameras[1].rate_hz == 10.0
    out, logs = tmp_path / "rt.json", tmp_path / "logs"
    done = subprocess.run([sys.executable, "-m", "services.cli", "up", str(site), "--realtime",
                           "--frames", "24", "--delay-ms", "50", "--jitter-ms", "10",
                           "--json", str(out), "--logs", str(logs)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["frames"] == 24
    assert data["tracking"]["ground_plane"]["mota"] > 50
    last = {cam: int(re.search(r"done at frame (\d+)", (logs / f"{cam}.log").read_text())[1])
            for cam in ("cam1", "cam2")}
    assert last["cam1"] <= 23 and last["cam2"] >= 50
