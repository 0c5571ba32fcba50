"""mee-jax: Minimum-Error-Entropy training for continuous-action robot policies.

The top level holds the losses and diagnostics only (they import nothing but JAX), so
``from mee_jax import tmee`` stays cheap; policies, data and training live in their subpackages.
"""

from mee_jax.diagnostics import coupling_ratio, information_potential, mee_force, renyi_entropy
from mee_jax.losses import MEE_LOSSES, Objective, cw_tmee, error_samples, ew_tmee, mse, tmee

__all__ = [
    "MEE_LOSSES",
    "Objective",
    "coupling_ratio",
    "cw_tmee",
    "error_samples",
    "ew_tmee",
    "information_potential",
    "mee_force",
    "mse",
    "renyi_entropy",
    "tmee",
]
__version__ = "0.1.0"
