"""Behaviour cloning of the greedy baseline, DAgger style: the learned policy's warm start
(paper sec. 5.2).

Pure PPO from scratch did not reach the greedy baseline on a 2-core CPU (a 41k-step run:
mean return -95 against greedy's +102, README), so training starts from a policy that
already does what greedy does.  Since an action means the same viewpoint in the training
environment and in the system (:func:`drone_agent.policy.action_to_viewpoint`), greedy's
viewpoints read back as actions (:func:`drone_agent.training_env.greedy_actions`) are an
exact imitation target.

DAgger (Ross et al., 2011): each round rolls the environments out with, per environment
and step, greedy's action with probability beta (1 in round 0, halved every round) and
the student's mean action otherwise, labels *every* visited state with greedy's action
and adds it to a dataset; the student is then fitted to the whole dataset by the squared
error of its mean action (the Gaussian's log-likelihood with a fixed std, up to a
constant).  Labelling the states the student itself reaches teaches it to recover from
its own mistakes, which cloning greedy's states alone does not (a student that drifts
off greedy's path meets states it never saw).

:func:`clone` writes beside ``out``: ``<stem>.csv`` (one row per round) and
``<stem>.png`` (its curve); ``out`` itself is the policy's state_dict.
"""

from __future__ import annotations

import csv
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from drone_agent.policy import ObservationBatch, ViewpointPolicy
from drone_agent.training_env import EnvConfig, TrainingEnv, greedy_actions


def scene_like_env() -> EnvConfig:
    """The training arena of the imitation phase: the project's scenes' footprint (street
    97 m x 27 m, font 97 m x 50 m) and up to their busiest crowd (15 people), so the
    clone has seen the distances and counts it meets in `ommatidia run` (the related
    work's 50 m x 50 m arena with up to 12 never puts the drones 90 m apart, as the street's
    start does); everything else as in the related work's arena."""
    return EnvConfig(arena_m=(100.0, 40.0), persons=(1, 15))


@dataclass(frozen=True)
class ImitationConfig:
    """Hyper-parameters of :func:`clone`; the defaults (`ommatidia train-policy`'s) take
    about 6 minutes on one core of a 2-core machine."""

    rounds: int = 40
    num_envs: int = 16
    rollout_steps: int = 64          # per round: 16 x 64 x 2 drones = 2048 labelled states
    updates_per_round: int = 60
    minibatch: int = 256
    lr: float = 1e-3
    final_lr_fraction: float = 0.1   # the step size falls linearly to lr x this
    dataset_max: int = 120_000       # the oldest states are dropped beyond this
    teacher_decay: float = 0.5       # beta of round r is teacher_decay ** r
    width: int = 128
    heads: int = 4
    env: EnvConfig = field(default_factory=scene_like_env)

    def __post_init__(self):
        if self.rounds < 1 or self.updates_per_round < 1:
            raise ValueError(f"need at least one round and update, got {self.rounds}, "
                             f"{self.updates_per_round}")
        if not 0.0 <= self.teacher_decay <= 1.0:
            raise ValueError(f"teacher_decay must be in [0, 1], got {self.teacher_decay}")


@dataclass(frozen=True)
class RoundLog:
    """One row of the imitation CSV: ``rollout_error`` is the student's mean squared
    error against greedy on the states of this round's rollout *before* fitting them (the
    on-policy imitation error DAgger drives down), ``fit_error`` the mean over this
    round's minibatches."""

    round: int
    beta: float
    samples: int
    rollout_error: float
    fit_error: float
    seconds: float


class LabelledStates:
    """The DAgger dataset: observations (S, K, ...) with greedy's actions (S, 3), a ring
    of at most ``capacity`` states (all observations of one environment share K)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.batch: ObservationBatch | None = None
        self.actions = torch.zeros(0, 3)

    def add(self, batch: ObservationBatch, actions: torch.Tensor) -> None:
        if self.batch is None:
            self.batch = batch
            self.actions = actions
        else:
            self.batch = ObservationBatch(torch.cat([self.batch.physical, batch.physical]),
                                          torch.cat([self.batch.class_info, batch.class_info]),
                                          torch.cat([self.batch.mask, batch.mask]))
            self.actions = torch.cat([self.actions, actions])
        if len(self.actions) > self.capacity:
            self.batch = self.batch[-self.capacity:]
            self.actions = self.actions[-self.capacity:]

    def __len__(self) -> int:
        return len(self.actions)


def imitation_error(policy: ViewpointPolicy, batch: ObservationBatch,
                    target: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the policy's mean action against ``target`` (the loss)."""
    return (policy.act(batch, deterministic=True) - target).pow(2).sum(-1).mean()


def dagger_rollout(policy: ViewpointPolicy, env: TrainingEnv, steps: int, beta: float,
                   rng: np.random.Generator) -> tuple[ObservationBatch, torch.Tensor]:
    """``steps`` steps of every environment, each step driven per environment by greedy
    with probability ``beta`` and by the student's mean otherwise; every drone's
    observation with greedy's action for it, flattened to (steps * E * D, ...)."""
    obs = env.observe()
    batches, labels = [], []
    e, d = env.num_envs, env.config.drones
    for _ in range(steps):
        batch = ObservationBatch.from_encoded(obs)
        teacher = greedy_actions(env)
        with torch.no_grad():
            student = policy.act(batch, deterministic=True).numpy().reshape(e, d, 3)
        by_teacher = rng.random(e) < beta
        batches.append(batch)
        labels.append(torch.as_tensor(teacher.reshape(-1, 3), dtype=torch.float32))
        obs = env.step(np.where(by_teacher[:, None, None], teacher, student)).observation
    return (ObservationBatch(torch.cat([b.physical for b in batches]),
                             torch.cat([b.class_info for b in batches]),
                             torch.cat([b.mask for b in batches])),
            torch.cat(labels))


def clone(out: Path, progress: Callable[[RoundLog], None] | None = None, seed: int = 0,
          config: ImitationConfig = ImitationConfig()) -> ViewpointPolicy:
    """Fit a fresh policy to greedy by ``config.rounds`` DAgger rounds (module doc);
    writes its state_dict to ``out`` and the log and curve beside it; returns it.
    Deterministic for a seed on one thread."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out.with_suffix(".csv"), out.with_suffix(".png")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    policy = ViewpointPolicy(config.width, config.heads)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)
    env = TrainingEnv(config.env, config.num_envs, seed=seed)
    env.reset()
    data = LabelledStates(config.dataset_max)
    generator = torch.Generator().manual_seed(seed)
    fields = [f.name for f in dataclasses.fields(RoundLog)]
    started = time.perf_counter()
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for r in range(config.rounds):
            beta = config.teacher_decay ** r
            for group in optimizer.param_groups:
                group["lr"] = config.lr * (1.0 - (1.0 - config.final_lr_fraction)
                                           * r / max(config.rounds - 1, 1))
            batch, labels = dagger_rollout(policy, env, config.rollout_steps, beta, rng)
            with torch.no_grad():
                rollout_error = float(imitation_error(policy, batch, labels))
            data.add(batch, labels)
            fit = []
            for _ in range(config.updates_per_round):
                idx = torch.randint(len(data), (config.minibatch,), generator=generator)
                loss = imitation_error(policy, data.batch[idx], data.actions[idx])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                fit.append(float(loss.detach()))
            row = RoundLog(round=r + 1, beta=beta, samples=len(data),
                           rollout_error=rollout_error, fit_error=float(np.mean(fit)),
                           seconds=time.perf_counter() - started)
            writer.writerow(dataclasses.asdict(row))
            f.flush()
            if progress is not None:
                progress(row)
    torch.save(policy.state_dict(), out)
    plot_imitation_curve(csv_path, png_path)
    return policy


def plot_imitation_curve(csv_path: Path, png_path: Path) -> None:
    """Imitation error on the student's own states (and on the fitted minibatches)
    against the round."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    rounds = [int(r["round"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.semilogy(rounds, [float(r["rollout_error"]) for r in rows], "o-",
                label="on the student's new states (before fitting)")
    ax.semilogy(rounds, [float(r["fit_error"]) for r in rows], ".-", label="fitted minibatches")
    ax.set_xlabel("DAgger round")
    ax.set_ylabel("squared error vs greedy")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
