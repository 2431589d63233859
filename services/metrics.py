"""CLEAR MOT and identity (IDF1) scores, per camera on boxes and network-wide on the ground.

py-motmetrics does the frame-by-frame matching (carry-over of previous matches, then
Hungarian assignment), the event counting and the global identity matching behind IDF1,
so the numbers agree with what the benchmarks publish.  The distance matrices are built
here in vectorised numpy rather than with ``motmetrics.distances``: that is the hot path,
and ``motmetrics.distances.iou_matrix`` calls ``np.asfarray``, which numpy 2 removed, so
going through it would need a numpy monkeypatch.  Event merging
(``MOTAccumulator.merge_event_dataframes``) relies on ``DataFrame.append``, removed in
pandas 2, so each accumulator is scored on its own and :func:`median_score` combines the
finished scores instead of merging events.

Conventions:

* MOTA, MOTP, IDF1, precision and recall are percentages, as in the paper.
* Image plane: a pair may match when IoU >= threshold; MOTP is the mean IoU of matched
  pairs in percent (motmetrics reports the mean distance ``1 - IoU``; we convert).
* Ground plane: a pair may match when the Euclidean distance <= gate; MOTP is
  ``100 * (1 - mean matched distance / gate)``, so 100 is perfect localisation and 0
  means every match sat on the gate -- the same "higher is better" reading as the
  image-plane MOTP.
* ``num_matches`` counts every matched ground-truth/hypothesis pair, identity switches
  included (the CLEAR MOT true positives), so ``num_gt == num_matches + fn``.
* Runaway tracks (:class:`FarTrackCount`): ``far_fp_fraction`` is the fraction of the
  reported ground-plane track-frames farther than ``FAR_TRACK_M`` from every person
  present in the frame (in the evaluation range or not).
* Degenerate sequences (no ground truth, no hypotheses, no matches) have ratios with a
  zero denominator.  Rather than NaN or infinity we clamp every denominator to at least
  1, as TrackEval does: precision, recall, IDF1 and MOTP become 0, and MOTA becomes
  ``-100 * fp`` when there is no ground truth (0 when there are no hypotheses either).
  Whenever the denominator is positive the value is exactly motmetrics'.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path

import motmetrics as mm
import numpy as np

from services.export import read_ground_csv, read_mot_boxes

IMAGE_IOU = 0.3
"""The least IoU at which a tracker's box matches a ground-truth box: the evaluator's
(sec. 6.2) and, by default, :func:`score_mot_files`', so a re-scored export gives the
run's own numbers."""
GROUND_GATE_M = 1.0
"""The farthest, in metres, a ground-plane track may be from a person and still match:
the evaluator's and, by default, :func:`score_ground_files`'."""
FAR_TRACK_M = 2.0
"""A ground-plane track farther than this, in metres, from every person present in its
frame is a runaway (see :class:`FarTrackCount`): twice the gate, so a track that merely
lags or sits between two people near it is not one."""

# Names as motmetrics knows them; num_detections is its count of matches + switches.
_MM_METRICS = [
    "num_frames", "num_objects", "num_predictions", "num_detections", "num_false_positives",
    "num_misses", "num_switches", "mota", "motp", "idf1", "precision", "recall",
    "mostly_tracked", "mostly_lost",
]


@dataclass(frozen=True)
class MotScore:
    """One sequence's scores: ratios in percent, the rest counts (see the module docstring)."""

    mota: float
    motp: float
    idf1: float
    precision: float
    recall: float
    fp: int
    fn: int
    idsw: int
    num_gt: int
    num_matches: int
    num_frames: int
    mostly_tracked: int
    mostly_lost: int

    def as_dict(self) -> dict:
        """Plain ``dict`` of builtin numbers, ready for JSON."""
        return asdict(self)


class _Accumulator:
    """Feeds frames to one ``MOTAccumulator`` and turns its events into a :class:`MotScore`.

    Subclasses supply the distance matrix (NaN where a pair may not match) and the map
    from motmetrics' mean matched distance to a MOTP percentage.
    """

    _dim: int

    def __init__(self) -> None:
        self._acc = mm.MOTAccumulator(auto_id=True)
        self._gt_table: dict[int, int] = {}
        self._hyp_table: dict[int, int] = {}

    def _distances(self, gt: np.ndarray, hyp: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _motp_percent(self, mean_distance: float) -> float:
        raise NotImplementedError

    def _update(self, gt_ids, gt_values, hyp_ids, hyp_values) -> None:
        gt_ids, gt_values = _frame_arrays(gt_ids, gt_values, self._dim, "gt")
        hyp_ids, hyp_values = _frame_arrays(hyp_ids, hyp_values, self._dim, "hyp")
        self._acc.update(_compact(gt_ids, self._gt_table), _compact(hyp_ids, self._hyp_table),
                         self._distances(gt_values, hyp_values))

    def score(self) -> MotScore:
        """Score every frame added so far; zero denominators follow the module's clamping rule."""
        row = mm.metrics.create().compute(self._acc, metrics=_MM_METRICS, return_dataframe=False)
        num_gt, num_hyp = int(row["num_objects"]), int(row["num_predictions"])
        fp, matches = int(row["num_false_positives"]), int(row["num_detections"])
        return MotScore(
            # 100.0 * -fp rather than -100.0 * fp, so that no false positives give 0.0, not -0.0.
            mota=100.0 * float(row["mota"]) if num_gt else 100.0 * -fp,
            motp=self._motp_percent(float(row["motp"])) if matches else 0.0,
            idf1=100.0 * float(row["idf1"]) if num_gt + num_hyp else 0.0,
            precision=100.0 * float(row["precision"]) if num_hyp else 0.0,
            recall=100.0 * float(row["recall"]) if num_gt else 0.0,
            fp=fp,
            fn=int(row["num_misses"]),
            idsw=int(row["num_switches"]),
            num_gt=num_gt,
            num_matches=matches,
            num_frames=int(row["num_frames"]),
            mostly_tracked=int(row["mostly_tracked"]),
            mostly_lost=int(row["mostly_lost"]),
        )


def _compact(ids: np.ndarray, table: dict[int, int]) -> np.ndarray:
    """Small consecutive stand-ins for ids.  motmetrics keeps ids in float64 columns, so
    large int64 ids (consensus ids use the high bits) would collide above 2**53."""
    return np.array([table.setdefault(int(i), len(table)) for i in ids], dtype=np.int64)


class ImagePlaneAccumulator(_Accumulator):
    """Per-camera accumulation of frames of boxes, IoU matching."""

    _dim = 4

    def __init__(self, iou_threshold: float = IMAGE_IOU) -> None:
        """``iou_threshold``: the least IoU at which a ground-truth box and a hypothesis may match."""
        super().__init__()
        self.iou_threshold = iou_threshold

    def add(self, gt_ids, gt_boxes, hyp_ids, hyp_boxes) -> None:
        """Add one frame: ids are int arrays, boxes ``(n, 4)`` ``x1, y1, x2, y2`` pixels; either side may be empty."""
        self._update(gt_ids, gt_boxes, hyp_ids, hyp_boxes)

    def _distances(self, gt: np.ndarray, hyp: np.ndarray) -> np.ndarray:
        # Same operations and the same strict ``1 - IoU > 1 - threshold`` cut as
        # motmetrics.distances.iou_matrix, so pairs on the threshold decide identically.
        distance = 1.0 - iou_matrix(gt, hyp)
        return np.where(distance > 1.0 - self.iou_threshold, np.nan, distance)

    def _motp_percent(self, mean_distance: float) -> float:
        return 100.0 * (1.0 - mean_distance)


class GroundPlaneAccumulator(_Accumulator):
    """Network-level accumulation on the ground plane, Euclidean gate."""

    _dim = 2

    def __init__(self, gate_m: float = GROUND_GATE_M) -> None:
        """``gate_m``: the farthest, in metres, a hypothesis may be from a ground-truth position and still match."""
        super().__init__()
        if gate_m <= 0:
            raise ValueError(f"gate_m must be positive, got {gate_m}")
        self.gate_m = gate_m

    def add(self, gt_ids, gt_xy, hyp_ids, hyp_xy) -> None:
        """Add one frame: ids are int arrays, positions ``(n, 2)`` metres; either side may be empty."""
        self._update(gt_ids, gt_xy, hyp_ids, hyp_xy)

    def _distances(self, gt: np.ndarray, hyp: np.ndarray) -> np.ndarray:
        distance = np.linalg.norm(gt[:, None, :] - hyp[None, :, :], axis=-1)
        return np.where(distance > self.gate_m, np.nan, distance)

    def _motp_percent(self, mean_distance: float) -> float:
        return 100.0 * (1.0 - mean_distance / self.gate_m)


@dataclass
class FarTrackCount:
    """Runaway trackers: of a tracker's reported track-frames, how many lie more than
    ``far_m`` from every person present in their frame.  MOTA's false positives also
    count a track a few decimetres past the gate; this counts only the ones far from
    anybody.  With no track-frames the fraction is 0 (the module's clamping rule)."""

    far_m: float = FAR_TRACK_M
    track_frames: int = 0
    far_track_frames: int = 0

    def add(self, present_xy: np.ndarray, track_xy: np.ndarray) -> None:
        """Add one frame: everyone present (m, 2) and the reported tracks (n, 2), metres;
        with nobody present every track is far."""
        far = far_from_everyone(present_xy, track_xy, self.far_m)
        self.track_frames += len(far)
        self.far_track_frames += int(far.sum())

    def as_dict(self) -> dict:
        """The JSON's ``far_fp_fraction``, ``far_track_frames`` and ``track_frames``."""
        return {"far_fp_fraction": self.far_track_frames / max(self.track_frames, 1),
                "far_track_frames": self.far_track_frames, "track_frames": self.track_frames}


def far_from_everyone(present_xy: np.ndarray, track_xy: np.ndarray,
                      far_m: float = FAR_TRACK_M) -> np.ndarray:
    """Which tracks (n, 2) lie more than ``far_m`` from every position of ``present_xy``
    (m, 2); all of them when nobody is present."""
    present_xy = np.asarray(present_xy, dtype=np.float64).reshape(-1, 2)
    track_xy = np.asarray(track_xy, dtype=np.float64).reshape(-1, 2)
    if len(present_xy) == 0:
        return np.ones(len(track_xy), dtype=bool)
    distance = np.linalg.norm(track_xy[:, None, :] - present_xy[None, :, :], axis=-1)
    return distance.min(axis=1) > far_m


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in ``a`` (n, 4) with every box in ``b`` (m, 4), ``x1, y1, x2, y2``.

    Boxes that do not overlap get 0 even when both are degenerate (zero area), where the
    plain ratio would be 0 / 0.
    """
    a, b = a[:, None, :], b[None, :, :]
    size = np.maximum(np.minimum(a[..., 2:], b[..., 2:]) - np.maximum(a[..., :2], b[..., :2]), 0.0)
    intersection = size.prod(axis=-1)
    union = (np.maximum(a[..., 2:] - a[..., :2], 0.0).prod(axis=-1)
             + np.maximum(b[..., 2:] - b[..., :2], 0.0).prod(axis=-1) - intersection)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(intersection == 0, 0.0, intersection / union)


def median_score(scores: dict[str, MotScore]) -> dict:
    """Median of every :class:`MotScore` field over cameras (the paper reports per-camera medians).

    Counts come back as floats, since the median of an even number of cameras may fall
    between two integers.
    """
    if not scores:
        raise ValueError("median_score needs at least one score")
    return {f.name: float(np.median([getattr(s, f.name) for s in scores.values()])) for f in fields(MotScore)}


def score_mot_files(gt_path: str | Path, hyp_path: str | Path,
                    iou_threshold: float = IMAGE_IOU) -> MotScore:
    """Score a MOTChallenge result file against a ground-truth file (``CAM_tracks.txt``
    against ``CAM_gt.txt`` of ``ommatidia run --out``)."""
    return _score_files(ImagePlaneAccumulator(iou_threshold), read_mot_boxes(gt_path),
                        read_mot_boxes(hyp_path))


def score_ground_files(gt_path: str | Path, hyp_path: str | Path,
                       gate_m: float = GROUND_GATE_M) -> MotScore:
    """Score a ground-plane CSV of tracks against one of ground truth
    (``network_tracks.csv`` against ``ground_truth.csv`` of ``ommatidia run --out``)."""
    return _score_files(GroundPlaneAccumulator(gate_m), read_ground_csv(gt_path),
                        read_ground_csv(hyp_path))


def _score_files(accumulator: _Accumulator, gt: dict, hyp: dict) -> MotScore:
    """Frames are aligned by frame number; a frame present in only one file counts as all
    misses or all false positives, as in py-motmetrics' ``compare_to_groundtruth``, and
    a frame in neither file is not counted (so ``num_frames`` counts frames with a row)."""
    empty = (np.empty(0, dtype=np.int64), np.empty((0, accumulator._dim)))
    for frame in sorted(gt.keys() | hyp.keys()):
        accumulator.add(*gt.get(frame, empty), *hyp.get(frame, empty))
    return accumulator.score()


def _frame_arrays(ids, values, dim: int, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Ids as int64 and values as ``(n, dim)`` floats, empty inputs included, lengths checked."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    values = np.asarray(values, dtype=np.float64).reshape(-1, dim)
    if len(ids) != len(values):
        raise ValueError(f"{side}: {len(ids)} ids but {len(values)} rows of coordinates")
    return ids, values

