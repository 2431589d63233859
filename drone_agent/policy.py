"""The learned viewpoint policy of paper section 5.2: eq. (11)-(12) in torch.

What one drone sees is a *set*: one element per tracked person, plus one per other drone.
Each element is split, as in the paper, into a physical part o^p (where it is and how it
moves, in this drone's frame) and a class part o^c (what is known about its logo):

    o^p = [x / 10 m, y / 10 m, cos(rel. heading), sin(rel. heading), vx, vy (m/s), is_drone,
           claims_first]
    o^c = [global information, local information, classified]

* "information" is H(uniform) - H(belief), in bits, divided by log2(G) so it lies in
  [0, 1]; *global* uses the belief shared by all drones, *local* this drone's own last
  measurement of the person (uniform when it did not see the person in its last image).
* "classified" is 1 when the global belief's largest entry is above 0.95 (the related work).
* Choice: the relative heading is given as (cos, sin) rather than the related work's one angle:
  no jump at +-180 degrees, and a person whose heading is unknown (a tracker's heading
  comes from its velocity, so a person standing still has none) gets (0, 0).
* Choice: the other drones are elements of the same set with ``is_drone = 1``, their
  relative yaw as heading, their last velocity, and a class part of zeros.  Attention
  then sees which people another drone is already close to and facing, which is what
  lets two drones learn not to chase the same person.
* Choice: ``claims_first`` is 1 for another drone that comes before this one in the
  team's order (drone ids sorted), 0 otherwise and for persons.  Two drones near the
  same person must break the tie the same way, each from its own view; the greedy
  baseline breaks it by that order (drone_agent.greedy), and without the flag a drone
  cannot tell which of the two it is: a clone of greedy then averages "take it" and
  "leave it" and both drones stall side by side (measured: street-busy seed 0, the
  drones within 10 m of each other in half of the decisions, TC 46).

The network (:class:`ViewpointPolicy`): the self-attention block of eq. (11) over the
physical parts, the class part concatenated and mapped back by W_c, the pooling
attention of eq. (12) with a learned seed per head, and a dense layer to the mean and
log-std of a diagonal Gaussian over the action a = (dx, dy, dyaw): the recommended
viewpoint's offset in this drone's frame over 10 m and its yaw offset over pi
(:func:`action_to_viewpoint`).

* Choice: the action is *clipped* to [-1, 1] where it is used (:func:`action_to_viewpoint`),
  not squashed by tanh, so PPO's log-probabilities are those of the plain Gaussian.
* Choice: the value is a linear layer on e^2 (the paper) of a *separate* encoder of the
  same shape (the related work: no layers shared between policy and value), so the value loss cannot
  disturb the policy's features; only the actor runs at decision time.
* Any number of elements works, zero included: padded elements are masked out of every
  softmax, and with nothing to attend to eq. (12) leaves the seed alone.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from drone_agent.beliefs import CLASSIFIED_THRESHOLD
from drone_agent.decision import STEP_S, heading_from_velocity, to_drone_frame

#: o^p: x, y, cos and sin of the relative heading, vx, vy, is_drone, claims_first.
PHYSICAL_DIM = 8
#: o^c: global information, local information, classified flag.
CLASS_DIM = 3
#: a = (dx, dy, dyaw), each in [-1, 1].
ACTION_DIM = 3
#: Relative positions are divided by this, so people within a camera's reach are O(1).
POSITION_SCALE_M = 10.0
#: The action is read as a viewpoint up to this far (x and y each) in training and in the
#: system alike (see :func:`action_to_viewpoint`).  Choice: 10 m, not the related work's 3 m: the
#: MPC flies at up to 5 m/s and slows for a goal it is about to reach, so with 3 m
#: viewpoints the drones flew street-busy seed 3 at mean 1.9-2.0 m/s, never above 3.8,
#: while greedy's farther viewpoints had them at 4.2-4.9 m/s 10 % of the time.
VIEWPOINT_REACH_M = 10.0
#: The viewpoint's yaw is the drone's yaw + a_yaw * pi: any heading is reachable.
VIEWPOINT_YAW_REACH_RAD = math.pi
#: The related work: a yaw change of up to 60 deg/s over one step (the training drone's turn rate).
YAW_STEP_RAD = math.radians(60.0) * STEP_S
#: Log-std bounds of the action Gaussian (std from 0.007 to 7.4).
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
#: Initial action std: wide enough to explore, narrow enough that few actions clip.
INITIAL_LOG_STD = -0.5
#: The shipped weights of `ommatidia train-policy`'s defaults, the learned policy's default.
DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "viewpoint_policy.pt"


# -- observation ------------------------------------------------------------------------

@dataclass(frozen=True)
class EncodedObservation:
    """One or many drones' observation sets, numpy: ``physical`` (..., K, 7), ``class_info``
    (..., K, 3), ``mask`` (..., K) True for real elements; persons first, then drones."""

    physical: np.ndarray
    class_info: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True)
class ObservationBatch:
    """The network's input, torch: ``physical`` (B, K, 7), ``class_info`` (B, K, 3) and
    ``mask`` (B, K) bool."""

    physical: torch.Tensor
    class_info: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def from_encoded(cls, obs: EncodedObservation) -> "ObservationBatch":
        """Flatten any leading shape of ``obs`` into the batch axis."""
        b, k = math.prod(obs.mask.shape[:-1]), obs.mask.shape[-1]
        return cls(torch.as_tensor(obs.physical.reshape(b, k, PHYSICAL_DIM), dtype=torch.float32),
                   torch.as_tensor(obs.class_info.reshape(b, k, CLASS_DIM), dtype=torch.float32),
                   torch.as_tensor(obs.mask.reshape(b, k), dtype=torch.bool))

    def __getitem__(self, index) -> "ObservationBatch":
        return ObservationBatch(self.physical[index], self.class_info[index], self.mask[index])


def entropy_bits(p: np.ndarray) -> np.ndarray:
    """Shannon entropy in bits over the last axis (0 log 0 = 0)."""
    p = np.asarray(p, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * np.log2(np.where(p > 0, p, 1.0)), 0.0)
    return -terms.sum(axis=-1)


def information_fraction(p: np.ndarray) -> np.ndarray:
    """(H(uniform) - H(p)) / H(uniform): 0 for the uniform vector, 1 for a certain one."""
    g = np.asarray(p).shape[-1]
    return 1.0 - entropy_bits(p) / math.log2(g)


def encode_observation(person_xy: np.ndarray, person_velocity: np.ndarray,
                       global_belief: np.ndarray, local_probs: np.ndarray,
                       drone_pose: np.ndarray, other_drone_poses: np.ndarray | None = None,
                       other_drone_velocity: np.ndarray | None = None,
                       other_drone_first: np.ndarray | None = None,
                       person_mask: np.ndarray | None = None,
                       person_heading: np.ndarray | None = None) -> EncodedObservation:
    """The observation set o_q of a drone (section 5.2), as laid out in the module doc.

    ``person_xy``, ``person_velocity`` (..., N, 2): the trackers' ground positions and
    velocities (world frame); ``global_belief`` (..., N, G): the shared beliefs;
    ``local_probs`` (..., N, G): this drone's last measurement of each person (uniform
    if none); ``drone_pose`` (..., 3): x, y, yaw (radians); ``other_drone_poses``
    (..., M, 3), ``other_drone_velocity`` (..., M, 2, default 0) and
    ``other_drone_first`` (..., M): which of them claim before this drone (default none,
    as for the team's first drone); ``person_mask``
    (..., N): which person rows are real (default all); ``person_heading`` (..., N): true
    headings where they are known, else headings come from the velocities.  All leading
    shapes must agree, so a batched environment encodes every drone in one call.
    """
    person_xy = np.asarray(person_xy, dtype=float)
    person_velocity = np.asarray(person_velocity, dtype=float)
    drone_pose = np.asarray(drone_pose, dtype=float)
    lead, n = person_xy.shape[:-2], person_xy.shape[-2]
    x, y, yaw = drone_pose[..., 0], drone_pose[..., 1], drone_pose[..., 2]
    if person_heading is None:
        heading, heading_known = heading_from_velocity(person_velocity)
    else:
        heading = np.asarray(person_heading, dtype=float)
        heading_known = np.ones(heading.shape, dtype=bool)
    rel = to_drone_frame(person_xy - np.stack([x, y], axis=-1)[..., None, :], yaw)
    rel_heading = heading - yaw[..., None]
    persons_p = np.concatenate([
        rel / POSITION_SCALE_M,
        (np.stack([np.cos(rel_heading), np.sin(rel_heading)], axis=-1)
         * heading_known[..., None]),
        to_drone_frame(person_velocity, yaw),
        np.zeros(lead + (n, 2)),
    ], axis=-1)
    persons_c = np.stack([
        information_fraction(global_belief),
        information_fraction(local_probs),
        (np.asarray(global_belief).max(axis=-1) > CLASSIFIED_THRESHOLD).astype(float),
    ], axis=-1)
    persons_mask = (np.ones(lead + (n,), dtype=bool) if person_mask is None
                    else np.asarray(person_mask, dtype=bool))

    if other_drone_poses is None:
        other_drone_poses = np.zeros(lead + (0, 3))
    other = np.asarray(other_drone_poses, dtype=float)
    m = other.shape[-2]
    other_v = (np.zeros(lead + (m, 2)) if other_drone_velocity is None
               else np.asarray(other_drone_velocity, dtype=float))
    first = (np.zeros(lead + (m,)) if other_drone_first is None
             else np.broadcast_to(np.asarray(other_drone_first, dtype=float), lead + (m,)))
    rel_d = to_drone_frame(other[..., :2] - np.stack([x, y], axis=-1)[..., None, :], yaw)
    rel_yaw = other[..., 2] - yaw[..., None]
    drones_p = np.concatenate([
        rel_d / POSITION_SCALE_M,
        np.stack([np.cos(rel_yaw), np.sin(rel_yaw)], axis=-1),
        to_drone_frame(other_v, yaw),
        np.ones(lead + (m, 1)),
        first[..., None],
    ], axis=-1)
    physical = np.concatenate([persons_p, drones_p], axis=-2)
    class_info = np.concatenate([persons_c, np.zeros(lead + (m, CLASS_DIM))], axis=-2)
    mask = np.concatenate([persons_mask, np.ones(lead + (m,), dtype=bool)], axis=-1)
    # Padded rows may hold anything upstream; zero them so they stay finite downstream.
    physical = np.where(mask[..., None], physical, 0.0)
    class_info = np.where(mask[..., None], class_info, 0.0)
    return EncodedObservation(physical.astype(np.float32), class_info.astype(np.float32), mask)


def action_to_viewpoint(drone_pose: np.ndarray, action: np.ndarray) -> np.ndarray:
    """The recommended viewpoint (x, y, yaw) (..., 3) for an action (..., 3).

    The action is clipped to [-1, 1] (the policy's Gaussian is not squashed).  The
    related work's test-time reading: the viewpoint is the current position + R(yaw) * reach * a_xy
    (reach :data:`VIEWPOINT_REACH_M`); its yaw is the drone's + pi * a_yaw.  Choice: the
    action means this *viewpoint* in training as well (the related work's training
    reading, a displacement of up to one step,
    made a policy that learned "go there" overshoot 6x when its action was read as a
    3 m viewpoint): the training drone flies towards the viewpoint at its speed limit
    (:func:`move_towards`) and the system hands the same viewpoint to the MPC, so one
    action is one thing everywhere, and the greedy baseline's viewpoints convert to
    actions exactly (:func:`viewpoint_to_action`), which is what imitation needs.
    """
    pose = np.asarray(drone_pose, dtype=float)
    a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    yaw = pose[..., 2]
    c, s = np.cos(yaw), np.sin(yaw)
    dx = VIEWPOINT_REACH_M * (c * a[..., 0] - s * a[..., 1])
    dy = VIEWPOINT_REACH_M * (s * a[..., 0] + c * a[..., 1])
    new_yaw = wrap_angle(yaw + VIEWPOINT_YAW_REACH_RAD * a[..., 2])
    return np.stack([pose[..., 0] + dx, pose[..., 1] + dy, new_yaw], axis=-1)


def viewpoint_to_action(drone_pose: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """The action (..., 3) whose viewpoint is ``viewpoint`` (..., 3), the inverse of
    :func:`action_to_viewpoint`: exact when the viewpoint lies within the reach box
    (|dx|, |dy| <= :data:`VIEWPOINT_REACH_M` in the drone frame), else the offset is shrunk into the box along
    its own direction, so the drone still flies straight at the viewpoint (a
    component-wise clip would bend its course)."""
    pose = np.asarray(drone_pose, dtype=float)
    viewpoint = np.asarray(viewpoint, dtype=float)
    offset = to_drone_frame((viewpoint[..., :2] - pose[..., :2])[..., None, :],
                            pose[..., 2])[..., 0, :] / VIEWPOINT_REACH_M
    scale = np.maximum(np.abs(offset).max(axis=-1, keepdims=True), 1.0)
    turn = wrap_angle(viewpoint[..., 2] - pose[..., 2]) / VIEWPOINT_YAW_REACH_RAD
    return np.concatenate([offset / scale, turn[..., None]], axis=-1)


def move_towards(drone_pose: np.ndarray, viewpoint: np.ndarray, move_m: float,
                 turn_rad: float) -> np.ndarray:
    """The pose (..., 3) after one step of a drone at ``drone_pose`` flying to
    ``viewpoint``: straight at it by at most ``move_m``, turning towards its yaw (the
    short way) by at most ``turn_rad``; the training environment's stand-in for the
    MPC, whose speed and yaw-rate limits these are (the related work: 2 m/s, 60 deg/s)."""
    pose = np.asarray(drone_pose, dtype=float)
    viewpoint = np.asarray(viewpoint, dtype=float)
    offset = viewpoint[..., :2] - pose[..., :2]
    distance = np.linalg.norm(offset, axis=-1, keepdims=True)
    step = offset * np.minimum(1.0, move_m / np.maximum(distance, 1e-12))
    turn = np.clip(wrap_angle(viewpoint[..., 2] - pose[..., 2]), -turn_rad, turn_rad)
    return np.concatenate([pose[..., :2] + step, wrap_angle(pose[..., 2] + turn)[..., None]],
                          axis=-1)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(angle, dtype=float)))


# -- network ----------------------------------------------------------------------------

def masked_softmax(scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis restricted to ``mask`` (broadcast to ``scores``); rows
    with nothing unmasked give all zeros.

    Masked scores are set to a large finite negative (not -inf) and the result multiplied
    by the mask: -inf would make empty rows NaN, and NaN poisons gradients even where a
    ``torch.where`` discards it.  An empty last axis (no elements at all) is fine.
    """
    filled = scores.masked_fill(~mask, -1e9)
    return torch.softmax(filled, dim=-1) * mask.to(scores.dtype)


class ResidualLayer(nn.Module):
    """Res^l(x) = x + ReLU(F(x; W^l)) of eq. (11)-(12)."""

    def __init__(self, width: int):
        super().__init__()
        self.affine = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.relu(self.affine(x))


class SelfAttentionBlock(nn.Module):
    """Eq. (11), the self-attention block over the physical parts of the set.

    e~_i^h = F(o_i; W_q^h) + sum_j lambda_ij^h F(o_j; W_v^h), with lambda_ij^h the softmax
    over the real elements j of F(o_i; W_q^h) . F(o_j; W_k^h) / sqrt(d_h); then
    e_i = LN(Res(LN(concat_h e~_i^h))).  Padded rows come out finite and are ignored
    downstream (eq. 12 masks them).
    """

    def __init__(self, d_in: int, heads: int, d_head: int):
        super().__init__()
        self.heads, self.d_head = heads, d_head
        width = heads * d_head
        # W_q, W_k and W_v of all heads in one affine map: one matrix product, not three.
        self.query_key_value = nn.Linear(d_in, 3 * width)
        self.norm_in = nn.LayerNorm(width)
        self.residual = ResidualLayer(width)
        self.norm_out = nn.LayerNorm(width)

    def forward(self, physical: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, k, _ = physical.shape
        qkv = self.query_key_value(physical).view(b, k, 3, self.heads, self.d_head)
        q, key, v = qkv.permute(2, 0, 3, 1, 4)                           # (B, H, K, d_h) each
        scores = q @ key.transpose(-1, -2) * (1.0 / math.sqrt(self.d_head))  # (B, H, K, K)
        weights = masked_softmax(scores, mask[:, None, None, :])
        heads = q + weights @ v
        concat = heads.transpose(1, 2).reshape(b, k, self.heads * self.d_head)
        return self.norm_out(self.residual(self.norm_in(concat)))


class ClassInformationLayer(nn.Module):
    """Section 5.2.1: e_i^1 <- F([e_i^1, o^c_i]; W_c), the class part joined after the
    first layer and mapped back to d_enc."""

    def __init__(self, width: int, d_class: int):
        super().__init__()
        self.affine = nn.Linear(width + d_class, width)

    def forward(self, latent: torch.Tensor, class_info: torch.Tensor) -> torch.Tensor:
        return self.affine(torch.cat([latent, class_info], dim=-1))


class PoolingAttention(nn.Module):
    """Eq. (12), pooling multi-head attention with a learned seed v_s^h per head.

    e~^{2,h} = v_s^h + sum_j lambda_j^h F(e_j; W_v^h), lambda_j^h the softmax over the real
    elements j of v_s^h . F(e_j; W_k^h) / sqrt(d_h); e^2 = LN(Res(LN(concat_h e~^{2,h}))).
    With no real element the sum is empty and e^2 comes from the seed alone.
    """

    def __init__(self, width: int, heads: int, d_head: int):
        super().__init__()
        self.heads, self.d_head = heads, d_head
        self.seed = nn.Parameter(torch.randn(heads, d_head) / math.sqrt(d_head))
        # W_k and W_v of all heads in one affine map.
        self.key_value = nn.Linear(width, 2 * heads * d_head)
        self.norm_in = nn.LayerNorm(heads * d_head)
        self.residual = ResidualLayer(heads * d_head)
        self.norm_out = nn.LayerNorm(heads * d_head)

    def forward(self, latent: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, k, _ = latent.shape
        kv = self.key_value(latent).view(b, k, 2, self.heads, self.d_head)
        keys, values = kv.permute(2, 0, 3, 1, 4)                          # (B, H, K, d_h) each
        scores = (keys @ self.seed[:, :, None]).squeeze(-1) * (1.0 / math.sqrt(self.d_head))
        weights = masked_softmax(scores, mask[:, None, :])                # (B, H, K)
        pooled = self.seed + (weights[:, :, None, :] @ values).squeeze(-2)  # (B, H, d_h)
        concat = pooled.reshape(b, self.heads * self.d_head)
        return self.norm_out(self.residual(self.norm_in(concat)))


class SetEncoder(nn.Module):
    """o_q -> e^2: eq. (11), then W_c, then eq. (12)."""

    def __init__(self, width: int = 128, heads: int = 4):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not a multiple of heads {heads}")
        d_head = width // heads
        self.attention = SelfAttentionBlock(PHYSICAL_DIM, heads, d_head)
        self.class_layer = ClassInformationLayer(width, CLASS_DIM)
        self.pooling = PoolingAttention(width, heads, d_head)

    def forward(self, obs: ObservationBatch) -> torch.Tensor:
        latent = self.attention(obs.physical, obs.mask)
        latent = self.class_layer(latent, obs.class_info)
        return self.pooling(latent, obs.mask)


class ViewpointPolicy(nn.Module):
    """pi_phi(a | o_q): a diagonal Gaussian over a = (dx, dy, dyaw), and the value V(o_q).

    The actor's e^2 goes through one dense layer to the mean and log-std (section 5.2.1);
    the value is v_v^T e^2 of a separate encoder of the same shape (see module doc).
    """

    def __init__(self, width: int = 128, heads: int = 4):
        super().__init__()
        self.width, self.heads = width, heads
        self.actor = SetEncoder(width, heads)
        self.action_head = nn.Linear(width, 2 * ACTION_DIM)
        self.critic = SetEncoder(width, heads)
        self.value_head = nn.Linear(width, 1)
        # Start near a = 0 with the same std everywhere, so early exploration is even.
        with torch.no_grad():
            self.action_head.weight.mul_(0.01)
            self.action_head.bias.zero_()
            self.action_head.bias[ACTION_DIM:] = INITIAL_LOG_STD

    def distribution(self, obs: ObservationBatch) -> torch.distributions.Normal:
        mean, log_std = self.action_head(self.actor(obs)).chunk(2, dim=-1)
        return torch.distributions.Normal(mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp(),
                                          validate_args=False)

    def value(self, obs: ObservationBatch) -> torch.Tensor:
        return self.value_head(self.critic(obs)).squeeze(-1)

    def act(self, obs: ObservationBatch, deterministic: bool = False) -> torch.Tensor:
        """Sampled actions (B, 3), or the means when ``deterministic`` (unclipped: the
        consumer clips, see :func:`action_to_viewpoint`)."""
        if deterministic:
            return self.action_head(self.actor(obs))[:, :ACTION_DIM]
        return self.distribution(obs).sample()


def recommend_viewpoint(policy: ViewpointPolicy, obs: EncodedObservation,
                        drone_pose: np.ndarray) -> np.ndarray:
    """One decision: the viewpoint (x, y, yaw) for one drone's observation (the mean
    action: at test time the policy is used deterministically)."""
    with torch.inference_mode():
        action = policy.act(ObservationBatch.from_encoded(obs), deterministic=True)[0]
    return action_to_viewpoint(drone_pose, action.numpy())


def load_policy(path: str | Path) -> ViewpointPolicy:
    """A policy from a state_dict file written by :func:`drone_agent.ppo.train`, in eval
    mode; width and heads are read off the seed's shape (heads, d_head)."""
    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    heads, d_head = state["actor.pooling.seed"].shape
    policy = ViewpointPolicy(width=heads * d_head, heads=heads)
    policy.load_state_dict(state)
    return policy.eval()


def policy_inference_ms(persons: int = 15, drones: int = 2, repeats: int = 200,
                        policy: ViewpointPolicy | None = None, seed: int = 0,
                        backend: str = "numpy") -> float:
    """Median wall time of one decision (encode + network + viewpoint), in ms, on one
    CPU thread; ``drones`` counts this one, the others become set elements.
    ``backend``: "numpy" (:class:`drone_agent.actor_numpy.NumpyActor`, what a drone
    runs) or "torch" (this module's network)."""
    from .actor_numpy import NumpyActor  # it imports this module

    rng = np.random.default_rng(seed)
    policy = (policy or ViewpointPolicy()).eval()
    if backend not in ("numpy", "torch"):
        raise ValueError(f"backend must be numpy or torch, got {backend!r}")
    actor = NumpyActor(policy)
    g = 6
    belief = rng.dirichlet(np.ones(g), size=persons)
    pose = np.array([0.0, 0.0, 0.3])
    inputs = dict(person_xy=rng.uniform(-20, 20, (persons, 2)),
                  person_velocity=rng.normal(0, 1, (persons, 2)), global_belief=belief,
                  local_probs=np.full((persons, g), 1 / g), drone_pose=pose,
                  other_drone_poses=rng.uniform(-10, 10, (drones - 1, 3)))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            obs = encode_observation(**inputs)
            if backend == "numpy":
                actor.recommend_viewpoint(obs, pose)
            else:
                recommend_viewpoint(policy, obs, pose)
            times.append(time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)
    return 1000.0 * float(np.median(times))
