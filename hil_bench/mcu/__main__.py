"""python -m hil_bench.mcu setup|bench|run   (docs/performance.md §9, docs/deploy.md §6)

  setup            install / build what the MCU targets need (idempotent; when it cannot be
                   done here, the one-line reason and exit 0: the MCU targets skip; exit 2
                   when PHOENIX_REQUIRE_MCU is set, as .ci/run does)
  bench [...]      `make mcu-bench`: bench/mcu.json and a table
  run VARIANT MOD [ARGS...]
                   boot a guest (PYBV11, PYBV11-3M, H743, H743-3M), import the ROMFS module MOD
                   (e.g. tests.firmware.tick_digest) with sys.argv = [MOD, ARGS...], print its
                   output
"""
import os
import sys


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    from hil_bench.mcu import toolchain as T

    if cmd == "setup":
        try:
            T.setup()
        except T.Missing as e:
            # not root and no toolchain: the MCU targets skip with this one line (CI, which
            # sets PHOENIX_REQUIRE_MCU, fails instead)
            print("mcu: " + str(e), file=sys.stderr)
            return 2 if os.environ.get("PHOENIX_REQUIRE_MCU") else 0
        print("mcu: toolchain ready in %s" % T.CACHE)
        return 0
    if cmd == "bench":
        from hil_bench.mcu import bench

        return bench.main(rest)
    if cmd == "run":
        if len(rest) < 2 or rest[0] not in T.VARIANTS:
            print("usage: python -m hil_bench.mcu run VARIANT MODULE [ARGS...]; VARIANT one of %s"
                  % ", ".join(T.VARIANTS), file=sys.stderr)
            return 2
        from hil_bench.mcu import guest

        try:
            T.setup([rest[0]])
            out, secs = guest.run_module(rest[0], rest[1], rest[2:], timeout=7200)
        except T.Missing as e:
            print("mcu: " + str(e), file=sys.stderr)
            return 2
        except guest.GuestError as e:
            print(str(e), file=sys.stderr)
            return 1
        sys.stdout.write(out)
        print("mcu: %.1f s host time" % secs, file=sys.stderr)
        return 0
    print("mcu: unknown command %r (setup, bench, run)" % cmd, file=sys.stderr)
    return 2


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
