"""RecorderNode over real DDS: live messages → bag read back by rosbags and mcap; SIGKILL recovery."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
import yaml
from geometry_msgs.msg import QuaternionStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import String

from diagnostic_msgs.msg import DiagnosticArray

from marcha_common.testing import spin_until
from marcha_common.qos import CALIBRATION_QOS, DIAGNOSTICS_QOS, IMU_QOS, JOINT_ANGLES_QOS
from marcha_common.parameters import ParameterError
from validation.bag_reader import BagReader
from validation.record import RecorderNode


def make_imu(i, frame="pelvis_imu"):
    m = Imu()
    m.header.frame_id = frame
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(5_000_000_000 + i * 10_000_000, 10**9)
    m.angular_velocity.x = 0.001 * i
    m.linear_acceleration.z = 9.81 + 1e-3 * i
    m.orientation.w = 1.0
    return m


def test_records_live_topics_readable_by_rosbags_and_mcap(ctx, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    src = rclpy.create_node("fake_rig", context=ctx)
    imu_pub = src.create_publisher(Imu, "/pelvis/imu/data_raw", IMU_QOS)
    cal_pub = src.create_publisher(QuaternionStamped, "/pelvis/calibration", CALIBRATION_QOS)
    ja_pub = src.create_publisher(JointState, "/joint_angles", JOINT_ANGLES_QOS)
    other_pub = src.create_publisher(String, "/chatter", 10)
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    # a best-effort publisher: a reliable reader would never match it, the recorder adapts
    be_pub = src.create_publisher(Imu, "/foot_r/imu/data",
                                  QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    cal = QuaternionStamped()
    cal.header.frame_id = "pelvis"
    cal.quaternion.z, cal.quaternion.w = 0.6, 0.8
    cal_pub.publish(cal)  # latched before the recorder exists: must still be recorded

    bag = tmp_path / "session"
    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter("output", value=str(bag)), Parameter("subject_id", value="S07"),
        Parameter("session_id", value="walk-2"), Parameter("board_ids", value=[1, 2, 3, 4]),
        Parameter("firmware_versions", value=["1.2.0"] * 4), Parameter("discovery_period_s", value=0.1),
        Parameter("max_bag_duration_s", value=0.3)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(rec)
    assert spin_until(ex, lambda: imu_pub.get_subscription_count() > 0 and ja_pub.get_subscription_count() > 0
                      and "/pelvis/calibration" in rec.counts and rec.counts["/pelvis/calibration"] > 0
                      and "/foot_r/imu/data" in rec.counts, 10.0)
    n = 150
    for i in range(n):
        imu_pub.publish(make_imu(i))
        ja_pub.publish(JointState(name=["hip_flexion_r"], position=[0.01 * i]))
        other_pub.publish(String(data="not recorded"))
        be_pub.publish(make_imu(i, "foot_r"))
        spin_until(ex, lambda: False, 0.005)  # 200 Hz: the contract's KEEP_LAST 10 writer is not a burst buffer
    assert spin_until(ex, lambda: rec.counts.get("/pelvis/imu/data_raw") == n
                      and rec.counts.get("/joint_angles") == n, 10.0), rec.counts
    rec.close()
    ex.shutdown()
    rec.destroy_node()
    src.destroy_node()

    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([bag], default_typestore=ts) as ar:
        by_topic = {}
        for c, _t, d in ar.messages():
            by_topic.setdefault(c.topic, []).append(ar.deserialize(d, c.msgtype))
        qos = {c.topic: c.ext.offered_qos_profiles for c in ar.connections}
    assert "/chatter" not in by_topic
    np.testing.assert_array_equal([m.angular_velocity.x for m in by_topic["/pelvis/imu/data_raw"]],
                                  0.001 * np.arange(n))
    assert [m.header.stamp.nanosec for m in by_topic["/pelvis/imu/data_raw"]][:3] == [0, 10_000_000, 20_000_000]
    np.testing.assert_array_equal([m.position[0] for m in by_topic["/joint_angles"]], 0.01 * np.arange(n))
    assert len(by_topic["/pelvis/calibration"]) == 1 and by_topic["/pelvis/calibration"][0].quaternion.z == 0.6
    assert qos["/pelvis/calibration"][0].durability.name == "TRANSIENT_LOCAL"
    assert qos["/joint_angles"][0].reliability.name == "RELIABLE"
    assert qos["/foot_r/imu/data"][0].reliability.name == "BEST_EFFORT"
    assert len(by_topic["/foot_r/imu/data"]) > 0.9 * n  # loopback: best effort loses (almost) nothing
    info = json.loads(by_topic["/session_info"][0].data)
    assert info["subject_id"] == "S07" and info["rig"][2]["board_id"] == 3

    files = sorted(bag.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    assert len(files) >= 2, "max_bag_duration_s did not split the bag"
    decoded = {}
    for path in files:
        with open(path, "rb") as f:
            for _, c, _, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                decoded.setdefault(c.topic, []).append(d)
    assert set(decoded) == set(by_topic)
    assert {t: len(v) for t, v in decoded.items()} == {t: len(v) for t, v in by_topic.items()}
    assert [m.linear_acceleration.z for m in decoded["/pelvis/imu/data_raw"]] == \
        [m.linear_acceleration.z for m in by_topic["/pelvis/imu/data_raw"]]
    assert [list(m.position) for m in decoded["/joint_angles"]] == [list(m.position) for m in by_topic["/joint_angles"]]

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts["/pelvis/imu/data_raw"] == n and counts["/joint_angles"] == n and counts["/pelvis/calibration"] == 1
    assert meta["message_count"] == sum(counts.values())
    assert BagReader(bag).session_info()["session_id"] == "walk-2"


def test_reports_a_topic_that_stops_flowing_and_its_return(ctx, tmp_path):
    """A flowing topic whose publisher goes away (a killed process) is a WARN on /diagnostics
    from the recorder naming it, within its stall limit; OK again when it flows."""
    from diagnostic_msgs.msg import DiagnosticArray

    from marcha_common.qos import DIAGNOSTICS_QOS
    src = rclpy.create_node("fake_fusion", context=ctx)
    pub = src.create_publisher(Imu, "/thigh_r/imu/data", IMU_QOS)
    statuses = []   # (monotonic s, level, message) of the recorder's flow status
    src.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.extend(
        (time.monotonic(), s.level[0], s.message) for s in m.status if s.name == "recorder: topic flow"),
        DIAGNOSTICS_QOS)
    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter("output", value=str(tmp_path / "flow")), Parameter("discovery_period_s", value=0.1),
        Parameter("flow_stall_periods", value=20.0), Parameter("flow_min_stall_s", value=0.1)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(rec)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0 and "/thigh_r/imu/data" in rec.counts, 10.0)
        sent = []
        timer = src.create_timer(0.01, lambda: (pub.publish(make_imu(len(sent), "thigh_r")),
                                                sent.append(time.monotonic())))   # 100 Hz
        assert spin_until(ex, lambda: len(sent) >= 150, 10.0)
        timer.cancel()
        t_stop = sent[-1]
        rate = (len(sent) - 1) / (sent[-1] - sent[0])
        assert spin_until(ex, lambda: any(lv == 1 and t > t_stop for t, lv, _ in statuses), 5.0), statuses[-3:]
        t_warn, _, text = next(x for x in statuses if x[1] == 1 and x[0] > t_stop)
        assert "/thigh_r/imu/data" in text
        said_hz = float(text.split("(was ")[1].split(" Hz")[0])
        assert said_hz == pytest.approx(rate, rel=0.3)
        # 20 periods + the check period (50 ms); generous for a loaded host
        assert 15.0 / rate < t_warn - t_stop < 20.0 / rate + 0.4
        pub.publish(make_imu(len(sent), "thigh_r"))
        assert spin_until(ex, lambda: statuses[-1][1] == 0 and statuses[-1][0] > t_warn, 5.0)
        assert rec._flow.returns == 1
    finally:
        rec.close()
        ex.shutdown()
        rec.destroy_node()
        src.destroy_node()


def test_explicit_topic_list_and_bad_parameters(ctx, tmp_path):
    with pytest.raises(ParameterError, match="'topics'"):
        RecorderNode(context=ctx, parameter_overrides=[Parameter("output", value=str(tmp_path / "a")),
                                                       Parameter("topics", value=["relative/name"])])
    with pytest.raises(ParameterError, match="'segments'"):
        RecorderNode(context=ctx, parameter_overrides=[Parameter("output", value=str(tmp_path / "b")),
                                                       Parameter("segments", value=["pelvis", "arm"])])
    with pytest.raises(ParameterError, match="'compression'"):
        RecorderNode(context=ctx, parameter_overrides=[Parameter("output", value=str(tmp_path / "c")),
                                                       Parameter("compression", value="bz2")])
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ParameterError, match="'output'.*cannot create"):
        RecorderNode(context=ctx, parameter_overrides=[Parameter("output", value=str(blocker / "bag"))])


def test_record_cli_bad_output_exits_2(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = subprocess.run([sys.executable, "-m", "validation.record", "--ros-args", "-p",
                          f"output:={blocker}/bag"], capture_output=True, text=True, timeout=60, env=os.environ)
    assert out.returncode == 2
    assert "cannot create the bag directory" in out.stderr and "Traceback" not in out.stderr


def test_sigkill_recovery(ctx, tmp_path):
    """A recorder subprocess killed with SIGKILL: repair recovers everything but the last second."""
    bag = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "validation.record", "--ros-args",
                             "-p", f"output:={bag}", "-p", "flush_period_s:=0.5",
                             "-p", "discovery_period_s:=0.1", "-p", "compression:=lz4"],
                            env=os.environ, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        node = rclpy.create_node("fake_pelvis", context=ctx)
        pub = node.create_publisher(Imu, "/pelvis/imu/data_raw", IMU_QOS)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 20.0), "recorder never subscribed"
        time.sleep(0.5)  # let the reliable reader match fully
        sent_at = []
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < 3.0:  # 3 s at 200 Hz
            pub.publish(make_imu(i))
            sent_at.append(time.monotonic())
            i += 1
            time.sleep(0.005)
        kill_time = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        ex.shutdown()
        node.destroy_node()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    from validation.bag_metadata import BagError
    with pytest.raises(BagError, match="repair"):
        BagReader(bag)  # no footer yet
    out = subprocess.run([sys.executable, "-m", "validation.repair", str(bag)], capture_output=True, text=True,
                         timeout=60, env=os.environ)
    assert out.returncode == 0 and "repaired" in out.stdout, out.stderr
    assert (bag / f"{bag.name}_0.mcap.orig").is_file()
    again = subprocess.run([sys.executable, "-m", "validation.repair", str(bag)], capture_output=True, text=True,
                           timeout=60, env=os.environ)
    assert again.returncode == 0 and "intact" in again.stdout
    bad = subprocess.run([sys.executable, "-m", "validation.repair", str(tmp_path / "nothing")], capture_output=True,
                         text=True, timeout=60, env=os.environ)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "nothing" in bad.stderr
    r = BagReader(bag)
    msgs = [m for m in r.messages(["/pelvis/imu/data_raw"])]
    from marcha_common.cdr import header_stamp_ns
    got = sorted((header_stamp_ns(m.data) - 5_000_000_000) // 10_000_000 for m in msgs)
    assert got == list(range(len(got))), "recovered messages are not a gap-free prefix"
    sent_before = sum(1 for t in sent_at if t <= kill_time - 1.0)
    assert sent_before <= len(got) <= len(sent_at), (len(got), sent_before, len(sent_at))
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == r.message_count


def test_second_publisher_and_backwards_stamps_are_flagged_in_the_bag(ctx, tmp_path):
    from mcap.reader import make_reader

    from marcha_common.stream_isolation import gid_hex
    from validation.record import PUBLISHERS_FLAG_NAME, STAMPS_FLAG_NAME

    src = rclpy.create_node("rig_a", context=ctx)
    pub = src.create_publisher(Imu, "/shank_r/imu/data_raw", IMU_QOS)
    bag = tmp_path / "mixed"
    rec = RecorderNode(context=ctx, parameter_overrides=[Parameter("output", value=str(bag)),
                                                        Parameter("discovery_period_s", value=0.1)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(rec)
    diag = []
    src.create_subscription(DiagnosticArray, "/diagnostics", diag.append, DIAGNOSTICS_QOS)
    other = rclpy.create_node("rig_b", context=ctx)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
        order = [0, 1, 2, 3, 1, 4, 5]                       # a sample from the past at the 5th
        for i in order:
            pub.publish(make_imu(i, "shank_r_imu"))
            spin_until(ex, lambda: False, 0.01)
        assert spin_until(ex, lambda: rec.counts.get("/shank_r/imu/data_raw") == len(order), 10.0), rec.counts
        assert rec.stamps_backwards == {"/shank_r/imu/data_raw": 1}
        other.create_publisher(Imu, "/shank_r/imu/data_raw", IMU_QOS)
        ex.add_node(other)
        assert spin_until(ex, lambda: src.count_publishers("/shank_r/imu/data_raw") == 2, 10.0)
        gids = {gid_hex(i.endpoint_gid) for i in src.get_publishers_info_by_topic("/shank_r/imu/data_raw")}

        def reported():
            return any(s.name.endswith("publishers /shank_r/imu/data_raw") and s.level == bytes([2])
                       and all(g in s.message for g in gids) for arr in diag for s in arr.status)
        assert len(gids) == 2 and spin_until(ex, reported, 10.0)
        assert any(s.name.endswith(": stamps") and s.level == bytes([2]) for arr in diag for s in arr.status)
    finally:
        rec.close()
        ex.shutdown()
        for n in (rec, src, other):
            n.destroy_node()
    flags = {}
    with open(next(bag.glob("*.mcap")), "rb") as f:
        for rec_md in make_reader(f).iter_metadata():
            flags.setdefault(rec_md.name, []).append(dict(rec_md.metadata))
    (stamps,) = flags[f"{STAMPS_FLAG_NAME}:/shank_r/imu/data_raw"]
    assert stamps["topic"] == "/shank_r/imu/data_raw"
    assert int(stamps["stamp_ns"]) == 5_010_000_000 and int(stamps["previous_ns"]) == 5_030_000_000
    pubs = flags[f"{PUBLISHERS_FLAG_NAME}:/shank_r/imu/data_raw"][-1]
    assert pubs["topic"] == "/shank_r/imu/data_raw" and pubs["publishers"] == "2"
    assert {k[len("gid "):] for k in pubs if k.startswith("gid ")} == gids
    assert set(pubs.values()) >= {"/rig_a", "/rig_b"}
    # Every sample is recorded, the one from the past too.
    assert BagReader(bag).topics["/shank_r/imu/data_raw"].message_count == len(order)
