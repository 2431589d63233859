"""Tests of the tracker message model and its msgpack wire format."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from protocol import (
    MAX_CAMERAS,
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
        confirmed=rng.random(n) < 0.8,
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
        ("confirmed", np.bool_),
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
        ({"schema_version": 1},
         rf"unsupported schema version 1 \(this build speaks {SCHEMA_VERSION}\)"),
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
    wire["v"] = 1
    del wire["p"]  # the version must be reported, not the missing field
    del wire["k"]  # nor the missing kind, which version 1 did not have
    with pytest.raises(ProtocolError,
                       match=rf"^unsupported schema version 1 \(this build speaks {SCHEMA_VERSION}\)$"):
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


@pytest.mark.parametrize("key", "k v s f t i g b p ui um Um u U m lc lo li lv ak ag ab".split())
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
        ("u", b"\x00" * (2 * 7 * 4), r"info_vectors.*expected 84 bytes \(21 x <f4\), got 56"),
        ("ui", [0, 1, 2], "info rows.*expected bytes"),
        ("ui", b"\x00" * 6, "info rows.*not a whole number"),
        ("ui", b"\x01\x00\x00\x00", r"info_vectors mask.*expected 1 bytes"),
        ("um", b"\x7f\x7f", r"info_vectors mask.*expected 3 bytes"),
        ("Um", b"\x00" * 12, r"info_matrices.*expected \d+ bytes"),
        ("m", b"\x00" * 4, "misses.*expected 12 bytes"),
        ("c", b"\x01" * 2, "confirmed.*expected 3 bytes"),
        ("c", b"\x01\x02\x00", "confirmed: booleans must be bytes 0 or 1"),
        ("lc", b"cam0", "lookup cameras.*expected list"),
        ("lc", ["cam0", 7], "lookup cameras.*expected a list of strings"),
        ("lo", b"\x00" * 3, "lookup owners.*not a whole number"),
        ("li", b"\x00" * 3, r"lookup camera indices.*expected \d+ bytes"),
        ("lv", b"\x00" * 3, r"lookup values.*expected \d+ bytes"),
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


# --- look-up tables on the wire ------------------------------------------------------


def with_lookup(n: int, cameras: tuple[str, ...] = ("cam1", "cam2", "cam3")) -> TrackerMessage:
    """``n`` trackers, each with a look-up entry for every camera in ``cameras``."""
    msg = make_message(n, lookup=False, appearance_dim=None)
    lookup = {int(i): {cam: int(i) + k for k, cam in enumerate(cameras)} for i in msg.ids}
    return TrackerMessage(**{**dict(msg), "lookup": lookup})


def test_lookup_travels_as_columns():
    msg = TrackerMessage(**{**dict(make_message(3, lookup=False)), "ids": [10, 11, 12],
                            "appearance": {},
                            "lookup": {12: {"cam1": 7, "drone2": -1}, 10: {"drone2": 1 << 40}}})
    wire = wire_of(msg)
    assert "l" not in wire
    assert wire["lc"] == ["cam1", "drone2"]
    assert np.frombuffer(wire["lo"], "<i4").tolist() == [2, 2, 0]
    assert np.frombuffer(wire["li"], "<i2").tolist() == [0, 1, 1]
    assert np.frombuffer(wire["lv"], "<i8").tolist() == [7, -1, 1 << 40]
    back = decode(encode(msg))
    assert back.lookup == msg.lookup
    assert list(back.lookup) == [12, 10]  # order survives too


def test_empty_tables_are_dropped_on_construction():
    msg = TrackerMessage(**{**dict(make_message(3, lookup=False)), "lookup": {}})
    first = int(msg.ids[0])
    rebuilt = TrackerMessage(**{**dict(msg), "lookup": {first: {}}})
    assert rebuilt.lookup == {}
    assert decode(encode(rebuilt)) == rebuilt


def test_lookup_camera_limit():
    names = tuple(f"c{k}" for k in range(MAX_CAMERAS))
    msg = with_lookup(1, names)
    assert decode(encode(msg)) == msg
    with pytest.raises(ValidationError, match=f"at most {MAX_CAMERAS}"):
        with_lookup(1, (*names, "one-too-many"))


@pytest.mark.parametrize(
    "change, match",
    [
        ({"lo": [0, 0, 3]}, r"lookup owners.*rows must be in \[0, 3\), got 0 to 3"),
        ({"lo": [-1, 0, 1]}, r"lookup owners.*rows must be in \[0, 3\)"),
        ({"li": [0, 1, 2]}, r"lookup camera indices.*in \[0, 2\), got 0 to 2"),
        ({"li": [0, 0, 0]}, "lookup cameras.*every camera must be used"),
        ({"lo": [0, 0, 1], "li": [0, 0, 1]}, "a tracker may name each camera only once"),
        ({"lc": ["a", "a"]}, "lookup cameras.*must be unique"),
        ({"lc": ["a", ""]}, "camera ids must be non-empty strings"),
    ],
)
def test_lookup_columns_are_validated(change, match):
    msg = TrackerMessage(**{**dict(make_message(3, lookup=False, appearance_dim=None)),
                            "lookup": {}})
    a, b = msg.ids[:2].tolist()
    wire = wire_of(TrackerMessage(**{**dict(msg), "lookup": {a: {"x": 1, "y": 2}, b: {"y": 3}}}))
    assert np.frombuffer(wire["lo"], "<i4").tolist() == [0, 0, 1]
    dtypes = {"lo": "<i4", "li": "<i2"}
    wire.update({key: np.array(value, dtypes[key]).tobytes() if key in dtypes else value
                 for key, value in change.items()})
    with pytest.raises(ProtocolError, match=match):
        decode(pack(wire))


def test_wrong_kind_is_rejected():
    wire = wire_of(make_message(3))
    wire["k"] = "sensor"
    with pytest.raises(ProtocolError, match="^expected a tracker message, got sensor$"):
        decode(pack(wire))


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
    # 3 x 8 (ids) + 7 x 4 x 2 (prediction, u) + 28 x 4 (U) + 4 (misses) + 1
    # (confirmed) = 197 bytes,
    # plus 9 (its row in ui and its masks in um, Um: every entry is set) and the look-up
    # table of every other tracker.
    assert 205 <= per_tracker_packed < 249
    assert 3 * packed <= as_json, (packed, as_json)


def test_columnar_lookup_keeps_msgpack_three_times_smaller_than_json():
    """The realistic case: 15 trackers each known to three cameras, no appearance.
    JSON keeps the natural nested tables."""
    msg = with_lookup(15)
    packed, as_json = len(encode(msg)), len(as_json_bytes(msg))
    assert json.loads(as_json_bytes(msg))["l"][str(msg.ids[0])] == msg.lookup[int(msg.ids[0])]
    per_tracker = (packed - len(encode(TrackerMessage.empty("cam3", 1234, 41.125)))) / 15
    # 197 bytes of filter state, 4 + 1 + 4 of ui, um, Um, 3 x (4 + 2 + 8) of look-up
    # columns, and the camera list.
    assert 248 <= per_tracker < 250
    assert 3 * packed <= as_json, (packed, as_json)


def test_msgpack_still_wins_against_shortest_decimal_json():
    """JSON written with the shortest float32 decimals, instead of the 17-digit float64
    ones ``as_json_bytes`` uses, narrows the gap but msgpack stays 2.3x smaller (2.4x
    before every dense row also paid 9 bytes of ``ui``, ``um`` and ``Um``)."""
    msg = make_message(15, appearance_dim=None)
    content = json.loads(as_json_bytes(msg))
    for key in ("p", "u", "U"):
        content[key] = [[float(str(np.float32(x))) for x in row] for row in content[key]]
    shortest = len(json.dumps(content, separators=(",", ":")))
    assert 2.3 * len(encode(msg)) <= shortest < len(as_json_bytes(msg))


def test_json_carries_the_same_content():
    msg = make_message(4, appearance_dim=3)
    content = json.loads(as_json_bytes(msg))
    np.testing.assert_array_equal(np.array(content["p"], np.float32), msg.predictions)
    upper = np.array(content["U"], np.float32)
    np.testing.assert_array_equal(upper, upper_triangle(msg.info_matrices))
    assert {int(k) for k in content["a"]} == set(msg.appearance)


# --- sparse information on the wire --------------------------------------------------


def sparse_message(n: int = 15, informed: tuple[int, ...] = (2, 7, 11)) -> TrackerMessage:
    """A realistic frame: ``n`` trackers known to three cameras each, of which only the
    rows ``informed`` had a measurement of their own, so every other u, U is exactly zero.
    A measurement observes position and size (x, y, z, w, h) with sigmas of 0.1 to 1, so
    U = diag(1 / sigma^2) there, zero on the velocities, and u = U z."""
    msg = with_lookup(n)
    rng = np.random.default_rng(5)
    info_vectors = np.zeros((n, STATE_DIM))
    info_matrices = np.zeros((n, STATE_DIM, STATE_DIM))
    for row in informed:
        sigmas = np.array([0.1, 0.1, 0.3, 0.5, 1.0]) * rng.uniform(0.8, 1.0, size=5)
        u_diag = np.zeros(STATE_DIM)
        u_diag[:5] = 1 / sigmas**2
        z = msg.predictions[row].astype(np.float64) + rng.normal(size=STATE_DIM) * 0.2
        info_matrices[row] = np.diag(u_diag)
        info_vectors[row] = info_matrices[row] @ z
    return TrackerMessage(
        **{**dict(msg), "info_vectors": info_vectors, "info_matrices": info_matrices}
    )


def test_sparse_information_keeps_msgpack_three_times_smaller_than_json():
    msg = sparse_message()
    assert sum(np.any(m != 0) for m in msg.info_matrices) == 3
    assert all(len(table) == 3 for table in msg.lookup.values()) and len(msg.lookup) == 15
    packed, as_json = len(encode(msg)), len(as_json_bytes(msg))
    # JSON keeps its natural full form: every tracker's u and U, zeros included.
    content = json.loads(as_json_bytes(msg))
    assert len(content["u"]) == len(content["U"]) == 15
    assert 3 * packed <= as_json, (packed, as_json)


def test_sparse_information_round_trip():
    msg = sparse_message()
    wire = wire_of(msg)
    assert np.frombuffer(wire["ui"], "<i4").tolist() == [2, 7, 11]
    # Only x, y, z, w, h are measured: 5 entries of u and the 5 diagonal ones of U.
    assert np.frombuffer(wire["um"], "<u1").tolist() == [0b11111] * 3
    diagonal = sum(1 << j for j in (0, 7, 13, 18, 22))  # (0,0) (1,1) (2,2) (3,3) (4,4)
    assert np.frombuffer(wire["Um"], "<u4").tolist() == [diagonal] * 3
    assert len(wire["u"]) == len(wire["U"]) == 3 * 5 * 4
    back = decode(encode(msg))
    assert back == msg
    for name in ("info_vectors", "info_matrices"):
        got, sent = getattr(back, name), getattr(msg, name)
        assert got.dtype == np.float32 and got.shape == sent.shape
        assert got.tobytes() == sent.tobytes()  # bit-exact, exact zeros included
    quiet = np.setdiff1d(np.arange(15), [2, 7, 11])
    assert not back.info_vectors[quiet].any() and not back.info_matrices[quiet].any()
    assert not np.signbit(back.info_matrices[quiet]).any()
    assert not back.info_vectors.flags.writeable


def test_information_rows_edge_cases():
    # No information at all: ui, u and U are empty.
    quiet = sparse_message(informed=())
    wire = wire_of(quiet)
    assert wire["ui"] == wire["um"] == wire["Um"] == wire["u"] == wire["U"] == b""
    assert decode(encode(quiet)) == quiet
    # A row whose only information is in U (u = 0), and one holding just -0.0, travel.
    msg = sparse_message(n=4, informed=(1,))
    vectors = msg.info_vectors.copy()
    vectors[1] = 0.0
    vectors[3, 2] = -0.0
    msg = TrackerMessage(**{**dict(msg), "info_vectors": vectors})
    wire = wire_of(msg)
    assert np.frombuffer(wire["ui"], "<i4").tolist() == [1, 3]
    assert np.frombuffer(wire["um"], "<u1").tolist() == [0, 0b100]
    assert np.frombuffer(wire["Um"], "<u4").tolist()[1] == 0
    back = decode(encode(msg))
    assert back.info_vectors.tobytes() == msg.info_vectors.tobytes()
    assert np.signbit(back.info_vectors[3, 2])
    # Every row informed: the dense case.
    dense = make_message(5)
    wire = wire_of(dense)
    assert np.frombuffer(wire["ui"], "<i4").tolist() == [0, 1, 2, 3, 4]
    assert np.frombuffer(wire["Um"], "<u4").tolist() == [(1 << UPPER_SIZE) - 1] * 5
    assert decode(encode(dense)) == dense


@pytest.mark.parametrize(
    "rows, match",
    [
        ([2, 7, 15], r"info rows.*rows must be in \[0, 15\), got 2 to 15"),
        ([-1, 7, 11], r"info rows.*rows must be in \[0, 15\), got -1 to 11"),
        ([7, 2, 11], "info rows.*strictly increasing"),
        ([2, 7, 7], "info rows.*strictly increasing"),
    ],
)
def test_information_rows_are_validated(rows, match):
    wire = wire_of(sparse_message())
    wire["ui"] = np.array(rows, "<i4").tobytes()
    with pytest.raises(ProtocolError, match=match):
        decode(pack(wire))


def test_listed_rows_must_carry_information():
    wire = wire_of(sparse_message())
    # Row 7 (the second listed) loses its entries: its masks are zero and u, U shorter.
    wire["um"] = np.array([0b11111, 0, 0b11111], "<u1").tobytes()
    wire["Um"] = np.frombuffer(wire["Um"], "<u4") * np.array([1, 0, 1], "<u4")
    wire["Um"] = wire["Um"].astype("<u4").tobytes()
    wire["u"] = wire["u"][:20] + wire["u"][40:]
    wire["U"] = wire["U"][:20] + wire["U"][40:]
    with pytest.raises(ProtocolError, match="info rows.*row 7 is listed but its u and U are all zero"):
        decode(pack(wire))


@pytest.mark.parametrize("key, field", [("u", "info_vectors"), ("U", "info_matrices")])
def test_masked_values_must_be_non_zero(key, field):
    wire = wire_of(sparse_message())
    values = np.frombuffer(wire[key], "<f4").copy()
    values[6] = 0.0
    with pytest.raises(ProtocolError, match=f"{field} .*a value named by the mask is zero"):
        decode(pack(dict(wire, **{key: values.tobytes()})))


@pytest.mark.parametrize(
    "key, dtype, mask, match",
    [("um", "<u1", 1 << 7, r"info_vectors mask.*below 2\*\*7, got \d+"),
     ("Um", "<u4", 1 << 28, r"info_matrices mask.*below 2\*\*28, got \d+")],
)
def test_mask_bits_past_the_row_are_refused(key, dtype, mask, match):
    wire = wire_of(sparse_message())
    masks = np.frombuffer(wire[key], dtype).copy()
    masks[2] |= mask
    with pytest.raises(ProtocolError, match=match):
        decode(pack(dict(wire, **{key: masks.tobytes()})))


def test_sparse_blobs_must_match_the_listed_rows():
    wire = wire_of(sparse_message())
    with pytest.raises(ProtocolError, match=r"info_vectors mask.*expected 2 bytes"):
        decode(pack(dict(wire, ui=np.array([2, 7], "<i4").tobytes())))
    with pytest.raises(ProtocolError, match=r"info_vectors.*expected 60 bytes"):
        decode(pack(dict(wire, u=wire["u"][:-4])))
    masks = np.frombuffer(wire["Um"], "<u4").copy()
    masks[2] = 1  # 5 + 5 + 1 entries named, 15 sent
    with pytest.raises(ProtocolError, match=r"info_matrices.*expected 44 bytes.*got 60"):
        decode(pack(dict(wire, Um=masks.tobytes())))
    upper = np.frombuffer(wire["U"], "<f4").copy()
    upper[5] = np.inf
    with pytest.raises(ProtocolError, match="info_matrices: contains NaN or inf"):
        decode(pack(dict(wire, U=upper.tobytes())))


def test_sparse_truncation_and_byte_flips():
    data = encode(sparse_message())
    for end in range(len(data)):
        with pytest.raises(ProtocolError):
            decode(data[:end])
    rng = np.random.default_rng(4)
    raw = np.frombuffer(data, np.uint8)
    start = data.index(b"\xa2ui")  # aim half the flips at the ui/u/U keys and blobs
    for k in range(300):
        corrupted = raw.copy()
        lo = start if k % 2 else 0
        hi = min(len(raw), start + 200) if k % 2 else len(raw)
        where = rng.choice(np.arange(lo, hi), size=rng.integers(1, 6), replace=False)
        corrupted[where] = rng.integers(0, 256, size=len(where))
        _decode_or_protocol_error(corrupted.tobytes())
