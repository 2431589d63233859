"""The shipped viewpoint-policy weights (drone_agent/weights/) against the rules they must
beat, on a fixed held-out evaluation in the training environment (README "Active
perception"): 64 episodes of the related work's 50 x 50 m arena with 1-12 people, started
together from environment seed 1000 (training drew its episodes from seed 0 and
seed * 1_000_003 + iteration, `ommatidia train-policy`'s default seed 0), each to its
end (all classified, or the 400-step horizon).

Metric: mean episode return (+5 per person classified, +100 when all are, the belief
entropy's decrease, minus the motion cost).  Measured (this evaluation, 1 CPU thread):
shipped weights 96.0, hover -100.8, uniform random actions -95.4 (greedy, for reference,
106.9); the shipped weights with Gaussian noise of 0.25 x each tensor's spread -57.6, a
freshly initialised network -103.0.  The margin below leaves a healthy policy about 90
return points of room and fails both degraded ones by 60 or more."""

import numpy as np
import pytest
import torch

from drone_agent.policy import DEFAULT_WEIGHTS, ViewpointPolicy, load_policy
from drone_agent.ppo import evaluate, policy_actor
from drone_agent.training_env import EnvConfig

EPISODES, SEED = 64, 1000
#: How much higher the learned policy's mean return must be than each baseline's.
MARGIN = 100.0


def mean_return(actor) -> float:
    torch.set_num_threads(1)  # the 2-core test machine is shared; and repeatable
    return evaluate(EnvConfig(), actor, episodes=EPISODES, seed=SEED)[0]


def hover(env, obs):
    """The drones stay where they are: every viewpoint is the current pose."""
    return np.zeros((env.num_envs, env.config.drones, 3))


def uniform_random():
    rng = np.random.default_rng(SEED)
    return lambda env, obs: rng.uniform(-1.0, 1.0, (env.num_envs, env.config.drones, 3))


@pytest.fixture(scope="module")
def baselines() -> dict[str, float]:
    return {"hover": mean_return(hover), "random": mean_return(uniform_random())}


def shortfalls(learned: float, baselines: dict[str, float]) -> dict[str, float]:
    """The baselines that ``learned`` does not beat by MARGIN, with its lead over each."""
    return {name: learned - value for name, value in baselines.items()
            if learned < value + MARGIN}


def test_shipped_weights_beat_hover_and_random_by_the_margin(baselines):
    learned = mean_return(policy_actor(load_policy(DEFAULT_WEIGHTS)))
    assert shortfalls(learned, baselines) == {}, (learned, baselines)


def test_degraded_weights_fail_the_same_check(baselines):
    # the check can fail: the shipped weights with noise, and an untrained network
    noisy = load_policy(DEFAULT_WEIGHTS)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for tensor in noisy.parameters():
            if tensor.numel() > 1:
                tensor.add_(0.25 * tensor.std() * torch.randn(tensor.shape, generator=generator))
    torch.manual_seed(0)
    for degraded in (noisy, ViewpointPolicy().eval()):
        learned = mean_return(policy_actor(degraded))
        assert set(shortfalls(learned, baselines)) == {"hover", "random"}, (learned, baselines)
