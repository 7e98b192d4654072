# The drivers stack (real drivers + firmware/hw.py DriverHw on the byte-level chip stubs,
# hil_bench/stand_ins/stub_hw.py) runs the default scripted session on every runtime.
# The expected values come from the fact sheets and the seed, not from a previous run:
#   - AS5048A: 16384 counts per turn (as5048a.md §1) -> one count = 21.97 mdeg
#   - MPU-9250 DMP packet: Q30 quaternion, the driver's pitch = the rotation put in (mpu9250_dmp.md §5, §8)
#   - TMC5130: position_reached after the move (tmc5130.md §3/§6); seed §2.4: clutch 100-200 ms
#   - BLE: every crutch frame deframes (CRC residue 0, ble_uart.md §6) to its type/seq/body
#   - session: all twelve states of seed Table 4.3 / Fig. 4.18, >= 10 continuous steps
from firmware import protocol as PR
from firmware.drivers import as5048a as ENC
from firmware.drivers import mpu9250 as IMU
from firmware.drivers import stepper as STP
from firmware.drivers import can_drive as CAN
from hil_bench.stand_ins import stub_hw as SH
from hil_bench.stand_ins.chips.fakebus import FakePin, FakeSPI


def test_encoder_counts_follow_the_joint_angle():
    spi = FakeSPI()
    cs = FakePin(1)
    stub = spi.attach(cs, SH.StubAS5048A())
    drv = ENC.AS5048A(spi, cs)
    drv.set_zero(SH.ENC_ZERO[0])
    assert drv.diagnose() >= 0
    for mdeg in (90000, -38000, 0, 1, 45000, 128000, -179000):
        stub.angle = SH.mdeg_to_count(mdeg, SH.ENC_ZERO[0])
        drv.read()
        drv.read()  # one-frame-late answers (FS §4)
        # nearest count: within half a count (10.99 mdeg) plus the driver's rounding
        assert abs(drv.angle_mdeg() - mdeg) <= 11, (mdeg, drv.angle_mdeg())


def test_imu_packet_gives_the_pitch_put_in():
    spi = FakeSPI()
    cs = FakePin(1)
    stub = spi.attach(cs, SH.StubMPU9250())
    drv = IMU.MPU9250(spi, cs, delay_ms=SH._no_delay)
    img = bytes(SH.IMAGE_SIZE)
    assert drv.init(img) == IMU.E_OK
    for pitch in (5000, -20000, 0, 60000):
        assert stub.push(SH.imu_packet(pitch), IMU.PACKET_LEN) == 1
        assert drv.poll() == 1
        assert abs(drv.pitch_mdeg - pitch) <= 10, (pitch, drv.pitch_mdeg)


def test_clutch_homes_into_the_stop_then_moves_in_about_150_ms():
    spi = FakeSPI()
    cs = FakePin(1)
    stub = spi.attach(cs, SH.ClutchTMC5130())
    drv = STP.TMC5130(spi, cs)
    assert drv.init()
    assert drv.lock_state == STP.UNLOCKING and not drv.homed
    n = 0
    while drv.lock_state != STP.UNLOCKED and n < 1000:
        drv.poll()
        n += 1
    assert drv.lock_state == STP.UNLOCKED and drv.homed and stub.homing_runs == 1
    drv.lock()
    n = 0
    while drv.lock_state == STP.LOCKING and n < 1000:
        drv.poll()
        n += 1
    assert drv.lock_state == STP.LOCKED
    assert 100 <= drv.last_move_ms <= 200, drv.last_move_ms  # seed §2.4: 100-200 ms


def test_crutch_frames_deframe_to_their_messages():
    uart = SH.FakeUART()
    crutch = SH.Crutch(uart)
    d = PR.Deframer()
    rx = bytearray(64)
    for seq in (0, 1, 36, 37, 125, 200, 255):
        for ev in (1, 2, 3, 4):
            crutch.seq = seq
            crutch.send_event(ev)
            n = uart.readinto(rx, len(rx))
            assert d.feed(rx, 0, n) == n and d.ready == PR.READY_FRAME
            f = d.frame
            assert f[1] == PR.T_BUTTON and f[2] == seq and f[3] == PR.BUTTON_LEN
            want_btn = PR.BTN_FORWARD if ev <= 2 else PR.BTN_BACKWARD
            want_act = PR.ACT_PRESS if ev in (1, 3) else PR.ACT_RELEASE
            assert f[4] == want_btn and f[5] == want_act
        crutch.seq = seq
        crutch.held = PR.HELD_FWD
        crutch.send_heartbeat()
        n = uart.readinto(rx, len(rx))
        assert d.feed(rx, 0, n) == n and d.ready == PR.READY_FRAME
        assert d.frame[1] == PR.T_HEARTBEAT and d.frame[2] == seq and d.frame[4] == PR.HELD_FWD


def test_full_session_on_the_drivers_stack():
    s = SH.StubSession()
    hw = s.hw
    assert s.problems == []
    assert hw.ready and 0 < s.boot_ticks < 1000, s.boot_ticks
    assert hw.drives.phase == CAN.PH_RUNNING
    n = s.run(120000, 20000)
    assert s.pilot.done, "script did not finish"
    assert s.all_states_visited(), hex(s.visited)
    assert s.loop.fsm.steps >= 11
    assert n >= 20000
    # nothing tripped, every sensor path healthy at the end
    assert s.loop.fault_bits == 0 and hw.sensor_flags == 0
    assert s.loop.fsm.state == 0  # seated again
    for e in hw.enc:
        assert e.parity_errors == 0 and e.flags & 0x130B == 0
    assert hw.imu.packets > n // 6 and abs(hw.imu.pitch_mdeg - SH.PITCH_MDEG) <= 10
    assert hw.drives.enabled and hw.drives.lost_tpdo[0] == 0 and hw.drives.lost_tpdo[1] == 0
    # every pilot frame reached the link's parser; every BUTTON got its ACK
    crutch = s.board.crutch
    assert hw.link.deframer.frames == crutch.sent
    assert hw.link.deframer.crc_errors == 0 and hw.link.pilot_dups == 0
    # the log kept up: one record per tick, nothing lost
    assert hw.sd.lost == 0 and hw.sd.blocks_written >= (n + s.boot_ticks) // 6 - 8
    # the measured hip is the plant's angle: within the count quantisation (21.97 mdeg, FS §1)
    # plus the one-count noise dither of the stub
    assert abs(s.loop.meas[0] - s.board.angle[0]) <= 45
    assert abs(s.board.angle[0] - s.loop.out[2]) <= 100   # seated: at the set point
