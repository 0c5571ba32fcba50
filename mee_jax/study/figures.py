"""The figures of a study of objectives: error distributions, training curves, paired differences, success
against α, gradient scales, a σ×α sensitivity grid.

* :func:`plot_error_distributions` — held-out action errors of each arm in one shared PCA plane (the paper's
  Figure "PCA visualization of action error distributions"), with each arm's quadratic Rényi entropy, and the
  per-dimension marginals beneath.
* :func:`plot_training_curves` — logged metrics against the training step, mean and min–max band over seeds.
* :func:`plot_forest` — paired differences of success against the MSE arm per regime, with intervals.
* :func:`plot_success_against_alpha` — success against the loss weight α, MSE at α = 0.
* :func:`plot_gradient_scales` — the gradient-norm ratio each "MSE at T-MEE's scale" run measured, per seed.
* :func:`plot_held_out_by_seed` — every run's held-out error metrics (MSE, entropy) per regime and arm.
* :func:`plot_sensitivity_grid` — one number per (σ, α) as an annotated heat map (the hyperparameter sensitivity).

Every plot function writes a PNG (dpi 120), closes its figure and returns the path. Matplotlib is imported only
when a figure is drawn, with the non-interactive Agg backend, so that headless jobs and tests need no display.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from mee_jax.diagnostics import renyi_entropy
from mee_jax.training.metrics import pyplot

_DPI = 120
_BINS = 40


# ----------------------------------------------------------------------------------------------------------------
# PCA of error sets


def pca_fit(errors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The top two principal directions of an error set, for projecting several arms onto one common plane.

    Uses the SVD of the centred matrix (no covariance matrix is formed). The sign of each direction is made
    deterministic, so that figures of reruns are not mirrored: each row's entry of largest magnitude is positive.
    With fewer than two directions (D == 1), the missing rows are zeros with variance 0.

    Args:
      errors: (N, D) float, N ≥ 1 samples.

    Returns:
      mean: (D,). components: (2, D), unit rows (or zero rows past min(N, D)). variance: (2,), the variance
      along each direction with ddof=1 (0 when N == 1).
    """
    errors = np.asarray(errors, np.float64)  # (N, D)
    if errors.ndim != 2 or errors.shape[0] < 1 or errors.shape[1] < 1:
        raise ValueError(f"errors must be (N, D) with N, D >= 1, got shape {errors.shape}")
    count, dim = errors.shape
    mean = errors.mean(axis=0)  # (D,)
    _, singular, right = np.linalg.svd(errors - mean, full_matrices=False)  # singular (K,), right (K, D)
    kept = min(2, singular.shape[0])
    components = np.zeros((2, dim))  # (2, D)
    components[:kept] = right[:kept]
    variance = np.zeros(2)  # (2,)
    variance[:kept] = singular[:kept] ** 2 / max(count - 1, 1)
    for row in components[:kept]:
        if row[np.argmax(np.abs(row))] < 0:
            row *= -1.0
    return mean, components, variance


def pca_project(errors: np.ndarray, mean: np.ndarray, components: np.ndarray) -> np.ndarray:
    """Coordinates (N, 2) of errors (N, D) along components (2, D) about mean (D,)."""
    return (np.asarray(errors, np.float64) - mean) @ np.asarray(components).T


def renyi_entropies(errors_by_arm: dict[str, np.ndarray], sigma: float) -> dict[str, float]:
    """Quadratic Rényi entropy H₂ (nats) of each arm's error set (N_arm, D), with Parzen kernel width sigma.

    A lower H₂ means a more compact error distribution, which is what the MEE objectives aim for; the value is
    a differential entropy (see :func:`mee_jax.diagnostics.renyi_entropy`), so it may be negative.
    """
    return {arm: float(renyi_entropy(jnp.asarray(errors), sigma=sigma)) for arm, errors in errors_by_arm.items()}


# ----------------------------------------------------------------------------------------------------------------
# Shared plotting helpers


def _save(figure, out: str | pathlib.Path) -> pathlib.Path:
    """Writes the figure as a PNG (creating the folder), closes it, and returns the path."""
    plt = pyplot()
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=_DPI, bbox_inches="tight")  # long tick labels and outside legends stay in
    plt.close(figure)
    return out


def _no_data(out: str | pathlib.Path, title: str) -> pathlib.Path:
    """A figure that says "no data", so that a report always has an image where it expects one."""
    plt = pyplot()
    figure, axis = plt.subplots(figsize=(5, 3))
    axis.text(0.5, 0.5, "no data", ha="center", va="center", fontsize=14, transform=axis.transAxes)
    axis.set_axis_off()
    axis.set_title(title)
    return _save(figure, out)


def _padded_limits(values: np.ndarray, pad: float = 0.1) -> tuple[float, float]:
    """The 1st–99th percentile range of values (M,), widened by pad of its span on each side (0.5 if empty span).

    Percentiles rather than the extremes keep a few outliers from shrinking the bulk to a dot.
    """
    low, high = np.percentile(values, [1.0, 99.0])
    span = high - low
    margin = pad * span if span > 0 else 0.5
    return float(low - margin), float(high + margin)


def _display(name: str, labels: dict[str, str] | None) -> str:
    """The display name of a metric key or an arm: labels[name] when given, else the name itself."""
    return (labels or {}).get(name, name)


# ----------------------------------------------------------------------------------------------------------------
# Error distributions


def _checked_error_sets(errors_by_arm: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The arms' error sets as float64 (N_arm, D) arrays, checked non-empty and of one common D."""
    if not errors_by_arm:
        raise ValueError("errors_by_arm is empty")
    arrays = {arm: np.asarray(errors, np.float64) for arm, errors in errors_by_arm.items()}
    dims = {arm: errors.shape[-1] if errors.ndim == 2 else None for arm, errors in arrays.items()}
    bad = {arm: errors.shape for arm, errors in arrays.items() if errors.ndim != 2 or errors.shape[0] < 1}
    if bad:
        raise ValueError(f"each arm's errors must be (N, D) with N >= 1; got {bad}")
    if len(set(dims.values())) != 1:
        raise ValueError(f"all arms must have the same action dimension, got {dims}")
    return arrays


def plot_error_distributions(
    errors_by_arm: dict[str, np.ndarray],
    out: str | pathlib.Path,
    *,
    sigma: float,
    dim_names: Sequence[str] | None = None,
    title: str = "",
) -> pathlib.Path:
    """Each arm's held-out action errors in one shared PCA plane (top row), and per-dimension marginals (bottom).

    The PCA is fitted once on all arms' errors together, so that every panel shows the same plane and the
    arms' shapes can be compared directly. Top panels are 2-D densities on common axis limits (the 1st–99th
    percentiles of all projected points, padded; the outer tails fall outside) and one shared log colour scale,
    each titled with the arm's quadratic Rényi entropy H₂ at Parzen width sigma. Bottom panels overlay the arms'
    density histograms of each action dimension on common bins, with a log count axis that shows the tails.

    Args:
      errors_by_arm: arm → (N_arm, D) action errors (prediction − expert, normalised units).
      out: the PNG to write. sigma: Parzen kernel width for H₂. dim_names: D names (default "0".."D-1").
    """
    from matplotlib.colors import LogNorm

    plt = pyplot()
    arrays = _checked_error_sets(errors_by_arm)
    arms = list(arrays)
    dim = next(iter(arrays.values())).shape[1]
    names = [str(index) for index in range(dim)] if dim_names is None else [str(name) for name in dim_names]
    if len(names) != dim:
        raise ValueError(f"dim_names has {len(names)} names for {dim} action dimensions")

    pooled = np.concatenate(list(arrays.values()))  # (ΣN, D)
    mean, components, variance = pca_fit(pooled)
    total = float(np.var(pooled, axis=0, ddof=1).sum()) if pooled.shape[0] > 1 else 0.0
    share = 100.0 * variance / total if total > 0 else np.zeros(2)  # (2,) % of all variance
    projected = {arm: pca_project(errors, mean, components) for arm, errors in arrays.items()}  # arm → (N, 2)
    everything = np.concatenate(list(projected.values()))  # (ΣN, 2)
    limits = [_padded_limits(everything[:, axis]) for axis in range(2)]
    densities = {arm: np.histogram2d(points[:, 0], points[:, 1], bins=_BINS, range=limits, density=True)
                 for arm, points in projected.items()}  # arm → ((bins, bins) density, x edges, y edges)
    positive = np.concatenate([hist[0][hist[0] > 0] for hist in densities.values()])
    low, high = (positive.min(), positive.max()) if positive.size else (1e-3, 1.0)
    norm = LogNorm(vmin=low, vmax=high if high > low else low * 10.0)
    entropies = renyi_entropies(arrays, sigma)

    width = max(3.2 * len(arms) + 1.0, 1.9 * dim, 6.0)
    figure = plt.figure(figsize=(width, 6.8), layout="constrained")
    top, bottom = figure.subfigures(2, 1, height_ratios=[1.35, 1.0])
    plane_axes = np.atleast_1d(top.subplots(1, len(arms), sharex=True, sharey=True))
    for axis, arm in zip(plane_axes, arms):
        hist, x_edges, y_edges = densities[arm]
        mesh = axis.pcolormesh(x_edges, y_edges, np.ma.masked_equal(hist.T, 0.0), norm=norm, cmap="viridis")
        axis.set(xlim=limits[0], ylim=limits[1], title=f"{arm}\nH₂ = {entropies[arm]:.3f}",
                 xlabel=f"PC1 ({share[0]:.0f}% var)")
    plane_axes[0].set_ylabel(f"PC2 ({share[1]:.0f}%)")
    top.colorbar(mesh, ax=list(plane_axes), label="density", shrink=0.9)

    dim_axes = np.atleast_1d(bottom.subplots(1, dim))
    colours = {arm: f"C{index % 10}" for index, arm in enumerate(arms)}
    for index, (axis, name) in enumerate(zip(dim_axes, names)):
        edges = np.linspace(*_padded_limits(pooled[:, index], pad=0.05), _BINS + 1)
        for arm, errors in arrays.items():
            axis.hist(errors[:, index], bins=edges, density=True, histtype="step", log=True,
                      color=colours[arm], label=arm)
        axis.set_title(name, fontsize=9)
        axis.tick_params(labelsize=7)
    dim_axes[0].set_ylabel("density")
    bottom.supxlabel("action error per dimension (normalised)", fontsize=9)
    handles, names_shown = dim_axes[0].get_legend_handles_labels()
    bottom.legend(handles, names_shown, loc="outside right center", fontsize=8)  # beside, not over, the bins
    if title:
        figure.suptitle(title)
    return _save(figure, out)


# ----------------------------------------------------------------------------------------------------------------
# Training curves


def _seed_band(seeds: list[list[dict]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max over seeds of metric key at the steps that every seed logged it (rows without it skipped).

    Only common steps are used so that the mean at a step is never over a changing subset of seeds. A step
    logged twice by one seed (a resumed run) takes the later row. Returns (steps, mean, low, high), each (T,),
    T = 0 when some seed never logged the key.
    """
    per_seed = []
    for rows in seeds:
        logged = {int(row["step"]): float(row[key]) for row in rows if row.get(key) is not None}
        per_seed.append(logged)
    if not per_seed:
        empty = np.zeros(0)
        return empty, empty, empty, empty
    steps = sorted(set.intersection(*(set(logged) for logged in per_seed)))
    values = np.array([[logged[step] for step in steps] for logged in per_seed]).reshape(len(per_seed), -1)
    return np.asarray(steps, np.int64), values.mean(axis=0), values.min(axis=0), values.max(axis=0)


def plot_training_curves(
    curves: dict[str, list[list[dict]]],
    out: str | pathlib.Path,
    *,
    keys: Sequence[str] = ("val_mse", "val_entropy"),
    labels: dict[str, str] | None = None,
    title: str = "",
) -> pathlib.Path:
    """One panel per metric key: each arm's mean over seeds against the step, with the min–max band of the seeds.

    Args:
      curves: arm → one list per seed of metric rows (dicts with "step" and some of the keys, as in metrics.jsonl).
      keys: metrics to draw; a key that no arm logged is left out, and a figure saying "no data" is written when
        none was logged.
      labels: display names, looked up for both the metric keys (a panel's y label) and the arms (the legend);
        a name not in it is shown as it is.
    """
    plt = pyplot()
    bands = {key: {arm: band for arm, seeds in curves.items() if (band := _seed_band(seeds, key))[0].size}
             for key in keys}
    drawn = [key for key in keys if bands[key]]
    if not drawn:
        return _no_data(out, title)
    figure, axes = plt.subplots(1, len(drawn), figsize=(4.8 * len(drawn), 3.6), squeeze=False, layout="constrained")
    colours = {arm: f"C{index % 10}" for index, arm in enumerate(curves)}
    for axis, key in zip(axes[0], drawn):
        for arm, (steps, mean, low, high) in bands[key].items():
            axis.plot(steps, mean, color=colours[arm], label=_display(arm, labels))
            axis.fill_between(steps, low, high, color=colours[arm], alpha=0.2, linewidth=0)
        axis.set(xlabel="training step", ylabel=_display(key, labels))
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    if title:
        figure.suptitle(title)
    return _save(figure, out)


# ----------------------------------------------------------------------------------------------------------------
# Paired differences, success against α, gradient scales


def plot_forest(
    differences: dict[str, dict[str, tuple[float, float, float]]], out: str | pathlib.Path, *, title: str = ""
) -> pathlib.Path:
    """A forest plot: one panel per regime, one row per arm, its mean paired difference of success to the
    reference (a dot) and the 95% interval (a bar), in percentage points, with the line of no difference.
    An arm of one seed (NaN interval) is drawn as a hollow dot.

    Args:
      differences: regime → arm → (mean, low, high) as success-rate differences (fractions).
    """
    plt = pyplot()
    if not differences:
        return _no_data(out, title)
    arms = list(dict.fromkeys(arm for by_arm in differences.values() for arm in by_arm))
    # Shared axes: the regimes' differences read on one scale.
    figure, axes = plt.subplots(1, len(differences), figsize=(1.6 + 3.0 * len(differences), 0.9 + 0.45 * len(arms)),
                                sharex=True, sharey=True, layout="constrained", squeeze=False)
    rows = np.arange(len(arms))[::-1]  # the first arm on top
    for axis, (regime, by_arm) in zip(axes[0], differences.items()):
        for row, arm in zip(rows, arms):
            if arm not in by_arm:
                continue
            mean, low, high = (100 * value for value in by_arm[arm])
            if math.isfinite(low):
                axis.plot([low, high], [row, row], color="C0", linewidth=2)
                axis.plot(mean, row, "o", color="C0")
            else:
                axis.plot(mean, row, "o", markerfacecolor="none", color="C0")
        axis.axvline(0.0, color="black", linewidth=0.8)
        axis.set_title(regime, fontsize=9)
        axis.set_xlabel("Δ success (points)")
        axis.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(rows, arms)
    axes[0][0].set_ylim(-0.6, len(arms) - 0.4)
    if title:
        figure.suptitle(title, fontsize=10)
    return _save(figure, out)


def plot_success_against_alpha(
    series: dict[str, dict[float, tuple[float, float, float]]], out: str | pathlib.Path, *, title: str = ""
) -> pathlib.Path:
    """Success (mean, 95% interval) against the loss weight α, one line per series; α = 0 (the MSE arm) is drawn
    at the left end of a symlog axis, so it sits beside α = 0.01 … 1.

    Args:
      series: name → α → (mean, low, high) success rates.
    """
    plt = pyplot()
    if not series:
        return _no_data(out, title)
    figure, axis = plt.subplots(figsize=(5.6, 3.6), layout="constrained")
    for index, (name, points) in enumerate(series.items()):
        alphas = sorted(points)
        means = np.array([points[a][0] for a in alphas])
        lows = np.array([points[a][1] for a in alphas])
        highs = np.array([points[a][2] for a in alphas])
        spread = np.where(np.isfinite(lows), [means - lows, highs - means], 0.0)
        axis.errorbar(alphas, means, yerr=spread, marker="o", capsize=3, color=f"C{index % 10}", label=name)
    positive = [a for points in series.values() for a in points if a > 0]
    axis.set_xscale("symlog", linthresh=min(positive) if positive else 1.0)
    axis.set(ylim=(0, 1), xlabel="α (0: MSE alone)", ylabel="success rate", title=title)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(figure, out)


def plot_gradient_scales(
    scales: dict[str, dict[int, float]], out: str | pathlib.Path, *, title: str = ""
) -> pathlib.Path:
    """The measured gradient-norm ratio r of each run, one column of points per group (seeds labelled), with the
    line r = 1 (the regulariser would not have changed the gradient's norm).

    Args:
      scales: group name (regime / arm) → seed → r.
    """
    plt = pyplot()
    if not scales:
        return _no_data(out, title)
    figure, axis = plt.subplots(figsize=(1.8 + 1.3 * len(scales), 3.6), layout="constrained")
    for column, (group, by_seed) in enumerate(scales.items()):
        seeds = sorted(by_seed)
        offsets = np.linspace(-0.15, 0.15, len(seeds)) if len(seeds) > 1 else np.zeros(1)
        axis.plot(column + offsets, [by_seed[s] for s in seeds], "o", color="C1")
        for offset, seed in zip(offsets, seeds):
            axis.annotate(str(seed), (column + offset, by_seed[seed]), xytext=(4, 0), textcoords="offset points",
                          fontsize=7, va="center")
    axis.axhline(1.0, color="black", linewidth=0.8)
    axis.set_xticks(range(len(scales)), list(scales), rotation=20, ha="right", fontsize=8)
    axis.set_xlim(-0.6, len(scales) - 0.4)
    axis.set(ylabel="r (one point per seed)", title=title)
    axis.grid(axis="y", alpha=0.3)
    return _save(figure, out)


def plot_held_out_by_seed(
    values: dict[str, dict[str, dict[str, list[float]]]], out: str | pathlib.Path, *, title: str = ""
) -> pathlib.Path:
    """Held-out error metrics of every run: one row of panels per metric, one panel per regime, one row per arm
    with a dot per seed and a bar at the arm's mean. It shows the spread over seeds that an arm's mean hides, and
    whether an objective moves the error it is trained on.

    Args:
      values: metric label → regime → arm → the per-seed values.
    """
    plt = pyplot()
    if not values:
        return _no_data(out, title)
    regimes = list(dict.fromkeys(regime for by_regime in values.values() for regime in by_regime))
    arms = list(dict.fromkeys(arm for by_regime in values.values() for by_arm in by_regime.values() for arm in by_arm))
    figure, axes = plt.subplots(len(values), len(regimes), figsize=(1.6 + 3.0 * len(regimes),
                                                                    0.6 + (0.5 + 0.4 * len(arms)) * len(values)),
                                sharey=True, layout="constrained", squeeze=False)
    rows = np.arange(len(arms))[::-1]  # the first arm on top
    for panels, (metric, by_regime) in zip(axes, values.items()):
        for axis, regime in zip(panels, regimes):
            for row, arm in zip(rows, arms):
                seeds = np.asarray(by_regime.get(regime, {}).get(arm, []), float)
                if seeds.size == 0:
                    continue
                jitter = np.linspace(-0.15, 0.15, seeds.size) if seeds.size > 1 else np.zeros(1)
                axis.plot(seeds, row + jitter, "o", color="C0", alpha=0.5, markersize=3)
                axis.plot([seeds.mean()] * 2, [row - 0.3, row + 0.3], color="black", linewidth=1.5)
            axis.set_title(regime, fontsize=9)
            axis.set_xlabel(metric, fontsize=8)
            axis.grid(axis="x", alpha=0.3)
        panels[0].set_yticks(rows, arms, fontsize=8)
        panels[0].set_ylim(-0.6, len(arms) - 0.4)
    if title:
        figure.suptitle(title, fontsize=10)
    return _save(figure, out)


def plot_paired_seeds(
    pairs: dict[str, tuple[dict[int, float], dict[int, float]]], out: str | pathlib.Path, *,
    labels: tuple[str, str] = ("before", "after"), title: str = "",
) -> pathlib.Path:
    """One panel per group: each seed's success rate under two conditions, joined by a line, so that a paired
    difference reads as the slope of the lines (mostly up, mostly down, or crossing) rather than as two means.

    Args:
      pairs: group name → (seed → rate in [0, 1] under ``labels[0]``, seed → rate under ``labels[1]``); seeds
        present in only one of the two are left out.
    """
    plt = pyplot()
    if not pairs:
        return _no_data(out, title)
    figure, axes = plt.subplots(1, len(pairs), figsize=(1.2 + 2.2 * len(pairs), 3.4), sharey=True,
                                layout="constrained", squeeze=False)
    for axis, (group, (first, second)) in zip(axes[0], pairs.items()):
        seeds = sorted(set(first) & set(second))
        for seed in seeds:
            rising = second[seed] >= first[seed]
            axis.plot([0, 1], [first[seed], second[seed]], marker="o", color="C2" if rising else "C3", alpha=0.8)
            axis.annotate(f"{seed}", (1, second[seed]), xytext=(4, 0), textcoords="offset points", fontsize=7,
                          va="center")
        if seeds:
            axis.plot([0, 1], [np.mean([first[s] for s in seeds]), np.mean([second[s] for s in seeds])],
                      color="black", linewidth=3, label="mean")
        axis.set_xticks([0, 1], labels)
        axis.set_xlim(-0.3, 1.3)
        axis.set_title(group, fontsize=9)
        axis.grid(axis="y", alpha=0.3)
    axes[0][0].set(ylim=(0, 1), ylabel="success rate (one line per seed)")
    axes[0][0].legend(fontsize=8, loc="upper left")
    if title:
        figure.suptitle(title)
    return _save(figure, out)


# ----------------------------------------------------------------------------------------------------------------
# Sensitivity grid


def _sensitivity_matrix(values: dict[tuple[float, float], float]) -> tuple[list[float], list[float], np.ndarray]:
    """(sigmas, alphas, grid): the sorted unique σ and α, and grid (n_σ, n_α) with grid[i, j] = values[(σ_i, α_j)],
    NaN where a pair is missing (or its value is None)."""
    sigmas = sorted({float(sigma) for sigma, _ in values})
    alphas = sorted({float(alpha) for _, alpha in values})
    grid = np.full((len(sigmas), len(alphas)), np.nan)
    for (sigma, alpha), value in values.items():
        if value is not None:
            grid[sigmas.index(float(sigma)), alphas.index(float(alpha))] = float(value)
    return sigmas, alphas, grid


def plot_sensitivity_grid(
    values: dict[tuple[float, float], float],
    out: str | pathlib.Path,
    *,
    label: str,
    title: str = "",
) -> pathlib.Path:
    """A heat map of one number per (σ, α) — σ up the y axis, α along x — each cell annotated, missing cells blank.

    Args:
      values: (sigma, alpha) → value (e.g. a success rate). label: what the value is (the colour bar's label).
    """
    plt = pyplot()
    sigmas, alphas, grid = _sensitivity_matrix(values)
    if not np.isfinite(grid).any():
        return _no_data(out, title)
    figure, axis = plt.subplots(figsize=(1.6 + 0.9 * len(alphas), 1.4 + 0.6 * len(sigmas)), layout="constrained")
    image = axis.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap="viridis")
    low, high = image.norm.vmin, image.norm.vmax
    for (row, column), value in np.ndenumerate(grid):
        if np.isfinite(value):
            bright = high > low and (value - low) / (high - low) > 0.6  # viridis turns yellow near the top
            axis.text(column, row, f"{value:.2f}", ha="center", va="center", fontsize=8,
                      color="black" if bright else "white")
    axis.set_xticks(range(len(alphas)), [f"{alpha:g}" for alpha in alphas])
    axis.set_yticks(range(len(sigmas)), [f"{sigma:g}" for sigma in sigmas])
    axis.set(xlabel="α (loss weight)", ylabel="σ (kernel width)", title=title)
    figure.colorbar(image, ax=axis, label=label)
    return _save(figure, out)
