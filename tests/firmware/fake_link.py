# A parameter handler for link tests: the BleLink handler interface (docs/protocol.md
# "Handler") over a real ParamSet, with a fixed status (standing, left swing, 80 % battery).
from firmware import params
from firmware import protocol as P
from firmware.drivers.ble import merge_pairs


class Handler:
    def __init__(self):
        self.pset = params.ParamSet()
        self.calls = 0

    def on_get_params(self):
        return self.pset.generation, self.pset.values

    def on_set_params(self, pairs):
        self.calls += 1
        return self.pset.stage(merge_pairs(self.pset.values, pairs))

    def on_get_status(self):
        g = self.pset.generation
        return {"state": 5, "swing": 0, "knee_l": 2, "knee_r": 2, "faults": 0,
                "param_seq": g, "battery_pct": 80, "pilot_ok": 1, "held": 0,
                "pilot_age_ms": 120, "log_lost": 0, "log_flags": 0, "uptime_s": 3600,
                "param_saved_seq": g, "running_seq": g, "running_crc": 0,
                "commit_states": 0}


def replies(u):
    """Frames the device wrote to the fake UART `u`: [(type, seq, body)]; clears u.tx."""
    d = P.Deframer()
    out = []
    buf = bytes(u.tx)
    u.tx = bytearray()
    i = 0
    while i < len(buf):
        i = d.feed(buf, i, len(buf))
        if d.ready == P.READY_FRAME:
            f = d.frame
            out.append((f[1], f[2], bytes(f[4:4 + f[3]])))
    return out
