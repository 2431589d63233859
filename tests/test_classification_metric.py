"""TC, P and time-to-all on hand-worked frames."""

import numpy as np
import pytest

from services.classification import classification_scores, match_trackers, time_to_all_s


def belief(cls, top, classes=6):
    """A belief with ``top`` on ``cls`` and the rest spread evenly."""
    b = np.full(classes, (1 - top) / (classes - 1))
    b[cls] = top
    return b


def test_hand_worked_frame():
    # Four people; five trackers:
    #   t0 on person 0, 0.97 on the right class     -> classified, correct
    #   t1 on person 1, 0.99 on the wrong class     -> classified, wrong
    #   t2 on person 2, 0.90 on the right class     -> not classified
    #   t3 3 m from everybody, 0.99                 -> classified, matched to nobody
    #   t4 0.5 m from person 3, 0.96 right class    -> classified, correct
    truth_xy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    truth_classes = np.array([1, 2, 3, 4])
    tracker_xy = np.array([[0.2, 0.0], [10.0, 0.3], [20.0, 0.0], [40.0, 3.0], [30.5, 0.0]])
    beliefs = np.stack([belief(1, 0.97), belief(5, 0.99), belief(3, 0.90), belief(0, 0.99),
                        belief(4, 0.96)])
    scores = classification_scores(tracker_xy, beliefs, truth_xy, truth_classes)
    assert scores == {"tc": 80.0, "p": 40.0, "trackers": 5, "classified": 4, "correct": 2,
                      "matched": 4, "people": 4, "all_correct": False}


def test_everyone_right():
    truth_xy = np.array([[0.0, 0.0], [5.0, 5.0]])
    scores = classification_scores(truth_xy[::-1] + 0.1, np.stack([belief(3, 0.99),
                                                                   belief(0, 0.99)]),
                                   truth_xy, np.array([0, 3]))
    assert scores["tc"] == scores["p"] == 100.0 and scores["all_correct"]


def test_threshold_is_strict_and_duplicates_do_not_both_count():
    # Two trackers on one person: only one may match, the other counts against P.
    truth_xy = np.array([[0.0, 0.0]])
    scores = classification_scores(np.array([[0.1, 0.0], [0.3, 0.0]]),
                                   np.stack([belief(2, 0.99), belief(2, 0.99)]), truth_xy,
                                   np.array([2]))
    assert (scores["tc"], scores["p"], scores["matched"]) == (100.0, 50.0, 1)
    at = classification_scores(np.array([[0.0, 0.0]]), belief(2, 0.95)[None], truth_xy,
                               np.array([2]))
    assert at["tc"] == 0.0 and not at["all_correct"]


def test_matching_prefers_more_matches_then_shorter_distances():
    # Nearest first would pair t0 with p1 (0.4 m) and leave t1 (1.9 m from p0) alone;
    # the assignment pairs t0 with p0 (0.6 m) and t1 with p1 (0.9 m).
    tracker_xy = np.array([[0.6, 0.0], [1.9, 0.0]])
    truth_xy = np.array([[0.0, 0.0], [1.0, 0.0]])
    trackers, people = match_trackers(tracker_xy, truth_xy, gate_m=1.0)
    assert dict(zip(trackers.tolist(), people.tolist())) == {0: 0, 1: 1}
    # With only t0 left it takes the nearer person; beyond the gate nothing matches.
    trackers, people = match_trackers(tracker_xy[:1], truth_xy, gate_m=1.0)
    assert dict(zip(trackers.tolist(), people.tolist())) == {0: 1}
    assert len(match_trackers(tracker_xy, truth_xy + 5.0, gate_m=1.0)[0]) == 0


def test_empty_frames():
    none = classification_scores(np.zeros((0, 2)), np.zeros((0, 6)), np.array([[1.0, 1.0]]),
                                 np.array([0]))
    assert none["tc"] is None and none["p"] is None and not none["all_correct"]
    nobody = classification_scores(np.array([[1.0, 1.0]]), belief(0, 0.99)[None], [], [])
    assert (nobody["tc"], nobody["p"], nobody["all_correct"]) == (100.0, 0.0, False)


def test_time_to_all():
    times = np.array([0.0, 0.25, 0.5, 0.75])
    assert time_to_all_s(times, [False, False, True, False]) == 0.5
    assert time_to_all_s(times, [False] * 4) is None
    with pytest.raises(ValueError, match="increase"):
        time_to_all_s(times[::-1], [True] * 4)
    with pytest.raises(ValueError, match="one length"):
        time_to_all_s(times, [True])


@pytest.mark.parametrize("kwargs, message", [
    (dict(beliefs=np.zeros((2, 6))), "beliefs"),
    (dict(truth_classes=np.array([6])), r"\[0, 6\)"),
    (dict(truth_classes=np.array([0.0])), "integers"),
    (dict(tracker_xy=np.zeros((1, 3))), "tracker_xy"),
    (dict(threshold=1.0), "threshold"),
    (dict(gate_m=0.0), "gate_m"),
])
def test_bad_input_names_what_is_wrong(kwargs, message):
    args = dict(tracker_xy=np.zeros((1, 2)), beliefs=np.full((1, 6), 1 / 6),
                truth_xy=np.zeros((1, 2)), truth_classes=np.array([0])) | kwargs
    with pytest.raises(ValueError, match=message):
        classification_scores(**args)


def test_accumulator_scores_the_last_frame_and_the_median_camera():
    from services.classification import ClassificationAccumulator
    truth_xy, classes = np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([0, 2])
    acc = ClassificationAccumulator(["d1", "d2", "d3"])
    unsure = np.stack([belief(0, 0.5), belief(2, 0.5)])
    right = np.stack([belief(0, 0.99), belief(2, 0.99)])
    half = np.stack([belief(0, 0.99), belief(3, 0.5)])
    frames = [  # d1 gets everybody at t=1, d2 at t=2, d3 never (one of two)
        {"d1": unsure, "d2": unsure, "d3": unsure},
        {"d1": right, "d2": unsure, "d3": half},
        {"d1": right, "d2": right, "d3": half},
    ]
    for t, beliefs in enumerate(frames):
        acc.add(float(t), truth_xy, classes, {c: (truth_xy, b) for c, b in beliefs.items()})
    s = acc.score()
    assert s["per_camera"]["d1"] == {"tc": 100.0, "p": 100.0, "time_to_all_s": 1.0}
    assert s["per_camera"]["d3"] == {"tc": 50.0, "p": 50.0, "time_to_all_s": None}
    assert (s["tc"], s["p"], s["time_to_all_s"]) == (100.0, 100.0, 2.0)
    # the median camera never got there: no time
    acc2 = ClassificationAccumulator(["a", "b"])
    acc2.add(0.0, truth_xy, classes, {"a": (truth_xy, right), "b": (truth_xy, half)})
    assert acc2.score()["time_to_all_s"] is None
