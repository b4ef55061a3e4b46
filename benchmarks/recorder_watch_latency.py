#!/usr/bin/env python3
"""How long after a recorder stops does a bridge's /diagnostics say so?

    python benchmarks/recorder_watch_latency.py [--trials 2] [--modes sigint,sigkill,sigkill+restart]
                                                [--recorders stand-in,validation]

One ``can_bridge`` (this process, default diagnostics period 1 s, no board: its status is
ERROR, the recording verdict is in the ``recording`` value) and a recorder in another
process: ``stand-in``, a node named ``recorder`` that only subscribes to its
``imu/data_raw`` (what ``ros2 bag record`` looks like to the bridge), or ``validation``,
the real ``validation record``, which also publishes the heartbeat ``imu/recording``.
Per trial the recorder is stopped and the time from the signal to the first /diagnostics
status whose ``recording`` value reports it is measured:

* ``sigint``: a clean stop (the participant is undeclared): ``not recorded``;
* ``sigkill``: the participant stays in the graph until its DDS lease expires: ``not recorded``;
* ``sigkill+restart``: killed and restarted at once under the same name: ``restarted``.
"""
from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
import uuid

from marcha_common.testing import RECORDER_STAND_IN

_RECORDER = RECORDER_STAND_IN


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--modes", default="sigint,sigkill,sigkill+restart")
    ap.add_argument("--recorders", default="stand-in,validation")
    ap.add_argument("--timeout-s", type=float, default=40.0)
    args = ap.parse_args()
    import tempfile
    bag_dir = tempfile.mkdtemp(prefix="recorder_watch_")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from imu_driver.can_bridge_node import CanBridgeNode
    from marcha_common.qos import DIAGNOSTICS_QOS
    from marcha_common.executors import make_executor

    rclpy.init()
    bridge = CanBridgeNode(namespace="/pelvis", parameter_overrides=[
        Parameter("channel", value=f"bench-{uuid.uuid4().hex[:8]}")])
    listener = Node("diag_listener")
    verdicts = []   # (arrival monotonic s, recording value)

    def on_diag(msg):
        for st in msg.status:
            if st.name.startswith("pelvis/can_bridge"):
                v = {kv.key: kv.value for kv in st.values}
                verdicts.append((time.monotonic(), v.get("recording", "")))

    listener.create_subscription(DiagnosticArray, "/diagnostics", on_diag, DIAGNOSTICS_QOS)
    executor = make_executor()
    executor.add_node(bridge)
    executor.add_node(listener)

    def spin_until(cond, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not cond():
            executor.spin_once(timeout_sec=0.02)
        return cond()

    def graph_has_recorder():
        return any(i.node_name == "recorder" for i in bridge.get_subscriptions_info_by_topic("/pelvis/imu/data_raw"))

    def start(kind):
        if kind == "validation":
            out = os.path.join(bag_dir, f"bag{len(os.listdir(bag_dir))}")
            cmd = [sys.executable, "-m", "validation.record", "--ros-args", "-p", f"output:={out}",
                   "-p", "topics:=[/pelvis/imu/data_raw]", "-p", "discovery_period_s:=0.1"]
        elif kind == "stand-in":
            cmd = [sys.executable, "-c", _RECORDER]
        else:
            raise SystemExit(f"unknown recorder {kind!r} (stand-in, validation)")
        return subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    results = {}
    procs = []
    try:
        for kind, mode in [(k.strip(), m.strip()) for k in args.recorders.split(",") if k.strip()
                           for m in args.modes.split(",") if m.strip()]:
            for p in procs:   # a recorder of the other kind from the previous row
                p.kill()
                p.wait()
            procs = []
            if not spin_until(lambda: not graph_has_recorder(), args.timeout_s):
                raise SystemExit(f"{kind} {mode}: the previous recorder is still listed")
            for trial in range(args.trials):
                procs = [p for p in procs if p.poll() is None]
                if not procs:
                    procs.append(start(kind))
                if not spin_until(lambda: verdicts and verdicts[-1][1] == "recorded", 20.0):
                    raise SystemExit(f"{mode}: the recorder never showed up as recording")
                spin_until(lambda: False, 1.5)
                p = procs.pop()
                t_sig = time.monotonic()
                p.send_signal(signal.SIGINT if mode == "sigint" else signal.SIGKILL)
                p.wait(timeout=10)
                if mode == "sigkill+restart":
                    procs.append(start(kind))
                want = "restarted" if mode == "sigkill+restart" else "not recorded"
                n0 = len(verdicts)
                ok = spin_until(lambda want=want, n0=n0: any(v == want for _, v in verdicts[n0:]), args.timeout_s)
                t_warn = next((t for t, v in verdicts[n0:] if v == want), float("nan")) - t_sig
                t_gone = float("nan")
                if mode != "sigkill+restart":
                    # The graph itself (the watch reacts to the publisher's matched event).
                    t_gone = time.monotonic() - t_sig if not graph_has_recorder() else float("nan")
                else:
                    spin_until(lambda: verdicts[-1][1] == "recorded", args.timeout_s)
                    t_gone = time.monotonic() - t_sig
                results.setdefault((kind, mode), []).append((t_warn if ok else float("nan"), t_gone))
                print(f"  {kind} {mode} #{trial + 1}: report {t_warn:.2f} s after the signal", file=sys.stderr,
                      flush=True)
    finally:
        for p in procs:
            p.kill()
            p.wait()
        executor.shutdown(timeout_sec=1.0)
        bridge.destroy_node()
        listener.destroy_node()
        rclpy.shutdown()
    print(f"Recording watch latency: one can_bridge (diagnostics period {bridge.diagnostics_period_s:g} s), a "
          f"recorder in another process, {args.trials} trial(s) per row; load average "
          f"{os.getloadavg()[0]:.1f} ({os.cpu_count()} cores, shared).")
    print()
    print("| recorder | stopped by | reported as | signal → report s (each) "
          "| signal → stopped recorder no longer listed s (restart: the watch OK again) |")
    print("|---|---|---|---|---|")
    for (kind, mode), rows in results.items():
        want = "restarted" if mode == "sigkill+restart" else "not recorded"
        each = ", ".join(f"{w:.2f}" for w, _ in rows)
        gone = ", ".join("still listed" if g != g else f"{g:.2f}" for _, g in rows)
        print(f"| {kind} | {mode} | {want} | {each} (median {statistics.median(w for w, _ in rows):.2f}) | {gone} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
