"""Validated field types shared by every message of the protocol.

Each message is a frozen pydantic model whose fields are declared with the types below,
so a message that exists is internally consistent: scalars have the right type and
range, every array has its documented dtype and shape, floats are finite, and arrays
whose leading axes share a name (``"n"``) agree in length.  Receivers can therefore use
a message without re-checking it.  Arrays are stored as read-only copies, so a message
cannot change after it has been checked.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, Self

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    ValidationInfo,
    model_validator,
)
from pydantic_core import core_schema

SCHEMA_VERSION = 7
"""Version of the wire format; bump it whenever a field changes meaning or layout.
(2: look-up tables travel as columns, and every message names its kind.  3: tracker
messages send u and U only for the rows that carry information.  4: estimates say which
trackers the agent measured itself.  5: sensor frames carry the logo classifier's
output, estimates the classifying agents' beliefs.  6: tracker messages say which
trackers are confirmed.)"""

SYMMETRY_RTOL = 1e-5
"""Allowed asymmetry of a symmetric matrix field, relative to its largest entry.

Products such as H^T R^-1 H computed in float32 are symmetric only up to rounding;
anything larger than this is a bug in the sender, not rounding."""

MAX_CAMERAS = 256
"""Most distinct camera ids one message may name.  The list of them is the only msgpack
array in the wire format, and the decoder's array-length limit is this number: a
hostile message of nested array headers then cannot make the unpacker preallocate more
than a few MiB before it reaches its depth limit."""

# plain ints: np.iinfo's min/max are properties, costly on a per-entry hot path
_INT64_MIN, _INT64_MAX = int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).max)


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


def as_int(value: Any, what: str) -> int:
    """A Python int from anything integer-like (numpy integers included).

    Bools and floats are refused rather than coerced: a float id or frame means the
    sender mixed up fields, and silently truncating it would hide that."""
    if type(value) is int and _INT64_MIN <= value <= _INT64_MAX:
        return value  # the common case (ids decoded from int64 blobs), checked cheaply
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{what}: expected an integer, got bool")
    try:
        result = operator.index(value)
    except TypeError:
        raise ValueError(f"{what}: expected an integer, got {type(value).__name__}") from None
    if not _INT64_MIN <= result <= _INT64_MAX:
        raise ValueError(f"{what}: {result} does not fit in int64")
    return result


def _name(value: Any, info: ValidationInfo) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{info.field_name}: expected a non-empty string, got {value!r}")
    return value


def _integer(minimum: int | None) -> Callable[[Any, ValidationInfo], int]:
    def check(value: Any, info: ValidationInfo) -> int:
        result = as_int(value, info.field_name)
        if minimum is not None and result < minimum:
            raise ValueError(f"{info.field_name}: expected >= {minimum}, got {result}")
        return result

    return check


def _real(minimum: float | None, *, inclusive: bool) -> Callable[[Any, ValidationInfo], float]:
    def check(value: Any, info: ValidationInfo) -> float:
        name = info.field_name
        is_number = isinstance(value, (int, float, np.integer, np.floating))
        if not is_number or isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{name}: expected a number, got {type(value).__name__}")
        result = float(value)
        if not math.isfinite(result):
            raise ValueError(f"{name}: expected a finite number, got {result}")
        if minimum is not None and (result < minimum if inclusive else result <= minimum):
            relation = ">=" if inclusive else ">"
            raise ValueError(f"{name}: expected {relation} {minimum}, got {result}")
        return result

    return check


Name = Annotated[str, BeforeValidator(_name)]
"""A non-empty string: a camera, drone or agent id."""
Count = Annotated[int, BeforeValidator(_integer(0))]
"""An int64 >= 0 (frame indices, frame counts, seeds)."""
Positive = Annotated[int, BeforeValidator(_integer(1))]
"""An int64 >= 1 (image sizes)."""
Real = Annotated[float, BeforeValidator(_real(None, inclusive=True))]
"""A finite float (times, pixel coordinates)."""
NonNegativeReal = Annotated[float, BeforeValidator(_real(0.0, inclusive=True))]
PositiveReal = Annotated[float, BeforeValidator(_real(0.0, inclusive=False))]


def readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def float_array(value: Any, dtype: np.dtype, what: str) -> np.ndarray:
    """A finite copy of ``value`` in float ``dtype``; integer input is accepted, other kinds
    are not.

    Finiteness is checked after the cast, so float64 values beyond the float32 range
    (which would become inf on the wire) are refused here rather than later."""
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{what}: not convertible to an array ({exc})") from None
    if array.size and array.dtype.kind not in "fiu":
        raise ValueError(f"{what}: expected real numbers, got dtype {array.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        array = array.astype(dtype)
    if not np.isfinite(array).all():
        raise ValueError(f"{what}: contains NaN or inf (after conversion to {np.dtype(dtype)})")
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


def _bool_array(value: Any, what: str) -> np.ndarray:
    """A bool copy of ``value``, refusing numbers and (from the wire) bytes other than
    0 and 1, which would not re-encode to the same bytes."""
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{what}: not convertible to an array ({exc})") from None
    if array.size:
        if array.dtype.kind != "b":
            raise ValueError(f"{what}: expected booleans, got dtype {array.dtype}")
        if (array.view(np.uint8) > 1).any():
            raise ValueError(f"{what}: booleans must be bytes 0 or 1")
    return array.astype(bool)


@dataclass(frozen=True)
class Array:
    """Annotation of an array field: ``Annotated[np.ndarray, Array(np.float64, ("n", 4))]``.

    ``shape`` holds fixed lengths (ints) and named ones (strings); every field of a model
    that uses the same name must have the same length there, which the model checks once
    all fields are known.  The wire codecs read the same annotation, so dtype and shape
    are declared once."""

    dtype: type
    shape: tuple[int | str, ...]
    non_negative: bool = False
    symmetric: bool = False
    """The last two axes hold exactly symmetric matrices (near-symmetric input is
    averaged), so only the upper triangle need travel."""
    unique: str = ""
    """If set, the values must be distinct; the text says what they are, for errors."""

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> core_schema.CoreSchema:
        return core_schema.with_info_before_validator_function(
            self._coerce, core_schema.any_schema()
        )

    def empty(self) -> np.ndarray:
        """The array of this field with every named length 0."""
        return np.zeros([d if isinstance(d, int) else 0 for d in self.shape], self.dtype)

    def _coerce(self, value: Any, info: ValidationInfo) -> np.ndarray:
        name = info.field_name
        dtype = np.dtype(self.dtype)
        if dtype.kind == "f":
            array = float_array(value, dtype, name)
        elif dtype.kind == "b":
            array = _bool_array(value, name)
        else:
            array = _int_array(value, dtype, name)
        if array.size == 0 and not self._fits(array.shape):
            array = self.empty()
        if not self._fits(array.shape):
            shape = ", ".join(map(str, self.shape)) + ("," if len(self.shape) == 1 else "")
            raise ValueError(f"{name}: expected shape ({shape}), got {array.shape}")
        if self.non_negative and (array < 0).any():
            raise ValueError(f"{name}: expected values >= 0, got {array.min()}")
        if self.unique and len(np.unique(array)) != len(array):
            raise ValueError(f"{name}: {self.unique} must be unique")
        if self.symmetric:
            array = _symmetrized(array, name)
        return readonly(array)

    def _fits(self, shape: tuple[int, ...]) -> bool:
        return len(shape) == len(self.shape) and all(
            isinstance(want, str) or want == got for want, got in zip(self.shape, shape)
        )


def _symmetrized(matrices: np.ndarray, what: str) -> np.ndarray:
    """Check near-symmetry and return the exactly symmetric average.

    Exact symmetry lets the wire carry only the upper triangle and still round-trip
    bit for bit.  Entries whose mirror has the same bits are kept, so symmetric input
    comes back unchanged; the others are averaged, halving before adding so nothing can
    overflow, and IEEE addition commutes, so the result is symmetric to the bit (a value
    and its mirror that are equal but differ in bits, 0.0 and -0.0, average to 0.0)."""
    transposed = matrices.swapaxes(-1, -2)
    bits = matrices.view(f"u{matrices.itemsize}")
    if matrices.size:
        asymmetry = np.abs(matrices - transposed).max(axis=(-2, -1))
        scale = np.abs(matrices).max(axis=(-2, -1))
        bad = np.flatnonzero(asymmetry > SYMMETRY_RTOL * scale)
        if bad.size:
            k = int(bad[0])
            raise ValueError(
                f"{what}: matrix {k} is not symmetric (max |A - A^T| = "
                f"{asymmetry.flat[k]:.3g}, allowed {SYMMETRY_RTOL * scale.flat[k]:.3g})"
            )
    return np.where(bits == bits.swapaxes(-1, -2), matrices, matrices / 2 + transposed / 2)


PSD_RTOL = 1e-4
"""How far below zero an eigenvalue of an information matrix may be, relative to its
largest, and still count as the float32 rounding of H^T R^-1 H (exactly singular where
nothing was measured; rounding alone stays near 1e-7)."""


def check_semidefinite(matrices: np.ndarray, what: str, *, strict: bool = False) -> None:
    """Refuse (n, k, k) symmetric matrices that are not positive semi-definite (or, with
    ``strict``, not positive definite): an information matrix or covariance with a
    negative eigenvalue is no Gaussian a filter can fuse, whatever its sender meant."""
    if not matrices.size:
        return
    eig = np.linalg.eigvalsh(matrices.astype(np.float64))
    floor = 0.0 if strict else -PSD_RTOL * np.abs(eig).max(axis=1)
    bad = np.flatnonzero(eig[:, 0] <= floor if strict else eig[:, 0] < floor)
    if bad.size:
        k = int(bad[0])
        kind = "positive definite" if strict else "positive semi-definite"
        raise ValueError(f"{what}: matrix {k} is not {kind} (smallest eigenvalue "
                         f"{eig[k, 0]:.3g}, largest {eig[k, -1]:.3g})")


class WireModel(BaseModel):
    """Base of every message: frozen, no extra fields, array fields checked for agreeing
    lengths, and equality that compares arrays by dtype and value."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True, extra="forbid")

    @classmethod
    @cache
    def array_fields(cls) -> dict[str, Array]:
        """Field name -> its ``Array`` annotation, in declaration order."""
        return {
            name: spec
            for name, field in cls.model_fields.items()
            for spec in field.metadata
            if isinstance(spec, Array)
        }

    def __eq__(self, other: object) -> bool:
        """Field-wise equality; arrays must match in dtype, shape and every value.

        Pydantic's default compares ``__dict__`` with ``==``, which is ambiguous for
        numpy arrays."""
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _same(getattr(self, name), getattr(other, name)) for name in type(self).model_fields
        )

    __hash__ = None  # holds arrays, so not hashable even though frozen

    @model_validator(mode="after")
    def _check_lengths(self) -> Self:
        """Named lengths must agree across fields; the first field to use a name sets it."""
        seen: dict[str, tuple[int, str]] = {}
        for name, spec in type(self).array_fields().items():
            shape = getattr(self, name).shape
            for axis, dim in enumerate(spec.shape):
                if not isinstance(dim, str):
                    continue
                length, first = seen.setdefault(dim, (shape[axis], name))
                if shape[axis] != length:
                    where = "rows" if axis == 0 else f"entries along axis {axis}"
                    raise ValueError(
                        f"{name}: expected {length} {where} ({dim} of {first}), got {shape[axis]}"
                    )
        return self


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
