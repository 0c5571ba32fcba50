"""Forward+backward and inference time of every policy and preset: ``python -m bench.models --out FILE.md``.

For each policy and preset it times, on a synthetic batch of the preset's shapes, (1) one jitted gradient of
the masked MSE of the policy's errors (the train step's forward and backward pass, without the optimiser
update) and the working memory XLA allots to it, and (2) one jitted ``act`` (the action chunk at the last
step: the whole denoising / Euler loop for the generative heads). It reports medians over ``--steps`` runs after a compile-and-warm-up run. Runs on CPU
and GPU alike; a configuration that fails (e.g. out of memory) gets its error in the table instead of ending
the run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from bench.results_table import ResultsTable
from mee_jax.batch import OBSERVATION_KEYS, synthetic_batch
from mee_jax.models import POLICY_NAMES, PRESET_NAMES, make_policy, parameter_count, presets_of

# The paper's batch size; the VLA families' GPU presets at the demo's batch size; a CPU-friendly one for tiny.
DEFAULT_BATCH_SIZE = {"paper": 128, "small": 64, "tiny": 16}


def masked_mse(errors: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of the squared kept errors (the MSE part of the train step's loss)."""
    return jnp.sum(jnp.where(mask[..., None], jnp.square(errors), 0.0)) / (jnp.sum(mask) * errors.shape[-1])


def temporaries_mib(compiled) -> str:
    """The working memory XLA allots to a compiled program beyond its arguments and outputs (its activations and
    gradients in flight), or ``n/a`` where the backend does not report it."""
    analysis = compiled.memory_analysis()
    if analysis is None:
        return "n/a"
    return f"{analysis.temp_size_in_bytes / 2**20:.1f}"


def median_seconds(fn, steps: int) -> float:
    """Median wall time of ``fn()`` (which must return arrays) over ``steps`` runs."""
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench(name: str, preset: str, batch_size: int, steps: int) -> dict[str, str]:
    """One table row: parameter count, compile time, forward+backward and act times."""
    policy = make_policy(name, preset)
    c = policy.config
    batch = synthetic_batch(
        0, batch_size, history=c.history, chunk=c.chunk, image_size=c.image_size, vocab_size=c.vocab_size
    )
    batch = {key: jnp.asarray(value) for key, value in batch.items()}
    observation = {key: batch[key] for key in OBSERVATION_KEYS if key in batch}
    params = policy.init(jax.random.key(0), batch)  # eager: jitting it only adds compile time
    rng = jax.random.key(1)

    grad = jax.jit(jax.grad(lambda params: masked_mse(*policy.errors(params, batch, rng))))
    act = jax.jit(policy.act)
    start = time.perf_counter()
    compiled = grad.lower(params).compile()
    jax.block_until_ready(compiled(params))
    compile_seconds = time.perf_counter() - start
    jax.block_until_ready(act(params, observation, rng))
    return {
        "parameters": f"{parameter_count(params) / 1e6:.2f}M",
        "first call (s)": f"{compile_seconds:.1f}",
        "forward+backward (ms)": f"{1e3 * median_seconds(lambda: compiled(params), steps):.1f}",
        "temporaries (MiB)": temporaries_mib(compiled),
        "act (ms)": f"{1e3 * median_seconds(lambda: act(params, observation, rng), steps):.1f}",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default=",".join(POLICY_NAMES), help="comma-separated policy names")
    parser.add_argument("--presets", default=",".join(PRESET_NAMES), help="comma-separated presets")
    parser.add_argument(
        "--batch-size", type=int, default=None, help=f"B for every preset (default: {DEFAULT_BATCH_SIZE})"
    )
    parser.add_argument("--steps", type=int, default=10, help="timed runs per measurement (median reported)")
    parser.add_argument("--out", default=None, help="also write the Markdown table to this file")
    args = parser.parse_args()

    device = jax.devices()[0]
    columns = ["policy", "preset", "B", "parameters", "first call (s)", "forward+backward (ms)", "temporaries (MiB)",
               "act (ms)"]
    table = ResultsTable(
        (f"Policies: forward+backward (jitted gradient of the masked MSE of `errors`) and `act`, median of "
         f"{args.steps} runs. Device: {device.platform} / {device.device_kind} "
         f"({jax.device_count()} device(s)), "
         f"jax {jax.__version__}."),
        columns, text_columns=2)
    for preset in args.presets.split(","):
        batch_size = args.batch_size or DEFAULT_BATCH_SIZE[preset]
        for name in args.policies.split(","):
            if preset not in presets_of(name):
                continue
            row = {"policy": name, "preset": preset, "B": str(batch_size)}
            try:
                row |= bench(name, preset, batch_size, args.steps)
            except Exception as error:  # noqa: BLE001 - e.g. out of memory: report it and go on
                row |= {key: "" for key in columns[3:]} | {"parameters": f"failed: {type(error).__name__}"}
            table.add(row)
    table.write(args.out)


if __name__ == "__main__":
    main()
