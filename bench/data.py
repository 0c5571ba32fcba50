"""Loader throughput: batches/s of windows at the paper-small shapes, on this machine.

    python bench/data.py [--out bench/results/data.md]

Synthetic episodes (``--episodes`` x ``--steps``) are written as an ``array_record`` dataset in a temporary
directory and read back by both stores. "loader" is the in-memory store's NumPy window gather alone (its cost
does not depend on the number of episodes); "+ prefetch" adds the background thread and ``jax.device_put`` to
the default device. "array_record" is the on-disk store (``--data-source array_record``) with a cache of
``--max-cached-episodes`` decoded episodes, smaller than the dataset, so that it measures decoding: a batch of
B windows drawn from all steps touches up to B episodes, each read and decoded whole.
"""

from __future__ import annotations

import argparse
import itertools
import os
import pathlib
import platform
import tempfile
import time

import jax

from mee_jax.data.loader import load_training_data, prefetch_to_device, save_dataset_statistics
from mee_jax.data.rlds import write_dataset
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode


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
    parser.add_argument("--disk-batches", type=int, default=5, help="timed batches of the on-disk store")
    parser.add_argument("--max-cached-episodes", type=int, default=8, help="the on-disk store's cache")
    parser.add_argument("--out", type=pathlib.Path, help="also write the table to this markdown file")
    args = parser.parse_args()

    header = (
        f"Loader throughput, batch {args.batch_size}, T={args.history}, K={args.chunk}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} "
        f"({jax.devices()[0].platform})\n\n"
        f"On-disk store: cache of {args.max_cached_episodes} of the {args.episodes} episodes.\n\n"
        "| image | MB / batch | loader batches/s | + prefetch batches/s | array_record batches/s |\n"
        "|---|---|---|---|---|\n"
    )
    rows = []
    for size in args.image_sizes:
        with tempfile.TemporaryDirectory(prefix="mee_jax_bench_data_") as root:
            episodes = [
                synthetic_episode(seed, num_steps=args.steps, image_size=size) for seed in range(args.episodes)
            ]
            dataset_dir = write_dataset(episodes, root=root, name="bench", image_size=size,
                                        object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
            save_dataset_statistics(dataset_dir, episodes)
            del episodes
            window = {"batch_size": args.batch_size, "history": args.history, "chunk": args.chunk, "seed": 0}
            loader = load_training_data(dataset_dir, **window).loader
            megabytes = sum(value.nbytes for value in next(iter(loader)).values()) / 1e6
            plain = _rate(iter(loader), args.batches)
            prefetched = _rate(prefetch_to_device(iter(loader), size=2), args.batches)
            del loader
            disk = load_training_data(dataset_dir, **window, data_source="array_record",
                                      max_cached_episodes=args.max_cached_episodes).loader
            on_disk = _rate(iter(disk), args.disk_batches)
            disk.store.close()
        rows.append(f"| {size}x{size} | {megabytes:.0f} | {plain:.1f} | {prefetched:.1f} | {on_disk:.2f} |\n")
        print(rows[-1], end="", flush=True)
    table = header + "".join(rows)
    print("\n" + table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)


if __name__ == "__main__":
    main()
