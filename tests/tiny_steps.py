"""A tiny camera policy with a plain-SGD train state, for tests of the train step (tests/test_training.py,
tests/test_augment.py)."""

from typing import NamedTuple

import jax
import optax

from mee_jax.batch import synthetic_batch
from mee_jax.models import make_policy
from mee_jax.training.step import init_state


class TinySetup(NamedTuple):
    policy: object
    batch: dict
    optimizer: optax.GradientTransformation
    state: object


def tiny_sgd_setup(batch_size: int) -> TinySetup:
    """The tiny BC-Transformer on 16-px cameras, a synthetic batch of ``batch_size`` windows and its initial state
    under plain SGD (lr 0.1): the update is linear in the gradient, so float reassociation across devices or
    batch layouts stays at the rounding level (Adam's normalisation would blow up differences of near-zero
    gradients)."""
    policy = make_policy("bc_transformer", "tiny", image_size=16)
    batch = synthetic_batch(0, batch_size=batch_size, history=policy.history, chunk=policy.chunk, image_size=16)
    optimizer = optax.sgd(0.1)
    return TinySetup(policy, batch, optimizer, init_state(policy, optimizer, jax.random.key(0), batch))
