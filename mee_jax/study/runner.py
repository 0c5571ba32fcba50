"""Runs every cell of a study: train (resuming an interrupted run), evaluate, record; then the report.

Cells that can share a program (same preset, policy, dataset and loss kind, MSE joining any kind; see
:func:`pack_cells`) are trained as one population and evaluated as one (:mod:`mee_jax.training.population`,
:mod:`mee_jax.evaluation.population`), up to ``population_size`` cells at a time; the others run alone. Either
way each cell lives in ``OUT/runs/<regime>/<arm>/seed<N>/``, an ordinary ``train.py`` run directory, plus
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
    from mee_jax.training.loop import CONFIG_FILE, train

    check_cell_config(cell, run_dir)
    if not (run_dir / "summary.json").exists():
        train(cell.config, run_dir, resume=(run_dir / CONFIG_FILE).exists())
    for condition, name in eval_files(cell).items():
        if not (run_dir / name).exists():
            noise = None if condition in ("clean", RAW_PARAMS) else condition
            report = evaluate_run(run_dir, suites=[cell.config.suite], trials=trials, seed=eval_seed,
                                  image_noise=noise, params="raw" if condition == RAW_PARAMS else "deployed")
            _write_json(run_dir / name, {"trials": trials, "eval_seed": eval_seed, **report})


def pack_cells(cells: list[RunSpec], population_size: int) -> list[list[RunSpec]]:
    """The cells in groups of at most ``population_size`` that one population program can train, in order of
    first appearance: cells whose configs differ only in what a member may vary
    (:func:`mee_jax.training.population.population_objective`) and that train for a fixed number of steps (an
    epoch-based run's length depends on its regime's dataset). Every other cell is a group of its own."""
    from mee_jax.training.population import population_objective

    groups: list[list[RunSpec]] = []
    for cell in cells:
        home = None
        if population_size > 1 and cell.config.steps is not None:
            for group in groups:
                if len(group) < population_size and group[0].config.steps is not None:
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


def run_population_cells(cells: list[RunSpec], run_dirs: list[pathlib.Path], *, trials: int,
                         eval_seed: int | None) -> None:
    """:func:`run_cell` for cells packed into one population: trains those not finished together (resuming
    the population if it started), then evaluates, per condition, every cell missing it in one rollout."""
    from mee_jax.evaluation.population import evaluate_population
    from mee_jax.training.loop import CONFIG_FILE
    from mee_jax.training.population import train_population

    for cell, run_dir in zip(cells, run_dirs):
        check_cell_config(cell, run_dir)
    training = [(cell, run_dir) for cell, run_dir in zip(cells, run_dirs) if not (run_dir / "summary.json").exists()]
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
                _write_json(run_dir / name, {"trials": trials, "eval_seed": eval_seed, **report})


def _run_group(cells: list[RunSpec], run_dirs: list[pathlib.Path], *, trials: int, eval_seed: int | None) -> None:
    if len(cells) == 1:
        run_cell(cells[0], run_dirs[0], trials=trials, eval_seed=eval_seed)
    else:
        run_population_cells(cells, run_dirs, trials=trials, eval_seed=eval_seed)


def cell_done(cell: RunSpec, run_dir: pathlib.Path) -> bool:
    return (run_dir / "summary.json").exists() and all((run_dir / n).exists() for n in eval_files(cell).values())


def _group_in_worker(cells: list[RunSpec], run_dirs: list[pathlib.Path], trials: int, eval_seed: int | None,
                     compilation_cache: str | None) -> tuple[str, float]:
    """A group's cells (one cell, or a population) in a fresh process (``jobs > 1``): XLA's settings first,
    before JAX starts; returns the group's name and its wall time."""
    from envs import platform

    began = time.perf_counter()
    platform.configure(compilation_cache=compilation_cache)
    _run_group(cells, run_dirs, trials=trials, eval_seed=eval_seed)
    return _group_name(cells), time.perf_counter() - began


def _group_name(cells: list[RunSpec]) -> str:
    return cells[0].key if len(cells) == 1 else f"{cells[0].key} + {len(cells) - 1} more (population)"


def _release_compiled_programs() -> None:
    """Frees the programs of a finished cell (XLA keeps memory maps per cached program; thousands of them over a
    long study would reach the kernel's per-process limit)."""
    import jax

    jax.clear_caches()
    gc.collect()


def run_study(spec: StudySpec, out_dir: str | pathlib.Path, *, trials: int = 5, eval_seed: int | None = None,
              jobs: int = 1, compilation_cache: str | pathlib.Path | None = None,
              population_size: int = 16) -> dict:
    """Runs every cell of ``spec`` not yet done under ``out_dir``, packed into populations of at most
    ``population_size`` cells (:func:`pack_cells`; 1: every cell alone), ``jobs`` groups at a time (each in its
    own process when ``jobs > 1``), writing the report after each; returns the final ``study.json`` content."""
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
    _write_json(out_dir / "spec.json", {**spec.to_dict(), "trials": trials, "eval_seed": eval_seed})
    todo = [cell for cell in cells if not cell_done(cell, run_dir[cell.key])]
    # Packed over every cell, then the groups with work left: a resumed study forms the groups it formed first.
    groups = [group for group in pack_cells(cells, population_size)
              if any(not cell_done(cell, run_dir[cell.key]) for cell in group)]
    print(f"study in {out_dir}: {len(cells)} runs ({len(spec.arms)} objectives × {len(spec.regimes)} regimes × "
          f"{len(spec.seeds)} seeds), {len(cells) - len(todo)} done, {len(todo)} to run in {len(groups)} "
          f"program(s)", flush=True)
    timings_path = out_dir / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {}

    def finished(name: str, seconds: float, index: int) -> None:
        timings[name] = round(seconds, 1)
        _write_json(timings_path, timings)
        report = write_report(spec, out_dir, trials=trials, eval_seed=eval_seed)
        print(f"[{index}/{len(groups)}] {name} done in {seconds:.0f} s; {report['progress']}", flush=True)

    if jobs == 1:
        for index, group in enumerate(groups, 1):
            began = time.perf_counter()
            print(f"[{index}/{len(groups)}] {_group_name(group)}", flush=True)
            _run_group(group, [run_dir[cell.key] for cell in group], trials=trials, eval_seed=eval_seed)
            _release_compiled_programs()
            finished(_group_name(group), time.perf_counter() - began, index)
    elif groups:
        # Processes sharing one accelerator: none preallocates (the default takes 75% of the card at the first
        # operation, and this process computes the report's entropies too), and each is capped at a slice of
        # its memory. Both are ignored on a CPU, and must be set before this process's first JAX operation.
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / (jobs + 1):.2f}")
        context = multiprocessing.get_context("spawn")
        cache = None if compilation_cache is None else str(compilation_cache)
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context, max_tasks_per_child=1) as pool:
            futures = [pool.submit(_group_in_worker, group, [run_dir[cell.key] for cell in group], trials,
                                   eval_seed, cache) for group in groups]
            for index, future in enumerate(concurrent.futures.as_completed(futures), 1):
                finished(*future.result(), index)  # a failed group raises here, after the report of those done
    return write_report(spec, out_dir, trials=trials, eval_seed=eval_seed)
