"""The simulated logo classifier: geometry of a view, what a good, a far and an oblique
view tell, broadcasting, its site settings and its outputs in the sensor frames."""

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera
from sim_bridge.classifier import (ClassifierParams, class_probabilities, facing_cosine,
                                   logo_pixels, lookalike_of, resolution, softmax)
from sim_bridge.sensor import AppearanceModel, CameraSensor
from sim_bridge.site import SensorModel, load_site
from sim_bridge.walkers import GroundTruth
from sim_bridge.world import World
from site_files import assert_site_error, street_variant

PARAMS = ClassifierParams()
DRAWS = 2000


def mean_probs(true_class, logo_px, visible, facing, seed=0):
    """Average classifier output over DRAWS noisy observations of one view."""
    rng = np.random.default_rng(seed)
    probs, observed = class_probabilities(np.full(DRAWS, true_class), logo_px, visible,
                                          facing, rng, PARAMS)
    assert observed.all()
    return probs.mean(axis=0)


def test_lookalike_pairs():
    assert lookalike_of(np.arange(6)).tolist() == [1, 0, 3, 2, 5, 4]
    classes = np.random.default_rng(0).integers(0, 6, (3, 4))
    assert (lookalike_of(lookalike_of(classes)) == classes).all()
    assert (lookalike_of(classes) != classes).all()
    with pytest.raises(ValueError, match="integers"):
        lookalike_of(np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="even"):
        ClassifierParams(classes=5)


def test_logo_pixels_hand_worked():
    # 0.3 m at 9 m through a 720 px focal length: 0.3 * 720 / 9 = 24 px, a third of the
    # way from px_min 16 to px_full 40; at 4.5 m 48 px (fully resolved); behind: 0.
    px = logo_pixels(720.0, np.array([9.0, 4.5, -2.0]), PARAMS)
    assert px.tolist() == pytest.approx([24.0, 48.0, 0.0])
    assert resolution(px, PARAMS).tolist() == pytest.approx([1 / 3, 1.0, 0.0])
    with pytest.raises(ValueError, match="focal"):
        logo_pixels(0.0, 5.0, PARAMS)
    with pytest.raises(ValueError, match="depth"):
        logo_pixels(720.0, np.nan, PARAMS)


def test_facing_cosine_hand_worked():
    person = np.zeros(2)
    # Heading +x; cameras ahead, at 60 degrees, to the side, behind, and on the person.
    cameras = np.array([[5.0, 0.0], [1.0, np.sqrt(3.0)], [0.0, 3.0], [-2.0, 0.0], [0.0, 0.0]])
    assert facing_cosine(person, 0.0, cameras) == pytest.approx([1.0, 0.5, 0.0, -1.0, 0.0])
    # Heading +y, camera along +y.
    assert facing_cosine([1.0, 1.0], np.pi / 2, [1.0, 4.0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="last axis of 2"):
        facing_cosine(np.zeros(3), 0.0, np.zeros(2))


def test_softmax_is_stable_and_normalised():
    p = softmax(np.array([[1000.0, 0.0], [0.0, 0.0]]))
    assert p.tolist() == [[1.0, 0.0], [0.5, 0.5]]


def test_close_head_on_view_favours_the_true_class():
    mean = mean_probs(3, logo_px=60.0, visible=1.0, facing=1.0)
    # Logit noise of std 4 * 0.35 = 1.4 pulls the mean below the noiseless value.
    assert mean.argmax() == 3 and 0.7 < mean[3] < 0.9
    # Without noise, logit 4 against 0: e^4 / (e^4 + 5) = 0.9161.
    probs, _ = class_probabilities(3, 60.0, 1.0, 1.0, np.random.default_rng(0),
                                   ClassifierParams(noise=0.0))
    assert probs[3] == pytest.approx(np.e ** 4 / (np.e ** 4 + 5))


def test_far_view_is_nearly_uniform():
    mean = mean_probs(3, logo_px=17.0, visible=1.0, facing=1.0)   # r = 1/24
    assert np.abs(mean - 1 / 6).max() < 0.03
    # Below px_min the output is exactly uniform, noise and all.
    probs, observed = class_probabilities(np.full(5, 3), 10.0, 1.0, 1.0,
                                          np.random.default_rng(0), PARAMS)
    assert observed.all() and np.allclose(probs, 1 / 6)


def test_oblique_view_favours_the_lookalike():
    mean = mean_probs(4, logo_px=60.0, visible=1.0, facing=0.3)
    assert mean.argmax() == 5 and mean[5] > mean[4] > mean[[0, 1, 2, 3]].max()


def test_hidden_people_tell_less():
    full = mean_probs(0, logo_px=60.0, visible=1.0, facing=1.0)
    half = mean_probs(0, logo_px=60.0, visible=0.5, facing=1.0)
    assert 1 / 6 < half[0] < full[0]


def test_back_and_out_of_image_are_not_observed():
    rng = np.random.default_rng(0)
    probs, observed = class_probabilities(np.array([0, 0, 0, 0]), 60.0,
                                          np.array([1.0, 1.0, 0.0, 1.0]),
                                          np.array([0.0, -0.5, 1.0, 0.01]), rng, PARAMS)
    assert observed.tolist() == [False, False, False, True]
    assert np.allclose(probs[:3], 1 / 6)


def test_shapes_broadcast_over_environments_and_persons():
    envs, persons = 3, 5
    rng = np.random.default_rng(1)
    classes = rng.integers(0, 6, (envs, persons))
    facing = rng.uniform(-1, 1, (envs, persons))
    probs, observed = class_probabilities(classes, np.full((envs, 1), 50.0), 1.0, facing,
                                          rng, PARAMS)
    assert probs.shape == (envs, persons, 6) and probs.dtype == np.float64
    assert observed.shape == (envs, persons) and observed.dtype == bool
    assert (observed == (facing > 0)).all()
    assert np.allclose(probs.sum(axis=-1), 1.0)
    person = rng.uniform(0, 10, (envs, persons, 2))
    cos = facing_cosine(person, rng.uniform(0, 6, (envs, persons)), np.zeros((envs, 1, 2)))
    assert cos.shape == (envs, persons)
    assert logo_pixels(400.0, rng.uniform(1, 9, (envs, persons)), PARAMS).shape == (envs, persons)


def test_noise_use_depends_only_on_the_shape():
    # Whether one person is observed must not shift the noise of another.
    a, _ = class_probabilities(np.array([0, 2]), 60.0, 1.0, np.array([1.0, 1.0]),
                               np.random.default_rng(5), PARAMS)
    b, _ = class_probabilities(np.array([0, 2]), 60.0, 1.0, np.array([-1.0, 1.0]),
                               np.random.default_rng(5), PARAMS)
    assert (a[1] == b[1]).all()


@pytest.mark.parametrize("kwargs, message", [
    (dict(true_class=np.array([6])), "true_class"),
    (dict(true_class=np.array([0.5])), "true_class"),
    (dict(logo_px=np.array([-1.0])), "logo_px"),
    (dict(visible=np.array([1.5])), "visible"),
    (dict(facing=np.array([2.0])), "facing"),
    (dict(facing=np.ones(3), visible=np.ones(2)), "do not broadcast"),
])
def test_bad_input_names_what_is_wrong(kwargs, message):
    args = dict(true_class=np.array([0]), logo_px=np.array([30.0]), visible=np.array([1.0]),
                facing=np.array([1.0])) | kwargs
    with pytest.raises(ValueError, match=message):
        class_probabilities(rng=np.random.default_rng(0), params=PARAMS, **args)


def test_site_defaults_and_override(tmp_path):
    assert load_site("street").classifier_params() == ClassifierParams()
    site = load_site(street_variant(tmp_path, "[classifier]\npx_full = 60.0\nnoise = 0.0\n"
                                         "[pedestrians]\ncount = 2\nclasses = 4\n"))
    assert site.classifier_params() == ClassifierParams(classes=4, px_full=60.0, noise=0.0)


@pytest.mark.parametrize("body, key, reason", [
    ("[classifier]\nsharpness = 0\n", "classifier.sharpness", "greater than 0"),
    ("[classifier]\npx_min = 50\n", "classifier", "need px_min < px_full"),
    ("[classifier]\nlogo_widht_m = 0.2\n", "classifier.logo_widht_m",
     "not a key here; did you mean `logo_width_m`?"),
    ("[pedestrians]\ncount = 2\nclasses = 5\n", "classifier",
     "pedestrians.classes must be even, got 5"),
])
def test_site_errors_name_file_key_and_reason(tmp_path, body, key, reason):
    assert_site_error(street_variant(tmp_path, body), key, reason)


def test_sensor_frames_carry_the_classifier_output():
    site = load_site("street-medium")
    world = World(site, seed=3, frames=6)
    seen = 0
    for truth, frames in world:
        for frame in frames.values():
            n = len(frame.truth_ids)
            assert frame.class_probs.shape == (n, 6) and frame.class_observed.shape == (n,)
            assert np.allclose(frame.class_probs.sum(axis=1), 1.0)
            assert np.allclose(frame.class_probs[~frame.class_observed], 1 / 6)
            seen += frame.class_observed.sum()
    assert seen > 0
    # Same seed, same classifier noise.
    again = World(site, seed=3, frames=1).step()[1]
    first = World(site, seed=3, frames=1).step()[1]
    for cid in first:
        assert (again[cid].class_probs == first[cid].class_probs).all()


def camera_and_person(heading):
    """A level camera 1 m up at the origin looking along +x (focal 720 px) and one
    person 5 m ahead with the given heading."""
    camera = PinholeCamera.from_fov(1440, 900, 90, [0.0, 0.0, 1.0], 0.0, 0.0)
    truth = GroundTruth(frame=0, time=0.0, ids=np.array([0], np.int64),
                        positions=np.array([[5.0, 0.0, 0.0]]), velocities=np.zeros((1, 2)),
                        headings=np.array([heading]), radii=np.array([0.3]),
                        heights=np.array([1.7]), classes=np.array([2], np.int64))
    return camera, truth


def sensor(camera, seed, params=PARAMS, false_positive_rate=0.0, max_range_m=50.0):
    model = SensorModel(false_positive_rate=false_positive_rate, p_detect_full=1.0,
                        max_range_m=max_range_m)
    return CameraSensor("cam", camera, model,
                        AppearanceModel(model, np.random.SeedSequence(1)),
                        np.random.default_rng(seed), classifier=params)


def test_sensor_sees_the_logo_only_from_the_front():
    # Facing the camera (heading pi): 0.3 * 720 / 5 = 43 px, fully resolved, head-on.
    camera, facing = camera_and_person(np.pi)
    frame = sensor(camera, 0).observe(facing)
    assert frame.class_observed.tolist() == [True] and frame.class_probs[0].argmax() == 2
    camera, away = camera_and_person(0.0)
    frame = sensor(camera, 0).observe(away)
    assert frame.class_observed.tolist() == [False]
    assert np.allclose(frame.class_probs, 1 / 6)


def test_classifier_noise_leaves_detections_unchanged():
    camera, truth = camera_and_person(np.pi)
    a = sensor(camera, 4).observe(truth)
    b = sensor(camera, 4, ClassifierParams(noise=1.0, sharpness=1.0)).observe(truth)
    for field in ("boxes", "depth", "features", "truth_ids"):
        assert (getattr(a, field) == getattr(b, field)).all()
    assert not (a.class_probs == b.class_probs).all()


def test_phantoms_draw_nothing_from_the_detection_stream():
    # Phantoms' logos, facings and noise come from the classifier's stream: observe()
    # reports what detect() alone does with the same seed, whatever the classifier.
    camera, truth = camera_and_person(np.pi)
    frames = [sensor(camera, 4, params, false_positive_rate=3.0).observe(truth)
              for params in (PARAMS, ClassifierParams(classes=4, noise=1.0))]
    alone = sensor(camera, 4, false_positive_rate=3.0)
    boxes, depth = camera.cylinder_boxes(truth.positions, 2 * truth.radii, truth.heights)
    det = alone.detect(camera, truth.ids, boxes, depth, camera.distance_to(truth.positions),
                       np.zeros(1))
    assert (frames[0].truth_ids < 0).sum() > 0
    for field in ("boxes", "depth", "features", "truth_ids"):
        assert (getattr(frames[0], field) == getattr(det, field)).all()
        assert (getattr(frames[1], field) == getattr(det, field)).all()


NOBODY = GroundTruth(frame=0, time=0.0, ids=np.zeros(0, np.int64), positions=np.zeros((0, 3)),
                     velocities=np.zeros((0, 2)), headings=np.zeros(0), radii=np.zeros(0),
                     heights=np.zeros(0), classes=np.zeros(0, np.int64))


def test_false_positives_look_like_people_to_the_classifier():
    # A camera 1 m up seeing phantoms within 10 m: logos of 21 px and more, some resolved.
    camera, _ = camera_and_person(0.0)
    phantoms = sensor(camera, 0, false_positive_rate=3.0, max_range_m=10.0)
    frames = [phantoms.observe(NOBODY) for _ in range(200)]
    observed = np.concatenate([f.class_observed for f in frames])
    probs = np.concatenate([f.class_probs for f in frames])
    assert len(observed) > 400
    # Facing the camera half the time, as a random person does.
    assert 0.4 < observed.mean() < 0.6
    confident = observed & (probs.max(axis=1) > 0.8)
    assert confident.sum() > 20
    # Any logo class, not one that would mark a phantom.
    assert len(np.unique(probs[confident].argmax(axis=1))) == 6
    assert np.allclose(probs[~observed], 1 / 6)


def test_a_persons_classifier_output_is_the_same_with_or_without_phantoms():
    # Seen obliquely (c = cos 1 = 0.54), the output is noisy between the logo and its
    # look-alike; phantoms beside the person leave its distribution as it was.
    camera, truth = camera_and_person(np.pi - 1.0)
    outputs = []
    for rate in (0.0, 3.0):
        camera_sensor = sensor(camera, 7, false_positive_rate=rate)
        frames = [camera_sensor.observe(truth) for _ in range(500)]
        outputs.append(np.stack([f.class_probs[f.truth_ids == 0][0] for f in frames]))
        assert all(f.class_observed[f.truth_ids == 0].all() for f in frames)
    without, with_phantoms = outputs
    # The first frame draws the person's noise first: exactly the same output.
    assert (without[0] == with_phantoms[0]).all()
    assert not (without == with_phantoms).all()
    se = np.sqrt((without.var(axis=0) + with_phantoms.var(axis=0)) / len(without))
    assert (np.abs(without.mean(axis=0) - with_phantoms.mean(axis=0)) < 4 * se + 1e-9).all()
