"""The app channel on the bench, mid-walk (issue 11 item 8): a module status string written by
the app side is not the module's, so `%DISCONNECT%` from the tablet must not release the
pilot's held forward button; a real crutch loss still does, within PILOT_TIMEOUT_MS
(docs/protocol.md s.1 property 3, s.2.2; docs/security.md T10).  Ideal plant, one walk: the
default scenario up to continuous walking, two forged status strings from the app, then the
crutch disconnects for real."""
import os

import pytest

from firmware import protocol as P
from firmware.control import fsm as F
from hil_bench import scenario as S
from hil_bench.bench import Bench

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT = os.path.join(HERE, "..", "..", "hil_bench", "scenarios", "default.toml")
FORGED_AT_STEP = 2
LOST_AT_STEP = 5


@pytest.fixture(scope="module")
def walk():
    doc = S.load(DEFAULT)
    steps = doc.steps[:6] + [                                 # ... press and hold forward
        {"when": "single_stance", "min_steps": FORGED_AT_STEP, "fault": "ble",
         "call": "app_write", "args": ["%DISCONNECT%"]},
        {"when": "double_stance", "after_ms": 200, "fault": "ble", "call": "app_write",
         "args": ["%CONNECT,0,001EC0A1B2C3%%DISCONNECT%"]},
        {"when": "single_stance", "min_steps": LOST_AT_STEP, "fault": "ble",
         "call": "disconnect", "args": ["pilot"]},
        {"when": "static_split_stance", "after_ms": 300, "note": "done"}]
    sc = S.Scenario({"name": "forged status, then crutch loss", "plant": "ideal", "step": steps})
    b = Bench(plant="ideal", seed=2)
    r = S.Runner(sc, b)
    trace = []                                # (tick, held, FSM state, steps)

    def after():
        r.after_tick()
        trace.append((b.scheduler.ticks, b.hw.link.held, b.state, b.loop.fsm.steps))
    b.scheduler.after_tick = after
    b.run(60000, stop=lambda: r.finished)
    fired = {}
    for t_s, _state, what in r.log:
        fired.setdefault(what, []).append(int(round(t_s * 1000)))
    yield b, r, trace, fired
    b.close()


def test_forged_disconnect_from_the_app_does_not_stop_the_walk(walk):
    b, r, trace, fired = walk
    assert r.finished, r.log
    forged = fired["fault ble"][:2]
    lost = fired["fault ble"][2]
    assert b.hw.link.disconnects >= 2                   # seen and counted, nothing else
    held = [t for t, h, _s, _n in trace if h & P.HELD_FWD]
    assert held[0] < forged[0] and held[-1] >= lost     # forward held through both strings
    steps_at_loss = [n for t, _h, _s, n in trace if t == lost][0]
    assert steps_at_loss >= LOST_AT_STEP                # the walk went on after them
    assert F.FAULT not in set(s for _t, _h, s, _n in trace)


def test_a_real_crutch_loss_releases_forward_within_the_pilot_timeout(walk):
    b, r, trace, fired = walk
    lost = fired["fault ble"][2]
    released = [t for t, h, _s, _n in trace if t > lost and not h & P.HELD_FWD][0]
    # the last pilot frame the firmware can have accepted was sent before the disconnect
    assert released - lost <= P.PILOT_TIMEOUT_MS + 1
    assert b.hw.link.pilot_timeouts == 1 and not b.hw.link.pilot_ok
    assert trace[-1][2] == F.STATIC_SPLIT_STANCE        # the walk stopped, standing
    assert trace[-1][3] <= LOST_AT_STEP + 1


# ---------------------------------------------------------------- item 9: pilot frames
def _pilot_frames_seen_by_the_app(ble_modules):
    """Clicks on the crutch and a parameter push; -> (pilot frames the app side received,
    PILOT_ACKs the crutch received, events the firmware queued, push record, bench)."""
    import icd_client_path  # noqa: F401  (tests/host on sys.path for the ICD client)
    import icd_client as C
    b = Bench(plant="ideal", seed=5, ble_modules=ble_modules)
    tap = b.ble_twin.app_tap()
    b.run(300)
    for _ in range(4):
        b.press(P.BTN_BACKWARD)         # seated: backward does nothing but is acknowledged
        b.run(120)
        b.release(P.BTN_BACKWARD)
        b.run(200)
    rec = b.app_push({"max_hip_flexion_deg": 33})
    b.run(400)
    seen = C.frames(bytes(tap))
    pilot_at_app = [f for f in seen if 0x10 <= f[0] < 0x20]
    app_at_app = [f for f in seen if f[0] >= 0x20]
    return pilot_at_app, app_at_app, b.ble_twin.crutch.acked, rec, b


def test_two_modules_no_pilot_frame_reaches_the_app():
    pilot, app, acked, rec, b = _pilot_frames_seen_by_the_app(2)
    assert len(acked) == 8                 # every press and release acknowledged to the crutch
    assert pilot == []                     # ... and none of it reaches the tablet
    assert rec["answer"] == "ACK" and len(app) >= 6
    # a BUTTON written by the tablet's module is not a pilot frame: dropped, no event
    b.ble_twin.app_write(P.encode_frame(P.T_BUTTON, 77, P.button_body(P.BTN_FORWARD,
                                                                      P.ACT_PRESS, 1)))
    b.run(100)
    assert b.hw.link.wrong_channel == 1 and b.state == F.SEATED and b.hw.link.held == 0
    b.close()


def test_one_shared_module_leaks_the_acks_residual_r5():
    # the seed's topology: a transparent module sends every byte to every peer (docs/security.md
    # R5); the leak is the crutch's button-frame timing, which STATUS `held` shows anyway
    pilot, app, acked, rec, b = _pilot_frames_seen_by_the_app(1)
    assert len(acked) == 8 and rec["answer"] == "ACK"
    assert {f[0] for f in pilot} == {P.T_PILOT_ACK} and len(pilot) >= 8
    b.close()
