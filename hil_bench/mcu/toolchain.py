"""The emulated-MCU toolchain, installed by the project (issue 12 deliverable 1).

    python -m hil_bench.mcu setup        # idempotent; what `make mcu-bench` and the tests call

1. Debian packages qemu-system-arm, gcc-arm-none-eabi, libnewlib-arm-none-eabi: installed with
   apt-get when missing and running as root; otherwise the exact command is printed and the MCU
   targets are skipped (Missing is raised with that one line).
2. MicroPython source at the pinned commit: MICROPY_SRC=DIR, else the vendored tarball
   (../shared/vendor/micropython-*.tar.xz next to the checkout, or /work/shared/vendor/), else a
   git clone of the commit.  Unpacked once into .tools/mcu/src.
3. mpy-cross and one firmware image per board variant, built once into .tools/mcu/.  A variant
   is rebuilt when its board definition (hil_bench/mcu/boards/NAME/mpconfigboard.mk) or its
   make variables change (the stamp holds their hash).  A "-FROZEN" variant has firmware/
   frozen into the ELF (FROZEN_MANIFEST: bytecode, qstrs and constants in flash, the way a
   PYBv1.1 build freezes its modules); it is also rebuilt when a firmware/ source changes, and
   its ROMFS image leaves firmware/ out (image.py) so the guest imports the frozen one.
"""
import glob
import hashlib
import os
import pathlib
import shutil
import subprocess
import sys
import time

COMMIT = "1c3c201149f37fe8d81246191b3127bb198d6306"
REPO_URL = "https://github.com/micropython/micropython.git"
APT_PACKAGES = ("qemu-system-arm", "gcc-arm-none-eabi", "libnewlib-arm-none-eabi")
APT_COMMAND = "apt-get install -y --no-install-recommends " + " ".join(APT_PACKAGES)
TOOLS = ("qemu-system-arm", "arm-none-eabi-gcc")

ROOT = pathlib.Path(__file__).resolve().parents[2]
BOARDS_DIR = pathlib.Path(__file__).resolve().parent / "boards"
CACHE = ROOT / ".tools" / "mcu"

# Board variants: (board definition, extra make variables).  "-3M" variants keep the VM and CPU
# of their board but a 3 MiB heap: the timing runs keep 33 k per-tick samples and the whole stub
# stack in the guest, which a board-sized heap cannot hold (the heap run uses the board size).
VARIANTS = {
    "PYBV11": ("PHOENIX_PYBV11", ()),
    "PYBV11-3M": ("PHOENIX_PYBV11", ("MICROPY_HEAP_SIZE=3145728",)),
    "PYBV11-FROZEN": ("PHOENIX_PYBV11", ()),
    # the board's heap plus STAND_IN_ALLOWANCE for the stand-ins (stub chips, scripted pilot),
    # which do not fit beside the firmware in 97 KiB; heap_session.py allowance= takes it off
    "PYBV11-FROZEN-SI": ("PHOENIX_PYBV11", ("MICROPY_HEAP_SIZE=%d" % (99328 + 32768),)),
    "PYBV11-FROZEN-3M": ("PHOENIX_PYBV11", ("MICROPY_HEAP_SIZE=3145728",)),
    "H743": ("PHOENIX_H743", ()),
    "H743-3M": ("PHOENIX_H743", ("MICROPY_HEAP_SIZE=3145728",)),
}
STAND_IN_ALLOWANCE = 32768
# QEMU machine and ROMFS load address per board definition (as in its mpconfigboard.mk)
MACHINES = {"PHOENIX_PYBV11": ("mps2-an386", 0x21000000), "PHOENIX_H743": ("mps2-an500", 0x60C00000)}
MARCH = {"PHOENIX_PYBV11": "armv7emsp", "PHOENIX_H743": "armv7emdp"}




def is_frozen(variant):
    """Variants whose ELF carries firmware/ as frozen bytecode (docs/performance.md §9.2)."""
    return "-FROZEN" in variant


# What a frozen variant freezes: the firmware, and the bench's stand-ins (stub chips, scripted
# pilot), so that the stand-ins' code is not in the heap either: on the board-sized heap they
# must fit beside the firmware, whose share is what is measured (heap_session.py).
FROZEN_PACKAGES = ("firmware", "hil_bench/stand_ins")


def frozen_sources(root=ROOT):
    """The sources a frozen variant freezes (their bytes go into its stamp)."""
    out = [root / "hil_bench" / "__init__.py"]
    for pkg in FROZEN_PACKAGES:
        out += [p for p in (root / pkg).rglob("*.py") if "__pycache__" not in p.parts]
    return sorted(out)


def frozen_manifest(out, root=ROOT):
    """A manifest freezing FROZEN_PACKAGES (MicroPython's manifest.py format)."""
    man = out.parent / (out.name + "-manifest.py")
    lines = ["module(%r, base_path=%r)" % ("hil_bench/__init__.py", str(root))]
    lines += ["package(%r, base_path=%r)" % (pkg, str(root)) for pkg in FROZEN_PACKAGES]
    # the viper kernels frozen as native code (flash, not heap), as `phoenix fw build` does
    from host_tools import fw
    native = fw.write_native_kernels(out.parent / (out.name + "-native"), root / "firmware")
    lines.append("module(%r, base_path=%r)" % (fw.NATIVE_KERNELS, str(native)))
    man.write_text("\n".join(lines) + "\n")
    return man


def empty_mpy_lib():
    """The build insists on a micropython-lib checkout (MPY_LIB_DIR with a README.md) even when
    the manifest require()s nothing from it, as ours does: an empty stand-in."""
    d = CACHE / "mpy-lib-none"
    d.mkdir(parents=True, exist_ok=True)
    (d / "README.md").write_text("empty: the Phoenix manifests use no micropython-lib package\n")
    return d


class Missing(Exception):
    """The toolchain is not there and cannot be installed here: the one-line reason."""


def log(msg):
    print("mcu: " + msg, file=sys.stderr, flush=True)


def _run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        raise RuntimeError("%s failed (exit %d):\n%s%s" % (" ".join(map(str, cmd)), r.returncode,
                                                          r.stdout[-3000:], r.stderr[-3000:]))
    return r


def ensure_packages():
    """The Debian packages: present, installed now (root), or Missing with the command."""
    if all(shutil.which(t) for t in TOOLS):
        return
    is_root = hasattr(os, "geteuid") and os.geteuid() == 0
    if not is_root or not shutil.which("apt-get"):
        raise Missing("emulated-MCU tests skipped: qemu-system-arm / arm-none-eabi-gcc missing; "
                      "install with: sudo " + APT_COMMAND)
    t0 = time.time()
    log("installing " + " ".join(APT_PACKAGES))
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    _run(["apt-get", "update", "-qq"], env=env)
    _run(APT_COMMAND.split(), env=env)
    log("packages installed in %.0f s" % (time.time() - t0))


def _tarball():
    pats = [str(ROOT.parent / "shared" / "vendor" / "micropython-*.tar.xz"),
            "/work/shared/vendor/micropython-*.tar.xz"]
    for p in pats:
        hits = sorted(glob.glob(p))
        if hits:
            return pathlib.Path(hits[-1])
    return None


def source_dir():
    """The MicroPython tree: MICROPY_SRC, else .tools/mcu/src unpacked from the tarball or cloned."""
    env = os.environ.get("MICROPY_SRC")
    if env:
        p = pathlib.Path(env).resolve()
        if not (p / "ports" / "qemu" / "Makefile").exists():
            raise Missing("MICROPY_SRC=%s is not a MicroPython tree (no ports/qemu/Makefile)" % env)
        return p
    dst = CACHE / "src"
    if (dst / ".stamp").exists():
        return dst
    if dst.exists():
        shutil.rmtree(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tb = _tarball()
    if tb is not None:
        log("unpacking %s" % tb)
        tmp = CACHE / "src.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        _run(["tar", "-xJf", str(tb), "-C", str(tmp)])
        inner = [d for d in tmp.iterdir() if d.is_dir()]
        (inner[0] if len(inner) == 1 else tmp).rename(dst)
        shutil.rmtree(tmp, ignore_errors=True)
    elif shutil.which("git"):
        log("cloning %s at %s" % (REPO_URL, COMMIT[:10]))
        try:
            _run(["git", "clone", "--filter=blob:none", "--no-checkout", REPO_URL, str(dst)], timeout=900)
            _run(["git", "-C", str(dst), "checkout", "-q", COMMIT])
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            shutil.rmtree(dst, ignore_errors=True)
            raise Missing("no MicroPython source: no vendored tarball and git clone failed (%s)"
                          % str(e).splitlines()[0])
    else:
        raise Missing("no MicroPython source: set MICROPY_SRC=DIR or provide "
                      "../shared/vendor/micropython-*.tar.xz")
    (dst / ".stamp").write_text(COMMIT + "\n")
    return dst


def _jobs():
    return str(max(1, min(4, os.cpu_count() or 1)))


def mpy_cross(src=None):
    """Path of the mpy-cross built from the pinned source (same bytecode version as the guest)."""
    src = src or source_dir()
    exe = src / "mpy-cross" / "build" / "mpy-cross"
    if not exe.exists():
        t0 = time.time()
        log("building mpy-cross")
        _run(["make", "-C", str(src / "mpy-cross"), "-j", _jobs()])
        log("mpy-cross built in %.0f s" % (time.time() - t0))
    return exe


def firmware(variant, src=None):
    """Path of the firmware ELF of a board variant, built if missing or out of date."""
    board, extra = VARIANTS[variant]
    src = src or source_dir()
    bdir = BOARDS_DIR / board
    out = CACHE / ("build-" + variant)
    elf = out / "firmware.elf"
    h = hashlib.sha256((bdir / "mpconfigboard.mk").read_bytes() + repr(extra).encode()
                       + str(src).encode())
    if is_frozen(variant):
        for p in frozen_sources():
            h.update(str(p.relative_to(ROOT)).encode() + b"\0" + p.read_bytes())
    key = h.hexdigest()
    stamp = out / ".stamp"
    if elf.exists() and stamp.exists() and stamp.read_text() == key:
        return elf
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.time()
    log("building the qemu port for %s" % variant)
    # FROZEN_MANIFEST= : the firmware comes in the ROMFS image, not frozen (docs/deploy.md);
    # a -FROZEN variant freezes firmware/ instead
    frozen = []
    if is_frozen(variant):
        frozen = ["FROZEN_MANIFEST=" + str(frozen_manifest(out)),
                  "MPY_LIB_DIR=" + str(empty_mpy_lib())]
    _run(["make", "-C", str(src / "ports" / "qemu"), "-j", _jobs(), "BOARD=" + board,
          "BOARD_DIR=" + str(bdir), "BUILD=" + str(out)] + (frozen or ["FROZEN_MANIFEST="])
         + list(extra))
    stamp.write_text(key)
    log("%s built in %.0f s" % (variant, time.time() - t0))
    return elf


def setup(variants=None):
    """Everything the MCU targets need; raises Missing with a one-line reason if impossible."""
    ensure_packages()
    src = source_dir()
    mpy_cross(src)
    for v in (variants or [v for v in VARIANTS if not is_frozen(v)]):
        firmware(v, src)
    return src


def available():
    """(True, "") when the MCU targets can run here, else (False, reason)."""
    try:
        setup()
    except Missing as e:
        return False, str(e)
    return True, ""
