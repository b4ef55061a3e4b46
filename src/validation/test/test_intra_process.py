"""Composition without DDS between the EKFs and the joint-angle node (validation.graph's
default) gives the same angles as the DDS path, over real rclpy in one Context.

Two joint-angle nodes watch the same two EKF nodes: one wired in-process
(``EkfNode.add_local_listener`` / ``JointAngleNode.take_local_input``), one subscribed to
``imu/data`` over DDS like a node in another process. Every instant both publish must
carry the same numbers, and the EKFs must keep publishing ``imu/data`` for the DDS one.
"""
import math

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import TransformStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import Imu, JointState

from ekf_fusion.ekf_node import EkfNode
from imu_driver.ros_common import CALIBRATION_QOS, IMU_QOS, JOINT_ANGLES_QOS, ns_to_stamp, rotation_to_quaternion_msg
from imu_driver.testing import spin_until
from joint_angles.joint_angle_node import JointAngleNode

G = 9.80665
RATE = 100.0
T0_NS = 1_700_000_000_000_000_000
SEGS = ("pelvis", "thigh_r")


@pytest.fixture
def ctx():
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


def _thigh_in_world(t):
    """Hip flexing ±30° at 1 Hz after 2 s of rest (rotation about world y)."""
    a = math.radians(30.0) * math.sin(2 * math.pi * (t - 2.0)) if t > 2.0 else 0.0
    rate = math.radians(30.0) * 2 * math.pi * math.cos(2 * math.pi * (t - 2.0)) if t > 2.0 else 0.0
    return Rotation.from_euler("y", a), np.array([0.0, rate, 0.0])


def test_local_delivery_gives_the_dds_path_angles(ctx):
    mount = {"pelvis": Rotation.from_euler("x", 90.0, degrees=True),
             "thigh_r": Rotation.from_euler("zy", [90.0, -15.0], degrees=True)}
    ekfs = {s: EkfNode(context=ctx, namespace=f"/{s}") for s in SEGS}
    common = [Parameter("segments", value=list(SEGS))]
    ja_local = JointAngleNode(context=ctx, parameter_overrides=common,
                              cli_args=["--ros-args", "-r", "__node:=ja_local", "-r", "joint_angles:=angles_local"])
    ja_dds = JointAngleNode(context=ctx, parameter_overrides=common,
                            cli_args=["--ros-args", "-r", "__node:=ja_dds", "-r", "joint_angles:=angles_dds"])
    for s in SEGS:
        ekfs[s].add_local_listener(ja_local.take_local_input(s))
    rig = Node("intra_rig", context=ctx)
    raw = {s: rig.create_publisher(Imu, f"/{s}/imu/data_raw", IMU_QOS) for s in SEGS}
    cal = {s: rig.create_publisher(TransformStamped, f"/{s}/calibration", CALIBRATION_QOS) for s in SEGS}
    out = {"local": {}, "dds": {}}
    for key, topic in (("local", "angles_local"), ("dds", "angles_dds")):
        rig.create_subscription(JointState, topic, lambda m, key=key: out[key].__setitem__(
            (m.header.stamp.sec, m.header.stamp.nanosec), list(m.position)), JOINT_ANGLES_QOS)
    executor = SingleThreadedExecutor(context=ctx)
    nodes = list(ekfs.values()) + [ja_local, ja_dds, rig]
    for n in nodes:
        executor.add_node(n)
    try:
        assert ja_local.count_subscribers("/thigh_r/imu/data") == 1          # only ja_dds over DDS
        assert spin_until(executor, lambda: all(
            rig.count_subscribers(f"/{s}/imu/data_raw") >= 1 and ekfs[s].pub.get_subscription_count() >= 1
            and rig.count_publishers(t) >= 1 for s in SEGS for t in ("angles_local", "angles_dds")), 10.0)
        for s in SEGS:
            msg = TransformStamped()
            ns_to_stamp(T0_NS + int(1.0 * 1e9), msg.header.stamp)
            msg.header.frame_id, msg.child_frame_id = s, f"{s}_imu"
            rotation_to_quaternion_msg(mount[s], msg.transform.rotation)
            cal[s].publish(msg)
        n = int(6.0 * RATE)
        for i in range(n):
            t = i / RATE
            for s in SEGS:
                seg_world, rate_world = _thigh_in_world(t) if s == "thigh_r" else (Rotation.identity(), np.zeros(3))
                sensor_world = seg_world * mount[s]
                m = Imu()
                ns_to_stamp(T0_NS + int(i * 1e9 / RATE), m.header.stamp)
                m.header.frame_id = f"{s}_imu"
                m.orientation_covariance[0] = -1.0
                a = sensor_world.inv().apply([0.0, 0.0, G])
                w = sensor_world.inv().apply(rate_world)
                m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = (float(v) for v in a)
                m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = (float(v) for v in w)
                raw[s].publish(m)
            executor.spin_once(timeout_sec=0.0)
        last = (int((T0_NS + int((n - 1) * 1e9 / RATE)) // 10**9), int((T0_NS + int((n - 1) * 1e9 / RATE)) % 10**9))
        assert spin_until(executor, lambda: last in out["local"] and last in out["dds"], 15.0)
    finally:
        for n_ in nodes:
            executor.remove_node(n_)
            n_.destroy_node()
        executor.shutdown()
    common_stamps = sorted(set(out["local"]) & set(out["dds"]))
    valid = [k for k in common_stamps if all(math.isfinite(v) for v in out["local"][k])]
    assert len(valid) >= 300, f"only {len(valid)} valid instants in common"
    for k in common_stamps:
        a, b = np.array(out["local"][k]), np.array(out["dds"][k])
        assert np.array_equal(np.isnan(a), np.isnan(b)) and np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)]), k
    # The hip really moved (the comparison is not of constants).
    flex = [out["local"][k][0] for k in valid]
    assert max(flex) - min(flex) > math.radians(40.0)
