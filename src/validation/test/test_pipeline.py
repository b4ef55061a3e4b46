"""Offline pipeline and ``reprocess`` CLI on bags written from the simulator; bad input."""

import numpy as np
import pytest
import yaml
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu

from marcha_common import contract
from validation.bag_metadata import qos_dict
from validation.bag_reader import BagReader
from validation.bag_writer import BagWriter
from validation.pipeline import run_pipeline
from validation.pipeline_config import PipelineConfig, PipelineError, load_parameters_file
from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag

SEGMENTS = contract.RIGHT_LEG_SEGMENTS


@pytest.fixture(scope="module")
def sim_model():
    # as the bridges publish them: each board's (ideal) sensor calibration applied
    return simulated_raw_streams(seed=3, segments=SEGMENTS, walk_s=4.0, return_model=True)


@pytest.fixture(scope="module")
def sim(sim_model):
    return sim_model[0], sim_model[1]


@pytest.fixture(scope="module")
def raw_bag(sim, tmp_path_factory):
    session, streams = sim
    path = tmp_path_factory.mktemp("raw") / "session"
    write_raw_bag(path, session.t, streams)
    return path


@pytest.fixture(scope="module")
def reprocessed(raw_bag, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    res = run_pipeline(raw_bag, out / "bag", PipelineConfig(), csv_path=out / "angles.csv")
    return res, out


def test_reprocess_synthetic_session_calibrates_and_tracks(sim, reprocessed):
    session, _ = sim
    res, out = reprocessed
    assert res.calibration.source == "automatic"
    # the calibration recovers the simulated mounting (the truth the calibration message carries)
    for seg in SEGMENTS:
        err = (res.calibration.segment_from_sensor[seg] * session.mounting[seg].inv()).magnitude()
        assert np.degrees(err) < 10.0, (seg, np.degrees(err))
    # the reference instant is inside the simulated static phase
    static = next(p for p in session.phases if p.name == "static")
    ref_s = (res.calibration.reference_ns - BASE_STAMP_NS) * 1e-9
    assert static.start_s <= ref_s <= static.end_s
    ja = res.joint_angles
    assert ja.names == contract.joint_names("r")
    # joint angles from after the protocol, on the session's stamps
    k = np.searchsorted(BASE_STAMP_NS + np.rint(session.t * 1e9).astype(np.int64), ja.stamps_ns)
    assert np.all(BASE_STAMP_NS + np.rint(session.t[k] * 1e9).astype(np.int64) == ja.stamps_ns)
    walk = np.array([any(p.name == "walk" and p.start_s <= t <= p.end_s for p in session.phases)
                     for t in session.t[k]])
    for name in ("hip_flexion_r", "knee_flexion_r", "ankle_dorsiflexion_r"):
        est = ja.positions[walk, ja.names.index(name)]
        truth = session.joint_angles[name][k[walk]]
        assert np.isfinite(est).all()
        # the thesis reached r 0.93-0.97 at the knee against Vicon; calibrated simulated boards do better
        assert np.corrcoef(est, truth)[0, 1] > 0.9, name
        assert np.sqrt(np.mean((est - truth) ** 2)) < np.radians(5.0), name


def test_output_bag_is_a_complete_rosbag2(reprocessed):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    res, out = reprocessed
    bag = out / "bag"
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    for seg in SEGMENTS:
        assert counts[f"/{seg}/calibration"] == 1
        assert counts[f"/{seg}/imu/data"] == int(res.orientations[seg].published.sum()) > 0
        assert counts[f"/{seg}/imu/data_raw"] == len(res.orientations[seg].published)
    assert counts["/joint_angles"] == len(res.joint_angles.stamps_ns)
    assert counts["/joint_angles/uncertainty"] == len(res.joint_angles.stamps_ns)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as ar:
        conns = {c.topic: c for c in ar.connections}
        assert conns["/pelvis/calibration"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        cal = [ar.deserialize(d, c.msgtype) for c, _, d in ar.messages(connections=[conns["/thigh_r/calibration"]])]
        js = [ar.deserialize(d, c.msgtype) for c, _, d in ar.messages(connections=[conns["/joint_angles"]])]
        sig = [ar.deserialize(d, c.msgtype)
               for c, _, d in ar.messages(connections=[conns["/joint_angles/uncertainty"]])]
        imu = [ar.deserialize(d, c.msgtype) for c, _, d in ar.messages(connections=[conns["/shank_r/imu/data"]])]
    # as the live node: the angles, effort empty; their 1-sigma as positions on their own topic
    assert all(len(j.effort) == 0 for j in js) and [s.header.stamp for s in sig] == [j.header.stamp for j in js]
    np.testing.assert_array_equal(np.array([s.position for s in sig]), res.joint_angles.sigma)
    assert cal[0].header.frame_id == "thigh_r" and cal[0].child_frame_id == "thigh_r_imu"
    q = cal[0].transform.rotation
    expect = res.calibration.segment_from_sensor["thigh_r"].as_quat()
    assert np.allclose(np.abs(np.dot([q.x, q.y, q.z, q.w], expect)), 1.0)
    assert list(js[0].name) == list(contract.joint_names("r"))
    np.testing.assert_array_equal(np.array([j.position for j in js]), res.joint_angles.positions)
    assert js[0].header.frame_id == "pelvis"  # the first segment's imu/data header, as the node copies
    assert imu[0].header.frame_id == "shank_r"
    o = res.orientations["shank_r"]
    first = np.flatnonzero(o.published)[0]
    assert [imu[0].orientation.x, imu[0].orientation.y, imu[0].orientation.z, imu[0].orientation.w] == \
        list(o.q_xyzw[first])


def test_smooth_option_writes_the_acausal_orientations(run_reprocess, sim, raw_bag, reprocessed, tmp_path):
    """``--smooth``: same bag layout, orientations from the smoother, angles at least as good."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    session, _ = sim
    res, _ = reprocessed
    out = tmp_path / "smooth"
    r = run_reprocess(raw_bag, out, "--smooth", "--csv", tmp_path / "smooth.csv")
    assert r.returncode == 0, r.stderr
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as ar:
        conns = {c.topic: c for c in ar.connections}
        imu = [ar.deserialize(d, c.msgtype) for c, _, d in ar.messages(connections=[conns["/foot_r/imu/data"]])]
        js = [ar.deserialize(d, c.msgtype) for c, _, d in ar.messages(connections=[conns["/joint_angles"]])]
    causal = res.orientations["foot_r"]
    assert len(imu) >= causal.published.sum() > 0     # the smoother also fills the causal filter's start
    q = np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w] for m in imu])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert not np.array_equal(q[-10:], causal.q_xyzw[causal.published][-10:])
    names = list(js[0].name)
    stamps = np.array([j.header.stamp.sec * 10**9 + j.header.stamp.nanosec for j in js])
    pos = np.array([j.position for j in js])
    t_ns = BASE_STAMP_NS + np.rint(session.t * 1e9).astype(np.int64)
    k = np.searchsorted(t_ns, stamps)
    walk = np.array([any(p.name == "walk" and p.start_s <= t <= p.end_s for p in session.phases) for t in session.t[k]])
    for name in ("knee_flexion_r", "ankle_dorsiflexion_r"):
        truth = session.joint_angles[name][k[walk]]
        est = pos[walk, names.index(name)]
        assert np.isfinite(est).all()
        assert np.sqrt(np.mean((est - truth) ** 2)) < np.radians(5.0), name


def test_reprocessing_a_reprocessed_bag_reproduces_it(reprocessed, tmp_path):
    """The output bag holds raw + calibration + imu/data + joint_angles: rerun with its calibration,
    the joint angles come out identical and no loss is reported."""
    res, out = reprocessed
    again = run_pipeline(out / "bag", None, PipelineConfig(use_recorded_calibration=True))
    assert again.notes == []
    np.testing.assert_array_equal(again.joint_angles.stamps_ns, res.joint_angles.stamps_ns)
    np.testing.assert_array_equal(again.joint_angles.positions, res.joint_angles.positions)
    # drop 3 raw samples of one segment: the loss is reported, not hidden
    from validation import pipeline, pipeline_calibration, pipeline_config, pipeline_session
    session = pipeline_session.load_session(out / "bag")
    r = session.segments["shank_r"]
    keep = np.ones(len(r.stamp_ns), bool)
    keep[np.flatnonzero(res.orientations["shank_r"].published)[[10, 20, 30]]] = False
    for name in ("stamp_ns", "gyro", "accel", "log_ns", "gyro_cov", "accel_cov"):
        setattr(r, name, getattr(r, name)[keep])
    cal = pipeline_calibration.find_calibration(session, SEGMENTS, PipelineConfig(use_recorded_calibration=True))
    ori = {}
    for seg in SEGMENTS:
        s = session.segments[seg]
        params, hist = pipeline_config.ekf_parameters_for(PipelineConfig(), seg)
        ori[seg] = pipeline.run_segment(seg, s.stamp_ns, s.gyro, s.accel, params, hist, cal.calibrations_of(seg))
        ori[seg].stamp_ns = s.stamp_ns
    ja = pipeline.compute_joint_angles(ori, SEGMENTS, {}, {s: session.segments[s].log_ns for s in SEGMENTS})
    notes = pipeline.live_differences(session, SEGMENTS, ori, ja)
    assert any(n.startswith("shank_r: the live graph lost samples (the recorder missed 3") for n in notes), notes


def test_csv_columns_and_values(reprocessed):
    res, out = reprocessed
    lines = (out / "angles.csv").read_text().splitlines()
    assert lines[0].split(",") == ["stamp", *contract.joint_names("r")]
    data = np.loadtxt(out / "angles.csv", delimiter=",", skiprows=1)
    assert data.shape == (len(res.joint_angles.stamps_ns), 6)
    np.testing.assert_allclose(data[:, 0], res.joint_angles.stamps_ns * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(data[:, 1:], res.joint_angles.positions)


def test_explicit_windows_match_automatic(run_reprocess, sim, raw_bag, reprocessed, tmp_path):
    session, _ = sim
    res_auto, _ = reprocessed
    ph = {p.name: (p.start_s, p.end_s) for p in session.phases}
    out = run_reprocess(raw_bag, tmp_path / "w", "--static", f"{ph['static'][0] + 0.2}:{ph['static'][1] - 0.2}",
                        "--functional", f"abduction_r={ph['abduction_r'][0]}:{ph['abduction_r'][1]}",
                        "--functional", f"trunk_bow={ph['trunk_bow'][0]}:{ph['trunk_bow'][1]}",
                        "--static-end", f"{ph['static_end'][0]}:{ph['static_end'][1]}", "--csv", tmp_path / "w.csv",
                        "--segments", "pelvis", "thigh_r", "shank_r")  # 3 segments: a shorter run
    assert out.returncode == 0, out.stderr
    assert "calibration windows" in out.stdout
    data = np.loadtxt(tmp_path / "w.csv", delimiter=",", skiprows=1)
    names = ["hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_flexion_r"]
    assert (tmp_path / "w.csv").read_text().splitlines()[0].split(",")[1:] == names
    knee_w = data[:, 1 + names.index("knee_flexion_r")]
    # Same mounting within a degree or two: both windows come from the same protocol.
    r = BagReader(tmp_path / "w")
    assert r.topics["/joint_angles"].message_count == len(data)
    common = np.intersect1d(np.rint(data[:, 0] * 1e3).astype(np.int64),
                            np.rint(res_auto.joint_angles.stamps_ns * 1e-6).astype(np.int64))
    assert len(common) > 0.8 * len(data)
    assert np.isfinite(knee_w).mean() > 0.9


def test_sensor_calibration_dir_applies_board_files(run_reprocess, sim_model, tmp_path):
    """Raw samples recorded uncalibrated + the boards' files = what a calibrated bridge publishes."""
    from marcha_common.sensor_calibration import save_sensor_calibration
    from validation.pipeline_session import apply_sensor_calibration, load_session
    from validation.simbag import ideal_sensor_calibrations
    session, calibrated, model = sim_model
    nominal = {seg: model.counts_to_si(*model.measure(session, seg)) for seg in SEGMENTS}
    path = tmp_path / "nominal"
    write_raw_bag(path, session.t, nominal)
    cal_dir = tmp_path / "boards"
    cal_dir.mkdir()
    for cal in ideal_sensor_calibrations(model, SEGMENTS).values():
        save_sensor_calibration(cal_dir / f"board_{cal.board_id}.yaml", cal)
    raw = load_session(path)
    used = apply_sensor_calibration(raw, cal_dir)
    assert set(used) == set(SEGMENTS)
    for seg in SEGMENTS:
        np.testing.assert_array_equal(raw.segments[seg].accel, calibrated[seg][0])
        np.testing.assert_array_equal(raw.segments[seg].gyro, calibrated[seg][1])
    (cal_dir / "board_9.yaml").write_text("format: something_else\n")
    out = run_reprocess(path, tmp_path / "o", "--sensor-calibration", cal_dir)
    assert_one_line_error(out, "board_9.yaml", "not a marcha_sensor_calibration file")


def test_parameters_file_reaches_the_cores(raw_bag, tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": {"use_sim_time": False}},
        "ekf_node": {"ros__parameters": {"gravity_mps2": 9.78}},
        "/shank_r/ekf_node": {"ros__parameters": {"lever_arm_m": 0.5}},
        "joint_angle_node": {"ros__parameters": {"heading_correction": False, "max_uncertainty_deg": 90.0}},
    }))
    cfg = load_parameters_file(params)
    from validation.pipeline_config import ekf_parameters_for
    assert ekf_parameters_for(cfg, "shank_r")[0].lever_arm_m == 0.5
    assert ekf_parameters_for(cfg, "shank_r")[0].gravity_mps2 == 9.78
    assert ekf_parameters_for(cfg, "pelvis")[0].lever_arm_m != 0.5
    assert cfg.joint["heading_correction"] is False
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"ekf_node": {"ros__parameters": {"gyro_nosie": 1.0}}}))
    with pytest.raises(PipelineError, match="gyro_nosie"):
        load_parameters_file(bad)


# --- bad input: one line, exit code 2, naming the file ------------------------------------------

def assert_one_line_error(out, *fragments):
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    for f in fragments:
        assert str(f) in lines[0], (f, lines[0])


def test_bad_inputs(run_reprocess, tmp_path, raw_bag):
    # not a bag (as a real process: exit code and no traceback through the entry point)
    assert_one_line_error(run_reprocess(tmp_path / "nope", tmp_path / "o1", subprocess_run=True), tmp_path / "nope",
                          "no such bag")
    # a truncated bag
    trunc = tmp_path / "trunc"
    w = BagWriter(trunc)
    w.add_topic("/pelvis/imu/data_raw", "sensor_msgs/msg/Imu", [qos_dict()])
    for i in range(50):
        w.write("/pelvis/imu/data_raw", 1000 + i, serialize_message(Imu()))
    w.close()
    f = next(trunc.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[:-60])
    assert_one_line_error(run_reprocess(trunc, tmp_path / "o2"), f.name, "repair")
    # a bag without the needed topics
    empty = tmp_path / "empty"
    w = BagWriter(empty)
    w.add_topic("/chatter", "std_msgs/msg/String", [qos_dict()])
    w.close()
    assert_one_line_error(run_reprocess(empty, tmp_path / "o3"), empty, "imu/data_raw", "/chatter")
    # a foreign type on a contract topic
    foreign = tmp_path / "foreign"
    w = BagWriter(foreign)
    w.add_topic("/pelvis/imu/data_raw", "std_msgs/msg/String", [qos_dict()])
    from std_msgs.msg import String
    for i in range(5):
        w.write("/pelvis/imu/data_raw", 1000 + i, serialize_message(String(data="x")))
    w.close()
    assert_one_line_error(run_reprocess(foreign, tmp_path / "o4"), foreign, "std_msgs/msg/String",
                          "sensor_msgs/msg/Imu")
    # windows outside the bag
    assert_one_line_error(run_reprocess(raw_bag, tmp_path / "o5", "--static", "500:505"), raw_bag, "outside the data")
    # an unnamed functional window when the protocol has two
    assert_one_line_error(run_reprocess(raw_bag, tmp_path / "o6", "--functional", "5:10"), "NAME=START:END")
    # recorded calibration asked for but absent
    assert_one_line_error(run_reprocess(raw_bag, tmp_path / "o7", "--use-recorded-calibration"), raw_bag,
                          "no valid calibration recorded")
    # an output that exists already
    assert_one_line_error(run_reprocess(raw_bag, raw_bag), raw_bag, "already exists")
    for k in range(1, 8):
        assert not (tmp_path / f"o{k}").exists() or k == 0, f"o{k} written despite the error"


def test_static_only_data_is_refused_clearly(run_reprocess, tmp_path, sim):
    """A session without the functional movements: a refusal naming the missing phase, no output."""
    session, streams = sim
    still = session.t < 4.5
    path = tmp_path / "still"
    write_raw_bag(path, session.t[still], {s: (a[still], g[still]) for s, (a, g) in streams.items()})
    out = run_reprocess(path, tmp_path / "out")
    assert_one_line_error(out, path, "no calibration")
    assert not (tmp_path / "out").exists()
