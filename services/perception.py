"""Active perception in `ommatidia run` (paper section 5): the classifying
cameras' beliefs, shared as on the mesh, the drones' viewpoint decisions, and the
TC / P scores.

Each classifying camera holds a :class:`drone_agent.sharing.SharedBeliefs` (the core the
mesh agents run too) and the cameras hand one another the ``BeliefMessage`` bytes the
mesh would carry; every tau_h (one frame at the sites' 4 Hz) each drone chooses its next
viewpoint from its own tracker's estimates and the shared beliefs.
"""

from __future__ import annotations

import numpy as np

from camera_agent.manager import CameraTracker, TrackEstimates
from drone_agent.sharing import SharedBeliefs
from drone_agent.viewpoints import DEFAULT_POLICY, ViewpointChooser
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

    def __init__(self, site: Site, classifiers: list[str], policy: str = DEFAULT_POLICY,
                 share_with: dict[str, list[str]] | None = None,
                 freeze_at: float | None = None, weights=None):
        classes = site.classifier_params().classes
        self.classifiers = list(classifiers)
        self.share_with = share_with if share_with is not None else {
            c: [o for o in self.classifiers if o != c] for c in self.classifiers}
        self.beliefs = {c: SharedBeliefs(c, classes, [o for o in self.share_with
                                                      if c in self.share_with[o]], freeze_at)
                        for c in self.classifiers}
        drones = {d.id for d in site.drones}
        team = [c for c in self.classifiers if c in drones]
        self.choosers = {d: ViewpointChooser(site, d, team, policy, weights) for d in team}
        self.scores = ClassificationAccumulator(self.classifiers)
        self.belief_bytes = 0

    def observe(self, frame: int, sensed: dict[str, SensorFrame],
                trackers: dict[str, CameraTracker]) -> None:
        """Fuse this frame's classifier outputs (after the trackers fused their
        neighbours' messages), then exchange evidence."""
        wire = {c: self.beliefs[c].observe(frame, sensed[c].class_probs,
                                           sensed[c].class_observed, trackers[c])
                for c in self.classifiers}
        for sender, receivers in self.share_with.items():
            for c in receivers:
                self.beliefs[c].receive(wire[sender])
                self.belief_bytes += len(wire[sender])

    def decide(self, poses: dict[str, np.ndarray], estimates: dict[str, TrackEstimates]
               ) -> dict[str, np.ndarray]:
        """Each drone's next viewpoint (x, y, z, yaw_deg) from its own estimates;
        ``poses``: every drone's (x, y, yaw radians)."""
        return {d: chooser.decide(poses, estimates[d], self.beliefs[d])
                for d, chooser in self.choosers.items()}

    def reported_beliefs(self, estimates: dict[str, TrackEstimates]) -> dict[str, np.ndarray]:
        """Each classifying camera's class beliefs (n, G), rows as its ``estimates``."""
        return {c: self.beliefs[c].beliefs(estimates[c].global_ids)[0] for c in self.classifiers}

    def score(self, truth: GroundTruth, estimates: dict[str, TrackEstimates]) -> None:
        """Add this frame to TC / P: each classifying camera's reported trackers."""
        beliefs = self.reported_beliefs(estimates)
        self.scores.add(truth.time, truth.positions[:, :2], truth.classes, {
            c: (estimates[c].x[:, :2], beliefs[c]) for c in self.classifiers})
