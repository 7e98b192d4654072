"""`phoenix` / `python -m host_tools`: the laptop CLI of the Phoenix exoskeleton.

    phoenix params defaults|validate|push|pull|diff   gait parameter files and the device
    phoenix log decode|summary|plot IMAGE             SD card log images
    phoenix monitor --port URL                        live status / telemetry
    phoenix key generate|provision|id                 the device's authentication key
    phoenix fw build|inspect                          firmware .mpy bundle, ELF image budget
    phoenix preview ...                               gait preview (host_tools/preview.py)
    phoenix gait optimize|reproduce                   optimal gaits per pilot (seed Ch. 5)

Every subcommand has --help.  Bad usage or input: one line on stderr, exit status 2 (see
host_tools/errors.py).  Heavy imports (numpy, matplotlib, pyserial, pyelftools) happen inside the
subcommand that needs them, so `--help` and `params validate` stay fast.
"""
import argparse
import importlib
import sys

from host_tools.errors import UsageError, run


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit 2, as argparse already does)."""

    def error(self, message):
        raise UsageError("%s: %s (see %s --help)" % (self.prog, message, self.prog))


def build_parser():
    from host_tools import fw, key_cmd, log_cmd, monitor, params_cmd
    from host_tools.gaitopt import cli as gait_cli

    parser = Parser(prog="phoenix",
                    description="Host tools of the Phoenix hip exoskeleton: gait parameters, "
                                "SD logs, live monitor, firmware build and inspection.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=Parser)
    params_cmd.register(sub)
    log_cmd.register(sub)
    monitor.register(sub)
    fw.register(sub)
    key_cmd.register(sub)
    gait_cli.register(sub)
    # The gait preview belongs to host_tools/preview.py (its own argument parser); registered
    # here so it is listed, dispatched in main() before argparse sees its arguments.
    sub.add_parser("preview", add_help=False, help="preview a gait before sending it "
                   "(phoenix preview --help)")
    return parser


def _preview(argv):
    try:
        preview = importlib.import_module("host_tools.preview")
    except ImportError as e:
        if getattr(e, "name", None) == "host_tools.preview":
            raise UsageError("preview is not available in this installation "
                             "(host_tools/preview.py missing)")
        raise
    return preview.main(argv)


def dispatch(argv):
    if argv and argv[0] == "preview":
        return _preview(argv[1:])
    args = build_parser().parse_args(argv)
    return args.func(args)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    return run(lambda: dispatch(argv))


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
