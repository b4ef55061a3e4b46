"""Real-DDS test helpers: an own rclpy Context per test, IMU sources, JointState sinks."""
import os
import subprocess
import sys
import threading
import time

import pytest

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import Imu, JointState

from marcha_common.cli_testing import stop_process
from marcha_common.testing import isolate_dds_domain
from marcha_common.qos import DIAGNOSTICS_QOS, IMU_QOS, JOINT_ANGLES_QOS
from marcha_common.messages import ns_to_stamp, rotation_to_quaternion_msg, stamp_to_ns

# Before any rclpy context: a DDS domain of this package's own (colcon test runs packages in parallel).
isolate_dds_domain("joint_angles")


class Harness:
    """One rclpy Context, a background executor, IMU publishers and recorders of the outputs."""

    def __init__(self):
        self.context = Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = Node("test_harness", context=self.context)
        self.executor.add_node(self.node)
        self._imu_pubs = {}
        self.joint_states = []      # (receive monotonic time, JointState)
        self.uncertainties = {}     # stamp ns -> JointState of joint_angles/uncertainty
        self.diagnostics = []       # (receive monotonic time, DiagnosticArray)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None
        self.procs = []

    # --- setup ---------------------------------------------------------------------------
    def imu_publishers(self, segments):
        for seg in segments:
            self._imu_pubs[seg] = self.node.create_publisher(Imu, f"{seg}/imu/data", IMU_QOS)

    def record(self, qos=JOINT_ANGLES_QOS, diagnostics=True):
        self.node.create_subscription(JointState, "joint_angles", self._on_js, qos)
        self.node.create_subscription(JointState, "joint_angles/uncertainty", self._on_sigma, qos)
        if diagnostics:
            self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, DIAGNOSTICS_QOS)

    def _on_js(self, msg):
        with self._lock:
            self.joint_states.append((time.monotonic(), msg))

    def _on_sigma(self, msg):
        with self._lock:
            self.uncertainties[stamp_to_ns(msg.header.stamp)] = msg

    def sigma_of(self, msg):
        """The 1-sigma (rad) per joint published for the instant of JointState ``msg``."""
        assert self.wait_for(lambda: stamp_to_ns(msg.header.stamp) in self.uncertainties, timeout=2.0)
        with self._lock:
            u = self.uncertainties[stamp_to_ns(msg.header.stamp)]
        assert tuple(u.name) == tuple(msg.name) and len(u.velocity) == 0 and len(u.effort) == 0
        return list(u.position)

    def _on_diag(self, msg):
        with self._lock:
            self.diagnostics.append((time.monotonic(), msg))

    def add_node(self, node):
        self.executor.add_node(node)
        return node

    def start(self):
        def spin():
            while not self._stop.is_set() and self.context.ok():
                self.executor.spin_once(timeout_sec=0.01)
        self._thread = threading.Thread(target=spin, daemon=True)
        self._thread.start()

    def spawn(self, args):
        """A process with the same environment (domain id, loopback discovery) as the test."""
        proc = subprocess.Popen([sys.executable] + list(args), env=dict(os.environ),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.procs.append(proc)
        return proc

    # --- traffic -------------------------------------------------------------------------
    def wait_matched(self, timeout=15.0, joint_state_publishers=1):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            subs_ok = all(p.get_subscription_count() >= 1 for p in self._imu_pubs.values())
            js_ok = self.node.count_publishers("joint_angles") >= joint_state_publishers
            if subs_ok and js_ok:
                time.sleep(0.2)  # let the matching settle on both sides
                return
            time.sleep(0.02)
        raise AssertionError("DDS discovery between the test and the node did not complete in time")

    def publish(self, seg, stamp_ns, quaternion_rot=None, xyzw=None, frame_id=None, orientation_cov=None,
                angular_velocity=None):
        msg = Imu()
        if angular_velocity is not None:
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (
                float(v) for v in angular_velocity)
        if orientation_cov is not None:
            msg.orientation_covariance = [float(v) for v in orientation_cov]
        ns_to_stamp(stamp_ns, msg.header.stamp)
        msg.header.frame_id = frame_id or seg
        if quaternion_rot is not None:
            rotation_to_quaternion_msg(quaternion_rot, msg.orientation)
        else:
            msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = xyzw
        self._imu_pubs[seg].publish(msg)

    def wait_for(self, predicate, timeout=5.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if predicate():
                    return True
            time.sleep(0.005)
        with self._lock:
            return predicate()

    def received(self):
        with self._lock:
            return list(self.joint_states)

    def diag_statuses(self):
        """(receive time, status) for every status received so far."""
        with self._lock:
            return [(t, st) for t, arr in self.diagnostics for st in arr.status]

    def close(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for proc in self.procs:
            stop_process(proc, 5.0)
        for node in list(self.executor.get_nodes()):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        self.context.try_shutdown()


@pytest.fixture
def harness():
    h = Harness()
    yield h
    h.close()


@pytest.fixture
def stamp_to_ns_fn():
    return stamp_to_ns
