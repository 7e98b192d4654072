"""The standing hold against the physics it has to hold (issue 14 item 6, docs/fsm.md "Static
holds").

With the knees locked and the feet flat the trunk (Appendix A torso, head and arms, plus the
device's frame on it) is an inverted pendulum on the two hips.  Its gravity stiffness about the
upright, m * g * c per radian, is what a P hold must exceed for the set point to be statically
stable on the device alone; the seed's loose standing P (2 N*m/deg per hip) is below it for the
default pilot, and the trunk swung between the pilot's own limits.  The masses and CoM heights
come from the plant's anthropometry (hil_bench/plant/anthropometry.py, Appendix A), not from the
firmware.
"""

import math

import pytest

from firmware import params as P
from hil_bench.plant import anthropometry as A


def _per_hip_gravity_stiffness_nm_per_deg(height_m, mass_kg):
    t = A.from_height_mass(height_m, mass_kg).torso
    return t.mass_kg * 9.81 * t.com_from_distal_m * math.pi / 180.0 / 2.0


def _range(pid):
    row = P.TABLE[pid]
    return P.to_value(pid, row[4]), P.to_value(pid, row[5])


@pytest.mark.parametrize("h_end", [0, 1])
@pytest.mark.parametrize("m_end", [0, 1])
def test_standing_p_exceeds_the_trunks_gravity_stiffness_for_every_accepted_pilot(h_end, m_end):
    # the corners of the pilot rows the table accepts (height 1.40-2.05 m, mass 40-130 kg)
    h = _range(P.P_PILOT_HEIGHT_M)[h_end]
    m = _range(P.P_PILOT_MASS_KG)[m_end]
    k = _per_hip_gravity_stiffness_nm_per_deg(h, m)
    v = P.defaults()
    for pid in (P.P_KP_STANDING_SWING_NM_PER_DEG, P.P_KP_STANDING_STANCE_NM_PER_DEG):
        assert P.to_value(pid, v[pid]) > k, (h, m, k)


def test_the_seeds_loose_p_was_below_it_for_the_default_pilot():
    # why the default changed: 2 N*m/deg per hip against ~2.5 for 1.75 m / 80.7 kg
    k = _per_hip_gravity_stiffness_nm_per_deg(1.75, 80.7)
    assert 2.3 < k < 2.7
    assert 2.0 < k


def test_the_standing_holds_are_damped_and_the_chair_holds_are_not():
    v = P.defaults()
    for pid in (P.P_KD_STANDING_SWING_NMS_PER_DEG, P.P_KD_STANDING_STANCE_NMS_PER_DEG,
                P.P_KD_STATIC_SPLIT_STANCE_SWING_NMS_PER_DEG,
                P.P_KD_STATIC_SPLIT_STANCE_STANCE_NMS_PER_DEG):
        assert v[pid] > 0
    names = P.GAIN_STATES
    for s in (names.index("seated"), names.index("bent_forward")):
        assert P.KD_PID[2 * s] == -1 and P.KD_PID[2 * s + 1] == -1
