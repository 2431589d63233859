"""Wire format of the per-frame messages cameras exchange with their graph neighbours.

Pure data and bytes: this package knows nothing of the transport (Zenoh) or of files.
"""

from protocol.codec import (
    MAX_MESSAGE_BYTES,
    UPPER_SIZE,
    as_json_bytes,
    decode,
    encode,
    symmetric_from_upper,
    upper_triangle,
)
from protocol.messages import SCHEMA_VERSION, STATE_DIM, ProtocolError, TrackerMessage

__all__ = [
    "MAX_MESSAGE_BYTES",
    "SCHEMA_VERSION",
    "STATE_DIM",
    "UPPER_SIZE",
    "ProtocolError",
    "TrackerMessage",
    "as_json_bytes",
    "decode",
    "encode",
    "symmetric_from_upper",
    "upper_triangle",
]
