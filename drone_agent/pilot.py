"""From a viewpoint to the setpoint streamed at 1/tau_l: the MPC of eq. (13) in the
site's terms.

The same :class:`Pilot` flies the in-process drones of `ommatidia run --drones` (its
setpoints go straight to the simulated vehicle) and the MAVLink drone agent (its
setpoints go to the autopilot as SET_POSITION_TARGET_LOCAL_NED), so both fly alike.
Positions are in the site frame (x, y on the ground, z up), yaws in degrees
counter-clockwise from +x, as everywhere outside the MAVLink link itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from sim_bridge.site import Site
from sim_bridge.vehicle import TARGET_STANDOFF_M, Geofence

from .mpc import POSITION, VELOCITY, YAW, LowLevelMpc, MpcConfig, MpcResult, wrap_angle

#: The MPC plans this far inside the vehicle's geofence, so that its plans are never
#: clamped by the autopilot (whose own standoff is TARGET_STANDOFF_M).
PLAN_STANDOFF_M = 2 * TARGET_STANDOFF_M


def mpc_config_for(site: Site, **overrides) -> MpcConfig:
    """The MPC's limits from the site's flight model and geofence (sec. 5.2.2: the
    controller must respect the drone's dynamics), with any field overridden."""
    fence = Geofence.for_site(site.bounds, site.flight)
    f, m = site.flight, PLAN_STANDOFF_M
    config = MpcConfig(max_speed=f.max_speed_m_s, max_accel=f.max_accel_m_s2,
                       max_yaw_rate=math.radians(f.max_yaw_rate_deg_s),
                       fence_x=(fence.x_min + m, fence.x_max - m),
                       fence_y=(fence.y_min + m, fence.y_max - m),
                       altitude=(fence.min_altitude + m, fence.max_altitude - m))
    return replace(config, **overrides)


@dataclass(frozen=True)
class Command:
    """One setpoint for the autopilot, site frame: where to be one step ahead, how fast
    to be going there, and the heading."""

    position: np.ndarray
    velocity: np.ndarray
    yaw_deg: float
    result: MpcResult


class Pilot:
    """Eq. (13) every ``config.dt``: the drone's measured state and the viewpoint in,
    the next setpoint out.

    The position target is the plan's state at k = 1 (a small step the autopilot's
    position loop follows without a jump).  The velocity feed-forward and the heading
    are the plan's ``lead_s`` ahead: an autopilot follows a velocity command with a lag
    (``[flight] velocity_time_constant_s`` of the site; a few tenths of a second on real
    multirotors), so commanding the plan's k = 1 velocity would achieve only dt / lag of
    the planned acceleration and the drone would brake far too late; commanding the
    velocity one lag ahead achieves the planned one (measured in ``tests/test_drone.py``:
    without the lead the street drones overshoot their viewpoints by tens of metres)."""

    def __init__(self, config: MpcConfig, lead_s: float = 0.0):
        if not (math.isfinite(lead_s) and lead_s >= 0):
            raise ValueError(f"Pilot lead_s must be a finite number >= 0, got {lead_s}")
        self.config = config
        self.lead = min(config.horizon, max(1, round(lead_s / config.dt)))
        self.mpc = LowLevelMpc(config)

    @classmethod
    def for_site(cls, site: Site, **overrides) -> "Pilot":
        return cls(mpc_config_for(site, **overrides), site.flight.velocity_time_constant_s)

    def command(self, position, velocity, yaw_deg: float, viewpoint) -> Command:
        """The setpoint towards ``viewpoint`` (x, y, z, yaw_deg) from the measured
        ``position`` (3,), ``velocity`` (3,) and ``yaw_deg``."""
        state = np.concatenate([np.asarray(position, float), np.asarray(velocity, float),
                                [math.radians(yaw_deg)]])
        goal = np.asarray(viewpoint, float).copy()
        goal[3] = math.radians(goal[3])
        result = self.mpc.solve(state, goal)
        ahead = result.states[self.lead]
        return Command(result.states[1, POSITION].copy(), ahead[VELOCITY].copy(),
                       math.degrees(float(wrap_angle(ahead[YAW]))), result)

    def reset(self) -> None:
        """Forget the plan (after a hold or a reconnect: the old plan is stale)."""
        self.mpc.reset()


def reached(position, yaw_deg: float, viewpoint, tolerance_m: float = 0.5,
            tolerance_deg: float = 5.0) -> bool:
    """Within ``tolerance_m`` of the viewpoint's position and ``tolerance_deg`` of its
    heading (the `--goto` success test)."""
    error = np.linalg.norm(np.asarray(position, float) - np.asarray(viewpoint[:3], float))
    turn = abs((yaw_deg - viewpoint[3] + 180.0) % 360.0 - 180.0)
    return bool(error <= tolerance_m and turn <= tolerance_deg)
