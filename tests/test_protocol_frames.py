"""Tests of the sensor, truth, estimates and control messages and their wire format."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from protocol import (
    SCHEMA_VERSION,
    STATE_DIM,
    UPPER_SIZE,
    BeliefMessage,
    ControlMessage,
    EstimatesMessage,
    ProtocolError,
    SensorMessage,
    TruthMessage,
    decode_belief,
    decode_control,
    decode_estimates,
    decode_sensor,
    decode_truth,
    encode_belief,
    encode_control,
    encode_estimates,
    encode_sensor,
    encode_truth,
)

# Values whose decimal or float32 forms would not survive: thirds, subnormals, -0.0.
AWKWARD = np.array([1 / 3, np.pi, 5e-324, -0.0, 1e308, -2.5e-310, 0.1])


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_sensor(n: int, dim: int = 8, seed: int = 0) -> SensorMessage:
    rng = np.random.default_rng(seed)
    boxes = rng.uniform(0, 640, size=(n, 4))
    boxes.flat[: min(boxes.size, len(AWKWARD))] = AWKWARD[: boxes.size]
    return SensorMessage(
        camera_id="cam2", frame=17, time=17 / 30, focal=812.5, cx=319.5, cy=239.5,
        width=640, height=480, rotation=rotation_z(0.3) @ rotation_z(1 / 3),
        position=[1 / 3, -2.0, 4.5], boxes=boxes, depth=rng.normal(10, 3, size=n),
        features=rng.normal(size=(n, dim)).astype(np.float32),
        class_probs=rng.dirichlet(np.ones(6), size=n), class_observed=rng.random(n) < 0.5,
    )


def make_truth(m: int, seed: int = 1) -> TruthMessage:
    rng = np.random.default_rng(seed)
    positions = rng.normal(size=(m, 3)) * 20
    positions.flat[: min(positions.size, len(AWKWARD))] = AWKWARD[: positions.size]
    return TruthMessage(
        frame=17, time=17 / 30, ids=rng.choice(1000, size=m, replace=False),
        positions=positions, velocities=rng.normal(size=(m, 2)),
        headings=rng.uniform(-np.pi, np.pi, size=m), radii=rng.uniform(0.2, 0.3, size=m),
        heights=rng.uniform(1.5, 1.9, size=m), classes=rng.integers(0, 4, size=m),
    )


def make_estimates(n: int, seed: int = 2) -> EstimatesMessage:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, STATE_DIM, STATE_DIM))
    covariance = a @ a.swapaxes(1, 2)  # symmetric only up to rounding
    return EstimatesMessage(
        sender="cam2", frame=17, stamp=4.25, cycle_ms=3.25, ids=np.arange(n) + 100,
        global_ids=rng.integers(0, 1 << 40, size=n), x=rng.normal(size=(n, STATE_DIM)),
        P=covariance, measured=rng.random(n) < 0.5, beliefs=rng.dirichlet(np.ones(6), size=n),
    )


def make_belief(n: int, seed: int = 3) -> BeliefMessage:
    rng = np.random.default_rng(seed)
    log = np.log(rng.dirichlet(np.ones(6), size=n))
    log.flat[: min(log.size, len(AWKWARD))] = AWKWARD[: log.size]
    return BeliefMessage(sender="drone1", frame=17, ids=rng.choice(1 << 40, size=n, replace=False),
                         log_evidence=log)


CODECS = {
    "sensor": (make_sensor, encode_sensor, decode_sensor),
    "truth": (make_truth, encode_truth, decode_truth),
    "estimates": (make_estimates, encode_estimates, decode_estimates),
    "belief": (make_belief, encode_belief, decode_belief),
    "control": (
        lambda n: ControlMessage(event="end", frames=n, seed=42), encode_control, decode_control
    ),
}


def wire_of(kind: str, n: int = 3) -> dict:
    make, encode, _ = CODECS[kind]
    return msgpack.unpackb(encode(make(n)))


def pack(wire: dict) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


def bits(array: np.ndarray) -> bytes:
    return array.dtype.str.encode() + str(array.shape).encode() + array.tobytes()


# --- round trips -------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, 1, 5])
@pytest.mark.parametrize("kind", CODECS)
def test_round_trip_is_bit_exact(kind, n):
    make, encode, decode = CODECS[kind]
    msg = make(n)
    back = decode(encode(msg))
    assert back == msg
    for name, value in msg:
        if isinstance(value, np.ndarray):
            assert bits(getattr(back, name)) == bits(value), name
        else:
            assert type(getattr(back, name)) is type(value) and getattr(back, name) == value


def test_awkward_float64_values_survive():
    back = decode_sensor(encode_sensor(make_sensor(2)))
    sent = back.boxes.ravel()[: len(AWKWARD)]
    assert sent.view(np.uint64).tolist() == AWKWARD.view(np.uint64).tolist()
    assert back.time == 17 / 30 and back.position[0] == 1 / 3


def test_empty_sensor_keeps_its_feature_length():
    msg = make_sensor(0, dim=512)
    assert decode_sensor(encode_sensor(msg)).features.shape == (0, 512)


def test_dtypes_and_shapes_after_decoding():
    sensor = decode_sensor(encode_sensor(make_sensor(4, dim=6)))
    assert sensor.boxes.dtype == np.float64 and sensor.boxes.shape == (4, 4)
    assert sensor.features.dtype == np.float32 and sensor.features.shape == (4, 6)
    assert sensor.rotation.shape == (3, 3) and len(sensor) == 4
    estimates = decode_estimates(encode_estimates(make_estimates(3)))
    assert estimates.P.dtype == np.float64 and estimates.P.shape == (3, STATE_DIM, STATE_DIM)
    assert len(estimates) == 3 and len(make_truth(6)) == 6


def test_covariance_is_exactly_symmetric_and_travels_as_upper_triangle():
    msg = make_estimates(3)
    np.testing.assert_array_equal(msg.P, msg.P.swapaxes(1, 2))
    assert len(wire_of("estimates")["P"]) == 3 * UPPER_SIZE * 8
    symmetric = msg.P.copy()
    assert bits(EstimatesMessage(**{**dict(msg), "P": symmetric}).P) == bits(symmetric)


def test_decoded_arrays_do_not_alias_the_input_buffer():
    data = bytearray(encode_truth(make_truth(3)))
    back = decode_truth(data)
    before = back.positions.copy()
    data[:] = bytes(len(data))
    np.testing.assert_array_equal(back.positions, before)
    with pytest.raises(ValueError):
        back.positions[0, 0] = 1.0


# --- validation on construction ----------------------------------------------------


@pytest.mark.parametrize(
    "make, change, match",
    [
        (make_sensor, {"boxes": np.zeros((3, 3))}, r"boxes: expected shape \(n, 4\)"),
        (make_sensor, {"depth": np.zeros(2)}, r"depth: expected 3 rows \(n of boxes\), got 2"),
        (make_sensor, {"features": np.zeros((4, 8))}, "features: expected 3 rows"),
        (make_sensor, {"features": np.zeros(3)}, r"features: expected shape \(n, D\)"),
        (make_sensor, {"rotation": np.eye(3)[:2]}, r"rotation: expected shape \(3, 3\)"),
        (make_sensor, {"rotation": 2 * np.eye(3)}, "rotation: not orthonormal"),
        (make_sensor, {"rotation": -np.eye(3)}, "rotation: determinant"),
        (make_sensor, {"position": [1.0, 2.0]}, r"position: expected shape \(3,\)"),
        (make_sensor, {"boxes": np.full((3, 4), np.nan)}, "boxes: contains NaN"),
        (make_sensor, {"boxes": np.zeros((3, 4), dtype=complex)}, "boxes: expected real numbers"),
        (make_sensor, {"width": 0}, "width: expected >= 1"),
        (make_sensor, {"focal": 0.0}, "focal: expected > 0"),
        (make_sensor, {"time": float("inf")}, "time: expected a finite number"),
        (make_sensor, {"camera_id": ""}, "camera_id: expected a non-empty string"),
        (make_sensor, {"frame": 2.0}, "frame: expected an integer"),
        (make_sensor, {"class_probs": np.full((3, 6), 0.2)}, "class_probs: every row must be "
                                                             "positive and sum to 1"),
        (make_sensor, {"class_probs": np.eye(3, 6)}, "class_probs: every row must be positive"),
        (make_sensor, {"class_probs": np.ones((3, 1))}, "class_probs: need at least 2 classes"),
        (make_sensor, {"class_observed": [True]}, "class_observed: expected 3 rows"),
        (make_truth, {"ids": [1, 1, 2]}, "ids: person ids must be unique"),
        (make_truth, {"positions": np.zeros((3, 2))}, r"positions: expected shape \(m, 3\)"),
        (make_truth, {"velocities": np.zeros((2, 2))}, "velocities: expected 3 rows"),
        (make_truth, {"radii": [0.2, -0.1, 0.3]}, "radii: expected values >= 0"),
        (make_truth, {"classes": [0.0, 1.0, 2.0]}, "classes: expected integers"),
        (make_estimates, {"P": np.zeros((3, 7, 6))}, r"P: expected shape \(n, 7, 7\)"),
        (make_estimates, {"P": np.triu(np.ones((3, 7, 7)))}, "P: matrix 0 is not symmetric"),
        (make_estimates, {"x": np.zeros((2, 7))}, "x: expected 3 rows"),
        (make_estimates, {"ids": [5, 5, 6]}, "ids: local tracker ids must be unique"),
        (make_estimates, {"cycle_ms": -1.0}, "cycle_ms: expected >= 0"),
        (make_estimates, {"measured": [1, 0, 1]}, "measured: expected booleans"),
        (make_estimates, {"measured": [True]}, "measured: expected 3 rows"),
        (make_estimates, {"beliefs": np.zeros((2, 6))}, "beliefs: expected 3 rows"),
        (make_estimates, {"beliefs": -np.ones((3, 6))}, "beliefs: expected values >= 0"),
    ],
)
def test_construction_rejects_invalid_fields(make, change, match):
    with pytest.raises(ValidationError, match=match):
        type(make(3))(**{**dict(make(3)), **change})


@pytest.mark.parametrize(
    "change", [{"event": "pause"}, {"frames": -1}, {"seed": True}, {"extra": 1}]
)
def test_control_rejects_invalid_fields(change):
    with pytest.raises(ValidationError):
        ControlMessage(**{"event": "start", "frames": 10, "seed": 1, **change})


# --- decoding hostile input --------------------------------------------------------


@pytest.mark.parametrize("sent", CODECS)
@pytest.mark.parametrize("expected", CODECS)
def test_wrong_kind_is_rejected(expected, sent):
    make, encode, _ = CODECS[sent]
    decode = CODECS[expected][2]
    data = encode(make(2))
    if sent == expected:
        decode(data)
    else:
        with pytest.raises(ProtocolError, match=f"^expected an? {expected} message, got {sent}$"):
            decode(data)


@pytest.mark.parametrize("kind", CODECS)
def test_wrong_version_is_reported_before_anything_else(kind):
    wire = wire_of(kind)
    wire["v"], wire["k"] = 1, "something else"
    expected = rf"^unsupported schema version 1 \(this build speaks {SCHEMA_VERSION}\)$"
    with pytest.raises(ProtocolError, match=expected):
        CODECS[kind][2](pack(wire))


@pytest.mark.parametrize("kind", CODECS)
def test_every_missing_key_names_the_field(kind):
    wire = wire_of(kind)
    for key in wire:
        with pytest.raises(ProtocolError, match=f"missing field .*'{key}'"):
            CODECS[kind][2](pack({k: v for k, v in wire.items() if k != key}))


@pytest.mark.parametrize("kind", CODECS)
def test_unknown_key_is_rejected(kind):
    with pytest.raises(ProtocolError, match="unknown wire keys 'zz'"):
        CODECS[kind][2](pack({**wire_of(kind), "zz": 1}))


@pytest.mark.parametrize("kind", CODECS)
def test_oversized_input_is_rejected(kind):
    make, encode, decode = CODECS[kind]
    data = encode(make(3))
    with pytest.raises(ProtocolError, match="over the limit"):
        decode(data, max_bytes=len(data) - 1)
    assert decode(data, max_bytes=len(data)) == make(3)


@pytest.mark.parametrize(
    "kind, key, value, match",
    [
        ("sensor", "b", b"\x00" * 8, r"boxes.*expected 96 bytes \(12 x <f8\), got 8"),
        ("sensor", "d", b"\x00" * 7, "depth.*not a whole number"),
        ("sensor", "x", b"\x00" * 4, r"features.*expected 96 bytes"),
        ("sensor", "D", -1, "length D.*expected 0 to"),
        ("sensor", "D", 2.0, "length D.*expected int"),
        ("sensor", "R", b"\x00" * 64, "rotation.*expected 72 bytes"),
        ("sensor", "R", np.zeros(9).tobytes(), "rotation: not orthonormal"),
        ("sensor", "w", 640.0, "width.*expected int"),
        ("sensor", "t", 1, "time.*expected float"),
        ("sensor", "c", b"cam2", "camera_id.*expected str"),
        ("truth", "p", b"\x00" * 8, "positions.*expected 72 bytes"),
        ("truth", "i", np.array([1, 1, 2], "<i8").tobytes(), "ids: person ids must be unique"),
        ("truth", "r", np.full(3, np.nan).tobytes(), "radii: contains NaN"),
        ("estimates", "P", b"\x00" * (3 * 49 * 8), "P.*expected 672 bytes"),
        ("estimates", "x", np.full(21, np.inf).tobytes(), "x: contains NaN or inf"),
        ("estimates", "m", b"\x01\x02\x00", "measured: booleans must be bytes 0 or 1"),
        ("estimates", "m", b"\x01", r"measured.*expected 3 bytes \(3 x \|b1\), got 1"),
        ("control", "e", "pause", "event"),
        ("control", "n", -5, "frames: expected >= 0"),
        ("control", "r", True, "seed.*expected int"),
    ],
)
def test_wrong_field_contents_name_the_field(kind, key, value, match):
    wire = wire_of(kind)
    wire[key] = value
    with pytest.raises(ProtocolError, match=match):
        CODECS[kind][2](pack(wire))


@pytest.mark.parametrize("data", [b"", b"\xc1", pack([1, 2]), pack({1: 2}), pack("sensor")])
def test_garbage_raises_protocol_error(data):
    with pytest.raises(ProtocolError):
        decode_sensor(data)


# --- fuzzing -------------------------------------------------------------------------


@pytest.mark.parametrize("kind", CODECS)
def test_truncation_at_every_offset(kind):
    make, encode, decode = CODECS[kind]
    data = encode(make(3))
    for end in range(len(data)):
        with pytest.raises(ProtocolError):
            decode(data[:end])


@pytest.mark.parametrize("kind", CODECS)
def test_random_byte_flips(kind):
    make, encode, decode = CODECS[kind]
    rng = np.random.default_rng(4)
    data = np.frombuffer(encode(make(3)), np.uint8)
    for _ in range(200):
        corrupted = data.copy()
        where = rng.choice(len(data), size=rng.integers(1, 6), replace=False)
        corrupted[where] = rng.integers(0, 256, size=len(where))
        try:
            result = decode(corrupted.tobytes())
        except ProtocolError:
            continue
        assert type(result) is type(make(3))


def test_header_readers_read_the_frame_and_reject_other_kinds():
    from protocol import (encode_estimates, encode_sensor, encode_truth, estimates_origin,
                          sensor_frame)
    msg, sensed = make_estimates(3), make_sensor(4)
    assert estimates_origin(encode_estimates(msg)) == (msg.sender, msg.frame)
    assert sensor_frame(encode_sensor(sensed)) == sensed.frame
    for read in (estimates_origin, sensor_frame):
        with pytest.raises(ProtocolError, match="got truth"):
            read(encode_truth(make_truth(2)))
        with pytest.raises(ProtocolError):
            read(b"\x00\x01")


def test_pose_and_viewpoint_messages_round_trip_and_refuse_bad_input():
    import numpy as np
    import pytest

    from protocol import (PoseMessage, ProtocolError, ViewpointMessage, decode_pose,
                          decode_viewpoint, encode_pose, encode_viewpoint)
    pose = PoseMessage(sender="drone1", time=2.5, position=np.array([1.0, 2.0, 10.0]),
                       yaw_deg=-30.0)
    back = decode_pose(encode_pose(pose))
    assert back.sender == "drone1" and back.yaw_deg == -30.0
    np.testing.assert_array_equal(back.position, pose.position)
    view = ViewpointMessage(drone="drone2", time=0.0, position=np.array([5.0, 6.0, 9.0]),
                            yaw_deg=90.0)
    assert decode_viewpoint(encode_viewpoint(view)).drone == "drone2"
    with pytest.raises(ProtocolError, match="expected a pose message"):
        decode_pose(encode_viewpoint(view))
    with pytest.raises(ProtocolError):
        decode_viewpoint(b"\x93not a message")
    with pytest.raises(ValueError, match="NaN"):
        PoseMessage(sender="d", time=0.0, position=np.array([np.nan, 0.0, 0.0]), yaw_deg=0.0)


def test_belief_message_refuses_repeated_ids_and_bad_evidence():
    log = np.log(np.full((2, 6), 1 / 6))
    with pytest.raises(ValidationError, match="consensus ids"):
        BeliefMessage(sender="drone1", frame=0, ids=np.array([4, 4]), log_evidence=log)
    with pytest.raises(ValidationError, match="NaN"):
        BeliefMessage(sender="drone1", frame=0, ids=np.array([4, 5]),
                      log_evidence=np.full((2, 6), np.nan))
    with pytest.raises(ValidationError, match="log_evidence"):
        BeliefMessage(sender="drone1", frame=0, ids=np.array([4, 5]), log_evidence=log[:1])
    # float64 on the wire: a receiver conflates exactly what the sender holds
    wire = msgpack.unpackb(encode_belief(make_belief(3)))
    wire["e"] = wire["e"][:-8]  # one float short
    with pytest.raises(ProtocolError, match="log_evidence"):
        decode_belief(pack(wire))
