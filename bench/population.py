"""Population training and evaluation against separate runs, side by side in one run of this script.

    python bench/population.py --sizes 1,4,16,64 --separate 1,4,16 --steps 300 --out bench/results/population_cpu.md
    python bench/population.py --sizes 16 --separate 16 --eval-members 16 --eval-trials 50 --dataset-dir demo

Training: for each P in ``--sizes``, one fresh ``train.py --population-seeds 0-(P-1)`` process of the demo preset
for ``--steps`` steps (its wall time includes the process start, the data, the compile and the checkpoints);
for each P in ``--separate``, P ``train.py`` processes of one seed each started together and sharing the machine.
Reported: wall time, member-steps per second over the wall time, and the steady rate (the median of the logged
windows after the first, which holds the compile).

Evaluation (``--eval-members``, a real suite dataset only): the trained members of the largest population,
evaluated as one (``mee_jax.evaluation.population``) in a fresh process, against the scripted expert's rollout of
the same members × tasks × trials episodes in one batch, compile included in both; and by how many episodes a
member's per-task successes differ from that member evaluated alone on the same states (``--eval-alone``
members; a lower bound on the episodes whose outcome flips).

``--dataset-dir synthetic`` (the default) trains on a synthetic low-dimensional dataset with the demo dataset's
shapes (10 tasks, 20 episodes each, 120 steps): training throughput does not depend on what the numbers are, and
it needs no simulation. ``--dataset-dir demo`` builds (once) and uses the demo preset's Spatial dataset.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def synthetic_dataset(root: pathlib.Path) -> pathlib.Path:
    """A low-dimensional dataset of the demo's shapes (object state, proprioception, 7-D actions) written once."""
    from mee_jax.data.loader import save_dataset_statistics
    from mee_jax.data.rlds import write_dataset
    from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode

    marker = root / "synthetic_bench" / "done"
    if marker.exists():
        return pathlib.Path(marker.read_text())
    episodes = [synthetic_episode(index, num_steps=120, image_size=0, task_id=index % 10,
                                  split="validation" if index % 10 == 9 and index >= 180 else "train")
                for index in range(200)]
    directory = write_dataset(episodes, root=root, name="synthetic_bench", image_size=0,
                              object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(directory, [episode for episode in episodes if episode.split == "train"])
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(str(directory))
    return directory


def demo_dataset() -> pathlib.Path:
    from mee_jax.training.config import PRESETS
    from mee_jax.training.loop import dataset_dir_for

    return dataset_dir_for(PRESETS["demo"])


def train_flags(dataset_dir: pathlib.Path, steps: int) -> list[str]:
    """The demo preset for ``steps`` steps, no validation, one checkpoint at the end, no evaluation."""
    return ["--dataset-dir", str(dataset_dir), "--steps", str(steps), "--log-every", str(max(1, steps // 6)),
            "--validate-every", "0", "--checkpoint-every", str(steps), "--eval-trials", "0"]


def run_processes(commands: list[list[str]], env: dict) -> float:
    """Starts every command at once; the wall time until the last one exits (refuses a failed one)."""
    began = time.perf_counter()
    processes = [subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True) for command in commands]
    for process in processes:
        _, errors = process.communicate()
        if process.returncode != 0:
            raise RuntimeError(f"{' '.join(commands[0][:4])}... failed ({process.returncode}): {errors[-2000:]}")
    return time.perf_counter() - began


def steady_steps_per_s(run_dir: pathlib.Path, batch_size: int) -> float:
    """Median logged steps/s of a run after its first logged window (which holds the compile)."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    rates = [row["examples_per_s"] / batch_size for row in rows if "examples_per_s" in row][1:]
    return statistics.median(rates) if rates else float("nan")


def load_average() -> str:
    return " ".join(f"{value:.1f}" for value in os.getloadavg())


def bench_training(args, dataset_dir: pathlib.Path, work: pathlib.Path, env: dict) -> list[dict]:
    from mee_jax.training.config import PRESETS

    batch = PRESETS["demo"].batch_size
    rows = []
    for size in sorted(set(args.sizes) | set(args.separate)):
        row = {"members": size}
        if size in args.sizes:
            workdir = work / f"population{size}"
            command = [sys.executable, "train.py", "--population-seeds", f"0-{size - 1}", "--workdir", str(workdir),
                       *train_flags(dataset_dir, args.steps)]
            row["population_s"] = run_processes([command], env)
            member = min(workdir.iterdir())
            row["population_steady"] = size * steady_steps_per_s(member, batch)
            print(f"population of {size}: {row['population_s']:.0f} s (load {load_average()})", flush=True)
        if size in args.separate:
            commands = [[sys.executable, "train.py", "--seed", str(seed), "--workdir", str(work / f"alone{size}_{seed}"),
                         *train_flags(dataset_dir, args.steps)] for seed in range(size)]
            row["separate_s"] = run_processes(commands, env)
            print(f"{size} separate runs: {row['separate_s']:.0f} s (load {load_average()})", flush=True)
        rows.append(row)
    return rows


def bench_evaluation(args, work: pathlib.Path, env: dict) -> dict:
    """Wall times (fresh processes, compile included) of the population's evaluation and of the expert's rollout
    of as many episodes, and the outcome flips against members evaluated alone."""
    members = sorted((work / f"population{args.eval_members}").iterdir())
    script = (
        "import json, sys, time; from mee_jax import platform; platform.configure(); t = time.perf_counter(); "
        "from mee_jax.evaluation.population import evaluate_population; "
        f"reports = evaluate_population({[str(m) for m in members]!r}, suites=['spatial'], trials={args.eval_trials}, "
        f"physics={args.physics!r}); "
        "json.dump({'seconds': time.perf_counter() - t, 'reports': reports}, open(sys.argv[1], 'w'))"
    )
    result_path = work / "population_eval.json"
    wall = run_processes([[sys.executable, "-c", script, str(result_path)]], env)
    population = json.loads(result_path.read_text())
    expert_script = (
        "import json, sys, time; from mee_jax import platform; platform.configure(); t = time.perf_counter(); "
        "import jax, jax.numpy as jnp, envs; from envs import evaluate, experts, physics; "
        "from envs.rollout import spread_over_devices; "
        f"engine = physics.resolve({args.physics!r}); "
        "env = envs.make('spatial', image_size=32, render=False); "
        f"states = evaluate.initial_state_batch(env, {args.eval_trials}, physics=engine); "
        f"states = jax.tree.map(lambda x: jnp.concatenate([x] * {len(members)}), states); "
        "states = spread_over_devices(states) if engine == 'mjx' else states; "
        "result = physics.rollout_function(engine)(env, experts.expert_policy(env), states, env.max_steps, "
        "jax.random.PRNGKey(0)); "
        "json.dump({'seconds': time.perf_counter() - t, 'success': float(result.success.mean())}, "
        "open(sys.argv[1], 'w'))"
    )
    expert_path = work / "expert_eval.json"
    expert_wall = run_processes([[sys.executable, "-c", expert_script, str(expert_path)]], env)
    expert = json.loads(expert_path.read_text())
    flips, episodes = 0, 0
    from mee_jax.evaluation.report import evaluate_run

    for index, member in enumerate(members[: args.eval_alone]):
        alone = evaluate_run(member, suites=["spatial"], trials=args.eval_trials, physics=args.physics)
        together = population["reports"][index]["suites"]["spatial"]["tasks"]
        for task_alone, task_together in zip(alone["suites"]["spatial"]["tasks"], together):
            flips += abs(task_alone["successes"] - task_together["successes"])
            episodes += task_alone["trials"]
    from envs.physics import resolve

    return {"members": len(members), "trials": args.eval_trials, "physics": resolve(args.physics),
            "population_wall_s": wall,
            "population_s": population["seconds"], "expert_wall_s": expert_wall, "expert_s": expert["seconds"],
            "success": [r["average"] for r in population["reports"]], "flips": flips, "flip_episodes": episodes}


def table(rows: list[dict], args, started_load: str, evaluation: dict | None) -> str:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                            check=True).stdout.strip()
    base = next((row for row in rows if row["members"] == 1), None)
    lines = [
        "# Population training and evaluation against separate runs",
        "",
        (f"`python bench/population.py {' '.join(sys.argv[1:])}` at commit {commit}, on {args.machine}; "
         f"load average (1, 5, 15 min) {started_load} at the start, {load_average()} at the end. "
         f"Demo preset, {args.steps} steps per member, dataset: {args.dataset_dir}. Every wall time is a fresh "
         "process (start, data, compile, checkpoints included); separate runs are started together."),
        "",
        ("| P | population wall (s) | vs P = 1 | member-steps/s (wall) | steady member-steps/s | "
         "P separate runs wall (s) | member-steps/s (wall) | population speed-up |"),
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        size, cells = row["members"], []
        population, separate = row.get("population_s"), row.get("separate_s")
        cells.append(f"{population:.0f}" if population else "–")
        cells.append(f"{population / base['population_s']:.2f}×" if population and base and
                     base.get("population_s") else "–")
        cells.append(f"{size * args.steps / population:.1f}" if population else "–")
        cells.append(f"{row['population_steady']:.0f}" if population else "–")
        cells.append(f"{separate:.0f}" if separate else "–")
        cells.append(f"{size * args.steps / separate:.1f}" if separate else "–")
        cells.append(f"{separate / population:.1f}×" if separate and population else "–")
        lines.append(f"| {size} | " + " | ".join(cells) + " |")
    if evaluation:
        e = evaluation
        episodes = e["members"] * e["trials"] * 10
        lines += [
            "",
            (f"Evaluation ({e['physics']} physics): {e['members']} members × 10 tasks × {e['trials']} trials = "
             f"{episodes} Spatial episodes in one rollout: {e['population_wall_s']:.0f} s (process), {e['population_s']:.0f} s after the start; "
             f"the expert's rollout of the same {episodes} episodes: {e['expert_wall_s']:.0f} s "
             f"({e['expert_s']:.0f} s); ratio {e['population_wall_s'] / e['expert_wall_s']:.2f}. Members evaluated "
             f"alone as well: their per-task success counts differ by {e['flips']} episodes in all, of "
             f"{e['flip_episodes']} (a lower bound on the episodes whose outcome flips)."),
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1,4,16,64", help="population sizes P (comma-separated)")
    parser.add_argument("--separate", default="1,4", help="P of the separate-process comparison")
    parser.add_argument("--steps", type=int, default=300, help="training steps per member")
    parser.add_argument("--dataset-dir", default="synthetic", help="synthetic, demo, or a dataset directory")
    parser.add_argument("--eval-members", type=int, default=0, help="evaluate this population's members (0: no)")
    parser.add_argument("--eval-trials", type=int, default=50)
    parser.add_argument("--eval-alone", type=int, default=2, help="members also evaluated alone, for the flips")
    parser.add_argument("--physics", choices=("mjx", "c"), default=None,
                        help="the evaluation's physics engine (default: c on a CPU, mjx on an accelerator)")
    parser.add_argument("--machine", default="2-core CPU, shared", help="what the figures were measured on")
    parser.add_argument("--out", default=None, help="write the markdown table here")
    args = parser.parse_args()
    args.sizes = [int(p) for p in args.sizes.split(",") if p]
    args.separate = [int(p) for p in args.separate.split(",") if p]
    from mee_jax import platform
    from mee_jax.data.cache import cache_dir

    platform.configure()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    started_load = load_average()
    if args.dataset_dir == "synthetic":
        dataset_dir = synthetic_dataset(cache_dir() / "datasets")
    elif args.dataset_dir == "demo":
        dataset_dir = demo_dataset()
    else:
        dataset_dir = pathlib.Path(args.dataset_dir)
    if args.eval_members and args.eval_members not in args.sizes:
        parser.error(f"--eval-members {args.eval_members} must be one of --sizes")
    if args.eval_members and args.dataset_dir == "synthetic":
        parser.error("--eval-members needs a suite's dataset (--dataset-dir demo): synthetic members fit no suite")
    work = pathlib.Path(tempfile.mkdtemp(prefix="population_bench_", dir=cache_dir()))
    try:
        rows = bench_training(args, dataset_dir, work, env)
        evaluation = bench_evaluation(args, work, env) if args.eval_members else None
    finally:
        keep = os.environ.get("POPULATION_BENCH_KEEP")
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    text = table(rows, args, started_load, evaluation)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
