"""Tests of the tracker message model and its msgpack wire format."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from protocol import (
    MAX_MESSAGE_BYTES,
    SCHEMA_VERSION,
    STATE_DIM,
    UPPER_SIZE,
    ProtocolError,
    TrackerMessage,
    as_json_bytes,
    decode,
    encode,
    symmetric_from_upper,
    upper_triangle,
)


def make_message(
    n: int, seed: int = 0, *, lookup: bool = True, appearance_dim: int | None = 512
) -> TrackerMessage:
    """A realistic message: float64 inputs (as a filter would hold them), information
    matrices built as H^T R^-1 H, look-up tables and galleries for some trackers."""
    rng = np.random.default_rng(seed)
    ids = rng.choice(10_000, size=n, replace=False)
    h = rng.normal(size=(n, 4, STATE_DIM))
    r_inv = np.diag([1 / 25.0, 1 / 25.0, 1 / 16.0, 1 / 16.0])
    info_matrices = np.einsum("nki,kl,nlj->nij", h, r_inv, h)
    fields = dict(
        sender="cam3",
        frame=1234,
        stamp=41.125,
        ids=ids,
        global_ids=rng.integers(0, 1 << 40, size=n),
        births=rng.integers(0, 1234, size=n),
        predictions=rng.normal(size=(n, STATE_DIM)) * 10,
        info_vectors=rng.normal(size=(n, STATE_DIM)),
        info_matrices=info_matrices,
        misses=rng.integers(0, 30, size=n),
    )
    if lookup:
        fields["lookup"] = {int(i): {"cam0": int(i) + 1, "drone1": int(i) + 2} for i in ids[::2]}
    if appearance_dim is not None:  # a quarter of the trackers are new, with 1 to 3 features
        fields["appearance"] = {
            int(i): rng.normal(size=(1 + k % 3, appearance_dim)) for k, i in enumerate(ids[: (n + 3) // 4])
        }
    return TrackerMessage(**fields)


def wire_of(msg: TrackerMessage) -> dict:
    return msgpack.unpackb(encode(msg), strict_map_key=False)


def pack(wire: dict) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


# --- round trips -------------------------------------------------------------------


@pytest.mark.parametrize(
    "msg",
    [
        TrackerMessage.empty("cam0", 0, 0.0),
        make_message(1, appearance_dim=None, lookup=False),
        make_message(1),
        make_message(40),
    ],
    ids=["empty", "n1-bare", "n1-full", "n40-full"],
)
def test_round_trip(msg):
    back = decode(encode(msg))
    assert back == msg
    assert len(back) == len(msg)
    assert back.lookup == msg.lookup
    assert back.appearance.keys() == msg.appearance.keys()


def test_round_trip_is_exact_after_float32_cast():
    msg = make_message(40)
    back = decode(encode(msg))
    for name, dtype in [
        ("ids", np.int64),
        ("global_ids", np.int64),
        ("births", np.int64),
        ("predictions", np.float32),
        ("info_vectors", np.float32),
        ("info_matrices", np.float32),
        ("misses", np.int32),
    ]:
        assert getattr(back, name).dtype == dtype
        np.testing.assert_array_equal(getattr(back, name), getattr(msg, name))
    for features in back.appearance.values():
        assert features.dtype == np.float32 and features.shape[1] == 512
    np.testing.assert_array_equal(back.info_matrices, back.info_matrices.swapaxes(1, 2))


def test_float64_input_is_stored_as_float32():
    rng = np.random.default_rng(1)
    predictions = rng.normal(size=(3, STATE_DIM))
    msg = make_message(3)
    rebuilt = TrackerMessage(**{**dict(msg), "predictions": predictions})
    np.testing.assert_array_equal(rebuilt.predictions, predictions.astype(np.float32))


def test_empty_and_len():
    msg = TrackerMessage.empty("drone7", 12, 3.5)
    assert len(msg) == 0
    assert msg.info_matrices.shape == (0, STATE_DIM, STATE_DIM)
    assert msg.lookup == {} and msg.appearance == {}
    assert msg.schema_version == SCHEMA_VERSION
    assert len(make_message(40)) == 40


def test_message_is_frozen_and_arrays_read_only():
    msg = make_message(3)
    with pytest.raises(ValidationError):
        msg.frame = 3
    with pytest.raises(ValueError):
        msg.predictions[0, 0] = 1.0
    source = np.zeros((3, STATE_DIM))
    rebuilt = TrackerMessage(**{**dict(msg), "predictions": source})
    source[0, 0] = 5.0
    assert rebuilt.predictions[0, 0] == 0.0


def test_decoded_arrays_do_not_alias_the_input_buffer():
    data = bytearray(encode(make_message(3)))
    back = decode(data)
    before = back.predictions.copy()
    data[:] = bytes(len(data))
    np.testing.assert_array_equal(back.predictions, before)


def test_near_symmetric_matrices_are_symmetrized():
    msg = make_message(2, lookup=False, appearance_dim=None)
    nudged = msg.info_matrices.astype(np.float64).copy()
    nudged[:, 0, 1] *= 1 + 1e-7
    rebuilt = TrackerMessage(**{**dict(msg), "info_matrices": nudged})
    np.testing.assert_array_equal(rebuilt.info_matrices, rebuilt.info_matrices.swapaxes(1, 2))


# --- upper-triangle helpers --------------------------------------------------------


def test_upper_triangle_helpers_match_brute_force():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(5, STATE_DIM, STATE_DIM))
    sym = a + a.swapaxes(1, 2)
    upper = upper_triangle(sym)
    assert upper.shape == (5, UPPER_SIZE) == (5, 28)
    pairs = [(i, j) for i in range(STATE_DIM) for j in range(i, STATE_DIM)]
    expected = np.array([[m[i, j] for i, j in pairs] for m in sym])
    np.testing.assert_array_equal(upper, expected)

    rebuilt = symmetric_from_upper(upper)
    brute = np.zeros_like(sym)
    for k in range(5):
        col = 0
        for i in range(STATE_DIM):
            for j in range(i, STATE_DIM):
                brute[k, i, j] = brute[k, j, i] = upper[k, col]
                col += 1
    np.testing.assert_array_equal(rebuilt, brute)
    np.testing.assert_array_equal(rebuilt, sym)
    assert symmetric_from_upper(np.zeros((0, UPPER_SIZE))).shape == (0, STATE_DIM, STATE_DIM)


@pytest.mark.parametrize(
    "call, shape", [(upper_triangle, (2, 7, 6)), (symmetric_from_upper, (2, 27))]
)
def test_upper_triangle_helpers_reject_bad_shapes(call, shape):
    with pytest.raises(ValueError, match="expected shape"):
        call(np.zeros(shape))


# --- validation on construction ----------------------------------------------------


def _bad_matrices():
    m = make_message(3).info_matrices.copy()
    m[1, 0, 6] += 1.0
    return m


@pytest.mark.parametrize(
    "change, match",
    [
        ({"predictions": np.zeros((2, STATE_DIM))}, "predictions: expected 3 rows"),
        ({"predictions": np.zeros((3, 6))}, r"predictions: expected shape \(n, 7\)"),
        ({"info_matrices": np.zeros((3, 7, 6))}, "info_matrices: expected shape"),
        ({"misses": [0, 1]}, "misses: expected 3 rows"),
        ({"misses": [0, -1, 2]}, "misses: expected values >= 0"),
        ({"misses": [0, 1 << 40, 2]}, "misses: values out of range"),
        ({"ids": [1, 1, 2]}, "ids: local tracker ids must be unique"),
        ({"ids": [1.0, 2.0, 3.0]}, "ids: expected integers"),
        ({"ids": [True, False, True]}, "ids: expected integers"),
        ({"predictions": np.full((3, STATE_DIM), np.nan)}, "predictions: contains NaN"),
        ({"info_vectors": np.full((3, STATE_DIM), 1e300)}, "info_vectors: contains NaN or inf"),
        ({"info_matrices": _bad_matrices()}, "info_matrices: matrix 1 is not symmetric"),
        ({"lookup": {99999: {"cam0": 1}}}, r"lookup: keys \[99999\] are not among ids"),
        ({"lookup": {"1": {"cam0": 1}}}, "lookup key: expected an integer"),
        ({"lookup": {1: {"": 1}}}, "camera ids must be non-empty strings"),
        ({"appearance": {99999: np.zeros((1, 4))}}, r"appearance: keys \[99999\] are not among ids"),
        ({"appearance": {1: np.zeros(4)}}, r"appearance\[1\]: expected shape \(g, D\)"),
        ({"appearance": {1: np.zeros((1, 4)), 2: np.zeros((1, 5))}}, "same length D"),
        ({"appearance": {1: np.full((1, 4), np.inf)}}, r"appearance\[1\]: contains NaN or inf"),
        ({"frame": -1}, "frame: expected >= 0"),
        ({"frame": 1.5}, "frame: expected an integer"),
        ({"stamp": float("nan")}, "stamp: expected a finite number"),
        ({"sender": ""}, "non-empty string"),
        ({"schema_version": 2}, r"unsupported schema version 2 \(this build speaks 1\)"),
    ],
)
def test_construction_rejects_invalid_fields(change, match):
    base = dict(make_message(3, lookup=False, appearance_dim=None))
    base["ids"] = [1, 2, 3]
    with pytest.raises(ValidationError, match=match):
        TrackerMessage(**{**base, **change})


# --- decoding hostile input --------------------------------------------------------


@pytest.mark.parametrize(
    "data",
    [b"", b"\xc1", b"not msgpack at all", b"\x93\x01\x02\x03", pack(1), pack(b"x" * 10)],
    ids=["empty", "reserved-byte", "text", "array", "int", "bin"],
)
def test_garbage_raises_protocol_error(data):
    with pytest.raises(ProtocolError):
        decode(data)


def test_non_bytes_input_raises_protocol_error():
    with pytest.raises(ProtocolError, match="expected bytes"):
        decode("a string")  # type: ignore[arg-type]


def test_wrong_version_is_rejected_first():
    wire = wire_of(make_message(3))
    wire["v"] = 2
    del wire["p"]  # the version must be reported, not the missing field
    with pytest.raises(ProtocolError, match=r"^unsupported schema version 2 \(this build speaks 1\)$"):
        decode(pack(wire))


@pytest.mark.parametrize("version", ["1", 1.0, True, None])
def test_version_of_wrong_type(version):
    wire = wire_of(make_message(1))
    wire["v"] = version
    with pytest.raises(ProtocolError, match="schema_version"):
        decode(pack(wire))


def test_oversized_input_is_rejected_before_unpacking():
    msg = encode(make_message(3))
    with pytest.raises(ProtocolError, match="over the limit"):
        decode(msg, max_bytes=len(msg) - 1)
    assert decode(msg, max_bytes=len(msg)) == make_message(3)
    # Not even valid msgpack: proves the size check runs before the parser.
    with pytest.raises(ProtocolError, match=f"over the limit of {MAX_MESSAGE_BYTES}"):
        decode(b"\xc1" * (MAX_MESSAGE_BYTES + 1))


@pytest.mark.parametrize(
    "bomb",
    [b"\x91" * 100_000 + b"\x00", b"\x81\x00" * 100_000 + b"\x00", b"\xdd\xff\xff\xff\xff"],
    ids=["nested-arrays", "nested-maps", "huge-array-header"],
)
def test_depth_and_length_bombs(bomb):
    with pytest.raises(ProtocolError, match="not a valid msgpack message"):
        decode(bomb)


@pytest.mark.parametrize("key", "v s f t i g b p u U m l ak ag ab".split())
def test_missing_key_names_the_field(key):
    wire = wire_of(make_message(3))
    del wire[key]
    with pytest.raises(ProtocolError, match=f"missing field .*'{key}'"):
        decode(pack(wire))


def test_unknown_key_is_rejected():
    wire = wire_of(make_message(3))
    wire["zz"] = 1
    with pytest.raises(ProtocolError, match="unknown wire keys 'zz'"):
        decode(pack(wire))


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("s", 5, "sender"),
        ("s", "", "sender"),
        ("f", "12", "frame"),
        ("f", 12.0, "frame"),
        ("f", True, "frame"),
        ("f", -3, "frame: expected >= 0"),
        ("f", 1 << 63, "frame: .* does not fit in int64"),
        ("t", 3, "stamp"),
        ("t", float("inf"), "stamp: expected a finite number"),
        ("i", [1, 2, 3], "ids"),
        ("i", b"\x00" * 7, "ids.*not a whole number"),
        ("p", "abc", "predictions"),
        ("p", b"\x00" * 4, r"predictions.*expected 84 bytes \(21 x <f4\), got 4"),
        ("U", b"\x00" * (3 * 49 * 4), "info_matrices.*expected 336 bytes"),
        ("m", b"\x00" * 4, "misses.*expected 12 bytes"),
        ("l", [1, 2], "lookup"),
        ("l", {1.5: {"cam0": 1}}, "lookup key: expected an integer"),
        ("l", {"x": {"cam0": 1}}, "lookup key: expected an integer"),
        ("l", {1: {"cam0": "one"}}, r"lookup\[1\]\['cam0'\]: expected an integer"),
        ("l", {1: {7: 1}}, "camera ids must be non-empty strings"),
        ("l", {1: 5}, r"lookup\[1\]: expected a mapping"),
        ("ak", b"\x00" * 5, "appearance keys"),
        ("ag", b"\x00" * 3, "appearance gallery sizes"),
        ("ab", b"\x00" * 3, "appearance features"),
    ],
)
def test_wrong_field_contents_name_the_field(key, value, match):
    wire = wire_of(make_message(3))
    wire[key] = value
    with pytest.raises(ProtocolError, match=match):
        decode(pack(wire))


def test_duplicate_ids_on_the_wire():
    wire = wire_of(make_message(3, lookup=False, appearance_dim=None))
    wire["i"] = np.array([4, 4, 5], "<i8").tobytes()
    with pytest.raises(ProtocolError, match="ids: local tracker ids must be unique"):
        decode(pack(wire))


@pytest.mark.parametrize(
    "key, dtype, per, field",
    [
        ("p", "<f4", STATE_DIM, "predictions"),
        ("u", "<f4", STATE_DIM, "info_vectors"),
        ("U", "<f4", UPPER_SIZE, "info_matrices"),
    ],
)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_on_the_wire(key, dtype, per, field, bad):
    wire = wire_of(make_message(3))
    values = np.frombuffer(wire[key], dtype).copy()
    values[per + 1] = bad
    wire[key] = values.tobytes()
    with pytest.raises(ProtocolError, match=f"{field}: contains NaN or inf"):
        decode(pack(wire))


def test_appearance_blob_inconsistencies():
    msg = make_message(8, appearance_dim=16)
    wire = wire_of(msg)
    sizes = np.frombuffer(wire["ag"], "<i4")
    assert sizes.sum() > 0

    bad = dict(wire, ab=wire["ab"][:-4])  # one float short of a whole D
    with pytest.raises(ProtocolError, match="appearance features"):
        decode(pack(bad))

    bad = dict(wire, ag=np.where(np.arange(len(sizes)) == 0, 0, sizes).astype("<i4").tobytes())
    with pytest.raises(ProtocolError, match="gallery sizes must be >= 1"):
        decode(pack(bad))

    keys = np.frombuffer(wire["ak"], "<i8").copy()
    keys[1] = keys[0]
    with pytest.raises(ProtocolError, match="appearance keys.*unique"):
        decode(pack(dict(wire, ak=keys.tobytes())))

    with pytest.raises(ProtocolError, match="expected no bytes without appearance keys"):
        decode(pack(dict(wire, ak=b"", ag=b"")))

    features = np.frombuffer(wire["ab"], "<f4").copy()
    features[3] = np.nan
    with pytest.raises(ProtocolError, match=r"appearance\[\d+\]: contains NaN"):
        decode(pack(dict(wire, ab=features.tobytes())))


# --- fuzzing -------------------------------------------------------------------------


def _decode_or_protocol_error(data: bytes) -> None:
    """Decoding hostile bytes may succeed or raise ProtocolError; anything else is a bug."""
    try:
        result = decode(data)
    except ProtocolError:
        return
    assert isinstance(result, TrackerMessage)


def test_truncation_at_every_offset():
    data = encode(make_message(6, appearance_dim=8))
    for end in range(len(data)):
        with pytest.raises(ProtocolError):
            decode(data[:end])


def test_random_byte_flips():
    rng = np.random.default_rng(3)
    data = np.frombuffer(encode(make_message(6, appearance_dim=8)), np.uint8)
    for _ in range(200):
        corrupted = data.copy()
        where = rng.choice(len(data), size=rng.integers(1, 6), replace=False)
        corrupted[where] = rng.integers(0, 256, size=len(where))
        _decode_or_protocol_error(corrupted.tobytes())


# --- size ---------------------------------------------------------------------------


def test_msgpack_is_at_least_three_times_smaller_than_json():
    n = 15
    msg = make_message(n, appearance_dim=None)
    packed, as_json = len(encode(msg)), len(as_json_bytes(msg))
    per_tracker_packed = (packed - len(encode(TrackerMessage.empty("cam3", 1234, 41.125)))) / n
    # 3 x 8 (ids) + 7 x 4 x 2 (prediction, u) + 28 x 4 (U) + 4 (misses) = 196 bytes,
    # plus the look-up table of every other tracker.
    assert 196 <= per_tracker_packed < 240
    assert 3 * packed <= as_json, (packed, as_json)


def test_msgpack_still_wins_against_shortest_decimal_json():
    """JSON written with the shortest float32 decimals, instead of the 17-digit float64
    ones ``as_json_bytes`` uses, narrows the gap but msgpack stays 2.4x smaller."""
    msg = make_message(15, appearance_dim=None)
    content = json.loads(as_json_bytes(msg))
    for key in ("p", "u", "U"):
        content[key] = [[float(str(np.float32(x))) for x in row] for row in content[key]]
    shortest = len(json.dumps(content, separators=(",", ":")))
    assert 2.4 * len(encode(msg)) <= shortest < len(as_json_bytes(msg))


def test_json_carries_the_same_content():
    msg = make_message(4, appearance_dim=3)
    content = json.loads(as_json_bytes(msg))
    np.testing.assert_array_equal(np.array(content["p"], np.float32), msg.predictions)
    upper = np.array(content["U"], np.float32)
    np.testing.assert_array_equal(upper, upper_triangle(msg.info_matrices))
    assert {int(k) for k in content["a"]} == set(msg.appearance)
