"""skeleton_tf over real DDS: the graph's topics in (pelvis imu/data, joint_angles,
calibrations), /tf, /tf_static and robot_description out.

The publishing half needs tf2_msgs (an apt ROS, or scripts/build_tf2_msgs in the wheel
environment); where it is missing the node's one-line refusal is tested instead, and the input
half (the transforms it would send) is tested over DDS either way."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import TransformStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import String

from marcha_common import contract
from marcha_common.qos import CALIBRATION_QOS, IMU_QOS, JOINT_ANGLES_QOS
from marcha_common.testing import ros_graph, spin_until
from marcha_description.inputs import SkeletonInputs
from marcha_description.model import kinematic_chain, segment_orientations
from marcha_description.skeleton import Skeleton

ros = pytest.fixture(ros_graph)
STAMP_NS = 1_700_000_000_123_000_000
PELVIS = Rotation.from_euler("zyx", [0.4, 0.1, -0.05])
ANGLES = dict(zip(contract.joint_names("r"), (0.5, 0.1, -0.2, 0.9, 0.15)))
MOUNT = Rotation.from_euler("xyz", [90, 0, 30], degrees=True)


def _stamp(msg_stamp, ns):
    msg_stamp.sec, msg_stamp.nanosec = divmod(ns, 1_000_000_000)


def _graph_publisher(node):
    pubs = {"imu": node.create_publisher(Imu, "pelvis/imu/data", IMU_QOS),
            "ja": node.create_publisher(JointState, "joint_angles", JOINT_ANGLES_QOS),
            "cal": node.create_publisher(TransformStamped, "thigh_r/calibration", CALIBRATION_QOS)}
    cal = TransformStamped()
    cal.header.frame_id, cal.child_frame_id = "thigh_r", "thigh_r_imu"
    q = MOUNT.as_quat()
    r = cal.transform.rotation
    r.x, r.y, r.z, r.w = map(float, q)
    pubs["cal"].publish(cal)

    def publish(knee=ANGLES["knee_flexion_r"]):
        imu = Imu()
        _stamp(imu.header.stamp, STAMP_NS)
        imu.header.frame_id = "pelvis"
        o = imu.orientation
        o.x, o.y, o.z, o.w = map(float, PELVIS.as_quat())
        pubs["imu"].publish(imu)
        ja = JointState()
        _stamp(ja.header.stamp, STAMP_NS)
        ja.name = list(contract.joint_names("r"))
        ja.position = [ANGLES[n] if n != "knee_flexion_r" else knee for n in ja.name]
        pubs["ja"].publish(ja)
    return pubs, publish


def _check_chain(frames_by_child, with_knee=True):
    """The received chain, composed, gives the model's segment orientations in world."""
    expect = segment_orientations(kinematic_chain(sides=("r",)), ANGLES, PELVIS)
    pelvis = frames_by_child["pelvis"]
    assert pelvis[0] == "world"
    got = {"pelvis": Rotation.from_quat(pelvis[1])}
    parent_of = {"hip_r_flexion_link": "pelvis", "hip_r_adduction_link": "hip_r_flexion_link",
                 "thigh_r": "hip_r_adduction_link", "shank_r": "thigh_r", "foot_r": "shank_r"}
    for child, parent in parent_of.items():
        if child in frames_by_child:
            assert frames_by_child[child][0] == parent
            if parent not in got:
                continue
            got[child] = got[parent] * Rotation.from_quat(frames_by_child[child][1])
    assert ("shank_r" in got) == with_knee
    for seg in ("pelvis", "thigh_r") + (("shank_r", "foot_r") if with_knee else ()):
        assert (got[seg].inv() * expect[seg]).magnitude() < 1e-9


def test_inputs_turn_the_graphs_topics_into_the_skeletons_transforms(ros):
    ctx, executor, add = ros
    graph = add(rclpy.create_node("graph_stand_in", context=ctx))
    viewer = add(rclpy.create_node("skeleton_inputs_test", context=ctx))
    got, static = [], []
    inputs = SkeletonInputs(viewer, Skeleton(), lambda s, f, m: got.append((s, f, list(m.position))), static.append)
    pubs, publish = _graph_publisher(graph)
    assert spin_until(executor, lambda: pubs["ja"].get_subscription_count() and static, 10.0)
    assert [(f.parent, f.child) for f in static[-1]] == [("thigh_r", "thigh_r_imu")]
    assert (Rotation.from_quat(static[-1][0].rotation_xyzw).inv() * MOUNT).magnitude() < 1e-9
    # Best-effort viewers may miss a sample: publish until one instant arrives with its pelvis.
    assert spin_until(executor, lambda: (publish(), any(f.child == "pelvis" for _, fs, _ in got for f in fs))[1], 10.0)
    stamp, frames = next((s, fs) for s, fs, _ in got if any(f.child == "pelvis" for f in fs))
    assert stamp == STAMP_NS and all(f.stamp_ns == STAMP_NS for f in frames)
    _check_chain({f.child: (f.parent, f.rotation_xyzw) for f in frames})
    # A NaN knee leaves the knee (and what hangs from it in tf) without a transform.
    def nan_knee():
        return [fs for _, fs, pos in got if math.isnan(pos[3])]
    assert spin_until(executor, lambda: (publish(knee=math.nan), bool(nan_knee()))[1], 10.0)
    frames = {f.child: (f.parent, f.rotation_xyzw) for f in nan_knee()[-1]}
    assert "foot_r" in frames  # the ankle angle is valid: its transform is there, its parent is not
    _check_chain(frames, with_knee=False)
    assert inputs.rejected == 0
    # A calibration naming the wrong frames is refused (counted, logged), not drawn.
    bad = TransformStamped()
    bad.header.frame_id, bad.child_frame_id = "shank_r", "thigh_r_imu"
    bad.transform.rotation.w = 1.0
    graph.create_publisher(TransformStamped, "shank_r/calibration", CALIBRATION_QOS).publish(bad)
    assert spin_until(executor, lambda: inputs.rejected == 1, 10.0)
    assert set(inputs.static) == {"thigh_r"}


def _has_tf2_msgs():
    try:
        import tf2_msgs.msg  # noqa: F401
        return True
    except ImportError:
        return False


@pytest.mark.skipif(_has_tf2_msgs(), reason="tf2_msgs is installed: the node starts (next test)")
def test_without_tf2_msgs_the_node_refuses_in_one_line():
    proc = subprocess.run([sys.executable, "-m", "marcha_description.skeleton_tf_node"], capture_output=True,
                          text=True, timeout=60, env=dict(os.environ))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: skeleton_tf: tf2_msgs is not installed (apt: ros-jazzy-tf2-msgs; without an apt ROS: "
        "scripts/build_tf2_msgs); ros2 run marcha_description live_view shows the skeleton without it"]


@pytest.mark.skipif(not _has_tf2_msgs(), reason="tf2_msgs is not installed (an apt ROS, or scripts/build_tf2_msgs)")
def test_skeleton_tf_publishes_tf_tf_static_and_robot_description(ros):
    from tf2_msgs.msg import TFMessage
    from marcha_description.skeleton_tf_node import LATCHED_QOS, TF_QOS, SkeletonTf
    ctx, executor, add = ros
    graph = add(rclpy.create_node("graph_stand_in", context=ctx))
    pubs, publish = _graph_publisher(graph)
    node = add(SkeletonTf(context=ctx))
    viewer = add(rclpy.create_node("rviz_stand_in", context=ctx))
    tf, tf_static, desc = [], [], []
    viewer.create_subscription(TFMessage, "/tf", tf.append, TF_QOS)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    viewer.create_subscription(TFMessage, "/tf_static", tf_static.append, latched)
    viewer.create_subscription(String, "robot_description", desc.append, LATCHED_QOS)
    assert spin_until(executor, lambda: desc and tf_static, 10.0)
    assert "<robot" in desc[-1].data
    assert [(t.header.frame_id, t.child_frame_id) for t in tf_static[-1].transforms] == [("thigh_r", "thigh_r_imu")]

    def pelvis_in(msgs):
        return any(t.child_frame_id == "pelvis" for m in msgs for t in m.transforms)
    assert spin_until(executor, lambda: (publish(), pelvis_in(tf))[1], 10.0)
    msg = next(m for m in tf if any(t.child_frame_id == "pelvis" for t in m.transforms))
    frames = {}
    for t in msg.transforms:
        assert t.header.stamp.sec * 1_000_000_000 + t.header.stamp.nanosec == STAMP_NS
        q = t.transform.rotation
        frames[t.child_frame_id] = (t.header.frame_id, np.array([q.x, q.y, q.z, q.w]))
    _check_chain(frames)
    assert node.published >= 1
