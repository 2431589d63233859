"""Hostile bytes for every decoder on the wire: hypothesis strategies, and the
benchmark that runs many cases (``ommatidia bench --fuzz N``).

Every decoder must answer anything with a message or one ``ProtocolError``; any other
exception is a crash.  The cases start from real messages of each kind (a few frames of
the street) and break them at every level: raw bytes (random, truncated, bit-flipped,
spliced, oversized), the msgpack map (a field dropped, added, or replaced by a value of
the wrong type, NaN / inf, huge, empty or deeply nested; another version or kind) and
the content (valid msgpack and types but absurd values: an information matrix or
covariance that is not positive semi-definite, colliding ids, frames from the far
future, wrong lengths).

Hypothesis is a test dependency (``.[test]``), imported only here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import msgpack
import numpy as np
import hypothesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import (MAX_MESSAGE_BYTES, BeliefMessage, ControlMessage, EstimatesMessage,
                      PoseMessage, ProtocolError, ViewpointMessage, decode, decode_belief,
                      decode_control, decode_estimates, decode_pose, decode_sensor,
                      decode_truth, decode_viewpoint, encode, encode_belief, encode_control,
                      encode_estimates, encode_pose, encode_sensor, encode_truth,
                      encode_viewpoint, estimates_origin)

#: Every decoder an agent or service runs on bytes from the network, by message kind.
DECODERS: dict[str, Callable[[bytes], object]] = {
    "tracker": decode, "sensor": decode_sensor, "truth": decode_truth,
    "estimates": decode_estimates, "estimates-origin": estimates_origin,
    "control": decode_control, "pose": decode_pose, "viewpoint": decode_viewpoint,
    "belief": decode_belief,
}


def seed_messages(frames: int = 3) -> dict[str, list[bytes]]:
    """Real encoded messages of every kind: ``frames`` frames of street-busy through
    the sensor model and the distributed tracker, plus control, pose, viewpoint and
    belief messages such as the agents send."""
    from camera_agent.manager import CameraTracker
    from sim_bridge.publisher import sensor_message, truth_message
    from sim_bridge.site import load_site
    from sim_bridge.world import World

    site = load_site("street-busy")
    world = World(site, 0, frames)
    trackers = {c: CameraTracker(c, site.tracker_config(), site.tracker_noise(),
                                 site.sensor.appearance_dim) for c in world.cameras}
    seeds: dict[str, list[bytes]] = {kind: [] for kind in DECODERS}
    for _ in range(frames):
        truth, sensed = world.step()
        seeds["truth"].append(encode_truth(truth_message(truth)))
        for c, s in sensed.items():
            seeds["sensor"].append(encode_sensor(sensor_message(s)))
            trackers[c].observe(truth.frame, truth.time, s.camera, s.boxes, s.depth, s.features)
        wire = {c: encode(t.outgoing()) for c, t in trackers.items()}
        seeds["tracker"] += wire.values()
        for c, t in trackers.items():
            t.fuse([decode(wire[n]) for n in site.neighbours_of(c)])
            est = t.estimates()
            seeds["estimates"].append(encode_estimates(EstimatesMessage(
                sender=c, frame=truth.frame, stamp=truth.time, cycle_ms=1.0, ids=est.ids,
                global_ids=est.global_ids, x=est.x, P=est.P, measured=est.measured,
                beliefs=np.full((len(est.ids), 2), 0.5))))
    seeds["estimates-origin"] = seeds["estimates"]
    seeds["control"] = [encode_control(ControlMessage(event="end", frames=500, seed=0))]
    seeds["pose"] = [encode_pose(PoseMessage(sender="drone1", time=1.5,
                                             position=np.array([5.0, 13.5, 10.0]), yaw_deg=90.0))]
    seeds["viewpoint"] = [encode_viewpoint(ViewpointMessage(
        drone="drone1", time=1.5, position=np.array([20.0, 3.0, 8.0]), yaw_deg=-45.0))]
    seeds["belief"] = [encode_belief(BeliefMessage(
        sender="drone1", frame=2, ids=np.array([7, 9, 11]),
        log_evidence=np.log(np.full((3, 6), 1 / 6))))]
    return seeds


# -- values and mutations -------------------------------------------------------------
#: msgpack carries integers in [-2**63, 2**64)
_WIRE_INTS = st.integers(-(2**63), 2**64 - 1)
_HUGE_INTS = st.sampled_from([2**63, -(2**63), 2**64 - 1, -1, 0, 2**31])
_ODD_FLOATS = st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, -0.0, 5e-324])
_LEAF = st.one_of(st.none(), st.booleans(), _WIRE_INTS, _HUGE_INTS, st.floats(),
                  _ODD_FLOATS, st.text(max_size=40), st.binary(max_size=300))
#: Anything msgpack can carry, nested (lists and maps of lists and maps...).
HOSTILE_VALUES = st.recursive(
    _LEAF, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                   st.dictionaries(st.text(max_size=4), inner, max_size=4)),
    max_leaves=20)


def _nested(depth: int) -> object:
    value: object = 0
    for _ in range(depth):
        value = [value]
    return value


def _wire_map(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


def _repack(wire: dict) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


@st.composite
def _raw_bytes(draw, seed: bytes) -> bytes:
    """Byte-level damage: random, truncated, flipped, spliced."""
    how = draw(st.sampled_from(["random", "truncate", "flip", "splice"]))
    if how == "random":
        return draw(st.binary(max_size=2000))
    if how == "truncate":
        return seed[:draw(st.integers(0, max(len(seed) - 1, 0)))]
    if how == "flip":
        data = bytearray(seed)
        for at in draw(st.lists(st.integers(0, len(seed) - 1), min_size=1, max_size=8)):
            data[at] ^= draw(st.integers(1, 255))
        return bytes(data)
    at = draw(st.integers(0, len(seed)))
    return seed[:at] + draw(st.binary(min_size=1, max_size=64)) + seed[at:]


@st.composite
def _map_damage(draw, seed: bytes) -> bytes:
    """Valid msgpack, broken message: a field dropped, added or replaced by a hostile
    value; another version or kind; nesting far deeper than any message."""
    wire = _wire_map(seed)
    keys = sorted(wire)
    how = draw(st.sampled_from(["replace", "drop", "add", "version", "kind", "deep"]))
    if how == "replace":
        wire[draw(st.sampled_from(keys))] = draw(HOSTILE_VALUES)
    elif how == "drop":
        del wire[draw(st.sampled_from(keys))]
    elif how == "add":
        wire[draw(st.text(min_size=1, max_size=6))] = draw(HOSTILE_VALUES)
    elif how == "version":
        wire["v"] = draw(st.one_of(_WIRE_INTS, HOSTILE_VALUES))
    elif how == "kind":
        wire["k"] = draw(st.one_of(st.sampled_from(sorted(DECODERS)), st.text(max_size=12)))
    else:
        wire[draw(st.sampled_from(keys))] = _nested(draw(st.integers(50, 500)))
    return _repack(wire)


@st.composite
def _absurd_content(draw, seed: bytes) -> bytes:
    """Right types, absurd values: one blob's numbers replaced (NaN, inf, huge, a matrix
    with a negative eigenvalue, repeated ids), its length changed, or a frame / time far
    in the future."""
    wire = _wire_map(seed)
    blobs = sorted(k for k, v in wire.items() if isinstance(v, bytes) and len(v))
    numbers = sorted(k for k, v in wire.items() if type(v) in (int, float) and k != "v")
    how = draw(st.sampled_from(["values", "length", "future", "negative-definite", "repeat"]))
    if how == "future" and numbers:
        key = draw(st.sampled_from(numbers))
        wire[key] = type(wire[key])(draw(st.sampled_from([2**62, 10**12, 1e18])))
        return _repack(wire)
    if not blobs:
        return _repack(wire)
    key = draw(st.sampled_from(blobs))
    blob = bytearray(wire[key])
    if how == "length":
        cut = draw(st.integers(1, min(len(blob), 64)))
        wire[key] = bytes(blob[:-cut]) if draw(st.booleans()) else bytes(blob) + bytes(cut)
    elif how == "repeat" and len(blob) >= 16:
        wire[key] = bytes(blob[:8]) * (len(blob) // 8) + bytes(blob[len(blob) // 8 * 8:])
    elif how == "negative-definite" and len(blob) % 8 == 0:
        # a symmetric matrix's diagonal entry made negative, in float32 or float64 alike
        values = np.frombuffer(bytes(blob), dtype="<f8" if key in {"P", "R"} else "<f4").copy()
        values[:: max(len(values) // 4, 1)] = -draw(st.floats(1e-3, 1e6))
        wire[key] = values.tobytes()
    else:
        width = draw(st.sampled_from([4, 8]))
        odd = draw(st.sampled_from([np.nan, np.inf, -np.inf, 3e38, 1e300]))
        values = np.frombuffer(bytes(blob[: len(blob) // width * width]),
                               dtype="<f4" if width == 4 else "<f8").copy()
        if len(values):
            with np.errstate(over="ignore"):  # 1e300 as float32 is inf: meant
                values[draw(st.integers(0, len(values) - 1))] = odd
            wire[key] = values.tobytes() + bytes(blob[len(values) * width:])
    return _repack(wire)


def hostile(seed: bytes) -> st.SearchStrategy[bytes]:
    """Every kind of damage to one real message."""
    return st.one_of(_raw_bytes(seed), _map_damage(seed), _absurd_content(seed))


# -- the check ------------------------------------------------------------------------
class DecoderCrash(AssertionError):
    """A decoder raised something other than ``ProtocolError``."""


def answer(decoder: Callable[[bytes], object], data: bytes) -> bool:
    """True when ``decoder`` accepts ``data``, False when it rejects it with a
    ``ProtocolError``; any other exception is a :class:`DecoderCrash`."""
    try:
        decoder(data)
    except ProtocolError:
        return False
    except Exception as exc:  # the very thing this module hunts for
        raise DecoderCrash(f"{decoder.__name__} raised {type(exc).__name__}: {exc} "
                           f"on {len(data)} bytes {data[:80]!r}") from exc
    return True


def oversized() -> bytes:
    """A message one byte over the decoders' size limit."""
    return bytes(MAX_MESSAGE_BYTES + 1)


@dataclass
class FuzzTally:
    """Cases run per decoder and how they ended."""

    accepted: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    crashes: list[str] = field(default_factory=list)

    def count(self, kind: str, ok: bool) -> None:
        book = self.accepted if ok else self.rejected
        book[kind] = book.get(kind, 0) + 1

    @property
    def cases(self) -> int:
        return sum(self.accepted.values()) + sum(self.rejected.values()) + len(self.crashes)


def run_fuzz(cases: int, seed: int = 0, progress: Callable[[int, int], None] | None = None
             ) -> FuzzTally:
    """About ``cases`` hostile messages spread over every decoder (hypothesis, with a
    fixed seed so a run repeats); crashes are collected, not raised."""
    seeds = seed_messages()
    tally = FuzzTally()
    per_kind = max(cases // len(DECODERS), 1)
    total, done = per_kind * len(DECODERS), [0]
    for kind, decoder in DECODERS.items():
        @hypothesis.seed(seed)
        @settings(max_examples=per_kind, database=None, deadline=None,
                  suppress_health_check=list(HealthCheck))
        # seeds by index: a failure's report then names a number, not 30 kB of bytes
        @given(data=st.integers(0, len(seeds[kind]) - 1).flatmap(
            lambda i, real=seeds[kind]: hostile(real[i])))
        def one(data: bytes) -> None:
            try:
                tally.count(kind, answer(decoder, data))
            except DecoderCrash as crash:
                tally.crashes.append(f"{kind}: {crash}")
            done[0] += 1
            if progress is not None:
                progress(done[0], total)

        one()
        tally.count(kind, answer(decoder, oversized()))
    return tally


def fuzz_report(cases: int = 100_000, progress: Callable[[int, int], None] | None = None
                ) -> str:
    """The benchmark's table: cases per decoder, accepted and rejected, and every crash
    (the first 20)."""
    start = time.perf_counter()
    tally = run_fuzz(cases, progress=progress)
    lines = [f"protocol fuzzing: {tally.cases} hostile messages over {len(DECODERS)} decoders "
             f"in {time.perf_counter() - start:.0f} s, {len(tally.crashes)} crashes",
             f"{'decoder':>18s} {'accepted':>9s} {'rejected':>9s}"]
    for kind in DECODERS:
        lines.append(f"{kind:>18s} {tally.accepted.get(kind, 0):9d} "
                     f"{tally.rejected.get(kind, 0):9d}")
    lines += tally.crashes[:20]
    return "\n".join(lines)
