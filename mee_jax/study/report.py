"""``study.json`` and ``study.md`` from the finished cells of a study, with the figures they link.

Per regime, objective and evaluation condition (clean, or the regime's image noise at test time): the success of
each seed, its mean with a t interval over seeds, the episodes pooled over seeds with a Wilson interval, the
difference to the MSE arm paired by seed, per-task rates, and for an imbalance regime the majority and minority
tasks apart. Cells not finished yet are left out (``progress`` counts them), so the report of a partial study is
valid and only grows. ``study.json`` holds no wall time (``timings.json`` does), so a resumed study reproduces it.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from mee_jax.evaluation.report import wilson_interval
from mee_jax.study.files import RUNS_DIR, read_failure, write_json
from mee_jax.study.spec import RAW_PARAMS, Arm, Regime, RunSpec, StudySpec
from mee_jax.study.statistics import paired_difference, t_interval

# At most this many held-out error vectors per objective go into the error-distribution figure (seeds pooled).
MAX_FIGURE_ERRORS = 20_000


def _cell_record(cell: RunSpec, run_dir: pathlib.Path) -> dict | None:
    """What the report needs of one finished cell (None if it is not finished)."""
    from mee_jax.study.runner import eval_files

    files = {condition: run_dir / name for condition, name in eval_files(cell).items()}
    summary_path = run_dir / "summary.json"
    if not summary_path.exists() or not all(path.exists() for path in files.values()):
        return None
    record = {"final": json.loads(summary_path.read_text())["final"], "eval": {}}
    for condition, path in files.items():
        suite = json.loads(path.read_text())["suites"][cell.config.suite]
        record["eval"][condition] = {
            "successes": sum(task["successes"] for task in suite["tasks"]),
            "episodes": sum(task["trials"] for task in suite["tasks"]),
            "task_successes": [task["successes"] for task in suite["tasks"]],
            "task_trials": [task["trials"] for task in suite["tasks"]],
            "instructions": [task["instruction"] for task in suite["tasks"]],
        }
    if cell.regime.imbalanced:
        record["majority_tasks"] = _regime_record(run_dir)["majority_tasks"]
    return record


def _regime_record(run_dir: pathlib.Path) -> dict:
    """The data-regime record of a run (its ``data_regime.json``, or its checkpoint's meta for older runs)."""
    from mee_jax.training.loop import REGIME_FILE

    if (run_dir / REGIME_FILE).exists():
        return json.loads((run_dir / REGIME_FILE).read_text())
    from mee_jax.training import checkpoint

    return checkpoint.restore_meta(run_dir)[1]["regime"]


def _rate(successes: int, episodes: int) -> float:
    return successes / episodes if episodes else math.nan


def _group_summary(records: dict[int, dict], condition: str) -> dict:
    """Success of one objective under one regime and condition: per seed, over seeds and pooled."""
    evals = {seed: record["eval"][condition] for seed, record in records.items()}
    per_seed = {seed: _rate(e["successes"], e["episodes"]) for seed, e in evals.items()}
    successes = sum(e["successes"] for e in evals.values())
    episodes = sum(e["episodes"] for e in evals.values())
    task_successes = np.sum([e["task_successes"] for e in evals.values()], axis=0)
    task_trials = np.sum([e["task_trials"] for e in evals.values()], axis=0)
    summary = {
        "per_seed": per_seed,
        "over_seeds": t_interval(list(per_seed.values())),
        "pooled": {"successes": successes, "episodes": episodes, "rate": _rate(successes, episodes),
                   "ci95": wilson_interval(successes, episodes)},
        "per_task": [_rate(int(s), int(t)) for s, t in zip(task_successes, task_trials)],
        "instructions": next(iter(evals.values()))["instructions"],
    }
    majority = [record.get("majority_tasks") for record in records.values()]
    if majority[0] is not None:
        groups = {}
        for name, pick in (("majority", True), ("minority", False)):
            rates = {}
            for seed, e in evals.items():
                tasks = [t for t in range(len(e["task_successes"])) if (t in records[seed]["majority_tasks"]) == pick]
                rates[seed] = _rate(sum(e["task_successes"][t] for t in tasks), sum(e["task_trials"][t] for t in tasks))
            groups[name] = {"tasks": sorted(t for t in range(len(task_trials)) if (t in majority[0]) == pick),
                            "per_seed": rates, "over_seeds": t_interval(list(rates.values()))}
        summary["imbalance"] = groups
    return summary


def _held_out(records: dict[int, dict]) -> dict:
    """The final held-out action MSE and error entropy (fixed σ), over seeds."""
    out = {}
    for key in ("val_mse", "val_entropy"):
        values = [record["final"][key] for record in records.values() if key in record["final"]]
        if values:
            out[key] = t_interval(values)
    return out


def summarise(spec: StudySpec, out_dir: pathlib.Path) -> dict:
    """The content of ``study.json``."""
    cells = spec.runs()
    records = {cell.key: _cell_record(cell, out_dir / RUNS_DIR / cell.key) for cell in cells}
    done = sum(record is not None for record in records.values())
    regimes = {}
    for regime in spec.regimes:
        arms = {}
        for arm in spec.arms:
            by_seed = {cell.seed: records[cell.key] for cell in cells
                       if cell.regime == regime and cell.arm == arm and records[cell.key] is not None}
            if not by_seed:
                continue
            conditions = next(iter(by_seed.values()))["eval"]
            arms[arm.name] = {"loss": arm.loss, **arm.overrides(), "seeds": sorted(by_seed),
                              "success": {c: _group_summary(by_seed, c) for c in conditions},
                              "held_out": _held_out(by_seed)}
        baseline = spec.baseline
        if baseline is not None and baseline.name in arms:
            for name, entry in arms.items():
                if name == baseline.name:
                    continue
                for condition, summary in entry["success"].items():
                    reference = arms[baseline.name]["success"].get(condition)
                    shared = set(summary["per_seed"]) & set(reference["per_seed"]) if reference else set()
                    if shared:
                        summary["vs_mse"] = paired_difference(summary["per_seed"], reference["per_seed"])
        for entry in arms.values():
            success = entry["success"]
            if RAW_PARAMS in success:  # the average against the same runs' last parameters, seed by seed
                entry["average_vs_last"] = paired_difference(success["clean"]["per_seed"],
                                                             success[RAW_PARAMS]["per_seed"])
        regimes[regime.name] = arms
    failed = {cell.key: failure for cell in cells if records[cell.key] is None
              and (failure := read_failure(out_dir / RUNS_DIR / cell.key)) is not None}
    return {
        "spec": spec.to_dict(),
        "progress": f"{done}/{len(cells)} runs finished" + (f", {len(failed)} failed" if failed else ""),
        "finished_runs": done,
        "total_runs": len(cells),
        "failed": failed,
        "regimes": regimes,
    }


def _percent(value: float) -> str:
    return "–" if value is None or math.isnan(value) else f"{100 * value:.1f}"


def _interval(interval: list[float]) -> str:
    low, high = interval
    return "–" if math.isnan(low) else f"{100 * low:.1f} to {100 * high:.1f}"


def _verdict(difference: dict, subject: str = "MEE") -> str:
    """Whether a paired difference's interval excludes 0, and which way: ``subject`` better or worse."""
    if math.isnan(difference["ci95"][0]):
        return "one seed: no interval"
    if difference["excludes_zero"]:
        return "**outside the noise**: " + subject + (" better" if difference["mean"] > 0 else " worse")
    return "inside the noise"


def _markdown(study: dict, spec: StudySpec, trials: int, eval_seed: int | None, figures: dict[str, str]) -> str:
    base = spec.base
    lines = [
        f"# Study: {', '.join(a.name for a in spec.arms)} on {base.suite}",
        "",
        f"{study['progress']}. Base config: preset fields plus the study's changes — policy `{base.policy}` "
        f"(`{base.model_preset}`), observation `{base.observation}`, "
        + (f"dataset `{'/'.join(pathlib.Path(base.dataset_dir).parts[-2:])}`, " if base.dataset_dir else
           f"{base.demos_per_task} demos per task, ")
        + f"{base.steps or f'{base.epochs} epochs'} steps, batch {base.batch_size}, lr {base.learning_rate:g}, "
        f"α {base.objective.alpha:g} and σ {base.objective.sigma:g} unless the objective sets them, warm-up "
        f"fraction {base.objective.warmup_fraction:.3g}.",
        (f"Evaluation: {trials} initial states per task "
         f"({'the fixed evaluation set' if eval_seed is None else f'seed {eval_seed}'}), the same for every run."),
        "A seed sets the policy's initialisation and the batch order; the dataset and the regime's draws "
        + ("follow the seed (`--vary-data-seed`)." if spec.vary_data_seed else
           f"are the same for every seed (data seed {base.data.seed})."),
        ("Rates are in %. *Over seeds*: mean and Student-t 95% interval of the per-seed rates. *Pooled*: all "
         "episodes of all seeds, Wilson 95% (evaluation noise only). *Δ vs MSE*: the per-seed difference to the "
         "MSE arm, its mean and t 95% interval; *inside the noise* when that interval contains 0."),
        "",
    ]
    if study["failed"]:
        lines += ["## Failed runs", "", "Running the study again retries them.", "",
                  "| run | why |", "|---|---|"]
        lines += [f"| `{key}` | {failure['message']} |" for key, failure in study["failed"].items()]
        lines.append("")
    for regime_name, arms in study["regimes"].items():
        lines += [f"## Regime `{regime_name}`", ""]
        if not arms:
            lines += ["No finished runs yet.", ""]
            continue
        conditions = list(next(iter(arms.values()))["success"])
        for condition in conditions:
            title = {"clean": "clean evaluation",
                     RAW_PARAMS: "the last step's parameters instead of their average (clean evaluation)"}.get(
                condition, f"evaluated under test-time `{condition}` noise")
            lines += [f"### Success, {title}", "",
                      ("| objective | seeds | over seeds | 95% CI | pooled | Wilson 95% | Δ vs MSE | Δ 95% CI | "
                       "verdict | held-out MSE | held-out H₂ (σ=0.5) |"),
                      "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
            for name, entry in arms.items():
                summary = entry["success"][condition]
                pooled = summary["pooled"]
                difference = summary.get("vs_mse")
                held = entry["held_out"]
                delta = (f"{100 * difference['mean']:+.1f} | {_interval(difference['ci95'])} | {_verdict(difference)}"
                         if difference else "– | – | –")
                # The held-out figures are the run's validation, of the parameters it deploys: not those of the
                # last-step parameters evaluated under RAW_PARAMS.
                shown = held if condition != RAW_PARAMS else {}
                mse = f"{shown['val_mse']['mean']:.4f}" if "val_mse" in shown else "–"
                entropy = f"{shown['val_entropy']['mean']:.2f}" if "val_entropy" in shown else "–"
                lines.append(
                    f"| {name} | {len(entry['seeds'])} | {_percent(summary['over_seeds']['mean'])} | "
                    f"{_interval(summary['over_seeds']['ci95'])} | {pooled['successes']}/{pooled['episodes']} = "
                    f"{_percent(pooled['rate'])} | {_interval(pooled['ci95'])} | {delta} | {mse} | {entropy} |"
                )
            lines.append("")
            seeds = sorted({seed for entry in arms.values() for seed in entry["success"][condition]["per_seed"]})
            lines += ["Per seed:", "", "| objective | " + " | ".join(f"seed {s}" for s in seeds) + " |",
                      "|---|" + "---:|" * len(seeds)]
            for name, entry in arms.items():
                per_seed = entry["success"][condition]["per_seed"]
                lines.append(f"| {name} | " + " | ".join(_percent(per_seed.get(s, math.nan)) for s in seeds) + " |")
            lines.append("")
            first = next(iter(arms.values()))["success"][condition]
            if "imbalance" in first:
                lines += ["Majority and minority tasks (over seeds, %):", "",
                          "| objective | majority tasks | majority | minority | minority 95% CI |", "|---|---|---:|---:|---:|"]
                for name, entry in arms.items():
                    groups = entry["success"][condition]["imbalance"]
                    lines.append(f"| {name} | {groups['majority']['tasks']} | "
                                 f"{_percent(groups['majority']['over_seeds']['mean'])} | "
                                 f"{_percent(groups['minority']['over_seeds']['mean'])} | "
                                 f"{_interval(groups['minority']['over_seeds']['ci95'])} |")
                lines.append("")
            lines += ["Per task (pooled over seeds, %):", "",
                      "| task | " + " | ".join(arms) + " | instruction |", "|---:|" + "---:|" * len(arms) + "---|"]
            for task, instruction in enumerate(first["instructions"]):
                cells = " | ".join(_percent(entry["success"][condition]["per_task"][task]) for entry in arms.values())
                lines.append(f"| {task} | {cells} | {instruction} |")
            lines.append("")
    lines += _average_vs_last_lines(study)
    if figures:
        lines += ["## Figures", ""]
        for caption, name in figures.items():
            lines += [f"**{caption}**", "", f"![{caption}]({name})", ""]
    return "\n".join(lines) + "\n"


def _average_vs_last_lines(study: dict) -> list[str]:
    """The table of runs trained with ``--ema-decay``: success with the parameter average against the same
    checkpoints' last parameters, paired by seed (none when no run keeps an average)."""
    rows = [(regime, name, entry) for regime, arms in study["regimes"].items() for name, entry in arms.items()
            if "average_vs_last" in entry]
    if not rows:
        return []
    lines = ["## Parameter average against the last step's parameters", "",
             ("Both evaluated on the same checkpoints and initial states; Δ = average − last, per seed, with its t "
              "95% interval."), "",
             "| regime | objective | seeds | average | last | Δ | Δ 95% CI | verdict |", "|---|---|---:|---:|---:|---:|---:|---|"]
    for regime, name, entry in rows:
        difference = entry["average_vs_last"]
        verdict = _verdict(difference, subject="average")
        lines.append(f"| {regime} | {name} | {len(entry['seeds'])} | "
                     f"{_percent(entry['success']['clean']['over_seeds']['mean'])} | "
                     f"{_percent(entry['success'][RAW_PARAMS]['over_seeds']['mean'])} | "
                     f"{100 * difference['mean']:+.1f} | {_interval(difference['ci95'])} | {verdict} |")
    return lines + [""]


def _figures(study: dict, spec: StudySpec, out_dir: pathlib.Path) -> dict[str, str]:
    """Draws the figures the finished cells allow; returns {caption: file name}."""
    from mee_jax.study import figures
    from mee_jax.training.loop import HELD_OUT_ERRORS_FILE
    from mee_jax.training.metrics import read_metrics
    from mee_jax.training.validation import ACTION_NAMES, ENTROPY_SIGMA

    made = {}
    cells = [cell for cell in spec.runs() if cell.arm.name in study["regimes"].get(cell.regime.name, {})
             and cell.seed in study["regimes"][cell.regime.name][cell.arm.name]["seeds"]]
    for regime in spec.regimes:
        mine = [cell for cell in cells if cell.regime == regime]
        if not mine:
            continue
        errors, curves = {}, {}
        for arm in spec.arms:
            arm_cells = [cell for cell in mine if cell.arm == arm]
            arrays = [np.load(out_dir / RUNS_DIR / c.key / HELD_OUT_ERRORS_FILE) for c in arm_cells
                      if (out_dir / RUNS_DIR / c.key / HELD_OUT_ERRORS_FILE).exists()]
            if arrays:
                pooled = np.concatenate(arrays)
                errors[arm.name] = pooled[np.linspace(0, len(pooled) - 1, min(len(pooled), MAX_FIGURE_ERRORS)).astype(int)]
            runs = [read_metrics(out_dir / RUNS_DIR / c.key / "metrics.jsonl") for c in arm_cells]
            if runs:
                curves[arm.name] = runs
        if errors:
            name = f"errors_{regime.name}.png"
            figures.plot_error_distributions(errors, out_dir / name, sigma=ENTROPY_SIGMA, dim_names=ACTION_NAMES,
                                             title=f"held-out action errors, regime {regime.name} (seeds pooled)")
            made[f"Held-out action errors, regime {regime.name}: PCA (fit on all objectives) and per dimension"] = name
        if curves:
            name = f"curves_{regime.name}.png"
            figures.plot_training_curves(curves, out_dir / name, keys=("val_mse", "val_entropy", "mse", "coupling_ratio"),
                                         title=f"regime {regime.name}: mean over seeds, band = min-max")
            made[f"Held-out MSE, held-out error entropy (σ = {ENTROPY_SIGMA}), training MSE (and, for imbalance, Proposition 4's "
                 f"coupling ratio of the minority tasks to the majority), regime {regime.name}"] = name
    differences = {regime: {name: (entry["success"]["clean"]["vs_mse"]["mean"],
                                   *entry["success"]["clean"]["vs_mse"]["ci95"])
                            for name, entry in arms.items() if "vs_mse" in entry["success"]["clean"]}
                   for regime, arms in study["regimes"].items()}
    differences = {regime: by_arm for regime, by_arm in differences.items() if by_arm}
    if differences:
        figures.plot_forest(differences, out_dir / "forest.png",
                            title="success − MSE's, paired by seed (points; mean and t 95% interval)")
        made["Paired differences of success against MSE per regime (clean evaluation, t 95% intervals)"] = "forest.png"
    averaged = {f"{regime} / {name}": (entry["success"][RAW_PARAMS]["per_seed"], entry["success"]["clean"]["per_seed"])
                for regime, arms in study["regimes"].items() for name, entry in arms.items()
                if RAW_PARAMS in entry["success"]}
    if averaged:
        figures.plot_paired_seeds(averaged, out_dir / "average_vs_last.png", labels=("last step", "average"),
                                  title="success per seed: last-step parameters against their moving average")
        made["Success per seed with the last step's parameters and with their moving average (same checkpoints)"] = \
            "average_vs_last.png"
    made.update(_sensitivity_figures(study, spec, out_dir))
    return made


def _sensitivity_figures(study: dict, spec: StudySpec, out_dir: pathlib.Path) -> dict[str, str]:
    """σ × α heat maps of success and final held-out entropy, for each MEE loss the study ran on a grid."""
    from mee_jax.study import figures

    made = {}
    for regime, arms in study["regimes"].items():
        for loss in sorted({arm.head for arm in spec.arms if not arm.is_baseline}):
            grid_arms = [arm for arm in spec.arms if arm.head == loss and arm.name in arms]
            default = spec.base.objective
            points = {(dict(a.settings).get("sigma", default.sigma), dict(a.settings).get("alpha", default.alpha)): a
                      for a in grid_arms}
            if len({s for s, _ in points}) < 2 and len({a for _, a in points}) < 2:
                continue
            for what, value in (("success", lambda e: e["success"]["clean"]["over_seeds"]["mean"]),
                                ("entropy", lambda e: e["held_out"].get("val_entropy", {}).get("mean", math.nan))):
                name = f"sensitivity_{loss}_{what}_{regime}.png"
                figures.plot_sensitivity_grid({key: value(arms[a.name]) for key, a in points.items()}, out_dir / name,
                                              label="success rate" if what == "success" else "held-out H₂ (σ=0.5)",
                                              title=f"{loss}, regime {regime}: {what} over σ × α")
                made[f"{loss} sensitivity ({what}), regime {regime}"] = name
    return made


def write_report(spec: StudySpec, out_dir: str | pathlib.Path, *, trials: int, eval_seed: int | None,
                 primary: list[tuple[str, str]] | None = None, command: str = "python -m mee_jax.study") -> dict:
    """Writes ``study.json``, the compact ``results.json`` (:mod:`mee_jax.study.results`, with the ``primary``
    comparisons, default every arm against MSE, and the ``command`` that ran the study), the figures and
    ``study.md`` into ``out_dir``; returns the ``study.json`` content."""
    from mee_jax.study import results

    out_dir = pathlib.Path(out_dir)
    study = summarise(spec, out_dir)
    study["trials"], study["eval_seed"] = trials, eval_seed
    write_json(out_dir / "study.json", study)
    results.write_results(spec, out_dir, trials=trials, eval_seed=eval_seed, primary=primary, command=command)
    made = _figures(study, spec, out_dir) if study["finished_runs"] else {}
    (out_dir / "study.md").write_text(_markdown(study, spec, trials, eval_seed, made))
    return study


__all__ = ["Arm", "Regime", "summarise", "write_report"]
