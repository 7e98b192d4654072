"""One emulated board: qemu-system-arm with the firmware image and the ROMFS, driven over its
UART through MicroPython's raw REPL (the protocol mpremote speaks).

`-icount shift=0` makes QEMU advance the guest's virtual clock by 1 ns per executed instruction
and run deterministically, so `time.ticks_us()` differences inside the guest are thousands of
instructions, identical from run to run and independent of the host's load.
"""
import os
import subprocess
import time

from hil_bench.mcu import image as I
from hil_bench.mcu import toolchain as T

RAW_PROMPT = b"raw REPL; CTRL-B to exit\r\n>"


class GuestError(RuntimeError):
    pass


def command(variant, romfs=None, elf=None):
    board = T.VARIANTS[variant][0]
    machine, romfs_addr = T.MACHINES[board]
    cmd = ["qemu-system-arm", "-machine", machine, "-nographic", "-monitor", "null",
           "-semihosting", "-icount", "shift=0", "-serial", "stdio",
           "-kernel", str(elf or T.firmware(variant))]
    if romfs is not None:
        cmd += ["-device", "loader,file=%s,addr=0x%08x,force-raw=on" % (romfs, romfs_addr)]
    return cmd


def run(variant, code, timeout=600, image=None, elf=None):
    """Boot a guest, execute `code` (a few lines: imports of .mpy modules from /rom) in the raw
    REPL and return (stdout text, host seconds).  Raises GuestError on a guest exception.
    image: the ROMFS image (default: the firmware image of the variant's board); elf: the
    firmware (default: the variant's, rebuilt if its board definition changed)."""
    board = T.VARIANTS[variant][0]
    img = image or I.build(board, frozen=T.is_frozen(variant))
    p = subprocess.Popen(command(variant, img, elf), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    t0 = time.time()
    try:
        p.stdin.write(b"\r\x03\x03\x01")
        p.stdin.flush()
        _read_until(p, RAW_PROMPT, t0, timeout)
        prelude = "import os\nos.chdir('/rom')\n"
        p.stdin.write((prelude + code).encode() + b"\x04")
        p.stdin.flush()
        ok = _read_until(p, b"OK", t0, timeout)
        out = _read_until(p, b"\x04", t0, timeout)[:-1]
        err = _read_until(p, b"\x04", t0, timeout)[:-1]
        secs = time.time() - t0
    finally:
        if p.poll() is None:
            try:
                p.stdin.write(b"\x02")
                p.stdin.close()
            except OSError:
                pass
            p.kill()
        p.wait()
    text = out.decode("utf-8", "replace").replace("\r\n", "\n")
    if err.strip():
        raise GuestError("guest %s: %s\n%s" % (variant, err.decode("utf-8", "replace").strip(),
                                               text[-2000:]))
    del ok
    return text, secs


def _read_until(p, marker, t0, timeout):
    """Bytes from the guest up to and including `marker`; what follows stays in p._pending."""
    fd = p.stdout.fileno()
    buf = getattr(p, "_pending", b"")
    while marker not in buf:
        if time.time() - t0 > timeout:
            raise GuestError("guest timed out after %.0f s waiting for %r; last output %r"
                             % (timeout, marker, buf[-300:]))
        chunk = os.read(fd, 65536)
        if not chunk:
            raise GuestError("qemu exited (rc %s): %r %s" % (p.poll(), buf[-300:],
                                                              p.stderr.read().decode()[-500:]))
        buf += chunk
    i = buf.index(marker) + len(marker)
    p._pending = buf[i:]
    return buf[:i]


def run_module(variant, module, argv=(), timeout=600, image=None, elf=None):
    """Import a guest-side script module (which runs on import, as perf_tick does) with sys.argv
    set; SystemExit is caught so a script's exit status comes back as a line 'EXIT n'."""
    args = ", ".join(repr(a) for a in (module,) + tuple(argv))
    code = ("import sys\nsys.argv.clear()\nsys.argv.extend([%s])\n"
            "try:\n    import %s\nexcept SystemExit as e:\n"
            "    print('EXIT', e.args[0] if e.args else 0)\n" % (args, module))
    return run(variant, code, timeout, image, elf)
