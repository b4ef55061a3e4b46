"""compare on bad arguments and bad files: exit 2 with one stderr line, or PARTIAL with the reason.

Every command-line case runs the real command in a subprocess (its real exit code, its
real stderr); the readers are fuzzed with hypothesis.
"""
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from validation.compare import run_compare
from validation.references import ReferenceFormatError, read_reference, write_angle_csv
from validation.testing import synthetic_walk

EPOCH = 1_765_000_000.0


def _compare(*args, preexec_fn=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "validation.compare", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, preexec_fn=preexec_fn)


def _assert_refused(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr
    for n in needles:
        assert n in proc.stderr, (n, proc.stderr)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """An estimate and its truth on one clock (lag 0), right leg, 100 Hz, 16 strides."""
    d = tmp_path_factory.mktemp("adv")
    walk = synthetic_walk(seed=5, strides=16)
    right = {j: x for j, x in walk.angles.items() if j.endswith("_r")}
    write_angle_csv(d / "est.csv", walk.t, right)
    write_angle_csv(d / "truth.csv", walk.t, right)
    return d, walk, right


# --- numeric arguments ------------------------------------------------------------------------

@pytest.mark.parametrize("opt,value,needle", [
    ("--rate", "1e7", "--rate"), ("--rate", "0", "--rate"), ("--rate", "nan", "--rate"), ("--rate", "0.5", "--rate"),
    ("--lag", "nan", "--lag"), ("--lag", "inf", "--lag"), ("--lag", "1e300", "--lag"),
    ("--max-lag", "-1", "--max-lag"), ("--max-lag", "nan", "--max-lag"),
    ("--drift", "nan", "--drift"), ("--drift", "1e9", "--drift"),
    ("--gait-segment", "foo", "--gait-segment"),
])
def test_out_of_range_numbers_and_names_are_refused(pair, opt, value, needle):
    d, _, _ = pair
    _assert_refused(_compare(d / "est.csv", d / "truth.csv", "--out", d / "o", opt, value), needle)
    assert not (d / "o" / "metrics.json").exists()


def test_a_common_rate_above_both_recordings_is_refused_not_allocated(pair):
    d, _, _ = pair
    _assert_refused(_compare(d / "est.csv", d / "truth.csv", "--out", d / "o", "--rate", "5000",
                             "--no-figures"), "--rate 5000 Hz", "above both")


def test_a_gait_segment_without_a_gyroscope_is_refused(pair):
    d, _, _ = pair
    _assert_refused(_compare(d / "est.csv", d / "truth.csv", "--out", d / "o", "--gait-segment", "shank_r",
                             "--no-figures"), "shank_r", "no gyroscope")


# --- time bases -----------------------------------------------------------------------------

def test_stamps_in_milliseconds_are_refused(pair, tmp_path):
    d, walk, right = pair
    write_angle_csv(tmp_path / "ms.csv", walk.t * 1000.0, right)
    _assert_refused(_compare(d / "est.csv", tmp_path / "ms.csv", "--out", tmp_path / "o", "--no-figures"),
                    "ms.csv", "milliseconds")


def test_a_jump_in_the_stamps_that_would_blow_up_memory_is_refused(pair, tmp_path):
    d, walk, right = pair
    t = walk.t.copy()
    t[len(t) // 2:] += 1e8           # 3 years in the middle of a walk
    write_angle_csv(tmp_path / "jump.csv", t, right)
    _assert_refused(_compare(d / "est.csv", tmp_path / "jump.csv", "--out", tmp_path / "o", "--no-figures"),
                    "jump.csv", "jump of")


def test_ms_header_unit_on_the_stamp_is_honoured(pair, tmp_path):
    d, walk, right = pair
    write_angle_csv(tmp_path / "ms.csv", walk.t * 1000.0, right)
    text = (tmp_path / "ms.csv").read_text().replace("stamp,", "stamp (ms),", 1)
    (tmp_path / "ms.csv").write_text(text)
    s = run_compare(d / "est.csv", tmp_path / "ms.csv", tmp_path / "o", lag_s=0.0, figures=False)
    assert s["joints"]["knee_flexion_r"]["rmse_deg"] < 1e-4


# --- truth / angle CSV content -------------------------------------------------------------------

def test_a_row_with_three_of_six_fields_is_refused(pair, tmp_path):
    d, _, _ = pair
    lines = (d / "truth.csv").read_text().splitlines()
    assert lines[0].count(",") == 5                        # stamp + 5 right-leg joints
    lines[300] = ",".join(lines[300].split(",")[:3])
    (tmp_path / "cut.csv").write_text("\n".join(lines) + "\n")
    _assert_refused(_compare(d / "est.csv", tmp_path / "cut.csv", "--out", tmp_path / "o"),
                    "line 301 has 3 fields, the header 6")


def test_a_deg_header_is_read_as_degrees(pair, tmp_path):
    d, walk, right = pair
    write_angle_csv(tmp_path / "deg.csv", walk.t, {j: np.degrees(x) for j, x in right.items()})
    lines = (tmp_path / "deg.csv").read_text().splitlines()
    lines[0] = ",".join([lines[0].split(",")[0]] + [f"{c} (deg)" for c in lines[0].split(",")[1:]])
    (tmp_path / "deg.csv").write_text("\n".join(lines) + "\n")
    s = run_compare(d / "est.csv", tmp_path / "deg.csv", tmp_path / "o", lag_s=0.0, figures=False)
    for j, e in s["joints"].items():
        assert e["rmse_deg"] < 1e-4, j
        assert "[deg]" in e["reference_column"]


def test_radians_under_a_deg_header_make_the_result_partial(pair, tmp_path):
    d, walk, right = pair
    write_angle_csv(tmp_path / "lying.csv", walk.t, right)            # radians ...
    lines = (tmp_path / "lying.csv").read_text().splitlines()
    lines[0] = ",".join([lines[0].split(",")[0]] + [f"{c} (deg)" for c in lines[0].split(",")[1:]])
    (tmp_path / "lying.csv").write_text("\n".join(lines) + "\n")       # ... labelled degrees
    s = run_compare(d / "est.csv", tmp_path / "lying.csv", tmp_path / "o", lag_s=0.0, figures=False)
    assert s["partial"]
    assert any("knee_flexion_r" in r and "unit mistake" in r for r in s["partial_reasons"]), s["partial_reasons"]
    assert "PARTIAL" in (tmp_path / "o" / "summary.md").read_text()


def test_a_missing_joint_column_makes_the_result_partial_with_the_reason(pair, tmp_path):
    d, walk, right = pair
    write_angle_csv(tmp_path / "no_knee.csv", walk.t, {j: x for j, x in right.items() if j != "knee_flexion_r"})
    proc = _compare(d / "est.csv", tmp_path / "no_knee.csv", "--out", tmp_path / "o", "--lag", "0", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert "PARTIAL: knee_flexion_r: not in the reference" in proc.stdout
    assert "no column for knee_flexion_r" in proc.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["partial"] and "knee_flexion_r: not in the reference" in m["partial_reasons"]
    assert m["not_compared"]["knee_flexion_r"] == "no reference column" and "knee_flexion_r" not in m["joints"]


def test_map_is_applied_when_the_format_is_detected_as_truth(pair, tmp_path):
    d, walk, right = pair
    # A truth file whose knee column is wrong, and the right knee (inverted, degrees) elsewhere.
    cols = dict(right, knee_flexion_r=np.zeros_like(walk.t))
    write_angle_csv(tmp_path / "t.csv", walk.t, cols)
    lines = (tmp_path / "t.csv").read_text().splitlines()
    lines = [lines[0] + ",RKneeFlex"] + [f"{ln},{-math.degrees(k):.9f}"
                                        for ln, k in zip(lines[1:], right["knee_flexion_r"])]
    (tmp_path / "t.csv").write_text("\n".join(lines) + "\n")
    proc = _compare(d / "est.csv", tmp_path / "t.csv", "--out", tmp_path / "o", "--lag", "0", "--no-figures",
                    "--map", "knee_flexion_r=RKneeFlex:deg:-1")
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["reference_format"] == "truth"
    assert m["joints"]["knee_flexion_r"]["reference_column"].startswith("RKneeFlex [deg]")
    assert m["joints"]["knee_flexion_r"]["rmse_deg"] < 1e-4


def test_a_ten_megabyte_field_is_refused(pair, tmp_path):
    d, _, _ = pair
    text = (d / "truth.csv").read_text().splitlines()
    text[10] = text[10] + "9" * 10_000_000
    (tmp_path / "big.csv").write_text("\n".join(text) + "\n")
    _assert_refused(_compare(d / "est.csv", tmp_path / "big.csv", "--out", tmp_path / "o"),
                    "big.csv", "line 11 is")


# --- C3D ----------------------------------------------------------------------------------------

def _write_c3d(path, n=400, rate=100.0):
    import c3d
    w = c3d.Writer(point_rate=rate)
    for i in range(n):
        pts = np.zeros((1, 5), np.float32)
        pts[0, :3] = [30.0 + 25.0 * math.sin(2 * math.pi * i / (1.1 * rate)), 0.0, 0.0]
        w.add_frames([(pts, np.zeros((0, 0)))])
    w.set_point_labels(["RKneeAngles"])
    w.point_group.add_str("ANGLE_UNITS", "angle unit", "deg", 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open(path, "wb") as h:
            w.write(h)


def test_a_truncated_c3d_is_refused(pair, tmp_path):
    d, _, _ = pair
    _write_c3d(tmp_path / "whole.c3d")
    assert len(read_reference(tmp_path / "whole.c3d").t) == 400
    data = (tmp_path / "whole.c3d").read_bytes()
    header = 512 * 2 + 512 * 2          # header and parameter blocks stay whole
    (tmp_path / "half.c3d").write_bytes(data[:header + (len(data) - header) // 2])
    _assert_refused(_compare(d / "est.csv", tmp_path / "half.c3d", "--out", tmp_path / "o"),
                    "half.c3d", "of the 400 frames")


# --- the output directory ----------------------------------------------------------------------

def test_out_an_existing_file_is_refused(pair, tmp_path):
    d, _, _ = pair
    (tmp_path / "file").write_text("x")
    _assert_refused(_compare(d / "est.csv", d / "truth.csv", "--out", tmp_path / "file"), "--out", "not a folder")


def test_out_a_read_only_folder_is_refused_before_the_work(pair, tmp_path):
    d, _, _ = pair
    if os.geteuid() == 0:   # root writes through permissions; sysfs refuses even root
        out = "/sys/marcha-compare-out"
    else:
        (tmp_path / "ro").mkdir(mode=0o500)
        out = tmp_path / "ro" / "o"
    _assert_refused(_compare(d / "est.csv", d / "truth.csv", "--out", out), "--out")


def _small_disk():
    """The child sees a 'disk' that holds 3 kB a file (EFBIG instead of SIGXFSZ)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (3000, 3000))


def test_out_full_disk_is_one_line_and_leaves_no_half_written_report(pair, tmp_path):
    d, _, _ = pair
    proc = _compare(d / "est.csv", d / "truth.csv", "--out", tmp_path / "o", "--no-figures", preexec_fn=_small_disk)
    _assert_refused(proc, "cannot write the report")
    assert not (tmp_path / "o").exists()          # the folder compare made is gone with the report


# --- align-starts --------------------------------------------------------------------------------

def _write_raw_and_late_angles(path, t, angles, gyro, angles_from_s, flags=None):
    """A bag whose raw IMU stream starts at t[0] and whose joint angles start ``angles_from_s``
    later (as after the anatomical calibration)."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu, JointState

    from validation.bag_writer import BagWriter
    names = list(angles)
    with BagWriter(path, compression="none", fsync=False) as w:
        w.add_topic("/joint_angles", "sensor_msgs/msg/JointState")
        w.add_topic("/shank_r/imu/data_raw", "sensor_msgs/msg/Imu")
        for name, data in (flags or {}).items():
            w.add_metadata(name, data)
        for i, ti in enumerate(t):
            ns = int(round(ti * 1e9))
            imu = Imu()
            imu.header.stamp.sec, imu.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = (float(v) for v in gyro[i])
            w.write("/shank_r/imu/data_raw", ns + 1_000_000, serialize_message(imu))
            if ti - t[0] >= angles_from_s:
                m = JointState()
                m.header.stamp = imu.header.stamp
                m.name = names
                m.position = [float(angles[n][i]) for n in names]
                w.write("/joint_angles", ns + 3_000_000, serialize_message(m))


def test_align_starts_anchors_at_the_first_raw_sample_not_the_first_angle(pair, tmp_path):
    _, walk, right = pair
    _write_raw_and_late_angles(tmp_path / "bag", walk.t + EPOCH, right, walk.gyro["shank_r"], angles_from_s=6.0)
    write_angle_csv(tmp_path / "ref.csv", walk.t, right)        # the trigger started both at t = 0
    s = run_compare(tmp_path / "bag", tmp_path / "ref.csv", tmp_path / "o", align_starts=True, figures=False)
    assert s["lag"]["source"] == "starts" and "first raw IMU sample" in s["lag"]["message"]
    assert s["lag"]["lag_s"] == pytest.approx(EPOCH, abs=1e-6)
    assert s["joints"]["knee_flexion_r"]["rmse_deg"] < 0.05 and not s["partial"]


def test_align_starts_without_raw_samples_is_partial_with_the_reason(pair, tmp_path):
    d, _, _ = pair
    proc = _compare(d / "est.csv", d / "truth.csv", "--out", tmp_path / "o", "--align-starts", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert "PARTIAL: align-starts" in proc.stdout
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["partial"] and any(r.startswith("align-starts") for r in m["partial_reasons"])


def test_a_bag_the_recorder_flagged_gives_a_partial_result_naming_the_flag(pair, tmp_path):
    from validation.record import PUBLISHERS_FLAG_NAME, STAMPS_FLAG_NAME
    _, walk, right = pair
    topic = "/shank_r/imu/data_raw"
    flags = {f"{PUBLISHERS_FLAG_NAME}:{topic}": {"topic": topic, "publishers": "2",
                                                 "gid 01.0f.aa": "/shank_r/can_bridge",
                                                 "gid 01.0f.bb": "/shank_r/can_bridge"},
             f"{STAMPS_FLAG_NAME}:{topic}": {"topic": topic, "stamp_ns": "5", "previous_ns": "6"}}
    _write_raw_and_late_angles(tmp_path / "bag", walk.t + EPOCH, right, walk.gyro["shank_r"], 0.0, flags)
    write_angle_csv(tmp_path / "ref.csv", walk.t + EPOCH, right)
    proc = _compare(tmp_path / "bag", tmp_path / "ref.csv", "--out", tmp_path / "o", "--lag", "0", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert "PARTIAL: recording flagged" in proc.stdout
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    reasons = " ".join(m["partial_reasons"])
    assert m["partial"] and "2 publishers" in reasons and "gid 01.0f.aa" in reasons
    # A sensor sample out of order is rejected by the EKF (the angles are not mixed): said, not PARTIAL.
    assert "backwards" not in reasons and any("stamps went backwards" in w for w in m["warnings"])


def test_joint_angle_stamps_going_backwards_make_the_result_partial(pair, tmp_path):
    from validation.record import STAMPS_FLAG_NAME
    _, walk, right = pair
    flags = {f"{STAMPS_FLAG_NAME}:/joint_angles": {"topic": "/joint_angles", "stamp_ns": "5", "previous_ns": "6"}}
    _write_raw_and_late_angles(tmp_path / "bag", walk.t + EPOCH, right, walk.gyro["shank_r"], 0.0, flags)
    write_angle_csv(tmp_path / "ref.csv", walk.t + EPOCH, right)
    s = run_compare(tmp_path / "bag", tmp_path / "ref.csv", tmp_path / "o", lag_s=0.0, figures=False)
    assert s["partial"] and any("/joint_angles: stamps went backwards" in r for r in s["partial_reasons"])


# --- Ctrl-C --------------------------------------------------------------------------------------

def test_sigint_ends_a_long_comparison_within_a_second(tmp_path):
    t = np.arange(0.0, 3 * 3600.0, 0.01)                 # three hours at 100 Hz
    knee = np.radians(30 + 25 * np.sin(2 * np.pi * t / 1.1) + 3 * np.sin(2 * np.pi * t / 37.0))
    write_angle_csv(tmp_path / "a.csv", t, {"knee_flexion_r": knee})
    write_angle_csv(tmp_path / "b.csv", t + 2.0, {"knee_flexion_r": knee})
    proc = subprocess.Popen([sys.executable, "-m", "validation.compare", str(tmp_path / "a.csv"),
                             str(tmp_path / "b.csv"), "--out", str(tmp_path / "o")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Interrupt the comparison itself, not Python's start-up: --out is made once the arguments are read.
    deadline = time.monotonic() + 60.0
    while not (tmp_path / "o").is_dir() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(1.0)
    assert proc.poll() is None, "finished before the interrupt: the input is too small for this test"
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=10)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 130 and elapsed < 1.0, (proc.returncode, elapsed, err)
    assert "Traceback" not in err and err.strip().splitlines() == ["interrupted"]


# --- fuzzing the readers -------------------------------------------------------------------------

_cells = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.text(max_size=6),
                   st.sampled_from(["", "nan", "1,5", "1e400", "-0", "  3 "]))
_headers = st.lists(st.sampled_from(["stamp", "stamp (ms)", "time", "Time (s)", "knee_flexion_r",
                                     "knee_flexion_r (deg)", "hip_flexion_r [rad]", "RKnee", "x (kg)", "",
                                     "knee_flexion_r"]), min_size=1, max_size=5)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(header=_headers, rows=st.lists(st.lists(_cells, min_size=0, max_size=6), max_size=12),
       delim=st.sampled_from([",", ";", "\t"]), fmt=st.sampled_from(["auto", "truth", "techmcs", "csv"]))
def test_fuzzed_csv_readers_answer_with_a_series_or_a_format_error(tmp_path, header, rows, delim, fmt):
    path = tmp_path / "fuzz.csv"
    path.write_text("\n".join([delim.join(header)] + [delim.join(r) for r in rows]) + "\n")
    maps = ["knee_flexion_r=RKnee:deg"] if fmt == "csv" else None
    try:
        s = read_reference(path, fmt, maps)
    except ReferenceFormatError as exc:
        assert str(path) in str(exc) or "--map" in str(exc)
        return
    assert s.t.size >= 2 and np.all(np.diff(s.t) > 0) and np.all(np.isfinite(s.t))
    assert s.angles and all(x.shape == s.t.shape for x in s.angles.values())


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=2000), fmt=st.sampled_from(["auto", "truth", "vicon", "c3d", "techmcs"]))
def test_fuzzed_bytes_never_escape_the_readers(tmp_path, data, fmt):
    path = tmp_path / ("fuzz.c3d" if fmt == "c3d" else "fuzz.csv")
    path.write_bytes(data)
    try:
        read_reference(path, fmt)
    except ReferenceFormatError:
        pass


def test_degrees_without_a_unit_read_as_radians_make_the_result_partial(pair, tmp_path):
    d, walk, right = pair
    write_angle_csv(tmp_path / "deg_no_unit.csv", walk.t, {j: np.degrees(x) for j, x in right.items()})
    proc = _compare(d / "est.csv", tmp_path / "deg_no_unit.csv", "--out", tmp_path / "o", "--lag", "0", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["partial"] and any(r.startswith("knee_flexion_r: reference range") for r in m["partial_reasons"])
    assert "PARTIAL: " in proc.stdout and "unit mistake" in proc.stdout


def test_a_binary_map_file_is_one_line(pair, tmp_path):
    d, _, _ = pair
    (tmp_path / "map.yaml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff" * 50)
    _assert_refused(_compare(d / "est.csv", d / "truth.csv", "--out", tmp_path / "o", "--map-file",
                             tmp_path / "map.yaml"), "map.yaml")


# --- fuzzing the command line ---------------------------------------------------------------------

_OPTION_RANGES = {"--rate": (5.0, 10_000.0), "--lag": (-1e10, 1e10), "--max-lag": (0.0, 1e10), "--drift": (-1e4, 1e4)}


@settings(max_examples=300, deadline=None)
@given(opt=st.sampled_from(sorted(_OPTION_RANGES)),
       text=st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                      st.text(max_size=12), st.sampled_from(["1e7", "-0", "0x10", "1_000", " 5 ", "nan", "-inf"])))
def test_fuzzed_numeric_options_are_in_range_or_refused_in_one_line(opt, text):
    import contextlib
    import io

    from validation.compare import build_parser
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            ns = build_parser().parse_args(["e.csv", "r.csv", "--out", "o", opt, text])
    except SystemExit as exc:
        assert exc.code == 2 and err.getvalue().count("\n") == 1 and opt in err.getvalue(), err.getvalue()
        return
    value = getattr(ns, opt.lstrip("-").replace("-", "_"))
    lo, hi = _OPTION_RANGES[opt]
    assert math.isfinite(value) and lo <= value <= hi and (opt not in ("--max-lag",) or value > 0)


@pytest.mark.parametrize("opt,value", [("--joints", ","), ("--joints", "knee"), ("--lag-joints", "knee_flexion_r,,"),
                                       ("--joints", "knee_flexion_r,knee_flexion_r")])
def test_bad_joint_lists_are_refused(pair, opt, value):
    d, _, _ = pair
    _assert_refused(_compare(d / "est.csv", d / "truth.csv", "--out", d / "o", opt, value), opt)
