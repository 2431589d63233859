"""Wire format of the messages exchanged in the camera mesh: trackers between cameras
(``codec``), and sensor frames, ground truth, estimates and control (``frames``).

Pure data and bytes: this package knows nothing of the transport (Zenoh) or of files.
"""

from protocol.codec import as_json_bytes, decode, encode, tracker_count
from protocol.fields import MAX_CAMERAS, SCHEMA_VERSION, ProtocolError
from protocol.frames import (
    BeliefMessage,
    ControlMessage,
    EstimatesMessage,
    PoseMessage,
    SensorMessage,
    TruthMessage,
    ViewpointMessage,
    decode_belief,
    decode_control,
    decode_estimates,
    decode_pose,
    decode_sensor,
    decode_truth,
    decode_viewpoint,
    encode_belief,
    encode_control,
    encode_estimates,
    encode_pose,
    encode_sensor,
    encode_truth,
    encode_viewpoint,
    estimates_origin,
    sensor_frame,
)
from protocol.messages import STATE_DIM, TrackerMessage
from protocol.wire import (
    MAX_MESSAGE_BYTES,
    UPPER_SIZE,
    symmetric_from_upper,
    upper_triangle,
)

__all__ = [
    "BeliefMessage",
    "MAX_CAMERAS",
    "MAX_MESSAGE_BYTES",
    "SCHEMA_VERSION",
    "STATE_DIM",
    "UPPER_SIZE",
    "ControlMessage",
    "EstimatesMessage",
    "PoseMessage",
    "ProtocolError",
    "SensorMessage",
    "TrackerMessage",
    "TruthMessage",
    "ViewpointMessage",
    "as_json_bytes",
    "decode",
    "decode_belief",
    "decode_control",
    "decode_estimates",
    "decode_pose",
    "decode_sensor",
    "decode_truth",
    "decode_viewpoint",
    "encode",
    "encode_belief",
    "encode_control",
    "encode_estimates",
    "encode_pose",
    "encode_sensor",
    "encode_truth",
    "encode_viewpoint",
    "estimates_origin",
    "sensor_frame",
    "symmetric_from_upper",
    "tracker_count",
    "upper_triangle",
]
