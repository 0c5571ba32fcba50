"""Runs every cell of a study: train (resuming an interrupted run), evaluate, record; then the report.

Each cell lives in ``OUT/runs/<regime>/<arm>/seed<N>/``, an ordinary ``train.py`` run directory, plus
``eval.json`` (the fixed initial states) and, for an image-noise regime, ``eval_<noise>.json`` (the same states
with the test-time corruption). A cell whose files exist is not run again, and a run killed mid-training continues
from its last checkpoint (bitwise, see :mod:`mee_jax.training.loop`), so a killed study started again with the
same command finishes with the same ``study.json`` as one that was never interrupted.
"""

from __future__ import annotations

import concurrent.futures
import gc
import json
import multiprocessing
import os
import pathlib
import time

from mee_jax.study.spec import RAW_PARAMS, RunSpec, StudySpec, StudySpecError

RUNS_DIR = "runs"


def _write_json(path: pathlib.Path, value) -> None:
    """Writes ``value`` to ``path`` through a temporary file, so a kill never leaves half a file."""
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(json.dumps(value, indent=2) + "\n")
    os.replace(temporary, path)


def eval_files(cell: RunSpec) -> dict[str, str]:
    """{condition: file name}: ``clean`` always, the regime's image noise applied at test time too, and
    :data:`RAW_PARAMS` for runs that keep a parameter average."""
    files = {"clean": "eval.json"}
    if cell.regime.image_noise is not None:
        files[cell.regime.image_noise] = f"eval_{cell.regime.image_noise}.json"
    if cell.config.ema_decay > 0:
        files[RAW_PARAMS] = "eval_raw_params.json"
    return files


def check_cell_config(cell: RunSpec, run_dir: pathlib.Path) -> None:
    """Refuses a run directory whose config is not the cell's (the study's flags changed since it ran)."""
    from mee_jax.training.config import TrainConfig
    from mee_jax.training.loop import CONFIG_FILE

    path = run_dir / CONFIG_FILE
    if path.exists():
        saved = TrainConfig.load(path)
        if saved != cell.config:
            changed = saved.differences(cell.config)
            raise StudySpecError(f"{run_dir} was trained with another config than this study's "
                                 f"(field: (saved, now)): {changed}; use another --out or the original flags")


def run_cell(cell: RunSpec, run_dir: pathlib.Path, *, trials: int, eval_seed: int | None) -> None:
    """Trains the cell's run unless finished (resuming it if it started), then evaluates what is missing."""
    from mee_jax.evaluation.report import evaluate_run
    from mee_jax.study.results import record_provenance
    from mee_jax.training.loop import CONFIG_FILE, train

    check_cell_config(cell, run_dir)
    if not (run_dir / "summary.json").exists():
        record_provenance(run_dir)
        train(cell.config, run_dir, resume=(run_dir / CONFIG_FILE).exists())
    for condition, name in eval_files(cell).items():
        if not (run_dir / name).exists():
            noise = None if condition in ("clean", RAW_PARAMS) else condition
            report = evaluate_run(run_dir, suites=[cell.config.suite], trials=trials, seed=eval_seed,
                                  image_noise=noise, params="raw" if condition == RAW_PARAMS else "deployed")
            _write_json(run_dir / name, {"trials": trials, "eval_seed": eval_seed, **report})


def cell_done(cell: RunSpec, run_dir: pathlib.Path) -> bool:
    return (run_dir / "summary.json").exists() and all((run_dir / n).exists() for n in eval_files(cell).values())


def _cell_in_worker(cell: RunSpec, run_dir: pathlib.Path, trials: int, eval_seed: int | None,
                    compilation_cache: str | None) -> tuple[str, float]:
    """``run_cell`` in a fresh process (``jobs > 1``): XLA's settings first, before JAX starts; returns the
    cell's key and its wall time."""
    from envs import platform

    began = time.perf_counter()
    platform.configure(compilation_cache=compilation_cache)
    run_cell(cell, run_dir, trials=trials, eval_seed=eval_seed)
    return cell.key, time.perf_counter() - began


def _release_compiled_programs() -> None:
    """Frees the programs of a finished cell (XLA keeps memory maps per cached program; thousands of them over a
    long study would reach the kernel's per-process limit)."""
    import jax

    jax.clear_caches()
    gc.collect()


def _build_datasets(cells: list[RunSpec]) -> None:
    """Builds the cached dataset of every cell in this process (the first cell of a dataset builds it, the
    others find it)."""
    from mee_jax.training.loop import dataset_dir_for

    for cell in cells:
        dataset_dir_for(cell.config)


def run_study(spec: StudySpec, out_dir: str | pathlib.Path, *, trials: int = 5, eval_seed: int | None = None,
              jobs: int = 1, compilation_cache: str | pathlib.Path | None = None,
              primary: list[tuple[str, str]] | None = None, command: str = "python -m mee_jax.study") -> dict:
    """Runs every cell of ``spec`` not yet done under ``out_dir`` (``jobs`` at a time, each in its own process
    when ``jobs > 1``), writing the report (``primary`` and ``command`` as :func:`write_report` takes them)
    after each; returns the final ``study.json`` content."""
    from mee_jax.study.report import write_report

    if trials < 1:
        raise StudySpecError(f"trials must be >= 1, got {trials}")
    if jobs < 1:
        raise StudySpecError(f"jobs must be >= 1, got {jobs}")
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cells = spec.runs()
    run_dir = {cell.key: out_dir / RUNS_DIR / cell.key for cell in cells}
    for cell in cells:  # before any training: a changed flag is refused now, not after hours
        check_cell_config(cell, run_dir[cell.key])
    _write_json(out_dir / "spec.json", {**spec.to_dict(), "trials": trials, "eval_seed": eval_seed})
    todo = [cell for cell in cells if not cell_done(cell, run_dir[cell.key])]
    print(f"study in {out_dir}: {len(cells)} runs ({len(spec.arms)} objectives × {len(spec.regimes)} regimes × "
          f"{len(spec.seeds)} seeds), {len(cells) - len(todo)} done, {len(todo)} to run", flush=True)
    timings_path = out_dir / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {}

    def finished(key: str, seconds: float, index: int) -> None:
        timings[key] = round(seconds, 1)
        _write_json(timings_path, timings)
        report = write_report(spec, out_dir, trials=trials, eval_seed=eval_seed, primary=primary, command=command)
        print(f"[{index}/{len(todo)}] {key} done in {seconds:.0f} s; {report['progress']}", flush=True)

    if jobs == 1:
        for index, cell in enumerate(todo, 1):
            began = time.perf_counter()
            print(f"[{index}/{len(todo)}] {cell.key}", flush=True)
            run_cell(cell, run_dir[cell.key], trials=trials, eval_seed=eval_seed)
            _release_compiled_programs()
            finished(cell.key, time.perf_counter() - began, index)
    elif todo:
        # Processes sharing one accelerator: none preallocates (the default takes 75% of the card at the first
        # operation, and this process computes the report's entropies too), and each is capped at a slice of
        # its memory. Both are ignored on a CPU, and must be set before this process's first JAX operation.
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / (jobs + 1):.2f}")
        _build_datasets(todo)  # here, once: processes building the same dataset side by side would collide
        context = multiprocessing.get_context("spawn")
        cache = None if compilation_cache is None else str(compilation_cache)
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context, max_tasks_per_child=1) as pool:
            futures = [pool.submit(_cell_in_worker, cell, run_dir[cell.key], trials, eval_seed, cache)
                       for cell in todo]
            for index, future in enumerate(concurrent.futures.as_completed(futures), 1):
                finished(*future.result(), index)  # a failed cell raises here, after the report of those done
    return write_report(spec, out_dir, trials=trials, eval_seed=eval_seed, primary=primary, command=command)
