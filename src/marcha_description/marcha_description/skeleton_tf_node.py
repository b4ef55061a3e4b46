"""skeleton_tf: the subject's ``/tf``, ``/tf_static`` and ``robot_description``, live.

A node of its own, beside the graph (never on the joint-angle node's per-sample path):
it listens to ``joint_angles`` and ``pelvis/imu/data`` best-effort and publishes, per
JointState, ``world`` → ``pelvis`` (the pelvis orientation at that sample time) and the
model's joint chain as ``tf2_msgs/TFMessage`` on ``/tf`` (stamps = sample times); each
segment's calibration as ``<segment>`` → ``<segment>_imu`` on ``/tf_static`` (reliable,
transient local, every frame so far in each message, as tf2's static broadcaster does);
and the URDF on ``robot_description`` (``std_msgs/String``, transient local) for RViz
and Foxglove. With it, RViz's RobotModel and TF displays show the skeleton.

Needs ``tf2_msgs`` (apt ``ros-jazzy-tf2-msgs``; in the wheel environment
``scripts/build_vendor_msgs`` generates it); without it the node refuses to start with one
line (``live_view`` shows the skeleton without it). Parameters: ``height`` (body
height for the segment lengths, m; 0: the model's defaults).
"""
from __future__ import annotations

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from marcha_common.cli_args import CliError
from marcha_common.parameters import declare, refuse_read_only_changes
from marcha_description.inputs import SkeletonInputs, to_transform_msgs
from marcha_description.model import SegmentLengths
from marcha_description.skeleton import Skeleton
from marcha_description.urdf import robot_description

# tf2_ros's own profiles: dynamic broadcaster depth 100; static broadcaster and
# robot_state_publisher's robot_description: depth 1, reliable, transient local.
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)


def tf_message_class():
    """``tf2_msgs.msg.TFMessage``, or CliError (one line) where tf2_msgs is not installed."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        raise CliError("skeleton_tf: tf2_msgs is not installed (apt: ros-jazzy-tf2-msgs; without an apt ROS: "
                       "scripts/build_vendor_msgs); ros2 run marcha_description live_view shows the skeleton "
                       "without it") from None
    return TFMessage


class SkeletonTf(Node):
    """Publishes the skeleton's transforms and URDF from the graph's topics."""

    def __init__(self, **kwargs):
        super().__init__("skeleton_tf", **kwargs)
        height = declare(self, "height", 0.0, "Body height for the segment lengths (m); 0: the model's defaults.",
                         read_only=True, min_value=0.0, max_value=2.5)
        refuse_read_only_changes(self, ("height",))
        self._tf_type = tf_message_class()
        lengths = SegmentLengths.from_height(height) if height > 0 else SegmentLengths()
        self.skeleton = Skeleton(lengths)
        self.published = 0
        self._tf = self.create_publisher(self._tf_type, "/tf", TF_QOS)
        self._tf_static = self.create_publisher(self._tf_type, "/tf_static", LATCHED_QOS)
        self._description = self.create_publisher(String, "robot_description", LATCHED_QOS)
        self._description.publish(String(data=robot_description(lengths)))
        self.inputs = SkeletonInputs(self, self.skeleton, self._on_angles, self._on_static)

    def _on_angles(self, stamp_ns, frames, msg) -> None:
        if frames:
            self._tf.publish(self._tf_type(transforms=to_transform_msgs(frames)))
            self.published += 1

    def _on_static(self, frames) -> None:
        self._tf_static.publish(self._tf_type(transforms=to_transform_msgs(frames)))


def main(args=None):
    from marcha_common.ros_startup import node_main
    node_main(SkeletonTf, args)


if __name__ == "__main__":
    main()
