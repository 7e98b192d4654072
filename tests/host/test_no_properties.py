"""No @property in firmware/: on MicroPython one property on a class makes every store to an
instance attribute look the name up in the class first (py/objtype.c, "this makes all stores
slow"); measured on the emulated M4, ~700 instead of ~120 instructions per store, ~17 k per tick
in the CAN master alone (docs/performance.md 10.5).  The tick stores instance attributes of
nearly every firmware class, so the firmware uses methods or plain attributes instead."""
import pathlib

FIRMWARE = pathlib.Path(__file__).resolve().parents[2] / "firmware"


def test_no_property_in_firmware():
    found = [f"{p.relative_to(FIRMWARE.parent)}:{i}"
             for p in sorted(FIRMWARE.rglob("*.py"))
             for i, line in enumerate(p.read_text().splitlines(), 1)
             if line.strip().startswith("@property")]
    assert not found, "firmware classes must not use @property (see this test's docstring): " + \
        ", ".join(found)
