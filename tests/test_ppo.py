"""PPO training of the viewpoint policy (drone_agent.ppo)."""

import csv

import numpy as np
import pytest
import torch

from drone_agent.policy import ViewpointPolicy, load_policy
from drone_agent.ppo import (
    PPOConfig,
    adapt_kl_coeff,
    curriculum_stage,
    evaluate,
    gae,
    policy_actor,
    train,
)
from tiny_training import TINY, one_thread  # noqa: F401 (autouse: one torch thread)

#: PPO on the tiny task: learnable in seconds.
TINY_PPO = PPOConfig(num_envs=16, rollout_steps=32, epochs=4, minibatch=256, lr=1e-3,
                     width=32, heads=2, env=TINY, curriculum=((0.0, 1, 1),))




def test_gae_hand_checked():
    rewards = np.array([[1.0], [2.0], [3.0]])
    values = np.array([[0.5], [1.0], [1.5]])
    dones = np.array([[0.0], [1.0], [0.0]])
    adv, ret = gae(rewards, values, dones, last_value=np.array([2.0]), gamma=0.5, lam=0.5)
    d2 = 3.0 + 0.5 * 2.0 - 1.5          # bootstraps from the last value
    d1 = 2.0 - 1.0                       # the episode ended after step 1
    d0 = 1.0 + 0.5 * 1.0 - 0.5
    np.testing.assert_allclose(adv[:, 0], [d0 + 0.25 * d1, d1, d2])
    np.testing.assert_allclose(ret, adv + values)


def test_curriculum_and_kl_rules():
    curriculum = ((0.0, 1, 12), (0.5, 1, 6))
    assert curriculum_stage(curriculum, 0.0) == (1, 12)
    assert curriculum_stage(curriculum, 0.49) == (1, 12)
    assert curriculum_stage(curriculum, 0.5) == (1, 6)
    assert adapt_kl_coeff(0.2, 0.03, 0.01) == pytest.approx(0.3)
    assert adapt_kl_coeff(0.2, 0.001, 0.01) == pytest.approx(0.1)
    assert adapt_kl_coeff(0.2, 0.01, 0.01) == 0.2


def test_defaults_are_the_notes_where_not_scaled():
    c = PPOConfig()
    assert (c.lr, c.gamma, c.gae_lambda, c.clip, c.entropy_coeff, c.kl_coeff, c.kl_target,
            c.minibatch, c.width, c.heads) == (3e-4, 0.99, 0.95, 0.3, 0.001, 0.2, 0.01,
                                               256, 128, 4)
    assert c.num_envs * c.rollout_steps * c.env.drones == 4096


def test_short_training_improves_the_return(tmp_path):
    torch.manual_seed(0)
    untrained = ViewpointPolicy(TINY_PPO.width, TINY_PPO.heads)   # train's start, seed 0
    before, _ = evaluate(TINY, policy_actor(untrained), episodes=64, seed=123)
    rows = []
    trained = train(4096, tmp_path / "tiny.pt", progress=rows.append, resume=False, seed=0,
                    config=TINY_PPO)
    after, classified = evaluate(TINY, policy_actor(trained), episodes=64, seed=123)
    print(f"\ntiny scenario, 64 episodes: mean return {before:.1f} untrained -> {after:.1f} "
          f"after 4096 steps (classified {classified:.2f}); "
          f"training took {rows[-1].seconds:.1f} s")
    assert [r.step for r in rows] == [512 * (i + 1) for i in range(8)]
    assert after > before + 10.0


def test_resume_continues_the_step_count(tmp_path):
    config = PPOConfig(num_envs=4, rollout_steps=16, epochs=1, minibatch=64, width=16,
                       heads=2, env=TINY, curriculum=((0.0, 1, 1),))
    out = tmp_path / "run" / "policy.pt"
    train(128, out, resume=True, config=config)
    train(256, out, resume=True, config=config)
    with out.with_suffix(".csv").open() as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [64, 128, 192, 256]
    assert torch.load(out.with_name("policy.ckpt.pt"), weights_only=True)["step"] == 256
    assert out.with_suffix(".png").stat().st_size > 0
    policy = load_policy(out)
    assert (policy.width, policy.heads) == (16, 2)
    # Not resuming starts over.
    train(64, out, resume=False, config=config)
    with out.with_suffix(".csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [64]


def test_warm_start_fits_only_the_critic_first_and_narrows_the_std(tmp_path):
    config = PPOConfig(num_envs=4, rollout_steps=16, epochs=1, minibatch=64, width=16,
                       heads=2, env=TINY, curriculum=((0.0, 1, 1),), critic_warmup=2)
    torch.manual_seed(5)
    start = ViewpointPolicy(16, 2)
    torch.save(start.state_dict(), tmp_path / "start.pt")
    warm = train(128, tmp_path / "warm.pt", resume=False, config=config,
                 init=tmp_path / "start.pt")                     # 2 iterations: warm-up only
    actor = ("actor.", "action_head.")
    for name, value in warm.state_dict().items():
        if name.startswith(actor) and name not in ("action_head.weight", "action_head.bias"):
            torch.testing.assert_close(value, start.state_dict()[name])
    torch.testing.assert_close(warm.action_head.weight[:3], start.action_head.weight[:3])
    assert torch.all(warm.action_head.weight[3:] == 0)
    assert torch.all(warm.action_head.bias[3:] == config.init_log_std)
    critic_moved = any(not torch.equal(value, start.state_dict()[name])
                       for name, value in warm.state_dict().items() if name.startswith("critic."))
    assert critic_moved
    # Past the warm-up the actor learns.
    later = train(192, tmp_path / "warm.pt", resume=True, config=config,
                  init=tmp_path / "start.pt")
    assert not torch.equal(later.actor.pooling.seed, start.actor.pooling.seed)


def test_train_policy_command_clones_then_trains_and_resumes(tmp_path, monkeypatch):
    import services.cli as cli
    from drone_agent import imitation, ppo

    calls = []
    real_clone, real_train = imitation.clone, ppo.train
    small = dict(width=16, heads=2, env=TINY)

    def tiny_clone(out, progress, seed, config):
        calls.append(("clone", config.rounds))
        return real_clone(out, progress, seed=seed, config=imitation.ImitationConfig(
            rounds=config.rounds, num_envs=4, rollout_steps=8, updates_per_round=2,
            minibatch=32, **small))

    def tiny_train(steps, out, progress, resume, seed, config, init):
        assert config.env == imitation.ImitationConfig().env   # PPO where the clone learned
        calls.append(("ppo", steps, resume, init.name))
        return real_train(steps, out, progress, resume=resume, seed=seed, init=init,
                          config=PPOConfig(num_envs=4, rollout_steps=16, epochs=1,
                                           minibatch=64, curriculum=((0.0, 1, 1),),
                                           critic_warmup=1, **small))

    monkeypatch.setattr(imitation, "clone", tiny_clone)
    monkeypatch.setattr(ppo, "train", tiny_train)
    out = tmp_path / "p.pt"
    assert cli.main(["train-policy", "--bc-rounds", "2", "--steps", "128", "--out",
                     str(out)]) == 0
    for name in ("p.pt", "p.csv", "p.png", "p.bc.pt", "p.bc.csv", "p.bc.png"):
        assert (tmp_path / name).exists(), name
    # Again: the clone is reused and PPO resumes; --fresh redoes both.
    assert cli.main(["train-policy", "--bc-rounds", "2", "--steps", "192", "--out",
                     str(out)]) == 0
    assert cli.main(["train-policy", "--bc-rounds", "2", "--steps", "0", "--out", str(out),
                     "--fresh"]) == 0
    assert calls == [("clone", 2), ("ppo", 128, True, "p.bc.pt"), ("ppo", 192, True, "p.bc.pt"),
                     ("clone", 2), ("ppo", 0, False, "p.bc.pt")]
    load_policy(out)
