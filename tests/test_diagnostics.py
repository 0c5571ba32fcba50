"""mee_jax.diagnostics against float64 NumPy and closed-form references."""

import math

import numpy as np
import pytest

from mee_jax import coupling_ratio, information_potential, mee_force, renyi_entropy


def np_kernels(a, b, sigma):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.exp(-((a[:, None] - b[None]) ** 2).sum(-1) / (2 * sigma**2))


def test_renyi_entropy_matches_the_parzen_integral():
    """H₂ = −log(1/N² Σ_ij G_{σ√2}(e_i − e_j)) with the normalised D-dimensional Gaussian G."""
    errors = np.random.default_rng(0).normal(size=(40, 3)).astype(np.float32)
    sigma, dim = 0.4, 3
    sq_dist = ((errors[:, None].astype(np.float64) - errors[None]) ** 2).sum(-1)
    variance = 2 * sigma**2
    gaussians = np.exp(-sq_dist / (2 * variance)) / (2 * np.pi * variance) ** (dim / 2)
    np.testing.assert_allclose(renyi_entropy(errors, sigma=sigma), -np.log(gaussians.mean()), rtol=1e-5)


def test_renyi_entropy_of_gaussian_errors_approaches_the_analytic_value():
    """For e ~ N(0, s² I_D), the Parzen estimate is ≈ N(0, (s² + σ²) I_D), whose H₂ is (D/2)·log(4π(s² + σ²))."""
    s, sigma, dim = 0.3, 0.05, 2
    errors = (np.random.default_rng(1).normal(size=(6000, dim)) * s).astype(np.float32)
    expected = 0.5 * dim * math.log(4 * math.pi * (s**2 + sigma**2))
    np.testing.assert_allclose(renyi_entropy(errors, sigma=sigma), expected, atol=0.05)


def test_information_potential_is_the_kernel_sum():
    errors = np.random.default_rng(2).normal(size=(30, 7)).astype(np.float32)
    where = np.arange(30) % 4 != 0
    expected = np_kernels(errors[where], errors[where], 0.8).sum()
    np.testing.assert_allclose(information_potential(errors, sigma=0.8, where=where), expected, rtol=1e-5)


def test_force_is_proposition_1_and_attracts_toward_similar_errors():
    rng = np.random.default_rng(3)
    errors = np.concatenate([rng.normal(size=(20, 2)) * 0.1, [[3.0, 0.0]]]).astype(np.float32)
    sigma = 0.5
    kernels = np_kernels(errors, errors, sigma)
    expected = 2 / (sigma**2 * kernels.sum()) * (kernels @ errors - kernels.sum(1, keepdims=True) * errors)
    force = np.asarray(mee_force(errors, sigma=sigma))
    np.testing.assert_allclose(force, expected, rtol=1e-4, atol=1e-8)
    # Proposition 3: the outlier at 6σ from the cluster feels an exponentially small pull.
    assert np.linalg.norm(force[-1]) < 1e-3 * np.linalg.norm(force[:-1], axis=1).max()


@pytest.mark.parametrize("offset", [0.0, 0.5, 2.0])
def test_coupling_ratio_matches_definition(offset):
    rng = np.random.default_rng(4)
    errors_a = rng.normal(size=(80, 3)).astype(np.float32) * 0.3
    errors_b = (rng.normal(size=(8, 3)) * 0.3 + offset).astype(np.float32)
    k_ab = np_kernels(errors_a, errors_b, 0.5).mean()
    k_bb = np_kernels(errors_b, errors_b, 0.5).mean()
    expected = 2 * (80 / 8) * k_ab / k_bb
    np.testing.assert_allclose(coupling_ratio(errors_a, errors_b, sigma=0.5), expected, rtol=1e-4)


def test_coupling_ratio_separates_overlapping_from_disjoint_tasks():
    """Proposition 4: with 10:1 imbalance, overlapping errors couple (R_B ≫ 1), distant ones do not (R_B ≪ 1)."""
    rng = np.random.default_rng(5)
    errors_a = rng.normal(size=(400, 7)).astype(np.float32) * 0.2
    overlapping = rng.normal(size=(40, 7)).astype(np.float32) * 0.2
    assert float(coupling_ratio(errors_a, overlapping)) > 5
    assert float(coupling_ratio(errors_a, overlapping + 4.0)) < 1e-3


def test_coupling_ratio_of_two_masks_over_one_mixed_batch_equals_the_separate_sets():
    rng = np.random.default_rng(6)
    mixed = rng.normal(size=(30, 4)).astype(np.float32) * 0.3
    in_a = np.arange(30) % 3 != 0  # 20 majority samples, 10 minority
    kept = np.ones(30, bool)
    kept[[1, 3]] = False  # dropped samples count in neither set, whatever they hold
    mixed[1] = np.nan
    a, b = mixed[in_a & kept], mixed[~in_a & kept]
    expected = 2 * (len(a) / len(b)) * np_kernels(a, b, 0.5).mean() / np_kernels(b, b, 0.5).mean()
    got = coupling_ratio(mixed, mixed, sigma=0.5, where_a=in_a & kept, where_b=~in_a & kept)
    np.testing.assert_allclose(got, expected, rtol=1e-4)
    assert np.isnan(coupling_ratio(mixed, mixed, where_a=in_a, where_b=np.zeros(30, bool)))
