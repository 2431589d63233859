"""The site's [flight] table: defaults, overrides, and errors naming file, key and reason."""

from pathlib import Path

import pytest

from sim_bridge.site import EstimateModel, FlightModel, GeoOrigin, SiteError, builtin_sites, load_site
from shared_data import builtin_site
from site_files import assert_site_error, street_variant


def write(tmp_path: Path, text: str) -> Path:
    return street_variant(tmp_path, text, "flight.toml")


def test_builtin_sites_fly_with_the_defaults():
    for name in builtin_sites() + ["street", "font", "plaza"]:
        assert builtin_site(name).flight == FlightModel()
    flight = FlightModel()
    assert (flight.autopilot, flight.physics_hz, flight.max_speed_m_s, flight.max_accel_m_s2,
            flight.max_yaw_rate_deg_s) == ("ardupilot", 100.0, 5.0, 4.0, 90.0)
    assert flight.origin == GeoOrigin(lat_deg=41.6488, lon_deg=-0.8891, alt_m=200.0)


def test_flight_table_overrides_and_keeps_other_defaults(tmp_path):
    site = load_site(write(tmp_path, """
[flight]
autopilot = "px4"
max_speed_m_s = 3.0
health_delay_s = 40.0
[flight.origin]
lat_deg = 47.3977
lon_deg = 8.5456
"""))
    assert site.flight.autopilot == "px4" and site.flight.max_speed_m_s == 3.0
    assert site.flight.health_delay_s == 40.0 and site.flight.max_accel_m_s2 == 4.0
    assert site.flight.origin == GeoOrigin(lat_deg=47.3977, lon_deg=8.5456, alt_m=200.0)


def test_the_estimate_table_overrides_and_keeps_other_defaults(tmp_path):
    site = load_site(write(tmp_path, "[flight.estimate]\nlag_s = 0.1\nyaw_bias_deg = 0\n"))
    assert (site.flight.estimate.lag_s, site.flight.estimate.yaw_bias_deg) == (0.1, 0.0)
    assert site.flight.estimate.position_bias_m == EstimateModel().position_bias_m == 0.3
    assert site.flight.max_speed_m_s == 5.0


def test_a_wider_fence_admits_a_drone_further_out(tmp_path):
    drone = '[[drones]]\nid = "d9"\nstart = [-20.0, 5.0, 10.0]\n'
    with pytest.raises(SiteError):
        load_site(write(tmp_path, drone))
    site = load_site(write(tmp_path, drone + "[flight]\nfence_margin_m = 25.0\n"))
    assert site.flight.fence_margin_m == 25.0


@pytest.mark.parametrize("body, key, reason", [
    ("[flight]\nmax_sped_m_s = 3\n", "flight.max_sped_m_s",
     "not a key here; did you mean `max_speed_m_s`?"),
    ("[flight]\nphysics_hz = 50\n", "flight.physics_hz", "greater than or equal to 100"),
    ("[flight]\nmax_speed_m_s = 0\n", "flight.max_speed_m_s", "greater than 0"),
    ('[flight]\nautopilot = "inav"\n', "flight.autopilot", "'ardupilot' or 'px4'"),
    ("[flight]\nmin_altitude_m = 50\n", "flight", "need min_altitude_m < max_altitude_m"),
    ("[flight]\ntakeoff_altitude_m = 1\n", "flight", "need min_altitude_m <= takeoff_altitude_m"),
    ("[flight.origin]\nlat_deg = 100\n", "flight.origin.lat_deg", "less than or equal to 90"),
    ("[flight.estimate]\nlag_s = -0.1\n", "flight.estimate.lag_s", "greater than or equal to 0"),
    ("[flight.estimate]\nposition_bias_m = -1\n", "flight.estimate.position_bias_m",
     "greater than or equal to 0"),
    ("[flight.estimate]\nyaw_bias_deg = -1\n", "flight.estimate.yaw_bias_deg",
     "greater than or equal to 0"),
    ("[flight.estimate]\nbias_time_s = 0\n", "flight.estimate.bias_time_s", "greater than 0"),
    ("[flight.estimate]\nlag = 0.1\n", "flight.estimate.lag",
     "not a key here; did you mean `lag_s`?"),
    ('[[drones]]\nid = "d9"\nstart = [-20.0, 5.0, 10.0]\n', "flight",
     "drone 0 ('d9') start [-20.0, 5.0, 10.0] is outside the geofence"),
])
def test_flight_errors_name_file_key_and_reason(tmp_path, body, key, reason):
    assert_site_error(street_variant(tmp_path, body, "flight.toml"), key, reason)
