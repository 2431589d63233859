"""Round trips of the track files, their standard conventions, errors that say where,
and a run's exports re-scored by py-motmetrics alone to the run's own numbers."""

import json
import subprocess
import sys
import warnings

import motmetrics as mm
import numpy as np
import pandas as pd
import pytest

from services.export import (
    TrackFileError,
    read_ground_csv,
    read_mot_boxes,
    write_ground_csv,
    write_mot_boxes,
)
from services.metrics import GROUND_GATE_M, IMAGE_IOU, score_ground_files, score_mot_files

BOX_ROWS = [
    (0, 7, 10.0, 20.0, 30.0, 60.0),
    (0, 3, 100.25, 5.5, 140.0, 90.125, 0.75),
    (4, 7, 12.0, 21.0, 33.0, 61.0),
]


def test_mot_boxes_round_trip_and_create_parent_dirs(tmp_path):
    path = tmp_path / "run" / "cam0" / "tracks.txt"
    write_mot_boxes(path, BOX_ROWS)
    tracks = read_mot_boxes(path)
    assert list(tracks) == [0, 4]
    ids, boxes = tracks[0]
    assert ids.dtype == np.int64 and ids.tolist() == [7, 3]
    np.testing.assert_allclose(boxes, [row[2:6] for row in BOX_ROWS[:2]], atol=1e-3)
    np.testing.assert_allclose(tracks[4][1], [BOX_ROWS[2][2:6]], atol=1e-3)


def test_mot_boxes_use_motchallenge_one_based_frames_and_pixels(tmp_path):
    path = tmp_path / "tracks.txt"
    write_mot_boxes(path, BOX_ROWS)
    assert path.read_text().splitlines()[0] == "1,7,11.000,21.000,20.000,40.000,1,-1,-1,-1"
    # py-motmetrics' own reader undoes the +1 on pixels; its pandas calls are noisy on pandas 3.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = mm.io.loadtxt(str(path))
    assert loaded.loc[(1, 7), ["X", "Y", "Width", "Height"]].tolist() == [10.0, 20.0, 20.0, 40.0]
    assert loaded.loc[(5, 7), "X"] == 12.0


def test_written_files_rescore(tmp_path):
    write_mot_boxes(tmp_path / "gt.txt", BOX_ROWS)
    write_mot_boxes(tmp_path / "hyp.txt", [(f, i + 100, *box) for f, i, *box in BOX_ROWS])
    score = score_mot_files(tmp_path / "gt.txt", tmp_path / "hyp.txt")
    assert (score.mota, score.idf1, score.num_frames) == (100.0, 100.0, 2)


def test_ground_csv_round_trip(tmp_path):
    path = tmp_path / "out" / "ground.csv"
    write_ground_csv(path, [(0, 1, 1.5, -2.25), (0, 2, 3.0, 4.0), (2, 1, 1.6, -2.2)])
    assert path.read_text().splitlines()[:2] == ["frame,id,x,y", "0,1,1.5000,-2.2500"]
    tracks = read_ground_csv(path)
    assert list(tracks) == [0, 2]
    assert tracks[0][0].tolist() == [1, 2]
    np.testing.assert_allclose(tracks[0][1], [[1.5, -2.25], [3.0, 4.0]])
    np.testing.assert_allclose(tracks[2][1], [[1.6, -2.2]])


def test_empty_ground_csv_has_header_and_no_frames(tmp_path):
    write_ground_csv(tmp_path / "g.csv", [])
    assert read_ground_csv(tmp_path / "g.csv") == {}


def test_writers_refuse_fractional_frames(tmp_path):
    with pytest.raises(ValueError, match="non-negative integers"):
        write_mot_boxes(tmp_path / "t.txt", [(0.5, 1, 0, 0, 1, 1)])
    with pytest.raises(ValueError, match="non-negative integers"):
        write_ground_csv(tmp_path / "g.csv", [(-1, 1, 0.0, 0.0)])


GOOD_MOT = "1,1,10,10,5,5,1,-1,-1,-1"


@pytest.mark.parametrize(
    ("bad_line", "reason"),
    [
        ("2,1,10,10,5", "at least 6"),
        ("2,x,10,10,5,5,1,-1,-1,-1", "id is not a number"),
        ("2,1.5,10,10,5,5,1,-1,-1,-1", "id is not an integer"),
        ("0,1,10,10,5,5,1,-1,-1,-1", "frames start at 1"),
        ("2,1,10,10,-5,5,1,-1,-1,-1", "negative box size"),
        ("2,1,nan,10,5,5,1,-1,-1,-1", "bb_left is not finite"),
        ("1,1,20,20,5,5,1,-1,-1,-1", "id 1 appears twice"),
    ],
)
def test_bad_mot_file_names_file_and_line(tmp_path, bad_line, reason):
    path = tmp_path / "bad.txt"
    path.write_text(f"{GOOD_MOT}\n\n{bad_line}\n")  # the blank line still counts: error on line 3
    with pytest.raises(TrackFileError, match=reason) as error:
        read_mot_boxes(path)
    assert isinstance(error.value, ValueError)
    assert str(error.value).startswith(f"{path}:3: ")
    assert (error.value.path, error.value.line) == (path, 3)


@pytest.mark.parametrize(
    ("text", "line", "reason"),
    [
        ("", 1, "header"),
        ("0,1,2.0,3.0\n", 1, "header"),
        ("frame,id,x,y\n0,1,2.0\n", 2, "4 comma-separated"),
        ("frame,id,x,y\n0,1,2.0,3.0\n-1,2,2.0,3.0\n", 3, "frames start at 0"),
        ("frame,id,x,y\n0,1,2.0,north\n", 2, "y is not a number"),
    ],
)
def test_bad_ground_csv_names_file_and_line(tmp_path, text, line, reason):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TrackFileError, match=reason) as error:
        read_ground_csv(path)
    assert str(error.value).startswith(f"{path}:{line}: ")


# -- an exported run, re-scored by py-motmetrics alone ------------------------------------
MM_FIELDS = {"mota": "mota", "idf1": "idf1", "precision": "precision", "recall": "recall",
             "fp": "num_false_positives", "fn": "num_misses", "idsw": "num_switches",
             "num_gt": "num_objects", "num_matches": "num_detections",
             "num_frames": "num_frames", "mostly_tracked": "mostly_tracked",
             "mostly_lost": "mostly_lost"}
PERCENT = {"mota", "idf1", "precision", "recall"}


def _motmetrics_rescore(gt, hyp, dist: str, distfields: list[str], distth: float) -> dict:
    """Our score fields from py-motmetrics' own comparison of two loaded files; MOTP
    comes back as its mean matched distance."""
    acc = mm.utils.compare_to_groundtruth(gt, hyp, dist, distfields=distfields, distth=distth)
    row = mm.metrics.create().compute(acc, metrics=[*MM_FIELDS.values(), "motp"],
                                      return_dataframe=False)
    out = {ours: float(row[theirs]) * (100.0 if ours in PERCENT else 1.0)
           for ours, theirs in MM_FIELDS.items()}
    return out | {"mean_distance": float(row["motp"])}


def _load_ground(path):
    """A ground-plane CSV as motmetrics' loaders give MOTChallenge files."""
    table = pd.read_csv(path).rename(columns={"frame": "FrameId", "id": "Id", "x": "X", "y": "Y"})
    return table.set_index(["FrameId", "Id"])


@pytest.mark.parametrize("mode", ["collaborative", "centralized"])
def test_exported_run_rescores_with_motmetrics_to_the_json(tmp_path, monkeypatch, mode):
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "services.cli", "run", "street-sparse",
                          "--mode", mode, "--frames", "40", "--quiet", "--plot", "none",
                          "--json", str(tmp_path / "m.json"), "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    tracking = json.loads((tmp_path / "m.json").read_text())["tracking"]
    assert (tracking["scoring"]["image_iou"], tracking["scoring"]["ground_gate_m"]) == (
        IMAGE_IOU, GROUND_GATE_M)
    # motmetrics' iou_matrix calls np.asfarray, which numpy 2 removed
    monkeypatch.setattr(np, "asfarray", lambda a: np.asarray(a, dtype=float), raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # py-motmetrics' pandas calls are noisy on pandas 3
        again = {cam: _motmetrics_rescore(mm.io.loadtxt(str(out / f"{cam}_gt.txt")),
                                          mm.io.loadtxt(str(out / f"{cam}_tracks.txt")),
                                          "iou", None, 1.0 - IMAGE_IOU)
                 for cam in tracking["image_plane"]["per_camera"]}
        ground = _motmetrics_rescore(_load_ground(out / "ground_truth.csv"),
                                     _load_ground(out / "network_tracks.csv"),
                                     "euc", ["X", "Y"], GROUND_GATE_M)
    # every count and ratio to the digit; MOTP to the files' rounding (0.001 px, 0.1 mm)
    for cam, score in tracking["image_plane"]["per_camera"].items():
        assert {k: score[k] for k in MM_FIELDS} == {k: again[cam][k] for k in MM_FIELDS}, cam
        assert score["motp"] == pytest.approx(100 * (1 - again[cam]["mean_distance"]), abs=1e-3)
    score = tracking["ground_plane"]
    assert {k: score[k] for k in MM_FIELDS} == {k: ground[k] for k in MM_FIELDS}
    assert score["motp"] == pytest.approx(100 * (1 - ground["mean_distance"] / GROUND_GATE_M),
                                          abs=1e-3)
    # and so do our own readers, at their default IoU and gate
    for cam, score in tracking["image_plane"]["per_camera"].items():
        ours = score_mot_files(out / f"{cam}_gt.txt", out / f"{cam}_tracks.txt").as_dict()
        assert {k: ours[k] for k in MM_FIELDS} == {k: score[k] for k in MM_FIELDS}, cam
    ours = score_ground_files(out / "ground_truth.csv", out / "network_tracks.csv").as_dict()
    assert {k: ours[k] for k in MM_FIELDS} == {k: tracking["ground_plane"][k] for k in MM_FIELDS}
