"""The gait preview: CSV shape, continuity where the seed demands it, Table 4.1 nodes hit."""
import csv
import subprocess
import sys

import numpy as np
import pytest

from firmware import params as P
from firmware.control import gait as G
from host_tools import preview

WALK = ("single_stance", "double_stance")


@pytest.fixture(scope="module")
def run():
    rows, plan = preview.simulate()
    return {k: np.array(v) for k, v in rows.items()}, plan


def test_csv_columns_and_one_row_per_ms(tmp_path, run):
    rows, _ = run
    path = tmp_path / "p.csv"
    preview.write_csv({k: list(v) for k, v in rows.items()}, path)
    with open(path) as f:
        r = list(csv.reader(f))
    assert tuple(r[0]) == preview.COLUMNS
    t = np.array([float(x[0]) for x in r[1:]])
    assert np.allclose(np.diff(t), 0.001)
    assert set(x[1] for x in r[1:]) == set(
        "seated seated_to_bent bent_forward bent_to_seated standing_up standing sitting_down "
        "first_step static_split_stance single_stance double_stance feet_together".split())


def test_position_continuous_everywhere(run):
    rows, _ = run
    for side in ("left", "right"):
        q = rows["%s_hip_deg" % side]
        # no jump: the largest 1 ms change is a rate below 400 deg/s
        assert np.max(np.abs(np.diff(q))) < 0.4, side


def test_velocity_continuous_through_active_states_and_walking_boundaries(run):
    rows, _ = run
    st = rows["state"]
    for side in ("left", "right"):
        q = rows["%s_hip_deg" % side]
        v = np.diff(q) * 1000.0               # deg/s, v[i] between samples i and i+1
        dv = np.abs(np.diff(v))               # deg/s change per ms
        # inside any state, and across single<->double stance boundaries, velocity may change
        # only as fast as a bounded acceleration allows (< 20 deg/s per ms = 20000 deg/s^2)
        for i in range(1, len(st) - 2):
            same = st[i] == st[i + 1] == st[i - 1]
            # (a walk that starts from or stops in static split stance starts / stops the
            # front hip on its stance rate, docs/gait.md §13: not a walking edge)
            walking_edge = st[i - 1] in WALK and st[i] in WALK and st[i + 1] in WALK
            if same or walking_edge:
                assert dv[i - 1] < 20.0, (side, i, st[i - 1], st[i], st[i + 1], dv[i - 1])


def test_table_4_1_nodes_hit_at_their_times(run):
    rows, plan = run
    st = rows["state"]
    nd = plan.nodes
    t_max = nd[G.NODE_TMAX_MS]
    flex = P.to_value(P.P_MAX_HIP_FLEXION_DEG, P.defaults()[P.P_MAX_HIP_FLEXION_DEG])
    entries = [i for i in range(1, len(st)) if st[i] == "single_stance" and st[i - 1] != "single_stance"]
    assert len(entries) >= 10
    for i in entries:
        side = rows["swing_side"][i]
        swing = rows["%s_hip_deg" % side]
        # point 3: maximum hip flexion at its time, zero velocity there (a maximum)
        j = i + t_max - 1
        assert abs(swing[j] - flex) < 0.02, (i, swing[j], flex)
        assert abs(swing[j] - swing[i:i + 2 * t_max].max()) < 0.02
        # point 2 (swing start) at single stance entry = the plan's node 2 angle
        assert abs(swing[i] - nd[G.NODE_A + 2] / 1000.0) < 0.05
    for i in [k for k in range(1, len(st)) if st[k] == "double_stance" and st[k - 1] != "double_stance"]:
        side = rows["swing_side"][i]
        # point 4 (swing end) at heel strike
        assert abs(rows["%s_hip_deg" % side][i] - nd[G.NODE_A + 6] / 1000.0) < 0.05


def test_cli_bad_params_file_names_key_and_range(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("max_hip_flexion_deg = 45\n")
    r = subprocess.run([sys.executable, "-m", "host_tools", "preview", "--params", str(bad),
                        "--csv", str(tmp_path / "x.csv")], capture_output=True, text=True)
    assert r.returncode == 2
    assert "max_hip_flexion_deg" in r.stderr and "20" in r.stderr and "40" in r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_writes_csv_and_png(tmp_path):
    r = subprocess.run([sys.executable, "-m", "host_tools", "preview", "--csv", str(tmp_path / "p.csv"),
                        "--png", str(tmp_path / "p.png")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "p.png").stat().st_size > 10000
