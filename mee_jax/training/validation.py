"""Held-out error during training: the policy's action chunks on held-out demonstration windows against the
expert's, per action dimension (in the normalised action space the loss sees).

This is the open-loop check of behaviour cloning: a training loss that falls while the held-out error does not is
memorisation; a held-out error that falls while success does not points at closed-loop effects (compounding
errors, chunk execution) instead of the fit.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax.models import Policy

ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
VALIDATION_SEED = 0x76616C


def _squared_errors(policy: Policy):
    """jitted (params, batch, rng) -> (sum of squared errors per dim (D,), kept samples (), per-step mask)."""

    @jax.jit
    def sums(params, batch, rng):
        chunk = policy.act(params, batch, rng)  # (B, K, D) at the last history step
        target, mask = batch["actions"][:, -1], batch["action_mask"][:, -1]  # (B, K, D), (B, K)
        squared = jnp.where(mask[..., None], (chunk - target) ** 2, 0.0)
        return squared.sum(axis=(0, 1)), mask.sum()

    return sums


def held_out_errors(policy: Policy, params, batches: Sequence[dict], sums=None) -> dict[str, float]:
    """{"val_mse": mean over kept chunk steps and dimensions, "val_mse_<dim>": per dimension} on ``batches``
    (from ``mee_jax.data.loader.validation_batches``). ``sums``: a cached ``_squared_errors(policy)``."""
    sums = sums or _squared_errors(policy)
    total, count = 0.0, 0
    for index, batch in enumerate(batches):
        squared, kept = sums(params, batch, jax.random.fold_in(jax.random.key(VALIDATION_SEED), index))
        total, count = total + np.asarray(squared, np.float64), count + int(kept)
    per_dim = total / max(count, 1)
    names = ACTION_NAMES if len(per_dim) == len(ACTION_NAMES) else [str(d) for d in range(len(per_dim))]
    return {"val_mse": float(per_dim.mean()), **{f"val_mse_{name}": float(v) for name, v in zip(names, per_dim)}}


class Validator:
    """Held-out errors of one policy on one fixed set of batches, compiled once."""

    def __init__(self, policy: Policy, batches: Sequence[dict]):
        self.policy, self.batches = policy, list(batches)
        self._sums = _squared_errors(policy)

    def __call__(self, params) -> dict[str, float]:
        return held_out_errors(self.policy, params, self.batches, self._sums)
