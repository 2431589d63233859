"""Eq. (1)-(2) and the cylinder/box maps, against hand-worked cases."""

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera, rotation_from_yaw_pitch
from camera_agent.manager import CameraTracker
from camera_agent.measurement import (SensorNoise, boxes_isolated, boxes_unoccluded,
                                      cylinder_measurements, frame_measurements,
                                      pose_uncertainty_covariance)
from camera_agent.tracks import TrackerConfig


def level_camera(yaw_deg=0.0, pitch_deg=0.0, position=(0.0, 0.0, 0.0)):
    return PinholeCamera.from_fov(1440, 900, 90.0, position, yaw_deg, pitch_deg)


def test_focal_from_field_of_view():
    assert level_camera().focal == pytest.approx(720.0)


def test_rotation_is_proper_and_axes_are_forward_right_down():
    R = rotation_from_yaw_pitch(np.radians(90), 0.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-12)   # looks along +y
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-12)   # right is +x
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # down


def test_eq1_eq2_hand_worked():
    # Camera at (1, 2, 5) looking along +x, level.  Pixel (cx + 72, cy + 36) at depth 10:
    # eq. (1): x_r = 10, y_r = 10/720*72 = 1, z_r = 10/720*36 = 0.5 (right, down);
    # eq. (2): world = (1 + 10, 2 - 1, 5 - 0.5).
    cam = level_camera(position=(1.0, 2.0, 5.0))
    p = cam.backproject(np.array([[720 + 72.0, 450 + 36.0]]), np.array([10.0]))
    np.testing.assert_allclose(p[0], [11.0, 1.0, 4.5])
    px, d = cam.project(p)
    np.testing.assert_allclose(px[0], [792.0, 486.0])
    assert d[0] == pytest.approx(10.0)


def test_boxes_to_cylinders_inverts_cylinder_boxes():
    cam = PinholeCamera.from_fov(1440, 900, 90.0, (0, 0, 6), 30.0, 15.0)
    base = np.array([[12.0, 8.0, 0.0], [25.0, 10.0, 0.0]])
    boxes, depth = cam.cylinder_boxes(base, np.array([0.6, 0.6]), np.array([1.8, 1.6]))
    cyl = cam.boxes_to_cylinders(boxes, depth)
    np.testing.assert_allclose(cyl[:, :3], base, atol=1e-9)
    np.testing.assert_allclose(cyl[:, 3], 0.6, rtol=0.02)
    np.testing.assert_allclose(cyl[:, 4], [1.8, 1.6], rtol=0.05)


def test_measurement_covariance_matches_monte_carlo_propagation():
    # R must be what eq. (1)-(2) do to the sensor's noise: draw noisy corners and depth,
    # back-project, and compare the empirical covariance of the foot point with R.
    rng = np.random.default_rng(0)
    cam = PinholeCamera.from_fov(1440, 900, 90.0, (0, 0, 6), 20.0, 20.0)
    noise = SensorNoise()
    for base in ([12.0, 9.0, 0.0], [30.0, -4.0, 0.0]):
        box, depth = cam.cylinder_boxes(np.array([base]), np.array([0.6]), np.array([1.8]))
        meas = cylinder_measurements(cam, box, depth, np.zeros((1, 4)), noise)
        k = 40000
        h = box[0, 3] - box[0, 1]
        boxes = box + noise.box_noise_frac * h * rng.standard_normal((k, 4))
        rng_m = cam.distance_to(np.array(base))
        depths = depth + (noise.depth_noise_rel * rng_m + noise.depth_noise_abs) * rng.standard_normal(k)
        cyl = cam.boxes_to_cylinders(boxes, depths)
        empirical = np.cov(cyl[:, :3].T)
        np.testing.assert_allclose(meas.R[0, :3, :3], empirical, rtol=0.1,
                                   atol=0.05 * np.abs(empirical).max())
        assert np.allclose(meas.z[0, :3], base, atol=1e-6)


def test_measurement_covariance_grows_with_range():
    cam = level_camera(position=(0.0, 0.0, 4.0))
    base = np.array([[10.0, 0.0, 0.0], [40.0, 0.0, 0.0]])
    boxes, depth = cam.cylinder_boxes(base, np.full(2, 0.6), np.full(2, 1.8))
    meas = cylinder_measurements(cam, boxes, depth, np.zeros((2, 4)), SensorNoise())
    # along the viewing ray (+x here) the depth noise grows with range; across it the
    # pixel noise (a fraction of a box that shrinks with range) stays the same in metres
    assert meas.R[1, 0, 0] > 5 * meas.R[0, 0, 0]
    assert meas.R[1, 1, 1] == pytest.approx(meas.R[0, 1, 1])
    assert meas.R[1, 0, 0] > 10 * meas.R[1, 1, 1]


def test_pose_uncertainty_covariance_hand_worked():
    # a heading error psi turns a point straight ahead at range r by r psi sideways; a
    # point to the left (+y) moves along -x; a position error moves every point by itself
    r, yaw_std = 20.0, np.radians(2.0)
    ahead, left = pose_uncertainty_covariance(np.array([[r, 0.0], [0.0, r]]), 0.0, yaw_std)
    np.testing.assert_allclose(ahead, np.diag([0.0, r ** 2 * yaw_std ** 2, 0.0]))
    np.testing.assert_allclose(left, np.diag([r ** 2 * yaw_std ** 2, 0.0, 0.0]))
    diagonal = pose_uncertainty_covariance(np.array([[3.0, 4.0]]), 0.5, 0.1)[0]
    # d_perp = (-4, 3): covariance 0.01 * [[16, -12], [-12, 9]] + 0.25 I on x, y, z
    np.testing.assert_allclose(diagonal, [[0.41, -0.12, 0.0], [-0.12, 0.34, 0.0],
                                          [0.0, 0.0, 0.25]])


def test_a_drones_pose_uncertainty_widens_its_r_and_a_calibrated_cameras_is_todays():
    cam = level_camera(position=(0.0, 0.0, 4.0))
    base = np.array([[15.0, 0.0, 0.0]])
    boxes, depth = cam.cylinder_boxes(base, np.full(1, 0.6), np.full(1, 1.8))
    today = cylinder_measurements(cam, boxes, depth, np.zeros((1, 4)), SensorNoise())
    calibrated = frame_measurements(cam, boxes, depth, np.zeros((1, 4)), SensorNoise())
    np.testing.assert_array_equal(calibrated.R, today.R)
    drone = frame_measurements(cam, boxes, depth, np.zeros((1, 4)),
                               SensorNoise(pose_position_std_m=0.5, pose_yaw_std_deg=2.0))
    added = drone.R - today.R
    lateral = 0.5 ** 2 + 15.0 ** 2 * np.radians(2.0) ** 2  # straight ahead: +y is lateral
    np.testing.assert_allclose(added[0, :3, :3], np.diag([0.25, lateral, 0.25]), atol=1e-9)
    np.testing.assert_array_equal(added[0, 3:], 0.0)  # width, height: the pose moves no box
    np.testing.assert_array_equal(drone.z, today.z)


def test_a_box_clipped_to_a_sliver_is_dropped_not_fatal():
    cam = level_camera(position=(0.0, 0.0, 4.0))
    boxes, depth = cam.cylinder_boxes(np.array([[10.0, 0.0, 0.0], [12.0, 2.0, 0.0]]),
                                      np.full(2, 0.6), np.full(2, 1.8))
    boxes[1, 1] = boxes[1, 3]  # a person at the image border, clipped to zero height
    feats = np.eye(2, 4, dtype=np.float32)
    meas = cylinder_measurements(cam, boxes, depth, feats, SensorNoise())
    assert len(meas) == 1 and np.linalg.matrix_rank(meas.R[0]) == 5
    np.testing.assert_array_equal(meas.boxes, boxes[:1])
    np.testing.assert_array_equal(meas.features, feats[:1])
    # a tracker fed such a frame goes on (it used to be born with a singular covariance)
    tr = CameraTracker("a", feature_dim=4)
    for k in range(3):
        tr.observe(k, 0.25 * k, cam, boxes, depth, feats)
        tr.fuse([])
    assert len(tr.estimates().ids) == 1


def test_isolated_boxes():
    boxes = np.array([[0, 0, 10, 10], [5, 5, 15, 15], [100, 0, 110, 10]], float)
    np.testing.assert_array_equal(boxes_isolated(boxes), [False, False, True])


def test_unoccluded_boxes_are_those_no_nearer_box_overlaps():
    # a group of three (the front one at 5 m overlaps both behind it, which overlap each
    # other too: 7 m over 9 m), and a lone box
    boxes = np.array([[0, 0, 10, 30], [5, 0, 15, 20], [12, 0, 22, 15], [100, 0, 110, 10]],
                     float)
    depth = np.array([5.0, 7.0, 9.0, 30.0])
    np.testing.assert_array_equal(boxes_unoccluded(boxes, depth), [True, False, False, True])
    # the third box overlaps only the second: with the second farther, it is in front
    np.testing.assert_array_equal(boxes_unoccluded(boxes, np.array([5.0, 9.0, 7.0, 30.0])),
                                  [True, False, True, True])
    np.testing.assert_array_equal(boxes_unoccluded(boxes[:0], depth[:0]), [])


@pytest.mark.parametrize("front_boxes", [False, True])
def test_galleries_take_the_front_box_of_a_group_only_when_asked(front_boxes):
    """``TrackerConfig.gallery_front_boxes``: the nearer of two overlapping people feeds
    its tracker's gallery; the one behind it (appearance mixed with the front one's)
    never does; with the switch off neither does."""
    cam = level_camera(position=(0.0, 0.0, 4.0))
    base = np.array([[8.0, 0.0, 0.0], [12.0, 0.3, 0.0], [10.0, 6.0, 0.0]])
    boxes, depth = cam.cylinder_boxes(base, np.full(3, 0.6), np.full(3, 1.8))
    assert not boxes_isolated(boxes)[:2].any() and boxes_isolated(boxes)[2]
    feats = np.eye(3, 8, dtype=np.float32)
    tr = CameraTracker("a", TrackerConfig(gallery_front_boxes=front_boxes), feature_dim=8)
    tr.observe(0, 0.0, cam, boxes, depth, feats)
    galleried = {int(np.argmax(tr.tracks.gallery[k][tr.tracks.gallery_valid[k]][0]))
                 for k in np.flatnonzero(tr.tracks.gallery_valid.any(axis=1))}
    assert galleried == ({0, 2} if front_boxes else {2})
