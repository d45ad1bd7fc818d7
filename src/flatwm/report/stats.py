"""The paper's statistics in numpy: SEM, paired t-tests and their power, Fisher's method, Holm's and
Benjamini-Hochberg's adjustments for multiple tests, gains, and the Atari aggregates (human-normalised scores, IQM, stratified bootstrap CIs, probability of improvement).

Every random draw comes from an explicit ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

Array = np.ndarray


def sem(x: Sequence[float]) -> float:
    """Standard error of the mean with ddof=1 (NaN for fewer than two values)."""
    a = np.asarray(x, dtype=float)
    return float(a.std(ddof=1) / math.sqrt(len(a))) if len(a) > 1 else math.nan


def _t_sf(t: float, df: int) -> float:
    """P(T > t) for Student's t with ``df`` degrees of freedom, via the regularised incomplete beta."""
    x = df / (df + t * t)
    tail = 0.5 * _betainc(df / 2, 0.5, x)
    return tail if t >= 0 else 1 - tail


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b) by its continued fraction (Numerical Recipes' Lentz)."""
    if x <= 0:
        return 0.0
    if x >= 1:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x > (a + 1) / (a + b + 2):
        return 1.0 - _betainc(b, a, 1 - x)
    tiny, c, d = 1e-300, 1.0, 1 - (a + b) * x / (a + 1)
    d = 1 / (d if abs(d) > tiny else tiny)
    f = d
    for m in range(1, 500):
        for numerator in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1 + numerator * d
            d = 1 / (d if abs(d) > tiny else tiny)
            c = 1 + numerator / c
            c = c if abs(c) > tiny else tiny
            f *= c * d
        if abs(c * d - 1) < 1e-15:
            break
    return front * f / a


def paired_t_test(treated: Sequence[float], control: Sequence[float]) -> tuple[float, float]:
    """One-tailed paired t-test of ``treated > control`` across seeds: (t, p)."""
    a, b = np.asarray(treated, dtype=float), np.asarray(control, dtype=float)
    if a.shape != b.shape or len(a) < 2:
        raise ValueError(f"a paired test needs two equal-length samples of >= 2, got {len(a)} and {len(b)}")
    d = a - b
    sd = d.std(ddof=1)
    if sd == 0:
        return (math.copysign(math.inf, d.mean()) if d.mean() else math.nan), (0.0 if d.mean() > 0 else 1.0)
    t = float(d.mean() / (sd / math.sqrt(len(d))))
    return t, _t_sf(t, len(d) - 1)


def t_quantile(q: float, df: int) -> float:
    """The ``q`` quantile of Student's t with ``df`` degrees of freedom (bisection on :func:`_t_sf`)."""
    if not (0 < q < 1 and df >= 1):
        raise ValueError(f"t_quantile needs 0 < q < 1 and df >= 1, got q={q!r}, df={df!r}")
    lo, hi = -1.0, 1.0
    while 1 - _t_sf(hi, df) < q:  # far tails (one degree of freedom, tiny alpha) lie beyond any fixed bracket
        lo, hi = hi, 2 * hi
    while 1 - _t_sf(lo, df) > q:
        lo, hi = 2 * lo, lo
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if 1 - _t_sf(mid, df) < q else (lo, mid)
    return (lo + hi) / 2


def smallest_detectable_difference(differences: Sequence[float], alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest true mean difference a one-tailed paired t-test at ``alpha`` detects with
    probability ``power``, given n paired ``differences`` whose spread is taken as the true one:
    ``(t_{1-alpha, n-1} + t_{power, n-1}) * sd / sqrt(n)`` (the usual central-t approximation of the
    noncentral t; NaN for fewer than two differences)."""
    d = np.asarray(differences, dtype=float)
    if len(d) < 2:
        return math.nan
    df = len(d) - 1
    return float((t_quantile(1 - alpha, df) + t_quantile(power, df)) * d.std(ddof=1) / math.sqrt(len(d)))


def two_tailed(t: float, p_upper: float) -> float:
    """The two-tailed p of a t-test from its one-tailed (upper) p; 1 where ``t`` is NaN (no difference)."""
    return 1.0 if math.isnan(t) else min(1.0, 2 * min(p_upper, 1 - p_upper))


def fisher_combined(p_values: Sequence[float]) -> tuple[float, float]:
    """Fisher's method: X = -2 sum log p ~ chi^2 with 2k degrees of freedom; returns (X, p).

    A p of 0 (a test won on every seed by the same margin) is a valid value, as 1 is: it makes X
    infinite and the combined p 0."""
    p = np.asarray(p_values, dtype=float)
    if len(p) == 0 or np.any(~((p >= 0) & (p <= 1))):
        raise ValueError(f"p-values must lie in [0, 1], got {p.tolist()}")
    if np.any(p == 0):
        return math.inf, 0.0
    x = float(-2 * np.log(p).sum()) + 0.0  # + 0.0: -0.0 when every p is 1
    # the chi^2 survival function with even degrees of freedom 2k has a closed form,
    # exp(-x/2) sum_{i<k} (x/2)^i / i!, summed here in logs so that no term overflows
    half = x / 2
    if half == 0:
        return x, 1.0
    logs = [i * math.log(half) - math.lgamma(i + 1) - half for i in range(len(p))]
    top = max(logs)
    return x, min(1.0, math.exp(top) * math.fsum(math.exp(v - top) for v in logs))


def _adjustable(p_values: Sequence[float]) -> tuple[Array, Array]:
    """The p-values as an array and the indices of the finite ones, in ascending order of p."""
    p = np.asarray(p_values, dtype=float)
    finite = ~np.isnan(p)
    if np.any(~((p[finite] >= 0) & (p[finite] <= 1))):
        raise ValueError(f"p-values must lie in [0, 1] or be NaN, got {p.tolist()}")
    idx = np.flatnonzero(finite)
    return p, idx[np.argsort(p[idx], kind="stable")]


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment (family-wise error rate, valid under any dependence).

    The i-th smallest of m p-values becomes max_{j<=i} min(1, (m - j + 1) p_(j)); returned in the
    input order. NaN entries stay NaN and are not counted in m."""
    p, order = _adjustable(p_values)
    m = len(order)
    out = np.full(len(p), math.nan)
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(scaled)
    return out.tolist()


def benjamini_hochberg(p_values: Sequence[float]) -> list[float]:
    """Benjamini-Hochberg's step-up adjustment (false discovery rate, valid for independent or
    positively dependent tests).

    The i-th smallest of m p-values becomes min_{j>=i} min(1, m p_(j) / j); returned in the input
    order. NaN entries stay NaN and are not counted in m."""
    p, order = _adjustable(p_values)
    m = len(order)
    out = np.full(len(p), math.nan)
    scaled = np.minimum(1.0, m * p[order] / np.arange(1, m + 1))
    out[order] = np.minimum.accumulate(scaled[::-1])[::-1]
    return out.tolist()


def adjust_family(rows: Sequence[dict], key: str) -> None:
    """Add ``key + "_holm"`` and ``key + "_bh"``, Holm's and Benjamini-Hochberg's adjustments of the
    p-values under ``key``, to every row that has one: the rows' tests taken as one family."""
    tested = [r for r in rows if key in r]
    raw = [r[key] for r in tested]
    for r, h, b in zip(tested, holm(raw), benjamini_hochberg(raw)):
        r[f"{key}_holm"], r[f"{key}_bh"] = h, b


def relative_gains(treated: Mapping[str, float], control: Mapping[str, float]) -> dict[str, float]:
    """Per-task mean gain, average of per-task relative gains, and aggregated-return gain. A
    relative gain over a baseline of 0 is undefined (NaN) and left out of the average; both
    averages are NaN where nothing is left to average."""
    tasks = sorted(set(treated) & set(control))
    if not tasks:
        raise ValueError("no task in common between the two methods")
    per_task = {t: (treated[t] - control[t]) / abs(control[t]) if control[t] else math.nan for t in tasks}
    defined = [g for g in per_task.values() if not math.isnan(g)]
    total_t, total_c = sum(treated[t] for t in tasks), sum(control[t] for t in tasks)
    return {
        "average_per_task_gain": float(np.mean(defined)) if defined else math.nan,
        "aggregated_return_gain": (total_t - total_c) / abs(total_c) if total_c else math.nan,
        **{f"gain/{t}": g for t, g in per_task.items()},
    }


def human_normalised(score: float | Array, random: float, human: float) -> float | Array:
    return (np.asarray(score, dtype=float) - random) / (human - random)


def iqm(x: Array) -> float:
    """Interquartile mean of all values (the middle 50%, as rliable trims 25% each side)."""
    a = np.sort(np.asarray(x, dtype=float).ravel())
    n = len(a)
    cut = int(math.floor(0.25 * n))
    return float(a[cut : n - cut].mean())


AGGREGATES: dict[str, Callable[[Array], float]] = {
    "mean": lambda s: float(np.mean(s)),
    "median": lambda s: float(np.median(np.mean(s, axis=0))),
    "iqm": iqm,
}


def stratified_bootstrap_ci(
    scores: Array, aggregate: Callable[[Array], float], rng: np.random.Generator, reps: int = 2000, alpha: float = 0.05
) -> tuple[float, float, float]:
    """``scores`` (runs, tasks): the point estimate and a percentile CI from resampling runs
    with replacement within each task (rliable's stratified bootstrap)."""
    s = np.asarray(scores, dtype=float)
    runs, tasks = s.shape
    stats = np.empty(reps)
    cols = np.arange(tasks)
    for i in range(reps):
        idx = rng.integers(0, runs, size=(runs, tasks))
        stats[i] = aggregate(s[idx, cols])
    lo, hi = np.quantile(stats, [alpha / 2, 1 - alpha / 2])
    return aggregate(s), float(lo), float(hi)


def probability_of_improvement(x: Array, y: Array) -> float:
    """P(X > Y) averaged over tasks; ``x``, ``y`` (runs, tasks); ties count one half."""
    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    per_task = [
        float((a[:, t, None] > b[None, :, t]).mean() + 0.5 * (a[:, t, None] == b[None, :, t]).mean())
        for t in range(a.shape[1])
    ]
    return float(np.mean(per_task))
