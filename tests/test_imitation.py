"""Behaviour cloning of the greedy baseline, DAgger style (drone_agent.imitation)."""

import csv

import pytest
import torch

from drone_agent.imitation import ImitationConfig, clone
from drone_agent.ppo import evaluate, policy_actor
from drone_agent.training_env import greedy_actions
from tiny_training import TINY, one_thread  # noqa: F401 (autouse: one torch thread)





def test_cloning_drives_the_imitation_error_down_and_plays_like_greedy(tmp_path):
    config = ImitationConfig(rounds=8, num_envs=8, rollout_steps=32, updates_per_round=25,
                             minibatch=128, width=32, heads=2, env=TINY)
    rows = []
    policy = clone(tmp_path / "bc.pt", progress=rows.append, seed=0, config=config)
    with (tmp_path / "bc.csv").open() as f:
        logged = list(csv.DictReader(f))
    assert [int(r["round"]) for r in logged] == list(range(1, 9))
    assert (tmp_path / "bc.png").stat().st_size > 0 and (tmp_path / "bc.pt").exists()
    assert rows[0].beta == 1.0 and rows[1].beta == 0.5
    # The error on the student's own new states, before it is fitted to them.
    first, last = rows[0].rollout_error, rows[-1].rollout_error
    print(f"\ntiny scenario: imitation error {first:.3f} -> {last:.3f} in 8 rounds "
          f"({rows[-1].seconds:.1f} s)")
    assert last < 0.3 * first
    learned, _ = evaluate(TINY, policy_actor(policy.eval()), episodes=32, seed=7)
    greedy, _ = evaluate(TINY, lambda env, obs: greedy_actions(env), episodes=32, seed=7)
    print(f"mean return: clone {learned:.1f}, greedy {greedy:.1f}")
    assert learned > greedy - 15.0


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="teacher_decay"):
        ImitationConfig(teacher_decay=1.5)
    with pytest.raises(ValueError, match="at least one round"):
        ImitationConfig(rounds=0)


def test_cloning_is_repeatable_for_a_seed(tmp_path):
    config = ImitationConfig(rounds=2, num_envs=4, rollout_steps=8, updates_per_round=3,
                             minibatch=32, width=16, heads=2, env=TINY)
    a = clone(tmp_path / "a.pt", seed=3, config=config).state_dict()
    b = clone(tmp_path / "b.pt", seed=3, config=config).state_dict()
    assert all(torch.equal(a[name], b[name]) for name in a)
