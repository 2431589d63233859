"""The viewpoint policy network of eq. (11)-(12), its observation encoding and its action
reading (drone_agent.policy)."""

import math

import numpy as np
import pytest
import torch

from drone_agent.policy import (
    CLASS_DIM,
    PHYSICAL_DIM,
    ObservationBatch,
    ViewpointPolicy,
    action_to_viewpoint,
    encode_observation,
    load_policy,
    move_towards,
    policy_inference_ms,
    recommend_viewpoint,
    viewpoint_to_action,
)


def random_batch(rng, b, k, valid=None):
    mask = np.ones((b, k), dtype=bool) if valid is None else valid
    return ObservationBatch(
        torch.tensor(rng.normal(size=(b, k, PHYSICAL_DIM)), dtype=torch.float32),
        torch.tensor(rng.uniform(size=(b, k, CLASS_DIM)), dtype=torch.float32),
        torch.tensor(mask))


def outputs(policy, batch):
    with torch.no_grad():
        dist = policy.distribution(batch)
        return torch.cat([dist.mean, dist.stddev, policy.value(batch)[:, None]], dim=-1)


@pytest.fixture
def policy():
    torch.manual_seed(0)
    return ViewpointPolicy(width=64, heads=4).eval()


def test_output_shapes(policy):
    batch = random_batch(np.random.default_rng(0), 3, 5)
    dist = policy.distribution(batch)
    assert dist.mean.shape == (3, 3) and dist.stddev.shape == (3, 3)
    assert policy.value(batch).shape == (3,)
    assert policy.act(batch).shape == (3, 3)
    assert torch.equal(policy.act(batch, deterministic=True), dist.mean)


def test_default_size_is_the_notes():
    p = ViewpointPolicy()
    assert p.actor.pooling.seed.shape == (4, 32)          # 4 heads x 32 = width 128
    assert p.critic is not p.actor                        # a separate value network


def test_permutation_invariance_over_elements(policy):
    rng = np.random.default_rng(1)
    batch = random_batch(rng, 2, 9)
    perm = torch.as_tensor(rng.permutation(9))
    shuffled = ObservationBatch(batch.physical[:, perm], batch.class_info[:, perm],
                                batch.mask[:, perm])
    torch.testing.assert_close(outputs(policy, shuffled), outputs(policy, batch),
                               atol=1e-5, rtol=1e-5)


def test_padding_changes_nothing_even_with_garbage_in_padded_rows(policy):
    rng = np.random.default_rng(2)
    batch = random_batch(rng, 2, 6)
    padded = random_batch(rng, 2, 10)
    padded.physical[:, :6], padded.class_info[:, :6] = batch.physical, batch.class_info
    padded.physical[:, 6:] *= 100.0
    padded.mask[:, 6:] = False
    torch.testing.assert_close(outputs(policy, padded), outputs(policy, batch),
                               atol=1e-5, rtol=1e-5)


def test_batch_rows_with_different_counts_match_their_single_runs(policy):
    rng = np.random.default_rng(3)
    valid = np.array([[True] * 8, [True] * 3 + [False] * 5, [False] * 8])
    batch = random_batch(rng, 3, 8, valid)
    together = outputs(policy, batch)
    for row, count in enumerate([8, 3, 0]):
        alone = ObservationBatch(batch.physical[row:row + 1, :count],
                                 batch.class_info[row:row + 1, :count],
                                 batch.mask[row:row + 1, :count])
        torch.testing.assert_close(together[row:row + 1], outputs(policy, alone),
                                   atol=1e-5, rtol=1e-5)


def test_zero_persons_gives_the_seed_alone_and_finite_gradients(policy):
    empty = random_batch(np.random.default_rng(4), 2, 0)
    all_masked = random_batch(np.random.default_rng(4), 2, 4, np.zeros((2, 4), dtype=bool))
    out = outputs(policy, empty)
    assert torch.isfinite(out).all()
    # Eq. (12) with an empty sum: e~2 is the seed, the same for every input.
    torch.testing.assert_close(out[0], out[1])
    torch.testing.assert_close(outputs(policy, all_masked), out, atol=1e-6, rtol=1e-6)
    policy.train()
    dist = policy.distribution(all_masked)
    (dist.log_prob(torch.zeros(2, 3)).sum() + policy.value(all_masked).sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)


def test_encode_observation_hand_checked():
    g = 6
    certain = np.eye(g)[2] * 0.97 + 0.03 / g
    obs = encode_observation(
        person_xy=np.array([[1.0, 5.0], [-2.0, 2.0]]),
        person_velocity=np.array([[0.0, 1.0], [0.05, 0.0]]),   # the second stands still
        global_belief=np.stack([np.full(g, 1 / g), certain]),
        local_probs=np.stack([np.eye(g)[0], np.full(g, 1 / g)]),
        drone_pose=np.array([1.0, 2.0, math.pi / 2]),            # looking along +y
        other_drone_poses=np.array([[1.0, 12.0, -math.pi / 2]]),
        other_drone_velocity=np.array([[0.0, -2.0]]))
    assert obs.physical.shape == (3, PHYSICAL_DIM) and obs.class_info.shape == (3, CLASS_DIM)
    assert obs.mask.all()
    # Person 0: 3 m straight ahead, walking ahead at 1 m/s, nothing known globally, a
    # certain last measurement locally.
    np.testing.assert_allclose(obs.physical[0], [0.3, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                               atol=1e-6)
    np.testing.assert_allclose(obs.class_info[0], [0.0, 1.0, 0.0], atol=1e-6)
    # Person 1: 3 m to the left (drone frame y is left), heading unknown -> (0, 0).
    np.testing.assert_allclose(obs.physical[1, :4], [0.0, 0.3, 0.0, 0.0], atol=1e-6)
    h = -(certain * np.log2(certain)).sum()
    np.testing.assert_allclose(obs.class_info[1], [1 - h / math.log2(g), 0.0, 1.0], atol=1e-6)
    # The other drone: 10 m ahead, facing us, flying towards us, flagged, claiming after
    # us (the default), no class part.
    np.testing.assert_allclose(obs.physical[2], [1.0, 0.0, -1.0, 0.0, -2.0, 0.0, 1.0, 0.0],
                               atol=1e-6)
    np.testing.assert_array_equal(obs.class_info[2], 0.0)


def test_other_drones_that_claim_first_are_flagged():
    g = 6
    obs = encode_observation(np.zeros((1, 2)), np.zeros((1, 2)), np.full((1, g), 1 / g),
                             np.full((1, g), 1 / g), np.zeros(3),
                             other_drone_poses=np.ones((2, 3)),
                             other_drone_first=np.array([True, False]))
    np.testing.assert_array_equal(obs.physical[:, 6:], [[0, 0], [1, 1], [1, 0]])


def test_encode_observation_batches_over_leading_axes_and_zeroes_padding():
    rng = np.random.default_rng(5)
    g, lead = 6, (2, 3)
    args = dict(person_xy=rng.normal(size=lead + (4, 2)) * 10,
                person_velocity=rng.normal(size=lead + (4, 2)),
                global_belief=rng.dirichlet(np.ones(g), size=lead + (4,)),
                local_probs=rng.dirichlet(np.ones(g), size=lead + (4,)),
                drone_pose=rng.normal(size=lead + (3,)),
                other_drone_poses=rng.normal(size=lead + (1, 3)),
                person_mask=rng.random(lead + (4,)) < 0.6)
    batched = encode_observation(**args)
    assert batched.physical.shape == lead + (5, PHYSICAL_DIM)
    single = encode_observation(**{k: v[1, 2] for k, v in args.items()})
    np.testing.assert_allclose(batched.physical[1, 2], single.physical, atol=1e-6)
    np.testing.assert_array_equal(batched.mask[1, 2], single.mask)
    padded = ~batched.mask
    assert np.all(batched.physical[padded] == 0) and np.all(batched.class_info[padded] == 0)


def test_action_to_viewpoint():
    pose = np.array([1.0, 2.0, math.pi / 2])
    np.testing.assert_allclose(action_to_viewpoint(pose, np.array([1.0, 0.0, 0.0])),
                               [1.0, 12.0, math.pi / 2], atol=1e-12)  # 10 m ahead
    np.testing.assert_allclose(action_to_viewpoint(pose, np.array([0.0, 0.5, 0.25])),
                               [-4.0, 2.0, 3 * math.pi / 4], atol=1e-12)
    # Clipped to [-1, 1]; yaw wrapped into (-pi, pi].
    np.testing.assert_allclose(action_to_viewpoint(pose, np.array([7.0, 0.0, 0.0])),
                               [1.0, 12.0, math.pi / 2], atol=1e-12)
    turned = action_to_viewpoint(np.array([0.0, 0.0, math.pi - 0.1]), np.array([0.0, 0.0, 0.5]))
    assert turned[2] == pytest.approx(-0.1 - math.pi / 2)
    assert action_to_viewpoint(np.zeros((4, 2, 3)), np.zeros((4, 2, 3))).shape == (4, 2, 3)


def test_viewpoint_action_round_trip_is_exact_within_reach():
    rng = np.random.default_rng(7)
    pose = np.concatenate([rng.uniform(-20, 20, (200, 2)), rng.uniform(-np.pi, np.pi, (200, 1))],
                          axis=-1)
    # Any viewpoint whose drone-frame offset is within the 10 m box, any yaw.
    action = rng.uniform(-1, 1, (200, 3))
    view = action_to_viewpoint(pose, action)
    np.testing.assert_allclose(viewpoint_to_action(pose, view), action, atol=1e-9)
    np.testing.assert_allclose(action_to_viewpoint(pose, viewpoint_to_action(pose, view)), view,
                               atol=1e-9)
    # Beyond reach: the same direction, on the box's edge.
    a = viewpoint_to_action(np.array([0.0, 0.0, math.pi / 2]), np.array([40.0, 20.0, 0.0]))
    np.testing.assert_allclose(a, [0.5, -1.0, -0.5], atol=1e-12)


def test_move_towards_respects_the_speed_and_turn_limits():
    pose = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 3.0], [0.0, 0.0, 0.0]])
    view = np.array([[3.0, 4.0, 1.0], [1.2, 1.0, -3.0], [0.0, 0.0, 0.0]])
    moved = move_towards(pose, view, move_m=0.5, turn_rad=0.2)
    np.testing.assert_allclose(moved[0], [0.3, 0.4, 0.2], atol=1e-12)   # straight at it
    # Near: arrives; the short way round through pi.
    np.testing.assert_allclose(moved[1], [1.2, 1.0, 3.2 - 2 * math.pi], atol=1e-12)
    np.testing.assert_array_equal(moved[2], pose[2])                    # there: stays


def test_load_policy_round_trip(tmp_path, policy):
    torch.save(policy.state_dict(), tmp_path / "p.pt")
    loaded = load_policy(tmp_path / "p.pt")
    assert (loaded.width, loaded.heads) == (64, 4) and not loaded.training
    batch = random_batch(np.random.default_rng(6), 2, 5)
    torch.testing.assert_close(outputs(loaded, batch), outputs(policy, batch))
    obs = encode_observation(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 6)),
                             np.zeros((0, 6)), np.zeros(3))
    assert recommend_viewpoint(loaded, obs, np.zeros(3)).shape == (3,)


def test_inference_timer_times_both_backends_and_names_a_bad_one():
    # The figure itself (aim: < 1 ms) is `ommatidia bench --policy`'s to print: a test
    # on a shared machine cannot assert a wall time.
    threads = torch.get_num_threads()
    for backend in ("numpy", "torch"):
        ms = policy_inference_ms(persons=3, drones=1, repeats=3, backend=backend)
        assert math.isfinite(ms) and ms > 0
    assert torch.get_num_threads() == threads  # its one thread is given back
    with pytest.raises(ValueError, match="backend must be numpy or torch, got 'jax'"):
        policy_inference_ms(repeats=1, backend="jax")
