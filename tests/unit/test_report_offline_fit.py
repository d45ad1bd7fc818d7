"""The offline report's comparisons beyond equal updates, on hand-made curves whose answers are known."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from flatwm.report import offline_fit
from flatwm.report.stats import smallest_detectable_difference, t_quantile

scipy_stats = pytest.importorskip("scipy.stats")

GROUP = ("dmc/walker-run", "random", "dynamics", 1000)


def run(rho: float, seed: int, train: list[float], held: list[float], group: tuple = GROUP) -> SimpleNamespace:
    updates = [0, 250, 500, 750, 1000]
    rows = [
        {"update": float(u), "train_consistency": a, "heldout_consistency": b} for u, a, b in zip(updates, train, held)
    ]
    return SimpleNamespace(rho=rho, seed=seed, updates=group[3], group=group, rows=rows, last=rows[-1])


def test_first_reach_interpolates_between_logged_points_and_is_nan_when_never_reached() -> None:
    r = run(0.0, 1, [1.0, 0.8, 0.6, 0.4, 0.2], [1.0] * 5)
    assert offline_fit.first_reach(r, 0.5) == pytest.approx(625.0)
    assert offline_fit.first_reach(r, 1.5) == 0.0
    assert math.isnan(offline_fit.first_reach(r, 0.1))
    # a curve that dips and rises again is reached where it first gets there
    dip = run(0.0, 1, [1.0, 0.3, 0.6, 0.5, 0.4], [1.0] * 5)
    assert offline_fit.first_reach(dip, 0.4) == pytest.approx(250 * 0.6 / 0.7)
    assert offline_fit.at_update(r, "train_consistency", 625.0) == pytest.approx(0.5)
    assert math.isnan(offline_fit.at_update(r, "train_consistency", 1001.0))


def test_each_comparison_reads_the_updates_its_definition_names() -> None:
    base = run(0.0, 1, [1.0, 0.8, 0.6, 0.4, 0.2], [1.0, 0.5, 0.7, 0.8, 0.9])
    sam = run(0.1, 1, [1.0, 0.9, 0.8, 0.7, 0.6], [1.0, 0.8, 0.6, 0.5, 0.4])
    assert offline_fit.chosen_updates("updates", sam, base, 1.25) == (1000, 1000)
    # the worse final training loss is the radius's 0.6: radius 0 got there at update 500
    assert offline_fit.chosen_updates("fit", sam, base, 1.25) == (1000, 500)
    assert offline_fit.chosen_updates("compute", sam, base, 1.25) == (800, 1000)
    assert offline_fit.chosen_updates("early", sam, base, 1.25) == (1000, 250)
    assert offline_fit.chosen_updates("both_early", sam, base, 1.25) == (1000, 250)
    with pytest.raises(ValueError, match="unknown comparison 'best'"):
        offline_fit.chosen_updates("best", sam, base, 1.25)


def test_the_comparison_tests_are_paired_t_tests_on_the_values_read_there() -> None:
    runs, fits = [], []
    for seed, shift in enumerate([0.0, 0.05, -0.02], start=1):
        runs.append(run(0.0, seed, [1.0, 0.8, 0.6, 0.4, 0.2], [1.0, 0.5 + shift, 0.7, 0.8, 0.9 + shift]))
        runs.append(run(0.1, seed, [1.0, 0.9, 0.8, 0.7, 0.6], [1.0, 0.8, 0.6, 0.5, 0.4 + 2 * shift]))
    rows = offline_fit.comparison_rows(runs, ["heldout_consistency"], 1.25)
    assert len(rows) == len(offline_fit.COMPARISONS)
    early = next(r for r in rows if r["comparison"] == "early")
    treated = [0.4, 0.5, 0.36]
    control = [0.5, 0.55, 0.48]
    p = scipy_stats.ttest_rel(treated, control).pvalue
    assert early["p_two"] == pytest.approx(p, rel=1e-6)
    assert early["rel"] == pytest.approx(np.mean(np.subtract(treated, control)) / np.mean(control))
    assert early["u_radius0"] == "250;250;250"
    fit = next(r for r in rows if r["comparison"] == "fit")
    for r in rows:
        assert r["p_two_holm"] >= r["p_two_bh"] >= r["p_two"] or r["p_two_holm"] == 1.0
    fits.append(fit)
    assert fit["u_radius"] == "1000;1000;1000" and fit["u_radius0"] == "500;500;500"


def test_the_pooled_test_is_a_one_sample_t_test_over_cells_of_their_relative_change() -> None:
    runs = []
    changes = {"a": [-0.2, -0.1, -0.3], "b": [-0.05, 0.01, -0.02], "c": [0.1, -0.4, -0.1]}
    for cell, diffs in changes.items():
        group = (f"dmc/{cell}", "random", "dynamics", 1000)
        for seed, d in enumerate(diffs, start=1):
            runs.append(run(0.0, seed, [1.0] * 5, [1.0, 1.0, 1.0, 1.0, 1.0 + seed], group))
            runs.append(run(0.1, seed, [1.0] * 5, [1.0, 1.0, 1.0, 1.0, 1.0 + seed + d], group))
    (row,) = offline_fit.pooled_rows(runs, ["heldout_consistency"])
    base_mean = np.mean([2.0, 3.0, 4.0])
    rel = [np.mean(d) / base_mean for d in changes.values()]
    assert row["cells"] == 3 and row["mean_rel"] == pytest.approx(np.mean(rel))
    assert row["p_two"] == pytest.approx(scipy_stats.ttest_1samp(rel, 0.0).pvalue, rel=1e-6)
    assert row["cells_lower"] == 3 and (row["pairs_lower"], row["pairs"]) == (7, 9)


@pytest.mark.parametrize("df", [1, 2, 4, 30])
def test_t_quantile_matches_scipy(df: int) -> None:
    for q in (0.05, 0.5, 0.8, 0.95, 0.999):
        assert t_quantile(q, df) == pytest.approx(scipy_stats.t.ppf(q, df), abs=1e-7)


def test_the_smallest_detectable_difference_is_what_a_t_test_detects_80_percent_of_the_time() -> None:
    d = [0.3, -0.1, 0.2, 0.5, 0.1]
    mde = smallest_detectable_difference(d)
    sd, n = np.std(d, ddof=1), len(d)
    assert mde == pytest.approx((scipy_stats.t.ppf(0.95, 4) + scipy_stats.t.ppf(0.8, 4)) * sd / math.sqrt(n))
    # by simulation: normal differences with that mean and spread are detected about 80% of the time
    rng = np.random.default_rng(0)
    sims = rng.normal(mde, sd, size=(20000, n))
    t = sims.mean(1) / (sims.std(1, ddof=1) / math.sqrt(n))
    assert 0.75 < float(np.mean(t > scipy_stats.t.ppf(0.95, 4))) < 0.85
    assert math.isnan(smallest_detectable_difference([1.0]))
