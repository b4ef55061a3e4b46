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
        for seg, i2c, _s in boards:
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


# Real time on a shared host: a CPU stall of the rig's sending thread can break one run; a
# drifting deadline fails every run.
@pytest.mark.flaky(reruns=2)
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


def test_free_running_boards_keep_their_own_clock_and_sample_their_own_instants():
    src = synthetic_source(SEGS, 100.0, 1.2)
    ppm = {"pelvis": -400.0, "thigh_r": 600.0}
    rig = SimulatedRig(src, {"pelvis": 1, "thigh_r": 2}, channel=f"r-{uuid.uuid4().hex[:8]}", start_delay_s=0.1,
                       sync=False, board_clock_ppm=ppm, seed=3)
    assert rig.board_period_s["thigh_r"] == pytest.approx(0.01 * (1 + 600e-6), rel=1e-12)
    frames = _capture(rig, 1.6)
    assert not [f for _, f in frames if f[0] == codec.KIND_SYNC]          # free-running: no SYNC
    configs = [f for _, f in frames if f[0] == codec.KIND_CONFIG]
    assert configs and all(f[7] & codec.CFG_FREE_RUNNING and not f[7] & codec.CFG_SYNC_MASTER for f in configs)
    starts = rig.board_counter_start
    assert starts["pelvis"] != starts["thigh_r"] and 0 < rig.board_phase_s["thigh_r"] < 0.01
    for seg, board in (("pelvis", 1), ("thigh_r", 2)):
        gyro = [f for _, f in frames if f[0] == codec.KIND_GYRO and f[1] == board]
        k = np.array([(f[2] - starts[seg]) & 0xFFFF for f in gyro])
        assert list(k) == list(range(120))
        # The synthetic gyro x is sin(2π·t) of the true sample time: the board sampled the motion
        # at its own instants t0 + phase + k·period (1000 °/s range: 32.8 counts per °/s).
        t = rig.sample_time(seg, k) - rig.t0_s
        gx = np.radians(np.array([f[3] for f in gyro]) / 32.8)
        inside = t <= 1.19                   # the source ends at 1.19 s (the rig holds its last sample)
        assert np.max(np.abs(gx - np.sin(2 * np.pi * t))[inside]) < 2e-3
    # Different crystals and phases: the two boards' instants are not the same.
    assert abs(rig.sample_time("thigh_r", 100) - rig.sample_time("pelvis", 100)) > 1e-4


def test_board_clock_ppm_is_validated():
    src = synthetic_source(SEGS, 100.0, 0.1)
    with pytest.raises(ValueError, match="without a board"):
        SimulatedRig(src, {"pelvis": 1, "thigh_r": 2}, sync=False, board_clock_ppm={"foot_l": 10.0})
    with pytest.raises(ValueError, match="1000 ppm"):
        SimulatedRig(src, {"pelvis": 1, "thigh_r": 2}, sync=False, board_clock_ppm={"pelvis": 5000.0})
