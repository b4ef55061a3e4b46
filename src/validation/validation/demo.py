"""``ros2 run validation demo``: the main job on the simulated rig, end to end.

Simulated Pyboards on python-can's virtual bus, one bridge and one EKF per segment, the
calibration node, the joint-angle node and the recorder, composed in one process
(``validation.graph``), go through the calibration protocol (static posture, hip
abduction/adduction, trunk bow) and walking. The session is recorded as an MCAP bag
under ``bags/``, then the recorded ``joint_angles`` are compared with the simulator's
ground truth (Pearson r, RMSE, Bland-Altman) and the table is printed.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

from imu_driver import contract


class _Monitor:
    """A controller-side view of the graph, for the progress line (not part of the graph)."""

    def __init__(self, node, segments):
        from geometry_msgs.msg import TransformStamped
        from sensor_msgs.msg import JointState

        from imu_driver.ros_common import CALIBRATION_QOS, CONTROLLER_QOS

        self.angles = 0
        self.valid_angles = 0
        self.last = {}
        self.calibrated = set()
        node.create_subscription(JointState, contract.TOPIC_JOINT_ANGLES, self._on_angles, CONTROLLER_QOS)
        for seg in segments:
            node.create_subscription(TransformStamped, f"/{seg}/{contract.TOPIC_CALIBRATION}",
                                     lambda _msg, s=seg: self.calibrated.add(s), CALIBRATION_QOS)

    def _on_angles(self, msg):
        self.angles += 1
        self.last = dict(zip(msg.name, msg.position))
        if any(math.isfinite(v) for v in msg.position):
            self.valid_angles += 1


def _progress_line(rig, mon, n_segments, wall_s):
    phase, done, total = rig.progress()
    knee = mon.last.get("knee_flexion_r", float("nan"))
    knee_txt = f"{math.degrees(knee):6.1f}°" if math.isfinite(knee) else "   --  "
    bar_w = 24
    filled = int(bar_w * min(1.0, done / total)) if total else 0
    return (f"[{'#' * filled}{'.' * (bar_w - filled)}] {done:5.1f}/{total:.0f} s  phase {phase:<12} "
            f"calibrated {len(mon.calibrated)}/{n_segments}  angle msgs {mon.angles:6d} "
            f"(valid {mon.valid_angles:6d})  knee_r {knee_txt}  wall {wall_s:5.1f} s")


def main(args=None) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.utilities import remove_ros_args

    from imu_driver.ros_common import ParameterError, default_environment
    from validation.graph import DEFAULT_BOARD_IDS, GraphConfig, build_graph, shutdown_graph

    argv = sys.argv if args is None else args
    parser = argparse.ArgumentParser(prog="ros2 run validation demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=1, help="simulated subject (default 1)")
    parser.add_argument("--walk", type=float, default=40.0, help="walking time after the protocol, s (default 40)")
    parser.add_argument("--segments", default=",".join(contract.RIGHT_LEG_SEGMENTS),
                        help="segments worn, comma-separated, or 'all' for both legs (default: pelvis and right leg)")
    parser.add_argument("--rate", type=float, default=100.0, help="board sample rate, Hz (default 100)")
    parser.add_argument("--real-time-factor", type=float, default=1.0,
                        help="simulated seconds per wall-clock second (default 1: real time)")
    parser.add_argument("--out", default="", help="output directory (default bags/demo_<date>_<time>)")
    ns = parser.parse_args(remove_ros_args(argv)[1:])
    segs = contract.SEGMENTS if ns.segments == "all" else tuple(s.strip() for s in ns.segments.split(","))
    try:
        for s in segs:
            contract.check_segment(s)
    except ValueError as exc:
        parser.exit(2, f"error: --segments: {exc}\n")
    root = os.environ.get("MARCHA_ROOT", os.getcwd())
    out = ns.out or os.path.join(root, "bags", time.strftime("demo_%Y%m%d_%H%M%S"))
    if os.path.exists(os.path.join(out, "bag")):
        parser.exit(2, f"error: {out}/bag exists already; choose another --out\n")
    os.makedirs(out, exist_ok=True)
    bag = os.path.join(out, "bag")
    truth = os.path.join(out, "ground_truth.csv")
    cfg = GraphConfig(segments=segs, board_ids=dict(DEFAULT_BOARD_IDS), rate_hz=ns.rate, sim=True,
                      sim_seed=ns.seed, sim_walk_s=ns.walk, sim_real_time_factor=ns.real_time_factor,
                      ground_truth_csv=truth, record=bag, session_file=os.path.join(out, "calibration.yaml"),
                      subject_id=f"sim{ns.seed:03d}", session_id=os.path.basename(out),
                      channel=f"marcha-demo-{os.getpid()}")

    default_environment()
    rclpy.init(args=argv)
    nodes = {}
    try:
        try:
            nodes = build_graph(cfg)
        except ParameterError as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)
        monitor_node = rclpy.create_node("demo_monitor")
        mon = _Monitor(monitor_node, segs)
        executor = SingleThreadedExecutor()
        for node in list(nodes.values()) + [monitor_node]:
            executor.add_node(node)
        rig = nodes["pyboard_sim"].rig
        print(f"marcha demo: simulated subject {ns.seed}, segments {', '.join(segs)}, {ns.rate:g} Hz, "
              f"DDS domain {os.environ.get('ROS_DOMAIN_ID', '0')} on {os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')}",
              flush=True)
        print(f"  writing {out}/", flush=True)
        t_start = time.monotonic()
        next_line = t_start
        tty = sys.stdout.isatty()
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if now >= next_line:
                line = _progress_line(rig, mon, len(segs), now - t_start)
                print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
                next_line = now + (0.5 if tty else 5.0)
            _, done, total = rig.progress()
            if done >= total:
                break
        # Let the last samples drain through the graph before the recorder closes.
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.05)
        print(("\r" if tty else "") + _progress_line(rig, mon, len(segs), time.monotonic() - t_start), flush=True)
    except KeyboardInterrupt:
        print("\ninterrupted: closing the bag", file=sys.stderr)
    finally:
        shutdown_graph(nodes)
        if rclpy.ok():
            rclpy.shutdown()

    if mon.valid_angles == 0:
        print("error: no valid joint angles arrived on joint_angles; see the log above", file=sys.stderr)
        sys.exit(1)
    from validation.compare import format_summary_table, run_compare
    print(f"\ncomparing {bag} with the simulator's ground truth {truth}", flush=True)
    summary = run_compare(bag, truth, os.path.join(out, "report"), reference_format="auto")
    print(format_summary_table(summary))
    print(f"\nbag: {bag}\nreport: {os.path.join(out, 'report', 'summary.md')}")


if __name__ == "__main__":
    main()
