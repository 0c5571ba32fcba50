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
