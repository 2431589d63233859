"""The numpy actor used at decision time computes the torch network's mean action."""

import numpy as np
import pytest
import torch

from drone_agent.actor_numpy import NumpyActor
from drone_agent.policy import ObservationBatch, ViewpointPolicy, encode_observation


@pytest.mark.parametrize("persons, others", [(0, 1), (1, 1), (15, 1), (0, 0), (3, 0)])
def test_numpy_actor_matches_the_torch_network(persons, others):
    torch.manual_seed(0)
    policy = ViewpointPolicy(width=64, heads=4).eval()
    with torch.no_grad():  # away from the near-zero initial action head
        for parameter in policy.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    rng = np.random.default_rng(persons)
    batch, g = 5, 6
    obs = encode_observation(
        rng.uniform(-20, 20, (batch, persons, 2)), rng.normal(0, 1, (batch, persons, 2)),
        rng.dirichlet(np.ones(g), size=(batch, persons)),
        rng.dirichlet(np.ones(g), size=(batch, persons)), rng.uniform(-5, 5, (batch, 3)),
        other_drone_poses=rng.uniform(-10, 10, (batch, others, 3)),
        person_mask=rng.random((batch, persons)) < 0.7)  # padded rows too
    with torch.inference_mode():
        expected = policy.act(ObservationBatch.from_encoded(obs), deterministic=True).numpy()
    got = NumpyActor(policy).mean_action(obs)
    assert got.shape == (batch, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
    assert np.abs(expected).max() > 0.05  # a non-trivial output was compared


def test_numpy_actor_decides_on_an_empty_set():
    # a lone drone before any tracker is confirmed: no people, no team drone flying
    # (a mesh drone met this on its first estimates; numpy could not infer the batch)
    torch.manual_seed(1)
    policy = ViewpointPolicy(width=64, heads=4).eval()
    obs = encode_observation(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 6)),
                             np.zeros((0, 6)), np.array([1.0, 2.0, 0.3]))
    assert obs.physical.shape == (0, 8)
    with torch.inference_mode():
        expected = policy.act(ObservationBatch.from_encoded(obs), deterministic=True).numpy()
    got = NumpyActor(policy).mean_action(obs)
    assert got.shape == (1, 3)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
