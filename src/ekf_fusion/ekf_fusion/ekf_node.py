"""ROS 2 node: one orientation EKF per IMU (``ros2 run ekf_fusion ekf_node --ros-args -r __ns:=/shank_r``).

Subscribes ``imu/data_raw`` (sensor_msgs/Imu, IMU_QOS) and ``calibration``
(geometry_msgs/TransformStamped, latched); publishes ``imu/data`` (sensor_msgs/Imu): the
orientation of the anatomical ``<segment>`` frame in ``world`` (``header.frame_id`` =
``<segment>``, REP-145: the message's vectors are in that frame), angular velocity
(bias-corrected) and linear acceleration rotated into the segment frame, and the
orientation covariance from the filter (rad², about ``world`` axes). ``header.stamp`` is
copied from the raw sample. Until a calibration arrives nothing is published on
``imu/data`` and the diagnostic is WARN.

The algorithm lives in :mod:`ekf_fusion.filter` and :mod:`ekf_fusion.segment_frame`;
this module only converts messages and parameters.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
from geometry_msgs.msg import TransformStamped
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Imu

from ekf_fusion.filter import (CLIPPED_VARIANCE_SHARE, FILTER_PARAMETERS, EkfParameters, OrientationEkf, SampleStatus,
                               ensure_compiled)
from ekf_fusion.segment_frame import OrientationHistory, ReferenceLookup, SegmentFrame, covariances_in_segment
from marcha_common import contract
from marcha_common.cdr import (ANGULAR_VELOCITY, ANGULAR_VELOCITY_COVARIANCE, LINEAR_ACCELERATION,
                               LINEAR_ACCELERATION_COVARIANCE, decode_imu, encode_imu, imu_fields)
from marcha_common.qos import CALIBRATION_QOS, IMU_QOS
from marcha_common.diagnostics import DiagnosticsPublisher
from marcha_common.parameters import ParameterError, declare, refuse_read_only_changes
from marcha_common.fastpath import SerializedPublisher
from marcha_common.messages import quaternion_msg_to_rotation, stamp_to_ns
from marcha_common.throttle import WarningThrottle
from marcha_common.stream_isolation import watch_stream_publishers

_STATUS_NAMES = SampleStatus.NAMES
_NON_FINITE = SampleStatus.CODES[SampleStatus.NON_FINITE]
_OUT_OF_ORDER = SampleStatus.CODES[SampleStatus.OUT_OF_ORDER]
_GAP = SampleStatus.CODES[SampleStatus.GAP]

class EkfNode(Node):
    """Per-IMU orientation EKF; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("ekf_node", **kwargs)
        diagnostics_period_s = self._declare_parameters()
        # Before any subscription exists: the first message must not wait for numba's compiler
        # (seconds on a cold cache; the on-disk cache makes later starts ~0.1 s).
        compile_s = ensure_compiled()
        self._init_filter_state()
        self._create_interfaces(diagnostics_period_s)
        self.get_logger().info(
            f"EKF for '{self.segment}': gyro noise {self.params.gyro_noise_density:.2e} rad/s/√Hz, "
            f"accel noise {self.params.accel_noise_density:.2e} m/s²/√Hz, body accel std "
            f"{self.params.body_accel_std_mps2} m/s², g {self.params.gravity_mps2} m/s², ranges "
            f"±{math.degrees(self.params.gyro_range):.0f} °/s ±{self.params.accel_range / 9.80665:.0f} g, "
            f"history {self.history_s} s; kernel {self.ekf.kernel} (ready in {compile_s:.2f} s); "
            f"waiting for '{contract.TOPIC_CALIBRATION}'")

    def _declare_parameters(self) -> float:
        """Declare and check the parameters (``self.params`` and the node's own); the diagnostics period, s."""
        default_segment = contract.segment_from_namespace(self.get_namespace())
        segment = declare(self, "segment", default_segment,
                          "segment this IMU is strapped to (default: the namespace)", read_only=True)
        try:
            self.segment = contract.check_segment(segment)
        except ValueError as exc:
            raise ParameterError(f"parameter 'segment': {exc}") from None
        defaults = EkfParameters()
        values = {}
        for name, spec in FILTER_PARAMETERS.items():
            values[spec.field] = declare(self, name, float(getattr(defaults, spec.field)), spec.description,
                                         read_only=True, min_value=spec.min_value, max_value=spec.max_value)
        values["rest_bias_update"] = declare(self, "rest_bias_update", defaults.rest_bias_update,
                                             "estimate the gyro bias from rest (zero-rate update)",
                                             read_only=True)
        self.history_s = declare(self, "history_s", 120.0,
                                 "how far back the calibration's reference instant can be found, s",
                                 read_only=True, min_value=1.0, max_value=3600.0)
        self.silence_timeout_s = declare(self, "silence_timeout_s", 1.0,
                                         "no sample for this long is an ERROR diagnostic, s",
                                         min_value=0.01, max_value=60.0)
        diagnostics_period_s = declare(self, "diagnostics_period_s", 1.0, "diagnostics period, s",
                                       read_only=True, min_value=0.05, max_value=60.0)
        self.nominal_rate_hz = declare(self, "nominal_rate_hz", 100.0,
                                       "sample rate the IMU is configured for, Hz (0: not checked); "
                                       "a rate from the stamps off by more than rate_tolerance is a WARN",
                                       read_only=True, min_value=0.0, max_value=10000.0)
        self.rate_tolerance = declare(self, "rate_tolerance", 0.1,
                                      "allowed relative departure of the sample rate from nominal_rate_hz",
                                      min_value=0.001, max_value=1.0)
        try:
            self.params = EkfParameters(**values)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        refuse_read_only_changes(self, ["segment", "history_s", "diagnostics_period_s", "nominal_rate_hz",
                                        "rest_bias_update", *FILTER_PARAMETERS])
        return diagnostics_period_s

    def _init_filter_state(self):
        """The filter, the orientation history and the counters diagnostics report."""
        self.ekf = OrientationEkf(self.params)
        # an axis the bridge flags as clipped (variance full_scale²) goes to the filter at full
        # scale (filter.at_full_scale_where_flagged, which reprocess applies to arrays)
        self._clip_var_gyro = (CLIPPED_VARIANCE_SHARE * self.params.gyro_range ** 2
                               if self.params.gyro_range > 0 else math.inf)
        self._clip_var_accel = (CLIPPED_VARIANCE_SHARE * self.params.accel_range ** 2
                                if self.params.accel_range > 0 else math.inf)
        self.history = OrientationHistory(self.history_s)
        self.frame = None            # SegmentFrame once a calibration arrived
        self.calibration_rejected = 0
        self.calibration_problem = ""
        self.published = 0
        self.rate_off_nominal = 0    # diagnostics periods whose rate was off nominal_rate_hz
        self._window_first = None    # (stamp, count) for the rate over the diagnostics period
        self._window_count = 0
        self._last_rx_ns = None
        self._last_stamp_s = None
        self._reported = dict(self.ekf.counts)
        self._out_frame = None       # the SegmentFrame the covariance cache was built for
        self._cov_cache = {}
        self._warn = WarningThrottle(self.get_logger())  # per status kind, 5 s
        self._local_listeners = []   # add_local_listener

    def _create_interfaces(self, diagnostics_period_s):
        """The publisher, the subscriptions and the diagnostics tasks."""
        # DDS readers of imu/data, for composition (add_local_listener): kept by the matched
        # event and re-read at each diagnostics period rather than asked per sample (~10 µs).
        self.pub = SerializedPublisher(self.create_publisher(
            Imu, contract.TOPIC_IMU, IMU_QOS, event_callbacks=PublisherEventCallbacks(matched=self._on_matched)))
        self._dds_readers = self.pub.get_subscription_count()
        self._frame_id = self.segment.encode()   # imu/data's header.frame_id: the segment frame
        # One lock around the filter's state: composed with the bridges (take_local_raw_input)
        # the samples come in the bus receive thread, the calibration and diagnostics on the
        # executor. Uncontended it costs ~0.1 µs per sample.
        self._lock = threading.Lock()
        self._raw_sub = self.create_subscription(Imu, contract.TOPIC_IMU_RAW, self._on_imu, IMU_QOS, raw=True)
        self.create_subscription(TransformStamped, contract.TOPIC_CALIBRATION, self._on_calibration,
                                 CALIBRATION_QOS)
        self.diagnostics = DiagnosticsPublisher(self, contract.imu_frame(self.segment), diagnostics_period_s)
        self.diagnostics.add_task("orientation", self._diagnose)
        # A second publisher of this segment's raw stream (another board, another rig on this
        # domain) would be merged into one filter: say so by GID on /diagnostics.
        self.raw_publishers = watch_stream_publishers(self, self.diagnostics, contract.TOPIC_IMU_RAW,
                                                      diagnostics_period_s, own_task=False)

    # -- callbacks ----------------------------------------------------------------------
    def _on_calibration(self, msg: TransformStamped) -> None:
        with self._lock:
            self._take_calibration(msg)

    def _take_calibration(self, msg: TransformStamped) -> None:
        expected_child = contract.imu_frame(self.segment)
        problem = ""
        if msg.header.frame_id != self.segment or msg.child_frame_id != expected_child:
            problem = (f"calibration frames '{msg.header.frame_id}'→'{msg.child_frame_id}', expected "
                       f"'{self.segment}'→'{expected_child}'")
        else:
            q = msg.transform.rotation
            norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
            if not math.isfinite(norm) or abs(norm - 1.0) > 1e-3:
                problem = f"calibration quaternion is not unit (|q| = {norm})"
        if problem:
            self.calibration_rejected += 1
            self.calibration_problem = problem
            self.get_logger().error(f"rejected calibration: {problem}")
            return
        segment_from_sensor = quaternion_msg_to_rotation(msg.transform.rotation)
        reference_s = stamp_to_ns(msg.header.stamp) * 1e-9
        self.frame = SegmentFrame(segment_from_sensor, reference_s)
        self.calibration_problem = ""
        if len(self.history):
            self.frame.resolve(self.history)
            self._log_resolution()
        else:
            self.get_logger().info(f"calibration received (reference {reference_s:.3f} s); "
                                   "waiting for the filter's first estimate")

    def _log_resolution(self):
        msg = (f"heading offset {math.degrees(self.frame.heading_offset):.1f}° from the estimate at "
               f"{self.frame.reference_time:.3f} s ({self.frame.lookup})")
        if self.frame.reference_flagged:
            if self.frame.lookup == ReferenceLookup.BEFORE_HISTORY:
                late_s = self.history.span[0] - self.frame.reference_time
                msg += f"; the filter started {late_s:.2f} s after the reference"
            self.get_logger().warn(msg)
        else:
            self.get_logger().info(msg)

    def _on_imu(self, data: bytes) -> None:
        # The per-sample path: the raw subscription's CDR bytes read by imu_cdr (rclpy's
        # deserialisation costs ten times more), plain floats end to end, one kernel call
        # (ekf_fusion.filter), one reused output message, covariances rebuilt only on change.
        fields = decode_imu(data)
        if fields is None:  # an encoding imu_cdr does not read: rclpy's deserialiser
            fields = imu_fields(deserialize_message(data, Imu))
        self._on_fields(fields)

    def take_local_raw_input(self):
        """Composition with this segment's bridge in one process (``validation.graph``): stop
        taking ``imu/data_raw`` over DDS and return ``deliver(fields)`` for
        :meth:`imu_driver.can_bridge_node.CanBridgeNode.add_local_listener`. It runs the
        filter in the caller's thread (the bus receive thread), under this node's lock."""
        if self._raw_sub is not None:
            self.destroy_subscription(self._raw_sub)
            self._raw_sub = None
        return self._on_fields

    def _on_fields(self, fields) -> None:
        """One ``imu/data_raw`` sample as :func:`marcha_common.cdr.decode_imu` fields."""
        with self._lock:
            self._filter_sample(fields)

    def _filter_sample(self, fields) -> None:
        # Wall-clock reception time for the silence check: monotonic_ns costs ~0.1 µs, the
        # node clock's now() ~6 µs per message.
        self._last_rx_ns = time.monotonic_ns()
        sec, nanosec, _, v = fields
        t_s = (sec * 1_000_000_000 + nanosec) * 1e-9  # stamp_to_ns(stamp) * 1e-9
        gx, gy, gz = v[ANGULAR_VELOCITY]
        ax, ay, az = accel = v[LINEAR_ACCELERATION]
        cg, ca = v[ANGULAR_VELOCITY_COVARIANCE], v[LINEAR_ACCELERATION_COVARIANCE]
        lim = self._clip_var_gyro
        if cg[0] >= lim or cg[4] >= lim or cg[8] >= lim:
            r = self.params.gyro_range
            gx, gy, gz = (math.copysign(r, x) if c >= lim else x for x, c in ((gx, cg[0]), (gy, cg[4]), (gz, cg[8])))
        lim = self._clip_var_accel
        if ca[0] >= lim or ca[4] >= lim or ca[8] >= lim:
            r = self.params.accel_range
            ax, ay, az = (math.copysign(r, x) if c >= lim else x for x, c in ((ax, ca[0]), (ay, ca[4]), (az, ca[8])))
        ekf = self.ekf
        code, qw, qx, qy, qz, bx, by, bz = ekf.update_values(t_s, gx, gy, gz, ax, ay, az)
        if code:  # not OK
            if code == _NON_FINITE or code == _OUT_OF_ORDER:
                self._warn.warning(code, f"rejected {_STATUS_NAMES[code]} sample at {t_s:.3f} s")
                return
            if code == _GAP:
                self._warn.warning(code, f"gap in the IMU stream before {t_s:.3f} s (not integrated)")
        self._count_rate(t_s)
        if not ekf.initialised:
            return
        q = (qw, qx, qy, qz)
        self.history.add(t_s, q)
        frame = self.frame
        if frame is None:
            return
        if not frame.resolved:
            frame.resolve(self.history)
            self._log_resolution()
        gx, gy, gz = v[ANGULAR_VELOCITY]   # published as measured (a clipped axis included)
        self._publish(sec, nanosec, v, q, (gx - bx, gy - by, gz - bz), accel)

    def _publish(self, sec: int, nanosec: int, raw_values, q_ekfworld_sensor, rate_sensor, accel) -> None:
        """``raw_values``: the input's 37 floats (:mod:`marcha_common.cdr`); ``rate_sensor``:
        bias-corrected angular rate (rad/s, sensor frame).

        The output is built as imu_cdr fields (plain floats, no message object): handed as
        they are to in-process listeners, and serialized with ``imu_cdr.encode_imu`` for DDS
        (``SerializedPublisher``: sent with the GIL released)."""
        frame = self.frame
        if self._out_frame is not frame:
            self._out_frame = frame
            self._cov_cache = {}
        w, x, y, z = frame.world_from_segment_values(*q_ekfworld_sensor)
        r = frame.segment_from_sensor_matrix
        values = ((x, y, z, w)
                  # Rz(−h) R(q) P_θθ R(q)ᵀ Rz(−h)ᵀ: attitude_covariance_world() rotated into world.
                  + tuple(self.ekf.attitude_covariance_in(frame.correction_matrix).tolist())
                  + frame.vector_in_segment_values(*rate_sensor)
                  + self._rotated_covariance_cached(raw_values[ANGULAR_VELOCITY_COVARIANCE], r)
                  + frame.vector_in_segment_values(*accel)
                  + self._rotated_covariance_cached(raw_values[LINEAR_ACCELERATION_COVARIANCE], r))
        listeners = self._local_listeners
        if listeners:
            # Composed with its consumer (validation.graph): hand the sample over directly,
            # as rclcpp's intra-process delivery would, and use DDS only for the others.
            fields = (sec, nanosec, self._frame_id, values)
            for deliver in listeners:
                deliver(fields)
            if self._dds_readers:
                self.pub.publish(encode_imu(sec, nanosec, self._frame_id, values))
        else:
            self.pub.publish(encode_imu(sec, nanosec, self._frame_id, values))
        self.published += 1

    def _on_matched(self, status) -> None:
        self._dds_readers = status.current_count

    def add_local_listener(self, deliver) -> None:
        """Composition in one process (``validation.graph``): ``deliver(fields)`` gets every
        ``imu/data`` sample, as :func:`marcha_common.cdr.decode_imu` fields, right after it
        is computed, in the thread that brought the raw sample (the executor, or the bus
        receive thread with :meth:`take_local_raw_input`) and under this node's lock, without a
        DDS round trip; ``imu/data`` is still published whenever a DDS subscriber (recorder,
        another process) listens."""
        self._local_listeners.append(deliver)

    def _rotated_covariance_cached(self, cov, r: np.ndarray) -> tuple:
        """:func:`segment_frame.covariances_in_segment` of one covariance (9 floats), as a
        tuple of 9 floats, memoised on its values (they rarely change)."""
        cache = self._cov_cache
        hit = cache.get(cov)
        if hit is None:
            if len(cache) > 64:
                cache.clear()
            hit = cache[cov] = tuple(covariances_in_segment(np.asarray(cov, dtype=float), r).tolist())
        return hit

    def _count_rate(self, t_s: float) -> None:
        if self._window_first is None:
            self._window_first = t_s
            self._window_count = 0
        else:
            self._window_count += 1
        self._last_stamp_s = t_s

    # -- diagnostics --------------------------------------------------------------------
    def _diagnose(self):
        with self._lock:
            level, message, values = self._diagnose_locked()
        pub_level, pub_message, pub_values = self.raw_publishers.status()
        values.update({f"raw {k}": v for k, v in pub_values.items()})
        if self.raw_publishers.max_publishers > 1:    # (no publisher at all: the silence check says it)
            return max(level, pub_level), f"{pub_message}; {message}", values
        return level, message, values

    def _diagnose_locked(self):
        self._dds_readers = self.pub.get_subscription_count()   # in case a matched event was missed
        counts = self.ekf.counts
        rate = 0.0
        if (self._window_first is not None and self._last_stamp_s is not None
                and self._last_stamp_s > self._window_first):
            rate = self._window_count / (self._last_stamp_s - self._window_first)
        self._window_first, self._window_count = self._last_stamp_s, 0
        new_rejects = {k: counts[k] - self._reported.get(k, 0)
                       for k in ("non_finite", "out_of_order", "gap", "gyro_saturated", "accel_saturated")}
        self._reported = dict(counts)
        rate_problem = ""
        nominal = self.nominal_rate_hz
        if nominal > 0.0 and rate > 0.0 and abs(rate - nominal) > self.rate_tolerance * nominal:
            # the stamps say another rate than the IMU is configured for (wrong firmware setting,
            # a board dropping samples, a bag replayed at the wrong rate)
            self.rate_off_nominal += 1
            rate_problem = f"sample rate {rate:.1f} Hz, nominal {nominal:.1f} Hz"
        values = {
            "segment": self.segment,
            "sample_rate_hz": f"{rate:.1f}",
            "nominal_rate_hz": f"{nominal:.1f}",
            "rate_off_nominal_periods": self.rate_off_nominal,
            "samples": counts["samples"],
            "published": self.published,
            "rejected_non_finite": counts["non_finite"],
            "rejected_out_of_order": counts["out_of_order"],
            "gaps": counts["gap"],
            "gyro_saturated": counts["gyro_saturated"],
            "accel_saturated": counts["accel_saturated"],
            "initialised": self.ekf.initialised,
            "initialised_at_rest": self.ekf.initialised_at_rest,
            "gyro_bias_dps": " ".join(f"{math.degrees(b):.3f}" for b in self.ekf.bias),
            "accel_trust": f"{self.ekf.accel_trust:.3f}",
            "at_rest": self.ekf.at_rest,
            "calibration": "none" if self.frame is None else f"reference {self.frame.reference_time:.3f} s",
            "heading_reference": "n/a" if self.frame is None else self.frame.lookup,
            "calibrations_rejected": self.calibration_rejected,
        }
        silent = (self._last_rx_ns is None
                  or (time.monotonic_ns() - self._last_rx_ns) * 1e-9 > self.silence_timeout_s)
        if silent:
            return DiagnosticsPublisher.ERROR, f"no IMU samples on {contract.TOPIC_IMU_RAW}", values
        if self.calibration_problem and self.frame is None:
            return DiagnosticsPublisher.ERROR, f"{self.calibration_problem}; imu/data not published", values
        tail = f"; {rate_problem}" if rate_problem else ""
        if self.frame is None:
            return DiagnosticsPublisher.WARN, "waiting for calibration: imu/data not published" + tail, values
        if not self.ekf.initialised:
            return DiagnosticsPublisher.WARN, "waiting for the sensor to rest to initialise" + tail, values
        problems = [f"{n} {k.replace('_', ' ')}" for k, n in new_rejects.items() if n]
        if rate_problem:
            problems.append(rate_problem)
        if self.ekf.status == SampleStatus.REACQUIRING:
            problems.append("re-measuring the tilt after a gap (imu/data carries the large covariance)")
        if self.frame.reference_flagged:
            problems.append(f"heading: {self.frame.lookup}")
        if not self.ekf.initialised_at_rest:
            problems.append("started without rest")
        if problems:
            return DiagnosticsPublisher.WARN, "; ".join(problems), values
        return DiagnosticsPublisher.OK, "tracking", values


def main(args=None):
    from marcha_common.ros_startup import node_main
    node_main(EkfNode, args)


if __name__ == "__main__":
    main()
