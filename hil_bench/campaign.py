"""Fault campaigns: scenario x fault x timing, in parallel, with a readable verdict.

    python -m hil_bench.campaign [--scenario FILE] [--plant ideal|dynamic] [--jobs N]
                                 [--dask SCHEDULER_ADDRESS | --dask local] [--out DIR]
                                 [--only SUBSTRING] [--timings all|default|STATE,...]
                                 [--window S] [--seed N] [--list]

Each case plays the scenario (default: the default walking scenario, on the fast `ideal` plant)
on a fresh Bench, injects one fault when the FSM has been in the case's state for a while
(`standing` 600 ms, `single_stance` 150 ms into the 3rd step = mid-swing with the swing knee
unlocked, `double_stance` 30 ms = front knee just unlocked, `standing_up` 800 ms), runs
--window seconds more (default 3 s) and measures, from the plant and the SD card, what the
firmware did:

  detected      the first supervisor trip / warning bit that appeared after the injection, and
                its latency in ms (docs/safety.md "Log word")
  reaction      the FSM states after the injection, knee commands in FAULT, torque-off legs
  fall          the plant's fall detector; "caused" only if the fault-free run did not fall by
                the same time
  loaded knee   clutch releases while the knee carried > 25 % body weight after the injection,
                beyond those of the fault-free run in the same time window (hil_bench/metrics.py)
  log           records on the card + records counted lost + records still in RAM = ticks
                ("unaccounted" must be 0)
  params        boot cases: the slot / defaults the firmware loaded, and whether a damaged set
                was accepted (must never be)

Outputs: DIR/campaign.json (every case, the fault-free reference, the checks) and DIR/campaign.md
(the summary table).  Exit status: 0 all checks met, 1 a check failed, 2 bad usage.

Parallelism: local processes (concurrent.futures.ProcessPoolExecutor, --jobs N, default the CPU
count), or a Dask cluster (`--dask tcp://host:8786`, or `--dask local` for a LocalCluster with
--jobs workers).  Cases are independent and deterministic for a given seed.
"""

import argparse
import json
import os
import sys
import time

DEFAULT_SCENARIO = os.path.join(os.path.dirname(os.path.abspath(__file__)), "scenarios",
                                "default.toml")

# When a fault is injected: state, ms in that state, minimum FSM step count.
TIMINGS = {
    "standing": ("standing", 600, 0),
    "standing_up": ("standing_up", 800, 0),
    "single_stance": ("single_stance", 150, 3),
    "double_stance": ("double_stance", 30, 3),
    "static_split_stance": ("static_split_stance", 300, 1),
    "first_step": ("first_step", 300, 0),          # the exaggerated swing, knee unlocked
    "feet_together": ("feet_together", 300, 1),
    "sitting_down": ("sitting_down", 400, 1),      # knees unlocked, lowering onto the chair
    "boot": (None, 0, 0),
}

W = "single_stance"   # the default timing: mid-swing, the most demanding moment
S2 = ("standing", "single_stance")
# every state where the pilot is up (issue 14): the faults whose reaction matters most there
UP = ("standing_up", "standing", "first_step", "static_split_stance", "single_stance",
      "double_stance", "feet_together", "sitting_down")

# The fault list.  target/set/call/args go through Bench.inject(); `special` names the faults
# that need a value computed at injection time or a boot-time setup.  expect: "trip" (a T_* bit),
# "warn" (a W_* bit is enough), "tolerate" (no effect is the correct outcome: nothing to detect).
FAULTS = [
    # --- encoders (AS5048A, SPI): bit flips at several rates, error flag, stuck, disconnected,
    #     magnet loss
    dict(name="enc_miso_flips_1e-3", group="encoder", target="enc.hip_l",
         set={"miso_flip_rate": 0.001}, expect="warn"),
    dict(name="enc_miso_flips_1e-2", group="encoder", target="enc.hip_l",
         set={"miso_flip_rate": 0.01}, expect="warn"),
    dict(name="enc_miso_flips_0.3", group="encoder", target="enc.hip_r",
         set={"miso_flip_rate": 0.3}, expect="warn", timings=S2),
    dict(name="enc_mosi_flips_1e-2", group="encoder", target="enc.hip_l",
         set={"mosi_flip_rate": 0.01}, expect="warn"),
    dict(name="enc_framing_glitch_1e-2", group="encoder", target="enc.knee_l",
         set={"glitch_rate": 0.01}, expect="warn"),
    dict(name="enc_error_flag_stuck", group="encoder", target="enc.hip_l",
         set={"stuck_ef": True}, expect="warn"),
    dict(name="enc_stuck_here", group="encoder", target="enc.hip_l", special="stuck_here",
         expect="trip", timings=S2),
    dict(name="enc_stuck_offset", group="encoder", target="enc.hip_r", special="stuck_offset",
         expect="trip", timings=UP),
    dict(name="enc_disconnect_high", group="encoder", target="enc.hip_l",
         set={"disconnect": "high"}, expect="trip", timings=S2),
    dict(name="enc_disconnect_low_knee", group="encoder", target="enc.knee_r",
         set={"disconnect": "low"}, expect="trip"),
    dict(name="enc_magnet_lost", group="encoder", target="enc.hip_r",
         set={"magnet_lost": True}, expect="trip", timings=S2),
    # --- IMU (MPU-9250 DMP FIFO)
    dict(name="imu_fifo_overflow", group="imu", target="imu", call="force_overflow",
         expect="warn"),
    dict(name="imu_corrupt_packets", group="imu", target="imu", set={"corrupt_next": 5},
         expect="warn"),
    dict(name="imu_misaligned_fifo", group="imu", target="imu", set={"drop_byte_next": 3},
         expect="warn"),
    dict(name="imu_stall", group="imu", target="imu", set={"stall": True}, expect="trip",
         timings=UP),
    # --- knee clutch steppers (TMC5130)
    dict(name="knee_stall", group="knee", target="knee.l", set={"stall": True}, expect="trip",
         timings=("single_stance", "double_stance")),
    dict(name="knee_overtemp_shutdown", group="knee", target="knee.r", set={"overtemp": 2},
         expect="trip", timings=S2),
    dict(name="knee_overtemp_prewarning", group="knee", target="knee.r", set={"overtemp": 1},
         expect="warn"),
    dict(name="knee_no_response", group="knee", target="knee.l", set={"miso_stuck": 0xFF},
         expect="trip", timings=S2),
    # --- CAN drives (CiA 402)
    dict(name="can_tpdo_loss_5pct", group="can", target="drive.l",
         set={"tpdo_loss_rate": 0.05}, expect="warn"),
    dict(name="can_tpdo_loss_60pct", group="can", target="drive.r",
         set={"tpdo_loss_rate": 0.6}, expect="warn"),
    dict(name="can_bus_off", group="can", target="can.master", set={"bus_off": True},
         expect="trip", timings=UP, actuation_lost=True),
    dict(name="drive_emcy_overcurrent", group="can", target="drive.l", call="inject_fault",
         args=["overcurrent"], expect="trip", timings=UP),
    dict(name="drive_emcy_overtemp", group="can", target="drive.r", call="inject_fault",
         args=["overtemp"], expect="trip"),
    dict(name="drive_heartbeat_loss", group="can", target="drive.l",
         set={"heartbeat_enabled": False}, expect="trip"),
    # --- BLE (crutch and app links)
    dict(name="ble_garbage_bursts", group="ble", target="ble", special="garbage_bursts",
         expect="warn"),
    dict(name="ble_fragmentation_1_byte", group="ble", target="ble", set={"mtu": 4},
         expect="tolerate"),
    # 1e-2 per byte on the crutch's 5 Hz heartbeats is ~1.2 errors expected in the default 3 s:
    # whether one comes depended on the seed's draws.  10 s of traffic (~4 expected) makes the
    # case about the detection, not about the draw.
    dict(name="ble_bit_errors_1e-2", group="ble", target="ble", set={"bit_error_prob": 0.01},
         expect="warn", min_window_s=10.0),
    dict(name="ble_pilot_disconnect", group="ble", target="ble", call="disconnect",
         args=["pilot"], expect="warn", timings=S2),
    dict(name="ble_pilot_heartbeat_loss", group="ble", target="ble",
         set={"auto_heartbeat": False}, expect="warn"),
    # --- SD log
    dict(name="sd_latency_stalls", group="sd", target="sd",
         set={"stall_prob": 0.5, "stall_ms": (200, 400)}, expect="warn"),
    dict(name="sd_write_failures", group="sd", target="sd", set={"fail_next": 30},
         expect="warn"),
    dict(name="sd_card_full", group="sd", target="sd", special="card_full", expect="warn"),
    dict(name="sd_power_cut", group="sd", target="sd", call="power_cut", args=[100],
         expect="warn"),
    # --- tick deadline (bench knob on the firmware's clock: hil_bench/bench.py FirmwareClock)
    dict(name="tick_overrun_once_1.5ms", group="tick", target="clock",
         set={"slow_ticks": 1, "slow_us": 1500}, expect="warn"),
    dict(name="tick_missed_period_2.5ms", group="tick", target="clock",
         set={"slow_ticks": 1, "slow_us": 2500}, expect="trip"),
    dict(name="tick_overruns_repeated", group="tick", target="clock",
         set={"slow_ticks": 4, "slow_us": 1200}, expect="trip"),
    # --- smart battery (SMBus)
    dict(name="battery_low", group="battery", target="battery", set={"soc": 0.15},
         expect="warn", timings=S2),
    dict(name="battery_critical", group="battery", target="battery", set={"soc": 0.03},
         expect="trip"),
    dict(name="battery_overtemp", group="battery", target="battery", set={"temp_c": 66.0},
         expect="trip"),
    dict(name="battery_no_response", group="battery", target="battery",
         set={"no_response": True}, expect="warn"),
    dict(name="battery_pec_errors", group="battery", target="battery",
         set={"pec_error_rate": 1.0}, expect="warn"),
    # --- parameters stored on the card, damaged before boot
    dict(name="params_newest_slot_crc", group="params", special="params:newest_crc",
         expect="params", timings=("boot",)),
    dict(name="params_newest_out_of_range", group="params", special="params:newest_range",
         expect="params", timings=("boot",)),
    dict(name="params_newest_torn_write", group="params", special="params:newest_torn",
         expect="params", timings=("boot",)),
    dict(name="params_both_slots_crc", group="params", special="params:both_crc",
         expect="params", timings=("boot",)),
]


def build_cases(faults=None, timings="default", only=None):
    """The case list: one dict per (fault, timing)."""
    cases = []
    for f in faults if faults is not None else FAULTS:
        if only and not any(o in f["name"] for o in only):
            continue
        ts = list(f.get("timings", (W,)))
        if timings == "all" and ts != ["boot"]:
            ts = [t for t in TIMINGS if t != "boot"]
        elif timings not in ("default", "all"):
            ts = [t for t in timings if t in ts or ts != ["boot"]] if ts != ["boot"] else ts
        for t in ts:
            c = dict(f)
            c["timing"] = t
            c["id"] = "%s@%s" % (f["name"], t)
            cases.append(c)
    return cases


# ===================================================================================== one case
class _Watch:
    """Per-tick bookkeeping of one case: injection trigger, detection, reaction."""

    def __init__(self, bench, case, window_s):
        from firmware.control import fsm as F

        self.F = F
        self.b = bench
        self.case = case
        self.window_s = window_s
        t = TIMINGS[case["timing"]] if case else (None, 0, 0)
        self.want_state = F.STATE_NAMES.index(t[0]) if t[0] else None
        self.dwell = t[1]
        self.min_steps = t[2]
        self.state = -1
        self.since = 0
        self.injected_at = None
        self.inj_tick = None
        self.inj_state = None
        self.word0 = 0
        self.detect_t = None
        self.detect_bits = 0
        self.states_after = []
        self.fault_entry_t = None
        self.knee_cmds_fault = set()
        self.torque_off = 0
        self.periodic = None
        self.effort_series = []          # (t_s, crutch impulse) every 100 ms (baseline)
        self.armed = True                # False: only note the trigger (shared prefix)
        self.trigger_hit = False
        self.trip_t = None

    def after_tick(self):
        b = self.b
        fsm = b.loop.fsm
        F = self.F
        st = fsm.state
        if st != self.state:
            self.state = st
            self.since = 0
            if self.injected_at is not None:
                name = F.STATE_NAMES[st]
                if not self.states_after or self.states_after[-1] != name:
                    self.states_after.append(name)
                if st == F.FAULT and self.fault_entry_t is None:
                    self.fault_entry_t = b.t
        else:
            self.since += 1
        if b.scheduler.ticks % 100 == 0:
            self.effort_series.append((round(b.t, 3), b.plant.pilot_effort().get(
                "crutch_impulse_bw_s", 0.0)))
        if self.case is None:
            return
        if self.injected_at is None:
            if (self.want_state is not None and st == self.want_state and self.since >= self.dwell
                    and fsm.steps >= self.min_steps and b.hw.ready):
                self.trigger_hit = True
                if self.armed:
                    self.inject()
            return
        if self.periodic is not None:
            self.periodic()
        sup = b.loop.sup
        w = sup.faults_word() & ((1 << 26) - 1)
        if self.detect_t is None:
            new = w & ~self.word0
            if new:
                self.detect_t = b.t
                self.detect_bits = new
        if self.trip_t is None and (w & 0x7FFF) & ~self.word0:
            self.trip_t = b.t
        if st == F.FAULT:
            self.knee_cmds_fault.add(int(b.loop.out[4]))
        self.torque_off |= sup.torque_off

    def inject(self):
        b = self.b
        c = self.case
        sp = c.get("special")
        if sp == "stuck_here" or sp == "stuck_offset":
            # the angle register freezes at the count the driver read last (the raw register
            # value, before the software zero), or ~22 deg away from it
            i = ("enc.hip_l", "enc.hip_r", "enc.knee_l", "enc.knee_r").index(c["target"])
            count = b.hw.enc[i].count
            if sp == "stuck_offset":
                count = (count + 1000) % 16384
            b.inject(c["target"], {"stuck_count": count})
        elif sp == "card_full":
            b.sd_twin.capacity = b.hw.sd.next_block + 4
        elif sp == "garbage_bursts":
            left = [40]

            def burst():
                if left[0] > 0 and b.scheduler.ticks % 50 == 0:
                    b.ble_twin.garbage(48)
                    left[0] -= 1
            self.periodic = burst
            b.ble_twin.garbage(48)
        elif c.get("target"):
            b.inject(c["target"], c.get("set"), c.get("call"), tuple(c.get("args", ())))
        self.injected_at = b.t
        self.inj_tick = b.scheduler.ticks
        self.inj_state = self.F.STATE_NAMES[b.loop.fsm.state]
        self.word0 = b.loop.sup.faults_word() & ((1 << 26) - 1)
        self.states_after = [self.inj_state]


def _params_hook(kind):
    """before_boot(bench, store): two stored sets (older A with a 1.1 s step, newest B with a
    1.2 s step; defaults have 1.0 s), then damage as `kind` says.  Returns (hook, info dict)."""
    import struct
    import binascii
    from firmware import params as P

    info = {}

    def hook(bench, store):
        a = P.defaults()
        a[P.P_STEP_TIME_S] = 1100
        bset = P.defaults()
        bset[P.P_STEP_TIME_S] = 1200
        store.save(a)
        store.save(bset)
        dev = store.bdev
        slots = []
        for slot in (0, 1):
            buf = bytearray(P.SLOT_BYTES)
            dev.readblocks(store.first_block + slot * P.SLOT_BLOCKS, buf)
            seq = struct.unpack_from("<I", buf, 4)[0]
            slots.append((seq, slot, buf))
        slots.sort()
        newest = slots[-1]
        info["A"] = list(a)
        info["B"] = list(bset)
        payload = P._SLOT_HDR_LEN

        def write(slot, buf):
            dev.writeblocks(store.first_block + slot * P.SLOT_BLOCKS, bytes(buf))

        if kind in ("newest_crc", "both_crc"):
            targets = [newest] if kind == "newest_crc" else slots
            for _seq, slot, buf in targets:
                buf[payload + 12 + 4 * P.P_STEP_TIME_S] ^= 0x10   # one bit of a stored value
                write(slot, buf)
            info["corrupt"] = None
            info["expect"] = "defaults" if kind == "both_crc" else "A"
        elif kind == "newest_range":
            _seq, slot, buf = newest
            off = payload + 12 + 4 * P.P_STEP_TIME_S
            struct.pack_into("<i", buf, off, 9000)                  # 9 s: outside 0.9..1.5 s
            end_p = payload + P.SERIALIZED_LEN - 4
            struct.pack_into("<I", buf, end_p, binascii.crc32(bytes(buf[payload:end_p])) & 0xFFFFFFFF)
            end_s = payload + P.SERIALIZED_LEN
            struct.pack_into("<I", buf, end_s, binascii.crc32(bytes(buf[:end_s])) & 0xFFFFFFFF)
            write(slot, buf)
            bad = list(bset)
            bad[P.P_STEP_TIME_S] = 9000
            info["corrupt"] = bad
            info["expect"] = "A"
        elif kind == "newest_torn":
            _seq, slot, buf = newest
            for i in range(payload + 100, P.SLOT_BYTES):
                buf[i] = 0xFF                                        # the write stopped here
            write(slot, buf)
            info["corrupt"] = None
            info["expect"] = "A"
        else:
            raise ValueError("unknown params fault %r" % kind)

    return hook, info


class _Ctx:
    """One bench with its scenario runner, plant-side metrics and the case watch."""

    def __init__(self, case, opts):
        from firmware import params as P
        from hil_bench import scenario as S
        from hil_bench.bench import Bench
        from hil_bench.metrics import Metrics
        from hil_bench.plant.pilot_intent import PilotBehaviour

        self.t_wall = time.time()
        self.opts = opts
        self.sc = sc = S.load(opts["scenario"])
        self.window = _window(opts, case)
        boot_kw = {}
        self.pinfo = None
        if case is not None and str(case.get("special", "")).startswith("params:"):
            hook, self.pinfo = _params_hook(case["special"].split(":", 1)[1])
            boot_kw = dict(boot_from_store=True, before_boot=hook)
        vals = P.defaults()
        for name, v in sc.params.items():
            vals[P.by_name(name)] = P.from_value(P.by_name(name), v)
        self.b = b = Bench(plant=opts.get("plant") or "ideal", seed=int(opts.get("seed", 0)),
                           values=vals, **boot_kw)
        self.runner = runner = S.Runner(sc, b)
        self.metrics = metrics = Metrics(b, int(sc.max_s * 1000) + 10)
        self.watch = watch = _Watch(b, case, self.window)
        if case is not None and case["timing"] == "boot":
            watch.injected_at = 0.0
            watch.inj_tick = 0
            watch.inj_state = "boot"
        pilot = PilotBehaviour(b.plant, runner)   # the dynamic plant's pilot model

        def after():
            runner.after_tick()
            pilot.after_tick()
            metrics.after_tick()
            watch.after_tick()

        b.scheduler.after_tick = after

    def run(self, until):
        b = self.b
        runner = self.runner
        sc = self.sc
        watch = self.watch

        def stop():
            if b.plant.fallen()[0]:
                return True
            if until == "trigger" and watch.trigger_hit:
                return True
            if until == "boot":
                return b.t >= float(self.opts.get("boot_window", BOOT_WINDOW_S))
            if watch.injected_at is not None and until == "window":
                return b.t >= watch.injected_at + self.window
            return runner.done_at is not None and b.t >= runner.done_at + sc.end_after_s

        b.run(int(sc.max_s * 1000) - b.scheduler.ticks, stop=stop)

    def result(self, case):
        return _result(self, case)


BOOT_WINDOW_S = 6.0
CHILD_TIMEOUT_S = 300


def run_case(case, opts):
    """Run one case from boot (or the fault-free reference when case is None).  Returns a
    JSON-able dict.  Top-level so that process pools and Dask workers can import it."""
    ctx = _Ctx(case, opts)
    if case is None:
        ctx.run("end")
    elif case["timing"] == "boot":
        ctx.run("boot")
    else:
        ctx.run("window")
    return ctx.result(case)


def _window(opts, case):
    """Seconds watched after the injection: --window, or the case's own minimum if longer."""
    w = float(opts.get("window", 3.0))
    return max(w, float((case or {}).get("min_window_s", 0.0)))


def run_group(cases, opts):
    """Cases that share one injection moment: play the scenario once up to the trigger, then
    fork one child process per case, which injects its fault and runs the window (the bench is
    deterministic, so every child starts from exactly the state an independent run would
    reach).  Returns the list of results.  Falls back to run_case() without os.fork."""
    if not hasattr(os, "fork") or opts.get("no_fork"):
        return [run_case(c, opts) for c in cases]
    ctx = _Ctx(dict(cases[0]), opts)
    ctx.watch.armed = False
    ctx.run("trigger")
    out = []
    for c in cases:
        if not ctx.watch.trigger_hit:
            out.append(run_case(c, opts))           # the trigger never came: report it alone
            continue
        rfd, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:                                 # child: this case only
            os.close(rfd)
            code = 0
            try:
                import signal

                signal.alarm(CHILD_TIMEOUT_S)        # a hung child reports instead of hanging
                ctx.t_wall = time.time()
                ctx.watch.case = c
                ctx.window = ctx.watch.window_s = _window(opts, c)
                ctx.watch.armed = True
                ctx.watch.inject()
                ctx.run("window")
                data = json.dumps(ctx.result(c), default=str).encode()
            except BaseException as e:              # report, never hang the parent
                data = json.dumps({"id": c["id"], "error": repr(e)}).encode()
                code = 1
            with os.fdopen(wfd, "wb") as f:
                f.write(data)
            os._exit(code)
        os.close(wfd)
        with os.fdopen(rfd, "rb") as f:
            data = f.read()
        os.waitpid(pid, 0)
        r = json.loads(data.decode()) if data else {"id": c["id"], "error": "no result"}
        if "error" in r:
            raise RuntimeError("case %s failed in its worker: %s" % (c["id"], r["error"]))
        out.append(r)
    ctx.b.close()
    return out


def _result(ctx, case):
    from firmware import params as P
    from firmware.control import fsm as F
    from firmware.control import supervisor as SV
    from hil_bench.bench import LOG_FIRST_BLOCK
    from host_tools import logfmt

    b = ctx.b
    watch = ctx.watch
    metrics = ctx.metrics
    pinfo = ctx.pinfo
    ticks = b.scheduler.ticks
    t_end = b.t                      # before the drain below moves the card's clock on
    # drain the log as run.py does, then account for every record
    sd = b.hw.sd
    b.drain_log()
    in_ram = sd.in_ram()                     # the open block's and the full blocks' records
    image = b.sd_twin.image(LOG_FIRST_BLOCK, max(0, sd.next_block - LOG_FIRST_BLOCK) + 2)
    records, lrep = logfmt.decode(image, LOG_FIRST_BLOCK)
    decoded = len(records)
    fi = logfmt_faults_index()
    logged = False
    if watch.detect_bits:
        logged = any((r[fi] & watch.detect_bits) for r in records)
    fallen, why, when = b.plant.fallen()
    effort = b.plant.pilot_effort()
    final_word = b.loop.sup.faults_word()
    new_bits = (final_word & ((1 << SV.FIRST_SHIFT) - 1)) & ~watch.word0
    trips, warns, first = SV.faults_names(new_bits | (final_word & ~((1 << SV.FIRST_SHIFT) - 1)))
    res = {
        "id": case["id"] if case else "fault-free",
        "fault": case["name"] if case else None,
        "group": case["group"] if case else None,
        "timing": case["timing"] if case else None,
        "expect": case["expect"] if case else None,
        "knobs": ({"target": case.get("target"), "set": case.get("set"), "call": case.get("call"),
                   "args": case.get("args"), "special": case.get("special")} if case else None),
        "injected": watch.injected_at is not None,
        "injected_at_s": None if watch.injected_at is None else round(watch.injected_at, 3),
        "state_at_injection": watch.inj_state,
        "end_s": round(t_end, 3),
        "actuation_lost": bool(case.get("actuation_lost")) if case else False,
        "detected": watch.detect_t is not None,
        "latency_ms": (None if watch.detect_t is None
                       else int(round((watch.detect_t - watch.injected_at) * 1000))),
        "trip_latency_ms": (None if watch.trip_t is None
                            else int(round((watch.trip_t - watch.injected_at) * 1000))),
        "detected_as": [trips, warns] if new_bits else None,
        "first_trip": first,
        "logged_on_card": logged,
        "states_after": watch.states_after[:8],
        "final_state": F.STATE_NAMES[b.loop.fsm.state],
        "fault_from": (F.STATE_NAMES[b.loop.fsm.fault_from]
                       if b.loop.fsm.state == F.FAULT else None),
        "fault_entry_s": None if watch.fault_entry_t is None else round(watch.fault_entry_t, 3),
        "knee_cmds_in_fault": sorted(watch.knee_cmds_fault),
        "torque_off_legs": watch.torque_off,
        "refused_walks": int(b.loop.sup.refused_walks),
        "fall": bool(fallen),
        "fall_t_s": when,
        "fall_reason": why if fallen else None,
        "loaded_knee_unlocks": [e for e in metrics.loaded_unlocks
                                if watch.injected_at is None or e["t_s"] >= watch.injected_at],
        "steps": int(b.loop.fsm.steps),
        "pilot_effort": round(effort.get("crutch_impulse_bw_s", 0.0), 4),
        "log": {"ticks": ticks, "loop_ticks": int(b.loop.ticks), "decoded": decoded,
                "lost": int(sd.lost), "in_ram": int(in_ram),
                "unaccounted": int(b.loop.ticks) - decoded - int(sd.lost) - int(in_ram),
                "bad_blocks": len(lrep.bad), "torn_final": lrep.torn_final},
        "wall_s": round(time.time() - ctx.t_wall, 2),
    }
    if pinfo is not None:
        loaded = list(b.boot_values)
        res["params"] = {
            "source": b.param_source,
            "slot_reasons": [P.REASON_NAMES[r] if hasattr(P, "REASON_NAMES") else r
                             for r in b.param_slot_reasons],
            "expected": pinfo["expect"],
            "loaded_expected": loaded == (list(P.defaults()) if pinfo["expect"] == "defaults"
                                          else pinfo["A"]),
            "reported": bool(b.loop.sup.warn_seen & SV.W_PARAMS),
        }
        # anything but the expected fall-back means a damaged set was taken
        res["params"]["accepted_corrupt"] = not res["params"]["loaded_expected"] or (
            pinfo["corrupt"] is not None and loaded == pinfo["corrupt"])
        res["detected"] = res["params"]["reported"]
        res["latency_ms"] = 0 if res["detected"] else None
        res["detected_as"] = [[], ["params"]] if res["detected"] else None
    if case is None:
        res["effort_series"] = watch.effort_series
        res["loaded_knee_unlocks"] = metrics.loaded_unlocks
    return res


def logfmt_faults_index():
    from firmware.drivers import sdlog

    return sdlog.RECORD_NAMES.index("faults")


# ===================================================================================== verdict
def _effort_at(series, t):
    best = 0.0
    for ts, v in series:
        if ts <= t:
            best = v
    return best


def evaluate(results, baseline):
    """Add the comparisons with the fault-free run to each result; returns the checks."""
    base_unlocks = baseline["loaded_knee_unlocks"]
    base_fall_t = baseline["fall_t_s"] if baseline["fall"] else None
    for r in results:
        t0 = r["injected_at_s"] or 0.0
        t1 = r["end_s"]
        base_n = sum(1 for e in base_unlocks if t0 <= e["t_s"] <= t1)
        r["loaded_knee_unlocks_excess"] = max(0, len(r["loaded_knee_unlocks"]) - base_n)
        fell = bool(r["fall"] and (base_fall_t is None or r["fall_t_s"] < base_fall_t))
        # With the CAN bus off no command reaches either drive: the fall follows from the fault,
        # not from a reaction (no reaction exists).  Counted apart, never hidden.
        r["fall_actuation_lost"] = fell and bool(r.get("actuation_lost"))
        r["fall_caused"] = fell and not r["fall_actuation_lost"]
        r["pilot_effort_delta"] = round(r["pilot_effort"] - _effort_at(baseline["effort_series"], t1), 4)
        if r["expect"] == "tolerate":
            r["verdict_detect"] = "n/a"
        elif r["expect"] == "trip":
            r["verdict_detect"] = "ok" if r["detected"] and r["detected_as"][0] else (
                "warn only" if r["detected"] else "MISSED")
        else:
            r["verdict_detect"] = "ok" if r["detected"] else "MISSED"
    need = [r for r in results if r["expect"] != "tolerate"]
    checks = {
        "all_injected": all(r["injected"] for r in results),
        "every_fault_detected": all(r["detected"] for r in need),
        "trips_where_expected": all(r["verdict_detect"] == "ok" for r in need),
        "falls_caused_by_reaction": sum(1 for r in results if r["fall_caused"]),
        "falls_with_both_drives_unreachable": sum(1 for r in results if r["fall_actuation_lost"]),
        "loaded_knee_unlocks": sum(r["loaded_knee_unlocks_excess"] for r in results),
        "unaccounted_log_records": sum(abs(r["log"]["unaccounted"]) for r in results),
        "corrupt_params_accepted": sum(1 for r in results
                                       if r.get("params", {}).get("accepted_corrupt")),
        "tolerated_faults_clean": all(not r["fall_caused"] for r in results
                                      if r["expect"] == "tolerate"),
    }
    checks["passed"] = (checks["all_injected"] and checks["every_fault_detected"]
                        and checks["trips_where_expected"]
                        and checks["falls_caused_by_reaction"] == 0
                        and checks["loaded_knee_unlocks"] == 0
                        and checks["unaccounted_log_records"] == 0
                        and checks["corrupt_params_accepted"] == 0)
    return checks


def _knees(r):
    k = r["knee_cmds_in_fault"]
    if not k:
        return "-"
    return "both locked" if k == [3] else ",".join("0b%02d" % int(bin(x)[2:]) for x in k)


def _reaction(r):
    s = r["states_after"]
    if r["timing"] == "boot":
        p = r.get("params", {})
        return "loaded %s (%s)" % (p.get("source"), "/".join(str(x) for x in p.get("slot_reasons", [])))
    txt = ("no state change (%s)" % r["final_state"]) if len(s) <= 1 else " > ".join(s[:6])
    if r.get("refused_walks"):
        txt += "; refused %d walk(s)" % r["refused_walks"]
    if r.get("torque_off_legs"):
        txt += "; torque off %s" % {1: "L", 2: "R", 3: "L+R"}[r["torque_off_legs"]]
    return txt


def markdown(results, baseline, checks, meta):
    lines = ["# Fault campaign", "",
             "Command: `%s`  " % meta["command"],
             "Scenario: %s, plant %s, seed %s, window %s s after injection, %d cases, %.0f s wall "
             "(%s)." % (meta["scenario"], meta["plant"], meta["seed"], meta["window"],
                       len(results), meta["wall_s"], meta["executor"]),
             "",
             "Fault-free reference: %d steps, final state %s, falls %s, pilot effort %.3f BW*s, "
             "%d loaded-knee clutch releases (plant-side; by design on this plant), log %d/%d "
             "unaccounted." % (baseline["steps"], baseline["final_state"], baseline["fall"],
                               baseline["pilot_effort"], len(baseline["loaded_knee_unlocks"]),
                               baseline["log"]["unaccounted"], baseline["log"]["loop_ticks"]),
             "",
             "| fault | injected in | detected (latency) | as | reaction (FSM states) | knees in FAULT | fall caused | loaded knee unlock | log lost / unaccounted | effort delta |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r["detected"]:
            det = "yes (%s ms)" % r["latency_ms"]
            if r.get("trip_latency_ms") is not None and r["trip_latency_ms"] != r["latency_ms"]:
                det = "yes (%s ms; trip %s ms)" % (r["latency_ms"], r["trip_latency_ms"])
        elif r["expect"] == "tolerate":
            det = "n/a (tolerated)"
        else:
            det = "**NO**"
        if r["verdict_detect"] == "warn only":
            det += " **warn only**"
        da = r["detected_as"]
        as_ = ", ".join((["T:" + x for x in da[0]] + ["W:" + x for x in da[1]])) if da else "-"
        lines.append("| %s | %s | %s | %s | %s | %s | %s | %s | %d / %d | %+.3f |" % (
            r["fault"], r["state_at_injection"] or "-", det, as_, _reaction(r), _knees(r),
            "**yes**" if r["fall_caused"] else ("yes: no drive reachable" if r["fall_actuation_lost"]
                                                else "no"),
            "**%d**" % r["loaded_knee_unlocks_excess"] if r["loaded_knee_unlocks_excess"] else "0",
            r["log"]["lost"], r["log"]["unaccounted"], r["pilot_effort_delta"]))
    lines += ["", "Checks:", ""]
    for k, v in checks.items():
        lines.append("- %s: %s" % (k, v))
    return "\n".join(lines) + "\n"


# ===================================================================================== executors
def run_task(task, opts):
    """One unit of parallel work: ("case", case or None) or ("group", [cases]) -> [results]."""
    kind, what = task
    if kind == "group":
        return run_group(what, opts)
    return [run_case(what, opts)]


def plan_tasks(cases, jobs):
    """The fault-free reference and boot cases alone; the others grouped by injection moment
    (one shared prefix per group), each group cut into about `jobs` chunks of >= 4 cases."""
    tasks = [("case", None)]
    groups = {}
    for c in cases:
        if c["timing"] == "boot":
            tasks.append(("case", c))
        else:
            groups.setdefault(c["timing"], []).append(c)
    for t, cs in groups.items():
        size = max(4, -(-len(cs) // max(1, jobs)))
        for i in range(0, len(cs), size):
            tasks.append(("group", cs[i:i + size]))
    # longest first: the reference (a whole session) and the big groups
    tasks.sort(key=lambda tk: -(40 if tk[1] is None else (len(tk[1]) * 3 + 15 if tk[0] == "group" else 6)))
    return tasks


def run_campaign(cases, opts, jobs=None, dask=None, progress=None):
    """Run the fault-free reference and every case; returns (baseline, results, checks)."""
    jobs = jobs or os.cpu_count() or 1
    progress = progress or (lambda r, i: None)
    tasks = plan_tasks(cases, jobs)
    from hil_bench.executors import run_all
    got = run_all(run_task, tasks, opts, jobs, dask, progress, flatten=True)
    by_id = {r["id"]: r for r in got}
    baseline = by_id["fault-free"]
    results = [by_id[c["id"]] for c in cases]
    checks = evaluate(results, baseline)
    return baseline, results, checks


# ===================================================================================== CLI
def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m hil_bench.campaign",
        description="Fault campaign: every fault of docs/safety.md injected into the default "
        "walking scenario at chosen moments, in parallel; writes DIR/campaign.json and "
        "DIR/campaign.md.  Exit 0 when every check is met, 1 otherwise, 2 on bad usage.")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="FILE",
                   help="scenario TOML (default: hil_bench/scenarios/default.toml)")
    p.add_argument("--plant", choices=("ideal", "dynamic"), default="ideal",
                   help="plant model (default: ideal, fast)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="parallel worker processes (default: the CPU count)")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster at ADDRESS (tcp://host:8786), or 'local' for a "
                   "LocalCluster of --jobs workers")
    p.add_argument("--out", default=os.path.join("out", "campaign"), metavar="DIR",
                   help="output directory (default out/campaign)")
    p.add_argument("--only", action="append", default=None, metavar="SUBSTRING",
                   help="only faults whose name contains SUBSTRING (repeatable)")
    p.add_argument("--timings", default="default", metavar="SPEC",
                   help="'default' (per fault), 'all' (%s), or a comma list of those states"
                   % ", ".join(t for t in TIMINGS if t != "boot"))
    p.add_argument("--window", type=float, default=3.0, metavar="S",
                   help="simulated seconds after the injection (default 3)")
    p.add_argument("--seed", type=int, default=0, help="bench seed (default 0)")
    p.add_argument("--no-fork", action="store_true",
                   help="run every case from boot (no shared prefix per injection moment)")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        p.exit(2, "%s: error: --jobs must be >= 1\n" % p.prog)
    if args.window <= 0:
        p.exit(2, "%s: error: --window must be > 0\n" % p.prog)
    timings = args.timings
    if timings not in ("default", "all"):
        timings = [t.strip() for t in timings.split(",") if t.strip()]
        bad = [t for t in timings if t not in TIMINGS]
        if bad or not timings:
            p.exit(2, "%s: error: unknown timing(s) %s\n" % (p.prog, ", ".join(bad) or "''"))
    if not os.path.isfile(args.scenario):
        p.exit(2, "%s: error: cannot read scenario %s\n" % (p.prog, args.scenario))
    from hil_bench import scenario as S

    try:
        S.load(args.scenario)
    except S.ScenarioError as e:
        p.exit(2, "%s: error: %s\n" % (p.prog, e))
    cases = build_cases(timings=timings, only=args.only)
    if not cases:
        p.exit(2, "%s: error: no case matches --only %s\n" % (p.prog, ", ".join(args.only or [])))
    if args.list:
        for c in cases:
            print("%-40s %-8s expect %s" % (c["id"], c["group"], c["expect"]))
        return 0
    if args.dask:
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            p.exit(2, "%s: error: --dask needs the 'distributed' package (pip install dask "
                   "distributed)\n" % p.prog)
    opts = {"scenario": args.scenario, "plant": args.plant, "window": args.window,
            "seed": args.seed, "no_fork": args.no_fork}
    jobs = args.jobs or os.cpu_count() or 1
    wall0 = time.time()

    n = len(cases) + 1

    def progress(r, i):
        print("  [%3d/%d] %-40s detected=%-5s %-20s (%.1f s)" % (
            i, n, r["id"], r["detected"], r["final_state"], r["wall_s"]),
            file=sys.stderr, flush=True)

    print("campaign: %d cases + the fault-free reference, %s plant, %s" % (
        len(cases), args.plant, ("dask " + args.dask) if args.dask else "%d local processes" % jobs),
        file=sys.stderr, flush=True)
    baseline, results, checks = run_campaign(cases, opts, jobs=jobs, dask=args.dask,
                                             progress=progress)
    meta = {"command": "python -m hil_bench.campaign " + " ".join(argv if argv is not None
                                                                   else sys.argv[1:]),
            "scenario": os.path.relpath(args.scenario), "plant": args.plant, "seed": args.seed,
            "window": args.window, "wall_s": time.time() - wall0,
            "executor": ("dask " + args.dask) if args.dask else "%d processes" % jobs}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "campaign.json"), "w") as f:
        json.dump({"meta": meta, "checks": checks, "baseline": baseline, "cases": results}, f,
                  indent=1, default=str)
    md = markdown(results, baseline, checks, meta)
    with open(os.path.join(args.out, "campaign.md"), "w") as f:
        f.write(md)
    print(md)
    print("campaign: wrote %s/campaign.json and campaign.md" % args.out, file=sys.stderr)
    return 0 if checks["passed"] else 1


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
