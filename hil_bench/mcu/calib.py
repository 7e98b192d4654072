"""Calibration: board cycles per emulated instruction, from upstream's tests/perf_bench.

Each benchmark of the pinned MicroPython source runs in the guest with the (N, M) of a published
run on a real board, compiled with mpy-cross as run-perfbench.py does for a board (the benchmark
file + perf_bench/benchrun.py + `bm_run(N, M)`).  In the guest 1 us = 1000 instructions, so

    cycles per instruction = published time (us) x clock (MHz) / emulated instructions

per benchmark; the median over a board's integer benchmarks is the factor the tick estimates use
(the tick is integer code).  Float benchmarks are not run: the Phoenix boards build
double-precision floats (boards/*/mpconfigboard.mk) while the published boards ran single
precision, so their instruction counts would not compare.

Published figures (microseconds, copied from the pull-request descriptions / comments):
"""
import statistics

from hil_bench.mcu import toolchain as T

INTEGER = ("bm_fannkuch", "bm_hexiom", "bm_nqueens", "bm_pidigits", "bm_wordcount", "core_locals",
           "misc_aes", "misc_pystone", "viper_call0", "viper_call1a", "viper_call1b",
           "viper_call1c", "viper_call2a", "viper_call2b")

PUBLISHED = {
    "stm32g474_170": {
        "board": "NUCLEO-G474RE (STM32G474, Cortex-M4F @170 MHz, FLASH_LATENCY_4)",
        "mhz": 170, "n": 170, "m": 128, "emulated_on": "PYBV11-3M",
        "source": "github.com/micropython/micropython pull 18073 (2025-09-15), after-g4.txt",
        "us": {"bm_fannkuch": 92167.25, "bm_hexiom": 240444.75, "bm_nqueens": 272933.75,
               "bm_pidigits": 102616.38, "bm_wordcount": 189437.38, "core_locals": 218089.62},
    },
    "stm32f401_84": {
        "board": "NUCLEO-F401RE (STM32F401, Cortex-M4F @84 MHz, FLASH_LATENCY_2)",
        "mhz": 84, "n": 84, "m": 80, "emulated_on": "PYBV11-3M",
        "source": "github.com/micropython/micropython pull 18069 (2025-09-14), after.txt",
        "us": {"bm_fannkuch": 131239.62, "bm_nqueens": 375490.00, "bm_pidigits": 58055.50,
               "bm_wordcount": 274736.62},
    },
    "stm32f405_168": {
        "board": "PYBv1.0 (STM32F405, Cortex-M4F @168 MHz), 2019 VM",
        "mhz": 168, "n": 100, "m": 100, "emulated_on": "PYBV11-3M",
        "source": "github.com/micropython/micropython pull 4858 (comment 2019-06-19)",
        "us": {"bm_fannkuch": 82412.38, "bm_hexiom": 291988.25, "bm_pidigits": 104099.38,
               "misc_aes": 95260.00, "misc_pystone": 162376.12, "viper_call0": 52008.62,
               "viper_call1a": 54509.75, "viper_call1b": 68981.25, "viper_call1c": 68263.50,
               "viper_call2a": 55939.00, "viper_call2b": 79516.88},
    },
    "stm32f722_120": {
        "board": "PYBD_SF2 (STM32F722, Cortex-M7 @120 MHz), 2019 VM",
        "mhz": 120, "n": 100, "m": 100, "emulated_on": "H743-3M",
        "source": "github.com/micropython/micropython pull 4858 (comment 2019-06-19)",
        "us": {"bm_fannkuch": 74981.88, "bm_hexiom": 255539.00},
    },
}


def module_name(bench, n, m):
    return "cal_%s_%d_%d" % (bench, n, m)


def sources(src=None):
    """{module name: source text} for every (benchmark, N, M) to run."""
    src = src or T.source_dir()
    pb = src / "tests" / "perf_bench"
    runner = (pb / "benchrun.py").read_text()
    out = {}
    for ref in PUBLISHED.values():
        for bench in ref["us"]:
            text = (pb / (bench + ".py")).read_text()
            out[module_name(bench, ref["n"], ref["m"])] = (
                text + "\n" + runner + "\nbm_run(%d, %d)\n" % (ref["n"], ref["m"]))
    return out


# The clock check: an inline-assembler loop of exactly 2 instructions per pass (subs, bne);
# n passes must read as 2n ns on the guest's ticks_us if 1 us is 1000 executed instructions.
CLOCK_CHECK = """import time, micropython
@micropython.asm_thumb
def _spin(r0):
    label(loop)
    sub(r0, r0, 1)
    bne(loop)
t0 = time.ticks_us()
_spin(%d)
print('CLOCK', time.ticks_diff(time.ticks_us(), t0))
"""
CLOCK_PASSES = 5000000


def guest_code(variant):
    """Raw-REPL code: the clock check, then this variant's calibration modules in turn."""
    lines = [CLOCK_CHECK % CLOCK_PASSES, "import gc"]
    for key, ref in PUBLISHED.items():
        if ref["emulated_on"] != variant:
            continue
        for bench in ref["us"]:
            mod = module_name(bench, ref["n"], ref["m"])
            lines.append("gc.collect()")
            lines.append("print('CAL %s', end=' ')" % mod)
            lines.append("import cal.%s" % mod)
    return "\n".join(lines) + "\n"


def parse(text):
    """{module: emulated instructions} from the guest's 'CAL module time norm result' lines."""
    got = {}
    for line in text.splitlines():
        if line.startswith("CLOCK "):
            got["clock_check"] = {"passes": CLOCK_PASSES, "expected_instructions": 2 * CLOCK_PASSES,
                                  "measured_us": int(line.split()[1]),
                                  "measured_instructions": int(line.split()[1]) * 1000}
        if line.startswith("CAL "):
            parts = line.split()
            us = int(parts[2])
            if us > 0:
                got[parts[1]] = us * 1000
    return got


def factors(by_variant):
    """Per published board: per-benchmark cycles per instruction and the median over the
    bytecode integer benchmarks (viper_call* are reported, not in the median: the tick is
    bytecode but for three small kernels).  by_variant: {variant: parse() of its run}."""
    res = {}
    for key, ref in PUBLISHED.items():
        rows = {}
        instructions = by_variant.get(ref["emulated_on"], {})
        for bench, us in ref["us"].items():
            ins = instructions.get(module_name(bench, ref["n"], ref["m"]))
            if not ins:
                continue
            rows[bench] = {"published_us": us, "emulated_instructions": ins,
                           "cycles_per_instruction": round(us * ref["mhz"] / ins, 3)}
        cpis = [r["cycles_per_instruction"] for b, r in rows.items()
                if b in INTEGER and not b.startswith("viper")]
        res[key] = {"board": ref["board"], "mhz": ref["mhz"], "n": ref["n"], "m": ref["m"],
                    "source": ref["source"], "emulated_on": ref["emulated_on"],
                    "benchmarks": rows,
                    "cpi_median": round(statistics.median(cpis), 3) if cpis else None,
                    "cpi_min": min(cpis) if cpis else None, "cpi_max": max(cpis) if cpis else None}
    return res
