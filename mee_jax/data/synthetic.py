"""Random episodes in the dataset format, for tests and benchmarks of the writer, the loader and the
regimes."""

from __future__ import annotations

import numpy as np

from mee_jax.batch import ACTION_DIM, STATE_DIM
from mee_jax.data.rlds import Episode

SYNTHETIC_OBJECT_STATE_DIM = 12


def synthetic_episode(
    seed: int, *, num_steps: int = 20, image_size: int = 16, task_id: int = 0, suite: str = "synthetic",
    split: str = "train",
) -> Episode:
    """A random episode with complete metadata; actions in [-1, 1) with a +-1 gripper command, an object state of
    ``SYNTHETIC_OBJECT_STATE_DIM``, and no cameras when ``image_size`` is 0."""
    rng = np.random.default_rng(seed)
    image_shape = (num_steps, image_size, image_size, 3)
    action = rng.uniform(-1, 1, (num_steps, ACTION_DIM)).astype(np.float32)
    action[:, -1] = np.where(rng.random(num_steps) < 0.5, -1.0, 1.0)
    reward = np.zeros(num_steps, np.float32)
    reward[-1] = 1.0
    instruction = f"put the block {task_id} on the plate"
    camera = lambda: rng.integers(0, 256, image_shape, dtype=np.uint8) if image_size else None
    return Episode(
        image=camera(),
        wrist_image=camera(),
        state=rng.normal(size=(num_steps, STATE_DIM)).astype(np.float32),
        object_state=rng.normal(size=(num_steps, SYNTHETIC_OBJECT_STATE_DIM)).astype(np.float32),
        action=action,
        reward=reward,
        instruction=instruction,
        task_id=task_id,
        metadata={
            "episode_id": f"task{task_id:02d}_seed{seed:05d}",
            "suite": suite,
            "task_id": task_id,
            "instruction": instruction,
            "seed": seed,
            "num_initial_states": 1,
            "initial_state_index": 0,
            "initial_qpos": rng.normal(size=9),
            "initial_qvel": np.zeros(8),
            "image_size": image_size,
            "split": split,
            "rollout_seed": seed,
            "expert_noise_scale": 0.0,
            "expert_timing_jitter": 0,
            "kept_step_indices": np.arange(num_steps, dtype=np.int32),
            "physics": "synthetic",
        },
    )
