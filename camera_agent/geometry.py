"""Pinhole camera geometry: the paper's eq. (1)-(2) and the cylinder <-> box maps.

Conventions (fixed for the whole project):

* World frame: x, y on the ground plane, z up, metres.
* Camera frame, as in eq. (1): x forward along the optical axis (so x_r is the depth d),
  y to the right, z down.  A pixel (v_x, v_y) relates to camera coordinates by
  v_x = c_x + f y_r / x_r and v_y = c_y + f z_r / x_r.
* A camera pose is (R, T) with R the camera-to-world rotation (its columns are the
  forward, right and down axes in world coordinates) and T the camera centre in the
  world: p_world = R p_cam + T (eq. 2).
* A box is (x1, y1, x2, y2) in pixels; a person is a vertical cylinder given by the
  centre of its base (x, y, z), its width w (the diameter) and its height h.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def focal_from_fov(width: int, hfov_deg: float) -> float:
    """Focal length in pixels of an image ``width`` pixels wide seeing ``hfov_deg``."""
    return float((width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0))


def rotation_from_yaw_pitch(yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world rotation for a camera whose optical axis has heading ``yaw``
    (radians, counter-clockwise from world +x) and is tilted ``pitch`` radians below
    the horizon; no roll."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    forward = np.array([cp * cy, cp * sy, -sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(forward, right)
    return np.column_stack([forward, right, down])


@dataclass(frozen=True)
class PinholeCamera:
    """An ideal pinhole camera (no distortion) with square pixels."""

    focal: float
    cx: float
    cy: float
    width: int
    height: int
    rotation: np.ndarray  # (3, 3) camera-to-world
    position: np.ndarray  # (3,) camera centre in the world

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, position, yaw_deg: float,
                 pitch_deg: float) -> "PinholeCamera":
        return cls(focal=focal_from_fov(width, hfov_deg), cx=width / 2.0, cy=height / 2.0, width=int(width),
                   height=int(height),
                   rotation=rotation_from_yaw_pitch(np.radians(yaw_deg), np.radians(pitch_deg)),
                   position=np.asarray(position, dtype=float))

    # -- world <-> camera -------------------------------------------------------------
    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) to camera coordinates (..., 3) (inverse of eq. 2)."""
        return (np.asarray(points_world, dtype=float) - self.position) @ self.rotation

    def to_world(self, points_camera: np.ndarray) -> np.ndarray:
        """Eq. (2): camera coordinates (..., 3) to world coordinates, p = R p_r + T."""
        return np.asarray(points_camera, dtype=float) @ self.rotation.T + self.position

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) to pixels (..., 2) and depth along the optical axis (...)."""
        pc = self.to_camera(points_world)
        depth = pc[..., 0]
        safe = np.where(depth > 1e-6, depth, np.nan)
        pixels = np.stack([self.cx + self.focal * pc[..., 1] / safe,
                           self.cy + self.focal * pc[..., 2] / safe], axis=-1)
        return pixels, depth

    def backproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Eq. (1) then eq. (2): pixels (n, 2) with depth (n,) to world points (n, 3)."""
        pixels = np.asarray(pixels, dtype=float)
        d = np.asarray(depth, dtype=float)
        camera_points = np.stack([d, d / self.focal * (pixels[:, 0] - self.cx),
                                  d / self.focal * (pixels[:, 1] - self.cy)], axis=-1)
        return self.to_world(camera_points)

    # -- cylinders <-> boxes ------------------------------------------------------------
    def cylinder_boxes(self, base: np.ndarray, width: np.ndarray, height: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Image boxes (n, 4) of vertical cylinders and the depth (n,) of their base centres.

        The box spans the projections of the base and top centres vertically and the
        cylinder's diameter at the depth of its axis horizontally, centred on the foot
        point, so that eq. (1)-(2) applied to the box's bottom centre and the base depth
        recover the base exactly.  Cylinders behind the camera get NaN boxes.
        """
        base = np.asarray(base, dtype=float).reshape(-1, 3)
        width = np.asarray(width, dtype=float).reshape(-1)
        height = np.asarray(height, dtype=float).reshape(-1)
        top = base.copy()
        top[:, 2] += height
        (foot_px, depth), (top_px, top_depth) = self.project(base), self.project(top)
        axis_depth = 0.5 * (depth + top_depth)
        half = 0.5 * self.focal * width / np.where(axis_depth > 1e-6, axis_depth, np.nan)
        u = foot_px[:, 0]
        boxes = np.stack([u - half, top_px[:, 1], u + half, foot_px[:, 1]], axis=-1)
        return boxes, depth

    def boxes_to_cylinders(self, boxes: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Eq. (1)-(2) for detections: boxes (n, 4) and foot-point depth (n,) to cylinder
        measurements (n, 5) = (x, y, z, w, h) in the world.

        The foot point (bottom centre of the box) is back-projected with its depth; the
        width and height follow from the box size at that depth.
        """
        boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
        d = np.asarray(depth, dtype=float).reshape(-1)
        foot = np.stack([0.5 * (boxes[:, 0] + boxes[:, 2]), boxes[:, 3]], axis=-1)
        base = self.backproject(foot, d)
        w = (boxes[:, 2] - boxes[:, 0]) * d / self.focal
        h = (boxes[:, 3] - boxes[:, 1]) * d / self.focal
        return np.column_stack([base, w, h])

    def distance_to(self, points_world: np.ndarray) -> np.ndarray:
        """Range (...) in metres from the camera centre to world points (..., 3): the
        quantity the 50 m detection and evaluation limits refer to."""
        return np.linalg.norm(np.asarray(points_world, dtype=float) - self.position, axis=-1)
