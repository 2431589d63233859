"""Detections to cylinder measurements with their noise (paper eq. 1-2 and R).

The paper leaves R unspecified; the authors' code scales it with the cylinder height.
We derive it from the noise figures the camera assumes for its sensor instead
(:class:`SensorNoise`: pixel noise of the box corners and the depth noise), linearising
eq. (1)-(2), so that far people get a larger, ray-elongated R: the filter then trusts a
near camera more than a far one, which is what the information-form fusion of eq. (4)
needs to weigh cameras correctly.  A drone's camera adds the uncertainty of its own
pose (:func:`pose_uncertainty_covariance`): eq. (2) takes R_j, T_j as known, which a
drone knows only to its autopilot's accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibration import CalibratedCamera
from .geometry import PinholeCamera


#: Narrowest box (pixels, either side) that still places a person.
MIN_BOX_PX = 1.0
#: Std (m) of a ground-plane measurement's base height: the ground is taken as the
#: plane z = 0, which real ground is only to within a few centimetres.  It also keeps R
#: invertible, since the ground projection itself leaves z no freedom.
GROUND_Z_STD = 0.05
#: Std (m), per ground axis, of where a person stands about their box's foot point, on
#: top of the pixel noise: the bottom centre of a box is the lowest visible part of the
#: person (the nearer foot mid-stride, a shoe tip), not the body's vertical axis that
#: ground truth marks, and a footprint is ~0.3 m across.  Chosen for consistency, not
#: for a score: on the MultiviewX sample's sensor-model detections the position NEES
#: is 3.8 (median 2.5) without it and 1.9 (median 1.34) with 0.08 m, against 2 (1.39)
#: for a consistent 2-d measurement (tests/test_calibration.py checks the band).
FOOT_POINT_STD_M = 0.08
#: A box whose bottom is this close to the image's lower edge was cut by it: its
#: bottom is the border, not the feet, and the ground under it is not where the person
#: stands (metres off for people near the camera).
BORDER_PX = 1.0
#: A person whose box would be shorter than this (pixels) may be missed for its size
#: alone: person detectors lose people under 30-50 px, so a miss there says nothing of
#: whether they are there (:func:`in_clear_view`).  About 30 m away for a 90-degree,
#: 1440-pixel camera.
CLEAR_VIEW_PX = 40.0
#: Floor (m^2) of the width and height variances, so that R stays invertible.
SIZE_VAR_FLOOR = 1e-4


@dataclass(frozen=True)
class SensorNoise:
    """What a camera's tracker assumes of its own detector's and depth sensor's noise.

    The tracker's configuration (a site's ``[measurement_noise]``, through
    :meth:`sim_bridge.site.Site.tracker_noise`), never the simulated world's: a deployed
    camera has only a datasheet's or a calibration's figures.  The defaults are our
    assumption for a typical CNN person detector (corners to 5 % of the box height) and
    a stereo or time-of-flight depth sensor (2 % of the range plus 5 cm).

    The pose figures are this camera's own pose uncertainty: zero for a calibrated static
    camera, the autopilot's assumed accuracy for a drone's (:meth:`Site.tracker_noise
    <sim_bridge.site.Site.tracker_noise>` gives each camera its own).
    """

    box_noise_frac: float = 0.05   # std of each box corner, fraction of box height
    depth_noise_rel: float = 0.02  # depth std = rel * range + abs
    depth_noise_abs: float = 0.05
    pose_position_std_m: float = 0.0  # std of the camera's position, per world axis
    pose_yaw_std_deg: float = 0.0     # std of the camera's heading


@dataclass(frozen=True)
class Measurements:
    """Cylinder measurements of one camera frame: z5 = (x, y, z, w, h) with covariance."""

    z: np.ndarray        # (n, 5)
    R: np.ndarray        # (n, 5, 5)
    boxes: np.ndarray    # (n, 4) the detections they came from
    features: np.ndarray  # (n, D)
    isolated: np.ndarray  # (n,) bool: the box overlaps no other detection's
    unoccluded: np.ndarray  # (n,) bool: no nearer detection's box overlaps it
    detections: np.ndarray  # (n,) row of each in the frame's detections (slivers dropped)

    def __len__(self) -> int:
        return len(self.z)


def cylinder_measurements(camera: PinholeCamera, boxes: np.ndarray, depth: np.ndarray,
                          features: np.ndarray, noise: SensorNoise) -> Measurements:
    """Eq. (1)-(2) for a frame of detections, plus the covariance of each measurement.

    Position covariance: the foot point p_r = d (1, (v_x - c_x)/f, (v_y - c_y)/f) of eq. (1)
    has Jacobian J = [r, (0, d/f, 0), (0, 0, d/f)] with respect to (d, v_x, v_y); depth
    std sigma_d = rel * range + abs, pixel std of u (mean of two corners) and v (one
    corner); Sigma = J diag(.) J^T, rotated to the world by eq. (2)'s R.  Depth noise
    therefore spreads along the viewing ray, not the optical axis.  Width and height:
    two corners each, plus the relative depth error.

    A box under ``MIN_BOX_PX`` wide or tall (a person at the image border whose box was
    clipped to a sliver) is dropped: its pixel noise would be zero, R singular, and a
    tracker born from it could never be updated.
    """
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    depth = np.asarray(depth, dtype=float).reshape(-1)
    features = np.asarray(features, dtype=np.float32)
    detections = np.flatnonzero(_wide_enough(boxes))
    boxes, depth, features = boxes[detections], depth[detections], features[detections]
    n = len(boxes)
    cyl = camera.boxes_to_cylinders(boxes, depth)
    sigma_px = _corner_std(boxes, noise)
    scale = depth / camera.focal
    J = np.zeros((n, 3, 3))
    J[:, 0, 0] = 1.0
    J[:, 1, 0] = (0.5 * (boxes[:, 0] + boxes[:, 2]) - camera.cx) / camera.focal
    J[:, 2, 0] = (boxes[:, 3] - camera.cy) / camera.focal
    # the assumed depth noise grows with the range |p_r| = d |r|
    sigma_d = noise.depth_noise_rel * depth * np.linalg.norm(J[:, :, 0], axis=1) + noise.depth_noise_abs
    J[:, 1, 1] = J[:, 2, 2] = scale
    stds = np.stack([sigma_d, sigma_px / np.sqrt(2.0), sigma_px], axis=1)
    cam_cov = (J * stds[:, None, :] ** 2) @ np.swapaxes(J, 1, 2)
    R = np.zeros((n, 5, 5))
    R[:, :3, :3] = camera.rotation @ cam_cov @ camera.rotation.T
    _size_variances(R, cyl, boxes, sigma_px, sigma_d / np.maximum(depth, 1e-6))
    return Measurements(z=cyl, R=R, boxes=boxes, features=features,
                        isolated=boxes_isolated(boxes),
                        unoccluded=boxes_unoccluded(boxes, depth), detections=detections)


def ground_plane_measurements(camera: CalibratedCamera, boxes: np.ndarray,
                              features: np.ndarray, noise: SensorNoise) -> Measurements:
    """Cylinder measurements of a frame from the calibration alone (no depth): the
    foot point's ray meets the ground (:meth:`CalibratedCamera.ground_cylinders`), so
    z5 = (x, y, 0, w, h) with w, h the box size at the foot point's depth.

    Position covariance: the foot point's pixel noise (u the mean of two corners, std
    sigma / sqrt 2; v one corner, std sigma; sigma = ``box_noise_frac`` * box height)
    through the Jacobian J = d(x, y)/d(u, v) of the ground projection, Sigma = J
    diag(.) J^T.  A pixel covers more ground the farther and the more grazing the ray,
    so far people get a larger R, elongated along the viewing direction, as with depth.
    Plus ``FOOT_POINT_STD_M`` on each ground axis (the foot point is not where the
    person stands, to within a footprint).  Base height: ``GROUND_Z_STD``.  Width and
    height: two corners each plus the relative error of the depth, whose variance is the
    position covariance along the optical axis' ground direction.

    Dropped: boxes under ``MIN_BOX_PX`` (see :func:`cylinder_measurements`), boxes cut
    by the image's lower edge (``BORDER_PX``: no foot point in view) and boxes whose
    foot point lies above the horizon (no ground under it).
    """
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    features = np.asarray(features, dtype=np.float32)
    cyl, depth = camera.ground_cylinders(boxes)
    usable = (_wide_enough(boxes) & np.isfinite(cyl).all(axis=1) & (depth > 0)
              & (boxes[:, 3] < camera.height - BORDER_PX))
    detections = np.flatnonzero(usable)
    boxes, features, cyl, depth = (boxes[detections], features[detections], cyl[detections],
                                   depth[detections])
    n = len(boxes)
    sigma_px = _corner_std(boxes, noise)
    foot = np.column_stack([0.5 * (boxes[:, 0] + boxes[:, 2]), boxes[:, 3]])
    J = camera.ground_jacobian(foot)
    stds = np.stack([sigma_px / np.sqrt(2.0), sigma_px], axis=1)
    R = np.zeros((n, 5, 5))
    R[:, :2, :2] = ((J * stds[:, None, :] ** 2) @ np.swapaxes(J, 1, 2)
                    + FOOT_POINT_STD_M ** 2 * np.eye(2))
    R[:, 2, 2] = GROUND_Z_STD ** 2
    # depth = (R_wc p + t)_z changes by the optical axis' ground components per metre
    axis_xy = camera.world_to_camera[2, :2]
    var_d = np.einsum("i,nij,j->n", axis_xy, R[:, :2, :2], axis_xy)
    _size_variances(R, cyl, boxes, sigma_px, np.sqrt(var_d) / np.maximum(depth, 1e-6))
    return Measurements(z=cyl, R=R, boxes=boxes, features=features,
                        isolated=boxes_isolated(boxes),
                        unoccluded=boxes_unoccluded(boxes, depth), detections=detections)


def frame_measurements(camera: PinholeCamera | CalibratedCamera, boxes: np.ndarray,
                       depth: np.ndarray | None, features: np.ndarray,
                       noise: SensorNoise) -> Measurements:
    """A camera frame's measurements: eq. (1)-(2) with the sensor's depth where it has
    one, the calibrated ground plane where it has none (``depth`` None: a monocular
    camera; an ideal :class:`PinholeCamera` is a calibration without distortion); R
    includes the camera's own pose uncertainty (:func:`pose_uncertainty_covariance`)."""
    if depth is not None:
        meas = cylinder_measurements(camera, boxes, depth, features, noise)
    else:
        if not isinstance(camera, CalibratedCamera):
            camera = CalibratedCamera.from_pinhole(camera)
        meas = ground_plane_measurements(camera, boxes, features, noise)
    meas.R[:, :3, :3] += pose_uncertainty_covariance(
        meas.z[:, :2] - camera.position[:2], noise.pose_position_std_m,
        np.radians(noise.pose_yaw_std_deg))
    return meas


def pose_uncertainty_covariance(offsets_xy: np.ndarray, position_std_m: float,
                                yaw_std_rad: float) -> np.ndarray:
    """(n, 3, 3) covariance that a camera's own pose error adds to the position (x, y, z)
    of each measurement, at ground offsets ``offsets_xy`` (n, 2) = p - c from the camera.

    Eq. (2) places a detection with the camera's R_j, T_j, which sec. 4.1 takes as known:
    true of a calibrated static camera, not of a drone, which knows its pose only to its
    autopilot's accuracy.  Its error moves every point the camera places, the more the
    farther, and without this term the information-form fusion (eq. 4) trusts a near
    drone's pixel-precise but pose-biased measurements above everyone's.  First order:
    a position error (std ``position_std_m`` per axis) shifts the point by itself,
    sigma_p^2 I; a heading error (std ``yaw_std_rad``) rotates it about the camera's
    vertical axis, d(p)/d(psi) = d_perp = (-d_y, d_x), adding sigma_psi^2 d_perp d_perp^T
    on the ground axes.  Roll and pitch are left out: an autopilot's attitude estimate
    is a few tenths of a degree, its heading several times worse (the compass), and its
    position error dominates both at a drone's ranges.
    """
    offsets_xy = np.asarray(offsets_xy, dtype=float).reshape(-1, 2)
    perp = np.column_stack([-offsets_xy[:, 1], offsets_xy[:, 0]])
    cov = np.zeros((len(offsets_xy), 3, 3))
    cov[:, :2, :2] = yaw_std_rad ** 2 * perp[:, :, None] * perp[:, None, :]
    cov += position_std_m ** 2 * np.eye(3)
    return cov


def _wide_enough(boxes: np.ndarray) -> np.ndarray:
    """Boxes at least ``MIN_BOX_PX`` wide and tall."""
    return ((boxes[:, 2] - boxes[:, 0]) >= MIN_BOX_PX) & ((boxes[:, 3] - boxes[:, 1]) >= MIN_BOX_PX)


def _corner_std(boxes: np.ndarray, noise: SensorNoise) -> np.ndarray:
    """Pixel std of each box corner: the assumed fraction of the box height."""
    return noise.box_noise_frac * np.abs(boxes[:, 3] - boxes[:, 1])


def _size_variances(R: np.ndarray, cyl: np.ndarray, boxes: np.ndarray, sigma_px: np.ndarray,
                    rel_depth_std: np.ndarray) -> None:
    """Width and height variances into R (in place): each is a box side (two corners)
    scaled by the depth, so its relative variance is 2 (sigma_px / side)^2 plus the
    depth's relative variance.  Box height scales both, as the corner noise does."""
    box_h = boxes[:, 3] - boxes[:, 1]
    size_rel_var = 2.0 * (sigma_px / np.maximum(box_h, 1e-6)) ** 2 + rel_depth_std ** 2
    R[:, 3, 3] = cyl[:, 3] ** 2 * size_rel_var + SIZE_VAR_FLOOR
    R[:, 4, 4] = cyl[:, 4] ** 2 * size_rel_var + SIZE_VAR_FLOOR


def _overlaps(boxes: np.ndarray) -> np.ndarray:
    """(n, n) True where two boxes of a frame overlap (the diagonal False)."""
    x1 = np.maximum(boxes[:, None, 0], boxes[None, :, 0])
    y1 = np.maximum(boxes[:, None, 1], boxes[None, :, 1])
    x2 = np.minimum(boxes[:, None, 2], boxes[None, :, 2])
    y2 = np.minimum(boxes[:, None, 3], boxes[None, :, 3])
    overlap = (x2 > x1) & (y2 > y1)
    np.fill_diagonal(overlap, False)
    return overlap


def boxes_isolated(boxes: np.ndarray) -> np.ndarray:
    """True for boxes that overlap no other box of the frame: nobody mixes into their
    appearance or hides their foot point, and their association is unambiguous."""
    return ~_overlaps(boxes).any(axis=1)


def boxes_unoccluded(boxes: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """True for boxes that no nearer detection's box overlaps (``depth`` of each box's
    foot point along the optical axis; smaller is nearer): an occluded person's
    appearance is mixed with their occluder's, the one in front, while the person in
    front is seen whole however many people stand behind them (see
    :attr:`~camera_agent.tracks.TrackerConfig.gallery_front_boxes`)."""
    nearer = np.asarray(depth)[None, :] < np.asarray(depth)[:, None]
    return ~(_overlaps(boxes) & nearer).any(axis=1)


def in_clear_view(camera, cylinders: np.ndarray, others: np.ndarray | None = None
                  ) -> np.ndarray:
    """Whether a camera would see each person of ``cylinders`` (n, >=5: x, y, z, w, h)
    whole: in front of it, the box inside the image and at least ``CLEAR_VIEW_PX`` tall,
    and no nearer person's box of ``cylinders`` or of ``others`` (m, >=5, e.g. this
    frame's measurements) over it.

    A tracker in clear view that got no detection is evidence that its person is not
    where it thinks (sec. 4.2 has only misses; a miss behind someone says nothing, a
    miss in the open says the person has gone), which is what stops a tracker that lost
    its person from being reported as it coasts off on its last velocity."""
    cyl = np.asarray(cylinders, dtype=float)[:, :5]
    if others is not None and len(others):
        cyl = np.concatenate([cyl, np.asarray(others, dtype=float)[:, :5]])
    n = len(cylinders)
    if n == 0:
        return np.zeros(0, dtype=bool)
    boxes, depth = camera.cylinder_boxes(cyl[:, :3], cyl[:, 3], cyl[:, 4])
    with np.errstate(invalid="ignore"):
        inside = (np.isfinite(boxes).all(axis=1) & (depth > 0)
                  & (boxes[:, 0] >= 0) & (boxes[:, 1] >= 0)
                  & (boxes[:, 2] <= camera.width) & (boxes[:, 3] <= camera.height)
                  & (boxes[:, 3] - boxes[:, 1] >= CLEAR_VIEW_PX))
    clear = np.zeros(len(cyl), dtype=bool)
    where = np.flatnonzero(inside)
    clear[where] = boxes_unoccluded(boxes[where], depth[where])
    return clear[:n]

