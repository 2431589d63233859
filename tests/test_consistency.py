"""Consistency of the filter's full state, velocity included: NEES.

A filter is consistent when its errors have the covariance it claims: the normalised
estimation error squared e^T P^-1 e of a d-dimensional estimate is then chi-square with
d degrees of freedom, mean d.  Position alone cannot show what double-counted
information does to velocity, so these tests check all 7 entries and the velocity
block on its own, through the tracker set's own association and update (sec. 4.1-4.2,
eq. 3-5), by one camera and by a fully connected network.
"""

import numpy as np
import pytest
from scipy.stats import chi2

from camera_agent.kalman import STATE_DIM, VELOCITY, process_noise, transition_matrix
from camera_agent.measurement import Measurements
from camera_agent.tracks import Contributions, TrackerConfig, TrackSet

DT = 0.25           # s, the street sites' 4 Hz
RUNS = 400          # Monte Carlo runs, one target each
BATCH = 50          # runs per tracker set (association costs their square)
STEPS = 40
BURN_IN = 8         # frames before the network's cameras agree on their births
SPACING_M = 100.0   # between the runs' targets: association cannot confuse them


def _cylinder_noise(rng: np.random.Generator, n: int) -> np.ndarray:
    """R of ``n`` cylinder measurements shaped as eq. (1)-(2) give them: a ground
    position 0.05-0.15 m across and up to 4 times that along a random viewing ray;
    base height, width and height independent of it and of each other."""
    across = rng.uniform(0.05, 0.15, n)
    along = across * rng.uniform(1.0, 4.0, n)
    angle = rng.uniform(0.0, np.pi, n)
    rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1),
                    np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
    R = np.zeros((n, 5, 5))
    R[:, :2, :2] = (rot * np.stack([along, across], -1)[:, None, :] ** 2) @ np.swapaxes(rot, 1, 2)
    R[:, 2, 2] = 0.05 ** 2
    R[:, 3, 3] = rng.uniform(0.02, 0.08, n) ** 2
    R[:, 4, 4] = rng.uniform(0.02, 0.08, n) ** 2
    return R


def _monte_carlo(n_cams: int, runs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """NEES of every camera's estimate of ``runs`` constant-velocity targets whose
    truth follows the filter's own model (F, Q) and whose measurements have exactly
    the noise R the cameras are told.  Every camera fuses every camera's information
    and the consensus term of eq. (5) over all the others (a fully connected graph).
    Returns the full (STEPS, n_cams, runs) NEES and the velocity block's."""
    cfg = TrackerConfig()
    rng = np.random.default_rng(seed)
    F, Q = transition_matrix(DT), process_noise(DT, cfg.accel_std, cfg.shape_std)
    truth = np.zeros((runs, STATE_DIM))
    truth[:, 0] = SPACING_M * np.arange(runs)
    truth[:, 3:5] = 0.6, 1.7
    # drawn from the prior a new tracker assumes, so it is consistent from birth
    truth[:, VELOCITY] = rng.normal(0.0, cfg.init_velocity_std, (runs, 2))
    R = [_cylinder_noise(rng, runs) for _ in range(n_cams)]
    chol_R = [np.linalg.cholesky(r) for r in R]
    chol_Q = np.linalg.cholesky(Q + 1e-12 * np.eye(STATE_DIM))
    cams = [TrackSet(f"cam{c}", cfg, feature_dim=1) for c in range(n_cams)]
    same_look = np.ones((runs, 1), np.float32)
    everyone = np.ones(runs, dtype=bool)
    nees = np.zeros((STEPS, n_cams, runs))
    nees_v = np.zeros((STEPS, n_cams, runs))
    for k in range(STEPS):
        if k:
            truth = truth @ F.T + rng.standard_normal((runs, STATE_DIM)) @ chol_Q.T
        contributions = Contributions.empty()
        for c, tracks in enumerate(cams):
            tracks.predict(k, k * DT)
            z = truth[:, :5] + np.einsum("nij,nj->ni", chol_R[c], rng.standard_normal((runs, 5)))
            meas = Measurements(z=z, R=R[c], boxes=np.zeros((runs, 4)), features=same_look,
                                isolated=everyone, unoccluded=everyone,
                                detections=np.arange(runs))
            if k == 0:
                tracks.birth_from(meas, np.arange(runs))  # tracker r is target r
                continue
            own, taken, _ = tracks.associate(meas)
            np.testing.assert_array_equal(own.owners, taken)
            contributions = contributions.concat(own)
        predictions = np.stack([tracks.x for tracks in cams])
        for c, tracks in enumerate(cams):
            tracks.update(contributions, predictions.sum(axis=0) - n_cams * predictions[c])
            err = tracks.x - truth
            nees[k, c] = np.einsum("ni,ni->n", err, np.linalg.solve(tracks.P, err[..., None])[..., 0])
            ev = err[:, VELOCITY]
            nees_v[k, c] = np.einsum("ni,ni->n", ev, np.linalg.solve(
                tracks.P[:, VELOCITY, VELOCITY], ev[..., None])[..., 0])
    return nees, nees_v


def _band(dof: int, runs: int) -> tuple[float, float]:
    """Two-sided 99 % band of the mean of ``runs`` chi-square(dof) draws.  Averaged over
    frames too, the mean varies less than at one frame, so the band is conservative."""
    return tuple(chi2.ppf([0.005, 0.995], dof * runs) / runs)


@pytest.mark.parametrize("n_cams", [1, 4])
def test_full_state_nees_is_chi_square(n_cams):
    """One camera and a fully connected network of four: the mean NEES over runs,
    frames past the burn-in and cameras lies in the chi-square band of 7 dof, and the
    velocity block's in that of 2 dof.  A velocity pseudo-measurement made from
    positions the filter has already fused counts them twice: its NEES lies above."""
    batches = [_monte_carlo(n_cams, BATCH, seed) for seed in range(RUNS // BATCH)]
    nees, nees_v = (np.concatenate(parts, axis=2) for parts in zip(*batches))
    full, velocity = nees[BURN_IN:].mean(), nees_v[BURN_IN:].mean()
    low, high = _band(STATE_DIM, RUNS)
    assert low < full < high, f"full-state NEES {full:.2f} outside [{low:.2f}, {high:.2f}]"
    low, high = _band(2, RUNS)
    assert low < velocity < high, f"velocity NEES {velocity:.2f} outside [{low:.2f}, {high:.2f}]"


def test_velocity_nees_on_a_simulated_street():
    """The cameras' own trackers on 200 frames of street-busy, against the simulator's
    velocities: each camera's reported trackers that its detections update, matched
    to the nearest person within a metre.  The velocity NEES is below the 2 of a
    consistent filter: ``accel_std`` is a turning pedestrian's, larger than what most
    walkers do between frames, so P overstates the velocity error (mean 1.0, median
    0.46 on seed 0; the pseudo-measurement of sec. 4.1 gave 1.1 and 0.54).  The band
    asks that it neither claim more than it knows (the median below chi-square(2)'s
    1.39) nor bury the velocity under a covariance several times too large (the mean
    above 0.6).  Pairs above 30 are wrong matches (people crossing), not errors."""
    from scipy.optimize import linear_sum_assignment

    from camera_agent.manager import CameraTracker
    from services.pipeline import distributed_step
    from sim_bridge.site import load_site
    from sim_bridge.world import World

    site = load_site("street-busy")
    world = World(site, seed=0, frames=200)
    trackers = {c: CameraTracker(c, site.tracker_config(), site.tracker_noise(c),
                                 site.sensor.appearance_dim) for c in world.cameras}
    neighbours = site.neighbours_at({})
    nees = []
    for truth, sensed in world:
        distributed_step(trackers, neighbours, truth.frame, truth.time,
                         {c: (s.camera, s.boxes, s.depth, s.features) for c, s in sensed.items()})
        if truth.frame < 20:  # births settle
            continue
        for tracker in trackers.values():
            est = tracker.estimates()
            idx = np.flatnonzero(est.measured)
            dist = np.linalg.norm(est.x[idx, None, :2] - truth.positions[None, :, :2], axis=2)
            rows, cols = linear_sum_assignment(np.where(dist < 1.0, dist, 1e6))
            near = dist[rows, cols] < 1.0
            rows, cols = idx[rows[near]], cols[near]
            err = est.x[rows][:, VELOCITY] - truth.velocities[cols]
            nees.append(np.einsum("ni,ni->n", err, np.linalg.solve(
                est.P[rows][:, VELOCITY, VELOCITY], err[..., None])[..., 0]))
    nees = np.concatenate(nees)
    assert len(nees) > 2000
    assert np.mean(nees > 30) < 0.01
    nees = nees[nees < 30]
    assert 0.6 < nees.mean() < 2.0, f"velocity NEES mean {nees.mean():.2f}"
    assert np.median(nees) < chi2.median(2)
