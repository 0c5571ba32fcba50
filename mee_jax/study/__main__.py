"""``python -m mee_jax.study``: train and evaluate objectives × regimes × seeds, then write the report.

    python -m mee_jax.study --out studies/spatial --objectives mse tmee --seeds 5 \\
        --regimes standard action_noise=cauchy action_noise=impulse few_shot=0.2 imbalance=10

    # the σ × α sensitivity grid of T-MEE against MSE, 3 seeds, 6,000 steps per run
    python -m mee_jax.study --out studies/grid --objectives mse "tmee:alpha=0.1|1:sigma=0.25|0.5|1" --seeds 3 \\
        --set steps=6000

Started again with the same flags, a study skips the runs it finished and resumes an interrupted one. Writes
``OUT/study.json``, ``OUT/study.md`` (tables, figures linked), ``OUT/*.png`` and ``OUT/runs/<regime>/<arm>/seed<N>/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import shlex
import sys

from mee_jax import watchdog
from mee_jax.study import spec as study_spec
from mee_jax.study.spec import StudySpecError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m mee_jax.study", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="study directory (created; reused to resume)")
    parser.add_argument("--preset", default="demo", help="train.py preset every run starts from (default demo)")
    parser.add_argument("--set", dest="assignments", action="append", default=[], metavar="FIELD=VALUE",
                        help="a config field (dotted name, as train.py's flag) for every run, e.g. --set steps=6000 "
                             "--set objective.sigma=1 (repeatable)")
    parser.add_argument("--objectives", nargs="+", default=["mse", "tmee"],
                        help="objective tokens: loss[:field=v1|v2...], fields alpha, sigma, sigma_w, granularity, "
                             "warmup_fraction (default: mse tmee)")
    parser.add_argument("--regimes", nargs="+", default=["standard"],
                        help="regime tokens: standard, few_shot=R, imbalance=M, action_noise=cauchy|impulse, "
                             "image_noise=gaussian|salt_and_pepper|motion_blur, joined with + (default standard)")
    parser.add_argument("--seeds", default="3", help="a count (0..N-1), a comma-separated list or a range A-B (default 3)")
    parser.add_argument("--vary-data-seed", action="store_true",
                        help="draw the regime's data (few-shot picks, noise) with each run's seed, not data seed 0")
    parser.add_argument("--trials", type=int, default=50, help="evaluation initial states per task (default 50)")
    parser.add_argument("--eval-seed", type=int, default=None, help="initial-state seed (default: the fixed set)")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once, each in its own process (default 1)")
    parser.add_argument("--population-size", type=int, default=16,
                        help="cells trained and evaluated together as one program, at most (same preset, policy, "
                             "dataset and loss kind; MSE joins any kind); 1: every run alone (default 16)")
    finished = parser.add_mutually_exclusive_group()
    finished.add_argument("--report-only", action="store_true", help="rewrite the report from the finished runs")
    finished.add_argument("--results-only", action="store_true",
                          help="write OUT/results.json of the finished runs and nothing else (no statistics): "
                               "the raw data of a study still running, to publish before its analysis")
    parser.add_argument("--finished-in", nargs="+", default=[], metavar="RESULTS_JSON",
                        help="results files (another directory's results.json) of this same study: the runs "
                             "they hold are skipped here, and python -m mee_jax.study.tables merges both")
    watchdog.add_timeout_flag(parser)
    parser.add_argument("--primary", nargs="+", default=None, metavar="TREATMENT:REFERENCE",
                        help="the plan's primary comparisons, arm names, Holm-corrected together by "
                             "python -m mee_jax.study.tables (default: every objective against mse)")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    from mee_jax import platform
    from mee_jax.data.cache import cache_dir

    compilation_cache = cache_dir() / "xla"
    platform.configure(compilation_cache=compilation_cache)
    from mee_jax.study.files import RUNS_DIR
    from mee_jax.study.report import write_report
    from mee_jax.study.results import RESULTS_FILE, check_primary, finished_elsewhere, write_results
    from mee_jax.study.runner import run_study

    try:
        spec = study_spec.StudySpec(
            base=study_spec.base_config(args.preset, args.assignments),
            arms=study_spec.parse_objectives(args.objectives), regimes=study_spec.parse_regimes(args.regimes),
            seeds=study_spec.parse_seeds(args.seeds), vary_data_seed=args.vary_data_seed)
        if args.finished_in:
            elsewhere = finished_elsewhere(spec, [pathlib.Path(path) for path in args.finished_in],
                                           trials=args.trials, eval_seed=args.eval_seed)
            spec = dataclasses.replace(spec, finished_elsewhere=elsewhere)
            print(f"{len(elsewhere)} runs finished in {', '.join(args.finished_in)}: not run here", flush=True)
        primary = None if args.primary is None else [_comparison(text) for text in args.primary]
        if primary is not None:
            check_primary(spec, primary)
        recorded = {"primary": primary, "command": _command(argv if argv is not None else sys.argv[1:])}
        if args.report_only or args.results_only:
            runs = os.path.join(args.out, RUNS_DIR)
            flag = "--report-only" if args.report_only else "--results-only"
            if not os.path.isdir(runs):  # before a report file is written there
                raise StudySpecError(f"{flag}: {args.out} holds no study (no {runs}/): run the study "
                                     "there first, or pass the --out of one")
        if args.results_only:
            content = write_results(spec, pathlib.Path(args.out), trials=args.trials, eval_seed=args.eval_seed,
                                    **recorded)
            print(f"{len(content['runs'])} of {len(spec.runs())} runs finished; raw results: "
                  f"{os.path.join(args.out, RESULTS_FILE)}")
            return
        if args.report_only:
            study = write_report(spec, args.out, trials=args.trials, eval_seed=args.eval_seed, **recorded)
        else:
            study = run_study(spec, args.out, trials=args.trials, eval_seed=args.eval_seed, jobs=args.jobs,
                              compilation_cache=compilation_cache, population_size=args.population_size,
                              stall_timeout=args.stall_timeout, **recorded)
    except (StudySpecError, ValueError, OSError) as error:
        if os.environ.get("MEE_JAX_TRACEBACK"):
            raise
        sys.exit(f"mee_jax.study: error: {error}")
    print(f"{study['progress']}; report: {os.path.join(args.out, 'study.md')}")
    if study["failed"]:
        sys.exit(f"mee_jax.study: {len(study['failed'])} run(s) failed (listed in the report); the same command "
                 "retries them")


def _comparison(text: str) -> tuple[str, str]:
    """``tmee:mse`` -> ("tmee", "mse")."""
    treatment, colon, reference = text.partition(":")
    if not colon or not treatment or not reference:
        raise StudySpecError(f"--primary expects TREATMENT:REFERENCE arm names, got {text!r}")
    return treatment, reference


def _command(argv: list[str]) -> str:
    """The study's command line as the results record it, naming no machine's path: ``--out``'s directory as OUT,
    and any other absolute path (a ``--finished-in`` file) relative to the working directory, or by its file name
    where it lies outside it."""
    shown, hide_next = [], False
    for word in argv:
        shown.append("OUT" if hide_next else "--out=OUT" if word.startswith("--out=") else _portable(word))
        hide_next = word == "--out"
    return " ".join(["python -m mee_jax.study", *(shlex.quote(word) for word in shown)])


def _portable(word: str) -> str:
    """An absolute path as it reads from the working directory (its file name if outside); other words as they are."""
    if not os.path.isabs(word):
        return word
    path = pathlib.Path(word)
    try:
        return str(path.relative_to(pathlib.Path.cwd()))
    except ValueError:
        return path.name


if __name__ == "__main__":
    main()
