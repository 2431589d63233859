"""`ommatidia sim`: the simulated world as a process on the mesh.

Publishes every camera's sensor frame on that camera's key and the ground truth for the
evaluator.  In frame-synchronous mode (the default) it waits, before each next frame,
until every live camera has reported the current one (or ``step_timeout`` passes), which
makes a run over the mesh reproduce `ommatidia run` exactly.  "Live" is the agent's
liveliness token: a dead agent is waited for no longer (it stalls nobody), one
that comes back is waited for again, and while no camera is alive at all (the router is
down: every token vanishes) the sequence holds until the mesh is back.  With
``realtime`` it runs on the clock whatever the agents do (:class:`_OnTheClock`): the
pedestrians at the site's frame rate, each static camera at its own rate and phase,
its frames numbered by its own captures and stamped by its own clock
(:mod:`sim_bridge.clocks`; docs/time.md).

With ``mavlink`` it also plays every drone's autopilot (:class:`sim_bridge.autopilot.Fleet`:
a MAVLink endpoint per drone, flying in real time, its state estimate's errors drawn
from the run's seed) and publishes each drone camera's frame as seen from wherever that
drone truly is when the frame is taken; the pose the frame carries is the one its
autopilot estimates then (no agent is sent the truth, and a drone's agent uses its own
telemetry's anyway).  The pacing then also waits
for every drone whose agent is alive (liveliness), so a drone agent that is still taking
off does not hold the cameras back, and is waited for once it tracks; and frames never
come faster than the site's frame rate, since the vehicles' clock is the wall clock.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from protocol import (ControlMessage, ProtocolError, SensorMessage, TruthMessage,
                      encode_control, encode_sensor, encode_truth, estimates_origin, keys)
from services.mesh import MeshError, MeshSettings, Stop, open_session, say

from .autopilot import Fleet as AutopilotFleet
from .clocks import SAME_INSTANT_S, camera_clocks, capture_schedule
from .site import Site
from .world import World, at_instant

EVALUATOR_ID = "evaluator"
#: Longest wait, once every agent is live, for its sensor subscription to reach the sim.
SUBSCRIBERS_WAIT_S = 10.0
#: Frame-synchronous: an agent that has not reported a frame this long after it was
#: published gets its sensor frame again (and again, until ``step_timeout``).  Zenoh's
#: default delivery may drop a sample (congestion, a route still settling at the start);
#: an agent that never saw frame k would leave its neighbours to fuse k without it and
#: the run would no longer reproduce `ommatidia run`.  Agents ignore a frame they have
#: already observed, so a resend to one that is merely slow costs only the bytes.  Well
#: under `ommatidia up`'s 3 s neighbour deadline, so a resent frame's tracks still count.
#: Only agents that reported the frame before (or any at frame 0) are resent:
#: one that has just (re)joined would fuse the resent frame alone, its neighbours long
#: done with it, and mint new ids for the people it should take back from them; it
#: starts with the next frame instead, in step with them.
SENSOR_RESEND_S = 1.0


def sensor_message(frame, camera=None, stamp: float | None = None) -> SensorMessage:
    """A :class:`SensorFrame` as the wire message (float64 kept: agents must see what the
    in-process pipeline sees), with the pose of ``camera`` when given (a drone's: where
    its autopilot estimates it is) instead of the one the frame was rendered from, and
    stamped ``stamp`` when given (the camera's own clock) instead of the frame's time."""
    cam = frame.camera if camera is None else camera
    return SensorMessage(camera_id=frame.camera_id, frame=frame.frame,
                         time=frame.time if stamp is None else stamp,
                         focal=cam.focal, cx=cam.cx, cy=cam.cy, width=cam.width,
                         height=cam.height, rotation=cam.rotation, position=cam.position,
                         boxes=frame.boxes, depth=frame.depth, features=frame.features,
                         class_probs=frame.class_probs, class_observed=frame.class_observed)


def truth_message(truth) -> TruthMessage:
    return TruthMessage(frame=truth.frame, time=truth.time, ids=truth.ids,
                        positions=truth.positions, velocities=truth.velocities,
                        headings=truth.headings, radii=truth.radii, heights=truth.heights,
                        classes=truth.classes)


def wait_for_agents(session, site: str, expected: set[str], timeout: float, stop: Stop) -> set[str]:
    """Poll the liveliness tokens until every expected agent is up; returns the missing."""
    give_up = time.monotonic() + timeout
    while True:
        alive = {keys.last_chunk(r.ok.key_expr)
                 for r in session.liveliness().get(keys.all_agents(site)) if r.ok is not None}
        missing = expected - alive
        if not missing or time.monotonic() > give_up or stop:
            return missing
        time.sleep(0.1)


def wait_for_subscribers(publishers: dict, timeout: float, stop: Stop) -> set[str]:
    """Wait until each agent's sensor publisher has a matching subscriber; returns the
    agents without one.  An agent subscribes before it declares its liveliness token,
    but the token and the subscription reach the simulator separately (the router
    forwards each to whoever declared an interest in it): without this wait a first
    frame published on a token's word can go to no one, and that camera and its
    neighbours then fuse frame 0 without each other (seen under load on 2 cores)."""
    give_up = time.monotonic() + timeout
    while True:
        deaf = {a for a, pub in publishers.items() if not pub.matching_status.matching}
        if not deaf or time.monotonic() > give_up or stop:
            return deaf
        time.sleep(0.01)


@dataclass(frozen=True)
class MavlinkSettings:
    """How the simulator serves the drones' autopilots: ``style`` (the site's
    ``[flight] autopilot`` when None) and ``base_port`` (ArduPilot: drone i on TCP
    base + 10 i, default 5760, 0 = free ports; PX4: drone i sends to UDP base + i,
    default 14540) and ``host``, the address they bind (0.0.0.0 serves other hosts);
    ``signing_keys``: per drone, the MAVLink 2 signing key its autopilot requires."""

    style: str | None = None
    base_port: int | None = None
    host: str = "127.0.0.1"
    signing_keys: dict[str, bytes] | None = None


def run_sim(site: Site, seed: int, frames: int | None, settings: MeshSettings,
            wait_agents_s: float = 60.0, step_timeout_s: float = 5.0, realtime: bool = False,
            stop: Stop | None = None, mavlink: MavlinkSettings | None = None,
            await_agents: tuple[str, ...] = ()) -> int:
    """Serve one sequence.  Before the first frame it waits up to ``wait_agents_s`` for
    every camera agent, the evaluator and ``await_agents`` (e.g. the drone agents: a
    drone's agent goes live once it has taken off, so a sequence that waits for it
    starts with the drones in the air, as `ommatidia run`'s do)."""
    stop = stop or Stop()
    sys.setswitchinterval(0.0005)  # see camera_agent.agent: samples arrive on other threads
    drones = [d.id for d in site.drones] if mavlink is not None else []
    world = World(site, seed, frames, drones)
    name, cams = site.name, list(world.cameras)
    autopilots = None
    if drones:
        try:
            autopilots = AutopilotFleet(site, style=mavlink.style, base_port=mavlink.base_port,
                                        host=mavlink.host, seed=seed,
                                        signing_keys=mavlink.signing_keys).start()
        except OSError as err:
            raise MeshError(f"sim: cannot serve the drones' MAVLink endpoints: {err}") from None
        say("sim: autopilots (" + autopilots.style + ") " + ", ".join(
            f"{d} on {'tcp' if autopilots.style == 'ardupilot' else 'udp'}:{port}"
            for d, port in autopilots.ports.items()))
    try:
        return _serve(site, world, name, cams, settings, wait_agents_s, step_timeout_s,
                      realtime, stop, seed, autopilots, set(await_agents))
    finally:
        if autopilots is not None:
            autopilots.stop()
            _report_flight(autopilots)


def _report_flight(autopilots: AutopilotFleet) -> None:
    """The geofence record of the run: breaches must be 0."""
    for drone, st in autopilots.stats().items():
        say(f"sim: {drone}: geofence breaches {st.breaches}, clamped setpoints {st.clamped}, "
            f"refused setpoints {st.refused_setpoints}, rejected commands "
            f"{st.rejected_commands}")


class _OnTheClock:
    """Real time: the pedestrians' frames at the site's frame rate and every static
    camera's frames at its own capture instants (:mod:`sim_bridge.clocks`: its rate,
    phase, clock offset and drift), each published when its time comes on the wall
    clock, numbered by the camera's own captures and stamped by its clock; a capture
    between two pedestrian frames sees them interpolated
    (:func:`sim_bridge.world.at_instant`), as in the in-process real-time world
    (``services.realtime``).  Drones' frames go with the pedestrians' (their vehicles
    fly in real time anyway)."""

    def __init__(self, world: World, clocks, pubs):
        self.world, self.clocks, self.pubs = world, clocks, pubs
        self.period = 1.0 / world.site.frame_rate_hz
        self.truths: list = []
        self.captures: list[tuple[float, str]] = []
        self.counts = dict.fromkeys(clocks, 0)
        self.wall_start = self.first = 0.0

    def frame(self, pub_truth, rendered: dict, estimated: dict, stop: Stop) -> None:
        """The next pedestrian frame, and the captures up to it, each on time."""
        truth = self.world.advance()
        if not self.truths:
            end = truth.time + (self.world.frames - 1) * self.period
            self.captures = capture_schedule(self.clocks, truth.time, end)
            self.wall_start, self.first = time.monotonic(), truth.time
        self.truths = [*self.truths[-1:], truth]
        self._publish_captures(truth.time - SAME_INSTANT_S, stop)
        self._wait_until(truth.time)
        pub_truth.put(encode_truth(truth_message(truth)))
        self._publish_captures(truth.time + SAME_INSTANT_S, stop)
        for d, cam in rendered.items():
            self.pubs[d].put(encode_sensor(sensor_message(self.world.sense(d, truth, cam),
                                                          estimated.get(d))))

    def _publish_captures(self, until: float, stop: Stop) -> None:
        """Every static camera's captures up to true time ``until``."""
        while self.captures and self.captures[0][0] <= until and not stop:
            tau, cam = self.captures.pop(0)
            self._wait_until(tau)
            seen = at_instant(self.truths[0], self.truths[-1], tau)
            sensed = dataclasses.replace(self.world.sense(cam, seen), frame=self.counts[cam])
            self.counts[cam] += 1
            self.pubs[cam].put(encode_sensor(sensor_message(sensed, None,
                                                            self.clocks[cam].read(tau))))

    def _wait_until(self, true_time: float) -> None:
        time.sleep(max(0.0, self.wall_start + true_time - self.first - time.monotonic()))


def _drone_cameras(site: Site, autopilots: AutopilotFleet | None) -> tuple[dict, dict]:
    """Each drone's camera where its vehicle truly is now (to render from), and where
    its autopilot estimates it is (the pose its frame carries)."""
    if autopilots is None:
        return {}, {}
    specs = {d.id: d for d in site.drones}
    return ({d: specs[d].model(np.asarray(st.position, float), st.yaw_deg)
             for d, st in autopilots.states().items()},
            {d: specs[d].model(np.asarray(est.position, float), est.yaw_deg)
             for d, est in autopilots.estimates().items()})


def _wait_for_the_mesh(changed: threading.Condition, gone: set[str], wanted: set[str],
                       stop: Stop, timeout: float, what: str) -> None:
    """Hold ``what`` while every one of ``wanted`` is gone: with the router down every
    token vanishes, and frames published then would reach nobody; once the router is
    back and the agents have rejoined, the sequence goes on (after ``timeout``,
    regardless)."""
    with changed:
        if not wanted <= gone or stop:
            return
        say(f"sim: {what}: none of {', '.join(sorted(wanted))} alive (router down?); "
            "waiting for the mesh")
        changed.wait_for(lambda: not wanted <= gone or bool(stop), timeout=timeout)


def _await_reports(changed: threading.Condition, unreported, timeout: float, stop: Stop,
                   resendable: set[str] | None, resend) -> set[str]:
    """Wait up to ``timeout`` until ``unreported()`` (called holding ``changed``: the
    agents still owing this frame's report; one that dies meanwhile drops out) is empty;
    every :data:`SENSOR_RESEND_S` without it, ``resend(agents, first)`` sends those of
    them in ``resendable`` (None: all) their frame again.  Returns the agents that never
    reported."""
    give_up = time.monotonic() + timeout
    first = True
    while True:
        with changed:
            left = give_up - time.monotonic()
            if changed.wait_for(lambda: not unreported() or bool(stop),
                                timeout=max(0.0, min(left, SENSOR_RESEND_S))):
                return unreported()
            owing = unreported()
        if left <= SENSOR_RESEND_S:
            return owing
        again = owing if resendable is None else owing & resendable
        if again:
            resend(again, first)
            first = False


def _resend(frame: int, agents: set[str], first: bool, pubs: dict, frames_out: dict) -> None:
    """Frame ``frame``'s sensor messages again to ``agents`` (said the first time)."""
    if first:
        say(f"sim: frame {frame}: no report from {', '.join(sorted(agents))} after "
            f"{SENSOR_RESEND_S:.1f} s; sending the frame again")
    for agent in sorted(agents):
        if agent in frames_out:
            pubs[agent].put(frames_out[agent])


def _serve(site, world, name, cams, settings, wait_agents_s, step_timeout_s, realtime, stop,
           seed, autopilots, awaited: set[str]) -> int:
    session = open_session(settings)
    reported: dict[int, set[str]] = {}
    latencies: list[float] = []  # publish -> last camera's fused report, per frame
    changed = threading.Condition()
    drone_ids = {d.id for d in site.drones}
    # Liveliness: the pacing waits for every camera but those whose token went away
    # (``gone``: a dead agent costs the others nothing; one that comes back is waited for
    # again), and for the drones whose token is there (``alive``: one still taking off
    # holds nobody back).  Cameras are counted out, not in, so that a token the
    # subscriber's history has not delivered yet never drops a live camera from the
    # pacing of a frame-synchronous run.
    alive: set[str] = set()
    gone: set[str] = set()

    def on_liveliness(sample) -> None:
        with changed:
            agent = keys.last_chunk(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(agent)
                gone.discard(agent)
            else:
                alive.discard(agent)
                gone.add(agent)
            changed.notify_all()

    def live() -> set[str]:
        """Who this frame waits for (call holding ``changed``)."""
        return (set(cams) - gone) | (drone_ids & alive - gone)

    def on_estimates(sample) -> None:
        try:
            sender, frame = estimates_origin(sample.payload.to_bytes())
        except ProtocolError:  # a bad message is the evaluator's to report, not ours
            return
        with changed:
            reported.setdefault(frame, set()).add(sender)
            changed.notify_all()

    declared = [session.declare_subscriber(keys.all_estimates(name), on_estimates),
                session.liveliness().declare_subscriber(keys.all_agents(name), on_liveliness,
                                                        history=True)]
    try:
        pubs = {c: session.declare_publisher(keys.sensor(name, c))
                for c in cams + list(world.drones)}
        pub_truth = session.declare_publisher(keys.truth(name))
        pub_control = session.declare_publisher(keys.control(name))
        declared += [*pubs.values(), pub_truth, pub_control]
        missing = wait_for_agents(session, name, set(cams) | {EVALUATOR_ID} | awaited,
                                  wait_agents_s, stop)
        if missing:
            say(f"sim: starting without {', '.join(sorted(missing))} (not up after "
                f"{wait_agents_s:.0f} s)")
        deaf = wait_for_subscribers({a: p for a, p in pubs.items()
                                     if a in (set(cams) | awaited) - missing},
                                    SUBSCRIBERS_WAIT_S, stop)
        if deaf:
            say(f"sim: {', '.join(sorted(deaf))} up but not subscribed to its sensor frames "
                f"after {SUBSCRIBERS_WAIT_S:.0f} s; starting anyway")
        pub_control.put(encode_control(ControlMessage(event="start", frames=world.frames,
                                                      seed=seed, realtime=realtime)))
        period = 1.0 / site.frame_rate_hz
        on_the_clock = _OnTheClock(world, camera_clocks(site), pubs) if realtime else None
        for k in range(world.frames):
            if stop:
                break
            _wait_for_the_mesh(changed, gone, set(cams), stop, wait_agents_s, f"frame {k}")
            started = time.monotonic()
            rendered, estimated = _drone_cameras(site, autopilots)
            if on_the_clock is not None:
                on_the_clock.frame(pub_truth, rendered, estimated, stop)
                continue
            truth, sensed = world.step(rendered)
            frames_out = {c: encode_sensor(sensor_message(f, estimated.get(c)))
                          for c, f in sensed.items()}
            with changed:
                waiting_for = live()
            published = time.monotonic()
            pub_truth.put(encode_truth(truth_message(truth)))
            for c, data in frames_out.items():
                pubs[c].put(data)
            late = _await_reports(
                changed, lambda: (waiting_for & live()) - reported.get(k, set()),
                step_timeout_s, stop, None if k == 0 else in_step,
                lambda agents, first: _resend(k, agents, first, pubs, frames_out))
            with changed:
                in_step = reported.pop(k, set())
            if not late:
                latencies.append(time.monotonic() - published)
            if late:
                say(f"sim: frame {k}: no report from {', '.join(sorted(late))} "
                    f"within {step_timeout_s:.1f} s; going on")
            if autopilots is not None:
                # The vehicles fly in real time: frames may not outrun them, or the drones
                # would crawl through the sequence.
                time.sleep(max(0.0, period - (time.monotonic() - started)))
        _wait_for_the_mesh(changed, gone, {EVALUATOR_ID}, stop, wait_agents_s, "the end")
        pub_control.put(encode_control(ControlMessage(event="end", frames=world.frames,
                                                      seed=seed, realtime=realtime)))
        time.sleep(0.2)  # let the end message leave before the session closes
        if latencies:
            ms = 1e3 * np.asarray(latencies)
            say(f"sim: latency from publish to the last camera's fused output: median "
                f"{np.median(ms):.2f} ms, p95 {np.percentile(ms, 95):.2f} ms over {len(ms)} frames")
    finally:
        for entity in reversed(declared):
            entity.undeclare()
        session.close()
    return 0
