"""What the MEE term costs in a train step: ``python -m bench.mee_cost --out FILE.md``.

For each policy and preset, two copies of the real train step (``mee_jax.training.step.make_train_step``: forward,
loss, backward, AdamW update) are built on the same synthetic batch, one with MSE only and one with MSE + 1·T-MEE
past its warm-up, and timed in alternation (a block of steps of one, then of the other, repeated), so that both see
the same machine load. An MSE-only step never builds the MEE term (``Objective`` skips it for ``loss="mse"``), so
the difference is the term's whole cost: its pairwise kernel sums over the N = B·T·K error vectors, forward and
backward. The error entropy the loop logs every ``log_every`` steps is switched off in both.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
from flax import jax_utils

from bench.results_table import ResultsTable
from mee_jax.batch import synthetic_batch
from mee_jax.models import POLICY_NAMES, make_policy
from mee_jax.training.config import PRESETS
from mee_jax.training.step import StepOptions, init_state, make_train_step, optimizer_and_schedule

SPATIAL_OBJECT_STATE_DIM = 29  # the low-dim observation of the Spatial suite (envs.Env.object_state_dim)
NEVER = 10**9  # a step count the timed steps never reach: no entropy diagnostic, MEE past its warm-up


def _timed_steps(step, state, batch, key, count: int):
    """Runs ``count`` steps; returns (seconds per step, new state)."""
    start = time.perf_counter()
    for _ in range(count):
        state, metrics = step(state, batch, key)
    jax.block_until_ready(metrics["loss"])
    return (time.perf_counter() - start) / count, state


def bench(name: str, preset: str, batch_size: int, blocks: int, steps_per_block: int, observation: str,
          image_size: int | None) -> dict[str, str]:
    """One table row: N, the MSE and MSE + T-MEE step times (medians over blocks), their ratio and the MEE share."""
    overrides = {"observation": observation}
    if image_size:
        overrides["image_size"] = image_size
    if "low_dim" in observation:
        overrides["object_state_dim"] = SPATIAL_OBJECT_STATE_DIM
    policy = make_policy(name, preset, **overrides)
    c = policy.config
    batch = synthetic_batch(0, batch_size, history=c.history, chunk=c.chunk, image_size=c.image_size,
                            vocab_size=c.vocab_size, object_state_dim=SPATIAL_OBJECT_STATE_DIM)
    batch = {key: jnp.asarray(value)[None] for key, value in batch.items()}  # one device
    base = PRESETS["paper-small"].override({"policy": name, "model_preset": preset, "objective.alpha": 1.0,
                                            "objective.warmup_fraction": 0.0})
    optimizer, learning_rate = optimizer_and_schedule(base, NEVER)
    key = jax_utils.replicate(jax.random.key(1), jax.local_devices()[:1])
    runs = {}
    for loss in ("mse", "tmee"):
        config = base.override({"objective.loss": loss})
        step = make_train_step(policy, optimizer, config.objective,
                               StepOptions(NEVER, learning_rate, entropy_every=NEVER), devices=jax.local_devices()[:1])
        state = init_state(policy, optimizer, jax.random.key(0), {k: v[0, :1] for k, v in batch.items()})
        state = jax_utils.replicate(state, jax.local_devices()[:1])
        state = step(state, batch, key)[0]  # compile
        runs[loss] = {"step": step, "state": state, "times": []}
    for _ in range(blocks):
        for run in runs.values():
            seconds, run["state"] = _timed_steps(run["step"], run["state"], batch, key, steps_per_block)
            run["times"].append(seconds)
    mse, tmee = (statistics.median(runs[loss]["times"]) for loss in ("mse", "tmee"))
    return {
        "N errors": f"{batch_size * c.history * c.chunk:,}",
        "MSE step (ms)": f"{1e3 * mse:.1f}",
        "MSE + T-MEE step (ms)": f"{1e3 * tmee:.1f}",
        "ratio": f"{tmee / mse:.2f}",
        "MEE share": f"{100 * (1 - mse / tmee):.0f}%",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default=",".join(POLICY_NAMES), help="comma-separated policy names")
    parser.add_argument("--presets", default="tiny", help="comma-separated model presets (paper: the paper's size)")
    parser.add_argument("--batch-size", type=int, default=128, help="B (the paper's: 128)")
    parser.add_argument("--blocks", type=int, default=5, help="alternating blocks per objective")
    parser.add_argument("--steps", type=int, default=10, help="steps per block")
    parser.add_argument("--observation", default="rgb", help="rgb, low_dim or rgb_low_dim (the demo: low_dim)")
    parser.add_argument("--image-size", type=int, default=None, help="camera pixels (default: the preset's)")
    parser.add_argument("--out", default=None, help="also write the Markdown table to this file")
    args = parser.parse_args()

    device = jax.devices()[0]
    columns = ["policy", "preset", "observation", "B", "N errors", "MSE step (ms)", "MSE + T-MEE step (ms)", "ratio", "MEE share"]
    table = ResultsTable(
        (f"Train step with and without the MEE term, timed in alternation: median over {args.blocks} blocks of "
         f"{args.steps} steps each. Device: {device.platform} / {device.device_kind}, jax {jax.__version__}."),
        columns, text_columns=3)
    for preset in args.presets.split(","):
        for name in args.policies.split(","):
            row = {"policy": name, "preset": preset, "observation": args.observation, "B": str(args.batch_size)}
            try:
                row |= bench(name, preset, args.batch_size, args.blocks, args.steps, args.observation, args.image_size)
            except Exception as error:  # noqa: BLE001 - e.g. out of memory: report it and go on
                row |= {key: "" for key in columns[4:]} | {"N errors": f"failed: {type(error).__name__}: {error}"[:80]}
            table.add(row)
    table.write(args.out)


if __name__ == "__main__":
    main()
