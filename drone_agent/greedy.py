"""The greedy baseline of the viewpoint policy: each drone in turn claims the
nearest unclassified person that no earlier drone has claimed and flies to its frontal
viewpoint.

Pure numpy over any leading shape, so the batched training environment (E envs) and a
drone agent (one view of the scene, every drone's row computed from it) run the same
rule; a drone that computes every drone's claim from the shared beliefs and the drones'
poses ends up with the claim the others compute for themselves.
"""

from __future__ import annotations

import numpy as np

from drone_agent.decision import heading_from_velocity

#: The greedy baseline stands this far in front of its person: the foot point is then in
#: the lower part of the 45-degree camera's image from 10 m up, where the logo is largest.
GREEDY_STANDOFF_M = 3.0


def greedy_viewpoints(drone_pose: np.ndarray, person_xy: np.ndarray,
                      person_velocity: np.ndarray, unclassified: np.ndarray,
                      lead_s: float, orbit_step_rad: float,
                      standoff_m: float = GREEDY_STANDOFF_M
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Viewpoints (x, y, yaw) (..., D, 3) for the drones at ``drone_pose`` (..., D, 3)
    and whether each has a person to go to (..., D).

    ``person_xy``, ``person_velocity`` (..., N, 2) are the tracked people (world frame),
    ``unclassified`` (..., N) those still to classify (False on padded rows).  Drone
    ``d`` claims the nearest unclassified person no drone before it has claimed (or, when
    none is left, the nearest unclassified one) as it will be ``lead_s`` from now, and
    goes ``standoff_m`` in front of it, yawing to face it.  A standing person's heading
    is unknown (what the trackers give): the drone then steps ``orbit_step_rad`` around
    the circle of that radius, which shows the logo within one turn.  A drone with no
    one to go to gets its own pose back."""
    pose = np.asarray(drone_pose, dtype=float)
    person_xy = np.asarray(person_xy, dtype=float)
    person_velocity = np.asarray(person_velocity, dtype=float)
    unclassified = np.asarray(unclassified, dtype=bool)
    if person_xy.shape[-2] == 0:  # nobody tracked yet
        return pose.copy(), np.zeros(pose.shape[:-1], dtype=bool)
    heading, known = heading_from_velocity(person_velocity)
    target_xy = person_xy + person_velocity * lead_s
    claimed = np.zeros_like(unclassified)
    viewpoints = pose.copy()
    has_target = np.zeros(pose.shape[:-1], dtype=bool)
    for d in range(pose.shape[-2]):  # claims are sequential: a few drones
        here = pose[..., d, :]
        distance = np.linalg.norm(target_xy - here[..., None, :2], axis=-1)
        free = unclassified & ~claimed
        candidates = np.where(free.any(axis=-1, keepdims=True), free, unclassified)
        found = candidates.any(axis=-1)
        pick = np.argmin(np.where(candidates, distance, np.inf), axis=-1)[..., None]
        claimed |= (np.arange(candidates.shape[-1]) == pick) & found[..., None]
        person = np.take_along_axis(target_xy, pick[..., None], axis=-2)[..., 0, :]
        bearing = np.arctan2(here[..., 1] - person[..., 1], here[..., 0] - person[..., 0])
        side = np.where(np.take_along_axis(known, pick, axis=-1)[..., 0],
                        np.take_along_axis(heading, pick, axis=-1)[..., 0],
                        bearing + orbit_step_rad)
        xy = person + standoff_m * np.stack([np.cos(side), np.sin(side)], axis=-1)
        look = np.arctan2(person[..., 1] - xy[..., 1], person[..., 0] - xy[..., 0])
        goal = np.concatenate([xy, look[..., None]], axis=-1)
        viewpoints[..., d, :] = np.where(found[..., None], goal, here)
        has_target[..., d] = found
    return viewpoints, has_target
