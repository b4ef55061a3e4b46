"""SimulatedRig (no ROS): the frames are the firmware's frames, paced on absolute deadlines."""
import time
import uuid

import numpy as np
import pytest

from imu_driver import canbus
from imu_driver.firmware import marcha_codec as codec
from imu_driver.firmware import mpu6050, sampler
from imu_driver.simulated_rig import SimulatedRig, synthetic_source

try:
    from .firmware_fixtures import RegisterFileI2C
except ImportError:
    from firmware_fixtures import RegisterFileI2C

SEGS = ("pelvis", "thigh_r")


def _capture(rig, seconds):
    rx = canbus.open_bus("virtual", rig.channel)
    frames = []
    try:
        rig.start()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = rx.recv(0.05)
            if m is not None:
                frames.append((m.timestamp, codec.decode(m.arbitration_id, bytes(m.data))))
    finally:
        rig.stop()
        rx.shutdown()
    return frames


def _firmware_frames(source, n):
    """What two real boards running sampler.Sampler send for the same sensor readings."""
    out = []
    boards = []
    for i, seg in enumerate(SEGS):
        i2c = RegisterFileI2C()
        s = sampler.Sampler(i + 1, mpu6050.Mpu6050(i2c), lambda cid, p: out.append(codec.decode(cid, p)),
                            sync_master=(i == 0))
        s.start(0)
        boards.append((seg, i2c, s))
    for k in range(n):
        for seg, i2c, s in boards:
            a, g = source.accel_counts[seg][k], source.gyro_counts[seg][k]
            i2c.set_sample(*(int(v) for v in a), *(int(v) for v in g))
        boards[0][2].timer_event()
        boards[0][2].service(k * 10 + 1)
        boards[1][2].sync_event(k)
        boards[1][2].service(k * 10 + 1)
    return out


def test_rig_frames_equal_firmware_frames():
    src = synthetic_source(SEGS, 100.0, 1.0)
    rig = SimulatedRig(src, {"pelvis": 1, "thigh_r": 2}, channel=f"r-{uuid.uuid4().hex[:8]}", start_delay_s=0.1)
    frames = [f for _, f in _capture(rig, 1.5)]
    fw = _firmware_frames(src, 100)
    data_kinds = (codec.KIND_SYNC, codec.KIND_ACCEL, codec.KIND_GYRO)
    rig_data = [f for f in frames if f[0] in data_kinds]
    fw_data = [f for f in fw if f[0] in data_kinds]
    # Same sample frames; the bus orders them by id (arbitration), the firmware per board.
    key = lambda f: (f[2], f[0], f[1])   # noqa: E731 - (seq, kind, board)
    assert sorted(rig_data, key=key) == sorted(fw_data, key=key)
    assert len(rig_data) == 100 * 5
    # Housekeeping carries the same content (timing staggered per board on the rig).
    for kind in (codec.KIND_CONFIG, codec.KIND_STATUS):
        rig_k = {f[1]: f[2:7] for f in frames if f[0] == kind}
        fw_k = {f[1]: f[2:7] for f in fw if f[0] == kind}
        assert rig_k.keys() == {1, 2} and (kind == codec.KIND_STATUS or rig_k == fw_k)
    # Boot: CONFIG and STATUS of every board before the first SYNC.
    first_sync = next(i for i, f in enumerate(frames) if f[0] == codec.KIND_SYNC)
    assert {(f[0], f[1]) for f in frames[:first_sync]} == {(k, b) for k in (6, 7) for b in (1, 2)}


def test_deadlines_are_absolute_and_real_time_factor_scales_them():
    for rtf, period in ((1.0, 0.01), (2.0, 0.005)):
        src = synthetic_source(SEGS, 100.0, 1.5)
        rig = SimulatedRig(src, {"pelvis": 1, "thigh_r": 2}, channel=f"r-{uuid.uuid4().hex[:8]}",
                           real_time_factor=rtf, start_delay_s=0.1)
        frames = _capture(rig, 1.5 / rtf + 0.4)
        sync = np.array([(f[2], t) for t, f in frames if f[0] == codec.KIND_SYNC])
        assert len(sync) == 150
        late = sync[:, 1] - (rig.t0_s + sync[:, 0] * period)
        assert np.median(late) < 2e-3 and np.percentile(late, 90) < 10e-3    # no accumulated drift
        slope = np.polyfit(sync[:, 0], sync[:, 1], 1)[0]
        assert slope == pytest.approx(period, rel=2e-3)


def test_silent_master_stops_every_board_and_faults_are_exact():
    src = synthetic_source(SEGS, 100.0, 2.0)
    rig = SimulatedRig(src, {"pelvis": 1, "thigh_r": 2}, channel=f"r-{uuid.uuid4().hex[:8]}", start_delay_s=0.1)
    rig.inject("skip", "thigh_r", 2)
    rig.inject("duplicate", "pelvis", 1)
    rx = canbus.open_bus("virtual", rig.channel)
    got = []
    try:
        rig.start()
        time.sleep(0.6)
        rig.silence("pelvis", 0.5)
        end = time.monotonic() + 1.8
        while time.monotonic() < end:
            m = rx.recv(0.05)
            if m is not None:
                got.append(codec.decode(m.arbitration_id, bytes(m.data)))
    finally:
        rig.stop()
        while True:
            m = rx.recv(0)
            if m is None:
                break
            got.insert(0, codec.decode(m.arbitration_id, bytes(m.data)))
        rx.shutdown()
    thigh_acc = sorted(f[2] for f in got if f[0] == codec.KIND_ACCEL and f[1] == 2)
    pelvis_acc = [f[2] for f in got if f[0] == codec.KIND_ACCEL and f[1] == 1]
    assert 0 not in thigh_acc and 1 not in thigh_acc and 2 in thigh_acc          # 'skip' x2 on samples 0, 1
    assert pelvis_acc.count(0) == 2                                              # 'duplicate' on sample 0
    syncs = sorted(f[2] for f in got if f[0] == codec.KIND_SYNC)
    gap = max(np.diff(syncs))
    assert 45 <= gap <= 56                           # ~0.5 s without SYNC...
    missing = set(range(syncs[0], syncs[-1])) - set(syncs)
    assert missing and not missing & set(thigh_acc)  # ...and the follower did not sample then
