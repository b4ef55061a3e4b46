"""reprocess writes the skeleton into its output bag: /robot_description (latched URDF),
/tf_static (each calibration), /tf (pelvis and joint chain per instant), read back with
an independent reader (rosbags) and checked against the bag's own imu/data."""
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from marcha_common import contract, cdr
from validation.pipeline import run_pipeline
from validation.simbag import simulated_raw_streams, write_raw_bag

SEGMENTS = contract.RIGHT_LEG_SEGMENTS


@pytest.fixture(scope="module")
def out_bag(tmp_path_factory):
    session, streams = simulated_raw_streams(seed=11, segments=SEGMENTS, walk_s=6.0)
    base = tmp_path_factory.mktemp("skel")
    write_raw_bag(base / "raw", session.t, streams)
    run_pipeline(base / "raw", base / "out")
    return base / "out"


def _read(path):
    out = {}
    with AnyReader([path]) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out, qos


def _q(r):
    return Rotation.from_quat([r.x, r.y, r.z, r.w])


def _ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_robot_description_and_static_imu_frames(out_bag):
    msgs, qos = _read(out_bag)
    assert len(msgs["/robot_description"]) == 1
    robot = ET.fromstring(msgs["/robot_description"][0].data)
    assert {j.get("name") for j in robot.iter("joint")} == set(contract.JOINT_NAMES)
    assert "transient_local" in str(qos["/robot_description"]).lower()
    assert "transient_local" in str(qos["/tf_static"]).lower()
    last = {t.child_frame_id: t for t in msgs["/tf_static"][-1].transforms}
    assert set(last) == {contract.imu_frame(s) for s in SEGMENTS}
    for seg in SEGMENTS:
        cal = msgs[f"/{seg}/calibration"][-1]
        t = last[contract.imu_frame(seg)]
        assert t.header.frame_id == seg
        assert (_q(t.transform.rotation).inv() * _q(cal.transform.rotation)).magnitude() < 1e-9


def test_tf_is_the_pelvis_orientation_and_the_joint_angles(out_bag):
    msgs, _ = _read(out_bag)
    pelvis_imu = {_ns(m.header.stamp): _q(m.orientation) for m in msgs["/pelvis/imu/data"]}
    angles = {_ns(m.header.stamp): dict(zip(m.name, m.position)) for m in msgs["/joint_angles"]}
    checked, worst = 0, 0.0
    for tf in msgs["/tf"]:
        frames = {t.child_frame_id: t for t in tf.transforms}
        stamp = _ns(tf.transforms[0].header.stamp)
        assert all(_ns(t.header.stamp) == stamp for t in tf.transforms)
        if "pelvis" not in frames or "foot_r" not in frames:
            continue
        assert frames["pelvis"].header.frame_id == "world"
        assert (_q(frames["pelvis"].transform.rotation).inv() * pelvis_imu[stamp]).magnitude() < 1e-9
        # The chain, composed as a tf listener does and decomposed as the contract defines
        # the angles, gives back the published JointState.
        hip = Rotation.identity()
        for child in ("hip_r_flexion_link", "hip_r_adduction_link", "thigh_r"):
            hip = hip * _q(frames[child].transform.rotation)
        got = {
            **dict(zip(("hip_flexion_r", "hip_adduction_r", "hip_rotation_r"),
                       contract.joint_rotation_to_angles("hip", "r", hip))),
            "knee_flexion_r": contract.joint_rotation_to_angles("knee", "r",
                                                                _q(frames["shank_r"].transform.rotation))[0],
            "ankle_dorsiflexion_r": contract.joint_rotation_to_angles("ankle", "r",
                                                                      _q(frames["foot_r"].transform.rotation))[0],
        }
        worst = max(worst, max(abs(got[n] - angles[stamp][n]) for n in got))
        checked += 1
    assert checked > 300
    assert worst < 1e-6
    # An instant with an invalid (NaN) angle has no transform for that joint.
    for m in msgs["/joint_angles"]:
        if not np.isfinite(m.position[3]):
            tf = next(t for t in msgs["/tf"] if _ns(t.transforms[0].header.stamp) == _ns(m.header.stamp))
            assert "shank_r" not in {t.child_frame_id for t in tf.transforms}
            break


texts = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=20)


@settings(max_examples=200, deadline=None)
@given(rows=st.lists(st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1), texts, texts,
                               st.lists(st.floats(allow_nan=False, width=64), min_size=7, max_size=7)), max_size=6))
def test_tf_message_encoder_matches_the_rosbags_serialiser(rows):
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    msg = t["tf2_msgs/msg/TFMessage"](transforms=[
        t["geometry_msgs/msg/TransformStamped"](
            header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=s, nanosec=n), frame_id=p),
            child_frame_id=c,
            transform=t["geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](*v[:3]),
                                                       rotation=t["geometry_msgs/msg/Quaternion"](*v[3:])))
        for s, n, p, c, v in rows])
    ours = cdr.encode_tf_message([(s, n, p.encode(), c.encode(), v) for s, n, p, c, v in rows])
    assert ours == bytes(ts.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))


def test_the_bag_streams_bytes_are_the_per_message_encoders():
    """The block encoding of /tf (one layout per set of valid joints) is, message for
    message, what encode_tf_message (checked against rosbags above) writes."""
    from types import SimpleNamespace
    from marcha_description.skeleton import Skeleton
    from validation.skeleton_bag import skeleton_streams

    class Writer:
        def add_topic(self, *args, **kwargs):
            pass
    rng = np.random.default_rng(2)
    n = 50
    pos = rng.uniform(-1, 1, (n, len(contract.JOINT_NAMES)))
    pos[rng.random(pos.shape) < 0.1] = np.nan
    stamps = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    ja = SimpleNamespace(stamps_ns=stamps, names=contract.JOINT_NAMES, positions=pos, log_ns=stamps + 5)
    pelvis_q = Rotation.random(n, random_state=1).as_quat()
    streams = skeleton_streams(Writer(), [], stamps[::2], pelvis_q[::2], ja)
    sk = Skeleton()
    seen = 0
    for topic, log_ns, payloads in streams[2:]:
        assert topic == "/tf"
        block = payloads._encode_rows(np.arange(len(payloads)))
        for row, lt in zip(block, log_ns):
            k = int(np.flatnonzero(ja.log_ns == lt)[0])
            frames = ([sk.pelvis_transform(int(stamps[k]), pelvis_q[k])] if k % 2 == 0 else [])
            frames += sk.joint_transforms(int(stamps[k]), contract.JOINT_NAMES, pos[k])
            want = cdr.encode_tf_message([(int(stamps[k]) // 10**9, int(stamps[k]) % 10**9, f.parent.encode(),
                                               f.child.encode(), f.translation + f.rotation_xyzw) for f in frames])
            assert row.tobytes() == want
            seen += 1
    assert seen == n
