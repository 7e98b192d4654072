# Integer kernels of the 1 kHz tick in viper, each beside the plain Python twin it replaces.
#
# Runtimes whose compiler has the native emitter (the MicroPython unix port, the boards) get the
# viper version; the others (the WebAssembly port rejects the decorator at compile time, CPython
# has no such thing) keep the plain twin that the calling module defines.  tests/firmware/
# test_kernels.py proves the two agree bit for bit wherever both exist.  The calling module picks
# (`x = kernels.x or plain_x`): kernels depends on firmware.fixed, never the other way.
#
# The viper source is compiled here with exec() instead of living in a .py file of its own: a
# file with @micropython.viper only compiles with `mpy-cross -march=...`, so the firmware would
# stop being one architecture-independent bytecode image.  This way the image is plain bytecode
# and each board compiles its kernels for its own CPU once, at import (background context).
#
# Why these three (docs/performance.md §6): they are the tick's loops over bits and bytes.
# parity_even runs on every AS5048A frame (4-8 per tick); pack_record packs the 82-byte SD
# record every tick, where the plain twin's struct.pack_into call with 29 arguments is the
# dearest single statement of the log path; atan2_mdeg (18 CORDIC iterations) turns each DMP
# quaternion into the torso pitch and made the IMU packet ticks the slowest ticks of a walk.
from firmware.compat import HAVE_VIPER

# Record layout written by pack_record: it must equal firmware/drivers/sdlog.py RECORD_FORMAT
# "<iiBBBBiiiiiiiiiiiiiiiHBBiH" (sdlog checks that at import, test_kernels checks the bytes).
_VIPER_SOURCE = """
@micropython.viper
def parity_even(w: int) -> bool:
    w ^= w >> 8
    w ^= w >> 4
    w ^= w >> 2
    w ^= w >> 1
    return (w & 1) == 0

@micropython.viper
def angle_word(rx: ptr8) -> int:
    # firmware/drivers/as5048a.py angle_word_plain: count, -1 parity error, -2 EF
    w = (rx[0] << 8) | rx[1]
    p = w ^ (w >> 8)
    p ^= p >> 4
    p ^= p >> 2
    p ^= p >> 1
    if p & 1:
        return -1
    if w & 0x4000:
        return -2
    return w & 0x3FFF

@micropython.viper
def counts_mdeg(c: int, zero: int, sign: int) -> int:
    # firmware/drivers/as5048a.py counts_mdeg_plain step for step
    d = c - zero
    if d >= 8192:
        d -= 16384
    elif d < -8192:
        d += 16384
    p = d * 5625
    if p >= 0:
        a = (p >> 8) + ((p >> 7) & 1)
    else:
        p = 0 - p
        a = 0 - ((p >> 8) + ((p >> 7) & 1))
    if sign < 0 and a != -180000:
        a = 0 - a
    return a

@micropython.viper
def spline_sample(coef: ptr32, offset: int, npieces: int, io: ptr32) -> int:
    # firmware/control/spline.py sample() step for step, t_ms in io[0] on entry, angle and rate
    # out in io[0], io[1] (4 arguments: the most a viper function takes on every port).
    # Signed words are sign-extended from bit 31 as (v ^ h) - h, h = 1 << 31: a ptr32 load is
    # zero-extended on 64-bit machine words and sign-extended on 32-bit ones, where the same
    # expression gives v back.  h is shifted at run time: a literal 2**31 is no machine int on a
    # 32-bit board (it compiles to an object there).
    if npieces <= 0:
        return 0
    h = 1
    h <<= 31
    t = (io[0] ^ h) - h
    if t < 0:
        t = 0
    base = offset
    i = 1
    while i < npieces:
        d = coef[base]
        if t <= d:
            break
        t -= d
        base += 11
        i += 1
    d = coef[base]
    if t > d:
        t = d
    u = (t * coef[base + 1] + 8192) >> 14
    if u > 32768:
        u = 32768
    j = 0
    while j < 2:
        if j == 0:
            lo_k = base + 2       # c0 .. c4
            k = base + 6
        else:
            lo_k = base + 7       # e0 .. e3
            k = base + 10
        acc = (coef[k] ^ h) - h
        while k > lo_k:
            k -= 1
            # acc = coef[k] + mul_q15(acc, u), firmware/fixed.py's split multiply
            m = acc
            if m < 0:
                m = 0 - m
            lo = (m & 0x7FFF) * u
            r = (m >> 15) * u + (lo >> 15) + ((lo >> 14) & 1)
            if acc < 0:
                r = 0 - r
            acc = ((coef[k] ^ h) - h) + r
        io[j] = acc
        j += 1
    return 1

@micropython.viper
def pd_torque(io: ptr32, thermal_e: ptr32, thermal_limit: ptr32, last: ptr32) -> int:
    # firmware/control/controller.py torque_io() step for step (the layout of io is there)
    h = 1
    h <<= 31                  # sign extension as in spline_sample
    leg = io[0]
    kp = (io[1] ^ h) - h
    kd = (io[2] ^ h) - h
    ref = (io[3] ^ h) - h
    vref = (io[4] ^ h) - h
    meas = (io[5] ^ h) - h
    vmeas = (io[6] ^ h) - h
    ext = (io[7] ^ h) - h
    flex = io[8]
    f = 0
    if kp < 0 or kp > 100000 or kd < 0 or kd > 100000:
        f |= 0x40
        if kp < 0:
            kp = 0
        elif kp > 100000:
            kp = 100000
        if kd < 0:
            kd = 0
        elif kd > 100000:
            kd = 100000
    if meas > 360000 or meas < -360000:
        f |= 0x40
        if meas > 0:
            meas = 360000
        else:
            meas = -360000
    if vref > 1000000 or vref < -1000000:
        f |= 0x40
        if vref > 0:
            vref = 1000000
        else:
            vref = -1000000
    if vmeas > 1000000 or vmeas < -1000000:
        f |= 0x40
        if vmeas > 0:
            vmeas = 1000000
        else:
            vmeas = -1000000
    if ref > flex:
        ref = flex
        if vref > 0:
            vref = 0
        f |= 0x08
    elif ref < ext:
        ref = ext
        if vref < 0:
            vref = 0
        f |= 0x04
    err = ref - meas
    se = 0
    if err < 0:
        se = 1
        err = 0 - err
    qe = err // 1000
    re = err - qe * 1000
    hi = kp * qe
    lo = kp * re
    if se:
        hi = 0 - hi
        lo = 0 - lo
    if kd != 0:
        derr = vref - vmeas
        sd = 0
        if derr < 0:
            sd = 1
            derr = 0 - derr
        qd = derr // 1000
        rd = derr - qd * 1000
        if sd:
            hi -= kd * qd
            lo -= kd * rd
        else:
            hi += kd * qd
            lo += kd * rd
    if lo < 0:
        tq = hi - (0 - lo + 500) // 1000
    else:
        tq = hi + (lo + 500) // 1000
    if meas > flex and tq > 0:
        tq = 0
        f |= 0x20
    elif meas < ext and tq < 0:
        tq = 0
        f |= 0x10
    lim = thermal_limit[leg]
    if lim < 152000:
        f |= 0x02
    if tq > lim:
        tq = lim
        f |= 0x01
    elif tq < 0 - lim:
        tq = 0 - lim
        f |= 0x01
    if tq >= 0:
        a = tq >> 3
    else:
        a = (0 - tq) >> 3
    e = thermal_e[leg]
    e += (a * a - e + 4096) >> 13
    thermal_e[leg] = e
    if e <= 23237102:
        lim = 152000
    elif e >= 27431406:
        lim = 41900
    else:
        u = (e - 23237102) >> 7
        lim = 152000 - ((110100 >> 15) * u + (((110100 & 0x7FFF) * u) >> 15))
    thermal_limit[leg] = lim
    s = 8 * leg
    io[9] = (io[9] & ~(0xFF << s)) | (f << s)
    last[leg] = tq
    io[10] = tq
    return tq

@micropython.viper
def can_drain(st: ptr32, d: ptr8, rx, io) -> int:
    # firmware/drivers/can_drive.py can_drain_plain step for step: drain the receive FIFO, io =
    # (any, recv, full view of d), rx the pyb.CAN-style list; the TPDOs of a known node decoded
    # into the state words st (offsets S_* there, as literals here: can_rx_plain's decode),
    # other nodes' frames skipped.  Returns a drive's other frame (EMCY, heartbeat, SDO: left in
    # d) as (leg + 1) | function code | dlc << 12, or -n (n frames drained this tick, st[43])
    # when the FIFO is empty or 16 frames are in.  Every state word read is >= 0.
    anyf = io[0]
    recv = io[1]
    mv = io[2]
    n = st[43]
    while n < 16:
        if int(anyf(0)) == 0:
            break
        rx[3] = mv
        recv(0, rx)
        n += 1
        cob = int(rx[0])
        dlc = int(len(rx[3]))
        node = cob & 0x7F
        if node == st[30]:
            leg = 0
        elif node == st[31]:
            leg = 1
        else:
            continue
        fn = cob & 0x780
        if fn == 0x180 and dlc >= 4:
            sw = d[0] | (d[1] << 8)
            st[0 + leg] = sw
            # power_state(sw), FS §6
            m = sw & 0x4F
            if m == 0x00:
                ps = 0
            elif m == 0x40:
                ps = 1
            elif m == 0x0F:
                ps = 6
            elif m == 0x08:
                ps = 7
            else:
                m = sw & 0x6F
                if m == 0x21:
                    ps = 2
                elif m == 0x23:
                    ps = 3
                elif m == 0x27:
                    ps = 4
                elif m == 0x07:
                    ps = 5
                else:
                    ps = 8
            st[2 + leg] = ps
            p = d[2] | (d[3] << 8)
            if p & 0x8000:
                p -= 0x10000
            lim = st[34]
            if p > 0 - lim and p < lim:
                p *= st[32]
                den = st[33]
                if p >= 0:
                    p = (p + (den >> 1)) // den
                else:
                    p = 0 - ((0 - p + (den >> 1)) // den)
            else:
                p = 0
            st[4 + leg] = p
            if dlc >= 5:
                m = d[4]
                if m & 0x80:
                    m -= 256
                st[6 + leg] = m
            st[22 + leg] = st[22 + leg] | 1
            st[12 + leg] = 0
        elif fn == 0x280 and dlc >= 8:
            num = st[35]
            den = st[36]
            lim = st[37]
            half = den >> 1
            o = 0
            while o < 8:
                b3 = d[o + 3]
                if b3 >= 0x40 and b3 < 0xC0:
                    st[16 + leg] = st[16 + leg] | 0x0800          # F_RANGE
                else:
                    hi = b3
                    if b3 & 0x80:
                        hi = b3 - 256
                    v = d[o] | (d[o + 1] << 8) | (d[o + 2] << 16) | (hi << 24)
                    if v > lim or v < 0 - lim:
                        st[16 + leg] = st[16 + leg] | 0x0800
                    else:
                        v *= num
                        if v >= 0:
                            v = (v + half) // den
                        else:
                            v = 0 - ((half - v) // den)
                        if o == 0:
                            st[8 + leg] = v
                        else:
                            st[10 + leg] = v
                o += 4
            st[22 + leg] = st[22 + leg] | 2
        else:
            st[43] = n
            return (leg + 1) | fn | (dlc << 12)
    st[43] = n
    return 0 - n

@micropython.viper
def can_post(st: ptr32, sync_running: int, hb_timeout: int, enable_req: int) -> int:
    # firmware/drivers/can_drive.py can_post_plain step for step (both drives); every word read
    # is >= 0
    en = 0
    if enable_req == 1:
        en = 1
    acc = 0
    leg = 0
    while leg < 2:
        lf = st[16 + leg]
        if sync_running:
            got = st[22 + leg]
            if got != 3:
                lost = st[18 + leg]
                if lost < 0x3FFFFFFF - 2:
                    if (got & 1) == 0:
                        lost += 1
                    if (got & 2) == 0:
                        lost += 1
                    st[18 + leg] = lost
                lf |= 0x0008                      # F_TPDO_MISSING
            else:
                lf &= ~0x0008
        st[22 + leg] = 0
        a = st[12 + leg]
        if a < 0x3FFFFFFF:
            a += 1
            st[12 + leg] = a
        if hb_timeout > 0:
            h = st[14 + leg]
            if h < 0x3FFFFFFF:
                h += 1
                st[14 + leg] = h
            if h > hb_timeout and (lf & 0x0004) == 0:
                lf |= 0x0004                      # F_HEARTBEAT_LOST
                st[20 + leg] = st[20 + leg] + 1
        ps = st[2 + leg]
        if ps == 7 or ps == 6:
            lf |= 0x0200                          # F_DRIVE_FAULT
        else:
            lf &= ~0x0200
        st[16 + leg] = lf
        if ps != 4 or (lf & 0x0604) != 0 or a > 5:
            en = 0
        acc |= lf
        leg += 1
    if en:
        acc |= 0x1000000                          # EN_BIT
    return acc

@micropython.viper
def rpdo_pack(st: ptr32, t0: int, t1: int, buf: ptr8) -> int:
    # firmware/drivers/can_drive.py rpdo_pack_plain step for step; the torque clamp before the
    # multiply keeps every product inside 30 bits, as in the twin
    rest = 0
    leg = 0
    while leg < 2:
        cw = st[28 + leg]
        ps = st[2 + leg]
        if cw == 0x10000:                         # CW_NONE
            if st[42] != 0 and ps == 4 and st[24 + leg] == 0:
                cw = 0x0F
            else:
                rest |= 1 << leg
                leg += 1
                continue
        else:
            st[28 + leg] = 0x10000
        st[26 + leg] = cw
        p = 0
        if cw == 0x0F and ps == 4:
            t = t1
            if leg == 0:
                t = t0
            lim = st[40]
            if t > lim:
                t = lim
            elif t < 0 - lim:
                t = 0 - lim
            p = t * st[38]
            den = st[39]
            if p >= 0:
                p = (p + (den >> 1)) // den
            else:
                p = 0 - ((0 - p + (den >> 1)) // den)
            mp = st[41]
            if p > mp:
                p = mp
            elif p < 0 - mp:
                p = 0 - mp
        o = leg * 4
        buf[o] = cw & 0xFF
        buf[o + 1] = (cw >> 8) & 0xFF
        buf[o + 2] = p & 0xFF
        buf[o + 3] = (p >> 8) & 0xFF
        leg += 1
    return rest

@micropython.viper
def gather(dst: ptr32, src: ptr32, pairs: ptr8, n: int):
    # dst[pairs[2i]] = src[pairs[2i + 1]] for i < n: firmware/hw.py gather_plain
    i = 0
    while i < n:
        dst[pairs[2 * i]] = src[pairs[2 * i + 1]]
        i += 1

@micropython.viper
def pack_record(buf: ptr8, off: int, rec: ptr32):
    # fields 0, 1: int32
    v = rec[0]
    buf[off] = v
    buf[off + 1] = v >> 8
    buf[off + 2] = v >> 16
    buf[off + 3] = v >> 24
    v = rec[1]
    buf[off + 4] = v
    buf[off + 5] = v >> 8
    buf[off + 6] = v >> 16
    buf[off + 7] = v >> 24
    # fields 2..5: one byte each (the low byte, as & 0xFF in the plain twin)
    buf[off + 8] = rec[2]
    buf[off + 9] = rec[3]
    buf[off + 10] = rec[4]
    buf[off + 11] = rec[5]
    # fields 6..20: int32
    i = 6
    o = off + 12
    while i <= 20:
        v = rec[i]
        buf[o] = v
        buf[o + 1] = v >> 8
        buf[o + 2] = v >> 16
        buf[o + 3] = v >> 24
        o += 4
        i += 1
    # field 21: uint16 saturated to 0..65535.  Bit 31 tests the sign, because a ptr32 load is
    # zero-extended on 64-bit machine words and sign-extended on 32-bit ones (and a literal
    # 0x80000000 is no machine int on a 32-bit board).
    v = rec[21]
    if (v >> 31) & 1:
        v = 0
    elif v > 65535:
        v = 65535
    buf[off + 72] = v
    buf[off + 73] = v >> 8
    # fields 22, 23: one byte each
    buf[off + 74] = rec[22]
    buf[off + 75] = rec[23]
    # field 24: int32
    v = rec[24]
    buf[off + 76] = v
    buf[off + 77] = v >> 8
    buf[off + 78] = v >> 16
    buf[off + 79] = v >> 24
    # field 25: low 16 bits
    v = rec[25]
    buf[off + 80] = v
    buf[off + 81] = v >> 8

@micropython.viper
def atan2_mdeg(y: int, x: int) -> int:
    # firmware/fixed.py atan2_mdeg step for step (CORDIC vectoring, 18 iterations on operands
    # normalised to [2**26, 2**27), table in mdeg << 8); every value fits a 32-bit machine int
    if x == 0 and y == 0:
        return 0
    z = 0
    if x < 0:
        if y >= 0:
            t = y
            y = 0 - x
            x = t
            z = 23040000
        else:
            t = 0 - y
            y = x
            x = t
            z = -23040000
    m = x
    if y > m:
        m = y
    elif 0 - y > m:
        m = 0 - y
    while m >= 0x8000000:
        m >>= 1
        x >>= 1
        y >>= 1
    while m < 0x4000000:
        m <<= 1
        x <<= 1
        y <<= 1
    tab = ptr32(_ATAN_TAB)
    i = 0
    while i < 18:
        if y > 0:
            t = x + (y >> i)
            y = y - (x >> i)
            z += tab[i]
        else:
            t = x - (y >> i)
            y = y + (x >> i)
            z -= tab[i]
        x = t
        i += 1
    if z >= 0:
        z = (z >> 8) + ((z >> 7) & 1)
    else:
        z = 0 - z
        z = 0 - ((z >> 8) + ((z >> 7) & 1))
    if z <= -180000:
        return 180000
    return z
"""

parity_even = None    # viper kernels, or None where the runtime has no native emitter
angle_word = None
counts_mdeg = None
spline_sample = None
pd_torque = None
gather = None
can_drain = None
can_post = None
rpdo_pack = None
pack_record = None
atan2_mdeg = None

if HAVE_VIPER:
    from array import array

    from firmware.fixed import ATAN_TAB

    _ns = {"_ATAN_TAB": array("i", ATAN_TAB)}   # the one CORDIC table, as a buffer for ptr32
    exec(_VIPER_SOURCE, _ns)
    parity_even = _ns["parity_even"]
    angle_word = _ns["angle_word"]
    counts_mdeg = _ns["counts_mdeg"]
    spline_sample = _ns["spline_sample"]
    pd_torque = _ns["pd_torque"]
    gather = _ns["gather"]
    can_drain = _ns["can_drain"]
    can_post = _ns["can_post"]
    rpdo_pack = _ns["rpdo_pack"]
    pack_record = _ns["pack_record"]
    atan2_mdeg = _ns["atan2_mdeg"]
    _ns = None
