"""`phoenix fw build` and `phoenix fw inspect`.

build    compiles every firmware/**/*.py with the real MicroPython compiler (mpy-cross) into
         .mpy files that keep the package layout (dist/firmware/control/fsm.mpy ...), so
         `mpremote cp -r dist/firmware :` installs a package the board imports as `firmware.*`;
         it also writes dist/manifest.py for freezing the package into a board build (MicroPython
         "manifest files": include() the port's manifest, package("firmware", base_path=...)).
         See docs/deploy.md.
inspect  reads a firmware ELF with pyelftools: section sizes, flash and static-RAM use against a
         board's budget, the MicroPython version string and the frozen module names.

Sizes follow GNU size(1)'s Berkeley convention, so the numbers can be checked with `size -B`:
text = allocated read-only sections (code and constants, in flash), data = allocated writable
sections with contents (in RAM, their initial values also in flash), bss = allocated NOBITS
sections (RAM only).  Flash use = text + data; static RAM use = data + bss (the MicroPython GC
heap is usually a static array in .bss, so it is included).
"""
import os
import pathlib
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

from host_tools.errors import UsageError, progress

ARCHES = ("x86", "x64", "armv6", "armv6m", "armv7m", "armv7em", "armv7emsp", "armv7emdp",
          "xtensa", "xtensawin", "rv32imc", "rv64imc", "host", "debug")  # mpy-cross -march

# Board budgets.  Sources: NXP LPC1768 (mbed-ce MCU info page: 512 KiB flash; RAM = 32 KiB main
# SRAM + 16 KiB AHBSRAM0 + 16 KiB AHBSRAM1, banks not contiguous) and ST RM0090 s.2 (STM32F405:
# 1 MiB flash, SRAM1 112 KiB + SRAM2 16 KiB contiguous at 0x20000000, 64 KiB CCM data RAM at
# 0x10000000 reachable by the CPU only).  Regions: (name, start, size); the first RAM region is
# where a default linker script puts .data/.bss.
KIB = 1024
BOARDS = {
    "lpc1768": {
        "title": "NXP LPC1768 (Cortex-M3)",
        "arch": "armv7m",
        "flash": [("flash", 0x00000000, 512 * KIB)],
        "ram": [("main SRAM", 0x10000000, 32 * KIB), ("AHB SRAM0", 0x2007C000, 16 * KIB),
                ("AHB SRAM1", 0x20080000, 16 * KIB)],
    },
    "pyboard-f405": {
        "title": "pyboard v1.1, STM32F405RG (Cortex-M4F)",
        "arch": "armv7emsp",
        "flash": [("flash", 0x08000000, 1024 * KIB)],
        "ram": [("SRAM1+SRAM2", 0x20000000, 128 * KIB), ("CCM", 0x10000000, 64 * KIB)],
    },
}


# --- build --------------------------------------------------------------------------------------

def firmware_dir():
    import firmware
    return pathlib.Path(firmware.__file__).resolve().parent


def mpy_cross_command():
    """The mpy-cross to run: the venv's executable next to this Python, one on PATH, or the
    mpy_cross package via `python -m mpy_cross`."""
    here = pathlib.Path(sys.executable).parent / "mpy-cross"
    if here.exists():
        return [str(here)]
    found = shutil.which("mpy-cross")
    if found:
        return [found]
    try:
        import mpy_cross  # noqa: F401
    except ImportError:
        raise UsageError("mpy-cross not found: pip install mpy-cross (into the project venv)")
    return [sys.executable, "-m", "mpy_cross"]


def mpy_cross_version(cmd):
    try:
        out = subprocess.run(cmd + ["--version"], capture_output=True, text=True, timeout=30)
    except OSError as e:
        raise UsageError("cannot run mpy-cross (%s): %s" % (" ".join(cmd), e))
    return (out.stdout or out.stderr).strip()


def sources(src):
    """Every .py below src (the firmware package), sorted, as paths relative to src.parent."""
    src = pathlib.Path(src)
    files = sorted(p for p in src.rglob("*.py") if "__pycache__" not in p.parts)
    return [p.relative_to(src.parent) for p in files]


NATIVE_KERNELS = "firmware/kernels_native.py"   # frozen name of the kernels as native code


def native_kernels_source(src=None):
    """The module a frozen board build carries as firmware.kernels_native: firmware/kernels.py's
    viper source as real @micropython.viper functions.  Frozen with the port's -march, the
    kernels are native code in flash; compiled at import (firmware/kernels.py exec) they take
    ~20 KB of the board's heap (docs/performance.md 10.8).  It is generated, never part of
    firmware/: a file with @micropython.viper compiles only with mpy-cross -march, and the
    firmware stays one architecture-independent bytecode image."""
    path = pathlib.Path(src or firmware_dir()) / "kernels.py"
    text = path.read_text()
    start = text.index('_VIPER_SOURCE = """') + len('_VIPER_SOURCE = """')
    body = text[start:text.index('"""', start)]
    return "\n".join([
        "# Generated from firmware/kernels.py _VIPER_SOURCE by host_tools/fw.py (do not edit):",
        "# the tick's viper kernels, frozen as native code (docs/deploy.md).",
        "import micropython",
        "from array import array",
        "",
        "from firmware.fixed import ATAN_TAB",
        "",
        "_ATAN_TAB = array(\"i\", ATAN_TAB)   # the one CORDIC table, as a buffer for ptr32",
        body,
    ])


def write_native_kernels(out_dir, src=None):
    """Write out_dir/native/firmware/kernels_native.py; returns the base path for the manifest."""
    base = pathlib.Path(out_dir) / "native"
    target = base / NATIVE_KERNELS
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(native_kernels_source(src))
    return base


def manifest_text(src, out_dir):
    """manifest.py for a board build: the port's own frozen modules plus the firmware package,
    frozen from source so the board build's own mpy-cross (matching its bytecode version)
    compiles it."""
    root = pathlib.Path(src).resolve().parent
    out = pathlib.Path(out_dir).resolve()
    # relative (the usual dist/ inside the checkout: the pair can move together), else absolute
    base = os.path.relpath(root, out) if out.is_relative_to(root) else str(root)
    return "\n".join([
        "# Freeze the Phoenix firmware into a MicroPython board build (generated by phoenix fw",
        "# build; see docs/deploy.md).  Use it as the board's manifest:",
        "#     make -C ports/stm32 BOARD=PYBV11 FROZEN_MANIFEST=%s/manifest.py"
        % pathlib.Path(out_dir).resolve(),
        "# Relative paths are resolved against this file's directory.",
        "",
        "# keep the port's default frozen modules (asyncio, ...)",
        'include("$(PORT_DIR)/boards/manifest.py")',
        "",
        "# the firmware package: firmware/**/*.py, imported as firmware.*",
        'package("firmware", base_path=%r)' % base,
        "",
        "# the viper kernels as native code in flash (generated beside this file by phoenix fw",
        "# build; the board's mpy-cross -march compiles them): firmware/kernels.py imports them",
        "# instead of compiling its viper source into the heap",
        'module(%r, base_path="native")' % NATIVE_KERNELS,
        "",
    ])


def build(src, out_dir, arch, opt=None, log=progress):
    """Compile every firmware source into out_dir/firmware/... .mpy; write out_dir/manifest.py.
    Returns [(relative .py, source bytes, .mpy bytes)]."""
    src = pathlib.Path(src)
    out_dir = pathlib.Path(out_dir)
    if not (src / "__init__.py").exists():
        raise UsageError("%s is not the firmware package (no __init__.py)" % src)
    cmd = mpy_cross_command()
    files = sources(src)

    def compile_one(rel):
        target = out_dir / rel.with_suffix(".mpy")
        target.parent.mkdir(parents=True, exist_ok=True)
        argv = cmd + ["-march=" + arch, "-s", rel.as_posix(), "-o", str(target)]
        if opt is not None:
            argv.append("-O%d" % opt)
        argv.append(str(src.parent / rel))
        return rel, target, subprocess.run(argv, capture_output=True, text=True)

    results = []
    failures = []
    # one mpy-cross process per file, a few at a time (each is a short-lived process)
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 2)) as pool:
        for i, (rel, target, r) in enumerate(pool.map(compile_one, files)):
            if r.returncode != 0:
                msg = (r.stderr or r.stdout).strip().splitlines()
                failures.append("%s: %s" % (rel.as_posix(), msg[-1] if msg else "mpy-cross failed"))
                log("[%d/%d] %s FAILED" % (i + 1, len(files), rel.as_posix()))
                continue
            size = target.stat().st_size
            results.append((rel, (src.parent / rel).stat().st_size, size))
            log("[%d/%d] %s -> %s (%d B)" % (i + 1, len(files), rel.as_posix(),
                                             target.relative_to(out_dir).as_posix(), size))
    if failures:
        raise UsageError("mpy-cross failed on %d file(s): %s" % (len(failures),
                                                                 "; ".join(failures)))
    write_native_kernels(out_dir, src)
    (out_dir / "manifest.py").write_text(manifest_text(src, out_dir))
    return results


def cmd_build(args):
    src = pathlib.Path(args.src) if args.src else firmware_dir()
    results = build(src, args.out, args.arch, args.opt)
    ver = mpy_cross_version(mpy_cross_command())
    print("%-40s %9s %9s" % ("module", "source B", ".mpy B"))
    for rel, s, m in results:
        print("%-40s %9d %9d" % (rel.with_suffix(".mpy").as_posix(), s, m))
    total_s = sum(r[1] for r in results)
    total_m = sum(r[2] for r in results)
    print("%-40s %9d %9d" % ("total (%d modules)" % len(results), total_s, total_m))
    print("compiled with %s, -march=%s; manifest: %s"
          % (ver, args.arch, pathlib.Path(args.out) / "manifest.py"))
    return 0


# --- inspect ------------------------------------------------------------------------------------

def _open_elf(path):
    try:
        from elftools.elf.elffile import ELFFile
        from elftools.common.exceptions import ELFError
    except ImportError:
        raise UsageError("pyelftools is not installed (pip install pyelftools)")
    try:
        f = open(path, "rb")
    except OSError as e:
        raise UsageError("cannot read %s: %s" % (path, e.strerror or e))
    try:
        return ELFFile(f)
    except ELFError as e:
        f.close()
        raise UsageError("%s: not an ELF file (%s)" % (path, e))


def _flags(sec):
    from elftools.elf.constants import SH_FLAGS
    fl = sec["sh_flags"]
    return bool(fl & SH_FLAGS.SHF_ALLOC), bool(fl & SH_FLAGS.SHF_WRITE)


def section_table(elf):
    """[(name, kind, address, size)] of allocated sections; kind in text/data/bss."""
    out = []
    for sec in elf.iter_sections():
        alloc, write = _flags(sec)
        if not alloc or sec["sh_size"] == 0:
            continue
        if sec["sh_type"] == "SHT_NOBITS":
            kind = "bss"
        elif write:
            kind = "data"
        else:
            kind = "text"
        out.append((sec.name, kind, sec["sh_addr"], sec["sh_size"]))
    return out


def berkeley_sizes(sections):
    totals = {"text": 0, "data": 0, "bss": 0}
    for _name, kind, _addr, size in sections:
        totals[kind] += size
    return totals


_VERSION_RE = re.compile(rb"MicroPython (?:v\d+\.\d+[^\s;\x00]*|[0-9a-f]{7,40}[^\s;\x00]*)"
                         rb" on \d{4}-\d{2}-\d{2}[^\x00]*")


def micropython_version(elf):
    """The banner "MicroPython v1.22.0 on 2024-01-05; ..." (or a git hash instead of a tag for
    development builds) from the read-only data, or None."""
    for sec in _readonly_sections(elf):
        m = _VERSION_RE.search(sec.data())
        if m:
            return m.group(0).decode("ascii", "replace").strip()
    return None


def _readonly_sections(elf):
    rodata = []
    other = []
    for sec in elf.iter_sections():
        alloc, write = _flags(sec)
        if alloc and not write and sec["sh_type"] == "SHT_PROGBITS":
            (rodata if sec.name.startswith(".rodata") else other).append(sec)
    return rodata + other


def _symbol(elf, name):
    for secname in (".symtab", ".dynsym"):
        tab = elf.get_section_by_name(secname)
        if tab is None:
            continue
        syms = tab.get_symbol_by_name(name)
        if syms:
            return syms[0]
    return None


def _read_at(elf, addr, size):
    for sec in elf.iter_sections():
        if sec["sh_type"] == "SHT_NOBITS" or not _flags(sec)[0]:
            continue
        start = sec["sh_addr"]
        if start <= addr and addr + size <= start + sec["sh_size"]:
            data = sec.data()
            return data[addr - start:addr - start + size]
    return None


def frozen_modules(elf):
    """(names, source): the frozen module names from the mp_frozen_names symbol (NUL-separated
    names, MicroPython py/frozenmod.c), else from frozen_module_<name> symbols, else ([], None)."""
    sym = _symbol(elf, "mp_frozen_names")
    if sym is not None and sym["st_size"]:
        data = _read_at(elf, sym["st_value"], sym["st_size"])
        if data is not None:
            names = [n.decode("utf-8", "replace") for n in data.split(b"\x00") if n]
            return names, "mp_frozen_names"
    names = []
    for secname in (".symtab", ".dynsym"):
        tab = elf.get_section_by_name(secname)
        if tab is None:
            continue
        for s in tab.iter_symbols():
            if s.name.startswith("frozen_module_"):
                names.append(s.name[len("frozen_module_"):])
        if names:
            return sorted(set(names)), "frozen_module_* symbols"
    return [], None


def region_use(sections, board):
    """Per-region bytes for a target ELF whose addresses fall in the board's memory map:
    {region name: used}.  Flash holds text and the load image of data; RAM regions hold data
    and bss at their run addresses."""
    use = {}
    for name, _s, _z in board["flash"] + board["ram"]:
        use[name] = 0
    unplaced = 0
    for _n, kind, addr, size in sections:
        placed = False
        regions = board["flash"] if kind == "text" else board["ram"]
        for rname, start, rsize in regions:
            if start <= addr < start + rsize:
                use[rname] += size
                placed = True
                break
        if not placed:
            unplaced += size
        if kind == "data":
            use[board["flash"][0][0]] += size  # initial values are copied from flash at boot
    return use, unplaced


def inspect(path, board_name=None):
    """A dict report of one ELF (see cmd_inspect for the printed form)."""
    elf = _open_elf(path)
    try:
        sections = section_table(elf)
        sizes = berkeley_sizes(sections)
        rep = {
            "path": str(path),
            "machine": elf["e_machine"],
            "class": elf.elfclass,
            "sections": sections,
            "sizes": sizes,
            "flash": sizes["text"] + sizes["data"],
            "ram": sizes["data"] + sizes["bss"],
            "version": micropython_version(elf),
        }
        rep["frozen"], rep["frozen_source"] = frozen_modules(elf)
        if board_name:
            board = BOARDS[board_name]
            flash_size = sum(r[2] for r in board["flash"])
            ram_size = sum(r[2] for r in board["ram"])
            rep["board"] = board_name
            rep["flash_budget"] = flash_size
            rep["ram_budget"] = ram_size
            rep["over"] = []
            if rep["flash"] > flash_size:
                rep["over"].append("flash: %d B used, %d B available" % (rep["flash"], flash_size))
            if rep["ram"] > ram_size:
                rep["over"].append("RAM: %d B used, %d B available" % (rep["ram"], ram_size))
            rep["target_elf"] = elf["e_machine"] == "EM_ARM"
            if rep["target_elf"]:
                use, unplaced = region_use(sections, board)
                rep["regions"] = use
                rep["unplaced"] = unplaced
                for rname, _start, rsize in board["flash"] + board["ram"]:
                    if use[rname] > rsize:
                        rep["over"].append("%s: %d B used, %d B available"
                                           % (rname, use[rname], rsize))
        return rep
    finally:
        elf.stream.close()


def _pct(a, b):
    return 100.0 * a / b if b else 0.0


def cmd_inspect(args):
    rep = inspect(args.elf, args.board)
    print("%s: ELF%d %s" % (rep["path"], rep["class"], rep["machine"]))
    print("%-24s %-5s %12s %10s" % ("section", "kind", "address", "bytes"))
    for name, kind, addr, size in rep["sections"]:
        print("%-24s %-5s %#12x %10d" % (name, kind, addr, size))
    s = rep["sizes"]
    print("text %d  data %d  bss %d  (Berkeley, as size -B)" % (s["text"], s["data"], s["bss"]))
    print("flash use (text + data): %d B (%.1f KiB)" % (rep["flash"], rep["flash"] / KIB))
    print("static RAM use (data + bss): %d B (%.1f KiB)" % (rep["ram"], rep["ram"] / KIB))
    print("MicroPython version: %s" % (rep["version"] or "not found"))
    if rep["frozen"]:
        print("frozen modules (%d, from %s): %s" % (len(rep["frozen"]), rep["frozen_source"],
                                                    ", ".join(rep["frozen"])))
    else:
        print("frozen modules: none found")
    if args.board:
        b = BOARDS[args.board]
        print("budget of %s (%s):" % (args.board, b["title"]))
        print("  flash %d of %d B (%.1f %%)" % (rep["flash"], rep["flash_budget"],
                                               _pct(rep["flash"], rep["flash_budget"])))
        print("  RAM   %d of %d B (%.1f %%; regions: %s)"
              % (rep["ram"], rep["ram_budget"], _pct(rep["ram"], rep["ram_budget"]),
                 ", ".join("%s %d KiB" % (r[0], r[2] // KIB) for r in b["ram"])))
        if rep["target_elf"]:
            for rname, _start, rsize in b["flash"] + b["ram"]:
                used = rep["regions"][rname]
                print("  %-12s %8d of %8d B (%.1f %%)" % (rname, used, rsize, _pct(used, rsize)))
            if rep["unplaced"]:
                print("  %d B in sections outside the board's memory map" % rep["unplaced"])
        else:
            print("  note: %s is not an ARM image; totals compared, regions not checked"
                  % rep["machine"])
        if rep["over"]:
            raise UsageError("%s does not fit %s: %s" % (args.elf, args.board,
                                                         "; ".join(rep["over"])))
    return 0


def register(sub):
    p = sub.add_parser("fw", help="build the .mpy firmware bundle, inspect a firmware ELF",
                       description="Firmware build (mpy-cross) and image inspection (pyelftools).")
    fs = p.add_subparsers(dest="fw_command", required=True, metavar="ACTION")

    b = fs.add_parser("build", help="compile firmware/*.py to .mpy and write manifest.py",
                      description="Compile every firmware/**/*.py with mpy-cross into OUT, keeping "
                                  "the package layout, write OUT/manifest.py for freezing, and "
                                  "report sizes.")
    b.add_argument("--arch", default="armv7m", choices=ARCHES,
                   help="mpy-cross -march (native-code target; default %(default)s)")
    b.add_argument("--out", default="dist", metavar="DIR", help="output directory "
                   "(default %(default)s)")
    b.add_argument("--opt", type=int, choices=range(4), metavar="N",
                   help="mpy-cross optimisation level -O0..-O3 (default: mpy-cross's)")
    b.add_argument("--src", metavar="DIR", help="firmware package to compile (default: the "
                   "imported firmware package)")
    b.set_defaults(func=cmd_build)

    i = fs.add_parser("inspect", help="section sizes, budget, version, frozen modules of an ELF",
                      description="Read a firmware ELF: section sizes (as size -B), flash and "
                                  "static RAM use against a board's budget, the MicroPython "
                                  "version string and the frozen module names. Exit 2 if the "
                                  "image does not fit the board.")
    i.add_argument("elf", metavar="ELF")
    i.add_argument("--board", choices=sorted(BOARDS), help="check against this board's budget")
    i.set_defaults(func=cmd_inspect)
