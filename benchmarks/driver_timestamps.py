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

``--free-running --board-ppm -150,80,0,200``: no SYNC; every board samples on its own
timer with its own crystal error, phase and counter (``SimulatedRig(sync=False)``), so
each bridge must track its own board's drift. Per board: the crystal error its clock
estimated, the stamp error against the board's true sample instants after
``--settle-s``, the interval jitter, and the error a nominal-period mapping (no drift
correction) would reach by the end. The bridges' stamps are read from their sample
clocks (in free-running mode a message does not say which board sample it is).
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
from marcha_common.contract import RIGHT_LEG_SEGMENTS as SEGS  # noqa: E402
from marcha_common.qos import IMU_QOS  # noqa: E402
from marcha_common.messages import stamp_to_ns  # noqa: E402
from imu_driver.simulated_rig import SimulatedRig, synthetic_source  # noqa: E402


def run(seconds, rate, jitter_s, ts_source, clock_ppm, share=True):
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    nodes = [CanBridgeNode(namespace=f"/{s}", context=ctx, parameter_overrides=[
        Parameter("board_id", value=i + 1), Parameter("channel", value=channel),
        Parameter("expected_rate_hz", value=float(rate)), Parameter("timestamp_source", value=ts_source),
        Parameter("share_sync_clock", value=share),
        # The synthetic samples carry no DLPF delay: compare SYNC-time stamps with the truth.
        Parameter("compensate_filter_delay", value=False)])
        for i, s in enumerate(SEGS)]
    listener = Node("listener", context=ctx)
    got = {s: [] for s in SEGS}
    for s in SEGS:
        listener.create_subscription(Imu, f"/{s}/imu/data_raw",
                                     lambda m, s=s: got[s].append(stamp_to_ns(m.header.stamp)), IMU_QOS)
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
    late_skip = min(int(5 * rate), n - 1)          # after 5 s: once the drift fit has a baseline
    skew5 = max(np.max(np.abs(stamps[s][late_skip:n] - ref[late_skip:])) for s in SEGS[1:])
    k = np.rint((ref - rig.t0_s) / period)
    err = np.abs(ref - (rig.t0_s + k * period))[skip:]
    lat = np.array(rig.sync_lateness_s)      # send time - deadline, includes the injected jitter
    return dict(n=n, expected=int(seconds * rate), iv_std=np.std(iv), iv_max=np.max(np.abs(iv - period)),
                skew=skew, skew5=skew5, err_med=np.median(err), err_p99=np.percentile(err, 99),
                rig_p99=np.percentile(lat, 99))


def run_free(seconds, rate, board_ppm, jitter_s, settle_s):
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    nodes = [CanBridgeNode(namespace=f"/{s}", context=ctx, parameter_overrides=[
        Parameter("board_id", value=i + 1), Parameter("channel", value=channel),
        Parameter("expected_rate_hz", value=float(rate)), Parameter("compensate_filter_delay", value=False)])
        for i, s in enumerate(SEGS)]
    got = {s: [] for s in SEGS}
    for s, n in zip(SEGS, nodes):
        clock = n.stream._own_clock      # noqa: SLF001 - free-running: the board's own clock stamps
        inner = clock.stamp
        clock.stamp = lambda k, inner=inner, out=got[s]: out.append((k, inner(k))) or out[-1][1]
        ex.add_node(n)
    rig = SimulatedRig(synthetic_source(SEGS, rate, seconds), {s: i + 1 for i, s in enumerate(SEGS)},
                       channel=channel, jitter_s=jitter_s, start_delay_s=0.3, sync=False,
                       board_clock_ppm=dict(zip(SEGS, board_ppm)))
    rig.start()
    end = time.monotonic() + seconds + 1.0
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.02)
    rig.stop()
    rows = []
    for s, n in zip(SEGS, nodes):
        k = np.array([x[0] for x in got[s]], dtype=float)
        st = np.array([x[1] for x in got[s]])
        k_local = k - (rig.board_counter_start[s] & 0xFFFF)
        truth = rig.sample_time(s, k_local)
        settled = truth - rig.t0_s >= settle_s
        err = np.abs(st - truth)[settled]
        iv = np.diff(st[settled])
        i0 = int(np.argmax(settled))              # a nominal-period mapping, exact at the settle time
        nominal_end = abs(truth[i0] + (k[-1] - k[i0]) / rate - truth[-1])
        rows.append(dict(seg=s, ppm=rig.board_clock_ppm[s], est=(n.stream.clock.period_s * rate - 1) * 1e6,
                         n=len(st), med=np.median(err), p99=np.percentile(err, 99), max=np.max(err),
                         iv_std=np.std(iv), nominal_end=nominal_end,
                         source=n.stream.sync_heard))
    for n in nodes:
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--jitter-ms", default="0,1,2,5")
    ap.add_argument("--timestamp-source", default="auto,receive")
    ap.add_argument("--share-sync-clock", default="true",
                    help="bridges' share_sync_clock: 'true', 'false' or 'true,false' (one process, one bus)")
    ap.add_argument("--clock-ppm", type=float, default=0.0, help="main board crystal error (tracked by the bridges)")
    ap.add_argument("--free-running", action="store_true", help="no SYNC: every board on its own crystal")
    ap.add_argument("--board-ppm", default="-150,80,0,200", help="free-running: crystal error per board, ppm")
    ap.add_argument("--settle-s", type=float, default=5.0, help="free-running: stats after this much session time")
    o = ap.parse_args()
    if o.free_running:
        ppm = [float(x) for x in o.board_ppm.split(",")]
        for j in (float(x) for x in o.jitter_ms.split(",")):
            rows = run_free(o.seconds, o.rate, ppm, j / 1000.0, o.settle_s)
            print(f"free-running (no SYNC), 4 boards, {o.rate:g} Hz, {o.seconds:g} s, receive jitter {j:g} ms; "
                  f"stats after {o.settle_s:g} s")
            print("| board | crystal (ppm) | estimated (ppm) | samples | stamp error median / p99 / max (ms) "
                  "| interval std (ms) | error of a nominal-period mapping (no drift correction) by the end (ms) |")
            print("|---|---|---|---|---|---|---|")
            for r in rows:
                print(f"| {r['seg']} | {r['ppm']:+g} | {r['est']:+.1f} | {r['n']} | {r['med'] * 1e3:.3f} / "
                      f"{r['p99'] * 1e3:.3f} / {r['max'] * 1e3:.3f} | {r['iv_std'] * 1e3:.4f} | "
                      f"{r['nominal_end'] * 1e3:.2f} |", flush=True)
        return
    print(f"4 boards, {o.rate:g} Hz, board crystal {o.clock_ppm:+g} ppm, {o.seconds:g} s per row; "
          "stats after the 1 s acquisition")
    print("| bridge timestamp_source | shared SYNC clock | jitter (ms) | samples/board | interval std (ms) "
          "| interval max dev (ms) | cross-board skew max after 1 s / 5 s (ms) "
          "| stamp error median / p99 (ms) | rig send late p99 (ms) |")
    print("|---|---|---|---|---|---|---|---|---|")
    shares = [x.strip().lower() == "true" for x in o.share_sync_clock.split(",")]
    for src, share, j in itertools.product(o.timestamp_source.split(","), shares,
                                           [float(x) for x in o.jitter_ms.split(",")]):
        r = run(o.seconds, o.rate, j / 1000.0, src, o.clock_ppm, share)
        print(f"| {src} | {'yes' if share else 'no'} | {j:g} | {r['n']}/{r['expected']} "
              f"| {r['iv_std'] * 1e3:.4f} | {r['iv_max'] * 1e3:.3f} | "
              f"{r['skew'] * 1e3:.4f} / {r['skew5'] * 1e3:.4f} | {r['err_med'] * 1e3:.3f} / {r['err_p99'] * 1e3:.3f} | "
              f"{r['rig_p99'] * 1e3:.2f} |", flush=True)


if __name__ == "__main__":
    main()
