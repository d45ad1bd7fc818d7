"""Report tables on fixture run directories written by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from flatwm.report.load import load_runs
from flatwm.report.stats import paired_t_test, sem
from flatwm.report.tables import comparisons, markdown, paper_returns, returns_table


def fake_run(root: Path, task: str, seed: int, rho: float, returns: dict[int, float]) -> Path:
    run_dir = root / f"{task.replace('/', '-')}-{rho}-{seed}"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(
        json.dumps({"agent": "tdmpc2", "task": task, "seed": seed, "sam": {"rho": rho, "target": "dynamics"}})
    )
    rows = ["step,episode_reward,seed"] + [f"{s},{r},{seed}" for s, r in returns.items()]
    (run_dir / "eval.csv").write_text("\n".join(rows) + "\n")
    return run_dir


def test_tables_aggregate_seeds_at_the_last_common_step(tmp_path: Path) -> None:
    base = {1: 100.0, 2: 120.0, 3: 90.0}
    sam = {1: 130.0, 2: 150.0, 3: 95.0}
    for seed in (1, 2, 3):
        fake_run(tmp_path, "dmc/dog-run", seed, 0.0, {0: 1.0, 1000: base[seed], 2000: base[seed] + 1})
        fake_run(tmp_path, "dmc/dog-run", seed, 2.5e-5, {0: 1.0, 1000: sam[seed]} | ({2000: 9.0} if seed < 3 else {}))
    records = load_runs([tmp_path])
    cells = returns_table(records)
    assert {(c.method, c.step) for c in cells} == {
        ("tdmpc2", 1000),
        ("tdmpc2_sam", 1000),
    }  # seed 3 of SAM stops at 1000
    b = next(c for c in cells if c.method == "tdmpc2")
    assert b.mean == pytest.approx(310 / 3) and b.sem == pytest.approx(sem([100, 120, 90])) and b.seeds == [1, 2, 3]
    comp = comparisons(cells, "tdmpc2_sam", "tdmpc2")
    t, p = paired_t_test([130, 150, 95], [100, 120, 90])
    assert comp["tests"]["dmc/dog-run"]["t"] == pytest.approx(t) and comp["tests"]["dmc/dog-run"]["p"] == pytest.approx(
        p
    )
    assert comp["gains"]["aggregated_return_gain"] == pytest.approx((375 - 310) / 310)
    text = markdown(cells, comp, "tdmpc2_sam", "tdmpc2")
    assert (
        "| dmc/dog-run | tdmpc2 | 1000 | 3 |" in text and "428 ± 39" in text and "552 ± 17" in text
    )  # the paper's Table 10
    assert "Fisher's combined p over the 1 task(s) with a defined test" in text
    with pytest.raises(ValueError, match="not an evaluation step of every run"):
        returns_table(records, step=2000)


def test_fisher_counts_a_task_won_on_every_seed_as_one_lost_on_every_seed(tmp_path: Path) -> None:
    # cartpole: SAM ahead by exactly 10 on every seed (t = +inf, p = 0); reacher: behind by 10
    # on every seed (t = -inf, p = 1); walker: every seed tied (no t): only walker is left out
    for seed in (1, 2, 3):
        for task, delta in (("dmc/cartpole-swingup", 10.0), ("dmc/reacher-easy", -10.0), ("dmc/walker-walk", 0.0)):
            fake_run(tmp_path, task, seed, 0.0, {1000: 100.0 * seed})
            fake_run(tmp_path, task, seed, 2.5e-5, {1000: 100.0 * seed + delta})
    comp = comparisons(returns_table(load_runs([tmp_path])), "tdmpc2_sam", "tdmpc2")
    assert comp["tests"]["dmc/cartpole-swingup"]["p"] == 0.0 and comp["tests"]["dmc/reacher-easy"]["p"] == 1.0
    assert comp["fisher_tasks"] == ["dmc/cartpole-swingup", "dmc/reacher-easy"]
    assert comp["fisher"] == (math.inf, 0.0)


def test_paper_columns_equal_the_shipped_reference() -> None:
    paper = paper_returns()
    shared = Path(__file__).resolve().parents[3] / "shared" / "reference" / "paper_table10_dmc.csv"
    if shared.exists():
        import csv

        with shared.open(newline="") as f:
            for row in csv.DictReader(f):
                assert paper[(row["task"], row["method"])] == (float(row["mean"]), float(row["sem"]))
    assert paper[("walk", "tdmpc2_sam")] == (885.0, 44.0)  # Table 9, HumanoidBench


def test_report_command_writes_markdown_and_figure(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from flatwm.cli import main

    for seed in (1, 2):
        fake_run(tmp_path / "runs", "dmc/cartpole-swingup", seed, 0.0, {0: 10.0, 500: 50.0 + seed})
        fake_run(tmp_path / "runs", "dmc/cartpole-swingup", seed, 1e-3, {0: 10.0, 500: 60.0 + 3 * seed})
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    text = (tmp_path / "out" / "report.md").read_text()
    assert "| dmc/cartpole-swingup | tdmpc2_sam | 500 | 2 | 64.5 ± 1.5 | — |" in text
    assert "average per-task gain +25.2%" in text and (tmp_path / "out" / "learning_curves.png").stat().st_size > 0
    page = (tmp_path / "out" / "index.html").read_text()
    assert page.startswith("<!doctype html>") and '<img alt="learning curves" src="learning_curves.png">' in page
    assert "<td>dmc/cartpole-swingup</td><td>tdmpc2_sam</td><td>500</td><td>2</td><td>64.5 ± 1.5</td>" in page
    assert main(["report", str(tmp_path / "nothing")]) == 2


def fake_twister_run(root: Path, game: str, seed: int, rho: float, score: float, target: str = "dynamics") -> Path:
    run_dir = root / f"{game}-{rho}-{target}-{seed}"
    run_dir.mkdir(parents=True)
    sam = {"rho": rho, "target": target}
    (run_dir / "config.json").write_text(
        json.dumps({"agent": "twister", "task": f"atari/{game}", "seed": seed, "sam": sam})
    )
    (run_dir / "eval.csv").write_text(f"step,episode_reward,seed\n100000,{score},{seed}\n")
    return run_dir


def test_atari_section_normalises_aggregates_and_compares(tmp_path: Path) -> None:
    import numpy as np

    from flatwm.envs.atari_scores import human_normalised
    from flatwm.report.atari import atari_section, hns_matrix
    from flatwm.report.stats import probability_of_improvement

    scores = {"Pong": ([-20.0, -10.0, 0.0], [-5.0, 5.0, 10.0]), "Boxing": ([2.0, 4.0, 6.0], [6.0, 8.0, 1.0])}
    for game, (base, sam) in scores.items():
        for seed in (1, 2, 3):
            fake_twister_run(tmp_path, game, seed, 0.0, base[seed - 1])
            fake_twister_run(tmp_path, game, seed, 1e-3, sam[seed - 1])
    records = load_runs([tmp_path])
    assert {r.method for r in records} == {"twister", "twister_sam"}  # dynamics is TWISTER's default target
    ablation = fake_twister_run(tmp_path / "ablation", "Pong", 1, 1e-3, 0.0, target="world_model")
    assert {r.method for r in load_runs([ablation])} == {"twister_sam[world_model]"}
    cells = returns_table(records)
    games = ["Boxing", "Pong"]
    m = hns_matrix(cells, "twister_sam", games, 3)
    assert m[:, 1].tolist() == pytest.approx([human_normalised("Pong", s) for s in scores["Pong"][1]])
    assert human_normalised("Pong", 14.6) == pytest.approx(1.0) and human_normalised("Boxing", 0.1) == 0.0
    text = atari_section(cells, "twister_sam", "twister", reps=200)
    assert "## Atari-100k" in text and "| Pong | twister_sam |" in text
    poi = probability_of_improvement(m, hns_matrix(cells, "twister", games, 3))
    assert f"P(twister_sam > twister) = {poi:.3f}" in text
    # Pong: of the 9 (SAM, baseline) pairs SAM wins all but -5 against 0
    pong = probability_of_improvement(m[:, 1:], hns_matrix(cells, "twister", games, 3)[:, 1:])
    assert pong == pytest.approx(8 / 9)
    mean_sam = float(np.mean(m))
    assert f"| twister_sam | {mean_sam:.3f} [" in text
    assert "the paper's TWISTER" in text  # Boxing and Pong are in the paper's Table 1
