"""``export``: a simulated session's bag (written by the project's own bag writer and encoders) to
OpenSim .mot, OpenSense .sto, C3D and CSV, each read back by a reader that is not the exporter's:
the OpenSim storage format parsed here by its documented rules, C3D with the c3d package's reader,
with ezc3d (a separate C++ implementation) and by a raw check of the C3D header words, CSV with
the csv module."""
import csv
import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from marcha_common import contract
from validation.export import main
from validation.export_formats import OPENSENSE_BODIES
from validation.simbag import BASE_STAMP_NS

GAP = (700, 720)            # joint_angles messages not written (a dropped stretch)
NAN_AT = range(900, 905)    # written with NaN positions (invalid)


@pytest.fixture(scope="module")
def session_bag(tmp_path_factory):
    """joint_angles, <segment>/imu/data (sensor orientations) and shank/foot imu/data_raw of a simulated walk."""
    from validation.bag_writer import BagWriter
    from marcha_common.cdr import (encode_imu_batch as encode_imu_block,
                                   encode_joint_state_batch as encode_joint_state_block)
    from validation.simbag import simulated_raw_streams
    session, streams = simulated_raw_streams(seed=2, walk_s=12.0)
    n = session.t.size
    stamps = BASE_STAMP_NS + np.rint(session.t * 1e9).astype(np.int64)
    names = [j for j in contract.JOINT_NAMES if j in session.joint_angles]
    pos = np.column_stack([session.joint_angles[j] for j in names])
    pos[list(NAN_AT)] = np.nan
    keep = np.ones(n, bool)
    keep[GAP[0]:GAP[1]] = False
    path = tmp_path_factory.mktemp("export") / "session"
    w = BagWriter(path, compression="zstd", fsync=False)
    w.add_topic("/joint_angles", "sensor_msgs/msg/JointState")
    batch = [("/joint_angles", stamps[keep] + 3_000_000,
              encode_joint_state_block(stamps[keep], [""] * int(keep.sum()), names, pos[keep],
                                       np.zeros((int(keep.sum()), 0))))]
    z9 = np.zeros((n, 9))
    for seg in streams:
        accel, gyro = streams[seg]
        for topic, q in ((contract.TOPIC_IMU, session.sensor_orientation[seg].as_quat()),
                         (contract.TOPIC_IMU_RAW, np.tile([0.0, 0, 0, 0], (n, 1)))):
            w.add_topic(f"/{seg}/{topic}", "sensor_msgs/msg/Imu")
            batch.append((f"/{seg}/{topic}", stamps + 1_000_000,
                          encode_imu_block(stamps, contract.imu_frame(seg), q, z9, gyro, z9, accel, z9)))
    w.write_streams(batch)
    w.close()
    return path, session, names, pos, keep


def _parse_storage(path):
    """An OpenSim storage file by its documented layout: header lines up to ``endheader`` (the
    first a name, then key=value), one tab-separated label row, then tab-separated data rows."""
    lines = path.read_text().split("\n")
    end = lines.index("endheader")
    header = {}
    for line in lines[:end]:
        if "=" in line:
            k, v = line.split("=", 1)
            header[k.strip()] = v.strip()
    labels = lines[end + 1].split("\t")
    rows = [ln.split("\t") for ln in lines[end + 2:] if ln.strip()]
    assert all(len(r) == len(labels) for r in rows)
    return lines[0], header, labels, rows


def _run(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("model,knee_sign", [("rajagopal", 1.0), ("gait2392", -1.0)])
def test_mot_in_degrees_with_opensim_names_and_signs(session_bag, tmp_path, capsys, model, knee_sign):
    bag, session, names, pos, keep = session_bag
    out = tmp_path / f"{model}.mot"
    code, stdout, err = _run([bag, out, "--format", "mot", "--model", model], capsys)
    assert code == 0, err
    name, header, labels, rows = _parse_storage(out)
    assert header["version"] == "1" and header["inDegrees"] == "yes"
    assert int(header["nRows"]) == len(rows) == keep.sum()
    assert int(header["nColumns"]) == len(labels) == 1 + len(names)
    assert labels[0] == "time" and labels[1:] == ["hip_flexion_r", "hip_adduction_r", "hip_rotation_r",
                                                   "knee_angle_r", "ankle_angle_r"]
    data = np.array([[float(c) for c in r] for r in rows])
    t_kept = session.t[keep]
    assert np.allclose(data[:, 0], t_kept - t_kept[0], atol=1e-6)
    expect = np.degrees(pos[keep])
    expect[:, names.index("knee_flexion_r")] *= knee_sign
    finite = np.isfinite(expect)
    assert np.allclose(data[:, 1:][finite], expect[finite], atol=1e-5)
    assert np.isnan(data[:, 1:][~finite]).all() and (~finite).sum() == 5 * len(names)
    # knee flexion in walking peaks near 60°: positive for Rajagopal, negative for gait2392
    knee = data[:, labels.index("knee_angle_r")]
    assert (np.nanmax(knee) > 40 and np.nanmin(knee) > -15) if knee_sign > 0 else (np.nanmin(knee) < -40)


def test_sto_opensense_orientations(session_bag, tmp_path, capsys):
    bag, session, *_ = session_bag
    out = tmp_path / "orientations.sto"
    code, _, err = _run([bag, out, "--format", "sto"], capsys)
    assert code == 0, err
    lines = out.read_text().split("\n")
    assert lines[:3] == ["DataRate=100.000000", "DataType=Quaternion", "version=3"]
    assert lines[3].startswith("OpenSimVersion=") and lines[4] == "endheader"
    _, header, labels, rows = _parse_storage(out)
    assert float(header["DataRate"]) == pytest.approx(100.0)
    assert labels == ["time", "pelvis_imu", "femur_r_imu", "tibia_r_imu", "calcn_r_imu"]
    assert len(rows) == session.t.size
    t = np.array([float(r[0]) for r in rows])
    first_angle = session.t[0]                    # joint_angles start with the first sample
    assert np.allclose(t, session.t - first_angle, atol=1e-6)
    for col, label in enumerate(labels[1:], start=1):
        seg = next(s for s, b in OPENSENSE_BODIES.items() if f"{b}_imu" == label)
        wxyz = np.array([[float(v) for v in r[col].split(",")] for r in rows])
        assert wxyz.shape == (session.t.size, 4)
        assert np.allclose(wxyz, session.sensor_orientation[seg].as_quat()[:, [3, 0, 1, 2]], atol=1e-8)


def _c3d_header_words(path):
    """The C3D header (first 512-byte block) as documented: byte 1 the parameter block, byte 2 0x50,
    then 16-bit words 2..: points, analog per frame, first frame, last frame, max gap, float scale
    (words 7-8), data start block, analog samples per frame, float frame rate (words 11-12)."""
    head = path.read_bytes()[:512]
    param_block, magic = head[0], head[1]
    points, analog, first, last, gap = struct.unpack("<5H", head[2:12])
    scale, = struct.unpack("<f", head[12:16])
    data_start, per_frame = struct.unpack("<2H", head[16:20])
    rate, = struct.unpack("<f", head[20:24])
    return dict(param_block=param_block, magic=magic, points=points, analog=analog, first=first, last=last,
                scale=scale, data_start=data_start, rate=rate)


@pytest.mark.filterwarnings("ignore:No analog data found")
def test_c3d_angles_and_gait_events_read_back(session_bag, tmp_path, capsys):
    import c3d
    bag, session, names, pos, keep = session_bag
    out = tmp_path / "trial.c3d"
    code, stdout, err = _run([bag, out, "--format", "c3d"], capsys)
    assert code == 0, err
    n = session.t.size
    head = _c3d_header_words(out)
    assert head["magic"] == 0x50 and head["param_block"] == 2
    assert head["points"] == 3 and head["first"] == 1 and head["last"] == n
    assert head["scale"] < 0 and head["rate"] == pytest.approx(100.0)   # float storage
    with open(out, "rb") as h:
        r = c3d.Reader(h)
        labels = [lb.strip() for lb in r.point_labels]
        assert labels == ["RHipAngles", "RKneeAngles", "RAnkleAngles"]
        assert r.get("POINT:ANGLE_UNITS").string_value.strip() == "deg"
        assert [s.strip() for s in r.get("POINT:ANGLES").string_array] == labels
        frames = np.array([p[:, :4] for _, p, _ in r.read_frames()])
        ev = r.get("EVENT")
        used = ev.get("USED").int16_value
        ev_labels = [s.strip() for s in ev.get("LABELS").string_array]
        contexts = [s.strip() for s in ev.get("CONTEXTS").string_array]
        times = ev.get("TIMES").float_array.reshape(-1, 2)
    assert frames.shape == (n, 3, 4)
    knee = frames[:, 1, 0]
    valid = frames[:, 1, 3] >= 0
    assert not valid[GAP[0]:GAP[1]].any() and not valid[list(NAN_AT)].any()
    assert valid.sum() == n - (GAP[1] - GAP[0]) - len(NAN_AT)
    assert np.allclose(knee[valid], np.degrees(session.joint_angles["knee_flexion_r"])[valid], atol=1e-3)
    hip = frames[:, 0, :3]
    for axis, j in enumerate(("hip_flexion_r", "hip_adduction_r", "hip_rotation_r")):
        assert np.allclose(hip[valid, axis], np.degrees(session.joint_angles[j])[valid], atol=1e-3)
    assert np.all(frames[valid, 1, 1:3] == 0.0)              # knee Y, Z: not estimated
    # Events: Foot Strike on the right, at the simulated initial contacts (the clock starts at frame 1).
    assert used == len(ev_labels) >= 5 and set(ev_labels) == {"Foot Strike"} and set(contexts) == {"Right"}
    ev_t = times[:, 0] * 60.0 + times[:, 1]
    truth = session.events["initial_contact_r"] - session.t[0]
    err_s = [np.min(np.abs(truth - x)) for x in ev_t]
    assert max(err_s) < 0.03, err_s
    assert "gait events" in stdout


def test_c3d_read_back_by_ezc3d(session_bag, tmp_path, capsys):
    """ezc3d, an implementation independent of the c3d package that wrote the file, reads the same
    points, residuals, units and gait events."""
    import ezc3d
    bag, session, names, pos, keep = session_bag
    out = tmp_path / "trial.c3d"
    code, _, err = _run([bag, out, "--format", "c3d"], capsys)
    assert code == 0, err
    n = session.t.size
    c = ezc3d.c3d(str(out))
    point = c["parameters"]["POINT"]
    assert [lb.strip() for lb in point["LABELS"]["value"]] == ["RHipAngles", "RKneeAngles", "RAnkleAngles"]
    assert float(point["RATE"]["value"][0]) == pytest.approx(100.0)
    assert point["ANGLE_UNITS"]["value"][0].strip() == "deg"
    xyz = c["data"]["points"]                       # (4, points, frames), homogeneous
    residual = c["data"]["meta_points"]["residuals"][0]   # (points, frames); < 0 marks invalid
    assert xyz.shape == (4, 3, n)
    valid = residual[1] >= 0
    assert valid.sum() == n - (GAP[1] - GAP[0]) - len(NAN_AT)
    assert not valid[GAP[0]:GAP[1]].any() and not valid[list(NAN_AT)].any()
    assert np.all(np.isnan(xyz[:3, 1, ~valid]))     # ezc3d gives invalid points as NaN
    assert np.allclose(xyz[0, 1, valid], np.degrees(session.joint_angles["knee_flexion_r"])[valid], atol=1e-3)
    for axis, j in enumerate(("hip_flexion_r", "hip_adduction_r", "hip_rotation_r")):
        assert np.allclose(xyz[axis, 0, valid], np.degrees(session.joint_angles[j])[valid], atol=1e-3)
    event = c["parameters"]["EVENT"]
    times = np.asarray(event["TIMES"]["value"]).reshape(2, -1)   # row 0 minutes, row 1 seconds
    ev_t = times[0] * 60.0 + times[1]
    assert int(event["USED"]["value"][0]) == ev_t.size >= 5
    assert {lb.strip() for lb in event["LABELS"]["value"]} == {"Foot Strike"}
    truth = session.events["initial_contact_r"] - session.t[0]
    assert max(np.min(np.abs(truth - x)) for x in ev_t) < 0.03


def test_c3d_read_by_the_projects_reference_reader(session_bag, tmp_path, capsys):
    from validation.references import read_reference
    bag, session, *_ = session_bag
    out = tmp_path / "trial.c3d"
    assert _run([bag, out, "--format", "c3d"], capsys)[0] == 0
    ref = read_reference(out, "auto")
    assert ref.fmt == "c3d"
    ok = np.isfinite(ref.angles["knee_flexion_r"])
    assert np.allclose(ref.angles["knee_flexion_r"][ok], session.joint_angles["knee_flexion_r"][ok], atol=1e-4)
    assert np.allclose(ref.t, session.t - session.t[0], atol=1e-6)


def test_csv_in_degrees_with_a_units_row(session_bag, tmp_path, capsys):
    bag, session, names, pos, keep = session_bag
    out = tmp_path / "angles.csv"
    code, _, err = _run([bag, out, "--format", "csv", "--start", "2", "--end", "5.5"], capsys)
    assert code == 0, err
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["stamp"] + names and rows[1] == ["s"] + ["deg"] * len(names)
    stamps = np.array([float(r[0]) for r in rows[2:]])
    t_kept = session.t[keep]
    rel = stamps - (t_kept[0] + BASE_STAMP_NS * 1e-9)
    assert rel[0] == pytest.approx(2.0, abs=1e-6) and rel[-1] == pytest.approx(5.5, abs=1e-6)
    sel = (t_kept - t_kept[0] >= 2.0 - 1e-9) & (t_kept - t_kept[0] <= 5.5 + 1e-9)
    vals = np.array([[float(c) if c else math.nan for c in r[1:]] for r in rows[2:]])
    assert np.allclose(vals, np.degrees(pos[keep][sel]), atol=1e-5, equal_nan=True)


def test_bad_input_one_line_exit_2_and_nothing_left_behind(session_bag, tmp_path, capsys):
    bag, *_ = session_bag
    existing = tmp_path / "exists.mot"
    existing.write_text("keep me")
    cases = [
        ([tmp_path / "nope", tmp_path / "a.mot", "--format", "mot"], "no such file"),
        ([bag, existing, "--format", "mot"], "already exists"),
        ([bag, tmp_path / "a.mot", "--format", "mot", "--start", "-1"], "--start"),
        ([bag, tmp_path / "a.mot", "--format", "mot", "--end", "0"], "--end"),
        ([bag, tmp_path / "a.mot", "--format", "mot", "--start", "5", "--end", "4"], "not after"),
        ([bag, tmp_path / "a.mot", "--format", "mot", "--start", "1000"], "fewer than two samples"),
        ([bag, tmp_path / "a.xyz", "--format", "xyz"], "--format"),
        ([bag, tmp_path / "no_dir" / "a.mot", "--format", "mot"], "does not exist"),
        ([bag, tmp_path, "--format", "mot"], "is a directory"),
    ]
    for args, needle in cases:
        code, out, err = _run(args, capsys)
        assert code == 2, (args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "error:" in lines[0] and needle in lines[0], (args, err)
        assert "Traceback" not in err
    assert existing.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists.mot"]      # no partial file
    code, out, err = _run([bag, existing, "--format", "mot", "--force"], capsys)
    assert code == 0 and existing.read_text().startswith("marcha_joint_angles\nversion=1\n")


def test_a_bag_without_what_the_format_needs(tmp_path, capsys):
    from validation.bag_writer import BagWriter
    from marcha_common.cdr import encode_imu_batch as encode_imu_block
    stamps = 1_765_000_000_000_000_000 + np.arange(200, dtype=np.int64) * 10_000_000
    z = np.zeros((200, 9))
    with BagWriter(tmp_path / "raw", compression="none", fsync=False) as w:
        w.add_topic("/shank_r/imu/data_raw", "sensor_msgs/msg/Imu")
        q = np.tile([0.0, 0, 0, 0], (200, 1))
        w.write_streams([("/shank_r/imu/data_raw", stamps,
                          encode_imu_block(stamps, "shank_r_imu", q, z, z[:, :3], z, z[:, :3], z))])
    for fmt, needle in (("mot", "no 'joint_angles' topic"), ("sto", "imu/data topic")):
        code, _, err = _run([tmp_path / "raw", tmp_path / f"x.{fmt}", "--format", fmt], capsys)
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not list(tmp_path.glob("x.*")) and not list(tmp_path.glob(".x.*"))


def test_console_process_exit_code(session_bag, tmp_path):
    bag, *_ = session_bag
    p = subprocess.run([sys.executable, "-c", "from validation._console import export; export()", str(bag),
                        str(tmp_path / "a.c3d"), "--format", "mot", "--start", "nan"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = subprocess.run([sys.executable, "-c", "from validation._console import export; export()", str(bag),
                        str(tmp_path / "a.csv"), "--format", "csv"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "a.csv").is_file() and "wrote" in p.stdout


def test_a_reprocessed_bag_exports_like_its_own_csv(tmp_path, capsys):
    """``reprocess``'s output (its pipeline, on a raw simulated bag): the .mot holds the same angles as
    reprocess's own radian CSV, the .sto every segment's imu/data orientation."""
    from validation.pipeline import run_pipeline
    from validation.references import read_angle_csv
    from validation.simbag import simulated_raw_streams, write_raw_bag
    session, streams = simulated_raw_streams(seed=3, walk_s=6.0)
    write_raw_bag(tmp_path / "raw", session.t, streams)
    run_pipeline(tmp_path / "raw", tmp_path / "est", csv_path=tmp_path / "est.csv")
    truth = read_angle_csv(tmp_path / "est.csv")
    for fmt in ("mot", "sto"):
        code, _, err = _run([tmp_path / "est", tmp_path / f"out.{fmt}", "--format", fmt], capsys)
        assert code == 0, err
    _, header, labels, rows = _parse_storage(tmp_path / "out.mot")
    data = np.array([[float(c) for c in r] for r in rows])
    assert data.shape[0] == truth.t.size
    assert np.allclose(data[:, 0], truth.t - truth.t[0], atol=1e-6)
    coords = dict(zip(labels, data.T))
    for joint, coord in (("knee_flexion_r", "knee_angle_r"), ("hip_flexion_r", "hip_flexion_r"),
                         ("ankle_dorsiflexion_r", "ankle_angle_r")):
        assert np.allclose(coords[coord], np.degrees(truth.angles[joint]), atol=1e-5, equal_nan=True)
    _, header, labels, rows = _parse_storage(tmp_path / "out.sto")
    assert labels == ["time", "pelvis_imu", "femur_r_imu", "tibia_r_imu", "calcn_r_imu"]
    q = np.array([[float(v) for v in r[3].split(",")] for r in rows])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)


def test_grid_rate_over_a_long_recording_with_gaps():
    from validation.export import grid_rate
    true = 100.0
    k = np.arange(360_000)
    k = k[(k < 1000) | (k > 1500)]                                  # a dropped stretch
    t = 1.765e9 + k / true + np.random.default_rng(0).normal(0, 2e-4, k.size)   # 0.2 ms jitter
    rel = t - t[0]
    med = 1.0 / np.median(np.diff(rel))
    assert grid_rate(rel, med) == 100.0
    drifting = (k / 100.003) - (k / 100.003)[0]                      # a clock 30 ppm fast: kept, not snapped
    assert grid_rate(drifting, 100.0) == pytest.approx(100.003, rel=1e-8)
    assert np.max(np.abs(drifting * grid_rate(drifting, 100.0) - (k - k[0]))) < 1e-3
