"""Injected transport faults: what --loss and --delay-ms do to the messages
between agents, and a run over processes that survives half of them lost."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from services.mesh import FaultyPublisher, LinkFaults, MeshError


class Recorder:
    def __init__(self):
        self.got, self.undeclared = [], False

    def put(self, data):
        self.got.append((time.monotonic(), data))

    def undeclare(self):
        self.undeclared = True


def test_loss_drops_about_that_fraction_and_repeats_by_sender():
    runs = []
    for _ in range(2):
        sink = Recorder()
        link = FaultyPublisher(sink, LinkFaults(loss=0.3), "cam2")
        for i in range(4000):
            link.put(i.to_bytes(2, "big"))
        runs.append([d for _, d in sink.got])
        assert link.lost + len(sink.got) == 4000
    assert runs[0] == runs[1]  # the same sender loses the same messages
    assert 0.27 < 1 - len(runs[0]) / 4000 < 0.33
    other = Recorder()
    link = FaultyPublisher(other, LinkFaults(loss=0.3), "cam3")
    for i in range(4000):
        link.put(i.to_bytes(2, "big"))
    assert [d for _, d in other.got] != runs[0]


def test_delay_delivers_in_order_and_never_early():
    sink = Recorder()
    link = FaultyPublisher(sink, LinkFaults(delay_ms=80.0), "cam1")
    sent = []
    for i in range(5):
        sent.append(time.monotonic())
        link.put(bytes([i]))
        time.sleep(0.01)
    deadline = time.monotonic() + 5.0
    while len(sink.got) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [d for _, d in sink.got] == [bytes([i]) for i in range(5)]
    assert all(t - s >= 0.08 for (t, _), s in zip(sink.got, sent))
    link.undeclare()
    assert sink.undeclared and threading.active_count() < 50


def test_jitter_varies_the_delay_never_below_zero_and_may_reorder():
    sink = Recorder()
    faults = LinkFaults(delay_ms=20.0, jitter_ms=30.0)
    rng = np.random.default_rng(0)
    delays = [faults.delay_s(rng) for _ in range(2000)]
    assert min(delays) == 0.0 and 0.015 < np.mean(delays) < 0.035 and np.std(delays) > 0.01
    link = FaultyPublisher(sink, faults, "cam1")
    sent = {}
    for i in range(40):
        sent[bytes([i])] = time.monotonic()
        link.put(bytes([i]))
        time.sleep(0.002)
    deadline = time.monotonic() + 5.0
    while len(sink.got) < 40 and time.monotonic() < deadline:
        time.sleep(0.01)
    got = [d for _, d in sink.got]
    assert sorted(got) == sorted(sent) and got != sorted(got)  # all of them, not in order
    assert all(t >= sent[d] for t, d in sink.got)
    link.undeclare()


def test_no_faults_is_the_plain_publisher_and_bad_values_are_named():
    assert not LinkFaults() and LinkFaults().args() == []
    assert LinkFaults(0.1, 50.0).args() == ["--loss", "0.1", "--delay-ms", "50.0"]
    assert LinkFaults(0, 50.0, 10.0).args()[-2:] == ["--jitter-ms", "10.0"]
    with pytest.raises(MeshError, match="--jitter-ms must be in"):
        LinkFaults(jitter_ms=-1)
    with pytest.raises(MeshError, match="--loss must be in"):
        LinkFaults(loss=1.5)
    with pytest.raises(MeshError, match="--delay-ms must be in"):
        LinkFaults(delay_ms=-1)


def test_up_with_half_the_messages_lost_completes_and_still_tracks(tmp_path):
    out = tmp_path / "lossy.json"
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "street-sparse", "--frames", "40",
         "--deadline-ms", "100", "--loss", "0.5", "--json", str(out)],
        capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    scores = json.loads(out.read_text())["tracking"]
    assert scores["ground_plane"]["num_frames"] == 40
    assert scores["ground_plane"]["mota"] > 50
