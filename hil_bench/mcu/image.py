"""The ROMFS image a guest boots with: the firmware as a board receives it (docs/deploy.md §6).

Every module is compiled on the host by the mpy-cross of the pinned MicroPython source, with the
board's -march (as `phoenix fw build --arch` does), and packed with mpremote's ROMFS builder.
The guest mounts the image on /rom and imports the .mpy files in place: their bytecode is
executed from the image (ROM), it is not copied into the heap, and nothing is compiled from
source on the device (the viper kernels excepted: firmware/kernels.py compiles them at import,
by design, on every board).

Contents: firmware/ (the product), hil_bench/stand_ins/ (the scripted pilot, loopback hardware
and the chip stubs: the stub stack of `make bench` / `make alloc-check`) and the guest-side
scripts of tests/firmware/ (perf_tick, alloc_check, session_digest, mcu_*).
"""
import hashlib
import os
import pathlib
import shutil
import subprocess

from hil_bench.mcu import toolchain as T

# (directory relative to the checkout, recurse, file filter)
CONTENTS = (
    ("firmware", True, None),
    ("hil_bench", False, ("__init__.py",)),
    ("hil_bench/stand_ins", True, None),
    ("tests/firmware", False, ("perf_tick.py", "alloc_check.py", "session_digest.py", "board_boot.py",
                               "tick_digest.py", "heap_session.py", "sup_cases.py",
                               "enc_cases.py", "glue_cases.py", "gate_cases.py", "stp_cases.py",
                               "imu_cases.py", "lcg.py")),
)


def sources(root=T.ROOT, frozen=False):
    """The files of the image; frozen=True: without what a -FROZEN variant has in its ELF
    (toolchain.FROZEN_PACKAGES; /rom comes before the frozen modules on sys.path)."""
    out = []
    for rel, recurse, only in CONTENTS:
        if frozen and (rel in T.FROZEN_PACKAGES or rel == "hil_bench"):
            continue
        d = root / rel
        files = d.rglob("*.py") if recurse else d.glob("*.py")
        for p in sorted(files):
            if "__pycache__" in p.parts:
                continue
            if only is not None and p.name not in only:
                continue
            out.append(p.relative_to(root))
    return sorted(out)


def build(board, root=T.ROOT, frozen=False):
    """Path of the firmware ROMFS image for a board definition (rebuilt when a source changed);
    frozen=True: the image of a -FROZEN variant (no firmware/ in it)."""
    return _pack(board, "romfs-" + board + ("-nofw" if frozen else ""),
                 [(rel, (root / rel).read_bytes()) for rel in sources(root, frozen)])


def build_calibration(board):
    """The calibration image: upstream's perf_bench benchmarks as cal/*.mpy (hil_bench/mcu/calib)."""
    from hil_bench.mcu import calib

    files = [(pathlib.Path("cal") / (name + ".py"), text.encode())
             for name, text in sorted(calib.sources().items())]
    return _pack(board, "calib-" + board, files)


def _pack(board, name, files):
    """Compile (relative path, source bytes) pairs with the pinned mpy-cross for the board's
    architecture and pack the .mpy files into .tools/mcu/NAME.img."""
    from mpremote.romfs import make_romfs   # pinned in requirements.txt

    exe = T.mpy_cross()
    h = hashlib.sha256(T.MARCH[board].encode() + str(exe).encode())
    for rel, data in files:
        h.update(rel.as_posix().encode() + b"\0" + data)
    key = h.hexdigest()
    img = T.CACHE / (name + ".img")
    stamp = img.with_suffix(".key")
    if img.exists() and stamp.exists() and stamp.read_text() == key:
        return img
    stage = T.CACHE / ("%s.%d" % (name, os.getpid()))   # concurrent builders: own dirs
    shutil.rmtree(stage, ignore_errors=True)
    for rel, data in files:
        source = stage / "src" / rel
        source.parent.mkdir(parents=True, exist_ok=True)
        source.write_bytes(data)
        target = stage / "rom" / rel.with_suffix(".mpy")
        target.parent.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([str(exe), "-march=" + T.MARCH[board], "-s", rel.as_posix(),
                            "-o", str(target), str(source)], capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError("mpy-cross %s: %s" % (rel, (r.stderr or r.stdout).strip()))
    data = _quiet(make_romfs, str(stage / "rom"), mpy_cross=False)
    shutil.rmtree(stage, ignore_errors=True)
    tmp = img.with_suffix(".%d" % os.getpid())
    tmp.write_bytes(data)
    os.replace(tmp, img)            # atomic: a guest starting now sees the old or the new image
    stamp.write_text(key)
    return img


def _quiet(fn, *a, **kw):
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        return fn(*a, **kw)
