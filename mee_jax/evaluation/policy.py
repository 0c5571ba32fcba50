"""A trained checkpoint as a policy of ``envs.rollout``: history buffering, normalisation, tokens, noise.

At every control step the policy appends the observation to a T-step history (the first frame fills the
padded steps, with ``obs_mask`` False, exactly as the data loader pads episode starts), predicts the action
chunk at the last step, and executes its first action (closed loop, as LIBERO's BC policies do), mapped back
from the normalised action space to the environment's.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax.data import noise
from mee_jax.data.stats import NormalizationStats, normalize_state, unnormalize_actions
from mee_jax.data.tokenizer import InstructionTokenizer
from mee_jax.models import Policy, example_batch, make_policy
from mee_jax.training import checkpoint
from mee_jax.training.config import TrainConfig
from mee_jax.training.step import init_state, optimizer_for


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """Everything a checkpoint holds that evaluation needs."""

    config: TrainConfig
    policy: Policy
    params: Any
    stats: NormalizationStats
    tokenizer: InstructionTokenizer
    step: int


def policy_for(config: TrainConfig, tokenizer: InstructionTokenizer) -> Policy:
    """The policy a run of ``config`` trains (its vocabulary comes from the dataset's tokenizer)."""
    return make_policy(
        config.policy, config.model_preset, vocab_size=tokenizer.vocab_size, image_size=config.image_size
    )


def load_run(run_dir: str | pathlib.Path, step: int | None = None) -> TrainedRun:
    """The policy and parameters of a run directory's checkpoint (the latest by default)."""
    step, meta = checkpoint.restore_meta(run_dir, step)
    config = TrainConfig.from_dict(meta["config"], source=f"{run_dir} checkpoint {step}")
    tokenizer = InstructionTokenizer.from_dict(meta["tokenizer"])
    policy = policy_for(config, tokenizer)
    abstract_state = jax.eval_shape(
        lambda batch: init_state(policy, optimizer_for(config), jax.random.key(0), batch),
        example_batch(policy.config),
    )
    state, _ = checkpoint.restore(checkpoint.manager(run_dir), abstract_state, step)
    stats = NormalizationStats.from_dict(meta["stats"])
    return TrainedRun(config, policy, state.params, stats, tokenizer, step)


@dataclasses.dataclass(frozen=True, eq=False)
class CheckpointPolicy:
    """An ``envs.rollout`` policy (``init``/``step``) running a trained policy on a batch of environments.

    The parameters travel in the rollout carry (``initial_carry``), not as compile-time constants.
    """

    policy: Policy
    stats: NormalizationStats
    instruction_tokens: np.ndarray  # (num_tasks, L) int32, row = task id
    image_size: int
    image_noise: str | None = None

    def initial_carry(self, params: Any, num_envs: int) -> dict:
        t, s = self.policy.history, self.image_size
        return {
            "params": params,
            "image": jnp.zeros((num_envs, t, s, s, 3), jnp.uint8),
            "wrist_image": jnp.zeros((num_envs, t, s, s, 3), jnp.uint8),
            "state": jnp.zeros((num_envs, t, 8), jnp.float32),
            "obs_mask": jnp.zeros((num_envs, t), bool),
        }

    def init(self, num_envs: int) -> dict:
        raise TypeError("CheckpointPolicy needs its parameters: pass initial_carry(params, n) to the rollout")

    def step(self, carry: dict, state, rng: jax.Array) -> tuple[dict, jax.Array]:
        noise_rng, act_rng = jax.random.split(rng)
        current = {
            "image": state.obs["image"],
            "wrist_image": state.obs["wrist_image"],
            "state": normalize_state(state.obs["state"], self.stats),
        }
        if self.image_noise is not None:
            image_rng, wrist_rng = jax.random.split(noise_rng)
            current["image"] = noise.corrupt_images_jax(self.image_noise, current["image"], image_rng)
            current["wrist_image"] = noise.corrupt_images_jax(self.image_noise, current["wrist_image"], wrist_rng)
        started = carry["obs_mask"].any(axis=1)  # (N,): False at an episode's first step
        history = {}
        for key, value in current.items():
            shifted = jnp.concatenate([carry[key][:, 1:], value[:, None]], axis=1)
            fresh = jnp.broadcast_to(value[:, None], shifted.shape)
            history[key] = jnp.where(started.reshape(-1, *([1] * (shifted.ndim - 1))), shifted, fresh)
        mask = jnp.concatenate([carry["obs_mask"][:, 1:], jnp.ones_like(carry["obs_mask"][:, :1])], axis=1)
        history["obs_mask"] = jnp.where(started[:, None], mask, jnp.arange(self.policy.history) == self.policy.history - 1)
        observation = {**history, "instruction_tokens": jnp.asarray(self.instruction_tokens)[state.info["task_id"]]}
        chunk = self.policy.act(carry["params"], observation, act_rng)  # (N, K, D), normalised
        action = jnp.clip(unnormalize_actions(chunk[:, 0], self.stats), -1.0, 1.0)
        return {"params": carry["params"], **history}, action
