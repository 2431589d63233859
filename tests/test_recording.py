"""Nothing lost: the recorder's MCAP file, readable after any crash (and by the mcap
library's and Rerun's readers), and replay-log's metrics equal to the evaluator's."""

import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import pytest

from mcap.reader import make_reader
from mcap.writer import Writer

from protocol import decode_estimates, decode_truth, estimates_origin, keys
from services.recording import MCAP_MAGIC, LogError, LogHeader, LogWriter, read_log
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
    path = tmp_path / "run.mcap"
    writer = LogWriter(path, HEADER)
    for i in range(4):
        writer.message(f"ommatidia/street-sparse/estimates/cam{i % 3 + 1}", bytes([i]) * 10)
    # killed before closing: no summary, no footer, and the last message half written
    whole = path.read_bytes()
    path.write_bytes(whole[:-5])
    assert len(list(read_log(path)[1])) == 3


def old_log(path, records):
    """A log of the earlier format: a msgpack stream, its header first."""
    with path.open("wb") as fh:
        for record in [{"log": "ommatidia", "version": 1, "site": "street-sparse",
                        "scene": "street-sparse", "policy": "greedy",
                        "static_baseline": False}, *records]:
            fh.write(msgpack.packb(record, use_bin_type=True))


def test_logs_of_the_earlier_format_still_read(tmp_path):
    path = tmp_path / "old.log"
    old_log(path, [{"k": "ommatidia/street-sparse/truth", "t": 0.5, "p": b"xy"}])
    header, messages = read_log(path)
    assert header == LogHeader("street-sparse", "street-sparse", "greedy", False)
    assert list(messages) == [("ommatidia/street-sparse/truth", 0.5, b"xy")]
    with path.open("ab") as fh:
        fh.write(b"\xc1" * 8)  # a byte msgpack never writes
    with pytest.raises(LogError, match="record 2 is damaged.*the 1 before it are readable"):
        list(read_log(path)[1])


def test_bad_logs_are_named_errors(tmp_path):
    with pytest.raises(LogError, match="cannot read the log"):
        read_log(tmp_path / "missing.log")
    (tmp_path / "empty.log").write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        read_log(tmp_path / "empty.log")
    (tmp_path / "other.log").write_bytes(msgpack.packb({"hello": 1}))
    with pytest.raises(LogError, match="not an ommatidia log"):
        read_log(tmp_path / "other.log")
    with (tmp_path / "foreign.mcap").open("wb") as fh:  # another program's MCAP
        foreign = Writer(fh)
        foreign.start(profile="ros2", library="elsewhere")
        foreign.finish()
    (tmp_path / "garbled.mcap").write_bytes(MCAP_MAGIC + b"\x01" + b"\xff" * 40)
    with pytest.raises(LogError, match="garbled.mcap: an MCAP file, but not an ommatidia"):
        read_log(tmp_path / "garbled.mcap")
    with pytest.raises(LogError, match="foreign.mcap: an MCAP file, but not an ommatidia"):
        read_log(tmp_path / "foreign.mcap")
    path = tmp_path / "damaged.mcap"
    writer = LogWriter(path, HEADER)
    for i in range(3):
        writer.message("ommatidia/street-sparse/truth", bytes([i]) * 10)
    with path.open("ab") as fh:
        fh.write(b"\x05" + (2**40).to_bytes(8, "little"))  # a message record of 1 TB
    with pytest.raises(LogError, match="after message 3 is damaged.*the 3 messages before"):
        list(read_log(path)[1])


def ommatidia(*args, **kw):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=300, **kw)


def test_up_records_a_log_whose_replay_gives_the_same_metrics(tmp_path):
    log, live, again = tmp_path / "run.mcap", tmp_path / "live.json", tmp_path / "again.json"
    done = ommatidia("up", "street-sparse", "--frames", "30", "--record", str(log),
                     "--json", str(live))
    assert done.returncode == 0, done.stderr[-2000:]
    replayed = ommatidia("replay-log", str(log), "--json", str(again))
    assert replayed.returncode == 0, replayed.stderr[-2000:]
    assert json.loads(again.read_text())["tracking"] == json.loads(live.read_text())["tracking"]
    # A finished recording is a whole MCAP file, for any MCAP reader: indexed, a schema
    # per channel, and the metrics the recorder scored itself.
    with log.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count > 30
        topics = {c.topic: c for c in summary.channels.values()}
        assert keys.truth("street-sparse") in topics
        for channel in topics.values():
            schema = summary.schemas[channel.schema_id]
            kind = keys.kind_of(channel.topic)
            assert channel.message_encoding == "msgpack" and schema.encoding == "jsonschema"
            assert channel.metadata["kind"] == kind
            if kind == "estimates":
                assert schema.name == "ommatidia.EstimatesMessage"
                assert {"x", "P", "global_ids"} <= json.loads(schema.data)["properties"].keys()
        for _, channel, message in reader.iter_messages(topics=[keys.estimates(
                "street-sparse", "cam2")]):
            assert decode_estimates(message.data).sender == "cam2"
        metrics = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(metrics["metrics"]["json"])["tracking"] == json.loads(
        live.read_text())["tracking"]
    assert metrics["ommatidia"]["site"] == "street-sparse"
    # Rerun's MCAP reader lists the same channels with their schemas
    import rerun.chunk
    info = rerun.chunk.McapReader(log).info()
    seen = {c.topic: c.schema.name for c in info.channels}
    assert seen == {t: summary.schemas[c.schema_id].name for t, c in topics.items()}


def truth_frames(log) -> int:
    """Ground-truth frames in a log being written (0 before its header is)."""
    try:
        return sum(keys.kind_of(k) == "truth" for k, _, _ in read_log(log)[1])
    except LogError:
        return 0


def test_killing_the_recorder_loses_at_most_the_last_frame(tmp_path):
    site = load_site("street-sparse")
    log = tmp_path / "killed.mcap"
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
