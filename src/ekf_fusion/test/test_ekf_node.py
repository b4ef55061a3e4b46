"""EkfNode over real DDS (rclpy, own Context per test): raw Imu + latched calibration → imu/data."""
import contextlib
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import Imu

from ekf_fusion.ekf_node import EkfNode
from marcha_common.cli_testing import stop_process
from marcha_common.qos import CALIBRATION_QOS, DIAGNOSTICS_QOS, IMU_QOS
from marcha_common.parameters import ParameterError
from marcha_common.messages import (ns_to_stamp, quaternion_msg_to_rotation, rotation_to_quaternion_msg,
                                    stamp_to_ns)

G = 9.80665
RATE = 100.0
T0_NS = 1_700_000_000_000_000_000  # a wall-clock-like epoch: stamps are sample times, not now()


@pytest.fixture
def ctx():
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


class Rig:
    """Test-side node: publishes raw samples and calibrations, collects imu/data and diagnostics."""

    def __init__(self, ctx, segments):
        self.node = Node("ekf_test_rig", context=ctx)
        self.raw = {s: self.node.create_publisher(Imu, f"/{s}/imu/data_raw", IMU_QOS) for s in segments}
        self.cal = {s: self.node.create_publisher(TransformStamped, f"/{s}/calibration", CALIBRATION_QOS)
                    for s in segments}
        self.out = {s: [] for s in segments}
        for s in segments:
            self.node.create_subscription(Imu, f"/{s}/imu/data", self.out[s].append, IMU_QOS)
        self.diag = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diag.append, DIAGNOSTICS_QOS)

    def send_raw(self, segment, i, sensor_in_world: Rotation, gyro=(0.0, 0.0, 0.0)):
        msg = Imu()
        ns_to_stamp(T0_NS + int(i * 1e9 / RATE), msg.header.stamp)
        msg.header.frame_id = f"{segment}_imu"
        msg.orientation_covariance[0] = -1.0
        a = sensor_in_world.inv().apply([0.0, 0.0, G])
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (float(v) for v in a)
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in gyro)
        self.raw[segment].publish(msg)
        return stamp_to_ns(msg.header.stamp)

    def send_calibration(self, segment, segment_from_sensor: Rotation, reference_index, child=None):
        msg = TransformStamped()
        ns_to_stamp(T0_NS + int(reference_index * 1e9 / RATE), msg.header.stamp)
        msg.header.frame_id = segment
        msg.child_frame_id = child or f"{segment}_imu"
        rotation_to_quaternion_msg(segment_from_sensor, msg.transform.rotation)
        self.cal[segment].publish(msg)


def spin_until(executor, condition, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
        if condition():
            return True
    return condition()


@contextlib.contextmanager
def spinning(ctx, *nodes):
    """One executor spinning ``nodes``; the executor shut down and the nodes destroyed at the end."""
    executor = SingleThreadedExecutor(context=ctx)
    for n in nodes:
        executor.add_node(n)
    try:
        yield executor
    finally:
        executor.shutdown()
        for n in nodes:
            n.destroy_node()


def wait_for_match(executor, rig, nodes, timeout_s=10.0):
    """Wait until every EKF node sees the rig's raw publisher and the rig sees imu/data."""
    def matched():
        return all(n.count_publishers(f"{n.get_namespace()}/imu/data_raw") >= 1 for n in nodes) and all(
            rig.node.count_subscribers(f"/{s}/imu/data_raw") >= 1 for s in rig.raw)
    assert spin_until(executor, matched, timeout_s)


def status_of(rig, name_part):
    found = [st for arr in rig.diag for st in arr.status if name_part in st.name]
    return found[-1] if found else None


def status_values(rig, name_part):
    """The newest status naming ``name_part`` and its values as a dict: ``(status, {key: value})``."""
    st = status_of(rig, name_part)
    return st, ({kv.key: kv.value for kv in st.values} if st else {})


def test_publishes_segment_orientation_only_after_calibration(ctx):
    segments = ("shank_r", "thigh_r")  # two EKF nodes composed in one process, one executor
    nodes = [EkfNode(context=ctx, namespace=f"/{s}",
                     parameter_overrides=[Parameter("diagnostics_period_s", value=0.2)]) for s in segments]
    rig = Rig(ctx, segments)
    with spinning(ctx, *nodes, rig.node) as executor:
        wait_for_match(executor, rig, nodes)
        # Sensor on the shank: mounted rotated 90° about the segment's long axis and tilted.
        mount = {"shank_r": Rotation.from_euler("zx", [90.0, 10.0], degrees=True),
                 "thigh_r": Rotation.from_euler("y", -20.0, degrees=True)}
        # Segment upright and parallel to world; the EKF world has its own heading anyway.
        sensor_in_world = {s: mount[s] for s in segments}  # world ⊗ segment(=I) ⊗ mount
        sent = {s: [] for s in segments}
        for i in range(150):  # 1.5 s at rest, no calibration yet
            for s in segments:
                sent[s].append(rig.send_raw(s, i, sensor_in_world[s]))
            executor.spin_once(timeout_sec=0.0)
        assert spin_until(executor, lambda: all(n.ekf.counts["samples"] >= 150 for n in nodes), 10.0)
        assert spin_until(executor, lambda: status_of(rig, "shank_r/ekf_node") is not None, 5.0)
        assert all(not rig.out[s] for s in segments), "published before any calibration"
        st = status_of(rig, "shank_r/ekf_node")
        assert st.level == bytes([1]) and "calibration" in st.message  # WARN, waiting for calibration

        for s in segments:
            rig.send_calibration(s, mount[s], reference_index=100)
        for i in range(150, 250):
            for s in segments:
                sent[s].append(rig.send_raw(s, i, sensor_in_world[s]))
            executor.spin_once(timeout_sec=0.0)
        assert spin_until(executor, lambda: all(rig.out[s] and stamp_to_ns(rig.out[s][-1].header.stamp)
                                                == sent[s][-1] for s in segments), 10.0)
        for s in segments:
            got = rig.out[s]
            stamps = [stamp_to_ns(m.header.stamp) for m in got]
            # Every output carries a raw sample's own stamp, one per sample once the calibration is in
            # (which sample it overtakes on the other topic is up to DDS).
            assert set(stamps) <= set(sent[s]) and len(stamps) == len(set(stamps)) >= 90
            assert stamps == sorted(stamps) and stamps[-1] == sent[s][-1]
            assert all(m.header.frame_id == s for m in got)
            seg_in_world = quaternion_msg_to_rotation(got[-1].orientation)
            # Segment parallel to world at the reference instant: identity, heading included.
            assert math.degrees(seg_in_world.magnitude()) < 0.5
            cov = np.array(got[-1].orientation_covariance).reshape(3, 3)
            assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0.0)
            assert got[-1].linear_acceleration.z == pytest.approx(G, abs=0.05)  # in the segment frame
        assert spin_until(executor, lambda: status_of(rig, "shank_r/ekf_node").level == bytes([0]), 5.0)


def test_bad_samples_and_wrong_calibration_are_reported(ctx):
    node = EkfNode(context=ctx, namespace="/foot_r", parameter_overrides=[Parameter("diagnostics_period_s", value=0.2)])
    rig = Rig(ctx, ("foot_r",))
    with spinning(ctx, node, rig.node) as executor:
        wait_for_match(executor, rig, [node])
        rig.send_calibration("foot_r", Rotation.identity(), 10, child="shank_r_imu")  # wrong frames
        level = Rotation.identity()
        for i in range(100):
            rig.send_raw("foot_r", i, level)
            executor.spin_once(timeout_sec=0.0)
        msg = Imu()
        ns_to_stamp(T0_NS, msg.header.stamp)  # out of order
        msg.linear_acceleration.z = G
        rig.raw["foot_r"].publish(msg)
        msg2 = Imu()
        ns_to_stamp(T0_NS + int(100 * 1e9 / RATE), msg2.header.stamp)
        msg2.linear_acceleration.z = float("nan")
        rig.raw["foot_r"].publish(msg2)
        assert spin_until(executor, lambda: node.ekf.counts["samples"] >= 102, 10.0)
        assert node.ekf.counts["out_of_order"] == 1 and node.ekf.counts["non_finite"] == 1
        assert node.calibration_rejected == 1 and node.frame is None

        def reported():
            _, values = status_values(rig, "foot_r/ekf_node")
            return values.get("rejected_out_of_order") == "1" and values.get("rejected_non_finite") == "1"
        assert spin_until(executor, reported, 5.0)
        st = status_of(rig, "foot_r/ekf_node")
        assert st.level == bytes([2]) and "calibration frames" in st.message  # ERROR: wrong calibration
        assert not rig.out["foot_r"]


def test_sample_rate_far_from_nominal_is_reported(ctx):
    """Stamps 20 ms apart (50 Hz) into a node configured for 100 Hz: WARN naming both rates."""
    node = EkfNode(context=ctx, namespace="/foot_l",
                   parameter_overrides=[Parameter("diagnostics_period_s", value=0.2),
                                        Parameter("nominal_rate_hz", value=100.0)])
    rig = Rig(ctx, ("foot_l",))
    with spinning(ctx, node, rig.node) as executor:
        wait_for_match(executor, rig, [node])
        rig.send_calibration("foot_l", Rotation.identity(), 10)
        for i in range(0, 300, 2):   # every second sample of the 100 Hz grid: 50 Hz
            rig.send_raw("foot_l", i, Rotation.identity())
            executor.spin_once(timeout_sec=0.0)
            time.sleep(0.005)

        def off_nominal():
            st, values = status_values(rig, "foot_l/ekf_node")
            return st is not None and int(values.get("rate_off_nominal_periods", "0")) >= 1 and "nominal" in st.message
        assert spin_until(executor, off_nominal, 10.0)
        st, values = status_values(rig, "foot_l/ekf_node")
        assert st.level == bytes([1]) and "nominal 100.0 Hz" in st.message   # WARN
        assert float(values["sample_rate_hz"]) == pytest.approx(50.0, abs=1.0)


def test_axis_flagged_clipped_by_the_bridge_is_counted_as_saturated(ctx):
    """The bridge marks a clipped axis with a full-scale variance; its calibrated value may sit
    just below full scale (7.9 g at ±8 g), where the value alone would not show it."""
    node = EkfNode(context=ctx, namespace="/foot_r", parameter_overrides=[Parameter("diagnostics_period_s", value=0.2)])
    rig = Rig(ctx, ("foot_r",))
    with spinning(ctx, node, rig.node) as executor:
        wait_for_match(executor, rig, [node])
        for i in range(100):
            rig.send_raw("foot_r", i, Rotation.identity())
            executor.spin_once(timeout_sec=0.0)
        for i, flagged in ((100, True), (101, False)):
            msg = Imu()
            ns_to_stamp(T0_NS + int(i * 1e9 / RATE), msg.header.stamp)
            msg.linear_acceleration.z = 7.9 * G          # below 0.995 x 8 g
            if flagged:
                msg.linear_acceleration_covariance[8] = (8 * G) ** 2
            rig.raw["foot_r"].publish(msg)
            executor.spin_once(timeout_sec=0.0)
        assert spin_until(executor, lambda: node.ekf.counts["samples"] >= 102, 10.0)
        assert node.ekf.counts["accel_saturated"] == 1

        def reported():
            _, values = status_values(rig, "foot_r/ekf_node")
            return values.get("accel_saturated") == "1"
        assert spin_until(executor, reported, 5.0)


def test_bad_parameter_refused_with_clear_message(ctx):
    with pytest.raises(ParameterError, match="gravity_mps2"):
        EkfNode(context=ctx, namespace="/shank_r", parameter_overrides=[Parameter("gravity_mps2", value=12.0)])
    with pytest.raises(ParameterError, match="segment"):
        EkfNode(context=ctx, namespace="/elbow")


def test_runs_as_its_own_process(ctx):
    """``ekf_node`` as a separate process (as ``ros2 run`` starts it), environment passed through."""
    proc = subprocess.Popen([sys.executable, "-m", "ekf_fusion.ekf_node", "--ros-args", "-r", "__ns:=/pelvis"],
                            env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    rig = Rig(ctx, ("pelvis",))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(rig.node)
    try:
        # Every stream matched first: samples sent before the node has the calibration are
        # dropped by design, and imu/data published before the rig's subscription matched is lost.
        assert spin_until(executor, lambda: rig.node.count_subscribers("/pelvis/imu/data_raw") >= 1
                          and rig.node.count_subscribers("/pelvis/calibration") >= 1
                          and rig.node.count_publishers("/pelvis/imu/data") >= 1, 20.0)
        rig.send_calibration("pelvis", Rotation.identity(), 20)
        for i in range(120):
            rig.send_raw("pelvis", i, Rotation.identity())
            executor.spin_once(timeout_sec=0.005)
        assert spin_until(executor, lambda: len(rig.out["pelvis"]) >= 60, 10.0)
        assert rig.out["pelvis"][-1].header.frame_id == "pelvis"
    finally:
        stop_process(proc, 10.0)
        executor.shutdown()
        rig.node.destroy_node()


def test_a_second_publisher_of_the_raw_stream_is_an_error_naming_both_gids(ctx):
    from marcha_common.stream_isolation import gid_hex
    node = EkfNode(context=ctx, namespace="/shank_r",
                   parameter_overrides=[Parameter("diagnostics_period_s", value=0.2)])
    rig = Rig(ctx, ("shank_r",))
    other_rig = Node("other_rig", context=ctx)          # another board, another rig: the same topic
    with spinning(ctx, node, rig.node, other_rig) as executor:
        wait_for_match(executor, rig, [node])
        for i in range(20):
            rig.send_raw("shank_r", i, Rotation.identity())
            executor.spin_once(timeout_sec=0.0)
        assert spin_until(executor, lambda: (st := status_of(rig, "shank_r/ekf_node")) is not None
                          and "publishers" not in st.message, 5.0)
        other_rig.create_publisher(Imu, "/shank_r/imu/data_raw", IMU_QOS)
        gids = {gid_hex(i.endpoint_gid) for i in rig.node.get_publishers_info_by_topic("/shank_r/imu/data_raw")}

        def reported():
            st = status_of(rig, "shank_r/ekf_node")
            return st is not None and st.level == bytes([2]) and "2 publishers of /shank_r/imu/data_raw" in st.message
        assert spin_until(executor, reported, 10.0)
        assert len(gids) == 2
        st = status_of(rig, "shank_r/ekf_node")
        assert all(g in st.message for g in gids) and "/other_rig" in st.message and "/ekf_test_rig" in st.message
        values = {kv.key: kv.value for kv in st.values}
        assert values["raw publishers"] == "2"
