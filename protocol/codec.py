"""Msgpack wire format of ``TrackerMessage``.

The message is a msgpack map with one-letter keys.  Arrays travel as raw little-endian
``bin`` blobs, not lists of numbers: that is several times smaller and decodes with one
``np.frombuffer`` instead of a Python loop.  Shapes are implied rather than sent: ``n``
is the length of the ``ids`` blob over 8 and every other per-tracker blob must match it
exactly; the appearance feature length ``D`` follows from the size of its blob.  The
symmetric information matrices send only their upper triangle (28 of 49 values).

=====  ==========================  ==========================================
key    field                       encoding
=====  ==========================  ==========================================
``v``  schema version              int, checked before anything else
``s``  sender                      str
``f``  frame                       int
``t``  stamp                       float64
``i``  ids                         bin, n x <i8
``g``  global_ids                  bin, n x <i8
``b``  births                      bin, n x <i8
``p``  predictions                 bin, n x 7 x <f4
``u``  info_vectors                bin, n x 7 x <f4
``U``  info_matrices               bin, n x 28 x <f4 (row-major upper triangle)
``m``  misses                      bin, n x <i4
``l``  lookup                      map int -> map str -> int
``ak`` appearance keys             bin, k x <i8
``ag`` appearance gallery sizes    bin, k x <i4 (g of each key)
``ab`` appearance features         bin, (sum g) x D x <f4
=====  ==========================  ==========================================

Decoding treats its input as hostile: the size is checked before unpacking, msgpack
runs with tight limits (the format uses no msgpack arrays or ext types), and
every failure surfaces as ``ProtocolError`` naming the field at fault.
"""

from __future__ import annotations

import json
from typing import Any

import msgpack
import numpy as np
from pydantic import ValidationError

from protocol.messages import STATE_DIM, ProtocolError, TrackerMessage, check_schema_version

MAX_MESSAGE_BYTES = 8 * 1024 * 1024
"""Largest message ``decode`` accepts by default, checked before any parsing."""

UPPER_SIZE = STATE_DIM * (STATE_DIM + 1) // 2
"""Number of values in the upper triangle of an information matrix (28)."""

_UPPER_ROWS, _UPPER_COLS = np.triu_indices(STATE_DIM)

_MAX_STR_LEN = 1024  # sender and camera ids are short names
_MAX_MAP_LEN = 1 << 16  # lookup tables: one entry per tracker, one per camera inside
# The format has no msgpack arrays.  A few elements are still unpacked so that a list
# sent where a blob belongs is reported by field name, but few enough that nested
# array headers cannot make the unpacker preallocate much before it hits its depth limit.
_MAX_ARRAY_LEN = 16

# wire key -> (field, dtype, values per tracker) for the blobs whose length is tied to n
_TRACKER_BLOBS: dict[str, tuple[str, str, int]] = {
    "g": ("global_ids", "<i8", 1),
    "b": ("births", "<i8", 1),
    "p": ("predictions", "<f4", STATE_DIM),
    "u": ("info_vectors", "<f4", STATE_DIM),
    "U": ("info_matrices", "<f4", UPPER_SIZE),
    "m": ("misses", "<i4", 1),
}
_WIRE_FIELDS = {
    "v": "schema_version",
    "s": "sender",
    "f": "frame",
    "t": "stamp",
    "i": "ids",
    **{key: field for key, (field, _, _) in _TRACKER_BLOBS.items()},
    "l": "lookup",
    "ak": "appearance keys",
    "ag": "appearance gallery sizes",
    "ab": "appearance features",
}


def upper_triangle(matrices: np.ndarray) -> np.ndarray:
    """The (n, 28) row-major upper triangles (diagonal included) of (n, 7, 7) matrices."""
    matrices = np.asarray(matrices)
    if matrices.ndim != 3 or matrices.shape[1:] != (STATE_DIM, STATE_DIM):
        raise ValueError(f"expected shape (n, {STATE_DIM}, {STATE_DIM}), got {matrices.shape}")
    return matrices[:, _UPPER_ROWS, _UPPER_COLS]


def symmetric_from_upper(upper: np.ndarray) -> np.ndarray:
    """The (n, 7, 7) symmetric matrices whose row-major upper triangles are ``upper``
    (n, 28); the inverse of ``upper_triangle`` for symmetric input."""
    upper = np.asarray(upper)
    if upper.ndim != 2 or upper.shape[1] != UPPER_SIZE:
        raise ValueError(f"expected shape (n, {UPPER_SIZE}), got {upper.shape}")
    matrices = np.empty((upper.shape[0], STATE_DIM, STATE_DIM), dtype=upper.dtype)
    matrices[:, _UPPER_ROWS, _UPPER_COLS] = upper
    matrices[:, _UPPER_COLS, _UPPER_ROWS] = upper
    return matrices


def encode(msg: TrackerMessage) -> bytes:
    """Serialize a (by construction valid) message to msgpack bytes."""
    keys = list(msg.appearance)
    gallery = [msg.appearance[key] for key in keys]
    wire = {
        "v": msg.schema_version,
        "s": msg.sender,
        "f": msg.frame,
        "t": msg.stamp,
        "i": msg.ids.astype("<i8").tobytes(),
        "g": msg.global_ids.astype("<i8").tobytes(),
        "b": msg.births.astype("<i8").tobytes(),
        "p": msg.predictions.astype("<f4").tobytes(),
        "u": msg.info_vectors.astype("<f4").tobytes(),
        "U": upper_triangle(msg.info_matrices).astype("<f4").tobytes(),
        "m": msg.misses.astype("<i4").tobytes(),
        "l": msg.lookup,
        "ak": np.array(keys, dtype="<i8").tobytes(),
        "ag": np.array([len(features) for features in gallery], dtype="<i4").tobytes(),
        "ab": b"".join(features.astype("<f4").tobytes() for features in gallery),
    }
    return msgpack.packb(wire, use_bin_type=True)


def decode(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> TrackerMessage:
    """Parse and validate a message; raises ``ProtocolError`` and nothing else."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected bytes, got {type(data).__name__}")
    size = memoryview(data).nbytes
    if size > max_bytes:
        raise ProtocolError(f"message is {size} bytes, over the limit of {max_bytes}")
    try:
        wire = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=False,  # lookup tables are keyed by int tracker ids
            max_bin_len=max_bytes,
            max_str_len=_MAX_STR_LEN,
            max_array_len=_MAX_ARRAY_LEN,
            max_map_len=_MAX_MAP_LEN,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises many unrelated types for bad input
        raise ProtocolError(f"not a valid msgpack message: {type(exc).__name__}: {exc}") from None
    if not isinstance(wire, dict):
        raise ProtocolError(f"expected a msgpack map at the top level, got {type(wire).__name__}")

    version = _typed(wire, "v", int)
    check_schema_version(version)
    unknown = sorted(map(repr, wire.keys() - _WIRE_FIELDS.keys()))
    if unknown:
        raise ProtocolError(f"unknown wire keys {', '.join(unknown)}")

    ids = _blob(wire, "i", "<i8")
    n = len(ids)
    fields: dict[str, Any] = {
        field: _blob(wire, key, dtype, n * per)
        for key, (field, dtype, per) in _TRACKER_BLOBS.items()
    }
    fields["predictions"] = fields["predictions"].reshape(n, STATE_DIM)
    fields["info_vectors"] = fields["info_vectors"].reshape(n, STATE_DIM)
    fields["info_matrices"] = symmetric_from_upper(fields["info_matrices"].reshape(n, UPPER_SIZE))
    try:
        return TrackerMessage(
            schema_version=version,
            sender=_field(wire, "s"),
            frame=_typed(wire, "f", int),
            stamp=_typed(wire, "t", float),
            ids=ids,
            lookup=_field(wire, "l"),
            appearance=_appearance(wire),
            **fields,
        )
    except ValidationError as exc:
        raise ProtocolError(_describe(exc)) from None


def as_json_bytes(msg: TrackerMessage) -> bytes:
    """The same content as ``encode`` in compact JSON with lists of numbers.

    Only for measuring what the binary layout saves.  Floats are written the way
    ``json.dumps(array.tolist())`` writes them, float32 values widened to float64 (up to
    17 significant digits), which is what a JSON sender would naturally do.  A writer
    emitting the shortest float32 decimals (about 9 digits) would be roughly 40% smaller.
    """
    wire = {
        "v": msg.schema_version,
        "s": msg.sender,
        "f": msg.frame,
        "t": msg.stamp,
        "i": msg.ids.tolist(),
        "g": msg.global_ids.tolist(),
        "b": msg.births.tolist(),
        "p": msg.predictions.tolist(),
        "u": msg.info_vectors.tolist(),
        "U": upper_triangle(msg.info_matrices).tolist(),
        "m": msg.misses.tolist(),
        "l": {str(key): table for key, table in msg.lookup.items()},
        "a": {str(key): features.tolist() for key, features in msg.appearance.items()},
    }
    return json.dumps(wire, separators=(",", ":")).encode()


def _where(key: str) -> str:
    return f"field {_WIRE_FIELDS[key]} (wire key {key!r})"


def _field(wire: dict, key: str) -> Any:
    try:
        return wire[key]
    except KeyError:
        raise ProtocolError(f"missing {_where(key)}") from None


def _typed(wire: dict, key: str, kind: type) -> Any:
    """A scalar of exactly the msgpack type the encoder writes; bools (which Python
    counts as ints) and lax conversions are refused."""
    value = _field(wire, key)
    if type(value) is not kind:
        raise ProtocolError(f"{_where(key)}: expected {kind.__name__}, got {type(value).__name__}")
    return value


def _blob(wire: dict, key: str, dtype: str, count: int | None = None) -> np.ndarray:
    """A 1-D array read from a bin field; ``count`` items if given, else as many as fit
    exactly."""
    value = _typed(wire, key, bytes)
    itemsize = np.dtype(dtype).itemsize
    if count is None:
        if len(value) % itemsize:
            raise ProtocolError(
                f"{_where(key)}: {len(value)} bytes is not a whole number of {dtype} values"
            )
        count = len(value) // itemsize
    elif len(value) != count * itemsize:
        raise ProtocolError(
            f"{_where(key)}: expected {count * itemsize} bytes ({count} x {dtype}), got {len(value)}"
        )
    return np.frombuffer(value, dtype=dtype, count=count)


def _appearance(wire: dict) -> dict[int, np.ndarray]:
    keys = _blob(wire, "ak", "<i8")
    sizes = _blob(wire, "ag", "<i4", len(keys))
    blob = _typed(wire, "ab", bytes)
    if not len(keys):
        if blob:
            raise ProtocolError(
                f"{_where('ab')}: expected no bytes without appearance keys, got {len(blob)}"
            )
        return {}
    if len(np.unique(keys)) != len(keys):
        raise ProtocolError(f"{_where('ak')}: keys must be unique")
    if (sizes < 1).any():
        raise ProtocolError(f"{_where('ag')}: gallery sizes must be >= 1, got {int(sizes.min())}")
    rows = int(sizes.sum(dtype=np.int64))
    dim, leftover = divmod(len(blob), 4 * rows)
    if leftover or dim < 1:
        raise ProtocolError(
            f"{_where('ab')}: {len(blob)} bytes is not {rows} rows of a whole number of <f4 values"
        )
    features = np.frombuffer(blob, dtype="<f4").reshape(rows, dim)
    galleries = np.split(features, np.cumsum(sizes)[:-1])
    return dict(zip(keys.tolist(), galleries, strict=True))


def _describe(exc: ValidationError) -> str:
    """One line per problem found by the model, without pydantic's boilerplate."""
    problems = []
    for error in exc.errors():
        cause = error.get("ctx", {}).get("error")
        text = str(cause) if cause is not None else error["msg"]
        where = ".".join(map(str, error["loc"]))
        problems.append(f"{where}: {text}" if where and not text.startswith(where) else text)
    return "invalid message: " + "; ".join(problems)
