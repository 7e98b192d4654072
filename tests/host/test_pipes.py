"""A command whose reader goes away (`... | head`) ends without a traceback (host_tools/pipes.py)."""

import subprocess
import sys

WRITER = ("from host_tools import pipes\n"
          "def main():\n"
          "    for i in range(200000):\n"
          "        print('line %d' % i)\n"
          "    return 0\n"
          "pipes.run(main)\n")


def test_closed_pipe_is_not_a_traceback():
    p = subprocess.Popen([sys.executable, "-c", WRITER], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    first = p.stdout.readline()
    p.stdout.close()                      # what `head -1` does
    err = p.stderr.read().decode()
    rc = p.wait(timeout=60)
    assert first == b"line 0\n"
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert rc == 141


def test_normal_exit_code_passes_through():
    r = subprocess.run([sys.executable, "-c", "from host_tools import pipes\npipes.run(lambda: 3)"],
                       capture_output=True, timeout=60)
    assert r.returncode == 3 and r.stderr == b""
