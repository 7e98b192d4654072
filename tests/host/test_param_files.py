"""The parameter files shipped in params/ are accepted by the device's table, as `params push`
would check them (host_tools/paramfile.py, firmware/params.validate)."""
import pathlib

import pytest

from firmware import params as P
from host_tools import paramfile

FILES = sorted((pathlib.Path(__file__).resolve().parents[2] / "params").glob("*.toml"))


def test_there_are_parameter_files():
    assert FILES


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_parameter_file_is_accepted_by_the_table(path):
    given, problems = paramfile.load(str(path))
    assert not problems, problems
    assert given, "an empty parameter file"
    assert not P.validate(paramfile.complete(given, P.defaults()))
