"""The report's study sections on fixture run directories written by hand: radius, attachment,
Hessian, value error and overhead, each with the figures it promises, and silent without data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flatwm.report.load import load_runs
from flatwm.report.sections import (
    attachment_section,
    hessian_section,
    kept_diagnostics,
    overhead_section,
    radius_rows,
    radius_section,
    value_error_section,
)
from flatwm.report.stats import paired_t_test, sem


def run(
    root: Path,
    task: str,
    seed: int,
    rho: float,
    target: str,
    ret: float,
    sps: float = 10.0,
    lam: float | None = None,
    steps: int = 1000,
) -> Path:
    d = root / f"{task.replace('/', '-')}-{target}-{rho}-{seed}-{steps}"
    d.mkdir(parents=True)
    cfg = {"agent": "tdmpc2", "task": task, "seed": seed, "steps": steps, "sam": {"rho": rho, "target": target}}
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "eval.csv").write_text(f"step,episode_reward,seed\n0,1.0,{seed}\n1000,{ret},{seed}\n")
    (d / "value_error.csv").write_text(
        "step,episode,v_hat,v_mc,abs_error,centred_mae_states\n"
        f"0,0,1.0,3.0,2.0,1.0\n1000,0,{ret / 10},{ret / 10 + seed},{seed},{seed * (0.5 if rho else 1.0)}\n"
        f"1000,1,{ret / 10},{ret / 10 + 3 * seed},{3 * seed},{seed * (0.5 if rho else 1.0)}\n"
    )
    (d / "train.csv").write_text(f"step,steps_per_second\n500,{2 * sps}\n1000,{sps}\n")
    if lam is not None:
        split = {
            "loss": lam / 1e6,
            "lambda_max": lam,
            "per_batch_spread": {"mean": 2 * lam, "std": 1.0, "min": lam, "max": 3 * lam},
            "open_loop": {"windows": 8, "latent": [lam / 1e4, lam / 1e3], "reward": [0.1, 0.2]},
            "r1": {"0": lam / 1e5, "0.01": lam / 1e4, **({"0.1": 1.0} if seed == 1 else {})},
        }
        terms = {
            "name": "the bound's computable part (Omega omitted)",
            "episodes": 1,
            "seed": 0,
            "l_hat": lam / 1000,
            "r1_at_training_radius": lam / 100,
            "m_loss": lam / 10,
            "n": 500,
            "sqrt_m_loss_over_n": (lam / 5000) ** 0.5,
            "value_error": {"mean_abs_error": lam / 10},
        }
        (d / "diagnostics.json").write_text(
            json.dumps({"loss": "the consistency loss", "step": 1000, "splits": {"train": split}, "theorem1": terms})
        )
    return d


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    for seed in (1, 2):
        run(root, "dmc/humanoid-run", seed, 0.0, "dynamics", 100.0 + seed, sps=10.0, lam=140.0 + 2 * seed)
        for rho, ret in ((1e-3, 80.0), (5e-7, 150.0)):
            run(root, "dmc/humanoid-run", seed, rho, "dynamics", ret + seed, sps=8.0, lam=90.0 + seed**2)
        run(root, "dmc/humanoid-run", seed, 5e-7, "policy", 120.0 + 2 * seed, sps=9.0)
    return root


def test_radius_and_attachment_tables(runs: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    records = load_runs([runs])
    rows = radius_rows(records)
    assert [(r["target"], r["rho"]) for r in rows] == [("dynamics", 0.0), ("dynamics", 5e-7), ("dynamics", 1e-3)]
    assert rows[1]["returns"] == [151.0, 152.0]
    text = radius_section(records, tmp_path)
    assert "| dmc/humanoid-run | dynamics | 5e-07 | 1000 | 2 | 151.5 ± 0.5 | 492 ± 34 |" in text  # the paper's Table 5
    assert (tmp_path / "return_vs_radius.png").stat().st_size > 0
    text = attachment_section(records)
    assert "| dmc/humanoid-run | none | 1000 | 2 | 101.5 ± 0.5 | 301 ± 11 |" in text  # Table 7
    assert "| dmc/humanoid-run | policy | 1000 | 2 | 123.0 ± 1.0 | 463 ± 49 |" in text


def test_hessian_value_error_and_overhead(runs: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    records = load_runs([runs])
    text = hessian_section(records)
    assert "| dmc/humanoid-run | train | tdmpc2 | 0 | 2 | 143.0 ± 1.0 | 286 ± 1 | 1000 | 141.6 |" in text  # Table 8
    assert "2 run(s) have no diagnostics.json" in text  # the policy-target runs
    # paired by seed as returns are: SAM's lambda_max 91, 94 against 142, 144; lower is flatter
    t, p = paired_t_test([142.0, 144.0], [91.0, 94.0])
    assert f"| dmc/humanoid-run | 0.001 | -50.5 | {t:.2f} | {p:.3f} | 2 |" in text
    assert "lambda_max on the train split, tdmpc2_sam against tdmpc2, paired by seed" in text
    # each split's loss at the diagnosed weights, per arm (descriptive): lambda_max / 1e6 by construction
    assert "### The loss at the diagnosed weights" in text
    assert f"| dmc/humanoid-run | train | tdmpc2 | 0 | 2 | 0.000143 ± {sem([0.000142, 0.000144]):.2g} |" in text
    # the open-loop latent error at its longest horizon (k = 2 here): lambda_max / 1000 by construction
    assert "### Open-loop latent error at k = 2" in text
    assert f"| dmc/humanoid-run | train | tdmpc2 | 0 | 2 | 0.143 ± {sem([0.142, 0.144]):.2g} |" in text
    t, p = paired_t_test([0.142, 0.144], [0.091, 0.094])
    assert f"| dmc/humanoid-run | 0.001 | -0.0505 | {t:.2f} | {p:.3f} | 2 |" in text
    # R1 of the split's loss at the radii every diagnosis has (0.1 only seed 1's: left out)
    assert "| task | split | method | rho | runs | R1 at r=0 (mean ± SEM) | R1 at r=0.01 (mean ± SEM) |" in text
    assert f"| dmc/humanoid-run | train | tdmpc2 | 0 | 2 | 0.00143 ± {sem([0.00142, 0.00144]):.2g} | 0.0143 ± " in text
    t, p = paired_t_test([0.0142, 0.0144], [0.0091, 0.0094])
    assert "R1 at r = 0.01 on the train split, tdmpc2_sam against tdmpc2, paired by seed" in text
    assert f"| dmc/humanoid-run | 0.001 | -0.00505 | {t:.2f} | {p:.3f} | 2 |" in text
    assert "r=0.1" not in text and "Radii some diagnoses lack, left out: 0.1." in text
    # a diagnosis from before R1 was measured is left out of the R1 table, and the table says so
    old = next(d for d in runs.iterdir() if (d / "diagnostics.json").exists())
    diagnosis = json.loads((old / "diagnostics.json").read_text())
    saved = diagnosis["splits"]["train"].pop("r1")
    (old / "diagnostics.json").write_text(json.dumps(diagnosis))
    assert "1 diagnosis(es) without R1 (from before it was measured)" in hessian_section(records)
    diagnosis["splits"]["train"]["r1"] = saved
    (old / "diagnostics.json").write_text(json.dumps(diagnosis))
    terms = "| 0.143 | 1.43 | 14.3 | 500 | 0.169 | 14.3 ± 0.1 |"
    assert "| dmc/humanoid-run | tdmpc2 | 0 | 2 " + terms in text  # Theorem 1's terms, means over the two runs
    assert "abs(V - V-hat) on the diagnosed episodes, tdmpc2_sam against tdmpc2" in text
    # a kept checkpoint's diagnosis (flatwm diagnose --checkpoint checkpoint_500.pt) is a section of its own
    for d in runs.iterdir():
        if (d / "diagnostics.json").exists():
            kept = json.loads((d / "diagnostics.json").read_text())
            kept["step"] = 500
            kept["splits"]["train"]["lambda_max"] /= 2
            (d / "diagnostics_500.json").write_text(json.dumps(kept))
            (d / "diagnostics_1000.json").write_text(json.dumps(kept))
            (d / "diagnostics_biased.json").write_text(json.dumps(kept))  # a study's own file, not a kept checkpoint's
    assert kept_diagnostics(records) == ["diagnostics_500.json", "diagnostics_1000.json"]  # in step order
    text = hessian_section(records, name="diagnostics_500.json")
    assert text.startswith(
        "## Top Hessian eigenvalue of the dynamics loss at the kept checkpoint (diagnostics_500.json)"
    )
    assert "| dmc/humanoid-run | train | tdmpc2 | 0 | 2 | 71.5 ± 0.5 | 286 ± 1 | 500 | 141.6 |" in text
    text = value_error_section(records, tmp_path)
    # per run at step 1000: mean(seed, 3 seed) = 2 seed -> runs 2 and 4
    assert f"| dmc/humanoid-run | tdmpc2 | 0 | 1000 | 2 | 3.000 ± {sem([2.0, 4.0]):.3f} |" in text
    for rho in ("0.001", "5e-07"):  # each radius its own row of its own two runs, never pooled into four
        assert f"| dmc/humanoid-run | tdmpc2_sam | {rho} | 1000 | 2 | 3.000 ± {sem([2.0, 4.0]):.3f} |" in text
    assert (tmp_path / "value_error.png").stat().st_size > 0
    # every method's error is 2 * seed: paired by seed, SAM ties the baseline on every seed
    assert "abs(V - V-hat) at each method's last common evaluation step, tdmpc2_sam against tdmpc2" in text
    assert "| dmc/humanoid-run | 5e-07 | 0 | undefined (every seed tied) | 1.000 | 2 |" in text
    # the error along episodes with the bias removed: half the baseline's on every seed
    assert "**mean abs(e - mean e) along each episode, e = V-hat(s_t) - G_t" in text
    assert f"| dmc/humanoid-run | tdmpc2 | 0 | 1000 | 2 | 1.500 ± {sem([1.0, 2.0]):.3f} |" in text
    assert "value error, bias removed at each method's last common evaluation step" in text
    text = overhead_section(records, "tdmpc2_sam", "tdmpc2")
    assert "| dmc/humanoid-run | 0.1000 | 0.1250 | 1.25x |" in text
    # a run that stopped short of its budget has not paid its share of updates: it is left out
    run(runs, "dmc/humanoid-run", 3, 1e-3, "dynamics", 80.0, sps=1000.0, steps=5000)
    records = load_runs([runs])
    assert [r.finished for r in records].count(False) == 1
    assert "| dmc/humanoid-run | 0.1000 | 0.1250 | 1.25x |" in overhead_section(records, "tdmpc2_sam", "tdmpc2")


def test_sections_say_what_is_missing_and_stay_silent_without_data(tmp_path: Path) -> None:
    d = run(tmp_path / "one", "dmc/walker-walk", 1, 0.0, "dynamics", 5.0)
    (d / "value_error.csv").unlink()
    records = load_runs([tmp_path / "one"])
    assert radius_section(records, None) == attachment_section(records) == ""
    assert value_error_section(records, None) == overhead_section(records, "tdmpc2_sam", "tdmpc2") == ""
    assert "No run has diagnostics yet" in hessian_section(records)
    # one measured by the instrument before the named splits is not compared with anything
    (d / "diagnostics.json").write_text(json.dumps({"lambda_max_mean": 1.0, "r1": {"mean": 0.1}, "step": 1000}))
    assert "1 run(s) have a diagnostics.json from before the named splits" in hessian_section(records)


def test_report_command_writes_every_section_and_figure(runs: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from flatwm.cli import main

    out = tmp_path / "out"
    assert main(["report", str(runs), "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    for heading in (
        "## Return against SAM's radius",
        "## Where SAM is applied",
        "## Value error",
        "## Top Hessian",
        "## Compute overhead",
    ):
        assert heading in text, heading
    for figure in ("learning_curves.png", "return_vs_radius.png", "value_error.png"):
        assert (out / figure).stat().st_size > 0 and f"({figure})" in text
    assert "No evaluation step is shared" not in text
    # a run that has not evaluated yet leaves its task without a common step: the report says so
    started = run(runs, "dmc/humanoid-run", 9, 0.0, "dynamics", 1.0)
    (started / "eval.csv").write_text("step,episode_reward,seed\n")
    assert main(["report", str(runs), "--out", str(out)]) == 0
    assert "No evaluation step is shared by every run of dmc/humanoid-run" in (out / "report.md").read_text()
