"""Anatomical calibration node: guides the protocol, checks it, publishes ``<seg>/calibration``.

Subscribes ``<seg>/imu/data_raw`` for every configured segment, finds the protocol
phases in the data (``mode:=automatic``, default) or from operator marks (Trigger
services ``calibration/start_<phase>`` and ``calibration/finish``), runs
:func:`calibration.anatomical.calibrate` and, only if every quality check passes,
publishes one latched ``geometry_msgs/TransformStamped`` per segment: frame_id
``<seg>``, child ``<seg>_imu``, rotation ``q_segment_sensor``, stamp = the sample
time of the middle of the static window. Progress and refusals go to
``calibration/status`` (std_msgs/String, JSON) and ``/diagnostics``. With
``session_file`` set, a passing calibration is written there and re-published on
the next start without a new protocol.

Without the protocol, the same scan tries :mod:`calibration.recording_calibration`
(standing still ≥ 3 s, then walking; or standing, hip abduction, then walking) and
calibrates once enough strides are in; the status and ``/diagnostics`` then carry each
segment's ``method`` and ``heading_uncertainty_deg``.

The automatic scan and the solve run in one worker process
(:func:`calibration.protocol_scan.scan_and_solve`), on a snapshot of the buffers: composed
with the bridges and EKFs in one process, a solve of 0.1-0.3 s on the executor, or on a
thread holding the GIL, would stall every other node's callbacks (the graph's start-up
latency burst). The worker is started at the first scan and stopped once calibrated. A
20 ms timer, running only while a scan is in flight, hands the result back to the executor
(the EventsExecutor has no guard conditions); every state change happens there.
"""
from __future__ import annotations

import json
import multiprocessing
import os
from array import array
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from sensor_msgs.msg import Imu
from std_msgs.msg import String
from std_srvs.srv import Trigger

from marcha_common.contract import (RIGHT_LEG_SEGMENTS, TOPIC_CALIBRATION, TOPIC_IMU_RAW, check_segment,
                                    imu_frame)
from marcha_common.cli_args import CliError, check_writable_file, ignore_sigint, sigint_blocked
from marcha_common.qos import CALIBRATION_QOS, IMU_QOS
from marcha_common.diagnostics import DiagnosticsPublisher
from marcha_common.parameters import ParameterError, declare, refuse_read_only_changes
from marcha_common.messages import ns_to_stamp, rotation_to_quaternion_msg, stamp_to_ns
from marcha_common.ros_startup import node_main
from marcha_common.throttle import WarningThrottle

from . import session_file
from .anatomical import CalibrationError, CalibrationThresholds, required_phases
from .protocol_scan import scan_and_solve, snapshot_time_base, solve, warm_up

INSTRUCTIONS = {
    "static": "stand upright, feet hip-width apart and parallel, arms by the sides, still for 5 s",
    "abduction_r": "right leg: 3 slow abduction/adduction repetitions, knee straight (~6 s), then still 2 s",
    "abduction_l": "left leg: 3 slow abduction/adduction repetitions, knee straight (~6 s), then still 2 s",
    "trunk_bow": "bend forward at the hips, knees and back straight, 3 repetitions (~6 s), then still 2 s",
    "squat": "feet flat, heels down, toes forward: squat to about half depth (thighs ~45° from vertical), "
             "knees over the toes, arms forward, and up, 3 repetitions (~7 s)",
    "static_end": "stand still for 2 s",
}
MODES = ("automatic", "manual")
# Without a static posture found, only this much recent data is kept (s).
NO_STATIC_KEEP_S = 30.0
# A sensor whose newest sample is this much older than the newest of any sensor is silent.
SILENT_S = 2.0
# How often (s) the executor looks for the worker's scan result while one is in flight.
SCAN_POLL_S = 0.02


class _SensorBuffer:
    """Raw samples of one segment: stamps (ns) and SI values, plus counters for reporting.

    Flat typed arrays, not lists of tuples: minutes of samples from seven sensors are
    ~10⁶ Python objects whose deallocation alone (at acceptance, at every trim) held the
    composed graph's executor for ~40 ms; an array is one block to copy and to free.
    ``gyro``/``accel`` hold x, y, z per sample in a row (reshape to (N, 3)).
    """

    def __init__(self):
        self.clear()
        self.rejected_stamp = 0
        self.nonfinite = 0

    def clear(self):
        self.stamps, self.gyro, self.accel = array("q"), array("d"), array("d")

    def append(self, ns, gyro, accel):
        self.stamps.append(ns)
        self.gyro.extend(gyro)
        self.accel.extend(accel)

    def snapshot(self):
        """(stamps (N,) int64, gyro (N, 3), accel (N, 3)) copies, safe to hand to another thread."""
        return (np.frombuffer(self.stamps, dtype=np.int64).copy(),
                np.frombuffer(self.gyro, dtype=float).reshape(-1, 3).copy(),
                np.frombuffer(self.accel, dtype=float).reshape(-1, 3).copy())

    def trim_before(self, ns):
        k = int(np.searchsorted(np.frombuffer(self.stamps, dtype=np.int64), ns))
        if k:
            del self.stamps[:k], self.gyro[:3 * k], self.accel[:3 * k]


class CalibrationNode(Node):
    def __init__(self, start_worker: bool = True, **kwargs):
        """``start_worker=False``: declarations and start-up checks only (a parameters
        file validated offline), no scan worker process."""
        super().__init__("calibration_node", **kwargs)
        self._start_worker = start_worker
        self._warn = WarningThrottle(self.get_logger())  # per (problem, segment), 5 s
        self._declare_parameters()
        self._create_interfaces()
        self._init_protocol_state()
        self.get_logger().info(
            f"calibration_node: segments {', '.join(self._segments)}; mode {self._mode}; protocol "
            f"{' -> '.join(self._needed)}; session file {self._session_path or '(none)'}; "
            f"min static {self._thresholds.min_static_s} s, min functional rate "
            f"{self._thresholds.min_functional_rate_rad_s} rad/s")
        if self._session_path and os.path.exists(self._session_path):
            self._load_session()
        if self._state == "capturing":
            self._set_message(f"waiting for '{self._next_phase}': {INSTRUCTIONS[self._next_phase]}")
            if not self._manual and self._start_worker:
                self._ensure_worker()
        self.create_timer(self._period_s, self._tick)
        self._publish_status()

    def _declare_parameters(self):
        """Declare and check the parameters; invalid ones are refused with one message."""
        segs = declare(self, "segments", list(RIGHT_LEG_SEGMENTS),
                       "Segments that wear a sensor (contract names).", read_only=True)
        try:
            self._segments = tuple(check_segment(s) for s in segs)
        except ValueError as exc:
            raise ParameterError(f"parameter 'segments': {exc}") from None
        if not self._segments or len(set(self._segments)) != len(self._segments):
            raise ParameterError("parameter 'segments' must list each segment once (at least one)")
        self._mode = declare(self, "mode", "automatic", "How phases are found: from the data, or from the "
                             "calibration/start_<phase> services.", read_only=True, choices=MODES)
        self._session_path = declare(self, "session_file", "", "YAML to write a passing calibration to and to "
                                     "reload on start ('' = neither).", read_only=True)
        if self._session_path:      # found now, not after the whole protocol
            try:
                check_writable_file(self._session_path, "parameter 'session_file'", overwrite=True)
            except CliError as exc:
                raise ParameterError(str(exc)) from None
        self._period_s = declare(self, "detection_period_s", 0.5, "How often (s) the buffered data are scanned.",
                                 min_value=0.05, max_value=10.0, read_only=True)
        self._max_buffer_s = declare(self, "max_buffer_s", 300.0, "Longest protocol kept (s); older samples "
                                     "are dropped.", min_value=30.0, max_value=3600.0)
        self._thresholds = self._declare_thresholds()
        refuse_read_only_changes(self, ["segments", "mode", "session_file", "detection_period_s"])

    def _declare_thresholds(self) -> CalibrationThresholds:
        """The protocol's acceptance thresholds, from the parameters."""
        defaults = CalibrationThresholds()
        return CalibrationThresholds(
            min_static_s=declare(self, "min_static_s", defaults.min_static_s,
                                 "Shortest accepted static posture (s).", min_value=1.0, max_value=60.0),
            min_functional_rate_rad_s=declare(
                self, "min_functional_rate_rad_s", defaults.min_functional_rate_rad_s,
                "Angular rate (90th percentile, rad/s) the functional movements must reach.",
                min_value=0.05, max_value=5.0),
            accel_saturation_m_s2=declare(self, "accel_saturation_m_s2", defaults.accel_saturation_m_s2,
                                          "|accel| component treated as saturated (m/s²).",
                                          min_value=10.0, max_value=1000.0),
            gyro_saturation_rad_s=declare(self, "gyro_saturation_rad_s", defaults.gyro_saturation_rad_s,
                                          "|gyro| component treated as saturated (rad/s).",
                                          min_value=1.0, max_value=100.0))

    def _create_interfaces(self):
        """The per-segment buffers, publishers and subscriptions, the services and diagnostics."""
        self._buffers = {s: _SensorBuffer() for s in self._segments}
        self._pubs = {s: self.create_publisher(TransformStamped, f"{s}/{TOPIC_CALIBRATION}", CALIBRATION_QOS)
                      for s in self._segments}
        self._imu_subs = []
        self._subscribe_imu()
        # Latched so a late operator console sees the current state.
        self._status_pub = self.create_publisher(String, "calibration/status", CALIBRATION_QOS)
        self._needed = required_phases(self._segments)
        for phase in self._needed:
            self.create_service(Trigger, f"calibration/start_{phase}",
                                lambda req, resp, p=phase: self._on_start_phase(p, resp))
        self.create_service(Trigger, "calibration/finish", self._on_finish)
        self.create_service(Trigger, "calibration/reset", self._on_reset)
        self._diag = DiagnosticsPublisher(self, hardware_id="calibration")
        self._diag.add_task("anatomical calibration", self._diagnostic)

    def _init_protocol_state(self):
        """The protocol's progress (capturing, first phase next) and the idle scan worker."""
        self._state = "capturing"
        self._manual = self._mode == "manual"
        self._marks = []                   # manual: [(phase, stamp_ns)], 'finish' last
        self._found = {}
        self._next_phase = self._needed[0]
        self._message = ""
        self._last_status = None
        self._result = None
        self._attempts = 0
        self._ref_ns = None
        self._load_error = None
        # One worker process, one scan in flight at a time; a result from before a reset or a
        # refusal (older generation) is dropped.
        self._worker = None
        self._scan_job = None
        self._generation = 0
        self._scan_poll = self.create_timer(SCAN_POLL_S, self._poll_scan)
        self._scan_poll.cancel()

    # --- input -----------------------------------------------------------------------------
    def _subscribe_imu(self):
        if not self._imu_subs:
            self._imu_subs = [
                self.create_subscription(Imu, f"{s}/{TOPIC_IMU_RAW}", lambda msg, s=s: self._on_imu(s, msg), IMU_QOS)
                for s in self._segments]

    def _unsubscribe_imu(self):
        # Once calibrated the raw streams are not needed until a reset: every subscription
        # costs the process a take and a deserialisation per sample, in the graph's hot path.
        for sub in self._imu_subs:
            self.destroy_subscription(sub)
        self._imu_subs = []

    def _on_imu(self, seg, msg):
        if self._state not in ("capturing", "refused"):
            return
        buf = self._buffers[seg]
        ns = stamp_to_ns(msg.header.stamp)
        if buf.stamps and ns <= buf.stamps[-1]:
            buf.rejected_stamp += 1
            self._warn.warning(("stamp", seg), lambda: f"{seg}: stamp not increasing "
                                                       f"({buf.rejected_stamp} samples dropped)")
            return
        w, a = msg.angular_velocity, msg.linear_acceleration
        gyro, accel = (w.x, w.y, w.z), (a.x, a.y, a.z)
        if not all(np.isfinite(gyro + accel)):
            # Kept: the calibration refuses a phase containing it, naming the segment.
            buf.nonfinite += 1
            self._warn.warning(("non_finite", seg), lambda: f"{seg}: non-finite IMU sample "
                                                            f"({buf.nonfinite} so far)")
        buf.append(ns, gyro, accel)

    def _arrays(self):
        """The buffers on a common time base (:func:`buffering.common_time_base`).

        Returns (stamps_ns (N,), t (N,) s, gyro, accel) or None if some segment has no data.
        """
        return snapshot_time_base(self._segments, {seg: b.snapshot() for seg, b in self._buffers.items()})

    # --- the protocol ------------------------------------------------------------------------
    def _tick(self):
        if self._state in ("capturing", "refused"):
            newest = self._newest_stamp()
            if newest is not None:
                for b in self._buffers.values():
                    b.trim_before(newest - int(self._max_buffer_s * 1e9))
            if not self._manual and self._scan_job is None:
                self._start_scan()
        self._publish_status()

    def _start_scan(self):
        newest = self._newest_stamp()
        silent = {seg: (newest - b.stamps[-1]) * 1e-9 for seg, b in self._buffers.items() if b.stamps}
        silent = {seg: dt for seg, dt in silent.items() if dt > SILENT_S}
        if silent:
            # The common time base ends where the silent sensor stopped: say so instead of waiting.
            self._set_message("no data from " + ", ".join(f"{seg} for {dt:.1f} s" for seg, dt in silent.items())
                              + ": check the board and its bridge; the protocol cannot continue without it")
            return
        # Array copies (memcpy) are cheap next to the scan; the worker never sees the live buffers.
        snapshot = {seg: b.snapshot() for seg, b in self._buffers.items()}
        self._ensure_worker()
        self._scan_job = self._worker.submit(scan_and_solve, self._generation, self._segments, snapshot,
                                             self._thresholds)
        self._scan_poll.reset()

    def _poll_scan(self):
        job = self._scan_job
        if job is None or not job.done():
            return
        self._scan_poll.cancel()
        self._scan_job = None
        try:
            out = job.result()
        except Exception as exc:  # a bug in the core or a dead worker must not stop the node silently
            self.get_logger().error(f"calibration scan failed: {type(exc).__name__}: {exc}")
            self._set_message(f"calibration scan failed ({type(exc).__name__}: {exc}); still capturing")
            self._stop_worker()   # a broken pool is replaced at the next scan
            return
        if out.generation != self._generation or self._manual or self._state not in ("capturing", "refused"):
            return
        if out.message:
            self._set_message(out.message)
        if out.stamps is None or out.message:
            return
        stamps, t, found, nxt = out.stamps, out.t, out.found, out.next_phase
        # Keep the buffers to the protocol in progress: from just before the static posture,
        # or the last NO_STATIC_KEEP_S while none is found (so scans stay cheap while the
        # subject walks around before calibrating).
        if "static" in found:
            keep_from = int(stamps[found["static"][0]]) - 1_000_000_000
        else:
            keep_from = int(stamps[-1]) - int(NO_STATIC_KEEP_S * 1e9)
        if out.standing_start is not None:   # standing, then walking: keep the standing
            keep_from = min(keep_from, int(stamps[out.standing_start]) - 1_000_000_000)
        for b in self._buffers.values():
            b.trim_before(keep_from)
        if list(found) != list(self._found) or nxt != self._next_phase:
            for name in found:
                if name not in self._found:
                    i0, i1 = found[name]
                    self.get_logger().info(f"phase '{name}' detected: {t[i0]:.1f}-{t[i1 - 1]:.1f} s "
                                           f"after the first sample")
            self._found, self._next_phase = dict(found), nxt
            if nxt is not None:
                self._set_message(f"waiting for '{nxt}': {INSTRUCTIONS[nxt]}")
        if nxt is None:
            self._conclude(stamps, out.result, out.error)
        elif out.result is not None:
            methods = sorted(set(out.result.method.values()))
            self.get_logger().info(f"calibrated without the protocol ({', '.join(methods)})")
            self._conclude(stamps, out.result, None)
        elif out.without_protocol and nxt is not None:
            self._set_message(f"waiting for '{nxt}': {INSTRUCTIONS[nxt]}; or, without the protocol: "
                              f"{out.without_protocol}")

    def _run_calibration(self, stamps, t, gyro, accel, phases):
        """The operator's ``finish``: solved on the executor, since the service answers with it."""
        sensor_stamps = {seg: np.frombuffer(b.stamps, dtype=np.int64).copy() for seg, b in self._buffers.items()}
        result, error = solve(self._segments, sensor_stamps, stamps, t, gyro, accel, phases, self._thresholds)
        return self._conclude(stamps, result, error)

    def _conclude(self, stamps, result, error):
        self._attempts += 1
        if error is not None:
            self._refuse(error)
            return False
        ref_ns = int(stamps[result.reference_index])
        self._accept(result, ref_ns)
        if self._session_path:
            try:
                session_file.save(self._session_path, result, reference_stamp_ns=ref_ns)
                self.get_logger().info(f"session calibration written to {self._session_path}")
            except OSError as exc:
                self.get_logger().error(f"cannot write session file {self._session_path}: {exc}")
        return True

    def _refuse(self, exc: CalibrationError):
        self._state = "refused"
        redo = ", ".join(exc.redo) if exc.redo else "the whole protocol"
        self._set_message(f"calibration refused: {exc.reason}. Redo: {redo}; the protocol restarts "
                          f"from '{self._needed[0]}'")
        self.get_logger().error(f"calibration refused (attempt {self._attempts}): {exc.reason}; redo {redo}")
        # Start over: the next attempt is a complete protocol from the static posture.
        self._generation += 1
        for b in self._buffers.values():
            b.clear()
        self._found, self._next_phase, self._marks = {}, self._needed[0], []
        self._manual = self._mode == "manual"

    def _accept(self, result, ref_ns, loaded=False):
        self._result, self._ref_ns = result, ref_ns
        self._state = "loaded" if loaded else "calibrated"
        for seg in self._segments:
            msg = TransformStamped()
            ns_to_stamp(ref_ns, msg.header.stamp)
            msg.header.frame_id = seg
            msg.child_frame_id = imu_frame(seg)
            rotation_to_quaternion_msg(result.segment_from_sensor[seg], msg.transform.rotation)
            self._pubs[seg].publish(msg)
        summary = "; ".join(
            f"{seg}: {np.degrees(result.segment_from_sensor[seg].magnitude()):.1f}° mounting"
            for seg in self._segments)
        how = f"loaded from {self._session_path}" if loaded else "passed all checks"
        self._set_message(f"calibration {how}; published for {len(self._segments)} segments")
        self.get_logger().info(f"calibration {how}: {summary}")
        for b in self._buffers.values():
            b.clear()
        self._unsubscribe_imu()
        self._stop_worker()

    def _load_session(self):
        try:
            result, ref_ns = session_file.load(self._session_path)
            missing = [s for s in self._segments if s not in result.segment_from_sensor]
            if missing:
                raise session_file.SessionFileError(
                    f"{self._session_path}: no calibration for segment(s) {', '.join(missing)}")
            if ref_ns is None:
                raise session_file.SessionFileError(f"{self._session_path}: 'reference_stamp_ns' missing")
        except session_file.SessionFileError as exc:
            self._state = "capturing"
            self._message = ""
            self.get_logger().error(f"session file rejected, a new calibration is needed: {exc}")
            self._load_error = str(exc)
            return
        self._accept(result, ref_ns, loaded=True)

    # --- services -----------------------------------------------------------------------------
    def _newest_stamp(self):
        return max((b.stamps[-1] for b in self._buffers.values() if b.stamps), default=None)

    def _on_start_phase(self, phase, response):
        if self._state in ("calibrated", "loaded"):
            response.success, response.message = False, "already calibrated; call calibration/reset first"
            return response
        if phase == self._needed[0]:
            if not self._manual:
                self.get_logger().info("operator marks phases: automatic detection off for this attempt")
            self._manual = True
            self._generation += 1
            self._state = "capturing"
            self._marks = []
            for b in self._buffers.values():
                b.clear()
            self._marks.append((phase, None))   # starts with the first sample received
        elif not self._manual or not self._marks:
            response.success = False
            response.message = f"start with calibration/start_{self._needed[0]}"
            return response
        else:
            self._marks.append((phase, self._newest_stamp()))
        self._next_phase = phase
        self._set_message(f"'{phase}' (operator mark): {INSTRUCTIONS[phase]}")
        response.success, response.message = True, f"phase '{phase}' started: {INSTRUCTIONS[phase]}"
        return response

    def _on_finish(self, request, response):
        if not self._manual or not self._marks:
            response.success = False
            response.message = ("nothing to finish: mark phases with calibration/start_<phase> "
                                "(automatic mode finishes by itself)")
            return response
        data = self._arrays()
        if data is None:
            self._refuse(CalibrationError("no data from " + ", ".join(
                s for s, b in self._buffers.items() if len(b.stamps) < 2), redo=self._needed))
        else:
            stamps, t, gyro, accel = data
            bounds = [stamps[0] if ns is None else ns for _, ns in self._marks] + [stamps[-1] + 1]
            phases = {}
            for (name, _), lo, hi in zip(self._marks, bounds[:-1], bounds[1:]):
                i0, i1 = int(np.searchsorted(stamps, lo)), int(np.searchsorted(stamps, hi))
                if i1 - i0 >= 2:
                    phases[name] = (i0, i1)
            self._run_calibration(stamps, t, gyro, accel, phases)
        response.success = self._state == "calibrated"
        response.message = self._message
        return response

    def _on_reset(self, request, response):
        self._subscribe_imu()
        self._generation += 1
        for b in self._buffers.values():
            b.clear()
        self._state, self._found, self._marks = "capturing", {}, []
        self._next_phase = self._needed[0]
        self._manual = self._mode == "manual"
        if not self._manual:
            self._ensure_worker()
        self._set_message(f"reset; waiting for '{self._next_phase}': {INSTRUCTIONS[self._next_phase]}")
        self.get_logger().info("calibration reset by the operator: the published calibration stays latched "
                               "until a new one passes")
        response.success, response.message = True, self._message
        return response

    # --- status ------------------------------------------------------------------------------------
    def _set_message(self, text):
        if text != self._message:
            self._message = text
            self.get_logger().info(text)
            self._publish_status()

    def _status(self):
        newest = self._newest_stamp()
        sensors = {}
        for seg, b in self._buffers.items():
            silent = (newest - b.stamps[-1]) * 1e-9 if b.stamps and newest is not None else None
            sensors[seg] = {"samples": len(b.stamps), "nonfinite": b.nonfinite,
                            "stamp_rejected": b.rejected_stamp,
                            "silent_s": None if silent is None else round(silent, 2)}
        done = [p for p in self._needed if p in self._found] if not self._manual else [m for m, _ in self._marks]
        if self._state in ("calibrated", "loaded"):
            done = list(self._needed)
        out = {"state": self._state, "mode": "manual" if self._manual else "automatic",
               "next_phase": None if self._state in ("calibrated", "loaded") else self._next_phase,
               "phases_done": done, "progress": f"{len(done)}/{len(self._needed)}",
               "message": self._message, "sensors": sensors}
        if self._result is not None:
            out["reference_stamp_ns"] = self._ref_ns
            out["method"] = {seg: self._result.method.get(seg) for seg in self._segments}
            out["heading_uncertainty_deg"] = {seg: (round(float(self._result.uncertainty_deg[seg]), 2)
                                                    if seg in self._result.uncertainty_deg else None)
                                              for seg in self._segments}
        if self._load_error and self._state != "loaded":
            out["session_file_error"] = self._load_error
        return out

    def _publish_status(self):
        if not hasattr(self, "_status_pub"):
            return
        status = json.dumps(self._status(), sort_keys=True)
        if status != self._last_status:
            self._last_status = status
            self._status_pub.publish(String(data=status))

    def _diagnostic(self):
        st = self._status()
        level = {"calibrated": DiagnosticsPublisher.OK, "loaded": DiagnosticsPublisher.OK,
                 "refused": DiagnosticsPublisher.ERROR}.get(self._state, DiagnosticsPublisher.WARN)
        values = {"state": self._state, "next_phase": st["next_phase"], "progress": st["progress"]}
        for seg, s in st["sensors"].items():
            values[f"{seg} samples"] = s["samples"]
            values[f"{seg} nonfinite"] = s["nonfinite"]
        for seg, method in st.get("method", {}).items():
            values[f"{seg} method"] = method
            values[f"{seg} heading uncertainty deg"] = st["heading_uncertainty_deg"][seg]
        return level, self._message, values

    @property
    def state(self):
        return self._state

    def _ensure_worker(self):
        """Start the scan worker (and warm it up) unless it runs."""
        if self._worker is None:
            # spawn, not fork: forking a process whose DDS and bus threads hold locks is unsafe.
            # The worker ignores the terminal's Ctrl-C (it reaches the whole process group):
            # this node stops it, and a KeyboardInterrupt in it would only print a traceback.
            self._worker = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=ignore_sigint)
            with sigint_blocked():       # the process starts here, inheriting the blocked signal
                self._worker.submit(warm_up)

    def _stop_worker(self, terminate: bool = False):
        """Stop the worker; ``terminate``: also end a scan in progress (the node is going away,
        and the interpreter would otherwise wait for that scan before it exits)."""
        if self._worker is not None:
            processes = list((getattr(self._worker, "_processes", None) or {}).values())
            _quiet_exit_wakeup(self._worker)
            self._worker.shutdown(wait=False, cancel_futures=True)
            if terminate:
                for proc in processes:
                    proc.terminate()
                # The pool's manager thread closes its wake-up pipe as it ends; the interpreter's
                # exit hook writes to that pipe, so a thread still ending then is an EBADF traceback.
                manager = getattr(self._worker, "_executor_manager_thread", None)
                if manager is not None:
                    manager.join(timeout=0.5)
            self._worker, self._scan_job = None, None
            self._scan_poll.cancel()

    def destroy_node(self):
        self._stop_worker(terminate=True)
        return super().destroy_node()


def _quiet_exit_wakeup(pool):
    """Let the interpreter's exit hook wake ``pool``'s manager thread without an EBADF traceback.

    ``concurrent.futures``' exit hook checks that the thread's wake-up pipe is open, then writes
    to it; the thread, ending after a shutdown, may close the pipe between the two. A write
    that finds it closed only means the thread has ended, which is what the hook waits for."""
    wakeup = getattr(pool, "_executor_manager_thread_wakeup", None)
    if wakeup is None:
        return
    send = wakeup.wakeup

    def wake(send=send):
        try:
            send()
        except (OSError, ValueError):
            pass

    wakeup.wakeup = wake


def main(args=None):
    node_main(CalibrationNode, args)


if __name__ == "__main__":
    main()
