"""Deliverable 6 of issue 11, "one client": a scenario's `push = {...}` goes through host_tools'
own Link (get_info, get_params, set_params) and key_cmd.Signer over the bench's BLE twin, in
virtual time, and report.json records what that client saw.  Ideal plant, a few seconds."""
import json
import os

from firmware import params as P
from firmware import protocol as PR
from hil_bench import run as R
from hil_bench import scenario as S

SCENARIO = {
    "name": "two pushes", "plant": "ideal", "max_s": 4.0, "end_after_s": 0.5,
    "step": [
        {"when": "seated", "after_ms": 400, "push": {"max_hip_flexion_deg": 32,
                                                      "step_time_s": 1.1}},
        {"when": "seated", "after_ms": 300, "push": {"max_hip_flexion_deg": 45}},  # > 40: NAK
        {"when": "seated", "after_ms": 900, "note": "done"},
    ],
}


def _run(tmp_path, name):
    out = str(tmp_path / name)
    R.run(S.Scenario(dict(SCENARIO)), plant="ideal", seed=1, quiet=True, out=out)
    with open(os.path.join(out, "report.json")) as f:
        return json.load(f)


def test_scenario_pushes_go_through_the_host_link_and_report_what_it_saw(tmp_path):
    rep = _run(tmp_path, "a")
    ok, bad = [p["result"] for p in rep["app"]["pushes"]]
    # the first: the whole user sequence, each request answered once, seqs +1 per request
    names = [e["request"] for e in ok["exchanges"]]
    # (GET_PARAMS in pieces of 55, protocol.MAX_GET_COUNT; the table has firmware.params.N_PARAMS
    # rows, 67 since the eighth session)
    assert names == ["GET_INFO", "GET_PARAMS 0..54", "GET_PARAMS 55..66", "GET_AUTH",
                     "SET_PARAMS chunk 1/2", "SET_PARAMS chunk 2/2"]
    seqs = [e["seq"] for e in ok["exchanges"]]
    assert seqs == [(seqs[0] + i) & 0xFF for i in range(len(seqs))]
    assert [e["reply"] for e in ok["exchanges"]][-2:] == ["ACK", "ACK"]
    assert all(e["tries"] == 1 for e in ok["exchanges"])
    assert ok["answer"] == "ACK" and ok["param_seq"] == 1 and ok["crc_matches_sent"]
    want = P.defaults()
    want[P.P_MAX_HIP_FLEXION_DEG] = 32000
    want[P.P_STEP_TIME_S] = 1100
    assert ok["table_crc"] == PR.table_crc(want)
    # in virtual time: answered within a few round trips of the twin's 2..12 ms latencies
    assert 0.0 < ok["answered_at_s"] - ok["sent_at_s"] < 0.5
    # the second: refused by the device's validation, reported with the pid and the reason
    assert bad["answer"] == "NAK"
    assert bad["errors"] == [{"pid": "max_hip_flexion_deg", "reason": "above_max"}]
    assert bad["exchanges"][-1]["reply"] == "NAK"
    assert rep["fsm"]["final_state"] == "seated"


def test_scenario_pushes_are_deterministic(tmp_path):
    a = _run(tmp_path, "a")["app"]["pushes"]
    b = _run(tmp_path, "b")["app"]["pushes"]
    assert a == b
