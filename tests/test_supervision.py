"""Faults: `up --restart` brings back a camera agent or the router killed with
SIGKILL mid-run; the others go on, the restarted camera takes up its people again, and
the run completes with metrics."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

FRAMES = 100


def children_of(pid: int) -> list[tuple[int, list[str]]]:
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            ppid = int(open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[1])
            cmd = open(f"/proc/{entry}/cmdline").read().split("\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            found.append((int(entry), cmd))
    return found


def run_and_kill(tmp_path, victim: str, *more: str) -> tuple[subprocess.Popen, str, dict]:
    """`up --restart` on street-sparse (with ``more`` flags) with ``victim`` SIGKILLed
    at frame 30: the process, what it said, and its JSON."""
    out = tmp_path / "run.json"
    up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "street-sparse",
                           "--frames", str(FRAMES), "--restart", "--deadline-ms", "100",
                           "--json", str(out), *more], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    said: list[str] = []
    reader = threading.Thread(target=lambda: said.extend(iter(lambda: up.stderr.read(64), "")),
                              daemon=True)
    reader.start()

    def frame() -> int:
        done = re.findall(rf"(\d+)/{FRAMES} frames", "".join(said[-20:]))
        return int(done[-1]) if done else -1

    try:
        give_up = time.monotonic() + 120
        while frame() < 30 and up.poll() is None and time.monotonic() < give_up:
            time.sleep(0.1)
        target = [pid for pid, cmd in children_of(up.pid)
                  if (cmd[3:4] == [victim])
                  or (cmd[3:4] in (["camera"], ["drone"]) and victim in cmd)]
        assert len(target) == 1, children_of(up.pid)
        os.kill(target[0], signal.SIGKILL)
        up.wait(240)
    finally:
        if up.poll() is None:
            up.kill()
    reader.join(5)
    return up, "".join(said), json.loads(out.read_text())


@pytest.mark.parametrize("victim", ["cam2", "router"])
def test_up_restarts_what_was_killed_and_completes_the_run(tmp_path, victim):
    up, text, summary = run_and_kill(tmp_path, victim)
    assert up.returncode == 0, text[-3000:]
    assert f"up: {victim} exited with code -9; restarting it" in text
    scores = summary["tracking"]
    # a camera's death costs only its own frames; the router's, the frame (or two) in
    # flight when it died, which reached nobody
    assert scores["ground_plane"]["num_frames"] >= (FRAMES if victim == "cam2" else FRAMES - 2)
    assert scores["ground_plane"]["mota"] > 85
    if victim == "cam2":  # it missed frames while down, then tracked again
        cam2 = scores["image_plane"]["per_camera"]["cam2"]
        assert 0 < cam2["fn"] and cam2["recall"] > 50


def test_a_dead_simulator_ends_the_run_with_the_metrics_of_what_was_seen(tmp_path):
    """The sim is not restarted (its world would start again from frame 0): `up` stops
    everything, and the evaluator scores the frames it had, marked interrupted."""
    up, text, summary = run_and_kill(tmp_path, "sim")
    assert up.returncode != 0 and "up: sim exited with code -9; stopping everything" in text
    assert summary["interrupted"] is True
    assert 25 <= summary["tracking"]["ground_plane"]["num_frames"] < FRAMES
    assert summary["tracking"]["ground_plane"]["mota"] > 85


def test_a_killed_drone_agent_is_restarted_and_flies_on(tmp_path):
    """SIGKILL drone1's agent in flight: the bridge holds its vehicle (the link is lost),
    the others go on without waiting for it, and the restarted agent takes the flying
    vehicle over again and reports to the end."""
    logs = tmp_path / "logs"
    up, text, summary = run_and_kill(tmp_path, "drone1", "--drones", "2", "--logs", str(logs))
    assert up.returncode == 0, text[-3000:]
    assert "up: drone1 exited with code -9; restarting it" in text
    assert not summary["interrupted"]
    assert summary["tracking"]["ground_plane"]["num_frames"] == FRAMES
    assert summary["tracking"]["ground_plane"]["mota"] > 85
    reported = summary["drones"]["frames_reported"]
    assert reported["drone2"] == FRAMES  # never waited on the dead one, never stalled
    assert 0 < reported["drone1"] < FRAMES  # down for a while
    # and back: the restarted agent took the flying vehicle over (how many frames it
    # then reports depends on how fast a loaded machine restarts it, so not asserted)
    said = (logs / "drone1.log").read_text()
    assert re.search(r"drone1: already flying at [\d.]+ m; taking over", said), said[-3000:]
