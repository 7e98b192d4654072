"""`phoenix params defaults|validate|push|pull|diff`: gait parameter files and the device.

Missing keys (a file may hold a subset of the parameters):
- validate: take the table defaults (firmware.params.defaults()), so a file is judged as the set
  it would be on a freshly provisioned device;
- push: take the DEVICE's current values (pulled first), so only the keys in the file change;
  the complete merged set is then validated and sent as one atomic SET_PARAMS transfer;
- diff: only keys present on a side are compared (a key in one file only is listed as such).
"""
import sys
import time

from firmware import params as PR
from firmware import protocol as P

from host_tools import paramfile
from host_tools.errors import EXIT_DIFFERENT, UsageError, progress


def _report(path, problems):
    for p in problems:
        print("%s: %s" % (path, p), file=sys.stderr)


def _refuse(path, problems, what):
    _report(path, problems)
    n = len(problems)
    first = problems[0]
    more = "" if n == 1 else " (+%d more above)" % (n - 1)
    raise UsageError("%s: %s%s; %s" % (path, first, more, what))


# --- defaults / validate --------------------------------------------------------------------------

def cmd_defaults(args):
    text = paramfile.dumps(PR.defaults(), header=(
        "Phoenix gait parameters: the firmware defaults (firmware/params.py TABLE, table id "
        "0x%08x)." % PR.TABLE_ID,
        "Values are in the unit the key names. Any subset of keys may be kept: see "
        "docs/host_tools.md."))
    if args.out:
        paramfile.write(args.out, text)
        progress("wrote %d parameters to %s" % (PR.N_PARAMS, args.out))
    else:
        sys.stdout.write(text)
    return 0


def cmd_validate(args):
    values, given, problems = paramfile.check_file(args.file)
    if problems:
        _refuse(args.file, problems, "%d problem(s)" % len(problems))
    print("%s: ok (%d keys set; the other %d take the table defaults)"
          % (args.file, len(given), PR.N_PARAMS - len(given)))
    return 0


# --- device commands ------------------------------------------------------------------------------

def _open(args):
    from host_tools.link import open_from_args  # pyserial only when a device is involved
    return open_from_args(args)                 # SET_PARAMS is signed (--key / default key)


def _pull(link):
    from host_tools import link as L
    L.get_info(link)
    return L.get_params(link)


def _changes(old, new):
    return [pid for pid in range(PR.N_PARAMS) if old[pid] != new[pid]]


def _range_problems_of_file(path, given):
    # Ranges of the keys in the file do not depend on the base: judge them before the port is
    # even opened.  Cross-parameter rules need the device's values and are judged after the pull.
    values = paramfile.complete(given, PR.defaults())
    errs = PR.validate(values)
    own = [(pid, r) for pid, r in errs if pid in given and r in (PR.R_BELOW_MIN, PR.R_ABOVE_MAX)]
    if not own:
        return []
    probs = paramfile.check(values, given)
    names = ["%s = " % paramfile.name_of(pid) for pid, _r in own]
    return [p for p in probs if any(p.startswith(n) for n in names)]


def cmd_push(args):
    from host_tools import link as L

    given, problems = paramfile.load(args.file)
    problems = problems + _range_problems_of_file(args.file, given)
    if problems:
        _refuse(args.file, problems, "nothing sent")
    if not given:
        raise UsageError("%s: no parameters in the file; nothing sent" % args.file)

    with _open(args) as link:
        progress("reading the device's current set from %s ..." % args.port)
        seq0, base = _pull(link)
        values = paramfile.complete(given, base)
        problems = paramfile.check(values, given, base_label="device value")
        if problems:
            _refuse(args.file, problems, "nothing sent")
        changed = _changes(base, values)
        if not changed:
            print("device already holds every value of %s (param_seq %d); nothing sent"
                  % (args.file, seq0))
            return 0
        progress("sending %d parameters (%d changed) as one atomic set ..."
                 % (PR.N_PARAMS, len(changed)))
        try:
            ack = L.set_params(link, values, on_chunk=lambda i, n: progress(
                "  chunk %d/%d acknowledged" % (i, n)))
        except L.DeviceRefused as e:
            raise UsageError("device refused the set, nothing applied: %s%s"
                             % ("; ".join([L.reason_text(p, r) for p, r in e.errors]),
                                "; " + e.detail if e.detail else ""))
        except L.LinkError as e:
            raise UsageError("%s; %s" % (e, _state_after_failure(link, base, values)))
        persisted = _confirm(link, ack, values, seq0)
        running = _running(link, ack["param_seq"], P.table_crc(values), args.wait_active)

    for pid in changed:
        print("%s: %s -> %s %s" % (paramfile.name_of(pid), paramfile.value_text(pid, base[pid]),
                                   paramfile.value_text(pid, values[pid]),
                                   paramfile.unit_of(pid)))
    print("pushed %s to %s: %d value(s) changed, device confirmed (read-back identical, table "
          "CRC 0x%08x, param_seq %d -> %d; %s)" % (args.file, args.port, len(changed),
                                                   ack["table_crc"], seq0, ack["param_seq"],
                                                   persisted))
    print(running)
    if running.startswith("not running"):
        return 1
    return 0


def commit_point_text(mask):
    """'seated, bent forward or standing' from STATUS commit_states (bit s = static state s)."""
    from firmware.control import fsm as F
    names = [F.STATE_NAMES[s].replace("_", " ") for s in range(F.N_STATES) if (mask >> s) & 1]
    if not names:
        return "(no commit point reported)"
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def _running(link, param_seq, crc, wait_s):
    """Whether the accepted set runs: 'running (...)', 'staged: takes effect ...' or, when
    --wait-active ran out, 'not running ...'.  A set runs when STATUS running_seq reaches its
    param_seq; a newer set accepted meanwhile (someone else pushed) is reported as such."""
    from host_tools import link as L
    from firmware.control import fsm as F
    deadline = None if wait_s is None else time.monotonic() + wait_s
    said = False
    while True:
        st = L.get_status(link)
        if st["running_seq"] == param_seq & 0xFFFF:
            if st["running_crc"] != crc:
                raise UsageError("device runs param_seq %d but its table CRC 0x%08x differs "
                                 "from the set sent (0x%08x): pull and check"
                                 % (param_seq, st["running_crc"], crc))
            return "running (running_seq %d, table CRC 0x%08x)" % (param_seq, crc)
        if st["param_seq"] != param_seq & 0xFFFF:
            return ("not running: the device accepted a newer set meanwhile (param_seq %d)"
                    % st["param_seq"])
        state = F.STATE_NAMES[st["state"]] if st["state"] < F.N_STATES else str(st["state"])
        staged = ("staged, takes effect at the next %s (device now in %s; running_seq %d)"
                  % (commit_point_text(st["commit_states"]), state.replace("_", " "),
                     st["running_seq"]))
        if deadline is None:
            return staged
        if time.monotonic() > deadline:
            return "not running after %g s: %s" % (wait_s, staged)
        if not said:
            progress(staged + "; waiting (--wait-active)")
            said = True
        time.sleep(0.1)


def _state_after_failure(link, base, values):
    """What the device holds after a failed transfer, for the error message.  The device applies
    a set only on its last chunk, so it is either the previous set or the complete new one."""
    from host_tools import link as L
    try:
        _seq, now = L.get_params(link)
    except UsageError:
        return ("the device applies a set only when the last chunk arrives and validates, so it "
                "holds either its previous set or the complete new one: pull to check")
    if list(now) == list(values):
        return "the device nevertheless holds the complete new set (check with params pull)"
    if list(now) == list(base):
        return "the device still holds its previous set (nothing applied)"
    return "the device holds a set that is neither (changed by someone else?): pull to check"


def _confirm(link, ack, values, seq0):
    """The device now holds exactly `values`: whole-table CRC in the ACK, the echo of the last
    chunk, a read-back, and a new param_seq."""
    from host_tools import link as L
    want_crc = P.table_crc(values)
    if ack["table_crc"] != want_crc:
        raise UsageError("device applied a set whose CRC 0x%08x differs from the one sent "
                         "(0x%08x): pull and check" % (ack["table_crc"], want_crc))
    for pid, v in ack.get("echo", []):
        if pid >= PR.N_PARAMS or values[pid] != v:
            raise UsageError("device echoed %s = %d, sent %d: pull and check"
                             % (paramfile.name_of(pid) if pid < PR.N_PARAMS else pid, v,
                                values[pid] if pid < PR.N_PARAMS else 0))
    seq, now = L.get_params(link)
    bad = _changes(now, values)
    if bad:
        raise UsageError("device read-back differs from the set sent: %s"
                         % ", ".join(["%s = %s" % (paramfile.name_of(p),
                                                   paramfile.value_text(p, now[p])) for p in bad]))
    if ack["param_seq"] == seq0 & 0xFFFF:
        raise UsageError("device acknowledged the set but its param_seq did not advance (%d)"
                         % seq0)
    return _persistence(link, ack["param_seq"])


# STATUS fields by which a device could report the generation it has persisted.  Protocol v1
# (docs/protocol.md s4.6) leaves persisting to the handler and reports no such field; when a
# later version adds one under one of these names, push waits for it to reach the new param_seq.
PERSIST_FIELDS = ("param_saved_seq", "persisted_seq", "param_persisted_seq")


def _persistence(link, param_seq, wait_s=3.0):
    """'persisted (...)' or 'not reported by the device' - never a guess."""
    from host_tools import link as L
    names = [f[0] for f in P.STATUS_FIELDS]
    field = next((n for n in PERSIST_FIELDS if n in names), None)
    if field is None:
        return "persistence not reported by protocol v%d" % P.VERSION
    deadline = time.monotonic() + wait_s
    while True:
        saved = L.get_status(link)[field]
        if saved == param_seq & 0xFFFF:
            return "persisted (%s %d)" % (field, saved)
        if time.monotonic() > deadline:
            raise UsageError("device applied the set (param_seq %d) but has not persisted it "
                             "(%s %d): it would come back after a restart with the previous "
                             "set" % (param_seq, field, saved))
        time.sleep(0.1)


def cmd_pull(args):
    with _open(args) as link:
        progress("reading parameters from %s ..." % args.port)
        seq, values = _pull(link)
    problems = paramfile.check(values)
    if problems:  # the device's own set should always pass its own table: say so if not
        from host_tools.errors import warn
        for p in problems:
            warn("device value " + p)
    text = paramfile.dumps(values, header=(
        "Phoenix gait parameters pulled from %s on %s (param_seq %d, table id 0x%08x)."
        % (args.port, time.strftime("%Y-%m-%d %H:%M:%S"), seq, PR.TABLE_ID),))
    if args.out:
        paramfile.write(args.out, text)
        progress("wrote %d parameters to %s" % (PR.N_PARAMS, args.out))
    else:
        sys.stdout.write(text)
    return 0


def _load_ok(path):
    given, problems = paramfile.load(path)
    if problems:
        _refuse(path, problems, "cannot compare")
    return given


def cmd_diff(args):
    a = _load_ok(args.a)
    if args.b is not None and args.port is not None:
        raise UsageError("params diff: give either a second file or --port, not both")
    if args.b is None and args.port is None:
        raise UsageError("params diff: give a second file or --port URL")
    if args.b is not None:
        b = _load_ok(args.b)
        label_b = args.b
        pids = sorted(set(a) | set(b))
    else:
        with _open(args) as link:
            _seq, dev = _pull(link)
        b = dict(enumerate(dev))
        label_b = "device"
        pids = sorted(a)
    n = 0
    for pid in pids:
        name, unit = paramfile.name_of(pid), paramfile.unit_of(pid)
        if pid not in b:
            print("%s: %s %s only in %s" % (name, paramfile.value_text(pid, a[pid]), unit, args.a))
        elif pid not in a:
            print("%s: %s %s only in %s" % (name, paramfile.value_text(pid, b[pid]), unit,
                                            label_b))
        elif a[pid] != b[pid]:
            print("%s: %s (%s) != %s (%s) %s" % (name, paramfile.value_text(pid, a[pid]), args.a,
                                                  paramfile.value_text(pid, b[pid]), label_b, unit))
        else:
            continue
        n += 1
    if n == 0:
        print("no differences (%d keys compared)" % len(pids))
        return 0
    print("%d difference(s)" % n)
    return EXIT_DIFFERENT


# --- argparse ---------------------------------------------------------------------------------

def _link_args(p, required=True):
    from host_tools.link import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S
    p.add_argument("--port", required=required, metavar="URL",
                   help="serial port or pyserial URL: /dev/ttyUSB0, socket://HOST:PORT, a pty "
                        "path, loop://")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help="seconds to wait for each answer (default %(default)s)")
    p.add_argument("--retries", type=int, default=DEFAULT_RETRIES, metavar="N",
                   help="resends of an unanswered request (default %(default)s)")
    p.add_argument("--key", metavar="FILE",
                   help="device key for signed writes (default ~/.config/phoenix/device.key or "
                        "$PHOENIX_KEY, if present; must be mode 0600)")


def register(sub):
    p = sub.add_parser("params", help="gait parameter files: defaults, validate, push, pull, diff",
                       description="Gait parameter files (TOML, keys and units as in "
                                   "docs/parameters.md) and the device's parameter set.")
    ps = p.add_subparsers(dest="params_command", required=True, metavar="ACTION")

    d = ps.add_parser("defaults", help="write the default set as TOML",
                      description="Write every parameter with its default, one comment line "
                                  "each (unit, allowed range, meaning).")
    d.add_argument("--out", metavar="FILE", help="file to write (default: stdout)")
    d.set_defaults(func=cmd_defaults)

    v = ps.add_parser("validate", help="check a file against the firmware's table",
                      description="Check FILE against firmware/params.py: unknown keys, wrong "
                                  "units or types, ranges and cross-parameter rules; every "
                                  "problem is listed. Missing keys take the table defaults. "
                                  "Exit 2 on any problem.")
    v.add_argument("file", metavar="FILE")
    v.set_defaults(func=cmd_validate)

    pu = ps.add_parser("push", help="validate a file and send it to the device",
                       description="Validate FILE, merge it over the device's current set "
                                   "(missing keys keep the device's values), send the complete "
                                   "set as one atomic transfer and confirm the device holds "
                                   "exactly it. Nothing is sent if any check fails.")
    pu.add_argument("file", metavar="FILE")
    pu.add_argument("--wait-active", nargs="?", type=float, const=600.0, default=None,
                    metavar="S", help="after the device accepted the set, wait until it runs "
                    "(it takes effect at the FSM's next commit point, docs/fsm.md); give up "
                    "with exit 1 after S seconds (default 600)")
    _link_args(pu)
    pu.set_defaults(func=cmd_push)

    pl = ps.add_parser("pull", help="write the device's current set as TOML",
                       description="Read the device's active parameter set and write it as TOML.")
    _link_args(pl)
    pl.add_argument("--out", metavar="FILE", help="file to write (default: stdout)")
    pl.set_defaults(func=cmd_pull)

    df = ps.add_parser("diff", help="compare a file with another file or the device",
                       description="Compare the keys of file A with file B, or with the device "
                                   "(--port). Exit 0 if equal, 1 if different, 2 on errors.")
    df.add_argument("a", metavar="A")
    df.add_argument("b", metavar="B", nargs="?")
    _link_args(df, required=False)
    df.set_defaults(func=cmd_diff)
