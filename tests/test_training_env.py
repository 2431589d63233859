"""The batched training environment of the viewpoint policy and its greedy baseline
(drone_agent.training_env)."""

import math

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera
from drone_agent.policy import PHYSICAL_DIM, entropy_bits
from drone_agent.ppo import evaluate
from drone_agent.training_env import (
    GREEDY_STANDOFF_M,
    EnvConfig,
    TrainingEnv,
    camera_view,
    greedy_actions,
    visible_fraction,
)

SMALL = EnvConfig(arena_m=(15.0, 15.0), persons=(3, 3), drones=1)


def scripted(config, persons_xy, headings, drone_poses, classes=None, speeds=None):
    """A one-environment scene set by hand (persons standing still unless ``speeds``)."""
    env = TrainingEnv(config, 1, seed=0)
    env.reset()
    n = len(persons_xy)
    env.person_mask[:] = np.arange(env.person_mask.shape[1]) < n
    env.person_xy[0, :n] = persons_xy
    env.person_heading[0, :n] = headings
    speed = np.zeros(n) if speeds is None else np.asarray(speeds)
    env.person_velocity[0] = 0.0
    env.person_velocity[0, :n] = speed[:, None] * np.stack([np.cos(headings),
                                                            np.sin(headings)], -1)
    env.person_class[0, :n] = np.zeros(n, dtype=int) if classes is None else classes
    env.drone_pose[0] = drone_poses
    return env


def test_shapes():
    config = EnvConfig(persons=(2, 5), drones=2)
    env = TrainingEnv(config, 4, seed=0)
    obs = env.reset()
    assert obs.physical.shape == (4, 2, 5 + 1, PHYSICAL_DIM)
    assert obs.class_info.shape == (4, 2, 6, 3) and obs.mask.shape == (4, 2, 6)
    assert np.all(obs.mask.sum(-1) == env.person_mask.sum(-1)[:, None] + 1)
    result = env.step(np.zeros((4, 2, 3)))
    assert result.reward.shape == (4, 2) and result.done.shape == (4,)
    assert result.observation.physical.shape == obs.physical.shape


def test_determinism_by_seed():
    config = EnvConfig(persons=(1, 6), drones=2)
    actions = np.random.default_rng(9).uniform(-1, 1, (30, 3, 2, 3))

    def run(seed):
        env = TrainingEnv(config, 3, seed=seed)
        env.reset()
        results = [env.step(a) for a in actions]
        return (np.stack([r.observation.physical for r in results]),
                np.stack([r.reward for r in results]))

    (obs_a, rew_a), (obs_b, rew_b), (obs_c, _) = run(1), run(1), run(2)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.array_equal(obs_a, obs_c)


def test_camera_view_matches_the_project_pinhole_camera():
    config = EnvConfig()
    pose = np.array([3.0, -2.0, 0.7])
    points = np.array([[8.0, 2.0, 0.0], [6.0, 1.0, 1.7], [0.0, 0.0, 0.0]])
    u, v, depth = camera_view(pose, points, config.drone_height_m,
                              math.radians(config.camera_pitch_deg), config.focal_px,
                              config.image_size)
    camera = PinholeCamera.from_fov(*config.image_size, config.hfov_deg,
                                    [3.0, -2.0, config.drone_height_m], math.degrees(0.7),
                                    config.camera_pitch_deg)
    pixels, expected_depth = camera.project(points)
    np.testing.assert_allclose(depth, expected_depth, atol=1e-9)
    front = expected_depth > 0
    np.testing.assert_allclose(np.stack([u, v], -1)[front], pixels[front], atol=1e-6)


def test_visibility_and_occlusion_rule():
    config = EnvConfig()
    pose = np.array([[0.0, 0.0, 0.0]])                      # looking along +x
    # In view 19.3 m ahead; right behind it at 20 m (the sight line to its logo passes
    # the first below head height): hidden; beside it: visible; behind the drone: not
    # in the image.
    xy = np.array([[[19.3, 0.0], [20.0, 0.0], [20.0, 1.0], [-3.0, 0.0]]])
    visible, depth = visible_fraction(pose, xy, np.ones((1, 4), dtype=bool), config)
    assert visible[0, 0] == 1.0 and visible[0, 2] == 1.0
    assert visible[0, 1] == 0.0 and visible[0, 3] == 0.0
    # Seen steeply from 10 m up, a person 0.3 m in front of another 3 m away hides nothing.
    visible, _ = visible_fraction(pose, np.array([[[3.0, 0.0], [3.3, 0.0]]]),
                                  np.ones((1, 2), dtype=bool), config)
    assert visible[0, 1] == 1.0
    # Half a body width off the line of sight: half the width is uncovered.
    xy_half = np.array([[[19.3, 0.3], [20.0, 0.0]]])
    visible, _ = visible_fraction(pose, xy_half, np.ones((1, 2), dtype=bool), config)
    assert visible[0, 1] == pytest.approx(0.5, abs=0.02)
    # A padded person hides nobody and is not seen.
    visible, _ = visible_fraction(pose, xy, np.array([True, False, True, True]), config)
    assert visible[0, 0] == 1.0 and visible[0, 1] == 0.0


def test_reward_out_of_view_is_step_and_movement_cost():
    env = scripted(SMALL, [[14.0, 14.0]], [0.0], [[2.0, 2.0, math.pi]])
    result = env.step(np.array([[[0.6, -0.8, 0.5]]]))
    assert result.reward[0, 0] == pytest.approx(-0.3 - 0.01 * 1.0 - 0.01 * 0.5)
    # Looking along -x: forward 0.3 m is -x, drone-left -0.4 m is +y; 7.5 degrees turn.
    np.testing.assert_allclose(env.drone_pose[0, 0], [1.7, 2.4, -math.pi + math.radians(7.5)],
                               atol=1e-12)


def test_reward_in_view_is_the_entropy_decrease():
    # A person facing the drone, 3 m in front of it: seen head-on.
    env = scripted(SMALL, [[7.0, 5.0]], [math.pi], [[4.0, 5.0, 0.0]])
    result = env.step(np.zeros((1, 1, 3)))
    seen = env.local_probs[0, 0, 0]
    assert seen.argmax() == 0 and seen.max() < 0.95
    np.testing.assert_allclose(env.belief[0, 0], seen)       # uniform prior o p = p
    expected = -0.3 + (math.log2(6) - entropy_bits(seen))
    assert result.reward[0, 0] == pytest.approx(expected)
    assert not result.done[0]


def test_reward_last_classification_ends_the_episode():
    nearly = np.full(6, 0.051 / 5)
    nearly[0] = 0.949
    done_belief = np.eye(6)[1] * 0.99 + 0.01 / 6
    env = scripted(SMALL, [[7.0, 5.0], [12.0, 12.0]], [math.pi, 0.0], [[4.0, 5.0, 0.0]],
                   classes=[0, 1])
    env.belief[0, 0], env.belief[0, 1] = nearly, done_belief
    result = env.step(np.zeros((1, 1, 3)))
    assert result.done[0]
    assert result.reward[0, 0] == pytest.approx(5.0 + 100.0)
    assert result.episode_classified[0] == 1.0 and result.episode_length[0] == 1
    assert env.elapsed[0] == 0                                # reset itself


def test_classified_beliefs_are_frozen():
    done_belief = np.eye(6)[0] * 0.96 + 0.04 / 6
    env = scripted(SMALL, [[7.0, 5.0], [12.0, 12.0]], [math.pi, 0.0], [[4.0, 5.0, 0.0]])
    env.belief[0, 0] = done_belief
    env.step(np.zeros((1, 1, 3)))
    assert env.local_probs[0, 0, 0].max() > 1 / 6             # it was seen ...
    np.testing.assert_array_equal(env.belief[0, 0], done_belief)  # ... and not fused


def test_persons_bounce_off_the_walls():
    env = scripted(SMALL, [[14.9, 5.0]], [0.0], [[2.0, 2.0, 0.0]], speeds=[1.0])
    env.step(np.zeros((1, 1, 3)))
    assert env.person_xy[0, 0, 0] == pytest.approx(14.85)
    assert env.person_velocity[0, 0, 0] == pytest.approx(-1.0)
    assert env.person_heading[0, 0] == pytest.approx(math.pi)


def test_greedy_classifies_everyone_in_a_small_scene():
    mean_return, classified = evaluate(SMALL, lambda env, obs: greedy_actions(env), 16, seed=3)
    assert classified == 1.0
    assert mean_return > 100.0


def test_greedy_drones_claim_different_persons():
    config = EnvConfig(arena_m=(30.0, 30.0), persons=(2, 2), drones=2)
    # Both drones nearest to person 0 (walking along +x); person 1 far along +y.
    env = scripted(config, [[10.0, 10.0], [10.0, 25.0]], [0.0, 0.0],
                   [[8.0, 10.0, 0.0], [9.0, 10.0, 0.0]], speeds=[1.0, 1.0])
    actions = greedy_actions(env)
    # Drone 0 heads for person 0's front (+x), drone 1 for person 1 (+y, drone-left).
    assert actions[0, 0, 0] == 1.0
    assert actions[0, 1, 1] == 1.0
    target = np.array([10.0 + 0.25 + GREEDY_STANDOFF_M, 10.0])
    env.step(actions)
    assert np.linalg.norm(env.drone_pose[0, 0, :2] - target) < np.linalg.norm(
        np.array([8.0, 10.0]) - target)
