"""``can_bridge``: one board's CAN frames → ``imu/data_raw`` (sensor_msgs/Imu) + /diagnostics.

Run one per segment, in namespace ``/<segment>``::

    ros2 run imu_driver can_bridge --ros-args -r __ns:=/thigh_r -p board_id:=2 \
        -p interface:=socketcan -p channel:=can0

A receive thread (never the executor; one per bus for the bridges composed in one
process, :class:`imu_driver.canbus.BusReader`) reads the bus with an acceptance
filter for this board's ids plus SYNC, so several bridges share one bus; it assembles samples
(:class:`imu_driver.bridge_core.BoardStream`), stamps them from the sample counter
(drift-corrected, not the receive time) and publishes. A bus that fails is closed,
reported and reopened with exponential back-off. The status also says whether the topic
is recorded: who subscribes to ``imu/data_raw`` is read from the ROS graph and judged by
:class:`imu_driver.recording_watch.RecordingWatch` (parameter ``recorder_nodes``).
"""
from __future__ import annotations

import collections
import json
import threading
import time

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.node import Node
from sensor_msgs.msg import Imu
from std_msgs.msg import Header, String

from imu_driver import canbus
from marcha_common import contract, latency_trace
from imu_driver.bridge_core import COUNTER_NAMES, BoardStream
from imu_driver.sample_clock import release_shared_clock, shared_clock
from imu_driver.firmware import marcha_codec as codec
from imu_driver.recording_watch import DEFAULT_RECORDER_NODES, OFF, WARN, RecordingWatch, node_fqn
from marcha_common.cdr import encode_imu
from marcha_common.qos import IMU_QOS, MISSED_SAMPLE_QOS, RECORDING_HEARTBEAT_QOS
from marcha_common.diagnostics import DiagnosticsPublisher
from marcha_common.parameters import ParameterError, ParameterSpec, declare_parameters
from marcha_common.fastpath import SerializedPublisher
from marcha_common.throttle import WarningThrottle
from marcha_common.messages import ns_to_stamp
from marcha_common.ros_startup import check_unknown_parameters, node_main
from marcha_common.sensor_calibration import CalibrationFileError, load_sensor_calibration

# Counters whose increase within one diagnostics period makes the status WARN.
_WARN_COUNTERS = ("dropped_samples", "duplicates", "out_of_order", "malformed_frames", "unknown_ids",
                  "orphan_accel", "orphan_gyro", "saturated_samples", "after_sync_window",
                  "sync_after_due")
# A frame timestamp is host epoch time if it is at most this much older than now (a
# backlog in the receive queue is fine: then it is better than the read time) and not
# in the future; adapters' hardware clocks (seconds since power-up) are far outside.
_TIMESTAMP_MAX_AGE_S = 60.0
_TIMESTAMP_MAX_AHEAD_S = 0.5
_IMPLAUSIBLE_BEFORE_FALLBACK = 20
# After a subscriber matched or left, the graph is re-read at each fault check for this
# long: a new endpoint's node name resolves 0.5-3 s after the match (measured).
_GRAPH_SETTLE_S = 5.0


# The bridge's parameters: (name, default (gives the type), description, range or choices,
# read-only). Read-only ones are structural: rclpy refuses a change at run time.
PARAMETERS = (
    ParameterSpec("board_id", 1, "Board id on the CAN bus (board_config.BOARD_ID).",
                  min_value=codec.BOARD_ID_MIN, max_value=codec.BOARD_ID_MAX),
    ParameterSpec("segment", "", "Segment this board is strapped to; empty = the namespace."),
    ParameterSpec("interface", "virtual", "python-can interface.", choices=canbus.VALID_INTERFACES),
    ParameterSpec("channel", "marcha", "python-can channel (can0, a virtual channel name, ...)."),
    ParameterSpec("bitrate", codec.BITRATE, "Bus bitrate, bit/s (ignored by socketcan).",
                  min_value=10000, max_value=1000000),
    ParameterSpec("expected_rate_hz", 100.0, "Sample rate the rig should stream at, Hz (diagnostics reference; "
                  "the board's CONFIG frame sets the scaling).", min_value=1.0, max_value=1000.0, read_only=False),
    ParameterSpec("sensor_calibration_file", "", "Per-board sensor calibration YAML (schema in docs/protocol.md); "
                  "empty = nominal datasheet scale and larger covariance."),
    ParameterSpec("timestamp_source", "auto", "Receive time fed to the sample clock: 'auto' = the interface's "
                  "frame timestamp when it is host epoch time (socketcan, virtual), else the time the frame was "
                  "read; 'receive' = always the time the frame was read.", choices=("auto", "receive")),
    ParameterSpec("compensate_filter_delay", True, "Stamp = SYNC time minus the MPU-6050 DLPF delay of the board's "
                  "DLPF setting (datasheet; 4.85 ms at 100 Hz), i.e. the time the motion happened."),
    ParameterSpec("rate_warn_fraction", 0.95, "WARN when the measured rate is below this fraction of "
                  "expected_rate_hz.", min_value=0.0, max_value=1.0, read_only=False),
    ParameterSpec("rate_error_fraction", 0.5, "ERROR when the measured rate is below this fraction.",
                  min_value=0.0, max_value=1.0, read_only=False),
    ParameterSpec("drop_error_fraction", 0.05, "ERROR when more than this fraction of samples was dropped in a "
                  "period.", min_value=0.0, max_value=1.0, read_only=False),
    ParameterSpec("heartbeat_timeout_s", 3.0, "ERROR when no STATUS frame arrived for this long, s.",
                  min_value=0.5, max_value=60.0, read_only=False),
    ParameterSpec("share_sync_clock", True, "Bridges composed in one process on the same interface and channel "
                  "share one SYNC counter -> ROS time mapping, so every board's sample of one SYNC gets the same "
                  "stamp (each bridge's receive thread reads a frame at a different instant)."),
    ParameterSpec("share_bus_reader", True, "Bridges composed in one process on the same interface and channel "
                  "read the bus with one receive thread, each taking its board's frames and SYNC (one wake-up "
                  "per frame instead of one per bridge)."),
    ParameterSpec("sync_window_s", 0.0, "Time after a SYNC (s) by which the board's sample must be complete, else "
                  "it is reported missed on imu/missed (the first of a run of misses) so the joint angles stop "
                  "waiting for it. 0: automatic, 2 x the longest SYNC-to-sample delay of the last 5 s + 0.5 ms, "
                  "within 0.5-2 sample periods.", min_value=0.0, max_value=1.0),
    ParameterSpec("sync_wait_s", 0.0, "Time after its time on the SYNC clock (s) by which the next SYNC must come, "
                  "else it is reported on imu/missed with frame_id 'no_sync' (no board sampled; consumers keep "
                  "waiting, a late SYNC brings the samples). 0: automatic, 2 x the latest SYNC lateness of the "
                  "last 30 s + 0.5 ms, within 0.5-1 sample period.", min_value=0.0, max_value=1.0),
    ParameterSpec("sample_timeout_s", 0.25, "ERROR when no sample arrived for this long (board silent, SYNC "
                  "master down, sensor failed), s.", min_value=0.02, max_value=10.0, read_only=False),
    ParameterSpec("fault_check_period_s", 0.1, "Period of the fault watch, s: a new fault (bus down, no samples, "
                  "bad or missing frames) publishes /diagnostics at once instead of waiting for the next "
                  "diagnostics period.", min_value=0.01, max_value=1.0),
    ParameterSpec("diagnostics_period_s", 1.0, "Diagnostics period, s.", min_value=0.1, max_value=10.0),
    ParameterSpec("reopen_backoff_min_s", 0.2, "First bus reopen delay, s (a shared bus reader keeps the first "
                  "bridge's).", min_value=0.01, max_value=10.0),
    ParameterSpec("reopen_backoff_max_s", 5.0, "Longest bus reopen delay, s (a shared bus reader keeps the first "
                  "bridge's).", min_value=0.1, max_value=60.0),
    ParameterSpec("recorder_nodes", list(DEFAULT_RECORDER_NODES), "Node names of recorders (a bare name matches "
                  "in any namespace, '/ns/name' only that node): the status says 'recorded by ...' while one "
                  "subscribes to imu/data_raw and WARNs 'not recorded' once one was seen and is gone (a killed "
                  "recorder is noticed when its DDS lease expires, ~20 s). [''] = no recording watch."),
    ParameterSpec("require_recording", False, "Also WARN 'not recorded' while no recorder has subscribed yet."),
)


class CanBridgeNode(Node):
    """One board's CAN frames -> ``imu/data_raw``, ``imu/missed`` and ``/diagnostics``."""

    def __init__(self, **kwargs):
        super().__init__("can_bridge", **kwargs)
        params = declare_parameters(self, PARAMETERS)
        check_unknown_parameters(self)
        self._apply_parameters(params)
        self._init_counters()
        self._create_interfaces()
        # The receive thread (never the executor): one per bus for the bridges of this process.
        # It may deliver frames before attach_reader returns: _on_frame sees None until then.
        self._reader = None
        self._reader = canbus.attach_reader(self.interface, self.channel, self.bitrate, self.reopen_min_s,
                                            self.reopen_max_s, self._filters(), self._on_frame,
                                            self._on_bus_state, self._on_reader_error,
                                            shared=params["share_bus_reader"], on_idle=self._report_missed)
        self.get_logger().info(self._startup_line(params))

    def _apply_parameters(self, p) -> None:
        """The declared values, checked where one parameter depends on another or on a file."""
        self.board_id, self.interface, self.channel = p["board_id"], p["interface"], p["channel"]
        self.segment = p["segment"] or contract.segment_from_namespace(self.get_namespace())
        if self.segment not in contract.SEGMENTS:
            raise ParameterError(f"parameter 'segment' = {self.segment!r} (from "
                                 f"{'the parameter' if p['segment'] else 'the namespace'}) is not one of "
                                 f"{', '.join(contract.SEGMENTS)}")
        if not self.channel:
            raise ParameterError("parameter 'channel' is empty")
        self.bitrate, self.expected_rate_hz = p["bitrate"], p["expected_rate_hz"]
        self.timestamp_source = p["timestamp_source"]
        self.rate_warn_fraction, self.rate_error_fraction = p["rate_warn_fraction"], p["rate_error_fraction"]
        self.drop_error_fraction, self.heartbeat_timeout_s = p["drop_error_fraction"], p["heartbeat_timeout_s"]
        self.sample_timeout_s, self.fault_check_period_s = p["sample_timeout_s"], p["fault_check_period_s"]
        self.diagnostics_period_s = p["diagnostics_period_s"]
        self.reopen_min_s, self.reopen_max_s = p["reopen_backoff_min_s"], p["reopen_backoff_max_s"]
        try:
            self._recording = RecordingWatch([n for n in p["recorder_nodes"] if n], p["require_recording"])
        except ValueError as exc:
            raise ParameterError(f"parameter 'recorder_nodes': {exc}") from None
        self.calibration = self._load_calibration(p["sensor_calibration_file"])
        self._clock_key = (self.interface, self.channel)
        self._sync_clock = (shared_clock(self._clock_key, 1.0 / self.expected_rate_hz)
                            if p["share_sync_clock"] else None)
        self.stream = BoardStream(self.board_id, self.expected_rate_hz, self.calibration,
                                  compensate_filter_delay=p["compensate_filter_delay"], sync_clock=self._sync_clock,
                                  sync_window_s=p["sync_window_s"], sync_wait_s=p["sync_wait_s"])
        self.frame_id = contract.imu_frame(self.segment)
        self._frame_id_bytes = self.frame_id.encode()

    def _load_calibration(self, path):
        """The board's sensor calibration from ``path``, None when empty; refused if not this board's."""
        if not path:
            return None
        try:
            calibration = load_sensor_calibration(path)
        except CalibrationFileError as exc:
            raise ParameterError(f"parameter 'sensor_calibration_file': {exc}") from None
        if calibration.board_id != self.board_id:
            raise ParameterError(f"parameter 'sensor_calibration_file': {path} is for board "
                                 f"{calibration.board_id}, this bridge serves board {self.board_id}")
        return calibration

    def _init_counters(self) -> None:
        """Bus state, counters and the fault watch's history (before any thread runs)."""
        self._lock = threading.Lock()
        self._bus_state = "opening"
        self._bus_error = ""
        self.bus_errors = 0
        self.bus_reopens = 0
        self.error_frames = 0
        self._prev_error_frames = 0
        self._use_frame_ts = self.timestamp_source == "auto"
        self._implausible_ts = 0
        self._prev_counters = dict(self.stream.counters)
        self._prev_diag_time = time.monotonic()
        # Fault watch (executor timer, not the receive thread): sample count history for a
        # sliding 1 s rate, the last time the count changed, problems already reported.
        self._sample_history = collections.deque()
        self._last_samples = 0
        self._last_sample_change = time.monotonic()
        self._reported_faults = frozenset()
        self._warn = WarningThrottle(self.get_logger())  # per kind of problem, 5 s
        # In-process consumers of imu/data_raw (add_local_listener), called in the receive thread.
        self._local_listeners = []
        self.local_delivery_errors = 0
        self._prev_local_errors = 0
        self._stop = threading.Event()

    def _create_interfaces(self) -> None:
        """Publishers, the recorder heartbeat subscription, diagnostics and the fault-watch timer."""
        # Recording watch (executor thread only): the graph is read once per diagnostics
        # period, and at each fault check for a few seconds after a subscriber matched or left.
        self._graph_poll_until = -1.0
        self._recording_state = self._recording.update(time.monotonic(), ()).state
        events = (PublisherEventCallbacks(matched=self._on_matched) if self._recording.enabled else None)
        self.pub = self.create_publisher(Imu, contract.TOPIC_IMU_RAW, IMU_QOS, event_callbacks=events)
        # imu/data_raw goes out as CDR bytes, sent with the GIL released (the bus reader
        # thread publishes while the executor works: see fastpath.SerializedPublisher).
        self.raw_pub = SerializedPublisher(self.pub)
        # validation record's heartbeat for this stream: its liveliness says within a lease
        # (2 s) that the recorder stopped, where the graph lists a killed one for ~20 s.
        self._heartbeat = {"alive": 0, "not_alive": 0, "bag": ""}
        self._heartbeat_sub = None
        if self._recording.enabled:
            self._heartbeat_sub = self.create_subscription(
                String, contract.TOPIC_RECORDING, self._on_heartbeat, RECORDING_HEARTBEAT_QOS,
                event_callbacks=SubscriptionEventCallbacks(liveliness=self._on_heartbeat_liveliness))
        self.missed_pub = self.create_publisher(Header, contract.TOPIC_IMU_MISSED, MISSED_SAMPLE_QOS)
        self._latency_trace = latency_trace.from_environment("bridge_in", self.get_fully_qualified_name())
        self._missed_trace = latency_trace.from_environment("missed_out", self.get_fully_qualified_name())
        self.diagnostics = DiagnosticsPublisher(self, hardware_id=f"marcha board {self.board_id}",
                                                period_s=self.diagnostics_period_s)
        self.diagnostics.add_task(f"{self.segment} imu", self._diagnose)
        self.create_timer(self.fault_check_period_s, self._watch_faults)

    def _startup_line(self, p) -> str:
        sync_window, sync_wait = p["sync_window_s"], p["sync_wait_s"]
        cal = self.calibration
        return (f"board {self.board_id} -> {self.get_namespace().rstrip('/')}/{contract.TOPIC_IMU_RAW} "
                f"(frame {self.frame_id}) on {self.interface}:{self.channel} @ {self.bitrate} bit/s; expected "
                f"{self.expected_rate_hz:g} Hz; SYNC window "
                f"{f'{sync_window * 1e3:.1f} ms' if sync_window else 'automatic'}, SYNC wait "
                f"{f'{sync_wait * 1e3:.1f} ms' if sync_wait else 'automatic'}; "
                f"DLPF delay compensation {'on' if p['compensate_filter_delay'] else 'off'}; SYNC clock "
                f"{'shared by the bridges of this process on this bus' if p['share_sync_clock'] else 'own'}; "
                f"calibration: {cal.source if cal else 'none (nominal scale, datasheet tolerances in covariance)'}; "
                f"recording watch: {', '.join(self._recording.recorder_nodes) or 'off'}"
                f"{' (required)' if self._recording.enabled and p['require_recording'] else ''}")

    # --- receive thread ----------------------------------------------------------------
    def _filters(self):
        return [{"can_id": self.board_id, "can_mask": 0x00F, "extended": False},
                {"can_id": codec.ID_SYNC, "can_mask": 0x7FF, "extended": False}]

    def _on_bus_state(self, state, reason):
        """The bus reader's thread: the bus opened (``up``) or failed (``down``)."""
        if state == "up":
            with self._lock:
                if self._bus_state != "opening":
                    self.bus_reopens += 1
                self._bus_state, self._bus_error = "up", ""
            self.get_logger().info(f"bus {self.interface}:{self.channel} open")
        else:
            self._bus_down(reason)

    def _bus_down(self, reason):
        with self._lock:
            self.bus_errors += 1
            first = self._bus_state != "down"
            self._bus_state, self._bus_error = "down", reason
        if first:
            self.get_logger().error(f"bus {self.interface}:{self.channel} down ({reason}); reopening with back-off")

    def _on_reader_error(self, exc):
        self._warn.warning("internal", f"frame handling failed: {type(exc).__name__}: {exc}")

    def _rx_time(self, msg):
        now = time.time()
        if self._use_frame_ts:
            ts = msg.timestamp
            if ts and now - _TIMESTAMP_MAX_AGE_S < ts < now + _TIMESTAMP_MAX_AHEAD_S:
                self._implausible_ts = 0
                return ts
            self._implausible_ts += 1
            if self._implausible_ts >= _IMPLAUSIBLE_BEFORE_FALLBACK:
                self._use_frame_ts = False
                self.get_logger().warning(f"frame timestamps (last {ts:.3f}, now {now:.3f}) are not host epoch "
                                          "time; using the time frames are read")
        return now

    def _on_frame(self, msg):
        if msg.is_error_frame:
            # The controller reports bus errors (e.g. socketcan error frames): a bus problem,
            # not a bad frame of this board.
            with self._lock:
                self.error_frames += 1
            self._warn.warning("error_frame", f"CAN error frame on {self.interface}:{self.channel}: {msg}")
            return
        if msg.is_remote_frame or msg.is_extended_id:
            with self._lock:
                self.stream.counters["malformed_frames"] += 1
            return
        rx = self._rx_time(msg)
        with self._lock:
            sample = self.stream.handle(msg.arbitration_id, msg.data, rx)
            events, self.stream.events = self.stream.events, []
        for kind, text in events:
            self._warn.warning(kind, text)
        # Every frame before this one was handled: SYNC windows closed by now are misses.
        window_end = self._report_missed(rx)
        reader = self._reader
        if window_end is not None and reader is not None:
            reader.wake_by(window_end)
        if sample is None:
            return
        # Plain floats straight into CDR (imu_cdr.encode_imu): building an Imu message cost
        # more than the rest of this path. Orientation unknown: covariance[0] = -1 (sensor_msgs/Imu).
        ns = int(round(sample.stamp_s * 1e9))
        a, g = sample.accel, sample.gyro
        va, vg = sample.accel_var, sample.gyro_var
        values = (0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                  float(g[0]), float(g[1]), float(g[2]),
                  float(vg[0]), 0.0, 0.0, 0.0, float(vg[1]), 0.0, 0.0, 0.0, float(vg[2]),
                  float(a[0]), float(a[1]), float(a[2]),
                  float(va[0]), 0.0, 0.0, 0.0, float(va[1]), 0.0, 0.0, 0.0, float(va[2]))
        # Traced before the publish: a node being destroyed writes its trace while this
        # thread may still run, and every sample a subscriber got must be in it.
        if self._latency_trace is not None:
            self._latency_trace.point(ns, sample.first_rx_s)
        sec, nanosec = divmod(ns, 1_000_000_000)
        for deliver in self._local_listeners:
            try:
                deliver((sec, nanosec, self._frame_id_bytes, values))
            except Exception as exc:  # noqa: BLE001 - a consumer's bug must not cost the raw stream
                with self._lock:
                    self.local_delivery_errors += 1
                self._warn.warning("local_delivery", f"in-process consumer of {contract.TOPIC_IMU_RAW} "
                                                     f"failed: {type(exc).__name__}: {exc}")
        try:
            self.raw_pub.publish(encode_imu(sec, nanosec, self._frame_id_bytes, values))
        except Exception as exc:  # noqa: BLE001 - context shutting down while the thread runs
            if not self._stop.is_set() and self.context.ok():
                self._warn.warning("publish", f"publish failed: {exc}")

    def add_local_listener(self, deliver) -> None:
        """Composition in one process (``validation.graph``): ``deliver(fields)`` gets every
        ``imu/data_raw`` sample as :func:`marcha_common.cdr.decode_imu` fields ``(sec,
        nanosec, frame_id bytes, values)``, in the bus receive thread, just before it is
        published. It must be thread-safe against the consumer's executor callbacks
        (:meth:`ekf_fusion.ekf_node.EkfNode.take_local_raw_input` is). ``imu/data_raw`` is
        still published over DDS (calibration node, recorder). An exception it raises is
        counted (``local_delivery_errors``, an ERROR in this bridge's status) and the sample
        still published."""
        self._local_listeners.append(deliver)

    def _report_missed(self, now_s):
        """The reader's thread, every frame received before ``now_s`` handled (after a frame,
        or its queue found empty): report the samples whose SYNC window closed and an
        overdue SYNC; returns when the next window or wait ends."""
        with self._lock:
            missed = self.stream.missed(now_s)
            window_end = self.stream.next_window_end_s()
        if missed:
            self._publish_missed(missed)
        return window_end

    def _publish_missed(self, missed):
        for m in missed:
            if m.no_sync:
                self._warn.warning("no_sync", lambda m=m: (
                    f"no SYNC {m.index} within {self.stream.sync_wait_s() * 1e3:.1f} "
                    f"ms of its time: no board samples without it"))
            else:
                self._warn.warning("missed", lambda m=m: (
                    f"board {self.board_id}: no sample within the SYNC window of "
                    f"{self.stream.sync_window_s() * 1e3:.1f} ms of SYNC {m.index}"))
            ns = int(round(m.stamp_s * 1e9))
            header = Header(frame_id=contract.MISSED_NO_SYNC if m.no_sync else self.frame_id)
            ns_to_stamp(ns, header.stamp)
            if self._missed_trace is not None:
                self._missed_trace.point(ns, time.time())
            try:
                self.missed_pub.publish(header)
            except Exception as exc:  # noqa: BLE001 - context shutting down while the thread runs
                if not self._stop.is_set() and self.context.ok():
                    self._warn.warning("publish", f"publish failed: {exc}")

    # --- recording watch (executor thread) ---------------------------------------------------
    def _on_matched(self, status):
        """A subscriber matched or left ``imu/data_raw``: read the graph at each fault check
        for a while (the event has no node names, and a new one's resolves late)."""
        self._graph_poll_until = time.monotonic() + _GRAPH_SETTLE_S

    def _on_heartbeat(self, msg):
        try:
            self._heartbeat["bag"] = str(json.loads(msg.data).get("bag", ""))
        except (ValueError, AttributeError):
            self._warn.warning("heartbeat", f"unreadable recorder heartbeat on {contract.TOPIC_RECORDING}")

    def _on_heartbeat_liveliness(self, event):
        """A recorder's heartbeat came or lost its liveliness: judge the recording now."""
        self._heartbeat["alive"], self._heartbeat["not_alive"] = event.alive_count, event.not_alive_count
        if self._check_recording(time.monotonic()).state != self._recording_state:
            self.diagnostics.publish()

    def _check_recording(self, now_m):
        """The recording verdict from the subscribers of ``imu/data_raw`` and the recorders'
        heartbeats now."""
        if not self._recording.enabled:
            return self._recording.update(now_m, ())
        subs = [(node_fqn(i.node_namespace, i.node_name), bytes(i.endpoint_gid))
                for i in self.get_subscriptions_info_by_topic(self.pub.topic_name)]
        silent = ()
        hb = self._heartbeat
        if hb["not_alive"] and not hb["alive"]:
            # Every heartbeat is down: the recorders publishing one (still listed until their
            # DDS lease) have stopped. Counts only: with one alive, none is named silent.
            silent = {node_fqn(i.node_namespace, i.node_name)
                      for i in self.get_publishers_info_by_topic(self._heartbeat_sub.topic_name)}
        status = self._recording.update(now_m, subs, silent)
        if hb["bag"] and hb["alive"]:
            status.values["bag"] = hb["bag"]
        return status

    # --- diagnostics ------------------------------------------------------------------------
    def _faults_now(self, now_m, counters, bus_state):
        """The kinds of fault visible right now: 'bus', 'silent', and each bad-frame counter
        that rose since the last diagnostics."""
        faults = set()
        if bus_state != "up":
            faults.add("bus")
        if now_m - self._last_sample_change > self.sample_timeout_s:
            faults.add("silent")
        faults.update(k for k in _WARN_COUNTERS if counters[k] > self._prev_counters.get(k, 0))
        return frozenset(faults)

    def _watch_faults(self):
        now_m = time.monotonic()
        with self._lock:
            c = dict(self.stream.counters)
            bus_state = self._bus_state
        if c["samples"] != self._last_samples:
            self._last_samples, self._last_sample_change = c["samples"], now_m
        h = self._sample_history
        h.append((now_m, c["samples"], c["dropped_samples"]))
        while len(h) > 2 and h[1][0] <= now_m - 1.0:
            h.popleft()
        # A fault not yet reported is published now (detection within a fault-check period),
        # not at the next diagnostics period.
        if self._faults_now(now_m, c, bus_state) - self._reported_faults:
            self.diagnostics.publish()
        elif now_m < self._graph_poll_until and self._check_recording(now_m).state != self._recording_state:
            self.diagnostics.publish()   # a recorder came or went: say so now

    def _recent(self, now_m, c, delta, dt):
        """(samples/s, samples, dropped) over the last ~1 s (fault-watch history), else over the
        diagnostics period: a fault published at once must not be judged on a few samples."""
        h = self._sample_history
        if h and now_m - h[0][0] >= 0.5:
            return ((c["samples"] - h[0][1]) / (now_m - h[0][0]), c["samples"] - h[0][1],
                    c["dropped_samples"] - h[0][2])
        return delta["samples"] / dt, delta["samples"], delta["dropped_samples"]

    def _status_values(self, bus_state):
        """The diagnostics values of the bus, the board and its clock (called under the lock)."""
        st = self.stream
        values = {
            "board_id": self.board_id, "segment": self.segment, "bus": f"{self.interface}:{self.channel}",
            "bus_state": bus_state, "bus_errors": self.bus_errors, "bus_reopens": self.bus_reopens,
            "error_frames": self.error_frames,
            "firmware_version": st.firmware_version or "unknown",
            "accel_range_g": st.accel_range_g or "unknown", "gyro_range_dps": st.gyro_range_dps or "unknown",
            "board_rate_hz": st.rate_hz or "unknown", "config_source": st.config_source or "none",
            "calibration": st.calibration.source if st.calibration_applied else "nominal",
            "board_i2c_errors": st.board_i2c_errors, "board_can_errors": st.board_can_errors,
            "board_status_flags": hex(st.status_flags),
            "timestamp_source": "frame" if self._use_frame_ts else "receive",
            "clock_period_s": f"{st.clock.period_s:.9f}", "clock_steps": st.clock.steps,
            "clock": ("board's own (free-running, no SYNC)" if not st.sync_heard else
                      f"SYNC, shared by {self._sync_clock.users} bridges" if self._sync_clock else "SYNC, own"),
            "filter_delay_compensation_ms": f"{st.filter_delay_s * 1e3:.2f}",
            "clock_drift_ppm": f"{st.clock.drift_ppm:+.0f}",
            "sync_window_ms": f"{st.sync_window_s() * 1e3:.2f}",
            "sync_wait_ms": f"{st.sync_wait_s() * 1e3:.2f}",
        }
        if self._local_listeners:
            values["local_consumers"] = len(self._local_listeners)
            values["local_delivery_errors"] = self.local_delivery_errors
        return values

    def _link_problems(self, problems_err, bus_state, bus_error, hb, now_w, silent_s):
        """Add the errors of a bus down, a silent board (no heartbeat) or a silent stream."""
        if bus_state != "up":
            problems_err.append(f"bus {bus_state}: {bus_error}")
        if hb is None or now_w - hb > self.heartbeat_timeout_s:
            problems_err.append("no heartbeat" if hb is None else f"no heartbeat for {now_w - hb:.1f} s")
        if bus_state == "up" and silent_s > self.sample_timeout_s:
            problems_err.append(f"no samples for {silent_s:.2f} s")

    def _rate_problems(self, problems_err, problems_warn, rate, recent_samples, recent_dropped, delta):
        """Add the problems of a low rate, dropped samples and the counters that rose since the last report."""
        if rate < self.rate_error_fraction * self.expected_rate_hz:
            problems_err.append(f"rate {rate:.1f} Hz of {self.expected_rate_hz:g}")
        elif rate < self.rate_warn_fraction * self.expected_rate_hz:
            problems_warn.append(f"rate {rate:.1f} Hz of {self.expected_rate_hz:g}")
        total = recent_samples + recent_dropped
        if total and recent_dropped / total > self.drop_error_fraction:
            problems_err.append(f"{recent_dropped} of {total} samples dropped in the last second")
        for k in _WARN_COUNTERS:
            if delta[k] and not (k == "dropped_samples" and problems_err and "dropped" in problems_err[-1]):
                problems_warn.append(f"{delta[k]} {k.replace('_', ' ')}")

    def _board_flag_problems(self, problems_err, problems_warn, flags):
        """Add the problems the board reports in its STATUS flags."""
        if not flags & codec.ST_IMU_OK:
            problems_err.append(f"board {self.board_id} reports its MPU-6050 is not answering (I2C)")
        if not flags & codec.ST_SYNC_SEEN:
            problems_warn.append(f"board {self.board_id} hears no SYNC (main board down or bus split)")
        if flags & codec.ST_OVERRUN:
            problems_warn.append("board missed a sample deadline")
        if flags & codec.ST_SD_ERROR:
            problems_warn.append("board SD card write failed")

    def _recording_status(self, now_m):
        """The recorder's state for diagnostics; its changes are logged."""
        rec = self._check_recording(now_m)
        if rec.state != self._recording_state and rec.level == WARN:
            self.get_logger().warning(f"{self.pub.topic_name}: {rec.message}")
        elif rec.state != self._recording_state:
            self.get_logger().info(f"{self.pub.topic_name}: {rec.message}")
        self._recording_state = rec.state
        return rec

    def _diagnose(self):
        D = DiagnosticsPublisher
        now_m, now_w = time.monotonic(), time.time()
        with self._lock:
            c = dict(self.stream.counters)
            st = self.stream
            bus_state, bus_error = self._bus_state, self._bus_error
            values = self._status_values(bus_state)
            local_errors = self.local_delivery_errors - self._prev_local_errors
            self._prev_local_errors = self.local_delivery_errors
            hb = st.last_heartbeat_s
            drift_problem = st.clock.drift_problem()
            new_error_frames = self.error_frames - self._prev_error_frames
            self._prev_error_frames = self.error_frames
        dt = max(now_m - self._prev_diag_time, 1e-6)
        delta = {k: c[k] - self._prev_counters.get(k, 0) for k in COUNTER_NAMES}
        self._reported_faults = self._faults_now(now_m, c, bus_state)
        self._prev_counters, self._prev_diag_time = c, now_m
        rate, recent_samples, recent_dropped = self._recent(now_m, c, delta, dt)
        silent_s = now_m - self._last_sample_change
        values["rate_hz"] = f"{rate:.1f}"
        values["expected_rate_hz"] = f"{self.expected_rate_hz:g}"
        values["last_heartbeat_age_s"] = f"{now_w - hb:.2f}" if hb else "never"
        for k in COUNTER_NAMES:
            values[k] = c[k]
        problems_err, problems_warn = [], []
        if local_errors:
            problems_err.append(f"{local_errors} sample(s) since the last report not handed to an in-process "
                                "consumer (its error is logged)")
        self._link_problems(problems_err, bus_state, bus_error, hb, now_w, silent_s)
        self._rate_problems(problems_err, problems_warn, rate, recent_samples, recent_dropped, delta)
        if hb is not None and now_w - hb <= self.heartbeat_timeout_s:
            self._board_flag_problems(problems_err, problems_warn, int(values["board_status_flags"], 16))
        if new_error_frames:
            problems_warn.append(f"{new_error_frames} CAN error frames")
        if drift_problem:
            problems_warn.append(drift_problem)
        if delta["waiting_for_config"]:
            problems_warn.append("waiting for the board's CONFIG/STATUS frame")
        if st.calibration is not None and not st.calibration_applied:
            problems_warn.append("calibration file not applicable to the board's ranges")
        rec = self._recording_status(now_m)
        values.update(rec.values)
        if rec.level == WARN:
            problems_warn.append(rec.message)
        if problems_err:
            return D.ERROR, "; ".join(problems_err + problems_warn), values
        if problems_warn:
            return D.WARN, "; ".join(problems_warn), values
        return D.OK, f"streaming {rate:.1f} Hz" + (f", {rec.message}" if rec.state != OFF else ""), values

    def destroy_node(self):
        self._stop.set()
        if self._reader is not None:
            canbus.release_reader(self._reader, self._on_frame)
            self._reader = None
        if self._sync_clock is not None:
            release_shared_clock(self._clock_key, self._sync_clock)
            self._sync_clock = None
        latency_trace.close_all(self._latency_trace, self._missed_trace)
        return super().destroy_node()


def main(args=None):
    node_main(CanBridgeNode, args)


if __name__ == "__main__":
    main()
