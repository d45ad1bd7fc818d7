"""The offline study's report on hand-written run directories: pairing by seed, the tests, the files."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import pytest

from flatwm.report.offline import find_offline_runs, report, summary_rows

scipy_stats = pytest.importorskip("scipy.stats")

K = 2


def write_run(root: Path, rho: float, seed: int, consistency: float, lam: float, updates: int = 10) -> Path:
    d = root / f"rho{rho:g}-seed{seed}-u{updates}"
    d.mkdir(parents=True)
    last = {
        "update": float(updates),
        "heldout_consistency": consistency,
        "heldout_lambda_max": lam,
        "train_lambda_max": lam / 2,
    }
    for k in range(1, K + 1):
        last[f"heldout_latent_{k}"] = consistency * k
        last[f"train_latent_{k}"] = consistency * k / 2
    final = {
        "task": "dmc/walker-run",
        "dataset": "data/dmc-walker-run/random.pt",
        "behaviour": "uniform random actions",
        "sam": {"rho": rho, "target": "dynamics", "mode": "term"},
        "seed": seed,
        "updates": updates,
        "update_seconds": 2.0 * (1 + rho),
        "last": last,
    }
    (d / "final.json").write_text(json.dumps(final))
    (d / "config.json").write_text(json.dumps({"open_loop": K}))
    header = list(last)
    first = {**last, "update": 0.0, "heldout_consistency": 1.0}
    rows = [",".join(header), ",".join(str(first[h]) for h in header), ",".join(str(last[h]) for h in header)]
    (d / "offline.csv").write_text("\n".join(rows) + "\n")
    return d


def test_each_radius_is_tested_against_radius_0_paired_by_seed(tmp_path: Path) -> None:
    control, treated = [1.0, 2.0, 3.0], [0.5, 1.5, 2.9]
    for seed, (c, t) in enumerate(zip(control, treated), start=1):
        write_run(tmp_path, 0.0, seed, c, 10.0)
        write_run(tmp_path, 0.1, seed, t, 10.0 + seed)  # lambda_max higher on every seed
    write_run(tmp_path, 0.1, 9, 0.1, 1.0)  # a seed radius 0 lacks: not paired
    rows = summary_rows(find_offline_runs([tmp_path], lambda p, why: None))
    row = next(r for r in rows if r["rho"] == 0.1 and r["quantity"] == "heldout_consistency")
    assert row["seeds"] == 4 and row["mean"] == pytest.approx(statistics.mean([*treated, 0.1]))
    assert row["vs0_n"] == 3
    diff = [t - c for t, c in zip(treated, control)]
    assert row["vs0_diff"] == pytest.approx(statistics.mean(diff))
    assert row["vs0_rel"] == pytest.approx(statistics.mean(diff) / statistics.mean(control))
    expected = scipy_stats.ttest_rel(treated, control, alternative="less")
    assert row["vs0_t"] == pytest.approx(expected.statistic)
    assert row["vs0_p_lower"] == pytest.approx(expected.pvalue)
    assert row["vs0_p_two"] == pytest.approx(scipy_stats.ttest_rel(treated, control).pvalue)
    assert row["time_ratio"] == pytest.approx(1.1)
    lam = next(r for r in rows if r["rho"] == 0.1 and r["quantity"] == "heldout_lambda_max")
    assert lam["vs0_p_lower"] == pytest.approx(scipy_stats.ttest_rel([11, 12, 13], [10] * 3, alternative="less").pvalue)
    base = next(r for r in rows if r["rho"] == 0.0 and r["quantity"] == "heldout_consistency")
    assert "vs0_p_lower" not in base and base["sem"] == pytest.approx(statistics.stdev(control) / math.sqrt(3))


def test_equal_pairs_give_p_1_and_the_report_writes_its_table_and_figures(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    for seed in (1, 2):
        write_run(runs, 0.0, seed, 1.0, 5.0)
        write_run(runs, 1e-3, seed, 1.0, 5.0)
    (runs / "broken").mkdir()
    (runs / "broken" / "final.json").write_text("{")
    skipped: list[str] = []
    text = report([runs], tmp_path / "out", lambda p, why: skipped.append(str(p)))
    rows = summary_rows(find_offline_runs([runs], lambda p, why: None))
    same = next(r for r in rows if r["rho"] == 1e-3 and r["quantity"] == "heldout_consistency")
    assert same["vs0_p_lower"] == 1.0 and same["vs0_p_two"] == 1.0
    assert skipped == [str(runs / "broken")]
    assert "| held-out consistency (H) | 1 ± 0 (n=2) | 1 ± 0 (n=2)<br>+0.0%, p=1 [1] |" in text
    assert (tmp_path / "out" / "summary.csv").read_text().count("\n") == len(rows) + 1
    pytest.importorskip("matplotlib")
    for name in ("error_vs_horizon", "lambda_max_vs_radius", "heldout_loss_vs_radius", "heldout_curves"):
        assert (tmp_path / "out" / f"{name}.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no offline run"):
        report([tmp_path / "out"], tmp_path / "o2", lambda p, why: None)


def test_convergence_reads_the_last_quarter_and_the_lowest_point_of_the_logged_curve(tmp_path: Path) -> None:
    from flatwm.report.offline import OfflineRun, convergence, convergence_markdown

    held = [1.0, 0.5, 0.4, 0.42, 0.44]  # lowest at update 200, then rising
    train = [1.0, 0.6, 0.5, 0.45, 0.45]
    rows = [
        {"update": 100.0 * i, "heldout_consistency": h, "train_consistency": t}
        for i, (h, t) in enumerate(zip(held, train))
    ]
    run = OfflineRun(tmp_path, "dmc/walker-run", "random", "random", 0.0, "dynamics", 1, K, rows[-1], rows, 1.0, 400)
    c = convergence(run)
    # the last quarter of 400 updates starts at the last logged update at or before 300
    assert c["from_update"] == 300 and c["tail_change"] == pytest.approx(0.44 / 0.42 - 1)
    assert c["lowest_update"] == 200 and c["above_lowest"] == pytest.approx(0.44 / 0.4 - 1)
    assert convergence(run, "train_consistency")["tail_change"] == pytest.approx(0.0)
    # logged at 0, 100 and 400 only: the quarter reaches back past 300 to the last log before it
    sparse = [r for r in rows if r["update"] in (0.0, 100.0, 400.0)]
    assert convergence(OfflineRun(**{**run.__dict__, "rows": sparse}))["from_update"] == 100
    text = convergence_markdown([run, OfflineRun(**{**run.__dict__, "seed": 2})])
    assert "| 0 | +4.8% (+4.8 to +4.8) from 300 | 200, 200 | +10.0% (+10.0 to +10.0) | +0.0% (+0.0 to +0.0) |" in text


def test_runs_of_different_budgets_are_never_pooled_or_paired(tmp_path: Path) -> None:
    for seed in (1, 2):
        write_run(tmp_path, 0.0, seed, 1.0, 5.0, updates=10)
        write_run(tmp_path, 0.1, seed, 0.5 * seed, 5.0, updates=10)
        write_run(tmp_path, 0.0, seed, 3.0, 5.0, updates=20)  # radius 0 only: nothing to pair at 20
    rows = summary_rows(find_offline_runs([tmp_path], lambda p, why: None))
    held = [r for r in rows if r["quantity"] == "heldout_consistency"]
    assert sorted((r["updates"], r["rho"], r["seeds"], r["mean"]) for r in held) == [
        (10, 0.0, 2, 1.0),
        (10, 0.1, 2, 0.75),
        (20, 0.0, 2, 3.0),
    ]
    assert next(r for r in held if r["rho"] == 0.1)["vs0_diff"] == pytest.approx(-0.25)
