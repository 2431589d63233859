"""Faults (issue 6): `up --restart` brings back a camera agent or the router killed with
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


@pytest.mark.parametrize("victim", ["cam2", "router"])
def test_up_restarts_what_was_killed_and_completes_the_run(tmp_path, victim):
    out = tmp_path / "run.json"
    up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "street-sparse",
                           "--frames", str(FRAMES), "--restart", "--deadline-ms", "100",
                           "--json", str(out)], stdout=subprocess.PIPE,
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
                  if (victim == "router" and cmd[3:4] == ["router"])
                  or (cmd[3:4] == ["camera"] and victim in cmd)]
        assert len(target) == 1, children_of(up.pid)
        os.kill(target[0], signal.SIGKILL)
        up.wait(240)
    finally:
        if up.poll() is None:
            up.kill()
    reader.join(5)
    text = "".join(said)
    assert up.returncode == 0, text[-3000:]
    assert f"up: {victim} exited with code -9; restarting it" in text
    scores = json.loads(out.read_text())["tracking"]
    # a camera's death costs only its own frames; the router's, the frame (or two) in
    # flight when it died, which reached nobody
    assert scores["ground_plane"]["num_frames"] >= (FRAMES if victim == "cam2" else FRAMES - 2)
    assert scores["ground_plane"]["mota"] > 85
    if victim == "cam2":  # it missed frames while down, then tracked again
        cam2 = scores["image_plane"]["per_camera"]["cam2"]
        assert 0 < cam2["fn"] and cam2["recall"] > 50
