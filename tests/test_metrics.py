"""Scores against py-motmetrics' published TUD numbers and against hand-worked cases."""

import importlib.resources
import warnings

import numpy as np
import pytest
from motmetrics.distances import boxiou

from services.evaluator import Evaluator
from services.export import write_ground_csv, write_mot_boxes
from services.metrics import (
    GROUND_GATE_M,
    IMAGE_IOU,
    GroundPlaneAccumulator,
    ImagePlaneAccumulator,
    MotScore,
    iou_matrix,
    median_score,
    score_ground_files,
    score_mot_files,
)
from sim_bridge.site import load_site

TUD = importlib.resources.files("motmetrics") / "data"

# py-motmetrics' expected values for its shipped sequences (its own test suite at 0.5).
TUD_EXPECTED = {
    ("TUD-Campus", 0.5): dict(mota=52.6462, idf1=55.7659, fp=13, fn=150, idsw=7),
    ("TUD-Stadtmitte", 0.5): dict(mota=56.4014, idf1=64.4619, fp=45, fn=452, idsw=7),
    ("TUD-Campus", 0.3): dict(mota=59.3315, idf1=57.1429),
    ("TUD-Stadtmitte", 0.3): dict(mota=62.0242, idf1=67.2966),
}


@pytest.fixture(autouse=True)
def _no_warnings():
    """Degenerate inputs must not trip divide-by-zero or pandas deprecation warnings either."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


@pytest.mark.parametrize(("sequence", "threshold"), list(TUD_EXPECTED))
def test_tud_sequences_reproduce_motmetrics(sequence, threshold):
    score = score_mot_files(TUD / sequence / "gt.txt", TUD / sequence / "test.txt", threshold)
    for name, expected in TUD_EXPECTED[sequence, threshold].items():
        # Expected fractions have 6 decimals, so 1e-4 in percent (1e-6 as a fraction) covers the rounding.
        assert getattr(score, name) == pytest.approx(expected, abs=1e-4), name
    assert score.num_gt == score.num_matches + score.fn


def test_iou_matrix_agrees_with_motmetrics():
    rng = np.random.default_rng(1)
    a = np.c_[rng.uniform(0, 50, (6, 2)), rng.uniform(0, 30, (6, 2))]  # x, y, w, h
    b = np.c_[rng.uniform(0, 50, (5, 2)), rng.uniform(0, 30, (5, 2))]
    expected = boxiou(a[:, None], b[None, :])
    to_xyxy = lambda r: np.c_[r[:, :2], r[:, :2] + r[:, 2:]]  # noqa: E731
    np.testing.assert_allclose(iou_matrix(to_xyxy(a), to_xyxy(b)), expected, atol=1e-12)


def _box(x, y, w=10.0, h=10.0):
    return [x, y, x + w, y + h]


# Two people, three frames.  Hypothesis 10 follows person 1 throughout.  Person 2 is
# covered by 20 in frame 0, by 30 in frame 1 (an identity switch) and by nobody in
# frame 2 (a miss); 40 in frame 1 is far from everyone (a false positive).  One match,
# 2<->30, is imperfect: IoU 0.5 on the image plane, 0.5 m off on the ground.
#   GT = 6, matches = 5, FN = 1, FP = 1, IDSW = 1  ->  MOTA = 1 - 3/6 = 50 %
#   identity matching: 1<->10 for 3 frames, 2<->20 (or 30) for 1  ->  IDTP = 4,
#   6 hypotheses  ->  IDF1 = 2*4 / (6 + 6) = 66.67 %;  precision = recall = 5/6
#   MOTP: image (4*1 + 0.5)/5 = 90 %;  ground 100 * (1 - (0.5/5) / 1 m) = 90 %
#   person 1 tracked 3/3 (mostly tracked), person 2 2/3 (partly)
TINY_FRAMES = [
    ([1, 2], [10, 20], [(0, 0), (100, 0)], [(0, 0), (100, 0)]),
    ([1, 2], [10, 30, 40], [(0, 0), (100, 0)], [(0, 0), (100, 5), (500, 500)]),
    ([1, 2], [10], [(0, 0), (100, 0)], [(0, 0)]),
]
TINY_EXPECTED = dict(mota=50.0, motp=90.0, idf1=200 / 3, precision=500 / 6, recall=500 / 6, fp=1, fn=1,
                     idsw=1, num_gt=6, num_matches=5, num_frames=3, mostly_tracked=1, mostly_lost=0)


def _assert_score(score: MotScore, expected: dict):
    for name, value in expected.items():
        assert getattr(score, name) == pytest.approx(value, abs=1e-9), name


def test_image_plane_hand_worked_case():
    acc = ImagePlaneAccumulator(iou_threshold=0.3)
    for gt_ids, hyp_ids, gt_at, hyp_at in TINY_FRAMES:
        # The imperfect hypothesis is the top half of person 2's box: IoU exactly 0.5.
        hyp_boxes = [_box(x, 0, h=5) if (x, y) == (100, 5) else _box(x, y) for x, y in hyp_at]
        acc.add(gt_ids, [_box(x, y) for x, y in gt_at], hyp_ids, hyp_boxes)
    _assert_score(acc.score(), TINY_EXPECTED)


def test_ground_plane_hand_worked_case():
    acc = GroundPlaneAccumulator(gate_m=1.0)
    for gt_ids, hyp_ids, gt_at, hyp_at in TINY_FRAMES:
        # Metres: the (100, 5) hypothesis becomes 0.5 m from person 2 at (10, 0).
        acc.add(gt_ids, np.array(gt_at) / 10, hyp_ids, np.array(hyp_at) / 10)
    _assert_score(acc.score(), TINY_EXPECTED)


def test_motp_conversion_by_hand():
    image = ImagePlaneAccumulator(iou_threshold=0.1)
    image.add([1], [_box(0, 0)], [5], [_box(0, 0, w=5)])  # IoU 0.5
    image.add([1], [_box(0, 0)], [5], [_box(0, 0, w=8)])  # IoU 0.8
    assert image.score().motp == pytest.approx(65.0)

    ground = GroundPlaneAccumulator(gate_m=2.0)
    ground.add([1], [[0, 0]], [5], [[0.5, 0]])
    ground.add([1], [[0, 0]], [5], [[0, 1.5]])
    assert ground.score().motp == pytest.approx(100 * (1 - 1.0 / 2.0))


def test_ground_gate_is_inclusive_and_respected():
    inside = GroundPlaneAccumulator(gate_m=1.0)
    inside.add([1], [[0, 0]], [7], [[1.0, 0]])
    assert (inside.score().num_matches, inside.score().fp, inside.score().fn) == (1, 0, 0)

    outside = GroundPlaneAccumulator(gate_m=1.0)
    outside.add([1], [[0, 0]], [7], [[1.01, 0]])
    score = outside.score()
    assert (score.num_matches, score.fp, score.fn, score.mota) == (0, 1, 1, -100.0)


def test_iou_threshold_is_inclusive():
    acc = ImagePlaneAccumulator(iou_threshold=0.5)
    acc.add([1], [_box(0, 0)], [7], [_box(0, 0, h=5)])  # IoU exactly 0.5
    acc.add([1], [_box(0, 0)], [7], [_box(0, 0, h=4.9)])  # IoU 0.49
    score = acc.score()
    assert (score.num_matches, score.fn, score.fp) == (1, 1, 1)


def test_nothing_added_scores_zero():
    score = ImagePlaneAccumulator().score()
    assert score.as_dict() == {name: 0 for name in score.as_dict()}


def test_no_hypotheses():
    acc = GroundPlaneAccumulator()
    acc.add([1, 2], [[0, 0], [3, 3]], [], [])
    acc.add([1], [[0, 0]], np.empty(0, dtype=int), np.empty((0, 2)))
    _assert_score(acc.score(), dict(mota=0.0, motp=0.0, idf1=0.0, precision=0.0, recall=0.0, fp=0, fn=3,
                                    num_gt=3, num_matches=0, num_frames=2, mostly_lost=2))


def test_no_ground_truth_counts_false_positives_against_a_denominator_of_one():
    acc = ImagePlaneAccumulator()
    acc.add([], [], [4, 5], [_box(0, 0), _box(50, 50)])
    acc.add([], [], [4], [_box(0, 0)])
    _assert_score(acc.score(), dict(mota=-300.0, motp=0.0, idf1=0.0, precision=0.0, recall=0.0, fp=3, fn=0,
                                    num_gt=0, num_frames=2, mostly_tracked=0))


def test_empty_frames_only():
    acc = ImagePlaneAccumulator()
    acc.add([], [], [], [])
    score = acc.score()
    assert score.num_frames == 1
    assert score.as_dict() == {name: 1 if name == "num_frames" else 0 for name in score.as_dict()}
    assert np.copysign(1.0, score.mota) == 1.0  # a plain 0.0, not -0.0, in reports


def test_mismatched_ids_and_coordinates_are_refused():
    with pytest.raises(ValueError, match="2 ids but 1 rows"):
        ImagePlaneAccumulator().add([1, 2], [_box(0, 0)], [], [])


def test_as_dict_is_plain_builtin_numbers():
    acc = GroundPlaneAccumulator()
    acc.add([1], [[0, 0]], [1], [[0, 0]])
    values = acc.score().as_dict()
    assert all(type(v) in (int, float) for v in values.values())


def test_median_score():
    def score(mota, fp):
        return MotScore(mota, 60.0, 70.0, 80.0, 90.0, fp, 0, 0, 10, 10, 5, 1, 0)

    odd = median_score({"cam0": score(10.0, 1), "cam1": score(50.0, 9), "cam2": score(30.0, 4)})
    assert (odd["mota"], odd["fp"], odd["motp"]) == (30.0, 4.0, 60.0)
    even = median_score({"cam0": score(10.0, 1), "cam1": score(20.0, 2)})
    assert (even["mota"], even["fp"]) == (15.0, 1.5)
    assert set(even) == set(score(0, 0).as_dict())
    with pytest.raises(ValueError):
        median_score({})


def test_file_scoring_defaults_are_the_evaluators(tmp_path):
    evaluator = Evaluator(load_site("street-sparse"), ["cam1"])
    assert evaluator.image["cam1"].iou_threshold == IMAGE_IOU == 0.3
    assert all(acc.gate_m == GROUND_GATE_M == 1.0
               for acc in evaluator.ground.accumulators.values())
    # a box at IoU 0.4 matches by default (it would not at the common 0.5)
    write_mot_boxes(tmp_path / "gt.txt", [(0, 1, 0.0, 0.0, 10.0, 10.0)])
    write_mot_boxes(tmp_path / "hyp.txt", [(0, 5, 0.0, 0.0, 10.0, 4.0)])
    assert score_mot_files(tmp_path / "gt.txt", tmp_path / "hyp.txt").num_matches == 1
    assert score_mot_files(tmp_path / "gt.txt", tmp_path / "hyp.txt", 0.5).num_matches == 0
    # a track 0.9 m off matches at the 1 m gate, one 1.1 m off does not
    write_ground_csv(tmp_path / "gt.csv", [(0, 1, 0.0, 0.0), (1, 1, 0.0, 0.0)])
    write_ground_csv(tmp_path / "hyp.csv", [(0, 5, 0.9, 0.0), (1, 5, 1.1, 0.0)])
    ground = score_ground_files(tmp_path / "gt.csv", tmp_path / "hyp.csv")
    assert (ground.num_matches, ground.fp, ground.fn, ground.num_frames) == (1, 1, 1, 2)
    assert ground.motp == pytest.approx(10.0)
