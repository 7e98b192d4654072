"""Issue 12 deliverable 6: the default scenario's verdict does not depend on the host's load.

In virtual time the deadline overruns are host CPU time (reported as a warning); with
--realtime they are the verdict (the wall clock is the deadline there); a scenario may ask for
the deadline in board cycles (`board_deadline`), checked against the Cortex-M measurement of
`make mcu-bench` (bench/mcu.json)."""
import json

from hil_bench import run as R


class Sc:
    def __init__(self, **expect):
        self.expect = expect


def rep(realtime, overruns, board=None):
    return {"realtime": realtime, "ticks": 10,
            "deadline": {"overruns": overruns, "budget_us": 1000, "board": board},
            "fsm": {"visited": [], "final_state": "seated"}, "gait": {"steps": 0, "falls": 0},
            "log": {"records": 10, "lost": 0}, "faults": {"injected": [], "detected": []}}


def test_virtual_time_overruns_are_a_warning_not_a_verdict():
    sc = Sc(max_overruns=0)
    r = rep(False, 3)
    assert R.check_expectations(sc, r) == []
    w = R.expectation_warnings(sc, r)
    assert len(w) == 1 and "3 ticks" in w[0] and "not a verdict" in w[0]


def test_realtime_overruns_are_the_verdict():
    sc = Sc(max_overruns=0)
    r = rep(True, 2)
    assert R.check_expectations(sc, r) == ["deadline overruns 2 > 0"]
    assert R.expectation_warnings(sc, r) == []


def test_board_deadline_from_the_cortex_m_measurement(tmp_path):
    mcu = {"generated_at": "now", "estimates": {
        "fast": {"title": "Fast", "firmware_us": {"p50": 400.0, "p99": 900.0, "max": 1200.0},
                 "ticks_within_1ms": 0.99},
        "slow": {"title": "Slow", "firmware_us": {"p50": 4000.0, "p99": 6000.0, "max": 9000.0},
                 "ticks_within_1ms": 0.0}}}
    p = tmp_path / "mcu.json"
    p.write_text(json.dumps(mcu))
    board = R.board_deadline(str(p))
    assert board["boards"]["fast"]["met"] and not board["boards"]["slow"]["met"]
    assert R.check_expectations(Sc(board_deadline="fast"), rep(False, 0, board)) == []
    failed = R.check_expectations(Sc(board_deadline="slow"), rep(False, 0, board))
    assert failed and "Slow p99 6000 us" in failed[0]
    assert R.board_deadline(str(tmp_path / "missing.json")) is None
    w = R.expectation_warnings(Sc(board_deadline="slow"), rep(False, 0, None))
    assert w and "make mcu-bench" in w[0]
