"""Segment lengths, masses, centres of mass and inertias of pilot + exoskeleton.

Seed Appendix A: the simulation parameters come from the pilot's height and mass only, using
the proportions of Bartel (Orthopaedic Biomechanics, pp. 49-50) and Winter (Tables A.1, A.2):

    part        length/H   mass/M   CoM from distal end / length   radius of gyration / length
    foot        0.130      (in shank)
    leg shank   0.285      0.061    0.394                          0.416
    thigh       0.245      0.100    0.567                          0.323
    torso       0.470      0.678    0.626                          0.496

The "leg shank" is Winter's *foot and leg* segment (0.061 M), i.e. the foot is lumped into the
shank as in seed Section 3.1 (ankle locked at a right angle).  Its length 0.285 H is knee height
above the floor, so the shank's distal end is the sole: the heel point.  The toe is
``foot_length`` ahead of the heel along the sole (Appendix C, Eq. C.4, uses exactly this
geometry: toe-to-hip = sqrt(foot^2 + (shank + thigh)^2)).

For the torso the "distal" reference point of the seed is the hip (Tzafestas' d3 is measured
from the hip, Appendix B Eq. B.4), so ``com_from_distal`` of the torso is its CoM height above
the hip joint.

Two things in Table A.2 do not reproduce from its own proportions and are recomputed here:

* the "Radius of Gyration (m)" row holds the *proportions* (0.416, 0.323, 0.496), not metres;
* the shank inertia printed as 0.228 kg m^2 does not follow from 4.9227 kg and 0.416 x 0.4987 m
  (that gives 0.212 kg m^2); thigh (0.155) and torso (9.106) do reproduce.  We use the formula
  m (k L)^2 for all three (``seed_table_a2()`` returns the printed numbers for comparison).

The exoskeleton (seed Ch. 2: "The Phoenix weighs only 26 pounds" = 11.79 kg) is distributed
over the segments by ``EXO_DISTRIBUTION`` below; the seed gives no breakdown, so the split is an
engineering estimate (documented in docs/plant.md).  ``with_exo=False`` gives the pure seed
(pilot-only) model used by the Appendix B cross-checks.
"""

from dataclasses import dataclass, field, replace

LB_TO_KG = 0.45359237
EXO_MASS_KG = 26.0 * LB_TO_KG  # seed Ch. 2

# Appendix A proportions: (length / height, mass / mass, CoM from distal / length, k / length)
SEED_PROPORTIONS = {
    "foot": (0.130, 0.0, 0.0, 0.0),
    "shank": (0.285, 0.061, 0.394, 0.416),
    "thigh": (0.245, 0.100, 0.567, 0.323),
    "torso": (0.470, 0.678, 0.626, 0.496),
}

# Shoulder (gleno-humeral) height above the hip joint (greater trochanter) from Winter's segment
# height proportions: 0.818 H - 0.530 H.  Where the pilot model's crutch forces act.
SHOULDER_ABOVE_HIP_PER_H = 0.818 - 0.530

# How the 26 lb device is split (fractions of the exoskeleton mass; sum = 1).  Each part is
# (segment, fraction, CoM from the segment's distal end as a fraction of its length (torso:
# height above hip in metres, see below), shape).  Estimates, not measurements:
#  * two hip actuators (BLDC + 100:1 harmonic drive, 1.8 in thick, Ch. 2.3) sit on the torso
#    frame at the hip joints: 11 % each;
#  * back frame, battery, electronics and cushion (Ch. 2.1, 2.5): 28.8 %, CoM 0.25 m above hip;
#  * each thigh brace with the knee clutch and its stepper (Ch. 2.2, 2.4): 14.4 %, CoM at 45 % of
#    the thigh length from the knee (the knee mechanism sits low);
#  * each shank brace with the foot plate: 10.2 %, CoM at 35 % of the shank length from the sole.
EXO_DISTRIBUTION = {
    "hip_actuators": 0.22,  # both, on the torso body at the hip axis
    "torso_frame": 0.288,
    "thigh_brace": 0.144,  # each leg
    "shank_brace": 0.102,  # each leg
}
TORSO_FRAME_COM_ABOVE_HIP_M = 0.25
TORSO_FRAME_LENGTH_M = 0.5  # modelled as a slender rod for its own inertia
HIP_ACTUATOR_RADIUS_M = 0.06  # each actuator a disc about its axis: m r^2 / 2
THIGH_BRACE_COM_FROM_KNEE = 0.45
SHANK_BRACE_COM_FROM_SOLE = 0.35
BRACE_LENGTH_FRACTION = 0.8  # braces are rods covering 80 % of their segment


# The pilots the Phoenix is built for: the seed's universal leg braces "fit from the 5th
# percentile to the 95th percentile" (Ch. 2.2).  The seed gives no numbers; these are the usual
# adult stature figures (US adults: 5th-percentile woman about 1.52 m, 95th-percentile man about
# 1.88 m) and the masses of body-mass indices 19-30 at those heights, clipped.  An engineering
# range for the walk campaign (hil_bench/walk_campaign.py), not a measured distribution.
SIZE_RANGE = {"height_m": (1.52, 1.88), "mass_kg": (45.0, 105.0)}


@dataclass(frozen=True)
class Segment:
    """One rigid link of the 5-link model (both legs use the same shank and thigh)."""

    name: str
    length_m: float
    mass_kg: float
    com_from_distal_m: float  # distal end: sole for the shank, knee for the thigh, hip for torso
    inertia_kgm2: float  # about the CoM, sagittal axis


@dataclass(frozen=True)
class Anthropometry:
    height_m: float
    mass_kg: float  # the pilot's own mass
    shank: Segment
    thigh: Segment
    torso: Segment
    foot_length_m: float
    shoulder_above_hip_m: float
    exo_mass_kg: float
    # The heel is this far behind the shank axis (the ankle); the toe is foot_length - heel
    # ahead of it.  The seed's kinematic figures put the shank on the heel (offset 0); a real
    # foot has the ankle about a fifth of the foot length ahead of the heel, and without that
    # an upright pilot with vertical legs stands with the CoM exactly over the heel edge.
    heel_offset_m: float = 0.05
    # radii of the collision shapes (visual/contact only, no effect on mass properties)
    radii: dict = field(default_factory=lambda: {
        "foot": 0.02, "shank": 0.05, "thigh": 0.075, "pelvis": 0.085, "torso": 0.14, "head": 0.11,
    })

    @property
    def total_mass_kg(self):
        return self.shank.mass_kg * 2 + self.thigh.mass_kg * 2 + self.torso.mass_kg

    @property
    def body_weight_n(self):
        """Weight of pilot + device (what the ground and crutches carry)."""
        return self.total_mass_kg * 9.81

    @property
    def toe_ahead_of_ankle_m(self):
        """Horizontal toe distance ahead of the shank axis (Appendix C's l_foot for this plant)."""
        return self.foot_length_m - self.heel_offset_m

    @property
    def standing_hip_height_m(self):
        return self.shank.length_m + self.thigh.length_m

    def scaled(self, **lengths):
        """Copy with some segment lengths replaced (the other quantities keep their proportions)."""
        return from_height_mass(self.height_m, self.mass_kg, with_exo=self.exo_mass_kg > 0,
                                exo_mass_kg=self.exo_mass_kg or EXO_MASS_KG,
                                heel_offset_m=self.heel_offset_m, **lengths)


def _pilot_segment(name, height, mass, length=None):
    lh, mm, com, k = SEED_PROPORTIONS[name]
    length = lh * height if not length else float(length)
    m = mm * mass
    return Segment(name, length, m, com * length, m * (k * length) ** 2)


def _combine(seg, parts):
    """Add point/rod parts [(mass, com_from_distal, own_inertia)] to a pilot segment."""
    m = seg.mass_kg + sum(p[0] for p in parts)
    if m <= 0:
        return seg
    d = (seg.mass_kg * seg.com_from_distal_m + sum(p[0] * p[1] for p in parts)) / m
    inertia = seg.inertia_kgm2 + seg.mass_kg * (seg.com_from_distal_m - d) ** 2
    for pm, pd, pi in parts:
        inertia += pi + pm * (pd - d) ** 2
    return replace(seg, mass_kg=m, com_from_distal_m=d, inertia_kgm2=inertia)


def from_height_mass(height_m=1.75, mass_kg=80.7, thigh_length_m=0.0, shank_length_m=0.0,
                     foot_length_m=0.0, with_exo=True, exo_mass_kg=EXO_MASS_KG,
                     heel_offset_m=0.05):
    """Appendix A parameters from height and mass; a length of 0 (or None) means 'from height'.

    The parameter table (`pilot_height_m`, `pilot_mass_kg`, `thigh_length_m`, `shank_length_m`,
    `foot_length_m`) uses the same 0 = derive convention.
    """
    if not (0.5 < height_m < 2.6) or not (10.0 < mass_kg < 300.0):
        raise ValueError("implausible pilot height %.3f m / mass %.1f kg" % (height_m, mass_kg))
    shank = _pilot_segment("shank", height_m, mass_kg, shank_length_m)
    thigh = _pilot_segment("thigh", height_m, mass_kg, thigh_length_m)
    torso = _pilot_segment("torso", height_m, mass_kg)
    foot = float(foot_length_m) if foot_length_m else SEED_PROPORTIONS["foot"][0] * height_m
    exo = float(exo_mass_kg) if with_exo else 0.0
    if exo > 0:
        e = EXO_DISTRIBUTION
        act = e["hip_actuators"] * exo
        frame = e["torso_frame"] * exo
        tb = e["thigh_brace"] * exo
        sb = e["shank_brace"] * exo

        def rod(m, length):
            return m * (BRACE_LENGTH_FRACTION * length) ** 2 / 12.0

        torso = _combine(torso, [
            (act, 0.0, act * HIP_ACTUATOR_RADIUS_M ** 2 / 2.0),
            (frame, TORSO_FRAME_COM_ABOVE_HIP_M, frame * TORSO_FRAME_LENGTH_M ** 2 / 12.0),
        ])
        thigh = _combine(thigh, [(tb, THIGH_BRACE_COM_FROM_KNEE * thigh.length_m,
                                  rod(tb, thigh.length_m))])
        shank = _combine(shank, [(sb, SHANK_BRACE_COM_FROM_SOLE * shank.length_m,
                                  rod(sb, shank.length_m))])
    return Anthropometry(height_m=float(height_m), mass_kg=float(mass_kg), shank=shank,
                         thigh=thigh, torso=torso, foot_length_m=foot,
                         shoulder_above_hip_m=SHOULDER_ABOVE_HIP_PER_H * height_m,
                         exo_mass_kg=exo, heel_offset_m=float(heel_offset_m))


def default(with_exo=True):
    """The seed's average male (Appendix A: 1.75 m, 80.7 kg), with the device by default."""
    return from_height_mass(1.75, 80.7, with_exo=with_exo)


def seed_table_a2():
    """The numbers printed in seed Tables A.1/A.2 for the 1.75 m / 80.7 kg pilot (for tests)."""
    return {
        "length": {"foot": 0.2275, "shank": 0.4987, "thigh": 0.4287, "torso": 0.8225},
        "mass": {"shank": 4.9227, "thigh": 8.070, "torso": 54.715},
        "com_from_distal": {"shank": 0.197, "thigh": 0.243, "torso": 0.515},
        "inertia": {"shank": 0.228, "thigh": 0.155, "torso": 9.106},
    }


def describe(a):
    """Rows (name, length, mass, com, inertia) for docs and reports."""
    return [(s.name, s.length_m, s.mass_kg, s.com_from_distal_m, s.inertia_kgm2)
            for s in (a.shank, a.thigh, a.torso)]


if __name__ == "__main__":  # pragma: no cover - quick look
    for exo in (False, True):
        a = default(exo)
        print("with_exo=%s total %.2f kg" % (exo, a.total_mass_kg))
        for row in describe(a):
            print("  %-6s L=%.4f m=%.3f d=%.4f I=%.4f" % row)
    print("shoulder above hip %.3f m" % default().shoulder_above_hip_m)
