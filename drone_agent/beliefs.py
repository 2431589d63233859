"""Class beliefs of the tracked people: conflation (paper eq. (10)) and its sharing.

A drone's classifier gives, per observation of a target, a probability vector ``p`` over
the ``G`` logo classes.  Eq. (10) fuses them into a belief ``b`` by conflation,
``b <- b o p / (b . p)``, from the uniform prior.  Conflation is a normalised product, so
it is associative and commutative: the belief from every drone's observations is the
product of each drone's own evidence (the product of its own ``p``), whatever the order.

:class:`BeliefTable` shares evidence, not beliefs.  Each drone sends its own evidence
(log of the normalised product of its own observations) and keeps the latest from every
other drone; the global belief is the conflation of the uniform prior with each drone's
evidence exactly once.  Fusing received beliefs instead would count a drone's evidence
again each time it came back through a neighbour.
"""

from __future__ import annotations

import numpy as np

#: The related work: a person counts as classified when its belief's largest entry exceeds this.
CLASSIFIED_THRESHOLD = 0.95


def _check_probabilities(probs: np.ndarray, name: str) -> np.ndarray:
    probs = np.asarray(probs, dtype=float)
    if probs.ndim < 1 or probs.shape[-1] < 2:
        raise ValueError(f"{name} need a last axis of at least 2 classes, got shape "
                         f"{probs.shape}")
    if not np.all(np.isfinite(probs) & (probs >= 0)):
        raise ValueError(f"{name} must be finite and >= 0")
    return probs


def conflate(beliefs: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """Eq. (10), conflation: ``b o p / (b . p)`` over the last axis (broadcasting).

    Raises ValueError where ``b . p = 0``: a belief and an observation that rule out
    each other's classes have no conflation.
    """
    beliefs = _check_probabilities(beliefs, "beliefs")
    observations = _check_probabilities(observations, "observations")
    if beliefs.shape[-1] != observations.shape[-1]:
        raise ValueError(f"beliefs have {beliefs.shape[-1]} classes, observations "
                         f"{observations.shape[-1]}")
    product = beliefs * observations
    agreement = product.sum(axis=-1, keepdims=True)
    if np.any(agreement <= 0):
        raise ValueError("a belief and an observation give no class a positive probability "
                         "together (b . p = 0)")
    return product / agreement


def normalised_log(log_evidence: np.ndarray) -> np.ndarray:
    """Shift log evidence (..., G) so each row's exponentials sum to 1 (log-sum-exp 0):
    the log of the distribution it stands for, bounded however long it accumulates."""
    peak = log_evidence.max(axis=-1, keepdims=True)
    return log_evidence - (peak + np.log(np.exp(log_evidence - peak).sum(axis=-1,
                                                                         keepdims=True)))


def belief_from_log(log_evidence: np.ndarray) -> np.ndarray:
    """Eq. (10) from the uniform prior, given the summed log evidence (..., G): the
    softmax, which is the normalised product of the observations."""
    return np.exp(normalised_log(log_evidence))


def conflate_all(observations: np.ndarray) -> np.ndarray:
    """Eq. (10) applied to ``k`` observations (k, ..., G) in turn from the uniform prior.

    By associativity this is the normalised product of the observations.  It is computed
    as the softmax of the summed logs: a product of many small probabilities underflows
    to 0 in linear space, a sum of logs does not.  ``k = 0`` gives the uniform prior.
    """
    observations = _check_probabilities(observations, "observations")
    if observations.ndim < 2:
        raise ValueError(f"observations need shape (k, ..., G), got {observations.shape}")
    with np.errstate(divide="ignore"):
        summed = np.log(observations).sum(axis=0)
    if not np.all(np.isfinite(summed).any(axis=-1)):
        raise ValueError("the observations give no class a positive probability together")
    return belief_from_log(summed)


class _EvidenceRows:
    """Log evidence (n, G) by int64 id, ids kept sorted for vectorised look-up."""

    def __init__(self, classes: int):
        self.ids = np.zeros(0, dtype=np.int64)
        self.log = np.zeros((0, classes))

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """Rows for ``ids``; an id not held has no evidence (zeros: the uniform)."""
        out = np.zeros((len(ids), self.log.shape[1]))
        if len(self.ids):
            at = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
            held = self.ids[at] == ids
            out[held] = self.log[at[held]]
        return out

    def put(self, ids: np.ndarray, log_rows: np.ndarray) -> None:
        """Set the rows of ``ids`` (unique), adding ids not held yet."""
        merged = np.union1d(self.ids, ids)
        log = np.zeros((len(merged), self.log.shape[1]))
        log[np.searchsorted(merged, self.ids)] = self.log
        log[np.searchsorted(merged, ids)] = log_rows
        self.ids, self.log = merged, log


def _check_ids(ids: np.ndarray) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.ndim != 1 or not (np.issubdtype(ids.dtype, np.integer) or ids.size == 0):
        raise ValueError(f"ids must be a 1-d integer array, got shape {ids.shape} dtype "
                         f"{ids.dtype}")
    return ids.astype(np.int64)


class BeliefTable:
    """One drone's class beliefs of the tracked people, by tracker consensus id.

    Holds this drone's own evidence per id (the conflation of its own observations, as
    normalised log probabilities) and the latest evidence received from each other
    drone.  The global belief is the conflation of the uniform prior with every drone's
    evidence once; the sum is taken in sorted drone-id order, so two drones holding the
    same evidence compute bit-identical beliefs.

    ``freeze_at``: the update rule of the active-classification work (Serra-Gomez et
    al. 2023) fuses an observation only while the belief's maximum is below 0.95; ``freeze_at=0.95`` does
    that, ``None`` (the paper's eq. (10) as written) keeps updating.  Both are
    measured (README).  The test is on the global belief before each call to :meth:`observe`
    (the belief the drone acts on).  Freezing stops only this drone's own evidence: what
    other drones send is still fused, so every drone keeps the same global belief.
    """

    def __init__(self, drone_id: str, classes: int, freeze_at: float | None = None):
        if classes < 2:
            raise ValueError(f"classes must be >= 2, got {classes}")
        if freeze_at is not None and not 1.0 / classes < freeze_at <= 1.0:
            raise ValueError(f"freeze_at must lie in (1/classes, 1], got {freeze_at}")
        self.drone_id, self.classes, self.freeze_at = drone_id, classes, freeze_at
        self._evidence: dict[str, _EvidenceRows] = {drone_id: _EvidenceRows(classes)}
        self._latest = _EvidenceRows(classes)  # this drone's latest output per id

    def _check_rows(self, ids: np.ndarray, rows: np.ndarray, name: str) -> np.ndarray:
        rows = np.asarray(rows, dtype=float)
        if rows.shape != (len(ids), self.classes):
            raise ValueError(f"{name} must have shape ({len(ids)}, {self.classes}), got "
                             f"{rows.shape}")
        return rows

    def observe(self, ids: np.ndarray, probs: np.ndarray, observed: np.ndarray) -> None:
        """Fuse this drone's classifier outputs ``probs`` (n, G) of targets ``ids`` (n,)
        into its own evidence, where ``observed`` (n,) says the classifier saw the target.

        Several observations of one id in one call are all fused.  Probabilities must be
        > 0: a zero would rule a class out for good, and the classifier's softmax never
        gives one.
        """
        ids = _check_ids(ids)
        probs = self._check_rows(ids, probs, "probs")
        observed = np.asarray(observed, dtype=bool)
        if observed.shape != ids.shape:
            raise ValueError(f"observed must have shape {ids.shape}, got {observed.shape}")
        if not np.all(np.isfinite(probs[observed]) & (probs[observed] > 0)):
            raise ValueError("observed probs must be finite and > 0")
        # the latest output per id (the last of several in this call), frozen or not
        seen = np.flatnonzero(observed)[::-1]
        latest_ids, first = np.unique(ids[seen], return_index=True)
        self._latest.put(latest_ids, normalised_log(np.log(probs[seen[first]])))
        if self.freeze_at is not None:
            observed = observed & (self.belief(ids).max(axis=1) < self.freeze_at)
        ids, log_probs = ids[observed], np.log(probs[observed])
        targets, slot = np.unique(ids, return_inverse=True)
        summed = np.zeros((len(targets), self.classes))
        np.add.at(summed, slot, log_probs)
        own = self._evidence[self.drone_id]
        own.put(targets, normalised_log(own.rows(targets) + summed))

    def own_evidence(self) -> tuple[np.ndarray, np.ndarray]:
        """What to send the other drones: ids (n,) and this drone's own log evidence
        (n, G), copies."""
        own = self._evidence[self.drone_id]
        return own.ids.copy(), own.log.copy()

    def receive(self, drone_id: str, ids: np.ndarray, log_evidence: np.ndarray) -> None:
        """Take another drone's own evidence (from its :meth:`own_evidence`).

        Each row is that drone's whole evidence for the id, so it replaces what was held
        for that id; ids the message leaves out keep their earlier rows, so full and
        partial messages both work.  Messages are assumed to arrive in the order sent.
        """
        if drone_id == self.drone_id:
            raise ValueError(f"drone {drone_id!r} cannot receive its own evidence: it "
                             f"would count twice")
        ids = _check_ids(ids)
        log_evidence = self._check_rows(ids, log_evidence, "log_evidence")
        if len(np.unique(ids)) != len(ids):
            raise ValueError("ids in one message must be unique")
        if not np.all(np.isfinite(log_evidence)):
            raise ValueError("log_evidence must be finite (own evidence always is)")
        self._evidence.setdefault(drone_id, _EvidenceRows(self.classes)).put(
            ids, log_evidence)

    def belief(self, ids: np.ndarray) -> np.ndarray:
        """Global beliefs (n, G): conflation of the uniform prior with every drone's
        evidence; an id nobody has evidence for is uniform."""
        ids = _check_ids(ids)
        return belief_from_log(
            np.sum([self._evidence[d].rows(ids) for d in sorted(self._evidence)], axis=0))

    def latest_observation(self, ids: np.ndarray) -> np.ndarray:
        """This drone's latest classifier output (n, G) for each id, uniform if it has
        none (the policy's "last measurement" input, section 5.2)."""
        return belief_from_log(self._latest.rows(_check_ids(ids)))

    def local_belief(self, ids: np.ndarray) -> np.ndarray:
        """Beliefs (n, G) from this drone's own observations only."""
        return belief_from_log(self._evidence[self.drone_id].rows(_check_ids(ids)))
