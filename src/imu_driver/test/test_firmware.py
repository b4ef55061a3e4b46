"""Firmware modules under CPython: register maths, driver sequence, sampling state machine, SD format."""
import pytest

from imu_driver.firmware import marcha_codec as codec
from imu_driver.firmware import mpu6050, sampler

try:
    from .firmware_fixtures import RegisterFileI2C
except ImportError:
    from firmware_fixtures import RegisterFileI2C


def test_default_configuration_registers():
    regs = dict(mpu6050.config_registers(8, 1000, 100))
    assert regs[mpu6050.REG_PWR_MGMT_1] == 0x01            # awake, PLL clock
    assert regs[mpu6050.REG_ACCEL_CONFIG] == 0x10          # AFS_SEL=2: ±8 g
    assert regs[mpu6050.REG_GYRO_CONFIG] == 0x10           # FS_SEL=2: ±1000 °/s
    assert regs[mpu6050.REG_CONFIG] == 3                   # 42 Hz gyro bandwidth < 50 Hz Nyquist
    assert regs[mpu6050.REG_SMPLRT_DIV] == 0               # 1 kHz internal rate
    # The wake-up write comes first: a sleeping MPU-6050 ignores the other settings' effect.
    assert mpu6050.config_registers(8, 1000, 100)[0][0] == mpu6050.REG_PWR_MGMT_1


@pytest.mark.parametrize("rate,cfg", [(100, 3), (200, 2), (500, 1), (50, 4), (1000, 1)])
def test_dlpf_below_nyquist(rate, cfg):
    assert mpu6050.dlpf_for_rate(rate) == cfg
    assert mpu6050.DLPF_BANDWIDTH_HZ[cfg][1] < rate / 2


def test_sample_rate_divider_maths():
    assert mpu6050.smplrt_div(1000, 3) == 0
    assert mpu6050.smplrt_div(100, 3) == 9        # 1 kHz / (1 + 9)
    assert mpu6050.smplrt_div(1000, 0) == 7       # 8 kHz gyro rate without DLPF
    with pytest.raises(ValueError):
        mpu6050.smplrt_div(3, 3)                  # not an integer divider


def test_driver_configures_and_reads_back():
    i2c = RegisterFileI2C()
    imu = mpu6050.Mpu6050(i2c)
    assert imu.configure(8, 1000, 100) == 3
    assert i2c.regs[0x6B] == 0x01 and i2c.regs[0x1C] == 0x10 and i2c.regs[0x1B] == 0x10
    i2c.set_sample(4096, -2, -32768, 33, 0, -1)
    assert imu.read() == (4096, -2, -32768, 33, 0, -1)


def test_driver_rejects_wrong_sensor():
    with pytest.raises(OSError, match="WHO_AM_I"):
        mpu6050.Mpu6050(RegisterFileI2C(who_am_i=0x12)).configure(8, 1000, 100)


def test_sd_line_thesis_format():
    line = mpu6050.sd_line((4096, 0, -4096, 328, 0, -33), 8, 1000)
    assert line.startswith("\n")
    fields = [float(v) for v in line[1:].split("\t")]
    assert fields == pytest.approx([9.8, 0.0, -9.8, 10.0, 0.0, -33 / 32.8], abs=1e-3)


class Bus:
    def __init__(self):
        self.frames = []
        self.fail = 0

    def send(self, can_id, payload):
        if self.fail:
            self.fail -= 1
            raise OSError(116)
        self.frames.append(codec.decode(can_id, payload))


def kinds(frames, kind):
    return [f for f in frames if f[0] == kind]


def test_master_sends_sync_then_samples():
    i2c, bus = RegisterFileI2C(), Bus()
    s = sampler.Sampler(1, mpu6050.Mpu6050(i2c), bus.send, sync_master=True)
    s.start(0)
    assert s.state == sampler.STATE_RUN
    cfg = kinds(bus.frames, codec.KIND_CONFIG)[0]
    assert cfg[3:6] == (8, 1000, 100) and cfg[7] & codec.CFG_SYNC_MASTER
    i2c.set_sample(1, 2, 3, 4, 5, 6)
    for t in range(3):
        s.timer_event()
        s.service(t * 10)
    syncs = kinds(bus.frames, codec.KIND_SYNC)
    assert [f[2] for f in syncs] == [0, 1, 2]
    acc, gyr = kinds(bus.frames, codec.KIND_ACCEL), kinds(bus.frames, codec.KIND_GYRO)
    assert [f[2] for f in acc] == [0, 1, 2] and acc[0][3:] == (1, 2, 3) and gyr[0][3:] == (4, 5, 6)
    # Each sample's SYNC precedes its data frames.
    order = [f[0] for f in bus.frames if f[0] in (codec.KIND_SYNC, codec.KIND_ACCEL, codec.KIND_GYRO)]
    assert order[:3] == [codec.KIND_SYNC, codec.KIND_ACCEL, codec.KIND_GYRO]


def test_follower_samples_on_sync_counter_and_counts_overruns():
    i2c, bus = RegisterFileI2C(), Bus()
    s = sampler.Sampler(3, mpu6050.Mpu6050(i2c), bus.send)
    s.start(0)
    s.sync_event(70000)
    s.service(5)
    s.sync_event(70001)
    s.sync_event(70002)          # served too late: one SYNC lost
    s.service(30)
    assert [f[2] for f in kinds(bus.frames, codec.KIND_ACCEL)] == [70000 & 0xFFFF, 70002 & 0xFFFF]
    assert kinds(bus.frames, codec.KIND_SYNC) == []          # followers never send SYNC
    assert s.overruns == 1
    s.service(1010)
    st = kinds(bus.frames, codec.KIND_STATUS)[-1]
    assert st[6] & codec.ST_OVERRUN and st[6] & codec.ST_SYNC_SEEN and st[6] & codec.ST_IMU_OK


def test_free_running_board_samples_on_its_own_timer_without_sync():
    i2c, bus = RegisterFileI2C(), Bus()
    s = sampler.Sampler(4, mpu6050.Mpu6050(i2c), bus.send, sync_master=True, free_running=True)
    s.start(0)
    s.counter = 0xFFFE                            # its own counter: seq wraps at 16 bits
    for t in range(3):
        s.timer_event()
        s.service(t * 10)
    assert kinds(bus.frames, codec.KIND_SYNC) == []          # no SYNC even if configured master
    assert [f[2] for f in kinds(bus.frames, codec.KIND_ACCEL)] == [0xFFFE, 0xFFFF, 0]
    cfg = kinds(bus.frames, codec.KIND_CONFIG)[0][7]
    assert cfg & codec.CFG_FREE_RUNNING and not cfg & codec.CFG_SYNC_MASTER
    s.service(1010)
    assert kinds(bus.frames, codec.KIND_STATUS)[-1][6] & codec.ST_SYNC_SEEN   # its clock runs


def test_i2c_and_can_errors_are_counted_and_sampling_goes_on():
    i2c, bus = RegisterFileI2C(), Bus()
    s = sampler.Sampler(2, mpu6050.Mpu6050(i2c), bus.send)
    s.start(0)
    i2c.fail_reads = 1
    s.sync_event(1)
    s.service(10)
    bus.fail = 1                      # accel frame not queued
    s.sync_event(2)
    s.service(20)
    s.sync_event(3)
    s.service(30)
    assert s.i2c_errors == 1 and s.can_errors == 1
    assert [f[2] for f in kinds(bus.frames, codec.KIND_GYRO)] == [2, 3]
    assert [f[2] for f in kinds(bus.frames, codec.KIND_ACCEL)] == [3]
    s.service(1010)
    st = kinds(bus.frames, codec.KIND_STATUS)[-1]
    assert st[8:] == (1, 1)


def test_sensor_absent_at_boot_is_retried():
    i2c, bus = RegisterFileI2C(address=0x69), Bus()     # wrong address: no ACK
    s = sampler.Sampler(2, mpu6050.Mpu6050(i2c), bus.send)
    s.start(0)
    assert s.state == sampler.STATE_INIT and s.i2c_errors == 1
    s.sync_event(1)
    s.service(10)
    assert kinds(bus.frames, codec.KIND_ACCEL) == []
    assert not kinds(bus.frames, codec.KIND_CONFIG)[0][7] & codec.CFG_IMU_PRESENT
    i2c.address = 0x68                                   # sensor reconnected
    s.service(1500)
    assert s.state == sampler.STATE_RUN
    s.sync_event(2)
    s.service(1510)
    assert [f[2] for f in kinds(bus.frames, codec.KIND_ACCEL)] == [2]


class SdFile:
    def __init__(self):
        self.text = ""

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_sd_logging_batches_thesis_lines():
    i2c, bus, sd = RegisterFileI2C(), Bus(), SdFile()
    s = sampler.Sampler(1, mpu6050.Mpu6050(i2c), bus.send, sync_master=True, sd=sd)
    s.start(0)
    i2c.set_sample(4096, 0, 0, 0, 0, 328)
    for t in range(sampler.SD_FLUSH_LINES + 3):
        s.timer_event()
        s.service(t)
    lines = sd.text.split("\n")
    assert lines[0] == "" and len(lines) == sampler.SD_FLUSH_LINES + 1
    s.flush_sd()
    lines = sd.text.split("\n")
    assert len(lines) == sampler.SD_FLUSH_LINES + 4
    assert [float(v) for v in lines[1].split("\t")] == pytest.approx([9.8, 0, 0, 0, 0, 10.0])
