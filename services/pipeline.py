"""`ommatidia run`: the whole tracking pipeline in one process.

Simulator -> per-camera trackers -> (encoded messages between graph neighbours) ->
evaluator.  Cameras exchange the same msgpack bytes they would send over the mesh, once
per frame and only with their neighbours, so the numbers here are the numbers of the
deployed system.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable


from camera_agent.manager import CameraTracker, CentralTracker
from camera_agent.tracks import TrackerConfig
from drone_agent.viewpoints import DEFAULT_POLICY
from protocol import decode, encode
from sim_bridge.site import Site, unseen_people
from sim_bridge.world import World

from .evaluator import Evaluator
from .fleet import InProcessFleet
from .perception import InProcessPerception
from .view import FrameShot

MODES = ("collaborative", "single-view", "centralized")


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
    drones: dict = field(default_factory=dict)  # flight figures when drones flew
    classification: dict = field(default_factory=dict)  # TC / P when cameras classified
    realtime: dict = field(default_factory=dict)  # timing and message ages in real time
    drone_rows: list[tuple] = field(default_factory=list)  # (frame, drone, x, y), truly

    def unseen(self) -> dict | None:
        """On a site that replays a trajectory file, who of the people this run had
        no static camera could see (:func:`sim_bridge.site.unseen_people`); None on
        simulated walkers, which walk the site's covered paths."""
        if self.site.trajectory_path() is None:
            return None
        rows = self.truth_rows
        return unseen_people(self.site, [r[0] for r in rows], [r[1] for r in rows],
                             [(r[2], r[3]) for r in rows])

    def summary(self) -> dict:
        out = {"scene": self.site.name, "mode": self.mode, "seed": self.seed,
               "frames": self.frames, "interrupted": self.interrupted,
               "tracking": self.metrics,
               "timing_ms": self.timing_ms, "messages": self.message_bytes}
        unseen = self.unseen()
        if unseen is not None:
            out["pedestrians"] = {"unseen": unseen}
        if self.drones:
            out["drones"] = self.drones
        if self.classification:
            out["classification"] = self.classification
        if self.realtime:
            out["realtime"] = self.realtime
        return out


def run_scene(site: Site, mode: str = "collaborative", seed: int = 0,
              frames: int | None = None, config: TrackerConfig | None = None,
              progress: Callable[[int, int], None] | None = None,
              drones: int = 0, policy: str = DEFAULT_POLICY, weights=None,
              freeze_at: float | None = None, static_baseline: bool = False,
              watch: Callable[[FrameShot], None] | None = None) -> RunRecord:
    """Run one sequence end to end and score it (image plane per camera, ground plane
    for the network).  ``drones``: how many of the site's drones fly (in-process
    vehicles under the MPC) and track as cameras; they classify the people's logos and
    fly where ``policy`` (:data:`drone_agent.viewpoints.POLICIES`, "learned" with its
    ``weights``) sends them, and the record gains TC / P.  The centralized filter has no
    per-camera trackers to key beliefs by: its drones only track.

    ``static_baseline``: the paper's SC instead (:meth:`Site.static_baseline`, no
    drones): every static camera classifies, shares its evidence with its ring
    neighbours, and TC / P are the median camera's (sec. 6.3).

    ``watch``: called with every frame as the live view shows it
    (:class:`services.view.FrameShot`)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if static_baseline:
        if drones:
            raise ValueError("the static baseline flies no drones")
        site = site.static_baseline()
    if not 0 <= drones <= len(site.drones):
        raise ValueError(f"{site.name} has {len(site.drones)} drones; cannot fly {drones}")
    config = config or site.tracker_config()
    drone_ids = [d.id for d in site.drones[:drones]]
    world = World(site, seed, frames, drone_ids)
    fleet = InProcessFleet(site, drone_ids, seed) if drone_ids else None
    classifiers = [c.id for c in site.cameras] if static_baseline else drone_ids
    perception = None
    if classifiers and mode != "centralized":
        share_with = None  # drones: every other drone
        if mode != "collaborative":
            share_with = {c: [] for c in classifiers}
        elif static_baseline:
            share_with = {c: site.neighbours_of(c) for c in classifiers}
        perception = InProcessPerception(site, classifiers, policy, share_with, freeze_at,
                                         weights)
    n_frames = world.frames
    sensor = site.sensor
    cam_ids = list(world.cameras) + drone_ids
    dim = sensor.appearance_dim
    if mode == "centralized":
        central = CentralTracker(config, site.tracker_noise(), dim,
                                 camera_noise={d: site.tracker_noise(d) for d in drone_ids})
    else:
        trackers = {c: CameraTracker(c, config, site.tracker_noise(c), dim) for c in cam_ids}
    # Image-plane scores are the static cameras' (comparable with and without drones);
    # the drones' trackers count in the network's ground-plane tracks.
    evaluator = Evaluator(site, list(world.cameras))
    rec = RunRecord(site, mode, seed, n_frames, {}, {}, {})
    sent_bytes = sent_trackers = 0
    t_sim = t_track = t_eval = 0.0
    wall = time.perf_counter()
    done = 0
    try:
        for k in range(n_frames):
            t0 = time.perf_counter()
            if fleet is not None:
                fleet.fly(1.0 / site.frame_rate_hz)
            truth, sensed = world.step(fleet.cameras() if fleet is not None else None)
            if fleet is not None or k == 0:  # without drones the graph never changes
                neighbours = _neighbours(site, mode, fleet, cam_ids)
            # a drone places what it sees where its own telemetry says it is
            known = {c: s.camera for c, s in sensed.items()} | (
                fleet.estimated_cameras() if fleet is not None else {})
            # monocular cameras (``[sensor] depth = false``) place people on the ground
            observations = {c: (known[c], s.boxes, s.depth if sensor.depth else None,
                                s.features) for c, s in sensed.items()}
            t1 = time.perf_counter()
            if mode == "centralized":
                central.step(truth.frame, truth.time, observations)
                shared = central.estimates()
                estimates = {c: shared for c in cam_ids}
                reporters = {"central": shared}
                published = {}
            else:
                frame_bytes, frame_trackers, published = distributed_step(
                    trackers, neighbours, truth.frame, truth.time, observations)
                sent_bytes, sent_trackers = sent_bytes + frame_bytes, sent_trackers + frame_trackers
                estimates = {c: trackers[c].estimates() for c in cam_ids}
                reporters = estimates
                if perception is not None:
                    perception.observe(truth.frame, sensed, trackers)
                if fleet is not None and perception is not None:
                    fleet.viewpoints.update(perception.decide(fleet.poses(), estimates))
            t2 = time.perf_counter()
            evaluator.add(k, truth, {c: sensed[c].camera for c in cam_ids}, estimates, reporters)
            rec.drone_rows.extend((k, d, *sensed[d].camera.position[:2]) for d in drone_ids)
            if watch is not None:
                watch(FrameShot(
                    k, truth.time, {c: s.camera for c, s in sensed.items()}, estimates,
                    reporters, frozenset(drone_ids), {c: s.boxes for c, s in sensed.items()},
                    (truth.ids, truth.positions[:, :2]),
                    perception.reported_beliefs(estimates) if perception is not None else {},
                    published))
            if perception is not None:
                perception.score(truth, estimates)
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
    rec.metrics = evaluator.metrics()
    t_eval += time.perf_counter() - t4
    rec.camera_boxes, rec.truth_boxes = evaluator.camera_boxes, evaluator.truth_boxes
    rec.network_rows, rec.truth_rows = evaluator.network_rows, evaluator.truth_rows
    timings = [central.timings] if mode == "centralized" else [t.timings for t in trackers.values()]
    rec.timing_ms = _timing_summary(timings, n_frames, len(cam_ids), {
        "total": time.perf_counter() - wall, "simulation": t_sim, "tracking": t_track,
        "evaluation": t_eval})
    if fleet is not None:
        rec.drones = fleet.summary()
    if perception is not None:
        rec.classification = perception.scores.score() | {
            "policy": "static" if static_baseline else policy}
    rec.message_bytes = {
        "bytes_per_tracker": sent_bytes / sent_trackers if sent_trackers else 0.0,
        "bytes_per_frame_per_camera": sent_bytes / max(n_frames * len(cam_ids), 1)}
    return rec


def distributed_step(trackers: dict[str, CameraTracker], neighbours: dict[str, list[str]],
                     frame: int, time: float, observations: dict[str, tuple]
                     ) -> tuple[int, int, dict[str, int]]:
    """One frame of the distributed tracker: every camera observes its detections
    (``observations``: camera id -> (camera, boxes, depth or None, features)), then
    fuses the encoded messages of its graph neighbours.  Returns the bytes and the
    trackers the messages carried, and each camera's message size."""
    for c, tracker in trackers.items():
        tracker.observe(frame, time, *observations[c])
    wire = {c: encode(tracker.outgoing()) for c, tracker in trackers.items()}
    sent_bytes = sent_trackers = 0
    for c, tracker in trackers.items():
        inbox = [decode(wire[n]) for n in neighbours[c]]
        sent_bytes += sum(len(wire[n]) for n in neighbours[c])
        sent_trackers += sum(len(m.ids) for m in inbox)
        tracker.fuse(inbox)
    return sent_bytes, sent_trackers, {c: len(m) for c, m in wire.items()}


def _neighbours(site: Site, mode: str, fleet, cam_ids: list[str]) -> dict[str, list[str]]:
    """This frame's communication graph: none in single view, the site's graph with
    the drones where they are now (sec. 6.1) when collaborating."""
    if mode != "collaborative":
        return {c: [] for c in cam_ids}
    return site.neighbours_at(fleet.positions() if fleet is not None else {})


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
