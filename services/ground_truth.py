"""Ground-truth boxes of a real video: CAVIAR/CVML XML (PETS 2009) or MOTChallenge text.

Both read into the readers' layout of :mod:`services.export`, ``{frame: (ids, boxes)}``
with frames counted from 0 like the video's and boxes ``(x1, y1, x2, y2)`` pixels, so
that one scoring loop serves either.  A CVML ``<box>`` is given by its centre and size
(``xc, yc, w, h``); its ``<frame number>`` is already the video's 0-based index.  Only
``<objectlist>`` persons are read: a ``<group>`` box spans several of them and is not a
target.  A malformed file is a :class:`services.export.TrackFileError` naming the file
and the line.
"""

from __future__ import annotations

from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from .export import FrameTracks, TrackFileError, read_mot_boxes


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


def read_ground_truth(path: str | Path) -> FrameTracks:
    """Ground truth by its kind: ``.xml`` is CVML, anything else MOTChallenge text."""
    if not Path(path).is_file():
        raise TrackFileError(path, 0, "no such ground-truth file")
    return read_cvml_boxes(path) if Path(path).suffix.lower() == ".xml" else read_mot_boxes(path)
