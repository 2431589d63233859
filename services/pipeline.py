"""`ommatidia run`: the whole tracking pipeline in one process.

Simulator -> per-camera trackers -> (encoded messages between graph neighbours) ->
evaluator.  Cameras exchange the same msgpack bytes they would send over the mesh, once
per frame and only with their neighbours, so the numbers here are the numbers of the
deployed system.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from camera_agent.geometry import PinholeCamera
from camera_agent.manager import CameraTracker, CentralTracker, TrackEstimates
from camera_agent.measurement import SensorNoise
from camera_agent.tracks import TrackerConfig
from protocol import decode, encode
from sim_bridge.sensor import truth_boxes
from sim_bridge.site import Site
from sim_bridge.world import World

from .metrics import GroundPlaneAccumulator, ImagePlaneAccumulator, median_score

MODES = ("collaborative", "single-view", "centralized")


def hypothesis_boxes(camera: PinholeCamera, est: TrackEstimates, max_range: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """A tracker's cylinders as boxes in ``camera``'s image (sec. 6.2): those in front of
    the camera, at an estimated range within ``max_range`` and at least partly inside
    the image.  Returns (local ids, boxes)."""
    if len(est.ids) == 0:
        return est.ids, np.zeros((0, 4))
    boxes, depth = camera.cylinder_boxes(est.x[:, :3], est.x[:, 3], est.x[:, 4])
    rng = camera.distance_to(est.x[:, :3])
    inside = ((depth > 0) & (rng <= max_range) & np.isfinite(boxes).all(axis=1)
              & (boxes[:, 2] > 0) & (boxes[:, 0] < camera.width)
              & (boxes[:, 3] > 0) & (boxes[:, 1] < camera.height))
    return est.ids[inside], boxes[inside]


def network_tracks(estimates: dict[str, TrackEstimates]) -> tuple[np.ndarray, np.ndarray]:
    """The network's ground-plane tracks: every camera's reported trackers grouped by
    consensus id, each group's position the information-weighted mean of its members
    (sum P^-1)^-1 sum P^-1 x, so a camera that only coasts on a person counts little."""
    if not estimates:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    gids = np.concatenate([e.global_ids for e in estimates.values()])
    if len(gids) == 0:
        return gids, np.zeros((0, 2))
    xy = np.concatenate([e.x[:, :2] for e in estimates.values()])
    info = np.linalg.inv(np.concatenate([e.P[:, :2, :2] for e in estimates.values()]))
    uniq, inverse = np.unique(gids, return_inverse=True)
    info_sum = np.zeros((len(uniq), 2, 2))
    vec_sum = np.zeros((len(uniq), 2))
    np.add.at(info_sum, inverse, info)
    np.add.at(vec_sum, inverse, np.einsum("nij,nj->ni", info, xy))
    return uniq, np.linalg.solve(info_sum, vec_sum[..., None])[..., 0]


@dataclass
class RunRecord:
    """Everything a run produced, for the JSON, the exports and the plot."""

    site: Site
    mode: str
    seed: int
    frames: int
    metrics: dict
    timing_ms: dict
    message_bytes: dict
    camera_boxes: dict[str, list[tuple]] = field(default_factory=dict)  # cam -> rows
    truth_boxes: dict[str, list[tuple]] = field(default_factory=dict)
    network_rows: list[tuple] = field(default_factory=list)  # (frame, gid, x, y)
    truth_rows: list[tuple] = field(default_factory=list)
    interrupted: bool = False  # stopped early (Ctrl-C): the scores cover ``frames``

    def summary(self) -> dict:
        return {"scene": self.site.name, "mode": self.mode, "seed": self.seed,
                "frames": self.frames, "interrupted": self.interrupted,
                "tracking": self.metrics,
                "timing_ms": self.timing_ms, "messages": self.message_bytes}


def run_scene(site: Site, mode: str = "collaborative", seed: int = 0,
              frames: int | None = None, config: TrackerConfig | None = None,
              progress: Callable[[int, int], None] | None = None) -> RunRecord:
    """Run one sequence end to end and score it (image plane per camera, ground plane
    for the network)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    config = config or site.tracker_config()
    world = World(site, seed, frames)
    n_frames = world.frames
    sensor = site.sensor
    noise = SensorNoise(sensor.box_noise_frac, sensor.depth_noise_rel, sensor.depth_noise_abs)
    cam_ids = list(world.cameras)
    dim = sensor.appearance_dim
    if mode == "centralized":
        central = CentralTracker(config, noise, dim)
    else:
        trackers = {c: CameraTracker(c, config, noise, dim) for c in cam_ids}
    neighbours = {c: site.neighbours_of(c) if mode == "collaborative" else [] for c in cam_ids}
    image_acc = {c: ImagePlaneAccumulator(0.3) for c in cam_ids}
    ground_acc = GroundPlaneAccumulator(1.0)
    rec = RunRecord(site, mode, seed, n_frames, {}, {}, {},
                    camera_boxes={c: [] for c in cam_ids}, truth_boxes={c: [] for c in cam_ids})
    sent_bytes = sent_trackers = 0
    t_sim = t_track = t_eval = 0.0
    wall = time.perf_counter()
    done = 0
    try:
        for k in range(n_frames):
            t0 = time.perf_counter()
            truth, sensed = world.step()
            t1 = time.perf_counter()
            if mode == "centralized":
                central.step(truth.frame, truth.time, [
                    (s.camera, s.boxes, s.depth, s.features) for s in sensed.values()])
                shared = central.estimates()
                estimates = {c: shared for c in cam_ids}
                net_ids, net_xy = shared.global_ids, shared.x[:, :2]
            else:
                for c in cam_ids:
                    s = sensed[c]
                    trackers[c].observe(truth.frame, truth.time, s.camera, s.boxes, s.depth,
                                        s.features)
                wire = {c: encode(trackers[c].outgoing()) for c in cam_ids}
                for c in cam_ids:
                    inbox = [decode(wire[n]) for n in neighbours[c]]
                    sent_bytes += sum(len(wire[n]) for n in neighbours[c])
                    sent_trackers += sum(len(m.ids) for m in inbox)
                    trackers[c].fuse(inbox)
                estimates = {c: trackers[c].estimates() for c in cam_ids}
                net_ids, net_xy = network_tracks(estimates)
            t2 = time.perf_counter()
            for c in cam_ids:
                cam = sensed[c].camera
                gt_ids, gt_boxes, _ = truth_boxes(cam, truth, sensor.max_range_m)
                hyp_ids, hyp_boxes = hypothesis_boxes(cam, estimates[c], sensor.max_range_m)
                image_acc[c].add(gt_ids, gt_boxes, hyp_ids, hyp_boxes)
                rec.truth_boxes[c].extend((k, int(i), *b) for i, b in zip(gt_ids, gt_boxes))
                rec.camera_boxes[c].extend((k, int(i), *b) for i, b in zip(hyp_ids, hyp_boxes))
            ground_acc.add(truth.ids, truth.positions[:, :2], net_ids, net_xy)
            rec.truth_rows.extend((k, int(i), *p[:2]) for i, p in zip(truth.ids, truth.positions))
            rec.network_rows.extend((k, int(i), *p) for i, p in zip(net_ids, net_xy))
            t3 = time.perf_counter()
            t_sim, t_track, t_eval = t_sim + t1 - t0, t_track + t2 - t1, t_eval + t3 - t2
            if progress:
                progress(k + 1, n_frames)
            done = k + 1
    except KeyboardInterrupt:
        # Ctrl-C ends the run, not the results: everything up to here is scored.
        rec.interrupted = True
    rec.frames = n_frames = done
    t4 = time.perf_counter()
    per_camera = {c: acc.score() for c, acc in image_acc.items()}
    ground = ground_acc.score()
    t_eval += time.perf_counter() - t4
    rec.metrics = {
        "image_plane": {"median": median_score(per_camera),
                        "per_camera": {c: s.as_dict() for c, s in per_camera.items()}},
        "ground_plane": ground.as_dict(),
    }
    timings = [central.timings] if mode == "centralized" else [t.timings for t in trackers.values()]
    rec.timing_ms = _timing_summary(timings, n_frames, len(cam_ids), {
        "total": time.perf_counter() - wall, "simulation": t_sim, "tracking": t_track,
        "evaluation": t_eval})
    rec.message_bytes = {
        "bytes_per_tracker": sent_bytes / sent_trackers if sent_trackers else 0.0,
        "bytes_per_frame_per_camera": sent_bytes / max(n_frames * len(cam_ids), 1)}
    return rec


def _timing_summary(timings, frames: int, cameras: int, stages: dict[str, float]) -> dict:
    """Milliseconds: whole stages, per frame, and per module per tracker (the paper's
    units: local data association and filter per tracker, manager per tracker)."""
    out = {k: 1e3 * v for k, v in stages.items()}
    out["per_frame"] = out["total"] / max(frames, 1)
    out["camera_cycle"] = out["tracking"] / max(frames * cameras, 1)
    for name in ("association", "filter", "manager"):
        secs = sum(t.seconds.get(name, 0.0) for t in timings)
        count = sum(t.trackers.get(name, 0) for t in timings)
        if count:
            out[f"{name}_per_tracker"] = 1e3 * secs / count
    return out
