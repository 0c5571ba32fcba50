"""A run's policy: built from its config (what the loop trains), or restored from its checkpoint (what
evaluation runs). Both live here, below ``mee_jax.evaluation``, so that the loop never imports evaluation.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

import jax
import numpy as np

from envs import suite_cameras
from mee_jax.data.stats import NormalizationStats
from mee_jax.data.tokenizer import InstructionTokenizer
from mee_jax.models import Policy, example_batch, make_policy
from mee_jax.training import checkpoint
from mee_jax.training.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """Everything a checkpoint holds that evaluation needs."""

    config: TrainConfig
    policy: Policy
    params: Any
    stats: NormalizationStats
    tokenizer: InstructionTokenizer
    step: int


def policy_for(config: TrainConfig, tokenizer: InstructionTokenizer, stats: NormalizationStats) -> Policy:
    """The policy a run of ``config`` trains (its vocabulary comes from the dataset's tokenizer, the size of its
    object state from the dataset's statistics, its cameras from the suite's environment: both for the
    LIBERO-style suites, Bridge's one camera for Bridge)."""
    object_state_dim = 0
    if "low_dim" in config.observation:
        if stats.object_state_mean is None:
            raise ValueError(f"observation {config.observation!r} needs a dataset with an object state; this one "
                             "has none (rebuild it with this version, or train with --observation rgb)")
        object_state_dim = len(stats.object_state_mean)
    return make_policy(config.policy, config.model_preset, vocab_size=tokenizer.vocab_size,
                       image_size=config.image_size, observation=config.observation,
                       object_state_dim=object_state_dim, cameras=suite_cameras(config.suite),
                       **config.model_overrides())


# Which parameters of a checkpoint load_run returns: what the run deployed (its average when trained with
# --ema-decay, else the last step's), the last step's, or the average.
PARAMETER_CHOICES = ("deployed", "raw", "ema")


def load_run(run_dir: str | pathlib.Path, step: int | None = None, params: str = "deployed") -> TrainedRun:
    """The policy and parameters of a run directory's checkpoint (the latest by default); the optimizer state
    is not read. ``params`` is one of :data:`PARAMETER_CHOICES`. A checkpoint whose parameter tree or shapes
    differ from the policy its config rebuilds (a tokenizer or preset changed after training) is a
    ``ValueError`` naming the run, the parameter and both shapes."""
    if params not in PARAMETER_CHOICES:
        raise ValueError(f"params must be one of {', '.join(PARAMETER_CHOICES)}; got {params!r}")
    step, meta = checkpoint.restore_meta(run_dir, step)
    config = TrainConfig.from_dict(meta["config"], source=f"{run_dir} checkpoint {step}")
    key = "ema_params" if params == "ema" or (params == "deployed" and config.ema_decay > 0) else "params"
    tokenizer = InstructionTokenizer.from_dict(meta["tokenizer"])
    stats = NormalizationStats.from_dict(meta["stats"])
    policy = policy_for(config, tokenizer, stats)
    like_params = jax.eval_shape(lambda batch: policy.init(jax.random.key(0), batch), example_batch(policy.config))
    restored = checkpoint.restore_params(run_dir, like_params, step, key=key)
    _check_finite_parameters(restored, f"{run_dir} checkpoint {step}")
    return TrainedRun(config, policy, restored, stats, tokenizer, step)


def _check_finite_parameters(params, source: str) -> None:
    """Refuses parameters holding NaN or infinity (a diverged run): the environment would execute their NaN
    actions as no-ops and report 0% without a word."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        if not np.all(np.isfinite(leaf)):
            raise ValueError(f"{source}: parameter {jax.tree_util.keystr(path)} holds non-finite values "
                             "(the run diverged; evaluate an earlier checkpoint with --step)")
