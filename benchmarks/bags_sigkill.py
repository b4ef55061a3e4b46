#!/usr/bin/env python3
"""How much of a SIGKILLed recording is recovered (recorder process, real DDS, repair).

Each trial starts ``python -m validation.record`` in its own process, publishes 7 IMU
streams at 100 Hz (the rig's raw rate) for a random time, kills the recorder with
SIGKILL while it records, repairs the bag and counts what is back: the recovered
fraction of the messages sent, and the tail lost (seconds of sample time between the
last recovered message and the kill).  Target (issue 7): everything up to the last
second is recovered.

    python benchmarks/bags_sigkill.py [--trials 3] [--flush 0.5]
"""
from __future__ import annotations

import argparse
import os
import random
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

from marcha_common import contract
from marcha_common.qos import IMU_QOS
from marcha_common.cdr import header_stamp_ns
from validation.bag_reader import BagReader
from validation.bag_repair import repair_bag


def trial(tmp: Path, k: int, run_s: float, flush: float, ctx, node, ex):
    bag = tmp / f"kill_{k}"
    rec = subprocess.Popen([sys.executable, "-m", "validation.record", "--ros-args", "-p", f"output:={bag}",
                            "-p", f"flush_period_s:={flush}", "-p", "discovery_period_s:=0.2",
                            "-p", f"topic_regex:=^/k{k}_.*/imu/data_raw$"],
                           env=os.environ, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pubs = [node.create_publisher(Imu, f"/k{k}_{seg}/imu/data_raw", IMU_QOS) for seg in contract.SEGMENTS]
    end = time.monotonic() + 30
    while any(p.get_subscription_count() == 0 for p in pubs) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.5)
    msg = Imu()
    sent = 0
    t0 = time.perf_counter()
    i = 0
    while time.perf_counter() - t0 < run_s:
        target = t0 + i * 0.01
        while time.perf_counter() < target:
            time.sleep(0.0005)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(i * 10_000_000, 1_000_000_000)
        data = serialize_message(msg)
        for p in pubs:
            p.publish(data)
        sent += len(pubs)
        i += 1
    kill_sample = i  # samples 0..i-1 were sent before the kill
    rec.send_signal(signal.SIGKILL)
    rec.wait(timeout=10)
    for p in pubs:
        node.destroy_publisher(p)
    t_r = time.perf_counter()
    reports = repair_bag(bag)
    repair_s = time.perf_counter() - t_r
    reader = BagReader(bag)
    got = 0
    newest = -1
    for m in reader.messages(ordered=False):
        if m.topic.startswith(f"/k{k}_"):
            got += 1
            newest = max(newest, header_stamp_ns(m.data))
    lost_tail_s = (kill_sample - 1) * 0.01 - newest * 1e-9 if newest >= 0 else run_s
    size = sum(f.stat().st_size for f in bag.glob("*.mcap.orig"))
    return run_s, sent, got, lost_tail_s, repair_s, size, reports[0].torn_bytes, three_counts(bag)


def three_counts(bag: Path) -> tuple:
    """Messages of the repaired bag: (metadata.yaml's claim, rosbags, mcap)."""
    import yaml
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    with Reader(bag) as r:
        n_rosbags = sum(1 for _ in r.messages())
    n_mcap = 0
    for rel in info["relative_file_paths"]:
        with open(bag / rel, "rb") as fh:
            n_mcap += sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
    return info["message_count"], n_rosbags, n_mcap


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--flush", type=float, default=0.5, help="recorder flush_period_s")
    ap.add_argument("--seed", type=int, default=1)
    opts = ap.parse_args()
    rng = random.Random(opts.seed)
    tmp = Path(tempfile.mkdtemp(prefix="bags_sigkill_"))
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("sigkill_bench", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    rows = []
    try:
        for k in range(opts.trials):
            rows.append(trial(tmp, k, rng.uniform(4.0, 8.0), opts.flush, ctx, node, ex))
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        shutil.rmtree(tmp, ignore_errors=True)
    print("| run (s) | sent | recovered | fraction | tail lost (s) | torn bytes | repair (s) "
          "| claimed / rosbags / mcap |")
    print("|---------|------|-----------|----------|---------------|------------|------------|--------------------------|")
    for run_s, sent, got, tail, rep, _size, torn, (claimed, n_rb, n_mc) in rows:
        same = "equal" if claimed == n_rb == n_mc else "DIFFER"
        print(f"| {run_s:7.2f} | {sent:4d} | {got:9d} | {got / sent:8.3f} | {tail:13.3f} | {torn:10d} | {rep:10.3f} "
              f"| {claimed} / {n_rb} / {n_mc} {same} |")
    worst = max(r[3] for r in rows)
    whole = all(len(set(r[7])) == 1 for r in rows)
    print(f"every repaired bag reads whole (claimed = rosbags = mcap): {'yes' if whole else 'NO'}")
    print(f"\nflush period {opts.flush} s: worst tail lost {worst:.3f} s "
          f"({'within' if worst <= 1.0 else 'MORE than'} the 1 s target)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
