"""docs/security.md s.6.1 documents the host's key file and KEYFILE.counter formats (issue 11
item 11): the examples printed there are read by host_tools exactly as the text says."""
import os
import pathlib
import re

import pytest

from host_tools import key_cmd
from host_tools.errors import UsageError

DOC = (pathlib.Path(__file__).resolve().parents[2] / "docs" / "security.md").read_text(
    encoding="utf-8")
SECTION = DOC[DOC.index("### 6.1"):]
BLOCKS = re.findall(r"```\n(.*?)```", SECTION, re.S)


def _write(path, text):
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def test_documented_key_file_and_counter_file_read_as_documented(tmp_path):
    key_text, counter_text = BLOCKS[0], BLOCKS[1]
    kp = str(tmp_path / "device.key")
    _write(kp, key_text)
    key = key_cmd.read_key(kp)
    assert key == bytes(range(0x40, 0x60))                       # the documented test key
    assert "0x%08X" % key_cmd.key_id(key) in SECTION             # its id as the text gives it
    _write(kp + ".counter", counter_text)
    assert key_cmd.load_counter(kp, key) == int(counter_text.split()[3])
    # what host_tools writes has the documented shape
    key_cmd.store_counter(kp, key, 18)
    fields = open(kp + ".counter").read().split()
    assert fields == ["key_id", "%08x" % key_cmd.key_id(key), "counter", "18"]
    # upper-case hex, comments and blank lines are fine; a second key line is not
    _write(kp, "# c\n\n  " + key.hex().upper() + "  \n")
    assert key_cmd.read_key(kp) == key
    _write(kp, key.hex() + "\n" + key.hex() + "\n")
    with pytest.raises(UsageError):
        key_cmd.read_key(kp)
    # a counter file of another key reads as 0
    _write(kp + ".counter", "key_id 00000000 counter 99\n")
    _write(kp, key.hex() + "\n")
    assert key_cmd.load_counter(kp, key) == 0
