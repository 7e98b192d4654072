"""`python -m hil_bench run`: play a scenario on the bench and tell the user what happened.

Writes into --out (default out/): report.json, sd.img (the SD card image, decodable by
`python -m host_tools log decode`), can.asc, and PNG plots (report.py).
"""

import json
import os
import sys
import time

from firmware import params as P
from hil_bench import scenario as S
from host_tools import paramfile
from hil_bench.bench import Bench
from hil_bench.metrics import Metrics
from hil_bench.plant.pilot_intent import PilotBehaviour
# re-exported: the report's builder and summary are what callers of run() read next
from hil_bench.run_report import (board_deadline, build_report, check_expectations,  # noqa: F401
                                  expectation_warnings, summary_text)

def _progress(b, runner, metrics, every_s, wall0):
    def report(sched):
        if sched.ticks % int(every_s * 1000) == 0:
            wall = time.time() - wall0
            print("  t=%6.1f s  %-20s steps=%-3d falls=%d  x%.1f real time"
                  % (b.t, b.state_name, b.loop.fsm.steps, int(b.plant.fallen()[0]),
                     b.t / wall if wall > 0 else 0), file=sys.stderr, flush=True)
    return report


def run(scenario, plant=None, seed=None, realtime=False, out="out", ble=None, can_log=True,
        can_interface=None, duration=None, quiet=False, values=None, progress_s=5.0, wired=None,
        listeners=(), plots=True):
    """Run `scenario` (a Scenario); returns the report dict (also written to out/).
    listeners: callables f(bench) run after every tick (campaigns watch or act through them)."""
    plant = plant or scenario.plant
    seed = scenario.seed if seed is None else seed
    os.makedirs(out, exist_ok=True)
    vals = values if values is not None else P.defaults()
    for name, v in scenario.params.items():
        pid = P.by_name(name)
        if pid < 0:
            raise S.ScenarioError("%s: unknown parameter %r in [params]" % (scenario.source, name))
        vals[pid] = P.from_value(pid, v)
    problems = paramfile.check(vals, given=set(P.by_name(n) for n in scenario.params))
    if problems:
        # the same judgement and wording as `host_tools params check` (docs/parameters.md)
        raise S.ScenarioError("%s: [params] rejected:\n  %s" % (scenario.source,
                                                                 "\n  ".join(problems)))
    can_path = os.path.join(out, "can.asc") if can_log else None
    b = Bench(plant=plant, seed=seed, values=vals, realtime=realtime, can_log=can_path,
              can_interface=can_interface)
    runner = S.Runner(scenario, b)
    max_s = duration if duration is not None else scenario.max_s
    metrics = Metrics(b, int(max_s * 1000) + 10)
    bridge = None
    if ble:
        from hil_bench import links
        port = links.open_port(ble)
        bridge = links.AppBridge(b.ble_twin, port)
        b.tick_listeners.append(bridge.pump)
        print("bench: BLE app channel on %s" % port.describe(), file=sys.stderr, flush=True)
        key_path = _write_bench_key(b, out)
        print("bench: the bench device's app key is in %s (host tools: --key %s)"
              % (key_path, key_path), file=sys.stderr, flush=True)

    pilot = PilotBehaviour(b.plant, runner)
    for fn in listeners:
        b.tick_listeners.append(fn)

    if wired:
        print("bench: wired provisioning UART on %s" % b.expose_wired(wired), file=sys.stderr,
              flush=True)

    def after():
        runner.after_tick()
        pilot.after_tick()
        metrics.after_tick()

    b.scheduler.after_tick = after
    wall0 = time.time()
    end_after = scenario.end_after_s

    def stop():
        if b.plant.fallen()[0] and duration is None:
            return True
        if duration is not None:
            return False
        return runner.done_at is not None and b.t >= runner.done_at + end_after

    if not quiet:
        print("bench: scenario %r, %s plant, %s time, seed %d"
              % (scenario.name, plant, "real" if realtime else "virtual", seed), file=sys.stderr)
    try:
        b.run(int(max_s * 1000), stop=stop,
              progress=None if quiet else _progress(b, runner, metrics, progress_s, wall0),
              )
    except KeyboardInterrupt:
        print("bench: interrupted at t=%.1f s" % b.t, file=sys.stderr)
    finally:
        if bridge is not None:
            bridge.port.close()
    b.drain_log()
    b.close()
    image = b.sd_image()
    with open(os.path.join(out, "sd.img"), "wb") as f:
        f.write(image)
    report = build_report(scenario, b, runner, metrics, image, plant, seed, realtime)
    with open(os.path.join(out, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    try:
        from hil_bench import report as R
        if plots:
            R.plot_all(metrics.arrays(), out, b.loop.plans[b.loop.active_plan])
    except Exception as e:  # plots are a convenience: never lose the report over them
        print("bench: plots failed: %s" % e, file=sys.stderr)
    return report


def _write_bench_key(b, out):
    """The bench device is provisioned with the documented test key (docs/security.md); write
    it as a host key file (mode 0600, the format of `host_tools key generate`)."""
    path = os.path.join(out, "bench.key")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("# Phoenix bench device key (documented test key, docs/security.md)\n")
        f.write(b.app_key.hex() + "\n")
    os.chmod(path, 0o600)
    return path


