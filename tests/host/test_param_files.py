"""The parameter files shipped in params/ are accepted by the device's table, as `params push`
would check them (host_tools/paramfile.py, firmware/params.validate)."""
import pathlib

import pytest

from firmware import params as P
from host_tools import paramfile

FILES = sorted((pathlib.Path(__file__).resolve().parents[2] / "params").glob("*.toml"))


# (params/ is empty since the eighth session: the small-pilot file's one change, time to max
# flexion 40 %, became the default, docs/bench.md s.8; nothing measured serves the larger classes)


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_parameter_file_is_accepted_by_the_table(path):
    given, problems = paramfile.load(str(path))
    assert not problems, problems
    assert given, "an empty parameter file"
    assert not P.validate(paramfile.complete(given, P.defaults()))
