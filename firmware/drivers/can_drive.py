# Minimal CANopen master for the two hip servo drives (CiA 402, cyclic synchronous torque).
#
# Wire authority: shared/reference/cia402_canopen.md ("FS §n").  Domain: seed §2.3 (hip
# actuator = BLDC motor + 100:1 harmonic drive, 41.9 N·m continuous, 152 N·m peak at the output)
# and seed §2.5 "Amplifiers" (the motor controller closes the current loop; the main controller
# treats the motors as pure torque sources).  Design notes, units and frame budget:
# docs/drivers/can_drive.md.
#
# Background: start() (call repeatedly; steps the bring-up of FS §10 one SDO at a time),
#             restart(), fault_reset(), enable(), disable().
# Tick:       tick(torque_l_mNm, torque_r_mNm) = receive() + command(); allocation-free, never
#             raises.  receive() drains the FIFO (TPDOs of the previous SYNC, heartbeats, EMCY,
#             SDO replies); command() sends RPDO1 per drive and then SYNC (FS §10 step 5).
#
# Units (docs/architecture.md): torque mN·m at the hip output (after the gear), angle mdeg,
# rate mdeg/s.  Target/actual torque on the wire are per mille of the motor rated torque 6076h
# (FS §8): permille = torque_out_mNm * 1000 / (gear * rated_mNm).
from array import array

from firmware.compat import const
from firmware import kernels as _K

# COB-ID function codes (FS §1)
COB_NMT = const(0x000)
COB_SYNC = const(0x080)
COB_EMCY = const(0x080)
COB_TPDO1 = const(0x180)
COB_RPDO1 = const(0x200)
COB_TPDO2 = const(0x280)
COB_SDO_TX = const(0x580)   # server -> client (drive -> master)
COB_SDO_RX = const(0x600)   # client -> server
COB_HEARTBEAT = const(0x700)

# NMT commands (FS §2) and heartbeat states (FS §3)
NMT_START = const(0x01)
NMT_STOP = const(0x02)
NMT_PRE_OPERATIONAL = const(0x80)
NMT_RESET_NODE = const(0x81)
NMT_RESET_COMM = const(0x82)
HB_BOOTUP = const(0x00)
HB_STOPPED = const(0x04)
HB_OPERATIONAL = const(0x05)
HB_PRE_OPERATIONAL = const(0x7F)
HB_UNKNOWN = const(-1)

# Controlword commands (FS §6)
CW_DISABLE_VOLTAGE = const(0x0000)
CW_QUICK_STOP = const(0x0002)
CW_SHUTDOWN = const(0x0006)
CW_SWITCH_ON = const(0x0007)
CW_ENABLE_OPERATION = const(0x000F)
CW_FAULT_RESET = const(0x0080)

# CiA 402 power states decoded from the statusword (FS §6)
PS_NOT_READY = const(0)
PS_SWITCH_ON_DISABLED = const(1)
PS_READY_TO_SWITCH_ON = const(2)
PS_SWITCHED_ON = const(3)
PS_OPERATION_ENABLED = const(4)
PS_QUICK_STOP_ACTIVE = const(5)
PS_FAULT_REACTION_ACTIVE = const(6)
PS_FAULT = const(7)
PS_UNKNOWN = const(8)

MODE_CST = const(10)  # FS §7

# What the drives do when the master is gone (FS §3, §8; CiA 402 6007h / 605Ah, docs/drivers/
# can_drive.md "Master lost"): a lost connection (RPDO deadline 1400h:5, master heartbeat
# 1016h) is a quick stop (6007h = 3), and the quick stop decelerates on the quick-stop ramp and
# stays in Quick stop active (605Ah = 6), where the drive holds the hip with its own loop.
MASTER_NODE_ID = const(0x7F)   # the master's heartbeat COB-ID is 0x700 + this
ABORT_CONN_QUICK_STOP = const(3)
QS_OPTION_RAMP_HOLD = const(6)

# EMCY error register bits (FS §9)
ER_GENERIC = const(0x01)
ER_CURRENT = const(0x02)
ER_VOLTAGE = const(0x04)
ER_TEMPERATURE = const(0x08)
ER_COMMUNICATION = const(0x10)

# SDO abort codes the master interprets (FS §4)
ABORT_NO_OBJECT = 0x06020000

# .flags bits.  Per-drive bits live in .leg_flags[leg] and are ORed into .flags; master bits
# only in .flags.  Live bits clear themselves when the condition goes away (heartbeat back, TPDO
# back, EMCY 0000 "error reset", fault reset, bus back); bring-up bits stay until restart().
F_BUS_OFF = const(0x0001)           # live: controller bus-off (state() or send raising OSError)
F_SEND_FAIL = const(0x0002)         # live: the last send raised (TX queue full / error passive)
F_HEARTBEAT_LOST = const(0x0004)    # live, per drive: no heartbeat for hb_timeout_ms
F_TPDO_MISSING = const(0x0008)      # live, per drive: a TPDO of the last SYNC did not arrive
F_EMCY = const(0x0010)              # per drive: an emergency is active (until EMCY 0000)
F_EMCY_OVERCURRENT = const(0x0020)  # EMCY 2xxx or error register bit 1
F_EMCY_VOLTAGE = const(0x0040)      # EMCY 3xxx or error register bit 2
F_EMCY_OVERTEMP = const(0x0080)     # EMCY 4xxx or error register bit 3
F_EMCY_COMM = const(0x0100)         # EMCY 8xxx or error register bit 4
F_DRIVE_FAULT = const(0x0200)       # live, per drive: statusword says Fault / Fault reaction
F_DRIVE_RESET = const(0x0400)       # per drive: boot-up seen after bring-up (config lost)
F_RANGE = const(0x0800)             # per drive: position/velocity outside the tick's int range
F_SDO_ABORT = const(0x1000)         # bring-up: a drive refused an SDO (see .sdo_abort_code)
F_SDO_TIMEOUT = const(0x2000)       # bring-up: no SDO response
F_BOOT_TIMEOUT = const(0x4000)      # bring-up: no boot-up after NMT reset communication
F_ENABLE_TIMEOUT = const(0x8000)    # bring-up: not Operation enabled in time
F_MODE_MISMATCH = const(0x10000)    # bring-up: 6061h read back != CST
F_RX_BACKLOG = const(0x20000)       # live: more frames waiting than one tick drains

_EMCY_BITS = const(0x01F0)
# The drives' summary, as the tick's hardware layer folds it into the supervisor's SF_* bits
# (firmware/hw.py drive_fold_plain): a drive's link is bad on SUM_LINK leg flags (or on a power state
# other than Operation enabled, or a statusword older than STALE_MS), it is in fault on
# SUM_FAULT leg flags; SUM_WARN are the master's warning bits.  hw.py keeps const copies of
# these (checked at its import): the masks are this driver's, the fold is one kernel call.
SUM_LINK = const(0x0404)     # F_HEARTBEAT_LOST | F_DRIVE_RESET
SUM_FAULT = const(0x0210)    # F_EMCY | F_DRIVE_FAULT
SUM_WARN = const(0x2000A)    # F_SEND_FAIL | F_TPDO_MISSING | F_RX_BACKLOG

# bring-up phases (.phase)
PH_IDLE = const(0)
PH_WAIT_BOOT = const(1)
PH_CONFIG = const(2)
PH_ENABLE = const(3)
PH_RUNNING = const(4)
PH_FAILED = const(5)

# SDO script item kinds
_DL = const(0)          # expedited download of a constant
_UL_CHECK = const(1)    # upload, value must equal
_UL_RATED = const(2)    # upload 6076h motor rated torque
_DL_MAXTQ = const(3)    # download 6072h max torque computed from 6076h

STALE_MS = const(5)     # .enabled needs a statusword younger than this (ms = ticks)
_MAX_RX = const(16)     # frames drained per tick (2 drives x 2 TPDOs + heartbeat/EMCY/SDO)
_LIM30 = const(0x3FFFFFFF)

# Phoenix hip actuator defaults (seed §2.3)
GEAR_RATIO = const(100)
RATED_OUTPUT_mNm = const(41900)       # continuous, at the output
PEAK_OUTPUT_mNm = const(152000)
POS_PER_OUTPUT_REV = const(409600)    # drive position units per output turn (4096/motor rev x 100)


def power_state(sw):
    """CiA 402 state from a statusword (FS §6 masks)."""
    m = sw & 0x4F
    if m == 0x00:
        return PS_NOT_READY
    if m == 0x40:
        return PS_SWITCH_ON_DISABLED
    if m == 0x0F:
        return PS_FAULT_REACTION_ACTIVE
    if m == 0x08:
        return PS_FAULT
    m = sw & 0x6F
    if m == 0x21:
        return PS_READY_TO_SWITCH_ON
    if m == 0x23:
        return PS_SWITCHED_ON
    if m == 0x27:
        return PS_OPERATION_ENABLED
    if m == 0x07:
        return PS_QUICK_STOP_ACTIVE
    return PS_UNKNOWN


def _gcd(a, b):
    while b:
        a, b = b, a % b
    return a


# power_state() precomputed for every value of the statusword's low 7 bits (both FS §6 masks,
# 0x4F and 0x6F, lie inside 0x7F): the plain twin looks the state up instead of calling it.
_PS_OF_LOW7 = bytes([power_state(i) for i in range(128)])

# ---------------------------------------------------------------------- the tick's state words
# Everything the tick reads and writes lives in one array("i") (CanMaster._st), so that one
# kernel call does a whole step (docs/performance.md §10.5).  Per-drive words are S_x + leg; the
# public per-drive arrays (.statusword, .torque, .leg_flags, ...) are memoryviews of two words
# each.  firmware/kernels.py uses these offsets as literals: the equality tests of
# tests/firmware/test_kernels.py break if the two disagree.
S_SW = const(0)         # statusword (TPDO1)
S_PS = const(2)         # CiA 402 power state of the statusword
S_TQ = const(4)         # torque actual, mN·m at the output
S_MODE = const(6)       # 6061h modes of operation display
S_POS = const(8)        # position actual, mdeg
S_VEL = const(10)       # velocity actual, mdeg/s
S_AGE = const(12)       # ticks since the last TPDO1
S_HBA = const(14)       # ticks since the last heartbeat
S_LF = const(16)        # leg_flags
S_LOST = const(18)      # lost TPDOs
S_HBL = const(20)       # heartbeat-lost events
S_GOT = const(22)       # bit 0 TPDO1, bit 1 TPDO2 since the last SYNC
S_FR = const(24)        # fault-reset sequencer step
S_CW = const(26)        # controlword sent last
S_CWX = const(28)       # controlword chosen by _controlword() for this tick, or CW_NONE
S_NODE = const(30)      # node ids
S_FB_NUM = const(32)    # feedback torque: mN·m = permille * num / den, |permille| < lim
S_FB_DEN = const(33)
S_FB_LIM = const(34)
S_P_NUM = const(35)     # position / velocity: mdeg = units * num / den, |units| <= lim
S_P_DEN = const(36)
S_P_LIM = const(37)
S_TQ_NUM = const(38)    # command: permille = mN·m * num / den, |mN·m| <= cmd lim, |permille| <= max
S_TQ_DEN = const(39)
S_CMD_LIM = const(40)
S_MAXP = const(41)
S_ENREQ = const(42)     # enable_req, copied in by command() (rpdo_pack reads it)
S_NRX = const(43)       # frames drained in this receive()
# can_tick's words (tick(): receive() and command() in one kernel call, 10.13)
S_RUN = const(44)       # 1 when the phase commands the drives (PH_ENABLE.., not PH_FAILED)
S_SYNC = const(45)      # 1 when the last tick's SYNC went out (can_post's sync_running)
S_HBT = const(46)       # hb_timeout_ms, copied in by tick()
S_T0 = const(47)        # the torques of this tick, mN·m (signed)
S_T1 = const(48)
S_STEP = const(49)      # 1: the next can_tick call only packs (after the CiA 402 sequencer)
S_POSTF = const(50)     # can_post's result (leg flags ORed, EN_BIT)
S_BL = const(51)        # 1: 16 frames drained and more waiting (the backlog)
S_WORDS = const(52)
CW_NONE = const(0x10000)   # S_CWX: no sequencer decision, the kernel takes the steady state
EN_BIT = const(0x1000000)  # can_post's result: all drives enabled (above every flag bit)


def can_rx_plain(st, d, cob, dlc):
    """One received frame (COB-ID cob, dlc bytes in d).  A TPDO1 (FS §5: statusword, torque
    actual per mille INTEGER16, modes display INTEGER8) or TPDO2 (position, velocity actual,
    INTEGER32 each) of a known node is decoded into st; returns 0 for those and for frames of
    other nodes, leg + 1 for the other frames of a drive (CanMaster._dispatch).  Scaling rounds
    half away from zero; a torque outside +-lim reads 0, a position / velocity outside +-lim (or
    whose top byte would not fit a 31-bit small int once shifted: checked first) is not written
    and sets F_RANGE.  The decode of can_drain_plain; kernels.can_drain has it inline."""
    node = cob & 0x7F
    if node == st[S_NODE]:
        leg = 0
    elif node == st[S_NODE + 1]:
        leg = 1
    else:
        return 0
    fn = cob & 0x780
    if fn == COB_TPDO1 and dlc >= 4:
        sw = d[0] | (d[1] << 8)
        st[S_SW + leg] = sw
        st[S_PS + leg] = _PS_OF_LOW7[sw & 0x7F]
        p = d[2] | (d[3] << 8)
        if p & 0x8000:
            p -= 0x10000
        lim = st[S_FB_LIM]
        if -lim < p < lim:
            p *= st[S_FB_NUM]
            den = st[S_FB_DEN]
            p = (p + (den >> 1)) // den if p >= 0 else -((-p + (den >> 1)) // den)
        else:
            p = 0
        st[S_TQ + leg] = p
        if dlc >= 5:
            m = d[4]
            st[S_MODE + leg] = m - 256 if m & 0x80 else m
        st[S_GOT + leg] |= 1
        st[S_AGE + leg] = 0
        return 0
    if fn == COB_TPDO2 and dlc >= 8:
        num = st[S_P_NUM]
        den = st[S_P_DEN]
        lim = st[S_P_LIM]
        half = den >> 1
        o = 0
        while o < 8:
            b3 = d[o + 3]
            if 0x40 <= b3 < 0xC0:
                st[S_LF + leg] |= F_RANGE      # the value out of range keeps its last value
            else:
                v = d[o] | (d[o + 1] << 8) | (d[o + 2] << 16) | ((b3 - 256 if b3 & 0x80 else b3) << 24)
                if v > lim or v < -lim:
                    st[S_LF + leg] |= F_RANGE
                else:
                    v *= num
                    st[(S_POS if o == 0 else S_VEL) + leg] = (
                        (v + half) // den if v >= 0 else -((half - v) // den))
            o += 4
        st[S_GOT + leg] |= 2
        return 0
    return leg + 1


def can_drain_plain(st, d, rx, io):
    """Drain the receive FIFO: io = (any, recv, the full-length view of d), rx the pyb.CAN-style
    list recv fills.  Up to _MAX_RX frames a tick (st[S_NRX] counts them); the TPDOs decoded
    into st (can_rx_plain), other nodes' frames skipped.  Returns at a drive's other frame
    (EMCY, heartbeat, SDO; its bytes stay in d) with (leg + 1) | function code | dlc << 12, for
    CanMaster._dispatch, and is then called again; returns -n when the FIFO is empty or
    _MAX_RX frames are in.  Plain twin of kernels.can_drain."""
    anyf = io[0]
    recv = io[1]
    mv = io[2]
    n = st[S_NRX]
    while n < _MAX_RX and anyf(0):
        rx[3] = mv                # full-length view again (the adapter may shorten it)
        recv(0, rx)
        n += 1
        cob = rx[0]
        dlc = len(rx[3])
        leg = can_rx_plain(st, d, cob, dlc)
        if leg:
            st[S_NRX] = n
            return leg | (cob & 0x780) | (dlc << 12)
    st[S_NRX] = n
    return -n


def can_post_plain(st, sync_running, hb_timeout, enable_req):
    """Per-drive bookkeeping after the receive loop, both drives: TPDO loss (when a SYNC went
    out last tick and the master runs), TPDO1 age, heartbeat age and loss (hb_timeout > 0),
    drive fault.  Returns the ORed leg_flags, plus EN_BIT when both drives are enabled
    (Operation enabled, no link / fault / reset bit, statusword younger than STALE_MS) and
    enable_req is 1.  Plain twin of kernels.can_post."""
    en = enable_req == 1
    acc = 0
    leg = 0
    while leg < 2:
        lf = st[S_LF + leg]
        if sync_running:
            got = st[S_GOT + leg]
            if got != 3:
                lost = st[S_LOST + leg]
                if lost < _LIM30 - 2:   # counters stay small ints
                    if not got & 1:
                        lost += 1
                    if not got & 2:
                        lost += 1
                    st[S_LOST + leg] = lost
                lf |= F_TPDO_MISSING
            else:
                lf &= ~F_TPDO_MISSING
        st[S_GOT + leg] = 0
        a = st[S_AGE + leg]
        if a < _LIM30:
            a += 1
            st[S_AGE + leg] = a
        # heartbeat consumer: from NMT start on (the producer 1017h is configured by then)
        if hb_timeout > 0:
            h = st[S_HBA + leg]
            if h < _LIM30:
                h += 1
                st[S_HBA + leg] = h
            if h > hb_timeout and not lf & F_HEARTBEAT_LOST:
                lf |= F_HEARTBEAT_LOST
                st[S_HBL + leg] += 1
        ps = st[S_PS + leg]
        if ps == PS_FAULT or ps == PS_FAULT_REACTION_ACTIVE:
            lf |= F_DRIVE_FAULT
        else:
            lf &= ~F_DRIVE_FAULT
        st[S_LF + leg] = lf
        if (ps != PS_OPERATION_ENABLED or lf & (F_HEARTBEAT_LOST | F_DRIVE_FAULT | F_DRIVE_RESET)
                or a > STALE_MS):
            en = False
        acc |= lf
        leg += 1
    if en:
        acc |= EN_BIT
    return acc


def rpdo_pack_plain(st, t0, t1, buf):
    """RPDO1 payloads (FS §5: controlword, target torque per mille INTEGER16, little endian) of
    both drives into buf[0..3] and buf[4..7], t0 / t1 the torques in mN·m.  The controlword is
    st[S_CWX + leg] when the sequencer chose one (reset to CW_NONE here), else the steady state
    (enabling requested, Operation enabled, no fault reset pending): Enable operation.  A drive
    in neither case is left alone and its bit (1 << leg) set in the result: the caller runs
    _controlword() for it and calls again.  The torque is sent only with Enable operation to an
    enabled drive (else 0): clamped to +-cmd lim, scaled and rounded half away from zero,
    clamped to +-max permille.  Plain twin of kernels.rpdo_pack."""
    rest = 0
    leg = 0
    while leg < 2:
        cw = st[S_CWX + leg]
        ps = st[S_PS + leg]
        if cw == CW_NONE:
            if st[S_ENREQ] and ps == PS_OPERATION_ENABLED and not st[S_FR + leg]:
                cw = CW_ENABLE_OPERATION
            else:
                rest |= 1 << leg
                leg += 1
                continue
        else:
            st[S_CWX + leg] = CW_NONE
        st[S_CW + leg] = cw
        p = 0
        if cw == CW_ENABLE_OPERATION and ps == PS_OPERATION_ENABLED:
            t = t0 if leg == 0 else t1
            lim = st[S_CMD_LIM]
            if t > lim:
                t = lim
            elif t < -lim:
                t = -lim
            p = t * st[S_TQ_NUM]
            den = st[S_TQ_DEN]
            p = (p + (den >> 1)) // den if p >= 0 else -((-p + (den >> 1)) // den)
            mp = st[S_MAXP]
            if p > mp:
                p = mp
            elif p < -mp:
                p = -mp
        o = leg * 4
        buf[o] = cw & 0xFF
        buf[o + 1] = (cw >> 8) & 0xFF
        buf[o + 2] = p & 0xFF
        buf[o + 3] = (p >> 8) & 0xFF
        leg += 1
    return rest


# can_tick's results besides a frame to dispatch (> 0)
_TK_IDLE = const(-1)     # the phase does not command the drives
_TK_BUS_OFF = const(-2)  # the controller is bus-off: nothing packed
_TK_SEND = const(-3)     # both RPDO1 payloads packed


def can_tick_plain(st, d, rx, io):
    """CanMaster.tick()'s kernel work in one call: can_drain_plain (io = (any, recv, full view
    of d, bus state, RPDO1 buffer)); when the FIFO is done, the backlog test (S_BL),
    can_post_plain with the words S_SYNC / S_HBT (0, 0 unless S_RUN) and S_ENREQ (its result
    in S_POSTF), the bus-state check, and rpdo_pack_plain with the torques S_T0 / S_T1.
    Returns a drive's other frame (> 0, as can_drain_plain; called again after _dispatch),
    _TK_IDLE (no command in this phase), _TK_BUS_OFF, _TK_SEND, or -4 - rest (drives that
    need the CiA 402 sequencer; S_STEP = 1: the next call packs only and returns _TK_SEND).
    Plain twin of kernels.can_tick."""
    if st[S_STEP] == 0:
        r = can_drain_plain(st, d, rx, io)
        if r > 0:
            return r
        st[S_BL] = 1 if st[S_NRX] == _MAX_RX and io[0](0) else 0
        run = st[S_RUN]
        if run:
            st[S_POSTF] = can_post_plain(st, st[S_SYNC], st[S_HBT], st[S_ENREQ])
        else:
            st[S_POSTF] = can_post_plain(st, 0, 0, st[S_ENREQ])
        if not run:
            return _TK_IDLE
        if io[3]() == 4:
            return _TK_BUS_OFF
    rest = rpdo_pack_plain(st, st[S_T0], st[S_T1], io[4])
    if st[S_STEP]:
        st[S_STEP] = 0
        return _TK_SEND
    if rest:
        st[S_STEP] = 1
        return -4 - rest
    return _TK_SEND


can_drain = _K.can_drain or can_drain_plain
can_tick = _K.can_tick or can_tick_plain
can_post = _K.can_post or can_post_plain
rpdo_pack = _K.rpdo_pack or rpdo_pack_plain


class CanMaster:
    def __init__(self, can, node_ids=(1, 2), gear=GEAR_RATIO, pos_per_rev=POS_PER_OUTPUT_REV,
                 hb_period_ms=50, hb_timeout_ms=150, rpdo_timeout_ms=20,
                 max_torque_mNm=PEAK_OUTPUT_mNm, boot_timeout_ms=1000, sdo_timeout_ms=100,
                 enable_timeout_ms=500, master_id=MASTER_NODE_ID):
        self._send = can.send
        self._recv = can.recv
        self._any = can.any
        self._state = can.state if hasattr(can, "state") else None
        self.node_ids = array("i", node_ids)
        self.gear = gear
        self.pos_per_rev = pos_per_rev
        self.hb_period_ms = hb_period_ms
        self.hb_timeout_ms = hb_timeout_ms
        self.rpdo_timeout_ms = rpdo_timeout_ms
        self.max_torque_mNm = max_torque_mNm
        self.boot_timeout_ms = boot_timeout_ms
        self.sdo_timeout_ms = sdo_timeout_ms
        self.enable_timeout_ms = enable_timeout_ms
        # receive: one preallocated pyb.CAN-style list (FS-independent: pyb.CAN.recv API)
        self._rxbuf = bytearray(8)
        self._rxmv = memoryview(self._rxbuf)
        self._rx = [0, False, 0, self._rxmv]
        self._rxio = (can.any, can.recv, self._rxmv)   # can_drain's callables and view
        # transmit buffers: both RPDO1 payloads in one buffer (one rpdo_pack call), sent as views
        self._rpdo_buf = bytearray(8)
        mv = memoryview(self._rpdo_buf)
        self._rpdo = [mv[0:4], mv[4:8]]
        self._rpdo_id = array("i", [COB_RPDO1 + node_ids[0], COB_RPDO1 + node_ids[1]])
        # can_tick's callables and buffers: any, recv, the receive view, the bus state (int()
        # reads 0, never BUS_OFF, where the adapter has no state()), the RPDO1 payloads
        self._tio = (can.any, can.recv, self._rxmv, self._state if self._state is not None
                     else int, self._rpdo_buf)
        self._sync = bytearray(0)
        # heartbeat producer of the master (FS §3): the drives' 1016h consumer watches it
        self._hb = bytearray(1)
        self._hb[0] = HB_OPERATIONAL
        self._hb_id = COB_HEARTBEAT + master_id
        self.master_id = master_id
        self._hb_t = 0
        self.hb_sent = 0
        self._nmt = bytearray(2)
        self._sdo = bytearray(8)
        self._sdo_resp = bytearray(8)
        self._sdo_got = 0
        self._sdo_leg = -1
        # per-drive feedback (hip output side) and state: two words each of the state array
        # (S_*), the kernels' view; the public arrays are views of it
        st = array("i", [0] * S_WORDS)
        self._st = st
        st[S_NODE] = node_ids[0]
        st[S_NODE + 1] = node_ids[1]
        st[S_CWX] = CW_NONE
        st[S_CWX + 1] = CW_NONE
        mv = memoryview(st)
        self.statusword = mv[S_SW:S_SW + 2]
        self.pstate = mv[S_PS:S_PS + 2]
        self.torque = mv[S_TQ:S_TQ + 2]        # mN·m
        self.mode = mv[S_MODE:S_MODE + 2]      # 6061h from TPDO1
        self.pos_mdeg = mv[S_POS:S_POS + 2]
        self.vel = mv[S_VEL:S_VEL + 2]         # mdeg/s
        self.age_ms = mv[S_AGE:S_AGE + 2]      # ticks since the last TPDO1
        self.hb_age = mv[S_HBA:S_HBA + 2]
        self.leg_flags = mv[S_LF:S_LF + 2]
        self.lost_tpdo = mv[S_LOST:S_LOST + 2]
        self.hb_lost_events = mv[S_HBL:S_HBL + 2]
        self._got = mv[S_GOT:S_GOT + 2]        # bit 0 TPDO1, bit 1 TPDO2 since the last SYNC
        self._fr = mv[S_FR:S_FR + 2]           # fault-reset sequencer step per drive
        self.cw = mv[S_CW:S_CW + 2]            # controlword sent last
        self.pstate[0] = PS_UNKNOWN
        self.pstate[1] = PS_UNKNOWN
        self.nmt = array("i", [HB_UNKNOWN, HB_UNKNOWN])
        self.emcy_code = array("i", [0, 0])
        self.emcy_reg = array("i", [0, 0])
        self.emcy_count = array("i", [0, 0])
        self.fault_resets = array("i", [0, 0])
        self._boot = bytearray(2)
        self.enable_req = 0
        self.enabled = False
        self.flags = 0
        self.flags_seen = 0
        self._mflags = 0
        self.sync_count = 0
        self.send_errors = 0
        self.bus_off_events = 0
        self.rx_frames = 0
        self.rx_backlog = 0
        self._ms = 0
        # scaling (recomputed in start() from 6076h)
        self.rated_mNm = RATED_OUTPUT_mNm // gear
        self._set_scaling(self.rated_mNm)
        # bring-up
        self.phase = PH_IDLE
        self._script = None
        self._step = 0
        self._t0 = 0
        self._t_sdo = -1
        self.sdo_abort_code = 0
        self.sdo_abort_index = 0

    # ------------------------------------------------------------------ scaling (background)
    def _set_scaling(self, rated):
        rated = max(1, min(rated, 32767))
        self.rated_mNm = rated
        # command: permille = mNm * 1000 / (gear * rated)
        n, d = 1000, self.gear * rated
        g = _gcd(n, d)
        self._tq_num, self._tq_den = n // g, d // g
        # feedback: mNm = permille * gear * rated / 1000
        n, d = self.gear * rated, 1000
        g = _gcd(n, d)
        self._fb_num, self._fb_den = n // g, d // g
        self._max_permille = min(32767, self.max_torque_mNm * 1000 // (self.gear * rated))
        self._cmd_lim = min(self.max_torque_mNm, _LIM30 // max(1, self._tq_num))
        self._fb_lim = _LIM30 // max(1, self._fb_num)
        # position/velocity: mdeg = units * 360000 / pos_per_rev
        n, d = 360000, self.pos_per_rev
        g = _gcd(n, d)
        self._p_num, self._p_den = n // g, d // g
        self._p_lim = _LIM30 // self._p_num
        st = self._st                  # the kernels' copy
        st[S_FB_NUM] = self._fb_num
        st[S_FB_DEN] = self._fb_den
        st[S_FB_LIM] = self._fb_lim
        st[S_P_NUM] = self._p_num
        st[S_P_DEN] = self._p_den
        st[S_P_LIM] = self._p_lim
        st[S_TQ_NUM] = self._tq_num
        st[S_TQ_DEN] = self._tq_den
        st[S_CMD_LIM] = self._cmd_lim
        st[S_MAXP] = self._max_permille

    # ------------------------------------------------------------------ tick
    def tick(self, torque_l_mNm, torque_r_mNm):
        """receive() then command() (the methods below), in one kernel call on the common path
        (can_tick: the drain with the TPDO decode, the per-drive bookkeeping, the bus-state
        check and both RPDO1 payloads; docs/performance.md 10.13): the same frames, the same
        state and the same sends, with one Python call and a third of the glue."""
        self._ms = (self._ms + 1) & _LIM30   # wraps after 12 days; differences are masked
        st = self._st
        ph = self.phase
        st[S_RUN] = 1 if ph >= PH_ENABLE and ph != PH_FAILED else 0
        st[S_HBT] = self.hb_timeout_ms
        st[S_ENREQ] = self.enable_req  # a plain attribute: a property would make stores dearer
        st[S_T0] = torque_l_mNm
        st[S_T1] = torque_r_mNm
        st[S_NRX] = 0
        d = self._rxbuf
        rx = self._rx
        io = self._tio
        # the receive: the drain comes back only for a drive's EMCY / heartbeat / SDO frame
        r = can_tick(st, d, rx, io)
        while r > 0:
            self._dispatch((r & 3) - 1, r & 0x780, r >> 12)
            r = can_tick(st, d, rx, io)
        self.rx_frames = (self.rx_frames + st[S_NRX]) & _LIM30
        if st[S_BL]:
            self.rx_backlog = (self.rx_backlog + 1) & _LIM30
            self._mflags |= F_RX_BACKLOG
        elif self._mflags & F_RX_BACKLOG:
            self._mflags &= ~F_RX_BACKLOG
        f = st[S_POSTF]
        self.enabled = f >= EN_BIT
        f = self._mflags | (f & (EN_BIT - 1))
        self.flags = f
        self.flags_seen |= f
        # the command: RPDO1 (controlword + target torque) to each drive, then SYNC
        if r == _TK_IDLE:
            st[S_SYNC] = 0
            return
        if r == _TK_BUS_OFF:            # pyb.CAN.BUS_OFF: do not even try
            self._bus_off()
            return
        if r != _TK_SEND:
            # a drive off the steady state goes through the CiA 402 sequencer first (rare:
            # bring-up, faults, disable), then the kernel packs again
            rest = -4 - r
            if rest & 1:
                st[S_CWX] = self._controlword(0)
            if rest & 2:
                st[S_CWX + 1] = self._controlword(1)
            can_tick(st, d, rx, io)
        ok = True
        send = self._send
        rpdo = self._rpdo
        rpdo_id = self._rpdo_id
        try:                           # _tx() written out (3 frames a tick)
            send(rpdo[0], rpdo_id[0])
        except OSError:
            self._send_failed()
            ok = False
        try:
            send(rpdo[1], rpdo_id[1])
        except OSError:
            self._send_failed()
            ok = False
        try:                           # st[S_SYNC]: 1 when this tick's SYNC went out
            send(self._sync, COB_SYNC)
            st[S_SYNC] = 1
            self.sync_count = (self.sync_count + 1) & _LIM30
        except OSError:
            st[S_SYNC] = 0
            self._send_failed()
            ok = False
        # the master's own heartbeat, every hb_period_ms (the drives quick-stop without it)
        h = self._hb_t + 1
        if h >= self.hb_period_ms:
            h = 0
            if self._tx(self._hb, self._hb_id):
                self.hb_sent = (self.hb_sent + 1) & _LIM30
            else:
                ok = False
        self._hb_t = h
        if ok and self._mflags & (F_BUS_OFF | F_SEND_FAIL):   # (no store on the common path)
            self._mflags &= ~(F_BUS_OFF | F_SEND_FAIL)
        self.flags = self._mflags | st[S_LF] | st[S_LF + 1]   # (leg_flags, the views)

    def receive(self):
        """Drain up to _MAX_RX frames, then per-drive bookkeeping (loss, heartbeat, age)."""
        self._ms = (self._ms + 1) & _LIM30   # wraps after 12 days; differences are masked
        st = self._st
        rx = self._rx
        d = self._rxbuf
        io = self._rxio
        # the whole drain, TPDO decode included, is one kernel call (4 frames a tick); it comes
        # back only for a drive's EMCY / heartbeat / SDO frame, which _dispatch handles
        st[S_NRX] = 0
        r = can_drain(st, d, rx, io)
        while r > 0:
            self._dispatch((r & 3) - 1, r & 0x780, r >> 12)
            r = can_drain(st, d, rx, io)
        n = -r
        self.rx_frames = (self.rx_frames + n) & _LIM30
        if n == _MAX_RX and self._any(0):
            self.rx_backlog = (self.rx_backlog + 1) & _LIM30
            self._mflags |= F_RX_BACKLOG
        elif self._mflags & F_RX_BACKLOG:
            self._mflags &= ~F_RX_BACKLOG
        ph = self.phase
        if ph >= PH_ENABLE and ph != PH_FAILED:
            f = can_post(st, st[S_SYNC], self.hb_timeout_ms, self.enable_req)
        else:
            f = can_post(st, 0, 0, self.enable_req)
        self.enabled = f >= EN_BIT
        f = self._mflags | (f & (EN_BIT - 1))
        self.flags = f
        self.flags_seen |= f

    def _dispatch(self, leg, fn, dlc):
        """The frames of one drive other than its TPDOs (receive() decodes those itself)."""
        d = self._rxbuf
        if fn == COB_EMCY and dlc >= 3:
            self._emcy(leg, d[0] | (d[1] << 8), d[2])
        elif fn == COB_HEARTBEAT and dlc >= 1:
            st = d[0]
            self.nmt[leg] = st
            self.hb_age[leg] = 0
            self.leg_flags[leg] &= ~F_HEARTBEAT_LOST
            if st == HB_BOOTUP:
                self._boot[leg] = 1
                if self.phase >= PH_ENABLE:
                    self.leg_flags[leg] |= F_DRIVE_RESET   # rebooted: PDO config lost
        elif fn == COB_SDO_TX and dlc >= 8:
            r = self._sdo_resp
            i = 0
            while i < 8:
                r[i] = d[i]
                i += 1
            self._sdo_leg = leg
            self._sdo_got = 1

    def _emcy(self, leg, code, reg):
        """FS §9: code 0000 = error reset; class from the code's top nibble and the register."""
        self.emcy_code[leg] = code
        self.emcy_reg[leg] = reg
        self.emcy_count[leg] = (self.emcy_count[leg] + 1) & _LIM30
        lf = self.leg_flags[leg] & ~_EMCY_BITS
        if code != 0:
            lf |= F_EMCY
            cls = code >> 12
            if cls == 2 or reg & ER_CURRENT:
                lf |= F_EMCY_OVERCURRENT
            if cls == 3 or reg & ER_VOLTAGE:
                lf |= F_EMCY_VOLTAGE
            if cls == 4 or reg & ER_TEMPERATURE:
                lf |= F_EMCY_OVERTEMP
            if cls == 8 or reg & ER_COMMUNICATION:
                lf |= F_EMCY_COMM
        self.leg_flags[leg] = lf

    def _controlword(self, leg):
        """CiA 402 sequencer (FS §6, §10 step 4): drive the state towards Operation enabled while
        enabling is requested; Fault only leaves through an explicit fault_reset()."""
        ps = self.pstate[leg]
        k = self._fr[leg]
        if k:
            if ps == PS_QUICK_STOP_ACTIVE:
                self._fr[leg] = 0
                return CW_ENABLE_OPERATION         # FS §6 transition 16: leave the hold
            if k == 1:
                self._fr[leg] = 2
                return CW_DISABLE_VOLTAGE          # bit 7 low first ...
            if ps == PS_FAULT and k < 20:
                self._fr[leg] = k + 1
                return CW_FAULT_RESET              # ... then the rising edge
            self._fr[leg] = 0
        if ps == PS_FAULT or ps == PS_FAULT_REACTION_ACTIVE or ps == PS_NOT_READY:
            return CW_DISABLE_VOLTAGE
        if not self.enable_req:
            return CW_SHUTDOWN
        if ps == PS_SWITCH_ON_DISABLED or ps == PS_UNKNOWN:
            return CW_SHUTDOWN
        if ps == PS_READY_TO_SWITCH_ON:
            return CW_SWITCH_ON
        if ps == PS_QUICK_STOP_ACTIVE:
            # the drive quick-stopped on its own (master lost, 6007h): it holds the hip with its
            # own loop; keep it there (a quick stop command keeps Quick stop active, FS §6).
            # Leaving the hold is a new bring-up (restart()), decided by the supervisor.
            return CW_QUICK_STOP
        return CW_ENABLE_OPERATION                 # Switched on -> enable; enabled -> keep

    def command(self, torque_l_mNm, torque_r_mNm):
        """RPDO1 (controlword + target torque) to each drive, then SYNC."""
        ph = self.phase
        if ph < PH_ENABLE or ph == PH_FAILED:
            self._st[S_SYNC] = 0
            return
        st = self._state
        if st is not None and st() == 4:         # pyb.CAN.BUS_OFF: do not even try
            self._bus_off()
            return
        ok = True
        st = self._st
        buf = self._rpdo_buf
        st[S_ENREQ] = self.enable_req  # a plain attribute: a property would make every store dearer
        # both RPDO1 payloads in one kernel call; a drive off the steady state goes through
        # the CiA 402 sequencer first (rare: bring-up, faults, disable)
        rest = rpdo_pack(st, torque_l_mNm, torque_r_mNm, buf)
        if rest:
            if rest & 1:
                st[S_CWX] = self._controlword(0)
            if rest & 2:
                st[S_CWX + 1] = self._controlword(1)
            rpdo_pack(st, torque_l_mNm, torque_r_mNm, buf)
        send = self._send
        rpdo = self._rpdo
        rpdo_id = self._rpdo_id
        try:                           # _tx() written out (3 frames a tick)
            send(rpdo[0], rpdo_id[0])
        except OSError:
            self._send_failed()
            ok = False
        try:
            send(rpdo[1], rpdo_id[1])
        except OSError:
            self._send_failed()
            ok = False
        try:                           # st[S_SYNC]: 1 when this tick's SYNC went out
            send(self._sync, COB_SYNC)
            st[S_SYNC] = 1
            self.sync_count = (self.sync_count + 1) & _LIM30
        except OSError:
            st[S_SYNC] = 0
            self._send_failed()
            ok = False
        # the master's own heartbeat, every hb_period_ms (the drives quick-stop without it)
        h = self._hb_t + 1
        if h >= self.hb_period_ms:
            h = 0
            if self._tx(self._hb, self._hb_id):
                self.hb_sent = (self.hb_sent + 1) & _LIM30
            else:
                ok = False
        self._hb_t = h
        if ok and self._mflags & (F_BUS_OFF | F_SEND_FAIL):   # (no store on the common path)
            self._mflags &= ~(F_BUS_OFF | F_SEND_FAIL)
        self.flags = self._mflags | self.leg_flags[0] | self.leg_flags[1]

    def _bus_off(self):
        self._st[S_SYNC] = 0
        if not self._mflags & F_BUS_OFF:
            self.bus_off_events += 1
        self._mflags |= F_BUS_OFF
        self.flags |= F_BUS_OFF
        self.flags_seen |= F_BUS_OFF
        # what the drives did meanwhile is unknown (a lost master makes them quick-stop,
        # 6007h): never resume with Enable operation before a fresh statusword says so
        self.pstate[0] = PS_UNKNOWN
        self.pstate[1] = PS_UNKNOWN

    def _tx(self, buf, cob):
        try:
            self._send(buf, cob)
            return True
        except OSError:
            self._send_failed()
            return False

    def _send_failed(self):
        if self.send_errors < _LIM30:
            self.send_errors += 1
        self._mflags |= F_SEND_FAIL
        self.flags |= F_SEND_FAIL
        self.flags_seen |= F_SEND_FAIL

    # ------------------------------------------------------------------ background
    def enable(self):
        self.enable_req = 1

    def disable(self):
        self.enable_req = 0

    def fault_reset(self, leg=-1):
        """Request the fault-reset edge (FS §6: 0x0000 then 0x0080) for one or both drives, or,
        for a drive holding in Quick stop active after losing the master, Enable operation
        (transition 16); the supervisor decides when (FS §10 step 6)."""
        for i in range(2):
            if (leg < 0 or leg == i) and self.pstate[i] in (PS_FAULT, PS_FAULT_REACTION_ACTIVE,
                                                            PS_QUICK_STOP_ACTIVE):
                self._fr[i] = 1
                self.fault_resets[i] += 1
        # EMCY flags stay until the drive says "error reset" (EMCY 0000)

    def restart(self):
        """Forget the bring-up; the next start() runs it again (e.g. after F_DRIVE_RESET)."""
        self.phase = PH_IDLE
        self._mflags = 0
        for i in range(2):
            self.leg_flags[i] = 0

    def _send_nmt(self, cmd, node):
        self._nmt[0] = cmd
        self._nmt[1] = node
        return self._tx(self._nmt, COB_NMT)

    def _build_script(self):
        """FS §5 CST mapping + FS §10 step 2, per drive: (leg, kind, index, sub, size, value)."""
        s = []
        for leg in range(2):
            nid = self.node_ids[leg]
            for item in (
                (_DL, 0x1400, 1, 4, 0x80000000 | (COB_RPDO1 + nid)),   # RPDO1 invalid
                (_DL, 0x1600, 0, 1, 0),
                (_DL, 0x1600, 1, 4, 0x60400010),                       # controlword
                (_DL, 0x1600, 2, 4, 0x60710010),                       # target torque
                (_DL, 0x1600, 0, 1, 2),
                (_DL, 0x1400, 2, 1, 1),                                # synchronous, every SYNC
                (_DL, 0x1400, 5, 2, self.rpdo_timeout_ms),             # RPDO deadline monitoring
                (_DL, 0x1400, 1, 4, COB_RPDO1 + nid),                  # RPDO1 valid
                (_DL, 0x1800, 1, 4, 0x80000000 | (COB_TPDO1 + nid)),
                (_DL, 0x1A00, 0, 1, 0),
                (_DL, 0x1A00, 1, 4, 0x60410010),                       # statusword
                (_DL, 0x1A00, 2, 4, 0x60770010),                       # torque actual
                (_DL, 0x1A00, 3, 4, 0x60610008),                       # modes display
                (_DL, 0x1A00, 0, 1, 3),
                (_DL, 0x1800, 2, 1, 1),
                (_DL, 0x1800, 1, 4, COB_TPDO1 + nid),
                (_DL, 0x1801, 1, 4, 0x80000000 | (COB_TPDO2 + nid)),
                (_DL, 0x1A01, 0, 1, 0),
                (_DL, 0x1A01, 1, 4, 0x60640020),                       # position actual
                (_DL, 0x1A01, 2, 4, 0x606C0020),                       # velocity actual
                (_DL, 0x1A01, 0, 1, 2),
                (_DL, 0x1801, 2, 1, 1),
                (_DL, 0x1801, 1, 4, COB_TPDO2 + nid),
                (_DL, 0x1006, 0, 4, 1000),                             # SYNC period 1000 us
                (_DL, 0x60C2, 1, 1, 1),                                # interpolation period
                (_DL, 0x60C2, 2, 1, 0xFD),                             # ... x 10^-3 s
                (_DL, 0x1017, 0, 2, self.hb_period_ms),                # heartbeat producer
                (_DL, 0x1016, 1, 4, (self.master_id << 16) | self.hb_timeout_ms),  # consumer
                (_DL, 0x605A, 0, 2, QS_OPTION_RAMP_HOLD),              # quick stop: ramp, hold
                (_DL, 0x6007, 0, 2, ABORT_CONN_QUICK_STOP),            # master lost: quick stop
                (_UL_RATED, 0x6076, 0, 4, 0),                          # motor rated torque mNm
                (_DL_MAXTQ, 0x6072, 0, 2, 0),                          # max torque per mille
                (_DL, 0x6060, 0, 1, MODE_CST),                         # modes of operation
                (_UL_CHECK, 0x6061, 0, 1, MODE_CST),                   # confirm (FS §7)
            ):
                s.append((leg,) + item)
        return s

    def _sdo_request(self, leg, kind, index, sub, size, value):
        b = self._sdo
        if kind == _UL_CHECK or kind == _UL_RATED:
            b[0] = 0x40
            value = 0
        else:
            b[0] = (0x2F, 0x2B, 0x27, 0x23)[size - 1]      # FS §4 expedited, size indicated
        b[1] = index & 0xFF
        b[2] = index >> 8
        b[3] = sub
        for i in range(4):
            b[4 + i] = (value >> (8 * i)) & 0xFF if i < size else 0
        self._sdo_got = 0
        self._t_sdo = self._ms
        return self._tx(b, COB_SDO_RX + self.node_ids[leg])

    def _fail(self, bit):
        self._mflags |= bit
        self.flags |= bit
        self.flags_seen |= bit
        self.phase = PH_FAILED
        return -1

    def start(self):
        """Step the bring-up (FS §10); call from background until it returns 1 (running) or -1
        (failed, see .flags).  0 = in progress.  Time comes from the tick count."""
        ph = self.phase
        if ph == PH_IDLE:
            self._script = self._build_script()
            self._step = 0
            self._boot[0] = 0
            self._boot[1] = 0
            for i in range(2):
                self.nmt[i] = HB_UNKNOWN
                self.pstate[i] = PS_UNKNOWN
                self.hb_age[i] = 0
                self.leg_flags[i] = 0
            self._mflags = 0
            self.enable_req = 0
            for i in range(2):
                self._send_nmt(NMT_RESET_COMM, self.node_ids[i])   # step 1
            self._t0 = self._ms
            self.phase = PH_WAIT_BOOT
            return 0
        if ph == PH_WAIT_BOOT:
            if self._boot[0] and self._boot[1]:
                self.phase = PH_CONFIG
                self._t_sdo = -1
                return 0
            if ((self._ms - self._t0) & _LIM30) > self.boot_timeout_ms:
                return self._fail(F_BOOT_TIMEOUT)
            return 0
        if ph == PH_CONFIG:
            return self._config_step()
        if ph == PH_ENABLE:
            if self.enabled:
                self.phase = PH_RUNNING
                return 1
            if ((self._ms - self._t0) & _LIM30) > self.enable_timeout_ms:
                return self._fail(F_ENABLE_TIMEOUT)
            return 0
        if ph == PH_RUNNING:
            return 1
        return -1

    def _config_step(self):
        s = self._script
        if self._t_sdo >= 0:                       # a request is outstanding
            if not self._sdo_got:
                if ((self._ms - self._t_sdo) & _LIM30) > self.sdo_timeout_ms:
                    return self._fail(F_SDO_TIMEOUT)
                return 0
            leg, kind, index, sub, size, value = s[self._step]
            r = self._sdo_resp
            if self._sdo_leg != leg or (r[1] | (r[2] << 8)) != index or r[3] != sub:
                self._sdo_got = 0                  # stale / foreign reply: keep waiting
                return 0
            data = r[4] | (r[5] << 8) | (r[6] << 16) | (r[7] << 24)
            if r[0] == 0x80:
                self.sdo_abort_code = data
                self.sdo_abort_index = (index << 8) | sub
                return self._fail(F_SDO_ABORT)
            if kind == _UL_CHECK or kind == _UL_RATED:
                if r[0] & 0xE3 != 0x43:            # upload response, expedited, size indicated
                    return self._fail(F_SDO_ABORT)
                n = 4 - ((r[0] >> 2) & 3)
                data &= (1 << (8 * n)) - 1
                if kind == _UL_CHECK and data != value:
                    return self._fail(F_MODE_MISMATCH)
                if kind == _UL_RATED:
                    self._set_scaling(data)
            elif r[0] != 0x60:
                return self._fail(F_SDO_ABORT)
            self._step += 1
            self._t_sdo = -1
            return 0
        if self._step >= len(s):
            for i in range(2):
                self._send_nmt(NMT_START, self.node_ids[i])       # step 3
            self.enable_req = 1
            self._t0 = self._ms
            for i in range(2):
                self.hb_age[i] = 0
            self.phase = PH_ENABLE
            return 0
        leg, kind, index, sub, size, value = s[self._step]
        if kind == _DL_MAXTQ:
            value = self._max_permille
        self._sdo_request(leg, kind, index, sub, size, value)
        return 0
