"""`ommatidia sim`: the simulated world as a process on the mesh.

Publishes every camera's sensor frame on that camera's key and the ground truth for the
evaluator.  In frame-synchronous mode (the default) it waits, before each next frame,
until every camera has reported the current one (or ``step_timeout`` passes: a dead
agent slows the sequence down but never stops it), which makes a run over the mesh
reproduce `ommatidia run` exactly.  With ``realtime`` it publishes at the site's frame
rate whatever the agents do.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from protocol import (ControlMessage, ProtocolError, SensorMessage, TruthMessage,
                      encode_control, encode_sensor, encode_truth, estimates_origin, keys)
from services.mesh import MeshSettings, Stop, open_session, say

from .site import Site
from .world import World

EVALUATOR_ID = "evaluator"


def sensor_message(frame) -> SensorMessage:
    """A :class:`SensorFrame` as the wire message (float64 kept: agents must see what the
    in-process pipeline sees)."""
    cam = frame.camera
    return SensorMessage(camera_id=frame.camera_id, frame=frame.frame, time=frame.time,
                         focal=cam.focal, cx=cam.cx, cy=cam.cy, width=cam.width,
                         height=cam.height, rotation=cam.rotation, position=cam.position,
                         boxes=frame.boxes, depth=frame.depth, features=frame.features)


def truth_message(truth) -> TruthMessage:
    return TruthMessage(frame=truth.frame, time=truth.time, ids=truth.ids,
                        positions=truth.positions, velocities=truth.velocities,
                        headings=truth.headings, radii=truth.radii, heights=truth.heights,
                        classes=truth.classes)


def wait_for_agents(session, site: str, expected: set[str], timeout: float, stop: Stop) -> set[str]:
    """Poll the liveliness tokens until every expected agent is up; returns the missing."""
    give_up = time.monotonic() + timeout
    while True:
        alive = {keys.last_chunk(r.ok.key_expr)
                 for r in session.liveliness().get(keys.all_agents(site)) if r.ok is not None}
        missing = expected - alive
        if not missing or time.monotonic() > give_up or stop:
            return missing
        time.sleep(0.1)


def run_sim(site: Site, seed: int, frames: int | None, settings: MeshSettings,
            wait_agents_s: float = 60.0, step_timeout_s: float = 5.0, realtime: bool = False,
            stop: Stop | None = None) -> int:
    stop = stop or Stop()
    sys.setswitchinterval(0.0005)  # see camera_agent.agent: samples arrive on other threads
    world = World(site, seed, frames)
    name, cams = site.name, list(world.cameras)
    session = open_session(settings)
    reported: dict[int, set[str]] = {}
    latencies: list[float] = []  # publish -> last camera's fused report, per frame
    changed = threading.Condition()

    def on_estimates(sample) -> None:
        try:
            sender, frame = estimates_origin(sample.payload.to_bytes())
        except ProtocolError:  # a bad message is the evaluator's to report, not ours
            return
        with changed:
            reported.setdefault(frame, set()).add(sender)
            changed.notify_all()

    declared = [session.declare_subscriber(keys.all_estimates(name), on_estimates)]
    try:
        pubs = {c: session.declare_publisher(keys.sensor(name, c)) for c in cams}
        pub_truth = session.declare_publisher(keys.truth(name))
        pub_control = session.declare_publisher(keys.control(name))
        declared += [*pubs.values(), pub_truth, pub_control]
        missing = wait_for_agents(session, name, set(cams) | {EVALUATOR_ID}, wait_agents_s, stop)
        if missing:
            say(f"sim: starting without {', '.join(sorted(missing))} (not up after "
                f"{wait_agents_s:.0f} s)")
        pub_control.put(encode_control(ControlMessage(event="start", frames=world.frames,
                                                      seed=seed)))
        period = 1.0 / site.frame_rate_hz
        for k in range(world.frames):
            if stop:
                break
            started = time.monotonic()
            truth, sensed = world.step()
            frames_out = [encode_sensor(sensor_message(sensed[c])) for c in cams]
            published = time.monotonic()
            pub_truth.put(encode_truth(truth_message(truth)))
            for c, data in zip(cams, frames_out):
                pubs[c].put(data)
            if realtime:
                time.sleep(max(0.0, period - (time.monotonic() - started)))
                continue
            with changed:
                changed.wait_for(lambda: reported.get(k, set()) >= set(cams) or bool(stop),
                                 timeout=step_timeout_s)
                late = set(cams) - reported.pop(k, set())
            if not late:
                latencies.append(time.monotonic() - published)
            if late:
                say(f"sim: frame {k}: no report from {', '.join(sorted(late))} "
                    f"within {step_timeout_s:.1f} s; going on")
        pub_control.put(encode_control(ControlMessage(event="end", frames=world.frames,
                                                      seed=seed)))
        time.sleep(0.2)  # let the end message leave before the session closes
        if latencies:
            ms = 1e3 * np.asarray(latencies)
            say(f"sim: latency from publish to the last camera's fused output: median "
                f"{np.median(ms):.2f} ms, p95 {np.percentile(ms, 95):.2f} ms over {len(ms)} frames")
    finally:
        for entity in reversed(declared):
            entity.undeclare()
        session.close()
    return 0
