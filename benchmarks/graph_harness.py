#!/usr/bin/env python3
"""Shared harness of the whole-graph benchmarks (``fault_suite.py``, ``soak.py``, ``load_suite.py``).

The graph runs as the demo runs it, in separate processes on this host's DDS:

* **rig** (this process): the simulated boards (:class:`LoggedRig`, a
  :class:`imu_driver.simulated_rig.SimulatedRig` that also logs, per sample, whether both
  data frames of each board went onto the bus) and one ``CanBridgeNode`` per segment. They
  must share a process: python-can's ``virtual`` bus only connects buses inside one;
* **fusion**: ``python -m validation.graph --stages calibration,ekf,joint_angles``;
* **record**: ``python -m validation.graph --stages record`` (MCAP bag);
* **controller**: ``python benchmarks/graph_harness.py controller``, a controller-side
  subscriber in its own process that logs every ``joint_angles`` message and every
  ``/diagnostics`` status it receives (JSON lines, wall-clock arrival times).

Faults the graph has no hook for yet are driven from here, on the rig object itself
(``silence``, ``fail_sensor``, ``bus_off``, frame loss/duplication/corruption
probabilities, :meth:`LoggedRig.set_clock_ppm`), and on the other processes with signals.

Sample bookkeeping: sample ``k`` of the session is sent at the deadline
``t0 + k·period`` (piecewise when the clock drifts, :meth:`LoggedRig.deadline`); bridges
stamp it (after the DLPF-delay compensation) close to that deadline, so every stamp
maps back to its ``k`` (:meth:`LoggedRig.index_of_stamps`) and to the simulator's truth.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.abspath(__file__)


# --------------------------------------------------------------------------- process stats

def rss_mb(pid: int) -> float:
    """Resident set size (MB) of ``pid`` from /proc, NaN if gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def cpu_s(pid: int) -> float:
    """User + system CPU time (s) of ``pid``, NaN if gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def host_cpu_ticks():
    """The whole host's CPU time so far, from the first line of /proc/stat, in clock ticks:
    ``(busy, steal, total)``, busy being user + nice + system + irq + softirq of every
    process (ours too), steal the time the hypervisor ran someone else on this VM's CPUs.
    ``None`` where /proc/stat is unreadable."""
    try:
        with open("/proc/stat") as fh:
            v = [int(x) for x in fh.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = v + [0] * (8 - len(v))
    busy = user + nice + system + irq + softirq
    return busy, steal, busy + steal + idle + iowait


def host_load(ticks0, ticks1, wall_s: float) -> dict:
    """What the host did between two :func:`host_cpu_ticks` readings ``wall_s`` apart:
    ``host_busy`` (cores busy, every process), ``host_steal`` (share of CPU time stolen by
    the hypervisor) and ``load1`` (the 1-minute load average at the end). A benchmark
    prints them beside its figures, so a slow run on a loaded host reads as such."""
    out = {}
    if ticks0 and ticks1 and wall_s > 0:
        tck = os.sysconf("SC_CLK_TCK")
        d_busy, d_steal, d_total = (b - a for a, b in zip(ticks0, ticks1))
        out["host_busy"] = d_busy / tck / wall_s
        out["host_steal"] = d_steal / d_total if d_total > 0 else math.nan
    try:
        out["load1"] = os.getloadavg()[0]
    except OSError:
        pass
    return out


# --------------------------------------------------------------------------- the rig

def make_logged_rig_class():
    from imu_driver.firmware import marcha_codec as codec
    from imu_driver.simulated_rig import SimulatedRig

    class LoggedRig(SimulatedRig):
        """A :class:`SimulatedRig` that logs which samples reached the bus, and whose main
        board's crystal can start drifting while it runs (:meth:`set_clock_ppm`)."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            n = self.source.n_samples
            self.seg_index = {s: i for i, s in enumerate(self.segments)}
            # delivered[k, i]: both data frames of segment i's sample k were sent while the
            # bridges were on the bus (no loss, no bus-off, board and sensor alive).
            self.delivered = np.zeros((n, len(self.segments)), dtype=bool)
            self.clock_pieces = []       # (first k, t0 s, period s)
            self._bus_down_until = 0.0   # monotonic
            self._ids = {s: (codec.accel_id(b), codec.gyro_id(b)) for s, b in self.board_ids.items()}

        def start(self):
            super().start()
            self.clock_pieces = [(0, self.t0_s, self.period_s)]

        def set_clock_ppm(self, ppm: float) -> None:
            """From the next sample on, the main board's timer period is off by ``ppm``
            (deadlines stay continuous: the crystal starts drifting, it does not jump)."""
            with self._lock:
                k = self.sample_index
                t_k = self.t0_s + k * self.period_s
                p = (1.0 + ppm * 1e-6) / (self.rate_hz * self.real_time_factor)
                # _run reads t0_s then period_s: set them together under the GIL.
                self.t0_s, self.period_s, self.clock_ppm = t_k - k * p, p, ppm
                self.clock_pieces.append((k, self.t0_s, p))

        def bus_off(self, duration_s: float) -> int:
            self._bus_down_until = time.monotonic() + duration_s
            return super().bus_off(duration_s)

        def _sample_frames(self, seg, k_src, seq, injected):
            out = super()._sample_frames(seg, k_src, seq, injected)
            k = self.sample_index
            # Built just before their SYNC time: judged at the time they will be sent.
            if k < len(self.delivered) and self.send_time_monotonic >= self._bus_down_until:
                aid, gid = self._ids[seg]
                has_a = has_g = False
                for cid, payload in out:
                    if len(payload) == 8:
                        has_a = has_a or cid == aid
                        has_g = has_g or cid == gid
                self.delivered[k, self.seg_index[seg]] = has_a and has_g
            return out

        # --- time bookkeeping ---------------------------------------------------------
        def deadline(self, k):
            """Wall-clock deadline (s) of sample(s) ``k`` (float array ok)."""
            k = np.asarray(k, dtype=float)
            out = np.full(k.shape, np.nan)
            for i, (k0, t0, p) in enumerate(self.clock_pieces):
                k1 = self.clock_pieces[i + 1][0] if i + 1 < len(self.clock_pieces) else np.inf
                sel = (k >= k0) & (k < k1)
                out[sel] = t0 + k[sel] * p
            return out

        def index_float(self, t_s):
            """Inverse of :meth:`deadline`: fractional sample index of wall time(s) ``t_s``."""
            t_s = np.asarray(t_s, dtype=float)
            out = np.full(t_s.shape, np.nan)
            for i, (k0, t0, p) in enumerate(self.clock_pieces):
                start = t0 + k0 * p
                sel = t_s >= start - 0.5 * p if i else np.ones(t_s.shape, bool)
                out[sel] = (t_s[sel] - t0) / p
            return out

        def index_of_stamps(self, stamps_ns, filter_delay_s: float):
            """Sample index of bridge stamps (ns): the nearest deadline of stamp + DLPF delay."""
            t_s = np.asarray(stamps_ns, dtype=float) * 1e-9 + filter_delay_s
            return np.rint(self.index_float(t_s)).astype(np.int64)

    return LoggedRig


RIG_NICE = -10


class RigProcess:
    """The simulated boards and their bridges, composed in this process (own rclpy Context)."""

    def __init__(self, segments, rate_hz: float, walk_s: float, seed: int, channel: str, workdir: str,
                 compensate_filter_delay: bool = True, bridge_log_level: str = "warn", rig_nice=RIG_NICE):
        import rclpy
        from rclpy.parameter import Parameter

        from imu_driver.can_bridge_node import CanBridgeNode
        from marcha_common.executors import make_executor
        from marcha_common.fastpath import prepare_for_streaming
        from imu_driver.simulated_rig import session_source
        from validation.demo import calibrate_simulated_boards
        from validation.graph import DEFAULT_BOARD_IDS

        self.segments = tuple(segments)
        self.rate_hz = float(rate_hz)
        self.board_ids = {s: DEFAULT_BOARD_IDS[s] for s in self.segments}
        # The simulated boards stand for hardware that never stalls: on a shared, loaded host
        # a starved rig thread would make the bridges' clocks step and the calibration fail,
        # which is the host's fault, not the graph's. Raise this process's priority (its
        # threads inherit it) when allowed; the graph's other processes keep the default.
        self.nice = None
        if rig_nice is not None:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, int(rig_nice))
                self.nice = int(rig_nice)
            except (PermissionError, OSError):
                self.nice = None
        self.channel = channel
        self.cal_dir = os.path.join(workdir, "boards")
        t = time.monotonic()
        calibrate_simulated_boards(self.cal_dir, self.segments, self.board_ids, seed, rate_hz)
        self.source = session_source(self.segments, rate_hz, walk_s, seed)
        self.generation_s = time.monotonic() - t
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, args=["--ros-args", "--log-level", bridge_log_level])
        self.nodes = {}
        for seg, bid in self.board_ids.items():
            over = [Parameter("board_id", value=bid), Parameter("interface", value="virtual"),
                    Parameter("channel", value=channel), Parameter("expected_rate_hz", value=float(rate_hz)),
                    Parameter("sensor_calibration_file", value=os.path.join(self.cal_dir, f"board_{bid}.yaml")),
                    Parameter("compensate_filter_delay", value=bool(compensate_filter_delay))]
            self.nodes[seg] = CanBridgeNode(namespace=f"/{seg}", parameter_overrides=over, context=self.ctx)
        # The executor a rig process of the product spins (validation.graph --stages rig):
        # rclpy's SingleThreadedExecutor rebuilds its wait set in Python on every timer
        # wake-up, holding the GIL the bus reader and the simulated boards wait for.
        self.executor = make_executor(context=self.ctx)
        for n in self.nodes.values():
            self.executor.add_node(n)
        self._spin = threading.Thread(target=self._spin_loop, name="rig-executor", daemon=True)
        self._stop = threading.Event()
        self._spin.start()
        LoggedRig = make_logged_rig_class()
        self.rig = LoggedRig(self.source, self.board_ids, "virtual", channel, seed=seed)
        self.rig.record_lateness = True   # SYNC send time - its deadline (s), for the tables
        prepare_for_streaming()   # the session and the nodes: never scanned by the collector again

    def _spin_loop(self):
        while not self._stop.is_set() and self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: BLE001 - context shutting down
                if self._stop.is_set():
                    return
                raise

    @property
    def filter_delay_s(self) -> float:
        return float(self.nodes[self.segments[0]].stream.filter_delay_s)

    def subscriber_counts(self):
        from marcha_common import contract
        return {s: n.count_subscribers(f"/{s}/{contract.TOPIC_IMU_RAW}") for s, n in self.nodes.items()}

    def wait_subscribers(self, count: int, timeout_s: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(c >= count for c in self.subscriber_counts().values()):
                time.sleep(1.0)   # graph cache ahead of the DDS match (as validation.graph does)
                return True
            time.sleep(0.1)
        return False

    def start(self):
        self.rig.start()

    def sync_lateness_ms(self):
        """The simulated SYNC master's send lateness so far: (p50, p99, max) in ms."""
        lat = np.asarray(self.rig.sync_lateness_s, dtype=float) * 1e3
        return tuple(float(v) for v in np.percentile(lat, [50, 99, 100])) if len(lat) else (math.nan,) * 3

    def bridge_counters(self):
        return {s: dict(n.stream.counters) for s, n in self.nodes.items()}

    def close(self):
        self.rig.stop()
        self._stop.set()
        self._spin.join(2.0)
        for n in self.nodes.values():
            n.destroy_node()
        self.executor.shutdown(timeout_sec=0.5)
        self.ctx.try_shutdown()


# --------------------------------------------------------------------------- other processes

def graph_cmd(stages, segments, rate_hz, channel, extra=(), log_level="warn"):
    return ([sys.executable, "-m", "validation.graph", "--segments", ",".join(segments), "--rate", str(rate_hz),
             "--channel", channel, "--stages", stages] + list(extra) + ["--ros-args", "--log-level", log_level])




class Processes:
    """Child processes with their logs; stopped with SIGINT (then SIGKILL) in reverse order."""

    def __init__(self, workdir, nice: int = 0):
        self.workdir = workdir
        self.nice = nice
        self.procs = {}
        self.logs = {}
        self.restarts = {}

    def start(self, name, cmd):
        n = self.restarts.get(name, -1) + 1
        self.restarts[name] = n
        log = open(os.path.join(self.workdir, f"{name}{'' if n == 0 else f'.{n}'}.log"), "w")
        self.logs.setdefault(name, []).append(log)
        # Children run at ``nice`` (default 0) even when this (rig) process was raised.
        def priority(nice=self.nice):
            try:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            except OSError:
                pass
        self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ),
                                            preexec_fn=priority)
        return self.procs[name]

    def kill(self, name, sig=signal.SIGKILL):
        p = self.procs[name]
        p.send_signal(sig)
        p.wait(timeout=20)

    def stop(self, name, timeout=30):
        p = self.procs.get(name)
        if p is None or p.poll() is not None:
            return None if p is None else p.returncode
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        return p.returncode

    def stop_all(self, order):
        codes = {name: self.stop(name) for name in order if name in self.procs}
        for logs in self.logs.values():
            for f in logs:
                f.close()
        return codes

    def dead(self):
        return [n for n, p in self.procs.items() if p.poll() is not None]


# --------------------------------------------------------------------------- controller process

_DIAG_KEYS = ("clock_period_s", "clock_steps", "dropped_samples", "duplicates", "malformed_frames",
              "unknown_ids", "bus_state", "bus_reopens", "heading_reference", "deadline_ms", "arrival_spread_max_ms")


def controller_main(argv=None) -> int:
    """A controller-side subscriber in its own process: logs joint_angles and /diagnostics."""
    ap = argparse.ArgumentParser(prog="graph_harness.py controller")
    ap.add_argument("--out", required=True, help="JSON-lines log to write")
    ap.add_argument("--reliable", action="store_true",
                    help="subscribe joint_angles RELIABLE depth 10 (count what the graph produced) instead of "
                         "the controller QoS (BEST_EFFORT depth 1)")
    ap.add_argument("--no-diagnostics", action="store_true")
    args = ap.parse_args(argv)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from marcha_common.contract import TOPIC_DIAGNOSTICS, TOPIC_JOINT_ANGLES
    from marcha_common.qos import CONTROLLER_QOS, DIAGNOSTICS_QOS, JOINT_ANGLES_QOS
    from marcha_common.ros_startup import default_environment
    from marcha_common.fastpath import prepare_for_streaming

    default_environment()
    rclpy.init()
    node = rclpy.create_node("fault_suite_controller")
    out = open(args.out, "w", buffering=1 << 16)
    names_written = [False]
    stop = threading.Event()

    def on_angles(msg):
        t = time.time()
        if not names_written[0]:
            out.write(json.dumps({"names": list(msg.name)}) + "\n")
            names_written[0] = True
        st = msg.header.stamp
        # NaN is not JSON: write null.
        out.write(json.dumps({"t": t, "s": st.sec * 1_000_000_000 + st.nanosec,
                              "p": [v if math.isfinite(v) else None for v in msg.position]}) + "\n")

    def on_diag(msg):
        t = time.time()
        for s in msg.status:
            rec = {"t": t, "d": s.name, "l": s.level[0] if isinstance(s.level, (bytes, bytearray)) else int(s.level),
                   "m": s.message}
            vals = {kv.key: kv.value for kv in s.values if kv.key in _DIAG_KEYS}
            if vals:
                rec["v"] = vals
            out.write(json.dumps(rec) + "\n")

    node.create_subscription(JointState, TOPIC_JOINT_ANGLES, on_angles,
                             JOINT_ANGLES_QOS if args.reliable else CONTROLLER_QOS)
    if not args.no_diagnostics:
        node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, on_diag, DIAGNOSTICS_QOS)
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    last_flush = time.monotonic()
    prepare_for_streaming()
    try:
        while not stop.is_set():
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() - last_flush > 0.5:
                out.flush()
                last_flush = time.monotonic()
    finally:
        out.flush()
        out.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def controller_cmd(out_path, reliable=False):
    return [sys.executable, HERE, "controller", "--out", out_path] + (["--reliable"] if reliable else [])


class ControllerLog:
    """The controller process's log, parsed: angles (arrival s, stamp ns, positions (M, J)) and statuses."""

    def __init__(self, path):
        self.names = []
        arrival, stamp, pos, self.diag = [], [], [], []
        with open(path) as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue  # a torn last line
                if "names" in rec:
                    self.names = rec["names"]
                elif "s" in rec:
                    arrival.append(rec["t"])
                    stamp.append(rec["s"])
                    pos.append([math.nan if v is None else v for v in rec["p"]])
                elif "d" in rec:
                    self.diag.append(rec)
        self.arrival = np.asarray(arrival, dtype=float)
        self.stamp_ns = np.asarray(stamp, dtype=np.int64)
        self.position = np.asarray(pos, dtype=float).reshape(len(pos), len(self.names))


def read_bag_indices(bags, rig, delay_s, segments):
    """From the bag(s): recorded[k, i] (raw sample k of segment i is in the bag) and
    ja[k] (a joint_angles message of instant k is in the bag)."""
    from marcha_common import contract
    from marcha_common.cdr import header_stamp_ns
    from validation.bag_metadata import BagError
    from validation.bag_reader import BagReader
    n = rig.delivered.shape[0]
    recorded = np.zeros_like(rig.delivered)
    ja = np.zeros(n, bool)
    topics = {f"/{s}/{contract.TOPIC_IMU_RAW}": i for i, s in enumerate(segments)}
    notes = []
    for bag in bags:
        if not os.path.isdir(bag):
            notes.append(f"{bag}: missing")
            continue
        try:
            reader = BagReader(bag)
            stamps = {t: [] for t in list(topics) + ["/joint_angles"]}
            for m in reader.messages(topics=list(stamps), ordered=False):
                stamps[m.topic].append(header_stamp_ns(m.data))
        except BagError as exc:
            notes.append(f"{bag}: {exc}")
            continue
        for t, st in stamps.items():
            if not st:
                continue
            k = rig.index_of_stamps(np.array(st), delay_s)
            k = k[(k >= 0) & (k < n)]
            if t == "/joint_angles":
                ja[k] = True
            else:
                recorded[k, topics[t]] = True
    return recorded, ja, notes


class HostClockWatch:
    """Steps of the host's wall clock (``time.time``) against its monotonic clock, and
    stalls of the host's scheduler, sampled by a thread every ``period_s``.

    Stamps and latencies are wall-clock figures, and the simulated boards keep their
    deadlines on the wall clock, so a step (NTP, a resumed VM) shows as a latency burst or
    a pause that is the host's, not the graph's. A stall is a wake-up of this thread later
    than ``period_s`` + ``stall_threshold_s``: the thread waits on an Event, so only the
    host (CPU steal, a throttled container) or this process's GIL held in one C call can
    hold it that long. In the soak, load and fault suites this process is the simulated
    rig with its bridges; in ``graph_latency`` it is the probe. ``steps``: [(wall s after the step, step s)] larger than
    ``threshold_s``; ``stalls``: [(wall s at the wake-up, s late)].
    """

    def __init__(self, threshold_s: float = 0.005, period_s: float = 0.05, stall_threshold_s: float = 0.05):
        self.threshold_s, self.period_s, self.stall_threshold_s = threshold_s, period_s, stall_threshold_s
        self.steps = []
        self.stalls = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="host-clock-watch", daemon=True)

    def start(self):
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=1.0)

    def _run(self):
        prev = time.time() - time.monotonic()
        prev_mono = time.monotonic()
        while not self._stop.wait(self.period_s):
            mono = time.monotonic()
            off = time.time() - mono
            if abs(off - prev) > self.threshold_s:
                self.steps.append((time.time(), off - prev))
            late = mono - prev_mono - self.period_s
            if late > self.stall_threshold_s:
                self.stalls.append((time.time(), late))
            prev, prev_mono = off, mono

    def describe(self, t0_wall: float) -> str:
        """Lines for a results table (clock steps, scheduler stalls); times in s after ``t0_wall``."""
        if not self.steps:
            lines = [f"host wall clock: no step larger than {self.threshold_s * 1e3:.0f} ms "
                     "against the monotonic clock"]
        else:
            parts = ", ".join(f"{step:+.3f} s at {t - t0_wall:.0f} s" for t, step in self.steps[:10])
            more = f" (+{len(self.steps) - 10} more)" if len(self.steps) > 10 else ""
            lines = [f"host wall clock STEPPED {len(self.steps)} time(s) against the monotonic clock: {parts}{more}; "
                     "latencies around a step are the host's, not the graph's"]
        if not self.stalls:
            lines.append(f"host scheduler: no stall longer than {self.stall_threshold_s * 1e3:.0f} ms "
                         "(a watch thread of the benchmark's process)")
        else:
            worst = sorted(self.stalls, key=lambda x: -x[1])[:10]
            parts = ", ".join(f"{late * 1e3:.0f} ms at {t - t0_wall:.0f} s" for t, late in sorted(worst))
            more = f" (+{len(self.stalls) - 10} more)" if len(self.stalls) > 10 else ""
            lines.append(f"host or benchmark process STALLED {len(self.stalls)} time(s) > "
                         f"{self.stall_threshold_s * 1e3:.0f} ms (a watch thread of the benchmark's process woke "
                         f"late): {parts}{more}")
        return "\n".join(lines)


class StreamRun:
    """The whole graph streaming (no fault) for ``walk_s`` after the protocol, measured.

    Bridges run without the DLPF-delay compensation, so a stamp is the nominal instant the
    boards sampled on SYNC and latency = arrival at the controller − stamp (it includes the
    simulated boards' own send lateness, a Python thread). The controller subscribes
    RELIABLE (what the graph produced is counted, not what a best-effort reader took).
    ``sample_every_s``: RSS and CPU of every process are sampled at this period.
    """

    def __init__(self, segments, rate_hz, walk_s, seed, workdir, record=True, sample_every_s=10.0,
                 progress=None, rig_nice=RIG_NICE, graph_nice=0):
        self.segments, self.rate_hz, self.walk_s = tuple(segments), float(rate_hz), float(walk_s)
        self.workdir = workdir
        self.record = record
        self.sample_every_s = sample_every_s
        self.progress = progress
        self.channel = f"stream-{os.getpid()}-{int(rate_hz)}"
        self.rp = RigProcess(self.segments, rate_hz, walk_s, seed, self.channel, workdir,
                             compensate_filter_delay=False, rig_nice=rig_nice)
        self.procs = Processes(workdir, nice=graph_nice)
        self.bag = os.path.join(workdir, "bag")
        self.ctl_path = os.path.join(workdir, "controller.jsonl")
        self.samples = []    # (wall s, {name: (rss MB, cpu s)})
        self.clock = HostClockWatch()

    def _sample(self):
        pids = {"rig": os.getpid(), **{n: p.pid for n, p in self.procs.procs.items()}}
        self.samples.append((time.time(), {n: (rss_mb(pid), cpu_s(pid)) for n, pid in pids.items()}))

    def run(self):
        if self.record:
            self.procs.start("record", graph_cmd("record", self.segments, self.rate_hz, self.channel,
                                                 ["--record", self.bag, "--session", "stream"]))
        self.procs.start("fusion", graph_cmd("calibration,ekf,joint_angles", self.segments, self.rate_hz,
                                             self.channel))
        self.procs.start("controller", [sys.executable, HERE, "controller", "--out", self.ctl_path, "--reliable"])
        need = 3 if self.record else 2
        if not self.rp.wait_subscribers(need, 60.0):
            raise RuntimeError(f"graph did not come up: subscribers {self.rp.subscriber_counts()}")
        time.sleep(1.0)
        self.rp.start()
        self.t_start = time.time()
        self.clock.start()
        total = self.rp.source.n_samples / self.rate_hz
        next_sample = time.time()
        next_note = time.time() + 60.0
        while not self.rp.rig.finished.is_set():
            now = time.time()
            if now >= next_sample:
                self._sample()
                next_sample += self.sample_every_s
            if self.progress and now >= next_note:
                self.progress(f"{now - self.t_start:6.0f} / {total:.0f} s, RSS "
                              + ", ".join(f"{n} {v[0]:.0f} MB" for n, v in self.samples[-1][1].items()))
                next_note += 60.0
            dead = self.procs.dead()
            if dead:
                raise RuntimeError(f"process(es) ended early: {dead}; logs in {self.workdir}")
            time.sleep(0.2)
        self._sample()
        time.sleep(2.0)   # the last samples drain through the graph
        self.t_end = time.time()

    def close(self):
        self.clock.stop()
        codes = self.procs.stop_all(("controller", "fusion", "record"))
        self.rp.close()
        return codes

    def analyse(self, window_s=None):
        """Per window of ``window_s`` of sample time (whole walk if None): instants, drops,
        latency percentiles, bag losses; plus the RSS samples."""
        rig = self.rp.rig
        ctl = ControllerLog(self.ctl_path)
        n = rig.delivered.shape[0]
        k = rig.index_of_stamps(ctl.stamp_ns, 0.0)
        ok = (k >= 0) & (k < n)
        k, arrival, stamp, pos = k[ok], ctl.arrival[ok], ctl.stamp_ns[ok], ctl.position[ok]
        finite = np.isfinite(pos)
        # Joints that are valid at all (e.g. uncertain 3D hip angles may be NaN by design).
        normal = finite.mean(axis=0) > 0.5 if len(finite) else np.zeros(0, bool)
        valid_k = np.zeros(n, bool)
        valid_k[k[finite[:, normal].all(axis=1)]] = True
        got_k = np.zeros(n, bool)
        got_k[k] = True
        lat_ms = (arrival - stamp * 1e-9) * 1e3
        complete = rig.delivered.all(axis=1)
        walk_start = next(s for nm, s, _ in rig.source.phases if nm == "walk")
        # Walking only, from 5 s in (calibration done, filters settled) to the end.
        k0 = int((walk_start + 5.0) * self.rate_hz)
        k_last = int(np.max(np.flatnonzero(complete))) if complete.any() else 0
        recorded, ja_bag, notes = (read_bag_indices([self.bag], rig, 0.0, self.segments) if self.record
                                   else (None, None, []))
        rows = []
        w = int(round((window_s or (k_last - k0 + 1) / self.rate_hz) * self.rate_hz))
        for lo in range(k0, k_last + 1, max(w, 1)):
            hi = min(lo + w, k_last + 1)
            if hi - lo < 0.2 * w:
                break
            sel = slice(lo, hi)
            inst = int(complete[sel].sum())
            lk = (k >= lo) & (k < hi)
            p50, p99, mx = percentiles(lat_ms[lk & finite[:, normal].all(axis=1)], (50, 99))
            row = {"t0_min": (lo / self.rate_hz - walk_start) / 60.0, "t1_min": (hi / self.rate_hz - walk_start) / 60.0,
                   "instants": inst, "missing": int((complete[sel] & ~got_k[sel]).sum()),
                   "nan": int((complete[sel] & got_k[sel] & ~valid_k[sel]).sum()),
                   "p50": p50, "p99": p99, "max": mx,
                   "rig_not_sent": int((~complete[sel]).sum())}
            if self.record:
                dl = rig.delivered[sel]
                row["raw_delivered"] = int(dl.sum())
                row["raw_lost"] = int((dl & ~recorded[sel]).sum())
                row["ja_lost"] = int((complete[sel] & ~ja_bag[sel]).sum())
            rows.append(row)
        # What the calibration said last (why nothing may have arrived).
        cal = [r for r in ctl.diag if r["d"].startswith("calibration_node")]
        self.calibration_status = cal[-1]["m"] if cal else "no calibration_node status received"
        return rows, notes, [nm for nm, v in zip(ctl.names, normal) if not v]

    def memory_table(self):
        """Per process: RSS at 2 min, at the end, and the slope (MB/min) fitted after 2 min."""
        if not self.samples:
            return []
        t = np.array([s[0] for s in self.samples]) - self.t_start
        out = []
        names = list(self.samples[-1][1])
        for name in names:
            rss = np.array([s[1].get(name, (math.nan, math.nan))[0] for s in self.samples])
            cpu = np.array([s[1].get(name, (math.nan, math.nan))[1] for s in self.samples])
            sel = (t >= 120.0) & np.isfinite(rss)
            if sel.sum() < 2:
                sel = np.isfinite(rss)
            slope = float(np.polyfit(t[sel] / 60.0, rss[sel], 1)[0]) if sel.sum() >= 2 else math.nan
            fin = np.isfinite(cpu)
            cores = (cpu[fin][-1] - cpu[fin][0]) / (t[fin][-1] - t[fin][0]) if fin.sum() >= 2 else math.nan
            out.append({"process": name, "rss_first": float(rss[sel][0]) if sel.any() else math.nan,
                        "rss_last": float(rss[sel][-1]) if sel.any() else math.nan,
                        "rss_max": float(np.nanmax(rss)), "slope_mb_per_min": slope, "cpu_cores": float(cores)})
        return out

    def rss_series(self):
        t = np.array([s[0] for s in self.samples]) - self.t_start
        return t, {n: np.array([s[1].get(n, (math.nan,))[0] for s in self.samples]) for n in self.samples[-1][1]}


def percentiles(x, qs=(50, 99)):
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return [math.nan for _ in qs] + [math.nan]
    return [float(np.percentile(x, q)) for q in qs] + [float(x.max())]


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "controller":
        sys.exit(controller_main(sys.argv[2:]))
    print(__doc__)
    sys.exit(2)
