"""Cold and warm start of the entry points: ``python -m bench.startup --dataset-dir DIR --out FILE.md``.

Each entry point runs twice in fresh processes that share one new, empty cache directory (``MEE_JAX_CACHE``):
the first compiles every XLA program and writes it to the persistent compilation cache (``CACHE/xla``), the
second finds them there. Both are timed from process start to exit, so the table is what a user waits for:
``train.py`` (a short run on an existing dataset, no closing evaluation), then ``eval.py`` on the first run's
checkpoint (one trial per task). Other work on the machine slows both runs alike only if they alternate, so
the pairs run back to back and the load average is printed with the table.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]


def _timed(command: list[str], env: dict[str, str]) -> float:
    """Seconds from start to exit of ``command`` run in the repository; raises with its output if it fails."""
    start = time.perf_counter()
    result = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if result.returncode:
        raise RuntimeError(f"{' '.join(command)} failed ({result.returncode}):\n{result.stderr[-2000:]}")
    return seconds


def _compiled_programs(cache: pathlib.Path) -> int:
    folder = cache / "xla"
    return sum(1 for path in folder.rglob("*") if path.is_file()) if folder.exists() else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-dir", required=True, help="an existing dataset of the demo preset (low-dim Spatial)")
    parser.add_argument("--steps", type=int, default=50, help="training steps of each train.py run")
    parser.add_argument("--out", default=None, help="also write the Markdown table to this file")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="mee_jax_startup_") as scratch:
        scratch = pathlib.Path(scratch)
        cache = scratch / "cache"
        env = {**os.environ, "MEE_JAX_CACHE": str(cache)}
        train = [sys.executable, "train.py", "--dataset-dir", args.dataset_dir, "--steps", str(args.steps),
                 "--eval-trials", "0", "--validate-every", "0", "--checkpoint-every", str(args.steps)]
        rows = []
        for label, command in (
            ("train.py", lambda run: [*train, "--workdir", str(scratch / run)]),
            ("eval.py", lambda run: [sys.executable, "eval.py", "--checkpoint", str(scratch / "cold"),
                                     "--suites", "spatial", "--trials", "1"]),
        ):
            before = _compiled_programs(cache)
            cold = _timed(command("cold"), env)
            written = _compiled_programs(cache) - before
            warm = _timed(command("warm"), env)
            rows.append((label, cold, warm, written))
            print(f"{label}: cold {cold:.1f} s, warm {warm:.1f} s, {written} programs cached", flush=True)

    load = os.getloadavg()
    caption = (f"Cold and warm start, {os.cpu_count()} CPU cores, load average {load[0]:.1f} / {load[1]:.1f} / "
               f"{load[2]:.1f} (1 / 5 / 15 min) at the end. train.py: {args.steps} steps of the demo preset, no "
               "evaluation; eval.py: one trial per Spatial task.")
    lines = [
        caption,
        "",
        "| entry point | cold start (s) | warm start (s) | warm / cold | programs written to the cache |",
        "|---|---:|---:|---:|---:|",
        *(f"| {label} | {cold:.1f} | {warm:.1f} | {warm / cold:.2f} | {written} |"
          for label, cold, warm, written in rows),
    ]
    table = "\n".join(lines)
    print(table)
    if args.out:
        pathlib.Path(args.out).write_text(table + "\n")


if __name__ == "__main__":
    main()
