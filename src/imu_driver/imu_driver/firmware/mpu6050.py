"""MPU-6050 over I2C: register maths and a small driver (MicroPython and CPython).

The driver talks to any object with the ``pyb.I2C`` memory API
(``mem_write(data, addr, memaddr)``, ``mem_read(buf, addr, memaddr)``), so the
register sequence is tested under CPython against a register-file stand-in.
No f-strings, no typing: this file is copied to the Pyboard as is.
"""
import struct

ADDRESS = 0x68           # AD0 low (GY-521 default)
REG_SMPLRT_DIV = 0x19
REG_CONFIG = 0x1A        # DLPF_CFG in bits 0-2
REG_GYRO_CONFIG = 0x1B   # FS_SEL in bits 3-4
REG_ACCEL_CONFIG = 0x1C  # AFS_SEL in bits 3-4
REG_ACCEL_XOUT_H = 0x3B  # 14 bytes: accel xyz, temperature, gyro xyz, big-endian
REG_PWR_MGMT_1 = 0x6B
REG_WHO_AM_I = 0x75
WHO_AM_I_VALUE = 0x68

PWR_WAKE_PLL_X = 0x01    # SLEEP=0, clock from the X gyro PLL (datasheet: better than the 8 MHz RC)

# Sensitivities per full-scale setting (datasheet, register map rev 4.2).
ACCEL_LSB_PER_G = {2: 16384, 4: 8192, 8: 4096, 16: 2048}
GYRO_LSB_PER_DPS = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
ACCEL_CODE = {2: 0, 4: 1, 8: 2, 16: 3}
GYRO_CODE = {250: 0, 500: 1, 1000: 2, 2000: 3}

# DLPF_CFG -> (accel bandwidth Hz, gyro bandwidth Hz); cfg 0 and 7 run the gyro at 8 kHz.
DLPF_BANDWIDTH_HZ = ((260, 256), (184, 188), (94, 98), (44, 42), (21, 20), (10, 10), (5, 5))

# DLPF_CFG -> (accel delay ms, gyro delay ms), register map rev 4.2, CONFIG register.
DLPF_DELAY_MS = ((0.0, 0.98), (2.0, 1.9), (3.0, 2.8), (4.9, 4.8), (8.5, 8.3), (13.8, 13.4), (19.0, 18.6))

# Internal output rate: 1 kHz (DLPF on, divider 0). The board reads the newest
# registers when SYNC arrives, so a sample is 0-1 ms old at read time.
INTERNAL_RATE_HZ = 1000
SD_GRAVITY = 9.8         # the thesis's SD format scales g with 9.8 (kept for compatibility)


def dlpf_for_rate(rate_hz):
    """The widest DLPF setting whose gyro bandwidth is below half the streaming rate."""
    for cfg in range(1, 7):
        if DLPF_BANDWIDTH_HZ[cfg][1] < rate_hz / 2:
            return cfg
    return 6


def smplrt_div(internal_rate_hz, dlpf_cfg):
    """SMPLRT_DIV for ``internal_rate_hz``: rate = gyro output rate / (1 + div)."""
    gyro_rate = 8000 if dlpf_cfg in (0, 7) else 1000
    div = gyro_rate // internal_rate_hz - 1
    if div < 0 or div > 255 or gyro_rate % internal_rate_hz:
        raise ValueError("internal rate " + str(internal_rate_hz) + " Hz not reachable")
    return div


def config_registers(accel_range_g, gyro_range_dps, rate_hz):
    """The (register, value) writes that configure the sensor, in order."""
    if accel_range_g not in ACCEL_CODE or gyro_range_dps not in GYRO_CODE:
        raise ValueError("unsupported full-scale range")
    dlpf = dlpf_for_rate(rate_hz)
    return ((REG_PWR_MGMT_1, PWR_WAKE_PLL_X),
            (REG_CONFIG, dlpf),
            (REG_SMPLRT_DIV, smplrt_div(INTERNAL_RATE_HZ, dlpf)),
            (REG_GYRO_CONFIG, GYRO_CODE[gyro_range_dps] << 3),
            (REG_ACCEL_CONFIG, ACCEL_CODE[accel_range_g] << 3))


def parse_burst(buf):
    """14-byte burst from ACCEL_XOUT_H -> (ax, ay, az, gx, gy, gz) int16 counts."""
    ax, ay, az, _temp, gx, gy, gz = struct.unpack(">hhhhhhh", buf)
    return ax, ay, az, gx, gy, gz


def sd_line(counts, accel_range_g, gyro_range_dps):
    """One data.txt line in the thesis's format: '\\n' then tab-separated
    AX AY AZ (m/s², g taken as 9.8) GX GY GZ (deg/s). The file's first line is empty.
    Fixed decimals (finer than one count) so the board's single-precision floats and
    CPython print the same text."""
    a = SD_GRAVITY / ACCEL_LSB_PER_G[accel_range_g]
    g = 1.0 / GYRO_LSB_PER_DPS[gyro_range_dps]
    return "\n%.4f\t%.4f\t%.4f\t%.3f\t%.3f\t%.3f" % (counts[0] * a, counts[1] * a, counts[2] * a,
                                                      counts[3] * g, counts[4] * g, counts[5] * g)


class Mpu6050:
    """Minimal driver. Every I2C failure surfaces as OSError (the caller counts it)."""

    def __init__(self, i2c, address=ADDRESS, timeout_ms=10):
        self.i2c = i2c
        self.address = address
        self.timeout_ms = timeout_ms
        self._buf = bytearray(14)   # preallocated: no allocation per sample on the board
        self._one = bytearray(1)

    def configure(self, accel_range_g, gyro_range_dps, rate_hz):
        """Wake the sensor, check WHO_AM_I, set DLPF, divider and ranges; read them back."""
        self.i2c.mem_read(self._one, self.address, REG_WHO_AM_I, timeout=self.timeout_ms)
        if self._one[0] & 0x7E != WHO_AM_I_VALUE & 0x7E:
            raise OSError("MPU-6050 WHO_AM_I mismatch: " + hex(self._one[0]))
        for reg, value in config_registers(accel_range_g, gyro_range_dps, rate_hz):
            self.i2c.mem_write(value, self.address, reg, timeout=self.timeout_ms)
        for reg, value in config_registers(accel_range_g, gyro_range_dps, rate_hz):
            self.i2c.mem_read(self._one, self.address, reg, timeout=self.timeout_ms)
            if self._one[0] != value:
                raise OSError("MPU-6050 register " + hex(reg) + " read back " + hex(self._one[0]))
        return dlpf_for_rate(rate_hz)

    def read(self):
        """(ax, ay, az, gx, gy, gz) raw counts."""
        self.i2c.mem_read(self._buf, self.address, REG_ACCEL_XOUT_H, timeout=self.timeout_ms)
        return parse_burst(self._buf)
