"""``python -m mee_jax.study.tables DIR``: the published tables (and figures) of a study, from its committed results.

Reads every ``DIR/study*.json`` (:mod:`mee_jax.study.results`, merged run by run) and writes ``DIR/tables.md``
and, unless ``--no-figures``, the figures it links (``DIR/forest.png``, ``DIR/success_vs_alpha.png``,
``DIR/gradient_scale.png``, ``DIR/held_out.png``). Every number of the tables is computed here from the per-run
records, so the README and docs quote this file, never a number typed by hand; ``--check`` fails when the
committed ``tables.md`` is not what the committed results give.

The analysis is the one of docs/study_plan.md: success per run is the share of its fixed initial states solved;
two arms are compared by the per-seed difference (paired by seed, per regime), with its Student-t 95% interval, the
paired t-test, Holm's correction over the *primary* comparisons (the results' ``primary`` pairs, in every
regime), and beside it the exact sign test. Other comparisons against MSE are listed as secondary, uncorrected.

Two flags read a study before its analysis without showing an outcome: ``--counts`` (the finished runs per regime,
arm and commit) and ``--power`` (the plan's stopping rule: each primary comparison's power for a 10-point
difference, their median, whether seeds are added).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

import numpy as np

from mee_jax.study.results import merge_results
from mee_jax.study.statistics import holm, paired_t_power, paired_t_pvalue, sign_test, t_interval

TABLES_FILE = "tables.md"
# The difference the plan's power is computed for: 10 points of success rate.
POWER_EFFECT = 0.10
LEVEL = 0.05
# The plan's stopping rule (docs/study_plan.md §5): below this median power, seeds are added once.
POWER_TARGET = 0.8


def results_files(directory: pathlib.Path) -> list[pathlib.Path]:
    """The ``study*.json`` files of a results directory, in name order."""
    files = sorted(directory.glob("study*.json"))
    if not files:
        raise FileNotFoundError(f"{directory}: no study*.json results files")
    return files


def success_by_seed(results: dict) -> dict[str, dict[str, dict[int, float]]]:
    """{regime: {arm: {seed: success rate}}} of every run."""
    table: dict[str, dict[str, dict[int, float]]] = {}
    for run in results["runs"]:
        trials = sum(run["task_trials"])
        rate = sum(run["task_successes"]) / trials if trials else math.nan
        table.setdefault(run["regime"], {}).setdefault(run["arm"], {})[run["seed"]] = rate
    return table


def compare(treatment: dict[int, float], reference: dict[int, float]) -> dict | None:
    """The paired comparison of two arms over their shared seeds (None without a shared seed)."""
    seeds = sorted(set(treatment) & set(reference))
    if not seeds:
        return None
    differences = [treatment[s] - reference[s] for s in seeds]
    interval = t_interval(differences)
    return {"seeds": seeds, "differences": differences, "mean": interval["mean"], "ci95": interval["ci95"],
            "std": interval["std"], "p": paired_t_pvalue(differences), "sign": sign_test(differences),
            "power": paired_t_power(POWER_EFFECT, interval["std"], len(seeds), LEVEL)}


def analyse(results: dict) -> dict:
    """Every number the tables show: per regime and arm the success over seeds, the held-out metrics and the
    gradient scale; the primary comparisons with Holm-adjusted p-values; the secondary ones against MSE."""
    rates = success_by_seed(results)
    primary, secondary = [], []
    for regime in results["regimes"]:
        arms = rates.get(regime, {})
        for treatment, reference in results["primary"]:
            if treatment in arms and reference in arms and (found := compare(arms[treatment], arms[reference])):
                primary.append({"regime": regime, "treatment": treatment, "reference": reference, **found})
        pairs = {(t, r) for t, r in results["primary"]}
        if "mse" in arms:
            for arm in results["arms"]:
                if (arm != "mse" and arm in arms and (arm, "mse") not in pairs
                        and (found := compare(arms[arm], arms["mse"]))):
                    secondary.append({"regime": regime, "treatment": arm, "reference": "mse", **found})
    for comparison, adjusted in zip(primary, holm([c["p"] for c in primary])):
        comparison["p_holm"] = adjusted
    return {"rates": rates, "primary": primary, "secondary": secondary, "arms": _arm_summaries(results, rates)}


def _arm_summaries(results: dict, rates: dict) -> dict[tuple[str, str], dict]:
    """{(regime, arm): success over seeds, held-out means, gradient scales}."""
    summaries = {}
    for regime in results["regimes"]:
        for arm in results["arms"]:
            runs = [run for run in results["runs"] if run["regime"] == regime and run["arm"] == arm]
            if not runs:
                continue
            held_out = {key: t_interval([run["held_out"][key] for run in runs if key in run["held_out"]])["mean"]
                        for key in ("val_mse", "val_entropy") if any(key in run["held_out"] for run in runs)}
            scales = [run["gradient_scale"] for run in runs if run["gradient_scale"] is not None]
            summaries[(regime, arm)] = {"success": t_interval(list(rates[regime][arm].values())),
                                        "held_out": held_out, "gradient_scales": scales,
                                        "episodes": sum(sum(run["task_trials"]) for run in runs)}
    return summaries


def verdict(comparison: dict) -> str:
    """The plan's reading of a primary comparison: helps / hurts when Holm's p < 0.05, else no difference shown;
    noted where the sign test disagrees."""
    if math.isnan(comparison["p_holm"]):
        return "one seed: no test"
    if comparison["p_holm"] < LEVEL:
        said = "**helps**" if comparison["mean"] > 0 else "**hurts**"
    else:
        said = "no difference shown"
    if (comparison["sign"]["p"] < LEVEL) != (comparison["p_holm"] < LEVEL):
        said += f" (sign test p = {comparison['sign']['p']:.3g} disagrees)"
    return said


def _points(value: float) -> str:
    return "–" if math.isnan(value) else f"{100 * value:+.1f}"


def _percent(value: float) -> str:
    return "–" if math.isnan(value) else f"{100 * value:.1f}"


def _interval(interval: list[float], signed: bool = False) -> str:
    low, high = interval
    if math.isnan(low):
        return "–"
    return f"{100 * low:+.1f} to {100 * high:+.1f}" if signed else f"{100 * low:.1f} to {100 * high:.1f}"


def _p(value: float) -> str:
    return "–" if math.isnan(value) else f"{value:.3g}"


def _sign(sign: dict) -> str:
    return f"{sign['positive']}/{sign['negative']}/{sign['ties']}, p = {sign['p']:.3g}"


def _comparison_rows(comparisons: list[dict], corrected: bool) -> list[str]:
    header = ("| regime | comparison | seeds | Δ (points) | Δ 95% CI | p (paired t) | "
              + ("p (Holm) | " if corrected else "") + "sign test (+/−/0) | power, 10 points |"
              + (" verdict |" if corrected else ""))
    lines = [header, "|---|---|---:|---:|---:|---:|" + ("---:|" if corrected else "") + "---:|---:|"
             + ("---|" if corrected else "")]
    for c in comparisons:
        lines.append(f"| {c['regime']} | {c['treatment']} − {c['reference']} | {len(c['seeds'])} | "
                     f"{_points(c['mean'])} | {_interval(c['ci95'], signed=True)} | {_p(c['p'])} | "
                     + (f"{_p(c['p_holm'])} | " if corrected else "")
                     + f"{_sign(c['sign'])} | {_p(c['power'])} |" + (f" {verdict(c)} |" if corrected else ""))
    return lines


def markdown(results: dict, analysis: dict, figures: list[tuple[str, str]]) -> str:
    """The tables of a study as markdown (deterministic: the same results give the same text)."""
    commits = sorted({run["commit"] for run in results["runs"]})
    lines = [
        f"# Results: {', '.join(results['arms'])} on {results['suite']}",
        "",
        "Generated by `python -m mee_jax.study.tables` from "
        + ", ".join(f"`{source['file']}`" for source in results["sources"])
        + f" ({len(results['runs'])} runs); do not edit by hand.",
        "",
        "Trained by commit" + ("s " if len(commits) > 1 else " ") + ", ".join(f"`{c}`" for c in commits) + ".",
        "",
        "Commands:",
        "",
        *[f"    {source['command']}" for source in results["sources"]],
        "",
        f"Success: the share of the fixed initial states solved, {results['trials']} per task"
        + ("" if results["eval_seed"] is None else f" (initial-state seed {results['eval_seed']})")
        + ". Δ: per-seed difference of success (paired by seed), in points, with its Student-t 95% interval; "
        "p: two-sided paired t-test; Holm: adjusted over the primary comparisons of every regime; sign test: "
        "seeds better/worse/tied and its exact two-sided p; power: of the paired t-test at 0.05 for a 10-point "
        "difference, from the observed SD of the differences. Plan and reading of a verdict: "
        "docs/study_plan.md.",
        "",
        "## Primary comparisons (Holm-corrected)",
        "",
    ]
    lines += (_comparison_rows(analysis["primary"], corrected=True) if analysis["primary"]
              else ["No primary comparison has a shared seed yet."])
    powers = [c["power"] for c in analysis["primary"] if not math.isnan(c["power"])]
    if powers:
        lines += ["", (f"Median power for a 10-point difference over the primary comparisons: "
                      f"{float(np.median(powers)):.2f} (the plan's stopping rule adds seeds once below 0.8).")]
    lines += ["", "## Success per arm", "",
              ("| regime | arm | seeds | episodes | success over seeds | 95% CI | held-out MSE | held-out H₂ (σ=0.5) | "
               "gradient scale r (min–max) |"), "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for (regime, arm), summary in analysis["arms"].items():
        scales = summary["gradient_scales"]
        scale = f"{sum(scales) / len(scales):.2f} ({min(scales):.2f}–{max(scales):.2f})" if scales else "–"
        held = summary["held_out"]
        mse = f"{held['val_mse']:.4f}" if "val_mse" in held else "–"
        entropy = f"{held['val_entropy']:.2f}" if "val_entropy" in held else "–"
        lines.append(f"| {regime} | {arm} | {summary['success']['n']} | {summary['episodes']} | "
                     f"{_percent(summary['success']['mean'])} | {_interval(summary['success']['ci95'])} | "
                     f"{mse} | {entropy} | {scale} |")
    if analysis["secondary"]:
        lines += ["", "## Secondary comparisons against MSE (uncorrected)", ""]
        lines += _comparison_rows(analysis["secondary"], corrected=False)
    lines += ["", "## Per seed (success, %)", ""]
    for regime, arms in analysis["rates"].items():
        seeds = sorted({seed for by_seed in arms.values() for seed in by_seed})
        lines += [f"Regime `{regime}`:", "", "| arm | " + " | ".join(f"seed {s}" for s in seeds) + " |",
                  "|---|" + "---:|" * len(seeds)]
        for arm in results["arms"]:
            if arm in arms:
                lines.append(f"| {arm} | " + " | ".join(_percent(arms[arm].get(s, math.nan)) for s in seeds) + " |")
        lines.append("")
    if figures:
        lines += ["## Figures", ""]
        for caption, name in figures:
            lines += [f"**{caption}**", "", f"![{caption}]({name})", ""]
    return "\n".join(lines).rstrip() + "\n"


def figure_plan(results: dict, analysis: dict) -> list[tuple[str, str, str, dict, str]]:
    """The figures the results allow, without drawing them: (caption, file name, plot function of
    :mod:`mee_jax.study.figures`, its data, its title) for the forest plot of paired differences against MSE,
    success against α, the gradient scales and the held-out errors per seed."""
    plan = []
    against_mse: dict[str, dict[str, tuple[float, float, float]]] = {}
    for comparison in analysis["primary"] + analysis["secondary"]:
        if comparison["reference"] == "mse":
            low, high = comparison["ci95"]
            against_mse.setdefault(comparison["regime"], {})[comparison["treatment"]] = (comparison["mean"], low, high)
    if against_mse:
        plan.append(("Paired differences of success against MSE per regime (t 95% intervals)", "forest.png",
                     "plot_forest", against_mse, "success − MSE's, paired by seed (points; mean and t 95% interval)"))
    by_alpha = _success_by_alpha(results, analysis)
    if by_alpha:
        plan.append(("Success against the regulariser's weight α (MSE at α = 0)", "success_vs_alpha.png",
                     "plot_success_against_alpha", by_alpha, "success against α (mean over seeds, t 95% interval)"))
    scales: dict[str, dict[int, float]] = {}
    for run in results["runs"]:
        if run["gradient_scale"] is not None:
            scales.setdefault(f"{run['regime']} / {run['arm']}", {})[run["seed"]] = run["gradient_scale"]
    if scales:
        plan.append(("Gradient-norm ratio r at the switch step of each MSE-at-T-MEE's-scale run", "gradient_scale.png",
                     "plot_gradient_scales", scales, "r = ‖∇(MSE + α·T-MEE)‖ / ‖∇MSE‖ at the switch step, per seed"))
    held_out: dict[str, dict[str, dict[str, list[float]]]] = {}
    for key, label in (("val_mse", "held-out MSE"), ("val_entropy", "held-out H₂ (σ = 0.5)")):
        for run in results["runs"]:
            if key in run["held_out"]:
                by_arm = held_out.setdefault(label, {}).setdefault(run["regime"], {})
                by_arm.setdefault(run["arm"], []).append(run["held_out"][key])
    if held_out:
        plan.append(("Held-out error of every run (a dot per seed, a bar at the arm's mean)", "held_out.png",
                     "plot_held_out_by_seed", held_out, "held-out action error per run"))
    return plan


def draw_figures(results: dict, analysis: dict, directory: pathlib.Path) -> list[tuple[str, str]]:
    """Draws the figures of :func:`figure_plan` into ``directory``; returns their (caption, file name)."""
    from mee_jax.study import figures

    made = []
    for caption, name, function, data, title in figure_plan(results, analysis):
        getattr(figures, function)(data, directory / name, title=title)
        made.append((caption, name))
    return made


def _success_by_alpha(results: dict, analysis: dict) -> dict[str, dict[float, tuple[float, float, float]]]:
    """{"regime / loss": {α: (mean, low, high)}} for every regime and regulariser with arms at ≥ 2 values of α
    (other settings equal), MSE at α = 0."""
    base_alpha = results["base_config"]["objective"]["alpha"]
    series: dict[str, dict[float, tuple[float, float, float]]] = {}
    for (regime, arm), summary in analysis["arms"].items():
        run = next(r for r in results["runs"] if r["regime"] == regime and r["arm"] == arm)
        # What the arm changes beyond its regime and seed: its flags that the MSE arm's run of that seed lacks.
        reference = next((r["config"] for r in results["runs"]
                          if r["regime"] == regime and r["arm"] == "mse" and r["seed"] == run["seed"]), {})
        config = {k: v for k, v in run["config"].items() if k == "objective.loss" or reference.get(k) != v}
        loss = config.pop("objective.loss", results["base_config"]["objective"]["loss"])
        alpha = config.pop("objective.alpha", base_alpha)
        if loss == "mse" or config:  # only arms that differ from MSE in the loss and α alone
            continue
        mean, (low, high) = summary["success"]["mean"], summary["success"]["ci95"]
        series.setdefault(f"{regime} / {loss}", {})[alpha] = (mean, low, high)
    series = {name: points for name, points in series.items() if len(points) >= 2}
    for name in series:
        regime = name.split(" / ")[0]
        if (regime, "mse") in analysis["arms"]:
            summary = analysis["arms"][(regime, "mse")]["success"]
            series[name][0.0] = (summary["mean"], *summary["ci95"])
    return series


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m mee_jax.study.tables", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", type=pathlib.Path, help="results directory holding study*.json")
    parser.add_argument("--no-figures", action="store_true", help="write the tables only")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; fail if DIR/tables.md differs from what the results give")
    parser.add_argument("--counts", action="store_true",
                        help="print the finished runs per regime, arm and commit, and nothing of their outcomes "
                             "(a pre-registered study's progress before its analysis)")
    parser.add_argument("--power", action="store_true",
                        help="print the stopping rule's check (each primary comparison's pairs and power for a "
                             "10-point difference, their median, the decision) and no difference or p-value")
    return parser


def run_counts(results: dict) -> str:
    """A markdown table of the merged ``results``' runs per regime and arm, with the commits that made them; it
    reads no outcome."""
    arms = results["arms"]
    lines = ["| regime | " + " | ".join(arms) + " | runs | commits |", "|---" * (len(arms) + 3) + "|"]
    for regime in results["regimes"]:
        runs = [run for run in results["runs"] if run["regime"] == regime]
        counts = [sum(run["arm"] == arm for run in runs) for arm in arms]
        commits = sorted({run["commit"][:7] for run in runs})
        lines.append(f"| {regime} | " + " | ".join(map(str, counts)) + f" | {len(runs)} | {', '.join(commits)} |")
    return "\n".join(lines)


def stopping_rule(results: dict) -> str:
    """The plan's §5 check (docs/study_plan.md): per primary comparison its pairs and the achieved power of a
    two-sided paired t-test for a 10-point difference, their median, and the rule's decision. It shows no
    difference, interval or p-value, so it can be read before the analysis it decides on."""
    rates = success_by_seed(results)
    lines = ["| regime | comparison | pairs | power, 10 points |", "|---|---|---:|---:|"]
    powers = []
    for regime in results["regimes"]:
        arms = rates.get(regime, {})
        for treatment, reference in results["primary"]:
            comparison = compare(arms.get(treatment, {}), arms.get(reference, {}))  # its outcome is not shown
            pairs, power = (len(comparison["seeds"]), comparison["power"]) if comparison else (0, math.nan)
            if not math.isnan(power):
                powers.append(power)
            lines.append(f"| {regime} | {treatment} − {reference} | {pairs} | {_p(power)} |")
    if not powers:
        return "\n".join(lines + ["", "No primary comparison has two pairs yet."])
    median = float(np.median(powers))
    decision = (f"below {POWER_TARGET}: add 5 seeds to every arm and regime, once (§5)" if median < POWER_TARGET
                else f"at least {POWER_TARGET}: no seeds are added (§5)")
    return "\n".join(lines + ["", f"Median power over {len(powers)} primary comparisons: {median:.2f}, {decision}."])


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        results = merge_results(results_files(args.directory))
    except (ValueError, OSError, KeyError) as error:
        sys.exit(f"mee_jax.study.tables: error: {error}")
    if args.counts:
        print(run_counts(results))
        return
    if args.power:
        print(stopping_rule(results))
        return
    analysis = analyse(results)
    target = args.directory / TABLES_FILE
    if args.check:
        captions = [] if args.no_figures else [(plan[0], plan[1]) for plan in figure_plan(results, analysis)]
        if not target.exists() or target.read_text() != markdown(results, analysis, captions):
            sys.exit(f"mee_jax.study.tables: {target} is not what the results give; regenerate it")
        return
    made = [] if args.no_figures else draw_figures(results, analysis, args.directory)
    target.write_text(markdown(results, analysis, made))
    print(f"{target}: {len(results['runs'])} runs, {len(analysis['primary'])} primary comparisons")


if __name__ == "__main__":
    main()
