"""Runs every cell of a study: train (resuming an interrupted run), evaluate, record; then the report.

Cells that can share a program (same preset, policy, dataset and loss kind, MSE joining any kind; see
:func:`pack_cells`) are trained as one population and evaluated as one (:mod:`mee_jax.training.population`,
:mod:`mee_jax.evaluation.population`), up to ``population_size`` cells at a time; the others run alone. Either
way each cell lives in ``OUT/runs/<regime>/<arm>/seed<N>/``, an ordinary ``train.py`` run directory, plus
``eval.json`` (the fixed initial states) and, for an image-noise regime, ``eval_<noise>.json`` (the same states
with the test-time corruption). A cell whose files exist is not run again, and a run killed mid-training continues
from its last checkpoint (bitwise, see :mod:`mee_jax.training.loop`), so a killed study started again with the
same command finishes with the same ``study.json`` as one that was never interrupted.

Every group (one cell, or a population) runs in a process of its own under a watchdog (`mee_jax.watchdog`): a
group that fails or stalls leaves ``failed.json`` (the message) in each of its cells' directories, its cells are
listed as failed in the report, and the study goes on with the others; running it again retries them.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing
import multiprocessing.connection
import os
import pathlib
import signal
import sys
import time

from mee_jax import watchdog
from mee_jax.study.files import FAILED_FILE, RUNS_DIR, read_failure, write_json
from mee_jax.study.spec import RAW_PARAMS, RunSpec, StudySpec, StudySpecError

_PR_SET_PDEATHSIG = 1  # prctl(2)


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
                                  image_noise=noise, params="raw" if condition == RAW_PARAMS else "deployed",
                                  physics=cell.config.physics)
            write_json(run_dir / name, {"trials": trials, "eval_seed": eval_seed, **report})


def pack_cells(cells: list[RunSpec], population_size: int) -> list[list[RunSpec]]:
    """The cells in groups of at most ``population_size`` that one population program can train, in order of
    first appearance: cells whose configs differ only in what a member may vary
    (:func:`mee_jax.training.population.population_objective`) and that train for a fixed number of steps (an
    epoch-based run's length depends on its regime's dataset). A cell of an imbalanced regime joins only cells
    of the same data draw (:func:`_imbalance_draw`): a population samples every member's batches with one set of
    majority tasks. Every other cell is a group of its own."""
    from mee_jax.training.population import population_objective

    groups: list[list[RunSpec]] = []
    for cell in cells:
        home = None
        if population_size > 1 and cell.config.steps is not None:
            for group in groups:
                if (len(group) < population_size and group[0].config.steps is not None
                        and _imbalance_draw(group[0].config) == _imbalance_draw(cell.config)):
                    try:
                        population_objective([group[0].config, *(member.config for member in group[1:]),
                                              cell.config])
                    except ValueError:
                        continue
                    home = group
                    break
        if home is None:
            groups.append([cell])
        else:
            home.append(cell)
    return groups


def _imbalance_draw(config) -> object:
    """The data config of an imbalanced regime (its majority tasks follow from it, and differ between data seeds
    when they are drawn at random), or None for a balanced regime."""
    return config.data if config.data.imbalance_minority_demos is not None else None


def run_population_cells(cells: list[RunSpec], run_dirs: list[pathlib.Path], *, trials: int,
                         eval_seed: int | None) -> None:
    """:func:`run_cell` for cells packed into one population: trains those not finished together (resuming
    the population if it started), then evaluates, per condition, every cell missing it in one rollout."""
    from mee_jax.evaluation.population import evaluate_population
    from mee_jax.study.results import record_provenance
    from mee_jax.training.loop import CONFIG_FILE
    from mee_jax.training.population import train_population

    for cell, run_dir in zip(cells, run_dirs):
        check_cell_config(cell, run_dir)
    training = [(cell, run_dir) for cell, run_dir in zip(cells, run_dirs) if not (run_dir / "summary.json").exists()]
    for _, run_dir in training:
        record_provenance(run_dir)
    if training:
        # A population writes every member's config before its first step: all or none of them have one.
        resume = all((run_dir / CONFIG_FILE).exists() for _, run_dir in training)
        train_population([cell.config for cell, _ in training], [run_dir for _, run_dir in training], resume=resume)
    # Per condition, every cell that has it is rolled out, so that a resumed study evaluates in the batch layout
    # an uninterrupted one used (contact dynamics make episodes depend on it); only missing files are written.
    conditions: dict[str, list[tuple[pathlib.Path, str]]] = {}
    for cell, run_dir in zip(cells, run_dirs):
        for condition, name in eval_files(cell).items():
            conditions.setdefault(condition, []).append((run_dir, name))
    for condition, members in conditions.items():
        if all((run_dir / name).exists() for run_dir, name in members):
            continue
        noise = None if condition in ("clean", RAW_PARAMS) else condition
        reports = evaluate_population([run_dir for run_dir, _ in members], suites=[cells[0].config.suite],
                                      trials=trials, seed=eval_seed, image_noise=noise,
                                      params="raw" if condition == RAW_PARAMS else "deployed")
        for (run_dir, name), report in zip(members, reports):
            if not (run_dir / name).exists():
                write_json(run_dir / name, {"trials": trials, "eval_seed": eval_seed, **report})


def _run_group(cells: list[RunSpec], run_dirs: list[pathlib.Path], *, trials: int, eval_seed: int | None) -> None:
    if len(cells) == 1:
        run_cell(cells[0], run_dirs[0], trials=trials, eval_seed=eval_seed)
    else:
        run_population_cells(cells, run_dirs, trials=trials, eval_seed=eval_seed)


def cell_done(cell: RunSpec, run_dir: pathlib.Path) -> bool:
    return (run_dir / "summary.json").exists() and all((run_dir / n).exists() for n in eval_files(cell).values())


def _group_name(cells: list[RunSpec]) -> str:
    return cells[0].key if len(cells) == 1 else f"{cells[0].key} + {len(cells) - 1} more (population)"


def _record_failure(run_dirs: list[pathlib.Path], message: str, exit_code: int | None) -> None:
    for run_dir in run_dirs:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / FAILED_FILE, {"message": message, "exit_code": exit_code})


def _end_with_the_study() -> None:
    """Makes this group process end when the study's process does, SIGKILL included (Linux's parent-death
    signal), so that a study started again never races an orphan still training the same run directories."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() == 1:  # the study ended before the signal was set
        os._exit(1)


def _group_process(cells: list[RunSpec], run_dirs: list[pathlib.Path], trials: int, eval_seed: int | None,
                   compilation_cache: str | None, stall_timeout: float) -> None:
    """`_run_group` in this (fresh) process under a watchdog: XLA's settings first, before JAX starts. A failure
    or a stall is written to every cell's ``failed.json`` before the process ends."""
    from mee_jax import platform

    _end_with_the_study()
    platform.configure(compilation_cache=compilation_cache)
    try:
        with watchdog.watch("study", _group_name(cells), timeout=stall_timeout, on_stall=lambda message:
                            _record_failure(run_dirs, message, watchdog.STALLED_EXIT_CODE)):
            _run_group(cells, run_dirs, trials=trials, eval_seed=eval_seed)
    except BaseException as error:
        _record_failure(run_dirs, f"{type(error).__name__}: {error}", 1)
        raise


def _run_in_processes(groups: list[list[RunSpec]], run_dir: dict[str, pathlib.Path], jobs: int, finished, *,
                      trials: int, eval_seed: int | None, compilation_cache: str | None, stall_timeout: float):
    """Runs ``groups`` in fresh processes, ``jobs`` at a time; ``finished(group, seconds, failure)`` after each
    (``failure``: None, or the ``failed.json`` content)."""
    context = multiprocessing.get_context("spawn")
    waiting, running = list(groups), {}
    while waiting or running:
        while waiting and len(running) < jobs:
            group = waiting.pop(0)
            dirs = [run_dir[cell.key] for cell in group]
            for directory in dirs:  # this attempt decides anew
                (directory / FAILED_FILE).unlink(missing_ok=True)
            process = context.Process(target=_group_process, name=_group_name(group), args=(
                group, dirs, trials, eval_seed, compilation_cache, stall_timeout))
            process.start()
            running[process.sentinel] = (group, process, time.perf_counter())
        for sentinel in multiprocessing.connection.wait(list(running)):
            group, process, began = running.pop(sentinel)
            process.join()
            failure = None
            if process.exitcode != 0:
                failure = read_failure(run_dir[group[0].key])
                if failure is None:  # ended before it could say why (killed, out of memory)
                    failure = {"message": f"its process ended with exit code {process.exitcode}",
                               "exit_code": process.exitcode}
                    _record_failure([run_dir[cell.key] for cell in group], failure["message"], process.exitcode)
            finished(group, time.perf_counter() - began, failure)


def _build_datasets(cells: list[RunSpec]) -> None:
    """Builds the cached dataset of every cell in this process (the first cell of a dataset builds it, the
    others find it)."""
    from mee_jax.training.loop import dataset_dir_for

    for cell in cells:
        dataset_dir_for(cell.config)


def run_study(spec: StudySpec, out_dir: str | pathlib.Path, *, trials: int = 5, eval_seed: int | None = None,
              jobs: int = 1, compilation_cache: str | pathlib.Path | None = None, population_size: int = 16,
              stall_timeout: float = watchdog.DEFAULT_TIMEOUT_S, primary: list[tuple[str, str]] | None = None,
              command: str = "python -m mee_jax.study") -> dict:
    """Runs every cell of ``spec`` not yet done under ``out_dir``, packed into populations of at most
    ``population_size`` cells (:func:`pack_cells`; 1: every cell alone), ``jobs`` groups at a time, each in its
    own process; writes the report (``primary`` and ``command`` as :func:`write_report` takes them) after each
    group; returns the final ``study.json`` content (failed cells under ``failed``)."""
    from mee_jax.study.report import write_report

    if trials < 1:
        raise StudySpecError(f"trials must be >= 1, got {trials}")
    if jobs < 1:
        raise StudySpecError(f"jobs must be >= 1, got {jobs}")
    if population_size < 1:
        raise StudySpecError(f"population_size must be >= 1, got {population_size}")
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cells = spec.runs()
    run_dir = {cell.key: out_dir / RUNS_DIR / cell.key for cell in cells}
    for cell in cells:  # before any training: a changed flag is refused now, not after hours
        check_cell_config(cell, run_dir[cell.key])
    write_json(out_dir / "spec.json", {**spec.to_dict(), "trials": trials, "eval_seed": eval_seed})
    todo = [cell for cell in cells if not cell_done(cell, run_dir[cell.key])]
    # Packed over every cell, then the groups with work left: a resumed study forms the groups it formed first.
    groups = [group for group in pack_cells(cells, population_size)
              if any(not cell_done(cell, run_dir[cell.key]) for cell in group)]
    print(f"study in {out_dir}: {len(cells)} runs ({len(spec.arms)} objectives × {len(spec.regimes)} regimes × "
          f"{len(spec.seeds)} seeds), {len(cells) - len(todo)} done, {len(todo)} to run in {len(groups)} "
          f"program(s)", flush=True)
    timings_path = out_dir / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {}
    count = iter(range(1, len(groups) + 1))

    def finished(group: list[RunSpec], seconds: float, failure: dict | None) -> None:
        index, name = next(count), _group_name(group)
        if failure is None:
            timings[name] = round(seconds, 1)
            write_json(timings_path, timings)
        report = write_report(spec, out_dir, trials=trials, eval_seed=eval_seed, primary=primary, command=command)
        outcome = "done" if failure is None else f"FAILED ({failure['message']})"
        print(f"[{index}/{len(groups)}] {name} {outcome} in {seconds:.0f} s; {report['progress']}", flush=True)

    # Processes sharing one accelerator: none preallocates (the default takes 75% of the card at the first
    # operation, and this process computes the report's entropies too), and each is capped at a slice of its
    # memory. Both are ignored on a CPU, and must be set before this process's first JAX operation.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / (jobs + 1):.2f}")
    if jobs > 1 and todo:  # here, once: processes building the same dataset side by side would collide
        with watchdog.watch("dataset building", "the study's datasets", timeout=stall_timeout):
            _build_datasets(todo)
    _run_in_processes(groups, run_dir, jobs, finished, trials=trials, eval_seed=eval_seed,
                      compilation_cache=None if compilation_cache is None else str(compilation_cache),
                      stall_timeout=stall_timeout)
    return write_report(spec, out_dir, trials=trials, eval_seed=eval_seed, primary=primary, command=command)
