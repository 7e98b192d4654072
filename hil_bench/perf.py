"""`make bench`: the firmware's timing figures, all from runs made in this one invocation.

    python -m hil_bench.perf [--repeats N] [--out bench/results.json] [--no-bench] [--realtime-s S]

Runs tests/firmware/perf_tick.py under the MicroPython unix port (the reference runtime) and
CPython (comparison), pinned to one core with `taskset -c 1` where available.  The default
session is timed N times; reported are the percentiles of the per-tick minimum over the repeats
(the session is deterministic) and the median over repeats of each percentile (with the min..max
spread); once more with the viper kernels off (plain twins), for their share.  Then the bench CLI
gives the real-time factor, `hil_bench.rtf` its CPU time split (firmware / twins / world / CAN
log / twin timing / glue, `bench_split`), and the wall-clock jitter of a --realtime run under load (one busy
loop per CPU), with the hypervisor's steal time during it.  Writes bench/results.json and prints
a table.  Method and interpretation: docs/performance.md.
"""
import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MPY = os.path.join(ROOT, ".venv", "bin", "micropython")
SCRIPT = "tests/firmware/perf_tick.py"
HEAP = "64M"   # unix port heap for the timing runs (per-tick sample arrays)
BG_HEAP = "2M"  # unix port heap for the background / heap figures

# docs/performance.md "From the unix port to a board": how much slower the same bytecode runs
# on each board than on the unix port on this machine class.
BOARD_FACTORS = {
    "pybv11_stm32f405_168mhz": 130,
    "rp2040_133mhz": 200,
    "stm32h743_480mhz": 40,
}
VIPER_FACTOR_M4 = 250
BUDGET_US = 1000
LOAD_PROCS = os.cpu_count() or 2     # background load during the real-time run
LOAD_LOOP = "while True: pass"
TARGET_PYBV11_US = 500


def _pin():
    if shutil.which("taskset") and (os.cpu_count() or 1) > 1:
        return ["taskset", "-c", "1"]
    return []


def run_perf(runtime, mode, *args, heap=HEAP):
    if runtime == "micropython-unix":
        cmd = _pin() + [MPY, "-X", "heapsize=" + heap, SCRIPT, mode] + [str(x) for x in args]
    else:
        cmd = _pin() + [sys.executable, SCRIPT, mode] + [str(x) for x in args]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError("%s %s failed:\n%s%s" % (runtime, mode, r.stdout, r.stderr))
    for line in r.stdout.splitlines():
        if line.startswith("PERF "):
            return json.loads(line[5:])
    raise RuntimeError("no PERF line from %s %s:\n%s" % (runtime, mode, r.stdout))


def _agg(per_repeat, key):
    """Median over repeats of each percentile of per_repeat[i][key], with the min..max spread."""
    out = {}
    for q in ("p50", "p90", "p99", "max", "mean"):
        vals = [r[key][q] for r in per_repeat]
        out[q] = round(statistics.median(vals), 3)
        out[q + "_range"] = [round(min(vals), 3), round(max(vals), 3)]
    out["repeats"] = len(per_repeat)
    return out


def _rounded(d):
    return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in d.items()}


def _stack(res, with_fw):
    d = res["drivers"] if with_fw else res["loopback"]
    out = {"ticks": d["ticks"], "repeats": d["repeats"],
           "all_states_visited": d.get("all_states_visited"), "visited": d.get("visited")}
    keys = ("firmware_us", "raw_us", "stub_us") if with_fw else ("raw_us",)
    for k in keys:
        out[k + "_median_over_repeats"] = _agg(d["per_repeat"], k)
        out[k + "_per_tick_min"] = _rounded(d["per_tick_min"][k])
    if with_fw:
        out["misc_pystone_us_per_repeat"] = [r.get("misc_pystone_us") for r in d["per_repeat"]]
    return out


def tick_figures(repeats):
    unix = run_perf("micropython-unix", "ticks", repeats)
    # the same with the viper kernels off (plain twins only, as on the WebAssembly port)
    plain = run_perf("micropython-unix", "ticks", max(1, min(repeats, 3)), "plain")
    cpy = run_perf("cpython", "ticks", max(1, min(repeats, 3)))
    res = {
        "method": "docs/performance.md 'Method': per repeat nearest-rank percentiles of every "
                  "Loop.tick() of the default session; *_median_over_repeats = median of each "
                  "percentile over the repeats; *_per_tick_min = percentiles of the per-tick "
                  "minimum over the repeats (deterministic session: tick k without preemption); "
                  "firmware = raw - stubs' share (cost model)",
        "micropython_unix": {
            "drivers": _stack(unix, True),
            "loopback": _stack(unix, False),
            "stub_costs_ns": unix["stub_costs_ns"],
            "kernels": unix["drivers"]["kernels"],
        },
        "micropython_unix_plain": {
            "drivers": _stack(plain, True),
            "note": "viper kernels off (firmware/kernels.py plain twins), same session",
        },
        "cpython": {
            "drivers": _stack(cpy, True),
            "loopback": _stack(cpy, False),
            "stub_costs_ns": cpy["stub_costs_ns"],
            "version": cpy["runtime"],
        },
    }
    calibration = {
        "benchmark": "misc_pystone (tests/firmware/perf_tick.py): 200000 iterations of small-int "
                     "arithmetic, attribute get/set, a method call, array('i') indexing; the "
                     "minimum of 5 runs",
        "micropython_unix_us": unix["calibration"]["misc_pystone_us"],
        "micropython_unix_us_all": unix["calibration"]["misc_pystone_us_all"],
        "cpython_us": cpy["calibration"]["misc_pystone_us"],
        "machine": platform.processor() or platform.machine(),
        "cpu_model": _cpu_model(),
        "cpus": os.cpu_count(),
        "pinned": "taskset -c 1" if _pin() else "no",
        "loadavg_at_start": _loadavg(),
    }
    return res, calibration


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


MCU_JSON = os.path.join(ROOT, "bench", "mcu.json")


def mcu_estimate(p99_us, viper_us=0.0, mcu_json=MCU_JSON):
    """Board tick estimates.  Primary: the Cortex-M measurement of `make mcu-bench`
    (bench/mcu.json: instructions per tick on the emulated M4/M7 x calibrated cycles per
    instruction); the unix-port factors stay as a labelled cross-check."""
    out = {"cross_check_unix_factors": unix_factor_estimate(p99_us, viper_us)}
    try:
        with open(mcu_json) as f:
            mcu = json.load(f)
    except (OSError, ValueError):
        out["basis"] = ("no bench/mcu.json (run make mcu-bench): only the unix-port factor "
                        "cross-check is available")
        out["target"] = out["cross_check_unix_factors"]["target"]
        return out
    out["basis"] = ("make mcu-bench (%s, %s): instructions per tick on the emulated Cortex-M x "
                    "cycles per instruction calibrated with upstream perf_bench against published "
                    "board runs (docs/performance.md §9)" % (os.path.relpath(mcu_json, ROOT),
                                                              mcu.get("generated_at")))
    for key, e in mcu.get("estimates", {}).items():
        if "firmware_us" not in e:
            continue
        out[key] = {"title": e["title"], "cycles_per_instruction": e["cycles_per_instruction"],
                    "tick_p50_us": e["firmware_us"]["p50"], "tick_p99_us": e["firmware_us"]["p99"],
                    "tick_max_us": e["firmware_us"]["max"],
                    "budget_share": e["firmware_budget_share"]["p99"],
                    "ticks_within_1ms": e["ticks_within_1ms"]}
    pyb = out.get("stm32f405_168")
    if pyb:
        out["target"] = {"board": "stm32f405_168", "tick_p99_us_max": TARGET_PYBV11_US,
                         "met": pyb["tick_p99_us"] <= TARGET_PYBV11_US,
                         "source": "bench/mcu.json"}
    else:
        out["target"] = out["cross_check_unix_factors"]["target"]
    return out


def unix_factor_estimate(p99_us, viper_us=0.0):
    """Cross-check only: the bytecode part of the unix p99 times the board's bytecode factor,
    the time inside viper kernels (viper_us per tick, measured) times the viper factor."""
    byte_us = max(0.0, p99_us - viper_us)
    out = {"basis": "unix-port p99 of the drivers-stack firmware share (per-tick minimum over "
                    "repeats) = %.2f us, of which %.2f us in viper kernels; bytecode part times "
                    "the board factors of docs/performance.md, the viper part times %dx (M4 "
                    "figure, used for every board: conservative)" % (p99_us, viper_us,
                                                                     VIPER_FACTOR_M4)}
    for board, k in BOARD_FACTORS.items():
        est = byte_us * k + viper_us * VIPER_FACTOR_M4
        out[board] = {"factor": k, "tick_p99_us": round(est, 1),
                      "budget_share": round(est / BUDGET_US, 3)}
    pyb = out["pybv11_stm32f405_168mhz"]["tick_p99_us"]
    out["target"] = {"board": "pybv11_stm32f405_168mhz", "tick_p99_us_max": TARGET_PYBV11_US,
                     "unix_p99_us_needed": round(TARGET_PYBV11_US / BOARD_FACTORS[
                         "pybv11_stm32f405_168mhz"], 2),
                     "met": pyb <= TARGET_PYBV11_US}
    return out


def bench_cli(realtime_s):
    """The bench's own figures via its CLI (hil_bench run), or None with the reason."""
    res = {"realtime_factor": None, "realtime_jitter_us": None, "reason": None}
    try:
        h = subprocess.run([sys.executable, "-m", "hil_bench", "run", "--help"], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        res["reason"] = "bench CLI not runnable: %s" % e
        return res
    if h.returncode != 0:
        res["reason"] = "bench CLI not available: %s" % (h.stderr.strip().splitlines() or ["?"])[-1]
        return res
    with tempfile.TemporaryDirectory() as tmp:
        d1 = os.path.join(tmp, "dynamic")
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "hil_bench", "run", "--plant", "dynamic",
                            "--out", d1, "--quiet"], cwd=ROOT, capture_output=True, text=True,
                           timeout=1800)
        wall = time.monotonic() - t0
        rep = _report(d1)
        if rep is None:
            res["reason"] = "bench run failed (rc %d): %s" % (r.returncode, _tail(r))
            return res
        res["realtime_factor"] = rep.get("realtime_factor")
        res["time_split_s"] = rep.get("time_split_s")
        res["dynamic_run_wall_s"] = round(wall, 1)
        res["dynamic_run_rc"] = r.returncode
        res["dynamic_sim_s"] = rep.get("sim_s")
        res["dynamic_expectations"] = rep.get("expectations")
        res["dynamic_deadline"] = rep.get("deadline")
        res["split"] = rtf_split(tmp)
        if realtime_s <= 0:
            res["reason"] = "real-time run skipped (--realtime-s 0)"
            return res
        d2 = os.path.join(tmp, "realtime")
        cmd = [sys.executable, "-m", "hil_bench", "run", "--realtime", "--duration",
               str(realtime_s), "--out", d2, "--quiet"]
        # "with other load present" (issue 7): one busy-loop process per CPU, at normal
        # priority, for the whole real-time run
        load = [subprocess.Popen([sys.executable, "-c", LOAD_LOOP]) for _ in range(LOAD_PROCS)]
        steal0 = _steal_ms()
        try:
            r = subprocess.run(_pin() + cmd, cwd=ROOT, capture_output=True, text=True,
                               timeout=realtime_s * 5 + 600)
        finally:
            for p in load:
                p.kill()
                p.wait()
        steal1 = _steal_ms()
        rep = _report(d2)
        if rep is None:
            res["reason"] = "real-time bench run failed (rc %d): %s" % (r.returncode, _tail(r))
            return res
        dl = rep.get("deadline", {})
        jit = dl.get("jitter_us", {})
        ticks = max(1, rep.get("ticks") or 1)
        res["realtime_jitter_us"] = {"p50": jit.get("p50"), "p99": jit.get("p99"),
                                     "max": jit.get("max"),
                                     "overrun_rate": dl.get("overrun_rate"),
                                     "late_start_rate": round(dl.get("late_starts", 0) / ticks, 5),
                                     "duration_s": realtime_s, "sim_s": rep.get("sim_s"),
                                     "rt_policy": rep.get("rt_policy"),
                                     "late_starts": dl.get("late_starts"),
                                     "host_steal_ms": (None if steal0 is None or steal1 is None
                                                       else steal1 - steal0),
                                     "load": "%d busy-loop processes (SCHED_OTHER) during the run"
                                             % LOAD_PROCS,
                                     "run_rc": r.returncode}
        if not jit:
            res["reason"] = "report.json of the --realtime run has no deadline.jitter_us"
        res["realtime_deadline"] = dl
    return res


def rtf_split(tmp, extra=()):
    """The bench's CPU time split firmware / twins / world / ... of the default scenario, from
    `python -m hil_bench.rtf` (a sampling profiler, docs/performance.md §5.1): shares of one run,
    which a loaded machine does not skew the way it skews wall or CPU time."""
    path = os.path.join(tmp, "rtf.json")
    r = subprocess.run([sys.executable, "-m", "hil_bench.rtf", "--top", "5", "--json", path]
                       + list(extra), cwd=ROOT, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0 or not os.path.exists(path):
        return {"error": "hil_bench.rtf failed (rc %d): %s" % (r.returncode, _tail(r))}
    with open(path) as f:
        sp = json.load(f)
    return {k: sp.get(k) for k in ("bench_realtime_factor", "cpu_realtime_factor", "share",
                                   "us_per_tick", "mujoco_us_per_tick", "floor_us_per_tick",
                                   "cpu_realtime_factor_ceiling", "hottest")}


def _split_lines(sp):
    sp = sp or {}
    if sp.get("share"):
        return ["bench split (CPU-time samples, hil_bench.rtf): %s; MuJoCo %s us/tick; floor "
                "firmware + MuJoCo %s us/tick -> cpu_realtime_factor at most %s"
                % (", ".join("%s %.1f %%" % (k, 100 * v) for k, v in sp["share"].items()),
                   sp.get("mujoco_us_per_tick"), sp.get("floor_us_per_tick"),
                   sp.get("cpu_realtime_factor_ceiling"))]
    if sp.get("error"):
        return ["bench split: %s" % sp["error"]]
    return []


def _steal_ms():
    """CPU time the hypervisor gave to others while this VM wanted it (/proc/stat 'steal',
    all CPUs), in ms; None where there is no such counter.  A real-time tick that starts late
    with no cause inside the bench lines up with it."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) * 1000 // os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _report(d):
    p = os.path.join(d, "report.json")
    if not os.path.exists(p):
        return None
    with open(p) as f:
        return json.load(f)


def _tail(r):
    lines = (r.stderr or r.stdout or "").strip().splitlines()
    return lines[-1] if lines else "(no output)"


def table(results):
    u = results["tick_us"]["micropython_unix"]
    c = results["tick_us"]["cpython"]
    rows = [("figure (us)", "p50", "p99", "max", "p99 median/repeats")]

    def row(name, st, key):
        m = st[key + "_per_tick_min"]
        r = st[key + "_median_over_repeats"]
        rows.append((name, "%.2f" % m["p50"], "%.2f" % m["p99"], "%.2f" % m["max"],
                     "%.2f [%.2f..%.2f]" % (r["p99"], r["p99_range"][0], r["p99_range"][1])))

    row("tick unix    drivers, firmware share", u["drivers"], "firmware_us")
    row("tick unix    drivers, raw (with stubs)", u["drivers"], "raw_us")
    row("tick unix    stubs' share (cost model)", u["drivers"], "stub_us")
    row("tick unix    drivers, viper kernels off", results["tick_us"]["micropython_unix_plain"][
        "drivers"], "firmware_us")
    row("tick unix    loopback stack", u["loopback"], "raw_us")
    row("tick cpython drivers, firmware share", c["drivers"], "firmware_us")
    row("tick cpython loopback stack", c["loopback"], "raw_us")
    w = max(len(r[0]) for r in rows)
    lines = ["%-*s %10s %10s %10s   %s" % (w, *r) for r in rows]
    lines.insert(1, "(p50/p99/max of the per-tick minimum over %d repeats; last column: median "
                    "of the per-repeat p99 [range])" % u["drivers"]["repeats"])
    for rt, rr in (("unix", u), ("cpython", c)):
        for stack in ("drivers", "loopback"):
            if not rr[stack]["all_states_visited"]:
                lines.append("WARNING: %s %s session visited only states 0x%03x (not all twelve): "
                             "its figures are not the default scenario's"
                             % (rt, stack, rr[stack]["visited"] or 0))
    cal = results["calibration"]
    lines.append("calibration: misc_pystone %.0f us on the unix port (%s), %.0f us on CPython"
                 % (cal["micropython_unix_us"], cal["cpu_model"], cal["cpython_us"]))
    k = u["kernels"]
    if k.get("have_viper"):
        lines.append("viper kernels: %.2f us per tick inside them (%s ns per call; calls per tick %s)"
                     % (k["viper_us_per_tick"], k["per_call_ns"],
                        {n: round(v, 2) for n, v in k["calls_per_tick"].items()}))
    est = results["mcu_estimate_us"]
    lines.append("mcu_estimate basis: %s" % est["basis"])
    for board, e in est.items():
        if isinstance(e, dict) and "cycles_per_instruction" in e:
            lines.append("mcu_estimate %-16s CPI %.2f  p99 %9.1f us  = %5.1f x the 1 ms budget"
                         % (board, e["cycles_per_instruction"], e["tick_p99_us"], e["budget_share"]))
    for board, e in est["cross_check_unix_factors"].items():
        if isinstance(e, dict) and "factor" in e:
            lines.append("cross-check (unix-port factor) %-26s x%-4d p99 %9.1f us  = %5.1f x budget"
                         % (board, e["factor"], e["tick_p99_us"], e["budget_share"]))
    t = est["target"]
    lines.append("target PYBv1.1 p99 <= %d us (%s): %s"
                 % (t["tick_p99_us_max"], t.get("source", "unix-port factor"),
                    "met" if t["met"] else "NOT met"))
    b = results["background_us"]
    lines.append("background_us: worst call %d us (session), %d us (bring-up) [per-call minimum over "
                 "%d repeats; single run: %d / %d us]; gait.build %d us, stage_params %d us"
                 % (b["worst_background_us"], b["worst_background_boot_us"], b["repeats"],
                    b["worst_background_us_single_run"], b["worst_background_boot_us_single_run"],
                    b["gait_build_us"], b["stage_params_us"]))
    lines.append("alloc_bytes_per_tick %s (%d ticks under heap_lock); heap: live high-water %d B, "
                 "gc.mem_alloc high-water %d B (garbage included), heap %d B"
                 % (results["alloc_bytes_per_tick"], b["ticks_under_heap_lock"],
                    b["heap_live_peak_bytes"], b["heap_peak_abs_bytes"], b["heap_total_bytes"]))
    lines.append("bench_realtime_factor %s; realtime_jitter_us %s%s"
                 % (results["bench_realtime_factor"], results["realtime_jitter_us"],
                    "" if not results["bench_reason"] else "  (%s)" % results["bench_reason"]))
    lines.extend(_split_lines(results.get("bench_split")))
    prof = results["profile"]["stages"]
    lines.append("profile (unix, firmware share, us per tick, mean):")
    for name in sorted(prof, key=lambda k: k):
        lines.append("  %-24s %7.2f  (raw %7.2f, %.2f calls)" % (
            name, prof[name]["firmware_us_per_tick"], prof[name]["raw_us_per_tick"],
            prof[name]["calls_per_tick"]))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hil_bench.perf", description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5,
                    help="session repeats for the tick figures (unix port; CPython: up to 3)")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results.json"))
    ap.add_argument("--no-bench", action="store_true", help="skip the hil_bench CLI runs")
    ap.add_argument("--realtime-s", type=int, default=60, help="duration of the --realtime run")
    a = ap.parse_args(argv)
    if not os.path.exists(MPY):
        print("MicroPython unix port not found at %s (make setup)" % MPY, file=sys.stderr)
        return 2
    t0 = time.monotonic()
    ticks, calibration = tick_figures(a.repeats)
    prof = run_perf("micropython-unix", "profile")
    # a 2 MiB heap (the smallest the script's own per-call arrays fit in): garbage collections
    # cost what they would with a heap of that size, not of the 64 MiB timing heap
    bg = run_perf("micropython-unix", "background", heap=BG_HEAP)["background"]
    p99 = ticks["micropython_unix"]["drivers"]["firmware_us_per_tick_min"]["p99"]
    viper_us = ticks["micropython_unix"]["kernels"].get("viper_us_per_tick", 0.0)
    if a.no_bench:
        bench = {"realtime_factor": None, "realtime_jitter_us": None,
                 "reason": "skipped (--no-bench)"}
    else:
        bench = bench_cli(a.realtime_s)
    results = {
        "generated_by": "python -m hil_bench.perf",
        "generated_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "tick_us": ticks,
        "calibration": calibration,
        "mcu_estimate_us": mcu_estimate(p99, viper_us),
        "background_us": bg,
        "alloc_bytes_per_tick": bg["alloc_bytes_per_tick"],
        "heap_peak_bytes": bg["heap_live_peak_bytes"],
        "profile": prof["profile"],
        "bench_realtime_factor": bench.get("realtime_factor"),
        "bench_split": bench.get("split"),
        "realtime_jitter_us": bench.get("realtime_jitter_us"),
        "bench_reason": bench.get("reason"),
        "bench": bench,
        "elapsed_s": round(time.monotonic() - t0, 1),
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(results, f, indent=2, sort_keys=True)
    print(table(results))
    print("wrote %s" % a.out)
    ok = results["alloc_bytes_per_tick"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
