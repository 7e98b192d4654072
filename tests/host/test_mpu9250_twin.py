"""MPU-9250 twin against the fact sheet (shared/reference/mpu9250_dmp.md) and the real driver
(firmware/drivers/mpu9250.py) against the twin with every fault knob."""
import hashlib
import math
import random
import struct
import sys

import numpy as np
import pytest

from hypothesis import given, settings, strategies as st

from hil_bench.buses import SPI, Pin
from hil_bench.devices import mpu9250 as TW
from hil_bench.devices.mpu9250 import MPU9250Twin, euler_zyx_matrix
from firmware.drivers import mpu9250 as M

IMAGE = random.Random(2024).randbytes(M.DMP_IMAGE_SIZE)  # stand-in: the real image is not ours
WORKED = bytes.fromhex("3f071719 00000000 0b1d0d3f 00000000 ea1c 0000 3c24 0000 00a4 0000".replace(" ", ""))


def rig(mount="back_vertical", torso=None, seed=1, **kw):
    spi = SPI(polarity=1, phase=1)
    cs = Pin("imu_cs")
    twin = spi.attach(cs, MPU9250Twin(torso=torso, mount=mount, seed=seed, **kw))
    drv_mount = M.MOUNT_BACK_VERTICAL if mount == "back_vertical" else M.MOUNT_ALIGNED
    imu = M.MPU9250(spi, cs, drv_mount, lambda ms: twin.advance(ms / 1000.0))
    return spi, cs, twin, imu


def run(imu, twin, n_ms):
    got = 0
    for _ in range(n_ms):
        twin.advance(0.001)
        got += imu.poll()
    return got


def sagittal_pitch_deg(pitch, roll=0.0, yaw=0.0):
    """FS §8 singularity-free pitch from the body->world matrix (independent float reference)."""
    r = np.array(euler_zyx_matrix(pitch, roll, yaw))
    return math.degrees(math.atan2(-r[2, 0], r[2, 2]))


# --- twin vs fact sheet --------------------------------------------------------------------

def test_twin_reproduces_worked_packet():
    twin = MPU9250Twin(mount="aligned", angle_noise_deg=0, accel_noise_lsb=0, gyro_noise_lsb=0)
    twin.make_packet(19.95)                      # previous packet 5 ms earlier: 10 deg/s about y
    assert twin.make_packet(20.0, dt=0.005) == WORKED


def test_twin_register_basics():
    spi, cs, twin, _ = rig()
    rx = bytearray(2)
    cs.value(0)
    spi.write_readinto(b"\xf5\x00", rx)          # FS §1: read WHO_AM_I -> xx 71
    cs.value(1)
    assert rx[1] == 0x71
    cs.value(0)
    spi.write_readinto(b"\xeb\x00", rx)          # PWR_MGMT_1 reset value 0x01
    cs.value(1)
    assert rx[1] == 0x01
    assert twin.fifo_size() == 512               # until ACCEL_CONFIG2 selects 1 KiB


# --- driver against the twin ---------------------------------------------------------------

def test_init_upload_verified_and_rate():
    spi, cs, twin, imu = rig(expected_sha256=hashlib.sha256(IMAGE).hexdigest())
    assert imu.init(IMAGE) == M.E_OK
    rep = twin.upload_report()
    assert rep["uploaded"] and rep["verified"] and rep["matches"] and rep["prgm_start"] == 0x0400
    assert rep["bank_crossings"] == 0
    assert twin.fifo_size() == 1024 and twin.running()
    assert abs(twin.dmp_period_s() - 0.005) < 1e-12
    got = run(imu, twin, 1000)
    assert 195 <= got <= 201                     # 200 Hz
    assert imu.flags == 0 and imu.age_ms <= 5


def test_twin_refuses_unverified_upload():
    spi, cs, twin, imu = rig()
    imu._mem_verify = lambda addr, data, start, n: True   # a driver that skips the read-back
    assert imu.init(IMAGE) == M.E_OK
    assert twin.image_uploaded and not twin.image_verified and not twin.running()
    assert run(imu, twin, 100) == 0
    assert imu.flags & M.F_STALE


def test_pitch_tracks_plant_back_mount():
    state = {"t": 0.0}

    def torso():
        t = state["t"]
        return (15.0 + 25.0 * math.sin(2 * math.pi * 0.5 * t), 0.0, 30.0 * t)  # pitch, roll, yaw drift

    spi, cs, twin, imu = rig(torso=torso)
    assert imu.init(IMAGE) == M.E_OK
    worst = 0.0
    for i in range(3000):
        state["t"] = i * 0.001
        twin.advance(0.001)
        if imu.poll():
            ref = torso()[0]
            worst = max(worst, abs(imu.pitch_mdeg / 1000.0 - ref))
    assert worst < 0.5                            # noise 0.02 deg + up to one packet of motion


def test_fact_sheet_bend_plus_yaw_and_roll():
    spi, cs, twin, imu = rig(angle_noise_deg=0)
    assert imu.init(IMAGE) == M.E_OK
    for pitch, roll, yaw in ((30, 0, 40), (-10, 0, -135), (100, 0, 90), (30, 10, 20), (5, -15, 0)):
        twin.pitch_deg, twin.roll_deg, twin.yaw_deg = pitch, roll, yaw
        run(imu, twin, 10)
        assert abs(imu.pitch_mdeg / 1000.0 - sagittal_pitch_deg(pitch, roll, yaw)) < 0.02, (pitch, roll)


def test_aligned_mount():
    spi, cs, twin, imu = rig(mount="aligned", angle_noise_deg=0)
    assert imu.init(IMAGE) == M.E_OK
    twin.pitch_deg = -12.5
    run(imu, twin, 10)
    assert abs(imu.pitch_mdeg + 12500) < 20


def test_wrong_who_am_i():
    spi, cs, twin, imu = rig()
    twin.who_am_i = 0x70
    assert imu.init(IMAGE) == M.E_WHOAMI
    assert imu.flags & M.F_WHOAMI and not twin.running()
    assert run(imu, twin, 20) == 0


def test_driver_waits_after_reset():
    spi, cs, twin, _ = rig(reset_busy_s=0.1)
    fast = M.MPU9250(spi, cs, M.MOUNT_BACK_VERTICAL, lambda ms: None)  # does not let time pass
    assert fast.init(IMAGE) == M.E_WHOAMI
    spi2, cs2, twin2, imu2 = rig(reset_busy_s=0.1)
    assert imu2.init(IMAGE) == M.E_OK


def test_stall_goes_stale_and_recovers():
    spi, cs, twin, imu = rig()
    imu.init(IMAGE)
    run(imu, twin, 50)
    twin.stall = True
    run(imu, twin, M.STALE_MS + 5)
    assert imu.flags & M.F_STALE and imu.age_ms > M.STALE_MS
    twin.stall = False
    assert run(imu, twin, 10) >= 1
    assert not imu.flags & M.F_STALE


def test_corrupt_packet_detected_and_recovered():
    spi, cs, twin, imu = rig()
    imu.init(IMAGE)
    run(imu, twin, 20)
    twin.pitch_deg = 25.0
    twin.corrupt_next = 1
    run(imu, twin, 6)
    assert imu.corrupt == 1 and imu.flags & M.F_CORRUPT
    run(imu, twin, M.FIFO_RESET_MS + 20)
    assert not imu.flags & M.F_CORRUPT and abs(imu.pitch_mdeg - 25000) < 200


def test_misaligned_fifo_detected_and_recovered():
    spi, cs, twin, imu = rig()
    imu.init(IMAGE)
    run(imu, twin, 20)
    twin.drop_byte_next = 1
    run(imu, twin, 12)
    assert imu.misaligned == 1
    run(imu, twin, M.FIFO_RESET_MS + 20)
    assert imu.flags == 0 and imu.age_ms <= 5


def test_overflow_detected_and_recovered():
    spi, cs, twin, imu = rig()
    imu.init(IMAGE)
    run(imu, twin, 20)
    twin.force_overflow()
    assert len(twin.fifo) == 1024
    run(imu, twin, 1)
    assert imu.overflows == 1 and imu.flags & M.F_OVERFLOW
    assert len(twin.fifo) == 0
    run(imu, twin, M.FIFO_RESET_MS + 20)
    assert imu.flags == 0


def test_overflow_when_host_stops_reading():
    spi, cs, twin, imu = rig()
    imu.init(IMAGE)
    twin.advance(1.0)                             # 200 packets = 5600 bytes into a 1 KiB FIFO
    assert len(twin.fifo) == 1024 and twin.regs[0x3A] & 0x10
    run(imu, twin, 1)
    assert imu.overflows == 1
    run(imu, twin, M.FIFO_RESET_MS + 20)
    assert imu.flags == 0


def test_stuck_fifo_count():
    spi, cs, twin, imu = rig()
    imu.init(IMAGE)
    run(imu, twin, 20)
    twin.stuck_count = 28
    twin.stall = True
    run(imu, twin, 200)
    assert imu.corrupt >= 1 and imu.flags & M.F_STALE
    twin.stuck_count = None
    twin.stall = False
    run(imu, twin, 200)
    assert imu.flags == 0


_PROP = {}


def _prop_rig():
    if not _PROP:
        spi, cs, twin, imu = rig(angle_noise_deg=0, accel_noise_lsb=0, gyro_noise_lsb=0)
        assert imu.init(IMAGE) == M.E_OK
        _PROP["rig"] = (twin, imu)
    return _PROP["rig"]


@settings(max_examples=150, deadline=None)
@given(st.floats(-85, 150), st.floats(-25, 25), st.floats(-180, 180))
def test_pitch_property_against_float_reference(pitch, roll, yaw):
    twin, imu = _prop_rig()
    twin.pitch_deg, twin.roll_deg, twin.yaw_deg = pitch, roll, yaw
    run(imu, twin, 6)
    assert imu.age_ms <= 5
    ref = sagittal_pitch_deg(pitch, roll, yaw)
    err = (imu.pitch_mdeg / 1000.0 - ref + 180) % 360 - 180
    assert abs(err) < 0.02


@pytest.mark.skipif(sys.version_info >= (3, 12), reason="sum() of floats is compensated from 3.12")
def test_matmul_written_out_is_sums_arithmetic():
    """The written-out _matmul (issue 13, bench speed) gives sum()'s floats bit for bit: rotation
    matrices as the twin builds them (ints 0/1 and floats), signed zeros, random values."""
    rng = random.Random(13)
    mats = [TW._MOUNTS["aligned"], TW._MOUNTS["back_vertical"],
            ((-0.0, 0, 1), (0.0, -0.0, -1), (1, 0, -0.0))]
    for _ in range(300):
        mats.append(TW.euler_zyx_matrix(rng.uniform(-180, 180), rng.uniform(-180, 180),
                                       rng.uniform(-180, 180)))
        mats.append(tuple(tuple(rng.choice((0, 1, -1, 0.0, -0.0, rng.uniform(-1e3, 1e3),
                                            rng.uniform(-1, 1) * 1e-300)) for _ in range(3))
                          for _ in range(3)))
    for a in mats:
        for b in rng.sample(mats, 20):
            got, ref = TW._matmul(a, b), TW._matmul_sum(a, b)
            assert [[(type(x), struct.pack("<d", x)) for x in r] for r in got] == \
                   [[(type(x), struct.pack("<d", x)) for x in r] for r in ref]
