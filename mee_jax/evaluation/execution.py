"""Chunk execution at evaluation: which action of the predicted chunks the environment gets at each step.

A policy predicts a chunk of K actions (N, K, D) per step; evaluation executes one action per step, chosen by
:class:`ChunkExecution`:

* closed loop (``replan_steps`` 1, the default): the first action of the chunk predicted now;
* open loop for k steps (``replan_steps`` k <= K, openpi's ``replan_steps``): actions 0..k-1 of the chunk
  predicted at the last multiple of k — the policy runs only at those steps (``jax.lax.cond`` skips it in
  between, so evaluation costs k times fewer forward passes);
* temporal ensembling (``temporal_ensemble`` m > 0, ACT, Zhao et al. 2023): the weighted mean of the
  predictions for now of every chunk predicted in the last K steps of the episode, weights exp(-m·i) with
  i = 0 for the oldest;
* adaptive ensembling (``adaptive_ensemble`` h > 0, SimplerEnv's evaluations of Octo and OpenVLA-style chunked
  policies, horizon 7 and α = 0.1 there): the weighted mean of the predictions for now of the chunks predicted
  in the last h steps, weights exp(α·cos(p_a, p_0)) where p_0 is the newest chunk's prediction — predictions
  that disagree with the newest count less;

and, with ``binarize_gripper``, the gripper command (the last action dimension) becomes its sign, as the
LIBERO/OpenVLA evaluations do. Chunks are in the environment's action space (unnormalised) here.

The carry holds a per-environment step counter since the episode start and the last chunks, newest first;
the prediction for now of the chunk from a steps ago is its entry a, so every reading is of the "diagonal"
``chunks[:, a, a]``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp


def push_chunk(chunks: jax.Array, chunk: jax.Array) -> jax.Array:
    """(N, S, K, D) past chunks, newest first, and a new (N, K, D) one -> (N, S, K, D) without the oldest."""
    return jnp.concatenate([chunk[:, None], chunks[:, :-1]], axis=1)


def predictions_for_now(chunks: jax.Array) -> jax.Array:
    """(N, S, K, D) past chunks, newest first -> (N, S, D): entry a is what the chunk predicted a steps ago
    says for the current step (its action a)."""
    ages = jnp.arange(chunks.shape[1])
    return chunks[:, ages, ages]


def ensemble_weights(step: jax.Array, chunk: int, m: float) -> jax.Array:
    """(N,) steps since the episode start -> (N, K) normalised weights over the chunks predicted 0..K-1 steps
    ago: ACT's exp(-m·i), i = 0 for the oldest chunk that covers the current step, 0 for chunks from before
    the episode start (at step t only the min(t + 1, K) newest exist)."""
    ages = jnp.arange(chunk)
    count = jnp.minimum(step + 1, chunk)[:, None]  # (N, 1) chunks that cover the current step
    weights = jnp.where(ages < count, jnp.exp(-m * (count - 1 - ages)), 0.0)
    return weights / weights.sum(axis=1, keepdims=True)


COSINE_EPSILON = 1e-7  # keeps the cosine finite for an all-zero prediction


def adaptive_weights(now: jax.Array, step: jax.Array, horizon: int, alpha: float) -> jax.Array:
    """(N, S, D) predictions for now (newest first, S >= ``horizon``) and (N,) steps since the episode start ->
    (N, S) normalised weights exp(α·cos(now_a, now_0)) over the min(step + 1, horizon) newest, 0 elsewhere."""
    newest = now[:, :1]
    cosine = jnp.sum(now * newest, axis=-1) / (
        jnp.linalg.norm(now, axis=-1) * jnp.linalg.norm(newest, axis=-1) + COSINE_EPSILON)
    count = jnp.minimum(step + 1, horizon)[:, None]
    weights = jnp.where(jnp.arange(now.shape[1]) < count, jnp.exp(alpha * cosine), 0.0)
    return weights / weights.sum(axis=1, keepdims=True)


def binarized_gripper(actions: jax.Array) -> jax.Array:
    """(..., D) env actions -> the same with the gripper command (the last dimension) replaced by its sign:
    +1 where it is >= 0, else -1."""
    return actions.at[..., -1].set(jnp.where(actions[..., -1] >= 0, 1.0, -1.0))


@dataclasses.dataclass(frozen=True)
class ChunkExecution:
    """How the chunks of a policy with chunk length ``chunk`` become executed actions (see the module)."""

    chunk: int
    replan_steps: int = 1
    temporal_ensemble: float = 0.0
    binarize_gripper: bool = False
    adaptive_ensemble: int = 0
    adaptive_alpha: float = 0.1

    def __post_init__(self):
        if not 1 <= self.replan_steps <= self.chunk:
            raise ValueError(
                f"replan_steps {self.replan_steps} must be in [1, the policy's chunk length K={self.chunk}]"
            )
        # inf made every ensemble weight NaN (so every action, which the environment turns into a no-op), and
        # NaN compared false everywhere, silently turning ensembling off.
        if not (math.isfinite(self.temporal_ensemble) and self.temporal_ensemble >= 0):
            raise ValueError(f"temporal_ensemble must be finite and >= 0, got {self.temporal_ensemble}")
        if self.temporal_ensemble > 0 and self.replan_steps != 1:
            raise ValueError(
                f"temporal_ensemble {self.temporal_ensemble} needs replan_steps 1, got {self.replan_steps}"
            )
        if not 0 <= self.adaptive_ensemble <= self.chunk:
            raise ValueError(f"adaptive_ensemble {self.adaptive_ensemble} must be in [0, the policy's chunk length "
                             f"K={self.chunk}]")
        if self.adaptive_ensemble and (self.replan_steps != 1 or self.temporal_ensemble > 0):
            raise ValueError(f"adaptive_ensemble {self.adaptive_ensemble} needs replan_steps 1 and no "
                             f"temporal_ensemble, got {self.replan_steps} and {self.temporal_ensemble}")

    @property
    def depth(self) -> int:
        """How many past chunks can still matter: all K for temporal ensembling, the horizon for adaptive
        ensembling, else the ``replan_steps`` newest."""
        if self.adaptive_ensemble:
            return self.adaptive_ensemble
        return self.chunk if self.temporal_ensemble > 0 else self.replan_steps

    def initial_carry(self, num_envs: int, action_dim: int) -> dict:
        """``step`` (N,) int32, steps since the episode start; ``chunks`` (N, depth, K, D) float32, newest
        first (zeros before the episode start)."""
        return {
            "step": jnp.zeros((num_envs,), jnp.int32),
            "chunks": jnp.zeros((num_envs, self.depth, self.chunk, action_dim), jnp.float32),
        }

    def step(self, carry: dict, predict: Callable[[], jax.Array]) -> tuple[dict, jax.Array]:
        """One control step: ``predict()`` -> (N, K, D) env-space chunk is called only if some environment
        needs a new chunk; returns the new carry and the (N, D) actions, clipped to the env's [-1, 1]."""
        step, chunks = carry["step"], carry["chunks"]

        def fresh() -> jax.Array:
            return predict().astype(chunks.dtype)

        if self.replan_steps == 1:
            chunk = fresh()
        else:  # the slot a skipped step fills is never read: no environment starts a chunk then
            due = step % self.replan_steps == 0  # (N,)
            chunk = jax.lax.cond(jnp.any(due), fresh, lambda: jnp.zeros_like(chunks[:, 0]))
        chunks = push_chunk(chunks, chunk)
        now = predictions_for_now(chunks)  # (N, depth, D)
        if self.adaptive_ensemble:
            weights = adaptive_weights(now, step, self.adaptive_ensemble, self.adaptive_alpha)
            action = jnp.einsum("na,nad->nd", weights, now)
        elif self.temporal_ensemble > 0:
            action = jnp.einsum("na,nad->nd", ensemble_weights(step, self.chunk, self.temporal_ensemble), now)
        else:
            age = step % self.replan_steps  # steps since the executed chunk was predicted
            action = jnp.take_along_axis(now, age[:, None, None], axis=1)[:, 0]
        if self.binarize_gripper:
            action = binarized_gripper(action)
        return {"step": step + 1, "chunks": chunks}, jnp.clip(action, -1.0, 1.0)
