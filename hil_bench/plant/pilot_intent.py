"""The pilot's intent: what the simulated pilot has decided, from the buttons he or she pressed.

The dynamic plant's `PilotModel` (hil_bench/plant/dynamic.py) reads `intent` to tell a stand-up
from an abort and to lean into walking; a real pilot knows it because he or she pressed the
button.  `PilotBehaviour` follows a scenario runner's log and sets it, and plays the therapist
who brings the wheelchair before the pilot sits down after a walk.
"""


def pilot_intent(fired, intent):
    """The pilot model's intent after the scenario's pilot did `fired` = (t, state, what):
    a pilot who presses forward while bent forward has decided to stand up (seed Sec. 4.4:
    bent forward "switches into the standing up state with a forward command") and pushes on
    the crutches when the hips start to extend; any backward press means staying seated.
    Releases, parameter pushes and fault injections leave the intent as it was."""
    _t, state, what = fired
    if what in ("click forward", "press forward"):
        if state == "bent_forward":
            return "stand_up"
        if state in ("static_split_stance", "standing"):
            # first step or walking on: the pilot leans into the progression and stays leaning
            # in the split stance that follows, preparing the next step (seed Sec. 6.2: the
            # pilot "is able to manipulate his or her body in the suit in order to prepare for
            # the next step")
            return "walk"
        return "stay"
    if what in ("click backward", "press backward"):
        # backward from split stance = feet together: weight onto the back foot (Sec. 4.5)
        return "feet_together" if state == "static_split_stance" else "stay"
    if what == "release forward":
        return "stay"
    return intent


class PilotBehaviour:
    """Call `after_tick()` after the scenario runner's: updates the plant's pilot intent from
    each newly fired scenario step, and places the chair behind the pilot when he or she
    presses backward in standing (the therapist brings the wheelchair)."""

    def __init__(self, plant, runner):
        self.plant = plant
        self.runner = runner
        self.pilot = getattr(plant, "pilot", None)
        if self.pilot is not None:
            self.pilot.intent = "stay"
        self._n_fired = 0

    def after_tick(self):
        log = self.runner.log
        if self.pilot is None or len(log) == self._n_fired:
            return
        self._n_fired = len(log)
        self.pilot.intent = pilot_intent(log[-1], self.pilot.intent)
        if log[-1][1:] == ("standing", "click backward") and \
                hasattr(self.plant, "place_chair_behind"):
            self.plant.place_chair_behind()
