"""The drones of `ommatidia run --drones N`: simulated vehicles flown in-process.

Each drone is the simulator's vehicle (:mod:`sim_bridge.vehicle`, the same one the
MAVLink endpoints of `ommatidia sim` serve) flown by the drone agent's pilot (the MPC of
eq. 13, :mod:`drone_agent.pilot`) at 1/tau_l, without sockets in between: the same
dynamics and controller as on the mesh, at the speed of one process.  It takes off to
its flight height (its start height), then heads for its viewpoint.

Like the drone agent on the mesh, each drone knows of its flight only its autopilot's
estimate (:meth:`sim_bridge.vehicle.Vehicle.estimate`, what the MAVLink telemetry
reports; the same vehicles and the same seed as `ommatidia sim`'s): its pilot flies on
it, its pose for the graph and the viewpoint policy is it, and its tracker places what
it sees with the camera there (:meth:`InProcessFleet.estimated_cameras`).  The truth
(:meth:`InProcessFleet.cameras`) is the simulator's, to render from, and the
evaluator's.
"""

from __future__ import annotations

import math

import numpy as np

from camera_agent.geometry import PinholeCamera
from drone_agent.pilot import Pilot
from drone_agent.viewpoints import centre_viewpoints
from sim_bridge.site import Site
from sim_bridge.vehicle import Mode, Setpoint, Vehicle


class InProcessFleet:
    """Flying drones, their pilots and their viewpoints (the centre-hover rule until a
    viewpoint policy sets others in ``viewpoints``)."""

    def __init__(self, site: Site, drone_ids: list[str], seed: int = 0):
        self.site = site
        self.specs = {d.id: d for d in site.drones if d.id in drone_ids}
        self.vehicles = {d: Vehicle.from_site(site, d, seed) for d in drone_ids}
        self.pilots = {d: Pilot.for_site(site) for d in drone_ids}
        self.viewpoints = centre_viewpoints(site, drone_ids)
        self.dt = self.pilots[drone_ids[0]].config.dt if drone_ids else 0.05
        self.solve_s: list[float] = []  # every MPC solve, for the timing summary
        self.fallbacks = 0
        self.estimate_errors: list[list[float]] = []  # per fly(), each drone's, metres
        for d, vehicle in self.vehicles.items():
            vehicle.arm()
            vehicle.takeoff(self.specs[d].start[2], then=Mode.GUIDED)

    def fly(self, seconds: float) -> None:
        """Advance every drone by ``seconds``: the pilot's setpoint every tau_l while
        the drone is guided (during the takeoff the autopilot climbs by itself)."""
        for _ in range(max(1, round(seconds / self.dt))):
            for d, vehicle in self.vehicles.items():
                if vehicle.mode is Mode.GUIDED:
                    est = vehicle.estimate()
                    cmd = self.pilots[d].command(est.position, est.velocity, est.yaw_deg,
                                                 self.viewpoints[d])
                    self.solve_s.append(cmd.result.solve_time_s)
                    self.fallbacks += cmd.result.fallback
                    vehicle.set_setpoint(Setpoint(tuple(map(float, cmd.position)),
                                                  tuple(map(float, cmd.velocity)),
                                                  yaw_deg=cmd.yaw_deg))
                vehicle.step(self.dt)
        self.estimate_errors.append([math.dist(v.estimate().position, v.state().position)
                                     for v in self.vehicles.values()])

    def poses(self) -> dict[str, np.ndarray]:
        """Each drone's estimated (x, y, yaw in radians): what a viewpoint policy reads."""
        return {d: np.array([e.position[0], e.position[1], np.radians(e.yaw_deg)])
                for d, e in self._estimates().items()}

    def positions(self) -> dict[str, np.ndarray]:
        """Each drone's estimated position: what it publishes for the graph."""
        return {d: np.asarray(e.position, float) for d, e in self._estimates().items()}

    def cameras(self) -> dict[str, PinholeCamera]:
        """Each drone's camera where the drone truly is now (the simulator's and the
        evaluator's)."""
        return {d: self.specs[d].model(np.asarray(v.position, float), v.yaw_deg)
                for d, v in self.vehicles.items()}

    def estimated_cameras(self) -> dict[str, PinholeCamera]:
        """Each drone's camera where its telemetry says the drone is now: the pose its
        tracker places detections with (eq. 2's R_j(k), T_j(k))."""
        return {d: self.specs[d].model(np.asarray(e.position, float), e.yaw_deg)
                for d, e in self._estimates().items()}

    def _estimates(self):
        return {d: v.estimate() for d, v in self.vehicles.items()}

    def summary(self) -> dict:
        """MPC solve times (ms), the vehicles' geofence counters, each drone's distance
        from its viewpoint at the end by its own estimate (what its loop closes on; the
        truth is off by the estimate's error) and the mean distance of its estimate
        from the truth over the run."""
        ms = 1e3 * np.asarray(self.solve_s) if self.solve_s else np.zeros(1)
        errors = np.mean(self.estimate_errors, axis=0) if self.estimate_errors \
            else np.zeros(len(self.vehicles))
        return {"mpc_solves": len(self.solve_s), "mpc_median_ms": float(np.median(ms)),
                "mpc_p95_ms": float(np.percentile(ms, 95)), "mpc_fallbacks": self.fallbacks,
                "geofence_breaches": sum(v.breaches for v in self.vehicles.values()),
                "distance_to_viewpoint_m": {
                    d: float(np.linalg.norm(np.asarray(e.position) - self.viewpoints[d][:3]))
                    for d, e in self._estimates().items()},
                "estimate_error_m": {d: float(e) for d, e in zip(self.vehicles, errors)}}
