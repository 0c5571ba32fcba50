"""Runs every cell of a study: train (resuming an interrupted run), evaluate, record; then the report.

Each cell lives in ``OUT/runs/<regime>/<arm>/seed<N>/``, an ordinary ``train.py`` run directory, plus
``eval.json`` (the fixed initial states) and, for an image-noise regime, ``eval_<noise>.json`` (the same states
with the test-time corruption). A cell whose files exist is not run again, and a run killed mid-training continues
from its last checkpoint (bitwise, see :mod:`mee_jax.training.loop`), so a killed study started again with the
same command finishes with the same ``study.json`` as one that was never interrupted.

Every cell runs in a process of its own under a watchdog (`mee_jax.watchdog`): a cell that fails or stalls
leaves ``failed.json`` (the message) in its directory, is listed as failed in the report, and the study goes on
with the others; running it again retries the failed cells.
"""

from __future__ import annotations

import json
import multiprocessing
import multiprocessing.connection
import os
import pathlib
import time

from mee_jax import watchdog
from mee_jax.study.files import FAILED_FILE, RUNS_DIR, read_failure, write_json
from mee_jax.study.spec import RAW_PARAMS, RunSpec, StudySpec, StudySpecError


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
    from mee_jax.training.loop import CONFIG_FILE, train

    check_cell_config(cell, run_dir)
    if not (run_dir / "summary.json").exists():
        train(cell.config, run_dir, resume=(run_dir / CONFIG_FILE).exists())
    for condition, name in eval_files(cell).items():
        if not (run_dir / name).exists():
            noise = None if condition in ("clean", RAW_PARAMS) else condition
            report = evaluate_run(run_dir, suites=[cell.config.suite], trials=trials, seed=eval_seed,
                                  image_noise=noise, params="raw" if condition == RAW_PARAMS else "deployed",
                                  physics=cell.config.physics)
            write_json(run_dir / name, {"trials": trials, "eval_seed": eval_seed, **report})


def cell_done(cell: RunSpec, run_dir: pathlib.Path) -> bool:
    return (run_dir / "summary.json").exists() and all((run_dir / n).exists() for n in eval_files(cell).values())


def _record_failure(run_dir: pathlib.Path, message: str, exit_code: int | None = None) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / FAILED_FILE, {"message": message, "exit_code": exit_code})


def _cell_process(cell: RunSpec, run_dir: pathlib.Path, trials: int, eval_seed: int | None,
                  compilation_cache: str | None, stall_timeout: float) -> None:
    """``run_cell`` in this (fresh) process under a watchdog: XLA's settings first, before JAX starts. A failure
    or a stall is written to the cell's ``failed.json`` before the process ends."""
    from envs import platform

    platform.configure(compilation_cache=compilation_cache)
    try:
        with watchdog.watch("study cell", cell.key, timeout=stall_timeout,
                            on_stall=lambda message: _record_failure(run_dir, message, watchdog.STALLED_EXIT_CODE)):
            run_cell(cell, run_dir, trials=trials, eval_seed=eval_seed)
    except BaseException as error:
        _record_failure(run_dir, f"{type(error).__name__}: {error}", 1)
        raise


def _run_in_processes(todo: list[RunSpec], run_dir: dict[str, pathlib.Path], jobs: int, finished, *,
                      trials: int, eval_seed: int | None, compilation_cache: str | None, stall_timeout: float):
    """Runs ``todo`` in fresh processes, ``jobs`` at a time; ``finished(cell, seconds, failure)`` after each."""
    context = multiprocessing.get_context("spawn")
    waiting, running = list(todo), {}
    while waiting or running:
        while waiting and len(running) < jobs:
            cell = waiting.pop(0)
            (run_dir[cell.key] / FAILED_FILE).unlink(missing_ok=True)  # this attempt decides anew
            process = context.Process(target=_cell_process, name=cell.key, args=(
                cell, run_dir[cell.key], trials, eval_seed, compilation_cache, stall_timeout))
            process.start()
            running[process.sentinel] = (cell, process, time.perf_counter())
        for sentinel in multiprocessing.connection.wait(list(running)):
            cell, process, began = running.pop(sentinel)
            process.join()
            failure = None
            if process.exitcode != 0:
                failure = read_failure(run_dir[cell.key])
                if failure is None:  # ended before it could say why (killed, out of memory)
                    failure = {"message": f"its process ended with exit code {process.exitcode}",
                               "exit_code": process.exitcode}
                    _record_failure(run_dir[cell.key], failure["message"], process.exitcode)
            finished(cell, time.perf_counter() - began, failure)


def run_study(spec: StudySpec, out_dir: str | pathlib.Path, *, trials: int = 5, eval_seed: int | None = None,
              jobs: int = 1, compilation_cache: str | pathlib.Path | None = None,
              stall_timeout: float = watchdog.DEFAULT_TIMEOUT_S) -> dict:
    """Runs every cell of ``spec`` not yet done under ``out_dir`` (``jobs`` at a time, each in its own process),
    writing the report after each; returns the final ``study.json`` content (failed cells under ``failed``)."""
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
    write_json(out_dir / "spec.json", {**spec.to_dict(), "trials": trials, "eval_seed": eval_seed})
    todo = [cell for cell in cells if not cell_done(cell, run_dir[cell.key])]
    print(f"study in {out_dir}: {len(cells)} runs ({len(spec.arms)} objectives × {len(spec.regimes)} regimes × "
          f"{len(spec.seeds)} seeds), {len(cells) - len(todo)} done, {len(todo)} to run", flush=True)
    timings_path = out_dir / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {}
    count = iter(range(1, len(todo) + 1))

    def finished(cell: RunSpec, seconds: float, failure: dict | None) -> None:
        index = next(count)
        if failure is None:
            timings[cell.key] = round(seconds, 1)
            write_json(timings_path, timings)
        report = write_report(spec, out_dir, trials=trials, eval_seed=eval_seed)
        outcome = "done" if failure is None else f"FAILED ({failure['message']})"
        print(f"[{index}/{len(todo)}] {cell.key} {outcome} in {seconds:.0f} s; {report['progress']}", flush=True)

    # Processes sharing one accelerator: none preallocates (the default takes 75% of the card at the first
    # operation, and this process computes the report's entropies too), and each is capped at a slice of its
    # memory. Both are ignored on a CPU, and must be set before this process's first JAX operation.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / (jobs + 1):.2f}")
    _run_in_processes(todo, run_dir, jobs, finished, trials=trials, eval_seed=eval_seed,
                      compilation_cache=None if compilation_cache is None else str(compilation_cache),
                      stall_timeout=stall_timeout)
    return write_report(spec, out_dir, trials=trials, eval_seed=eval_seed)
