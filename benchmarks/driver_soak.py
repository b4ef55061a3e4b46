#!/usr/bin/env python3
"""Soak test of the driver: simulated rig + N can_bridge nodes for minutes, every sample counted.

    python benchmarks/driver_soak.py --boards 4 --minutes 10 [--rate 100] [--jitter-ms 0]

One process runs the simulated rig (synthetic samples, SYNC from the pelvis board) and
N ``CanBridgeNode``s on python-can's virtual bus (it connects buses inside one process
only) with an executor for their diagnostics timers; a second process (this script with
``--subscriber``) subscribes to every ``<segment>/imu/data_raw`` over real DDS with the
contract QoS and to ``/diagnostics``, and records the stamp and receive time of every
message. Every sample carries its SYNC index in its payload (accelerometer x/y counts
of a synthetic source: ``k = x + 16384 + 32768·y``), so samples are counted exactly,
independently of their stamps; the stamps are checked against the true SYNC time
``t0 + k·period`` (``compensate_filter_delay`` off). Per segment, over the measurement
window (after ``--warmup-s``):

* expected: samples the rig was due to send (``minutes · 60 · rate``);
* published: samples the bridge published (a wrapper around its publisher records them);
* received: distinct samples the subscriber got; drops = expected - received,
  duplicates = messages - distinct;
* stamp-interval std / max deviation (consecutive samples only), the cross-board
  skew (same k, against the pelvis) and the stamp error against the true SYNC time;
* latency: publish time - the SYNC frame's send time (p99, max), and subscriber
  receive time - SYNC send time (max);
* bus-side evidence for any loss: the rig's late deadlines (> 1 period), the largest
  virtual-bus receive-queue depth seen, the bridges' own sequence-gap counters;
* CPU of each bridge's receive thread and the process RSS, first vs last minute.
"""
import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "src", "imu_driver"))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import numpy as np  # noqa: E402

from marcha_common.contract import RIGHT_LEG_SEGMENTS, SEGMENTS  # noqa: E402


def index_source(segments, rate_hz, duration_s):
    """Synthetic samples whose accelerometer x/y counts encode the sample index k (z: +1 g)."""
    from imu_driver.simulated_rig import RigSource
    n = int(round(duration_s * rate_hz))
    k = np.arange(n)
    accel = np.stack([k % 32768 - 16384, k // 32768, np.full(n, 4096)], axis=1).astype(np.int16)
    gyro = np.zeros((n, 3), dtype=np.int16)
    return RigSource({s: accel for s in segments}, {s: gyro for s in segments}, rate_hz, [("soak", 0.0, n / rate_hz)])


ACCEL_COUNTS_PER_MPS2 = 4096 / 9.80665          # ±8 g


def index_of(msg):
    """The sample index an imu/data_raw message of :func:`index_source` carries (a message,
    or its serialized bytes as the bridge publishes them)."""
    if isinstance(msg, bytes):
        from marcha_common import cdr
        ax, ay = cdr.decode_imu(msg)[3][cdr.LINEAR_ACCELERATION][:2]
    else:
        ax, ay = msg.linear_acceleration.x, msg.linear_acceleration.y
    return round(ax * ACCEL_COUNTS_PER_MPS2) + 16384 + 32768 * round(ay * ACCEL_COUNTS_PER_MPS2)


def rss_mib():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


# --- subscriber process ------------------------------------------------------------------
def subscriber(segments, out_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Imu

    from marcha_common.qos import DIAGNOSTICS_QOS, IMU_QOS

    rclpy.init()
    node = Node("soak_subscriber")
    stamps = {s: [] for s in segments}
    index = {s: [] for s in segments}
    rx = {s: [] for s in segments}
    diag = []                  # (receive time, status name, level, message)

    def on_imu(msg, seg):
        rx[seg].append(time.time())
        stamps[seg].append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        index[seg].append(index_of(msg))

    def on_diag(arr):
        now = time.time()
        for st in arr.status:
            diag.append((now, st.name, st.level[0] if isinstance(st.level, bytes) else int(st.level), st.message))

    for s in segments:
        node.create_subscription(Imu, f"/{s}/imu/data_raw", lambda m, s=s: on_imu(m, s), IMU_QOS)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, DIAGNOSTICS_QOS)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    print("ready", flush=True)
    cpu0 = time.process_time()
    w0 = time.monotonic()
    while not stop.is_set():
        ex.spin_once(timeout_sec=0.05)
    cpu = 100 * (time.process_time() - cpu0) / (time.monotonic() - w0)
    np.savez(out_path, **{f"stamp_{s}": np.array(stamps[s], dtype=np.int64) for s in segments},
             **{f"rx_{s}": np.array(rx[s]) for s in segments},
             **{f"k_{s}": np.array(index[s], dtype=np.int64) for s in segments},
             meta=json.dumps({"diagnostics": diag, "cpu_percent": cpu}))
    ex.shutdown()
    node.destroy_node()
    rclpy.shutdown()


# --- rig + bridges process ---------------------------------------------------------------
def thread_cpu(thread):
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def record_publishes(bridge, sink):
    """Wrap the bridge's publisher: (sample index, wall time before and after publish()) per sample."""
    inner = bridge.raw_pub.publish

    def publish(data):
        t = time.time()
        inner(data)
        sink.append((index_of(data), t, time.time()))
    bridge.raw_pub.publish = publish


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--boards", type=int, default=4, choices=(4, 7))
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--warmup-s", type=float, default=3.0, help="not counted: DDS matching and clock acquisition")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="host-side receive jitter the rig adds per burst")
    ap.add_argument("--timestamp-source", default="auto", choices=("auto", "receive"))
    ap.add_argument("--record-clock", metavar="NPZ", help="save every SYNC clock observation (k, receive time) "
                    "and the rig's SYNC send times, to replay the clock offline")
    ap.add_argument("--pause-subscriber-s", type=float, default=0.0,
                    help="experiment: stop the subscriber process (SIGSTOP) this long in mid-run, to show "
                         "what a stalled subscriber costs with the contract QoS (RELIABLE, KEEP_LAST 1000)")
    ap.add_argument("--subscriber", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--segments", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    o = ap.parse_args()
    if o.subscriber:
        subscriber(o.segments.split(","), o.out)
        return

    import rclpy
    from can.interfaces.virtual import VirtualBus
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from imu_driver import canbus
    from imu_driver.can_bridge_node import CanBridgeNode
    from imu_driver.simulated_rig import SimulatedRig

    segs = RIGHT_LEG_SEGMENTS if o.boards == 4 else SEGMENTS
    boards = {s: i + 1 for i, s in enumerate(segs)}
    out_path = f"/tmp/driver_soak_{uuid.uuid4().hex[:8]}.npz"
    sub = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--subscriber", "--segments", ",".join(segs),
                            "--out", out_path], stdout=subprocess.PIPE, text=True, env=dict(os.environ))
    assert sub.stdout.readline().strip() == "ready", "subscriber did not start"

    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    channel = f"soak-{uuid.uuid4().hex[:8]}"
    bridges = [CanBridgeNode(namespace=f"/{s}", context=ctx, parameter_overrides=[
        Parameter("board_id", value=b), Parameter("channel", value=channel),
        Parameter("expected_rate_hz", value=float(o.rate)), Parameter("timestamp_source", value=o.timestamp_source),
        Parameter("compensate_filter_delay", value=False)]) for s, b in boards.items()]
    published = {s: [] for s in segs}
    clock_obs = []
    if o.record_clock:
        clock = bridges[0].stream._sync_clock          # noqa: SLF001 - shared by all the bridges
        inner_observe = clock.observe
        clock.observe = lambda k, t: clock_obs.append((k, t)) or inner_observe(k, t)
    for s, br in zip(segs, bridges):
        record_publishes(br, published[s])
        ex.add_node(br)
    t_match = time.monotonic() + 15.0
    while time.monotonic() < t_match and not all(br.pub.get_subscription_count() >= 1 for br in bridges):
        ex.spin_once(timeout_sec=0.05)
    if not all(br.pub.get_subscription_count() >= 1 for br in bridges):
        sys.exit("subscriber not matched within 15 s")

    total_s = o.warmup_s + o.minutes * 60.0
    rig = SimulatedRig(index_source(segs, o.rate, total_s + 2.0), boards, channel=channel,
                       jitter_s=o.jitter_ms / 1000.0, start_delay_s=0.3)
    rig.record_lateness = True
    rig.start()

    # Monitor: deepest virtual-bus receive queue (frames waiting for a bridge's thread).
    max_queue = [0]
    stop_mon = threading.Event()

    def monitor():
        while not stop_mon.wait(0.05):
            for bus in list(canbus._virtual_buses.get(channel, ())):   # noqa: SLF001 - benchmark introspection
                if isinstance(bus, VirtualBus):
                    max_queue[0] = max(max_queue[0], bus.queue.qsize())
    threading.Thread(target=monitor, daemon=True).start()

    def spin_until(t_wall):
        while time.time() < t_wall:
            ex.spin_once(timeout_sec=0.05)

    def snapshot():
        return ([thread_cpu(b._thread) for b in bridges], thread_cpu(rig._thread), time.process_time(),
                time.monotonic(), rss_mib())

    t_window0 = rig.t0_s + o.warmup_s
    t_window1 = t_window0 + o.minutes * 60.0
    edge_s = min(60.0, o.minutes * 60.0 / 5)        # "first/last minute" (a fifth of a short run)
    spin_until(t_window0)
    first0 = snapshot()
    spin_until(t_window0 + edge_s)
    first1 = snapshot()
    n_report = 0
    if o.pause_subscriber_s > 0:
        spin_until(t_window0 + o.minutes * 30.0 - o.pause_subscriber_s / 2)
        sub.send_signal(signal.SIGSTOP)
        print(f"  subscriber stopped for {o.pause_subscriber_s:g} s", file=sys.stderr, flush=True)
        spin_until(time.time() + o.pause_subscriber_s)
        sub.send_signal(signal.SIGCONT)
    while time.time() < t_window1 - edge_s:
        spin_until(min(time.time() + 60.0, t_window1 - edge_s))
        n_report += 1
        done = (time.time() - t_window0) / 60
        pubs = min(len(published[s]) for s in segs)
        print(f"  {done:5.1f} min: published ≥ {pubs} per segment, rig late deadlines {rig.late_deadlines}, "
              f"load {os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)
    last0 = snapshot()
    spin_until(t_window1)
    last1 = snapshot()
    spin_until(t_window1 + 1.5)                        # let the last samples arrive
    rig.stop()
    stop_mon.set()
    counters = {s: dict(b.stream.counters) for s, b in zip(segs, bridges)}
    extra = {s: (b.bus_errors, b.bus_reopens, b.stream.clock.steps) for s, b in zip(segs, bridges)}
    time.sleep(0.5)
    sub.send_signal(signal.SIGINT)
    sub.wait(30)
    for b in bridges:
        ex.remove_node(b)
        b.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)

    if o.record_clock:
        np.savez(o.record_clock, obs=np.array(clock_obs), t0=rig.t0_s, period=rig.period_s,
                 lateness=np.array(rig.sync_lateness_s))
    data = np.load(out_path)
    meta = json.loads(str(data["meta"]))
    os.unlink(out_path)
    period = rig.period_s
    k0 = int(round(o.warmup_s / period))
    k1 = k0 + int(round(o.minutes * 60.0 / period))
    expected = k1 - k0
    sync_sent = rig.t0_s + np.arange(len(rig.sync_lateness_s)) * period + np.array(rig.sync_lateness_s)


    def cpu_pct(a, b, i=None):
        wall = b[3] - a[3]
        if i is None:
            return 100 * (b[2] - a[2]) / wall
        return 100 * (b[0][i] - a[0][i]) / wall

    print(f"{o.boards} boards at {o.rate:g} Hz for {o.minutes:g} min (window after {o.warmup_s:g} s warm-up), "
          f"timestamp_source {o.timestamp_source}, rig jitter {o.jitter_ms:g} ms"
          + (f", subscriber stopped {o.pause_subscriber_s:g} s in mid-run" if o.pause_subscriber_s else "")
          + "; load average at the end "
          f"{os.getloadavg()[0]:.1f}")
    print("| segment | expected | published | received | drops | duplicates | out of order | interval std (ms) "
          "| interval max dev (ms) | skew vs pelvis max (ms) | stamp error p99 / max (ms) "
          "| SYNC→published p99 / max (ms) | in publish() p99 / max (ms) "
          "| SYNC→subscriber max (ms) "
          "| bridge seq gaps | bridge CPU first / last min (% core) |")
    print("|---|" + "---|" * 15)
    pelvis_stamps = {}
    worst = {"drops": 0, "dups": 0}
    gap_notes = []
    for i, s in enumerate(segs):
        st = data[f"stamp_{s}"]
        rxt = data[f"rx_{s}"]
        k = data[f"k_{s}"]
        inwin = (k >= k0) & (k < k1)
        kw, sw, rw = k[inwin], st[inwin], rxt[inwin]
        distinct = np.unique(kw)
        drops = expected - len(distinct)
        dups = len(kw) - len(distinct)
        ooo = int(np.sum(np.diff(kw) < 0))
        order = np.argsort(kw, kind="stable")
        ks, ss = kw[order], sw[order] * 1e-9
        consecutive = np.diff(ks) == 1
        iv = np.diff(ss)[consecutive]
        pub = np.array(published[s]) if published[s] else np.zeros((0, 3))
        pk = pub[:, 0].astype(np.int64)
        pin = (pk >= k0) & (pk < k1) & (pk < len(sync_sent))
        pub_lat = pub[pin, 2] - sync_sent[pk[pin]]
        call = pub[pin, 2] - pub[pin, 1]            # time inside publish()
        rin = kw < len(sync_sent)
        sub_lat = rw[rin] - sync_sent[kw[rin]]
        if s == segs[0]:
            pelvis_stamps = dict(zip(kw.tolist(), sw.tolist()))
            skew = 0.0
        else:
            common = [(pelvis_stamps[kk], ssv) for kk, ssv in zip(kw.tolist(), sw.tolist()) if kk in pelvis_stamps]
            skew = max((abs(a - b) for a, b in common), default=float("nan")) * 1e-9
        stamp_err = np.abs(sw * 1e-9 - (rig.t0_s + kw * period))
        if drops:
            # Where the missing samples are: the subscriber's lag (receive - SYNC send) at the
            # sample received right after each gap; ≥ the publisher history (KEEP_LAST 1000 =
            # 10 s at 100 Hz) means RELIABLE history overwritten while the subscriber lagged.
            after_gap = ks[1:][np.diff(ks) > 1]
            lag = {kk: r - sync_sent[kk] for kk, r in zip(kw.tolist(), rw.tolist()) if kk < len(sync_sent)}
            lags = [lag[kk] for kk in after_gap.tolist() if kk in lag]
            gap_notes.append(f"{s}: {len(after_gap)} gaps, subscriber lag after them "
                             f"{min(lags):.1f}-{max(lags):.1f} s" if lags else f"{s}: gaps at the window edge")
        worst["drops"] = max(worst["drops"], drops)
        worst["dups"] = max(worst["dups"], dups)
        print(f"| {s} | {expected} | {int(np.sum(pin))} | {len(distinct)} | {drops} | {dups} | {ooo} | "
              f"{np.std(iv) * 1e3:.4f} | {np.max(np.abs(iv - period)) * 1e3:.3f} | {skew * 1e3:.4f} | "
              f"{np.percentile(stamp_err, 99) * 1e3:.3f} / {np.max(stamp_err) * 1e3:.3f} | "
              f"{np.percentile(pub_lat, 99) * 1e3:.2f} / {np.max(pub_lat) * 1e3:.2f} | "
              f"{np.percentile(call, 99) * 1e3:.2f} / {np.max(call) * 1e3:.2f} | {np.max(sub_lat) * 1e3:.1f} | "
              f"{counters[s]['dropped_samples']} | {cpu_pct(first0, first1, i):.1f} / {cpu_pct(last0, last1, i):.1f} |")
    if gap_notes:
        print("drops: " + "; ".join(gap_notes))
    lat = np.array(rig.sync_lateness_s)
    print(f"rig: {rig.sample_index} SYNC periods, late deadlines (> 1 period) {rig.late_deadlines}, SYNC send late "
          f"p99 / max {np.percentile(lat, 99) * 1e3:.2f} / {np.max(lat) * 1e3:.2f} ms, send errors {rig.send_errors}; "
          f"deepest virtual-bus receive queue {max_queue[0]} frames")
    print(f"process (rig + {o.boards} bridges + executor): CPU first / last min {cpu_pct(first0, first1):.1f} / "
          f"{cpu_pct(last0, last1):.1f} % core, "
          f"rig thread {100 * (first1[1] - first0[1]) / (first1[3] - first0[3]):.1f}"
          f" / {100 * (last1[1] - last0[1]) / (last1[3] - last0[3]):.1f} %; RSS {first0[4]:.1f} MiB at start, "
          f"{last1[4]:.1f} MiB at the end; subscriber process CPU {meta['cpu_percent']:.1f} %")
    bad = {s: {k: v for k, v in c.items() if k in ("duplicates", "out_of_order", "malformed_frames", "orphan_accel",
                                                    "orphan_gyro", "unknown_ids") and v}
           for s, c in counters.items()}
    print(f"bridge counters (non-zero bad-frame counters): {({s: v for s, v in bad.items() if v}) or 'none'}; "
          f"bus errors/reopens/clock steps: {extra}")
    levels, non_ok = {}, {}
    for t, name, level, message in meta["diagnostics"]:
        if "imu" not in name or not t_window0 <= t < t_window1:
            continue
        levels.setdefault(name, [0, 0, 0, 0])[min(level, 3)] += 1
        if level:
            non_ok[name] = message
    print("diagnostics in the window, OK/WARN/ERROR/STALE per bridge: "
          + ", ".join(f"{n.split(':')[0]} {'/'.join(map(str, lv))}" for n, lv in sorted(levels.items())))
    if non_ok:
        print("last non-OK diagnostic messages: " + "; ".join(f"{k}: {v}" for k, v in non_ok.items()))
    print("RESULT: " + ("no drops, no duplicates" if worst["drops"] == 0 and worst["dups"] == 0 else
                        f"worst segment: {worst['drops']} drops, {worst['dups']} duplicates"))


if __name__ == "__main__":
    main()
