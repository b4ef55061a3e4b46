#!/usr/bin/env python3
"""The lab chain live: board files → simulated Pyboards on CAN → bridges → calibration_node.

    python benchmarks/calibration_live.py [--seed 4] [--segments pelvis,thigh_r,shank_r,foot_r]

1. For each board of the simulated rig (``Mpu6050Model`` with the rig's seed and DLPF),
   a simulated six-position recording is fitted (``calibration.sensor_model``) and
   written as ``board_<id>.yaml`` (``calibration.board_file``) into a temporary dir.
2. One process composes ``PyboardSimNode`` (python-can ``virtual`` bus, real time),
   one ``CanBridgeNode`` per segment loading its board file, ``CalibrationNode``
   (automatic mode) and a subscriber, over real DDS (loopback).
3. Prints, per segment, the error of the latched ``<seg>/calibration`` against the
   simulated truth (inclination / heading, ``inclination_heading_error_deg``) and the
   wall time from the end of ``static_end`` in the rig to the publication.
Takes the session's length in real time (~25 s for the right leg).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for pkg in ("imu_driver", "calibration", "validation"):
    sys.path.insert(0, os.path.join(REPO, "src", pkg))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import rclpy  # noqa: E402
from geometry_msgs.msg import TransformStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from calibration.calibration_node import CalibrationNode  # noqa: E402
from imu_driver.can_bridge_node import CanBridgeNode  # noqa: E402
from imu_driver.pyboard_sim_node import PyboardSimNode  # noqa: E402
from marcha_common.qos import CALIBRATION_QOS  # noqa: E402
from marcha_common.messages import quaternion_msg_to_rotation  # noqa: E402
from marcha_common.rotations import inclination_heading_error_deg  # noqa: E402
from imu_driver.simulation import draw_subject  # noqa: E402
from validation.demo import calibrate_simulated_boards  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--segments", default="pelvis,thigh_r,shank_r,foot_r")
    ap.add_argument("--timeout-s", type=float, default=90.0)
    args = ap.parse_args()
    segs = args.segments.split(",")
    boards = {s: i + 1 for i, s in enumerate(segs)}
    tmp = tempfile.mkdtemp(prefix="marcha-boards-")
    # The lab's once-per-board step (six positions, gyro correction from the turns), as the demo does it.
    calibrate_simulated_boards(tmp, segs, boards, args.seed, 100.0)
    files = {s: os.path.join(tmp, f"board_{boards[s]}.yaml") for s in segs}

    ctx = Context()
    rclpy.init(context=ctx)
    ex = MultiThreadedExecutor(num_threads=4, context=ctx)
    nodes = [PyboardSimNode(context=ctx, parameter_overrides=[
        Parameter("segments", value=segs), Parameter("board_ids", value=[boards[s] for s in segs]),
        Parameter("subject_seed", value=args.seed), Parameter("walk_s", value=3.0)])]
    nodes += [CanBridgeNode(context=ctx, namespace=f"/{s}", parameter_overrides=[
        Parameter("board_id", value=boards[s]), Parameter("sensor_calibration_file", value=files[s])]) for s in segs]
    cal = CalibrationNode(context=ctx, parameter_overrides=[Parameter("segments", value=segs)])
    probe = Node("calibration_live_probe", context=ctx)
    nodes += [cal, probe]
    got, published_at, rig_phase = {}, {}, {}
    for s in segs:
        probe.create_subscription(TransformStamped, f"{s}/calibration",
                                  lambda m, s=s: (got.__setitem__(s, m), published_at.setdefault(s, time.monotonic())),
                                  CALIBRATION_QOS)

    def on_rig(msg):
        # "phase <name> <done>/<total> s, ..." at 1 Hz: phase starts known to ±1 s.
        words = msg.data.split()
        if len(words) > 1 and words[0] == "phase":
            rig_phase.setdefault(words[1], time.monotonic())

    probe.create_subscription(String, "rig/status", on_rig, 10)
    for n in nodes:
        ex.add_node(n)
    t0 = time.monotonic()
    while time.monotonic() - t0 < args.timeout_s and len(got) < len(segs):
        ex.spin_once(timeout_sec=0.1)
    subject = draw_subject(args.seed)
    print(f"Live chain, subject seed {args.seed}, {len(segs)} boards with six-position files: "
          f"node state '{cal.state}' after {time.monotonic() - t0:.1f} s")
    print(f"{'segment':<9} {'inclination (deg)':>18} {'heading (deg)':>14}")
    for s in segs:
        if s in got:
            inc, head = inclination_heading_error_deg(quaternion_msg_to_rotation(got[s].transform.rotation),
                                                      subject.mounting[s])
            print(f"{s:<9} {inc:18.2f} {head:14.2f}")
        else:
            print(f"{s:<9} {'not published':>18}")
    if got and "walk" in rig_phase:
        print(f"published {max(published_at.values()) - rig_phase['walk']:+.1f} s (±1 s) after the rig started "
              f"walking (static_end is accepted once 1.5 s of it are still)")
    print(f"status: {cal._status()['message']}")
    ex.shutdown()
    for n in nodes:
        n.destroy_node()
    rclpy.shutdown(context=ctx)


if __name__ == "__main__":
    main()
