"""host_tools params: TOML files, `params defaults|validate|diff`, and push/pull against a device.

References host_tools did not produce:
- the seed's Table 4.2 (ranges of the therapist parameters, parsed from the dissertation text);
- the firmware's own table and validate() (firmware/params.py) for everything else;
- the unchanged firmware BLE driver (firmware/drivers/ble.py) and ParamSet/ParamStore behind the
  bench's BLE-UART module twin, served on socket://127.0.0.1:PORT (the stand-in below), and a
  fresh ParamStore.load() of its RAM disk as the proof of persistence.

The device stand-in: the handler follows firmware/drivers/ble.py's contract (on_get_params ->
(param_seq, values), on_set_params(pairs) -> [] applied all-or-nothing / [(pid, reason)],
on_get_status); param_seq is the ParamSet generation (+1 per applied set, docs/protocol.md
s4.5) and every applied set is persisted with ParamStore.save before the ACK.  Fault knobs: mute (never answers), drop_after_staged (closes the
connection instead of forwarding the first ACK_STAGED / applied ACK: the link drops
mid-transfer), swallow (lose the first such ACK but keep the link), refuse (pairs -> errs).
key: the device is provisioned with this key (firmware.auth Authenticator + KeyStore on its RAM
disk, blocks 8-9) and refuses unsigned SET_PARAMS / SET_TELEMETRY (docs/security.md); the push
tests run against such a device, the host signing with the key file in $PHOENIX_KEY.
"""

import select
import socket
import sys
import pathlib
import threading
from array import array

from firmware import auth as AU
from firmware import params as PR
from firmware import protocol as P
from firmware.drivers import sdlog
from firmware.drivers.ble import BleLink, merge_pairs
from hil_bench.buses import UARTPair
from hil_bench.devices.ble_module import BleModuleTwin

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "firmware"))
from hil_bench.stand_ins.chips import ramdisk  # noqa: E402


class ParamHandler:
    def __init__(self, refuse=None):
        self.pset = PR.ParamSet()
        self.bdev = ramdisk.RamBlockDev(16)
        self.store = PR.ParamStore(self.bdev, 0)
        values, _src = self.store.load()
        self.pset.stage(values)
        self.refuse = refuse
        self.set_calls = 0
        self.status = dict([(f[0], 0) for f in P.STATUS_FIELDS])
        self.status.update(state=5, knee_l=2, knee_r=2, battery_pct=90, pilot_ok=1, uptime_s=12)
        self.saved_generation = 0
        self.commit_at = None        # None: a set runs at once; else the generation that runs

    def on_get_params(self):
        return self.pset.generation, self.pset.values

    def on_set_params(self, pairs):
        self.set_calls += 1
        if self.refuse is not None:
            errs = self.refuse(pairs)
            if errs:
                return errs
        cand = merge_pairs(self.pset.values, pairs)
        errs = self.pset.stage(cand)
        if not errs:
            self.store.save(self.pset.values)
            self.saved_generation = self.pset.generation
        return errs

    def on_get_status(self):
        s = dict(self.status)
        s["param_seq"] = self.pset.generation
        s["param_saved_seq"] = self.saved_generation   # what the store holds
        s["running_seq"] = self.pset.generation if self.commit_at is None else self.commit_at
        s["running_crc"] = P.table_crc(self.pset.values)
        return s

    def persisted(self):
        """What a rebooted device would load."""
        return list(PR.ParamStore(self.bdev, 0).load()[0])


class DeviceServer:
    def __init__(self, handler=None, mute=False, drop_on=None, swallow=None, telemetry_rec=None,
                 seed=1, key=None, wired=False, auth=None):
        self.handler = handler or ParamHandler()
        self.auth = auth
        if self.auth is None and (key is not None or wired):
            self.auth = AU.Authenticator(AU.KeyStore(self.handler.bdev, AU.KEY_FIRST_BLOCK))
            if key is not None:
                self.auth.provision(key)
        self.mute = mute
        self.drop_on = drop_on      # "staged" / "applied": close instead of forwarding that ACK
        self.swallow = swallow      # "staged" / "applied": lose the first such ACK, keep going
        self.swallowed = 0
        self._pending = bytearray()
        self.telemetry_rec = telemetry_rec
        self.seed = seed
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.url = "socket://127.0.0.1:%d" % self.sock.getsockname()[1]
        self.connections = 0
        self.bytes_in = 0
        self.dropped = False
        self._stop = False
        self.error = None
        mcu, mod = UARTPair()
        self.twin = BleModuleTwin(mod, seed=seed)
        self.link = BleLink(mcu, self.handler, P.CH_MASK_APP if wired else P.CH_MASK_ALL, 512,
                            self.auth, wired)
        self._watch = P.Deframer()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        return False

    def stop(self):
        self._stop = True
        self.thread.join(5)
        self.sock.close()
        if self.error is not None:
            raise self.error

    def _step(self):
        self.twin.advance(1)
        self.link.tick()
        self.link.poll()
        if self.telemetry_rec is not None and self.link.telemetry_due():
            self.link.send_telemetry(self.telemetry_rec)

    def _classify(self, wire):
        """'staged' / 'applied' for an ACK of SET_PARAMS, else None."""
        d = self._watch
        d.feed(wire, 0, len(wire))
        b = P.HDR_LEN  # ACK body: acked type, acked seq, result, ...
        if d.ready == P.READY_FRAME and d.frame[1] == P.T_ACK and d.frame[b] == P.T_SET_PARAMS:
            return "staged" if d.frame[b + 2] == P.ACK_STAGED else "applied"
        return None

    def _forward(self, conn, out):
        """Send whole wire frames (up to each 0x00) to the host, applying the fault knobs.
        False = the connection was dropped."""
        self._pending.extend(out)
        while True:
            k = self._pending.find(b"\x00")
            if k < 0:
                return True
            wire = bytes(self._pending[:k + 1])
            del self._pending[:k + 1]
            kind = self._classify(wire)
            if kind is not None and kind == self.drop_on:
                self.dropped = True
                return False
            if kind is not None and kind == self.swallow and not self.swallowed:
                self.swallowed = 1
                continue
            if not self.mute:
                try:
                    conn.sendall(wire)
                except OSError:
                    return False

    def _serve(self):
        try:
            while not self._stop:
                r, _, _ = select.select([self.sock], [], [], 0.02)
                if not r:
                    self._step()
                    continue
                conn, _ = self.sock.accept()
                self.connections += 1
                self._session(conn)
        except Exception as e:  # surfaced by stop()
            self.error = e

    def _session(self, conn):
        conn.setblocking(False)
        try:
            while not self._stop:
                r, _, _ = select.select([conn], [], [], 0.001)
                if r:
                    try:
                        data = conn.recv(4096)
                    except BlockingIOError:
                        data = None
                    except ConnectionResetError:
                        return
                    if data == b"":
                        return  # the host closed the port
                    if data:
                        self.bytes_in += len(data)
                        self.twin.app_write(data)
                self._step()
                out = self.twin.app_read()
                if out and not self._forward(conn, out):
                    return
        finally:
            conn.close()


def telemetry_record(**fields):
    rec = array("i", [0] * sdlog.N_FIELDS)
    for k, v in fields.items():
        rec[sdlog.RECORD_NAMES.index(k)] = v
    return rec


# ================================================================================ tests
import re
import tomllib

import pytest
from hypothesis import given, settings, strategies as st

from host_tools import paramfile
from host_tools.__main__ import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
SEED = ROOT.parent / "shared" / "seed" / "000_5fca53335b88f01c.txt"


def run(argv, capsys):
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


# Table 4.2 as printed in the seed, for machines where the seed text is not beside the clone
# (CI): the same rows the parser below reads from ../shared/seed when it is there.
TABLE_4_2_PRINTED = {
    "Maximum Hip Extension": (0.0, 10.0, "Degrees"), "Maximum Hip Flexion": (20.0, 40.0, "Degrees"),
    "Stance Start": (0.0, 20.0, "Degrees"), "Step Time": (0.9, 1.5, "Seconds"),
    "Percent Time in Double Stance": (5.0, 20.0, "Percent"),
    "Percent Time to Maximum Flexion": (35.0, 60.0, "Percent"),
    "Walking Angle": (0.0, 10.0, "Degrees"), "Standing Angle": (-5.0, 20.0, "Degrees"),
    "Seated Angle": (85.0, 105.0, "Degrees"), "Bent Forward Angle": (110.0, 135.0, "Degrees"),
}


def seed_table_4_2():
    """{parameter title: (min, max, unit)} as printed in the seed."""
    if not SEED.exists():
        return dict(TABLE_4_2_PRINTED)
    text = SEED.read_text(encoding="utf-8")
    start = text.index("Parameter\tMinimum\tMaximum\tUnit")
    end = text.index("Table 4.2: Parameters that the therapist can tune.")
    rows = {}
    for line in text[start:end].splitlines()[1:]:
        parts = line.split("\t")
        if len(parts) == 4:
            rows[parts[0]] = (float(parts[1]), float(parts[2]), parts[3])
    return rows


# Table 4.2 title -> TOML key (the key names are the table's; the mapping is the test's claim)
SEED_KEYS = {"Maximum Hip Extension": "max_hip_extension_deg",
             "Maximum Hip Flexion": "max_hip_flexion_deg", "Stance Start": "stance_start_deg",
             "Step Time": "step_time_s", "Percent Time in Double Stance": "double_stance_pct",
             "Percent Time to Maximum Flexion": "time_to_max_flexion_pct",
             "Walking Angle": "walking_angle_deg", "Standing Angle": "standing_angle_deg",
             "Seated Angle": "seated_angle_deg", "Bent Forward Angle": "bent_forward_angle_deg"}


def num(x):
    return repr(int(x)) if float(x).is_integer() else repr(float(x))


def write(tmp_path, text, name="p.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


KEY = bytes(range(0x40, 0x60))     # the documented test key (docs/protocol.md s.9.4)


def write_key(tmp_path, key=KEY, name="device.key", mode=0o600):
    import os
    p = tmp_path / name
    p.write_text("# test key\n" + key.hex() + "\n")
    os.chmod(p, mode)
    return str(p)


@pytest.fixture(autouse=True)
def host_key(tmp_path, monkeypatch):
    """Every test here runs with a private key file as the host's default key ($PHOENIX_KEY),
    never the user's ~/.config/phoenix/device.key."""
    path = write_key(tmp_path)
    monkeypatch.setenv("PHOENIX_KEY", path)
    return path


# --- defaults -------------------------------------------------------------------------------------

def test_defaults_file_is_toml_with_every_key_and_a_comment_each(tmp_path, capsys):
    out = tmp_path / "d.toml"
    rc, _o, _e = run(["params", "defaults", "--out", str(out)], capsys)
    assert rc == 0
    text = out.read_text()
    doc = tomllib.loads(text)
    assert list(doc) == [r[1] for r in PR.TABLE]
    for r in PR.TABLE:
        assert doc[r[1]] == pytest.approx(r[6] / r[3], abs=0)
    lines = text.splitlines()
    for r in PR.TABLE:
        i = lines.index([ln for ln in lines if ln.startswith(r[1] + " = ")][0])
        assert lines[i - 1].startswith("# [%s] allowed " % r[2]) and r[7] in lines[i - 1]
    # the seed's Table 4.2 ranges are what the comments state
    for title, (lo, hi, _unit) in seed_table_4_2().items():
        key = SEED_KEYS[title]
        comment = [lines[i - 1] for i, ln in enumerate(lines) if ln.startswith(key + " = ")][0]
        assert "allowed %s..%s" % (num(lo), num(hi)) in comment, comment


def test_defaults_to_stdout_validates_and_round_trips(tmp_path, capsys):
    rc, out, _e = run(["params", "defaults"], capsys)
    assert rc == 0
    given, problems = paramfile.loads(out)
    assert problems == [] and [given[p] for p in range(PR.N_PARAMS)] == list(PR.defaults())
    rc, out, _e = run(["params", "validate", write(tmp_path, out)], capsys)
    assert rc == 0 and "ok" in out


# --- validate -------------------------------------------------------------------------------------

def test_validate_names_every_problem_with_its_range(tmp_path, capsys):
    f = write(tmp_path, "\n".join([
        "# a comment",
        "max_hip_flexion_deg = 45      # above Table 4.2's 40",
        "seated_angle_deg = 80",
        "max_hip_flexion_rad = 0.5",
        "foo = 1",
        'step_time_s = "fast"',
        "walking_angle_deg = true",
        "stance_start_deg = 10.0005",
        "pilot_mass_kg = inf",
        "thigh_length_m = 0.1",
        "double_stance_pct = 5",   # in range, but 5 % of 1 s < 150 ms knee lock lead: rule
    ]))
    rc, out, err = run(["params", "validate", f], capsys)
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert "Traceback" not in err
    body = "\n".join(lines)
    assert "max_hip_flexion_deg = 45: above maximum 40 deg (allowed 20..40)" in body
    assert "seated_angle_deg = 80: below minimum 85 deg (allowed 85..105)" in body
    assert "max_hip_flexion_rad: wrong unit: max_hip_flexion uses deg" in body
    assert "unknown key 'foo'" in body
    assert "step_time_s: wrong type: expected a number in s, got a string" in body
    assert "walking_angle_deg: wrong type: expected a number in deg, got a boolean" in body
    assert "stance_start_deg = 10.0005: finer than the resolution 0.001 deg" in body
    assert "pilot_mass_kg = inf: not a finite number" in body
    assert "thigh_length_m = 0.1: below minimum 0.323 m (allowed 0 (derive) or 0.323..0.508)" \
        in body
    assert re.search(r"double_stance_pct = 5: inconsistent with .*knee_lock_lead_ms", body)
    assert re.search(r"knee_lock_lead_ms = 150 \(default, not in file\): inconsistent", body)
    # every problem line names the file; the last line is the one-line verdict
    assert all(ln.startswith(f + ": ") for ln in lines[:-1])
    assert lines[-1].startswith("phoenix: error: ") and "problem(s)" in lines[-1]


def test_validate_every_table_4_2_bound_from_the_seed(tmp_path, capsys):
    for title, (lo, hi, _unit) in seed_table_4_2().items():
        key = SEED_KEYS[title]
        pid = PR.by_name(key)
        unit = PR.TABLE[pid][2]
        step = 1.0 if unit != "s" else 0.1
        for value, word, bound in ((hi + step, "above maximum", hi), (lo - step, "below minimum", lo)):
            f = write(tmp_path, "%s = %r\n" % (key, value))
            rc, _o, err = run(["params", "validate", f], capsys)
            assert rc == 2, (key, value)
            assert "%s %s %s (allowed %s..%s)" % (word, num(bound), unit, num(lo), num(hi)) in err
        for value in (lo, hi):
            f = write(tmp_path, "%s = %r\n" % (key, value))
            rc, _o, err = run(["params", "validate", f], capsys)
            if rc != 0:  # a bound may still break a cross-parameter rule with the defaults
                assert "inconsistent" in err and "above maximum" not in err and "below minimum" not in err
            else:
                assert err == ""


def test_wrong_unit_and_missing_unit_and_near_misses():
    _g, probs = paramfile.loads("step_time_ms = 1000\nmax_hip_flexion = 30\n"
                                "kp_standing_swing_nm_per_rad = 1\nmax_hip_flexon_deg = 30\n")
    assert probs == [
        "step_time_ms: wrong unit: step_time uses s (write step_time_s)",
        "max_hip_flexion: missing unit: max_hip_flexion uses deg (write max_hip_flexion_deg)",
        "kp_standing_swing_nm_per_rad: wrong unit: kp_standing_swing uses N*m/deg "
        "(write kp_standing_swing_nm_per_deg)",
        "unknown key 'max_hip_flexon_deg' (did you mean max_hip_flexion_deg?)",
    ]


def test_subset_and_ints_or_floats_convert_like_the_firmware():
    given, probs = paramfile.loads("max_hip_flexion_deg = 30\nstep_time_s = 1.2\n"
                                   "double_stance_pct = 12.5\npilot_mass_kg = 75\n")
    assert probs == []
    assert given == {PR.P_MAX_HIP_FLEXION_DEG: 30000, PR.P_STEP_TIME_S: 1200,
                     PR.P_DOUBLE_STANCE_PCT: 1250, PR.P_PILOT_MASS_KG: 750}


def test_not_toml_and_missing_file_are_one_line_errors(tmp_path, capsys):
    f = write(tmp_path, "max_hip_flexion_deg = = 3\n")
    rc, _o, err = run(["params", "validate", f], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "not valid TOML" in err
    rc, _o, err = run(["params", "validate", str(tmp_path / "nope.toml")], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "cannot read" in err


def test_written_values_round_trip_exactly_for_every_row():
    # every stored value in range (both ends and a few inside) survives dumps -> loads
    for r in PR.TABLE:
        for stored in sorted({r[4], r[5], r[6], (r[4] + r[5]) // 2, r[4] + 1}):
            vals = list(PR.defaults())
            vals[r[0]] = stored
            given, probs = paramfile.loads(paramfile.dumps(vals, pids=[r[0]]))
            assert probs == [] and given == {r[0]: stored}, (r[1], stored)


toml_values = st.recursive(
    st.one_of(st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
              st.text(max_size=5), st.datetimes()),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                 max_size=3),
    max_leaves=5)
keys = st.one_of(st.sampled_from([r[1] for r in PR.TABLE]), st.text(max_size=30),
                 st.sampled_from([r[1][:-1] + "x" for r in PR.TABLE]))


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(keys, toml_values, max_size=8))
def test_any_document_gives_problems_never_an_exception(doc):
    given_, problems = paramfile.parse_doc(doc)
    values = paramfile.complete(given_, PR.defaults())
    problems += paramfile.check(values, given_)
    assert all(isinstance(p, str) and "\n" not in p for p in problems)
    for key in doc:
        pid = PR.by_name(key)
        assert (pid in given_) or any(paramfile._shown(key) in p for p in problems)


@settings(max_examples=30, deadline=None)
@given(st.data())
def test_in_range_sets_round_trip_through_a_file(data):
    vals = []
    for r in PR.TABLE:
        vals.append(data.draw(st.integers(r[4], r[5]), label=r[1]))
    given_, problems = paramfile.loads(paramfile.dumps(vals))
    assert problems == [] and [given_[p] for p in range(PR.N_PARAMS)] == vals


# --- diff (files) ---------------------------------------------------------------------------------

def test_diff_two_files(tmp_path, capsys):
    a = write(tmp_path, "max_hip_flexion_deg = 30\nstep_time_s = 1.2\n", "a.toml")
    b = write(tmp_path, "max_hip_flexion_deg = 30.0\nstep_time_s = 1.1\nseated_angle_deg = 95\n",
              "b.toml")
    rc, out, _e = run(["params", "diff", a, b], capsys)
    assert rc == 1
    assert "step_time_s: 1.2 (%s) != 1.1 (%s) s" % (a, b) in out
    assert "seated_angle_deg: 95 deg only in %s" % b in out
    assert "max_hip_flexion_deg" not in out
    rc, out, _e = run(["params", "diff", a, a], capsys)
    assert rc == 0 and "no differences" in out
    rc, _o, err = run(["params", "diff", a], capsys)
    assert rc == 2 and "second file or --port" in err


# --- push / pull against the device stand-in -----------------------------------------------------

def dev_values(server):
    return list(server.handler.pset.values)


def test_pull_writes_the_device_set(tmp_path, capsys):
    with DeviceServer() as dev:
        v = list(PR.defaults())
        v[PR.P_MAX_HIP_FLEXION_DEG] = 31500
        assert dev.handler.pset.stage(v) == []
        out = tmp_path / "pulled.toml"
        rc, _o, err = run(["params", "pull", "--port", dev.url, "--out", str(out)], capsys)
    assert rc == 0, err
    doc = tomllib.loads(out.read_text())
    assert doc["max_hip_flexion_deg"] == 31.5 and len(doc) == PR.N_PARAMS


def test_push_subset_applies_atomically_confirms_and_persists(tmp_path, capsys):
    with DeviceServer(key=KEY) as dev:
        v = list(PR.defaults())
        v[PR.P_SEATED_ANGLE_DEG] = 95000          # a device value the file does not mention
        assert dev.handler.pset.stage(v) == []
        f = write(tmp_path, "max_hip_flexion_deg = 30\nstep_time_s = 1.3\n")
        rc, out, err = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 0, err
        want = list(v)
        want[PR.P_MAX_HIP_FLEXION_DEG] = 30000
        want[PR.P_STEP_TIME_S] = 1300
        assert dev_values(dev) == want              # missing keys kept the DEVICE's values
        assert dev.handler.persisted() == want      # a rebooted device loads exactly this set
        assert dev.handler.set_calls == 1           # one atomic apply for the whole set
        assert dev.auth.accepted == 2               # both chunks carried a valid tag
        assert "max_hip_flexion_deg: 35 -> 30 deg" in out and "step_time_s: 1.2 -> 1.3 s" in out
        assert "device confirmed" in out
        # pushing the same file again sends nothing
        rc, out, _e = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 0 and "nothing sent" in out and dev.handler.set_calls == 1
        # and diff against the device now finds nothing
        rc, out, _e = run(["params", "diff", f, "--port", dev.url], capsys)
        assert rc == 0 and "no differences" in out


def test_push_out_of_range_refused_before_anything_is_sent(tmp_path, capsys):
    with DeviceServer(key=KEY) as dev:
        f = write(tmp_path, "max_hip_flexion_deg = 45\n")
        rc, _o, err = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 2
        assert "max_hip_flexion_deg = 45: above maximum 40 deg (allowed 20..40)" in err
        assert "nothing sent" in err.splitlines()[-1]
        assert dev.connections == 0 and dev.bytes_in == 0


def test_push_cross_rule_with_device_values_refused_without_a_set(tmp_path, capsys):
    with DeviceServer(key=KEY) as dev:
        v = list(PR.defaults())
        v[PR.P_STEP_TIME_S] = 900                  # valid on the device (20 % of 0.9 s = 180 ms)
        assert dev.handler.pset.stage(v) == []
        f = write(tmp_path, "double_stance_pct = 10\n")  # 10 % of 0.9 s = 90 ms < 150 ms lead
        rc, _o, err = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 2 and "double_stance_pct = 10: inconsistent" in err
        assert "step_time_s = 0.9 (device value, not in file)" in err
        assert dev.handler.set_calls == 0 and dev_values(dev) == v


def test_push_nak_reports_the_reason_per_key_and_changes_nothing(tmp_path, capsys):
    h = ParamHandler(refuse=lambda pairs: [(PR.P_STEP_TIME_S, PR.R_INCONSISTENT),
                                           (PR.P_MAX_HIP_FLEXION_DEG, PR.R_ABOVE_MAX)])
    with DeviceServer(handler=h, key=KEY) as dev:
        before = dev_values(dev)
        f = write(tmp_path, "max_hip_flexion_deg = 30\n")
        rc, _o, err = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 2 and len(err.strip().splitlines()) >= 1
        last = err.strip().splitlines()[-1]
        assert "device refused the set, nothing applied" in last
        assert "step_time_s: inconsistent" in last and "max_hip_flexion_deg: above_max" in last
        assert dev_values(dev) == before and dev.handler.persisted() == before


def test_push_no_answer_times_out(tmp_path, capsys):
    with DeviceServer(mute=True, key=KEY) as dev:
        f = write(tmp_path, "max_hip_flexion_deg = 30\n")
        rc, _o, err = run(["params", "push", f, "--port", dev.url, "--timeout", "0.2",
                           "--retries", "1"], capsys)
        assert rc == 2
        assert "no answer to GET_INFO" in err and "0.2 s (2 tries)" in err
        assert "Traceback" not in err
        assert dev.handler.set_calls == 0


def test_push_link_drop_mid_transfer_leaves_the_previous_set(tmp_path, capsys):
    with DeviceServer(drop_on="staged", key=KEY) as dev:
        before = dev_values(dev)
        f = write(tmp_path, "max_hip_flexion_deg = 30\nseated_angle_deg = 100\n")
        rc, _o, err = run(["params", "push", f, "--port", dev.url, "--timeout", "0.3",
                           "--retries", "0"], capsys)
        assert dev.dropped
        assert rc == 2
        last = err.strip().splitlines()[-1]
        assert "lost" in last and "(during SET_PARAMS chunk 1/2)" in last
        assert "previous set or the complete new one" in last
        # the device staged one chunk, never applied anything, and forgets the stage
        assert dev.handler.set_calls == 0 and dev_values(dev) == before
        assert dev.handler.persisted() == before


def test_pull_from_a_port_that_does_not_exist(capsys):
    rc, _o, err = run(["params", "pull", "--port", "/dev/does-not-exist-phoenix"], capsys)
    assert rc == 2 and "cannot open /dev/does-not-exist-phoenix" in err
    assert len(err.strip().splitlines()) == 1


def test_push_link_drop_before_the_applied_ack_leaves_the_complete_new_set(tmp_path, capsys):
    with DeviceServer(drop_on="applied", key=KEY) as dev:
        f = write(tmp_path, "max_hip_flexion_deg = 30\nseated_angle_deg = 100\n")
        rc, _o, err = run(["params", "push", f, "--port", dev.url, "--timeout", "0.3",
                           "--retries", "0"], capsys)
        assert dev.dropped and rc == 2
        assert "(during SET_PARAMS chunk 2/2)" in err and "pull to check" in err
        want = list(PR.defaults())
        want[PR.P_MAX_HIP_FLEXION_DEG] = 30000
        want[PR.P_SEATED_ANGLE_DEG] = 100000
        # all or nothing: the device holds the complete new set, never a part of it
        assert dev_values(dev) == want and dev.handler.persisted() == want


def test_push_lost_applied_ack_is_retried_safely(tmp_path, capsys):
    # The final chunk's ACK is lost; the retry resends the same (type, seq) and the device
    # answers from its reply cache instead of applying again.
    with DeviceServer(swallow="applied", key=KEY) as dev:
        f = write(tmp_path, "max_hip_flexion_deg = 30\n")
        rc, out, err = run(["params", "push", f, "--port", dev.url, "--timeout", "0.3",
                            "--retries", "2"], capsys)
        assert rc == 0, err
        assert dev.swallowed and dev.handler.set_calls == 1 and dev.link.app_dups >= 1
        assert dev_values(dev)[PR.P_MAX_HIP_FLEXION_DEG] == 30000


def test_push_reports_staged_or_running_and_waits_for_the_commit(tmp_path, capsys):
    # docs/fsm.md "When a new parameter set takes effect": the device accepts a set at once but
    # runs it only at the FSM's next commit point; push says which, --wait-active waits.
    with DeviceServer(key=KEY) as dev:
        h = dev.handler
        f = write(tmp_path, "max_hip_flexion_deg = 30\n")
        rc, out, err = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 0, err
        assert "running (running_seq %d" % h.pset.generation in out

        # a device mid-step: the new set stays staged until standing / static split stance
        h.commit_at = h.pset.generation
        h.status["state"] = 9                                  # single stance
        h.status["commit_states"] = (1 << 5) | (1 << 8)
        f = write(tmp_path, "max_hip_flexion_deg = 31\n")
        rc, out, err = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 0, err
        assert ("staged, takes effect at the next standing or static split stance "
                "(device now in single stance" in out)

        # --wait-active gives up with exit 1 when the commit point never comes
        f = write(tmp_path, "max_hip_flexion_deg = 32\n")
        rc, out, err = run(["params", "push", f, "--port", dev.url, "--wait-active", "0.4"],
                           capsys)
        assert rc == 1 and "not running after 0.4 s" in out

        # ... and returns as soon as the device switches to the set
        f = write(tmp_path, "max_hip_flexion_deg = 33\n")
        timer = threading.Timer(0.5, lambda: setattr(h, "commit_at", None))
        timer.start()
        rc, out, err = run(["params", "push", f, "--port", dev.url, "--wait-active", "20"],
                           capsys)
        timer.join()
        assert rc == 0, err
        assert "running (running_seq %d" % h.pset.generation in out
        assert "waiting (--wait-active)" in err


def test_inconsistent_says_which_rule_and_why():
    """Issue 14: a 1.95 m pilot with derived lengths was refused with only "inconsistent".  The
    seed's brace range (Sec. 2.3: tibia 13.6-21.6 in = 0.345-0.549 m) and Appendix A's shank of
    0.285 H give 0.556 m at 1.95 m: the message must name the derived length, the range and the
    way out (enter the measured length)."""
    from firmware import params as P
    from host_tools import paramfile as PF
    v = P.defaults()
    v[P.P_PILOT_HEIGHT_M] = P.from_value(P.P_PILOT_HEIGHT_M, 1.95)
    text = "\n".join(PF.check(v))
    assert "shank_length_m derived from pilot_height_m = 1.95 m" in text
    assert "0.556 m" in text and "0.345..0.549 m" in text
    assert "enter the measured shank_length_m" in text
    v[P.P_SHANK_LENGTH_M] = P.from_value(P.P_SHANK_LENGTH_M, 0.54)
    assert PF.check(v) == []
    # the double-stance / lock-lead rule gives the double stance time it computed
    v = P.defaults()
    v[P.P_STEP_TIME_S] = P.from_value(P.P_STEP_TIME_S, 1.0)
    v[P.P_DOUBLE_STANCE_PCT] = P.from_value(P.P_DOUBLE_STANCE_PCT, 10)
    text = "\n".join(PF.check(v))
    assert "= 100 ms, shorter than knee_lock_lead_ms = 150 ms" in text


def test_bench_scenario_refusal_explains(tmp_path, capsys):
    """`python -m hil_bench run` with such [params]: exit 2, the same explanation, no traceback."""
    from hil_bench.__main__ import main
    sc = tmp_path / "tall.toml"
    sc.write_text('name = "tall"\n[[step]]\nwhen = "seated"\nafter_ms = 10\nnote = "x"\n'
                  '[params]\npilot_height_m = 1.95\npilot_mass_kg = 110\n')
    rc = main(["run", "--scenario", str(sc), "--quiet", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "enter the measured shank_length_m" in err and "Traceback" not in err
