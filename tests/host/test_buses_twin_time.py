"""hil_bench/buses.py: the look-alikes' wiring (chip select, MISO pull-up, contention) and their
twin-time accounting, which the scheduler subtracts from the firmware's tick time
(hil_bench/scheduler.py).  The accounting is written out in the buses for speed (issue 7), so
these tests pin down what it must mean: time inside twins (transfers, chip-select edges, CAN
deliveries) is twin time, nested calls count once, and the firmware's own work still counts."""
import time

from hil_bench import buses
from hil_bench.can_network import CanNetwork
from hil_bench.scheduler import Scheduler, TwinClock


def busy_wall(s):
    end = time.perf_counter() + s
    while time.perf_counter() < end:
        pass


def busy_cpu(s):
    end = time.thread_time() + s
    while time.thread_time() < end:
        pass


class SlowChip:
    """An SPI twin that takes `s` seconds in each hook (spent by `burn`) and echoes MOSI
    inverted."""

    def __init__(self, s=0.0, burn=busy_wall):
        self.s = s
        self.burn = burn
        self.events = []

    def on_select(self):
        self.events.append("select")
        self.burn(self.s)

    def exchange(self, data):
        self.events.append(bytes(data))
        self.burn(self.s)
        return bytes(b ^ 0xFF for b in data)

    def on_deselect(self):
        self.events.append("deselect")
        self.burn(self.s)


def wired(s=0.0, clock=None, burn=busy_wall):
    clock = clock or TwinClock()
    spi = buses.SPI(1)
    spi.clock = clock
    chips = [SlowChip(s, burn), SlowChip(s, burn)]
    pins = [buses.Pin("cs_a"), buses.Pin("cs_b")]
    for cs, chip in zip(pins, chips):
        spi.attach(cs, chip)
    return clock, spi, pins, chips


def test_chip_select_routing_pull_up_and_contention():
    _, spi, (a, b), (ca, cb) = wired()
    rx = bytearray(2)
    spi.write_readinto(b"\x12\x34", rx)              # nobody selected: MISO pulled up
    assert rx == b"\xff\xff" and ca.events == cb.events == []
    a.value(0)
    spi.write_readinto(b"\x12\x34", rx)
    a.value(1)
    assert rx == b"\xed\xcb"
    assert ca.events == ["select", b"\x12\x34", "deselect"] and cb.events == []
    a.value(0)
    b.value(0)                                       # two chips selected: a wiring fault
    spi.write_readinto(b"\x00", bytearray(1))
    assert spi.contention == 1 and len(ca.events) == 4 and cb.events == ["select"]
    a.value(1)
    spi.write_readinto(b"\x55", rx)                 # only b left: b answers
    assert rx[0] == 0xAA and spi.transactions == 4
    a.value(1)                                       # no edge, no hook
    assert ca.events[-1] == "deselect" and len(ca.events) == 5


def test_pin_gets_the_bus_clock_and_an_unclocked_bus_times_nothing():
    clock, _, (a, _b), _ = wired()
    assert a.clock is clock
    spi = buses.SPI(2)                               # no clock: works, times nothing
    cs = buses.Pin("cs")
    spi.attach(cs, SlowChip())
    cs.value(0)
    spi.write_readinto(b"\x01", bytearray(1))
    cs.value(1)
    assert spi.transactions == 1


def test_transfers_and_edges_are_twin_time_counted_once():
    clock, spi, (a, _b), _ = wired(s=0.002)
    t0 = time.perf_counter_ns()
    a.value(0)
    spi.write_readinto(b"\x00\x00", bytearray(2))
    a.value(1)
    elapsed = time.perf_counter_ns() - t0
    assert clock.ns >= 6_000_000                     # 3 hooks x 2 ms
    assert clock.ns <= elapsed
    # the same frame inside an outer `with clock:` (e.g. world_step): counted once, by the outer
    before = clock.ns
    t0 = time.perf_counter_ns()
    with clock:
        a.value(0)
        spi.write_readinto(b"\x00\x00", bytearray(2))
        a.value(1)
    elapsed = time.perf_counter_ns() - t0
    assert 6_000_000 <= clock.ns - before <= elapsed
    assert clock.depth == 0


def test_twin_time_survives_an_exception_in_a_twin():
    clock, spi, (a, _b), (ca, _cb) = wired()

    def broken(data):
        raise RuntimeError("twin bug")
    ca.exchange = broken
    a.value(0)
    try:
        spi.write_readinto(b"\x00", bytearray(1))
    except RuntimeError:
        pass
    a.value(1)
    assert clock.depth == 0 and clock.ns > 0


def test_can_send_is_twin_time_including_the_deliveries():
    clock = TwinClock()
    net = CanNetwork()
    ad = net.adapter()
    ad.clock = clock

    class SlowNode:
        bus_off = False
        got = []

        def deliver(self, can_id, data):
            busy_wall(0.003)
            self.got.append((can_id, data))

    node = net.attach(SlowNode())
    ad.send(b"\x01\x02", 0x201)
    assert node.got == [(0x201, b"\x01\x02")]
    assert clock.ns >= 3_000_000


def test_scheduler_firmware_time_excludes_twin_time_but_keeps_its_own():
    """A tick of 0.3 ms firmware CPU work plus 3 x 1.5 ms inside a twin: the scheduler's firmware
    time is the 0.3 ms (within the 1 ms budget), the twins' share is the rest."""
    clock, spi, (a, _b), _ = wired(s=0.0015, burn=busy_cpu)   # twins burn CPU time
    rx = bytearray(2)

    def firmware_tick():
        busy_cpu(0.0003)
        a.value(0)
        spi.write_readinto(b"\x00\x00", rx)
        a.value(1)

    sched = Scheduler(firmware_tick, lambda dt: None, twin_clock=clock, capacity=16)
    sched.run(5)
    fw = sched.stats.fw_us[:5]
    assert sched.stats.overruns == 0, fw
    assert (fw >= 250).all(), fw                     # the firmware's own work still counts
    assert sched.split_ns["twins"] >= 5 * 4_500_000


def test_firmware_time_does_not_depend_on_how_long_the_host_keeps_twins_waiting():
    """Issue 12: twin time used to be wall time subtracted from the firmware's CPU time, so a
    loaded host (a twin preempted, here: sleeping 3 x 2 ms of wall time without CPU) drove the
    firmware share towards 0.  Both are CPU time of the bench thread now: the firmware's own
    0.3 ms stays 0.3 ms however long the twins wait."""
    clock, spi, (a, _b), _ = wired(s=0.002, burn=time.sleep)
    rx = bytearray(2)

    def firmware_tick():
        busy_cpu(0.0003)
        a.value(0)
        spi.write_readinto(b"\x00\x00", rx)
        a.value(1)

    sched = Scheduler(firmware_tick, lambda dt: None, twin_clock=clock, capacity=16)
    sched.run(5)
    fw = sched.stats.fw_us[:5]
    assert (fw >= 280).all(), fw                     # was ~0 with wall-clock twin time
    assert (fw < 1000).all(), fw                     # the 6 ms of waiting is nobody's CPU time
    assert sched.summary()["deadline"]["clock"] == "thread_cpu"
