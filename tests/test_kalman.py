"""Eq. (3)-(5): information form, fusion and the Kalman-consensus update."""

import numpy as np
import pytest

from camera_agent.kalman import (consensus_gain, information_form, kalman_consensus_update,
                                 predict, process_noise, sum_information, transition_matrix)


def test_transition_moves_position_by_velocity():
    x = np.array([[1.0, 2.0, 0.0, 0.6, 1.8, 0.5, -1.0]])
    x_pred, _ = predict(x, np.eye(7)[None], transition_matrix(0.25), np.zeros((7, 7)))
    np.testing.assert_allclose(x_pred[0], [1.125, 1.75, 0.0, 0.6, 1.8, 0.5, -1.0])


def test_process_noise_is_white_acceleration():
    Q = process_noise(0.5, accel_std=2.0, shape_std=0.1)
    # q dt^4/4, q dt^3/2, q dt^2 with q = 4, dt = 0.5
    assert Q[0, 0] == pytest.approx(4 * 0.5 ** 4 / 4)
    assert Q[0, 5] == pytest.approx(4 * 0.5 ** 3 / 2)
    assert Q[5, 5] == pytest.approx(4 * 0.5 ** 2)
    assert Q[3, 3] == pytest.approx(0.01)
    np.testing.assert_allclose(Q, Q.T)


def test_information_form_hand_worked():
    # Eq. (3) with H selecting the cylinder and a diagonal R: u = z / sigma^2,
    # U = diag(1 / sigma^2) on the cylinder, nothing on the velocity.
    z = np.array([[2.0, 4.0, 0.0, 0.5, 1.7]])
    sig2 = np.array([0.5, 2.0, 0.1, 0.01, 0.04])
    u, U = information_form(z, np.diag(sig2)[None])
    np.testing.assert_allclose(u[0], np.concatenate([z[0] / sig2, [0.0, 0.0]]))
    np.testing.assert_allclose(U[0], np.diag(np.concatenate([1 / sig2, [0.0, 0.0]])))


def test_sum_information_adds_per_owner():
    u = np.arange(21, dtype=float).reshape(3, 7)
    U = np.stack([np.eye(7) * (k + 1) for k in range(3)])
    y, S = sum_information(np.array([0, 2, 0]), u, U, count=3)
    np.testing.assert_allclose(y[0], u[0] + u[2])
    np.testing.assert_allclose(y[1], 0)
    np.testing.assert_allclose(S[0], np.eye(7) * 4)
    np.testing.assert_allclose(S[2], np.eye(7) * 2)


def test_consensus_update_hand_worked_scalar_case():
    # With P = p I, S = s I: M = 1/(1/p + s) I, gamma = 1/(||M||_F + 1).
    p, s = 2.0, 0.5
    x_pred = np.zeros((1, 7))
    y = np.full((1, 7), 0.5 * 3.0)  # one measurement z = 3 with variance 2
    neigh = np.full((1, 7), 1.0)   # sum of neighbours' disagreement
    x, M = kalman_consensus_update(x_pred, p * np.eye(7)[None], y, s * np.eye(7)[None], neigh)
    m = 1.0 / (1.0 / p + s)
    gamma = 1.0 / (m * np.sqrt(7) + 1.0)
    np.testing.assert_allclose(M[0], m * np.eye(7))
    np.testing.assert_allclose(x[0], m * 1.5 + gamma * m * 1.0)


def test_consensus_gain_makes_gamma_m_a_contraction():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(50, 7, 7)) * rng.uniform(0.01, 100, size=(50, 1, 1))
    M = A @ np.swapaxes(A, 1, 2)
    g = consensus_gain(M)
    eig = np.linalg.eigvalsh(g[:, None, None] * M)
    assert eig.max() < 1.0


def _simulate(n_cams, steps, adjacency, seed=0):
    """Run the KCF on every camera and the centralized filter on one target."""
    rng = np.random.default_rng(seed)
    dt = 0.25
    F, Q = transition_matrix(dt), process_noise(dt, 1.0, 0.01)
    truth = np.array([0.0, 0.0, 0.0, 0.6, 1.8, 1.2, 0.3])
    R = [np.diag(rng.uniform(0.05, 1.0, 5)) for _ in range(n_cams)]
    x = np.tile(truth + rng.normal(0, 0.5, 7), (n_cams, 1))
    P = np.tile(np.eye(7), (n_cams, 1, 1))
    xc, Pc = x[:1].copy(), P[:1].copy()
    gaps = []
    for _ in range(steps):
        truth = F @ truth
        x, P = predict(x, P, F, Q)
        xc, Pc = predict(xc, Pc, F, Q)
        z = np.stack([rng.multivariate_normal(truth[:5], R[c]) for c in range(n_cams)])
        u, U = information_form(z, np.stack(R))
        # Every camera sums its own and its neighbours' information (eq. 4).
        y = np.stack([u[adjacency[c] | (np.arange(n_cams) == c)].sum(0) for c in range(n_cams)])
        S = np.stack([U[adjacency[c] | (np.arange(n_cams) == c)].sum(0) for c in range(n_cams)])
        dis = np.stack([(x[adjacency[c]] - x[c]).sum(0) for c in range(n_cams)])
        x, P = kalman_consensus_update(x, P, y, S, dis)
        xc, Pc = kalman_consensus_update(xc, Pc, u.sum(0)[None], U.sum(0)[None],
                                         np.zeros((1, 7)))
        gaps.append(np.abs(x - xc).max())
    return x, P, xc, Pc, np.array(gaps)


def test_fully_connected_consensus_equals_centralized():
    n = 4
    full = ~np.eye(n, dtype=bool)
    x, P, xc, Pc, gaps = _simulate(n, 30, full)
    np.testing.assert_allclose(x, np.repeat(xc, n, 0), atol=1e-9)
    np.testing.assert_allclose(P, np.repeat(Pc, n, 0), atol=1e-9)
    assert gaps.max() < 1e-9


def test_chain_consensus_stays_close_to_centralized():
    n = 3
    chain = np.zeros((n, n), dtype=bool)
    chain[0, 1] = chain[1, 0] = chain[1, 2] = chain[2, 1] = True
    *_, gaps = _simulate(n, 200, chain, seed=3)
    # A chain sees less information per camera: bounded, not exploding, disagreement.
    assert np.isfinite(gaps).all()
    assert gaps[-50:].max() < 1.0
