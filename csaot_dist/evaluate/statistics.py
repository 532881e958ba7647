"""Intervals and comparisons of results, as the field reports them (Agarwal et al. 2021, rliable).

``bootstrap_ci`` is a seeded percentile bootstrap of the mean (95 % by default: the 2.5th and 97.5th
percentiles of the means of ``n_boot`` resamples with replacement); ``seed_means_ci`` the same over
per-seed means (the unit of replication when several training seeds exist); ``iqm`` / ``iqm_ci`` the
interquartile mean with a bootstrap over seeds; ``probability_of_improvement`` P(X > Y) over runs;
``difference_ci`` the difference of two methods' means with a bootstrap over each method's runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def bootstrap_ci(
    values: Sequence[float] | np.ndarray, confidence: float = 0.95, n_boot: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of ``values``: resample ``len(values)`` values with
    replacement ``n_boot`` times (a generator seeded with ``seed``, so the interval is reproducible),
    and return the (1 − confidence)/2 and (1 + confidence)/2 quantiles of the resamples' means.
    All-equal data (one value included) gives the zero-width interval (mean, mean)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    chunk = max(1, 2_000_000 // x.size)  # bounded memory for long lists
    for i in range(0, n_boot, chunk):
        k = min(chunk, n_boot - i)
        means[i : i + k] = x[rng.integers(0, x.size, size=(k, x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


def seed_means_ci(
    per_seed: Mapping[object, Sequence[float]] | Sequence[Sequence[float]],
    confidence: float = 0.95,
    n_boot: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(mean, lo, hi) over per-seed means: each seed's values are averaged first, then the seeds'
    means are bootstrapped (the CI says how much another set of training seeds could move the mean)."""
    groups = list(per_seed.values()) if isinstance(per_seed, Mapping) else list(per_seed)
    if not groups or any(len(g) == 0 for g in groups):
        raise ValueError("seed_means_ci needs at least one seed, each with at least one value")
    means = np.array([np.mean(g) for g in groups], dtype=np.float64)
    lo, hi = bootstrap_ci(means, confidence, n_boot, seed)
    return float(means.mean()), lo, hi


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"): the
    mean of the middle 50 % of the values, each value weighted by how much of it lies in [25 %, 75 %]
    of the sorted sample (so it is defined for any count, and equals the mean of the middle half when
    the count is a multiple of 4). Robust to one collapsed seed, unlike the mean; less noisy than the median."""
    x = np.sort(np.asarray(values, dtype=np.float64).ravel())
    n = x.size
    if n == 0:
        raise ValueError("iqm needs at least one value")
    # Value i covers [i/n, (i+1)/n) of the sample; its weight is the part of that inside [0.25, 0.75).
    lo, hi = np.arange(n) / n, np.arange(1, n + 1) / n
    w = np.clip(np.minimum(hi, 0.75) - np.maximum(lo, 0.25), 0.0, None)
    return float((w * x).sum() / w.sum())


def iqm_ci(
    per_seed: Sequence[Sequence[float]], confidence: float = 0.95, n_boot: int = 2_000, seed: int = 0
) -> tuple[float, float, float]:
    """(IQM, lo, hi) of the pooled values of all seeds, with a percentile bootstrap that resamples seeds
    (each resample pools the episodes of the seeds it drew), as rliable's stratified bootstrap does over runs."""
    groups = [np.asarray(g, np.float64) for g in per_seed]
    if not groups or any(g.size == 0 for g in groups):
        raise ValueError("iqm_ci needs at least one seed, each with at least one value")
    point = iqm(np.concatenate(groups))
    if len(groups) == 1:
        return point, point, point
    rng = np.random.default_rng(seed)
    boots = [iqm(np.concatenate([groups[i] for i in rng.integers(0, len(groups), len(groups))])) for _ in range(n_boot)]
    lo, hi = np.quantile(boots, [(1 - confidence) / 2, (1 + confidence) / 2])
    return point, float(lo), float(hi)


def probability_of_improvement(
    x: Sequence[float], y: Sequence[float], confidence: float = 0.95, n_boot: int = 2_000, seed: int = 0
) -> tuple[float, float, float]:
    """(P(X > Y), lo, hi): the chance that a run of method X scores above a run of method Y (ties count
    half; the Mann–Whitney U statistic over all pairs, as in rliable), with a percentile bootstrap over
    each method's runs (e.g. seeds' mean EL)."""
    a, b = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if a.size == 0 or b.size == 0:
        raise ValueError("probability_of_improvement needs at least one run of each method")

    def p(u: np.ndarray, v: np.ndarray) -> float:
        d = u[:, None] - v[None, :]
        return float(((d > 0) + 0.5 * (d == 0)).mean())

    rng = np.random.default_rng(seed)
    boots = [p(a[rng.integers(0, a.size, a.size)], b[rng.integers(0, b.size, b.size)]) for _ in range(n_boot)]
    lo, hi = np.quantile(boots, [(1 - confidence) / 2, (1 + confidence) / 2])
    return p(a, b), float(lo), float(hi)


def difference_ci(
    x: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    n_boot: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(mean(X) − mean(Y), lo, hi): the percentile bootstrap of the difference, each method's runs (e.g. seeds'
    mean EL) resampled with replacement on their own, as they are independent samples (not paired by seed)."""
    a, b = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    if a.size == 0 or b.size == 0:
        raise ValueError("difference_ci needs at least one run of each method")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    rng = np.random.default_rng(seed)
    diffs = a[rng.integers(0, a.size, (n_boot, a.size))].mean(1) - b[rng.integers(0, b.size, (n_boot, b.size))].mean(1)
    lo, hi = np.quantile(diffs, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(a.mean() - b.mean()), float(lo), float(hi)
