"""The training batch: the one contract between the data loader, the policies and the train step.

A batch is a flat ``dict[str, array]`` of B windows, each of T history observations ending at time t and, for
every one of those T steps, the K-step action chunk that starts there (the paper's error set
``{e^t_{b,k}}`` over b, t, k). Shapes (``H, W`` image size, ``S`` proprio size, ``D`` action size, ``L`` token
length):

==================  =======  ================  ===========================================================
key                 dtype    shape             meaning
==================  =======  ================  ===========================================================
image               uint8    (B, T, H, W, 3)   agent-view camera (absent in low-dim batches)
wrist_image         uint8    (B, T, H, W, 3)   wrist (eye-in-hand) camera (absent in low-dim batches and where
                                               the suite has none: Bridge's one camera is ``image``)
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
# Every camera a batch may hold, in the order policies encode them. A suite's environment has the first or both
# (`envs.suite_cameras`); its datasets and image policies have the same ones.
CAMERA_KEYS = ("image", "wrist_image")
# What a policy observes, besides proprioception, the instruction and the masks: "rgb" the cameras (the paper's
# policies), "low_dim" the object state (robomimic's low_dim datasets), "rgb_low_dim" both.
OBSERVATION_MODES = ("rgb", "low_dim", "rgb_low_dim")


def check_cameras(cameras: tuple[str, ...]) -> None:
    """Refuses a camera set that is not a non-empty tuple, a subsequence of ``CAMERA_KEYS`` (the order fixes the
    order of the policies' camera features)."""
    if not isinstance(cameras, tuple) or not cameras or tuple(key for key in CAMERA_KEYS if key in cameras) != cameras:
        raise ValueError(f"cameras must be a non-empty tuple, a subsequence of {CAMERA_KEYS}; got {cameras!r}")


def observation_keys(mode: str, cameras: tuple[str, ...]) -> tuple[str, ...]:
    """The per-step observation keys (with a history axis) a policy of observation ``mode`` reads, when it
    sees ``cameras`` (of ``CAMERA_KEYS``; unused without ``rgb``)."""
    if mode not in OBSERVATION_MODES:
        raise ValueError(f"unknown observation mode {mode!r}; expected one of {OBSERVATION_MODES}")
    cameras = tuple(cameras) if "rgb" in mode else ()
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
    cameras: tuple[str, ...] = CAMERA_KEYS,
) -> dict[str, np.ndarray]:
    """A random batch that follows the contract, for tests and benchmarks of models and train steps, with the
    images of ``cameras`` (``("image",)``: a Bridge batch).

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
    images = {key: rng.integers(0, 256, size=image_shape, dtype=np.uint8) for key in CAMERA_KEYS}
    return {
        **{key: images[key] for key in cameras},
        "state": rng.normal(size=(b, t, STATE_DIM)).astype(np.float32),
        "object_state": rng.normal(size=(b, t, object_state_dim)).astype(np.float32),
        "obs_mask": obs_mask,
        "instruction_tokens": tokens,
        "task_id": rng.integers(0, 10, size=(b,)).astype(np.int32),
        "actions": rng.uniform(-1, 1, size=(b, t, k, ACTION_DIM)).astype(np.float32),
        "action_mask": action_mask,
    }
