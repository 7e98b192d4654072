"""The scheduler's real-time mode (issue 7): it asks for SCHED_FIFO for the run, says what it
got, measures start jitter against the wall clock, and gives the policy back afterwards."""
import os
import time

from hil_bench.scheduler import Scheduler


def test_realtime_run_reports_policy_and_jitter_and_restores_the_policy():
    before = os.sched_getscheduler(0)
    ticks = []
    s = Scheduler(lambda: ticks.append(time.perf_counter_ns()), lambda dt: None, realtime=True)
    assert s.run(300) == 300
    summ = s.summary()
    assert summ["rt_policy"].startswith(("SCHED_FIFO", "SCHED_OTHER"))
    jit = summ["deadline"]["jitter_us"]
    assert jit["p50"] >= 0 and jit["max"] >= jit["p99"] >= jit["p50"]
    # 300 ticks take about 300 ms of wall time: the loop follows the clock, it does not race
    assert 0.25 < (ticks[-1] - ticks[0]) / 1e9 < 1.0
    assert os.sched_getscheduler(0) == before


def test_virtual_time_asks_for_nothing():
    s = Scheduler(lambda: None, lambda dt: None)
    s.run(10)
    assert "rt_policy" not in s.summary()
