"""ROS 2 node: pairs ``<seg>/imu/data`` samples by stamp and publishes ``joint_angles``.

The maths is :class:`joint_angles.core.JointAngleEstimator`; this node only pairs
messages into instants, converts them, and reports. What a controller sees is
documented in the package README ("What a controller sees").

Pairing (depends only on stamps, so a replay pairs as the live run did):

* a sample joins the pending instant whose samples all lie within ``sync_tolerance_s``
  of its stamp (the tightest such instant), else it opens a new instant; with the
  tolerance below half the sample period this grouping does not depend on arrival
  order. The instant's stamp (and header) is that of the first segment in
  ``segments`` order present in it;
* an instant is published, oldest first, as soon as every segment has either
  delivered its sample or delivered a newer one (RELIABLE delivery is in order per
  publisher, so the older one will not come), or the segment is known absent, or its
  bridge reported that sample missed (``<seg>/imu/missed``: no frame within the SYNC
  window; then it is not waited for from that stamp on until it sends again). A report
  that the SYNC itself did not come (``frame_id`` ``no_sync``) changes no waiting (a late
  SYNC brings every sample), only ``/diagnostics`` (every joint WARN), at once;
* otherwise it is published one deadline (plus a 0.3 ms grace, see ``_on_deadline``)
  after its first sample arrived, with the joints of the missing segments NaN
  (``deadline_s``; by default automatic: 1.2 sample periods, or 1.5 x the largest arrival
  spread of an instant in the last 5 s if longer, within 3-20 ms);
  a segment that missed a deadline is *absent* and no longer waited for until it
  sends again;
* a sample for an instant already published is dropped and counted (lagging).
"""
from __future__ import annotations

import math
import threading
import time

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Header

from marcha_common import latency_trace
from marcha_common.contract import (MISSED_NO_SYNC, RIGHT_LEG_SEGMENTS, TOPIC_IMU, TOPIC_IMU_MISSED,
                                    TOPIC_JOINT_ANGLES, TOPIC_JOINT_ANGLES_UNCERTAINTY)
from marcha_common.cdr import (ANGULAR_VELOCITY, ORIENTATION, ORIENTATION_COVARIANCE, decode_imu,
                               encode_joint_state, encode_string_sequence, imu_fields)
from marcha_common.qos import IMU_QOS, JOINT_ANGLES_QOS, MISSED_SAMPLE_QOS
from marcha_common.diagnostics import DiagnosticsPublisher
from marcha_common.parameters import ParameterError, declare, refuse_read_only_changes
from marcha_common.fastpath import SerializedPublisher
from marcha_common.throttle import WarningThrottle
from marcha_common.ros_startup import node_main
from marcha_common.messages import stamp_to_ns
from marcha_common.rotations import xyzw_values_to_wxyz

from joint_angles.core import HeadingCorrectionParameters, JointAngleEstimator
from joint_angles.deadline import (AUTO_DEADLINE_INITIAL_S, AUTO_DEADLINE_MAX_S, AUTO_DEADLINE_MIN_S,
                                   AUTO_DEADLINE_PERIODS, AUTO_DEADLINE_SPREADS, TIMING_UPDATE_S)
from joint_angles.pairing import STAMP_JUMP_NS, InstantPairing, suppress_uncertain

_DIAG_MIN_INTERVAL_S = 0.01  # recoveries reach /diagnostics at most this often
_LAG_MEMORY_S = 1.0  # a segment that dropped a late sample this recently is "lagging"
# The pairing's per-segment problems, warned about once per (problem, segment) a throttle
# period: event kind -> message from (segment, stamp s, the event's count, its other info).
_SEGMENT_WARNINGS = {
    "bad_stamp": lambda seg, stamp, count, info: (
        f"{seg}: stamp {stamp:.3f} s is more than {STAMP_JUMP_NS * 1e-9:.0f} s from the other "
        f"segments' ({count} rejected)"),
    "late": lambda seg, stamp, count, info: (
        f"{seg}: sample {stamp:.3f} s arrived after its instant was published ({count} dropped so far)"),
    "deadline": lambda seg, stamp, count, info: (
        f"{seg}: no sample within {info['deadline_s'] * 1e3:.1f} ms of instant "
        f"{stamp:.3f} s; its joints are NaN until it returns"),
    "missed": lambda seg, stamp, count, info: (
        f"{seg}: its bridge reports no sample in the SYNC window at stamp {stamp:.3f} s; "
        f"its joints are NaN until it returns"),
}


class JointAngleNode(Node):
    """Joint angles of the worn segments as ``sensor_msgs/JointState`` on ``joint_angles`` (position
    rad, velocity rad/s), their 1-sigma on ``joint_angles/uncertainty`` (position rad)."""

    def __init__(self, **kwargs):
        super().__init__("joint_angle_node", **kwargs)
        # Every callback runs under this lock: composed with the EKFs and bridges
        # (validation.graph) the samples come in the bus receive thread, the missed-sample
        # reports, timers, diagnostics and parameter changes on the executor.
        self._lock = threading.RLock()
        segments, tol, sigma_deg, heading_on, diag_period = self._declare_parameters()
        if not isinstance(segments, list) or not all(isinstance(s, str) for s in segments):
            raise ParameterError(f"parameter 'segments' must be a list of segment names, got {segments!r}")
        try:
            self._estimator = JointAngleEstimator(
                segments, HeadingCorrectionParameters(enabled=heading_on), math.radians(sigma_deg))
        except ValueError as exc:
            raise ParameterError(f"parameter 'segments': {exc}") from None
        # Before any subscription exists: the first instant must not wait for numba to load
        # (or compile) the per-instant step (joint_angles.instant).
        JointAngleEstimator(segments).update_wxyz(0.0, {})
        refuse_read_only_changes(self, ["segments", "sync_tolerance_s", "orientation_sigma_deg",
                                        "heading_correction", "diagnostics_period_s"])
        self.add_on_set_parameters_callback(self._serialized(self._on_set_parameters))

        self._segments = tuple(segments)
        self._n_segments = len(self._segments)
        self._tol_ns = int(round(tol * 1e9))
        self._names = list(self._estimator.names)
        self._layout = self._estimator.layout
        # The pairing and its deadlines, on the steady clock (deadlines are wall-time
        # intervals: a system clock step or a replay's /clock must not move them).
        self._pairing = InstantPairing(self._segments, self._tol_ns, self._deadline_param, time.monotonic,
                                       self._publish, self._on_pairing_event)
        self._state = self._pairing.state
        self._joint_status = {n: (DiagnosticsPublisher.WARN, "no data yet") for n in self._names}
        self._last_extra_diag = -math.inf
        self._diag_changed = set()   # joints whose status changed since /diagnostics was told
        self._warn = WarningThrottle(self.get_logger())  # per (problem, segment), 5 s

        self._create_interfaces(diag_period)
        deadline = (f"{self._deadline_param * 1e3:.1f} ms" if self._deadline_param else
                    f"automatic ({AUTO_DEADLINE_PERIODS:g} sample periods or {AUTO_DEADLINE_SPREADS:g} x the "
                    f"arrival spread, {AUTO_DEADLINE_MIN_S * 1e3:g}-{AUTO_DEADLINE_MAX_S * 1e3:g} ms; "
                    f"{AUTO_DEADLINE_INITIAL_S * 1e3:.1f} ms until measured)")
        self.get_logger().info(
            f"joint angles {', '.join(self._names)} from {', '.join(self._segments)}; "
            f"sync tolerance {tol * 1e3:.1f} ms, deadline {deadline}, "
            f"heading correction {'on' if heading_on else 'off'}, NaN above {math.degrees(self._max_sigma):.1f} deg")

    def _declare_parameters(self):
        """Declares the parameters; returns (segments, sync_tolerance_s, orientation_sigma_deg,
        heading_correction, diagnostics_period_s) and sets the changeable ones."""
        segments = declare(self, "segments", list(RIGHT_LEG_SEGMENTS),
                           "Worn segments (contract names); joints whose two segments are listed are "
                           "published. The first listed present segment stamps each instant.",
                           read_only=True)
        tol = declare(self, "sync_tolerance_s", 0.002,
                      "Largest stamp difference (s) between any two segments' samples of one instant; "
                      "keep it below half the sample period.", read_only=True, min_value=0.0, max_value=0.1)
        # Automatic by default: a fixed 12 ms is 2.4 periods at 200 Hz, too long to report a
        # missing sensor within two; a deadline from the period alone (1.2 periods) dropped
        # instants on a loaded host whose samples of one instant arrived further apart
        # (benchmarks/load_suite.py), hence the spread term.
        self._deadline_param = declare(
            self, "deadline_s", 0.0,
            "Wall time (s) an instant waits for a silent segment before it is published with that "
            "segment's joints NaN (0.3 ms later, the time to take queued samples). 0: automatic, "
            "1.2 sample periods (from the stamps) or 1.5 x the largest spread between an instant's first "
            "and last sample arriving in the last 5 s if longer, within 3-20 ms (12 ms until measured).",
            min_value=0.0, max_value=1.0)
        sigma_deg = declare(self, "orientation_sigma_deg", 1.0,
                            "1-sigma inclination error (deg) of an input orientation whose "
                            "orientation_covariance is unknown (-1), for the published uncertainty.",
                            read_only=True, min_value=0.0, max_value=45.0)
        heading_on = declare(self, "heading_correction", True,
                             "Correct the relative heading drift between segments (hinge constraint at "
                             "knee and ankle, mean hip rotation at the hip).", read_only=True)
        self._max_sigma = math.radians(declare(
            self, "max_uncertainty_deg", 15.0,
            "An angle whose 1-sigma uncertainty exceeds this (deg) is published as NaN.",
            min_value=0.1, max_value=180.0))
        diag_period = declare(self, "diagnostics_period_s", 1.0, "Period (s) of the /diagnostics summary.",
                              read_only=True, min_value=0.05, max_value=60.0)
        return segments, tol, sigma_deg, heading_on, diag_period

    def _create_interfaces(self, diag_period: float) -> None:
        """Publisher, subscriptions, diagnostics and timers."""
        self._pub = SerializedPublisher(self.create_publisher(JointState, TOPIC_JOINT_ANGLES, JOINT_ANGLES_QOS))
        self._sigma_pub = SerializedPublisher(self.create_publisher(JointState, TOPIC_JOINT_ANGLES_UNCERTAINTY,
                                                                    JOINT_ANGLES_QOS))
        self._names_cdr = encode_string_sequence(self._names)
        self._latency_trace = latency_trace.from_environment("joint_angles_out", self.get_fully_qualified_name())
        self._spread_trace = latency_trace.from_environment("instant_spread", self.get_fully_qualified_name())
        self._missed_trace = latency_trace.from_environment("missed_in", self.get_fully_qualified_name())
        # Only the incompatible-QoS event per subscription (a useful warning), not rclpy's
        # default set: every event handler is one more waitable the executor rebuilds its
        # wait set with on each wake-up, i.e. per message.
        self._subs = [self.create_subscription(
            Imu, f"{seg}/{TOPIC_IMU}", lambda data, seg=seg: self._on_imu(data, seg), IMU_QOS, raw=True,
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos,
                                                       use_default_callbacks=False))
            for seg in self._segments]
        # The bridges' missed-sample reports: a silent board's joints go NaN at the end of
        # its SYNC window (~half a sample period) instead of at the deadline.
        self._missed_subs = [self.create_subscription(
            Header, f"{seg}/{TOPIC_IMU_MISSED}", self._serialized(lambda msg, seg=seg: self._on_missed(msg, seg)),
            MISSED_SAMPLE_QOS, event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=lambda e: self._on_incompatible_qos(e, TOPIC_IMU_MISSED),
                use_default_callbacks=False))
            for seg in self._segments]
        self._diag = DiagnosticsPublisher(self, hardware_id="joint_angles", period_s=diag_period)
        for name in self._names:
            self._diag.add_task(name, self._serialized(lambda name=name: self._joint_diag(name)))
        self._diag.add_task("inputs", self._serialized(self._inputs_diag))
        # One timer, set to the next thing due: the oldest pending instant's deadline (or
        # its grace), else a held-back /diagnostics update; cancelled when nothing is due
        # (each executor wake-up costs more than a sample's whole processing). On the
        # steady clock: deadlines are wall-time intervals, a system clock step or a
        # replay's /clock must not move them.
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(self._pairing.deadline_s, self._serialized(self._on_deadline),
                                        clock=self._steady,
                                        autostart=False)
        self._timer_due = None   # monotonic s it fires at; None: cancelled; -1: just fired
        # Every segment silent at once (the SYNC master gone, the bus down, all bridges
        # dead): no instant opens, so no deadline can expire. This one-shot watch, re-armed
        # by each published instant, fires one period + one deadline after the last one.
        self._silence_timer = self.create_timer(self._pairing.silence_s, self._serialized(self._on_all_silent),
                                                clock=self._steady, autostart=False)
        # The deadline and the all-silent watch follow the measured sample period.
        self.create_timer(TIMING_UPDATE_S, self._serialized(self._on_timing_tick), clock=self._steady)

    # --- parameters ----------------------------------------------------------------------
    def _on_set_parameters(self, params):
        from rcl_interfaces.msg import SetParametersResult
        for p in params:
            if p.name == "deadline_s":
                self._deadline_param = float(p.value)
                if self._pairing.set_deadline_param(self._deadline_param):
                    self._follow_silence_time()
            elif p.name == "max_uncertainty_deg":
                self._max_sigma = math.radians(float(p.value))
        return SetParametersResult(successful=True)

    # --- timing ----------------------------------------------------------------------------
    def _on_timing_tick(self) -> None:
        """Every ``TIMING_UPDATE_S``: the deadline and the all-silent watch follow what the
        pairing measured (the next instant's timer is set with the new deadline)."""
        if self._pairing.timing_tick():
            self._follow_silence_time()

    def _follow_silence_time(self) -> None:
        # Takes effect at its next reset (the next published instant).
        self._silence_timer.timer_period_ns = int(self._pairing.silence_s * 1e9)

    def _on_all_silent(self) -> None:
        # Every segment silent at once: no instant opens, so no deadline can expire. An
        # executor may run an expiry it queued before a later publish reset the timer (the
        # EventsExecutor does), and a late sample resets nothing: the pairing looks at when
        # the last sample came.
        self._silence_timer.cancel()
        again = self._pairing.check_all_silent()
        if again is None:
            return
        if again > 0.0:
            self._silence_timer.timer_period_ns = max(int(again * 1e9), 1000)
            self._silence_timer.reset()
            return
        self._silence_timer.timer_period_ns = int(self._pairing.silence_s * 1e9)

    def _on_deadline(self) -> None:
        now = time.monotonic()
        self._timer_due = -1.0   # fired: a periodic rcl timer, re-set or cancelled below
        self._pairing.on_deadline()
        self._publish_diag_if_dirty(now)
        self._arm_timer(now)

    def _arm_timer(self, now: float) -> None:
        """Set the timer to what is due next (the pairing's next deadline, else a held-back
        /diagnostics update); a no-op while that stays the same (the common case: later
        instants open while the oldest waits)."""
        due = self._pairing.next_due(now)
        if due is None and self._diag_changed:
            due = self._last_extra_diag + _DIAG_MIN_INTERVAL_S
        if due == self._timer_due:
            return
        self._timer_due = due
        if due is None:
            self._timer.cancel()
            return
        # rcl applies a new period at the next reset: fires a period after it. The clock is
        # read again here, after this callback's work.
        self._timer.timer_period_ns = max(int((due - time.monotonic()) * 1e9), 1000)
        self._timer.reset()

    # --- input ---------------------------------------------------------------------------
    def _on_incompatible_qos(self, event, topic: str = TOPIC_IMU) -> None:
        self.get_logger().error(f"a {topic} publisher has an incompatible QoS (policy {event.last_policy_kind}); "
                                f"its messages will not arrive")

    def _on_imu(self, data: bytes, seg: str) -> None:
        # Raw subscription: the few fields needed are read from the CDR bytes (imu_cdr),
        # ten times cheaper than rclpy building the message.
        fields = decode_imu(data)
        if fields is None:  # an encoding imu_cdr does not read: rclpy's deserialiser
            fields = imu_fields(deserialize_message(data, Imu))
        self._on_fields(fields, seg)

    def take_local_input(self, seg: str):
        """Composition in one process (``validation.graph``): stop taking ``<seg>/imu/data``
        over DDS and return ``deliver(fields)`` for that segment's EKF node to call
        (:meth:`ekf_fusion.ekf_node.EkfNode.add_local_listener`)."""
        i = self._segments.index(seg)
        if self._subs[i] is not None:
            self.destroy_subscription(self._subs[i])
            self._subs[i] = None
        return lambda fields: self._on_fields(fields, seg)

    def _on_fields(self, fields, seg: str) -> None:
        """One ``imu/data`` sample as :func:`marcha_common.cdr.decode_imu` fields, from the
        subscription or an in-process EKF, in whichever thread brought it: converted, then
        paired (which publishes what is complete)."""
        with self._lock:
            sec, nanosec, frame_id, v = fields
            t_ns = sec * 1_000_000_000 + nanosec
            q = xyzw_values_to_wxyz(v[ORIENTATION])
            cov = v[ORIENTATION_COVARIANCE]
            sigma = None
            if cov[0] == -1.0:
                # sensor_msgs/Imu: element 0 = -1 means "no orientation estimate in this message".
                q = (math.nan,) * 4
            elif cov[0] > 0.0 or cov[4] > 0.0:  # all zeros means "unknown": use the parameter
                sigma = math.sqrt(max(cov[0], cov[4]))  # about world x / y: inclination
            self._pairing.take(seg, t_ns, (q, (t_ns, sec, nanosec, frame_id), sigma, v[ANGULAR_VELOCITY]))
            self._arm_timer(time.monotonic())

    def _serialized(self, callback):
        """``callback`` run under the node's lock (see ``_lock``)."""
        lock = self._lock

        def run(*args):
            with lock:
                return callback(*args)
        return run

    def _on_missed(self, msg: Header, seg: str) -> None:
        """``seg``'s bridge reports the sample stamped ``msg.stamp`` missed (none within the
        SYNC window), or (``frame_id`` ``no_sync``) that the SYNC itself did not come."""
        t_ns = stamp_to_ns(msg.stamp)
        if self._missed_trace is not None:
            self._missed_trace.point(t_ns, time.time())
        if msg.frame_id == MISSED_NO_SYNC:
            self._pairing.no_sync(seg, t_ns)
            return
        if self._pairing.missed(seg, t_ns):
            self._arm_timer(time.monotonic())

    def _on_pairing_event(self, kind: str, seg, t_ns: int = 0, count: int = 0, **info) -> None:
        """What the pairing reports: one throttled warning per (problem, segment), and the
        diagnostics that must not wait for the next instant."""
        stamp = t_ns * 1e-9
        if kind in _SEGMENT_WARNINGS:
            self._warn.warning((kind, seg), lambda: _SEGMENT_WARNINGS[kind](seg, stamp, count, info))
        if kind == "back":
            self.get_logger().info(f"{seg}: samples again, its joints resume")
        elif kind == "stamps_jumped_back":
            self.get_logger().warning(f"stamps jumped back to {stamp:.3f} s: pairing restarts")
        elif kind == "missed":
            # Its joints are NaN from that instant on: say so now, not once the instant's other
            # samples are in (they come through the fusion, a few ms behind this report).
            now = time.monotonic()
            self._tell_at_once([name for name, _k, _s, _c, prox, dist in self._layout if seg in (prox, dist)],
                               DiagnosticsPublisher.ERROR, "NaN: " + self._explain(f"segment {seg} missing", now), now)
        elif kind == "no_sync":
            # Every joint's WARN at once: the SYNC may still come late (a simulated master on
            # a loaded host is late by up to a period or two), so nothing stops being waited
            # for; if nothing comes, the all-silent watch makes it an ERROR a deadline later.
            self._warn.warning("no_sync", lambda: (
                f"{seg}'s bridge reports the SYNC of stamp {stamp:.3f} s overdue: no board sampled it "
                f"(yet); {count} such reports so far"))
            self._tell_at_once(self._names, DiagnosticsPublisher.WARN,
                               f"no SYNC on the bus from stamp {stamp:.3f} s (reported by {seg}'s bridge): no "
                               f"board sampled; late, or ERROR once every segment is silent", time.monotonic())
        elif kind == "all_silent":
            self._on_pairing_all_silent(stamp, info["silence_s"])

    def _on_pairing_all_silent(self, newest_s: float, silence_s: float) -> None:
        text = f"NaN: no imu/data from any segment after stamp {newest_s:.3f} s (all silent: no instant to publish)"
        if self._pairing.no_sync_from_ns is not None:
            text += f"; no SYNC on the bus from stamp {self._pairing.no_sync_from_ns * 1e-9:.3f} s"
        for name in self._names:
            self._joint_status[name] = (DiagnosticsPublisher.ERROR, text)
        self._diag_changed.update(self._names)
        self._warn.warning("all_silent", lambda: (
            f"no imu/data from any segment for {silence_s * 1e3:.1f} ms after instant "
            f"{newest_s:.3f} s: nothing to publish until one returns"))
        self._publish_diag_if_dirty(time.monotonic(), force=True)

    def _tell_at_once(self, joints, level: int, text: str, now: float) -> None:
        """A report on ``joints``: each whose status is below ``level`` takes it, and
        /diagnostics hears at once (before the instant it is about goes out)."""
        for name in joints:
            if self._joint_status[name][0] < level:
                self._joint_status[name] = (level, text)
                self._diag_changed.add(name)
        self._publish_diag_if_dirty(now, force=True)

    # --- output --------------------------------------------------------------------------
    def _publish(self, inst, now: float) -> None:
        """One instant out of the pairing: its angles as a JointState, its joints' statuses."""
        quats = {s: smp[0] for s, smp in inst.samples.items()}
        sigmas = {s: smp[2] for s, smp in inst.samples.items() if smp[2] is not None}
        rates = {s: smp[3] for s, smp in inst.samples.items()}
        ref = next(s for s in self._segments if s in inst.samples)
        stamp_ns, sec, nanosec, frame_id = inst.samples[ref][1]
        sample = self._estimator.update_wxyz(stamp_ns * 1e-9, quats, sigmas, rates)
        if self._spread_trace is not None and len(inst.samples) == self._n_segments:
            self._spread_trace.point(inst.key_ns, inst.last_wall - inst.first_wall)
        for s, q in quats.items():
            if not math.isfinite(q[0] + q[1] + q[2] + q[3]):  # NaN or inf in any component
                self._state[s].non_finite += 1
                self._warn.warning(("non_finite", s), f"{s}: non-finite orientation in imu/data")
        angles, sigma, over = suppress_uncertain(sample.angles, sample.sigma, sample.valid, self._max_sigma)
        worse = self._update_statuses(inst.key_ns, sample, over, now)
        velocity = sample.velocity     # this instant's own array, NaN where not valid
        velocity[over] = math.nan      # no rate for an angle not published
        # The input's header; serialized here and sent with the GIL released
        # (fastpath.SerializedPublisher): the same JointState on the wire. The angle's
        # 1-sigma goes on its own topic, same names and header.
        self._pub.publish(encode_joint_state(sec, nanosec, frame_id, self._names_cdr, angles.tolist(),
                                             velocity.tolist(), ()))
        self._sigma_pub.publish(encode_joint_state(sec, nanosec, frame_id, self._names_cdr, sigma.tolist()))
        if self._latency_trace is not None:
            self._latency_trace.point(stamp_ns, time.time())
        self._silence_timer.reset()
        self._publish_diag_if_dirty(now, force=worse)

    def _update_statuses(self, key_ns: int, sample, over, now: float) -> bool:
        """Each joint's diagnostic status after the instant ``key_ns``; returns whether one got worse."""
        worse = False
        # A segment reported missed from a later instant on: its joints' ERROR (said on the
        # report) stands through the older instants still going out valid.
        missed_later = self._pairing.missed_after(key_ns)
        # Likewise every joint's WARN, for an overdue SYNC of a later stamp.
        no_sync_later = self._pairing.no_sync_after(key_ns)
        for j, name in enumerate(self._names):
            if over[j]:
                status = (DiagnosticsPublisher.WARN,
                          f"NaN: uncertainty {math.degrees(sample.sigma[j]):.1f} deg above max_uncertainty_deg")
            elif sample.valid[j]:
                if no_sync_later or (missed_later and (self._layout[j][4] in missed_later
                                                       or self._layout[j][5] in missed_later)):
                    continue
                status = (DiagnosticsPublisher.OK, "valid")
            else:
                status = (DiagnosticsPublisher.ERROR, "NaN: " + self._explain(sample.reasons[j], now))
            if status != self._joint_status[name]:
                worse = worse or status[0] > self._joint_status[name][0]
                self._joint_status[name] = status
                self._diag_changed.add(name)
        return worse

    def _publish_diag_if_dirty(self, now: float, force: bool = False) -> None:
        # A joint changed state: tell /diagnostics now, not at the next summary. A joint
        # getting worse is always told at once; recoveries at most once per 10 ms (a
        # flapping input would flood it), the rest follows from the deadline timer. Only
        # the joints that changed (the whole array of 7 segments costs ~0.4 ms, two joints
        # 0.08 ms), and with a recovery the inputs' counts too (0.2 ms).
        if self._diag_changed and (force or now - self._last_extra_diag >= _DIAG_MIN_INTERVAL_S - 1e-4):
            self._last_extra_diag = now
            changed, self._diag_changed = self._diag_changed, set()
            if not force:
                changed.add("inputs")
            self._diag.publish(only=changed)

    def _explain(self, reason: str, now: float) -> str:
        parts = []
        for s in self._segments:
            if f"segment {s} " not in reason:
                continue
            st = self._state[s]
            if "not finite" in reason and f"segment {s} orientation" in reason:
                parts.append(f"segment {s} orientation NaN")
            elif now - st.last_late_wall < _LAG_MEMORY_S:
                parts.append(f"segment {s} lagging (samples arrive after the deadline)")
            elif st.last_wall is None:
                parts.append(f"segment {s} missing (never received)")
            elif st.missed_from_ns is not None:
                parts.append(f"segment {s} missing (its bridge got no sample within the SYNC window, "
                             f"from stamp {st.missed_from_ns * 1e-9:.3f} s)")
            else:
                # Stable while the segment stays silent (a changing text would re-publish
                # /diagnostics at every instant).
                parts.append(f"segment {s} missing (no sample after stamp {st.newest_ns * 1e-9:.3f} s)")
        return "; ".join(parts) or reason

    # --- diagnostics ---------------------------------------------------------------------
    def _joint_diag(self, name: str):
        level, message = self._joint_status[name]
        return level, message, {}

    def _inputs_diag(self):
        now = time.monotonic()
        pairing = self._pairing
        values = {"instants_published": pairing.published, "instants_incomplete": pairing.incomplete,
                  "deadline_ms": round(pairing.deadline_s * 1e3, 2),
                  "arrival_spread_max_ms": round(pairing.recent_spread_s() * 1e3, 2),
                  "no_sync_reported": pairing.no_sync_reports}
        worst = DiagnosticsPublisher.OK
        silent = []
        for s, st in self._state.items():
            values[f"{s}.received"] = st.received
            values[f"{s}.late_dropped"] = st.late
            values[f"{s}.non_finite"] = st.non_finite
            values[f"{s}.deadline_missed"] = st.timeouts
            values[f"{s}.missed_reported"] = st.missed_reports
            values[f"{s}.bad_stamp"] = st.bad_stamp
            if st.last_wall is None or now - st.last_wall > 1.0:
                silent.append(s)
        for k, v in self._estimator.counters.items():
            values[f"estimator.{k}"] = v
        if silent:
            worst = DiagnosticsPublisher.ERROR if len(silent) == len(self._segments) else DiagnosticsPublisher.WARN
            return worst, f"no imu/data for > 1 s from {', '.join(silent)}", values
        periods = [st.period_ns for st in self._state.values() if st.period_ns > 0]
        if periods and 2 * self._tol_ns >= min(periods):
            # Consecutive samples of one segment would fall into one instant.
            return (DiagnosticsPublisher.ERROR,
                    f"sync_tolerance_s {self._tol_ns * 1e-6:.2f} ms is not below half the "
                    f"{min(periods) * 1e-6:.2f} ms sample period: instants merge; lower it", values)
        return worst, "all segments streaming", values

    def destroy_node(self):
        latency_trace.close_all(self._latency_trace, self._spread_trace, self._missed_trace)
        return super().destroy_node()


def main(args=None):
    node_main(JointAngleNode, args)


if __name__ == "__main__":
    main()
