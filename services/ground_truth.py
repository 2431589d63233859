"""Ground-truth boxes of a real video: CAVIAR/CVML XML (PETS 2009) or MOTChallenge text.

Both read into the readers' layout of :mod:`services.export`, ``{frame: (ids, boxes)}``
with frames counted from 0 like the video's and boxes ``(x1, y1, x2, y2)`` pixels, so
that one scoring loop serves either.  A CVML ``<box>`` is given by its centre and size
(``xc, yc, w, h``); its ``<frame number>`` is already the video's 0-based index.  Only
``<objectlist>`` persons are read: a ``<group>`` box spans several of them and is not a
target.  A malformed file is a :class:`services.export.TrackFileError` naming the file
and the line.

MOTChallenge ground truth (MOT16 / MOT17 / MOT20) marks rows that are not scored: its
7th column is 0 for a row to ignore, its 8th the class.  As the benchmark's own
evaluation does, the targets are the pedestrians (class 1) not marked 0; the
distractors (a person on a vehicle 2, a static person 7, a distractor 8, a reflection
12) are not targets either, and a track box matching one (IoU 0.5) is not counted at
all rather than as a false positive.  Other classes (vehicles, occluders) are no
people.  Rows without a class (MOT15, our own exports: -1) are pedestrians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
from scipy.optimize import linear_sum_assignment

from .export import FrameTracks, TrackFileError, read_mot_boxes
from .metrics import iou_matrix

PEDESTRIAN = 1
DISTRACTORS = (2, 7, 8, 12)
DISTRACTOR_IOU = 0.5
_EMPTY = (np.zeros(0, dtype=np.int64), np.zeros((0, 4)))


@dataclass(frozen=True)
class GroundTruth:
    """The people to score against per frame, and the boxes that are neither targets
    nor false positives when a track covers them (MOTChallenge's distractors)."""

    targets: FrameTracks
    distractors: FrameTracks = field(default_factory=dict)

    def scored(self, frame: int, ids: np.ndarray, boxes: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(true ids, true boxes, track ids, track boxes) of ``frame`` to score, the
        tracks matched one to one (IoU >= 0.5) with a distractor left out."""
        gt_ids, gt_boxes = self.targets.get(frame, _EMPTY)
        _, near = self.distractors.get(frame, _EMPTY)
        if len(near) and len(boxes):
            overlap = iou_matrix(near, boxes)
            rows, cols = linear_sum_assignment(-overlap)
            drop = cols[overlap[rows, cols] >= DISTRACTOR_IOU]
            keep = np.setdiff1d(np.arange(len(boxes)), drop)
            ids, boxes = ids[keep], boxes[keep]
        return gt_ids, gt_boxes, ids, boxes


def read_cvml_boxes(path: str | Path) -> FrameTracks:
    """Persons' boxes of a CAVIAR/CVML XML file (``gt_file_format.txt`` of PETS)."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as err:
        raise TrackFileError(path, err.position[0], f"not well-formed XML ({err.msg})") from None
    except OSError as err:
        raise TrackFileError(path, 0, err.strerror or str(err)) from None
    if root.tag != "dataset":
        raise TrackFileError(path, 1, f"a CVML file has a <dataset> root, not <{root.tag}>")
    frames: FrameTracks = {}
    for frame in root.iter("frame"):
        number = _attribute(path, frame, "number", int)
        ids, boxes = [], []
        for obj in frame.iterfind("objectlist/object"):
            box = obj.find("box")
            if box is None:
                raise TrackFileError(path, 0, f"frame {number}: an <object> without a <box>")
            xc, yc, w, h = (_attribute(path, box, k, float) for k in ("xc", "yc", "w", "h"))
            ids.append(_attribute(path, obj, "id", int))
            boxes.append((xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2))
        frames[number] = (np.array(ids, dtype=np.int64),
                          np.array(boxes, dtype=float).reshape(-1, 4))
    return dict(sorted(frames.items()))


def _attribute(path, element, name: str, kind):
    text = element.get(name)
    try:
        return kind(text)
    except (TypeError, ValueError):
        raise TrackFileError(path, 0, f"<{element.tag}> has {name}={text!r}, expected "
                                      f"{'an integer' if kind is int else 'a number'}") from None


def read_ground_truth(path: str | Path) -> GroundTruth:
    """Ground truth by its kind: ``.xml`` is CVML, anything else MOTChallenge text."""
    if not Path(path).is_file():
        raise TrackFileError(path, 0, "no such ground-truth file")
    if Path(path).suffix.lower() == ".xml":
        return GroundTruth(read_cvml_boxes(path))
    return GroundTruth(read_mot_boxes(path, lambda n, f: _mot_class(path, n, f) == PEDESTRIAN
                                      and _mot_flag(path, n, f) != 0),
                       read_mot_boxes(path, lambda n, f: _mot_class(path, n, f) in DISTRACTORS))


def _mot_flag(path, number: int, fields: list[str]) -> float:
    """The 7th column: 0 marks a ground-truth row to ignore (absent: scored)."""
    return _mot_number(path, number, fields, 6, "conf", 1.0)


def _mot_class(path, number: int, fields: list[str]) -> int:
    """The 8th column, the object's class; -1 or absent: a pedestrian."""
    value = int(_mot_number(path, number, fields, 7, "class", PEDESTRIAN))
    return PEDESTRIAN if value == -1 else value


def _mot_number(path, number: int, fields: list[str], column: int, name: str,
                absent: float) -> float:
    if len(fields) <= column or not fields[column].strip():
        return absent
    try:
        return float(fields[column])
    except ValueError:
        raise TrackFileError(path, number, f"{name} {fields[column].strip()!r} is not a "
                                           "number") from None
