"""mee_jax.study.figures: the PCA and entropy numbers against independent NumPy references, and each figure
written as a PNG that opens."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mee_jax.study.figures import (
    _seed_band,
    _sensitivity_matrix,
    pca_fit,
    pca_project,
    plot_error_distributions,
    plot_forest,
    plot_gradient_scales,
    plot_held_out_by_seed,
    plot_paired_seeds,
    plot_sensitivity_grid,
    plot_success_against_alpha,
    plot_training_curves,
    renyi_entropies,
)


def anisotropic_errors(count: int = 200) -> np.ndarray:
    """(count, 4) samples with standard deviations 5, 2, 0.5, 0.1 along a random rotation, off-centre."""
    rng = np.random.default_rng(0)
    rotation, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    return rng.normal(size=(count, 4)) * np.array([5.0, 2.0, 0.5, 0.1]) @ rotation.T + np.array([1.0, -2.0, 3.0, 0.0])


def assert_png(path) -> None:
    assert path.exists() and path.stat().st_size > 0
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert image.width > 0 and image.height > 0


def test_pca_directions_and_variances_are_the_top_eigenpairs_of_the_covariance():
    errors = anisotropic_errors()
    mean, components, variance = pca_fit(errors)
    eigenvalues, eigenvectors = np.linalg.eigh(np.cov(errors.T))  # ascending
    top_values, top_vectors = eigenvalues[::-1][:2], eigenvectors[:, ::-1][:, :2]  # (2,), (4, 2)
    assert eigenvalues[-1] / eigenvalues[-2] > 3 and eigenvalues[-2] / eigenvalues[-3] > 3  # well separated
    np.testing.assert_allclose(mean, errors.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(components * top_vectors.T, axis=1)), 1.0, atol=1e-8)
    np.testing.assert_allclose(variance, top_values, rtol=1e-6)
    np.testing.assert_allclose(components @ components.T, np.eye(2), atol=1e-10)
    for row in components:
        assert row[np.argmax(np.abs(row))] > 0  # the sign convention
    np.testing.assert_allclose(pca_project(errors, mean, components), (errors - mean) @ components.T, atol=1e-10)


def test_pca_sign_does_not_depend_on_the_orientation_of_the_data():
    errors = anisotropic_errors()
    _, components, _ = pca_fit(errors)
    _, mirrored, _ = pca_fit(-errors)  # the same directions; an SVD may return them negated
    np.testing.assert_allclose(mirrored, components, atol=1e-8)


def test_pca_of_points_on_a_line_gives_the_distance_along_it():
    # (1, 1) + t·(0.6, 0.8) for t = −5, 0, 5: the mean is (1, 1) and PC1 is (0.6, 0.8), whose 0.8 is positive.
    points = np.array([[-2.0, -3.0], [1.0, 1.0], [4.0, 5.0]])
    mean, components, variance = pca_fit(points)
    np.testing.assert_allclose(mean, [1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(components[0], [0.6, 0.8], atol=1e-12)
    np.testing.assert_allclose(variance, [25.0, 0.0], atol=1e-10)  # var(−5, 0, 5) with ddof=1
    projected = pca_project(points, mean, components)
    np.testing.assert_allclose(projected[:, 0], [-5.0, 0.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(projected[:, 1], 0.0, atol=1e-12)


def test_pca_of_one_dimensional_errors_has_a_zero_second_component(tmp_path):
    errors = np.random.default_rng(3).normal(size=(50, 1)) * 2.0 - 3.0
    mean, components, variance = pca_fit(errors)
    np.testing.assert_array_equal(components, [[1.0], [0.0]])
    np.testing.assert_allclose(variance, [np.var(errors, ddof=1), 0.0], rtol=1e-12)
    projected = pca_project(errors, mean, components)
    assert projected.shape == (50, 2)
    np.testing.assert_allclose(projected[:, 0], errors[:, 0] - errors.mean(), atol=1e-12)
    np.testing.assert_array_equal(projected[:, 1], 0.0)
    assert_png(plot_error_distributions({"mse": errors, "tmee": errors[:20] * 0.5}, tmp_path / "d1.png", sigma=0.5))


def test_pca_rejects_an_error_set_that_is_not_a_matrix():
    with pytest.raises(ValueError, match="N, D"):
        pca_fit(np.zeros(5))


def test_renyi_entropies_match_the_parzen_integral_in_float64():
    """H₂ = −log(1/N² Σ_ij G_{σ√2}(e_i − e_j)), G the normalised D-dimensional Gaussian (as in diagnostics)."""
    rng = np.random.default_rng(1)
    sigma, dim = 0.4, 3
    arms = {"tight": rng.normal(size=(30, dim)) * 0.2, "wide": rng.normal(size=(25, dim)) * 1.5}
    entropies = renyi_entropies({arm: errors.astype(np.float32) for arm, errors in arms.items()}, sigma)
    assert list(entropies) == ["tight", "wide"]
    for arm, errors in arms.items():
        errors = errors.astype(np.float32).astype(np.float64)
        sq_dist = ((errors[:, None] - errors[None]) ** 2).sum(-1)  # (N, N)
        variance = 2.0 * sigma**2  # the kernel of width σ√2
        gaussian = np.exp(-sq_dist / (2.0 * variance)) / (2.0 * np.pi * variance) ** (dim / 2)
        assert isinstance(entropies[arm], float)
        np.testing.assert_allclose(entropies[arm], -np.log(gaussian.mean()), rtol=1e-5)
    assert entropies["tight"] < entropies["wide"]


def test_error_distribution_figure_is_written(tmp_path):
    rng = np.random.default_rng(2)
    errors = {"mse": rng.normal(size=(300, 7)) * 0.3, "tmee": rng.standard_t(3, size=(200, 7)) * 0.1}
    names = ["x", "y", "z", "roll", "pitch", "yaw", "grip"]
    assert_png(plot_error_distributions(errors, tmp_path / "errors.png", sigma=0.5, dim_names=names, title="t"))
    with pytest.raises(ValueError, match="dim_names"):
        plot_error_distributions(errors, tmp_path / "bad.png", sigma=0.5, dim_names=names[:3])
    with pytest.raises(ValueError, match="same action dimension"):
        plot_error_distributions({"a": errors["mse"], "b": errors["tmee"][:, :3]}, tmp_path / "bad.png", sigma=0.5)


def test_seed_band_uses_only_the_steps_every_seed_logged():
    seeds = [
        [{"step": 0, "val_mse": 1.0}, {"step": 10, "loss": 5.0}, {"step": 10, "val_mse": 0.5},
         {"step": 20, "val_mse": 0.3}],
        [{"step": 0, "val_mse": 3.0}, {"step": 10, "val_mse": 0.7}],
        [{"step": 0, "val_mse": 2.0}, {"step": 10, "val_mse": None}, {"step": 10, "val_mse": 0.9}],
    ]
    steps, mean, low, high = _seed_band(seeds, "val_mse")
    np.testing.assert_array_equal(steps, [0, 10])  # step 20 only in seed 0
    np.testing.assert_allclose(mean, [2.0, 0.7])
    np.testing.assert_allclose(low, [1.0, 0.5])
    np.testing.assert_allclose(high, [3.0, 0.9])
    assert _seed_band(seeds, "val_entropy")[0].size == 0
    assert _seed_band([], "val_mse")[0].size == 0


def test_training_curve_figure_is_written_with_missing_keys(tmp_path):
    def seed(offset: float, entropy: bool) -> list[dict]:
        rows = []
        for step in range(0, 500, 50):
            rows.append({"step": step, "loss": 1.0 / (step + 1)})
            row = {"step": step, "val_mse": offset + 1.0 / (1 + step / 100)}
            if entropy:
                row["val_entropy"] = -offset - step / 500
            rows.append(row)
        return rows

    curves = {"mse": [seed(0.0, False), seed(0.05, False), seed(0.1, False)],
              "tmee": [seed(0.0, True), seed(0.02, True), seed(0.04, True)]}
    path = plot_training_curves(curves, tmp_path / "curves.png", keys=("val_mse", "val_entropy", "never_logged"),
                                labels={"val_mse": "held-out MSE", "tmee": "T-MEE"}, title="curves")
    assert_png(path)
    assert_png(plot_training_curves({"mse": [[{"step": 0, "loss": 1.0}]]}, tmp_path / "empty.png"))


def test_forest_success_against_alpha_gradient_scale_and_held_out_figures_are_written(tmp_path):
    differences = {"standard": {"tmee": (0.05, -0.02, 0.12), "variance": (-0.01, -0.08, 0.06)},
                   "few_shot=0.2": {"tmee": (0.1, float("nan"), float("nan"))}}  # one seed: no interval
    assert_png(plot_forest(differences, tmp_path / "forest.png", title="Δ"))
    series = {"standard / tmee": {0.0: (0.4, 0.3, 0.5), 0.1: (0.45, 0.35, 0.55), 1.0: (0.3, 0.2, 0.4)}}
    assert_png(plot_success_against_alpha(series, tmp_path / "alpha.png", title="α"))
    assert_png(plot_gradient_scales({"standard / tmee_scale": {0: 2.1, 1: 2.6}}, tmp_path / "scale.png"))
    assert_png(plot_forest({}, tmp_path / "empty.png"))
    held_out = {"held-out MSE": {"standard": {"mse": [0.02, 0.03], "tmee": [0.025]}, "few_shot=0.2": {"mse": [0.04]}}}
    assert_png(plot_held_out_by_seed(held_out, tmp_path / "held_out.png", title="h"))
    assert_png(plot_held_out_by_seed({}, tmp_path / "empty_held_out.png"))


def test_paired_seeds_figure_is_written_and_skips_unpaired_seeds(tmp_path):
    pairs = {"standard / mse": ({0: 0.38, 1: 0.4, 2: 0.24}, {0: 0.7, 1: 0.52, 3: 0.1}),  # seeds 2, 3 unpaired
             "few_shot / tmee": ({0: 0.66}, {0: 0.52})}
    assert_png(plot_paired_seeds(pairs, tmp_path / "paired.png", labels=("last", "average"), title="t"))
    assert_png(plot_paired_seeds({}, tmp_path / "empty.png"))


def test_sensitivity_matrix_puts_sigma_on_rows_and_alpha_on_columns():
    values = {(0.5, 0.1): 1.0, (0.25, 0.1): 2.0, (0.5, 1.0): 3.0}
    sigmas, alphas, grid = _sensitivity_matrix(values)
    assert sigmas == [0.25, 0.5] and alphas == [0.1, 1.0]
    np.testing.assert_array_equal(grid, [[2.0, np.nan], [1.0, 3.0]])


def test_sensitivity_grid_figure_is_written_with_a_missing_cell(tmp_path):
    values = {(sigma, alpha): 0.5 + 0.1 * i - 0.05 * j
              for i, sigma in enumerate((0.1, 0.5, 1.0)) for j, alpha in enumerate((0.01, 0.1, 1.0))}
    del values[(1.0, 0.01)]
    assert_png(plot_sensitivity_grid(values, tmp_path / "grid.png", label="success rate", title="σ × α"))
