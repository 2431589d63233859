"""A real camera's front end: frames, person detections and appearance features.

What the simulator's sensor gives a :class:`camera_agent.manager.CameraTracker`, a live
camera has to compute: this module reads frames (a video file, a folder of images, or an
RTSP/HTTP stream through OpenCV), finds people in them (an ONNX detector run by
onnxruntime) and describes each box (an HSV colour histogram, or an
ONNX re-identification network).  Each part checks its file when it is built, so a bad
path is one :class:`VideoError` naming it, before any frame is processed.

Boxes are ``(x1, y1, x2, y2)`` pixels and images OpenCV's BGR ``uint8``, as everywhere
in the project; features are L2-normalised rows, which the tracker's cosine distances
(eq. 9) assume.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Protocol

import cv2
import numpy as np

from .measurement import SensorNoise
from .tracks import TrackerConfig

#: What an image folder's frames may be stored as.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
#: Sources opened as network streams rather than files.
STREAM_SCHEMES = ("rtsp://", "rtsps://", "http://", "https://")
#: The frame rate assumed for an image folder, or a stream that does not say (PETS: 10).
DEFAULT_FPS = 10.0


#: The tracker on a real camera: the simulator's defaults (:class:`TrackerConfig`) but
#: for three of them, measured on PETS 2009 S2.L1 view 1 (the shared SSDLite at score
#: 0.2, 2 x 1 tiles; IoU 0.5, MOTA / IDF1; the defaults score 66.5 / 60.5, these
#: 74.1 / 68.3):
#:
#: * births after 3 associations, not 2 (72.7 / 65.9 with 2): a real detector's false
#:   positives come back a frame or two on the same clutter, where the simulator's are
#:   scattered;
#: * no track reported after 2 frames without a detection, not 8 (70.6 / 67.4 with 8):
#:   a real detector misses a person in a group for whole stretches, and the ground-
#:   plane prediction drifts off them within a fraction of a second, so longer coasting
#:   boxes were mostly false positives (1 and 3 frames scored within half a point);
#: * deaths after 15 frames, 1.5 s at PETS's 10 fps, not 30 (IDF1 68.3 against 64.3,
#:   MOTA alike): colour histograms tell people apart less well than the simulator's
#:   re-identification features, so a tracker that comes back after a long absence
#:   takes somebody else more often.  IDF1 moves by 3 points between neighbouring
#:   settings (10 and 20 frames: 65.3, 65.1), so this is a measurement, not a sharp
#:   optimum.
#:
#: * galleries fed by the front box of a group too (``gallery_front_boxes``): IDF1
#:   71.3 against 70.1 (MOTA 73.2 against 73.1; IoU 0.3: 76.9 against 75.9).  Small
#:   beside the spread above, but of the sign it has on the MultiviewX crowd and on a
#:   real image: the person in front of a group is seen whole, their histogram theirs.
#:
#: The appearance gate (0.55 -> 0.7) changed nothing; the acceleration noise (1 -> 0.5
#: or 2 m/s^2) lowered IDF1 by 5 to 11 points.
VIDEO_TRACKER = TrackerConfig(confirm_hits=3, report_max_misses=2, max_misses=15,
                              gallery_front_boxes=True)
#: The box corners' pixel noise, a fraction of the box height, as in the simulator
#: (0.03 gave 72.9 / 60.6, 0.1 gave 71.1 / 70.9: it trades MOTA for IDF1).
VIDEO_NOISE = SensorNoise(box_noise_frac=0.05)


class VideoError(Exception):
    """A frame source, detector or feature model that cannot be used; the message names
    the file (or stream) and says why."""


@dataclass(frozen=True)
class Frame:
    """One image of a source: its index from 0, its time in seconds and the BGR pixels."""

    index: int
    time: float
    image: np.ndarray


class FrameSource:
    """Frames of a video file, a folder of images (in file-name order) or a stream.

    A file's or folder's frame ``k`` is at ``k / fps`` seconds, so a recorded sequence
    runs the same however fast it is processed; a stream's frames are stamped with the
    time they are read, on the wall clock, the time base every device of a network
    shares (docs/time.md): a live camera does not wait for a slow tracker, and the
    filter's motion model and the neighbours' fusion need the real capture instant.
    ``start_at`` (a time-base instant, seconds since the Unix epoch) plays a file as a
    live camera instead: frame ``k`` is released at ``start_at + k / fps`` on the wall
    clock and stamped so, which is how a recording joins a network of live devices.
    The first frame is read when the source is opened: a file OpenCV cannot decode fails
    here, not mid-run.
    """

    def __init__(self, spec: str | Path, fps: float | None = None,
                 start_at: float | None = None):
        self.spec = str(spec)
        self.start_at = start_at
        self.skipped = 0  # frames a file played as a live camera lost to a slow consumer
        self.live = self.spec.lower().startswith(STREAM_SCHEMES)
        path = Path(self.spec)
        self._paths: list[Path] | None = None
        self._capture = None
        if not self.live and not path.exists():
            raise VideoError(f"{self.spec}: no such file or folder")
        if path.is_dir():
            self._paths = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._paths:
                raise VideoError(f"{self.spec}: a folder with no images "
                                 f"({', '.join(IMAGE_SUFFIXES)})")
            self.fps = fps or DEFAULT_FPS
            self.frame_count: int | None = len(self._paths)
            first = self._read_image(0)
        else:
            self._capture = cv2.VideoCapture(self.spec)
            ok, first = self._capture.read() if self._capture.isOpened() else (False, None)
            if not ok:
                self._capture.release()
                what = "cannot open the stream" if self.live else "not a video OpenCV can read"
                raise VideoError(f"{self.spec}: {what}")
            self.fps = fps or self._capture.get(cv2.CAP_PROP_FPS) or DEFAULT_FPS
            count = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT))
            self.frame_count = count if count > 0 and not self.live else None
        self._first = first
        self.height, self.width = first.shape[:2]

    def _read_image(self, k: int) -> np.ndarray:
        image = cv2.imread(str(self._paths[k]), cv2.IMREAD_COLOR)
        if image is None:
            raise VideoError(f"{self._paths[k]}: not an image OpenCV can read")
        return image

    def frames(self, limit: int | None = None) -> Iterator[Frame]:
        """The source's frames, at most ``limit``; a source is read once."""
        image, k = self._first, 0
        self._first = None
        if image is None:
            raise VideoError(f"{self.spec}: the frames were read already")
        while image is not None and (limit is None or k < limit):
            if self.live:
                stamp = time.time()
            elif self.start_at is None:
                stamp = k / self.fps
            else:
                stamp = self.start_at + k / self.fps
                time.sleep(max(0.0, stamp - time.time()))
            yield Frame(k, stamp, image)
            k += 1
            image = self._next(k)
            # played as a live camera: frames whose time has passed while the consumer
            # worked are gone, as a camera's driver hands over the newest frame
            while (self.start_at is not None and image is not None
                   and self.start_at + (k + 1) / self.fps <= time.time()
                   and (limit is None or k + 1 < limit)):
                self.skipped += 1
                k += 1
                image = self._next(k)
        self.close()

    def _next(self, k: int) -> np.ndarray | None:
        if self._paths is not None:
            return self._read_image(k) if k < len(self._paths) else None
        ok, image = self._capture.read()
        return image if ok else None

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()


class Detector(Protocol):
    """A person detector: boxes ``(n, 4)`` and their scores ``(n,)`` in one BGR image."""

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def _onnx_session(path: str | Path, what: str):
    """An onnxruntime CPU session of ``path``, or a :class:`VideoError` naming it."""
    import onnxruntime as ort
    if not Path(path).is_file():
        raise VideoError(f"{path}: no such {what} model")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # the graph optimiser's warnings are not the user's
    # Idle worker threads spin by default, waiting for the next operator: on a loaded
    # 2-core machine they take the cores from the rest of the frame (measured 2.4 x the
    # wall time of a detection with spinning on).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own, unexported, exception types
        raise VideoError(f"{path}: not an ONNX model onnxruntime can run ({err})") from None


class OnnxDetector:
    """An SSD-style detector exported from the TensorFlow Object Detection API (the
    shared SSDLite MobileNetV2): uint8 RGB images ``(N, H, W, 3)`` in, normalised
    ``(ymin, xmin, ymax, xmax)`` boxes, scores and COCO classes out, non-maximum
    suppression done inside the graph.

    SSD's smallest anchors are a fifth of the input's height, and the people of a
    surveillance view are smaller: PETS's walkers are about 80 of 576 pixels, which the
    network finds but places loosely (on PETS at IoU 0.5, recall 0.67 and precision
    0.75 on the whole frame).  So the frame is cut into ``tiles`` (columns, rows) that
    overlap by ``overlap`` of a tile, run as one batch, in which a person is larger
    relative to the anchors: two side-by-side tiles gave recall 0.80 and precision 0.90
    at IoU 0.5 (score 0.2) for twice the network time (2 x 2 tiles: 0.81 and 0.78, for
    4 x the time).  A box that touches a tile's inner edge is a person cut by it, whom
    the neighbouring tile sees whole (the overlap is wider than a person), so it is
    dropped; boxes of the overlap that both tiles found are merged by non-maximum
    suppression at ``nms_iou``.

    ``input_size`` (width, height) is what each tile is resized to: the network was
    trained at 300 x 300, and larger inputs did not find more people on PETS.  Tiles
    are resized bilinearly: area averaging cost more and found fewer (recall 0.78).

    ``score_threshold``: 0.2 rather than the usual 0.3 or 0.5, since the tracker's births
    after three associations filter what it lets through; on PETS it found more people
    than 0.3 (recall 0.80 against 0.73, precision 0.90 against 0.91) and the tracks'
    MOTA was higher (74.1 against 72.9 at IoU 0.5; IDF1 68.3 against 71.3)."""

    PERSON = 1  # COCO class id
    EDGE_PX = 2.0  # a box this close to a tile's inner edge was cut by it

    def __init__(self, path: str | Path, input_size: tuple[int, int] = (300, 300),
                 score_threshold: float = 0.2, tiles: tuple[int, int] = (2, 1),
                 overlap: float = 0.2, nms_iou: float = 0.5):
        self.session = _onnx_session(path, "detector")
        names = {o.name.split(":")[0]: o.name for o in self.session.get_outputs()}
        wanted = ("detection_boxes", "detection_scores", "detection_classes")
        missing = [w for w in wanted if w not in names]
        inputs = self.session.get_inputs()
        if missing or len(inputs) != 1 or inputs[0].type != "tensor(uint8)":
            raise VideoError(f"{path}: not an SSD detector with a uint8 image input and "
                             f"outputs {', '.join(wanted)}")
        self.input_name = inputs[0].name
        self.output_names = [names[w] for w in wanted]
        self.input_size = tuple(int(v) for v in input_size)
        self.score_threshold = score_threshold
        self.tiles, self.overlap, self.nms_iou = tiles, overlap, nms_iou

    def _tile_origins(self, width: int, height: int) -> tuple[np.ndarray, int, int]:
        """Top-left corners ``(k, 2)`` of the tiles and the tiles' width and height."""
        (nx, ny), ov = self.tiles, self.overlap
        tw = int(np.ceil(width / (nx - (nx - 1) * ov)))
        th = int(np.ceil(height / (ny - (ny - 1) * ov)))
        xs = np.round(np.linspace(0, width - tw, nx)).astype(int)
        ys = np.round(np.linspace(0, height - th, ny)).astype(int)
        return np.array([(x, y) for y in ys for x in xs]), tw, th

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = image.shape[:2]
        origins, tw, th = self._tile_origins(w, h)
        batch = np.stack([cv2.resize(image[y:y + th, x:x + tw], self.input_size,
                                     interpolation=cv2.INTER_LINEAR) for x, y in origins])
        boxes, scores, classes = self.session.run(
            self.output_names, {self.input_name: np.ascontiguousarray(batch[..., ::-1])})
        keep = (classes.astype(int) == self.PERSON) & (scores >= self.score_threshold)
        tile, _ = np.nonzero(keep)
        yx = boxes[keep]
        x0, y0 = origins[tile, 0], origins[tile, 1]
        xyxy = np.stack([x0 + yx[:, 1] * tw, y0 + yx[:, 0] * th,
                         x0 + yx[:, 3] * tw, y0 + yx[:, 2] * th], axis=1)
        inner = ((x0 > 0) & (xyxy[:, 0] - x0 < self.EDGE_PX)
                 | (x0 + tw < w) & (x0 + tw - xyxy[:, 2] < self.EDGE_PX)
                 | (y0 > 0) & (xyxy[:, 1] - y0 < self.EDGE_PX)
                 | (y0 + th < h) & (y0 + th - xyxy[:, 3] < self.EDGE_PX))
        xyxy, score = xyxy[~inner].astype(float), scores[keep][~inner].astype(float)
        if len(origins) > 1 and len(xyxy) > 1:
            kept = cv2.dnn.NMSBoxes(np.column_stack([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]]
                                                    ).tolist(), score.tolist(), 0.0, self.nms_iou)
            kept = np.sort(np.asarray(kept, dtype=int).reshape(-1))
            xyxy, score = xyxy[kept], score[kept]
        return xyxy, score


class FeatureExtractor(Protocol):
    """Appearance features ``(n, dim)``, L2-normalised, of ``n`` boxes in a BGR image."""

    dim: int

    def features(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray: ...


def _l2_normalised(rows: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(rows, axis=1, keepdims=True)
    return (rows / np.maximum(norm, 1e-12)).astype(np.float32)


def _crop_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Integer boxes inside the image, at least one pixel each way."""
    b = np.round(np.asarray(boxes, dtype=float).reshape(-1, 4)).astype(int)
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, width - 1)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, height - 1)
    b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
    return b


class HsvHistogram:
    """A colour histogram of a person: hue x saturation x value, separately for the
    upper and the lower half of the body (shirt and trousers tell people apart where
    one histogram of the whole box mixes them), over the central part of the box only
    (a detection box has background at its sides).  Each half's histogram sums to one,
    so a far person's few pixels weigh as much as a near one's; the two are concatenated
    and L2-normalised.  Hue bins are many and value bins few: lighting changes value
    along the walk, hue much less."""

    def __init__(self, bins: tuple[int, int, int] = (8, 4, 3), inset: float = 0.2):
        self.bins = bins
        self.inset = inset  # fraction of the box width left out on each side
        self.dim = 2 * int(np.prod(bins))

    def features(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        h, w = image.shape[:2]
        b = _crop_boxes(boxes, w, h)
        out = np.zeros((len(b), self.dim))
        ranges = [0, 180, 0, 256, 0, 256]
        half = self.dim // 2
        for k, (x1, y1, x2, y2) in enumerate(b):
            dx = int(self.inset * (x2 - x1))
            body = hsv[y1:y2, x1 + dx:max(x2 - dx, x1 + dx + 1)]
            middle = max(len(body) // 2, 1)
            for part, rows in enumerate((body[:middle], body[middle:])):
                if rows.size == 0:
                    continue
                hist = cv2.calcHist([rows], [0, 1, 2], None, list(self.bins), ranges)
                out[k, part * half:(part + 1) * half] = hist.ravel() / max(hist.sum(), 1.0)
        return _l2_normalised(out)


class OnnxReid:
    """A person re-identification network (e.g. OSNet exported to ONNX): crops resized
    to the network's input, RGB, ImageNet mean and standard deviation, in the layout its
    input declares (NCHW or NHWC, found by where the 3 channels are); its output row is
    the feature, L2-normalised.  The crop size and the feature size are read from the
    model, so any such network fits without options."""

    MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
    STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

    def __init__(self, path: str | Path):
        self.session = _onnx_session(path, "re-identification")
        inp, out = self.session.get_inputs()[0], self.session.get_outputs()[0]
        shape = inp.shape
        usable = (len(shape) == 4 and 3 in shape[1:]
                  and (shape[0] == 1 or not isinstance(shape[0], int))  # 1, or any (named)
                  and all(isinstance(s, int) for s in shape[1:])
                  and isinstance(out.shape[-1], int))
        if not usable:
            raise VideoError(f"{path}: a re-identification model needs a fixed image input "
                             f"(N or 1, 3, H, W) or (N or 1, H, W, 3) and a fixed feature "
                             f"size; this one has input {shape} and output {out.shape}")
        self.channels_first = shape[1] == 3
        height, width = shape[2:4] if self.channels_first else shape[1:3]
        self.size = (int(width), int(height))
        self.input_name, self.output_name = inp.name, out.name
        self.dim = int(out.shape[-1])
        self.one_at_a_time = shape[0] == 1  # else any batch size (a named dimension)

    def features(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        b = _crop_boxes(boxes, w, h)
        if len(b) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        crops = np.stack([cv2.resize(image[y1:y2, x1:x2], self.size) for x1, y1, x2, y2 in b])
        batch = (crops[..., ::-1].astype(np.float32) / 255.0 - self.MEAN) / self.STD
        if self.channels_first:
            batch = batch.transpose(0, 3, 1, 2)
        step = 1 if self.one_at_a_time else len(batch)
        out = [self.session.run([self.output_name],
                                {self.input_name: np.ascontiguousarray(batch[i:i + step])})[0]
               for i in range(0, len(batch), step)]
        return _l2_normalised(np.concatenate(out).reshape(len(b), -1))


@dataclass(frozen=True)
class Observation:
    """One frame's people as a tracker takes them: boxes and features, no depth (the
    calibrated camera puts them on the ground)."""

    frame: Frame
    boxes: np.ndarray
    features: np.ndarray


@dataclass
class VideoCamera:
    """A real camera: what the simulator's sensor frames carry, computed from its own
    frames.  ``camera`` is its calibration
    (:class:`camera_agent.calibration.CalibratedCamera`); ``seconds`` adds up the time
    spent detecting and describing people."""

    source: FrameSource
    detector: Detector
    extractor: FeatureExtractor
    camera: object
    seconds: dict[str, float] = field(
        default_factory=lambda: {"detector": 0.0, "features": 0.0})

    def observations(self, limit: int | None = None) -> Iterator[Observation]:
        for frame in self.source.frames(limit):
            t0 = time.perf_counter()
            boxes, _ = self.detector.detect(frame.image)
            t1 = time.perf_counter()
            features = self.extractor.features(frame.image, boxes)
            self.seconds["detector"] += t1 - t0
            self.seconds["features"] += time.perf_counter() - t1
            yield Observation(frame, boxes, features)
