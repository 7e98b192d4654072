"""Errors and console output shared by every `phoenix` subcommand.

The product brief (shared/DESIGN.md, "Conventions") asks every CLI for clear errors: exit status 2
for bad usage or bad input, a one-line reason, no traceback; and progress output for long work.
So: code anywhere in host_tools raises UsageError (or a subclass) with a message that names the
file / key / port concerned, and run() turns it into one line on stderr and exit status 2.
Progress goes to stderr too, so stdout stays clean for data (TOML, CSV, summaries).
"""
import os
import sys

EXIT_OK = 0
EXIT_DIFFERENT = 1     # `params diff`: the sets differ (like diff(1))
EXIT_USAGE = 2         # bad usage or input, device refused, link failed
EXIT_INTERNAL = 3      # a bug in host_tools (one line, traceback with PHOENIX_DEBUG=1)
EXIT_LOG_DAMAGED = 4   # `log ...`: the SD image is damaged (every defect listed on stderr)
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT), the shell convention


class UsageError(Exception):
    """Bad usage or bad input (a file, a value, a port, a device answer).  The message is the
    whole one-line explanation shown to the user."""


class LogDamaged(Exception):
    """`log ...` without --lenient on a damaged SD image: nothing was written; the message is
    the one-line verdict (the defects are already listed).  Exit EXIT_LOG_DAMAGED."""


def one_line(text):
    """Collapse a message to a single line (exception texts from libraries can span lines)."""
    return " ".join(str(text).split())


def warn(msg):
    print("phoenix: warning: " + one_line(msg), file=sys.stderr)


def progress(msg):
    """A progress line for long work, on stderr."""
    print(msg, file=sys.stderr, flush=True)


def _os_error_text(e):
    name = e.filename if e.filename is not None else ""
    reason = e.strerror or str(e) or e.__class__.__name__
    return "%s: %s" % (name, reason) if name else reason


def run(func, prog="phoenix"):
    """Call func() (returns an exit status or None) and map every user-facing failure to one
    line on stderr.  Returns the exit status."""
    try:
        rc = func()
        return EXIT_OK if rc is None else rc
    except UsageError as e:
        print("%s: error: %s" % (prog, one_line(e)), file=sys.stderr)
        return EXIT_USAGE
    except LogDamaged as e:
        print("%s: error: %s" % (prog, one_line(e)), file=sys.stderr)
        return EXIT_LOG_DAMAGED
    except KeyboardInterrupt:
        print("%s: interrupted" % prog, file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # stdout closed early (e.g. `phoenix log decode ... | head`): not an error
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return EXIT_OK
    except OSError as e:
        # files that cannot be opened/written, a serial port that vanished: bad input, exit 2
        print("%s: error: %s" % (prog, one_line(_os_error_text(e))), file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:  # a bug: still one line unless the developer asks for the traceback
        if os.environ.get("PHOENIX_DEBUG"):
            raise
        print("%s: internal error: %s: %s (set PHOENIX_DEBUG=1 for the traceback)"
              % (prog, e.__class__.__name__, one_line(e)), file=sys.stderr)
        return EXIT_INTERNAL
