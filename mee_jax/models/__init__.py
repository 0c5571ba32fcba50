"""Flax policies for the paper's small-scale experiments and a flow-matching action head.

``make_policy(name, preset, **overrides)`` builds one; every policy follows the contract of ``policy.Policy``:
``init(rng, batch)``, ``errors(params, batch, rng) -> (errors, mask)`` for the loss, ``act(params,
observation, rng) -> (B, K, D)`` for inference. ``python -m mee_jax.models.count`` prints their parameter
counts.
"""

from __future__ import annotations

import dataclasses

from mee_jax.models import bc_diffusion, bc_rnn, bc_transformer, flow_matching
from mee_jax.models.policy import Policy, PolicyConfig, example_batch, parameter_count
from mee_jax.models.vla import dual, gr00t, oft, pi0

_MODULES = {
    "bc_rnn": bc_rnn,
    "bc_transformer": bc_transformer,
    "bc_diffusion": bc_diffusion,
    "flow_matching": flow_matching,
    "vla_gr00t": gr00t,
    "vla_pi0": pi0,
    "vla_oft": oft,
    "vla_dual": dual,
}
POLICY_NAMES = tuple(_MODULES)
# Regression heads predict the chunk directly; generative heads denoise it (and have a denoiser to size).
REGRESSION_POLICIES = ("bc_rnn", "bc_transformer")
GENERATIVE_POLICIES = ("bc_diffusion", "flow_matching")
# The VLA families (``mee_jax.models.vla``): one observation, presets "small" and "tiny" only.
VLA_POLICIES = ("vla_gr00t", "vla_pi0", "vla_oft", "vla_dual")
PRESET_NAMES = ("paper", "small", "tiny")


def make_policy(name: str, preset: str = "tiny", **overrides) -> Policy:
    """The policy ``name`` with the preset's config, fields replaced by ``overrides``.

    Args:
        name: one of ``POLICY_NAMES``. preset: ``"paper"`` (the appendix's sizes; not for the VLA families),
        ``"small"`` or ``"tiny"`` (CPU tests and demos).
        **overrides: config fields to replace, e.g. ``vocab_size=...``, ``error_kind="action"``.
    """
    if name not in _MODULES:
        raise ValueError(f"unknown policy {name!r}; expected one of {POLICY_NAMES}")
    module = _MODULES[name]
    if preset not in module.PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {tuple(module.PRESETS)}")
    return module.build(dataclasses.replace(module.PRESETS[preset], **overrides))


def presets_of(name: str) -> tuple[str, ...]:
    """The presets policy ``name`` has, in ``PRESET_NAMES`` order."""
    return tuple(preset for preset in PRESET_NAMES if preset in _MODULES[name].PRESETS)


__all__ = [
    "GENERATIVE_POLICIES",
    "POLICY_NAMES",
    "PRESET_NAMES",
    "REGRESSION_POLICIES",
    "VLA_POLICIES",
    "Policy",
    "PolicyConfig",
    "example_batch",
    "make_policy",
    "parameter_count",
    "presets_of",
]
