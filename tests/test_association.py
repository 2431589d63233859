"""Eq. (6)-(9), the Hungarian assignment and the gallery scoring, by hand."""

import numpy as np
import pytest

from camera_agent import association as lda


def test_mahalanobis_hand_worked():
    # Sum of covariances diag(1, 4) + diag(1, 0) = diag(2, 4); diff (2, 4):
    # d^2 = 4/2 + 16/4 = 6.
    d = lda.mahalanobis_xy(np.zeros((1, 2)), np.diag([1.0, 4.0])[None],
                           np.array([[2.0, 4.0]]), np.diag([1.0, 0.0])[None])
    assert d[0, 0] == pytest.approx(np.sqrt(6.0))


def test_geometric_similarity_eq6():
    s = lda.geometric_similarity(np.array([0.5, 2.9, 3.0, 7.0]), alpha=700.0, gate=3.0)
    np.testing.assert_allclose(s, [0.5 / 700, 2.9 / 700, 1.0, 1.0])


def test_appearance_similarity_eq9_is_min_cosine_distance():
    gallery = np.zeros((1, 3, 2), np.float32)
    gallery[0, 0] = [1, 0]
    gallery[0, 1] = [0, 2]            # not unit: cosine must normalise
    valid = np.array([[True, True, False]])
    f = np.array([[1.0, 1.0]], np.float32)
    s = lda.appearance_similarity(f, gallery, valid)
    assert s[0, 0] == pytest.approx(1 - 1 / np.sqrt(2), abs=1e-6)
    # an empty gallery gives no evidence
    assert lda.appearance_similarity(f, gallery, np.zeros((1, 3), bool))[0, 0] == 1.0


def test_cost_is_product_inside_gates_and_assignment_skips_forbidden():
    s_d = np.array([[0.1, 1.0], [0.2, 0.3]])
    s_a = np.array([[0.5, 0.1], [0.2, 0.6]])
    ok = s_d < 1.0
    cost = lda.association_cost(s_d, s_a, ok, appearance_gate=0.55)
    np.testing.assert_allclose(cost[0, 0], 0.05)
    assert cost[0, 1] == lda.FORBIDDEN  # outside the geometric gate
    assert cost[1, 1] == lda.FORBIDDEN  # outside the appearance gate
    rows, cols = lda.assign(cost)
    # 0-0 and 1-0 compete; 1-1 is forbidden so only one pair survives.
    assert list(zip(rows, cols)) == [(0, 0)] or list(zip(rows, cols)) == [(1, 0)]
    # without appearance evidence only geometry decides
    blind = lda.association_cost(s_d, s_a, ok, 0.55, has_appearance=np.array([[True], [False]]))
    np.testing.assert_allclose(blind[1, 1], 0.3 * 0.6)
    rows, cols = lda.assign(np.array([[0.1, 0.2], [0.05, 0.9]]))
    assert list(zip(rows, cols)) == [(0, 1), (1, 0)]


def test_gallery_scores_eq7_eq8_hand_worked():
    # Three unit components at angles 0, 30 and 90 degrees; centroid closest to 30.
    ang = np.radians([0.0, 30.0, 90.0])
    gallery = np.stack([np.cos(ang), np.sin(ang)], 1)[None].astype(np.float32)
    valid = np.ones((1, 3), bool)
    scores = np.zeros((1, 3))
    meas = np.array([[np.cos(np.radians(85)), np.sin(np.radians(85))]], np.float32)
    new = lda.gallery_scores_update(gallery, valid, scores, meas)
    # eq. (7): nearest to the measurement (90 deg) +1; eq. (8): nearest to the
    # centroid (30 deg) +1, farthest from it (90 deg) -1.
    np.testing.assert_allclose(new[0], [0.0, 1.0, 0.0])
