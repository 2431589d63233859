"""The distributed tracker's rules for dense crowds (clear view, neighbour births, the
statistical manager gate, the one link assignment, gated neighbour information,
unambiguous id passing), each on a small hand-made scene with exact detections."""

import copy
import dataclasses

import numpy as np

from camera_agent import manager
from camera_agent.kalman import information_form, measurement_from_information
from camera_agent.measurement import CLEAR_VIEW_PX, in_clear_view
from protocol import decode, encode
from test_manager import D, DT, camera, detections, features, make, nothing, step, walk

WIDTH, HEIGHT = 0.6, 1.8


def cylinders(xy):
    """People standing at ground points ``xy`` (n, 2) as (n, 5) cylinders."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    n = len(xy)
    return np.column_stack([xy, np.zeros(n), np.full(n, WIDTH), np.full(n, HEIGHT)])


def wire(msg):
    return decode(encode(msg))


def gallery_of(person, tracks):
    """``TrackSet.add`` arguments for one tracker whose gallery is ``person``'s look."""
    gallery = np.zeros((1, tracks.config.gallery_budget, D), np.float32)
    gallery[0, 0] = features([person])[0]
    valid = np.zeros((1, tracks.config.gallery_budget), bool)
    valid[0, 0] = True
    return {"gallery": gallery, "gallery_valid": valid}


def index_of(tracks, local_id):
    return int(np.flatnonzero(tracks.ids == local_id)[0])


# -- measurement.in_clear_view ----------------------------------------------------------
def test_clear_view_needs_the_whole_person_in_the_image_unhidden_and_large_enough():
    cam = camera(0, 0, 0)
    people = cylinders([[20.0, 0.0],    # in the open in front of the camera
                        [21.5, 0.0],    # right behind the nearer person at 20 m
                        [20.0, 30.0],   # outside the image (45 degrees to each side)
                        [-5.0, 0.0],    # behind the camera
                        [45.0, 8.0]])   # in the image, but too small for the detector
    boxes, depth = cam.cylinder_boxes(people[:, :3], people[:, 3], people[:, 4])
    assert boxes[0, 3] - boxes[0, 1] >= CLEAR_VIEW_PX > boxes[4, 3] - boxes[4, 1]
    assert 0 <= boxes[4, 0] and boxes[4, 2] <= cam.width
    assert in_clear_view(cam, people).tolist() == [True, False, False, False, False]
    # alone, the person at 21.5 m is in clear view: it was the nearer one that hid them
    assert in_clear_view(cam, people[1:2]).tolist() == [True]
    # this frame's measurements hide people as the trackers do
    assert in_clear_view(cam, people[1:2], others=people[:1]).tolist() == [False]
    # the person in front is not hidden by whoever stands behind them
    assert in_clear_view(cam, people[:1], others=people[1:2]).tolist() == [True]
    assert in_clear_view(cam, np.zeros((0, 5)), others=people).shape == (0,)


# -- kalman.measurement_from_information ------------------------------------------------
def test_information_form_is_undone_and_rows_without_information_are_flagged():
    rng = np.random.default_rng(3)
    n = 6
    A = rng.normal(size=(n, 5, 5))
    R = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(5)
    z = rng.normal(size=(n, 5)) * [10.0, 10.0, 0.1, 0.6, 1.8]
    u, U = information_form(z, R)
    u[[1, 4]], U[[1, 4]] = 0.0, 0.0  # trackers the neighbour did not measure
    z_back, R_back, informed = measurement_from_information(u, U)
    assert informed.tolist() == [True, False, True, True, False, True]
    np.testing.assert_allclose(z_back[informed], z[informed], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(R_back[informed], R[informed], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(z_back[~informed], 0.0)
    np.testing.assert_array_equal(R_back[~informed], np.broadcast_to(np.eye(5), (2, 5, 5)))
    # two measurements of one tracker summed (eq. 4): their information-weighted mean
    both_u, both_U = u[[0]] + u[[2]], U[[0]] + U[[2]]
    z2, R2, _ = measurement_from_information(both_u, both_U)
    info = np.linalg.inv(R[0]) + np.linalg.inv(R[2])
    np.testing.assert_allclose(R2[0], np.linalg.inv(info), atol=1e-12)
    np.testing.assert_allclose(
        z2[0], np.linalg.solve(info, np.linalg.solve(R[0], z[0]) + np.linalg.solve(R[2], z[2])))


# -- TrackerConfig.neighbour_birth_clearance_m (CameraTracker._link) --------------------
def _local_trackers_after_a_second_tracker_beside(**config):
    """a and b both track person 1 and link their trackers; then b has a second
    confirmed tracker, of someone else, 0.5 m beside it.  a's tracker is linked to b's
    of person 1, so b's second one is left over: how many trackers a has after it."""
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    graph = {"a": ["b"], "b": ["a"]}
    trackers = make(cams, **config)
    person = lambda k: ([1], walk([15, 0], [0.5, 0], k)[None], {"a", "b"})
    for k in range(6):
        step(trackers, cams, graph, person(k), k)
    for c, tr in trackers.items():
        tr.observe(6, 6 * DT, cams[c], *detections(cams[c], person(6)))
    b = trackers["b"].tracks
    assert len(b) == 1 and trackers["a"].tracks.lookup[0]["b"] == b.ids[0]
    beside = b.x[:1] + [0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    # a different person's gallery, so that a would keep a copy apart from its own
    b.add(beside, b.P[:1].copy(), confirmed=True, **gallery_of(9, b))
    msg = trackers["b"].outgoing()
    assert len(msg) == 2 and msg.confirmed.all() and (msg.misses <= 1).all()
    trackers["a"].fuse([wire(msg)])
    a = trackers["a"].tracks
    assert a.lookup[0]["b"] == b.ids[0]  # the link is as before
    return len(a)


def test_a_neighbours_tracker_beside_one_of_ours_is_not_copied():
    """``neighbour_birth_clearance_m``: a neighbour's tracker within it of one of ours
    that matched none (ours is linked to another) is not copied; with no clearance it
    is."""
    assert _local_trackers_after_a_second_tracker_beside() == 1
    assert _local_trackers_after_a_second_tracker_beside(neighbour_birth_clearance_m=0.0) == 2


# -- the statistical manager gate (CameraTracker._state_distance) -----------------------
def _first_exchange(ys, frames=4, **config):
    """Cameras a and b each track one person (``ys``: where, on y, person 7 walks for a
    and person 8 for b) alone for ``frames`` frames, so that their trackers are
    precise, then exchange their first messages.  Returns whether a linked b's tracker
    to its own and the consensus ids a holds."""
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    trackers = make(cams, **config)
    for k in range(frames + 1):
        for c, person, y in (("a", 7, ys[0]), ("b", 8, ys[1])):
            seen = detections(cams[c], ([person], walk([15, y], [0.5, 0], k)[None]))
            trackers[c].observe(k, k * DT, cams[c], *seen)
        sent = {c: wire(tr.outgoing()) for c, tr in trackers.items()}
        exchange = k == frames
        trackers["a"].fuse([sent["b"]] if exchange else [])
        trackers["b"].fuse([sent["a"]] if exchange else [])
    a, b = trackers["a"].tracks, trackers["b"].tracks
    own = index_of(a, trackers["a"].detection_trackers[0])
    return a.lookup[own].get("b") == b.ids[0], set(a.global_ids.tolist())


def test_the_statistical_manager_gate_keeps_precise_trackers_of_two_people_apart():
    """Two people 1.5 m apart, inside the metric 2 m gate, one seen by each camera:
    their precise trackers differ by many standard deviations, so they are not linked
    (a copies b's tracker, two ids); with the statistical bound off the metric gate
    alone links them, one id for two people.  The same person seen by both cameras is
    linked with the defaults."""
    linked, gids = _first_exchange((1.0, 2.5))
    assert not linked and len(gids) == 2
    linked, gids = _first_exchange((1.0, 2.5), dtm_gate_sigma=1e9)
    assert linked and len(gids) == 1
    linked, gids = _first_exchange((1.0, 1.0))
    assert linked and len(gids) == 1


# -- CameraTracker._link_cost: one assignment, look-up links as candidates ---------------
def _two_people_side_by_side(seen_by_b, frames=8, **config):
    """Persons 1 and 2 walk 0.8 m apart; a sees both, b those in ``seen_by_b``."""
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    graph = {"a": ["b"], "b": ["a"]}
    trackers = make(cams, **config)

    def people(k):
        return [1, 2], np.stack([walk([15, 0], [0.5, 0], k), walk([15, 0.8], [0.5, 0], k)])

    for k in range(frames):
        ids, xy = people(k)
        for c, tr in trackers.items():
            keep = [i in (ids if c == "a" else seen_by_b) for i in ids]
            tr.observe(k, k * DT, cams[c], *detections(cams[c], (np.array(ids)[keep], xy[keep])))
        sent = {c: wire(tr.outgoing()) for c, tr in trackers.items()}
        for c, tr in trackers.items():
            tr.fuse([sent[n] for n in graph[c]])
    return cams, graph, trackers, people


def test_a_swapped_look_up_link_gives_way_to_the_nearer_pair():
    """Both cameras' tables say a's tracker of person 1 is b's of person 2 and the other
    way round.  The break bounds are opened wide (as a group walking together keeps the
    wrong person's tracker within any of them), so each swapped link remains a
    candidate; the one assignment still gives every tracker the nearest of the other
    camera's, and the tables are right again."""
    cams, graph, trackers, people = _two_people_side_by_side([1, 2], link_break_sigma=1e9)
    a, b = trackers["a"].tracks, trackers["b"].tracks

    def tables_by_position():
        """Each camera's ids and look-up entries, its trackers ordered by y."""
        return [(tracks.ids[order].tolist(), [tracks.lookup[k][other] for k in order])
                for tracks, other in ((a, "b"), (b, "a"))
                for order in [np.argsort(tracks.x[:, 1])]]

    assert tables_by_position() == [([1, 2], [1, 2])] * 2
    for tracks, other in ((a, "b"), (b, "a")):
        for lut in tracks.lookup:
            lut[other] = 3 - lut[other]  # ids 1 and 2: each names the other's
    ids, xy = people(8)
    assert tables_by_position() == [([1, 2], [2, 1])] * 2
    step(trackers, cams, graph, (ids, xy, {"a", "b"}), 8)
    assert tables_by_position() == [([1, 2], [1, 2])] * 2


def test_a_stale_look_up_entry_naming_the_wrong_neighbours_tracker_is_dropped():
    """b sees person 1 only (person 2, 0.8 m beside, is too near for b to copy a's
    tracker).  a's tracker of person 2 is made to name b's tracker of person 1: the
    assignment gives that tracker to a's own of person 1, and the stale entry goes."""
    cams, graph, trackers, people = _two_people_side_by_side([1])
    a, b = trackers["a"].tracks, trackers["b"].tracks
    assert len(a) == 2 and len(b) == 1
    one, two = index_of(a, 1), index_of(a, 2)
    assert a.lookup[one]["b"] == b.ids[0] and "b" not in a.lookup[two]
    a.lookup[two]["b"] = int(b.ids[0])
    ids, xy = people(8)
    for c, tr in trackers.items():
        keep = [True, True] if c == "a" else [True, False]
        tr.observe(8, 8 * DT, cams[c], *detections(cams[c], (np.array(ids)[keep], xy[keep])))
    msg = wire(trackers["b"].outgoing())
    trackers["a"].fuse([msg])
    assert a.lookup[index_of(a, 1)]["b"] == b.ids[0]
    assert "b" not in a.lookup[index_of(a, 2)]


def _one_person_then_seen_by_b_alone():
    """a and b track one walking person, linked, for six frames; in the seventh only b
    detects them.  The trackers (a observed, not yet fused) and b's message."""
    cams = {"a": camera(0, 0, 0), "b": camera(30, 0, 180)}
    graph = {"a": ["b"], "b": ["a"]}
    trackers = make(cams)
    person = lambda k: ([1], walk([15, 0], [0.5, 0], k)[None], {"a", "b"})
    for k in range(6):
        step(trackers, cams, graph, person(k), k)
    trackers["a"].observe(6, 6 * DT, cams["a"], *nothing())
    trackers["b"].observe(6, 6 * DT, cams["b"], *detections(cams["b"], person(6)))
    return trackers, wire(trackers["b"].outgoing())


def test_a_link_is_kept_against_a_marginally_nearer_newcomer(monkeypatch):
    """``LINK_CONTINUITY``: a's tracker linked to b's lies 0.30 m from it when another
    tracker of a's turns up 0.25 m from it on the other side: the existing link is kept
    (ids would flicker otherwise); at full cost the newcomer takes it."""
    trackers, msg = _one_person_then_seen_by_b_alone()
    theirs = msg.predictions[0].astype(float)
    a = trackers["a"].tracks
    linked = int(a.ids[0])
    assert a.lookup[0]["b"] == msg.ids[0]
    a.x[0] = theirs + [0.30, 0, 0, 0, 0, 0, 0]  # along x, the trackers' wide axis
    # someone else's gallery: not merged with the linked tracker as a duplicate
    k = a.add((theirs - [0.25, 0, 0, 0, 0, 0, 0])[None], a.P[:1].copy(), confirmed=True,
              **gallery_of(9, a))[0]
    newcomer = int(a.ids[k])

    def holder(continuity):
        monkeypatch.setattr(manager, "LINK_CONTINUITY", continuity)
        tracker = copy.deepcopy(trackers["a"])
        tracker.fuse([msg])
        t = tracker.tracks
        assert len(t) == 2
        return [int(i) for i, lut in zip(t.ids, t.lookup) if lut.get("b") == msg.ids[0]]

    assert holder(manager.LINK_CONTINUITY) == [linked]
    assert holder(1.0) == [newcomer]


# -- CameraTracker._information_agrees ----------------------------------------------------
def test_a_neighbours_information_far_from_our_tracker_is_not_fused():
    """a and b track one person, linked.  In a frame a detects nothing: b's detection
    is fused into a's tracker (P shrinks); the same detection moved 2 m aside (many
    standard deviations of P + R) is left out, and a's tracker is updated as with no
    message at all; with the gate opened it would be fused."""
    trackers, msg = _one_person_then_seen_by_b_alone()
    assert trackers["a"].tracks.lookup[0]["b"] == msg.ids[0]
    U = msg.info_matrices.astype(float)
    assert measurement_from_information(msg.info_vectors.astype(float), U)[2].tolist() == [True]
    # u = H^T R^-1 z (eq. 3): the measurement 2 m aside, with its own covariance
    aside = np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    far = msg.model_copy(update={"info_vectors": (msg.info_vectors + U @ aside).astype(np.float32)})

    def fused(messages, **config):
        tracker = copy.deepcopy(trackers["a"])
        if config:
            tracker.tracks.config = dataclasses.replace(tracker.config, **config)
        tracker.fuse(messages)
        return tracker.tracks.x[0].copy(), tracker.tracks.P[0].copy()

    x_alone, P_alone = fused([])
    x_far, P_far = fused([wire(far)])
    np.testing.assert_allclose(x_far, x_alone, rtol=0, atol=1e-12)
    np.testing.assert_allclose(P_far, P_alone, rtol=0, atol=1e-12)
    x_near, P_near = fused([msg])
    assert np.trace(P_near[:2, :2]) < 0.8 * np.trace(P_alone[:2, :2])
    assert np.linalg.norm(x_near[:2] - walk([15, 0], [0.5, 0], 6)) < 0.1
    x_open, P_open = fused([wire(far)], lda_gate=1e6)
    assert np.trace(P_open[:2, :2]) < 0.8 * np.trace(P_alone[:2, :2])
    assert x_open[1] - x_alone[1] > 0.5  # pulled towards the far measurement


# -- CameraTracker._agree_on_ids / _unambiguous -------------------------------------------
FRAME = 10


def _tracker_at(camera_id, xy, global_ids=None, births=None):
    """A camera's tracker set at ``FRAME`` holding confirmed trackers at ``xy``."""
    tracker = make([camera_id])[camera_id]
    tracker.observe(FRAME, FRAME * DT, camera(0, 0, 0), *nothing())
    xy = np.atleast_2d(xy)
    x = np.column_stack([xy, np.zeros(len(xy)), np.full(len(xy), WIDTH),
                         np.full(len(xy), HEIGHT), np.zeros((len(xy), 2))])
    P = np.broadcast_to(np.diag([0.1, 0.1, 0.05, 0.05, 0.05, 0.3, 0.3]) ** 2,
                        (len(xy), 7, 7)).copy()
    tracker.tracks.add(x, P, confirmed=True, global_ids=global_ids, births=births)
    return tracker


def _id_at_b(established, runner_up_y):
    """b, in the middle of the chain a - b - c, tracks one person at (15, 0).  a's
    tracker there shares b's id (``established``) or is another person's 4 m away;
    c's tracker at (15, 0.2) holds an id born earlier, and c has another tracker at
    (15, ``runner_up_y``).  Returns the id b's tracker holds after the frame."""
    b = _tracker_at("b", [15.0, 0.0])
    mine = int(b.tracks.global_ids[0])
    a = _tracker_at("a", [15.0, 0.0] if established else [15.0, 4.0],
                    global_ids=[mine if established else -1], births=[FRAME])
    c = _tracker_at("c", [[15.0, 0.2], [15.0, runner_up_y]], births=[2, FRAME])
    older = int(c.tracks.global_ids[0])
    b.fuse([wire(a.outgoing()), wire(c.outgoing())])
    assert b.tracks.lookup[0]["c"] == c.tracks.ids[0]  # linked in every case
    return {mine: "own", older: "older"}[int(b.tracks.global_ids[0])]


def test_an_established_id_gives_way_only_through_an_unambiguous_link():
    """b's id, shared with a, does not give way to c's older id while c has a second
    tracker 0.3 m from b's (the link is as likely to join two people), does when that
    one is 3 m away; a tracker whose id nobody shares takes the older id at once."""
    assert _id_at_b(established=True, runner_up_y=-0.3) == "own"
    assert _id_at_b(established=True, runner_up_y=-3.0) == "older"
    assert _id_at_b(established=False, runner_up_y=-0.3) == "older"
