"""A trained checkpoint as a policy of ``envs.rollout``: history buffering, normalisation, tokens, noise.

At every control step the policy appends the observation to a T-step history (the first frame fills the
padded steps, with ``obs_mask`` False, exactly as the data loader pads episode starts), predicts the action
chunk at the last step, maps it back from the normalised action space to the environment's, and executes its
first action (closed loop, as LIBERO's BC policies do) or, as configured, an open-loop or temporally ensembled
one (:mod:`mee_jax.evaluation.execution`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax.batch import CAMERA_KEYS, STATE_DIM, observation_keys
from mee_jax.data import noise
from mee_jax.data.stats import (
    NormalizationStats,
    normalize_object_state,
    normalize_state,
    unnormalize_actions,
)
from mee_jax.evaluation.execution import ChunkExecution
from mee_jax.models import Policy

# A run's policy and its restore live in mee_jax.training.run (the loop builds the same policy); this module
# keeps their old import path.
from mee_jax.training.run import TrainedRun, load_run, policy_for

__all__ = ["CheckpointPolicy", "TrainedRun", "load_run", "policy_for"]


@dataclasses.dataclass(frozen=True, eq=False)
class CheckpointPolicy:
    """An ``envs.rollout`` policy (``init``/``step``) running a trained policy on a batch of environments.

    The parameters travel in the rollout carry (``initial_carry``), not as compile-time constants. Which
    action of the predicted chunks is executed (closed loop, ``replan_steps`` open loop,
    ``temporal_ensemble``, a ``binarize_gripper`` sign) is decided by
    :class:`mee_jax.evaluation.execution.ChunkExecution`.
    """

    policy: Policy
    stats: NormalizationStats
    instruction_tokens: np.ndarray  # (num_tasks, L) int32, row = task id
    image_size: int
    image_noise: str | None = None
    binarize_gripper: bool = False
    replan_steps: int = 1
    temporal_ensemble: float = 0.0
    adaptive_ensemble: int = 0
    adaptive_alpha: float = 0.1

    def __post_init__(self):
        self.chunk_execution()  # validates the execution fields against the policy's chunk length

    def chunk_execution(self) -> ChunkExecution:
        """How this policy's chunks are executed (static settings; their state is ``carry["execution"]``)."""
        return ChunkExecution(
            self.policy.chunk, self.replan_steps, self.temporal_ensemble, self.binarize_gripper,
            self.adaptive_ensemble, self.adaptive_alpha
        )

    def initial_carry(self, params: Any, num_envs: int) -> dict:
        """The parameters, an empty T-step history of the observation keys the policy reads, and the chunk
        execution's state."""
        t, s, config = self.policy.history, self.image_size, self.policy.config
        shapes = {**{key: ((s, s, 3), jnp.uint8) for key in CAMERA_KEYS},
                  "state": ((STATE_DIM,), jnp.float32), "object_state": ((config.object_state_dim,), jnp.float32)}
        history = {key: jnp.zeros((num_envs, t, *shapes[key][0]), shapes[key][1])
                   for key in observation_keys(config.observation, config.cameras)}
        execution = self.chunk_execution().initial_carry(num_envs, self.stats.action_center.shape[0])
        return {"params": params, **history, "obs_mask": jnp.zeros((num_envs, t), bool),
                "execution": execution}

    def _check_resolution(self, observation: dict) -> None:
        """Camera images must have the size the policy was trained at (shapes are static: checked at trace
        time, so a jitted step pays nothing)."""
        s = self.image_size
        for key in CAMERA_KEYS:
            if key in observation and tuple(observation[key].shape[-3:-1]) != (s, s):
                height, width = observation[key].shape[-3:-1]
                raise ValueError(f"observation {key!r} is {height}x{width} px, but the policy was trained at "
                                 f"{s}x{s} (the run's image_size): render or resize the cameras to {s} px")

    def init(self, num_envs: int) -> dict:
        raise TypeError("CheckpointPolicy needs its parameters: pass initial_carry(params, n) to the rollout")

    def step(self, carry: dict, state, rng: jax.Array) -> tuple[dict, jax.Array]:
        noise_rng, act_rng = jax.random.split(rng)
        config = self.policy.config
        keys = observation_keys(config.observation, config.cameras)
        missing = [key for key in keys if key not in state.obs]
        if missing:  # shapes and keys are static: checked at trace time
            raise KeyError(f"the policy reads {list(keys)}, but the environment's observation has no {missing} "
                           f"(it has {sorted(state.obs)}): was it trained on another suite's cameras?")
        current = {key: state.obs[key] for key in keys}
        self._check_resolution(current)
        current["state"] = normalize_state(current["state"], self.stats)
        if "object_state" in current:
            current["object_state"] = normalize_object_state(current["object_state"], self.stats)
        if self.image_noise is not None:  # one draw per camera key, whichever of them the policy reads
            for key, camera_rng in zip(CAMERA_KEYS, jax.random.split(noise_rng), strict=True):
                if key in current:
                    current[key] = noise.corrupt_images_jax(self.image_noise, current[key], camera_rng)
        started = carry["obs_mask"].any(axis=1)  # (N,): False at an episode's first step
        history = {}
        for key, value in current.items():
            shifted = jnp.concatenate([carry[key][:, 1:], value[:, None]], axis=1)
            fresh = jnp.broadcast_to(value[:, None], shifted.shape)
            history[key] = jnp.where(started.reshape(-1, *([1] * (shifted.ndim - 1))), shifted, fresh)
        mask = jnp.concatenate([carry["obs_mask"][:, 1:], jnp.ones_like(carry["obs_mask"][:, :1])], axis=1)
        history["obs_mask"] = jnp.where(started[:, None], mask, jnp.arange(self.policy.history) == self.policy.history - 1)
        observation = {**history, "instruction_tokens": jnp.asarray(self.instruction_tokens)[state.info["task_id"]]}

        def predict() -> jax.Array:  # (N, K, D) in the env's action space
            return unnormalize_actions(self.policy.act(carry["params"], observation, act_rng), self.stats)

        execution, action = self.chunk_execution().step(carry["execution"], predict)
        return {"params": carry["params"], **history, "execution": execution}, action
