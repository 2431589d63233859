"""Calibrated cameras: a detection on the ground plane from calibration alone.

A real camera rarely knows how far away a person is, but a calibrated one knows where
its pixels look: the foot point of a box (its bottom centre) seen through the
intrinsics, the lens distortion and the pose is a ray, and the person stands where
that ray meets the ground (z = 0).  This module holds that camera model, with the
inverse (world -> pixel) for fields of view and tests, and the loaders of the two
calibration formats the project has data in:

* OpenCV / WILDTRACK (MultiviewX uses the same layout): an intrinsic file (camera
  matrix and distortion coefficients, OpenCV FileStorage XML) and an extrinsic file
  (Rodrigues ``rvec`` and ``tvec``, world -> camera).  WILDTRACK's extrinsic files are
  plain XML (``<rvec>a b c</rvec>``) rather than FileStorage matrices; both are read.
* Tsai (PETS 2009 ``View_001.xml``): focal length and sensor geometry in mm, the
  radial distortion ``kappa1``, Euler angles and a translation in mm.

Conventions.  Inside a :class:`CalibratedCamera` the camera frame is OpenCV's and
Tsai's: x right, y down, z along the optical axis, ``p_cam = R p_world + t``.  Its
``rotation`` and ``position`` properties give the project's convention
(:mod:`camera_agent.geometry`: camera-to-world rotation whose columns are the forward,
right and down axes, and the camera centre), so code written for a
:class:`~camera_agent.geometry.PinholeCamera` (boxes of cylinders, viewing angles,
ranges) works on either.  World units are metres: the loaders scale lengths.

Everything except the loaders (the last section) is pure numpy and vectorised over
points; distortion inverses iterate a fixed number of times over whole arrays.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Protocol

import numpy as np

from .geometry import PinholeCamera

#: Fixed-point / Newton iterations of the distortion inverses; both converge to well
#: under 1e-6 normalised units (a thousandth of a pixel) within the image in a handful.
DISTORTION_ITERATIONS = 20
#: Farthest undistorted radius (normalised: tan of the angle off the axis) searched
#: for the fold of a lens polynomial, and the search's resolution.
FOLD_SEARCH_RADIUS, FOLD_SEARCH_SAMPLES = 10.0, 20_000
#: Step (pixels) of the central differences behind :meth:`CalibratedCamera.ground_jacobian`.
JACOBIAN_STEP_PX = 0.5


class CalibrationError(ValueError):
    """A calibration that cannot be used, with a message ``file: what is wrong``."""


# -- the equations ----------------------------------------------------------------------
def rodrigues_rotation(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' rotation formula: axis-angle ``rvec`` (3,) to the rotation matrix
    R = cos t I + sin t [k]x + (1 - cos t) k k^T, t = |rvec|, k = rvec / t (as
    ``cv2.Rodrigues``, which OpenCV's extrinsic ``rvec`` is written for)."""
    rvec = np.asarray(rvec, dtype=float).reshape(3)
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-12:
        return np.eye(3)
    k = rvec / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.cos(theta) * np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * np.outer(k, k)


def tsai_rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Tsai's world-to-camera rotation from his Euler angles (radians):
    R = Rz(rz) Ry(ry) Rx(rx), i.e. r1 = cb cg, r2 = cg sa sb - ca sg, ... as in
    Tsai (1987) and R. Willson's reference implementation (a = rx, b = ry, g = rz)."""
    sa, ca, sb, cb, sg, cg = np.sin(rx), np.cos(rx), np.sin(ry), np.cos(ry), np.sin(rz), np.cos(rz)
    return np.array([[cb * cg, cg * sa * sb - ca * sg, sa * sg + ca * cg * sb],
                     [cb * sg, sa * sb * sg + ca * cg, ca * sb * sg - cg * sa],
                     [-sb, cb * sa, ca * cb]])


def opencv_distort(xy: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """OpenCV's lens model, undistorted normalised points (..., 2) to distorted ones:
    x' = x (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
    + 2 p1 x y + p2 (r^2 + 2 x^2), and likewise for y (``cv2.projectPoints``)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = _opencv_coefficients(coefficients)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = (1 + ((k3 * r2 + k2) * r2 + k1) * r2) / (1 + ((k6 * r2 + k5) * r2 + k4) * r2)
    return np.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                     y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=-1)


def opencv_undistort(xy: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opencv_distort` by the fixed-point iteration of
    ``cv2.undistortPoints``: x <- (x' - tangential(x)) / radial(x)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = _opencv_coefficients(coefficients)
    x0, y0 = xy[..., 0], xy[..., 1]
    x, y = x0.copy(), y0.copy()
    for _ in range(DISTORTION_ITERATIONS):
        r2 = x * x + y * y
        inv_radial = (1 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (x0 - dx) * inv_radial, (y0 - dy) * inv_radial
    return np.stack([x, y], axis=-1)


def _opencv_coefficients(coefficients: np.ndarray) -> np.ndarray:
    """(k1, k2, p1, p2, k3, k4, k5, k6) from OpenCV's 4, 5 or 8 coefficients."""
    c = np.zeros(8)
    c[:len(coefficients)] = coefficients
    return c


def tsai_undistort(xy: np.ndarray, kappa: float) -> np.ndarray:
    """Tsai's radial model, distorted normalised points (..., 2) to undistorted ones:
    x_u = x_d (1 + kappa r_d^2).  Tsai writes it on the sensor in mm, X_u = X_d (1 +
    kappa1 R_d^2); on normalised coordinates (X / f) it is the same with kappa =
    kappa1 f^2."""
    r2 = np.sum(xy * xy, axis=-1, keepdims=True)
    return xy * (1 + kappa * r2)


def tsai_distort(xy: np.ndarray, kappa: float) -> np.ndarray:
    """Inverse of :func:`tsai_undistort`: the distorted radius r_d solves
    kappa r_d^3 + r_d - r_u = 0, by Newton's method from r_d = r_u (a single real root
    for kappa >= 0, and for the small negative kappa of real lenses inside the image)."""
    r_u = np.linalg.norm(xy, axis=-1, keepdims=True)
    r = r_u.copy()
    for _ in range(DISTORTION_ITERATIONS):
        r = r - (kappa * r ** 3 + r - r_u) / (3 * kappa * r ** 2 + 1)
    scale = np.divide(r, r_u, out=np.ones_like(r_u), where=r_u > 0)
    return xy * scale


def radial_fold_radius(coefficients: np.ndarray) -> float:
    """The undistorted radius at which OpenCV's radial polynomial folds back: the first
    maximum of r_d(r) = r (1 + k1 r^2 + ...) / (1 + k4 r^2 + ...).  A fitted polynomial is
    only meaningful inside it; past it, points far outside the field of view land inside
    the image (``cv2.projectPoints`` happily puts them there).  Infinite when it does not
    fold within ``FOLD_SEARCH_RADIUS``."""
    k1, k2, _, _, k3, k4, k5, k6 = _opencv_coefficients(coefficients)
    r = np.linspace(0.0, FOLD_SEARCH_RADIUS, FOLD_SEARCH_SAMPLES)
    r2 = r * r
    r_d = r * (1 + ((k3 * r2 + k2) * r2 + k1) * r2) / (1 + ((k6 * r2 + k5) * r2 + k4) * r2)
    falling = np.flatnonzero((np.diff(r_d) <= 0) | ~np.isfinite(r_d[1:]))
    return float(r[falling[0]]) if len(falling) else np.inf


def ray_ground_intersection(origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Where rays from ``origin`` (3,) along ``directions`` (n, 3) meet the ground
    plane z = 0: origin + lambda d with lambda = -origin_z / d_z.  NaN for rays that do
    not reach it in front of the camera (lambda <= 0 or level: above the horizon)."""
    d_z = directions[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -origin[2] / d_z
    lam = np.where(np.isfinite(lam) & (lam > 0), lam, np.nan)
    points = origin + lam[:, None] * directions
    points[:, 2] = 0.0
    return np.where(np.isfinite(lam)[:, None], points, np.nan)


# -- the lens models --------------------------------------------------------------------
class LensModel(Protocol):
    """Distortion between undistorted and distorted normalised image coordinates."""

    #: Undistorted radius (normalised) beyond which the model does not hold.
    valid_radius: float

    def distort(self, xy: np.ndarray) -> np.ndarray: ...

    def undistort(self, xy: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class OpenCVLens:
    """OpenCV's radial-tangential (and rational) distortion, 4, 5 or 8 coefficients."""

    coefficients: np.ndarray

    @cached_property
    def valid_radius(self) -> float:
        return radial_fold_radius(self.coefficients)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        return opencv_distort(xy, self.coefficients)

    def undistort(self, xy: np.ndarray) -> np.ndarray:
        return opencv_undistort(xy, self.coefficients)


@dataclass(frozen=True)
class TsaiLens:
    """Tsai's one-coefficient radial distortion, on normalised coordinates."""

    kappa: float

    @property
    def valid_radius(self) -> float:
        """x_u = x_d (1 + kappa r_d^2) is monotonic for kappa >= 0; for kappa < 0 it
        peaks at r_d = 1 / sqrt(-3 kappa), where r_u = 2 / (3 sqrt(-3 kappa))."""
        return np.inf if self.kappa >= 0 else 2.0 / (3.0 * np.sqrt(-3.0 * self.kappa))

    def distort(self, xy: np.ndarray) -> np.ndarray:
        return tsai_distort(xy, self.kappa)

    def undistort(self, xy: np.ndarray) -> np.ndarray:
        return tsai_undistort(xy, self.kappa)


# -- the camera -------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibratedCamera:
    """A calibrated camera: intrinsic matrix, lens distortion and pose, metres.

    ``world_to_camera`` (3, 3) and ``translation`` (3,) map the world to the camera
    frame (x right, y down, z forward): p_cam = R p_world + t.
    """

    name: str
    intrinsic: np.ndarray        # (3, 3) [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
    lens: LensModel
    world_to_camera: np.ndarray  # (3, 3)
    translation: np.ndarray      # (3,) metres
    width: int
    height: int

    @classmethod
    def from_pinhole(cls, camera: PinholeCamera, name: str = "") -> "CalibratedCamera":
        """The same ideal camera (no distortion) as a calibration: what a monocular
        camera whose pose and intrinsics were surveyed knows, so that its detections can
        be placed on the ground plane without a depth sensor."""
        world_to_camera = camera.rotation[:, [1, 2, 0]].T  # rows: right, down, forward
        intrinsic = np.array([[camera.focal, 0.0, camera.cx], [0.0, camera.focal, camera.cy],
                              [0.0, 0.0, 1.0]])
        return cls(name, intrinsic, TsaiLens(0.0), world_to_camera,
                   -world_to_camera @ np.asarray(camera.position, dtype=float),
                   int(camera.width), int(camera.height))

    # -- what code written for PinholeCamera reads ---------------------------------------
    @property
    def position(self) -> np.ndarray:
        """The camera centre in the world, C = -R^T t."""
        return -self.world_to_camera.T @ self.translation

    @property
    def rotation(self) -> np.ndarray:
        """Camera-to-world rotation in the project's convention (columns: forward,
        right, down), so that ``rotation @ cov @ rotation.T`` and viewing angles read
        as for a :class:`~camera_agent.geometry.PinholeCamera`."""
        return self.world_to_camera.T[:, [2, 0, 1]]

    @property
    def focal(self) -> float:
        """One focal length in pixels (the geometric mean of fx and fy), for what only
        needs an image scale (a logo's size in pixels)."""
        return float(np.sqrt(self.intrinsic[0, 0] * self.intrinsic[1, 1]))

    def distance_to(self, points_world: np.ndarray) -> np.ndarray:
        """Range (...) in metres from the camera centre to world points (..., 3)."""
        return np.linalg.norm(np.asarray(points_world, dtype=float) - self.position, axis=-1)

    def mirrored(self) -> "CalibratedCamera":
        """The same camera with p_cam = -(R p + t): every pixel is unchanged (the
        perspective division cancels the sign), the depth of every point flips."""
        return CalibratedCamera(self.name, self.intrinsic, self.lens, -self.world_to_camera,
                                -self.translation, self.width, self.height)

    def sees_ground(self) -> bool:
        """Whether the bottom centre of the image looks at the ground plane in front of
        the camera, as any camera that is to place people on it must."""
        bottom = np.array([[0.5 * self.width, 0.9 * self.height]])
        return bool(np.isfinite(self.ground_points(bottom)).all())

    # -- world <-> pixels ---------------------------------------------------------------
    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) to the camera frame (..., 3): p_cam = R p + t."""
        return np.asarray(points_world, dtype=float) @ self.world_to_camera.T + self.translation

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) to pixels (..., 2) (perspective division, distortion,
        intrinsic matrix) and their depth along the optical axis (...).  Points behind
        the camera or outside the lens model's valid radius get NaN pixels."""
        pc = self.to_camera(points_world)
        depth = pc[..., 2]
        safe = np.where(depth > 1e-6, depth, np.nan)
        normalised = pc[..., :2] / safe[..., None]
        outside = np.linalg.norm(normalised, axis=-1) > self.lens.valid_radius
        normalised = np.where(outside[..., None], np.nan, normalised)
        return self._to_pixels(self.lens.distort(normalised)), depth

    def _to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """The intrinsic matrix: u = fx x + s y + cx, v = fy y + cy."""
        K = self.intrinsic
        return np.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2],
                         K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)

    def _from_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Inverse of the intrinsic matrix: distorted normalised coordinates."""
        K = self.intrinsic
        y = (pixels[..., 1] - K[1, 2]) / K[1, 1]
        return np.stack([(pixels[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0], y], axis=-1)

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """World directions (n, 3) of the rays through pixels (n, 2): inverse intrinsics,
        undistortion, then R^T (x, y, 1)."""
        xy = self.lens.undistort(self._from_pixels(np.asarray(pixels, dtype=float).reshape(-1, 2)))
        return np.column_stack([xy, np.ones(len(xy))]) @ self.world_to_camera

    def ground_points(self, pixels: np.ndarray) -> np.ndarray:
        """World points (n, 3) on the ground plane seen at pixels (n, 2); NaN above the
        horizon."""
        return ray_ground_intersection(self.position, self.rays(pixels))

    def ground_jacobian(self, pixels: np.ndarray) -> np.ndarray:
        """d(x, y)/d(u, v) of :meth:`ground_points` (n, 2, 2), by central differences of
        ``JACOBIAN_STEP_PX``: exact to second order in the step, and the same code for
        every lens model (whose analytic inverse Jacobians differ)."""
        pixels = np.asarray(pixels, dtype=float).reshape(-1, 2)
        h = JACOBIAN_STEP_PX
        steps = np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
        shifted = (pixels[:, None, :] + steps[None, :, :]).reshape(-1, 2)
        ground = self.ground_points(shifted)[:, :2].reshape(-1, 4, 2)
        return np.stack([(ground[:, 0] - ground[:, 1]) / (2 * h),
                         (ground[:, 2] - ground[:, 3]) / (2 * h)], axis=-1)

    # -- cylinders <-> boxes ------------------------------------------------------------
    def cylinder_boxes(self, base: np.ndarray, width: np.ndarray, height: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Image boxes (n, 4) of vertical cylinders and the depth (n,) of their base
        centres, as :meth:`PinholeCamera.cylinder_boxes`: from the projected foot to the
        projected top vertically, the diameter at the axis' depth horizontally, centred
        on the foot point.  Cylinders behind the camera get NaN boxes."""
        base = np.asarray(base, dtype=float).reshape(-1, 3)
        width = np.asarray(width, dtype=float).reshape(-1)
        top = base.copy()
        top[:, 2] += np.asarray(height, dtype=float).reshape(-1)
        (foot_px, depth), (top_px, top_depth) = self.project(base), self.project(top)
        axis_depth = 0.5 * (depth + top_depth)
        half = 0.5 * self.intrinsic[0, 0] * width / np.where(axis_depth > 1e-6, axis_depth, np.nan)
        u = foot_px[:, 0]
        return np.stack([u - half, top_px[:, 1], u + half, foot_px[:, 1]], axis=-1), depth

    def ground_cylinders(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (n, 4) to cylinder measurements (n, 5) = (x, y, z, w, h) and the foot
        point's depth (n,), from the calibration alone.

        The base is the ground point under the foot point (so z = 0, where
        :meth:`PinholeCamera.boxes_to_cylinders` puts the back-projected foot point); the
        width and height follow from the box size at the foot point's depth, as there.
        NaN rows for foot points above the horizon.
        """
        boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
        foot = np.column_stack([0.5 * (boxes[:, 0] + boxes[:, 2]), boxes[:, 3]])
        base = self.ground_points(foot)
        depth = self.to_camera(base)[:, 2]
        w = (boxes[:, 2] - boxes[:, 0]) * depth / self.intrinsic[0, 0]
        h = (boxes[:, 3] - boxes[:, 1]) * depth / self.intrinsic[1, 1]
        return np.column_stack([base, w, h]), depth


# -- loaders (the only file I/O here) ---------------------------------------------------
def load_opencv_camera(intrinsic_path: str | Path, extrinsic_path: str | Path,
                       width: int, height: int, unit_m: float = 1.0,
                       name: str | None = None) -> CalibratedCamera:
    """A camera from an OpenCV / WILDTRACK intrinsic file (``camera_matrix``,
    ``distortion_coefficients``) and extrinsic file (``rvec``, ``tvec``).  ``unit_m``:
    metres per world unit of ``tvec`` (0.01 for WILDTRACK's centimetres)."""
    K = read_opencv_matrix(intrinsic_path, "camera_matrix", (3, 3))
    dist = read_opencv_matrix(intrinsic_path, "distortion_coefficients")
    if dist.size not in (4, 5, 8):
        raise CalibrationError(f"{intrinsic_path}: distortion_coefficients: expected 4, 5 "
                               f"or 8 values (OpenCV's model), got {dist.size}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"{intrinsic_path}: camera_matrix: focal lengths must be "
                               f"positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    rvec = read_opencv_matrix(extrinsic_path, "rvec", (3,))
    tvec = read_opencv_matrix(extrinsic_path, "tvec", (3,))
    camera = CalibratedCamera(name or Path(intrinsic_path).stem, K, OpenCVLens(dist.reshape(-1)),
                              rodrigues_rotation(rvec), tvec * unit_m, int(width), int(height))
    return facing_the_ground(camera, extrinsic_path)


def facing_the_ground(camera: CalibratedCamera, path: str | Path) -> CalibratedCamera:
    """The camera, or its :meth:`~CalibratedCamera.mirrored` twin, whichever has the
    ground in front of it.

    ``cv2.projectPoints`` divides by the depth, so ``(R, t)`` and ``(-R, -t)`` project
    every point alike, and a calibration fitted to image points alone cannot tell them
    apart.  MultiviewX's extrinsics (rendered in Unity, whose world is left-handed) are
    of the second kind: p = R p_world + t puts everything the camera sees at negative
    depth.  The physical camera is then -(R p_world + t) (a matrix of determinant -1:
    the world's axes are left-handed), which places the ground in front of it.
    """
    if camera.sees_ground():
        return camera
    mirrored = camera.mirrored()
    if mirrored.sees_ground():
        return mirrored
    raise CalibrationError(f"{path}: this camera does not see the ground plane z = 0 at "
                           f"the bottom of its image (camera centre at "
                           f"{np.round(camera.position, 2).tolist()}): check rvec, tvec and "
                           f"the world unit")


def read_opencv_matrix(path: str | Path, node: str, shape: tuple[int, ...] | None = None
                       ) -> np.ndarray:
    """Matrix ``node`` of an OpenCV XML file: a FileStorage ``opencv-matrix`` (rows,
    cols, data) or, as WILDTRACK's extrinsic files have it, the numbers as the
    element's text.  Parsed with ElementTree rather than ``cv2.FileStorage``, whose
    errors on a bad file are C++ assertion dumps that do not name the node."""
    root = _xml_root(path)
    element = root.find(node)
    if element is None:
        raise CalibrationError(f"{path}: no <{node}> element (found: "
                               f"{', '.join(child.tag for child in root) or 'nothing'})")
    data = element.find("data")
    text = data.text if data is not None else element.text
    try:
        values = np.array([float(v) for v in (text or "").split()])
    except ValueError:
        raise CalibrationError(f"{path}: <{node}>: not a list of numbers: "
                               f"{(text or '').strip()[:60]!r}") from None
    if data is not None:
        try:
            rows, cols = int(element.findtext("rows")), int(element.findtext("cols"))
        except (TypeError, ValueError):
            raise CalibrationError(f"{path}: <{node}>: an opencv-matrix needs integer "
                                   f"<rows> and <cols>") from None
        if rows * cols != values.size:
            raise CalibrationError(f"{path}: <{node}>: {rows}x{cols} matrix but "
                                   f"{values.size} values")
        values = values.reshape(rows, cols)
    if shape is not None:
        if values.size != int(np.prod(shape)):
            raise CalibrationError(f"{path}: <{node}>: expected {'x'.join(map(str, shape))} "
                                   f"values, got {values.size}")
        values = values.reshape(shape)
    if not np.isfinite(values).all():
        raise CalibrationError(f"{path}: <{node}>: values must be finite")
    return values


def load_tsai_camera(path: str | Path, name: str | None = None) -> CalibratedCamera:
    """A camera from a Tsai calibration XML (PETS 2009 ``View_NNN.xml``):
    ``<Geometry width height dpx dpy ...>``, ``<Intrinsic focal kappa1 cx cy sx>`` and
    ``<Extrinsic tx ty tz rx ry rz>``, lengths in millimetres.

    Tsai's pixel is u = sx X_d / dpx + Cx, v = Y_d / dpy + Cy on the distorted sensor
    point (X_d, Y_d) in mm, so on normalised coordinates fx = sx f / dpx, fy = f / dpy
    and kappa = kappa1 f^2 (:func:`tsai_undistort`).  The world is scaled mm -> m.
    """
    root = _xml_root(path)
    geometry = _attributes(path, root, "Geometry", ("width", "height", "dpx", "dpy"))
    intrinsic = _attributes(path, root, "Intrinsic", ("focal", "kappa1", "cx", "cy", "sx"))
    extrinsic = _attributes(path, root, "Extrinsic", ("tx", "ty", "tz", "rx", "ry", "rz"))
    for table, key in (("Geometry", "dpx"), ("Geometry", "dpy"), ("Intrinsic", "focal"),
                       ("Intrinsic", "sx"), ("Geometry", "width"), ("Geometry", "height")):
        value = {"Geometry": geometry, "Intrinsic": intrinsic}[table][key]
        if not value > 0:
            raise CalibrationError(f"{path}: <{table}> {key}: must be positive, got {value}")
    f = intrinsic["focal"]
    K = np.array([[intrinsic["sx"] * f / geometry["dpx"], 0.0, intrinsic["cx"]],
                  [0.0, f / geometry["dpy"], intrinsic["cy"]],
                  [0.0, 0.0, 1.0]])
    R = tsai_rotation(extrinsic["rx"], extrinsic["ry"], extrinsic["rz"])
    t = 1e-3 * np.array([extrinsic["tx"], extrinsic["ty"], extrinsic["tz"]])
    return CalibratedCamera(name or root.get("name") or Path(path).stem, K,
                            TsaiLens(intrinsic["kappa1"] * f * f), R, t,
                            int(geometry["width"]), int(geometry["height"]))


def _xml_root(path: str | Path) -> ET.Element:
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as err:
        raise CalibrationError(f"{path}: not well-formed XML ({err})") from None


def _attributes(path, root: ET.Element, tag: str, keys: tuple[str, ...]) -> dict[str, float]:
    """Numeric attributes ``keys`` of the element ``tag`` (the root or a child)."""
    element = root if root.tag == tag else root.find(tag)
    if element is None:
        raise CalibrationError(f"{path}: no <{tag}> element")
    out = {}
    for key in keys:
        raw = element.get(key)
        if raw is None:
            raise CalibrationError(f"{path}: <{tag}>: missing attribute {key}")
        try:
            out[key] = float(raw)
        except ValueError:
            raise CalibrationError(f"{path}: <{tag}> {key}: not a number: {raw!r}") from None
        if not np.isfinite(out[key]):
            raise CalibrationError(f"{path}: <{tag}> {key}: must be finite")
    return out
