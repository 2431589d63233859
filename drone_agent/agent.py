"""`ommatidia drone`: one drone as its own process: it flies through MAVLink and, on the
mesh, tracks with its own camera like any camera agent.

Flight (any MAVLink autopilot: the simulator bridge, ArduPilot or PX4 SITL, a real one):
wait for the heartbeat and a healthy vehicle (pre-arm checks, position estimate, 3-D GPS
fix), arm and take off to the flight height (the drone's start height in the site file),
enter the mode that follows streamed setpoints (GUIDED, or OFFBOARD after streaming
first), then every tau_l = 0.05 s read the telemetry, solve the MPC of eq. (13) towards
the current viewpoint (:class:`drone_agent.pilot.Pilot`) and stream the setpoint.  On
exit it lands (or holds, by flag).

Viewpoints: the drone classifies the people it tracks and shares its evidence
with the other drones (:class:`drone_agent.sharing.SharedBeliefs`), and after every frame
(tau_h at the sites' 4 Hz) chooses its next viewpoint on board with ``policy`` (the
centre-hover rule, the greedy baseline or the learned network) from its own tracker's
estimates, the shared beliefs and the drones' poses; or, with ``viewpoints="mesh"``, it
flies whatever a planner publishes for it.

Failsafes: no fresh viewpoint for ``VIEWPOINT_TIMEOUT_S`` -> the autopilot holds (its own
hold mode, no setpoints) until one comes; heartbeat lost for 2 s -> stop streaming (the
autopilot's own failsafe flies) while the link reconnects by itself, and resume from
wherever the drone is; a setpoint outside the geofence is never sent (clamped inside).

Frames: the autopilot's LOCAL_NED origin is the drone's home, its start x, y on the
ground (what a vehicle switched on at its start position reports); everything else
here is in the site frame (:mod:`sim_bridge.vehicle` has the conversions).

Pose: all the drone knows of where it is is its autopilot's telemetry, an estimate
(lagged and noisy; in the simulator the site's ``[flight.estimate]``).  The MPC flies on
it, the drone publishes it for the graph, and its tracker places what its camera sees
with the camera there (eq. 2's R_j(k), T_j(k): the latest LOCAL_POSITION_NED and
ATTITUDE yaw when the frame is observed, with the mount of the site's drone spec),
never with the pose in the simulator's sensor frame.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from protocol import PoseMessage, ProtocolError, decode_viewpoint, encode_pose, keys
from services.mesh import LinkFaults, MeshSettings, Stop, open_session, say
from sim_bridge.site import Site, SiteError
from sim_bridge.vehicle import (Geofence, ned_to_site, ned_velocity_to_site, ned_yaw_to_site,
                                site_to_ned, site_velocity_to_ned, site_yaw_to_ned)

from .flight import FlightError, FlightLink
from .pilot import Pilot, reached
from .sharing import SharedBeliefs
from .viewpoints import DEFAULT_POLICY, ViewpointChooser, centre_viewpoints, check_policy

#: No viewpoint recommendation for this long: hold (a failsafe: a drone whose chooser has
#: gone silent stops where it is rather than flying on to a stale viewpoint).
VIEWPOINT_TIMEOUT_S = 1.0
#: armed and this high above home: already flying (an agent restarted in flight)
AIRBORNE_M = 1.0
#: How long --goto may take before giving up.
GOTO_TIMEOUT_S = 120.0


class DroneError(RuntimeError):
    """The drone cannot do what it was asked (the message says what and why)."""


def parse_viewpoint(text: str) -> np.ndarray:
    """``X,Y,Z,YAW`` (metres in the site frame, Z above ground, YAW in degrees)."""
    parts = text.split(",")
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        values = np.zeros(0)
    if values.shape != (4,) or not np.all(np.isfinite(values)):
        raise ValueError(f"--goto: expected X,Y,Z,YAW as four numbers, got {text!r}")
    return values


class Flight:
    """One drone's flight through a :class:`FlightLink`, in the site frame."""

    def __init__(self, site: Site, drone_id: str, link: FlightLink, pilot: Pilot | None = None):
        specs = {d.id: d for d in site.drones}
        if drone_id not in specs:
            raise SiteError(f"{site.name}: no drone {drone_id!r} "
                            f"(drones: {', '.join(specs) or 'none'})")
        self.site, self.drone_id, self.link = site, drone_id, link
        self.spec = specs[drone_id]
        self.home = (self.spec.start[0], self.spec.start[1])
        self.fence = Geofence.for_site(site.bounds, site.flight)
        self.pilot = pilot or Pilot.for_site(site)
        self.streaming = False  # setpoints are flowing (GUIDED / OFFBOARD)
        self.clamped = 0  # commands moved inside the fence before sending (should stay 0)
        self.solve_s: list[float] = []

    # -- telemetry in the site frame --------------------------------------------------------
    def state(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(position, velocity, yaw_deg) from the latest telemetry, None before any."""
        ned, vel, yaw = self.link.position_ned, self.link.velocity_ned, self.link.yaw_rad
        if ned is None or vel is None or yaw is None:
            return None
        return (np.array(ned_to_site(ned, self.home)), np.array(ned_velocity_to_site(vel)),
                ned_yaw_to_site(math.degrees(yaw)))

    def pose(self) -> tuple[np.ndarray, float] | None:
        """(position, yaw_deg) from the latest telemetry, None before any: where the
        drone's camera is, as the drone knows it."""
        state = self.state()
        return None if state is None else (state[0], state[2])

    def wait_state(self, timeout_s: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        """:meth:`state` once telemetry has come (None if none within ``timeout_s``)."""
        give_up = time.monotonic() + timeout_s
        while (state := self.state()) is None and time.monotonic() < give_up:
            time.sleep(0.05)
        return state

    # -- phases -----------------------------------------------------------------------------
    def take_off(self, progress: Callable[[str], None] = say, health_timeout_s: float = 120.0
                 ) -> None:
        """Heartbeat, telemetry rates, health, arm and climb to the flight height, then
        the setpoint-following mode holding where the drone is.  A vehicle already armed
        in the air (this agent restarted in flight: the autopilot has held it since the
        link dropped) is taken over where it is: the autopilots refuse a takeoff then."""
        autopilot = self.link.wait_heartbeat(timeout_s=30.0)
        progress(f"{self.drone_id}: {autopilot.value} autopilot on {self.link.url}")
        # an ArduPilot streams nothing but its heartbeat until asked, health included
        by_stream = self.link.request_message_rates()
        if by_stream:
            progress(f"{self.drone_id}: message intervals refused; asked for "
                     f"{', '.join(by_stream)} by data stream")
        waited = self.link.wait_healthy(health_timeout_s, on_progress=lambda s: progress(
            f"{self.drone_id}: {s}"))
        progress(f"{self.drone_id}: vehicle healthy after {waited:.1f} s")
        state = self.wait_state(timeout_s=5.0)
        if self.link.armed and state is not None and state[0][2] > AIRBORNE_M:
            progress(f"{self.drone_id}: already flying at {state[0][2]:.1f} m; taking over")
            self.resume()
            return
        height = float(self.spec.start[2])
        self.link.takeoff(height)
        self.link.wait_altitude(height, tolerance_m=0.5, timeout_s=60.0)
        # PX4 flies its takeoff in AUTO.TAKEOFF and only then takes other modes.
        give_up = time.monotonic() + 30.0
        while self.link.mode == "AUTO.TAKEOFF" and time.monotonic() < give_up:
            time.sleep(0.1)
        progress(f"{self.drone_id}: at {height:g} m")
        self.resume()

    def resume(self) -> None:
        """Follow setpoints again from wherever the drone is (after take-off, a hold or a
        lost link): the old plan is stale."""
        state = self.state()
        if state is None:
            raise DroneError(f"{self.drone_id}: no position telemetry")
        position, _, yaw = state
        self.pilot.reset()
        self.link.start_offboard(*site_to_ned(tuple(position), self.home),
                                 math.radians(site_yaw_to_ned(yaw)))
        self.streaming = True

    def hold(self) -> None:
        if self.streaming:
            self.link.hold()
            self.streaming = False

    def step(self, viewpoint: np.ndarray | None) -> tuple[np.ndarray, float] | None:
        """One control period: the MPC's setpoint towards ``viewpoint`` streamed, or a
        hold when there is none.  Returns the drone's (position, yaw_deg), None when the
        link is down (nothing is sent then); a refused command or a connection lost
        while sending raises :class:`FlightError`."""
        if not self.link.link_ok:
            self.streaming = False  # the autopilot's failsafe has it; resume on return
            return None
        state = self.state()
        if state is None:
            return None
        position, velocity, yaw = state
        if viewpoint is None:
            self.hold()
            return position, yaw
        if not self.streaming:
            self.resume()
        cmd = self.pilot.command(position, velocity, yaw, viewpoint)
        self.solve_s.append(cmd.result.solve_time_s)
        target, outside = self.fence.clamp_target(np.asarray(cmd.position, float))
        self.clamped += outside
        self.link.send_position_target(
            *site_to_ned(tuple(target), self.home), math.radians(site_yaw_to_ned(cmd.yaw_deg)),
            velocity=site_velocity_to_ned(tuple(cmd.velocity)))
        return position, yaw

    def finish(self, on_exit: str) -> None:
        """Land (default) or hold where it is; the autopilot completes a landing alone."""
        if not self.link.link_ok:
            say(f"{self.drone_id}: link down at exit; the autopilot's failsafe has it")
            return
        if on_exit == "land":
            self.link.land()
            say(f"{self.drone_id}: landing")
        else:
            self.link.hold()
            say(f"{self.drone_id}: holding")


def check_in_fence(fence: Geofence, viewpoint: np.ndarray) -> None:
    """Refuse a viewpoint the drone may not fly to (before taking off for it)."""
    if fence.outside(viewpoint[:3]):
        raise DroneError(f"viewpoint {viewpoint.tolist()} is outside the geofence "
                         f"(x {fence.x_min:g}..{fence.x_max:g}, y {fence.y_min:g}.."
                         f"{fence.y_max:g}, z {fence.min_altitude:g}..{fence.max_altitude:g})")


def goto(flight: Flight, viewpoint: np.ndarray, timeout_s: float = GOTO_TIMEOUT_S,
         stop: Stop | None = None) -> None:
    """Fly to one viewpoint; returns once within 0.5 m and 5 degrees, raises
    :class:`DroneError` with the reason otherwise."""
    check_in_fence(flight.fence, viewpoint)
    period = flight.pilot.config.dt
    give_up = time.monotonic() + timeout_s
    tick = time.monotonic()
    while not (stop is not None and stop):
        try:
            pose = flight.step(viewpoint)
        except FlightError as err:
            if flight.link.link_ok:
                raise
            say(f"{flight.drone_id}: {err}; waiting for the link")
            flight.streaming, pose = False, None
        if pose is not None and reached(pose[0], pose[1], viewpoint):
            return
        if time.monotonic() > give_up:
            where = "unknown" if pose is None else np.round(pose[0], 2).tolist()
            raise DroneError(f"{flight.drone_id}: viewpoint {viewpoint.tolist()} not reached "
                             f"within {timeout_s:g} s (at {where})")
        tick += period
        time.sleep(max(0.0, tick - time.monotonic()))
    raise DroneError(f"{flight.drone_id}: stopped before reaching the viewpoint")


class Viewpoints:
    """The latest viewpoint for one drone and when it came: from the mesh (a planner
    publishing on ``viewpoint/<drone>``), from its own decisions (:meth:`put`) or, with
    ``rule``, the centre-hover rule."""

    def __init__(self, site: Site, drone_id: str, rule: bool):
        self.drone_id = drone_id
        self._fixed = centre_viewpoints(site, [d.id for d in site.drones])[drone_id] \
            if rule else None
        self._latest: tuple[float, np.ndarray] | None = None
        self.dropped = 0

    def put(self, viewpoint: np.ndarray) -> None:
        self._latest = (time.monotonic(), np.asarray(viewpoint, dtype=float))

    def on_sample(self, sample) -> None:
        try:
            msg = decode_viewpoint(sample.payload.to_bytes())
            if msg.drone != self.drone_id:
                raise ProtocolError(f"viewpoint for {msg.drone!r} on {self.drone_id}'s key")
        except ProtocolError as err:
            self.dropped += 1
            say(f"{self.drone_id}: dropped a viewpoint: {err}")
            return
        self.put(np.append(msg.position, msg.yaw_deg))

    def current(self) -> np.ndarray | None:
        """The viewpoint to fly to now, None when the last one is older than
        ``VIEWPOINT_TIMEOUT_S`` (hold)."""
        if self._fixed is not None:
            return self._fixed
        if self._latest is None or time.monotonic() - self._latest[0] > VIEWPOINT_TIMEOUT_S:
            return None
        return self._latest[1]


def run_drone(site: Site, drone_id: str, url: str, settings: MeshSettings | None,
              viewpoint: np.ndarray | None, on_exit: str = "land", viewpoints: str = "own",
              policy: str = DEFAULT_POLICY, weights=None, freeze_at: float | None = None,
              deadline_ms: float = 100.0, health_timeout_s: float = 120.0,
              faults: LinkFaults = LinkFaults(), signing_key: bytes | None = None,
              setup_signing: bool = False) -> int:
    """The whole drone process: ``viewpoint`` given -> `--goto` (no mesh); otherwise fly
    the viewpoints (``viewpoints``: "own", chosen by ``policy``, or "mesh") and track and
    classify on the mesh until the run ends or Ctrl-C.  ``signing_key``: MAVLink 2
    signing both ways; ``setup_signing``: first give it to the vehicle."""
    from camera_agent.agent import CameraAgent

    stop = Stop()
    team = [d.id for d in site.drones]
    chooser = None
    if viewpoint is None and viewpoints == "own" and policy != "hover":
        # a bad name or a missing file is an error on the ground; the network (torch
        # takes seconds to import) loads while the drone takes off
        check_policy(policy, weights)
        loading = ThreadPoolExecutor(1, thread_name_prefix=f"{drone_id} policy")
        chooser = loading.submit(ViewpointChooser, site, drone_id, team, policy, weights)
        loading.shutdown(wait=False)
    if viewpoint is not None:
        check_in_fence(Geofence.for_site(site.bounds, site.flight), viewpoint)
    link = FlightLink(url, on_link_change=lambda ok: say(
        f"{drone_id}: MAVLink link {'back' if ok else 'lost: not streaming'}"),
        signing_key=None if setup_signing else signing_key)
    flight = Flight(site, drone_id, link)
    try:
        if setup_signing:
            link.wait_heartbeat(timeout_s=30.0)
            link.setup_signing_on_vehicle(signing_key)
            say(f"{drone_id}: gave the vehicle its MAVLink signing key (SETUP_SIGNING)")
        flight.take_off(health_timeout_s=health_timeout_s)
        if viewpoint is not None:
            goto(flight, viewpoint, stop=stop)
            say(f"{drone_id}: reached {viewpoint.tolist()}")
            return 0
        if chooser is not None:
            chooser = chooser.result()  # a file that is not a policy raises PolicyError
        views = Viewpoints(site, drone_id, rule=viewpoints == "own" and policy == "hover")
        shared = SharedBeliefs(drone_id, site.classifier_params().classes,
                               [d for d in team if d != drone_id], freeze_at)
        tracking = CameraAgent(site, drone_id, settings, deadline_ms, shared=shared,
                               faults=faults, own_pose=flight.pose)
        if chooser is not None:
            tracking.on_estimates = lambda est: views.put(
                chooser.decide(tracking.drone_poses(), est, shared))
        session = open_session(settings)
        try:
            flying = threading.Thread(target=_fly, name=f"{drone_id} flight",
                                      args=(flight, views, tracking, session, stop), daemon=True)
            declared = [] if viewpoints == "own" else [session.declare_subscriber(
                keys.viewpoint(site.name, drone_id), views.on_sample)]
            flying.start()
            try:
                tracking.serve(session, stop)
            finally:
                stop.event.set()
                flying.join(5.0)
                for entity in declared:
                    entity.undeclare()
        finally:
            session.close()
        return 0
    except FlightError as err:
        raise DroneError(f"{drone_id}: {err}") from None
    finally:
        try:
            flight.finish(on_exit)
        except FlightError as err:
            say(f"{drone_id}: could not {on_exit} on exit: {err}")
        if flight.solve_s:
            ms = 1e3 * np.asarray(flight.solve_s)
            say(f"{drone_id}: MPC solve median {np.median(ms):.2f} ms, p95 "
                f"{np.percentile(ms, 95):.2f} ms over {len(ms)} steps")
        link.close()


def _fly(flight: Flight, views: Viewpoints, tracking, session, stop: Stop) -> None:
    """The 20 Hz loop of a drone on the mesh: setpoints, and its pose for everyone's
    communication graph (and its own)."""
    pub = session.declare_publisher(keys.pose(flight.site.name, flight.drone_id))
    period = flight.pilot.config.dt
    tick = time.monotonic()
    try:
        while not stop:
            try:
                pose = flight.step(views.current())
            except FlightError as err:  # a refusal or a dropped link is not the end
                say(f"{flight.drone_id}: {err}")
                flight.streaming, pose = False, None  # resume, mode and all, next time
            if pose is not None:
                position, yaw = pose
                tracking.set_pose(flight.drone_id, position, yaw)
                pub.put(encode_pose(PoseMessage(sender=flight.drone_id, time=time.time(),
                                                position=position, yaw_deg=yaw)))
            tick += period
            time.sleep(max(0.0, tick - time.monotonic()))
    finally:
        pub.undeclare()
