"""The study tool: its tokens, its statistics against hand-computed cases, its report from hand-made cells, early
refusal of a bad study, and a killed study that resumes to the same study.json."""

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mee_jax.data.regimes import DataRegime
from mee_jax.study.report import summarise
from mee_jax.study.spec import (
    StudySpec,
    StudySpecError,
    base_config,
    parse_objectives,
    parse_regimes,
    parse_seeds,
)
from mee_jax.study.statistics import paired_difference, t_interval
from mee_jax.training.config import PRESETS

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_objective_tokens_expand_alternatives_to_their_product():
    arms = parse_objectives(["mse", "tmee:alpha=0.1|1:sigma=0.25|0.5|1", "cw_tmee:granularity=chunk"])
    assert [arm.name for arm in arms] == [
        "mse", "tmee_alpha0.1_sigma0.25", "tmee_alpha0.1_sigma0.5", "tmee_alpha0.1_sigma1",
        "tmee_alpha1_sigma0.25", "tmee_alpha1_sigma0.5", "tmee_alpha1_sigma1", "cw_tmee_granularitychunk"]
    assert arms[5].overrides() == {"loss": "tmee", "alpha": 1.0, "sigma": 0.5}
    assert arms[0].is_baseline and not arms[1].is_baseline


def test_control_arm_tokens_set_the_base_loss_and_the_gradient_scale():
    arms = parse_objectives(["l1", "huber:huber_delta=0.1", "l1+tmee:alpha=1", "variance",
                             "tmee:match_gradient_scale=true"])
    assert [arm.name for arm in arms] == ["l1", "huber_delta0.1", "l1+tmee_alpha1", "variance",
                                          "tmee_match_gradient_scaleTrue"]
    spec = StudySpec(base=PRESETS["demo"], arms=arms, regimes=parse_regimes(["standard"]), seeds=(0,))
    objectives = {cell.arm.name: cell.config.objective for cell in spec.runs()}
    assert (objectives["l1"].base_loss, objectives["l1"].loss) == ("l1", "mse")
    assert (objectives["huber_delta0.1"].base_loss, objectives["huber_delta0.1"].huber_delta) == ("huber", 0.1)
    assert (objectives["l1+tmee_alpha1"].base_loss, objectives["l1+tmee_alpha1"].loss) == ("l1", "tmee")
    assert objectives["l1+tmee_alpha1"].alpha == 1.0 and objectives["variance"].loss == "variance"
    assert objectives["tmee_match_gradient_scaleTrue"].match_gradient_scale
    assert not any(arm.is_baseline for arm in arms)  # L1 alone is not the MSE baseline
    for token, named in (("mse+tmee", "mse\\+tmee"), ("l1+huber", "l1\\+huber"), ("huber:delta=1", "delta=1")):
        with pytest.raises(StudySpecError, match=named):
            parse_objectives([token])
    with pytest.raises(StudySpecError, match="match_gradient_scale needs a regulariser"):
        StudySpec(base=PRESETS["demo"], arms=parse_objectives(["l1:match_gradient_scale=true"]),
                  regimes=parse_regimes(["standard"]), seeds=(0,))


def test_regime_tokens_set_the_config_fields_of_every_cell():
    regimes = parse_regimes(["standard", "few_shot=0.2+action_noise=cauchy", "imbalance=10", "image_noise=gaussian"])
    base = dataclasses.replace(PRESETS["demo"], observation="rgb")  # image noise needs camera images
    spec = StudySpec(base=base, arms=parse_objectives(["mse", "tmee"]), regimes=regimes, seeds=(0, 3))
    cells = {cell.key: cell for cell in spec.runs()}
    assert len(cells) == 2 * 4 * 2
    few_shot = cells["few_shot=0.2+action_noise=cauchy/tmee/seed3"].config
    assert (few_shot.data.few_shot_fraction, few_shot.data.action_noise) == (0.2, "cauchy")
    assert (few_shot.seed, few_shot.objective.loss) == (3, "tmee")
    assert few_shot.data.seed == 0 and few_shot.eval_trials == 0  # the data stays fixed; the study evaluates
    standard = cells["standard/mse/seed0"].config
    assert standard.data == DataRegime() and standard.objective.loss == "mse"
    assert cells["imbalance=10/mse/seed0"].config.data.imbalance_minority_demos == 10
    assert cells["imbalance=10/mse/seed0"].regime.imbalanced
    assert cells["image_noise=gaussian/mse/seed0"].regime.image_noise == "gaussian"
    varied = StudySpec(base=base, arms=spec.arms, regimes=regimes[:1], seeds=(0, 3), vary_data_seed=True)
    assert [cell.config.data.seed for cell in varied.runs()] == [0, 0, 3, 3]


@pytest.mark.parametrize("parse, tokens, named", [
    (parse_objectives, ["mse", "tmeee"], "tmeee"),
    (parse_objectives, ["tmee:beta=1"], "beta=1"),
    (parse_objectives, ["tmee:alpha=big"], "big"),
    (parse_regimes, ["standard", "few_shots=0.2"], "few_shots=0.2"),
    (parse_regimes, ["action_noise=gauss"], "gauss"),
])
def test_unknown_objective_or_regime_is_refused_naming_it(parse, tokens, named):
    with pytest.raises(StudySpecError, match=named):
        parse(tokens)


def test_a_value_out_of_range_is_refused_for_the_whole_study_up_front():
    with pytest.raises(StudySpecError, match="tmee_sigma-1.*sigma"):
        StudySpec(base=PRESETS["demo"], arms=parse_objectives(["mse", "tmee:sigma=-1"]),
                  regimes=parse_regimes(["standard"]), seeds=(0,))
    with pytest.raises(StudySpecError, match="listed twice"):
        StudySpec(base=PRESETS["demo"], arms=parse_objectives(["mse", "mse"]), regimes=parse_regimes(["standard"]),
                  seeds=(0,))
    assert parse_seeds("3") == (0, 1, 2) and parse_seeds("2,7") == (2, 7)
    assert parse_seeds("10-12") == (10, 11, 12) and parse_seeds("4-4") == (4,)
    with pytest.raises(StudySpecError, match="must not end before it starts"):
        parse_seeds("5-4")
    with pytest.raises(StudySpecError):
        parse_seeds("0")
    assert base_config("demo", ["steps=77", "learning_rate=0.01"]).steps == 77
    with pytest.raises(StudySpecError, match="'stepz'; did you mean steps"):
        base_config("demo", ["stepz=77"])


def test_cli_refuses_an_unknown_objective_before_any_training(tmp_path):
    out = tmp_path / "study"
    result = subprocess.run([sys.executable, "-m", "mee_jax.study", "--out", str(out), "--objectives", "mse", "nope"], check=False,
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "unknown objective 'nope'" in result.stderr
    assert not out.exists()  # nothing written


def test_t_interval_against_a_hand_computed_case():
    summary = t_interval([0.2, 0.4, 0.6])
    # mean 0.4, sample sd 0.2, t(0.975; 2) = 4.302653: half-width 4.302653 * 0.2 / sqrt(3) = 0.496828.
    assert summary["mean"] == pytest.approx(0.4) and summary["std"] == pytest.approx(0.2)
    assert summary["ci95"] == pytest.approx([0.4 - 0.496828, 0.4 + 0.496828], abs=1e-6)
    assert np.isnan(t_interval([0.3])["ci95"][0])


def test_paired_difference_against_a_hand_computed_case():
    treatment = {0: 0.5, 1: 0.7, 2: 0.6, 9: 1.0}  # seed 9 has no partner: left out
    baseline = {0: 0.4, 1: 0.4, 2: 0.5}
    result = paired_difference(treatment, baseline)
    # differences 0.1, 0.3, 0.1: mean 0.166667, sd 0.115470, se 0.066667, t(0.975; 2) = 4.302653 -> ±0.286844.
    assert result["seeds"] == [0, 1, 2]
    assert result["differences"] == pytest.approx([0.1, 0.3, 0.1])
    assert result["mean"] == pytest.approx(0.166667, abs=1e-6)
    assert result["ci95"] == pytest.approx([0.166667 - 0.286844, 0.166667 + 0.286844], abs=1e-6)
    assert not result["excludes_zero"]
    clear = paired_difference({0: 0.6, 1: 0.7, 2: 0.8}, {0: 0.4, 1: 0.5, 2: 0.55})  # 0.2, 0.2, 0.25
    assert clear["excludes_zero"] and clear["ci95"][0] > 0


def _fake_cell(run_dir: pathlib.Path, task_successes: list[int], trials: int, majority=None, final=None):
    """A finished cell's files, written by hand: summary.json, eval.json and data_regime.json."""
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text(json.dumps({"steps": 10, "final": final or {}}))
    tasks = [{"instruction": f"task {i}", "successes": s, "trials": trials, "success_rate": s / trials}
             for i, s in enumerate(task_successes)]
    (run_dir / "eval.json").write_text(json.dumps({"suites": {"spatial": {"tasks": tasks}}}))
    (run_dir / "data_regime.json").write_text(json.dumps({"majority_tasks": majority or []}))


def test_report_of_hand_made_cells(tmp_path):
    arms = parse_objectives(["mse", "tmee"])
    no_average = dataclasses.replace(PRESETS["demo"], ema_decay=0.0)  # one evaluation file per cell
    spec = StudySpec(base=no_average, arms=arms, regimes=parse_regimes(["imbalance=10"]), seeds=(0, 1, 2))
    # 4 tasks x 5 trials; tasks 0 and 1 are the majority. Seed 2 of tmee has not finished (no files).
    cells = {
        ("mse", 0): [5, 4, 1, 0], ("mse", 1): [3, 3, 0, 0], ("mse", 2): [5, 5, 2, 2],
        ("tmee", 0): [5, 5, 2, 1], ("tmee", 1): [4, 4, 1, 1],
    }
    for (arm, seed), successes in cells.items():
        _fake_cell(tmp_path / "runs" / "imbalance=10" / arm / f"seed{seed}", successes, 5, majority=[0, 1],
                   final={"val_mse": 0.01 * (seed + 1), "val_entropy": -3.0})
    study = summarise(spec, tmp_path)
    assert study["progress"] == "5/6 runs finished"
    mse = study["regimes"]["imbalance=10"]["mse"]["success"]["clean"]
    tmee = study["regimes"]["imbalance=10"]["tmee"]["success"]["clean"]
    assert mse["per_seed"] == {0: 0.5, 1: 0.3, 2: 0.7}
    assert tmee["per_seed"] == {0: 0.65, 1: 0.5}
    assert mse["pooled"]["successes"] == 30 and mse["pooled"]["episodes"] == 60
    assert mse["per_task"] == pytest.approx([13 / 15, 12 / 15, 3 / 15, 2 / 15])
    # Paired by seed over seeds 0 and 1 only: differences 0.15 and 0.2.
    assert tmee["vs_mse"]["seeds"] == [0, 1] and tmee["vs_mse"]["mean"] == pytest.approx(0.175)
    # Majority tasks 0-1 and minority 2-3, per seed: mse seed 0 -> 9/10 and 1/10.
    assert mse["imbalance"]["majority"]["per_seed"][0] == pytest.approx(0.9)
    assert mse["imbalance"]["minority"]["per_seed"][0] == pytest.approx(0.1)
    assert mse["imbalance"]["minority"]["tasks"] == [2, 3]
    assert study["regimes"]["imbalance=10"]["mse"]["held_out"]["val_mse"]["mean"] == pytest.approx(0.02)


def test_runs_with_a_parameter_average_are_also_evaluated_with_their_last_parameters(tmp_path):
    from mee_jax.study.report import _markdown
    from mee_jax.study.runner import eval_files

    base = dataclasses.replace(PRESETS["demo"], ema_decay=0.999)
    spec = StudySpec(base=base, arms=parse_objectives(["mse"]), regimes=parse_regimes(["standard"]), seeds=(0, 1, 2))
    (cell,) = [c for c in spec.runs() if c.seed == 0]
    assert eval_files(cell) == {"clean": "eval.json", "raw_params": "eval_raw_params.json"}
    plain = StudySpec(base=dataclasses.replace(base, ema_decay=0.0), arms=parse_objectives(["mse"]),
                      regimes=parse_regimes(["standard"]), seeds=(0,))
    assert eval_files(plain.runs()[0]) == {"clean": "eval.json"}
    # 2 tasks x 5 trials. Average: 6/10, 8/10, 5/10; last parameters: 4/10, 7/10, 5/10 -> Δ 0.2, 0.1, 0.0.
    average = {0: [3, 3], 1: [4, 4], 2: [5, 0]}
    last = {0: [2, 2], 1: [4, 3], 2: [3, 2]}
    for seed, successes in average.items():
        run_dir = tmp_path / "runs" / "standard" / "mse" / f"seed{seed}"
        _fake_cell(run_dir, successes, 5)
        tasks = [{"instruction": f"task {i}", "successes": s, "trials": 5, "success_rate": s / 5}
                 for i, s in enumerate(last[seed])]
        (run_dir / "eval_raw_params.json").write_text(json.dumps({"suites": {"spatial": {"tasks": tasks}}}))
    study = summarise(spec, tmp_path)
    entry = study["regimes"]["standard"]["mse"]
    assert entry["success"]["raw_params"]["per_seed"] == {0: 0.4, 1: 0.7, 2: 0.5}
    difference = entry["average_vs_last"]
    assert difference["mean"] == pytest.approx(0.1) and difference["seeds"] == [0, 1, 2]
    # t interval of (0.2, 0.1, 0.0): mean 0.1, sd 0.1, half-width t(0.975, 2) * 0.1 / sqrt(3) = 0.2484
    assert difference["ci95"] == pytest.approx([0.1 - 0.24841, 0.1 + 0.24841], abs=1e-4)
    text = _markdown(study, spec, 5, None, {})
    assert "## Parameter average against the last step's parameters" in text
    assert "| standard | mse | 3 | 63.3 | 53.3 | +10.0 | -14.8 to 34.8 | inside the noise |" in text


def _tiny_dataset(root: pathlib.Path) -> pathlib.Path:
    from mee_jax.data.loader import save_dataset_statistics
    from mee_jax.data.rlds import write_dataset
    from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode

    episodes = [synthetic_episode(seed, num_steps=12, image_size=16, task_id=seed % 3) for seed in range(6)]
    directory = write_dataset(episodes, root=root, name="synthetic_16px", image_size=16,
                              object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(directory, episodes)
    return directory


def _study_command(out: pathlib.Path, dataset: pathlib.Path) -> list[str]:
    flags = [f"dataset_dir={dataset}", "observation=rgb", "image_size=16", "batch_size=4", "steps=200",
             "checkpoint_every=20", "log_every=10", "validate_every=0"]
    return [sys.executable, "-m", "mee_jax.study", "--out", str(out), "--objectives", "mse", "tmee", "--seeds", "1",
            "--trials", "1", *[part for flag in flags for part in ("--set", flag)]]


@pytest.mark.slow
def test_a_killed_study_resumes_to_the_same_study_json(tmp_path):
    """The two arms train as one population; killed once both members hold a checkpoint (a population resumes at
    the last step every member saved: with only one member's, it would start again from step 0), the study
    started again resumes and ends with the uninterrupted study's study.json and losses."""
    dataset = _tiny_dataset(tmp_path / "data")
    environment = {**os.environ, "MEE_JAX_CACHE": str(tmp_path / "cache")}
    whole = subprocess.run(_study_command(tmp_path / "whole", dataset), check=False, cwd=REPO, env=environment,
                           capture_output=True, text=True, timeout=900)
    assert whole.returncode == 0, whole.stderr[-2000:]

    killed_out = tmp_path / "killed"
    process = subprocess.Popen(_study_command(killed_out, dataset), cwd=REPO, env=environment,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    members = [killed_out / "runs" / "standard" / arm / "seed0" for arm in ("mse", "tmee")]
    deadline = time.monotonic() + 600

    def saved() -> bool:  # every member has a finished checkpoint: a directory named by its step (not orbax's temporary one)
        return all((member / "checkpoints").is_dir() and any(path.name.isdigit() for path in
                                                              (member / "checkpoints").iterdir())
                   for member in members)

    while not saved() and process.poll() is None:
        assert time.monotonic() < deadline, "the first run never wrote a checkpoint"
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)  # mid-run: after its first checkpoint, before its last
    process.wait()
    assert not any((member / "summary.json").exists() for member in members)

    resumed = subprocess.run(_study_command(killed_out, dataset), check=False, cwd=REPO, env=environment,
                             capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming" in resumed.stdout
    expected = json.loads((tmp_path / "whole" / "study.json").read_text())
    got = json.loads((killed_out / "study.json").read_text())
    assert got == expected
    assert got["progress"] == "2/2 runs finished"
    # Each packed member records the commit that trained it, as a run alone does.
    commits = {run["commit"] for run in json.loads((killed_out / "results.json").read_text())["runs"]}
    assert len(commits) == 1 and "unknown" not in commits, commits
    for arm in ("mse", "tmee"):
        whole_metrics = (tmp_path / "whole" / "runs" / "standard" / arm / "seed0" / "metrics.jsonl").read_text()
        resumed_rows = [json.loads(line) for line in
                        (killed_out / "runs" / "standard" / arm / "seed0" / "metrics.jsonl").read_text().splitlines()]
        last = {row["step"]: row for row in resumed_rows}  # a resumed run logs the steps after its checkpoint again
        for row in map(json.loads, whole_metrics.splitlines()):
            assert last[row["step"]]["loss"] == row["loss"]


def test_protocol_options_are_study_tokens():
    arms = parse_objectives(["cw_tmee:adaptive_sigma_w=true:granularity=window"])
    assert arms[0].overrides() == {"loss": "cw_tmee", "adaptive_sigma_w": True, "granularity": "window"}
    with pytest.raises(StudySpecError, match="adaptive_sigma_w"):
        parse_objectives(["cw_tmee:adaptive_sigma_w=maybe"])
    regime = parse_regimes(["imbalance=10+imbalance_tasks=authors"])[0]
    assert regime.overrides() == {"imbalance_minority_demos": 10, "imbalance_tasks": "authors"}
    spec = StudySpec(base=PRESETS["demo"], arms=arms, regimes=(regime,), seeds=(0,))
    assert spec.runs()[0].config.data.imbalance_tasks == "authors"
    regime = parse_regimes(["action_noise=cauchy+action_noise_draw=per_batch"])[0]
    assert regime.overrides() == {"action_noise": "cauchy", "action_noise_draw": "per_batch"}
    with pytest.raises(StudySpecError, match="action_noise_draw"):
        parse_regimes(["action_noise=cauchy+action_noise_draw=always"])


def test_cells_are_packed_into_populations_of_one_kind_with_mse():
    from mee_jax.study.runner import pack_cells

    regimes = parse_regimes(["standard", "few_shot=0.2"])
    spec = StudySpec(base=PRESETS["demo"], arms=parse_objectives(["mse", "tmee", "ew_tmee"]), regimes=regimes,
                     seeds=(0, 1, 2))
    groups = pack_cells(spec.runs(), population_size=8)
    keys = [[cell.key for cell in group] for group in groups]
    # Both regimes' cells share programs (the regime is a member's data); Ew-TMEE is other code than T-MEE, and
    # MSE joins either. First fit in cell order (regime, seed, arm): the first 8 MSE/T-MEE cells fill group 0,
    # the Ew-TMEE cells and the 2 MSE cells that come after that group 1, the last 2 T-MEE cells group 2.
    assert sorted(key for group in keys for key in group) == sorted(cell.key for cell in spec.runs())
    assert [len(group) for group in groups] == [8, 8, 2]
    losses = [sorted(cell.config.objective.loss for cell in group) for group in groups]
    assert losses == [["mse"] * 4 + ["tmee"] * 4, ["ew_tmee"] * 6 + ["mse"] * 2, ["tmee"] * 2]
    assert pack_cells(spec.runs(), population_size=1) == [[cell] for cell in spec.runs()]
    # A run of epochs (no fixed step count: its length depends on its regime's dataset) runs alone.
    epochs = StudySpec(base=dataclasses.replace(PRESETS["demo"], steps=None), arms=spec.arms, regimes=regimes,
                       seeds=(0,))
    assert all(len(group) == 1 for group in pack_cells(epochs.runs(), population_size=8))


def test_imbalanced_cells_pack_only_with_cells_of_their_own_draw():
    """With --vary-data-seed, imbalance=10 draws other majority tasks per seed, and a population samples all its
    members with one set: seeds 0 and 1 of the imbalanced regime each get their own programs, apart from the
    standard regime's cells, which pack together."""
    from mee_jax.study.runner import pack_cells

    spec = StudySpec(base=PRESETS["demo"], arms=parse_objectives(["mse", "tmee"]),
                     regimes=parse_regimes(["standard", "imbalance=10"]), seeds=(0, 1), vary_data_seed=True)
    groups = [sorted(cell.key for cell in group) for group in pack_cells(spec.runs(), population_size=8)]
    assert sorted(groups) == sorted([
        sorted(cell.key for cell in spec.runs() if cell.regime.name == "standard"),
        *(sorted(cell.key for cell in spec.runs() if cell.regime.name != "standard" and cell.seed == seed)
          for seed in (0, 1))])


def test_compact_results_of_hand_made_cells(tmp_path):
    from mee_jax.study.results import SCHEMA, compact_results, default_primary

    arms = parse_objectives(["mse", "tmee:match_gradient_scale=true"])
    base = dataclasses.replace(PRESETS["demo"], ema_decay=0.0)
    spec = StudySpec(base=base, arms=arms, regimes=parse_regimes(["few_shot=0.2"]), seeds=(0, 1), vary_data_seed=True)
    for (arm, seed), successes in {("mse", 0): [1, 2], ("mse", 1): [0, 3],
                                   ("tmee_match_gradient_scaleTrue", 0): [2, 2]}.items():
        run_dir = tmp_path / "runs" / "few_shot=0.2" / arm / f"seed{seed}"
        scale = {"base_scale": 2.5} if arm != "mse" else {}
        _fake_cell(run_dir, successes, 5, final={"val_mse": 0.02, "val_entropy": -3.5, "loss": 1.0, **scale})
        (run_dir / "provenance.json").write_text(json.dumps({"commit": f"commit-of-seed{seed}"}))
    primary = default_primary(spec)
    assert primary == [("tmee_match_gradient_scaleTrue", "mse")]
    results = compact_results(spec, tmp_path, trials=5, eval_seed=None, primary=primary, command="python -m x")
    assert results["schema"] == SCHEMA and len(results["runs"]) == 3  # seed 1 of the control has not finished
    control = next(run for run in results["runs"] if run["arm"] != "mse")
    # The fields that differ from the base config, by dotted name (seed 0 and data seed 0 are the base's).
    assert control["config"] == {"objective.match_gradient_scale": True, "data.few_shot_fraction": 0.2,
                                 "eval_trials": 0}
    assert control["task_successes"] == [2, 2] and control["task_trials"] == [5, 5]
    assert control["held_out"] == {"val_mse": 0.02, "val_entropy": -3.5}  # training metrics left out
    assert control["gradient_scale"] == 2.5 and control["commit"] == "commit-of-seed0"
    mse_seed1 = next(run for run in results["runs"] if run["arm"] == "mse" and run["seed"] == 1)
    assert mse_seed1["gradient_scale"] is None
    assert [mse_seed1["config"][name] for name in ("objective.loss", "seed", "data.seed")] == ["mse", 1, 1]
    json.dumps(results, allow_nan=False)  # plain JSON


def test_results_only_writes_the_raw_results_of_finished_runs_and_no_statistics(tmp_path):
    """``--results-only`` on a study with one of its two runs finished: results.json holds that run, and no
    report, study.json or figure is written (the analysis of a pre-registered study waits for all its runs)."""
    out = tmp_path / "study"
    _fake_cell(out / "runs" / "standard" / "mse" / "seed0", [3, 4], 5, final={"val_mse": 0.02})
    command = [sys.executable, "-m", "mee_jax.study", "--out", str(out), "--objectives", "mse", "tmee",
               "--seeds", "1", "--trials", "5", "--results-only"]
    result = subprocess.run(command, check=False, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "1 of 2 runs finished" in result.stdout
    results = json.loads((out / "results.json").read_text())
    assert [(run["arm"], run["seed"], run["task_successes"]) for run in results["runs"]] == [("mse", 0, [3, 4])]
    assert results["command"].endswith("--trials 5 --results-only") and "--out OUT" in results["command"]
    assert sorted(path.name for path in out.iterdir()) == ["results.json", "runs"]


def test_a_study_continued_elsewhere_skips_the_runs_of_its_first_results_file(tmp_path):
    """The first directory finished the MSE run of seed 0 and was lost but for its results.json; a fresh
    directory given that file with --finished-in neither runs nor reports that cell, and refuses a file of
    another study (other trials) or a run recorded with another config than its cell's."""
    first = tmp_path / "first"
    _fake_cell(first / "runs" / "standard" / "mse" / "seed0", [3, 4], 5, final={"val_mse": 0.02})
    flags = ["--objectives", "mse", "tmee", "--seeds", "2", "--trials", "5"]
    done = subprocess.run([sys.executable, "-m", "mee_jax.study", "--out", str(first), *flags, "--results-only"],
                          check=False, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    second = tmp_path / "second"
    _fake_cell(second / "runs" / "standard" / "tmee" / "seed1", [5, 5], 5, final={"val_mse": 0.01})

    def continue_with(path, *extra):
        command = [sys.executable, "-m", "mee_jax.study", "--out", str(second), *flags, *extra,
                   "--finished-in", str(path), "--results-only"]
        return subprocess.run(command, check=False, cwd=REPO, capture_output=True, text=True, timeout=300)

    result = continue_with(first / "results.json")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "1 runs finished in" in result.stdout and "1 of 3 runs finished" in result.stdout
    runs = json.loads((second / "results.json").read_text())["runs"]
    assert [(run["arm"], run["seed"], run["task_successes"]) for run in runs] == [("tmee", 1, [5, 5])]
    other_trials = continue_with(first / "results.json", "--trials", "20")
    assert other_trials.returncode != 0 and "trials is 5 there and 20 in this study" in other_trials.stderr
    recorded = json.loads((first / "results.json").read_text())
    recorded["runs"][0]["config"]["objective.alpha"] = 1.0  # as if trained with another α
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(recorded))
    refused = continue_with(changed)
    assert refused.returncode != 0 and "run standard/mse/seed0 was trained with" in refused.stderr


def test_the_recorded_command_names_no_machine_path(tmp_path, monkeypatch):
    """--out becomes OUT; an absolute --finished-in path reads from the working directory, or by its file name
    when it lies elsewhere; relative paths and other words are kept."""
    from mee_jax.study.__main__ import _command

    monkeypatch.chdir(tmp_path)
    inside = str(tmp_path / "docs" / "results" / "study_a.json")
    outside = "/elsewhere/results/study_b.json"
    recorded = _command(["--out", str(tmp_path / "run"), "--seeds", "15", "--finished-in", inside, outside,
                         "relative/study_c.json"])
    assert recorded == ("python -m mee_jax.study --out OUT --seeds 15 --finished-in docs/results/study_a.json "
                        "study_b.json relative/study_c.json")
    assert _command(["--out=/x/y"]) == "python -m mee_jax.study --out=OUT"
