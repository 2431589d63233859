"""Msgpack machinery shared by the codecs of every message kind.

Every message is a msgpack map with short keys; ``k`` names its kind and ``v`` the
schema version.  Arrays travel as raw little-endian ``bin`` blobs, not lists of numbers:
that is several times smaller, keeps floats bit-exact, and decodes with one
``np.frombuffer`` instead of a Python loop.  Shapes are implied rather than sent: the
first blob of a named length ``n`` fixes it from its byte count and every later blob
must match exactly.  Symmetric 7 x 7 matrices send only their upper triangle (28 of 49
values).

A codec is declared as a ``Layout``: the model's fields in wire order, each ``Scalar``
or ``Blob`` (whose dtype and shape come from the model's ``Array`` annotation), plus
``Dim`` entries for lengths that an empty array could not imply.

Decoding treats its input as hostile: the size is checked before unpacking, msgpack
runs with tight limits (the only msgpack array in any message is a short list of camera
ids; no ext types), version and kind are checked before anything else, and every
failure surfaces as ``ProtocolError`` naming the field at fault.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from protocol.fields import (
    MAX_CAMERAS,
    SCHEMA_VERSION,
    Array,
    ProtocolError,
    WireModel,
    check_schema_version,
)
from protocol.messages import STATE_DIM

MAX_MESSAGE_BYTES = 8 * 1024 * 1024
"""Largest message a decoder accepts by default, checked before any parsing."""

UPPER_SIZE = STATE_DIM * (STATE_DIM + 1) // 2
"""Number of values in the upper triangle of a 7 x 7 symmetric matrix (28)."""

_UPPER_ROWS, _UPPER_COLS = np.triu_indices(STATE_DIM)

_M = TypeVar("_M", bound=WireModel)

_MAX_STR_LEN = 1024  # ids, kinds and events are short names
_MAX_MAP_LEN = 64  # only the top-level map, with a few more keys than any message has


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


class WireReader:
    """An unpacked message map of a known kind, with typed accessors whose errors name
    the field behind each key."""

    def __init__(self, data: Any, kind: str, names: Mapping[str, str], max_bytes: int):
        """Unpack ``data`` and check, in this order, its size, the map, the schema version,
        the kind and that no key is unknown; ``names`` maps wire keys to field names."""
        self.names = {"v": "schema_version", "k": "kind", **names}
        self.max_bytes = max_bytes
        self.wire = _unpack(data, max_bytes)
        check_schema_version(self.typed("v", int))
        got = self.typed("k", str)
        if got != kind:
            raise ProtocolError(f"expected a {kind} message, got {got}")
        unknown = sorted(map(repr, self.wire.keys() - self.names.keys()))
        if unknown:
            raise ProtocolError(f"unknown wire keys {', '.join(unknown)}")

    def where(self, key: str) -> str:
        return f"field {self.names[key]} (wire key {key!r})"

    def field(self, key: str) -> Any:
        try:
            return self.wire[key]
        except KeyError:
            raise ProtocolError(f"missing {self.where(key)}") from None

    def typed(self, key: str, kind: type) -> Any:
        """A value of exactly the msgpack type the encoder writes; bools (which Python
        counts as ints) and lax conversions are refused."""
        value = self.field(key)
        if type(value) is not kind:
            raise self.fail(key, f"expected {kind.__name__}, got {type(value).__name__}")
        return value

    def blob(self, key: str, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
        """An array of ``shape`` read from a bin field; at most one ``None`` length is
        inferred from the byte count."""
        value = self.typed(key, bytes)
        row = math.prod(d for d in shape if d is not None) * np.dtype(dtype).itemsize
        if None in shape:
            if len(value) % row:
                raise self.fail(
                    key, f"{len(value)} bytes is not a whole number of "
                    f"{row // np.dtype(dtype).itemsize} x {dtype} values"
                )
            shape = tuple(len(value) // row if d is None else d for d in shape)
        elif len(value) != row:
            count = row // np.dtype(dtype).itemsize
            raise self.fail(key, f"expected {row} bytes ({count} x {dtype}), got {len(value)}")
        return np.frombuffer(value, dtype=dtype).reshape(shape)

    def fail(self, key: str, problem: str) -> ProtocolError:
        """The error for a field whose content the codec itself rejects."""
        return ProtocolError(f"{self.where(key)}: {problem}")


def _unpack(data: Any, max_bytes: int) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected bytes, got {type(data).__name__}")
    size = memoryview(data).nbytes
    if size > max_bytes:
        raise ProtocolError(f"message is {size} bytes, over the limit of {max_bytes}")
    try:
        wire = msgpack.unpackb(
            data,
            raw=False,
            max_bin_len=max_bytes,
            max_str_len=_MAX_STR_LEN,
            max_array_len=MAX_CAMERAS,
            max_map_len=_MAX_MAP_LEN,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises many unrelated types for bad input
        raise ProtocolError(f"not a valid msgpack message: {type(exc).__name__}: {exc}") from None
    if not isinstance(wire, dict):
        raise ProtocolError(f"expected a msgpack map at the top level, got {type(wire).__name__}")
    return wire


def build(model: type[_M], fields: dict[str, Any]) -> _M:
    """Construct ``model``, turning its validation errors into one ``ProtocolError``."""
    try:
        return model(**fields)
    except ValidationError as exc:
        raise ProtocolError(_describe(exc)) from None


def _describe(exc: ValidationError) -> str:
    """One line per problem found by the model, without pydantic's boilerplate."""
    problems = []
    for error in exc.errors():
        cause = error.get("ctx", {}).get("error")
        text = str(cause) if cause is not None else error["msg"]
        where = ".".join(map(str, error["loc"]))
        problems.append(f"{where}: {text}" if where and not text.startswith(where) else text)
    return "invalid message: " + "; ".join(problems)


@dataclass(frozen=True)
class Scalar:
    """A model field sent as a plain msgpack value of type ``kind``."""

    key: str
    field: str
    kind: type


@dataclass(frozen=True)
class Blob:
    """An ``Array`` field of the model sent as a little-endian bin blob."""

    key: str
    field: str


@dataclass(frozen=True)
class Dim:
    """A named length sent as an int, for lengths that an empty array cannot imply
    (a feature length D when there are no rows)."""

    key: str
    dim: str


class Layout(Generic[_M]):
    """How one model maps onto the wire; see the module docstring."""

    def __init__(
        self,
        model: type[_M],
        kind: str,
        *entries: Scalar | Blob | Dim,
        extra: Mapping[str, str] | None = None,
    ):
        """``entries`` in the order they are read; ``extra`` names the keys a codec writes
        and reads itself (via ``pack``'s keyword arguments and the reader ``read``
        returns)."""
        self.model, self.kind, self.entries = model, kind, entries
        self.specs = model.array_fields()
        self.names = {
            entry.key: entry.field if not isinstance(entry, Dim) else f"length {entry.dim}"
            for entry in entries
        } | dict(extra or {})
        self._dim_source: dict[str, tuple[str, int]] = {}
        known: set[str] = set()
        for entry in entries:
            if isinstance(entry, Dim):
                known.add(entry.dim)
            elif isinstance(entry, Blob):
                # A length inferred from the byte count must be the blob's only named one:
                # another (possibly 0) would make the count ambiguous.
                named = {
                    dim: axis
                    for axis, dim in enumerate(self.specs[entry.field].shape)
                    if isinstance(dim, str)
                }
                if named.keys() - known and len(named) > 1:
                    raise TypeError(f"{kind} layout: {entry.field} cannot infer its lengths")
                for dim, axis in named.items():
                    self._dim_source.setdefault(dim, (entry.field, axis))
                known.update(named)

    def pack(self, msg: WireModel, **extra: Any) -> bytes:
        """Msgpack bytes of a (by construction valid) message, plus codec-specific keys."""
        wire: dict[str, Any] = {"k": self.kind, "v": SCHEMA_VERSION}
        for entry in self.entries:
            if isinstance(entry, Scalar):
                wire[entry.key] = getattr(msg, entry.field)
            elif isinstance(entry, Dim):
                field, axis = self._dim_source[entry.dim]
                wire[entry.key] = getattr(msg, field).shape[axis]
            else:
                spec = self.specs[entry.field]
                array = getattr(msg, entry.field)
                if spec.symmetric:
                    array = upper_triangle(array)
                wire[entry.key] = array.astype(_wire_dtype(spec)).tobytes()
        return msgpack.packb(wire | extra, use_bin_type=True)

    def read(self, data: Any, max_bytes: int) -> tuple[WireReader, dict[str, Any]]:
        """The reader and the model fields this layout declares, before validation."""
        reader = WireReader(data, self.kind, self.names, max_bytes)
        fields: dict[str, Any] = {}
        dims: dict[str, int] = {}
        for entry in self.entries:
            if isinstance(entry, Scalar):
                fields[entry.field] = reader.typed(entry.key, entry.kind)
            elif isinstance(entry, Dim):
                length = reader.typed(entry.key, int)
                if not 0 <= length <= max_bytes:
                    raise reader.fail(entry.key, f"expected 0 to {max_bytes}, got {length}")
                dims[entry.dim] = length
            else:
                spec = self.specs[entry.field]
                shape = [dims.get(d) if isinstance(d, str) else d for d in spec.shape]
                if spec.symmetric:
                    shape[-2:] = [UPPER_SIZE]
                array = reader.blob(entry.key, _wire_dtype(spec), tuple(shape))
                for axis, dim in enumerate(spec.shape):
                    if isinstance(dim, str):
                        dims[dim] = array.shape[axis]
                fields[entry.field] = symmetric_from_upper(array) if spec.symmetric else array
        return reader, fields

    def decode(self, data: Any, max_bytes: int) -> _M:
        """Parse and validate a message of this layout; raises only ``ProtocolError``."""
        return build(self.model, self.read(data, max_bytes)[1])


def _wire_dtype(spec: Array) -> str:
    return np.dtype(spec.dtype).newbyteorder("<").str
