"""Example exoskeleton-controller side of ``joint_angles`` (see the package README).

Run: ``ros2 run joint_angles example_controller [--count N] [--timeout S] [--joint NAME]
[--max-age S]`` (or ``python -m joint_angles.example_controller``).

It subscribes with :data:`marcha_common.qos.CONTROLLER_QOS` (BEST_EFFORT, depth 1:
a late angle is worthless to a controller, it wants the newest) and, per message,
applies the contract a controller must follow (:mod:`marcha_common.contract`):

* ``position[i]`` is the angle (rad) of ``name[i]``, ``velocity[i]`` its rate (rad/s);
  NaN means "not valid now" (the segment is missing, lagging, sent NaN, or the angle is
  too uncertain): hold / go to the safe state for that joint, never reuse an old value
  silently;
* ``header.stamp`` is the sample time of the IMUs, not the publication time: the age of
  the angle is ``now - stamp`` on the node's clock (ROS time: the replay's ``/clock``
  with ``use_sim_time``). An angle older than ``--max-age`` is held, and so is the joint
  when no message at all came for that long (checked on a timer);
* the 1-sigma uncertainty (rad) of each angle comes on ``joint_angles/uncertainty``
  (same names and header); the latest one is printed with the decision.

It prints one line per decision (stamp in ns, ``track <joint> <angle> <velocity>
<sigma>`` or ``hold <joint> <reason>``) so a test or a person can follow it, and exits
after ``--count`` messages or ``--timeout`` seconds.
"""
from __future__ import annotations

import math
import sys
import time

import rclpy
from rclpy.node import Node
from sensor_msgs.msg import JointState

from marcha_common import cli_args
from marcha_common.contract import JOINT_NAMES, TOPIC_JOINT_ANGLES, TOPIC_JOINT_ANGLES_UNCERTAINTY
from marcha_common.qos import CONTROLLER_QOS
from marcha_common.ros_startup import default_environment, init_ros, split_ros_args
from marcha_common.fastpath import prepare_for_streaming
from marcha_common.messages import stamp_to_ns


def command_for(msg: JointState, joint: str, now_ns: int | None = None, max_age_s: float = 0.0,
                sigma: float = math.nan):
    """The controller's decision for one message: ``('track', angle rad, velocity rad/s,
    sigma rad)`` or ``('hold', reason)``.

    ``now_ns``: the current time (ns, the stamps' clock); with ``max_age_s`` > 0 an angle
    stamped more than that before ``now_ns`` is held (stale). ``sigma``: the angle's 1-sigma
    (rad) if known.
    """
    try:
        i = list(msg.name).index(joint)
    except ValueError:
        return ("hold", f"{joint} not published")
    angle = msg.position[i] if i < len(msg.position) else math.nan
    velocity = msg.velocity[i] if i < len(msg.velocity) else math.nan
    if not math.isfinite(angle):
        return ("hold", f"{joint} invalid")
    if max_age_s > 0.0 and now_ns is not None:
        age_s = (now_ns - stamp_to_ns(msg.header.stamp)) * 1e-9
        if age_s > max_age_s:
            return ("hold", f"{joint} stale ({age_s * 1e3:.0f} ms old)")
    return ("track", angle, velocity, sigma)


class ExampleController(Node):
    """Tracks one joint, holds it on NaN, on a stale stamp, and when the angles stop."""

    def __init__(self, joint: str, max_age_s: float = 0.05, **kwargs):
        super().__init__("example_controller", **kwargs)
        self.joint = joint
        self.max_age_s = float(max_age_s)
        self.received = 0
        self.decisions = []      # (stamp ns, decision) in order, for a test to read
        self._sigma = math.nan
        self._last_stamp_ns = None
        self._holding_silent = False
        self.create_subscription(JointState, TOPIC_JOINT_ANGLES, self._on_angles, CONTROLLER_QOS)
        self.create_subscription(JointState, TOPIC_JOINT_ANGLES_UNCERTAINTY, self._on_sigma, CONTROLLER_QOS)
        if self.max_age_s > 0.0:
            self.create_timer(self.max_age_s / 2.0, self._check_silence)

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_sigma(self, msg: JointState) -> None:
        if self.joint in msg.name:
            i = list(msg.name).index(self.joint)
            self._sigma = msg.position[i] if i < len(msg.position) else math.nan

    def _on_angles(self, msg: JointState) -> None:
        self.received += 1
        stamp = stamp_to_ns(msg.header.stamp)
        self._last_stamp_ns = stamp
        self._holding_silent = False
        self._decide(stamp, command_for(msg, self.joint, self._now_ns(), self.max_age_s, self._sigma))

    def _check_silence(self) -> None:
        """No message for ``max_age_s``: the last angle is stale, hold (said once)."""
        if self._holding_silent or self._last_stamp_ns is None:
            return
        age_s = (self._now_ns() - self._last_stamp_ns) * 1e-9
        if age_s > self.max_age_s:
            self._holding_silent = True
            self._decide(self._last_stamp_ns, ("hold", f"{self.joint} stale (no angles for {age_s * 1e3:.0f} ms)"))

    def _decide(self, stamp: int, decision) -> None:
        self.decisions.append((stamp, decision))
        if decision[0] == "track":
            print(f"{stamp} track {self.joint} {decision[1]:.6f} {decision[2]:.6f} {decision[3]:.6f}", flush=True)
        else:
            print(f"{stamp} hold {decision[1]}", flush=True)


def main(argv=None) -> int:
    """Console entry point (exits 0 when angles arrived, 1 when none did, 2 for bad input)."""
    return cli_args.run_cli(_main, argv)


def build_parser() -> cli_args.ArgumentParser:
    """The controller's command line (its values checked by :mod:`marcha_common.cli_args`)."""
    parser = cli_args.ArgumentParser(prog="example_controller", description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=cli_args.bounded_int(0, 10 ** 9), default=0,
                        help="exit after this many messages (0: never)")
    parser.add_argument("--timeout", type=cli_args.duration_s(allow_zero=True), default=0.0,
                        help="exit after this many seconds (0: never)")
    parser.add_argument("--joint", default="knee_flexion_r", choices=JOINT_NAMES, metavar="JOINT",
                        help="joint the controller tracks (a contract joint name)")
    parser.add_argument("--max-age", type=cli_args.duration_s(hi=60.0, allow_zero=True), default=0.05,
                        help="hold an angle stamped longer ago than this (s; 0: no age check)")
    return parser


def _main(argv) -> int:
    own, ros = split_ros_args(["example_controller"] + (sys.argv[1:] if argv is None else list(argv)))
    args = build_parser().parse_args(own)
    default_environment()
    init_ros(ros, signal_handlers=False)     # a bad ROS argument: one line, exit 2
    node = ExampleController(args.joint, args.max_age)
    start = time.monotonic()
    # A full garbage collection of everything start-up built, and rclpy's first warning,
    # each pause this loop for tens of ms: done before the stream (the graph's nodes do
    # the same).
    prepare_for_streaming()
    try:
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.05)
            if args.count and node.received >= args.count:
                break
            if args.timeout and time.monotonic() - start > args.timeout:
                break
    except KeyboardInterrupt:
        pass
    finally:
        received = node.received
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0 if received else 1


if __name__ == "__main__":
    sys.exit(main())
