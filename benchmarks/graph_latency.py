#!/usr/bin/env python3
"""Whole-graph latency and drops: simulated boards → bridges → calibration → EKFs → joint angles.

    python benchmarks/graph_latency.py [--imus 4,7] [--rates 100,200] [--modes composed,separate]
                                       [--walk 15]

For each configuration the graph runs on the simulated rig (``validation graph``), through the
calibration protocol and ``--walk`` s of walking, while this process subscribes
``joint_angles`` like a controller in its own process (reliable, so what the graph produced is
counted, not what a best-effort controller happened to take). Bridges run with
``compensate_filter_delay:=false``, so ``header.stamp`` is the nominal instant the boards
sampled on SYNC; latency = arrival here − stamp. That is the sample-to-controller latency:
it contains the simulated boards' own send lateness (a Python thread) on top of the
bridge → EKF → joint-angle → DDS path a real rig would see, so it bounds the
frame-entering-the-bridge latency from above.

Modes: ``composed``: every node in one process. ``stages``: the rig (boards + bridges) in one
process and calibration + EKFs + joint angles in another. ``nodes``: every node in its own
process as a lab starts them with ``ros2 run`` (calibration, one EKF per segment, joint angles),
except the bridges, which share the rig's process (python-can's virtual bus only connects
inside one process). Dropped = instants missing (no message, or a NaN angle) between the
first and the last fully valid instant. Latency is given over every valid instant and, as
"steady", from 1 s after the first one on: the first instants after the calibration is
accepted carry what queued while it was accepted and every EKF resolved its heading
offset (composed: ~20-30 ms of one executor; the solve itself runs in a worker process),
reported apart as the warm-up max. CPU is the graph processes' user+system time per wall
second (in cores); memory is the sum of their resident set sizes at the end of the walk.
``--executor`` picks the executor of every graph process (``marcha_common.executors.make_executor``).
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from graph_harness import HostClockWatch, cpu_s as _child_cpu_s, host_cpu_ticks, host_load, rss_mb as _rss_mb  # noqa: E402


CLOCK_NOTES = []   # host wall-clock steps seen while a configuration ran (HostClockWatch)
WARM_UP_S = 1.0    # after the first valid instant: reported apart (see _steady)


def run_config(n_imus: int, rate: float, mode: str, walk_s: float, channel: str, timeline: str = "",
               executor: str = "events"):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from marcha_common import contract, latency_trace
    from marcha_common.qos import JOINT_ANGLES_QOS
    from marcha_common.fastpath import prepare_for_streaming

    segs = contract.RIGHT_LEG_SEGMENTS if n_imus == 4 else contract.SEGMENTS
    base = [sys.executable, "-m", "validation.graph", "--segments", ",".join(segs), "--rate", str(rate),
            "--channel", channel, "--executor", executor]
    sim = ["--sim", "--walk", str(walk_s), "--seed", "1"]
    no_comp = ["--ros-args", "-p", "compensate_filter_delay:=false", "--log-level", "warn"]
    quiet = ["--ros-args", "--log-level", "warn"]
    if mode == "composed":
        cmds = [base + ["--stages", "rig,calibration,ekf,joint_angles"] + sim + no_comp]
    elif mode == "stages":
        cmds = [base + ["--stages", "calibration,ekf,joint_angles"] + quiet,
                base + ["--stages", "rig", "--wait-subscribers", "2"] + sim + no_comp]
    elif mode == "nodes":
        cmds = [base + ["--stages", "calibration"] + quiet, base + ["--stages", "joint_angles"] + quiet]
        for seg in segs:
            cmds.append([sys.executable, "-m", "validation.graph", "--segments", seg, "--rate", str(rate),
                         "--channel", channel, "--executor", executor, "--stages", "ekf"] + quiet)
        cmds.append(base + ["--stages", "rig", "--wait-subscribers", "2"] + sim + no_comp)
    else:
        raise SystemExit(f"unknown mode '{mode}' (composed, stages, nodes)")
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("latency_probe", context=ctx)
    rx = []  # (arrival wall s, stamp s, all finite)
    node.create_subscription(
        JointState, contract.TOPIC_JOINT_ANGLES,
        lambda m: rx.append((time.time(), m.header.stamp.sec + m.header.stamp.nanosec * 1e-9,
                             all(math.isfinite(v) for v in m.position))), JOINT_ANGLES_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    trace_dir = tempfile.mkdtemp(prefix="marcha-latency-trace-")
    env = dict(os.environ, **{latency_trace.ENV: trace_dir})
    procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env) for c in cmds]
    prepare_for_streaming()
    clock = HostClockWatch().start()
    t_clock0 = time.time()
    protocol_s = 60.0  # bound on the calibration protocol (static, functional movements, still)
    deadline = time.monotonic() + protocol_s + walk_s + 45.0
    t_cpu0 = None
    cpu0 = 0.0
    host0 = None
    try:
        while time.monotonic() < deadline and all(p.poll() is None for p in procs):
            ex.spin_once(timeout_sec=0.02)
            if t_cpu0 is None and any(v for _, _, v in rx):
                t_cpu0 = time.monotonic()
                cpu0 = sum(_child_cpu_s(p.pid) for p in procs)
                host0 = host_cpu_ticks()
            # The simulated session is over once angles stop (CPU is measured while walking).
            if t_cpu0 is not None and time.time() - rx[-1][0] > 1.5:
                break
        t_cpu1 = time.monotonic()
        cpu1 = sum(_child_cpu_s(p.pid) for p in procs)
        host1 = host_cpu_ticks()
        rss = sum(_rss_mb(p.pid) for p in procs)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
        clock.stop()
    if clock.steps or clock.stalls:
        CLOCK_NOTES.append(f"{n_imus} IMUs {rate:g} Hz {mode}: {clock.describe(t_clock0)}")
    valid = [(a, s) for a, s, ok in rx if ok]
    if len(valid) < 10:
        shutil.rmtree(trace_dir, ignore_errors=True)
        return {"valid": len(valid)}
    arrivals = np.array([a for a, _ in valid])
    stamps = np.array([s for _, s in valid])
    lat_ms = (arrivals - stamps) * 1e3
    if timeline:
        np.savetxt(timeline, np.column_stack([stamps, arrivals]), fmt="%.6f", delimiter=",",
                   header="stamp_s,arrival_s", comments="")
    period = 1.0 / rate
    span = stamps.max() - stamps.min()
    expected = int(round(span / period)) + 1
    cpu = (cpu1 - cpu0) / (t_cpu1 - t_cpu0) if t_cpu0 is not None and t_cpu1 > t_cpu0 else math.nan
    out = {"valid": len(valid), "expected": expected, "dropped": 1.0 - len(set(np.round(stamps / period))) / expected,
           "p50": float(np.percentile(lat_ms, 50)), "p99": float(np.percentile(lat_ms, 99)),
           "max": float(lat_ms.max()), "cpu": cpu, "rss": rss,
           **_steady(stamps, lat_ms),
           **(host_load(host0, host1, t_cpu1 - t_cpu0) if t_cpu0 is not None else {})}
    # The instants between the first and the last valid one that did not arrive valid.
    s0 = stamps.min()
    got = set(np.rint((stamps - s0) / period).astype(np.int64).tolist())
    dropped_s = s0 + np.array([k for k in range(max(got) + 1) if k not in got], dtype=float) * period
    try:
        out.update(_traced(trace_dir, period, stamps.min(), stamps.max()))
        out["drop_causes"] = _drop_causes(trace_dir, period, dropped_s, n_imus)
        out["drop_causes"]["after_first_valid_s"] = [round(float(t - s0), 2) for t in dropped_s[:10]]
    finally:
        shutil.rmtree(trace_dir, ignore_errors=True)
    return out


def _traced(trace_dir, period, first_valid_s, last_valid_s):
    """The contract's latency, from the graph's own trace points (``marcha_common.latency_trace``):
    first data frame of an instant entering its ``can_bridge`` → its ``JointState`` leaving
    ``joint_angle_node``, for every instant published between the first and the last valid
    one the probe received (NaN ones included), keys prefixed ``bridge_``."""
    from marcha_common import latency_trace   # after the environment is set up, as run_config does
    try:
        stamp_ns, lat_s = latency_trace.bridge_to_joint_angles_s(trace_dir, period)
    except (OSError, ValueError) as exc:
        print(f"latency trace unreadable: {exc}", file=sys.stderr)
        return {}
    t = stamp_ns * 1e-9
    sel = (t >= first_valid_s - 0.5 * period) & (t <= last_valid_s + 0.5 * period)
    if sel.sum() < 10:
        return {}
    t, lat_ms = t[sel], lat_s[sel] * 1e3
    steady = _steady(t, lat_ms)
    out = {"bridge_p50": float(np.percentile(lat_ms, 50)), "bridge_p99": float(np.percentile(lat_ms, 99)),
           "bridge_max": float(lat_ms.max()), "bridge_n": int(sel.sum()),
           **{f"bridge_{k}": v for k, v in steady.items()}}
    spreads = latency_trace.load(trace_dir)["instant_spread"]
    if spreads:
        s_t = np.concatenate([a for a, _, _ in spreads]) * 1e-9
        s_ms = np.concatenate([b for _, b, _ in spreads])[s_t >= first_valid_s + WARM_UP_S] * 1e3
        if len(s_ms) >= 10:
            out.update(spread_p99=float(np.percentile(s_ms, 99)), spread_p999=float(np.percentile(s_ms, 99.9)),
                       spread_max=float(s_ms.max()))
    return out


def _drop_causes(trace_dir, period, dropped_s, n_imus) -> dict:
    """Why each dropped instant (stamps ``dropped_s``, s) was dropped, from the trace points:
    ``not_sent`` (fewer than ``n_imus`` bridges traced a sample of that stamp: the simulated
    boards or the bus lost it), ``reported_missed`` (some bridges, not all, reported that
    stamp missed: a board's frames came after the SYNC window), ``sync_overdue`` (every
    bridge reported it: its SYNC came after the SYNC wait), ``late`` (every sample reached a
    bridge and none was reported: the joint-angle node's deadline passed first)."""
    from marcha_common import latency_trace
    causes = {"not_sent": 0, "reported_missed": 0, "sync_overdue": 0, "late": 0}
    if not len(dropped_s):
        return causes
    tr = latency_trace.load(trace_dir)
    half = 0.5 * period

    def near(kind):
        """``count(t)``: how many trace files (one per bridge) of ``kind`` hold a stamp within
        half a period of ``t``."""
        per_file = [np.sort(s) * 1e-9 for s, _, _ in tr[kind]]
        return lambda t: sum(int(np.searchsorted(ns, t + half) > np.searchsorted(ns, t - half)) for ns in per_file)

    bridged, reported = near("bridge_in"), near("missed_out")
    for t in dropped_s:
        n_reported = reported(t)
        causes["not_sent" if bridged(t) < n_imus else "late" if not n_reported else
               "sync_overdue" if n_reported >= n_imus else "reported_missed"] += 1
    return causes


def _steady(stamps, lat_ms):
    """Latency from WARM_UP_S after the first valid instant on (the graph streaming), and the
    largest one before: the first instants after the calibration is accepted carry what
    queued while it was accepted (in the composed process, on the one executor)."""
    steady = stamps >= stamps.min() + WARM_UP_S
    if steady.sum() < 10:
        return {}
    return {"p50_steady": float(np.percentile(lat_ms[steady], 50)),
            "p99_steady": float(np.percentile(lat_ms[steady], 99)), "max_steady": float(lat_ms[steady].max()),
            "max_warm_up": float(lat_ms[~steady].max()) if (~steady).any() else math.nan}


def _table(rows) -> str:
    def f(r, k, w=6):
        v = r.get(k)
        return f"{v:{w}.1f}" if v is not None and math.isfinite(v) else f"{'-':>{w}s}"

    head = (f"{'':23s}| {'bridge → out, ms':^27s} | {'sample → controller, ms':^27s} |\n"
            f"{'IMUs':>4s} {'rate Hz':>7s} {'mode':>9s} | {'p50':>6s} {'p99':>6s} {'max':>6s} {'st.p99':>6s} | "
            f"{'p50':>6s} {'p99':>6s} {'max':>6s} {'st.p99':>6s} | {'warm-up':>7s} {'dropped':>8s} "
            f"{'CPU cores':>9s} {'RSS MB':>7s} {'valid':>6s} | {'spread p99':>10s} {'p99.9':>6s} {'max':>6s} | "
            f"{'host busy':>9s} {'steal':>6s} {'load':>5s}")
    lines = [head]
    for n, rate, mode, r in rows:
        if "p50" not in r:
            lines.append(f"{n:4d} {rate:7g} {mode:>9s}   no valid angles arrived ({r['valid']})")
            continue
        lines.append(f"{n:4d} {rate:7g} {mode:>9s} | {f(r, 'bridge_p50')} {f(r, 'bridge_p99')} {f(r, 'bridge_max')} "
                     f"{f(r, 'bridge_p99_steady')} | {f(r, 'p50')} {f(r, 'p99')} {f(r, 'max')} {f(r, 'p99_steady')} | "
                     f"{f(r, 'max_warm_up', 7)} {100 * r['dropped']:7.2f}% {r['cpu']:9.2f} {r['rss']:7.0f} "
                     f"{r['valid']:6d} | "
                     f"{f(r, 'spread_p99', 10)} {f(r, 'spread_p999')} {f(r, 'spread_max')} | "
                     f"{r.get('host_busy', math.nan):9.2f} {100 * r.get('host_steal', math.nan):5.1f}% "
                     f"{r.get('load1', math.nan):5.2f}")
        causes = r.get("drop_causes") or {}
        if any(v for k, v in causes.items() if k != "after_first_valid_s"):
            lines.append(f"{'':23s}  dropped instants: {causes['not_sent']} not sent by every board, "
                         f"{causes['reported_missed']} reported missed by a bridge (a board's frames after the "
                         f"SYNC window), {causes['sync_overdue']} with their SYNC reported overdue by every "
                         f"bridge, {causes['late']} past the joint-angle node's deadline; "
                         f"s after the first valid one: {causes['after_first_valid_s']}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--imus", default="4,7")
    ap.add_argument("--rates", default="100,200")
    ap.add_argument("--modes", default="composed,stages,nodes")
    ap.add_argument("--executor", default="events", choices=("events", "single"),
                    help="executor of every graph process (validation graph --executor; default events)")
    ap.add_argument("--walk", type=float, default=15.0)
    ap.add_argument("--timeline", default="", metavar="DIR",
                    help="also write each configuration's valid instants (stamp, arrival, wall s) to "
                         "DIR/latency_<imus>_<rate>_<mode>.csv, to see when the tail happens")
    args = ap.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rows = []
    for n in [int(x) for x in args.imus.split(",")]:
        for rate in [float(x) for x in args.rates.split(",")]:
            for mode in args.modes.split(","):
                tl = os.path.join(args.timeline, f"latency_{n}_{int(rate)}_{mode}.csv") if args.timeline else ""
                if tl:
                    os.makedirs(args.timeline, exist_ok=True)
                r = run_config(n, rate, mode, args.walk, f"lat-{os.getpid()}-{n}-{int(rate)}-{mode}", tl,
                               args.executor)
                rows.append((n, rate, mode, r))
                print(f"{n} IMUs {rate:g} Hz {mode}: {r}", file=sys.stderr, flush=True)
    print(f"\nexecutor: {args.executor}")
    print(_table(rows))
    print(f"bridge → out: first CAN frame of an instant entering its can_bridge → its JointState leaving "
          f"joint_angle_node (trace points in the graph's processes, marcha_common.latency_trace); "
          f"sample → controller: the boards' nominal sample instant (header.stamp) → arrival in a "
          f"subscriber in another process (this one). steady: from {WARM_UP_S:g} s after the first valid "
          "instant; warm-up: the largest sample → controller latency before it (the instants that queued "
          "while the calibration was accepted and every EKF resolved its heading offset). spread (steady, ms): "
          "from the first to the last sample of an instant every segment delivered arriving at "
          "joint_angle_node, what its deadline_s has to cover. host (while walking): cores busy on the whole "
          "host (every process), CPU time stolen by the hypervisor, 1-minute load average.")
    for note in CLOCK_NOTES:
        print(note)
    return 0


if __name__ == "__main__":
    sys.exit(main())
