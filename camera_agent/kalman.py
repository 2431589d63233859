"""Constant-velocity Kalman filtering of cylinders and the Kalman-consensus update.

State x = (x, y, z, w, h, vx, vy) (paper sec. 3.1, whose text writes the last two as
positions; they are the velocities of sec. 4.1's constant-velocity model).  The
measurement is the cylinder z = (x, y, z, w, h) of eq. (1)-(2), so H selects the first five entries; velocity is left to the constant-velocity model, which
estimates it from successive positions.

Sec. 4.1 also measures velocity "with the last data association", (p_k - p_last) / dt.
Both positions are measurements the filter fuses anyway (p_last at its own frame), so
that velocity is no new information: fused as independent it counts them twice and the
filter grows over-confident in velocity.  Measured (tests/test_consistency.py, 400
constant-velocity targets drawn from this model, R-consistent noise, 4 Hz): with the
pseudo-measurement (variance 2 R / dt^2 + (accel_std dt)^2, no cross-covariance) the
velocity NEES is 2.26 for one camera and 2.66 for a fully connected network of four
(99 % band for 2 dof: 1.75-2.27), the full-state NEES 7.30 and 7.85 (band 6.53-7.49);
with H selecting the cylinder they are 6.95 / 1.98 and 7.01 / 1.98, inside.  The
alternative, the pseudo-measurement with its cross-covariance with p_k and p_last's
already fused share taken out, is no alternative: (p_k - p_last) / dt is a function
of two measurements the filter has, and with their information accounted for it adds
none.  Tracking paid a little (``ommatidia run``, 500 frames, means of seeds 0-4,
before -> after): street-busy collaborative image median MOTA 97.15 -> 96.96, IDF1
95.76 -> 95.87, ground MOTA 98.50 -> 98.34, IDF1 96.07 -> 95.15 (seeds 0 and 3);
centralized 97.09 -> 96.95, 95.37 -> 95.28, 98.45 -> 98.34, 94.91 -> 94.39;
street-crowd collaborative seed 0: 90.80 -> 89.01, 85.68 -> 82.19, 94.00 -> 92.85,
81.13 -> 79.96.  The gates (:class:`~camera_agent.tracks.TrackerConfig`) were chosen
with the smaller, over-confident velocity covariance, whose predicted position
covariance was smaller too.

Every function is batched over trackers: the leading axis of each array indexes
trackers.
"""

from __future__ import annotations

import numpy as np

STATE_DIM = 7
MEASUREMENT_DIM = 5      # the cylinder (x, y, z, w, h)
POSITION = slice(0, 2)   # x, y
VELOCITY = slice(5, 7)   # vx, vy
H = np.eye(MEASUREMENT_DIM, STATE_DIM)


def transition_matrix(dt) -> np.ndarray:
    """Constant-velocity transition F(dt): ground position integrates velocity; base
    height, width and height are constant.  ``dt`` a scalar gives (7, 7); an array of
    intervals (n,) gives one matrix each, (n, 7, 7)."""
    dt = np.asarray(dt, dtype=float)
    F = np.broadcast_to(np.eye(STATE_DIM), dt.shape + (STATE_DIM, STATE_DIM)).copy()
    F[..., 0, 5] = F[..., 1, 6] = dt
    return F


def process_noise(dt, accel_std: float, shape_std: float) -> np.ndarray:
    """Process noise Q(dt): white acceleration (std ``accel_std`` m/s^2) on the ground
    motion, a random walk (std ``shape_std`` m per step) on base height, width, height.
    Batched over ``dt`` as :func:`transition_matrix` is."""
    dt = np.asarray(dt, dtype=float)
    q = accel_std ** 2
    Q = np.zeros(dt.shape + (STATE_DIM, STATE_DIM))
    for p, v in ((0, 5), (1, 6)):
        Q[..., p, p] = q * dt ** 4 / 4.0
        Q[..., p, v] = Q[..., v, p] = q * dt ** 3 / 2.0
        Q[..., v, v] = q * dt ** 2
    Q[..., 2, 2] = Q[..., 3, 3] = Q[..., 4, 4] = shape_std ** 2
    return Q


def predict(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Kalman prediction x̄ = F x̂, P̄ = F P F^T + Q for (n, 7) states and (n, 7, 7)
    covariances."""
    return x @ F.T, F @ P @ F.T + Q


def information_form(z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (3): u = H^T R^-1 z (n, 7) and U = H^T R^-1 H (n, 7, 7) for (n, 5) cylinder
    measurements with (n, 5, 5) covariances.  The velocity rows and columns are zero: a
    camera measures no velocity, and messages carry no entries for it."""
    R_inv = np.linalg.inv(R)
    U = H.T @ R_inv @ H
    u = np.einsum("ij,njk,nk->ni", H.T, R_inv, z)
    return u, U


def measurement_from_information(u: np.ndarray, U: np.ndarray
                                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (3) undone: the cylinder measurement z (n, 5) and covariance R (n, 5, 5) that
    a camera's information (u, U) of one frame amounts to (for several measurements of
    one tracker, their information-weighted mean), and which rows carry any (n,) bool;
    rows with none get z = 0 and R = I."""
    U5, u5 = U[:, :5, :5], u[:, :5]
    informed = np.abs(U5).sum(axis=(1, 2)) > 0
    R = np.broadcast_to(np.eye(5), U5.shape).copy()
    R[informed] = np.linalg.inv(U5[informed])
    z = np.zeros(u5.shape)
    z[informed] = np.einsum("nij,nj->ni", R[informed], u5[informed])
    return z, R, informed


def delayed_information(u: np.ndarray, U: np.ndarray, x_then: np.ndarray,
                        P_then: np.ndarray, since: np.ndarray, lag: np.ndarray,
                        accel_std: float, shape_std: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (3)-(4) at the capture instant: a neighbour's information (u, U) (n, 7) and
    (n, 7, 7), measured at t', brought to the local capture time t = t' + ``lag`` as
    information on the state at t, for summing with the local camera's own (eq. 4).

    A delayed measurement is not a measurement of the present state with a bigger
    covariance: the motion between t' and t is part of the local prior at t, so its
    noise is correlated with that prior.  This conditions on it exactly.  The local
    tracker's estimate (``x_then``, ``P_then``) at t' - ``since`` (its previous cycle)
    predicted to t' gives the prior there, p(x_t'); the constant-velocity model gives
    the joint of (x_t', x_t) and so the backward conditional x_t' | x_t ~ N(c + J x_t,
    Sigma) (the Rauch-Tung-Striebel smoother gain J).  The neighbour's likelihood of
    x_t', integrated over that conditional, is Gaussian in x_t:

        A = (I + U Sigma)^-1 U,   U_t = J^T A J,   u_t = J^T (I + U Sigma)^-1 u - J^T A c.

    When the tracker had no measurement between t' - since and t (the information at
    t' is the only one since its previous cycle) the result is exactly that of fusing
    at t' and predicting to t.  A message older than the tracker's previous cycle
    (``since`` < 0) is retrodicted from that estimate with the process noise of the gap,
    which forgets that the cycles since then updated it: an approximation that errs on
    the side of weight the delayed information is given, since Sigma is the larger
    for it.  The shape random walk is per step (:func:`process_noise`), so a zero
    interval adds no noise; rows with ``lag`` 0 are returned as they are.
    """
    since, lag = np.asarray(since, dtype=float), np.asarray(lag, dtype=float)
    u_t, U_t = u.copy(), U.copy()
    rows = np.flatnonzero(lag != 0)
    if len(rows) == 0:
        return u_t, U_t
    a, b = since[rows], lag[rows]

    def motion(dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Q = process_noise(np.abs(dt), accel_std, shape_std)
        Q[dt == 0] = 0.0
        return transition_matrix(dt), Q

    F_a, Q_a = motion(a)
    F_b, Q_b = motion(b)
    m, P1 = predict_each(x_then[rows], P_then[rows], F_a, Q_a)
    m_t, P_t = predict_each(m, P1, F_b, Q_b)
    J = np.linalg.solve(P_t, F_b @ P1).transpose(0, 2, 1)   # P1 F_b^T P_t^-1
    Sigma = P1 - J @ P_t @ J.transpose(0, 2, 1)
    c = m - np.einsum("nij,nj->ni", J, m_t)
    G = np.linalg.inv(np.eye(STATE_DIM) + U[rows] @ Sigma)
    A = G @ U[rows]
    A = 0.5 * (A + A.transpose(0, 2, 1))
    Jt = J.transpose(0, 2, 1)
    U_t[rows] = Jt @ A @ J
    U_t[rows] = 0.5 * (U_t[rows] + U_t[rows].transpose(0, 2, 1))
    u_t[rows] = np.einsum("nij,nj->ni", Jt, np.einsum("nij,nj->ni", G, u[rows])
                          - np.einsum("nij,nj->ni", A, c))
    return u_t, U_t


def predict_each(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict` with one transition (n, 7, 7) and noise per tracker."""
    return np.einsum("nij,nj->ni", F, x), F @ P @ F.transpose(0, 2, 1) + Q


def sum_information(owners: np.ndarray, u: np.ndarray, U: np.ndarray, count: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (4): y_i = sum_C u_i^C and S_i = sum_C U_i^C.

    ``owners[k]`` is the local tracker that contribution k (from any camera, the local
    one included) refers to; the result has one row per local tracker, zeros where none
    contributed."""
    y = np.zeros((count, STATE_DIM))
    S = np.zeros((count, STATE_DIM, STATE_DIM))
    np.add.at(y, owners, u)
    np.add.at(S, owners, U)
    return y, S


def consensus_gain(M: np.ndarray) -> np.ndarray:
    """gamma = 1 / (||M|| + 1) of eq. (5), with the Frobenius norm, per tracker.

    Of the three weights in use (this one, the paper's; Olfati-Saber's eps/(1+||P||);
    the authors' code 1/(trace(M^T M)^2 + 1)), this keeps gamma * M a contraction for
    any M (its eigenvalues are below ||M||/(||M||+1) < 1), which is what keeps a chain
    of cameras from oscillating; tests/test_kalman.py checks it."""
    return 1.0 / (np.linalg.norm(M, axis=(1, 2)) + 1.0)


def kalman_consensus_update(x_pred: np.ndarray, P_pred: np.ndarray, y: np.ndarray,
                            S: np.ndarray, disagreement: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (5), Kalman-consensus update (Soto et al. 2009):

    x̂ = x̄ + M (y - S x̄) + gamma M sum_C (x̄_C - x̄),   M = (P̄^-1 + S)^-1.

    ``disagreement`` is sum_C (x̄_C - x̄) over the neighbours that track the same person
    (zeros where none does).  Returns the estimate and its covariance M.  With zero
    disagreement this is the centralized information filter update.
    """
    M = np.linalg.inv(np.linalg.inv(P_pred) + S)
    M = 0.5 * (M + np.swapaxes(M, 1, 2))
    innovation = y - np.einsum("nij,nj->ni", S, x_pred)
    gamma = consensus_gain(M)[:, None]
    x = x_pred + np.einsum("nij,nj->ni", M, innovation + gamma * disagreement)
    return x, M
