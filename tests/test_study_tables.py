"""python -m mee_jax.study.tables: the committed fixture's tables regenerate exactly, their numbers match
hand and SciPy computations, and results files merge run by run (refusing conflicts)."""

import json
import pathlib
import shutil

import numpy as np
import pytest
from PIL import Image
from scipy import stats

from mee_jax.study import tables
from mee_jax.study.results import merge_results
from mee_jax.study.statistics import holm, paired_t_power, sign_test

FIXTURE = pathlib.Path(__file__).parent / "data" / "study_tables"


def test_tables_regenerate_the_committed_markdown(tmp_path):
    directory = tmp_path / "study"
    shutil.copytree(FIXTURE, directory)
    tables.main([str(directory), "--check"])  # the committed tables are what the committed results give
    (directory / "tables.md").write_text((directory / "tables.md").read_text().replace("+16.7", "+18.0"))
    with pytest.raises(SystemExit, match="is not what the results give"):
        tables.main([str(directory), "--check"])


@pytest.mark.slow
def test_tables_write_the_markdown_and_the_figures(tmp_path):
    directory = tmp_path / "study"
    shutil.copytree(FIXTURE, directory)
    (directory / "tables.md").unlink()
    tables.main([str(directory)])
    assert (directory / "tables.md").read_text() == (FIXTURE / "tables.md").read_text()
    for name in ("forest.png", "success_vs_alpha.png", "gradient_scale.png", "held_out.png"):
        with Image.open(directory / name) as image:
            assert image.format == "PNG" and image.width > 100


def test_the_held_out_figure_holds_every_runs_metrics():
    """The fixture's standard MSE runs (seeds 0, 1 in study.json, 2 in study_gpu.json) hold held-out MSE 0.010,
    0.011, 0.012 and entropy -3.0, -3.1, -3.2: all three reach the figure, from both files."""
    results = merge_results(tables.results_files(FIXTURE))
    plan = {name: data for _, name, _, data, _ in tables.figure_plan(results, tables.analyse(results))}
    held_out = plan["held_out.png"]
    assert sorted(held_out["held-out MSE"]["standard"]["mse"]) == [0.01, 0.011, 0.012]
    assert sorted(held_out["held-out H₂ (σ = 0.5)"]["standard"]["mse"]) == [-3.2, -3.1, -3.0]


def test_fixture_numbers_match_hand_and_scipy():
    """standard: MSE solves 3, 4, 2 of 8 for seeds 0-2, T-MEE 5, 5, 3, the scale control 4, 3, 4."""
    analysis = tables.analyse(merge_results(tables.results_files(FIXTURE)))
    primary = {(c["regime"], c["treatment"], c["reference"]): c for c in analysis["primary"]}
    tmee_vs_mse = primary[("standard", "tmee", "mse")]
    np.testing.assert_allclose(tmee_vs_mse["differences"], [2 / 8, 1 / 8, 1 / 8])
    np.testing.assert_allclose(tmee_vs_mse["mean"], 1 / 6)
    np.testing.assert_allclose(tmee_vs_mse["p"], stats.ttest_rel([5, 5, 3], [3, 4, 2]).pvalue)
    assert tmee_vs_mse["sign"] == {"positive": 3, "negative": 0, "ties": 0, "p": 0.25}  # 2 · (1/2)³
    # Holm over the 4 primary comparisons (2 regimes × 2 pairs): the smallest p times 4, ...
    raw = sorted(c["p"] for c in analysis["primary"])
    expected = np.maximum.accumulate([min(1.0, (4 - k) * p) for k, p in enumerate(raw)])
    np.testing.assert_allclose(sorted(c["p_holm"] for c in analysis["primary"]), expected)
    scales = analysis["arms"][("few_shot=0.2", "tmee_match_gradient_scaleTrue")]["gradient_scales"]
    assert sorted(scales) == [2.0, 2.5, 3.0]
    # The control and α = 1 against MSE are not primary here: listed as secondary, without Holm.
    assert [(c["regime"], c["treatment"]) for c in analysis["secondary"]] == [
        (regime, arm) for regime in ("standard", "few_shot=0.2") for arm in ("tmee_match_gradient_scaleTrue",
                                                                             "tmee_alpha1")]
    # Success against α: T-MEE at 0.1 and 1 with MSE at 0; standard T-MEE α = 1 solves 2, 3, 4 of 8.
    by_alpha = tables._success_by_alpha(merge_results(tables.results_files(FIXTURE)), analysis)
    assert sorted(by_alpha["standard / tmee"]) == [0.0, 0.1, 1.0]
    np.testing.assert_allclose(by_alpha["standard / tmee"][1.0][0], 3 / 8)


def _simulated_power(effect: float, std: float, n: int, draws: int = 200_000) -> float:
    """The two-sided paired t-test's rejection rate at 0.05 over simulated normal paired differences."""
    from scipy import stats
    differences = np.random.default_rng(1).normal(effect, std, size=(draws, n))
    t = differences.mean(1) / (differences.std(1, ddof=1) / np.sqrt(n))
    return float(np.mean(np.abs(t) > stats.t.ppf(0.975, n - 1)))


def test_holm_sign_test_and_power_by_hand():
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    assert np.isnan(holm([0.01, float("nan")])[1]) and holm([0.01, float("nan")])[0] == 0.01
    assert sign_test([1, 2, -1, 0, 3, 4]) == {"positive": 4, "negative": 1, "ties": 1, "p": 0.375}  # 2·6/32
    assert sign_test([0, 0])["p"] == 1.0
    # G*Power's paired t-test: d_z = 1, n = 10, two-sided 0.05 -> power 0.8031.
    np.testing.assert_allclose(paired_t_power(0.1, 0.1, 10), 0.8031, atol=1e-4)
    # Far in the tail (noncentrality 8.9, where SciPy's nct.cdf is NaN), and near the null: simulated t-tests.
    assert np.isfinite(paired_t_power(0.1, 0.0434, 15))
    np.testing.assert_allclose(paired_t_power(0.1, 0.0434, 15), _simulated_power(0.1, 0.0434, 15), atol=1e-4)
    np.testing.assert_allclose(paired_t_power(0.02, 0.05, 15), _simulated_power(0.02, 0.05, 15), atol=3e-3)


def test_merging_refuses_conflicting_runs_and_other_studies(tmp_path):
    first = json.loads((FIXTURE / "study.json").read_text())
    changed = json.loads(json.dumps(first))
    changed["runs"][0]["task_successes"] = [0, 0]
    (tmp_path / "study.json").write_text(json.dumps(first))
    (tmp_path / "study_b.json").write_text(json.dumps(changed))
    with pytest.raises(ValueError, match="run standard/mse/0 differs from the one in another file"):
        merge_results(tables.results_files(tmp_path))
    other = {**first, "trials": 50}
    (tmp_path / "study_b.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="trials differs"):
        merge_results(tables.results_files(tmp_path))
    (tmp_path / "study_b.json").write_text(json.dumps(first))  # the same runs twice: counted once
    assert len(merge_results(tables.results_files(tmp_path))["runs"]) == len(first["runs"])
    with pytest.raises(FileNotFoundError, match="no study"):
        tables.results_files(tmp_path / "missing")


def test_code_commit_outside_a_checkout_is_the_senders(monkeypatch):
    """A copy of the tree without .git (the package run on another machine) records the commit its sender names
    in MEE_JAX_COMMIT, and "unknown" when none is named."""
    import subprocess

    from mee_jax.study import results

    def no_checkout(*args, **kwargs):
        raise subprocess.CalledProcessError(128, args[0], stderr="fatal: not a git repository")

    monkeypatch.setattr(results.subprocess, "run", no_checkout)
    monkeypatch.delenv("MEE_JAX_COMMIT", raising=False)
    assert results.code_commit() == "unknown"
    monkeypatch.setenv("MEE_JAX_COMMIT", "0123abc")
    assert results.code_commit() == "0123abc"


def test_files_of_one_study_may_differ_in_the_engine_named_but_a_regime_has_one(tmp_path):
    """A results file made on a GPU names physics c in its base config where a CPU's leaves it None (the
    machine's default, C there): the files still merge. Runs of one regime that record different evaluation
    engines are refused; a study's other fields (steps) still have to agree."""
    first = json.loads((FIXTURE / "study.json").read_text())
    gpu = json.loads(json.dumps(first))
    gpu["base_config"]["physics"] = "c"
    for run in gpu["runs"]:
        run["seed"] += 100  # other seeds: new runs
        run["physics"] = "c"
    (tmp_path / "study.json").write_text(json.dumps(first))
    (tmp_path / "study_gpu.json").write_text(json.dumps(gpu))
    merged = merge_results(tables.results_files(tmp_path))
    assert len(merged["runs"]) == 2 * len(first["runs"])
    mixed = json.loads(json.dumps(gpu))
    mixed["runs"][0]["physics"] = "mjx"
    (tmp_path / "study_gpu.json").write_text(json.dumps(mixed))
    with pytest.raises(ValueError, match="different physics engines"):
        merge_results(tables.results_files(tmp_path))
    other = json.loads(json.dumps(gpu))
    other["base_config"]["steps"] = 1
    (tmp_path / "study_gpu.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="base_config differs"):
        merge_results(tables.results_files(tmp_path))


def test_counts_list_the_runs_per_regime_and_arm_without_their_outcomes(tmp_path, capsys):
    """--counts on the fixture (2 seeds of 4 arms in 2 regimes, one commit): 2 runs per cell, 8 per regime,
    and no success figure; it writes no file."""
    shutil.copy(FIXTURE / "study.json", tmp_path / "study.json")
    tables.main([str(tmp_path), "--counts"])
    printed = capsys.readouterr().out.splitlines()
    assert printed == [
        "| regime | mse | tmee | tmee_match_gradient_scaleTrue | tmee_alpha1 | runs | commits |",
        "|---|---|---|---|---|---|---|",
        "| standard | 2 | 2 | 2 | 2 | 8 | 0123456 |",
        "| few_shot=0.2 | 2 | 2 | 2 | 2 | 8 | 0123456 |",
    ]
    assert sorted(path.name for path in tmp_path.iterdir()) == ["study.json"]


@pytest.mark.parametrize("study", ["bridge", "controls"])
def test_the_committed_tables_are_what_their_results_give(study):
    """docs/results/<study>/tables.md is generated from its study*.json files, not typed."""
    tables.main([str(pathlib.Path(__file__).parents[1] / "docs" / "results" / study), "--check"])


def test_power_prints_the_stopping_rule_and_no_outcome(tmp_path, capsys):
    """--power on the fixture: standard T-MEE − MSE has differences 2/8, 1/8, 1/8 (SD 0.0722 over 3 pairs); its
    power for 10 points is the noncentral-t tail computed here with SciPy. No mean difference or p-value is
    printed, the median of the four powers decides (below 0.8: add seeds), and no file is written."""
    directory = tmp_path / "study"
    shutil.copytree(FIXTURE, directory)
    before = sorted(path.name for path in directory.iterdir())
    tables.main([str(directory), "--power"])
    printed = capsys.readouterr().out
    std = np.std([2 / 8, 1 / 8, 1 / 8], ddof=1)
    critical = stats.t.ppf(0.975, 2)
    noncentrality = 0.10 / (std / np.sqrt(3))
    power = stats.nct.sf(critical, 2, noncentrality) + stats.nct.cdf(-critical, 2, noncentrality)
    assert f"| standard | tmee − mse | 3 | {power:.3g} |" in printed
    assert "+16.7" not in printed and "p =" not in printed and "p (" not in printed
    rows = [line for line in printed.splitlines() if line.startswith(("| standard", "| few_shot"))]
    powers = [float(line.split("|")[-2]) for line in rows]
    assert len(powers) == 4
    assert f"Median power over 4 primary comparisons: {np.median(powers):.2f}, below 0.8: add 5 seeds" in printed
    assert sorted(path.name for path in directory.iterdir()) == before
