"""The bench: the unchanged firmware against wire-level twins and a simulated pilot + Phoenix.

Wiring (one object graph, built by `Bench`):

    plant (dynamic MuJoCo biped or ideal lag plant)
      ^ hip torque            | joint angles, torso pitch
      |                       v
    2 x Cia402Drive  <-CAN->  CanMaster  \\
    2 x TMC5130Twin  <-SPI->  TMC5130     |
    4 x AS5048ATwin  <-SPI->  AS5048A     |-- firmware.hw.DriverHw -- firmware Loop (tick/background)
    MPU9250Twin      <-SPI->  MPU9250     |
    SdCardTwin       (block device) SdLog |
    BleModuleTwin    <-UART-> BleLink    /
    Led/BuzzerTwin   (Pin/PWM)  Feedback

Time: the scheduler advances the plant and every twin by 1 ms, then runs one firmware tick and
one background pass.  The pilot presses crutch buttons through the BLE twin's pilot side, a
host tool reaches the app side through a pty or TCP port (`links.py`).
"""

import os

from firmware import card as CARD
from firmware import params as P
from firmware import protocol as PR
from firmware.control import fsm as F
from firmware.control.loop import Loop
from firmware.drivers import as5048a, mpu9250, stepper, can_drive, sdlog, ble, feedback, battery
from firmware.compat import ticks_us
from firmware.hw import DriverHw
from hil_bench import buses
from hil_bench.can_network import CanNetwork
from hil_bench.devices.as5048a import AS5048ATwin
from hil_bench.devices.battery import SmartBatteryTwin, SBS_ADDR
from hil_bench.devices.ble_module import BleModuleTwin
from hil_bench.devices.cia402_drive import Cia402Drive
from hil_bench.devices.feedback import BuzzerTwin, LedTwin
from hil_bench.devices.mpu9250 import MPU9250Twin
from hil_bench.devices.sdcard import SdCardTwin
from hil_bench.devices.tmc5130 import TMC5130Twin
from hil_bench.plant import make_plant, from_height_mass
from hil_bench.scheduler import Scheduler, TwinClock

SD_BLOCKS = 1 << 17          # 64 MiB card image (sparse in the twin)
PARAM_FIRST_BLOCK = CARD.PARAM_FIRST_BLOCK   # the card layout: firmware/card.py,
LOG_FIRST_BLOCK = CARD.LOG_FIRST_BLOCK       # docs/card-layout.md
DRIVE_NODES = (1, 2)
# 96 ring blocks = 576 records = 576 ms of log buffered in RAM (48 KiB): rides out two card
# stalls of up to 250 ms back to back (docs/drivers/sdlog.md "Sizing the ring"); the same
# constant as firmware/board.py uses on the pyboard (192 KiB RAM).
SD_RING_BLOCKS = CARD.LOG_RING_BLOCKS
SD_STALL_PROB = 0.002        # per block write
CAN_LOG_DRAIN_PER_TICK = 32  # CAN recorder: frames written per tick (~7 arrive per tick)


class FirmwareClock:
    """The firmware's ticks_us() on the bench (DriverHw measures its own tick with it and the
    supervisor checks the deadline, docs/safety.md "Tick overrun").

    Virtual: simulated time in us, which does not advance inside a tick, so the firmware measures
    0 us per tick: host noise (GC pauses, a shared CPU) never trips the firmware's own overrun
    check; the scheduler measures real CPU time separately.  Fault knob: ``slow_ticks`` ticks from
    now each appear to last ``slow_us`` (the second and later reads inside a tick are late by
    that much), the one way to make "one tick slow" without slowing the host."""

    def __init__(self, now_us):
        self._now_us = now_us
        self.slow_us = 1500
        self.slow_ticks = 0
        self._first = True
        self._extra = 0
        self.inflated = 0

    def new_tick(self):
        self._first = True

    def ticks_us(self):
        t = self._now_us() + self._extra
        if self._first:
            self._first = False
            if self.slow_ticks > 0:
                self.slow_ticks -= 1
                self.inflated += 1
                self._extra += self.slow_us      # later reads in this tick come slow_us late
        return t & 0x3FFFFFFF


def stand_in_dmp_image(n=mpu9250.DMP_IMAGE_SIZE):
    """A deterministic stand-in for the InvenSense DMP image (not redistributable, never
    committed): the twin checks the upload protocol, not the content."""
    out = bytearray(n)
    x = 0x12345678
    for i in range(n):
        x = (1103515245 * x + 12345) & 0x7FFFFFFF
        out[i] = (x >> 16) & 0xFF
    return bytes(out)


class Bench:
    def __init__(self, plant="dynamic", seed=0, values=None, realtime=False, can_log=None,
                 can_interface=None, can_channel="phoenix", posture="seated",
                 boot_from_store=False, before_boot=None, battery_soc=0.9, ble_modules=2):
        self.seed = seed
        self.t = 0.0                        # simulated seconds
        self.clock = TwinClock()
        self.values = values if values is not None else P.defaults()
        height = P.to_value(P.P_PILOT_HEIGHT_M, self.values[P.P_PILOT_HEIGHT_M])
        mass = P.to_value(P.P_PILOT_MASS_KG, self.values[P.P_PILOT_MASS_KG])
        self.anthro = from_height_mass(height, mass)
        self.plant = make_plant(plant, self.anthro, seed=seed, posture=posture)
        self.plant_kind = plant
        now_s = lambda: self.t
        now_us = lambda: int(round(self.t * 1e6))
        now_ms = lambda: int(round(self.t * 1e3))

        # --- SPI bus 1: encoders + IMU; SPI bus 2: knee steppers
        self.spi1 = buses.SPI(1)
        self.spi2 = buses.SPI(2)
        for bus in (self.spi1, self.spi2):
            bus.clock = self.clock
        angle_fns = (lambda: self.plant.hip_angle_deg(0), lambda: self.plant.hip_angle_deg(1),
                     lambda: self.plant.knee_angle_deg(0), lambda: self.plant.knee_angle_deg(1))
        names = ("hip_l", "hip_r", "knee_l", "knee_r")
        self.enc_twins = []
        self.enc_cs = []
        for i in range(4):
            tw = AS5048ATwin(angle=angle_fns[i], clock=now_s, seed=seed * 16 + i)
            cs = buses.Pin("cs_enc_" + names[i])
            cs.clock = self.clock
            self.spi1.attach(cs, tw)
            self.enc_twins.append(tw)
            self.enc_cs.append(cs)
        self.imu_twin = MPU9250Twin(torso=lambda: self.plant.torso_pitch_deg(), clock=now_s,
                                    seed=seed * 16 + 5)
        self.imu_cs = buses.Pin("cs_imu")
        self.imu_cs.clock = self.clock
        self.spi1.attach(self.imu_cs, self.imu_twin)
        self.knee_twins = []
        self.knee_cs = []
        for leg in range(2):
            tw = TMC5130Twin(name="knee_stepper_" + "lr"[leg])
            cs = buses.Pin("cs_knee_" + "lr"[leg])
            cs.clock = self.clock
            self.spi2.attach(cs, tw)
            self.knee_twins.append(tw)
            self.knee_cs.append(cs)

        # --- CAN: the two hip drives
        self.can = CanNetwork()
        self.can_adapter = self.can.adapter()
        self.can_adapter.clock = self.clock
        self.drive_twins = [Cia402Drive(self.can, n, seed=seed * 16 + 8 + n) for n in DRIVE_NODES]
        self.can_recorder = self.can.record(can_log) if can_log else None
        self.can_bridge = self.can.bridge(can_interface, channel=can_channel) if can_interface else None

        # --- SD card, BLE module, feedback
        # realistic card: ~0.5 ms per write plus an occasional stall of 20..250 ms
        self.sd_twin = SdCardTwin(capacity=SD_BLOCKS, clock=now_us, seed=seed * 16 + 11,
                                  stall_prob=SD_STALL_PROB, stall_ms=(20, 250))
        # ble_modules=2 (default): the crutch bonded to its own module on a second UART, the
        # board option of docs/protocol.md s.1 - the tablet never receives the crutch's
        # PILOT_ACKs nor can it inject a pilot frame.  ble_modules=1: the seed's one shared
        # module (docs/security.md R5: every peer receives everything the firmware sends).
        if ble_modules not in (1, 2):
            raise ValueError("ble_modules must be 1 or 2")
        self.uart_mcu, self.uart_module = buses.UARTPair("mcu", "ble_module")
        self.uart_mcu.clock = self.clock
        self.uart_pilot_mcu = self.uart_pilot_module = None
        if ble_modules == 2:
            self.uart_pilot_mcu, self.uart_pilot_module = buses.UARTPair("mcu_crutch",
                                                                         "ble_crutch_module")
            self.uart_pilot_mcu.clock = self.clock
        self.ble_twin = BleModuleTwin(self.uart_module, seed=seed * 16 + 12,
                                      pilot_uart=self.uart_pilot_module)
        self.led = LedTwin(clock=now_ms)
        self.buzzer = BuzzerTwin(clock=now_ms)

        # --- I2C / SMBus: the smart battery (seed Section 2.5, docs/safety.md "Smart battery")
        self.i2c = buses.I2C(1)
        self.i2c.clock = self.clock
        self.battery_twin = self.i2c.attach(SBS_ADDR, SmartBatteryTwin(soc=battery_soc,
                                                                        seed=seed * 16 + 13))
        self.fw_clock = FirmwareClock(now_us)

        # --- the firmware, built exactly as firmware/board.py builds it on a board
        encs = [as5048a.AS5048A(self.spi1, cs) for cs in self.enc_cs]
        imu = mpu9250.MPU9250(self.spi1, self.imu_cs,
                              delay_ms=lambda ms: self._advance_imu(ms))
        knees = [stepper.TMC5130(self.spi2, cs) for cs in self.knee_cs]
        drives = can_drive.CanMaster(self.can_adapter, DRIVE_NODES)
        sd = sdlog.SdLog(self.sd_twin, first_block=LOG_FIRST_BLOCK,
                         n_blocks=SD_BLOCKS - LOG_FIRST_BLOCK, ring_blocks=SD_RING_BLOCKS)
        store = P.ParamStore(self.sd_twin, PARAM_FIRST_BLOCK)
        bat = battery.SmartBattery(self.i2c)
        self.hw = DriverHw(encs, imu, knees, drives, sd, link=None,
                           cue=feedback.Feedback(self.led, self.buzzer), store=store,
                           ticks_us=ticks_us, battery=bat,
                           deadline_ticks_us=self.fw_clock.ticks_us)
        link = ble.BleLink(self.uart_mcu, self.hw, pilot_uart=self.uart_pilot_mcu)
        self.hw.link = link
        self.hw._pop = link.pop_event
        self.hw._link_tick = link.tick
        self.problems = self.hw.start(dmp_image=stand_in_dmp_image())
        for leg in range(2):
            knees[leg].set_timeout(max(knees[leg].timeout_ms,
                                       self.values[P.P_KNEE_LOCK_TIMEOUT_MS]))
        store.save(self.values)
        # Boot from the card, as firmware/main.py does on a board: before_boot(bench, store) may
        # write or damage the parameter slots first (fault campaigns); the loop then runs on
        # whatever ParamStore.load() accepted, and the supervisor reports a damaged slot.
        self.param_source = "given"
        self.param_slot_reasons = None
        if before_boot is not None:
            before_boot(self, store)
        boot_values = self.values
        if boot_from_store:
            boot_values, self.param_source = store.load()
            self.param_slot_reasons = list(store.slot_reasons)
        self.boot_values = boot_values
        self.loop = Loop(self.hw, boot_values)
        self.hw.attach(self.loop)
        if boot_from_store:
            self.loop.sup.note_params(self.param_source, self.param_slot_reasons)
        self.scheduler = Scheduler(self.loop.tick, self.world_step, background=self.loop.background,
                                   twin_clock=self.clock, realtime=realtime)
        self.tick_listeners = []
        self.app_client = None       # the bench's tablet (app_push), made on the first push
        self._setup_auth()           # issue 6 block below: key record, authenticator, wired link

    # ------------------------------------------------------------------ time
    def _advance_imu(self, ms):
        # the IMU driver's blocking delays during init() (reset, DMP load) pass twin time only
        self.imu_twin.advance(ms / 1000.0)

    def world_step(self, dt):
        """Advance the plant and every twin by dt (1 ms): actuators in, sensors out."""
        plant = self.plant
        with self.clock:
            for leg in range(2):
                plant.set_hip_torque(leg, self.drive_twins[leg].applied_torque_nm)
                plant.set_knee_clutch(leg, self.knee_twins[leg].clutch_engaged)
            plant.step(dt)
            self.t += dt
            for leg in range(2):
                self.drive_twins[leg].set_feedback(plant.hip_angle_deg(leg), plant.hip_vel_deg_s(leg))
                self.drive_twins[leg].advance(dt)
                self.knee_twins[leg].advance(dt)
            self.can.advance(dt)
            self.ble_twin.advance(1)
            self.battery_twin.advance(dt)
            self.fw_clock.new_tick()
            if self.can_bridge is not None:
                self.can_bridge.pump()
            if self.can_recorder is not None:
                self.can_recorder.drain(CAN_LOG_DRAIN_PER_TICK)
            for fn in self.tick_listeners:
                fn(self)

    def run(self, n_ticks, stop=None, progress=None):
        return self.scheduler.run(n_ticks, stop=stop, progress=progress)

    # ------------------------------------------------------------------ pilot and app
    def press(self, button):
        self.ble_twin.press(button)

    def release(self, button):
        self.ble_twin.release(button)

    @property
    def state(self):
        return self.loop.fsm.state

    @property
    def state_name(self):
        return F.STATE_NAMES[self.loop.fsm.state]

    def app_push(self, settings, sign=True):
        """Change parameters over the app channel the way a user does: host_tools' Link in the
        bench's tablet (hil_bench/app_client.py) reads the device's set, merges `settings`
        (names and units of the parameter table) and sends it as one atomic SET_PARAMS transfer,
        signed with the bench key (sign=False: unsigned, the device refuses it).  Returns the
        push's record at once; the bench fills it in as the client sees the device's answers
        ("answer": queued / sending / ACK / NAK / timeout / error / unfinished, param_seq,
        table_crc, errors, and every request's seq and reply seq in "exchanges").  Pushes queue
        up and run one after the other; each takes about six request/reply round trips of the
        BLE twin (~0.1-0.2 s of bench time)."""
        if self.app_client is None:
            from hil_bench.app_client import AppClient
            self.app_client = AppClient(self, self.app_key, self.seed * 16 + 14)
            self.tick_listeners.append(self.app_client.pump)
        return self.app_client.push(settings, sign)

    def app_replies(self):
        """Decoded app-channel frames that reached the app side since the last call (whoever
        sent the request: the bench's client or raw twin writes): [(type_name, body)]."""
        return [(PR.TYPE_NAMES.get(t, hex(t)) if hasattr(PR, "TYPE_NAMES") else t, body)
                for t, _seq, body in self.ble_twin.app_frames()]

    def targets(self):
        """Fault-injection targets by name (scenario `fault = "..."`)."""
        t = {"enc.hip_l": self.enc_twins[0], "enc.hip_r": self.enc_twins[1],
             "enc.knee_l": self.enc_twins[2], "enc.knee_r": self.enc_twins[3],
             "imu": self.imu_twin, "knee.l": self.knee_twins[0], "knee.r": self.knee_twins[1],
             "drive.l": self.drive_twins[0], "drive.r": self.drive_twins[1],
             "can": self.can, "can.master": self.can_adapter, "sd": self.sd_twin,
             "ble": self.ble_twin, "plant": self.plant, "battery": self.battery_twin,
             "i2c": self.i2c, "clock": self.fw_clock, "crutch": self.ble_twin.crutch}
        return t

    def inject(self, target, settings=None, call=None, args=()):
        t = self.targets()
        if target not in t:
            raise ValueError("unknown fault target %r (one of %s)" % (target, ", ".join(sorted(t))))
        obj = t[target]
        for k, v in (settings or {}).items():
            if not hasattr(obj, k):
                raise ValueError("%s has no knob %r" % (target, k))
            setattr(obj, k, v)
        if call:
            getattr(obj, call)(*args)

    def sd_image(self):
        return self.sd_twin.image()

    def drain_log(self, max_tries=200):
        """After a run: seal the partial log block and let the card take everything.  The card
        twin runs on the bench's clock, so each try lets 10 ms of card time pass.  Returns True
        when nothing is left in RAM."""
        for _ in range(max_tries):
            if self.hw.sd.close() == 0:
                return True
            self.t += 0.01
        return False

    def close(self):
        if self.app_client is not None:
            self.app_client.close()
        if self.can_recorder is not None:
            self.can_recorder.close()
        if self.can_bridge is not None:
            self.can_bridge.close()

    # ================================================================== issue 6: authentication
    # Secured app channel (docs/security.md; owner of this block: the security work).  The key
    # record lives on the SD twin at firmware.auth.KEY_FIRST_BLOCK (blocks 8-9), apart from the
    # parameter slots (0-3) and the log (64-): on a board it is internal flash.  The bench's
    # device comes out of "commissioning" holding the documented test key BENCH_KEY
    # (docs/protocol.md s.9.4), so scenario pushes (app_push: host_tools' Link and Signer with
    # that key in a key file) are signed like a provisioned tablet's.  The
    # wired provisioning link (the board's USB/REPL UART) is a second UART pair: its device end
    # is a BleLink(wired=True) sharing the authenticator, its host end `wired_uart_host`;
    # `expose_wired("pty" | "tcp:PORT")` makes it reachable for `host_tools key provision`.
    BENCH_KEY = bytes(range(0x40, 0x60))

    def _setup_auth(self):
        from firmware import auth

        self.key_store = auth.KeyStore(self.sd_twin, auth.KEY_FIRST_BLOCK)
        self.auth = auth.Authenticator(self.key_store)
        if not self.auth.has_key():
            self.auth.provision(self.BENCH_KEY)
        self.hw.link.auth = self.auth
        self.app_key = self.BENCH_KEY
        self.uart_wired_mcu, self.wired_uart_host = buses.UARTPair("mcu_usb", "usb_host")
        self.wired_link = ble.BleLink(self.uart_wired_mcu, self.hw, PR.CH_MASK_APP, 512,
                                      self.auth, True)
        self.tick_listeners.append(self._wired_step)

    def _wired_step(self, _bench=None):
        # the wired UART is polled once per ms on the link clock of the BLE link, so the
        # authenticator's lockout sees one clock
        self.wired_link.now_ms = self.hw.link.now_ms
        self.wired_link.poll()

    def expose_wired(self, spec):
        """Expose the wired provisioning UART as a pty or TCP port; returns its description."""
        from hil_bench import links

        port = links.open_port(spec)
        self._wired_port = port

        def pump(_bench=None):
            data = port.read()
            if data:
                self.wired_uart_host.write(data)
            out = self.wired_uart_host.read()
            if out:
                port.write(out)
        self.tick_listeners.append(pump)
        return port.describe()
