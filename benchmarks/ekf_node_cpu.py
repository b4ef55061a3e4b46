#!/usr/bin/env python3
"""CPU one ``ekf_node`` process uses when fed over DDS at given sample rates.

    python benchmarks/ekf_node_cpu.py [--rates 100,500] [--seconds 10] [--profile DIR]

Starts ``python -m ekf_fusion.ekf_node`` in namespace /shank_r as its own process (as
``ros2 run`` would), latches a calibration, publishes synthetic raw samples (slow swinging
motion, exact gravity) in real time from this process, and reads the node's CPU time
(user + system, /proc/PID/stat) over the feeding window only (start-up and a warm-up until
the first imu/data excluded). Prints
a table: rate, samples sent, imu/data received, CPU µs per sample and the resulting
CPU % of one core at that rate (µs/sample × rate).
``--profile DIR`` runs the node under cProfile (slower: for where the time goes, not for
the CPU figures) and writes ``DIR/ekf_node_<rate>.prof`` (the node is stopped with SIGINT so
the profile is written); the top entries are printed.
Linux only (/proc). Keep ROS_DOMAIN_ID / ROS_AUTOMATIC_DISCOVERY_RANGE set by the caller.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import Imu

from marcha_common.qos import CALIBRATION_QOS, DIAGNOSTICS_QOS, IMU_QOS
from marcha_common.messages import ns_to_stamp, rotation_to_quaternion_msg

G = 9.80665
PROFILED_NODE = """
import cProfile, sys, time
from ekf_fusion.ekf_node import main
out = sys.argv[1]
pr = cProfile.Profile(time.process_time)
try:
    pr.runcall(main, sys.argv[2:])
except SystemExit:
    pass
pr.dump_stats(out)
"""


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(rate_hz: float, seconds: float, profile_dir: str | None = None):
    ros_args = ["--ros-args", "-r", "__ns:=/shank_r", "-p", "init_duration_s:=0.2"]
    if profile_dir is None:
        cmd = [sys.executable, "-m", "ekf_fusion.ekf_node", *ros_args]
    else:
        # CPU-time profiler (process_time): on a shared machine wall time mostly measures the others.
        out = os.path.join(profile_dir, f"ekf_node_{rate_hz:.0f}.prof")
        cmd = [sys.executable, "-c", PROFILED_NODE, out, *ros_args]
    proc = subprocess.Popen(cmd,
                            env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = Node("ekf_cpu_feeder", context=ctx)
    raw = node.create_publisher(Imu, "/shank_r/imu/data_raw", IMU_QOS)
    cal = node.create_publisher(TransformStamped, "/shank_r/calibration", CALIBRATION_QOS)
    received = []
    node.create_subscription(Imu, "/shank_r/imu/data", lambda m: received.append(1), IMU_QOS)
    node_counts = {}

    def on_diagnostics(arr):
        for st in arr.status:
            if st.name.startswith("shank_r/ekf_node"):
                node_counts.update({kv.key: kv.value for kv in st.values})
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, DIAGNOSTICS_QOS)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 30.0
        while node.count_subscribers("/shank_r/imu/data_raw") < 1 or node.count_publishers("/shank_r/imu/data") < 1:
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError("ekf_node did not come up within 30 s")
        msg = TransformStamped()
        msg.header.frame_id, msg.child_frame_id = "shank_r", "shank_r_imu"
        ns_to_stamp(int(0.1e9), msg.header.stamp)
        rotation_to_quaternion_msg(Rotation.identity(), msg.transform.rotation)
        cal.publish(msg)
        # Warm-up, not measured: rest samples until the node publishes (discovery on both
        # sides done, filter initialised, calibration applied).
        warm = 0
        deadline = time.monotonic() + 30.0
        while not received:
            m = Imu()
            ns_to_stamp(int(warm / rate_hz * 1e9), m.header.stamp)
            m.header.frame_id = "shank_r_imu"
            m.linear_acceleration.z = G
            raw.publish(m)
            warm += 1
            executor.spin_once(timeout_sec=1.0 / rate_hz)
            if time.monotonic() > deadline:
                raise RuntimeError("ekf_node published nothing within 30 s of warm-up")
        received.clear()
        n = int(rate_hz * seconds)
        cpu0, wall0 = cpu_seconds(proc.pid), time.monotonic()
        for i in range(n):
            t = i / rate_hz
            stamp_s = (warm + i) / rate_hz
            # Still for 1 s, then a 1 Hz swing of ±30° about y.
            angle = 0.0 if t < 1.0 else np.radians(30.0) * np.sin(2 * np.pi * (t - 1.0))
            rate = 0.0 if t < 1.0 else np.radians(30.0) * 2 * np.pi * np.cos(2 * np.pi * (t - 1.0))
            a = Rotation.from_euler("y", angle).inv().apply([0.0, 0.0, G])
            m = Imu()
            ns_to_stamp(int(stamp_s * 1e9), m.header.stamp)
            m.header.frame_id = "shank_r_imu"
            m.orientation_covariance[0] = -1.0
            m.angular_velocity.y = float(rate)
            m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = (float(v) for v in a)
            raw.publish(m)
            executor.spin_once(timeout_sec=0.0)
            sleep = wall0 + (i + 1) / rate_hz - time.monotonic()
            if sleep > 0:
                time.sleep(sleep)
        end = time.monotonic() + 10.0
        while len(received) < n and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        cpu1 = cpu_seconds(proc.pid)
        cpu = cpu1 - cpu0
        # CPU % of one core the node needs at this rate = CPU per sample × rate (the wall time
        # also holds the catch-up after feeding, so cpu/wall would understate it).
        print(f"  {rate_hz:.0f} Hz: node diagnostics say samples={node_counts.get('samples')} "
              f"published={node_counts.get('published')} (warm-up {warm} included)", file=sys.stderr)
        return n, len(received), 100.0 * cpu / n * rate_hz, 1e6 * cpu / n
    finally:
        if profile_dir is not None:
            proc.send_signal(signal.SIGINT)  # a clean rclpy shutdown: cProfile writes its file
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                pass
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--rates", default="100,500")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--profile", default=None, help="directory for cProfile output of the node process")
    args = ap.parse_args(argv)
    if args.profile:
        os.makedirs(args.profile, exist_ok=True)
    rows = [(float(r), *measure(float(r), args.seconds, args.profile)) for r in args.rates.split(",")]
    print(f"\nekf_node CPU, one process, fed over DDS for {args.seconds:.0f} s per rate")
    print(f"{'rate Hz':>8} | {'sent':>6} | {'imu/data':>8} | {'CPU % core':>10} | {'CPU µs/sample':>13}")
    print("-" * 9 + "|" + "-" * 8 + "|" + "-" * 10 + "|" + "-" * 12 + "|" + "-" * 14)
    for rate, n, got, pct, us in rows:
        print(f"{rate:8.0f} | {n:6d} | {got:8d} | {pct:10.1f} | {us:13.0f}")
    if args.profile:
        import pstats
        for rate, *_ in rows:
            path = os.path.join(args.profile, f"ekf_node_{rate:.0f}.prof")
            if os.path.exists(path):
                print(f"\n--- cProfile of the node at {rate:.0f} Hz (whole run incl. start-up), by own time")
                pstats.Stats(path).sort_stats("tottime").print_stats(15)
    return 0


if __name__ == "__main__":
    sys.exit(main())
