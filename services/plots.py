"""Bird's-eye view of a run: scene, cameras and their fields of view, and the last
seconds of the ground truth and of the network's tracks (coloured by consensus id).

Only a trailing window is drawn (:data:`DEFAULT_TRAIL_S`): a dense run's every path at
once (50 people over 700 frames) is a solid tangle.  Each trail fades from old to new,
and the last frame is marked: people as grey circles, tracks as diamonds in their
consensus id's colour, so a track far from every circle is a runaway tracker; that
frame's errors in red (a person no track covers, a track that covers nobody, as the
ground-plane score counts them); drones as their dashed paths ending in a triangle."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim_bridge.site import Site

from .metrics import GROUND_GATE_M

DEFAULT_TRAIL_S = 10.0
"""Seconds of trail drawn by default: long enough to show where a person or a track came
from across a crossing (a walker covers about 13 m), short enough that fifty of them stay
apart."""
OLDEST_ALPHA = 0.1
"""Opacity of a trail's oldest segment; its newest is opaque."""


def trail_start(frames: np.ndarray, frame_rate_hz: float, trail_s: float) -> int:
    """The first frame drawn: the last ``trail_s`` seconds (at least the last frame)
    before and including the latest of ``frames``; every frame for an infinite
    ``trail_s``."""
    if not trail_s > 0:
        raise ValueError(f"trail_s must be positive, got {trail_s}")
    if len(frames) == 0:
        return 0
    first, last = int(np.min(frames)), int(np.max(frames))
    if not np.isfinite(trail_s):
        return first
    return max(first, last - max(int(np.ceil(trail_s * frame_rate_hz)), 1) + 1)


def trail_segments(rows: list[tuple], start: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``(frame, id, x, y)`` rows from frame ``start`` on as line segments between
    one id's consecutive frames (a frame it is missing from breaks its trail).

    Returns (ids (k,), segments (k, 2, 2) metres, frame each segment ends at (k,))."""
    empty = np.zeros(0, dtype=np.int64), np.zeros((0, 2, 2)), np.zeros(0, dtype=np.int64)
    if not rows:
        return empty
    # ids stay integers: consensus ids do not survive a trip through float64
    ids = np.array([r[1] for r in rows], dtype=np.int64)
    frames = np.array([r[0] for r in rows], dtype=np.int64)
    xy = np.array([(r[2], r[3]) for r in rows], dtype=float)
    keep = frames >= start
    ids, frames, xy = ids[keep], frames[keep], xy[keep]
    order = np.lexsort((frames, ids))
    ids, frames, xy = ids[order], frames[order], xy[order]
    joined = (ids[1:] == ids[:-1]) & (frames[1:] == frames[:-1] + 1)
    if not joined.any():
        return empty
    segments = np.stack([xy[:-1][joined], xy[1:][joined]], axis=1)
    return ids[1:][joined], segments, frames[1:][joined]


def positions_at(rows: list[tuple], frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(ids, positions (n, 2)) of the ``(frame, id, x, y)`` rows at ``frame``."""
    at = [r for r in rows if r[0] == frame]
    return (np.array([r[1] for r in at], dtype=np.int64),
            np.array([(r[2], r[3]) for r in at], dtype=float).reshape(-1, 2))


def window_label(start: int, last: int, frame_rate_hz: float, everything: bool) -> str:
    """What the title says is drawn: frames ``start`` to ``last``, every frame of the
    run or its last seconds."""
    seconds = f"{(last - start + 1) / frame_rate_hz:g} s"
    if everything:
        return f"every frame ({start}-{last}, {seconds})"
    return f"last {seconds} (frames {start}-{last})"


def frame_matches(people_xy: np.ndarray, tracks_xy: np.ndarray, gate_m: float = GROUND_GATE_M
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The people (rows) and tracks (columns) matched one-to-one at one frame, nearest
    first within the ``gate_m`` metre gate (as :class:`services.metrics.
    GroundPlaneAccumulator` matches a frame)."""
    from scipy.optimize import linear_sum_assignment
    if not (len(people_xy) and len(tracks_xy)):
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    d = np.linalg.norm(people_xy[:, None] - tracks_xy[None], axis=2)
    r, c = linear_sum_assignment(np.where(d <= gate_m, d, 1e6))
    ok = d[r, c] <= gate_m
    return r[ok], c[ok]


def frame_errors(people_xy: np.ndarray, tracks_xy: np.ndarray, gate_m: float = GROUND_GATE_M
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Which people (n,) no track covers and which tracks (m,) cover nobody at one frame:
    the misses and false tracks of the ground-plane score (:func:`frame_matches`)."""
    missed = np.ones(len(people_xy), dtype=bool)
    false = np.ones(len(tracks_xy), dtype=bool)
    rows, cols = frame_matches(people_xy, tracks_xy, gate_m)
    missed[rows], false[cols] = False, False
    return missed, false


def birds_eye(site: Site, truth_rows: list[tuple], track_rows: list[tuple], path: Path,
              title: str, trail_s: float = DEFAULT_TRAIL_S,
              drone_rows: list[tuple] = ()) -> Path:
    """Write the PNG of the last ``trail_s`` seconds (``math.inf``: every frame) and
    return its path.  ``drone_rows``: (frame, drone, x, y) where each drone truly was,
    drawn as a dashed path ending in a triangle."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Polygon, Rectangle

    b = site.bounds
    aspect = (b.y_max - b.y_min) / (b.x_max - b.x_min)
    fig, ax = plt.subplots(figsize=(12, max(3.0, 12 * aspect + 1.0)), dpi=110)
    for r in site.walkable_rects():
        ax.add_patch(Rectangle((r[0], r[1]), r[2] - r[0], r[3] - r[1], color="0.93", lw=0))
    ax.add_patch(Rectangle((b.x_min, b.y_min), b.x_max - b.x_min, b.y_max - b.y_min,
                           fill=False, color="0.4", lw=1))
    for cam_id, cam in site.camera_models().items():
        fwd = cam.rotation[:2, 0] / max(np.linalg.norm(cam.rotation[:2, 0]), 1e-9)
        half = np.arctan2(cam.width / 2, cam.focal)
        reach = site.sensor.max_range_m
        wedge = [cam.position[:2]]
        for a in np.linspace(-half, half, 15):
            c, s = np.cos(a), np.sin(a)
            wedge.append(cam.position[:2] + reach * np.array([c * fwd[0] - s * fwd[1],
                                                              s * fwd[0] + c * fwd[1]]))
        ax.add_patch(Polygon(np.array(wedge), closed=True, alpha=0.08, color="tab:blue"))
        ax.plot(*cam.position[:2], "s", color="tab:blue")
        ax.annotate(cam_id, cam.position[:2], textcoords="offset points", xytext=(4, 4))

    frames = np.array([r[0] for rows in (truth_rows, track_rows, drone_rows) for r in rows],
                      dtype=np.int64)
    rate = site.frame_rate_hz
    start = trail_start(frames, rate, trail_s)
    last = int(frames.max()) if len(frames) else 0
    span = max(last - start, 1)
    cmap = plt.get_cmap("tab20")
    track_ids = np.unique(np.array([r[1] for r in track_rows], dtype=np.int64))

    def colours(ids: np.ndarray, grey: bool) -> np.ndarray:
        if grey:
            return np.tile(matplotlib.colors.to_rgba("0.35"), (len(ids), 1))
        return np.array(cmap(np.searchsorted(track_ids, ids) % 20)).reshape(-1, 4)

    for rows, grey, width in ((truth_rows, True, 2.5), (track_rows, False, 1.2)):
        ids, segments, ends = trail_segments(rows, start)
        rgba = colours(ids, grey)
        # fade: a segment ending at the last frame opaque, one from ``start`` OLDEST_ALPHA
        age = (last - ends) / span
        rgba[:, 3] = (0.6 if grey else 1.0) * (1 - (1 - OLDEST_ALPHA) * age)
        ax.add_collection(LineCollection(segments, colors=rgba, linewidths=width))
    _, people_xy = positions_at(truth_rows, last)
    ax.scatter(people_xy[:, 0], people_xy[:, 1], s=70, facecolors="0.75", edgecolors="0.3",
               linewidths=1.0, zorder=3)
    now_ids, now_xy = positions_at(track_rows, last)
    ax.scatter(now_xy[:, 0], now_xy[:, 1], s=30, marker="D", c=colours(now_ids, False),
               edgecolors="black", linewidths=0.5, zorder=4)
    missed, false = frame_errors(people_xy, now_xy)
    ax.scatter(people_xy[missed, 0], people_xy[missed, 1], s=140, marker="x", c="red",
               linewidths=2.0, zorder=5)
    ax.scatter(now_xy[false, 0], now_xy[false, 1], s=130, marker="D", facecolors="none",
               edgecolors="red", linewidths=1.8, zorder=5)
    for drone in sorted({r[1] for r in drone_rows}):
        path_xy = np.array([(r[2], r[3]) for r in drone_rows
                            if r[1] == drone and r[0] >= start]).reshape(-1, 2)
        if len(path_xy):
            ax.plot(path_xy[:, 0], path_xy[:, 1], "--", color="black", lw=1.2, zorder=4)
            ax.plot(*path_xy[-1], "^", color="black", ms=11, zorder=6)
            ax.annotate(drone, path_xy[-1], textcoords="offset points", xytext=(6, -10))
    ax.set_xlim(b.x_min - 5, b.x_max + 5)
    ax.set_ylim(b.y_min - 5, b.y_max + 5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    window = window_label(start, last, rate, len(frames) == 0 or start == frames.min())
    ax.set_title(f"{title}: {window}\ngrey: ground truth, circles at frame {last}; colour: "
                 f"network tracks by consensus id, diamonds at frame {last}; trails fade "
                 f"from old to new\nred at frame {last}: x {int(missed.sum())} people "
                 f"missed, diamond {int(false.sum())} false tracks ({GROUND_GATE_M:g} m gate)"
                 + ("; black: the drones' paths" if len(drone_rows) else ""), fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
