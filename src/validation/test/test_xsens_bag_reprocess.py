"""A bag imported from Xsens MT Manager exports is read by reprocess's loader as the contract says."""
import json
import subprocess
import sys

import numpy as np
import pytest

from marcha_common import contract

from validation.pipeline_session import load_session

SENSORS = {"00B40001": "pelvis", "00B40002": "thigh_r", "00B40003": "shank_r", "00B40004": "foot_r"}
START = 1_765_000_000.0
N = 1500


def _export(path, counters, accel, gyro):
    lines = ["// Start Time: Unknown", "// Update Rate: 100.0Hz",
             "PacketCounter;SampleTimeFine;Acc_X;Acc_Y;Acc_Z;Gyr_X;Gyr_Y;Gyr_Z"]
    lines += [f"{c};;" + ";".join(f"{v:.6f}".replace(".", ",") for v in (*a, *g))
              for c, a, g in zip(counters, accel, gyro)]
    path.write_text("\r\n".join(lines) + "\r\n")


def test_reprocess_loads_an_imported_xsens_bag(tmp_path):
    rng = np.random.default_rng(4)
    dropped = set(range(700, 705))
    for sid in SENSORS:
        keep = [i for i in range(N) if not (sid == "00B40003" and i in dropped)]
        accel = np.tile([0.0, 0.0, 9.81], (N, 1)) + rng.normal(0, 0.02, (N, 3))
        gyro = rng.normal(0, 0.005, (N, 3))
        _export(tmp_path / f"trial-000_{sid}.txt", [(65000 + i) % 65536 for i in keep], accel[keep], gyro[keep])
    bag = tmp_path / "bag"
    files = sorted(str(p) for p in tmp_path.glob("*.txt"))
    proc = subprocess.run([sys.executable, "-m", "imu_driver.import_xsens", str(bag), *files, "--map",
                           ",".join(f"{k}={v}" for k, v in SENSORS.items()), "--start-time", str(START)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "shank_r:" in proc.stdout and "5 missing in 1 gaps" in proc.stdout
    session = load_session(bag)
    assert sorted(session.segments) == sorted(SENSORS.values())
    for seg, raw in session.segments.items():
        assert np.all((raw.stamp_ns - int(START * 1e9)) % 10**7 == 0), seg    # exact 10 ms steps
        slots = (raw.stamp_ns - int(START * 1e9)) // 10**7
        expect = [i for i in range(N) if not (seg == "shank_r" and i in dropped)]
        assert slots.tolist() == expect, seg
        assert raw.frame_id == f"{seg}_imu"
        np.testing.assert_allclose(raw.accel.mean(axis=0), [0.0, 0.0, 9.81], atol=0.01)
    # A still-only recording holds no calibration movement: reprocess reads it, then says so.
    proc = subprocess.run([sys.executable, "-m", "validation.reprocess", str(bag), str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "no calibration" in proc.stderr and "Traceback" not in proc.stderr


def test_simulated_session_through_xsens_exports_reprocess_and_an_mvnx_reference(tmp_path):
    """The lab's path end to end: MT Manager exports → import_xsens → reprocess → compare with MVN."""
    from validation import mvnx
    from validation.simbag import simulated_raw_streams
    from validation.testing import mvn_joint_angles
    session, streams = simulated_raw_streams(seed=3, walk_s=8.0)
    n = session.t.size
    dropped = set(range(900, 903))
    ids = {}
    for k, (seg, (accel, gyro)) in enumerate(streams.items()):
        sid = f"00B4100{k}"
        ids[sid] = seg
        keep = [i for i in range(n) if not (seg == "shank_r" and i in dropped)]
        _export(tmp_path / f"walk-000_{sid}.txt", [(65000 + i) % 65536 for i in keep], accel[keep], gyro[keep])
    files = sorted(str(p) for p in tmp_path.glob("*.txt"))

    def run(*args):
        return subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True, text=True, timeout=600)

    proc = run("imu_driver.import_xsens", tmp_path / "raw", *files, "--map",
               ",".join(f"{k}={v}" for k, v in ids.items()), "--start-time", START)
    assert proc.returncode == 0, proc.stderr
    proc = run("validation.reprocess", tmp_path / "raw", tmp_path / "est")
    assert proc.returncode == 0, proc.stderr
    ref = {j: x for j, x in session.joint_angles.items() if j in contract.JOINT_NAMES}
    mvnx.write_mvnx(tmp_path / "trial.mvnx", session.t - session.t[0], mvn_joint_angles(ref),
                    labels=["jRightHip", "jRightKnee", "jRightAnkle"])
    proc = run("validation.compare", tmp_path / "est", tmp_path / "trial.mvnx", "--out", tmp_path / "cmp",
               "--no-figures")
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / "cmp" / "metrics.json").read_text())
    assert m["reference_format"] == "mvnx"
    assert m["lag"]["lag_s"] == pytest.approx(START, abs=0.02)       # MVN's t = 0 is the first packet
    for j in ("hip_flexion_r", "knee_flexion_r", "ankle_dorsiflexion_r"):
        assert m["joints"][j]["r"] > 0.99, j
    # frontal and transverse: the same sign through the whole path (a flipped sign gives r < 0)
    assert m["joints"]["hip_adduction_r"]["r"] > 0.8 and m["joints"]["hip_rotation_r"]["r"] > 0.8
