"""Loader throughput: batches/s of windows at the paper-small shapes, in memory and from disk, side by side.

    python bench/data.py [--out bench/results/data.md]

Synthetic episodes are written as an ``array_record`` dataset in a temporary directory and read back by both
stores: ``--episodes`` x ``--steps`` at each of ``--image-sizes``, and a low-dim dataset (no cameras) of
``--low-dim-episodes`` episodes, the demo's count (1,000: 100 demos of 10 tasks). "memory" is the in-memory
store's NumPy window gather alone; "+ prefetch" adds the background thread and ``jax.device_put`` to the
default device. "array_record" is the on-disk store (``--data-source array_record``), gathering from the
dataset's step copy (``mee_jax.data.step_index``); its first opening builds that copy from the records
("build s"), a later one reads its index ("reopen s"); "records MB" and "step copy MB" are their sizes on disk
(synthetic frames are noise, which zlib cannot compress: real frames make the records smaller, not the copy). The two stores are timed in alternating rounds of
``--batches`` batches (the median round of ``--rounds`` each), so that the ratio compares them under the same
load of a shared machine.
"""

from __future__ import annotations

import argparse
import itertools
import os
import pathlib
import platform
import statistics
import subprocess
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


def _seconds(function) -> tuple[float, object]:
    began = time.perf_counter()
    value = function()
    return time.perf_counter() - began, value


def _row(label: str, image_size: int, episodes: int, args: argparse.Namespace) -> str:
    window = {"batch_size": args.batch_size, "history": args.history, "chunk": args.chunk, "seed": 0}
    with tempfile.TemporaryDirectory(prefix="mee_jax_bench_data_") as root:
        written = [synthetic_episode(seed, num_steps=args.steps, image_size=image_size, task_id=seed % 10)
                   for seed in range(episodes)]
        dataset_dir = write_dataset(written, root=root, name="bench", image_size=image_size,
                                    object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
        save_dataset_statistics(dataset_dir, written)
        del written
        memory = load_training_data(dataset_dir, **window).loader
        megabytes = sum(value.nbytes for value in next(iter(memory)).values()) / 1e6
        build, _ = _seconds(lambda: load_training_data(dataset_dir, **window, data_source="array_record"))
        reopen, opened = _seconds(lambda: load_training_data(dataset_dir, **window, data_source="array_record"))
        disk = opened.loader
        rounds = {"memory": [], "prefetch": [], "disk": []}
        for _ in range(args.rounds):
            rounds["memory"].append(_rate(iter(memory), args.batches))
            rounds["disk"].append(_rate(iter(disk), args.batches))
            rounds["prefetch"].append(_rate(prefetch_to_device(iter(memory), size=2), args.batches))
        disk.store.close()
        records = sum(path.stat().st_size for path in dataset_dir.glob("*.array_record-*")) / 1e6
        copy = sum(path.stat().st_size for path in (dataset_dir / "step_index").rglob("*") if path.is_file()) / 1e6
    rate = {key: statistics.median(values) for key, values in rounds.items()}
    return (f"| {label} | {episodes:,} | {megabytes:.1f} | {rate['memory']:.1f} | {rate['prefetch']:.1f} | "
            f"{rate['disk']:.1f} | {rate['memory'] / rate['disk']:.2f}x | {build:.1f} | {reopen:.2f} | {records:,.1f} | "
            f"{copy:,.1f} |\n")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--history", type=int, default=10)
    parser.add_argument("--chunk", type=int, default=10)
    parser.add_argument("--image-sizes", type=int, nargs="*", default=[128, 64])
    parser.add_argument("--episodes", type=int, default=20, help="episodes of each image dataset")
    parser.add_argument("--low-dim-episodes", type=int, default=1000, help="episodes of the low-dim dataset "
                        "(0: no low-dim row)")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batches", type=int, default=20, help="timed batches per round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per store")
    parser.add_argument("--out", type=pathlib.Path, help="also write the table to this markdown file")
    args = parser.parse_args()

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], check=False, capture_output=True, text=True,
                            cwd=pathlib.Path(__file__).parent).stdout.strip() or "?"
    header = (
        f"Loader throughput, batch {args.batch_size}, T={args.history}, K={args.chunk}, {args.steps} steps an "
        f"episode; {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} "
        f"({jax.devices()[0].platform}), commit {commit}; median of {args.rounds} alternating rounds of "
        f"{args.batches} batches\n\n"
        "| dataset | episodes | MB / batch | memory batches/s | + prefetch batches/s | array_record batches/s "
        "| memory / array_record | build s | reopen s | records MB | step copy MB |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    rows = []
    datasets = [(f"{size}x{size} px", size, args.episodes) for size in args.image_sizes]
    if args.low_dim_episodes:
        datasets.append(("low-dim", 0, args.low_dim_episodes))
    for label, size, episodes in datasets:
        rows.append(_row(label, size, episodes, args))
        print(rows[-1], end="", flush=True)
    table = header + "".join(rows)
    print("\n" + table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)


if __name__ == "__main__":
    main()
