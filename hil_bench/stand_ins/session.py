# The scripted session on the loopback hardware: seated -> ... -> sit down, all twelve states.
# Shared by `make alloc-check`, the three-runtime equality test and `host_tools preview`.
from firmware import params as P
from firmware.control import fsm as F
from firmware.control.loop import Loop
from hil_bench.stand_ins.loopback_hw import LoopbackHw
from hil_bench.stand_ins.scripted_pilot import ScriptedPilot, ScriptedRun, DEFAULT_SESSION


class Session(ScriptedRun):
    def __init__(self, values=None, session=DEFAULT_SESSION):
        values = values if values is not None else P.defaults()
        seated = values[P.P_SEATED_ANGLE_DEG] * 1000 // P.TABLE[P.P_SEATED_ANGLE_DEG][3]
        self.pilot = ScriptedPilot(session)
        self.hw = LoopbackHw(self.pilot, start_angle_mdeg=seated)
        self.loop = Loop(self.hw, values)
        self.hw.attach(self.loop)
        self.visited = 0
        self.ticks = 0

    def step(self):
        """One tick of the pilot, the firmware and the loopback plant.  Allocation-free."""
        self.hw.pre_tick()
        self.loop.tick()
        self.visited |= 1 << self.loop.fsm.state
        self.ticks += 1
