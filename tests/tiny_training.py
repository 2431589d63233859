"""What the training tests share: a task learnable in seconds, on one torch thread."""

import pytest
import torch

from drone_agent.training_env import EnvConfig

#: One drone, one walking person in a 10 m x 10 m yard: greedy is learnable in seconds.
TINY = EnvConfig(arena_m=(10.0, 10.0), persons=(1, 1), drones=1, horizon=60,
                 static_fraction=0.0)


@pytest.fixture(autouse=True)
def one_thread():
    """Small matrices: more threads only contend (the test machine has 2 shared cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
