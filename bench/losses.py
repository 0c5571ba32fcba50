"""T-MEE value+gradient: time and memory against N for the naive N×N×D form (JAX, PyTorch) and mee_jax's.

The naive form is what the authors' PyTorch code computes: build all pairwise differences (N, N, D), the kernel
matrix, then −log(mean(K) + 1e-8). Ours is ``mee_jax.tmee`` (dense for small N, blockwise custom VJP beyond).

    python bench/losses.py --out bench/results/losses.md            # CPU here, GPU on the device machine
    python bench/losses.py --sizes 512,3200 --repeats 3

Memory: for JAX, the compiled program's temporaries + arguments + outputs (XLA's memory analysis); for PyTorch
on CUDA, ``torch.cuda.max_memory_allocated``; on CPU, PyTorch's is the size of its N×N×D difference tensor.
A form whose predicted footprint exceeds the device's memory is reported as "OOM" without being run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax import tmee

DIM = 7
SIGMA = 0.5


def naive_tmee_jax(errors: jax.Array) -> jax.Array:
    differences = errors[:, None, :] - errors[None, :, :]
    kernels = jnp.exp(-jnp.sum(differences**2, axis=-1) / (2 * SIGMA**2))
    return -jnp.log(jnp.mean(kernels) + 1e-8)


def naive_tmee_torch(errors):
    differences = errors[:, None, :] - errors[None, :, :]
    kernels = (-(differences**2).sum(-1) / (2 * SIGMA**2)).exp()
    return -(kernels.mean() + 1e-8).log()


def device_memory_bytes() -> float:
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return float(stats["bytes_limit"])
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")) * 0.5


def median_time(run, repeats: int) -> float:
    run()  # compile / warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_jax(loss, errors: np.ndarray, repeats: int, memory_limit: float, predicted: float):
    if predicted > memory_limit:
        return None, predicted
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    device_errors = jax.device_put(errors)
    compiled = value_and_grad.lower(device_errors).compile()
    analysis = compiled.memory_analysis()
    footprint = analysis.temp_size_in_bytes + analysis.argument_size_in_bytes + analysis.output_size_in_bytes
    if footprint > memory_limit:
        return None, footprint

    def run():
        jax.block_until_ready(compiled(device_errors))

    return median_time(run, repeats), footprint


def bench_torch(errors: np.ndarray, repeats: int, memory_limit: float):
    try:
        import torch
    except ImportError:
        return "no torch", None
    device = "cuda" if torch.cuda.is_available() else "cpu"
    # The difference tensor, its square, the kernels and their gradients: ~3 live N×N×D float32 tensors.
    predicted = 3 * errors.shape[0] ** 2 * DIM * 4
    if predicted > memory_limit:
        return None, predicted
    tensor = torch.tensor(errors, device=device, requires_grad=True)

    def run():
        tensor.grad = None
        naive_tmee_torch(tensor).backward()
        if device == "cuda":
            torch.cuda.synchronize()

    try:
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        seconds = median_time(run, repeats)
    except torch.cuda.OutOfMemoryError:
        return None, predicted
    peak = torch.cuda.max_memory_allocated() if device == "cuda" else errors.shape[0] ** 2 * DIM * 4
    return seconds, peak


def describe_device() -> str:
    device = jax.devices()[0]
    return f"{device.platform.upper()}: {device.device_kind} (jax {jax.__version__})"


def fmt_time(seconds) -> str:
    if seconds is None:
        return "OOM"
    if isinstance(seconds, str):
        return seconds
    return f"{seconds * 1e3:.2f}"


def fmt_bytes(size) -> str:
    return "–" if size is None else f"{size / 2**20:,.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="512,3200,12800,65536,1000000")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--max-ours", type=int, default=None, help="skip ours above this N (slow on CPU)")
    parser.add_argument("--out", default=None, help="write the markdown table to this file")
    args = parser.parse_args()

    memory_limit = device_memory_bytes()
    header = (
        f"T-MEE value+gradient, D = {DIM}, float32, median of {args.repeats} — {describe_device()}\n\n"
        "| N | naive JAX ms | naive JAX MiB | naive PyTorch ms | naive PyTorch MiB "
        "| ours (auto) ms | ours MiB | ours (dense) ms | PyTorch / ours |\n"
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    rows = [header]
    print(header, flush=True)
    for n in (int(s) for s in args.sizes.split(",")):
        errors = np.random.default_rng(n).normal(size=(n, DIM)).astype(np.float32) * 0.5
        naive_predicted = 4 * n * n * DIM * 4
        naive_jax = bench_jax(naive_tmee_jax, errors, args.repeats, memory_limit, naive_predicted)
        naive_torch = bench_torch(errors, args.repeats, memory_limit)
        if args.max_ours is not None and n > args.max_ours:
            ours = ("skipped", None)
        else:
            ours = bench_jax(lambda e: tmee(e, sigma=SIGMA), errors, args.repeats, memory_limit, 0)
        ours_dense = bench_jax(
            lambda e: tmee(e, sigma=SIGMA, method="dense"), errors, args.repeats, memory_limit, 2 * n * n * 4
        )
        speedup = (
            f"{naive_torch[0] / ours[0]:.1f}×"
            if isinstance(naive_torch[0], float) and isinstance(ours[0], float)
            else "–"
        )
        row = (
            f"| {n:,} | {fmt_time(naive_jax[0])} | {fmt_bytes(naive_jax[1])} | {fmt_time(naive_torch[0])} "
            f"| {fmt_bytes(naive_torch[1])} | {fmt_time(ours[0])} | {fmt_bytes(ours[1])} "
            f"| {fmt_time(ours_dense[0])} | {speedup} |"
        )
        rows.append(row)
        print(row, flush=True)
    if args.out:
        with open(args.out, "a") as out:
            out.write("\n".join(rows) + "\n\n")


if __name__ == "__main__":
    main()
