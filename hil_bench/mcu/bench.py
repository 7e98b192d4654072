"""`make mcu-bench`: the firmware's cost on an emulated Cortex-M, in instructions, and what that
means on real boards.  Writes bench/mcu.json and prints a table (docs/performance.md §9).

    python -m hil_bench.mcu bench [--out bench/mcu.json] [--jobs N] [--no-m7]

Guest runs (qemu-system-arm -icount shift=0: 1 guest us = 1000 instructions, deterministic, so
one run of each is the figure; host load changes only how long it takes):
  ticks    tests/firmware/perf_tick.py ticks 1 on PYBV11-3M (M4) and H743-3M (M7): every
           Loop.tick() of the whole default session on the drivers stack (raw, and the firmware
           share: the stub stack's cost removed with perf_tick's cost model) and on the loopback
           core, under heap_lock()
  profile  perf_tick.py profile on PYBV11-3M: instructions per stage and per driver
  heap     tests/firmware/heap_session.py with the SD ring outside the heap as board.py places
           it (CCM; PSRAM on the emulated board): on PYBV11-FROZEN-SI (firmware/ frozen into
           the image, as deployed; the 97 KiB a PYBv1.1 leaves for the heap plus an allowance
           for the stand-ins, taken off in the verdict), once with ballast (the boot's
           headroom), and on PYBV11-3M (ROMFS .mpy: the split, bring-up, worst background())
  calib    upstream perf_bench with the N, M of published board runs (hil_bench/mcu/calib.py)
Estimates: board us = instructions x cycles per instruction (calibration median) / MHz.
"""
import argparse
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from hil_bench.mcu import calib as C
from hil_bench.mcu import guest as G
from hil_bench.mcu import image as I
from hil_bench.mcu import toolchain as T

BUDGET_US = 1000
OUT = os.path.join(str(T.ROOT), "bench", "mcu.json")

# Boards to estimate: (key, title, MHz, calibration used, instructions from, assumption)
TARGETS = (
    ("stm32f405_168", "STM32F405 @168 MHz (PYBv1.1)", 168, "stm32f405_168", "m4",
     "CPI of the PYBv1.0 runs (same STM32F405 @168 MHz; 2019 VM, so on the high side)"),
    ("stm32g474_170", "STM32G474 @170 MHz (NUCLEO-G474RE)", 170, "stm32g474_170", "m4",
     "CPI of the G474 runs (2025 VM)"),
    ("stm32f401_84", "STM32F401 @84 MHz (NUCLEO-F401RE)", 84, "stm32f401_84", "m4",
     "CPI of the F401 runs (2025 VM; 2 flash wait states at 84 MHz)"),
    ("lpc1768_96", "LPC1768-class Cortex-M3 @96 MHz (the seed's MCU)", 96, "stm32g474_170", "m4",
     "assumed: the G474's CPI.  The M3 runs the VM's integer Thumb-2 code in the cycles of an "
     "M4 (the M4 adds DSP/FPU instructions the VM's integer paths do not use); the LPC1768's "
     "flash needs 4 wait states up to 100 MHz behind a 128-bit line buffer, as the G474's does "
     "at 170 MHz behind ST's ART; no published MicroPython perf_bench run on an LPC1768 found"),
    ("stm32h743_480", "STM32H743 @480 MHz (NUCLEO-H743ZI)", 480, "stm32f722_120", "m7",
     "CPI of the PYBD_SF2 runs (STM32F722, Cortex-M7 @120 MHz, 2019 VM, 2 benchmarks) applied "
     "at 480 MHz: assumes the H743's 16 KiB L1 I/D caches hide its flash and AXI-SRAM latency "
     "as well as the F722's caches + ART did at 120 MHz; no published H743 perf_bench found"),
)

# The emulated PYBv1.1's stand-in for the F405's CCM RAM, where board.py puts the SD log's ring:
# AN386 PSRAM past the 4 MiB ROMFS partition (hil_bench/mcu/boards/PHOENIX_PYBV11).
RING_AT = "ring_at=0x21400000"
ALLOWANCE = "allowance=%d" % T.STAND_IN_ALLOWANCE
REQUIRED_FREE_PCT = 30
# The boot (Loop: the plan's construction, floats and scratch banks on a heap the stand-ins
# fragment) must still succeed with this much of the board heap taken away: 28 KiB ran, 32 KiB
# did not (docs/performance.md §9.2); since the third issue-13 round and issue 14's step-end
# evidence (+0.9 KB of firmware high-water) 26 KiB runs and 28 KiB does not (§10.12).
HEADROOM_BALLAST = 26624

JOBS = (  # name, variant, module, argv, timeout s
    ("ticks_m4", "PYBV11-3M", "tests.firmware.perf_tick", ("ticks", "1"), 3600),
    ("profile_m4", "PYBV11-3M", "tests.firmware.perf_tick", ("profile",), 3600),
    ("heap_board", "PYBV11-FROZEN-SI", "tests.firmware.heap_session", (RING_AT, ALLOWANCE), 3600),
    ("heap_board_headroom", "PYBV11-FROZEN-SI", "tests.firmware.heap_session",
     (RING_AT, ALLOWANCE, "ticks=2000", "ballast=%d" % HEADROOM_BALLAST), 3600),
    ("heap_m4", "PYBV11-3M", "tests.firmware.heap_session", (RING_AT,), 3600),
    ("ticks_m7", "H743-3M", "tests.firmware.perf_tick", ("ticks", "1"), 3600),
)


def _json_line(text, tag):
    for line in text.splitlines():
        if line.startswith(tag + " "):
            return json.loads(line[len(tag) + 1:])
    raise G.GuestError("no %s line in the guest output:\n%s" % (tag, text[-2000:]))


# Images and firmware are fixed when the bench starts (a source edited during the run does
# not mix two versions into one report): {variant: (ELF, firmware image, calibration image)}
FIXED = {}


def fix_inputs(variants):
    for v in variants:
        board = T.VARIANTS[v][0]
        FIXED[v] = (T.firmware(v), I.build(board, frozen=T.is_frozen(v)),
                    I.build_calibration(board))


def run_job(job):
    name, variant, module, argv, timeout = job
    t0 = time.time()
    elf, img, _ = FIXED[variant]
    out, _ = G.run_module(variant, module, argv, timeout=timeout, image=img, elf=elf)
    tag = "HEAP" if "heap_session" in module else "PERF"
    res = _json_line(out, tag)
    return name, res, round(time.time() - t0, 1)


def run_calibration(variant):
    t0 = time.time()
    elf, _, img = FIXED[variant]
    out, _ = G.run(variant, C.guest_code(variant), timeout=3600, image=img, elf=elf)
    return "calib_" + variant, C.parse(out), round(time.time() - t0, 1)


def kinstr(us):
    """Guest us -> thousands of instructions (1 us = 1000 instructions under -icount shift=0)."""
    return round(us, 1)


def instr_summary(sm):
    """A perf_tick summary (guest us) in instructions."""
    return {k: int(round(sm[k] * 1000)) for k in ("p50", "p90", "p99", "max", "mean") if k in sm}


def share_within(pct, limit):
    """Share of ticks whose value is <= limit, from the 1st..100th percentiles."""
    k = 0
    for v in pct:
        if v <= limit:
            k += 1
    return k / 100.0


def estimates(ticks, cal):
    out = {}
    for key, title, mhz, cal_key, core, assumption in TARGETS:
        t = ticks.get(core)
        c = cal.get(cal_key, {})
        cpi = c.get("cpi_median")
        if t is None or cpi is None:
            out[key] = {"title": title, "missing": "no %s run or calibration" % core}
            continue
        d = t["drivers"]["per_tick_min"]
        fw = d["firmware_us"]
        raw = d["raw_us"]
        lb = t["loopback"]["per_tick_min"]["raw_us"]
        us_per_guest_us = 1000.0 * cpi / mhz     # board us per guest us
        e = {"title": title, "mhz": mhz, "cycles_per_instruction": cpi,
             "cpi_range": [c["cpi_min"], c["cpi_max"]], "calibration": cal_key,
             "instructions_from": core, "assumption": assumption}
        for label, sm in (("firmware", fw), ("raw", raw), ("loopback", lb)):
            e[label + "_us"] = {k: round(sm[k] * us_per_guest_us, 1) for k in ("p50", "p99", "max")}
            e[label + "_budget_share"] = {k: round(sm[k] * us_per_guest_us / BUDGET_US, 2)
                                          for k in ("p50", "p99", "max")}
        # the deadline check in board cycles: ticks whose firmware share fits in the period
        e["ticks_within_1ms"] = share_within(fw["pct"], BUDGET_US / us_per_guest_us)
        e["budget_instructions"] = int(BUDGET_US * mhz / cpi)
        out[key] = e
    return out


def profile_instructions(prof):
    st = prof["profile"]["stages"]
    return {name: {"firmware_instructions_per_tick": int(round(v["firmware_us_per_tick"] * 1000)),
                   "raw_instructions_per_tick": int(round(v["raw_us_per_tick"] * 1000)),
                   "calls_per_tick": round(v["calls_per_tick"], 3)} for name, v in st.items()}


def collect(jobs, no_m7):
    todo = [j for j in JOBS if not (no_m7 and j[1].startswith("H743"))]
    results = {}
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futs = [pool.submit(run_job, j) for j in todo]
        futs.append(pool.submit(run_calibration, "PYBV11-3M"))
        if not no_m7:
            futs.append(pool.submit(run_calibration, "H743-3M"))
        for f in futs:
            name, res, secs = f.result()
            T.log("%s done in %.0f s" % (name, secs))
            results[name] = (res, secs)
    return results


def build_report(results, elapsed):
    r = {k: v[0] for k, v in results.items()}
    cal_ins = {}
    for ref in C.PUBLISHED.values():
        cal_ins.setdefault(ref["emulated_on"], r.get("calib_" + ref["emulated_on"], {}))
    cal = C.factors(cal_ins)
    clock = {v: ins.get("clock_check") for v, ins in cal_ins.items()}
    ticks = {}
    if "ticks_m4" in r:
        ticks["m4"] = r["ticks_m4"]
    if "ticks_m7" in r:
        ticks["m7"] = r["ticks_m7"]
    per_core = {}
    for core, t in ticks.items():
        d = t["drivers"]["per_tick_min"]
        per_core[core] = {
            "runtime": "qemu %s" % ("PHOENIX_PYBV11 (mps2-an386, Cortex-M4F)" if core == "m4"
                                    else "PHOENIX_H743 (mps2-an500, Cortex-M7)"),
            "drivers_firmware_instructions": instr_summary(d["firmware_us"]),
            "drivers_raw_instructions": instr_summary(d["raw_us"]),
            "drivers_stub_instructions": instr_summary(d["stub_us"]),
            "loopback_instructions": instr_summary(t["loopback"]["per_tick_min"]["raw_us"]),
            "drivers_ticks": t["drivers"]["ticks"], "loopback_ticks": t["loopback"]["ticks"],
            "all_states_visited": t["drivers"]["all_states_visited"]
            and t["loopback"]["all_states_visited"],
            "viper_kernels": t["viper_kernels"],
            "stub_costs_instructions": {k: v for k, v in t["stub_costs_ns"].items()},
        }
    heap = {"board_heap": r.get("heap_board"), "board_heap_headroom": r.get("heap_board_headroom"),
            "split_3mib_heap": r.get("heap_m4")}
    hh = r.get("heap_board_headroom") or {}
    hm = r.get("heap_m4") or {}
    hb = r.get("heap_board") or {}
    if hb.get("fits"):
        # the deployment (frozen firmware, ring in CCM) on the board-sized heap, the stand-ins
        # counted apart: what the firmware leaves free at its high-water
        heap["pybv11_verdict"] = {
            # board-equivalent: the variant's heap minus the stand-ins' allowance
            "heap_bytes": hb["heap_total_bytes"] - hb["stand_in_allowance_bytes"],
            "heap_free_at_boot_bytes": (hb["heap_free_at_start_bytes"]
                                        - hb["stand_in_allowance_bytes"]),
            "firmware_high_water_bytes": hb["firmware_high_water_bytes"],
            "free_at_firmware_high_water_bytes": hb["firmware_free_at_high_water_bytes"],
            "free_pct": hb["firmware_free_pct"],
            "required_free_pct": REQUIRED_FREE_PCT,
            "passes": bool(hb["firmware_fits_30pct"]),
            "stand_ins_bytes": hb["stand_ins_bytes"],
            "stand_in_allowance_bytes": hb["stand_in_allowance_bytes"],
            "boot_with_ballast_bytes": hh.get("ballast_bytes"),
            "boot_with_ballast_fits": bool(hh.get("fits")),
        }
    bring = {}
    if hm.get("fits"):
        bring = {"start_instructions": hm["start_us"] * 1000, "boot_ticks": hm["boot_ticks"],
                 "boot_instructions": hm["boot_us"] * 1000,
                 "worst_boot_background_instructions": hm["worst_boot_background_us"] * 1000,
                 "worst_background_instructions": hm["worst_background_us"] * 1000,
                 "worst_background_at_session_tick": hm["worst_background_at_session_tick"]}
    return {
        "generated_by": "python -m hil_bench.mcu bench (make mcu-bench)",
        "generated_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "micropython_commit": T.COMMIT,
        "method": "qemu-system-arm -icount shift=0: guest ticks_us x 1000 = executed "
                  "instructions; per-tick figures are one deterministic run of the whole "
                  "default session (perf_tick.py ticks 1)",
        "instructions_per_tick": per_core,
        "profile_instructions_per_tick": profile_instructions(r["profile_m4"])
        if "profile_m4" in r else None,
        "bring_up": bring,
        "heap": heap,
        "calibration": cal,
        "clock_check": clock,
        "estimates": estimates(ticks, cal),
        "guest_runs_s": {k: v[1] for k, v in results.items()},
        "elapsed_s": round(elapsed, 1),
    }


def table(rep):
    L = []
    for core, c in rep["instructions_per_tick"].items():
        L.append("instructions per tick on %s (%d drivers ticks, %d loopback ticks):"
                 % (c["runtime"], c["drivers_ticks"], c["loopback_ticks"]))
        for label, key in (("drivers, firmware share", "drivers_firmware_instructions"),
                           ("drivers, raw", "drivers_raw_instructions"),
                           ("drivers, stub model", "drivers_stub_instructions"),
                           ("loopback core", "loopback_instructions")):
            s = c[key]
            L.append("  %-24s p50 %8d  p99 %8d  max %8d" % (label, s["p50"], s["p99"], s["max"]))
    prof = rep.get("profile_instructions_per_tick")
    if prof:
        L.append("profile (M4, firmware share, instructions per tick, mean):")
        for name in sorted(prof):
            v = prof[name]
            L.append("  %-24s %8d  (raw %8d, %.2f calls)" % (
                name, v["firmware_instructions_per_tick"], v["raw_instructions_per_tick"],
                v["calls_per_tick"]))
    b = rep["bring_up"]
    if b:
        L.append("bring-up: DriverHw.start() %d instructions; %d boot ticks, %d instructions; "
                 "worst boot background() %d" % (b["start_instructions"], b["boot_ticks"],
                                                 b["boot_instructions"],
                                                 b["worst_boot_background_instructions"]))
        L.append("worst background() call in the session: %d instructions (session tick %d)"
                 % (b["worst_background_instructions"], b["worst_background_at_session_tick"]))
    h = rep["heap"]
    hm = h.get("split_3mib_heap") or {}
    for key, label in (("board_heap", "frozen firmware"),
                       ("board_heap_headroom", "frozen firmware, 2000 ticks with ballast")):
        hb = h.get(key) or {}
        if not hb:
            continue
        L.append("heap on the PYBV11 board + %s B for the stand-ins, %s (%d B, %d B free at boot, "
                 "ballast %s B): firmware imports %s B, objects %s B, high-water %s B, free at it "
                 "%s %%; stand-ins %s B; session: %s" % (
                     hb.get("stand_in_allowance_bytes"), label, hb.get("heap_total_bytes", 0),
                     hb.get("heap_free_at_start_bytes", 0), hb.get("ballast_bytes"),
                     hb.get("firmware_imports_bytes"), hb.get("firmware_objects_bytes"),
                     hb.get("firmware_high_water_bytes"), hb.get("firmware_free_pct"),
                     hb.get("stand_ins_bytes"),
                     "fits" if hb.get("fits")
                     else "MemoryError in " + str(hb.get("memory_error_in"))))
    if hm.get("fits"):
        L.append("heap split (3 MiB guest, ROMFS .mpy): firmware imports %d B, firmware objects "
                 "%d B, stand-ins %d B (+%d B imports), live high-water %d B" % (
                     hm["firmware_imports_bytes"], hm["firmware_objects_bytes"],
                     hm["stub_board_bytes"], hm["stand_in_imports_bytes"],
                     hm["heap_live_peak_bytes"]))
    v = h.get("pybv11_verdict")
    if v:
        L.append("PYBv1.1 heap verdict: firmware high-water %d B of a %d B (board-equivalent) "
                 "heap: %d B = %d %% free (required >= %d %%): %s; boot with %s B of ballast: %s" % (
                     v["firmware_high_water_bytes"], v["heap_bytes"],
                     v["free_at_firmware_high_water_bytes"], v["free_pct"],
                     v["required_free_pct"], "PASS" if v["passes"] else "FAIL",
                     v["boot_with_ballast_bytes"],
                     "runs" if v["boot_with_ballast_fits"] else "MemoryError"))
    for v, c in rep.get("clock_check", {}).items():
        if c:
            L.append("clock check on %s: %d passes of a 2-instruction asm_thumb loop read as %d us "
                     "(expected %d instructions = %d us)" % (v, c["passes"], c["measured_us"],
                                                            c["expected_instructions"],
                                                            c["expected_instructions"] // 1000))
    L.append("calibration (published us x MHz / emulated instructions = cycles per instruction):")
    for key, c in rep["calibration"].items():
        L.append("  %-15s %-60s median %s [%s..%s]" % (key, c["board"][:60], c["cpi_median"],
                                                     c["cpi_min"], c["cpi_max"]))
        for bench, row in sorted(c["benchmarks"].items()):
            L.append("      %-14s %10.0f us  %11d instr  %.2f" % (
                bench, row["published_us"], row["emulated_instructions"],
                row["cycles_per_instruction"]))
    L.append("estimates (firmware share of the drivers-stack tick; share of the 1 ms period):")
    L.append("  %-46s %5s %9s %9s %9s %7s %8s" % ("board", "CPI", "p50 us", "p99 us", "max us",
                                                 "p99/1ms", "<=1ms"))
    for key, e in rep["estimates"].items():
        if "missing" in e:
            L.append("  %-46s %s" % (e["title"], e["missing"]))
            continue
        L.append("  %-46s %5.2f %9.0f %9.0f %9.0f %7.2f %7.0f%%" % (
            e["title"][:46], e["cycles_per_instruction"], e["firmware_us"]["p50"],
            e["firmware_us"]["p99"], e["firmware_us"]["max"], e["firmware_budget_share"]["p99"],
            100 * e["ticks_within_1ms"]))
    L.append("elapsed %.0f s" % rep["elapsed_s"])
    return "\n".join(L)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hil_bench.mcu bench",
                                 description="instructions per tick on an emulated Cortex-M")
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--jobs", type=int, default=max(1, min(3, os.cpu_count() or 1)),
                    help="guests run in parallel (default: up to 3)")
    ap.add_argument("--no-m7", action="store_true", help="skip the Cortex-M7 runs")
    a = ap.parse_args(argv)
    if a.jobs < 1:
        ap.error("--jobs must be >= 1")
    # the variants the jobs and the calibrations run on (not every variant toolchain.py knows)
    used = set(j[1] for j in JOBS) | {"PYBV11-3M", "H743-3M"}
    variants = [v for v in T.VARIANTS if v in used and not (a.no_m7 and v.startswith("H743"))]
    try:
        T.setup(variants)
        fix_inputs(variants)
    except T.Missing as e:   # the one-line skip (a failure where PHOENIX_REQUIRE_MCU is set)
        print("mcu-bench: " + str(e), file=sys.stderr)
        return 2 if os.environ.get("PHOENIX_REQUIRE_MCU") else 0
    t0 = time.time()
    results = collect(a.jobs, a.no_m7)
    rep = build_report(results, time.time() - t0)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(rep, f, indent=2, sort_keys=True)
    print(table(rep))
    print("wrote %s" % a.out)
    return 0
