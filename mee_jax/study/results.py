"""The compact, committable results of a study: one record per finished run, merged across files.

A study writes ``OUT/results.json``; committed under ``docs/results/<study>/`` (as ``study.json``, or any
``study*.json`` name), it is what :mod:`mee_jax.study.tables` turns into the published tables and figures. Files
of the same study made on several machines (``bench/gpu_study.sh`` writes one per call) are merged run by run,
so seeds accumulate. Schema :data:`SCHEMA`::

    {"schema": "mee_jax.study.results/1",
     "command": "python -m mee_jax.study ...",      # what produced the file
     "suite": "spatial", "trials": 20, "eval_seed": null,
     "base_config": {...},                          # TrainConfig.to_dict() every run starts from
     "arms": ["mse", "tmee", ...], "regimes": ["standard", ...],
     "primary": [["tmee", "mse"], ...],             # (treatment, reference) compared in every regime
     "runs": [{"regime": "standard", "arm": "tmee", "seed": 0,
               "commit": "1f2e3d4...",              # code that trained the run ("-dirty": uncommitted changes)
               "config": {"objective.loss": "tmee", "seed": 3, "data.seed": 3, ...},  # fields unlike base_config
               "task_successes": [3, 5, ...], "task_trials": [5, 5, ...],  # fixed initial states, per task
               "held_out": {"val_mse": 0.012, "val_entropy": -3.1},
               "gradient_scale": 2.4,               # r of match_gradient_scale runs, else null
               "physics": "c"}]}                    # the evaluation's engine (absent in older files)

A run's ``config`` names the fields that differ from ``base_config`` by their dotted names
(:meth:`TrainConfig.differences`); files naming them in the flat layout of ``config.json`` (``loss``,
``data_seed``) are read as those dotted names. Nothing in it depends on wall time or on the machine's paths, so a
resumed study writes the same file.

Files of one study may differ in the base config's ``physics`` (None picks the machine's engine: MuJoCo C on a
CPU, MJX on an accelerator; a GPU run names ``c`` to match a CPU one): that is where a run was made, not what it
is, and each run records the engine it was evaluated with. Two runs of one regime evaluated with different
engines are refused, since the regime's seed pairs would compare engines as well as objectives.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess

from mee_jax.study.files import RUNS_DIR, write_json
from mee_jax.study.spec import RunSpec, StudySpec, StudySpecError
from mee_jax.training.config import FLAT_LAYOUT_NAMES, TrainConfig

SCHEMA = "mee_jax.study.results/1"
RESULTS_FILE = "results.json"
PROVENANCE_FILE = "provenance.json"
# The keys a merged file must agree on with the others (the runs may differ).
_SHARED_KEYS = ("suite", "trials", "eval_seed", "base_config")
# Base-config fields that say where a study ran rather than what it is (module docstring).
_MACHINE_FIELDS = ("physics",)


def code_commit() -> str:
    """The commit of the checkout this package runs from, with ``-dirty`` if tracked files changed. Outside a git
    checkout (a copy of the tree on another machine) it is the ``MEE_JAX_COMMIT`` environment variable, which the
    copy's sender sets to the commit it copied, or "unknown"."""
    root = pathlib.Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, timeout=30).stdout.strip()
        changed = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, check=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return os.environ.get("MEE_JAX_COMMIT", "unknown")
    return head + ("-dirty" if changed else "")


def record_provenance(run_dir: pathlib.Path) -> None:
    """Writes the run's :data:`PROVENANCE_FILE` (the commit that trains it) when its training starts; a resumed
    run keeps the commit it started with."""
    path = run_dir / PROVENANCE_FILE
    if not path.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"commit": code_commit()}) + "\n")


def run_record(cell: RunSpec, run_dir: pathlib.Path, base: TrainConfig) -> dict | None:
    """The compact record of a finished cell (None while it is not finished)."""
    summary_path, eval_path = run_dir / "summary.json", run_dir / "eval.json"
    if not summary_path.exists() or not eval_path.exists():
        return None
    final = json.loads(summary_path.read_text())["final"]
    evaluation = json.loads(eval_path.read_text())["suites"][cell.config.suite]
    tasks = evaluation["tasks"]
    provenance = run_dir / PROVENANCE_FILE
    return {
        "regime": cell.regime.name,
        "arm": cell.arm.name,
        "seed": cell.seed,
        "commit": json.loads(provenance.read_text())["commit"] if provenance.exists() else "unknown",
        "config": {flag: value for flag, (value, _) in cell.config.differences(base).items()},
        "task_successes": [task["successes"] for task in tasks],
        "task_trials": [task["trials"] for task in tasks],
        "held_out": {key: final[key] for key in ("val_mse", "val_entropy") if key in final},
        "gradient_scale": final.get("base_scale"),
        **({"physics": evaluation["physics"]} if "physics" in evaluation else {}),
    }


def compact_results(spec: StudySpec, out_dir: pathlib.Path, *, trials: int, eval_seed: int | None,
                    primary: list[tuple[str, str]], command: str) -> dict:
    """The :data:`SCHEMA` content of a study's finished cells."""

    runs = [record for cell in spec.runs()
            if (record := run_record(cell, out_dir / RUNS_DIR / cell.key, spec.base)) is not None]
    return {"schema": SCHEMA, "command": command, "suite": spec.base.suite, "trials": trials,
            "eval_seed": eval_seed, "base_config": spec.base.to_dict(), "arms": [arm.name for arm in spec.arms],
            "regimes": [regime.name for regime in spec.regimes], "primary": [list(pair) for pair in primary],
            "runs": runs}


def write_results(spec: StudySpec, out_dir: pathlib.Path, *, trials: int, eval_seed: int | None,
                  primary: list[tuple[str, str]] | None, command: str) -> dict:
    """Writes ``out_dir/results.json`` (:func:`compact_results`; ``primary`` None: every arm against MSE) and
    returns its content. It holds the finished runs' raw results only, no statistics, so that the runs of a
    pre-registered study can be published while it is still running without looking at its tests."""
    primary = default_primary(spec) if primary is None else primary
    content = compact_results(spec, out_dir, trials=trials, eval_seed=eval_seed, primary=primary, command=command)
    write_json(out_dir / RESULTS_FILE, content)
    return content


def default_primary(spec: StudySpec) -> list[tuple[str, str]]:
    """Every arm against the MSE arm (none without one)."""
    baseline = spec.baseline
    return [] if baseline is None else [(arm.name, baseline.name) for arm in spec.arms if arm != baseline]


def check_primary(spec: StudySpec, primary: list[tuple[str, str]]) -> None:
    """Refuses a primary comparison naming an arm the study does not have."""
    names = [arm.name for arm in spec.arms]
    for treatment, reference in primary:
        for name in (treatment, reference):
            if name not in names:
                raise ValueError(f"--primary {treatment}:{reference}: no objective named {name!r} "
                                 f"(the study's: {', '.join(names)})")


def finished_elsewhere(spec: StudySpec, files: list[pathlib.Path], *, trials: int,
                       eval_seed: int | None) -> frozenset[str]:
    """Keys (``regime/arm/seedN``) of ``spec``'s cells whose runs the :data:`SCHEMA` ``files`` hold: a study
    continued in a fresh directory (another machine, a lost disk) skips them, and the tables merge both files.
    Refuses a file of another study (its suite, trials, evaluation seed or base config differ) and a run whose
    config is not its cell's, naming the file, the key and both values."""
    cells = {cell.key: cell for cell in spec.runs()}
    expected = _as_json({"suite": spec.base.suite, "trials": trials, "eval_seed": eval_seed,
                         "base_config": _study_fields(spec.base.to_dict())})
    keys = set()
    for path in files:
        content = _read_results(path)
        content = {**content, "base_config": _study_fields(content.get("base_config") or {})}
        for name, value in expected.items():
            if content.get(name) != value:
                raise StudySpecError(f"{path}: {name} is {content.get(name)!r} there and {value!r} in this study, "
                                     "so its runs belong to another study")
        for run in content["runs"]:
            key = f"{run['regime']}/{run['arm']}/seed{run['seed']}"
            if key not in cells:
                continue
            recorded = {FLAT_LAYOUT_NAMES.get(name, name): value for name, value in run["config"].items()}
            wanted = _as_json({flag: value for flag, (value, _) in cells[key].config.differences(spec.base).items()})
            if recorded != wanted:
                raise StudySpecError(f"{path}: run {key} was trained with {recorded}, this study's cell is {wanted}")
            keys.add(key)
    return frozenset(keys)


def _study_fields(base_config: dict) -> dict:
    """``base_config`` without :data:`_MACHINE_FIELDS`."""
    return {name: value for name, value in base_config.items() if name not in _MACHINE_FIELDS}


def _as_json(value: object) -> object:
    """``value`` as a results file holds it (tuples as lists)."""
    return json.loads(json.dumps(value))


def _read_results(path: pathlib.Path) -> dict:
    """A :data:`SCHEMA` file's content; a ValueError naming the file if it is not one."""
    try:
        content = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable results file ({error})") from None
    if not isinstance(content, dict) or content.get("schema") != SCHEMA:
        schema = content.get("schema") if isinstance(content, dict) else None
        raise ValueError(f"{path}: schema {schema!r}, expected {SCHEMA!r}")
    return content


def merge_results(files: list[pathlib.Path]) -> dict:
    """One results dict of several :data:`SCHEMA` files of the same study: their runs, each (regime, arm, seed)
    once. A run present in two files must be the same record; the files must agree on the suite, trials,
    evaluation seed and base config, and the first file's primary comparisons are kept (the others must
    match it)."""
    if not files:
        raise ValueError("no results files to merge")
    merged, seen = None, {}
    for path in files:
        content = _read_results(path)
        if merged is None:
            merged = {**content, "runs": [], "sources": []}
        for key in (*_SHARED_KEYS, "primary"):
            mine, theirs = content[key], merged[key]
            if key == "base_config":
                mine, theirs = _study_fields(mine), _study_fields(theirs)
            if mine != theirs:
                raise ValueError(f"{path}: {key} differs from that of {files[0]}; results of different studies "
                                 "cannot be merged")
        merged["arms"] += [arm for arm in content["arms"] if arm not in merged["arms"]]
        merged["regimes"] += [regime for regime in content["regimes"] if regime not in merged["regimes"]]
        merged["sources"].append({"file": path.name, "command": content["command"]})
        for run in content["runs"]:
            run = {**run, "config": {FLAT_LAYOUT_NAMES.get(name, name): value for name, value in run["config"].items()}}
            key = (run["regime"], run["arm"], run["seed"])
            if key in seen:
                if seen[key] != run:
                    raise ValueError(f"{path}: run {'/'.join(map(str, key))} differs from the one in another file")
                continue
            seen[key] = run
            merged["runs"].append(run)
    _check_one_engine_per_regime(merged["runs"])
    merged.pop("command")
    return merged


def _check_one_engine_per_regime(runs: list[dict]) -> None:
    """Refuses a regime whose runs record different evaluation engines (runs that record none are not checked)."""
    engines: dict[str, set] = {}
    for run in runs:
        if "physics" in run:
            engines.setdefault(run["regime"], set()).add(run["physics"])
    for regime, found in engines.items():
        if len(found) > 1:
            raise ValueError(f"regime {regime}: runs evaluated with different physics engines ({sorted(found)}); "
                             "its seed pairs would compare engines as well as objectives")
