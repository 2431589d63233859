"""`ommatidia record` and `ommatidia replay-log`: nothing the mesh says is lost.

The recorder is a service: it subscribes to every key of its site and appends each
message, as it arrives, to an MCAP file (https://mcap.dev, the robotics log format that
Foxglove, Rerun and ROS 2 read): the agents' tracker messages, estimates (with their
beliefs), belief evidence, poses and viewpoints, the ground truth and the simulator's
control, and at the end the metrics it scores from them.  The simulator's sensor frames
(the cameras' input, not an agent's output, and most of the bytes) are left out.
`replay-log` scores a recording again, with the evaluator of `ommatidia evaluate`, so a
recorded run gives the same numbers.

Layout: one MCAP channel per key (its topic), with the schema of the key's message
kind: ``ommatidia.<Kind>`` in encoding ``jsonschema``, the JSON Schema of the decoded
message's fields (the pydantic models of ``protocol``), its wire schema version in the
channel's metadata.  Each message's data are its wire bytes exactly as they came
(message encoding ``msgpack``, laid out as ``protocol/codec.py`` says), so that a replay
decodes what the agents decoded; log and publish times are the recorder's wall clock at
arrival, in nanoseconds.  A metadata record ``ommatidia`` says what was recorded (site,
scene, policy, static baseline); one named ``metrics`` (the JSON in its ``json`` entry)
is the recorder's own score, written when it ended cleanly.

Why messages are not chunked: the recorder writes each one through to the operating
system as it comes, so killing it (even with SIGKILL) loses nothing it had written; a
killed recorder leaves no summary or footer, and a record cut short mid-write is where
reading stops, so the file stays readable up to its last whole message (the ``mcap``
stream reader reads it; its indexed readers want the footer of a finished file).

Logs of the earlier format (a msgpack stream, ``{"log": "ommatidia", "version": 1}``
first) are still read, told apart by MCAP's magic bytes.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import msgpack
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from drone_agent.viewpoints import DEFAULT_POLICY
from protocol import (SCHEMA_VERSION, BeliefMessage, ControlMessage, EstimatesMessage,
                      PoseMessage, ProtocolError, SensorMessage, TrackerMessage, TruthMessage,
                      ViewpointMessage, decode_control, keys)
from sim_bridge.site import Site, load_site

from .evaluate import MeshEvaluator
from .mesh import MeshSettings, Stop, open_session, say
from .pipeline import RunRecord

MCAP_MAGIC = b"\x89MCAP0\r\n"
OLD_LOG_VERSION = 1
"""The msgpack-stream log of earlier builds, still read."""
MESSAGE_KINDS = {"sensor": SensorMessage, "tracks": TrackerMessage,
                 "estimates": EstimatesMessage, "truth": TruthMessage,
                 "control": ControlMessage, "pose": PoseMessage,
                 "viewpoint": ViewpointMessage, "belief": BeliefMessage}
"""The message each key kind carries (``protocol.keys``), whose schema its channel has."""


class LogError(ValueError):
    """A log file that cannot be read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class LogHeader:
    site: str
    scene: str
    policy: str = DEFAULT_POLICY
    static_baseline: bool = False

    def load_site(self) -> Site:
        site = load_site(self.scene)
        return site.static_baseline() if self.static_baseline else site

    def as_metadata(self) -> dict[str, str]:
        """MCAP metadata are strings."""
        return {"site": self.site, "scene": self.scene, "policy": self.policy,
                "static_baseline": json.dumps(self.static_baseline)}


@cache
def channel_schema(kind: str) -> tuple[str, bytes]:
    """The schema name and JSON Schema of a key kind's message; a kind this build does
    not know gets a schema that says so (its bytes are kept all the same)."""
    model = MESSAGE_KINDS.get(kind)
    if model is None:
        return "ommatidia.Unknown", json.dumps(
            {"description": f"messages of key kind {kind!r}, unknown to this build"}).encode()
    schema = model.model_json_schema() | {
        "$comment": f"the decoded message; on the wire msgpack, schema version "
                    f"{SCHEMA_VERSION}, laid out as protocol/codec.py of ommatidia says"}
    return f"ommatidia.{model.__name__}", json.dumps(schema).encode()


class LogWriter:
    """Appends messages to an MCAP file, each written through to the OS at once."""

    def __init__(self, path: str | Path, header: LogHeader):
        self.path = Path(path)
        try:
            self.file = self.path.open("xb")  # never overwrite a log
        except FileExistsError:
            raise LogError(f"{self.path}: exists; a log is never overwritten") from None
        except OSError as err:
            raise LogError(f"{self.path}: cannot create the log: {err.strerror}") from None
        self.start_ns = time.time_ns()
        self.records = 0
        self._lock = threading.Lock()  # Zenoh calls back on several threads
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._writer = Writer(self.file, use_chunking=False)
        self._writer.start(profile="", library="ommatidia")
        self._writer.add_metadata("ommatidia", header.as_metadata())
        self.file.flush()

    def _channel(self, key: str) -> int:
        if key not in self._channels:
            kind = keys.kind_of(key)
            if kind not in self._schemas:
                name, data = channel_schema(kind)
                self._schemas[kind] = self._writer.register_schema(name, "jsonschema", data)
            self._channels[key] = self._writer.register_channel(
                key, "msgpack", self._schemas[kind],
                {"kind": kind, "schema_version": str(SCHEMA_VERSION)})
        return self._channels[key]

    def message(self, key: str, payload: bytes) -> None:
        now = time.time_ns()
        with self._lock:
            self._writer.add_message(self._channel(str(key)), log_time=now, data=payload,
                                     publish_time=now, sequence=self.records)
            self.file.flush()
            self.records += 1

    def metrics(self, metrics: dict) -> None:
        with self._lock:
            self._writer.add_metadata("metrics", {"json": json.dumps(metrics)})
            self.file.flush()

    def close(self) -> None:
        with self._lock:
            if not self.file.closed:
                self._writer.finish()  # summary and footer: indexed readers want them
                self.file.close()


def read_log(path: str | Path) -> tuple[LogHeader, Iterator[tuple[str, float, bytes]]]:
    """The header and the messages (key, seconds since the first, payload) of a
    recording, in the order they arrived; one cut short at the end (the recorder died
    mid-write) ends the messages quietly."""
    path = Path(path)
    try:
        fh = path.open("rb")
    except OSError as err:
        raise LogError(f"{path}: cannot read the log: {err.strerror}") from None
    start = fh.read(len(MCAP_MAGIC))
    fh.seek(0)
    if start == MCAP_MAGIC:
        return _read_mcap(path, fh)
    return _read_old_log(path, fh)


def _read_mcap(path: Path, fh) -> tuple[LogHeader, Iterator[tuple[str, float, bytes]]]:
    records = StreamReader(fh).records
    header = None
    try:
        for record in records:
            if isinstance(record, Metadata) and record.name == "ommatidia":
                header = record.metadata
                break
    except (EndOfFile, McapError):
        pass
    except Exception as err:  # the reader raises many types for garbage
        fh.close()
        raise LogError(f"{path}: damaged before its header ({type(err).__name__})") from None
    if header is None or not {"site", "scene", "policy", "static_baseline"} <= header.keys():
        fh.close()
        raise LogError(f"{path}: an MCAP file, but not an ommatidia recording (no "
                       "'ommatidia' metadata before its messages)")
    log_header = LogHeader(header["site"], header["scene"], header["policy"],
                           json.loads(header["static_baseline"]))

    def messages() -> Iterator[tuple[str, float, bytes]]:
        topics: dict[int, str] = {}
        first: int | None = None
        at = 0
        with fh:
            try:
                for record in records:
                    if isinstance(record, Channel):
                        topics[record.id] = record.topic
                    elif isinstance(record, Message) and record.channel_id in topics:
                        first = record.log_time if first is None else first
                        at += 1
                        yield topics[record.channel_id], (record.log_time - first) / 1e9, \
                            record.data
            except EndOfFile:
                return  # the end, or a record cut short: what came before stands
            except Exception as err:
                raise LogError(f"{path}: the record after message {at} is damaged "
                               f"({type(err).__name__}); the {at} messages before it are "
                               "readable") from None

    return log_header, messages()


def _read_old_log(path: Path, fh) -> tuple[LogHeader, Iterator[tuple[str, float, bytes]]]:
    """The msgpack-stream log of earlier builds."""
    unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=64 * 1024 * 1024)
    try:
        first = unpacker.unpack()
    except msgpack.OutOfData:
        fh.close()
        raise LogError(f"{path}: empty, or not even a whole header") from None
    except Exception as err:  # msgpack raises many types for garbage
        fh.close()
        raise LogError(f"{path}: not an ommatidia log ({type(err).__name__})") from None
    if not (isinstance(first, dict) and first.get("log") == "ommatidia"):
        fh.close()
        raise LogError(f"{path}: not an ommatidia log (neither MCAP nor the older format)")
    if first.get("version") != OLD_LOG_VERSION:
        fh.close()
        raise LogError(f"{path}: log version {first.get('version')!r}, this build reads "
                       f"MCAP and version {OLD_LOG_VERSION}")
    header = LogHeader(str(first["site"]), str(first["scene"]), str(first["policy"]),
                       bool(first["static_baseline"]))

    def messages() -> Iterator[tuple[str, float, bytes]]:
        with fh:
            at = 0
            while True:
                try:
                    record = unpacker.unpack()
                except msgpack.OutOfData:
                    return  # the end, or a record cut short: what came before stands
                except Exception as err:
                    raise LogError(f"{path}: record {at + 1} is damaged "
                                   f"({type(err).__name__}); the {at} before it are "
                                   "readable") from None
                at += 1
                if isinstance(record, dict) and {"k", "t", "p"} <= record.keys():
                    yield record["k"], record["t"], record["p"]

    return header, messages()
def replay_log(path: str | Path, site: Site | None = None,
               view: Callable[[Site], object] | None = None) -> RunRecord:
    """The metrics of a recorded run, scored as `ommatidia evaluate` scores them; marked
    interrupted when the log stops before the sequence's end.  ``view``: makes, from the
    recording's site, a :class:`services.view.MeshView` shown every message too, as if
    it had listened live."""
    header, messages = read_log(path)
    site = site or header.load_site()
    if site.name != header.site:
        raise LogError(f"{path}: recorded on site {header.site!r}, not {site.name!r}")
    view = view(site) if view is not None else None
    evaluator = MeshEvaluator(site, MeshSettings(),
                              policy="static" if header.static_baseline else header.policy)
    last = 0.0
    for key, at, payload in messages:
        evaluator.take(key, payload)
        if view is not None:
            view.take(key, payload)
        last = at
    if view is not None:
        view.flush()
    return evaluator.scored(last)


class Recorder:
    """The recording service: every message of the site into a :class:`LogWriter`."""

    def __init__(self, site: Site, settings: MeshSettings, writer: LogWriter):
        self.site, self.settings, self.writer = site, settings, writer
        self.ended = threading.Event()

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        if keys.kind_of(key) == "sensor":
            return  # the simulator's input to the cameras, not an agent's output
        payload = sample.payload.to_bytes()
        self.writer.message(key, payload)
        if keys.kind_of(key) == "control":
            try:
                if decode_control(payload).event == "end":
                    self.ended.set()
            except ProtocolError:
                pass  # recorded as it came; the evaluator counts it when replayed

    def run(self, stop: Stop | None = None, grace_s: float = 3.0) -> None:
        """Record until the sequence's end message (and ``grace_s`` after it, for the
        last reports) or ``stop``."""
        stop = stop or Stop()
        session = open_session(self.settings)
        try:
            sub = session.declare_subscriber(keys.everything(self.site.name), self._on_sample)
            token = session.liveliness().declare_token(keys.agent(self.site.name, "recorder"))
            say(f"recorder: writing {self.writer.path}")
            while not stop and not self.ended.wait(0.2):
                pass
            if self.ended.is_set():
                stop.wait(grace_s)
            token.undeclare()
            sub.undeclare()
        finally:
            session.close()


def record(site: Site, header: LogHeader, settings: MeshSettings, path: str | Path,
           stop: Stop | None = None) -> RunRecord:
    """`ommatidia record`: record the run, then score the log and append the metrics."""
    writer = LogWriter(path, header)
    try:
        Recorder(site, settings, writer).run(stop)
        rec = replay_log(path, site)
        # through JSON: plain types only (the summary's numbers may be numpy's)
        writer.metrics(json.loads(json.dumps(rec.summary(), default=float)))
    finally:
        writer.close()
    return rec
