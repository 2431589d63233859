"""The evaluator: scores what the cameras report against ground truth, frame by frame.

One class for both the in-process pipeline (`ommatidia run`) and the evaluator service
on the mesh (`ommatidia evaluate`), so the two give the same numbers by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from camera_agent.geometry import PinholeCamera
from camera_agent.manager import TrackEstimates
from sim_bridge.sensor import truth_boxes
from sim_bridge.site import Site

from .metrics import (FAR_TRACK_M, GROUND_GATE_M, IMAGE_IOU, FarTrackCount,
                      GroundPlaneAccumulator, ImagePlaneAccumulator, median_score)


class Truth(Protocol):
    """What the evaluator reads of a frame's ground truth (the simulator's
    ``GroundTruth`` or a ``protocol.TruthMessage``)."""

    ids: np.ndarray
    positions: np.ndarray
    radii: np.ndarray
    heights: np.ndarray


def hypothesis_boxes(camera: PinholeCamera, est: TrackEstimates, max_range: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """A tracker's cylinders as boxes in ``camera``'s image (sec. 6.2): those in front of
    the camera, at an estimated range within ``max_range`` and at least partly inside
    the image.  Returns (local ids, boxes)."""
    if len(est.ids) == 0:
        return est.ids, np.zeros((0, 4))
    boxes, depth = camera.cylinder_boxes(est.x[:, :3], est.x[:, 3], est.x[:, 4])
    rng = camera.distance_to(est.x[:, :3])
    inside = ((depth > 0) & (rng <= max_range) & np.isfinite(boxes).all(axis=1)
              & (boxes[:, 2] > 0) & (boxes[:, 0] < camera.width)
              & (boxes[:, 3] > 0) & (boxes[:, 1] < camera.height))
    return est.ids[inside], boxes[inside]


AGREEMENT_M = 1.0
"""How far, in metres, a camera's estimate may lie from the group's most certain one and
still be taken for the same person under the reporting rule (see :func:`ground_tracks`).
Cameras that see one person agree to a few decimetres (the consensus pulls them
together); two people under one id are at least a body apart, and at 1 m, the
ground-plane match gate, a mean of the two would already miss both."""


@dataclass(frozen=True)
class GroundRule:
    """Which of a tracker's reported trackers make its ground-plane tracks, and how the
    members of one consensus id become one position (see :func:`ground_tracks`)."""

    measured_only: bool  # only trackers the reporter's own detections updated lately
    agreement_m: float   # members this far from the group's surest one are left out of its mean

    def as_dict(self) -> dict:
        """For the JSON, which has no infinity: ``agreement_m`` None means no limit."""
        return {"measured_only": self.measured_only,
                "agreement_m": self.agreement_m if np.isfinite(self.agreement_m) else None}


REPORTING_RULE = GroundRule(measured_only=True, agreement_m=AGREEMENT_M)
"""What a tracker reports as its ground-plane output (the JSON's ``ground_plane``, the
exports): see :func:`ground_tracks`."""
RAW_RULE = GroundRule(measured_only=False, agreement_m=np.inf)
"""Every reported tracker, each consensus id the plain information-weighted mean of all
its members: the same tracks with nothing left out, to show what the reporting rule
changes."""
GROUND_RULES = {"": REPORTING_RULE, "_raw": RAW_RULE}
"""Every rule a tracker is scored under, by the suffix of its JSON key
(``ground_plane``, ``ground_plane_raw``)."""


def ground_tracks(reports: dict[str, TrackEstimates], rule: GroundRule = REPORTING_RULE
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A tracker's ground-plane tracks under ``rule``, the same function for the network
    (``reports``: every camera's estimates) and the centralized filter (one entry, its
    own estimates): the reported trackers (under :data:`REPORTING_RULE` only those
    *measured lately*, i.e. updated by the reporter's own detections within its report
    window), grouped by consensus id, each group's position the information-weighted
    mean of its members (sum P^-1)^-1 sum P^-1 x over those within ``rule.agreement_m``
    of its most certain member (largest det P^-1).  Returns (consensus ids, positions
    (n, 2)).

    Why the reporting rule leaves copies out: a camera also reports trackers it only
    knows from its neighbours (its image-plane output should show a person hidden in
    its view).  On the ground plane such a copy adds nothing the measuring camera does
    not report already, and it can only do harm: a copy that lags or drifts, or whose
    consensus id has not yet converged (more so on a moving graph, sec. 6.1), would
    count as a second person.  So every reported track is vouched for by a tracker that
    sees the person.  Why the agreement radius: while an id link between two cameras
    is still being broken (two people crossed, and each camera now measures a
    different one under the shared id), the plain mean would sit between the two
    people and match neither; the reporting rule reports the person it is surest of,
    and the tracker, not the evaluator, sorts out the id.

    The centralized filter's trackers each have their own consensus id, so each is a
    group of one and only the "measured lately" filter acts on it (a tracker coasting
    on no camera's detection within the report window)."""
    if not reports:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    kept = (np.concatenate([e.measured for e in reports.values()]) if rule.measured_only
            else slice(None))
    gids = np.concatenate([e.global_ids for e in reports.values()])[kept]
    if len(gids) == 0:
        return gids, np.zeros((0, 2))
    xy = np.concatenate([e.x[:, :2] for e in reports.values()])[kept]
    info = np.linalg.inv(np.concatenate([e.P[:, :2, :2] for e in reports.values()])[kept])
    uniq, inverse = np.unique(gids, return_inverse=True)
    by_certainty = np.lexsort((-np.linalg.det(info), inverse))  # group, then surest first
    group_starts = np.searchsorted(inverse[by_certainty], np.arange(len(uniq)))
    surest = by_certainty[group_starts]
    agree = np.linalg.norm(xy - xy[surest[inverse]], axis=1) <= rule.agreement_m
    info_sum = np.zeros((len(uniq), 2, 2))
    vec_sum = np.zeros((len(uniq), 2))
    np.add.at(info_sum, inverse[agree], info[agree])
    np.add.at(vec_sum, inverse[agree], np.einsum("nij,nj->ni", info[agree], xy[agree]))
    return uniq, np.linalg.solve(info_sum, vec_sum[..., None])[..., 0]


class GroundPlaneScores:
    """One tracker's ground-plane scores (``GROUND_GATE_M``, sec. 6.2) and its runaway
    tracks (``FAR_TRACK_M``) under every rule of :data:`GROUND_RULES`, frame by frame.
    The gates are not parameters, so that :func:`scoring_conventions` says what every
    score was computed with."""

    def __init__(self) -> None:
        self.accumulators = {suffix: GroundPlaneAccumulator(GROUND_GATE_M)
                             for suffix in GROUND_RULES}
        self.far = {suffix: FarTrackCount(FAR_TRACK_M) for suffix in GROUND_RULES}

    def add(self, truth_ids: np.ndarray, truth_xy: np.ndarray,
            reports: dict[str, TrackEstimates],
            scored: Callable[[np.ndarray], np.ndarray] | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
        """Score one frame of ``reports`` (see :func:`ground_tracks`) against the truth
        (ids, positions (n, 2): everyone present); ``scored(xy)``: which tracks count
        (default all), the same tracks for the runaway count.  Returns the reporting
        rule's scored tracks, what the exports hold."""
        tracks = {}
        for suffix, rule in GROUND_RULES.items():
            ids, xy = ground_tracks(reports, rule)
            if scored is not None:
                keep = scored(xy)
                ids, xy = ids[keep], xy[keep]
            self.accumulators[suffix].add(truth_ids, truth_xy, ids, xy)
            self.far[suffix].add(truth_xy, xy)
            tracks[suffix] = ids, xy
        return tracks[""]  # the reporting rule's

    def scores(self, key: str) -> dict:
        """``{key + suffix: score}`` for every rule, in the JSON layout: the MOT scores
        and the runaway figures (:class:`services.metrics.FarTrackCount`)."""
        return {key + suffix: acc.score().as_dict() | self.far[suffix].as_dict()
                for suffix, acc in self.accumulators.items()}


def scoring_conventions() -> dict:
    """What the JSON's scores were computed with: the image-plane IoU, the ground gate,
    the distance from everyone beyond which a track counts in ``far_fp_fraction`` and,
    per ground-plane key, its rule."""
    return {"image_iou": IMAGE_IOU, "ground_gate_m": GROUND_GATE_M, "far_track_m": FAR_TRACK_M,
            "ground_rules": {"ground_plane" + suffix: rule.as_dict()
                             for suffix, rule in GROUND_RULES.items()}}


@dataclass
class Evaluator:
    """Per-camera image-plane (IoU ``IMAGE_IOU``) and the tracker's ground-plane
    (every rule of :data:`GROUND_RULES`) accumulation (sec. 6.2), plus the rows the
    exports and the plot are made of."""

    site: Site
    cameras: list[str]
    frames: int = 0
    image: dict[str, ImagePlaneAccumulator] = field(default_factory=dict)
    ground: GroundPlaneScores = field(default_factory=GroundPlaneScores)
    camera_boxes: dict[str, list[tuple]] = field(default_factory=dict)  # cam -> rows
    truth_boxes: dict[str, list[tuple]] = field(default_factory=dict)
    network_rows: list[tuple] = field(default_factory=list)  # (frame, gid, x, y)
    truth_rows: list[tuple] = field(default_factory=list)

    def __post_init__(self) -> None:
        for c in self.cameras:
            self.image[c] = ImagePlaneAccumulator(IMAGE_IOU)
            self.camera_boxes[c], self.truth_boxes[c] = [], []

    def add(self, frame: int, truth: Truth, cameras: dict[str, PinholeCamera],
            estimates: dict[str, TrackEstimates],
            reporters: dict[str, TrackEstimates] | None = None) -> None:
        """Score one frame: ``estimates`` per camera in its image, and on the ground
        plane the trackers that report (:func:`ground_tracks`), ``reporters``,
        by default every camera's ``estimates`` (the network); the centralized filter,
        one tracker however many cameras feed it, passes its estimates once."""
        max_range = self.site.sensor.max_range_m
        for c in self.cameras:
            gt_ids, gt_boxes, _ = truth_boxes(cameras[c], truth, max_range)
            hyp_ids, hyp_boxes = hypothesis_boxes(cameras[c], estimates[c], max_range)
            self.image[c].add(gt_ids, gt_boxes, hyp_ids, hyp_boxes)
            self.truth_boxes[c].extend((frame, int(i), *b) for i, b in zip(gt_ids, gt_boxes))
            self.camera_boxes[c].extend((frame, int(i), *b) for i, b in zip(hyp_ids, hyp_boxes))
        net_ids, net_xy = self.ground.add(truth.ids, truth.positions[:, :2],
                                          estimates if reporters is None else reporters)
        self.truth_rows.extend((frame, int(i), *p[:2]) for i, p in zip(truth.ids, truth.positions))
        self.network_rows.extend((frame, int(i), *p) for i, p in zip(net_ids, net_xy))
        self.frames += 1

    def metrics(self) -> dict:
        """The scores so far, in the JSON layout of `ommatidia run`: the reporting
        rule under ``ground_plane`` (what the exports hold), the raw rule under
        ``ground_plane_raw``, and what they were scored with under ``scoring``."""
        per_camera = {c: acc.score() for c, acc in self.image.items()}
        return {"image_plane": {"median": median_score(per_camera),
                                "per_camera": {c: s.as_dict() for c, s in per_camera.items()}},
                **self.ground.scores("ground_plane"),
                "scoring": scoring_conventions()}
