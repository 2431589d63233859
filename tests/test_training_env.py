"""The batched training environment of the viewpoint policy and its greedy baseline
(drone_agent.training_env)."""

import math

import numpy as np
import pytest

from camera_agent.geometry import PinholeCamera
from drone_agent.greedy import greedy_viewpoints
from drone_agent.policy import PHYSICAL_DIM, action_to_viewpoint, entropy_bits, to_drone_frame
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
    # A viewpoint 6 m forward (-x) and 8 m to the drone's right (+y), yawed by 0.05 pi.
    result = env.step(np.array([[[0.6, -0.8, 0.05]]]))
    # It flies 0.5 m (a full step) straight at it and turns 9 degrees (3/5 of a step).
    assert result.reward[0, 0] == pytest.approx(-0.3 - 0.01 * 1.0 - 0.01 * 0.6)
    np.testing.assert_allclose(env.drone_pose[0, 0], [1.7, 2.4, -math.pi + math.radians(9)],
                               atol=1e-12)


def test_the_drone_flies_at_most_one_step_towards_its_viewpoint():
    env = TrainingEnv(EnvConfig(persons=(3, 3), drones=2), 8, seed=4)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        before = env.drone_pose.copy()
        env.step(rng.uniform(-1.5, 1.5, (8, 2, 3)))
        fresh = env.elapsed > 0
        moved = np.linalg.norm(env.drone_pose[..., :2] - before[..., :2], axis=-1)[fresh]
        turned = np.abs(np.angle(np.exp(1j * (env.drone_pose[..., 2] - before[..., 2]))))[fresh]
        assert moved.max() <= env.config.move_m + 1e-9
        assert turned.max() <= env.config.turn_rad + 1e-9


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
    # Drone 0 claims first: straight for person 0's front (13.25, 10), 5.25 m ahead, to
    # turn round to face it; drone 1 for person 1's front at (13.25, 25), its offset
    # shrunk into the 10 m box.
    np.testing.assert_allclose(actions[0, 0], [0.525, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(actions[0, 1, :2], [4.25 / 15.0, 1.0], atol=1e-12)
    # What tells them apart in their observations: drone 1 sees drone 0 claim first.
    obs = env.observe()
    np.testing.assert_array_equal(obs.physical[0, :, -1, 6:], [[1, 0], [1, 1]])
    target = np.array([10.0 + 0.25 + GREEDY_STANDOFF_M, 10.0])
    env.step(actions)
    np.testing.assert_allclose(env.drone_pose[0, 0, :2], [8.5, 10.0], atol=1e-12)
    assert np.linalg.norm(env.drone_pose[0, 0, :2] - target) == pytest.approx(
        np.linalg.norm(np.array([8.0, 10.0]) - target) - config.move_m)


def test_greedy_actions_reproduce_the_greedy_viewpoints_within_reach():
    env = TrainingEnv(EnvConfig(persons=(4, 8), drones=2), 16, seed=5)
    env.reset()
    for _ in range(30):
        env.step(greedy_actions(env))
    views, _ = greedy_viewpoints(env.drone_pose, env.person_xy, env.person_velocity,
                                 env.person_mask & ~env.classified(), lead_s=0.25,
                                 orbit_step_rad=env.config.move_m / GREEDY_STANDOFF_M)
    back = action_to_viewpoint(env.drone_pose, greedy_actions(env))
    local = to_drone_frame((views[..., :2] - env.drone_pose[..., :2])[..., None, :],
                           env.drone_pose[..., 2])[..., 0, :]
    near = np.abs(local).max(axis=-1) <= 10.0
    assert near.any() and (~near).any()
    np.testing.assert_allclose(back[near], views[near], atol=1e-9)
    # Beyond reach: a point on the way (the same bearing), the same yaw.
    bearing = np.arctan2(*(views - env.drone_pose)[..., 1::-1].transpose(2, 0, 1))
    bearing_back = np.arctan2(*(back - env.drone_pose)[..., 1::-1].transpose(2, 0, 1))
    np.testing.assert_allclose(np.angle(np.exp(1j * (bearing_back - bearing)))[~near], 0.0,
                               atol=1e-9)
    np.testing.assert_allclose(back[~near, 2], views[~near, 2], atol=1e-9)
