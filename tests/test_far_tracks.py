"""Runaway trackers (``far_fp_fraction``) and people a trajectory file puts where no
camera looks (``pedestrians.unseen``)."""

import json
from pathlib import Path

import numpy as np

from camera_agent.manager import TrackEstimates
from services.cli import main, unseen_warning
from services.evaluator import GroundPlaneScores, scoring_conventions
from services.metrics import FAR_TRACK_M, FarTrackCount, far_from_everyone
from services.pipeline import run_scene
from services.report import markdown, summarize
from sim_bridge.site import load_site, unseen_people


def estimates(gids, xy) -> TrackEstimates:
    """Trackers measured lately at ``xy``, one consensus id each."""
    n = len(gids)
    x = np.zeros((n, 7))
    x[:, :2] = xy
    x[:, 3], x[:, 4] = 0.6, 1.8
    return TrackEstimates(np.arange(n), np.asarray(gids, dtype=np.int64), x,
                          np.tile(np.eye(7) * 0.1, (n, 1, 1)), np.ones(n, dtype=bool))


def test_a_track_three_metres_from_everyone_is_one_of_three():
    people = np.array([[0.0, 0.0], [5.0, 0.0]])
    # on the first person, 1.5 m from the second (a miss under the 1 m gate, not far),
    # and 3 m from both
    tracks = [[0.2, 0.0], [5.0, 1.5], [2.5, 3.0]]
    scores = GroundPlaneScores()
    scores.add(np.array([1, 2]), people, {"cam1": estimates([7, 8, 9], tracks)})
    for key, score in scores.scores("ground_plane").items():
        assert (score["far_track_frames"], score["track_frames"]) == (1, 3), key
        assert score["far_fp_fraction"] == 1 / 3
        assert score["fp"] == 2  # MOTA's false positives count the near miss too


def test_far_is_measured_from_everyone_present_and_only_over_scored_tracks():
    assert far_from_everyone(np.zeros((0, 2)), [[0.0, 0.0], [1.0, 1.0]]).tolist() == [True, True]
    assert far_from_everyone([[0.0, 0.0]], [[FAR_TRACK_M, 0.0], [0.0, FAR_TRACK_M + 0.01]]
                             ).tolist() == [False, True]
    count = FarTrackCount()
    assert count.as_dict() == {"far_fp_fraction": 0.0, "far_track_frames": 0, "track_frames": 0}
    scores = GroundPlaneScores()
    # a frame with nobody: its one track is far; a track the scored area leaves out is
    # not counted at all
    scores.add(np.zeros(0, dtype=np.int64), np.zeros((0, 2)),
               {"cam1": estimates([3, 4], [[1.0, 1.0], [50.0, 0.0]])},
               scored=lambda xy: xy[:, 0] < 10)
    scores.add(np.array([1]), np.array([[0.0, 0.0]]), {"cam1": estimates([3], [[0.5, 0.0]])})
    ground = scores.scores("ground_plane")["ground_plane"]
    assert (ground["far_track_frames"], ground["track_frames"]) == (1, 2)
    assert ground["far_fp_fraction"] == 0.5


def test_a_short_run_reports_its_far_tracks_and_names_the_distance():
    tracking = run_scene(load_site("street-sparse"), frames=40).summary()["tracking"]
    for key in ("ground_plane", "ground_plane_raw"):
        score = tracking[key]
        assert 0.0 <= score["far_fp_fraction"] <= 1.0
        assert score["track_frames"] == score["num_matches"] + score["fp"]
        assert score["far_track_frames"] <= score["fp"]  # a far track matches nobody
    assert tracking["scoring"]["far_track_m"] == FAR_TRACK_M == scoring_conventions()["far_track_m"]


def test_the_report_shows_far_tracks_and_a_dash_for_runs_saved_without_them():
    def result(seed, far=None):
        ground = {"mota": 90.0, "idf1": 80.0, "motp": 70.0}
        if far is not None:
            ground["far_fp_fraction"] = far
        return {"scene": "street-busy", "mode": "collaborative", "seed": seed, "flying": 0,
                "tracking": {"image_plane": {"median": ground}, "ground_plane": ground}}

    lines = markdown(summarize([result(0, 0.01), result(1, 0.03)])).splitlines()
    assert "ground far %" in lines[0]
    assert lines[2].split(" | ")[8] == "2.0 (1.0-3.0)"
    old = markdown(summarize([result(0)])).splitlines()
    assert old[2].split(" | ")[8] == "-"


def replayed_site(tmp_path: Path) -> Path:
    """The street with two recorded people: id 1 on the south sidewalk in the middle of
    the street (every camera's overlap) for frames 0-3, id 2 a kilometre away, frames
    2-5 and 8 (an interpolated row between)."""
    (tmp_path / "walks.csv").write_text(
        "frame,id,x,y\n0,1,48,2.5\n3,1,50,2.5\n2,2,1000,2.5\n5,2,1003,2.5\n8,2,1006,2.5\n")
    (tmp_path / "replay.toml").write_text(
        'base = "street"\nname = "street-replay"\n'
        '[pedestrians]\ntrajectory_file = "walks.csv"\n')
    return tmp_path / "replay.toml"


def test_people_outside_every_view_are_counted_with_their_frames(tmp_path):
    site = load_site(replayed_site(tmp_path))
    frames = [0, 1, 2, 2, 3, 3, 5, 9]
    ids = [1, 1, 1, 2, 1, 2, 2, 2]
    xy = [[48, 2.5], [49, 2.5], [49, 2.5], [1000, 2.5], [50, 2.5], [1001, 2.5],
          [1003, 2.5], [1007, 2.5]]
    assert unseen_people(site, frames, ids, xy) == {
        "people": 2, "never_seen": 1, "person_frames": 8, "unseen_person_frames": 4,
        "frame_ranges": [[2, 3], [5, 5], [9, 9]]}
    assert unseen_people(site, [], [], np.zeros((0, 2))) == {
        "people": 0, "never_seen": 0, "person_frames": 0, "unseen_person_frames": 0,
        "frame_ranges": []}


def test_a_run_on_a_replayed_file_reports_who_no_camera_sees(tmp_path, capsys):
    path = replayed_site(tmp_path)
    rec = run_scene(load_site(path), frames=9)
    assert rec.summary()["pedestrians"]["unseen"] == {
        "people": 2, "never_seen": 1, "person_frames": 11, "unseen_person_frames": 7,
        "frame_ranges": [[2, 8]]}
    assert unseen_warning(rec) == (
        "street-replay: 1 of 2 people are never inside any static camera's view, 7 of 11 "
        "person-frames are outside every view (frames 2-8); the ground plane still scores "
        "them, as misses no tracker can avoid")
    # and the unseen person is scored on the ground plane: 7 frames nobody could track
    assert rec.metrics["ground_plane"]["num_gt"] == 11
    assert rec.metrics["ground_plane"]["fn"] >= 7
    out = tmp_path / "run.json"
    assert main(["run", str(path), "--frames", "9", "--quiet", "--plot", "none",
                 "--json", str(out)]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "people" in line]
    assert warnings == [f"warning: {unseen_warning(rec)}"]
    assert json.loads(out.read_text())["pedestrians"]["unseen"]["never_seen"] == 1


def test_simulated_walkers_carry_no_unseen_figures():
    rec = run_scene(load_site("street-sparse"), frames=3)
    assert rec.unseen() is None and "pedestrians" not in rec.summary()
    assert unseen_warning(rec) is None


def test_a_replayed_file_everyone_sees_gives_no_warning(tmp_path):
    (tmp_path / "walks.csv").write_text("frame,id,x,y\n0,1,48,2.5\n1,1,49,2.5\n")
    (tmp_path / "seen.toml").write_text(
        'base = "street"\n[pedestrians]\ntrajectory_file = "walks.csv"\n')
    rec = run_scene(load_site(tmp_path / "seen.toml"), frames=2)
    assert rec.summary()["pedestrians"]["unseen"]["unseen_person_frames"] == 0
    assert unseen_warning(rec) is None
