"""Scenario files (TOML) and the runner that plays them against a Bench.

A scenario is a list of pilot actions, app-channel parameter pushes and fault injections, plus
expectations.  Actions fire either at an absolute time or in reaction to the firmware state the
pilot can perceive (the device's posture and cues), like a person would use the crutch:

    name = "default walking"
    plant = "dynamic"          # default plant (the CLI --plant overrides)
    max_s = 120                # hard stop
    end_after_s = 1.0          # stop this long after the last step ran

    [[step]]                   # fires when state == "seated" has lasted >= 500 ms
    when = "seated"            # a state name, or "any"
    after_ms = 500
    press = "forward"          # press / release / click ("forward" | "backward")
    min_steps = 0              # optional: only once the firmware counted this many steps

    [[step]]
    at_s = 12.0                # absolute time instead of a state
    push = { max_hip_flexion_deg = 32 }        # parameter push over the app channel: the
    #                          bench's tablet runs host_tools' Link (Bench.app_push); report.json
    #                          records what it saw (ACK / NAK + reasons, param_seq, seqs)

    [[step]]
    at_s = 20.0
    fault = "enc.hip_l"        # a twin (see Bench.targets())
    set = { stuck_count = 4000 }               # knob values, or call = "inject_fault", args = [...]

    [expect]
    states = "all"             # or a list of state names
    min_steps = 10
    no_falls = true
    max_overruns = 0
    loaded_knee_unlocks = 0
"""

import tomllib

from firmware import params as P
from firmware import protocol as PR
from firmware.control import fsm as F

BUTTONS = {"forward": PR.BTN_FORWARD, "backward": PR.BTN_BACKWARD}
STEP_KEYS = {"when", "after_ms", "at_s", "press", "release", "click", "min_steps", "push",
             "fault", "set", "call", "args", "note"}
EXPECT_KEYS = {"states", "min_steps", "no_falls", "max_overruns", "loaded_knee_unlocks",
               "max_log_lost", "faults_detected", "final_state"}


class ScenarioError(ValueError):
    """A scenario file that cannot be run (one-line message for the CLI)."""


class Scenario:
    def __init__(self, doc, source="<scenario>"):
        self.source = source
        self.name = str(doc.get("name", source))
        self.description = str(doc.get("description", ""))
        self.plant = doc.get("plant", "dynamic")
        self.max_s = float(doc.get("max_s", 120.0))
        self.end_after_s = float(doc.get("end_after_s", 1.0))
        self.seed = int(doc.get("seed", 0))
        self.params = dict(doc.get("params", {}))
        self.steps = [self._check_step(i, s) for i, s in enumerate(doc.get("step", []))]
        self.expect = dict(doc.get("expect", {}))
        bad = set(self.expect) - EXPECT_KEYS
        if bad:
            raise ScenarioError("%s: unknown expectation(s) %s" % (source, ", ".join(sorted(bad))))
        unknown = set(doc) - {"name", "description", "plant", "max_s", "end_after_s", "seed",
                              "params", "step", "expect"}
        if unknown:
            raise ScenarioError("%s: unknown key(s) %s" % (source, ", ".join(sorted(unknown))))

    def _check_step(self, i, s):
        where = "%s: step %d" % (self.source, i + 1)
        if not isinstance(s, dict):
            raise ScenarioError("%s: not a table" % where)
        bad = set(s) - STEP_KEYS
        if bad:
            raise ScenarioError("%s: unknown key(s) %s" % (where, ", ".join(sorted(bad))))
        if ("when" in s) == ("at_s" in s):
            raise ScenarioError("%s: give exactly one of 'when' (a state) or 'at_s'" % where)
        if "when" in s and s["when"] != "any" and s["when"] not in F.STATE_NAMES:
            raise ScenarioError("%s: unknown state %r" % (where, s["when"]))
        actions = [k for k in ("press", "release", "click", "push", "fault") if k in s]
        if len(actions) > 1:
            raise ScenarioError("%s: one action per step, got %s" % (where, ", ".join(actions)))
        for k in ("press", "release", "click"):
            if k in s and s[k] not in BUTTONS:
                raise ScenarioError("%s: %s must be 'forward' or 'backward'" % (where, k))
        if "push" in s:
            for name in s["push"]:
                if P.by_name(name) < 0:
                    raise ScenarioError("%s: unknown parameter %r" % (where, name))
        return s


def load(path):
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as e:
        raise ScenarioError("cannot read scenario %s: %s" % (path, e.strerror or e))
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("%s: not valid TOML: %s" % (path, e))
    return Scenario(doc, str(path))


class Runner:
    """Plays a Scenario on a Bench, one tick at a time (called by the bench after each tick)."""

    CLICK_MS = 120

    def __init__(self, scenario, bench):
        self.sc = scenario
        self.bench = bench
        self.i = 0
        self.state = -1
        self.since_ms = 0
        self.releases = []           # (due tick, button)
        self.injected = []           # dicts: what, at_s, state
        self.pushes = []             # dicts: at_s, set, result (the client's record, filled in
        #                              as its requests are answered: hil_bench/app_client.py)
        self.done_at = None
        self.log = []

    @property
    def finished(self):
        return self.i >= len(self.sc.steps)

    def after_tick(self):
        b = self.bench
        fsm = b.loop.fsm
        tick = b.scheduler.ticks
        if fsm.state != self.state:
            self.state = fsm.state
            self.since_ms = 0
        else:
            self.since_ms += 1
        while self.releases and self.releases[0][0] <= tick:
            _, btn = self.releases.pop(0)
            b.ble_twin.release(btn)
        if self.finished:
            if self.done_at is None:
                self.done_at = b.t
            return
        s = self.sc.steps[self.i]
        if "at_s" in s:
            due = b.t >= float(s["at_s"])
        else:
            want = s["when"]
            due = (want == "any" or F.STATE_NAMES[fsm.state] == want) and \
                self.since_ms >= int(s.get("after_ms", 0))
        if due and fsm.steps < int(s.get("min_steps", 0)):
            due = False
        if not due:
            return
        self._fire(s)
        self.i += 1
        self.since_ms = 0

    def _fire(self, s):
        b = self.bench
        what = None
        if "press" in s:
            b.ble_twin.press(BUTTONS[s["press"]])
            what = "press " + s["press"]
        elif "release" in s:
            b.ble_twin.release(BUTTONS[s["release"]])
            what = "release " + s["release"]
        elif "click" in s:
            btn = BUTTONS[s["click"]]
            b.ble_twin.press(btn)
            self.releases.append((b.scheduler.ticks + self.CLICK_MS, btn))
            what = "click " + s["click"]
        elif "push" in s:
            result = b.app_push(s["push"])
            self.pushes.append({"at_s": round(b.t, 3), "set": s["push"], "result": result})
            what = "push %s" % s["push"]
        elif "fault" in s:
            b.inject(s["fault"], s.get("set"), s.get("call"), s.get("args", []))
            self.injected.append({"target": s["fault"], "set": s.get("set"),
                                  "call": s.get("call"), "at_s": round(b.t, 3),
                                  "state": F.STATE_NAMES[b.loop.fsm.state]})
            what = "fault %s" % s["fault"]
        self.log.append((round(b.t, 3), F.STATE_NAMES[b.loop.fsm.state], what))
