"""`ommatidia replay`: the distributed tracker on a real calibrated multi-camera dataset.

A WILDTRACK-format dataset (WILDTRACK itself, MultiviewX) gives, per annotated frame,
every person's ground position (a cell of a grid) and box in each camera, and every
camera's calibration.  The replay stands a :class:`CalibratedCamera` in for each
camera and feeds the annotated boxes through the project's sensor model
(:meth:`sim_bridge.sensor.CameraSensor.detect`: misses under occlusion, box noise,
false positives, re-ID features), without depth, so that every camera places its
detections on the ground plane from its calibration alone.  The cameras then run the
distributed tracker exactly as ``ommatidia run`` does (:func:`pipeline.distributed_step`)
and are scored on the ground plane (1 m gate) and in every image (IoU 0.3).  The
centralized filter (:class:`CentralTracker`, every camera's detections in one tracker,
as ``ommatidia report``'s centralized rows) tracks the same detections alongside, and
its ground-plane score comes with the network's, under the same rules
(:class:`services.evaluator.GroundPlaneScores`): what the sensor model leaves to track,
apart from what the distributed manager loses.

Choices the dataset leaves open:

* Frame rate: MultiviewX and WILDTRACK are annotated at 2 fps (every annotated frame
  is 0.5 s after the previous one, whatever the file numbers), so ``ANNOTATION_RATE_HZ``
  is 2 and the tracker's frame-count parameters (deaths, the report window) are scaled
  from the 4 Hz they were tuned at to keep their length in seconds.
* Tracker: ``REPLAY_TRACKER`` (see there): the simulator's defaults, made for depth
  cameras, with the appearance gates, the duplicate merge and the first frame set for
  ground positions from foot points.
* Communication graph: two cameras are neighbours when they see at least
  ``MIN_SHARED_GROUND_M2`` of the same ground within the annotated area (the bounding
  box of every annotated position, padded by ``AREA_PAD_M``), sampled every
  ``FOOTPRINT_STEP_M``; seeing means the ground point projects into the image within
  the sensor's range.  People there are seen by both, so their trackers have
  something to agree on; cameras looking at disjoint ground have not.
* Headings: the annotations have none; everybody faces +x, so a person's appearance
  still changes with the camera's direction.
* People annotated but outside every view stay in the ground-plane ground truth (the
  datasets' own evaluation counts them), as misses nobody could avoid.
* Scored area: the grid.  People are annotated only while they stand on it, so a
  track outside it (someone who walked off, still seen by the cameras but no longer
  annotated) has no ground truth to match and is not scored, as in the datasets' own
  evaluation.  The grid's height is ``--grid-height`` or, without it, reaches the
  farthest annotated row.
"""

from __future__ import annotations

import json
import re
import time as _time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from camera_agent.calibration import CalibratedCamera, load_opencv_camera
from camera_agent.manager import CameraTracker, CentralTracker
from camera_agent.measurement import SensorNoise, boxes_isolated
from camera_agent.tracks import TrackerConfig
from sim_bridge.sensor import AppearanceModel, CameraSensor, viewing_angles
from sim_bridge.site import SensorModel
from sim_bridge.world import World

from .evaluator import GroundPlaneScores, hypothesis_boxes, scoring_conventions
from .metrics import IMAGE_IOU, ImagePlaneAccumulator, median_score
from .pipeline import distributed_step
from .view import FrameShot

FORMATS = ("wildtrack",)
#: What turns annotated boxes into detections: the sensor model, or the annotations
#: themselves as a perfect detector (every box, exact, with noise-free re-ID features),
#: which separates what the tracker does from what the sensor model withholds.
DETECTORS = ("sensor", "annotations")
UNITS_M = {"m": 1.0, "cm": 0.01}
#: Annotation rate of MultiviewX and WILDTRACK (frames per second).
ANNOTATION_RATE_HZ = 2.0
#: The rate the default TrackerConfig's frame counts were chosen at (the sites' 4 Hz).
TUNED_RATE_HZ = 4.0
#: The tracker of calibrated cameras without depth: the simulator's defaults
#: (:class:`TrackerConfig`, tuned on depth cameras) but for the association's gates,
#: the merge of duplicates, the first frame, the report window, the manager's links and
#: the galleries, which ground positions from foot points and a crowd defeat.  Along
#: the ray a far person's foot point is metres uncertain (R of 0.5-1 m std) and at 2 fps
#: the velocities are as noisy, so in a crowd geometry alone cannot tell people apart
#: and appearance has to.
#: The synthetic re-ID features put two views of one person 0.1-0.35 apart (gallery
#: cosine distance), two people ~0.6.  Measured on the MultiviewX sample, network
#: ground MOTA over seeds 0-9 (centralized in brackets): this config 83.3 (87.0; seeds
#: 10-29, not used to choose: 83.8 (87.6)), the defaults 19.9 (66.7).  Chosen on seeds
#: 0-9 of the one 10-frame sample, so they may fit it (the full WILDTRACK release is not
#: here to check).  Each change undone alone, the rest kept (the first ones measured
#: from 64.8 (80.9), before the last four):
#:
#: * local association's appearance gate 0.4, not the paper's 0.55 (too near the
#:   distance between two people): 0.55 gives 51.2 (65.9); 0.3 and 0.5 were worse too;
#: * no geometric-only second pass (``lda_geometric_only_gate`` 0; 3 sigma: 54.8 (75.6)):
#:   it lets a tracker take a detection its gallery refused, which with metre-wide
#:   gates is another person as often as an occluded view of its own;
#: * the manager's appearance gate 0.5 (1, the paper's, none: 54.7; 0.4: 66.2, 0.6:
#:   57.3): the paper's 2 m gate holds several people, and the Hungarian's product cost
#:   alone links another person's tracker about as often as the right one.  Pairs lacking a
#:   gallery on either side pass on geometry, as in the local association (refusing
#:   them, measured with an older config, cost the annotated boxes 40 points: crowded
#:   boxes give no gallery, so nothing would link);
#: * the merge of one camera's duplicates (a copy of a neighbour's tracker beside the
#:   camera's own, kept apart by the gates) at 3 sigma and 3 m/s, not 2 sigma and 1 m/s:
#:   58.0 (2 sigma alone: 63.2);
#: * ``announce_tentative``: two cameras' detections confirm a tracker at the first
#:   frame, which was all misses (44 of the sample's 434 positions): 55.7 without;
#: * trackers reported (and counted as measured by a camera) for 0.5 s after their last
#:   detection, not 2 s (``report_max_misses`` 2 at the tuned 4 Hz, 1 frame at 2 fps):
#:   64.8 (80.9) with 2 s, 66.8 with 1 s.  A duplicate the merge has not joined yet is
#:   then reported only by the camera that feeds it, and at metre-wide R a coasting tracker
#:   soon lies over the 1 m gate from its person (as on a real video, VIDEO_TRACKER);
#: * a look-up link is re-examined once its two trackers' estimates (position, and
#:   velocity times 1 s) differ by 0.5 m, not 3 m (``link_break_m``): a wrong link made
#:   in the crowd otherwise holds while the two people stay within 3 m of each other,
#:   pulling their estimates together and passing ids; broken, the appearance-gated
#:   manager re-links the right pair the same frame.  The same distance lets a tracker
#:   that holds a neighbour's id unlinked give it up sooner (``_release_stale_ids``;
#:   that part alone: 72.4, the links alone 74.3).  3 / 2 / 1 / 0.5 / 0.25 m: 68.7 /
#:   71.2 / 73.8 / 74.6 / 75.3; the annotated boxes 90.3 -> 88.5.  Once trackers confirm
#:   on one detection (the last step) 0.25 m: 0.5 m gives 79.1 (seeds 10-29: 80.3);
#: * then the manager's gate 1.5 m, not the paper's 2 m (``dtm_gate_m``; also the reach
#:   of a gallery-less copy in the local association): with appearance deciding among
#:   the people inside it and links re-examined every frame, a tighter gate keeps a
#:   person's two trackers from pairing with a neighbour's estimate of someone else.
#:   2 / 1.5 / 1.25 / 1 m: 74.6 / 76.9 / 76.0 / 72.6; the annotated boxes 88.5 -> 89.2;
#: * then trackers confirmed on their first detection (``confirm_hits`` 1; 2 gives 77.6
#:   (83.5)): false negatives 51 -> 39 a seed, false positives 32 -> 37, identity
#:   switches 13 -> 10.5.  At 2 fps a person waits half a second to be reported, and a
#:   tentative tracker missed once (the sensor misses one view in ten, more in the
#:   crowd) is dropped and starts over: two detections in a row were needed, which cost
#:   the first frames most (frame 0: 12.6 -> 7.3 misses of 44 people, the detector's
#:   floor ~7).  A false detection is then reported, but only in its own frame
#:   (``TrackSet.reportable``).  Keeping two hits but letting a tentative tracker
#:   outlive one miss gave 76.7 against 76.9 (before the report rule and the 0.25 m
#:   links);
#: * then galleries fed by the front box of a group too (``gallery_front_boxes``), not
#:   only by boxes that overlap no other: 80.1 (85.8) without.  45 % of the sample's
#:   boxes overlap another, so many of the crowd's trackers had no gallery, and the
#:   manager linked neighbours' trackers on position alone, within 1.5 m, where a crowd
#:   holds several people: at first contact a camera's tracker took a neighbour's
#:   tracker of the person beside it, the two shared an id, and when the link broke the
#:   id was left on two people (each camera then refuses the other's id for its own
#:   copy, so one person is reported under two ids).  False positives 36.9 -> 31.3 a
#:   seed, misses 38.8 -> 34.5, switches 10.5 -> 6.5; the annotated boxes 89.6 ->
#:   95.6.  Measured with it on, the earlier choices still hold (local gate 0.45: 82.6;
#:   the manager's gate 0.4: 83.3, 2 m: 82.9; the geometric-only pass at 3 sigma: 77.7).
#: * the crowd rules of the depth cameras' defaults (:class:`TrackerConfig`) kept but
#:   for two: no statistical bound on the manager's gate and links (``dtm_gate_sigma``,
#:   ``link_break_sigma``) and neighbours' trackers copied however near one of ours
#:   (``neighbour_birth_clearance_m`` 0).  At 2 fps a new tracker's velocity rests on
#:   one or two metre-noisy foot points for most of the 10 frames, so two cameras'
#:   trackers of one person differ by more standard deviations than the bound allows,
#:   stay unlinked, and each reports the person; and with a person every metre in the
#:   sample a copy refused for clearance is someone we do not track.  Over the
#:   30 seeds: all the crowd rules 76.4, bounds off 77.7, clearance off 77.0, both
#:   off 78.6 (seeds 0-9, used to choose: 79.1; 10-29: 78.3, 73.0-84.8).  Before the
#:   crowd rules it was 80.2: the 1.6 left lies in how the manager now links and agrees
#:   ids (the earlier look-up links kept first instead of one assignment over all pairs:
#:   78.7; with the ids' margin and the information gate undone too: 78.9; the rest is
#:   ids agreed once every message is in rather than message by message), which the
#:   plaza's ring needs and a complete graph of six cameras does not.
#:
#: The annotated boxes as perfect detections: 82.9 with the defaults, 95.6 with this.
REPLAY_TRACKER = replace(TrackerConfig(), dtm_appearance_gate=0.5, merge_gate=3.0,
                         merge_velocity=3.0, lda_appearance_gate=0.4,
                         lda_geometric_only_gate=0.0, announce_tentative=True,
                         report_max_misses=2, link_break_m=0.25, dtm_gate_m=1.5,
                         confirm_hits=1, gallery_front_boxes=True,
                         dtm_gate_sigma=np.inf, link_break_sigma=np.inf,
                         neighbour_birth_clearance_m=0.0)
#: Both datasets' images.
IMAGE_SIZE = (1920, 1080)
MIN_SHARED_GROUND_M2 = 4.0
FOOTPRINT_STEP_M = 0.25
AREA_PAD_M = 1.0
#: Largest median distance (m) between where the cameras put the annotated boxes'
#: foot points and the annotated positions before the grid flags are called wrong
#: (MultiviewX: 0.1 m; a wrong origin, cell, width or unit: metres).
GRID_CHECK_M = 1.0


class ReplayError(ValueError):
    """A dataset or a flag that cannot be replayed, with a message ``what: why``."""


@dataclass(frozen=True)
class Grid:
    """WILDTRACK's position grid: ``positionID`` = row * width + column, cells of
    ``cell`` world units from ``origin`` (world units: ``unit``)."""

    origin: tuple[float, float] = (0.0, 0.0)
    cell: float = 0.025
    width: int = 1000
    unit: str = "m"
    height: int | None = None  # rows; None: up to the farthest annotated row

    def __post_init__(self) -> None:
        if not self.cell > 0:
            raise ReplayError(f"--cell: must be positive, got {self.cell}")
        if self.width < 1:
            raise ReplayError(f"--grid-width: must be a positive integer, got {self.width}")
        if self.height is not None and self.height < 1:
            raise ReplayError(f"--grid-height: must be a positive integer, got {self.height}")
        if self.unit not in UNITS_M:
            raise ReplayError(f"--unit: must be one of {', '.join(UNITS_M)}, got {self.unit!r}")

    @property
    def unit_m(self) -> float:
        return UNITS_M[self.unit]

    def positions(self, position_ids: np.ndarray) -> np.ndarray:
        """Ground positions (n, 2) in metres of grid cells ``position_ids`` (n,)."""
        ids = np.asarray(position_ids, dtype=np.int64)
        cells = np.column_stack([ids % self.width, ids // self.width]).astype(float)
        return (np.asarray(self.origin) + self.cell * cells) * self.unit_m

    def extent(self, rows: int) -> tuple[np.ndarray, np.ndarray]:
        """The grid's lower and upper corners (2,) in metres, ``rows`` rows high."""
        lo = np.asarray(self.origin, dtype=float) * self.unit_m
        return lo, lo + np.array([self.width, rows]) * self.cell * self.unit_m


@dataclass
class AnnotatedFrame:
    """One annotation file: every person's id, ground position and box per camera."""

    number: int              # from the file name
    ids: np.ndarray          # (n,) personID
    cells: np.ndarray        # (n,) positionID
    positions: np.ndarray    # (n, 2) metres
    boxes: np.ndarray        # (n, V, 4) x1, y1, x2, y2; NaN where not visible


@dataclass
class Dataset:
    root: Path
    cameras: dict[str, CalibratedCamera]  # in viewNum order
    frames: list[AnnotatedFrame]

    def scored_area(self, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
        """The grid's corners (m): ``grid.height`` rows, or up to the farthest one
        annotated."""
        rows = grid.height or 1 + max(int(f.cells.max(initial=0)) // grid.width
                                      for f in self.frames)
        return grid.extent(rows)


# -- reading the dataset ----------------------------------------------------------------
def read_wildtrack(root: str | Path, grid: Grid = Grid(),
                   image_size: tuple[int, int] = IMAGE_SIZE) -> Dataset:
    """A WILDTRACK-format dataset: ``annotations_positions/*.json`` and
    ``calibrations/{intrinsic,extrinsic}/{intr,extr}_NAME.xml``.  Cameras are the
    intrinsic files' NAMEs in natural order (Camera1..6, CVLab1..4 then IDIAP1..3),
    which is the annotations' ``viewNum`` order.  WILDTRACK ships its intrinsics for
    the undistorted images as ``intrinsic_zero``; that folder is used when there is no
    ``intrinsic``."""
    root = Path(root)
    if not root.is_dir():
        raise ReplayError(f"{root}: dataset folder not found")
    cameras = _read_cameras(root, grid, image_size)
    frames = _read_annotations(root / "annotations_positions", grid, len(cameras))
    return Dataset(root, cameras, frames)


def _read_cameras(root: Path, grid: Grid, image_size: tuple[int, int]
                  ) -> dict[str, CalibratedCamera]:
    calib = root / "calibrations"
    intrinsic = next((calib / d for d in ("intrinsic", "intrinsic_zero") if (calib / d).is_dir()),
                     None)
    if intrinsic is None:
        raise ReplayError(f"{calib}: no intrinsic/ (or intrinsic_zero/) calibration folder")
    names = sorted((p.stem[len("intr_"):] for p in intrinsic.glob("intr_*.xml")), key=_natural)
    if not names:
        raise ReplayError(f"{intrinsic}: no intr_NAME.xml calibration files")
    cameras = {}
    for name in names:
        extrinsic = calib / "extrinsic" / f"extr_{name}.xml"
        if not extrinsic.is_file():
            raise ReplayError(f"{extrinsic}: extrinsic calibration of camera {name} not found")
        cameras[name] = load_opencv_camera(intrinsic / f"intr_{name}.xml", extrinsic,
                                           *image_size, grid.unit_m, name)
    return cameras


def _natural(name: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _read_annotations(folder: Path, grid: Grid, views: int) -> list[AnnotatedFrame]:
    if not folder.is_dir():
        raise ReplayError(f"{folder}: annotation folder not found")
    files = sorted(folder.glob("*.json"), key=lambda p: _natural(p.stem))
    if not files:
        raise ReplayError(f"{folder}: no annotation files (*.json)")
    return [_read_frame(path, grid, views) for path in files]


def _read_frame(path: Path, grid: Grid, views: int) -> AnnotatedFrame:
    try:
        people = json.loads(path.read_text())
        if not isinstance(people, list):
            raise ValueError("expected a list of people")
        ids = np.array([int(p["personID"]) for p in people], dtype=np.int64)
        cells = np.array([int(p["positionID"]) for p in people], dtype=np.int64)
        boxes = np.full((len(people), views, 4), np.nan)
        for k, person in enumerate(people):
            for view in person["views"]:
                v = int(view["viewNum"])
                if not 0 <= v < views:
                    raise ValueError(f"personID {ids[k]}: viewNum {v}, but there are "
                                     f"{views} cameras")
                box = [float(view[key]) for key in ("xmin", "ymin", "xmax", "ymax")]
                if box != [-1.0] * 4:
                    boxes[k, v] = box
    except (ValueError, KeyError, TypeError) as err:
        what = f"missing key {err}" if isinstance(err, KeyError) else str(err)
        raise ReplayError(f"{path}: not a WILDTRACK annotation file ({what})") from None
    if (cells < 0).any():
        raise ReplayError(f"{path}: negative positionID")
    number = int(path.stem) if path.stem.isdigit() else -1
    return AnnotatedFrame(number, ids, cells, grid.positions(cells), boxes)


# -- the graph --------------------------------------------------------------------------
def ground_footprints(cameras: dict[str, CalibratedCamera], frames: list[AnnotatedFrame],
                      max_range: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Sample points (k, 2) of the annotated area and, per camera, which of them it
    sees: the ground point projects into its image within ``max_range``."""
    xy = np.concatenate([f.positions for f in frames])
    lo, hi = xy.min(axis=0) - AREA_PAD_M, xy.max(axis=0) + AREA_PAD_M
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], FOOTPRINT_STEP_M),
                         np.arange(lo[1], hi[1], FOOTPRINT_STEP_M))
    points = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    seen = {}
    for name, cam in cameras.items():
        px, depth = cam.project(points)
        with np.errstate(invalid="ignore"):
            seen[name] = ((depth > 0) & (px[:, 0] >= 0) & (px[:, 0] < cam.width)
                          & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
                          & (cam.distance_to(points) <= max_range))
    return points[:, :2], seen


def overlap_graph(seen: dict[str, np.ndarray]) -> dict[str, list[str]]:
    """Neighbours: cameras sharing at least ``MIN_SHARED_GROUND_M2`` of seen ground."""
    names = list(seen)
    cell = FOOTPRINT_STEP_M ** 2
    return {a: [b for b in names if b != a
                and cell * np.count_nonzero(seen[a] & seen[b]) >= MIN_SHARED_GROUND_M2]
            for a in names}


# -- the replay -------------------------------------------------------------------------
@dataclass
class ReplayRecord:
    """A replay's scores and what produced them, for the table and the JSON."""

    dataset: str
    seed: int
    frames: int
    frame_rate_hz: float
    grid: Grid
    graph: dict[str, list[str]]
    metrics: dict
    foot_point_error_m: float  # median, isolated annotated boxes: the calibration check
    detector: str = "sensor"
    message_bytes: dict = field(default_factory=dict)
    seconds: float = 0.0

    def summary(self) -> dict:
        return {"dataset": self.dataset, "format": "wildtrack", "detector": self.detector,
                "seed": self.seed,
                "frames": self.frames, "frame_rate_hz": self.frame_rate_hz,
                "grid": {"origin": list(self.grid.origin), "cell": self.grid.cell,
                         "width": self.grid.width, "unit": self.grid.unit,
                "height": self.grid.height},
                "cameras": list(self.graph), "graph": self.graph,
                "foot_point_error_m": self.foot_point_error_m,
                "tracking": self.metrics, "messages": self.message_bytes,
                "seconds": self.seconds}


def tracker_config_at(rate_hz: float, base: TrackerConfig = TrackerConfig()) -> TrackerConfig:
    """``base`` with its frame counts (deaths, the report window) rescaled from
    ``TUNED_RATE_HZ`` to ``rate_hz``, so that they last as many seconds."""
    scale = rate_hz / TUNED_RATE_HZ
    return replace(base, max_misses=max(1, round(base.max_misses * scale)),
                   report_max_misses=max(1, round(base.report_max_misses * scale)))


def foot_point_error(dataset: Dataset) -> float:
    """Median distance (m) between the annotated positions and where the calibrated
    cameras put the foot points of the annotated boxes that overlap no other box."""
    errors = []
    for frame in dataset.frames:
        for v, cam in enumerate(dataset.cameras.values()):
            shown = np.flatnonzero(np.isfinite(frame.boxes[:, v, 0]))
            boxes = frame.boxes[shown, v]
            alone = shown[boxes_isolated(boxes)]
            cyl, _ = cam.ground_cylinders(frame.boxes[alone, v])
            errors.append(np.linalg.norm(cyl[:, :2] - frame.positions[alone], axis=1))
    errors = np.concatenate(errors)
    errors = errors[np.isfinite(errors)]
    return float(np.median(errors)) if len(errors) else np.inf


def replay(dataset: Dataset, grid: Grid, seed: int = 0,
           rate_hz: float = ANNOTATION_RATE_HZ, model: SensorModel = SensorModel(),
           config: TrackerConfig | None = None,
           progress: Callable[[int, int], None] | None = None,
           detector: str = "sensor", noise: SensorNoise = SensorNoise(),
           watch: Callable[[FrameShot], None] | None = None) -> ReplayRecord:
    """Detect (``detector``, see ``DETECTORS``), track and score every annotated frame
    (see the module docstring).  ``model`` is the simulated detector's noise, ``noise``
    what the trackers assume of it: their own figures, not copied from ``model``.
    ``watch``: called with every frame as the live view shows it."""
    if detector not in DETECTORS:
        raise ReplayError(f"--detector: must be one of {', '.join(DETECTORS)}, got {detector!r}")
    start = _time.perf_counter()
    error = foot_point_error(dataset)
    if not error <= GRID_CHECK_M:
        raise ReplayError(
            f"--grid-origin/--cell/--grid-width/--unit: the annotated positions lie a median "
            f"{error:.2f} m from where the calibrated cameras put the annotated boxes' foot "
            f"points (expected under {GRID_CHECK_M} m); the grid flags (origin "
            f"{grid.origin}, cell {grid.cell}, width {grid.width}, unit {grid.unit}) do not "
            f"fit {dataset.root}")
    cameras = dataset.cameras
    _, seen = ground_footprints(cameras, dataset.frames, model.max_range_m)
    graph = overlap_graph(seen)
    area = dataset.scored_area(grid)
    appearance_seq, sensors_seq = np.random.SeedSequence(seed).spawn(2)
    appearance = AppearanceModel(model, appearance_seq)
    sensors = {c: CameraSensor(c, cam, model, appearance, World.sensor_rng(sensors_seq, c))
               for c, cam in cameras.items()}
    config = config or tracker_config_at(rate_hz, REPLAY_TRACKER)
    trackers = {c: CameraTracker(c, config, noise, model.appearance_dim) for c in cameras}
    central = CentralTracker(config, noise, model.appearance_dim)
    ground, ground_central = GroundPlaneScores(), GroundPlaneScores()
    image = {c: ImagePlaneAccumulator(IMAGE_IOU) for c in cameras}

    def on_grid(xy: np.ndarray) -> np.ndarray:
        return ((xy >= area[0]) & (xy <= area[1])).all(axis=1)

    sent_bytes = sent_trackers = 0
    for k, frame in enumerate(dataset.frames):
        t = k / rate_hz
        observations = {}
        for v, (c, cam) in enumerate(cameras.items()):
            observations[c] = _detections(sensors[c], cam, frame, v, detector == "sensor")
        frame_bytes, frame_trackers, published = distributed_step(trackers, graph, k, t,
                                                                  observations)
        central.step(k, t, observations)
        sent_bytes, sent_trackers = sent_bytes + frame_bytes, sent_trackers + frame_trackers
        estimates = {c: tr.estimates() for c, tr in trackers.items()}
        ground.add(frame.ids, frame.positions, estimates, on_grid)
        ground_central.add(frame.ids, frame.positions, {"central": central.estimates()}, on_grid)
        for v, (c, cam) in enumerate(cameras.items()):
            shown = np.isfinite(frame.boxes[:, v, 0])
            image[c].add(frame.ids[shown], frame.boxes[shown, v],
                         *hypothesis_boxes(cam, estimates[c], model.max_range_m))
        if watch is not None:
            watch(FrameShot(k, t, cameras, estimates,
                            detections={c: o[1] for c, o in observations.items()},
                            truth=(frame.ids, frame.positions), sent_bytes=published))
        if progress:
            progress(k + 1, len(dataset.frames))
    per_camera = {c: acc.score() for c, acc in image.items()}
    metrics = {"image_plane": {"median": median_score(per_camera),
                               "per_camera": {c: s.as_dict() for c, s in per_camera.items()}},
               **ground.scores("ground_plane"),
               **ground_central.scores("ground_plane_centralized"),
               "scoring": scoring_conventions()}
    n = len(dataset.frames)
    return ReplayRecord(
        str(dataset.root), seed, n, rate_hz, grid, graph, metrics, error, detector,
        {"bytes_per_tracker": sent_bytes / sent_trackers if sent_trackers else 0.0,
         "bytes_per_frame_per_camera": sent_bytes / max(n * len(cameras), 1)},
        _time.perf_counter() - start)


def _detections(sensor: CameraSensor, cam: CalibratedCamera, frame: AnnotatedFrame,
                view: int, sensed: bool = True) -> tuple:
    """One camera's observation of an annotated frame, as (camera, boxes, None,
    features): no depth reaches the tracker.  ``sensed``: the sensor model on the
    annotated boxes of the people it shows (depth and range from their annotated
    positions, for occlusion order and the range limit); otherwise the annotated boxes
    themselves with noise-free features."""
    shown = np.flatnonzero(np.isfinite(frame.boxes[:, view, 0]))
    base = np.column_stack([frame.positions[shown], np.zeros(len(shown))])
    phi = viewing_angles(cam, base, np.zeros(len(shown)))
    if not sensed:
        return (cam, frame.boxes[shown, view], None,
                sensor.appearance.clean(frame.ids[shown], phi).astype(np.float32))
    depth = cam.to_camera(base)[:, 2]
    det = sensor.detect(cam, frame.ids[shown], frame.boxes[shown, view], depth,
                        cam.distance_to(base), phi)
    return cam, det.boxes, None, det.features
