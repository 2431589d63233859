"""`ommatidia camera`: one camera's tracker as its own process on the Zenoh mesh.

A thin shell around :class:`camera_agent.manager.CameraTracker`: it subscribes to its
own sensor key and to its neighbours' tracker keys (never a wildcard), publishes its
tracker message and its estimates, and answers status queries.  A drone's agent runs the
same shell on its own camera's frames (``camera_id`` is then the drone's id).

With drones in the site the graph moves (sec. 6.1): every agent follows the drones'
poses (``ommatidia/<site>/pose/<drone>``, one concrete key per drone of the site file)
and, before fusing each frame, recomputes its neighbours from the poses no older than
``pose_max_age`` and (un)subscribes accordingly.  A drone without a fresh pose is not in
the graph.

A drone's own camera pose is its flight's: its agent hands the tracker the camera where
its autopilot's telemetry says it is (``own_pose``), never the pose in the simulator's
sensor frame, which a static camera uses (a static camera's pose is its calibration).

A classifying camera (every drone; every static camera of the static baseline) also runs
:class:`drone_agent.sharing.SharedBeliefs`: after each frame's fuse it fuses
its classifier outputs, publishes its own evidence on ``belief/<cam>``, takes its peers'
from their concrete keys, and reports each tracker's belief with its estimates; a drone
hooks its viewpoint decision onto the same moment (``on_estimates``).

Frame-synchronous mode (simulation): frame k is fused once every neighbour's frame-k
message is in or the deadline passes, then the agent goes on with what it has; a missing
or dead neighbour never blocks it.  Real-time mode: the agent runs on the frames as they
come and fuses, at each, every neighbour message that arrived since the previous one; the
tracker brings each to this frame's capture time from its own (``stamp``, in the time
base the devices share: docs/time.md) and refuses, counting them per neighbour, those
from the future beyond the clocks' tolerance, older than the retention window
(``max_age``) or older than one already fused.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import sys
import threading
import time
from collections import defaultdict

import numpy as np

from protocol import (EstimatesMessage, ProtocolError, decode, decode_control, decode_pose,
                      decode_sensor, encode, encode_estimates, keys, sensor_frame)
from services.mesh import LinkFaults, MeshSettings, Stop, open_session, say
from sim_bridge.site import Site, SiteError

from .geometry import PinholeCamera
from .manager import CameraTracker, refused_summary
from .tracks import TrackerConfig
from .video import VIDEO_NOISE, VIDEO_TRACKER, Observation, VideoCamera


FRAMES_AHEAD_LIMIT = 64
"""Frame-synchronous: a neighbour's message for a frame this far beyond the newest this
agent knows of (see :meth:`CameraAgent._horizon`) is refused: no simulator runs that far
ahead of a live agent, and such frames would sit in the inbox for ever (a spoofer's
"timestamp from the future").  In real time frame numbers are each agent's own (a video
camera counts from its start): the bound there is on the capture time
(:attr:`camera_agent.tracks.TrackerConfig.clock_tolerance_s`)."""
#: A video camera's ids are numbered from wall-clock ticks of this rate (see
#: camera_agent.tracks.LIFE_ID_BLOCK: under 256 new trackers per tick).
VIDEO_LIFE_TICKS_HZ = 4.0


class CameraAgent:
    def __init__(self, site: Site, camera_id: str, settings: MeshSettings,
                 deadline_ms: float = 100.0, realtime: bool = False,
                 max_age_ms: float | None = None,
                 pose_max_age_s: float = 2.0, shared=None, on_estimates=None,
                 faults: LinkFaults = LinkFaults(), video: VideoCamera | None = None,
                 frames: int | None = None, own_pose=None):
        """``video``: a real camera (its frames, detector and calibration) instead of the
        simulator's sensor frames, for at most ``frames`` frames; it runs in real time
        (nobody steps its frames) and does not classify.  ``faults``: injected on what it
        sends its neighbours (tests and benchmarks).  ``own_pose``: a drone's, required:
        a callable giving its (position, yaw in degrees) from its flight telemetry now,
        or None while it has none.  ``max_age_ms``: in real time, the oldest a
        neighbour's message may be to be fused (default: the tracker's
        ``retention_s``)."""
        static, drones = [c.id for c in site.cameras], [d.id for d in site.drones]
        if camera_id not in static + drones:
            known = ", ".join(static + drones)
            raise SiteError(f"{site.name}: no camera or drone {camera_id!r} (known: {known})")
        if camera_id in drones and own_pose is None:
            raise SiteError(f"{camera_id} is a drone: its camera's pose comes from its "
                            "flight telemetry (run it with `ommatidia drone`)")
        self.drone_spec = next((d for d in site.drones if d.id == camera_id), None)
        self.own_pose = own_pose
        self.site, self.camera_id, self.settings = site, camera_id, settings
        self.drones = [d for d in drones if d != camera_id]
        self.neighbours = site.neighbours_of(camera_id) if camera_id in static else []
        # drone -> (arrival, position, yaw in degrees)
        self.poses: dict[str, tuple[float, np.ndarray, float]] = {}
        self.shared, self.on_estimates = shared, on_estimates
        self.faults, self._faulty = faults, []
        self._pub_belief = None
        self._belief_frames: dict[str, int] = {}  # peer -> latest frame of its evidence
        self.beliefs_received: dict[str, int] = {}  # belief messages per peer
        self.pose_max_age = pose_max_age_s
        self.deadline = deadline_ms / 1e3
        self.realtime = realtime
        self.video, self.video_frames = video, frames
        if video is not None:
            if shared is not None:
                raise SiteError(f"{camera_id}: a video camera does not classify")
            self.realtime = True
            # its frames count from 0 at every start: its ids take a wall-clock origin
            # (quarter seconds), so a restarted video camera never reissues the ids its
            # neighbours still hold from its earlier life
            self.tracker = CameraTracker(camera_id, _retained(VIDEO_TRACKER, max_age_ms),
                                         VIDEO_NOISE, video.extractor.dim,
                                         life_origin=int(time.time() * VIDEO_LIFE_TICKS_HZ))
        else:
            self.tracker = CameraTracker(camera_id, _retained(site.tracker_config(), max_age_ms),
                                         site.tracker_noise(camera_id), site.sensor.appearance_dim)
        self._frames: queue.Queue[bytes] = queue.Queue()
        self._inbox: dict[int, dict[str, object]] = defaultdict(dict)
        self._pending: dict[str, list] = defaultdict(list)  # real time: not fused yet
        self._arrived = threading.Condition()
        self._end_frames: int | None = None
        self.frame, self.cycle_ms, self.dropped = -1, 0.0, 0
        self._sensed = -1  # the newest sensor frame received
        self.received: dict[str, int] = {}  # tracker messages per sender
        self._session = None
        self._track_subs: dict[str, object] = {}  # neighbour -> its tracks subscriber
        self._late: dict[str, frozenset[str]] = {}  # what -> who missed the last deadline
        # what -> (frame, when it was fused, who of those logged missing has not come yet)
        self._overdue: dict[str, tuple[int, float, set[str]]] = {}

    # -- callbacks (Zenoh threads) ----------------------------------------------------
    def _decode_from(self, sample, decoder, what: str):
        """(sender, message) of a sample on a sender's own key, or None: a message that
        does not decode, or whose sender is not the key's owner, is counted and logged."""
        sender = keys.last_chunk(sample.key_expr)
        try:
            msg = decoder(sample.payload.to_bytes())
            if msg.sender != sender:
                raise ProtocolError(f"sender {msg.sender!r} published on {sender}'s key")
        except ProtocolError as err:
            self.dropped += 1
            say(f"{self.camera_id}: dropped a {what} from {sender}: {err}")
            return None
        return sender, msg

    def _on_tracks(self, sample) -> None:
        got = self._decode_from(sample, decode, "message")
        if got is None:
            return
        sender, msg = got
        if not self.realtime and msg.frame > self._horizon():
            self.dropped += 1
            say(f"{self.camera_id}: dropped a message from {sender}: frame {msg.frame} is "
                f"more than {FRAMES_AHEAD_LIMIT} frames ahead of frame "
                f"{self._horizon() - FRAMES_AHEAD_LIMIT}")
            return
        with self._arrived:
            self.received[sender] = self.received.get(sender, 0) + 1
            if self.realtime:
                self._pending[sender].append(msg)
            elif msg.frame > self.frame:
                self._inbox[msg.frame][sender] = msg
            self._arrived_late("tracks", sender, msg.frame)
            self._arrived.notify_all()

    def _on_sensor(self, sample) -> None:
        """Queue the frame for the loop, noting its number for :meth:`_horizon`."""
        data = sample.payload.to_bytes()
        try:
            frame = sensor_frame(data)
        except ProtocolError:
            frame = -1  # the cycle's full decode says what is wrong with it
        with self._arrived:
            self._sensed = max(self._sensed, frame)
        self._frames.put(data)

    def _horizon(self) -> int:
        """The last frame a neighbour's message may be for: ``FRAMES_AHEAD_LIMIT`` past
        the newest frame this agent knows of, its own or the newest sensor frame it has
        been sent.  An agent (re)started in a running sequence has observed nothing
        yet, and its neighbours' messages for the frame it is about to observe are not
        from the future: measured from its own frame (-1) they were refused, and its
        first frame was fused alone."""
        return max(self.frame, self._sensed) + FRAMES_AHEAD_LIMIT

    def _on_pose(self, sample) -> None:
        got = self._decode_from(sample, decode_pose, "pose")
        if got is not None:
            self.set_pose(got[0], got[1].position, got[1].yaw_deg)

    def _on_belief(self, sample) -> None:
        owner = keys.last_chunk(sample.key_expr)
        try:
            msg = self.shared.receive(sample.payload.to_bytes(), owner,
                                      max_frame=self._horizon())
        except ProtocolError as err:
            self.dropped += 1
            say(f"{self.camera_id}: dropped a belief from {owner}: {err}")
            return
        with self._arrived:
            self.beliefs_received[owner] = self.beliefs_received.get(owner, 0) + 1
            self._belief_frames[msg.sender] = max(msg.frame,
                                                  self._belief_frames.get(msg.sender, -1))
            self._arrived_late("beliefs", msg.sender, msg.frame)
            self._arrived.notify_all()

    def _wait_for_beliefs(self, frame: int) -> None:
        """Frame-synchronous: wait (until the deadline) for this frame's evidence from
        every peer that takes part: a static camera always, a drone while its pose is
        fresh (one that is not flying never sends).  Then the beliefs reported and acted
        on are those `ommatidia run` computes."""
        flying = self._fresh_poses()
        drones = {d.id for d in self.site.drones}
        wanted = [p for p in self.shared.peers if p not in drones or p in flying]
        give_up = time.monotonic() + self.deadline
        with self._arrived:
            while (any(self._belief_frames.get(p, -1) < frame for p in wanted)
                   and (left := give_up - time.monotonic()) > 0):
                self._arrived.wait(left)
            self._report_late("beliefs", frame,
                              {p for p in wanted if self._belief_frames.get(p, -1) < frame})

    def _report_late(self, what: str, frame: int, missing: set[str]) -> None:
        """Log which peers' ``what`` missed this frame's deadline, when that changes
        (not every frame of a dead neighbour): in frame-synchronous mode a late message
        is why an agent's numbers differ from `ommatidia run`'s."""
        missing = frozenset(missing)
        if missing == self._late.get(what, frozenset()):
            return
        self._late[what] = missing
        if missing:
            say(f"{self.camera_id}: frame {frame}: fused without the {what} of "
                f"{', '.join(sorted(missing))} (deadline {1e3 * self.deadline:.0f} ms)")
            self._overdue[what] = (frame, time.monotonic(), set(missing))
        else:
            say(f"{self.camera_id}: frame {frame}: every neighbour's {what} in time again")

    def _arrived_late(self, what: str, sender: str, frame: int) -> None:
        """Say how late a message logged missing by :meth:`_report_late` came, if it
        comes: a slow neighbour (raise ``--deadline-ms``) and a lost message (it never
        comes) call for different remedies.  Called holding ``_arrived``."""
        overdue = self._overdue.get(what)
        if overdue is None or overdue[0] != frame or sender not in overdue[2]:
            return
        overdue[2].discard(sender)
        say(f"{self.camera_id}: frame {frame}: the {what} of {sender} came "
            f"{1e3 * (time.monotonic() - overdue[1]):.0f} ms after the deadline")

    def set_pose(self, drone: str, position: np.ndarray, yaw_deg: float) -> None:
        """A drone's latest pose (a drone's agent sets its own from telemetry)."""
        with self._arrived:
            self.poses[drone] = (time.monotonic(), np.asarray(position, dtype=float),
                                 float(yaw_deg))

    def _fresh_poses(self) -> dict[str, tuple[np.ndarray, float]]:
        now = time.monotonic()
        with self._arrived:
            return {d: (p, yaw) for d, (t, p, yaw) in self.poses.items()
                    if now - t <= self.pose_max_age}

    def drone_poses(self) -> dict[str, np.ndarray]:
        """Every drone with a fresh pose as (x, y, yaw in radians): what a viewpoint
        policy reads."""
        return {d: np.array([p[0], p[1], np.radians(yaw)])
                for d, (p, yaw) in self._fresh_poses().items()}

    def current_neighbours(self) -> list[str]:
        """The neighbours now: the static graph plus the drones placed by their fresh
        poses (sec. 6.1); a drone that does not know where it is talks to nobody."""
        if not self.site.drones:
            return self.neighbours
        fresh = {d: p for d, (p, _) in self._fresh_poses().items()}
        if self.camera_id in {d.id for d in self.site.drones} and self.camera_id not in fresh:
            return []
        return self.site.neighbours_at(fresh).get(self.camera_id, [])

    def _on_control(self, sample) -> None:
        try:
            ctl = decode_control(sample.payload.to_bytes())
        except ProtocolError as err:
            say(f"{self.camera_id}: dropped a control message: {err}")
            return
        if ctl.event == "end":
            with self._arrived:
                self._end_frames = ctl.frames
                self._arrived.notify_all()

    def status(self) -> dict:
        return {"id": self.camera_id, "role": "camera", "site": self.site.name,
                "frame": self.frame, "cycle_ms": round(self.cycle_ms, 3),
                "neighbours": self.neighbours,
                "mode": "realtime" if self.realtime else "frame-synchronous",
                "received": dict(self.received), "dropped": self.dropped,
                "refused": self.refused(),
                "beliefs_received": dict(self.beliefs_received),
                "injected_losses": sum(p.lost for p in self._faulty)}

    def refused(self) -> dict[str, dict[str, int]]:
        """Neighbour messages the tracker refused, by neighbour and reason (see
        :meth:`camera_agent.manager.CameraTracker.fuse`)."""
        return {sender: dict(reasons) for sender, reasons in self.tracker.refused.items()}

    # -- the loop ---------------------------------------------------------------------
    def _neighbour_messages(self, frame: int) -> list:
        """This frame's neighbour messages: wait for all of them until the deadline
        (frame-synchronous), or take every one that arrived since the last frame (real
        time; the tracker times each by its stamp)."""
        with self._arrived:
            if self.realtime:
                inbox = [m for sender, pending in self._pending.items()
                         if sender in self.neighbours for m in pending]
                self._pending.clear()
                return inbox
            give_up = time.monotonic() + self.deadline
            wanted = set(self.neighbours)
            while (not wanted <= self._inbox[frame].keys()
                   and (left := give_up - time.monotonic()) > 0):
                self._arrived.wait(left)
            arrived = self._inbox.pop(frame)
            self._report_late("tracks", frame, wanted - arrived.keys())
            inbox = [m for sender, m in arrived.items() if sender in wanted]
            for old in [f for f in self._inbox if f <= frame]:
                del self._inbox[old]
            return inbox

    def _feed_video(self, stop: Stop) -> None:
        """The video camera's observations into the frame queue, then the run's end."""
        count = 0
        for seen in self.video.observations(self.video_frames):
            if stop:
                break
            self._frames.put(seen)
            count += 1
        self._end_frames = count

    def _cycle(self, data: bytes | Observation, pub_tracks, pub_estimates) -> None:
        if isinstance(data, Observation):
            start = time.perf_counter()
            frame = data.frame.index
            self.tracker.observe(frame, data.frame.time, self.video.camera, data.boxes, None,
                                 data.features)
        else:
            try:
                s = decode_sensor(data)
            except ProtocolError as err:
                self.dropped += 1
                say(f"{self.camera_id}: dropped a sensor frame: {err}")
                return
            if s.frame <= self.frame:
                return  # the simulator's resend of a frame this agent has observed
            cam = self._camera(s)
            if cam is None:
                self.dropped += 1
                say(f"{self.camera_id}: dropped sensor frame {s.frame}: no flight "
                    "telemetry yet to place it with")
                return
            start = time.perf_counter()
            frame = s.frame
            # a monocular camera (``[sensor] depth = false``) places people on the ground
            self.tracker.observe(s.frame, s.time, cam, s.boxes,
                                 s.depth if self.site.sensor.depth else None, s.features)
        pub_tracks.put(encode(self.tracker.outgoing()))
        computing = time.perf_counter() - start
        if computing > self.deadline:
            # its neighbours have given up on this frame's message by now
            say(f"{self.camera_id}: frame {frame}: observing took {1e3 * computing:.0f} ms, "
                f"longer than the {1e3 * self.deadline:.0f} ms deadline")
        self._follow_graph()
        inbox = self._neighbour_messages(frame)
        start = time.perf_counter()
        self.tracker.fuse(inbox)
        est = self.tracker.estimates()
        beliefs = np.zeros((len(est.ids), 0))
        if self.shared is not None:
            self._pub_belief.put(self.shared.observe(frame, s.class_probs, s.class_observed,
                                                     self.tracker))
            if not self.realtime:
                self._wait_for_beliefs(frame)
            beliefs = self.shared.beliefs(est.global_ids)[0]
        self.cycle_ms = 1e3 * (computing + time.perf_counter() - start)
        self.frame = frame
        pub_estimates.put(encode_estimates(EstimatesMessage(
            sender=self.camera_id, frame=frame, stamp=float(self.tracker.tracks.time),
            cycle_ms=self.cycle_ms, ids=est.ids,
            global_ids=est.global_ids, x=est.x, P=est.P, measured=est.measured,
            beliefs=beliefs)))
        if self.on_estimates is not None:
            self.on_estimates(est)

    def _camera(self, s) -> PinholeCamera | None:
        """The camera a sensor frame was taken with as this agent knows it: a static
        camera's from the frame (its calibration), a drone's at its own telemetry's
        pose, with its mount and intrinsics from the site's drone spec (None while it
        has no telemetry: a drone's agent joins the mesh once it has flown)."""
        if self.drone_spec is None:
            return PinholeCamera(s.focal, s.cx, s.cy, s.width, s.height, s.rotation,
                                 s.position)
        pose = self.own_pose()
        return None if pose is None else self.drone_spec.model(*pose)

    def _follow_graph(self) -> None:
        """Subscribe to the tracks of exactly the current neighbours."""
        now = self.current_neighbours()
        for gone in set(self._track_subs) - set(now):
            self._track_subs.pop(gone).undeclare()
        for new in sorted(set(now) - set(self._track_subs)):
            self._track_subs[new] = self._session.declare_subscriber(
                keys.tracks(self.site.name, new), self._on_tracks)
        if now != self.neighbours:
            say(f"{self.camera_id}: neighbours now {', '.join(now) or 'none'}")
        self.neighbours = now

    def _to_peers(self, publisher):
        """A publisher of messages for the neighbours, behind the injected faults."""
        if not self.faults:
            return publisher
        self._faulty.append(self.faults.wrap(publisher, self.camera_id))
        return self._faulty[-1]

    def run(self, stop: Stop | None = None) -> int:
        """Join the mesh on a session of its own and track until the run ends."""
        session = open_session(self.settings)
        try:
            return self.serve(session, stop or Stop())
        finally:
            session.close()

    def serve(self, session, stop: Stop) -> int:
        """Track on an open ``session`` (a drone's agent shares its own) until the run's
        end message, or ``stop``."""
        site, me = self.site.name, self.camera_id
        # Zenoh delivers on its own threads, which need the GIL to hand us a sample;
        # Python's default 5 ms switch interval would add up to that much per message.
        sys.setswitchinterval(0.0005)
        self._session, self._track_subs = session, {}
        declared = []
        try:
            if self.video is None:
                declared.append(session.declare_subscriber(keys.sensor(site, me),
                                                           self._on_sensor))
            declared += [
                session.declare_subscriber(keys.control(site), self._on_control),
                *(session.declare_subscriber(keys.pose(site, d), self._on_pose)
                  for d in self.drones),
            ]
            if self.shared is not None:
                declared += [session.declare_subscriber(keys.belief(site, peer), self._on_belief)
                             for peer in self.shared.peers]
                self._pub_belief = self._to_peers(
                    session.declare_publisher(keys.belief(site, me)))
                declared.append(self._pub_belief)
            self._follow_graph()
            pub_tracks = self._to_peers(session.declare_publisher(keys.tracks(site, me)))
            pub_estimates = session.declare_publisher(keys.estimates(site, me))
            declared += [pub_tracks, pub_estimates, session.declare_queryable(
                keys.agent(site, me),
                lambda q: q.reply(keys.agent(site, me), json.dumps(self.status()).encode()))]
            # Announced last: whoever waits for this agent may now send to it.
            declared.append(session.liveliness().declare_token(keys.agent(site, me)))
            say(f"{me}: up, neighbours {', '.join(self.neighbours) or 'none'}")
            if self.video is not None:
                threading.Thread(target=self._feed_video, args=(stop,), daemon=True).start()
            while not stop:
                try:
                    data = self._frames.get(timeout=0.1)
                except queue.Empty:
                    if self._end_frames is not None and self.frame >= self._end_frames - 1:
                        break
                    self._follow_graph()  # drones move between frames too
                    continue
                self._cycle(data, pub_tracks, pub_estimates)
        finally:
            for entity in [*reversed(declared), *self._track_subs.values()]:
                entity.undeclare()
            self._track_subs = {}
        refused = refused_summary(self.refused())
        say(f"{me}: done at frame {self.frame}" + (f"; refused {refused}" if refused else ""))
        return 0


def _retained(config: TrackerConfig, max_age_ms: float | None) -> TrackerConfig:
    """``config`` with the real-time retention window ``max_age_ms`` (None: as it is)."""
    if max_age_ms is None:
        return config
    if not 0 < max_age_ms <= 60_000:
        raise SiteError(f"--max-age-ms must be in (0, 60000], got {max_age_ms:g}")
    return dataclasses.replace(config, retention_s=max_age_ms / 1e3)
