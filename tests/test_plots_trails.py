"""The bird's-eye PNG draws only the last seconds' trails, and says so."""

import math

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import LineCollection, PathCollection  # noqa: E402

from services.cli import build_parser  # noqa: E402
from services.plots import (DEFAULT_TRAIL_S, birds_eye, frame_errors,  # noqa: E402
                            trail_segments, trail_start)
from sim_bridge.site import load_site  # noqa: E402


def test_the_window_is_the_last_seconds_up_to_the_last_frame():
    frames = np.arange(100)
    assert trail_start(frames, 4.0, 10.0) == 60  # 40 frames at 4 Hz: 60-99
    assert trail_start(frames, 4.0, 0.1) == 99  # never less than the last frame
    assert trail_start(frames, 4.0, 1000.0) == 0
    assert trail_start(frames + 5, 4.0, math.inf) == 5
    with pytest.raises(ValueError, match="positive"):
        trail_start(frames, 4.0, 0.0)


def test_trails_start_at_the_window_and_break_where_an_id_is_missing():
    rows = [(f, 7, float(f), 0.0) for f in (0, 1, 2, 3, 5, 6)] + [(4, 9, 0.0, 1.0)]
    ids, segments, ends = trail_segments(rows, start=2)
    assert ids.tolist() == [7, 7] and ends.tolist() == [3, 6]
    assert segments.tolist() == [[[2.0, 0.0], [3.0, 0.0]], [[5.0, 0.0], [6.0, 0.0]]]
    assert trail_segments([], 0)[1].shape == (0, 2, 2)


def drawn(monkeypatch, tmp_path, trail_s):
    """The axes birds_eye drew for a 100-frame street run of one person (id 1 walking
    along x) and one track (a consensus id above int64's float-safe range)."""
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    truth = [(f, 1, 10.0 + 0.1 * f, 2.5) for f in range(100)]
    tracks = [(f, 2**60 + 3, 10.0 + 0.1 * f, 2.7) for f in range(100)]
    path = birds_eye(load_site("street"), truth, tracks, tmp_path / "bev.png", "street",
                     trail_s)
    assert path.stat().st_size > 10_000
    return figures[0].axes[0]


def test_the_plot_draws_the_window_fading_and_marks_the_last_frame(monkeypatch, tmp_path):
    ax = drawn(monkeypatch, tmp_path, DEFAULT_TRAIL_S)
    truth_lines, track_lines = [c for c in ax.collections if isinstance(c, LineCollection)]
    # 10 s at the street's 4 Hz: frames 60-99, 39 segments each, the oldest from x = 16
    for lines in (truth_lines, track_lines):
        assert len(lines.get_segments()) == 39
        assert min(s[:, 0].min() for s in lines.get_segments()) == pytest.approx(16.0)
        alpha = lines.get_colors()[:, 3]
        assert alpha[0] < 0.2 and alpha[-1] > 0.55 and np.all(np.diff(alpha) > 0)
    people, now, missed, false = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert people.get_offsets().tolist() == [[pytest.approx(19.9), 2.5]]
    assert now.get_offsets().tolist() == [[pytest.approx(19.9), 2.7]]
    assert len(missed.get_offsets()) == len(false.get_offsets()) == 0  # 20 cm apart
    assert "last 10 s (frames 60-99)" in ax.get_title()
    assert "x 0 people missed, diamond 0 false tracks (1 m gate)" in ax.get_title()


def test_the_last_frames_errors_are_the_scores_one_to_one_within_the_gate():
    people = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    tracks = np.array([[0.3, 0.0], [0.5, 0.0], [9.2, 0.0], [20.0, 0.0]])
    missed, false = frame_errors(people, tracks)
    assert missed.tolist() == [False, True, False]  # 9.2 is 0.8 m from 10: inside the gate
    assert false.tolist() == [False, True, False, True]  # the second on one person; afar
    assert frame_errors(people, np.zeros((0, 2)))[0].all()


def test_drones_are_drawn_as_their_paths(monkeypatch, tmp_path):
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    drones = [(f, "drone1", 20.0 + 0.2 * f, 10.0) for f in range(100)]
    birds_eye(load_site("street"), [], [], tmp_path / "bev.png", "street", DEFAULT_TRAIL_S,
              drones)
    ax = figures[0].axes[0]
    dashed = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert len(dashed) == 1 and len(dashed[0].get_xdata()) == 40  # the last 10 s
    assert "black: the drones' paths" in ax.get_title()



def test_every_frame_on_request(monkeypatch, tmp_path):
    ax = drawn(monkeypatch, tmp_path, math.inf)
    lines = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert [len(c.get_segments()) for c in lines] == [99, 99]
    assert "every frame (0-99, 25 s)" in ax.get_title()


def test_trail_flag_takes_seconds_or_all_and_refuses_the_rest(capsys):
    parser = build_parser()
    assert parser.parse_args(["run"]).trail_s == DEFAULT_TRAIL_S
    assert parser.parse_args(["run", "--trail-s", "2.5"]).trail_s == 2.5
    assert parser.parse_args(["run", "--trail-s", "all"]).trail_s == math.inf
    for bad in ("0", "-3", "soon", "inf", "nan"):
        with pytest.raises(SystemExit):
            parser.parse_args(["run", "--trail-s", bad])
        assert "--trail-s: expected a positive number of seconds or 'all'" in \
            capsys.readouterr().err
