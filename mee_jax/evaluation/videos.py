"""Videos of evaluation episodes: the environment's cameras side by side (agent view, and wrist view where the
suite has one), one GIF or MP4 per episode.

A recorded rollout keeps every frame of every episode, so it runs separately from the success-rate
evaluation (which would otherwise hold tasks × trials × steps images) and only for the episodes asked for:
trial ``trial`` of each chosen task, from the same initial states the evaluation uses. The files are written by
``envs.video.write_video``, the writer ``python -m envs.show`` uses too.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import physics as physics_engines
from envs.core import Env
from envs.video import VIDEO_FORMATS, require_writer, write_video

__all__ = ["VIDEO_FORMATS", "record_episodes", "require_writer", "write_video"]


def record_episodes(env: Env, policy: Any, params: Any, task_ids: Sequence[int], *, seed: int, trial: int = 0,
                    rng_seed: int = 0, physics: str | None = None) -> list[tuple[np.ndarray, bool]]:
    """For each task in ``task_ids``: (frames (T, H, C·W, 3) uint8 up to the episode's end, success), the
    environment's C cameras side by side.

    ``policy`` is a `mee_jax.evaluation.policy.CheckpointPolicy` (its parameters travel in the carry);
    ``physics``: the engine (`envs.physics`).
    """
    initial = [jax.tree.map(lambda x: x[trial:trial + 1],
                            physics_engines.initial_states(env, task, trial + 1, seed, physics))
               for task in task_ids]
    initial = jax.tree.map(lambda *parts: jnp.concatenate(parts), *initial)
    carry = policy.initial_carry(params, len(task_ids))
    rollout = physics_engines.rollout_function(physics)
    result = rollout(env, policy, initial, env.max_steps, jax.random.PRNGKey(rng_seed), record=True,
                     policy_carry=carry)
    frames = np.concatenate([np.asarray(result.trajectory[key]) for key in env.cameras],
                            axis=3)  # (N, max_steps, H, C·W, 3)
    lengths, successes = np.asarray(result.length), np.asarray(result.success)
    return [(frames[i, :max(int(lengths[i]), 1)], bool(successes[i])) for i in range(len(task_ids))]

