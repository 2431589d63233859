"""The per-camera distributed tracker (sec. 4) and the centralized baseline.

A :class:`CameraTracker` runs one camera's cycle in three calls, so that the same object
serves the in-process pipeline and a networked agent alike:

1. ``observe(frame)``: prediction, eq. (1)-(3) and local data association (sec. 4.2);
2. ``outgoing()``: the :class:`protocol.TrackerMessage` for the neighbours;
3. ``fuse(messages)``: the distributed tracker manager (sec. 4.3) links the neighbours'
   trackers to local ones (look-up tables first, then Euclidean gate + appearance +
   Hungarian), creates local trackers for unmatched ones, and the Kalman-consensus
   filter (eq. 4-5) fuses everything.

A camera restarted mid-run starts a fresh tracker set: its local ids begin past any its
earlier life gave out (:data:`camera_agent.tracks.LIFE_ID_BLOCK`), so the neighbours'
tables cannot mistake its new trackers for old ones, and a tracker linked to a
neighbour's whose table names an earlier-life id of ours takes that id back
(:meth:`CameraTracker._take_back`): the camera reports its people as before the restart.

The paper runs the filter before the manager.  We link first and fuse second, so that a
neighbour's tracker matched this frame contributes its information this frame rather
than the next; births from neighbours are fused in the same call for the same reason.
"""

from __future__ import annotations

import time as _time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np

from protocol import TrackerMessage

from . import association as lda
from .calibration import CalibratedCamera
from .geometry import PinholeCamera
from .kalman import POSITION, STATE_DIM, VELOCITY, sum_information
from .measurement import SensorNoise, frame_measurements
from .tracks import Contributions, TrackerConfig, TrackSet

#: Prior covariance of a tracker created from a neighbour's (whose P is not sent,
#: sec. 4.3): a metre on the ground, the usual person-size spread, unknown velocity.
NEIGHBOUR_PRIOR_STD = np.array([1.0, 1.0, 0.2, 0.2, 0.3, 1.5, 1.5])


@dataclass(frozen=True)
class TrackEstimates:
    """What a tracker reports: its confirmed, recently supported trackers."""

    ids: np.ndarray         # (n,) local ids
    global_ids: np.ndarray  # (n,) consensus ids
    x: np.ndarray           # (n, 7)
    P: np.ndarray           # (n, 7, 7)
    measured: np.ndarray    # (n,) bool: the camera's own detections updated it lately


@dataclass
class Timings:
    """Accumulated wall time per module (seconds) and how many trackers it handled, so
    that per-tracker figures compare with the paper's."""

    seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    trackers: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def start(self) -> "_Lap":
        return _Lap(self, _time.perf_counter())


@dataclass
class _Lap:
    timings: Timings
    last: float
    charged: set[str] = field(default_factory=set)

    def lap(self, name: str, trackers: int) -> None:
        """Charge the time since the previous lap to module ``name``; its trackers count
        once per cycle however many laps the module has in it."""
        now = _time.perf_counter()
        self.timings.seconds[name] += now - self.last
        if name not in self.charged:
            self.timings.trackers[name] += trackers
            self.charged.add(name)
        self.last = now


def _held(ids: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """Which ``ids`` occur in ``pool`` (np.isin, without its sort: a few dozen ids)."""
    return (ids[:, None] == pool[None, :]).any(axis=1)


def _estimates(tracks: TrackSet) -> TrackEstimates:
    idx = tracks.reportable()
    return TrackEstimates(tracks.ids[idx].copy(), tracks.global_ids[idx].copy(),
                          tracks.x[idx].copy(), tracks.P[idx].copy(),
                          tracks.measured_recently(idx))


class CameraTracker:
    """One camera's distributed tracker (static camera, or a drone's camera)."""

    def __init__(self, camera_id: str, config: TrackerConfig = TrackerConfig(),
                 noise: SensorNoise = SensorNoise(), feature_dim: int = 512,
                 life_origin: int | None = None):
        """``life_origin``: see :attr:`TrackSet.life_origin` (None: the first frame)."""
        self.camera_id = camera_id
        self.noise = noise
        self.tracks = TrackSet(camera_id, config, feature_dim, life_origin=life_origin)
        self.timings = Timings()
        self._own = Contributions.empty()
        self._heard: dict[str, int] = {}  # neighbour -> the last frame it was heard
        #: Local id of the tracker each of the last frame's detections went to (matched
        #: or born from it), -1 for none (a sliver box): what ties a per-detection
        #: output, such as the logo classifier's, to a tracker.
        self.detection_trackers = np.zeros(0, dtype=np.int64)

    @property
    def config(self) -> TrackerConfig:
        return self.tracks.config

    def observe(self, frame: int, time: float, camera: PinholeCamera | CalibratedCamera,
                boxes: np.ndarray, depth: np.ndarray | None, features: np.ndarray) -> None:
        """Predict to this frame and associate this camera's detections (sec. 4.2).
        ``depth`` None: a calibrated camera places them on the ground plane instead."""
        timer = self.timings.start()
        self.tracks.predict(frame, time)
        timer.lap("filter", len(self.tracks))
        meas = frame_measurements(camera, boxes, depth, features, self.noise)
        self._own, taken, unmatched = self.tracks.associate(meas)
        timer.lap("association", len(self.tracks))
        born = self.tracks.birth_from(meas, unmatched)
        # Confirmed now rather than at the end of the cycle, so that this frame's
        # message announces them: neighbours link them this frame, before each camera
        # reports its own copy of a person under an id of its own.
        self.tracks.confirm()
        owners = np.full(len(np.asarray(boxes).reshape(-1, 4)), -1, dtype=np.int64)
        owners[meas.detections[taken]] = self.tracks.ids[self._own.owners]
        owners[meas.detections[unmatched]] = self.tracks.ids[born]
        self.detection_trackers = owners
        timer.lap("manager", len(self.tracks))

    def consensus_ids(self, local_ids: np.ndarray) -> np.ndarray:
        """The consensus id each local tracker id holds now (the manager may have given
        it a neighbour's since it was observed), -1 for trackers no longer here."""
        local_ids = np.asarray(local_ids, dtype=np.int64)
        if len(self.tracks) == 0:
            return np.full(len(local_ids), -1, dtype=np.int64)
        same = local_ids[:, None] == self.tracks.ids[None, :]
        return np.where(same.any(axis=1), self.tracks.global_ids[same.argmax(axis=1)], -1)

    def outgoing(self) -> TrackerMessage:
        """The message for the neighbours: confirmed trackers' (all trackers' with
        ``announce_tentative``) predictions, this camera's information (eq. 3, summed
        over its own measurements), look-up tables, and the gallery of trackers not
        announced before (appearance is sent once, sec. 4.3).  A tentative tracker's
        gallery goes with every message until it is confirmed: a neighbour keeps no
        tentative tracker it could not link, and the copy it makes once ours is
        confirmed needs the gallery."""
        t = self.tracks
        idx = np.arange(len(t)) if self.config.announce_tentative else np.flatnonzero(t.confirmed)
        u, U = sum_information(self._own.owners, self._own.u, self._own.U, len(t))
        new = idx[~t.appearance_sent[idx] & t.gallery_valid[idx].any(axis=1)]
        appearance = {int(t.ids[k]): t.gallery[k][t.gallery_valid[k]] for k in new}
        t.appearance_sent[new[t.confirmed[new]]] = True
        return TrackerMessage(
            sender=self.camera_id, frame=t.frame, stamp=float(t.time or 0.0),
            ids=t.ids[idx], global_ids=t.global_ids[idx], births=t.births[idx],
            predictions=t.x[idx], info_vectors=u[idx], info_matrices=U[idx],
            misses=t.misses[idx], confirmed=t.confirmed[idx],
            lookup={int(t.ids[k]): dict(t.lookup[k]) for k in idx},
            appearance=appearance)

    def fuse(self, messages: Iterable[TrackerMessage]) -> None:
        """Distributed tracker manager (sec. 4.3) then the Kalman-consensus update
        (eq. 4-5) with the neighbours' messages of this frame (none: single view)."""
        timer = self.timings.start()
        t = self.tracks
        contributions = self._own
        linked: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        messages = sorted((m for m in messages if m.sender != self.camera_id),
                          key=lambda m: m.sender)
        self._reannounce_to({m.sender for m in messages})
        lost: list[np.ndarray] = []
        for msg in messages:
            if len(msg.ids) == 0:
                continue
            link = self._link(msg, lost)
            keep = np.flatnonzero(link >= 0)
            local = link[keep]
            contributions = contributions.concat(Contributions(
                local, msg.info_vectors[keep].astype(float),
                msg.info_matrices[keep].astype(float)))
            self._share_identity(msg, keep, local)
            self._learn_appearance(msg, keep, local)
            linked.append((local, msg.predictions[keep].astype(float), msg.misses[keep]))
        timer.lap("manager", len(t))
        disagreement = np.zeros((len(t), STATE_DIM))
        for local, x_c, _ in linked:
            np.add.at(disagreement, local, x_c - t.x[local])
        t.update(contributions, disagreement)
        timer.lap("filter", len(t))
        # A tracker stays alive while any neighbour still measures the person: the
        # support travels hop by hop along the graph.
        for local, _, misses in linked:
            np.minimum.at(t.misses, local, misses)
        t.lifecycle(_held(t.ids, np.concatenate(lost)) if lost else None)
        self._own = Contributions.empty()
        timer.lap("manager", len(t))

    def _reannounce_to(self, senders: set[str]) -> None:
        """Appearance is sent once per tracker (sec. 4.3), which assumes fixed
        neighbours.  On a moving graph (drones, sec. 6.1) a neighbour that joins has
        missed those announcements, and a tracker it copies from us would have no
        gallery: nothing would then stop it from taking another person's detection.
        Links are symmetric, so a sender new this frame is also a new listener: the
        next message announces every gallery again.  A neighbour silent for a few
        frames (a late message) still holds its copies and their galleries; one silent
        for longer than ``max_misses`` frames has let them die, and counts as new."""
        frame = self.tracks.frame
        if any(frame - self._heard.get(s, -np.inf) > self.config.max_misses for s in senders):
            self.tracks.appearance_sent[:] = False
        self._heard.update(dict.fromkeys(senders, frame))

    # -- the distributed tracker manager ---------------------------------------------
    def _link(self, msg: TrackerMessage, lost: list[np.ndarray]) -> np.ndarray:
        """Local tracker index for every tracker of ``msg``; creates local trackers for
        the neighbour's trackers that match none (sec. 4.3).  Appends to ``lost`` the
        local ids of trackers found to have lost their person."""
        t, cfg, me, sender = self.tracks, self.config, self.camera_id, msg.sender
        n_c = len(msg.ids)
        link = np.full(n_c, -1)
        position = {int(i): k for k, i in enumerate(msg.ids)}
        taken: set[int] = set()
        # 1. Look-up tables: ours naming their tracker, or theirs naming ours.
        local_of = {int(i): k for k, i in enumerate(t.ids)}
        for k, lut in enumerate(t.lookup):
            j = position.get(lut.get(sender, -1))
            if j is not None and link[j] < 0:
                link[j] = k
                taken.add(k)
        for j, nid in enumerate(msg.ids):
            k = local_of.get(msg.lookup.get(int(nid), {}).get(me, -1))
            if link[j] < 0 and k is not None and k not in taken:
                link[j] = k
                taken.add(k)
        x_c = msg.predictions.astype(float)
        linked = np.flatnonzero(link >= 0)
        far = np.diagonal(self._state_distance(t.x[link[linked]], x_c[linked])) > cfg.link_break_m
        for j in linked[far]:
            t.lookup[link[j]].pop(sender, None)
            taken.discard(int(link[j]))
            link[j] = -1
        # 2. Distance gate (position and velocity) and appearance, Hungarian, for the rest.
        free_c = np.flatnonzero(link < 0)
        free = np.ones(len(t), dtype=bool)
        free[list(taken)] = False
        free_l = np.flatnonzero(free)
        if len(free_c) and len(free_l):
            dist = self._state_distance(t.x[free_l], x_c[free_c])
            s_d = lda.geometric_similarity(dist, cfg.dtm_gate_m, cfg.dtm_gate_m)
            s_a, seen = self._neighbour_appearance(msg, free_c, free_l)
            cost = lda.association_cost(s_d, s_a, dist < cfg.dtm_gate_m,
                                        cfg.dtm_appearance_gate + 1e-9, seen)
            r, c = lda.assign(cost)
            link[free_c[c]] = free_l[r]
        lost.append(self._release_stale_ids(msg, link))
        # 3. Births from neighbours' confirmed trackers that match none of ours.
        speed = np.linalg.norm(x_c[:, 5:7], axis=1)
        born = np.flatnonzero((link < 0) & msg.confirmed & (speed <= cfg.max_speed)
                              & (msg.misses <= cfg.neighbour_birth_misses))
        if len(born):
            link[born] = self._birth_from_neighbour(msg, born)
        return link

    def _release_stale_ids(self, msg: TrackerMessage, link: np.ndarray) -> np.ndarray:
        """A local tracker that holds the consensus id of a neighbour's tracker but is
        not linked to it, lies more than ``link_break_m`` from it and is less supported
        than it (more misses) has lost that person: it drifted off on a bad
        measurement and its links broke.  Left alone it would keep the id from the
        tracker now following the person (``_share_identity`` refuses ids held here),
        so the person would carry two ids, and it would wander on its stale velocity
        until it died, picking up false detections.  It gives up the id at once (a
        fresh one of its own, so births this frame do not clash) and is dropped at the
        end of the cycle; its local ids are returned.  People crossing are close and
        both supported, so this cannot pass an id between them."""
        t = self.tracks
        if len(t) == 0:
            return np.zeros(0, dtype=np.int64)
        j, s = np.nonzero(msg.global_ids[:, None] == t.global_ids[None, :])
        stale = ((link[j] != s) & (t.misses[s] > msg.misses[j])
                 & (np.diagonal(self._state_distance(t.x[s], msg.predictions[j].astype(float)))
                    > self.config.link_break_m))
        s = np.unique(s[stale])
        t.global_ids[s] = t.fresh_global_ids(len(s))
        t.births[s] = t.frame
        return t.ids[s].copy()

    def _state_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The manager's Euclidean distance (sec. 4.3), in metres, between trackers
        (n, 7) and (m, 7): ground position plus velocity times ``dtm_velocity_s``.
        People crossing each other are close in position but not in velocity; without
        the velocity term their trackers get linked (and their ids merged) as they pass."""
        pos = lda.euclidean_xy(a[:, POSITION], b[:, POSITION])
        vel = lda.euclidean_xy(a[:, VELOCITY], b[:, VELOCITY])
        return np.hypot(pos, self.config.dtm_velocity_s * vel)

    def _neighbour_appearance(self, msg: TrackerMessage, cols: np.ndarray,
                              rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Eq. (9) between our galleries and the galleries a neighbour sent with new
        trackers (1, i.e. no evidence, where either is missing), and where both were
        there to compare (the pairs the appearance gate may refuse)."""
        t = self.tracks
        s_a = np.ones((len(rows), len(cols)))
        sent = np.zeros(len(cols), dtype=bool)
        for c, j in enumerate(cols):
            feats = msg.appearance.get(int(msg.ids[j]))
            if feats is not None and len(feats):
                sent[c] = True
                s_a[:, c] = lda.appearance_similarity(
                    feats.astype(np.float32), t.gallery[rows], t.gallery_valid[rows]).min(axis=1)
        return s_a, t.gallery_valid[rows].any(axis=1)[:, None] & sent[None, :]

    def _announced_galleries(self, msg: TrackerMessage, rows: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
        """Galleries (k, B, D) and their valid slots for the trackers ``rows`` of
        ``msg`` (empty where the neighbour announced none)."""
        B, D = self.config.gallery_budget, self.tracks.feature_dim
        gallery = np.zeros((len(rows), B, D), np.float32)
        valid = np.zeros((len(rows), B), bool)
        for r, j in enumerate(rows):
            feats = msg.appearance.get(int(msg.ids[j]))
            if feats is not None and len(feats):
                g = min(len(feats), B)
                gallery[r, :g], valid[r, :g] = feats[:g], True
        return gallery, valid

    def _learn_appearance(self, msg: TrackerMessage, keep: np.ndarray, local: np.ndarray
                          ) -> None:
        """A linked tracker that has no gallery yet takes the one its neighbour
        announces (a copy made before the neighbour re-announced, see
        :meth:`_reannounce_to`)."""
        t = self.tracks
        blank = ~t.gallery_valid[local].any(axis=1)
        announced = np.array([int(i) in msg.appearance for i in msg.ids[keep]], dtype=bool)
        rows, targets = keep[blank & announced], local[blank & announced]
        if len(rows):
            t.gallery[targets], t.gallery_valid[targets] = self._announced_galleries(msg, rows)
            t.appearance_sent[targets] = False

    def _birth_from_neighbour(self, msg: TrackerMessage, born: np.ndarray) -> np.ndarray:
        """Local trackers initialised from a neighbour's: its prediction, identity,
        look-up table and, when it was sent, its gallery."""
        t = self.tracks
        gallery, valid = self._announced_galleries(msg, born)
        P = np.broadcast_to(np.diag(NEIGHBOUR_PRIOR_STD ** 2), (len(born), STATE_DIM, STATE_DIM))
        lookups = [dict(msg.lookup.get(int(msg.ids[j]), {})) for j in born]
        # An id already held here belongs to another person (see _share_identity):
        # such a tracker mints an id of its own (-1).
        clash = _held(msg.global_ids[born], t.global_ids)
        new = t.add(msg.predictions[born].astype(float), P.copy(), confirmed=True,
                    global_ids=np.where(clash, -1, msg.global_ids[born]),
                    births=np.where(clash, t.frame, msg.births[born]),
                    gallery=gallery, gallery_valid=valid, lookups=lookups)
        t.misses[new] = msg.misses[born]
        # appearance_sent stays False: our next message relays the gallery to our own
        # neighbours, which the original announcer need not reach (a line of cameras,
        # a drone linked only to its closest camera).
        return new

    def _share_identity(self, msg: TrackerMessage, keep: np.ndarray, local: np.ndarray
                        ) -> None:
        """Look-up tables and consensus ids of linked pairs (sec. 4.3): record the
        neighbour's id, learn its table, and keep the earliest-born global id, so that
        ids agree once messages have traversed the graph."""
        t, sender = self.tracks, msg.sender
        their_gid, their_birth = msg.global_ids[keep], msg.births[keep]
        for k, nid in zip(local, msg.ids[keep]):
            lut = t.lookup[k]
            lut[sender] = int(nid)
            for cam, lid in msg.lookup.get(int(nid), {}).items():
                if cam != self.camera_id:
                    lut.setdefault(cam, lid)
                else:
                    self._take_back(k, lid)
        older = (their_birth < t.births[local]) | (
            (their_birth == t.births[local]) & (their_gid < t.global_ids[local]))
        # Two trackers of one camera are two people: an id another local tracker holds
        # came through a wrong link (people crossing) and must not spread further.
        older &= ~_held(their_gid, t.global_ids)
        t.global_ids[local[older]] = their_gid[older]
        t.births[local[older]] = their_birth[older]
        t.confirmed[local] = True

    def _take_back(self, k: int, earlier: int) -> None:
        """Tracker ``k`` is linked to a neighbour's whose look-up table names
        ``earlier`` as our tracker of that person.  If an earlier life of this camera
        (before a restart) gave out that id and no tracker here holds it, ``k`` takes it
        back: the restarted camera reports the people it tracked under the ids it had
        (sec. 4.3's tables are what survives the restart, at the neighbours)."""
        t = self.tracks
        if t.issued_here(earlier) or (t.ids == earlier).any():
            return
        before = t.ids[k]
        t.ids[k] = earlier
        t.lookup[k][self.camera_id] = earlier
        self.detection_trackers[self.detection_trackers == before] = earlier

    def estimates(self) -> TrackEstimates:
        return _estimates(self.tracks)


class CentralTracker:
    """The centralized upper bound: one filter fed by every camera's measurements.

    Each camera's frame is associated with the common trackers in turn (a tracker can
    take one detection per camera); unmatched detections start trackers that the next
    cameras can already match.  All information of the frame is then summed and
    applied in one information-filter update (eq. 4-5 with no consensus term).
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(),
                 noise: SensorNoise = SensorNoise(), feature_dim: int = 512,
                 owner: str = "central", camera_noise: Mapping[str, SensorNoise] | None = None):
        """``camera_noise``: a camera's own noise where it is not ``noise`` (a drone's,
        with its pose uncertainty), by camera id."""
        self.noise = noise
        self.camera_noise = dict(camera_noise or {})
        self.tracks = TrackSet(owner, config, feature_dim)
        self.timings = Timings()

    def step(self, frame: int, time: float,
             observations: Mapping[str, tuple[PinholeCamera | CalibratedCamera, np.ndarray,
                                              np.ndarray | None, np.ndarray]]
             ) -> None:
        """One frame: ``observations`` are camera id -> (camera, boxes, depth, features);
        depth None for a calibrated camera without one (ground plane)."""
        timer = self.timings.start()
        t = self.tracks
        t.predict(frame, time)
        timer.lap("filter", len(t))
        contributions = Contributions.empty()
        for camera_id, (camera, boxes, depth, features) in observations.items():
            noise = self.camera_noise.get(camera_id, self.noise)
            meas = frame_measurements(camera, boxes, depth, features, noise)
            own, _, unmatched = t.associate(meas)
            contributions = contributions.concat(own)
            t.birth_from(meas, unmatched)
        timer.lap("association", len(t))
        t.update(contributions)
        timer.lap("filter", len(t))
        t.lifecycle()
        timer.lap("manager", len(t))

    def estimates(self) -> TrackEstimates:
        return _estimates(self.tracks)
