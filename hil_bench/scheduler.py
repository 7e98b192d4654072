"""The bench's 1 kHz scheduler: it owns time.

Virtual time (default): ticks run back to back as fast as the host allows; simulated time
advances exactly 1 ms per tick, so a run is deterministic for a given seed.
Real time (`realtime=True`): tick k starts at t0 + k ms of the wall clock (a sleep until a
little before the deadline, then a short spin); the start jitter is measured.

Either way each tick's *firmware* time is measured: the time of the firmware's tick() minus
the time spent inside simulated devices during that tick (the buses add that up in
`TwinClock`), and counted against the 1 ms budget.  Both are read from ONE clock, the
scheduler's (`TwinClock.now` is set to it when a run starts): in virtual time the CPU time of
this thread (a shared machine preempting the bench is not the firmware's cost), in real time
wall time, because there the deadline is the wall clock's.  (Subtracting wall-clock twin time
from CPU time made the firmware share fall towards 0 on a loaded host: issue 12.)

In virtual time the overruns are host CPU time of CPython running the firmware, which still
varies with the host (caches, frequency, other tenants): reported (`deadline.overruns`, with
`deadline.clock`), and a scenario's `max_overruns` is a warning there, not a verdict
(hil_bench/run.py).  The firmware's deterministic cost is its instruction count on the
emulated Cortex-M (`make mcu-bench`, docs/performance.md §9).

CPython's cyclic garbage collector is switched off during a run and called every
GC_EVERY_TICKS ticks in the background slot: its pauses (tens of ms with MuJoCo and cantools
objects around) belong to the host, not to the firmware, whose tick allocates nothing on
MicroPython (`make alloc-check`).
"""

import gc
import os
import time

import numpy as np

GC_EVERY_TICKS = 1000  # the host's garbage collector runs in the background slot, see run()
RT_PRIORITY = 50       # SCHED_FIFO priority of a --realtime run (1..99; above every normal task)


class TwinClock:
    """Accumulates wall time spent inside device twins, so it can be excluded from firmware time.

    The buses time their calls into it (hil_bench/buses.py `_peripheral`, written out there for
    speed); other code uses `with clock:`.  `depth` > 0 while the clock runs: nested entries
    count once."""

    def __init__(self, now=time.perf_counter_ns):
        self.ns = 0
        self.depth = 0
        self._t0 = 0
        self.now = now      # the clock (ns); Scheduler.run() sets it to its firmware clock

    def __enter__(self):
        if self.depth == 0:
            self._t0 = self.now()
        self.depth += 1
        return self

    def __exit__(self, *exc):
        self.depth -= 1
        if self.depth == 0:
            self.ns += self.now() - self._t0
        return False


class TickStats:
    """Per-tick firmware time and start jitter, kept in preallocated numpy arrays."""

    def __init__(self, capacity, budget_us):
        self.budget_us = budget_us
        # filled, not np.zeros: touching every page now keeps page faults out of the ticks
        self.fw_us = np.full(capacity, 0.0, dtype=np.float32)
        self.jitter_us = np.full(capacity, 0.0, dtype=np.float32)
        self.n = 0
        self.overruns = 0
        self.late_starts = 0

    def add(self, fw_us, jitter_us=0.0):
        if self.n >= len(self.fw_us):
            self.fw_us = np.concatenate([self.fw_us, np.zeros_like(self.fw_us)])
            self.jitter_us = np.concatenate([self.jitter_us, np.zeros_like(self.jitter_us)])
        self.fw_us[self.n] = fw_us
        self.jitter_us[self.n] = jitter_us
        self.n += 1
        if fw_us > self.budget_us:
            self.overruns += 1

    def summary(self, realtime):
        fw = self.fw_us[: self.n]
        out = {
            "budget_us": self.budget_us,
            "overruns": int(self.overruns),
            "overrun_rate": float(self.overruns / self.n) if self.n else 0.0,
            "firmware_us": _percentiles(fw),
            "worst_tick": int(np.argmax(fw)) + 1 if len(fw) else 0,
        }
        if realtime:
            j = self.jitter_us[: self.n]
            out["jitter_us"] = _percentiles(j)
            out["late_starts"] = int(self.late_starts)
        return out


def _percentiles(a):
    if len(a) == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "max": round(float(np.max(a)), 2),
    }


def enter_realtime_policy(priority=RT_PRIORITY):
    """Real time on a shared host: ask Linux for SCHED_FIFO at `priority`, so ordinary processes
    (other people's jobs on this 2-core machine) cannot delay a tick start; a FIFO task that
    sleeps most of each period leaves them the rest.  Also lock the process's memory (mlockall)
    so no page fault lands in a tick.  Returns a description of what was granted; without the
    privilege (CAP_SYS_NICE) it stays SCHED_OTHER and says so."""
    got = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        got.append("SCHED_FIFO %d" % priority)
    except (AttributeError, OSError) as e:
        got.append("SCHED_OTHER (SCHED_FIFO refused: %s)" % getattr(e, "strerror", e))
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(3) == 0:          # MCL_CURRENT | MCL_FUTURE
            got.append("mlockall")
        else:
            got.append("no mlockall (errno %d)" % ctypes.get_errno())
    except (OSError, AttributeError):
        got.append("no mlockall")
    return ", ".join(got)


def leave_realtime_policy():
    """Back to SCHED_OTHER and unlocked memory after a real-time run."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        import ctypes

        ctypes.CDLL(None).munlockall()
    except (OSError, AttributeError):
        pass


class Scheduler:
    """Runs `firmware_tick()` at 1 kHz against `world_step(dt_s)` (plant + device time).

    Order inside one period: world_step advances the plant and twins by 1 ms (sensor values
    for this tick), then the firmware tick runs (reads sensors through the twins, commands
    actuators), then `after_tick()` (bench bookkeeping).  `background()` runs after each tick
    in virtual time and in the idle part of the period in real time, like a main loop.
    """

    PERIOD_S = 0.001
    SPIN_S = 0.0004  # real time: sleep until this long before the deadline, then spin (a VM
    #                  wakes a sleeping SCHED_FIFO thread up to ~300 us late: measured, issue 7)

    def __init__(self, firmware_tick, world_step, background=None, after_tick=None,
                 twin_clock=None, realtime=False, budget_us=1000.0, capacity=120_000):
        self.firmware_tick = firmware_tick
        self.world_step = world_step
        self.background = background
        self.after_tick = after_tick
        self.twin_clock = twin_clock or TwinClock()
        self.realtime = realtime
        self.stats = TickStats(capacity, budget_us)
        self.ticks = 0
        self.sim_s = 0.0
        self.wall_s = 0.0
        self.split_ns = {"firmware": 0, "twins": 0, "world": 0, "background": 0}
        self.rt_policy = None      # real time: the scheduling policy obtained (summary)

    def run(self, n_ticks, stop=None, progress=None, progress_every=5000):
        """Run up to n_ticks; `stop()` returning True ends early.  Returns ticks run."""
        perf = time.perf_counter_ns
        fw_clock = perf if self.realtime else time.thread_time_ns
        clock = self.twin_clock
        clock.now = fw_clock      # twin time in the firmware's clock: one clock
        split = self.split_ns
        gc_was = gc.isenabled()
        gc.disable()
        if self.realtime:
            self.rt_policy = enter_realtime_policy()
        wall0 = perf()
        start_ns = wall0
        period_ns = int(self.PERIOD_S * 1e9)
        for k in range(n_ticks):
            jitter_us = 0.0
            if self.realtime:
                deadline = start_ns + k * period_ns
                now = perf()
                slack = deadline - now
                if slack > self.SPIN_S * 1e9:
                    time.sleep((slack - self.SPIN_S * 1e9) / 1e9)
                while perf() < deadline:
                    pass
                jitter_us = (perf() - deadline) / 1000.0
                if jitter_us > self.stats.budget_us:
                    self.stats.late_starts += 1
            t0 = perf()
            self.world_step(self.PERIOD_S)
            t1 = perf()
            twins_before = clock.ns
            c1 = fw_clock()
            self.firmware_tick()
            c2 = fw_clock()
            twin_ns = clock.ns - twins_before
            fw_ns = max(0, (c2 - c1) - twin_ns)
            self.stats.add(fw_ns / 1000.0, jitter_us)
            split["world"] += t1 - t0
            split["firmware"] += fw_ns
            split["twins"] += twin_ns
            if self.after_tick is not None:
                self.after_tick()
            if self.background is not None or self.ticks % GC_EVERY_TICKS == 0:
                t3 = perf()
                if self.background is not None:
                    self.background()
                if self.ticks % GC_EVERY_TICKS == 0:
                    gc.collect(1)
                split["background"] += perf() - t3
            self.ticks += 1
            self.sim_s = self.ticks * self.PERIOD_S
            if progress is not None and self.ticks % progress_every == 0:
                progress(self)
            if stop is not None and stop():
                break
        self.wall_s += (perf() - wall0) / 1e9
        if self.realtime:
            leave_realtime_policy()
        if gc_was:
            gc.enable()
        return self.ticks

    def summary(self):
        out = {
            "ticks": self.ticks,
            "sim_s": round(self.sim_s, 3),
            "wall_s": round(self.wall_s, 3),
            "realtime_factor": round(self.sim_s / self.wall_s, 2) if self.wall_s > 0 else 0.0,
            "deadline": dict(self.stats.summary(self.realtime),
                             clock="wall" if self.realtime else "thread_cpu"),
            "time_split_s": {k: round(v / 1e9, 3) for k, v in self.split_ns.items()},
        }
        if self.realtime:
            out["rt_policy"] = self.rt_policy
        return out
