"""Active perception in `ommatidia run` (issue 7, paper section 5): the classifying
cameras' beliefs, shared as on the mesh, the drones' viewpoint decisions, and the
TC / P scores.

Each classifying camera (the drones) fuses its logo classifier's outputs into beliefs
keyed by its tracker's consensus ids: a detection's output goes to the tracker the
detection went to, under the consensus id that tracker holds once the frame's messages
are fused.  The cameras then send one another their own evidence as the same
``BeliefMessage`` bytes the mesh carries, and every tau_h (one frame at the sites' 4
Hz) each drone chooses its next viewpoint from its own tracker's estimates and the
shared beliefs.  Evidence stays under the consensus id it was gathered for: a tracker
that later takes another id starts that id's evidence afresh (ids settle within a few
frames of a person appearing, long before a belief is confident).
"""

from __future__ import annotations

import numpy as np

from camera_agent.manager import CameraTracker, TrackEstimates
from drone_agent.beliefs import BeliefTable
from drone_agent.viewpoints import ViewpointChooser
from protocol import BeliefMessage, decode_belief, encode_belief
from sim_bridge.sensor import SensorFrame
from sim_bridge.site import Site
from sim_bridge.walkers import GroundTruth

from .classification import ClassificationAccumulator


class InProcessPerception:
    """Beliefs, decisions and scores of the classifying cameras of one run.

    ``share_with``: whom each classifying camera sends its evidence (default: all the
    others, as drones do; the static baseline's ring neighbours; nobody in single view).
    ``freeze_at``: the belief update rule (see :class:`drone_agent.beliefs.BeliefTable`).
    """

    def __init__(self, site: Site, classifiers: list[str], policy: str = "greedy",
                 share_with: dict[str, list[str]] | None = None,
                 freeze_at: float | None = None, weights=None):
        classes = site.classifier_params().classes
        self.classifiers = list(classifiers)
        self.share_with = share_with if share_with is not None else {
            c: [o for o in self.classifiers if o != c] for c in self.classifiers}
        self.beliefs = {c: BeliefTable(c, classes, freeze_at) for c in self.classifiers}
        drones = {d.id for d in site.drones}
        team = [c for c in self.classifiers if c in drones]
        self.choosers = {d: ViewpointChooser(site, d, team, policy, weights) for d in team}
        self.scores = ClassificationAccumulator(self.classifiers)
        self.belief_bytes = 0

    def observe(self, frame: int, sensed: dict[str, SensorFrame],
                trackers: dict[str, CameraTracker]) -> None:
        """Fuse this frame's classifier outputs (after the trackers fused their
        neighbours' messages), then exchange evidence."""
        for c in self.classifiers:
            s, tracker = sensed[c], trackers[c]
            ids = tracker.consensus_ids(tracker.detection_trackers)
            seen = s.class_observed & (ids >= 0)
            self.beliefs[c].observe(ids[seen], s.class_probs[seen], seen[seen])
        wire = {}
        for c in self.classifiers:
            ids, log_evidence = self.beliefs[c].own_evidence()
            wire[c] = encode_belief(BeliefMessage(sender=c, frame=frame, ids=ids,
                                                  log_evidence=log_evidence))
        for sender, receivers in self.share_with.items():
            for c in receivers:
                msg = decode_belief(wire[sender])
                self.beliefs[c].receive(msg.sender, msg.ids, msg.log_evidence)
                self.belief_bytes += len(wire[sender])

    def decide(self, poses: dict[str, np.ndarray], estimates: dict[str, TrackEstimates]
               ) -> dict[str, np.ndarray]:
        """Each drone's next viewpoint (x, y, z, yaw_deg) from its own estimates;
        ``poses``: every drone's (x, y, yaw radians)."""
        out = {}
        for d, chooser in self.choosers.items():
            est, table = estimates[d], self.beliefs[d]
            out[d] = chooser.choose(poses, est.x[:, :2], est.x[:, 5:7],
                                    table.belief(est.global_ids),
                                    table.latest_observation(est.global_ids))
        return out

    def score(self, truth: GroundTruth, estimates: dict[str, TrackEstimates]) -> None:
        """Add this frame to TC / P: each classifying camera's reported trackers."""
        self.scores.add(truth.time, truth.positions[:, :2], truth.classes, {
            c: (estimates[c].x[:, :2], self.beliefs[c].belief(estimates[c].global_ids))
            for c in self.classifiers})
