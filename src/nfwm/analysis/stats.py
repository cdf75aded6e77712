"""Statistics over seeds: the paper's tests exactly as it ran them, and robust summaries beside them.

The paper's tests (SciPy defaults, so that the paper's p-values come out to the digit):
    mann_whitney                two groups of seeds, two-sided          scipy.stats.mannwhitneyu
    wilcoxon_greater_than_one   selectivity above 1, one-sided, exact   scipy.stats.wilcoxon
    spearman                    loss vs selectivity, two-sided          scipy.stats.spearmanr
    summary                     median, IQR (25th / 75th percentile), mean, std
    transfer_efficiency         median catch rate / median physics catch rate

Beyond the paper (the rliable recommendations for few-seed comparisons, rliable's definitions
computed with scipy and numpy):
    iqm                         interquartile mean
    bootstrap_ci                percentile bootstrap CI (scipy.stats.bootstrap), stratified over
                                groups of seeds
    probability_of_improvement  P(a > b) + 1/2 P(a = b) = U / (n1 n2)
    performance_profile         fraction of runs scoring above each tau, with a bootstrap band

Every function takes any array-like of numbers (a list, numpy, torch on the CPU)
and survives n = 0, 1, 2, 3 (the quick preset runs 3 seeds): where a test or a
statistic is undefined it returns NaN instead of raising. docs/statistics.md
lists each call and the paper's numbers it reproduces.
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable

import numpy as np
import scipy
import scipy.stats

NAN = float("nan")


def scipy_version() -> str:
    """The SciPy version in use; store it beside p-values, whose defaults have changed between releases."""
    return scipy.__version__


def as_array(x) -> np.ndarray:
    """A 1-D float64 array of `x` (torch tensors are detached and copied to the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


def finite_or_nan(v) -> float:
    v = float(v)
    return v if np.isfinite(v) else NAN


def mann_whitney(a, b) -> dict:
    """Two-sided Mann-Whitney U test of groups `a` and `b`: {"U": U of a, "p": p}.

    scipy.stats.mannwhitneyu(a, b, alternative="two-sided") with every other
    argument at its default: for 10 vs 10 seeds (or any group of 8 or more, or
    ties) that is the normal approximation with continuity and tie correction,
    so U = 0 gives p = 0.00018, the paper's "p < 0.001". U counts the pairs with
    a_i > b_j, ties as 1/2. An empty group gives U = p = NaN; two groups of one
    identical constant give p = 1 (SciPy's answer, kept).
    """
    a, b = as_array(a), as_array(b)
    if a.size == 0 or b.size == 0:
        return {"U": NAN, "p": NAN}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = scipy.stats.mannwhitneyu(a, b, alternative="two-sided")
    return {"U": finite_or_nan(r.statistic), "p": finite_or_nan(r.pvalue)}


def wilcoxon_greater_than_one(x) -> dict:
    """One-sided Wilcoxon signed-rank test that the values `x` lie above 1: {"W": W+, "p": p}.

    scipy.stats.wilcoxon(x - 1, alternative="greater") with its defaults. Without
    ties or zeros and n <= 50 that is the exact test (n = 10: W+ = 42 gives
    p = 0.0801, W+ = 54 gives p = 0.0020; every p of the paper's selectivities is
    a multiple of 1/1024, the exact test's). With ties or zeros (values exactly 1,
    dropped from the ranks) SciPy 1.17 runs the full sign-flip permutation test
    for n <= 13 and the normal approximation above: deterministic either way.
    W+ is the sum of the ranks of the positive differences. With no value
    different from 1 the test is undefined and W = p = NaN.
    """
    d = as_array(x) - 1.0
    if not np.any(d[np.isfinite(d)] != 0):
        return {"W": NAN, "p": NAN}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = scipy.stats.wilcoxon(d, alternative="greater")
    return {"W": finite_or_nan(r.statistic), "p": finite_or_nan(r.pvalue)}


def spearman(x, y) -> dict:
    """Spearman rank correlation with its two-sided p: {"rho": rho, "p": p}.

    scipy.stats.spearmanr(x, y) with its defaults (the p of the t approximation:
    n = 10 with sum d^2 = 206 gives rho = -0.25, p = 0.4888 as in the paper).
    Undefined cases come back as NaN: fewer than 2 pairs or a constant input
    (rho and p), and 2 pairs (p).
    """
    x, y = as_array(x), as_array(y)
    if x.size != y.size:
        raise ValueError(f"x and y differ in length: {x.size} vs {y.size}")
    if x.size < 2:
        return {"rho": NAN, "p": NAN}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = scipy.stats.spearmanr(x, y)
    return {"rho": finite_or_nan(r.statistic), "p": finite_or_nan(r.pvalue)}


def summary(x) -> dict:
    """Median, mean, std, IQR bounds and n of the values `x`.

    The IQR bounds are the 25th and 75th percentiles with numpy's default
    (linear) interpolation. std is numpy's default, the population std (ddof=0):
    the paper does not say which, and its catch-rate macros (10 seeds, rates in
    steps of 1/100) admit integer data under either choice, so nothing in its
    numbers overrules numpy's default. NaN values are not dropped: a NaN in gives
    NaN out, so a failed seed shows instead of vanishing. n = 0 gives NaN.
    """
    x = as_array(x)
    if x.size == 0:
        return {"median": NAN, "mean": NAN, "std": NAN, "iqr_low": NAN, "iqr_high": NAN, "n": 0}
    low, high = np.percentile(x, [25, 75])
    return {
        "median": float(np.median(x)),
        "mean": float(np.mean(x)),
        "std": float(np.std(x)),
        "iqr_low": float(low),
        "iqr_high": float(high),
        "n": int(x.size),
    }


def transfer_efficiency(model_rates, physics_rates, axis: int | None = None) -> float:
    """Median catch rate of a world model's policies over the median of the physics baseline's.

    0.815 / 0.890 = 91.6% (the paper's neural field), 0.460 / 0.890 = 51.7% (its
    VAE-LSTM). NaN when either group is empty or the physics median is 0. With `axis`, the
    ratio of every row of two arrays of rows (how scipy.stats.bootstrap calls it, vectorised).
    """
    if axis is not None:
        m, p = np.median(model_rates, axis=axis), np.median(physics_rates, axis=axis)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(p != 0, m / np.where(p != 0, p, 1.0), NAN)
    m, p = as_array(model_rates), as_array(physics_rates)
    if m.size == 0 or p.size == 0:
        return NAN
    denom = float(np.median(p))
    return float(np.median(m)) / denom if denom != 0 else NAN


def iqm(x, axis: int | None = None) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy.stats.trim_mean(x, 0.25), as in rliable).

    For n < 4 nothing is trimmed and it is the plain mean. n = 0 gives NaN. With `axis`, one
    value per row (how scipy.stats.bootstrap calls it, vectorised).
    """
    if axis is not None:
        return scipy.stats.trim_mean(np.asarray(x, dtype=np.float64), 0.25, axis=axis)
    x = as_array(x)
    return float(scipy.stats.trim_mean(x, 0.25)) if x.size else NAN


def _vectorised(stat: Callable) -> bool:
    """Whether stat takes `axis` (numpy's reductions, the functions here): scipy then calls it once."""
    try:
        return "axis" in inspect.signature(stat).parameters
    except (TypeError, ValueError):  # a callable without a signature
        return False


def bootstrap_distribution(groups: list[np.ndarray], stat: Callable, n_boot: int, seed: int) -> np.ndarray:
    """stat of n_boot resamples, each group resampled with replacement within itself at its own size:
    shape (n_boot,) or, for a stat returning k values, (k, n_boot).

    scipy.stats.bootstrap draws the indices: with rng = default_rng(seed), an (n_boot, n) array per
    group in order, so the same seed gives the same resamples whatever stat is. A group of one value
    resamples to itself: it stays fixed (scipy needs two values to resample). `stat` is called once on
    arrays of resamples (rows on the last axis) if it takes `axis`, else once per resample.
    """
    free = [i for i, g in enumerate(groups) if g.size > 1]
    if not free:
        value = np.asarray(stat(*groups), dtype=np.float64)
        return np.repeat(value[..., None], n_boot, axis=-1)
    vectorised = _vectorised(stat)

    def with_fixed(resampled: tuple) -> list:
        out = list(groups)
        for i, r in zip(free, resampled):
            out[i] = r
        return out

    if vectorised:

        def statistic(*resampled, axis=-1):
            batch = resampled[0].shape[:-1]
            full = [g if i in free else np.broadcast_to(g, (*batch, 1)) for i, g in enumerate(with_fixed(resampled))]
            return stat(*full, axis=axis)
    else:

        def statistic(*resampled):
            return stat(*with_fixed(resampled))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a degenerate distribution gives NaN below, not a warning
        res = scipy.stats.bootstrap(
            [groups[i] for i in free],
            statistic,
            n_resamples=n_boot,
            vectorized=vectorised,
            paired=False,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    return np.asarray(res.bootstrap_distribution, dtype=np.float64)


def percentile_interval(boot: np.ndarray, level: float) -> tuple:
    """The (1 - level)/2 and (1 + level)/2 percentiles (numpy's linear rule, as scipy's "percentile"
    method) of a bootstrap distribution along its last axis."""
    alpha = 100.0 * (1.0 - level) / 2.0
    return tuple(np.percentile(boot, [alpha, 100.0 - alpha], axis=-1))


def bootstrap_ci(
    x, stat: Callable[..., float] = np.median, n_boot: int = 10_000, seed: int = 0, level: float = 0.95
) -> dict:
    """Percentile bootstrap confidence interval of `stat` (scipy.stats.bootstrap, method="percentile"),
    deterministic for a given seed.

    x: one array of per-seed values, then stat(resample) is computed n_boot times;
    or a list of arrays (groups, e.g. a world model's seeds and the physics
    baseline's), then the bootstrap is stratified: each group is resampled with
    replacement within itself, at its own size, and stat(g1, g2, ...) receives
    the resampled groups as separate arguments. For example the CI of the transfer
    efficiency is bootstrap_ci([nf_rates, physics_rates], transfer_efficiency);
    for rliable's pooled IQM over tasks, pass stat=lambda *g: iqm(np.concatenate(g)).
    A stat that takes `axis` (np.median, transfer_efficiency, probability_of_improvement)
    is computed for all resamples at once.

    Returns {"estimate": stat of the data, "low", "high", "level", "n_boot", "seed"},
    low and high being the (1 - level)/2 and (1 + level)/2 percentiles of the
    bootstrap distribution. With one value per group the interval collapses to the
    estimate; an empty group, or any NaN among the bootstrap statistics, gives NaN.
    """
    stratified = isinstance(x, (list, tuple)) and len(x) and np.ndim(x[0]) > 0
    groups = [as_array(g) for g in x] if stratified else [as_array(x)]
    out = {"estimate": NAN, "low": NAN, "high": NAN, "level": float(level), "n_boot": int(n_boot), "seed": int(seed)}
    if any(g.size == 0 for g in groups):
        return out
    out["estimate"] = finite_or_nan(stat(*groups))
    boot = bootstrap_distribution(groups, stat, n_boot, seed)
    if np.isnan(boot).any():
        return out
    out["low"], out["high"] = (float(v) for v in percentile_interval(boot, level))
    return out


def probability_of_improvement(a, b, axis: int | None = None) -> float:
    """rliable's probability of improvement P(a > b) + 1/2 P(a = b): the fraction of pairs
    (a_i, b_j) with a_i > b_j, ties counted 1/2; equals U / (n1 n2) of the Mann-Whitney test.

    1.0 when every a beats every b, 0.5 for identical groups; NaN if a group is empty. With
    `axis`, one value per row of two arrays of rows (how scipy.stats.bootstrap calls it, vectorised).
    """
    if axis is not None:
        a, b = np.moveaxis(np.asarray(a, float), axis, -1), np.moveaxis(np.asarray(b, float), axis, -1)
        diff = a[..., :, None] - b[..., None, :]  # (..., n1, n2)
        return ((diff > 0).mean(axis=(-2, -1)) + 0.5 * (diff == 0).mean(axis=(-2, -1)))[()]
    a, b = as_array(a), as_array(b)
    if a.size == 0 or b.size == 0:
        return NAN
    diff = a[:, None] - b[None, :]  # (n1, n2)
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)


TAUS = np.linspace(0.0, 1.0, 101)
"""The thresholds of a catch rate's performance profile."""


def performance_profile(x, taus=TAUS, n_boot: int = 10_000, seed: int = 0, level: float = 0.95) -> dict:
    """rliable's run-score performance profile: for each tau the fraction of runs whose score
    exceeds tau, P(X > tau), with a percentile bootstrap band over the runs (resampled with
    replacement, the seeds' stratified bootstrap for one task), deterministic for a seed.

    Returns {"tau", "profile", "low", "high"} (lists, one value per tau) and "n", "level", "n_boot",
    "seed". NaN scores are dropped (n counts the rest); with none left every list is NaN, with one
    the band collapses to the profile.
    """
    x, taus = as_array(x), as_array(taus)
    x = x[~np.isnan(x)]
    out = {"tau": taus.tolist(), "n": int(x.size), "level": float(level), "n_boot": int(n_boot), "seed": int(seed)}
    if x.size == 0:
        return {**out, "profile": [NAN] * taus.size, "low": [NAN] * taus.size, "high": [NAN] * taus.size}

    def above(g, axis=-1):  # (..., n) -> (n_tau, ...): the thresholds first, as scipy wants a vector statistic
        return np.moveaxis((np.moveaxis(g, axis, -1)[..., None] > taus).mean(axis=-2), -1, 0)

    boot = bootstrap_distribution([x], above, n_boot, seed)  # (n_tau, n_boot)
    low, high = percentile_interval(boot, level)
    return {**out, "profile": above(x).tolist(), "low": low.tolist(), "high": high.tolist()}


def describe(x) -> dict:
    """summary(x) plus the beyond-the-paper IQM and bootstrap 95% CI of the median, for a report row."""
    s = summary(x)
    ci = bootstrap_ci(x, np.median)
    s.update({"iqm": iqm(x), "median_ci_low": ci["low"], "median_ci_high": ci["high"]})
    return s
