"""Statistics over seeds: the paper's tests exactly as it ran them, and robust summaries beside them.

The paper's tests (SciPy defaults, so that the paper's p-values come out to the digit):
    mann_whitney                two groups of seeds, two-sided          scipy.stats.mannwhitneyu
    wilcoxon_greater_than_one   selectivity above 1, one-sided, exact   scipy.stats.wilcoxon
    spearman                    loss vs selectivity, two-sided          scipy.stats.spearmanr
    summary                     median, IQR (25th / 75th percentile), mean, std
    transfer_efficiency         median catch rate / median physics catch rate

Beyond the paper (the rliable recommendations for few-seed comparisons):
    iqm                         interquartile mean
    bootstrap_ci                percentile bootstrap CI, stratified over groups of seeds
    probability_of_improvement  P(a > b) = U / (n1 n2)

Every function takes any array-like of numbers (a list, numpy, torch on the CPU)
and survives n = 0, 1, 2, 3 (the quick preset runs 3 seeds): where a test or a
statistic is undefined it returns NaN instead of raising. docs/statistics.md
lists each call and the paper's numbers it reproduces.
"""

from __future__ import annotations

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


def transfer_efficiency(model_rates, physics_rates) -> float:
    """Median catch rate of a world model's policies over the median of the physics baseline's.

    0.815 / 0.890 = 91.6% (the paper's neural field), 0.460 / 0.890 = 51.7% (its
    VAE-LSTM). NaN when either group is empty or the physics median is 0.
    """
    m, p = as_array(model_rates), as_array(physics_rates)
    if m.size == 0 or p.size == 0:
        return NAN
    denom = float(np.median(p))
    return float(np.median(m)) / denom if denom != 0 else NAN


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy.stats.trim_mean(x, 0.25), as in rliable).

    For n < 4 nothing is trimmed and it is the plain mean. n = 0 gives NaN.
    """
    x = as_array(x)
    return float(scipy.stats.trim_mean(x, 0.25)) if x.size else NAN


def bootstrap_ci(
    x, stat: Callable[..., float] = np.median, n_boot: int = 10_000, seed: int = 0, level: float = 0.95
) -> dict:
    """Percentile bootstrap confidence interval of `stat`, deterministic for a given seed.

    x: one array of per-seed values, then stat(resample) is computed n_boot times;
    or a list of arrays (groups, e.g. a world model's seeds and the physics
    baseline's), then the bootstrap is stratified: each group is resampled with
    replacement within itself, at its own size, and stat(g1, g2, ...) receives
    the resampled groups as separate arguments. For example the CI of the transfer
    efficiency is bootstrap_ci([nf_rates, physics_rates], transfer_efficiency);
    for rliable's pooled IQM over tasks, pass stat=lambda *g: iqm(np.concatenate(g)).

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
    rng = np.random.default_rng(seed)
    # Index draws first, per group in order: the same seed gives the same resamples whatever stat is.
    idx = [rng.integers(0, g.size, size=(n_boot, g.size)) for g in groups]  # each (n_boot, n_g)
    boot = np.array([stat(*(g[i[k]] for g, i in zip(groups, idx))) for k in range(n_boot)], dtype=np.float64)
    if np.isnan(boot).any():
        return out
    alpha = 100.0 * (1.0 - level) / 2.0
    out["low"], out["high"] = (float(v) for v in np.percentile(boot, [alpha, 100.0 - alpha]))
    return out


def probability_of_improvement(a, b) -> float:
    """P(a > b): the fraction of pairs (a_i, b_j) with a_i > b_j, ties counted 1/2; equals U / (n1 n2).

    1.0 when every a beats every b, 0.5 for identical groups; NaN if a group is empty.
    """
    a, b = as_array(a), as_array(b)
    if a.size == 0 or b.size == 0:
        return NAN
    diff = a[:, None] - b[None, :]  # (n1, n2)
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)


def describe(x) -> dict:
    """summary(x) plus the beyond-the-paper IQM and bootstrap 95% CI of the median, for a report row."""
    s = summary(x)
    ci = bootstrap_ci(x, np.median)
    s.update({"iqm": iqm(x), "median_ci_low": ci["low"], "median_ci_high": ci["high"]})
    return s
