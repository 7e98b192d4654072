"""The same scripted session gives byte-identical per-tick outputs on all three runtimes."""
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCRIPT = "tests/firmware/session_digest.py"
MPY = os.path.join(ROOT, ".venv", "bin", "micropython")
WASM = os.path.join(ROOT, ".tools", "wasm", "node_modules", "@micropython",
                    "micropython-webassembly-pyscript", "micropython.mjs")


def _run(cmd):
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout
    return r.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def cpython_digest():
    return _run([sys.executable, SCRIPT])


def test_cpython_session_visits_all_states(cpython_digest):
    fields = dict(kv.split("=") for kv in cpython_digest.split()[1:])
    assert fields["visited"] == "0xfff"
    assert int(fields["ticks"]) >= 20000
    assert int(fields["steps"]) >= 11


@pytest.mark.skipif(not os.path.exists(MPY), reason="MicroPython unix port not installed (make setup)")
def test_unix_port_matches_cpython(cpython_digest):
    assert _run([MPY, SCRIPT]) == cpython_digest


@pytest.mark.skipif(not (os.path.exists(WASM) and shutil.which("node")), reason="WebAssembly port not installed (make setup)")
def test_wasm_port_matches_cpython(cpython_digest):
    assert _run(["node", "tools/mpy_wasm.mjs", SCRIPT]) == cpython_digest


# ---------------------------------------------------------------- the fourth runtime: a Cortex-M
# The MicroPython qemu port on an emulated Cortex-M4F with the PYBv1.1's VM options
# (hil_bench/mcu/boards/PHOENIX_PYBV11), the firmware as .mpy in a ROMFS image (docs/deploy.md
# s.5).  Loopback: 14000 ticks, through the first step into continuous walking (the first
# step starts near tick 11500); drivers: bring-up and the start of the session.  Every tick under
# heap_lock(); the running digest at every 500th tick must equal CPython's.
DIGEST = "tests/firmware/tick_digest.py"
MCU_RUNS = (("loopback", 14000), ("drivers", 3000))


@pytest.fixture(scope="module")
def mcu():
    from hil_bench.mcu import toolchain

    try:
        toolchain.setup(["PYBV11-3M"])
    except toolchain.Missing as e:
        if os.environ.get("PHOENIX_REQUIRE_MCU"):   # .ci/run: these tests run on CI
            pytest.fail(str(e))
        print("\n*** " + str(e) + " ***")
        pytest.skip(str(e))
    return toolchain


def _digest_fields(line):
    assert line.startswith("digest "), line
    return dict(kv.split("=", 1) for kv in line.split()[1:])


@pytest.mark.parametrize("stack,ticks", MCU_RUNS)
def test_cortex_m_matches_cpython_under_heap_lock(mcu, stack, ticks):
    from concurrent.futures import ThreadPoolExecutor
    from hil_bench.mcu import guest

    with ThreadPoolExecutor(1) as pool:   # CPython's reference while the guest runs
        ref = pool.submit(_run, [sys.executable, DIGEST, stack, str(ticks)])
        out, secs = guest.run_module("PYBV11-3M", "tests.firmware.tick_digest",
                                     (stack, str(ticks)), timeout=300)
        ref = ref.result()
    line = [ln for ln in out.splitlines() if ln.startswith("digest ")]
    assert line, out
    got = _digest_fields(line[-1])
    want = _digest_fields(ref)
    assert got["alloc_bytes"] == "0", out
    assert int(got["locked"]) >= 2000
    assert got["at"] == want["at"]                    # every 500-tick range equal
    assert got == want
    if stack == "loopback":
        assert int(got["steps"]) >= 1                 # walking, not just standing up
