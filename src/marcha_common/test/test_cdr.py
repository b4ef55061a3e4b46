"""marcha_common.cdr against rclpy's own serialiser (real type support, no ROS graph)."""
import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu

from marcha_common import cdr

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


def _message(sec, nanosec, frame_id, values):
    m = Imu()
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec
    m.header.frame_id = frame_id
    m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = values[0:4]
    m.orientation_covariance = list(values[4:13])
    m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = values[13:16]
    m.angular_velocity_covariance = list(values[16:25])
    m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = values[25:28]
    m.linear_acceleration_covariance = list(values[28:37])
    return m


def _same(a, b):
    return len(a) == len(b) and all((math.isnan(x) and math.isnan(y)) or x == y for x, y in zip(a, b))


@settings(max_examples=300, deadline=None)
@given(sec=st.integers(-2**31, 2**31 - 1), nanosec=st.integers(0, 2**32 - 1),
       # a ROS string is a C string
       frame_id=st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40),
       values=st.lists(floats, min_size=37, max_size=37))
def test_decode_matches_rclpy_serialisation(sec, nanosec, frame_id, values):
    m = _message(sec, nanosec, frame_id, values)
    data = serialize_message(m)
    got = cdr.decode_imu(data)
    assert got is not None
    g_sec, g_ns, g_frame, g_values = got
    assert (g_sec, g_ns) == (sec, nanosec)
    assert g_frame.decode("utf-8") == frame_id
    assert _same(g_values, values)
    # The fallback for other encodings gives the same tuple from the message itself.
    f_sec, f_ns, f_frame, f_values = cdr.imu_fields(m)
    assert (f_sec, f_ns, f_frame) == (sec, nanosec, g_frame) and _same(f_values, values)
    assert _same(g_values[cdr.ORIENTATION], values[0:4])
    assert _same(g_values[cdr.LINEAR_ACCELERATION_COVARIANCE], values[28:37])


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=400))
def test_arbitrary_bytes_never_raise(data):
    got = cdr.decode_imu(b"\x00\x01\x00\x00" + data)
    assert got is None or len(got[3]) == 37


def test_truncated_and_foreign_encodings_are_refused():
    data = serialize_message(_message(1, 2, "thigh_r", [0.5] * 37))
    for n in range(len(data)):
        assert cdr.decode_imu(data[:n]) is None          # every truncation is refused
    assert cdr.decode_imu(b"\x00\x00" + data[2:]) is None   # big-endian CDR: the fallback's job
    assert cdr.decode_imu(b"\x00\x07" + data[2:]) is None   # XCDR2
    # A frame_id length pointing past the end.
    bad = data[:12] + struct.pack("<I", 10_000) + data[16:]
    assert cdr.decode_imu(bad) is None


# --- encoders: what rclpy's own deserialiser (Fast CDR) reads back --------------------------
texts = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=24)


@settings(max_examples=300, deadline=None)
@given(sec=st.integers(-2**31, 2**31 - 1), nanosec=st.integers(0, 2**32 - 1), frame_id=texts,
       values=st.lists(floats, min_size=37, max_size=37))
def test_encode_imu_is_read_back_by_rclpy(sec, nanosec, frame_id, values):
    from rclpy.serialization import deserialize_message
    data = cdr.encode_imu(sec, nanosec, frame_id.encode(), values)
    m = deserialize_message(data, Imu)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (sec, nanosec, frame_id)
    assert _same(cdr.imu_fields(m)[3], values)
    # And it is the layout the decoder reads (the EKF's output is the joint-angle node's input).
    assert _same(cdr.decode_imu(data)[3], values)


@settings(max_examples=300, deadline=None)
@given(sec=st.integers(-2**31, 2**31 - 1), nanosec=st.integers(0, 2**32 - 1), frame_id=texts,
       names=st.lists(texts, max_size=12), position=st.lists(floats, max_size=12),
       velocity=st.lists(floats, max_size=3), effort=st.lists(floats, max_size=12))
def test_encode_joint_state_is_read_back_by_rclpy(sec, nanosec, frame_id, names, position, velocity, effort):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    data = cdr.encode_joint_state(sec, nanosec, frame_id.encode(), cdr.encode_string_sequence(names),
                                  position, velocity, effort)
    m = deserialize_message(data, JointState)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (sec, nanosec, frame_id)
    assert list(m.name) == names
    assert _same(list(m.position), position)
    assert _same(list(m.velocity), velocity)
    assert _same(list(m.effort), effort)


# --- the batch forms (offline tools): rclpy reads them, and they are the single-message bytes ---

def test_batch_encoders_decode_as_rclpy_messages():
    import numpy as np
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    n = 3
    stamps = np.array([5, 10**9 + 7, 2 * 10**9 + 9], np.int64)
    q = np.array([[0.0, 0.0, 0.6, 0.8]] * n)
    cov = np.arange(9.0)[None].repeat(n, 0)
    for fid in ("", "a", "pelvis", "shank_r"):
        rows = cdr.encode_imu_batch(stamps, fid, q, cov, np.ones((n, 3)), cov * 2, np.full((n, 3), 9.8), cov * 3)
        for i, d in enumerate(rows):
            m = deserialize_message(d.tobytes(), Imu)
            assert m.header.frame_id == fid and m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == stamps[i]
            assert m.orientation.z == 0.6 and list(m.linear_acceleration_covariance) == list(cov[0] * 3)
            sec, nsec = divmod(int(stamps[i]), 10**9)
            assert d.tobytes() == cdr.encode_imu(sec, nsec, fid.encode(), cdr.imu_fields(m)[3])
        back = cdr.decode_imu_batch(rows)
        assert back.frame_id == fid and list(back.stamp_ns) == list(stamps)
        assert (back.gyro_cov == cov * 2).all() and (back.orientation_xyzw == q).all()
    names = ("hip_flexion_r", "knee_flexion_r", "x")
    pos = np.array([[0.1, np.nan, -0.3], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    for frames in (["pelvis", "thigh_r", "pelvis"], ["pelvis"] * 3):
        datas = cdr.encode_joint_state_batch(stamps, frames, names, pos, pos * 0.5)
        assert isinstance(datas, np.ndarray) == (len(set(frames)) == 1)
        for i, d in enumerate(datas):
            d = bytes(d)
            m = deserialize_message(d, JointState)
            assert tuple(m.name) == names and len(m.velocity) == 0
            np.testing.assert_array_equal(m.position, pos[i])
            np.testing.assert_array_equal(m.effort, pos[i] * 0.5)
            assert m.header.frame_id == frames[i]
            sec, nsec = divmod(int(stamps[i]), 10**9)
            assert d == cdr.encode_joint_state(sec, nsec, frames[i].encode(), cdr.encode_string_sequence(names),
                                                   tuple(pos[i]), (), tuple(pos[i] * 0.5))
