"""One classifying camera's beliefs as it shares them (sec. 5.1): the same core
in `ommatidia run` (bytes handed over in process) and on the mesh (bytes over Zenoh).

A classifying camera (a drone; every static camera of the static baseline) fuses its
logo classifier's outputs into beliefs keyed by its tracker's consensus ids: a
detection's output goes to the tracker the detection went to, under the consensus id
that tracker holds once the frame's neighbour messages are fused.  It then sends its own
evidence as ``BeliefMessage`` bytes and takes its peers' (:class:`BeliefTable` keeps
each sender's latest, so nothing counts twice).  Evidence stays under the consensus id
it was gathered for: a tracker that later takes another id starts that id's evidence
afresh (ids settle within a few frames of a person appearing, long before a belief is
confident).

No transport here: the caller publishes :meth:`SharedBeliefs.observe`'s bytes and feeds
what arrives to :meth:`SharedBeliefs.receive`.  Both may run on different threads (Zenoh
delivers on its own), so the table is behind a lock.
"""

from __future__ import annotations

import threading

import numpy as np

from protocol import BeliefMessage, ProtocolError, decode_belief, encode_belief

from .beliefs import BeliefTable


class SharedBeliefs:
    """The beliefs of classifying camera ``camera_id``, taking evidence only from
    ``peers`` (the other drones, or the static baseline's ring neighbours).

    ``freeze_at``: the belief update rule (see :class:`BeliefTable`)."""

    def __init__(self, camera_id: str, classes: int, peers: list[str],
                 freeze_at: float | None = None):
        if camera_id in peers:
            raise ValueError(f"{camera_id!r} cannot be its own peer: its evidence would "
                             f"count twice")
        self.camera_id, self.peers = camera_id, list(peers)
        self.table = BeliefTable(camera_id, classes, freeze_at)
        self._lock = threading.Lock()

    def observe(self, frame: int, class_probs: np.ndarray, class_observed: np.ndarray,
                tracker) -> bytes:
        """Fuse one frame's classifier outputs (one row per detection, in the order the
        ``tracker`` (a :class:`camera_agent.manager.CameraTracker`) observed them, after
        it fused its neighbours) and return this camera's own evidence to send."""
        ids = tracker.consensus_ids(tracker.detection_trackers)
        seen = np.asarray(class_observed, dtype=bool) & (ids >= 0)
        with self._lock:
            self.table.observe(ids[seen], np.asarray(class_probs)[seen], seen[seen])
            ids, log_evidence = self.table.own_evidence()
        return encode_belief(BeliefMessage(sender=self.camera_id, frame=frame, ids=ids,
                                           log_evidence=log_evidence))

    def receive(self, data: bytes, key_owner: str | None = None,
                max_frame: int | None = None) -> BeliefMessage:
        """Take a peer's evidence; raises :class:`ProtocolError` (and changes nothing)
        for a message that does not decode, comes from no peer or (given the owner of the
        key it came on) from another sender than the key's owner, is for a frame after
        ``max_frame``, or does not fit."""
        msg = decode_belief(data)
        if key_owner is not None and msg.sender != key_owner:
            raise ProtocolError(f"sender {msg.sender!r} published on {key_owner}'s key")
        if max_frame is not None and msg.frame > max_frame:
            raise ProtocolError(f"belief from {msg.sender} for frame {msg.frame}, after the "
                                f"latest this camera takes ({max_frame})")
        if msg.sender not in self.peers:
            raise ProtocolError(f"belief from {msg.sender!r}, not a peer of "
                                f"{self.camera_id} ({', '.join(self.peers) or 'none'})")
        if msg.log_evidence.shape[1] != self.table.classes and len(msg):
            raise ProtocolError(f"belief from {msg.sender}: {msg.log_evidence.shape[1]} "
                                f"classes, this site has {self.table.classes}")
        with self._lock:
            self.table.receive(msg.sender, msg.ids, msg.log_evidence)
        return msg

    def beliefs(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The global beliefs (n, G) of consensus ``ids`` and this camera's latest
        classifier output for each (n, G) (the policy's inputs)."""
        with self._lock:
            return self.table.belief(ids), self.table.latest_observation(ids)
