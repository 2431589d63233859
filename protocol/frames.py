r"""Messages between the simulator, the camera agents and the evaluator, and their codecs.

Per frame the simulator sends each camera agent its detections (``SensorMessage``) and
the evaluator the ground truth (``TruthMessage``); each agent reports its tracks to the
evaluator (``EstimatesMessage``); ``ControlMessage`` starts and ends a run.  Models and
wire follow the same rules as ``TrackerMessage`` (see ``protocol.fields`` and
``protocol.wire``).  All float64 fields stay float64 on the wire, so an agent fed over
the network sees bit for bit the numbers the in-process pipeline sees, and the
evaluator scores exactly what the agent computed.

Wire keys (every message also has ``k``, its kind, and ``v``, the schema version):

==========  ====  ==================  ==========================================
kind        key   field               encoding
==========  ====  ==================  ==========================================
sensor      c     camera_id           str
\           f     frame               int
\           t     time                float64
\           fl    focal               float64
\           cx    cx                  float64
\           cy    cy                  float64
\           w     width               int
\           h     height              int
\           R     rotation            bin, 3 x 3 x <f8
\           o     position            bin, 3 x <f8
\           d     depth               bin, n x <f8
\           b     boxes               bin, n x 4 x <f8
\           D     feature length D    int (an empty array could not imply it)
\           x     features            bin, n x D x <f4
\           G     class count G       int
\           cp    class_probs         bin, n x G x <f8
\           co    class_observed      bin, n x |b1
truth       f     frame               int
\           t     time                float64
\           i     ids                 bin, m x <i8
\           p     positions           bin, m x 3 x <f8
\           vel   velocities          bin, m x 2 x <f8
\           hd    headings            bin, m x <f8
\           r     radii               bin, m x <f8
\           h     heights             bin, m x <f8
\           c     classes             bin, m x <i8
estimates   s     sender              str
\           f     frame               int
\           t     stamp               float64
\           c     cycle_ms            float64
\           i     ids                 bin, n x <i8
\           g     global_ids          bin, n x <i8
\           x     x                   bin, n x 7 x <f8
\           P     P                   bin, n x 28 x <f8 (row-major upper triangle)
\           m     measured            bin, n x |b1 (bytes 0 or 1)
\           G     class count G       int (0: the sender does not classify)
\           b     beliefs             bin, n x G x <f8
control     e     event               str, ``"start"`` or ``"end"``
\           n     frames              int
\           r     seed                int
\           rt    realtime            bool
pose        s     sender              str
\           t     time                float64
\           p     position            bin, 3 x <f8
\           y     yaw_deg             float64
viewpoint   s     drone               str
\           t     time                float64
\           p     position            bin, 3 x <f8
\           y     yaw_deg             float64
==========  ====  ==================  ==========================================

Drones publish where they are (``PoseMessage``): every agent derives the current
communication graph from it (sec. 6.1).  Whoever plans viewpoints (the simple rule, or
the learned policy) sends each drone its next one (``ViewpointMessage``).
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import field_validator

from protocol.fields import (
    Array,
    Count,
    Name,
    NonNegativeReal,
    Positive,
    PositiveReal,
    Real,
    WireModel,
    check_semidefinite,
)
from protocol.messages import STATE_DIM
from protocol.wire import MAX_MESSAGE_BYTES, Blob, Dim, Layout, Scalar, WireReader

PROBABILITY_ATOL = 1e-9
"""Allowed deviation of a probability row's sum from 1: float64 rounding of a softmax
is far below it."""

ROTATION_ATOL = 1e-6
"""Allowed deviation of R^T R from the identity: far above float64 rounding of a
rotation built from angles, far below anything that is not a rotation."""



def _within(deviation: np.ndarray, atol: float) -> bool:
    """Every entry within ``atol`` of zero (NaN is not): np.allclose with rtol 0, at a
    fraction of its cost on every sensor frame."""
    return not deviation.size or bool(np.abs(deviation).max() <= atol)


class SensorMessage(WireModel):
    """One camera's detections at one frame, with the camera's pose and intrinsics
    (simulator -> that camera's agent)."""

    camera_id: Name
    frame: Count
    time: Real
    """Seconds since the start of the run."""
    focal: PositiveReal
    """Focal length in pixels."""
    cx: Real
    cy: Real
    width: Positive
    height: Positive
    rotation: Annotated[np.ndarray, Array(np.float64, (3, 3))]
    """Camera-to-world rotation, orthonormal with determinant +1."""
    position: Annotated[np.ndarray, Array(np.float64, (3,))]
    """Camera centre in world coordinates (metres)."""
    boxes: Annotated[np.ndarray, Array(np.float64, ("n", 4))]
    """x1, y1, x2, y2 in pixels."""
    depth: Annotated[np.ndarray, Array(np.float64, ("n",))]
    """Noisy foot-point depth in metres; noise may make it negative."""
    features: Annotated[np.ndarray, Array(np.float32, ("n", "D"))]
    """Appearance features of each detection."""
    class_probs: Annotated[np.ndarray, Array(np.float64, ("n", "G"), non_negative=True)]
    """The logo classifier's output for each detection, uniform where it saw
    no logo; every row a probability vector with no zero (conflation could never undo
    a zero)."""
    class_observed: Annotated[np.ndarray, Array(np.bool_, ("n",))]
    """Whether the classifier saw the detection's logo (its row is evidence)."""

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    @field_validator("class_probs")
    @classmethod
    def _check_class_probs(cls, probs: np.ndarray) -> np.ndarray:
        if len(probs) and probs.shape[1] < 2:
            raise ValueError(f"class_probs: need at least 2 classes, got {probs.shape[1]}")
        if (probs <= 0).any() or not _within(probs.sum(axis=1) - 1.0, PROBABILITY_ATOL):
            raise ValueError("class_probs: every row must be positive and sum to 1")
        return probs

    @field_validator("rotation")
    @classmethod
    def _check_rotation(cls, rotation: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):  # huge entries: inf, refused below
            gram = rotation.T @ rotation
        if not _within(gram - np.eye(3), ROTATION_ATOL):
            raise ValueError("rotation: not orthonormal")
        if np.linalg.det(rotation) <= 0:
            raise ValueError("rotation: determinant is not +1 (a reflection)")
        return rotation


class TruthMessage(WireModel):
    """Where everyone is at one frame (simulator -> evaluator)."""

    frame: Count
    time: Real
    ids: Annotated[np.ndarray, Array(np.int64, ("m",), unique="person ids")]
    positions: Annotated[np.ndarray, Array(np.float64, ("m", 3))]
    """Base centres in world coordinates (metres)."""
    velocities: Annotated[np.ndarray, Array(np.float64, ("m", 2))]
    """Ground-plane velocity (m/s)."""
    headings: Annotated[np.ndarray, Array(np.float64, ("m",))]
    """Radians, counter-clockwise from world +x."""
    radii: Annotated[np.ndarray, Array(np.float64, ("m",), non_negative=True)]
    heights: Annotated[np.ndarray, Array(np.float64, ("m",), non_negative=True)]
    classes: Annotated[np.ndarray, Array(np.int64, ("m",), non_negative=True)]
    """Attribute class of each person."""

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class EstimatesMessage(WireModel):
    """What one camera agent reports for this frame (agent -> evaluator)."""

    sender: Name
    frame: Count
    stamp: Real
    """Capture time of the frame the estimates are of, in the network's time base
    (docs/time.md): a consumer reading them at another instant predicts them there."""
    cycle_ms: NonNegativeReal
    """Wall-clock time the agent spent on this frame."""
    ids: Annotated[np.ndarray, Array(np.int64, ("n",), unique="local tracker ids")]
    global_ids: Annotated[np.ndarray, Array(np.int64, ("n",))]
    """Consensus id of each tracker: what the evaluator scores identity on."""
    x: Annotated[np.ndarray, Array(np.float64, ("n", STATE_DIM))]
    """Filtered state (x, y, z, w, h, vx, vy)."""
    P: Annotated[np.ndarray, Array(np.float64, ("n", STATE_DIM, STATE_DIM), symmetric=True)]
    """State covariance, exactly symmetric."""
    measured: Annotated[np.ndarray, Array(np.bool_, ("n",))]
    """Whether the agent's own detections updated the tracker lately (only those count
    in the ground-plane tracks the evaluator reports, see ``services.evaluator.ground_tracks``)."""
    beliefs: Annotated[np.ndarray, Array(np.float64, ("n", "G"), non_negative=True)]
    """A classifying agent's global class belief of each tracker (what TC and
    P score); (n, 0) from an agent that does not classify."""

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @field_validator("P")
    @classmethod
    def _check_covariance(cls, covariances: np.ndarray) -> np.ndarray:
        check_semidefinite(covariances, "P", strict=True)
        return covariances


class ControlMessage(WireModel):
    """Starts or ends a run (simulator -> everyone)."""

    event: Literal["start", "end"]
    frames: Count
    """Number of frames in the run."""
    seed: Count
    """Seed of the run, so every participant can log which run it took part in."""
    realtime: bool = False
    """The simulator runs on the clock, each camera capturing at its own rate and
    instants (docs/time.md): the evaluator then scores each frame with every camera's
    latest estimates by their stamps, not by frame number."""


class PoseMessage(WireModel):
    """Where a drone is (drone agent -> every agent), in the site frame."""

    sender: Name
    time: Real
    """Seconds on the sender's clock (the simulator's time in simulation)."""
    position: Annotated[np.ndarray, Array(np.float64, (3,))]
    """x, y on the ground, z up (metres)."""
    yaw_deg: Real
    """Heading, degrees counter-clockwise from +x."""


class ViewpointMessage(WireModel):
    """The viewpoint a drone should fly to next (planner -> that drone), site frame."""

    drone: Name
    time: Real
    position: Annotated[np.ndarray, Array(np.float64, (3,))]
    """x, y on the ground, z height above it (metres)."""
    yaw_deg: Real


class BeliefMessage(WireModel):
    """One classifying camera's own class evidence (a drone -> the other drones, sec. 5.1).

    Conflation (eq. 10) is associative and commutative, so a receiver that keeps each
    sender's latest evidence and conflates them once gets the global belief without
    counting anything twice (``drone_agent.beliefs.BeliefTable``).  The evidence is
    the sender's normalised log probabilities in float64, the values the sender itself
    conflates, so that every drone computes the same belief to the bit."""

    sender: Name
    frame: Count
    ids: Annotated[np.ndarray, Array(np.int64, ("n",), unique="consensus ids")]
    """(n,) int64: the consensus id of each tracked person the sender has evidence for."""
    log_evidence: Annotated[np.ndarray, Array(np.float64, ("n", "G"))]
    """(n, G) float64: the sender's own log evidence per person and class."""

    def __len__(self) -> int:
        return int(self.ids.shape[0])


_SENSOR = Layout(
    SensorMessage,
    "sensor",
    Scalar("c", "camera_id", str),
    Scalar("f", "frame", int),
    Scalar("t", "time", float),
    Scalar("fl", "focal", float),
    Scalar("cx", "cx", float),
    Scalar("cy", "cy", float),
    Scalar("w", "width", int),
    Scalar("h", "height", int),
    Blob("R", "rotation"),
    Blob("o", "position"),
    Blob("d", "depth"),
    Blob("b", "boxes"),
    Dim("D", "D"),
    Blob("x", "features"),
    Dim("G", "G"),
    Blob("cp", "class_probs"),
    Blob("co", "class_observed"),
)
_TRUTH = Layout(
    TruthMessage,
    "truth",
    Scalar("f", "frame", int),
    Scalar("t", "time", float),
    Blob("i", "ids"),
    Blob("p", "positions"),
    Blob("vel", "velocities"),
    Blob("hd", "headings"),
    Blob("r", "radii"),
    Blob("h", "heights"),
    Blob("c", "classes"),
)
_ESTIMATES = Layout(
    EstimatesMessage,
    "estimates",
    Scalar("s", "sender", str),
    Scalar("f", "frame", int),
    Scalar("t", "stamp", float),
    Scalar("c", "cycle_ms", float),
    Blob("i", "ids"),
    Blob("g", "global_ids"),
    Blob("x", "x"),
    Blob("P", "P"),
    Blob("m", "measured"),
    Dim("G", "G"),
    Blob("b", "beliefs"),
)
_CONTROL = Layout(
    ControlMessage,
    "control",
    Scalar("e", "event", str),
    Scalar("n", "frames", int),
    Scalar("r", "seed", int),
    Scalar("rt", "realtime", bool),
)

_POSE = Layout(
    PoseMessage,
    "pose",
    Scalar("s", "sender", str),
    Scalar("t", "time", float),
    Blob("p", "position"),
    Scalar("y", "yaw_deg", float),
)
_VIEWPOINT = Layout(
    ViewpointMessage,
    "viewpoint",
    Scalar("s", "drone", str),
    Scalar("t", "time", float),
    Blob("p", "position"),
    Scalar("y", "yaw_deg", float),
)
_BELIEF = Layout(
    BeliefMessage,
    "belief",
    Scalar("s", "sender", str),
    Scalar("f", "frame", int),
    Blob("i", "ids"),
    Dim("G", "G"),
    Blob("e", "log_evidence"),
)


def encode_sensor(msg: SensorMessage) -> bytes:
    return _SENSOR.pack(msg)


def decode_sensor(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> SensorMessage:
    """Parse and validate a sensor message; raises ``ProtocolError`` and nothing else."""
    return _SENSOR.decode(data, max_bytes)


def encode_truth(msg: TruthMessage) -> bytes:
    return _TRUTH.pack(msg)


def decode_truth(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> TruthMessage:
    """Parse and validate a truth message; raises ``ProtocolError`` and nothing else."""
    return _TRUTH.decode(data, max_bytes)


def encode_estimates(msg: EstimatesMessage) -> bytes:
    return _ESTIMATES.pack(msg)


def decode_estimates(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> EstimatesMessage:
    """Parse and validate an estimates message; raises ``ProtocolError`` and nothing else."""
    return _ESTIMATES.decode(data, max_bytes)


def estimates_origin(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> tuple[str, int]:
    """(sender, frame) of an estimates message from its header alone, for the
    simulator's pacing, which must not spend a full validating decode per camera per
    frame on the agents' CPU; raises ``ProtocolError`` like the decoders."""
    reader = WireReader(data, _ESTIMATES.kind, _ESTIMATES.names, max_bytes)
    return reader.typed("s", str), reader.typed("f", int)


def sensor_frame(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> int:
    """The frame of a sensor message from its header alone: an agent's measure, on
    arrival, of where the sequence is (see ``camera_agent.agent.CameraAgent._horizon``);
    raises ``ProtocolError`` like the decoders."""
    return WireReader(data, _SENSOR.kind, _SENSOR.names, max_bytes).typed("f", int)


def encode_control(msg: ControlMessage) -> bytes:
    return _CONTROL.pack(msg)


def decode_control(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> ControlMessage:
    """Parse and validate a control message; raises ``ProtocolError`` and nothing else."""
    return _CONTROL.decode(data, max_bytes)


def encode_pose(msg: PoseMessage) -> bytes:
    return _POSE.pack(msg)


def decode_pose(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> PoseMessage:
    """Parse and validate a pose message; raises ``ProtocolError`` and nothing else."""
    return _POSE.decode(data, max_bytes)


def encode_viewpoint(msg: ViewpointMessage) -> bytes:
    return _VIEWPOINT.pack(msg)


def decode_viewpoint(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> ViewpointMessage:
    """Parse and validate a viewpoint message; raises ``ProtocolError`` and nothing else."""
    return _VIEWPOINT.decode(data, max_bytes)


def encode_belief(msg: BeliefMessage) -> bytes:
    return _BELIEF.pack(msg)


def decode_belief(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> BeliefMessage:
    """Parse and validate a belief message; raises ``ProtocolError`` and nothing else."""
    return _BELIEF.decode(data, max_bytes)
