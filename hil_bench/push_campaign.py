"""Parameter-push campaign (issue 11, docs/fsm.md "When a new parameter set takes effect").

    python -m hil_bench.push_campaign [--plant dynamic|ideal] [--jobs N | --dask ADDR|local]
                                      [--seed N] [--out DIR] [--only NAME]

The default walking scenario, played once per case.  Each case pushes one parameter set over
the app channel at one moment: in each of the twelve states (first occurrence), and in the
stepping states (first step, single stance, double stance) at 10 %, 50 % and 90 % of the state's
duration.  Three kinds of push:

  valid     a set every rule accepts and that changes everything a set can change: the walking
            nodes (max hip flexion), timing (step time), gains, and two set points (standing
            and seated angle).  The standing angle makes the set wait in standing; the seated
            angle makes a commit in a chair state blend.
  invalid   the same set with max_hip_flexion_deg out of range: the device must NAK it and
            change nothing.
  unsigned  the valid set sent without the authentication trailer: NAK, nothing changes.

Falls and loaded-knee unlocks are judged on the dynamic plant only (the ideal plant has no leg
loads and cannot fall).  Per case, measured on the bench (not taken from the firmware's own bookkeeping where the plant
can say it): fall (plant), FAULT entered (FSM state), loaded-knee unlocks (plant-side metric),
the tick and state at which the set started to run (the SD log's per-record param_seq), and
whether that moment is one the rule allows, judged from the two parameter sets themselves: a
chair state always; standing only if the standing angle is unchanged; static split stance only
if the split-stance set points (gait nodes 2 and 5) are unchanged; never an active state or
FAULT.  Writes DIR/push_campaign.json and DIR/push_campaign.md; exit 0 when every case passes,
1 otherwise, 2 on bad usage.
"""
import argparse
import json
import os
import sys
import tempfile
import time

DEFAULT_SCENARIO = os.path.join(os.path.dirname(__file__), "scenarios", "default.toml")
STEPPING = ("first_step", "single_stance", "double_stance")
PHASES = (0.1, 0.5, 0.9)
STATIC_AFTER_MS = 300       # a push this long after a static or short state was entered

VALID_SET = {"max_hip_flexion_deg": 32, "step_time_s": 1.25, "standing_angle_deg": 2,
             "seated_angle_deg": 92, "kp_standing_swing_nm_per_deg": 2.2,
             "kp_single_stance_swing_nm_per_deg": 11}
INVALID_SET = dict(VALID_SET, max_hip_flexion_deg=45)
CHAIR = ("seated", "bent_forward")


def build_cases(only=None):
    from firmware.control import fsm as F

    cases = []
    for s in F.STATE_NAMES[:12]:
        phases = PHASES if s in STEPPING else (None,)
        for ph in phases:
            tag = s if ph is None else "%s@%d%%" % (s, int(ph * 100))
            cases.append({"id": "valid:" + tag, "kind": "valid", "state": s, "phase": ph})
    for s in ("standing", "single_stance"):
        ph = 0.5 if s in STEPPING else None
        tag = s if ph is None else "%s@50%%" % s
        cases.append({"id": "invalid:" + tag, "kind": "invalid", "state": s, "phase": ph})
        cases.append({"id": "unsigned:" + tag, "kind": "unsigned", "state": s, "phase": ph})
    if only:
        cases = [c for c in cases if only in c["id"]]
    return cases


def allowed_states(old, new):
    """States in which a set `new` may start to run when `old` runs (the rule of docs/fsm.md),
    derived from the two parameter sets: set points of Table 4.3 and the split-stance nodes."""
    from firmware import params as P
    from firmware.control import gait

    ok = set(CHAIR)
    if old[P.P_STANDING_ANGLE_DEG] == new[P.P_STANDING_ANGLE_DEG]:
        ok.add("standing")
    a_old = gait.node_angles(old)
    a_new = gait.node_angles(new)
    if round(a_old[1] * 1000) == round(a_new[1] * 1000) and \
            round(a_old[4] * 1000) == round(a_new[4] * 1000):
        ok.add("static_split_stance")
    return ok


class _Pusher:
    """Tick listener: fires the case's push once, then watches what the device runs."""

    def __init__(self, case):
        self.case = case
        self.fired_at = None
        self.fired_state = None
        self.commit = None          # (t_s, state name) when running_seq changed after the push
        self.fault_at = None
        self.seq0 = None
        self.rec = None             # the bench client's record of the push (hil_bench/app_client)

    def __call__(self, b):
        from firmware.control import fsm as F

        loop = b.loop
        fsm = loop.fsm
        name = F.STATE_NAMES[fsm.state]
        if fsm.state == F.FAULT and self.fault_at is None:
            self.fault_at = round(b.t, 3)
        if self.fired_at is None:
            c = self.case
            if name != c["state"]:
                return
            if c["phase"] is None:
                due = fsm.t_ms >= min(STATIC_AFTER_MS, max(0, fsm.plan.duration_ms[fsm.state] // 2)
                                      if F.is_active(fsm.state) else STATIC_AFTER_MS)
            else:
                due = fsm.t_ms >= int(c["phase"] * fsm.plan.duration_ms[fsm.state])
            if due:
                self.seq0 = loop.running_seq
                self._send(b)
                self.fired_at = round(b.t, 3)
                self.fired_state = name
            return
        if self.commit is None and loop.running_seq != self.seq0:
            self.commit = (round(b.t, 3), name)

    def _send(self, b):
        # through the bench's tablet, host_tools' own Link (docs/bench.md s.9): the device
        # applies the set at the last chunk, about six round trips after the push fires
        kind = self.case["kind"]
        settings = INVALID_SET if kind == "invalid" else VALID_SET
        self.rec = b.app_push(settings, sign=kind != "unsigned")


def run_case(case, opts):
    """One case -> JSON-able dict.  Top level: process pools import it."""
    from firmware import params as P
    from hil_bench import run as R
    from hil_bench import scenario as S

    sc = S.load(opts["scenario"])
    pusher = _Pusher(case)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as out:
        rep = R.run(sc, plant=opts["plant"], seed=opts["seed"], out=out, can_log=False,
                    quiet=True, listeners=(pusher,), plots=False)
    base = P.defaults()
    for name, v in sc.params.items():
        base[P.by_name(name)] = P.from_value(P.by_name(name), v)
    new = list(base)
    for k, v in VALID_SET.items():
        new[P.by_name(k)] = P.from_value(P.by_name(k), v)
    allowed = allowed_states(base, new)
    g = rep["gait"]
    res = {
        "id": case["id"], "kind": case["kind"], "state": case["state"], "phase": case["phase"],
        "pushed_at_s": pusher.fired_at, "pushed_in": pusher.fired_state,
        "commit_at_s": pusher.commit[0] if pusher.commit else None,
        "commit_in": pusher.commit[1] if pusher.commit else None,
        "fault_at_s": pusher.fault_at,
        "answer": pusher.rec["answer"] if pusher.rec else None,
        "answered_at_s": pusher.rec["answered_at_s"] if pusher.rec else None,
        "fall": bool(g["falls"]), "fall_detail": g["fall"],
        "loaded_knee_unlocks": g["loaded_knee_unlocks"],
        "steps": g["steps"], "states_visited": len(rep["fsm"]["visited"]),
        "final_state": rep["fsm"]["final_state"],
        "hip_rms_error_deg": g["hip_rms_error_deg"],
        "wall_s": round(time.time() - t0, 1),
    }
    problems = []
    if pusher.fired_at is None:
        problems.append("push never fired (state %s not reached)" % case["state"])
    if res["fall"]:
        problems.append("fall: %s" % (g["fall"],))
    if pusher.fault_at is not None:
        problems.append("FAULT at %.3f s" % pusher.fault_at)
    if res["loaded_knee_unlocks"] and opts["plant"] == "dynamic":
        # (the ideal plant has no leg loads: its knee metric counts every unlock)
        problems.append("%d loaded-knee unlock(s)" % res["loaded_knee_unlocks"])
    want = "ACK" if case["kind"] == "valid" else "NAK"
    if pusher.rec is not None and pusher.rec["answer"] != want:
        problems.append("the client saw %s, not %s" % (pusher.rec["answer"], want))
    if case["kind"] == "valid":
        # the device holds the set from its ACK of the last chunk on (the client's answer time)
        t_applied = res["answered_at_s"] if res["answered_at_s"] is not None else pusher.fired_at
        if pusher.commit is None:
            problems.append("the accepted set never ran")
        elif pusher.commit[1] not in allowed:
            problems.append("the set started in %s, not a commit point (%s)"
                            % (pusher.commit[1], ", ".join(sorted(allowed))))
        elif case["state"] in allowed and pusher.commit[0] - t_applied > 0.05:
            problems.append("pushed in commit point %s but ran only %.3f s after its ACK"
                            % (case["state"], pusher.commit[0] - t_applied))
    elif pusher.commit is not None:
        problems.append("a refused (%s) push changed the running set" % case["kind"])
    res["allowed_commit_states"] = sorted(allowed)
    res["problems"] = problems
    res["ok"] = not problems
    return res


def markdown(results, meta):
    lines = ["# Parameter-push campaign", "",
             "%(n)d cases, %(plant)s plant, seed %(seed)d, %(wall_s).0f s wall on %(jobs)d "
             "processes (`python -m hil_bench.push_campaign`)." % meta, "",
             "| case | pushed (s, state) | set runs from (s, state) | fault | fall | loaded-knee "
             "unlocks | steps | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append("| %s | %s %s | %s | %s | %s | %d | %d | %s |" % (
            r["id"], r["pushed_at_s"], r["pushed_in"],
            "%s %s" % (r["commit_at_s"], r["commit_in"]) if r["commit_at_s"] is not None else "never",
            r["fault_at_s"] if r["fault_at_s"] is not None else "no",
            "**yes**" if r["fall"] else "no", r["loaded_knee_unlocks"], r["steps"],
            "ok" if r["ok"] else "**" + "; ".join(r["problems"]) + "**"))
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m hil_bench.push_campaign",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="FILE")
    p.add_argument("--plant", choices=("dynamic", "ideal"), default="dynamic")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N")
    p.add_argument("--only", default=None, metavar="TEXT", help="cases whose id contains TEXT")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster (tcp://host:8786, or 'local')")
    p.add_argument("--out", default="out/push_campaign", metavar="DIR")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    if not os.path.exists(args.scenario):
        p.error("no scenario file %s" % args.scenario)
    cases = build_cases(args.only)
    if not cases:
        p.error("no case matches --only %r" % args.only)
    opts = {"scenario": args.scenario, "plant": args.plant, "seed": args.seed}
    t0 = time.time()
    print("push campaign: %d cases, %s plant, %d processes" % (len(cases), args.plant, args.jobs),
          file=sys.stderr)
    from hil_bench.executors import run_all

    def progress(r, i):
        print("  [%d/%d] %-28s %s" % (i, len(cases), r["id"],
                                      "ok" if r["ok"] else "; ".join(r["problems"])),
              file=sys.stderr)
    results = run_all(run_case, cases, opts, args.jobs, args.dask, progress)
    order = {c["id"]: i for i, c in enumerate(cases)}
    results.sort(key=lambda r: order[r["id"]])
    meta = {"n": len(cases), "plant": args.plant, "seed": args.seed, "jobs": args.jobs,
            "wall_s": time.time() - t0, "passed": sum(r["ok"] for r in results)}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "push_campaign.json"), "w") as f:
        json.dump({"meta": meta, "results": results}, f, indent=2)
    with open(os.path.join(args.out, "push_campaign.md"), "w") as f:
        f.write(markdown(results, meta))
    print("push campaign: %d/%d cases ok; %s" % (meta["passed"], len(cases),
                                                 os.path.join(args.out, "push_campaign.md")))
    return 0 if meta["passed"] == len(cases) else 1


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
