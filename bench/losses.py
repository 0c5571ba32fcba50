"""T-MEE value+gradient: time and memory against N for the naive N×N×D form (JAX, PyTorch) and mee_jax's.

The naive form is what the authors' PyTorch code computes: build all pairwise differences (N, N, D), the kernel
matrix, then −log(mean(K) + 1e-8). Ours is ``mee_jax.tmee`` with each of its methods: ``auto`` (the default),
``gram`` (the streamed Gram form) and ``dense`` (autodiff through the differences, the reference). "dense Gram+lse"
is the plain form a JAX user would write: centre the errors, a dense Gram matrix, ``logsumexp``, autodiff.
``--baseline REV`` adds ``tmee`` with the kernel module (``mee_jax/_pairwise.py``) of git revision REV, so that a
change to the kernel is timed side by side with its predecessor in one run.

The peers (the ``bench`` extra): "PyTorch cdist+lse", what a careful PyTorch user writes (squared ``torch.cdist``
distances and ``logsumexp``, N×N memory), and KeOps (``pykeops``: a ``LazyTensor`` Gaussian log-sum-exp, linear
memory). A peer that is missing or fails to build or run is reported in its cell, with its error. The floor is
the time of N² pairs of one ``exp`` and three flops each (``exp_floor_run``), timed beside the JAX forms;
"floor / auto" is the fraction of that rate that ours reaches.

    python bench/losses.py --out bench/results/losses.md            # CPU here, GPU on the device machine
    python bench/losses.py --sizes 512,3200 --repeats 3
    python -m bench.losses --sizes 512,3200,12800 --repeats 3 --baseline 1449c2d

Memory: for JAX, the compiled program's temporaries + arguments + outputs (XLA's memory analysis); for PyTorch
on CUDA, ``torch.cuda.max_memory_allocated``; on CPU, PyTorch's is the predicted footprint (naive: 3 N×N×D tensors).
A form whose predicted footprint exceeds the device's memory is reported as "OOM" without being run.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import math
import os
import statistics
import subprocess
import tempfile
import time
import types

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# PyTorch's (and KeOps') OpenMP threads spin while they wait; on a CPU shared with other jobs a spinning thread
# holds the core that its partner's work needs, and a 512-error naive call took 590 ms instead of 67 ms (2 threads,
# load ~20). Passive waiting gives the peers the times they have on a busy machine; set the variable to override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax import losses, tmee

DIM = 7
SIGMA = 0.5


def naive_tmee_jax(errors: jax.Array) -> jax.Array:
    differences = errors[:, None, :] - errors[None, :, :]
    kernels = jnp.exp(-jnp.sum(differences**2, axis=-1) / (2 * SIGMA**2))
    return -jnp.log(jnp.mean(kernels) + 1e-8)


def dense_gram_tmee_jax(errors: jax.Array) -> jax.Array:
    """Centred errors, a dense Gram matrix of squared distances (clamped at 0) and ``logsumexp``; autodiff."""
    centred = errors - jnp.mean(errors, axis=0)
    sq_norms = jnp.sum(jnp.square(centred), axis=1)
    sq_dist = jnp.maximum(sq_norms[:, None] + sq_norms[None, :] - 2.0 * centred @ centred.T, 0.0)
    n = errors.shape[0]
    return 2.0 * jnp.log(n) - jax.nn.logsumexp(-sq_dist / (2 * SIGMA**2))


def kernel_module_at(revision: str) -> types.ModuleType:
    """``mee_jax/_pairwise.py`` as it was at git ``revision``, loaded as a module of its own."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    source = subprocess.run(
        ["git", "show", f"{revision}:mee_jax/_pairwise.py"], cwd=root, capture_output=True, text=True, check=True
    ).stdout
    path = os.path.join(tempfile.mkdtemp(prefix="mee_jax_bench_"), f"_pairwise_at_{revision}.py")
    with open(path, "w") as file:
        file.write(source)
    spec = importlib.util.spec_from_file_location(f"_pairwise_at_{revision}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def tmee_with_kernel(kernel: types.ModuleType):
    """T-MEE whose pairwise sum is ``kernel``'s: the unjitted body of ``tmee``, traced while the losses module
    refers to ``kernel`` (compile_jax traces it at once, inside ``lower``)."""

    def loss(errors):
        current = losses._pairwise
        losses._pairwise = kernel
        try:
            return tmee.__wrapped__(errors, sigma=SIGMA)
        finally:
            losses._pairwise = current

    return loss


def naive_tmee_torch(errors):
    differences = errors[:, None, :] - errors[None, :, :]
    kernels = (-(differences**2).sum(-1) / (2 * SIGMA**2)).exp()
    return -(kernels.mean() + 1e-8).log()


def cdist_lse_tmee_torch(errors):
    """What a careful PyTorch user writes: squared ``torch.cdist`` distances and ``logsumexp`` (N×N memory)."""
    centred = errors - errors.mean(0, keepdim=True)
    sq_dist = torch_module().cdist(centred, centred).square()
    n = errors.shape[0]
    return 2.0 * math.log(n) - (-sq_dist / (2 * SIGMA**2)).flatten().logsumexp(0)


def keops_tmee_torch(errors):
    """KeOps: a ``LazyTensor`` Gaussian log-sum-exp reduction, linear memory (the N×N kernels never stored)."""
    from pykeops.torch import LazyTensor

    x_i, x_j = LazyTensor(errors[:, None, :]), LazyTensor(errors[None, :, :])
    row_lse = (-((x_i - x_j) ** 2).sum(-1) / (2 * SIGMA**2)).logsumexp(dim=1)  # (N, 1)
    n = errors.shape[0]
    return 2.0 * math.log(n) - row_lse.flatten().logsumexp(0)


def torch_module():
    import torch

    return torch


def exp_floor_run(n: int):
    """A call of the exp-throughput floor at N: ``sum_ij exp(-(x_i - y_j)²)`` over N scalars each.

    One ``exp`` and three flops per pair, reduced without storing the pairs: the least work any exact Gaussian
    kernel sum over N² pairs does. Ours evaluates one such exponential per pair for the value and its gradient
    together (the custom VJP reuses the forward pass's row sums), so this is the floor "floor / auto" compares
    ``auto`` against. It is timed in the same interleaved rounds as the JAX forms of its row."""
    x = jax.random.normal(jax.random.key(0), (n,))
    y = jax.random.normal(jax.random.key(1), (n,))
    pair_sum = jax.jit(lambda a, b: jnp.sum(jnp.exp(-jnp.square(a[:, None] - b[None, :])))).lower(x, y).compile()
    return lambda: jax.block_until_ready(pair_sum(x, y))


def device_memory_bytes() -> float:
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return float(stats["bytes_limit"])
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")) * 0.5


def interleaved_medians(runs: dict, repeats: int) -> dict:
    """Median seconds of each warmed-up ``run`` over ``repeats`` rounds, one call of each per round, so that every
    form sees the same machine load (this CPU is shared). A form whose warm-up runs out of device memory (the
    compiler's footprint can undercount what the allocator asks for) gets None, reported as "OOM"."""
    out_of_memory = {}
    for name, run in list(runs.items()):
        try:
            run()  # warm up
        except jax.errors.JaxRuntimeError as error:
            if "RESOURCE_EXHAUSTED" not in str(error):
                raise
            out_of_memory[name] = None
            del runs[name]
    times = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - start)
    return out_of_memory | {name: statistics.median(samples) for name, samples in times.items()}


def compile_jax(loss, errors: np.ndarray, memory_limit: float, predicted: float):
    """(a call of the compiled value+gradient, or None if it would not fit; its footprint in bytes)."""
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

    return run, footprint


def torch_run(errors: np.ndarray, memory_limit: float, loss=None, predicted=None):
    """(a warmed-up call of value+gradient in PyTorch, its peak bytes), timed by the caller with the JAX forms;
    a string instead of the call when it cannot run, None when it would not fit.

    ``loss`` defaults to the authors' naive form; ``predicted`` is its footprint in bytes (default: ~3 live N×N×D
    float32 tensors, the naive form's differences, their square and the gradients). The warm-up call compiles
    KeOps' kernels, so a peer that fails to build fails here and is reported in its cell."""
    try:
        import torch
    except ImportError:
        return "no torch", None
    loss = naive_tmee_torch if loss is None else loss
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if predicted is None:
        predicted = 3 * errors.shape[0] ** 2 * errors.shape[1] * 4
    if predicted > memory_limit:
        return None, predicted
    tensor = torch.tensor(errors, device=device, requires_grad=True)

    def run():
        tensor.grad = None
        loss(tensor).backward()
        if device == "cuda":
            torch.cuda.synchronize()

    try:
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        run()
    except torch.cuda.OutOfMemoryError:
        return None, predicted
    except Exception as error:  # noqa: BLE001 - a peer that fails to build or run is reported, not hidden
        return f"failed: {type(error).__name__}: {str(error).splitlines()[0][:80] if str(error) else ''}", None
    peak = torch.cuda.max_memory_allocated() if device == "cuda" else predicted  # CPU: the predicted footprint
    return run, peak


def torch_description() -> str:
    try:
        import torch
    except ImportError:
        return "PyTorch not installed"
    where = (f"CUDA {torch.cuda.get_device_name()}" if torch.cuda.is_available()
             else f"CPU, {torch.get_num_threads()} threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    return f"PyTorch {torch.__version__} on {where}"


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
    parser.add_argument("--dim", type=int, default=DIM, help="D, the error dimension (default: 7)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--max-ours", type=int, default=None, help="skip ours above this N (slow on CPU)")
    parser.add_argument("--max-dense", type=int, default=None, help="skip ours (dense) above this N")
    parser.add_argument("--baseline", default=None, metavar="REV",
                        help="also time tmee with the kernel module of this git revision")
    parser.add_argument("--block-pairs", default="", metavar="P,...",
                        help="also time ours (auto) with blocks of about P pairs each (rows = P // N), e.g. 67108864")
    parser.add_argument("--out", default=None, help="write the markdown table to this file")
    args = parser.parse_args()

    dim = args.dim
    memory_limit = device_memory_bytes()
    baseline = kernel_module_at(args.baseline) if args.baseline else None
    baseline_columns = f" | ours at {args.baseline} ms | {args.baseline} / auto" if baseline else ""
    block_pairs = [int(p) for p in args.block_pairs.split(",") if p]
    baseline_columns += "".join(f" | ours, 2^{p.bit_length() - 1}-pair blocks ms" for p in block_pairs)
    keops_missing = importlib.util.find_spec("pykeops") is None
    header = (
        f"T-MEE value+gradient, D = {dim}, float32, median of {args.repeats} rounds (the JAX forms and the "
        f"PyTorch peers of a row interleaved) — {describe_device()}; {torch_description()}. Floor: N² pairs of one "
        "exp and three flops each, timed with the JAX forms.\n\n"
        "| N | naive JAX ms | naive JAX MiB | naive PyTorch ms | naive PyTorch MiB | PyTorch cdist+lse ms "
        "| KeOps ms | ours (auto) ms | ours MiB | ours (gram) ms | ours (dense) ms | dense Gram+lse ms "
        f"| dense Gram+lse / auto{baseline_columns} | naive PyTorch / auto | cdist+lse / auto | KeOps / auto "
        "| floor ms | floor / auto |\n"
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
        + ("---:|---:|" if baseline else "") + "---:|" * len(block_pairs) + "---:|---:|---:|---:|---:|"
    )
    rows = [header]
    print(header, flush=True)

    def ratio(numerator, denominator) -> str:
        if isinstance(numerator, float) and isinstance(denominator, float):
            return f"{numerator / denominator:.2f}×"
        return "–"

    for n in (int(s) for s in args.sizes.split(",")):
        errors = np.random.default_rng(n).normal(size=(n, dim)).astype(np.float32) * 0.5
        skip_ours = args.max_ours is not None and n > args.max_ours
        skip_dense = skip_ours or (args.max_dense is not None and n > args.max_dense)
        forms = {  # name: (loss, predicted bytes, skipped)
            "naive JAX": (naive_tmee_jax, 4 * n * n * dim * 4, False),
            "auto": (lambda e: tmee(e, sigma=SIGMA), 0, skip_ours),
            "gram": (lambda e: tmee(e, sigma=SIGMA, method="gram"), 0, skip_ours),
            "dense": (lambda e: tmee(e, sigma=SIGMA, method="dense"), 2 * n * n * 4, skip_dense),
            "dense Gram+lse": (dense_gram_tmee_jax, 3 * n * n * 4, False),
        }
        if baseline:
            forms["baseline"] = (tmee_with_kernel(baseline), 0, skip_ours)
        for pairs in block_pairs:
            rows_per_block = max(1, min(n, pairs // n))
            forms[f"blocks {pairs}"] = (
                functools.partial(lambda e, r: tmee(e, sigma=SIGMA, block_rows=r), r=rows_per_block), 0, skip_ours)
        runs, footprints, seconds = {}, {}, {}
        for name, (loss, predicted, skip) in forms.items():
            if skip:
                seconds[name], footprints[name] = "skipped", None
                continue
            run, footprints[name] = compile_jax(loss, errors, memory_limit, predicted)
            if run is None:
                seconds[name] = None
            else:
                runs[name] = run
        if not skip_ours:
            runs["floor"] = exp_floor_run(n)
        peers = {  # name: (loss, predicted bytes)
            "naive PyTorch": (naive_tmee_torch, None),
            "PyTorch cdist+lse": (cdist_lse_tmee_torch, 4 * n * n * 4),
            "KeOps": (keops_tmee_torch, 4 * n * dim * 4),
        }
        for name, (loss, predicted) in peers.items():
            if name == "KeOps" and keops_missing:
                seconds[name], footprints[name] = "not installed", None
                continue
            run, footprints[name] = torch_run(errors, memory_limit, loss, predicted)
            if callable(run):
                runs[name] = run
            else:
                seconds[name] = run
        seconds |= interleaved_medians(runs, args.repeats)
        floor = seconds.get("floor", "skipped")
        row = (
            f"| {n:,} | {fmt_time(seconds['naive JAX'])} | {fmt_bytes(footprints['naive JAX'])} "
            f"| {fmt_time(seconds['naive PyTorch'])} | {fmt_bytes(footprints['naive PyTorch'])} "
            f"| {fmt_time(seconds['PyTorch cdist+lse'])} | {fmt_time(seconds['KeOps'])} | {fmt_time(seconds['auto'])} "
            f"| {fmt_bytes(footprints['auto'])} | {fmt_time(seconds['gram'])} | {fmt_time(seconds['dense'])} "
            f"| {fmt_time(seconds['dense Gram+lse'])} | {ratio(seconds['dense Gram+lse'], seconds['auto'])} "
        )
        if baseline:
            row += f"| {fmt_time(seconds['baseline'])} | {ratio(seconds['baseline'], seconds['auto'])} "
        row += "".join(f"| {fmt_time(seconds[f'blocks {pairs}'])} " for pairs in block_pairs)
        row += "".join(f"| {ratio(seconds[peer], seconds['auto'])} " for peer in peers)
        row += f"| {fmt_time(floor)} | {ratio(floor, seconds['auto'])} |"
        rows.append(row)
        print(row, flush=True)
    if args.out:
        with open(args.out, "a") as out:
            out.write("\n".join(rows) + "\n\n")


if __name__ == "__main__":
    main()
