"""The live 3-D view (services/view.py): what it shows is what the run scored, read back
from its recording with Rerun's own reader, in process, from a recording and live from
a running mesh."""

import re
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

pytest.importorskip("rerun")
import rerun.chunk  # noqa: E402

from services.pipeline import run_scene  # noqa: E402
from services.view import ErrorWatch, FrameShot, NetworkView, id_colours, open_view  # noqa: E402
from sim_bridge.site import load_site  # noqa: E402


def chunks_of(path):
    """Every chunk of an .rrd file (one still being written reads up to its last whole
    message, and says so: a live view's file has its footer only once it is closed)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "RRD file has no footer")
        return rerun.chunk.RrdReader(path).stream().to_chunks()


def entities(path) -> set[str]:
    return {c.entity_path for c in chunks_of(path)}


def points_by_frame(path, entity: str) -> dict[int, np.ndarray]:
    """The (n, 3) positions an entity's Points3D had at every frame."""
    out = {}
    for chunk in chunks_of(path):
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch().to_pydict()
        for frame, positions in zip(batch["frame"], batch["Points3D:positions"]):
            out[frame] = np.array(positions, dtype=float).reshape(-1, 3)
    return out


def ommatidia(*args, **kw):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=300, **kw)


def test_a_run_saved_to_rrd_shows_what_was_scored(tmp_path):
    site = load_site("street-sparse")
    path = tmp_path / "run.rrd"
    view = NetworkView(open_view(str(path), "test"), site)
    rec = run_scene(site, frames=16, drones=1, watch=view.show)
    view.close()
    seen = entities(path)
    # cameras with their frusta and detections, the drone and its path, tracks, truth
    assert {"/world/cameras/cam1", "/world/cameras/cam1/image",
            "/world/cameras/cam1/image/detections", "/world/cameras/cam1/image/tracks",
            "/world/cameras/drone1", "/world/drones/drone1/path", "/world/tracks",
            "/world/tracks/trails", "/world/truth", "/world/errors/missed",
            "/world/site/walkable", "/world/site/graph",
            "/metrics/cam1/bytes_sent", "/metrics/network/running_mota"} <= seen
    # the tracks shown are the network's scored ground-plane tracks, frame by frame
    shown = points_by_frame(path, "/world/tracks")
    assert sorted(shown) == list(range(16))
    for k in (0, 7, 15):
        scored = np.array([r[2:] for r in rec.network_rows if r[0] == k]).reshape(-1, 2)
        assert np.allclose(np.sort(shown[k][:, :2], axis=0), np.sort(scored, axis=0))
    truth = points_by_frame(path, "/world/truth")
    assert len(truth[15]) == sum(r[0] == 15 for r in rec.truth_rows)


def test_the_cli_saves_a_view_and_says_where(tmp_path):
    path = tmp_path / "cli.rrd"
    done = ommatidia("run", "street-sparse", "--frames", "6", "--view", str(path), "--quiet",
                     "--plot", "none")
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"live view: {path}" in done.stderr
    assert "/world/tracks" in entities(path)


def test_views_that_cannot_open_say_why(tmp_path, monkeypatch):
    bad = ommatidia("run", "street-sparse", "--frames", "2", "--view", str(tmp_path / "v.txt"))
    assert bad.returncode == 2 and "give a FILE.rrd" in bad.stderr
    bad = ommatidia("run", "street-sparse", "--frames", "2", "--view", "/no/such/dir/v.rrd")
    assert bad.returncode == 2 and "no folder /no/such/dir" in bad.stderr
    headless = ommatidia("run", "street-sparse", "--frames", "2", "--view",
                         env={k: v for k, v in __import__("os").environ.items()
                              if k not in ("DISPLAY", "WAYLAND_DISPLAY")})
    assert headless.returncode == 2 and "no display" in headless.stderr
    assert "Traceback" not in headless.stderr
    monkeypatch.setitem(sys.modules, "rerun", None)  # an install without the [view] extra
    from services.view import ViewError
    with pytest.raises(ViewError, match=r"pip install 'ommatidia\[view\]'"):
        open_view(str(tmp_path / "x.rrd"), "x")


def test_error_watch_counts_misses_false_tracks_and_switches():
    watch = ErrorWatch(gate_m=1.0)
    people = np.array([1, 2])
    at = np.array([[0.0, 0.0], [5.0, 0.0]])
    missed, false, switched = watch.add(people, at, np.array([10, 20]), at + 0.1)
    assert not missed.any() and not false.any() and not switched.any()
    # the two tracks swap people: both identities switch
    missed, false, switched = watch.add(people, at, np.array([20, 10]), at)
    assert switched.all()
    # person 2 uncovered, a track on nobody: one miss, one false track
    missed, false, switched = watch.add(people, at, np.array([20, 30]),
                                        np.array([[0.2, 0.0], [9.0, 9.0]]))
    assert missed.tolist() == [False, True] and false.tolist() == [False, True]
    assert not switched.any()  # person 1 keeps id 20
    assert (watch.misses, watch.false, watch.switches, watch.people) == (1, 1, 2, 6)
    assert watch.mota() == pytest.approx(100 * (1 - 4 / 6))


def test_consensus_ids_keep_their_colour_and_neighbours_differ():
    ids = np.arange(1000, 1020)
    assert (id_colours(ids) == id_colours(ids.copy())).all()
    assert len({tuple(c) for c in id_colours(ids)}) >= 12


def test_replay_log_shows_a_recording_as_it_was_scored(tmp_path):
    log, path = tmp_path / "run.mcap", tmp_path / "log.rrd"
    done = ommatidia("up", "street-sparse", "--frames", "20", "--record", str(log))
    assert done.returncode == 0, done.stderr[-2000:]
    again = ommatidia("replay-log", str(log), "--view", str(path), "--out", str(tmp_path))
    assert again.returncode == 0, again.stderr[-2000:]
    shown = points_by_frame(path, "/world/tracks")
    assert sorted(shown) == list(range(20))
    rows = np.loadtxt(next(tmp_path.glob("**/network*.csv")), delimiter=",", skiprows=1,
                      ndmin=2)
    last = rows[rows[:, 0] == rows[:, 0].max()]
    assert len(shown[19]) == len(last)


def test_ommatidia_view_shows_a_running_up_live(tmp_path):
    path, said = tmp_path / "live.rrd", tmp_path / "up.err"
    with said.open("w") as err:  # a file, not a pipe nobody reads that could fill up
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "street-sparse",
                               "--frames", "400", "--realtime"], stderr=err, text=True)
    view = None
    try:
        give_up, command = time.monotonic() + 120, None
        while command is None and time.monotonic() < give_up and up.poll() is None:
            found = re.search(r"`ommatidia (view street-sparse --connect tcp/[\d.:]+)`",
                              said.read_text())
            command = found.group(1).split() if found else None
            time.sleep(0.2)
        assert command, f"up never said how to view it: {said.read_text()[-2000:]}"
        view = subprocess.Popen([sys.executable, "-m", "services.cli", *command,
                                 "--view", str(path)], stderr=subprocess.PIPE, text=True)
        give_up = time.monotonic() + 120
        arrived, frames = set(), 0
        while time.monotonic() < give_up:
            if path.exists() and path.stat().st_size:
                arrived = entities(path)
                frames = len(points_by_frame(path, "/world/tracks"))
                if {"/world/tracks", "/world/truth"} <= arrived and frames >= 6:
                    break
            time.sleep(0.5)
        # entities arrived while the network was still running
        assert up.poll() is None and view.poll() is None and frames >= 6
        assert {"/world/tracks", "/world/truth", "/world/cameras/cam1/image/detections",
                "/metrics/cam1/trackers"} <= arrived
    finally:
        for proc in (view, up):
            if proc is not None and proc.poll() is None:
                proc.send_signal(__import__("signal").SIGINT)
        for proc in (view, up):
            if proc is not None:
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    proc.kill()
    assert view.returncode == 0, view.stderr.read()[-2000:]
    assert len(points_by_frame(path, "/world/tracks")) >= frames  # closed whole


class ShotsSeen:
    """A stand-in for NetworkView that keeps what it is shown."""

    def __init__(self):
        self.shots = []

    def show(self, shot):
        self.shots.append(shot)


def estimates_bytes(camera: str, frame: int, gid: int, x: float) -> bytes:
    from protocol import EstimatesMessage, encode_estimates
    state = np.zeros((1, 7))
    state[0, :2] = x, 1.0
    return encode_estimates(EstimatesMessage(
        sender=camera, frame=frame, stamp=frame / 4, cycle_ms=1.0, ids=np.array([1]),
        global_ids=np.array([gid]), x=state, P=np.eye(7)[None], measured=np.array([True]),
        beliefs=np.zeros((1, 0))))


def test_the_mesh_view_shows_a_frame_once_every_camera_reported_it_or_it_is_left_behind():
    from protocol import keys
    from services.view import FLUSH_LAG_FRAMES, MeshView
    site = load_site("street-sparse")  # cam1, cam2, cam3
    seen = ShotsSeen()
    view = MeshView(site, seen)
    name = site.name

    def report(cam, frame, gid=7):
        view.take(keys.estimates(name, cam), estimates_bytes(cam, frame, gid, float(frame)))

    report("cam1", 0)
    report("cam2", 0)
    assert seen.shots == []  # cam3 has not reported frame 0
    report("cam3", 0)
    assert [s.frame for s in seen.shots] == [0]
    assert set(seen.shots[0].reports) == {"cam1", "cam2", "cam3"}
    # cam3 falls behind: frame 1 is shown once a report FLUSH_LAG_FRAMES newer comes,
    # with cam3's latest earlier report
    report("cam1", 1)
    report("cam2", 1)
    for k in range(2, 2 + FLUSH_LAG_FRAMES):
        report("cam1", k)
    assert [s.frame for s in seen.shots] == [0, 1]
    assert seen.shots[1].reports["cam3"].x[0, 0] == 0.0  # its frame-0 report
    # cam3's late report of frame 1 is not lost: the next frame shown has it
    report("cam3", 1)
    view.flush()
    assert seen.shots[-1].reports["cam3"].x[0, 0] == 1.0
    assert [s.frame for s in seen.shots] == list(range(2 + FLUSH_LAG_FRAMES))
    # a malformed message is counted and dropped, never raised
    view.take(keys.estimates(name, "cam1"), b"\x93garbage")
    assert view.dropped == 1
