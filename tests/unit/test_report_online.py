"""The online study's per-arm section on hand-written run directories: arms never pooled, the final
return, AUC and both at equal compute, paired by seed, Fisher over tasks, Holm/BH, the power line."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flatwm.report.load import load_runs
from flatwm.report.online import auc, rows, section
from flatwm.report.tables import comparisons, markdown, paper_dmc_gains, returns_table

scipy_stats = pytest.importorskip("scipy.stats")

STEPS = (0, 500, 1000)


def run(root: Path, task: str, rho: float, seed: int, curve: tuple[float, ...], sps: float = 10.0) -> None:
    d = root / f"{task.replace('/', '-')}-{rho}-{seed}"
    d.mkdir(parents=True)
    cfg = {"agent": "tdmpc2", "task": task, "seed": seed, "steps": 1000, "sam": {"rho": rho, "target": "dynamics"}}
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "eval.csv").write_text("step,episode_reward\n" + "".join(f"{s},{v}\n" for s, v in zip(STEPS, curve)))
    (d / "value_error.csv").write_text("step,episode,v_hat,v_mc,abs_error\n0,0,1,1,0\n")
    (d / "train.csv").write_text(f"step,steps_per_second\n1000,{sps}\n")


@pytest.fixture
def records(tmp_path: Path) -> list:
    # radius 0 ends at 100 + 10 s; 1e-2 ends 20 higher on every seed but one, at 0.8x the speed; 2.5e-5 ties
    for seed in (1, 2, 3):
        for task, shift in (("dmc/walker-walk", 0.0), ("dmc/cheetah-run", 5.0)):
            base = 100.0 + 10 * seed + shift
            run(tmp_path, task, 0.0, seed, (1.0, base / 2, base))
            run(tmp_path, task, 2.5e-5, seed, (1.0, base / 2, base))
            up = 20.0 if seed != 3 else 5.0
            run(tmp_path, task, 1e-2, seed, (1.0, base / 2 + up, base + up), sps=8.0)
    return load_runs([tmp_path])


def test_each_arm_is_paired_with_radius_0_on_final_auc_and_equal_compute(records: list) -> None:
    table = rows(records)
    arms = {r["arm"] for r in table}
    assert arms == {"tdmpc2_sam[dynamics] rho=2.5e-05", "tdmpc2_sam[dynamics] rho=0.01"}  # never pooled
    final = next(r for r in table if r["task"] == "dmc/walker-walk" and r["rho"] == 1e-2 and r["metric"] == "final")
    treated, control = [130.0, 140.0, 135.0], [110.0, 120.0, 130.0]
    res = scipy_stats.ttest_rel(treated, control, alternative="greater")
    assert final["p_one"] == pytest.approx(res.pvalue, rel=1e-6)
    assert final["p_two"] == pytest.approx(scipy_stats.ttest_rel(treated, control).pvalue, rel=1e-6)
    assert final["rel"] == pytest.approx(np.mean(np.subtract(treated, control)) / np.mean(control))
    d = np.subtract(treated, control)
    mde = (scipy_stats.t.ppf(0.95, 2) + scipy_stats.t.ppf(0.8, 2)) * d.std(ddof=1) / math.sqrt(3)
    assert final["mde"] == pytest.approx(mde, rel=1e-6)
    a = next(r for r in table if r["task"] == "dmc/walker-walk" and r["rho"] == 1e-2 and r["metric"] == "auc")
    assert a["control"] == pytest.approx(
        np.mean([auc(r, list(STEPS)) for r in records if r.task == "dmc/walker-walk" and not r.sam["rho"]])
    )
    # the trapezoids: (1 + b/2)/2 * 500 + (b/2 + b)/2 * 500 over 1000 steps
    b = 110.0
    assert auc(
        next(r for r in records if r.task == "dmc/walker-walk" and not r.sam["rho"] and r.seed == 1), list(STEPS)
    ) == pytest.approx(((1 + b / 2) / 2 + (b / 2 + b) / 2) / 2)
    # equal compute: the arm runs at 8 steps/s against 10, so costs 1.25x: read at step 800
    eq = next(
        r for r in table if r["task"] == "dmc/walker-walk" and r["rho"] == 1e-2 and r["metric"] == "final_equal_compute"
    )
    assert eq["cost"] == pytest.approx(1.25)
    # each seed's arm curve (1, b/2 + up, b + up), read 60% of the way from step 500 to 1000
    at_800 = [b / 2 + up + 0.6 * (b / 2) for b, up in ((110.0, 20.0), (120.0, 20.0), (130.0, 5.0))]
    assert eq["treated"] == pytest.approx(np.mean(at_800)) and eq["control"] == pytest.approx(120.0)
    # AUC at equal compute: the window is compute [0, 1000] plain steps, which the arm spends on its steps
    # [0, 800]: trapezoids over 0-500 and 500-800 of its own curve, over 800; radius 0 over its whole span
    ea = next(
        r for r in table if r["task"] == "dmc/walker-walk" and r["rho"] == 1e-2 and r["metric"] == "auc_equal_compute"
    )
    arm_means = [
        ((1 + b / 2 + up) / 2 * 500 + (b / 2 + up + b / 2 + up + 0.6 * b / 2) / 2 * 300) / 800
        for b, up in ((110.0, 20.0), (120.0, 20.0), (130.0, 5.0))
    ]
    assert ea["cost"] == pytest.approx(1.25) and ea["treated"] == pytest.approx(np.mean(arm_means))
    assert ea["control"] == pytest.approx(a["control"])
    tied = next(r for r in table if r["rho"] == 2.5e-5 and r["metric"] == "final")
    assert math.isnan(tied["t"]) and tied["p_two"] == 1.0
    for r in table:
        if "p_family" in r:
            assert r["p_family_holm"] >= r["p_family_bh"] >= r["p_family"] - 1e-12 or r["p_family_holm"] == 1.0


def test_the_section_states_its_definitions_counts_fisher_and_power_and_the_returns_table_splits_radii(
    records: list, tmp_path: Path
) -> None:
    text = section(records, None, paper_dmc_gains(), sam_cost=1.1)
    assert "**Definitions.**" in text and "as given (--sam-cost)" in text
    assert "Fisher's combination of the one-tailed p over tasks" in text
    assert "| tdmpc2_sam[dynamics] rho=0.01 | final | 2 |" in text
    assert "The paper's claimed improvements of the final return" in text and "+2% to +61%" in text
    cells = returns_table(records)
    assert {c.method for c in cells} == {"tdmpc2", "tdmpc2_sam rho=2.5e-05", "tdmpc2_sam rho=0.01"}
    # the returns table's comparison says it leaves the split tasks out, and takes one radius by name
    assert "tdmpc2_sam ran at several radii on dmc/cheetah-run, dmc/walker-walk" in markdown(
        cells, comparisons(cells, "tdmpc2_sam", "tdmpc2"), "tdmpc2_sam", "tdmpc2"
    )
    one = comparisons(cells, "tdmpc2_sam rho=0.01", "tdmpc2")
    assert one["tasks"] == ["dmc/cheetah-run", "dmc/walker-walk"] and one["fisher"] is not None
    assert section([r for r in records if not r.sam["rho"]], None, []) == ""


def _diagnose(d: Path, lam: float, name: str = "diagnostics.json") -> None:
    """A hand-written ``flatwm diagnose`` result: each split's measures a multiple of ``lam``."""
    splits = {
        split: {
            "loss": lam / 100 * scale,
            "lambda_max": lam * scale,
            "r1": {"0": lam / 10 * scale, "0.01": lam / 5 * scale},
            "open_loop": {"latent": [lam / 50 * k * scale for k in range(1, 17)]},
        }
        for split, scale in (("train", 1.0), ("common", 1.5))
    }
    (d / name).write_text(json.dumps({"step": 1000, "splits": splits}))


def test_the_mechanism_is_tested_in_the_papers_direction_in_one_family_and_recomputed_from_the_files(
    records: list, tmp_path: Path
) -> None:
    """Value errors and every diagnosed measure, arm against radius 0 (H1: lower), adjusted with the
    returns as one family; docs/results/online-cpu/check_returns.py recomputes all of it from the files."""
    lams = {}
    for r in records:
        # 1e-2 flattens by a half, with a little seed noise; 2.5e-5 equals radius 0
        lam = (2.0 + r.seed) * (0.5 + 0.01 * r.seed if r.sam["rho"] == 1e-2 else 1.0)
        lams[(r.task, r.sam["rho"], r.seed)] = lam
        _diagnose(r.run_dir, lam)
        _diagnose(r.run_dir, 2 * lam, "diagnostics_500.json")
        (r.run_dir / "value_error.csv").write_text(
            "step,episode,v_hat,v_mc,abs_error,centred_mae_states\n"
            f"0,0,1,1,0,0\n1000,0,1,2,{lam},{lam / 2}\n1000,1,1,2,{3 * lam},{lam}\n"
        )
    records = load_runs([tmp_path])
    table = rows(records, sam_cost=1.25)
    names = {r["measure"] for r in table if r.get("task") == "dmc/walker-walk" and r["rho"] == 1e-2 and "measure" in r}
    for at in ("500", "end"):
        for split in ("train", "common"):  # flatness on both splits
            for q in ("lambda_max", "R1 r=0.01"):
                assert f"{split} {q} @{at}" in names
        for q in ("consistency loss", "open-loop k=16"):  # generalisation, on the held-out split only
            assert f"common {q} @{at}" in names and f"train {q} @{at}" not in names
        assert not {f"{split} R1 r=0 @{at}" for split in ("train", "common")} & names  # the squared gradient norm
    assert {"value error, bias removed @1000", "abs(V - V-hat) @1000"} <= names and len(names) == 14
    row = next(
        r
        for r in table
        if r["task"] == "dmc/walker-walk" and r["rho"] == 1e-2 and r.get("measure") == "common lambda_max @end"
    )
    arm = [1.5 * lams[("dmc/walker-walk", 1e-2, s)] for s in (1, 2, 3)]
    base = [1.5 * lams[("dmc/walker-walk", 0.0, s)] for s in (1, 2, 3)]
    assert row["treated"] == pytest.approx(np.mean(arm)) and row["control"] == pytest.approx(np.mean(base))
    assert row["p_one"] == pytest.approx(scipy_stats.ttest_rel(arm, base, alternative="less").pvalue, rel=1e-6)
    assert row["p_two"] == pytest.approx(scipy_stats.ttest_rel(arm, base).pvalue, rel=1e-6)
    ve = next(r for r in table if r.get("measure") == "value error, bias removed @1000" and r["rho"] == 1e-2)
    assert ve["control"] == pytest.approx(np.mean([0.75 * lams[(ve["task"], 0.0, s)] for s in (1, 2, 3)]))
    # one family: Holm multiplies the smallest p by the number of tests, returns, mechanism and
    # Fisher's combinations (per arm and return metric, over the two tasks) together
    tested = [r for r in table if "p_two" in r]
    fisher = [r for r in table if "chi2" in r]
    assert len(tested) == 2 * 2 * (4 + 14) and len(fisher) == 2 * 4 - 2  # 2.5e-5 ties final and auc: no t, no Fisher
    family = tested + fisher
    smallest = min(family, key=lambda r: r["p_family"])
    assert smallest["p_family_holm"] == pytest.approx(min(1.0, len(family) * smallest["p_family"]))
    f = next(r for r in fisher if r["arm"] == "tdmpc2_sam[dynamics] rho=0.01" and r["fisher"] == "auc")
    ps = [r["p_one"] for r in tested if r.get("metric") == "auc" and r["rho"] == 1e-2]
    assert f["p"] == pytest.approx(scipy_stats.combine_pvalues(ps, method="fisher").pvalue, rel=1e-9)
    # the MDE at Holm's first step: a two-tailed test at 0.05 / m
    final = next(r for r in tested if r.get("metric") == "final" and r["rho"] == 1e-2)
    n, sd = len(final["differences"]), np.std(final["differences"], ddof=1)
    tails = scipy_stats.t.ppf(1 - 0.025 / len(family), n - 1) + scipy_stats.t.ppf(0.8, n - 1)
    assert final["mde_family"] == pytest.approx(tails * sd / math.sqrt(n), rel=1e-6)
    text = section(records, None, paper_dmc_gains(), sam_cost=1.25)
    assert f"{len(family)} tests (16 of returns, 56 of the mechanism, 6 Fisher combinations)" in text
    assert f"under Holm over the {len(family)} tests (its first step: p < 0.05 / {len(family)})" in text
    assert "| task | arm | measure | seeds |" in text
    # the independent recomputation agrees with the report's tables, and catches a changed cell
    (tmp_path / "report.md").write_text(text)
    script = Path(__file__).parents[2] / "docs" / "results" / "online-cpu" / "check_returns.py"
    check = [sys.executable, str(script), str(tmp_path), "--sam-cost", "1.25", "--report", str(tmp_path / "report.md")]
    done = subprocess.run(check, capture_output=True, text=True, timeout=120)
    assert (
        done.returncode == 0 and f"\n{len(tested)} tests and {len(fisher)} Fisher combinations checked" in done.stdout
    )
    assert "0 mismatches" in done.stdout
    cell = f"| common open-loop k=16 @500 | 3 | {2 * 1.5 * 16 / 50 * np.mean(arm) / 1.5:.4g} |"
    assert cell in text
    (tmp_path / "report.md").write_text(text.replace(cell, cell.replace("| 3 |", "| 2 |"), 1))
    done = subprocess.run(check, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "'common open-loop k=16 @500') seeds: report 2, recomputed 3" in done.stderr
    # a run diagnosed at another step (say, not yet finished) is not paired at @end; its @500 still is
    unfinished = next(r for r in records if r.task == "dmc/walker-walk" and r.sam["rho"] == 1e-2 and r.seed == 1)
    d = json.loads((unfinished.run_dir / "diagnostics.json").read_text())
    (unfinished.run_dir / "diagnostics.json").write_text(json.dumps(d | {"step": 800}))
    walker = [r for r in rows(records, 1.25) if r.get("task") == "dmc/walker-walk" and r["rho"] == 1e-2]
    seeds = {r["measure"]: r["seeds"] for r in walker if "measure" in r}
    assert seeds["common lambda_max @end"] == 2 and seeds["common lambda_max @500"] == 3
    (tmp_path / "report.md").write_text(section(records, None, [], sam_cost=1.25))
    done = subprocess.run(check, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "0 mismatches" in done.stdout, done.stderr
    # a changed Fisher p and a changed power figure are caught too
    text = (tmp_path / "report.md").read_text()
    cut = re.search(r"under Holm over the \d+ tests \(its first step: p < 0.05 / \d+\) one of (\d+)%", text)
    assert cut is not None
    (tmp_path / "report.md").write_text(text[: cut.start(1)] + str(int(cut.group(1)) + 3) + text[cut.end(1) :])
    done = subprocess.run(check, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "power under Holm: report" in done.stderr


def _check(root: Path, cost: float, report: Path) -> subprocess.CompletedProcess[str]:
    script = Path(__file__).parents[2] / "docs" / "results" / "online-cpu" / "check_returns.py"
    command = [sys.executable, str(script), str(root), "--sam-cost", str(cost), "--report", str(report)]
    return subprocess.run(command, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("cost", [2.0, 0.8, 1.09, 1.08])
def test_equal_compute_windows_nan_and_missing_measures_agree_with_the_recomputation(
    tmp_path: Path, cost: float
) -> None:
    """Evaluations from step 500 on, a SAM step dearer (window [1000, 2000]) or cheaper ([500, 1600])
    than a plain one: the AUC at equal compute against a dense numerical integral; a NaN diagnosis and
    a measure one seed lacks drop that pair, in the report and in check_returns.py alike."""
    steps = (500, 1000, 1500, 2000)
    curves = {}
    for seed in (1, 2, 3):
        for rho, curve in (
            (0.0, (10, 20 + seed, 40 + 2 * seed, 60 + seed)),
            (1e-2, (12, 25 + seed, 38 + 3 * seed, 70 - seed)),
        ):
            d = tmp_path / f"{rho}-{seed}"
            d.mkdir()
            sam = {"rho": rho, "target": "dynamics"}
            (d / "config.json").write_text(json.dumps({"agent": "tdmpc2", "task": "dmc/walker-walk", "seed": seed, "steps": 2000, "sam": sam}))  # fmt: skip
            (d / "eval.csv").write_text("step,episode_reward\n" + "".join(f"{s},{v}\n" for s, v in zip(steps, curve)))
            (d / "train.csv").write_text("step,steps_per_second\n2000,10\n")
            lam = (2.0 + seed) * (0.5 if rho else 1.0) + 0.1 * seed**2
            _diagnose(d, math.nan if (rho, seed) == (1e-2, 2) else lam)
            if (rho, seed) == (0.0, 3):
                diagnosis = json.loads((d / "diagnostics.json").read_text())
                del diagnosis["splits"]["train"]["r1"]
                (d / "diagnostics.json").write_text(json.dumps(diagnosis))
            curves[(rho, seed)] = curve
    records = load_runs([tmp_path])
    table = rows(records, sam_cost=cost)

    def dense_mean(curve: tuple, lo: float, hi: float) -> float:
        x = np.linspace(lo, hi, 200_001)
        return float(np.interp(x, steps, curve).mean())

    lo, hi = 500 * max(1.0, cost), 2000 * min(1.0, cost)
    arm = [dense_mean(curves[(1e-2, s)], lo / cost, hi / cost) for s in (1, 2, 3)]
    base = [dense_mean(curves[(0.0, s)], lo, hi) for s in (1, 2, 3)]
    row = next(r for r in table if r.get("metric") == "auc_equal_compute")
    assert row["treated"] == pytest.approx(np.mean(arm), rel=1e-6)
    assert row["control"] == pytest.approx(np.mean(base), rel=1e-6)
    final = next(r for r in table if r.get("metric") == "final_equal_compute")
    if cost < 1:  # the arm's step 2000 / 0.8 lies past its last evaluation: no test
        assert "p_two" not in final and final["seeds"] == 0
    lam_row = next(r for r in table if r.get("measure") == "train lambda_max @end")
    r1_row = next(r for r in table if r.get("measure") == "train R1 r=0.01 @end")
    assert lam_row["seeds"] == 2  # seed 2's diagnosis is NaN
    assert r1_row["seeds"] == 1 and "p_two" not in r1_row  # and seed 3's radius 0 has no R1: one pair, no test
    text = section(records, None, [], sam_cost=cost)
    (tmp_path / "report.md").write_text(text)
    done = _check(tmp_path, cost, tmp_path / "report.md")
    assert done.returncode == 0 and "0 mismatches" in done.stdout, done.stdout + done.stderr


def test_two_runs_of_one_arm_with_one_seed_are_refused(records: list, tmp_path: Path) -> None:
    run(tmp_path / "again", "dmc/walker-walk", 1e-2, 2, (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match=r"dmc/walker-walk tdmpc2_sam\[dynamics\] rho=0.01: several runs share a seed"):
        rows(records + load_runs([tmp_path / "again"]))


def test_a_task_whose_runs_share_no_step_still_has_its_mechanism_tested_in_both(tmp_path: Path) -> None:
    """One run started but not evaluated yet (no eval.csv): the task's return tests go, in the report
    and in check_returns.py alike, and its diagnosed measures are still tested, in one family; one
    task, so no Fisher combination (it would be that task's test again)."""
    for seed in (1, 2, 3):
        for rho, lam in ((0.0, 4.0 + seed), (1e-2, 2.0 + seed**2 / 4)):
            run(tmp_path, "dmc/walker-walk", rho, seed, (1.0, 50.0 + seed, 100.0 + seed))
            _diagnose(tmp_path / f"dmc-walker-walk-{rho}-{seed}", lam)
    (tmp_path / "dmc-walker-walk-0.0-3" / "eval.csv").unlink()
    records = load_runs([tmp_path])
    table = rows(records, sam_cost=1.09)
    assert not [r for r in table if "metric" in r] and not [r for r in table if "chi2" in r]
    assert {r["measure"] for r in table if "p_two" in r} == {
        f"{split} {q} @end" for split in ("train", "common") for q in ("lambda_max", "R1 r=0.01")
    } | {"common consistency loss @end", "common open-loop k=16 @end", "abs(V - V-hat) @0"}
    (tmp_path / "report.md").write_text(section(records, None, paper_dmc_gains(), sam_cost=1.09))
    done = _check(tmp_path, 1.09, tmp_path / "report.md")
    assert done.returncode == 0 and "7 tests and 0 Fisher combinations checked" in done.stdout, (
        done.stdout + done.stderr
    )
