"""Intervals for comparing objectives over seeds.

Success rates of a few seeds are summarised by their mean and a Student-t 95% interval over seeds (the seed is the
unit of replication: a different initialisation and batch order, the same dataset), next to the Wilson interval of
the episodes pooled over seeds (which ignores seed-to-seed variation, so it is narrower and only describes the
evaluation noise). Two arms trained with the same seeds are compared by the paired difference, seed by seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats


def t_interval(values: Sequence[float], confidence: float = 0.95) -> dict:
    """{"mean", "ci95": [low, high], "n", "std"} of ``values`` with a Student-t interval over them.

    One value has no spread to estimate: its interval is [nan, nan]."""
    values = np.asarray(values, np.float64)
    n = len(values)
    if n == 0:
        raise ValueError("t_interval of no values")
    mean = float(values.mean())
    if n == 1:
        return {"mean": mean, "ci95": [math.nan, math.nan], "n": 1, "std": math.nan}
    std = float(values.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2, df=n - 1)) * std / math.sqrt(n)
    return {"mean": mean, "ci95": [mean - half, mean + half], "n": n, "std": std}


def paired_difference(treatment: dict[int, float], baseline: dict[int, float], confidence: float = 0.95) -> dict:
    """The mean of ``treatment[s] − baseline[s]`` over the seeds s both have, with its t interval; also the seeds
    used, the per-seed differences and whether the interval excludes 0 (``"excludes_zero"``)."""
    seeds = sorted(set(treatment) & set(baseline))
    if not seeds:
        raise ValueError("paired_difference: the two arms share no seed")
    differences = [treatment[s] - baseline[s] for s in seeds]
    summary = t_interval(differences, confidence)
    low, high = summary["ci95"]
    return {**summary, "seeds": seeds, "differences": differences,
            "excludes_zero": bool(not math.isnan(low) and (low > 0 or high < 0))}


def paired_t_pvalue(differences: Sequence[float]) -> float:
    """Two-sided p-value of the paired t-test that the mean of ``differences`` is 0 (NaN for fewer than two
    values; 1 when every difference is 0, and 0 when they are equal and not 0: no spread to test against)."""
    values = np.asarray(differences, np.float64)
    if len(values) < 2:
        return math.nan
    std = values.std(ddof=1)
    if std == 0:
        return 1.0 if values.mean() == 0 else 0.0
    statistic = values.mean() / (std / math.sqrt(len(values)))
    return float(2 * stats.t.sf(abs(statistic), df=len(values) - 1))


def sign_test(differences: Sequence[float]) -> dict:
    """The exact two-sided sign test of ``differences`` (binomial, p = ½, zero differences dropped):
    {"positive", "negative", "ties", "p"}; p = 1 when no difference is non-zero."""
    values = np.asarray(differences, np.float64)
    positive, negative = int(np.sum(values > 0)), int(np.sum(values < 0))
    trials = positive + negative
    p = 1.0 if trials == 0 else float(min(1.0, 2 * stats.binom.cdf(min(positive, negative), trials, 0.5)))
    return {"positive": positive, "negative": negative, "ties": len(values) - trials, "p": p}


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (NaN entries are left out of the family and stay
    NaN): the k-th smallest of m is multiplied by m − k + 1, made non-decreasing, capped at 1."""
    values = np.asarray(pvalues, np.float64)
    adjusted = np.full(len(values), math.nan)
    finite = np.flatnonzero(np.isfinite(values))
    order = finite[np.argsort(values[finite], kind="stable")]
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * values[index]))
        adjusted[index] = running
    return adjusted.tolist()


def paired_t_power(effect: float, std: float, n: int, level: float = 0.05) -> float:
    """Power of the two-sided paired t-test at ``level`` to detect a mean difference ``effect`` when the paired
    differences have SD ``std``, with ``n`` pairs (the noncentral t distribution); NaN for n < 2 or std NaN."""
    if n < 2 or not math.isfinite(std):
        return math.nan
    if std == 0:
        return 1.0
    df = n - 1
    critical = stats.t.ppf(1 - level / 2, df)
    noncentrality = effect / (std / math.sqrt(n))
    # The lower tail as the upper tail of the mirrored distribution, P(T < -c | δ) = P(T > c | -δ): SciPy's
    # nct.cdf returns NaN far in the tail (noncentrality ≳ 8), where nct.sf stays finite.
    return float(stats.nct.sf(critical, df, noncentrality) + stats.nct.sf(critical, df, -noncentrality))
