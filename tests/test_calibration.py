"""Calibrated cameras (camera_agent/calibration.py) and the depth-free measurements:
each projection model against points with known world coordinates (the MultiviewX
sample's annotations, OpenCV's own projection, a hand-computed Tsai pixel), round
trips, the propagated covariance against Monte Carlo, and the loaders' errors."""

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from camera_agent.calibration import (CalibratedCamera, CalibrationError, OpenCVLens,
                                      load_opencv_camera, load_tsai_camera,
                                      read_opencv_matrix, tsai_distort, tsai_undistort)
from camera_agent.geometry import PinholeCamera
from camera_agent.manager import CameraTracker
from camera_agent.measurement import (FOOT_POINT_STD_M, SensorNoise, boxes_isolated,
                                      frame_measurements, ground_plane_measurements)

from shared_data import data_root


DATA = data_root()
MULTIVIEWX = DATA / "multiviewx-sample" if DATA else None
PETS = DATA / "pets2009-s2l1" if DATA else None
needs_multiviewx = pytest.mark.shared_data("multiviewx-sample/calibrations",
                                           "multiviewx-sample/annotations_positions")
needs_pets = pytest.mark.shared_data("pets2009-s2l1/View_001.xml",
                                     "pets2009-s2l1/PETS2009-S2L1.xml")


def multiviewx_camera(n: int) -> CalibratedCamera:
    calib = MULTIVIEWX / "calibrations"
    return load_opencv_camera(calib / "intrinsic" / f"intr_Camera{n}.xml",
                              calib / "extrinsic" / f"extr_Camera{n}.xml", 1920, 1080)


def image_grid(cam: CalibratedCamera, step: int = 60) -> np.ndarray:
    u, v = np.meshgrid(np.arange(step / 2, cam.width, step), np.arange(step / 2, cam.height, step))
    return np.column_stack([u.ravel(), v.ravel()])


# -- OpenCV / MultiviewX -----------------------------------------------------------------
@needs_multiviewx
def test_opencv_projection_matches_cv2_in_front_of_the_camera():
    import cv2
    rng = np.random.default_rng(0)
    points = rng.uniform([0, 0, 0], [25, 16, 1.8], (2000, 3))
    for n in range(1, 7):
        cam = multiviewx_camera(n)
        px, depth = cam.project(points)
        seen = np.isfinite(px).all(axis=1)
        assert seen.sum() > 200 and (depth[seen] > 0).all()
        # cv2's rvec / tvec with the file's signs: it divides by the depth, so the mirror
        # the loader chose (see facing_the_ground) projects alike
        fs = cv2.FileStorage(str(MULTIVIEWX / "calibrations" / "extrinsic" / f"extr_Camera{n}.xml"),
                             cv2.FILE_STORAGE_READ)
        ref, _ = cv2.projectPoints(points[seen], fs.getNode("rvec").mat(), fs.getNode("tvec").mat(),
                                   cam.intrinsic, cam.lens.coefficients)
        np.testing.assert_allclose(px[seen], ref[:, 0], atol=1e-6)


@needs_multiviewx
def test_multiviewx_cameras_stand_above_the_ground_looking_at_it():
    for n in range(1, 7):
        cam = multiviewx_camera(n)
        assert cam.position[2] == pytest.approx(2.5, abs=0.01)  # the dataset's 2.5 m poles
        assert cam.sees_ground()
        # forward axis points down a little: the ground is in front, not behind
        assert cam.rotation[2, 0] < 0


@needs_multiviewx
def test_multiviewx_foot_points_land_on_the_annotated_positions():
    """Unoccluded people (boxes overlapping no other in that view): the bottom centre
    of the annotated box, through the calibration, lands within 0.3 m of the annotated
    grid position.  Far away one pixel of the annotation's integer rounding covers a
    few decimetres of ground itself, so there the bound is 0.3 m plus that pixel."""
    errors, pixel_extent = [], []
    for path in sorted((MULTIVIEWX / "annotations_positions").glob("*.json")):
        people = json.loads(path.read_text())
        for v in range(6):
            cam = multiviewx_camera(v + 1)
            rows = [(p["positionID"], [p["views"][v][k] for k in ("xmin", "ymin", "xmax", "ymax")])
                    for p in people if p["views"][v]["xmin"] != -1]
            cells = np.array([r[0] for r in rows])
            boxes = np.array([r[1] for r in rows], dtype=float)
            alone = boxes_isolated(boxes)
            cyl, _ = cam.ground_cylinders(boxes[alone])
            truth = np.column_stack([(cells[alone] % 1000) / 40, (cells[alone] // 1000) / 40])
            errors.append(np.linalg.norm(cyl[:, :2] - truth, axis=1))
            foot = np.column_stack([0.5 * (boxes[alone, 0] + boxes[alone, 2]), boxes[alone, 3]])
            pixel_extent.append(np.linalg.norm(cam.ground_jacobian(foot)[:, :, 1], axis=1))
    errors, pixel_extent = np.concatenate(errors), np.concatenate(pixel_extent)
    assert len(errors) > 250
    assert np.median(errors) < 0.15
    assert np.mean(errors <= 0.3) > 0.99
    assert (errors <= 0.3 + pixel_extent).all()


@needs_multiviewx
@pytest.mark.parametrize("n", range(1, 7))
def test_ground_points_and_projection_are_inverse(n):
    cam = multiviewx_camera(n)
    pixels = image_grid(cam)
    ground = cam.ground_points(pixels)
    hit = np.isfinite(ground).all(axis=1)
    assert hit.mean() > 0.5 and (ground[hit, 2] == 0).all()
    back, depth = cam.project(ground[hit])
    np.testing.assert_allclose(back, pixels[hit], atol=1e-3)
    assert (depth > 0).all()


def test_rays_above_the_horizon_meet_no_ground():
    # a level camera 2 m up: the upper half of the image looks at the sky
    cam = CalibratedCamera("level", np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]]),
                           OpenCVLens(np.zeros(5)),
                           np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]),
                           np.array([0.0, 2.0, 0.0]), 1280, 720)
    assert cam.position == pytest.approx([0, 0, 2])
    ground = cam.ground_points(np.array([[640.0, 100.0], [640.0, 700.0]]))
    assert np.isnan(ground[0]).all()
    # 340 px below the centre at f = 800: the ground 2 m down at 2 * 800 / 340 m
    assert ground[1] == pytest.approx([2 * 800 / 340, 0, 0])


# -- the measurement covariance ------------------------------------------------------------
@needs_multiviewx
def test_ground_covariance_grows_with_distance_and_matches_monte_carlo():
    cam = multiviewx_camera(2)  # at (4.4, 0.76), looking into the area
    noise = SensorNoise(box_noise_frac=0.02)
    direction = np.array([0.6, 0.8])
    ranges = np.array([4.0, 8.0, 12.0, 16.0])
    base = np.column_stack([cam.position[:2] + ranges[:, None] * direction, np.zeros(4)])
    boxes, _ = cam.cylinder_boxes(base, np.full(4, 0.5), np.full(4, 1.8))
    meas = ground_plane_measurements(cam, boxes, np.zeros((4, 8), np.float32), noise)
    assert len(meas) == 4
    np.testing.assert_allclose(meas.z[:, :2], base[:, :2], atol=0.05)
    # a pixel covers more ground the farther the person: the ellipse grows (the box
    # shrinks as 1/range, the ground per pixel as range^2) and stretches along the ray
    area = np.sqrt(np.linalg.det(meas.R[:, :2, :2]))
    along = np.einsum("i,nij,j->n", direction, meas.R[:, :2, :2], direction)
    assert (np.diff(area) > 0).all() and (np.diff(along) > 0).all()
    # Monte Carlo: the foot point's noise (u the mean of two corners, v one corner),
    # plus where the person stands about it (FOOT_POINT_STD_M)
    rng = np.random.default_rng(1)
    sigma = noise.box_noise_frac * (boxes[:, 3] - boxes[:, 1])
    foot = np.column_stack([0.5 * (boxes[:, 0] + boxes[:, 2]), boxes[:, 3]])
    for k in range(4):
        samples = foot[k] + rng.standard_normal((20000, 2)) * [sigma[k] / np.sqrt(2), sigma[k]]
        empirical = np.cov(cam.ground_points(samples)[:, :2].T) + FOOT_POINT_STD_M ** 2 * np.eye(2)
        np.testing.assert_allclose(meas.R[k, :2, :2], empirical, rtol=0.1,
                                   atol=0.05 * np.abs(empirical).max())


@needs_multiviewx
def test_ground_measurements_of_the_sensor_model_are_consistent():
    """The MultiviewX sample's annotated boxes through the replay's sensor model: the
    ground measurements' position errors against the annotated positions, in their own
    R, have the mean (2) and median (1.39) of a chi-square with 2 dof.  Without
    ``FOOT_POINT_STD_M`` they are 3.8 and 2.5: R too small, gates too tight."""
    from services.metrics import iou_matrix
    from services.replay import Grid, _detections, read_wildtrack
    from sim_bridge.sensor import AppearanceModel, CameraSensor
    from sim_bridge.site import SensorModel
    from sim_bridge.world import World
    dataset = read_wildtrack(MULTIVIEWX, Grid())
    model = SensorModel()
    noise = SensorNoise(model.box_noise_frac, model.depth_noise_rel, model.depth_noise_abs)
    appearance_seq, sensor_seq = np.random.SeedSequence(0).spawn(2)
    appearance = AppearanceModel(model, appearance_seq)
    nees = []
    for v, (c, cam) in enumerate(dataset.cameras.items()):
        sensor = CameraSensor(c, cam, model, appearance, World.sensor_rng(sensor_seq, c))
        for frame in dataset.frames:
            _, boxes, _, feats = _detections(sensor, cam, frame, v)
            meas = ground_plane_measurements(cam, boxes, feats, noise)
            # a detection is the person whose annotated box it overlaps most
            shown = np.flatnonzero(np.isfinite(frame.boxes[:, v, 0]))
            truth = frame.positions[shown][iou_matrix(meas.boxes, frame.boxes[shown, v]).argmax(axis=1)]
            err = meas.z[:, :2] - truth
            nees.append(np.einsum("ni,ni->n", err, np.linalg.solve(meas.R[:, :2, :2], err[..., None])[..., 0]))
    nees = np.concatenate(nees)
    nees = nees[nees < 30]  # false positives and boxes given to a neighbour
    assert len(nees) > 800
    assert 1.5 < nees.mean() < 2.5
    assert 1.0 < np.median(nees) < 1.8


@needs_multiviewx
def test_observe_without_depth_tracks_on_the_ground():
    cam = multiviewx_camera(2)
    base = np.array([[8.0, 6.0, 0.0], [12.0, 9.0, 0.0]])
    tracker = CameraTracker("Camera2", feature_dim=4)
    features = np.eye(2, 4, dtype=np.float32)
    for frame in range(3):
        base[:, 0] += 0.3
        boxes, _ = cam.cylinder_boxes(base, np.full(2, 0.5), np.full(2, 1.8))
        tracker.observe(frame, 0.5 * frame, cam, boxes, None, features)
        tracker.fuse([])
    est = tracker.estimates()
    assert len(est.ids) == 2
    np.testing.assert_allclose(np.sort(est.x[:, 0]), base[:, 0], atol=0.1)


def test_a_pinhole_without_depth_is_its_own_calibration():
    """A monocular ideal camera: the pinhole and its calibration project alike, and a
    box without depth lands on the ground where the person stands."""
    cam = PinholeCamera.from_fov(1440, 900, 90.0, (0, 0, 6), 30.0, 20.0)
    calibrated = CalibratedCamera.from_pinhole(cam)
    people = np.array([[12.0, 6.0, 0.0], [9.0, 2.0, 1.7]])
    for got, want in zip(calibrated.project(people), cam.project(people)):
        np.testing.assert_allclose(got, want, atol=1e-9)
    base = np.array([[12.0, 6.0, 0.0]])
    boxes, _ = cam.cylinder_boxes(base, np.full(1, 0.5), np.full(1, 1.8))
    meas = frame_measurements(cam, boxes, None, np.zeros((1, 4), np.float32), SensorNoise())
    np.testing.assert_allclose(meas.z[0, :2], base[0, :2], atol=0.05)
    # the height is read off the box at the near foot point's depth, a little short
    np.testing.assert_allclose(meas.z[0, 4], 1.8, atol=0.15)


# -- Tsai / PETS 2009 --------------------------------------------------------------------
@needs_pets
def test_tsai_world_origin_projects_where_computed_by_hand():
    """World origin: camera coordinates are T = (828.732, -3175.480, 35469.299) mm;
    undistorted sensor point X_u = f x / z = 0.129789, Y_u = -0.497318 mm (r_u =
    0.513975); kappa1 r_d^3 + r_d = r_u gives r_d = 0.513284, so X_d = 0.129615,
    Y_d = -0.496649; u = sx X_d / dpx + Cx = 351.872, v = Y_d / dpy + Cy = 175.760."""
    cam = load_tsai_camera(PETS / "View_001.xml")
    px, depth = cam.project(np.zeros((1, 3)))
    np.testing.assert_allclose(px[0], [351.872, 175.760], atol=2e-3)
    assert depth[0] == pytest.approx(35.4693, abs=1e-4)


@needs_pets
def test_tsai_round_trip_and_plausible_people():
    cam = load_tsai_camera(PETS / "View_001.xml")
    assert (cam.width, cam.height) == (768, 576) and cam.position[2] > 2
    pixels = image_grid(cam, 24)
    ground = cam.ground_points(pixels)
    hit = np.isfinite(ground).all(axis=1)
    assert hit.mean() > 0.9
    back, _ = cam.project(ground[hit])
    np.testing.assert_allclose(back, pixels[hit], atol=1e-6)
    # the hand-labelled people of the sequence are people-sized on the ground
    root = ET.parse(PETS / "PETS2009-S2L1.xml").getroot()
    b = np.array([[float(x.get(k)) for k in ("xc", "yc", "w", "h")]
                  for x in root.iter("box")][::20])
    boxes = np.column_stack([b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2,
                             b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2])
    inside = boxes[:, 3] < cam.height - 2
    cyl, _ = cam.ground_cylinders(boxes[inside])
    assert 1.5 < np.median(cyl[:, 4]) < 2.0
    assert 0.4 < np.median(cyl[:, 3]) < 1.0


def test_tsai_distortion_inverse():
    xy = np.random.default_rng(2).uniform(-0.6, 0.6, (500, 2))
    for kappa in (0.16, -0.05):
        np.testing.assert_allclose(tsai_undistort(tsai_distort(xy, kappa), kappa), xy, atol=1e-12)


# -- the loaders' errors ----------------------------------------------------------------
def test_missing_calibration_file_is_named(tmp_path):
    with pytest.raises(CalibrationError, match=r"nope\.xml: calibration file not found"):
        load_tsai_camera(tmp_path / "nope.xml")
    with pytest.raises(CalibrationError, match="not found"):
        load_opencv_camera(tmp_path / "intr.xml", tmp_path / "extr.xml", 1920, 1080)


def test_malformed_calibration_files(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<opencv_storage><rvec>1 2 3</rvec>")
    with pytest.raises(CalibrationError, match="bad.xml: not well-formed XML"):
        read_opencv_matrix(bad, "rvec")
    bad.write_text("<opencv_storage><rvec>1 2 x</rvec></opencv_storage>")
    with pytest.raises(CalibrationError, match=r"<rvec>: not a list of numbers"):
        read_opencv_matrix(bad, "rvec", (3,))
    bad.write_text("<opencv_storage><rvec>1 2</rvec></opencv_storage>")
    with pytest.raises(CalibrationError, match=r"<rvec>: expected 3 values, got 2"):
        read_opencv_matrix(bad, "rvec", (3,))
    with pytest.raises(CalibrationError, match=r"no <tvec> element \(found: rvec\)"):
        read_opencv_matrix(bad, "tvec", (3,))
    bad.write_text('<opencv_storage><m type_id="opencv-matrix"><rows>2</rows><cols>2</cols>'
                   "<dt>d</dt><data>1 2 3</data></m></opencv_storage>")
    with pytest.raises(CalibrationError, match=r"2x2 matrix but 3 values"):
        read_opencv_matrix(bad, "m")
    tsai = tmp_path / "View.xml"
    tsai.write_text('<Camera><Geometry width="768" height="576" dpx="0.005" dpy="0.005"/>'
                    '<Intrinsic focal="5" kappa1="0" cx="384" cy="288"/>'
                    '<Extrinsic tx="0" ty="0" tz="1" rx="0" ry="0" rz="0"/></Camera>')
    with pytest.raises(CalibrationError, match=r"View.xml: <Intrinsic>: missing attribute sx"):
        load_tsai_camera(tsai)


@needs_multiviewx
def test_plain_xml_extrinsics_read_like_filestorage(tmp_path):
    """WILDTRACK's extrinsic files hold the numbers as text (<rvec>a b c</rvec>); they
    give the same camera as the FileStorage matrices, and a centimetre world scales."""
    calib = MULTIVIEWX / "calibrations"
    rvec = read_opencv_matrix(calib / "extrinsic" / "extr_Camera3.xml", "rvec", (3,))
    tvec = read_opencv_matrix(calib / "extrinsic" / "extr_Camera3.xml", "tvec", (3,))
    plain = tmp_path / "extr_Camera3.xml"
    plain.write_text(f"<?xml version=\"1.0\"?>\n<opencv_storage>\n"
                     f"<rvec>{' '.join(map(repr, rvec.tolist()))}</rvec>\n"
                     f"<tvec>{' '.join(map(repr, (100 * tvec).tolist()))}</tvec>\n</opencv_storage>\n")
    ref = multiviewx_camera(3)
    cam = load_opencv_camera(calib / "intrinsic" / "intr_Camera3.xml", plain, 1920, 1080,
                             unit_m=0.01)
    np.testing.assert_allclose(cam.position, ref.position, atol=1e-9)
    np.testing.assert_allclose(cam.world_to_camera, ref.world_to_camera, atol=1e-12)


def test_a_camera_that_sees_no_ground_is_an_error(tmp_path):
    intr = tmp_path / "intr_A.xml"
    intr.write_text('<opencv_storage><camera_matrix type_id="opencv-matrix"><rows>3</rows>'
                    "<cols>3</cols><dt>d</dt><data>800 0 640 0 800 360 0 0 1</data>"
                    '</camera_matrix><distortion_coefficients type_id="opencv-matrix">'
                    "<rows>1</rows><cols>5</cols><dt>d</dt><data>0 0 0 0 0</data>"
                    "</distortion_coefficients></opencv_storage>")
    extr = tmp_path / "extr_A.xml"
    # optical axis along world z with the camera on the ground: no ray meets z = 0
    extr.write_text("<opencv_storage><rvec>0 0 0</rvec><tvec>0 0 0</tvec></opencv_storage>")
    with pytest.raises(CalibrationError, match="extr_A.xml: this camera does not see the ground"):
        load_opencv_camera(intr, extr, 1280, 720)
