"""The `ommatidia` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from camera_agent.calibration import CalibrationError
from camera_agent.video import VideoError
from drone_agent.beliefs import CLASSIFIED_THRESHOLD
from drone_agent.viewpoints import DEFAULT_POLICY, POLICIES, PolicyError, ViewpointChooser
from sim_bridge.site import SiteError, load_site

from .devices import DeviceError
from .export import TrackFileError
from .mesh import MeshError
from .pipeline import MODES, RunRecord, run_scene
from .plots import DEFAULT_TRAIL_S
from .recording import LogError
from .replay import ReplayError
from .report import ReportError
from .view import ViewError

DEFAULT_SCENE = "street-busy"
#: train-policy's DAgger rounds and PPO steps after cloning: those of the shipped weights.
BC_ROUNDS, PPO_STEPS = 40, 0


class Progress:
    """A one-line progress bar on stderr (only redrawn a few times a second)."""

    def __init__(self, label: str, unit: str = "frames", stream=sys.stderr):
        self.label, self.unit, self.stream = label, unit, stream
        self.start = self.last = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if done < total and now - self.last < 0.25:
            return
        self.last = now
        width = 30
        filled = int(width * done / max(total, 1))
        rate = done / max(now - self.start, 1e-9)
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                          f"{done}/{total} {self.unit}  {rate:5.1f}/s")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def score_lines(metrics: dict) -> list[str]:
    """Per-camera, median image-plane and ground-plane scores, one row each."""
    img = metrics["image_plane"]
    rows = [(cam, s) for cam, s in img["per_camera"].items()]
    rows.append(("median (image)", img["median"]))
    rows.append(("ground plane", metrics["ground_plane"]))
    if "ground_plane_centralized" in metrics:
        rows.append(("  centralized", metrics["ground_plane_centralized"]))
    lines = [f"{'':16s} {'MOTA':>7s} {'IDF1':>7s} {'MOTP':>7s} {'FP':>6s} {'FN':>6s} {'IDSW':>5s}"]
    for name, s in rows:
        lines.append(f"{name:16s} {s['mota']:7.2f} {s['idf1']:7.2f} {s['motp']:7.2f} "
                     f"{s['fp']:6.0f} {s['fn']:6.0f} {s['idsw']:5.0f}")
    return lines


def metrics_table(rec: RunRecord) -> str:
    """The run's scores as a plain-text table (percent, like the paper)."""
    lines = [f"{rec.site.name}  mode={rec.mode}  seed={rec.seed}  frames={rec.frames}",
             *score_lines(rec.metrics)]
    c = rec.classification
    if c:
        percent = lambda v: "-" if v is None else f"{v:.1f} %"  # noqa: E731
        when = ("never everybody right at once" if c["time_to_all_s"] is None
                else f"everybody right from {c['time_to_all_s']:.1f} s")
        who = "static baseline" if c["policy"] == "static" else f"{c['policy']} drones"
        lines.append(f"classification ({who}), at the last frame: TC {percent(c['tc'])} of "
                     f"the trackers classified (belief > 0.95), P {percent(c['p'])} classified "
                     f"with their person's class; {when}")
    d = rec.drones
    if "mpc_median_ms" in d:  # flown in process: the flight figures are here
        lines.append(f"drones: {len(flown_drones(rec))} flew, MPC median "
                     f"{d['mpc_median_ms']:.1f} ms (p95 {d['mpc_p95_ms']:.1f}), "
                     f"{d['geofence_breaches']} geofence breaches; "
                     + ", ".join(f"{k} {v:.1f} m from its viewpoint at the end"
                                 for k, v in d["distance_to_viewpoint_m"].items()))
    elif d:  # over the mesh: the flight figures stay with the drones' agents
        lines.append("drones: " + ", ".join(f"{k} reported {n} frames"
                                            for k, n in d["frames_reported"].items()))
    t = rec.timing_ms
    lines.append(f"time: {t['total'] / 1e3:.1f} s total, camera cycle {t['camera_cycle']:.2f} ms, "
                 f"{rec.message_bytes['bytes_per_tracker']:.0f} bytes per tracker per message")
    if rec.realtime:
        r = rec.realtime
        refused = ", ".join(f"{n} {why}" for why, n in r["refused"].items()) or "none"
        lines.append(
            f"real time: link delay {r['delay_ms']:g} ms +- {r['jitter_ms']:g}, cameras at "
            f"{' & '.join(f'{h:g}' for h in r['rates_hz'])} Hz, clock offsets "
            f"{r['clock_offset_ms'][0]:g} to {r['clock_offset_ms'][1]:g} ms; messages fused "
            f"{r['message_age_ms']['mean']:.0f} ms after capture (p95 "
            f"{r['message_age_ms']['p95']:.0f}), refused: {refused}")
    return "\n".join(lines)


def write_outputs(rec: RunRecord, out: Path) -> None:
    """--out DIR: per-camera tracker and ground-truth boxes (MOTChallenge txt) and the
    network's ground-plane tracks and ground truth (CSV)."""
    from .export import write_ground_csv, write_mot_boxes
    for cam in rec.camera_boxes:
        write_mot_boxes(out / f"{cam}_tracks.txt", rec.camera_boxes[cam])
        write_mot_boxes(out / f"{cam}_gt.txt", rec.truth_boxes[cam])
    write_ground_csv(out / "network_tracks.csv", rec.network_rows)
    write_ground_csv(out / "ground_truth.csv", rec.truth_rows)


def show_and_save(rec, table: str, json_path: str | None) -> None:
    """Say whether the run was cut short, print its table, write its JSON summary."""
    if rec.interrupted:
        print(f"interrupted: the scores below cover the first {rec.frames} frames",
              file=sys.stderr)
    print(table)
    if json_path:
        Path(json_path).write_text(json.dumps(rec.summary(), indent=2))
        print(f"metrics: {json_path}")


def unseen_warning(rec: RunRecord) -> str | None:
    """One line when a replayed trajectory file puts people where no static camera sees
    them (:meth:`RunRecord.unseen`): the evaluator keeps everyone present in the
    ground-plane ground truth, so they count as misses there."""
    unseen = rec.unseen()
    if unseen is None or not unseen["unseen_person_frames"]:
        return None
    ranges = [str(a) if a == b else f"{a}-{b}" for a, b in unseen["frame_ranges"]]
    shown = ", ".join(ranges[:MAX_RANGES_SHOWN]) + (
        f", ... ({len(ranges)} stretches)" if len(ranges) > MAX_RANGES_SHOWN else "")
    who = "unless a drone sees them" if rec.drones else "no tracker can avoid"
    return (f"{rec.site.name}: {unseen['never_seen']} of {unseen['people']} people are never "
            f"inside any static camera's view, {unseen['unseen_person_frames']} of "
            f"{unseen['person_frames']} person-frames are outside every view (frames "
            f"{shown}); the ground plane still scores them, as misses {who}")


#: How many stretches of frames the unseen-people warning names (the JSON has them all).
MAX_RANGES_SHOWN = 6


def emit(rec: RunRecord, args: argparse.Namespace, label: str) -> int:
    """Print the table and write --json / --out / --plot; 130 if the run was cut short."""
    warning = unseen_warning(rec)
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    show_and_save(rec, metrics_table(rec), args.json)
    if args.out:
        write_outputs(rec, Path(args.out))
        print(f"tracks and ground truth: {args.out}/")
    if getattr(args, "plot", "none") != "none":
        from .plots import birds_eye
        plot = Path(args.plot or (Path(args.out or ".") / f"{run_name(rec)}.png"))
        birds_eye(rec.site, rec.truth_rows, rec.network_rows, plot, label,
                  getattr(args, "trail_s", DEFAULT_TRAIL_S), rec.drone_rows)
        print(f"bird's-eye view: {plot}")
    return 130 if rec.interrupted else 0


def flown_drones(rec: RunRecord) -> list[str]:
    """The drones of a run: those flown in process, or those that reported over the
    mesh."""
    return list(rec.drones.get("estimate_error_m") or rec.drones.get("frames_reported") or {})


def run_name(rec: RunRecord) -> str:
    """What was run, as a file name: scene, mode, seed, and the drones and their policy,
    the static baseline or real time when they were part of it, so that no run's
    picture overwrites another's."""
    name = f"{rec.site.name}_{rec.mode}_seed{rec.seed}"
    if rec.drones:
        name += f"_{len(flown_drones(rec))}drones"
    if rec.classification:
        name += f"_{rec.classification.get('policy', 'policy')}"
    if rec.realtime:
        name += "_realtime"
    return name


def open_network_view(args: argparse.Namespace, name: str, site=None,
                      frame_rate_hz: float | None = None):
    """The live view ``--view`` asks for (:mod:`services.view`), or None."""
    if getattr(args, "view", None) is None:
        return None
    from .view import NetworkView, open_view
    view = NetworkView(open_view(args.view, name), site, frame_rate_hz)
    print(f"live view: {args.view or 'the Rerun viewer'}", file=sys.stderr)
    return view


def _close_view(view) -> None:
    if view is not None:
        view.close()


def _check_drones(site, count: int) -> None:
    if count > len(site.drones):
        raise SiteError(f"{site.name}: --drones {count}, but the site has "
                        f"{len(site.drones)} drone(s)")


def cmd_run(args: argparse.Namespace) -> int:
    site = load_site(args.scene)
    _check_drones(site, args.drones)
    label = f"{site.name} {args.mode} seed {args.seed}" + (
        f" + {args.drones} drone(s)" if args.drones else "")
    if args.static_baseline:
        if args.drones:
            raise SiteError("--static-baseline flies no drones: leave out --drones")
        site.static_baseline()  # a clear error if the site has no baseline cameras
        label += " static baseline"
    progress = None if args.quiet else Progress(label)
    if args.realtime:
        from .realtime import RealTime, run_realtime
        if args.mode != "collaborative" or args.drones or args.static_baseline:
            raise SiteError("--realtime runs the collaborative network of static cameras: "
                            "leave out --mode, --drones and --static-baseline")
        if args.view is not None:
            raise SiteError("--view shows frame-synchronous runs; watch a real-time one "
                            "with `ommatidia up SCENE --realtime` and `ommatidia view SCENE`")
        timing = RealTime.of_site(site, args.delay_ms, args.jitter_ms)
        return emit(run_realtime(site, args.seed, args.frames, timing, progress=progress),
                    args, label + " real time")
    view = open_network_view(args, f"{site.name}-{args.mode}-seed{args.seed}",
                             site.static_baseline() if args.static_baseline else site)
    try:
        rec = run_scene(site, args.mode, args.seed, args.frames,
                        progress=progress, drones=args.drones,
                        policy=args.policy, weights=args.weights,
                        freeze_at=_freeze_at(args), static_baseline=args.static_baseline,
                        watch=view.show if view is not None else None)
    finally:
        _close_view(view)
    return emit(rec, args, label)


def _settings(args: argparse.Namespace, identity: str, site=None):
    """Where and as whom (``identity``: its certificate under ``--tls``) to join."""
    from .mesh import resolve_settings
    return resolve_settings(getattr(args, "connect", None), getattr(args, "mesh_mode", None),
                            getattr(args, "listen", None), site, getattr(args, "tls", None),
                            identity)


def cmd_router(args: argparse.Namespace) -> int:
    from .mesh import run_router
    return run_router(args.listen, args.config, args.tls,
                      load_site(args.site) if args.site else None)


def cmd_certs(args: argparse.Namespace) -> int:
    from .certs import DEFAULT_ROUTER_NAMES, make_certificates
    site = load_site(args.scene)
    made = make_certificates(site, args.out, args.days,
                             tuple(args.router_name or DEFAULT_ROUTER_NAMES),
                             keep_ca_key=not args.no_ca_key)
    print(f"{args.out}: ca.pem and a certificate and key for {', '.join(made)}")
    return 0


def _mesh_site(args: argparse.Namespace):
    """The scene's site, or its static baseline (:meth:`Site.static_baseline`) with
    ``--static-baseline``."""
    site = load_site(args.scene)
    return site.static_baseline() if args.static_baseline else site


def _freeze_at(args: argparse.Namespace) -> float | None:
    return CLASSIFIED_THRESHOLD if args.freeze_beliefs else None


def cmd_sim(args: argparse.Namespace) -> int:
    from sim_bridge.publisher import MavlinkSettings, run_sim
    site = _mesh_site(args)
    mavlink = None if args.no_drones or not site.drones else MavlinkSettings(
        args.autopilot, args.mavlink_base_port, args.mavlink_host,
        _signing_keys(site, args.mavlink_signing))
    return run_sim(site, args.seed, args.frames, _settings(args, "sim", site), args.wait_agents,
                   args.step_timeout, args.realtime, mavlink=mavlink,
                   await_agents=tuple(a for a in (args.wait_for or "").split(",") if a))


def _signing_key(path: Path | str) -> bytes:
    """A MAVLink signing key file's key; a file that is not one is a one-line error
    (the MAVLink module is loaded only by the commands that fly)."""
    from drone_agent.flight import SigningKeyError, read_signing_key
    try:
        return read_signing_key(path)
    except SigningKeyError as err:
        raise SiteError(str(err)) from None


def _signing_keys(site, folder: str | None) -> dict[str, bytes] | None:
    """Every drone's MAVLink signing key from ``folder``, or None (no signing)."""
    if folder is None:
        return None
    from drone_agent.flight import SIGNING_KEY_SUFFIX
    return {d.id: _signing_key(Path(folder) / f"{d.id}{SIGNING_KEY_SUFFIX}")
            for d in site.drones}


def _faults(args: argparse.Namespace, site):
    """The injected link faults: the flags, the delay and jitter defaulting to the
    site's ``[mesh]`` ones."""
    from .mesh import LinkFaults
    return LinkFaults(args.loss, site.mesh.delay_ms if args.delay_ms is None else args.delay_ms,
                      site.mesh.jitter_ms if args.jitter_ms is None else args.jitter_ms)


def cmd_camera(args: argparse.Namespace) -> int:
    from camera_agent.agent import CameraAgent
    from drone_agent.sharing import SharedBeliefs
    site = _mesh_site(args)
    video = None
    if args.video:
        from .video import open_video_camera
        if not args.calibration or args.static_baseline:
            raise SiteError("--video needs --calibration, and a video camera does not "
                            "classify (no --static-baseline)")
        video = open_video_camera(args, args.start_at)  # every file checked before joining
    # in the static baseline every camera classifies and shares with its ring neighbours
    shared = SharedBeliefs(args.id, site.classifier_params().classes,
                           site.neighbours_of(args.id), _freeze_at(args)) \
        if args.static_baseline and args.id in {c.id for c in site.cameras} else None
    agent = CameraAgent(site, args.id, _settings(args, args.id, site), args.deadline_ms,
                        args.realtime, args.max_age_ms, shared=shared, video=video,
                        frames=args.frames, faults=_faults(args, site))
    return agent.run()


def cmd_drone(args: argparse.Namespace) -> int:
    from drone_agent.agent import DroneError, parse_viewpoint, run_drone
    site = load_site(args.scene)
    if args.id not in {d.id for d in site.drones}:
        raise SiteError(f"{site.name}: no drone {args.id!r} "
                        f"(drones: {', '.join(d.id for d in site.drones) or 'none'})")
    try:
        viewpoint = parse_viewpoint(args.goto) if args.goto else None
    except ValueError as err:
        raise SiteError(str(err)) from None
    settings = None if viewpoint is not None else _settings(args, args.id, site)
    if args.setup_signing and not args.mavlink_key:
        raise SiteError("--setup-signing gives the vehicle the key of --mavlink-key: give "
                        "that too")
    key = _signing_key(args.mavlink_key) if args.mavlink_key else None
    try:
        return run_drone(site, args.id, args.mavlink, settings, viewpoint, args.on_exit,
                         viewpoints=args.viewpoints, policy=args.policy, weights=args.weights,
                         freeze_at=_freeze_at(args), deadline_ms=args.deadline_ms,
                         health_timeout_s=args.health_timeout, faults=_faults(args, site),
                         signing_key=key, setup_signing=args.setup_signing)
    except DroneError as err:
        print(f"ommatidia: {err}", file=sys.stderr)
        return 1


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate import MeshEvaluator
    site = _mesh_site(args)
    evaluator = MeshEvaluator(site, _settings(args, "evaluator", site),
                              None if args.quiet else Progress(f"{site.name} mesh"),
                              "static" if args.static_baseline else args.policy)
    rec = evaluator.run(idle_timeout_s=args.idle_timeout)
    return emit(rec, args, f"{site.name} mesh seed {rec.seed}")


def cmd_record(args: argparse.Namespace) -> int:
    from .recording import LogHeader, record
    site = _mesh_site(args)
    header = LogHeader(site.name, args.scene, args.policy, args.static_baseline)
    rec = record(site, header, _settings(args, "recorder", site), args.out)
    print(f"log: {args.out}")
    return emit(rec, args, f"{site.name} recorded")


def cmd_replay_log(args: argparse.Namespace) -> int:
    from .recording import replay_log
    from .view import MeshView
    opened = []

    def view(site):
        opened.append(open_network_view(args, f"{site.name}-{Path(args.log).stem}", site))
        return MeshView(site, opened[0])
    try:
        rec = replay_log(args.log, load_site(args.site) if args.site else None,
                         view if args.view is not None else None)
    finally:
        for shown in opened:
            shown.close()
    return emit(rec, args, f"{rec.site.name} replayed from {args.log}")


def cmd_status(args: argparse.Namespace) -> int:
    from .status import print_status
    return print_status(_settings(args, "status"), args.site, args.timeout)


def cmd_up(args: argparse.Namespace) -> int:
    from .up import Perception, up
    site = load_site(args.scene)
    _check_drones(site, args.drones)
    if args.static_baseline:
        if args.drones:
            raise SiteError("--static-baseline flies no drones: leave out --drones")
        site = site.static_baseline()
    if args.drones and args.policy != "hover":
        # a bad policy or weights file is an error now, not in a drone agent mid-run
        ViewpointChooser(site, site.drones[0].id, [site.drones[0].id], args.policy,
                         args.weights)
    perception = Perception(args.policy, args.weights, args.freeze_beliefs,
                            args.static_baseline)
    return up(site, args.scene, args.seed, args.frames, args.json, args.out,
              args.deadline_ms, args.port, args.drones, perception, _faults(args, site),
              args.record, args.restart, args.tls, args.logs, args.realtime, args.devices,
              args.netem, args.cut or [])


def cmd_bench(args: argparse.Namespace) -> int:
    if args.policy:
        from drone_agent.policy import DEFAULT_WEIGHTS, load_policy, policy_inference_ms
        shipped = load_policy(DEFAULT_WEIGHTS)
        ms = {b: policy_inference_ms(policy=shipped, backend=b) for b in ("numpy", "torch")}
        print(f"viewpoint policy, one decision (encode + network + viewpoint), one CPU "
              f"thread, 15 persons and 2 drones: median {ms['numpy']:.3f} ms with the numpy "
              f"actor a drone runs, {ms['torch']:.3f} ms with torch in the same run "
              f"(paper: 5 ms)")
        return 0
    if args.restarts:
        from .benchmark import restart_report
        print(restart_report(args.scene, args.seed, args.frames), flush=True)
        return 0
    if args.faults:
        from .benchmark import fault_sweep
        print(fault_sweep(args.scene, args.frames, seed=args.seed), flush=True)
        return 0
    if args.fuzz:
        from .fuzz import fuzz_report
        print(fuzz_report(args.fuzz, Progress("fuzzing", "cases")), flush=True)
        return 0
    if args.realtime:
        from .realtime import realtime_report
        print(realtime_report(args.scene, args.seeds, args.frames, args.jobs,
                              Progress(f"real time, {args.scene}", "runs")), flush=True)
        return 0
    if args.mpc:
        from drone_agent.bench_mpc import main as mpc_benchmark
        mpc_benchmark(["--seeds", "3"])
        return 0
    from .benchmark import mesh_report, report
    print(mesh_report(args.frames or 200) if args.mesh else report(args.scene, args.frames,
                                                                    args.seed))
    return 0


def cmd_train_policy(args: argparse.Namespace) -> int:
    """The learned policy's recipe: DAgger cloning of greedy into ``<stem>.bc.pt``
    (drone_agent.imitation; skipped when that file exists, unless --fresh), then PPO from
    it (drone_agent.ppo, resumable).  One torch thread: the networks' matrices are small
    (more threads only contend on a 2-core machine) and the run is then repeatable."""
    import torch

    from drone_agent.imitation import ImitationConfig, clone
    from drone_agent.ppo import fine_tune_config, output_paths, train
    torch.set_num_threads(1)
    out = Path(args.out)
    cloned = out.with_name(out.stem + ".bc.pt")
    last: list = []

    def progress(log) -> None:
        last[:] = [log]
        bar(min(log.step, args.steps), args.steps)

    try:
        imitation = ImitationConfig(rounds=args.bc_rounds)
        if args.fresh or not cloned.exists():
            bar = Progress("train-policy: cloning greedy", unit="rounds")
            clone(cloned, lambda row: bar(row.round, args.bc_rounds), seed=args.seed,
                  config=imitation)
        else:
            print(f"cloning done before: starting from {cloned} (--fresh to redo it)",
                  file=sys.stderr)
        bar = Progress("train-policy: PPO", unit="steps")
        train(args.steps, out, progress, resume=not args.fresh, seed=args.seed,
              config=fine_tune_config(imitation.env), init=cloned)
    except KeyboardInterrupt:
        # the checkpoint of the last finished iteration is on disk: run again to resume
        checkpoint = output_paths(out)[2]
        print(f"\ninterrupted; the same command resumes from {checkpoint} (the cloning "
              f"phase, minutes, is redone unless {cloned} was written)", file=sys.stderr)
        return 130
    if last:
        log = last[0]
        print(f"{log.step} PPO steps; last iteration: mean return {log.mean_return:.1f}, "
              f"classified {100 * log.classified_fraction:.0f} %", file=sys.stderr)
    print(f"weights in {out}; curves and logs beside it: {cloned.stem}.csv/.png (cloning), "
          f"{out.stem}.csv/.png (PPO)")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from .mesh import Stop
    from .view import MeshView
    site = load_site(args.scene)
    if args.static_baseline:
        site = site.static_baseline()  # its ring of cameras, all static
    view = open_network_view(args, f"{site.name}-mesh", site)
    try:
        frames = MeshView(site, view).run(Stop(), _settings(args, "view", site),
                                          until_end=args.until_end)
    finally:
        view.close()
    print(f"view: showed {frames} frames of {site.name}", file=sys.stderr)
    return 0


def cmd_video(args: argparse.Namespace) -> int:
    from .video import metrics_table, open_video_run, run_video
    run = open_video_run(args)  # every file checked before the first frame
    label = f"video {Path(args.video).name}"
    total = args.frames or run.video.source.frame_count
    view = open_network_view(args, f"video-{Path(args.video).stem}",
                             frame_rate_hz=run.video.source.fps)
    try:
        rec = run_video(run.video, run.tracker, run.truth, args.frames, run.writer,
                        None if args.quiet or not total else Progress(label),
                        watch=view.show if view is not None else None)
    finally:
        _close_view(view)
    show_and_save(rec, metrics_table(rec), args.json)
    if args.output:
        print(f"annotated video: {args.output}")
    return 130 if rec.interrupted else 0


def cmd_report(args: argparse.Namespace) -> int:
    from .report import SEQUENCES, main_report, read_results, tables
    if args.tables_from:
        print(tables(read_results(args.tables_from.split(","))))
        return 0
    scenes = args.scenes.split(",") if args.scenes else SEQUENCES
    for scene in scenes:
        load_site(scene)  # fail early, before hours of work, on a bad name
    policies = args.policy.split(",")
    bad = [p for p in policies if p not in POLICIES]
    if bad:  # the learned policy runs the shipped weights
        raise PolicyError(f"--policy: {', '.join(bad)} is not a policy "
                          f"(choose from {', '.join(POLICIES)})")
    modes = args.modes.split(",")
    if bad := [m for m in modes if m not in MODES]:
        raise ReportError(f"--modes: {', '.join(bad)} is not a mode "
                          f"(choose from {', '.join(MODES)})")
    text, ok = main_report(args.seeds, args.jobs, args.json, scenes, args.drones, policies,
                           args.static_baseline, modes)
    print(text)
    return 0 if ok else 1


def cmd_replay(args: argparse.Namespace) -> int:
    from .replay import Grid, read_wildtrack, replay
    grid = Grid(args.grid_origin, args.cell, args.grid_width, args.unit, args.grid_height)
    dataset = read_wildtrack(args.dataset, grid)
    view = open_network_view(args, f"replay-{Path(args.dataset).name}", frame_rate_hz=args.fps)
    try:
        rec = replay(dataset, grid, args.seed, args.fps,
                     progress=None if args.quiet else Progress(
                         f"replay {Path(args.dataset).name}"),
                     detector=args.detector, watch=view.show if view is not None else None)
    finally:
        _close_view(view)
    print(f"{rec.dataset}  format={args.format}  detector={rec.detector}  seed={rec.seed}  "
          f"frames={rec.frames}  "
          f"{rec.frame_rate_hz:g} fps  cameras={len(rec.graph)}")
    print("\n".join(score_lines(rec.metrics)))
    print(f"foot points of lone annotated boxes: median {rec.foot_point_error_m:.3f} m from "
          f"their annotated positions; graph: " + ", ".join(
              f"{c}-{n}" for c, ns in rec.graph.items() for n in ns if c < n) or "no edges")
    if args.json:
        Path(args.json).write_text(json.dumps(rec.summary(), indent=2))
        print(f"metrics: {args.json}")
    return 0


def _pair(flag: str):
    """An argparse type: two comma-separated numbers X,Y."""
    def parse(text: str) -> tuple[float, float]:
        try:
            x, y = (float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected X,Y (two numbers), got {text!r}") from None
        return x, y
    parse.__name__ = flag
    return parse


def _cut(text: str) -> tuple[str, float, float]:
    """An argparse type: ``DEVICE@START+SECONDS``."""
    try:
        device, times = text.split("@")
        start, seconds = (float(v) for v in times.split("+"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DEVICE@START+SECONDS, got {text!r}") from None
    if not (device and start >= 0 and seconds > 0):
        raise argparse.ArgumentTypeError(f"expected DEVICE@START+SECONDS with START >= 0 and "
                                         f"SECONDS > 0, got {text!r}")
    return device, start, seconds


def _seed_list(text: str) -> tuple[int, ...]:
    """Seeds as ``A-B`` (inclusive), ``A,B,C`` or a count ``N`` (seeds 0 to N-1)."""
    try:
        if "-" in text:
            first, last = (int(v) for v in text.split("-"))
            seeds = tuple(range(first, last + 1))
        elif "," in text:
            seeds = tuple(int(v) for v in text.split(","))
        else:
            seeds = tuple(range(int(text)))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected seeds as A-B, A,B,C or a count N, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected at least one seed, none negative, "
                                         f"got {text!r}")
    return seeds


def _trail_seconds(text: str) -> float:
    """--trail-s: positive seconds, or 'all' (every frame: infinity)."""
    if text.strip().lower() == "all":
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds or 'all', "
                                         f"got {text!r}") from None
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds or 'all', "
                                         f"got {text!r}")
    return value


def _float_where(accept, what: str):
    """An argparse type: a finite number for which ``accept`` holds."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (math.isfinite(value) and accept(value)):
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value
    return parse


_positive_float = _float_where(lambda v: v > 0, "a positive number")
_non_negative_float = _float_where(lambda v: v >= 0, "a number >= 0")


def _start_time(text: str) -> float:
    """--start-at: seconds since the Unix epoch, or "now"."""
    return time.time() if text == "now" else _float_where(
        lambda v: v > 0, "seconds since the Unix epoch or 'now'")(text)


class _HelpWithDefaults(argparse.HelpFormatter):
    """Help that says each option's default, where its text does not already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (not action.option_strings or "default" in text or action.default is None
                or action.default is False or action.default == argparse.SUPPRESS):
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """The command line's parser (subcommands inherit it): defaults in --help, and a
    bad flag as one line that says what is wrong and where the help is, not the whole
    usage."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpWithDefaults)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="ommatidia",
        description="Hybrid camera networks: distributed multi-target tracking.")
    sub = parser.add_subparsers(dest="command")
    def policy_flags(p: argparse.ArgumentParser) -> None:
        p.add_argument("--policy", choices=POLICIES, default=DEFAULT_POLICY,
                       help="where the drones fly: hover over the scene centre, the greedy "
                            "baseline or the learned policy (default: the shipped weights, "
                            "or --weights)")
        p.add_argument("--weights", metavar="PATH", default=None,
                       help="the learned policy's weights (from `ommatidia train-policy`)")
        freeze_flag(p)

    def freeze_flag(p: argparse.ArgumentParser) -> None:
        p.add_argument("--freeze-beliefs", action="store_true",
                       help="stop fusing a camera's observations of a person once its belief "
                            "passes 0.95 (default: keep updating, eq. 10)")

    def view_flag(p: argparse.ArgumentParser, default: str | None = None) -> None:
        p.add_argument("--view", nargs="?", const="", default=default, metavar="FILE.rrd|URL",
                       help="show the run live in 3-D (Rerun): alone, spawn the viewer; "
                            "FILE.rrd, save it for `rerun FILE.rrd`; rerun+http://..., a "
                            "viewer running elsewhere (needs ommatidia[view])")

    def baseline_flag(p: argparse.ArgumentParser) -> None:
        p.add_argument("--static-baseline", action="store_true",
                       help="the paper's static baseline (SC): the site's cameras and its "
                            "baseline cameras in a ring, all classifying, no drones")

    def video_camera_flags(p: argparse.ArgumentParser, required: bool) -> None:
        """What a real camera needs: its calibration, detector and features."""
        p.add_argument("--calibration", required=required, metavar="FILE",
                       help="the camera's calibration, to put the detections on the ground "
                            "plane: a Tsai XML file (PETS 2009's View_001.xml) or "
                            "INTRINSIC,EXTRINSIC OpenCV files (metres)")
        p.add_argument("--detector", metavar="MODEL",
                       help="person detector: an SSD ONNX model (as the shared "
                            "ssdlite_mobilenet_v2_coco.onnx)")
        p.add_argument("--score-threshold", type=float, default=None, metavar="S",
                       help="least detection score kept (default: the detector's, 0.2)")
        p.add_argument("--tiles", type=_tiles, default=(2, 1), metavar="CxR",
                       help="an ONNX detector runs on C x R overlapping tiles of the frame, "
                            "where small people are better found (default 2x1)")
        p.add_argument("--reid", metavar="MODEL", default=None,
                       help="an ONNX re-identification model for the appearance features "
                            "(default: HSV colour histograms)")
        p.add_argument("--fps", type=float, default=None, metavar="F",
                       help="frame rate of an image folder (default 10) or to override the "
                            "video's")

    run = sub.add_parser("run", help="run the whole pipeline in one process and score it")
    run.add_argument("scene", nargs="?", default=DEFAULT_SCENE,
                     help=f"built-in scene name or site file (default {DEFAULT_SCENE})")
    run.add_argument("--mode", choices=MODES, default="collaborative",
                     help="collaborative: each camera fuses its graph neighbours' messages "
                          "(the paper's network); single-view: no communication; "
                          "centralized: one filter fed by every camera, the upper bound")
    run.add_argument("--seed", type=int, default=0,
                     help="the world's seed (walkers, sensor noise): a run repeats")
    run.add_argument("--frames", type=_positive, default=None,
                     help="number of frames (default: the site's)")
    run.add_argument("--json", metavar="PATH", help="write the metrics as JSON")
    run.add_argument("--out", metavar="DIR",
                     help="write MOTChallenge boxes per camera and ground-plane CSVs")
    run.add_argument("--plot", metavar="PATH", default=None,
                     help="bird's-eye PNG path (default: in --out or the current folder;"
                          " 'none' to skip)")
    run.add_argument("--trail-s", type=_trail_seconds, default=DEFAULT_TRAIL_S,
                     metavar="S|all",
                     help="seconds of trail the bird's-eye PNG draws, up to the last frame "
                          f"(default {DEFAULT_TRAIL_S:g}), or 'all' for every frame")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--drones", type=_non_negative, default=0, metavar="N",
                     help="fly the site's first N drones (in-process) as mobile cameras "
                          "that classify the people's logos")
    policy_flags(run)
    baseline_flag(run)
    run.add_argument("--realtime", action="store_true",
                     help="cameras capture at their own rates and phases ([[cameras]] "
                          "rate_hz, phase_ms), with their own clocks (clock_offset_ms, "
                          "clock_drift_ppm), over links that delay messages (docs/time.md)")
    run.add_argument("--delay-ms", type=_non_negative_float, default=None, metavar="MS",
                     help="with --realtime: link delay (default: the site's [mesh] delay_ms)")
    run.add_argument("--jitter-ms", type=_non_negative_float, default=None, metavar="MS",
                     help="with --realtime: std of the delay (default: [mesh] jitter_ms)")
    view_flag(run)
    run.set_defaults(func=cmd_run)

    def fault_flags(p: argparse.ArgumentParser) -> None:
        p.add_argument("--loss", type=float, default=0.0, metavar="P",
                       help="tests and benchmarks: drop each message to the neighbours "
                            "with probability P")
        p.add_argument("--delay-ms", type=float, default=None, metavar="MS",
                       help="tests and benchmarks: deliver messages to the neighbours MS late "
                            "(default: the site's [mesh] delay_ms, 0)")
        p.add_argument("--jitter-ms", type=float, default=None, metavar="MS",
                       help="tests and benchmarks: ... give or take a normal jitter of std MS "
                            "(messages may then overtake each other; default [mesh] jitter_ms)")

    def mesh_flags(p: argparse.ArgumentParser) -> None:
        p.add_argument("--connect", metavar="ENDPOINTS",
                       help="Zenoh endpoints, comma-separated (env OMMATIDIA_CONNECT; "
                            "default tcp/127.0.0.1:7447)")
        p.add_argument("--mesh-mode", choices=("client", "peer"),
                       help="client of a router or peer (env OMMATIDIA_MODE)")
        p.add_argument("--listen", metavar="ENDPOINTS",
                       help="endpoints a peer listens on (env OMMATIDIA_LISTEN)")
        p.add_argument("--tls", metavar="DIR",
                       help="join over mutual TLS with the certificates in DIR (`ommatidia "
                            "certs`; env OMMATIDIA_TLS)")

    router = sub.add_parser("router", help="a Zenoh router for the mesh")
    router.add_argument("--listen", default="tcp/127.0.0.1:7447")
    router.add_argument("--config", metavar="FILE", help="router configuration (JSON)")
    router.add_argument("--tls", metavar="DIR",
                        help="take only clients with a certificate of the site CA in DIR "
                             "(listen on tls/...), and enforce --site's access control")
    router.add_argument("--site", metavar="SCENE",
                        help="with --tls: each agent publishes only on its own keys and "
                             "receives only its possible neighbours'")
    router.set_defaults(func=cmd_router)

    certs = sub.add_parser("certs", help="a site CA and a certificate per agent (mutual TLS)")
    certs.add_argument("scene")
    certs.add_argument("--out", required=True, metavar="DIR")
    certs.add_argument("--days", type=_positive, default=365,
                       help="agent certificates' validity (the CA's: ten times that)")
    certs.add_argument("--router-name", action="append", metavar="HOST",
                       help="a host name or address clients reach the router by (repeat; "
                            "default localhost, 127.0.0.1 and router)")
    certs.add_argument("--no-ca-key", action="store_true",
                       help="delete ca.key after signing (no more certificates from it)")
    certs.set_defaults(func=cmd_certs)

    sim = sub.add_parser("sim", help="the simulator as a process on the mesh")
    sim.add_argument("scene")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--frames", type=_positive, default=None)
    sim.add_argument("--wait-agents", type=float, default=60.0, metavar="S",
                     help="seconds to wait for every agent before starting")
    sim.add_argument("--wait-for", metavar="ID[,ID...]",
                     help="also wait for these agents (e.g. the drones) before the first "
                          "frame")
    sim.add_argument("--step-timeout", type=float, default=5.0, metavar="S",
                     help="frame-synchronous: seconds to wait for every camera per frame")
    sim.add_argument("--realtime", action="store_true",
                     help="run on the clock without waiting for anyone: the pedestrians at "
                          "the site's frame rate, each camera at its own rate and phase, "
                          "stamped by its own clock (docs/time.md)")
    sim.add_argument("--mavlink-base-port", type=int, default=None, metavar="P",
                     help="drones' MAVLink ports: ArduPilot style drone i on TCP P + 10 i "
                          "(default 5760; 0 = free ports, printed), PX4 style drone i sends "
                          "to UDP P + i (default 14540)")
    sim.add_argument("--mavlink-host", default="127.0.0.1", metavar="ADDR",
                     help="address the drones' endpoints bind (default 127.0.0.1; 0.0.0.0 "
                          "serves drone agents on other hosts or containers)")
    sim.add_argument("--autopilot", choices=("ardupilot", "px4"), default=None,
                     help="MAVLink conventions of the drones' endpoints (default: the "
                          "site's [flight] autopilot)")
    sim.add_argument("--no-drones", action="store_true",
                     help="static cameras only: serve no autopilots")
    sim.add_argument("--mavlink-signing", metavar="DIR",
                     help="the autopilots take only MAVLink messages signed with their "
                          "drone's key, DIR/<id>.signing.key (`ommatidia certs`)")
    baseline_flag(sim)
    mesh_flags(sim)
    sim.set_defaults(func=cmd_sim)

    camera = sub.add_parser("camera", help="one camera agent on the mesh")
    camera.add_argument("scene")
    camera.add_argument("--id", required=True, help="camera id in the site")
    camera.add_argument("--deadline-ms", type=float, default=100.0,
                        help="frame-synchronous: longest wait for neighbours' messages")
    camera.add_argument("--realtime", action="store_true",
                        help="fuse the latest neighbour data instead of waiting per frame")
    camera.add_argument("--max-age-ms", type=float, default=None,
                        help="real time: oldest neighbour message still fused, by its capture "
                             "time (default: the tracker's retention_s, 1 s)")
    camera.add_argument("--start-at", type=_start_time, default=None, metavar="T|now",
                        help="with --video FILE: play it as a live camera whose first frame "
                             "is at T, seconds since the Unix epoch on the wall clock, or now, "
                             "so that its stamps are in the mesh's time base (docs/time.md; "
                             "default: the file's own times, k / fps, as fast as it is "
                             "processed); a stream is always stamped as it is read")
    camera.add_argument("--video", metavar="SOURCE",
                        help="track a real camera's frames (video file, image folder, "
                             "rtsp:// or http:// stream; with --calibration, in real time) "
                             "instead of the simulator's sensor frames")
    camera.add_argument("--frames", type=_positive, default=None, metavar="N",
                        help="with --video: stop after N frames")
    video_camera_flags(camera, required=False)
    baseline_flag(camera)
    freeze_flag(camera)
    fault_flags(camera)
    mesh_flags(camera)
    camera.set_defaults(func=cmd_camera)

    drone = sub.add_parser("drone", help="one drone: flies over MAVLink, tracks on the mesh")
    drone.add_argument("scene")
    drone.add_argument("--id", required=True, help="drone id in the site")
    drone.add_argument("--mavlink", required=True, metavar="URL",
                       help="pymavlink connection string, e.g. tcp:127.0.0.1:5760 "
                            "(ArduPilot SITL) or udpin:0.0.0.0:14540 (PX4 SITL)")
    drone.add_argument("--goto", metavar="X,Y,Z,YAW",
                       help="fly to this viewpoint (site frame, m; Z above ground; YAW "
                            "degrees) without the mesh, exit 0 once within 0.5 m / 5 deg")
    drone.add_argument("--on-exit", choices=("land", "hold"), default="land")
    drone.add_argument("--viewpoints", choices=("own", "mesh"), default="own",
                       help="own: chosen on board by --policy (default); mesh: follow the "
                            "viewpoints published for this drone (hold without them)")
    policy_flags(drone)
    drone.add_argument("--deadline-ms", type=float, default=100.0,
                       help="frame-synchronous wait for neighbours' messages")
    drone.add_argument("--health-timeout", type=float, default=120.0, metavar="S",
                       help="how long to wait for a healthy vehicle")
    drone.add_argument("--mavlink-key", metavar="FILE",
                       help="sign every MAVLink message with this drone's key and take only "
                            "signed ones (MAVLink 2 signing; DIR/<id>.signing.key of "
                            "`ommatidia certs`)")
    drone.add_argument("--setup-signing", action="store_true",
                       help="with --mavlink-key: first give the vehicle the key "
                            "(SETUP_SIGNING, over a trusted link such as USB)")
    fault_flags(drone)
    mesh_flags(drone)
    drone.set_defaults(func=cmd_drone)

    evaluate = sub.add_parser("evaluate", help="the evaluator service on the mesh")
    evaluate.add_argument("scene")
    evaluate.add_argument("--json", metavar="PATH")
    evaluate.add_argument("--out", metavar="DIR")
    evaluate.add_argument("--plot", metavar="PATH", default="none")
    evaluate.add_argument("--idle-timeout", type=float, default=120.0, metavar="S",
                          help="score what arrived if nothing new comes for this long")
    evaluate.add_argument("--quiet", action="store_true")
    evaluate.add_argument("--policy", choices=POLICIES, default=DEFAULT_POLICY,
                          help="what the drones fly, for the JSON's classification label")
    baseline_flag(evaluate)
    mesh_flags(evaluate)
    evaluate.set_defaults(func=cmd_evaluate)

    view = sub.add_parser("view", help="show a site's mesh live in 3-D (Rerun): a running "
                          "`up` or a deployment")
    view.add_argument("scene", help="built-in scene name or site file")
    view_flag(view, default="")  # showing is what this command is for
    view.add_argument("--until-end", action="store_true",
                      help="stop at the sequence's end message (default: until Ctrl-C)")
    baseline_flag(view)
    mesh_flags(view)
    view.set_defaults(func=cmd_view, plot="none")

    rec = sub.add_parser("record", help="store every agent's output on the mesh to an MCAP "
                         "file")
    rec.add_argument("scene")
    rec.add_argument("--out", required=True, metavar="FILE.mcap",
                     help="the recording to create (MCAP; never overwritten)")
    rec.add_argument("--json", metavar="PATH", help="also write the metrics as JSON")
    rec.add_argument("--policy", choices=POLICIES, default=DEFAULT_POLICY,
                     help="what the drones fly, for the classification label")
    baseline_flag(rec)
    mesh_flags(rec)
    rec.set_defaults(func=cmd_record, plot="none")

    replay_log = sub.add_parser("replay-log", help="the metrics of a recorded log, again")
    replay_log.add_argument("log")
    replay_log.add_argument("--site", metavar="SCENE",
                            help="score on this site (default: the one the log names)")
    replay_log.add_argument("--json", metavar="PATH")
    replay_log.add_argument("--out", metavar="DIR")
    view_flag(replay_log)
    replay_log.set_defaults(func=cmd_replay_log, plot="none")

    status = sub.add_parser("status", help="list live agents and what they are doing")
    status.add_argument("--site", help="only this site's agents")
    status.add_argument("--timeout", type=float, default=2.0)
    mesh_flags(status)
    status.set_defaults(func=cmd_status)

    upp = sub.add_parser("up", help="router, sim, agents and evaluator as processes")
    upp.add_argument("scene", nargs="?", default=DEFAULT_SCENE)
    upp.add_argument("--seed", type=int, default=0)
    upp.add_argument("--frames", type=_positive, default=None)
    upp.add_argument("--json", metavar="PATH")
    upp.add_argument("--out", metavar="DIR")
    upp.add_argument("--port", type=int, default=None, help="router port (default: a free one)")
    upp.add_argument("--drones", type=_non_negative, default=0, metavar="N",
                     help="also fly the site's first N drones: the sim serves their "
                          "autopilots over MAVLink, a drone agent each flies and tracks")
    upp.add_argument("--deadline-ms", type=float, default=3000.0,
                     help="cameras' wait for neighbours per frame; longer than an agent's "
                          "default so that a simulation over processes is exactly "
                          "reproducible even on a loaded machine")
    policy_flags(upp)
    baseline_flag(upp)
    fault_flags(upp)
    upp.add_argument("--record", metavar="FILE",
                     help="also run the recorder: every agent's output to this MCAP file")
    upp.add_argument("--restart", action="store_true",
                     help="start a dead agent or router again (at most 5 times each) "
                          "instead of stopping everything")
    upp.add_argument("--tls", nargs="?", const="", metavar="DIR",
                     help="run the mesh over mutual TLS with access control, with the "
                          "certificates in DIR (default: new ones in a temporary folder)")
    upp.add_argument("--logs", metavar="DIR",
                     help="keep each process's output in DIR/<name>.log (default: a "
                          "temporary folder; a process that dies has its last lines printed)")
    upp.add_argument("--realtime", action="store_true",
                     help="real time: the simulator runs on the clock, each camera at its "
                          "own rate and phase ([[cameras]] rate_hz, phase_ms) and stamped by "
                          "its own clock (clock_offset_ms, clock_drift_ppm), the cameras "
                          "fuse what has arrived at each frame, the evaluator scores by "
                          "stamps (docs/time.md); static cameras only")
    upp.add_argument("--devices", choices=("host", "netns"), default="host",
                     help="host: every process on this host's loopback (default); netns: "
                          "each device in a Linux network namespace of its own, on a "
                          "bridge, with a router of its own (root)")
    upp.add_argument("--netem", metavar="QDISC",
                     help="with --devices netns: the tc discipline on every device's link, "
                          "e.g. 'netem delay 50ms 10ms loss 1%%'")
    upp.add_argument("--cut", type=_cut, action="append", metavar="DEVICE@START+SECONDS",
                     help="tests and benchmarks, with --devices netns: take DEVICE off the "
                          "network START s after the simulator starts, for SECONDS "
                          "(repeatable)")
    upp.set_defaults(func=cmd_up)

    bench = sub.add_parser("bench", help="per-module times next to the paper's, message sizes")
    bench.add_argument("scene", nargs="?", default=DEFAULT_SCENE)
    bench.add_argument("--frames", type=_positive, default=None)
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--mpc", action="store_true",
                       help="the drones' MPC in closed loop: solve times per solver")
    bench.add_argument("--mesh", action="store_true",
                       help="latency over the mesh for 3 and 12 camera processes instead")
    bench.add_argument("--policy", action="store_true",
                       help="the viewpoint policy's inference time per decision")
    bench.add_argument("--restarts", action="store_true",
                       help="metrics with no fault, cam2 killed at frame 150 and back at "
                            "200, the router killed and restarted at 150")
    bench.add_argument("--faults", action="store_true",
                       help="MOTA / IDF1 over the mesh with 0-50 %% of the messages between "
                            "agents lost, or 100-300 ms late")
    bench.add_argument("--realtime", action="store_true",
                       help="ground and image MOTA / IDF1 frame-synchronous vs real time: "
                            "link delays 0-200 ms with 20 ms jitter, clock offsets, 4 and "
                            "10 Hz cameras in one network, and without time alignment")
    bench.add_argument("--seeds", type=_seed_list, default=(1, 2, 3, 4, 5), metavar="SEEDS",
                       help="with --realtime: A-B, A,B,C or a count N (default 1-5)")
    bench.add_argument("--jobs", type=_positive, default=2,
                       help="with --realtime: runs in parallel")
    bench.add_argument("--fuzz", type=_positive, nargs="?", const=100_000, default=None,
                       metavar="CASES", help="hostile messages against every wire decoder "
                                             "(default 100000; needs the test extras)")
    bench.set_defaults(func=cmd_bench)

    tp = sub.add_parser("train-policy", help="train the viewpoint policy: clone greedy, "
                        "then PPO (resumable); the defaults give the shipped weights")
    tp.add_argument("--bc-rounds", type=_positive, default=BC_ROUNDS, metavar="N",
                    help="DAgger rounds cloning the greedy baseline (the warm start)")
    tp.add_argument("--steps", type=_non_negative, default=PPO_STEPS,
                    help="PPO environment steps after cloning, a resumed run's included "
                         "(0: ship the clone)")
    tp.add_argument("--out", default="policy.pt", metavar="PATH",
                    help="weights (a state_dict); the clone (.bc.pt, with its .bc.csv and "
                         ".bc.png), PPO's checkpoint (.ckpt.pt), log (.csv) and learning "
                         "curve (.png) go beside it")
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--fresh", action="store_true",
                    help="redo the cloning and ignore an existing PPO checkpoint")
    tp.set_defaults(func=cmd_train_policy)

    video = sub.add_parser("video", help="track people in a real camera's video (file, "
                           "image folder or RTSP/HTTP stream) and score it")
    video.add_argument("video", help="video file, folder of images, or rtsp:// / http:// URL")
    video_camera_flags(video, required=True)
    video.add_argument("--gt", metavar="FILE",
                       help="ground truth to score against: CAVIAR/CVML XML (PETS 2009) "
                            "or MOTChallenge txt")
    video.add_argument("--frames", type=_positive, default=None, metavar="N",
                       help="process at most N frames")
    video.add_argument("--json", metavar="PATH", help="write the metrics as JSON")
    video.add_argument("--output", metavar="MP4", help="write the frames with the tracks "
                       "drawn (box and id) as an MP4 video")
    video.add_argument("--quiet", action="store_true", help="no progress bar")
    view_flag(video)
    video.set_defaults(func=cmd_video)
    rp = sub.add_parser("replay", help="track a calibrated multi-camera dataset (WILDTRACK, "
                        "MultiviewX) from its annotated boxes and score it")
    rp.add_argument("dataset", help="the dataset folder (annotations_positions/, calibrations/)")
    rp.add_argument("--format", choices=("wildtrack",), default="wildtrack",
                    help="the dataset layout (WILDTRACK's, which MultiviewX shares)")
    rp.add_argument("--grid-origin", type=_pair("--grid-origin"), default=(0.0, 0.0),
                    metavar="X,Y", help="world position of grid cell 0 (default 0,0 as "
                                        "MultiviewX; WILDTRACK: -300,-900)")
    rp.add_argument("--cell", type=_positive_float, default=0.025, metavar="SIZE",
                    help="grid cell size in world units (default 0.025; WILDTRACK: 2.5)")
    rp.add_argument("--grid-width", type=_positive, default=1000, metavar="N",
                    help="cells per grid row (default 1000; WILDTRACK: 480)")
    rp.add_argument("--grid-height", type=_positive, default=None, metavar="N",
                    help="grid rows, the scored area (default: up to the farthest annotated "
                         "row; MultiviewX 640, WILDTRACK 1440)")
    rp.add_argument("--unit", choices=("m", "cm"), default="m",
                    help="world unit of the grid and the extrinsics (default m; WILDTRACK: cm)")
    rp.add_argument("--fps", type=_positive_float, default=2.0, metavar="HZ",
                    help="annotated frames per second (default 2, as both datasets)")
    rp.add_argument("--detector", choices=("sensor", "annotations"), default="sensor",
                    help="sensor: the annotated boxes through the sensor model (misses, "
                         "noise, false positives; default); annotations: the annotated "
                         "boxes as a perfect detector")
    rp.add_argument("--seed", type=int, default=0, help="the sensor model's noise")
    rp.add_argument("--json", metavar="PATH", help="write the metrics as JSON")
    rp.add_argument("--quiet", action="store_true", help="no progress bar")
    view_flag(rp)
    rp.set_defaults(func=cmd_replay)

    rep = sub.add_parser("report", help="all sequences x modes x seeds, mean, as a table")
    rep.add_argument("--seeds", type=_seed_list, default=tuple(range(10)), metavar="SEEDS",
                     help="A-B, A,B,C or a count N (seeds 0..N-1); default 0-9: 0-4 are "
                          "the development seeds, 5-9 held out")
    rep.add_argument("--jobs", type=_positive, default=2)
    rep.add_argument("--scenes", help="comma-separated scene names (default: the six)")
    rep.add_argument("--modes", default=",".join(MODES), metavar="M[,M...]",
                     help=f"the tracking modes to run (default: {','.join(MODES)})")
    rep.add_argument("--json", metavar="PATH", help="write every run's metrics as JSON")
    rep.add_argument("--tables-from", metavar="PATH[,PATH...]",
                     help="run nothing: print the tables of the runs saved by earlier "
                          "--json reports (several files are pooled)")
    rep.add_argument("--drones", type=_integer_at_least(0), default=0, metavar="N",
                     help="also run collaborative with N drones flying, on the scenes "
                          "that have them")
    rep.add_argument("--policy", default=DEFAULT_POLICY, metavar="P[,P...]",
                     help="the drones' viewpoint rule(s) for the drone rows: hover, greedy "
                          "(default greedy; one row per rule)")
    rep.add_argument("--static-baseline", action="store_true",
                     help="also run the static baseline (SC) on the scenes that define one")
    rep.set_defaults(func=cmd_report)
    return parser


def _integer_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum``, with a message naming both."""
    what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value
    return parse


def _tiles(text: str) -> tuple[int, int]:
    """An argparse type: ``CxR``, columns and rows of detector tiles, each at least 1."""
    try:
        columns, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected columns x rows such as 2x1, "
                                         f"got {text!r}") from None
    if columns < 1 or rows < 1:
        raise argparse.ArgumentTypeError(f"expected at least one tile each way, got {text!r}")
    return columns, rows


_positive = _integer_at_least(1)
_non_negative = _integer_at_least(0)


#: Options whose values may start with "-" but are no plain number (argparse would take
#: "--grid-origin -300,-900" for two options).
_DASHED_VALUES = ("--grid-origin",)


def _attach_dashed_values(argv: list[str]) -> list[str]:
    """``FLAG VALUE`` as ``FLAG=VALUE`` for the options of ``_DASHED_VALUES``."""
    out: list[str] = []
    it = iter(argv)
    for arg in it:
        if arg in _DASHED_VALUES:
            value = next(it, None)
            out.append(arg if value is None else f"{arg}={value}")
        else:
            out.append(arg)
    return out


def _missing_output_folder(args: argparse.Namespace) -> str | None:
    """An output file (--json, --plot, --output) whose folder does not exist, said
    before the run rather than made silently or found missing after it."""
    for flag in ("json", "plot", "output"):
        value = getattr(args, flag, None)
        if value and value != "none" and not Path(value).parent.is_dir():
            return (f"--{flag} {value}: no folder {Path(value).parent} (make it first, "
                    "or write elsewhere)")
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = _attach_dashed_values(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    missing = _missing_output_folder(args)
    if missing:
        print(f"ommatidia: {missing}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except SiteError as err:
        print(f"ommatidia: {err}", file=sys.stderr)
        return 2
    except MeshError as err:
        print(f"ommatidia: {err}", file=sys.stderr)
        return 1
    except (PolicyError, CalibrationError, ReplayError, VideoError, TrackFileError,
            ReportError, ViewError, LogError, DeviceError) as err:
        # VideoError, TrackFileError: a file of `ommatidia video` (video, model, ground
        # truth, output) that cannot be used; ReportError: a saved report that cannot
        # be read back; ViewError: a live view that cannot be opened; LogError: a
        # recording that cannot be written or read; DeviceError: a device network (`up --devices netns`) that cannot be made
        print(f"ommatidia: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ommatidia: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
