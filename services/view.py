"""The live 3-D view of a camera network (the Rerun SDK, https://rerun.io).

What a person running the network wants to watch, on one timeline (``frame``, and the
capture ``time``): the site (walkable area, the pedestrians' waypoints, the
communication graph), every static camera and drone with its frustum and the drones'
paths, each camera's detections as 2-D boxes in its image next to its own trackers'
boxes, the network's ground-plane tracks (the reporting rule of
:func:`services.evaluator.ground_tracks`) coloured by consensus id with the last
seconds of their trails, the ground truth where there is one, the frame's errors
(people no track covers, tracks that cover nobody, identity switches), each track's
class belief, and per-camera figures as time series (trackers, detections, bytes sent,
cycle time).

The sources are thin: each builds a :class:`FrameShot` per frame and hands it to
:class:`NetworkView` — ``ommatidia run`` and ``replay`` in process, ``video`` for one
real camera, and :class:`MeshView` (``ommatidia view SITE``), which subscribes to the
mesh as the evaluator does and so shows a running ``up`` or a field deployment.

Where the view goes (``--view TARGET``): nothing given, a viewer spawned on this
machine; a path ending in ``.rrd``, a recording saved for ``rerun FILE.rrd`` later; a
``rerun+http://`` URL, a viewer already running elsewhere (``rerun --serve-web`` or
the desktop viewer on another machine).
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from camera_agent.manager import TrackEstimates
from protocol import (ProtocolError, decode_control, decode_estimates, decode_pose,
                      decode_sensor, decode_truth, keys)
from sim_bridge.site import Site

from .evaluator import ground_tracks, hypothesis_boxes
from .mesh import MeshSettings, Stop, open_session, say
from .metrics import GROUND_GATE_M
from .plots import frame_matches

TRAIL_S = 3.0
"""Seconds of trail behind each network track: enough to see which way it goes and
whether it jumped, short enough that a crowd's trails stay apart."""
WALL_CLOCK_S = 1e9
"""Capture times above this are wall-clock seconds (a live camera's stamps, since
1970), shown as dates; below, seconds since the start of a simulated or replayed run."""
PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
    (174, 199, 232), (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213),
    (196, 156, 148), (247, 182, 210), (199, 199, 199), (219, 219, 141), (158, 218, 229)],
    dtype=np.uint8)
"""Colours of consensus ids (matplotlib's tab20, as the bird's-eye PNG)."""
TRUTH_GREY = (110, 110, 110)
ERROR_RED = (230, 20, 20)
SWITCH_ORANGE = (255, 140, 0)
PATH_POINTS = 2400
"""Points of a drone's path kept (10 minutes at 4 Hz): a deployment's view runs for days."""
FLUSH_LAG_FRAMES = 4
"""The mesh view shows a frame once every static camera reported it, or once a report
this many frames newer came (a camera that fell behind or left is not waited for)."""


class ViewError(ValueError):
    """A view that cannot be opened; says what is missing and how to get it."""


def id_colours(ids: np.ndarray) -> np.ndarray:
    """One colour (n, 3) per consensus id, the same id the same colour in every frame;
    ids are spread by a multiplicative hash so that neighbours' ids differ in colour."""
    ids = np.asarray(ids, dtype=np.int64).astype(np.uint64)
    return PALETTE[((ids * np.uint64(2654435761)) % np.uint64(2**32)) % np.uint64(len(PALETTE))]


@dataclass
class FrameShot:
    """Everything the view shows of one frame.

    ``cameras``: every camera's pose this frame (a :class:`PinholeCamera` or a
    :class:`CalibratedCamera`), ``moving`` those that fly; ``reports``: each camera's
    estimates (its image boxes and figures); ``reporters``: whose estimates make the
    network's ground-plane tracks (default ``reports``; the centralized filter's one);
    ``truth``: (person ids, positions (n, 2)) or None; ``beliefs``: classifying cameras'
    class beliefs, rows as their reports' trackers; ``sent_bytes``: each camera's tracker
    message this frame; ``images``: camera frames (BGR) where there are pictures;
    ``positions``: drones known only by where they say they are (no camera model)."""

    frame: int
    time: float
    cameras: dict[str, object]
    reports: dict[str, TrackEstimates]
    reporters: dict[str, TrackEstimates] | None = None
    moving: frozenset[str] = frozenset()
    detections: dict[str, np.ndarray] = field(default_factory=dict)
    truth: tuple[np.ndarray, np.ndarray] | None = None
    beliefs: dict[str, np.ndarray] = field(default_factory=dict)
    sent_bytes: dict[str, int] = field(default_factory=dict)
    cycle_ms: dict[str, float] = field(default_factory=dict)
    images: dict[str, np.ndarray] = field(default_factory=dict)
    positions: dict[str, np.ndarray] = field(default_factory=dict)  # drones known by pose only


class ErrorWatch:
    """The network's errors frame by frame, as the view marks them: people no track
    covers, tracks that cover nobody (one-to-one within the ground gate,
    :func:`services.plots.frame_matches`) and identity switches, a person covered by a
    track of another consensus id than the last one that covered it (CLEAR-MOT's count,
    with each frame matched on its own).  Also the running MOTA of those counts: the
    view's figure to watch a run by, not the scored one (motmetrics keeps a frame's
    matches into the next; ``ommatidia run`` / ``evaluate`` print that)."""

    def __init__(self, gate_m: float = GROUND_GATE_M):
        self.gate_m = gate_m
        self.last_track: dict[int, int] = {}  # person -> consensus id that last covered them
        self.misses = self.false = self.switches = self.people = 0

    def add(self, people: np.ndarray, people_xy: np.ndarray, ids: np.ndarray,
            tracks_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame; returns (people missed (n,) bool, tracks false (m,) bool, people
        whose identity switched (n,) bool)."""
        rows, cols = frame_matches(people_xy, tracks_xy, self.gate_m)
        missed = np.ones(len(people), dtype=bool)
        false = np.ones(len(ids), dtype=bool)
        missed[rows], false[cols] = False, False
        switched = np.zeros(len(people), dtype=bool)
        for r, c in zip(rows, cols):
            person, track = int(people[r]), int(ids[c])
            switched[r] = self.last_track.get(person, track) != track
            self.last_track[person] = track
        self.misses += int(missed.sum())
        self.false += int(false.sum())
        self.switches += int(switched.sum())
        self.people += len(people)
        return missed, false, switched

    def mota(self) -> float:
        """Percent, over the frames so far."""
        return 100.0 * (1 - (self.misses + self.false + self.switches) / max(self.people, 1))


def open_view(target: str | None, name: str):
    """A Rerun recording stream to ``target`` (see the module docstring)."""
    try:
        import rerun as rr
    except ImportError:
        raise ViewError("the live view needs the Rerun SDK: pip install 'ommatidia[view]' "
                        "(or pip install rerun-sdk)") from None
    stream = rr.RecordingStream("ommatidia", recording_id=f"{name}-{time.time_ns()}")
    if target and target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        stream.connect_grpc(target)
    elif target:
        path = Path(target)
        if path.suffix != ".rrd":
            raise ViewError(f"--view {target}: give a FILE.rrd to save the view, a "
                            "rerun+http:// URL of a running viewer, or nothing to spawn one")
        if not path.parent.is_dir():
            raise ViewError(f"--view {target}: no folder {path.parent}; create it first")
        stream.save(path)
    else:
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                     or os.environ.get("WAYLAND_DISPLAY")):
            raise ViewError("--view: no display to open the Rerun viewer on (neither DISPLAY "
                            "nor WAYLAND_DISPLAY is set); save the view with --view FILE.rrd "
                            "and open it with `rerun FILE.rrd` where there is one, or send it "
                            "to a viewer elsewhere with --view rerun+http://HOST:9876/relay")
        # the viewer comes with the SDK, beside this interpreter (a venv not on PATH)
        viewer = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
        try:
            rr.spawn(executable_path=viewer, recording=stream)
        except Exception as err:  # no viewer binary, or no display to open it on
            why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ViewError(f"--view: cannot spawn the Rerun viewer ({why}); save the view "
                            "with --view FILE.rrd and open it with `rerun FILE.rrd`") from None
    return stream


class NetworkView:
    """Logs :class:`FrameShot` s of ``site`` to a Rerun stream (entity paths under
    ``world/`` for the 3-D scene, ``metrics/`` for the time series)."""

    def __init__(self, stream, site: Site | None = None, frame_rate_hz: float | None = None):
        """``site``: what is drawn of the scene (None: a dataset's or one camera's run,
        nothing but the cameras); ``frame_rate_hz``: how many frames make a trail
        (default the site's)."""
        import rerun as rr
        self.rr, self.stream = rr, stream
        self.site = site
        rate = frame_rate_hz or (site.frame_rate_hz if site is not None else 4.0)
        self.trail_frames = max(2, int(np.ceil(TRAIL_S * rate)))
        self.errors = ErrorWatch()
        self.trails: dict[int, deque] = {}
        self.drone_paths: dict[str, deque] = defaultdict(lambda: deque(maxlen=PATH_POINTS))
        self.shown_static: set[str] = set()
        self.frames = 0
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if site is not None:
            self._site(site)

    def _site(self, site: Site) -> None:
        rr, log = self.rr, self.stream.log
        b = site.bounds
        log("world/site/bounds", rr.LineStrips3D([_rectangle(b.x_min, b.y_min, b.x_max, b.y_max)],
                                                 colors=[(90, 90, 90)], radii=0.05), static=True)
        log("world/site/walkable", rr.LineStrips3D(
            [_rectangle(*r) for r in site.walkable_rects()], colors=[(170, 200, 170)],
            radii=0.03), static=True)
        if site.waypoints:
            xy = np.asarray(site.waypoints, dtype=float)
            log("world/site/waypoints", rr.Points3D(np.column_stack([xy, np.zeros(len(xy))]),
                                                    colors=[(120, 160, 120)], radii=0.15),
                static=True)
        models = site.camera_models()
        edges = {tuple(sorted((c, n))) for c in models for n in site.neighbours_of(c)
                 if n in models}
        if edges:
            log("world/site/graph", rr.LineStrips3D(
                [[models[a].position, models[b].position] for a, b in sorted(edges)],
                colors=[(80, 120, 220)], radii=0.04), static=True)

    # -- one frame ---------------------------------------------------------------------
    def show(self, shot: FrameShot) -> None:
        rr, log = self.rr, self.stream.log
        self.stream.set_time("frame", sequence=shot.frame)
        if shot.time > WALL_CLOCK_S:
            self.stream.set_time("time", timestamp=shot.time)
        else:
            self.stream.set_time("time", duration=shot.time)
        for c, cam in shot.cameras.items():
            self._camera(c, cam, c in shot.moving, shot)
        for d, position in shot.positions.items():
            self._drone_path(d, position)
        ids, xy = ground_tracks(shot.reporters if shot.reporters is not None else shot.reports)
        colours = id_colours(ids)
        labels = self._labels(ids, shot)
        log("world/tracks", rr.Points3D(_on_ground(xy, 0.9), colors=colours, radii=0.3,
                                        labels=labels))
        self._trails(shot.frame, ids, xy, colours)
        if shot.truth is not None:
            self._truth(shot, ids, xy)
        for c, report in shot.reports.items():
            log(f"metrics/{c}/trackers", rr.Scalars(float(len(report.ids))))
        for c, boxes in shot.detections.items():
            log(f"metrics/{c}/detections", rr.Scalars(float(len(boxes))))
        for c, sent in shot.sent_bytes.items():
            log(f"metrics/{c}/bytes_sent", rr.Scalars(float(sent)))
        for c, ms in shot.cycle_ms.items():
            log(f"metrics/{c}/cycle_ms", rr.Scalars(float(ms)))
        log("metrics/network/tracks", rr.Scalars(float(len(ids))))
        self.frames += 1

    def _camera(self, c: str, cam, moving: bool, shot: FrameShot) -> None:
        rr, log = self.rr, self.stream.log
        if moving or c not in self.shown_static:
            static = not moving
            log(f"world/cameras/{c}", rr.Transform3D(translation=cam.position,
                                                     mat3x3=cam.rotation), static=static)
            log(f"world/cameras/{c}/image", rr.Pinhole(
                image_from_camera=_intrinsic(cam), resolution=[cam.width, cam.height],
                camera_xyz=rr.ViewCoordinates.FRD, image_plane_distance=1.5), static=static)
            if not moving:
                self.shown_static.add(c)
        if moving:
            self._drone_path(c, cam.position)
        image = f"world/cameras/{c}/image"
        if c in shot.images:
            import cv2
            ok, jpeg = cv2.imencode(".jpg", shot.images[c], [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok:
                log(f"{image}/frame", rr.EncodedImage(contents=jpeg.tobytes(),
                                                      media_type="image/jpeg"))
        if c in shot.detections:
            log(f"{image}/detections", rr.Boxes2D(array=shot.detections[c],
                                                  array_format=rr.Box2DFormat.XYXY,
                                                  colors=[(255, 255, 255)]))
        if c in shot.reports:
            est = shot.reports[c]
            local, boxes = hypothesis_boxes(cam, est, np.inf)
            consensus = dict(zip(est.ids.tolist(), est.global_ids.tolist()))
            gids = np.array([consensus[i] for i in local.tolist()], dtype=np.int64)
            log(f"{image}/tracks", rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY,
                                              colors=id_colours(gids),
                                              labels=[str(g) for g in gids]))

    def _drone_path(self, drone: str, position: np.ndarray) -> None:
        path = self.drone_paths[drone]
        path.append(np.asarray(position, dtype=float))
        self.stream.log(f"world/drones/{drone}/path", self.rr.LineStrips3D(
            [np.array(path)], colors=[(0, 0, 0)], radii=0.06))
        self.stream.log(f"world/drones/{drone}/now", self.rr.Points3D(
            [path[-1]], colors=[(0, 0, 0)], radii=0.3, labels=[drone]))

    def _labels(self, ids: np.ndarray, shot: FrameShot) -> list[str]:
        """Each track's consensus id and, where a classifying camera holds it, its most
        likely class with that class's belief (the surest camera's)."""
        best: dict[int, tuple[int, float]] = {}
        for c, beliefs in shot.beliefs.items():
            report = shot.reports.get(c)
            if report is None or beliefs.shape[:1] != report.ids.shape or beliefs.size == 0:
                continue
            classes, probs = beliefs.argmax(axis=1), beliefs.max(axis=1)
            for g, k, p in zip(report.global_ids, classes, probs):
                if p > best.get(int(g), (0, -1.0))[1]:
                    best[int(g)] = (int(k), float(p))
        return [f"{g}" + (f" class {best[g][0]} {best[g][1]:.2f}" if g in best else "")
                for g in map(int, ids)]

    def _trails(self, frame: int, ids: np.ndarray, xy: np.ndarray, colours: np.ndarray) -> None:
        keep = self.trail_frames
        for g, p in zip(map(int, ids), xy):
            self.trails.setdefault(g, deque(maxlen=keep)).append((frame, p))
        for g in [g for g, t in self.trails.items() if t[-1][0] < frame - keep]:
            del self.trails[g]  # a track gone for longer than its trail
        strips, strip_colours = [], []
        for g, trail in self.trails.items():
            recent = [p for f, p in trail if f > frame - keep]
            if len(recent) >= 2:
                strips.append(_on_ground(np.array(recent), 0.05))
                strip_colours.append(id_colours(np.array([g]))[0])
        self.stream.log("world/tracks/trails", self.rr.LineStrips3D(
            strips, colors=strip_colours, radii=0.06))

    def _truth(self, shot: FrameShot, ids: np.ndarray, xy: np.ndarray) -> None:
        rr, log = self.rr, self.stream.log
        people, people_xy = shot.truth
        missed, false, switched = self.errors.add(people, people_xy, ids, xy)
        log("world/truth", rr.Points3D(_on_ground(people_xy, 0.9), colors=[TRUTH_GREY],
                                       radii=0.25, labels=[f"person {p}" for p in people]))
        log("world/errors/missed", rr.Points3D(_on_ground(people_xy[missed], 1.9),
                                               colors=[ERROR_RED], radii=0.35,
                                               labels=["missed"] * int(missed.sum())))
        log("world/errors/false", rr.Points3D(_on_ground(xy[false], 1.9), colors=[ERROR_RED],
                                              radii=0.35, labels=["false"] * int(false.sum())))
        log("world/errors/switches", rr.Points3D(_on_ground(people_xy[switched], 2.2),
                                                 colors=[SWITCH_ORANGE], radii=0.45,
                                                 labels=["id switch"] * int(switched.sum())))
        for p in people[switched]:
            log("errors", rr.TextLog(f"frame {shot.frame}: person {p} changed consensus id to "
                                     f"{self.errors.last_track[int(p)]}",
                                     level=rr.TextLogLevel.WARN))
        log("metrics/network/missed", rr.Scalars(float(missed.sum())))
        log("metrics/network/false", rr.Scalars(float(false.sum())))
        log("metrics/network/switches", rr.Scalars(float(switched.sum())))
        log("metrics/network/running_mota", rr.Scalars(self.errors.mota()))

    def close(self) -> None:
        """Send what is still buffered; a viewer that went away loses the view, never
        the run's results."""
        try:
            self.stream.flush(timeout_sec=10.0)
            self.stream.disconnect()
        except RuntimeError as err:
            say(f"view: the viewer did not take the last of the view ({err})")


def _rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]], float)


def _on_ground(xy: np.ndarray, z: float) -> np.ndarray:
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    return np.column_stack([xy, np.full(len(xy), z)])


def _intrinsic(cam) -> np.ndarray:
    """The camera's 3 x 3 intrinsic matrix (a calibration's own, or an ideal pinhole's)."""
    if hasattr(cam, "intrinsic"):
        return np.asarray(cam.intrinsic, dtype=float)
    return np.array([[cam.focal, 0, cam.cx], [0, cam.focal, cam.cy], [0, 0, 1]], float)


# -- the mesh's view ------------------------------------------------------------------
class MeshView:
    """`ommatidia view SITE`: a service that subscribes to a site's estimates, tracker
    messages, ground truth, the simulator's sensor frames and the drones' poses, puts
    each frame together and shows it.

    A frame is shown once every static camera reported it, or once a report
    :data:`FLUSH_LAG_FRAMES` newer came; a camera that has not reported that frame
    shows its latest earlier report.  Cameras' poses: the simulator's sensor frames
    where there are some (drones included), else the site's static cameras and the
    drones' pose messages.  In a real-time run each camera numbers its own captures, at
    its own rate (docs/time.md), so a frame of the view is a frame number that brings
    together each camera's latest report, not one instant; its ``time`` is the ground
    truth's where there is one."""

    def __init__(self, site: Site, view: NetworkView):
        self.site, self.view = site, view
        self.static = [c.id for c in site.cameras]
        self.models = site.camera_models()
        self.lock = threading.Lock()
        self.pending: dict[int, dict] = defaultdict(
            lambda: {"reports": {}, "beliefs": {}, "cycle": {}, "cameras": {}, "boxes": {},
                     "bytes": {}})
        self.truth: dict[int, tuple] = {}
        self.latest: dict[str, tuple] = {}  # camera -> (report, beliefs, cycle ms)
        self.drones: dict[str, np.ndarray] = {}  # pose messages: where each drone is
        self.shown = -1
        self.newest = -1
        self.ended = threading.Event()
        self.dropped = 0

    def take(self, key: str, data: bytes) -> None:
        """One message by the key it came on; a malformed one is counted and dropped."""
        kind = keys.kind_of(key)
        try:
            with self.lock:
                if kind == "estimates":
                    msg = decode_estimates(data)
                    report = TrackEstimates(msg.ids, msg.global_ids, msg.x, msg.P,
                                            msg.measured)
                    if msg.frame <= self.shown:  # late: the next frame shown has it
                        self.latest[msg.sender] = (report, msg.beliefs, msg.cycle_ms)
                        return
                    entry = self.pending[msg.frame]
                    entry["reports"][msg.sender] = report
                    entry["beliefs"][msg.sender] = msg.beliefs
                    entry["cycle"][msg.sender] = msg.cycle_ms
                    self._arrived(msg.frame)
                elif kind == "truth":
                    msg = decode_truth(data)
                    self.truth[msg.frame] = (msg.time, msg.ids, msg.positions[:, :2])
                elif kind == "sensor":
                    msg = decode_sensor(data)
                    if msg.frame <= self.shown:
                        return  # that frame is on the screen already
                    entry = self.pending[msg.frame]
                    entry["cameras"][msg.camera_id] = _sensor_camera(msg)
                    entry["boxes"][msg.camera_id] = msg.boxes
                elif kind == "tracks":
                    # counted towards the next frame shown: what was sent since the last
                    entry = self.pending[max(self.newest, self.shown + 1)]
                    sender = keys.last_chunk(key)
                    entry["bytes"][sender] = entry["bytes"].get(sender, 0) + len(data)
                elif kind == "pose":
                    msg = decode_pose(data)
                    self.drones[msg.sender] = msg.position
                elif kind == "control" and decode_control(data).event == "end":
                    self.ended.set()
        except ProtocolError as err:
            self.dropped += 1
            say(f"view: dropped a {kind} message: {err}")

    def _arrived(self, frame: int) -> None:
        self.newest = max(self.newest, frame)
        ready = [k for k in sorted(self.pending) if k > self.shown and (
            k <= self.newest - FLUSH_LAG_FRAMES
            or set(self.static) <= self.pending[k]["reports"].keys())]
        if ready:
            self._show_until(ready[-1])

    def _show_until(self, last: int) -> None:
        for k in sorted(f for f in self.pending if self.shown < f <= last):
            entry = self.pending.pop(k)
            for c, report in entry["reports"].items():
                self.latest[c] = (report, entry["beliefs"][c], entry["cycle"][c])
            cameras = {c: m for c, m in self.models.items()} | entry["cameras"]
            reports = {c: r for c, (r, _, _) in self.latest.items()}
            truth = self.truth.pop(k, None)
            stamp = truth[0] if truth is not None else k / self.site.frame_rate_hz
            moving = frozenset(c for c in cameras if c not in self.models)
            self.view.show(FrameShot(
                k, stamp, cameras, reports, moving=moving, detections=entry["boxes"],
                truth=truth[1:] if truth is not None else None,
                beliefs={c: b for c, (_, b, _) in self.latest.items()},
                sent_bytes=entry["bytes"], cycle_ms=entry["cycle"],
                positions={d: p for d, p in self.drones.items() if d not in cameras}))
            self.shown = k
        for old in [f for f in self.truth if f <= self.shown]:
            del self.truth[old]  # truth of a frame no camera reported

    def flush(self) -> None:
        """Show every frame still waiting (the run ended, or the view is stopped)."""
        with self.lock:
            if self.pending:
                self._show_until(max(self.pending))

    def run(self, stop: Stop | None = None, settings: MeshSettings | None = None,
            until_end: bool = False) -> int:
        """Show the mesh until ``stop`` (or, ``until_end``, the sequence's end message);
        returns the frames shown."""
        stop = stop or Stop()
        session = open_session(settings or MeshSettings())
        try:
            sub = session.declare_subscriber(
                keys.everything(self.site.name),
                lambda s: self.take(str(s.key_expr), s.payload.to_bytes()))
            token = session.liveliness().declare_token(keys.agent(self.site.name, "view"))
            say(f"view: showing site {self.site.name}")
            while not stop and not (until_end and self.ended.is_set()):
                stop.wait(0.2)
            if self.ended.is_set():
                stop.wait(1.0)  # the last reports of the sequence
            token.undeclare()
            sub.undeclare()
        finally:
            session.close()
            self.flush()
        return self.view.frames


def _sensor_camera(msg):
    from camera_agent.geometry import PinholeCamera
    return PinholeCamera(msg.focal, msg.cx, msg.cy, msg.width, msg.height,
                         np.asarray(msg.rotation), np.asarray(msg.position))
