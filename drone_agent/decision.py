"""What every viewpoint decision works on, in numpy alone (no torch: a drone flying the
greedy baseline starts without loading it): the decision period and the geometry of a
drone's frame."""

from __future__ import annotations

import numpy as np

#: The policy's period tau_h (the related work: 0.25 s).
STEP_S = 0.25
#: Below this speed a tracker's velocity gives no usable heading.
MIN_HEADING_SPEED_M_S = 0.2


def heading_from_velocity(velocity: np.ndarray, min_speed: float = MIN_HEADING_SPEED_M_S
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Heading (radians) of each velocity (..., 2) and whether it is known (speed above
    ``min_speed``: a tracker cannot tell which way a standing person faces)."""
    velocity = np.asarray(velocity, dtype=float)
    speed = np.linalg.norm(velocity, axis=-1)
    return np.arctan2(velocity[..., 1], velocity[..., 0]), speed >= min_speed


def to_drone_frame(vectors: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World-frame ground vectors (..., K, 2) in the frame of drones with yaw (...,):
    R(yaw)^T v, x forward, y to the left."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return np.stack([c * vectors[..., 0] + s * vectors[..., 1],
                     -s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)
