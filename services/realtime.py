"""`ommatidia run --realtime`: the distributed tracker in a world that is not
frame-synchronous.

Each camera captures at its own rate and phase and stamps its frames with its own clock
(an offset and a drift from the time base, ``[[cameras]] rate_hz``, ``phase_ms``,
``clock_offset_ms``, ``clock_drift_ppm``); each message reaches a neighbour after the
link's delay with jitter (``[mesh] delay_ms``, ``jitter_ms``); a camera fuses, at each
capture, the messages that have arrived since its previous one
(:meth:`camera_agent.manager.CameraTracker.fuse` brings them to its capture time).  The
pedestrians walk at the site's frame rate, as in `ommatidia run`; a capture between
two of their frames sees them interpolated (:func:`sim_bridge.world.at_instant`).  The
network is scored
at the site's frames: each camera's latest estimates, predicted from its capture time to
the frame's instant as its own clock reads it, so that a camera's clock error and the
age of what it knows cost what they would cost a consumer of its estimates.

With every camera at the site's rate, no phase, no clock error and no delay this is
`ommatidia run` (collaborative) to the last digit: tests/test_realtime.py checks it.
See docs/time.md for what a deployment must provide.
"""

from __future__ import annotations

import time
import zlib
from collections import defaultdict
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from camera_agent.manager import CameraTracker, TrackEstimates
from camera_agent.tracks import TrackerConfig
from protocol import decode, encode
from sim_bridge.clocks import SAME_INSTANT_S, CameraClock, camera_clocks, capture_schedule
from sim_bridge.site import Site
from sim_bridge.world import World, at_instant

from .evaluator import Evaluator
from .pipeline import RunRecord, _timing_summary

@dataclass(frozen=True)
class RealTime:
    """The timing of a real-time run: every camera's clock and the links' delay."""

    clocks: dict[str, CameraClock]
    delay_s: float = 0.0
    jitter_s: float = 0.0
    #: False fuses every message as if captured now (for measuring what the alignment
    #: buys, ``bench --realtime``)
    align_time: bool = True

    @classmethod
    def of_site(cls, site: Site, delay_ms: float | None = None,
                jitter_ms: float | None = None) -> "RealTime":
        """The site's timing (its cameras' rates, phases and clocks, its mesh's delay
        and jitter), the delay and jitter overridden where given."""
        clocks = camera_clocks(site)
        delay = site.mesh.delay_ms if delay_ms is None else delay_ms
        jitter = site.mesh.jitter_ms if jitter_ms is None else jitter_ms
        if delay < 0 or jitter < 0:
            raise ValueError(f"delay and jitter must be >= 0 ms, got {delay} and {jitter}")
        return cls(clocks, delay / 1e3, jitter / 1e3)

    def unsynchronised(self, seed: int, rates_hz: tuple[float, ...] | None = None,
                       offset_ms: float = 0.0) -> "RealTime":
        """Cameras as a deployment has them: rates taken in turn from ``rates_hz``
        (default: each its own), phases drawn uniformly over a period, and clock
        offsets of alternating sign, +-``offset_ms``; drawn from ``seed``."""
        rng = np.random.default_rng([seed, 0x7ea1])
        clocks = {}
        for k, (cam, clock) in enumerate(sorted(self.clocks.items())):
            rate = rates_hz[k % len(rates_hz)] if rates_hz else clock.rate_hz
            clocks[cam] = CameraClock(rate, float(rng.uniform(0, 1 / rate)),
                                      (offset_ms if k % 2 == 0 else -offset_ms) / 1e3,
                                      clock.drift)
        return replace(self, clocks=clocks)

    def describe(self) -> dict:
        rates = sorted({c.rate_hz for c in self.clocks.values()})
        offsets = [1e3 * c.offset_s for c in self.clocks.values()]
        return {"delay_ms": 1e3 * self.delay_s, "jitter_ms": 1e3 * self.jitter_s,
                "rates_hz": rates, "clock_offset_ms": [min(offsets), max(offsets)],
                "aligned": self.align_time}


@dataclass
class _Link:
    """Messages on their way to one camera: (arrival, sent, bytes), in sending order."""

    queue: list[tuple[float, float, bytes]] = field(default_factory=list)

    def due(self, now: float) -> list[tuple[float, float, bytes]]:
        arrived = [m for m in self.queue if m[0] <= now + SAME_INSTANT_S]
        self.queue = [m for m in self.queue if m[0] > now + SAME_INSTANT_S]
        return arrived


def run_realtime(site: Site, seed: int = 0, frames: int | None = None,
                 timing: RealTime | None = None, config: TrackerConfig | None = None,
                 progress: Callable[[int, int], None] | None = None) -> RunRecord:
    """One sequence of the distributed tracker in real time (see the module), scored
    at the site's frames as `ommatidia run` scores it."""
    timing = timing or RealTime.of_site(site)
    config = config or site.tracker_config()
    world = World(site, seed, frames)
    cams = list(world.cameras)
    missing = sorted(set(cams) - set(timing.clocks))
    if missing:
        raise ValueError(f"{site.name}: no clock for camera {', '.join(missing)}")
    neighbours = site.neighbours_at({})
    trackers = {c: CameraTracker(c, config, site.tracker_noise(c), site.sensor.appearance_dim,
                                 align_time=timing.align_time) for c in cams}
    links = {c: _Link() for c in cams}
    link_rng = {(a, b): np.random.default_rng([seed, zlib.crc32(f"{a}>{b}".encode())])
                for a in cams for b in neighbours[a]}
    evaluator = Evaluator(site, cams)
    rec = RunRecord(site, "collaborative", seed, world.frames, {}, {}, {})
    dt = 1.0 / site.frame_rate_hz
    truths = [world.advance()]
    start = truths[0].time
    captures = capture_schedule({c: timing.clocks[c] for c in cams}, start,
                                start + (world.frames - 1) * dt)
    counts = dict.fromkeys(cams, 0)
    ages: list[float] = []
    sent_bytes = sent_trackers = 0
    t_sim = t_track = t_eval = 0.0
    wall = time.perf_counter()
    next_capture, done = 0, 0
    use_depth = site.sensor.depth
    try:
        for k in range(world.frames):
            t0 = time.perf_counter()
            if k > 0:
                truths = [truths[-1], world.advance()]
            now = truths[-1].time
            sim = time.perf_counter() - t0
            track = 0.0
            while next_capture < len(captures) and captures[next_capture][0] <= now + SAME_INSTANT_S:
                tau = captures[next_capture][0]
                group = []
                while (next_capture < len(captures)
                       and abs(captures[next_capture][0] - tau) <= SAME_INSTANT_S):
                    group.append(captures[next_capture][1])
                    next_capture += 1
                t1 = time.perf_counter()
                seen = at_instant(truths[0], truths[-1], tau)
                sensed = {c: world.sense(c, seen) for c in group}
                t2 = time.perf_counter()
                sim += t2 - t1
                for c in group:
                    s = sensed[c]
                    # frames are each camera's own captures, numbered from 0
                    trackers[c].observe(counts[c], timing.clocks[c].read(tau), s.camera, s.boxes,
                                        s.depth if use_depth else None, s.features)
                    counts[c] += 1
                    wire = encode(trackers[c].outgoing())
                    for n in neighbours[c]:
                        delay = max(0.0, timing.delay_s + timing.jitter_s
                                    * float(link_rng[c, n].standard_normal()))
                        links[n].queue.append((tau + delay, tau, wire))
                for c in group:
                    due = links[c].due(tau)
                    ages.extend(tau - sent for _, sent, _ in due)
                    inbox = [decode(b) for _, _, b in due]
                    sent_bytes += sum(len(b) for _, _, b in due)
                    sent_trackers += sum(len(m.ids) for m in inbox)
                    trackers[c].fuse(inbox)
                track += time.perf_counter() - t2
            t3 = time.perf_counter()
            estimates = {c: _estimates_at(trackers[c], timing.clocks[c].read(now), config)
                         for c in cams}
            evaluator.add(k, truths[-1], world.cameras, estimates, estimates)
            t_sim, t_track = t_sim + sim, t_track + track
            t_eval += time.perf_counter() - t3
            if progress:
                progress(k + 1, world.frames)
            done = k + 1
    except KeyboardInterrupt:
        rec.interrupted = True
    rec.frames = done
    t4 = time.perf_counter()
    rec.metrics = evaluator.metrics()
    t_eval += time.perf_counter() - t4
    rec.camera_boxes, rec.truth_boxes = evaluator.camera_boxes, evaluator.truth_boxes
    rec.network_rows, rec.truth_rows = evaluator.network_rows, evaluator.truth_rows
    cycles = max(sum(counts.values()), 1)
    rec.timing_ms = _timing_summary([t.timings for t in trackers.values()], done, len(cams), {
        "total": time.perf_counter() - wall, "simulation": t_sim, "tracking": t_track,
        "evaluation": t_eval})
    rec.timing_ms["camera_cycle"] = 1e3 * t_track / cycles
    rec.message_bytes = {
        "bytes_per_tracker": sent_bytes / sent_trackers if sent_trackers else 0.0,
        "bytes_per_frame_per_camera": sent_bytes / cycles}
    refused: dict[str, int] = defaultdict(int)
    for tracker in trackers.values():
        for reasons in tracker.refused.values():
            for reason, n in reasons.items():
                refused[reason] += n
    rec.realtime = timing.describe() | {
        "captures": dict(counts),
        "message_age_ms": {"mean": 1e3 * float(np.mean(ages)) if ages else 0.0,
                           "p95": 1e3 * float(np.percentile(ages, 95)) if ages else 0.0},
        "refused": dict(refused)}
    return rec


def _estimates_at(tracker: CameraTracker, clock_now: float, config: TrackerConfig
                  ) -> TrackEstimates:
    """A camera's latest estimates at ``clock_now`` on its own clock (none before its
    first capture)."""
    if tracker.tracks.time is None:
        return tracker.estimates()
    return tracker.estimates().predicted(clock_now - tracker.tracks.time, config)


#: The conditions `bench --realtime` compares: (label, delay ms, jitter ms, clock offset
#: ms, camera rates Hz or None for the site's, aligned).  "sync" is `ommatidia run`.
CONDITIONS: tuple[tuple[str, float, float, float, tuple[float, ...] | None, bool], ...] = (
    ("frame-synchronous", 0, 0, 0, None, True),
    ("delay 0 +-20", 0, 20, 0, None, True),
    ("delay 50 +-20", 50, 20, 0, None, True),
    ("delay 100 +-20", 100, 20, 0, None, True),
    ("delay 200 +-20", 200, 20, 0, None, True),
    ("delay 100, clocks +-10", 100, 20, 10, None, True),
    ("delay 100, clocks +-50", 100, 20, 50, None, True),
    ("delay 100, +-10, 4 & 10 Hz", 100, 20, 10, (4.0, 10.0), True),
    ("  the same, not aligned", 100, 20, 10, (4.0, 10.0), False),
)


def condition_timing(site: Site, seed: int, condition) -> RealTime | None:
    """The timing of one of :data:`CONDITIONS` (None: frame-synchronous).  Real-time
    conditions have unsynchronised cameras: phases drawn from ``seed``."""
    label, delay, jitter, offset, rates, aligned = condition
    if label == "frame-synchronous":
        return None
    timing = RealTime.of_site(site, delay, jitter).unsynchronised(seed, rates, offset)
    return replace(timing, align_time=aligned)


def _one(scene: str, seed: int, frames: int | None, index: int) -> tuple[int, int, dict]:
    from sim_bridge.site import load_site

    from .pipeline import run_scene
    site = load_site(scene)
    timing = condition_timing(site, seed, CONDITIONS[index])
    rec = (run_scene(site, "collaborative", seed, frames) if timing is None
           else run_realtime(site, seed, frames, timing))
    return index, seed, rec.summary()


def realtime_report(scene: str, seeds: tuple[int, ...], frames: int | None = None,
                    jobs: int = 2, progress: Callable[[int, int], None] | None = None) -> str:
    """The table of `ommatidia bench --realtime`: ground and image-plane scores of the
    collaborative tracker under each of :data:`CONDITIONS`, over ``seeds`` (mean,
    min-max), with the age of the fused messages and the messages refused."""
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from .metrics import GROUND_GATE_M, IMAGE_IOU
    jobs_list = [(i, s) for i in range(len(CONDITIONS)) for s in seeds]
    results: dict[int, list[dict]] = defaultdict(list)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_one, scene, s, frames, i) for i, s in jobs_list]
        for done, fut in enumerate(as_completed(futures), 1):
            i, _, summary = fut.result()
            results[i].append(summary)
            if progress:
                progress(done, len(futures))
    seed_text = ",".join(map(str, seeds))
    lines = [f"real time, {scene}, collaborative, seeds {seed_text} (mean, min-max); ground "
             f"gate {GROUND_GATE_M:g} m, image IoU {IMAGE_IOU:g}; unsynchronised cameras "
             "have phases drawn per seed",
             f"{'condition':28s} {'ground MOTA':>19s} {'ground IDF1':>19s} "
             f"{'image MOTA':>11s} {'age ms':>6s} {'p95':>5s} {'refused':>7s}"]

    def spread(values: list[float]) -> str:
        return f"{np.mean(values):5.1f} ({min(values):5.1f}-{max(values):5.1f})"

    for i, condition in enumerate(CONDITIONS):
        runs = results[i]
        ground = [r["tracking"]["ground_plane"] for r in runs]
        image = [r["tracking"]["image_plane"]["median"]["mota"] for r in runs]
        rt = [r.get("realtime", {}) for r in runs]
        age = np.mean([r["message_age_ms"]["mean"] for r in rt]) if rt[0] else 0.0
        p95 = np.mean([r["message_age_ms"]["p95"] for r in rt]) if rt[0] else 0.0
        refused = sum(sum(r["refused"].values()) for r in rt if r)
        lines.append(f"{condition[0]:28s} {spread([g['mota'] for g in ground]):>19s} "
                     f"{spread([g['idf1'] for g in ground]):>19s} {np.mean(image):11.1f} "
                     f"{age:6.0f} {p95:5.0f} {refused:7d}")
    return "\n".join(lines)
