"""threads=-1: the governor's arithmetic on given CPU times, and its schedule."""

from __future__ import annotations

import pytest

from flatwm.config import ConfigError, build
from flatwm.train.threads import ThreadGovernor, cpu_times, free_cores


def test_free_cores_leaves_out_what_this_process_used_itself() -> None:
    # 2 cores over 1 s (2 CPU-seconds): another process took one core, we took the other
    assert free_cores(busy_s=2.0, total_s=2.0, own_s=1.0, cores=2) == 1
    # idle apart from us, even while our two threads spin
    assert free_cores(busy_s=2.0, total_s=2.0, own_s=2.0, cores=2) == 2
    # a light neighbour (0.3 of a core) rounds away; a heavy one (0.7) takes a thread
    assert free_cores(busy_s=1.3, total_s=2.0, own_s=1.0, cores=2) == 2
    assert free_cores(busy_s=1.7, total_s=2.0, own_s=1.0, cores=2) == 1
    # never fewer than one, never more than the cores
    assert free_cores(busy_s=16.0, total_s=16.0, own_s=0.0, cores=16) == 1
    assert free_cores(busy_s=0.0, total_s=0.0, own_s=0.0, cores=4) == 4


def test_the_governor_redecides_once_a_period_from_the_interval_since_its_last_decision() -> None:
    clock, machine, own, applied = [0.0], [(0.0, 0.0)], [0.0], []

    def advance(seconds: float, others: float, mine: float) -> None:  # cores busy over it, 2 cores
        clock[0] += seconds
        busy, total = machine[0]
        machine[0] = (busy + (others + mine) * seconds, total + 2 * seconds)
        own[0] += mine * seconds

    gov = ThreadGovernor(2, 10.0, lambda: machine[0], lambda: clock[0], lambda: own[0], applied.append)
    gov.threads = 2
    gov._sample()
    advance(10.0, others=1.0, mine=1.0)
    assert gov.tick() == 1 and applied == [1]  # a neighbour took a core
    advance(5.0, others=0.0, mine=1.0)
    assert gov.tick() == 1 and applied == [1]  # within the period: no decision
    advance(5.0, others=0.0, mine=1.0)
    assert gov.tick() == 2 and applied == [1, 2]  # the neighbour left
    advance(10.0, others=0.1, mine=2.0)
    assert gov.tick() == 2 and applied == [1, 2]  # unchanged: torch is not called again


def test_the_governor_leaves_torch_alone_where_the_machine_cannot_be_read() -> None:
    applied: list[int] = []
    gov = ThreadGovernor(2, 0.0, lambda: None, apply=applied.append)
    before = gov.threads
    assert gov.start(settle=0.0) == before and applied == []


def test_proc_stat_is_read_as_busy_and_total_seconds(tmp_path) -> None:  # noqa: ANN001
    import os

    stat = tmp_path / "stat"
    hz = os.sysconf("SC_CLK_TCK")
    # user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text(f"cpu  {3 * hz} 0 {hz} {10 * hz} {2 * hz} 0 0 0 {hz} 0\ncpu0 1 2 3\n")
    assert cpu_times(stat) == pytest.approx((4.0, 16.0))
    assert cpu_times(tmp_path / "missing") is None


def test_threads_minus_one_is_accepted_and_below_is_refused() -> None:
    from flatwm.agents.tdmpc2 import TDMPC2Config

    assert build(TDMPC2Config, {"threads": -1}).threads == -1
    with pytest.raises(ConfigError, match="threads"):
        build(TDMPC2Config, {"threads": -2})
