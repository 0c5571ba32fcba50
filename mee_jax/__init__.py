"""mee-jax: Minimum-Error-Entropy training for continuous-action robot policies.

The top level holds the losses and diagnostics only (they import nothing but JAX), so
``from mee_jax import tmee`` stays cheap; policies, data and training live in their subpackages
(``from mee_jax import load_policy`` imports them on first use).
"""

from mee_jax.diagnostics import coupling_ratio, information_potential, mee_force, renyi_entropy
from mee_jax.losses import (
    MEE_LOSSES,
    Objective,
    cw_tmee,
    error_samples,
    ew_tmee,
    huber,
    l1,
    mse,
    tmee,
    variance_penalty,
)

__all__ = [
    "MEE_LOSSES",
    "Objective",
    "coupling_ratio",
    "cw_tmee",
    "error_samples",
    "ew_tmee",
    "huber",
    "information_potential",
    "l1",
    "mee_force",
    "mse",
    "renyi_entropy",
    "tmee",
    "variance_penalty",
]
__version__ = "0.1.0"


def __getattr__(name: str):
    """``mee_jax.load_policy`` is imported on first use, so that the losses alone need only JAX."""
    if name == "load_policy":
        from mee_jax.evaluation.deploy import load_policy

        return load_policy
    raise AttributeError(f"module 'mee_jax' has no attribute {name!r}")
