"""Command-line entry points that end quietly when their reader goes away.

`python -m host_tools log decode out/sd.img | head` or `python -m hil_bench.campaign --list | head`
closes the pipe before the program is done writing; Python then raises BrokenPipeError at the
next write (and again when it flushes stdout at exit).  That is not an error of the user's, so
no traceback: the rest of the output is dropped (stdout pointed at /dev/null, as the Python
documentation's signal notes recommend) and the process exits with 141, the shell's status for a
process ended by SIGPIPE.
"""

import os
import sys


def run(main):
    """sys.exit(main()), except that a closed stdout pipe ends the program silently."""
    try:
        code = main()
        sys.stdout.flush()
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        code = 141
    sys.exit(code)
