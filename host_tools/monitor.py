"""`phoenix monitor --port URL`: live status and telemetry lines until Ctrl-C or --duration.

Uses only the app channel's read-only requests (docs/protocol.md): GET_INFO (table check),
SET_TELEMETRY (the device then streams TELEMETRY frames: the log schema version byte followed by
one SD log record, firmware/drivers/sdlog.py RECORD_FIELDS) and GET_STATUS every --status-every
seconds.  Nothing here can move the exoskeleton: the app channel carries no motion command
(seed Section 4.2).  On exit the stream is switched off again.  SET_TELEMETRY is a signed request
(docs/security.md): without the device's key (--key, or the default key file) the monitor says
so and shows the status lines only.
"""
import struct
import sys
import time

from firmware import protocol as P
from firmware.control import fsm
from firmware.drivers import sdlog

from host_tools.errors import UsageError, progress

_LOCK_NAMES = ("unlocked", "locking", "locked", "unlocking", "LOCK_FAULT")  # stepper.UNLOCKED..
# refusals of SET_TELEMETRY that a key would cure (no or wrong tag, device without a key)
_NEEDS_KEY = (P.R_AUTH, P.R_NO_KEY)


def _state_name(s):
    return fsm.STATE_NAMES[s] if 0 <= s < len(fsm.STATE_NAMES) else "state%d" % s


def _lock_name(k):
    return _LOCK_NAMES[k] if 0 <= k < len(_LOCK_NAMES) else "?%d" % k


def decode_telemetry(body):
    """TELEMETRY body -> {field: value} (sdlog.RECORD_FIELDS names), or None if the schema
    version or length does not match this host's."""
    if len(body) != 1 + sdlog.RECORD_SIZE or body[0] != sdlog.SCHEMA_VERSION:
        return None
    vals = struct.unpack_from(sdlog.RECORD_FORMAT, body, 1)
    return dict(zip(sdlog.RECORD_NAMES, vals))


def telemetry_line(r):
    def deg(x):
        return "%7.2f" % (x / 1000.0)
    return ("tick %9d  %-20s t=%6d ms  swing %s  hip L %s/%s  R %s/%s deg (meas/ref)  "
            "torque L %6.1f R %6.1f N*m  knee L %s R %s  pitch %s  tick %4d us  faults 0x%x"
            % (r["tick"], _state_name(r["state"]), r["time_ms"], "LR"[r["swing"] & 1],
               deg(r["hip_l_mdeg"]), deg(r["hip_ref_l_mdeg"]), deg(r["hip_r_mdeg"]),
               deg(r["hip_ref_r_mdeg"]), r["torque_cmd_l_mnm"] / 1000.0,
               r["torque_cmd_r_mnm"] / 1000.0, _lock_name(r["knee_lock_l"]),
               _lock_name(r["knee_lock_r"]), deg(r["pitch_mdeg"]), r["tick_us"], r["faults"]))


def status_line(s):
    staged = s["running_seq"] != s["param_seq"]
    return ("status: %s swing %s knees %s/%s faults 0x%x param_seq %d%s battery %s pilot %s "
            "(age %d ms, held %d) log lost %d flags 0x%x uptime %d s"
            % (_state_name(s["state"]), "LR"[s["swing"] & 1], _lock_name(s["knee_l"]),
               _lock_name(s["knee_r"]), s["faults"], s["param_seq"],
               " (staged; running %d)" % s["running_seq"] if staged else " (running)",
               "?" if s["battery_pct"] == P.BATTERY_UNKNOWN else "%d %%" % s["battery_pct"],
               "ok" if s["pilot_ok"] else "LOST", s["pilot_age_ms"], s["held"], s["log_lost"],
               s["log_flags"], s["uptime_s"]))


def run_monitor(link, duration=None, period_ms=P.TELEMETRY_DEFAULT_PERIOD_MS,
                status_every=1.0, out=None, clock=time.monotonic):
    """Print lines until duration (s) elapses (None = until Ctrl-C).  Returns (telemetry lines,
    status lines) printed."""
    from host_tools import link as L
    out = sys.stdout if out is None else out
    L.get_info(link)
    granted = 0
    if period_ms:
        try:
            granted = L.set_telemetry(link, period_ms)
        except L.DeviceRefused as e:
            # SET_TELEMETRY is authenticated (docs/security.md); STATUS is open, so a host
            # without the device's key still gets the status lines
            if not any(pid == P.PID_FRAME and r in _NEEDS_KEY for pid, r in e.errors):
                raise
            progress("telemetry refused (%s): status lines only; give --key FILE for the "
                     "telemetry stream" % L.reason_text(*e.errors[0]))
            if not status_every:
                raise
    progress("monitoring %s (telemetry every %s ms, status every %g s)%s"
             % (link.url, granted or "-", status_every,
                "" if duration else "; Ctrl-C to stop"))
    t0 = clock()
    next_status = t0
    n_tel = n_stat = 0
    try:
        while duration is None or clock() - t0 < duration:
            now = clock()
            if status_every and now >= next_status:
                print(status_line(L.get_status(link)), file=out, flush=True)
                n_stat += 1
                next_status = now + status_every
            for f in link.telemetry:
                r = decode_telemetry(f.body)
                print(telemetry_line(r) if r else "telemetry: %d bytes (schema %d, not this "
                      "host's %d)" % (len(f.body), f.body[0] if f.body else -1,
                                      sdlog.SCHEMA_VERSION), file=out, flush=True)
                n_tel += 1
            link.telemetry.clear()
            horizon = next_status if status_every else now + 0.2
            if duration is not None:
                horizon = min(horizon, t0 + duration)
            f = link.read_frame(max(now, min(horizon, now + 0.2)))
            if f is not None and f.type == P.T_TELEMETRY:
                link.telemetry.append(f)
    finally:
        if granted:
            try:
                L.set_telemetry(link, 0)
            except UsageError:
                pass
    return n_tel, n_stat


def cmd_monitor(args):
    from host_tools.link import open_from_args
    if args.duration is not None and args.duration <= 0:
        raise UsageError("--duration must be positive")
    with open_from_args(args) as link:     # SET_TELEMETRY is signed (--key / default key)
        n_tel, n_stat = run_monitor(link, args.duration, args.period, args.status_every)
    progress("%d telemetry and %d status lines" % (n_tel, n_stat))
    return 0


def register(sub):
    from host_tools.link import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S
    p = sub.add_parser("monitor", help="live status and telemetry from the device",
                       description="Print the device's status and telemetry lines until Ctrl-C "
                                   "or --duration. Read-only: nothing sent can move the device.")
    p.add_argument("--port", required=True, metavar="URL",
                   help="serial port or pyserial URL (/dev/ttyUSB0, socket://HOST:PORT, ...)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--period", type=int, default=P.TELEMETRY_DEFAULT_PERIOD_MS, metavar="MS",
                   help="telemetry period in ms, 0 = status only (default %(default)s; the "
                        "device's minimum is " + str(P.TELEMETRY_MIN_PERIOD_MS) + ")")
    p.add_argument("--status-every", type=float, default=1.0, metavar="S",
                   help="seconds between status lines, 0 = none (default %(default)s)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help="seconds to wait for each answer (default %(default)s)")
    p.add_argument("--retries", type=int, default=DEFAULT_RETRIES, metavar="N",
                   help="resends of an unanswered request (default %(default)s)")
    p.add_argument("--key", metavar="FILE",
                   help="device key: starting the telemetry stream is a signed request (default "
                        "~/.config/phoenix/device.key or $PHOENIX_KEY, if present; without a "
                        "key only the status lines are shown)")
    p.set_defaults(func=cmd_monitor)
