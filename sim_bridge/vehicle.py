"""A simulated quadrotor in the site frame, and the frame conversions around it.

The vehicle is pure: no sockets and no clock of its own.  Its owner (the MAVLink
endpoint of :mod:`sim_bridge.autopilot`, or a test) calls :meth:`Vehicle.step` with the
elapsed time and sends it commands; it integrates at the site's ``[flight]``
``physics_hz`` (at least 100 Hz) whatever step it is given.

Frames (the drone agent imports these conversions instead of writing its own):

- **site**: x east, y north, z up, metres; yaw in degrees counter-clockwise from +x.
- **MAVLink LOCAL_NED**: relative to the drone's home, its start x, y at ground level:
  north = y - y0, east = x - x0, down = -z; yaw in degrees clockwise from north,
  ``ned_yaw = 90 - site_yaw`` wrapped to (-180, 180].
- **geodetic**: a flat Earth tangent at the site origin, whose latitude, longitude and
  ground altitude the site's ``[flight.origin]`` gives; good to centimetres over a site.

Flight model: the velocity follows the commanded velocity with a first-order lag
(``velocity_time_constant_s``), its change limited to ``max_accel_m_s2`` and its norm to
``max_speed_m_s``; a position target becomes a commanded velocity through a square-root
position controller (linear near the target, constant deceleration far from it), so the
vehicle arrives without overshoot.  Heading follows a yaw target through a P controller
or a yaw-rate command, limited to ``max_yaw_rate_deg_s``.  No wind, no attitude
dynamics; roll and pitch are reported as the tilt a quadrotor needs for its acceleration.
Touching the ground stops the vehicle at once (the one place the acceleration limit does
not hold).  External setpoints, position targets included, must keep coming: after
``setpoint_timeout_s`` without one the vehicle brakes and holds where it is.

State estimate: what the autopilot knows of its own flight is its estimate
(:class:`StateEstimator`, the site's ``[flight.estimate]``): the true state of ``lag_s``
ago plus a slowly varying bias and white noise.  Its MAVLink telemetry reports the
estimate (:meth:`Vehicle.estimate`), never the truth, and the vehicle flies in the
estimate's frame, as a real autopilot's position loop flies on its EKF: setpoints,
holds, takeoff altitudes and landing points are where the estimate says, so a vehicle
holding a setpoint reports being there and is truly off by the bias (the loop flies on
the current biased state: the lag is the telemetry's, and the loop's bandwidth filters
the white noise).  The geofence and the ground are the truth's.

Geofence: the site bounds grown by ``fence_margin_m``, up to ``max_altitude_m``, and
``min_altitude_m`` as a floor while flying (not while taking off or landing).  The
vehicle never leaves it: targets outside are clamped (and counted in
:attr:`Vehicle.clamped`), commanded velocities are limited so the vehicle can always
brake before a wall, and a last check would clamp the position and count a breach in
:attr:`Vehicle.breaches` (which the controller keeps at zero).
"""

from __future__ import annotations

import enum
import logging
import math
import zlib
from collections import deque
from dataclasses import dataclass

import numpy as np

from .site import Bounds, EstimateModel, FlightModel, GeoOrigin, Site

log = logging.getLogger(__name__)

Point3 = tuple[float, float, float]

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius, for the flat-earth conversion
GRAVITY_M_S2 = 9.80665
# Targets are clamped this far inside the fence and commanded velocities brake this far
# inside it, so that a vehicle tracking a clamped target never touches the fence itself.
TARGET_STANDOFF_M = 0.10
LIMIT_STANDOFF_M = 0.05
BRAKE_STANDOFF_M = 0.02
# The position controller and the fence limiter plan with 40 % of the acceleration
# limit, leaving the rest for the velocity loop's lag.  The emergency brake engages once
# an axis needs half the limit to stop before a wall, and then brakes at exactly what it
# needs, which stays constant: below 1/sqrt(3) of the limit, so three axes braking at
# once (a corner) still fit within it.
PLANNED_DECEL_FRACTION = 0.4
EMERGENCY_DECEL_FRACTION = 0.5
TAKEOFF_TOLERANCE_M = 0.10  # a takeoff is complete this close to its altitude
TOUCHDOWN_SPEED_M_S = 0.3  # the landing descent slows to this just above the ground
CLAMP_LOG_INTERVAL_S = 1.0  # at most one clamp warning per second per vehicle
#: The estimate's random stream is keyed by this and the drone's id, apart from the
#: world's streams (:class:`sim_bridge.world.World`) of the same seed.
ESTIMATE_STREAM_KEY = zlib.crc32(b"autopilot state estimate")


# -- frame conversions ------------------------------------------------------------------
def wrap_deg(angle_deg: float) -> float:
    """An angle in degrees wrapped to (-180, 180]."""
    a = math.fmod(angle_deg, 360.0)
    if a > 180.0:
        a -= 360.0
    elif a <= -180.0:
        a += 360.0
    return a


def site_yaw_to_ned(yaw_deg: float) -> float:
    """Site yaw (CCW from east) to MAVLink NED yaw (clockwise from north), degrees."""
    return wrap_deg(90.0 - yaw_deg)


def ned_yaw_to_site(yaw_deg: float) -> float:
    """MAVLink NED yaw (clockwise from north) to site yaw (CCW from east), degrees."""
    return wrap_deg(90.0 - yaw_deg)


def site_to_ned(point: Point3, home: tuple[float, float]) -> Point3:
    """A site point (x, y, z) as LOCAL_NED (north, east, down) relative to home (x0, y0)."""
    x, y, z = point
    return (y - home[1], x - home[0], -z)


def ned_to_site(ned: Point3, home: tuple[float, float]) -> Point3:
    """A LOCAL_NED point (north, east, down) relative to home (x0, y0) as site (x, y, z)."""
    north, east, down = ned
    return (home[0] + east, home[1] + north, -down)


def site_velocity_to_ned(velocity: Point3) -> Point3:
    """A site velocity (east, north, up) as NED (north, east, down)."""
    vx, vy, vz = velocity
    return (vy, vx, -vz)


def ned_velocity_to_site(velocity: Point3) -> Point3:
    """A NED velocity (north, east, down) as site (east, north, up)."""
    vn, ve, vd = velocity
    return (ve, vn, -vd)


def site_to_geodetic(point: Point3, origin: GeoOrigin) -> Point3:
    """A site point as (latitude deg, longitude deg, altitude m above mean sea level)."""
    x, y, z = point
    lat = origin.lat_deg + math.degrees(y / EARTH_RADIUS_M)
    lon = origin.lon_deg + math.degrees(
        x / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))))
    return (lat, lon, origin.alt_m + z)


def geodetic_to_site(lat_deg: float, lon_deg: float, alt_m: float,
                     origin: GeoOrigin) -> Point3:
    """Latitude, longitude (deg) and altitude above mean sea level (m) as a site point."""
    y = math.radians(lat_deg - origin.lat_deg) * EARTH_RADIUS_M
    x = (math.radians(lon_deg - origin.lon_deg)
         * EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg)))
    return (x, y, alt_m - origin.alt_m)


def tilt_for(acceleration, yaw_deg: float) -> tuple[float, float]:
    """(roll, pitch) in radians, MAVLink body convention (roll right-wing down, pitch
    nose up): the tilt with which a quadrotor heading ``yaw_deg`` (site) produces the
    site ``acceleration`` (east, north, up)."""
    heading = math.radians(site_yaw_to_ned(yaw_deg))
    a_east, a_north, a_up = (float(a) for a in acceleration)
    forward = a_north * math.cos(heading) + a_east * math.sin(heading)
    right = -a_north * math.sin(heading) + a_east * math.cos(heading)
    lift = max(GRAVITY_M_S2 + a_up, 1e-3)
    return math.atan2(right, lift), -math.atan2(forward, lift)


# -- state estimate ---------------------------------------------------------------------
def estimate_rng(seed: int, drone_id: str) -> np.random.Generator:
    """The generator of one drone's estimate errors in the run of ``seed``: keyed by the
    drone's id, so that the other drones and the world's streams do not move it."""
    key = zlib.crc32(drone_id.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(
        seed, spawn_key=(ESTIMATE_STREAM_KEY, key)))


@dataclass(frozen=True)
class NavigationEstimate:
    """What an autopilot believes of its own flight, in the site frame: what its
    telemetry reports (positions in metres, yaw in degrees CCW from +x, roll and pitch
    in radians in the MAVLink body convention)."""

    time: float
    position: Point3
    velocity: Point3
    yaw_deg: float
    yaw_rate_deg_s: float
    roll_rad: float
    pitch_rad: float


class StateEstimator:
    """An autopilot's state estimate of a vehicle's true state (the site's
    ``[flight.estimate]``, :class:`sim_bridge.site.EstimateModel`).

    :meth:`record` takes the true state after every physics step; :meth:`estimate` is
    the true state ``lag_s`` before the latest one (linearly interpolated between
    steps; the first state before there is that much history) plus the bias and the
    white noise of the latest step.  The bias is a first-order Gauss-Markov process per
    position axis and for the heading, stationary from the start (standard deviations
    ``position_bias_m``, ``yaw_bias_deg``; correlation time ``bias_time_s``), advanced
    exactly over each step's length, so the errors do not depend on the step size's
    history; the white noise (``position_noise_m``, ``attitude_noise_deg`` on roll,
    pitch and yaw) is drawn anew every step.  The velocity is reported lagged but
    without an error of its own: the bias's rate is negligible at correlation times of
    tens of seconds.  Every value 0 reports the latest true state exactly.
    """

    def __init__(self, model: EstimateModel, rng: np.random.Generator):
        self.model = model
        self._rng = rng
        self.position_bias = model.position_bias_m * rng.standard_normal(3)
        self.yaw_bias_deg = model.yaw_bias_deg * float(rng.standard_normal())
        self._position_noise = np.zeros(3)
        self._attitude_noise_deg = np.zeros(3)  # roll, pitch, yaw
        # (time, position, velocity, acceleration, yaw_deg, yaw_rate_deg_s), oldest first
        self._history: deque[tuple] = deque()

    def record(self, time: float, position: np.ndarray, velocity: np.ndarray,
               acceleration: np.ndarray, yaw_deg: float, yaw_rate_deg_s: float) -> None:
        """The true state after a physics step (times strictly increasing)."""
        m = self.model
        if self._history:
            decay = math.exp(-(time - self._history[-1][0]) / m.bias_time_s)
            spread = math.sqrt(1.0 - decay * decay)
            drift = self._rng.standard_normal(4)
            self.position_bias = decay * self.position_bias \
                + m.position_bias_m * spread * drift[:3]
            self.yaw_bias_deg = decay * self.yaw_bias_deg + m.yaw_bias_deg * spread * drift[3]
            white = self._rng.standard_normal(6)
            self._position_noise = m.position_noise_m * white[:3]
            self._attitude_noise_deg = m.attitude_noise_deg * white[3:]
        self._history.append((time, position.copy(), velocity.copy(), acceleration.copy(),
                              yaw_deg, yaw_rate_deg_s))
        # keep the newest state at or before (now - lag), and everything after it
        target = time - m.lag_s
        while len(self._history) > 1 and self._history[1][0] <= target:
            self._history.popleft()

    def _lagged(self) -> tuple:
        """The true state ``lag_s`` before the latest one."""
        target = self._history[-1][0] - self.model.lag_s
        older = self._history[0]
        if len(self._history) == 1 or older[0] >= target:
            return older
        newer = self._history[1]
        f = (target - older[0]) / (newer[0] - older[0])
        t, p, v, a = (older[i] + f * (newer[i] - older[i]) for i in range(4))
        yaw = wrap_deg(older[4] + f * wrap_deg(newer[4] - older[4]))
        return t, p, v, a, yaw, older[5] + f * (newer[5] - older[5])

    def estimate(self) -> NavigationEstimate:
        """The autopilot's estimate now (the time is the latest step's)."""
        _, p, v, a, yaw, yaw_rate = self._lagged()
        roll, pitch = tilt_for(a, yaw)
        noise = np.radians(self._attitude_noise_deg)
        return NavigationEstimate(
            self._history[-1][0], tuple(map(float, p + self.position_bias + self._position_noise)),
            tuple(map(float, v)), wrap_deg(yaw + self.yaw_bias_deg + self._attitude_noise_deg[2]),
            float(yaw_rate), roll + float(noise[0]), pitch + float(noise[1]))


# -- geofence ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Geofence:
    """The box a vehicle may never leave, plus the floor it keeps while flying."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    min_altitude: float
    max_altitude: float

    @classmethod
    def for_site(cls, bounds: Bounds, flight: FlightModel) -> Geofence:
        """The site bounds grown by the fence margin, between the flight altitudes."""
        m = flight.fence_margin_m
        return cls(bounds.x_min - m, bounds.x_max + m, bounds.y_min - m, bounds.y_max + m,
                   flight.min_altitude_m, flight.max_altitude_m)

    def lower(self, floor: bool) -> np.ndarray:
        """Lowest x, y, z allowed; z is the minimum altitude only with ``floor``."""
        return np.array([self.x_min, self.y_min, self.min_altitude if floor else -math.inf])

    def upper(self) -> np.ndarray:
        """Highest x, y, z allowed."""
        return np.array([self.x_max, self.y_max, self.max_altitude])

    def contains_ground_point(self, x: float, y: float) -> bool:
        """Whether a point on the ground lies within the fence's horizontal extent."""
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max

    def outside(self, point) -> bool:
        """Whether a target (x, y, z) lies outside the fence or below its floor."""
        point = np.asarray(point, float)
        return bool(np.any(point < self.lower(floor=True)) or np.any(point > self.upper()))

    def clamp_target(self, point: np.ndarray) -> tuple[np.ndarray, bool]:
        """A target moved inside the fence and above the floor (a standoff inside the
        walls), and whether it was outside the fence to begin with."""
        lo, hi = self.lower(floor=True), self.upper()
        clamped = np.clip(point, lo + TARGET_STANDOFF_M, hi - TARGET_STANDOFF_M)
        return clamped, self.outside(point)


# -- commands and state -----------------------------------------------------------------
class Mode(enum.Enum):
    """What the vehicle is doing; each autopilot style names these its own way."""

    STANDBY = "standby"  # start-up mode, no autonomous motion (ArduCopter STABILIZE)
    GUIDED = "guided"    # follows external setpoints (ArduCopter GUIDED, PX4 OFFBOARD)
    HOLD = "hold"        # holds position (ArduCopter LOITER, PX4 AUTO.LOITER)
    TAKEOFF = "takeoff"  # climbs to a takeoff altitude, then GUIDED or HOLD
    LAND = "land"        # descends where it is and disarms on touchdown


class VehicleError(RuntimeError):
    """A command the vehicle cannot carry out in its current state."""


@dataclass(frozen=True)
class Setpoint:
    """One external setpoint in the site frame: a position and/or a velocity, and at
    most one of a yaw or a yaw rate (neither keeps the current heading)."""

    position: Point3 | None = None
    velocity: Point3 | None = None
    yaw_deg: float | None = None
    yaw_rate_deg_s: float | None = None

    def __post_init__(self) -> None:
        if self.position is None and self.velocity is None:
            raise ValueError("a setpoint needs a position or a velocity")
        if self.yaw_deg is not None and self.yaw_rate_deg_s is not None:
            raise ValueError("give a yaw or a yaw rate, not both")
        for name in ("position", "velocity"):
            value = getattr(self, name)
            if value is not None and (len(value) != 3 or not all(map(math.isfinite, value))):
                raise ValueError(f"setpoint {name} must be three finite numbers, got {value}")
        for name in ("yaw_deg", "yaw_rate_deg_s"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ValueError(f"setpoint {name} must be finite, got {value}")


@dataclass(frozen=True)
class FlightState:
    """A snapshot of one drone's flight, in the site frame (the drone camera's pose is
    ``position`` and ``yaw_deg``)."""

    drone_id: str
    time: float
    position: Point3
    velocity: Point3
    yaw_deg: float
    armed: bool
    landed: bool
    mode: Mode


@dataclass
class _Goal:
    """What the controller tracks: a position and/or a velocity, a yaw or a yaw rate."""

    position: np.ndarray | None = None
    velocity: np.ndarray | None = None
    yaw_deg: float | None = None
    yaw_rate_deg_s: float | None = None
    streamed: bool = False  # an external setpoint (times out), not a hold or takeoff
    fence_limited: bool = False  # already counted as clamped by the fence limiter

    def as_setpoint(self) -> Setpoint:
        return Setpoint(None if self.position is None else tuple(map(float, self.position)),
                        None if self.velocity is None else tuple(map(float, self.velocity)),
                        self.yaw_deg, self.yaw_rate_deg_s)


def _limit_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector * (limit / norm) if norm > limit else vector


class Vehicle:
    """A quadrotor that starts disarmed on the ground at its home (x0, y0, 0).

    Commands: :meth:`arm`, :meth:`disarm`, :meth:`set_mode`, :meth:`takeoff`,
    :meth:`land`, :meth:`hold`, :meth:`set_setpoint`; each raises :class:`VehicleError`
    when the vehicle's state forbids it (the autopilot endpoint checks its own rules
    first and answers MAVLink with the proper result).  Setpoints are remembered in any
    mode but flown only in GUIDED; in GUIDED, once they stop for ``setpoint_timeout_s``
    the vehicle holds where it is (and, with :attr:`exit_guided_on_setpoint_loss`, as
    PX4 does, switches to HOLD).
    """

    def __init__(self, drone_id: str, home: tuple[float, float], yaw_deg: float,
                 fence: Geofence, flight: FlightModel | None = None, seed: int = 0):
        if not fence.contains_ground_point(*home):
            raise ValueError(f"drone '{drone_id}' home {list(home)} is outside the geofence")
        self.drone_id = drone_id
        self.home = (float(home[0]), float(home[1]))
        self.fence = fence
        self.flight = flight if flight is not None else FlightModel()
        self.exit_guided_on_setpoint_loss = False
        self.clamped = 0
        self.breaches = 0
        self._dt_max = 1.0 / self.flight.physics_hz
        self._p = np.array([self.home[0], self.home[1], 0.0])
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._yaw = wrap_deg(yaw_deg)
        self._yaw_rate = 0.0
        self._time = 0.0
        self._armed = False
        self._landed = True
        self._landed_since = 0.0
        self._mode = Mode.STANDBY
        self._goal: _Goal | None = None
        self._latest: _Goal | None = None
        self._latest_time = -math.inf
        self._after_takeoff = Mode.HOLD
        self._land_xy = self._p[:2].copy()
        self._above_floor = False
        self._last_clamp_log = -math.inf
        self._estimator = StateEstimator(self.flight.estimate, estimate_rng(seed, drone_id))
        self._record()

    @classmethod
    def from_site(cls, site: Site, drone_id: str, seed: int = 0) -> Vehicle:
        """The vehicle of one of the site's drones, with the site's flight model; its
        estimate's errors are those of the run of ``seed``."""
        for spec in site.drones:
            if spec.id == drone_id:
                return cls(spec.id, spec.start[:2], spec.yaw_deg,
                           Geofence.for_site(site.bounds, site.flight), site.flight, seed)
        raise KeyError(f"site '{site.name}' has no drone '{drone_id}' "
                       f"(drones: {', '.join(d.id for d in site.drones) or 'none'})")

    # -- state ----------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulated seconds since the vehicle was created."""
        return self._time

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def landed(self) -> bool:
        return self._landed

    @property
    def position(self) -> np.ndarray:
        """Site position (x, y, z), metres (a copy)."""
        return self._p.copy()

    @property
    def velocity(self) -> np.ndarray:
        """Site velocity (east, north, up), m/s (a copy)."""
        return self._v.copy()

    @property
    def acceleration(self) -> np.ndarray:
        """Site acceleration of the last integration step, m/s^2 (a copy)."""
        return self._a.copy()

    @property
    def yaw_deg(self) -> float:
        """Heading, degrees CCW from east, in (-180, 180]."""
        return self._yaw

    @property
    def yaw_rate_deg_s(self) -> float:
        """Heading rate, degrees per second CCW."""
        return self._yaw_rate

    @property
    def climbing_to(self) -> float | None:
        """The altitude of the takeoff in progress, if any."""
        if self._mode is Mode.TAKEOFF and self._goal is not None:
            return float(self._goal.position[2])
        return None

    def state(self) -> FlightState:
        """A snapshot of the flight state."""
        return FlightState(self.drone_id, self._time, tuple(map(float, self._p)),
                           tuple(map(float, self._v)), self._yaw, self._armed, self._landed,
                           self._mode)

    def setpoint_age(self) -> float:
        """Seconds since the last external setpoint (inf if none yet)."""
        return self._time - self._latest_time

    def target(self) -> Setpoint | None:
        """The external setpoint being flown (after clamping), if any."""
        if self._mode is Mode.GUIDED and self._goal is not None and self._goal.streamed:
            return self._goal.as_setpoint()
        return None

    def attitude(self) -> tuple[float, float]:
        """(roll, pitch) in radians, MAVLink body convention (roll right-wing down,
        pitch nose up): the tilt that produces the current acceleration."""
        return tilt_for(self._a, self._yaw)

    def estimate(self) -> NavigationEstimate:
        """The autopilot's estimate of its flight (what its telemetry reports)."""
        return self._estimator.estimate()

    # -- commands ---------------------------------------------------------------------------
    def arm(self) -> None:
        """Arm the motors (on the ground only)."""
        if self._armed:
            return
        if not self._landed:
            raise VehicleError("cannot arm in the air")
        self._armed = True
        self._landed_since = self._time

    def disarm(self) -> None:
        """Stop the motors (on the ground only: a disarmed quadrotor falls)."""
        if not self._landed:
            raise VehicleError("cannot disarm in the air")
        self._armed = False
        self._goal = None

    def set_mode(self, mode: Mode) -> None:
        """Switch mode.  GUIDED flies the latest setpoint if it is still fresh and holds
        otherwise; HOLD holds where the vehicle can stop; LAND descends where it is."""
        if mode is Mode.TAKEOFF:
            raise VehicleError("use takeoff(altitude) to take off")
        if mode is Mode.STANDBY and not self._landed:
            raise VehicleError("STANDBY has no pilot to fly with: only on the ground")
        self._mode = mode
        if mode is Mode.GUIDED and self._latest is not None \
                and self.setpoint_age() <= self.flight.setpoint_timeout_s:
            self._goal = self._latest
        elif mode is Mode.LAND:
            self._goal = None
            self._land_xy = self._stopping_point()[:2]
            self._above_floor = False
            if self._landed and self._armed:  # already down: landing is done
                self.disarm()
        elif mode is Mode.STANDBY:
            self._goal = None
        else:
            self._hold_here()

    def takeoff(self, altitude: float, then: Mode = Mode.HOLD) -> bool:
        """Climb to ``altitude`` (metres above home) above the current ground point, then
        switch to ``then`` (GUIDED or HOLD).  The altitude is clamped into the fence's
        altitudes; returns whether it had to be."""
        if not self._armed:
            raise VehicleError("cannot take off disarmed")
        if then not in (Mode.GUIDED, Mode.HOLD):
            raise ValueError(f"a takeoff ends in GUIDED or HOLD, not {then.name}")
        if not math.isfinite(altitude):
            raise ValueError(f"takeoff altitude must be finite, got {altitude}")
        start = self._stopping_point() if not self._landed else self._navigated()
        target, outside = self.fence.clamp_target(np.array([start[0], start[1], altitude]))
        if outside:
            self._note_clamp(f"takeoff altitude {altitude:.1f} m is outside the geofence "
                             f"altitudes, clamped to {target[2]:.1f} m")
        self._goal = _Goal(position=target)
        self._mode = Mode.TAKEOFF
        self._after_takeoff = then
        return outside

    def land(self) -> None:
        """Descend where the vehicle can stop, and disarm on touchdown."""
        self.set_mode(Mode.LAND)

    def hold(self) -> None:
        """Hold position."""
        self.set_mode(Mode.HOLD)

    def set_setpoint(self, setpoint: Setpoint) -> bool:
        """Take an external setpoint (flown now in GUIDED, remembered otherwise).  A
        position outside the fence is clamped into it; returns whether it had to be."""
        position, outside = None, False
        if setpoint.position is not None:
            position, outside = self.fence.clamp_target(np.array(setpoint.position, float))
            if outside:
                self._note_clamp(f"setpoint {list(setpoint.position)} is outside the "
                                 f"geofence, clamped to {np.round(position, 2).tolist()}")
        velocity = None if setpoint.velocity is None else \
            _limit_norm(np.array(setpoint.velocity, float), self.flight.max_speed_m_s)
        goal = _Goal(position, velocity, setpoint.yaw_deg, setpoint.yaw_rate_deg_s,
                     streamed=True)
        self._latest, self._latest_time = goal, self._time
        if self._mode is Mode.GUIDED:
            self._goal = goal
        return outside

    # -- integration ----------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds, in sub-steps of at most
        1 / physics_hz."""
        if not (dt >= 0 and math.isfinite(dt)):
            raise ValueError(f"step needs a finite dt >= 0, got {dt}")
        n = math.ceil(dt / self._dt_max - 1e-9)
        for _ in range(n):
            self._substep(dt / n)
            self._record()

    def _record(self) -> None:
        self._estimator.record(self._time, self._p, self._v, self._a, self._yaw,
                               self._yaw_rate)

    def _substep(self, h: float) -> None:
        self._time += h
        if self._armed:
            self._check_setpoint_loss()
            self._check_auto_disarm()
        if not self._armed:
            self._v[:] = 0.0
            self._a[:] = 0.0
            self._yaw_rate = 0.0
            return
        f = self.flight
        floor = self._floor_active()
        v_cmd, rate_cmd = self._guidance()
        v_cmd = self._limit_for_fence(_limit_norm(v_cmd, f.max_speed_m_s), floor)
        accel = _limit_norm((v_cmd - self._v) / f.velocity_time_constant_s, f.max_accel_m_s2)
        accel = self._brake_for_fence(accel, floor)
        v = _limit_norm(self._v + accel * h, f.max_speed_m_s)
        p = self._p + v * h
        if p[2] < 0.0:  # the ground stops the vehicle
            p[2] = 0.0
            v[2] = max(v[2], 0.0)
        p, v = self._enforce_fence(p, v, floor)
        self._a = (v - self._v) / h
        self._p, self._v = p, v
        self._yaw_rate = float(np.clip(rate_cmd, -f.max_yaw_rate_deg_s, f.max_yaw_rate_deg_s))
        self._yaw = wrap_deg(self._yaw + self._yaw_rate * h)
        self._update_ground_contact()
        self._check_takeoff_done()

    def _guidance(self) -> tuple[np.ndarray, float]:
        """Commanded velocity (site frame) and yaw rate (deg/s) for the current goal."""
        if self._mode is Mode.LAND:
            v = np.zeros(3)
            v[:2] = self._approach(np.append(self._land_xy - self._navigated()[:2], 0.0))[:2]
            planned = PLANNED_DECEL_FRACTION * self.flight.max_accel_m_s2
            v[2] = -max(TOUCHDOWN_SPEED_M_S,
                        min(self.flight.land_speed_m_s, math.sqrt(2 * planned * self._p[2])))
            return v, 0.0
        goal = self._goal
        if goal is None:
            return np.zeros(3), 0.0
        here = self._navigated()
        heading = self._yaw + self._estimator.yaw_bias_deg
        v = np.zeros(3)
        if goal.position is not None:
            v += self._approach(goal.position - here)
        if goal.velocity is not None:
            v += goal.velocity
        if goal.yaw_deg is not None:
            rate = self.flight.yaw_gain * wrap_deg(goal.yaw_deg - heading)
        else:
            rate = goal.yaw_rate_deg_s or 0.0
        return v, rate

    def _approach(self, error: np.ndarray) -> np.ndarray:
        """Square-root position controller: speed k*d near the target, sqrt(2 a d) far
        from it, so the vehicle can always stop at the target within the planned
        deceleration."""
        d = float(np.linalg.norm(error))
        if d < 1e-9:
            return np.zeros(3)
        planned = PLANNED_DECEL_FRACTION * self.flight.max_accel_m_s2
        return error / d * min(self.flight.position_gain * d, math.sqrt(2 * planned * d))

    def _limit_for_fence(self, v_cmd: np.ndarray, floor: bool) -> np.ndarray:
        """Cap each commanded velocity component so the vehicle can brake, at the planned
        deceleration, before the fence wall it heads for; the first time a setpoint needs
        this it counts as clamped."""
        planned = PLANNED_DECEL_FRACTION * self.flight.max_accel_m_s2
        lo, hi = self.fence.lower(floor), self.fence.upper()
        out = v_cmd.copy()
        for i in range(3):
            up_cap = math.sqrt(2 * planned * max(hi[i] - LIMIT_STANDOFF_M - self._p[i], 0.0))
            down_cap = math.sqrt(2 * planned * max(self._p[i] - lo[i] - LIMIT_STANDOFF_M, 0.0))
            out[i] = min(max(out[i], -down_cap), up_cap)
        goal = self._goal
        if goal is not None and goal.streamed and not goal.fence_limited \
                and float(np.max(np.abs(out - v_cmd))) > 1e-3:
            goal.fence_limited = True
            self._note_clamp(f"setpoint velocity {np.round(v_cmd, 2).tolist()} heads out of "
                             "the geofence, slowed to stop inside it")
        return out

    def _brake_for_fence(self, accel: np.ndarray, floor: bool) -> np.ndarray:
        """Emergency brake: whenever the current velocity needs more than half the
        acceleration limit to stop before a wall, decelerate as hard as it takes (at most
        the limit), taking the acceleration budget from the other axes."""
        a_max = self.flight.max_accel_m_s2
        lo, hi = self.fence.lower(floor), self.fence.upper()
        out = accel.copy()
        for i in range(3):
            s = self._v[i]
            if s == 0.0:
                continue
            room = (hi[i] - self._p[i] if s > 0 else self._p[i] - lo[i]) - BRAKE_STANDOFF_M
            need = a_max if room <= 0 else s * s / (2 * room)
            if need < EMERGENCY_DECEL_FRACTION * a_max:
                continue
            brake = min(need, a_max)
            out[i] = min(out[i], -brake) if s > 0 else max(out[i], brake)
            others = [j for j in range(3) if j != i]
            budget = math.sqrt(max(a_max * a_max - out[i] * out[i], 0.0))
            out[others] = _limit_norm(out[others], budget)
        return out

    def _enforce_fence(self, p: np.ndarray, v: np.ndarray,
                       floor: bool) -> tuple[np.ndarray, np.ndarray]:
        """The last line: a position outside the fence is a breach (counted and logged;
        the controller above should make this impossible) and is clamped back."""
        lo, hi = self.fence.lower(floor), self.fence.upper()
        if np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9):
            return p, v
        self.breaches += 1
        log.error("%s: geofence breach at %s (%d so far); clamped back", self.drone_id,
                  np.round(p, 3).tolist(), self.breaches)
        clamped = np.clip(p, lo, hi)
        v = np.where(clamped != p, 0.0, v)
        return clamped, v

    def _floor_active(self) -> bool:
        """The minimum altitude binds once the vehicle is above it and not descending
        (so it can always stop above it), until it lands: takeoffs and landings pass
        through it."""
        if self._mode is not Mode.LAND and self._p[2] >= self.fence.min_altitude \
                and self._v[2] >= -1e-6:
            self._above_floor = True
        return self._above_floor and self._mode is not Mode.LAND

    def _update_ground_contact(self) -> None:
        if self._landed and self._p[2] > 0.0:
            self._landed = False
        elif not self._landed and self._p[2] <= 0.0:
            self._landed = True
            self._landed_since = self._time
            self._above_floor = False
            self._v[:] = 0.0
            if self._mode is Mode.LAND:
                log.info("%s: landed, disarming", self.drone_id)
                self.disarm()

    def _check_takeoff_done(self) -> None:
        climb = self.climbing_to
        if climb is not None and abs(self._navigated()[2] - climb) <= TAKEOFF_TOLERANCE_M:
            self.set_mode(self._after_takeoff)

    def _check_setpoint_loss(self) -> None:
        goal = self._goal
        if self._mode is Mode.GUIDED and goal is not None and goal.streamed \
                and self.setpoint_age() > self.flight.setpoint_timeout_s:
            log.warning("%s: no setpoint for %.1f s, holding position", self.drone_id,
                        self.flight.setpoint_timeout_s)
            self.set_mode(Mode.HOLD if self.exit_guided_on_setpoint_loss else Mode.GUIDED)

    def _check_auto_disarm(self) -> None:
        limit = self.flight.auto_disarm_s
        if limit > 0 and self._landed and self._time - self._landed_since > limit:
            log.info("%s: armed on the ground for %.0f s without taking off, disarming",
                     self.drone_id, limit)
            self.disarm()

    def _hold_here(self) -> None:
        self._goal = None if self._landed else _Goal(position=self._stopping_point())

    def _navigated(self) -> np.ndarray:
        """Where the vehicle's own position loop believes it is: the frame it flies in
        (see the module docstring)."""
        return self._p + self._estimator.position_bias

    def _stopping_point(self) -> np.ndarray:
        """Where the vehicle comes to rest braking at the planned deceleration, in the
        frame it flies in (inside the fence, above the floor while flying)."""
        planned = PLANNED_DECEL_FRACTION * self.flight.max_accel_m_s2
        speed = float(np.linalg.norm(self._v))
        point = self._navigated() + self._v * speed / (2 * planned)
        lo = self.fence.lower(self._floor_active())
        hi = self.fence.upper()
        return np.clip(point, lo + TARGET_STANDOFF_M, hi - TARGET_STANDOFF_M)

    def _note_clamp(self, what: str) -> None:
        self.clamped += 1
        if self._time - self._last_clamp_log >= CLAMP_LOG_INTERVAL_S:
            self._last_clamp_log = self._time
            log.warning("%s: %s (%d clamped so far)", self.drone_id, what, self.clamped)
