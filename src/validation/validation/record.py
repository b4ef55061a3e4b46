"""``ros2 run validation record``: record the session's topics into a rosbag2 MCAP bag.

:class:`RecorderNode` discovers topics from the graph (the contract's topics by
default, or a list / regex parameter), subscribes each with QoS matching its
publishers (transient-local for ``*/calibration``, reliable where the publishers are)
and raw (serialized) delivery, and appends the CDR bytes to a
:class:`validation.bag_writer.BagWriter`: chunks flushed at least every ``flush_period_s``
so a SIGKILL loses at most that much (``ros2 run validation repair BAG`` then makes
the bag readable).  The session context (subject, session, rig) goes into an MCAP
metadata record ``marcha_session`` and a latched ``/session_info`` std_msgs/String
JSON message; the calibration arrives on the recorded ``*/calibration`` topics.

It also watches the flow of the streams it records (:mod:`validation.flow_watch`): a
sensor or joint-angle topic that was flowing and stops for ``flow_stall_periods`` of its
periods is a WARN ``recorder: topic flow`` on ``/diagnostics`` naming it, at once, and OK
again at its next message: a killed process cannot report itself, a survivor does.

Services, with rosbag2's recorder names: ``~/pause`` (messages that arrive are not
written, and counted, until ``~/resume``), ``~/resume`` and ``~/split_bagfile`` (finish the
current MCAP file and go on in the next).  rosbag2's own types
(``rosbag2_interfaces/srv/Pause``, ``Resume``, ``SplitBagfile``) are used where that package
is installed, else ``std_srvs/srv/Trigger`` (which also says what happened).  A trial
name (``trial`` parameter, or ``--trial NAME`` on the command line) goes into the bag's
``metadata.yaml`` ``custom_data`` and the session context.
"""
from __future__ import annotations

import json
import re
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from marcha_common import contract
from marcha_common.stream_isolation import watch_stream_publishers
from marcha_common.qos import (CALIBRATION_QOS, DIAGNOSTICS_QOS, IMU_QOS, JOINT_ANGLES_QOS,
                               RECORDING_HEARTBEAT_PERIOD_S, RECORDING_HEARTBEAT_QOS)
from marcha_common.diagnostics import DiagnosticsPublisher
from marcha_common.parameters import ParameterError, declare
from marcha_common.ros_startup import check_unknown_parameters, node_main
from marcha_common.cdr import header_stamp_ns
from validation.bag_metadata import (COMPRESSIONS, SESSION_INFO_TOPIC, SESSION_METADATA_NAME, BagError, qos_dict,
                                     qos_profile_to_dict)
from validation.bag_writer import BagWriter
from validation.flow_watch import FlowWatch

_SEG = "|".join(contract.SEGMENTS)
# Every stream of the public contract, in any of the contract's segment namespaces.
CONTRACT_TOPIC_REGEX = (rf"^/({_SEG})/({re.escape(contract.TOPIC_IMU_RAW)}|{re.escape(contract.TOPIC_IMU)}"
                        rf"|{contract.TOPIC_CALIBRATION})$"
                        rf"|^/{contract.TOPIC_JOINT_ANGLES}$|^/{contract.TOPIC_JOINT_ANGLES_UNCERTAINTY}$"
                        rf"|^/calibration/status$"
                        rf"|^{re.escape(contract.TOPIC_DIAGNOSTICS)}$")


# MCAP metadata records of what the recording holds that a reader must know (see _flag),
# one per topic: "<name>:<topic>" (compare makes its result PARTIAL on them).
PUBLISHERS_FLAG_NAME = "marcha_stream_publishers"
STAMPS_FLAG_NAME = "marcha_stamps_backwards"

# Streams whose stopping means a dead or stuck producer (sensor data and joint angles).
FLOW_TOPIC_REGEX = (rf"/({re.escape(contract.TOPIC_IMU_RAW)}|{re.escape(contract.TOPIC_IMU)})$"
                    rf"|^/{contract.TOPIC_JOINT_ANGLES}$")


def contract_qos(topic: str) -> QoSProfile:
    """The contract's subscription QoS for a recorded stream (by topic name)."""
    if topic.endswith("/" + contract.TOPIC_CALIBRATION):
        return CALIBRATION_QOS
    if topic.endswith("/" + contract.TOPIC_IMU_RAW) or topic.endswith("/" + contract.TOPIC_IMU):
        return IMU_QOS
    if topic in ("/" + contract.TOPIC_JOINT_ANGLES, "/" + contract.TOPIC_JOINT_ANGLES_UNCERTAINTY):
        return JOINT_ANGLES_QOS
    if topic == contract.TOPIC_DIAGNOSTICS:
        return DIAGNOSTICS_QOS
    return QoSProfile(depth=100)


def matching_qos(topic: str, publisher_qos: list) -> QoSProfile:
    """Subscription QoS that matches every current publisher of ``topic``.

    Starts from the contract's profile (its depth), then, like rosbag2: reliable only if
    every publisher is reliable (a reliable reader does not match a best-effort writer),
    transient-local only if every publisher is (so a latched calibration is received).
    """
    base = contract_qos(topic)
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in publisher_qos) if publisher_qos \
        else base.reliability == ReliabilityPolicy.RELIABLE
    latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in publisher_qos) if publisher_qos \
        else base.durability == DurabilityPolicy.TRANSIENT_LOCAL
    depth = max([base.depth] + [q.depth for q in publisher_qos if q.depth])
    return QoSProfile(history=base.history, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def default_bag_name(subject_id: str, session_id: str) -> str:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    parts = [p for p in ("marcha", subject_id, session_id, stamp) if p]
    return "_".join(re.sub(r"[^A-Za-z0-9_.-]", "-", p) for p in parts)


class RecorderNode(Node):
    """Records contract topics to a rosbag2 MCAP bag; :meth:`close` finishes the bag."""

    def __init__(self, **kwargs):
        super().__init__(kwargs.pop("node_name", "recorder"), **kwargs)
        p = self._declare_parameters()
        self._check_parameters(p)
        check_unknown_parameters(self)   # before the bag exists: a typo leaves no empty bag
        self.params = p
        out = p["output"] or default_bag_name(p["subject_id"], p["session_id"])
        self.session_info = self._session_info(p)
        self._open_bag(out, p)
        self.bag_path = Path(out)
        try:
            self._start(p)
        except BaseException:
            # e.g. SIGINT/SIGTERM while starting: leave a finished (empty) bag, not a torn one
            self.writer.close()
            raise

    def _declare_parameters(self) -> dict:
        """The recorder's parameters (all read-only), by name."""
        p = {}
        p["output"] = declare(self, "output", "", "Bag directory to create (must not exist); empty: "
                              "marcha_<subject>_<session>_<UTC time> in the working directory.", read_only=True)
        p["topics"] = declare(self, "topics", Parameter.Type.STRING_ARRAY,
                              "Exact topic names to record (absolute); empty: use topic_regex.", read_only=True)
        p["topic_regex"] = declare(self, "topic_regex", CONTRACT_TOPIC_REGEX,
                                   "Python regex of topic names to record when 'topics' is empty "
                                   "(default: every contract topic).", read_only=True)
        p["compression"] = declare(self, "compression", "zstd", "MCAP chunk compression.",
                                   read_only=True, choices=COMPRESSIONS)
        p["flush_period_s"] = declare(self, "flush_period_s", 0.5, "Longest time (s) data waits in memory "
                                      "before it is written and flushed: the most a crash can lose.",
                                      read_only=True, min_value=0.05, max_value=1.0)
        p["max_bag_size_mb"] = declare(self, "max_bag_size_mb", 0.0, "Split to a new MCAP file beyond this "
                                       "size (MB); 0: no split by size.", read_only=True, min_value=0.0)
        p["max_bag_duration_s"] = declare(self, "max_bag_duration_s", 0.0, "Split to a new MCAP file beyond "
                                          "this duration (s); 0: no split by time.", read_only=True, min_value=0.0)
        p["discovery_period_s"] = declare(self, "discovery_period_s", 0.5, "Period (s) of the topic "
                                          "discovery scan.", read_only=True, min_value=0.05, max_value=10.0)
        p["subject_id"] = declare(self, "subject_id", "", "Subject id stored in the bag.", read_only=True)
        p["session_id"] = declare(self, "session_id", "", "Session id stored in the bag.", read_only=True)
        p["segments"] = declare(self, "segments", list(contract.RIGHT_LEG_SEGMENTS),
                                "Segments worn in this session (rig configuration).", read_only=True)
        p["board_ids"] = declare(self, "board_ids", Parameter.Type.INTEGER_ARRAY,
                                 "CAN board id per entry of 'segments' (rig configuration).", read_only=True)
        p["firmware_versions"] = declare(self, "firmware_versions", Parameter.Type.STRING_ARRAY,
                                         "Firmware version per entry of 'segments'.", read_only=True)
        p["accel_range_g"] = declare(self, "accel_range_g", 8, "MPU-6050 accelerometer full scale (g).",
                                     read_only=True, choices=(2, 4, 8, 16))
        p["gyro_range_dps"] = declare(self, "gyro_range_dps", 1000, "MPU-6050 gyro full scale (deg/s).",
                                      read_only=True, choices=(250, 500, 1000, 2000))
        p["sensor_calibration_dir"] = declare(self, "sensor_calibration_dir", "", "Directory of the boards' "
                                              "sensor (six-position) calibration files to store in the bag.",
                                              read_only=True)
        p["notes"] = declare(self, "notes", "", "Free text stored with the session.", read_only=True)
        p["trial"] = declare(self, "trial", "", "Trial name stored in the bag (metadata.yaml custom_data "
                             "'trial' and the session context).", read_only=True)
        p["flow_stall_periods"] = declare(self, "flow_stall_periods", 25.0, "A recorded topic that was flowing "
                                          "and gets no message for this many of its periods is reported "
                                          "(WARN on /diagnostics) until it flows again.", read_only=True,
                                          min_value=2.0, max_value=10000.0)
        p["flow_min_stall_s"] = declare(self, "flow_min_stall_s", 0.2, "Shortest silence (s) reported as a "
                                        "stopped topic (fast streams).", read_only=True, min_value=0.0,
                                        max_value=60.0)
        p["flow_check_period_s"] = declare(self, "flow_check_period_s", 0.05, "Period (s) of the topic flow "
                                           "check.", read_only=True, min_value=0.01, max_value=5.0)
        p["flow_topic_regex"] = declare(self, "flow_topic_regex", FLOW_TOPIC_REGEX, "Python regex of the recorded "
                                        "topics whose flow is watched (default: the sensor and joint-angle "
                                        "streams; status topics publish on change and may rest).", read_only=True)
        for key in ("topics", "board_ids", "firmware_versions"):
            p[key] = list(p[key] or [])
        return p

    def _check_parameters(self, p: dict) -> None:
        """Refuse inconsistent parameters (ParameterError, one line); compile the regexes."""
        for seg in p["segments"]:
            try:
                contract.check_segment(seg)
            except ValueError as exc:
                raise ParameterError(f"parameter 'segments': {exc}") from None
        for key in ("board_ids", "firmware_versions"):
            if p[key] and len(p[key]) != len(p["segments"]):
                raise ParameterError(f"parameter '{key}' has {len(p[key])} entries; 'segments' has "
                                     f"{len(p['segments'])}")
        try:
            self._regex = re.compile(p["topic_regex"])
        except re.error as exc:
            raise ParameterError(f"parameter 'topic_regex': invalid regex: {exc}") from None
        try:
            self._flow_regex = re.compile(p["flow_topic_regex"])
        except re.error as exc:
            raise ParameterError(f"parameter 'flow_topic_regex': invalid regex: {exc}") from None
        for t in p["topics"]:
            if not t.startswith("/"):
                raise ParameterError(f"parameter 'topics': {t!r} must be an absolute topic name")

    def _open_bag(self, out: str, p: dict) -> None:
        """Create the bag with the session context and the ``/session_info`` topic."""
        try:
            self.writer = BagWriter(out, compression=p["compression"], flush_period_s=p["flush_period_s"],
                                    split_size_bytes=int(p["max_bag_size_mb"] * 1e6),
                                    split_duration_s=p["max_bag_duration_s"],
                                    tool="validation record",
                                    custom_data={"subject_id": p["subject_id"], "session_id": p["session_id"],
                                                 **({"trial": p["trial"]} if p["trial"] else {})})
            self.writer.add_metadata(SESSION_METADATA_NAME, {"json": json.dumps(self.session_info), **{
                k: v for k, v in self.session_info.items() if isinstance(v, str)}})
            self.writer.add_topic(SESSION_INFO_TOPIC, "std_msgs/msg/String",
                                  [qos_dict(depth=1, durability="transient_local")])
            self._write_session_info()
        except BagError as exc:
            raise ParameterError(f"parameter 'output': {exc}") from None

    def _start(self, p) -> None:
        self._subs = {}
        self._skipped = {}   # topic -> why it is not recorded (reported in diagnostics)
        self.counts = {}
        self.error: str = ""
        self._closed = False
        # Receive time: the node clock (sim time when use_sim_time), else the cheaper system clock.
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        # Flow watch: another process dying shows here as its topics stopping (it cannot
        # report its own death); wall-clock arrival times, also with sim time.
        self._flow = FlowWatch(p["flow_stall_periods"], p["flow_min_stall_s"])
        self._flow_period_s = p["flow_check_period_s"]
        self._last_flow_check = time.monotonic()
        self._diag = DiagnosticsPublisher(self, hardware_id="recorder")
        self._diag.add_task("recording", self._diagnose)
        self._diag.add_task("topic flow", self._diagnose_flow)
        self._diag.add_task("stamps", self._diagnose_stamps)
        self._publisher_watches = {}   # topic -> stream_isolation.PublisherWatch
        self._last_stamp_ns, self.stamps_backwards = {}, {}   # per topic
        self._discovery_timer = self.create_timer(p["discovery_period_s"], self.discover)
        self._flush_timer = self.create_timer(p["flush_period_s"], self._flush)
        self._flow_timer = self.create_timer(self._flow_period_s, self._check_flow)
        # Heartbeat per recorded raw stream (contract.TOPIC_RECORDING): a bridge learns within
        # the liveliness lease that this recorder stopped (killed, stalled, write error),
        # where the graph alone keeps a killed recorder listed for the DDS lease (~20 s).
        self._heartbeats = {}
        self._heartbeat_timer = self.create_timer(RECORDING_HEARTBEAT_PERIOD_S, self._beat)
        self._create_services()
        what = ", ".join(p["topics"]) if p["topics"] else f"regex {p['topic_regex']}"
        self.get_logger().info(
            f"recording to {self.bag_path} ({p['compression']}, flush every {p['flush_period_s']} s, "
            f"split {p['max_bag_size_mb']} MB / {p['max_bag_duration_s']} s); topics: {what}; "
            f"subject '{p['subject_id']}', session '{p['session_id']}'")
        self.discover()

    # -- session context
    def _session_info(self, p) -> dict:
        rig = []
        for i, seg in enumerate(p["segments"]):
            rig.append({"segment": seg, "board_id": p["board_ids"][i] if p["board_ids"] else None,
                        "firmware_version": p["firmware_versions"][i] if p["firmware_versions"] else None,
                        "accel_range_g": p["accel_range_g"], "gyro_range_dps": p["gyro_range_dps"]})
        info = {"subject_id": p["subject_id"], "session_id": p["session_id"], "trial": p["trial"], "notes": p["notes"],
                "started_utc": datetime.now(timezone.utc).isoformat(), "rig": rig}
        if p["sensor_calibration_dir"]:
            d = Path(p["sensor_calibration_dir"])
            if not d.is_dir():
                raise ParameterError(f"parameter 'sensor_calibration_dir': {d} is not a directory")
            info["sensor_calibration"] = {f.name: f.read_text(errors="replace")
                                          for f in sorted(d.iterdir()) if f.is_file() and f.stat().st_size < 1e6}
        return info

    def _write_session_info(self) -> None:
        from rclpy.serialization import serialize_message
        from std_msgs.msg import String
        self.writer.write(SESSION_INFO_TOPIC, self.get_clock().now().nanoseconds,
                          serialize_message(String(data=json.dumps(self.session_info))))

    # -- discovery and subscriptions
    def _wanted(self, name: str) -> bool:
        if self.params["topics"]:
            return name in self.params["topics"]
        return bool(self._regex.search(name))

    def discover(self) -> None:
        """Subscribe every wanted topic seen in the graph that is not subscribed yet."""
        if self._closed or self.error:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self._subs or name in self._skipped or not self._wanted(name):
                continue
            if len(types) != 1:
                self.get_logger().warn(f"topic {name} has several types {types}; not recorded",
                                       throttle_duration_sec=10.0)
                continue
            pubs = self.get_publishers_info_by_topic(name)
            if not pubs:
                continue  # only subscribers so far: wait for a publisher to learn its QoS
            pub_qos = [pi.qos_profile for pi in pubs]
            try:
                cls = self._msg_class(types[0])
            except (ImportError, AttributeError, ValueError):
                self._skip(name, f"message type {types[0]} is not installed here")
                continue
            try:
                self.writer.add_topic(name, types[0], [qos_profile_to_dict(q) for q in pub_qos])
            except BagError as exc:
                if self.writer.failed is not None:
                    self._on_write_error(exc)
                    return
                self._skip(name, exc.problem)  # e.g. no message definition: the other topics go on
                continue
            qos = matching_qos(name, pub_qos)
            self.counts[name] = 0
            watched = bool(self._flow_regex.search(name))
            self._subs[name] = self.create_subscription(
                cls, name, lambda data, topic=name, watched=watched: self._on_message(topic, data, watched),
                qos, raw=True)
            self.get_logger().info(f"recording {name} [{types[0]}] ({qos.reliability.name.lower()}, "
                                   f"{qos.durability.name.lower()}, depth {qos.depth})")
            raw_suffix = "/" + contract.TOPIC_IMU_RAW
            if name.endswith(raw_suffix):
                self._heartbeats[name] = self.create_publisher(
                    String, name[:-len(raw_suffix)] + "/" + contract.TOPIC_RECORDING, RECORDING_HEARTBEAT_QOS)
                self._beat_one(name)
                self._watch_publishers(name)

    def _beat(self) -> None:
        # Silent once recording stopped: a bag that no longer grows is not "recorded".
        if self.error or self._closed:
            return
        for topic in self._heartbeats:
            self._beat_one(topic)

    def _beat_one(self, topic: str) -> None:
        self._heartbeats[topic].publish(String(data=json.dumps(
            {"bag": str(self.bag_path), "topic": topic, "messages": self.counts.get(topic, 0)})))

    def _skip(self, name: str, why: str) -> None:
        self._skipped[name] = why
        self.get_logger().error(f"not recording {name}: {why}")

    @staticmethod
    def _msg_class(type_name: str):
        from validation.bag_types import message_class
        return message_class(type_name)

    def _on_message(self, topic: str, data: bytes, watched: bool = False) -> None:
        if self.error or self._closed:
            return
        if watched and self._flow.seen(topic, time.monotonic()):
            self.get_logger().info(f"{topic} flows again")
            self._diag.publish()   # back: say so now, not at the next period
        if watched:
            self._check_stamp(topic, data)
        if self.paused:
            self.paused_dropped += 1
            return
        try:
            self.writer.write(topic, self.get_clock().now().nanoseconds if self._sim_time else time.time_ns(), data)
        except BagError as exc:
            self._on_write_error(exc)
            return
        self.counts[topic] += 1

    # -- services: pause, resume, split (rosbag2's names)
    def _create_services(self) -> None:
        self.paused = False
        self.paused_dropped = 0   # messages that arrived while paused (not recorded)
        srv = _service_types()
        self._services = [self.create_service(srv["pause"], "~/pause", self._on_pause),
                          self.create_service(srv["resume"], "~/resume", self._on_resume),
                          self.create_service(srv["split_bagfile"], "~/split_bagfile", self._on_split)]

    def _on_pause(self, request, response):
        was, self.paused = self.paused, True
        if not was:
            self.get_logger().info(f"recording paused ({self.bag_path})")
        return _answer(response, True, "already paused" if was else "paused")

    def _on_resume(self, request, response):
        was, self.paused = self.paused, False
        if was:
            self.get_logger().info(f"recording resumed ({self.bag_path})")
        return _answer(response, True, "resumed" if was else "was not paused")

    def _on_split(self, request, response):
        if self.error or self._closed:
            return _answer(response, False, self.error or "the recorder is closed")
        try:
            self.writer.split()
        except BagError as exc:
            self._on_write_error(exc)
            return _answer(response, False, self.error)
        name = self.writer.current_file
        self.get_logger().info(f"split: now writing {name}")
        return _answer(response, True, f"now writing {name}")

    # -- streams mixed: a second publisher, stamps going backwards (recorded as they came, flagged)
    def _watch_publishers(self, topic: str) -> None:
        self._publisher_watches[topic] = watch_stream_publishers(self, self._diag, topic,
                                                                 on_change=self._flag_publishers)

    def _flag_publishers(self, watch) -> None:
        if len(watch.current) > 1:
            self._flag(f"{PUBLISHERS_FLAG_NAME}:{watch.topic}", {"topic": watch.topic, "publishers": len(watch.current),
                                              **{f"gid {gid}": name for gid, name in watch.current.items()}})

    def _check_stamp(self, topic: str, data: bytes) -> None:
        """Count a sample whose header.stamp is not after its stream's previous one; the
        first of each stream is flagged in the bag at once (a reader sorts, it must know)."""
        if len(data) < 12:
            return
        stamp, last = header_stamp_ns(data), self._last_stamp_ns.get(topic)
        self._last_stamp_ns[topic] = stamp if last is None else max(stamp, last)
        if last is None or stamp > last:
            return
        n = self.stamps_backwards.get(topic, 0) + 1
        self.stamps_backwards[topic] = n
        if n == 1:
            self.get_logger().error(f"{topic}: header.stamp {stamp} ns is not after the previous {last} ns: "
                                    f"two streams mixed, or a publisher's clock jumped back")
            self._flag(f"{STAMPS_FLAG_NAME}:{topic}", {"topic": topic, "stamp_ns": stamp, "previous_ns": last})
            self._diag.publish()

    def _flag(self, name: str, data: dict) -> None:
        try:
            self.writer.add_metadata(name, dict(data, wall_time_ns=time.time_ns()))
        except BagError as exc:
            self._on_write_error(exc)

    def _diagnose_stamps(self):
        counts = self.stamps_backwards
        values = {f"{t} stamps_not_increasing": n for t, n in counts.items()}
        if counts:
            return DiagnosticsPublisher.ERROR, ("stamps not increasing on " + ", ".join(
                f"{t} ({n})" for t, n in counts.items()) + ": recorded as received, flagged in the bag"), values
        return DiagnosticsPublisher.OK, "stamps increasing", values

    def _flush(self) -> None:
        if self.error or self._closed:
            return
        try:
            self.writer.flush()
        except BagError as exc:
            self._on_write_error(exc)

    def _on_write_error(self, exc: BagError) -> None:
        if not self.error:
            self.error = str(exc)
            self.get_logger().error(f"recording stopped: {exc}")

    def _check_flow(self) -> None:
        if self._closed:
            return
        now = time.monotonic()
        late = now - self._last_flow_check
        self._last_flow_check = now
        if late > 4.0 * self._flow_period_s:
            # This process itself was starved: the messages it has not processed yet are
            # queued, not missing. Judge at the next check.
            return
        stopped = self._flow.check(now)
        if stopped:
            for topic, silent, period in stopped:
                self.get_logger().warn(f"{topic}: no message for {silent:.2f} s (it flowed at "
                                       f"{1.0 / period:.3g} Hz): its publisher stopped or died")
            self._diag.publish()

    def _diagnose_flow(self):
        now = time.monotonic()
        f = self._flow
        values = {"flowing": f.flowing(), "stalls": f.stalls, "returns": f.returns}
        for topic, silent, _ in f.stalled(now):
            values[f"{topic} silent_s"] = f"{silent:.2f}"
        problem = f.describe(now)
        if problem:
            return DiagnosticsPublisher.WARN, problem, values
        return DiagnosticsPublisher.OK, f"{f.flowing()} topics flowing", values

    def _diagnose(self):
        n = sum(self.counts.values())
        values = {"bag": str(self.bag_path), "topics": len(self._subs), "messages": n, "paused": self.paused,
                  "messages not recorded while paused": self.paused_dropped}
        values.update({f"skipped {t}": why for t, why in self._skipped.items()})
        if self.error:
            return DiagnosticsPublisher.ERROR, self.error, values
        if self._skipped:
            return DiagnosticsPublisher.WARN, f"{len(self._skipped)} topic(s) not recordable", values
        if not self._subs:
            return DiagnosticsPublisher.WARN, "no topic to record yet", values
        return DiagnosticsPublisher.OK, f"recording {len(self._subs)} topics", values

    # -- shutdown
    def close(self) -> None:
        """Stop recording and finish the bag (idempotent; the demo and destroy_node call it)."""
        if self._closed:
            return
        self._closed = True
        for timer in (self._discovery_timer, self._flush_timer, self._flow_timer, self._heartbeat_timer):
            self.destroy_timer(timer)
        for service in self._services:
            self.destroy_service(service)
        for pub in self._heartbeats.values():
            self.destroy_publisher(pub)
        for sub in self._subs.values():
            self.destroy_subscription(sub)
        try:
            self.writer.close()
        except BagError as exc:
            self._on_write_error(exc)
        total = self.writer.message_count
        msg = f"bag {self.bag_path} closed: {total} messages on {len(self.writer.topics)} topics"
        if self.error:
            self.get_logger().error(f"{msg}; {self.error}")
        else:
            self.get_logger().info(msg)

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def _service_types() -> dict:
    """rosbag2's recorder service types where installed, else std_srvs/Trigger for all three."""
    try:
        from rosbag2_interfaces.srv import Pause, Resume, SplitBagfile
        return {"pause": Pause, "resume": Resume, "split_bagfile": SplitBagfile}
    except ImportError:
        from std_srvs.srv import Trigger
        return {"pause": Trigger, "resume": Trigger, "split_bagfile": Trigger}


def _answer(response, success: bool, message: str):
    """Fill a Trigger response (rosbag2's Pause/Resume/SplitBagfile responses are empty)."""
    if hasattr(response, "success"):
        response.success, response.message = success, message
    return response


def trial_option(argv: list) -> list:
    """``--trial NAME`` (before ``--ros-args``) as the ``trial`` parameter; other arguments kept."""
    argv = list(argv)
    end = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    for k in range(1, end):
        if argv[k] == "--trial" or argv[k].startswith("--trial="):
            value = argv[k].split("=", 1)[1] if "=" in argv[k] else (argv[k + 1] if k + 1 < end else None)
            if value is None:
                from marcha_common.cli_args import CliError
                raise CliError("--trial needs a name")
            del argv[k:k + (1 if "=" in argv[k] else 2)]
            quoted = "'" + value.replace("'", "''") + "'"   # a YAML string, whatever the name looks like
            return argv + ["--ros-args", "-p", f"trial:={quoted}"]
    return argv


def main(args=None):
    argv = [sys.argv[0]] + list(sys.argv[1:] if args is None else args)
    # Closing a large bag may take longer than a second: its footer is never cut short.
    node_main(RecorderNode, trial_option(argv), interrupt_grace_s=10.0)


if __name__ == "__main__":
    main()
