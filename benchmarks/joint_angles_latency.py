#!/usr/bin/env python3
"""Latency of joint_angle_node alone: imu/data publish -> joint_angles receive.

For 4 and 7 segments at 100, 200 and 500 Hz, with the node composed (source, node and
sink nodes in this process, one executor) and separate (the node in its own process,
source and sink here). Latency is measured from the publish of the last segment's
sample of an instant to the receipt of that instant's JointState (same clock).
"dropped" = instants never received; "NaN" = instants received with a NaN joint
(the deadline fired because a segment's sample came too late). "node CPU" (separate
mode) is the node process's CPU time per wall second: its cost independent of the
machine's load; "load" is the 1-min load average at the end of the case (2 cores).

With ``--missing`` the last segment stops half-way and the table gives the time from
the publish of the first instant without it to its NaN JointState and to the first
ERROR diagnostic (the issue asks for both within two sample periods).

Usage: python benchmarks/joint_angles_latency.py [--seconds 3] [--profile] [--missing]
Needs `. scripts/env.sh` and ROS_DOMAIN_ID set (DDS stays on loopback).
"""
from __future__ import annotations

import argparse
import cProfile
import io
import math
import os
import pstats
import subprocess
import sys
import threading
import time

import numpy as np

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState

from marcha_common.contract import RIGHT_LEG_SEGMENTS, SEGMENTS
from marcha_common.qos import IMU_QOS, JOINT_ANGLES_QOS
from marcha_common.messages import ns_to_stamp, rotation_to_quaternion_msg, stamp_to_ns
from marcha_common.rotations import Rotation


class Source(Node):
    """Publishes every segment's imu/data at ``rate`` from a timer (a bridge+EKF stand-in)."""

    def __init__(self, segments, rate, n_instants, **kwargs):
        super().__init__("latency_source", **kwargs)
        self.segments = segments
        self.pubs = [self.create_publisher(Imu, f"{s}/imu/data", IMU_QOS) for s in segments]
        self.rate = rate
        self.n = n_instants
        self.k = 0
        self.sent_wall = {}
        rng = np.random.default_rng(0)
        self.rots = [Rotation.from_rotvec(rng.normal(0, 0.3, 3)) for _ in segments]
        self.t0_ns = 1_700_000_000_000_000_000
        self.start_wall = None
        self.timer = None
        self.silent_index = -1   # --missing: this segment stops at instant silent_from
        self.silent_from = 0

    def begin(self):
        self.start_wall = time.monotonic()
        self.timer = self.create_timer(1.0 / self.rate / 2.0, self._tick)

    def _tick(self):
        # Catch up on the schedule (a timer in Python is not exact): publish every due instant.
        due = int((time.monotonic() - self.start_wall) * self.rate) + 1
        while self.k < min(due, self.n):
            t_ns = self.t0_ns + int(round(self.k * 1e9 / self.rate))
            for i, (pub, rot) in enumerate(zip(self.pubs, self.rots)):
                if i == self.silent_index and self.k >= self.silent_from:
                    continue
                msg = Imu()
                ns_to_stamp(t_ns, msg.header.stamp)
                msg.header.frame_id = "world"
                rotation_to_quaternion_msg(rot, msg.orientation)
                pub.publish(msg)
            self.sent_wall[t_ns] = time.monotonic()
            self.k += 1


class Sink(Node):
    def __init__(self, **kwargs):
        super().__init__("latency_sink", **kwargs)
        self.recv = {}
        self.nan = 0
        self.nan_instants = []      # (stamp ns, receive time) of instants with a NaN joint
        self.diag_errors = []       # (receive time, status name, message) of ERROR statuses
        self.create_subscription(JointState, "joint_angles", self._on, JOINT_ANGLES_QOS)
        from diagnostic_msgs.msg import DiagnosticArray
        from marcha_common.qos import DIAGNOSTICS_QOS
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, DIAGNOSTICS_QOS)

    def _on(self, msg):
        now = time.monotonic()
        self.recv[stamp_to_ns(msg.header.stamp)] = now
        if any(math.isnan(p) for p in msg.position):
            self.nan += 1
            self.nan_instants.append((stamp_to_ns(msg.header.stamp), now))

    def _on_diag(self, msg):
        now = time.monotonic()
        self.diag_errors += [(now, st.name, st.message) for st in msg.status if st.level == b"\x02"]


def _process_cpu_s(pid):
    """User+system CPU seconds of a process (Linux /proc), load-independent cost."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_discovery(source, sink, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if all(p.get_subscription_count() >= 1 for p in source.pubs) and sink.count_publishers("joint_angles") >= 1:
            return True
        time.sleep(0.05)
    return False


def run_case(n_segments, rate, mode, seconds, profile=False, missing=False, profile_node=None):
    segments = RIGHT_LEG_SEGMENTS if n_segments == 4 else SEGMENTS
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    period = 1.0 / rate
    deadline = max(0.003, 1.2 * period)
    params = ["-p", f"segments:=[{','.join(segments)}]", "-p", f"deadline_s:={deadline}",
              "-p", f"sync_tolerance_s:={min(0.002, 0.45 * period)}"]
    proc = None
    nodes = []
    if mode == "composed":
        from joint_angles.joint_angle_node import JointAngleNode
        ja = JointAngleNode(context=ctx, parameter_overrides=[
            Parameter("segments", value=list(segments)), Parameter("deadline_s", value=deadline),
            Parameter("sync_tolerance_s", value=min(0.002, 0.45 * period))])
        nodes.append(ja)
    else:
        prof_args = ["-m", "cProfile", "-o", profile_node] if profile_node else []
        proc = subprocess.Popen([sys.executable] + prof_args
                                + ["-m", "joint_angles.joint_angle_node", "--ros-args"] + params,
                                env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    n_instants = int(seconds * rate)
    source = Source(segments, rate, n_instants, context=ctx)
    if missing:
        source.silent_index = len(segments) - 1          # the last foot stops half-way
        source.silent_from = n_instants // 2
    sink = Sink(context=ctx)
    nodes += [source, sink]
    for n in nodes:
        ex.add_node(n)
    stop = threading.Event()
    measuring = threading.Event()
    prof = cProfile.Profile() if profile else None

    def spin():
        profiling = False
        while not stop.is_set():
            if prof is not None and measuring.is_set() and not profiling:
                prof.enable()  # cProfile sees only its own thread: profile the executor thread
                profiling = True
            ex.spin_once(timeout_sec=0.005)
        if profiling:
            prof.disable()

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    ok = _wait_discovery(source, sink)
    time.sleep(0.5)
    cpu0 = _process_cpu_s(proc.pid) if proc is not None else None
    wall0 = time.monotonic()
    measuring.set()
    source.begin()
    end = time.monotonic() + seconds + 1.0
    while time.monotonic() < end and (source.k < n_instants or len(sink.recv) < source.k):
        time.sleep(0.05)
    time.sleep(0.2)
    cpu_share = math.nan
    if proc is not None:
        cpu_share = (_process_cpu_s(proc.pid) - cpu0) / (time.monotonic() - wall0)
    stop.set()
    th.join(timeout=2.0)
    lat = np.array([sink.recv[t] - w for t, w in source.sent_wall.items() if t in sink.recv]) * 1e3
    sent = len(source.sent_wall)
    result = dict(segments=n_segments, rate=rate, mode=mode, sent=sent, received=len(lat),
                  dropped=(sent - len(lat)) / max(sent, 1), nan=sink.nan / max(sent, 1),
                  p50=np.percentile(lat, 50) if len(lat) else math.nan,
                  p99=np.percentile(lat, 99) if len(lat) else math.nan,
                  max=lat.max() if len(lat) else math.nan, discovered=ok, cpu=cpu_share,
                  load=os.getloadavg()[0])
    if missing:
        t_stop = source.t0_ns + int(round(source.silent_from * 1e9 / rate))
        t_pub = source.sent_wall.get(t_stop)
        silent = segments[source.silent_index]
        nan_at_stop = [w for t, w in sink.nan_instants if t == t_stop]
        result["nan_after_ms"] = (nan_at_stop[0] - t_pub) * 1e3 if nan_at_stop and t_pub else math.nan
        diag = [w for w, name, message in sink.diag_errors if t_pub and w > t_pub and silent in message]
        result["diag_after_ms"] = (diag[0] - t_pub) * 1e3 if diag else math.nan
        result["period_ms"] = 1e3 / rate
    for n in nodes:
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()
    ctx.try_shutdown()
    if proc is not None:
        proc.send_signal(2)  # SIGINT: the node shuts down cleanly (and a profile is written)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(18)
        result["profile"] = s.getvalue()
    return result


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="streaming time per case (s)")
    ap.add_argument("--profile", action="store_true", help="profile the composed 7-segment 200 Hz case only")
    ap.add_argument("--rates", default="100,200,500")
    ap.add_argument("--segments", default="4,7")
    ap.add_argument("--modes", default="composed,separate")
    ap.add_argument("--missing", action="store_true",
                    help="stop the last segment half-way: time to its NaN JointState and ERROR diagnostic")
    args = ap.parse_args()
    if "ROS_DOMAIN_ID" not in os.environ:
        print("set ROS_DOMAIN_ID first", file=sys.stderr)
        return 2
    if args.missing:
        print(f"{'segs':>4} {'rate':>5} {'mode':>9} {'period ms':>9} {'NaN after ms':>12} {'diag after ms':>13} "
              f"{'load':>5}")
        for mode in args.modes.split(","):
            for nseg in (int(s) for s in args.segments.split(",")):
                for rate in (float(r) for r in args.rates.split(",")):
                    r = run_case(nseg, rate, mode, args.seconds, missing=True)
                    print(f"{nseg:>4} {rate:>5.0f} {mode:>9} {r['period_ms']:>9.1f} {r['nan_after_ms']:>12.1f} "
                          f"{r['diag_after_ms']:>13.1f} {r['load']:>5.1f}", flush=True)
        return 0
    if args.profile:
        r = run_case(7, 200.0, "composed", args.seconds, profile=True)
        print(r["profile"])
        out = "/tmp/joint_angle_node.prof"
        run_case(7, 200.0, "separate", args.seconds, profile_node=out)
        if os.path.exists(out):
            print("# the node in its own process (7 segments, 200 Hz, includes start-up):")
            pstats.Stats(out).sort_stats("tottime").print_stats(14)
        print(f"p50 {r['p50']:.2f} ms p99 {r['p99']:.2f} ms max {r['max']:.2f} ms dropped {r['dropped']:.1%}")
        return 0
    print(f"{'segs':>4} {'rate':>5} {'mode':>9} {'sent':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
          f"{'dropped':>8} {'NaN':>6} {'node CPU':>8} {'load':>5}")
    for mode in args.modes.split(","):
        for nseg in (int(s) for s in args.segments.split(",")):
            for rate in (float(r) for r in args.rates.split(",")):
                r = run_case(nseg, rate, mode, args.seconds)
                flag = "" if r["discovered"] else "  (discovery incomplete)"
                print(f"{r['segments']:>4} {r['rate']:>5.0f} {r['mode']:>9} {r['sent']:>6} {r['p50']:>7.2f} "
                      f"{r['p99']:>7.2f} {r['max']:>7.2f} {r['dropped']:>8.1%} {r['nan']:>6.1%} "
                      f"{r['cpu']:>8.1%} {r['load']:>5.1f}{flag}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
