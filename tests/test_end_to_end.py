"""End to end: the whole pipeline on street-busy against the targets of the README, on seeds
held out from its tuning, and the `ommatidia run` command as a user runs it."""

import functools
import json
import subprocess
import sys

import pytest

from services.pipeline import run_scene
from sim_bridge.site import load_site

#: Seeds the thresholds are checked on: the trackers were tuned and developed on seeds
#: 0-4 (the README's tables), so these are runs they have never seen.
HELD_OUT_SEEDS = (5, 6, 7)


@functools.cache
def street_busy_runs(seed: int) -> dict:
    """The three modes on street-busy ``seed`` (500 frames), once per test session."""
    site = load_site("street-busy")
    return {mode: run_scene(site, mode, seed=seed) for mode in
            ("collaborative", "single-view", "centralized")}


@pytest.mark.parametrize("seed", HELD_OUT_SEEDS)
def test_collaborative_clears_image_plane_thresholds(seed):
    median = street_busy_runs(seed)["collaborative"].metrics["image_plane"]["median"]
    assert median["mota"] >= 90.0
    assert median["idf1"] >= 85.0


def test_collaboration_beats_single_view_on_identity():
    # +10 IDF1 on average over the held-out seeds, and a clear gain on each: one seed
    # alone sits on the line (seed 6: +10.0 measured, +9.4 before velocity was left to
    # the filter), where a camera already keeps most identities by itself.
    gains = []
    for seed in HELD_OUT_SEEDS:
        runs = street_busy_runs(seed)
        gains.append(runs["collaborative"].metrics["image_plane"]["median"]["idf1"]
                     - runs["single-view"].metrics["image_plane"]["median"]["idf1"])
    assert sum(gains) / len(gains) >= 10.0, gains
    assert min(gains) >= 5.0, gains


@pytest.mark.parametrize("seed", HELD_OUT_SEEDS)
def test_distributed_ground_plane_close_to_centralized(seed):
    runs = street_busy_runs(seed)
    dist = runs["collaborative"].metrics["ground_plane"]
    cent = runs["centralized"].metrics["ground_plane"]
    assert dist["mota"] >= 0.95 * cent["mota"]
    assert dist["idf1"] >= 0.95 * cent["idf1"]


@pytest.mark.parametrize("seed", HELD_OUT_SEEDS)
def test_messages_are_compact(seed):
    # 7 + 7 + 28 float32 values and a few ids per tracker; appearance only when new.
    assert street_busy_runs(seed)["collaborative"].message_bytes["bytes_per_tracker"] < 1000


def _ommatidia(*args, cwd):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_cli_run_writes_json_exports_and_plot(tmp_path):
    out = tmp_path / "out"
    res = _ommatidia("run", "street-sparse", "--frames", "40", "--seed", "3",
                     "--json", str(tmp_path / "m.json"), "--out", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "median (image)" in res.stdout
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["scene"] == "street-sparse" and data["mode"] == "collaborative"
    assert data["seed"] == 3 and data["frames"] == 40
    for key in ("mota", "idf1", "motp"):
        assert key in data["tracking"]["image_plane"]["median"]
        assert key in data["tracking"]["ground_plane"]
    assert set(data["tracking"]["image_plane"]["per_camera"]) == {"cam1", "cam2", "cam3"}
    assert "camera_cycle" in data["timing_ms"]
    for cam in ("cam1", "cam2", "cam3"):
        assert (out / f"{cam}_tracks.txt").stat().st_size > 0
        assert (out / f"{cam}_gt.txt").stat().st_size > 0
    assert (out / "network_tracks.csv").read_text().startswith("frame,id,x,y")
    assert (out / "street-sparse_collaborative_seed3.png").stat().st_size > 10_000


def test_cli_bad_site_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "mine.toml"
    bad.write_text('base = "street"\n[[cameras]]\nid = "x"\nposition = [0, 0]\n'
                   'yaw_deg = 0\npitch_deg = 10\n')
    res = _ommatidia("run", str(bad), "--frames", "5", cwd=tmp_path)
    assert res.returncode == 2
    assert "mine.toml" in res.stderr and "position" in res.stderr
    assert "Traceback" not in res.stderr
    res = _ommatidia("run", str(tmp_path / "missing.toml"), cwd=tmp_path)
    assert res.returncode == 2 and "missing.toml" in res.stderr


def test_ctrl_c_keeps_and_scores_what_was_collected(tmp_path):
    import re
    import signal
    import threading
    import time
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "run", "street-crowd",
                             "--json", str(tmp_path / "m.json"), "--plot", "none"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    # Ctrl-C once the sequence is running (its progress bar is out): how long the start
    # takes depends on the machine's load, so no fixed sleep
    said: list[str] = []
    reader = threading.Thread(target=lambda: said.extend(iter(lambda: proc.stderr.read(32), "")),
                              daemon=True)
    reader.start()
    give_up = time.monotonic() + 120
    while (not re.search(r" [1-9]\d*/500 frames", "".join(said))
           and proc.poll() is None and time.monotonic() < give_up):
        time.sleep(0.05)
    time.sleep(1.0)  # a few frames more
    proc.send_signal(signal.SIGINT)
    proc.wait(120)
    reader.join(10)
    err = "".join(said)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["interrupted"] is True
    assert 0 < data["frames"] < 500
    assert data["tracking"]["image_plane"]["median"]["mota"] > 0
