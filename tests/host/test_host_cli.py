"""The `phoenix` CLI as a user meets it: --help everywhere, one-line errors with exit status 2 and
no traceback, progress on stderr, the lazily imported preview, and `monitor` against the device
stand-in of test_host_params (the unchanged firmware BleLink behind the BLE module twin), whose
telemetry records and status come from the firmware's own encoders."""
import argparse
import os
import pathlib
import subprocess
import sys

import pytest

from firmware.control import fsm as F
from host_tools import __main__ as cli
from host_tools import errors

from test_host_params import DeviceServer, telemetry_record  # the shared device stand-in

ROOT = pathlib.Path(__file__).resolve().parents[2]
PY = sys.executable


def sh(*args, env=None):
    e = dict(os.environ)
    e.pop("PHOENIX_DEBUG", None)
    e.update(env or {})
    return subprocess.run([PY, "-m", "host_tools", *map(str, args)], capture_output=True,
                          text=True, cwd=str(ROOT), env=e, timeout=60)


def leaf_commands(parser, prefix=()):
    """Every runnable command path, e.g. ('params', 'push')."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix
        return
    for name, p in subs[0].choices.items():
        if name == "preview":
            continue  # its own parser, host_tools/preview.py
        yield from leaf_commands(p, prefix + (name,))


def test_every_subcommand_has_help(capsys):
    paths = list(leaf_commands(cli.build_parser()))
    assert ("params", "push") in paths and ("log", "plot") in paths and ("fw", "inspect") in paths
    assert ("monitor",) in paths
    for path in [()] + paths:
        with pytest.raises(SystemExit) as e:
            cli.main(list(path) + ["--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith("usage: phoenix"), path


def test_usage_errors_are_one_line_exit_2_without_traceback():
    for argv in (["frobnicate"], ["params"], ["params", "push", "x.toml"],
                 ["fw", "build", "--arch", "z80"], ["log", "plot", "x.img"],
                 ["monitor", "--port", "loop://", "--duration", "-1"]):
        r = sh(*argv)
        assert r.returncode == 2, (argv, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("phoenix: error: "), (argv, r.stderr)
        assert "Traceback" not in r.stderr


def test_console_script_is_the_same_entry_point():
    exe = pathlib.Path(PY).parent / "phoenix"
    if not exe.exists():
        pytest.skip("console script not installed (pip install -e .)")
    r = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "params" in r.stdout and "preview" in r.stdout


def test_preview_is_dispatched_lazily(monkeypatch, capsys):
    import types
    seen = {}
    fake = types.ModuleType("host_tools.preview")
    fake.main = lambda argv: seen.setdefault("argv", argv) and 0
    monkeypatch.setitem(sys.modules, "host_tools.preview", fake)
    assert cli.main(["preview", "--params", "a.toml", "--out", "x"]) == 0
    assert seen["argv"] == ["--params", "a.toml", "--out", "x"]


def test_preview_missing_is_a_one_line_error(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "host_tools.preview", None)  # import fails
    assert cli.main(["preview"]) == 2
    err = capsys.readouterr().err
    assert "preview is not available" in err and len(err.strip().splitlines()) == 1


def test_internal_errors_and_interrupts(monkeypatch, capsys):
    monkeypatch.delenv("PHOENIX_DEBUG", raising=False)

    def boom():
        raise RuntimeError("bad\nthing")
    assert errors.run(boom) == errors.EXIT_INTERNAL
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error: RuntimeError: bad thing" in err

    def interrupted():
        raise KeyboardInterrupt
    assert errors.run(interrupted) == errors.EXIT_INTERRUPTED
    monkeypatch.setenv("PHOENIX_DEBUG", "1")
    with pytest.raises(RuntimeError):
        errors.run(boom)


def test_monitor_prints_status_and_telemetry_then_stops_the_stream(capsys):
    rec = telemetry_record(tick=123456, state=F.SINGLE_STANCE, swing=1, time_ms=250,
                           hip_l_mdeg=12500, hip_ref_l_mdeg=13000, hip_r_mdeg=-4250,
                           hip_ref_r_mdeg=-4000, torque_cmd_l_mnm=15000, knee_lock_l=2,
                           knee_lock_r=0, tick_us=420, faults=0)
    with DeviceServer(telemetry_rec=rec) as dev:
        rc = cli.main(["monitor", "--port", dev.url, "--duration", "0.8", "--period", "50",
                       "--status-every", "0.3"])
        out, err = capsys.readouterr()
        assert rc == 0, err
        tel = [ln for ln in out.splitlines() if ln.startswith("tick ")]
        stat = [ln for ln in out.splitlines() if ln.startswith("status: ")]
        assert len(tel) >= 5 and len(stat) >= 2
        assert "single_stance" in tel[0] and "t=   250 ms" in tel[0] and "swing R" in tel[0]
        assert "hip L   12.50/  13.00  R   -4.25/  -4.00 deg" in tel[0]
        assert "knee L locked R unlocked" in tel[0] and "tick  420 us" in tel[0]
        assert stat[0].startswith("status: standing ") and "battery 90 %" in stat[0]
        assert "monitoring" in err
        assert dev.link.telemetry_period_ms == 0  # switched off on exit


def test_monitor_on_a_silent_port_is_a_one_line_error(capsys):
    with DeviceServer(mute=True) as dev:
        rc = cli.main(["monitor", "--port", dev.url, "--duration", "1", "--timeout", "0.2",
                       "--retries", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and "no answer to GET_INFO" in err
    assert [ln for ln in err.splitlines() if ln.startswith("phoenix: error")] == \
        err.strip().splitlines()[-1:]


def test_monitor_on_a_keyed_device_without_the_key_shows_status_only(capsys, tmp_path,
                                                                     monkeypatch):
    # SET_TELEMETRY is signed (docs/security.md); a host without the key gets the open STATUS
    # lines and one line saying why there is no telemetry, not an error
    from test_host_params import KEY
    monkeypatch.setenv("PHOENIX_KEY", str(tmp_path / "absent.key"))
    with DeviceServer(key=KEY, telemetry_rec=telemetry_record(tick=1)) as dev:
        rc = cli.main(["monitor", "--port", dev.url, "--duration", "0.7",
                       "--status-every", "0.3"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert [ln for ln in out.splitlines() if ln.startswith("status: ")]
    assert not [ln for ln in out.splitlines() if ln.startswith("tick ")]
    assert "telemetry refused" in err and "--key FILE" in err


def test_monitor_with_key_gets_the_telemetry_stream(capsys, tmp_path, monkeypatch):
    from test_host_params import KEY, write_key
    monkeypatch.setenv("PHOENIX_KEY", str(tmp_path / "absent.key"))
    key = write_key(tmp_path, KEY, "bench.key")
    with DeviceServer(key=KEY, telemetry_rec=telemetry_record(tick=7)) as dev:
        rc = cli.main(["monitor", "--port", dev.url, "--duration", "0.7", "--period", "50",
                       "--status-every", "0.3", "--key", key])
        assert dev.link.telemetry_period_ms == 0       # switched off again on exit (signed)
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert len([ln for ln in out.splitlines() if ln.startswith("tick ")]) >= 3
    assert "telemetry refused" not in err
