"""`python -m hil_bench run [--scenario FILE] [--realtime] [--plant ideal|dynamic] [--seed N]
[--out DIR] [--ble pty|tcp:PORT] [--can-log/--no-can-log] [--can-interface NAME] [--duration S]`"""

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_SCENARIO = os.path.join(HERE, "scenarios", "default.toml")


def build_parser():
    p = argparse.ArgumentParser(prog="python -m hil_bench",
                                description="Phoenix hardware-in-the-loop bench: the unchanged "
                                "firmware against wire-level twins and a simulated pilot + "
                                "exoskeleton at 1 kHz.")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a scenario and write report.json, sd.img, can.asc, plots")
    r.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="FILE",
                   help="scenario TOML (default: hil_bench/scenarios/default.toml)")
    r.add_argument("--plant", choices=("dynamic", "ideal"), default=None,
                   help="plant model (default: the scenario's, normally dynamic)")
    r.add_argument("--realtime", action="store_true", help="1 kHz against the wall clock")
    r.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    r.add_argument("--out", default="out", metavar="DIR", help="output directory (default out/)")
    r.add_argument("--ble", default=None, metavar="pty|tcp:PORT",
                   help="expose the BLE module's app side as a pty or TCP port")
    r.add_argument("--wired", default=None, metavar="pty|tcp:PORT",
                   help="expose the wired provisioning UART (host_tools key provision)")
    r.add_argument("--no-can-log", dest="can_log", action="store_false",
                   help="do not record the CAN traffic to DIR/can.asc")
    r.add_argument("--can-interface", default=None, metavar="NAME",
                   help="also bridge the CAN bus to a python-can interface (e.g. virtual, socketcan)")
    r.add_argument("--duration", type=float, default=None, metavar="S",
                   help="run exactly S simulated seconds (keeps running after the scenario; "
                   "useful with --realtime --ble)")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.add_argument("--json", action="store_true", help="print report.json instead of the summary")
    sub.add_parser("scenarios", help="list the scenario files shipped with the bench")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    from hil_bench import scenario as S

    if args.cmd == "scenarios":
        for name in sorted(os.listdir(os.path.join(HERE, "scenarios"))):
            if name.endswith(".toml"):
                sc = S.load(os.path.join(HERE, "scenarios", name))
                print("%-24s %s" % (name, sc.name))
        return 0
    from hil_bench import run as R

    try:
        sc = S.load(args.scenario)
        rep = R.run(sc, plant=args.plant, seed=args.seed, realtime=args.realtime, out=args.out,
                    ble=args.ble, can_log=args.can_log, can_interface=args.can_interface,
                    duration=args.duration, quiet=args.quiet, wired=args.wired)
    except (S.ScenarioError, ValueError) as e:
        print("hil_bench: error: %s" % e, file=sys.stderr)
        return 2
    except OSError as e:
        print("hil_bench: error: %s" % (e.strerror or e), file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(R.summary_text(rep))
        print("outputs      %s/ (report.json, sd.img, can.asc, hip_tracking.png, knees.png, "
              "torso_pitch.png, step_overlay.png)" % args.out)
    return 1 if rep["expectations"]["failed"] else 0


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
