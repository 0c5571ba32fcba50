"""Success against training steps: every saved checkpoint of a run evaluated on the same initial states.

    python -m mee_jax.evaluation.curve RUN_DIR [--trials 5] [--seed 0] [--steps 5000,10000] [--out DIR]

Writes ``curve.json`` (one row per checkpoint step: successes, trials, rate, Wilson 95% interval, and the
held-out action MSE logged nearest that step) and ``curve.png`` (the rate with its interval against the step)
into ``--out`` (default: the run directory). Steps already in an existing ``curve.json`` are not evaluated again,
so an interrupted curve continues where it stopped. Keep enough checkpoints for a curve:
``train.py --checkpoint-every N --keep-checkpoints M``.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from mee_jax.evaluation.report import evaluate_run
from mee_jax.training import checkpoint
from mee_jax.training.metrics import pyplot, read_metrics, save_figure


def _held_out_mse_near(rows: list[dict], step: int) -> float | None:
    """The ``val_mse`` logged at the step closest to checkpoint ``step`` (rows count steps from 0)."""
    logged = [row for row in rows if "val_mse" in row]
    if not logged:
        return None
    return min(logged, key=lambda row: abs(row["step"] + 1 - step))["val_mse"]


def success_curve(run_dir: str | pathlib.Path, *, suite: str, trials: int, seed: int,
                  out_dir: str | pathlib.Path, steps: list[int] | None = None) -> list[dict]:
    """Evaluates each checkpoint of ``run_dir`` (or those of ``steps``) not yet in ``out_dir/curve.json``;
    returns the rows of these ``trials`` and ``seed``, by step."""
    run_dir, out_dir = pathlib.Path(run_dir), pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "curve.json"
    rows = json.loads(path.read_text())["rows"] if path.exists() else []
    done = {(row["step"], row["trials"], row["seed"]) for row in rows}
    metrics_path = run_dir / "metrics.jsonl"
    metrics = read_metrics(metrics_path) if metrics_path.exists() else []
    saved = sorted(checkpoint.manager(run_dir).all_steps())
    missing = sorted(set(steps or ()) - set(saved))
    if missing:
        raise ValueError(f"{run_dir} has no checkpoint of step(s) {missing}; it has {saved}")
    for step in steps or saved:
        if (step, trials, seed) in done:
            continue
        report = evaluate_run(run_dir, suites=[suite], trials=trials, seed=seed, step=step)
        result = report["suites"][suite]
        successes = sum(task["successes"] for task in result["tasks"])
        episodes = sum(task["trials"] for task in result["tasks"])
        rows.append({"step": step, "suite": suite, "seed": seed, "trials": trials,
                     "episodes": episodes, "successes": successes,
                     "success_rate": result["success_rate"], "ci95": result["ci95"],
                     "val_mse": _held_out_mse_near(metrics, step)})
        rows.sort(key=lambda row: row["step"])
        path.write_text(json.dumps({"run_dir": str(run_dir), "rows": rows}, indent=2) + "\n")  # after each step
        print(f"step {step}: {successes}/{episodes} "
              f"({result['success_rate']:.0%}, 95% CI {result['ci95'][0]:.0%}-{result['ci95'][1]:.0%})", flush=True)
    return [row for row in rows if row["trials"] == trials and row["seed"] == seed]


def plot_curve(rows: list[dict], out: str | pathlib.Path, title: str = "") -> pathlib.Path:
    """Success rate (with its 95% interval) against the training step, and the held-out MSE beside it."""
    plt = pyplot()
    steps = [row["step"] for row in rows]
    rates = [row["success_rate"] for row in rows]
    low = [row["success_rate"] - row["ci95"][0] for row in rows]
    high = [row["ci95"][1] - row["success_rate"] for row in rows]
    figure, success_axis = plt.subplots(figsize=(6, 3.5))
    success_axis.errorbar(steps, rates, yerr=[low, high], marker="o", capsize=3, label="success (95% CI)")
    success_axis.set(xlabel="training step", ylabel="success rate", ylim=(0, 1), title=title)
    held_out = [(row["step"], row["val_mse"]) for row in rows if row["val_mse"] is not None]
    if held_out:
        mse_axis = success_axis.twinx()
        mse_axis.plot(*zip(*held_out), color="tab:gray", linestyle="--", label="held-out MSE")
        mse_axis.set_ylabel("held-out action MSE (normalised)")
        mse_axis.legend(loc="upper right")
    success_axis.legend(loc="upper left")
    return save_figure(figure, out, dpi=120)


def main(argv: list[str] | None = None) -> None:
    from mee_jax import platform
    from mee_jax.data.cache import cache_dir

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir")
    parser.add_argument("--suite", default=None, help="default: the run's suite")
    parser.add_argument("--trials", type=int, default=5, help="initial states per task (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="initial-state seed (0 = the fixed evaluation set)")
    parser.add_argument("--steps", default=None, help="comma-separated checkpoint steps (default: all saved)")
    parser.add_argument("--out", default=None, help="output directory (default: the run directory)")
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    platform.configure(compilation_cache=cache_dir() / "xla")
    _, meta = checkpoint.restore_meta(args.run_dir)
    suite = args.suite or meta["config"]["suite"]
    out_dir = pathlib.Path(args.out or args.run_dir)
    steps = sorted(int(step) for step in args.steps.split(",")) if args.steps else None
    rows = success_curve(args.run_dir, suite=suite, trials=args.trials, seed=args.seed, out_dir=out_dir, steps=steps)
    print(f"plot: {plot_curve(rows, out_dir / 'curve.png', title=f'{pathlib.Path(args.run_dir).name} on {suite}')}")


if __name__ == "__main__":
    main()
