"""The training batch: the one contract between the data loader, the policies and the train step.

A batch is a flat ``dict[str, array]`` of B windows, each of T history observations ending at time t and, for
every one of those T steps, the K-step action chunk that starts there (the paper's error set
``{e^t_{b,k}}`` over b, t, k). Shapes (``H, W`` image size, ``S`` proprio size, ``D`` action size, ``L`` token
length):

==================  =======  ================  ===========================================================
key                 dtype    shape             meaning
==================  =======  ================  ===========================================================
image               uint8    (B, T, H, W, 3)   agent-view camera (absent in low-dim batches)
wrist_image         uint8    (B, T, H, W, 3)   wrist (eye-in-hand) camera (absent in low-dim batches)
state               float32  (B, T, S)         proprioception, normalised (S = 8: eef pos 3, eef axis-angle
                                               3, gripper finger positions 2)
object_state        float32  (B, T, O)         object poses, fixture positions and joint positions,
                                               normalised (``envs.Env.object_state_layout``; absent for
                                               datasets without it)
obs_mask            bool     (B, T)            False for history steps padded before the episode start
instruction_tokens  int32    (B, L)            word ids of the language instruction, 0 = padding
task_id             int32    (B,)              index of the task in its suite (for per-task metrics only;
                                               policies must not read it)
actions             float32  (B, T, K, D)      target action chunks, normalised
action_mask         bool     (B, T, K)         False for chunk steps past the episode end or padded history
==================  =======  ================  ===========================================================

Policies see everything but ``actions``, ``action_mask`` and ``task_id`` as their observation (the keys of their
observation mode, ``OBSERVATION_MODES``); the loss sees the errors ``predicted - actions`` with ``where=action_mask``.
"""

from __future__ import annotations

import numpy as np

OBSERVATION_KEYS = ("image", "wrist_image", "state", "object_state", "obs_mask", "instruction_tokens")
CAMERA_KEYS = ("image", "wrist_image")
# What a policy observes, besides proprioception, the instruction and the masks: "rgb" the two cameras (the paper's
# policies), "low_dim" the object state (robomimic's low_dim datasets), "rgb_low_dim" both.
OBSERVATION_MODES = ("rgb", "low_dim", "rgb_low_dim")


def observation_keys(mode: str) -> tuple[str, ...]:
    """The per-step observation keys (with a history axis) a policy of observation ``mode`` reads."""
    if mode not in OBSERVATION_MODES:
        raise ValueError(f"unknown observation mode {mode!r}; expected one of {OBSERVATION_MODES}")
    cameras = CAMERA_KEYS if "rgb" in mode else ()
    objects = ("object_state",) if "low_dim" in mode else ()
    return (*cameras, "state", *objects)


TARGET_KEYS = ("actions", "action_mask")
BATCH_KEYS = (*OBSERVATION_KEYS, "task_id", *TARGET_KEYS)

STATE_DIM = 8
ACTION_DIM = 7
TOKEN_LENGTH = 25


def synthetic_batch(
    seed: int,
    batch_size: int = 4,
    history: int = 2,
    chunk: int = 4,
    image_size: int = 32,
    vocab_size: int = 32,
    object_state_dim: int = 12,
) -> dict[str, np.ndarray]:
    """A random batch that follows the contract, for tests and benchmarks of models and train steps.

    The first history step of the last window is padded (masked), as at an episode start, so that code paths
    for padding are exercised.
    """
    rng = np.random.default_rng(seed)
    b, t, k = batch_size, history, chunk
    image_shape = (b, t, image_size, image_size, 3)
    obs_mask = np.ones((b, t), bool)
    obs_mask[-1, 0] = False
    action_mask = np.broadcast_to(obs_mask[:, :, None], (b, t, k)).copy()
    action_mask[-1, -1, k // 2 :] = False
    tokens = rng.integers(1, vocab_size, size=(b, TOKEN_LENGTH)).astype(np.int32)
    tokens[:, 12:] = 0
    return {
        "image": rng.integers(0, 256, size=image_shape, dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, size=image_shape, dtype=np.uint8),
        "state": rng.normal(size=(b, t, STATE_DIM)).astype(np.float32),
        "object_state": rng.normal(size=(b, t, object_state_dim)).astype(np.float32),
        "obs_mask": obs_mask,
        "instruction_tokens": tokens,
        "task_id": rng.integers(0, 10, size=(b,)).astype(np.int32),
        "actions": rng.uniform(-1, 1, size=(b, t, k, ACTION_DIM)).astype(np.float32),
        "action_mask": action_mask,
    }
