"""The viewpoint policy's actor at decision time, in numpy (< 1 ms a decision).

One decision is a forward pass over some 20 set elements: torch spends most of its
~1.4 ms there dispatching some 40 small operators; the same arithmetic in numpy takes a
fraction of that.  :class:`NumpyActor` is built from a trained
:class:`drone_agent.policy.ViewpointPolicy` (its actor and action head only: at test
time the mean action is used) and computes the mean action of eq. (11)-(12) with the
same operations in the same order, in float32; ``tests/test_policy.py`` holds it to the
torch network's output.  Training stays in torch (it needs the gradients).
"""

from __future__ import annotations

import math

import numpy as np

from .policy import ACTION_DIM, EncodedObservation, ViewpointPolicy, action_to_viewpoint

#: torch.nn.LayerNorm's default epsilon.
LAYER_NORM_EPS = 1e-5


def _layer_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    inv_n = np.float32(1.0 / x.shape[-1])  # sums, not np.mean: its wrapper costs as much
    centred = x - x.sum(axis=-1, keepdims=True) * inv_n
    var = (centred * centred).sum(axis=-1, keepdims=True) * inv_n
    return centred / np.sqrt(var + np.float32(LAYER_NORM_EPS)) * weight + bias


def _masked_softmax(scores: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """:func:`drone_agent.policy.masked_softmax` in numpy (all zeros on empty rows)."""
    filled = np.where(mask, scores, np.float32(-1e9))
    e = np.exp(filled - filled.max(axis=-1, keepdims=True, initial=-np.inf))
    return e / e.sum(axis=-1, keepdims=True) * mask


class NumpyActor:
    """The mean action of a :class:`ViewpointPolicy` for encoded observations."""

    def __init__(self, policy: ViewpointPolicy):
        state = {k: v.detach().cpu().numpy().astype(np.float32)
                 for k, v in policy.state_dict().items() if not k.startswith("critic.")}
        # x @ W^T with W^T stored contiguous: a transposed view sends numpy's matmul
        # down a slow path (8 ms a decision instead of well under 1)
        self.p = {k: np.ascontiguousarray(v.T) if k.endswith(".weight") and v.ndim == 2
                  else v for k, v in state.items()}
        self.heads = policy.heads
        self.d_head = policy.width // policy.heads
        self.scale = np.float32(1.0 / math.sqrt(self.d_head))

    def _affine(self, name: str, x: np.ndarray) -> np.ndarray:
        return x @ self.p[name + ".weight"] + self.p[name + ".bias"]

    def _block_out(self, prefix: str, concat: np.ndarray) -> np.ndarray:
        """LN(Res(LN(x))) that closes both attention blocks."""
        p = self.p
        x = _layer_norm(concat, p[prefix + ".norm_in.weight"], p[prefix + ".norm_in.bias"])
        x = x + np.maximum(self._affine(prefix + ".residual.affine", x), 0.0)
        return _layer_norm(x, p[prefix + ".norm_out.weight"], p[prefix + ".norm_out.bias"])

    def mean_action(self, obs: EncodedObservation) -> np.ndarray:
        """Mean actions (B, 3) for observations with leading shape (B,) (or none: (1, 3))."""
        # the batch size named, not -1: numpy cannot infer it for an empty set (K = 0:
        # no people yet and no team drone flying), which the torch network handles
        b = math.prod(obs.mask.shape[:-1])
        physical = obs.physical.reshape(b, *obs.physical.shape[-2:])
        class_info = obs.class_info.reshape(b, *obs.class_info.shape[-2:])
        mask = obs.mask.reshape(b, obs.mask.shape[-1])
        k = physical.shape[1]
        h, d = self.heads, self.d_head
        # eq. (11): self-attention over the physical parts
        qkv = self._affine("actor.attention.query_key_value", physical).reshape(b, k, 3, h, d)
        q, key, v = qkv.transpose(2, 0, 3, 1, 4)                          # (B, H, K, d)
        weights = _masked_softmax(q @ key.transpose(0, 1, 3, 2) * self.scale,
                                  mask[:, None, None, :])
        concat = (q + weights @ v).transpose(0, 2, 1, 3).reshape(b, k, h * d)
        latent = self._block_out("actor.attention", concat)
        # the class part joined after the first layer
        latent = self._affine("actor.class_layer.affine",
                              np.concatenate([latent, class_info], axis=-1))
        # eq. (12): pooling attention with the learned seed
        kv = self._affine("actor.pooling.key_value", latent).reshape(b, k, 2, h, d)
        keys, values = kv.transpose(2, 0, 3, 1, 4)
        seed = self.p["actor.pooling.seed"]                                # (H, d)
        pool = _masked_softmax((keys @ seed[:, :, None])[..., 0] * self.scale,
                               mask[:, None, :])                          # (B, H, K)
        pooled = seed + (pool[:, :, None, :] @ values)[:, :, 0, :]
        e2 = self._block_out("actor.pooling", pooled.reshape(b, h * d))
        return self._affine("action_head", e2)[:, :ACTION_DIM]

    def recommend_viewpoint(self, obs: EncodedObservation, drone_pose: np.ndarray
                            ) -> np.ndarray:
        """One decision, as :func:`drone_agent.policy.recommend_viewpoint` with torch."""
        return action_to_viewpoint(drone_pose, self.mean_action(obs)[0])
