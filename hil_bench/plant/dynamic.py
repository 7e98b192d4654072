"""The dynamic bench plant: pilot + Phoenix as a MuJoCo 5-link sagittal biped.

What it models (seed references in brackets):

* links, masses, inertias from `anthropometry` [App. A + 26 lb device, Ch. 2];
* hip motors: torque commanded by the drive twin, saturated at +-152 N m, reflected rotor
  inertia of the 100:1 harmonic drive, Coulomb + viscous friction, hard stops -40/+130 deg
  [Ch. 2.3] (constants in `mujoco_model`);
* knees: extension stop at 0 deg; the wrap-spring clutch [Ch. 2.4] as a *ratchet on the joint
  limit*: while engaged, the upper (flexion) bound of the knee range is pulled down to the
  current angle every physics step, so the knee can extend (the bound follows it) but never
  flex; at the extension stop both bounds meet and the joint is rigid.  Disengaged, the bound
  is the anatomical 140 deg.  The 100-200 ms actuation delay is the stepper twin's business.
* feet: heel and toe spheres on a ground plane with friction; a chair box for the seated
  states;
* the pilot (`PilotModel`): bounded crutch forces at the shoulders and a bounded torso torque,
  a feedback law that never touches joint positions; its effort is integrated and reported.

Interface (shared with `ideal.IdealPlant`): see `hil_bench.plant.__init__`.
"""

from collections import namedtuple
import math

import mujoco
import numpy as np

from . import anthropometry as _anthro
from . import mujoco_model as _mm

FootContact = namedtuple("FootContact", "heel toe heel_force_n toe_force_n")
LEFT, RIGHT = 0, 1
_SIDES = ("l", "r")
FALL_TORSO_DEG = 45.0
CONTACT_MIN_N = 1.0  # a foot point "touches" above this normal force
_KNEES_SIT = math.radians(5.0)  # both knees beyond this off the seat: the pilot is sitting down


class PilotModel:
    """Bounded feedback law for what a paraplegic pilot does with crutches and trunk.

    Seed Section 5.2: "the pilot can provide input at the torso with abdominal muscles and
    weight-shifting with the use of crutches ... modeled simply as a torque input at the
    torso".  We add the crutches as forces where they meet the body (applied at the shoulder
    point of the torso), because that is how weight shifting and pushing up reach the body.
    The law never sets a joint position and never holds the pelvis in space: every output is a
    saturated force or torque, and the time integral of each is reported (`effort`).

    Bounds (BW = (pilot + device) weight): crutch vertical force 0 .. 0.5 BW for both crutches
    together (a crutch only pushes), horizontal |Fx| <= 0.2 BW and |Fx| <= tan(30 deg) Fz (a
    crutch is a strut leaning at most 30 deg: pushing sideways needs weight on it, so Fz is
    raised to |Fx| / tan(30 deg) when needed, within its own bound); torso torque |T| <= 40 N m.

    What the pilot does, by situation (mode 'auto'; inferred from what a pilot feels, not from
    the firmware's state):

    * 'seated' (pelvis on the seat, hips not extending): no crutch force; the trunk goes along
      with the device (damping only) but resists leaning back beyond -10 deg or forward beyond
      40 deg.  Bent forward > 15 deg the pilot pre-loads the crutches with 0.1 BW (seed 4.4:
      bent forward is where the crutches are positioned for a stable stand-up).
    * 'stand_up' (on the seat, hips extending faster than 6 deg/s, trunk leaning > 10 deg;
      held until the hips are within 5 cm of standing height or the knees are straight, or
      the pilot sits back): push on the crutches as hard as allowed (sit-to-stand with
      hip-only actuation needs the arms: the hip torque is internal to the torso+thigh
      subsystem and cannot by itself extend a 90 deg knee), horizontal force towards the
      feet, trunk as in 'seated'.
    * 'upright' (off the seat): torso PD toward `torso_target_deg` (0 = upright) with a 5 deg
      deadband; Fz = BW (0.1 + 5/m * max(0, z_ref - z_hip) + 1 s/m * max(0, -vz_hip)); Fx =
      -BW (4/m * dead(x_com - x_support, 3 cm) + 0.5 s/m * v_away), x_support = middle
      between the two feet (the swing foot too: weight shifts toward where it will land),
      v_away = pelvis velocity when it moves the CoM away from there.
    * 'sit_down'' (off the seat, both knees flexed > 5 deg or both hips flexing together faster
      than 15 deg/s - walking moves the hips in opposite directions): the pilot lowers
      himself/herself back onto the chair: torso PD as 'upright', vertical force only to slow
      the descent (0.1 BW + 1 s/m * descent speed), horizontal force moving the CoM back to 15
      cm behind the feet (toward the seat: with straight knees and rigid ankles the knees only
      start to bend once the load line passes behind them).

    Modes 'seated', 'stand_up', 'upright', 'sit_down' and 'off' (no pilot at all) can be
    forced via `mode`.

    `intent` is what the pilot has decided, which a real pilot knows because he or she pressed
    the button: None (not known: infer everything from the body, as above), "stand_up" (the
    pilot commanded standing up: the hip extension that follows is a stand-up) or "stay" (the
    pilot did not: hips extending while bent forward on the seat are the bent-to-seated abort,
    seed Sec. 4.5, and the pilot must not push up off the chair).  Only the seated -> stand_up
    decision reads it; the bench sets it from the pilot's own button presses
    (hil_bench/plant/pilot_intent.py).
    """

    MODES = ("auto", "seated", "stand_up", "upright", "sit_down", "off")

    def __init__(self, body_weight_n, standing_hip_height_m, torque_max_nm=40.0,
                 fz_max_bw=0.5, fx_max_bw=0.2, crutch_max_lean_deg=30.0, share_bw=0.1,
                 kz_per_m=5.0, dz_s_per_m=1.0, kx_per_m=4.0, dx_s_per_m=0.5,
                 x_deadband_m=0.03, torso_kp_nm_per_rad=400.0, torso_kd_nms_per_rad=60.0,
                 torso_deadband_deg=5.0, seated_back_deg=-10.0, seated_fwd_deg=40.0,
                 preload_lean_deg=15.0, seated_lean_bw=0.25, stand_up_rate_deg_s=6.0, stand_up_lean_deg=10.0,
                 sit_back_m=0.15, sit_rate_deg_s=15.0, mode="auto"):
        if mode not in self.MODES:
            raise ValueError("pilot mode must be one of %s" % (self.MODES,))
        self.bw = float(body_weight_n)
        self.z_ref = float(standing_hip_height_m) - 0.02
        self.torque_max = torque_max_nm
        self.fz_max = fz_max_bw * self.bw
        self.fx_max = fx_max_bw * self.bw
        self.cone = math.tan(math.radians(crutch_max_lean_deg))
        self.share = share_bw
        self.kz, self.dz, self.kx, self.dx = kz_per_m, dz_s_per_m, kx_per_m, dx_s_per_m
        self.x_deadband = x_deadband_m
        self.kp, self.kd = torso_kp_nm_per_rad, torso_kd_nms_per_rad
        self.deadband = math.radians(torso_deadband_deg)
        self.seated_band = (math.radians(seated_back_deg), math.radians(seated_fwd_deg))
        self.preload_lean = math.radians(preload_lean_deg)
        self.seated_lean = seated_lean_bw
        self.stand_up_rate = math.radians(stand_up_rate_deg_s)
        self.stand_up_lean = math.radians(stand_up_lean_deg)
        self.sit_back = sit_back_m
        self.sit_rate = math.radians(sit_rate_deg_s)
        self.mode = mode
        self.intent = None
        self.walk_lean = "double"   # walking: CoM toward the front foot in "double" support only
        self.torso_target_deg = 0.0
        self.reset_effort()

    def reset_effort(self):
        self.impulse_n_s = 0.0
        self.torque_sq_s = 0.0
        self.time_s = 0.0
        self.peak_force_n = 0.0
        self.peak_torque_nm = 0.0
        self.saturated_s = 0.0
        self.assist_s = 0.0
        self.mode_s = {}
        self._standing_up = False
        self._upright_seen = False

    @staticmethod
    def _dead(x, band):
        return x - band if x > band else (x + band if x < -band else 0.0)

    def _sat(self, x, lim):
        return lim if x > lim else (-lim if x < -lim else x)

    def _situation(self, pitch, z_hip, hip_rate, seated, knees_flexed, hips_flexing=False):
        if self.mode != "auto":
            return self.mode
        if not seated:
            if self._standing_up:
                if knees_flexed:
                    return "stand_up"
                self._standing_up = False
            if self._upright_seen and (knees_flexed or hips_flexing):
                return "sit_down"  # only from standing: knees are flexed while rising too
            if not knees_flexed:
                self._upright_seen = True
            return "upright"
        self._upright_seen = False
        if (hip_rate < -self.stand_up_rate and pitch > self.stand_up_lean
                and self.intent != "stay"):
            self._standing_up = True
        elif hip_rate > self.stand_up_rate or pitch < 0.0:
            self._standing_up = False  # sitting back / aborted
        return "stand_up" if self._standing_up else "seated"

    def law(self, pitch, pitch_rate, z_hip, vz_hip, vx_hip, x_com, x_support, seated,
            hip_rate=0.0, knees_flexed=False, min_hip_rate=0.0):
        """(Fx, Fz, T, mode_used) for the current state (SI units, world frame, + forward)."""
        mode = self._situation(pitch, z_hip, hip_rate, seated, knees_flexed,
                               min_hip_rate > self.sit_rate)
        if mode == "off":
            return 0.0, 0.0, 0.0, mode
        lo, hi = self.seated_band
        if mode in ("upright", "sit_down"):
            target = math.radians(self.torso_target_deg)
            T = -self.kp * self._dead(pitch - target, self.deadband) - self.kd * pitch_rate
        else:
            over = pitch - hi if pitch > hi else (pitch - lo if pitch < lo else 0.0)
            T = -self.kp * over - self.kd * pitch_rate
        T = self._sat(T, self.torque_max)
        if mode == "seated":
            Fz = self.seated_lean * self.bw if pitch > self.preload_lean else 0.0
            return 0.0, Fz, T, mode
        ex = x_com - x_support
        if mode == "sit_down":
            fz = self.share + self.dz * max(0.0, -vz_hip)
            fx = -self.kx * self._dead(ex + self.sit_back, self.x_deadband)
        elif mode == "stand_up":
            fz = self.fz_max / self.bw
            fx = -self.kx * self._dead(ex, self.x_deadband)
        else:
            fz = (self.share + self.kz * max(0.0, self.z_ref - z_hip)
                  + self.dz * max(0.0, -vz_hip))
            away = vx_hip if vx_hip * ex > 0.0 else 0.0
            fx = -(self.kx * self._dead(ex, self.x_deadband) + self.dx * away)
        Fz = min(self.fz_max, fz * self.bw)
        Fx = self._sat(fx * self.bw, self.fx_max)
        Fz = min(self.fz_max, max(Fz, abs(Fx) / self.cone))
        Fx = self._sat(Fx, self.cone * Fz)
        return Fx, Fz, T, mode

    def account(self, Fx, Fz, T, dt, mode=None):
        if mode is not None:
            self.mode_s[mode] = self.mode_s.get(mode, 0.0) + dt
        f = math.hypot(Fx, Fz)
        self.impulse_n_s += f * dt
        self.torque_sq_s += T * T * dt
        self.time_s += dt
        self.peak_force_n = max(self.peak_force_n, f)
        self.peak_torque_nm = max(self.peak_torque_nm, abs(T))
        if f >= 0.999 * self.fz_max or abs(T) >= 0.999 * self.torque_max:
            self.saturated_s += dt
        if f > 0.0:
            self.assist_s += dt

    def effort(self):
        t = self.time_s
        return {
            "crutch_impulse_bw_s": self.impulse_n_s / self.bw,
            "crutch_mean_bw": (self.impulse_n_s / self.bw / t) if t > 0 else 0.0,
            "crutch_peak_bw": self.peak_force_n / self.bw,
            "torso_torque_rms_nm": math.sqrt(self.torque_sq_s / t) if t > 0 else 0.0,
            "torso_torque_peak_nm": self.peak_torque_nm,
            "saturated_fraction": (self.saturated_s / t) if t > 0 else 0.0,
            "crutch_active_fraction": (self.assist_s / t) if t > 0 else 0.0,
            "time_s": t,
            "mode_time_s": dict(self.mode_s),
            "bounds": {"crutch_fz_max_bw": self.fz_max / self.bw,
                       "crutch_fx_max_bw": self.fx_max / self.bw,
                       "torso_torque_max_nm": self.torque_max},
        }


class DynamicPlant:
    """MuJoCo plant.  ``Plant(anthro, seed=0, dt=0.001)``; ``step(dt)`` advances physics."""

    def __init__(self, anthro=None, seed=0, dt=0.001, timestep=0.0005, posture="seated",
                 pilot=None, fall_torso_deg=FALL_TORSO_DEG, pilot_period_s=0.002, **model_kw):
        self.anthro = anthro if anthro is not None else _anthro.default()
        self.dt = float(dt)
        self.rng = np.random.default_rng(seed)
        self.timestep = float(timestep)
        self.xml = _mm.floating_mjcf(self.anthro, timestep=self.timestep, **model_kw)
        self.model, self.data = _mm.load(self.xml)
        # the state arrays, held: MjData's buffers live as long as `data`, and the twins read
        # the joints ~15 times per tick through the accessors below (bench speed, issue 13)
        self._qpos, self._qvel = self.data.qpos, self.data.qvel
        m = self.model
        self.pilot = pilot if pilot is not None else PilotModel(
            self.anthro.body_weight_n, self.anthro.standing_hip_height_m)
        self.fall_torso_deg = fall_torso_deg
        self.pilot_period_s = float(pilot_period_s)

        def jid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

        def gid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

        def bid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

        self._j_hip = [jid("hip_" + s) for s in _SIDES]
        self._j_knee = [jid("knee_" + s) for s in _SIDES]
        self._q_hip = [int(m.jnt_qposadr[j]) for j in self._j_hip]
        self._q_knee = [int(m.jnt_qposadr[j]) for j in self._j_knee]
        self._v_hip = [int(m.jnt_dofadr[j]) for j in self._j_hip]
        self._v_knee = [int(m.jnt_dofadr[j]) for j in self._j_knee]
        self._q_x, self._q_z, self._q_pitch = 0, 1, 2
        self._g_floor = gid("floor")
        self._g_chair = gid("chair")
        self._g_heel = [gid("heel_" + s) for s in _SIDES]
        self._g_toe = [gid("toe_" + s) for s in _SIDES]
        self._foot_geoms = set(self._g_heel + self._g_toe)
        self._seat_geoms = {gid("pelvis"), gid("thigh_l"), gid("thigh_r")}
        self._b_torso = bid("torso")
        self._b_shank = [bid("shank_" + s) for s in _SIDES]
        self._s_shoulder = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "shoulder")
        self._s_sole = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "sole_" + s) for s in _SIDES]
        self._knee_max = math.radians(_mm.KNEE_RANGE_DEG[1])
        self._geom_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i)
                            for i in range(m.ngeom)]
        self._force6 = np.zeros(6)
        self._seat = _mm.seat_geometry(self.anthro) if self._g_chair >= 0 else None
        self.reset(posture)

    # -- setup ------------------------------------------------------------------------------
    def reset(self, posture="seated", hip_deg=None, knee_deg=None, torso_deg=0.0):
        """Put the pilot in a posture at rest: 'seated' (on the chair, hips/knees 90 deg) or
        'standing' (in front of the chair, knees straight, feet flat).  Clutches engaged."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        a = self.anthro
        lt, ls = a.thigh.length_m, a.shank.length_m
        pitch = math.radians(torso_deg)
        if posture == "seated":
            hip = math.radians(90.0 if hip_deg is None else hip_deg)
            knee = math.radians(90.0 if knee_deg is None else knee_deg)
            x_hip = 0.0  # the seat is built around the seated hip at x = 0
        elif posture == "standing":
            # feet flat + straight knees + rigid ankles: legs vertical, so the torso pitch
            # equals the hip flexion.  Feet where they were when seated (sit down = chair).
            pitch = math.radians(torso_deg if hip_deg is None else hip_deg)
            hip, knee = pitch, 0.0
            x_hip = lt
        else:
            raise ValueError("posture must be 'seated' or 'standing', not %r" % (posture,))
        # sole on the floor: z_hip = lt cos(hip - pitch) + ls cos(knee - hip + pitch)
        d.qpos[self._q_x] = x_hip
        d.qpos[self._q_z] = lt * math.cos(hip - pitch) + ls * math.cos(knee - hip + pitch)
        d.qpos[self._q_pitch] = pitch
        for leg in (LEFT, RIGHT):
            d.qpos[self._q_hip[leg]] = hip
            d.qpos[self._q_knee[leg]] = knee
        self._tau = [0.0, 0.0]
        self._engaged = [True, True]
        for leg in (LEFT, RIGHT):
            m.jnt_range[self._j_knee[leg], 1] = max(0.0, knee)
        mujoco.mj_forward(m, d)
        self.pilot.reset_effort()
        self._fall = None
        self._nstep = 0
        self._cache = {}
        self._pilot_out = (0.0, 0.0, 0.0, "off")
        self._next_pilot = 0.0
        self.posture = posture

    # -- inputs -----------------------------------------------------------------------------
    def set_hip_torque(self, leg, tau_nm):
        """Torque at the hip output (after the 100:1 drive), + = flexion; saturated at 152."""
        lim = _mm.HIP_TORQUE_LIMIT_NM
        self._tau[leg] = max(-lim, min(lim, float(tau_nm)))

    def set_knee_clutch(self, leg, engaged):
        engaged = bool(engaged)
        if engaged and not self._engaged[leg]:
            q = self.data.qpos[self._q_knee[leg]]
            self.model.jnt_range[self._j_knee[leg], 1] = min(self._knee_max, max(0.0, q))
        elif not engaged:
            self.model.jnt_range[self._j_knee[leg], 1] = self._knee_max
        self._engaged[leg] = engaged

    # -- physics ----------------------------------------------------------------------------
    def step(self, dt=None):
        """Advance by dt (default: the constructor's dt) in MuJoCo steps of `timestep`.

        The clutch ratchet is applied once per call (the knee can at most re-flex by what it
        extended within this call, <0.5 deg at 1 ms); the pilot law runs every
        `pilot_period_s` (default 2 ms: a human's control is far slower) with its output held.
        """
        dt = self.dt if dt is None else float(dt)
        n = max(1, int(round(dt / self.timestep)))
        m, d = self.model, self.data
        d.ctrl[0], d.ctrl[1] = self._tau
        rng = m.jnt_range
        for leg in (LEFT, RIGHT):
            if self._engaged[leg]:
                j = self._j_knee[leg]
                q = d.qpos[self._q_knee[leg]]
                if q < rng[j, 1]:
                    rng[j, 1] = q if q > 0.0 else 0.0
        if d.time >= self._next_pilot:
            self._apply_pilot()
            self._next_pilot = d.time + self.pilot_period_s - 0.5 * self.timestep
        mujoco.mj_step(m, d, n)
        Fx, Fz, T, mode = self._pilot_out
        self.pilot.account(Fx, Fz, T, n * self.timestep, mode)
        self._nstep += 1
        self._cache.clear()
        if self._fall is None:
            self._check_fall()

    def _apply_pilot(self):
        d = self.data
        # Where the pilot wants the CoM: between the two feet (both feet, also the one in
        # the air: in single stance that shifts the weight toward where the swing foot will
        # land, which is how a crutch walker progresses; standing it is the middle of the feet).
        xs = [0.5 * (d.geom_xpos[self._g_heel[leg], 0] + d.geom_xpos[self._g_toe[leg], 0])
              for leg in (LEFT, RIGHT)]
        x_support = sum(xs) / len(xs)
        if self.pilot.intent == "walk":
            # Walking on (forward held): the pilot leans into the progression, the CoM toward
            # the front foot: in double support that loads the front leg (the next stance leg)
            # so the back leg is unloaded before its knee is unlocked for the swing; in single
            # support it is the stance foot until the swing foot passes it, then where the swing
            # foot will land (a crutch walker shifts the weight forward before lifting a foot).
            fc = self.foot_contacts()
            both_down = (fc[LEFT].heel or fc[LEFT].toe) and (fc[RIGHT].heel or fc[RIGHT].toe)
            if both_down or self.pilot.walk_lean == "always":
                x_support = max(xs)
        elif self.pilot.intent == "feet_together" and abs(xs[LEFT] - xs[RIGHT]) > 0.05:
            # Seed Sec. 4.5, feet together: "It is often easier to put the pilots weight on the
            # back foot and bring the front foot backwards in this state."
            x_support = min(xs)
        q, v = d.qpos, d.qvel
        out = self.pilot.law(
            pitch=float(q[self._q_pitch]), pitch_rate=float(v[self._q_pitch]),
            z_hip=float(q[self._q_z]), vz_hip=float(v[self._q_z]), vx_hip=float(v[self._q_x]),
            x_com=float(d.subtree_com[self._b_torso, 0]), x_support=float(x_support),
            seated=self._seated(),
            hip_rate=0.5 * (d.qvel[self._v_hip[0]] + d.qvel[self._v_hip[1]]),
            knees_flexed=min(d.qpos[self._q_knee[0]], d.qpos[self._q_knee[1]]) > _KNEES_SIT,
            min_hip_rate=float(min(d.qvel[self._v_hip[0]], d.qvel[self._v_hip[1]])))
        Fx, Fz, T, _ = out
        self._pilot_out = out
        # force at the shoulder -> force + moment about the torso CoM (xfrc_applied convention)
        p = d.site_xpos[self._s_shoulder]
        c = d.xipos[self._b_torso]
        rx, rz = p[0] - c[0], p[2] - c[2]
        f = d.xfrc_applied[self._b_torso]
        f[0], f[1], f[2] = Fx, 0.0, Fz
        f[3], f[4], f[5] = 0.0, T + (rz * Fx - rx * Fz), 0.0

    def place_chair_behind(self):
        """The therapist brings the wheelchair behind a standing pilot (before sitting down
        after a walk: the chair stays where the pilot stood up otherwise).  The seat is placed
        where it was relative to the feet at the start: the seated hip a thigh length behind
        the mean ankle position.  Returns the new seated-hip x (m), or None without a chair."""
        if self._seat is None:
            return None
        d, m = self.data, self.model
        x_ankles = 0.5 * (self.foot_position_m(LEFT)[0] + self.foot_position_m(RIGHT)[0])
        x_hip = x_ankles - self.anthro.thigh.length_m
        x0, x1, top = _mm.seat_geometry(self.anthro)
        m.geom_pos[self._g_chair, 0] = x_hip + 0.5 * (x0 + x1)
        self._seat = (x_hip + x0, x_hip + x1, top)
        mujoco.mj_forward(m, d)
        return x_hip

    def _seated(self):
        """Pelvis on the seat (geometric test: cheaper than scanning contacts, and true at
        the first step when the pelvis rests exactly on the seat with zero penetration)."""
        if self._seat is None:
            return False
        x0, x1, top = self._seat
        d = self.data
        x, z = d.qpos[self._q_x], d.qpos[self._q_z]
        return x0 <= x <= x1 and z < top + self.anthro.radii["pelvis"] + 0.01

    def _check_fall(self):
        d = self.data
        pitch = math.degrees(d.qpos[self._q_pitch])
        if abs(pitch) > self.fall_torso_deg:
            self._fall = (d.time, "torso pitch %.1f deg beyond %.0f deg" % (pitch,
                                                                           self.fall_torso_deg))
            return
        floor = self._g_floor
        # the geom pairs as one list: a d.contact[i] wrapper per contact costs ~1 us (issue 7)
        for g1, g2 in d.contact.geom.tolist():
            if g1 == floor or g2 == floor:
                other = g2 if g1 == floor else g1
                if other not in self._foot_geoms:
                    self._fall = (d.time, "%s touches the floor" % self._geom_names[other])
                    return

    # -- outputs ----------------------------------------------------------------------------
    @property
    def time(self):
        return self.data.time

    def hip_angle_deg(self, leg):
        return math.degrees(self._qpos[self._q_hip[leg]])

    def hip_vel_deg_s(self, leg):
        return math.degrees(self._qvel[self._v_hip[leg]])

    def knee_angle_deg(self, leg):
        return math.degrees(self._qpos[self._q_knee[leg]])

    def knee_vel_deg_s(self, leg):
        return math.degrees(self._qvel[self._v_knee[leg]])

    def torso_pitch_deg(self):
        return math.degrees(self._qpos[self._q_pitch])

    def torso_rate_deg_s(self):
        return math.degrees(self._qvel[self._q_pitch])

    def hip_torque_nm(self, leg):
        """The torque actually applied at the hip output (after saturation)."""
        return self._tau[leg]

    def knee_clutch_engaged(self, leg):
        return self._engaged[leg]

    def foot_contacts(self):
        """[left, right] FootContact(heel, toe, heel_force_n, toe_force_n) (normal forces)."""
        c = self._cache.get("contacts")
        if c is not None:
            return c
        m, d = self.model, self.data
        forces = {g: 0.0 for g in self._foot_geoms}
        floor = self._g_floor
        for i, (g1, g2) in enumerate(d.contact.geom.tolist()):
            g = g2 if g1 == floor else (g1 if g2 == floor else -1)
            if g in forces:
                mujoco.mj_contactForce(m, d, i, self._force6)
                forces[g] += self._force6[0]
        c = [FootContact(bool(forces[self._g_heel[leg]] > CONTACT_MIN_N),
                         bool(forces[self._g_toe[leg]] > CONTACT_MIN_N),
                         float(forces[self._g_heel[leg]]), float(forces[self._g_toe[leg]]))
             for leg in (LEFT, RIGHT)]
        self._cache["contacts"] = c
        return c

    def toe_clearance_m(self, leg):
        """Height of the lowest point of the foot (heel or toe) above the floor."""
        d = self.data
        r = self.anthro.radii["foot"]
        return min(d.geom_xpos[self._g_heel[leg], 2], d.geom_xpos[self._g_toe[leg], 2]) - r

    def foot_position_m(self, leg):
        """(x, z) of the sole point under the ankle (shank axis)."""
        p = self.data.site_xpos[self._s_sole[leg]]
        return float(p[0]), float(p[2])

    def pelvis_position_m(self):
        d = self.data
        return float(d.qpos[self._q_x]), float(d.qpos[self._q_z])

    def com_position_m(self):
        c = self.data.subtree_com[self._b_torso]
        return float(c[0]), float(c[2])

    def fallen(self):
        """(True, reason, time_s) once the pilot has fallen (latched), else (False, '', None).

        Fallen = any floor contact by a geom other than a heel/toe sphere (crutches are forces
        here, not bodies; chair contacts are only possible for pelvis and thighs), or the torso
        pitched beyond 45 deg from vertical.
        """
        if self._fall is None:
            return False, "", None
        return True, self._fall[1], self._fall[0]

    def pilot_effort(self):
        e = self.pilot.effort()
        Fx, Fz, T, mode = self._pilot_out
        e["now"] = {"fx_n": Fx, "fz_n": Fz, "torso_torque_nm": T, "mode": mode}
        return e

    def knee_load_n(self, leg):
        """Axial compression through the knee joint (N, + = compressive), from the constraint
        forces of the last step (cfrc_int: force of the thigh on the shank)."""
        c = self._cache.get("rnepost")
        d = self.data
        if c is None:
            mujoco.mj_rnePostConstraint(self.model, d)
            self._cache["rnepost"] = True
        b = self._b_shank[leg]
        f = d.cfrc_int[b, 3:6]
        axis = d.xmat[b].reshape(3, 3)[:, 2]  # body z: sole -> knee
        return float(-(f @ axis))

    def energy(self):
        m, d = self.model, self.data
        mujoco.mj_energyPos(m, d)
        mujoco.mj_energyVel(m, d)
        pot, kin = float(d.energy[0]), float(d.energy[1])
        return {"kinetic_j": kin, "potential_j": pot, "total_j": kin + pot}


Plant = DynamicPlant
