# A RAM block device speaking MicroPython's block-device protocol (os.AbstractBlockDev):
# readblocks(block_num, buf[, offset]), writeblocks(block_num, buf[, offset]), ioctl(op, arg).
# Runs under CPython and MicroPython, so firmware tests and the bench can share it.
#
# Power-cut simulation: set `write_budget` to k >= 0 and the device stores only the next k bytes
# written (in address order within each writeblocks call), then raises OSError(EIO) and behaves
# as dead for writes until `write_budget` is set back to -1 (unlimited).  Reads keep working, so
# a "rebooted" reader sees exactly the torn image.

EIO = 5


class RamBlockDev:
    def __init__(self, nblocks, block_size=512, fill=0xFF):
        self.block_size = block_size
        self.nblocks = nblocks
        self.data = bytearray(nblocks * block_size)
        if fill:  # 0xFF by default: like erased flash (bytearray * int is CPython-only)
            for i in range(len(self.data)):
                self.data[i] = fill
        self.write_budget = -1
        self.reads = 0
        self.writes = 0
        self.bytes_written = 0

    def _span(self, block_num, buf, offset):
        start = block_num * self.block_size + offset
        if block_num < 0 or offset < 0 or start + len(buf) > len(self.data):
            raise OSError(EIO)
        return start

    def readblocks(self, block_num, buf, offset=0):
        start = self._span(block_num, buf, offset)
        n = len(buf)
        buf[0:n] = self.data[start:start + n]
        self.reads += 1
        return 0

    def writeblocks(self, block_num, buf, offset=0):
        start = self._span(block_num, buf, offset)
        n = len(buf)
        self.writes += 1
        if self.write_budget >= 0 and n > self.write_budget:
            k = self.write_budget
            self.data[start:start + k] = buf[0:k]
            self.bytes_written += k
            self.write_budget = 0
            raise OSError(EIO)  # power lost part way through
        self.data[start:start + n] = buf
        self.bytes_written += n
        if self.write_budget >= 0:
            self.write_budget -= n
        return 0

    def ioctl(self, op, arg):
        if op == 4:  # block count
            return self.nblocks
        if op == 5:  # block size
            return self.block_size
        if op == 6:  # erase block: no-op success for a RAM device
            return 0
        return 0  # 1 init, 2 deinit, 3 sync

    def corrupt(self, byte_index, xor=0x01):
        """Flip bits of one stored byte (a damaged medium, not a torn write)."""
        self.data[byte_index] ^= xor
