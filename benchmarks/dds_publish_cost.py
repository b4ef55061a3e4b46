#!/usr/bin/env python3
"""What one message costs in rclpy over Fast DDS on this host: publish and take, by where
the subscriber lives. The numbers behind the graph's design (raw subscriptions read by
``marcha_common.cdr``, one bus reader per process, composing nodes in one process).

    python benchmarks/dds_publish_cost.py [--n 1000] [--period-ms 5]

Publish: wall time of ``Publisher.publish`` (rclpy holds the GIL throughout), one message
every ``--period-ms`` like a sensor stream, with (a) no subscriber, (b) a subscriber in
the same process (same DDS participant), (c) a subscriber in another process; for
``sensor_msgs/Imu`` and ``sensor_msgs/JointState`` (10 joints), RELIABLE KEEP_LAST 1000
(the graph's QoS) and BEST_EFFORT. Take: CPU per message for the EventsExecutor to take
and dispatch a queued Imu, deserialised by rclpy or raw bytes read by ``imu_cdr``.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def _qos(name):
    from marcha_common.qos import CONTROLLER_QOS, IMU_QOS
    return IMU_QOS if name == "reliable" else CONTROLLER_QOS


def _msg(kind):
    from sensor_msgs.msg import Imu, JointState
    if kind == "Imu":
        m = Imu()
        m.header.frame_id = "thigh_r"
        return Imu, m
    m = JointState()
    m.name = [f"joint_{i}" for i in range(10)]
    m.position = [0.1] * 10
    m.effort = [0.01] * 10
    return JointState, m


def subscriber_process(kind, qos, seconds):
    import rclpy
    import rclpy.executors
    from marcha_common.executors import make_executor
    rclpy.init()
    node = rclpy.create_node("cost_sub")
    mtype, _ = _msg(kind)
    node.create_subscription(mtype, "cost", lambda m: None, _qos(qos), raw=True)
    ex = make_executor()
    ex.add_node(node)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass  # terminated by the measuring process
    rclpy.try_shutdown()


def publish_cost(kind, qos, where, n, period_s):
    import rclpy
    from marcha_common.executors import make_executor
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("cost_pub", context=ctx)
    mtype, m = _msg(kind)
    pub = node.create_publisher(mtype, "cost", _qos(qos))
    ex = make_executor(ctx)
    ex.add_node(node)
    proc = None
    if where == "same process":
        node.create_subscription(mtype, "cost", lambda x: None, _qos(qos), raw=True)
    elif where == "other process":
        proc = subprocess.Popen([sys.executable, __file__, "--subscriber", kind, qos,
                                 str(n * period_s + 10)], env=dict(os.environ))
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
    costs = []
    for i in range(n):
        m.header.stamp.nanosec = i
        t0 = time.perf_counter()
        pub.publish(m)
        costs.append(time.perf_counter() - t0)
        if where == "same process":
            ex.spin_once(timeout_sec=0.0)
        time.sleep(period_s)
    if proc is not None:
        proc.terminate()
        proc.wait(10)
    ex.shutdown()
    node.destroy_node()
    ctx.try_shutdown()
    costs.sort()
    return costs[len(costs) // 2] * 1e6, costs[int(len(costs) * 0.99)] * 1e6


def take_cost(raw, n):
    import rclpy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu
    from marcha_common.cdr import decode_imu
    from marcha_common.qos import IMU_QOS
    from marcha_common.executors import make_executor
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("cost_take", context=ctx)
    got = []
    if raw:
        cb = lambda data: got.append(decode_imu(data) or deserialize_message(data, Imu))  # noqa: E731
    else:
        cb = lambda msg: got.append(msg.angular_velocity.x)  # noqa: E731
    node.create_subscription(Imu, "take", cb, IMU_QOS, raw=raw)
    pub = node.create_publisher(Imu, "take", IMU_QOS)
    ex = make_executor(ctx)
    ex.add_node(node)
    _, m = _msg("Imu")
    for _ in range(n):
        pub.publish(m)
    time.sleep(0.3)
    c0 = time.process_time()
    deadline = time.monotonic() + 20
    while len(got) < n and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.1)
    cpu = (time.process_time() - c0) / max(len(got), 1)
    ex.shutdown()
    node.destroy_node()
    ctx.try_shutdown()
    return cpu * 1e6


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--subscriber":
        subscriber_process(sys.argv[2], sys.argv[3], float(sys.argv[4]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--period-ms", type=float, default=5.0)
    args = ap.parse_args()
    print(f"publish, {args.n} messages, one every {args.period_ms:g} ms (µs: median / p99)")
    print(f"{'message':12s} {'QoS':9s} {'no subscriber':>15s} {'same process':>15s} {'other process':>15s}")
    for kind in ("Imu", "JointState"):
        for qos in ("reliable", "best-effort"):
            cells = []
            for where in ("none", "same process", "other process"):
                med, p99 = publish_cost(kind, qos, where, args.n, args.period_ms * 1e-3)
                cells.append(f"{med:6.0f} / {p99:6.0f}")
            print(f"{kind:12s} {qos:9s} {cells[0]:>15s} {cells[1]:>15s} {cells[2]:>15s}", flush=True)
    print(f"\ntake + dispatch of a queued Imu, CPU µs per message ({min(args.n, 900)} messages)")
    print(f"  rclpy deserialisation:    {take_cost(False, min(args.n, 900)):6.1f}")
    print(f"  raw bytes + imu_cdr:      {take_cost(True, min(args.n, 900)):6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
