"""The distributed tracker manager (sec. 4.3) and the lifecycle rules, on small
hand-made scenes with exact detections."""

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera
from camera_agent.manager import CameraTracker, CentralTracker
from camera_agent.measurement import SensorNoise
from camera_agent.tracks import TrackerConfig
from protocol import decode, encode

DT = 0.25
D = 16


def camera(x, y, yaw):
    return PinholeCamera.from_fov(1440, 900, 90.0, (x, y, 6.0), yaw, 20.0)


def features(ids):
    """One fixed unit appearance per person id (orthogonal: very distinct people)."""
    f = np.zeros((len(ids), D), np.float32)
    f[np.arange(len(ids)), np.asarray(ids, dtype=int) % D] = 1.0
    return f


def detections(cam, people):
    """Exact boxes and depths of the people (ids, xy) that are in front of ``cam``."""
    ids, xy = people[0], people[1]
    base = np.column_stack([xy, np.zeros(len(xy))])
    boxes, depth = cam.cylinder_boxes(base, np.full(len(xy), 0.6), np.full(len(xy), 1.8))
    seen = (depth > 0) & (boxes[:, 0] > 0) & (boxes[:, 2] < cam.width)
    return boxes[seen], depth[seen], features(np.asarray(ids)[seen])


def nothing():
    return np.zeros((0, 4)), np.zeros(0), np.zeros((0, D), np.float32)


def step(trackers, cams, graph, people, frame):
    """One frame of the whole network; ``people`` = (ids, xy, cameras that see them)."""
    for c, tr in trackers.items():
        seen = detections(cams[c], people) if c in people[2] else nothing()
        tr.observe(frame, frame * DT, cams[c], *seen)
    wire = {c: encode(tr.outgoing()) for c, tr in trackers.items()}
    for c, tr in trackers.items():
        tr.fuse([decode(wire[n]) for n in graph.get(c, [])])


def walk(start, velocity, frame):
    return np.asarray(start, float) + np.asarray(velocity, float) * frame * DT


def make(cam_ids, **config):
    cfg = TrackerConfig(**config)
    return {c: CameraTracker(c, cfg, feature_dim=D) for c in cam_ids}


def test_two_cameras_link_and_agree_on_one_consensus_id():
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    graph = {"a": ["b"], "b": ["a"]}
    trackers = make(cams)
    for k in range(12):
        people = ([7], walk([15, 1], [0.5, 0.0], k)[None], {"a", "b"})
        step(trackers, cams, graph, people, k)
    ea, eb = trackers["a"].estimates(), trackers["b"].estimates()
    assert len(ea.ids) == len(eb.ids) == 1
    assert ea.global_ids[0] == eb.global_ids[0]
    ta, tb = trackers["a"].tracks, trackers["b"].tracks
    assert ta.lookup[0]["b"] == tb.ids[0] and tb.lookup[0]["a"] == ta.ids[0]
    np.testing.assert_allclose(ea.x[0, :2], walk([15, 1], [0.5, 0], 11), atol=0.05)
    np.testing.assert_allclose(ea.x[0, 5:7], [0.5, 0.0], atol=0.1)


def test_a_chain_carries_a_person_seen_only_at_its_far_end():
    cams = {"c1": camera(0, 0, 0), "c2": camera(40, 0, 0), "c3": camera(80, 0, 0)}
    graph = {"c1": ["c2"], "c2": ["c1", "c3"], "c3": ["c2"]}
    trackers = make(cams)
    for k in range(30):
        people = ([3], walk([95, 2], [0.8, 0.3], k)[None], {"c3"})
        step(trackers, cams, graph, people, k)
    truth = walk([95, 2], [0.8, 0.3], 29)
    gids = set()
    for c, tr in trackers.items():
        est = tr.estimates()
        assert len(est.ids) == 1, c
        gids.add(int(est.global_ids[0]))
        # consensus (eq. 5) carries the estimate two hops with little lag
        assert np.linalg.norm(est.x[0, :2] - truth) < 0.6, c
    assert len(gids) == 1
    # c1 learned c3's id for the person through c2's look-up table
    assert trackers["c1"].tracks.lookup[0]["c3"] == trackers["c3"].tracks.ids[0]


def test_appearance_is_sent_once_and_seeds_the_neighbours_gallery():
    cams = {"a": camera(0, 0, 0), "b": camera(200, 0, 0)}
    trackers = make(cams)
    sent = []
    for k in range(4):
        people = ([5], walk([20, 0], [0.3, 0], k)[None], {"a"})
        for c, tr in trackers.items():
            tr.observe(k, k * DT, cams[c], *(detections(cams[c], people) if c == "a"
                                             else nothing()))
        msg = trackers["a"].outgoing()
        sent.append(msg)
        trackers["a"].fuse([])
        trackers["b"].fuse([decode(encode(msg))])
    announced = [m for m in sent if m.appearance]
    assert len(announced) == 1  # confirmed at the second frame, announced then only
    b = trackers["b"].tracks
    assert len(b) == 1 and b.gallery_valid[0].any()
    np.testing.assert_allclose(b.gallery[0][b.gallery_valid[0]][0], features([5])[0])


def test_galleries_travel_hop_by_hop_and_copies_are_not_measured():
    cams = {"c1": camera(0, 0, 0), "c2": camera(40, 0, 0), "c3": camera(80, 0, 0)}
    graph = {"c1": ["c2"], "c2": ["c1", "c3"], "c3": ["c2"]}
    trackers = make(cams)
    for k in range(8):
        step(trackers, cams, graph, ([3], walk([95, 2], [0.8, 0.3], k)[None], {"c3"}), k)
    c1 = trackers["c1"].tracks
    # c3 announces to c2 only; c2 relays its copy's gallery, so c1 can check appearance
    assert len(c1) == 1 and c1.gallery_valid[0].any()
    np.testing.assert_allclose(c1.gallery[0][c1.gallery_valid[0]][0], features([3])[0])
    # only c3 measured the person: the copies are reported, but as not measured
    assert [bool(trackers[c].estimates().measured[0]) for c in cams] == [False, False, True]


def test_a_new_neighbour_gets_every_gallery_again():
    cams = {"a": camera(0, 0, 0), "b": camera(0, 0, 0)}
    trackers = make(cams)
    person = lambda k: ([4], walk([20, 0], [0.3, 0], k)[None], {"b"})
    for k in range(5):  # b tracks the person and announces it to nobody
        step(trackers, cams, {}, person(k), k)
    assert not trackers["b"].outgoing().appearance  # announced already
    for k in range(5, 8):  # a drone flies in: a and b are neighbours from now on
        step(trackers, cams, {"a": ["b"], "b": ["a"]}, person(k), k)
    a = trackers["a"].tracks
    # a copied b's tracker on the first linked frame, without a gallery; b's next
    # message announced the gallery again and the copy took it
    assert len(a) == 1 and a.gallery_valid[0].any()
    assert a.global_ids[0] == trackers["b"].tracks.global_ids[0]
    # a message of a's that comes late once is no reason to send everything again
    step(trackers, cams, {"a": ["b"]}, person(8), 8)
    step(trackers, cams, {"a": ["b"], "b": ["a"]}, person(9), 9)
    assert not trackers["b"].outgoing().appearance


def test_a_tracker_that_lost_its_person_gives_up_the_id():
    cams = {"a": camera(0, 0, 0), "b": camera(0, 0, 0)}
    graph = {"a": ["b"], "b": ["a"]}
    trackers = make(cams)
    for k in range(6):
        step(trackers, cams, graph, ([2], walk([20, 0], [0.4, 0], k)[None], {"a", "b"}), k)
    a, b = trackers["a"].tracks, trackers["b"].tracks
    gid = int(b.global_ids[0])
    assert a.global_ids.tolist() == [gid]
    # A bad measurement threw a's tracker 5 m off and its links broke; from now on
    # only b sees the person.
    a.x[0, :2] += [0.0, 5.0]
    a.lookup[0] = {"a": int(a.ids[0])}
    b.lookup[0] = {"b": int(b.ids[0])}
    lost = int(a.ids[0])
    step(trackers, cams, graph, ([2], walk([20, 0], [0.4, 0], 6)[None], {"b"}), 6)
    assert lost not in a.ids
    # the person's id lives on at a, on a copy of b's tracker where the person is
    assert a.global_ids.tolist() == [gid]
    np.testing.assert_allclose(a.x[0, :2], walk([20, 0], [0.4, 0], 6), atol=0.3)


def test_a_copy_without_gallery_claims_only_near_detections():
    cfg = TrackerConfig()
    cams = {"a": camera(0, 0, 0)}
    for offset, claimed in ((0.5 * cfg.dtm_gate_m, True), (1.5 * cfg.dtm_gate_m, False)):
        tr = make(cams)["a"]
        tr.observe(0, 0.0, cams["a"], *nothing())
        # a neighbour's copy: huge covariance (consensus never shrinks it), no gallery
        P = np.diag([9.0, 9.0, 0.04, 0.04, 0.09, 2.0, 2.0])
        tr.tracks.add(np.array([[20.0, 0.0, 0.0, 0.6, 1.8, 0.0, 0.0]]), P[None],
                      confirmed=True)
        tr.observe(1, DT, cams["a"], *detections(cams["a"], ([8], np.array([[20.0 + offset, 0.0]]))))
        t = tr.tracks
        assert bool(t.misses[0] == 0) is claimed, offset
        assert len(t) == (1 if claimed else 2), offset  # else a new tentative tracker


def _two_looks(gate, strip_galleries=False):
    """a sees person 7, b person 8 walking 1.5 m beside (inside the manager's 2 m gate,
    outside the 1 m within which a neighbour's tracker is not copied),
    one camera each, for the two frames that confirm and first announce their trackers:
    whether a linked b's tracker to its own (the look-up table) and a's consensus ids."""
    cams = {"a": camera(0, 0, 0), "b": camera(0, 0, 0)}
    # the statistical gate alone keeps these apart (test below); off, so that
    # appearance has the say
    trackers = make(cams, dtm_appearance_gate=gate, dtm_gate_sigma=1e9)
    for k in range(2):
        for c, person, y in (("a", 7, 1.0), ("b", 8, 2.5)):
            seen = detections(cams[c], ([person], walk([15, y], [0.5, 0], k)[None]))
            trackers[c].observe(k, k * DT, cams[c], *seen)
        msg = decode(encode(trackers["b"].outgoing()))
        if strip_galleries:
            msg = msg.model_copy(update={"appearance": {}})
        trackers["a"].fuse([msg])
        trackers["b"].fuse([decode(encode(trackers["a"].outgoing()))])
    a, b = trackers["a"].tracks, trackers["b"].tracks
    own = list(a.ids).index(trackers["a"].detection_trackers[0])
    return a.lookup[own].get("b") == b.ids[0], set(a.global_ids.tolist())


def test_the_manager_gate_on_appearance_refuses_another_person():
    """Inside the 2 m gate appearance decides when it is gated (``dtm_appearance_gate``):
    b's person looks nothing like a's, so a copies b's tracker instead of linking it to
    its own (which would fuse two people under one id); the paper's ungated manager
    links them; a neighbour's tracker whose gallery never came is judged on geometry
    alone, as in the local association."""
    linked, gids = _two_looks(0.5)
    assert not linked and len(gids) == 2
    assert _two_looks(1.0)[0]
    assert _two_looks(0.5, strip_galleries=True)[0]


def test_announced_tentative_trackers_confirm_each_other_at_the_first_frame():
    """``announce_tentative``: two cameras detecting one person at the first frame link
    their tentative trackers and both report the person under one id at once (as the
    centralized filter would); without it nothing is reported before the second
    detection.  A false detection one camera alone makes is sent but never copied."""
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    graph = {"a": ["b"], "b": ["a"]}
    for announce in (True, False):
        trackers = make(cams, announce_tentative=announce)
        for c, tr in trackers.items():
            ids, xy = [7], walk([15, 1], [0.5, 0], 0)[None]
            if c == "a":  # and a false positive, far from anyone, only a sees
                ids, xy = [7, 9], np.vstack([xy, [[12.0, -6.0]]])
            tr.observe(0, 0.0, cams[c], *detections(cams[c], (ids, xy)))
        sent = {c: tr.outgoing() for c, tr in trackers.items()}
        assert len(sent["a"]) == (2 if announce else 0)
        if announce:
            assert not sent["a"].confirmed.any()
        for c, tr in trackers.items():
            tr.fuse([decode(encode(sent[n])) for n in graph[c]])
        ea, eb = trackers["a"].estimates(), trackers["b"].estimates()
        if not announce:
            assert len(ea.ids) == len(eb.ids) == 0
            continue
        assert len(ea.ids) == len(eb.ids) == 1
        assert ea.global_ids[0] == eb.global_ids[0]
        assert len(trackers["b"].tracks) == 1  # a's lone tentative tracker: not copied
        np.testing.assert_allclose(eb.x[0, :2], [15, 1], atol=0.3)


def test_a_tentative_trackers_gallery_goes_with_every_message_until_it_is_confirmed():
    """Neighbours keep no tentative tracker they could not link, so the gallery sent
    while it was tentative is lost to them: it goes again once it is confirmed (then
    once, sec. 4.3)."""
    cams = {"a": camera(0, 0, 0)}
    tr = make(cams, announce_tentative=True)["a"]
    announced = []
    for k in range(3):
        seen = detections(cams["a"], ([5], walk([20, 0], [0.3, 0], k)[None]))
        tr.observe(k, k * DT, cams["a"], *seen)
        msg = tr.outgoing()
        announced.append((bool(msg.confirmed[0]), bool(msg.appearance)))
        tr.fuse([])
    assert announced == [(False, True), (True, True), (True, False)]


def test_single_false_detection_never_becomes_a_reported_track():
    cams = {"a": camera(0, 0, 0)}
    trackers = make(cams)
    for k in range(6):
        xy = np.array([[20.0, 3.0]]) if k == 2 else np.zeros((0, 2))
        step(trackers, cams, {}, ([9] * len(xy), xy, {"a"}), k)
        assert len(trackers["a"].estimates().ids) == 0


def _reported_after_losing(hidden: bool, **config):
    """A person seen for frames 0-5 then lost, 20 m in front of the camera: either gone
    from an open view, or hidden (the camera's view of them blocked by someone nearer,
    whose own tracker is there all along).  Returns the lost person's reported frames
    since they were last seen and whether their tracker died in the end."""
    cfg = TrackerConfig(**config)
    cams = {"a": camera(0, 0, 0)}
    trackers = make(cams, **config)
    last_seen, reported = 5, []
    for k in range(last_seen + cfg.max_misses + 2):
        person = walk([20, 0], [0.4, 0], k)
        ids, xy = ([1], person[None]) if k <= last_seen else ([], np.zeros((0, 2)))
        if hidden:  # someone standing between the camera and the person
            ids, xy = ids + [2], np.vstack([xy, [[18.5, 0.0]]])
        step(trackers, cams, {}, (ids, xy, {"a"}), k)
        est = trackers["a"].estimates()
        lost = np.linalg.norm(est.x[:, :2] - person, axis=1) < 0.75
        if k > last_seen and lost.any():
            reported.append(k - last_seen)
    left = trackers["a"].tracks
    gone = not (np.linalg.norm(left.x[:, :2] - person, axis=1) < 0.75).any()
    return reported, gone


def test_a_hidden_person_is_reported_while_coasting_then_deleted():
    cfg = TrackerConfig()
    reported, gone = _reported_after_losing(hidden=True)
    assert reported == list(range(1, cfg.report_max_misses + 1))
    assert gone


def test_a_person_gone_from_an_open_view_stops_being_reported():
    """The camera sees where its tracker puts the person, unobstructed, and detects
    nobody there: after ``report_clear_misses`` such frames the tracker is no longer
    reported (it would walk on, on the last velocity, where nobody is), though it lives
    on until ``max_misses`` in case the person turns up; without the rule it is
    reported through the whole report window."""
    cfg = TrackerConfig()
    reported, gone = _reported_after_losing(hidden=False)
    assert reported == list(range(1, cfg.report_clear_misses))
    assert gone
    reported, _ = _reported_after_losing(hidden=False, report_clear_misses=10 ** 6)
    assert reported == list(range(1, cfg.report_max_misses + 1))


def test_a_tracker_on_one_detection_is_reported_only_in_its_frame_unless_linked():
    # confirm_hits 1: a lone detection is reported at once, but not while it coasts;
    # a second detection makes it a track that is reported through the window
    cams = {"a": camera(0, 0, 0)}
    # the person is missed in open view: the clear-view rule (test above) is off here
    trackers = make(cams, confirm_hits=1, report_max_misses=2, report_clear_misses=10 ** 6)
    seen_at = {0, 4, 5}
    reported = []
    for k in range(9):
        xy = walk([20, 0], [0.4, 0], k)[None] if k in seen_at else np.zeros((0, 2))
        step(trackers, cams, {}, ([1] * len(xy), xy, {"a"}), k)
        reported.append(len(trackers["a"].estimates().ids))
    assert reported == [1, 0, 0, 0, 1, 1, 1, 1, 0]
    # two cameras' first detections, linked: two sightings, reported while coasting
    cams = {"a": camera(0, 0, 0), "b": camera(40, 0, np.pi)}
    trackers = make(cams, confirm_hits=1, report_max_misses=2, report_clear_misses=10 ** 6)
    graph = {"a": ["b"], "b": ["a"]}
    reported = []
    for k in range(4):
        seen = {"a", "b"} if k == 0 else set()
        step(trackers, cams, graph, ([1], walk([20, 0], [0.4, 0], k)[None], seen), k)
        reported.append(len(trackers["a"].estimates().ids))
    assert reported == [1, 1, 1, 0]


def test_a_neighbours_copy_is_reported_while_its_neighbour_measures_it():
    # a copy never measured here is not a tracker "confirmed on one detection": it is
    # reported as its neighbour's support allows, coasting or not
    cams = {"a": camera(0, 0, 0), "b": camera(40, 0, np.pi)}
    trackers = make(cams, report_max_misses=2)
    graph = {"a": ["b"], "b": ["a"]}
    reported = []
    for k in range(8):
        seen = {"a"} if k <= 3 else set()  # a's tracker coasts from frame 4 on
        step(trackers, cams, graph, ([1], walk([20, 0], [0.4, 0], k)[None], seen), k)
        est = trackers["b"].estimates()
        assert not est.measured.any()
        reported.append(len(est.ids))
    assert trackers["b"].tracks.hits.tolist() == [1]  # the copy, never associated at b
    assert reported == [0, 1, 1, 1, 1, 1, 0, 0]


def test_duplicates_merge_but_side_by_side_people_do_not():
    cams = {"a": camera(0, 0, 0)}
    tr = make(cams)["a"]
    # Two people walking side by side, 0.7 m apart, same velocity, different looks.
    for k in range(10):
        xy = np.stack([walk([20, 0], [0.5, 0], k), walk([20, 0.7], [0.5, 0], k)])
        boxes, depth, _ = detections(cams["a"], ([1, 2], xy))
        tr.observe(k, k * DT, cams["a"], boxes, depth, features([1, 2]))
        tr.fuse([])
    assert len(tr.estimates().ids) == 2
    # A second tracker on person 1 (as a neighbour might create) is merged away.
    t = tr.tracks
    t.add(t.x[:1].copy(), t.P[:1].copy(), confirmed=True, gallery=t.gallery[:1].copy(),
          gallery_valid=t.gallery_valid[:1].copy(), lookups=[{"z": 4}])
    survivor = t.ids[0]
    t.lifecycle()
    assert len(t) == 2 and survivor in t.ids
    assert t.lookup[list(t.ids).index(survivor)]["z"] == 4


def test_an_id_held_by_another_local_tracker_is_not_adopted():
    cams = {"a": camera(0, 0, 0), "b": camera(0, 0, 0)}
    trackers = make(cams)
    for k in range(4):
        xy = np.stack([walk([20, -2], [0.4, 0], k), walk([20, 2], [0.4, 0], k)])
        for c, tr in trackers.items():
            boxes, depth, feats = detections(cams[c], ([1, 2], xy))
            tr.observe(k, k * DT, cams[c], boxes, depth, feats)
            tr.fuse([])
    a = trackers["a"].tracks
    # b's message claims a's first id for *both* of its trackers' people: a keeps
    # distinct ids for its two people whatever the neighbour says.
    msg = trackers["b"].outgoing()
    forged = msg.model_copy(update={"global_ids": np.full(len(msg.ids), a.global_ids[0]),
                                    "births": np.zeros(len(msg.ids), dtype=np.int64)})
    trackers["a"].observe(4, 4 * DT, cams["a"], *detections(cams["a"], ([1, 2], np.stack([
        walk([20, -2], [0.4, 0], 4), walk([20, 2], [0.4, 0], 4)]))))
    trackers["a"].fuse([forged])
    assert len(set(a.global_ids.tolist())) == len(a)


def test_centralized_filter_tracks_from_several_cameras_at_once():
    cams = [camera(0, 0, 0), camera(40, 0, 180)]
    central = CentralTracker(feature_dim=D)
    for k in range(10):
        xy = np.stack([walk([20, -2], [0.4, 0], k), walk([22, 3], [-0.4, 0.2], k)])
        central.step(k, k * DT, {f"cam{i}": (c, *detections(c, ([1, 2], xy)))
                                 for i, c in enumerate(cams)})
    est = central.estimates()
    assert len(est.ids) == 2
    truth = np.stack([walk([20, -2], [0.4, 0], 9), walk([22, 3], [-0.4, 0.2], 9)])
    order = np.argsort(est.x[:, 1])
    np.testing.assert_allclose(est.x[order, :2], truth, atol=0.05)


def test_centralized_filter_weighs_each_camera_with_its_own_noise():
    # the same frames, once with the second camera a drone unsure of its pose: the
    # filter's position covariance is then larger (it trusts that camera less)
    cams = {"cam": camera(0, 0, 0), "drone": camera(40, 0, 180)}
    unsure = SensorNoise(pose_position_std_m=0.5, pose_yaw_std_deg=2.0)
    spread = []
    for camera_noise in ({}, {"drone": unsure}):
        central = CentralTracker(feature_dim=D, camera_noise=camera_noise)
        for k in range(5):
            xy = walk([20, -2], [0.4, 0], k)[None]
            central.step(k, k * DT, {c: (cam, *detections(cam, ([1], xy)))
                                     for c, cam in cams.items()})
        spread.append(np.trace(central.estimates().P[0, :2, :2]))
    assert spread[1] > 1.5 * spread[0]


@pytest.mark.parametrize("n", [0, 1])
def test_fuse_without_messages_equals_single_view(n):
    cams = {"a": camera(0, 0, 0)}
    one, two = make(cams)["a"], make(cams)["a"]
    for k in range(5):
        xy = walk([20, 0], [0.4, 0], k)[None]
        for tr in (one, two):
            tr.observe(k, k * DT, cams["a"], *detections(cams["a"], ([1], xy)))
        one.fuse([])
        two.fuse([two.outgoing().empty("other", k, k * DT)] * n)
    np.testing.assert_allclose(one.tracks.x, two.tracks.x)


def test_each_detection_names_the_tracker_it_went_to():
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    trackers = make(["a", "b"])
    people = lambda k: ([1, 2], np.array([walk([12, -2], [0.5, 0], k), walk([14, 3], [0, 0], k)]),
                        {"a", "b"})
    for k in range(4):
        step(trackers, cams, {"a": ["b"], "b": ["a"]}, people(k), k)
    a = trackers["a"]
    boxes, depth, feats = detections(cams["a"], people(4))
    # a sliver at the image border is dropped by the measurement model: no tracker
    sliver = np.array([[cams["a"].width - 0.5, 300.0, cams["a"].width, 700.0]])
    a.observe(4, 4 * DT, cams["a"], np.vstack([boxes[::-1], sliver]),
              np.append(depth[::-1], 10.0), np.vstack([feats[::-1], features([9])]))
    owners = a.detection_trackers
    assert owners[-1] == -1 and len(owners) == 3
    # the same trackers as in the previous frames, in the detections' order
    est = a.estimates()
    nearest = est.ids[np.argmin(np.linalg.norm(est.x[None, :, :2] - people(4)[1][::-1, None],
                                               axis=2), axis=1)]
    np.testing.assert_array_equal(owners[:2], nearest)
    # both cameras call each person by one consensus id; a tracker that is gone has none
    gid_a = a.consensus_ids(owners[:2])
    assert set(gid_a) == set(trackers["b"].estimates().global_ids)
    assert a.consensus_ids(np.array([owners[0], 10_000])).tolist() == [gid_a[0], -1]


def test_a_restarted_camera_takes_its_people_back_under_their_ids():
    # a and b both see two people; b dies at frame 10 and a fresh tracker takes its
    # place at frame 16: it must report them under b's old local ids and the network's
    # consensus ids, and never reissue an id its earlier life gave out
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    graph = {"a": ["b"], "b": ["a"]}
    trackers = make(cams)

    def people(k):
        return ([1, 2], np.stack([walk([12, -2], [0.4, 0.0], k), walk([16, 3], [-0.3, 0.1], k)]),
                {"a", "b"})

    for k in range(10):
        step(trackers, cams, graph, people(k), k)
    before = {int(g): int(i) for i, g in zip(trackers["b"].estimates().ids,
                                              trackers["b"].estimates().global_ids)}
    assert len(before) == 2
    alone = {"a": trackers["a"]}
    for k in range(10, 16):  # b is down: a goes on alone
        step(alone, cams, {}, people(k), k)
    trackers["b"] = make(["b"])["b"]
    for k in range(16, 20):
        step(trackers, cams, graph, people(k), k)
    b = trackers["b"]
    assert b.tracks.first_id == 1 + 16 * 256  # this life's ids start after the earlier's
    est = b.estimates()
    assert {int(g): int(i) for i, g in zip(est.ids, est.global_ids)} == before
    # the ids it took back are the earlier life's, not issued by this one
    assert not any(b.tracks.issued_here(int(i)) for i in est.ids)


def test_a_life_from_frame_zero_numbers_its_trackers_from_one():
    trackers = make(["a"])
    cams = {"a": camera(0, 0, 0)}
    for k in range(3):
        step(trackers, cams, {}, ([4], walk([12, 0], [0.3, 0], k)[None], {"a"}), k)
    t = trackers["a"].tracks
    assert t.first_id == 1 and list(t.ids) == [1]


def test_a_life_origin_other_than_the_first_frame_numbers_the_ids():
    # a video camera counts its frames from 0 at every start: a wall-clock origin
    # numbers its trackers instead, so two lives never share ids
    cams = {"a": camera(0, 0, 0)}
    lives = []
    for origin in (1000, 1001):
        tracker = {"a": CameraTracker("a", TrackerConfig(), feature_dim=D, life_origin=origin)}
        for k in range(3):
            step(tracker, cams, {}, ([4, 5], np.stack([walk([12, 0], [0.3, 0], k),
                                                       walk([14, 3], [0.2, 0], k)]), {"a"}), k)
        lives.append(set(tracker["a"].tracks.ids.tolist()))
    assert min(lives[0]) == 1 + 1000 * 256 and min(lives[1]) == 1 + 1001 * 256
    assert not lives[0] & lives[1]
