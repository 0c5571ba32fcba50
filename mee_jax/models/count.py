"""``python -m mee_jax.models.count``: a Markdown table of parameter counts per policy and preset (the presets
each policy has: the VLA families have no ``paper`` preset).

Counts come from ``jax.eval_shape`` of ``init``, so even the paper presets cost no memory or compute.
"""

from __future__ import annotations

import jax

from mee_jax.models import POLICY_NAMES, example_batch, make_policy, parameter_count, presets_of

# Sizes the paper's appendix gives for its small models (flow matching: none).
PAPER_SIZES = {"bc_rnn": 20e6, "bc_transformer": 10e6, "bc_diffusion": 100e6}


def count(name: str, preset: str) -> int:
    """Parameters of a policy and preset."""
    policy = make_policy(name, preset)
    params = jax.eval_shape(policy.init, jax.random.key(0), example_batch(policy.config))
    return parameter_count(params)


def table() -> str:
    """The Markdown table."""
    lines = ["| policy | preset | parameters | paper |", "|---|---|---:|---:|"]
    for name in POLICY_NAMES:
        for preset in presets_of(name):
            paper = f"{PAPER_SIZES[name] / 1e6:.0f}M" if preset == "paper" and name in PAPER_SIZES else ""
            lines.append(f"| {name} | {preset} | {count(name, preset):,} | {paper} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
