"""PPO for the viewpoint policy (paper section 5.2.1; the related work's hyper-parameters).

The clipped surrogate of Schulman et al. (2017) plus an adaptive KL penalty and an
entropy bonus (the paper's "surrogate loss and KL-divergence term ... entropy
regularization"), advantages by GAE, every drone of every environment a sample of the
same shared policy with its own reward stream, and a curriculum over the number of
persons.

Defaults are the related work's (lr 3e-4, gamma 0.99, GAE lambda 0.95, clip 0.3, entropy 0.001,
KL coefficient 0.2 adapted towards 0.01, minibatch 256) except two, scaled for a 2-core
CPU: a batch of 16 environments x 2 drones x 128 steps = 4096 samples instead of 16000,
and 10 epochs over it instead of 30.  Where the paper is silent: the value loss is
a plain squared error (weight 1), advantages are normalised per batch, gradients are
clipped to norm 0.5 for the actor and the critic separately (the critic's returns are in
the hundreds; one joint clip would let its gradients shrink the actor's), and the
horizon counts as the episode's end (the policy sees no clock).

:func:`train` writes next to ``out``: ``<stem>.csv`` (one row per iteration),
``<stem>.png`` (the learning curve), ``<stem>.ckpt.pt`` (everything needed to resume)
and ``out`` itself, the policy's state_dict (load it with
:func:`drone_agent.policy.load_policy`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from drone_agent.policy import ObservationBatch, ViewpointPolicy
from drone_agent.training_env import EnvConfig, TrainingEnv

#: (fraction of the training steps from which a stage applies, fewest, most persons):
#: the related work's curriculum, 1-12 persons, then 1-6.
DEFAULT_CURRICULUM = ((0.0, 1, 12), (0.5, 1, 6))


@dataclass(frozen=True)
class PPOConfig:
    """Hyper-parameters of :func:`train` (module doc for where they come from)."""

    num_envs: int = 16
    rollout_steps: int = 128
    minibatch: int = 256
    epochs: int = 10
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.3
    entropy_coeff: float = 0.001
    kl_coeff: float = 0.2
    kl_target: float = 0.01
    value_coeff: float = 1.0
    max_grad_norm: float = 0.5
    width: int = 128
    heads: int = 4
    env: EnvConfig = field(default_factory=EnvConfig)
    curriculum: tuple[tuple[float, int, int], ...] = DEFAULT_CURRICULUM
    #: Fine-tuning a warm start (:func:`train`'s ``init``): its log-std is reset to this
    #: (std 0.22: explores around the cloned actions without leaving them) ...
    init_log_std: float = -1.5
    #: ... and the first iterations fit only the critic, whose fresh values would
    #: otherwise give the first actor updates advantages of pure noise.
    critic_warmup: int = 3


@dataclass(frozen=True)
class IterationLog:
    """One row of the training CSV, also handed to ``progress``; ``mean_return`` etc. are
    over the episodes that ended in this iteration (NaN if none did)."""

    step: int
    iteration: int
    episodes: int
    mean_return: float
    mean_length: float
    classified_fraction: float
    policy_loss: float
    value_loss: float
    entropy: float
    kl: float
    kl_coeff: float
    max_persons: int
    seconds: float


def curriculum_stage(curriculum: tuple[tuple[float, int, int], ...], fraction: float
                     ) -> tuple[int, int]:
    """The person-count range of the last stage that has begun at ``fraction`` of training."""
    started = [(low, high) for start, low, high in curriculum if start <= fraction]
    return started[-1] if started else (curriculum[0][1], curriculum[0][2])


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray,
        gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over a rollout (T, S) of S sample streams:
    advantages and returns (advantage + value).  ``dones[t]`` ends the episode after step t."""
    advantages = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1])
    next_value = last_value
    for t in reversed(range(len(rewards))):
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * alive * next_value - values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
        next_value = values[t]
    return advantages, advantages + values


def ppo_loss(policy: ViewpointPolicy, batch: ObservationBatch, actions: torch.Tensor,
             old_log_prob: torch.Tensor, old_mean: torch.Tensor, old_std: torch.Tensor,
             advantages: torch.Tensor, returns: torch.Tensor, kl_coeff: float,
             config: PPOConfig, train_actor: bool = True
             ) -> tuple[torch.Tensor, dict[str, float]]:
    """The PPO objective to minimise: -clipped surrogate + kl_coeff KL(old || new)
    - entropy_coeff entropy + value_coeff (V - return)^2, means over the minibatch; only
    the value term when not ``train_actor`` (the critic's warm-up: the actor then gets
    no gradient at all)."""
    dist = policy.distribution(batch)
    log_prob = dist.log_prob(actions).sum(-1)
    ratio = torch.exp(log_prob - old_log_prob)
    surrogate = torch.minimum(ratio * advantages,
                              ratio.clamp(1 - config.clip, 1 + config.clip) * advantages)
    old = torch.distributions.Normal(old_mean, old_std, validate_args=False)
    kl = torch.distributions.kl_divergence(old, dist).sum(-1).mean()
    entropy = dist.entropy().sum(-1).mean()
    value_loss = (policy.value(batch) - returns).pow(2).mean()
    loss = config.value_coeff * value_loss
    if train_actor:
        loss = loss - surrogate.mean() + kl_coeff * kl - config.entropy_coeff * entropy
    return loss, {"policy_loss": float(-surrogate.mean().detach()),
                  "value_loss": float(value_loss.detach()),
                  "entropy": float(entropy.detach()), "kl": float(kl.detach())}


class _Rollout:
    """One iteration's samples, flattened to (T * E * D, ...)."""

    def __init__(self, policy: ViewpointPolicy, env: TrainingEnv, steps: int,
                 config: PPOConfig):
        obs = env.observe()
        physical, class_info, masks = [], [], []
        actions, log_probs, means, stds, values, rewards, dones = [], [], [], [], [], [], []
        returns, lengths, classified = [], [], []
        e, d = env.num_envs, env.config.drones
        for _ in range(steps):
            batch = ObservationBatch.from_encoded(obs)
            with torch.no_grad():
                dist = policy.distribution(batch)
                action = dist.sample()
                values.append(policy.value(batch).numpy())
            physical.append(batch.physical)
            class_info.append(batch.class_info)
            masks.append(batch.mask)
            actions.append(action)
            log_probs.append(dist.log_prob(action).sum(-1))
            means.append(dist.mean)
            stds.append(dist.stddev)
            result = env.step(action.numpy().reshape(e, d, 3))
            rewards.append(result.reward.reshape(-1))
            dones.append(np.repeat(result.done, d).astype(float))
            returns += list(result.episode_return)
            lengths += list(result.episode_length)
            classified += list(result.episode_classified)
            obs = result.observation
        with torch.no_grad():
            last_value = policy.value(ObservationBatch.from_encoded(obs)).numpy()
        advantages, value_targets = gae(np.array(rewards), np.array(values), np.array(dones),
                                        last_value, config.gamma, config.gae_lambda)
        self.batch = ObservationBatch(torch.cat(physical), torch.cat(class_info),
                                      torch.cat(masks))
        self.actions, self.log_probs = torch.cat(actions), torch.cat(log_probs)
        self.means, self.stds = torch.cat(means), torch.cat(stds)
        advantages = torch.as_tensor(advantages.reshape(-1), dtype=torch.float32)
        self.advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        self.returns = torch.as_tensor(value_targets.reshape(-1), dtype=torch.float32)
        self.episode_returns, self.episode_lengths = returns, lengths
        self.episode_classified = classified


def update(policy: ViewpointPolicy, optimizer: torch.optim.Optimizer, rollout: _Rollout,
           kl_coeff: float, config: PPOConfig, generator: torch.Generator,
           train_actor: bool = True) -> dict[str, float]:
    """``epochs`` passes of minibatch gradient steps over a rollout; mean statistics."""
    size = len(rollout.actions)
    totals: dict[str, float] = {}
    count = 0
    groups = [list(policy.actor.parameters()) + list(policy.action_head.parameters()),
              list(policy.critic.parameters()) + list(policy.value_head.parameters())]
    for _ in range(config.epochs):
        order = torch.randperm(size, generator=generator)
        for start in range(0, size, config.minibatch):
            idx = order[start:start + config.minibatch]
            loss, stats = ppo_loss(policy, rollout.batch[idx], rollout.actions[idx],
                                   rollout.log_probs[idx], rollout.means[idx],
                                   rollout.stds[idx], rollout.advantages[idx],
                                   rollout.returns[idx], kl_coeff, config, train_actor)
            optimizer.zero_grad()
            loss.backward()
            for group in groups:
                torch.nn.utils.clip_grad_norm_(group, config.max_grad_norm)
            optimizer.step()
            for key, value in stats.items():
                totals[key] = totals.get(key, 0.0) + value
            count += 1
    return {key: value / count for key, value in totals.items()}


def adapt_kl_coeff(kl_coeff: float, kl: float, target: float) -> float:
    """RLlib's rule: x1.5 when the KL overshoots twice the target, x0.5 below half of it."""
    if kl > 2.0 * target:
        return kl_coeff * 1.5
    if kl < 0.5 * target:
        return kl_coeff * 0.5
    return kl_coeff


def output_paths(out: Path) -> tuple[Path, Path, Path]:
    return (out.with_suffix(".csv"), out.with_suffix(".png"),
            out.with_name(out.stem + ".ckpt.pt"))


def plot_learning_curve(csv_path: Path, png_path: Path) -> None:
    """Mean episode return and classified fraction against environment steps."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    with csv_path.open() as f:
        # Iterations in which no episode ended have no return: leave them out.
        rows = [r for r in csv.DictReader(f) if not math.isnan(float(r["mean_return"]))]
    steps = [int(r["step"]) for r in rows]
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    top.plot(steps, [float(r["mean_return"]) for r in rows], "o-")
    top.set_ylabel("mean episode return")
    bottom.plot(steps, [float(r["classified_fraction"]) for r in rows], "o-")
    bottom.set_ylabel("classified fraction")
    bottom.set_xlabel("environment steps")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def fine_tune_config(env: EnvConfig) -> PPOConfig:
    """PPO after cloning (`ommatidia train-policy`): in the clone's arena ``env``, with
    all its person counts from the start (the related work's curriculum eases learning from
    scratch; a clone already copes with a crowd) and a third of the related work's step size, so
    that the first updates, on a critic still young, cannot undo the clone."""
    return dataclasses.replace(PPOConfig(), env=env, lr=1e-4,
                               curriculum=((0.0, env.persons[0], env.persons[1]),))


def warm_start(policy: ViewpointPolicy, init: Path, log_std: float) -> None:
    """Load the state_dict ``init`` (e.g. :func:`drone_agent.imitation.clone`'s) into
    ``policy`` and make its action std ``exp(log_std)`` everywhere: a cloned actor's
    log-std was never trained, and PPO's exploration should stay near the clone."""
    policy.load_state_dict(torch.load(Path(init), map_location="cpu", weights_only=True))
    dim = policy.action_head.out_features // 2
    with torch.no_grad():
        policy.action_head.weight[dim:] = 0.0
        policy.action_head.bias[dim:] = log_std


def train(steps: int, out: Path, progress: Callable[[IterationLog], None] | None = None,
          resume: bool = True, seed: int = 0, config: PPOConfig = PPOConfig(),
          init: Path | None = None) -> ViewpointPolicy:
    """Train for ``steps`` environment steps in total (one step of one environment, all
    its drones), resuming from ``<stem>.ckpt.pt`` when ``resume`` and it exists (its steps
    count towards ``steps``); a checkpoint is written after every iteration.  A fresh
    run starts from the weights ``init`` when given (:func:`warm_start`), fitting only
    the critic for ``config.critic_warmup`` iterations.  Returns the policy and writes
    its state_dict to ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    csv_path, png_path, ckpt_path = output_paths(out)
    torch.manual_seed(seed)
    policy = ViewpointPolicy(config.width, config.heads)
    if init is not None:
        warm_start(policy, init, config.init_log_std)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)
    step, iteration, kl_coeff = 0, 0, config.kl_coeff
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        policy.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        step, iteration, kl_coeff = state["step"], state["iteration"], state["kl_coeff"]
    else:
        csv_path.unlink(missing_ok=True)
    highest = max(high for _, _, high in config.curriculum)
    env_config = dataclasses.replace(config.env, persons=(1, highest))
    # Seeded by iteration too, so a resumed run draws fresh episodes, reproducibly.
    env = TrainingEnv(env_config, config.num_envs, seed=seed * 1_000_003 + iteration)
    env.set_person_range(*curriculum_stage(config.curriculum, step / max(steps, 1)))
    env.reset()
    generator = torch.Generator().manual_seed(seed * 1_000_003 + iteration)
    fields = [f.name for f in dataclasses.fields(IterationLog)]
    started = time.perf_counter()
    while step < steps:
        env.set_person_range(*curriculum_stage(config.curriculum, step / steps))
        rollout = _Rollout(policy, env, config.rollout_steps, config)
        warming = init is not None and iteration < config.critic_warmup
        stats = update(policy, optimizer, rollout, kl_coeff, config, generator,
                       train_actor=not warming)
        if not warming:
            kl_coeff = adapt_kl_coeff(kl_coeff, stats["kl"], config.kl_target)
        step += config.rollout_steps * config.num_envs
        iteration += 1
        row = IterationLog(
            step=step, iteration=iteration, episodes=len(rollout.episode_returns),
            mean_return=float(np.mean(rollout.episode_returns)) if rollout.episode_returns
            else math.nan,
            mean_length=float(np.mean(rollout.episode_lengths)) if rollout.episode_lengths
            else math.nan,
            classified_fraction=float(np.mean(rollout.episode_classified))
            if rollout.episode_classified else math.nan,
            kl_coeff=kl_coeff, max_persons=env.person_range[1],
            seconds=time.perf_counter() - started, **stats)
        new_file = not csv_path.exists()
        with csv_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            if new_file:
                writer.writeheader()
            writer.writerow(dataclasses.asdict(row))
        torch.save({"policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
                    "step": step, "iteration": iteration, "kl_coeff": kl_coeff}, ckpt_path)
        if progress is not None:
            progress(row)
    torch.save(policy.state_dict(), out)
    if csv_path.exists():
        plot_learning_curve(csv_path, png_path)
    return policy


def policy_actor(policy: ViewpointPolicy, deterministic: bool = True
                 ) -> Callable[[TrainingEnv, object], np.ndarray]:
    """An actor for :func:`evaluate` that runs ``policy`` on every drone's observation."""
    def act(env: TrainingEnv, obs) -> np.ndarray:
        with torch.inference_mode():
            action = policy.act(ObservationBatch.from_encoded(obs), deterministic)
        return action.numpy().reshape(env.num_envs, env.config.drones, 3)
    return act


def evaluate(config: EnvConfig, actor: Callable[[TrainingEnv, object], np.ndarray],
             episodes: int = 32, seed: int = 0) -> tuple[float, float]:
    """Mean return and mean classified fraction of ``episodes`` episodes (one per
    environment, all started together from ``seed``); ``actor(env, observation)`` gives
    the actions (e.g. :func:`policy_actor`, or ``lambda env, obs: greedy_actions(env)``)."""
    env = TrainingEnv(config, episodes, seed=seed)
    obs = env.reset()
    returns, classified = np.full(episodes, np.nan), np.full(episodes, np.nan)
    while np.isnan(returns).any():
        result = env.step(actor(env, obs))
        ended = np.flatnonzero(result.done)
        first = np.isnan(returns[ended])
        returns[ended[first]] = result.episode_return[first]
        classified[ended[first]] = result.episode_classified[first]
        obs = result.observation
    return float(returns.mean()), float(classified.mean())
