# Boot on a board: build the drivers (board.py), load the parameters (A/B store), bring the
# hardware up, start the 1 kHz hard timer running Loop.tick(), then run Loop.background()
# forever.  docs/deploy.md explains copying this package to a board.
import gc
import machine
import micropython

from firmware import board
from firmware.control.loop import Loop
from firmware.drivers.mpu9250 import DMP_IMAGE_PATH

micropython.alloc_emergency_exception_buf(200)


# Where the provisioned image may be (docs/deploy.md §3-§4): the board's ROMFS partition, read
# in place from flash (the only place on a build without /flash), then the /flash filesystem.
ROM_DMP_IMAGE_PATH = "/rom/mpu9250_dmp.bin"


def load_dmp_image(paths=(ROM_DMP_IMAGE_PATH, DMP_IMAGE_PATH)):
    """The InvenSense DMP image is not redistributable: the user provisions it as a file
    (docs/deploy.md §4).  The first of `paths` that opens is read; None if there is none."""
    for path in paths:
        try:
            with open(path, "rb") as f:
                return f.read()
        except OSError:
            pass
    return None


def main():
    hw, store, wired = board.build()
    values, source = store.load()
    print("phoenix: parameters from %s" % source)
    problems = hw.start(dmp_image=load_dmp_image())
    for dev, what in problems:
        print("phoenix: %s: %s" % (dev, what))
    loop = Loop(hw, values)
    hw.attach(loop)
    gc.collect()
    tick = loop.tick
    # The tick runs in hard interrupt context, which is why it must never allocate.
    try:
        import pyb

        timer = pyb.Timer(4, freq=1000)              # STM32 hardware timer: hard IRQ callback
        timer.callback(lambda t: tick())
    except ImportError:
        timer = machine.Timer(0)                     # other ports: a hard machine.Timer
        timer.init(freq=1000, mode=machine.Timer.PERIODIC, callback=lambda t: tick(), hard=True)
    try:
        while True:
            loop.background()
            wired.now_ms = hw.link.now_ms   # one clock for the authenticator's lockouts
            wired.poll()                    # the wired provisioning link (docs/security.md)
    finally:
        timer.deinit()


main()
