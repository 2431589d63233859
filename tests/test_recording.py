"""Nothing lost: the recorder's append-only log, readable after any crash, and
replay-log's metrics equal to the evaluator's."""

import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import pytest

from protocol import decode_truth, estimates_origin, keys
from services.recording import LogError, LogHeader, LogWriter, read_log
from services.up import LocalMesh
from sim_bridge.site import load_site

HEADER = LogHeader("street-sparse", "street-sparse")


def write_log(path, count):
    writer = LogWriter(path, HEADER)
    for i in range(count):
        writer.message(f"ommatidia/street-sparse/estimates/cam{i % 3 + 1}", bytes([i]) * 10)
    writer.close()


def test_a_log_reads_back_in_order_and_is_never_overwritten(tmp_path):
    path = tmp_path / "run.log"
    write_log(path, 5)
    header, messages = read_log(path)
    assert header == HEADER
    got = list(messages)
    assert [p for _, _, p in got] == [bytes([i]) * 10 for i in range(5)]
    assert [k for k, _, _ in got][:2] == ["ommatidia/street-sparse/estimates/cam1",
                                          "ommatidia/street-sparse/estimates/cam2"]
    assert all(a <= b for (_, a, _), (_, b, _) in zip(got, got[1:]))
    with pytest.raises(LogError, match="exists; a log is never overwritten"):
        LogWriter(path, HEADER)


def test_a_record_cut_short_by_a_crash_ends_the_log_quietly(tmp_path):
    path = tmp_path / "run.log"
    write_log(path, 4)
    whole = path.read_bytes()
    path.write_bytes(whole[:-5])  # the recorder died while writing its last record
    assert len(list(read_log(path)[1])) == 3


def test_bad_logs_are_named_errors(tmp_path):
    with pytest.raises(LogError, match="cannot read the log"):
        read_log(tmp_path / "missing.log")
    (tmp_path / "empty.log").write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        read_log(tmp_path / "empty.log")
    (tmp_path / "other.log").write_bytes(msgpack.packb({"hello": 1}))
    with pytest.raises(LogError, match="not an ommatidia log"):
        read_log(tmp_path / "other.log")
    path = tmp_path / "damaged.log"
    write_log(path, 3)
    with path.open("ab") as fh:
        fh.write(b"\xc1" * 8)  # a byte msgpack never writes
    with pytest.raises(LogError, match="record 4 is damaged.*the 3 before it are readable"):
        list(read_log(path)[1])


def ommatidia(*args, **kw):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=300, **kw)


def test_up_records_a_log_whose_replay_gives_the_same_metrics(tmp_path):
    log, live, again = tmp_path / "run.log", tmp_path / "live.json", tmp_path / "again.json"
    done = ommatidia("up", "street-sparse", "--frames", "30", "--record", str(log),
                     "--json", str(live))
    assert done.returncode == 0, done.stderr[-2000:]
    replayed = ommatidia("replay-log", str(log), "--json", str(again))
    assert replayed.returncode == 0, replayed.stderr[-2000:]
    assert json.loads(again.read_text())["tracking"] == json.loads(live.read_text())["tracking"]
    # the recorder appended the metrics it scored itself
    with log.open("rb") as fh:
        last = list(msgpack.Unpacker(fh, raw=False))[-1]
    assert last["metrics"]["tracking"] == json.loads(live.read_text())["tracking"]


def truth_frames(log) -> int:
    """Ground-truth frames in a log being written (0 before its header is)."""
    try:
        return sum(keys.kind_of(k) == "truth" for k, _, _ in read_log(log)[1])
    except LogError:
        return 0


def test_killing_the_recorder_loses_at_most_the_last_frame(tmp_path):
    site = load_site("street-sparse")
    log = tmp_path / "killed.log"
    mesh = LocalMesh()
    try:
        assert mesh.start_router() is not None
        mesh.start("evaluator", "evaluate", "street-sparse", "--quiet")
        for cam in site.cameras:
            mesh.start(cam.id, "camera", "street-sparse", "--id", cam.id)
        recorder = mesh.start("recorder", "record", "street-sparse", "--out", str(log))
        sim = mesh.start("sim", "sim", "street-sparse", "--no-drones", "--frames", "120",
                         "--wait-for", "recorder")
        give_up = time.monotonic() + 120
        while time.monotonic() < give_up and truth_frames(log) < 30:
            time.sleep(0.1)
        os.kill(recorder.proc.pid, signal.SIGKILL)
        recorder.proc.wait(10)
        sim.proc.wait(120)  # the run goes on without it
    finally:
        mesh.stop()
    header, messages = read_log(log)
    truth, reports = set(), {}
    for key, _, payload in messages:
        kind = keys.kind_of(key)
        if kind == "truth":
            truth.add(decode_truth(payload).frame)
        elif kind == "estimates":
            sender, frame = estimates_origin(payload)
            reports.setdefault(frame, set()).add(sender)
    whole = {k for k in truth if reports.get(k) == {"cam1", "cam2", "cam3"}}
    assert header.site == "street-sparse" and 10 < len(truth) < 120
    assert len(whole) >= len(truth) - 1  # every frame but perhaps the one in flight
    replayed = ommatidia("replay-log", str(log))
    assert replayed.returncode == 130  # scored, and marked as cut short
    assert "interrupted: the scores below cover the first" in replayed.stderr
