"""A camera's set of trackers: prediction, local data association, update, lifecycle.

This is the part of one camera's cycle that needs no neighbour (sec. 4.1-4.2); the
distributed tracker manager (``manager.py``) and the centralized filter build on it.
Arrays are structure-of-arrays over trackers so that every step is vectorised.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from . import association as lda
from .kalman import (POSITION, STATE_DIM, VELOCITY, information_form,
                     kalman_consensus_update, predict, process_noise, sum_information,
                     transition_matrix)
from .measurement import Measurements


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker parameters.  Defaults follow the paper's sec. 6.4 where its units are
    usable (tau_aLDA, tau_dDTM, the DTM appearance gate, the gallery of 10) and the
    predecessor tracker (Casao et al. 2021, the paper's ref. for sec. 4) for births after
    2 associations; the rest were chosen
    by measurement on the street sequences (``ommatidia report``).

    The paper's tau_dLDA = 1 and alpha = 700 belong to a distance scale it does not
    state; we gate the Mahalanobis distance in standard deviations instead and take
    alpha = the gate, so s_d spans [0, 1) inside the gate like s_a does and the product
    cost weighs both cues alike.  At 3 sigma (99 % of true pairs for 2 dof) turning
    pedestrians fell out of the gate often enough to fragment tracks; 5 sigma with a
    metric cap keeps them.  Deaths after 30 frames rather than the predecessor's 15:
    groups of walkers hide a person from every camera for several seconds, and the
    appearance gate keeps a long-lost tracker from taking someone else on its return.

    Crowds (the plaza sequences, where the next person stands 0.4-0.9 m away) added
    four rules, each with its reason where it acts: a tracker missed in clear view is
    not reported (``report_clear_misses``, :meth:`TrackSet.reportable`); a neighbour's
    tracker within ``neighbour_birth_clearance_m`` of one of ours is not copied (it is
    the neighbour's second tracker of someone we track, and copying it would pass the
    duplicate round the graph); the manager's gate is also statistical
    (``dtm_gate_sigma``, ``link_break_sigma``: :meth:`CameraTracker._state_distance`);
    and ids pass only through unambiguous links once established
    (:meth:`CameraTracker._agree_on_ids`).  Their values were chosen on the development
    runs (plaza-50 seed 0, plaza-students01 seed 0 over its first 150 frames) and the
    README reports other seeds.
    """

    lda_gate: float = 5.0             # tau_dLDA, Mahalanobis distance in std units
    lda_alpha: float = 5.0            # alpha of eq. (6)
    lda_appearance_gate: float = 0.55  # tau_aLDA (paper)
    lda_geometric_only_gate: float = 3.0  # second pass without appearance (occlusions); 0: none
    lda_max_distance_m: float = 4.0   # metres; bounds the gate of very uncertain trackers
    dtm_gate_m: float = 2.0           # tau_dDTM, metres (paper)
    dtm_velocity_s: float = 1.0       # velocity weight of the manager's distance (s)
    dtm_appearance_gate: float = 1.0  # appearance gate of the manager (paper)
    link_break_m: float = 3.0         # a look-up link whose trackers drift apart is dropped
    dtm_gate_sigma: float = 5.0       # ... and in std units of their difference (4 dof)
    link_break_sigma: float = 8.0     # (see CameraTracker._state_distance)
    gallery_budget: int = 10          # paper
    gallery_every: int = 2            # a new gallery feature every N associations
    confirm_hits: int = 2             # births after 2 detections (predecessor code)
    tentative_max_misses: int = 0     # a tentative tracker missed once is dropped
    max_misses: int = 30              # deaths after 30 frames (7.5 s) without information
    report_max_misses: int = 8        # trackers coasting longer are not reported
    report_clear_misses: int = 2      # ... nor those missed this often in clear view
    accel_std: float = 1.0            # m/s^2, pedestrians turning and avoiding
    shape_std: float = 0.01           # m per frame on z, w, h
    init_velocity_std: float = 1.5    # m/s, a new tracker's velocity is unknown
    max_speed: float = 3.0            # m/s; a neighbour's tracker this fast is not copied
    neighbour_birth_misses: int = 1   # a neighbour's tracker must be this fresh to copy
    neighbour_birth_clearance_m: float = 1.0  # ... and this far from all of ours
    merge_gate: float = 2.0           # confirmed trackers closer than this (Mahalanobis,
    merge_velocity: float = 1.0       # std units), moving alike (m/s) and looking alike
    merge_appearance: float = 0.4     # (gallery cosine distance) are one person
    #: Messages carry tentative trackers too, and a tentative tracker linked to a
    #: neighbour's (the same person detected by two cameras) is confirmed at once, as
    #: two cameras' detections confirm a tracker of the centralized filter in one frame;
    #: a neighbour's tentative tracker that matches none of ours is not copied.  Off,
    #: as in the paper, trackers confirm on their own detections only (see
    #: ``services.replay.REPLAY_TRACKER`` for where it is on).
    announce_tentative: bool = False
    #: Which of a camera's own detections feed galleries: off, boxes that overlap no
    #: other; on, also overlapped boxes that no nearer detection's box covers (the front
    #: person of a group, whose feature is their own).  The geometric-only pass still
    #: treats every overlapped box as one the appearance gate may misjudge.  On gives a crowd's trackers galleries sooner, for the
    #: manager to link neighbours' trackers by, at the price of features from boxes
    #: whose association is less sure (a person passing behind another may be taken
    #: for the one in front).  Measured: with it on, the street sequences (500 frames)
    #: lost IDF1 (collaborative, seeds 0-4: street-busy 95.8 -> 93.5, street-crowd
    #: 88.5 -> 85.3), so it is off here; on the 10-frame MultiviewX crowd, where 45 %
    #: of the boxes overlap another and 17 % have a nearer one over them, it pays (see
    #: ``services.replay.REPLAY_TRACKER``).
    gallery_front_boxes: bool = False
    #: A neighbour's message is fused at the local capture time from its own capture
    #: time (``CameraTracker.fuse``, docs/time.md).  One stamped after the local
    #: capture is normal up to the time a camera takes to process a frame before it
    #: fuses (the message came in meanwhile) plus the clocks' error (NTP on a LAN keeps
    #: devices within a few milliseconds); stamped further ahead than
    #: ``clock_tolerance_s`` it is from a clock a deployment must not have.  One older
    #: than ``retention_s`` describes people who have since walked a metre or more.
    #: Both are refused and counted.
    clock_tolerance_s: float = 0.25
    retention_s: float = 1.0


#: A tracker set's local ids start at LIFE_ID_BLOCK per frame of the first frame it
#: sees, or per tick of its ``life_origin`` (modulo LOCAL_ID_SPACE, below the 32 bits of
#: the local id).  A camera restarted mid-run (a fresh tracker set) so never reissues
#: ids its earlier life gave out, which its neighbours' trackers and look-up tables
#: still hold: a reissued number would be taken for another person's.  A life from
#: frame 0 starts at 1, as before.  Clashing would take a life that created more than
#: LIFE_ID_BLOCK trackers per frame on average, or a tracker alive since
#: LOCAL_ID_SPACE / LIFE_ID_BLOCK frames ago (9.7 days at 10 Hz).
LIFE_ID_BLOCK = 256
LOCAL_ID_SPACE = 2 ** 31


def global_id_base(camera_id: str) -> int:
    """Global (consensus) ids of trackers born at a camera: a 21-bit hash of the camera
    id above the 32-bit local id, so ids are unique across the network without
    coordination and, below 2**53, survive tools that read ids as float64."""
    return (zlib.crc32(camera_id.encode()) & 0x1FFFFF) << 32


@dataclass
class Contributions:
    """Information-form contributions (eq. 3) that refer to local trackers."""

    owners: np.ndarray  # (k,) local tracker index
    u: np.ndarray       # (k, 7)
    U: np.ndarray       # (k, 7, 7)

    @classmethod
    def empty(cls) -> "Contributions":
        return cls(np.zeros(0, dtype=int), np.zeros((0, STATE_DIM)),
                   np.zeros((0, STATE_DIM, STATE_DIM)))

    def concat(self, other: "Contributions") -> "Contributions":
        return Contributions(np.concatenate([self.owners, other.owners]),
                             np.concatenate([self.u, other.u]),
                             np.concatenate([self.U, other.U]))


@dataclass
class TrackSet:
    """Trackers of one camera (or of the centralized filter)."""

    owner: str
    config: TrackerConfig
    feature_dim: int = 512
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    global_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    births: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM)))
    P: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM, STATE_DIM)))
    #: each tracker's estimate at the end of the previous cycle, and when that was (its
    #: birth for a tracker born since): where a neighbour's delayed information is
    #: fused from (:func:`camera_agent.kalman.delayed_information`)
    x_previous: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM)))
    P_previous: np.ndarray = field(
        default_factory=lambda: np.zeros((0, STATE_DIM, STATE_DIM)))
    time_previous: np.ndarray = field(default_factory=lambda: np.zeros(0))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    misses: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    confirmed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    last_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    #: frames in a row the camera had the tracker in clear view and no detection for it
    #: (:func:`camera_agent.measurement.in_clear_view`; not counted while hidden)
    clear_misses: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    gallery: np.ndarray | None = None        # (n, B, D) float32
    gallery_valid: np.ndarray | None = None  # (n, B) bool
    gallery_scores: np.ndarray | None = None  # (n, B)
    gallery_assoc: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    gallery_own: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    appearance_sent: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    lookup: list[dict[str, int]] = field(default_factory=list)
    time: float | None = None
    frame: int = 0
    next_id: int = 1
    first_id: int = 1  # the first local id of this life (see LIFE_ID_BLOCK)
    #: what numbers this life's ids instead of its first frame: for a camera whose
    #: frames count from 0 at every start (a video camera's own clock), a wall-clock tick
    life_origin: int | None = None

    def __post_init__(self) -> None:
        B, D = self.config.gallery_budget, self.feature_dim
        if self.gallery is None:
            self.gallery = np.zeros((0, B, D), dtype=np.float32)
            self.gallery_valid = np.zeros((0, B), dtype=bool)
            self.gallery_scores = np.zeros((0, B))

    def __len__(self) -> int:
        return len(self.ids)

    _PER_TRACK = ("ids", "global_ids", "births", "x", "P", "x_previous", "P_previous",
                  "time_previous", "hits", "misses", "confirmed",
                  "last_frame", "clear_misses", "gallery", "gallery_valid", "gallery_scores",
                  "gallery_assoc", "gallery_own", "appearance_sent")

    # -- membership ------------------------------------------------------------------
    def keep(self, mask: np.ndarray) -> None:
        """Keep only the trackers where ``mask`` is True."""
        for name in self._PER_TRACK:
            setattr(self, name, getattr(self, name)[mask])
        self.lookup = [lut for lut, k in zip(self.lookup, mask) if k]

    def add(self, x: np.ndarray, P: np.ndarray, *, confirmed: bool,
            global_ids: np.ndarray | None = None, births: np.ndarray | None = None,
            gallery: np.ndarray | None = None, gallery_valid: np.ndarray | None = None,
            detected: bool = False,
            lookups: list[dict[str, int]] | None = None) -> np.ndarray:
        """Append trackers; returns their indices.  Unless given (or given as -1), each
        gets a global id of its own, born now.  ``detected``: born from this camera's
        detections this frame (else copies of a neighbour's trackers)."""
        n = len(x)
        B, D = self.config.gallery_budget, self.feature_dim
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        start = len(self)
        new = {
            "ids": ids,
            "global_ids": self._own_ids(ids) if global_ids is None
            else np.where(np.asarray(global_ids) < 0, self._own_ids(ids), global_ids),
            "births": np.full(n, self.frame, dtype=np.int64) if births is None
            else np.asarray(births, dtype=np.int64),
            "x": x, "P": P, "x_previous": x, "P_previous": P,
            "time_previous": np.full(n, self.time if self.time is not None else 0.0),
            "hits": np.ones(n, dtype=np.int64), "misses": np.zeros(n, dtype=np.int64),
            "confirmed": np.full(n, confirmed),
            "last_frame": np.full(n, self.frame if detected else -1, dtype=np.int64),
            "clear_misses": np.zeros(n, dtype=np.int64),
            "gallery": np.zeros((n, B, D), np.float32) if gallery is None else gallery,
            "gallery_valid": np.zeros((n, B), bool) if gallery_valid is None else gallery_valid,
            "gallery_scores": np.zeros((n, B)),
            "gallery_assoc": np.zeros(n, dtype=np.int64),
            "gallery_own": np.zeros(n, dtype=bool),
            "appearance_sent": np.zeros(n, dtype=bool),
        }
        for name in self._PER_TRACK:
            setattr(self, name, np.concatenate([getattr(self, name), new[name]]))
        self.lookup.extend(lookups if lookups is not None else [{} for _ in range(n)])
        for k in range(start, start + n):
            # A neighbour's table may name another of our trackers for this person;
            # this tracker's own entry is always itself.
            self.lookup[k][self.owner] = int(self.ids[k])
        return np.arange(start, start + n)

    def _own_ids(self, ids: np.ndarray) -> np.ndarray:
        return (global_id_base(self.owner) + ids).astype(np.int64)

    def issued_here(self, local_id: int) -> bool:
        """Whether this life gave out ``local_id`` (else an earlier life of the camera
        did, or nobody)."""
        return self.first_id <= local_id < self.next_id

    def fresh_global_ids(self, n: int) -> np.ndarray:
        """``n`` consensus ids of our own that no tracker has held: they take numbers
        from the local id counter, which skips them."""
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        return self._own_ids(ids)

    # -- the cycle -------------------------------------------------------------------
    def predict(self, frame: int, time: float) -> None:
        """Advance every tracker to ``time`` with the constant-velocity model; every
        tracker counts one more miss until something updates it."""
        if self.time is not None and len(self):
            dt = time - self.time
            self.x_previous, self.P_previous = self.x, self.P
            self.time_previous = np.full(len(self), self.time)
            self.x, self.P = predict(self.x, self.P, transition_matrix(dt),
                                     process_noise(dt, self.config.accel_std,
                                                   self.config.shape_std))
        if self.time is None and self.next_id == self.first_id:  # a life's first frame
            origin = frame if self.life_origin is None else self.life_origin
            self.first_id = self.next_id = 1 + (origin * LIFE_ID_BLOCK) % LOCAL_ID_SPACE
        self.time, self.frame = time, frame
        self.misses = self.misses + 1

    def initial_covariance(self, R5: np.ndarray) -> np.ndarray:
        """Covariance of a tracker born from a measurement: R on the cylinder, and an
        uninformative velocity."""
        P = np.zeros((len(R5), STATE_DIM, STATE_DIM))
        P[:, :5, :5] = R5
        P[:, 5, 5] = P[:, 6, 6] = self.config.init_velocity_std ** 2
        return P

    def associate(self, meas: Measurements) -> tuple[Contributions, np.ndarray, np.ndarray]:
        """Local data association (sec. 4.2) of one camera frame with the trackers.

        Confirmed trackers are matched first, tentative ones to what is left (as in the
        predecessor code), each stage by eq. (6)-(9) and the Hungarian algorithm.
        Returns the information-form contributions of the matched measurements (their
        ``owners`` the trackers), the measurement each of them took, and the indices of
        unmatched measurements.  Matched trackers' hits, galleries and last-association
        memory are updated here.
        """
        cfg = self.config
        m = len(meas)
        if m == 0 or len(self) == 0:
            return Contributions.empty(), np.zeros(0, dtype=np.int64), np.arange(m)
        d_m = lda.mahalanobis_xy(self.x[:, POSITION], self.P[:, POSITION, POSITION],
                                 meas.z[:, :2], meas.R[:, :2, :2])
        # A tracker that only follows its neighbours by consensus (eq. 5 moves x̄ but
        # never shrinks P̄) grows a huge covariance; the metric cap keeps its
        # Mahalanobis gate from swallowing detections of people far away.  For such a
        # copy of a neighbour's tracker that came without a gallery, nothing but
        # geometry vouches for a pair, so the cap is the manager's linking distance.
        blank_copy = (self.last_frame < 0) & ~self.gallery_valid.any(axis=1)
        cap = np.where(blank_copy, cfg.dtm_gate_m, cfg.lda_max_distance_m)
        near = lda.euclidean_xy(self.x[:, POSITION], meas.z[:, :2]) < cap[:, None]
        d_m = np.where(near, d_m, np.inf)
        s_d = lda.geometric_similarity(d_m, cfg.lda_alpha, cfg.lda_gate)
        s_a = lda.appearance_similarity(meas.features, self.gallery, self.gallery_valid)
        cost = lda.association_cost(s_d, s_a, d_m < cfg.lda_gate, cfg.lda_appearance_gate,
                                    self.gallery_valid.any(axis=1)[:, None])
        # A second pass on geometry alone (tighter gate) gives confirmed trackers that
        # found nothing the detections the appearance gate refused for a reason other
        # than a different person, rather than letting them start a duplicate: an
        # overlapped box (occlusion mixes its appearance with the occluder's, and even
        # the front one of a group may have been matched to the wrong person), a
        # tracker followed without a gap (the person turned: another view of them), or
        # one whose gallery came from a neighbour.  An isolated detection against the
        # own views of a tracker that lost its person is not overruled: that is how a
        # lost person's tracker would hijack whoever walks past.
        blind = (~meas.isolated[None, :] | ~self.gallery_own[:, None]
                 | (self.misses <= 1)[:, None])
        geometric = np.where((d_m < cfg.lda_geometric_only_gate) & blind, s_d, lda.FORBIDDEN)
        rows_all, cols_all = [], []
        free = np.ones(m, dtype=bool)
        taken = np.zeros(len(self), dtype=bool)
        for stage, stage_cost in ((self.confirmed, cost), (self.confirmed, geometric),
                                  (~self.confirmed, cost)):
            track_idx = np.flatnonzero(stage & ~taken)
            meas_idx = np.flatnonzero(free)
            r, c = lda.assign(stage_cost[np.ix_(track_idx, meas_idx)])
            rows_all.append(track_idx[r])
            cols_all.append(meas_idx[c])
            free[meas_idx[c]] = False
            taken[track_idx[r]] = True
        rows, cols = np.concatenate(rows_all), np.concatenate(cols_all)
        contrib = self._contributions(rows, cols, meas)
        self._remember(rows, cols, meas)
        return contrib, cols, np.flatnonzero(free)

    @staticmethod
    def _contributions(rows: np.ndarray, cols: np.ndarray, meas: Measurements
                       ) -> Contributions:
        """Eq. (3) for matched pairs: the cylinder alone.  The velocity of sec. 4.1
        ("computed with the last data association") is left to the constant-velocity
        model, which gets it from the same successive positions without counting them
        twice (see :mod:`camera_agent.kalman`)."""
        u, U = information_form(meas.z[cols], meas.R[cols])
        return Contributions(rows, u, U)

    def _remember(self, rows: np.ndarray, cols: np.ndarray, meas: Measurements) -> None:
        """Hits, last association and the galleries of eq. (7)-(8) for matched pairs."""
        self.hits[rows] += 1
        self.misses[rows] = 0
        self.last_frame[rows] = self.frame
        clean = self._clean_appearance(meas)[cols]
        rows, cols = rows[clean], cols[clean]
        if len(rows) == 0:
            return
        feats = meas.features[cols]
        self.gallery_scores[rows] = lda.gallery_scores_update(
            self.gallery[rows], self.gallery_valid[rows], self.gallery_scores[rows], feats)
        self.gallery_assoc[rows] += 1
        due = (self.gallery_assoc[rows] - 1) % self.config.gallery_every == 0
        self.add_features(rows[due], feats[due])

    def add_features(self, rows: np.ndarray, feats: np.ndarray) -> None:
        """Put this camera's own features into galleries: an empty slot if any, else in
        place of the lowest-scored component (sec. 4.2)."""
        if len(rows) == 0:
            return
        valid = self.gallery_valid[rows]
        slot_score = np.where(valid, self.gallery_scores[rows], -np.inf)
        slot = np.where(valid.all(axis=1), np.argmin(slot_score, axis=1),
                        np.argmin(valid, axis=1))
        self.gallery[rows, slot] = feats
        self.gallery_valid[rows, slot] = True
        self.gallery_scores[rows, slot] = 0.0
        self.gallery_own[rows] = True

    def birth_from(self, meas: Measurements, idx: np.ndarray) -> np.ndarray:
        """New tentative trackers from unmatched measurements (velocity unknown)."""
        if len(idx) == 0:
            return idx
        z5, R5 = meas.z[idx], meas.R[idx]
        x = np.concatenate([z5, np.zeros((len(idx), 2))], axis=1)
        new = self.add(x, self.initial_covariance(R5), confirmed=False, detected=True)
        clean = self._clean_appearance(meas)[idx]
        self.add_features(new[clean], meas.features[idx][clean])
        return new

    def _clean_appearance(self, meas: Measurements) -> np.ndarray:
        """The measurements whose features may feed galleries (see
        :attr:`TrackerConfig.gallery_front_boxes`)."""
        return meas.unoccluded if self.config.gallery_front_boxes else meas.isolated

    def update(self, contributions: Contributions, disagreement: np.ndarray | None = None
               ) -> None:
        """Eq. (4)-(5) over all trackers: sum the information, correct, and add the
        consensus term; trackers with no information keep their prediction."""
        if len(self) == 0:
            return
        y, S = sum_information(contributions.owners, contributions.u, contributions.U,
                               len(self))
        if disagreement is None:
            disagreement = np.zeros((len(self), STATE_DIM))
        self.x, self.P = kalman_consensus_update(self.x, self.P, y, S, disagreement)
        informed = np.zeros(len(self), dtype=bool)
        informed[contributions.owners[np.abs(contributions.U).sum(axis=(1, 2)) > 0]] = True
        self.misses[informed] = 0

    def confirm(self) -> None:
        """Confirm the trackers with ``confirm_hits`` associations."""
        self.confirmed |= self.hits >= self.config.confirm_hits

    def lifecycle(self, lost: np.ndarray | None = None) -> None:
        """Confirm trackers with enough hits, merge duplicates, drop tentative ones that
        missed, confirmed ones lost for too long (see :class:`TrackerConfig`) and those
        the mask ``lost`` names."""
        cfg = self.config
        self.confirm()
        alive = np.where(self.confirmed, self.misses <= cfg.max_misses,
                         self.misses <= cfg.tentative_max_misses)
        alive &= ~self.duplicates()
        if lost is not None:
            alive &= ~lost
        self.keep(alive)

    def duplicates(self) -> np.ndarray:
        """Mask of confirmed trackers that duplicate an older one.

        One person can end up with two trackers: two cameras' detections of a person
        each taking one (centralized), or a tracker created from a neighbour's whose
        estimate lay outside the manager's gate (distributed).  Both then stay alive on
        different evidence.  A pair whose positions agree within ``merge_gate`` (their
        joint covariance) and whose velocities agree is one person: the younger goes,
        and its look-up table passes to the survivor so the neighbours' links follow.
        People walking side by side also move alike, so their galleries must agree too
        (or, lacking a gallery, their positions within half the gate).
        """
        cfg = self.config
        drop = np.zeros(len(self), dtype=bool)
        idx = np.flatnonzero(self.confirmed)
        if len(idx) < 2:
            return drop
        # Cheap tests first (velocity, a generous metric bound), Mahalanobis on the rest.
        xy, cov = self.x[idx, POSITION], self.P[idx, POSITION, POSITION]
        dv = lda.euclidean_xy(self.x[idx, VELOCITY], self.x[idx, VELOCITY])
        near = (dv < cfg.merge_velocity) & (lda.euclidean_xy(xy, xy) < cfg.lda_max_distance_m)
        a_all, b_all = np.nonzero(np.triu(near, k=1))
        diff = xy[b_all] - xy[a_all]
        joint = cov[a_all] + cov[b_all]
        d = np.sqrt(np.einsum("ki,ki->k", diff, np.linalg.solve(joint, diff[..., None])[..., 0]))
        for a, b, dist in zip(a_all[d < cfg.merge_gate], b_all[d < cfg.merge_gate],
                              d[d < cfg.merge_gate]):
            if not self._look_alike(idx[a], idx[b], dist):
                continue
            keep, go = (idx[a], idx[b]) if self.ids[idx[a]] < self.ids[idx[b]] else (idx[b], idx[a])
            if drop[keep] or drop[go]:
                continue
            drop[go] = True
            for cam, lid in self.lookup[go].items():
                self.lookup[keep].setdefault(cam, lid)
            self.misses[keep] = min(self.misses[keep], self.misses[go])
        return drop

    def _look_alike(self, a: int, b: int, position_distance: float) -> bool:
        va, vb = self.gallery_valid[a], self.gallery_valid[b]
        if not (va.any() and vb.any()):
            return position_distance < 0.5 * self.config.merge_gate
        d = lda.cosine_distances(self.gallery[a][va], self.gallery[b][vb][None],
                                 np.ones((1, int(vb.sum())), bool))
        return float(d.min()) < self.config.merge_appearance

    def note_view(self, matched: np.ndarray, clear: np.ndarray) -> None:
        """After a frame's association: trackers ``matched`` (mask) by a detection start
        over, the others in ``clear`` view (mask) count one more clear miss."""
        self.clear_misses = np.where(matched, 0, self.clear_misses + clear)

    def reportable(self) -> np.ndarray:
        """Indices of the trackers a camera reports as its output: confirmed, within
        the report window, not missed ``report_clear_misses`` frames running where the
        camera would have seen the person whole (the person has gone: reporting the
        tracker as it coasts on would show a person walking off where nobody is), and,
        if confirmed on one detection alone (``confirm_hits``
        1: one hit, no neighbour's tracker linked), only in the frame of it.  Coasting,
        such a tracker is one unconfirmed sighting, and a false detection would be
        reported twice."""
        # coasting on one detection of its own (copies start at last_frame -1)
        lone = (self.hits == 1) & (self.last_frame >= 0) & (self.misses > 0)
        lone[lone] = [len(self.lookup[k]) == 1 for k in np.flatnonzero(lone)]
        return np.flatnonzero(self.confirmed & (self.misses <= self.config.report_max_misses)
                              & (self.clear_misses < self.config.report_clear_misses) & ~lone)

    def measured_recently(self, idx: np.ndarray) -> np.ndarray:
        """Whether this camera's own detections updated each of trackers ``idx`` within
        the report window (``report_max_misses`` frames), rather than only its
        neighbours' messages."""
        last = self.last_frame[idx]
        return (last >= 0) & (self.frame - last <= self.config.report_max_misses)
