"""Scores of the active classification: the paper's TC and P, and the time
until everybody is classified correctly.

* TC, "trackers classified": the percentage of trackers whose belief's maximum exceeds
  the threshold (0.95).
* P, precision: the percentage of trackers that are classified (as for TC) with the
  class of the person they track.

Trackers are matched to the ground truth one-to-one by linear sum assignment on the
ground-plane distance, with the 1 m gate of the ground-plane tracking metric
(:class:`services.metrics.GroundPlaneAccumulator`), so "the person a tracker tracks" means
the same thing in both scores.  A tracker matched to nobody (a false track, or one more
than a gate away) counts in the denominator of both TC and P and is never correct: P
then also charges the tracker for tracking nobody, and TC and P share a denominator so
that P <= TC always.
"""

from __future__ import annotations

import numpy as np

from camera_agent.association import FORBIDDEN, assign, euclidean_xy
from drone_agent.beliefs import CLASSIFIED_THRESHOLD


def match_trackers(tracker_xy: np.ndarray, truth_xy: np.ndarray, gate_m: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matches (tracker indices, truth indices) of least total ground-plane
    distance among pairs at most ``gate_m`` apart (the tracker's Hungarian assignment,
    pairs beyond the gate forbidden)."""
    distance = euclidean_xy(tracker_xy, truth_xy)
    return assign(np.where(distance <= gate_m, distance, FORBIDDEN))


def _check_xy(xy: np.ndarray, name: str) -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    if xy.size == 0:  # an empty list has no shape to check
        xy = xy.reshape(0, 2)
    if xy.ndim != 2 or xy.shape[1] != 2 or not np.isfinite(xy).all():
        raise ValueError(f"{name} must be finite with shape (n, 2), got {xy.shape}")
    return xy


def classification_scores(tracker_xy: np.ndarray, beliefs: np.ndarray, truth_xy: np.ndarray,
                          truth_classes: np.ndarray, threshold: float = CLASSIFIED_THRESHOLD,
                          gate_m: float = 1.0) -> dict:
    """TC and P (percent) of one frame, with the counts behind them.

    ``tracker_xy`` (n, 2) and ``beliefs`` (n, G): each tracker's ground-plane position
    and class belief; ``truth_xy`` (m, 2) and ``truth_classes`` (m,): the people present.
    With no trackers TC and P are None (no percentage of nothing).  ``all_correct`` says
    every person present has a matched tracker classified with the right class (False
    with nobody present, so an empty frame does not end :func:`time_to_all_s`).
    """
    tracker_xy, truth_xy = _check_xy(tracker_xy, "tracker_xy"), _check_xy(truth_xy, "truth_xy")
    beliefs = np.asarray(beliefs, dtype=float)
    truth_classes = np.asarray(truth_classes)
    n, m = len(tracker_xy), len(truth_xy)
    if beliefs.ndim != 2 or len(beliefs) != n or beliefs.shape[1] < 2:
        raise ValueError(f"beliefs must have shape ({n}, G) with G >= 2, got {beliefs.shape}")
    if truth_classes.shape != (m,) or (m and not np.issubdtype(truth_classes.dtype, np.integer)):
        raise ValueError(f"truth_classes must be {m} integers, got shape "
                         f"{truth_classes.shape} dtype {truth_classes.dtype}")
    if np.any((truth_classes < 0) | (truth_classes >= beliefs.shape[1])):
        raise ValueError(f"truth_classes must lie in [0, {beliefs.shape[1]})")
    if not 0 < threshold < 1:
        raise ValueError(f"threshold must lie in (0, 1), got {threshold}")
    if not gate_m > 0:
        raise ValueError(f"gate_m must be > 0, got {gate_m}")

    classified = beliefs.max(axis=1) > threshold
    tracker, truth = match_trackers(tracker_xy, truth_xy, gate_m)
    right = classified[tracker] & (beliefs[tracker].argmax(axis=1) == truth_classes[truth])
    correct = int(right.sum())
    return {
        "tc": 100.0 * classified.sum() / n if n else None,
        "p": 100.0 * correct / n if n else None,
        "trackers": n,
        "classified": int(classified.sum()),
        "correct": correct,
        "matched": len(tracker),
        "people": m,
        "all_correct": bool(m) and correct == m,
    }


def time_to_all_s(times: np.ndarray, all_correct: np.ndarray) -> float | None:
    """The first time (s) at which every person present was classified correctly (the
    ``all_correct`` of :func:`classification_scores` per frame), None if never."""
    times, all_correct = np.asarray(times, dtype=float), np.asarray(all_correct, dtype=bool)
    if times.ndim != 1 or times.shape != all_correct.shape:
        raise ValueError(f"times and all_correct must be 1-d of one length, got "
                         f"{times.shape} and {all_correct.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError("times must increase")
    done = np.flatnonzero(all_correct)
    return float(times[done[0]]) if len(done) else None


class ClassificationAccumulator:
    """TC, P and time to classify everybody over a run, for each classifying camera
    (the drones; the static cameras in the static baseline).

    Each camera is scored on the trackers it reports and the beliefs it holds for them.
    TC and P are those of the run's last frame (what the system knows in the end), the
    time is the first frame's at which everybody present was classified correctly.
    The run's figures are the median over the cameras, the paper's rule for its static
    baseline (sec. 6.3), applied to the drones too so that the two compare; a camera
    that never classified everybody counts as infinitely slow in the median.
    """

    def __init__(self, cameras: list[str], gate_m: float = 1.0):
        self.cameras, self.gate_m = list(cameras), gate_m
        self.times: list[float] = []
        self.all_correct: dict[str, list[bool]] = {c: [] for c in self.cameras}
        self.last: dict[str, dict] = {}

    def add(self, time: float, truth_xy: np.ndarray, truth_classes: np.ndarray,
            views: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """One frame: ``views`` maps each camera to its trackers' ground positions (n, 2)
        and their beliefs (n, G)."""
        self.times.append(float(time))
        for c in self.cameras:
            xy, beliefs = views[c]
            scores = classification_scores(xy, beliefs, truth_xy, truth_classes,
                                           gate_m=self.gate_m)
            self.all_correct[c].append(scores["all_correct"])
            self.last[c] = scores

    def score(self) -> dict:
        """``{"tc", "p", "time_to_all_s", "per_camera": {camera: the same}}``; TC and P
        are None when no camera reported a tracker, the time None when the median
        camera never classified everybody."""
        per_camera = {}
        for c in self.cameras:
            last = self.last.get(c, {"tc": None, "p": None})
            per_camera[c] = {"tc": last["tc"], "p": last["p"], "time_to_all_s": (
                time_to_all_s(np.asarray(self.times), np.asarray(self.all_correct[c]))
                if self.times else None)}

        def median(key: str, missing: float | None) -> float | None:
            values = [v[key] if v[key] is not None else missing for v in per_camera.values()]
            values = [v for v in values if v is not None]
            if not values:
                return None
            m = float(np.median(values))
            return None if np.isinf(m) else m

        return {"tc": median("tc", None), "p": median("p", None),
                "time_to_all_s": median("time_to_all_s", np.inf), "per_camera": per_camera}
