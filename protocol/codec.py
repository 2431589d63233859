"""Msgpack wire format of ``TrackerMessage`` (kind ``"tracker"``).

The general rules (blobs, implied shapes, hostile-input limits) are in
``protocol.wire``.  ``n`` is the length of the ``ids`` blob over 8.  The look-up tables
travel as columns, one row per (tracker, camera) entry, with each camera id written
once: as a nested map every entry would repeat its camera's name and msgpack header
bytes.  The appearance feature length ``D`` follows from the size of its blob.

The information u, U is sparse: a tracker that had no measurement of its own this frame
has u = 0 and U = 0 exactly (on street-busy, 58% of the rows), and even a measured U is
mostly zeros (H observes only position and size: 8 to 10 of its 28 entries are set).  So
only the ``r`` rows listed in ``ui`` travel (those whose u or U has a bit set), and of
each only the entries with a bit set, named by one bit mask per row (bit j: entry j of
the row, in the row-major upper triangle for U); the decoder fills everything else with
exact zeros.  ``r`` is the length of the ``ui`` blob over 4, and ``nu``, ``nU`` the
numbers of set mask bits.

=====  ==========================  ==========================================
key    field                       encoding
=====  ==========================  ==========================================
``k``  kind                        str ``"tracker"``, checked after the version
``v``  schema version              int, checked before anything else
``s``  sender                      str
``f``  frame                       int
``t``  stamp                       float64
``i``  ids                         bin, n x <i8
``g``  global_ids                  bin, n x <i8
``b``  births                      bin, n x <i8
``p``  predictions                 bin, n x 7 x <f4
``ui`` info rows                   bin, r x <i4, strictly increasing rows in [0, n)
``um`` info_vectors mask           bin, r x <u1, entries of u sent, below 2**7
``Um`` info_matrices mask          bin, r x <u4, entries of U sent, below 2**28
``u``  info_vectors                bin, nu x <f4, the entries named in um, row by row
``U``  info_matrices               bin, nU x <f4, the entries named in Um, row by row
``m``  misses                      bin, n x <i4
``c``  confirmed                   bin, n x |b1 (bytes 0 or 1)
``lc`` lookup cameras              array of c distinct str, each used by an entry
``lo`` lookup owners               bin, e x <i4, row of the owning tracker in ids
``li`` lookup camera indices       bin, e x <i2, index into lc
``lv`` lookup values               bin, e x <i8, that camera's local id
``ak`` appearance keys             bin, k x <i8
``ag`` appearance gallery sizes    bin, k x <i4 (g of each key)
``ab`` appearance features         bin, (sum g) x D x <f4
=====  ==========================  ==========================================

A tracker appears at most once per camera in the look-up columns.  ``li`` is <i2
because a message names at most ``MAX_CAMERAS`` (256) cameras.  A row in ``ui`` whose u
and U are both all zero bits, and a zero value named by a mask, are refused, so each
message has exactly one encoding; -0.0 counts as set and travels, keeping round trips
bit-exact.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from protocol.messages import STATE_DIM, TrackerMessage
from protocol.wire import (
    MAX_MESSAGE_BYTES,
    UPPER_SIZE,
    Blob,
    Layout,
    Scalar,
    WireReader,
    build,
    symmetric_from_upper,
    upper_triangle,
)

_LAYOUT = Layout(
    TrackerMessage,
    "tracker",
    Scalar("s", "sender", str),
    Scalar("f", "frame", int),
    Scalar("t", "stamp", float),
    Blob("i", "ids"),
    Blob("g", "global_ids"),
    Blob("b", "births"),
    Blob("p", "predictions"),
    Blob("m", "misses"),
    Blob("c", "confirmed"),
    extra={
        "ui": "info rows",
        "um": "info_vectors mask",
        "Um": "info_matrices mask",
        "u": "info_vectors",
        "U": "info_matrices",
        "lc": "lookup cameras",
        "lo": "lookup owners",
        "li": "lookup camera indices",
        "lv": "lookup values",
        "ak": "appearance keys",
        "ag": "appearance gallery sizes",
        "ab": "appearance features",
    },
)


def encode(msg: TrackerMessage) -> bytes:
    """Serialize a (by construction valid) message to msgpack bytes."""
    keys = list(msg.appearance)
    gallery = [msg.appearance[key] for key in keys]
    return _LAYOUT.pack(
        msg,
        **_information_rows(msg),
        **_lookup_columns(msg),
        ak=np.array(keys, dtype="<i8").tobytes(),
        ag=np.array([len(features) for features in gallery], dtype="<i4").tobytes(),
        ab=b"".join(features.astype("<f4").tobytes() for features in gallery),
    )


def decode(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> TrackerMessage:
    """Parse and validate a message; raises ``ProtocolError`` and nothing else."""
    reader, fields = _LAYOUT.read(data, max_bytes)
    fields.update(_information(reader, len(fields["ids"])))
    fields["lookup"] = _lookup(reader, fields["ids"])
    fields["appearance"] = _appearance(reader)
    return build(TrackerMessage, fields)


def tracker_count(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> int:
    """How many trackers a message carries, from its header and ids alone.

    For services that only count (bytes per tracker): a full ``decode`` validates every
    field, which costs ten times more, and on a busy mesh those services share the CPU
    with the agents.  Raises ``ProtocolError`` for anything that is not a tracker message."""
    reader = WireReader(data, "tracker", _LAYOUT.names, max_bytes)
    return len(reader.blob("i", "<i8", (None,)))


def as_json_bytes(msg: TrackerMessage) -> bytes:
    """The same content as ``encode`` in compact JSON with lists of numbers.

    Only for measuring what the binary layout saves.  Floats are written the way
    ``json.dumps(array.tolist())`` writes them, float32 values widened to float64 (up to
    17 significant digits), which is what a JSON sender would naturally do.  A writer
    emitting the shortest float32 decimals (about 9 digits) would be roughly 40% smaller.
    The look-up tables keep their natural nested form.
    """
    wire = {
        "k": "tracker",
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
        "c": msg.confirmed.tolist(),
        "l": {str(key): table for key, table in msg.lookup.items()},
        "a": {str(key): features.tolist() for key, features in msg.appearance.items()},
    }
    return json.dumps(wire, separators=(",", ":")).encode()


def _information_rows(msg: TrackerMessage) -> dict[str, bytes]:
    """The ``ui``/``um``/``Um``/``u``/``U`` keys: only the rows whose u or U has a bit
    set, and of those only the entries that do, each row's entries named by bit masks."""
    vectors = msg.info_vectors.astype("<f4")
    upper = upper_triangle(msg.info_matrices).astype("<f4")
    vector_set, upper_set = vectors.view("<u4") != 0, upper.view("<u4") != 0
    rows = np.flatnonzero(vector_set.any(axis=1) | upper_set.any(axis=1))
    return {
        "ui": rows.astype("<i4").tobytes(),
        "um": _masks(vector_set[rows]).astype("<u1").tobytes(),
        "Um": _masks(upper_set[rows]).astype("<u4").tobytes(),
        "u": vectors[rows][vector_set[rows]].tobytes(),
        "U": upper[rows][upper_set[rows]].tobytes(),
    }


def _masks(present: np.ndarray) -> np.ndarray:
    """Bit j of mask k is set when entry j of row k is present."""
    return (present.astype(np.uint64) << np.arange(present.shape[1], dtype=np.uint64)).sum(
        axis=1, dtype=np.uint64
    )


def _information(reader: WireReader, n: int) -> dict[str, np.ndarray]:
    """The dense (n, 7) info_vectors and (n, 7, 7) info_matrices, zero outside what was
    sent; refuses anything the encoder would not write: rows out of range, out of order,
    repeated or carrying nothing, mask bits past a row's width and listed zeros."""
    rows = reader.blob("ui", "<i4", (None,))
    if len(rows) and not (0 <= rows.min() and rows.max() < n):
        raise reader.fail(
            "ui", f"rows must be in [0, {n}), got {rows.min()} to {rows.max()}"
        )
    if (np.diff(rows) <= 0).any():
        raise reader.fail("ui", "rows must be strictly increasing (sorted and unique)")
    vectors = _masked_rows(reader, "um", "<u1", "u", STATE_DIM, len(rows))
    upper = _masked_rows(reader, "Um", "<u4", "U", UPPER_SIZE, len(rows))
    empty = ~(vectors.view("<u4").any(axis=1) | upper.view("<u4").any(axis=1))
    if empty.any():
        raise reader.fail(
            "ui", f"row {int(rows[empty.argmax()])} is listed but its u and U are all zero"
        )
    info_vectors = np.zeros((n, STATE_DIM), dtype=np.float32)
    info_vectors[rows] = vectors
    info_matrices = np.zeros((n, STATE_DIM, STATE_DIM), dtype=np.float32)
    info_matrices[rows] = symmetric_from_upper(upper)
    return {"info_vectors": info_vectors, "info_matrices": info_matrices}


def _masked_rows(
    reader: WireReader, mask_key: str, mask_dtype: str, key: str, width: int, count: int
) -> np.ndarray:
    """The (count, width) rows whose set entries are named by the masks under
    ``mask_key`` and listed, row by row, under ``key``."""
    masks = reader.blob(mask_key, mask_dtype, (count,)).astype(np.uint64)
    if (masks >> np.uint64(width)).any():
        raise reader.fail(mask_key, f"masks must be below 2**{width}, got {int(masks.max())}")
    present = ((masks[:, None] >> np.arange(width, dtype=np.uint64)) & np.uint64(1)).astype(bool)
    values = reader.blob(key, "<f4", (int(present.sum()),))
    if not values.view("<u4").all():
        raise reader.fail(key, "a value named by the mask is zero")
    rows = np.zeros((count, width), dtype="<f4")
    rows[present] = values
    return rows


def _lookup_columns(msg: TrackerMessage) -> dict[str, Any]:
    """The look-up tables as the ``lc``/``lo``/``li``/``lv`` columns, cameras numbered in
    order of first use."""
    row_of = {local_id: row for row, local_id in enumerate(msg.ids.tolist())}
    cameras: dict[str, int] = {}
    owners, indices, values = [], [], []
    for local_id, table in msg.lookup.items():
        for camera, other_id in table.items():
            owners.append(row_of[local_id])
            indices.append(cameras.setdefault(camera, len(cameras)))
            values.append(other_id)
    return {
        "lc": list(cameras),
        "lo": np.array(owners, dtype="<i4").tobytes(),
        "li": np.array(indices, dtype="<i2").tobytes(),
        "lv": np.array(values, dtype="<i8").tobytes(),
    }


def _lookup(reader: WireReader, ids: np.ndarray) -> dict[int, dict[str, int]]:
    """Rebuild the nested tables from the columns, refusing anything the encoder would
    not write: stray indices, repeated cameras or entries, and unused cameras."""
    cameras = reader.typed("lc", list)
    if not all(type(camera) is str for camera in cameras):
        raise reader.fail("lc", "expected a list of strings")
    if len(set(cameras)) != len(cameras):
        raise reader.fail("lc", "camera ids must be unique")
    owners = reader.blob("lo", "<i4", (None,))
    indices = reader.blob("li", "<i2", (len(owners),))
    values = reader.blob("lv", "<i8", (len(owners),))
    if len(owners) and not (0 <= owners.min() and owners.max() < len(ids)):
        raise reader.fail(
            "lo", f"rows must be in [0, {len(ids)}), got {owners.min()} to {owners.max()}"
        )
    if len(indices) and not (0 <= indices.min() and indices.max() < len(cameras)):
        raise reader.fail(
            "li", f"indices must be in [0, {len(cameras)}), got {indices.min()} to {indices.max()}"
        )
    if len(np.unique(indices)) != len(cameras):
        raise reader.fail("lc", "every camera must be used by an entry")
    pairs = owners.astype(np.int64) * len(cameras) + indices
    if len(np.unique(pairs)) != len(pairs):
        raise reader.fail("li", "a tracker may name each camera only once")
    result: dict[int, dict[str, int]] = {}
    columns = zip(owners.tolist(), indices.tolist(), values.tolist(), strict=True)
    for row, index, other_id in columns:
        result.setdefault(int(ids[row]), {})[cameras[index]] = other_id
    return result


def _appearance(reader: WireReader) -> dict[int, np.ndarray]:
    keys = reader.blob("ak", "<i8", (None,))
    sizes = reader.blob("ag", "<i4", (len(keys),))
    blob = reader.typed("ab", bytes)
    if not len(keys):
        if blob:
            raise reader.fail("ab", f"expected no bytes without appearance keys, got {len(blob)}")
        return {}
    if len(np.unique(keys)) != len(keys):
        raise reader.fail("ak", "keys must be unique")
    if (sizes < 1).any():
        raise reader.fail("ag", f"gallery sizes must be >= 1, got {int(sizes.min())}")
    rows = int(sizes.sum(dtype=np.int64))
    dim, leftover = divmod(len(blob), 4 * rows)
    if leftover or dim < 1:
        raise reader.fail(
            "ab", f"{len(blob)} bytes is not {rows} rows of a whole number of <f4 values"
        )
    features = np.frombuffer(blob, dtype="<f4").reshape(rows, dim)
    galleries = np.split(features, np.cumsum(sizes)[:-1])
    return dict(zip(keys.tolist(), galleries, strict=True))
