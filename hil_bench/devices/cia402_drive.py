"""CiA 402 hip servo drive twin on the bench CAN hub (cyclic synchronous torque).

Wire authority: shared/reference/cia402_canopen.md ("FS §n"); frames are encoded and decoded
with cantools from hil_bench/dbc/phoenix.dbc, the same database the host tools use, except the
cyclic PDOs (RPDO1 in, TPDO1/TPDO2 out, ~5 frames per 1 ms tick), which go through the struct
layouts `RPDO1`, `TPDO1`, `TPDO2` below: cantools costs ~8 us per frame, a large share of a
bench tick (issue 7).  tests/host/test_cia402_twin.py checks those layouts bit for bit against
cantools with the DBC.
Domain: seed §2.3 (BLDC + 100:1 harmonic drive, 41.9 N·m continuous, 152 N·m peak at the output)
and seed §2.5 "Amplifiers" (the drive closes the current loop: the controller sees a torque
source with a small lag).

What it implements:
* NMT slave (FS §2): boot-up on power-on / reset node / reset communication, pre-operational,
  operational, stopped; heartbeat producer from 1017h (FS §3).
* Expedited SDO server (FS §4) for the objects the master configures, with the FS §4 abort
  codes (no object, no sub-index, read-only, value range, not mappable, wrong state).
* PDO configuration objects 1400h/1600h/1800h/1801h/1A00h/1A01h (FS §5).  The twin supports
  exactly the FS §5 "suggested CST set" (the layout in the DBC); any other mapping is refused
  with abort 06040041h when sub 0 is written, so a master that maps wrongly fails loudly.
* SYNC: synchronous RPDO1 data are applied, then TPDO1/TPDO2 sent (transmission type n = every
  n-th SYNC).  RPDO deadline monitoring from 1400h:5 (EMCY 8250h).
* Heartbeat consumer 1016h:1 (FS §3: bits 23..16 the producer's node-ID, 15..0 the time in ms):
  armed by the first heartbeat received from that node, EMCY 8130h when the next one is late
  (CiA 301 heartbeat consumer; re-armed when heartbeats come back).
* Lost master (an RPDO deadline or heartbeat-consumer timeout in Operation enabled) -> the
  abort connection option 6007h (FS §8): 0 no action, 1 fault, 2 disable voltage, 3 quick stop.
  Quick stop (from 6007h = 3 or the controlword, FS §6 transition 11) -> the quick stop option
  605Ah: 0 coast (Switch on disabled at once); 1..4 stop, then Switch on disabled; 5..8 stop and
  stay in Quick stop active, holding the position reached with the drive's own position loop
  (``hold_kp_nm_per_deg`` / ``hold_kd_nms_per_deg``, limited by 6072h).  The ramp itself is
  the hold's damping (the hip is slowed to a stop around where it was).
* CiA 402 power state machine (FS §6) driven by the controlword; statusword per the FS §6 masks,
  bit 12 "target torque used" in CST (FS §8).
* CST (6060h = 10): target torque 6071h (per mille of 6076h) limited by 6072h and the 152 N·m
  output peak, through the 100:1 gear (ideal, efficiency 1), then a first-order current-loop lag
  with time constant ``tau_current_s`` (default 0.5 ms, docs/drivers/can_drive.md).

Plant interface: ``applied_torque_nm`` (hip output, read by the plant) and
``set_feedback(angle_deg, vel_deg_s)`` (hip output angle / rate, from the plant).
Knobs: ``tpdo_loss_rate`` / ``drop_tpdos(n)`` (frame loss), ``heartbeat_enabled``,
``inject_fault("overcurrent" | "overtemp")`` (EMCY + Fault until ``clear_fault()``), bus-off is
a knob of the network / the master's adapter (hil_bench/can_network.py).
"""
import math
import os
import random
import struct

import cantools

DBC_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "dbc",
                        "phoenix.dbc")
_DB_CACHE = {}


def load_dbc(path=DBC_PATH):
    if path not in _DB_CACHE:
        _DB_CACHE[path] = cantools.database.load_file(path)
    return _DB_CACHE[path]


# NMT states as heartbeat bytes (FS §3)
BOOTUP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F

# power states (FS §6)
NOT_READY, SWITCH_ON_DISABLED, READY_TO_SWITCH_ON, SWITCHED_ON = 0, 1, 2, 3
OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE, FAULT = 4, 5, 6, 7
# statusword per state: state bits of the FS §6 table + voltage enabled (4) + remote (9); the
# values match the FS example words 0x0250 / 0x0231 / 0x0233 / 0x0237 / 0x0217 / 0x0218
STATUSWORD = {NOT_READY: 0x0200, SWITCH_ON_DISABLED: 0x0250, READY_TO_SWITCH_ON: 0x0231,
              SWITCHED_ON: 0x0233, OPERATION_ENABLED: 0x0237, QUICK_STOP_ACTIVE: 0x0217,
              FAULT_REACTION_ACTIVE: 0x021F, FAULT: 0x0218}
SW_TARGET_TORQUE_USED = 1 << 12

# SDO abort codes (FS §4)
ABORT_TIMEOUT = 0x05040000
ABORT_COMMAND = 0x05040001     # command specifier not valid (CiA 301; not in the FS list)
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_LENGTH = 0x06070010      # data type length mismatch (CiA 301; not in the FS list)
ABORT_NO_SUBINDEX = 0x06090011
ABORT_RANGE = 0x06090030
ABORT_STATE = 0x08000022

# EMCY (FS §9): code, error register
EMCY_FAULTS = {"overcurrent": (0x2310, 0x03), "overtemp": (0x4310, 0x09),
               "rpdo_timeout": (0x8250, 0x11), "heartbeat": (0x8130, 0x11)}

# FS §5 suggested CST set: the only mappings the twin supports
RPDO1_MAP = [0x60400010, 0x60710010]
TPDO1_MAP = [0x60410010, 0x60770010, 0x60610008]
TPDO2_MAP = [0x60640020, 0x606C0020]
_SIZES = {"u8": 1, "i8": 1, "u16": 2, "i16": 2, "u32": 4, "i32": 4}

# The cyclic PDOs as the DBC lays them out (little-endian, byte-aligned, scale 1, offset 0):
# the fast path for cantools (see the module docstring; checked against cantools in the tests).
# Out-of-range values raise struct.error where cantools would raise EncodeError.
RPDO1 = struct.Struct("<Hh")     # controlword u16, target_torque i16 (permille)
TPDO1 = struct.Struct("<Hhb")    # statusword u16, torque_actual i16 (permille), modes_display i8
TPDO2 = struct.Struct("<ii")     # position_actual i32 (inc), velocity_actual i32 (inc/s)


def _wrap_i32(x):
    return (int(round(x)) + 2 ** 31) % 2 ** 32 - 2 ** 31


class _Entry:
    __slots__ = ("kind", "access", "value", "default")

    def __init__(self, kind, access, value):
        self.kind, self.access, self.value, self.default = kind, access, value, value


class Cia402Drive:
    # CanNetwork.set_bus_off(drive, True) takes the drive off the bus like an adapter; a class
    # attribute so the hub's per-frame check does not miss (a missing attribute is slow)
    bus_off = False

    def __init__(self, network, node_id, rated_torque_mNm=419, gear=100, peak_output_nm=152.0,
                 tau_current_s=0.5e-3, pos_per_rev=409600, seed=0, dbc=None, name=None,
                 hold_kp_nm_per_deg=10.0, hold_kd_nms_per_deg=0.6, standstill_deg_s=2.0):
        self.node_id = node_id
        self.name = name or "hip_drive_%d" % node_id
        self.db = dbc or load_dbc()
        self.gear = gear
        self.rated_torque_mNm = rated_torque_mNm
        self.peak_output_nm = peak_output_nm
        self.tau_current_s = tau_current_s
        self.pos_per_rev = pos_per_rev
        # the drive's own position hold in Quick stop active (manufacturer tuning, not a CiA
        # object): stiffness and damping at the hip output
        self.hold_kp = hold_kp_nm_per_deg
        self.hold_kd = hold_kd_nms_per_deg
        self.standstill_deg_s = standstill_deg_s
        self.hold_deg = 0.0
        self.connection_losses = []              # (time_s, EMCY code, 6007h reaction)
        self.rng = random.Random(seed)
        # knobs
        self.tpdo_loss_rate = 0.0
        self.heartbeat_enabled = True
        self._drop = 0
        self._fault_condition = None
        # counters
        self.syncs = 0
        self.tpdos_sent = 0
        self.tpdos_dropped = 0
        self.rpdos = 0
        self.sdo_requests = 0
        self.sdo_aborts = 0
        self.emcy_sent = []
        self.boots = 0
        # plant side
        self.angle_deg = 0.0
        self.vel_deg_s = 0.0
        self._applied_nm = 0.0
        self.time_s = 0.0
        self._m = {fid: self.db.get_message_by_frame_id(fid) for fid in (
            0x180 + node_id, 0x200 + node_id, 0x280 + node_id, 0x080 + node_id,
            0x700 + node_id, 0x600 + node_id, 0x580 + node_id, 0x000, 0x080)}
        self.network = network
        network.attach(self)
        self.power_on()

    # ------------------------------------------------------------------ object dictionary
    def _build_od(self):
        n = self.node_id
        od = {
            (0x1000, 0): _Entry("u32", "ro", 0x00020192),     # device type: CiA 402 servo
            (0x1001, 0): _Entry("u8", "ro", 0),               # error register
            (0x1006, 0): _Entry("u32", "rw", 0),
            (0x1017, 0): _Entry("u16", "rw", 0),
            (0x1400, 0): _Entry("u8", "ro", 5),
            (0x1400, 1): _Entry("u32", "rw", 0x80000200 + n),
            (0x1400, 2): _Entry("u8", "rw", 0xFF),
            (0x1400, 5): _Entry("u16", "rw", 0),
            (0x1600, 0): _Entry("u8", "rw", 0),
            (0x1600, 1): _Entry("u32", "rw", 0),
            (0x1600, 2): _Entry("u32", "rw", 0),
            (0x1016, 0): _Entry("u8", "ro", 1),               # one consumer entry
            (0x1016, 1): _Entry("u32", "rw", 0),
            (0x6007, 0): _Entry("i16", "rw", 1),
            (0x605A, 0): _Entry("i16", "rw", 2),
            (0x603F, 0): _Entry("u16", "ro", 0),
            (0x6040, 0): _Entry("u16", "rw", 0),
            (0x6041, 0): _Entry("u16", "ro", 0),
            (0x6060, 0): _Entry("i8", "rw", 0),
            (0x6061, 0): _Entry("i8", "ro", 0),
            (0x6064, 0): _Entry("i32", "ro", 0),
            (0x606C, 0): _Entry("i32", "ro", 0),
            (0x6071, 0): _Entry("i16", "rw", 0),
            (0x6072, 0): _Entry("u16", "rw", self._peak_permille()),
            (0x6076, 0): _Entry("u32", "ro", self.rated_torque_mNm),
            (0x6077, 0): _Entry("i16", "ro", 0),
            (0x60B2, 0): _Entry("i16", "rw", 0),
            (0x60C2, 1): _Entry("u8", "rw", 1),
            (0x60C2, 2): _Entry("i8", "rw", -3),
            (0x6502, 0): _Entry("u32", "ro", 1 << 9),        # supported modes: CST (FS §7 ⚠)
        }
        for comm, mapping, base, nsub in ((0x1800, 0x1A00, 0x180, 3), (0x1801, 0x1A01, 0x280, 2)):
            od[(comm, 0)] = _Entry("u8", "ro", 5)
            od[(comm, 1)] = _Entry("u32", "rw", 0x80000000 + base + n)
            od[(comm, 2)] = _Entry("u8", "rw", 0xFF)
            od[(comm, 3)] = _Entry("u16", "rw", 0)
            od[(comm, 5)] = _Entry("u16", "rw", 0)
            od[(mapping, 0)] = _Entry("u8", "rw", 0)
            for s in range(1, 4):
                od[(mapping, s)] = _Entry("u32", "rw", 0)
        return od

    def _peak_permille(self):
        return int(round(self.peak_output_nm * 1e6 / (self.gear * self.rated_torque_mNm)))

    def _get(self, index, sub=0):
        return self.od[(index, sub)].value

    def _hot_refs(self):
        """The entries the per-tick paths (advance, SYNC, RPDO, demand_nm) read, held directly:
        a tuple key and a dict lookup per read were ~5 % of a bench run (issue 13).  The entry
        objects live as long as the dictionary, which only power_on() replaces; the paths check
        that and rebuild these if it was replaced some other way."""
        od = self.od
        self._refs_od = od
        self._pdo_refs = {comm: (od[(comm, 1)], od[(mapping, 0)],
                                 tuple(od[(mapping, s)] for s in range(1, len(layout) + 1)))
                          for comm, mapping, layout in ((0x1400, 0x1600, RPDO1_MAP),
                                                        (0x1800, 0x1A00, TPDO1_MAP),
                                                        (0x1801, 0x1A01, TPDO2_MAP))}
        self._tpdo_ttype = (od[(0x1800, 2)], od[(0x1801, 2)])
        self._o1400_5, self._o1016_1 = od[(0x1400, 5)], od[(0x1016, 1)]
        self._o605a, self._o1017 = od[(0x605A, 0)], od[(0x1017, 0)]
        self._o6061, self._o6072 = od[(0x6061, 0)], od[(0x6072, 0)]
        self._o6071, self._o60b2 = od[(0x6071, 0)], od[(0x60B2, 0)]
        self._o6041, self._o6077 = od[(0x6041, 0)], od[(0x6077, 0)]
        self._o6064, self._o606c = od[(0x6064, 0)], od[(0x606C, 0)]

    def _refs(self):
        if self._refs_od is not self.od:
            self._hot_refs()

    def _reset_comm_objects(self):
        for (index, sub), e in self.od.items():
            if 0x1000 <= index < 0x2000:
                e.value = e.default

    # ------------------------------------------------------------------ life cycle
    def power_on(self):
        self.od = self._build_od()
        self._hot_refs()
        self.state = SWITCH_ON_DISABLED          # transitions 0 and 1 are automatic (FS §6)
        self._boot()

    def _boot(self):
        self.nmt = PRE_OPERATIONAL
        self.boots += 1
        self._hb_t = 0.0
        self._sync_n = 0
        self._rpdo_latched = None
        self._rpdo_age_s = 0.0
        self._rpdo_lost = False
        self._last_cw = 0
        self._hb_consumer_seen = False           # armed by the first heartbeat (CiA 301)
        self._hb_consumer_age_s = 0.0
        self._hb_consumer_lost = False
        self._send(0x700 + self.node_id, {"nmt_state": BOOTUP})

    # ------------------------------------------------------------------ plant interface
    @property
    def applied_torque_nm(self):
        """Torque at the hip output (N·m), after the current-loop lag."""
        return self._applied_nm

    def set_feedback(self, angle_deg, vel_deg_s):
        self.angle_deg = float(angle_deg)
        self.vel_deg_s = float(vel_deg_s)

    def demand_nm(self):
        """Output torque the drive is asked to produce now (before the current-loop lag)."""
        if self.state == QUICK_STOP_ACTIVE:
            return self._hold_nm()
        self._refs()
        if not (self.nmt == OPERATIONAL and self.state == OPERATION_ENABLED
                and self._o6061.value == 10):
            return 0.0
        lim = self._o6072.value
        p = max(-lim, min(lim, self._o6071.value + self._o60b2.value))
        nm = p / 1000.0 * self.rated_torque_mNm / 1000.0 * self.gear
        return max(-self.peak_output_nm, min(self.peak_output_nm, nm))

    def _hold_nm(self):
        """Quick stop active: the drive's position loop around the position where the quick stop
        began (the quick-stop ramp's deceleration is this loop's damping), limited by 6072h."""
        nm = -self.hold_kp * (self.angle_deg - self.hold_deg) - self.hold_kd * self.vel_deg_s
        lim = self._get(0x6072) / 1000.0 * self.rated_torque_mNm / 1000.0 * self.gear
        lim = min(lim, self.peak_output_nm)
        return max(-lim, min(lim, nm))

    def _enter_quick_stop(self):
        """FS §6 transition 11 (controlword or 6007h = 3), then per 605Ah."""
        qs = self._get(0x605A)
        if qs == 0:
            self.state = SWITCH_ON_DISABLED          # disable drive function: the hip coasts
            return
        self.state = QUICK_STOP_ACTIVE
        self.hold_deg = self.angle_deg

    def _connection_lost(self, code):
        """The master is gone (RPDO deadline / heartbeat consumer): EMCY, then 6007h."""
        reaction = self._get(0x6007)
        self.connection_losses.append((round(self.time_s, 4), code, reaction))
        self.od[(0x603F, 0)].value = code
        if reaction == 1:
            self._enter_fault("rpdo_timeout" if code == 0x8250 else "heartbeat")
            return
        self._emcy(code, 0x11)                       # generic + communication (FS §9)
        if self.state != OPERATION_ENABLED:
            return
        if reaction == 2:
            self.state = SWITCH_ON_DISABLED          # disable voltage: torque off
        elif reaction == 3:
            self._enter_quick_stop()

    # ------------------------------------------------------------------ knobs
    def drop_tpdos(self, n):
        """Lose the next n TPDO frames."""
        self._drop += n

    def inject_fault(self, kind):
        """'overcurrent' / 'overtemp': EMCY (FS §9) and Fault until clear_fault()."""
        self._fault_condition = kind
        self._enter_fault(kind)

    def clear_fault(self):
        """The cause is gone; a fault reset by the master is now accepted."""
        self._fault_condition = None

    def _enter_fault(self, kind):
        code, reg = EMCY_FAULTS[kind]
        self.od[(0x603F, 0)].value = code
        self.od[(0x1001, 0)].value = reg
        self.state = FAULT_REACTION_ACTIVE       # 13, then 14 on the next advance()
        self._emcy(code, reg)

    def _emcy(self, code, reg):
        self.emcy_sent.append(code)
        self._send(0x080 + self.node_id, {"error_code": code, "error_register": reg,
                                         "manufacturer": 0})

    # ------------------------------------------------------------------ time
    def advance(self, dt_s):
        self.time_s += dt_s
        if self.state == FAULT_REACTION_ACTIVE:
            self.state = FAULT                   # torque already removed
        # first-order current loop: tau di/dt = i_demand - i
        a = 1.0 - math.exp(-dt_s / self.tau_current_s) if self.tau_current_s > 0 else 1.0
        self._applied_nm += (self.demand_nm() - self._applied_nm) * a
        # RPDO deadline monitoring (1400h:5 event timer, ms)
        self._refs()
        if self.nmt == OPERATIONAL and self.state == OPERATION_ENABLED:
            self._rpdo_age_s += dt_s
            et = self._o1400_5.value
            if et and self._rpdo_age_s * 1000.0 > et and not self._rpdo_lost:
                self._rpdo_lost = True               # once, until the next RPDO
                self._connection_lost(0x8250)
        # heartbeat consumer (1016h:1): armed by the first heartbeat from the watched node
        hb = self._o1016_1.value
        if hb & 0xFFFF and self._hb_consumer_seen and not self._hb_consumer_lost \
                and self.nmt in (PRE_OPERATIONAL, OPERATIONAL):
            self._hb_consumer_age_s += dt_s
            if self._hb_consumer_age_s * 1000.0 > (hb & 0xFFFF):
                self._hb_consumer_lost = True
                self._connection_lost(0x8130)
        # quick stop with 605Ah 1..4: once stopped, Switch on disabled (FS §6 transition 12)
        if self.state == QUICK_STOP_ACTIVE and 1 <= self._o605a.value <= 4 \
                and abs(self.vel_deg_s) < self.standstill_deg_s:
            self.state = SWITCH_ON_DISABLED
        # heartbeat producer (1017h, ms)
        period = self._o1017.value
        if period and self.heartbeat_enabled and self.nmt != BOOTUP:
            self._hb_t += dt_s
            if self._hb_t * 1000.0 >= period - 1e-9:
                self._hb_t = 0.0
                self._send(0x700 + self.node_id, {"nmt_state": self.nmt})

    # ------------------------------------------------------------------ bus
    def _send(self, fid, signals):
        self.network.transmit(fid, self._m[fid].encode(signals), self)

    def deliver(self, can_id, data):
        n = self.node_id
        if can_id == 0x000:
            self._on_nmt(self._m[0].decode(data, decode_choices=False))
        elif can_id == 0x080:
            if self.nmt == OPERATIONAL:
                self._on_sync()
        elif 0x701 <= can_id <= 0x77F and can_id != 0x700 + n:
            # heartbeat consumer (FS §3): the node watched by 1016h:1
            if len(data) >= 1 and (self._get(0x1016, 1) >> 16) & 0x7F == can_id - 0x700:
                self._hb_consumer_seen = True
                self._hb_consumer_age_s = 0.0
                self._hb_consumer_lost = False
        elif can_id == 0x600 + n:
            if self.nmt in (PRE_OPERATIONAL, OPERATIONAL):
                self._on_sdo(data)
        elif can_id == 0x200 + n:
            if self.nmt == OPERATIONAL and self._pdo_valid(0x1400, 0x1600, RPDO1_MAP):
                if len(data) == 4:
                    cw, torque = RPDO1.unpack(data)
                    self._rpdo_latched = {"controlword": cw, "target_torque": torque}
                    self.rpdos += 1
                    self._rpdo_age_s = 0.0
                    self._rpdo_lost = False

    def _on_nmt(self, msg):
        if msg["nmt_node_id"] not in (0, self.node_id):
            return
        cmd = msg["nmt_command"]
        if cmd == 0x01:
            self.nmt = OPERATIONAL
        elif cmd == 0x02:
            self.nmt = STOPPED
        elif cmd == 0x80:
            self.nmt = PRE_OPERATIONAL
        elif cmd == 0x81:                        # reset node: application + communication
            self.power_on()
        elif cmd == 0x82:                        # reset communication
            self._reset_comm_objects()
            self._boot()

    def _pdo_valid(self, comm, mapping, layout):
        # comm 14xxh/18xxh sub 1 valid, mapping 16xxh/1Axxh = layout (entries from _hot_refs)
        self._refs()
        c1, m0, subs = self._pdo_refs[comm]
        if c1.value & 0x80000000 or m0.value != len(layout):
            return False
        for e, entry in zip(subs, layout):
            if e.value != entry:
                return False
        return True

    def _on_sync(self):
        self.syncs += 1
        self._sync_n += 1
        if self._rpdo_latched is not None:       # synchronous RPDO: applied on SYNC (FS §4)
            r = self._rpdo_latched
            self._rpdo_latched = None
            self.od[(0x6071, 0)].value = r["target_torque"]
            self._controlword(r["controlword"])
        self._update_objects()
        for comm, mapping, layout, fid in ((0x1800, 0x1A00, TPDO1_MAP, 0x180),
                                           (0x1801, 0x1A01, TPDO2_MAP, 0x280)):
            if not self._pdo_valid(comm, mapping, layout):
                continue
            ttype = self._tpdo_ttype[fid == 0x280].value
            if not 1 <= ttype <= 0xF0 or self._sync_n % ttype:
                continue
            if self._drop > 0:
                self._drop -= 1
                self.tpdos_dropped += 1
                continue
            if self.tpdo_loss_rate and self.rng.random() < self.tpdo_loss_rate:
                self.tpdos_dropped += 1
                continue
            if fid == 0x180:
                data = TPDO1.pack(self._o6041.value, self._o6077.value, self._o6061.value)
            else:
                data = TPDO2.pack(self._o6064.value, self._o606c.value)
            self.network.transmit(fid + self.node_id, data, self)
            self.tpdos_sent += 1

    def _update_objects(self):
        self._refs()
        sw = STATUSWORD[self.state]
        if self.state == OPERATION_ENABLED and self._o6061.value == 10:
            sw |= SW_TARGET_TORQUE_USED
        self._o6041.value = sw
        per_mille = self._applied_nm * 1e6 / (self.gear * self.rated_torque_mNm)
        self._o6077.value = int(round(max(-32768, min(32767, per_mille))))
        self._o6064.value = _wrap_i32(self.angle_deg / 360.0 * self.pos_per_rev)
        self._o606c.value = _wrap_i32(self.vel_deg_s / 360.0 * self.pos_per_rev)

    # ------------------------------------------------------------------ CiA 402 (FS §6)
    def _controlword(self, cw):
        self.od[(0x6040, 0)].value = cw
        edge = (cw & 0x80) and not (self._last_cw & 0x80)
        self._last_cw = cw
        s = self.state
        shutdown = (cw & 0x87) == 0x06
        switch_on = (cw & 0x8F) == 0x07
        enable = (cw & 0x8F) == 0x0F
        disable_voltage = (cw & 0x82) == 0x00
        quick_stop = (cw & 0x86) == 0x02
        if s == FAULT:
            if edge and self._fault_condition is None:
                self.state = SWITCH_ON_DISABLED              # transition 15
                self.od[(0x603F, 0)].value = 0
                self.od[(0x1001, 0)].value = 0
                self._emcy(0x0000, 0)                        # error reset (FS §9)
            return
        if s == FAULT_REACTION_ACTIVE or s == NOT_READY:
            return
        if s == SWITCH_ON_DISABLED:
            if shutdown:
                self.state = READY_TO_SWITCH_ON              # 2
        elif s == READY_TO_SWITCH_ON:
            if switch_on:
                self.state = SWITCHED_ON                     # 3
            elif enable:
                self.state = OPERATION_ENABLED               # 3 + 4
            elif disable_voltage or quick_stop:
                self.state = SWITCH_ON_DISABLED              # 7
        elif s == SWITCHED_ON:
            if enable:
                self.state = OPERATION_ENABLED               # 4
            elif shutdown:
                self.state = READY_TO_SWITCH_ON              # 6
            elif disable_voltage or quick_stop:
                self.state = SWITCH_ON_DISABLED              # 10
        elif s == OPERATION_ENABLED:
            if switch_on:
                self.state = SWITCHED_ON                     # 5
            elif shutdown:
                self.state = READY_TO_SWITCH_ON              # 8
            elif disable_voltage:
                self.state = SWITCH_ON_DISABLED              # 9
            elif quick_stop:
                self._enter_quick_stop()                     # 11 (then per 605Ah)
        elif s == QUICK_STOP_ACTIVE:
            if enable:
                self.state = OPERATION_ENABLED               # 16
            elif disable_voltage:
                self.state = SWITCH_ON_DISABLED              # 12
        if self.state == OPERATION_ENABLED and s != OPERATION_ENABLED:
            self._rpdo_age_s = 0.0
            self._rpdo_lost = False

    # ------------------------------------------------------------------ SDO server (FS §4)
    def _sdo_reply(self, cmd, index, sub, data):
        self._send(0x580 + self.node_id, {"sdo_command": cmd, "sdo_index": index,
                                         "sdo_subindex": sub, "sdo_data": data & 0xFFFFFFFF})

    def _abort(self, index, sub, code):
        self.sdo_aborts += 1
        self._sdo_reply(0x80, index, sub, code)

    def _on_sdo(self, data):
        self.sdo_requests += 1
        if len(data) != 8:
            return
        req = self._m[0x600 + self.node_id].decode(data, decode_choices=False)
        cmd, index, sub = req["sdo_command"], req["sdo_index"], req["sdo_subindex"]
        raw = req["sdo_data"]
        if (index, sub) not in self.od:
            exists = any(i == index for i, _ in self.od)
            return self._abort(index, sub, ABORT_NO_SUBINDEX if exists else ABORT_NO_OBJECT)
        e = self.od[(index, sub)]
        ccs = cmd >> 5
        if ccs == 2 and cmd == 0x40:                 # upload request
            self._refresh(index)
            size = _SIZES[e.kind]
            return self._sdo_reply(0x43 | ((4 - size) << 2), index, sub, e.value)
        if ccs == 1 and cmd & 0x02:                  # expedited download
            size = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else _SIZES[e.kind]
            if e.access == "ro":
                return self._abort(index, sub, ABORT_READ_ONLY)
            if size != _SIZES[e.kind]:
                return self._abort(index, sub, ABORT_LENGTH)
            value = raw & ((1 << (8 * size)) - 1)
            if e.kind[0] == "i" and value & (1 << (8 * size - 1)):
                value -= 1 << (8 * size)
            code = self._write(index, sub, value)
            if code:
                return self._abort(index, sub, code)
            return self._sdo_reply(0x60, index, sub, 0)
        return self._abort(index, sub, ABORT_COMMAND)

    def _refresh(self, index):
        if index in (0x6041, 0x6077, 0x6064, 0x606C):
            self._update_objects()

    def _write(self, index, sub, value):
        """Apply an SDO write; returns an abort code or 0."""
        od = self.od
        if index in (0x1600, 0x1A00, 0x1A01) :
            comm = {0x1600: 0x1400, 0x1A00: 0x1800, 0x1A01: 0x1801}[index]
            layout = {0x1600: RPDO1_MAP, 0x1A00: TPDO1_MAP, 0x1A01: TPDO2_MAP}[index]
            if not self._get(comm, 1) & 0x80000000:
                return ABORT_STATE                   # FS §5: map only while the PDO is invalid
            if sub == 0:
                if value == 0:
                    od[(index, 0)].value = 0
                    return 0
                entries = [self._get(index, s) for s in range(1, value + 1)] \
                    if value <= 3 else None
                if entries is None or sum(x & 0xFF for x in entries) > 64:
                    return ABORT_PDO_LENGTH
                if entries != layout:
                    return ABORT_NOT_MAPPABLE
            elif self._get(index, 0) != 0:
                return ABORT_STATE                   # sub0 must be 0 while entries change
            elif (value >> 16) not in {0x1600: (0x6040, 0x6071),
                                       0x1A00: (0x6041, 0x6077, 0x6061, 0x6064, 0x606C),
                                       0x1A01: (0x6041, 0x6077, 0x6061, 0x6064, 0x606C)}[index]:
                return ABORT_NOT_MAPPABLE
        if index == 0x6007 and not 0 <= value <= 3:
            return ABORT_RANGE                       # no manufacturer-specific (< 0) reactions
        if index == 0x605A and not 0 <= value <= 8:
            return ABORT_RANGE
        if index == 0x6060:
            if value not in (0, 10):
                return ABORT_RANGE                   # this drive supports CST only
            od[(0x6061, 0)].value = value
        if index in (0x1400, 0x1800, 0x1801) and sub == 1 and self.nmt == OPERATIONAL \
                and not value & 0x80000000 and (value & 0x7FF) != (self._get(index, 1) & 0x7FF):
            return ABORT_STATE
        if index == 0x6040:
            od[(index, sub)].value = value
            self._controlword(value)
            return 0
        od[(index, sub)].value = value
        return 0
