"""Loader throughput: batches/s of windows at the paper-small shapes, on this machine.

    python bench/data.py [--out bench/results/data.md]

The store holds synthetic episodes (``--episodes`` x ``--steps``) in memory, as the loader holds a real suite;
the gather cost does not depend on the number of episodes. "loader" is the NumPy window gather alone;
"+ prefetch" adds the background thread and ``jax.device_put`` to the default device.
"""

from __future__ import annotations

import argparse
import itertools
import os
import pathlib
import platform
import time

import jax

from mee_jax.data.loader import BatchLoader, build_store, dataset_statistics, prefetch_to_device
from mee_jax.data.synthetic import synthetic_episode


def _rate(batches, count: int) -> float:
    next(batches)  # warm-up
    began = time.perf_counter()
    for batch in itertools.islice(batches, count):
        jax.block_until_ready(batch)
    return count / (time.perf_counter() - began)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--history", type=int, default=10)
    parser.add_argument("--chunk", type=int, default=10)
    parser.add_argument("--image-sizes", type=int, nargs="+", default=[128, 64])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batches", type=int, default=20, help="timed batches per measurement")
    parser.add_argument("--out", type=pathlib.Path, help="also write the table to this markdown file")
    args = parser.parse_args()

    header = (
        f"Loader throughput, batch {args.batch_size}, T={args.history}, K={args.chunk}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} "
        f"({jax.devices()[0].platform})\n\n"
        "| image | MB / batch | loader batches/s | + prefetch batches/s |\n|---|---|---|---|\n"
    )
    rows = []
    for size in args.image_sizes:
        episodes = [
            synthetic_episode(seed, num_steps=args.steps, image_size=size) for seed in range(args.episodes)
        ]
        stats, tokenizer = dataset_statistics(episodes)
        store = build_store(episodes, stats, tokenizer)
        del episodes
        loader = BatchLoader(store, args.batch_size, args.history, args.chunk, seed=0)
        megabytes = sum(value.nbytes for value in next(iter(loader)).values()) / 1e6
        plain = _rate(iter(loader), args.batches)
        prefetched = _rate(prefetch_to_device(iter(loader), size=2), args.batches)
        rows.append(f"| {size}x{size} | {megabytes:.0f} | {plain:.1f} | {prefetched:.1f} |\n")
        print(rows[-1], end="", flush=True)
    table = header + "".join(rows)
    print("\n" + table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)


if __name__ == "__main__":
    main()
