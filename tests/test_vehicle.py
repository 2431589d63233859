"""The simulated quadrotor: frame conversions, flight limits, geofence and modes."""

import math

import numpy as np
import pytest

from sim_bridge.site import EstimateModel, FlightModel, GeoOrigin, load_site
from sim_bridge.vehicle import (EARTH_RADIUS_M, TARGET_STANDOFF_M, Geofence, Mode, Setpoint,
                                Vehicle, VehicleError, geodetic_to_site, ned_to_site,
                                ned_velocity_to_site, ned_yaw_to_site, site_to_geodetic,
                                site_to_ned, site_velocity_to_ned, site_yaw_to_ned, wrap_deg)

FENCE = Geofence(x_min=-5.0, x_max=55.0, y_min=-5.0, y_max=25.0, min_altitude=2.0,
                 max_altitude=30.0)
HOME = (10.0, 10.0)
DT = 0.01
# The flight's own tests fly on the exact state; the estimate's tests say theirs.
EXACT = EstimateModel(lag_s=0, position_bias_m=0, position_noise_m=0, yaw_bias_deg=0,
                      attitude_noise_deg=0)


def make_vehicle(seed: int = 0, drone_id: str = "d1", **flight) -> Vehicle:
    return Vehicle(drone_id, HOME, 0.0, FENCE, FlightModel(**{"estimate": EXACT, **flight}),
                   seed)


def airborne(altitude: float = 5.0, **flight) -> Vehicle:
    """A vehicle hovering at ``altitude`` above home in GUIDED."""
    v = make_vehicle(**flight)
    v.arm()
    v.takeoff(altitude, then=Mode.GUIDED)
    for _ in range(1000):
        v.step(DT)
        if v.mode is Mode.GUIDED:
            return v
    raise AssertionError("takeoff did not complete")


def fly(v: Vehicle, seconds: float, setpoint: Setpoint | None = None,
        every: float = 0.05) -> list[dict]:
    """Step ``v`` for ``seconds``, streaming ``setpoint`` every ``every`` s; one sample a
    step."""
    samples, since = [], every
    for _ in range(round(seconds / DT)):
        if setpoint is not None and since >= every - 1e-9:
            v.set_setpoint(setpoint)
            since = 0.0
        was_landed = v.landed
        v.step(DT)
        since += DT
        samples.append({"p": v.position, "v": v.velocity, "a": v.acceleration,
                        "rate": v.yaw_rate_deg_s, "contact": was_landed != v.landed})
    return samples


def inside(fence: Geofence, p: np.ndarray, floor: bool = True) -> bool:
    return bool(np.all(p >= fence.lower(floor) - 1e-9) and np.all(p <= fence.upper() + 1e-9))


# -- conversions ------------------------------------------------------------------------
def test_ned_conversions_known_values():
    home = (5.0, 13.5)
    assert site_to_ned((8.0, 17.5, 4.0), home) == (4.0, 3.0, -4.0)
    assert ned_to_site((4.0, 3.0, -4.0), home) == (8.0, 17.5, 4.0)
    assert site_velocity_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert ned_velocity_to_site((2.0, 1.0, -3.0)) == (1.0, 2.0, 3.0)
    # site yaw 0 faces east (NED 90); 90 faces north (NED 0); 180 west; -90 south
    for site_yaw, ned_yaw in [(0, 90), (90, 0), (180, -90), (-90, 180), (45, 45), (135, -45)]:
        assert site_yaw_to_ned(site_yaw) == pytest.approx(ned_yaw)
        assert ned_yaw_to_site(ned_yaw) == pytest.approx(wrap_deg(site_yaw))


def test_wrap_deg_range():
    assert wrap_deg(-180.0) == 180.0 and wrap_deg(180.0) == 180.0
    assert wrap_deg(540.0) == 180.0 and wrap_deg(-190.0) == 170.0 and wrap_deg(721.0) == 1.0
    for a in np.linspace(-1000, 1000, 97):
        w = wrap_deg(a)
        assert -180.0 < w <= 180.0 and math.isclose(math.cos(math.radians(w)),
                                                     math.cos(math.radians(a)), abs_tol=1e-9)


def test_conversions_round_trip():
    rng = np.random.default_rng(3)
    origin = GeoOrigin(lat_deg=-33.9, lon_deg=151.2, alt_m=12.0)
    for _ in range(200):
        p = tuple(rng.uniform(-500, 500, 3))
        home = tuple(rng.uniform(-100, 100, 2))
        assert np.allclose(ned_to_site(site_to_ned(p, home), home), p)
        assert np.allclose(ned_velocity_to_site(site_velocity_to_ned(p)), p)
        yaw = rng.uniform(-180, 180)
        assert ned_yaw_to_site(site_yaw_to_ned(yaw)) == pytest.approx(yaw)
        assert np.allclose(geodetic_to_site(*site_to_geodetic(p, origin), origin), p, atol=1e-6)


def test_geodetic_flat_earth_scale():
    origin = GeoOrigin()
    assert site_to_geodetic((0.0, 0.0, 0.0), origin) == (origin.lat_deg, origin.lon_deg,
                                                          origin.alt_m)
    lat, lon, alt = site_to_geodetic((0.0, 1000.0, 7.0), origin)
    assert lat - origin.lat_deg == pytest.approx(math.degrees(1000.0 / EARTH_RADIUS_M))
    assert lon == origin.lon_deg and alt == origin.alt_m + 7.0
    _, lon, _ = site_to_geodetic((1000.0, 0.0, 0.0), origin)  # east: degrees shrink with cos(lat)
    assert (lon - origin.lon_deg) == pytest.approx(
        math.degrees(1000.0 / EARTH_RADIUS_M) / math.cos(math.radians(origin.lat_deg)))


# -- limits -----------------------------------------------------------------------------
def test_speed_acceleration_and_yaw_rate_limits_hold_under_aggressive_commands():
    v = airborne()
    rng = np.random.default_rng(0)
    samples = []
    for k in range(30):
        if k % 3 == 0:
            sp = Setpoint(velocity=tuple(rng.uniform(-20, 20, 3)),
                          yaw_rate_deg_s=float(rng.uniform(-500, 500)))
        else:
            sp = Setpoint(position=tuple(rng.uniform([-20, -20, 0], [70, 40, 40])),
                          yaw_deg=float(rng.choice([-179.0, 0.0, 179.0, 90.0])))
        samples += fly(v, 1.5, sp)
    flying = [s for s in samples if not s["contact"]]
    assert max(np.linalg.norm(s["v"]) for s in samples) <= 5.0 + 1e-9
    assert max(np.linalg.norm(s["a"]) for s in flying) <= 4.0 + 1e-6
    assert max(abs(s["rate"]) for s in samples) <= 90.0 + 1e-9
    assert max(np.linalg.norm(s["v"]) for s in samples) > 4.9  # the limits were reached
    assert max(abs(s["rate"]) for s in samples) == pytest.approx(90.0)
    assert v.breaches == 0 and all(inside(FENCE, s["p"]) for s in samples[200:])


def test_limits_follow_the_flight_model():
    v = airborne(max_speed_m_s=2.0, max_accel_m_s2=1.0, max_yaw_rate_deg_s=30.0)
    samples = fly(v, 6.0, Setpoint(velocity=(5.0, 0.0, 0.0), yaw_rate_deg_s=200.0))
    assert max(np.linalg.norm(s["v"]) for s in samples) == pytest.approx(2.0)
    assert max(np.linalg.norm(s["a"]) for s in samples) <= 1.0 + 1e-6
    assert max(abs(s["rate"]) for s in samples) == pytest.approx(30.0)


def test_position_target_is_reached_without_overshoot():
    v = airborne()
    start = v.position
    target = start + np.array([12.0, -6.0, 4.0])
    samples = fly(v, 10.0, Setpoint(position=tuple(target), yaw_deg=90.0))
    assert np.linalg.norm(v.position - target) < 0.02 and np.linalg.norm(v.velocity) < 0.02
    along = [float(np.dot(s["p"] - start, target - start)) / float(np.dot(target - start,
                                                                          target - start))
             for s in samples]
    assert max(along) <= 1.0 + 1e-3
    assert v.yaw_deg == pytest.approx(90.0, abs=0.1)


def test_velocity_setpoint_is_tracked():
    v = airborne()
    fly(v, 3.0, Setpoint(velocity=(3.0, -1.0, 0.5)))
    assert np.allclose(v.velocity, (3.0, -1.0, 0.5), atol=0.01)


def test_large_steps_are_subdivided():
    a, b = airborne(), airborne()
    for v in (a, b):
        v.set_setpoint(Setpoint(position=(20.0, 15.0, 8.0)))
    a.step(1.0)
    for _ in range(100):
        b.step(0.01)
    assert a.time == pytest.approx(b.time)
    assert np.allclose(a.position, b.position, atol=1e-9)
    assert np.allclose(a.velocity, b.velocity, atol=1e-9)


# -- geofence and minimum altitude ------------------------------------------------------
@pytest.mark.parametrize("velocity", [(5, 0, 0), (-5, 0, 0), (0, 5, 0), (0, -5, 0), (0, 0, 5),
                                      (0, 0, -5), (4, 3, 0), (-3, -3, -3)])
def test_full_speed_into_the_fence_stops_inside(velocity):
    v = airborne()
    samples = fly(v, 25.0, Setpoint(velocity=velocity))
    assert v.breaches == 0
    assert all(inside(FENCE, s["p"]) for s in samples)
    assert np.linalg.norm(v.velocity) < 0.05  # pinned against the wall, not sliding out
    assert v.clamped > 0  # the setpoints that drove at the wall were counted


def test_target_outside_the_fence_is_clamped_and_flown_to():
    v = airborne()
    assert v.set_setpoint(Setpoint(position=(500.0, -100.0, 100.0))) is True
    fly(v, 25.0, Setpoint(position=(500.0, -100.0, 100.0)))
    corner = np.array([FENCE.x_max, FENCE.y_min, FENCE.max_altitude]) \
        + np.array([-1, 1, -1]) * TARGET_STANDOFF_M
    assert np.allclose(v.position, corner, atol=0.02)
    assert np.allclose(v.target().position, corner)
    assert v.breaches == 0 and v.clamped > 1


def test_minimum_altitude_is_kept_while_flying():
    v = airborne()
    assert v.set_setpoint(Setpoint(position=(10.0, 10.0, 0.5))) is True
    fly(v, 8.0, Setpoint(position=(10.0, 10.0, 0.5)))
    assert v.position[2] == pytest.approx(FENCE.min_altitude + TARGET_STANDOFF_M, abs=0.02)
    samples = fly(v, 5.0, Setpoint(velocity=(0.0, 0.0, -3.0)))
    assert min(s["p"][2] for s in samples) >= FENCE.min_altitude - 1e-9
    assert v.breaches == 0 and not v.landed


def test_takeoff_altitude_is_clamped_into_the_fence():
    v = make_vehicle()
    v.arm()
    assert v.takeoff(100.0) is True and v.climbing_to == pytest.approx(30.0 - TARGET_STANDOFF_M)
    assert v.clamped == 1


# -- modes ------------------------------------------------------------------------------
def test_takeoff_climbs_then_holds_and_land_disarms_on_touchdown():
    v = make_vehicle(land_speed_m_s=1.5)
    v.arm()
    v.takeoff(4.0)
    assert v.mode is Mode.TAKEOFF
    fly(v, 0.2)
    assert not v.landed
    fly(v, 5.0)
    assert v.mode is Mode.HOLD and v.position[2] == pytest.approx(4.0, abs=0.15)
    fly(v, 2.0)
    assert np.linalg.norm(v.velocity) < 0.01  # holding
    v.land()
    samples = fly(v, 6.0)
    assert max(-s["v"][2] for s in samples) <= 1.5 + 1e-9
    assert v.landed and not v.armed and v.position[2] == 0.0
    assert np.allclose(v.position[:2], HOME, atol=0.05)


def test_setpoints_are_flown_only_in_guided_and_held_when_they_stop():
    v = airborne()
    v.set_mode(Mode.HOLD)
    fly(v, 2.0)
    here = v.position
    fly(v, 1.0, Setpoint(velocity=(2.0, 0.0, 0.0)))
    assert np.allclose(v.position, here, atol=0.01)  # remembered, not flown
    v.set_setpoint(Setpoint(velocity=(2.0, 0.0, 0.0)))
    v.set_mode(Mode.GUIDED)  # the fresh setpoint is flown at once
    fly(v, 2.0, Setpoint(velocity=(2.0, 0.0, 0.0)))
    assert v.velocity[0] == pytest.approx(2.0, abs=0.05)
    fly(v, 1.05)  # setpoints stopped: after setpoint_timeout_s the vehicle brakes and holds
    assert v.mode is Mode.GUIDED and v.target() is None
    fly(v, 3.0)
    stopped = v.position
    fly(v, 1.0)
    assert np.linalg.norm(v.velocity) < 0.01 and np.allclose(v.position, stopped, atol=0.01)


def test_px4_leaves_guided_for_hold_when_setpoints_stop():
    v = airborne()
    v.exit_guided_on_setpoint_loss = True
    fly(v, 1.0, Setpoint(velocity=(1.0, 0.0, 0.0)))
    assert v.mode is Mode.GUIDED
    fly(v, 0.9)
    assert v.mode is Mode.GUIDED
    fly(v, 0.2)
    assert v.mode is Mode.HOLD


def test_stale_setpoint_is_not_flown_on_entering_guided():
    v = airborne()
    v.set_mode(Mode.HOLD)
    v.set_setpoint(Setpoint(velocity=(2.0, 0.0, 0.0)))
    fly(v, 1.5)
    v.set_mode(Mode.GUIDED)
    assert v.target() is None


def test_armed_vehicle_that_does_not_take_off_disarms_itself():
    v = make_vehicle(auto_disarm_s=2.0)
    v.arm()
    fly(v, 1.9)
    assert v.armed
    fly(v, 0.2)
    assert not v.armed and v.landed
    never = make_vehicle(auto_disarm_s=0.0)
    never.arm()
    fly(never, 20.0)
    assert never.armed


def test_attitude_tilts_into_the_acceleration():
    v = airborne()
    fly(v, 3.0, Setpoint(position=tuple(v.position), yaw_deg=90.0))  # face north
    fly(v, 0.3, Setpoint(velocity=(0.0, 5.0, 0.0), yaw_deg=90.0))  # speed up northward
    roll, pitch = v.attitude()
    assert pitch < -math.radians(10) and abs(roll) < math.radians(1)  # nose down, level
    fly(v, 0.5, Setpoint(velocity=(5.0, 5.0, 0.0), yaw_deg=90.0))  # and toward the east
    roll, _ = v.attitude()
    assert roll > math.radians(5)  # right wing down


def test_invalid_commands_raise_clear_errors():
    v = make_vehicle()
    with pytest.raises(VehicleError, match="disarmed"):
        v.takeoff(5.0)
    with pytest.raises(VehicleError, match="takeoff"):
        v.set_mode(Mode.TAKEOFF)
    v = airborne()
    with pytest.raises(VehicleError, match="in the air"):
        v.disarm()
    with pytest.raises(VehicleError, match="on the ground"):
        v.set_mode(Mode.STANDBY)
    with pytest.raises(ValueError, match="position or a velocity"):
        Setpoint(yaw_deg=10.0)
    with pytest.raises(ValueError, match="finite"):
        Setpoint(position=(math.nan, 0.0, 5.0))
    with pytest.raises(ValueError, match="not both"):
        Setpoint(velocity=(1.0, 0.0, 0.0), yaw_deg=0.0, yaw_rate_deg_s=5.0)
    with pytest.raises(ValueError, match="dt"):
        v.step(-0.1)
    with pytest.raises(ValueError, match="outside the geofence"):
        Vehicle("d1", (100.0, 0.0), 0.0, FENCE)
    with pytest.raises(KeyError, match="no drone 'drone9'"):
        Vehicle.from_site(load_site("street"), "drone9")


def test_vehicle_from_site_starts_landed_at_its_home():
    site = load_site("street")
    v = Vehicle.from_site(site, "drone2")
    state = v.state()
    assert state.position == (92.0, 13.5, 0.0) and state.yaw_deg == 180.0
    assert state.landed and not state.armed and state.mode is Mode.STANDBY
    assert v.fence == Geofence(-5.0, 102.0, -5.0, 32.0, 2.0, 40.0)


# -- state estimate ---------------------------------------------------------------------
def estimate_errors(v: Vehicle, seconds: float, every: float = 0.5) -> np.ndarray:
    """Rows (x, y, z, yaw in degrees) of estimate minus truth, every ``every`` s of a
    vehicle hovering where it is."""
    rows = []
    for _ in range(round(seconds / every)):
        fly(v, every)
        est, truth = v.estimate(), v.state()
        rows.append([*np.subtract(est.position, truth.position),
                     wrap_deg(est.yaw_deg - truth.yaw_deg)])
    return np.asarray(rows)


def test_the_estimate_errs_by_the_configured_bias():
    # bias only, correlated over 2 s: 400 s give about 100 independent draws per axis
    v = airborne(estimate=EstimateModel(lag_s=0, position_bias_m=0.3, position_noise_m=0,
                                        yaw_bias_deg=1.5, attitude_noise_deg=0,
                                        bias_time_s=2.0))
    errors = estimate_errors(v, 400.0)
    assert np.std(errors[:, :3], axis=0) == pytest.approx([0.3] * 3, rel=0.3)
    assert np.std(errors[:, 3]) == pytest.approx(1.5, rel=0.3)
    # slowly varying: half a second apart the errors are nearly the same (e^-0.25 = 0.78)
    x = errors[:, 0]
    assert np.corrcoef(x[:-1], x[1:])[0, 1] > 0.6


def test_the_estimate_errs_by_the_configured_white_noise():
    v = airborne(estimate=EstimateModel(lag_s=0, position_bias_m=0, position_noise_m=0.1,
                                        yaw_bias_deg=0, attitude_noise_deg=0.5))
    errors = estimate_errors(v, 100.0, every=0.2)
    assert np.std(errors[:, :3], axis=0) == pytest.approx([0.1] * 3, rel=0.25)
    assert np.std(errors[:, 3]) == pytest.approx(0.5, rel=0.25)
    x = errors[:, 0]
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 0.3  # white: no memory


def test_the_estimate_is_the_state_of_lag_s_ago():
    lag = 0.08
    v = airborne(estimate=EstimateModel(lag_s=lag, position_bias_m=0, position_noise_m=0,
                                        yaw_bias_deg=0, attitude_noise_deg=0))
    fly(v, 3.0, Setpoint(velocity=(2.0, 0.0, 0.0), yaw_rate_deg_s=20.0))  # steady: 2 m/s, 20 deg/s
    est, truth = v.estimate(), v.state()
    assert est.time == pytest.approx(truth.time)
    assert np.subtract(truth.position, est.position) == pytest.approx([2.0 * lag, 0, 0],
                                                                      abs=1e-3)
    assert wrap_deg(truth.yaw_deg - est.yaw_deg) == pytest.approx(20.0 * lag, abs=1e-3)
    assert est.velocity == pytest.approx(truth.velocity, abs=1e-3)


def test_the_estimate_reproduces_from_the_seed_and_drone():
    noisy = {"estimate": EstimateModel()}

    def track(seed, drone_id="d1"):
        v = make_vehicle(seed, drone_id, **noisy)
        v.arm()
        v.takeoff(5.0, then=Mode.GUIDED)
        fly(v, 5.0)
        return v.estimate()

    assert track(1) == track(1)
    assert track(1) != track(2) and track(1) != track(1, "d2")


def test_an_exact_estimate_reports_the_state():
    v = airborne()
    fly(v, 2.0, Setpoint(velocity=(3.0, -1.0, 0.5), yaw_rate_deg_s=15.0))
    est, truth = v.estimate(), v.state()
    assert (est.position, est.velocity, est.yaw_deg) == (truth.position, truth.velocity,
                                                         truth.yaw_deg)
    assert (est.roll_rad, est.pitch_rad) == v.attitude()
    assert est.yaw_rate_deg_s == v.yaw_rate_deg_s


def test_setpoints_are_flown_in_the_estimates_frame():
    # like a real autopilot's position loop on its EKF: the report reaches the target,
    # the true vehicle is off by the estimate's bias
    # (a bias that barely drifts in the test's 15 s: the loop follows a drifting one
    # with its own lag)
    v = airborne(estimate=EstimateModel(lag_s=0.05, position_bias_m=0.5, position_noise_m=0,
                                        yaw_bias_deg=2.0, attitude_noise_deg=0,
                                        bias_time_s=1e4))
    target = (20.0, 12.0, 6.0)
    fly(v, 15.0, Setpoint(position=target, yaw_deg=45.0))
    est, truth = v.estimate(), v.state()
    assert est.position == pytest.approx(target, abs=0.02)
    assert est.yaw_deg == pytest.approx(45.0, abs=0.05)
    off = np.subtract(truth.position, est.position)
    assert np.linalg.norm(off) > 0.05  # the bias: 3 axes of std 0.5 are all this small rarely
