"""`ommatidia bench`: per-module times next to the paper's, and message sizes.

The paper (sec. 6.4, i7-9700) reports local data association 38 ms per tracker, the
distributed Kalman filter 2 ms per tracker and the tracker manager 1.5 ms.  We time the
same modules inside a real run (the pipeline's own timers) and print the ratios.  Times
are wall-clock on a shared machine: read the ratios, not the absolute values.
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from protocol import as_json_bytes, decode, encode
from sim_bridge.site import load_site

from .pipeline import run_scene

PAPER_MS = {"association_per_tracker": 38.0, "filter_per_tracker": 2.0,
            "manager_per_tracker": 1.5}


def module_times(scene: str = "street-busy", frames: int | None = None, seed: int = 0) -> dict:
    """Per-module milliseconds of one collaborative run (pipeline timers)."""
    rec = run_scene(load_site(scene), "collaborative", seed, frames)
    return rec.timing_ms


def message_sizes(scene: str = "street-busy", frames: int = 40, seed: int = 0) -> dict:
    """Bytes per tracker of real tracker messages, msgpack vs the same content as JSON,
    and encode/decode microseconds."""
    from camera_agent.manager import CameraTracker
    from sim_bridge.world import World
    site = load_site(scene)
    world = World(site, seed, frames)
    trackers = {c: CameraTracker(c, feature_dim=site.sensor.appearance_dim) for c in world.cameras}
    packed = json_bytes = count = 0
    enc_s = dec_s = 0.0
    n_msgs = 0
    for _ in range(frames):
        truth, sensed = world.step()
        for c, s in sensed.items():
            trackers[c].observe(truth.frame, truth.time, s.camera, s.boxes, s.depth, s.features)
        messages = {c: t.outgoing() for c, t in trackers.items()}
        wire = {}
        for c, msg in messages.items():
            t0 = time.perf_counter()
            wire[c] = encode(msg)
            t1 = time.perf_counter()
            decode(wire[c])
            t2 = time.perf_counter()
            enc_s, dec_s, n_msgs = enc_s + t1 - t0, dec_s + t2 - t1, n_msgs + 1
            packed += len(wire[c])
            json_bytes += len(as_json_bytes(msg))
            count += len(msg.ids)
        for c, t in trackers.items():
            t.fuse([decode(wire[n]) for n in site.neighbours_of(c)])
    return {"msgpack_bytes_per_tracker": packed / max(count, 1),
            "json_bytes_per_tracker": json_bytes / max(count, 1),
            "json_over_msgpack": json_bytes / max(packed, 1),
            "encode_us": 1e6 * enc_s / max(n_msgs, 1), "decode_us": 1e6 * dec_s / max(n_msgs, 1)}


def report(scene: str = "street-busy", frames: int | None = None, seed: int = 0) -> str:
    t = module_times(scene, frames, seed)
    lines = [f"module times, {scene} collaborative seed {seed} (ms; paper: i7-9700)",
             f"{'module':28s} {'ours':>10s} {'paper':>8s} {'paper/ours':>11s}"]
    for key, paper in PAPER_MS.items():
        ours = t.get(key, float("nan"))
        lines.append(f"{key:28s} {ours:10.4f} {paper:8.1f} {paper / ours:10.0f}x")
    lines.append(f"{'camera_cycle (whole)':28s} {t['camera_cycle']:10.4f}")
    lines.append(f"{'frame (3 cameras + sim + eval)':28s} {t['per_frame']:10.3f}")
    m = message_sizes(scene, seed=seed)
    lines.append("")
    lines.append(f"message: {m['msgpack_bytes_per_tracker']:.0f} bytes/tracker msgpack, "
                 f"{m['json_bytes_per_tracker']:.0f} as JSON ({m['json_over_msgpack']:.1f}x); "
                 f"encode {m['encode_us']:.0f} us, decode {m['decode_us']:.0f} us per message")
    return "\n".join(lines)



def chain_site(cameras: int, directory: Path) -> Path:
    """A street-busy variant with ``cameras`` cameras in a chain (the street's three
    poses repeated), for scaling the mesh.  It has no static-baseline cameras: theirs
    are ids of the chain's."""
    base = load_site("street-busy")
    lines = ['base = "street-busy"', f'name = "street-{cameras}cams"', "baseline_cameras = []",
             "graph = [" + ", ".join(f'["cam{i}", "cam{i + 1}"]' for i in range(1, cameras))
             + "]"]
    for i in range(cameras):
        spec = base.cameras[i % len(base.cameras)]
        lines += ["[[cameras]]", f'id = "cam{i + 1}"',
                  f"position = [{', '.join(str(v) for v in spec.position)}]",
                  f"yaw_deg = {spec.yaw_deg}", f"pitch_deg = {spec.pitch_deg}"]
    path = directory / f"street-{cameras}cams.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def mesh_latency(site_path: Path, frames: int) -> dict:
    """Router, evaluator, one agent per camera and the simulator as processes; the
    simulator's median and p95 latency from publishing a frame to the last camera's
    fused output, against the in-process tracking time of the same frames."""
    import re

    from .up import LocalMesh

    site = load_site(site_path)
    with tempfile.TemporaryDirectory(prefix="ommatidia-bench-") as logs:
        mesh = LocalMesh(logs=Path(logs))
        try:
            if mesh.start_router() is None:
                raise RuntimeError(f"the router did not come up on {mesh.endpoint}")
            mesh.start("evaluator", "evaluate", str(site_path), "--quiet")
            for cam in site.cameras:
                mesh.start(cam.id, "camera", str(site_path), "--id", cam.id,
                           "--deadline-ms", "2000")
            sim = mesh.start("sim", "sim", str(site_path), "--no-drones", "--frames",
                             str(frames))
            sim.proc.wait(timeout=600)
        finally:
            mesh.stop()
        err = mesh.log_of("sim").read_text()
    found = re.search(r"median ([\d.]+) ms, p95 ([\d.]+) ms", err)
    if not found:
        raise RuntimeError(f"no latency line from the simulator: {err[-500:]}")
    local = run_scene(site, "collaborative", 0, frames).timing_ms
    return {"cameras": len(site.cameras), "median_ms": float(found.group(1)),
            "p95_ms": float(found.group(2)),
            "in_process_ms": local["tracking"] / frames}


def mesh_report(frames: int = 200) -> str:
    lines = [f"mesh latency, {frames} frames of street-busy, every process on this machine",
             f"{'cameras':>8s} {'median ms':>10s} {'p95 ms':>8s} {'in-process ms':>14s} "
             f"{'mesh adds ms':>13s}"]
    with tempfile.TemporaryDirectory() as tmp:
        for n in (3, 12):
            m = mesh_latency(chain_site(n, Path(tmp)), frames)
            lines.append(f"{m['cameras']:8d} {m['median_ms']:10.2f} {m['p95_ms']:8.2f} "
                         f"{m['in_process_ms']:14.2f} {m['median_ms'] - m['in_process_ms']:13.2f}")
    return "\n".join(lines)


#: The transport faults of the sweep: loss fractions at no delay, delays at no loss.
FAULTS = [(0.0, 0.0), (0.1, 0.0), (0.3, 0.0), (0.5, 0.0), (0.0, 100.0), (0.0, 300.0)]


def fault_sweep(scene: str = "street-busy", frames: int | None = None,
                deadline_ms: float = 100.0, seed: int = 0) -> str:
    """MOTA / IDF1 of `ommatidia up` with messages between agents lost or delayed,
    every process on this machine, agents waiting ``deadline_ms`` for their
    neighbours as deployed agents do (not `up`'s reproducible 2 s)."""
    import json
    import subprocess
    lines = [f"transport faults, {scene}, seed {seed}, deadline {deadline_ms:.0f} ms, "
             "every process on this machine",
             f"{'loss':>5s} {'delay ms':>8s} {'ground MOTA':>11s} {'IDF1':>6s} "
             f"{'image MOTA':>10s} {'IDF1':>6s} {'wall s':>7s}"]
    with tempfile.TemporaryDirectory() as tmp:
        for loss, delay in FAULTS:
            path = f"{tmp}/faults.json"
            cmd = [sys.executable, "-m", "services.cli", "up", scene, "--seed", str(seed),
                   "--deadline-ms", str(deadline_ms), "--loss", str(loss),
                   "--delay-ms", str(delay), "--json", path]
            if frames:
                cmd += ["--frames", str(frames)]
            start = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wall = time.perf_counter() - start
            scores = json.loads(Path(path).read_text())["tracking"]
            ground, image = scores["ground_plane"], scores["image_plane"]["median"]
            lines.append(f"{loss:5.0%} {delay:8.0f} {ground['mota']:11.1f} "
                         f"{ground['idf1']:6.1f} {image['mota']:10.1f} {image['idf1']:6.1f} "
                         f"{wall:7.0f}")
            print(lines[-1], file=sys.stderr, flush=True)
    return "\n".join(lines)


def _faulted_run(scene: str, seed: int, frames: int | None, deadline_ms: float,
                 actions: dict[int, Callable]) -> tuple[dict, float]:
    """One `up`-like run built here (router, evaluator, cameras, sim) so that faults can
    be timed by frame: ``actions[k](mesh)`` runs once the truth of frame k is out.
    Returns the tracking scores and the longest wait between two frames' truth (ms):
    how long the fault stalled the sequence."""
    import json
    import queue

    from protocol import decode_truth, keys

    from .mesh import MeshSettings, open_session
    from .up import LocalMesh

    site = load_site(scene)
    seen: queue.Queue[int] = queue.Queue()
    arrivals: list[float] = []

    def on_truth(sample) -> None:
        arrivals.append(time.perf_counter())
        seen.put(decode_truth(sample.payload.to_bytes()).frame)

    mesh = LocalMesh()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            if mesh.start_router() is None:
                raise RuntimeError(f"the router did not come up on {mesh.endpoint}")
            evaluator = mesh.start("evaluator", "evaluate", scene, "--quiet",
                                   "--json", f"{tmp}/run.json", "--idle-timeout", "60")
            for cam in site.cameras:
                mesh.start(cam.id, "camera", scene, "--id", cam.id,
                           "--deadline-ms", str(deadline_ms))
            session = open_session(MeshSettings(connect=(mesh.endpoint,)))
            watch = session.declare_subscriber(keys.truth(site.name), on_truth)
            mesh.start("sim", "sim", scene, "--no-drones", "--seed", str(seed),
                       *(["--frames", str(frames)] if frames else []))
            pending = dict(sorted(actions.items()))
            while pending and evaluator.proc.poll() is None:
                try:
                    frame = seen.get(timeout=1.0)
                except queue.Empty:
                    continue
                for at in [k for k in pending if k <= frame]:
                    pending.pop(at)(mesh)
            evaluator.proc.wait(900)
            watch.undeclare()
            session.close()
        finally:
            mesh.stop()
        gaps = np.diff(arrivals) if len(arrivals) > 1 else np.zeros(1)
        return json.loads(Path(f"{tmp}/run.json").read_text())["tracking"], 1e3 * gaps.max()


def _kill(name: str) -> Callable:
    def act(mesh) -> None:
        import os
        import signal
        child = next(c for c in mesh.children if c.name == name)
        os.kill(child.proc.pid, signal.SIGKILL)
        child.proc.wait()
    return act


def _revive(name: str) -> Callable:
    return lambda mesh: mesh.restart(next(c for c in mesh.children if c.name == name))


def restart_report(scene: str = "street-busy", seed: int = 0, frames: int | None = None,
                   deadline_ms: float = 100.0) -> str:
    """Issue 6's fault report: the metrics with no fault, with cam2 killed (SIGKILL) at
    frame 150 and started again at frame 200, and with the router killed and restarted
    at frame 150."""
    runs = {"no fault": {},
            "cam2 killed at 150, back at 200": {150: _kill("cam2"), 200: _revive("cam2")},
            "router killed and restarted at 150":
                {150: lambda mesh: (_kill("router")(mesh), _revive("router")(mesh))}}
    lines = [f"agent and router restarts, {scene}, seed {seed}, deadline {deadline_ms:.0f} ms",
             f"{'run':>36s} {'ground MOTA':>11s} {'IDF1':>6s} {'frames':>6s} "
             f"{'cam2 MOTA':>9s} {'IDF1':>6s} {'longest frame gap ms':>20s}"]
    for label, actions in runs.items():
        scores, gap_ms = _faulted_run(scene, seed, frames, deadline_ms, actions)
        ground, cam2 = scores["ground_plane"], scores["image_plane"]["per_camera"]["cam2"]
        lines.append(f"{label:>36s} {ground['mota']:11.1f} {ground['idf1']:6.1f} "
                     f"{ground['num_frames']:6d} {cam2['mota']:9.1f} {cam2['idf1']:6.1f} "
                     f"{gap_ms:20.0f}")
        print(lines[-1], file=sys.stderr, flush=True)
    return "\n".join(lines)
