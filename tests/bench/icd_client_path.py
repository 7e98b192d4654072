# Puts tests/host on sys.path so bench tests can use the independent ICD client there.
import os
import sys

_HOST = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "host")
if _HOST not in sys.path:
    sys.path.insert(0, _HOST)
