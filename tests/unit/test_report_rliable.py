"""flatwm's Atari aggregates against rliable's (optional: ``pip install 'flatwm[crosscheck]'``,
which pins ``pandas<3`` and ``arch<8``, the versions rliable imports with)."""

from __future__ import annotations

import numpy as np
import pytest

rliable = pytest.importorskip("rliable")
from rliable import library as rly  # noqa: E402
from rliable import metrics  # noqa: E402

from flatwm.report.stats import AGGREGATES, probability_of_improvement, stratified_bootstrap_ci  # noqa: E402

# 5 runs x 19 games of human-normalised scores, skewed as Atari-100k's are
SCORES = np.random.default_rng(0).lognormal(mean=-1.0, sigma=1.2, size=(5, 19))
OTHER = SCORES * np.random.default_rng(1).lognormal(mean=0.1, sigma=0.3, size=(5, 19))
RLIABLE = {"mean": metrics.aggregate_mean, "median": metrics.aggregate_median, "iqm": metrics.aggregate_iqm}


@pytest.mark.parametrize("name", ["mean", "median", "iqm"])
def test_point_estimates_equal_rliables(name: str) -> None:
    assert AGGREGATES[name](SCORES) == pytest.approx(RLIABLE[name](SCORES), rel=1e-12)


def test_probability_of_improvement_equals_rliables() -> None:
    ours = probability_of_improvement(OTHER, SCORES)
    assert ours == pytest.approx(metrics.probability_of_improvement(OTHER, SCORES), rel=1e-12)
    ties = np.round(SCORES, 1)  # with ties, both count them one half
    assert probability_of_improvement(ties, ties[::-1]) == pytest.approx(
        metrics.probability_of_improvement(ties, ties[::-1]), rel=1e-12
    )


@pytest.mark.parametrize("name", ["mean", "median", "iqm"])
def test_bootstrap_intervals_agree_with_rliables(name: str) -> None:
    """Both resample runs within each game; their generators differ, so the bounds agree to
    Monte-Carlo error (a few percent of the interval's width at 4,000 resamples)."""
    point, lo, hi = stratified_bootstrap_ci(SCORES, AGGREGATES[name], np.random.default_rng(3), reps=4000)
    points, intervals = rly.get_interval_estimates({"x": SCORES}, lambda s: np.array([RLIABLE[name](s)]), reps=4000)
    width = hi - lo
    assert point == pytest.approx(points["x"][0], rel=1e-12)
    assert abs(lo - intervals["x"][0, 0]) < 0.1 * width and abs(hi - intervals["x"][1, 0]) < 0.1 * width
