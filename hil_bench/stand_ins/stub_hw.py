# The real drivers + firmware/hw.py DriverHw on the byte-level chip stubs of stand_ins/chips/.
#
# MicroPython-compatible (all three runtimes).  What `make alloc-check`, the drivers-stack session
# test and `make bench` run when they want "the firmware as it runs on a board, minus the board":
# every sensor value reaches the loop through the real driver's SPI / CAN / UART byte protocol.
#
#   4 x AS5048A stub   hips with torque on them follow the loop's hip references through the
#                      same first-order lag as loopback_hw (angle += (ref - angle) / 8 per ms);
#                      knees sit at a fixed angle; one count of sensor noise on all four.  Each encoder has a mounting offset (software zero) so a joint angle
#                      of 0 is not the 14-bit count 0 (which the driver re-checks with a DIAG read).
#   MPU-9250 stub      the DMP image is uploaded and verified by MPU9250.init(); afterwards one
#                      28-byte DMP packet (fixed torso pitch) enters the FIFO every 5 ms (200 Hz).
#   2 x TMC5130 stub   clutch steppers with a mechanical end stop (homing stalls into it) that
#                      reach a commanded position ~150 datagrams (= polls = ms) later.
#   CiA 402 stubs      two drives on a fake pyb.CAN: NMT / SDO bring-up, SYNC-triggered TPDOs with
#                      the lagged hip angle and rate as position / velocity actual.
#   RAM block device   the SD card: a small ring of blocks that never fills (the log region looks
#                      endless), so the logger's steady-state path is what runs.
#   fake BLE UART      the scripted pilot's button presses and a 5 Hz crutch heartbeat arrive as
#                      real protocol frames (firmware/protocol.py), taken from a table encoded at
#                      construction, so injecting them per tick allocates nothing.
#
# Per tick the stand-ins' own work (pre_tick / post_tick) allocates nothing either; only
# background() (BLE parsing and ACKs, SD block writes, the CAN bring-up) may allocate, exactly as
# on the board.
from array import array

from firmware import params as P
from firmware import protocol as PR
from firmware.control import loop as L
from firmware.control.loop import Loop
from firmware.drivers import as5048a as ENC
from firmware.drivers import mpu9250 as IMU
from firmware.drivers import stepper as STP
from firmware.drivers import can_drive as CAN
from firmware.drivers import sdlog as SD
from firmware.drivers import ble as BLE
from firmware.drivers import feedback as FB
from firmware.fixed import crc16_ccitt
from firmware.hw import DriverHw
from hil_bench.stand_ins.scripted_pilot import ScriptedPilot, ScriptedRun, DEFAULT_SESSION
from hil_bench.stand_ins.chips.fakebus import FakePin, FakeSPI
from hil_bench.stand_ins.chips.stub_as5048a import StubAS5048A
from hil_bench.stand_ins.chips.stub_mpu9250 import StubMPU9250, IMAGE_SIZE
from hil_bench.stand_ins.chips.stub_tmc5130 import StubTMC5130, RAMP_STAT
from hil_bench.stand_ins.chips.stub_cia402 import FakeCAN, StubDrive
from hil_bench.stand_ins.chips.ramdisk import RamBlockDev

_LAG_SHIFT = 3            # as loopback_hw: ~8 ms time constant
_VEL_LIM = 2000000        # mdeg/s clamp of the plant rate (keeps units * 256 below 2**30)
_MASK24 = 0xFFFFFF
ENC_ZERO = (4321, 9876, 1234, 15000)   # encoder mounting offsets (counts): hip L, hip R, knee L, knee R
KNEE_MDEG = 3000          # fixed knee angle reported by the knee encoders
PITCH_MDEG = 5000         # torso pitch carried by the DMP packets (+ = leaning forward)
IMU_PERIOD_MS = 5         # DMP FIFO rate 200 Hz (mpu9250.DMP_RATE_HZ)
CLUTCH_DATAGRAMS = 150    # datagrams (one per poll = per ms) until a clutch move completes
STALL_DATAGRAMS = 100     # datagrams until a homing move hits the end stop
HEARTBEAT_MS = 200        # crutch heartbeat period (protocol.HEARTBEAT_PERIOD_MS)
NODE_IDS = (1, 2)


def mdeg_to_count(mdeg, zero):
    """Joint angle -> 14-bit encoder count with the mounting offset `zero` (nearest count).
    360000 mdeg = 16384 counts = 5625 * 64 / 256 ... i.e. count = mdeg * 256 / 5625."""
    return (zero + (mdeg * 256 + 2812) // 5625) & 0x3FFF


# ---------------------------------------------------------------------------------- peripherals
class ClutchTMC5130(StubTMC5130):
    """The TMC5130 stub plus the clutch tang's end stop: a move to a target below the stop
    (a negative XTARGET: the driver's homing run) never reaches its position; instead the
    stallGuard stop event (RAMP_STAT event_stop_sg) is raised STALL_DATAGRAMS datagrams later."""

    def __init__(self):
        StubTMC5130.__init__(self)
        self.reach_after = CLUTCH_DATAGRAMS
        self._stall_in = -1
        self.homing_runs = 0

    def on_deselect(self):
        StubTMC5130.on_deselect(self)  # (class attribute call: no super object allocated)
        if self.n != 5:
            return
        m = self.mosi
        if m[0] == 0x80 | 0x2D and m[1] & 0x80:   # XTARGET write, negative target
            self.countdown = -1
            self.status &= ~0x20
            self._stall_in = STALL_DATAGRAMS
            self.homing_runs += 1
        elif self._stall_in > 0:
            self._stall_in -= 1
            if self._stall_in == 0:
                self._stall_in = -1
                self.regs[RAMP_STAT * 4 + 3] |= 0x40


class RingBlockDev(RamBlockDev):
    """An SD card whose log region looks endless: block n is stored at n % nblocks."""

    VIRTUAL_BLOCKS = 1 << 20

    def readblocks(self, block_num, buf, offset=0):
        return RamBlockDev.readblocks(self, block_num % self.nblocks, buf, offset)

    def writeblocks(self, block_num, buf, offset=0):
        return RamBlockDev.writeblocks(self, block_num % self.nblocks, buf, offset)

    def ioctl(self, op, arg):
        if op == 4:
            return self.VIRTUAL_BLOCKS
        return RamBlockDev.ioctl(self, op, arg)


class FakeUART:
    """machine.UART look-alike for the BLE link: any() / readinto(buf, n) / write(buf).  RX is a
    preallocated ring the crutch fake fills; TX bytes are counted (and kept in .tx when
    .record is set: tests only, it allocates)."""

    def __init__(self, size=1024):
        self.buf = bytearray(size)
        self.size = size
        self.head = 0
        self.count = 0
        self.tx_bytes = 0
        self.tx_writes = 0
        self.overruns = 0
        self.record = False
        self.tx = bytearray()

    def feed(self, src, off, n):
        i = 0
        while i < n:
            if self.count >= self.size:
                self.overruns += 1
                return
            self.buf[(self.head + self.count) % self.size] = src[off + i]
            self.count += 1
            i += 1

    def any(self):
        return self.count

    def readinto(self, buf, n=-1):
        if n < 0 or n > len(buf):
            n = len(buf)
        if n > self.count:
            n = self.count
        i = 0
        while i < n:
            buf[i] = self.buf[self.head]
            self.head = (self.head + 1) % self.size
            i += 1
        self.count -= n
        return n

    def write(self, data):
        n = len(data)
        self.tx_bytes += n
        self.tx_writes += 1
        if self.record:
            self.tx.extend(data)
        return n


class FakePWM:
    """machine.PWM look-alike for the buzzer."""

    def __init__(self):
        self.hz = 0
        self.duty = 0

    def freq(self, hz=None):
        if hz is not None:
            self.hz = hz
        return self.hz

    def duty_u16(self, d=None):
        if d is not None:
            self.duty = d
        return self.duty


_WIRE_MAX = 24            # longest encoded BUTTON / HEARTBEAT frame (9 bytes framed, stuffed x2 worst)
_RAW_MAX = 12             # VF TYPE SEQ LEN, a body of up to BUTTON_LEN, CRC-16
_K_HEARTBEAT = 4          # kinds 0..3: BUTTON for EV 1..4; 4..7: HEARTBEAT with held 0..3


class Crutch:
    """The crutch's BLE module: BUTTON frames for each pilot event and HEARTBEAT frames for each
    held level, encoded per send into preallocated buffers (header, body, CRC-16, COBS, the
    0x24/0x25/0x7D stuffing and the delimiter of firmware/protocol.py, without its allocating
    helpers: tests/host/test_stub_hw.py checks every kind and sequence number against
    protocol.encode_frame), so sending allocates nothing and the stand-in needs ~100 bytes
    instead of a 49 KB table of every frame.  A button's `held` byte assumes the other button
    is not held (true for the scripted sessions)."""

    def __init__(self, uart):
        self.uart = uart
        self.raw = bytearray(_RAW_MAX)
        self.cobs = bytearray(_RAW_MAX + 2)
        self.wire = bytearray(_WIRE_MAX)
        self.seq = 0
        self.held = 0
        self.sent = 0
        # per kind: TYPE, LEN and the body bytes (constant; only SEQ and the CRC change)
        btn = ((PR.BTN_FORWARD, PR.ACT_PRESS, PR.HELD_FWD), (PR.BTN_FORWARD, PR.ACT_RELEASE, 0),
               (PR.BTN_BACKWARD, PR.ACT_PRESS, PR.HELD_BACK), (PR.BTN_BACKWARD, PR.ACT_RELEASE, 0))
        self.kinds = []
        for k in range(8):
            if k < _K_HEARTBEAT:
                b, a, h = btn[k]
                self.kinds.append((PR.T_BUTTON, PR.button_body(b, a, h)))
            else:
                self.kinds.append((PR.T_HEARTBEAT, PR.heartbeat_body(k - _K_HEARTBEAT)))

    def encode(self, kind, seq):
        """Wire bytes of frame `kind` with sequence number `seq` into self.wire; returns their
        count.  Allocation-free."""
        typ, body = self.kinds[kind]
        raw = self.raw
        n = len(body)
        raw[0] = PR.VERSION << 4
        raw[1] = typ
        raw[2] = seq
        raw[3] = n
        i = 0
        while i < n:
            raw[4 + i] = body[i]
            i += 1
        n += 4
        crc = crc16_ccitt(raw, 0, n)
        raw[n] = crc >> 8
        raw[n + 1] = crc & 0xFF
        n += 2
        # COBS (frames are far shorter than 254 bytes: no 0xFF blocks)
        cobs = self.cobs
        code_at = 0
        o = 1
        i = 0
        while i < n:
            if raw[i] == 0:
                cobs[code_at] = o - code_at
                code_at = o
            else:
                cobs[o] = raw[i]
            o += 1
            i += 1
        cobs[code_at] = o - code_at
        # stuffing, then the delimiter
        wire = self.wire
        w = 0
        i = 0
        while i < o:
            c = cobs[i]
            if c == 0x24 or c == 0x25 or c == PR.ESC:
                wire[w] = PR.ESC
                wire[w + 1] = c ^ PR.ESC_XOR
                w += 2
            else:
                wire[w] = c
                w += 1
            i += 1
        wire[w] = PR.DELIM
        return w + 1

    def _send(self, kind):
        self.uart.feed(self.wire, 0, self.encode(kind, self.seq))
        self.seq = (self.seq + 1) & 0xFF
        self.sent += 1

    def send_event(self, ev):
        """A pilot event code (loop.EV_*) as a BUTTON frame."""
        if ev == L.EV_FWD_PRESS:
            self.held |= PR.HELD_FWD
        elif ev == L.EV_FWD_RELEASE:
            self.held &= ~PR.HELD_FWD
        elif ev == L.EV_BACK_PRESS:
            self.held |= PR.HELD_BACK
        elif ev == L.EV_BACK_RELEASE:
            self.held &= ~PR.HELD_BACK
        else:
            return
        self._send(ev - 1)

    def send_heartbeat(self):
        self._send(_K_HEARTBEAT + (self.held & 3))


def imu_packet(pitch_mdeg, mount=IMU.MOUNT_BACK_VERTICAL):
    """A 28-byte DMP FIFO packet (FS §5: quaternion Q30 int32 big-endian w, x, y, z, then
    accel and gyro) whose body-frame quaternion is a pure pitch rotation.  Background (floats)."""
    import math

    half = pitch_mdeg * math.pi / 360000.0
    bw, bx, by, bz = math.cos(half), 0.0, math.sin(half), 0.0
    if mount == IMU.MOUNT_BACK_VERTICAL:
        # q_body = q_chip (x) m with m = (1, -1, 1, 1) / 2 (FS §8)  =>  q_chip = q_body (x) m*
        mw, mx, my, mz = 0.5, 0.5, -0.5, -0.5
        cw = bw * mw - bx * mx - by * my - bz * mz
        cx = bw * mx + bx * mw + by * mz - bz * my
        cy = bw * my - bx * mz + by * mw + bz * mx
        cz = bw * mz + bx * my - by * mx + bz * mw
        bw, bx, by, bz = cw, cx, cy, cz
    pkt = bytearray(IMU.PACKET_LEN)
    q = (bw, bx, by, bz)
    for i in range(4):
        v = int(round(q[i] * 1073741824.0))
        if v > 2147483647:
            v = 2147483647
        v &= 0xFFFFFFFF
        pkt[4 * i] = (v >> 24) & 0xFF
        pkt[4 * i + 1] = (v >> 16) & 0xFF
        pkt[4 * i + 2] = (v >> 8) & 0xFF
        pkt[4 * i + 3] = v & 0xFF
    pkt[20] = 0x40                  # accel z = 1 g at +-2 g (16384 LSB/g), big-endian
    return pkt


class StubBoard:
    """The chips and buses of one exoskeleton, as stubs, plus the plant that closes the loop."""

    def __init__(self, start_angle_mdeg=0):
        self.enc_spi = FakeSPI()
        self.imu_spi = FakeSPI()
        self.stp_spi = FakeSPI()
        self.enc_cs = [FakePin(1) for _ in range(4)]
        self.enc = [StubAS5048A() for _ in range(4)]
        for i in range(4):
            self.enc_spi.attach(self.enc_cs[i], self.enc[i])
        self.imu_cs = FakePin(1)
        self.imu = self.imu_spi.attach(self.imu_cs, StubMPU9250())
        self.stp_cs = [FakePin(1), FakePin(1)]
        self.stp = [ClutchTMC5130(), ClutchTMC5130()]
        for i in range(2):
            self.stp_spi.attach(self.stp_cs[i], self.stp[i])
        self.can = FakeCAN(depth=32)
        self.drives = [StubDrive(self.can, NODE_IDS[0]), StubDrive(self.can, NODE_IDS[1])]
        self.sd = RingBlockDev(8)      # 4 KB: the log wraps in it (only its writes count)
        self.uart = FakeUART()
        self.crutch = Crutch(self.uart)
        self.led = FakePin(0)
        self.buzzer = FakePWM()
        self.imu_pkt = imu_packet(PITCH_MDEG)
        self.dmp_image = bytes(range(256)) * (IMAGE_SIZE // 256) + bytes(IMAGE_SIZE % 256)
        # plant state: hip angle (mdeg) and rate (mdeg/s) per leg
        self.angle = array("i", [start_angle_mdeg, start_angle_mdeg])
        self.vel = array("i", [0, 0])
        self.ms = 0
        self.sync_plant()

    def sync_plant(self):
        """Put the plant state into the chips: encoder counts and drive position / velocity.
        The encoders carry one count of sensor noise (a dither toggling every 64 ms), as a real
        AS5048A does at rest; a perfectly constant count would read as a frozen sensor."""
        dither = (self.ms >> 6) & 1
        for leg in range(2):
            a = self.angle[leg]
            self.enc[leg].angle = (mdeg_to_count(a, ENC_ZERO[leg]) + dither) & 0x3FFF
            d = self.drives[leg]
            d.pos = a * 256 // 225              # 409600 units per output turn
            d.vel = self.vel[leg] * 256 // 225
        self.enc[2].angle = (mdeg_to_count(KNEE_MDEG, ENC_ZERO[2]) + dither) & 0x3FFF
        self.enc[3].angle = (mdeg_to_count(KNEE_MDEG, ENC_ZERO[3]) + dither) & 0x3FFF

    def step_plant(self, out):
        """1 ms of the plant after a tick: a hip with torque on it lags the commanded reference
        (a hip without torque - drives off, boot - stays where it is)."""
        for leg in range(2):
            if out[L.O_TAU_L + leg] == 0:
                self.vel[leg] = 0
                continue
            d = (out[L.O_REF_L + leg] - self.angle[leg]) >> _LAG_SHIFT
            self.angle[leg] += d
            v = d * 1000
            if v > _VEL_LIM:
                v = _VEL_LIM
            elif v < -_VEL_LIM:
                v = -_VEL_LIM
            self.vel[leg] = v
        self.sync_plant()

    def step_devices(self):
        """1 ms of device time before a tick: DMP packet every 5 ms, drive heartbeats."""
        self.ms += 1
        if self.ms % IMU_PERIOD_MS == 0:
            self.imu.push(self.imu_pkt, IMU.PACKET_LEN)
        self.drives[0].tick_ms()
        self.drives[1].tick_ms()


def build_hw(board, ticks_us=None, ring_blocks=8, ring=None):
    """The real drivers on the stub buses, wired into a DriverHw (as firmware/board.py does on
    machine buses).  The BLE link's handler is the DriverHw itself.  ring_blocks, ring: the SD
    log's RAM ring (the driver's default of 8 blocks on the heap; heap_session.py passes the
    board's size, card.py, and memory outside the heap as board.py does on a pyboard)."""
    encs = []
    for i in range(4):
        e = ENC.AS5048A(board.enc_spi, board.enc_cs[i])
        e.set_zero(ENC_ZERO[i])
        encs.append(e)
    imu = IMU.MPU9250(board.imu_spi, board.imu_cs, delay_ms=_no_delay)
    knees = [STP.TMC5130(board.stp_spi, board.stp_cs[0]), STP.TMC5130(board.stp_spi, board.stp_cs[1])]
    drives = CAN.CanMaster(board.can, NODE_IDS)
    # FakeCAN builds its per-length views of the receive buffer on the first recv(); do it now
    # (stub-side, once) rather than inside the first tick.
    board.can._make_views(drives._rxmv)
    sdlog = SD.SdLog(board.sd, ring_blocks=ring_blocks, ring=ring)
    link = BLE.BleLink(board.uart, None)
    cue = FB.Feedback(board.led, board.buzzer)
    hw = DriverHw(encs, imu, knees, drives, sdlog, link=link, cue=cue, ticks_us=ticks_us)
    link.handler = hw
    return hw


def _no_delay(ms):
    return None


# ------------------------------------------------------------------------------------ session
class StubSession(ScriptedRun):
    """The scripted session (hil_bench/stand_ins/session.py) on the drivers + stubs stack.

    Bring-up first, as on a board: DriverHw.start() (encoder diagnostics, IMU init with the DMP
    upload, clutch homing started), then ticks + background() with the pilot idle (the crutch
    only sends its heartbeat) until the CAN drives are enabled (hw.ready), both knee clutches
    report locked and the pilot link is up; then the script runs.
    One step() = devices (1 ms) -> pilot -> Loop.tick() -> plant -> Loop.background()."""

    def __init__(self, values=None, session=DEFAULT_SESSION, ticks_us=None, max_boot_ticks=3000,
                 boot=True, start=True, ring_blocks=8, ring=None):
        values = values if values is not None else P.defaults()
        seated = values[P.P_SEATED_ANGLE_DEG] * 1000 // P.TABLE[P.P_SEATED_ANGLE_DEG][3]
        self.board = StubBoard(seated)
        self.hw = build_hw(self.board, ticks_us, ring_blocks, ring)
        self.loop = Loop(self.hw, values)
        self.hw.attach(self.loop)
        self.pilot = ScriptedPilot(session)
        # start=False: the caller runs self.start() itself (to time or measure it)
        self.problems = self.start() if start else []
        self.piloting = 0
        self.visited = 0
        self.ticks = 0
        self.boot_ticks = 0
        self.checksum = 0
        self._hb_ms = 0
        if boot:
            self.bring_up(max_boot_ticks)

    def start(self):
        """DriverHw.start(): encoder diagnostics, IMU init with the DMP upload, homing started."""
        self.problems = self.hw.start(dmp_image=self.board.dmp_image)
        return self.problems

    def bring_up(self, max_ticks):
        """Tick and run background until the stack is ready for the pilot, then hand over to
        the pilot; returns the boot ticks.  (A harness that wraps the tick itself runs its own
        loop of pre_tick / tick / post_tick / background until is_up(), then start_pilot().)"""
        n = 0
        while n < max_ticks and not self.is_up():
            self.step()
            n += 1
        self.start_pilot(n)
        return n

    def start_pilot(self, boot_ticks=0):
        self.boot_ticks = boot_ticks
        self.piloting = 1
        self.visited = 0

    def is_up(self):
        link = self.hw.link
        return (self.hw.ready and self.loop.meas[L.M_KNEE_LOCKED] == 3
                and (link is None or link.pilot_ok))

    # The parts of one step, so a harness can wrap only Loop.tick() (heap lock, timing).
    def pre_tick(self):
        """Device time, then the pilot (its events go out as BLE frames).  Allocation-free."""
        self.board.step_devices()
        if self.piloting:
            ev = self.pilot.poll(self.loop.fsm)
            if ev:
                self.board.crutch.send_event(ev)
        # the crutch is connected from power-up: heartbeats from the first ms on
        if self._hb_ms == 0:
            self.board.crutch.send_heartbeat()
        self._hb_ms += 1
        if self._hb_ms >= HEARTBEAT_MS:
            self._hb_ms = 0

    def post_tick(self):
        """The plant follows the tick's outputs; bookkeeping and the digest.  Allocation-free."""
        loop = self.loop
        self.board.step_plant(loop.out)
        if self.piloting:
            self.visited |= 1 << loop.fsm.state
            self.ticks += 1
        # 24-bit running digest of outputs and measurements (compare runtimes byte for byte)
        h = self.checksum
        out = loop.out
        for i in range(L.N_OUT):
            h = ((h << 5) ^ (h >> 19) ^ (out[i] & _MASK24)) & _MASK24
        meas = loop.meas
        for i in range(L.N_MEAS):
            h = ((h << 5) ^ (h >> 19) ^ (meas[i] & _MASK24)) & _MASK24
        self.checksum = h

    def step(self):
        self.pre_tick()
        self.loop.tick()
        self.post_tick()
        self.loop.background()
