"""The evaluator's view of a run: ground-plane tracks under one rule for every tracker,
and the boxes a camera reports."""

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera
from camera_agent.manager import TrackEstimates
from services import evaluator
from services.evaluator import (RAW_RULE, GroundPlaneScores, GroundRule, ground_tracks,
                                hypothesis_boxes)
from services.metrics import FAR_TRACK_M, GROUND_GATE_M, IMAGE_IOU, GroundPlaneAccumulator
from services.pipeline import run_scene
from sim_bridge.site import load_site


def estimates(gids, xy, var, measured=True):
    n = len(gids)
    x = np.zeros((n, 7))
    x[:, :2] = xy
    x[:, 3], x[:, 4] = 0.6, 1.8
    P = np.eye(7) * np.asarray(var, dtype=float).reshape(-1, 1, 1)
    return TrackEstimates(np.arange(n), np.asarray(gids, dtype=np.int64), x, P,
                          np.broadcast_to(np.asarray(measured, bool), (n,)).copy())


def test_ground_tracks_weigh_cameras_by_information():
    a = estimates([7, 9], [[0.0, 0.0], [10.0, 0.0]], [1.0, 1.0])
    b = estimates([7], [[0.9, 0.0]], [2.0])  # less certain: counts half as much
    ids, xy = ground_tracks({"a": a, "b": b})
    assert ids.tolist() == [7, 9]
    np.testing.assert_allclose(xy, [[0.3, 0.0], [10.0, 0.0]])


def test_ground_tracks_report_the_surest_of_two_people_under_one_id():
    # two people crossed: camera b measures another one under a's id, 3 m away, and
    # c agrees with b; b is surer than a, so the group is b's person (c pulls it a bit)
    a = estimates([7, 9], [[0.0, 0.0], [10.0, 0.0]], [1.0, 1.0])
    b = estimates([7, 9], [[3.0, 0.0], [10.5, 0.0]], [0.5, 1.0])
    c = estimates([7], [[3.5, 0.0]], [0.5])
    ids, xy = ground_tracks({"a": a, "b": b, "c": c})
    assert ids.tolist() == [7, 9]
    np.testing.assert_allclose(xy, [[3.25, 0.0], [10.25, 0.0]])
    # the plain mean of every member is what the agreement radius replaces
    _, plain = ground_tracks({"a": a, "b": b, "c": c}, GroundRule(True, np.inf))
    np.testing.assert_allclose(plain[0], [(0 + 6 + 7) / 5, 0.0])


def test_ground_tracks_leave_out_what_no_camera_measured():
    a = estimates([7, 9], [[0.0, 0.0], [10.0, 0.0]], [1.0, 1.0], measured=[True, False])
    b = estimates([7, 8], [[3.0, 0.0], [30.0, 0.0]], [1.0, 1.0], measured=False)
    ids, xy = ground_tracks({"a": a, "b": b})
    # b's copy of 7 does not pull a's measurement; 8 and 9 are only copies
    assert ids.tolist() == [7]
    np.testing.assert_allclose(xy, [[0.0, 0.0]])
    # the raw rule keeps every copy and means all of a group's members
    ids, xy = ground_tracks({"a": a, "b": b}, RAW_RULE)
    assert ids.tolist() == [7, 8, 9]
    np.testing.assert_allclose(xy, [[1.5, 0.0], [30.0, 0.0], [10.0, 0.0]])


def test_ground_tracks_of_nobody():
    for rule in evaluator.GROUND_RULES.values():
        ids, xy = ground_tracks({"a": estimates([], np.zeros((0, 2)), [])}, rule)
        assert len(ids) == 0 and xy.shape == (0, 2)
        ids, xy = ground_tracks({}, rule)
        assert len(ids) == 0 and xy.shape == (0, 2)


def test_one_rule_scores_the_same_tracks_the_same_whoever_reports_them():
    # A centralized filter and one camera of the network report the same trackers: 7 on
    # the person, 8 coasting on no detection since its person left, 4 m away.
    truth_ids, truth_xy = np.array([1]), np.array([[0.0, 0.0]])
    same = estimates([7, 8], [[0.1, 0.0], [4.0, 0.0]], [0.1, 0.1], measured=[True, False])
    # the old scoring: the network through its rule, the centralized filter raw
    network_rule = GroundPlaneAccumulator()
    network_rule.add(truth_ids, truth_xy, *ground_tracks({"cam1": same}))
    raw_central = GroundPlaneAccumulator()
    raw_central.add(truth_ids, truth_xy, same.global_ids, same.x[:, :2])
    assert (network_rule.score().mota, raw_central.score().mota) == (100.0, 0.0)
    # the one rule: each rule gives both trackers the same numbers
    network, central = GroundPlaneScores(), GroundPlaneScores()
    network.add(truth_ids, truth_xy, {"cam1": same})
    central.add(truth_ids, truth_xy, {"central": same})
    assert network.scores("ground_plane") == central.scores("ground_plane")
    scores = central.scores("ground_plane")
    assert scores["ground_plane"]["mota"] == 100.0 and scores["ground_plane"]["fp"] == 0
    assert scores["ground_plane_raw"]["mota"] == 0.0 and scores["ground_plane_raw"]["fp"] == 1


@pytest.mark.parametrize("mode", ["collaborative", "centralized"])
def test_every_tracker_goes_through_ground_tracks_under_every_rule(monkeypatch, mode):
    calls = []

    def spy(reports, rule=evaluator.REPORTING_RULE):
        calls.append((sorted(reports), rule))
        return ground_tracks(reports, rule)

    monkeypatch.setattr(evaluator, "ground_tracks", spy)
    rec = run_scene(load_site("street-sparse"), mode, seed=0, frames=5)
    reporters = ["central"] if mode == "centralized" else ["cam1", "cam2", "cam3"]
    rules = list(evaluator.GROUND_RULES.values())
    assert calls == [(reporters, rule) for _ in range(5) for rule in rules]
    # the JSON says what it was scored with
    tracking = rec.summary()["tracking"]
    assert tracking["scoring"] == {
        "image_iou": IMAGE_IOU, "ground_gate_m": GROUND_GATE_M, "far_track_m": FAR_TRACK_M,
        "ground_rules": {"ground_plane": {"measured_only": True, "agreement_m": 1.0},
                         "ground_plane_raw": {"measured_only": False, "agreement_m": None}}}
    assert tracking["ground_plane"]["num_frames"] == tracking["ground_plane_raw"]["num_frames"] == 5


def test_camera_reports_only_boxes_in_view_and_range():
    cam = PinholeCamera.from_fov(1440, 900, 90.0, (0, 0, 6), 0.0, 15.0)
    est = estimates([1, 2, 3, 4], [[20.0, 0.0], [60.0, 0.0], [-10.0, 0.0], [20.0, 40.0]],
                    [0.1] * 4)
    ids, boxes = hypothesis_boxes(cam, est, max_range=50.0)
    # 60 m is beyond range, -10 m is behind the camera, (20, 40) is outside the view
    assert ids.tolist() == [0]
    assert boxes.shape == (1, 4)


def test_same_seed_same_numbers_and_modes_are_checked():
    site = load_site("street-sparse")
    one = run_scene(site, "collaborative", seed=5, frames=30).metrics
    two = run_scene(site, "collaborative", seed=5, frames=30).metrics
    assert one == two
    with pytest.raises(ValueError, match="mode must be one of"):
        run_scene(site, "solo", seed=0, frames=1)


def test_report_rows_average_seeds_and_keep_drone_runs_apart():
    from services.report import (classification_markdown, markdown, summarize,
                                 summarize_classification)

    def result(mode, seed, mota, flying=0, policy=None, tc=None, t_all=None):
        score = {"mota": mota, "idf1": 80.0, "motp": 70.0}
        out = {"scene": "street-busy", "mode": mode, "seed": seed, "flying": flying,
               "tracking": {"image_plane": {"median": score}, "ground_plane": score}}
        if policy:
            out["classification"] = {"tc": tc, "p": tc - 10, "time_to_all_s": t_all,
                                     "policy": policy}
        return out

    results = [result("collaborative", 0, 90.0), result("collaborative", 1, 94.0),
               result("collaborative", 0, 96.0, 2, "hover", 40.0),
               result("collaborative", 0, 97.0, 2, "greedy", 90.0, 30.0),
               result("collaborative", 1, 95.0, 2, "greedy", 100.0),
               result("single-view", 0, 50.0)]
    summary = summarize(results)
    collab = summary[("street-busy", "collaborative")]
    assert (collab["mean"][0], collab["min"][0], collab["max"][0], collab["runs"]) == (
        92.0, 90.0, 94.0, 2)
    assert summary[("street-busy", "collaborative + 2 drones (hover)")]["mean"][0] == 96.0
    assert summary[("street-busy", "collaborative + 2 drones (greedy)")]["mean"][0] == 96.0
    lines = markdown(summary).splitlines()
    rows = [line.split(" | ")[1] for line in lines[2:]]
    assert rows == ["collaborative", "single-view", "collaborative + 2 drones (greedy)",
                    "collaborative + 2 drones (hover)"]
    # the spread over seeds beside the mean; a single run shows its value alone
    assert lines[2].startswith("| street-busy | collaborative | 2 | 92.0 (90.0-94.0) | 80.0 (80.0-80.0) |")
    assert lines[3].startswith("| street-busy | single-view | 1 | 50.0 | 80.0 |")
    # TC and P: means and range over seeds; the time over the runs that classified everybody
    cls = summarize_classification(results)
    greedy = cls[("street-busy", "collaborative + 2 drones (greedy)")]
    assert (greedy["mean"], greedy["min"], greedy["max"]) == ([95.0, 85.0], [90.0, 80.0],
                                                              [100.0, 90.0])
    assert (greedy["time_to_all_s"], greedy["reached"], greedy["runs"]) == (30.0, 1, 2)
    hover = cls[("street-busy", "collaborative + 2 drones (hover)")]
    assert (hover["mean"], hover["time_to_all_s"], hover["reached"]) == ([40.0, 30.0], None, 0)
    table = classification_markdown(cls).splitlines()
    assert table[2].startswith("| street-busy | collaborative + 2 drones (greedy) | 2 | "
                               "95.0 (90.0-100.0) | 85.0 (80.0-90.0) | 30.0 | 1 / 2 | "
                               "81.5 / 74.1 | 70.8 / 58.3 |")


def test_report_compares_rows_seed_by_seed():
    from services.report import summarize_gains, summarize_ratios, tables

    def result(mode, seed, mota, ground_mota):
        return {"scene": "street-busy", "mode": mode, "seed": seed, "flying": 0,
                "tracking": {"image_plane": {"median": {"mota": mota, "idf1": mota, "motp": 70.0}},
                             "ground_plane": {"mota": ground_mota, "idf1": ground_mota,
                                              "motp": 80.0}}}

    results = [result("collaborative", 0, 90.0, 95.0), result("collaborative", 1, 80.0, 90.0),
               result("centralized", 0, 91.0, 100.0), result("centralized", 1, 82.0, 90.0),
               result("single-view", 0, 85.0, 40.0),  # seed 1 has no single view: unpaired
               result("centralized", 2, 99.0, 99.0)]  # nor a collaborative seed 2
    ratios = summarize_ratios(results)[("street-busy", "ground_plane")]
    assert ratios["runs"] == 2 and ratios["min"][0] == 95.0 and ratios["max"][0] == 100.0
    gains = summarize_gains(results)["street-busy"]
    assert gains["runs"] == 1 and gains["mean"] == [5.0, 5.0]
    text = tables(results, ["collaborative street-busy seed 3: boom"])
    assert "| street-busy | ground_plane | 2 | 97.5 (95.0-100.0) |" in text
    assert "| street-busy | 1 | +5.0 | +5.0 |" in text
    assert text.endswith("failed runs (not in the means):\ncollaborative street-busy seed 3: boom")


def test_report_reads_saved_runs_back_and_names_a_bad_file(tmp_path, capsys):
    import json

    from services.cli import main
    from services.report import ReportError, read_results

    run = {"scene": "street-sparse", "mode": "collaborative", "seed": 0, "flying": 0,
           "tracking": {"image_plane": {"median": {"mota": 90.0, "idf1": 80.0, "motp": 70.0}},
                        "ground_plane": {"mota": 95.0, "idf1": 85.0, "motp": 75.0}}}
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    first.write_text(json.dumps([run]))
    second.write_text(json.dumps([run | {"seed": 1}, run | {"mode": "centralized"}]))
    assert len(read_results([first, second])) == 3
    assert main(["report", "--tables-from", f"{first},{second}"]) == 0
    assert "| street-sparse | collaborative | 2 | 90.0 (90.0-90.0) |" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"scene": "x"}))
    with pytest.raises(ReportError, match="bad.json: not a list of runs"):
        read_results([bad])
    assert main(["report", "--tables-from", str(tmp_path / "missing.json")]) == 2
    assert "missing.json: cannot read saved report runs" in capsys.readouterr().err


def test_report_seeds_flag_takes_ranges_lists_and_counts():
    from services.cli import _seed_list
    import argparse

    assert _seed_list("0-9") == tuple(range(10))
    assert _seed_list("5,6,7") == (5, 6, 7)
    assert _seed_list("3") == (0, 1, 2)
    for bad in ("x", "3-1", "0--1", "-2"):
        with pytest.raises(argparse.ArgumentTypeError):
            _seed_list(bad)


def test_report_runs_the_modes_asked_for_and_names_a_bad_one(monkeypatch, capsys):
    from services import report
    from services.cli import main

    ran = []

    def fake_grid(scenes, modes, seeds, *args, **kwargs):
        ran.extend((s, m, k) for s in scenes for m in modes for k in seeds)
        return [], []

    monkeypatch.setattr(report, "run_grid", fake_grid)
    assert main(["report", "--scenes", "street-sparse", "--seeds", "0-1",
                 "--modes", "collaborative,centralized"]) == 0
    assert ran == [("street-sparse", m, k) for m in ("collaborative", "centralized")
                   for k in (0, 1)]
    assert main(["report", "--scenes", "street-sparse", "--modes", "solo"]) == 2
    assert "--modes: solo is not a mode" in capsys.readouterr().err


def test_a_failing_report_run_is_listed_and_the_others_kept(monkeypatch, tmp_path):
    from services import report

    def fake_run(site, mode, seed, drones=0, policy="greedy"):
        if seed == 1:
            raise np.linalg.LinAlgError("Singular matrix")
        return run_scene(site, mode, seed, frames=3, drones=drones, policy=policy)

    monkeypatch.setattr(report, "run_scene", fake_run)
    seen = []
    results, failures = report.run_grid(["street-sparse"], ["collaborative"], range(3), jobs=1,
                                        on_result=lambda r: seen.append(len(r)))
    assert [r["seed"] for r in results] == [0, 2]
    assert failures == ["collaborative street-sparse seed 1: LinAlgError: Singular matrix"]
    assert seen[-1] == 2
