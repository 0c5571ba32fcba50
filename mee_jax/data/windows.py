"""The episode-time indices of training windows: which observations and action chunks a window ending at step t
holds, with its padding masks. Shared by the in-memory store (``loader``) and the on-disk one (``disk_store``),
so that both give the same windows."""

from __future__ import annotations

import numpy as np


def window_times(time: np.ndarray, length: np.ndarray, history: int, chunk: int) -> tuple[np.ndarray, ...]:
    """Episode-time indices of the windows ending at episode time ``time`` (B,) of episodes of ``length`` (B,):
    ``(obs_time (B, T), obs_mask (B, T), action_time (B, T, K), action_mask (B, T, K))``, padding clamped to the
    first observation and the last action (``mee_jax.batch``'s contract)."""
    length = length[:, None, None]  # (B, 1, 1)
    history_time = time[:, None] + np.arange(1 - history, 1)  # (B, T), episode time, < 0 is padding
    obs_mask = history_time >= 0
    obs_time = np.maximum(history_time, 0)
    chunk_time = obs_time[:, :, None] + np.arange(chunk)  # (B, T, K)
    action_mask = obs_mask[:, :, None] & (chunk_time < length)
    return obs_time, obs_mask, np.minimum(chunk_time, length - 1), action_mask
