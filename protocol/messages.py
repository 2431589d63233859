"""The per-frame message a camera sends its graph neighbours.

In the Kalman-consensus filter in information form (Casao et al.) each camera shares,
for every tracker it holds, its prediction x̄ (eq. 5) and the information its own
measurements contributed, u = H^T R^-1 z and U = H^T R^-1 H (eq. 3); neighbours add
these up to reach consensus.  Alongside travel the consensus identity of each tracker,
the DTM look-up table (sec. 4.3) and, for new trackers only, appearance features.

The model validates everything on construction, so a ``TrackerMessage`` that exists
is internally consistent: every array has the documented dtype and a shape that agrees
with the number of trackers ``n``, floats are finite and the information matrices are
exactly symmetric.  Receivers can therefore fuse a message without re-checking it.
Arrays are stored as read-only copies, so a message cannot change after it has been
checked (its dicts stay plain dicts: "frozen-ish").
"""

from __future__ import annotations

import operator
from collections.abc import Mapping
from typing import Any, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator, model_validator

SCHEMA_VERSION = 1
"""Version of the wire format; bump it whenever a field changes meaning or layout."""

STATE_DIM = 7
"""Size of the cylinder state (x, y, z, w, h, vx, vy)."""

SYMMETRY_RTOL = 1e-5
"""Allowed asymmetry of an information matrix, relative to its largest entry.

Products such as H^T R^-1 H computed in float32 are symmetric only up to rounding;
anything larger than this is a bug in the sender, not rounding."""

_INT64 = np.iinfo(np.int64)


class ProtocolError(ValueError):
    """Any undecodable or invalid message.

    Decoding raises only this, with one message naming what is wrong (the field, what
    was expected and what was found), so a receiver can drop a bad message from one
    neighbour with a single ``except`` and log why."""


def check_schema_version(version: int) -> None:
    """Refuse any version but this build's; decoders call it before reading anything else,
    since the rest of a message of another version cannot be interpreted."""
    if version != SCHEMA_VERSION:
        raise ProtocolError(f"unsupported schema version {version} (this build speaks {SCHEMA_VERSION})")


# field name -> (dtype, shape after the leading tracker axis, whether values must be >= 0)
_ARRAY_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...], bool]] = {
    "ids": (np.dtype(np.int64), (), False),
    "global_ids": (np.dtype(np.int64), (), False),
    "births": (np.dtype(np.int64), (), True),
    "predictions": (np.dtype(np.float32), (STATE_DIM,), False),
    "info_vectors": (np.dtype(np.float32), (STATE_DIM,), False),
    "info_matrices": (np.dtype(np.float32), (STATE_DIM, STATE_DIM), False),
    "misses": (np.dtype(np.int32), (), True),
}


def _shape_text(tail: tuple[int, ...]) -> str:
    return "(" + ", ".join(["n", *map(str, tail)]) + (",)" if not tail else ")")


def _as_int(value: Any, what: str) -> int:
    """A Python int from anything integer-like (numpy integers included).

    Bools and floats are refused rather than coerced: a float id or frame means the
    sender mixed up fields, and silently truncating it would hide that."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{what}: expected an integer, got bool")
    try:
        result = operator.index(value)
    except TypeError:
        raise ValueError(f"{what}: expected an integer, got {type(value).__name__}") from None
    if not _INT64.min <= result <= _INT64.max:
        raise ValueError(f"{what}: {result} does not fit in int64")
    return result


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _float32_array(value: Any, what: str) -> np.ndarray:
    """A finite float32 copy of ``value``; integer input is accepted, other kinds are not.

    Finiteness is checked after the cast, so float64 values beyond the float32 range
    (which would become inf on the wire) are refused here rather than later."""
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{what}: not convertible to an array ({exc})") from None
    if array.size and array.dtype.kind not in "fiu":
        raise ValueError(f"{what}: expected real numbers, got dtype {array.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        array = array.astype(np.float32)
    if not np.isfinite(array).all():
        raise ValueError(f"{what}: contains NaN or inf (after conversion to float32)")
    return array


def _int_array(value: Any, dtype: np.dtype, what: str) -> np.ndarray:
    """An integer copy of ``value`` in ``dtype``, refusing floats, bools and overflow."""
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{what}: not convertible to an array ({exc})") from None
    if array.size:
        if array.dtype.kind not in "iu":
            raise ValueError(f"{what}: expected integers, got dtype {array.dtype}")
        info = np.iinfo(dtype)
        if array.min() < info.min or array.max() > info.max:
            raise ValueError(f"{what}: values out of range for {dtype}")
    return array.astype(dtype)


class TrackerMessage(BaseModel):
    """Everything one camera tells its neighbours about its trackers in one frame.

    Row ``k`` of every array describes the tracker with local id ``ids[k]``; ``n`` is
    ``len(ids)`` (also ``len(message)``)."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True, extra="forbid")

    sender: str
    """Camera or drone id of the sender."""
    frame: int
    """Frame index (>= 0); cameras are synchronised on it."""
    stamp: float
    """Capture time in seconds."""
    ids: np.ndarray
    """(n,) int64: the sender's local tracker ids, unique."""
    global_ids: np.ndarray
    """(n,) int64: the consensus id of each tracker."""
    births: np.ndarray
    """(n,) int64: frame at which each consensus id was born; the older id wins a tie."""
    predictions: np.ndarray
    """(n, 7) float32: predicted state x̄, eq. (5)."""
    info_vectors: np.ndarray
    """(n, 7) float32: u = H^T R^-1 z summed over the sender's own measurements, eq. (3)."""
    info_matrices: np.ndarray
    """(n, 7, 7) float32: U = H^T R^-1 H, exactly symmetric (only the upper triangle
    travels on the wire)."""
    misses: np.ndarray
    """(n,) int32: frames since the tracker last had a measurement (own or fused)."""
    lookup: dict[int, dict[str, int]] = {}
    """Local id -> {camera id: that camera's local id for the same person}, the DTM
    look-up table (sec. 4.3); trackers with empty tables may be left out."""
    appearance: dict[int, np.ndarray] = {}
    """Local id -> (g, D) float32 gallery features; sent only for new trackers, since
    at D = 512 they dwarf everything else in the message."""
    schema_version: int = SCHEMA_VERSION
    """Wire-format version; a message of another version cannot be represented.  (Not
    called ``schema``: that would shadow pydantic's deprecated ``BaseModel.schema()``
    and warn at import.)"""

    @classmethod
    def empty(cls, sender: str, frame: int, stamp: float) -> Self:
        """A message with no trackers: still sent, so neighbours know the sender is alive
        and has nothing to fuse this frame."""
        arrays = {
            name: np.zeros((0, *tail), dtype) for name, (dtype, tail, _) in _ARRAY_FIELDS.items()
        }
        return cls(sender=sender, frame=frame, stamp=stamp, **arrays)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def __eq__(self, other: object) -> bool:
        """Field-wise equality; arrays must match in dtype, shape and every value.

        Pydantic's default compares ``__dict__`` with ``==``, which is ambiguous for
        numpy arrays."""
        if not isinstance(other, TrackerMessage):
            return NotImplemented
        return all(
            _same(getattr(self, name), getattr(other, name)) for name in type(self).model_fields
        )

    __hash__ = None  # holds arrays, so not hashable even though frozen

    @field_validator("sender", mode="before")
    @classmethod
    def _check_sender(cls, value: Any) -> str:
        if not isinstance(value, str) or not value:
            raise ValueError(f"expected a non-empty string, got {value!r}")
        return value

    @field_validator("frame", "schema_version", mode="before")
    @classmethod
    def _check_int(cls, value: Any, info: ValidationInfo) -> int:
        result = _as_int(value, info.field_name)
        if info.field_name == "frame" and result < 0:
            raise ValueError(f"frame: expected >= 0, got {result}")
        if info.field_name == "schema_version":
            check_schema_version(result)
        return result

    @field_validator("stamp", mode="before")
    @classmethod
    def _check_stamp(cls, value: Any) -> float:
        is_number = isinstance(value, (int, float, np.integer, np.floating))
        if not is_number or isinstance(value, (bool, np.bool_)):
            raise ValueError(f"stamp: expected a number of seconds, got {type(value).__name__}")
        result = float(value)
        if not np.isfinite(result):
            raise ValueError(f"stamp: expected a finite number, got {result}")
        return result

    @field_validator(*_ARRAY_FIELDS, mode="before")
    @classmethod
    def _check_array(cls, value: Any, info: ValidationInfo) -> np.ndarray:
        """Coerce to the field's dtype and per-tracker shape; the agreement of the
        leading axis with ``n`` is checked once all fields are known."""
        name = info.field_name
        dtype, tail, non_negative = _ARRAY_FIELDS[name]
        array = _float32_array(value, name) if dtype.kind == "f" else _int_array(value, dtype, name)
        if array.size == 0:
            array = array.reshape((0, *tail))
        if array.ndim != 1 + len(tail) or array.shape[1:] != tail:
            raise ValueError(f"{name}: expected shape {_shape_text(tail)}, got {array.shape}")
        if non_negative and (array < 0).any():
            raise ValueError(f"{name}: expected values >= 0, got {array.min()}")
        if name == "info_matrices":
            array = _symmetrized(array)
        return _readonly(array)

    @field_validator("lookup", mode="before")
    @classmethod
    def _check_lookup(cls, value: Any) -> dict[int, dict[str, int]]:
        if not isinstance(value, Mapping):
            raise ValueError(f"lookup: expected a mapping, got {type(value).__name__}")
        result: dict[int, dict[str, int]] = {}
        for key, table in value.items():
            local_id = _as_int(key, "lookup key")
            if not isinstance(table, Mapping):
                raise ValueError(
                    f"lookup[{local_id}]: expected a mapping, got {type(table).__name__}"
                )
            entries: dict[str, int] = {}
            for camera, other_id in table.items():
                if not isinstance(camera, str) or not camera:
                    raise ValueError(
                        f"lookup[{local_id}]: camera ids must be non-empty strings, got {camera!r}"
                    )
                entries[camera] = _as_int(other_id, f"lookup[{local_id}][{camera!r}]")
            result[local_id] = entries
        return result

    @field_validator("appearance", mode="before")
    @classmethod
    def _check_appearance(cls, value: Any) -> dict[int, np.ndarray]:
        if not isinstance(value, Mapping):
            raise ValueError(f"appearance: expected a mapping, got {type(value).__name__}")
        result: dict[int, np.ndarray] = {}
        for key, features in value.items():
            local_id = _as_int(key, "appearance key")
            what = f"appearance[{local_id}]"
            array = _float32_array(features, what)
            if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
                raise ValueError(f"{what}: expected shape (g, D) with g, D >= 1, got {array.shape}")
            result[local_id] = _readonly(array)
        dims = {array.shape[1] for array in result.values()}
        if len(dims) > 1:
            raise ValueError(
                f"appearance: all features must have the same length D, got {sorted(dims)}"
            )
        return result

    @model_validator(mode="after")
    def _check_consistency(self) -> Self:
        n = len(self)
        for name in _ARRAY_FIELDS:
            rows = getattr(self, name).shape[0]
            if rows != n:
                raise ValueError(f"{name}: expected {n} rows (one per id), got {rows}")
        if len(np.unique(self.ids)) != n:
            raise ValueError("ids: local tracker ids must be unique")
        known = set(self.ids.tolist())
        for name in ("lookup", "appearance"):
            stray = sorted(set(getattr(self, name)) - known)
            if stray:
                raise ValueError(f"{name}: keys {stray} are not among ids")
        return self


def _symmetrized(matrices: np.ndarray) -> np.ndarray:
    """Check near-symmetry and return the exactly symmetric average.

    Exact symmetry lets the wire carry only the upper triangle and still round-trip
    bit for bit.  The average is taken in float64 so that an already symmetric matrix
    comes back unchanged and huge entries cannot overflow."""
    transposed = matrices.swapaxes(-1, -2)
    if matrices.size:
        asymmetry = np.abs(matrices - transposed).max(axis=(-2, -1))
        scale = np.abs(matrices).max(axis=(-2, -1))
        bad = np.flatnonzero(asymmetry > SYMMETRY_RTOL * scale)
        if bad.size:
            k = int(bad[0])
            raise ValueError(
                f"info_matrices: matrix {k} is not symmetric "
                f"(max |U - U^T| = {asymmetry[k]:.3g}, allowed {SYMMETRY_RTOL * scale[k]:.3g})"
            )
    return ((matrices.astype(np.float64) + transposed) / 2).astype(np.float32)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and np.array_equal(a, b)
        )
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[key], b[key]) for key in a)
    return a == b
