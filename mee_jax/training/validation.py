"""Held-out error during training: the policy's action chunks on held-out demonstration windows against the
expert's, per action dimension and per phase (in the normalised action space the loss sees). ``val_mse_free`` is
the error of windows where the expert's gripper is open (reach, release, retreat), ``val_mse_holding`` where it
is closed (grasp, lift, carry, lower). ``val_entropy`` is the quadratic Rényi entropy of the held-out error vectors
(one per chunk step, in R^D) at the fixed bandwidth :data:`ENTROPY_SIGMA`, whatever σ the run trains with, so that
the entropy curves of runs with different objectives and bandwidths can be overlaid.

This is the open-loop check of behaviour cloning: a training loss that falls while the held-out error does not is
memorisation; a held-out error that falls while success does not points at closed-loop effects (compounding
errors, chunk execution) instead of the fit.

During training the errors are computed on the loop's device mesh: one jitted program takes the replicated
parameters and each batch split over the devices (:func:`mee_jax.training.sharding.place_for_evaluation`);
JAX partitions it, and its random draws do not depend on the split.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax import diagnostics
from mee_jax.models import Policy
from mee_jax.training import sharding

ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
VALIDATION_SEED = 0x76616C
# The bandwidth of the logged held-out entropy: one value for every run (the paper's default σ).
ENTROPY_SIGMA = 0.5


def _squared_errors(policy: Policy):
    """jitted (params, batch, rng) -> (sum of squared errors per dim (D,), kept samples (), per-phase sums (2,),
    per-phase counts (2,), errors (B, K, D), kept steps (B, K))."""

    @jax.jit
    def sums(params, batch, rng):
        chunk = policy.act(params, batch, rng)  # (B, K, D) at the last history step
        target, mask = batch["actions"][:, -1], batch["action_mask"][:, -1]  # (B, K, D), (B, K)
        errors = chunk - target
        squared = jnp.where(mask[..., None], errors**2, 0.0)
        # The phase of each window: the expert's gripper command at its first chunk step (> 0: holding, i.e.
        # grasping, carrying, lowering; otherwise reaching, releasing, retreating).
        holding = (target[:, :1, -1] > 0) & mask  # (B, K)
        per_phase = jnp.stack([jnp.where(~holding[..., None], squared, 0.0).sum(),
                               jnp.where(holding[..., None], squared, 0.0).sum()])
        counts = jnp.stack([(mask & ~holding).sum(), holding.sum()])
        return squared.sum(axis=(0, 1)), mask.sum(), per_phase, counts, errors, mask

    return sums


def held_out_errors(policy: Policy, params, batches: Sequence[dict], sums=None,
                    vectors_out: list | None = None, mesh: jax.sharding.Mesh | None = None) -> dict[str, float]:
    """{"val_mse": mean over kept chunk steps and dimensions, "val_mse_<dim>": per dimension, "val_mse_free",
    "val_mse_holding", "val_entropy"} on ``batches`` (from ``mee_jax.data.loader.validation_batches``).
    ``sums``: a cached ``_squared_errors(policy)``. ``vectors_out``: a list that receives the kept error vectors,
    an (N, D) array (prediction − expert, normalised units). ``mesh``: the devices to compute on (``params``
    replicated on them, as the training loop holds them); default: where ``params`` are."""
    sums = sums or _squared_errors(policy)
    total, count, phase_total, phase_count = 0.0, 0, 0.0, 0
    errors, kept_steps = [], []
    for index, batch in enumerate(batches):
        if mesh is not None:
            batch = sharding.place_for_evaluation(batch, mesh)
        squared, kept, per_phase, counts, batch_errors, mask = sums(
            params, batch, jax.random.fold_in(jax.random.key(VALIDATION_SEED), index))
        total, count = total + np.asarray(squared, np.float64), count + int(kept)
        phase_total, phase_count = phase_total + np.asarray(per_phase, np.float64), phase_count + np.asarray(counts)
        errors.append(np.asarray(batch_errors).reshape(-1, batch_errors.shape[-1]))
        kept_steps.append(np.asarray(mask).reshape(-1))
    errors, kept_steps = np.concatenate(errors), np.concatenate(kept_steps)
    entropy = float(diagnostics.renyi_entropy(jnp.asarray(errors), sigma=ENTROPY_SIGMA, where=jnp.asarray(kept_steps)))
    if vectors_out is not None:
        vectors_out.append(errors[kept_steps])
    per_dim = total / max(count, 1)
    dims = len(per_dim)
    per_phase = phase_total / np.maximum(phase_count * dims, 1)
    names = ACTION_NAMES if dims == len(ACTION_NAMES) else [str(d) for d in range(dims)]
    return {"val_mse": float(per_dim.mean()), **{f"val_mse_{name}": float(v) for name, v in zip(names, per_dim)},
            "val_mse_free": float(per_phase[0]), "val_mse_holding": float(per_phase[1]), "val_entropy": entropy}


class Validator:
    """Held-out errors of one policy on one fixed set of host batches, compiled once, computed on ``mesh``
    (see :func:`held_out_errors`)."""

    def __init__(self, policy: Policy, batches: Sequence[dict], mesh: jax.sharding.Mesh | None = None):
        self.policy, self.batches, self.mesh = policy, list(batches), mesh
        self._sums = _squared_errors(policy)

    def __call__(self, params, vectors_out: list | None = None) -> dict[str, float]:
        return held_out_errors(self.policy, params, self.batches, self._sums, vectors_out, self.mesh)
