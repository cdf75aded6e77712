"""The statistics against SciPy and numpy directly, and against the paper's own numbers,
rebuilt from data constructed to have the paper's U, W+ and rank differences."""

import math

import numpy as np
import pytest
import scipy
import scipy.stats
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nfwm.analysis import stats

samples = st.lists(st.floats(-10, 10, allow_nan=False), min_size=1, max_size=12)


def groups_with_u(u, n=10, m=10):
    """Two groups without ties whose Mann-Whitney U (pairs a_i > b_j) is `u`."""
    below, rest = [], u  # below[k]: how many b values a's k-th value exceeds
    for _ in range(n):
        below.append(min(m, rest))
        rest -= below[-1]
    a = np.array([c + 0.5 + 1e-3 * k for k, c in enumerate(sorted(below))])
    return a, np.arange(1.0, m + 1.0)


def values_with_positive_rank_sum(w_plus, n=10):
    """n values around 1 whose differences from 1 have ranks 1..n, the positive ones summing to w_plus."""
    positive, rest = set(), w_plus
    for r in range(n, 0, -1):  # greedy from the top rank: any 0 <= w <= n(n+1)/2 is reachable
        if r <= rest:
            positive.add(r)
            rest -= r
    assert rest == 0
    ranks = np.arange(1, n + 1)
    return 1.0 + 0.01 * np.where(np.isin(ranks, list(positive)), ranks, -ranks)


# ---------------------------------------------------------------- Mann-Whitney


@pytest.mark.parametrize("u, p", [(0, 0.00018), (29, 0.1212), (90, 0.0028)])
def test_mann_whitney_reproduces_the_papers_p_values(u, p):
    # ballistic (U = 0, p < 0.001), puck (U = 29, p = 0.1212), catching NF vs VAE (U = 90, p = 0.0028)
    a, b = groups_with_u(u)
    r = stats.mann_whitney(a, b)
    assert r["U"] == u
    if u == 0:
        assert float(f"{r['p']:.2g}") == p  # 0.00018: to 2 significant digits
    else:
        assert round(r["p"], 4) == p


@settings(max_examples=30, deadline=None)
@given(samples, samples)
def test_mann_whitney_is_scipys_default_call(a, b):
    r = stats.mann_whitney(a, b)
    ref = scipy.stats.mannwhitneyu(a, b, alternative="two-sided")
    assert r["U"] == ref.statistic
    assert r["p"] == pytest.approx(ref.pvalue, nan_ok=True)  # NaN exactly where SciPy's is


def test_mann_whitney_small_and_empty_groups():
    assert stats.mann_whitney([1.0], [2.0])["U"] == 0.0
    assert stats.mann_whitney([1, 2, 3], [4, 5, 6])["p"] == pytest.approx(0.1)  # exact, 3 vs 3
    r = stats.mann_whitney([], [1.0, 2.0])
    assert math.isnan(r["U"]) and math.isnan(r["p"])


# ---------------------------------------------------------------- Wilcoxon


@pytest.mark.parametrize(
    "w_plus, p",
    [(42, 0.0801), (54, 0.0020), (38, 0.1611), (11, 0.9580)],  # overall, shoulder/elbow R, shoulder C, elbow C
)
def test_wilcoxon_reproduces_the_papers_exact_p_values(w_plus, p):
    r = stats.wilcoxon_greater_than_one(values_with_positive_rank_sum(w_plus))
    assert r["W"] == w_plus
    assert round(r["p"], 4) == p


@pytest.mark.parametrize("n", [1, 2, 3, 5, 10, 12])
def test_wilcoxon_is_scipys_call_on_x_minus_one(n):
    # Continuous values, so no ties and no zeros: SciPy's exact branch. (With ties SciPy
    # switches to a full permutation test, too slow for this loop: not exercised here.)
    rng = np.random.default_rng(n)
    for _ in range(5):
        x = rng.uniform(0.0, 3.0, n)
        r = stats.wilcoxon_greater_than_one(x)
        ref = scipy.stats.wilcoxon(x - 1, alternative="greater")
        assert r["W"] == ref.statistic
        assert r["p"] == pytest.approx(ref.pvalue)


def test_wilcoxon_small_n():
    assert stats.wilcoxon_greater_than_one([2.0])["p"] == pytest.approx(0.5)
    assert stats.wilcoxon_greater_than_one([1.5, 2.0, 3.0])["p"] == pytest.approx(1 / 8)
    assert math.isnan(stats.wilcoxon_greater_than_one([1.0, 1.0])["p"])
    assert math.isnan(stats.wilcoxon_greater_than_one([])["p"])


# ---------------------------------------------------------------- Spearman


def test_spearman_reproduces_the_papers_loss_correlation():
    # n = 10 and sum d^2 = 206 give rho = 1 - 6 * 206 / 990 = -0.248: printed -0.25, p = 0.4888
    x = np.arange(10.0)
    y = np.array([9, 4, 8, 0, 3, 6, 1, 5, 2, 7], float)
    assert ((x - y) ** 2).sum() == 206
    r = stats.spearman(x, y)
    assert f"{r['rho']:.2f}" == "-0.25"
    assert round(r["p"], 4) == 0.4888


def test_spearman_against_scipy_and_small_n():
    rng = np.random.default_rng(3)
    x, y = rng.random(9), rng.random(9)
    ref = scipy.stats.spearmanr(x, y)
    r = stats.spearman(torch.from_numpy(x), y)
    assert r["rho"] == pytest.approx(ref.statistic) and r["p"] == pytest.approx(ref.pvalue)
    assert math.isnan(stats.spearman([1.0], [2.0])["rho"])
    two = stats.spearman([1.0, 2.0], [2.0, 1.0])
    assert two["rho"] == pytest.approx(-1.0) and math.isnan(two["p"])
    assert math.isnan(stats.spearman([1.0, 1.0, 1.0], [1.0, 2.0, 3.0])["rho"])
    with pytest.raises(ValueError):
        stats.spearman([1.0, 2.0], [1.0])


# ---------------------------------------------------------------- summaries


@settings(max_examples=30, deadline=None)
@given(samples)
def test_summary_is_numpys_defaults(x):
    s = stats.summary(x)
    assert s["n"] == len(x)
    assert s["median"] == pytest.approx(np.median(x))
    assert s["mean"] == pytest.approx(np.mean(x))
    assert s["std"] == pytest.approx(np.std(x))  # ddof = 0
    assert (s["iqr_low"], s["iqr_high"]) == pytest.approx(tuple(np.percentile(x, [25, 75])))


def test_summary_of_ten_seeds_by_hand_and_of_nothing():
    s = stats.summary(np.arange(1.0, 11.0))
    assert (s["median"], s["iqr_low"], s["iqr_high"]) == (5.5, 3.25, 7.75)  # linear interpolation
    assert s["std"] == pytest.approx(math.sqrt(8.25))
    empty = stats.summary([])
    assert empty["n"] == 0 and math.isnan(empty["median"])
    assert math.isnan(stats.summary([1.0, float("nan")])["median"])  # a failed seed shows


def test_transfer_efficiency_reproduces_the_paper():
    physics = [0.85, 0.89, 0.89, 0.93]  # median 0.890
    assert f"{100 * stats.transfer_efficiency([0.80, 0.815, 0.83], physics):.1f}" == "91.6"
    assert f"{100 * stats.transfer_efficiency([0.40, 0.46, 0.52], physics):.1f}" == "51.7"
    assert math.isnan(stats.transfer_efficiency([0.5], [0.0, 0.0]))
    assert math.isnan(stats.transfer_efficiency([], physics))


# ---------------------------------------------------------------- beyond the paper


@settings(max_examples=30, deadline=None)
@given(samples)
def test_iqm_is_trim_mean(x):
    assert stats.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25))


def test_iqm_small_n():
    assert stats.iqm([1.0, 2.0, 30.0]) == pytest.approx(11.0)  # n < 4: nothing trimmed
    assert stats.iqm([1.0, 2.0, 3.0, 100.0]) == pytest.approx(2.5)
    assert math.isnan(stats.iqm([]))


def test_bootstrap_ci_is_deterministic_and_covers_a_tight_median():
    rng = np.random.default_rng(0)
    x = 0.8 + 0.001 * rng.standard_normal(10)
    a = stats.bootstrap_ci(x, np.median, n_boot=2000, seed=7)
    assert a == stats.bootstrap_ci(x, np.median, n_boot=2000, seed=7)
    # the seed matters (the mean's bootstrap distribution is continuous, so two seeds differ)
    low = {seed: stats.bootstrap_ci(x, np.mean, n_boot=2000, seed=seed)["low"] for seed in (7, 8)}
    assert low[7] != low[8]
    assert a["estimate"] == np.median(x)
    assert a["low"] <= np.median(x) <= a["high"]
    assert a["high"] - a["low"] < 0.005


def test_stratified_bootstrap_resamples_each_group_within_itself():
    # Were the groups pooled, a resample could mix them and the ratio would leave [0.45, 0.55].
    model, physics = np.array([0.45, 0.5, 0.55]), np.array([1.0, 1.0, 1.0, 1.0])
    ci = stats.bootstrap_ci([model, physics], stats.transfer_efficiency, n_boot=500, seed=0)
    assert ci["estimate"] == pytest.approx(0.5)
    assert 0.45 <= ci["low"] <= 0.5 <= ci["high"] <= 0.55
    pooled_iqm = stats.bootstrap_ci([model, physics], lambda *g: stats.iqm(np.concatenate(g)), n_boot=200)
    assert pooled_iqm["low"] <= pooled_iqm["estimate"] <= pooled_iqm["high"]


def test_bootstrap_small_n():
    one = stats.bootstrap_ci([0.7], np.median, n_boot=100)
    assert one["low"] == one["high"] == one["estimate"] == 0.7
    assert math.isnan(stats.bootstrap_ci([], np.median, n_boot=100)["low"])


def hand_written_bootstrap_ci(x, stat=np.median, n_boot=10_000, seed=0, level=0.95) -> dict:
    """The percentile bootstrap loop that bootstrap_ci replaced, kept as its reference."""
    stratified = isinstance(x, (list, tuple)) and len(x) and np.ndim(x[0]) > 0
    groups = [stats.as_array(g) for g in x] if stratified else [stats.as_array(x)]
    rng = np.random.default_rng(seed)
    idx = [rng.integers(0, g.size, size=(n_boot, g.size)) for g in groups]  # each (n_boot, n_g)
    boot = np.array([stat(*(g[i[k]] for g, i in zip(groups, idx))) for k in range(n_boot)], dtype=np.float64)
    alpha = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(boot, [alpha, 100.0 - alpha])
    return {"estimate": stat(*groups), "low": low, "high": high}


RATES = np.random.default_rng(3).uniform(0.2, 1.0, (3, 10))  # three models' catch rates over 10 seeds


@pytest.mark.parametrize(
    "x, stat",
    [
        (RATES[0], np.median),
        (RATES[0, :3], np.median),  # the quick preset's 3 seeds
        (RATES[0], stats.iqm),
        ([RATES[0], RATES[2]], stats.transfer_efficiency),
        ([RATES[0], RATES[1]], stats.probability_of_improvement),
        ([RATES[0], RATES[1]], lambda a, b: float(np.median(a) - np.median(b))),  # not vectorised
        ([RATES[0], RATES[2, :1]], stats.transfer_efficiency),  # a group of one stays fixed
    ],
)
def test_scipy_bootstrap_agrees_with_the_hand_written_loop(x, stat):
    old, new = hand_written_bootstrap_ci(x, stat, n_boot=2000, seed=4), stats.bootstrap_ci(x, stat, n_boot=2000, seed=4)
    assert new["estimate"] == pytest.approx(old["estimate"])
    # Within bootstrap error: a tenth of the interval's width (in fact scipy draws the same resamples).
    tol = 0.1 * (old["high"] - old["low"])
    assert abs(new["low"] - old["low"]) <= tol and abs(new["high"] - old["high"]) <= tol
    assert new == stats.bootstrap_ci(x, stat, n_boot=2000, seed=4)  # deterministic for a seed


def test_vectorised_statistics_match_their_one_sample_form():
    a, b = RATES[0], RATES[1]
    rows_a, rows_b = np.stack([a, a[::-1], b]), np.stack([b, a, b[:5].repeat(2)])  # (3, 10) each
    for f in (stats.probability_of_improvement, stats.transfer_efficiency):
        assert f(rows_a, rows_b, axis=-1) == pytest.approx([f(x, y) for x, y in zip(rows_a, rows_b)])
    assert stats.iqm(rows_a, axis=-1) == pytest.approx([stats.iqm(x) for x in rows_a])
    assert np.isnan(stats.transfer_efficiency(rows_a, np.zeros((3, 4)), axis=-1)).all()


def test_performance_profile_counts_runs_above_each_tau():
    x = [0.2, 0.5, 0.5, 0.9, float("nan")]
    p = stats.performance_profile(x, taus=[0.0, 0.5, 0.95], n_boot=2000, seed=1)
    assert p["n"] == 4 and p["tau"] == [0.0, 0.5, 0.95]
    assert p["profile"] == [1.0, 0.25, 0.0]  # strictly above tau, as rliable counts
    assert all(0 <= lo <= v <= hi <= 1 for lo, v, hi in zip(p["low"], p["profile"], p["high"]))
    assert p["low"][1] < 0.25 < p["high"][1] and p["low"][0] == p["high"][0] == 1.0
    assert p == stats.performance_profile(x, taus=[0.0, 0.5, 0.95], n_boot=2000, seed=1)
    # The band is the percentile bootstrap of the fraction above tau, tau by tau.
    frac = lambda g: float(np.mean(g > 0.5))  # noqa: E731
    ci = hand_written_bootstrap_ci(np.array(x[:4]), frac, n_boot=2000, seed=1)
    assert (p["low"][1], p["high"][1]) == pytest.approx((ci["low"], ci["high"]), abs=0.05)
    one = stats.performance_profile([0.7], taus=[0.5, 0.8], n_boot=100)
    assert one["profile"] == one["low"] == one["high"] == [1.0, 0.0]
    assert all(math.isnan(v) for v in stats.performance_profile([], taus=[0.5])["profile"])


def test_probability_of_improvement():
    assert stats.probability_of_improvement([5, 6, 7], [1, 2]) == 1.0
    assert stats.probability_of_improvement([1, 2], [5, 6, 7]) == 0.0
    assert stats.probability_of_improvement([1, 2, 3], [1, 2, 3]) == 0.5  # ties count 1/2
    rng = np.random.default_rng(5)
    a, b = rng.integers(0, 5, 8).astype(float), rng.integers(0, 5, 6).astype(float)  # with ties
    assert stats.probability_of_improvement(a, b) == pytest.approx(stats.mann_whitney(a, b)["U"] / 48)
    assert math.isnan(stats.probability_of_improvement([], [1.0]))
    # rliable's definition: P(a > b) + 1/2 P(a = b) over independent draws of a and b
    assert stats.probability_of_improvement([1, 2], [2, 3]) == pytest.approx(0.25 * (0 + 0 + 0.5 + 0))


def test_describe_and_scipy_version():
    d = stats.describe([0.1, 0.2, 0.3, 0.4])
    assert d["iqm"] == pytest.approx(0.25)
    assert d["median_ci_low"] <= d["median"] <= d["median_ci_high"]
    assert stats.scipy_version() == scipy.__version__
