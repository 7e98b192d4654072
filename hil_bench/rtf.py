"""`python -m hil_bench.rtf`: the bench's real-time factor and where its CPU time goes.

    python -m hil_bench.rtf [--scenario FILE] [--seed N] [--plant dynamic|ideal] [--no-can-log]
                            [--sample-us US] [--top N] [--no-sample] [--json FILE]

Runs one scenario (default: the default scenario, dynamic plant, with the can.asc recording,
i.e. what `python -m hil_bench run` does) in this process and reports:

* ``bench_realtime_factor``: simulated seconds per wall second of the scheduler loop (what
  report.json calls ``realtime_factor``), and ``cpu_realtime_factor``: simulated seconds per CPU
  second of this process over the same loop.  The machine is shared: the CPU figure is the one
  that does not move with the neighbours' load (wall time counts their time slices too).
* the split by part, from a statistical profiler on CPU time (``ITIMER_PROF``: a sample every
  ``--sample-us`` of this process's CPU time, whatever the load): each sample goes to the
  innermost frame of bench or firmware code on the stack, so time in C (MuJoCo, numpy, struct)
  and in libraries counts for the code that called it.  Parts:

  - firmware: ``firmware/`` (runs unchanged under CPython by rule, DESIGN.md);
  - twins: the device twins ``hil_bench/devices``, the bus look-alikes ``hil_bench/buses.py``
    and the CAN hub ``hil_bench/can_network.py`` (its recorder is counted apart);
  - world: the plant ``hil_bench/plant`` (MuJoCo step, pilot model);
  - can_log: the can.asc recorder (``CanRecorder`` and python-can's ASC writer);
  - twin_timing: the accounting that subtracts twin time from the firmware's tick
    (``buses._peripheral``, ``scheduler.TwinClock``);
  - glue: the scheduler, ``bench.py``, metrics, the scenario runner, everything else.

  and the hottest functions of each part (self samples).  The sampler costs a few per cent,
  spread over all parts; the split is a share, so it does not depend on it.

docs/performance.md §5.1 has the figures and how to read them.
"""
import argparse
import collections
import json
import os
import signal
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DEFAULT_SCENARIO = os.path.join(HERE, "scenarios", "default.toml")
PARTS = ("firmware", "twins", "world", "can_log", "twin_timing", "glue")

_FW = os.path.join(ROOT, "firmware") + os.sep
_HB = HERE + os.sep
_TIMING = {("buses.py", "call"), ("scheduler.py", "__enter__"), ("scheduler.py", "__exit__")}


def _part(code):
    """The part a code object belongs to, or None for code outside the project (stdlib,
    site-packages: their time goes to the caller)."""
    f = code.co_filename
    if f.startswith(_FW):
        return "firmware"
    if not f.startswith(_HB):
        return None
    rel = f[len(_HB):]
    base = os.path.basename(rel)
    if base == "rtf.py":
        return None      # this module's wrappers (mj_step): their time is their caller's
    if (base, code.co_name) in _TIMING:
        return "twin_timing"
    if rel.startswith("devices" + os.sep) or base == "buses.py":
        return "twins"
    if base == "can_network.py":
        qual = getattr(code, "co_qualname", code.co_name)     # 3.11+: drain's comprehension too
        return "can_log" if qual.startswith("CanRecorder.") or code.co_name in (
            "drain", "flush", "__call__") else "twins"
    if rel.startswith("plant" + os.sep):
        return "world"
    return "glue"


class Sampler:
    """CPU-time sampling profiler (SIGPROF).  Per sample: the part and function of the innermost
    project frame.  Only the main thread's Python frames are seen (the bench has no other)."""

    def __init__(self, interval_s):
        self.interval_s = interval_s
        self.parts = collections.Counter()
        self.funcs = collections.Counter()
        self.n = 0
        self._cache = {}

    def _handler(self, signum, frame):
        self.n += 1
        cache = self._cache
        while frame is not None:
            code = frame.f_code
            hit = cache.get(code, False)
            if hit is False:
                p = _part(code)
                hit = None if p is None else (p, "%s:%s" % (os.path.relpath(
                    code.co_filename, ROOT), code.co_name))
                cache[code] = hit
            if hit is not None:
                self.parts[hit[0]] += 1
                self.funcs[hit] += 1
                return
            frame = frame.f_back
        self.parts["glue"] += 1

    def start(self):
        signal.signal(signal.SIGPROF, self._handler)
        signal.setitimer(signal.ITIMER_PROF, self.interval_s, self.interval_s)

    def stop(self):
        signal.setitimer(signal.ITIMER_PROF, 0, 0)
        signal.signal(signal.SIGPROF, signal.SIG_DFL)


def measure(scenario=DEFAULT_SCENARIO, seed=None, plant=None, can_log=True, sample_us=500,
            top=8, out=None, mujoco_timing=True):
    from hil_bench import scenario as S, run as R
    from hil_bench import scheduler as SCH

    sc = S.load(scenario)
    sampler = Sampler(sample_us / 1e6) if sample_us else None
    cpu = {}
    orig_run = SCH.Scheduler.run

    def timed_run(self, *a, **k):
        # the scheduler loop only: not the start-up, the report or the plots
        c0 = time.process_time()
        if sampler is not None:
            sampler.start()
        try:
            return orig_run(self, *a, **k)
        finally:
            if sampler is not None:
                sampler.stop()
            cpu["s"] = cpu.get("s", 0.0) + time.process_time() - c0

    SCH.Scheduler.run = timed_run
    # MuJoCo's own CPU time (the world's floor: the physics is not ours to make cheaper without
    # changing results): mj_step wrapped with the thread's CPU clock, 2 system calls per step
    mj = {"ns": 0, "calls": 0}
    mujoco = orig_step = None
    if mujoco_timing:
        try:
            import mujoco
        except ImportError:
            mujoco = None
    if mujoco is not None:
        orig_step = mujoco.mj_step
        cpu_ns = time.thread_time_ns

        def mj_step(*a, **k):
            t0 = cpu_ns()
            try:
                return orig_step(*a, **k)
            finally:
                mj["ns"] += cpu_ns() - t0
                mj["calls"] += 1
        mujoco.mj_step = mj_step
    try:
        with tempfile.TemporaryDirectory() as tmp:
            rep = R.run(sc, plant=plant, seed=seed, out=out or tmp, can_log=can_log, quiet=True,
                        plots=False)
    finally:
        SCH.Scheduler.run = orig_run
        if orig_step is not None:
            mujoco.mj_step = orig_step
    sim_s = rep["sim_s"]
    res = {
        "scenario": os.path.relpath(scenario, ROOT), "seed": rep.get("seed"),
        "plant": rep.get("plant"), "can_log": can_log,
        "sim_s": sim_s, "wall_s": rep["wall_s"], "cpu_s": round(cpu.get("s", 0.0), 3),
        "bench_realtime_factor": rep["realtime_factor"],
        "cpu_realtime_factor": round(sim_s / cpu["s"], 2) if cpu.get("s") else None,
        "cpu_us_per_tick": round(cpu.get("s", 0.0) / rep["ticks"] * 1e6, 1) if rep["ticks"] else None,
        "time_split_s": rep["time_split_s"],
        "firmware_tick_us": rep["deadline"]["firmware_us"],
    }
    if mj["calls"]:
        res["mujoco_us_per_tick"] = round(mj["ns"] / 1000.0 / rep["ticks"], 1)
    if sampler is not None and sampler.n:
        n = sampler.n
        per_tick = res["cpu_us_per_tick"] or 0.0
        res["samples"] = n
        res["share"] = {p: round(sampler.parts[p] / n, 4) for p in PARTS}
        res["us_per_tick"] = {p: round(sampler.parts[p] / n * per_tick, 1) for p in PARTS}
        hot = {}
        for (p, fn), c in sampler.funcs.most_common():
            lst = hot.setdefault(p, [])
            if len(lst) < top:
                lst.append([fn, round(c / n, 4)])
        res["hottest"] = hot
        # what no tuning of the simulation removes: the firmware (unchanged by rule) and the
        # MuJoCo step; the factor if everything else cost nothing
        floor = res["us_per_tick"]["firmware"] + res.get("mujoco_us_per_tick", 0.0)
        res["floor_us_per_tick"] = round(floor, 1)
        res["cpu_realtime_factor_ceiling"] = round(1000.0 / floor, 1) if floor else None
    return res


def text(res):
    lines = ["%s, seed %s, %s plant, can log %s: %.1f s simulated" % (
        res["scenario"], res["seed"], res["plant"], "on" if res["can_log"] else "off",
        res["sim_s"]),
        "bench_realtime_factor %.2f (wall %.1f s)   cpu_realtime_factor %.2f (CPU %.1f s, "
        "%.0f us per tick)" % (res["bench_realtime_factor"], res["wall_s"],
                               res["cpu_realtime_factor"] or 0, res["cpu_s"],
                               res["cpu_us_per_tick"] or 0)]
    if "mujoco_us_per_tick" in res:
        lines.append("MuJoCo mj_step: %.1f us CPU per tick (inside world)" % res["mujoco_us_per_tick"])
    if "floor_us_per_tick" in res:
        lines.append("floor (firmware + MuJoCo): %.1f us per tick -> cpu_realtime_factor at most "
                     "%.1f" % (res["floor_us_per_tick"], res["cpu_realtime_factor_ceiling"] or 0))
    if "share" in res:
        lines.append("%-12s %7s %10s   (CPU-time samples: %d)" % ("part", "share", "us/tick",
                                                                 res["samples"]))
        for p in PARTS:
            lines.append("%-12s %6.1f %% %10.1f" % (p, 100 * res["share"][p], res["us_per_tick"][p]))
        for p in PARTS:
            for fn, s in res["hottest"].get(p, []):
                lines.append("  %-11s %5.1f %%  %s" % (p, 100 * s, fn))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hil_bench.rtf",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="FILE")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--plant", choices=("dynamic", "ideal"), default=None)
    ap.add_argument("--no-can-log", dest="can_log", action="store_false")
    ap.add_argument("--sample-us", type=int, default=500,
                    help="CPU time between profiler samples (default 500 us)")
    ap.add_argument("--no-sample", action="store_true", help="no profiler: the factors only")
    ap.add_argument("--no-mujoco-timing", dest="mujoco_timing", action="store_false",
                    help="do not time MuJoCo's mj_step apart")
    ap.add_argument("--top", type=int, default=8, help="hottest functions listed per part")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the figures here")
    a = ap.parse_args(argv)
    res = measure(a.scenario, a.seed, a.plant, a.can_log, 0 if a.no_sample else a.sample_us,
                  a.top, mujoco_timing=a.mujoco_timing)
    print(text(res))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
