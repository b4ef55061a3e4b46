#!/usr/bin/env python3
"""Timestamp quality of imu/data_raw: simulated rig (4 boards) -> can_bridge x4 -> DDS subscriber.

    python benchmarks/driver_timestamps.py [--seconds 8] [--rate 100] [--jitter-ms 0,1,2,5]

The rig delays every sample burst by a uniform random 0..jitter host-side latency
(on top of this process's own scheduling latency, reported as 'rig send late p99').
``--timestamp-source``: the bridges' parameter; 'auto' uses the virtual bus's frame
timestamps (one per frame, the same for every bridge, as socketcan's kernel stamps),
'receive' the time each bridge's thread read the frame (differs per bridge). Per
jitter: std and max deviation of the sample intervals (after the 1 s acquisition),
cross-board skew of the stamps of the same SYNC sample, and the stamp error against
the true sample time t0 + k/rate (median and p99 of |error| after acquisition).
"""
import argparse
import itertools
import os
import sys
import time
import uuid

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "src", "imu_driver"))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from imu_driver.can_bridge_node import CanBridgeNode  # noqa: E402
from imu_driver.contract import RIGHT_LEG_SEGMENTS as SEGS  # noqa: E402
from imu_driver.ros_common import IMU_QOS, stamp_to_ns  # noqa: E402
from imu_driver.simulated_rig import SimulatedRig, synthetic_source  # noqa: E402


def run(seconds, rate, jitter_s, ts_source, clock_ppm):
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    nodes = [CanBridgeNode(namespace=f"/{s}", context=ctx, parameter_overrides=[
        Parameter("board_id", value=i + 1), Parameter("channel", value=channel),
        Parameter("expected_rate_hz", value=float(rate)), Parameter("timestamp_source", value=ts_source),
        # The synthetic samples carry no DLPF delay: compare SYNC-time stamps with the truth.
        Parameter("compensate_filter_delay", value=False)])
        for i, s in enumerate(SEGS)]
    listener = Node("listener", context=ctx)
    got = {s: [] for s in SEGS}
    for s in SEGS:
        listener.create_subscription(Imu, f"/{s}/imu/data_raw", lambda m, s=s: got[s].append(stamp_to_ns(m.header.stamp)),
                                     IMU_QOS)
    for n in nodes + [listener]:
        ex.add_node(n)
    rig = SimulatedRig(synthetic_source(SEGS, rate, seconds), {s: i + 1 for i, s in enumerate(SEGS)},
                       channel=channel, jitter_s=jitter_s, start_delay_s=0.3, clock_ppm=clock_ppm)
    rig.record_lateness = True
    rig.start()
    end = time.monotonic() + seconds + 1.5
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.02)
    rig.stop()
    for n in nodes + [listener]:
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)
    period = rig.period_s
    skip = int(rate)                       # acquisition: first second
    stamps = {s: np.array(v) * 1e-9 for s, v in got.items()}
    n = min(len(v) for v in stamps.values())
    iv = np.concatenate([np.diff(stamps[s][skip:n]) for s in SEGS])
    ref = stamps["pelvis"][:n]
    skew = max(np.max(np.abs(stamps[s][skip:n] - ref[skip:])) for s in SEGS[1:])
    k = np.rint((ref - rig.t0_s) / period)
    err = np.abs(ref - (rig.t0_s + k * period))[skip:]
    lat = np.array(rig.sync_lateness_s)      # send time - deadline, includes the injected jitter
    return dict(n=n, expected=int(seconds * rate), iv_std=np.std(iv), iv_max=np.max(np.abs(iv - period)),
                skew=skew, err_med=np.median(err), err_p99=np.percentile(err, 99),
                rig_p99=np.percentile(lat, 99))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--jitter-ms", default="0,1,2,5")
    ap.add_argument("--timestamp-source", default="auto,receive")
    ap.add_argument("--clock-ppm", type=float, default=0.0, help="main board crystal error (tracked by the bridges)")
    o = ap.parse_args()
    print(f"4 boards, {o.rate:g} Hz, board crystal {o.clock_ppm:+g} ppm, {o.seconds:g} s per row; "
          "stats after the 1 s acquisition")
    print("| bridge timestamp_source | jitter (ms) | samples/board | interval std (ms) | interval max dev (ms) | cross-board skew max (ms) "
          "| stamp error median / p99 (ms) | rig send late p99 (ms) |")
    print("|---|---|---|---|---|---|---|---|")
    for src, j in itertools.product(o.timestamp_source.split(","), (float(x) for x in o.jitter_ms.split(","))):
        r = run(o.seconds, o.rate, j / 1000.0, src, o.clock_ppm)
        print(f"| {src} | {j:g} | {r['n']}/{r['expected']} | {r['iv_std'] * 1e3:.4f} | {r['iv_max'] * 1e3:.3f} | "
              f"{r['skew'] * 1e3:.4f} | {r['err_med'] * 1e3:.3f} / {r['err_p99'] * 1e3:.3f} | "
              f"{r['rig_p99'] * 1e3:.2f} |", flush=True)


if __name__ == "__main__":
    main()
