"""Site files: the static description of a simulated scene.

A site is a TOML file (read with :mod:`tomllib`) validated by pydantic models whose
``extra="forbid"`` setting turns every misspelt key into an error instead of a silently
ignored default.  Every problem a user can make in a site file surfaces as one
:class:`SiteError` whose message names the file, the key path and the reason, so a
user never has to read a traceback from inside pydantic or tomllib.

Sites can inherit: ``base = "street"`` loads the built-in (or relative path) base and
deep-merges the file's tables over it (lists replace), so the eight built-in sequences
are a few lines each on top of the two scene files (or of another sequence).

Conventions follow :mod:`camera_agent.geometry` (x, y on the ground, z up, metres).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, PrivateAttr, ValidationError,
                      ValidationInfo, field_validator, model_validator)

from camera_agent.geometry import PinholeCamera
from camera_agent.graph import communication_graph
from camera_agent.measurement import SensorNoise
from camera_agent.tracks import TrackerConfig, global_id_base

from .classifier import ClassifierParams
from .data import DATA_PREFIX, resolve_data_path

SCENES_DIR = Path(__file__).with_name("scenes")
BASE_SITES = ("street", "font", "plaza")
SEQUENCES = ("street-sparse", "street-medium", "street-busy", "street-crowd",
             "font-sparse", "font-medium", "font-busy", "street-busy-mismatched")
#: Crowds on the plaza (beyond the paper): a recorded one (also with a clean detector)
#: and simulated ones, each also with monocular cameras; two with a complete graph
#: instead of the ring.
PLAZA_SEQUENCES = ("plaza-students01", "plaza-students01-clean", "plaza-20", "plaza-50",
                   "plaza-100",
                   "plaza-students01-monocular", "plaza-20-monocular",
                   "plaza-50-monocular", "plaza-100-monocular",
                   "plaza-students01-complete", "plaza-50-complete")
# Cameras and drones may sit outside the walkable bounds (on a facade, a pole, in the
# air beside the area) but not absurdly far: this catches swapped or mistyped
# coordinates without constraining real layouts.
POSE_MARGIN_M = 30.0
# Edges are checked against the walkable area at this spacing along each segment;
# far finer than any path width, so a segment that leaves the area is caught.
EDGE_CHECK_STEP_M = 0.05
PEDESTRIAN_SOURCES = {"count", "trajectory_file"}
#: The [pedestrians] keys of simulated crowd behaviour (groups, stands, turning back).
CROWD_KEYS = frozenset({"group_fraction", "group_size_min", "group_size_max",
                        "group_spacing_m", "stop_rate_per_min", "stand_time_min_s",
                        "stand_time_max_s", "turn_back_probability", "standing_fraction"})

Point2 = tuple[float, float]
Point3 = tuple[float, float, float]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]


class SiteError(ValueError):
    """A site file that cannot be used, with a message ``file: key.path: reason``."""


class _Strict(BaseModel):
    """Base for every site table: unknown keys are errors, models are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Bounds(_Strict):
    """The scene's axis-aligned extent on the ground plane, metres."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @model_validator(mode="after")
    def _ordered(self) -> "Bounds":
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError("need x_min < x_max and y_min < y_max")
        return self

    def as_rect(self) -> tuple[float, float, float, float]:
        return (self.x_min, self.y_min, self.x_max, self.y_max)


class _Intrinsics(_Strict):
    """Image size and field of view, shared by static cameras and drones' cameras."""

    width: int = Field(1440, gt=0, description="image width, pixels")
    height: int = Field(900, gt=0, description="image height, pixels")
    hfov_deg: float = Field(90.0, gt=0, lt=180, description="horizontal field of view")

    def model_at(self, position, yaw_deg: float, pitch_deg: float) -> PinholeCamera:
        return PinholeCamera.from_fov(self.width, self.height, self.hfov_deg, position,
                                      yaw_deg, pitch_deg)


class CameraSpec(_Intrinsics):
    """A static camera: pose (eq. 2 via yaw/pitch) and intrinsics from the field of view."""

    id: Annotated[str, Field(min_length=1)]
    position: Point3
    yaw_deg: float = Field(description="optical-axis heading, degrees CCW from world +x")
    pitch_deg: float = Field(gt=-90, lt=90, description="tilt below the horizon, degrees")
    # Real time (`run --realtime`, `bench --realtime`; docs/time.md): when the camera
    # captures, and how its clock differs from the network's time base.
    rate_hz: PositiveFloat | None = Field(
        None, description="capture rate in real time, Hz (default: the site's frame rate)")
    phase_ms: NonNegativeFloat = Field(
        0.0, description="first capture this long after the sequence starts, ms")
    clock_offset_ms: float = Field(
        0.0, ge=-60_000, le=60_000, description="the camera's clock minus the time base, ms")
    clock_drift_ppm: float = Field(
        0.0, ge=-1000, le=1000, description="its clock's rate error, parts per million")

    def model(self) -> PinholeCamera:
        return self.model_at(self.position, self.yaw_deg, self.pitch_deg)


class DroneSpec(_Intrinsics):
    """A mobile camera: where it starts (its height there is its flight height) and its
    camera, fixed to the body and pitched down; the drone agent decides its motion."""

    id: Annotated[str, Field(min_length=1)]
    start: Point3
    yaw_deg: float = 0.0
    pitch_deg: float = Field(45.0, gt=0, lt=90, description=(
        "camera tilt below the horizon, degrees: at 45 a 90-degree camera 10 m up sees "
        "the ground from about 2 to 40 m ahead"))

    def model(self, position=None, yaw_deg: float | None = None) -> PinholeCamera:
        """The camera at a flight pose (default: the start pose)."""
        return self.model_at(self.start if position is None else position,
                             self.yaw_deg if yaw_deg is None else yaw_deg, self.pitch_deg)


class PedestrianSpec(_Strict):
    """Who walks in the scene: ``count`` simulated walkers, or a replayed trajectory file.

    Exactly one of ``count`` and ``trajectory_file`` is given.  The body parameters apply
    to both (a replayed trajectory has no heights or attribute classes of its own).

    The crowd keys (:data:`CROWD_KEYS`) give simulated walkers what real crowds such as
    UCY's students have and a lone random walk lacks: groups of 2-4 walking side by side,
    people and groups who stop and stand a while, turning on the spot, and turning back
    the way they came.  Their defaults switch all of it off, so a site without them walks
    exactly as before; with a trajectory_file they are errors (recorded people already
    do whatever they did).
    """

    count: Annotated[int, Field(ge=0)] | None = None
    trajectory_file: str | None = Field(
        None, description="recorded trajectories, path relative to the site file's "
                          "folder, or data:path under the shared data folder "
                          "(sim_bridge.data); format by trajectory_format")
    trajectory_format: Literal["csv", "obsmat"] = Field(
        "csv", description="csv: header frame,id,x,y, frames at the site's frame rate; "
                           "obsmat: ETH / UCY obsmat.txt (frame id x z y vx vz vy), rows "
                           "at trajectory_rate_hz")
    trajectory_rate_hz: PositiveFloat = Field(
        2.5, description="obsmat: how often the people were annotated (ETH and UCY: "
                         "2.5 Hz); the frame-number step between annotations is read "
                         "from the file")
    trajectory_offset: tuple[float, float] = Field(
        (0.0, 0.0), description="recorded positions are rotated by "
                                "trajectory_rotation_deg about the origin, then moved by "
                                "this (x, y), m")
    trajectory_rotation_deg: float = 0.0
    speed_mean: PositiveFloat = Field(1.3, description="mean desired walking speed, m/s")
    speed_std: NonNegativeFloat = Field(0.15, description="std of the desired speed, m/s")
    radius: PositiveFloat = Field(0.3, description="body cylinder radius, m")
    height_min: PositiveFloat = Field(1.6, description="body heights are uniform in "
                                                       "[height_min, height_max], m")
    height_max: PositiveFloat = 1.95
    classes: Annotated[int, Field(gt=0)] = Field(6, description="number of shirt-logo "
                                                                "attribute classes")
    group_fraction: Fraction = Field(
        0.0, description="fraction of the people who walk in groups (rounded to whole "
                         "people; any left over too few for a group walk alone)")
    group_size_min: Annotated[int, Field(ge=2)] = Field(
        2, description="group sizes are uniform in [group_size_min, group_size_max]")
    group_size_max: Annotated[int, Field(ge=2)] = 4
    group_spacing_m: PositiveFloat = Field(
        0.8, description="side-by-side distance between neighbouring members' centres, m, "
                         "across the walking direction; at least a body's width "
                         "(2 * radius)")
    stop_rate_per_min: NonNegativeFloat = Field(
        0.0, description="how often a walking person or group stops to stand: Poisson "
                         "rate per minute of walking (a group stops together)")
    stand_time_min_s: NonNegativeFloat = Field(
        5.0, description="stands last uniformly between stand_time_min_s and "
                         "stand_time_max_s, s; standing people turn on the spot")
    stand_time_max_s: NonNegativeFloat = 30.0
    turn_back_probability: Fraction = Field(
        0.0, description="chance that a person or group ending a stand turns back toward "
                         "the waypoint it came from")
    standing_fraction: Fraction = Field(
        0.0, description="fraction of the people and groups standing at the first frame")

    @model_validator(mode="after")
    def _one_source(self, info: ValidationInfo) -> "PedestrianSpec":
        if (self.count is None) == (self.trajectory_file is None):
            raise ValueError("give exactly one of 'count' and 'trajectory_file'")
        if self.height_min > self.height_max:
            raise ValueError("need height_min <= height_max")
        placing = sorted(k for k in self.model_fields_set if k.startswith("trajectory_")
                         and k != "trajectory_file")
        if self.trajectory_file is None and placing:
            raise ValueError(f"{', '.join(placing)} need a trajectory_file")
        if self.stand_time_min_s > self.stand_time_max_s:
            raise ValueError("need stand_time_min_s <= stand_time_max_s")
        if self.group_size_min > self.group_size_max:
            raise ValueError("need group_size_min <= group_size_max")
        if self.group_fraction > 0 and self.group_spacing_m < 2 * self.radius:
            raise ValueError(f"group_spacing_m {self.group_spacing_m:g} is less than a body's "
                             f"width (2 * radius = {2 * self.radius:g} m): members would "
                             "overlap")
        crowd = sorted(CROWD_KEYS & self.model_fields_set)
        if self.trajectory_file is not None and crowd:
            raise ValueError(f"{', '.join(crowd)}: only for simulated walkers (count), not "
                             "with a trajectory_file")
        if self.group_fraction > 0 and self.grouped_count() < self.group_size_min:
            raise ValueError(f"group_fraction {self.group_fraction:g} of count "
                             f"{self.count or 0} puts {self.grouped_count()} in groups, fewer "
                             f"than group_size_min = {self.group_size_min}: no group can form")
        if self.trajectory_file is not None:
            root = Path((info.context or {}).get("root", "."))
            if not (root / self.trajectory_file).is_file():
                raise ValueError(f"trajectory_file '{self.trajectory_file}' not found")
        return self

    def grouped_count(self) -> int:
        """How many of the ``count`` walkers walk in groups: group_fraction of them,
        rounded half up."""
        return math.floor(self.group_fraction * (self.count or 0) + 0.5)

    def group_width(self) -> float:
        """Side to side across the widest possible group, bodies included, m."""
        return (self.group_size_max - 1) * self.group_spacing_m + 2 * self.radius


class SensorModel(_Strict):
    """The synthetic detector that stands in for a CNN person detector plus re-ID network.

    These numbers define how hard the tracking problem is; every built-in site uses the
    defaults and a site's ``[sensor]`` table may override any of them.
    """

    p_detect_full: Fraction = Field(
        0.9, description="detection probability of a fully visible person in range")
    min_visible_fraction: Annotated[float, Field(ge=0, lt=1)] = Field(
        0.3, description="detection probability falls linearly from p_detect_full at "
                         "visible fraction 1 to 0 at this visible fraction")
    min_box_height_px: NonNegativeFloat = Field(
        20.0, description="people whose box is shorter than this are never detected")
    max_range_m: PositiveFloat = Field(
        50.0, description="people farther than this from the camera centre are never "
                          "detected (also the evaluation range)")
    # Positive, not merely non-negative: no real detector places a box exactly.
    box_noise_frac: PositiveFloat = Field(
        0.05, description="std of each box corner, as a fraction of the box height")
    false_positive_rate: NonNegativeFloat = Field(
        0.5, description="Poisson mean of false positives per camera per frame")
    depth_noise_rel: NonNegativeFloat = Field(
        0.02, description="depth noise std grows by this much per metre of range")
    depth_noise_abs: PositiveFloat = Field(
        0.05, description="depth noise std at zero range, m (std = rel*range + abs)")
    depth: bool = Field(
        True, description="whether the cameras carry a depth sensor (stereo, time of "
                          "flight); false: calibrated monocular cameras, whose trackers "
                          "place each foot point on the ground plane")
    appearance_dim: Annotated[int, Field(ge=16)] = Field(
        512, description="dimension of the unit appearance feature")
    appearance_same: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.75, description="target mean cosine between two views of one person")
    appearance_other: Annotated[float, Field(ge=0, lt=1)] = Field(
        0.4, description="target mean cosine between two different people")

    @model_validator(mode="after")
    def _separable(self) -> "SensorModel":
        if self.appearance_other >= self.appearance_same:
            raise ValueError("need appearance_other < appearance_same")
        return self


_ASSUMED = SensorNoise()
#: What a drone's tracker assumes of its autopilot's pose estimate (see MeasurementNoise).
DRONE_POSITION_STD_M = 0.5
DRONE_YAW_STD_DEG = 2.0


class MeasurementNoise(_Strict):
    """What the cameras' trackers assume of their detector's and depth sensor's noise
    (the measurement covariance R of :mod:`camera_agent.measurement`), through
    :meth:`Site.tracker_noise`.

    The tracker's own configuration, never read from ``[sensor]``: a deployed camera
    knows its noise only from a datasheet or a calibration, not from the world, so a site
    whose ``[sensor]`` differs tracks with these figures unchanged.  The defaults are
    :class:`~camera_agent.measurement.SensorNoise`'s, a typical person detector and depth
    sensor's; a site's ``[measurement_noise]`` table may override any of them.  Positive,
    the sensor's figures: no detector or depth sensor is exact, and an assumed box noise
    of zero would make R singular.

    ``drone_position_std_m`` and ``drone_yaw_std_deg``: how well a drone's camera assumes
    its autopilot knows the drone's pose (every drone's; static cameras are calibrated,
    their pose uncertainty zero), added to its R
    (:func:`~camera_agent.measurement.pose_uncertainty_covariance`).  The defaults, 0.5 m
    per axis and 2 deg, are what an ArduPilot/PX4-class EKF fusing a consumer GNSS fix
    (SBAS) and a calibrated compass typically reports as its horizontal position and
    heading accuracy: the receiver's absolute error over a run is a metre or two, but a
    site surveyed with GNSS shares its slowly varying part, and a compass is seldom better
    than a couple of degrees near motors and metal.  Zero: a drone with a survey-grade
    (RTK, visual) pose.
    """

    box_noise_frac: PositiveFloat = Field(
        _ASSUMED.box_noise_frac, description="assumed std of each box corner, as a "
                                             "fraction of the box height")
    depth_noise_rel: PositiveFloat = Field(
        _ASSUMED.depth_noise_rel, description="assumed depth noise std growth per metre "
                                              "of range")
    depth_noise_abs: PositiveFloat = Field(
        _ASSUMED.depth_noise_abs, description="assumed depth noise std at zero range, m "
                                              "(std = rel*range + abs)")
    drone_position_std_m: NonNegativeFloat = Field(
        DRONE_POSITION_STD_M, description="assumed std of a drone's own position estimate, "
                                          "m per axis (its measurements' R grows by it)")
    drone_yaw_std_deg: NonNegativeFloat = Field(
        DRONE_YAW_STD_DEG, description="assumed std of a drone's own heading estimate, deg")


class MeshSpec(_Strict):
    """Where this site's processes meet (flags and environment variables override it)."""

    mode: Literal["client", "peer"] = Field(
        "client", description="client of a router, or peer with explicit endpoints")
    connect: list[str] = Field(default_factory=list, description="Zenoh endpoints to "
                               "connect to, e.g. tcp/127.0.0.1:7447")
    listen: list[str] = Field(default_factory=list, description="endpoints a peer listens on")
    tls: str | None = Field(None, description="folder of the site's certificates "
                            "(`ommatidia certs`): join over mutual TLS")
    delay_ms: NonNegativeFloat = Field(
        0.0, le=60_000, description="simulated link delay of messages between agents, ms "
        "(real time in the simulator and `up`; a real network has its own)")
    jitter_ms: NonNegativeFloat = Field(
        0.0, le=60_000, description="std of the simulated delay's variation, ms")


class GeoOrigin(_Strict):
    """Where the site's origin (x = y = z = 0) lies on the Earth, for simulated GPS."""

    lat_deg: float = Field(41.6488, ge=-90, le=90, description="latitude, degrees north")
    lon_deg: float = Field(-0.8891, ge=-180, le=180, description="longitude, degrees east")
    alt_m: float = Field(200.0, description="altitude of the ground above mean sea level, m")


class EstimateModel(_Strict):
    """How far each simulated autopilot's state estimate (its EKF's output: what its
    MAVLink telemetry reports and what its position loop flies on) is from the truth,
    used by :class:`sim_bridge.vehicle.StateEstimator`.

    The error is a slowly varying bias (a first-order Gauss-Markov process per axis, as
    a GPS-aided EKF's position and a magnetometer-aided heading wander) plus white
    noise on every report, and the report is the state of ``lag_s`` ago.  Every value
    0 makes the reports the exact state, as the simulator had before it modelled them.
    """

    lag_s: NonNegativeFloat = Field(
        0.05, description="the reported state is the true state this long ago (EKF "
                          "delay plus telemetry), s")
    position_bias_m: NonNegativeFloat = Field(
        0.3, description="standard deviation of the slowly varying position error, per "
                         "axis, m")
    position_noise_m: NonNegativeFloat = Field(
        0.05, description="white noise on every reported position, per axis, m")
    yaw_bias_deg: NonNegativeFloat = Field(
        1.0, description="standard deviation of the slowly varying heading error, deg")
    attitude_noise_deg: NonNegativeFloat = Field(
        0.3, description="white noise on every reported roll, pitch and yaw, deg")
    bias_time_s: PositiveFloat = Field(
        30.0, description="correlation time of the slowly varying errors, s")


class FlightModel(_Strict):
    """How the simulated drones fly and how their simulated autopilots behave.

    Used by :mod:`sim_bridge.vehicle` (dynamics, geofence) and :mod:`sim_bridge.autopilot`
    (the MAVLink endpoint each drone's flight stack talks to).  Every built-in site uses
    the defaults; a site's ``[flight]`` table may override any of them.
    """

    autopilot: Literal["ardupilot", "px4"] = Field(
        "ardupilot", description="which autopilot's MAVLink conventions the endpoints follow")
    physics_hz: float = Field(100.0, ge=100, description="vehicle integration rate, Hz")
    max_speed_m_s: PositiveFloat = Field(5.0, description="speed limit, m/s")
    max_accel_m_s2: PositiveFloat = Field(4.0, description="acceleration limit, m/s^2")
    max_yaw_rate_deg_s: PositiveFloat = Field(90.0, description="yaw rate limit, deg/s")
    velocity_time_constant_s: PositiveFloat = Field(
        0.3, description="first-order lag of the velocity toward the commanded velocity, s")
    position_gain: PositiveFloat = Field(
        1.0, description="position controller gain: commanded speed per metre of error, 1/s")
    yaw_gain: PositiveFloat = Field(
        2.0, description="heading controller gain: commanded yaw rate per degree of error, 1/s")
    fence_margin_m: NonNegativeFloat = Field(
        5.0, description="the geofence is the site bounds grown by this much, m")
    min_altitude_m: PositiveFloat = Field(
        2.0, description="lowest altitude allowed while flying (not taking off or landing), m")
    max_altitude_m: PositiveFloat = Field(40.0, description="geofence ceiling, m")
    takeoff_altitude_m: PositiveFloat = Field(
        2.5, description="climb height of a takeoff that names no altitude (PX4's "
                         "MIS_TAKEOFF_ALT default), m")
    land_speed_m_s: PositiveFloat = Field(1.0, description="descent speed when landing, m/s")
    setpoint_timeout_s: PositiveFloat = Field(
        1.0, description="in GUIDED/OFFBOARD the drone holds position once setpoints have "
                         "stopped for this long, s")
    auto_disarm_s: NonNegativeFloat = Field(
        10.0, description="an armed drone that has not taken off after this long disarms "
                          "itself (0 = never), s")
    health_delay_s: NonNegativeFloat = Field(
        2.0, description="start-up time before GPS, EKF and pre-arm checks report healthy "
                         "(a real ArduCopter takes about 40 s), s")
    origin: GeoOrigin = Field(default_factory=GeoOrigin,
                              description="geodetic position of the site origin")
    estimate: EstimateModel = Field(default_factory=EstimateModel,
                                    description="the autopilots' state-estimate errors")

    @model_validator(mode="after")
    def _altitudes_ordered(self) -> "FlightModel":
        if not self.min_altitude_m < self.max_altitude_m:
            raise ValueError("need min_altitude_m < max_altitude_m")
        if not self.min_altitude_m <= self.takeoff_altitude_m <= self.max_altitude_m:
            raise ValueError("need min_altitude_m <= takeoff_altitude_m <= max_altitude_m")
        return self


class ClassifierModel(_Strict):
    """The simulated logo classifier of the active-perception work (paper sec. 5), used by
    :mod:`sim_bridge.classifier` through :meth:`Site.classifier_params`.

    Every built-in site uses the defaults; a site's ``[classifier]`` table may override
    any of them.  The number of classes is not repeated here: it is
    ``pedestrians.classes``, the logos people are drawn with, which must be even since
    the classes come in look-alike pairs.
    """

    logo_width_m: PositiveFloat = Field(
        0.3, description="width of the logo on a person's front, m (its projected width "
                         "is logo_width_m * focal / depth pixels)")
    px_min: NonNegativeFloat = Field(
        16.0, description="a logo narrower than this many pixels tells the classifier nothing")
    px_full: PositiveFloat = Field(
        40.0, description="a logo at least this many pixels wide is fully resolved")
    sharpness: PositiveFloat = Field(
        4.0, description="logit scale of a fully resolved, fully visible, head-on view")
    noise: NonNegativeFloat = Field(
        0.35, description="std of the per-class Gaussian noise on the evidence, before "
                          "the sharpness scaling")

    @model_validator(mode="after")
    def _ramp_ordered(self) -> "ClassifierModel":
        if not self.px_min < self.px_full:
            raise ValueError("need px_min < px_full")
        return self


def _inside_rects(points: np.ndarray, rects: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Whether each point (..., 2) lies in the union of rectangles (k, 4) x0,y0,x1,y1."""
    p = np.asarray(points, dtype=float)[..., None, :]
    inside = ((p[..., 0] >= rects[:, 0] - tol) & (p[..., 0] <= rects[:, 2] + tol)
              & (p[..., 1] >= rects[:, 1] - tol) & (p[..., 1] <= rects[:, 3] + tol))
    return inside.any(axis=-1)


def _check_placed(earlier_ids: list[str], placed: list[tuple[str, Sequence[float]]],
                  what: str, bounds: "Bounds | None") -> None:
    """Ids of the newly ``placed`` (id, point) unique among all cameras and drones and
    safe for the id spaces, and each point near the bounds; ``what`` names point ``i``
    of id ``id`` in the error."""
    ids = earlier_ids + [pid for pid, _ in placed]
    _check_unique(ids, "camera/drone")
    _check_id_spaces(ids)
    if bounds is not None:
        for i, (pid, point) in enumerate(placed):
            _check_near(point, bounds, what.format(i=i, id=pid))


class Site(_Strict):
    """A validated scene: area, pedestrians' walking graph, cameras, drones, sensor model."""

    name: Annotated[str, Field(min_length=1)]
    frame_rate_hz: PositiveFloat = 4.0
    frames: Annotated[int, Field(gt=0)] = 500
    bounds: Bounds
    walkable: list[tuple[float, float, float, float]] | None = Field(
        None, description="rectangles [x_min, y_min, x_max, y_max] whose union people may "
                          "walk on; defaults to the bounds")
    waypoints: list[Point2] = Field(default_factory=list)
    edges: list[tuple[int, int]] = Field(default_factory=list)
    cameras: list[CameraSpec] = Field(min_length=1)
    graph: list[tuple[str, str]] = Field(
        default_factory=list, description="undirected communication edges between cameras, "
                                          "or \"complete\": every pair of cameras")
    drones: list[DroneSpec] = Field(default_factory=list)
    baseline_cameras: list[CameraSpec] = Field(
        default_factory=list, description="the static baseline's extra cameras (the paper's "
        "SC, sec. 6.3): with the site's cameras, a ring of static cameras without drones")
    pedestrians: PedestrianSpec = PedestrianSpec(count=0)
    sensor: SensorModel = SensorModel()
    measurement_noise: MeasurementNoise = MeasurementNoise()
    mesh: MeshSpec = MeshSpec()
    tracker: dict[str, bool | float] = Field(
        default_factory=dict, description="overrides of camera_agent.tracks.TrackerConfig "
                                          "(gates, lifecycle rules), by field name")
    # Validated even when the table is absent, so a drone placed outside the default
    # geofence is reported instead of surfacing later as a vehicle that cannot fly.
    flight: FlightModel = Field(default_factory=FlightModel, validate_default=True)
    # Validated even when absent, so odd pedestrians.classes is reported at load time.
    classifier: ClassifierModel = Field(default_factory=ClassifierModel, validate_default=True)

    _source: Path | None = PrivateAttr(None)

    # -- field checks that need earlier fields (pydantic validates in declaration order,
    #    so info.data holds every earlier field that itself validated) ------------------
    @field_validator("walkable")
    @classmethod
    def _walkable_in_bounds(cls, rects, info: ValidationInfo):
        if rects is None:
            return rects
        for i, (x0, y0, x1, y1) in enumerate(rects):
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"rectangle {i} is not [x_min, y_min, x_max, y_max] with "
                                 "min < max")
        bounds = info.data.get("bounds")
        if bounds is not None:
            r = np.asarray(rects)
            outside = ((r[:, 0] < bounds.x_min) | (r[:, 1] < bounds.y_min)
                       | (r[:, 2] > bounds.x_max) | (r[:, 3] > bounds.y_max))
            if outside.any():
                raise ValueError(f"rectangle {int(np.argmax(outside))} exceeds the bounds")
        return rects

    @field_validator("waypoints")
    @classmethod
    def _waypoints_walkable(cls, points, info: ValidationInfo):
        rects = cls._rects_from(info.data)
        if rects is not None and points:
            bad = ~_inside_rects(np.asarray(points), rects)
            if bad.any():
                raise ValueError(f"waypoint {int(np.argmax(bad))} {points[int(np.argmax(bad))]}"
                                 " is outside the walkable area")
        return points

    @field_validator("edges")
    @classmethod
    def _edges_walkable(cls, edges, info: ValidationInfo):
        points = info.data.get("waypoints")
        rects = cls._rects_from(info.data)
        if points is None or rects is None or not edges:
            return edges
        e = np.asarray(edges)
        n = len(points)
        if ((e < 0) | (e >= n)).any():
            i = int(np.argmax(((e < 0) | (e >= n)).any(axis=1)))
            raise ValueError(f"edge {i} {list(edges[i])}: waypoint index out of range 0..{n - 1}")
        if (e[:, 0] == e[:, 1]).any():
            raise ValueError(f"edge {int(np.argmax(e[:, 0] == e[:, 1]))} is a self loop")
        p = np.asarray(points, dtype=float)
        a, b = p[e[:, 0]], p[e[:, 1]]
        steps = int(np.ceil(np.linalg.norm(b - a, axis=1).max() / EDGE_CHECK_STEP_M)) + 1
        t = np.linspace(0.0, 1.0, steps)[None, :, None]
        samples = a[:, None, :] + t * (b - a)[:, None, :]
        bad = ~_inside_rects(samples, rects).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"edge {i} {list(edges[i])} leaves the walkable area")
        return edges

    @field_validator("cameras")
    @classmethod
    def _cameras_placed(cls, cameras, info: ValidationInfo):
        _check_unique([c.id for c in cameras], "camera")
        bounds = info.data.get("bounds")
        if bounds is not None:
            for i, c in enumerate(cameras):
                _check_near(c.position, bounds, f"camera {i} ('{c.id}') position")
        return cameras

    @field_validator("graph", mode="before")
    @classmethod
    def _complete_graph(cls, graph, info: ValidationInfo):
        """``graph = "complete"``: every camera talks to every other, in camera order."""
        if not isinstance(graph, str):
            return graph
        if graph != "complete":
            raise ValueError(f"should be a list of [camera, camera] edges or \"complete\", "
                             f"got {graph!r}")
        ids = [c.id for c in info.data.get("cameras") or []]
        return [(a, b) for i, a in enumerate(ids) for b in ids[i + 1:]]

    @field_validator("graph")
    @classmethod
    def _graph_ids(cls, graph, info: ValidationInfo):
        cameras = info.data.get("cameras")
        if cameras is None:
            return graph
        ids = {c.id for c in cameras}
        seen = set()
        for i, (a, b) in enumerate(graph):
            for end in (a, b):
                if end not in ids:
                    raise ValueError(f"edge {i} names unknown camera id '{end}'")
            if a == b:
                raise ValueError(f"edge {i} ('{a}', '{b}') is a self loop")
            if frozenset((a, b)) in seen:
                raise ValueError(f"edge {i} ('{a}', '{b}') is listed twice")
            seen.add(frozenset((a, b)))
        return graph

    @field_validator("drones")
    @classmethod
    def _drones_placed(cls, drones, info: ValidationInfo):
        _check_placed([c.id for c in info.data.get("cameras") or []],
                      [(d.id, d.start) for d in drones], "drone {i} ('{id}') start",
                      info.data.get("bounds"))
        return drones

    @field_validator("baseline_cameras")
    @classmethod
    def _baseline_placed(cls, extra, info: ValidationInfo):
        _check_placed([c.id for c in info.data.get("cameras") or []]
                      + [d.id for d in info.data.get("drones") or []],
                      [(c.id, c.position) for c in extra],
                      "baseline camera {i} ('{id}') position", info.data.get("bounds"))
        return extra

    @field_validator("flight")
    @classmethod
    def _drones_inside_fence(cls, flight, info: ValidationInfo):
        bounds, drones = info.data.get("bounds"), info.data.get("drones")
        if bounds is None or drones is None:
            return flight
        m = flight.fence_margin_m
        for i, d in enumerate(drones):
            x, y, _ = d.start
            if not (bounds.x_min - m <= x <= bounds.x_max + m
                    and bounds.y_min - m <= y <= bounds.y_max + m):
                raise ValueError(f"drone {i} ('{d.id}') start {list(d.start)} is outside the "
                                 f"geofence (the bounds grown by fence_margin_m = {m:g} m)")
        return flight

    @field_validator("classifier")
    @classmethod
    def _classes_in_pairs(cls, classifier, info: ValidationInfo):
        pedestrians = info.data.get("pedestrians")
        if pedestrians is not None and pedestrians.classes % 2:
            raise ValueError(f"the classifier's classes come in look-alike pairs: "
                             f"pedestrians.classes must be even, got {pedestrians.classes}")
        return classifier

    @field_validator("tracker")
    @classmethod
    def _tracker_fields(cls, values):
        defaults = TrackerConfig()
        known = [f.name for f in dataclasses.fields(TrackerConfig)]
        for key, value in values.items():
            if key not in known:
                close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
                raise ValueError(f"unknown tracker setting '{key}'" + (
                    f"; did you mean `{close[0]}`?" if close else f" (known: {', '.join(known)})"))
            default = getattr(defaults, key)
            switch = isinstance(default, bool)
            if switch != isinstance(value, bool):
                expected = "true or false" if switch else "a number"
                raise ValueError(f"tracker setting '{key}' must be {expected}, got {value!r}")
            if value < 0:
                raise ValueError(f"tracker setting '{key}' must be >= 0, got {value}")
            # frame and hit counts: tracker_config's int() would truncate 2.7 to 2
            if type(default) is int and not float(value).is_integer():
                raise ValueError(f"tracker setting '{key}' must be a whole number, "
                                 f"got {value}")
        return values

    def tracker_noise(self, camera_id: str | None = None) -> SensorNoise:
        """What camera ``camera_id``'s agent assumes of its sensor's noise (for its
        measurement R): the [measurement_noise] table, whatever the simulated [sensor]
        does; a drone's adds the table's pose uncertainty, a static camera's (or None)
        has none (it is calibrated)."""
        assumed = self.measurement_noise
        is_drone = camera_id is not None and any(d.id == camera_id for d in self.drones)
        return SensorNoise(
            box_noise_frac=assumed.box_noise_frac, depth_noise_rel=assumed.depth_noise_rel,
            depth_noise_abs=assumed.depth_noise_abs,
            pose_position_std_m=assumed.drone_position_std_m if is_drone else 0.0,
            pose_yaw_std_deg=assumed.drone_yaw_std_deg if is_drone else 0.0)

    def classifier_params(self) -> ClassifierParams:
        """The simulated classifier's constants: the [classifier] table and the number
        of logo classes people are drawn with."""
        return ClassifierParams(classes=self.pedestrians.classes,
                                **self.classifier.model_dump())

    def tracker_config(self) -> TrackerConfig:
        """The tracker parameters: defaults with this site's [tracker] overrides."""
        defaults = TrackerConfig()
        return TrackerConfig(**{k: type(getattr(defaults, k))(v) for k, v in self.tracker.items()})

    @field_validator("pedestrians")
    @classmethod
    def _walkers_have_graph(cls, spec, info: ValidationInfo):
        if spec.count and not info.data.get("edges"):
            raise ValueError("simulated pedestrians need waypoints and edges to walk on")
        rects = cls._rects_from(info.data)
        if spec.group_fraction > 0 and rects is not None:
            # A group must fit across the widest path: the narrower side of the widest
            # walkable rectangle (a sidewalk's width, not its length).
            widest = float(np.max(np.minimum(rects[:, 2] - rects[:, 0],
                                             rects[:, 3] - rects[:, 1])))
            if spec.group_width() > widest:
                raise ValueError(
                    f"group_size_max, group_spacing_m: a group of {spec.group_size_max} is "
                    f"{spec.group_width():g} m wide ((group_size_max - 1) * group_spacing_m "
                    f"+ 2 * radius), more than the widest walkable rectangle's narrower side "
                    f"({widest:g} m)")
        return spec

    @staticmethod
    def _rects_from(data: dict) -> np.ndarray | None:
        if "walkable" not in data or "bounds" not in data:
            return None
        rects = data["walkable"] or [data["bounds"].as_rect()]
        return np.asarray(rects, dtype=float)

    # -- derived views ------------------------------------------------------------------
    @property
    def source(self) -> Path | None:
        """The file the site was loaded from (None for a site built in code)."""
        return self._source

    def walkable_rects(self) -> np.ndarray:
        """Walkable rectangles (k, 4) x_min, y_min, x_max, y_max (the bounds if unset)."""
        return np.asarray(self.walkable or [self.bounds.as_rect()], dtype=float)

    def is_walkable(self, points: np.ndarray) -> np.ndarray:
        """Whether ground points (..., 2) are on the walkable area."""
        return _inside_rects(points, self.walkable_rects())

    def trajectory_path(self) -> Path | None:
        """The replayed trajectory CSV, resolved against the site file's folder."""
        if self.pedestrians.trajectory_file is None:
            return None
        root = self._source.parent if self._source is not None else Path(".")
        return root / self.pedestrians.trajectory_file

    def camera_models(self) -> dict[str, PinholeCamera]:
        """Static cameras by id, as pinhole models built from the field of view."""
        return {c.id: c.model() for c in self.cameras}

    def static_baseline(self) -> "Site":
        """The paper's static-camera baseline (SC, sec. 6.3): the site's cameras and its
        ``baseline_cameras``, no drones, in a ring where each camera talks to its two
        neighbours.  The ring follows the cameras' bearing from the scene centre, which
        for cameras round a scene's edge pairs each with its nearest on either side."""
        if not self.baseline_cameras:
            raise SiteError(f"{self.name}: no baseline_cameras, so no static baseline "
                            f"(add [[baseline_cameras]] tables to the site file)")
        b = self.bounds
        centre = ((b.x_min + b.x_max) / 2, (b.y_min + b.y_max) / 2)
        cameras = list(self.cameras) + list(self.baseline_cameras)
        order = sorted(cameras, key=lambda c: math.atan2(c.position[1] - centre[1],
                                                         c.position[0] - centre[0]))
        ring = [(order[i].id, order[(i + 1) % len(order)].id) for i in range(len(order))]
        return self.model_copy(update={"cameras": cameras, "graph": ring, "drones": [],
                                       "baseline_cameras": []})

    def neighbours_at(self, drone_positions: Mapping[str, np.ndarray]) -> dict[str, list[str]]:
        """Every camera's and flying drone's neighbours with the drones at these
        positions (sec. 6.1, :func:`camera_agent.graph.communication_graph`)."""
        return communication_graph(self.graph, {c.id: np.asarray(c.position) for c in self.cameras},
                                   drone_positions)

    def neighbours_of(self, cam_id: str) -> list[str]:
        """Communication neighbours of a camera in the undirected ``graph``."""
        if cam_id not in {c.id for c in self.cameras}:
            raise KeyError(f"unknown camera id '{cam_id}'")
        return [b if a == cam_id else a for a, b in self.graph if cam_id in (a, b)]


def _check_unique(ids: list[str], what: str) -> None:
    seen: set[str] = set()
    for i in ids:
        if i in seen:
            raise ValueError(f"duplicate {what} id '{i}'")
        seen.add(i)


def _check_id_spaces(ids: list[str]) -> None:
    """Consensus ids are minted from a hash of the agent id (no coordination needed);
    two agents whose hashes collide would mint the same ids."""
    seen: dict[int, str] = {}
    for i in ids:
        base = global_id_base(i)
        if base in seen:
            raise ValueError(f"ids '{seen[base]}' and '{i}' hash alike; rename one")
        seen[base] = i


def _check_near(point: Point3, bounds: Bounds, what: str) -> None:
    x, y, z = point
    m = POSE_MARGIN_M
    if not (bounds.x_min - m <= x <= bounds.x_max + m and bounds.y_min - m <= y <= bounds.y_max + m
            and 0.0 <= z <= 10 * m):
        raise ValueError(f"{what} {list(point)} is more than {m:g} m outside the bounds "
                         "or below the ground")


# -- loading ----------------------------------------------------------------------------
def builtin_sites() -> list[str]:
    """Names of the built-in sequences (the bases 'street', 'font' and 'plaza' load
    too); ``plaza-students01*`` replay shared data (:mod:`sim_bridge.data`)."""
    return list(SEQUENCES + PLAZA_SEQUENCES)


def _format_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _format_errors(label: str, err: ValidationError) -> str:
    lines = []
    for e in err.errors(include_url=False):
        reason = str(e["ctx"]["error"]) if e["type"] == "value_error" else e["msg"]
        if e["type"] == "extra_forbidden":
            reason = "not a key here" + _nearest_key(e["loc"])
        lines.append(f"{label}: {_format_loc(e['loc'])}: {reason}")
    return "\n".join(lines)


def _nearest_key(loc: tuple) -> str:
    """For an unknown key at ``loc``: "; did you mean `count`?" when a key of the table
    it is in is spelt nearly so, else the table's keys."""
    model: Any = Site
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part) if isinstance(model, type) and issubclass(
            model, BaseModel) else None
        if field is None:
            return ""
        model = _table_model(field.annotation)
    if not (isinstance(model, type) and issubclass(model, BaseModel)):
        return ""
    names = list(model.model_fields)
    close = difflib.get_close_matches(str(loc[-1]), names, n=1, cutoff=0.6)
    return f"; did you mean `{close[0]}`?" if close else f"; the keys are {', '.join(names)}"


def _table_model(annotation: Any) -> Any:
    """The model a field's value is, or the items of its list are (None if neither)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        inner = _table_model(arg)
        if inner is not None:
            return inner
    return None


def _resolve(name_or_path: str | Path, relative_to: Path | None) -> tuple[Path, str]:
    """The file a site reference means and the label used for it in messages."""
    text = str(name_or_path)
    if isinstance(name_or_path, str) and text in BASE_SITES + SEQUENCES + PLAZA_SEQUENCES:
        return SCENES_DIR / f"{text}.toml", f"{text}.toml"
    path = Path(text)
    if relative_to is not None and not path.is_absolute():
        path = relative_to / path
    return path, str(path if relative_to is None else Path(text))


def _deep_merge(base: dict, over: dict) -> dict:
    """``over`` merged into ``base``: tables merge key by key, everything else replaces."""
    out = dict(base)
    for key, value in over.items():
        out[key] = (_deep_merge(out[key], value)
                    if isinstance(value, dict) and isinstance(out.get(key), dict) else value)
    return out


def _read_tree(path: Path, label: str, chain: tuple[Path, ...]) -> dict:
    """A site file's table with its ``base`` chain merged in, trajectory paths absolute."""
    if not path.is_file():
        hint = ""
        if not chain and path.suffix != ".toml":
            hint = (f" (and not a built-in scene: "
                    f"{', '.join(SEQUENCES + PLAZA_SEQUENCES + BASE_SITES)})")
        raise SiteError(f"{label}: file not found{hint}")
    if path.resolve() in chain:
        raise SiteError(f"{label}: base: inheritance cycle through this file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise SiteError(f"{label}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise SiteError(f"{label}: not a UTF-8 text file") from None
    peds = data.get("pedestrians")
    if isinstance(peds, dict) and isinstance(peds.get("trajectory_file"), str):
        named = peds["trajectory_file"]
        if named.startswith(DATA_PREFIX):
            try:
                peds["trajectory_file"] = str(resolve_data_path(named))
            except ValueError as err:
                raise SiteError(f"{label}: pedestrians.trajectory_file: {err}") from None
        else:
            # Anchor the file to the site file that names it, so an inherited path
            # still works.
            peds["trajectory_file"] = str((path.parent / named).resolve())
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise SiteError(f"{label}: base: should be a site name or a relative path")
    base_path, base_label = _resolve(base, path.parent)
    if not base_path.is_file():
        raise SiteError(f"{label}: base: site '{base}' not found")
    inherited = _read_tree(base_path, base_label, chain + (path.resolve(),))
    own_peds, base_peds = data.get("pedestrians"), inherited.get("pedestrians")
    if isinstance(own_peds, dict) and isinstance(base_peds, dict) and \
            PEDESTRIAN_SOURCES & own_peds.keys():
        # Choosing a pedestrian source replaces the base's choice instead of adding to it.
        inherited["pedestrians"] = {k: v for k, v in base_peds.items()
                                    if k not in PEDESTRIAN_SOURCES}
    return _deep_merge(inherited, data)


def load_site(name_or_path: str | Path) -> Site:
    """Load a built-in site by name (see :func:`builtin_sites`) or a site file by path.

    Raises :class:`SiteError` naming file, key path and reason for every problem.
    """
    path, label = _resolve(name_or_path, None)
    data = _read_tree(path, label, ())
    if not data:
        raise SiteError(f"{label}: the file is empty (a site needs name, bounds and "
                        "cameras, or a base to take them from)")
    try:
        site = Site.model_validate(data, context={"root": path.parent})
    except ValidationError as exc:
        raise SiteError(_format_errors(label, exc)) from None
    site._source = path.resolve()
    return site


# -- coverage ---------------------------------------------------------------------------
def walkable_samples(site: Site, spacing: float = 0.5) -> np.ndarray:
    """Ground points (n, 2) on a regular grid of cell centres over the walkable area."""
    b = site.bounds
    xs = np.arange(b.x_min + spacing / 2, b.x_max, spacing)
    ys = np.arange(b.y_min + spacing / 2, b.y_max, spacing)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    return grid[site.is_walkable(grid)]


def camera_sees(camera: PinholeCamera, points: np.ndarray, sensor: SensorModel,
                person_height: float = 1.7, person_width: float = 0.6) -> np.ndarray:
    """Whether a person standing at each ground point (n, 2) could be detected by the
    camera: foot point in the image and in front, within range, box tall enough."""
    base = np.column_stack([points, np.zeros(len(points))])
    n = len(points)
    boxes, depth = camera.cylinder_boxes(base, np.full(n, person_width),
                                         np.full(n, person_height))
    with np.errstate(invalid="ignore"):
        foot_u = 0.5 * (boxes[:, 0] + boxes[:, 2])
        in_image = ((foot_u >= 0) & (foot_u <= camera.width)
                    & (boxes[:, 3] >= 0) & (boxes[:, 3] <= camera.height))
        tall = boxes[:, 3] - boxes[:, 1] >= sensor.min_box_height_px
    near = camera.distance_to(base) <= sensor.max_range_m
    return (depth > 0) & in_image & tall & near


def coverage(site: Site, spacing: float = 0.5) -> dict[str, Any]:
    """How much of the walkable area the static cameras watch.

    A grid point counts as covered by a camera when :func:`camera_sees` holds for a
    1.7 m person there.  Returns the fractions covered by >= 1 and >= 2 cameras
    (``at_least_1``, ``at_least_2``), each camera's own fraction (``per_camera``) and
    the number of grid samples (``samples``).  Tracking needs every walkable point seen
    (no blind strips where identities are lost) and benefits from double coverage.
    """
    points = walkable_samples(site, spacing)
    seen = np.stack([camera_sees(cam, points, site.sensor)
                     for cam in site.camera_models().values()])
    count = seen.sum(axis=0)
    return {"at_least_1": float(np.mean(count >= 1)), "at_least_2": float(np.mean(count >= 2)),
            "per_camera": {c.id: float(s.mean()) for c, s in zip(site.cameras, seen)},
            "samples": int(len(points))}


def unseen_people(site: Site, frames: np.ndarray, ids: np.ndarray, xy: np.ndarray
                  ) -> dict[str, Any]:
    """Who of a run's people no static camera could detect, from its person-frames
    (``frames``, ``ids`` (n,), ground positions ``xy`` (n, 2)): a recorded trajectory file
    placed in a site may walk people where no camera looks.

    A person-frame is seen when :func:`camera_sees` holds for a 1.7 m person there in at
    least one of the site's cameras.  Returns the counts of ``people``, of those never
    seen (``never_seen``), of ``person_frames`` and of ``unseen_person_frames``, and
    ``frame_ranges``: ``[first, last]`` of every run of consecutive frames in which
    somebody present is unseen."""
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    seen = np.zeros(len(xy), dtype=bool)
    for camera in site.camera_models().values():
        seen |= camera_sees(camera, xy, site.sensor)
    people, person = np.unique(ids, return_inverse=True)
    ever_seen = np.bincount(person, weights=seen, minlength=len(people)) > 0
    unseen_frames = np.unique(frames[~seen])
    breaks = np.flatnonzero(np.diff(unseen_frames) > 1)
    firsts = np.concatenate([unseen_frames[:1], unseen_frames[breaks + 1]])
    lasts = np.concatenate([unseen_frames[breaks], unseen_frames[-1:]])
    return {"people": int(len(people)), "never_seen": int((~ever_seen).sum()),
            "person_frames": int(len(xy)), "unseen_person_frames": int((~seen).sum()),
            "frame_ranges": [[int(a), int(b)] for a, b in zip(firsts, lasts)]}
