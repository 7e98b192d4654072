# A scripted pilot: presses the crutch buttons in reaction to the FSM, like a person would.
#
# The script is a list of steps (wait_state, dwell_ms, event, min_steps).  A step fires when the
# FSM has been in `wait_state` for at least `dwell_ms` (wait_state -1 = any state) and has
# counted at least `min_steps` steps; it then queues `event`.  Allocation-free per tick: the
# script is flattened into an array at construction.
from array import array

from firmware.control import fsm as F
from firmware.control.loop import EV_FWD_PRESS, EV_FWD_RELEASE, EV_BACK_PRESS, EV_BACK_RELEASE

ANY = -1

# The default session (issue 2 / bench default scenario): seated, forward (bent forward),
# backward (back to seated), forward, forward (stand up), forward (first step), hold forward for
# at least 10 continuous steps, backward (feet together), backward (sit down).
DEFAULT_SESSION = (
    (F.SEATED, 500, EV_FWD_PRESS, 0),
    (ANY, 100, EV_FWD_RELEASE, 0),
    (F.BENT_FORWARD, 700, EV_BACK_PRESS, 0),
    (ANY, 100, EV_BACK_RELEASE, 0),
    (F.SEATED, 700, EV_FWD_PRESS, 0),
    (ANY, 100, EV_FWD_RELEASE, 0),
    (F.BENT_FORWARD, 700, EV_FWD_PRESS, 0),
    (ANY, 100, EV_FWD_RELEASE, 0),
    (F.STANDING, 1000, EV_FWD_PRESS, 0),
    (ANY, 100, EV_FWD_RELEASE, 0),
    (F.STATIC_SPLIT_STANCE, 800, EV_FWD_PRESS, 0),
    # hold forward: continuous walking; released during the 11th single stance, so the first
    # step is followed by 11 continuous steps
    (F.SINGLE_STANCE, 0, EV_FWD_RELEASE, 12),
    (F.STATIC_SPLIT_STANCE, 800, EV_BACK_PRESS, 0),
    (ANY, 100, EV_BACK_RELEASE, 0),
    (F.STANDING, 1000, EV_BACK_PRESS, 0),
    (ANY, 100, EV_BACK_RELEASE, 0),
    (F.SEATED, 1000, 0, 0),  # end marker: session complete after 1 s seated
)


class ScriptedPilot:
    def __init__(self, session=DEFAULT_SESSION):
        flat = []
        for st, dwell, ev, steps in session:
            flat.extend((st, dwell, ev, steps))
        self.script = array("i", flat)
        self.n = len(session)
        self.i = 0
        self.done = 0
        self._state = -2
        self._since = 0

    def poll(self, fsm):
        """Call once per tick before the firmware tick; returns an event code or 0."""
        s = self.script
        if fsm.state != self._state:
            self._state = fsm.state
            self._since = 0
        else:
            self._since += 1
        if self.i >= self.n:
            return 0
        k = self.i * 4
        want = s[k]
        if (want == ANY or want == fsm.state) and self._since >= s[k + 1] and fsm.steps >= s[k + 3]:
            ev = s[k + 2]
            self.i += 1
            self._since = 0
            if self.i >= self.n:
                self.done = 1
            return ev
        return 0


class ScriptedRun:
    """What both scripted sessions (session.Session on the loopback hardware, stub_hw.StubSession
    on the drivers) share: run the script to its end.  Subclasses have .pilot, .visited and
    step()."""

    def run(self, max_ticks, min_ticks=0):
        """Run until the script is done (and at least min_ticks) or max_ticks; returns ticks."""
        # No bound method is kept in a local: creating one allocates on MicroPython.
        pilot = self.pilot
        n = 0
        while n < max_ticks:
            self.step()
            n += 1
            if pilot.done and n >= min_ticks:
                break
        return n

    def all_states_visited(self):
        return self.visited & 0xFFF == 0xFFF
