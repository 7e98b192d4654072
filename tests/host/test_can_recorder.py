"""hil_bench/can_network.py CanRecorder: its written-out .asc line (issue 13, the bench's speed)
must give the file python-can's ASCWriter writes frame by frame."""
import random

import can
import pytest

from hil_bench.can_network import CanNetwork


def _frames(seed, n=3000):
    rng = random.Random(seed)
    t = rng.choice((0.0, 0.5, 12.25))
    out = []
    for _ in range(n):
        t += rng.choice((0.0, 0.0, 0.001, 0.0005, 0.123456789))
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        out.append((t, rng.choice((0, 0x80, 0x181, 0x7FF, rng.randrange(0x800))), data))
    return out


def _reference(path, frames, name):
    w = can.Logger(str(path))
    for t, cid, data in frames:
        w.on_message_received(can.Message(timestamp=t, arbitration_id=cid, is_extended_id=False,
                                          data=data, dlc=len(data), channel=name))
    w.stop()
    return path.read_text().splitlines()[1:]     # line 1: the wall-clock date of the writer


@pytest.mark.parametrize("seed,name", [(1, "hip_can"), (2, "can0"), (3, "phoenix7")])
def test_recorder_file_is_python_cans(tmp_path, seed, name):
    frames = _frames(seed)
    net = CanNetwork(name)
    rec = net.record(tmp_path / "fast.asc")
    rng = random.Random(seed)
    for t, cid, data in frames:
        net.time_s = t
        net.transmit(cid, data)
        if rng.random() < 0.2:
            rec.drain(rng.randrange(1, 40))       # the bench drains a few per tick
    rec.close()
    got = (tmp_path / "fast.asc").read_text().splitlines()[1:]
    assert got == _reference(tmp_path / "ref.asc", frames, name)
    assert rec.count == len(frames)
    assert rec._asc_line is not None              # the written-out path did run
