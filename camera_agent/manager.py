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
from .kalman import (POSITION, STATE_DIM, VELOCITY, delayed_information,
                     measurement_from_information, predict, process_noise, sum_information,
                     transition_matrix)
from .measurement import SensorNoise, frame_measurements, in_clear_view
from .tracks import Contributions, TrackerConfig, TrackSet

#: Prior covariance of a tracker created from a neighbour's (whose P is not sent,
#: sec. 4.3): a metre on the ground, the usual person-size spread, unknown velocity.
NEIGHBOUR_PRIOR_STD = np.array([1.0, 1.0, 0.2, 0.2, 0.3, 1.5, 1.5])
#: A link passes a consensus id only when its trackers are closer than this fraction
#: of the distance to the nearest other candidate (see CameraTracker._unambiguous).
IDENTITY_MARGIN = 0.5
#: What a link the look-up tables already hold costs per unit of the manager's
#: distance, against 1 for a new link (see CameraTracker._link_cost).
LINK_CONTINUITY = 0.5


@dataclass(frozen=True)
class TrackEstimates:
    """What a tracker reports: its confirmed, recently supported trackers."""

    ids: np.ndarray         # (n,) local ids
    global_ids: np.ndarray  # (n,) consensus ids
    x: np.ndarray           # (n, 7)
    P: np.ndarray           # (n, 7, 7)
    measured: np.ndarray    # (n,) bool: the camera's own detections updated it lately

    def predicted(self, dt: float, config: TrackerConfig) -> "TrackEstimates":
        """The estimates ``dt`` seconds after their capture time, by the trackers' own
        motion model: what a consumer of a camera's estimates (the evaluator, a drone's
        policy) reads at an instant that is not the camera's capture instant."""
        if dt == 0 or len(self.ids) == 0:
            return self
        x, P = predict(self.x, self.P, transition_matrix(dt),
                       process_noise(abs(dt), config.accel_std, config.shape_std))
        return TrackEstimates(self.ids, self.global_ids, x, P, self.measured)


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


def _mask(indices: np.ndarray, n: int) -> np.ndarray:
    """Boolean mask of length ``n``, True at ``indices``."""
    mask = np.zeros(n, dtype=bool)
    mask[indices] = True
    return mask


def _within(distance: np.ndarray, sigmas: np.ndarray, sigma_gate: float) -> np.ndarray:
    """``distance`` where the pair differs by at most ``sigma_gate`` standard
    deviations, infinite elsewhere (the manager's statistical bound)."""
    return np.where(sigmas <= sigma_gate, distance, np.inf)


def refused_summary(refused: Mapping[str, Mapping[str, int]]) -> str:
    """Refused neighbour messages (:attr:`CameraTracker.refused`) as one line, such as
    "cam2 3 stale, cam3 1 future"; '' when none were."""
    return ", ".join(f"{sender} {n} {why}" for sender, reasons in sorted(refused.items())
                     for why, n in sorted(reasons.items()) if n)


def _estimates(tracks: TrackSet) -> TrackEstimates:
    idx = tracks.reportable()
    return TrackEstimates(tracks.ids[idx].copy(), tracks.global_ids[idx].copy(),
                          tracks.x[idx].copy(), tracks.P[idx].copy(),
                          tracks.measured_recently(idx))


class CameraTracker:
    """One camera's distributed tracker (static camera, or a drone's camera)."""

    def __init__(self, camera_id: str, config: TrackerConfig = TrackerConfig(),
                 noise: SensorNoise = SensorNoise(), feature_dim: int = 512,
                 life_origin: int | None = None, align_time: bool = True):
        """``life_origin``: see :attr:`TrackSet.life_origin` (None: the first frame).
        ``align_time`` False fuses every neighbour's message as if captured now, as
        fusion did before messages were time-aligned: for measuring what the
        alignment buys (``ommatidia bench --realtime``), never for deployment."""
        self.camera_id = camera_id
        self.noise = noise
        self.tracks = TrackSet(camera_id, config, feature_dim, life_origin=life_origin)
        self.timings = Timings()
        self._own = Contributions.empty()
        self._heard: dict[str, int] = {}  # neighbour -> the last frame it was heard
        self.align_time = align_time
        self._fused_stamp: dict[str, float] = {}  # neighbour -> its newest fused stamp
        #: neighbour -> reason -> messages refused (see :meth:`fuse`)
        self.refused: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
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
        self.tracks.note_view(_mask(self._own.owners, len(self.tracks)),
                              in_clear_view(camera, self.tracks.x, meas.z))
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
        (eq. 4-5) with the neighbours' messages that arrived since the last cycle
        (none: single view), each fused at this camera's capture time.

        Every message carries its capture time (``stamp``, in the time base all devices
        share, docs/time.md).  Its predictions are brought to the local capture time
        with the motion model, so that the manager links and the consensus term (eq. 5)
        compares priors of one instant, and its information is fused as a delayed
        measurement (:func:`camera_agent.kalman.delayed_information`).  A sender's
        newest message makes the links, ids and consensus term; an older one that came
        in the same cycle (a neighbour capturing faster than we do) adds its
        information through the same links.  Messages stamped further ahead than the
        clocks may differ, older than the retention window, or not newer than one
        already fused from their sender are refused and counted in :attr:`refused`:
        none is ever fused as current, and none moves a tracker back in time."""
        timer = self.timings.start()
        t = self.tracks
        contributions = self._own
        linked: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        newest, earlier = self._admit(messages)
        self._reannounce_to(set(newest))
        lost: list[np.ndarray] = []
        claims: list[tuple[TrackerMessage, np.ndarray, np.ndarray]] = []
        for sender, (msg, lag) in newest.items():
            if len(msg.ids) == 0:
                continue
            link = self._link(msg, lost)
            for heard, heard_lag in earlier.get(sender, []):
                rows, local = self._rows_linked(heard, msg, link)
                contributions = contributions.concat(self._information_at_now(
                    local, heard.info_vectors[rows], heard.info_matrices[rows],
                    heard.stamp, heard_lag)[0])
            keep = np.flatnonzero(link >= 0)
            local = link[keep]
            own, agree = self._information_at_now(local, msg.info_vectors[keep],
                                                  msg.info_matrices[keep], msg.stamp, lag)
            contributions = contributions.concat(own)
            self._share_identity(msg, keep, local)
            claims.append((msg, keep, local))
            self._learn_appearance(msg, keep, local)
            linked.append((local, agree, msg.predictions[keep].astype(float), msg.misses[keep]))
        self._agree_on_ids(claims)
        timer.lap("manager", len(t))
        disagreement = np.zeros((len(t), STATE_DIM))
        for local, agree, x_c, _ in linked:
            np.add.at(disagreement, local[agree], x_c[agree] - t.x[local[agree]])
        t.update(contributions, disagreement)
        timer.lap("filter", len(t))
        # A tracker stays alive while any neighbour still measures the person: the
        # support travels hop by hop along the graph.
        for local, _, _, misses in linked:
            np.minimum.at(t.misses, local, misses)
        t.lifecycle(_held(t.ids, np.concatenate(lost)) if lost else None)
        self._own = Contributions.empty()
        timer.lap("manager", len(t))

    def _admit(self, messages: Iterable[TrackerMessage]
               ) -> tuple[dict[str, tuple[TrackerMessage, float]],
                          dict[str, list[tuple[TrackerMessage, float]]]]:
        """The messages to fuse, with how long before the local capture time each was
        captured (its lag, seconds): each sender's newest, its predictions brought to
        the local capture time, and the sender's earlier ones of this cycle (oldest
        first).  Refused ones are counted by sender and reason (see :meth:`fuse`)."""
        cfg, now = self.config, self.tracks.time or 0.0
        newest: dict[str, tuple[TrackerMessage, float]] = {}
        earlier: dict[str, list[tuple[TrackerMessage, float]]] = defaultdict(list)
        for msg in sorted((m for m in messages if m.sender != self.camera_id),
                          key=lambda m: (m.sender, m.stamp)):
            age, lag = now - msg.stamp, self._lag(msg)
            if age < -cfg.clock_tolerance_s:
                reason = "future"
            elif age > cfg.retention_s:
                reason = "stale"
            elif msg.stamp <= self._fused_stamp.get(msg.sender, -np.inf):
                reason = "out of order"
            else:
                self._fused_stamp[msg.sender] = msg.stamp
                if msg.sender in newest:
                    earlier[msg.sender].append(newest[msg.sender])
                newest[msg.sender] = (msg, lag)
                continue
            self.refused[msg.sender][reason] += 1
        for sender, (msg, lag) in newest.items():
            if lag != 0 and len(msg.ids):
                x = msg.predictions.astype(float) @ transition_matrix(lag).T
                newest[sender] = (msg.model_copy(update={"predictions": x}), lag)
        return newest, earlier

    @staticmethod
    def _rows_linked(heard: TrackerMessage, newest: TrackerMessage, link: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The rows of ``heard`` (an earlier message of the sender of ``newest``) whose
        trackers the sender's newest message linked, and the local trackers they are
        linked to."""
        same = heard.ids[:, None] == newest.ids[None, :]
        rows, cols = np.nonzero(same)
        kept = link[cols] >= 0
        return rows[kept], link[cols[kept]]

    def _information_at_now(self, local: np.ndarray, u: np.ndarray, U: np.ndarray,
                            stamp: float, lag: float) -> tuple[Contributions, np.ndarray]:
        """A neighbour's information (eq. 3) for our linked trackers ``local``, measured
        ``lag`` seconds before the local capture time: gated as our own detections
        are (:meth:`_information_agrees`), then fused as a delayed measurement.  Also
        which of ``local`` passed the gate."""
        u, U = u.astype(float), U.astype(float)
        agree = self._information_agrees(local, u, U, lag)
        local, u, U = local[agree], u[agree], U[agree]
        if lag != 0 and len(local):
            t, cfg = self.tracks, self.config
            u, U = delayed_information(u, U, t.x_previous[local], t.P_previous[local],
                                       stamp - t.time_previous[local],
                                       np.full(len(local), lag), cfg.accel_std, cfg.shape_std)
        return Contributions(local, u, U), agree

    def _information_agrees(self, local: np.ndarray, u: np.ndarray, U: np.ndarray,
                            lag: float = 0.0) -> np.ndarray:
        """Which of a neighbour's contributions (eq. 3) to our linked trackers ``local``
        pass the gate our own detections pass (eq. 6: ``lda_gate`` standard deviations
        of P + R); contributions without information (the neighbour did not measure
        the person) pass, their consensus term being all they bring.

        A link is made on predictions alone (sec. 4.3) and in a crowd it can join our
        tracker of one person to the neighbour's of the person beside them; fusing that
        neighbour's detection with full weight would pull ours onto the wrong person,
        and our next association with it.  The neighbour's information is its detection
        with the detection's own covariance, so it can be checked as ours are: a
        contribution that fails is left out of this frame's update (eq. 4) and
        consensus (eq. 5), and the link stands for the ids.  Information measured
        ``lag`` seconds ago is compared with where our tracker was then."""
        z, R, informed = measurement_from_information(u, U)
        agree = np.ones(len(local), dtype=bool)
        if informed.any():
            k = local[informed]
            x = self.tracks.x[k]
            diff = z[informed, :2] - (x[:, POSITION] - lag * x[:, VELOCITY])
            cov = self.tracks.P[k][:, :2, :2] + R[informed, :2, :2]
            agree[informed] = lda.mahalanobis(diff, cov) < self.config.lda_gate
        return agree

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
        x_c = msg.predictions.astype(float)
        if len(t):
            r, c = lda.assign(self._link_cost(msg, x_c))
            link[c] = r
            # an entry naming a tracker the sender still has that the assignment gave
            # to another of ours is stale (linked ones are rewritten by _share_identity)
            present = {int(i) for i in msg.ids}
            for k in np.setdiff1d(np.arange(len(t)), r):
                if t.lookup[k].get(sender) in present:
                    del t.lookup[k][sender]
        lost.append(self._release_stale_ids(msg, link))
        # Births from neighbours' confirmed trackers that match none of ours.
        speed = np.linalg.norm(x_c[:, 5:7], axis=1)
        clear = np.ones(n_c, dtype=bool)
        if len(t):
            clear = lda.euclidean_xy(x_c[:, POSITION], t.x[:, POSITION]).min(axis=1) \
                > cfg.neighbour_birth_clearance_m
        born = np.flatnonzero((link < 0) & msg.confirmed & (speed <= cfg.max_speed)
                              & (msg.misses <= cfg.neighbour_birth_misses) & clear)
        if len(born):
            link[born] = self._birth_from_neighbour(msg, born)
        return link

    def _link_cost(self, msg: TrackerMessage, x_c: np.ndarray) -> np.ndarray:
        """The manager's cost (n local, m neighbour's trackers) for one assignment of
        all pairs (sec. 4.3).

        Pairs the look-up tables link (ours naming their tracker, or theirs naming
        ours) stay linkable out to ``link_break_m`` / ``link_break_sigma`` and cost
        ``LINK_CONTINUITY`` of their distance, appearance aside: a link once made is
        kept while it is as good as the alternatives, so ids do not flicker.  Every
        other pair is gated by ``dtm_gate_m`` / ``dtm_gate_sigma`` and costs eq. (6)
        times eq. (9), as a new link does.  Taking the tables as candidates rather than
        as facts is what lets a crowd recover from a wrong link: in a group the wrong
        person's tracker stays within any break distance for as long as they walk
        together, while one assignment over all pairs gives the neighbour's tracker to
        the one of ours that is nearest, and the stale entry is dropped."""
        t, cfg, me, sender = self.tracks, self.config, self.camera_id, msg.sender
        n, m = len(t), len(msg.ids)
        everyone = np.arange(n)
        position = {int(i): j for j, i in enumerate(msg.ids)}
        local_of = {int(i): k for k, i in enumerate(t.ids)}
        known = np.zeros((n, m), dtype=bool)
        for k, lut in enumerate(t.lookup):
            j = position.get(lut.get(sender, -1))
            if j is not None:
                known[k, j] = True
        for j, nid in enumerate(msg.ids):
            k = local_of.get(msg.lookup.get(int(nid), {}).get(me, -1))
            if k is not None:
                known[k, j] = True
        metric, sigmas = self._state_distance(everyone, x_c, self._lag(msg))
        dist = _within(metric, sigmas, cfg.dtm_gate_sigma)
        s_d = lda.geometric_similarity(dist, cfg.dtm_gate_m, cfg.dtm_gate_m)
        s_a, seen = self._neighbour_appearance(msg, np.arange(m), everyone)
        cost = lda.association_cost(s_d, s_a, dist < cfg.dtm_gate_m,
                                    cfg.dtm_appearance_gate + 1e-9, seen)
        kept = _within(metric, sigmas, cfg.link_break_sigma)
        keep_ok = known & (kept <= cfg.link_break_m)
        return np.where(keep_ok, LINK_CONTINUITY * kept / cfg.dtm_gate_m, cost)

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
        apart = _within(*self._state_distance(s, msg.predictions[j].astype(float),
                                              self._lag(msg)),
                        self.config.link_break_sigma)
        stale = ((link[j] != s) & (t.misses[s] > msg.misses[j])
                 & (np.diagonal(apart) > self.config.link_break_m))
        s = np.unique(s[stale])
        t.global_ids[s] = t.fresh_global_ids(len(s))
        t.births[s] = t.frame
        return t.ids[s].copy()

    def _lag(self, msg: TrackerMessage) -> float:
        """How long before the local capture ``msg`` was captured (0 unaligned)."""
        return (self.tracks.time or 0.0) - msg.stamp if self.align_time else 0.0

    def _state_distance(self, local: np.ndarray, b: np.ndarray, lag: float = 0.0
                        ) -> tuple[np.ndarray, np.ndarray]:
        """The manager's Euclidean distance (sec. 4.3), in metres, between our trackers
        ``local`` (n indices) and a neighbour's states (m, 7): ground position plus
        velocity times ``dtm_velocity_s``; and by how many standard deviations each pair
        differs (both (n, m); :func:`_within` gates the one by the other).

        The velocity term: people crossing each other are close in position but not in
        velocity; without it their trackers get linked (and their ids merged) as they
        pass.  The statistical bound: a metric gate is as wide in a dense crowd, where
        the next person stands 0.4-0.9 m away, as in an open street, and there it links
        trackers of neighbouring people.  The neighbour's covariance is not sent
        (sec. 4.3), so the difference is taken to have twice ours (position and
        velocity, 4 dof): its trackers fused much of the same information, so this
        over-states the spread and the gate errs wide.  A neighbour's state captured
        ``lag`` seconds earlier and brought to now by the motion model has that
        covariance predicted over the lag (F P F^T + Q).  A copy of a neighbour's
        tracker has the wide prior ``NEIGHBOUR_PRIOR_STD`` and is gated by the metres
        alone."""
        t = self.tracks
        a = t.x[local]
        pos = lda.euclidean_xy(a[:, POSITION], b[:, POSITION])
        vel = lda.euclidean_xy(a[:, VELOCITY], b[:, VELOCITY])
        metric = np.hypot(pos, self.config.dtm_velocity_s * vel)
        block = [0, 1, 5, 6]  # POSITION and VELOCITY
        P = t.P[local]
        theirs = P if lag == 0 else predict(
            np.zeros((len(local), STATE_DIM)), P, transition_matrix(lag),
            process_noise(abs(lag), self.config.accel_std, self.config.shape_std))[1]
        S = (P + theirs)[:, block][:, :, block] if len(local) else np.zeros((0, 4, 4))
        diff = b[None, :, block] - a[:, None, block]
        return metric, lda.mahalanobis(diff, S[:, None])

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
        """Look-up tables of linked pairs (sec. 4.3): record the neighbour's id and
        learn its table; the ids are agreed once every message is in
        (:meth:`_agree_on_ids`)."""
        t, sender = self.tracks, msg.sender
        for k, nid in zip(local, msg.ids[keep]):
            lut = t.lookup[k]
            lut[sender] = int(nid)
            for cam, lid in msg.lookup.get(int(nid), {}).items():
                if cam != self.camera_id:
                    lut.setdefault(cam, lid)
                else:
                    self._take_back(k, lid)
        t.confirmed[local] = True

    def _agree_on_ids(self, claims: list[tuple[TrackerMessage, np.ndarray, np.ndarray]]
                      ) -> None:
        """Consensus ids of this frame's linked pairs (sec. 4.3; ``claims``: each
        message with its linked trackers ``keep`` and our ``local`` ones): keep the
        earliest-born global id, so that ids agree once messages have traversed the
        graph.  Two trackers of one camera are two people, so an id another local
        tracker holds is not taken: it came through a wrong link and must not spread.
        A tracker whose id a neighbour's linked tracker already shares (its id is
        established) takes another only through an unambiguous link
        (:meth:`_unambiguous`): in a crowd the oldest ids would otherwise travel from
        person to person through the links that join neighbouring people."""
        t = self.tracks
        established = np.zeros(len(t), dtype=bool)
        for msg, keep, local in claims:
            established[local[msg.global_ids[keep] == t.global_ids[local]]] = True
        for msg, keep, local in claims:
            their_gid, their_birth = msg.global_ids[keep], msg.births[keep]
            older = (their_birth < t.births[local]) | (
                (their_birth == t.births[local]) & (their_gid < t.global_ids[local]))
            older &= ~_held(their_gid, t.global_ids)
            older &= self._unambiguous(msg, keep, local) | ~established[local]
            t.global_ids[local[older]] = their_gid[older]
            t.births[local[older]] = their_birth[older]

    def _unambiguous(self, msg: TrackerMessage, keep: np.ndarray, local: np.ndarray
                     ) -> np.ndarray:
        """Which linked pairs (the neighbour's trackers ``keep``, ours ``local``) are
        unambiguous enough to pass a consensus id: each is the other's nearest by a
        clear margin, closer than ``IDENTITY_MARGIN`` times the distance from either to
        the runner-up on the other side.

        In a crowd the next person stands 0.4-0.9 m away, as close as two cameras'
        trackers of one person often are, and a link between neighbouring people's
        trackers is made as easily as a right one.  Information fused through such a
        link is checked (:meth:`_information_agrees`) and the link is revised by the
        next assignment, but an id passed through it stays: the wrong person carries
        it at the neighbour, the id can no longer reach its own person there (an id
        is held once per camera), and both people are reported twice.  So ids pass
        only where geometry leaves no doubt; an ambiguous pair keeps its ids until the
        people move apart or another link carries the id."""
        t = self.tracks
        mine, theirs = t.x[:, POSITION], msg.predictions[:, POSITION].astype(float)
        pair = np.linalg.norm(mine[local] - theirs[keep], axis=1)
        to_mine = lda.euclidean_xy(theirs[keep], mine)        # (k, n)
        to_mine[np.arange(len(keep)), local] = np.inf
        to_theirs = lda.euclidean_xy(mine[local], theirs)     # (k, m)
        to_theirs[np.arange(len(keep)), keep] = np.inf
        runner_up = np.minimum(to_mine.min(axis=1, initial=np.inf),
                               to_theirs.min(axis=1, initial=np.inf))
        return pair < IDENTITY_MARGIN * runner_up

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
        clear = np.zeros(len(t), dtype=bool)
        for camera_id, (camera, boxes, depth, features) in observations.items():
            noise = self.camera_noise.get(camera_id, self.noise)
            meas = frame_measurements(camera, boxes, depth, features, noise)
            own, _, unmatched = t.associate(meas)
            contributions = contributions.concat(own)
            # a clear view counts for the trackers there before this camera's births
            clear[:len(t)] |= in_clear_view(camera, t.x, meas.z)[:len(clear)]
            t.birth_from(meas, unmatched)
            clear = np.concatenate([clear, np.zeros(len(t) - len(clear), dtype=bool)])
        t.note_view(_mask(contributions.owners, len(t)), clear)
        timer.lap("association", len(t))
        t.update(contributions)
        timer.lap("filter", len(t))
        t.lifecycle()
        timer.lap("manager", len(t))

    def estimates(self) -> TrackEstimates:
        return _estimates(self.tracks)
