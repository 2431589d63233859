"""`ommatidia record` and `ommatidia replay-log`: nothing the mesh says is lost.

The recorder is a service: it subscribes to every key of its site and appends each
message, as it arrives, to a log file: the agents' tracker messages, estimates (with
their beliefs), belief evidence, poses and viewpoints, the ground truth and the
simulator's control, and at the end the metrics it scores from them.  The simulator's
sensor frames (the cameras' input, not an agent's output, and most of the bytes) are
left out.  `replay-log` scores a log again, with
the evaluator of `ommatidia evaluate`, so a recorded run gives the same numbers.

The file is a stream of msgpack maps, one per record, each written and flushed to the
operating system at once: killing the recorder (even with SIGKILL) loses nothing it had
written, and a record cut short by a crash mid-write is where reading stops, so the file
always stays readable up to its last whole record.  The first record says what the log
is: ``{"log": "ommatidia", "version": 1, "site": ..., "scene": ..., "policy": ...,
"static_baseline": ...}``; then ``{"k": key, "t": seconds since the start, "p": payload}``
per message; last, if the recorder ended cleanly, ``{"metrics": ...}``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack

from drone_agent.viewpoints import DEFAULT_POLICY
from protocol import ProtocolError, decode_control, keys
from sim_bridge.site import Site, load_site

from .evaluate import MeshEvaluator
from .mesh import MeshSettings, Stop, open_session, say
from .pipeline import RunRecord

LOG_VERSION = 1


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


class LogWriter:
    """Appends records to a log file, each flushed to the OS as soon as it is written."""

    def __init__(self, path: str | Path, header: LogHeader):
        self.path = Path(path)
        try:
            self.file = self.path.open("xb")  # never overwrite a log
        except FileExistsError:
            raise LogError(f"{self.path}: exists; a log is never overwritten") from None
        except OSError as err:
            raise LogError(f"{self.path}: cannot create the log: {err.strerror}") from None
        self.start = time.monotonic()
        self.records = 0
        self._lock = threading.Lock()  # Zenoh calls back on several threads
        self._append({"log": "ommatidia", "version": LOG_VERSION, "site": header.site,
                      "scene": header.scene, "policy": header.policy,
                      "static_baseline": header.static_baseline})

    def _append(self, record: dict) -> None:
        data = msgpack.packb(record, use_bin_type=True)
        with self._lock:
            self.file.write(data)
            self.file.flush()
            self.records += 1

    def message(self, key: str, payload: bytes) -> None:
        self._append({"k": str(key), "t": time.monotonic() - self.start, "p": payload})

    def metrics(self, metrics: dict) -> None:
        self._append({"metrics": metrics})

    def close(self) -> None:
        with self._lock:
            self.file.close()


def read_log(path: str | Path) -> tuple[LogHeader, Iterator[tuple[str, float, bytes]]]:
    """The header and the messages of a log, in the order they arrived; a record cut
    short at the end (the recorder died mid-write) ends the messages quietly."""
    path = Path(path)
    try:
        fh = path.open("rb")
    except OSError as err:
        raise LogError(f"{path}: cannot read the log: {err.strerror}") from None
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
        raise LogError(f"{path}: not an ommatidia log (no header)")
    if first.get("version") != LOG_VERSION:
        fh.close()
        raise LogError(f"{path}: log version {first.get('version')!r}, this build reads "
                       f"{LOG_VERSION}")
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


def replay_log(path: str | Path, site: Site | None = None) -> RunRecord:
    """The metrics of a recorded run, scored as `ommatidia evaluate` scores them; marked
    interrupted when the log stops before the sequence's end."""
    header, messages = read_log(path)
    site = site or header.load_site()
    if site.name != header.site:
        raise LogError(f"{path}: recorded on site {header.site!r}, not {site.name!r}")
    evaluator = MeshEvaluator(site, MeshSettings(),
                              policy="static" if header.static_baseline else header.policy)
    last = 0.0
    for key, at, payload in messages:
        evaluator.take(key, payload)
        last = at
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
