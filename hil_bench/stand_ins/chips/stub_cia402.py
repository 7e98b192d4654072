# A tiny pyb.CAN fake and a CiA 402 drive stub for the firmware tests (CPython and MicroPython;
# the send/recv path allocates nothing, so CanMaster.tick() can run under heap_lock).
#
# FakeCAN: pyb.CAN-style send(data, id), recv(fifo, list), any(fifo), state().  recv fills the
# caller's [id, rtr, fmi, memoryview] list and, like pyb.CAN, hands back a memoryview of the
# frame's length over the caller's buffer (precomputed views: no allocation after the first).
# Frames sent by the master go to the attached stubs; frames from the stubs queue in a
# preallocated RX ring.
#
# StubDrive: the CiA 402 behaviour the master relies on, straight from
# shared/reference/cia402_canopen.md (FS §2 NMT, §3 boot-up/heartbeat, §4 expedited SDO,
# §6 power state machine and statusword words, §9 EMCY, §11 frame layouts).  Deliberately
# small; the full twin with cantools is hil_bench/devices/cia402_drive.py.
from array import array
import binascii

ERROR_ACTIVE = 1
BUS_OFF = 4

# power states (FS §6) and the statusword the stub reports for each (FS §6 example words)
SOD, RTSO, SO, OE, QSA, FAULT = 1, 2, 3, 4, 5, 7
_SW = {SOD: 0x0250, RTSO: 0x0231, SO: 0x0233, OE: 0x1237, QSA: 0x0217, FAULT: 0x0218}


def unhex(s):
    return binascii.unhexlify(s.replace(" ", ""))


class FakeCAN:
    BUS_OFF = BUS_OFF
    ERROR_ACTIVE = ERROR_ACTIVE

    def __init__(self, depth=32):
        self.depth = depth
        self.ids = array("i", [0] * depth)
        self.lens = bytearray(depth)
        self.buf = bytearray(8 * depth)
        self.head = 0
        self.count = 0
        self.nodes = []
        self.bus_off = False
        self.fail_send = False
        self.record = False
        self.log = []                 # (id, bytes) of sent frames when record is True
        self.sent = 0
        self.overruns = 0
        self._base = None
        self._views = None

    # -- pyb.CAN API ----------------------------------------------------------------------------
    def send(self, data, id, timeout=0, rtr=False):
        if self.bus_off or self.fail_send:
            raise OSError(5)
        self.sent += 1
        n = len(data)
        if self.record:
            self.log.append((id, bytes(data)))
        nodes = self.nodes
        i = 0
        while i < len(nodes):
            nodes[i].on_frame(id, data, n)
            i += 1

    def any(self, fifo=0):
        return self.count

    def recv(self, fifo, lst, timeout=0):
        if self.count == 0:
            raise OSError(110)
        slot = self.head
        n = self.lens[slot]
        mv = lst[3]
        if mv is not self._base:
            self._make_views(mv)
        base = slot * 8
        j = 0
        while j < n:
            mv[j] = self.buf[base + j]
            j += 1
        lst[0] = self.ids[slot]
        lst[1] = False
        lst[2] = 0
        lst[3] = self._views[n]
        self.head = (slot + 1) % self.depth
        self.count -= 1
        return lst

    def state(self):
        return BUS_OFF if self.bus_off else ERROR_ACTIVE

    def _make_views(self, mv):
        # kept out of recv(): a comprehension there would make `mv` a heap-allocated cell
        self._base = mv
        self._views = [mv[:k] for k in range(9)]

    # -- the bus side ---------------------------------------------------------------------------
    def deliver(self, id, data, n):
        if self.count >= self.depth:
            self.overruns += 1
            return
        slot = (self.head + self.count) % self.depth
        self.ids[slot] = id
        self.lens[slot] = n
        base = slot * 8
        j = 0
        while j < n:
            self.buf[base + j] = data[j]
            j += 1
        self.count += 1

    def inject(self, id, hexstr):
        """Test helper: put a frame given as hex into the RX FIFO."""
        d = unhex(hexstr)
        self.deliver(id, d, len(d))

    def frames(self, id):
        """Test helper: hex strings of recorded frames sent to `id`."""
        out = []
        for i, d in self.log:
            if i == id:
                out.append(binascii.hexlify(d).decode().upper())
        return out


class StubDrive:
    def __init__(self, can, node_id, rated_mNm=419, hb_period_ms=50):
        self.can = can
        self.nid = node_id
        can.nodes.append(self)
        self.rated = rated_mNm
        self.hb_period_ms = hb_period_ms
        self.nmt = 0x7F
        self.ps = SOD
        self.mode = 0
        self.cw = 0
        self.last_cw = 0
        self.target = 0
        self.rpdo_new = False
        self.pos = 0
        self.vel = 0
        self.drop = 0                 # TPDO frames to lose
        self.heartbeat_on = True
        self.fault_active = False
        self.abort_index = -1         # SDO index to refuse
        self.abort_code = 0x06020000
        self.sdo_downloads = 0
        self.boots = 0
        self.cw_seen = bytearray(16)  # distinct controlwords applied, in order
        self.cw_seen_n = 0
        self._ms = 0
        self.tx = bytearray(8)

    def _out(self, cob, n):
        self.can.deliver(cob + self.nid, self.tx, n)

    def _boot(self):
        self.nmt = 0x7F
        self.boots += 1
        self.tx[0] = 0x00
        self._out(0x700, 1)

    def tick_ms(self):
        """1 ms of stub time: heartbeat producer."""
        self._ms += 1
        if self.heartbeat_on and self.hb_period_ms and self._ms % self.hb_period_ms == 0:
            self.tx[0] = self.nmt
            self._out(0x700, 1)

    def emcy(self, code, reg):
        t = self.tx
        t[0] = code & 0xFF
        t[1] = code >> 8
        t[2] = reg
        t[3] = t[4] = t[5] = t[6] = t[7] = 0
        self._out(0x080, 8)
        if code:
            self.ps = FAULT
            self.fault_active = True

    def _apply_cw(self, cw):
        if cw != self.last_cw and self.cw_seen_n < 16:
            self.cw_seen[self.cw_seen_n] = cw
            self.cw_seen_n += 1
        edge = (cw & 0x80) and not (self.last_cw & 0x80)
        self.last_cw = cw
        ps = self.ps
        if ps == FAULT:
            if edge and not self.fault_active:
                self.ps = SOD
                self.emcy(0, 0)                     # EMCY error reset (FS §9)
            return
        if (cw & 0x82) == 0:                        # disable voltage
            self.ps = SOD
        elif (cw & 0x86) == 0x02:                   # quick stop
            self.ps = QSA if ps == OE else SOD
        elif (cw & 0x87) == 0x06:                   # shutdown
            self.ps = RTSO
        elif (cw & 0x8F) == 0x07:                   # switch on / disable operation
            if ps == RTSO or ps == OE:
                self.ps = SO
        elif (cw & 0x8F) == 0x0F:                   # enable operation
            if ps == RTSO or ps == SO or ps == QSA:
                self.ps = OE

    def on_frame(self, id, d, n):
        nid = self.nid
        if id == 0x000 and n == 2:
            if d[1] == 0 or d[1] == nid:
                c = d[0]
                if c == 0x01:
                    self.nmt = 0x05
                elif c == 0x02:
                    self.nmt = 0x04
                elif c == 0x80:
                    self.nmt = 0x7F
                elif c == 0x81 or c == 0x82:
                    self._boot()
        elif id == 0x600 + nid and n == 8 and (self.nmt == 0x7F or self.nmt == 0x05):
            self._sdo(d)
        elif id == 0x200 + nid and n == 4 and self.nmt == 0x05:
            self.cw = d[0] | (d[1] << 8)
            t = d[2] | (d[3] << 8)
            self.target = t - 0x10000 if t & 0x8000 else t
            self.rpdo_new = True
        elif id == 0x080 and n == 0 and self.nmt == 0x05:
            if self.rpdo_new:
                self.rpdo_new = False
                self._apply_cw(self.cw)
            t = self.tx
            sw = _SW[self.ps]
            tq = self.target if self.ps == OE else 0
            if self.drop:
                self.drop -= 1
            else:
                t[0] = sw & 0xFF
                t[1] = sw >> 8
                t[2] = tq & 0xFF
                t[3] = (tq >> 8) & 0xFF
                t[4] = self.mode
                self._out(0x180, 5)
            if self.drop:
                self.drop -= 1
            else:
                p = self.pos
                v = self.vel
                t[0] = p & 0xFF
                t[1] = (p >> 8) & 0xFF
                t[2] = (p >> 16) & 0xFF
                t[3] = (p >> 24) & 0xFF
                t[4] = v & 0xFF
                t[5] = (v >> 8) & 0xFF
                t[6] = (v >> 16) & 0xFF
                t[7] = (v >> 24) & 0xFF
                self._out(0x280, 8)

    def _sdo(self, d):
        t = self.tx
        index = d[1] | (d[2] << 8)
        t[1] = d[1]
        t[2] = d[2]
        t[3] = d[3]
        t[4] = t[5] = t[6] = t[7] = 0
        code = 0
        if index == self.abort_index:
            code = self.abort_code
        elif (d[0] & 0xE0) == 0x20:                 # download (FS §4)
            self.sdo_downloads += 1
            if index == 0x6060:
                self.mode = d[4]
            t[0] = 0x60
        elif d[0] == 0x40:                          # upload
            if index == 0x6061:
                t[0] = 0x4F
                t[4] = self.mode
            elif index == 0x6076:
                t[0] = 0x43
                t[4] = self.rated & 0xFF
                t[5] = (self.rated >> 8) & 0xFF
            elif index == 0x6041:
                t[0] = 0x4B
                t[4] = _SW[self.ps] & 0xFF
                t[5] = _SW[self.ps] >> 8
            else:
                code = 0x06020000
        else:
            code = 0x05040001
        if code:
            t[0] = 0x80
            t[4] = code & 0xFF
            t[5] = (code >> 8) & 0xFF
            t[6] = (code >> 16) & 0xFF
            t[7] = (code >> 24) & 0xFF
        self._out(0x580, 8)
