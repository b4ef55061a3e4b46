"""The bag modules' bulk paths (the offline tools' fast I/O): the bags they write are the bags the
per-message paths write, read by rosbags and the mcap library; chunks copied whole stay valid."""
import numpy as np
import pytest
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from marcha_common.cdr import decode_imu_batch, encode_imu_batch
from validation.bag_metadata import qos_dict
from validation.bag_payloads import PayloadBlock
from validation.bag_reader import BagReader
from validation.bag_writer import BagWriter

T0 = 1_765_000_000_000_000_000


def imu_block(n, frame_id, seed):
    rng = np.random.default_rng(seed)
    parts = [rng.normal(size=(n, w)) for w in (4, 9, 3, 9, 3, 9)]
    return encode_imu_batch(T0 + np.arange(n) * 10_000_000, frame_id, *parts), parts


def joint_states(n):
    out = []
    for i in range(n):
        js = JointState(name=["knee_flexion_r"] * (1 + i % 3), position=[0.001 * i] * (1 + i % 3))
        js.header.frame_id = "pelvis"
        out.append(serialize_message(js))
    return out


def all_messages_mcap(bag):
    out = []
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as fh:
            out += [(c.topic, m.log_time, bytes(m.data))
                    for _, c, m in make_reader(fh).iter_messages(log_time_order=True)]
    return out


def all_messages_rosbags(bag):
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as r:
        return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages()]


def write_both(tmp_path, streams, chunk_size=20_000):
    """The same streams written by write_streams and by write() one message at a time."""
    bulk = BagWriter(tmp_path / "bulk", fsync=False, live_metadata=False, chunk_size=chunk_size, bulk=True)
    slow = BagWriter(tmp_path / "slow", fsync=False, live_metadata=False, chunk_size=chunk_size)
    for w in (bulk, slow):
        for topic, type_name, _, _ in streams:
            w.add_topic(topic, type_name, [qos_dict()])
    bulk.write_streams([(t, lt, pl) for t, _, lt, pl in streams])
    merged = sorted(((int(lt[i]), k, i) for k, (_, _, lt, _) in enumerate(streams) for i in range(len(lt))))
    for lt, k, i in merged:
        topic, _, _, pl = streams[k]
        slow.write(topic, lt, pl[i] if isinstance(pl, list) else pl[i].tobytes())
    bulk.close()
    slow.close()
    return tmp_path / "bulk", tmp_path / "slow"


def test_write_streams_equals_message_by_message_writes(tmp_path):
    block, _ = imu_block(500, "thigh_r_imu", 1)
    js = joint_states(200)
    streams = [("/thigh_r/imu/data_raw", "sensor_msgs/msg/Imu", T0 + np.arange(500) * 10_000_000 + 7, block),
               ("/joint_angles", "sensor_msgs/msg/JointState", T0 + np.arange(200) * 25_000_000 + 7, js)]
    bulk, slow = write_both(tmp_path, streams)
    expected = all_messages_mcap(slow)
    assert len(expected) == 700
    assert all_messages_mcap(bulk) == expected
    assert sorted(all_messages_rosbags(bulk)) == sorted(expected)
    rb, rs = BagReader(bulk), BagReader(slow)
    assert {t: i.message_count for t, i in rb.topics.items()} == {t: i.message_count for t, i in rs.topics.items()}
    assert (rb.start_ns, rb.end_ns) == (rs.start_ns, rs.end_ns)
    # the bulk reader gives the same messages per topic, in file order
    got = rb.read_topics()
    assert got["/joint_angles"].payloads.payloads() == js
    assert np.array_equal(got["/thigh_r/imu/data_raw"].payloads.block, block)
    assert np.array_equal(got["/thigh_r/imu/data_raw"].log_ns, streams[0][2])


def test_read_topics_decodes_as_rclpy_and_flags_copyable_chunks(tmp_path):
    a, parts = imu_block(400, "pelvis_imu", 2)
    b, _ = imu_block(400, "thigh_r_imu", 3)
    w = BagWriter(tmp_path / "raw", fsync=False, live_metadata=False, chunk_size=30_000, bulk=True)
    w.add_topic("/pelvis/imu/data_raw", "sensor_msgs/msg/Imu", [qos_dict()])
    w.add_topic("/thigh_r/imu/data_raw", "sensor_msgs/msg/Imu", [qos_dict()])
    w.add_topic("/joint_angles", "sensor_msgs/msg/JointState", [qos_dict()])
    lt = T0 + np.arange(400) * 10_000_000
    # a joint state among the samples: its chunk is mixed, not copyable
    w.write_streams([("/pelvis/imu/data_raw", lt, a), ("/thigh_r/imu/data_raw", lt + 1, b),
                     ("/joint_angles", lt[200:201] + 2, joint_states(1))])
    w.close()
    r = BagReader(tmp_path / "raw")
    r.threads = 2
    got = r.read_topics(["/pelvis/imu/data_raw", "/thigh_r/imu/data_raw"],
                        verbatim={"/pelvis/imu/data_raw", "/thigh_r/imu/data_raw"},
                        decode={"/pelvis/imu/data_raw": decode_imu_batch})
    imu = decode_imu_batch(got["/pelvis/imu/data_raw"].payloads)
    from sensor_msgs.msg import Imu
    m = deserialize_message(a[123].tobytes(), Imu)
    assert imu.gyro[123].tolist() == [m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]
    assert np.array_equal(imu.accel_cov, parts[5]) and imu.frame_id == "pelvis_imu"
    dec = got["/pelvis/imu/data_raw"].decoded
    assert np.array_equal(np.concatenate([d.gyro for d in dec]), parts[2])
    plan = r.verbatim_chunks
    assert plan.chunks and set(plan.channel_ids) == {"/pelvis/imu/data_raw", "/thigh_r/imu/data_raw"}
    flags = got["/pelvis/imu/data_raw"].verbatim
    assert flags.any() and not flags[200] and not flags.all()
    # exactly the chunk holding the joint state is left out of the plan
    mixed = [ci for _, ci in plan.chunks if ci.message_start_time <= lt[200] + 2 <= ci.message_end_time]
    assert not mixed and sum(len(m) for m in got.values()) == 800
    assert len(plan.chunks) == len(BagReader(tmp_path / "raw")._summaries[0].chunk_indexes) - 1


def test_copied_chunks_make_a_valid_bag(tmp_path):
    a, _ = imu_block(600, "pelvis_imu", 4)
    w = BagWriter(tmp_path / "raw", fsync=False, live_metadata=False, chunk_size=40_000, bulk=True)
    w.add_topic("/pelvis/imu/data_raw", "sensor_msgs/msg/Imu", [qos_dict(depth=200)])
    w.write_streams([("/pelvis/imu/data_raw", T0 + np.arange(600) * 10_000_000, a)])
    w.close()
    r = BagReader(tmp_path / "raw")
    got = r.read_topics(verbatim={"/pelvis/imu/data_raw"})
    plan = r.verbatim_chunks
    assert len(plan.chunks) > 2 and got["/pelvis/imu/data_raw"].verbatim.all()
    out = BagWriter(tmp_path / "out", fsync=False, live_metadata=False, chunk_size=40_000, bulk=True)
    out.add_topic("/joint_angles", "sensor_msgs/msg/JointState", [qos_dict()])   # takes id 1 first...
    out.add_topic("/pelvis/imu/data_raw", "sensor_msgs/msg/Imu", [qos_dict(depth=200)],
                  channel_id=plan.channel_ids["/pelvis/imu/data_raw"])
    # ...so the raw topic cannot get its id: nothing is copied, the caller writes the messages
    assert out.copy_chunks(plan) == 0
    out.close()
    out = BagWriter(tmp_path / "out2", fsync=False, live_metadata=False, chunk_size=40_000, bulk=True)
    out.add_topic("/pelvis/imu/data_raw", "sensor_msgs/msg/Imu", [qos_dict(depth=200)],
                  channel_id=plan.channel_ids["/pelvis/imu/data_raw"])
    out.add_topic("/joint_angles", "sensor_msgs/msg/JointState", [qos_dict()])
    assert out.copy_chunks(plan) == 600
    js = joint_states(50)
    out.write_streams([("/joint_angles", T0 + np.arange(50) * 100_000_000 + 3, js)])   # overlapping chunks
    out.close()
    msgs = all_messages_mcap(tmp_path / "out2")
    assert [m[2] for m in msgs if m[0] == "/pelvis/imu/data_raw"] == [row.tobytes() for row in a]
    assert [m[2] for m in msgs if m[0] == "/joint_angles"] == js
    assert [m[1] for m in msgs] == sorted(m[1] for m in msgs)
    rb = all_messages_rosbags(tmp_path / "out2")
    assert [m[1] for m in rb] == sorted(m[1] for m in rb) and len(rb) == 650
    info = BagReader(tmp_path / "out2").topics
    assert info["/pelvis/imu/data_raw"].message_count == 600 and info["/joint_angles"].message_count == 50


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_lazy_payloads_and_compression_threads(tmp_path, compression):
    block, _ = imu_block(3000, "foot_r_imu", 5)
    calls = []

    def rows(idx):
        calls.append(len(idx))
        return block[idx]
    w = BagWriter(tmp_path / "b", compression=compression, fsync=False, live_metadata=False, chunk_size=50_000,
                  bulk=True)
    w.compression_threads = 2
    w.add_topic("/foot_r/imu/data", "sensor_msgs/msg/Imu", [qos_dict()])
    w.write_streams([("/foot_r/imu/data", T0 + np.arange(3000), PayloadBlock.lazy(3000, block.shape[1], rows))])
    w.close()
    assert len(calls) > 5 and max(calls) < 3000   # encoded chunk by chunk
    assert [m[2] for m in all_messages_mcap(tmp_path / "b")] == [r.tobytes() for r in block]
