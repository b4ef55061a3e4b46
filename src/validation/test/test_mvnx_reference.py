"""Xsens MVN (MVNX) joint angles as a reference: layout, names and signs, compare end to end, bad files."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marcha_common import contract
from validation import mvnx
from validation.compare import run_compare
from validation.references import detect_format, read_reference
from validation.testing import mvn_joint_angles, synthetic_walk

LOWER = ["jL5S1", "jRightHip", "jRightKnee", "jRightAnkle", "jRightBallFoot",
         "jLeftHip", "jLeftKnee", "jLeftAnkle", "jLeftBallFoot"]
def _contract_truth(n=400, rate=60.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    truth = {}
    for k, name in enumerate(contract.JOINT_NAMES):
        amp = {"hip_flexion": 30, "hip_adduction": 8, "hip_rotation": 10, "knee_flexion": 60,
               "ankle_dorsiflexion": 15}[name[:-2]]
        truth[name] = np.radians(amp * np.sin(2 * np.pi * (0.9 + 0.05 * k) * t + rng.uniform(0, 6)) + 0.2 * amp)
    return t, truth


def test_names_and_signs_through_the_joint_rotation(tmp_path):
    t, truth = _contract_truth()
    path = tmp_path / "walk.mvnx"
    mvnx.write_mvnx(path, t, mvn_joint_angles(truth), labels=LOWER)
    assert detect_format(path) == "mvnx"
    s = read_reference(path)
    assert s.fmt == "mvnx" and sorted(s.angles) == sorted(contract.JOINT_NAMES)
    for j in contract.JOINT_NAMES:
        np.testing.assert_allclose(s.angles[j], truth[j], atol=math.radians(2e-5), err_msg=j)
    assert s.columns["hip_adduction_l"] == "jLeftHip:x [deg] × -1"
    assert s.columns["knee_flexion_r"] == "jRightKnee:z [deg] × +1"


def test_pure_motions_land_on_the_documented_component():
    """One clinical motion at a time: which MVN component moves, and with which sign."""
    n = 3
    for name in contract.JOINT_NAMES:
        angles = {j: np.zeros(n) for j in contract.JOINT_NAMES}
        angles[name] = np.radians([10.0, 20.0, 30.0])
        mvn = mvn_joint_angles(angles)
        label, axis, sign = mvnx.MVN_JOINT_MAP[name]
        k = mvnx.AXES.index(axis)
        np.testing.assert_allclose(sign * mvn[label][:, k], [10.0, 20.0, 30.0], atol=1e-9, err_msg=name)
        others = np.delete(np.concatenate([v for v in mvn.values()], axis=1), [
            list(mvn).index(label) * 3 + k], axis=1)
        np.testing.assert_allclose(others, 0.0, atol=1e-9, err_msg=name)


def test_only_normal_frames_are_data_and_time_is_ms(tmp_path):
    t = np.array([0.0, 0.0167, 0.0333, 0.05])
    ang = {"jRightKnee": np.column_stack([np.zeros(4), np.zeros(4), [5.0, 6.0, 7.0, 8.0]])}
    path = tmp_path / "a.mvnx"
    mvnx.write_mvnx(path, t, ang, labels=["jRightHip", "jRightKnee"])
    text = path.read_text()
    # calibration poses MVN writes before the data carry values too: never read as data
    text = text.replace('type="tpose">', 'type="tpose"><jointAngle>99 99 99 99 99 99</jointAngle>')
    opening = '<frames segmentCount="0" sensorCount="0" jointCount="2">'
    text = text.replace(opening, opening + '<frame time="0" index="" tc="" type="npose">'
                                           '<jointAngle>77 77 77 77 77 77</jointAngle></frame>')
    path.write_text(text)
    t_read, cols, labels, rate = mvnx.read_mvnx_joint_angles(path)
    assert labels == ["jRightHip", "jRightKnee"]
    np.testing.assert_allclose(t_read, [0.0, 0.017, 0.033, 0.05])
    assert cols["jRightKnee:z"].tolist() == [5.0, 6.0, 7.0, 8.0] and cols["jRightHip:x"].tolist() == [0.0] * 4
    s = read_reference(path)
    np.testing.assert_allclose(np.degrees(s.angles["knee_flexion_r"]), [5, 6, 7, 8])
    assert "knee_flexion_l" not in s.angles


@pytest.fixture(scope="module")
def session(tmp_path_factory, write_estimate_bag):
    """A bag estimate at 100 Hz on an epoch clock and the same walk as an MVNX at 60 Hz on its own clock."""
    d = tmp_path_factory.mktemp("mvnx")
    walk = synthetic_walk(seed=5, strides=14)
    t0 = 1_765_000_123.0
    write_estimate_bag(d / "bag", walk.t + t0, walk.angles, walk.gyro)
    t_ref = np.arange(0.4, walk.t[-1] - 0.4, 1 / 60)
    ref = {j: np.interp(t_ref, walk.t, x) for j, x in walk.angles.items()}
    mvnx.write_mvnx(d / "trial.mvnx", t_ref - t_ref[0], mvn_joint_angles(ref), labels=LOWER)
    return d, walk, t0 + t_ref[0]


def test_compare_a_bag_against_an_mvnx_reference(session):
    d, walk, ref_start = session
    s = run_compare(d / "bag", d / "trial.mvnx", d / "out", figures=False)
    assert s["reference_format"] == "mvnx"
    assert s["lag"]["lag_s"] == pytest.approx(ref_start, abs=0.01)
    assert sorted(s["joints"]) == sorted(walk.angles)
    for j, e in s["joints"].items():
        assert e["r"] > 0.999 and abs(e["bias_deg"]) < 0.2 and e["rmse_deg"] < 0.5, (j, e["r"], e["rmse_deg"])
    assert s["gait"]["r"]["n_strides"] >= 10 and not s["warnings"]


def test_compare_cli_with_an_mvnx_and_a_sign_override(session):
    d, _, _ = session
    proc = subprocess.run([sys.executable, "-m", "validation.compare", str(d / "bag"), str(d / "trial.mvnx"),
                           "--out", str(d / "cli"), "--no-figures", "--map", "hip_adduction_r=jRightHip:x:deg:1"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((d / "cli" / "metrics.json").read_text())
    assert m["reference_format"] == "mvnx"
    assert m["joints"]["hip_adduction_r"]["r"] < -0.99                 # the override flips it, as asked
    assert "anti-correlated" in proc.stderr and m["joints"]["knee_flexion_r"]["r"] > 0.999


def _bad_files(d):
    good = mvnx.write_mvnx
    t = np.arange(5) / 60
    ang = {j: np.ones((5, 3)) for j in LOWER}
    cases = {}
    (d / "notxml.mvnx").write_bytes(b"\x00\x01binary\xff")
    cases["not XML"] = ("notxml.mvnx", "not an MVNX (XML) file")
    (d / "other.xml").write_text("<?xml version='1.0'?><root><a/></root>")
    cases["XML, not MVNX"] = ("other.xml", "no <mvnx><subject><joints>")
    good(d / "noangle.mvnx", t, ang, labels=LOWER)
    p = d / "noangle.mvnx"
    p.write_text(p.read_text().replace("<jointAngle>", "<position>").replace("</jointAngle>", "</position>"))
    cases["no jointAngle"] = ("noangle.mvnx", "frame 1 (index 0, time 0 ms): no <jointAngle>")
    good(d / "count.mvnx", t, ang, labels=LOWER)
    p = d / "count.mvnx"
    text = p.read_text()
    i = text.index("</jointAngle>", text.index('index="2"'))
    p.write_text(text[:i] + " 1.0" + text[i:])
    cases["wrong value count"] = ("count.mvnx", "frame 3 (index 2, time 33 ms): jointAngle has 28 values, "
                                                "expected 3 × 9 joints = 27")
    good(d / "arms.mvnx", t, {j: np.ones((5, 3)) for j in ("jRightShoulder", "jRightElbow")})
    cases["unknown joints"] = ("arms.mvnx", "none of the lower-limb joints")
    good(d / "nan.mvnx", t, ang, labels=LOWER)
    p = d / "nan.mvnx"
    p.write_text(p.read_text().replace("1.000000", "one", 1))
    cases["non-numeric value"] = ("nan.mvnx", "jointAngle value 'one' is not a number")
    good(d / "time.mvnx", np.array([0.0, 0.1, 0.1, 0.2, 0.3]), ang, labels=LOWER)
    cases["time not increasing"] = ("time.mvnx", "normal frame 3: time 100 ms does not increase")
    good(d / "poses.mvnx", t, ang, labels=LOWER)
    p = d / "poses.mvnx"
    p.write_text(p.read_text().replace('type="normal"', 'type="tpose-isb"'))
    cases["calibration poses only"] = ("poses.mvnx", "no frame of type 'normal'")
    return cases


def test_bad_mvnx_one_line_exit_2(session, tmp_path):
    d, _, _ = session
    for name, (fname, expected) in _bad_files(tmp_path).items():
        fmt = ["--format", "mvnx"] if fname.endswith(".xml") else []
        proc = subprocess.run([sys.executable, "-m", "validation.compare", str(d / "bag"), str(tmp_path / fname),
                               "--out", str(tmp_path / "o"), "--no-figures", *fmt],
                              capture_output=True, text=True, timeout=300)
        err = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (name, proc.stderr)
        assert len(err) == 1 and "Traceback" not in proc.stderr, (name, proc.stderr)
        assert str(tmp_path / fname) in err[0] and expected in err[0], (name, err[0])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, 10_000), junk=st.binary(max_size=40), at=st.integers(0, 10_000))
def test_fuzz_damaged_mvnx_is_refused_in_one_line_or_read(tmp_path, cut, junk, at):
    """A truncated or corrupted MVNX is refused with a ReferenceFormatError (one line) or read
    consistently; nothing else escapes."""
    from validation.references import ReferenceFormatError
    t = np.arange(20) / 60
    src = tmp_path / "src.mvnx"
    if not src.exists():
        mvnx.write_mvnx(src, t, {j: np.ones((20, 3)) for j in LOWER}, labels=LOWER)
    raw = src.read_bytes()
    raw = raw[:max(cut, 1)] if cut < len(raw) else raw
    k = min(at, len(raw))
    bad = tmp_path / "bad.mvnx"
    bad.write_bytes(raw[:k] + junk + raw[k:])
    try:
        s = read_reference(bad)
    except ReferenceFormatError as exc:
        assert "\n" not in str(exc) and str(bad) in str(exc)
        return
    assert s.t.size >= 2 and np.all(np.diff(s.t) > 0)
    assert all(a.shape == s.t.shape for a in s.angles.values())
