# The deterministic pseudo-random generator of the kernel test cases (test_kernels.py and the
# *_cases.py modules that the emulated boards run too): the same values on every runtime, every
# intermediate within 31 bits.
class Lcg:
    def __init__(self, seed):
        self.s = seed

    def u16(self):
        self.s = (self.s * 1103515245 + 12345) & 0x7FFFFFFF
        return self.s >> 15

    def below(self, n):
        return ((self.u16() << 15) | (self.u16() & 0x7FFF)) % n

    def span(self, lo, hi):
        return lo + self.below(hi - lo + 1)

    def i32(self):
        v = (self.u16() << 16) | self.u16()
        return v - 0x100000000 if v & 0x80000000 else v
