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
def dmp_quat(r: ptr8, mount: int, q: ptr32, nd: ptr32) -> int:
    # firmware/drivers/mpu9250.py dmp_quat_plain step for step: the DMP packet in r[1:] ->
    # Q14 quaternion (magnitude window, mounting remap) into q[0..3] and the pitch's atan2
    # arguments into nd[0], nd[1]; 0 (q, nd untouched) if the packet fails the checks
    w = ((r[1] << 8) | r[2]) - ((r[1] & 0x80) << 9) + (r[3] >> 7)
    x = ((r[5] << 8) | r[6]) - ((r[5] & 0x80) << 9) + (r[7] >> 7)
    y = ((r[9] << 8) | r[10]) - ((r[9] & 0x80) << 9) + (r[11] >> 7)
    z = ((r[13] << 8) | r[14]) - ((r[13] & 0x80) << 9) + (r[15] >> 7)
    if w > 16900 or w < -16900 or x > 16900 or x < -16900:
        return 0
    if y > 16900 or y < -16900 or z > 16900 or z < -16900:
        return 0
    s = w * w + x * x
    if s > 285212672:
        return 0
    s += y * y
    if s > 285212672:
        return 0
    s += z * z
    if s < 251658240 or s > 285212672:
        return 0
    if mount == 1:
        bw = (w + x - y - z + 1) >> 1
        bx = (x + y - w - z + 1) >> 1
        by = (w - x + y - z + 1) >> 1
        bz = (w + x + y + z + 1) >> 1
        w = bw
        x = bx
        y = by
        z = bz
    q[0] = w
    q[1] = x
    q[2] = y
    q[3] = z
    xx = x * x
    yy = y * y
    nd[0] = (w * y - x * z) << 1
    nd[1] = w * w + xx + yy + z * z - ((xx + yy) << 1)
    return 1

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
@micropython.viper
def sup_pre(meas: ptr32, out: ptr32, s: ptr32, k: ptr32) -> int:
    # firmware/control/supervisor.py pre_checks_plain step for step: the layouts of s (_S_*,
    # _L_*) and of k (_K), the meas / out indices and every SF_* / T_* / W_* bit are named there.
    # Signed words are sign-extended as in spline_sample.
    h = 1
    h <<= 31
    sf = meas[12]
    sb = k[32 + s[0]]
    env_lo = (s[1] ^ h) - h
    env_hi = (s[2] ^ h) - h
    use_drive = s[17]
    tq_i = s[18]
    tq_n = s[19]
    hip_min = (k[0] ^ h) - h
    hip_max = k[1]
    step_max = k[2]
    live = 0
    warn = 0
    vleg = -1
    vval = 0
    toff = 0
    imm = 0
    r = 0
    leg = 0
    while leg < 2:
        b = 32 + leg * 16
        bit = 1 << leg
        a = (meas[leg] ^ h) - h
        d = (meas[7 + leg] ^ h) - h
        enc_bad = sf & bit                          # SF_HIP_ENC_L << leg
        drv_bad = sf & ((0x280 << leg) | 0x800)     # DRIVE_LINK/FAULT << leg, BUS_OFF
        if enc_bad == 0:
            if a < hip_min or a > hip_max:
                enc_bad = 1
            elif s[b + 1] != 0:
                p = (s[b] ^ h) - h
                x = a - p
                if x > step_max or x < 0 - step_max:
                    warn |= 0x100                   # W_ENC
                    j = s[b + 2] + 1
                    if j >= k[3]:
                        j = k[3]
                        enc_bad = 1
                    else:
                        a = p
                    s[b + 2] = j
                else:
                    s[b + 2] = 0
        learned = s[b + 5]
        if learned == 0 and enc_bad == 0 and drv_bad == 0:
            x = d - a
            if x > 0 - k[6] and x < k[6]:
                sm = ((s[b + 4] ^ h) - h) + x
                s[b + 4] = sm
                n = s[b + 3] + 1
                s[b + 3] = n
                if n >= k[4]:
                    s[b + 6] = sm >> k[5]
                    learned = 1
                    s[b + 5] = 1
                    r |= 16                         # _R_SYNC
        off = (s[b + 6] ^ h) - h
        can_sub = 0
        if learned != 0 and drv_bad == 0:
            can_sub = 1
        if can_sub != 0 and enc_bad == 0:
            x = d - off - a
            if x > k[7] or x < 0 - k[7]:
                n = s[b + 7] + 1
                s[b + 7] = n
                if n > k[8]:
                    live |= 0x0004                  # T_ENC_XCHECK
                    use_drive |= bit
                    vleg = leg
                    vval = x
            else:
                s[b + 7] = 0
        if enc_bad != 0:
            live |= 0x0001                          # T_HIP_ENC
            if vleg < 0:
                vleg = leg
                vval = a
            if can_sub == 0:
                imm = 1
                toff |= bit
        if (enc_bad != 0 or (use_drive & bit) != 0) and can_sub != 0:
            a = d - off
        elif (use_drive & bit) != 0:
            toff |= bit
        meas[leg] = a
        s[b] = a
        s[b + 1] = 1
        if sf & ((0x80 << leg) | 0x800):            # SF_DRIVE_LINK_L << leg, SF_BUS_OFF
            n = s[b + 8] + 1
            s[b + 8] = n
            if n > k[12]:
                live |= 0x0010                      # T_DRIVE_LINK
                toff |= bit
        else:
            s[b + 8] = 0
        if sf & (0x200 << leg):                     # SF_DRIVE_FAULT_L << leg
            live |= 0x0020                          # T_DRIVE_FAULT
            toff |= bit
        if drv_bad == 0 and tq_n >= 8:
            tq = (meas[9 + leg] ^ h) - h
            x = k[19]
            if tq > x or tq < 0 - x:
                live |= 0x0800                      # T_TORQUE
                vleg = leg
                vval = tq
            r0 = 64 + leg * 8
            best = tq - ((s[r0 + ((tq_i - 2) & 7)] ^ h) - h)
            if best < 0:
                best = 0 - best
            e = tq - ((s[r0 + ((tq_i - 3) & 7)] ^ h) - h)
            if e < 0:
                e = 0 - e
            if e < best:
                best = e
            e = tq - ((s[r0 + ((tq_i - 4) & 7)] ^ h) - h)
            if e < 0:
                e = 0 - e
            if e < best:
                best = e
            if best > k[17]:
                n = s[b + 9] + 1
                s[b + 9] = n
                if n > k[18]:
                    live |= 0x0800
                    vleg = leg
                    vval = best
            else:
                s[b + 9] = 0
        else:
            s[b + 9] = 0
        if (sb & 4) != 0 and (toff & bit) == 0:    # active state
            e = ((out[2 + leg] ^ h) - h) - a
            if e > k[14] or e < 0 - k[14]:
                n = s[b + 10] + 1
                s[b + 10] = n
                if n > k[15]:
                    live |= 0x0400                  # T_TRACKING
                    vleg = leg
                    vval = e
            else:
                s[b + 10] = 0
        else:
            s[b + 10] = 0
        if (sb & 2) != 0 and (a < env_lo or a > env_hi):   # walking state
            n = s[b + 11] + 1
            s[b + 11] = n
            if n > k[16]:
                live |= 0x4000                      # T_ENVELOPE
                vleg = leg
                vval = a
        else:
            s[b + 11] = 0
        leg += 1
    if sf & 0x0C:                                   # SF_KNEE_ENC_L | _R
        live |= 0x0002                              # T_KNEE_ENC
    if sf & 0x10:                                   # SF_ENC_EVENT
        warn |= 0x100
    if sf & 0x20:                                   # SF_IMU
        warn |= 0x010                               # W_IMU
        n = s[20]
        if n < 0x3FFFFFFF:
            n += 1
        s[20] = n
        if n > k[9]:
            live |= 0x0008                          # T_IMU
    else:
        s[20] = 0
    if sf & 0x40:                                   # SF_IMU_EVENT
        warn |= 0x010
    p = (meas[4] ^ h) - h
    x = k[10]
    if (sb & 1) != 0 and (sf & 0x20) == 0 and (p > x or p < 0 - x):
        n = s[21]
        if n < 0x3FFFFFFF:
            n += 1
        s[21] = n
        if n > k[11]:
            live |= 0x0008
    else:
        s[21] = 0
    kl = meas[11]
    kc = out[4]
    seen = s[22] | (kl & 3)
    s[22] = seen
    x = (s[3] ^ h) - h
    leg = 0
    while leg < 2:
        bit = 1 << leg
        i = 44 + leg * 16                           # _L_LOCK_MS of the leg
        if (kc & bit) != 0 and (kl & bit) == 0 and (seen & bit) != 0:
            n = s[i] + 1
            s[i] = n
            if n > x:
                live |= 0x0040                      # T_KNEE_LOCK
        else:
            s[i] = 0
        leg += 1
    if sf & 0x6000:                                 # SF_KNEE_LOCK_L | _R
        live |= 0x0040
    if sf & 0x18000:                                # SF_KNEE_DRV_L | _R
        live |= 0x0080                              # T_KNEE_DRV
    if sf & 0x20000:                                # SF_KNEE_WARN
        warn |= 0x400                               # W_KNEE
    us = (meas[14] ^ h) - h
    ov_t = s[24]
    ov_n = s[23]
    if ov_t > 0:
        ov_t -= 1
        if ov_t == 0:
            ov_n = 0
    if us > k[21]:
        warn |= 0x040                               # W_OVERRUN
        r |= 8                                      # _R_OVERRUN
        if ov_n == 0:
            ov_t = k[24]
        ov_n += 1
        if us >= k[22] or ov_n >= k[23]:
            live |= 0x1000                          # T_OVERRUN
            vval = us
    s[24] = ov_t
    s[23] = ov_n
    if sf & 0x200000:                               # SF_BATT_LINK
        warn |= 0x004                               # W_BATT_LINK
    else:
        x = (meas[13] ^ h) - h
        if x >= 0 and x < k[25]:
            warn |= 0x002                           # W_LOW_BATT
        if x >= 0 and x < k[26]:
            live |= 0x2000                          # T_BATTERY
        x = (meas[15] ^ h) - h
        if x > k[27] or x < ((k[28] ^ h) - h):
            live |= 0x2000
    if sf & 0x400000:                               # SF_BATT_ALARM
        live |= 0x2000
    low = warn & 0x006
    if low != 0 and s[26] == 0:
        r |= 2                                      # _R_CUE_LOW
    s[26] = low
    if sf & 0x080000:                               # SF_PILOT
        warn |= 0x001                               # W_PILOT
        if s[25] != 0:
            r |= 4                                  # _R_CUE_PILOT
        s[25] = 0
    else:
        s[25] = 1
    if sf & 0x100000:                               # SF_LINK_ERR
        warn |= 0x200
    if sf & 0x040000:                               # SF_LOG
        warn |= 0x008
    if sf & 0x001000:                               # SF_CAN_WARN
        warn |= 0x020
    trips = s[4]
    if (live | trips) != trips:
        r |= 1                                      # _R_NEW
    trips |= live
    fault = 0
    stop = 0
    if trips != 0:
        if (trips & 0x4FF4) != 0 or imm != 0 or (sb & 4) == 0:   # IMMEDIATE
            fault = 1
        else:
            stop = 1
    if (warn & 1) != 0 or low != 0:
        stop = 1
    blk = 0
    if trips != 0 or low != 0:
        blk = 1
    lv = live | s[16]
    wn = warn | s[14]
    seen = s[15] | warn
    if (lv != s[6] or wn != s[7] or seen != s[15] or fault != s[11] or stop != s[12]
            or blk != s[13] or toff != s[10] or use_drive != s[17]):
        r |= 16                                     # _R_SYNC
    s[5] = live
    s[6] = lv
    s[7] = wn
    s[15] = seen
    s[8] = vleg
    s[9] = vval
    s[10] = toff
    s[17] = use_drive
    s[11] = fault
    s[12] = stop
    s[13] = blk
    return r

@micropython.viper
def sup_post(out: ptr32, s: ptr32, k: ptr32, ctl: int) -> int:
    # firmware/control/supervisor.py post_checks_plain step for step (layouts named there)
    h = 1
    h <<= 31
    sb = k[32 + s[27]]
    live = 0
    i = s[18]
    x = k[13]
    leg = 0
    while leg < 2:
        b = 32 + leg * 16
        r = (out[2 + leg] ^ h) - h
        if (sb & 4) != 0 and s[b + 14] != 0:
            d = r - ((s[b + 13] ^ h) - h)
            if d > x or d < 0 - x:
                live |= 0x0200                      # T_TRAJ
        s[b + 13] = r
        s[b + 14] = 1
        s[64 + leg * 8 + i] = out[leg]
        if (ctl >> (8 * leg)) & 1:
            n = s[b + 15] + 1
            s[b + 15] = n
            if n > k[20]:
                live |= 0x0800                      # T_TORQUE
        else:
            s[b + 15] = 0
        leg += 1
    s[18] = (i + 1) & 7
    if s[19] < 8:
        s[19] = s[19] + 1
    kc = out[4]
    allow = sb >> 3
    if allow == 1:
        allow = 1 << s[28]
    bad = (kc ^ 3) & (allow ^ 3) & 3
    if bad != 0:
        out[4] = kc | bad
        live |= 0x0100                              # T_KNEE_GUARD
    s[16] = live
    return live

# ---- AS5048A encoder common path (issue 13, docs/performance.md 10.9) ----------------------
@micropython.viper
def enc_read(s: ptr32, rx: ptr8, bus) -> int:
    # firmware/drivers/as5048a.py enc_read_plain step for step, over the state words s (S_*
    # there, as literals here), bus = (cs.value, spi.write_readinto, READ_ANGLE frame, rx).
    # Returns the count 1..16383, -1 (R_FAILED), -2 (R_FULL: no frame sent), -3 (R_BAD_WORD).
    # Every word read is >= 0 except S_COUNT (-1 before the first count: compared with a count
    # >= 1 only, so the load's sign extension does not matter) and S_SIGN (+-1: its bit 31 is
    # tested, which is the sign on 32-bit and on 64-bit machine words alike).
    f = s[0] & ~0x27                      # ~_PER_CALL
    s[0] = f
    left = s[4] - 1
    if s[6] != 0 or s[5] == 0 or left < 0:
        return -2
    s[4] = left
    cs = bus[0]
    cs(0)
    bus[1](bus[2], bus[3])
    cs(1)
    w = (rx[0] << 8) | rx[1]
    p = w ^ (w >> 8)
    p ^= p >> 4
    p ^= p >> 2
    p ^= p >> 1
    c = w & 0x3FFF
    if (p & 1) != 0 or (w & 0x4000) != 0 or c == 0:
        return -3
    if f & 0x1300:                        # _DIAG_INVALID: AS5048A._fail written out
        a = s[3]
        if a < 0x3FFFFFF:
            a += 1
            s[3] = a
        if a > 5:                         # STALE_AFTER
            f |= 0x0008                   # F_STALE
        s[0] = f
        return -1
    if c == s[1]:
        n = s[7]
        if n < 500:                       # FROZEN_AFTER
            n += 1
            s[7] = n
            if n == 500:
                s[10] = s[10] + 1
                f |= 0x0010               # F_FROZEN
    else:
        s[7] = 0
        f &= ~0x0010
        s[1] = c
        # counts_mdeg(c, s[8], s[9]) step for step
        d = c - s[8]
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
        if ((s[9] >> 31) & 1) != 0 and a != -180000:
            a = 0 - a
        s[2] = a
    s[3] = 0
    s[0] = f & ~0x0008
    return c
# ---- end of the AS5048A block ---------------------------------------------------------------
# ---- i13log: the log record (docs/performance.md 10.11) -----------------------------------
@micropython.viper
def sd_put(ring: ptr8, t: ptr32, rec: ptr32, src) -> int:
    # firmware/drivers/sdlog.py sd_put_plain step for step: rec's fields from meas[] / out[]
    # (src = (meas, out, pairs): hw._LOG_MAP's byte pairs, bit 7 = out, 0xFF ends), then the
    # record packed into the SD ring's open block as pack_record does, the block opened and
    # closed here (SdLog._t: _T_* below); 0 when the Python path of SdLog.append must do it
    # (t[3] == 0: flush request, stopped, loss; or the next block not free).  Returns 0, 1
    # (stored) or 2 (stored, the block closed).
    meas = ptr32(src[0])
    out = ptr32(src[1])
    pairs = ptr8(src[2])
    i = 0
    while pairs[i] != 0xFF:
        j = pairs[i + 1]
        if j & 0x80:
            rec[pairs[i]] = out[j & 0x7F]
        else:
            rec[pairs[i]] = meas[j]
        i += 2
    if t[3] == 0:                                   # _T_GO
        return 0
    b = t[0]                                        # _T_FILL
    n = t[1]                                        # _T_NREC
    base = b * 512
    if n == 0:
        if t[8 + b] != 0:                           # _T_STATE + b: not free (ring full)
            return 0
        v = t[4]                                    # _T_LOST: the loss count in the header
        ring[base + 8] = v
        ring[base + 9] = v >> 8
        ring[base + 10] = v >> 16
        ring[base + 11] = v >> 24
    off = base + 16 + n * 82
    v = rec[0]
    ring[off] = v
    ring[off + 1] = v >> 8
    ring[off + 2] = v >> 16
    ring[off + 3] = v >> 24
    v = rec[1]
    ring[off + 4] = v
    ring[off + 5] = v >> 8
    ring[off + 6] = v >> 16
    ring[off + 7] = v >> 24
    ring[off + 8] = rec[2]
    ring[off + 9] = rec[3]
    ring[off + 10] = rec[4]
    ring[off + 11] = rec[5]
    i = 6
    o = off + 12
    while i <= 20:
        v = rec[i]
        ring[o] = v
        ring[o + 1] = v >> 8
        ring[o + 2] = v >> 16
        ring[o + 3] = v >> 24
        o += 4
        i += 1
    v = rec[21]
    if (v >> 31) & 1:
        v = 0
    elif v > 65535:
        v = 65535
    ring[off + 72] = v
    ring[off + 73] = v >> 8
    ring[off + 74] = rec[22]
    ring[off + 75] = rec[23]
    v = rec[24]
    ring[off + 76] = v
    ring[off + 77] = v >> 8
    ring[off + 78] = v >> 16
    ring[off + 79] = v >> 24
    v = rec[25]
    ring[off + 80] = v
    ring[off + 81] = v >> 8
    n += 1
    t[2] = t[2] + 1                                 # _T_RECORDS
    if n < 6:
        t[1] = n
        return 1
    ring[base + 12] = 6                             # _OFF_COUNT
    ring[base + 13] = t[5]                          # _OFF_FLAGS: _T_BFLAGS
    t[5] = 0
    t[1] = 0
    t[8 + b] = 1                                    # _ST_FULL: the background's now
    t[7] = t[7] + 1                                 # _T_CLOSED
    b += 1
    if b >= t[6]:                                   # _T_RB
        b = 0
    t[0] = b
    return 2
# ---- end i13log ---------------------------------------------------------------------------
# ---- i13: read_fold, the encoders and the summary bits of DriverHw.read (10.13) ---------
@micropython.viper
def read_fold(meas: ptr32, tab, mask: int, hs: ptr32) -> int:
    # firmware/hw.py read_fold_plain step for step.  tab = (s0, bus0, s1, bus1, s2, bus2, s3,
    # bus3, drive_st): per encoder (hip L, hip R, knee L, knee R) its AS5048A state array and
    # its bus tuple (cs.value, spi.write_readinto, READ_ANGLE frame, rx), then CanMaster._st.
    # mask bits 0..3: the encoders still to read (each as enc_read above, step for step);
    # bits 4..7: the encoders read this tick, folded.  A read that needs the driver's full path
    # returns -1 - i (R_FULL, no frame sent) or -5 - i (R_BAD_WORD, the word in rx): Python
    # finishes that read and calls again without the bits <= i.  Then the fold: angles into
    # meas[0..3] (M_HIP_L.. M_KNEE_R), the encoder summary bits (hips SF_HIP_ENC_*, knees held
    # in hs[2] = HS_KENC_SF, their events in hs[3] = HS_KENC_EV, SF_ENC_EVENT), and
    # hw.drive_fold_plain written out, with the master's flags in hs[4] (HS_DFLAGS).  Returns
    # the bits.
    i = 0
    while i < 4:
        if mask & (1 << i):
            s = ptr32(tab[i + i])
            bus = tab[i + i + 1]
            rx = ptr8(bus[3])
            f = s[0] & ~0x27                      # ~_PER_CALL
            s[0] = f
            left = s[4] - 1
            if s[6] != 0 or s[5] == 0 or left < 0:
                return -1 - i                     # R_FULL
            s[4] = left
            cs = bus[0]
            cs(0)
            bus[1](bus[2], bus[3])
            cs(1)
            w = (rx[0] << 8) | rx[1]
            p = w ^ (w >> 8)
            p ^= p >> 4
            p ^= p >> 2
            p ^= p >> 1
            c = w & 0x3FFF
            if (p & 1) != 0 or (w & 0x4000) != 0 or c == 0:
                return -5 - i                     # R_BAD_WORD
            if f & 0x1300:                        # _DIAG_INVALID: AS5048A._fail written out
                a = s[3]
                if a < 0x3FFFFFF:
                    a += 1
                    s[3] = a
                if a > 5:                         # STALE_AFTER
                    f |= 0x0008                   # F_STALE
                s[0] = f
            else:
                if c == s[1]:
                    n = s[7]
                    if n < 500:                   # FROZEN_AFTER
                        n += 1
                        s[7] = n
                        if n == 500:
                            s[10] = s[10] + 1
                            f |= 0x0010           # F_FROZEN
                else:
                    s[7] = 0
                    f &= ~0x0010
                    s[1] = c
                    d = c - s[8]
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
                    if ((s[9] >> 31) & 1) != 0 and a != -180000:
                        a = 0 - a
                    s[2] = a
                s[3] = 0
                s[0] = f & ~0x0008
        i += 1
    # the fold (every word tested is a flag word >= 0; the angle is a bit copy)
    f = 0
    ev = 0
    i = 0
    while i < 4:
        if mask & (16 << i):
            s = ptr32(tab[i + i])
            meas[i] = s[2]                        # S_MDEG -> M_HIP_L + i
            ef = s[0]
            if i < 2:
                if ef & 0x1308:                   # _ENC_BAD
                    f |= 1 << i                   # SF_HIP_ENC_L / _R
                ev |= ef & 0x0017                 # _ENC_EVENT
            else:
                b = 1 << i                        # SF_KNEE_ENC_L / _R
                k = hs[2] & ~b
                if ef & 0x1308:
                    k |= b
                hs[2] = k
                b = 1 << (i - 2)
                k = hs[3] & ~b
                if ef & 0x0017:
                    k |= b
                hs[3] = k
        i += 1
    if ev != 0 or hs[3] != 0:
        f |= 0x0010                               # SF_ENC_EVENT
    f |= hs[2]
    st = ptr32(tab[8])
    meas[5] = st[10]
    meas[6] = st[11]
    meas[7] = st[8]
    meas[8] = st[9]
    meas[9] = st[4]
    meas[10] = st[5]
    f |= hs[0] | hs[1]
    dflags = hs[4]
    if dflags & 0x0001:                  # CAN F_BUS_OFF
        f |= 0x0800                      # SF_BUS_OFF
    if dflags & 0x2000A:                 # CAN.SUM_WARN
        f |= 0x1000                      # SF_CAN_WARN
    leg = 0
    while leg < 2:
        lf = st[16 + leg]                # S_LF
        if (lf & 0x0404) != 0 or st[2 + leg] != 4 or st[12 + leg] > 5:   # SUM_LINK, S_PS, S_AGE
            f |= 0x0080 << leg           # SF_DRIVE_LINK_L / _R
        if (lf & 0x0210) != 0:           # CAN.SUM_FAULT
            f |= 0x0200 << leg           # SF_DRIVE_FAULT_L / _R
        leg += 1
    return f
# ---- end i13 read_fold --------------------------------------------------------------------
# ---- i13: can_tick, the CAN master's tick in one call (10.13) ------------------------------
@micropython.viper
def can_tick(st: ptr32, d: ptr8, rx, io) -> int:
    # firmware/drivers/can_drive.py can_tick_plain step for step: can_drain, can_post and
    # rpdo_pack above written out one after the other, with the bus-state check between the
    # last two, over the state words st (S_* there, as literals here; the post's arguments and
    # the torques are words too: S_RUN 44, S_SYNC 45, S_HBT 46, S_T0 47, S_T1 48, S_STEP 49,
    # S_POSTF 50, S_BL 51, S_ENREQ 42), io = (any, recv, full view of d, bus state).
    # Returns a drive's other frame as can_drain does (> 0: Python dispatches it and calls
    # again), else -1 (the master does not command in this phase), -2 (bus off: nothing
    # packed), -3 (both RPDO1 payloads packed: send them) or -4 - rest (rest: the drives that
    # need CiA 402 sequencing; st[S_STEP] = 1: the next call packs only, and returns -3).
    # Every word read is >= 0 but the torques, sign-extended as (v ^ h) - h.
    if st[49] == 0:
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
        # the receive's backlog test (16 frames in and more waiting), then can_post
        bl = 0
        if n == 16:
            if int(anyf(0)) != 0:
                bl = 1
        st[51] = bl
        run = st[44]
        sync_running = 0
        hb_timeout = 0
        if run != 0:
            sync_running = st[45]
            hb_timeout = st[46]
        en = 0
        if st[42] == 1:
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
        st[50] = acc
        if run == 0:
            return -1
        bsf = io[3]
        if int(bsf()) == 4:                           # pyb.CAN.BUS_OFF
            return -2
    # rpdo_pack, the torques from st[47], st[48]
    h = 1
    h <<= 31
    t0 = (st[47] ^ h) - h
    t1 = (st[48] ^ h) - h
    buf = ptr8(io[4])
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
    if st[49] != 0:
        st[49] = 0
        return -3
    if rest != 0:
        st[49] = 1
        return -4 - rest
    return -3
# ---- end i13 can_tick ---------------------------------------------------------------------
# ---- i13: dmp_pitch, the IMU packet's decode and pitch in one call (10.13) ---------------
@micropython.viper
def dmp_pitch(r: ptr8, mount: int, q: ptr32, nd: ptr32) -> int:
    # firmware/drivers/mpu9250.py dmp_pitch_plain step for step: dmp_quat above, then
    # atan2_mdeg(nd[0], nd[1]) above, written out one after the other.  Returns the pitch in
    # mdeg, or -0x3FFFFFFF (mpu9250.PITCH_BAD: a small int on every port) when the packet
    # fails the checks (q, nd untouched).
    w = ((r[1] << 8) | r[2]) - ((r[1] & 0x80) << 9) + (r[3] >> 7)
    x = ((r[5] << 8) | r[6]) - ((r[5] & 0x80) << 9) + (r[7] >> 7)
    y = ((r[9] << 8) | r[10]) - ((r[9] & 0x80) << 9) + (r[11] >> 7)
    z = ((r[13] << 8) | r[14]) - ((r[13] & 0x80) << 9) + (r[15] >> 7)
    if w > 16900 or w < -16900 or x > 16900 or x < -16900:
        return -0x3FFFFFFF
    if y > 16900 or y < -16900 or z > 16900 or z < -16900:
        return -0x3FFFFFFF
    s = w * w + x * x
    if s > 285212672:
        return -0x3FFFFFFF
    s += y * y
    if s > 285212672:
        return -0x3FFFFFFF
    s += z * z
    if s < 251658240 or s > 285212672:
        return -0x3FFFFFFF
    if mount == 1:
        bw = (w + x - y - z + 1) >> 1
        bx = (x + y - w - z + 1) >> 1
        by = (w - x + y - z + 1) >> 1
        bz = (w + x + y + z + 1) >> 1
        w = bw
        x = bx
        y = by
        z = bz
    q[0] = w
    q[1] = x
    q[2] = y
    q[3] = z
    xx = x * x
    yy = y * y
    ay = (w * y - x * z) << 1
    ax = w * w + xx + yy + z * z - ((xx + yy) << 1)
    nd[0] = ay
    nd[1] = ax
    # atan2_mdeg(ay, ax)
    if ax == 0 and ay == 0:
        return 0
    a = 0
    if ax < 0:
        if ay >= 0:
            t = ay
            ay = 0 - ax
            ax = t
            a = 23040000
        else:
            t = 0 - ay
            ay = ax
            ax = t
            a = -23040000
    m = ax
    if ay > m:
        m = ay
    elif 0 - ay > m:
        m = 0 - ay
    while m >= 0x8000000:
        m >>= 1
        ax >>= 1
        ay >>= 1
    while m < 0x4000000:
        m <<= 1
        ax <<= 1
        ay <<= 1
    tab = ptr32(_ATAN_TAB)
    i = 0
    while i < 18:
        if ay > 0:
            t = ax + (ay >> i)
            ay = ay - (ax >> i)
            a += tab[i]
        else:
            t = ax - (ay >> i)
            ay = ay + (ax >> i)
            a -= tab[i]
        ax = t
        i += 1
    if a >= 0:
        a = (a >> 8) + ((a >> 7) & 1)
    else:
        a = 0 - a
        a = 0 - ((a >> 8) + ((a >> 7) & 1))
    if a <= -180000:
        return 180000
    return a
# ---- end i13 dmp_pitch --------------------------------------------------------------------
# ---- i13 gate_eval (docs/performance.md 10.15) ---------------------------------------------
@micropython.viper
def gate_eval(meas: ptr32, g: ptr32, k: ptr32, tab: ptr32) -> int:
    # firmware/control/knee_gate.py gate_eval_plain step for step: g = the lengths (G_*: thigh,
    # shank, foot, torso CoM, mm), k = the results (K_*: ankle x 0-1, lowest z 2-3, CoM x 4,
    # share 5-6, lift 7-8) and this kernel's scratch from K_SCRATCH = 9: the nine angles whose
    # sines the kinematics use (pitch; per leg thigh, shank and their complements for the
    # cosines), turned into sines in place by knee_gate.sin_q15 over tab (its _SIN table,
    # 0..90 deg, all >= 0).  Signed words are sign-extended as in spline_sample.  Returns the
    # feet-up bits.
    h = 1
    h <<= 31
    pitch = (meas[4] ^ h) - h
    k[9] = pitch
    leg = 0
    while leg < 2:
        at = ((meas[leg] ^ h) - h) - pitch
        ash = at - ((meas[2 + leg] ^ h) - h)
        b = 10 + leg * 4
        k[b] = at
        k[b + 1] = ash
        k[b + 2] = 90000 - at
        k[b + 3] = 90000 - ash
        leg += 1
    j = 9
    while j < 18:
        a = (k[j] ^ h) - h
        a = (a + 180000) % 360000 - 180000
        neg = 0
        if a < 0:
            a = 0 - a
            neg = 1
        if a > 90000:
            a = 180000 - a
        i = a // 1000
        if i >= 90:
            sn = tab[90]
        else:
            s0 = tab[i]
            sn = s0 + (tab[i + 1] - s0) * (a - i * 1000) // 1000
        if neg:
            sn = 0 - sn
        k[j] = sn
        j += 1
    lt = g[0]
    ls = g[1]
    heel = g[2] * 220 // 1000
    toe = g[2] - heel
    com = 678 * ((g[3] * ((k[9] ^ h) - h)) >> 15)
    ax0 = 0
    ax1 = 0
    lz0 = 0
    lz1 = 0
    leg = 0
    while leg < 2:
        b = 10 + leg * 4
        st = (k[b] ^ h) - h
        ss = (k[b + 1] ^ h) - h
        kx = (lt * st) >> 15
        kz = 0 - ((lt * ((k[b + 2] ^ h) - h)) >> 15)
        ax = kx + ((ls * ss) >> 15)
        az = kz - ((ls * ((k[b + 3] ^ h) - h)) >> 15)
        k[leg] = ax
        tz = az + ((toe * ss) >> 15)
        hz = az - ((heel * ss) >> 15)
        lz = hz
        if tz < hz:
            lz = tz
        k[2 + leg] = lz
        if leg == 0:
            ax0 = ax
            lz0 = lz
        else:
            ax1 = ax
            lz1 = lz
        com += 100 * ((lt * 433 // 1000 * st) >> 15)
        com += 61 * (kx + ((ls * 606 // 1000 * ss) >> 15))
        leg += 1
    com_x = com // 1000
    k[4] = com_x
    d = ax0 - ax1
    up = 0
    lift = lz0 - lz1
    k[7] = lift
    if lift >= 5:
        up = 1
    lift = lz1 - lz0
    k[8] = lift
    if lift >= 5:
        up |= 2
    if d >= 80 or d <= -80:
        sh = (com_x - ax1) * 1000 // d
        if sh < 0:
            sh = 0
        elif sh > 1000:
            sh = 1000
        k[5] = sh
        sh = (com_x - ax0) * 1000 // (0 - d)
        if sh < 0:
            sh = 0
        elif sh > 1000:
            sh = 1000
        k[6] = sh
    else:
        k[5] = 500
        k[6] = 500
    return up
# ---- end i13 gate_eval --------------------------------------------------------------------
# ---- i13 stp_poll (docs/performance.md 10.15) ----------------------------------------------
@micropython.viper
def stp_poll(s: ptr32, r: ptr8, bus, q: ptr8) -> int:
    # firmware/drivers/stepper.py poll_plain step for step, with decode_plain, stall_plain and
    # fault_plain written out; the state words (S_*), the registers and every bit are named
    # there.  bus = (cs, write_readinto, RAMP_STAT datagram, DRV_STATUS datagram, r as an
    # object).  S_PENDING and the two S_QF_* words may be -1: sign-extended as in
    # spline_sample.  Returns the lock state, or -1 (R_HOMING).
    h = 1
    h <<= 31
    if s[16] >= 2:
        return -1
    nxt = s[14]
    cs = bus[0]
    cs(0)
    if nxt == 0x35:
        s[14] = 0x6F
        bus[1](bus[2], bus[4])
    else:
        s[14] = 0x35
        bus[1](bus[3], bus[4])
    cs(1)
    s[10] = (s[10] + 1) & 0x3FFFFFFF
    answered = (s[13] ^ h) - h
    s[13] = nxt
    o = 0
    qf = 18
    if answered == 0x6F:
        o = 5
        qf = 19
    quiet = 0
    if ((answered == 0x35 or answered == 0x6F) and s[1] == (s[qf] ^ h) - h and r[0] == q[o]
            and r[1] == q[o + 1] and r[2] == q[o + 2] and r[3] == q[o + 3] and r[4] == q[o + 4]):
        s[3] = r[0]
    else:
        # the decode (decode_plain)
        stall = 0
        st = r[0]
        allzero = 0
        bad = 0
        if st == 0xFF or st == 0:
            if st == 0xFF and r[1] == 0xFF and r[2] == 0xFF and r[3] == 0xFF and r[4] == 0xFF:
                bad = 1
            if st == 0 and r[1] == 0 and r[2] == 0 and r[3] == 0 and r[4] == 0:
                allzero = 1
                if answered == 0x6F:
                    bad = 1
        if bad:
            s[11] = (s[11] + 1) & 0x3FFFFFFF
            if s[12] < 1000:
                s[12] = s[12] + 1
            if s[12] >= 2:
                s[1] = s[1] | 0x100
                s[2] = s[2] | 0x100
        else:
            f = s[1]
            if allzero == 0:
                s[12] = 0
                f &= ~0x100
            s[3] = st
            f = (f & ~3) | (st & 3)
            quiet = 1 - allzero
            if answered == 0x35:
                s[1] = f
                s[2] = s[2] | f
                rs = (r[3] << 8) | r[4]
                s[4] = rs
                if rs & 0x40:
                    stall = 1
                    quiet = 0
            elif answered == 0x6F:
                hi = r[1]
                s[5] = hi
                s[6] = r[2] & 0x1F
                s[7] = ((r[3] & 0x03) << 8) | r[4]
                f = (f & ~0x7C) | ((hi & 0x1E) << 1)
                if hi & 0x60:
                    f |= 0x40
                s[1] = f
                s[2] = s[2] | f
                if hi & 1:
                    quiet = 0
                    if s[0] == 1 or s[0] == 3:
                        stall = 1
            else:
                s[1] = f
                s[2] = s[2] | f
        if stall:
            # stall_plain
            if s[16] == 1:
                s[16] = 2
            elif s[16] == 0 and (s[0] == 1 or s[0] == 3):
                s[22] = s[22] + 1
                s[1] = s[1] | 0x80
                s[2] = s[2] | 0x80
                s[20] = 0
                s[16] = 0
                if s[0] != 4:
                    s[0] = 4
                    s[23] = s[23] + 1
        if answered == 0x35 or answered == 0x6F:
            if quiet:
                q[o] = r[0]
                q[o + 1] = r[1]
                q[o + 2] = r[2]
                q[o + 3] = r[3]
                q[o + 4] = r[4]
                s[qf] = s[1]
            else:
                s[18] = -1
                s[19] = -1
        else:
            s[18] = -1
            s[19] = -1
    ls = s[0]
    fault = 0
    if s[1] & 0x137:
        fault = 1
    elif ls & 1:
        m = s[8] + 1
        s[8] = m
        if s[15] > 0:
            s[15] = s[15] - 1
        elif (s[3] & 0x20) and s[12] == 0:
            if s[16] == 1:
                s[1] = s[1] | 0x800
                s[2] = s[2] | 0x800
                fault = 1
            else:
                if ls == 1:
                    ls = 2
                else:
                    ls = 0
                s[0] = ls
                s[9] = m
                return ls
        if fault == 0:
            limit = s[17]
            if s[16] == 1:
                limit = limit + limit
            if m > limit:
                s[21] = s[21] + 1
                s[1] = s[1] | 0x200
                s[2] = s[2] | 0x200
                fault = 1
    if fault:
        # fault_plain
        s[20] = 0
        s[16] = 0
        if s[0] != 4:
            s[0] = 4
            s[23] = s[23] + 1
        return s[0]
    return ls
# ---- end i13 stp_poll ---------------------------------------------------------------------
# ---- i13 imu_poll (docs/performance.md 10.15) ----------------------------------------------
@micropython.viper
def imu_poll(s: ptr32, r3: ptr8, bus, rp) -> int:
    # firmware/drivers/mpu9250.py poll_plain step for step, no_packet_plain written out; the
    # state words (S_*), bus = (cs, write_readinto, count command, r3, burst command, rp,
    # dmp_pitch, quat, nd, register command, register reply) and the bits are named there
    # (STALE_MS 50, _AGE_CAP 0x3FFFFFF, F_STALE 8, F_OVERFLOW 0x10, F_CORRUPT 0x20,
    # F_MISALIGNED 0x40, _EVENTS 0x70, PITCH_BAD -(2**30 - 1)).  Every word is >= 0 but the
    # pitch, which is only written.  Returns 1, 0, -1 (R_RESET_DONE) or -2 (R_RESET).
    nopk = 0
    if s[1] == 0:
        nopk = 1
    elif s[2] > 0:
        rl = s[2] - s[3]
        s[2] = rl
        if rl <= 0:
            return -1
        nopk = 1
    if nopk == 0:
        cs = bus[0]
        wr = bus[1]
        cs(0)
        wr(bus[2], bus[3])
        cs(1)
        n = ((r3[1] & 0x1F) << 8) | r3[2]
        s[4] = n
        if n > 512:
            t = ptr8(bus[9])
            t[0] = 0xBA
            t[1] = 0
            cs(0)
            wr(bus[9], bus[10])
            cs(1)
            r2 = ptr8(bus[10])
            if r2[1] & 0x10:
                s[8] = s[8] + 1
                s[0] = s[0] | 0x10
                return -2
        if n < 28:
            nopk = 1
        elif n % 28:
            s[10] = s[10] + 1
            s[0] = s[0] | 0x40
            return -2
    if nopk:
        a = s[7]
        if a < 0x3FFFFFF:
            a += s[3]
            s[7] = a
        if a > 50:
            s[0] = s[0] | 8
        return 0
    cs(0)
    wr(bus[4], bus[5])
    cs(1)
    p = int(bus[6](bus[5], s[12], bus[7], bus[8]))
    if p == -1073741823:
        s[9] = s[9] + 1
        s[0] = s[0] | 0x20
        return -2
    s[5] = p
    s[6] = s[6] + 1
    s[7] = 0
    s[0] = s[0] & ~0x78
    return 1
# ---- end i13 imu_poll ---------------------------------------------------------------------
"""

parity_even = None    # viper kernels, or None where the runtime has no native emitter
counts_mdeg = None
spline_sample = None
pd_torque = None
can_drain = None
can_post = None
rpdo_pack = None
dmp_quat = None
pack_record = None
atan2_mdeg = None
sup_pre = None
sup_post = None
enc_read = None
sd_put = None       # i13log (10.11)
read_fold = None    # 10.13
can_tick = None
dmp_pitch = None
gate_eval = None    # 10.15
stp_poll = None
imu_poll = None

if HAVE_VIPER:
    try:
        # A board build that froze the kernels as native code (host_tools/fw.py generates the
        # module from the source below; docs/deploy.md): their code is in flash, not heap.
        from firmware import kernels_native as _frozen
        _ns = _frozen.__dict__
    except ImportError:
        from array import array

        from firmware.fixed import ATAN_TAB

        _ns = {"_ATAN_TAB": array("i", ATAN_TAB)}   # the one CORDIC table, as a buffer for ptr32
        exec(_VIPER_SOURCE, _ns)
    parity_even = _ns["parity_even"]
    counts_mdeg = _ns["counts_mdeg"]
    spline_sample = _ns["spline_sample"]
    pd_torque = _ns["pd_torque"]
    can_drain = _ns["can_drain"]
    can_post = _ns["can_post"]
    rpdo_pack = _ns["rpdo_pack"]
    dmp_quat = _ns["dmp_quat"]
    pack_record = _ns["pack_record"]
    atan2_mdeg = _ns["atan2_mdeg"]
    sup_pre = _ns["sup_pre"]
    sup_post = _ns["sup_post"]
    enc_read = _ns["enc_read"]
    sd_put = _ns["sd_put"]          # i13log (10.11)
    read_fold = _ns["read_fold"]
    can_tick = _ns["can_tick"]
    dmp_pitch = _ns["dmp_pitch"]
    gate_eval = _ns["gate_eval"]
    stp_poll = _ns["stp_poll"]
    imu_poll = _ns["imu_poll"]
    _ns = None
