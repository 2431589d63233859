"""The sensor model: occlusion, detection probability, noise levels, false positives,
appearance statistics and determinism."""

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera
from sim_bridge.sensor import (AppearanceModel, CameraSensor, truth_boxes,
                               visible_fractions)
from sim_bridge.site import SensorModel, load_site
from sim_bridge.walkers import GroundTruth
from sim_bridge.world import World

# A level camera 1 m up at the origin looking along +x: focal 720 px, centre (720, 450).
CAMERA = PinholeCamera.from_fov(1440, 900, 90, [0.0, 0.0, 1.0], 0.0, 0.0)


def people(xy, heights=None, headings=None) -> GroundTruth:
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    n = len(xy)
    return GroundTruth(
        frame=0, time=0.0, ids=np.arange(n, dtype=np.int64),
        positions=np.column_stack([xy, np.zeros(n)]), velocities=np.zeros((n, 2)),
        headings=np.zeros(n) if headings is None else np.asarray(headings, dtype=float),
        radii=np.full(n, 0.3),
        heights=np.full(n, 1.7) if heights is None else np.asarray(heights, dtype=float),
        classes=np.zeros(n, dtype=np.int64))


def sensor(seed=0, **overrides) -> CameraSensor:
    model = SensorModel(**overrides)
    return CameraSensor("cam", CAMERA, model, AppearanceModel(model, np.random.SeedSequence(1)),
                        np.random.default_rng(seed))


def repeat(s: CameraSensor, truth: GroundTruth, frames: int):
    return [s.observe(truth) for _ in range(frames)]


def test_hand_worked_occlusion():
    # A at 10 m: box u in [698.4, 741.6], v in [399.6, 522].  B at 20 m straight behind:
    # u in [709.2, 730.8], v in [424.8, 486], entirely inside A's box.  C at 20 m with
    # y = -0.6 m: centre u = 741.6, so exactly its left half lies behind A.
    truth = people([[10, 0], [20, 0], [20, -0.6]])
    boxes, depth = CAMERA.cylinder_boxes(truth.positions, 2 * truth.radii, truth.heights)
    assert boxes[0] == pytest.approx([698.4, 399.6, 741.6, 522.0])
    assert boxes[1] == pytest.approx([709.2, 424.8, 730.8, 486.0])
    visible, occluded, occluder = visible_fractions(boxes, depth, 1440, 900)
    assert visible.tolist() == [1.0, 0.0, 0.5]
    assert occluded.tolist() == [0.0, 1.0, 0.5]
    assert occluder.tolist() == [-1, 0, 0]


def test_out_of_image_counts_as_hidden():
    boxes = np.array([[-50.0, 100.0, 50.0, 300.0], [100.0, 100.0, 200.0, 300.0]])
    visible, occluded, _ = visible_fractions(boxes, np.array([5.0, 5.0]), 1440, 900)
    assert visible.tolist() == [0.5, 1.0] and occluded.tolist() == [0.0, 0.0]


def test_detection_rates():
    # Unoccluded people in range, one at 55 m (too far), one 1 m tall at 40 m (18 px),
    # one behind the camera and one fully hidden behind the first.
    truth = people([[8, 3], [15, -6], [30, 8], [55, 0], [40, 0], [-10, 0], [16, 6]],
                   heights=[1.7, 1.7, 1.7, 1.7, 1.0, 1.7, 1.7])
    frames = repeat(sensor(false_positive_rate=0.0), truth, 2000)
    rate = np.mean([np.isin(np.arange(7), f.truth_ids) for f in frames], axis=0)
    assert rate[:3] == pytest.approx([0.9] * 3, abs=0.03)
    assert rate[3:6].tolist() == [0.0, 0.0, 0.0]
    assert rate[6] == 0.0  # (16, 6) is straight behind (8, 3)


def test_partial_occlusion_lowers_detection_linearly():
    # C is half hidden: p = 0.9 * (0.5 - 0.3) / 0.7
    truth = people([[10, 0], [20, -0.6]])
    frames = repeat(sensor(false_positive_rate=0.0), truth, 4000)
    rate = np.mean([1 in f.truth_ids for f in frames])
    assert rate == pytest.approx(0.9 * 0.2 / 0.7, abs=0.025)


def test_box_and_depth_noise():
    truth = people([[10, 0]])
    true_box, true_depth = CAMERA.cylinder_boxes(truth.positions, [0.6], [1.7])
    frames = [f for f in repeat(sensor(false_positive_rate=0.0), truth, 3000) if len(f.boxes)]
    boxes = np.concatenate([f.boxes for f in frames])
    depth = np.concatenate([f.depth for f in frames])
    height = true_box[0, 3] - true_box[0, 1]
    assert (boxes - true_box).mean(axis=0) == pytest.approx([0] * 4, abs=0.5)
    assert (boxes - true_box).std(axis=0) == pytest.approx([0.05 * height] * 4, rel=0.06)
    expected = 0.02 * CAMERA.distance_to(truth.positions)[0] + 0.05
    assert depth.mean() == pytest.approx(true_depth[0], abs=0.02)
    assert depth.std() == pytest.approx(expected, rel=0.06)
    assert frames[0].features.dtype == np.float32 and frames[0].features.shape == (1, 512)


def test_false_positives_are_poisson():
    s = sensor()
    frames = repeat(s, people(np.zeros((0, 2))), 3000)
    counts = np.array([len(f.boxes) for f in frames])
    assert counts.mean() == pytest.approx(0.5, abs=0.05)
    assert counts.var() == pytest.approx(0.5, abs=0.08)
    fp = [f for f in frames if len(f.boxes)]
    boxes = np.concatenate([f.boxes for f in fp])
    assert (np.concatenate([f.truth_ids for f in fp]) == -1).all()
    assert ((boxes[:, 0] >= 0) & (boxes[:, 2] <= 1440) & (boxes[:, 3] <= 900)).all()
    # depth consistent with a person standing on the ground at the foot point
    cyl = CAMERA.boxes_to_cylinders(boxes, np.concatenate([f.depth for f in fp]))
    assert np.median(np.abs(cyl[:, 2])) < 0.5
    norms = np.linalg.norm(np.concatenate([f.features for f in fp]), axis=1)
    assert norms == pytest.approx(1.0, abs=1e-5)


def test_appearance_cosine_means():
    model = SensorModel()
    app = AppearanceModel(model, np.random.SeedSequence(5))
    rng = np.random.default_rng(0)
    ids = np.arange(300)
    a = app.features(ids, rng.uniform(0, 2 * np.pi, 300), rng)
    b = app.features(ids, rng.uniform(0, 2 * np.pi, 300), rng)
    same = np.sum(a * b, axis=1).mean()
    other = (a @ b.T)[~np.eye(300, dtype=bool)].mean()
    assert same == pytest.approx(0.75, abs=0.05)
    assert other == pytest.approx(0.4, abs=0.05)
    assert np.linalg.norm(a, axis=1) == pytest.approx(1.0)
    # the same view of a person is more alike than the opposite view
    front, back = app.clean(ids, np.zeros(300)), app.clean(ids, np.full(300, np.pi))
    assert np.sum(front * app.clean(ids, np.full(300, 0.1)), axis=1).mean() > \
        np.sum(front * back, axis=1).mean() + 0.1


def test_occluded_feature_mixes_occluder():
    truth = people([[10, 0], [20, -0.6]])
    frames = repeat(sensor(false_positive_rate=0.0), truth, 600)
    pairs = [f for f in frames if set(f.truth_ids.tolist()) == {0, 1}]
    front = np.stack([f.features[f.truth_ids == 0][0] for f in pairs])
    hidden = np.stack([f.features[f.truth_ids == 1][0] for f in pairs])
    assert np.sum(front * hidden, axis=1).mean() > 0.6  # > appearance_other, pulled to A


def test_truth_boxes():
    truth = people([[10, 0], [20, 0], [60, 0], [-5, 0], [3, 20]])
    ids, boxes, ranges = truth_boxes(CAMERA, truth, 50.0)
    assert ids.tolist() == [0, 1]  # 60 m too far, one behind, one outside the image
    assert ranges == pytest.approx(CAMERA.distance_to(truth.positions[:2]))
    assert boxes.shape == (2, 4)


def test_world_is_deterministic_and_streams_independent():
    site = load_site("street-sparse")
    runs = [list(World(site, seed=4, frames=20)) for _ in range(2)]
    for (ta, fa), (tb, fb) in zip(*runs):
        assert np.array_equal(ta.positions, tb.positions)
        for cid in fa:
            assert np.array_equal(fa[cid].boxes, fb[cid].boxes)
            assert np.array_equal(fa[cid].features, fb[cid].features)
    extra = site.model_copy(update={"cameras": site.cameras + [site.cameras[0].model_copy(
        update={"id": "cam4"})]})
    more = list(World(extra, seed=4, frames=20))
    for (ta, fa), (tb, fb) in zip(runs[0], more):
        assert np.array_equal(ta.positions, tb.positions)
        assert np.array_equal(fa["cam1"].boxes, fb["cam1"].boxes)
    other = list(World(site, seed=5, frames=20))
    assert not np.array_equal(other[-1][0].positions, runs[0][-1][0].positions)


def test_world_frame_contents():
    world = World(load_site("street-busy"), seed=0, frames=3)
    steps = list(world)
    assert len(steps) == 3 and set(world.cameras) == {"cam1", "cam2", "cam3"}
    truth, frames = steps[2]
    assert truth.frame == 2 and truth.time == 0.5
    f = frames["cam2"]
    assert (f.camera_id, f.frame, f.time) == ("cam2", 2, 0.5)
    n = len(f.boxes)
    assert f.boxes.shape == (n, 4) and f.depth.shape == (n,) and f.truth_ids.dtype == np.int64
    assert f.features.shape == (n, 512) and f.features.dtype == np.float32
