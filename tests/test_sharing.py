"""SharedBeliefs: a classifying camera's beliefs as it shares them."""

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera
from camera_agent.manager import CameraTracker
from drone_agent.beliefs import conflate_all
from drone_agent.sharing import SharedBeliefs
from protocol import BeliefMessage, ProtocolError, encode_belief
from sim_bridge.sensor import AppearanceModel, CameraSensor
from sim_bridge.site import SensorModel
from sim_bridge.walkers import GroundTruth

G = 6


class Tracker:
    """What SharedBeliefs reads of a CameraTracker: each detection's local tracker and
    the consensus id each local tracker holds now."""

    def __init__(self, detection_trackers, consensus):
        self.detection_trackers = np.asarray(detection_trackers)
        self._consensus = consensus

    def consensus_ids(self, local_ids):
        return np.array([self._consensus.get(int(i), -1) for i in local_ids], dtype=np.int64)


def probs(rng, n):
    return rng.dirichlet(np.ones(G), size=n)


def test_outputs_go_to_the_consensus_id_of_the_detections_tracker():
    rng = np.random.default_rng(0)
    p = probs(rng, 4)
    me = SharedBeliefs("drone1", G, ["drone2"])
    # detection 0 and 2 -> tracker 7 (consensus 70); 1 -> dropped sliver; 3 -> tracker 8
    # whose id left this camera; detection 2 unobserved (no logo seen)
    tracker = Tracker([7, -1, 7, 8], {7: 70})
    me.observe(5, p, np.array([True, True, False, True]), tracker)
    belief, latest = me.beliefs(np.array([70, 80]))
    np.testing.assert_allclose(belief[0], p[0])  # uniform prior conflated with one output
    np.testing.assert_allclose(belief[1], np.full(G, 1 / G))
    np.testing.assert_allclose(latest[0], p[0])


def test_two_cameras_that_swap_bytes_hold_the_same_belief_and_count_nothing_twice():
    rng = np.random.default_rng(1)
    a, b = SharedBeliefs("drone1", G, ["drone2"]), SharedBeliefs("drone2", G, ["drone1"])
    seen_a, seen_b = [], []
    for frame in range(3):
        pa, pb = probs(rng, 1), probs(rng, 1)
        seen_a.append(pa[0])
        seen_b.append(pb[0])
        wire_a = a.observe(frame, pa, [True], Tracker([1], {1: 42}))
        wire_b = b.observe(frame, pb, [True], Tracker([3], {3: 42}))
        a.receive(wire_b)
        b.receive(wire_a)
        a.receive(wire_b)  # a repeat replaces, never adds
    ids = np.array([42])
    assert np.array_equal(a.beliefs(ids)[0], b.beliefs(ids)[0])
    np.testing.assert_allclose(a.beliefs(ids)[0][0], conflate_all(np.array(seen_a + seen_b)))


def test_bad_or_foreign_evidence_is_refused_and_changes_nothing():
    me = SharedBeliefs("cam1", G, ["cam2", "cam5"])
    ids = np.array([9])
    before = me.beliefs(ids)[0]
    stranger = BeliefMessage(sender="cam3", frame=0, ids=ids, log_evidence=np.log(np.full((1, G), 1 / G)))
    with pytest.raises(ProtocolError, match="belief from 'cam3', not a peer of cam1"):
        me.receive(encode_belief(stranger))
    wrong_classes = BeliefMessage(sender="cam2", frame=0, ids=ids,
                                  log_evidence=np.log(np.full((1, 4), 0.25)))
    with pytest.raises(ProtocolError, match="4 classes, this site has 6"):
        me.receive(encode_belief(wrong_classes))
    with pytest.raises(ProtocolError):
        me.receive(b"\x93garbage")
    spoofed = BeliefMessage(sender="cam5", frame=0, ids=ids, log_evidence=np.zeros((1, G)))
    with pytest.raises(ProtocolError, match="sender 'cam5' published on cam2's key"):
        me.receive(encode_belief(spoofed), key_owner="cam2")
    future = BeliefMessage(sender="cam2", frame=10**9, ids=ids,
                           log_evidence=np.log(np.full((1, G), 1 / G)))
    with pytest.raises(ProtocolError, match="for frame 1000000000, after the latest"):
        me.receive(encode_belief(future), key_owner="cam2", max_frame=70)
    assert np.array_equal(me.beliefs(ids)[0], before)
    with pytest.raises(ValueError, match="cannot be its own peer"):
        SharedBeliefs("cam1", G, ["cam1"])


def test_a_tracker_fed_by_false_positives_gathers_evidence_as_from_a_person():
    # Nobody in view, only phantoms: a deployed camera cannot tell them from people, so
    # the trackers they start gather the classifier's confident outputs like any other.
    camera = PinholeCamera.from_fov(1440, 900, 90, [0.0, 0.0, 1.0], 0.0, 0.0)
    model = SensorModel(false_positive_rate=2.0, max_range_m=10.0)
    phantoms = CameraSensor("drone1", camera, model,
                            AppearanceModel(model, np.random.SeedSequence(1)),
                            np.random.default_rng(0))
    tracker = CameraTracker("drone1", feature_dim=model.appearance_dim)
    me = SharedBeliefs("drone1", G, ["drone2"])
    ids = []
    for frame in range(20):
        nobody = GroundTruth(frame=frame, time=frame / 4, ids=np.zeros(0, np.int64),
                             positions=np.zeros((0, 3)), velocities=np.zeros((0, 2)),
                             headings=np.zeros(0), radii=np.zeros(0), heights=np.zeros(0),
                             classes=np.zeros(0, np.int64))
        seen = phantoms.observe(nobody)
        tracker.observe(frame, seen.time, camera, seen.boxes, seen.depth, seen.features)
        tracker.fuse([])
        me.observe(frame, seen.class_probs, seen.class_observed, tracker)
        ids.extend(tracker.consensus_ids(tracker.detection_trackers).tolist())
    belief, _ = me.beliefs(np.unique([i for i in ids if i >= 0]))
    assert belief.max() > 0.8
