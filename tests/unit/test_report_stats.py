"""The report's statistics against scipy and hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flatwm.report.stats import (
    AGGREGATES,
    benjamini_hochberg,
    fisher_combined,
    holm,
    human_normalised,
    iqm,
    paired_t_test,
    probability_of_improvement,
    relative_gains,
    sem,
    stratified_bootstrap_ci,
    t_quantile,
)

scipy_stats = pytest.importorskip("scipy.stats")


def test_sem_uses_ddof_one() -> None:
    assert sem([1.0, 2.0, 3.0, 6.0]) == pytest.approx(np.std([1, 2, 3, 6], ddof=1) / 2)
    assert math.isnan(sem([4.0]))


@pytest.mark.parametrize("seed", range(5))
def test_paired_t_test_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = rng.normal(1, 1, 4), rng.normal(0.5, 1, 4)
    t, p = paired_t_test(a, b)
    ref = scipy_stats.ttest_rel(a, b, alternative="greater")
    assert t == pytest.approx(ref.statistic, rel=1e-12) and p == pytest.approx(ref.pvalue, rel=1e-9)


def test_fisher_matches_scipy_and_the_paper_table() -> None:
    ps = [0.002, 0.002, 0.170, 0.184, 0.04]
    x, p = fisher_combined(ps)
    ref = scipy_stats.combine_pvalues(ps, method="fisher")
    assert x == pytest.approx(ref.statistic, rel=1e-12) and p == pytest.approx(ref.pvalue, rel=1e-10)
    for bad in ([-0.1, 0.5], [0.5, 1.5], [math.nan]):
        with pytest.raises(ValueError, match="p-values must lie in"):
            fisher_combined(bad)


def test_fisher_takes_p_zero_as_it_takes_p_one() -> None:
    # a task won on every seed by one margin has p = 0, as one lost on every seed has p = 1
    assert fisher_combined([0.0, 0.5]) == (math.inf, 0.0)
    x, p = fisher_combined([1.0, 1.0])
    assert x == 0.0 and p == 1.0


@pytest.mark.parametrize(("p", "k"), [(1e-200, 1), (1e-200, 80), (1e-250, 3), (1e-300, 40), (0.01, 200), (5e-324, 2)])
def test_fisher_does_not_overflow_on_tiny_p_or_many_tasks(p: float, k: int) -> None:
    x, combined = fisher_combined([p] * k)
    ref = scipy_stats.combine_pvalues([p] * k, method="fisher")
    assert x == pytest.approx(ref.statistic, rel=1e-12)
    assert combined == pytest.approx(ref.pvalue, rel=1e-9, abs=1e-300)


def test_holm_and_bh_on_hand_computed_examples() -> None:
    # sorted 0.005 0.01 0.03 0.04, m = 4. Holm: 4(.005) .02, 3(.01) .03, 2(.03) .06, 1(.04) .04 -> running max .06;
    # BH: 4/1(.005) .02, 4/2(.01) .02, 4/3(.03) .04, 4/4(.04) .04
    p = [0.01, 0.04, 0.03, 0.005]
    assert holm(p) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert benjamini_hochberg(p) == pytest.approx([0.02, 0.04, 0.04, 0.02])
    # m = 5; BH scaled .005 .02 .065 .05125 .042, the step-up takes the minimum from the right
    p = [0.041, 0.001, 0.042, 0.008, 0.039]
    assert benjamini_hochberg(p) == pytest.approx([0.042, 0.005, 0.042, 0.02, 0.042])
    assert holm(p) == pytest.approx([0.117, 0.005, 0.117, 0.032, 0.117])


def test_holm_and_bh_pass_nan_through_uncounted_and_cap_at_1() -> None:
    got_h, got_bh = holm([0.01, math.nan, 0.04, 0.03, 0.005]), benjamini_hochberg([0.01, math.nan, 0.04, 0.03, 0.005])
    assert math.isnan(got_h[1]) and math.isnan(got_bh[1])
    assert got_h[:1] + got_h[2:] == pytest.approx([0.03, 0.06, 0.06, 0.02])  # m = 4, as without the NaN
    assert got_bh[:1] + got_bh[2:] == pytest.approx([0.02, 0.04, 0.04, 0.02])
    assert holm([0.5, 0.6]) == [1.0, 1.0] and benjamini_hochberg([0.5, 0.6]) == pytest.approx([0.6, 0.6])
    assert holm([]) == [] and benjamini_hochberg([]) == []
    assert all(math.isnan(x) for x in holm([math.nan, math.nan]) + benjamini_hochberg([math.nan]))
    for bad in ([-0.1, 0.5], [0.5, 1.5]):
        with pytest.raises(ValueError, match="p-values must lie in"):
            holm(bad)
        with pytest.raises(ValueError, match="p-values must lie in"):
            benjamini_hochberg(bad)


@pytest.mark.parametrize("seed", range(5))
def test_bh_matches_scipy_and_both_keep_the_order_of_p(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = np.concatenate([rng.uniform(0, 1, 20), rng.uniform(0, 0.01, 10), [0.0, 1.0, 0.5, 0.5]])
    rng.shuffle(p)
    bh, hm = np.array(benjamini_hochberg(p)), np.array(holm(p))
    order = np.argsort(p, kind="stable")
    for adjusted in (bh, hm):
        assert np.all(np.diff(adjusted[order]) >= 0) and np.all(adjusted >= p) and np.all(adjusted <= 1)
    if not hasattr(scipy_stats, "false_discovery_control"):
        pytest.skip("scipy.stats.false_discovery_control needs scipy >= 1.11")
    np.testing.assert_allclose(bh, scipy_stats.false_discovery_control(p), rtol=1e-12)


def test_gains_reproduce_the_papers_dmc_headline() -> None:
    base = {"humanoid-run": 301, "humanoid-walk": 883, "dog-run": 428, "dog-walk": 887, "dog-trot": 891}
    sam = {"humanoid-run": 484, "humanoid-walk": 901, "dog-run": 552, "dog-walk": 957, "dog-trot": 920}
    g = relative_gains(sam, base)
    assert round(100 * g["average_per_task_gain"], 1) == 20.6  # the paper: +20.6%
    assert round(100 * g["aggregated_return_gain"], 1) == 12.5  # and +12.5% on aggregated returns


def test_a_gain_over_a_zero_baseline_is_undefined_and_left_out() -> None:
    g = relative_gains({"a": 0.0, "b": 150.0}, {"a": 0.0, "b": 100.0})
    assert math.isnan(g["gain/a"]) and g["average_per_task_gain"] == pytest.approx(0.5)
    assert g["aggregated_return_gain"] == pytest.approx(0.5)
    g = relative_gains({"a": 3.0}, {"a": 0.0})
    assert math.isnan(g["average_per_task_gain"]) and math.isnan(g["aggregated_return_gain"])


def test_gains_on_the_papers_humanoidbench_table() -> None:
    """The same definitions on Table 9 give +101.0% and +40.8%; the paper's text says +89.1%,
    which no definition reproduces from the table (README, Reports), so the report prints these."""
    from flatwm.report.tables import paper_returns

    paper = paper_returns()
    tasks = ["balance_hard", "balance_simple", "stair", "walk", "run", "stand", "sit_simple", "sit_hard"]
    tasks += ["crawl", "pole", "hurdle"]
    g = relative_gains({t: paper[(t, "tdmpc2_sam")][0] for t in tasks}, {t: paper[(t, "tdmpc2")][0] for t in tasks})
    assert round(100 * g["average_per_task_gain"], 1) == 101.0
    assert round(100 * g["aggregated_return_gain"], 1) == 40.8


def test_atari_aggregates_on_tiny_arrays() -> None:
    assert human_normalised(7128.0, 228.0, 7128.0) == 1.0 and human_normalised(228.0, 228.0, 7128.0) == 0.0
    assert iqm(np.array([0.0, 1, 2, 3, 4, 5, 6, 100])) == pytest.approx(3.5)  # middle four of eight
    assert iqm(np.arange(10.0)) == pytest.approx(np.mean([2, 3, 4, 5, 6, 7]))
    x = np.array([[1.0, 2.0], [3.0, 4.0]])
    y = np.array([[0.0, 2.0], [2.0, 5.0]])
    # task 0, x (1, 3) vs y (0, 2): 1>0, 1<2, 3>0, 3>2 -> 3/4; task 1, x (2, 4) vs y (2, 5): tie, <, >, < -> 1.5/4
    assert probability_of_improvement(x, y) == pytest.approx((3 / 4 + 1.5 / 4) / 2)
    scores = np.random.default_rng(0).normal(size=(5, 3))
    point, lo, hi = stratified_bootstrap_ci(scores, AGGREGATES["iqm"], np.random.default_rng(1), reps=500)
    assert lo <= point <= hi and point == pytest.approx(iqm(scores))
    again = stratified_bootstrap_ci(scores, AGGREGATES["iqm"], np.random.default_rng(1), reps=500)
    assert again == (point, lo, hi)
    constant = np.ones((4, 2))
    assert stratified_bootstrap_ci(constant, AGGREGATES["mean"], np.random.default_rng(2), reps=50) == (1.0, 1.0, 1.0)


@pytest.mark.parametrize(("q", "df"), [(1 - 0.025 / 80, 1), (0.025 / 80, 1), (1 - 1e-6, 2), (0.8, 4), (0.5, 1)])
def test_t_quantile_matches_scipy_in_the_far_tails(q: float, df: int) -> None:
    """The MDE at Holm's first step over a large family needs quantiles past +-1000 with one degree
    of freedom (2 seeds): a fixed bracket clipped them there."""
    scipy_stats = pytest.importorskip("scipy.stats")
    assert t_quantile(q, df) == pytest.approx(scipy_stats.t.ppf(q, df), rel=1e-7, abs=1e-6)
