"""`ommatidia video`: one real camera end to end, scored against ground truth.

Frames (:class:`camera_agent.video.FrameSource`) -> person detector -> appearance
features -> the project's :class:`camera_agent.manager.CameraTracker` on the ground
plane of a calibrated camera -> image-plane boxes of the tracks -> CLEAR MOT / IDF1
(:mod:`services.metrics`) at IoU 0.5, the usual bar for boxes, and 0.3, the bar of the
simulated runs, and an annotated MP4.  Everything that reads a file is built before the
first frame, so a bad path fails at once with its name.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from camera_agent.manager import CameraTracker
from camera_agent.video import (VIDEO_NOISE, VIDEO_TRACKER, Detector, FrameSource,
                                HsvHistogram, OnnxDetector, OnnxReid, VideoCamera,
                                VideoError)

from .evaluator import hypothesis_boxes
from .ground_truth import GroundTruth, read_ground_truth
from .metrics import ImagePlaneAccumulator
from .view import FrameShot

#: The IoU thresholds the image-plane scores are given at.
IOU_THRESHOLDS = (0.5, 0.3)


@dataclass
class VideoRecord:
    """What a video run produced: scores per IoU threshold (empty without ground truth),
    the processing rate and where the time went."""

    source: str
    frames: int
    fps: float
    timing_ms: dict
    metrics: dict = field(default_factory=dict)  # "iou_0.5" -> MotScore.as_dict()
    interrupted: bool = False

    def summary(self) -> dict:
        return {"source": self.source, "frames": self.frames, "fps": self.fps,
                "interrupted": self.interrupted, "timing_ms": self.timing_ms,
                "image_plane": self.metrics}


class TrackVideoWriter:
    """An MP4 (OpenCV's ``mp4v`` codec, which every OpenCV wheel has) of the frames with
    each track's box and id drawn, one colour per id so that an identity switch shows
    as a change of colour."""

    def __init__(self, path: str | Path, fps: float, width: int, height: int):
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                      (width, height))
        if not self.writer.isOpened():
            raise VideoError(f"{path}: OpenCV cannot write an MP4 video there")

    @staticmethod
    def colour(track_id: int) -> tuple[int, int, int]:
        """A bright, stable BGR colour of an id (golden-ratio steps round the hue circle)."""
        hue = int((track_id * 0.618034 % 1.0) * 180)
        bgr = cv2.cvtColor(np.uint8([[[hue, 220, 255]]]), cv2.COLOR_HSV2BGR)[0, 0]
        return tuple(int(c) for c in bgr)

    def write(self, image: np.ndarray, ids: np.ndarray, boxes: np.ndarray) -> None:
        canvas = image.copy()
        for track_id, (x1, y1, x2, y2) in zip(ids, np.round(boxes).astype(int)):
            colour = self.colour(int(track_id))
            cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 2)
            cv2.putText(canvas, str(int(track_id)), (x1, max(y1 - 4, 12)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 2, cv2.LINE_AA)
        self.writer.write(canvas)

    def close(self) -> None:
        self.writer.release()


@dataclass
class VideoRun:
    """The parts of a run, every file among them opened and checked."""

    video: VideoCamera
    tracker: CameraTracker
    truth: GroundTruth | None
    writer: TrackVideoWriter | None


def open_camera(calibration: str, width: int, height: int):
    """The calibrated camera of ``calibration``: a Tsai XML file (PETS 2009), or
    ``INTRINSIC,EXTRINSIC`` OpenCV files (metres), whose image size is the video's.  A
    calibration for another image size would put every person in the wrong place, so
    it is an error."""
    from camera_agent.calibration import CalibrationError, load_opencv_camera, load_tsai_camera
    if "," in calibration:
        intrinsic, extrinsic = calibration.split(",", 1)
        return load_opencv_camera(intrinsic, extrinsic, width, height)
    camera = load_tsai_camera(calibration)
    if (camera.width, camera.height) != (width, height):
        raise CalibrationError(f"{calibration}: calibrated for {camera.width}x{camera.height}"
                               f" images, but the video's are {width}x{height}")
    return camera


def open_detector(spec: str | None, score_threshold: float | None, tiles: tuple[int, int]
                  ) -> Detector:
    """An ONNX model's path; ``score_threshold`` None: the detector's own default.
    OpenCV's HOG people detector is not offered: OpenCV 5, what a default install
    gets, no longer has it."""
    if spec is None:
        raise VideoError("no --detector: give an SSD ONNX person detector model, such as "
                         "ssdlite_mobilenet_v2_coco.onnx")
    if spec.lower() == "hog":
        raise VideoError("--detector hog: OpenCV's HOG people detector is not offered "
                         f"(OpenCV {cv2.__version__} has none); give an SSD ONNX model, such "
                         "as ssdlite_mobilenet_v2_coco.onnx")
    threshold = {} if score_threshold is None else {"score_threshold": score_threshold}
    return OnnxDetector(spec, tiles=tiles, **threshold)


def open_video_camera(args, start_at: float | None = None) -> VideoCamera:
    """The real camera of `ommatidia video` / `ommatidia camera --video` arguments, in
    the order a user would fix them: the video, the calibration, the models.
    ``start_at``: a file plays as a live camera from then (see :class:`FrameSource`)."""
    source = FrameSource(args.video, args.fps, start_at)
    camera = open_camera(args.calibration, source.width, source.height)
    detector = open_detector(args.detector, args.score_threshold, args.tiles)
    extractor = OnnxReid(args.reid) if args.reid else HsvHistogram()
    return VideoCamera(source, detector, extractor, camera)


def open_video_run(args) -> VideoRun:
    """`ommatidia video`'s parts from its arguments: the camera, then the ground truth
    and the output."""
    video = open_video_camera(args)
    truth = read_ground_truth(args.gt) if args.gt else None
    source = video.source
    writer = (TrackVideoWriter(args.output, source.fps, source.width, source.height)
              if args.output else None)
    tracker = CameraTracker(Path(source.spec).stem or "camera", VIDEO_TRACKER, VIDEO_NOISE,
                            video.extractor.dim)
    return VideoRun(video, tracker, truth, writer)


def run_video(video: VideoCamera, tracker: CameraTracker, truth: GroundTruth | None = None,
              frames: int | None = None, writer: TrackVideoWriter | None = None,
              progress: Callable[[int, int], None] | None = None,
              watch: Callable[[FrameShot], None] | None = None) -> VideoRecord:
    """Track one camera's frames (at most ``frames``) and score the tracks' boxes
    against ``truth``.

    A track's box is its cylinder projected into the image
    (:func:`services.evaluator.hypothesis_boxes`, as the simulated runs are scored),
    not the detection it was associated with: it covers the frames the detector missed
    the person in (the filter's prediction) and its size is filtered over many
    detections, where a single SSD box is loose.  On PETS at IoU 0.5 the projected
    boxes scored MOTA 74.1, IDF1 68.3; the associated detections 67.1 and 65.3 (they
    cover only detected frames: 50 % more misses); the detection where there is one and
    the cylinder elsewhere 69.8 and 67.0.

    A single camera has no neighbours: each frame is ``observe`` then ``fuse`` with no
    messages, the camera cycle of the in-process pipeline's single-view mode.  Ctrl-C
    ends the run and keeps what was scored.  ``watch``: called with every frame as the live view
    shows it (the picture, detections and tracks; no ground truth on the ground)."""
    scores = {t: ImagePlaneAccumulator(t) for t in IOU_THRESHOLDS} if truth is not None else {}
    source, camera = video.source, video.camera
    total = frames or source.frame_count or 0
    seconds = dict.fromkeys(("tracker", "scoring"), 0.0)
    done, interrupted = 0, False
    wall = time.perf_counter()
    try:
        for seen in video.observations(frames):
            frame = seen.frame
            t0 = time.perf_counter()
            tracker.observe(frame.index, frame.time, camera, seen.boxes, None, seen.features)
            tracker.fuse([])
            ids, hyp = hypothesis_boxes(camera, tracker.estimates(), np.inf)
            t1 = time.perf_counter()
            if truth is not None:
                scored = truth.scored(frame.index, ids, hyp)
                for accumulator in scores.values():
                    accumulator.add(*scored)
            if writer is not None:
                writer.write(frame.image, ids, hyp)
            if watch is not None:
                watch(FrameShot(frame.index, frame.time, {tracker.camera_id: camera},
                                {tracker.camera_id: tracker.estimates()},
                                detections={tracker.camera_id: seen.boxes},
                                images={tracker.camera_id: frame.image}))
            seconds["tracker"] += t1 - t0
            seconds["scoring"] += time.perf_counter() - t1
            done += 1
            if progress:
                progress(done, max(total, done))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if writer is not None:
            writer.close()
        source.close()
    elapsed = time.perf_counter() - wall
    timing = {f"{name}_per_frame": 1e3 * s / max(done, 1)
              for name, s in {**video.seconds, **seconds}.items()}
    timing["total"] = 1e3 * elapsed
    return VideoRecord(source.spec, done, done / max(elapsed, 1e-9), timing,
                       {f"iou_{t}": acc.score().as_dict() for t, acc in scores.items()},
                       interrupted)


def metrics_table(rec: VideoRecord) -> str:
    """The run's scores per IoU threshold (percent) and its speed, as plain text."""
    lines = [f"{rec.source}  frames={rec.frames}"]
    if rec.metrics:
        lines.append(f"{'image plane':16s} {'MOTA':>7s} {'IDF1':>7s} {'MOTP':>7s} "
                     f"{'FP':>6s} {'FN':>6s} {'IDSW':>5s}")
        for name, s in rec.metrics.items():
            label = f"IoU {name.removeprefix('iou_')}"
            lines.append(f"{label:16s} {s['mota']:7.2f} {s['idf1']:7.2f} {s['motp']:7.2f} "
                         f"{s['fp']:6.0f} {s['fn']:6.0f} {s['idsw']:5.0f}")
    t = rec.timing_ms
    lines.append(f"{rec.fps:.1f} frames per second ({t['total'] / 1e3:.1f} s): per frame "
                 f"detector {t['detector_per_frame']:.1f} ms, features "
                 f"{t['features_per_frame']:.1f} ms, tracker {t['tracker_per_frame']:.1f} ms, "
                 f"scoring and video {t['scoring_per_frame']:.1f} ms")
    return "\n".join(lines)
