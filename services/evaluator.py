"""The evaluator: scores what the cameras report against ground truth, frame by frame.

One class for both the in-process pipeline (`ommatidia run`) and the evaluator service
on the mesh (`ommatidia evaluate`), so the two give the same numbers by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from camera_agent.geometry import PinholeCamera
from camera_agent.manager import TrackEstimates
from sim_bridge.sensor import truth_boxes
from sim_bridge.site import Site

from .metrics import GroundPlaneAccumulator, ImagePlaneAccumulator, median_score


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
still be taken for the same person (see :func:`network_tracks`).  Cameras that see one
person agree to a few decimetres (the consensus pulls them together); two people under
one id are at least a body apart, and at 1 m, the ground-plane match gate, a mean of the
two would already miss both."""


def network_tracks(estimates: dict[str, TrackEstimates],
                   agreement_m: float = AGREEMENT_M) -> tuple[np.ndarray, np.ndarray]:
    """The network's ground-plane tracks: the trackers each camera reports *and
    measured itself lately*, grouped by consensus id, each group's position the
    information-weighted mean of its members (sum P^-1)^-1 sum P^-1 x.

    A camera also reports trackers it only knows from its neighbours (its image-plane
    output should show a person hidden in its view).  On the ground plane such a copy
    adds nothing the measuring camera does not report already, and it can only do
    harm: a copy that lags or drifts, or whose consensus id has not yet converged
    (more so on a moving graph, sec. 6.1), would count as a second person.  So every
    network track is vouched for by a camera that sees the person.

    While an id link between two cameras is still being broken (two people crossed,
    and each camera now measures a different one under the shared id), the plain mean
    would sit between the two people and match neither.  So a group's mean takes only
    the members within ``agreement_m`` of its most certain member (largest det P^-1):
    the network reports the person it is surest of, and the tracker, not the
    evaluator, sorts out the id."""
    if not estimates:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    measured = np.concatenate([e.measured for e in estimates.values()])
    gids = np.concatenate([e.global_ids for e in estimates.values()])[measured]
    if len(gids) == 0:
        return gids, np.zeros((0, 2))
    xy = np.concatenate([e.x[:, :2] for e in estimates.values()])[measured]
    info = np.linalg.inv(np.concatenate([e.P[:, :2, :2] for e in estimates.values()])[measured])
    uniq, inverse = np.unique(gids, return_inverse=True)
    by_certainty = np.lexsort((-np.linalg.det(info), inverse))  # group, then surest first
    group_starts = np.searchsorted(inverse[by_certainty], np.arange(len(uniq)))
    surest = by_certainty[group_starts]
    agree = np.linalg.norm(xy - xy[surest[inverse]], axis=1) <= agreement_m
    info_sum = np.zeros((len(uniq), 2, 2))
    vec_sum = np.zeros((len(uniq), 2))
    np.add.at(info_sum, inverse[agree], info[agree])
    np.add.at(vec_sum, inverse[agree], np.einsum("nij,nj->ni", info[agree], xy[agree]))
    return uniq, np.linalg.solve(info_sum, vec_sum[..., None])[..., 0]


@dataclass
class Evaluator:
    """Per-camera image-plane and network ground-plane accumulation (sec. 6.2), plus the
    rows the exports and the plot are made of."""

    site: Site
    cameras: list[str]
    frames: int = 0
    image: dict[str, ImagePlaneAccumulator] = field(default_factory=dict)
    ground: GroundPlaneAccumulator = field(default_factory=lambda: GroundPlaneAccumulator(1.0))
    camera_boxes: dict[str, list[tuple]] = field(default_factory=dict)  # cam -> rows
    truth_boxes: dict[str, list[tuple]] = field(default_factory=dict)
    network_rows: list[tuple] = field(default_factory=list)  # (frame, gid, x, y)
    truth_rows: list[tuple] = field(default_factory=list)

    def __post_init__(self) -> None:
        for c in self.cameras:
            self.image[c] = ImagePlaneAccumulator(0.3)
            self.camera_boxes[c], self.truth_boxes[c] = [], []

    def add(self, frame: int, truth: Truth, cameras: dict[str, PinholeCamera],
            estimates: dict[str, TrackEstimates],
            network: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Score one frame.  ``network`` defaults to :func:`network_tracks` of the
        estimates (the centralized filter passes its own tracks)."""
        max_range = self.site.sensor.max_range_m
        for c in self.cameras:
            gt_ids, gt_boxes, _ = truth_boxes(cameras[c], truth, max_range)
            hyp_ids, hyp_boxes = hypothesis_boxes(cameras[c], estimates[c], max_range)
            self.image[c].add(gt_ids, gt_boxes, hyp_ids, hyp_boxes)
            self.truth_boxes[c].extend((frame, int(i), *b) for i, b in zip(gt_ids, gt_boxes))
            self.camera_boxes[c].extend((frame, int(i), *b) for i, b in zip(hyp_ids, hyp_boxes))
        net_ids, net_xy = network if network is not None else network_tracks(estimates)
        self.ground.add(truth.ids, truth.positions[:, :2], net_ids, net_xy)
        self.truth_rows.extend((frame, int(i), *p[:2]) for i, p in zip(truth.ids, truth.positions))
        self.network_rows.extend((frame, int(i), *p) for i, p in zip(net_ids, net_xy))
        self.frames += 1

    def metrics(self) -> dict:
        """The scores so far, in the JSON layout of `ommatidia run`."""
        per_camera = {c: acc.score() for c, acc in self.image.items()}
        return {"image_plane": {"median": median_score(per_camera),
                                "per_camera": {c: s.as_dict() for c, s in per_camera.items()}},
                "ground_plane": self.ground.score().as_dict()}
