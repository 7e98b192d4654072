# The IMU poll kernel (firmware/kernels.py imu_poll) against its plain twin
# (firmware/drivers/mpu9250.py poll_plain): two drivers on the same scripted SPI (FIFO counts
# chosen by an LCG: empty, one or two packets, misaligned, above half full with and without the
# overflow bit; packets valid, with their low bytes varied, or random), every state word, the
# quaternion and the atan2 arguments compared after every poll.  The FIFO resets they ask for
# (MPU9250.poll_reset) run the same on both.  Used by test_mpu9250.py (pytest, unix, wasm) and
# by perf_tick.py kernels (the emulated boards).
from firmware.drivers import mpu9250 as IMU
from hil_bench.stand_ins.stub_hw import imu_packet

try:
    from tests.firmware.lcg import Lcg
except ImportError:      # the emulated boards import the case modules from their own folder
    from lcg import Lcg

_PKT = imu_packet(5000)
_READY = IMU._NAMES.index("ready")
_COUNTS = (0, 0, 28, 28, 28, 56, 27, 40, 0, 28, 560, 1008, 600, 28, 3, 28)


class ScriptedSpi:
    """write_readinto answers from the cases' LCG (both drivers see the same)."""

    def __init__(self, seed):
        self._next = Lcg(seed).u16

    def write_readinto(self, w, r):
        a = w[0]
        if a == 0xF2:                              # FIFO_COUNTH | READ: the count, big-endian
            c = _COUNTS[self._next() % len(_COUNTS)]
            r[1] = c >> 8
            r[2] = c & 0xFF
        elif a == 0xF4:                            # FIFO_R_W | READ: a packet
            k = self._next()
            for i in range(IMU.PACKET_LEN):
                v = _PKT[i] if k & 1 else self._next() & 0xFF
                if k & 2 and (i & 3) >= 2:
                    v = self._next() & 0xFF        # the low bytes varied
                r[1 + i] = v
        elif a == 0xBA:                            # INT_STATUS | READ
            r[1] = 0x10 if self._next() & 1 else 0x01
        else:                                      # a write
            for i in range(len(r)):
                r[i] = 0


class Pin:
    def value(self, v=None):
        return 1


def compare(n, seed):
    """n polls, the kernel where the runtime has one (MPU9250's default) against the twin.
    Returns (polls, mismatches, packets accepted)."""
    a = IMU.MPU9250(ScriptedSpi(seed), Pin())
    b = IMU.MPU9250(ScriptedSpi(seed), Pin())
    b._poll = IMU.poll_plain
    bad = 0
    for d in (a, b):
        d._s[_READY] = 1                      # (init() needs a DMP image)
        d.set_poll_ms(5)
    for i in range(n):
        if i == n // 2:
            for d in (a, b):
                d._s[_READY] = 0              # not ready: ageing only
        if i == n // 2 + 20:
            for d in (a, b):
                d._s[_READY] = 1
        ra = a.poll()
        rb = b.poll()
        if (ra != rb or list(a._s) != list(b._s) or list(a.quat) != list(b.quat)
                or list(a._nd) != list(b._nd)):
            bad += 1
    return n, bad, a.packets
