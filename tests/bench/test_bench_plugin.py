"""The bench as a pytest plugin: the `bench` fixture drives the closed loop."""
from firmware import protocol as PR
from firmware.control import fsm as F


def test_bench_fixture_boots_and_obeys_the_pilot(bench):
    bench.run(1500)                      # bring-up: drives enabled, sensors valid
    assert bench.hw.ready
    assert bench.state == F.SEATED
    assert bench.loop.fault_bits == 0
    bench.press(PR.BTN_FORWARD)
    bench.run(150)
    bench.release(PR.BTN_FORWARD)
    bench.run(100)
    assert bench.state == F.SEATED_TO_BENT


def test_app_channel_cannot_cause_motion(bench):
    # a parameter push over the app channel changes the gait, never the state
    bench.run(1500)
    rec = bench.app_push({"max_hip_flexion_deg": 32})
    bench.run(500)
    assert bench.state == F.SEATED
    assert rec["answer"] == "ACK" and bench.loop.values[1] == 32000
    replies = bench.app_replies()
    assert replies, "the device answers the push"
