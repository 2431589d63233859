"""Track files that standard tools can read, so any run can be re-scored outside ommatidia.

Two formats:

* Image-plane boxes in the MOTChallenge text format
  ``frame,id,bb_left,bb_top,bb_width,bb_height,conf,-1,-1,-1``.  MOTChallenge inherited
  MATLAB's 1-based indexing for frames *and* pixels, and its tools (py-motmetrics'
  ``io.loadtxt``, the devkit, TrackEval) undo that.  Internally ommatidia counts frames
  from 0 and pixels from 0, so writing adds 1 to the frame and to ``bb_left``/``bb_top``
  and reading subtracts it again: a file written here and loaded with
  ``motmetrics.io.loadtxt`` gives back our own frame numbers + 1 and our own pixel
  coordinates.
* Ground-plane positions as a CSV with the header ``frame,id,x,y`` (metres, frames as
  used internally, from 0).  There is no standard for this, so it is kept as plain as
  possible for pandas or a spreadsheet.

Readers return ``{frame: (ids, values)}`` with ``ids`` an int64 array and ``values`` an
``(n, 4)`` array of ``x1, y1, x2, y2`` boxes or an ``(n, 2)`` array of ``x, y``, frames in
ascending order.  A malformed file raises :class:`TrackFileError` naming the file, the
line and the reason, because the usual culprit is a hand-edited or foreign file and a
numpy traceback would not say where to look.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

GROUND_HEADER = "frame,id,x,y"

# Tracks per frame as returned by the readers: ids (n,) and the matching coordinates.
FrameTracks = dict[int, tuple[np.ndarray, np.ndarray]]


class TrackFileError(ValueError):
    """A track file could not be parsed; ``path`` and ``line`` (1-based; 0 where the
    format has no line to point at, such as an XML element's attribute) say where."""

    def __init__(self, path: str | Path, line: int, reason: str) -> None:
        super().__init__(f"{path}:{line}: {reason}" if line else f"{path}: {reason}")
        self.path = Path(path)
        self.line = line
        self.reason = reason


def write_mot_boxes(path: str | Path, rows: Iterable[Sequence[float]]) -> None:
    """Write ``(frame, id, x1, y1, x2, y2[, conf])`` rows as a MOTChallenge text file.

    ``frame`` counts from 0 and is written +1; ``x1, y1`` are written +1 (see the module
    docstring).  ``conf`` defaults to 1, which MOTChallenge ground truth reads as "count
    this box" and result files read as full confidence, so the file works in either role.
    """
    lines = []
    for row in rows:
        if len(row) not in (6, 7):
            raise ValueError(f"expected (frame, id, x1, y1, x2, y2[, conf]), got {row!r}")
        frame, track_id, x1, y1, x2, y2 = row[:6]
        conf = row[6] if len(row) == 7 else 1.0
        lines.append(
            f"{_frame_out(frame) + 1},{int(track_id)},{x1 + 1:.3f},{y1 + 1:.3f},"
            f"{x2 - x1:.3f},{y2 - y1:.3f},{conf:g},-1,-1,-1\n"
        )
    _write_lines(path, lines)


def read_mot_boxes(path: str | Path,
                   keep: Callable[[int, list[str]], bool] | None = None) -> FrameTracks:
    """Read a MOTChallenge text file into ``{frame: (ids, boxes_xyxy)}``, frames from 0.

    The first six columns make the box; the others (confidence, class, visibility) are
    accepted and only read by ``keep(line_number, fields)``, which says whether a row
    is read at all (all rows without it, as py-motmetrics does by default, so ground
    truth and result files from other trackers read the same way).
    """
    frames: dict[int, tuple[list[int], list[list[float]]]] = {}
    for number, fields in _data_lines(path):
        if len(fields) < 6:
            raise TrackFileError(path, number, f"expected at least 6 comma-separated fields, got {len(fields)}")
        if keep is not None and not keep(number, fields):
            continue
        frame = _parse_int(path, number, fields[0], "frame") - 1
        if frame < 0:
            raise TrackFileError(path, number, "MOTChallenge frames start at 1")
        track_id = _parse_int(path, number, fields[1], "id")
        left, top, width, height = (_parse_float(path, number, text, name) for text, name in
                                    zip(fields[2:6], ("bb_left", "bb_top", "bb_width", "bb_height")))
        if width < 0 or height < 0:
            raise TrackFileError(path, number, f"negative box size {width:g} x {height:g}")
        x1, y1 = left - 1, top - 1
        _add(frames, path, number, frame, track_id, [x1, y1, x1 + width, y1 + height])
    return _as_arrays(frames, 4)


def write_ground_csv(path: str | Path, rows: Iterable[Sequence[float]]) -> None:
    """Write ``(frame, id, x, y)`` rows, metres, under the header ``frame,id,x,y``."""
    lines = [GROUND_HEADER + "\n"]
    for row in rows:
        if len(row) != 4:
            raise ValueError(f"expected (frame, id, x, y), got {row!r}")
        frame, track_id, x, y = row
        lines.append(f"{_frame_out(frame)},{int(track_id)},{x:.4f},{y:.4f}\n")
    _write_lines(path, lines)


def read_ground_csv(path: str | Path) -> FrameTracks:
    """Read a ground-plane CSV written by :func:`write_ground_csv` into ``{frame: (ids, xy)}``."""
    frames: dict[int, tuple[list[int], list[list[float]]]] = {}
    lines = _data_lines(path)
    first = next(lines, None)
    if first is None or [field.strip() for field in first[1]] != GROUND_HEADER.split(","):
        raise TrackFileError(path, first[0] if first else 1, f"expected the header {GROUND_HEADER!r}")
    for number, fields in lines:
        if len(fields) != 4:
            raise TrackFileError(path, number, f"expected 4 comma-separated fields, got {len(fields)}")
        frame = _parse_int(path, number, fields[0], "frame")
        if frame < 0:
            raise TrackFileError(path, number, "frames start at 0")
        track_id = _parse_int(path, number, fields[1], "id")
        x = _parse_float(path, number, fields[2], "x")
        y = _parse_float(path, number, fields[3], "y")
        _add(frames, path, number, frame, track_id, [x, y])
    return _as_arrays(frames, 2)


def _frame_out(frame: float) -> int:
    """Frames are written as integers; refuse anything that would silently round."""
    if frame != int(frame) or frame < 0:
        raise ValueError(f"frames must be non-negative integers, got {frame!r}")
    return int(frame)


def _write_lines(path: str | Path, lines: list[str]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(lines), encoding="utf-8")


def _data_lines(path: str | Path):
    """Yield ``(line_number, fields)`` for every non-blank line, 1-based numbers."""
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, start=1):
            if line.strip():
                yield number, line.rstrip("\r\n").split(",")


def _parse_float(path: str | Path, number: int, text: str, name: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise TrackFileError(path, number, f"{name} is not a number: {text.strip()!r}") from None
    if not math.isfinite(value):
        raise TrackFileError(path, number, f"{name} is not finite: {text.strip()!r}")
    return value


def _parse_int(path: str | Path, number: int, text: str, name: str) -> int:
    """Integers may be written as ``3`` or ``3.0`` (some trackers write ids as floats)."""
    value = _parse_float(path, number, text, name)
    if not value.is_integer():
        raise TrackFileError(path, number, f"{name} is not an integer: {text.strip()!r}")
    return int(value)


def _add(frames, path, number, frame, track_id, values) -> None:
    """Append one row to its frame; an id twice in one frame would make matching ambiguous."""
    ids, rows = frames.setdefault(frame, ([], []))
    if track_id in ids:
        raise TrackFileError(path, number, f"id {track_id} appears twice in the same frame")
    ids.append(track_id)
    rows.append(values)


def _as_arrays(frames, width: int) -> FrameTracks:
    return {
        frame: (np.asarray(ids, dtype=np.int64), np.asarray(rows, dtype=np.float64).reshape(-1, width))
        for frame, (ids, rows) in sorted(frames.items())
    }
