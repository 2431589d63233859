"""The synthetic sensor: what a camera's person detector and re-ID network would report.

This module defines the difficulty of the tracking problem.  Given the ground truth of a
frame it produces, per camera, noisy person boxes with a noisy foot-point depth and a
unit appearance feature, following the :class:`~sim_bridge.site.SensorModel` numbers:

* occlusion by depth ordering (people nearer the camera hide those behind them, the
  part of a box outside the image counts as hidden) lowers the detection probability
  linearly from ``p_detect_full`` at full visibility to 0 at ``min_visible_fraction``;
* people that are too small, too far or behind the camera are never detected;
* box corners and depth get Gaussian noise, boxes are clipped to the image;
* Poisson false positives look like real people at random ground points in view;
* appearance features mix a component common to everybody, an identity vector, a
  viewpoint-dependent vector and per-detection noise, weighted so that two views of one
  person have mean cosine ``appearance_same`` and two people ``appearance_other``; an
  occluded person's feature is contaminated by its occluder's;
* each detection carries the simulated logo classifier's output
  (:mod:`sim_bridge.classifier`): a real person's from their logo, facing and visible
  fraction, a false positive's from what its pixels would show
  (:func:`~sim_bridge.classifier.phantom_probabilities`), so nothing in a frame tells a
  phantom from a person but the evaluator's ``truth_ids``.  Both are drawn from the
  camera's own classifier stream, so the detections are what they were before the
  classifier existed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from camera_agent.geometry import PinholeCamera

from .classifier import (ClassifierParams, class_probabilities, facing_cosine, logo_pixels,
                         phantom_probabilities)
from .site import SensorModel
from .walkers import GroundTruth

# Each box is sampled on OCCLUSION_GRID x OCCLUSION_GRID points to measure how much of it
# is hidden: 1/64 resolution in visible fraction, cheap enough for 60 people per frame.
OCCLUSION_GRID = 8
# Candidate ground points drawn per requested false positive; points outside the view
# are rejected, and a camera seeing almost no ground gets fewer false positives.
FALSE_POSITIVE_TRIES = 64
FALSE_POSITIVE_RADIUS_M = 0.3
VIEWS = 4  # front, left, back, right appearance vectors per person


@dataclass
class SensorFrame:
    """One camera's detections at one frame."""

    camera_id: str
    frame: int
    time: float            # frame / frame_rate_hz
    camera: PinholeCamera  # pose at this frame
    boxes: np.ndarray      # (n, 4) float64 x1,y1,x2,y2 pixels
    depth: np.ndarray      # (n,) float64 metres, noisy foot-point depth
    features: np.ndarray   # (n, D) float32 unit vectors
    truth_ids: np.ndarray  # (n,) int64 person id, -1 for false positives; diagnostics only
    class_probs: np.ndarray     # (n, G) float64 logo classifier output, uniform if unobserved
    class_observed: np.ndarray  # (n,) bool the classifier saw a logo (phantoms' too)


def _unit_rows(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def visible_fractions(boxes: np.ndarray, depth: np.ndarray, width: int, height: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occlusion by depth ordering, measured on a grid of points inside each box.

    Returns, per box, the visible fraction (not covered by a nearer box and inside the
    image), the fraction covered by nearer boxes, and the index of the nearest box that
    covers part of it (-1 if none).  Boxes with NaNs or non-positive depth (behind the
    camera) are invisible and occlude nothing.
    """
    n = len(boxes)
    if n == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
    valid = np.isfinite(boxes).all(axis=1) & (depth > 0)
    b = np.where(valid[:, None], boxes, 0.0)
    s = (np.arange(OCCLUSION_GRID) + 0.5) / OCCLUSION_GRID
    u = (b[:, 0, None] + (b[:, 2] - b[:, 0])[:, None] * s)[:, :, None]   # (n, g, 1)
    v = (b[:, 1, None] + (b[:, 3] - b[:, 1])[:, None] * s)[:, None, :]   # (n, 1, g)
    u, v = np.broadcast_arrays(u, v)
    u, v = u.reshape(n, OCCLUSION_GRID ** 2), v.reshape(n, OCCLUSION_GRID ** 2)
    in_image = (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
    nearer = valid[None, :] & valid[:, None] & (depth[None, :] < depth[:, None])  # (i, j)
    inside = ((u[:, :, None] >= b[None, None, :, 0]) & (u[:, :, None] <= b[None, None, :, 2])
              & (v[:, :, None] >= b[None, None, :, 1]) & (v[:, :, None] <= b[None, None, :, 3]))
    covered = inside & nearer[:, None, :]                                 # (i, s, j)
    covered_any = covered.any(axis=2)
    visible = np.where(valid, np.mean(in_image & ~covered_any, axis=1), 0.0)
    occluded = np.where(valid, covered_any.mean(axis=1), 0.0)
    touches = covered.any(axis=1)                                         # (i, j)
    nearest = np.argmin(np.where(touches, depth[None, :], np.inf), axis=1)
    occluder = np.where(touches.any(axis=1), nearest, -1)
    return visible, occluded, occluder


def truth_boxes(camera: PinholeCamera, truth: GroundTruth, max_range: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Everyone the evaluator expects a camera to report: people in front of it, within
    ``max_range`` and with a box at least partly inside the image, occluded or not.

    Returns ids (k,), unclipped boxes (k, 4) and ranges (k,).
    """
    boxes, depth = camera.cylinder_boxes(truth.positions, 2 * truth.radii, truth.heights)
    ranges = camera.distance_to(truth.positions)
    with np.errstate(invalid="ignore"):
        overlaps = ((boxes[:, 2] > 0) & (boxes[:, 0] < camera.width)
                    & (boxes[:, 3] > 0) & (boxes[:, 1] < camera.height))
    keep = (depth > 0) & overlaps & (ranges <= max_range)
    return truth.ids[keep], boxes[keep], ranges[keep]


class AppearanceModel:
    """Synthetic re-ID embeddings, shared by every camera of a world.

    A feature is ``a*c + b*u + g*v(phi) + e*n``, normalized: ``c`` is common to everyone,
    ``u`` is the person's identity, ``v(phi)`` rotates through the person's front, left,
    back and right vectors as the viewing angle ``phi`` (camera direction relative to the
    person's heading) goes round, and ``n`` is fresh noise per detection.  With ``c``,
    ``u`` and the view vectors orthonormal, the mean cosine between different people is
    ``a^2`` and between two random views of one person ``a^2 + b^2 + g^2 * 4/pi^2`` (the
    mean dot product of two random ``v``), which fixes the weights from the two targets.
    Per-person vectors are seeded by id, so every camera sees the same person alike.
    """

    VIEW_MEAN_DOT = 4.0 / np.pi ** 2

    def __init__(self, model: SensorModel, seed: np.random.SeedSequence):
        self.dim = model.appearance_dim
        self.seed = seed
        m = self.VIEW_MEAN_DOT
        same, other = model.appearance_same, model.appearance_other
        # View variation takes half of what the noise budget and the identity budget
        # allow, leaving room for both identity and noise.
        g2 = 0.5 * min((1 - same) / (1 - m), (same - other) / m)
        b2 = same - other - g2 * m
        self.weights = np.sqrt([other, b2, g2, 1 - other - b2 - g2])
        self.common = _unit_rows(self._stream(0).standard_normal(self.dim))
        self._row: dict[int, int] = {}
        self._identity = np.zeros((0, self.dim))
        self._views = np.zeros((0, VIEWS, self.dim))

    def _stream(self, *key: int) -> np.random.Generator:
        """A generator keyed below this model's seed: key (0,) is the common vector,
        (1, id) a person's vectors, independent of who was seen first or by whom."""
        return np.random.default_rng(np.random.SeedSequence(
            self.seed.entropy, spawn_key=tuple(self.seed.spawn_key) + key))

    def _basis(self, rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Identity (k, D) and view (k, 4, D) vectors orthonormal to each other and to
        the common vector, for k new people."""
        raw = rng.standard_normal((k, self.dim, 1 + VIEWS + 1))
        raw[:, :, 0] = self.common
        q, _ = np.linalg.qr(raw)
        return q[:, :, 1], np.swapaxes(q[:, :, 2:], 1, 2)

    def _person_vectors(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        new = [int(i) for i in dict.fromkeys(ids.tolist()) if int(i) not in self._row]
        if new:
            parts = [self._basis(self._stream(1, i), 1) for i in new]
            self._identity = np.concatenate([self._identity] + [p[0] for p in parts])
            self._views = np.concatenate([self._views] + [p[1] for p in parts])
            self._row.update({i: len(self._row) + k for k, i in enumerate(new)})
        rows = np.array([self._row[int(i)] for i in ids], dtype=int)
        return self._identity[rows], self._views[rows]

    @staticmethod
    def _view_vector(views: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Unit vector rotating from view k to view k+1 across each quarter turn."""
        quarter = np.mod(phi, 2 * np.pi) / (np.pi / 2)
        k = np.minimum(quarter.astype(int), VIEWS - 1)
        t = (quarter - k) * (np.pi / 2)
        rows = np.arange(len(phi))
        return (np.cos(t)[:, None] * views[rows, k]
                + np.sin(t)[:, None] * views[rows, (k + 1) % VIEWS])

    def _compose(self, identity, views, phi, noise) -> np.ndarray:
        a, b, g, e = self.weights
        return _unit_rows(a * self.common + b * identity + g * self._view_vector(views, phi)
                          + e * noise)

    def features(self, ids: np.ndarray, phi: np.ndarray, rng: np.random.Generator
                 ) -> np.ndarray:
        """Noisy features (k, D) of people ``ids`` seen at viewing angles ``phi``."""
        identity, views = self._person_vectors(ids)
        noise = _unit_rows(rng.standard_normal((len(ids), self.dim)))
        return self._compose(identity, views, phi, noise)

    def clean(self, ids: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Noise-free features (k, D): what an occluder contributes to a hidden person."""
        identity, views = self._person_vectors(ids)
        return self._compose(identity, views, phi, np.zeros((len(ids), self.dim)))

    def unknown(self, k: int, rng: np.random.Generator) -> np.ndarray:
        """Features (k, D) of people nobody has seen (false positives)."""
        identity, views = self._basis(rng, k)
        noise = _unit_rows(rng.standard_normal((k, self.dim)))
        return self._compose(identity, views, rng.uniform(0, 2 * np.pi, k), noise)


def viewing_angles(camera: PinholeCamera, positions: np.ndarray, headings: np.ndarray
                   ) -> np.ndarray:
    """Direction to the camera relative to each person's heading (0: seen from the
    front, pi/2: from the person's left)."""
    to_camera = camera.position[:2] - positions[:, :2]
    return np.arctan2(to_camera[:, 1], to_camera[:, 0]) - headings


class CameraSensor:
    """One camera's detector: turns ground truth into a :class:`SensorFrame`.

    ``rng`` is this camera's own stream, so cameras do not perturb each other's noise;
    ``height_range`` is the pedestrians' height range used for false positives;
    ``classifier`` the logo classifier's constants.  The classifier's randomness (its
    noise, and the false positives' logos and facings) comes from a child of ``rng``
    (``rng.spawn``, which leaves ``rng``'s own draws untouched): it is this camera's own
    like the detection noise, and the detections are the same whatever the classifier
    draws.
    """

    def __init__(self, camera_id: str, camera: PinholeCamera, model: SensorModel,
                 appearance: AppearanceModel, rng: np.random.Generator,
                 height_range: tuple[float, float] = (1.6, 1.95),
                 classifier: ClassifierParams = ClassifierParams()):
        self.camera_id, self.camera, self.model = camera_id, camera, model
        self.appearance, self.rng, self.height_range = appearance, rng, height_range
        self.classifier = classifier
        self.classifier_rng = rng.spawn(1)[0]

    def _noisy(self, cam: PinholeCamera, boxes: np.ndarray, depth: np.ndarray,
               ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corner noise proportional to box height (corners re-sorted so a box stays a
        box), clipping to the image, and range-dependent depth noise."""
        m, rng = self.model, self.rng
        sigma = m.box_noise_frac * (boxes[:, 3] - boxes[:, 1])
        noisy = boxes + sigma[:, None] * rng.standard_normal(boxes.shape)
        x = np.clip(np.sort(noisy[:, [0, 2]], axis=1), 0, cam.width)
        y = np.clip(np.sort(noisy[:, [1, 3]], axis=1), 0, cam.height)
        d_sigma = m.depth_noise_rel * ranges + m.depth_noise_abs
        return (np.column_stack([x[:, 0], y[:, 0], x[:, 1], y[:, 1]]),
                depth + d_sigma * rng.standard_normal(len(depth)))

    def _false_positives(self, cam: PinholeCamera, k: int
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True boxes, depths and ranges of k phantom people at random ground points
        that a real person could be detected at (fewer if the view has little ground)."""
        m, rng = self.model, self.rng
        tries = k * FALSE_POSITIVE_TRIES
        r = m.max_range_m * np.sqrt(rng.random(tries))
        a = rng.uniform(0, 2 * np.pi, tries)
        base = np.column_stack([cam.position[0] + r * np.cos(a), cam.position[1] + r * np.sin(a),
                                np.zeros(tries)])
        heights = rng.uniform(*self.height_range, tries)
        boxes, depth = cam.cylinder_boxes(base, np.full(tries, 2 * FALSE_POSITIVE_RADIUS_M),
                                          heights)
        ranges = cam.distance_to(base)
        with np.errstate(invalid="ignore"):
            foot_u = 0.5 * (boxes[:, 0] + boxes[:, 2])
            ok = ((depth > 0) & (ranges <= m.max_range_m)
                  & (boxes[:, 3] - boxes[:, 1] >= m.min_box_height_px)
                  & (foot_u >= 0) & (foot_u <= cam.width)
                  & (boxes[:, 3] >= 0) & (boxes[:, 3] <= cam.height))
        pick = np.flatnonzero(ok)[:k]
        return boxes[pick], depth[pick], ranges[pick]

    def _classify(self, cam: PinholeCamera, truth: GroundTruth, hit: np.ndarray,
                  depth: np.ndarray, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The logo classifier's output for the detected people ``hit``, from their true
        depth (the logo's image size depends on where the person is, not on the depth
        estimate), visible fraction and facing."""
        facing = facing_cosine(truth.positions[hit, :2], truth.headings[hit],
                               cam.position[:2])
        return class_probabilities(truth.classes[hit],
                                   logo_pixels(cam.focal, depth[hit], self.classifier),
                                   visible[hit], facing, self.classifier_rng, self.classifier)

    def observe(self, truth: GroundTruth, camera: PinholeCamera | None = None) -> SensorFrame:
        """Detections of this frame; ``camera`` overrides the pose (mobile cameras)."""
        cam = camera if camera is not None else self.camera
        boxes, depth = cam.cylinder_boxes(truth.positions, 2 * truth.radii, truth.heights)
        det = self.detect(cam, truth.ids, boxes, depth, cam.distance_to(truth.positions),
                          viewing_angles(cam, truth.positions, truth.headings))
        probs, observed = self._classify(cam, truth, det.hit, depth, det.visible)
        # Drawn after the real people's: a frame's real outputs do not depend on its phantoms.
        fp_probs, fp_observed = phantom_probabilities(
            cam.focal, det.false_positive_depth, self.classifier_rng, self.classifier)
        return SensorFrame(
            camera_id=self.camera_id, frame=truth.frame, time=truth.time, camera=cam,
            boxes=det.boxes, depth=det.depth, features=det.features, truth_ids=det.truth_ids,
            class_probs=np.concatenate([probs, fp_probs])[det.order],
            class_observed=np.concatenate([observed, fp_observed])[det.order])

    def detect(self, cam: PinholeCamera, ids: np.ndarray, boxes: np.ndarray,
               depth: np.ndarray, ranges: np.ndarray, phi: np.ndarray) -> "Detections":
        """The detector on people whose true boxes (n, 4), foot-point depths and ranges
        (n,) and viewing angles ``phi`` (n,) are known: occlusion, misses, appearance,
        box and depth noise, false positives, in no order.  :meth:`observe` gets the
        boxes from the simulated cylinders; a replay of an annotated dataset passes its
        annotated boxes (``cam`` then any camera with the same methods, e.g. a
        :class:`~camera_agent.calibration.CalibratedCamera`)."""
        m, rng = self.model, self.rng
        with np.errstate(invalid="ignore"):
            # Only people whose box meets the image can be seen or hide anyone.
            in_view = np.flatnonzero(
                (depth > 0) & (boxes[:, 2] > 0) & (boxes[:, 0] < cam.width)
                & (boxes[:, 3] > 0) & (boxes[:, 1] < cam.height))
            eligible = ((depth > 0) & (ranges <= m.max_range_m)
                        & (boxes[:, 3] - boxes[:, 1] >= m.min_box_height_px))
        visible, occluded = np.zeros(len(depth)), np.zeros(len(depth))
        occluder = np.full(len(depth), -1)
        vis, occ, who = visible_fractions(boxes[in_view], depth[in_view], cam.width, cam.height)
        visible[in_view], occluded[in_view] = vis, occ
        occluder[in_view] = np.where(who >= 0, in_view[np.maximum(who, 0)], -1)
        ramp = np.clip((visible - m.min_visible_fraction) / (1 - m.min_visible_fraction), 0, 1)
        hit = np.flatnonzero(eligible & (rng.random(len(depth)) < m.p_detect_full * ramp))

        feats = self.appearance.features(ids[hit], phi[hit], rng)
        hidden = occluder[hit] >= 0
        if hidden.any():
            who = occluder[hit][hidden]
            w = occluded[hit][hidden][:, None]
            mixed = (1 - w) * feats[hidden] + w * self.appearance.clean(ids[who], phi[who])
            feats[hidden] = _unit_rows(mixed)
        det_boxes, det_depth = self._noisy(cam, boxes[hit], depth[hit], ranges[hit])

        fp_boxes, fp_true_depth, fp_ranges = self._false_positives(
            cam, rng.poisson(m.false_positive_rate))
        fp_boxes, fp_depth = self._noisy(cam, fp_boxes, fp_true_depth, fp_ranges)
        fp_feats = self.appearance.unknown(len(fp_boxes), rng)

        order = rng.permutation(len(hit) + len(fp_boxes))  # detectors report in no order
        return Detections(
            boxes=np.concatenate([det_boxes, fp_boxes])[order],
            depth=np.concatenate([det_depth, fp_depth])[order],
            features=np.concatenate([feats, fp_feats]).astype(np.float32)[order],
            truth_ids=np.concatenate([ids[hit], np.full(len(fp_boxes), -1)]
                                     ).astype(np.int64)[order],
            hit=hit, visible=visible, false_positive_depth=fp_true_depth, order=order)


@dataclass
class Detections:
    """What :meth:`CameraSensor.detect` reports, in report order, and how it got there."""

    boxes: np.ndarray      # (k, 4) noisy boxes, real detections and false positives
    depth: np.ndarray      # (k,) noisy foot-point depth
    features: np.ndarray   # (k, D) float32
    truth_ids: np.ndarray  # (k,) person id, -1 for false positives
    hit: np.ndarray        # indices of the people detected, in the order before ``order``
    visible: np.ndarray    # (n,) visible fraction of every person given
    false_positive_depth: np.ndarray  # (f,) each phantom's true foot-point depth
    order: np.ndarray      # the permutation from (hits, false positives) to report order
