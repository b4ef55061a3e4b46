"""Bag I/O: rosbag2 MCAP writing/reading, readable by rosbags and the mcap library; repair; errors."""
import subprocess
import sys

import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Imu, JointState

from marcha_common.cdr import decode_imu_batch, header_stamp_ns
from validation.bag_metadata import BagError, qos_dict
from validation.bag_reader import BagReader
from validation.bag_repair import repair_bag
from validation.bag_writer import BagWriter

IMU_TOPIC = "/thigh_r/imu/data_raw"
CAL_TOPIC = "/thigh_r/calibration"


def imu_msg(i: int, frame_id: str = "thigh_r_imu") -> Imu:
    m = Imu()
    m.header.frame_id = frame_id
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(1_700_000_000_000_000_000 + i * 10_000_000, 10**9)
    m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = 0.01 * i, -0.5, np.pi
    m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = 0.1, 0.2 * i, 9.81
    m.orientation.w = 1.0
    m.angular_velocity_covariance[0] = 1e-4 * i
    return m


def write_bag(path, n=300, compression="zstd", **kw):
    """A bag with n Imu samples at 100 Hz, n JointState and one latched calibration-like message."""
    w = BagWriter(path, compression=compression, **kw)
    w.add_topic(IMU_TOPIC, "sensor_msgs/msg/Imu", [qos_dict(depth=200)])
    w.add_topic("/joint_angles", "sensor_msgs/msg/JointState", [qos_dict(depth=10)])
    w.add_topic(CAL_TOPIC, "geometry_msgs/msg/QuaternionStamped",
                [qos_dict(depth=1, durability="transient_local")])
    from geometry_msgs.msg import QuaternionStamped
    cal = QuaternionStamped()
    cal.quaternion.x, cal.quaternion.w = 0.6, 0.8
    sent = []
    t0 = 1_700_000_000_000_000_000
    d = serialize_message(cal)  # serialize once: padding bytes are not deterministic
    w.write(CAL_TOPIC, t0, d)
    sent.append((CAL_TOPIC, t0, d))
    for i in range(n):
        d = serialize_message(imu_msg(i))
        w.write(IMU_TOPIC, t0 + i * 10_000_000 + 1, d)
        sent.append((IMU_TOPIC, t0 + i * 10_000_000 + 1, d))
        js = JointState(name=["knee_flexion_r"], position=[0.001 * i])
        js.header.stamp = imu_msg(i).header.stamp
        d = serialize_message(js)
        w.write("/joint_angles", t0 + i * 10_000_000 + 2, d)
        sent.append(("/joint_angles", t0 + i * 10_000_000 + 2, d))
    return w, sent


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_roundtrip_rosbags_and_mcap_read_equal_contents(tmp_path, compression):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    bag = tmp_path / "b"
    w, sent = write_bag(bag, compression=compression)
    w.add_metadata("marcha_session", {"json": '{"subject_id": "S01"}'})
    w.close()

    with Reader(bag) as r:  # rosbags' rosbag2 reader: metadata.yaml + storage plugin
        assert r.message_count == len(sent)
        assert {c.topic: c.msgcount for c in r.connections} == {IMU_TOPIC: 300, "/joint_angles": 300, CAL_TOPIC: 1}
        got = [(c.topic, t, bytes(d)) for c, t, d in r.messages()]
    assert sorted(got) == sorted(sent)

    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([bag], default_typestore=ts) as ar:
        conn = [c for c in ar.connections if c.topic == CAL_TOPIC][0]
        assert conn.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        gyro_x = [ar.deserialize(d, c.msgtype).angular_velocity.x
                  for c, _, d in ar.messages(connections=[c for c in ar.connections if c.topic == IMU_TOPIC])]
    np.testing.assert_array_equal(gyro_x, 0.01 * np.arange(300))

    mcap_files = sorted(bag.glob("*.mcap"))
    assert len(mcap_files) == 1
    with open(mcap_files[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        decoded = [(c.topic, m.log_time, d) for _, c, m, d in reader.iter_decoded_messages()]
        schemas = {s.name: s.encoding for s in reader.get_summary().schemas.values()}
    assert schemas["sensor_msgs/msg/Imu"] == "ros2msg"
    acc_y = [d.linear_acceleration.y for t, _, d in decoded if t == IMU_TOPIC]
    np.testing.assert_allclose(acc_y, 0.2 * np.arange(300), rtol=0, atol=0)
    knee = [d.position[0] for t, _, d in decoded if t == "/joint_angles"]
    np.testing.assert_array_equal(knee, 0.001 * np.arange(300))

    ours = BagReader(bag)
    assert ours.message_count == len(sent)
    assert ours.session_info() == {"subject_id": "S01"}
    assert sorted((m.topic, m.log_time_ns, m.data) for m in ours.messages()) == sorted(sent)
    # the fast file-order path reads the same messages, in the order they were written
    assert [(m.topic, m.log_time_ns, m.data) for m in ours.messages(ordered=False)] == sent
    assert [m.log_time_ns for m in ours.messages([IMU_TOPIC], ordered=False)] == \
        [t for topic, t, _ in sent if topic == IMU_TOPIC]


def test_corrupt_chunk_is_named_not_silently_skipped(tmp_path):
    bag = tmp_path / "b"
    w, sent = write_bag(bag, n=500, compression="none", chunk_size=20_000)
    w.close()
    f = bag / "b_0.mcap"
    data = bytearray(f.read_bytes())
    from mcap.reader import make_reader
    with open(f, "rb") as fh:
        chunk = make_reader(fh).get_summary().chunk_indexes[1]
    data[chunk.chunk_start_offset + chunk.chunk_length - 50] ^= 0xFF  # one flipped byte in a message
    f.write_bytes(bytes(data))
    for ordered in (True, False):
        with pytest.raises(BagError) as err:
            list(BagReader(bag).messages(ordered=ordered))
        assert "b_0.mcap" in str(err.value) and ("CRC" in str(err.value) or "crc" in str(err.value))


def test_metadata_yaml_is_ros2_bag_info_v9(tmp_path):
    bag = tmp_path / "b"
    w, sent = write_bag(bag, n=50)
    w.close()
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == len(sent) == 101
    assert info["relative_file_paths"] == ["b_0.mcap"]
    assert info["files"][0]["message_count"] == 101
    times = [t for _, t, _ in sent]
    assert info["starting_time"]["nanoseconds_since_epoch"] == min(times)
    assert info["duration"]["nanoseconds"] == max(times) - min(times)
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics[IMU_TOPIC]["message_count"] == 50
    md = topics[CAL_TOPIC]["topic_metadata"]
    assert md["type"] == "geometry_msgs/msg/QuaternionStamped" and md["serialization_format"] == "cdr"
    assert md["offered_qos_profiles"][0]["durability"] == "transient_local"
    assert md["type_description_hash"].startswith("RIHS01_")


def test_metadata_written_at_open_and_flush(tmp_path):
    bag = tmp_path / "b"
    w = BagWriter(bag, flush_period_s=0.5)
    assert (bag / "metadata.yaml").is_file()  # a killed recorder still leaves a bag directory
    w.add_topic(IMU_TOPIC, "sensor_msgs/msg/Imu")
    for i in range(10):
        w.write(IMU_TOPIC, 1000 + i, serialize_message(imu_msg(i)))
    w.flush()
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == 10
    w.close()


def test_split_by_size_and_duration(tmp_path):
    from rosbags.rosbag2 import Reader
    bag = tmp_path / "size"
    w, sent = write_bag(bag, n=2000, compression="none", split_size_bytes=200_000, chunk_size=50_000)
    w.close()
    files = sorted(bag.glob("*.mcap"))
    assert len(files) >= 3
    with Reader(bag) as r:
        assert r.message_count == len(sent)
        assert sorted((c.topic, t, bytes(d)) for c, t, d in r.messages()) == sorted(sent)
    bag = tmp_path / "dur"
    w, sent = write_bag(bag, n=1000, split_duration_s=3.0)  # 10 s of data
    w.close()
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert len(info["relative_file_paths"]) == 4
    assert all(f["duration"]["nanoseconds"] < 3e9 for f in info["files"])
    assert sum(f["message_count"] for f in info["files"]) == len(sent)
    assert BagReader(bag).message_count == len(sent)


@pytest.mark.parametrize("frame_id", ["", "a", "thigh_r_imu", "x" * 13])
def test_decode_imu_matches_rclpy(frame_id):
    msgs = [imu_msg(i, frame_id) for i in range(7)]
    datas = [serialize_message(m) for m in msgs]
    arr = decode_imu_batch(datas)
    for i in range(len(msgs)):
        back = deserialize_message(datas[i], Imu)
        assert arr.stamp_ns[i] == back.header.stamp.sec * 10**9 + back.header.stamp.nanosec
        assert header_stamp_ns(datas[i]) == arr.stamp_ns[i]
        assert list(arr.gyro[i]) == [back.angular_velocity.x, back.angular_velocity.y, back.angular_velocity.z]
        assert list(arr.accel[i]) == [back.linear_acceleration.x, back.linear_acceleration.y,
                                      back.linear_acceleration.z]
    assert arr.frame_id == frame_id
    mixed = decode_imu_batch([serialize_message(imu_msg(0, "a")), serialize_message(imu_msg(1, "abcdefghijk"))])
    assert list(mixed.gyro[:, 0]) == [0.0, 0.01]


def test_truncated_bag_is_refused_then_repaired(tmp_path):
    bag = tmp_path / "b"
    w, sent = write_bag(bag, n=3000, compression="lz4", chunk_size=20_000)
    w.close()
    f = bag / "b_0.mcap"
    data = f.read_bytes()
    cut = int(len(data) * 0.6)
    from mcap.reader import make_reader
    with open(f, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    assert len(complete) < len(chunks)
    expected = sorted(s for s in sent if s[1] <= complete[-1].message_end_time)
    f.write_bytes(data[:cut])  # a torn tail, mid-chunk
    with pytest.raises(BagError) as err:
        BagReader(bag)
    assert "b_0.mcap" in str(err.value) and "repair" in str(err.value)
    reports = repair_bag(bag)
    assert reports[0].problem and reports[0].torn_bytes > 0
    r = BagReader(bag)
    got = sorted((m.topic, m.log_time_ns, m.data) for m in r.messages())
    assert got == expected  # every complete chunk, nothing invented
    assert len(got) > 0.5 * len(sent)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == len(got)
    assert (bag / "b_0.mcap.orig").is_file()
    from rosbags.rosbag2 import Reader
    with Reader(bag) as rr:
        assert rr.message_count == len(got)


@pytest.mark.parametrize("content, problem", [(b"", "not an MCAP file"), (b"garbage" * 100, "not an MCAP file"),
                                              (b"\x89MCAP0\r\n" + b"\x00" * 100, "truncated")])
def test_corrupt_files_named_clearly(tmp_path, content, problem):
    f = tmp_path / "bad.mcap"
    f.write_bytes(content)
    with pytest.raises(BagError) as err:
        BagReader(f)
    assert str(f) in str(err.value) and problem in str(err.value)


def test_missing_bag_and_missing_file(tmp_path):
    with pytest.raises(BagError, match="no such bag"):
        BagReader(tmp_path / "nope")
    bag = tmp_path / "b"
    w, _ = write_bag(bag, n=5)
    w.close()
    (bag / "b_0.mcap").unlink()
    with pytest.raises(BagError, match="missing"):
        BagReader(bag)


def test_unwritable_path_is_a_clear_error(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(BagError, match="cannot create the bag directory"):
        BagWriter(blocker / "bag")
    bag = tmp_path / "exists"
    bag.mkdir()
    with pytest.raises(BagError, match="already exists"):
        BagWriter(bag)


DISK_FULL_SCRIPT = r"""
import resource, signal, sys
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu
from validation.bag_metadata import BagError
from validation.bag_writer import BagWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # over the limit write() fails with EFBIG like ENOSPC
resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))
w = BagWriter(sys.argv[1], compression="none", chunk_size=10_000)
w.add_topic("/pelvis/imu/data_raw", "sensor_msgs/msg/Imu")
d = serialize_message(Imu())
n = 0
try:
    for i in range(100000):
        w.write("/pelvis/imu/data_raw", 1000 + i, d)
        n += 1
except BagError as exc:
    print("ERR", exc)
    print("N", n)
"""


def test_disk_full_keeps_what_was_written(tmp_path):
    bag = tmp_path / "full"
    out = subprocess.run([sys.executable, "-c", DISK_FULL_SCRIPT, str(bag)], capture_output=True, text=True,
                         timeout=60)
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines())
    assert "failed" in lines["ERR"] and str(bag) in lines["ERR"], out.stderr
    written = int(lines["N"])
    assert written > 500
    repair_bag(bag)
    recovered = BagReader(bag).message_count
    # all but the chunk that did not fit (10 kB of ~340-byte messages = ~30 messages)
    assert written - 40 <= recovered <= written
