"""The per-frame message a camera sends its graph neighbours.

In the Kalman-consensus filter in information form (Casao et al.) each camera shares,
for every tracker it holds, its prediction x̄ (eq. 5) and the information its own
measurements contributed, u = H^T R^-1 z and U = H^T R^-1 H (eq. 3); neighbours add
these up to reach consensus.  Alongside travel the consensus identity of each tracker,
the DTM look-up table (sec. 4.3) and, for new trackers only, appearance features.

Validation on construction follows ``protocol.fields``: a ``TrackerMessage`` that exists
is internally consistent (and the information matrices are exactly symmetric), so a
receiver can fuse it without re-checking.  Its dicts stay plain dicts: "frozen-ish".
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Self

import numpy as np
from pydantic import ValidationInfo, field_validator, model_validator

from protocol.fields import (
    MAX_CAMERAS,
    SCHEMA_VERSION,
    Array,
    Count,
    Name,
    Real,
    WireModel,
    as_int,
    check_schema_version,
    check_semidefinite,
    float_array,
    readonly,
)

STATE_DIM = 7
"""Size of the cylinder state (x, y, z, w, h, vx, vy)."""


class TrackerMessage(WireModel):
    """Everything one camera tells its neighbours about its trackers in one frame.

    Row ``k`` of every array describes the tracker with local id ``ids[k]``; ``n`` is
    ``len(ids)`` (also ``len(message)``)."""

    sender: Name
    """Camera or drone id of the sender."""
    frame: Count
    """Frame index (>= 0); cameras are synchronised on it."""
    stamp: Real
    """Capture time in seconds."""
    ids: Annotated[np.ndarray, Array(np.int64, ("n",), unique="local tracker ids")]
    """(n,) int64: the sender's local tracker ids, unique."""
    global_ids: Annotated[np.ndarray, Array(np.int64, ("n",))]
    """(n,) int64: the consensus id of each tracker."""
    births: Annotated[np.ndarray, Array(np.int64, ("n",), non_negative=True)]
    """(n,) int64: frame at which each consensus id was born; the older id wins a tie."""
    predictions: Annotated[np.ndarray, Array(np.float32, ("n", STATE_DIM))]
    """(n, 7) float32: predicted state x̄, eq. (5)."""
    info_vectors: Annotated[np.ndarray, Array(np.float32, ("n", STATE_DIM))]
    """(n, 7) float32: u = H^T R^-1 z summed over the sender's own measurements, eq. (3)."""
    info_matrices: Annotated[
        np.ndarray, Array(np.float32, ("n", STATE_DIM, STATE_DIM), symmetric=True)
    ]
    """(n, 7, 7) float32: U = H^T R^-1 H, exactly symmetric (only the upper triangle
    travels on the wire)."""
    misses: Annotated[np.ndarray, Array(np.int32, ("n",), non_negative=True)]
    """(n,) int32: frames since the tracker last had a measurement (own or fused)."""
    confirmed: Annotated[np.ndarray, Array(np.bool_, ("n",))]
    """(n,) bool: the tracker is confirmed.  A sender that announces tentative trackers
    (:attr:`camera_agent.tracks.TrackerConfig.announce_tentative`) lets a neighbour's
    detection of the same person confirm them; a receiver links them but never copies
    them."""
    lookup: dict[int, dict[str, int]] = {}
    """Local id -> {camera id: that camera's local id for the same person}, the DTM
    look-up table (sec. 4.3).  Empty tables are dropped on construction (the wire has
    no way to say "a table with no entries", and a missing table means the same); at
    most ``MAX_CAMERAS`` distinct cameras may appear."""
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
        arrays = {name: spec.empty() for name, spec in cls.array_fields().items()}
        return cls(sender=sender, frame=frame, stamp=stamp, **arrays)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @field_validator("schema_version", mode="before")
    @classmethod
    def _check_version(cls, value: Any, info: ValidationInfo) -> int:
        result = as_int(value, info.field_name)
        check_schema_version(result)
        return result

    @field_validator("info_matrices")
    @classmethod
    def _check_information(cls, matrices: np.ndarray) -> np.ndarray:
        check_semidefinite(matrices, "info_matrices")
        return matrices

    @field_validator("lookup", mode="before")
    @classmethod
    def _check_lookup(cls, value: Any) -> dict[int, dict[str, int]]:
        if not isinstance(value, Mapping):
            raise ValueError(f"lookup: expected a mapping, got {type(value).__name__}")
        result: dict[int, dict[str, int]] = {}
        cameras: set[str] = set()
        for key, table in value.items():
            local_id = as_int(key, "lookup key")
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
                entries[camera] = as_int(other_id, f"lookup[{local_id}][{camera!r}]")
            if entries:
                result[local_id] = entries
                cameras.update(entries)
        if len(cameras) > MAX_CAMERAS:
            raise ValueError(f"lookup: names {len(cameras)} cameras, at most {MAX_CAMERAS} allowed")
        return result

    @field_validator("appearance", mode="before")
    @classmethod
    def _check_appearance(cls, value: Any) -> dict[int, np.ndarray]:
        if not isinstance(value, Mapping):
            raise ValueError(f"appearance: expected a mapping, got {type(value).__name__}")
        result: dict[int, np.ndarray] = {}
        for key, features in value.items():
            local_id = as_int(key, "appearance key")
            what = f"appearance[{local_id}]"
            array = float_array(features, np.float32, what)
            if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
                raise ValueError(f"{what}: expected shape (g, D) with g, D >= 1, got {array.shape}")
            result[local_id] = readonly(array)
        dims = {array.shape[1] for array in result.values()}
        if len(dims) > 1:
            raise ValueError(
                f"appearance: all features must have the same length D, got {sorted(dims)}"
            )
        return result

    @model_validator(mode="after")
    def _check_keys(self) -> Self:
        known = set(self.ids.tolist())
        for name in ("lookup", "appearance"):
            stray = sorted(set(getattr(self, name)) - known)
            if stray:
                raise ValueError(f"{name}: keys {stray} are not among ids")
        return self
