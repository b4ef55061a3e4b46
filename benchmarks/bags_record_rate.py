#!/usr/bin/env python3
"""The recorder's highest message rate kept up with (RecorderNode in its own process, real DDS).

This process publishes sensor_msgs/Imu (the contract's IMU QoS: RELIABLE, KEEP_LAST 200) on
7 topics at increasing total rates for a few seconds each; the recorder (``python -m
validation.record``) writes them; afterwards the bag is read back and each level's
messages are counted.  A level is "kept up" when every message sent is in the bag.
(The live rig needs 7 IMUs x 100 Hz raw + 7 x 100 Hz orientations + 100 Hz joint angles
≈ 1.5 k msg/s.)

    python benchmarks/bags_record_rate.py [--seconds 3] [--rates 700 1400 2800 5600]
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu

from marcha_common.qos import IMU_QOS
from validation.bag_reader import BagReader

N_TOPICS = 7


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[700, 1400, 2800, 5600], help="total msg/s")
    opts = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bags_record_rate_"))
    bag = tmp / "bag"
    rec = subprocess.Popen([sys.executable, "-m", "validation.record", "--ros-args", "-p", f"output:={bag}",
                            "-p", "topic_regex:=^/bench_[0-9]+/imu/data_raw$", "-p", "discovery_period_s:=0.2",
                            "-p", "compression:=zstd"], env=os.environ, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("bench_publisher", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    sent = {}
    try:
        for level, rate in enumerate(opts.rates):
            pubs = [node.create_publisher(Imu, f"/bench_{level * N_TOPICS + k}/imu/data_raw", IMU_QOS)
                    for k in range(N_TOPICS)]
            end = time.monotonic() + 20
            while any(p.get_subscription_count() == 0 for p in pubs) and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
            time.sleep(0.5)
            msg = Imu()
            msg.header.frame_id = "bench_imu"
            period = N_TOPICS / rate
            n = int(opts.seconds * rate / N_TOPICS)
            t0 = time.perf_counter()
            for i in range(n):
                target = t0 + i * period
                while time.perf_counter() < target:
                    pass  # spin-wait: sleep() granularity would cap the rate
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(i, 1_000_000_000)
                data = serialize_message(msg)
                for p in pubs:
                    p.publish(data)
            achieved = n * N_TOPICS / (time.perf_counter() - t0)
            sent[level] = (rate, achieved, n)
            time.sleep(1.0)
        time.sleep(2.0)
    finally:
        rec.send_signal(signal.SIGINT)
        try:
            rec.wait(timeout=30)
        except subprocess.TimeoutExpired:
            rec.kill()
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    reader = BagReader(bag)
    counts = {}
    for m in reader.messages(ordered=False):
        if not m.topic.startswith("/bench_"):
            continue  # the recorder's own /session_info
        level = int(m.topic.split("_")[1].split("/")[0]) // N_TOPICS
        counts[level] = counts.get(level, 0) + 1
    print("| offered msg/s | achieved msg/s | sent | recorded | lost | kept up |")
    print("|---------------|----------------|------|----------|------|---------|")
    best = 0.0
    for level, (rate, achieved, n) in sent.items():
        total = n * N_TOPICS
        got = counts.get(level, 0)
        ok = got == total
        if ok:
            best = max(best, achieved)
        print(f"| {rate:13.0f} | {achieved:14.0f} | {total:4d} | {got:8d} | {total - got:4d} "
              f"| {'yes' if ok else 'NO':7s} |")
    print(f"\nhighest rate kept up with: {best:.0f} msg/s (7 topics, Imu messages of "
          f"{len(serialize_message(Imu()))} bytes, zstd chunks, flush every 0.5 s)")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
