"""Data association: eq. (6)-(9) and the Hungarian assignment (paper sec. 4.2-4.3).

All functions are pure and batched: rows index trackers (or galleries), columns index
measurements (or a neighbour's trackers).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

#: Cost given to pairs outside a gate; larger than any admissible cost (costs are <= 1).
FORBIDDEN = 1e6


def mahalanobis_xy(track_xy: np.ndarray, track_cov: np.ndarray, meas_xy: np.ndarray,
                   meas_cov: np.ndarray) -> np.ndarray:
    """d_M of eq. (6) between tracker predictions (n, 2) and measurements (m, 2); the
    covariance of each pair is the sum of the position blocks of P̄_i and R_j."""
    return mahalanobis(meas_xy[None, :, :] - track_xy[:, None, :],
                       track_cov[:, None, :, :] + meas_cov[None, :, :, :])


def mahalanobis(diff: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """sqrt(d^T C^-1 d) for differences (..., k) and their covariances (..., k, k),
    broadcast over the leading axes."""
    sol = np.linalg.solve(cov, diff[..., None])[..., 0]
    return np.sqrt(np.maximum(np.einsum("...i,...i->...", diff, sol), 0.0))


def euclidean_xy(a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
    """Ground-plane distances (n, m): the geometry cue of the tracker manager (sec. 4.3),
    which has no covariance of the neighbour's trackers."""
    return np.linalg.norm(a_xy[:, None, :] - b_xy[None, :, :], axis=-1)


def geometric_similarity(distance: np.ndarray, alpha: float, gate: float) -> np.ndarray:
    """Eq. (6): s_d = d / alpha if d < tau_d, else 1."""
    return np.where(distance < gate, distance / alpha, 1.0)


def cosine_distances(features: np.ndarray, gallery: np.ndarray, valid: np.ndarray
                     ) -> np.ndarray:
    """Cosine distances (n, B, m) between galleries (n, B, D) and features (m, D);
    invalid gallery slots (``valid`` False) get +inf."""
    f = features / np.maximum(np.linalg.norm(features, axis=-1, keepdims=True), 1e-12)
    g = gallery / np.maximum(np.linalg.norm(gallery, axis=-1, keepdims=True), 1e-12)
    d = 1.0 - np.einsum("nbd,md->nbm", g, f)
    return np.where(valid[:, :, None], d, np.inf)


def appearance_similarity(features: np.ndarray, gallery: np.ndarray, valid: np.ndarray
                          ) -> np.ndarray:
    """Eq. (9): s_a = min over the gallery of the cosine distance, (n, m).  A tracker
    with an empty gallery scores 1 (no evidence either way)."""
    if features.shape[0] == 0 or gallery.shape[0] == 0:
        return np.ones((gallery.shape[0], features.shape[0]))
    d = cosine_distances(features, gallery, valid).min(axis=1)
    return np.where(np.isfinite(d), d, 1.0)


def association_cost(s_d: np.ndarray, s_a: np.ndarray, geometric_ok: np.ndarray,
                     appearance_gate: float, has_appearance: np.ndarray | bool = True
                     ) -> np.ndarray:
    """Sec. 4.2: the cost is the product s_d * s_a, admissible only inside both gates.

    Pairs without appearance evidence (``has_appearance`` False, e.g. a tracker created
    from a neighbour's that came without a gallery) are judged on geometry alone: the
    appearance gate cannot refuse what it cannot see, and s_a = 1 still ranks them
    behind pairs whose appearance agrees."""
    ok = geometric_ok & ((s_a < appearance_gate) | ~np.asarray(has_appearance, dtype=bool))
    return np.where(ok, s_d * s_a, FORBIDDEN)


def assign(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment (Kuhn 1955) keeping only admissible pairs: rows, cols."""
    if cost.size == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    rows, cols = linear_sum_assignment(cost)
    keep = cost[rows, cols] < FORBIDDEN
    return rows[keep], cols[keep]


def gallery_scores_update(gallery: np.ndarray, valid: np.ndarray, scores: np.ndarray,
                          matched_features: np.ndarray) -> np.ndarray:
    """Eq. (7) and (8): the gallery scores eps after an association, batched over the
    trackers that were associated (rows of all arguments).

    Eq. (7): the component nearest the associated measurement's feature gains 1.
    Eq. (8) (its condition's index read as l, the gallery component, as in eq. (7)):
    the component nearest the gallery centroid gains 1 and the farthest loses 1.
    """
    n = gallery.shape[0]
    if n == 0:
        return scores
    rows = np.arange(n)
    scores = scores.copy()
    d_meas = _distances_to(matched_features, gallery, valid)
    has = valid.any(axis=1)
    nearest = np.argmin(d_meas, axis=1)
    scores[rows[has], nearest[has]] += 1.0
    counts = np.maximum(valid.sum(axis=1, keepdims=True), 1)
    centroid = (gallery * valid[:, :, None]).sum(axis=1) / counts
    d_cent = _distances_to(centroid, gallery, valid)
    near_c = np.argmin(d_cent, axis=1)
    far_c = np.argmax(np.where(valid, d_cent, -np.inf), axis=1)
    spread = valid.sum(axis=1) > 1
    scores[rows[spread], near_c[spread]] += 1.0
    scores[rows[spread], far_c[spread]] -= 1.0
    return scores


def _distances_to(vectors: np.ndarray, gallery: np.ndarray, valid: np.ndarray
                  ) -> np.ndarray:
    """Cosine distance (n, B) from each row's vector (n, D) to its own gallery (n, B, D)."""
    v = vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)
    g = gallery / np.maximum(np.linalg.norm(gallery, axis=-1, keepdims=True), 1e-12)
    d = 1.0 - np.einsum("nbd,nd->nb", g, v)
    return np.where(valid, d, np.inf)
