"""A register-file MPU-6050 on an I2C-like object (the pyb.I2C memory API), for the firmware tests.

It is hardware emulation, not a mock of the code under test: it stores what is
written and returns burst reads in the sensor's big-endian layout.
"""
import struct


class RegisterFileI2C:
    def __init__(self, address=0x68, who_am_i=0x68):
        self.address = address
        self.regs = bytearray(128)
        self.regs[0x75] = who_am_i
        self.regs[0x6B] = 0x40          # power-on: SLEEP
        self.writes = []
        self.fail_reads = 0             # next N reads raise OSError (bus glitch)

    def set_sample(self, ax, ay, az, gx, gy, gz, temp=0):
        self.regs[0x3B:0x3B + 14] = struct.pack(">hhhhhhh", ax, ay, az, temp, gx, gy, gz)

    def mem_write(self, data, addr, memaddr, timeout=5000, addr_size=8):
        if addr != self.address:
            raise OSError(19)           # ENODEV: no ACK
        b = bytes([data]) if isinstance(data, int) else bytes(data)
        self.writes.append((memaddr, b[0]))
        self.regs[memaddr:memaddr + len(b)] = b

    def mem_read(self, buf, addr, memaddr, timeout=5000, addr_size=8):
        if addr != self.address:
            raise OSError(19)
        if self.fail_reads:
            self.fail_reads -= 1
            raise OSError(110)          # ETIMEDOUT
        buf[:] = self.regs[memaddr:memaddr + len(buf)]
        return buf
